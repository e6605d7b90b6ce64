//! Does the representation learn, and what does it keep? Measurements taken around
//! representation training, logged, written next to the model and shown in the report:
//!
//! - each weighted loss term's share of the gradient on the encoder (which term drives it);
//! - a linear viewpoint probe: how well each camera's lateral (and vertical) offset in the rig,
//!   and the signed cross-track error, can be read from embeddings of held-out episodes. An
//!   encoder that maps every camera to the same embedding satisfies L_eq with identity maps and
//!   destroys exactly what the augmented policies need; the probe makes that collapse visible;
//! - the decoder's error on held-out images against their spread (1: no better than the mean);
//! - the jointly trained maps against the translation map on held-out embeddings.

use crate::data::dataset::Dataset;
use crate::error::{LearnerError, Result};
use crate::model::losses::{self, LossWeights};
use crate::model::{EmbeddingMap, RepresentationModel, TranslationMap};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// Each weighted term's gradient norm on the encoder's parameters, and its share of their sum.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Default)]
pub struct GradientShares {
    /// ‖∇_θ λ1·L_rc‖, ‖∇_θ λ2·L_eq‖, ‖∇_θ λ3·L_eq-rc‖.
    pub norms: [f64; 3],
}

impl GradientShares {
    /// Shares of the three norms (0 when every norm is 0).
    pub fn shares(&self) -> [f64; 3] {
        let s: f64 = self.norms.iter().sum();
        if s > 0.0 {
            self.norms.map(|n| n / s)
        } else {
            [0.0; 3]
        }
    }
}

impl std::fmt::Display for GradientShares {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [a, b, c] = self.shares();
        write!(
            f,
            "rc {:.0} %, eq {:.0} %, eq-rc {:.0} % (|∇| {:.3}, {:.3}, {:.3})",
            100.0 * a,
            100.0 * b,
            100.0 * c,
            self.norms[0],
            self.norms[1],
            self.norms[2]
        )
    }
}

/// [`GradientShares`] on one batch `images: [B, n_cams, 3, H, W]`. Gradients are computed with
/// `run_backward` and returned, never accumulated into the parameters' `.grad`, so this can run
/// between optimiser steps without touching them.
pub fn gradient_shares(
    model: &RepresentationModel,
    images: &Tensor,
    w: &LossWeights,
) -> GradientShares {
    let params = model.encoder.parameters();
    let t = losses::representation_losses(model, images, w);
    let mut norms = [0.0; 3];
    for (k, (term, lambda)) in [(&t.rc, w.rc), (&t.eq, w.eq), (&t.eq_rc, w.eq_rc)]
        .into_iter()
        .enumerate()
    {
        if lambda == 0.0 || !term.requires_grad() {
            continue;
        }
        let grads = Tensor::run_backward(&[term * lambda], &params, true, false);
        norms[k] = grads
            .iter()
            .map(|g| g.square().sum(Kind::Double).double_value(&[]))
            .sum::<f64>()
            .sqrt();
    }
    GradientShares { norms }
}

/// Held-out split for the probes: whole episodes, every fourth in the dataset's own order
/// ([`SampleMeta::episode_order`](crate::data::dataset::SampleMeta::episode_order), then the
/// job, simulator and episode that break ties):
/// consecutive steps are near-copies, so a split by sample would leak. With fewer than two
/// episodes, the last quarter of the samples.
///
/// The key leads with what a run decides, not with which simulator the scheduler gave an
/// episode to: sorted by simulator first, two runs of the same routes held out different
/// routes, and the same trained network read a decoder error of 0.62 in one and 0.64 in the
/// other (flying city, 2026-12-24).
pub fn held_out(data: &Dataset, indices: &[usize]) -> Vec<bool> {
    let per_sample: Vec<_> = indices
        .iter()
        .map(|&i| {
            let m = data.meta(i);
            (
                m.episode_order(),
                m.job.as_str(),
                m.sim_id.as_str(),
                m.episode,
            )
        })
        .collect();
    let mut keys = per_sample.clone();
    keys.sort_unstable();
    keys.dedup();
    if keys.len() < 2 {
        let cut = indices.len() - indices.len() / 4;
        return (0..indices.len()).map(|k| k >= cut).collect();
    }
    // With 2 or 3 episodes, the last one.
    let stride = keys.len().min(4);
    per_sample
        .iter()
        .map(|k| keys.binary_search(k).unwrap_or(0) % stride == stride - 1)
        .collect()
}

/// Indices (an `[n]` int64 tensor on the CPU) of the rows whose `val` flag is `want`.
fn rows_where(val: &[bool], want: bool) -> Tensor {
    let rows: Vec<i64> = (0..val.len() as i64)
        .filter(|&i| val[i as usize] == want)
        .collect();
    Tensor::from_slice(&rows)
}

/// How well a linear probe predicts its target on the validation rows.
#[derive(Clone, Copy, Debug, PartialEq)]
struct ProbeFit {
    /// Out-of-sample R²: 1 − SSE / Σ (y − training mean)². Measured against the training rows'
    /// mean, not the validation rows' own: when the target hardly varies (the noiseless expert
    /// holds the path), a validation-own denominator is tiny and any offset between the two
    /// sets' means gave R² of −200 and below.
    r2: f64,
    /// Root mean squared error, in the target's units.
    rmse: f64,
    /// Root mean square of the validation targets around the training mean (what predicting
    /// that mean alone would cost).
    spread: f64,
}

/// A ridge regression `y ≈ X w + b` fitted on the training rows (features standardised on the
/// training rows; ridge 1e-2 per row), judged on the validation rows. `x: [N, D]`, `y: [N]`.
fn ridge_fit(x: &Tensor, y: &Tensor, val: &[bool]) -> Result<ProbeFit> {
    let x = x.to_kind(Kind::Double).to_device(tch::Device::Cpu);
    let y = y.to_kind(Kind::Double).to_device(tch::Device::Cpu);
    let (tr, va) = (rows_where(val, false), rows_where(val, true));
    let (m_tr, m_va) = (tr.size()[0], va.size()[0]);
    if m_tr < 2 || m_va < 2 {
        return Err(LearnerError::Shape(format!(
            "probe needs ≥ 2 training and validation rows, got {m_tr} and {m_va}"
        )));
    }
    let (xt, yt) = (x.index_select(0, &tr), y.index_select(0, &tr));
    let mu = xt.mean_dim(0, true, Kind::Double);
    let sd = xt.std_dim(0, false, true).clamp_min(1e-8);
    let xs = (&xt - &mu) / &sd;
    let ym = yt.mean(Kind::Double);
    let d = xs.size()[1];
    let a = xs.tr().matmul(&xs)
        + Tensor::eye(d, (Kind::Double, tch::Device::Cpu)) * (1e-2 * m_tr as f64);
    let b = xs.tr().matmul(&(&yt - &ym).unsqueeze(1));
    let wts = Tensor::linalg_solve(&a, &b, true);
    let xv = (x.index_select(0, &va) - &mu) / &sd;
    let yv = y.index_select(0, &va);
    let pred = xv.matmul(&wts).squeeze_dim(1) + &ym;
    let n = m_va as f64;
    let sse = (&pred - &yv).square().sum(Kind::Double).double_value(&[]);
    let sst = (&yv - &ym).square().sum(Kind::Double).double_value(&[]);
    Ok(ProbeFit {
        r2: if sst > 0.0 { 1.0 - sse / sst } else { 0.0 },
        rmse: (sse / n).sqrt(),
        spread: (sst / n).sqrt(),
    })
}

fn ridge_r2(x: &Tensor, y: &Tensor, val: &[bool]) -> Result<f64> {
    Ok(ridge_fit(x, y, val)?.r2)
}

/// What a linear probe reads from embeddings of held-out episodes (out-of-sample R², 1 =
/// perfectly, ≤ 0 = no better than the training rows' mean).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct ProbeReport {
    /// Each camera's lateral offset in the rig, from that camera's embedding.
    pub lateral_offset_r2: f64,
    /// Each camera's vertical offset in the rig (`None` when all cameras share one height).
    pub vertical_offset_r2: Option<f64>,
    /// The vehicle's signed cross-track error, from the center camera's embedding (what a
    /// policy must read to steer back).
    pub cte_r2: f64,
    /// That probe's root mean squared error, m (0 in diagnostics written before it existed).
    #[serde(default)]
    pub cte_rmse_m: f64,
    /// The held-out cross-track errors' root mean square around the training mean, m: what
    /// the probe's error compares with.
    #[serde(default)]
    pub cte_spread_m: f64,
    /// Each side camera's lateral offset from the center camera, from the change of embedding
    /// `z_j − z_c`: what the maps must predict. A view-invariant encoder drives it to 0.
    #[serde(default)]
    pub lateral_shift_r2: f64,
    /// The same for the vertical offset (`None` when all cameras share one height).
    #[serde(default)]
    pub vertical_shift_r2: Option<f64>,
    /// Each camera's label (expert action + that camera's correction), from that camera's
    /// embedding, mean over the actions: what the all-cameras policy learns, read linearly.
    #[serde(default)]
    pub label_r2: f64,
    /// Mean over the embedding's dimensions of their standard deviation over the samples (the
    /// scale the policy head sees; it is only centred).
    #[serde(default)]
    pub embedding_std: f64,
}

impl std::fmt::Display for ProbeReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "lateral offset R² {:.3}", self.lateral_offset_r2)?;
        if let Some(v) = self.vertical_offset_r2 {
            write!(f, ", vertical offset R² {v:.3}")?;
        }
        write!(
            f,
            ", cross-track error R² {:.3} (RMSE {:.3} m of {:.3} m)",
            self.cte_r2, self.cte_rmse_m, self.cte_spread_m
        )?;
        write!(f, ", label R² {:.3}", self.label_r2)?;
        write!(
            f,
            "; from z_j − z_c: lateral shift R² {:.3}",
            self.lateral_shift_r2
        )?;
        if let Some(v) = self.vertical_shift_r2 {
            write!(f, ", vertical shift R² {v:.3}")?;
        }
        write!(f, "; embedding std {:.3}", self.embedding_std)
    }
}

/// The viewpoint probe on embeddings `z: [N, n_cams, D]` of `indices` of `data`, with `val`
/// from [`held_out`].
pub fn viewpoint_probe(
    data: &Dataset,
    indices: &[usize],
    z: &Tensor,
    center: usize,
    val: &[bool],
) -> Result<ProbeReport> {
    let s = z.size();
    let (n, cams, d) = (s[0], s[1], s[2]);
    let infos: Vec<_> = data.sims().collect();
    let first = infos
        .first()
        .ok_or_else(|| LearnerError::Shape("dataset has no simulator info".into()))?;
    let pos: Vec<[f32; 3]> = first.cameras.iter().map(|c| c.pose.position).collect();
    if pos.len() as i64 != cams {
        return Err(LearnerError::Shape(format!(
            "{} cameras in the rig, {cams} in the embeddings",
            pos.len()
        )));
    }
    // Rows are (sample, camera), sample-major; a sample's cameras share its split.
    let flat = z.reshape([n * cams, d]);
    let val_rows: Vec<bool> = val
        .iter()
        .flat_map(|&v| std::iter::repeat_n(v, cams as usize))
        .collect();
    let target = |axis: usize| {
        let v: Vec<f32> = (0..n)
            .flat_map(|_| pos.iter().map(move |p| p[axis]))
            .collect();
        Tensor::from_slice(&v)
    };
    let lateral_offset_r2 = ridge_r2(&flat, &target(1), &val_rows)?;
    let heights: Vec<f32> = pos.iter().map(|p| p[2]).collect();
    let vertical_offset_r2 = if heights.iter().any(|&h| (h - heights[0]).abs() > 1e-6) {
        Some(ridge_r2(&flat, &target(2), &val_rows)?)
    } else {
        None
    };
    let cte: Vec<f32> = indices
        .iter()
        .map(|&i| data.meta(i).cross_track_error)
        .collect();
    let cte_fit = ridge_fit(&z.select(1, center as i64), &Tensor::from_slice(&cte), val)?;
    // Rows (sample, side camera): z_j − z_c against p_j − p_c.
    let sides: Vec<i64> = (0..cams).filter(|&j| j != center as i64).collect();
    let zc = z.select(1, center as i64).unsqueeze(1);
    let diff = (z.index_select(1, &Tensor::from_slice(&sides).to_device(z.device())) - zc)
        .reshape([n * sides.len() as i64, d]);
    let val_sides: Vec<bool> = val
        .iter()
        .flat_map(|&v| std::iter::repeat_n(v, sides.len()))
        .collect();
    let shift = |axis: usize| {
        let v: Vec<f32> = (0..n)
            .flat_map(|_| {
                sides
                    .iter()
                    .map(|&j| pos[j as usize][axis] - pos[center][axis])
            })
            .collect();
        Tensor::from_slice(&v)
    };
    let lateral_shift_r2 = ridge_r2(&diff, &shift(1), &val_sides)?;
    let vertical_shift_r2 = match vertical_offset_r2 {
        Some(_) => Some(ridge_r2(&diff, &shift(2), &val_sides)?),
        None => None,
    };
    let n_actions = data.spec().n_actions as usize;
    let mut labels = vec![Vec::with_capacity(flat.size()[0] as usize); n_actions];
    for &i in indices {
        let a = data.action(i);
        for cam in 0..cams as usize {
            let corr = data.label_correction(i, cam)?;
            for (k, l) in labels.iter_mut().enumerate() {
                l.push(a[k] + corr[k]);
            }
        }
    }
    let mut label_r2 = 0.0;
    for l in &labels {
        label_r2 += ridge_r2(&flat, &Tensor::from_slice(l), &val_rows)? / n_actions.max(1) as f64;
    }
    let embedding_std = flat
        .to_kind(Kind::Double)
        .std_dim(0, true, false)
        .mean(Kind::Double)
        .double_value(&[]);
    Ok(ProbeReport {
        lateral_offset_r2,
        vertical_offset_r2,
        cte_r2: cte_fit.r2,
        cte_rmse_m: cte_fit.rmse,
        cte_spread_m: cte_fit.spread,
        lateral_shift_r2,
        vertical_shift_r2,
        label_r2,
        embedding_std,
    })
}

/// Held-out shift ratios `‖M(Z_c) − Z_j‖² / ‖Z_c − Z_j‖²` of one map kind, per target camera.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct MapRatios {
    pub to: Vec<String>,
    pub learned: Vec<f64>,
    pub translation: Vec<f64>,
}

impl MapRatios {
    /// The learned maps' and the translation map's ratios on the validation rows of `z`
    /// (`[N, n_cams, D]`); the translation is fitted on the training rows.
    pub fn measure(
        model: &RepresentationModel,
        z: &Tensor,
        center: usize,
        val: &[bool],
        names: &[String],
    ) -> Self {
        let rows = |want: bool| z.index_select(0, &rows_where(val, want).to_device(z.device()));
        let (zt, zv) = (rows(false), rows(true));
        let translation = TranslationMap::fit(&zt, center);
        let ratios = |m: &dyn EmbeddingMap| -> Vec<f64> {
            losses::shift_agreement(m, &zv, center)
                .iter()
                .map(|s| s.ratio)
                .collect()
        };
        MapRatios {
            to: (0..names.len())
                .filter(|&j| j != center)
                .map(|j| names[j].clone())
                .collect(),
            learned: ratios(model),
            translation: ratios(&translation),
        }
    }

    /// Mean over target cameras of (learned, translation).
    pub fn means(&self) -> (f64, f64) {
        let m = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        (m(&self.learned), m(&self.translation))
    }
}

/// Everything measured around one representation's training, written as
/// `models/rep-<family>-<theme>-s<seed>-diagnostics.json`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct RepresentationDiagnostics {
    /// Which loss form ran (see `representation.loss`).
    pub loss: LossWeights,
    pub steps: u64,
    pub epochs: usize,
    pub n_train_samples: usize,
    pub n_probe_val_samples: usize,
    /// Gradient shares on the encoder at the start of each epoch, then after the last.
    pub gradient_shares: Vec<GradientShares>,
    /// The network as initialised, before any training step.
    pub before: Snapshot,
    pub after: Snapshot,
    /// The jointly trained maps, before any post-hoc fit.
    pub maps_joint: MapRatios,
    /// After `representation.map_fit` (absent when it is off).
    pub maps_fitted: Option<MapRatios>,
}

impl RepresentationDiagnostics {
    /// One log line per finding.
    pub fn log(&self, family: impl std::fmt::Display, theme: &str) {
        let first = self.gradient_shares.first().copied().unwrap_or_default();
        let last = self.gradient_shares.last().copied().unwrap_or_default();
        tracing::info!(
            "{family}/{theme} representation: {} steps over {} epochs; gradient on the encoder at the start: {first}; at the end: {last}",
            self.steps,
            self.epochs
        );
        tracing::info!(
            "{family}/{theme} viewpoint probe on held-out episodes, untrained: {}; trained: {}",
            self.before.probe,
            self.after.probe
        );
        tracing::info!(
            "{family}/{theme} decoder error / image spread on held-out images: {:.2} untrained, {:.2} trained{}",
            self.before.decoder_ratio,
            self.after.decoder_ratio,
            self.after
                .decoder_split
                .map(|s| format!(
                    " ({}×{} block means {:.0} % of the spread, their error {:.2}; within the blocks {:.2})",
                    s.block,
                    s.block,
                    100.0 * s.coarse_share,
                    s.coarse_ratio,
                    s.fine_ratio
                ))
                .unwrap_or_default()
        );
        let (l, t) = self.maps_joint.means();
        tracing::info!(
            "{family}/{theme} held-out shift ratio from the center camera (1 = no change predicted): joint maps {l:.3}, translation map {t:.3}{}",
            self.maps_fitted
                .as_ref()
                .map(|m| format!(", maps after the fit {:.3}", m.means().0))
                .unwrap_or_default()
        );
    }
}

/// What the probe and the decoder show of one state of the network.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct Snapshot {
    pub probe: ProbeReport,
    /// The decoder's error ratio ([`losses::reconstruction_ratio`]) on held-out images of
    /// every camera (at most 256 samples).
    pub decoder_ratio: f64,
    /// The same error split into 4 × 4-pixel block means and what lies within the blocks
    /// (absent from diagnostics written before 2026-12-24).
    #[serde(default)]
    pub decoder_split: Option<losses::ScaleSplit>,
}

/// Side of the blocks that [`Snapshot::decoder_split`] splits the images by: 4 pixels, an
/// eighth of the quick network's image height.
pub const SPLIT_BLOCK: i64 = 4;

impl Snapshot {
    /// `z: [N, n_cams, D]`, the embeddings of `indices` by `model`.
    pub fn take(
        model: &RepresentationModel,
        data: &Dataset,
        indices: &[usize],
        z: &Tensor,
        val: &[bool],
        center: usize,
    ) -> Result<Self> {
        let images = held_out_images(model, data, indices, val);
        let rec = tch::no_grad(|| model.decoder.forward(&model.encode(&images)));
        Ok(Snapshot {
            probe: viewpoint_probe(data, indices, z, center, val)?,
            decoder_ratio: losses::error_ratio(&rec, &images),
            decoder_split: Some(losses::scale_split(&images, &rec, SPLIT_BLOCK)),
        })
    }
}

/// Every camera's image of at most 256 validation samples spread over them, `[N, 3, H, W]`.
fn held_out_images(
    model: &RepresentationModel,
    data: &Dataset,
    indices: &[usize],
    val: &[bool],
) -> Tensor {
    let v: Vec<usize> = indices
        .iter()
        .zip(val)
        .filter(|(_, &h)| h)
        .map(|(&i, _)| i)
        .collect();
    let step = (v.len() / 256).max(1);
    let pick: Vec<usize> = v.iter().step_by(step).take(256).copied().collect();
    let cams: Vec<usize> = (0..model.n_cams).collect();
    let x = data.batch_images(&pick, &cams, model.device());
    let s = x.size();
    x.view([s[0] * s[1], s[2], s[3], s[4]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::tests::{meta, sim_info};
    use crate::data::dataset::{DatasetSpec, Sample};
    use tch::Device;

    /// Eight one-step episodes of routes 1–8, route `r` driven by simulator `sim_of(r)` as its
    /// `episode_of(r)`-th episode.
    fn eight_routes(
        dir: &std::path::Path,
        sim_of: fn(u64) -> &'static str,
        episode_of: fn(u64) -> u64,
    ) -> Dataset {
        let spec = DatasetSpec {
            camera_names: vec!["left".into(), "center".into(), "right".into()],
            height: 2,
            width: 3,
            n_actions: 1,
            family: Some("ground".into()),
        };
        let mut ds = Dataset::open_or_create(dir, &spec).unwrap();
        for sim in ["a", "b"] {
            ds.register_sim(&sim_info(
                sim,
                &["left", "center", "right"],
                &[0.05, 0.0, -0.05],
            ))
            .unwrap();
        }
        for route in [5u64, 2, 8, 1, 7, 3, 6, 4] {
            let mut m = meta(sim_of(route), 0);
            m.route = route;
            m.episode = episode_of(route);
            ds.append(Sample {
                images: vec![route as u8; 3 * 2 * 3 * 3],
                expert_action: vec![route as f32],
                meta: m,
            })
            .unwrap();
            ds.commit().unwrap();
        }
        ds
    }

    #[test]
    fn the_held_out_routes_do_not_depend_on_which_simulator_drove_them() {
        let held_routes = |ds: &Dataset| -> Vec<u64> {
            let all: Vec<usize> = (0..ds.len()).collect();
            let h = held_out(ds, &all);
            all.iter()
                .filter(|&&i| h[i])
                .map(|&i| ds.meta(i).route)
                .collect()
        };
        let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let one = eight_routes(d1.path(), |r| if r % 2 == 0 { "a" } else { "b" }, |r| r / 2);
        let other = eight_routes(d2.path(), |r| if r < 5 { "b" } else { "a" }, |r| 8 - r);
        assert_eq!(held_routes(&one), vec![4, 8]);
        assert_eq!(held_routes(&other), vec![4, 8]);
    }

    #[test]
    fn ridge_reads_a_linear_target_and_not_noise() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(3);
        let x = Tensor::randn([400, 8], (Kind::Float, Device::Cpu));
        let y = x.select(1, 2) * 3.0 - x.select(1, 5) + 0.5;
        let val: Vec<bool> = (0..400).map(|i| i % 4 == 3).collect();
        assert!(ridge_r2(&x, &y, &val).unwrap() > 0.99);
        let noise = Tensor::randn([400], (Kind::Float, Device::Cpu));
        assert!(ridge_r2(&x, &noise, &val).unwrap() < 0.1);
        assert!(ridge_r2(&x, &y, &[false; 400]).is_err());
    }

    #[test]
    fn a_nearly_constant_target_scores_near_zero_not_hugely_negative() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(4);
        let x = Tensor::randn([400, 8], (Kind::Float, Device::Cpu));
        let val: Vec<bool> = (0..400).map(|i| i >= 300).collect();
        // Validation rows sit 1 mm above the training rows, with 0.1 mm of noise: the old
        // validation-own denominator (0.1 mm²) made that offset an R² near −100.
        let offset: Vec<f32> = (0..400)
            .map(|i| if i >= 300 { 1e-3 } else { 0.0 })
            .collect();
        let y =
            Tensor::randn([400], (Kind::Float, Device::Cpu)) * 1e-4 + Tensor::from_slice(&offset);
        let fit = ridge_fit(&x, &y, &val).unwrap();
        assert!(fit.r2 > -0.5 && fit.r2 < 0.2, "{fit:?}");
        assert!((fit.spread - 1e-3).abs() < 2e-4, "{fit:?}");
        assert!(fit.rmse > 0.5e-3 && fit.rmse < 1.5e-3, "{fit:?}");
    }

    #[test]
    fn shares_follow_the_weights() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(0);
        let cfg = crate::model::ModelConfig {
            embedding_dim: Some(16),
            map_hidden: Some(16),
            ..crate::model::ModelConfig::quick()
        };
        let m = RepresentationModel::new(&cfg, 3, Device::Cpu).unwrap();
        let x = Tensor::rand([4, 3, 3, 32, 96], (Kind::Float, Device::Cpu));
        // The spread form: at the maps' identity initialisation the shift form gives the
        // encoder no gradient at all (see losses' tests), which would leave nothing to scale.
        let w = LossWeights {
            rc: 1.0,
            eq: 1.0,
            eq_rc: 0.0,
            eq_form: crate::model::losses::EqForm::Spread,
            eq_rc_pairs: None,
            eq_warmup_epochs: 0.0,
        };
        let g1 = gradient_shares(&m, &x, &w);
        assert!(g1.norms[0] > 0.0 && g1.norms[1] > 0.0 && g1.norms[2] == 0.0);
        let g10 = gradient_shares(&m, &x, &LossWeights { eq: 10.0, ..w });
        // Scaling a term's weight scales its gradient norm and nothing else.
        assert!((g10.norms[1] / g1.norms[1] - 10.0).abs() < 1e-3);
        assert!((g10.norms[0] - g1.norms[0]).abs() < 1e-9);
        assert!((g10.shares().iter().sum::<f64>() - 1.0).abs() < 1e-12);
        // Nothing accumulated into the parameters' gradients.
        for p in m.encoder.parameters() {
            let g = p.grad();
            assert!(!g.defined() || g.abs().sum(Kind::Float).double_value(&[]) == 0.0);
        }
    }
}
