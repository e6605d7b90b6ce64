//! `equibridge record` and `equibridge replay`: MCAP recordings of the bridge, and a recording
//! served back as a simulator (see the `record` crate).

use crate::serve::shutdown_signal;
use anyhow::{Context, Result};
use bridge::{NodeId, ZenohArgs};
use clap::Args;
use record::{McapSink, RecorderConfig, Recording, ReplaySim};
use sim::{Adapter, AdapterConfig};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Args)]
pub struct RecordArgs {
    /// The MCAP file to write.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Which simulators, as a key expression chunk over their ids: `*` (all), `ground-*`, `h-0`.
    #[arg(long, default_value = "*")]
    pub sims: String,
    /// Stop after this many seconds (default: at Ctrl-C or SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Leave the learner's actions out.
    #[arg(long)]
    pub no_actions: bool,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

#[derive(Args)]
pub struct ReplayArgs {
    /// The recording (`equibridge record`, `equibridge run --record`).
    pub file: PathBuf,
    /// The recorded simulator to serve (needed when the file holds several).
    #[arg(long)]
    pub sim: Option<String>,
    /// Node id on the bridge. Default: replay-{pid}.
    #[arg(long)]
    pub id: Option<String>,
    /// Print what the file holds and exit.
    #[arg(long)]
    pub list: bool,
    /// Serve at the recorded rate (free-running) instead of as fast as the learner answers.
    #[arg(long)]
    pub realtime: bool,
    /// Lockstep action deadline, ms.
    #[arg(long = "action-deadline-ms", default_value_t = 1000)]
    pub deadline_ms: u64,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

pub async fn record(args: RecordArgs) -> Result<()> {
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let sink = McapSink::create(&args.out)?;
    let cfg = RecorderConfig {
        sims: args.sims.clone(),
        actions: !args.no_actions,
        ..Default::default()
    };
    let stop = async {
        match args.duration {
            Some(s) => tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs_f64(s.max(0.0))) => {}
                _ = shutdown_signal() => {}
            },
            None => shutdown_signal().await,
        }
    };
    tracing::info!(file = %args.out.display(), sims = args.sims, "recording");
    let summary = record::record(&session, &ks, sink, &cfg, stop).await?;
    println!("{}: {summary}", args.out.display());
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing session: {e}"))?;
    Ok(())
}

/// Reads a recording, naming the file in every error, and warns about a cut.
pub fn open_recording(path: &std::path::Path) -> Result<Recording> {
    let rec = Recording::open(path)?;
    if let Some(at) = rec.truncated_at {
        tracing::warn!(
            file = %path.display(),
            "the recording ends early, at byte {at} (a recorder stopped without closing it); read up to there"
        );
    }
    Ok(rec)
}

pub async fn replay(args: ReplayArgs) -> Result<()> {
    let rec = tokio::task::block_in_place(|| open_recording(&args.file))?;
    if args.list {
        print!("{}", describe(&rec));
        return Ok(());
    }
    let sim = ReplaySim::new(&rec, args.sim.as_deref())?;
    drop(rec);
    let info = sim.recorded_info().clone();
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let id = args
        .id
        .clone()
        .unwrap_or_else(|| format!("replay-{}", std::process::id()));
    let mut cfg = AdapterConfig::new(NodeId::new(id)?, 1.0, sim.rig());
    cfg.lockstep = !args.realtime;
    cfg.action_deadline = Duration::from_millis(args.deadline_ms);
    cfg.takeover_s = info.episode.takeover_s;
    cfg.max_steps = info.episode.max_steps;
    tracing::info!(
        file = %args.file.display(),
        recorded = info.sim_id,
        routes = sim.routes().len(),
        "serving a recording"
    );
    let adapter = Adapter::new(session.clone(), ks, Box::new(sim), cfg)?;
    adapter
        .run(shutdown_signal())
        .await
        .context("replay adapter")?;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing session: {e}"))?;
    Ok(())
}

/// A listing of a recording: its simulators and episodes.
pub fn describe(rec: &Recording) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "{}: {} messages", rec.path.display(), rec.messages);
    if let Some(at) = rec.truncated_at {
        let _ = writeln!(s, "  cut short at byte {at}: read up to there");
    }
    for (id, info) in &rec.sims {
        let cams: Vec<&str> = info.cameras.iter().map(|c| c.name.as_str()).collect();
        let _ = writeln!(
            s,
            "  {id}: {} {} ({}), {}×{} {:?}, cameras {}",
            info.family,
            info.simulator,
            info.episode.themes.join("/"),
            info.image.width,
            info.image.height,
            info.image.encoding,
            cams.join(",")
        );
        for e in rec.episodes.iter().filter(|e| &e.sim_id == id) {
            let route = e.route.as_ref().map_or("untagged".to_string(), |r| {
                format!("route {} {}", r.seed, r.theme)
            });
            let _ = writeln!(
                s,
                "    episode {}: {route}, {} steps{}, cameras {}",
                e.episode,
                e.steps.len(),
                if e.is_whole() { "" } else { " (incomplete)" },
                e.cameras().join(",")
            );
        }
    }
    s
}
