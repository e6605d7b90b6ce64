//! Adam (Kingma & Ba), implemented on the tensors of a [`tch::nn::VarStore`] so that its state
//! (first and second moments, step count) can be saved in a checkpoint and restored exactly —
//! tch's built-in `nn::Optimizer` keeps its state inside libtorch and cannot be serialised.
//!
//! Matches `torch.optim.Adam` without weight decay or amsgrad:
//! `m ← β1 m + (1−β1) g`, `v ← β2 v + (1−β2) g²`,
//! `θ ← θ − lr/(1−β1^t) · m / (√v/√(1−β2^t) + ε)`.

use crate::error::{LearnerError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::{nn::VarStore, Tensor};

/// Adam hyper-parameters (paper: lr 1e-4, PyTorch's default betas and eps).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam over the trainable variables of one VarStore (sorted by name for a stable order).
pub struct Adam {
    pub cfg: AdamConfig,
    /// Completed optimisation steps.
    pub step: u64,
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl std::fmt::Debug for Adam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Adam")
            .field("cfg", &self.cfg)
            .field("step", &self.step)
            .field("params", &self.params.len())
            .finish()
    }
}

impl Adam {
    /// Optimises every variable of `vs` that requires grad.
    pub fn new(vs: &VarStore, cfg: AdamConfig) -> Self {
        Self::new_matching(vs, cfg, |_| true)
    }

    /// Optimises the variables of `vs` that require grad and whose name passes `keep`.
    pub fn new_matching(vs: &VarStore, cfg: AdamConfig, keep: impl Fn(&str) -> bool) -> Self {
        let mut params: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(name, t)| t.requires_grad() && keep(name))
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, t)| t.zeros_like()).collect();
        let v = params.iter().map(|(_, t)| t.zeros_like()).collect();
        Self {
            cfg,
            step: 0,
            params,
            m,
            v,
        }
    }

    /// Clears the gradients of all optimised variables.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// One update from the current gradients (variables without a gradient are skipped).
    pub fn step(&mut self) {
        self.step += 1;
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.cfg;
        let t = self.step as i32;
        let bc1 = 1.0 - beta1.powi(t);
        let bc2_sqrt = (1.0 - beta2.powi(t)).sqrt();
        // m / (√v / bc2 + ε) · lr / bc1 rewritten as m / (√v + ε·bc2) · lr·bc2 / bc1, and the
        // moments updated by lerp: 7 tensor operations per variable instead of 13. A policy
        // head's step is a few microseconds of arithmetic, so its cost is the number of
        // operations dispatched (`equibridge bench train`, policy samples/s).
        let step_size = lr * bc2_sqrt / bc1;
        let eps_hat = eps * bc2_sqrt;
        tch::no_grad(|| {
            for (((_, p), m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(&g, 1.0 - beta1);
                let _ = v.lerp_(&g.square(), 1.0 - beta2);
                let mut denom = v.sqrt();
                let _ = denom.g_add_scalar_(eps_hat);
                let _ = p.addcdiv_(&(&*m * -step_size), &denom);
            }
        });
    }

    /// Saves moments and step to `path` (tch tensor archive).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut named: Vec<(String, Tensor)> = Vec::with_capacity(2 * self.params.len() + 1);
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter().zip(&self.v)) {
            named.push((format!("m.{name}"), m.shallow_clone()));
            named.push((format!("v.{name}"), v.shallow_clone()));
        }
        named.push(("step".to_string(), Tensor::from_slice(&[self.step as i64])));
        Ok(Tensor::save_multi(&named, path)?)
    }

    /// Restores state saved by [`Self::save`] for the same set of variables.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let loaded: std::collections::HashMap<String, Tensor> =
            Tensor::load_multi(path)?.into_iter().collect();
        let bad = |r: String| LearnerError::Corrupt {
            path: path.to_path_buf(),
            reason: r,
        };
        let step = loaded
            .get("step")
            .ok_or_else(|| bad("no step".into()))?
            .int64_value(&[0]);
        tch::no_grad(|| -> Result<()> {
            for ((name, p), (m, v)) in self
                .params
                .iter()
                .zip(self.m.iter_mut().zip(self.v.iter_mut()))
            {
                for (prefix, dst) in [("m", m), ("v", v)] {
                    let src = loaded
                        .get(&format!("{prefix}.{name}"))
                        .ok_or_else(|| bad(format!("missing Adam state for {name}")))?;
                    if src.size() != p.size() {
                        return Err(bad(format!("Adam state shape mismatch for {name}")));
                    }
                    dst.f_copy_(src)?;
                }
            }
            Ok(())
        })?;
        self.step = step as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device, Kind};

    /// The rearranged update against Adam's textbook form, step by step.
    #[test]
    fn matches_the_textbook_update() {
        tch::set_num_threads(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let x = vs.root().var("x", &[4], nn::Init::Const(0.5));
        let cfg = AdamConfig {
            lr: 0.01,
            ..Default::default()
        };
        let mut opt = Adam::new(&vs, cfg);
        let target = Tensor::from_slice(&[1.0f32, -2.0, 0.25, 3.0]);
        let (mut m, mut v) = (vec![0f64; 4], vec![0f64; 4]);
        let mut want: Vec<f64> = vec![0.5; 4];
        for t in 1..=30 {
            opt.zero_grad();
            ((&x - &target).square() * (&target + 4.0))
                .sum(Kind::Float)
                .backward();
            let g = Vec::<f64>::try_from(x.grad().to_kind(Kind::Double)).unwrap();
            opt.step();
            for i in 0..4 {
                m[i] = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * g[i];
                v[i] = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * g[i] * g[i];
                let mh = m[i] / (1.0 - cfg.beta1.powi(t));
                let vh = v[i] / (1.0 - cfg.beta2.powi(t));
                want[i] -= cfg.lr * mh / (vh.sqrt() + cfg.eps);
            }
            let got = Vec::<f64>::try_from(x.to_kind(Kind::Double)).unwrap();
            for i in 0..4 {
                assert!(
                    (got[i] - want[i]).abs() < 1e-5,
                    "step {t}: {got:?} vs {want:?}"
                );
            }
        }
    }

    #[test]
    fn minimises_a_quadratic_and_roundtrips_state() {
        tch::set_num_threads(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let x = vs.root().var("x", &[3], nn::Init::Const(1.0));
        let mut opt = Adam::new(
            &vs,
            AdamConfig {
                lr: 0.1,
                ..Default::default()
            },
        );
        for _ in 0..200 {
            opt.zero_grad();
            (&x - 3.0).square().sum(Kind::Float).backward();
            opt.step();
        }
        assert!((x.double_value(&[0]) - 3.0).abs() < 0.05);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("adam.ot");
        opt.save(&p).unwrap();
        let mut o2 = Adam::new(&vs, opt.cfg);
        o2.load(&p).unwrap();
        assert_eq!(o2.step, 200);
        assert!(o2.m[0].equal(&opt.m[0]) && o2.v[0].equal(&opt.v[0]));
    }
}
