//! Data: the crash-safe, chunked, memory-mapped multi-camera dataset the simulators' frames
//! are collected into, and (in tests) small synthetic datasets.

pub mod dataset;
#[cfg(test)]
pub(crate) mod fixture;
