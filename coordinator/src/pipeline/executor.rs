//! The one seam between a run and where its work is done: an [`Executor`] runs the estimation's
//! batches and the pairs' bounds. [`InProcess`] calls a built-in simulator in this process; the
//! bus executor (`bus::embedded`) hands tasks to workers; the replay executor (`replay`) reads
//! them from a recording. The stages never know which.

use crate::pipeline::estimate::Estimation;
use crate::pipeline::model::model_for;
use anyhow::{bail, Context, Result};
use ddabs_common::config::Resolved;
use ddabs_common::protocol::RecordSpec;
use ddabs_common::task::{PairResult, SamplingParams};
use ddabs_worker::record::{self, TaskMeta};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// Where the sampling work is done.
pub trait Executor {
    /// Batch maxima of Algorithm 2 for each job (one per input).
    /// Called once per run, also when nothing is estimated (`est.jobs` empty: the executor still
    /// learns the estimation's spec, which the workers receive with every parameter revision).
    fn lipschitz(&mut self, r: &Resolved, est: &Estimation) -> Result<Vec<Vec<f64>>>;
    /// Growth bounds of `pairs` under `params` (revision `revision`); every result goes to `sink`
    /// exactly once, in any order. Returns the simulations made.
    fn bounds(
        &mut self,
        params: &SamplingParams,
        revision: u32,
        pairs: &[(u32, u32)],
        sink: &mut dyn FnMut(PairResult) -> Result<()>,
    ) -> Result<u64>;
    /// Tasks done per worker (empty in-process).
    fn workers(&self) -> BTreeMap<String, u64>;
    /// Tasks whose results came through each simulator (empty in-process).
    fn simulators(&self) -> BTreeMap<String, u64> {
        BTreeMap::new()
    }
    /// What resuming an earlier coordinator's run saved (only a bus run keeps a journal).
    fn resumed(&self) -> crate::pipeline::report::ResumeSummary {
        Default::default()
    }

    /// What the outputs must say the result is conditional on, beyond the plan's confidence
    /// statement (a replay of files no digest vouches for).
    fn caveats(&self) -> Vec<String> {
        Vec::new()
    }

    /// What carried the run's messages (in-process: nothing).
    fn network(&self) -> crate::pipeline::report::NetworkSummary {
        crate::pipeline::report::NetworkSummary::over(Vec::new())
    }

    /// What the audit by replication did (in-process: nothing to audit).
    fn audit(&self) -> crate::pipeline::report::AuditSummary {
        crate::pipeline::report::AuditSummary {
            note: "skipped: the run is done in this process, with no worker or simulator to check"
                .into(),
            ..Default::default()
        }
    }
}

/// The in-process executor: the built-in simulator called directly, in a local rayon pool.
pub struct InProcess {
    sim: Box<dyn ddabs_sim_adapters::Simulator>,
    pool: rayon::ThreadPool,
    recorder: Option<ddabs_recordings::Writer>,
    task: u64,
}

impl InProcess {
    /// For a built-in model.
    pub fn new(
        r: &Resolved,
        threads: Option<usize>,
        record: Option<RecordSpec>,
    ) -> Result<InProcess> {
        let (model, _, _) = model_for(r)?;
        let Some(model) = model else {
            bail!(
                "simulator `{}` is not built in; it can only serve a run on the bus",
                r.config.system.simulator
            );
        };
        Self::with_simulator(model.sim, threads, record)
    }

    /// With any simulator (e.g. one on the bus, [`crate::tools::simulate::BusSimulator`]).
    pub fn with_simulator(
        sim: Box<dyn ddabs_sim_adapters::Simulator>,
        threads: Option<usize>,
        record: Option<RecordSpec>,
    ) -> Result<InProcess> {
        let recorder = match &record {
            Some(spec) => Some(ddabs_recordings::Writer::create(
                Path::new(&spec.dir),
                "inprocess",
                spec.samples,
                if spec.zstd {
                    ddabs_recordings::Compression::Zstd
                } else {
                    ddabs_recordings::Compression::None
                },
            )?),
            None => None,
        };
        Ok(InProcess {
            sim,
            pool: ddabs_sim_adapters::thread_pool(threads).context("building the thread pool")?,
            recorder,
            task: 0,
        })
    }

    /// Finishes the recording file, if any.
    pub fn finish(self) -> Result<()> {
        if let Some(w) = self.recorder {
            w.finish()?;
        }
        Ok(())
    }
}

impl Executor for InProcess {
    fn lipschitz(&mut self, _r: &Resolved, est: &Estimation) -> Result<Vec<Vec<f64>>> {
        let jobs = &est.jobs;
        use rayon::prelude::*;
        let sim = self.sim.as_ref();
        let mut out = Vec::with_capacity(jobs.len());
        for job in jobs {
            // batch maxima and, for the recording, the successors of every batch
            let per: Vec<(Vec<f64>, Vec<f64>)> = self
                .pool
                .install(|| {
                    (0..job.batches)
                        .into_par_iter()
                        .map(|b| {
                            let (xs, us, ws, pts) =
                                ddabs_common::lipschitz::lipschitz_points(job, b);
                            let mut succ = vec![0.0; xs.len()];
                            sim.simulate(&xs, &us, &ws, &mut succ)?;
                            Ok((
                                ddabs_common::lipschitz::batch_maxima(job, &pts, &succ),
                                succ,
                            ))
                        })
                        .collect::<Result<Vec<_>, ddabs_sim_adapters::SimError>>()
                })
                .with_context(|| format!("Lipschitz estimation for input {}", job.input_index))?;
            if let Some(w) = &mut self.recorder {
                self.task += 1;
                let meta = TaskMeta {
                    task: self.task,
                    revision: ddabs_common::protocol::revision::ESTIMATION,
                    worker: "inprocess",
                };
                let succ: Vec<f64> = per.iter().flat_map(|(_, s)| s.iter().copied()).collect();
                record::lipschitz_task(w, &meta, job, 0..job.batches as u32, &succ)?;
            }
            out.push(per.into_iter().flat_map(|(m, _)| m).collect());
        }
        Ok(out)
    }

    fn bounds(
        &mut self,
        params: &SamplingParams,
        revision: u32,
        pairs: &[(u32, u32)],
        sink: &mut dyn FnMut(PairResult) -> Result<()>,
    ) -> Result<u64> {
        let pb = crate::progress::bar(pairs.len() as u64, "sampling", "pairs");
        let chunk = 2048usize;
        let mut last_log = Instant::now();
        let sim = self.sim.as_ref();
        for (ci, block) in pairs.chunks(chunk).enumerate() {
            if let Some(w) = &mut self.recorder {
                // the recording needs the successors: simulate and bound task by task
                for t in block.chunks(64) {
                    self.task += 1;
                    let (succ, results) = self
                        .pool
                        .install(|| ddabs_worker::solve_pairs_with_successors(params, sim, t))?;
                    let meta = TaskMeta {
                        task: self.task,
                        revision,
                        worker: "inprocess",
                    };
                    record::bounds_task(w, &meta, params, t, &succ, &results)?;
                    for res in results {
                        sink(res)?;
                    }
                }
            } else {
                let results = self
                    .pool
                    .install(|| ddabs_worker::solve_pairs(params, sim, block))?;
                for res in results {
                    sink(res)?;
                }
            }
            let done = ((ci + 1) * chunk).min(pairs.len()) as u64;
            if let Some(pb) = &pb {
                pb.set_position(done);
            } else if last_log.elapsed().as_secs_f64() > 5.0 {
                last_log = Instant::now();
                tracing::info!(done, total = pairs.len(), "pairs bounded");
            }
        }
        if let Some(pb) = pb {
            pb.finish_and_clear();
        }
        Ok(pairs.len() as u64 * (params.samples + 1))
    }

    fn workers(&self) -> BTreeMap<String, u64> {
        BTreeMap::new()
    }
}
