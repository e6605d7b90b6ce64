//! Throughput and latency figures on synthetic data (for `equibridge bench train`):
//! representation-learning samples/s and images/s (one sample = one multi-camera tuple; all
//! three loss terms, backward and the Adam step), policy-learning samples/s (MLP on embeddings),
//! and policy inference latency (raw RGB8 bytes → encoder → policy → actions) at batch 1 and 16.
//! `scripts/bench-pytorch` runs the same models and batch sizes in PyTorch for comparison.

pub mod flops;

use crate::error::Result;
use crate::model::losses::{policy_loss, representation_losses_drawn, LossWeights};
use crate::model::policy::Policy;
use crate::model::{u8_hwc_to_float, ModelConfig, RepresentationModel, Variant};
use crate::train::optim::{Adam, AdamConfig};
use flops::{sync, LayerTiming};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// What to measure.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub device: Device,
    pub variants: Vec<Variant>,
    /// Cameras per sample (3 = ground, 5 = flying).
    pub n_cams: usize,
    pub n_actions: i64,
    /// Training batch size (paper: 64).
    pub batch: usize,
    /// Timed representation-learning steps (after `warmup`).
    pub repr_steps: usize,
    pub policy_steps: usize,
    pub latency_runs: usize,
    pub warmup: usize,
    /// torch intra-op threads (None: leave as is).
    pub threads: Option<i32>,
    /// Also time every layer on its own (see [`crate::bench::flops`]).
    pub layers: bool,
    /// Per-layer timings with activations and weights in NHWC.
    pub channels_last: bool,
    /// Side of the square fp32 matrix product that measures the machine's rate (0: skip).
    pub matmul_n: i64,
    /// L_eq-rc on this many drawn pairs per batch (`LossWeights::eq_rc_pairs`; `None`: all).
    pub eq_rc_pairs: Option<usize>,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            device: Device::Cpu,
            variants: vec![Variant::Pilotnet, Variant::Quick],
            n_cams: 3,
            n_actions: 1,
            batch: 64,
            repr_steps: 5,
            policy_steps: 200,
            latency_runs: 30,
            warmup: 2,
            threads: None,
            layers: false,
            channels_last: false,
            matmul_n: 1536,
            eq_rc_pairs: None,
        }
    }
}

/// Figures for one model variant.
#[derive(Clone, Debug, serde::Serialize)]
pub struct VariantBench {
    pub variant: Variant,
    pub height: i64,
    pub width: i64,
    pub n_cams: usize,
    pub batch: usize,
    pub parameters: i64,
    pub repr_samples_per_s: f64,
    pub repr_images_per_s: f64,
    pub policy_samples_per_s: f64,
    /// Median milliseconds per `Policy::act` call.
    pub latency_b1_ms: f64,
    pub latency_b16_ms: f64,
    /// Counted training FLOPs per representation sample (see [`crate::bench::flops`]).
    pub flops_per_sample: u64,
    /// `flops_per_sample · repr_samples_per_s`.
    pub repr_gflops: f64,
    /// Each timed representation step's GFLOP/s over the fp32 matrix-product rate measured
    /// right after it (best of 3), median and range over the steps; empty when the matrix
    /// product is skipped. This machine's speed wanders by a third within minutes, so a rate
    /// measured once per run and a training timed at another moment do not make a ratio.
    pub peak_share_steps: Vec<f64>,
    /// Each layer alone, when asked for.
    pub layers: Vec<LayerTiming>,
}

/// All figures of one run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchReport {
    pub device: String,
    pub threads: i32,
    /// fp32 matrix-product rate measured in the same run (0 when skipped).
    pub matmul_gflops: f64,
    pub matmul_n: i64,
    pub rows: Vec<VariantBench>,
}

impl BenchReport {
    /// Representation training's achieved rate as a share of the matrix-product rate: the
    /// median over its steps of each step against the rate measured right after it.
    pub fn peak_share(&self, row: &VariantBench) -> Option<f64> {
        (!row.peak_share_steps.is_empty()).then(|| median(row.peak_share_steps.clone()))
    }
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "device {}, {} torch threads", self.device, self.threads)?;
        if self.matmul_gflops > 0.0 {
            writeln!(
                f,
                "fp32 matrix product {n}×{n}: {:.1} GFLOP/s (best of the run; \"of matmul\": the \
                 median over the timed steps of each against the rate measured right after it)",
                self.matmul_gflops,
                n = self.matmul_n
            )?;
        }
        writeln!(
            f,
            "| model | input | cams | batch | params | repr samples/s | repr images/s | GFLOP/sample | repr GFLOP/s | of matmul | policy samples/s | act b=1 ms | act b=16 ms |"
        )?;
        writeln!(f, "|---|---|---|---|---|---|---|---|---|---|---|---|---|")?;
        for r in &self.rows {
            let share = self.peak_share(r).map_or_else(
                || "-".to_string(),
                |x| {
                    let lo = r
                        .peak_share_steps
                        .iter()
                        .copied()
                        .fold(f64::INFINITY, f64::min);
                    let hi = r.peak_share_steps.iter().copied().fold(0.0, f64::max);
                    format!("{x:.2} ({lo:.2}–{hi:.2})")
                },
            );
            writeln!(
                f,
                "| {} | 3x{}x{} | {} | {} | {} | {:.1} | {:.1} | {:.3} | {:.1} | {share} | {:.0} | {:.2} | {:.2} |",
                r.variant,
                r.height,
                r.width,
                r.n_cams,
                r.batch,
                r.parameters,
                r.repr_samples_per_s,
                r.repr_images_per_s,
                r.flops_per_sample as f64 / 1e9,
                r.repr_gflops,
                r.policy_samples_per_s,
                r.latency_b1_ms,
                r.latency_b16_ms
            )?;
        }
        for r in self.rows.iter().filter(|r| !r.layers.is_empty()) {
            writeln!(
                f,
                "\n{} layers alone, forward + backward at batch {} × uses:",
                r.variant, r.batch
            )?;
            writeln!(
                f,
                "| layer | op | uses | MFLOP/sample | share | ms/batch | GFLOP/s | as resize + conv, ms/batch | as phases + shuffle, ms/batch |"
            )?;
            writeln!(f, "|---|---|---:|---:|---:|---:|---:|---:|---:|")?;
            let ms_or_dash =
                |v: Option<f64>| v.map_or_else(|| "–".to_string(), |v| format!("{v:.2}"));
            for l in &r.layers {
                let alt = ms_or_dash(l.resize_conv_ms_per_batch);
                let phases = ms_or_dash(l.phases_ms_per_batch);
                writeln!(
                    f,
                    "| {} | {} | {} | {:.1} | {:.3} | {:.2} | {:.1} | {alt} | {phases} |",
                    l.name, l.op, l.uses, l.mflop_per_sample, l.share, l.ms_per_batch, l.gflops
                )?;
            }
            let ms: f64 = r.layers.iter().map(|l| l.ms_per_batch).sum();
            writeln!(
                f,
                "sum of the layers: {ms:.1} ms per batch; the whole step: {:.1} ms",
                r.batch as f64 / r.repr_samples_per_s * 1e3
            )?;
            let (deconv, alt) = r
                .layers
                .iter()
                .filter_map(|l| l.resize_conv_ms_per_batch.map(|a| (l.ms_per_batch, a)))
                .fold((0.0, 0.0), |(d, a), (ld, la)| (d + ld, a + la));
            writeln!(
                f,
                "transposed convolutions: {deconv:.1} ms per batch; the same maps as resize + \
                 convolution (stride 1: padded convolution): {alt:.1} ms ({:.2}×)",
                alt / deconv
            )?;
        }
        Ok(())
    }
}

fn random_bytes(n: usize, seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.gen()).collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Representation training of `cfg`: samples/s over the timed steps and each step's share of
/// the matrix-product rate measured right after it.
struct ReprBench {
    samples_per_s: f64,
    peak_share_steps: Vec<f64>,
    flops_per_sample: u64,
    parameters: i64,
}

fn bench_representation(cfg: &ModelConfig, o: &BenchOptions) -> Result<ReprBench> {
    let (h, w) = (cfg.height(), cfg.width());
    let dev = o.device;
    tch::manual_seed(0);
    let model = RepresentationModel::new(cfg, o.n_cams, dev)?;
    let mut adam = Adam::new(&model.vs, AdamConfig::default());
    let b = o.batch as i64;
    let n = o.n_cams as i64;
    let bytes = random_bytes((b * n * h * w * 3) as usize, 1);
    let raw = Tensor::from_slice(&bytes).view([b, n, h, w, 3]);
    let weights = LossWeights {
        eq_rc_pairs: o.eq_rc_pairs,
        ..LossWeights::default()
    };
    let mut draw = 0u64;
    let mut repr_step = || {
        // Includes the u8 → float conversion and transfer, as in training.
        let x = u8_hwc_to_float(&raw, dev);
        adam.zero_grad();
        draw += 1;
        let l = representation_losses_drawn(&model, (&x, &x), &weights, draw);
        l.total.backward();
        adam.step();
    };
    for _ in 0..o.warmup {
        repr_step();
    }
    sync(dev);
    let flops_per_sample: u64 = flops::representation_layers_drawn(cfg, o.n_cams, o.eq_rc_pairs)?
        .iter()
        .map(flops::Layer::train_flops)
        .sum();
    let step_flops = flops_per_sample as f64 * o.batch as f64;
    let mut repr_s = 0.0;
    let mut peak_share_steps = Vec::new();
    for _ in 0..o.repr_steps {
        let t = Instant::now();
        repr_step();
        sync(dev);
        let dt = t.elapsed().as_secs_f64();
        repr_s += dt;
        if o.matmul_n > 0 {
            let peak = flops::matmul_gflops(o.matmul_n, 3, dev);
            peak_share_steps.push(step_flops / dt / 1e9 / peak);
        }
    }
    let repr_sps = (o.repr_steps as f64 * o.batch as f64) / repr_s;
    Ok(ReprBench {
        samples_per_s: repr_sps,
        peak_share_steps,
        flops_per_sample,
        parameters: model.parameter_count(),
    })
}

/// Benchmarks one variant.
pub fn bench_variant(variant: Variant, o: &BenchOptions) -> Result<VariantBench> {
    let cfg = ModelConfig {
        variant,
        ..ModelConfig::default()
    };
    let (h, w) = (cfg.height(), cfg.width());
    let dev = o.device;
    let b = o.batch as i64;
    let repr = bench_representation(&cfg, o)?;
    let repr_sps = repr.samples_per_s;

    // Policy learning on embeddings.
    let mut policy = Policy::new(&cfg, o.n_actions, "bench", dev)?;
    let mut padam = Adam::new(&policy.vs, AdamConfig::default());
    let z = Tensor::randn([b, cfg.embedding()], (Kind::Float, dev));
    let a = Tensor::randn([b, o.n_actions], (Kind::Float, dev));
    let mut pstep = |p: &mut Policy| {
        padam.zero_grad();
        policy_loss(&p.head.forward(&z), &a).backward();
        padam.step();
    };
    for _ in 0..o.warmup * 5 {
        pstep(&mut policy);
    }
    sync(dev);
    let t = Instant::now();
    for _ in 0..o.policy_steps {
        pstep(&mut policy);
    }
    sync(dev);
    let pol_sps = (o.policy_steps as f64 * o.batch as f64) / t.elapsed().as_secs_f64();

    // Inference latency on raw bytes.
    let img = random_bytes((h * w * 3) as usize, 2);
    let lat = |batch: usize| -> Result<f64> {
        let imgs: Vec<&[u8]> = (0..batch).map(|_| img.as_slice()).collect();
        for _ in 0..o.warmup.max(1) {
            policy.act(&imgs)?;
        }
        let mut times = Vec::with_capacity(o.latency_runs);
        for _ in 0..o.latency_runs.max(1) {
            let t = Instant::now();
            policy.act(&imgs)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        Ok(median(times))
    };
    let l1 = lat(1)?;
    let l16 = lat(16)?;
    let layers = if o.layers {
        flops::layer_timings(&cfg, o.n_cams, o.batch, dev, 5, o.channels_last)?
    } else {
        Vec::new()
    };
    Ok(VariantBench {
        flops_per_sample: repr.flops_per_sample,
        repr_gflops: repr.flops_per_sample as f64 * repr_sps / 1e9,
        peak_share_steps: repr.peak_share_steps,
        layers,
        variant,
        height: h,
        width: w,
        n_cams: o.n_cams,
        batch: o.batch,
        parameters: repr.parameters,
        repr_samples_per_s: repr_sps,
        repr_images_per_s: repr_sps * o.n_cams as f64,
        policy_samples_per_s: pol_sps,
        latency_b1_ms: l1,
        latency_b16_ms: l16,
    })
}

/// Runs every requested variant.
pub fn run_benchmarks(o: &BenchOptions) -> Result<BenchReport> {
    if let Some(t) = o.threads {
        tch::set_num_threads(t);
    }
    let rows = o
        .variants
        .iter()
        .map(|&v| bench_variant(v, o))
        .collect::<Result<Vec<_>>>()?;
    let matmul_gflops = if o.matmul_n > 0 {
        flops::matmul_gflops(o.matmul_n, 10, o.device)
    } else {
        0.0
    };
    Ok(BenchReport {
        device: format!("{:?}", o.device),
        threads: tch::get_num_threads(),
        matmul_gflops,
        matmul_n: o.matmul_n,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quick_bench_runs() {
        let _g = crate::data::fixture::torch_lock();
        let o = BenchOptions {
            variants: vec![Variant::Quick],
            batch: 4,
            repr_steps: 1,
            policy_steps: 2,
            latency_runs: 2,
            warmup: 1,
            threads: Some(2),
            layers: true,
            matmul_n: 64,
            ..Default::default()
        };
        let r = run_benchmarks(&o).unwrap();
        let row = &r.rows[0];
        assert!(row.repr_gflops > 0.0 && r.peak_share(row).unwrap() > 0.0);
        assert_eq!(
            row.layers.len(),
            flops::representation_layers(&ModelConfig::quick(), 3)
                .unwrap()
                .len()
        );
        assert_eq!(r.rows.len(), 1);
        assert!(r.rows[0].repr_samples_per_s > 0.0 && r.rows[0].latency_b16_ms > 0.0);
        let s = r.to_string();
        eprintln!("{s}");
        assert!(s.contains("| quick | 3x32x96 | 3 | 4 |"), "{s}");
        assert!(
            s.contains("| encoder conv0 | conv 3→16 5×5/2 at 32×96 | 3 |"),
            "{s}"
        );
    }
}

#[cfg(test)]
mod full {
    use super::*;

    /// Full figures (PilotNet and quick, batch 64, 2 threads): `cargo test --release -p
    /// equibridge --lib bench_full_report -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn bench_full_report() {
        let _g = crate::data::fixture::torch_lock();
        let o = BenchOptions {
            threads: Some(2),
            ..Default::default()
        };
        eprintln!("{}", run_benchmarks(&o).unwrap());
    }
}
