//! The coordinator on the bus: [`scheduler`] hands out tasks, tracks leases and worker tokens,
//! re-issues lost tasks and checks results against their task; [`journal`] keeps every accepted
//! result on disk for `--resume`; [`embedded`] assembles the roles
//! of `ddabs run` and `ddabs coordinator` around it; [`gather`] brings the workers' recording
//! files into the run's folder.

pub mod embedded;
pub mod gather;
pub mod journal;
pub mod scheduler;
