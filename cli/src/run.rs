//! `equibridge run` / `equibridge learn`: the whole experiment, with embedded simulators
//! started in-process (still talking only Zenoh to the learner) unless `--external`.

use crate::serve;
use anyhow::{Context, Result};
use bridge::{NodeId, ZenohArgs};
use clap::Args;
use learner::experiment::config::ExperimentConfig;
use learner::experiment::{learner_params, Experiment};
use learner::report;
use sim::AdapterConfig;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Args)]
pub struct RunArgs {
    /// Experiment preset (TOML), e.g. configs/quick.toml.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config value, e.g. --set dagger.iterations=1 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Run directory (default: {runs_dir}/{name}); given again, the run resumes.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Node id of the learner (its parameters are at params/{id}/*).
    #[arg(long, default_value = "learner")]
    pub id: String,
    /// Also record the run's frames, states and actions into this MCAP file (as `equibridge
    /// record` would).
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// With --record, also serve the run live to Foxglove on this port (ws://127.0.0.1:PORT).
    #[arg(long, value_name = "PORT", requires = "record")]
    pub live: Option<u16>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

pub async fn run(args: RunArgs, external: bool) -> Result<()> {
    let cfg = ExperimentConfig::load(args.config.as_deref(), &args.set)?;
    let dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(&cfg.runs_dir).join(&cfg.name));
    if cfg.threads > 0 {
        tch::set_num_threads(cfg.threads);
    }
    let device = learner::model::device::resolve(cfg.device)?;
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let t0 = std::time::Instant::now();

    // Embedded simulators: their own tasks on this session, reached only through Zenoh keys.
    let sims = if external {
        serve::SimTasks::default()
    } else {
        embedded_sims(&cfg, &session, &ks)?
    };

    let recorder = match &args.record {
        Some(path) => Some(Recorder::start(&session, &ks, path, args.live).await?),
        None => None,
    };
    let params = learner_params(&cfg)?;
    let node = NodeId::new(args.id.clone())?;
    let _param_server = bridge::params::serve(&session, &ks, &node, params.clone()).await?;
    let _token = bridge::discovery::announce(&session, &ks, bridge::Role::Learner, &node).await?;
    let mut exp = Experiment::new(
        cfg.clone(),
        dir.clone(),
        session.clone(),
        ks,
        device,
        params,
    )?;
    for &family in &cfg.families {
        exp.run_family(family)
            .await
            .with_context(|| format!("{family} experiment"))?;
    }
    let results = exp.finish()?;

    let invocations = match exp.invocations() {
        1 => String::new(),
        n => format!(
            " over {n} invocations, this one {:.0} s",
            t0.elapsed().as_secs_f64()
        ),
    };
    let notes = vec![format!(
        "Wall time {:.0} s{invocations} on {} ({}), {} simulators: {}.",
        exp.wall_s(),
        if device == tch::Device::Cpu {
            "CPU".to_string()
        } else {
            format!("{device:?}")
        },
        format!("{} torch threads", tch::get_num_threads()),
        if external { "external" } else { "embedded" },
        if external {
            "discovered on the bridge".to_string()
        } else {
            format!("{} per family", cfg.sims.per_family)
        }
    )];
    if let Some(r) = recorder {
        r.stop().await?;
    }
    let md = report::write_run_report(&dir, &results, &notes, device)?;
    if let Err(e) = sims.stop().await {
        tracing::warn!("embedded simulators: {e:#}");
    }
    println!("{md}");
    println!(
        "Run directory: {}  (results.json, report.md, *.png, config.toml, data/, models/)",
        dir.display()
    );
    Ok(())
}

/// The config's simulators, `sims.per_family` per family, served as tasks on `session`.
fn embedded_sims(
    cfg: &ExperimentConfig,
    session: &zenoh::Session,
    ks: &bridge::KeySpace,
) -> Result<serve::SimTasks> {
    let mut sims = serve::SimTasks::default();
    for &family in &cfg.families {
        for i in 0..cfg.sims.per_family {
            let id = NodeId::new(format!("emb-{family}-{i}"))?;
            let rig = serve::rig(
                family,
                cfg.sims.camera_offset,
                Some(cfg.model.width() as u32),
                Some(cfg.model.height() as u32),
                cfg.sims.labels,
            );
            let mut ac = AdapterConfig::new(id, worlds::default_speed(family), rig);
            ac.action_deadline = Duration::from_millis(cfg.sims.deadline_ms);
            sims.spawn(session, ks, family, ac)?;
        }
    }
    Ok(sims)
}

/// The run's own recorder, a task on its session until the run ends.
struct Recorder {
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<record::RecordSummary, record::RecordError>>,
    path: PathBuf,
}

impl Recorder {
    async fn start(
        session: &zenoh::Session,
        ks: &bridge::KeySpace,
        path: &std::path::Path,
        live: Option<u16>,
    ) -> Result<Self> {
        let sink =
            crate::recording::with_live(record::McapSink::create(path)?, live, "127.0.0.1").await?;
        let (stop, rx) = tokio::sync::oneshot::channel::<()>();
        let (session, ks) = (session.clone(), ks.clone());
        let task = tokio::spawn(async move {
            let cfg = record::RecorderConfig::default();
            record::record(&session, &ks, sink, &cfg, async {
                let _ = rx.await;
            })
            .await
        });
        Ok(Recorder {
            stop,
            task,
            path: path.to_path_buf(),
        })
    }

    async fn stop(self) -> Result<()> {
        let _ = self.stop.send(());
        let summary = self.task.await.context("recorder task")??;
        tracing::info!(file = %self.path.display(), "recorded: {summary}");
        Ok(())
    }
}
