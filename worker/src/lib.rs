//! `ddabs-worker`: the worker on the bus. It finds runs and simulators, leases tasks, has each
//! done by `ddabs_method::work` (with its own simulator, or with simulators on the bus), records
//! them, and returns the results. It holds no run state beyond the task.
//!
//! Parallelism uses the caller's rayon pool (`pool.install(...)`); nothing here creates global
//! state.

#![warn(missing_docs)]

pub mod node;
pub mod record;
