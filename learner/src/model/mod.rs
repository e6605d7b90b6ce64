//! Neural networks of the method (paper §III, DESIGN §1.9): the PilotNet image encoder z_θ, a
//! decoder p_φ mirroring it, the equivariant maps M_{i→j} for every ordered camera pair, the two
//! non-learned baseline maps (random, translation) and the policy MLP π(Z).
//!
//! Image tensors entering the networks are `[N, 3, H, W]` floats in `[0, 1]` (bytes / 255). The
//! encoder then applies PilotNet's *fixed* normalization layer
//! `x ↦ 2x − 1` (to `[−1, 1]`, no parameters, so it adds nothing to the parameter count), its
//! convolutions (ReLU after each), flattens, and a linear embedding layer to `R^D` (no
//! activation; optionally a parameter-free layer norm over D, `normalize_embedding`, off by
//! default). The decoder is the mirror image:
//! linear `D → C·h·w` + ReLU, transposed convolutions whose output paddings are computed from the
//! encoder's feature sizes so that the output is exactly `H × W` for any admissible input size,
//! and a sigmoid, giving images in `[0, 1]` again.
//!
//! Two variants: `pilotnet` (3×66×200; conv 24, 36, 48 5×5 stride 2, conv 64, 64 3×3; flatten
//! 64×1×18 = 1152) and `quick` (3×32×96; conv 16, 32 5×5 stride 2, conv 48, 48 3×3; flatten
//! 48×1×17 = 816), the small one used for the demo preset and the tests.

pub mod device;
pub mod losses;
pub mod policy;
pub mod warp;

use crate::error::{LearnerError, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// Which encoder architecture.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// NVIDIA PilotNet at 3×66×200 (the paper's encoder).
    #[default]
    Pilotnet,
    /// A smaller, faster network at 3×32×96 (demo and tests).
    Quick,
}

impl Variant {
    /// `(out_channels, kernel, stride)` of each convolution.
    pub fn conv_layers(self) -> &'static [(i64, i64, i64)] {
        match self {
            Variant::Pilotnet => &[(24, 5, 2), (36, 5, 2), (48, 5, 2), (64, 3, 1), (64, 3, 1)],
            Variant::Quick => &[(16, 5, 2), (32, 5, 2), (48, 3, 1), (48, 3, 1)],
        }
    }
    /// Default input `(height, width)`.
    pub fn default_image_size(self) -> (i64, i64) {
        match self {
            Variant::Pilotnet => (66, 200),
            Variant::Quick => (32, 96),
        }
    }
    /// Default embedding size D.
    pub fn default_embedding_dim(self) -> i64 {
        match self {
            Variant::Pilotnet => 128,
            Variant::Quick => 64,
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::Pilotnet => "pilotnet",
            Variant::Quick => "quick",
        }
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Variant {
    type Err = LearnerError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "pilotnet" => Ok(Variant::Pilotnet),
            "quick" => Ok(Variant::Quick),
            o => Err(LearnerError::Config(format!(
                "unknown model variant {o:?} (expected pilotnet or quick)"
            ))),
        }
    }
}

/// Network hyper-parameters. Every field has a default (`#[serde(default)]`); unset sizes take
/// the variant's defaults (see [`Variant`]).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    pub variant: Variant,
    /// Embedding size D (default: pilotnet 128, quick 64).
    pub embedding_dim: Option<i64>,
    /// Input image height (default: pilotnet 66, quick 32).
    pub image_height: Option<i64>,
    /// Input image width (default: pilotnet 200, quick 96).
    pub image_width: Option<i64>,
    /// Hidden width of each equivariant map MLP D → hidden → D (default: 2·D).
    pub map_hidden: Option<i64>,
    /// Maps are residual, `M(z) = z + MLP(z)` (start near the identity). Default true.
    pub map_residual: bool,
    /// Hidden widths of the policy MLP (paper: 100, 50, 10).
    pub policy_hidden: Vec<i64>,
    /// Normalise each embedding (layer norm over D, no parameters). Default false (the paper
    /// has no such layer); it fixes the scale of each embedding, but not a collapse of all
    /// embeddings towards one vector.
    pub normalize_embedding: bool,
    /// Start the decoder's output at the training images' mean image instead of mid-grey
    /// (the paper does not say how its decoder is initialised): its per-pixel output bias is
    /// set to the mean image and its last layer starts at zero, so the untrained decoder draws
    /// the mean image (error / spread 1) and learns only what differs from it. Default true.
    pub decoder_mean_init: bool,
    /// With `decoder_mean_init`, the decoder's last layer starts at this multiple of its
    /// default (Kaiming-uniform) weights instead of zero (default 0: the untrained decoder
    /// draws exactly the mean image). With zero weights no reconstruction gradient passes the
    /// last layer at the first step (not in the paper, which does not say how its decoder
    /// starts). Measured on flight's city data (2026-12-24, README): at 0.1 the decoder ends at
    /// 0.63 of the images' spread against 0.62, and the slow first epochs stay.
    pub decoder_last_init: f64,
    /// Mirrors of the encoder's last convolutions that the decoder leaves out (default 0: it
    /// mirrors every one, as the paper's). With `n` its first layer draws, from the embedding,
    /// the feature maps that the encoder's last `n` convolutions take in: the quick encoder ends
    /// at 1 × 17, so a mirror has to grow every image row out of one (not in the paper).
    pub decoder_skips: usize,
    /// The decoder's last activation: `sigmoid` (default) or `linear` (not in the paper).
    pub decoder_output: DecoderOutput,
}

/// How the decoder's last layer turns into pixels.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum DecoderOutput {
    /// `sigmoid(conv + bias)`: images in `(0, 1)`. A pixel near 0 or 1 sits where the sigmoid
    /// is flat, so its error reaches the weights scaled by `σ'` (0.05 at 0.95 against 0.25 at
    /// 0.5): saturated colours are learned slowest.
    #[default]
    Sigmoid,
    /// `conv + bias`, unbounded, the error reaching every pixel's weights alike; clamped to
    /// `[0, 1]` only where images are shown. Measured on the flying city data (2026-12-24,
    /// README): decoder error / spread 0.66 against the sigmoid's 0.64, so the flat ends of the
    /// sigmoid are not what holds that decoder back.
    Linear,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            variant: Variant::Pilotnet,
            embedding_dim: None,
            image_height: None,
            image_width: None,
            map_hidden: None,
            map_residual: true,
            policy_hidden: vec![100, 50, 10],
            normalize_embedding: false,
            decoder_mean_init: true,
            decoder_last_init: 0.0,
            decoder_skips: 0,
            decoder_output: DecoderOutput::Sigmoid,
        }
    }
}

impl ModelConfig {
    /// The paper's PilotNet at 66×200.
    pub fn pilotnet() -> Self {
        Self::default()
    }
    /// The quick variant at 32×96.
    pub fn quick() -> Self {
        Self {
            variant: Variant::Quick,
            ..Self::default()
        }
    }
    pub fn height(&self) -> i64 {
        self.image_height
            .unwrap_or(self.variant.default_image_size().0)
    }
    pub fn width(&self) -> i64 {
        self.image_width
            .unwrap_or(self.variant.default_image_size().1)
    }
    pub fn embedding(&self) -> i64 {
        self.embedding_dim
            .unwrap_or(self.variant.default_embedding_dim())
    }
    pub fn map_hidden_dim(&self) -> i64 {
        self.map_hidden.unwrap_or(2 * self.embedding())
    }
    /// Spatial sizes `(h, w)` before each conv and after the last: `len = layers + 1`.
    pub fn feature_sizes(&self) -> Result<Vec<(i64, i64)>> {
        let mut sizes = vec![(self.height(), self.width())];
        for &(_, k, s) in self.variant.conv_layers() {
            let (h, w) = *sizes.last().expect("sizes starts non-empty");
            if h < k || w < k {
                return Err(LearnerError::Config(format!(
                    "image {}x{} too small for the {} encoder",
                    self.height(),
                    self.width(),
                    self.variant
                )));
            }
            sizes.push(((h - k) / s + 1, (w - k) / s + 1));
        }
        Ok(sizes)
    }
    /// The encoder's convolutions in order, each with the size it sees; the decoder inverts
    /// them in reverse order.
    pub fn encoder_convs(&self) -> Result<Vec<ConvGeom>> {
        let sizes = self.feature_sizes()?;
        let mut cin = 3;
        Ok(self
            .variant
            .conv_layers()
            .iter()
            .zip(&sizes)
            .map(|(&(cout, k, s), &(h, w))| {
                let g = ConvGeom {
                    cin,
                    cout,
                    k,
                    s,
                    h,
                    w,
                };
                cin = cout;
                g
            })
            .collect())
    }
    /// The encoder convolutions that the decoder inverts, in the encoder's order (all but the
    /// last `decoder_skips`).
    pub fn decoder_convs(&self) -> Result<Vec<ConvGeom>> {
        let mut convs = self.encoder_convs()?;
        if self.decoder_skips >= convs.len() {
            return Err(LearnerError::Config(format!(
                "model.decoder_skips = {} leaves the decoder no layer (the {} encoder has {} convolutions)",
                self.decoder_skips,
                self.variant,
                convs.len()
            )));
        }
        convs.truncate(convs.len() - self.decoder_skips);
        Ok(convs)
    }
    /// Channels × height × width of the feature maps the decoder starts from.
    pub fn decoder_start(&self) -> Result<[i64; 3]> {
        let convs = self.decoder_convs()?;
        let last = convs.last().expect("decoder_convs keeps at least one");
        let (h, w) = last.out_size();
        Ok([last.cout, h, w])
    }
    /// Channels × height × width of the flattened conv output (1152 for PilotNet at 66×200).
    pub fn flat_dim(&self) -> Result<i64> {
        let (h, w) = *self.feature_sizes()?.last().expect("non-empty");
        let c = self.variant.conv_layers().last().expect("non-empty").0;
        Ok(c * h * w)
    }
    /// `layers` (`None`: all) as a count of the encoder's first convolutions, checked to be
    /// 1 to their number: where `representation.warp_layer` puts the feature maps' maps.
    pub fn conv_prefix(&self, layers: Option<usize>) -> Result<usize> {
        let n = self.variant.conv_layers().len();
        let k = layers.unwrap_or(n);
        if (1..=n).contains(&k) {
            Ok(k)
        } else {
            Err(LearnerError::Config(format!(
                "representation.warp_layer = {k}: the {} encoder has convolutions 1 to {n}",
                self.variant
            )))
        }
    }

    /// Checks that the configuration describes a buildable network.
    pub fn validate(&self) -> Result<()> {
        self.feature_sizes()?;
        self.decoder_convs()?;
        if self.embedding() < 1 || self.map_hidden_dim() < 1 {
            return Err(LearnerError::Config(
                "embedding and map sizes must be ≥ 1".into(),
            ));
        }
        if self.policy_hidden.iter().any(|&h| h < 1) {
            return Err(LearnerError::Config(
                "policy hidden widths must be ≥ 1".into(),
            ));
        }
        Ok(())
    }
    /// Bytes of one H×W×3 image at the model's input size.
    pub fn image_bytes(&self) -> usize {
        (self.height() * self.width() * 3) as usize
    }
}

/// One unpadded convolution: `cin → cout`, `k × k` kernel, stride `s`, on an `h × w` input.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct ConvGeom {
    pub cin: i64,
    pub cout: i64,
    pub k: i64,
    pub s: i64,
    pub h: i64,
    pub w: i64,
}

impl ConvGeom {
    /// Output `(h, w)`.
    pub fn out_size(&self) -> (i64, i64) {
        (
            (self.h - self.k) / self.s + 1,
            (self.w - self.k) / self.s + 1,
        )
    }
    /// Output padding of the transposed convolution that maps this one's output back to
    /// exactly its input size. The convolution floors `(h - k) / s`, so the remainder is in
    /// `[0, s)`: always a valid padding.
    pub fn transposed_padding(&self) -> [i64; 2] {
        let (ho, wo) = self.out_size();
        [
            self.h - ((ho - 1) * self.s + self.k),
            self.w - ((wo - 1) * self.s + self.k),
        ]
    }
}

/// RGB8 HWC images of `w × h` → the encoder's input already in PilotNet's `[−1, 1]` (what
/// [`Encoder::forward_signed`] takes): `[n, 3, H, W]` on `device`, laid out channels-last, the
/// images' own order. Inference takes this path: oneDNN's convolutions run on channels-last
/// input without reordering it, and on the CPU the bytes are converted in one pass here instead
/// of four tensor passes (permute, to float, / 255, 2x − 1). PilotNet at b = 16, 2 threads:
/// 0.88–0.93 of the time of `[0, 1]` NCHW input (README, Speed).
pub fn images_to_signed_tensor(
    images: &[&[u8]],
    h: usize,
    w: usize,
    device: Device,
) -> Result<Tensor> {
    let len = h * w * 3;
    if let Some((k, im)) = images.iter().enumerate().find(|(_, im)| im.len() != len) {
        return Err(LearnerError::Shape(format!(
            "image {k} has {} bytes, expected {w}x{h}x3",
            im.len()
        )));
    }
    let shape = [images.len() as i64, h as i64, w as i64, 3];
    if device != Device::Cpu {
        // One byte per pixel channel crosses to the device; it converts there (the permuted
        // view keeps the channels-last strides).
        let bytes = Tensor::from_slice(&images.concat()).view(shape);
        return Ok(u8_hwc_to_float(&bytes, device) * 2.0 - 1.0);
    }
    let mut f = Vec::with_capacity(images.len() * len);
    for im in images {
        f.extend(im.iter().map(|&b| f32::from(b) * (2.0 / 255.0) - 1.0));
    }
    Ok(Tensor::from_slice(&f).view(shape).permute([0, 3, 1, 2]))
}

/// `[..., H, W, 3]` u8 → `[..., 3, H, W]` float in `[0, 1]` on `device` (the byte transfer happens
/// before the conversion, so a GPU receives 1 byte per pixel channel).
pub(crate) fn u8_hwc_to_float(t: &Tensor, device: Device) -> Tensor {
    let d = t.dim() as i64;
    let mut perm: Vec<i64> = (0..d - 3).collect();
    perm.extend([d - 1, d - 3, d - 2]);
    t.to_device(device)
        .permute(perm.as_slice())
        .to_kind(Kind::Float)
        / 255.0
}

/// The image encoder z_θ.
#[derive(Debug)]
pub struct Encoder {
    convs: Vec<nn::Conv2D>,
    embed: nn::Linear,
    normalize: bool,
    dim: i64,
}

impl Encoder {
    pub fn new(p: &nn::Path, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate()?;
        let mut convs = Vec::new();
        let mut cin = 3;
        for (i, &(c, k, s)) in cfg.variant.conv_layers().iter().enumerate() {
            let conf = nn::ConvConfig {
                stride: s,
                ..Default::default()
            };
            convs.push(nn::conv2d(p / format!("conv{i}"), cin, c, k, conf));
            cin = c;
        }
        let embed = nn::linear(
            p / "embed",
            cfg.flat_dim()?,
            cfg.embedding(),
            Default::default(),
        );
        Ok(Self {
            convs,
            embed,
            normalize: cfg.normalize_embedding,
            dim: cfg.embedding(),
        })
    }

    /// The last convolution's feature maps, `[N, C, h, w]`.
    pub fn conv_features(&self, x: &Tensor) -> Tensor {
        self.features_through(x, self.convs.len())
    }

    /// The feature maps `[N, C, h, w]` after the first `layers` convolutions (all of them for
    /// `layers` ≥ their number).
    pub fn features_through(&self, x: &Tensor, layers: usize) -> Tensor {
        // The fixed PilotNet normalization to [-1, 1].
        self.signed_features_through(&(x * 2.0 - 1.0), layers)
    }

    /// [`Self::features_through`] for input already in `[−1, 1]`.
    fn signed_features_through(&self, x: &Tensor, layers: usize) -> Tensor {
        let mut h = x.shallow_clone();
        for c in self.convs.iter().take(layers) {
            // In place: the convolution's backward needs its input, not its output.
            h = c.forward(&h).relu_();
        }
        h
    }

    /// Feature maps `[N, C, h, w]` after the first `layers` convolutions (of
    /// [`Self::features_through`], or transformed like them) → embeddings `[N, D]`: the
    /// remaining convolutions, then [`Self::embed_features`].
    pub fn embed_from(&self, f: &Tensor, layers: usize) -> Tensor {
        let mut h = f.shallow_clone();
        for c in self.convs.iter().skip(layers) {
            h = c.forward(&h).relu();
        }
        self.embed_features(&h)
    }

    /// Feature maps `[N, C, h, w]` (of [`Self::conv_features`], or transformed like them) →
    /// embeddings `[N, D]`: the embedding layer and the optional normalisation.
    pub fn embed_features(&self, f: &Tensor) -> Tensor {
        let z = self.embed.forward(&f.flatten(1, -1));
        if self.normalize {
            z.layer_norm([self.dim], None::<Tensor>, None::<Tensor>, 1e-5, false)
        } else {
            z
        }
    }

    /// `[N, 3, H, W]` in `[0, 1]` → embeddings `[N, D]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.embed_features(&self.conv_features(x))
    }

    /// `[N, 3, H, W]` already in `[−1, 1]` (of [`images_to_signed_tensor`]) → embeddings `[N, D]`.
    pub fn forward_signed(&self, x: &Tensor) -> Tensor {
        self.embed_features(&self.signed_features_through(x, self.convs.len()))
    }

    /// Every trainable tensor of the encoder (handles to the same variables).
    pub fn parameters(&self) -> Vec<Tensor> {
        let layers = self
            .convs
            .iter()
            .map(|c| (&c.ws, c.bs.as_ref()))
            .chain(std::iter::once((&self.embed.ws, self.embed.bs.as_ref())));
        layers
            .flat_map(|(w, b)| {
                std::iter::once(w.shallow_clone()).chain(b.map(|b| b.shallow_clone()))
            })
            .collect()
    }

    /// Parameters of the convolutions only (not the embedding layer).
    pub fn conv_parameter_count(&self) -> i64 {
        self.convs
            .iter()
            .map(|c| c.ws.numel() as i64 + c.bs.as_ref().map_or(0, |b| b.numel() as i64))
            .sum()
    }
}

#[derive(Debug)]
struct ConvT {
    ws: Tensor,
    bs: Tensor,
    stride: i64,
    output_padding: [i64; 2],
}

/// The image decoder p_φ, mirroring the encoder, plus a learned per-pixel output bias (in
/// logit space, before the sigmoid): the mean image, when initialised from data, so the
/// convolutions only have to draw what differs from it.
#[derive(Debug)]
pub struct Decoder {
    fc: nn::Linear,
    start: [i64; 3],
    layers: Vec<ConvT>,
    image_bias: Tensor,
    output: DecoderOutput,
    last_init: f64,
}

impl Decoder {
    pub fn new(p: &nn::Path, cfg: &ModelConfig) -> Result<Self> {
        let convs = cfg.decoder_convs()?;
        let start = cfg.decoder_start()?;
        let fc = nn::linear(
            p / "fc",
            cfg.embedding(),
            start.iter().product(),
            Default::default(),
        );
        // Layer l of the decoder inverts encoder conv (n-1-l).
        let layers = convs
            .iter()
            .rev()
            .enumerate()
            .map(|(l, g)| {
                let q = p / format!("deconv{l}");
                let ws = q.var(
                    "weight",
                    &[g.cout, g.cin, g.k, g.k],
                    nn::init::DEFAULT_KAIMING_UNIFORM,
                );
                let bs = q.var("bias", &[g.cin], nn::Init::Const(0.0));
                ConvT {
                    ws,
                    bs,
                    stride: g.s,
                    output_padding: g.transposed_padding(),
                }
            })
            .collect();
        let image_bias = p.var(
            "image_bias",
            &[3, cfg.height(), cfg.width()],
            nn::Init::Const(0.0),
        );
        Ok(Self {
            fc,
            start,
            layers,
            image_bias,
            output: cfg.decoder_output,
            last_init: cfg.decoder_last_init,
        })
    }

    /// Starts the decoder at `mean` (`[3, H, W]` in `[0, 1]`, the training images' mean):
    /// the per-pixel bias becomes its logit and the last layer's bias zero and its weights zero
    /// (or `model.decoder_last_init` times their initial draw), so the untrained decoder draws
    /// exactly (or nearly) the mean image whatever the embedding. Measured on the
    /// quick ground dataset with L_rc alone: a random last layer on a mean-colour bias started
    /// at 2.1× the images' spread and needed ~300 Adam steps just to get back to 1.
    pub fn set_output_mean(&mut self, mean: &Tensor) {
        let bias = match self.output {
            DecoderOutput::Sigmoid => mean.clamp(1e-3, 1.0 - 1e-3).logit(None),
            DecoderOutput::Linear => mean.shallow_clone(),
        };
        tch::no_grad(|| {
            self.image_bias.copy_(
                &bias
                    .to_kind(Kind::Float)
                    .to_device(self.image_bias.device()),
            );
            if let Some(last) = self.layers.last_mut() {
                // zero_ (not a product with 0) keeps the default's weights +0.0 as before.
                let _ = if self.last_init == 0.0 {
                    last.ws.zero_()
                } else {
                    last.ws.g_mul_scalar_(self.last_init)
                };
                let _ = last.bs.zero_();
            }
        });
    }

    /// Embeddings `[N, D]` → images `[N, 3, H, W]`: in `(0, 1)` with the sigmoid output,
    /// unbounded with the linear one.
    pub fn forward(&self, z: &Tensor) -> Tensor {
        let n = z.size()[0];
        let mut h =
            self.fc
                .forward(z)
                .relu()
                .view([n, self.start[0], self.start[1], self.start[2]]);
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = h.conv_transpose2d(
                &l.ws,
                Some(&l.bs),
                [l.stride, l.stride],
                [0, 0],
                l.output_padding,
                1,
                [1, 1],
            );
            h = if i == last {
                let h = h + &self.image_bias;
                match self.output {
                    DecoderOutput::Sigmoid => h.sigmoid(),
                    DecoderOutput::Linear => h,
                }
            } else {
                h.relu()
            };
        }
        h
    }
}

/// One learned equivariant map M_{i→j}: an MLP D → hidden → D, optionally residual.
#[derive(Debug)]
pub struct EquivariantMap {
    l1: nn::Linear,
    l2: nn::Linear,
    residual: bool,
}

impl EquivariantMap {
    pub fn new(p: &nn::Path, cfg: &ModelConfig) -> Self {
        let d = cfg.embedding();
        let h = cfg.map_hidden_dim();
        // A residual map starts as the identity (output layer zero-initialised): nearby
        // viewpoints have similar embeddings, and the map need only learn the difference.
        let out_init = if cfg.map_residual {
            nn::LinearConfig {
                ws_init: nn::Init::Const(0.0),
                bs_init: Some(nn::Init::Const(0.0)),
                bias: true,
            }
        } else {
            Default::default()
        };
        Self {
            l1: nn::linear(p / "l1", d, h, Default::default()),
            l2: nn::linear(p / "l2", h, d, out_init),
            residual: cfg.map_residual,
        }
    }
    pub fn forward(&self, z: &Tensor) -> Tensor {
        let y = self.l2.forward(&self.l1.forward(z).relu());
        if self.residual {
            z + y
        } else {
            y
        }
    }
}

/// Something that predicts the embedding of camera `to` from the embedding of camera `from`.
pub trait EmbeddingMap {
    /// `z: [N, D]` of camera `from` → `[N, D]` predicted for camera `to`.
    fn map(&self, z: &Tensor, from: usize, to: usize) -> Tensor;
}

/// A fixed random linear map per ordered camera pair, `Z' = W Z` with `W ~ N(0, 1/D)` drawn from a
/// seeded ChaCha stream (frozen; the no-equivariance baseline).
#[derive(Debug)]
pub struct RandomMap {
    n_cams: usize,
    /// `[n_cams * n_cams]`, `None` on the diagonal; each `[D, D]` (already transposed).
    weights: Vec<Option<Tensor>>,
}

impl RandomMap {
    pub fn new(n_cams: usize, dim: i64, seed: u64, device: Device) -> Self {
        use rand_distr_normal as nd;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let std = 1.0 / (dim as f64).sqrt();
        let mut weights = Vec::with_capacity(n_cams * n_cams);
        for i in 0..n_cams {
            for j in 0..n_cams {
                if i == j {
                    weights.push(None);
                    continue;
                }
                let v: Vec<f32> = (0..dim * dim)
                    .map(|_| (nd::sample(&mut rng) * std) as f32)
                    .collect();
                weights.push(Some(Tensor::from_slice(&v).view([dim, dim]).to(device)));
            }
        }
        Self { n_cams, weights }
    }
}

impl EmbeddingMap for RandomMap {
    fn map(&self, z: &Tensor, from: usize, to: usize) -> Tensor {
        match &self.weights[from * self.n_cams + to] {
            Some(w) => z.matmul(w),
            None => z.shallow_clone(),
        }
    }
}

/// Standard normal sampling without pulling in `rand_distr` (Box–Muller on the ChaCha stream).
mod rand_distr_normal {
    use rand::Rng;
    pub fn sample<R: Rng>(rng: &mut R) -> f64 {
        let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = rng.gen::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// `M_{i→j}(Z) = Z + (Δ_j − Δ_i)` where `Δ_k` is the training-set mean of `Z_k − Z_c` (so from the
/// center camera it is exactly `Z + Δ_j`): a constant translation in embedding space.
#[derive(Debug)]
pub struct TranslationMap {
    /// `[n_cams, D]`, row k = mean(Z_k − Z_center); the center's row is zero.
    pub deltas: Tensor,
}

impl TranslationMap {
    /// From embeddings `[N, n_cams, D]` of the training set.
    pub fn fit(z: &Tensor, center: usize) -> Self {
        let zc = z.select(1, center as i64).unsqueeze(1);
        let deltas = (z - zc).mean_dim(0, false, Kind::Float);
        Self { deltas }
    }
}

impl EmbeddingMap for TranslationMap {
    fn map(&self, z: &Tensor, from: usize, to: usize) -> Tensor {
        let d = self.deltas.select(0, to as i64) - self.deltas.select(0, from as i64);
        z + d.to_device(z.device())
    }
}

/// Per-dimension mean and spread of one camera's embeddings `[N, D]` over a dataset: how a
/// theme places the embeddings, measurable from the center camera alone. Optionally also the
/// square roots of its (shrunk) covariance, so that an [`AlignedMap`] can match correlations
/// between dimensions too (CORAL, Sun, Feng & Saenko 2016).
#[derive(Debug)]
pub struct EmbeddingMoments {
    pub mean: Tensor,
    pub std: Tensor,
    pub covariance: Option<CovarianceRoots>,
    /// Mean distance between the embeddings of consecutive steps of one episode: how far this
    /// camera's embedding moves while the vehicle moves on by one step, a yardstick of the
    /// encoder's sensitivity to camera translation in this theme (`train::setups::motion_yardstick`).
    pub motion: Option<f64>,
    /// An orthonormal basis `[D, k]` of the principal directions that hold a given share of
    /// these embeddings' variance ([`Self::with_subspace`]): where an [`AlignedMap`] into this
    /// theme keeps its predicted shifts.
    pub subspace: Option<Tensor>,
    /// How an [`AlignedMap`] into this theme gives the carried shift its length.
    pub length: ShiftLength,
}

/// Where the length of a carried shift comes from ([`AlignedMap`]). A theme's per-dimension
/// spread over a dataset measures how varied its scenes are as much as how far its cameras
/// stand apart, and which of the two it measures changes with the routes a dataset holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ShiftLength {
    /// Scaled per dimension by the target's spread over the source's (`center-moments`).
    #[default]
    Spread,
    /// As the map predicts it at the source's mean: the embedding moved by the difference of
    /// the means alone (`center-mean`).
    AtSourceMean,
    /// The spread-carried shift's direction, with the length of the shift the map predicts
    /// applied where the target embedding lies, unmoved (`center-direction`).
    InPlace,
}

/// The leading principal directions of `z` (`[N, D]`) holding at least `share` of its
/// variance (at least one), as the columns of `[D, k]`.
pub fn principal_subspace(z: &Tensor, share: f64) -> Result<Tensor> {
    tch::no_grad(|| {
        let z = z.to_kind(Kind::Double);
        let centred = &z - z.mean_dim(0, true, Kind::Double);
        let (_, s, v) = centred.f_svd(true, true)?;
        let var = Vec::<f64>::try_from(s.square())?;
        let total: f64 = var.iter().sum::<f64>().max(1e-300);
        let mut k = 0;
        let mut held = 0.0;
        while k < var.len() && held / total < share {
            held += var[k];
            k += 1;
        }
        Ok(v.narrow(1, 0, k.max(1) as i64).to_kind(Kind::Float))
    })
}

/// `p` (`[N, D]`, predicted from `z`) with its shift from `z` kept in the span of `basis`'s
/// columns (`[D, k]`, orthonormal): `z + (p − z)·V·Vᵀ`.
pub fn shift_in_subspace(z: &Tensor, p: &Tensor, basis: &Tensor) -> Tensor {
    let v = basis.to_device(z.device());
    z + (p - z).matmul(&v).matmul(&v.tr())
}

/// `C^{1/2}` and `C^{-1/2}` of a covariance `[D, D]` (both symmetric).
#[derive(Debug)]
pub struct CovarianceRoots {
    pub sqrt: Tensor,
    pub inv_sqrt: Tensor,
}

/// Shrinkage of a fitted covariance towards its mean eigenvalue: `(1 − α)·C + α·tr(C)/D·I`.
/// Layer-normalised embeddings have an exactly singular covariance (each embedding's
/// dimensions sum to zero), and its smallest eigenvalues are estimated worst; chosen once,
/// before any measurement.
pub const COVARIANCE_SHRINKAGE: f64 = 0.05;

impl EmbeddingMoments {
    pub fn fit(z: &Tensor) -> Self {
        tch::no_grad(|| Self {
            mean: z.mean_dim(0, false, Kind::Float),
            // A dimension constant over the data would divide by zero when standardised.
            std: z
                .std_dim(0i64, false, false)
                .clamp_min(1e-6)
                .to_kind(Kind::Float),
            covariance: None,
            motion: None,
            subspace: None,
            length: ShiftLength::Spread,
        })
    }

    /// The same with the principal subspace of `z` (`[N, D]`, the embeddings these moments
    /// were fitted to) holding at least `share` of its variance. Another camera's view of a
    /// scene is a view the center camera could have had, so its embedding lies where center
    /// embeddings do; a shift out of that subspace is an error of the map (and one a policy
    /// head can key on instead of the real shift).
    pub fn with_subspace(mut self, z: &Tensor, share: f64) -> Result<Self> {
        self.subspace = Some(principal_subspace(z, share)?);
        Ok(self)
    }

    /// [`Self::fit`] and the roots of the covariance, shrunk by [`COVARIANCE_SHRINKAGE`].
    pub fn fit_with_covariance(z: &Tensor) -> Self {
        let mut m = Self::fit(z);
        m.covariance = Some(tch::no_grad(|| {
            let z = z.to_kind(Kind::Double);
            let (n, d) = (z.size()[0], z.size()[1]);
            let centred = &z - z.mean_dim(0, true, Kind::Double);
            let cov = centred.tr().matmul(&centred) / (n.max(2) - 1) as f64;
            let level = cov.trace().double_value(&[]) / d as f64;
            let eye = Tensor::eye(d, (Kind::Double, z.device()));
            let shrunk = cov * (1.0 - COVARIANCE_SHRINKAGE)
                + eye * (COVARIANCE_SHRINKAGE * level).max(1e-12);
            let (eigenvalues, vectors) = shrunk.linalg_eigh("L");
            let root = |e: Tensor| (&vectors * e.unsqueeze(0)).matmul(&vectors.tr());
            // The shrinkage keeps every eigenvalue ≥ α·tr/D > 0; the clamp only guards rounding.
            let e = eigenvalues.clamp_min(1e-12);
            CovarianceRoots {
                sqrt: root(e.sqrt()).to_kind(Kind::Float),
                inv_sqrt: root(e.rsqrt()).to_kind(Kind::Float),
            }
        }));
        m
    }
}

/// A map fitted in one theme, used in another by matching the center camera's embedding
/// moments: an embedding of the target theme is standardised with the target's moments and
/// placed at the source's, mapped there, and the prediction brought back the same way. It needs
/// nothing of the target theme but its center camera, the one camera the method assumes was
/// mounted there; where source and target moments are equal it is the map itself.
///
/// What the target's moments carry decides the transfer:
/// - its covariance roots (and the source's): whitening and colouring
///   (`(z − μ_t)·C_t^{-1/2}·C_s^{1/2} + μ_s`, and its inverse on the way back), which matches the
///   correlations as well;
/// - its motion yardstick (and the source's): the embedding is placed at the source per
///   dimension, and the shift the map predicts there is added to the embedding as it is, scaled
///   by `motion_t / motion_s`: its direction from the source's frame, its length by how far the
///   target theme's embeddings move per step of motion against the source theme's;
/// - its [`ShiftLength`]: how long the carried shift is;
/// - none of these: per dimension both ways.
pub struct AlignedMap<'a> {
    pub inner: &'a dyn EmbeddingMap,
    pub source: &'a EmbeddingMoments,
    pub target: &'a EmbeddingMoments,
}

impl AlignedMap<'_> {
    fn carry(&self, z: &Tensor, from: usize, to: usize) -> Tensor {
        let d = z.device();
        let (ms, mt) = (self.source.mean.to_device(d), self.target.mean.to_device(d));
        if let (Some(cs), Some(ct)) = (&self.source.covariance, &self.target.covariance) {
            let there = ct.inv_sqrt.to_device(d).matmul(&cs.sqrt.to_device(d));
            let back = cs.inv_sqrt.to_device(d).matmul(&ct.sqrt.to_device(d));
            let p = self.inner.map(&((z - &mt).matmul(&there) + &ms), from, to);
            return (p - ms).matmul(&back) + mt;
        }
        if self.target.length == ShiftLength::AtSourceMean {
            let at_source = z - &mt + &ms;
            return self.inner.map(&at_source, from, to) - ms + mt;
        }
        let (ss, st) = (self.source.std.to_device(d), self.target.std.to_device(d));
        let at_source = (z - &mt) / &st * &ss + &ms;
        let p = self.inner.map(&at_source, from, to);
        if let (Some(source), Some(target)) = (self.source.motion, self.target.motion) {
            return z + (p - at_source) * (target / source.max(1e-12));
        }
        let carried = (p - ms) / ss * st + mt;
        if self.target.length == ShiftLength::InPlace {
            let norm = |t: &Tensor| t.norm_scalaropt_dim(2, [-1i64].as_slice(), true);
            let shift = &carried - z;
            let own = norm(&(self.inner.map(z, from, to) - z));
            // An unmoved carried shift has no direction to give a length to.
            return z + &shift * own / norm(&shift).clamp_min(1e-12);
        }
        carried
    }
}

impl EmbeddingMap for AlignedMap<'_> {
    fn map(&self, z: &Tensor, from: usize, to: usize) -> Tensor {
        let p = self.carry(z, from, to);
        match &self.target.subspace {
            Some(basis) => shift_in_subspace(z, &p, basis),
            None => p,
        }
    }
}

/// The policy MLP π: D → 100 → 50 → 10 → n_actions (ReLU between, linear output), between a
/// fixed centring of its input and a fixed scaling of its output. Both are statistics saved
/// with the weights, never trained.
///
/// - Input: embeddings sit wherever representation learning left them (a mean |z| of 2.4 for
///   flying), so a fresh head starts with outputs far off and the few hundred steps of policy
///   training went into removing that offset: flying heads ended worse than predicting the
///   mean. Subtracting the training rows' mean fixes it. Scaling each dimension as well was
///   tried and made ground policies worse (it lifts low-variance dimensions to the scale of the
///   informative ones).
/// - Output: action components can differ by an order of magnitude (flying: δyaw within
///   ±0.1 rad, δz within ±1 m), and a plain MSE then all but ignores the small one. The head
///   learns actions in units of each action's declared half-range, i.e. in [−1, 1], the
///   convention the ground family's steering already uses.
#[derive(Debug)]
pub struct PolicyNet {
    layers: Vec<nn::Linear>,
    in_mean: Tensor,
    out_offset: Tensor,
    out_scale: Tensor,
}

impl PolicyNet {
    pub fn new(p: &nn::Path, in_dim: i64, hidden: &[i64], n_actions: i64) -> Self {
        let mut layers = Vec::new();
        let mut d = in_dim;
        for (i, &h) in hidden.iter().chain(std::iter::once(&n_actions)).enumerate() {
            layers.push(nn::linear(p / format!("fc{i}"), d, h, Default::default()));
            d = h;
        }
        Self {
            layers,
            in_mean: p.zeros_no_train("in_mean", &[in_dim]),
            out_offset: p.zeros_no_train("out_offset", &[n_actions]),
            out_scale: p.ones_no_train("out_scale", &[n_actions]),
        }
    }

    pub fn device(&self) -> Device {
        self.in_mean.device()
    }

    /// Sets the input centring from the embeddings the head is trained on (`[N, D]`).
    pub fn fit_input(&mut self, z: &Tensor) {
        tch::no_grad(|| {
            let z = z.to_device(self.in_mean.device()).to_kind(Kind::Float);
            self.in_mean.copy_(&z.mean_dim(0i64, false, Kind::Float));
        });
    }

    /// Sets the output scaling from each action's declared `(min, max)`.
    pub fn set_action_ranges(&mut self, ranges: &[(f32, f32)]) -> Result<()> {
        if ranges.len() as i64 != self.out_scale.size()[0] {
            return Err(LearnerError::Config(format!(
                "{} action ranges for a head with {} outputs",
                ranges.len(),
                self.out_scale.size()[0]
            )));
        }
        let offset: Vec<f32> = ranges.iter().map(|&(lo, hi)| 0.5 * (lo + hi)).collect();
        let scale: Vec<f32> = ranges
            .iter()
            .map(|&(lo, hi)| {
                let h = 0.5 * (hi - lo);
                if h.is_finite() && h > 0.0 {
                    h
                } else {
                    1.0
                }
            })
            .collect();
        let dev = self.out_scale.device();
        tch::no_grad(|| {
            self.out_offset
                .copy_(&Tensor::from_slice(&offset).to_device(dev));
            self.out_scale
                .copy_(&Tensor::from_slice(&scale).to_device(dev));
        });
        Ok(())
    }

    /// The head's output in normalised action units (what the policy loss is computed on).
    pub fn forward_normalized(&self, z: &Tensor) -> Tensor {
        let mut h = z - &self.in_mean;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            if i != last {
                h = h.relu();
            }
        }
        h
    }

    /// Actions in their own units.
    pub fn forward(&self, z: &Tensor) -> Tensor {
        self.forward_normalized(z) * &self.out_scale + &self.out_offset
    }

    /// `actions` (`[N, n_actions]`, own units) in the head's normalised units.
    pub fn normalize_actions(&self, actions: &Tensor) -> Tensor {
        (actions - &self.out_offset) / &self.out_scale
    }

    pub fn parameter_count(&self) -> i64 {
        self.layers
            .iter()
            .map(|l| l.ws.numel() as i64 + l.bs.as_ref().map_or(0, |b| b.numel() as i64))
            .sum()
    }
}

/// Encoder, decoder and the maps of every ordered camera pair, in one [`nn::VarStore`] (variables
/// `encoder.*`, `decoder.*`, `maps.m{i}_{j}.*`), trained jointly by representation learning.
pub struct RepresentationModel {
    pub vs: nn::VarStore,
    pub cfg: ModelConfig,
    pub n_cams: usize,
    pub encoder: Encoder,
    pub decoder: Decoder,
    /// `n_cams * n_cams` entries, `None` on the diagonal.
    maps: Vec<Option<EquivariantMap>>,
    /// The translation baseline, fitted on the data the learned maps were trained on (see
    /// [`Self::fit_translation`]); not a trained variable, so not in [`Self::vs`].
    translation: Option<TranslationMap>,
    /// The center camera's embedding moments on that same data, for [`AlignedMap`].
    center_moments: Option<EmbeddingMoments>,
    /// Maps on the feature maps out of the center camera, when fitted
    /// (`train::fit_feature_warp`); in a store of their own, so the model's files stay as
    /// they were.
    warp: Option<warp::FeatureWarp>,
}

impl fmt::Debug for RepresentationModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RepresentationModel")
            .field("cfg", &self.cfg)
            .field("n_cams", &self.n_cams)
            .finish_non_exhaustive()
    }
}

fn map_name(i: usize, j: usize) -> String {
    format!("m{i}_{j}")
}

impl RepresentationModel {
    /// A freshly initialised model. Initialisation draws from torch's global RNG: call
    /// `tch::manual_seed` first for reproducible weights.
    pub fn new(cfg: &ModelConfig, n_cams: usize, device: Device) -> Result<Self> {
        if n_cams < 2 {
            return Err(LearnerError::Config(format!(
                "representation learning needs ≥ 2 cameras, got {n_cams}"
            )));
        }
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let encoder = Encoder::new(&(&root / "encoder"), cfg)?;
        let decoder = Decoder::new(&(&root / "decoder"), cfg)?;
        let mut maps = Vec::new();
        for i in 0..n_cams {
            for j in 0..n_cams {
                maps.push(
                    (i != j).then(|| EquivariantMap::new(&(&root / "maps" / map_name(i, j)), cfg)),
                );
            }
        }
        Ok(Self {
            vs,
            cfg: cfg.clone(),
            n_cams,
            encoder,
            decoder,
            maps,
            translation: None,
            center_moments: None,
            warp: None,
        })
    }

    /// Fits the translation baseline to `z` (`[N, n_cams, D]`, this model's embeddings of the
    /// data its maps were trained on). Fitted anywhere else, on the policy's own multi-camera
    /// data for instance, it would know the shift of cameras the method assumes were never
    /// mounted there, and stop being a baseline of the same information.
    /// The center camera's embedding moments on the same data are kept with it.
    pub fn fit_translation(&mut self, z: &Tensor, center: usize) {
        self.translation = Some(TranslationMap::fit(z, center));
        self.center_moments = Some(EmbeddingMoments::fit_with_covariance(
            &z.select(1, center as i64),
        ));
    }

    /// Records the center camera's motion yardstick on the data of [`Self::fit_translation`]
    /// (which it must follow; `train::fit_translation_on` does both).
    pub fn set_center_motion(&mut self, motion: Option<f64>) {
        if let Some(m) = self.center_moments.as_mut() {
            m.motion = motion;
        }
    }

    /// Lets the equivariant setup predict the other cameras' embeddings with `warp` (maps on
    /// the feature maps) instead of the learned embedding maps.
    pub fn set_warp(&mut self, warp: warp::FeatureWarp) {
        self.warp = Some(warp);
    }

    /// The feature-space maps, once [`Self::set_warp`] was given them.
    pub fn warp(&self) -> Option<&warp::FeatureWarp> {
        self.warp.as_ref()
    }

    /// The translation baseline, once [`Self::fit_translation`] ran.
    pub fn translation(&self) -> Option<&TranslationMap> {
        self.translation.as_ref()
    }

    /// The center camera's embedding moments on the representation's own data, once
    /// [`Self::fit_translation`] ran.
    pub fn center_moments(&self) -> Option<&EmbeddingMoments> {
        self.center_moments.as_ref()
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Name prefix of the variables of M_{i→j} in [`Self::vs`].
    pub fn map_var_prefix(i: usize, j: usize) -> String {
        format!("maps.{}.", map_name(i, j))
    }

    /// The learned map M_{i→j} (`None` when `i == j` or out of range).
    pub fn learned_map(&self, i: usize, j: usize) -> Option<&EquivariantMap> {
        if i >= self.n_cams || j >= self.n_cams {
            return None;
        }
        self.maps[i * self.n_cams + j].as_ref()
    }

    /// Ordered camera pairs `(i, j)`, `i ≠ j`, in a fixed order.
    pub fn pairs(&self) -> Vec<(usize, usize)> {
        (0..self.n_cams)
            .flat_map(|i| {
                (0..self.n_cams)
                    .filter(move |&j| j != i)
                    .map(move |j| (i, j))
            })
            .collect()
    }

    /// Encodes `[N, 3, H, W]` images in `[0, 1]`.
    pub fn encode(&self, x: &Tensor) -> Tensor {
        self.encoder.forward(x)
    }

    /// Saves all weights (tch format).
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        Ok(self.vs.save(path)?)
    }

    /// Loads weights saved by [`Self::save`] into this model.
    pub fn load(&mut self, path: &std::path::Path) -> Result<()> {
        Ok(self.vs.load(path)?)
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> i64 {
        self.vs
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum()
    }
}

impl EmbeddingMap for RepresentationModel {
    fn map(&self, z: &Tensor, from: usize, to: usize) -> Tensor {
        match self.learned_map(from, to) {
            Some(m) => m.forward(z),
            None => z.shallow_clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pilotnet_feature_sizes_and_flat_dim() {
        let cfg = ModelConfig::pilotnet();
        assert_eq!(
            cfg.feature_sizes().unwrap(),
            vec![(66, 200), (31, 98), (14, 47), (5, 22), (3, 20), (1, 18)]
        );
        assert_eq!(cfg.flat_dim().unwrap(), 1152);
        assert_eq!(ModelConfig::quick().flat_dim().unwrap(), 816);
        let tiny = ModelConfig {
            image_height: Some(10),
            ..ModelConfig::pilotnet()
        };
        assert!(tiny.validate().is_err());
    }

    /// The paper's 252,219 = PilotNet's five convolutions (131,348) + the FC head
    /// 1152 → 100 → 50 → 10 → 1 (120,871), i.e. NVIDIA's network without our embedding layer.
    #[test]
    fn pilotnet_parameter_count_matches_paper() {
        let _g = crate::data::fixture::torch_lock();
        tch::set_num_threads(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = ModelConfig::pilotnet();
        let enc = Encoder::new(&(vs.root() / "e"), &cfg).unwrap();
        let head = PolicyNet::new(
            &(vs.root() / "p"),
            cfg.flat_dim().unwrap(),
            &cfg.policy_hidden,
            1,
        );
        assert_eq!(enc.conv_parameter_count(), 131_348);
        assert_eq!(head.parameter_count(), 120_871);
        assert_eq!(enc.conv_parameter_count() + head.parameter_count(), 252_219);
    }

    fn shapes_for(cfg: &ModelConfig, n_cams: usize, n_actions: i64) {
        let m = RepresentationModel::new(cfg, n_cams, Device::Cpu).unwrap();
        let (h, w) = (cfg.height(), cfg.width());
        let x = Tensor::rand([2 * n_cams as i64, 3, h, w], (Kind::Float, Device::Cpu));
        let z = m.encode(&x);
        assert_eq!(z.size(), vec![2 * n_cams as i64, cfg.embedding()]);
        let y = m.decoder.forward(&z);
        assert_eq!(y.size(), vec![2 * n_cams as i64, 3, h, w]);
        assert_eq!(m.pairs().len(), n_cams * (n_cams - 1));
        for (i, j) in m.pairs() {
            assert_eq!(m.map(&z, i, j).size(), z.size());
        }
        assert!(m.learned_map(0, 0).is_none());
        let vs = nn::VarStore::new(Device::Cpu);
        let p = PolicyNet::new(&vs.root(), cfg.embedding(), &cfg.policy_hidden, n_actions);
        assert_eq!(p.forward(&z).size(), vec![2 * n_cams as i64, n_actions]);
    }

    /// Started from a mean image, the decoder draws that image for any embedding, and one
    /// Adam step moves it: the zeroed last layer still receives gradient.
    #[test]
    fn decoder_started_at_the_mean_image_draws_it_and_learns() {
        // Every decoder the quick encoder allows: the mirror, and those that skip the mirrors
        // of its last 1–3 convolutions.
        for skips in 0..4 {
            decoder_draws_the_mean_image_and_learns(skips, DecoderOutput::Sigmoid);
        }
        decoder_draws_the_mean_image_and_learns(0, DecoderOutput::Linear);
        let too_many = ModelConfig {
            decoder_skips: 4,
            ..ModelConfig::quick()
        };
        assert!(too_many.validate().is_err());
        // Skipping two mirrors starts from the second convolution's 32 × 5 × 21 output.
        let two = ModelConfig {
            decoder_skips: 2,
            ..ModelConfig::quick()
        };
        assert_eq!(two.decoder_start().unwrap(), [32, 5, 21]);
        assert_eq!(ModelConfig::quick().decoder_start().unwrap(), [48, 1, 17]);
    }

    /// A 3-camera model of `cfg` whose decoder starts at a random mean image, and that image.
    fn started_at_a_mean_image(cfg: &ModelConfig) -> (RepresentationModel, Tensor) {
        let mut m = RepresentationModel::new(cfg, 3, Device::Cpu).unwrap();
        let mean =
            Tensor::rand([3, cfg.height(), cfg.width()], (Kind::Float, Device::Cpu)) * 0.8 + 0.1;
        m.decoder.set_output_mean(&mean);
        (m, mean)
    }

    fn decoder_draws_the_mean_image_and_learns(skips: usize, output: DecoderOutput) {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(3);
        let cfg = ModelConfig {
            decoder_skips: skips,
            decoder_output: output,
            ..ModelConfig::quick()
        };
        let (m, mean) = started_at_a_mean_image(&cfg);
        let (h, w) = (cfg.height(), cfg.width());
        let z = Tensor::randn([4, cfg.embedding()], (Kind::Float, Device::Cpu));
        let y = tch::no_grad(|| m.decoder.forward(&z));
        assert_eq!(y.size(), [4, 3, h, w], "decoder_skips = {skips}");
        let err = (y - mean.unsqueeze(0)).abs().max().double_value(&[]);
        assert!(err < 1e-5, "{err}");
        let x = Tensor::rand([4, 3, h, w], (Kind::Float, Device::Cpu));
        let mut opt = nn::OptimizerConfig::build(nn::Adam::default(), &m.vs, 1e-3).unwrap();
        let loss = |m: &RepresentationModel| {
            (m.decoder.forward(&m.encode(&x)) - &x)
                .square()
                .mean(Kind::Float)
        };
        let before = loss(&m);
        opt.backward_step(&before);
        let after = tch::no_grad(|| loss(&m));
        assert!(after.double_value(&[]) < before.double_value(&[]));
    }

    /// With the last layer zeroed no reconstruction gradient reaches the encoder at the start;
    /// with `decoder_last_init` it does, and the decoder still starts near the mean image.
    #[test]
    fn decoder_last_init_lets_the_reconstruction_reach_the_encoder() {
        let _g = crate::data::fixture::torch_lock();
        let encoder_grad = |scale: f64| {
            tch::manual_seed(3);
            let cfg = ModelConfig {
                decoder_last_init: scale,
                ..ModelConfig::quick()
            };
            let (m, mean) = started_at_a_mean_image(&cfg);
            let (h, w) = (cfg.height(), cfg.width());
            let x = Tensor::rand([4, 3, h, w], (Kind::Float, Device::Cpu));
            let y = m.decoder.forward(&m.encode(&x));
            let from_mean = (&y - mean.unsqueeze(0)).abs().max().double_value(&[]);
            (&y - &x).square().mean(Kind::Float).backward();
            let g: f64 = m
                .encoder
                .parameters()
                .iter()
                .map(|p| p.grad().abs().sum(Kind::Double).double_value(&[]))
                .sum();
            (g, from_mean)
        };
        let (g0, d0) = encoder_grad(0.0);
        assert_eq!(g0, 0.0);
        assert!(d0 < 1e-5, "{d0}");
        let (g1, d1) = encoder_grad(0.1);
        assert!(g1 > 0.0);
        assert!(d1 > 0.0 && d1 < 0.1, "{d1}");
    }

    #[test]
    fn policy_head_learns_in_units_of_each_actions_declared_range() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut p = PolicyNet::new(&vs.root(), 8, &[16], 2);
        // The centring and scaling are not weights: nothing an optimiser would update.
        assert_eq!(vs.trainable_variables().len(), 4);
        assert_eq!(vs.variables().len(), 7);
        let z0 = Tensor::randn([5, 8], (Kind::Float, Device::Cpu)) + 3.0;
        p.fit_input(&z0);
        let mean = z0.mean_dim(0i64, true, Kind::Float);
        // Centred: a row at the training mean gives the same output as the zero row did.
        let at_mean = p.forward_normalized(&mean);
        p.fit_input(&Tensor::zeros([1, 8], (Kind::Float, Device::Cpu)));
        let at_zero = p.forward_normalized(&Tensor::zeros([1, 8], (Kind::Float, Device::Cpu)));
        assert!(at_mean.allclose(&at_zero, 1e-5, 1e-5, false));
        p.set_action_ranges(&[(-0.1, 0.1), (-1.0, 3.0)]).unwrap();
        let a = Tensor::from_slice(&[0.05f32, 1.0, -0.1, 3.0]).view([2, 2]);
        let n = p.normalize_actions(&a);
        let want = Tensor::from_slice(&[0.5f32, 0.0, -1.0, 1.0]).view([2, 2]);
        assert!(n.allclose(&want, 1e-6, 1e-6, false));
        let z = Tensor::randn([3, 8], (Kind::Float, Device::Cpu));
        let out = p.forward(&z);
        let back = p.normalize_actions(&out);
        assert!(back.allclose(&p.forward_normalized(&z), 1e-5, 1e-5, false));
        assert!(p.set_action_ranges(&[(-1.0, 1.0)]).is_err());
        // A degenerate range keeps unit scale instead of dividing by zero.
        p.set_action_ranges(&[(0.0, 0.0), (-1.0, 1.0)]).unwrap();
        assert!(bool::try_from(p.normalize_actions(&a).isfinite().all()).unwrap());
    }

    #[test]
    fn output_shapes_both_variants_and_families() {
        let _g = crate::data::fixture::torch_lock();
        tch::set_num_threads(2);
        for cfg in [ModelConfig::pilotnet(), ModelConfig::quick()] {
            shapes_for(&cfg, 3, 1);
            shapes_for(&cfg, 5, 2);
        }
        // Odd sizes also decode exactly.
        for (h, w) in [(33, 100), (70, 210), (66, 201)] {
            let cfg = ModelConfig {
                image_height: Some(h),
                image_width: Some(w),
                ..ModelConfig::quick()
            };
            shapes_for(&cfg, 3, 1);
        }
    }

    #[test]
    fn random_and_translation_maps() {
        let _g = crate::data::fixture::torch_lock();
        let r = RandomMap::new(3, 8, 7, Device::Cpu);
        let r2 = RandomMap::new(3, 8, 7, Device::Cpu);
        let z = Tensor::rand([4, 8], (Kind::Float, Device::Cpu));
        assert!(r.map(&z, 1, 0).equal(&r2.map(&z, 1, 0)));
        assert!(!r.map(&z, 1, 0).equal(&r.map(&z, 1, 2)));
        // Z: [N=2, cams=3, D=2]
        let zz =
            Tensor::from_slice(&[0f32, 0., 1., 1., 2., 2., 0., 0., 3., 3., 4., 4.]).view([2, 3, 2]);
        let t = TranslationMap::fit(&zz, 1);
        let expect = Tensor::from_slice(&[-2f32, -2., 0., 0., 1., 1.]).view([3, 2]);
        assert!(t.deltas.allclose(&expect, 1e-6, 1e-6, false));
        let zc = Tensor::from_slice(&[5f32, 5.]).view([1, 2]);
        let out = t.map(&zc, 1, 2);
        assert!(out.allclose(
            &Tensor::from_slice(&[6f32, 6.]).view([1, 2]),
            1e-6,
            1e-6,
            false
        ));
    }

    #[test]
    fn an_aligned_map_carries_a_shift_by_the_center_moments() {
        let _g = crate::data::fixture::torch_lock();
        // Source embeddings: mean 1, spread 2 per dimension (unbiased=false: values 1 ± 2).
        let src = Tensor::from_slice(&[-1f32, -1., 3., 3.]).view([2, 2]);
        // Target: mean (10, 0), spread (4, 1).
        let tgt = Tensor::from_slice(&[6f32, -1., 14., 1.]).view([2, 2]);
        let (ms, mt) = (EmbeddingMoments::fit(&src), EmbeddingMoments::fit(&tgt));
        assert!(ms
            .std
            .allclose(&Tensor::from_slice(&[2f32, 2.]), 1e-6, 1e-6, false));
        let zz = Tensor::from_slice(&[0f32, 0., 1., 1., 2., 2.]).view([1, 3, 2]);
        let t = TranslationMap::fit(&zz, 1); // Δ_right = (1, 1)
        let z = Tensor::from_slice(&[10f32, 0.]).view([1, 2]);
        let a = AlignedMap {
            inner: &t,
            source: &ms,
            target: &mt,
        };
        // The shift is scaled by target/source spread per dimension: (1·4/2, 1·1/2).
        let want = Tensor::from_slice(&[12f32, 0.5]).view([1, 2]);
        assert!(a.map(&z, 1, 2).allclose(&want, 1e-5, 1e-5, false));
        // With motion yardsticks (the target's embeddings move 3× as far per step): the
        // shift the map predicts at the source, (1, 1), scaled by 3, added to z as it is.
        let (mut ms3, mut mt3) = (EmbeddingMoments::fit(&src), EmbeddingMoments::fit(&tgt));
        ms3.motion = Some(0.5);
        mt3.motion = Some(1.5);
        let moved = AlignedMap {
            inner: &t,
            source: &ms3,
            target: &mt3,
        };
        let want = Tensor::from_slice(&[13f32, 3.]).view([1, 2]);
        assert!(moved.map(&z, 1, 2).allclose(&want, 1e-5, 1e-5, false));
        // By the mean alone: the translation's shift (1, 1) as fitted, whatever the spreads.
        let mean_only = EmbeddingMoments {
            length: ShiftLength::AtSourceMean,
            ..EmbeddingMoments::fit(&tgt)
        };
        let by_mean = AlignedMap {
            inner: &t,
            source: &ms,
            target: &mean_only,
        };
        let want = Tensor::from_slice(&[11f32, 1.]).view([1, 2]);
        assert!(by_mean.map(&z, 1, 2).allclose(&want, 1e-5, 1e-5, false));
        // A map that depends on where it acts is evaluated at the source's mean: M(z) = 2z,
        // at z − μ_t + μ_s = (1, 1) predicts a shift of (1, 1), added to z.
        struct Double;
        impl EmbeddingMap for Double {
            fn map(&self, z: &Tensor, _: usize, _: usize) -> Tensor {
                z * 2.0
            }
        }
        let doubled = AlignedMap {
            inner: &Double,
            source: &ms,
            target: &mean_only,
        };
        assert!(doubled.map(&z, 1, 2).allclose(&want, 1e-5, 1e-5, false));
        // In place: the spread-carried shift's direction, (2, 0.5) as above, with the length
        // of the shift the map predicts at z itself: √2 for the translation, 10 for M(z) = 2z.
        let in_place = EmbeddingMoments {
            length: ShiftLength::InPlace,
            ..EmbeddingMoments::fit(&tgt)
        };
        let unit = [2f32 / 4.25f32.sqrt(), 0.5 / 4.25f32.sqrt()];
        for (inner, length) in [(&t as &dyn EmbeddingMap, 2f32.sqrt()), (&Double, 10.0)] {
            let a = AlignedMap {
                inner,
                source: &ms,
                target: &in_place,
            };
            let want =
                Tensor::from_slice(&[10.0 + unit[0] * length, unit[1] * length]).view([1, 2]);
            assert!(a.map(&z, 1, 2).allclose(&want, 1e-5, 1e-5, false));
        }
        // Equal moments: the map itself.
        let same = AlignedMap {
            inner: &t,
            source: &ms,
            target: &ms,
        };
        assert!(same
            .map(&z, 1, 2)
            .allclose(&t.map(&z, 1, 2), 1e-5, 1e-5, false));
    }

    /// A target theme whose embeddings are the source's mixed across dimensions (a symmetric
    /// positive transform S, then an offset): the real shift there is Δ·S. Whitening and
    /// colouring carries the source's translation map to it; per-dimension moments cannot,
    /// since S mixes dimensions.
    #[test]
    fn a_covariance_aligned_map_carries_a_shift_across_mixed_dimensions() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(11);
        let (n, d) = (4000, 6);
        let opts = (Kind::Float, Device::Cpu);
        let src = Tensor::randn([n, d], opts);
        let q = Tensor::linalg_qr(&Tensor::randn([d, d], opts), "reduced").0;
        let eig = Tensor::from_slice(&[0.5f32, 0.7, 1.0, 1.3, 1.6, 2.0]);
        let s = (&q * eig.unsqueeze(0)).matmul(&q.tr());
        let tgt = src.matmul(&s) + 3.0;
        let delta = Tensor::from_slice(&[1f32, -0.5, 0.25, 0.0, 0.5, -1.0]);
        let zz = Tensor::stack(&[Tensor::zeros([d], opts), delta.shallow_clone()], 0).unsqueeze(0);
        let t = TranslationMap::fit(&zz, 0);
        let want = delta.unsqueeze(0).matmul(&s);
        let shift_error = |source: &EmbeddingMoments, target: &EmbeddingMoments| {
            let a = AlignedMap {
                inner: &t,
                source,
                target,
            };
            let z = tgt.narrow(0, 0, 16);
            let got = a.map(&z, 0, 1) - &z;
            ((got - &want).norm() / (want.norm() * 4.0)).double_value(&[])
        };
        let full = shift_error(
            &EmbeddingMoments::fit_with_covariance(&src),
            &EmbeddingMoments::fit_with_covariance(&tgt),
        );
        let diagonal = shift_error(&EmbeddingMoments::fit(&src), &EmbeddingMoments::fit(&tgt));
        assert!(full < 0.1, "covariance-aligned shift off by {full}");
        assert!(
            diagonal > 3.0 * full,
            "per dimension {diagonal}, covariance {full}"
        );
    }

    /// Target embeddings that vary in the first two of four dimensions only (and a little in
    /// the others): the subspace holding 95 % of their variance is those two, and a map's
    /// shift carried there keeps its part in them and loses the rest.
    #[test]
    fn a_subspace_keeps_the_carried_shift_where_the_target_embeddings_vary() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(4);
        let opts = (Kind::Float, Device::Cpu);
        let spread = Tensor::from_slice(&[3f32, 2., 0.05, 0.05]);
        let tgt = Tensor::randn([2000, 4], opts) * spread.unsqueeze(0);
        let basis = principal_subspace(&tgt, 0.95).unwrap();
        assert_eq!(basis.size(), [4, 2]);
        // The same share of every dimension asks for all of them.
        assert_eq!(principal_subspace(&tgt, 1.0).unwrap().size(), [4, 4]);
        let delta = Tensor::from_slice(&[1f32, -0.5, 0.8, 0.6]);
        let zz = Tensor::stack(&[Tensor::zeros([4], opts), delta.shallow_clone()], 0).unsqueeze(0);
        let t = TranslationMap::fit(&zz, 0);
        let own = EmbeddingMoments::fit(&tgt);
        let projected = EmbeddingMoments::fit(&tgt)
            .with_subspace(&tgt, 0.95)
            .unwrap();
        let z = tgt.narrow(0, 0, 8);
        let shift = |target: &EmbeddingMoments| {
            let a = AlignedMap {
                inner: &t,
                source: &own,
                target,
            };
            a.map(&z, 0, 1) - &z
        };
        let full = Tensor::from_slice(&[1f32, -0.5, 0.8, 0.6])
            .unsqueeze(0)
            .expand([8, 4], false);
        assert!(shift(&own).allclose(&full, 1e-4, 1e-4, false));
        let kept = Tensor::from_slice(&[1f32, -0.5, 0., 0.])
            .unsqueeze(0)
            .expand([8, 4], false);
        let got = shift(&projected);
        assert!(got.allclose(&kept, 0.0, 0.02, false), "{got}");
    }
}
