//! `equibridge record` and `equibridge replay`: MCAP recordings of the bridge, and a recording
//! served back as a simulator (see the `record` crate).

use crate::serve::shutdown_signal;
use anyhow::{Context, Result};
use bridge::{NodeId, ZenohArgs};
use clap::Args;
use record::{McapSink, RecorderConfig, Recording, ReplaySim};
use sim::AdapterConfig;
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
    /// Also serve the channels live to Foxglove on this port (`ws://HOST:PORT`).
    #[arg(long, value_name = "PORT")]
    pub live: Option<u16>,
    /// The address the live view listens on.
    #[arg(long, default_value = "127.0.0.1")]
    pub live_host: String,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

#[derive(Args)]
pub struct ReplayArgs {
    /// The recording (`equibridge record`, `equibridge run --record`).
    pub file: PathBuf,
    /// Serve only this recorded simulator (default: one replay per recorded simulator, each
    /// serving the episodes of every recorded simulator with its rig).
    #[arg(long)]
    pub sim: Option<String>,
    /// Node id on the bridge (with --sim; default replay-{pid}), or the prefix of the ids
    /// (`{ID}-{recorded id}`; default `replay`).
    #[arg(long)]
    pub id: Option<String>,
    /// Print what the file holds and exit.
    #[arg(long)]
    pub list: bool,
    /// Draw an episode (its cameras at four steps and its trajectory) into this PNG and exit.
    #[arg(long, value_name = "PNG")]
    pub draw: Option<PathBuf>,
    /// The episode `--draw` draws (its number in `--list`; default: the first whole one).
    #[arg(long)]
    pub episode: Option<u64>,
    /// Serve at the recorded rate (free-running) instead of as fast as the learner answers.
    #[arg(long)]
    pub realtime: bool,
    /// Lockstep action deadline, ms.
    #[arg(long = "action-deadline-ms", default_value_t = 1000)]
    pub deadline_ms: u64,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

#[derive(Args)]
pub struct ImportArgs {
    /// The folder: one sub-folder of images per camera, sorted by name, and `actions.csv`
    /// (header; optional `episode` column first, then one column per action).
    pub dir: PathBuf,
    /// The recording to write.
    #[arg(long, short)]
    pub out: PathBuf,
    /// A camera (its sub-folder) as NAME:LATERAL[:VERTICAL], offsets in m (+ = left, up);
    /// repeat per camera, in rig order.
    #[arg(long = "camera", value_name = "NAME:Y[:Z]", required = true)]
    pub cameras: Vec<String>,
    /// A camera's label correction, NAME:V1[,V2…] (one value per action; default 0).
    #[arg(long = "correction", value_name = "NAME:VALUES")]
    pub corrections: Vec<String>,
    /// An action's range, NAME:MIN:MAX (default -1:1).
    #[arg(long = "range", value_name = "NAME:MIN:MAX")]
    pub ranges: Vec<String>,
    #[arg(long, default_value = "ground")]
    pub family: bridge::wire::Family,
    /// The theme the episodes are served under.
    #[arg(long, default_value = "real")]
    pub theme: String,
    /// Seconds per step.
    #[arg(long, default_value_t = 0.1)]
    pub dt: f32,
    #[arg(long, default_value_t = 65.0)]
    pub hfov_deg: f32,
    /// The simulator id the recording names.
    #[arg(long, default_value = "robot")]
    pub id: String,
}

fn floats(s: &str, what: &str) -> Result<Vec<f32>> {
    s.split([',', ':'])
        .map(|v| {
            v.trim()
                .parse::<f32>()
                .ok()
                .filter(|x| x.is_finite())
                .with_context(|| format!("{what}: {v:?} is not a finite number"))
        })
        .collect()
}

/// `NAME:REST` → (name, the numbers of REST).
fn named(s: &str, flag: &str) -> Result<(String, Vec<f32>)> {
    let (name, rest) = s
        .split_once(':')
        .with_context(|| format!("{flag} {s:?}: expected NAME:VALUES"))?;
    Ok((name.to_string(), floats(rest, flag)?))
}

pub fn import(args: ImportArgs) -> Result<()> {
    let mut cameras = Vec::new();
    for c in &args.cameras {
        let (name, v) = named(c, "--camera")?;
        match v.as_slice() {
            [y] => cameras.push((name, *y, 0.0)),
            [y, z] => cameras.push((name, *y, *z)),
            _ => anyhow::bail!("--camera {c:?}: expected NAME:Y or NAME:Y:Z"),
        }
    }
    let corrections = args
        .corrections
        .iter()
        .map(|c| named(c, "--correction"))
        .collect::<Result<Vec<_>>>()?;
    let mut ranges = Vec::new();
    for r in &args.ranges {
        match named(r, "--range")? {
            (n, v) if v.len() == 2 && v[0] < v[1] => ranges.push((n, v[0], v[1])),
            _ => anyhow::bail!("--range {r:?}: expected NAME:MIN:MAX with MIN < MAX"),
        }
    }
    let spec = record::ImportSpec {
        sim_id: NodeId::new(args.id.clone())?.to_string(),
        family: args.family,
        theme: args.theme.clone(),
        dt: args.dt,
        cameras,
        corrections,
        ranges,
        hfov_deg: args.hfov_deg,
    };
    let done = record::import(&args.dir, &spec, &args.out)?;
    println!(
        "{}: {} episode(s), {} steps of {} as simulator {:?}, theme {:?}",
        args.out.display(),
        done.episodes,
        done.steps,
        args.dir.display(),
        spec.sim_id,
        spec.theme
    );
    Ok(())
}

pub async fn record(args: RecordArgs) -> Result<()> {
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let sink = with_live(McapSink::create(&args.out)?, args.live, &args.live_host).await?;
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

/// `sink`, with a live view on `host:port` when a port is given.
pub async fn with_live(sink: McapSink, port: Option<u16>, host: &str) -> Result<McapSink> {
    let Some(port) = port else {
        return Ok(sink);
    };
    let live = record::LiveView::start(host, port).await?;
    tracing::info!(
        "live view for Foxglove: ws://{host}:{} (Open connection → Foxglove WebSocket)",
        live.port()
    );
    Ok(sink.with_live(live))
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
    if let Some(png) = &args.draw {
        let ep = rec
            .episodes
            .iter()
            .filter(|e| args.sim.as_ref().is_none_or(|s| &e.sim_id == s))
            .find(|e| match args.episode {
                Some(n) => e.episode == n,
                None => e.is_whole(),
            })
            .context("no such episode in the recording (see --list)")?;
        let info = rec
            .sims
            .get(&ep.sim_id)
            .context("the episode's simulator has no description in the recording")?;
        record::draw::draw_episode(
            ep,
            info.image.width,
            info.image.height,
            info.image.encoding,
            png,
        )?;
        println!(
            "{}: {} episode {} ({} steps)",
            png.display(),
            ep.sim_id,
            ep.episode,
            ep.steps.len()
        );
        return Ok(());
    }
    let sims = ReplaySim::all(&rec, args.sim.as_deref())?;
    drop(rec);
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let mut tasks = crate::serve::SimTasks::default();
    let one = sims.len() == 1;
    for sim in sims {
        let info = sim.recorded_info().clone();
        let id = match (&args.id, one) {
            (Some(id), true) => id.clone(),
            (Some(base), false) => format!("{base}-{}", info.sim_id),
            (None, true) => format!("replay-{}", std::process::id()),
            (None, false) => format!("replay-{}", info.sim_id),
        };
        let mut cfg = AdapterConfig::new(NodeId::new(id.clone())?, 1.0, sim.rig());
        cfg.lockstep = !args.realtime;
        cfg.action_deadline = Duration::from_millis(args.deadline_ms);
        cfg.takeover_s = info.episode.takeover_s;
        cfg.max_steps = info.episode.max_steps;
        tracing::info!(
            file = %args.file.display(),
            id,
            recorded = info.sim_id,
            routes = sim.routes().len(),
            "serving a recording"
        );
        tasks.spawn_sim(&session, &ks, Box::new(sim), cfg)?;
    }
    shutdown_signal().await;
    tasks.stop().await.context("replay adapters")?;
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
