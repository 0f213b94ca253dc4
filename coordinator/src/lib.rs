//! `ddabs-coordinator`: decides what a run is. It plans (grid, N, γ, L), hands pairs to the
//! workers' code, assembles the abstraction, solves the game and writes the outputs.

#![warn(missing_docs)]

pub mod bus;
pub mod compile;
pub mod pipeline;
pub mod progress;
pub mod tools;
