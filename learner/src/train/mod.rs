//! Training loops: representation learning (encoder + decoder + all maps, jointly; paper §III-A–C)
//! and policy learning on frozen-encoder embeddings (§III-D). Both use Adam (lr 1e-4, batch 64
//! by default), a seeded shuffle, a validation split, indicatif progress bars, `tracing` logs of
//! every loss term per epoch, and checkpoints with exact resume.
//!
//! Exact resume: the sample order of epoch `e` is a pure function of `(seed, e)` (a ChaCha8
//! shuffle seeded with both), so the "RNG state" is the pair (epoch, batch within the epoch),
//! saved in the checkpoint with the weights and the Adam moments. Resuming recomputes the order
//! and skips the batches done; nothing else in a step is random, so the losses continue
//! bit-identically (on the same device and thread count).

pub mod checkpoint;
pub mod diagnostics;
pub mod optim;
pub mod progress;
pub mod setups;

use crate::data::dataset::Dataset;
use crate::error::{LearnerError, Result};
use crate::model::losses::{self, LossTerms, LossValues, LossWeights};
use crate::model::policy::Policy;
use crate::model::warp::{FeatureWarp, WarpForm};
use crate::model::{ModelConfig, RepresentationModel};
use crate::train::optim::{Adam, AdamConfig};
use checkpoint::{CheckpointState, EpochLog};
use diagnostics::GradientShares;
use progress::progress;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use setups::{EmbeddingCache, PolicyData, Setup, SetupConfig};
use std::path::Path;
use std::time::Instant;
use tch::nn::VarStore;
use tch::{Kind, Reduction, Tensor};

/// Optimisation loop settings shared by both kinds of training.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Passes over the training split (default 10).
    pub epochs: usize,
    /// Samples per batch (default 64).
    pub batch_size: usize,
    /// Adam settings (default lr 1e-4, β 0.9/0.999, ε 1e-8).
    pub adam: AdamConfig,
    /// Fraction of samples held out for validation (default 0.1; 0 disables).
    pub val_fraction: f64,
    /// Seed for the shuffle, the split and the initial weights (default 0).
    pub seed: u64,
    /// Also checkpoint every this many steps (default 0: only at epoch ends and on stop).
    pub checkpoint_every: u64,
    /// Checkpoints kept (default 2).
    pub keep_checkpoints: usize,
    /// No progress bars (they are also hidden when stderr is not a terminal).
    pub quiet: bool,
    /// Stop (with a checkpoint) once this many steps are done in total.
    pub max_steps: Option<u64>,
    /// Stop (with a checkpoint) at the first batch boundary after this many seconds in total.
    pub time_budget_s: Option<f64>,
    /// How the learning rate moves over the `epochs` (default constant, as in the paper).
    pub lr_schedule: LrSchedule,
}

/// The learning rate over a training of `epochs` passes.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `adam.lr` at every step (the paper).
    #[default]
    Constant,
    /// `adam.lr · ½(1 + cos(π t / T))` at step `t` of the `T` that `epochs` make: the same
    /// start, and steps that shrink to nothing at the last epoch's end (not in the paper).
    Cosine,
}

impl LrSchedule {
    /// The learning rate of the step after `step` completed ones, out of `total`. Derived from
    /// the step alone, so a resumed training continues the same curve.
    pub fn lr(self, base: f64, step: u64, total: u64) -> f64 {
        match self {
            LrSchedule::Constant => base,
            LrSchedule::Cosine => {
                let t = (step as f64 / total.max(1) as f64).min(1.0);
                base * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 10,
            batch_size: 64,
            adam: AdamConfig::default(),
            val_fraction: 0.1,
            seed: 0,
            checkpoint_every: 0,
            keep_checkpoints: 2,
            quiet: false,
            max_steps: None,
            time_budget_s: None,
            lr_schedule: LrSchedule::Constant,
        }
    }
}

/// Representation learning: network, loss weights, loop.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(default, deny_unknown_fields)]
pub struct RepresentationTrainConfig {
    pub model: ModelConfig,
    pub loss: LossWeights,
    pub train: TrainConfig,
    /// Strength of the colour jitter on training samples ([`colour_jitter`]; 0: none).
    pub colour_jitter: f32,
    /// What the decoder draws from a re-coloured sample (default: the re-coloured images).
    pub jitter_target: JitterTarget,
}

/// The images the decoder's L_rc and L_eq-rc compare with when [`colour_jitter`] re-colours the
/// encoder's inputs.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum JitterTarget {
    /// The re-coloured images themselves: the embedding must also carry each sample's colouring.
    #[default]
    Jittered,
    /// The images as recorded (not in the paper): the encoder is asked to see through the
    /// colouring, so nothing of the embedding is spent on it.
    Original,
}

/// Each sample of `x` (`[B, n_cams, 3, H, W]` in `[0, 1]`) re-coloured the same way in every
/// camera: `clamp(x · g_c + b)` with per-channel gains `g_c = (1 + s·u)(1 + s·u_c)` and an
/// offset `b = s·u_b / 2`, every `u` uniform in `[−1, 1]` drawn from `seeds[k]` (none for a
/// sample whose seed is `None`). The cameras' images keep their relation, a viewpoint change;
/// what changes is the scene's colouring, which a map fitted in one theme must not depend on.
pub fn colour_jitter(x: &Tensor, strength: f32, seeds: &[Option<u64>]) -> Tensor {
    let (mut gains, mut offsets) = (Vec::with_capacity(seeds.len() * 3), Vec::new());
    for seed in seeds {
        let mut h = seed.unwrap_or(0);
        let mut u = || {
            h = splitmix(h);
            (h >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        };
        let s = if seed.is_some() { strength } else { 0.0 };
        let common = 1.0 + s * u();
        offsets.push(0.5 * s * u());
        for _ in 0..3 {
            gains.push(common * (1.0 + s * u()));
        }
    }
    let b = seeds.len() as i64;
    let dev = x.device();
    let g = Tensor::from_slice(&gains)
        .view([b, 1, 3, 1, 1])
        .to_device(dev);
    let o = Tensor::from_slice(&offsets)
        .view([b, 1, 1, 1, 1])
        .to_device(dev);
    (x * g + o).clamp(0.0, 1.0)
}

/// Policy learning: loop and setup-specific data construction. The policy MLP's widths come from
/// the representation's `ModelConfig::policy_hidden`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyTrainConfig {
    pub train: TrainConfig,
    pub setup: SetupConfig,
}

impl Default for PolicyTrainConfig {
    fn default() -> Self {
        Self {
            train: TrainConfig {
                epochs: 30,
                ..TrainConfig::default()
            },
            setup: SetupConfig::default(),
        }
    }
}

/// What a training run did.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct TrainReport {
    pub kind: String,
    pub steps: u64,
    /// All epochs finished (false when stopped by `max_steps` / `time_budget_s`).
    pub completed: bool,
    /// Step the run resumed from, if it resumed.
    pub resumed_from_step: Option<u64>,
    pub history: Vec<EpochLog>,
    /// Total loss of every step, including those before a resume.
    pub step_losses: Vec<f32>,
    pub n_train: usize,
    pub n_val: usize,
    pub elapsed_s: f64,
    /// Representation training: the gradient shares after the last step, on the batch the
    /// epochs' shares were measured on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_grad_shares: Option<GradientShares>,
}

impl TrainReport {
    /// Last epoch's validation (or, without one, training) losses.
    pub fn final_losses(&self) -> Option<LossValues> {
        self.history.last().map(|e| e.val.unwrap_or(e.train))
    }
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Splits `items` into (train, validation) by a seeded hash of each item: stable as a dataset
/// grows (an item never changes side). Never leaves training empty.
pub fn split_indices(items: &[usize], val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let thresh = (val_fraction.clamp(0.0, 1.0) * 1_000_000.0) as u64;
    let (mut tr, mut va) = (Vec::new(), Vec::new());
    for &i in items {
        if splitmix(seed ^ splitmix(i as u64)) % 1_000_000 < thresh {
            va.push(i);
        } else {
            tr.push(i);
        }
    }
    if tr.is_empty() {
        std::mem::swap(&mut tr, &mut va);
    }
    (tr, va)
}

fn epoch_order(train: &[usize], seed: u64, epoch: usize) -> Vec<usize> {
    let mut v = train.to_vec();
    let mut rng = ChaCha8Rng::seed_from_u64(splitmix(seed) ^ splitmix(epoch as u64 + 1));
    v.shuffle(&mut rng);
    v
}

/// The shared optimisation loop. `loss` maps a batch of items to its loss terms.
struct LoopArgs<'a> {
    kind: &'a str,
    train: Vec<usize>,
    val: Vec<usize>,
    cfg: &'a TrainConfig,
    ckpt_dir: Option<&'a Path>,
    config_json: serde_json::Value,
    /// Measured at the start of every epoch (given the epochs done, for the loss weights of
    /// that point) and logged with it (representation training).
    grad_shares: Option<&'a dyn Fn(f64) -> GradientShares>,
}

/// One batch's loss terms, given the batch's sample indices and how many epochs of training
/// precede it (fractional within an epoch; a loss whose weights follow a schedule reads it).
type BatchLoss<'a> = dyn Fn(&[usize], f64) -> LossTerms + 'a;

fn run_loop(vs: &mut VarStore, args: LoopArgs<'_>, loss: &BatchLoss<'_>) -> Result<TrainReport> {
    let cfg = args.cfg;
    if cfg.batch_size == 0 {
        return Err(LearnerError::Config("batch_size must be ≥ 1".into()));
    }
    if args.train.is_empty() {
        return Err(LearnerError::Config(format!(
            "{}: no training samples",
            args.kind
        )));
    }
    let mut adam = Adam::new(vs, cfg.adam);
    let (st, resumed_from_step) = resume(vs, &mut adam, &args)?;
    let mut run = Run {
        vs,
        adam,
        args: &args,
        elapsed0: st.elapsed_s,
        st,
        started: Instant::now(),
    };
    let mut completed = true;
    while run.st.epoch < cfg.epochs {
        let order = epoch_order(&args.train, cfg.seed, run.st.epoch);
        let t_epoch = Instant::now();
        let shares = match args.grad_shares {
            Some(f) if run.st.batch_in_epoch == 0 => Some(f(run.st.epoch as f64)),
            _ => None,
        };
        if !run.epoch(&order, loss)? {
            completed = false;
            break;
        }
        run.close_epoch(loss, shares, t_epoch)?;
    }
    let st = run.st;
    Ok(TrainReport {
        kind: args.kind.to_string(),
        steps: st.step,
        completed,
        resumed_from_step,
        history: st.history,
        step_losses: st.step_losses,
        n_train: args.train.len(),
        n_val: args.val.len(),
        elapsed_s: st.elapsed_s,
        final_grad_shares: args.grad_shares.map(|f| f(st.epoch as f64)),
    })
}

/// The loop's state at its start: fresh, or the newest checkpoint's (weights and optimiser
/// restored into `vs` and `adam`), with the step it resumed from.
fn resume(
    vs: &mut VarStore,
    adam: &mut Adam,
    args: &LoopArgs<'_>,
) -> Result<(CheckpointState, Option<u64>)> {
    let cfg = args.cfg;
    let fresh = CheckpointState {
        kind: args.kind.to_string(),
        step: 0,
        epoch: 0,
        batch_in_epoch: 0,
        seed: cfg.seed,
        n_train: args.train.len(),
        epoch_sum: LossValues::default(),
        epoch_batches: 0,
        history: Vec::new(),
        step_losses: Vec::new(),
        elapsed_s: 0.0,
        config: args.config_json.clone(),
    };
    let Some(dir) = args.ckpt_dir else {
        return Ok((fresh, None));
    };
    let Some((path, saved)) = checkpoint::latest(dir)? else {
        return Ok((fresh, None));
    };
    if saved.kind != args.kind {
        return Err(LearnerError::Config(format!(
            "checkpoint in {} is a {} checkpoint, not {}",
            dir.display(),
            saved.kind,
            args.kind
        )));
    }
    checkpoint::restore(&path, vs, adam)?;
    if saved.n_train != args.train.len() || saved.seed != cfg.seed {
        tracing::warn!(
            "resuming {} with a different training set or seed ({} → {} samples): the \
             sample order changes, resume is not exact",
            args.kind,
            saved.n_train,
            args.train.len()
        );
    }
    tracing::info!(
        "resuming {} from {} (step {}, epoch {}, batch {})",
        args.kind,
        path.display(),
        saved.step,
        saved.epoch,
        saved.batch_in_epoch
    );
    let step = saved.step;
    let st = CheckpointState {
        n_train: args.train.len(),
        seed: cfg.seed,
        config: args.config_json.clone(),
        ..saved
    };
    Ok((st, Some(step)))
}

/// One optimisation run in progress.
struct Run<'v, 'a> {
    vs: &'v mut VarStore,
    adam: Adam,
    args: &'a LoopArgs<'a>,
    st: CheckpointState,
    started: Instant,
    /// Seconds spent by earlier invocations (from the checkpoint).
    elapsed0: f64,
}

impl Run<'_, '_> {
    fn save(&mut self) -> Result<()> {
        self.st.elapsed_s = self.elapsed0 + self.started.elapsed().as_secs_f64();
        if let Some(dir) = self.args.ckpt_dir {
            let keep = self.args.cfg.keep_checkpoints;
            checkpoint::save(dir, self.vs, &self.adam, &self.st, keep)?;
        }
        Ok(())
    }

    /// The rest of the current epoch in `order`; false when a step or time budget stopped it
    /// (a checkpoint is saved first).
    fn epoch(&mut self, order: &[usize], loss: &BatchLoss<'_>) -> Result<bool> {
        let (cfg, kind) = (self.args.cfg, self.args.kind);
        let bs = cfg.batch_size;
        let n_batches = order.len().div_ceil(bs);
        let pb = progress(
            n_batches as u64,
            cfg.quiet,
            format!("{kind} epoch {}/{}", self.st.epoch + 1, cfg.epochs),
        );
        pb.set_position(self.st.batch_in_epoch as u64);
        // Every epoch has the same batches: the schedule's length.
        let total_steps = (cfg.epochs * n_batches) as u64;
        while self.st.batch_in_epoch < n_batches {
            let elapsed = self.elapsed0 + self.started.elapsed().as_secs_f64();
            let over_steps = cfg.max_steps.is_some_and(|m| self.st.step >= m);
            let over_time = cfg.time_budget_s.is_some_and(|t| elapsed >= t);
            if over_steps || over_time {
                pb.finish_and_clear();
                tracing::info!("{kind}: stopping at step {} (budget reached)", self.st.step);
                self.save()?;
                return Ok(false);
            }
            let b = self.st.batch_in_epoch;
            let idx = &order[b * bs..((b + 1) * bs).min(order.len())];
            self.adam.zero_grad();
            let terms = loss(idx, self.st.step as f64 / n_batches as f64);
            terms.total.backward();
            self.adam.cfg.lr = cfg.lr_schedule.lr(cfg.adam.lr, self.st.step, total_steps);
            self.adam.step();
            let v = terms.values();
            if !v.total.is_finite() {
                return Err(LearnerError::Config(format!(
                    "{kind}: loss became non-finite at step {}",
                    self.st.step
                )));
            }
            let st = &mut self.st;
            st.epoch_sum.add_scaled(&v, 1.0);
            st.epoch_batches += 1;
            st.step_losses.push(v.total as f32);
            st.step += 1;
            st.batch_in_epoch += 1;
            pb.inc(1);
            if st.step.checked_rem(cfg.checkpoint_every) == Some(0) {
                self.save()?;
            }
        }
        pb.finish_and_clear();
        Ok(true)
    }

    /// Logs the finished epoch (train and validation losses, gradient shares), records it and
    /// checkpoints the start of the next.
    fn close_epoch(
        &mut self,
        loss: &BatchLoss<'_>,
        shares: Option<GradientShares>,
        t_epoch: Instant,
    ) -> Result<()> {
        let (cfg, args) = (self.args.cfg, self.args);
        let st = &mut self.st;
        let mut train = LossValues::default();
        train.add_scaled(&st.epoch_sum, 1.0 / st.epoch_batches.max(1) as f64);
        let done = (st.epoch + 1) as f64;
        let val = (!args.val.is_empty()).then(|| evaluate(&args.val, cfg.batch_size, done, loss));
        let line = format!(
            "{} epoch {}/{}: train {train}{}{}",
            args.kind,
            st.epoch + 1,
            cfg.epochs,
            val.map(|v| format!("; val {v}")).unwrap_or_default(),
            shares
                .map(|g| format!("; gradient on the encoder at the epoch's start: {g}"))
                .unwrap_or_default()
        );
        // Policy heads train in seconds, dozens per run: their epochs would drown the log.
        if args.kind == "policy" {
            tracing::debug!("{line}");
        } else {
            tracing::info!("{line}");
        }
        st.history.push(EpochLog {
            epoch: st.epoch,
            train,
            val,
            seconds: t_epoch.elapsed().as_secs_f64(),
            grad_shares: shares,
        });
        st.epoch += 1;
        st.batch_in_epoch = 0;
        st.epoch_sum = LossValues::default();
        st.epoch_batches = 0;
        self.save()
    }
}

/// Mean loss terms over `items` (no gradient), weighted by batch size.
fn evaluate(items: &[usize], bs: usize, epochs_done: f64, loss: &BatchLoss<'_>) -> LossValues {
    tch::no_grad(|| {
        let mut acc = LossValues::default();
        for b in items.chunks(bs) {
            acc.add_scaled(
                &loss(b, epochs_done).values(),
                b.len() as f64 / items.len() as f64,
            );
        }
        acc
    })
}

/// Images of another theme that a representation also reconstructs (L_rc alone,
/// `representation.policy_theme_rc`; not in the paper): the policy theme's center camera, so that
/// the encoder has seen the scenes its maps are carried into.
#[derive(Clone, Copy)]
pub struct ThemeRc<'a> {
    pub dataset: &'a Dataset,
    /// The camera whose images are reconstructed.
    pub camera: usize,
    /// Weight of this reconstruction error in the total loss.
    pub weight: f64,
}

/// What a representation is trained on: its dataset, and perhaps another theme's images it
/// also reconstructs.
#[derive(Clone, Copy)]
pub struct RepresentationData<'a> {
    pub dataset: &'a Dataset,
    pub theme_rc: Option<ThemeRc<'a>>,
}

impl<'a> From<&'a Dataset> for RepresentationData<'a> {
    fn from(dataset: &'a Dataset) -> Self {
        Self {
            dataset,
            theme_rc: None,
        }
    }
}

/// Trains a representation model on `indices` of `data.dataset` (all samples when `None`) and
/// returns it. With `ckpt_dir`, checkpoints there and resumes from the newest checkpoint found.
/// Initial weights are drawn after `tch::manual_seed(cfg.train.seed)`.
pub fn train_representation<'a>(
    cfg: &RepresentationTrainConfig,
    data: impl Into<RepresentationData<'a>>,
    indices: Option<&[usize]>,
    ckpt_dir: Option<&Path>,
    device: tch::Device,
) -> Result<(RepresentationModel, TrainReport)> {
    let data = data.into();
    let dataset = data.dataset;
    let spec = dataset.spec();
    if (spec.height as i64, spec.width as i64) != (cfg.model.height(), cfg.model.width()) {
        return Err(LearnerError::Shape(format!(
            "dataset images are {}x{}, model expects {}x{}",
            spec.height,
            spec.width,
            cfg.model.height(),
            cfg.model.width()
        )));
    }
    let mut model = init_representation(&cfg.model, cfg.train.seed, dataset, device)?;
    let report = train_representation_model(&mut model, cfg, data, indices, ckpt_dir)?;
    fit_translation_on(&mut model, dataset, indices)?;
    Ok((model, report))
}

/// Fits `model`'s translation baseline on its own training data (`indices` of `dataset`, or all
/// of it), out of the camera the policies look through; a dataset without that camera has no
/// translation baseline.
pub fn fit_translation_on(
    model: &mut RepresentationModel,
    dataset: &Dataset,
    indices: Option<&[usize]>,
) -> Result<()> {
    let Some(c) = dataset
        .spec()
        .camera_index(crate::rollout::simpool::POLICY_CAMERA)
    else {
        return Ok(());
    };
    let all: Vec<usize> = match indices {
        Some(i) => i.to_vec(),
        None => (0..dataset.len()).collect(),
    };
    let cache = EmbeddingCache::compute(model, dataset, &all, 256, true)?;
    fit_translation_from(model, &cache, dataset, c);
    Ok(())
}

/// [`fit_translation_on`] from embeddings `cache` of `dataset` already computed with `model`
/// (`c`: the center camera).
pub fn fit_translation_from(
    model: &mut RepresentationModel,
    cache: &EmbeddingCache,
    dataset: &Dataset,
    c: usize,
) {
    model.fit_translation(&cache.z, c);
    model.set_center_motion(setups::motion_yardstick(cache, dataset, c));
}

/// A representation model as training starts it: weights drawn after `tch::manual_seed(seed)`,
/// the decoder's output at the dataset's mean image when `cfg.decoder_mean_init` (estimated on
/// up to 256 samples spread over the dataset, every camera).
pub fn init_representation(
    cfg: &ModelConfig,
    seed: u64,
    dataset: &Dataset,
    device: tch::Device,
) -> Result<RepresentationModel> {
    tch::manual_seed(seed as i64);
    let n_cams = dataset.spec().n_cams();
    let mut model = RepresentationModel::new(cfg, n_cams, device)?;
    if cfg.decoder_mean_init && !dataset.is_empty() {
        let step = (dataset.len() / 256).max(1);
        let idx: Vec<usize> = (0..dataset.len()).step_by(step).take(256).collect();
        let cams: Vec<usize> = (0..n_cams).collect();
        let x = dataset.batch_images(&idx, &cams, device); // [B, n, 3, H, W]
        let mean = x.mean_dim([0i64, 1].as_slice(), false, Kind::Float);
        model.decoder.set_output_mean(&mean);
    }
    Ok(model)
}

/// Like [`train_representation`] on an existing model (e.g. to fine-tune).
pub fn train_representation_model<'a>(
    model: &mut RepresentationModel,
    cfg: &RepresentationTrainConfig,
    data: impl Into<RepresentationData<'a>>,
    indices: Option<&[usize]>,
    ckpt_dir: Option<&Path>,
) -> Result<TrainReport> {
    let RepresentationData { dataset, theme_rc } = data.into();
    let all: Vec<usize> = match indices {
        Some(i) => i.to_vec(),
        None => (0..dataset.len()).collect(),
    };
    let (train, val) = split_indices(&all, cfg.train.val_fraction, cfg.train.seed);
    let cams: Vec<usize> = (0..model.n_cams).collect();
    let device = model.device();
    let weights = cfg.loss;
    let mut vs = std::mem::replace(&mut model.vs, VarStore::new(device));
    let m: &RepresentationModel = model;
    let held: std::collections::HashSet<usize> = val.iter().copied().collect();
    let loss = |idx: &[usize], epochs_done: f64| {
        let x = dataset.batch_images(idx, &cams, device);
        // The batch's own samples draw its L_eq-rc pairs, so a resumed run draws the same.
        let draw = idx
            .iter()
            .fold(cfg.train.seed, |h, &i| splitmix(h ^ i as u64));
        // Training samples only: validation measures the representation on the theme as it is.
        let jittered = (cfg.colour_jitter > 0.0).then(|| {
            let seeds: Vec<Option<u64>> = idx
                .iter()
                .map(|&i| (!held.contains(&i)).then(|| splitmix(draw ^ ((i as u64) << 1))))
                .collect();
            colour_jitter(&x, cfg.colour_jitter, &seeds)
        });
        let inputs = jittered.as_ref().unwrap_or(&x);
        let targets = match cfg.jitter_target {
            JitterTarget::Jittered => inputs,
            JitterTarget::Original => &x,
        };
        let w = weights.at_epoch(epochs_done);
        let terms = losses::representation_losses_drawn(m, (inputs, targets), &w, draw);
        match theme_rc.filter(|t| !t.dataset.is_empty()) {
            Some(t) => {
                // As many of its images as the batch has samples, chosen by the batch's own
                // indices so that a resumed run sees the same ones.
                let j: Vec<usize> = idx.iter().map(|&i| i % t.dataset.len()).collect();
                let other = t.dataset.batch_images(&j, &[t.camera], device);
                let rc = losses::reconstruction_loss(m, &other);
                LossTerms {
                    total: terms.total + rc * t.weight,
                    ..terms
                }
            }
            None => terms,
        }
    };
    // One fixed batch, so that the shares of successive epochs are comparable.
    let probe_batch: Vec<usize> = val
        .iter()
        .chain(&train)
        .take(cfg.train.batch_size.max(1))
        .copied()
        .collect();
    let shares = |epochs_done: f64| {
        let x = dataset.batch_images(&probe_batch, &cams, device);
        diagnostics::gradient_shares(m, &x, &weights.at_epoch(epochs_done))
    };
    let args = LoopArgs {
        kind: "representation",
        train,
        val,
        cfg: &cfg.train,
        ckpt_dir,
        config_json: serde_json::to_value(cfg)?,
        grad_shares: Some(&shares),
    };
    let r = run_loop(&mut vs, args, &loss);
    model.vs = vs;
    r
}

/// Fitting the maps out of one camera to the frozen encoder: a second stage after the joint
/// training of §III-A–C, which is not in the paper (set `epochs = 0` for the paper alone).
///
/// Why: the maps start as the identity and the joint stage gives them only as many Adam steps
/// as the encoder gets (a few dozen in the quick preset), so they end up predicting a small part
/// of the real change of view, while the policy's augmented rows pair their output with a full
/// label correction. Here only L_eq's terms `‖z(I_j) − M_{from→j}(z(I_from))‖²` are minimised,
/// over the maps' weights alone, on cached embeddings (no image is encoded again), and the
/// weights of the epoch with the best validation shift ratio are kept.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct MapFitConfig {
    /// Passes over the training split (default 100; 0: off, the paper's joint training alone).
    pub epochs: usize,
    /// Samples per batch (default 64).
    pub batch_size: usize,
    /// Adam settings (default lr 1e-3).
    pub adam: AdamConfig,
    /// Fraction of samples held out to pick the best epoch (default 0.1; 0: the training split).
    pub val_fraction: f64,
}

impl Default for MapFitConfig {
    fn default() -> Self {
        Self {
            epochs: 100,
            batch_size: 64,
            adam: AdamConfig {
                lr: 1e-3,
                ..AdamConfig::default()
            },
            val_fraction: 0.1,
        }
    }
}

/// What [`fit_maps_from`] did. Ratios are `‖M(Z_from) − Z_j‖² / ‖Z_from − Z_j‖²` on the
/// validation split, one per target camera `to[k]` (1: no better than predicting no change).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct MapFitReport {
    pub from: usize,
    pub to: Vec<usize>,
    pub ratio_before: Vec<f64>,
    pub ratio_after: Vec<f64>,
    /// Epoch whose weights were kept (0: those before fitting).
    pub best_epoch: usize,
    pub steps: u64,
    pub n_train: usize,
    pub n_val: usize,
    pub elapsed_s: f64,
}

/// Fits every map `M_{from→j}` of `model` to the embeddings of `cache` (see [`MapFitConfig`]).
/// Deterministic for a given `seed` (split and sample order).
pub fn fit_maps_from(
    model: &RepresentationModel,
    cache: &EmbeddingCache,
    from: usize,
    cfg: &MapFitConfig,
    seed: u64,
) -> Result<MapFitReport> {
    let t0 = Instant::now();
    let n = model.n_cams;
    if from >= n || cache.z.size().get(1) != Some(&(n as i64)) {
        return Err(LearnerError::Shape(format!(
            "maps from camera {from}: the model has {n} cameras, the cache {:?}",
            cache.z.size()
        )));
    }
    let to: Vec<usize> = (0..n).filter(|&j| j != from).collect();
    let prefixes: Vec<String> = to
        .iter()
        .map(|&j| RepresentationModel::map_var_prefix(from, j))
        .collect();
    let mine = |name: &str| prefixes.iter().any(|p| name.starts_with(p.as_str()));
    let mut adam = Adam::new_matching(&model.vs, cfg.adam, mine);
    let z = cache.z.to_device(model.device());
    let positions: Vec<usize> = (0..cache.len()).collect();
    let (train, mut val) = split_indices(&positions, cfg.val_fraction, seed);
    let n_val = val.len();
    if val.is_empty() {
        val = train.clone();
    }
    let rows = |idx: &[usize]| {
        let i: Vec<i64> = idx.iter().map(|&i| i as i64).collect();
        z.index_select(0, &Tensor::from_slice(&i).to_device(z.device()))
    };
    let zval = rows(&val);
    let ratios = || -> Vec<f64> {
        losses::shift_agreement(model, &zval, from)
            .iter()
            .map(|s| s.ratio)
            .collect()
    };
    let batch_loss = |batch: &[usize]| {
        let zb = rows(batch);
        let zf = zb.select(1, from as i64);
        let per_target: Vec<Tensor> = to
            .iter()
            .filter_map(|&j| {
                let m = model.learned_map(from, j)?;
                Some(
                    m.forward(&zf)
                        .mse_loss(&zb.select(1, j as i64), Reduction::Mean),
                )
            })
            .collect();
        Tensor::stack(&per_target, 0).sum(Kind::Float)
    };
    let (ratio_before, best_epoch) = fit_keeping_best(
        (&model.vs, &mine),
        &mut adam,
        (&train, cfg, seed),
        batch_loss,
        ratios,
    );
    Ok(MapFitReport {
        from,
        to,
        ratio_before,
        ratio_after: ratios(),
        best_epoch,
        steps: adam.step,
        n_train: train.len(),
        n_val,
        elapsed_s: t0.elapsed().as_secs_f64(),
    })
}

/// Copies of the variables of `vs` whose names `keep` accepts.
fn snapshot_variables(vs: &VarStore, keep: impl Fn(&str) -> bool) -> Vec<(String, Tensor)> {
    vs.variables()
        .into_iter()
        .filter(|(name, _)| keep(name))
        .map(|(name, t)| (name, t.detach().copy()))
        .collect()
}

/// Puts the weights of [`snapshot_variables`] back.
fn restore_variables(vs: &VarStore, saved: &[(String, Tensor)]) {
    let mut vars = vs.variables();
    tch::no_grad(|| {
        for (name, w) in saved {
            if let Some(v) = vars.get_mut(name) {
                v.copy_(w);
            }
        }
    });
}

/// The epochs of a fit to the frozen encoder: `adam` steps on `batch_loss` over `train` in
/// `cfg.batch_size` batches (`cfg.epochs` passes, each in its seeded order), and the weights of
/// `vs` that `keep` names put back to those of the epoch with the lowest mean of `ratios` (the
/// validation shift ratios; epoch 0: the weights before fitting). Returns the ratios before
/// fitting and the epoch kept.
fn fit_keeping_best(
    (vs, keep): (&VarStore, &dyn Fn(&str) -> bool),
    adam: &mut Adam,
    (train, cfg, seed): (&[usize], &MapFitConfig, u64),
    batch_loss: impl Fn(&[usize]) -> Tensor,
    ratios: impl Fn() -> Vec<f64>,
) -> (Vec<f64>, usize) {
    let score = |r: &[f64]| r.iter().sum::<f64>() / r.len().max(1) as f64;
    let ratio_before = ratios();
    let (mut best, mut best_epoch) = (score(&ratio_before), 0);
    let mut best_w = snapshot_variables(vs, keep);
    for epoch in 0..cfg.epochs {
        for batch in epoch_order(train, seed, epoch).chunks(cfg.batch_size.max(1)) {
            let loss = batch_loss(batch);
            adam.zero_grad();
            loss.backward();
            adam.step();
        }
        let r = score(&ratios());
        if r < best {
            (best, best_epoch) = (r, epoch + 1);
            best_w = snapshot_variables(vs, keep);
        }
    }
    restore_variables(vs, &best_w);
    (ratio_before, best_epoch)
}

/// Fits feature-space maps out of camera `from` ([`FeatureWarp`], after the encoder's first
/// `layers` convolutions, `None`: all; moving what `form` allows) to `model`'s frozen encoder on every sample of `dataset`
/// (the representation's own data), with `cfg`'s settings: the squared error of the embeddings
/// they predict, through the rest of the encoder, against the real ones of every other camera;
/// the epoch with the best validation shift ratio is kept. Deterministic for a given `seed`.
pub fn fit_feature_warp(
    model: &mut RepresentationModel,
    dataset: &Dataset,
    (from, layers, form): (usize, Option<usize>, WarpForm),
    cfg: &MapFitConfig,
    seed: u64,
) -> Result<(FeatureWarp, MapFitReport)> {
    let t0 = Instant::now();
    let n = model.n_cams;
    if dataset.spec().n_cams() != n {
        return Err(LearnerError::Shape(format!(
            "feature maps: dataset has {} cameras, model {n}",
            dataset.spec().n_cams()
        )));
    }
    let device = model.device();
    let warp = FeatureWarp::new(&model.cfg, n, from, (layers, form), device)?;
    let to = warp.targets();
    // The encoder is frozen: its feature maps of the `from` camera and every camera's
    // embeddings are computed once.
    let cams: Vec<usize> = (0..n).collect();
    let all: Vec<usize> = (0..dataset.len()).collect();
    let (fs, zs): (Vec<Tensor>, Vec<Tensor>) = tch::no_grad(|| {
        all.chunks(256)
            .map(|b| {
                let x = dataset.batch_images(b, &cams, device);
                let s = x.size();
                let f = warp.features(&model.encoder, &x.view([s[0] * n as i64, s[2], s[3], s[4]]));
                let z = model
                    .encoder
                    .embed_from(&f, warp.layers())
                    .view([s[0], n as i64, -1]);
                let fsz = f.size();
                let own = f
                    .view([s[0], n as i64, fsz[1], fsz[2], fsz[3]])
                    .select(1, from as i64);
                (own, z)
            })
            .unzip()
    });
    if fs.is_empty() {
        return Err(LearnerError::Config(
            "feature maps: no samples to fit on".into(),
        ));
    }
    let (f, z) = (Tensor::cat(&fs, 0), Tensor::cat(&zs, 0));
    let positions: Vec<usize> = (0..all.len()).collect();
    let (train, mut val) = split_indices(&positions, cfg.val_fraction, seed);
    let n_val = val.len();
    if val.is_empty() {
        val = train.clone();
    }
    let rows = |t: &Tensor, idx: &[usize]| {
        let i: Vec<i64> = idx.iter().map(|&i| i as i64).collect();
        t.index_select(0, &Tensor::from_slice(&i).to_device(t.device()))
    };
    let (fval, zval) = (rows(&f, &val), rows(&z, &val));
    // Only the maps learn: the embedding layer they predict through stays as trained.
    model.vs.freeze();
    let encoder = &model.encoder;
    let ratios = || -> Vec<f64> {
        losses::predicted_shift_agreement(&zval, from, |j| warp.predict(encoder, &fval, j))
            .iter()
            .map(|s| s.ratio)
            .collect()
    };
    let mut adam = Adam::new_matching(&warp.vs, cfg.adam, |_| true);
    let batch_loss = |batch: &[usize]| {
        let (fb, zb) = (rows(&f, batch), rows(&z, batch));
        let per_target: Vec<Tensor> = to
            .iter()
            .map(|&j| {
                warp.predict(encoder, &fb, j)
                    .mse_loss(&zb.select(1, j as i64), Reduction::Mean)
            })
            .collect();
        Tensor::stack(&per_target, 0).sum(Kind::Float)
    };
    let (ratio_before, best_epoch) = fit_keeping_best(
        (&warp.vs, &|_: &str| true),
        &mut adam,
        (&train, cfg, seed),
        batch_loss,
        ratios,
    );
    let ratio_after = ratios();
    model.vs.unfreeze();
    let report = MapFitReport {
        from,
        to,
        ratio_before,
        ratio_after,
        best_epoch,
        steps: adam.step,
        n_train: train.len(),
        n_val,
        elapsed_s: t0.elapsed().as_secs_f64(),
    };
    Ok((warp, report))
}

/// Trains the policy MLP on prepared embedding–action pairs (the encoder is not involved).
/// `policy` already holds the frozen encoder and its action ranges; only its head is optimised,
/// on actions in the head's normalised units, after its input centring is fitted to `data.z`.
pub fn train_policy_head(
    policy: &mut Policy,
    data: &PolicyData,
    cfg: &TrainConfig,
    ckpt_dir: Option<&Path>,
) -> Result<TrainReport> {
    let device = policy.device();
    let z = data.z.to_device(device);
    policy.head.fit_input(&z);
    let a = policy
        .head
        .normalize_actions(&data.actions.to_device(device));
    // Split by source sample so augmented copies of one sample stay on one side.
    let samples: Vec<usize> = {
        let mut s = data.sample.clone();
        s.sort_unstable();
        s.dedup();
        s
    };
    let (_, val_s) = split_indices(&samples, cfg.val_fraction, cfg.seed);
    let val_set: std::collections::HashSet<usize> = val_s.into_iter().collect();
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (row, s) in data.sample.iter().enumerate() {
        if val_set.contains(s) {
            val.push(row);
        } else {
            train.push(row);
        }
    }
    if train.is_empty() {
        std::mem::swap(&mut train, &mut val);
    }
    let mut vs = std::mem::replace(&mut policy.vs, VarStore::new(device));
    let p: &Policy = policy;
    let loss = |idx: &[usize], _: f64| {
        let rows: Vec<i64> = idx.iter().map(|&i| i as i64).collect();
        let rows = Tensor::from_slice(&rows).to_device(device);
        let pred = p.head.forward_normalized(&z.index_select(0, &rows));
        let total = losses::policy_loss(&pred, &a.index_select(0, &rows));
        let zero = Tensor::zeros([], (Kind::Float, device));
        LossTerms {
            rc: zero.shallow_clone(),
            eq: zero.shallow_clone(),
            eq_rc: zero,
            total,
        }
    };
    let args = LoopArgs {
        kind: "policy",
        train,
        val,
        cfg,
        ckpt_dir,
        config_json: serde_json::to_value(cfg)?,
        grad_shares: None,
    };
    let val_rows = args.val.clone();
    let r = run_loop(&mut vs, args, &loss);
    policy.vs = vs;
    let r = r?;
    if let Some(l) = r.final_losses() {
        log_policy_fit(policy, &z, &a, &val_rows, data.len(), &r, l.total);
    }
    Ok(r)
}

/// Logs how well a trained head fits, all in its normalised action units: how much of the
/// label variance it explains is the first thing to look at when a policy drives badly.
fn log_policy_fit(
    policy: &Policy,
    z: &Tensor,
    a: &Tensor,
    val_rows: &[usize],
    rows: usize,
    r: &TrainReport,
    val_mse: f64,
) {
    let device = policy.device();
    // Per action: the share of its validation variance the head explains. A head that fits
    // one action and not another (δz but not δyaw, say) looks fine in the total.
    let val_r2: Vec<f64> = if val_rows.len() > 1 {
        let rows: Vec<i64> = val_rows.iter().map(|&i| i as i64).collect();
        let rows = Tensor::from_slice(&rows).to_device(device);
        let truth = a.index_select(0, &rows);
        let pred = tch::no_grad(|| policy.head.forward_normalized(&z.index_select(0, &rows)));
        let resid = (&pred - &truth).square().mean_dim(0i64, false, Kind::Float);
        let var = truth.var_dim(0i64, true, false);
        let r2 = Tensor::ones_like(&var) - resid / var.clamp_min(1e-12);
        Vec::<f64>::try_from(r2.to_kind(Kind::Double).to_device(tch::Device::Cpu))
            .unwrap_or_default()
    } else {
        Vec::new()
    };
    let label_var = a
        .var_dim(0i64, true, false)
        .mean(Kind::Float)
        .double_value(&[]);
    let train_mse = r.history.last().map_or(f64::NAN, |e| e.train.total);
    tracing::info!(
        setup = policy.meta.setup,
        rows,
        train_mse,
        val_mse,
        label_var,
        val_r2 = ?val_r2,
        "policy trained"
    );
}

/// Builds the training pairs of `setup` from `repr` on `indices` of `dataset` (all when `None`),
/// trains a policy on them and returns it (encoder copied from `repr`, frozen).
///
/// `cache`: embeddings of every camera computed once per dataset with
/// [`EmbeddingCache::compute`]; pass the same cache for every setup so nothing is re-encoded
/// (computed here when `None`). Policy weights start from `tch::manual_seed(cfg.train.seed)`.
pub fn train_policy(
    setup: &Setup,
    repr: &RepresentationModel,
    dataset: &Dataset,
    indices: Option<&[usize]>,
    cache: Option<&EmbeddingCache>,
    cfg: &PolicyTrainConfig,
    ckpt_dir: Option<&Path>,
) -> Result<(Policy, TrainReport)> {
    let owned;
    let cache = match cache {
        Some(c) => c,
        None => {
            let all: Vec<usize> = match indices {
                Some(i) => i.to_vec(),
                None => (0..dataset.len()).collect(),
            };
            owned = EmbeddingCache::compute(repr, dataset, &all, 256, cfg.train.quiet)?;
            &owned
        }
    };
    let data = setups::build_policy_data(setup, repr, dataset, cache, indices, &cfg.setup, None)?;
    tch::manual_seed(cfg.train.seed as i64);
    let mut policy =
        Policy::from_representation(repr, &dataset.action_ranges()?, &setup.to_string())?;
    let report = train_policy_head(&mut policy, &data, &cfg.train, ckpt_dir)?;
    Ok((policy, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixture;
    use crate::model::EmbeddingMap;

    #[test]
    fn split_is_stable_and_disjoint() {
        let items: Vec<usize> = (0..1000).collect();
        let (t, v) = split_indices(&items, 0.1, 3);
        assert_eq!(t.len() + v.len(), 1000);
        // Disjoint and covering: every item is in exactly one part.
        let mut all: Vec<usize> = t.iter().chain(&v).copied().collect();
        all.sort_unstable();
        assert_eq!(all, items);
        assert!(v.len() > 50 && v.len() < 150, "{}", v.len());
        let (t2, v2) = split_indices(&items[..500], 0.1, 3);
        assert!(v2.iter().all(|i| v.contains(i)) && t2.iter().all(|i| t.contains(i)));
        assert_eq!(split_indices(&[7], 1.0, 0).0, vec![7]);
    }

    /// Every camera of a sample gets the same colouring, samples without a seed none, and a
    /// seed always the same.
    #[test]
    fn colour_jitter_recolours_a_sample_alike_in_every_camera() {
        let _g = fixture::torch_lock();
        tch::manual_seed(2);
        let one = Tensor::rand([3, 1, 3, 4, 5], (Kind::Float, tch::Device::Cpu));
        let x = Tensor::cat(&[&one, &one], 1); // two cameras with the same image
        let seeds = [Some(1), None, Some(2)];
        let y = colour_jitter(&x, 0.2, &seeds);
        assert!(y.select(1, 0).allclose(&y.select(1, 1), 0.0, 0.0, false));
        assert!(y.get(1).equal(&x.get(1)));
        assert!(!y.get(0).allclose(&x.get(0), 1e-3, 1e-3, false));
        assert!(!y.get(0).allclose(&y.get(2), 1e-3, 1e-3, false));
        assert!(y.equal(&colour_jitter(&x, 0.2, &seeds)));
        let (lo, hi) = (y.min().double_value(&[]), y.max().double_value(&[]));
        assert!((0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi));
    }

    fn repr_cfg(epochs: usize) -> RepresentationTrainConfig {
        RepresentationTrainConfig {
            model: fixture::test_model_cfg(),
            loss: LossWeights::default(),
            train: TrainConfig {
                epochs,
                batch_size: 16,
                adam: AdamConfig {
                    lr: 1e-3,
                    ..Default::default()
                },
                quiet: true,
                seed: 5,
                ..Default::default()
            },
            colour_jitter: 0.0,
            jitter_target: JitterTarget::Jittered,
        }
    }

    /// Reconstructing another theme's center images alongside (`ThemeRc`) teaches the decoder
    /// those images, which the training data alone does not.
    #[test]
    fn theme_rc_teaches_the_other_themes_center_images() {
        let _g = crate::data::fixture::torch_lock();
        tch::set_num_threads(1);
        let dir = tempfile::tempdir().unwrap();
        let ds = fixture::dataset(&dir.path().join("a"), 48, 1);
        let other = fixture::dataset_with(&dir.path().join("b"), 48, 2, |v| 255 - v);
        let cfg = repr_cfg(16);
        let (plain, _) = train_representation(&cfg, &ds, None, None, tch::Device::Cpu).unwrap();
        let with = RepresentationData {
            dataset: &ds,
            theme_rc: Some(ThemeRc {
                dataset: &other,
                camera: 1,
                weight: 1.0,
            }),
        };
        let (seen, _) = train_representation(&cfg, with, None, None, tch::Device::Cpu).unwrap();
        let all: Vec<usize> = (0..other.len()).collect();
        let x = other.batch_images(&all, &[1], tch::Device::Cpu);
        let err = |m: &RepresentationModel| {
            tch::no_grad(|| losses::reconstruction_loss(m, &x).double_value(&[]))
        };
        let (e_plain, e_seen) = (err(&plain), err(&seen));
        eprintln!("other theme's rc: plain {e_plain:.5}, with ThemeRc {e_seen:.5}");
        assert!(
            e_seen < 0.8 * e_plain,
            "plain {e_plain}, with ThemeRc {e_seen}"
        );
        // Its own theme is still learned.
        let own = ds.batch_images(&all, &[1], tch::Device::Cpu);
        let own_err = tch::no_grad(|| losses::reconstruction_loss(&seen, &own).double_value(&[]));
        assert!(own_err < e_plain, "own {own_err}");
    }

    #[test]
    fn cosine_schedule_starts_at_the_rate_and_ends_at_zero() {
        let c = LrSchedule::Cosine;
        assert_eq!(c.lr(1e-3, 0, 100), 1e-3);
        assert!((c.lr(1e-3, 50, 100) - 5e-4).abs() < 1e-12);
        assert!(c.lr(1e-3, 99, 100) < 1e-6 && c.lr(1e-3, 99, 100) > 0.0);
        assert_eq!(c.lr(1e-3, 150, 100), 0.0);
        assert_eq!(LrSchedule::Constant.lr(1e-3, 99, 100), 1e-3);
        let t: TrainConfig = toml::from_str("lr_schedule = \"cosine\"").unwrap();
        assert_eq!(t.lr_schedule, LrSchedule::Cosine);
    }

    #[test]
    fn checkpoint_resume_is_bit_identical() {
        for schedule in [LrSchedule::Constant, LrSchedule::Cosine] {
            resume_is_bit_identical(schedule);
        }
    }

    fn resume_is_bit_identical(schedule: LrSchedule) {
        let _g = crate::data::fixture::torch_lock();
        tch::set_num_threads(1);
        let dir = tempfile::tempdir().unwrap();
        let ds = fixture::dataset(&dir.path().join("data"), 48, 1);
        let mut cfg = repr_cfg(2);
        cfg.train.lr_schedule = schedule;
        // Reference: straight through.
        let (_, full) = train_representation(&cfg, &ds, None, None, tch::Device::Cpu).unwrap();
        assert!(full.completed);
        // Interrupted mid-epoch 0 (after 2 of 3 batches; every-step checkpoints) ...
        let ck = dir.path().join("ck");
        let mut c1 = cfg.clone();
        c1.train.max_steps = Some(2);
        c1.train.checkpoint_every = 1;
        let (_, part) = train_representation(&c1, &ds, None, Some(&ck), tch::Device::Cpu).unwrap();
        assert!(!part.completed);
        assert_eq!(part.steps, 2);
        // ... then resumed by a fresh process with different initial weights.
        let mut c2 = cfg.clone();
        c2.train.seed = 5;
        tch::manual_seed(999);
        let mut m = RepresentationModel::new(&cfg.model, 3, tch::Device::Cpu).unwrap();
        let rest = train_representation_model(&mut m, &c2, &ds, None, Some(&ck)).unwrap();
        assert_eq!(rest.resumed_from_step, Some(2));
        assert!(rest.completed);
        assert_eq!(
            rest.step_losses, full.step_losses,
            "losses differ after resume"
        );
        assert_eq!(rest.history.len(), 2);
        assert_eq!(
            rest.history.last().unwrap().val,
            full.history.last().unwrap().val
        );
    }

    /// Trains on shifted-crop scenes; returns (first, last epoch losses) and held-out MSEs of
    /// the learned, translation and random maps predicting side-camera embeddings.
    fn train_and_compare(epochs: usize) -> (LossValues, LossValues, f64, f64, f64) {
        tch::set_num_threads(2);
        let dir = tempfile::tempdir().unwrap();
        let ds = fixture::dataset(&dir.path().join("data"), 320, 2);
        let cfg = repr_cfg(epochs);
        let all: Vec<usize> = (0..256).collect();
        let (model, rep) =
            train_representation(&cfg, &ds, Some(&all), None, tch::Device::Cpu).unwrap();
        let first = rep.history.first().unwrap().train;
        let last = rep.history.last().unwrap().train;
        eprintln!("first {first}\nlast  {last}");
        let train_cache = EmbeddingCache::compute(&model, &ds, &all, 64, true).unwrap();
        let held: Vec<usize> = (256..320).collect();
        let test_cache = EmbeddingCache::compute(&model, &ds, &held, 64, true).unwrap();
        let c = ds.spec().camera_index("center").unwrap();
        let trans = crate::model::TranslationMap::fit(&train_cache.z, c);
        let d = cfg.model.embedding();
        let random = crate::model::RandomMap::new(3, d, 1, tch::Device::Cpu);
        let err = |m: &dyn EmbeddingMap| -> f64 {
            tch::no_grad(|| {
                let zc = test_cache.z.select(1, c as i64);
                [0usize, 2]
                    .iter()
                    .map(|&j| {
                        let zj = test_cache.z.select(1, j as i64);
                        (m.map(&zc, c, j) - zj)
                            .square()
                            .mean(Kind::Float)
                            .double_value(&[])
                    })
                    .sum()
            })
        };
        let (e_l, e_t, e_r) = (err(&model), err(&trans), err(&random));
        let zc = test_cache.z.select(1, c as i64);
        let var = zc
            .var_dim(0, false, false)
            .mean(Kind::Float)
            .double_value(&[]);
        eprintln!("held-out MSE: learned {e_l:.6}, translation {e_t:.6}, random {e_r:.6}; var(Zc) {var:.6}");
        (first, last, e_l, e_t, e_r)
    }

    /// On shifted-crop scenes the losses fall and, on held-out samples, the learned map predicts
    /// side-camera embeddings better than both baselines: the random map and the translation map.
    #[test]
    fn equivariance_loss_falls_and_learned_map_beats_baselines() {
        let _g = crate::data::fixture::torch_lock();
        let (first, last, e_l, e_t, e_r) = train_and_compare(12);
        assert!(
            last.eq < 0.5 * first.eq,
            "L_eq did not fall: {} → {}",
            first.eq,
            last.eq
        );
        assert!(last.total < first.total);
        assert!(last.rc < first.rc);
        assert!(e_l < e_r, "learned {e_l} not better than random {e_r}");
        assert!(e_l < e_t, "learned {e_l} not better than translation {e_t}");
    }

    /// Embeddings whose views differ by a fixed nonlinear function of the center one: fitting
    /// must explain most of the shift, and must touch only the maps out of the center camera.
    #[test]
    fn map_fit_learns_the_shift_and_touches_only_its_maps() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(11);
        let model = RepresentationModel::new(&fixture::test_model_cfg(), 3, tch::Device::Cpu)
            .expect("a valid model");
        let d = model.cfg.embedding();
        let zc = Tensor::randn([400, d], (Kind::Float, tch::Device::Cpu));
        let w = Tensor::randn([d, d], (Kind::Float, tch::Device::Cpu)) * (0.5 / (d as f64).sqrt());
        let shift = zc.matmul(&w).tanh();
        let z = Tensor::stack(&[&zc + &shift, zc.shallow_clone(), &zc - &shift * 0.5], 1);
        let cache = EmbeddingCache {
            indices: (0..400).collect(),
            z,
        };
        let before: Vec<(String, Tensor)> = model
            .vs
            .variables()
            .into_iter()
            .map(|(n, t)| (n, t.detach().copy()))
            .collect();
        let off = MapFitConfig {
            epochs: 0,
            ..MapFitConfig::default()
        };
        let r0 = fit_maps_from(&model, &cache, 1, &off, 0).expect("fit");
        assert_eq!((r0.best_epoch, r0.steps), (0, 0));
        assert_eq!(r0.ratio_before, r0.ratio_after);
        for (_, &ratio) in r0.to.iter().zip(&r0.ratio_before) {
            assert!(
                (ratio - 1.0).abs() < 1e-5,
                "identity maps score 1, got {ratio}"
            );
        }
        let cfg = MapFitConfig {
            epochs: 60,
            ..MapFitConfig::default()
        };
        let r = fit_maps_from(&model, &cache, 1, &cfg, 0).expect("fit");
        assert_eq!(r.to, [0, 2]);
        assert!(r.best_epoch > 0 && r.n_val > 0);
        for &ratio in &r.ratio_after {
            assert!(
                ratio < 0.3,
                "the fit explains too little of the shift: {r:?}"
            );
        }
        let fitted = [
            RepresentationModel::map_var_prefix(1, 0),
            RepresentationModel::map_var_prefix(1, 2),
        ];
        let now = model.vs.variables();
        for (name, old) in &before {
            let same = now[name].equal(old);
            let mine = fitted.iter().any(|p| name.starts_with(p.as_str()));
            // Output layers start at zero, so every fitted map's output layer must have moved.
            if mine && name.contains(".l2.") {
                assert!(!same, "{name} did not move");
            }
            if !mine {
                assert!(
                    same,
                    "{name} changed but is not a map out of the center camera"
                );
            }
        }
        // The kept weights are those of the best epoch: refitting from them cannot start worse.
        let again = fit_maps_from(&model, &cache, 1, &off, 0).expect("fit");
        assert_eq!(again.ratio_before, r.ratio_after);
    }

    /// The fixture's cameras see one wider image at three horizontal offsets. Feature-space
    /// maps fitted on one theme predict the side cameras' embeddings in another theme (the same
    /// scenes with inverted colours) better than the embedding maps fitted on the same data,
    /// and the fit leaves the encoder as it was, and trainable.
    #[test]
    fn feature_maps_fitted_in_one_theme_carry_into_another() {
        let _g = crate::data::fixture::torch_lock();
        tch::set_num_threads(2);
        let dir = tempfile::tempdir().unwrap();
        let own = fixture::dataset(&dir.path().join("a"), 240, 1);
        let other = fixture::dataset_with(&dir.path().join("b"), 120, 2, |v| 255 - v);
        tch::manual_seed(5);
        let mut model = RepresentationModel::new(&fixture::test_model_cfg(), 3, tch::Device::Cpu)
            .expect("a valid model");
        let before = snapshot_variables(&model.vs, |_| true);
        // Both kinds of maps start at the identity; a faster rate than the presets' lets them
        // get far from it in a test's few steps.
        let cfg = MapFitConfig {
            epochs: 60,
            adam: AdamConfig {
                lr: 1e-2,
                ..AdamConfig::default()
            },
            ..MapFitConfig::default()
        };
        let (warp, r) =
            fit_feature_warp(&mut model, &own, (1, None, WarpForm::Rows), &cfg, 0).expect("fit");
        // The same fit on the feature maps after the second convolution.
        let (early, r_early) =
            fit_feature_warp(&mut model, &own, (1, Some(2), WarpForm::Rows), &cfg, 0).expect("fit");
        assert_eq!(early.layers(), 2);
        // And with every position of those feature maps mixed.
        let (positions, r_positions) =
            fit_feature_warp(&mut model, &own, (1, Some(2), WarpForm::Positions), &cfg, 0)
                .expect("fit");
        assert_eq!(positions.form(), WarpForm::Positions);
        // A mixing of all 5 × 21 positions has 105² weights where the rows have 5 × 21², and in
        // these 240 steps it is still falling at the last epoch (0.37 / 0.34 on 2026-12-24).
        for (r, most) in [(&r, 0.3), (&r_early, 0.3), (&r_positions, 0.5)] {
            assert_eq!(r.to, [0, 2]);
            for (&b, &a) in r.ratio_before.iter().zip(&r.ratio_after) {
                assert!((b - 1.0).abs() < 1e-5, "identity maps score 1, got {b}");
                assert!(a < most, "the fit explains too little of the shift: {r:?}");
            }
        }
        for (name, old) in &before {
            assert!(model.vs.variables()[name].equal(old), "{name} changed");
        }
        assert!(model
            .vs
            .trainable_variables()
            .iter()
            .all(|t| t.requires_grad()));

        let all_own: Vec<usize> = (0..own.len()).collect();
        let cache = EmbeddingCache::compute(&model, &own, &all_own, 64, true).unwrap();
        fit_maps_from(&model, &cache, 1, &cfg, 0).expect("fit");
        let all: Vec<usize> = (0..other.len()).collect();
        let z = EmbeddingCache::compute(&model, &other, &all, 64, true)
            .unwrap()
            .z;
        let embedding = losses::shift_agreement(&model, &z, 1);
        let predicted = setups::warp_predictions(&warp, &model, &other, &all, 64);
        let features = losses::predicted_shift_agreement(&z, 1, |j| {
            predicted[usize::from(j == 2)].shallow_clone()
        });
        for (e, f) in embedding.iter().zip(&features) {
            assert!(
                f.ratio < e.ratio && f.cos > e.cos,
                "camera {}: feature maps {f:?}, embedding maps {e:?}",
                f.to
            );
        }
        // Applied to the images of the equivariant setup, they are the predictions again.
        model.set_warp(warp);
        let data = setups::build_policy_data(
            &Setup::Equivariant,
            &model,
            &other,
            &EmbeddingCache::compute(&model, &other, &all, 64, true).unwrap(),
            None,
            &SetupConfig::default(),
            None,
        )
        .unwrap();
        let n = all.len() as i64;
        assert!(data
            .z
            .narrow(0, n, n)
            .allclose(&predicted[0], 1e-5, 1e-6, false));
    }
}
