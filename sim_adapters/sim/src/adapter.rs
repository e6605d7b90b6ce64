//! The adapter loop: serves any [`Simulator`] over the bridge.
//!
//! It answers `info` and `control` queries, holds a liveliness token, publishes one frame
//! bundle per step, and in lockstep mode waits for the action of each step up to a deadline,
//! after which the expert drives that step and a late action is counted. It turns the
//! simulator's "off course" into interventions with an expert takeover of `takeover_s`
//! simulated seconds, and exposes its settings as live parameters.

use crate::episode::{sanitize_expert, AfterStep, EpisodeCore, Timeliness, LATE_IN_A_ROW_WARNING};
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

/// The running episode: its core and which cameras it renders.
struct Running {
    core: EpisodeCore,
    /// Per camera: rendered and sent in this episode (ResetRequest::cameras).
    wanted: Vec<bool>,
    /// The reset's route and theme, sent in every bundle.
    route: RouteTag,
}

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

    /// The expert's action as it may go out (see [`sanitize_expert`]).
    fn expert(&mut self) -> Vec<f32> {
        sanitize_expert(&self.sim.expert_action(), &self.actions)
    }

    /// The description served on `info`, from the simulator and the current parameters.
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
        let route = RouteTag {
            seed: r.seed,
            theme: theme.clone(),
        };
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
            core: EpisodeCore::new(id, mode, max_steps, noise_seed),
            wanted,
            route,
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
        let core = &run.core;
        state.intervening = core.intervening();
        state.interventions = core.interventions;
        let bundle = FrameBundle {
            version: SCHEMA_VERSION,
            sim_id: Cow::Borrowed(self.cfg.id.as_str()),
            episode: core.id,
            step: core.step,
            sim_time: core.sim_time,
            image: self.sim.image_spec(),
            images: self
                .images
                .iter()
                .zip(&run.wanted)
                .map(|(v, &w)| serde_bytes::Bytes::new(if w { v } else { &[] }))
                .collect(),
            expert_action: expert.to_vec(),
            applied_action: core.applied.clone(),
            driver: core.driver,
            state,
            done,
            route: Some(run.route.clone()),
        };
        // A fresh buffer per frame: Zenoh takes ownership of it, so nothing is copied again.
        let mut buf = Vec::with_capacity(codec::frame_capacity_hint(&bundle));
        codec::encode_into(&bundle, &mut buf);
        self.frame_sent = Some(std::time::Instant::now());
        // Counted before the put: a learner that has the frame and asks for the counters at
        // once must find it counted.
        self.stats.frames.fetch_add(1, Ordering::Relaxed);
        if let Err(e) = publisher.put(buf).await {
            self.stats.frames.fetch_sub(1, Ordering::Relaxed);
            tracing::warn!(id = %self.cfg.id, "frame publish failed: {e}");
        }
    }

    /// Declares the node's queryables, subscriber and publisher, its live parameters and
    /// counters, and last its liveliness token. (The future owns clones of what it needs: the adapter itself is not `Sync`.)
    fn declare(
        &self,
    ) -> impl std::future::Future<Output = Result<Endpoints, AdapterError>> + Send + 'static {
        let (session, ks, id) = (self.session.clone(), self.ks.clone(), self.cfg.id.clone());
        let (stats, store, queue) = (
            self.stats.clone(),
            self.params.clone(),
            self.cfg.action_queue,
        );
        async move {
            let queryable = |what: SimKey| {
                let (session, key) = (session.clone(), ks.sim(&id, what));
                async move {
                    session
                        .declare_queryable(key)
                        .await
                        .map_err(BridgeError::zenoh)
                }
            };
            let info = queryable(SimKey::Info).await?;
            let control = queryable(SimKey::Control).await?;
            let actions = pubsub::subscribe_counted(
                &session,
                ks.sim(&id, SimKey::Action),
                queue,
                Some(stats.rejects.clone()),
            )
            .await?;
            let frames =
                pubsub::publisher(&session, ks.sim(&id, SimKey::Frames), Stream::Frames).await?;
            let params = params::serve(&session, &ks, &id, store).await?;
            // Counters are atomics: served by their own task, they answer even mid-step.
            let stats_q = queryable(SimKey::Stats).await?;
            let (stats_key, stats_id) = (ks.sim(&id, SimKey::Stats), id.to_string());
            let stats_task = AbortOnDrop(tokio::spawn(async move {
                while let Ok(q) = stats_q.recv_async().await {
                    reply_ok(&q, &stats_key, codec::encode(&stats.snapshot(&stats_id))).await;
                }
            }));
            // The token comes last, so whoever sees it can already query everything above.
            let token = bridge::discovery::announce(&session, &ks, Role::Sim, &id).await?;
            Ok(Endpoints {
                info,
                control,
                actions,
                frames,
                info_key: ks.sim(&id, SimKey::Info),
                control_key: ks.sim(&id, SimKey::Control),
                _params: params,
                _stats_task: stats_task,
                _token: token,
            })
        }
    }

    /// Serves until `shutdown` resolves.
    pub async fn run(
        mut self,
        shutdown: impl std::future::Future<Output = ()>,
    ) -> Result<(), AdapterError> {
        let mut ep = self.declare().await?;
        tracing::info!(id = %self.cfg.id, family = %self.sim.family(), simulator = self.sim.name(), "simulator ready");
        let limits = Limits::default();
        let mut running: Option<Running> = None;
        // The expert's action for the frame just published: the one the next step may apply.
        let mut expert: Vec<f32> = Vec::new();
        // The learner's action for the running step, once it came.
        let mut got: Option<Vec<f32>> = None;
        let mut deadline: Option<tokio::time::Instant> = None;
        tokio::pin!(shutdown);

        loop {
            let lockstep = self.params.get_bool("lockstep").unwrap_or(true);
            if running.is_some() && deadline.is_none() {
                // Wait for this step's action (lockstep) or take the latest one (free-running).
                let wait = if lockstep {
                    self.deadline()
                } else {
                    Duration::from_secs_f32(self.sim.dt())
                };
                deadline = Some(tokio::time::Instant::now() + wait);
            }
            let event = tokio::select! {
                _ = &mut shutdown => Event::Shutdown,
                _ = sleep_until(deadline) => Event::StepDue,
                Ok(q) = ep.info.recv_async() => Event::Info(q),
                Ok(q) = ep.control.recv_async() => Event::Control(q),
                Some(a) = ep.actions.rx.recv() => Event::Action(a),
            };
            match event {
                Event::Shutdown => break,
                Event::Info(q) => reply_ok(&q, &ep.info_key, codec::encode(&self.info())).await,
                Event::Control(q) => {
                    let current = running.as_ref().map(|r| r.core.id);
                    match self
                        .handle_control(&q, &ep.control_key, &limits, current)
                        .await
                    {
                        Control::Nothing => continue,
                        Control::Stopped => running = None,
                        Control::Started(r) => {
                            // A reset may replace the running episode.
                            expert = self.expert();
                            self.publish_frame(&ep.frames, &r, &expert, false).await;
                            running = Some(*r);
                        }
                    }
                    got = None;
                    deadline = None;
                }
                Event::Action(a) => {
                    let step_due = self.take_action(&a, running.as_ref(), &limits, &mut got);
                    if step_due && lockstep {
                        deadline = Some(tokio::time::Instant::now());
                    }
                }
                Event::StepDue => {
                    deadline = None;
                    let Some(mut run) = running.take() else {
                        continue;
                    };
                    let done = self
                        .step(&mut run, &ep.frames, &mut expert, got.take(), lockstep)
                        .await;
                    if !done {
                        running = Some(run);
                    }
                }
            }
        }
        tracing::info!(
            id = %self.cfg.id,
            frames = self.stats.frames.load(Ordering::Relaxed),
            late = self.stats.late_actions.load(Ordering::Relaxed),
            rejects = self.stats.rejects.total(),
            "simulator stopped"
        );
        Ok(())
    }

    /// Reads an action sample: the running step's action is kept in `got` (true: the step
    /// may go now), others are counted stale, bad bytes counted as rejects.
    fn take_action(
        &mut self,
        a: &pubsub::Received,
        run: Option<&Running>,
        limits: &Limits,
        got: &mut Option<Vec<f32>>,
    ) -> bool {
        let bytes = a.bytes();
        let id = Some(self.cfg.id.as_str());
        match codec::decode_action(&bytes, id, Some(self.actions.len()), limits) {
            Ok(act) => match run {
                Some(r) if act.episode == r.core.id && act.step == r.core.step => {
                    if let Some(t) = self.frame_sent.take() {
                        self.stats.action_latency.record(t.elapsed());
                    }
                    *got = Some(act.values);
                    true
                }
                _ => {
                    self.stats.stale_actions.fetch_add(1, Ordering::Relaxed);
                    false
                }
            },
            Err(e) => {
                self.stats.rejects.record(&a.key, &e);
                false
            }
        }
    }

    /// One step of the running episode: the core chooses the action, the simulator applies
    /// it, the core decides takeover and end, the frame goes out. Returns whether it ended.
    async fn step(
        &mut self,
        run: &mut Running,
        frames: &zenoh::pubsub::Publisher<'_>,
        expert: &mut Vec<f32>,
        got: Option<Vec<f32>>,
        lockstep: bool,
    ) -> bool {
        let (id, episode, step) = (&self.cfg.id, run.core.id, run.core.step);
        match run.core.note_action(lockstep, got.is_some()) {
            Timeliness::OnTime => {}
            Timeliness::Late => {
                self.stats.late_actions.fetch_add(1, Ordering::Relaxed);
            }
            Timeliness::LateWarn => {
                self.stats.late_actions.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(
                    %id, episode, step,
                    "no action for {LATE_IN_A_ROW_WARNING} steps in a row (the expert drives): is a learner there, and does access control let its actions reach this simulator?"
                );
            }
        }
        let (action, driver) = run.core.choose(expert, got, &self.actions);
        let sim = &mut self.sim;
        let outcome = match tokio::task::block_in_place(|| sim.step(&action)) {
            Ok(()) => {
                let after = AfterStep {
                    dt: f64::from(self.sim.dt()),
                    off_course: self.sim.off_course(),
                    finished: self.sim.finished(),
                };
                let takeover_s = param_f(&self.params, "takeover_s", 6.0);
                let o = run.core.stepped(action, driver, after, takeover_s);
                if o.intervened {
                    self.stats.interventions.fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(%id, episode, step, "intervention");
                }
                *expert = self.expert();
                o
            }
            Err(e) => {
                tracing::error!(%id, episode, step, "simulator step failed, ending the episode: {e}");
                run.core.step_failed()
            }
        };
        self.publish_frame(frames, run, expert, outcome.done).await;
        outcome.done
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
                    tracing::debug!(id = %self.cfg.id, episode = run.core.id, seed = r.seed, "episode started");
                    let reply = ControlReply {
                        version: SCHEMA_VERSION,
                        episode: run.core.id,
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
}

/// The node's declarations, alive while it serves.
struct Endpoints {
    info: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<Query>>,
    control: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<Query>>,
    actions: BoundedSubscriber,
    frames: zenoh::pubsub::Publisher<'static>,
    info_key: String,
    control_key: String,
    _params: params::ParamServer,
    _stats_task: AbortOnDrop,
    _token: zenoh::liveliness::LivelinessToken,
}

/// What the loop wakes up for.
enum Event {
    Shutdown,
    /// The running step's action came (lockstep) or its wait is over.
    StepDue,
    Info(Query),
    Control(Query),
    Action(pubsub::Received),
}

/// Sleeps until `deadline`, or forever without one.
async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}
