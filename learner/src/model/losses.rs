//! Representation-learning losses (paper eqs. 2–5, DESIGN §1.2) and the policy loss (eq. 6).
//!
//! Every ‖·‖² of the paper is implemented as a **per-element mean** squared error (the mean over
//! the batch and over all elements of one image or embedding), and the sums over cameras `i` and
//! ordered camera pairs `(i, j)`, `i ≠ j`, are kept as sums:
//!
//! - `L_rc    = Σ_i        mean((I_i − p(z(I_i)))²)`
//! - `L_eq    = Σ_i Σ_{j≠i} mean((z(I_j) − M_{i→j}(z(I_i)))²)`
//! - `L_eq-rc = Σ_i Σ_{j≠i} mean((I_j − p(M_{i→j}(z(I_i))))²)`
//! - `L = λ1·L_rc + λ2·L_eq + λ3·L_eq-rc`, λ = (1, 10, 1) by default.
//!
//! Per-element means keep the three terms on comparable scales regardless of image size and D,
//! which is what the paper's choice of λ assumes. In `L_eq` the target `z(I_j)` is not detached:
//! θ receives gradient through both sides, as in the paper's joint optimisation of θ and M.

use crate::model::{EmbeddingMap, RepresentationModel};
use serde::{Deserialize, Serialize};
use tch::{Kind, Reduction, Tensor};

/// The weights λ1..λ3 of the combined loss.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LossWeights {
    /// λ1, reconstruction.
    pub rc: f64,
    /// λ2, equivariance in embedding space.
    pub eq: f64,
    /// λ3, reconstruction through the maps.
    pub eq_rc: f64,
    /// How each pair's L_eq term is scaled (see [`EqForm`]).
    pub eq_form: EqForm,
    /// L_eq-rc on this many ordered camera pairs per batch, drawn anew for each batch
    /// ([`representation_losses_drawn`]) and their sum scaled by (all pairs / drawn), an
    /// unbiased estimate of the paper's sum over every pair. Not in the paper (`None`, the
    /// default: every pair): each pair costs a decoder pass, and with five cameras the twenty
    /// pairs' decodes are most of the training's time.
    pub eq_rc_pairs: Option<usize>,
    /// λ2 rises linearly from 0 to its value over this many epochs of training (default 0:
    /// from the start, the paper's). Not in the paper: in flight L_eq took 65–100 % of the
    /// encoder's gradient for the first four epochs while the reconstruction stayed at the mean
    /// image's error. Over 5 epochs (2026-12-24, README) that plateau is gone, but the decoder
    /// ends at 0.60 of the images' spread against 0.62 in the city and 0.47 against 0.46 on
    /// rural roads: off in every preset.
    pub eq_warmup_epochs: f64,
}

/// The form of L_eq's per-pair term.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum EqForm {
    /// The paper's: the per-element mean squared error of the embeddings.
    Paper,
    /// That error divided by the target embeddings' spread over the batch (1 = no better than
    /// predicting the batch mean), so that shrinking every embedding gains nothing. Making the
    /// cameras' embeddings alike still pays: in flight it took the viewpoint out of the
    /// embedding (lateral-offset probe R² 0.41 → 0.07).
    Spread,
    /// That error divided by the mean squared difference between the two cameras' embeddings
    /// over the batch: the share of the cross-camera shift the map fails to predict (1 = the
    /// identity map). Making the cameras' embeddings equal, which the other forms reward,
    /// gains nothing here; the default.
    #[default]
    Shift,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            rc: 1.0,
            eq: 10.0,
            eq_rc: 1.0,
            eq_form: EqForm::default(),
            eq_rc_pairs: None,
            eq_warmup_epochs: 0.0,
        }
    }
}

impl LossWeights {
    /// The weights after `epochs_done` epochs of training: λ2 on its warm-up ramp.
    pub fn at_epoch(&self, epochs_done: f64) -> Self {
        let ramp = if self.eq_warmup_epochs > 0.0 {
            (epochs_done / self.eq_warmup_epochs).min(1.0)
        } else {
            1.0
        };
        Self {
            eq: self.eq * ramp,
            ..*self
        }
    }
}

/// The loss terms of one batch (scalar tensors, graph attached).
#[derive(Debug)]
pub struct LossTerms {
    pub rc: Tensor,
    pub eq: Tensor,
    pub eq_rc: Tensor,
    /// λ1·rc + λ2·eq + λ3·eq_rc.
    pub total: Tensor,
}

impl LossTerms {
    /// Plain numbers for logging.
    pub fn values(&self) -> LossValues {
        LossValues {
            rc: self.rc.double_value(&[]),
            eq: self.eq.double_value(&[]),
            eq_rc: self.eq_rc.double_value(&[]),
            total: self.total.double_value(&[]),
        }
    }
}

/// Loss terms as numbers (per batch, or averaged over an epoch).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Default)]
pub struct LossValues {
    pub rc: f64,
    pub eq: f64,
    pub eq_rc: f64,
    pub total: f64,
}

impl LossValues {
    pub(crate) fn add_scaled(&mut self, o: &LossValues, s: f64) {
        self.rc += o.rc * s;
        self.eq += o.eq * s;
        self.eq_rc += o.eq_rc * s;
        self.total += o.total * s;
    }
}

impl std::fmt::Display for LossValues {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "total {:.5} (rc {:.5}, eq {:.5}, eq-rc {:.5})",
            self.total, self.rc, self.eq, self.eq_rc
        )
    }
}

/// Which terms to compute (all by default); a term that is off is a zero constant, and its
/// weight is irrelevant.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Terms {
    pub rc: bool,
    pub eq: bool,
    pub eq_rc: bool,
}

impl Terms {
    pub const ALL: Terms = Terms {
        rc: true,
        eq: true,
        eq_rc: true,
    };
}

/// Computes the three terms and the weighted total on a batch `images: [B, n_cams, 3, H, W]`
/// of floats in `[0, 1]` (on the model's device).
pub fn representation_losses(
    model: &RepresentationModel,
    images: &Tensor,
    w: &LossWeights,
) -> LossTerms {
    representation_losses_terms(model, (images, images), w, Terms::ALL, None)
}

/// [`representation_losses`] with L_eq-rc on `w.eq_rc_pairs` ordered pairs drawn by `draw` (a
/// seed: the same draw gives the same pairs), or on every pair when that is unset or not
/// fewer than all of them. `(inputs, targets)`: the images encoded and those the decoder must
/// draw (the same tensor but where a training re-colours the inputs alone).
pub fn representation_losses_drawn(
    model: &RepresentationModel,
    images: (&Tensor, &Tensor),
    w: &LossWeights,
    draw: u64,
) -> LossTerms {
    let all = model.pairs().len();
    match w.eq_rc_pairs.filter(|&k| k < all) {
        Some(k) => {
            use rand::seq::SliceRandom;
            use rand::SeedableRng;
            let mut order: Vec<usize> = (0..all).collect();
            order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(draw));
            order.truncate(k.max(1));
            representation_losses_terms(model, images, w, Terms::ALL, Some(&order))
        }
        None => representation_losses_terms(model, images, w, Terms::ALL, None),
    }
}

/// `eq_rc_subset`: L_eq-rc on these indices of `model.pairs()` only, scaled up to all pairs.
/// `(images, targets)`: what is encoded, and what the decoder's outputs are compared with.
pub(crate) fn representation_losses_terms(
    model: &RepresentationModel,
    (images, target_images): (&Tensor, &Tensor),
    w: &LossWeights,
    terms: Terms,
    eq_rc_subset: Option<&[usize]>,
) -> LossTerms {
    let s = images.size();
    let (b, n) = (s[0], s[1]);
    let flat = images.view([b * n, s[2], s[3], s[4]]);
    let z = model.encode(&flat); // [B*n, D]
    let d = z.size()[1];
    let zc = z.view([b, n, d]);
    let zero = || Tensor::zeros([], (Kind::Float, images.device()));

    // Σ_i mean_i: per-camera means over batch and pixels, then summed over cameras.
    let rc = if terms.rc {
        let rec = model.decoder.forward(&z);
        (rec - target_images.view([b * n, s[2], s[3], s[4]]))
            .square()
            .view([b, n, -1])
            .mean_dim([0i64, 2].as_slice(), false, Kind::Float)
            .sum(Kind::Float)
    } else {
        zero()
    };

    let pairs = model.pairs();
    let (mut eq, mut eq_rc) = (zero(), zero());
    if terms.eq || terms.eq_rc {
        let mapped: Vec<Tensor> = pairs
            .iter()
            .map(|&(i, j)| {
                let m = model
                    .learned_map(i, j)
                    .expect("pairs() yields i != j in range");
                m.forward(&zc.select(1, i as i64))
            })
            .collect();
        if terms.eq {
            // Scale-free: the per-element MSE relative to the spread of the target embeddings
            // over the batch. Without it L_eq, weighted ×10, is minimised by shrinking or
            // collapsing every embedding towards one point, which L_rc alone does not prevent
            // (the decoder rescales); with it, shrinking gains nothing and collapsing costs, and
            // 1.0 means "no better than predicting the batch mean", so the terms have about the
            // same scale as the paper asks. One spread per camera serves every pair into it.
            let spreads: Vec<Tensor> = (0..n)
                .filter(|_| w.eq_form == EqForm::Spread)
                .map(|j| {
                    let target = zc.select(1, j);
                    (&target - target.mean_dim(0, true, Kind::Float))
                        .square()
                        .mean(Kind::Float)
                        .clamp_min(1e-6)
                })
                .collect();
            let per_pair: Vec<Tensor> = pairs
                .iter()
                .zip(&mapped)
                .map(|(&(i, j), zp)| {
                    let target = zc.select(1, j as i64);
                    let mse = zp.mse_loss(&target, Reduction::Mean);
                    match w.eq_form {
                        EqForm::Spread => mse / &spreads[j],
                        EqForm::Shift => {
                            let shift = (&target - zc.select(1, i as i64))
                                .square()
                                .mean(Kind::Float)
                                .clamp_min(1e-6);
                            mse / shift
                        }
                        EqForm::Paper => mse,
                    }
                })
                .collect();
            eq = Tensor::stack(&per_pair, 0).sum(Kind::Float);
        }
        if terms.eq_rc {
            let chosen: Vec<usize> = match eq_rc_subset {
                Some(k) => k.to_vec(),
                None => (0..pairs.len()).collect(),
            };
            // Decode the chosen mapped embeddings in one call: [P*B, D] → [P, B, 3, H, W].
            let p = chosen.len() as i64;
            let inputs: Vec<&Tensor> = chosen.iter().map(|&k| &mapped[k]).collect();
            let dec = model
                .decoder
                .forward(&Tensor::cat(&inputs, 0))
                .view([p, b, s[2], s[3], s[4]]);
            let js: Vec<i64> = chosen.iter().map(|&k| pairs[k].1 as i64).collect();
            let idx = Tensor::from_slice(&js).to_device(images.device());
            let targets = target_images.index_select(1, &idx).transpose(0, 1); // [P, B, 3, H, W]
            let drawn = (dec - targets)
                .square()
                .view([p, -1])
                .mean_dim(1, false, Kind::Float)
                .sum(Kind::Float);
            eq_rc = drawn * (pairs.len() as f64 / chosen.len().max(1) as f64);
        }
    }
    let total = &rc * w.rc + &eq * w.eq + &eq_rc * w.eq_rc;
    LossTerms {
        rc,
        eq,
        eq_rc,
        total,
    }
}

/// L_rc alone on `images: [B, n, 3, H, W]`, whatever cameras they are (no map is involved).
pub fn reconstruction_loss(model: &RepresentationModel, images: &Tensor) -> Tensor {
    let only_rc = Terms {
        rc: true,
        eq: false,
        eq_rc: false,
    };
    representation_losses_terms(
        model,
        (images, images),
        &LossWeights::default(),
        only_rc,
        None,
    )
    .rc
}

/// Policy loss `mean((a − π(Z))²)` (per-element mean of eq. 6).
pub fn policy_loss(pred: &Tensor, actions: &Tensor) -> Tensor {
    pred.mse_loss(actions, Reduction::Mean)
}

/// How well the maps out of camera `from` predict the *change* of view, which is what the
/// augmented policy data rests on (L_eq mixes it with the scene content all cameras share).
/// Per target camera `j ≠ from`, over a batch of samples:
/// - `cos`: mean cosine between the predicted shift M(Z_from) − Z_from and the real shift
///   Z_j − Z_from (1: the map moves the embedding the way the camera does; 0 for an identity map);
/// - `ratio`: ‖M(Z_from) − Z_j‖² / ‖Z_from − Z_j‖², below 1 when the map beats "no change";
/// - `length`: mean ‖M(Z_from) − Z_from‖ / mean ‖Z_j − Z_from‖, how long the predicted shifts
///   are against the real ones (1: as long).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShiftAgreement {
    pub to: usize,
    pub cos: f64,
    pub ratio: f64,
    pub length: f64,
}

/// [`ShiftAgreement`] of `map` out of `from` (learned, translation, ...), on embeddings `z: [B, n, D]` of every camera
/// (on the model's device).
pub fn shift_agreement(map: &dyn EmbeddingMap, z: &Tensor, from: usize) -> Vec<ShiftAgreement> {
    let zf = z.select(1, from as i64);
    predicted_shift_agreement(z, from, |j| map.map(&zf, from, j))
}

/// [`ShiftAgreement`] of the predictions `predict(j)` (`[B, D]`) of every camera `j ≠ from`'s
/// embeddings in `z: [B, n, D]`, whatever made them.
pub fn predicted_shift_agreement(
    z: &Tensor,
    from: usize,
    predict: impl Fn(usize) -> Tensor,
) -> Vec<ShiftAgreement> {
    tch::no_grad(|| {
        let n = z.size()[1] as usize;
        let zf = z.select(1, from as i64);
        (0..n)
            .filter(|&j| j != from)
            .map(|j| {
                let zj = z.select(1, j as i64);
                let zp = predict(j).to_device(zf.device());
                let (pred, real) = (&zp - &zf, &zj - &zf);
                let pred_norm = pred.norm_scalaropt_dim(2, [1i64].as_slice(), false);
                let real_norm = real.norm_scalaropt_dim(2, [1i64].as_slice(), false);
                let length = pred_norm.mean(Kind::Float).double_value(&[])
                    / real_norm.mean(Kind::Float).double_value(&[]).max(1e-12);
                let norms = pred_norm * real_norm;
                let dots = (&pred * &real).sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
                // An unmoved prediction has no direction: it counts as 0, not as NaN.
                let cos = dots / norms.clamp_min(1e-12);
                let ratio = (&zp - &zj).square().sum(Kind::Float)
                    / real.square().sum(Kind::Float).clamp_min(1e-12);
                ShiftAgreement {
                    to: j,
                    cos: cos.mean(Kind::Float).double_value(&[]),
                    ratio: ratio.double_value(&[]),
                    length,
                }
            })
            .collect()
    })
}

/// The decoder's error on real images `images: [B, 3, H, W]` relative to their spread over
/// the batch: `‖I − p(z(I))‖² / ‖I − mean(I)‖²` (1: no better than decoding the mean image).
pub fn reconstruction_ratio(model: &RepresentationModel, images: &Tensor) -> f64 {
    let rec = tch::no_grad(|| model.decoder.forward(&model.encode(images)));
    error_ratio(&rec, images)
}

/// `‖target − pred‖² / ‖target − mean(target)‖²`, the mean over the batch (dim 0): the
/// ratio of [`reconstruction_ratio`] for any prediction of images.
pub fn error_ratio(pred: &Tensor, target: &Tensor) -> f64 {
    tch::no_grad(|| {
        let (err, spread) = error_sums(pred, target);
        (err / spread.clamp_min(1e-12)).double_value(&[])
    })
}

/// The two sums of [`error_ratio`], for ratios pooled over several batches.
pub fn error_and_spread(pred: &Tensor, target: &Tensor) -> (f64, f64) {
    tch::no_grad(|| {
        let (err, spread) = error_sums(pred, target);
        (err.double_value(&[]), spread.double_value(&[]))
    })
}

fn error_sums(pred: &Tensor, target: &Tensor) -> (Tensor, Tensor) {
    let err = (pred - target).square().sum(Kind::Float);
    let spread = (target - target.mean_dim(0, true, Kind::Float))
        .square()
        .sum(Kind::Float);
    (err, spread)
}

/// The decoder's error of [`reconstruction_ratio`] split by scale: each image (and its
/// reconstruction) is the sum of its `block × block` block means (the coarse part, what a
/// picture `block` times smaller shows) and what is left within the blocks (the fine part:
/// edges, window grids, lane marks). The block-mean projection is orthogonal, so both the
/// spread and the error split exactly into the two parts, and the total ratio is
/// `coarse_share · coarse_ratio + (1 − coarse_share) · fine_ratio`: it shows which scale the
/// decoder misses and how low the total can go while the fine part stays undrawn.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct ScaleSplit {
    /// Side of the blocks in pixels (edge blocks are cut to the image).
    pub block: i64,
    /// The coarse part's share of the images' spread.
    pub coarse_share: f64,
    /// Error / spread of the coarse part.
    pub coarse_ratio: f64,
    /// Error / spread of the fine part.
    pub fine_ratio: f64,
}

impl ScaleSplit {
    /// The total error / spread the two parts add up to.
    pub fn total(&self) -> f64 {
        self.coarse_share * self.coarse_ratio + (1.0 - self.coarse_share) * self.fine_ratio
    }
}

/// `x: [B, C, H, W]` → its block means, spread back over each block.
fn block_means(x: &Tensor, block: i64) -> Tensor {
    let s = x.size();
    let (h, w) = (s[2], s[3]);
    x.avg_pool2d(
        [block, block],
        [block, block],
        [0, 0],
        true,
        false,
        None::<i64>,
    )
    .repeat_interleave_self_int(block, 2, None::<i64>)
    .repeat_interleave_self_int(block, 3, None::<i64>)
    .narrow(2, 0, h)
    .narrow(3, 0, w)
}

/// [`ScaleSplit`] of the error of `reconstruction` on real images `images: [B, 3, H, W]`.
pub fn scale_split(images: &Tensor, reconstruction: &Tensor, block: i64) -> ScaleSplit {
    tch::no_grad(|| {
        let err = reconstruction - images;
        let dev = images - images.mean_dim(0, true, Kind::Float);
        let sq = |t: &Tensor| t.square().sum(Kind::Double).double_value(&[]);
        let (err_c, dev_c) = (block_means(&err, block), block_means(&dev, block));
        let (ec, ef) = (sq(&err_c), sq(&(&err - &err_c)));
        let (sc, sf) = (sq(&dev_c), sq(&(&dev - &dev_c)));
        let ratio = |e: f64, s: f64| e / s.max(1e-12);
        ScaleSplit {
            block,
            coarse_share: ratio(sc, sc + sf),
            coarse_ratio: ratio(ec, sc),
            fine_ratio: ratio(ef, sf),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{ModelConfig, PolicyNet};
    use tch::{nn, Device};

    fn small_cfg() -> ModelConfig {
        ModelConfig {
            embedding_dim: Some(16),
            map_hidden: Some(16),
            ..ModelConfig::quick()
        }
    }

    fn batch(m: &RepresentationModel, b: i64) -> Tensor {
        Tensor::rand(
            [b, m.n_cams as i64, 3, m.cfg.height(), m.cfg.width()],
            (Kind::Float, Device::Cpu),
        )
    }

    #[test]
    fn the_eq_weight_rises_over_its_warm_up_and_stays() {
        let w = LossWeights {
            eq: 0.1,
            eq_warmup_epochs: 4.0,
            ..LossWeights::default()
        };
        assert_eq!(w.at_epoch(0.0).eq, 0.0);
        assert!((w.at_epoch(1.0).eq - 0.025).abs() < 1e-12);
        assert_eq!(w.at_epoch(4.0).eq, 0.1);
        assert_eq!(w.at_epoch(20.0).eq, 0.1);
        assert_eq!(w.at_epoch(1.0).rc, w.rc);
        assert_eq!(LossWeights::default().at_epoch(0.0), LossWeights::default());
    }

    /// The decoder is compared with the targets, the encoder sees the inputs: L_rc by hand,
    /// and L_eq (embeddings only) the same whatever the targets.
    #[test]
    fn decoded_images_are_compared_with_the_targets() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(6);
        let m = RepresentationModel::new(&small_cfg(), 3, Device::Cpu).unwrap();
        generic_maps(&m);
        let (x, y) = (batch(&m, 3), batch(&m, 3));
        let w = LossWeights::default();
        let t = tch::no_grad(|| representation_losses_drawn(&m, (&x, &y), &w, 1));
        let same = tch::no_grad(|| representation_losses_drawn(&m, (&x, &x), &w, 1));
        let s = x.size();
        let flat = |t: &Tensor| t.view([s[0] * s[1], s[2], s[3], s[4]]);
        let rec = tch::no_grad(|| m.decoder.forward(&m.encode(&flat(&x))));
        // Σ over cameras of each camera's mean: the mean over everything times the cameras.
        let by_hand = (rec - flat(&y))
            .square()
            .mean(Kind::Float)
            .double_value(&[])
            * s[1] as f64;
        let rc = t.rc.double_value(&[]);
        assert!((rc - by_hand).abs() < 1e-5 * by_hand, "{rc} vs {by_hand}");
        assert_eq!(t.eq.double_value(&[]), same.eq.double_value(&[]));
        assert_ne!(t.eq_rc.double_value(&[]), same.eq_rc.double_value(&[]));
    }

    /// Names of variables whose gradient is defined and non-zero after `loss.backward()`.
    fn reached(vs: &nn::VarStore, loss: &Tensor) -> Vec<String> {
        for t in vs.trainable_variables() {
            let mut t = t;
            t.zero_grad();
        }
        loss.backward();
        let mut out: Vec<String> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| {
                let g = t.grad();
                g.defined() && g.abs().sum(Kind::Double).double_value(&[]) > 0.0
            })
            .map(|(n, _)| n)
            .collect();
        out.sort();
        out
    }

    /// Drawn pairs leave L_rc and L_eq alone, give every pair's L_eq-rc when they are all
    /// drawn, and on average (one pair per batch) the sum over every pair.
    #[test]
    fn drawn_eq_rc_pairs_estimate_the_sum_over_every_pair() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(9);
        let m = RepresentationModel::new(&small_cfg(), 3, Device::Cpu).unwrap();
        let x = batch(&m, 4);
        let value = |k: Option<usize>, draw: u64| {
            let w = LossWeights {
                eq_rc_pairs: k,
                ..LossWeights::default()
            };
            let t = tch::no_grad(|| representation_losses_drawn(&m, (&x, &x), &w, draw));
            [t.rc, t.eq, t.eq_rc].map(|v| v.double_value(&[]))
        };
        let full = value(None, 0);
        assert_eq!(value(Some(6), 1), full);
        assert_eq!(value(Some(9), 2), full);
        assert_eq!(value(Some(2), 7), value(Some(2), 7));
        let draws: Vec<[f64; 3]> = (0..240).map(|d| value(Some(1), d)).collect();
        for d in &draws {
            assert_eq!(d[..2], full[..2]);
        }
        let mean = draws.iter().map(|d| d[2]).sum::<f64>() / draws.len() as f64;
        assert!((mean / full[2] - 1.0).abs() < 0.05, "{mean} vs {}", full[2]);
        assert!(draws.iter().any(|d| (d[2] - draws[0][2]).abs() > 1e-9));
    }

    #[test]
    fn shift_agreement_of_identity_and_perfect_maps() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(3);
        // Residual maps start as the identity: no shift predicted, error = the real shift.
        let m = RepresentationModel::new(&small_cfg(), 3, Device::Cpu).unwrap();
        let x = batch(&m, 4);
        let agreement = |x: &Tensor| {
            let s = x.size();
            let z = tch::no_grad(|| m.encode(&x.view([s[0] * s[1], s[2], s[3], s[4]])));
            shift_agreement(&m, &z.view([s[0], s[1], -1]), 1)
        };
        let a = agreement(&x);
        assert_eq!(a.iter().map(|s| s.to).collect::<Vec<_>>(), [0, 2]);
        for s in &a {
            assert_eq!(s.cos, 0.0);
            assert!((s.ratio - 1.0).abs() < 1e-5, "{s:?}");
        }
        // The same images in every camera: no real shift either, so any map scores 0/NaN-free.
        let same = x.select(1, 0).unsqueeze(1).repeat([1, 3, 1, 1, 1]);
        for s in agreement(&same) {
            assert!(s.cos.is_finite() && s.ratio.is_finite(), "{s:?}");
        }
    }

    #[test]
    fn the_shift_form_rewards_no_collapse_of_the_cameras() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(5);
        let m = RepresentationModel::new(&small_cfg(), 3, Device::Cpu).unwrap();
        let x = batch(&m, 4);
        let w = LossWeights {
            eq_form: EqForm::Shift,
            ..Default::default()
        };
        // Identity maps (their initialisation) leave each pair's whole shift unexplained: 1
        // per pair, whatever the encoder does, so the encoder gains nothing by making the
        // cameras' embeddings alike.
        let pairs = m.pairs().len() as f64;
        let eq = representation_losses(&m, &x, &w).eq.double_value(&[]);
        assert!((eq - pairs).abs() < 1e-4 * pairs, "{eq} for {pairs} pairs");
        let t = representation_losses(&m, &x, &w);
        t.eq.backward();
        let encoder_grad: f64 = m
            .encoder
            .parameters()
            .iter()
            .filter(|p| p.grad().defined())
            .map(|p| p.grad().square().sum(Kind::Double).double_value(&[]))
            .sum();
        assert!(encoder_grad < 1e-12, "{encoder_grad}");
    }

    #[test]
    fn scale_split_adds_up_to_the_ratio_and_is_an_orthogonal_projection() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(4);
        let m = RepresentationModel::new(&small_cfg(), 3, Device::Cpu).unwrap();
        // 30 × 95: edge blocks cut to the image.
        let x = Tensor::rand([6, 3, 30, 95], (Kind::Float, Device::Cpu));
        let cfg = ModelConfig {
            image_height: Some(30),
            image_width: Some(95),
            ..small_cfg()
        };
        let m30 = RepresentationModel::new(&cfg, 3, Device::Cpu).unwrap();
        let rec = tch::no_grad(|| m30.decoder.forward(&m30.encode(&x)));
        let split = scale_split(&x, &rec, 4);
        let total = reconstruction_ratio(&m30, &x);
        assert!(
            (split.total() - total).abs() < 1e-5 * total,
            "{split:?} vs {total}"
        );
        // Images constant on 4 × 4 blocks have no fine part.
        let coarse = block_means(&batch(&m, 4).select(1, 0), 4);
        let rec = tch::no_grad(|| m.decoder.forward(&m.encode(&coarse)));
        let split = scale_split(&coarse, &rec, 4);
        assert!((split.coarse_share - 1.0).abs() < 1e-9, "{split:?}");
        // Block means of block means are themselves, and the projection is orthogonal.
        let y = Tensor::rand([2, 3, 10, 13], (Kind::Float, Device::Cpu));
        let p = block_means(&y, 4);
        assert!(f64::try_from((&block_means(&p, 4) - &p).abs().max()).unwrap() < 1e-6);
        let dot = f64::try_from((&p * (&y - &p)).sum(Kind::Double)).unwrap();
        assert!(dot.abs() < 1e-5, "{dot}");
    }

    #[test]
    fn reconstruction_ratio_by_hand() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(4);
        let m = RepresentationModel::new(&small_cfg(), 3, Device::Cpu).unwrap();
        let x = batch(&m, 5).select(1, 0);
        let rec = tch::no_grad(|| m.decoder.forward(&m.encode(&x)));
        let mut err = 0.0;
        let mut spread = 0.0;
        let mean = x.mean_dim(0, true, Kind::Float);
        for b in 0..5 {
            err += (rec.get(b) - x.get(b))
                .square()
                .sum(Kind::Double)
                .double_value(&[]);
            spread += (x.get(b) - mean.get(0))
                .square()
                .sum(Kind::Double)
                .double_value(&[]);
        }
        let r = reconstruction_ratio(&m, &x);
        assert!(
            (r - err / spread).abs() < 1e-4 * r,
            "{r} vs {}",
            err / spread
        );
        // One image repeated has no spread: the ratio stays finite.
        let same = x.get(0).unsqueeze(0).repeat([3, 1, 1, 1]);
        assert!(reconstruction_ratio(&m, &same).is_finite());
    }

    /// Random output layers for the residual maps, as after some training.
    fn generic_maps(m: &RepresentationModel) {
        tch::no_grad(|| {
            for (name, mut t) in m.vs.variables() {
                if name.contains(".l2.") {
                    let r = t.randn_like() * 0.1;
                    t.copy_(&r);
                }
            }
        });
    }

    #[test]
    fn terms_match_hand_computation() {
        let _g = crate::data::fixture::torch_lock();
        tch::set_num_threads(2);
        tch::manual_seed(1);
        let m = RepresentationModel::new(&small_cfg(), 3, Device::Cpu).unwrap();
        // Generic map weights, so that no form's terms are trivially 1 (identity maps).
        generic_maps(&m);
        let x = batch(&m, 2);
        for form in [EqForm::Paper, EqForm::Spread, EqForm::Shift] {
            let w = LossWeights {
                eq_form: form,
                ..Default::default()
            };
            let t = representation_losses(&m, &x, &w);
            // Every term by hand, camera by camera.
            let mut rc = 0.0;
            let mut eq = 0.0;
            let mut eq_rc = 0.0;
            for i in 0..3 {
                let xi = x.select(1, i);
                let zi = m.encode(&xi);
                rc += (m.decoder.forward(&zi) - &xi)
                    .square()
                    .mean(Kind::Float)
                    .double_value(&[]);
                for j in 0..3 {
                    if i == j {
                        continue;
                    }
                    let xj = x.select(1, j);
                    let zj = m.encode(&xj);
                    let zp = m.learned_map(i as usize, j as usize).unwrap().forward(&zi);
                    let mean_sq = |t: Tensor| t.square().mean(Kind::Float).double_value(&[]);
                    let divisor = match form {
                        EqForm::Paper => 1.0,
                        EqForm::Spread => {
                            mean_sq(&zj - zj.mean_dim(0, true, Kind::Float)).max(1e-6)
                        }
                        EqForm::Shift => mean_sq(&zj - &zi).max(1e-6),
                    };
                    eq += mean_sq(&zj - &zp) / divisor;
                    eq_rc += mean_sq(m.decoder.forward(&zp) - &xj);
                }
            }
            let v = t.values();
            assert!((v.rc - rc).abs() < 1e-5 * rc.max(1.0), "{} vs {rc}", v.rc);
            assert!(
                (v.eq - eq).abs() < 1e-4 * eq.max(1.0),
                "{form:?}: {} vs {eq}",
                v.eq
            );
            assert!((v.eq_rc - eq_rc).abs() < 1e-5 * eq_rc.max(1.0));
            assert!((v.total - (rc + 10.0 * eq + eq_rc)).abs() < 1e-4 * v.total.max(1.0));
        }
    }

    #[test]
    fn gradients_reach_exactly_the_right_parameters() {
        let _g = crate::data::fixture::torch_lock();
        tch::set_num_threads(2);
        tch::manual_seed(2);
        let m = RepresentationModel::new(&small_cfg(), 3, Device::Cpu).unwrap();
        // Residual maps start as the identity (zero output layer), which blocks gradient to
        // their first layer; give them generic weights, as after some training.
        generic_maps(&m);
        let x = batch(&m, 2);
        let w = LossWeights::default();
        let all: Vec<String> = {
            let mut v: Vec<String> = m.vs.variables().into_keys().collect();
            v.sort();
            v
        };
        let only = |prefix: &[&str]| -> Vec<String> {
            all.iter()
                .filter(|n| prefix.iter().any(|p| n.starts_with(p)))
                .cloned()
                .collect()
        };
        let t = |terms| representation_losses_terms(&m, (&x, &x), &w, terms, None).total;
        let rc = t(Terms {
            rc: true,
            eq: false,
            eq_rc: false,
        });
        assert_eq!(reached(&m.vs, &rc), only(&["encoder.", "decoder."]));
        let eq = t(Terms {
            rc: false,
            eq: true,
            eq_rc: false,
        });
        assert_eq!(reached(&m.vs, &eq), only(&["encoder.", "maps."]));
        let eq_rc = t(Terms {
            rc: false,
            eq: false,
            eq_rc: true,
        });
        assert_eq!(reached(&m.vs, &eq_rc), all);
        let total = representation_losses(&m, &x, &w).total;
        assert_eq!(reached(&m.vs, &total), all);

        // Policy loss on frozen-encoder embeddings reaches only the policy.
        let pvs = nn::VarStore::new(Device::Cpu);
        let pol = PolicyNet::new(&pvs.root(), 16, &[100, 50, 10], 2);
        let z = tch::no_grad(|| m.encode(&x.select(1, 1)));
        let a = Tensor::rand([2, 2], (Kind::Float, Device::Cpu));
        for v in m.vs.trainable_variables() {
            let mut v = v;
            v.zero_grad();
        }
        let pl = policy_loss(&pol.forward(&z), &a);
        let names = reached(&pvs, &pl);
        // Every weight of the head, and not its fixed input centring and action scaling.
        assert_eq!(names.len(), pvs.trainable_variables().len());
        assert_eq!(pvs.variables().len(), pvs.trainable_variables().len() + 3);
        for (_, t) in m.vs.variables() {
            let g = t.grad();
            assert!(!g.defined() || g.abs().sum(Kind::Double).double_value(&[]) == 0.0);
        }
    }
}
