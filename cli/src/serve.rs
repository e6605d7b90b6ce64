//! `equibridge sim` (and `equibridge-sim sim`): serve N built-in simulators from this process, or write a rig snapshot.

use anyhow::{Context, Result};
use bridge::wire::Family;
use bridge::{NodeId, ZenohArgs};
use clap::{Args, Subcommand};
use sim::{Adapter, AdapterConfig};
use sim::{LabelSource, RigConfig};
use std::path::PathBuf;
use std::time::Duration;
use worlds::{default_rig, default_speed};

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SimArgs {
    #[command(subcommand)]
    pub sub: Option<SimSub>,
    #[command(flatten)]
    pub serve: ServeArgs,
}

#[derive(Subcommand)]
pub enum SimSub {
    /// Write a PNG of a whole camera rig, side by side.
    Snapshot(SnapshotArgs),
}

#[derive(Args)]
pub struct ServeArgs {
    /// ground or flying.
    #[arg(long, default_value = "ground")]
    pub family: Family,
    /// Simulators served by this process.
    #[arg(long, default_value_t = 1)]
    pub count: usize,
    /// Node id (with -0, -1 … appended when --count > 1). Default: {family}-{pid}.
    #[arg(long)]
    pub id: Option<String>,
    /// Forward speed, m/s (default: the family's).
    #[arg(long)]
    pub speed: Option<f32>,
    /// Lateral offset of the side cameras, m.
    #[arg(long)]
    pub camera_offset: Option<f32>,
    /// Label corrections declared per camera: `expert` (the simulator's expert response to
    /// the camera's displacement) or `paper` (the paper's constants).
    #[arg(long, default_value = "expert")]
    pub labels: LabelSource,
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub height: Option<u32>,
    /// Lockstep action deadline, ms (the `action_deadline_ms` parameter; the same flag as the
    /// Python adapters').
    #[arg(
        long = "action-deadline-ms",
        alias = "deadline-ms",
        default_value_t = 1000
    )]
    pub deadline_ms: u64,
    /// Run in real time with the latest action instead of lockstep.
    #[arg(long)]
    pub free_running: bool,
    /// Default episode length, steps.
    #[arg(long, default_value_t = 600)]
    pub max_steps: u32,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

#[derive(Args)]
pub struct SnapshotArgs {
    #[arg(long, default_value = "ground")]
    pub family: Family,
    /// rural or urban (ground), park or city (flying); default: the family's first.
    #[arg(long)]
    pub theme: Option<String>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Where along the route, in [0, 1].
    #[arg(long, default_value_t = 0.1)]
    pub progress: f32,
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub height: Option<u32>,
    /// Pixel scale of the PNG.
    #[arg(long, default_value_t = 2)]
    pub scale: u32,
    #[arg(long, short)]
    pub out: PathBuf,
}

pub fn rig(
    family: Family,
    offset: Option<f32>,
    width: Option<u32>,
    height: Option<u32>,
    labels: LabelSource,
) -> RigConfig {
    let d = default_rig(family);
    RigConfig {
        camera_offset: offset.unwrap_or(d.camera_offset),
        width: width.unwrap_or(d.width),
        height: height.unwrap_or(d.height),
        labels,
    }
}

pub async fn run(args: SimArgs) -> Result<()> {
    match args.sub {
        Some(SimSub::Snapshot(s)) => {
            let theme = s.theme.clone().unwrap_or_else(|| match s.family {
                Family::Ground => "rural".into(),
                Family::Flying => "park".into(),
            });
            let r = rig(s.family, None, s.width, s.height, LabelSource::Expert);
            worlds::write_rig_snapshot(&s.out, s.family, &theme, s.seed, s.progress, &r, s.scale)
                .with_context(|| format!("writing {}", s.out.display()))?;
            println!("{}", s.out.display());
            Ok(())
        }
        None => serve(args.serve).await,
    }
}

/// Builds the adapters of `args` on one session; used by `sim` and by `run`'s embedded sims.
pub async fn serve(args: ServeArgs) -> Result<()> {
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let base = args
        .id
        .clone()
        .unwrap_or_else(|| format!("{}-{}", args.family, std::process::id()));
    let mut sims = SimTasks::default();
    for i in 0..args.count.max(1) {
        let id = if args.count > 1 {
            format!("{base}-{i}")
        } else {
            base.clone()
        };
        let id = NodeId::new(id)?;
        let mut cfg = AdapterConfig::new(
            id,
            args.speed.unwrap_or(default_speed(args.family)),
            rig(
                args.family,
                args.camera_offset,
                args.width,
                args.height,
                args.labels,
            ),
        );
        cfg.lockstep = !args.free_running;
        cfg.action_deadline = Duration::from_millis(args.deadline_ms);
        cfg.max_steps = args.max_steps;
        sims.spawn(&session, &ks, args.family, cfg)?;
    }
    shutdown_signal().await;
    sims.stop().await?;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing session: {e}"))?;
    Ok(())
}

/// Built-in simulators served as tasks on one session until stopped; `sim` and `run`'s
/// embedded simulators both use it.
pub struct SimTasks {
    stop: tokio::sync::broadcast::Sender<()>,
    tasks: Vec<tokio::task::JoinHandle<Result<(), sim::AdapterError>>>,
}

impl Default for SimTasks {
    fn default() -> Self {
        SimTasks {
            stop: tokio::sync::broadcast::channel(1).0,
            tasks: Vec::new(),
        }
    }
}

impl SimTasks {
    /// Serves a built-in simulator of `family` with `cfg` until [`SimTasks::stop`]; returns
    /// its counters.
    pub fn spawn(
        &mut self,
        session: &zenoh::Session,
        ks: &bridge::KeySpace,
        family: Family,
        cfg: AdapterConfig,
    ) -> Result<std::sync::Arc<sim::AdapterStats>> {
        self.spawn_sim(session, ks, worlds::builtin(family, cfg.rig.clone()), cfg)
    }

    /// Serves any simulator with `cfg` until [`SimTasks::stop`]; returns its counters.
    pub fn spawn_sim(
        &mut self,
        session: &zenoh::Session,
        ks: &bridge::KeySpace,
        sim: Box<dyn sim::Simulator>,
        cfg: AdapterConfig,
    ) -> Result<std::sync::Arc<sim::AdapterStats>> {
        let adapter = Adapter::new(session.clone(), ks.clone(), sim, cfg)?;
        let stats = adapter.stats();
        let mut stop = self.stop.subscribe();
        self.tasks.push(tokio::spawn(adapter.run(async move {
            let _ = stop.recv().await;
        })));
        Ok(stats)
    }

    /// Stops every simulator and waits for it; the first error is returned.
    pub async fn stop(self) -> Result<()> {
        let _ = self.stop.send(());
        for t in self.tasks {
            t.await??;
        }
        Ok(())
    }
}

/// Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
}
