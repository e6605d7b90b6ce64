//! The built-in worlds of equibridge: seeded roads ([`ground::GroundSim`]) and trails
//! ([`flying::FlyingSim`]) with their scenery, drawn by a software ray caster ([`render`]),
//! each a [`sim::Simulator`] that the SDK's adapter loop serves over the bridge.

pub mod bench;
pub mod flying;
pub mod ground;
pub mod render;
pub mod rig;
pub mod scenery;
pub mod snapshot;
pub mod track;
mod vehicle;

pub use bench::{bench_render, BenchReport, BenchRow};
pub use flying::FlyingSim;
pub use ground::GroundSim;
pub use rig::{builtin, default_rig, default_speed};
pub use scenery::Theme;
pub use snapshot::write_rig_snapshot;
pub use vehicle::Tracker;
