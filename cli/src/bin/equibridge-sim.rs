//! `equibridge-sim`: a simulator host's command line, built without libtorch
//! (`cargo install --path cli --no-default-features`): serve built-in simulators, live
//! parameters, a router, fuzzing, the bridge and renderer benchmarks.

use clap::{Parser, Subcommand};
use cli::host::{HostBench, HostCommand};

#[derive(Parser)]
#[command(
    name = "equibridge-sim",
    version,
    about = "Serve equibridge simulators over Zenoh (no learner, no libtorch)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once per process: its size does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    #[command(flatten)]
    Host(HostCommand),
    /// Benchmarks: print figures, assert nothing.
    Bench {
        #[command(subcommand)]
        what: HostBench,
    },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    cli::process::main_with(async move {
        match cli.command {
            Command::Host(h) => h.run().await,
            Command::Bench { what } => what.run().await,
        }
    })
}
