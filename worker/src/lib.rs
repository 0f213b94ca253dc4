//! `ddabs-worker`: the solver node's work. Given a task (pairs of a run and the run's sampling
//! parameters) and a simulator, it draws the samples, asks the simulator, solves the scenario
//! LPs and returns growth bounds. It holds no run state beyond the task.
//!
//! Parallelism uses the caller's rayon pool (`pool.install(...)`); nothing here creates global
//! state.

#![warn(missing_docs)]

pub mod node;
pub mod record;

use ddabs_common::growth::growth_bound;
use ddabs_common::lipschitz::{batch_maxima, lipschitz_points, LipschitzJob};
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
