//! `ddabs-worker`: the solver node's work. Given a task (pairs of a run and the run's sampling
//! parameters) and a simulator, it draws the samples, asks the simulator, solves the scenario
//! LPs and returns growth bounds. It holds no run state beyond the task.
//!
//! Parallelism uses the caller's rayon pool (`pool.install(...)`); nothing here creates global
//! state.

#![warn(missing_docs)]

pub mod node;

use ddabs_common::growth::growth_bound;
use ddabs_common::lipschitz::{lipschitz_pair, slope};
use ddabs_common::task::{PairResult, SamplingParams};
use ddabs_sim_adapters::{SimError, Simulator};
use rayon::prelude::*;

/// Errors of a worker task.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The simulator refused a batch.
    #[error("simulator failed on cell {cell}, input {input}: {source}")]
    Simulator {
        /// cell id
        cell: u32,
        /// input index
        input: u32,
        /// cause
        source: SimError,
    },
    /// A pair id outside the run.
    #[error("task names cell {cell}, input {input}, outside the run ({n_x} cells, {n_u} inputs)")]
    OutOfRange {
        /// cell id
        cell: u32,
        /// input index
        input: u32,
        /// cells in the run
        n_x: usize,
        /// inputs in the run
        n_u: usize,
    },
}

/// Samples, simulates and bounds one pair with an in-process simulator.
pub fn solve_pair(
    params: &SamplingParams,
    sim: &dyn Simulator,
    cell: u32,
    input: u32,
) -> Result<PairResult, WorkerError> {
    solve_pair_with_successors(params, sim, cell, input).map(|(_, r)| r)
}

/// [`solve_pair`], also returning the successors of the pair's points (as [`pair_points`]).
pub fn solve_pair_with_successors(
    params: &SamplingParams,
    sim: &dyn Simulator,
    cell: u32,
    input: u32,
) -> Result<(Vec<f64>, PairResult), WorkerError> {
    check_pair(params, cell, input)?;
    let (xs, ws) = pair_points(params, cell, input);
    let u = &params.inputs[input as usize];
    let k = xs.len() / params.n();
    let us: Vec<f64> = (0..k).flat_map(|_| u.iter().copied()).collect();
    let mut succ = vec![0.0; xs.len()];
    sim.simulate(&xs, &us, &ws, &mut succ)
        .map_err(|source| WorkerError::Simulator {
            cell,
            input,
            source,
        })?;
    let r = bound_from_successors(params, cell, input, &xs, &ws, &succ);
    Ok((succ, r))
}

/// Checks that a pair belongs to the run.
pub fn check_pair(params: &SamplingParams, cell: u32, input: u32) -> Result<(), WorkerError> {
    let (n_x, n_u) = (params.grid.len(), params.inputs.len());
    if cell as usize >= n_x || input as usize >= n_u {
        return Err(WorkerError::OutOfRange {
            cell,
            input,
            n_x,
            n_u,
        });
    }
    Ok(())
}

/// The N sample points of a pair followed by the nominal point (x̂, 0): states and disturbances.
pub fn pair_points(params: &SamplingParams, cell: u32, input: u32) -> (Vec<f64>, Vec<f64>) {
    let mut xs = Vec::new();
    let mut ws = Vec::new();
    params.samples_of(cell as usize, input as usize, &mut xs, &mut ws);
    xs.extend_from_slice(&params.grid.center_vec(cell as usize));
    ws.extend(std::iter::repeat_n(0.0, params.n_w()));
    (xs, ws)
}

/// The growth bound of a pair from its points (as [`pair_points`]) and their successors
/// (the nominal successor last).
pub fn bound_from_successors(
    params: &SamplingParams,
    cell: u32,
    input: u32,
    xs: &[f64],
    ws: &[f64],
    succ: &[f64],
) -> PairResult {
    let n = params.n();
    let nw = params.n_w();
    let ns = params.samples as usize;
    let x_hat = &xs[ns * n..(ns + 1) * n];
    let nominal = &succ[ns * n..(ns + 1) * n];
    let bound = growth_bound(
        &params.growth[input as usize],
        x_hat,
        &xs[..ns * n],
        &ws[..ns * nw],
        &succ[..ns * n],
        nominal,
    );
    PairResult { cell, input, bound }
}

/// Solves many pairs in parallel (in the caller's rayon pool); results in the order given.
pub fn solve_pairs(
    params: &SamplingParams,
    sim: &dyn Simulator,
    pairs: &[(u32, u32)],
) -> Result<Vec<PairResult>, WorkerError> {
    pairs
        .par_iter()
        .map(|&(c, u)| solve_pair(params, sim, c, u))
        .collect()
}

/// Like [`solve_pairs`], also returning the successors of every pair (its points as
/// [`pair_points`], concatenated in pair order).
pub fn solve_pairs_with_successors(
    params: &SamplingParams,
    sim: &dyn Simulator,
    pairs: &[(u32, u32)],
) -> Result<(Vec<f64>, Vec<PairResult>), WorkerError> {
    let parts: Vec<(Vec<f64>, PairResult)> = pairs
        .par_iter()
        .map(|&(cell, input)| solve_pair_with_successors(params, sim, cell, input))
        .collect::<Result<_, WorkerError>>()?;
    let mut all = Vec::new();
    let mut results = Vec::with_capacity(parts.len());
    for (s, r) in parts {
        all.extend(s);
        results.push(r);
    }
    Ok((all, results))
}

/// A Lipschitz-estimation job for one input (Algorithm 2 over X × W).
#[derive(Clone, Debug)]
pub struct LipschitzJob {
    /// Run seed.
    pub seed: u64,
    /// Input index (keys the generator).
    pub input_index: u64,
    /// The input point.
    pub input: Vec<f64>,
    /// Lower corner of X × W (state coordinates, then disturbance).
    pub lo: Vec<f64>,
    /// Upper corner of X × W.
    pub hi: Vec<f64>,
    /// State dimension.
    pub n: usize,
    /// Batches m.
    pub batches: usize,
    /// Pairs per batch.
    pub pairs_per_batch: usize,
    /// Pair distance δ.
    pub delta: f64,
}

/// Batch maxima Γ_j of the slopes of `job`, batches `from..to`, in batch order, with an
/// in-process simulator.
pub fn lipschitz_maxima(
    job: &LipschitzJob,
    sim: &dyn Simulator,
    from: usize,
    to: usize,
) -> Result<Vec<f64>, SimError> {
    (from..to)
        .into_par_iter()
        .map(|b| {
            let (xs, us, ws, pts) = lipschitz_points(job, b);
            let mut succ = vec![0.0; xs.len()];
            sim.simulate(&xs, &us, &ws, &mut succ)?;
            Ok(lipschitz_batch_max(job, &pts, &succ))
        })
        .collect()
}

/// The points of batch `b` of a Lipschitz job: `(xs, us, ws, points)`, the two points of pair i
/// at positions 2i and 2i+1; `points` are the (x, w) concatenations.
pub fn lipschitz_points(job: &LipschitzJob, b: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let d = job.lo.len();
    let n = job.n;
    let np = job.pairs_per_batch;
    let mut xs = Vec::with_capacity(2 * np * n);
    let mut ws = Vec::with_capacity(2 * np * (d - n));
    let mut pts = Vec::with_capacity(2 * np * d);
    let (mut p, mut q) = (vec![0.0; d], vec![0.0; d]);
    for i in 0..np {
        lipschitz_pair(
            job.seed,
            job.input_index,
            b as u64,
            i as u64,
            np as u64,
            &job.lo,
            &job.hi,
            job.delta,
            &mut p,
            &mut q,
        );
        for v in [&p, &q] {
            xs.extend_from_slice(&v[..n]);
            ws.extend_from_slice(&v[n..]);
            pts.extend_from_slice(v);
        }
    }
    let us: Vec<f64> = (0..2 * np)
        .flat_map(|_| job.input.iter().copied())
        .collect();
    (xs, us, ws, pts)
}

/// The largest slope of a batch from its points and successors; infinite when a successor is
/// not finite.
pub fn lipschitz_batch_max(job: &LipschitzJob, pts: &[f64], succ: &[f64]) -> f64 {
    let d = job.lo.len();
    let n = job.n;
    let mut mx = 0.0f64;
    for i in 0..job.pairs_per_batch {
        let (a, b2) = (2 * i, 2 * i + 1);
        if let Some(s) = slope(
            &pts[a * d..(a + 1) * d],
            &pts[b2 * d..(b2 + 1) * d],
            &succ[a * n..(a + 1) * n],
            &succ[b2 * n..(b2 + 1) * n],
        ) {
            mx = if s.is_finite() {
                mx.max(s)
            } else {
                f64::INFINITY
            };
        }
    }
    mx
}

/// Batch maxima of single-coordinate slopes for the covering guarantee's matrix M, batches
/// `from..to` of `job` (its `delta` is relative: the offset in coordinate j is uniform in
/// `±delta·side_j`). Returns, per batch, `n × D` maxima (row k: successor coordinate, column j:
/// state then disturbance coordinate; zero-width columns stay 0).
pub fn coordinate_slope_maxima(
    job: &LipschitzJob,
    sim: &dyn Simulator,
    from: usize,
    to: usize,
) -> Result<Vec<Vec<f64>>, SimError> {
    use ddabs_common::rng::{key, point_in_box, unit, word, Stream};
    let d = job.lo.len();
    let n = job.n;
    (from..to)
        .into_par_iter()
        .map(|b| {
            let np = job.pairs_per_batch;
            let mut xs = Vec::with_capacity(np * (d + 1) * n);
            let mut ws = Vec::with_capacity(np * (d + 1) * (d - n));
            let mut base = vec![0.0; d];
            let mut gaps = vec![0.0; np * d];
            for i in 0..np {
                let k0 = key(
                    job.seed,
                    Stream::CoordinateSlope,
                    0,
                    job.input_index,
                    (b * np + i) as u64,
                );
                point_in_box(k0, &job.lo, &job.hi, &mut base);
                for pt in 0..=d {
                    let mut q = base.clone();
                    if pt > 0 {
                        let j = pt - 1;
                        let side = job.hi[j] - job.lo[j];
                        if side > 0.0 {
                            let off =
                                (2.0 * unit(word(k0, (d + j) as u64)) - 1.0) * job.delta * side;
                            let mut v = base[j] + off;
                            if v > job.hi[j] || v < job.lo[j] {
                                v = base[j] - off;
                            }
                            q[j] = v.clamp(job.lo[j], job.hi[j]);
                            gaps[i * d + j] = (q[j] - base[j]).abs();
                        }
                    }
                    xs.extend_from_slice(&q[..n]);
                    ws.extend_from_slice(&q[n..]);
                }
            }
            let us: Vec<f64> = (0..np * (d + 1))
                .flat_map(|_| job.input.iter().copied())
                .collect();
            let mut succ = vec![0.0; xs.len()];
            sim.simulate(&xs, &us, &ws, &mut succ)?;
            let mut mx = vec![0.0f64; n * d];
            for i in 0..np {
                let b0 = i * (d + 1);
                for j in 0..d {
                    let gap = gaps[i * d + j];
                    if gap <= 0.0 {
                        continue;
                    }
                    for k in 0..n {
                        let s = (succ[(b0 + 1 + j) * n + k] - succ[b0 * n + k]).abs() / gap;
                        mx[k * d + j] = if s.is_finite() {
                            mx[k * d + j].max(s)
                        } else {
                            f64::INFINITY
                        };
                    }
                }
            }
            Ok(mx)
        })
        .collect()
}
