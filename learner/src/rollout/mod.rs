//! Rollouts: the pool that discovers simulators on the bridge, schedules episodes on them,
//! judges every bundle and answers with batched policy actions.

pub mod disturbance;
pub mod simpool;
