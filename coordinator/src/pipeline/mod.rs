//! The method as stages: [`plan`] (grid, N, L, γ, the verdict), [`run`] (sampling and bounds
//! through an [`run::Executor`], then synthesis and the summary), [`refine`] (the finer levels of
//! §5, composed of the same stages), [`replay`] (a recording as an executor) and [`output`] (the
//! files a run writes and reads back).

pub mod output;
pub mod plan;
pub mod refine;
pub mod replay;
pub mod run;
