//! Analytic FLOP count of representation training and per-layer timings (for `equibridge
//! bench train`): what one training sample costs layer by layer, how fast each layer runs on
//! its own, and the fp32 matrix-product rate of this machine measured in the same process, so
//! that "how close to the hardware" is a ratio rather than a guess.
//!
//! Counted: the multiply-adds of every convolution, transposed convolution and linear layer
//! (2 FLOPs each) in the forward pass, the weight gradient and the input gradient in the
//! backward pass (the encoder's first convolution has no input gradient: its input is the
//! image). Not counted: activations, biases, the losses and Adam, all elementwise and a few
//! percent of the total at these sizes.

use crate::error::Result;
use crate::model::{ConvGeom, ModelConfig};
use std::fmt;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// The operation of one layer, with the sizes of one application.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub enum Op {
    Conv(ConvGeom),
    /// The transposed convolution that inverts this convolution: from its output size back to
    /// its input size, `cout → cin` channels.
    ConvT(ConvGeom),
    /// `inputs → outputs`.
    Linear {
        inputs: i64,
        outputs: i64,
    },
}

impl Op {
    /// Multiply-adds of one application.
    pub fn macs(&self) -> u64 {
        let v = match *self {
            // A transposed convolution scatters a k×k stamp from every input pixel: the same
            // work as the convolution it mirrors.
            Op::Conv(g) | Op::ConvT(g) => {
                let (ho, wo) = g.out_size();
                g.cout * ho * wo * g.cin * g.k * g.k
            }
            Op::Linear { inputs, outputs } => inputs * outputs,
        };
        v as u64
    }
}

impl fmt::Display for Op {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Op::Conv(ConvGeom {
                cin,
                cout,
                k,
                s,
                h,
                w,
            }) => {
                write!(f, "conv {cin}→{cout} {k}×{k}/{s} at {h}×{w}")
            }
            Op::ConvT(g) => {
                let (h, w) = g.out_size();
                write!(
                    f,
                    "deconv {}→{} {k}×{k}/{s} from {h}×{w}",
                    g.cout,
                    g.cin,
                    k = g.k,
                    s = g.s
                )
            }
            Op::Linear { inputs, outputs } => write!(f, "linear {inputs}→{outputs}"),
        }
    }
}

/// One layer of the representation model and how often a training sample runs it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Layer {
    pub name: String,
    pub op: Op,
    /// Applications per training sample (images or embeddings through it).
    pub uses: u64,
    /// Whether the backward pass computes the gradient of the layer's input.
    pub input_grad: bool,
}

impl Layer {
    /// Forward FLOPs per training sample.
    pub fn forward_flops(&self) -> u64 {
        2 * self.op.macs() * self.uses
    }
    /// Forward, weight-gradient and (where needed) input-gradient FLOPs per training sample.
    pub fn train_flops(&self) -> u64 {
        self.forward_flops() * if self.input_grad { 3 } else { 2 }
    }
}

/// The layers one representation training sample (one tuple of `n_cams` images) runs through
/// with all three loss terms: `n` encodes, `n` decodes for L_rc, one map and one decode per
/// ordered camera pair for L_eq and L_eq-rc.
pub fn representation_layers(cfg: &ModelConfig, n_cams: usize) -> Result<Vec<Layer>> {
    representation_layers_drawn(cfg, n_cams, None)
}

/// [`representation_layers`] with L_eq-rc decoding only `eq_rc_pairs` of the pairs
/// (`LossWeights::eq_rc_pairs`; `None`: all).
pub fn representation_layers_drawn(
    cfg: &ModelConfig,
    n_cams: usize,
    eq_rc_pairs: Option<usize>,
) -> Result<Vec<Layer>> {
    let n = n_cams as u64;
    let pairs = n * n.saturating_sub(1);
    let convs = cfg.encoder_convs()?;
    let mut layers: Vec<Layer> = convs
        .iter()
        .enumerate()
        .map(|(i, &g)| Layer {
            name: format!("encoder conv{i}"),
            op: Op::Conv(g),
            uses: n,
            input_grad: i > 0,
        })
        .collect();
    let flat = cfg.flat_dim()?;
    let d = cfg.embedding();
    layers.push(Layer {
        name: "encoder embed".into(),
        op: Op::Linear {
            inputs: flat,
            outputs: d,
        },
        uses: n,
        input_grad: true,
    });
    let hidden = cfg.map_hidden_dim();
    for (name, op) in [
        (
            "map l1",
            Op::Linear {
                inputs: d,
                outputs: hidden,
            },
        ),
        (
            "map l2",
            Op::Linear {
                inputs: hidden,
                outputs: d,
            },
        ),
    ] {
        layers.push(Layer {
            name: name.into(),
            op,
            uses: pairs,
            input_grad: true,
        });
    }
    let decodes = n + eq_rc_pairs.map_or(pairs, |k| (k as u64).clamp(1, pairs.max(1)));
    layers.push(Layer {
        name: "decoder fc".into(),
        op: Op::Linear {
            inputs: d,
            outputs: cfg.decoder_start()?.iter().product(),
        },
        uses: decodes,
        input_grad: true,
    });
    for (l, &g) in cfg.decoder_convs()?.iter().rev().enumerate() {
        layers.push(Layer {
            name: format!("decoder deconv{l}"),
            op: Op::ConvT(g),
            uses: decodes,
            input_grad: true,
        });
    }
    Ok(layers)
}

/// One layer timed on its own: forward and backward at the batch it sees in training.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LayerTiming {
    pub name: String,
    pub op: String,
    pub uses: u64,
    /// Training MFLOP per sample in this layer.
    pub mflop_per_sample: f64,
    /// Share of the sample's counted FLOPs.
    pub share: f64,
    /// Milliseconds for one training batch's worth of this layer (forward + backward).
    pub ms_per_batch: f64,
    pub gflops: f64,
    /// For a transposed convolution: the same map from input to output size done the other
    /// way ([`DeconvForm::ResizeConv`]), milliseconds per batch, forward + backward.
    pub resize_conv_ms_per_batch: Option<f64>,
    /// For a strided transposed convolution: the same function as one stride-1 convolution
    /// and a pixel shuffle ([`DeconvForm::Phases`]), milliseconds per batch, forward + backward.
    pub phases_ms_per_batch: Option<f64>,
}

/// Waits for queued CUDA work, so that timings cover it (nothing to wait for on the CPU).
pub(crate) fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Median seconds of `f` over `reps` runs after `warmup`.
fn time_median(warmup: usize, reps: usize, mut f: impl FnMut(), device: Device) -> f64 {
    for _ in 0..warmup {
        f();
    }
    sync(device);
    let mut v: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            sync(device);
            t.elapsed().as_secs_f64()
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `t` laid out channels-last (NHWC strides, same shape) when `channels_last`.
fn nhwc_if(t: Tensor, channels_last: bool) -> Tensor {
    if channels_last {
        t.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
    } else {
        t
    }
}

/// Forward + backward of `layer` alone on `batch · uses` inputs; also the layout used:
/// `channels_last` puts the activations and weights of convolutions in NHWC.
pub fn time_layer(
    layer: &Layer,
    batch: usize,
    device: Device,
    reps: usize,
    channels_last: bool,
) -> f64 {
    let m = batch as i64 * layer.uses as i64;
    let opts = (Kind::Float, device);
    let nhwc = |t: Tensor| nhwc_if(t, channels_last);
    let step: Box<dyn FnMut()> = match layer.op {
        Op::Conv(ConvGeom {
            cin,
            cout,
            k,
            s,
            h,
            w,
        }) => {
            let x = nhwc(Tensor::rand([m, cin, h, w], opts)).set_requires_grad(layer.input_grad);
            let wt = nhwc(Tensor::randn([cout, cin, k, k], opts) * 0.05).set_requires_grad(true);
            let b = Tensor::zeros([cout], opts).set_requires_grad(true);
            Box::new(move || {
                let y = x.conv2d(&wt, Some(&b), [s, s], [0, 0], [1, 1], 1);
                y.sum(Kind::Float).backward();
            })
        }
        Op::ConvT(g) => {
            let (h, w) = g.out_size();
            let x = nhwc(Tensor::rand([m, g.cout, h, w], opts)).set_requires_grad(true);
            let wt =
                nhwc(Tensor::randn([g.cout, g.cin, g.k, g.k], opts) * 0.05).set_requires_grad(true);
            let b = Tensor::zeros([g.cin], opts).set_requires_grad(true);
            let (s, pad) = (g.s, g.transposed_padding());
            Box::new(move || {
                let y = x.conv_transpose2d(&wt, Some(&b), [s, s], [0, 0], pad, 1, [1, 1]);
                y.sum(Kind::Float).backward();
            })
        }
        Op::Linear { inputs, outputs } => {
            let x = Tensor::rand([m, inputs], opts).set_requires_grad(true);
            let wt = (Tensor::randn([outputs, inputs], opts) * 0.05).set_requires_grad(true);
            Box::new(move || {
                x.linear::<Tensor>(&wt, None).sum(Kind::Float).backward();
            })
        }
    };
    time_median(1, reps, step, device)
}

/// Another way to compute a transposed convolution's map, timed beside it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeconvForm {
    /// At stride 1 the convolution with padding k − 1 (the transposed one's own arithmetic,
    /// the same multiply-adds); at stride s > 1 a nearest-neighbour resize to the output size,
    /// then a k×k convolution with "same" padding (resize-convolution; s² times the
    /// multiply-adds, on the fast convolution path).
    ResizeConv,
    /// [`conv_transpose2d_phases`]: the same function as one stride-1 convolution and a pixel
    /// shuffle (strided layers only).
    Phases,
}

/// Forward + backward of `form` in place of `g`'s transposed convolution on `batch · uses`
/// inputs (the feature maps `g` starts from, a bias per output channel), seconds, median of
/// `reps`.
pub fn time_deconv_as(
    form: DeconvForm,
    g: ConvGeom,
    (batch, uses): (usize, u64),
    device: Device,
    (reps, channels_last): (usize, bool),
) -> f64 {
    let m = batch as i64 * uses as i64;
    let opts = (Kind::Float, device);
    let nhwc = |t: Tensor| nhwc_if(t, channels_last);
    let (h, w) = g.out_size();
    let weights = match form {
        DeconvForm::ResizeConv => [g.cin, g.cout, g.k, g.k],
        DeconvForm::Phases => [g.cout, g.cin, g.k, g.k],
    };
    let x = nhwc(Tensor::rand([m, g.cout, h, w], opts)).set_requires_grad(true);
    let wt = nhwc(Tensor::randn(weights, opts) * 0.05).set_requires_grad(true);
    let b = Tensor::zeros([g.cin], opts).set_requires_grad(true);
    let pad = g.transposed_padding();
    let step = move || {
        let y = match form {
            DeconvForm::ResizeConv => resize_conv(&x, &wt, Some(&b), g),
            DeconvForm::Phases => conv_transpose2d_phases(&x, &wt, Some(&b), g.s, pad),
        };
        y.sum(Kind::Float).backward();
    };
    time_median(1, reps, step, device)
}

/// The plain-convolution form of `g`'s transposed convolution ([`DeconvForm::ResizeConv`]):
/// `x` `[m, cout, h', w']` → `[m, cin, h, w]`, weights `[cin, cout, k, k]`.
fn resize_conv(x: &Tensor, wt: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> Tensor {
    let k = g.k;
    if g.s == 1 {
        x.conv2d(wt, b, [1, 1], [k - 1, k - 1], [1, 1], 1)
    } else {
        let p = (k - 1) / 2;
        x.upsample_nearest2d([g.h, g.w], None, None)
            .conv2d(wt, b, [1, 1], [p, p], [1, 1], 1)
    }
}

/// A strided transposed convolution as one stride-1 convolution at its input's resolution and a
/// pixel shuffle ("phases", sub-pixel convolution): the same function and parameters, only the
/// order of the sums differs. Every output pixel of one parity class (`s²` classes) takes the
/// same `⌈k/s⌉²` taps of the kernel, so the transposed convolution is a plain convolution with
/// `s²·C_out` output channels and `⌈k/s⌉ × ⌈k/s⌉` kernels whose channels then interleave into
/// pixels; `(⌈k/s⌉·s / k)²` times the multiply-adds (1.44 for 5 × 5 at stride 2: the extra ones
/// multiply zero taps), twelve output channels instead of three in the decoders' last layers.
/// Computes `x.conv_transpose2d(w, b, [s, s], [0, 0], output_padding, 1, [1, 1])` for `x` `[N,
/// C_in, h, w]` and `w` `[C_in, C_out, k_h, k_w]`; gradients reach `x`, `w` and `b` through it.
/// Timed against the transposed convolution by [`time_deconv_as`] ([`DeconvForm::Phases`]).
fn conv_transpose2d_phases(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: i64,
    output_padding: [i64; 2],
) -> Tensor {
    let s = stride;
    let (size, ws) = (x.size(), w.size());
    let (h, wd) = (size[2], size[3]);
    let (cin, cout, kh, kw) = (ws[0], ws[1], ws[2], ws[3]);
    // Taps per phase in each direction, and the transposed convolution's output size.
    let (th, tw) = ((kh + s - 1) / s, (kw + s - 1) / s);
    let (oh, ow) = (
        (h - 1) * s + kh + output_padding[0],
        (wd - 1) * s + kw + output_padding[1],
    );
    // Output row `s·m + r` sums input rows `m − t` (t = 0 … th − 1) times kernel row `r + s·t`;
    // as a correlation over input rows `m − (th − 1) + u` that is kernel row `r + s·(th − 1 − u)`
    // (zero where that passes the kernel's end).
    let taps = |t: i64| -> Vec<i64> {
        (0..s)
            .flat_map(|r| (0..t).map(move |u| r + s * (t - 1 - u)))
            .collect()
    };
    let dev = w.device();
    let rows = Tensor::from_slice(&taps(th)).to_device(dev);
    let cols = Tensor::from_slice(&taps(tw)).to_device(dev);
    // The kernel padded with zeros to s·t taps: rows and columns past its end are missing taps.
    let padded = w.constant_pad_nd([0, s * tw - kw, 0, s * th - kh]);
    let phases = padded
        .index_select(2, &rows)
        .index_select(3, &cols)
        .view([cin, cout, s, th, s, tw])
        .permute([1, 2, 4, 0, 3, 5])
        .reshape([cout * s * s, cin, th, tw]);
    let bias = b.map(|b| b.repeat_interleave_self_int(s * s, 0, None::<i64>));
    // Phase rows m = 0 … ⌈oh / s⌉ − 1; the input is padded so the convolution yields all of them
    // (⌈oh / s⌉ ≥ h because k ≥ 1).
    let (mh, mw) = ((oh + s - 1) / s, (ow + s - 1) / s);
    let xp = x.constant_pad_nd([tw - 1, mw - wd, th - 1, mh - h]);
    xp.conv2d(&phases, bias.as_ref(), [1, 1], [0, 0], [1, 1], 1)
        .pixel_shuffle(s)
        .narrow(2, 0, oh)
        .narrow(3, 0, ow)
}

/// Per-layer table for one model and camera count.
pub fn layer_timings(
    cfg: &ModelConfig,
    n_cams: usize,
    batch: usize,
    device: Device,
    reps: usize,
    channels_last: bool,
) -> Result<Vec<LayerTiming>> {
    let layers = representation_layers(cfg, n_cams)?;
    let total: u64 = layers.iter().map(Layer::train_flops).sum();
    Ok(layers
        .iter()
        .map(|l| {
            let as_ms = |form, g| {
                time_deconv_as(form, g, (batch, l.uses), device, (reps, channels_last)) * 1e3
            };
            let s = time_layer(l, batch, device, reps, channels_last);
            let flops = l.train_flops() as f64 * batch as f64;
            LayerTiming {
                name: l.name.clone(),
                op: l.op.to_string(),
                uses: l.uses,
                mflop_per_sample: l.train_flops() as f64 / 1e6,
                share: l.train_flops() as f64 / total as f64,
                ms_per_batch: s * 1e3,
                gflops: flops / s / 1e9,
                resize_conv_ms_per_batch: match l.op {
                    Op::ConvT(g) => Some(as_ms(DeconvForm::ResizeConv, g)),
                    _ => None,
                },
                phases_ms_per_batch: match l.op {
                    Op::ConvT(g) if g.s > 1 => Some(as_ms(DeconvForm::Phases, g)),
                    _ => None,
                },
            }
        })
        .collect())
}

/// fp32 matrix-product rate: the best of `reps` `n × n` products, GFLOP/s.
pub fn matmul_gflops(n: i64, reps: usize, device: Device) -> f64 {
    let a = Tensor::randn([n, n], (Kind::Float, device));
    let b = Tensor::randn([n, n], (Kind::Float, device));
    let _ = a.mm(&b);
    sync(device);
    let best = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            let _ = a.mm(&b);
            sync(device);
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    2.0 * (n as f64).powi(3) / best / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Variant;

    #[test]
    fn pilotnet_counts_match_the_hand_computed_ones() {
        let cfg = ModelConfig::pilotnet();
        let layers = representation_layers(&cfg, 3).unwrap();
        // conv0: 24 maps of 31×98, each 3·5·5 multiply-adds per pixel.
        assert_eq!(layers[0].op.macs(), 24 * 31 * 98 * 3 * 25);
        assert!(!layers[0].input_grad && layers[1].input_grad);
        assert_eq!(layers[0].uses, 3);
        // Flattened 64×1×18 = 1152 → 128.
        assert_eq!(
            layers[5].op,
            Op::Linear {
                inputs: 1152,
                outputs: 128
            }
        );
        // 3 cameras: 3 own decodes + 6 through the maps.
        let dec: Vec<_> = layers
            .iter()
            .filter(|l| l.name.starts_with("decoder"))
            .collect();
        assert!(dec.iter().all(|l| l.uses == 9));
        // Each transposed convolution costs what the convolution it mirrors does.
        let enc_macs: u64 = layers[..5].iter().map(|l| l.op.macs()).sum();
        let dec_macs: u64 = dec[1..].iter().map(|l| l.op.macs()).sum();
        assert_eq!(enc_macs, dec_macs);
        assert!(layers
            .iter()
            .filter(|l| l.name.starts_with("map"))
            .all(|l| l.uses == 6));
    }

    #[test]
    fn transposed_sizes_rebuild_the_input_image() {
        let _g = crate::data::fixture::torch_lock();
        for cfg in [ModelConfig::pilotnet(), ModelConfig::quick()] {
            let layers = representation_layers(&cfg, 2).unwrap();
            let Some(Layer {
                op: Op::ConvT(g), ..
            }) = layers.last()
            else {
                panic!("last layer is a transposed convolution");
            };
            let (h, w) = g.out_size();
            let x = Tensor::zeros([1, g.cout, h, w], (Kind::Float, Device::Cpu));
            let wt = Tensor::zeros([g.cout, g.cin, g.k, g.k], (Kind::Float, Device::Cpu));
            let pad = g.transposed_padding();
            let y = x.conv_transpose2d(&wt, None::<Tensor>, [g.s, g.s], [0, 0], pad, 1, [1, 1]);
            assert_eq!(y.size(), vec![1, 3, cfg.height(), cfg.width()]);
        }
    }

    #[test]
    fn resize_conv_builds_the_transposed_convolutions_output_size() {
        let _g = crate::data::fixture::torch_lock();
        for cfg in [ModelConfig::pilotnet(), ModelConfig::quick()] {
            for g in cfg.decoder_convs().unwrap() {
                let (h, w) = g.out_size();
                let x = Tensor::zeros([1, g.cout, h, w], (Kind::Float, Device::Cpu));
                let wt = Tensor::zeros([g.cin, g.cout, g.k, g.k], (Kind::Float, Device::Cpu));
                let y = resize_conv(&x, &wt, None, g);
                assert_eq!(y.size(), vec![1, g.cin, g.h, g.w], "{g:?}");
            }
        }
    }

    #[test]
    fn timings_and_matmul_rate_are_measured() {
        let _g = crate::data::fixture::torch_lock();
        let cfg = ModelConfig {
            variant: Variant::Quick,
            ..ModelConfig::default()
        };
        for cl in [false, true] {
            let t = layer_timings(&cfg, 2, 2, Device::Cpu, 1, cl).unwrap();
            assert!(t
                .iter()
                .all(|l| l.ms_per_batch > 0.0 && l.gflops.is_finite()));
            // Every transposed convolution, and nothing else, has its resize-conv timing.
            for l in &t {
                assert_eq!(
                    l.resize_conv_ms_per_batch.is_some_and(|v| v > 0.0),
                    l.name.contains("deconv"),
                    "{}",
                    l.name
                );
                assert_eq!(
                    l.phases_ms_per_batch.is_some_and(|v| v > 0.0),
                    l.op.contains("deconv") && !l.op.contains("/1 "),
                    "{}",
                    l.name
                );
            }
            let share: f64 = t.iter().map(|l| l.share).sum();
            assert!((share - 1.0).abs() < 1e-9);
        }
        assert!(matmul_gflops(64, 2, Device::Cpu) > 0.0);
    }

    fn phases_match(cin: i64, cout: i64, k: i64, s: i64, h: i64, w: i64, op: [i64; 2]) {
        let opts = (Kind::Double, Device::Cpu);
        let x = Tensor::randn([2, cin, h, w], opts).set_requires_grad(true);
        let wt = Tensor::randn([cin, cout, k, k], opts).set_requires_grad(true);
        let b = Tensor::randn([cout], opts).set_requires_grad(true);
        let want = x.conv_transpose2d(&wt, Some(&b), [s, s], [0, 0], op, 1, [1, 1]);
        let got = conv_transpose2d_phases(&x, &wt, Some(&b), s, op);
        assert_eq!(got.size(), want.size(), "k {k} s {s} {h}x{w} op {op:?}");
        let err = (&got - &want).abs().max().double_value(&[]);
        assert!(
            err < 1e-10,
            "forward differs by {err} (k {k} s {s} {h}x{w})"
        );
        // The same gradients for a random upstream gradient.
        let g = Tensor::randn(want.size(), opts);
        let grads = |y: &Tensor| {
            Tensor::run_backward(&[(y * &g).sum(Kind::Double)], &[&x, &wt, &b], false, false)
        };
        for (a, e) in grads(&got).iter().zip(grads(&want).iter()) {
            let err = (a - e).abs().max().double_value(&[]);
            assert!(
                err < 1e-10,
                "gradient differs by {err} (k {k} s {s} {h}x{w})"
            );
        }
    }

    #[test]
    fn phases_equal_the_transposed_convolution() {
        let _g = crate::data::fixture::torch_lock();
        // The decoders' own layers (PilotNet and quick) and odd shapes around them.
        phases_match(24, 3, 5, 2, 31, 98, [1, 1]);
        phases_match(16, 3, 5, 2, 14, 46, [1, 1]);
        phases_match(36, 24, 5, 2, 14, 47, [0, 1]);
        phases_match(32, 16, 5, 2, 5, 21, [1, 1]);
        phases_match(4, 2, 3, 2, 4, 5, [0, 1]);
        phases_match(3, 5, 4, 2, 3, 3, [1, 0]);
        phases_match(2, 3, 5, 3, 4, 2, [2, 1]);
        phases_match(3, 2, 3, 1, 5, 4, [0, 0]);
        phases_match(2, 2, 1, 2, 3, 3, [1, 1]);
    }
}
