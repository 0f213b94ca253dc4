//! `ddabs-common`: the domain and the mathematics of data-driven abstraction (docs/design.md §1).
//!
//! Nothing here performs I/O, touches the bus or spawns threads: it is math and types, shared by
//! the coordinator, the workers, the simulator adapters and the recordings.

#![warn(missing_docs)]

pub mod abstraction;
pub mod config;
pub mod cover;
pub mod games;
pub mod grid;
pub mod growth;
pub mod hoa;
pub mod lipschitz;
pub mod located;
pub mod lp;
pub mod ltl;
pub mod product;
pub mod protocol;
pub mod rng;
pub mod scenario;
pub mod sets;
pub mod spec;
pub mod synthesis;
pub mod task;
