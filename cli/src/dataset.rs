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
    /// Compare two datasets sample by sample: images, actions, label corrections and every
    /// field of the samples' records but the simulator's id and episode counter (so a dataset
    /// collected from a replay can be checked against the live one). Exits 1 at a difference.
    Diff {
        a: std::path::PathBuf,
        b: std::path::PathBuf,
    },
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
    /// How a saved representation's maps out of the center camera carry into another dataset
    /// (another theme, routes or simulator): the shift ratio ‖M(Z_c) − Z_j‖² /
    /// ‖Z_c − Z_j‖² per camera of the learned and translation maps, raw and carried by each
    /// alignment, on the whole target and per route, as a run's report measures them on its
    /// policy theme (the maps on the embeddings; not a feature-space warp).
    Transfer {
        /// The target dataset the maps are measured on.
        dir: std::path::PathBuf,
        /// The representation (`models/rep-*.ot` of a run or of `dataset representation`).
        #[arg(long)]
        model: std::path::PathBuf,
        /// The dataset the representation was trained on (its translation map and moments).
        #[arg(long)]
        source: std::path::PathBuf,
        /// Experiment preset (TOML) the representation was trained with (its model settings).
        #[arg(long)]
        config: Option<std::path::PathBuf>,
        /// Override a config value (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Also fit feature-space maps on the source (`representation.warp_layer`, `warp_form`,
        /// `map_fit`) and measure them on the target as fitted, in the row `warp`.
        #[arg(long)]
        feature_maps: bool,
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
        DatasetCommand::Transfer {
            dir,
            model,
            source,
            config,
            set,
            feature_maps,
        } => transfer_cmd(
            &dir,
            (&model, &source),
            config.as_deref(),
            &set,
            feature_maps,
        ),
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
        DatasetCommand::Diff { a, b } => {
            let open = |d: &std::path::Path| {
                learner::Dataset::open(d).with_context(|| format!("opening {}", d.display()))
            };
            let (da, db) = (open(&a)?, open(&b)?);
            match first_difference(&da, &db) {
                None => {
                    println!("equal: {} samples", da.len());
                    Ok(())
                }
                Some(d) => bail!("{} and {} differ: {d}", a.display(), b.display()),
            }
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
            let cte: Vec<f64> = d
                .metas()
                .map(|m| f64::from(m.cross_track_error.abs()))
                .collect();
            if !cte.is_empty() {
                println!(
                    "cross-track error: mean {:.4} m, max {:.4} m",
                    cte.iter().sum::<f64>() / cte.len() as f64,
                    cte.iter().copied().fold(0.0, f64::max)
                );
            }
            Ok(())
        }
    }
}

/// The experiment config of `config` with `set` applied, its thread count in force, and its
/// device.
fn experiment_config(
    config: Option<&std::path::Path>,
    set: &[String],
) -> Result<(learner::experiment::config::ExperimentConfig, tch::Device)> {
    let cfg = learner::experiment::config::ExperimentConfig::load(config, set)?;
    if cfg.threads > 0 {
        tch::set_num_threads(cfg.threads);
    }
    let device = learner::model::device::resolve(cfg.device)?;
    Ok((cfg, device))
}

fn representation_cmd(
    dir: &std::path::Path,
    config: Option<&std::path::Path>,
    set: &[String],
    out: &std::path::Path,
    seed: u64,
) -> Result<()> {
    let (cfg, device) = experiment_config(config, set)?;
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

fn transfer_cmd(
    dir: &std::path::Path,
    (model, source): (&std::path::Path, &std::path::Path),
    config: Option<&std::path::Path>,
    set: &[String],
    feature_maps: bool,
) -> Result<()> {
    let (cfg, device) = experiment_config(config, set)?;
    let open = |d: &std::path::Path| {
        learner::Dataset::open(d).with_context(|| format!("opening {}", d.display()))
    };
    let (src, target) = (open(source)?, open(dir)?);
    let m = learner::experiment::measure_map_transfer(
        &cfg,
        model,
        (&src, &target),
        feature_maps,
        device,
    )?;
    println!(
        "shift ratio ‖M(Z_c) − Z_j‖² / ‖Z_c − Z_j‖² (1: no better than no change), {} samples of {}",
        target.len(),
        dir.display()
    );
    println!(
        "center camera's per-dimension spread, target / source: {:.2} (mean over dimensions)",
        m.spread_ratio
    );
    for (cam, g) in m.cameras.iter().zip(&m.geometry) {
        println!(
            "{cam}: mean ‖Z_j − Z_c‖ source {:.3}, target {:.3} (×{:.2}); the source's mean shift stretched ×{:.2} by center-moments",
            g.shift_source,
            g.shift_target,
            g.shift_target / g.shift_source.max(1e-12),
            g.moments_stretch
        );
    }
    print_transfer_table("whole target", &m.cameras, &m.whole);
    for (route, n, maps) in &m.by_route {
        print_transfer_table(&format!("route {route} ({n} samples)"), &m.cameras, maps);
    }
    Ok(())
}

/// One table: a row per map, a column per camera (ratio, cos, length).
fn print_transfer_table(
    title: &str,
    cameras: &[String],
    maps: &learner::experiment::MapAgreements,
) {
    println!("\n{title}");
    let width = maps.iter().map(|(n, _)| n.len()).max().unwrap_or(0).max(3);
    print!("{:width$}", "map");
    for c in cameras {
        print!("  {c:>22}");
    }
    println!();
    for (name, agreements) in maps {
        print!("{name:width$}");
        for a in agreements {
            let cell = format!("{:.2} (cos {:.2}, ×{:.2})", a.ratio, a.cos, a.length);
            print!("  {cell:>22}");
        }
        println!();
    }
}

/// Where `a` and `b` first differ, ignoring which simulator (and its episode counter)
/// produced the samples.
fn first_difference(a: &learner::Dataset, b: &learner::Dataset) -> Option<String> {
    let (sa, sb) = (a.spec(), b.spec());
    if sa.camera_names != sb.camera_names || (sa.width, sa.height) != (sb.width, sb.height) {
        return Some(format!(
            "rigs {:?} {}x{} and {:?} {}x{}",
            sa.camera_names, sa.width, sa.height, sb.camera_names, sb.width, sb.height
        ));
    }
    if a.len() != b.len() {
        return Some(format!("{} and {} samples", a.len(), b.len()));
    }
    for i in 0..a.len() {
        let (ma, mb) = (a.meta(i), b.meta(i));
        let key = |m: &learner::data::dataset::SampleMeta| {
            (
                m.step,
                m.cross_track_error.to_bits(),
                m.driver,
                m.intervening,
                m.dagger_iteration,
                m.theme.clone(),
                m.route,
                m.job.clone(),
            )
        };
        if key(ma) != key(mb) {
            return Some(format!("sample {i}: records {ma:?} and {mb:?}"));
        }
        if a.action(i) != b.action(i) {
            return Some(format!(
                "sample {i}: actions {:?} and {:?}",
                a.action(i),
                b.action(i)
            ));
        }
        for cam in 0..sa.n_cams() {
            if a.image(i, cam) != b.image(i, cam) {
                return Some(format!(
                    "sample {i}: camera {} images",
                    sa.camera_names[cam]
                ));
            }
            if a.label_correction(i, cam).ok() != b.label_correction(i, cam).ok() {
                return Some(format!(
                    "sample {i}: camera {} label corrections",
                    sa.camera_names[cam]
                ));
            }
        }
    }
    None
}
