//! The one seam between a run and where its work is done: an [`Executor`] carries the
//! estimation's batches and the pairs' bounds, and reports neutral facts about how it carried
//! them (tasks per worker, the audit, a resume, the network). [`InProcess`] runs each task with a
//! simulator in this process ([`crate::work::run_task`]); the bus executor (`ddabs-coordinator`'s
//! `bus`) hands tasks to workers; the replay executor reads them from a recording. The stages
//! never know which. Recording is a [`TaskRecorder`] the caller provides (MCAP in
//! `ddabs-worker::record`); this crate knows no file format of it.

use anyhow::{Context, Result};
use ddabs_common::lipschitz::LipschitzJob;
use ddabs_common::protocol::LipschitzSpec;
use ddabs_common::task::{PairResult, SamplingParams};
use ddabs_sim::Simulator;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ops::Range;
use std::sync::Arc;
use std::time::Instant;

/// The work of the estimation stage: what every executor carries, built once by
/// [`crate::estimate::estimation`] (a pure function of the configuration and the seed).
#[derive(Clone, Debug)]
pub struct Estimation {
    /// The estimation's domain and settings, as the workers receive them.
    pub spec: LipschitzSpec,
    /// One job per input; empty when nothing is estimated.
    pub jobs: Vec<LipschitzJob>,
    /// Revision 0 of the run's sampling parameters (`protocol::revision::ESTIMATION`): only what
    /// Algorithm 2 needs, no N, γ or L yet (`None` when nothing is estimated).
    pub params: Option<SamplingParams>,
}

/// The pairs a bounds pass asks for: every pair of a grid, cell by cell (made when needed, so
/// that a run of 10⁸ pairs holds no list of them), or a list.
#[derive(Clone, Copy, Debug)]
pub enum PairList<'a> {
    /// Every `(cell, input)` of `cells` cells and `inputs` inputs, in the order of
    /// `cell · inputs + input`.
    All {
        /// Cells.
        cells: u32,
        /// Inputs.
        inputs: u32,
    },
    /// These pairs, in this order.
    Listed(&'a [(u32, u32)]),
}

impl PairList<'_> {
    /// How many pairs.
    pub fn len(&self) -> usize {
        match self {
            PairList::All { cells, inputs } => *cells as usize * *inputs as usize,
            PairList::Listed(l) => l.len(),
        }
    }

    /// Whether there is none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Pair `i`.
    pub fn get(&self, i: usize) -> (u32, u32) {
        match self {
            PairList::All { inputs, .. } => {
                let u = *inputs as usize;
                ((i / u) as u32, (i % u) as u32)
            }
            PairList::Listed(l) => l[i],
        }
    }

    /// The pairs `range` of the list.
    pub fn slice(&self, range: Range<usize>) -> Vec<(u32, u32)> {
        match self {
            PairList::Listed(l) => l[range].to_vec(),
            _ => range.map(|i| self.get(i)).collect(),
        }
    }

    /// Every pair, in order.
    pub fn iter(&self) -> impl Iterator<Item = (u32, u32)> + '_ {
        (0..self.len()).map(|i| self.get(i))
    }
}

/// Where the sampling work is done.
pub trait Executor {
    /// Batch maxima of Algorithm 2 for each job (one per input).
    /// Called once per run, also when nothing is estimated (`est.jobs` empty: the executor still
    /// learns the estimation's spec, which the workers receive with every parameter revision).
    fn lipschitz(&mut self, est: &Estimation) -> Result<Vec<Vec<f64>>>;
    /// Growth bounds of `pairs` under `params` (revision `revision`); every result goes to `sink`
    /// exactly once, in any order. Returns the simulations made.
    fn bounds(
        &mut self,
        params: &SamplingParams,
        revision: u32,
        pairs: PairList<'_>,
        sink: &mut dyn FnMut(PairResult) -> Result<()>,
    ) -> Result<u64>;
    /// Tasks done per worker (empty in-process).
    fn workers(&self) -> BTreeMap<String, u64>;
    /// Tasks whose results came through each simulator (empty in-process).
    fn simulators(&self) -> BTreeMap<String, u64> {
        BTreeMap::new()
    }
    /// What resuming an earlier coordinator's run saved (only a bus run keeps a journal).
    fn resumed(&self) -> ResumeSummary {
        Default::default()
    }

    /// What the outputs must say the result is conditional on, beyond the plan's confidence
    /// statement (a replay of files no digest vouches for).
    fn caveats(&self) -> Vec<String> {
        Vec::new()
    }

    /// What carried the run's messages (in-process: nothing).
    fn network(&self) -> NetworkSummary {
        NetworkSummary::over(Vec::new())
    }

    /// What the audit by replication did (in-process: nothing to audit).
    fn audit(&self) -> AuditSummary {
        AuditSummary {
            note: "skipped: the run is done in this process, with no worker or simulator to check"
                .into(),
            ..Default::default()
        }
    }
}

// The neutral facts an executor reports about how the work was carried: the report writes them
// into `summary.json` (keys `audit`, `network`, `resumed`).

/// What the audit by replication did (`summary.json` key `audit`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AuditSummary {
    /// `[run] audit`: the share of tasks done twice.
    pub share: f64,
    /// Tasks done twice on different workers and compared byte for byte.
    pub tasks_audited: u64,
    /// Of those, tasks whose two executions also went through different simulators.
    pub different_simulators: u64,
    /// Tasks whose two results differed (the run stops at the first).
    pub mismatches: u64,
    /// Audits skipped for want of a second worker, or of its answer in time.
    pub skipped: u64,
    /// Workers and simulators a third execution outvoted and the run set aside.
    pub set_aside: Vec<String>,
    /// In words.
    pub note: String,
}

/// What carried the run's messages (`summary.json` key `network`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct NetworkSummary {
    /// The plain-TCP endpoints off loopback the coordinator used (`--insecure-tcp`): empty
    /// when none.
    pub plaintext_off_loopback: Vec<String>,
    /// In words: what the result is conditional on.
    pub note: String,
}

impl NetworkSummary {
    /// What a run over `plaintext` (plain-TCP endpoints off loopback) must say.
    pub fn over(plaintext: Vec<String>) -> NetworkSummary {
        let note = if plaintext.is_empty() {
            "no plain TCP off loopback".to_string()
        } else {
            format!(
                "plain TCP off loopback ({}, --insecure-tcp): anyone on that network could read every message, \
                 lease tokens included, and could have changed this result with forged ones that the audit does not \
                 see (docs/security.md); the result holds only if nobody on that network did",
                plaintext.join(", ")
            )
        };
        NetworkSummary {
            plaintext_off_loopback: plaintext,
            note,
        }
    }
}

/// What resuming a run whose coordinator died saved (`summary.json` key `resumed`; zeros for a
/// run that was not resumed).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ResumeSummary {
    /// Tasks whose results came from the journal of an earlier coordinator of the run.
    pub tasks: u64,
    /// The simulations those tasks had run (not run again; counted in `simulations_done`).
    pub simulations_saved: u64,
    /// The journal (empty without one).
    pub journal: String,
}

/// Who did a task, and under which parameter revision (what a recording keeps of it).
pub struct TaskMeta<'a> {
    /// Task id (unique within the writer's file).
    pub task: u64,
    /// Parameter revision.
    pub revision: u32,
    /// The writer's worker id.
    pub worker: &'a str,
}

/// Where an executor records the tasks it ran (docs/recording.md): a bounds task's successors
/// and bounds, a Lipschitz task's successors, each followed by its completion.
pub trait TaskRecorder: Send {
    /// Records a bounds task (`succ`: `(N + 1)·n` values per pair, in pair order).
    fn bounds_task(
        &mut self,
        meta: &TaskMeta,
        params: &SamplingParams,
        pairs: &[(u32, u32)],
        succ: &[f64],
        results: &[PairResult],
    ) -> Result<()>;
    /// Records a Lipschitz task (`succ`: each batch's successors one after the other).
    fn lipschitz_task(
        &mut self,
        meta: &TaskMeta,
        job: &LipschitzJob,
        batches: Range<u32>,
        succ: &[f64],
    ) -> Result<()>;
    /// Finishes the recording (its index and footer).
    fn finish(self: Box<Self>) -> Result<()>;
}

/// The in-process executor: a simulator called directly, in a local rayon pool, each task run
/// by [`crate::work`].
pub struct InProcess {
    sim: Arc<dyn Simulator>,
    pool: rayon::ThreadPool,
    recorder: Option<Box<dyn TaskRecorder>>,
    task: u64,
}

impl InProcess {
    /// With the run's simulator (the built-in model of [`crate::model::System`], or any other,
    /// e.g. one on the bus), on a pool of `threads` (default: every core), recording to
    /// `recorder` if given.
    pub fn new(
        sim: Arc<dyn Simulator>,
        threads: Option<usize>,
        recorder: Option<Box<dyn TaskRecorder>>,
    ) -> Result<InProcess> {
        Ok(InProcess {
            sim,
            pool: ddabs_sim::thread_pool(threads).context("building the thread pool")?,
            recorder,
            task: 0,
        })
    }

    /// Finishes the recording, if any.
    pub fn finish(self) -> Result<()> {
        if let Some(w) = self.recorder {
            w.finish()?;
        }
        Ok(())
    }
}

impl Executor for InProcess {
    fn lipschitz(&mut self, est: &Estimation) -> Result<Vec<Vec<f64>>> {
        let sim = self.sim.as_ref();
        let keep = self.recorder.is_some();
        let mut out = Vec::with_capacity(est.jobs.len());
        for job in &est.jobs {
            let (maxima, succ) = self
                .pool
                .install(|| crate::work::lipschitz_batches(job, sim, 0, job.batches, keep))
                .with_context(|| format!("Lipschitz estimation for input {}", job.input_index))?;
            if let Some(w) = &mut self.recorder {
                self.task += 1;
                let meta = TaskMeta {
                    task: self.task,
                    revision: ddabs_common::protocol::revision::ESTIMATION,
                    worker: "inprocess",
                };
                w.lipschitz_task(&meta, job, 0..job.batches as u32, &succ)?;
            }
            out.push(maxima);
        }
        Ok(out)
    }

    fn bounds(
        &mut self,
        params: &SamplingParams,
        revision: u32,
        pairs: PairList<'_>,
        sink: &mut dyn FnMut(PairResult) -> Result<()>,
    ) -> Result<u64> {
        let pb = crate::progress::bar(pairs.len() as u64, "sampling", "pairs");
        let chunk = 2048usize;
        let mut last_log = Instant::now();
        let sim = self.sim.as_ref();
        // a recording keeps tasks of 64 pairs; without one, larger blocks cost less
        let task_size = if self.recorder.is_some() { 64 } else { chunk };
        for (ci, start) in (0..pairs.len()).step_by(chunk).enumerate() {
            let block = pairs.slice(start..(start + chunk).min(pairs.len()));
            for t in block.chunks(task_size) {
                let keep = self.recorder.is_some();
                let (succ, results) = self
                    .pool
                    .install(|| crate::work::bounds_task(params, t, sim, keep))?;
                if let Some(w) = &mut self.recorder {
                    self.task += 1;
                    let meta = TaskMeta {
                        task: self.task,
                        revision,
                        worker: "inprocess",
                    };
                    w.bounds_task(&meta, params, t, &succ, &results)?;
                }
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
