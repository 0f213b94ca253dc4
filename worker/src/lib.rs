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
    let g = &params.growth[input as usize];
    if ns == 0 {
        // nominal successor only (a finer refinement level): the radius comes from elsewhere
        let finite = nominal.iter().all(|v| v.is_finite());
        let bound = ddabs_common::growth::GrowthBound {
            status: if finite {
                ddabs_common::growth::PairStatus::Valid
            } else {
                ddabs_common::growth::PairStatus::NonFinite
            },
            center: nominal.to_vec(),
            radius: vec![0.0; n],
            theta1: Vec::new(),
            theta2: vec![0.0; n],
            max_slope: 0.0,
            method: ddabs_common::lp::LpMethod::ClosedForm,
            detail: None,
            m_refuted: None,
        };
        return PairResult { cell, input, bound };
    }
    if params.pairwise {
        // rows over the pairs (d_a, d_b): spreads |x_a - x_b| against |x'_a - x'_b|, i.e. the
        // nominal form with x̂ = 0 and nominal = 0 applied to the differences
        let np = ns / 2;
        let dx: Vec<f64> = (0..np * n).map(|i| xs[i] - xs[np * n + i]).collect();
        let dw: Vec<f64> = (0..np * nw).map(|i| ws[i] - ws[np * nw + i]).collect();
        let ds: Vec<f64> = (0..np * n).map(|i| succ[i] - succ[np * n + i]).collect();
        let zero = vec![0.0; n];
        let mut bound = growth_bound(g, &zero, &dx, &dw, &ds, &zero);
        if nominal.iter().all(|v| v.is_finite()) {
            bound.center = nominal.to_vec();
        } else {
            bound.status = ddabs_common::growth::PairStatus::NonFinite;
        }
        return PairResult { cell, input, bound };
    }
    let mut bound = growth_bound(
        g,
        x_hat,
        &xs[..ns * n],
        &ws[..ns * nw],
        &succ[..ns * n],
        nominal,
    );
    if let (Some(grid), Some(terms)) = (&params.cover, &g.cover) {
        // the data's check of M: every pair of neighbouring grid samples
        let d = n + nw;
        let pts: Vec<f64> = (0..ns)
            .flat_map(|i| {
                xs[i * n..(i + 1) * n]
                    .iter()
                    .chain(&ws[i * nw..(i + 1) * nw])
                    .copied()
            })
            .collect();
        debug_assert_eq!(pts.len(), ns * d);
        bound.m_refuted = ddabs_common::cover::refute(grid, &pts, &succ[..ns * n], n, &terms.m);
    }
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
    /// Pair distance δ (for `coordinate` jobs: the neighbour's offset as a fraction of each side).
    pub delta: f64,
    /// Single-coordinate slopes for the covering guarantee's M (each batch gives `n × D`
    /// maxima) instead of Algorithm 2's pairs (one maximum per batch).
    pub coordinate: bool,
}

impl LipschitzJob {
    /// Sample-space dimension D (state, then disturbance).
    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    /// Maxima per batch: 1 for Algorithm 2, `n × D` for coordinate slopes.
    pub fn width(&self) -> usize {
        if self.coordinate {
            self.n * self.dim()
        } else {
            1
        }
    }

    /// Points simulated per base point: 2 for a pair, `D + 1` for a base point and its
    /// neighbours.
    pub fn points_per_group(&self) -> usize {
        if self.coordinate {
            self.dim() + 1
        } else {
            2
        }
    }

    /// Simulations of the whole job.
    pub fn simulations(&self) -> u64 {
        (self.batches * self.pairs_per_batch * self.points_per_group()) as u64
    }
}

/// Batch maxima of `job`, batches `from..to`, in batch order and flattened ([`LipschitzJob::width`]
/// values per batch), with an in-process simulator.
pub fn lipschitz_maxima(
    job: &LipschitzJob,
    sim: &dyn Simulator,
    from: usize,
    to: usize,
) -> Result<Vec<f64>, SimError> {
    let per: Vec<Vec<f64>> = (from..to)
        .into_par_iter()
        .map(|b| {
            let (xs, us, ws, pts) = lipschitz_points(job, b);
            let mut succ = vec![0.0; xs.len()];
            sim.simulate(&xs, &us, &ws, &mut succ)?;
            Ok(batch_maxima(job, &pts, &succ))
        })
        .collect::<Result<_, SimError>>()?;
    Ok(per.concat())
}

/// The maxima of one batch from its points and successors: Algorithm 2's largest slope, or the
/// `n × D` largest single-coordinate slopes of a `coordinate` job.
pub fn batch_maxima(job: &LipschitzJob, pts: &[f64], succ: &[f64]) -> Vec<f64> {
    if job.coordinate {
        coordinate_batch_max(job, pts, succ)
    } else {
        vec![lipschitz_batch_max(job, pts, succ)]
    }
}

/// The points of batch `b` of a Lipschitz job: `(xs, us, ws, points)`; `points` are the (x, w)
/// concatenations. Algorithm 2: the two points of pair i at positions 2i and 2i+1. Coordinate
/// jobs: base point i at `i (D + 1)`, followed by its neighbour in each coordinate.
pub fn lipschitz_points(job: &LipschitzJob, b: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    if job.coordinate {
        return coordinate_points(job, b);
    }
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

/// The points of batch `b` of a coordinate job: per base point (uniform in `lo..hi`, keyed by
/// stream `CoordinateSlope`), the point itself and one neighbour per coordinate j that differs in
/// j only, by an offset of magnitude uniform in `[delta/2, delta]·side_j` and random sign
/// (reflected to stay inside the box).
fn coordinate_points(job: &LipschitzJob, b: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    use ddabs_common::rng::{key, point_in_box, unit, word, Stream};
    let d = job.dim();
    let n = job.n;
    let np = job.pairs_per_batch;
    let mut xs = Vec::with_capacity(np * (d + 1) * n);
    let mut ws = Vec::with_capacity(np * (d + 1) * (d - n));
    let mut pts = Vec::with_capacity(np * (d + 1) * d);
    let mut base = vec![0.0; d];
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
                    // magnitude in [delta/2, delta]·side: tiny offsets would turn rounding into slope
                    let t = 2.0 * unit(word(k0, (d + j) as u64)) - 1.0;
                    let off = t.signum() * (0.5 + 0.5 * t.abs()) * job.delta * side;
                    let mut v = base[j] + off;
                    if v > job.hi[j] || v < job.lo[j] {
                        v = base[j] - off;
                    }
                    q[j] = v.clamp(job.lo[j], job.hi[j]);
                }
            }
            xs.extend_from_slice(&q[..n]);
            ws.extend_from_slice(&q[n..]);
            pts.extend_from_slice(&q);
        }
    }
    let us: Vec<f64> = (0..np * (d + 1))
        .flat_map(|_| job.input.iter().copied())
        .collect();
    (xs, us, ws, pts)
}

/// The `n × D` largest single-coordinate slopes of a coordinate batch (row k: successor
/// coordinate, column j: state then disturbance coordinate; zero-width columns stay 0; a
/// non-finite successor makes its entries infinite).
pub fn coordinate_batch_max(job: &LipschitzJob, pts: &[f64], succ: &[f64]) -> Vec<f64> {
    let d = job.dim();
    let n = job.n;
    let mut mx = vec![0.0f64; n * d];
    for i in 0..job.pairs_per_batch {
        let b0 = i * (d + 1);
        for j in 0..d {
            let gap = (pts[(b0 + 1 + j) * d + j] - pts[b0 * d + j]).abs();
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
    mx
}
