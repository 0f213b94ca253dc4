//! One task, whoever runs it: [`run_task`] draws a task's points, simulates them with a simulator
//! in this process and reduces them to its result (growth bounds or batch maxima), in the caller's
//! rayon pool. The bus worker, the in-process executor and any other executor call it; a worker
//! whose simulator is elsewhere builds the same request with [`bounds_request`] and reduces the
//! answer with [`bounds_of`] or [`lipschitz_of`], so the result depends only on the task.

use ddabs_common::growth::growth_bound;
use ddabs_common::lipschitz::{batch_maxima, lipschitz_points, LipschitzJob};
use ddabs_common::protocol::{ResultBody, RunParams, SimRequest, TaskKind};
use ddabs_common::task::{PairResult, SamplingParams};
use ddabs_sim::{SimError, Simulator};
use rayon::prelude::*;

/// Errors of a task.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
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
    /// A Lipschitz task outside the run's estimation.
    #[error("Lipschitz task outside the run: input {input}, batches {from}..{to}")]
    LipschitzOutside {
        /// input index
        input: u32,
        /// first batch
        from: u32,
        /// one past the last batch
        to: u32,
    },
    /// The simulator refused a Lipschitz batch.
    #[error("the simulator failed on the Lipschitz batches of input {input}: {source}")]
    LipschitzSimulator {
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
) -> Result<PairResult, TaskError> {
    solve_pair_with_successors(params, sim, cell, input).map(|(_, r)| r)
}

/// [`solve_pair`], also returning the successors of the pair's points (as [`pair_points`]).
pub fn solve_pair_with_successors(
    params: &SamplingParams,
    sim: &dyn Simulator,
    cell: u32,
    input: u32,
) -> Result<(Vec<f64>, PairResult), TaskError> {
    check_pair(params, cell, input)?;
    let (xs, ws) = pair_points(params, cell, input);
    let u = &params.inputs[input as usize];
    let k = xs.len() / params.n();
    let us: Vec<f64> = (0..k).flat_map(|_| u.iter().copied()).collect();
    let mut succ = vec![0.0; xs.len()];
    sim.simulate(&xs, &us, &ws, &mut succ)
        .map_err(|source| TaskError::Simulator {
            cell,
            input,
            source,
        })?;
    let r = bound_from_successors(params, cell, input, &xs, &ws, &succ);
    Ok((succ, r))
}

/// Checks that a pair belongs to the run.
pub fn check_pair(params: &SamplingParams, cell: u32, input: u32) -> Result<(), TaskError> {
    let (n_x, n_u) = (params.grid.len(), params.inputs.len());
    if cell as usize >= n_x || input as usize >= n_u {
        return Err(TaskError::OutOfRange {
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
) -> Result<Vec<PairResult>, TaskError> {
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
) -> Result<(Vec<f64>, Vec<PairResult>), TaskError> {
    let parts: Vec<(Vec<f64>, PairResult)> = pairs
        .par_iter()
        .map(|&(cell, input)| solve_pair_with_successors(params, sim, cell, input))
        .collect::<Result<_, TaskError>>()?;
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

/// Batch maxima of `job`, batches `from..to` (flattened as [`lipschitz_maxima`]), and, when
/// `keep`, the successors of every batch one after the other (for a recording).
pub fn lipschitz_batches(
    job: &LipschitzJob,
    sim: &dyn Simulator,
    from: usize,
    to: usize,
    keep: bool,
) -> Result<(Vec<f64>, Vec<f64>), SimError> {
    let parts: Vec<(Vec<f64>, Vec<f64>)> = (from..to)
        .into_par_iter()
        .map(|b| {
            let (xs, us, ws, pts) = lipschitz_points(job, b);
            let mut succ = vec![0.0; xs.len()];
            sim.simulate(&xs, &us, &ws, &mut succ)?;
            let m = batch_maxima(job, &pts, &succ);
            Ok((m, if keep { succ } else { Vec::new() }))
        })
        .collect::<Result<_, SimError>>()?;
    let (m, s): (Vec<Vec<f64>>, Vec<Vec<f64>>) = parts.into_iter().unzip();
    Ok((m.concat(), s.concat()))
}

/// What one task gave: its result, the simulations it made and, when asked for, the successors
/// of its points (in the order a recording keeps them).
#[derive(Debug)]
pub struct Done {
    /// Growth bounds or batch maxima.
    pub body: ResultBody,
    /// Simulations made.
    pub simulations: u64,
    /// The successors (empty unless `keep_successors`).
    pub successors: Vec<f64>,
}

/// The Lipschitz job of a task for input `input`, batches `from..to`, checked against the run.
pub fn lipschitz_job(
    params: &RunParams,
    input: u32,
    from: u32,
    to: u32,
) -> Result<LipschitzJob, TaskError> {
    let s = &params.sampling;
    if input as usize >= s.inputs.len() || from > to || to > params.lipschitz.batches {
        return Err(TaskError::LipschitzOutside { input, from, to });
    }
    Ok(params
        .lipschitz
        .job(s.seed, input as u64, &s.inputs[input as usize], s.n()))
}

/// A bounds task's pairs checked against the run, then drawn, simulated and bounded in the
/// caller's pool; with `keep`, also their successors (as [`solve_pairs_with_successors`]).
pub fn bounds_task(
    s: &SamplingParams,
    pairs: &[(u32, u32)],
    sim: &dyn Simulator,
    keep: bool,
) -> Result<(Vec<f64>, Vec<PairResult>), TaskError> {
    for &(c, u) in pairs {
        check_pair(s, c, u)?;
    }
    if keep {
        solve_pairs_with_successors(s, sim, pairs)
    } else {
        Ok((Vec::new(), solve_pairs(s, sim, pairs)?))
    }
}

/// Runs one task with `sim` in this process, in the caller's rayon pool: a bounds task's pairs
/// drawn, simulated and bounded; a Lipschitz task's batches drawn, simulated and reduced to their
/// maxima. Every id is checked against the run first. The result depends only on `params`,
/// `kind` and what `sim` answers.
pub fn run_task(
    params: &RunParams,
    kind: &TaskKind,
    sim: &dyn Simulator,
    keep_successors: bool,
) -> Result<Done, TaskError> {
    let s = &params.sampling;
    match kind {
        TaskKind::Bounds { pairs } => {
            let (successors, results) = bounds_task(s, pairs, sim, keep_successors)?;
            Ok(Done {
                body: ResultBody::Bounds(results),
                simulations: pairs.len() as u64 * (s.samples + 1),
                successors,
            })
        }
        &TaskKind::Lipschitz { input, from, to } => {
            let job = lipschitz_job(params, input, from, to)?;
            let (maxima, successors) =
                lipschitz_batches(&job, sim, from as usize, to as usize, keep_successors)
                    .map_err(|source| TaskError::LipschitzSimulator { input, source })?;
            Ok(Done {
                body: ResultBody::Lipschitz(maxima),
                simulations: lipschitz_simulations(&job, from, to),
                successors,
            })
        }
    }
}

/// The simulations batches `from..to` of `job` make.
pub fn lipschitz_simulations(job: &LipschitzJob, from: u32, to: u32) -> u64 {
    (to - from) as u64 * (job.points_per_group() * job.pairs_per_batch) as u64
}

/// The request a bounds task sends a simulator elsewhere: keyed blocks (the simulator
/// regenerates the points), or, on a cover grid, whose points are not keyed, the points
/// themselves. Its successors come back in pair order, each pair's points as [`pair_points`].
pub fn bounds_request(params: &RunParams, pairs: &[(u32, u32)]) -> SimRequest {
    let s = &params.sampling;
    let n = s.n();
    if s.cover.is_some() {
        let (mut xs, mut us, mut ws) = (Vec::new(), Vec::new(), Vec::new());
        for &(c, u) in pairs {
            let (x, w) = pair_points(s, c, u);
            for _ in 0..x.len() / n {
                us.extend_from_slice(&s.inputs[u as usize]);
            }
            xs.extend(x);
            ws.extend(w);
        }
        points_request(params, xs, us, ws)
    } else {
        SimRequest::Keyed {
            tau: params.tau,
            options: params.options.clone(),
            seed: s.seed,
            n: n as u32,
            blocks: pairs
                .iter()
                .flat_map(|&(c, u)| s.keyed_blocks(c, u))
                .collect(),
        }
    }
}

/// A request for explicit points under the run's τ and options.
pub fn points_request(params: &RunParams, xs: Vec<f64>, us: Vec<f64>, ws: Vec<f64>) -> SimRequest {
    SimRequest::Points {
        tau: params.tau,
        options: params.options.clone(),
        xs,
        us,
        ws,
    }
}

/// The points of a Lipschitz task's batches `from..to` as one request, and each batch's point
/// layout for [`lipschitz_of`].
pub fn lipschitz_request(
    params: &RunParams,
    job: &LipschitzJob,
    from: u32,
    to: u32,
) -> (SimRequest, Vec<Vec<f64>>) {
    let (mut xs, mut us, mut ws, mut pts) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for b in from..to {
        let (x, u, w, p) = lipschitz_points(job, b as usize);
        xs.extend(x);
        us.extend(u);
        ws.extend(w);
        pts.push(p);
    }
    (points_request(params, xs, us, ws), pts)
}

/// The growth bounds of a bounds task from the successors of [`bounds_request`] (pair order,
/// `(N + 1)·n` values per pair), in the caller's pool.
pub fn bounds_of(s: &SamplingParams, pairs: &[(u32, u32)], succ: &[f64]) -> Vec<PairResult> {
    let per = (s.samples as usize + 1) * s.n();
    pairs
        .par_iter()
        .enumerate()
        .map(|(i, &(c, u))| {
            let (xs, ws) = pair_points(s, c, u);
            bound_from_successors(s, c, u, &xs, &ws, &succ[i * per..(i + 1) * per])
        })
        .collect()
}

/// The batch maxima of a Lipschitz task from the successors of [`lipschitz_request`].
pub fn lipschitz_of(job: &LipschitzJob, pts: &[Vec<f64>], succ: &[f64], n: usize) -> Vec<f64> {
    let per = job.points_per_group() * job.pairs_per_batch * n;
    pts.iter()
        .enumerate()
        .flat_map(|(i, p)| batch_maxima(job, p, &succ[i * per..(i + 1) * per]))
        .collect()
}
