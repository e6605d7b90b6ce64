//! The experiment over the bridge: collect expert data, train the representations, then for
//! every seed and setup train a policy and run DAgger iterations, evaluating each iteration on
//! held-out routes. Every finished unit of work is recorded in `state.json` of the run
//! directory, so a learner restarted on the same directory resumes where it stopped.

pub mod config;
pub mod evaluation;
pub mod keys;
mod params;

pub use config::ExperimentConfig;

use config::{FamilyThemes, MapAlignment, MapSpace};
use keys::UnitKey;
pub use params::learner_params;

use crate::data::dataset::{write_atomic, Dataset, DatasetSpec, Sample};
use crate::error::{IoContext, LearnerError, Result};
use crate::experiment::evaluation::{
    EvalRow, MapTransfer, OpenLoop, ParamChangeRecord, Results, SideAnswer,
};
use crate::model::policy::Policy;
use crate::model::warp::FeatureWarp;
use crate::model::{EmbeddingMoments, RepresentationModel};
use crate::rollout::simpool::{
    EpisodeJob, EpisodeOutcome, Frame, PoolConfig, Quarantined, RigNeeds, SimPool, POLICY_CAMERA,
};
use crate::train::diagnostics;
use crate::train::setups::{self, EmbeddingCache, PolicyData, Setup};
use crate::train::{self, PolicyTrainConfig, RepresentationTrainConfig};
use bridge::params::ParamStore;
use bridge::wire::{DriverMode, Family, SimInfo};
use bridge::KeySpace;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tch::Tensor;
use zenoh::Session;

/// Finished work, persisted after every unit.
#[derive(Serialize, Deserialize, Default, Debug)]
struct State {
    /// Collection jobs whose samples are durable.
    collected: Vec<String>,
    /// Evaluation and DAgger rows done, by key.
    rows: BTreeMap<String, EvalRow>,
    /// DAgger rollouts whose samples are durable.
    dagger_done: Vec<String>,
    param_changes: Vec<ParamChangeRecord>,
    /// Wall seconds spent by every invocation on this run directory, up to the last save.
    #[serde(default)]
    wall_s: f64,
    /// Invocations that worked on this run directory (a resume adds one).
    #[serde(default)]
    invocations: u32,
    /// Simulators the run stopped using, and why (the latest record per simulator and family).
    #[serde(default)]
    quarantined: Vec<Quarantined>,
    /// Out-of-distribution maps measured on the policy theme's data, once per representation.
    #[serde(default)]
    map_transfer: Vec<MapTransfer>,
}

/// A running experiment.
pub struct Experiment {
    pub cfg: ExperimentConfig,
    pub dir: PathBuf,
    session: Session,
    ks: KeySpace,
    device: tch::Device,
    params: ParamStore,
    changes: tokio::sync::broadcast::Receiver<bridge::params::ParamChange>,
    state: State,
    started: Instant,
    /// `state.wall_s` as loaded: the earlier invocations' share.
    earlier_s: f64,
}

/// One row of the tables: a setup under its report name.
struct SetupRow {
    name: String,
    setup: Setup,
    /// Trained on maps from the policy's own theme ("equivariant (in-dist)").
    in_dist: bool,
}

/// One family's expert data: the policy theme's, the representation theme's (when it is
/// another), and the held-out frames of the open-loop measurement.
#[derive(Clone, Copy)]
struct FamilyData<'a> {
    policy: &'a Dataset,
    representation: Option<&'a Dataset>,
    heldout: Option<&'a Dataset>,
}

/// A representation, its embeddings of the policy data and of the held-out frames, and where
/// `representation.align` carries its fitted maps in the policy theme.
struct Encoded {
    model: RepresentationModel,
    cache: EmbeddingCache,
    heldout: Option<EmbeddingCache>,
    target: Option<EmbeddingMoments>,
}

impl Encoded {
    /// `data`: the policy theme's own expert data, which places its embeddings (DAgger's data,
    /// gathered by the policies being trained, do not define the theme).
    fn new(
        model: RepresentationModel,
        data: &Dataset,
        heldout: Option<&Dataset>,
        rep: &config::RepresentationSection,
    ) -> Result<Self> {
        let all = |d: &Dataset| (0..d.len()).collect::<Vec<usize>>();
        let cache = EmbeddingCache::compute(&model, data, &all(data), 256, true)?;
        let heldout = heldout
            .map(|h| EmbeddingCache::compute(&model, h, &all(h), 256, true))
            .transpose()?;
        let target = setups::camera_moments(&cache, data, POLICY_CAMERA, rep.align, rep.subspace)?;
        Ok(Self {
            model,
            cache,
            heldout,
            target,
        })
    }
}

/// One seed's representations, encoded.
struct SeedModels {
    ood: Encoded,
    in_dist: Option<Encoded>,
}

impl SeedModels {
    fn for_row(&self, row: &SetupRow) -> &Encoded {
        match (&self.in_dist, row.in_dist) {
            (Some(e), true) => e,
            _ => &self.ood,
        }
    }
}

/// What one setup's policies are trained and evaluated with.
struct SetupRun<'a> {
    unit: &'a UnitKey,
    setup: &'a Setup,
    repr: &'a RepresentationModel,
    cache: &'a EmbeddingCache,
    /// Where `representation.align` carries `repr`'s fitted maps (`Encoded::target`).
    target: Option<&'a EmbeddingMoments>,
    data: &'a Dataset,
    theme: &'a str,
    /// Held-out expert frames for the open-loop measurement, their embeddings, and their
    /// center camera.
    heldout: Option<(&'a Dataset, &'a EmbeddingCache)>,
    center: usize,
}

/// A setup's DAgger data so far and the last policy trained (which drives the next rollout).
#[derive(Default)]
struct DaggerData {
    ds: Option<Dataset>,
    last_policy: Option<Policy>,
}

/// One episode of `steps` steps per route of `routes`, keyed `{key_prefix}{route}`, rendering
/// `cameras` (every camera when `None`).
fn route_jobs(
    key_prefix: &str,
    routes: &[u64],
    steps: u32,
    theme: &str,
    driver: DriverMode,
    cameras: Option<&[&str]>,
) -> Vec<EpisodeJob> {
    routes
        .iter()
        .map(|&seed| EpisodeJob {
            key: format!("{key_prefix}{seed}"),
            seed,
            theme: theme.to_string(),
            driver,
            max_steps: steps,
            cameras: cameras.map(|c| c.iter().map(|s| s.to_string()).collect()),
            disturbance: None,
        })
        .collect()
}

impl Experiment {
    pub fn new(
        cfg: ExperimentConfig,
        dir: PathBuf,
        session: Session,
        ks: KeySpace,
        device: tch::Device,
        params: ParamStore,
    ) -> Result<Self> {
        std::fs::create_dir_all(&dir).at(&dir)?;
        let state_path = dir.join("state.json");
        let mut state: State = match std::fs::read(&state_path) {
            Ok(b) => serde_json::from_slice(&b)?,
            Err(_) => State::default(),
        };
        state.invocations += 1;
        let earlier_s = state.wall_s;
        if !state.rows.is_empty() || !state.collected.is_empty() {
            tracing::info!(dir = %dir.display(), rows = state.rows.len(), collected = state.collected.len(), "resuming run");
        }
        write_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())?;
        let changes = params.subscribe();
        let mut exp = Experiment {
            cfg,
            dir,
            session,
            ks,
            device,
            params,
            changes,
            state,
            started: Instant::now(),
            earlier_s,
        };
        // Recorded before any work, so an invocation killed before its first finished unit
        // still counts in "over N invocations".
        exp.save_state()?;
        Ok(exp)
    }

    /// Wall seconds of work on this run directory, earlier invocations included.
    pub fn wall_s(&self) -> f64 {
        self.earlier_s + self.started.elapsed().as_secs_f64()
    }

    /// Invocations on this run directory, this one included.
    pub fn invocations(&self) -> u32 {
        self.state.invocations
    }

    fn save_state(&mut self) -> Result<()> {
        self.state.wall_s = self.wall_s();
        write_atomic(
            &self.dir.join("state.json"),
            &serde_json::to_vec_pretty(&self.state)?,
        )
    }

    /// Applies live parameter changes at a safe point, recording each.
    fn apply_params(&mut self, at: &str) -> Result<()> {
        let mut any = false;
        while let Ok(c) = self.changes.try_recv() {
            tracing::info!(name = c.name, value = %c.value, at, "applying live parameter");
            self.state.param_changes.push(ParamChangeRecord {
                name: c.name,
                value: c.value.to_string(),
                applied_at: at.to_string(),
                elapsed_s: self.started.elapsed().as_secs_f64(),
            });
            any = true;
        }
        params::apply(&self.params, &mut self.cfg);
        if any {
            self.save_state()?;
        }
        Ok(())
    }

    fn dataset_dir(&self, name: &str) -> PathBuf {
        self.dir.join("data").join(name)
    }

    /// Runs episodes, appending each finished episode to `dataset` (when given) as one chunk,
    /// so a job is only marked done once its samples are durable. An episode cut short (its
    /// simulator left, the job is re-queued) is dropped rather than kept half, and the dataset
    /// orders chunks canonically, so its indices do not depend on which simulator was faster.
    async fn run_jobs(
        &mut self,
        pool: &mut SimPool,
        jobs: Vec<EpisodeJob>,
        policy: Option<&mut Policy>,
        dataset: Option<(&mut Dataset, u32)>,
    ) -> Result<Vec<EpisodeOutcome>> {
        let mut ds = dataset;
        let mut episodes: std::collections::HashMap<String, Vec<Sample>> = Default::default();
        let mut sink = |f: &Frame<'_>, info: &SimInfo, job: &EpisodeJob| -> Result<()> {
            if let Some((d, iteration)) = ds.as_mut() {
                let b = &f.bundle;
                let s = Sample::from_bundle(b, &f.rgb, d.spec(), *iteration, &job.theme, job.seed)?;
                if b.step == 0 {
                    // A re-queued job starts over on another simulator.
                    episodes.remove(&job.key);
                }
                // The key is copied once per episode, not once per frame.
                match episodes.get_mut(&job.key) {
                    Some(buf) => buf.push(s),
                    None => {
                        episodes.insert(job.key.clone(), vec![s]);
                    }
                }
                if b.done {
                    // Only a simulator with a whole valid episode enters the dataset's records.
                    if d.sim_info(&info.sim_id).is_none() {
                        d.register_sim(info)?;
                    }
                    for mut s in episodes.remove(&job.key).unwrap_or_default() {
                        s.meta.job.clone_from(&job.key);
                        d.append(s)?;
                    }
                    d.commit()?;
                }
            }
            Ok(())
        };
        let actor = policy.map(|p| p as &mut dyn crate::rollout::simpool::Actor);
        // Inference on a handful of small images gains nothing from more threads, and idle
        // OpenMP threads spinning would take the cores the simulators render on.
        let training_threads = tch::get_num_threads();
        if self.cfg.rollout_threads > 0 {
            tch::set_num_threads(self.cfg.rollout_threads);
        }
        let out = pool.run_jobs(jobs, actor, &mut sink).await;
        tch::set_num_threads(training_threads);
        self.record_quarantines(pool);
        out
    }

    /// Keeps the pool's view of its simulators in `state.json` (for the report): what it says
    /// now about a simulator replaces what was recorded before; simulators it does not know
    /// (an earlier invocation's) keep their records.
    fn record_quarantines(&mut self, pool: &SimPool) {
        let known = pool.known_ids();
        let family = pool.family();
        self.state
            .quarantined
            .retain(|q| q.family != family || !known.contains(&q.sim_id));
        self.state.quarantined.extend(pool.quarantined());
    }

    /// Opens (or creates) a dataset of `family`. Its cameras come from the config; its action
    /// count from the simulators with those cameras (most of them agree; ties go to the lowest
    /// id), so no single simulator, however its id sorts, decides the rig. Simulators with
    /// another rig are not used from then on.
    async fn open_dataset(
        &self,
        name: &str,
        family: Family,
        pool: &mut SimPool,
    ) -> Result<Dataset> {
        let dir = self.dataset_dir(name);
        let ds = if Dataset::exists(&dir) {
            Dataset::open(&dir)?
        } else {
            let cameras = self.cfg.sims.cameras.of(family).to_vec();
            let wait = Duration::from_secs_f64(self.cfg.sims.discovery_timeout_s);
            let info = pool.wait_for_rig(&cameras, wait).await?.ok_or_else(|| {
                LearnerError::Other(format!(
                    "no {family} simulator has the cameras {cameras:?} (sims.cameras.{family})"
                ))
            })?;
            let spec = DatasetSpec::from_sim_info(
                &info,
                self.cfg.model.height() as u32,
                self.cfg.model.width() as u32,
            );
            Dataset::open_or_create(&dir, &spec)?
        };
        pool.require_rig(RigNeeds {
            cameras: ds.spec().camera_names.clone(),
            n_actions: ds.spec().n_actions as usize,
        });
        // A resume builds on what earlier invocations stored: say so if any of it is wrong.
        let report = ds.verify();
        for p in &report.problems {
            tracing::warn!(dataset = name, "dataset verify: {p}");
        }
        Ok(ds)
    }

    /// Expert demonstrations of one family in one theme.
    async fn collect(
        &mut self,
        pool: &mut SimPool,
        family: Family,
        theme: &str,
    ) -> Result<Dataset> {
        let name = keys::dataset_name(family, theme);
        let (routes, steps) = (self.cfg.collect.routes.clone(), self.cfg.collect.steps);
        self.collect_routes(pool, family, theme, &name, (&routes, steps))
            .await
    }

    /// The expert driving `routes` for `steps` each in `theme`, every camera, into dataset
    /// `name` (what an earlier invocation committed is kept).
    async fn collect_routes(
        &mut self,
        pool: &mut SimPool,
        family: Family,
        theme: &str,
        name: &str,
        (routes, steps): (&[u64], u32),
    ) -> Result<Dataset> {
        let mut ds = self.open_dataset(name, family, pool).await?;
        let jobs: Vec<EpisodeJob> = route_jobs(
            &keys::collect_prefix(name),
            routes,
            steps,
            theme,
            DriverMode::Expert,
            None,
        )
        .into_iter()
        .filter(|j| !self.state.collected.contains(&j.key))
        .collect();
        let jobs = skip_committed(jobs, &ds);
        if !jobs.is_empty() {
            tracing::info!(family = %family, theme, episodes = jobs.len(), "collecting expert demonstrations");
            let out = self.run_jobs(pool, jobs, None, Some((&mut ds, 0))).await?;
            for o in out {
                self.state.collected.push(o.key);
            }
            self.save_state()?;
        }
        tracing::info!(family = %family, theme, samples = ds.len(), "dataset ready");
        Ok(ds)
    }

    /// Trains (or loads) the representation of `family` on `data`.
    fn representation(
        &mut self,
        family: Family,
        theme: &str,
        seed: u64,
        data: train::RepresentationData<'_>,
    ) -> Result<RepresentationModel> {
        self.apply_params(&format!("representation {family}/{theme}/seed {seed}"))?;
        let path = representation_path(&self.dir, family, theme, seed);
        let dataset = data.dataset;
        let mut model = if path.exists() {
            let mut model =
                RepresentationModel::new(&self.cfg.model, dataset.spec().n_cams(), self.device)?;
            model.load(&path)?;
            // As training left it: the translation baseline on the representation's own data.
            train::fit_translation_on(&mut model, dataset, None)?;
            model
        } else {
            train_representation_stage(
                &self.cfg,
                &self.dir,
                self.device,
                family,
                theme,
                seed,
                data,
            )?
        };
        if self.cfg.representation.map_space.of(family) == MapSpace::Features {
            attach_feature_warp(
                &self.cfg, &self.dir, &mut model, family, theme, seed, dataset,
            )?;
        }
        Ok(model)
    }

    /// The policy training settings of a policy trained with `seed`.
    fn policy_config(&self, seed: u64) -> PolicyTrainConfig {
        let mut pc = PolicyTrainConfig {
            train: self.cfg.policy.clone(),
            ..Default::default()
        };
        pc.train.seed = seed;
        pc.setup.seed = seed;
        pc.setup.shift_fractions = self.cfg.augment.shift_fractions.clone();
        pc.setup.recorded_cameras = self.cfg.augment.recorded_cameras.clone();
        pc.setup.recorded_part = self.cfg.augment.recorded_part;
        pc
    }

    /// How `policy` (of `ctx` at DAgger iteration `it`) answers its setup's rows for the other
    /// cameras, made from the held-out frames; `None` for the setups without such rows.
    fn side_answer(
        &self,
        ctx: &SetupRun<'_>,
        policy: &Policy,
        (frames, cache): (&Dataset, &EmbeddingCache),
        it: u32,
    ) -> Result<Option<SideAnswer>> {
        let pc = self.policy_config(policy_seed(ctx.unit, it));
        let side = setups::side_embeddings(
            ctx.setup,
            ctx.repr,
            frames,
            (&cache.z, &cache.indices),
            ctx.center,
            &pc.setup,
            ctx.target,
        )?;
        Ok(side.map(|s| SideAnswer::measure(&policy.head, &cache.z, &s, ctx.center)))
    }

    fn train_on(
        &self,
        setup: &Setup,
        repr: &RepresentationModel,
        parts: &[(&Dataset, &EmbeddingCache)],
        (seed, target): (u64, Option<&EmbeddingMoments>),
    ) -> Result<Policy> {
        let pc = self.policy_config(seed);
        let mut zs = Vec::new();
        let mut acts = Vec::new();
        let mut sample = Vec::new();
        let mut offset = 0usize;
        for (ds, cache) in parts {
            let d: PolicyData =
                setups::build_policy_data(setup, repr, ds, cache, None, &pc.setup, target)?;
            zs.push(d.z);
            acts.push(d.actions);
            sample.extend(d.sample.iter().map(|s| s + offset));
            offset += ds.len();
        }
        let data = PolicyData {
            z: Tensor::cat(&zs, 0),
            actions: Tensor::cat(&acts, 0),
            sample,
        };
        tch::manual_seed(seed as i64);
        let ranges = parts[0].0.action_ranges()?;
        let mut policy = Policy::from_representation(repr, &ranges, &setup.to_string())?;
        train::train_policy_head(&mut policy, &data, &pc.train, None)?;
        Ok(policy)
    }

    /// The held-out routes driven by `policy`, or by the simulators' own expert when there is
    /// none (under the same pushes).
    async fn evaluate(
        &mut self,
        pool: &mut SimPool,
        policy: Option<&mut Policy>,
        key: &str,
        theme: &str,
    ) -> Result<Vec<EpisodeOutcome>> {
        let mut jobs = route_jobs(
            &keys::eval_prefix(key),
            &self.cfg.eval.routes,
            self.cfg.eval.steps,
            theme,
            DriverMode::Policy,
            // Nothing is recorded: the simulators need render only what the policy looks at.
            Some(&[POLICY_CAMERA]),
        );
        let pushes = self.cfg.eval.disturbance;
        if pushes.enabled() {
            for j in &mut jobs {
                j.disturbance = Some(pushes);
            }
        }
        let mut out = self.run_jobs(pool, jobs, policy, None).await?;
        out.sort_by_key(|o| o.seed);
        Ok(out)
    }

    /// Runs one family end to end: find its simulators, collect expert data, then for every
    /// seed its representations and for every setup the policy and its DAgger iterations.
    pub async fn run_family(&mut self, family: Family) -> Result<()> {
        let mut pool = self.discover(family).await?;
        let themes = self.cfg.themes.of(family).clone();
        let policy_data = self.collect(&mut pool, family, &themes.policy).await?;
        let rep_data = if themes.representation != themes.policy {
            Some(
                self.collect(&mut pool, family, &themes.representation)
                    .await?,
            )
        } else {
            None
        };
        let heldout = if self.cfg.eval.open_loop {
            let name = keys::heldout_dataset_name(family, &themes.policy);
            let (routes, steps) = (self.cfg.eval.routes.clone(), self.cfg.eval.steps);
            Some(
                self.collect_routes(&mut pool, family, &themes.policy, &name, (&routes, steps))
                    .await?,
            )
        } else {
            None
        };
        let center = policy_data
            .spec()
            .camera_index(POLICY_CAMERA)
            .ok_or_else(|| LearnerError::NotFound(format!("camera {POLICY_CAMERA}")))?;
        let rows = self.setup_rows(rep_data.is_some());
        let seeds = self.cfg.seeds.clone();
        for &seed in &seeds {
            let rep_seed = if self.cfg.share_representation {
                seeds[0]
            } else {
                seed
            };
            let needs_in_dist = rows.iter().any(|r| r.in_dist);
            let reps = self.seed_representations(
                family,
                &themes,
                (seed, rep_seed),
                FamilyData {
                    policy: &policy_data,
                    representation: rep_data.as_ref(),
                    heldout: heldout.as_ref(),
                },
                needs_in_dist,
            )?;
            for row in &rows {
                let enc = reps.for_row(row);
                let unit = UnitKey::new(family, &row.name, seed);
                let ctx = SetupRun {
                    unit: &unit,
                    setup: &row.setup,
                    repr: &enc.model,
                    cache: &enc.cache,
                    target: enc.target.as_ref(),
                    data: &policy_data,
                    theme: &themes.policy,
                    heldout: heldout.as_ref().zip(enc.heldout.as_ref()),
                    center,
                };
                self.run_setup(&mut pool, &ctx).await?;
            }
            if self.cfg.eval.expert_row {
                self.evaluate_expert(&mut pool, family, seed, &themes.policy)
                    .await?;
            }
        }
        if pool.rejects.total() > 0 {
            tracing::warn!(family = %family, rejects = ?pool.rejects.summary(), "rejected frames");
        }
        Ok(())
    }

    /// A pool of `family`'s simulators, once the configured number (or at least one before the
    /// discovery timeout) has appeared.
    async fn discover(&self, family: Family) -> Result<SimPool> {
        let sims = &self.cfg.sims;
        let pool_cfg = PoolConfig {
            stall_timeout: Duration::from_secs_f64(sims.stall_timeout_s),
            max_strikes: sims.max_strikes,
            theme_map: sims.theme_map.clone(),
            ..PoolConfig::default()
        };
        let mut pool = SimPool::new(&self.session, &self.ks, family, pool_cfg).await?;
        let timeout = Duration::from_secs_f64(sims.discovery_timeout_s);
        let n = pool.wait_for(sims.per_family.max(1), timeout).await?;
        if n == 0 {
            return Err(LearnerError::Other(format!(
                "no {family} simulator found on the bridge"
            )));
        }
        tracing::info!(family = %family, simulators = n, "simulators discovered");
        Ok(pool)
    }

    /// The configured setups, and the in-distribution row when the maps come from another
    /// theme and the config asks for it.
    fn setup_rows(&self, other_theme: bool) -> Vec<SetupRow> {
        let mut v: Vec<SetupRow> = self
            .cfg
            .setups
            .iter()
            .map(|&setup| SetupRow {
                name: setup.to_string(),
                setup,
                in_dist: false,
            })
            .collect();
        if self.cfg.in_distribution_row && other_theme {
            v.push(SetupRow {
                name: "equivariant-in-dist".into(),
                setup: Setup::Equivariant,
                in_dist: true,
            });
        }
        v
    }

    /// The representations one seed's policies are trained on, with the embeddings of the
    /// policy data: out of distribution (maps from the representation theme) and, when a row
    /// needs it, in distribution (maps from the policy's own theme).
    fn seed_representations(
        &mut self,
        family: Family,
        themes: &FamilyThemes,
        (seed, rep_seed): (u64, u64),
        data: FamilyData<'_>,
        needs_in_dist: bool,
    ) -> Result<SeedModels> {
        let FamilyData {
            policy: policy_data,
            representation: rep_data,
            heldout,
        } = data;
        let ood = match rep_data {
            Some(dataset) => {
                let weight = self.cfg.representation.policy_theme_rc;
                let theme_rc = policy_data
                    .spec()
                    .camera_index(POLICY_CAMERA)
                    .filter(|_| weight > 0.0)
                    .map(|camera| train::ThemeRc {
                        dataset: policy_data,
                        camera,
                        weight,
                    });
                let data = train::RepresentationData { dataset, theme_rc };
                self.representation(family, &themes.representation, rep_seed, data)?
            }
            None => self.representation(family, &themes.policy, rep_seed, policy_data.into())?,
        };
        let all: Vec<usize> = (0..policy_data.len()).collect();
        let encoded = Encoded::new(ood, policy_data, heldout, &self.cfg.representation)?;
        let (ood, ood_cache) = (&encoded.model, &encoded.cache);
        // Once per representation: every seed after the first reuses a shared one.
        if let (Some(c), true, true) = (
            policy_data.spec().camera_index(POLICY_CAMERA),
            rep_data.is_some(),
            seed == rep_seed,
        ) {
            // The maps were fitted in another theme: how far do they carry into this one?
            let z = ood_cache.z.to_device(ood.device());
            let names = &policy_data.spec().camera_names;
            let learned = crate::model::losses::shift_agreement(ood, &z, c);
            let agreement = agreement_lines(&learned, names);
            tracing::info!(family = %family, theme = %themes.policy, ?agreement,
                "out-of-distribution maps from the center camera, on the policy's data");
            let mut measured = vec![("learned".to_string(), learned)];
            // Feature-space maps need no carrying: applied to this theme's images as they are.
            // (Out of camera `c` in both themes, as one family's rigs are.)
            if let Some(w) = ood.warp().filter(|w| w.from_camera() == c) {
                let predicted = setups::warp_predictions(w, ood, policy_data, &all, 256);
                let targets = w.targets();
                let by_camera = |j: usize| {
                    let k = targets.iter().position(|&t| t == j);
                    // `predicted_shift_agreement` asks for every camera but `c`, and the warp
                    // maps out of `c` to every other.
                    predicted[k.expect("every camera but c is a target")].shallow_clone()
                };
                let warp = crate::model::losses::predicted_shift_agreement(&z, c, by_camera);
                tracing::info!(family = %family, theme = %themes.policy,
                    agreement = ?agreement_lines(&warp, names),
                    "out-of-distribution feature-space maps from the center camera");
                measured.push(("warp".to_string(), warp));
            }
            if let Some(t) = ood.translation() {
                measured.push((
                    "translation".to_string(),
                    crate::model::losses::shift_agreement(t, &z, c),
                ));
            }
            measured.extend(carried_transfer(
                &self.cfg.representation,
                (ood, ood_cache),
                policy_data,
                |m| crate::model::losses::shift_agreement(m, &z, c),
            )?);
            // One set per representation: a rerun of this one (a resume) replaces its own.
            self.state
                .map_transfer
                .retain(|m| m.family != family || m.seed.is_some_and(|s| s != rep_seed));
            for (map, agreements) in measured {
                self.state
                    .map_transfer
                    .extend(agreements.iter().map(|a| MapTransfer {
                        family,
                        fitted_in: themes.representation.clone(),
                        measured_in: themes.policy.clone(),
                        map: map.clone(),
                        camera: names[a.to].clone(),
                        ratio: a.ratio,
                        cos: a.cos,
                        length: a.length,
                        seed: Some(rep_seed),
                    }));
            }
            self.save_state()?;
        }
        let in_dist = if needs_in_dist {
            let m = self.representation(family, &themes.policy, rep_seed, policy_data.into())?;
            Some(Encoded::new(
                m,
                policy_data,
                heldout,
                &self.cfg.representation,
            )?)
        } else {
            None
        };
        Ok(SeedModels {
            ood: encoded,
            in_dist,
        })
    }

    /// One setup of one seed: its policy at every DAgger iteration, each evaluated; the
    /// iterations after the first gather data with the previous iteration's policy.
    async fn run_setup(&mut self, pool: &mut SimPool, ctx: &SetupRun<'_>) -> Result<()> {
        let iterations = self.cfg.dagger.iterations;
        if self.state.rows.contains_key(&ctx.unit.row(iterations)) {
            return Ok(());
        }
        let mut dagger = DaggerData::default();
        for it in 0..=iterations {
            if it > 0 {
                self.dagger_rollout(pool, ctx, it, &mut dagger).await?;
            }
            let key = ctx.unit.row(it);
            if self.state.rows.contains_key(&key) {
                continue;
            }
            self.apply_params(&format!("policy training {key}"))?;
            let t0 = Instant::now();
            let mut policy = self.train_policy_for(ctx, dagger.ds.as_ref(), it)?;
            let train_s = t0.elapsed().as_secs_f64();
            if it == iterations {
                // The unit's final policy, for `equibridge drive` and export.
                policy.save(&self.dir.join("models").join(ctx.unit.policy_dir()))?;
            }
            let outcomes = self
                .evaluate(pool, Some(&mut policy), &key, ctx.theme)
                .await?;
            let (family, name, seed) = (ctx.unit.family, ctx.unit.setup.as_str(), ctx.unit.seed);
            let mut row = EvalRow::from_outcomes(family, name, seed, it, &outcomes, train_s);
            if let Some((frames, cache)) = ctx.heldout {
                let mut open = OpenLoop::measure(&policy, frames, ctx.center)?;
                open.side = self.side_answer(ctx, &policy, (frames, cache), it)?;
                row.open_loop = Some(open);
            }
            let (fallback, steps) = row.fallback_steps();
            tracing::info!(family = %family, setup = name, seed, iteration = it, cte = row.mean_cte_m, interventions = row.interventions, autonomy = row.autonomy_pct, fallback, steps, "evaluated");
            if fallback > 0 {
                tracing::warn!(family = %family, setup = name, seed, iteration = it, "{fallback} of {steps} held-out steps were driven by the expert because the action missed the deadline");
            }
            self.state.rows.insert(key, row);
            self.save_state()?;
            dagger.last_policy = Some(policy);
        }
        Ok(())
    }

    /// The simulators' own expert on the held-out routes under the same pushes, one row per
    /// seed and DAgger iteration as the policies have (the expert is the same in each: the
    /// repeats show the evaluation is deterministic).
    async fn evaluate_expert(
        &mut self,
        pool: &mut SimPool,
        family: Family,
        seed: u64,
        theme: &str,
    ) -> Result<()> {
        let unit = UnitKey::new(family, keys::EXPERT_ROW, seed);
        for it in 0..=self.cfg.dagger.iterations {
            let key = unit.row(it);
            if self.state.rows.contains_key(&key) {
                continue;
            }
            let outcomes = self.evaluate(pool, None, &key, theme).await?;
            let row = EvalRow::from_outcomes(family, keys::EXPERT_ROW, seed, it, &outcomes, 0.0);
            tracing::info!(family = %family, setup = keys::EXPERT_ROW, seed, iteration = it, cte = row.mean_cte_m, interventions = row.interventions, "evaluated");
            self.state.rows.insert(key, row);
            self.save_state()?;
        }
        Ok(())
    }

    /// DAgger iteration `it`'s data, gathered with iteration `it - 1`'s policy under the
    /// mixture β^it (or, when an earlier invocation gathered it, the dataset reopened).
    async fn dagger_rollout(
        &mut self,
        pool: &mut SimPool,
        ctx: &SetupRun<'_>,
        it: u32,
        dagger: &mut DaggerData,
    ) -> Result<()> {
        let collect_key = ctx.unit.dagger(it);
        if self.state.dagger_done.contains(&collect_key) {
            if dagger.ds.is_none() {
                dagger.ds = Some(Dataset::open(self.dataset_dir(&ctx.unit.dagger_dataset()))?);
            }
            return Ok(());
        }
        self.apply_params(&format!("DAgger iteration {it} of {}", ctx.unit))?;
        // The previous iteration's policy drives; after a resume it is retrained,
        // deterministically, from the same data.
        let mut prev = match dagger.last_policy.take() {
            Some(p) => p,
            None => self.train_policy_for(ctx, dagger.ds.as_ref(), it - 1)?,
        };
        let mut ds = match dagger.ds.take() {
            Some(d) => d,
            None => {
                let name = ctx.unit.dagger_dataset();
                self.open_dataset(&name, ctx.unit.family, pool).await?
            }
        };
        let jobs = route_jobs(
            &format!("{collect_key}/route-"),
            &self.cfg.dagger.routes,
            self.cfg.dagger.steps,
            ctx.theme,
            dagger_mixture(self.cfg.dagger.beta, it),
            None,
        );
        let jobs = skip_committed(jobs, &ds);
        self.run_jobs(pool, jobs, Some(&mut prev), Some((&mut ds, it)))
            .await?;
        self.state.dagger_done.push(collect_key);
        self.save_state()?;
        dagger.ds = Some(ds);
        Ok(())
    }

    /// The policy of `ctx` at DAgger iteration `upto`: trained on the expert data and the
    /// DAgger data of iterations 1..=`upto`.
    fn train_policy_for(
        &self,
        ctx: &SetupRun<'_>,
        dagger: Option<&Dataset>,
        upto: u32,
    ) -> Result<Policy> {
        let mut parts_owned = Vec::new();
        if let Some(d) = dagger {
            let idx: Vec<usize> = (0..d.len())
                .filter(|&i| d.meta(i).dagger_iteration <= upto)
                .collect();
            if !idx.is_empty() && upto > 0 {
                parts_owned.push(EmbeddingCache::compute(ctx.repr, d, &idx, 256, true)?);
            }
        }
        let mut parts: Vec<(&Dataset, &EmbeddingCache)> = vec![(ctx.data, ctx.cache)];
        if let (Some(d), Some(c)) = (dagger, parts_owned.first()) {
            parts.push((d, c));
        }
        let seed = policy_seed(ctx.unit, upto);
        self.train_on(ctx.setup, ctx.repr, &parts, (seed, ctx.target))
    }

    /// Everything recorded so far.
    pub fn results(&self) -> Results {
        Results {
            name: self.cfg.name.clone(),
            config: self.cfg.clone(),
            rows: self.state.rows.values().cloned().collect(),
            param_changes: self.state.param_changes.clone(),
            quarantined: self.state.quarantined.clone(),
            map_transfer: self.state.map_transfer.clone(),
        }
    }

    /// Applies the last live-parameter changes and returns the results to report.
    pub fn finish(&mut self) -> Result<Results> {
        self.apply_params("end of run")?;
        self.save_state()?;
        Ok(self.results())
    }
}

/// Trains the representation `{family}-{theme}-s{seed}` of `cfg` on `data` (resuming from its
/// checkpoints under `dir`), measures it before and after ([`diagnostics`]), fits its maps when
/// `representation.map_fit` asks for it, and writes the diagnostics and the map fit's report
/// under `dir/models/` next to the model ([`representation_path`]).
pub fn train_representation_stage<'a>(
    cfg: &ExperimentConfig,
    dir: &std::path::Path,
    device: tch::Device,
    family: Family,
    theme: &str,
    seed: u64,
    data: impl Into<train::RepresentationData<'a>>,
) -> Result<RepresentationModel> {
    let input = data.into();
    let data = input.dataset;
    let name = representation_name(family, theme, seed);
    let path = representation_path(dir, family, theme, seed);
    let mut rc = RepresentationTrainConfig {
        model: cfg.model.clone(),
        loss: cfg.representation.loss,
        train: cfg.representation.train.clone(),
        colour_jitter: cfg.representation.colour_jitter,
        jitter_target: cfg.representation.jitter_target,
    };
    rc.train.seed = seed;
    let ckpt = dir.join("checkpoints").join(format!("rep-{name}"));
    let all: Vec<usize> = (0..data.len()).collect();
    let held_out = diagnostics::held_out(data, &all);
    let center = data.spec().camera_index(POLICY_CAMERA);
    // The untrained network, drawn exactly as training draws it: what training adds to (or
    // removes from) random convolutional features.
    let before = match center {
        Some(c) => {
            let fresh = train::init_representation(&cfg.model, seed, data, device)?;
            let z = EmbeddingCache::compute(&fresh, data, &all, 256, true)?.z;
            Some(diagnostics::Snapshot::take(
                &fresh, data, &all, &z, &held_out, c,
            )?)
        }
        None => None,
    };
    tracing::info!(family = %family, theme, seed, samples = data.len(),
        other_theme_center_images = input.theme_rc.map_or(0, |t| t.dataset.len()), "training representation");
    let (model, report) = train::train_representation(&rc, input, None, Some(&ckpt), device)?;
    if let Some(l) = report.final_losses() {
        tracing::info!(family = %family, theme, rc = l.rc, eq = l.eq, eq_rc = l.eq_rc,
            steps = report.steps, "representation trained");
    }
    std::fs::create_dir_all(path.parent().unwrap_or(dir)).at(dir)?;
    if let (Some(c), Some(before)) = (center, before) {
        let fit = &cfg.representation.map_fit;
        let cache = EmbeddingCache::compute(&model, data, &all, 256, true)?;
        let z = cache.z.to_device(device);
        let names = &data.spec().camera_names;
        let after = diagnostics::Snapshot::take(&model, data, &all, &z, &held_out, c)?;
        let maps_joint = diagnostics::MapRatios::measure(&model, &z, c, &held_out, names);
        let maps_fitted = if fit.epochs > 0 {
            let r = train::fit_maps_from(&model, &cache, c, fit, seed)?;
            let file = dir.join("models").join(format!("rep-{name}-map-fit.json"));
            record_map_fit(&r, names, (family, theme), "maps", &file)?;
            Some(diagnostics::MapRatios::measure(
                &model, &z, c, &held_out, names,
            ))
        } else {
            None
        };
        // Do the maps move embeddings the way the cameras do? The policy's augmented rows
        // are only as good as that.
        let agreement =
            agreement_lines(&crate::model::losses::shift_agreement(&model, &z, c), names);
        tracing::info!(family = %family, theme, ?agreement, "maps from the center camera");
        let diag = diagnostics::RepresentationDiagnostics {
            loss: rc.loss,
            steps: report.steps,
            epochs: report.history.len(),
            n_train_samples: report.n_train,
            n_probe_val_samples: held_out.iter().filter(|&&v| v).count(),
            gradient_shares: report
                .history
                .iter()
                .filter_map(|e| e.grad_shares)
                .chain(report.final_grad_shares)
                .collect(),
            before,
            after,
            maps_joint,
            maps_fitted,
        };
        diag.log(family, theme);
        write_atomic(
            &dir.join("models")
                .join(format!("rep-{name}-diagnostics.json")),
            &serde_json::to_vec_pretty(&diag)?,
        )?;
    }
    write_atomic(
        &dir.join("models").join(format!("rep-{name}.json")),
        &serde_json::to_vec_pretty(&report.history)?,
    )?;
    model.save(&path)?;
    Ok(model)
}

/// The learned and translation maps of `ood` carried into the policy theme by every
/// alignment (whichever the policies use, so the report shows what each changes), and the
/// used one again with its shifts projected when `representation.subspace` asks for it, each
/// measured by `measure` (the policy data's embeddings out of the center camera, in a run).
/// The target moments come from `policy_data`'s center camera, encoded in `ood_cache`.
fn carried_transfer<T>(
    rep: &config::RepresentationSection,
    (ood, ood_cache): (&RepresentationModel, &EmbeddingCache),
    policy_data: &Dataset,
    measure: impl Fn(&dyn crate::model::EmbeddingMap) -> T,
) -> Result<Vec<(String, T)>> {
    let mut out = Vec::new();
    let projected = rep.subspace.map(|share| (rep.align, share));
    if let Some(t) = ood.translation() {
        for align in MapAlignment::CARRIED {
            let suffix = align.transfer_suffix().unwrap_or_default();
            let share = projected.filter(|&(a, _)| a == align).map(|(_, s)| s);
            for subspace in std::iter::once(None).chain(share.map(Some)) {
                let target =
                    setups::camera_moments(ood_cache, policy_data, POLICY_CAMERA, align, subspace)?;
                let maps: [(&str, &dyn crate::model::EmbeddingMap); 2] =
                    [("learned", ood), ("translation", t)];
                for (name, inner) in maps {
                    if let Some(a) = setups::carried(inner, ood, target.as_ref())? {
                        let tail = if subspace.is_some() { "-subspace" } else { "" };
                        out.push((format!("{name}-{suffix}{tail}"), measure(&a)));
                    }
                }
            }
        }
    }
    Ok(out)
}

/// How a representation's maps out of the center camera carry into another dataset
/// ([`measure_map_transfer`]): every map the run measures, on the whole target and on each of
/// its routes.
pub struct MapTransferMeasure {
    pub cameras: Vec<String>,
    /// Map name (`learned`, `translation`, `learned-aligned`, …) → agreement per camera but
    /// the center, on every target sample.
    pub whole: MapAgreements,
    /// Route → its sample count and the same agreements on its samples alone (the carried
    /// maps' target moments still from the whole target, as a run places them).
    pub by_route: Vec<(u64, usize, MapAgreements)>,
    /// Per camera but the center, in the order of `cameras`: how the two themes place it.
    pub geometry: Vec<ShiftGeometry>,
    /// The center camera's per-dimension spread, target over source, averaged over dimensions.
    pub spread_ratio: f64,
}

/// Each map's name with its agreement per camera.
pub type MapAgreements = Vec<(String, Vec<crate::model::losses::ShiftAgreement>)>;

/// How far one camera's embeddings lie from the center camera's in the source and in the
/// target, and how much the center-moments alignment stretches the source's shift: whether
/// carrying by the center camera's spread gives the target's shifts their length.
#[derive(Clone, Copy, Debug)]
pub struct ShiftGeometry {
    /// Mean ‖Z_j − Z_c‖ over the source's samples.
    pub shift_source: f64,
    /// The same over the target's.
    pub shift_target: f64,
    /// The source's mean shift, each dimension scaled by the target's center-camera spread
    /// over the source's (as `center-moments` carries it), its length over the unscaled one.
    pub moments_stretch: f64,
}

/// The maps of the representation saved at `model_path` (trained on `source`, whose
/// embeddings give the translation map and the representation theme's moments, as a run
/// loads it) measured on `target`'s embeddings, as the run's report measures them on the
/// policy theme: raw and carried by each alignment of `cfg.representation`. With
/// `feature_maps`, also feature-space maps (`representation.warp_layer` and `warp_form`) fitted
/// here on `source` with `representation.map_fit`'s settings, applied to the target as fitted
/// (as a run applies them), named `warp`.
pub fn measure_map_transfer(
    cfg: &ExperimentConfig,
    model_path: &std::path::Path,
    (source, target): (&Dataset, &Dataset),
    feature_maps: bool,
    device: tch::Device,
) -> Result<MapTransferMeasure> {
    let (ss, ts) = (source.spec(), target.spec());
    if ss.camera_names != ts.camera_names || (ss.width, ss.height) != (ts.width, ts.height) {
        return Err(LearnerError::Config(format!(
            "the source's cameras {:?} at {}x{} are not the target's {:?} at {}x{}",
            ss.camera_names, ss.width, ss.height, ts.camera_names, ts.width, ts.height
        )));
    }
    let c = ts.camera_index(POLICY_CAMERA).ok_or_else(|| {
        LearnerError::NotFound(format!("camera {POLICY_CAMERA:?} in the target dataset"))
    })?;
    let mut model = RepresentationModel::new(&cfg.model, ts.n_cams(), device)?;
    model.load(model_path)?;
    // The source's embeddings serve twice: the translation map and moments, and the geometry.
    let src_all: Vec<usize> = (0..source.len()).collect();
    let src_cache = EmbeddingCache::compute(&model, source, &src_all, 256, true)?;
    train::fit_translation_from(&mut model, &src_cache, source, c);
    let all: Vec<usize> = (0..target.len()).collect();
    let cache = EmbeddingCache::compute(&model, target, &all, 256, true)?;
    let z = cache.z.to_device(device);
    let mut routes: BTreeMap<u64, Vec<i64>> = BTreeMap::new();
    for (i, m) in target.metas().enumerate() {
        routes.entry(m.route).or_default().push(i as i64);
    }
    // Each route's embeddings, and its sample indices (on the CPU, as the warp's predictions).
    let z_routes: Vec<(u64, usize, Tensor, Tensor)> = routes
        .into_iter()
        .map(|(r, idx)| {
            let n = idx.len();
            let idx = Tensor::from_slice(&idx);
            (r, n, z.index_select(0, &idx.to_device(z.device())), idx)
        })
        .collect();
    let measure = |m: &dyn crate::model::EmbeddingMap| {
        let whole = crate::model::losses::shift_agreement(m, &z, c);
        let parts: Vec<_> = z_routes
            .iter()
            .map(|(_, _, zr, _)| crate::model::losses::shift_agreement(m, zr, c))
            .collect();
        (whole, parts)
    };
    let (geometry, spread_ratio) = shift_geometry(&src_cache.z.to_device(device), &z, c);
    let mut measured = vec![("learned".to_string(), measure(&model))];
    if feature_maps {
        let warp = warp_transfer(cfg, &mut model, (source, target), c, (&z, &z_routes))?;
        measured.push(("warp".to_string(), warp));
    }
    if let Some(t) = model.translation() {
        measured.push(("translation".to_string(), measure(t)));
    }
    measured.extend(carried_transfer(
        &cfg.representation,
        (&model, &cache),
        target,
        measure,
    )?);
    let by_route = z_routes
        .iter()
        .enumerate()
        .map(|(k, (r, n, _, _))| {
            let maps = measured
                .iter()
                .map(|(name, (_, parts))| (name.clone(), parts[k].clone()))
                .collect();
            (*r, *n, maps)
        })
        .collect();
    Ok(MapTransferMeasure {
        cameras: ts
            .camera_names
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != c)
            .map(|(_, n)| n.clone())
            .collect(),
        whole: measured.into_iter().map(|(n, (w, _))| (n, w)).collect(),
        by_route,
        geometry,
        spread_ratio,
    })
}

type Agreement = crate::model::losses::ShiftAgreement;

/// Agreement on `target` (whole, then per route of `z_routes`) of feature-space maps out of
/// camera `c` fitted on `source` as a run fits them.
fn warp_transfer(
    cfg: &ExperimentConfig,
    model: &mut RepresentationModel,
    (source, target): (&Dataset, &Dataset),
    c: usize,
    (z, z_routes): (&Tensor, &[(u64, usize, Tensor, Tensor)]),
) -> Result<(Vec<Agreement>, Vec<Vec<Agreement>>)> {
    let form = (
        c,
        cfg.representation.warp_layer,
        cfg.representation.warp_form,
    );
    let (warp, _) = train::fit_feature_warp(model, source, form, &cfg.representation.map_fit, 0)?;
    let all: Vec<usize> = (0..target.len()).collect();
    let predicted = setups::warp_predictions(&warp, model, target, &all, 256);
    let targets = warp.targets();
    let on = |zs: &Tensor, idx: Option<&Tensor>| {
        crate::model::losses::predicted_shift_agreement(zs, c, |j| {
            // `predicted_shift_agreement` asks for every camera but `c`, and the warp maps out
            // of `c` to every other.
            let k = targets.iter().position(|&t| t == j);
            let k = k.expect("every camera but c is a target");
            match idx {
                Some(i) => predicted[k].index_select(0, i),
                None => predicted[k].shallow_clone(),
            }
        })
    };
    let by_route = z_routes
        .iter()
        .map(|(_, _, zr, idx)| on(zr, Some(idx)))
        .collect();
    Ok((on(z, None), by_route))
}

/// [`ShiftGeometry`] of every camera but `c` between the embeddings `zs` (source) and `zt`
/// (target), `[N, n, D]` each, and the center camera's mean spread ratio.
fn shift_geometry(zs: &Tensor, zt: &Tensor, c: usize) -> (Vec<ShiftGeometry>, f64) {
    tch::no_grad(|| {
        let std = |z: &Tensor| z.select(1, c as i64).std_dim(0, false, false);
        let scale = std(zt) / std(zs).clamp_min(1e-12);
        let spread_ratio = scale.mean(tch::Kind::Float).double_value(&[]);
        let mean_norm = |t: &Tensor| {
            t.norm_scalaropt_dim(2, [1i64].as_slice(), false)
                .mean(tch::Kind::Float)
                .double_value(&[])
        };
        let n = zs.size()[1] as usize;
        let geometry = (0..n)
            .filter(|&j| j != c)
            .map(|j| {
                let shift = |z: &Tensor| z.select(1, j as i64) - z.select(1, c as i64);
                let (ss, st) = (shift(zs), shift(zt));
                let mean_shift = ss.mean_dim(0, false, tch::Kind::Float);
                let stretched = (&mean_shift * &scale).norm().double_value(&[]);
                ShiftGeometry {
                    shift_source: mean_norm(&ss),
                    shift_target: mean_norm(&st),
                    moments_stretch: stretched / mean_shift.norm().double_value(&[]).max(1e-12),
                }
            })
            .collect();
        (geometry, spread_ratio)
    })
}

/// Logs what a fit of `what` to the frozen encoder did (validation shift ratio per camera,
/// before → after) and writes its report to `file`.
fn record_map_fit(
    r: &train::MapFitReport,
    names: &[String],
    (family, theme): (Family, &str),
    what: &str,
    file: &std::path::Path,
) -> Result<()> {
    let ratios: Vec<String> =
        r.to.iter()
            .zip(r.ratio_before.iter().zip(&r.ratio_after))
            .map(|(&j, (b, a))| format!("{}: {b:.2} → {a:.2}", names[j]))
            .collect();
    tracing::info!(family = %family, theme, best_epoch = r.best_epoch, steps = r.steps,
        elapsed_s = r.elapsed_s, ?ratios, "{what} fitted to the frozen encoder (validation shift ratio)");
    write_atomic(file, &serde_json::to_vec_pretty(r)?)
}

/// Gives `model` its feature-space maps, fitted on its own `data` (`representation.map_fit`'s
/// settings), so that its equivariant setup uses them: loaded from `rep-<name>-warp.ot`
/// (`-warp<k>.ot` with `representation.warp_layer = k`, `-positions` after it with
/// `representation.warp_form = "positions"`) when an
/// earlier seed or invocation fitted them, else fitted and saved there with the fit's report
/// (`rep-<name>-warp-fit.json`). A dataset without the policy camera has nothing to map from.
fn attach_feature_warp(
    cfg: &ExperimentConfig,
    dir: &std::path::Path,
    model: &mut RepresentationModel,
    family: Family,
    theme: &str,
    seed: u64,
    data: &Dataset,
) -> Result<()> {
    let Some(c) = data.spec().camera_index(POLICY_CAMERA) else {
        return Ok(());
    };
    let name = representation_name(family, theme, seed);
    let (layers, form) = (cfg.representation.warp_layer, cfg.representation.warp_form);
    // Maps on another layer or of another form have other shapes: each has its own files.
    let layer = layers.map_or_else(String::new, |k| k.to_string());
    let stem = format!("rep-{name}-warp{layer}{}", form.file_suffix());
    let path = dir.join("models").join(format!("{stem}.ot"));
    if path.exists() {
        let mut warp =
            FeatureWarp::new(&model.cfg, model.n_cams, c, (layers, form), model.device())?;
        warp.load(&path)?;
        model.set_warp(warp);
        return Ok(());
    }
    let (warp, r) = train::fit_feature_warp(
        model,
        data,
        (c, layers, form),
        &cfg.representation.map_fit,
        seed,
    )?;
    let file = dir.join("models").join(format!("{stem}-fit.json"));
    let names = &data.spec().camera_names;
    record_map_fit(&r, names, (family, theme), "feature-space maps", &file)?;
    // Whole or not at all: a learner killed while saving must not leave maps it cannot load.
    let partial = path.with_extension("ot.partial");
    warp.save(&partial)?;
    std::fs::rename(&partial, &path).at(&path)?;
    model.set_warp(warp);
    Ok(())
}

/// What a representation's files under `models/` are named after: `rep-<name>.ot`,
/// `rep-<name>-diagnostics.json`, `rep-<name>-map-fit.json`, `rep-<name>.json`.
pub fn representation_name(family: Family, theme: &str, seed: u64) -> String {
    format!("{}-s{seed}", keys::dataset_name(family, theme))
}

/// The weights of representation [`representation_name`] in the run directory `dir`.
pub fn representation_path(
    dir: &std::path::Path,
    family: Family,
    theme: &str,
    seed: u64,
) -> PathBuf {
    dir.join("models").join(format!(
        "rep-{}.ot",
        representation_name(family, theme, seed)
    ))
}

/// Who drives DAgger iteration `it`'s rollouts: the expert with probability β_i = β^i, else
/// the previous iteration's policy (the paper's schedule; iteration 0 is the expert's data).
/// The seed of `unit`'s policy at DAgger iteration `it` (its head's initialisation, its batches,
/// its setup's noise and random map).
fn policy_seed(unit: &UnitKey, it: u32) -> u64 {
    unit.seed.wrapping_mul(1000).wrapping_add(u64::from(it))
}

fn dagger_mixture(beta: f32, it: u32) -> DriverMode {
    DriverMode::Mixed {
        beta: beta.powi(it as i32),
    }
}

/// `jobs` less those whose episode is already in `ds` (committed by an earlier invocation that
/// died before it recorded the job as done in `state.json`).
fn skip_committed(jobs: Vec<EpisodeJob>, ds: &Dataset) -> Vec<EpisodeJob> {
    let done = ds.job_keys();
    let (skip, run): (Vec<_>, Vec<_>) = jobs
        .into_iter()
        .partition(|j| done.contains(j.key.as_str()));
    if !skip.is_empty() {
        tracing::info!(
            dataset = %ds.dir().display(),
            jobs = ?skip.iter().map(|j| j.key.as_str()).collect::<Vec<_>>(),
            "episodes already committed by an earlier invocation: not collected again"
        );
    }
    run
}

/// One "camera: cos C ratio R" entry per target camera, for the logs.
fn agreement_lines(a: &[crate::model::losses::ShiftAgreement], names: &[String]) -> Vec<String> {
    a.iter()
        .map(|s| format!("{}: cos {:.2} ratio {:.2}", names[s.to], s.cos, s.ratio))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dagger_hands_over_to_the_policy_as_beta_to_the_iteration() {
        let beta = |m: DriverMode| match m {
            DriverMode::Mixed { beta } => beta,
            other => panic!("{other:?}"),
        };
        assert_eq!(beta(dagger_mixture(0.5, 0)), 1.0);
        assert_eq!(beta(dagger_mixture(0.5, 1)), 0.5);
        assert_eq!(beta(dagger_mixture(0.5, 3)), 0.125);
        assert_eq!(beta(dagger_mixture(0.0, 2)), 0.0);
    }

    /// The fixture's scenes, re-coloured, stored as two episodes of routes 9 and 7.
    fn two_route_target(dir: &std::path::Path, per_route: usize) -> Dataset {
        use rand::SeedableRng;
        let spec = DatasetSpec {
            camera_names: vec!["left".into(), "center".into(), "right".into()],
            height: crate::data::fixture::H as u32,
            width: crate::data::fixture::W as u32,
            n_actions: 1,
            family: Some("ground".into()),
        };
        let mut ds = Dataset::open_or_create(dir, &spec).unwrap();
        ds.register_sim(&crate::data::dataset::tests::sim_info(
            "fx",
            &["left", "center", "right"],
            &[0.05, 0.0, -0.05],
        ))
        .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for route in [9u64, 7] {
            for k in 0..per_route {
                let (mut images, a) = crate::data::fixture::scene(&mut rng);
                images.iter_mut().for_each(|v| *v = 255 - *v / 2);
                let mut meta = crate::data::dataset::tests::meta("fx", k as u64);
                meta.route = route;
                meta.theme = "night".into();
                ds.append(Sample {
                    images,
                    expert_action: vec![a],
                    meta,
                })
                .unwrap();
            }
            ds.commit().unwrap();
        }
        ds
    }

    /// `dataset transfer` measures what a run measures: the maps' agreement on the whole
    /// target and on each route's samples alone, and where source and target are the same
    /// data, the same shifts and no stretch.
    #[test]
    fn map_transfer_measures_the_whole_target_and_each_route() {
        use crate::data::fixture;
        let _guard = fixture::torch_lock();
        let dir = tempfile::tempdir().unwrap();
        let source = fixture::dataset(&dir.path().join("src"), 48, 1);
        let target = two_route_target(&dir.path().join("dst"), 12);
        let mut cfg = ExperimentConfig {
            model: fixture::test_model_cfg(),
            ..Default::default()
        };
        cfg.representation.align = MapAlignment::CenterMoments;
        let device = tch::Device::Cpu;
        let mut model = train::init_representation(&cfg.model, 0, &source, device).unwrap();
        let path = dir.path().join("rep.ot");
        model.save(&path).unwrap();

        let m = measure_map_transfer(&cfg, &path, (&source, &target), false, device).unwrap();
        assert_eq!(m.cameras, ["left", "right"]);
        let names: Vec<&str> = m.whole.iter().map(|(n, _)| n.as_str()).collect();
        for expected in [
            "learned",
            "translation",
            "learned-aligned",
            "translation-aligned",
        ] {
            assert!(names.contains(&expected), "{names:?}");
        }
        let routes: Vec<(u64, usize)> = m.by_route.iter().map(|(r, n, _)| (*r, *n)).collect();
        assert_eq!(routes, [(7, 12), (9, 12)]);

        // The same figures computed here, from the model as a run loads it.
        train::fit_translation_on(&mut model, &source, None).unwrap();
        let all: Vec<usize> = (0..target.len()).collect();
        let z = EmbeddingCache::compute(&model, &target, &all, 256, true)
            .unwrap()
            .z;
        // The fresh maps predict no change: the translation map is the one with figures.
        let learned = crate::model::losses::shift_agreement(&model, &z, 1);
        assert_eq!(m.whole[0].1, learned);
        let t = model.translation().unwrap();
        let translation = crate::model::losses::shift_agreement(t, &z, 1);
        assert_eq!(m.whole[1].1, translation);
        let route7: Vec<i64> = target
            .metas()
            .enumerate()
            .filter(|(_, meta)| meta.route == 7)
            .map(|(i, _)| i as i64)
            .collect();
        let z7 = z.index_select(0, &Tensor::from_slice(&route7));
        let translation7 = crate::model::losses::shift_agreement(t, &z7, 1);
        assert_eq!(m.by_route[0].2[1].1, translation7);
        assert_ne!(
            translation7, translation,
            "a route alone is not the whole target"
        );

        // With feature maps: fitted on the source, so on the source itself they explain part
        // of every camera's shift, on the whole and on every route.
        let same = measure_map_transfer(&cfg, &path, (&source, &source), true, device).unwrap();
        let (name, warp) = &same.whole[1];
        assert_eq!(name, "warp");
        assert!(warp.iter().all(|a| a.ratio < 1.0), "{warp:?}");
        assert!(same.by_route.iter().all(|(_, _, maps)| maps[1].0 == "warp"));
        assert!(
            (same.spread_ratio - 1.0).abs() < 1e-5,
            "{}",
            same.spread_ratio
        );
        for g in &same.geometry {
            assert!((g.shift_source - g.shift_target).abs() < 1e-5, "{g:?}");
            assert!((g.moments_stretch - 1.0).abs() < 1e-5, "{g:?}");
        }
    }

    /// The stretch is the source's mean shift scaled by the target's spread over the source's,
    /// per dimension.
    #[test]
    fn shift_geometry_scales_the_mean_shift_by_the_spread_ratio() {
        // Source: center camera (index 1) at ±1 in both dimensions, camera 0 shifted by (3, 4).
        let center = [[1f32, 1.], [-1., -1.], [1., -1.], [-1., 1.]];
        let build = |scale: [f32; 2], shift: [f32; 2]| {
            let mut z = Vec::new();
            for c in center {
                let zc = [c[0] * scale[0], c[1] * scale[1]];
                z.extend_from_slice(&[zc[0] + shift[0], zc[1] + shift[1]]);
                z.extend_from_slice(&zc);
            }
            Tensor::from_slice(&z).view([4, 2, 2])
        };
        let zs = build([1., 1.], [3., 4.]);
        // Target: spread ×3 in the first dimension only, shifts half as long.
        let zt = build([3., 1.], [1.5, 2.]);
        let (geometry, spread) = shift_geometry(&zs, &zt, 1);
        assert!((spread - 2.0).abs() < 1e-5, "{spread}");
        let g = geometry[0];
        assert!((g.shift_source - 5.0).abs() < 1e-5, "{g:?}");
        assert!((g.shift_target - 2.5).abs() < 1e-5, "{g:?}");
        let stretched = (9f64 * 9. + 16.).sqrt() / 5.0;
        assert!((g.moments_stretch - stretched).abs() < 1e-5, "{g:?}");
    }
}
