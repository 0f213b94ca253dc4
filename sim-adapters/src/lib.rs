//! `ddabs-sim-adapters`: serving simulators — the Zenoh node ([`node`]) and the FMU adapter
//! ([`fmu`]) — over the contract of `ddabs-sim`, which this crate re-exports so that its users
//! name one crate.

#![warn(missing_docs)]

pub mod fmu;
pub mod node;

pub use ddabs_sim::*;
