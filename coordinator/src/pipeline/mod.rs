//! The method as stages: [`estimate`] (the batch maxima of L or M, through the [`executor`]),
//! [`plan`] (a pure function: grid, N, L, γ, the verdict), [`run`] (sampling and bounds through
//! the executor, then synthesis and the summary), [`refine`] (the finer levels of
//! §5, composed of the same stages), [`replay`] (a recording as an executor) and [`output`] (the
//! files a run writes and reads back).

pub mod bounds;
pub mod estimate;
pub mod executor;
pub mod model;
pub mod output;
pub mod plan;
pub mod refine;
pub mod replay;
pub mod report;
pub mod run;
