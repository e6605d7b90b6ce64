//! The adapter loop: serves any [`Simulator`] over the bridge.
//!
//! It answers `info` and `control` queries, holds a liveliness token, publishes one frame
//! bundle per step, and in lockstep mode waits for the action of each step up to a deadline,
//! after which the expert drives that step and a late action is counted. It turns the
//! simulator's "off course" into interventions with an expert takeover of `takeover_s`
//! simulated seconds, and exposes its settings as live parameters.

use crate::simulator::{EpisodeConfig, RigConfig, SimError, Simulator};
use bridge::codec::{self, Limits};
use bridge::keys::{KeySpace, NodeId, Role, SimKey};
use bridge::latency::LatencyHistogram;
use bridge::params::{self, ParamStore};
use bridge::pubsub::{self, BoundedSubscriber, Stream};
use bridge::query::{reply_error, reply_ok};
use bridge::rejects::Rejects;
use bridge::wire::*;
use bridge::BridgeError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::borrow::Cow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zenoh::query::Query;
use zenoh::Session;

/// Errors that stop an adapter.
#[derive(Debug, thiserror::Error)]
pub enum AdapterError {
    #[error(transparent)]
    Bridge(#[from] BridgeError),
    #[error(transparent)]
    Param(#[from] bridge::params::ParamError),
    #[error(transparent)]
    Sim(#[from] SimError),
}

/// Settings of one served simulator; each is also a live parameter of the node.
#[derive(Clone, Debug)]
pub struct AdapterConfig {
    pub id: NodeId,
    /// Wait for the action of every step (reproducible) instead of running in real time.
    pub lockstep: bool,
    pub action_deadline: Duration,
    pub takeover_s: f32,
    pub max_steps: u32,
    /// Default forward speed, m/s.
    pub speed: f32,
    pub rig: RigConfig,
    /// Queue of received actions; older ones are dropped and counted when it is full.
    pub action_queue: usize,
}

impl AdapterConfig {
    pub fn new(id: NodeId, speed: f32, rig: RigConfig) -> Self {
        AdapterConfig {
            id,
            lockstep: true,
            action_deadline: Duration::from_millis(1000),
            takeover_s: 6.0,
            max_steps: 600,
            speed,
            rig,
            action_queue: 64,
        }
    }
}

/// Counters of one adapter, readable while it runs.
#[derive(Debug, Default)]
pub struct AdapterStats {
    pub frames: AtomicU64,
    pub episodes: AtomicU64,
    pub late_actions: AtomicU64,
    pub stale_actions: AtomicU64,
    pub interventions: AtomicU64,
    pub rejects: Arc<Rejects>,
    /// From handing a frame to Zenoh to receiving the action for its step.
    pub action_latency: LatencyHistogram,
}

impl AdapterStats {
    /// The counters as the `…/stats` queryable replies them.
    pub fn snapshot(&self, sim_id: &str) -> SimStats {
        SimStats {
            version: SCHEMA_VERSION,
            sim_id: sim_id.to_string(),
            frames: self.frames.load(Ordering::Relaxed),
            episodes: self.episodes.load(Ordering::Relaxed),
            late_actions: self.late_actions.load(Ordering::Relaxed),
            stale_actions: self.stale_actions.load(Ordering::Relaxed),
            rejects: self
                .rejects
                .summary()
                .into_iter()
                .map(|(k, n)| (k.to_string(), n))
                .collect(),
        }
    }
}

/// Ends a task when the adapter's run ends, however it ends.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Who drives the current episode.
#[derive(Clone, Copy, Debug)]
struct Episode {
    id: u64,
    mode: DriverMode,
    max_steps: u32,
}

struct Running {
    ep: Episode,
    step: u64,
    sim_time: f64,
    interventions: u32,
    takeover_until: Option<f64>,
    applied: Vec<f32>,
    driver: Driver,
    rng: ChaCha8Rng,
    /// Per camera: rendered and sent in this episode (ResetRequest::cameras).
    wanted: Vec<bool>,
    /// Lockstep steps in a row whose action missed the deadline.
    late_in_a_row: u32,
}

/// Late actions in a row after which a simulator says, once per episode, that nobody seems
/// to answer: Zenoh reports a matching subscriber even when access control drops every
/// message, so this is where a misconfigured ACL or a vanished learner becomes visible.
pub const LATE_IN_A_ROW_WARNING: u32 = 10;

/// What a control query did to the episode.
enum Control {
    Nothing,
    Started(Box<Running>),
    Stopped,
}

/// The node: owns the simulator and its Zenoh declarations.
pub struct Adapter {
    session: Session,
    ks: KeySpace,
    cfg: AdapterConfig,
    sim: Box<dyn Simulator>,
    params: ParamStore,
    stats: Arc<AdapterStats>,
    images: Vec<Vec<u8>>,
    /// The simulator's action ranges: fixed for its lifetime, so the per-step path reads them
    /// here instead of rebuilding them from the simulator every step.
    actions: Vec<ActionSpec>,
    next_episode: u64,
    /// When the current step's frame went to Zenoh.
    frame_sent: Option<std::time::Instant>,
}

fn param_f(params: &ParamStore, name: &str, default: f64) -> f64 {
    params.get_f64(name).unwrap_or(default)
}

impl Adapter {
    pub fn new(
        session: Session,
        ks: KeySpace,
        sim: Box<dyn Simulator>,
        cfg: AdapterConfig,
    ) -> Result<Self, AdapterError> {
        let params = ParamStore::new();
        params.register_float(
            "speed",
            cfg.speed as f64,
            0.1,
            60.0,
            "default forward speed, m/s (next reset)",
        )?;
        params.register_float(
            "camera_offset",
            cfg.rig.camera_offset as f64,
            0.0,
            3.0,
            "lateral offset of the side cameras, m (next reset)",
        )?;
        params.register_int(
            "width",
            cfg.rig.width as i64,
            8,
            1024,
            "image width, px (next reset)",
        )?;
        params.register_int(
            "height",
            cfg.rig.height as i64,
            8,
            1024,
            "image height, px (next reset)",
        )?;
        params.register_int(
            "action_deadline_ms",
            cfg.action_deadline.as_millis() as i64,
            1,
            600_000,
            "lockstep action deadline, ms",
        )?;
        params.register_bool(
            "lockstep",
            cfg.lockstep,
            "wait for each step's action (else run in real time)",
        )?;
        params.register_int(
            "max_steps",
            cfg.max_steps as i64,
            1,
            MAX_EPISODE_STEPS as i64,
            "default episode length, steps",
        )?;
        params.register_float(
            "takeover_s",
            cfg.takeover_s as f64,
            0.0,
            600.0,
            "expert takeover after an intervention, simulated s",
        )?;
        // One image buffer per camera (their number is fixed), reused for every frame.
        let images = vec![Vec::new(); sim.cameras().len()];
        let actions = sim.actions();
        Ok(Adapter {
            session,
            ks,
            cfg,
            sim,
            params,
            stats: Arc::default(),
            images,
            actions,
            next_episode: 1,
            frame_sent: None,
        })
    }

    pub fn stats(&self) -> Arc<AdapterStats> {
        self.stats.clone()
    }

    pub fn params(&self) -> ParamStore {
        self.params.clone()
    }

    /// The description served on `info`, from the simulator and the current parameters.
    /// The expert's action, clamped to the declared ranges and finite, as the Python adapter
    /// does: learners reject bundles whose expert contradicts the `SimInfo`, and a NaN must
    /// never go out.
    fn expert(&mut self) -> Vec<f32> {
        let raw = self.sim.expert_action();
        raw.iter()
            .zip(&self.actions)
            .map(|(v, s)| {
                if v.is_finite() {
                    v.clamp(s.min, s.max)
                } else {
                    0.0
                }
            })
            .collect()
    }

    pub fn info(&self) -> SimInfo {
        SimInfo {
            version: SCHEMA_VERSION,
            sim_id: self.cfg.id.to_string(),
            family: self.sim.family(),
            simulator: self.sim.name().to_string(),
            cameras: self.sim.cameras(),
            image: self.sim.image_spec(),
            actions: self.actions.clone(),
            episode: EpisodeInfo {
                dt: self.sim.dt(),
                max_steps: self
                    .params
                    .get_i64("max_steps")
                    .unwrap_or(self.cfg.max_steps as i64) as u32,
                lockstep: self.params.get_bool("lockstep").unwrap_or(true),
                action_deadline_ms: self.deadline().as_millis() as u32,
                takeover_s: self.takeover_s(),
                themes: self.sim.themes(),
            },
        }
    }

    fn deadline(&self) -> Duration {
        Duration::from_millis(self.params.get_i64("action_deadline_ms").unwrap_or(1000) as u64)
    }

    fn takeover_s(&self) -> f32 {
        param_f(&self.params, "takeover_s", 6.0) as f32
    }

    fn rig(&self) -> RigConfig {
        RigConfig {
            camera_offset: param_f(
                &self.params,
                "camera_offset",
                self.cfg.rig.camera_offset as f64,
            ) as f32,
            width: self
                .params
                .get_i64("width")
                .unwrap_or(self.cfg.rig.width as i64) as u32,
            height: self
                .params
                .get_i64("height")
                .unwrap_or(self.cfg.rig.height as i64) as u32,
            labels: self.cfg.rig.labels,
        }
    }

    /// Validates a reset and starts the episode.
    fn start_episode(&mut self, r: &ResetRequest) -> Result<Running, (String, String)> {
        let bad = |m: String| ("bad_request".to_string(), m);
        let theme = match &r.theme {
            Some(t) => t.clone(),
            None => self.sim.themes().first().cloned().unwrap_or_default(),
        };
        if !self.sim.themes().contains(&theme) {
            return Err(bad(
                SimError::UnknownTheme(theme, self.sim.themes()).to_string()
            ));
        }
        let speed = r
            .speed
            .unwrap_or(param_f(&self.params, "speed", self.cfg.speed as f64) as f32);
        if !(speed.is_finite() && speed > 0.0 && speed <= 60.0) {
            return Err(bad(format!("speed must be in (0, 60] m/s, got {speed}")));
        }
        let mode = r.driver.unwrap_or(DriverMode::Expert);
        if let DriverMode::Mixed { beta } = mode {
            if !(0.0..=1.0).contains(&beta) {
                return Err(bad(format!("mixed beta must be in [0, 1], got {beta}")));
            }
        }
        let max_steps = r.max_steps.unwrap_or(
            self.params
                .get_i64("max_steps")
                .unwrap_or(self.cfg.max_steps as i64) as u32,
        );
        if max_steps == 0 {
            return Err(bad("max_steps must be at least 1".into()));
        }
        let names: Vec<String> = self.sim.cameras().into_iter().map(|c| c.name).collect();
        let wanted = match &r.cameras {
            None => vec![true; names.len()],
            Some(asked) => {
                if asked.is_empty() {
                    return Err(bad("cameras, when given, must name at least one".into()));
                }
                if let Some(unknown) = asked.iter().find(|a| !names.contains(a)) {
                    return Err(bad(format!(
                        "no camera named {unknown:?}; the rig has {names:?}"
                    )));
                }
                names.iter().map(|n| asked.contains(n)).collect()
            }
        };
        let rig = self.rig();
        self.sim
            .configure_rig(&rig)
            .map_err(|e| bad(e.to_string()))?;
        let noise_seed = r.noise_seed.unwrap_or(r.seed);
        self.sim
            .reset(&EpisodeConfig {
                seed: r.seed,
                theme,
                speed,
                noise_seed,
            })
            .map_err(|e| bad(e.to_string()))?;
        let id = self.next_episode;
        self.next_episode += 1;
        self.stats.episodes.fetch_add(1, Ordering::Relaxed);
        Ok(Running {
            ep: Episode {
                id,
                mode,
                max_steps,
            },
            step: 0,
            sim_time: 0.0,
            interventions: 0,
            takeover_until: None,
            applied: Vec::new(),
            driver: Driver::Expert,
            rng: ChaCha8Rng::seed_from_u64(noise_seed ^ 0x5eed_d1ce),
            wanted,
            late_in_a_row: 0,
        })
    }

    async fn publish_frame(
        &mut self,
        publisher: &zenoh::pubsub::Publisher<'_>,
        run: &Running,
        expert: &[f32],
        done: bool,
    ) {
        let sim = &self.sim;
        let images = &mut self.images;
        tokio::task::block_in_place(|| sim.render_some(images, &run.wanted));
        let mut state = self.sim.state();
        state.intervening = run.takeover_until.is_some();
        state.interventions = run.interventions;
        let bundle = FrameBundle {
            version: SCHEMA_VERSION,
            sim_id: Cow::Borrowed(self.cfg.id.as_str()),
            episode: run.ep.id,
            step: run.step,
            sim_time: run.sim_time,
            image: self.sim.image_spec(),
            images: self
                .images
                .iter()
                .zip(&run.wanted)
                .map(|(v, &w)| serde_bytes::Bytes::new(if w { v } else { &[] }))
                .collect(),
            expert_action: expert.to_vec(),
            applied_action: run.applied.clone(),
            driver: run.driver,
            state,
            done,
        };
        // A fresh buffer per frame: Zenoh takes ownership of it, so nothing is copied again.
        let mut buf = Vec::with_capacity(codec::frame_capacity_hint(&bundle));
        codec::encode_into(&bundle, &mut buf);
        self.frame_sent = Some(std::time::Instant::now());
        match publisher.put(buf).await {
            Ok(()) => {
                self.stats.frames.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => tracing::warn!(id = %self.cfg.id, "frame publish failed: {e}"),
        }
    }

    /// Serves until `shutdown` resolves.
    pub async fn run(
        mut self,
        shutdown: impl std::future::Future<Output = ()>,
    ) -> Result<(), AdapterError> {
        let ks = self.ks.clone();
        let id = self.cfg.id.clone();
        let info_q = self
            .session
            .declare_queryable(ks.sim(&id, SimKey::Info))
            .await
            .map_err(BridgeError::zenoh)?;
        let control_q = self
            .session
            .declare_queryable(ks.sim(&id, SimKey::Control))
            .await
            .map_err(BridgeError::zenoh)?;
        let mut actions: BoundedSubscriber = pubsub::subscribe_counted(
            &self.session,
            ks.sim(&id, SimKey::Action),
            self.cfg.action_queue,
            Some(self.stats.rejects.clone()),
        )
        .await?;
        let frames =
            pubsub::publisher(&self.session, ks.sim(&id, SimKey::Frames), Stream::Frames).await?;
        let _params = params::serve(&self.session, &ks, &id, self.params.clone()).await?;
        // Counters are atomics: served by their own task, they answer even mid-step.
        let stats_q = self
            .session
            .declare_queryable(ks.sim(&id, SimKey::Stats))
            .await
            .map_err(BridgeError::zenoh)?;
        let (stats, stats_key, stats_id) = (
            self.stats.clone(),
            ks.sim(&id, SimKey::Stats),
            id.to_string(),
        );
        let _stats_task = AbortOnDrop(tokio::spawn(async move {
            while let Ok(q) = stats_q.recv_async().await {
                reply_ok(&q, &stats_key, codec::encode(&stats.snapshot(&stats_id))).await;
            }
        }));
        // The token comes last, so whoever sees it can already query everything above.
        let _token = bridge::discovery::announce(&self.session, &ks, Role::Sim, &id).await?;
        tracing::info!(%id, family = %self.sim.family(), simulator = self.sim.name(), "simulator ready");

        let limits = Limits::default();
        let n_actions = self.actions.len();
        let info_key = ks.sim(&id, SimKey::Info);
        let control_key = ks.sim(&id, SimKey::Control);
        let mut running: Option<Running> = None;
        let mut pending_expert: Vec<f32> = Vec::new();
        tokio::pin!(shutdown);

        loop {
            let Some(mut run) = running.take() else {
                // Idle: serve queries until a reset.
                tokio::select! {
                    _ = &mut shutdown => break,
                    Ok(q) = info_q.recv_async() => { reply_ok(&q, &info_key, codec::encode(&self.info())).await; }
                    Ok(q) = control_q.recv_async() => {
                        if let Control::Started(r) = self.handle_control(&q, &control_key, &limits, None).await {
                            pending_expert = self.expert();
                            self.publish_frame(&frames, &r, &pending_expert, false).await;
                            running = Some(*r);
                        }
                    }
                    Some(a) = actions.rx.recv() => self.note_unexpected_action(&a, &limits, n_actions),
                }
                continue;
            };

            // Wait for this step's action (lockstep) or take the latest one (free-running).
            let lockstep = self.params.get_bool("lockstep").unwrap_or(true);
            let wait = if lockstep {
                self.deadline()
            } else {
                Duration::from_secs_f32(self.sim.dt())
            };
            let deadline = tokio::time::Instant::now() + wait;
            let mut got: Option<Vec<f32>> = None;
            let mut control = Control::Nothing;
            loop {
                tokio::select! {
                    _ = &mut shutdown => return Ok(()),
                    _ = tokio::time::sleep_until(deadline) => break,
                    Ok(q) = info_q.recv_async() => { reply_ok(&q, &info_key, codec::encode(&self.info())).await; }
                    Ok(q) = control_q.recv_async() => {
                        control = self.handle_control(&q, &control_key, &limits, Some(run.ep.id)).await;
                        if !matches!(control, Control::Nothing) { break; }
                    }
                    Some(a) = actions.rx.recv() => {
                        let bytes = a.bytes();
                        match codec::decode_action(&bytes, Some(id.as_str()), Some(n_actions), &limits) {
                            Ok(act) if act.episode == run.ep.id && act.step == run.step => {
                                if let Some(t) = self.frame_sent.take() {
                                    self.stats.action_latency.record(t.elapsed());
                                }
                                got = Some(act.values);
                                if lockstep { break; }
                            }
                            Ok(_) => { self.stats.stale_actions.fetch_add(1, Ordering::Relaxed); }
                            Err(e) => self.stats.rejects.record(&a.key, &e),
                        }
                    }
                }
            }
            match control {
                Control::Nothing => {}
                Control::Stopped => continue,
                Control::Started(r) => {
                    // A reset replaced the running episode.
                    pending_expert = self.expert();
                    self.publish_frame(&frames, &r, &pending_expert, false)
                        .await;
                    running = Some(*r);
                    continue;
                }
            }
            if lockstep && got.is_none() {
                self.stats.late_actions.fetch_add(1, Ordering::Relaxed);
                run.late_in_a_row += 1;
                if run.late_in_a_row == LATE_IN_A_ROW_WARNING {
                    tracing::warn!(
                        %id,
                        episode = run.ep.id,
                        step = run.step,
                        "no action for {LATE_IN_A_ROW_WARNING} steps in a row (the expert drives): is a learner there, and does access control let its actions reach this simulator?"
                    );
                }
            } else {
                run.late_in_a_row = 0;
            }

            // Choose the applied action.
            let expert = std::mem::take(&mut pending_expert);
            let (action, driver) = if run.takeover_until.is_some() {
                (expert.clone(), Driver::Takeover)
            } else {
                match (run.ep.mode, got) {
                    (DriverMode::Expert, _) => (expert.clone(), Driver::Expert),
                    (_, None) => (expert.clone(), Driver::Fallback),
                    (_, Some(v)) if v.is_empty() => (expert.clone(), Driver::Expert),
                    (DriverMode::Policy, Some(v)) => (v, Driver::Policy),
                    (DriverMode::Mixed { beta }, Some(v)) => {
                        if run.rng.gen::<f32>() < beta {
                            (expert.clone(), Driver::Expert)
                        } else {
                            (v, Driver::Policy)
                        }
                    }
                }
            };
            let action: Vec<f32> = action
                .iter()
                .zip(&self.actions)
                .map(|(v, s)| v.clamp(s.min, s.max))
                .collect();
            tokio::task::block_in_place(|| self.sim.step(&action));
            run.step += 1;
            run.sim_time += self.sim.dt() as f64;
            run.applied = action;
            run.driver = driver;

            // Interventions: leaving the course hands control to the expert for takeover_s.
            match run.takeover_until {
                Some(t) if run.sim_time >= t => run.takeover_until = None,
                Some(_) => {}
                None if self.sim.off_course() => {
                    run.interventions += 1;
                    self.stats.interventions.fetch_add(1, Ordering::Relaxed);
                    run.takeover_until = Some(run.sim_time + self.takeover_s() as f64);
                    tracing::debug!(id = %id, episode = run.ep.id, step = run.step, "intervention");
                }
                None => {}
            }

            let done = self.sim.finished() || run.step >= run.ep.max_steps as u64;
            pending_expert = self.expert();
            self.publish_frame(&frames, &run, &pending_expert, done)
                .await;
            if !done {
                running = Some(run);
            }
        }
        tracing::info!(
            %id,
            frames = self.stats.frames.load(Ordering::Relaxed),
            late = self.stats.late_actions.load(Ordering::Relaxed),
            rejects = self.stats.rejects.total(),
            "simulator stopped"
        );
        Ok(())
    }

    /// Answers a control query; a reset that succeeds returns the new episode.
    async fn handle_control(
        &mut self,
        q: &Query,
        key: &str,
        limits: &Limits,
        current: Option<u64>,
    ) -> Control {
        let payload = q
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let req = match codec::decode_control_request(&payload, limits) {
            Ok(r) => r,
            Err(e) => {
                self.stats.rejects.record(key, &e);
                reply_error(q, "bad_request", format!("control request rejected: {e}")).await;
                return Control::Nothing;
            }
        };
        match req.command {
            ControlCommand::Reset(r) => match self.start_episode(&r) {
                Ok(run) => {
                    tracing::debug!(id = %self.cfg.id, episode = run.ep.id, seed = r.seed, "episode started");
                    let reply = ControlReply {
                        version: SCHEMA_VERSION,
                        episode: run.ep.id,
                    };
                    reply_ok(q, key, codec::encode(&reply)).await;
                    Control::Started(Box::new(run))
                }
                Err((code, msg)) => {
                    reply_error(q, &code, msg).await;
                    Control::Nothing
                }
            },
            ControlCommand::Stop => {
                let reply = ControlReply {
                    version: SCHEMA_VERSION,
                    episode: current.unwrap_or(0),
                };
                reply_ok(q, key, codec::encode(&reply)).await;
                Control::Stopped
            }
        }
    }

    fn note_unexpected_action(
        &self,
        a: &bridge::pubsub::Received,
        limits: &Limits,
        n_actions: usize,
    ) {
        match codec::decode_action(
            &a.bytes(),
            Some(self.cfg.id.as_str()),
            Some(n_actions),
            limits,
        ) {
            Ok(_) => {
                self.stats.stale_actions.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => self.stats.rejects.record(&a.key, &e),
        }
    }
}
