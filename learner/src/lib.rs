//! equibridge learner core: the method of "Augmenting Imitation Experience via Equivariant
//! Representations" on top of tch (libtorch), grouped by stage in the order data flows:
//!
//! - [`data`]: the crash-safe, chunked, memory-mapped multi-camera dataset; image resizing.
//! - [`model`]: PilotNet encoder, mirrored decoder, equivariant maps M_{i→j}, random and
//!   translation baseline maps, policy MLP (pilotnet and quick variants); the losses (L_rc,
//!   L_eq, L_eq-rc, policy); the deployable encoder + policy with batched inference; devices.
//! - [`train`]: representation learning, map fitting and policy learning loops; Adam with
//!   saveable state; atomic checkpoints for exact resume; the policy data of every setup
//!   (center, equivariant, all-cameras, noise-σ, random-map, translation-map).
//! - [`rollout`]: the simulator pool over Zenoh (discovery, scheduling, judging bundles,
//!   quarantine, batched actions) and the evaluation rows.
//! - [`experiment`]: the TOML config and the experiment driver (collection, representations,
//!   policies, DAgger, evaluation; resume state; live parameters).
//! - [`report`]: paired statistics with hierarchical bootstrap intervals, representation
//!   diagnostics (gradient shares, probes, decoder error, maps), the markdown report and plots.
//! - [`bench`]: training and inference throughput, analytic FLOPs, the machine's matmul rate.
//! - [`alloc`]: glibc settings that stop every training step from page-faulting.
//! - [`omp`]: a shorter spin of libtorch's idle OpenMP workers for the closed-loop commands,
//!   so they leave the cores to the renderers.

pub mod alloc;
pub mod bench;
pub mod data;
pub mod error;
pub mod experiment;
pub mod model;
pub mod omp;
pub mod report;
pub mod rollout;
pub mod train;

pub use data::dataset::{resize_rgb8, Dataset, DatasetSpec, Sample, SampleMeta};
pub use error::{LearnerError, Result};
pub use model::device::{parse_device, DeviceChoice};
pub use model::losses::{LossValues, LossWeights};
pub use model::policy::Policy;
pub use model::{ModelConfig, RepresentationModel, Variant};
pub use train::setups::{Setup, SetupConfig};
pub use train::{
    train_policy, train_representation, PolicyTrainConfig, RepresentationTrainConfig, TrainConfig,
};
