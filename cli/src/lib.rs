//! The equibridge command line, thin over the libraries: `equibridge` (every command) and
//! `equibridge-sim` (what a simulator host needs, without the `learner` feature and so
//! without libtorch). Each module is one command family; every subcommand takes the shared
//! Zenoh flags of [`bridge::ZenohArgs`].

pub mod fuzz;
pub mod host;
pub mod machine;
pub mod process;
pub mod recording;
pub mod serve;

#[cfg(feature = "learner")]
pub mod bench;
#[cfg(feature = "learner")]
pub mod compare;
#[cfg(feature = "learner")]
pub mod dataset;
#[cfg(feature = "learner")]
pub mod drive;
#[cfg(feature = "learner")]
pub mod run;
