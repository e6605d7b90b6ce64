//! The learner's view of the simulators of one family, over Zenoh only: discovery, episode
//! scheduling across every simulator present, lockstep actions with inference batched across
//! simulators, and per-episode metrics. Simulators may join or leave at any time; an episode
//! lost with its simulator is queued again for another one.

use crate::error::{LearnerError, Result};
use bridge::codec::{self, Limits};
use bridge::discovery::{self, DiscoveryEvent};
use bridge::keys::{KeySpace, NodeId, ParsedKey, SimKey};
use bridge::pubsub::{self, BoundedSubscriber, Stream};
use bridge::query::query_one;
use bridge::rejects::Rejects;
use bridge::wire::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;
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

fn design_takeover_s() -> f64 {
    6.0
}

struct SimHandle {
    info: SimInfo,
    actions: Publisher<'static>,
    center: usize,
}

struct Active {
    job: EpisodeJob,
    episode: u64,
    cte_sum: f64,
    cte_n: u64,
    fallback: u64,
    traj: Vec<TrajPoint>,
    last_step: Option<u64>,
}

/// Something that turns a batch of center-camera images into actions.
pub trait Actor {
    /// `images[k]` is RGB8 HWC of `width × height`.
    fn act(&mut self, images: &[&[u8]], width: usize, height: usize) -> Result<Vec<Vec<f32>>>;
}

impl Actor for crate::policy::Policy {
    fn act(&mut self, images: &[&[u8]], width: usize, height: usize) -> Result<Vec<Vec<f32>>> {
        self.act_resized(images, width, height)
    }
}

/// What the pool hands to the caller for every received bundle of a running job.
pub type FrameSink<'s> = dyn FnMut(&FrameBundle<'_>, &SimInfo, &EpisodeJob) -> Result<()> + 's;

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
}

impl Default for PoolConfig {
    fn default() -> Self {
        PoolConfig {
            control_timeout: Duration::from_secs(5),
            stall_timeout: Duration::from_secs(20),
            join_timeout: Duration::from_secs(60),
            trajectory_stride: 1,
            batch_window: Duration::from_millis(3),
        }
    }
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
    pub rejects: Rejects,
    /// Simulators that left while running an episode.
    pub lost_episodes: u64,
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
        let frames = pubsub::subscribe_bounded(session, ks.all_sims(SimKey::Frames), 1024).await?;
        let events = discovery::watch_sims(session, ks, Duration::from_secs(3)).await?;
        Ok(SimPool {
            session: session.clone(),
            ks: ks.clone(),
            family,
            cfg,
            sims: BTreeMap::new(),
            events,
            frames,
            rejects: Rejects::default(),
            lost_episodes: 0,
        })
    }

    pub fn sim_infos(&self) -> Vec<SimInfo> {
        self.sims.values().map(|s| s.info.clone()).collect()
    }

    pub fn len(&self) -> usize {
        self.sims.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sims.is_empty()
    }

    async fn on_event(
        &mut self,
        ev: DiscoveryEvent,
        active: &mut BTreeMap<String, Active>,
        queue: &mut VecDeque<EpisodeJob>,
    ) -> Result<()> {
        match ev {
            DiscoveryEvent::Joined(info) => {
                if info.family != self.family {
                    return Ok(());
                }
                let id = NodeId::new(info.sim_id.clone())?;
                let Some(center) = info.camera_index(POLICY_CAMERA) else {
                    tracing::warn!(sim = %id, "simulator has no camera named center; ignoring it");
                    return Ok(());
                };
                let actions = pubsub::publisher(
                    &self.session,
                    self.ks.sim(&id, SimKey::Action),
                    Stream::Actions,
                )
                .await?;
                pubsub::wait_matching(&actions, Duration::from_secs(3)).await;
                tracing::info!(sim = %id, simulator = info.simulator, "simulator joined");
                self.sims.insert(
                    info.sim_id.clone(),
                    SimHandle {
                        info: *info,
                        actions,
                        center,
                    },
                );
            }
            DiscoveryEvent::Left(id) => {
                if self.sims.remove(id.as_str()).is_some() {
                    tracing::warn!(sim = %id, "simulator left");
                }
                if let Some(a) = active.remove(id.as_str()) {
                    self.lost_episodes += 1;
                    tracing::warn!(sim = %id, job = a.job.key, "episode lost with its simulator; queued again");
                    queue.push_front(a.job);
                }
            }
        }
        Ok(())
    }

    /// Waits until at least `n` simulators are present (or `timeout` passed); returns how many.
    pub async fn wait_for(&mut self, n: usize, timeout: Duration) -> Result<usize> {
        let deadline = tokio::time::Instant::now() + timeout;
        let (mut a, mut q) = (BTreeMap::new(), VecDeque::new());
        while self.sims.len() < n {
            match tokio::time::timeout_at(deadline, self.events.recv()).await {
                Ok(Some(ev)) => self.on_event(ev, &mut a, &mut q).await?,
                Ok(None) | Err(_) => break,
            }
        }
        Ok(self.sims.len())
    }

    async fn start(&self, sim: &str, job: &EpisodeJob) -> Result<u64> {
        let id = NodeId::new(sim)?;
        let req = ControlRequest {
            version: SCHEMA_VERSION,
            command: ControlCommand::Reset(ResetRequest {
                seed: job.seed,
                theme: Some(job.theme.clone()),
                driver: Some(job.driver),
                speed: None,
                max_steps: Some(job.max_steps),
                noise_seed: Some(job.seed.wrapping_mul(7919).wrapping_add(17)),
                cameras: job.cameras.clone(),
            }),
        };
        let bytes = query_one(
            &self.session,
            &self.ks.sim(&id, SimKey::Control),
            Some(codec::encode(&req)),
            self.cfg.control_timeout,
        )
        .await?;
        let reply: ControlReply = codec::decode_plain(&bytes, &Limits::default())?;
        Ok(reply.episode)
    }

    /// Runs every job on the simulators present (and any that join), `actor` driving the
    /// policy and mixed jobs, `sink` seeing every bundle. Returns one outcome per job.
    pub async fn run_jobs(
        &mut self,
        jobs: Vec<EpisodeJob>,
        mut actor: Option<&mut dyn Actor>,
        sink: &mut FrameSink<'_>,
    ) -> Result<Vec<EpisodeOutcome>> {
        let mut queue: VecDeque<EpisodeJob> = jobs.into();
        let mut active: BTreeMap<String, Active> = BTreeMap::new();
        let mut outcomes = Vec::new();
        let limits = Limits::default();
        let started = std::time::Instant::now();
        let (mut frames_seen, mut infer_s, mut batches) = (0u64, 0f64, 0u64);
        loop {
            // Give every idle simulator a job.
            let idle: Vec<String> = self
                .sims
                .keys()
                .filter(|k| !active.contains_key(*k))
                .cloned()
                .collect();
            for sim in idle {
                let Some(job) = queue.pop_front() else { break };
                match self.start(&sim, &job).await {
                    Ok(episode) => {
                        active.insert(
                            sim,
                            Active {
                                job,
                                episode,
                                cte_sum: 0.0,
                                cte_n: 0,
                                fallback: 0,
                                traj: Vec::new(),
                                last_step: None,
                            },
                        );
                    }
                    Err(e) => {
                        tracing::warn!(sim, job = job.key, "reset failed: {e}");
                        queue.push_front(job);
                        if matches!(e, LearnerError::Bridge(bridge::BridgeError::Remote { .. })) {
                            return Err(e);
                        }
                    }
                }
            }
            if active.is_empty() && queue.is_empty() {
                break;
            }
            let wait = if active.is_empty() {
                self.cfg.join_timeout
            } else {
                self.cfg.stall_timeout
            };
            let mut received = Vec::new();
            tokio::select! {
                ev = self.events.recv() => match ev {
                    Some(ev) => { self.on_event(ev, &mut active, &mut queue).await?; continue; }
                    None => return Err(LearnerError::Other("discovery stopped".into())),
                },
                r = self.frames.rx.recv() => match r {
                    Some(r) => received.push(r),
                    None => return Err(LearnerError::Other("frame subscription closed".into())),
                },
                _ = tokio::time::sleep(wait) => {
                    if active.is_empty() {
                        return Err(LearnerError::Other(format!("no {} simulator joined within {:?}", self.family, wait)));
                    }
                    // Liveliness normally reports a dead simulator first; this catches a hung one.
                    for (sim, a) in std::mem::take(&mut active) {
                        tracing::warn!(sim, job = a.job.key, "no frame for {:?}; dropping the simulator", wait);
                        self.sims.remove(&sim);
                        self.lost_episodes += 1;
                        queue.push_front(a.job);
                    }
                    continue;
                }
            }
            // Everything already queued joins this batch, so inference covers all simulators.
            while let Ok(r) = self.frames.rx.try_recv() {
                received.push(r);
            }
            // Lockstep simulators answer our actions at about the same time: wait a moment for
            // the others, so one inference serves them all instead of one call per frame.
            if actor.is_some() && received.len() < active.len() {
                let until = tokio::time::Instant::now() + self.cfg.batch_window;
                while received.len() < active.len() {
                    match tokio::time::timeout_at(until, self.frames.rx.recv()).await {
                        Ok(Some(r)) => received.push(r),
                        _ => break,
                    }
                }
            }

            struct Pending {
                sim: String,
                episode: u64,
                step: u64,
                image: Option<Vec<u8>>,
                size: (usize, usize),
            }
            let mut pending: Vec<Pending> = Vec::new();
            frames_seen += received.len() as u64;
            for r in &received {
                let Some(ParsedKey::Sim(from, SimKey::Frames)) = self.ks.parse(&r.key) else {
                    self.rejects.unknown_key(&r.key);
                    continue;
                };
                let (Some(handle), Some(act)) =
                    (self.sims.get(from.as_str()), active.get_mut(from.as_str()))
                else {
                    continue;
                };
                let bytes = r.bytes();
                let b = match codec::decode_frame_bundle(
                    &bytes,
                    Some(from.as_str()),
                    Some(handle.info.cameras.len()),
                    &limits,
                ) {
                    Ok(b) if !b.images[handle.center].is_empty() => b,
                    Ok(_) => {
                        // Its simulator left out the one camera every job renders.
                        let e = codec::WireError::BadShape("the center image is empty".into());
                        self.rejects.record(&r.key, &e);
                        continue;
                    }
                    Err(e) => {
                        self.rejects.record(&r.key, &e);
                        continue;
                    }
                };
                if b.episode != act.episode || act.last_step.is_some_and(|s| b.step <= s) {
                    continue;
                }
                act.last_step = Some(b.step);
                sink(&b, &handle.info, &act.job)?;
                let s = &b.state;
                if b.step > 0 && !s.intervening {
                    // Distance to the reference path: 3-D for flying vehicles, as the
                    // 2.5 m takeover rule measures it (vertical_error is 0 on the ground).
                    act.cte_sum += s.cross_track_error.hypot(s.vertical_error) as f64;
                    act.cte_n += 1;
                }
                if b.driver == Driver::Fallback {
                    act.fallback += 1;
                }
                if b.step % self.cfg.trajectory_stride == 0 || b.done {
                    // The reference point lies `cte` to the vehicle's left (cte > 0: right of path).
                    let (sy, cy) = s.yaw.sin_cos();
                    act.traj.push(TrajPoint {
                        x: s.position[0],
                        y: s.position[1],
                        ref_x: s.position[0] - sy * s.cross_track_error,
                        ref_y: s.position[1] + cy * s.cross_track_error,
                        intervening: s.intervening,
                    });
                }
                if b.done {
                    let Some(a) = active.remove(from.as_str()) else {
                        continue;
                    };
                    let takeover = handle.info.episode.takeover_s as f64;
                    let elapsed = b.sim_time.max(1e-9);
                    outcomes.push(EpisodeOutcome {
                        key: a.job.key.clone(),
                        sim_id: from.to_string(),
                        seed: a.job.seed,
                        steps: b.step,
                        sim_time_s: b.sim_time,
                        interventions: s.interventions,
                        mean_cte_m: if a.cte_n > 0 {
                            a.cte_sum / a.cte_n as f64
                        } else {
                            0.0
                        },
                        autonomy_pct: crate::evaluation::autonomy_pct(
                            s.interventions as f64 * takeover,
                            elapsed,
                        ),
                        fallback_steps: a.fallback,
                        takeover_s: takeover,
                        trajectory: a.traj,
                    });
                    continue;
                }
                let needs_policy = !matches!(act.job.driver, DriverMode::Expert);
                pending.push(Pending {
                    sim: from.to_string(),
                    episode: b.episode,
                    step: b.step,
                    image: needs_policy.then(|| b.images[handle.center].to_vec()),
                    size: (b.image.width as usize, b.image.height as usize),
                });
            }

            // One batched inference per image size (simulators may render different sizes).
            let mut values: Vec<Vec<f32>> = vec![Vec::new(); pending.len()];
            if let Some(actor) = actor.as_deref_mut() {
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
                    let t = std::time::Instant::now();
                    let out = tokio::task::block_in_place(|| actor.act(&imgs, size.0, size.1))?;
                    infer_s += t.elapsed().as_secs_f64();
                    batches += 1;
                    for (k, i) in idx.into_iter().enumerate() {
                        values[i] = out[k].clone();
                    }
                }
            }
            for (p, v) in pending.iter().zip(values) {
                let Some(handle) = self.sims.get(&p.sim) else {
                    continue;
                };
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
        }
        let secs = started.elapsed().as_secs_f64();
        tracing::debug!(
            episodes = outcomes.len(),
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
        Ok(outcomes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outcomes_recorded_before_takeover_s_still_load() {
        let old = r#"{"key": "k", "sim_id": "g0", "seed": 101, "steps": 200, "sim_time_s": 20.0,
            "interventions": 1, "mean_cte_m": 0.3, "autonomy_pct": 70.0, "fallback_steps": 0,
            "trajectory": []}"#;
        let e: EpisodeOutcome = serde_json::from_str(old).unwrap();
        assert_eq!(e.takeover_s, 6.0);
    }
}
