//! The method's stages live in `ddabs-method` (re-exported here under their names); this module
//! adds what needs the recording format or the journal: [`run`] (`run_with`, the stages in
//! order; recording folders and manifests) and [`replay`] (a recording as an executor).

pub use ddabs_method::{
    bounds, estimate, executor, host, level, model, output, plan, refine, report, work,
};
pub mod replay;
pub mod run;
