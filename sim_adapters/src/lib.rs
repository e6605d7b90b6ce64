//! The simulator side of equibridge: the [`Simulator`] trait, the adapter loop that serves any
//! simulator over the bridge, and the built-in ground and flying simulators with their
//! software ray-casting renderer.

pub mod simulator;

pub use simulator::{EpisodeConfig, LabelSource, RigConfig, SimError, Simulator};
pub mod adapter;

pub mod bench;
pub mod flying;
pub mod ground;
pub mod render;
pub mod rig;
pub mod scenery;
pub mod snapshot;
pub mod track;

pub use bench::{bench_render, BenchReport, BenchRow};
pub use flying::FlyingSim;
pub use ground::GroundSim;
pub use rig::{builtin, default_rig, default_speed};
pub use scenery::Theme;
pub use snapshot::write_rig_snapshot;
