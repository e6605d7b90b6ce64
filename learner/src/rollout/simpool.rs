//! The learner's view of the simulators of one family, over Zenoh only: discovery, episode
//! scheduling across every simulator present, lockstep actions with inference batched across
//! simulators, and per-episode metrics. Simulators may join or leave at any time; an episode
//! lost with its simulator is queued again for another one.
//!
//! No simulator is trusted: each is used only for the jobs its `SimInfo` says it can run,
//! every bundle is checked against that `SimInfo` and against its episode's step sequence
//! before anyone sees it, and a simulator that keeps failing, refuses what it declared or
//! stops sending is quarantined. The run goes on with the others.

use crate::error::{LearnerError, Result};
use crate::rollout::disturbance::{self, Disturbance, Push};
use bridge::codec::{self, Limits, WireError};
use bridge::discovery::{self, DiscoveryEvent};
use bridge::keys::{KeySpace, NodeId, ParsedKey, SimKey};
use bridge::pubsub::{self, BoundedSubscriber, Stream};
use bridge::query::query_one;
use bridge::rejects::Rejects;
use bridge::wire::*;
use futures::stream::{FuturesUnordered, StreamExt};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;
use std::time::Duration;
use tokio::time::Instant;
use zenoh::pubsub::Publisher;
use zenoh::Session;

/// One episode to run.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EpisodeJob {
    /// Stable name, used to resume and to report.
    pub key: String,
    pub seed: u64,
    pub theme: String,
    pub driver: DriverMode,
    pub max_steps: u32,
    /// Cameras the simulator renders (every one when `None`); see `ResetRequest::cameras`.
    pub cameras: Option<Vec<String>>,
    /// Pushes on the policy's actions (evaluation only; none when `None`).
    #[serde(default)]
    pub disturbance: Option<Disturbance>,
}

/// The camera policies drive from.
pub const POLICY_CAMERA: &str = "center";

/// One point of a driven trajectory, with the reference point beside it.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct TrajPoint {
    pub x: f32,
    pub y: f32,
    pub ref_x: f32,
    pub ref_y: f32,
    pub intervening: bool,
}

/// Metrics of one finished episode (DESIGN §1.7).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EpisodeOutcome {
    pub key: String,
    pub sim_id: String,
    pub seed: u64,
    pub steps: u64,
    pub sim_time_s: f64,
    pub interventions: u32,
    /// Mean distance to the reference path (3-D for flying vehicles) over the steps the policy
    /// (not the takeover expert) drove, m.
    pub mean_cte_m: f64,
    /// (1 − n·takeover / elapsed)·100.
    pub autonomy_pct: f64,
    /// Steps the expert drove because an action missed its deadline.
    pub fallback_steps: u64,
    /// Expert takeover per intervention that the simulator declared, s. Runs recorded before
    /// the field existed used DESIGN's 6 s.
    #[serde(default = "design_takeover_s")]
    pub takeover_s: f64,
    pub trajectory: Vec<TrajPoint>,
}

/// Autonomy as the NVIDIA paper defines it: the share of `elapsed_s` not lost to takeovers
/// (`taken_s` in all), in percent, never below 0.
pub fn autonomy_pct(taken_s: f64, elapsed_s: f64) -> f64 {
    ((1.0 - taken_s / elapsed_s.max(1e-9)) * 100.0).max(0.0)
}

fn design_takeover_s() -> f64 {
    6.0
}

/// Something that turns a batch of center-camera images into actions.
pub trait Actor {
    /// `images[k]` is RGB8 HWC of `width × height`.
    fn act(&mut self, images: &[&[u8]], width: usize, height: usize) -> Result<Vec<Vec<f32>>>;
}

impl Actor for crate::model::policy::Policy {
    fn act(&mut self, images: &[&[u8]], width: usize, height: usize) -> Result<Vec<Vec<f32>>> {
        self.act_resized(images, width, height)
    }
}

/// A received bundle that passed every check, with its images as RGB8.
pub struct Frame<'a> {
    pub bundle: FrameBundle<'a>,
    /// One per camera, HWC at `bundle.image`'s size; empty for a camera the job left out.
    pub rgb: Vec<Cow<'a, [u8]>>,
}

/// What the pool hands to the caller for every accepted bundle of a running job. The bundles
/// of one job arrive in step order from 0; a job that starts again at step 0 (it was queued
/// again) replaces whatever the caller kept of it.
pub type FrameSink<'s> = dyn FnMut(&Frame<'_>, &SimInfo, &EpisodeJob) -> Result<()> + 's;

/// Settings of a pool.
#[derive(Clone, Debug)]
pub struct PoolConfig {
    pub control_timeout: Duration,
    /// A running simulator that sends nothing for this long is given up on.
    pub stall_timeout: Duration,
    /// How long to wait for a first simulator when none is present.
    pub join_timeout: Duration,
    /// Trajectory points kept per episode (every k-th step).
    pub trajectory_stride: u64,
    /// How long a policy step waits for the other simulators' frames to batch inference.
    pub batch_window: Duration,
    /// Consecutive failed episodes or resets after which a simulator is quarantined.
    pub max_strikes: u32,
    /// Config themes mapped onto a simulator's own theme names, for simulators that do not
    /// know the config's.
    pub theme_map: BTreeMap<String, String>,
}

impl Default for PoolConfig {
    fn default() -> Self {
        PoolConfig {
            control_timeout: Duration::from_secs(5),
            stall_timeout: Duration::from_secs(20),
            join_timeout: Duration::from_secs(60),
            trajectory_stride: 1,
            batch_window: Duration::from_millis(3),
            max_strikes: 3,
            theme_map: BTreeMap::new(),
        }
    }
}

/// The rig a dataset needs: simulators with another one are not used.
#[derive(Clone, Debug, PartialEq)]
pub struct RigNeeds {
    pub cameras: Vec<String>,
    pub n_actions: usize,
}

impl RigNeeds {
    fn mismatch(&self, info: &SimInfo) -> Option<String> {
        let names: Vec<&str> = info.cameras.iter().map(|c| c.name.as_str()).collect();
        if names != self.cameras.iter().map(String::as_str).collect::<Vec<_>>() {
            return Some(format!(
                "its cameras {names:?} are not the dataset's {:?}",
                self.cameras
            ));
        }
        (info.actions.len() != self.n_actions).then(|| {
            format!(
                "it declares {} actions, the dataset {}",
                info.actions.len(),
                self.n_actions
            )
        })
    }
}

/// Why a simulator is not used.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum QuarantineKind {
    /// It cannot serve this run (cameras, themes) or refused a reset it should accept.
    Incapable,
    /// Its rig is not the dataset's.
    RigMismatch,
    /// Its bundles kept failing validation.
    Invalid,
    /// It stopped answering resets or sending frames. It may come back by joining again.
    Unresponsive,
}

/// A simulator the run stopped using, and why; listed in the report.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Quarantined {
    pub sim_id: String,
    pub simulator: String,
    pub family: Family,
    pub kind: QuarantineKind,
    pub reason: String,
}

/// How long a joined simulator's first reset waits for its action subscriber to match.
const ROUTE_WAIT: Duration = Duration::from_secs(3);
/// How often that match is polled.
const ROUTE_POLL: Duration = Duration::from_millis(10);

struct SimHandle {
    info: SimInfo,
    actions: Publisher<'static>,
    center: usize,
    /// Consecutive failures (episodes discarded, resets unanswered); 0 after a good episode.
    strikes: u32,
    /// No reset before this instant (backoff after a failure).
    retry_at: Option<Instant>,
    /// Joined, but its action subscriber not yet matched: no reset before a match or this
    /// instant, whichever comes first (actions published before routes exist are lost). Polled,
    /// never awaited, so a simulator that never subscribes delays nobody else.
    routes_until: Option<Instant>,
    /// Why it could not run some jobs (each reason logged once).
    cannot_serve: BTreeSet<String>,
    /// Whether it ever started an episode in this pool.
    used: bool,
    /// Its last strike: what kind of failure, and the reason.
    last_failure: Option<(QuarantineKind, String)>,
}

struct Active {
    job: EpisodeJob,
    episode: u64,
    cte_sum: f64,
    cte_n: u64,
    fallback: u64,
    traj: Vec<TrajPoint>,
    last_step: Option<u64>,
    last_frame: Instant,
}

impl Active {
    fn new(job: EpisodeJob, episode: u64) -> Self {
        Active {
            job,
            episode,
            cte_sum: 0.0,
            cte_n: 0,
            fallback: 0,
            traj: Vec::new(),
            last_step: None,
            last_frame: Instant::now(),
        }
    }
}

/// A bundle that needs an action.
struct Pending {
    sim: String,
    episode: u64,
    step: u64,
    image: Option<Vec<u8>>,
    size: (usize, usize),
    push: Option<Push>,
    /// The simulator's expert action for this frame: what a push is added to when no actor
    /// drives (the expert reference row of an evaluation).
    expert: Vec<f32>,
}

/// The jobs of one `run_jobs` call.
#[derive(Default)]
struct Jobs {
    queue: VecDeque<EpisodeJob>,
    /// Jobs whose reset is in flight, by simulator.
    starting: BTreeMap<String, EpisodeJob>,
    active: BTreeMap<String, Active>,
    outcomes: Vec<EpisodeOutcome>,
}

/// A reset query in flight: the simulator and what its reply said (the new episode).
type ResetFuture =
    std::pin::Pin<Box<dyn std::future::Future<Output = (String, Result<u64>)> + Send>>;

impl Jobs {
    /// Puts a running job back at the front of the queue (its simulator left or failed).
    fn requeue(&mut self, sim: &str) -> Option<String> {
        let a = self.active.remove(sim)?;
        let key = a.job.key.clone();
        self.queue.push_front(a.job);
        Some(key)
    }
}

/// What one bundle means for its episode.
enum Verdict<'a> {
    /// Not for the running episode (an earlier one, a duplicate): ignored.
    Ignore,
    /// Rejected alone and counted; the episode goes on (a step no episode of this job reaches).
    Reject(WireError),
    /// The episode cannot be kept: discarded and queued again, a strike for the simulator.
    Fail(String, Option<WireError>),
    Accept(Frame<'a>),
}

/// Checks one bundle of a running episode against its simulator's `SimInfo` and against
/// the episode: its step sequence, where it may end, and its images.
fn judge<'a>(bytes: &'a [u8], info: &SimInfo, center: usize, a: &Active) -> Verdict<'a> {
    let b = match codec::decode_frame_bundle_for(bytes, info, &Limits::default()) {
        Ok(b) => b,
        Err(e) => return Verdict::Fail(format!("bad bundle: {e}"), Some(e)),
    };
    if b.episode != a.episode || a.last_step.is_some_and(|s| b.step <= s) {
        return Verdict::Ignore;
    }
    let max = a.job.max_steps as u64;
    if b.step > max {
        // No bundle of this episode can have it: a forgery, which must not move the expected
        // step (the real stream goes on).
        return Verdict::Reject(WireError::Mismatch(format!(
            "step {} beyond the episode's {max} steps",
            b.step
        )));
    }
    let expected = a.last_step.map_or(0, |s| s + 1);
    if b.step != expected {
        return Verdict::Fail(format!("step {} where {expected} was due", b.step), None);
    }
    if b.done && b.step < max && b.state.progress < 1.0 - 1e-3 {
        return Verdict::Fail(
            format!(
                "done at step {} of {max} with the route {:.0} % complete",
                b.step,
                100.0 * b.state.progress
            ),
            None,
        );
    }
    if b.images[center].is_empty() {
        return Verdict::Fail("the center image is empty".into(), None);
    }
    match crate::data::dataset::decode_rgb8(&b) {
        Ok(rgb) => Verdict::Accept(Frame { bundle: b, rgb }),
        Err(e) => Verdict::Fail(format!("bad image: {e}"), Some(e)),
    }
}

/// Of `infos` (in id order), one whose cameras are `cameras` and whose action count most of
/// those agree on; ties go to the lowest id.
fn majority_info<'a>(infos: &[&'a SimInfo], cameras: &[String]) -> Option<&'a SimInfo> {
    let with: Vec<&SimInfo> = infos
        .iter()
        .copied()
        .filter(|i| i.cameras.iter().map(|c| &c.name).eq(cameras.iter()))
        .collect();
    let votes = |n: usize| with.iter().filter(|i| i.actions.len() == n).count();
    // `max_by_key` keeps the last maximum: iterate in reverse so ties go to the lowest id.
    with.iter()
        .rev()
        .max_by_key(|i| votes(i.actions.len()))
        .copied()
}

/// The simulators of one family.
pub struct SimPool {
    session: Session,
    ks: KeySpace,
    family: Family,
    cfg: PoolConfig,
    sims: BTreeMap<String, SimHandle>,
    events: tokio::sync::mpsc::Receiver<DiscoveryEvent>,
    frames: BoundedSubscriber,
    rig: Option<RigNeeds>,
    quarantined: BTreeMap<String, Quarantined>,
    pub rejects: Arc<Rejects>,
    /// Simulators that left while running an episode.
    pub lost_episodes: u64,
    /// Episodes thrown away because a bundle failed validation.
    pub discarded_episodes: u64,
    /// Bundles rejected alone because their step lies beyond their episode's end (forged, or
    /// a simulator that does not stop); counted apart because the reject log is rate-limited.
    pub beyond_end: u64,
}

impl SimPool {
    pub async fn new(
        session: &Session,
        ks: &KeySpace,
        family: Family,
        cfg: PoolConfig,
    ) -> Result<Self> {
        // Lockstep bounds the frames in flight to one per simulator; the queue leaves room for
        // hundreds of simulators before anything is dropped (and counted).
        let rejects = Arc::new(Rejects::default());
        let frames = pubsub::subscribe_counted(
            session,
            ks.all_sims(SimKey::Frames),
            1024,
            Some(rejects.clone()),
        )
        .await?;
        let events = discovery::watch_sims(session, ks, Duration::from_secs(3)).await?;
        Ok(SimPool {
            session: session.clone(),
            ks: ks.clone(),
            family,
            cfg,
            sims: BTreeMap::new(),
            events,
            frames,
            rig: None,
            quarantined: BTreeMap::new(),
            rejects,
            lost_episodes: 0,
            discarded_episodes: 0,
            beyond_end: 0,
        })
    }

    pub fn sim_infos(&self) -> Vec<SimInfo> {
        self.sims.values().map(|s| s.info.clone()).collect()
    }

    pub fn len(&self) -> usize {
        self.sims.len()
    }

    pub fn family(&self) -> Family {
        self.family
    }

    pub fn is_empty(&self) -> bool {
        self.sims.is_empty()
    }

    /// Every simulator this pool knows of: present, or quarantined.
    pub fn known_ids(&self) -> BTreeSet<String> {
        self.sims
            .keys()
            .chain(self.quarantined.keys())
            .cloned()
            .collect()
    }

    /// Simulators this pool stopped using, by id, and those present that ran no episode:
    /// because they could run none they were offered, or because every try failed (the run
    /// ended before they reached `max_strikes`).
    pub fn quarantined(&self) -> Vec<Quarantined> {
        let idle = self
            .sims
            .iter()
            .filter(|(_, h)| !h.used)
            .filter_map(|(id, h)| {
                let (kind, why) = match (h.cannot_serve.iter().next(), &h.last_failure) {
                    (Some(why), _) => (QuarantineKind::Incapable, why.clone()),
                    (None, Some((kind, why))) => (*kind, why.clone()),
                    (None, None) => return None,
                };
                Some(Quarantined {
                    sim_id: id.clone(),
                    simulator: h.info.simulator.clone(),
                    family: self.family,
                    kind,
                    reason: format!("ran no episode: {why}"),
                })
            });
        self.quarantined.values().cloned().chain(idle).collect()
    }

    /// A simulator whose cameras are `cameras` and whose action count most of those agree
    /// on (ties: the lowest id): the one a new dataset takes its action spec from.
    pub fn majority_info(&self, cameras: &[String]) -> Option<SimInfo> {
        let infos: Vec<&SimInfo> = self.sims.values().map(|s| &s.info).collect();
        majority_info(&infos, cameras).cloned()
    }

    /// [`Self::majority_info`], waiting up to `timeout` for a simulator with those cameras.
    pub async fn wait_for_rig(
        &mut self,
        cameras: &[String],
        timeout: Duration,
    ) -> Result<Option<SimInfo>> {
        let deadline = Instant::now() + timeout;
        let mut jobs = Jobs::default();
        loop {
            if let Some(i) = self.majority_info(cameras) {
                return Ok(Some(i));
            }
            match tokio::time::timeout_at(deadline, self.events.recv()).await {
                Ok(Some(ev)) => self.on_event(ev, &mut jobs).await?,
                Ok(None) | Err(_) => return Ok(None),
            }
        }
    }

    /// From now on only simulators with this rig are used; those present without it are
    /// quarantined.
    pub fn require_rig(&mut self, rig: RigNeeds) {
        let bad: Vec<(String, String)> = self
            .sims
            .iter()
            .filter_map(|(id, s)| rig.mismatch(&s.info).map(|r| (id.clone(), r)))
            .collect();
        self.rig = Some(rig);
        for (id, reason) in bad {
            self.quarantine(&id, QuarantineKind::RigMismatch, reason, None);
        }
    }

    /// Stops using `sim` for the rest of the run (one log line); its running job, if any, is
    /// queued again.
    fn quarantine(
        &mut self,
        sim: &str,
        kind: QuarantineKind,
        reason: String,
        jobs: Option<&mut Jobs>,
    ) {
        let simulator = self
            .sims
            .remove(sim)
            .map(|h| h.info.simulator)
            .unwrap_or_default();
        if let Some(jobs) = jobs {
            jobs.requeue(sim);
        }
        self.record_quarantine(sim, simulator, kind, reason);
    }

    fn record_quarantine(
        &mut self,
        sim: &str,
        simulator: String,
        kind: QuarantineKind,
        reason: String,
    ) {
        tracing::warn!(sim, simulator, ?kind, "simulator quarantined: {reason}");
        self.quarantined.insert(
            sim.to_string(),
            Quarantined {
                sim_id: sim.to_string(),
                simulator,
                family: self.family,
                kind,
                reason,
            },
        );
    }

    /// Why `info` can serve no job of this pool, if it cannot.
    fn incapable(&self, info: &SimInfo) -> Option<(QuarantineKind, String)> {
        if info.camera_index(POLICY_CAMERA).is_none() {
            return Some((
                QuarantineKind::Incapable,
                format!("it has no camera named {POLICY_CAMERA:?}, which every policy drives from"),
            ));
        }
        let rig = self.rig.as_ref()?;
        rig.mismatch(info).map(|r| (QuarantineKind::RigMismatch, r))
    }

    /// The simulator's own theme for a job's theme, and the cameras the job needs: `Err` says
    /// why it cannot run the job.
    fn can_serve(&self, info: &SimInfo, job: &EpisodeJob) -> std::result::Result<String, String> {
        let themes = &info.episode.themes;
        let theme = if themes.is_empty() || themes.contains(&job.theme) {
            Some(job.theme.clone())
        } else {
            self.cfg
                .theme_map
                .get(&job.theme)
                .filter(|t| themes.contains(t))
                .cloned()
        };
        let theme = theme.ok_or_else(|| {
            format!(
                "it knows no theme {:?} (its themes: {themes:?}; sims.theme_map maps one onto another)",
                job.theme
            )
        })?;
        if let Some(cams) = &job.cameras {
            if let Some(c) = cams.iter().find(|c| info.camera_index(c).is_none()) {
                return Err(format!("it has no camera {c:?}"));
            }
        }
        Ok(theme)
    }

    async fn on_event(&mut self, ev: DiscoveryEvent, jobs: &mut Jobs) -> Result<()> {
        match ev {
            DiscoveryEvent::Joined(info) => {
                if info.family != self.family {
                    return Ok(());
                }
                let id = NodeId::new(info.sim_id.clone())?;
                if let Some(q) = self.quarantined.get(id.as_str()) {
                    if q.kind != QuarantineKind::Unresponsive {
                        tracing::debug!(sim = %id, "quarantined simulator joined again; still not used");
                        return Ok(());
                    }
                    tracing::info!(sim = %id, "unresponsive simulator joined again; using it");
                    self.quarantined.remove(id.as_str());
                }
                if let Some((kind, reason)) = self.incapable(&info) {
                    self.sims.remove(id.as_str());
                    self.record_quarantine(id.as_str(), info.simulator.clone(), kind, reason);
                    return Ok(());
                }
                // `incapable` checked that the camera is there.
                let center = info.camera_index(POLICY_CAMERA).unwrap_or(0);
                let actions = pubsub::publisher(
                    &self.session,
                    self.ks.sim(&id, SimKey::Action),
                    Stream::Actions,
                )
                .await?;
                tracing::info!(sim = %id, simulator = info.simulator, "simulator joined");
                self.sims.insert(
                    info.sim_id.clone(),
                    SimHandle {
                        info: *info,
                        actions,
                        center,
                        strikes: 0,
                        retry_at: None,
                        routes_until: Some(Instant::now() + ROUTE_WAIT),
                        cannot_serve: BTreeSet::new(),
                        used: false,
                        last_failure: None,
                    },
                );
            }
            DiscoveryEvent::Left(id) => {
                if self.sims.remove(id.as_str()).is_some() {
                    tracing::warn!(sim = %id, "simulator left");
                }
                if let Some(job) = jobs.requeue(id.as_str()) {
                    self.lost_episodes += 1;
                    tracing::warn!(sim = %id, job, "episode lost with its simulator; queued again");
                }
            }
        }
        Ok(())
    }

    /// Waits until at least `n` usable simulators are present (or `timeout` passed); returns
    /// how many.
    pub async fn wait_for(&mut self, n: usize, timeout: Duration) -> Result<usize> {
        let deadline = Instant::now() + timeout;
        let mut jobs = Jobs::default();
        while self.sims.len() < n {
            match tokio::time::timeout_at(deadline, self.events.recv()).await {
                Ok(Some(ev)) => self.on_event(ev, &mut jobs).await?,
                Ok(None) | Err(_) => break,
            }
        }
        Ok(self.sims.len())
    }

    /// The reset of `sim` for `job`, as an owned future: the scheduling loop polls it with
    /// everything else, so a simulator that never answers holds up no other.
    fn reset_future(&self, sim: &str, job: &EpisodeJob, theme: String) -> ResetFuture {
        let req = ControlRequest {
            version: SCHEMA_VERSION,
            command: ControlCommand::Reset(ResetRequest {
                seed: job.seed,
                theme: Some(theme),
                driver: Some(job.driver),
                speed: None,
                max_steps: Some(job.max_steps),
                noise_seed: Some(job.seed.wrapping_mul(7919).wrapping_add(17)),
                cameras: job.cameras.clone(),
            }),
        };
        let (session, timeout, sim) = (
            self.session.clone(),
            self.cfg.control_timeout,
            sim.to_string(),
        );
        let key = NodeId::new(sim.as_str()).map(|id| self.ks.sim(&id, SimKey::Control));
        Box::pin(async move {
            let r = async {
                let bytes = query_one(&session, &key?, Some(codec::encode(&req)), timeout).await?;
                let reply: ControlReply = codec::decode_plain(&bytes, &Limits::default())?;
                Ok(reply.episode)
            }
            .await;
            (sim, r)
        })
    }

    /// A reset's reply came: the job runs, or goes back to the front of the queue. Returns
    /// whether it runs.
    fn reset_done(&mut self, sim: &str, r: Result<u64>, jobs: &mut Jobs) -> bool {
        let Some(job) = jobs.starting.remove(sim) else {
            return false;
        };
        match (r, self.sims.get_mut(sim)) {
            (Ok(episode), Some(h)) => {
                h.used = true;
                jobs.active
                    .insert(sim.to_string(), Active::new(job, episode));
                true
            }
            // It left or was quarantined meanwhile.
            (Ok(_), None) => {
                jobs.queue.push_front(job);
                false
            }
            (Err(e), _) => {
                let key = job.key.clone();
                jobs.queue.push_front(job);
                self.reset_failed(sim, &key, e);
                false
            }
        }
    }

    /// Gives every idle simulator the first queued job it can run; the resets join `resets`,
    /// polled by the scheduling loop with the frames, so a simulator that does not answer
    /// delays nobody else.
    async fn assign(&mut self, jobs: &mut Jobs, resets: &mut FuturesUnordered<ResetFuture>) {
        let now = Instant::now();
        for h in self.sims.values_mut() {
            if let Some(until) = h.routes_until {
                let matched = h
                    .actions
                    .matching_status()
                    .await
                    .is_ok_and(|m| m.matching());
                if matched || now >= until {
                    h.routes_until = None;
                }
            }
        }
        // What each simulator that has run nothing cannot do, busy or not (one log line per
        // reason), so the report can say why a simulator ran no episode.
        let refusals: Vec<(String, String)> = self
            .sims
            .iter()
            .filter(|(_, h)| !h.used)
            .flat_map(|(id, h)| {
                jobs.queue
                    .iter()
                    .filter_map(|job| self.can_serve(&h.info, job).err())
                    .map(move |why| (id.clone(), why))
            })
            .collect();
        for (sim, why) in refusals {
            if let Some(h) = self.sims.get_mut(&sim) {
                if h.cannot_serve.insert(why.clone()) {
                    tracing::warn!(sim, "simulator cannot run some episodes: {why}");
                }
            }
        }
        let idle: Vec<String> = self
            .sims
            .iter()
            .filter(|(id, h)| {
                !jobs.active.contains_key(*id)
                    && !jobs.starting.contains_key(*id)
                    && h.retry_at.is_none_or(|t| t <= now)
                    && h.routes_until.is_none()
            })
            .map(|(id, _)| id.clone())
            .collect();
        let mut picks: Vec<(String, EpisodeJob, String)> = Vec::new();
        for sim in idle {
            let Some(h) = self.sims.get(&sim) else {
                continue;
            };
            let chosen = jobs
                .queue
                .iter()
                .enumerate()
                .find_map(|(i, job)| self.can_serve(&h.info, job).ok().map(|theme| (i, theme)));
            if let Some(job) = chosen.and_then(|(i, theme)| Some((jobs.queue.remove(i)?, theme))) {
                picks.push((sim, job.0, job.1));
            }
        }
        for (sim, job, theme) in picks {
            resets.push(self.reset_future(&sim, &job, theme));
            jobs.starting.insert(sim, job);
        }
    }

    /// A reset the simulator refused (it should accept what its `SimInfo` declares) ends its
    /// part in the run; one left unanswered is retried with exponential backoff, up to
    /// `max_strikes` in a row.
    fn reset_failed(&mut self, sim: &str, job: &str, e: LearnerError) {
        if matches!(e, LearnerError::Bridge(bridge::BridgeError::Remote { .. })) {
            let reason = format!("it refused the reset of {job}: {e}");
            self.quarantine(sim, QuarantineKind::Incapable, reason, None);
            return;
        }
        let Some(strikes) = self.strike(sim, QuarantineKind::Unresponsive, |n| {
            format!("{n} resets in a row failed, the last: {e}")
        }) else {
            return;
        };
        let backoff = Duration::from_millis(250 << strikes.min(5));
        if let Some(h) = self.sims.get_mut(sim) {
            h.retry_at = Some(Instant::now() + backoff);
        }
        tracing::warn!(
            sim,
            job,
            strikes,
            "reset failed: {e}; retrying in {backoff:?}"
        );
    }

    /// Throws `sim`'s running episode away (queued again) and counts a strike against it.
    fn fail_episode(&mut self, sim: &str, reason: &str, jobs: &mut Jobs) {
        let Some(job) = jobs.requeue(sim) else {
            return;
        };
        self.discarded_episodes += 1;
        tracing::warn!(sim, job, "episode discarded and queued again: {reason}");
        self.strike(sim, QuarantineKind::Invalid, |n| {
            format!("{n} episodes in a row failed validation, the last: {reason}")
        });
    }

    /// Counts a failure against `sim`; at `max_strikes` in a row it is quarantined as `kind`
    /// with the reason `why(strikes)`. Returns the strikes while it is still in use.
    fn strike(
        &mut self,
        sim: &str,
        kind: QuarantineKind,
        why: impl FnOnce(u32) -> String,
    ) -> Option<u32> {
        let h = self.sims.get_mut(sim)?;
        h.strikes += 1;
        let n = h.strikes;
        let reason = why(n);
        if n >= self.cfg.max_strikes {
            self.quarantine(sim, kind, reason, None);
            return None;
        }
        h.last_failure = Some((kind, reason));
        Some(n)
    }

    /// Quarantines every running simulator that sent nothing for `stall_timeout`.
    fn check_stalls(&mut self, jobs: &mut Jobs) {
        let stall = self.cfg.stall_timeout;
        let stalled: Vec<String> = jobs
            .active
            .iter()
            .filter(|(_, a)| a.last_frame.elapsed() >= stall)
            .map(|(s, _)| s.clone())
            .collect();
        for sim in stalled {
            self.lost_episodes += 1;
            let reason = format!(
                "no frame for {stall:?} while running an episode (is it alive, and does access control let its frames reach this learner?)"
            );
            self.quarantine(&sim, QuarantineKind::Unresponsive, reason, Some(jobs));
        }
    }

    /// When the loop must wake even if nothing arrives: a stall deadline, a backoff's end.
    fn next_wake(&self, jobs: &Jobs, idle_deadline: Instant) -> Instant {
        let stalls = jobs
            .active
            .values()
            .map(|a| a.last_frame + self.cfg.stall_timeout);
        let retries = self.sims.values().filter_map(|h| h.retry_at);
        // Matching is polled: wake soon while a simulator waits for its routes.
        let routes = self
            .sims
            .values()
            .filter(|h| h.routes_until.is_some())
            .map(|_| Instant::now() + ROUTE_POLL);
        stalls
            .chain(retries)
            .chain(routes)
            .filter(|t| *t > Instant::now())
            .fold(idle_deadline, Instant::min)
    }

    /// Why the queued jobs cannot run, for the error that ends a run with no usable simulator.
    fn why_stuck(&self, jobs: &Jobs) -> String {
        let mut parts = vec![format!(
            "{} episodes left, {} usable simulators",
            jobs.queue.len(),
            self.sims.len()
        )];
        if let Some(job) = jobs.queue.front() {
            for (id, h) in &self.sims {
                if let Err(why) = self.can_serve(&h.info, job) {
                    parts.push(format!("{id} cannot run {}: {why}", job.key));
                }
            }
        }
        for q in self.quarantined.values() {
            parts.push(format!("{} quarantined: {}", q.sim_id, q.reason));
        }
        parts.join("; ")
    }

    /// Adds everything already queued to `received`, so inference covers all simulators;
    /// with an actor, waits up to the batch window for the other active simulators' frames
    /// (lockstep simulators answer our actions at about the same time, and one inference for
    /// them all beats one call per frame).
    async fn gather_batch(
        &mut self,
        received: &mut Vec<pubsub::Received>,
        acting: bool,
        active: usize,
    ) {
        while let Ok(r) = self.frames.rx.try_recv() {
            received.push(r);
        }
        if acting && received.len() < active {
            let until = Instant::now() + self.cfg.batch_window;
            while received.len() < active {
                match tokio::time::timeout_at(until, self.frames.rx.recv()).await {
                    Ok(Some(r)) => received.push(r),
                    _ => break,
                }
            }
        }
    }

    /// The frames of `received` that can be judged now. Frames of a simulator whose reset
    /// reply has not been read yet wait in `early` for it: step 0 can overtake the reply, and
    /// a free-running simulator sends on without waiting, so up to one episode's bundles are
    /// kept, never more.
    fn hold_early_frames(
        &self,
        received: Vec<pubsub::Received>,
        jobs: &Jobs,
        early: &mut BTreeMap<String, Vec<pubsub::Received>>,
    ) -> Vec<pubsub::Received> {
        let starting_sim = |r: &pubsub::Received| match self.ks.parse(&r.key) {
            Some(ParsedKey::Sim(from, SimKey::Frames)) => jobs
                .starting
                .contains_key(from.as_str())
                .then(|| from.to_string()),
            _ => None,
        };
        let mut ready = Vec::with_capacity(received.len());
        for r in received {
            let Some(sim) = starting_sim(&r) else {
                ready.push(r);
                continue;
            };
            let cap = jobs
                .starting
                .get(&sim)
                .map_or(0, |j| j.max_steps as usize + 1);
            let kept = early.entry(sim).or_default();
            if kept.len() < cap {
                kept.push(r);
            }
        }
        ready
    }

    /// Runs every job on the simulators present (and any that join), `actor` driving the
    /// policy and mixed jobs, `sink` seeing every accepted bundle. Returns one outcome per job.
    pub async fn run_jobs(
        &mut self,
        jobs: Vec<EpisodeJob>,
        mut actor: Option<&mut dyn Actor>,
        sink: &mut FrameSink<'_>,
    ) -> Result<Vec<EpisodeOutcome>> {
        let mut jobs = Jobs {
            queue: jobs.into(),
            ..Default::default()
        };
        let started = std::time::Instant::now();
        let (mut frames_seen, mut infer_s, mut batches) = (0u64, 0f64, 0u64);
        // Moved on whenever an episode starts or a frame is accepted: with nothing running
        // for `join_timeout`, no simulator can do the work that is left.
        let mut progress_at = Instant::now();
        let mut resets: FuturesUnordered<ResetFuture> = FuturesUnordered::new();
        let mut early: BTreeMap<String, Vec<pubsub::Received>> = BTreeMap::new();
        loop {
            let before = jobs.active.len() + jobs.starting.len();
            self.assign(&mut jobs, &mut resets).await;
            if jobs.active.len() + jobs.starting.len() > before {
                progress_at = Instant::now();
            }
            if jobs.active.is_empty() && jobs.starting.is_empty() && jobs.queue.is_empty() {
                break;
            }
            let idle_deadline = progress_at + self.cfg.join_timeout;
            if jobs.active.is_empty() && jobs.starting.is_empty() && Instant::now() >= idle_deadline
            {
                return Err(self.stuck_error(&jobs));
            }
            let wake = self.next_wake(&jobs, idle_deadline);
            let mut received = Vec::new();
            tokio::select! {
                // Replies first: a simulator publishes step 0 right after its reply.
                biased;
                Some((sim, r)) = resets.next(), if !resets.is_empty() => {
                    let frames = early.remove(&sim).unwrap_or_default();
                    if !self.reset_done(&sim, r, &mut jobs) || frames.is_empty() {
                        continue;
                    }
                    received.extend(frames);
                },
                ev = self.events.recv() => match ev {
                    Some(ev) => { self.on_event(ev, &mut jobs).await?; continue; }
                    None => return Err(LearnerError::Other("discovery stopped".into())),
                },
                r = self.frames.rx.recv() => match r {
                    Some(r) => received.push(r),
                    None => return Err(LearnerError::Other("frame subscription closed".into())),
                },
                _ = tokio::time::sleep_until(wake) => {
                    // Liveliness normally reports a dead simulator first; this catches a hung one.
                    self.check_stalls(&mut jobs);
                    continue;
                }
            }
            self.gather_batch(&mut received, actor.is_some(), jobs.active.len())
                .await;
            let received = self.hold_early_frames(received, &jobs, &mut early);
            frames_seen += received.len() as u64;
            let mut pending: Vec<Pending> = Vec::new();
            for r in &received {
                let bytes = r.bytes();
                if let Some(p) = self.on_frame(&r.key, &bytes, &mut jobs, sink)? {
                    progress_at = Instant::now();
                    pending.push(p);
                }
            }
            // A simulator that went quiet is noticed even while the others keep sending.
            self.check_stalls(&mut jobs);
            let t = std::time::Instant::now();
            batches += self.answer(pending, actor.as_deref_mut()).await?;
            infer_s += t.elapsed().as_secs_f64();
        }
        let secs = started.elapsed().as_secs_f64();
        tracing::debug!(
            episodes = jobs.outcomes.len(),
            frames = frames_seen,
            frames_per_s = frames_seen as f64 / secs.max(1e-9),
            inference_s = infer_s,
            batches,
            "episodes done in {secs:.1} s"
        );
        let dropped = self.frames.dropped();
        if dropped > 0 {
            tracing::warn!(dropped, "frames dropped because the learner fell behind");
        }
        if self.beyond_end > 0 {
            tracing::warn!(
                total = self.beyond_end,
                "bundles with a step beyond their episode's end rejected so far (forged, or a simulator that does not stop)"
            );
        }
        Ok(jobs.outcomes)
    }

    fn stuck_error(&self, jobs: &Jobs) -> LearnerError {
        let wait = self.cfg.join_timeout;
        LearnerError::Other(if self.sims.is_empty() && self.quarantined.is_empty() {
            format!("no {} simulator joined within {wait:?}", self.family)
        } else {
            format!(
                "no {} simulator could run the remaining episodes within {wait:?}: {}",
                self.family,
                self.why_stuck(jobs)
            )
        })
    }

    /// Handles one received frame; returns the action it needs, if any.
    fn on_frame(
        &mut self,
        key: &str,
        bytes: &[u8],
        jobs: &mut Jobs,
        sink: &mut FrameSink<'_>,
    ) -> Result<Option<Pending>> {
        let Some(ParsedKey::Sim(from, SimKey::Frames)) = self.ks.parse(key) else {
            self.rejects.unknown_key(key);
            return Ok(None);
        };
        let sim = from.as_str();
        let (Some(h), Some(a)) = (self.sims.get(sim), jobs.active.get(sim)) else {
            return Ok(None);
        };
        let frame = match judge(bytes, &h.info, h.center, a) {
            Verdict::Ignore => return Ok(None),
            Verdict::Reject(e) => {
                self.beyond_end += 1;
                self.rejects.record(key, &e);
                return Ok(None);
            }
            Verdict::Fail(reason, e) => {
                if let Some(e) = e {
                    self.rejects.record(key, &e);
                }
                self.fail_episode(sim, &reason, jobs);
                return Ok(None);
            }
            Verdict::Accept(f) => f,
        };
        let (Some(h), Some(a)) = (self.sims.get_mut(sim), jobs.active.get_mut(sim)) else {
            return Ok(None);
        };
        let b = &frame.bundle;
        a.last_step = Some(b.step);
        a.last_frame = Instant::now();
        sink(&frame, &h.info, &a.job)?;
        let s = &b.state;
        if b.step > 0 && !s.intervening {
            // Distance to the reference path: 3-D for flying vehicles, as the 2.5 m takeover
            // rule measures it (vertical_error is 0 on the ground).
            a.cte_sum += s.cross_track_error.hypot(s.vertical_error) as f64;
            a.cte_n += 1;
        }
        if b.driver == Driver::Fallback {
            a.fallback += 1;
        }
        if b.step % self.cfg.trajectory_stride == 0 || b.done {
            let [ref_x, ref_y] = s.reference_point();
            a.traj.push(TrajPoint {
                x: s.position[0],
                y: s.position[1],
                ref_x,
                ref_y,
                intervening: s.intervening,
            });
        }
        if !b.done {
            let needs_policy = !matches!(a.job.driver, DriverMode::Expert);
            let push = a
                .job
                .disturbance
                .and_then(|d| d.push(a.job.seed, b.step, h.info.episode.dt, &h.info.actions));
            return Ok(Some(Pending {
                sim: sim.to_string(),
                episode: b.episode,
                step: b.step,
                image: needs_policy.then(|| frame.rgb[h.center].to_vec()),
                size: (b.image.width as usize, b.image.height as usize),
                push,
                expert: if push.is_some() {
                    b.expert_action.clone()
                } else {
                    Vec::new()
                },
            }));
        }
        h.strikes = 0;
        let takeover = h.info.episode.takeover_s as f64;
        if let Some(a) = jobs.active.remove(sim) {
            jobs.outcomes.push(EpisodeOutcome {
                key: a.job.key,
                sim_id: sim.to_string(),
                seed: a.job.seed,
                steps: b.step,
                sim_time_s: b.sim_time,
                interventions: s.interventions,
                mean_cte_m: if a.cte_n > 0 {
                    a.cte_sum / a.cte_n as f64
                } else {
                    0.0
                },
                autonomy_pct: autonomy_pct(s.interventions as f64 * takeover, b.sim_time.max(1e-9)),
                fallback_steps: a.fallback,
                takeover_s: takeover,
                trajectory: a.traj,
            });
        }
        Ok(None)
    }

    /// Answers every pending bundle, with one batched inference per image size (simulators
    /// may render different sizes); returns the number of inference batches.
    async fn answer(
        &mut self,
        pending: Vec<Pending>,
        actor: Option<&mut (dyn Actor + '_)>,
    ) -> Result<u64> {
        let mut values: Vec<Vec<f32>> = vec![Vec::new(); pending.len()];
        let mut batches = 0;
        if let Some(actor) = actor {
            let mut sizes: Vec<(usize, usize)> = pending
                .iter()
                .filter(|p| p.image.is_some())
                .map(|p| p.size)
                .collect();
            sizes.sort_unstable();
            sizes.dedup();
            for size in sizes {
                let idx: Vec<usize> = (0..pending.len())
                    .filter(|&i| pending[i].image.is_some() && pending[i].size == size)
                    .collect();
                let imgs: Vec<&[u8]> = idx
                    .iter()
                    .filter_map(|&i| pending[i].image.as_deref())
                    .collect();
                let out = tokio::task::block_in_place(|| actor.act(&imgs, size.0, size.1))?;
                batches += 1;
                for (k, i) in idx.into_iter().enumerate() {
                    values[i] = out[k].clone();
                }
            }
        }
        for (p, mut v) in pending.iter().zip(values) {
            let Some(handle) = self.sims.get(&p.sim) else {
                continue;
            };
            if let Some(push) = p.push {
                if v.is_empty() {
                    // No actor: the expert drives, and meets the same push a policy would.
                    v.clone_from(&p.expert);
                }
                disturbance::apply(&mut v, push, &handle.info.actions);
            }
            let a = Action {
                version: SCHEMA_VERSION,
                sim_id: p.sim.clone(),
                episode: p.episode,
                step: p.step,
                values: v,
            };
            if let Err(e) = handle.actions.put(codec::encode(&a)).await {
                tracing::warn!(sim = p.sim, "action publish failed: {e}");
            }
        }
        Ok(batches)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::tests::sim_info;

    fn info() -> SimInfo {
        sim_info("g0", &["left", "center", "right"], &[0.1, 0.0, -0.1])
    }

    fn job(max_steps: u32) -> EpisodeJob {
        EpisodeJob {
            key: "collect/route-1".into(),
            seed: 1,
            theme: "rural".into(),
            driver: DriverMode::Expert,
            max_steps,
            cameras: None,
            disturbance: None,
        }
    }

    /// A valid bundle of step `step` of episode 5, for `info()`, that `edit` may spoil.
    fn bundle_bytes(step: u64, edit: impl FnOnce(&mut FrameBundle<'_>)) -> Vec<u8> {
        let img = vec![9u8; info().image.rgb8_len()];
        encode_bundle(step, info().image, &[&img, &img, &img], edit)
    }

    fn encode_bundle(
        step: u64,
        image: ImageSpec,
        imgs: &[&[u8]],
        edit: impl FnOnce(&mut FrameBundle<'_>),
    ) -> Vec<u8> {
        let mut b = FrameBundle {
            version: SCHEMA_VERSION,
            sim_id: Cow::Borrowed("g0"),
            episode: 5,
            step,
            sim_time: step as f64 * 0.1,
            image,
            images: imgs.iter().map(|i| serde_bytes::Bytes::new(i)).collect(),
            expert_action: vec![0.25],
            applied_action: if step == 0 { vec![] } else { vec![0.1] },
            driver: Driver::Expert,
            state: VehicleState {
                progress: 0.5,
                ..Default::default()
            },
            done: false,
            route: None,
        };
        edit(&mut b);
        codec::encode(&b)
    }

    fn verdict(bytes: &[u8], last_step: Option<u64>, max_steps: u32) -> &'static str {
        let mut a = Active::new(job(max_steps), 5);
        a.last_step = last_step;
        match judge(bytes, &info(), 1, &a) {
            Verdict::Ignore => "ignore",
            Verdict::Reject(_) => "reject",
            Verdict::Fail(..) => "fail",
            Verdict::Accept(_) => "accept",
        }
    }

    #[test]
    fn bundles_in_step_order_are_accepted_and_others_are_not() {
        assert_eq!(verdict(&bundle_bytes(0, |_| ()), None, 10), "accept");
        assert_eq!(verdict(&bundle_bytes(4, |_| ()), Some(3), 10), "accept");
        // A duplicate or an older step, or another episode: ignored, the episode goes on.
        assert_eq!(verdict(&bundle_bytes(3, |_| ()), Some(3), 10), "ignore");
        assert_eq!(verdict(&bundle_bytes(2, |_| ()), Some(3), 10), "ignore");
        assert_eq!(
            verdict(&bundle_bytes(4, |b| b.episode = 4), Some(3), 10),
            "ignore"
        );
        // A gap: the episode cannot be kept whole.
        assert_eq!(verdict(&bundle_bytes(6, |_| ()), Some(3), 10), "fail");
        assert_eq!(verdict(&bundle_bytes(1, |_| ()), None, 10), "fail");
        // A step no episode of this job has (the forged 2^63): rejected alone, and it does not
        // move the expected step.
        assert_eq!(
            verdict(&bundle_bytes(1 << 63, |_| ()), Some(3), 10),
            "reject"
        );
        assert_eq!(verdict(&bundle_bytes(11, |_| ()), Some(3), 10), "reject");
    }

    #[test]
    fn an_episode_ends_only_where_it_can() {
        let done = |b: &mut FrameBundle<'_>| b.done = true;
        assert_eq!(verdict(&bundle_bytes(10, done), Some(9), 10), "accept");
        // A forged early `done` (the route half done, steps left): not a finished episode.
        assert_eq!(verdict(&bundle_bytes(6, done), Some(5), 10), "fail");
        // The route is complete before max_steps: a real end.
        let finished = |b: &mut FrameBundle<'_>| {
            b.done = true;
            b.state.progress = 1.0;
        };
        assert_eq!(verdict(&bundle_bytes(6, finished), Some(5), 10), "accept");
    }

    #[test]
    fn bundles_that_contradict_the_sim_info_fail_their_episode() {
        let cases: Vec<(&str, Vec<u8>)> = vec![
            (
                "two expert values for one action",
                bundle_bytes(0, |b| b.expert_action = vec![0.1, 0.2]),
            ),
            (
                "an extreme expert value",
                bundle_bytes(0, |b| b.expert_action = vec![3e38]),
            ),
            ("a 1x1 image where 16x8 is declared", {
                let px = [1u8; 3];
                let one = ImageSpec {
                    width: 1,
                    height: 1,
                    ..info().image
                };
                encode_bundle(0, one, &[&px, &px, &px], |_| ())
            }),
            (
                "png declared, rgb8 declared in SimInfo",
                bundle_bytes(0, |b| b.image.encoding = ImageEncoding::Png),
            ),
            (
                "progress beyond the route",
                bundle_bytes(0, |b| b.state.progress = 7.0),
            ),
            ("the center camera left out", {
                let img = vec![9u8; info().image.rgb8_len()];
                encode_bundle(0, info().image, &[&img, &[], &img], |_| ())
            }),
            ("not CBOR", vec![0xff, 0x00, 0x13]),
        ];
        for (what, bytes) in cases {
            assert_eq!(verdict(&bytes, None, 10), "fail", "{what}");
        }
    }

    #[test]
    fn png_images_are_decoded_and_garbage_fails() {
        let mut i = info();
        i.image.encoding = ImageEncoding::Png;
        let (w, h) = (i.image.width, i.image.height);
        let mut png = Vec::new();
        let pixels: Vec<u8> = (0..w * h * 3).map(|k| (k % 251) as u8).collect();
        image::RgbImage::from_raw(w, h, pixels.clone())
            .unwrap()
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let garbage = vec![0x89u8, b'P', b'N', b'G', 1, 2, 3, 4];
        for (imgs, want) in [(&png, "accept"), (&garbage, "fail")] {
            let bytes = encode_bundle(0, i.image, &[imgs, imgs, imgs], |_| ());
            let a = Active::new(job(10), 5);
            match judge(&bytes, &i, 1, &a) {
                Verdict::Accept(f) => {
                    assert_eq!(want, "accept");
                    assert!(f.rgb.iter().all(|c| c.as_ref() == pixels.as_slice()));
                }
                Verdict::Fail(..) => assert_eq!(want, "fail"),
                _ => panic!("neither accepted nor failed"),
            }
        }
    }

    #[test]
    fn a_dataset_rig_is_decided_by_cameras_then_by_most_simulators() {
        let rig = RigNeeds {
            cameras: vec!["left".into(), "center".into(), "right".into()],
            n_actions: 1,
        };
        assert_eq!(rig.mismatch(&info()), None);
        let two = sim_info("a-fake", &["center", "right"], &[0.0, -0.1]);
        assert!(rig.mismatch(&two).unwrap().contains("cameras"));
        let mut more = info();
        more.actions.push(more.actions[0].clone());
        for c in &mut more.cameras {
            c.label_correction.push(0.0);
        }
        assert!(rig.mismatch(&more).unwrap().contains("2 actions"));

        // A fake with another rig, or a lone simulator with more actions, sorting first
        // decides nothing.
        more.sim_id = "a-more".into();
        let (g0, g1) = (
            info(),
            sim_info("g1", &["left", "center", "right"], &[0.1, 0.0, -0.1]),
        );
        let infos = [&two, &more, &g0, &g1];
        let got = majority_info(&infos, &rig.cameras).unwrap();
        assert_eq!((got.sim_id.as_str(), got.actions.len()), ("g0", 1));
        assert!(majority_info(&[&two], &rig.cameras).is_none());
    }

    #[test]
    fn outcomes_recorded_before_takeover_s_still_load() {
        let old = r#"{"key": "k", "sim_id": "g0", "seed": 101, "steps": 200, "sim_time_s": 20.0,
            "interventions": 1, "mean_cte_m": 0.3, "autonomy_pct": 70.0, "fallback_steps": 0,
            "trajectory": []}"#;
        let e: EpisodeOutcome = serde_json::from_str(old).unwrap();
        assert_eq!(e.takeover_s, 6.0);
    }
}
