//! Maps between cameras on the encoder's feature maps instead of on the embeddings (not in the
//! paper; `representation.map_space = "features"`): by default its last ones, or those after
//! an earlier convolution (`representation.warp_layer`).
//!
//! Why: the side cameras are the center camera moved sideways, and the convolutions are
//! translation-equivariant, so what a move of the camera does to the feature maps is, to a first
//! approximation, a resampling of their columns (by a different amount per row, for parallax)
//! that does not depend on what the image shows. A map of that form, fitted in one theme, has
//! nothing theme-specific to lose in another; the embedding-space MLP maps, fitted on one
//! theme's embeddings, pointed their shift only 0.45–0.70 (mean cosine) the right way on the
//! other theme's (standard run, 2026-12-22).
//!
//! The map from camera `from` to camera `j` mixes the columns of each row of the feature maps
//! with one `w × w` matrix per row, the same for every channel (identity at the start), and
//! adds one constant per feature (zero at the start: what comes into view at the edge). The
//! encoder's own remaining convolutions and embedding layer then turn the result into the
//! predicted embedding of camera `j`, so the policy sees it exactly as it sees a real one. The
//! quick encoder's last feature maps have one row, where a camera moved sideways cannot move
//! the near ground further than the horizon; an earlier layer has rows to do that.
//!
//! A camera moved up or down (flight's top and bottom cameras) moves features between rows,
//! which no mixing within a row can express. [`WarpForm::Positions`] (`representation.warp_form
//! = "positions"`) mixes every position of the feature maps with every other instead: one
//! `(h·w) × (h·w)` matrix per target camera, still the same for every channel, so still
//! independent of what the scene shows.

use crate::error::{LearnerError, Result};
use crate::model::{Encoder, ModelConfig};
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

/// What a feature-space map may move (`representation.warp_form`).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum WarpForm {
    /// Each row's columns mixed by the row's own matrix: sideways moves and their parallax.
    #[default]
    Rows,
    /// Every position mixed with every other: moves in any direction, rows included.
    Positions,
}

impl WarpForm {
    /// The suffix of the maps' file names, so that maps of another form are never loaded.
    pub fn file_suffix(self) -> &'static str {
        match self {
            Self::Rows => "",
            Self::Positions => "-positions",
        }
    }
}

/// The feature-space maps out of one camera to every other camera of a rig.
pub struct FeatureWarp {
    pub vs: nn::VarStore,
    from: usize,
    /// How many of the encoder's convolutions come before the maps.
    layers: usize,
    form: WarpForm,
    /// Per target camera (`None` for `from`): with [`WarpForm::Rows`] the row mixings `[h, w,
    /// w]` (row r, output column k, input column m), with [`WarpForm::Positions`] one mixing
    /// `[h·w, h·w]` of the row-major positions; stored transposed for the product.
    mix_t: Vec<Option<Tensor>>,
    /// Per target camera: `[C, h, w]`.
    bias: Vec<Option<Tensor>>,
}

impl std::fmt::Debug for FeatureWarp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureWarp")
            .field("from", &self.from)
            .field("layers", &self.layers)
            .field("form", &self.form)
            .field("cameras", &self.mix_t.len())
            .finish_non_exhaustive()
    }
}

impl FeatureWarp {
    /// Identity maps of `form` out of camera `from` for a rig of `n_cams` cameras and `cfg`'s
    /// encoder, on the feature maps after its first `layers` convolutions (`None`: all of them).
    pub fn new(
        cfg: &ModelConfig,
        n_cams: usize,
        from: usize,
        (layers, form): (Option<usize>, WarpForm),
        device: Device,
    ) -> Result<Self> {
        if from >= n_cams {
            return Err(LearnerError::Config(format!(
                "feature maps out of camera {from} of {n_cams}"
            )));
        }
        let layers = cfg.conv_prefix(layers)?;
        // feature_sizes()[0] is the image, [k] the output of convolution k.
        let (h, w) = cfg.feature_sizes()?[layers];
        let c = cfg.variant.conv_layers()[layers - 1].0;
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let (eye, mix_shape) = match form {
            WarpForm::Rows => (
                Tensor::eye(w, (Kind::Float, device))
                    .unsqueeze(0)
                    .expand([h, w, w], false)
                    .contiguous(),
                vec![h, w, w],
            ),
            WarpForm::Positions => (
                Tensor::eye(h * w, (Kind::Float, device)),
                vec![h * w, h * w],
            ),
        };
        let (mut mix_t, mut bias) = (Vec::new(), Vec::new());
        for j in 0..n_cams {
            if j == from {
                mix_t.push(None);
                bias.push(None);
                continue;
            }
            let p = &root / format!("w{from}_{j}");
            let m = p.var("mix_t", &mix_shape, nn::Init::Const(0.0));
            tch::no_grad(|| {
                let mut m = m.shallow_clone();
                m.copy_(&eye);
            });
            mix_t.push(Some(m));
            bias.push(Some(p.var("bias", &[c, h, w], nn::Init::Const(0.0))));
        }
        Ok(Self {
            vs,
            from,
            layers,
            form,
            mix_t,
            bias,
        })
    }

    /// Saves the maps' weights (tch format).
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        Ok(self.vs.save(path)?)
    }

    /// Loads weights saved by [`Self::save`] into maps of the same rig and encoder.
    pub fn load(&mut self, path: &std::path::Path) -> Result<()> {
        Ok(self.vs.load(path)?)
    }

    /// The camera the maps start from.
    pub fn from_camera(&self) -> usize {
        self.from
    }

    /// How many of the encoder's convolutions come before the maps: their input is
    /// `encoder.features_through(x, layers)`.
    pub fn layers(&self) -> usize {
        self.layers
    }

    /// What the maps may move.
    pub fn form(&self) -> WarpForm {
        self.form
    }

    /// The cameras the maps lead to, in rig order.
    pub fn targets(&self) -> Vec<usize> {
        (0..self.mix_t.len()).filter(|&j| j != self.from).collect()
    }

    /// Feature maps `[N, C, h, w]` of camera `from` → those predicted for camera `to` (the
    /// input itself for `to == from`).
    pub fn warp(&self, f: &Tensor, to: usize) -> Tensor {
        match (self.mix_t.get(to), self.bias.get(to)) {
            (Some(Some(m)), Some(Some(b))) => {
                let s = f.size();
                let mixed = match self.form {
                    // [N, C, h, 1, w] · [h, w, w] → [N, C, h, 1, w]: row r by its own matrix.
                    WarpForm::Rows => f.unsqueeze(3).matmul(m),
                    // [N, C, h·w] · [h·w, h·w]: every position from every position.
                    WarpForm::Positions => f.reshape([s[0], s[1], s[2] * s[3]]).matmul(m),
                };
                mixed.view([s[0], s[1], s[2], s[3]]) + b
            }
            _ => f.shallow_clone(),
        }
    }

    /// The embedding predicted for camera `to` from camera `from`'s feature maps `f` (after
    /// [`Self::layers`] convolutions), through the rest of `encoder`.
    pub fn predict(&self, encoder: &Encoder, f: &Tensor, to: usize) -> Tensor {
        encoder.embed_from(&self.warp(f, to), self.layers)
    }

    /// Camera `from`'s images `[N, 3, H, W]` → the feature maps the maps take.
    pub fn features(&self, encoder: &Encoder, x: &Tensor) -> Tensor {
        encoder.features_through(x, self.layers)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// At the start every map is the identity; a map whose rows shift the columns by one moves
    /// a feature one column over, in every channel and row alike.
    #[test]
    fn starts_as_the_identity_and_mixes_columns_per_row() {
        let _g = crate::data::fixture::torch_lock();
        let cfg = ModelConfig::quick();
        let w = FeatureWarp::new(&cfg, 3, 1, (None, WarpForm::Rows), Device::Cpu).unwrap();
        assert_eq!(w.layers(), 4);
        assert_eq!(w.targets(), vec![0, 2]);
        let f = Tensor::randn([2, 48, 1, 17], (Kind::Float, Device::Cpu));
        for j in 0..3 {
            assert!(w.warp(&f, j).allclose(&f, 1e-6, 1e-6, false), "{j}");
        }
        // out[k] = in[k + 1]: mix_t[m, k] = 1 where m = k + 1.
        let shift = Tensor::eye(17, (Kind::Float, Device::Cpu)).roll([-1], [0]);
        tch::no_grad(|| {
            let mut m = w.mix_t[2].as_ref().unwrap().shallow_clone();
            m.copy_(&shift.transpose(0, 1).unsqueeze(0));
        });
        let out = w.warp(&f, 2);
        assert!(out
            .narrow(3, 0, 16)
            .allclose(&f.narrow(3, 1, 16), 1e-6, 1e-6, false));
        assert!(FeatureWarp::new(&cfg, 3, 3, (None, WarpForm::Rows), Device::Cpu).is_err());
        assert!(FeatureWarp::new(&cfg, 3, 1, (Some(0), WarpForm::Rows), Device::Cpu).is_err());
        assert!(FeatureWarp::new(&cfg, 3, 1, (Some(5), WarpForm::Rows), Device::Cpu).is_err());
    }

    /// On an earlier layer the maps have one mixing per row of that layer, and at the start
    /// they predict what the encoder itself gives.
    #[test]
    fn an_earlier_layer_has_its_own_rows_and_starts_as_the_encoder() {
        let _g = crate::data::fixture::torch_lock();
        let cfg = ModelConfig::quick();
        let vs = nn::VarStore::new(Device::Cpu);
        let enc = Encoder::new(&vs.root(), &cfg).unwrap();
        let w = FeatureWarp::new(&cfg, 3, 1, (Some(2), WarpForm::Rows), Device::Cpu).unwrap();
        // 32×96 → 14×46 → 5×21 after two convolutions.
        assert_eq!(w.mix_t[0].as_ref().unwrap().size(), vec![5, 21, 21]);
        assert_eq!(w.bias[2].as_ref().unwrap().size(), vec![32, 5, 21]);
        let x = Tensor::rand([2, 3, 32, 96], (Kind::Float, Device::Cpu));
        let f = w.features(&enc, &x);
        assert_eq!(f.size(), vec![2, 32, 5, 21]);
        assert!(w
            .predict(&enc, &f, 0)
            .allclose(&enc.forward(&x), 1e-5, 1e-5, false));
    }

    /// With every position mixed, a map can move a feature one row down, which no row mixing
    /// can; at the start it is the identity and predicts what the encoder gives.
    #[test]
    fn the_positions_form_moves_features_between_rows() {
        let _g = crate::data::fixture::torch_lock();
        let cfg = ModelConfig::quick();
        let vs = nn::VarStore::new(Device::Cpu);
        let enc = Encoder::new(&vs.root(), &cfg).unwrap();
        let w = FeatureWarp::new(&cfg, 5, 0, (Some(2), WarpForm::Positions), Device::Cpu).unwrap();
        assert_eq!(w.form(), WarpForm::Positions);
        assert_eq!(w.mix_t[1].as_ref().unwrap().size(), vec![105, 105]);
        let x = Tensor::rand([2, 3, 32, 96], (Kind::Float, Device::Cpu));
        let f = w.features(&enc, &x);
        assert!(w
            .predict(&enc, &f, 3)
            .allclose(&enc.forward(&x), 1e-5, 1e-5, false));
        // out[r, k] = in[r − 1, k]: position p takes position p − 21 (one row of 21 up).
        let down = Tensor::eye(105, (Kind::Float, Device::Cpu)).roll([21], [0]);
        tch::no_grad(|| {
            let mut m = w.mix_t[4].as_ref().unwrap().shallow_clone();
            m.copy_(&down.transpose(0, 1));
        });
        let out = w.warp(&f, 4);
        assert!(out
            .narrow(2, 1, 4)
            .allclose(&f.narrow(2, 0, 4), 1e-6, 1e-6, false));
        assert_eq!(WarpForm::Rows.file_suffix(), "");
        assert_eq!(WarpForm::Positions.file_suffix(), "-positions");
    }
}
