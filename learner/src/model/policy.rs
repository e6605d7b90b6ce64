//! The deployable policy: the frozen encoder z_θ copied from a representation model plus the
//! policy MLP π, with batched inference on raw RGB8 images (one center image per simulator).
//!
//! A saved policy is a directory with `policy.json` (model config, action count, setup name) and
//! `weights.ot` (encoder and head); [`Policy::export`] writes the same as one safetensors file
//! whose header carries `policy.json` and the input spec, for use outside a run.

use crate::data::dataset::{resize_rgb8, write_atomic};
use crate::error::{IoContext, LearnerError, Result};
use crate::model::{images_to_signed_tensor, Encoder, ModelConfig, PolicyNet, RepresentationModel};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::nn::VarStore;
use tch::{Device, Kind};

/// What `policy.json` holds.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct PolicyMeta {
    pub model: ModelConfig,
    pub n_actions: i64,
    pub setup: String,
}

/// Encoder + policy head in one VarStore (`encoder.*` frozen, `policy.*` trainable).
pub struct Policy {
    pub vs: VarStore,
    pub encoder: Encoder,
    pub head: PolicyNet,
    pub meta: PolicyMeta,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy").field("meta", &self.meta).finish()
    }
}

impl Policy {
    /// A fresh (untrained) head on an encoder of the given config, on `device`.
    pub fn new(model: &ModelConfig, n_actions: i64, setup: &str, device: Device) -> Result<Self> {
        let vs = VarStore::new(device);
        let encoder = Encoder::new(&(vs.root() / "encoder"), model)?;
        let head = PolicyNet::new(
            &(vs.root() / "policy"),
            model.embedding(),
            &model.policy_hidden,
            n_actions,
        );
        for (name, t) in vs.variables() {
            if name.starts_with("encoder.") {
                let _ = t.set_requires_grad(false);
            }
        }
        Ok(Self {
            vs,
            encoder,
            head,
            meta: PolicyMeta {
                model: model.clone(),
                n_actions,
                setup: setup.to_string(),
            },
        })
    }

    /// A fresh head on a copy of `repr`'s encoder (frozen), for actions with the declared
    /// `(min, max)` ranges (see [`crate::data::dataset::Dataset::action_ranges`]); `setup`
    /// names the data it is trained on (e.g. `equivariant`).
    pub fn from_representation(
        repr: &RepresentationModel,
        action_ranges: &[(f32, f32)],
        setup: &str,
    ) -> Result<Self> {
        let n_actions = action_ranges.len() as i64;
        let mut p = Self::new(&repr.cfg, n_actions, setup, repr.device())?;
        p.head.set_action_ranges(action_ranges)?;
        let src = repr.vs.variables();
        tch::no_grad(|| -> Result<()> {
            for (name, mut dst) in p.vs.variables() {
                if !name.starts_with("encoder.") {
                    continue;
                }
                let s = src
                    .get(&name)
                    .ok_or_else(|| LearnerError::NotFound(format!("variable {name}")))?;
                dst.f_copy_(s)?;
            }
            Ok(())
        })?;
        Ok(p)
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }
    /// Expected `(height, width)` of input images.
    pub fn image_size(&self) -> (usize, usize) {
        (
            self.meta.model.height() as usize,
            self.meta.model.width() as usize,
        )
    }

    /// Actions for a batch of RGB8 HWC images already at the model's size (one per simulator).
    pub fn act(&self, images: &[&[u8]]) -> Result<Vec<Vec<f32>>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let (h, w) = self.image_size();
        let x = images_to_signed_tensor(images, h, w, self.device())?;
        let out = tch::no_grad(|| self.head.forward(&self.encoder.forward_signed(&x)))
            .to_kind(Kind::Float)
            .to_device(Device::Cpu)
            .contiguous();
        let flat: Vec<f32> = Vec::<f32>::try_from(out.view([-1]))?;
        Ok(flat
            .chunks(self.meta.n_actions as usize)
            .map(<[f32]>::to_vec)
            .collect())
    }

    /// Like [`Self::act`] for images of `width × height` (resized to the model's size first).
    pub fn act_resized(
        &self,
        images: &[&[u8]],
        width: usize,
        height: usize,
    ) -> Result<Vec<Vec<f32>>> {
        let (h, w) = self.image_size();
        if (height, width) == (h, w) {
            return self.act(images);
        }
        let resized: Vec<Vec<u8>> = images
            .iter()
            .map(|im| resize_rgb8(im, width, height, w, h))
            .collect::<Result<_>>()?;
        let refs: Vec<&[u8]> = resized.iter().map(Vec::as_slice).collect();
        self.act(&refs)
    }

    /// Saves to directory `dir` (created).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).at(dir)?;
        self.vs.save(dir.join("weights.ot"))?;
        write_atomic(
            &dir.join("policy.json"),
            &serde_json::to_vec_pretty(&self.meta)?,
        )
    }

    /// Writes the policy as one safetensors file: every weight, and in the header's metadata
    /// `equibridge.policy` (this policy's `policy.json`) and `equibridge.input` (what the
    /// network expects: camera, image size, layout, scaling, and what it outputs).
    pub fn export(&self, path: &Path) -> Result<()> {
        let mut views = Vec::new();
        for (name, t) in self.vs.variables() {
            let t = t.to_device(Device::Cpu).contiguous();
            let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
            let (dtype, bytes) = match t.kind() {
                Kind::Float => {
                    let v = Vec::<f32>::try_from(t.flatten(0, -1))?;
                    (
                        safetensors::Dtype::F32,
                        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    )
                }
                Kind::Int64 => {
                    let v = Vec::<i64>::try_from(t.flatten(0, -1))?;
                    (
                        safetensors::Dtype::I64,
                        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    )
                }
                k => {
                    return Err(LearnerError::Shape(format!(
                        "{name}: cannot export a {k:?} tensor"
                    )))
                }
            };
            views.push((
                name,
                RawView {
                    dtype,
                    shape,
                    bytes,
                },
            ));
        }
        let input = serde_json::json!({
            "camera": crate::rollout::simpool::POLICY_CAMERA,
            "height": self.meta.model.height(),
            "width": self.meta.model.width(),
            "layout": "a batch of RGB8 images, HWC, top row first, resized to height × width",
            "scaling": "bytes / 255 (then the encoder's fixed 2x - 1), then the encoder, then the policy MLP",
            "output": "one value per action, in the simulator's declared action units",
        });
        let meta = std::collections::HashMap::from([
            (
                "equibridge.policy".to_string(),
                serde_json::to_string(&self.meta)?,
            ),
            ("equibridge.input".to_string(), input.to_string()),
        ]);
        safetensors::tensor::serialize_to_file(views, &Some(meta), path)
            .map_err(|e| LearnerError::Shape(format!("{}: {e}", path.display())))
    }

    /// Loads a file written by [`Self::export`] onto `device`.
    pub fn import(path: &Path, device: Device) -> Result<Self> {
        let bytes = std::fs::read(path).at(path)?;
        let bad = |what: String| LearnerError::Shape(format!("{}: {what}", path.display()));
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let meta = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("equibridge.policy"))
            .ok_or_else(|| {
                bad("no equibridge.policy in the header: not an exported policy".into())
            })?;
        let meta: PolicyMeta = serde_json::from_str(meta)?;
        let mut p = Self::new(&meta.model, meta.n_actions, &meta.setup, device)?;
        p.vs.load(path)?;
        Ok(p)
    }

    /// Loads a policy: a directory [`Self::save`] wrote, or a file [`Self::export`] wrote.
    pub fn load_any(path: &Path, device: Device) -> Result<Self> {
        if path.is_dir() {
            Self::load(path, device)
        } else {
            Self::import(path, device)
        }
    }

    /// Loads a policy saved by [`Self::save`] onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let mp = dir.join("policy.json");
        let meta: PolicyMeta = serde_json::from_slice(&std::fs::read(&mp).at(&mp)?)?;
        let mut p = Self::new(&meta.model, meta.n_actions, &meta.setup, device)?;
        p.vs.load(dir.join("weights.ot"))?;
        Ok(p)
    }
}

/// A tensor's bytes as safetensors wants them.
struct RawView {
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl safetensors::View for RawView {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Tensor;

    /// `n` images at the model's size, byte `i` of image `k` being `(i·a + k·b) mod 256`.
    fn patterned_images(model: &ModelConfig, n: usize, a: usize, b: usize) -> Vec<Vec<u8>> {
        let len = (model.height() * model.width() * 3) as usize;
        (0..n)
            .map(|k| (0..len).map(|i| ((i * a + k * b) % 256) as u8).collect())
            .collect()
    }

    #[test]
    fn an_exported_policy_loads_back_and_acts_the_same() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(11);
        let model = ModelConfig::quick();
        let p = Policy::new(&model, 2, "equivariant", Device::Cpu).unwrap();
        // Every weight away from its initialisation (a zero-initialised layer would make any
        // two policies act alike).
        tch::no_grad(|| {
            for (_, mut t) in p.vs.variables() {
                let noise = t.randn_like() * 0.1;
                let _ = t.g_add_(&noise);
            }
        });
        let imgs = patterned_images(&model, 3, 7, 31);
        let refs: Vec<&[u8]> = imgs.iter().map(Vec::as_slice).collect();
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("p.safetensors");
        p.export(&file).unwrap();
        let q = Policy::load_any(&file, Device::Cpu).unwrap();
        assert_eq!(q.meta, p.meta);
        assert_eq!(q.act(&refs).unwrap(), p.act(&refs).unwrap());
        // A directory saved by a run loads through the same call.
        p.save(&tmp.path().join("dir")).unwrap();
        let r = Policy::load_any(&tmp.path().join("dir"), Device::Cpu).unwrap();
        assert_eq!(r.act(&refs).unwrap(), p.act(&refs).unwrap());
        // Something else is refused, naming the file.
        let other = tmp.path().join("other.safetensors");
        std::fs::write(&other, b"not a safetensors file").unwrap();
        let e = Policy::load_any(&other, Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(e.contains("other.safetensors"), "{e}");
    }

    #[test]
    fn acting_on_bytes_matches_the_encoder_on_unit_images() {
        // `act` converts the bytes itself, channels-last and already in [-1, 1]; training feeds
        // the encoder [0, 1] NCHW tensors. Both must give the same actions.
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(5);
        let model = ModelConfig::quick();
        let p = Policy::new(&model, 2, "center", Device::Cpu).unwrap();
        let (h, w) = (model.height() as usize, model.width() as usize);
        let imgs = patterned_images(&model, 4, 13, 101);
        let refs: Vec<&[u8]> = imgs.iter().map(Vec::as_slice).collect();
        let acted = p.act(&refs).unwrap();
        let unit = Tensor::from_slice(&imgs.concat())
            .view([4, h as i64, w as i64, 3])
            .permute([0, 3, 1, 2])
            .to_kind(Kind::Float)
            / 255.0;
        let expected = tch::no_grad(|| p.head.forward(&p.encoder.forward(&unit)));
        for (k, a) in acted.iter().enumerate() {
            for (j, &v) in a.iter().enumerate() {
                let e = expected.double_value(&[k as i64, j as i64]) as f32;
                assert!(
                    (v - e).abs() <= 1e-4 * (1.0 + e.abs()),
                    "image {k}, action {j}: {v} vs {e}"
                );
            }
        }
        // A wrong-sized image is refused, naming it.
        let short = vec![0u8; 10];
        let e = p.act(&[refs[0], &short]).unwrap_err().to_string();
        assert!(e.contains("image 1"), "{e}");
    }
}
