//! `equibridge run` / `equibridge learn`: the whole experiment, with embedded simulators
//! started in-process (still talking only Zenoh to the learner) unless `--external`.

use crate::serve;
use anyhow::{Context, Result};
use bridge::wire::Family;
use bridge::{NodeId, ZenohArgs};
use clap::Args;
use learner::experiment::config::ExperimentConfig;
use learner::experiment::{learner_params, representation_name, representation_path, Experiment};
use learner::model::RepresentationModel;
use learner::{report, Dataset};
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
    let mut sims = serve::SimTasks::new();
    if !external {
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
                sims.spawn(&session, &ks, family, ac)?;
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
    let mut family_notes = Vec::new();
    for &family in &cfg.families {
        let name = representation_name(family, &cfg.themes.of(family).representation, cfg.seeds[0]);
        if let Some(n) = report::diagnostics_note(&dir, &name)? {
            family_notes.push((family, n));
        }
        let policy_data = dir
            .join("data")
            .join(format!("{family}-{}", cfg.themes.of(family).policy));
        if let Some(n) = Dataset::open(&policy_data)
            .ok()
            .and_then(|d| report::labels_note(&d))
        {
            family_notes.push((
                family,
                format!(
                    "{n} Embedded simulators were started with `sims.labels = \"{}\"`.",
                    cfg.sims.labels.as_str()
                ),
            ));
        }
        report::plot_cte(&dir, &results, family)?;
        report::plot_trajectories(&dir, &results, family)?;
        match reconstructions(&dir, &cfg, family, device) {
            Ok(Some(r)) => family_notes.push((
                family,
                format!(
                    "Reconstructions on `{}` images, the representation's own theme; the decoder's error on real center \
                     images is {r:.2} of their spread (1: no better than decoding the mean image).",
                    cfg.themes.of(family).representation
                ),
            )),
            Ok(None) => {}
            Err(e) => tracing::warn!(family = %family, "reconstruction plot skipped: {e:#}"),
        }
    }
    let md = report::write_report(&dir, &results, &notes, &family_notes)?;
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

/// The reconstruction plot of `family`'s first representation, on the data it was trained on
/// (where its maps and decoder can be judged); returns the decoder's error ratio.
fn reconstructions(
    dir: &std::path::Path,
    cfg: &ExperimentConfig,
    family: Family,
    device: tch::Device,
) -> Result<Option<f64>> {
    let th = cfg.themes.of(family);
    let data = Dataset::open(
        dir.join("data")
            .join(format!("{family}-{}", th.representation)),
    )?;
    let mut model = RepresentationModel::new(&cfg.model, data.spec().n_cams(), device)?;
    model.load(&representation_path(
        dir,
        family,
        &th.representation,
        cfg.seeds[0],
    ))?;
    Ok(report::plot_reconstructions(dir, family, &model, &data, 4)?)
}
