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

use crate::error::{LearnerError, Result};
use crate::model::{Encoder, ModelConfig};
use tch::{nn, Device, Kind, Tensor};

/// The feature-space maps out of one camera to every other camera of a rig.
pub struct FeatureWarp {
    pub vs: nn::VarStore,
    from: usize,
    /// How many of the encoder's convolutions come before the maps.
    layers: usize,
    /// Per target camera (`None` for `from`): the row mixings `[h, w, w]` (row r, output column
    /// k, input column m), stored transposed for the product.
    mix_t: Vec<Option<Tensor>>,
    /// Per target camera: `[C, h, w]`.
    bias: Vec<Option<Tensor>>,
}

impl std::fmt::Debug for FeatureWarp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureWarp")
            .field("from", &self.from)
            .field("layers", &self.layers)
            .field("cameras", &self.mix_t.len())
            .finish_non_exhaustive()
    }
}

impl FeatureWarp {
    /// Identity maps out of camera `from` for a rig of `n_cams` cameras and `cfg`'s encoder, on
    /// the feature maps after its first `layers` convolutions (`None`: all of them).
    pub fn new(
        cfg: &ModelConfig,
        n_cams: usize,
        from: usize,
        layers: Option<usize>,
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
        let eye = Tensor::eye(w, (Kind::Float, device))
            .unsqueeze(0)
            .expand([h, w, w], false)
            .contiguous();
        let (mut mix_t, mut bias) = (Vec::new(), Vec::new());
        for j in 0..n_cams {
            if j == from {
                mix_t.push(None);
                bias.push(None);
                continue;
            }
            let p = &root / format!("w{from}_{j}");
            let m = p.var("mix_t", &[h, w, w], nn::Init::Const(0.0));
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
                // [N, C, h, 1, w] · [h, w, w] → [N, C, h, 1, w]: row r by its own matrix.
                f.unsqueeze(3).matmul(m).view([s[0], s[1], s[2], s[3]]) + b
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
        let w = FeatureWarp::new(&cfg, 3, 1, None, Device::Cpu).unwrap();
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
        assert!(FeatureWarp::new(&cfg, 3, 3, None, Device::Cpu).is_err());
        assert!(FeatureWarp::new(&cfg, 3, 1, Some(0), Device::Cpu).is_err());
        assert!(FeatureWarp::new(&cfg, 3, 1, Some(5), Device::Cpu).is_err());
    }

    /// On an earlier layer the maps have one mixing per row of that layer, and at the start
    /// they predict what the encoder itself gives.
    #[test]
    fn an_earlier_layer_has_its_own_rows_and_starts_as_the_encoder() {
        let _g = crate::data::fixture::torch_lock();
        let cfg = ModelConfig::quick();
        let vs = nn::VarStore::new(Device::Cpu);
        let enc = Encoder::new(&vs.root(), &cfg).unwrap();
        let w = FeatureWarp::new(&cfg, 3, 1, Some(2), Device::Cpu).unwrap();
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
}
