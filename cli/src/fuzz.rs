//! `equibridge fuzz`: mutated messages (`bridge::fuzz`) against every decoder in this process,
//! or against a running simulator of any language over Zenoh, which must answer every query
//! and still run a clean episode afterwards.

use anyhow::{bail, Context, Result};
use bridge::codec::{self, Limits};
use bridge::discovery;
use bridge::fuzz::{self, Campaign};
use bridge::pubsub;
use bridge::query::{query_all, query_one, ReplyPayload};
use bridge::wire::*;
use bridge::{BridgeError, NodeId, SimKey, ZenohArgs};
use futures::stream::{FuturesUnordered, StreamExt};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(clap::Subcommand)]
pub enum FuzzCommand {
    /// Every decoder in this process; prints the rate and what was accepted and rejected.
    /// Exits 1, keeping the inputs, if a decoder panicked or accepted something invalid.
    Decode {
        #[arg(long, default_value_t = 1_000_000)]
        count: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where reproducers are written.
        #[arg(long, default_value = "fuzz-failures")]
        save: PathBuf,
    },
    /// A running simulator: mutated actions, control queries and parameter queries, then a
    /// clean 5-step episode. Exits 1 if a query went unanswered or the episode fails.
    Sim {
        /// The simulator's id.
        #[arg(long)]
        id: String,
        #[arg(long, default_value_t = 20_000)]
        count: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The simulator's process id, to report its memory (Linux).
        #[arg(long)]
        pid: Option<u32>,
        /// Queries in flight at once.
        #[arg(long, default_value_t = 32)]
        window: usize,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
}

pub async fn run(cmd: FuzzCommand) -> Result<()> {
    match cmd {
        FuzzCommand::Decode { count, seed, save } => {
            tokio::task::spawn_blocking(move || decode(count, seed, &save)).await?
        }
        FuzzCommand::Sim {
            id,
            count,
            seed,
            pid,
            window,
            zenoh,
        } => sim(&id, count, seed, pid, window.max(1), &zenoh).await,
    }
}

fn decode(count: u64, seed: u64, save: &std::path::Path) -> Result<()> {
    let mut c = Campaign::new(seed);
    let t = Instant::now();
    c.run(count);
    let secs = t.elapsed().as_secs_f64();
    let s = c.stats();
    let n = fuzz::Decoder::ALL.len() as f64;
    println!(
        "{} messages x {} decoders in {secs:.1} s: {:.0} messages/s ({:.0} decodes/s), seed {seed}",
        s.messages,
        n,
        s.messages as f64 / secs,
        s.messages as f64 * n / secs
    );
    println!("accepted: {}", pairs(&s.accepted));
    println!("rejected: {}", pairs(&s.rejected));
    println!("failures: {}", s.failures.len());
    if s.failures.is_empty() {
        return Ok(());
    }
    std::fs::create_dir_all(save).with_context(|| format!("creating {}", save.display()))?;
    for (k, f) in s.failures.iter().enumerate() {
        let p = save.join(format!("failure-{k}-{}.cbor", f.decoder));
        std::fs::write(&p, &f.input).with_context(|| format!("writing {}", p.display()))?;
        println!("  {}: {} ({})", f.decoder, f.what, p.display());
    }
    bail!("{} decoder failure(s)", s.failures.len())
}

fn pairs(v: &[(&str, u64)]) -> String {
    v.iter()
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Resident and peak memory of a process, MB (Linux `/proc`).
fn memory_mb(pid: u32) -> Option<(f64, f64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))?
            .split_whitespace()
            .nth(1)?
            .parse::<f64>()
            .ok()
    };
    Some((field("VmRSS:")? / 1024.0, field("VmHWM:")? / 1024.0))
}

async fn stats(session: &zenoh::Session, key: &str) -> Result<SimStats> {
    let b = query_one(session, key, None, Duration::from_secs(5)).await?;
    Ok(codec::decode_plain(&b, &Limits::default())?)
}

#[derive(Default)]
struct Tally {
    actions: u64,
    control: u64,
    params: u64,
    ok: u64,
    errors: u64,
    unanswered: u64,
}

/// Sends `count` mutated messages of campaign `c` to the simulator `node`: 60 % actions,
/// 25 % control queries, 15 % parameter reads and sets, with up to `window` queries in flight.
async fn fire(
    c: &mut Campaign,
    count: u64,
    window: usize,
    (session, ks, node): (&zenoh::Session, &bridge::KeySpace, &NodeId),
    names: &[String],
    tally: &mut Tally,
) -> Result<()> {
    let action_pub = pubsub::publisher(
        session,
        ks.sim(node, SimKey::Action),
        pubsub::Stream::Actions,
    )
    .await?;
    let control_key = ks.sim(node, SimKey::Control);
    let mut in_flight = FuturesUnordered::new();
    for _ in 0..count {
        let msg = c.next_message();
        let key = match c.pick(100) {
            0..60 => {
                tally.actions += 1;
                action_pub
                    .put(msg)
                    .await
                    .map_err(|e| anyhow::anyhow!("publishing an action: {e}"))?;
                continue;
            }
            60..85 => {
                tally.control += 1;
                control_key.clone()
            }
            _ => {
                tally.params += 1;
                let name = names
                    .get(c.pick(names.len()))
                    .map_or("speed", String::as_str);
                if c.pick(2) == 0 {
                    ks.param(node, name)?
                } else {
                    ks.param_set(node, name)?
                }
            }
        };
        let s = session.clone();
        in_flight.push(async move { query_all(&s, &key, Some(msg), Duration::from_secs(5)).await });
        while in_flight.len() >= window {
            count_reply(tally, in_flight.next().await);
        }
    }
    while !in_flight.is_empty() {
        count_reply(tally, in_flight.next().await);
    }
    Ok(())
}

async fn sim(
    id: &str,
    count: u64,
    seed: u64,
    pid: Option<u32>,
    window: usize,
    zenoh: &ZenohArgs,
) -> Result<()> {
    let ks = zenoh.key_space()?;
    let node = NodeId::new(id)?;
    let session = zenoh.open().await?;
    let info = discovery::fetch_sim_info(&session, &ks, &node, Duration::from_secs(10))
        .await
        .with_context(|| format!("no simulator {id} answers"))?;
    let stats_key = ks.sim(&node, SimKey::Stats);
    let before = stats(&session, &stats_key).await?;
    let names: Vec<String> =
        bridge::params::get(&session, &ks.param_selector(id)?, Duration::from_secs(3))
            .await?
            .into_iter()
            .map(|r| r.name)
            .collect();
    let mem_before = pid.and_then(memory_mb);

    let mut c = Campaign::with_seeds(seed, fuzz::seeds_for(&info), info.clone());
    let mut tally = Tally::default();
    let t = Instant::now();
    fire(
        &mut c,
        count,
        window,
        (&session, &ks, &node),
        &names,
        &mut tally,
    )
    .await?;
    let secs = t.elapsed().as_secs_f64();
    let mem_after = pid.and_then(memory_mb);
    println!(
        "fuzzed simulator {id} ({}): {count} messages ({} actions, {} control queries, {} parameter queries) in {secs:.1} s = {:.0} messages/s, seed {seed}",
        info.simulator,
        tally.actions,
        tally.control,
        tally.params,
        count as f64 / secs
    );
    println!(
        "query replies: {} ok, {} error replies, {} unanswered",
        tally.ok, tally.errors, tally.unanswered
    );
    let after = stats(&session, &stats_key).await?;
    let delta: Vec<(&str, u64)> = after
        .rejects
        .iter()
        .map(|(k, n)| (k.as_str(), n - before.rejects.get(k).copied().unwrap_or(0)))
        .collect();
    println!(
        "counted by the simulator: rejects {}; stale actions {}",
        pairs(&delta),
        after.stale_actions - before.stale_actions
    );
    if let (Some(p), Some((rss0, _)), Some((rss1, peak))) = (pid, mem_before, mem_after) {
        println!(
            "memory of pid {p}: RSS {rss0:.0} MB before, {rss1:.0} MB after, peak {peak:.0} MB"
        );
    }
    // The campaign may have set parameters (image size, speed …): the episode is judged
    // against what the simulator declares now.
    let info = discovery::fetch_sim_info(&session, &ks, &node, Duration::from_secs(10)).await?;
    clean_episode(&session, &ks, &node, &info)
        .await
        .context("the simulator did not run a clean episode after the campaign")?;
    println!("then a clean 5-step policy episode: ok");
    if tally.unanswered > 0 {
        bail!("{} queries went unanswered", tally.unanswered);
    }
    Ok(())
}

fn count_reply(t: &mut Tally, r: Option<Result<Vec<ReplyPayload>, BridgeError>>) {
    match r {
        Some(Ok(replies)) => {
            for r in replies {
                match r {
                    ReplyPayload::Ok { .. } => t.ok += 1,
                    ReplyPayload::Err(_) => t.errors += 1,
                }
            }
        }
        // A timeout or no reply at all: the simulator left a query unanswered.
        Some(Err(_)) => t.unanswered += 1,
        None => {}
    }
}

/// A policy episode of 5 steps, every step's action answered, frames 0..=5 in order, `done`
/// on the last.
async fn clean_episode(
    session: &zenoh::Session,
    ks: &bridge::KeySpace,
    node: &NodeId,
    info: &SimInfo,
) -> Result<()> {
    let mut frames = pubsub::subscribe_bounded(session, ks.sim(node, SimKey::Frames), 64).await?;
    let actions = pubsub::publisher(
        session,
        ks.sim(node, SimKey::Action),
        pubsub::Stream::Actions,
    )
    .await?;
    let req = ControlRequest {
        version: SCHEMA_VERSION,
        command: ControlCommand::Reset(ResetRequest {
            seed: 1,
            theme: info.episode.themes.first().cloned(),
            driver: Some(DriverMode::Policy),
            max_steps: Some(5),
            ..Default::default()
        }),
    };
    let reply: ControlReply = codec::decode_plain(
        &query_one(
            session,
            &ks.sim(node, SimKey::Control),
            Some(codec::encode(&req)),
            Duration::from_secs(10),
        )
        .await?,
        &Limits::default(),
    )?;
    let values: Vec<f32> = info.actions.iter().map(|a| 0.5 * (a.min + a.max)).collect();
    let mut step = 0;
    loop {
        let r = tokio::time::timeout(Duration::from_secs(10), frames.rx.recv())
            .await
            .with_context(|| format!("no frame of step {step} within 10 s"))?
            .context("frame subscription closed")?;
        let bytes = r.bytes();
        let b = codec::decode_frame_bundle_for(&bytes, info, &Limits::default())?;
        if b.episode != reply.episode || b.step < step {
            continue;
        }
        if b.step != step {
            bail!("step {} where {step} was due", b.step);
        }
        if b.done {
            if step != 5 {
                bail!("done at step {step} of 5");
            }
            return Ok(());
        }
        let a = Action {
            version: SCHEMA_VERSION,
            sim_id: node.to_string(),
            episode: reply.episode,
            step,
            values: values.clone(),
        };
        actions
            .put(codec::encode(&a))
            .await
            .map_err(|e| anyhow::anyhow!("publishing an action: {e}"))?;
        step += 1;
    }
}
