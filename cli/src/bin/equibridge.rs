//! `equibridge`: the whole command line (experiments, learner, datasets, benchmarks, and
//! everything `equibridge-sim` does). Every subcommand that joins a Zenoh session takes the
//! shared Zenoh flags.

use clap::{Parser, Subcommand};
use cli::{bench, compare, dataset, drive, host, run};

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
        args: run::RunArgs,
        /// Use the simulators found on the bridge instead of starting embedded ones.
        #[arg(long)]
        external: bool,
    },
    /// Only the learner: the experiment on the simulators found on the bridge.
    Learn(run::RunArgs),
    /// Benchmarks: print figures, assert nothing.
    Bench {
        #[command(subcommand)]
        what: bench::BenchCommand,
    },
    /// A trained policy drives the simulators on the bridge, or is exported (--export).
    Drive(drive::DriveArgs),
    /// Inspect a dataset directory.
    Dataset {
        #[command(subcommand)]
        op: dataset::DatasetCommand,
    },
    /// Two or more runs of one draw, setup by setup, paired per episode (no Zenoh).
    Compare(compare::CompareArgs),
    #[command(flatten)]
    Host(host::HostCommand),
}

fn main() -> std::process::ExitCode {
    // Parsing starts no thread; what follows must come before any does.
    let cli = Cli::parse();
    // Only the commands that answer a closed loop and train nothing: the shorter spin gives
    // `bench loop` a fifth more steps/s and costs representation training a fifth or more of
    // its speed (`learner::omp`). The process may be replaced by itself here.
    if matches!(
        cli.command,
        Command::Drive(_)
            | Command::Bench {
                what: bench::BenchCommand::Loop(_)
            }
    ) {
        learner::omp::limit_spinning();
    }
    // glibc's settings are only safe before other threads exist.
    learner::alloc::keep_freed_memory();
    cli::process::main_with(async move {
        match cli.command {
            Command::Run { args, external } => run::run(args, external).await,
            Command::Learn(args) => run::run(args, true).await,
            Command::Bench { what } => what.run().await,
            Command::Drive(args) => drive::run(args).await,
            Command::Dataset { op } => tokio::task::block_in_place(|| dataset::run(op)),
            Command::Compare(args) => tokio::task::block_in_place(|| compare::run(args)),
            Command::Host(h) => h.run().await,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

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
        // The host's commands and benchmarks are there too.
        assert!(Cli::try_parse_from(["equibridge", "sim", "--count", "2"]).is_ok());
        assert!(Cli::try_parse_from(["equibridge", "bench", "render"]).is_ok());
        assert!(Cli::try_parse_from(["equibridge", "compare", "runs/a"]).is_err());
        assert!(Cli::try_parse_from([
            "equibridge",
            "compare",
            "runs/a",
            "runs/b",
            "--family",
            "flying"
        ])
        .is_ok());
    }
}
