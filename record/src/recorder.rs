//! `equibridge record`: subscribes to simulators' frames and actions on the bridge and writes
//! them into an MCAP file, with each simulator's description fetched when its first frame
//! arrives (and again whenever a frame no longer fits it).

use crate::writer::{McapSink, SinkStats};
use crate::RecordError;
use bridge::codec::{self, Limits};
use bridge::keys::{KeySpace, NodeId, ParsedKey, SimKey};
use bridge::pubsub;
use std::collections::HashSet;
use std::future::Future;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use zenoh::Session;

/// What to record.
#[derive(Clone, Debug)]
pub struct RecorderConfig {
    /// The simulators, as a key expression chunk over their ids (`*` = all, `ground-*` …).
    pub sims: String,
    /// Chunks are written out at least this often, so a killed recorder loses at most this.
    pub flush_every: Duration,
    /// Record the learner's actions too.
    pub actions: bool,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        RecorderConfig {
            sims: "*".into(),
            flush_every: Duration::from_secs(1),
            actions: true,
        }
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Records until `stop` resolves, then closes the file; returns what was written. Frames that
/// fail to decode are counted and skipped, never written.
pub async fn record(
    session: &Session,
    ks: &KeySpace,
    mut sink: McapSink,
    cfg: &RecorderConfig,
    stop: impl Future<Output = ()>,
) -> Result<RecordSummary, RecordError> {
    let zerr = |e: bridge::BridgeError| RecordError::Zenoh(e.to_string());
    let frames_key = format!("{}/sim/{}/frames", ks.prefix(), cfg.sims);
    let mut frames = pubsub::subscribe_bounded(session, frames_key, 4096)
        .await
        .map_err(zerr)?;
    let mut actions = if cfg.actions {
        let key = format!("{}/sim/{}/action", ks.prefix(), cfg.sims);
        Some(
            pubsub::subscribe_bounded(session, key, 4096)
                .await
                .map_err(zerr)?,
        )
    } else {
        None
    };
    let mut st = State {
        limits: Limits::default(),
        rejected: 0,
        unreachable: HashSet::new(),
    };
    let mut tick = tokio::time::interval(cfg.flush_every);
    tokio::pin!(stop);
    loop {
        tokio::select! {
            biased;
            _ = &mut stop => break,
            Some(f) = frames.rx.recv() => st.frame(session, ks, &mut sink, &f).await?,
            Some(a) = async {
                match actions.as_mut() {
                    Some(s) => s.rx.recv().await,
                    None => std::future::pending().await,
                }
            } => st.action(ks, &mut sink, &a)?,
            _ = tick.tick() => sink.flush()?,
        }
    }
    // What arrived before the stop is kept: a run that stops its recorder right after its
    // last frame still finds that frame in the file.
    while let Ok(f) = frames.rx.try_recv() {
        st.frame(session, ks, &mut sink, &f).await?;
    }
    if let Some(acts) = actions.as_mut() {
        while let Ok(a) = acts.rx.try_recv() {
            st.action(ks, &mut sink, &a)?;
        }
    }
    let rejected = st.rejected;
    let dropped = frames.dropped() + actions.as_ref().map_or(0, |a| a.dropped());
    let stats = sink.finish()?;
    Ok(RecordSummary {
        stats,
        rejected,
        dropped,
    })
}

/// The recorder's counters and caches.
struct State {
    limits: Limits,
    rejected: u64,
    unreachable: HashSet<String>,
}

impl State {
    async fn frame(
        &mut self,
        session: &Session,
        ks: &KeySpace,
        sink: &mut McapSink,
        f: &pubsub::Received,
    ) -> Result<(), RecordError> {
        let Some(ParsedKey::Sim(id, SimKey::Frames)) = ks.parse(&f.key) else {
            return Ok(());
        };
        let bytes = f.bytes();
        let Ok(b) = codec::decode_frame_bundle(&bytes, Some(id.as_str()), None, &self.limits)
        else {
            self.rejected += 1;
            return Ok(());
        };
        if !sink.fits(&b) && !refresh_info(session, ks, sink, &id, &mut self.unreachable).await? {
            self.rejected += 1;
            return Ok(());
        }
        match sink.bundle(&b, now_ns()) {
            Err(RecordError::Shape(_) | RecordError::UnknownSim(_)) => self.rejected += 1,
            other => other?,
        }
        Ok(())
    }

    fn action(
        &mut self,
        ks: &KeySpace,
        sink: &mut McapSink,
        a: &pubsub::Received,
    ) -> Result<(), RecordError> {
        let Some(ParsedKey::Sim(id, SimKey::Action)) = ks.parse(&a.key) else {
            return Ok(());
        };
        match codec::decode_action(&a.bytes(), Some(id.as_str()), None, &self.limits) {
            Ok(act) => sink.action(&act, now_ns()),
            Err(_) => {
                self.rejected += 1;
                Ok(())
            }
        }
    }
}

/// Fetches `id`'s description into the sink; `false` when the simulator does not answer (its
/// frames are then skipped, and the failure logged once).
async fn refresh_info(
    session: &Session,
    ks: &KeySpace,
    sink: &mut McapSink,
    id: &NodeId,
    unreachable: &mut HashSet<String>,
) -> Result<bool, RecordError> {
    match bridge::discovery::fetch_sim_info(session, ks, id, Duration::from_secs(2)).await {
        Ok(info) => {
            sink.sim_info(&info, now_ns())?;
            unreachable.remove(id.as_str());
            Ok(true)
        }
        Err(e) => {
            if unreachable.insert(id.to_string()) {
                tracing::warn!(%id, "frames from a simulator whose info cannot be fetched are not recorded: {e}");
            }
            Ok(false)
        }
    }
}

/// What a recording session did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RecordSummary {
    pub stats: SinkStats,
    /// Frames and actions that did not decode or did not fit their simulator's description.
    pub rejected: u64,
    /// Samples dropped because the writer fell behind.
    pub dropped: u64,
}

impl std::fmt::Display for RecordSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.stats;
        write!(
            f,
            "{} simulator(s), {} episode(s) ended, {} bundles ({} images), {} actions; {} rejected, {} dropped",
            s.sims, s.episodes, s.bundles, s.images, s.actions, self.rejected, self.dropped
        )
    }
}
