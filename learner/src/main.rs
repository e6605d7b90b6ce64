//! `equibridge`: the command line. Every subcommand takes the shared Zenoh flags.

mod cli_bench;
mod cli_fuzz;
mod cli_run;
mod cli_sim;

use anyhow::{bail, Context, Result};
use bridge::params;
use bridge::ZenohArgs;
use clap::{Parser, Subcommand};
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "equibridge",
    version,
    about = "Equivariant imitation learning across simulators over Zenoh"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole experiment: embedded simulators (unless --external), learner, report.
    Run {
        #[command(flatten)]
        args: cli_run::RunArgs,
        /// Use the simulators found on the bridge instead of starting embedded ones.
        #[arg(long)]
        external: bool,
    },
    /// Only the learner: the experiment on the simulators found on the bridge.
    Learn(cli_run::RunArgs),
    /// Serve built-in simulators over the bridge (or `sim snapshot` to look at a rig).
    Sim(cli_sim::SimArgs),
    /// Benchmarks: print figures, assert nothing.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Inspect a dataset directory.
    Dataset {
        #[command(subcommand)]
        op: DatasetCommand,
    },
    /// Read or change live parameters of any node.
    Params {
        #[command(subcommand)]
        op: ParamsCommand,
    },
    /// A Zenoh router and nothing else, for simulators and learners on several machines
    /// (listens on tcp/[::]:7447, every interface, unless -l, -c or --cfg say otherwise).
    Router {
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Mutated messages against the decoders, or against a running simulator.
    Fuzz {
        #[command(subcommand)]
        what: cli_fuzz::FuzzCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Protocol cost on top of Zenoh: raw puts vs FrameBundle, round-trip latency.
    Bridge {
        #[arg(long, default_value_t = 5000)]
        messages: u64,
        #[arg(long, default_value_t = 2000)]
        round_trips: usize,
        /// Also run with Zenoh shared memory (both sessions in this process).
        #[arg(long)]
        shm: bool,
    },
    /// Camera frames/s of the built-in renderer per family and theme.
    Render {
        /// Seconds spent per case and thread setting.
        #[arg(long, default_value_t = 2.0)]
        seconds: f32,
    },
    /// Representation and policy learning throughput, inference latency.
    Train {
        /// cpu, cuda or auto.
        #[arg(long, default_value = "auto")]
        device: String,
        /// Cameras per sample (3 ground, 5 flying).
        #[arg(long, default_value_t = 3)]
        cameras: usize,
        #[arg(long, default_value_t = 5)]
        repr_steps: usize,
        /// Training batch (the paper's 64).
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// torch intra-op threads (default: libtorch's choice, one per core).
        #[arg(long)]
        threads: Option<i32>,
        /// Models to measure: pilotnet, quick (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "pilotnet,quick")]
        variants: Vec<learner::Variant>,
        /// Also time every layer alone (forward + backward) against its counted FLOPs.
        #[arg(long)]
        layers: bool,
        /// Lay the per-layer timings' activations and weights out in NHWC.
        #[arg(long)]
        channels_last: bool,
        /// Print the figures as JSON (for scripts/bench-pytorch).
        #[arg(long)]
        json: bool,
    },
    /// The closed loop: N built-in simulators in lockstep, one learner answering every step
    /// with batched policy inference; steps/s and frame → action latency.
    Loop(cli_bench::LoopArgs),
}

#[derive(Subcommand)]
enum DatasetCommand {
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

#[derive(Subcommand)]
enum ParamsCommand {
    /// Print parameters: `NODE/NAME`, `NODE` (all of a node), `*/NAME`, or `*`.
    Get {
        #[arg(default_value = "*")]
        selector: String,
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Set `NODE/NAME` to VALUE (validated by the node).
    Set {
        target: String,
        value: String,
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn")
    });
    // Colour only on a terminal: logs redirected to a file or a pipe stay plain text.
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

/// Errors end the process with one message (the chain of causes on one line) and exit code
/// 1, never with a stack trace, whatever `RUST_BACKTRACE` says.
fn main() -> std::process::ExitCode {
    learner::alloc::keep_freed_memory();
    match run_cli() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run_cli() -> Result<()> {
    init_tracing();
    let cli = Cli::parse();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let out = rt.block_on(async move {
        match cli.command {
            Command::Run { args, external } => cli_run::run(args, external).await,
            Command::Learn(args) => cli_run::run(args, true).await,
            Command::Sim(args) => cli_sim::run(args).await,
            Command::Bench { what } => bench(what).await,
            Command::Params { op } => params_cmd(op).await,
            Command::Fuzz { what } => cli_fuzz::run(what).await,
            Command::Router { zenoh } => router(zenoh).await,
            Command::Dataset {
                op:
                    DatasetCommand::Representation {
                        dir,
                        config,
                        set,
                        out,
                        seed,
                    },
            } => representation_cmd(&dir, config.as_deref(), &set, &out, seed),
            Command::Dataset {
                op: DatasetCommand::Verify { dir },
            } => {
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
            Command::Dataset {
                op: DatasetCommand::Info { dir },
            } => {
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
    });
    // An embedded simulator stuck inside a step (rendering, in `block_in_place`) would keep the
    // runtime's drop waiting for it forever, and a learner that has already failed with a clear
    // error would never exit. Give blocking work a moment, then leave it behind.
    rt.shutdown_timeout(Duration::from_secs(5));
    out
}

fn representation_cmd(
    dir: &std::path::Path,
    config: Option<&std::path::Path>,
    set: &[String],
    out: &std::path::Path,
    seed: u64,
) -> Result<()> {
    let cfg = learner::experiment::ExperimentConfig::load(config, set)?;
    if cfg.threads > 0 {
        tch::set_num_threads(cfg.threads);
    }
    let device = learner::parse_device(&cfg.device)?;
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
    learner::dagger::train_representation_stage(&cfg, out, device, family, &theme, seed, &data)?;
    println!(
        "{}",
        learner::dagger::representation_path(out, family, &theme, seed).display()
    );
    Ok(())
}

async fn bench(what: BenchCommand) -> Result<()> {
    match what {
        BenchCommand::Bridge {
            messages,
            round_trips,
            shm,
        } => {
            let mut cfg = bridge::bench::BenchConfig {
                messages,
                round_trips,
                ..Default::default()
            };
            println!("{}", bridge::bench::run(&cfg).await?);
            if shm {
                cfg.shared_memory = true;
                println!("\n{}", bridge::bench::run(&cfg).await?);
            }
        }
        BenchCommand::Loop(args) => cli_bench::run(args).await?,
        BenchCommand::Render { seconds } => {
            let report =
                tokio::task::spawn_blocking(move || sim_adapters::bench_render(seconds)).await?;
            println!("{report}");
        }
        BenchCommand::Train {
            device,
            cameras,
            repr_steps,
            batch,
            threads,
            variants,
            layers,
            channels_last,
            json,
        } => {
            let device = learner::parse_device(&device)?;
            let opts = learner::benchmarks::BenchOptions {
                device,
                n_cams: cameras,
                n_actions: if cameras == 5 { 2 } else { 1 },
                repr_steps,
                batch,
                threads,
                variants,
                layers,
                channels_last,
                ..Default::default()
            };
            let report =
                tokio::task::spawn_blocking(move || learner::benchmarks::run_benchmarks(&opts))
                    .await??;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{report}");
                if let Some((faults, sys)) = learner::alloc::process_faults() {
                    let kept = learner::alloc::keeps_freed_memory();
                    println!(
                        "process: {faults} minor page faults, {sys:.1} s system time; allocator: {}",
                        if kept {
                            "freed memory kept (learner::alloc)"
                        } else {
                            "glibc defaults"
                        }
                    );
                }
            }
        }
    }
    Ok(())
}

/// Zenoh's own router defaults apply (listening on `tcp/[::]:7447`, every interface) unless
/// the flags or the file say otherwise.
async fn router(mut z: ZenohArgs) -> Result<()> {
    if z.mode.is_none() {
        z.mode = Some("router".into());
    }
    let listen = z
        .to_config()?
        .get_json("listen/endpoints")
        .unwrap_or_default();
    let session = z.open().await.context("starting the router")?;
    tracing::info!(zid = %session.zid(), listen, prefix = %z.prefix, "router ready");
    println!("router {} listening on {listen}", session.zid());
    cli_sim::shutdown_signal().await;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    Ok(())
}

async fn params_cmd(op: ParamsCommand) -> Result<()> {
    match op {
        ParamsCommand::Get {
            selector,
            timeout_ms,
            zenoh,
        } => {
            let ks = zenoh.key_space()?;
            let session = zenoh.open().await?;
            let sel = ks.param_selector(&selector)?;
            let replies = params::get(&session, &sel, Duration::from_millis(timeout_ms)).await?;
            for r in replies {
                println!(
                    "{}/{} = {}    # {:?}, {}",
                    r.node, r.name, r.value, r.kind, r.description
                );
            }
        }
        ParamsCommand::Set {
            target,
            value,
            timeout_ms,
            zenoh,
        } => {
            let ks = zenoh.key_space()?;
            let Some((node, name)) = target.split_once('/') else {
                bail!("expected NODE/NAME, got {target:?}");
            };
            let node = bridge::NodeId::new(node)?;
            let session = zenoh.open().await?;
            let r = params::set(
                &session,
                &ks,
                &node,
                name,
                params::parse_value(&value),
                Duration::from_millis(timeout_ms),
            )
            .await
            .with_context(|| format!("setting {target}"))?;
            println!("{}/{} = {}", r.node, r.name, r.value);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenoh_and_experiment_configs_are_separate_flags_on_run_and_learn() {
        for sub in ["run", "learn"] {
            let cli =
                Cli::try_parse_from(["equibridge", sub, "-c", "z.json5", "--config", "q.toml"])
                    .unwrap_or_else(|e| panic!("{sub}: {e}"));
            let args = match cli.command {
                Command::Run { args, .. } | Command::Learn(args) => args,
                _ => panic!("parsed as another subcommand"),
            };
            assert_eq!(args.config.as_deref(), Some(std::path::Path::new("q.toml")));
            assert_eq!(
                args.zenoh.config.as_deref(),
                Some(std::path::Path::new("z.json5"))
            );
        }
        // `--external` belongs to `run` alone.
        assert!(Cli::try_parse_from(["equibridge", "learn", "--external"]).is_err());
        assert!(Cli::try_parse_from(["equibridge", "run", "--external"]).is_ok());
    }
}
