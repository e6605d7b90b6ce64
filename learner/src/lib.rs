//! equibridge learner core: the method of "Augmenting Imitation Experience via Equivariant
//! Representations" on top of tch (libtorch).
//!
//! - [`models`]: PilotNet encoder, mirrored decoder, equivariant maps M_{i→j}, random and
//!   translation baseline maps, policy MLP (pilotnet and quick variants).
//! - [`losses`]: L_rc, L_eq, L_eq-rc (per-element means) and the policy loss.
//! - [`dataset`]: crash-safe, chunked, memory-mapped multi-camera dataset; image resizing.
//! - [`optim`]: Adam on VarStore tensors with saveable state.
//! - [`checkpoint`]: atomic checkpoints (weights, optimizer, counters) for exact resume.
//! - [`training`]: representation learning and policy learning loops.
//! - [`statistics`]: paired comparisons of the setups with hierarchical bootstrap intervals.
//! - [`diagnostics`]: what the representation learns and keeps (gradient shares per loss term,
//!   viewpoint probe, decoder error, learned maps against the translation map).
//! - [`setups`]: policy training data for every setup (center, equivariant, all-cameras,
//!   noise-σ, random-map, translation-map).
//! - [`policy`]: the deployable encoder + policy with batched inference.
//! - [`device`]: `--device cpu|cuda|auto`.
//! - [`alloc`]: glibc settings that stop every training step from page-faulting.
//! - [`benchmarks`]: training and inference throughput on synthetic data.
//! - [`flops`]: analytic FLOPs per training sample, per-layer timings, the machine's matmul rate.

pub mod alloc;
pub mod benchmarks;
pub mod checkpoint;
pub mod dagger;
pub mod dataset;
pub mod device;
pub mod diagnostics;
pub mod error;
pub mod evaluation;
pub mod experiment;
pub mod flops;
pub mod losses;
pub mod models;
pub mod optim;
pub mod policy;
pub mod report;
pub mod setups;
pub mod simpool;
pub mod statistics;
pub mod training;

#[cfg(test)]
pub(crate) mod fixture;

pub use dataset::{resize_rgb8, Dataset, DatasetSpec, Sample, SampleMeta};
pub use device::{parse_device, DeviceChoice};
pub use error::{LearnerError, Result};
pub use losses::{LossValues, LossWeights};
pub use models::{ModelConfig, RepresentationModel, Variant};
pub use policy::Policy;
pub use setups::{Setup, SetupConfig};
pub use training::{
    train_policy, train_representation, PolicyTrainConfig, RepresentationTrainConfig, TrainConfig,
};
