//! `equibridge run` / `equibridge learn`: the whole experiment, with embedded simulators
//! started in-process (still talking only Zenoh to the learner) unless `--external`.

use crate::cli_sim;
use anyhow::{Context, Result};
use bridge::wire::Family;
use bridge::{NodeId, ZenohArgs};
use clap::Args;
use learner::dagger::{learner_params, Experiment};
use learner::experiment::ExperimentConfig;
use learner::models::RepresentationModel;
use learner::{report, Dataset};
use sim_adapters::adapter::{Adapter, AdapterConfig};
use sim_adapters::RigConfig;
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
    /// Use the simulators found on the bridge instead of starting embedded ones.
    #[arg(long)]
    pub external: bool,
    /// Run directory (default: {runs_dir}/{name}); given again, the run resumes.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Node id of the learner (its parameters are at params/{id}/*).
    #[arg(long, default_value = "learner")]
    pub id: String,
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
    let device = learner::parse_device(&cfg.device)?;
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let t0 = std::time::Instant::now();

    // Embedded simulators: their own tasks on this session, reached only through Zenoh keys.
    let (stop_tx, _) = tokio::sync::broadcast::channel::<()>(1);
    let mut sims = Vec::new();
    if !external {
        for &family in &cfg.families {
            for i in 0..cfg.sims.per_family {
                let id = NodeId::new(format!("emb-{family}-{i}"))?;
                let d = sim_adapters::default_rig(family);
                let rig = RigConfig {
                    camera_offset: cfg.sims.camera_offset.unwrap_or(d.camera_offset),
                    width: cfg.model.width() as u32,
                    height: cfg.model.height() as u32,
                };
                let mut ac = AdapterConfig::new(id, sim_adapters::default_speed(family), rig.clone());
                ac.action_deadline = Duration::from_millis(cfg.sims.deadline_ms);
                let adapter = Adapter::new(
                    session.clone(),
                    ks.clone(),
                    sim_adapters::builtin(family, rig),
                    ac,
                )?;
                let mut stop = stop_tx.subscribe();
                sims.push(tokio::spawn(adapter.run(async move {
                    let _ = stop.recv().await;
                })));
            }
        }
    }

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

    let notes = vec![format!(
        "Wall time {:.0} s on {} ({}), {} simulators: {}.",
        t0.elapsed().as_secs_f64(),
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
    let md = report::write_report(&dir, &results, &notes)?;
    for &family in &cfg.families {
        report::plot_cte(&dir, &results, family)?;
        report::plot_trajectories(&dir, &results, family)?;
        if let Err(e) = reconstructions(&dir, &cfg, family, exp.device()) {
            tracing::warn!(family = %family, "reconstruction plot skipped: {e:#}");
        }
    }
    let _ = stop_tx.send(());
    for s in sims {
        let _ = s.await;
    }
    println!("{md}");
    println!(
        "Run directory: {}  (results.json, report.md, *.png, config.toml, data/, models/)",
        dir.display()
    );
    Ok(())
}

fn reconstructions(
    dir: &std::path::Path,
    cfg: &ExperimentConfig,
    family: Family,
    device: tch::Device,
) -> Result<()> {
    let th = cfg.themes.of(family);
    let data = Dataset::open(dir.join("data").join(format!("{family}-{}", th.policy)))?;
    let name = format!("{family}-{}-s{}", th.representation, cfg.seeds[0]);
    let mut model = RepresentationModel::new(&cfg.model, data.spec().n_cams(), device)?;
    model.load(&dir.join("models").join(format!("rep-{name}.ot")))?;
    report::plot_reconstructions(dir, family, &model, &data, 4)?;
    Ok(())
}
