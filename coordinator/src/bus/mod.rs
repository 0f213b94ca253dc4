//! The coordinator on the bus: [`scheduler`] hands out tasks, tracks leases and worker tokens,
//! re-issues lost tasks and checks results against their task; [`journal`] keeps every accepted
//! result on disk for `--resume`; [`embedded`] assembles the roles
//! of `ddabs run` and `ddabs coordinator` around it.

pub mod embedded;
pub mod journal;
pub mod scheduler;
