//! Policy training data for every setup compared in the paper (DESIGN §1.4).
//!
//! All setups work on embeddings from the frozen encoder, computed **once per dataset** into an
//! [`EmbeddingCache`] (every camera of every sample) and shared by all setups. Labels of camera
//! `j` are always `expert_action + label_correction[j]` with the correction read from the
//! sample's simulator `SimInfo` stored in the dataset (never a constant in the learner; the
//! center camera's declared correction, normally 0, is applied too).
//!
//! - `center`: `Z_c`, expert action.
//! - `equivariant`: `Z_c` plus `M_{c→j}(Z_c)` for every other camera `j` (learned maps),
//!   corrected labels.
//! - `all-cameras`: real `Z_j` of every camera, corrected labels (the upper bound).
//! - `noise-σ`: `Z_c` plus `k` embeddings of the center image with zero-mean Gaussian pixel
//!   noise of std σ added to the image in `[0, 1]` (clamped back to `[0, 1]`), labelled with the
//!   expert action. `k` defaults to `n_cams − 1`, so the setup gets as many pairs as
//!   `equivariant`. The noise is drawn **once per sample** (from `tch::manual_seed` of a seed
//!   derived from `SetupConfig::seed` and σ) when the data are built, consistent with computing
//!   embeddings once per dataset; it is deterministic for a given seed.
//! - `random-map`: like equivariant with a fixed random linear map per camera pair.
//! - `translation-map`: like equivariant with `M_{c→j}(Z) = Z + Δ_j`, `Δ_j` the mean of
//!   `Z_j − Z_c` over the representation's own data (where the learned maps were fitted).
//!
//! With a target's center-camera moments given ([`build_policy_data`]'s `align`, fitted by
//! [`camera_moments`] as [`MapAlignment`] says), the learned and the translation maps, both
//! fitted in the representation's theme, are applied through [`AlignedMap`]; the random map,
//! fitted nowhere, is not.

use crate::data::dataset::Dataset;
use crate::error::{LearnerError, Result};
use crate::model::warp::FeatureWarp;
use crate::model::{AlignedMap, EmbeddingMap, EmbeddingMoments, RandomMap, RepresentationModel};
use crate::train::progress;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use tch::{Device, Kind, Tensor};

/// A policy-training setup; named in configs and results as its [`fmt::Display`] form.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Setup {
    Center,
    Equivariant,
    AllCameras,
    /// Gaussian pixel noise with this σ (images in [0, 1]).
    Noise(f32),
    RandomMap,
    TranslationMap,
}

impl Setup {
    /// The noise levels of the paper.
    pub const NOISE_SIGMAS: [f32; 5] = [0.01, 0.05, 0.1, 0.2, 0.3];

    /// Every setup of the paper's tables, in table order.
    pub fn all() -> Vec<Setup> {
        let mut v = vec![Setup::Center, Setup::Equivariant, Setup::AllCameras];
        v.extend(Self::NOISE_SIGMAS.iter().map(|&s| Setup::Noise(s)));
        v.extend([Setup::RandomMap, Setup::TranslationMap]);
        v
    }
}

impl fmt::Display for Setup {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Setup::Center => f.write_str("center"),
            Setup::Equivariant => f.write_str("equivariant"),
            Setup::AllCameras => f.write_str("all-cameras"),
            Setup::Noise(s) => write!(f, "noise-{s}"),
            Setup::RandomMap => f.write_str("random-map"),
            Setup::TranslationMap => f.write_str("translation-map"),
        }
    }
}

impl FromStr for Setup {
    type Err = LearnerError;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "center" => Ok(Setup::Center),
            "equivariant" => Ok(Setup::Equivariant),
            "all-cameras" => Ok(Setup::AllCameras),
            "random-map" => Ok(Setup::RandomMap),
            "translation-map" => Ok(Setup::TranslationMap),
            other => {
                let sigma = other
                    .strip_prefix("noise-")
                    .and_then(|x| x.parse::<f32>().ok())
                    .filter(|x| x.is_finite() && *x >= 0.0);
                sigma.map(Setup::Noise).ok_or_else(|| {
                    LearnerError::Config(format!(
                        "unknown setup {other:?} (expected center, equivariant, all-cameras, \
                         noise-<σ>, random-map or translation-map)"
                    ))
                })
            }
        }
    }
}

impl Serialize for Setup {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for Setup {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Setup-specific data construction settings.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SetupConfig {
    /// Noisy copies per sample for `noise-σ` (default: n_cams − 1).
    pub noise_copies: Option<usize>,
    /// Seed of the noise and of the random map (default 0).
    pub seed: u64,
    /// Name of the center camera (default `center`).
    pub center_camera: String,
    /// Batch size for encoding images (default 256).
    pub encode_batch: usize,
    /// Not in the paper: for each fraction α, every row a setup adds for another camera j also
    /// comes as a row part of the way there: z_c + α (z_j − z_c), labelled (1 − α) y_c + α y_j,
    /// the correction of a camera α of the way to j to first order (empty, the default: none).
    /// For the setups without such rows (`center`, `noise-σ`) it changes nothing.
    pub shift_fractions: Vec<f32>,
    /// A diagnostic, not the method: the `equivariant` rows of these cameras are their
    /// recorded embeddings, as `all-cameras` has them, instead of the maps' predictions, so
    /// that what each camera's map costs can be measured on its own (empty, the default).
    pub recorded_cameras: Vec<String>,
    /// What of the recorded shift those rows take (`whole`, the default).
    pub recorded_part: RecordedPart,
}

/// What of a recorded camera's shift `z_j − z_c` the diagnostic rows of
/// [`SetupConfig::recorded_cameras`] take, so that a map's cost can be split into its
/// direction's and its length's.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RecordedPart {
    /// The recorded embedding itself.
    #[default]
    Whole,
    /// The predicted shift's direction at the recorded shift's length.
    Length,
    /// The recorded shift's direction at the predicted shift's length.
    Direction,
}

impl RecordedPart {
    /// The name in a config (`augment.recorded_part`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Whole => "whole",
            Self::Length => "length",
            Self::Direction => "direction",
        }
    }

    /// What the rows were, as the report says it.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Whole => "their recorded embeddings",
            Self::Length => "the maps' predicted shifts brought to the recorded shifts' length",
            Self::Direction => "the recorded shifts' direction at the maps' predicted length",
        }
    }
}

impl Default for SetupConfig {
    fn default() -> Self {
        Self {
            noise_copies: None,
            seed: 0,
            center_camera: "center".into(),
            encode_batch: 256,
            shift_fractions: Vec::new(),
            recorded_cameras: Vec::new(),
            recorded_part: RecordedPart::Whole,
        }
    }
}

/// Embeddings of every camera of a set of samples: `z[k, cam, :]` is sample `indices[k]`.
pub struct EmbeddingCache {
    pub indices: Vec<usize>,
    /// `[N, n_cams, D]` on the CPU.
    pub z: Tensor,
}

impl fmt::Debug for EmbeddingCache {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EmbeddingCache")
            .field("n", &self.indices.len())
            .field("shape", &self.z.size())
            .finish()
    }
}

impl EmbeddingCache {
    /// Encodes every camera of `indices` with the frozen encoder (no gradient).
    pub fn compute(
        model: &RepresentationModel,
        dataset: &Dataset,
        indices: &[usize],
        batch: usize,
        quiet: bool,
    ) -> Result<Self> {
        if dataset.spec().n_cams() != model.n_cams {
            return Err(LearnerError::Shape(format!(
                "dataset has {} cameras, model {}",
                dataset.spec().n_cams(),
                model.n_cams
            )));
        }
        let cams: Vec<usize> = (0..model.n_cams).collect();
        let dev = model.device();
        let n = model.n_cams as i64;
        let pb = progress::progress(indices.len() as u64, quiet, "encoding".into());
        let parts: Vec<Tensor> = tch::no_grad(|| {
            indices
                .chunks(batch.max(1))
                .map(|b| {
                    let x = dataset.batch_images(b, &cams, dev);
                    let s = x.size();
                    let z = model
                        .encode(&x.view([s[0] * n, s[2], s[3], s[4]]))
                        .view([s[0], n, -1])
                        .to_device(Device::Cpu);
                    pb.inc(b.len() as u64);
                    z
                })
                .collect()
        });
        pb.finish_and_clear();
        let z = if parts.is_empty() {
            Tensor::zeros([0, n, model.cfg.embedding()], (Kind::Float, Device::Cpu))
        } else {
            Tensor::cat(&parts, 0)
        };
        Ok(Self {
            indices: indices.to_vec(),
            z,
        })
    }

    pub fn len(&self) -> usize {
        self.indices.len()
    }
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }
}

/// Embedding–action pairs for policy learning.
pub struct PolicyData {
    /// `[R, D]` on the CPU.
    pub z: Tensor,
    /// `[R, n_actions]` on the CPU.
    pub actions: Tensor,
    /// Dataset sample index each row comes from.
    pub sample: Vec<usize>,
}

impl fmt::Debug for PolicyData {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PolicyData")
            .field("rows", &self.len())
            .finish()
    }
}

impl PolicyData {
    pub fn len(&self) -> usize {
        self.sample.len()
    }
    pub fn is_empty(&self) -> bool {
        self.sample.is_empty()
    }
}

fn corrected_labels(dataset: &Dataset, samples: &[usize], cam: usize) -> Result<Vec<f32>> {
    let mut v = Vec::with_capacity(samples.len() * dataset.spec().n_actions as usize);
    for &i in samples {
        let corr = dataset.label_correction(i, cam)?;
        v.extend(dataset.action(i).iter().zip(corr).map(|(a, c)| a + c));
    }
    Ok(v)
}

fn actions_tensor(v: Vec<f32>, rows: usize, n_actions: i64) -> Tensor {
    Tensor::from_slice(&v).view([rows as i64, n_actions])
}

/// The rows of `cache` holding `indices` (all rows when `None`), and their sample indices.
fn cache_rows(cache: &EmbeddingCache, indices: Option<&[usize]>) -> Result<(Vec<i64>, Vec<usize>)> {
    Ok(match indices {
        None => ((0..cache.len() as i64).collect(), cache.indices.clone()),
        Some(idx) => {
            let pos: std::collections::HashMap<usize, usize> = cache
                .indices
                .iter()
                .enumerate()
                .map(|(k, &i)| (i, k))
                .collect();
            let mut r = Vec::with_capacity(idx.len());
            for i in idx {
                r.push(*pos.get(i).ok_or_else(|| {
                    LearnerError::NotFound(format!("sample {i} in the embedding cache"))
                })? as i64);
            }
            (r, idx.to_vec())
        }
    })
}

/// The embedding moments of `camera` over every sample of `cache` (a dataset's).
/// How maps fitted on one theme's embeddings are used on another's.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MapAlignment {
    /// As fitted (the paper).
    #[default]
    None,
    /// Through [`AlignedMap`], with the policy theme's center-camera moments.
    CenterMoments,
    /// The same with the center camera's covariance: whitening and colouring (CORAL), which
    /// also matches the correlations between dimensions.
    CenterCovariance,
    /// Placed by the center camera's moments, the shift's length scaled by the center camera's
    /// motion yardstick ([`motion_yardstick`]) in the two themes.
    CenterMotion,
    /// Moved by the center camera's mean alone, the shift the map predicts at the source's
    /// mean kept as it is: the spreads are not used.
    CenterMean,
    /// The shift's direction as `center-moments` carries it, its length that of the shift
    /// the map predicts where the policy theme's embedding lies.
    CenterDirection,
}

impl MapAlignment {
    /// The alignments every out-of-distribution run measures, whichever its policies use.
    pub const CARRIED: [Self; 5] = [
        Self::CenterMoments,
        Self::CenterCovariance,
        Self::CenterMotion,
        Self::CenterMean,
        Self::CenterDirection,
    ];

    /// The name in a config (`representation.align`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::CenterMoments => "center-moments",
            Self::CenterCovariance => "center-covariance",
            Self::CenterMotion => "center-motion",
            Self::CenterMean => "center-mean",
            Self::CenterDirection => "center-direction",
        }
    }

    /// What `results.json` appends to a map's name (`learned-aligned`, …) when it was carried
    /// this way; `None` for maps as fitted.
    pub fn transfer_suffix(self) -> Option<&'static str> {
        match self {
            Self::None => None,
            // The first alignment's name, kept so older results read the same.
            Self::CenterMoments => Some("aligned"),
            Self::CenterCovariance => Some("covariance"),
            Self::CenterMotion => Some("motion"),
            Self::CenterMean => Some("mean"),
            Self::CenterDirection => Some("direction"),
        }
    }
}

/// Where the equivariant setup's maps act.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MapSpace {
    /// On the embeddings: the learned maps M_{c→j} (the paper), carried by `align` out of
    /// distribution.
    #[default]
    Embedding,
    /// On the encoder's feature maps ([`FeatureWarp`]), fitted to the frozen encoder on
    /// the representation's own data and applied in any theme as they are (not in the paper).
    Features,
}

impl MapSpace {
    /// The name in a config (`representation.map_space`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Embedding => "embedding",
            Self::Features => "features",
        }
    }
}

/// The embeddings that `warp` predicts for each of its target cameras ([`FeatureWarp::targets`],
/// in that order) from the images of its own camera, for `samples` of `dataset`; on the CPU.
pub fn warp_predictions(
    warp: &FeatureWarp,
    model: &RepresentationModel,
    dataset: &Dataset,
    samples: &[usize],
    batch: usize,
) -> Vec<Tensor> {
    let targets = warp.targets();
    let dev = model.device();
    let mut parts: Vec<Vec<Tensor>> = targets.iter().map(|_| Vec::new()).collect();
    tch::no_grad(|| {
        for b in samples.chunks(batch.max(1)) {
            let x = dataset
                .batch_images(b, &[warp.from_camera()], dev)
                .squeeze_dim(1);
            let f = warp.features(&model.encoder, &x);
            for (part, &j) in parts.iter_mut().zip(&targets) {
                part.push(warp.predict(&model.encoder, &f, j).to_device(Device::Cpu));
            }
        }
    });
    parts.iter().map(|p| Tensor::cat(p, 0)).collect()
}

/// The moments `align` carries a fitted map with, of one camera's embeddings in `cache` (`None`
/// for [`MapAlignment::None`]); with `subspace`, also the principal subspace that holds that
/// share of their variance ([`EmbeddingMoments::with_subspace`]).
pub fn camera_moments(
    cache: &EmbeddingCache,
    dataset: &Dataset,
    camera: &str,
    align: MapAlignment,
    subspace: Option<f64>,
) -> Result<Option<EmbeddingMoments>> {
    let c = dataset
        .spec()
        .camera_index(camera)
        .ok_or_else(|| LearnerError::NotFound(format!("camera {camera:?} in the dataset")))?;
    let z = cache.z.select(1, c as i64);
    let moments = match align {
        MapAlignment::None => None,
        MapAlignment::CenterMoments => Some(EmbeddingMoments::fit(&z)),
        MapAlignment::CenterCovariance => Some(EmbeddingMoments::fit_with_covariance(&z)),
        MapAlignment::CenterMean => Some(EmbeddingMoments {
            length: crate::model::ShiftLength::AtSourceMean,
            ..EmbeddingMoments::fit(&z)
        }),
        MapAlignment::CenterDirection => Some(EmbeddingMoments {
            length: crate::model::ShiftLength::InPlace,
            ..EmbeddingMoments::fit(&z)
        }),
        MapAlignment::CenterMotion => {
            let mut m = EmbeddingMoments::fit(&z);
            m.motion = Some(motion_yardstick(cache, dataset, c).ok_or_else(|| {
                LearnerError::Config(
                    "center-motion alignment: no two consecutive steps of one episode in the \
                     policy theme's data"
                        .into(),
                )
            })?);
            Some(m)
        }
    };
    moments
        .map(|m| match subspace {
            Some(share) => m.with_subspace(&z, share),
            None => Ok(m),
        })
        .transpose()
}

/// Mean distance between camera `camera`'s embeddings of consecutive steps of one episode
/// (same simulator, episode, step and step + 1, both in `cache`): how far the embedding moves
/// while the vehicle moves on by one step. `None` without such a pair.
pub fn motion_yardstick(cache: &EmbeddingCache, dataset: &Dataset, camera: usize) -> Option<f64> {
    let (mut before, mut after) = (Vec::new(), Vec::new());
    for (row, pair) in cache.indices.windows(2).enumerate() {
        let (a, b) = (dataset.meta(pair[0]), dataset.meta(pair[1]));
        if a.sim_id == b.sim_id && a.episode == b.episode && b.step == a.step + 1 {
            before.push(row as i64);
            after.push(row as i64 + 1);
        }
    }
    if before.is_empty() {
        return None;
    }
    let z = cache.z.select(1, camera as i64);
    let step = z.index_select(0, &Tensor::from_slice(&after))
        - z.index_select(0, &Tensor::from_slice(&before));
    Some(
        step.norm_scalaropt_dim(2, [1i64].as_slice(), false)
            .mean(Kind::Float)
            .double_value(&[]),
    )
}

/// The center camera's embeddings of `samples` re-encoded from images with Gaussian pixel
/// noise of `sigma`, one tensor per copy (`cfg.noise_copies`, default one per other camera, so
/// the noise rows have as many samples as the augmented ones), seeded from `cfg.seed` and σ.
fn noisy_copies(
    sigma: f32,
    model: &RepresentationModel,
    dataset: &Dataset,
    samples: &[usize],
    c: usize,
    cfg: &SetupConfig,
) -> Vec<Tensor> {
    let copies = cfg.noise_copies.unwrap_or(dataset.spec().n_cams() - 1);
    let dev = model.device();
    tch::manual_seed((cfg.seed ^ (sigma.to_bits() as u64).wrapping_mul(0x9E37_79B9)) as i64);
    (0..copies)
        .map(|_| {
            let parts: Vec<Tensor> = tch::no_grad(|| {
                samples
                    .chunks(cfg.encode_batch.max(1))
                    .map(|b| {
                        let x = dataset.batch_images(b, &[c], dev).squeeze_dim(1);
                        let noisy = (&x + x.randn_like() * sigma as f64).clamp(0.0, 1.0);
                        model.encode(&noisy).to_device(Device::Cpu)
                    })
                    .collect()
            });
            Tensor::cat(&parts, 0)
        })
        .collect()
}

/// `map`, fitted in `model`'s theme, carried into the policy theme by `align` ([`AlignedMap`]);
/// `None` without `align`.
pub(crate) fn carried<'a>(
    map: &'a dyn EmbeddingMap,
    model: &'a RepresentationModel,
    align: Option<&'a EmbeddingMoments>,
) -> Result<Option<AlignedMap<'a>>> {
    let Some(target) = align else {
        return Ok(None);
    };
    let source = model.center_moments().ok_or_else(|| {
        LearnerError::Config(
            "aligned maps: the representation's center-camera moments were never fitted \
             (RepresentationModel::fit_translation)"
                .into(),
        )
    })?;
    // Without the source's counterpart the map would silently fall back to the per-dimension
    // transfer.
    if target.motion.is_some() && source.motion.is_none() {
        return Err(LearnerError::Config(
            "center-motion alignment: the representation's motion yardstick was never measured \
             (train::fit_translation_on)"
                .into(),
        ));
    }
    if target.covariance.is_some() && source.covariance.is_none() {
        return Err(LearnerError::Config(
            "center-covariance alignment: the representation's center-camera covariance was \
             never fitted (RepresentationModel::fit_translation)"
                .into(),
        ));
    }
    Ok(Some(AlignedMap {
        inner: map,
        source,
        target,
    }))
}

/// With feature-space maps in `model`, the embeddings they predict from camera `c`'s images of
/// `samples` for every other camera, in rig order; `None` without them.
fn warped_side(
    model: &RepresentationModel,
    dataset: &Dataset,
    samples: &[usize],
    c: usize,
    cfg: &SetupConfig,
) -> Result<Option<Vec<Tensor>>> {
    let Some(warp) = model.warp() else {
        return Ok(None);
    };
    // Its targets are then every camera but `c`, in order.
    if warp.from_camera() != c {
        return Err(LearnerError::Config(format!(
            "feature maps out of camera {} for policy data out of camera {c}",
            warp.from_camera()
        )));
    }
    Ok(Some(warp_predictions(
        warp,
        model,
        dataset,
        samples,
        cfg.encode_batch,
    )))
}

/// The rows `setup` adds for every camera but `c` (in rig order), from `z` (`[N, n_cams, D]`,
/// the embeddings of `samples`): the maps' predictions from the center camera's embeddings
/// (`equivariant`, `random-map`, `translation-map`; `align` carries the fitted ones as in
/// [`build_policy_data`]) or the real ones (`all-cameras`); `None` for the setups that add no
/// camera's rows (`center`, `noise-σ`).
pub fn side_embeddings(
    setup: &Setup,
    model: &RepresentationModel,
    dataset: &Dataset,
    (z, samples): (&Tensor, &[usize]),
    c: usize,
    cfg: &SetupConfig,
    align: Option<&EmbeddingMoments>,
) -> Result<Option<Vec<Tensor>>> {
    let n_cams = dataset.spec().n_cams();
    let others: Vec<usize> = (0..n_cams).filter(|&j| j != c).collect();
    let zc = z.select(1, c as i64);
    // `fitted`: a map fitted in the representation's theme, which `align` carries.
    let mapped = |map: &dyn EmbeddingMap, fitted: bool| -> Result<Vec<Tensor>> {
        let aligned = if fitted {
            carried(map, model, align)?
        } else {
            None
        };
        let map: &dyn EmbeddingMap = aligned.as_ref().map_or(map, |a| a);
        let dev = model.device();
        Ok(others
            .iter()
            .map(|&j| tch::no_grad(|| map.map(&zc.to_device(dev), c, j).to_device(Device::Cpu)))
            .collect())
    };
    Ok(Some(match setup {
        Setup::Center | Setup::Noise(_) => return Ok(None),
        Setup::Equivariant => {
            let side = match warped_side(model, dataset, samples, c, cfg)? {
                // Feature maps are applied as fitted; with a subspace their shifts are kept in
                // it like the carried maps'.
                Some(side) => match align.and_then(|a| a.subspace.as_ref()) {
                    Some(basis) => side
                        .iter()
                        .map(|p| crate::model::shift_in_subspace(&zc, p, basis))
                        .collect(),
                    None => side,
                },
                None => mapped(model, true)?,
            };
            with_recorded_cameras(side, (z, &zc), dataset, &others, cfg)?
        }
        Setup::RandomMap => {
            let r = RandomMap::new(
                n_cams,
                model.cfg.embedding(),
                cfg.seed ^ 0x5EED,
                model.device(),
            );
            mapped(&r, false)?
        }
        Setup::TranslationMap => {
            let t = model.translation().ok_or_else(|| {
                LearnerError::Config(
                    "translation-map: the representation's translation map was never fitted \
                     (RepresentationModel::fit_translation, on the representation's own data)"
                        .into(),
                )
            })?;
            mapped(t, true)?
        }
        Setup::AllCameras => others.iter().map(|&j| z.select(1, j as i64)).collect(),
    }))
}

/// `side` (the rows of `others`, in order) with the rows of the cameras named in
/// `cfg.recorded_cameras` replaced by their recorded embeddings from `z` (`[N, n_cams, D]`), or
/// by the part of their shift from the center camera's `zc` that `cfg.recorded_part` asks for.
fn with_recorded_cameras(
    mut side: Vec<Tensor>,
    (z, zc): (&Tensor, &Tensor),
    dataset: &Dataset,
    others: &[usize],
    cfg: &SetupConfig,
) -> Result<Vec<Tensor>> {
    for name in &cfg.recorded_cameras {
        let j = dataset.spec().camera_index(name).ok_or_else(|| {
            LearnerError::Config(format!(
                "augment.recorded_cameras names camera {name:?}, which this data lacks"
            ))
        })?;
        let k = others.iter().position(|&o| o == j).ok_or_else(|| {
            LearnerError::Config(format!(
                "augment.recorded_cameras names {name:?}, the policy's own camera"
            ))
        })?;
        let recorded = z.select(1, j as i64);
        side[k] = match cfg.recorded_part {
            RecordedPart::Whole => recorded,
            part => {
                let (real, predicted) = (&recorded - zc, &side[k] - zc);
                let norm = |t: &Tensor| t.norm_scalaropt_dim(2.0, [1], true).clamp_min(1e-12);
                let (direction, length) = match part {
                    RecordedPart::Length => (&predicted / norm(&predicted), norm(&real)),
                    _ => (&real / norm(&real), norm(&predicted)),
                };
                zc + direction * length
            }
        };
    }
    Ok(side)
}

/// Builds the pairs of `setup` for `indices` (default: all samples of `cache`), which must all be
/// in `cache`. `align`: the center-camera embedding moments of the policy's theme, to carry the
/// representation's fitted maps there ([`AlignedMap`]); `None` applies them as fitted.
pub fn build_policy_data(
    setup: &Setup,
    model: &RepresentationModel,
    dataset: &Dataset,
    cache: &EmbeddingCache,
    indices: Option<&[usize]>,
    cfg: &SetupConfig,
    align: Option<&EmbeddingMoments>,
) -> Result<PolicyData> {
    let n_cams = dataset.spec().n_cams();
    let na = dataset.spec().n_actions as i64;
    let c = dataset
        .spec()
        .camera_index(&cfg.center_camera)
        .ok_or_else(|| {
            LearnerError::NotFound(format!("camera {:?} in the dataset", cfg.center_camera))
        })?;
    let (rows, samples) = cache_rows(cache, indices)?;
    if samples.is_empty() {
        return Err(LearnerError::Config("no samples for policy data".into()));
    }
    let z = cache.z.index_select(0, &Tensor::from_slice(&rows)); // [N, n_cams, D]
    let zc = z.select(1, c as i64);
    let n = samples.len();
    let others: Vec<usize> = (0..n_cams).filter(|&j| j != c).collect();

    let mut zs: Vec<Tensor> = vec![zc.shallow_clone()];
    let mut acts: Vec<Tensor> = vec![actions_tensor(
        corrected_labels(dataset, &samples, c)?,
        n,
        na,
    )];
    let mut src: Vec<usize> = samples.clone();

    if let Setup::Noise(sigma) = setup {
        let labels = actions_tensor(corrected_labels(dataset, &samples, c)?, n, na);
        for z in noisy_copies(*sigma, model, dataset, &samples, c, cfg) {
            zs.push(z);
            acts.push(labels.shallow_clone());
            src.extend_from_slice(&samples);
        }
    }
    if let Some(side) = side_embeddings(setup, model, dataset, (&z, &samples), c, cfg, align)? {
        // `side[k]` holds `others[k]`'s embeddings, labelled with its corrections.
        let center_labels = acts[0].shallow_clone();
        for (p, &j) in side.into_iter().zip(&others) {
            let labels = actions_tensor(corrected_labels(dataset, &samples, j)?, n, na);
            for &a in &cfg.shift_fractions {
                let a = f64::from(a);
                zs.push(&zc + (&p - &zc) * a);
                acts.push(&center_labels * (1.0 - a) + &labels * a);
                src.extend_from_slice(&samples);
            }
            zs.push(p);
            acts.push(labels);
            src.extend_from_slice(&samples);
        }
    }
    Ok(PolicyData {
        z: Tensor::cat(&zs, 0),
        actions: Tensor::cat(&acts, 0).to_kind(Kind::Float),
        sample: src,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixture;

    /// The yardstick averages the center camera's step between consecutive steps of one
    /// episode, and skips a pair with a step missing between them.
    #[test]
    fn the_motion_yardstick_measures_consecutive_steps_only() {
        let dir = tempfile::tempdir().unwrap();
        let ds = fixture::dataset(dir.path(), 6, 1);
        let center: [[f32; 2]; 5] = [[0., 0.], [3., 4.], [6., 8.], [100., 100.], [100., 101.]];
        let mut z = vec![0f32; 5 * 3 * 2];
        for (row, c) in center.iter().enumerate() {
            z[row * 6 + 2..row * 6 + 4].copy_from_slice(c);
        }
        let cache = EmbeddingCache {
            indices: vec![0, 1, 2, 4, 5],
            z: Tensor::from_slice(&z).view([5, 3, 2]),
        };
        let m = motion_yardstick(&cache, &ds, 1).unwrap();
        assert!((m - 11.0 / 3.0).abs() < 1e-5, "{m}");
        // The other cameras did not move.
        assert_eq!(motion_yardstick(&cache, &ds, 0), Some(0.0));
        let alone = EmbeddingCache {
            indices: vec![0, 2, 4],
            z: cache.z.narrow(0, 0, 3),
        };
        assert_eq!(motion_yardstick(&alone, &ds, 1), None);
    }

    #[test]
    fn alignment_names_are_the_config_names() {
        for a in [MapAlignment::None]
            .into_iter()
            .chain(MapAlignment::CARRIED)
        {
            assert_eq!(
                serde_json::to_string(&a).unwrap(),
                format!("\"{}\"", a.as_str())
            );
            assert_eq!(a.transfer_suffix().is_none(), a == MapAlignment::None);
        }
    }

    #[test]
    fn setup_names_roundtrip() {
        for s in Setup::all() {
            assert_eq!(s.to_string().parse::<Setup>().unwrap(), s);
        }
        assert_eq!("noise-0.05".parse::<Setup>().unwrap(), Setup::Noise(0.05));
        assert_eq!(Setup::Noise(0.3).to_string(), "noise-0.3");
        assert!("noise-x".parse::<Setup>().is_err());
        assert!("left".parse::<Setup>().is_err());
        assert_eq!(Setup::all().len(), 10);
        let j = serde_json::to_string(&Setup::AllCameras).unwrap();
        assert_eq!(j, "\"all-cameras\"");
        assert_eq!(
            serde_json::from_str::<Setup>(&j).unwrap(),
            Setup::AllCameras
        );
    }

    /// The fixture's `n`-sample, 3-camera dataset (in the returned directory), a fresh test
    /// representation seeded 0, and every sample's embeddings through it.
    fn encoded_fixture(
        n: usize,
    ) -> (
        tempfile::TempDir,
        Dataset,
        RepresentationModel,
        EmbeddingCache,
    ) {
        tch::set_num_threads(2);
        let dir = tempfile::tempdir().unwrap();
        let ds = fixture::dataset(dir.path(), n, 3);
        tch::manual_seed(0);
        let m = RepresentationModel::new(&fixture::test_model_cfg(), 3, Device::Cpu).unwrap();
        let all: Vec<usize> = (0..n).collect();
        let cache = EmbeddingCache::compute(&m, &ds, &all, 5, true).unwrap();
        (dir, ds, m, cache)
    }

    #[test]
    fn every_setup_builds_with_corrected_labels() {
        let _g = crate::data::fixture::torch_lock();
        let (_dir, ds, mut m, cache) = encoded_fixture(12);
        assert_eq!(cache.z.size(), vec![12, 3, m.cfg.embedding()]);
        let cfg = SetupConfig::default();
        let sub: Vec<usize> = (2..8).collect();
        let build = |s: &Setup, m: &RepresentationModel, align: Option<&EmbeddingMoments>| {
            build_policy_data(s, m, &ds, &cache, Some(&sub), &cfg, align)
        };
        // Without its translation fitted, the representation refuses the translation setup
        // rather than fit one on the policy's data.
        let e = build(&Setup::TranslationMap, &m, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("never fitted"), "{e}");
        // Fitted on other data (samples 8..12 only), its shift is that data's, not the
        // policy rows' own.
        let other = cache.z.narrow(0, 8, 4);
        m.fit_translation(&other, 1);
        let t = build(&Setup::TranslationMap, &m, None).unwrap();
        let shift = (other.select(1, 0) - other.select(1, 1)).mean_dim(0, false, Kind::Float);
        let want = cache.z.get(2).get(1) + &shift;
        assert!(t.z.get(6).allclose(&want, 1e-5, 1e-6, false));
        // Aligned to the moments it was fitted with, the map is unchanged; to another theme's,
        // the fitted maps move and the random map, fitted nowhere, does not.
        let own = EmbeddingMoments::fit(&other.select(1, 1));
        let same = build(&Setup::TranslationMap, &m, Some(&own)).unwrap();
        assert!(same.z.allclose(&t.z, 1e-4, 1e-5, false));
        let elsewhere = EmbeddingMoments {
            mean: &own.mean + 1.0,
            std: &own.std * 2.0,
            covariance: None,
            motion: None,
            subspace: None,
            length: crate::model::ShiftLength::Spread,
        };
        // The learned maps start as the identity, which any alignment leaves as it is: move
        // them off it first.
        tch::no_grad(|| {
            for (name, mut v) in m.vs.variables() {
                if name.starts_with("maps.") {
                    let _ = v.f_add_(&(v.randn_like() * 0.1)).unwrap();
                }
            }
        });
        for s in [Setup::TranslationMap, Setup::Equivariant, Setup::RandomMap] {
            let plain = build(&s, &m, None).unwrap();
            let moved = build(&s, &m, Some(&elsewhere)).unwrap();
            let side = |d: &PolicyData| d.z.narrow(0, 6, 12);
            let changed = !side(&moved).allclose(&side(&plain), 1e-4, 1e-5, false);
            assert_eq!(changed, s != Setup::RandomMap, "{s}");
            // The center rows are the real embeddings either way.
            assert!(
                moved.z.narrow(0, 0, 6).equal(&plain.z.narrow(0, 0, 6)),
                "{s}"
            );
        }
        for s in Setup::all() {
            let d = build(&s, &m, None).unwrap();
            let rows = if s == Setup::Center { 6 } else { 18 };
            assert_eq!(d.len(), rows, "{s}");
            assert_eq!(d.z.size(), vec![rows as i64, m.cfg.embedding()]);
            assert_eq!(d.actions.size(), vec![rows as i64, 1]);
            // Row 0 is the center of sample 2: expert action (+0 correction).
            let a2 = ds.action(2)[0] as f64;
            assert!((d.actions.double_value(&[0, 0]) - a2).abs() < 1e-6);
            if !matches!(s, Setup::Center | Setup::Noise(_)) {
                // Rows 6..12 are camera 0 ("left", correction +0.05 in the fixture's SimInfo).
                assert!(
                    (d.actions.double_value(&[6, 0]) - (a2 + 0.05)).abs() < 1e-6,
                    "{s}"
                );
                assert!(
                    (d.actions.double_value(&[12, 0]) - (a2 - 0.05)).abs() < 1e-6,
                    "{s}"
                );
            }
            if let Setup::Noise(_) = s {
                assert!((d.actions.double_value(&[6, 0]) - a2).abs() < 1e-6);
            }
        }
        // all-cameras uses the real side embeddings.
        let d = build(&Setup::AllCameras, &m, None).unwrap();
        assert!(d.z.get(6).equal(&cache.z.get(2).get(0)));
        // Deterministic noise.
        let n1 = build_policy_data(&Setup::Noise(0.1), &m, &ds, &cache, None, &cfg, None).unwrap();
        let n2 = build_policy_data(&Setup::Noise(0.1), &m, &ds, &cache, None, &cfg, None).unwrap();
        assert!(n1.z.equal(&n2.z));
        assert!(!n1.z.get(12).equal(&n1.z.get(0)));
    }

    /// With shift fractions each other camera's rows come first part of the way there, the
    /// label moved by the same part of the correction; the setups without such rows are as
    /// before.
    #[test]
    fn recorded_cameras_replace_only_their_own_predicted_rows() {
        let _g = crate::data::fixture::torch_lock();
        let (_dir, ds, m, cache) = encoded_fixture(8);
        let plain = SetupConfig::default();
        let cfg = SetupConfig {
            recorded_cameras: vec!["right".into()],
            ..SetupConfig::default()
        };
        let p =
            build_policy_data(&Setup::Equivariant, &m, &ds, &cache, None, &plain, None).unwrap();
        let d = build_policy_data(&Setup::Equivariant, &m, &ds, &cache, None, &cfg, None).unwrap();
        assert_eq!(d.len(), 8 * 3);
        // Center rows, then left (still predicted), then right (recorded).
        let left = d.z.narrow(0, 8, 8);
        assert!(left.allclose(&p.z.narrow(0, 8, 8), 1e-6, 1e-7, false));
        let right = cache.z.select(1, 2);
        assert!(d.z.narrow(0, 16, 8).allclose(&right, 1e-6, 1e-7, false));
        assert!(!p.z.narrow(0, 16, 8).allclose(&right, 1e-6, 1e-7, false));
        assert!(d.actions.allclose(&p.actions, 1e-7, 1e-8, false));
        // The parts, on predictions that move: the predicted direction at the recorded length,
        // and the other way round.
        tch::manual_seed(3);
        let z = Tensor::randn([8, 3, 6], (Kind::Float, Device::Cpu));
        let zc = z.select(1, 1);
        let predicted = Tensor::randn([8, 6], (Kind::Float, Device::Cpu));
        let real = z.select(1, 2) - &zc;
        let norm = |t: &Tensor| t.norm_scalaropt_dim(2.0, [1], false);
        let cos = |a: &Tensor, b: &Tensor| {
            (a * b).sum_dim_intlist([1i64].as_slice(), false, Kind::Float) / (norm(a) * norm(b))
        };
        let part = |p: RecordedPart| {
            let cfg = SetupConfig {
                recorded_cameras: vec!["right".into()],
                recorded_part: p,
                ..SetupConfig::default()
            };
            let side = vec![
                Tensor::zeros([8, 6], (Kind::Float, Device::Cpu)),
                &zc + &predicted,
            ];
            let out = with_recorded_cameras(side, (&z, &zc), &ds, &[0, 2], &cfg).unwrap();
            assert_eq!(
                out[0].abs().sum(Kind::Float).double_value(&[]),
                0.0,
                "left kept"
            );
            &out[1] - &zc
        };
        let ones = Tensor::ones([8], (Kind::Float, Device::Cpu));
        let length = part(RecordedPart::Length);
        assert!(norm(&length).allclose(&norm(&real), 1e-4, 1e-6, false));
        assert!(cos(&length, &predicted).allclose(&ones, 1e-4, 1e-5, false));
        let direction = part(RecordedPart::Direction);
        assert!(cos(&direction, &real).allclose(&ones, 1e-4, 1e-5, false));
        assert!(norm(&direction).allclose(&norm(&predicted), 1e-4, 1e-6, false));
        assert!(part(RecordedPart::Whole).allclose(&real, 1e-6, 1e-7, false));
        for bad in ["top", "center"] {
            let cfg = SetupConfig {
                recorded_cameras: vec![bad.into()],
                ..SetupConfig::default()
            };
            let e = build_policy_data(&Setup::Equivariant, &m, &ds, &cache, None, &cfg, None);
            assert!(e.is_err(), "{bad}");
        }
    }

    #[test]
    fn shift_fractions_add_rows_part_of_the_way() {
        let _g = crate::data::fixture::torch_lock();
        let (_dir, ds, m, cache) = encoded_fixture(8);
        let cfg = SetupConfig {
            shift_fractions: vec![0.25, 0.5],
            ..SetupConfig::default()
        };
        let d = build_policy_data(&Setup::AllCameras, &m, &ds, &cache, None, &cfg, None).unwrap();
        // 8 center rows, then per other camera (left, right) 8 rows at ¼, ½ and the whole way.
        assert_eq!(d.len(), 8 * 7);
        let (zc, zl) = (cache.z.get(3).get(1), cache.z.get(3).get(0));
        let a3 = ds.action(3)[0] as f64;
        for (block, part) in [(1i64, 0.25f64), (2, 0.5), (3, 1.0)] {
            let row = block * 8 + 3;
            let want = &zc + (&zl - &zc) * part;
            assert!(d.z.get(row).allclose(&want, 1e-5, 1e-6, false), "{part}");
            // The fixture's left camera is corrected by +0.05.
            let got = d.actions.double_value(&[row, 0]);
            assert!((got - (a3 + 0.05 * part)).abs() < 1e-6, "{part}: {got}");
        }
        // The right camera's rows follow, corrected by −0.05.
        let got = d.actions.double_value(&[4 * 8 + 3, 0]);
        assert!((got - (a3 - 0.05 * 0.25)).abs() < 1e-6, "{got}");
        assert_eq!(d.sample[4 * 8 + 3], 3);
        let c = build_policy_data(&Setup::Center, &m, &ds, &cache, None, &cfg, None).unwrap();
        assert_eq!(c.len(), 8);
    }
}
