//! The commands a simulator host needs, shared by `equibridge` and `equibridge-sim`: serve
//! built-in simulators, live parameters, a router, fuzzing, the bridge and renderer
//! benchmarks. Nothing here links libtorch.

use crate::{fuzz, recording, serve};
use anyhow::{bail, Context, Result};
use bridge::params;
use bridge::ZenohArgs;
use clap::Subcommand;
use std::time::Duration;

#[derive(Subcommand)]
pub enum HostCommand {
    /// Serve built-in simulators over the bridge (or `sim snapshot` to look at a rig).
    Sim(serve::SimArgs),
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
    /// Record simulators' frames, states and the learner's actions into an MCAP file.
    Record(recording::RecordArgs),
    /// Serve a recording as a simulator (open loop), or list what it holds.
    Replay(recording::ReplayArgs),
    /// Turn a folder of camera images and an action CSV (robot logs) into a recording.
    Import(recording::ImportArgs),
    /// Mutated messages against the decoders, or against a running simulator.
    Fuzz {
        #[command(subcommand)]
        what: fuzz::FuzzCommand,
    },
}

impl HostCommand {
    pub async fn run(self) -> Result<()> {
        match self {
            HostCommand::Sim(args) => serve::run(args).await,
            HostCommand::Params { op } => params_cmd(op).await,
            HostCommand::Router { zenoh } => router(zenoh).await,
            HostCommand::Fuzz { what } => fuzz::run(what).await,
            HostCommand::Record(args) => recording::record(args).await,
            HostCommand::Replay(args) => recording::replay(args).await,
            HostCommand::Import(args) => tokio::task::block_in_place(|| recording::import(args)),
        }
    }
}

/// Benchmarks that need no learner.
#[derive(Subcommand)]
pub enum HostBench {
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
}

impl HostBench {
    pub async fn run(self) -> Result<()> {
        println!("{}", crate::machine::describe());
        match self {
            HostBench::Bridge {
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
            HostBench::Render { seconds } => {
                let report =
                    tokio::task::spawn_blocking(move || worlds::bench_render(seconds)).await?;
                println!("{report}");
            }
        }
        Ok(())
    }
}

#[derive(Subcommand)]
pub enum ParamsCommand {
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
    serve::shutdown_signal().await;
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
