//! `equibridge dataset`: look into, check, and train a representation on a dataset directory.

use anyhow::{bail, Context, Result};
use clap::Subcommand;

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Sample count, chunks, cameras and simulators of a dataset (torn chunks are reported).
    Info { dir: std::path::PathBuf },
    /// Check a dataset: chunk CRCs and shapes, whole episodes with consecutive steps, no
    /// episode or job stored twice, finite actions, registered rigs. Exits 1 on any problem.
    Verify { dir: std::path::PathBuf },
    /// Train a representation on a dataset as `run` does (model, loss, training and map-fit
    /// settings of the experiment config) and measure it: gradient shares per loss term, the
    /// viewpoint probe, the decoder's error, learned against translation maps. Writes
    /// `OUT/models/rep-<family>-<theme>-s<seed>{.ot,-diagnostics.json}`.
    Representation {
        dir: std::path::PathBuf,
        /// Experiment preset (TOML), e.g. configs/quick.toml.
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// Override a config value, e.g. --set representation.train.epochs=10 (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Output directory (its checkpoints/ let a second call resume).
        #[arg(long, short)]
        out: std::path::PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

pub fn run(op: DatasetCommand) -> Result<()> {
    match op {
        DatasetCommand::Representation {
            dir,
            config,
            set,
            out,
            seed,
        } => representation_cmd(&dir, config.as_deref(), &set, &out, seed),
        DatasetCommand::Verify { dir } => {
            let d = learner::Dataset::open(&dir)
                .with_context(|| format!("opening {}", dir.display()))?;
            let r = d.verify();
            println!("chunks: {}", r.chunks);
            println!("samples: {}", r.samples);
            for p in &r.problems {
                println!("problem: {p}");
            }
            if !r.problems.is_empty() {
                bail!("{}: {} problem(s)", dir.display(), r.problems.len());
            }
            println!("clean");
            Ok(())
        }
        DatasetCommand::Info { dir } => {
            let d = learner::Dataset::open(&dir)
                .with_context(|| format!("opening {}", dir.display()))?;
            let spec = d.spec();
            println!("samples: {}", d.len());
            println!("chunks: {}", d.chunk_count());
            println!(
                "cameras: {:?} at {}x{}",
                spec.camera_names, spec.width, spec.height
            );
            println!(
                "simulators: {:?}",
                d.sims().map(|s| s.sim_id.as_str()).collect::<Vec<_>>()
            );
            Ok(())
        }
    }
}

fn representation_cmd(
    dir: &std::path::Path,
    config: Option<&std::path::Path>,
    set: &[String],
    out: &std::path::Path,
    seed: u64,
) -> Result<()> {
    let cfg = learner::experiment::config::ExperimentConfig::load(config, set)?;
    if cfg.threads > 0 {
        tch::set_num_threads(cfg.threads);
    }
    let device = learner::model::device::resolve(cfg.device)?;
    let data = learner::Dataset::open(dir).with_context(|| format!("opening {}", dir.display()))?;
    let family: bridge::wire::Family = data
        .spec()
        .family
        .as_deref()
        .context("the dataset does not record its family")?
        .parse()
        .map_err(anyhow::Error::msg)?;
    let theme = data
        .metas()
        .next()
        .map(|m| m.theme.clone())
        .context("the dataset is empty")?;
    learner::experiment::train_representation_stage(
        &cfg, out, device, family, &theme, seed, &data,
    )?;
    println!(
        "{}",
        learner::experiment::representation_path(out, family, &theme, seed).display()
    );
    Ok(())
}
