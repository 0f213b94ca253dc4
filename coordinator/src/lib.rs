//! `ddabs-coordinator`: decides what a run is. It plans (grid, N, γ, L), hands pairs to the
//! workers' code, assembles the abstraction, solves the game and writes the outputs.

#![warn(missing_docs)]

pub mod bus;
pub mod compare;
pub mod embedded;
pub mod falsify;
pub mod output;
pub mod plan;
pub mod plot;
pub mod progress;
pub mod refine;
pub mod replay;
pub mod run;
pub mod simulate;
