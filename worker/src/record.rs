//! Writing a task to a recording, the one way every writer does it: a worker on the bus, a worker
//! embedded in `ddabs run`, and the in-process executor. A task's records are its sample (or
//! Lipschitz) blocks and growth bounds, then its completion marker; a reader trusts only blocks
//! followed by their marker (docs/recording.md).

use ddabs_common::lipschitz::LipschitzJob;
use ddabs_common::task::{PairResult, SamplingParams};
use ddabs_recordings::{
    BoundRecord, LipschitzBlock, RecordingError, SampleBlock, TaskRecord, Writer,
};
use std::ops::Range;

pub use ddabs_method::executor::TaskMeta;

/// Records a bounds task: per pair its sample block (the successors of its samples and of its
/// nominal point, `(N + 1)·n` values per pair in `succ`) and its growth bound, then the task's
/// completion.
pub fn bounds_task(
    w: &mut Writer,
    meta: &TaskMeta,
    s: &SamplingParams,
    pairs: &[(u32, u32)],
    succ: &[f64],
    results: &[PairResult],
) -> Result<(), RecordingError> {
    let n = s.n();
    let per = (s.samples as usize + 1) * n;
    for (i, (&(c, u), r)) in pairs.iter().zip(results).enumerate() {
        w.sample_block_from(
            &SampleBlock {
                cell: c,
                input: u,
                stream: s.recorded_stream(),
                task: meta.task,
                revision: meta.revision,
                start: 0,
                count: s.samples as u32,
                n: n as u16,
                n_w: s.n_w() as u16,
                successors: Vec::new(),
            },
            &succ[i * per..(i + 1) * per],
        )?;
        let b = &r.bound;
        w.bound(&BoundRecord {
            task: meta.task,
            revision: meta.revision,
            cell: c,
            input: u,
            status: b.status.name().to_string(),
            center: b.center.clone(),
            radius: b.radius.clone(),
            theta2: b.theta2.clone(),
            theta1: b.theta1.clone(),
            max_slope: b.max_slope,
        })?;
    }
    w.task_done(&TaskRecord {
        task: meta.task,
        revision: meta.revision,
        worker: meta.worker.to_string(),
        kind: "bounds".into(),
        pairs: pairs.to_vec(),
        batches: None,
        simulations: pairs.len() as u64 * (s.samples + 1),
    })
}

/// Records a Lipschitz task: the successors of each batch in `batches` (one batch after the
/// other in `succ`), then the task's completion.
pub fn lipschitz_task(
    w: &mut Writer,
    meta: &TaskMeta,
    job: &LipschitzJob,
    batches: Range<u32>,
    succ: &[f64],
) -> Result<(), RecordingError> {
    let per = job.points_per_group() * job.pairs_per_batch * job.n;
    for (i, b) in batches.clone().enumerate() {
        w.lipschitz_block(&LipschitzBlock {
            input: job.input_index as u32,
            batch: b,
            task: meta.task,
            pairs: job.pairs_per_batch as u32,
            n: job.n as u16,
            points_per_pair: job.points_per_group() as u16,
            successors: succ[i * per..(i + 1) * per].to_vec(),
        })?;
    }
    w.task_done(&TaskRecord {
        task: meta.task,
        revision: meta.revision,
        worker: meta.worker.to_string(),
        kind: "lipschitz".into(),
        pairs: Vec::new(),
        batches: Some((job.input_index as u32, batches.start, batches.end)),
        simulations: (batches.end - batches.start) as u64
            * (job.points_per_group() * job.pairs_per_batch) as u64,
    })
}

/// A recording file as an executor's [`ddabs_method::executor::TaskRecorder`].
pub struct Recorder(pub Writer);

impl ddabs_method::executor::TaskRecorder for Recorder {
    fn bounds_task(
        &mut self,
        meta: &TaskMeta,
        params: &SamplingParams,
        pairs: &[(u32, u32)],
        succ: &[f64],
        results: &[PairResult],
    ) -> anyhow::Result<()> {
        Ok(bounds_task(
            &mut self.0,
            meta,
            params,
            pairs,
            succ,
            results,
        )?)
    }

    fn lipschitz_task(
        &mut self,
        meta: &TaskMeta,
        job: &LipschitzJob,
        batches: Range<u32>,
        succ: &[f64],
    ) -> anyhow::Result<()> {
        Ok(lipschitz_task(&mut self.0, meta, job, batches, succ)?)
    }

    fn finish(self: Box<Self>) -> anyhow::Result<()> {
        self.0.finish()?;
        Ok(())
    }
}
