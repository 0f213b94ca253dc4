//! `ddabs-method`: the method as stages, with no bus, no recording format and no simulator
//! adapter. A run is [`estimate`] (the batch maxima of L or M, through an [`executor`]),
//! [`plan`] (a pure function: grid, N, L, γ, the verdict), [`bounds`] (every pair's post,
//! through the executor), [`level`] (a grid's abstraction and game), [`refine`] (the finer
//! levels of §5, composed of the same stages) and [`report`] (the summary and the files, in the
//! formats of [`output`]). [`work`] runs one task with a simulator in this process — the one way
//! every executor and the bus worker do it. [`model`] is the run's simulator and its dimension
//! checks, built once per run.

#![warn(missing_docs)]

pub mod bounds;
pub mod estimate;
pub mod executor;
pub mod host;
pub mod level;
pub mod model;
pub mod output;
pub mod plan;
pub mod progress;
pub mod refine;
pub mod report;
pub mod store;
pub mod work;
