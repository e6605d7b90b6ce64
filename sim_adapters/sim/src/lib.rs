//! The simulator SDK of equibridge: implement [`Simulator`] for any simulator and
//! [`adapter::Adapter`] serves it over the bridge (info, control, lockstep actions with a
//! deadline, interventions, live parameters, counters, liveliness). The decisions of each
//! episode — who drives, takeovers, when it ends — live in the IO-free [`episode`] core that
//! the Python adapters mirror case for case. No renderer, no torch: a simulator host needs
//! only this crate and `bridge`.

pub mod adapter;
pub mod episode;
pub mod simulator;

pub use adapter::{Adapter, AdapterConfig, AdapterError, AdapterStats};
pub use simulator::{EpisodeConfig, LabelSource, RigConfig, SimError, Simulator};
