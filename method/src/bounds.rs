//! Stage 3, *bounds*: the growth bound of every pair, through the executor (scenario and cover
//! bounds from samples and LPs) or from the model (the sample-free baselines).
//!
//! Takes the plan and its sampling parameters; gives [`Bounded`]: per pair the status and the
//! post (centre and radius), and the plan's revision after the data have been seen. When sampled
//! slopes exceed an estimated L, L and γ are raised and the pairs they change are re-solved under
//! a new parameter revision; the returned plan is that revision (a given L or M the data refute
//! stops the run instead).

use crate::executor::{Executor, PairList};
use crate::plan::{CoverPlan, LipschitzSource, MRaise, Plan};
use crate::store::BoundStore;
use anyhow::{bail, Context, Result};
use ddabs_common::config::{GrowthBoundKind, Resolved};
use ddabs_common::cover::{padding, CoverGrid};
use ddabs_common::grid::Grid;
use ddabs_common::growth::{PairStatus, RadiusMode};
use ddabs_common::lp::LpMethod;
use ddabs_common::task::{PairResult, SamplingParams};
use ddabs_sim::Model;
use std::collections::BTreeMap;

/// What the bounds stage gives.
pub struct Bounded {
    /// The plan's revision after the data (L and γ raised where sampled slopes exceeded an
    /// estimated L; `growth.radius_scale` stated).
    pub plan: Plan,
    /// The sampling parameters of that revision.
    pub params: SamplingParams,
    /// Per pair: status as bounded (before the domain check).
    pub status: Vec<PairStatus>,
    /// Per pair: the post's centre and radius (in memory, or in the file that becomes
    /// `abstraction.bin`).
    pub bounds: BoundStore,
    /// Pairs per LP method.
    pub methods: BTreeMap<String, usize>,
    /// The pairwise bound's (status, θ₁, θ₂) per pair, which finer refinement levels reuse (empty
    /// unless the bound is pairwise).
    pub theta: Vec<(PairStatus, Vec<f64>, Vec<f64>)>,
    /// Largest slope observed against the nominal successor, per input.
    pub max_slope: Vec<f64>,
    /// Per input: whether the data raised the estimated L.
    pub raised: Vec<bool>,
    /// Simulations so far (the estimation's included).
    pub simulations: u64,
    /// Where non-finite successors first appeared.
    pub nonfinite_detail: Option<String>,
}

/// The per-pair results as they come in.
struct Pairs {
    n: usize,
    n_u: usize,
    status: Vec<PairStatus>,
    bounds: BoundStore,
    method: Vec<LpMethod>,
    theta: Vec<(PairStatus, Vec<f64>, Vec<f64>)>,
    max_slope: Vec<f64>,
    nonfinite_detail: Option<String>,
    /// Covering guarantee with an estimated M: per input, the refuted pairs and, per entry of M
    /// (`n × D`), the largest slope the refutations showed (0 where none).
    m_refuted: Vec<(Vec<u32>, Vec<f64>)>,
}

impl Pairs {
    fn new(n: usize, n_x: usize, n_u: usize, pairwise: bool, bounds: BoundStore) -> Pairs {
        Pairs {
            n,
            n_u,
            status: vec![PairStatus::Valid; n_x * n_u],
            bounds,
            method: vec![LpMethod::ClosedForm; n_x * n_u],
            // the pairwise bound's theta per pair, reused by finer refinement levels
            theta: if pairwise {
                vec![(PairStatus::LpFailed, Vec::new(), Vec::new()); n_x * n_u]
            } else {
                Vec::new()
            },
            max_slope: vec![0.0f64; n_u],
            nonfinite_detail: None,
            m_refuted: vec![(Vec::new(), Vec::new()); n_u],
        }
    }

    /// Stores a pair's result (`center`: also its centre; a re-solve keeps the centre).
    fn store(&mut self, res: &PairResult, center: bool) -> Result<()> {
        let p = res.cell as usize * self.n_u + res.input as usize;
        let b = &res.bound;
        self.method[p] = b.method;
        self.status[p] = b.status;
        self.bounds
            .put(p, center.then_some(&b.center[..]), &b.radius)?;
        if !self.theta.is_empty() {
            self.theta[p] = (b.status, b.theta1.clone(), b.theta2.clone());
        }
        Ok(())
    }
}

/// Bounds every pair of the starting grid. `skip`: the plan's verdict says no controller can come
/// out and the run was not forced, so nothing is sampled (every pair gets the status the verdict
/// proves). `model`: the built-in model, which the sample-free baselines need. `threads`: their
/// pool. `file`: where the bounds are streamed as they arrive (the output folder's
/// [`BOUNDS_FILE`], which becomes its `abstraction.bin`); `None` holds them in memory.
#[allow(clippy::too_many_arguments)]
pub fn bound(
    r: &Resolved,
    plan: Plan,
    params: SamplingParams,
    model: Option<&Model>,
    skip: bool,
    threads: Option<usize>,
    file: Option<&std::path::Path>,
    exec: &mut dyn Executor,
) -> Result<Bounded> {
    let grid = &r.state_grid;
    let (n, n_x, n_u) = (grid.dim(), grid.len(), params.inputs.len());
    tracing::info!(
        n_x,
        n_u,
        samples = params.samples,
        "sampling and bounding every pair"
    );
    let store = match file {
        Some(path) => BoundStore::file(path, n, n_x * n_u)?,
        None => BoundStore::memory(n, n_x * n_u),
    };
    let mut pairs = Pairs::new(n, n_x, n_u, params.pairwise, store);
    let mut simulations = plan.lipschitz_simulations;
    if skip {
        verdict_statuses(&plan, &mut pairs)?;
    } else if plan.growth_bound.sample_free() {
        let m = model.context("this growth bound needs a built-in model")?;
        simulations += baseline_bounds(r, &plan, &params, m, threads, &mut pairs)?;
    } else {
        simulations += sampled_bounds(r, &plan, &params, exec, &mut pairs)?;
    }
    let (plan, params, sims) = raise_estimated_m(r, plan, params, exec, &mut pairs)?;
    simulations += sims;
    let (plan, params, raised, sims) = raise_estimated_l(r, plan, params, exec, &mut pairs)?;
    simulations += sims;
    let plan = state_radius_scale(r.config.growth.radius_scale, plan, &mut pairs.bounds)?;
    pairs.bounds.flush()?;
    let mut counts = [0usize; 3];
    for m in &pairs.method {
        counts[*m as usize] += 1;
    }
    let methods: BTreeMap<String, usize> = [
        (LpMethod::ClosedForm, "closed-form"),
        (LpMethod::Simplex, "simplex"),
        (LpMethod::Clarabel, "clarabel"),
    ]
    .into_iter()
    .filter(|&(m, _)| counts[m as usize] > 0)
    .map(|(m, name)| (name.to_string(), counts[m as usize]))
    .collect();
    Ok(Bounded {
        plan,
        params,
        status: pairs.status,
        bounds: pairs.bounds,
        methods,
        theta: pairs.theta,
        max_slope: pairs.max_slope,
        raised,
        simulations,
        nonfinite_detail: pairs.nonfinite_detail,
    })
}

/// Bounds `pairs` under `params` (revision `revision`) through `exec`, each result checked for
/// the state dimension before `on` sees it: the one sink every bounds pass of a run uses (the
/// starting grid, the raises of L and M, the finer refinement levels). Returns the simulations
/// made.
pub fn bound_each(
    exec: &mut dyn Executor,
    params: &SamplingParams,
    revision: u32,
    pairs: PairList<'_>,
    on: &mut dyn FnMut(&PairResult) -> Result<()>,
) -> Result<u64> {
    let n = params.n();
    exec.bounds(params, revision, pairs, &mut |res: PairResult| {
        let b = &res.bound;
        if b.center.len() != n || b.radius.len() != n {
            bail!(
                "a growth bound for cell {}, input {} has dimension {}, not {n}",
                res.cell,
                res.input,
                b.center.len()
            );
        }
        on(&res)
    })
}

/// The sampling parameters of a finer level `fine` that reuses the starting level's pairwise
/// bound: one nominal successor per pair, no samples.
pub fn nominal_params(params: &SamplingParams, fine: &Grid) -> SamplingParams {
    let mut p = params.clone();
    p.grid = fine.clone();
    p.samples = 0;
    p.pairwise = false;
    p
}

/// The sampling parameters of a finer level `fine` under the covering guarantee: the fine cells'
/// radius, shrink and padding, and the cover grid for their radius.
pub fn cover_params(params: &SamplingParams, fine: &Grid) -> Result<SamplingParams> {
    let Some(cg) = &params.cover else {
        bail!("refinement needs the pairwise bound or the covering guarantee");
    };
    let n = params.n();
    let r_fine = fine.radius();
    let rho: Vec<f64> = r_fine.iter().chain(&params.w_bar).copied().collect();
    let grid_f = CoverGrid::new(cg.counts.clone(), &rho);
    let mut p = params.clone();
    p.grid = fine.clone();
    for g in &mut p.growth {
        g.cell_radius = r_fine.clone();
        g.weight_radius = r_fine.clone();
        if let Some(t) = &mut g.cover {
            t.shrink = grid_f.half_spacing[..n].to_vec();
            t.padding = padding(&t.m, n, &grid_f.half_spacing);
        }
    }
    p.cover = Some(grid_f);
    Ok(p)
}

/// The plan's verdict says no controller can come out: every post provably leaves the domain
/// (out of domain), or none can lie inside the target (not sampled); no sample is needed.
fn verdict_statuses(plan: &Plan, pairs: &mut Pairs) -> Result<()> {
    tracing::warn!(
        "{}; nothing is sampled (--force samples anyway)",
        plan.verdict.reason
    );
    let (n, n_u) = (pairs.n, pairs.n_u);
    let nan = vec![f64::NAN; n];
    for p in 0..pairs.status.len() {
        let u = p % n_u;
        let lam = plan.diagnostics[u].min_post_radius;
        pairs.status[p] = if plan.diagnostics[u].every_post_leaves {
            PairStatus::OutOfDomain
        } else {
            PairStatus::NotSampled
        };
        pairs.bounds.put(p, Some(&nan), &vec![lam; n])?;
    }
    Ok(())
}

/// The sample-free baselines: model, exact and Lipschitz posts need the model (or one nominal
/// successor), no samples. Returns the simulations made.
fn baseline_bounds(
    r: &Resolved,
    plan: &Plan,
    params: &SamplingParams,
    m: &Model,
    threads: Option<usize>,
    pairs: &mut Pairs,
) -> Result<u64> {
    use rayon::prelude::*;
    let grid = &r.state_grid;
    let (n, n_u) = (pairs.n, pairs.n_u);
    let kind = plan.growth_bound;
    let radius0 = grid.radius();
    let pool = ddabs_sim::thread_pool(threads).context("building the thread pool")?;
    let post = |u: usize| BaselinePost {
        kind,
        model: m,
        r: &radius0,
        w_bar: &params.w_bar,
        eta: &grid.eta,
        l: plan.lipschitz[u],
    };
    // every pair's post straight into its place: no per-pair allocation (SCOTS's example has
    // 1.28 M pairs, where allocations cost more than the model); a part at a time when the
    // bounds go to a file
    let np = pairs.status.len();
    let in_file = pairs.bounds.in_memory().is_none();
    let part = if in_file {
        crate::store::PART_PAIRS
    } else {
        np.max(1)
    };
    let mut local = ddabs_common::synthesis::Bounds {
        center: Vec::new(),
        radius: Vec::new(),
    };
    for start in (0..np).step_by(part) {
        let range = start..(start + part).min(np);
        let (into, a) = match pairs.bounds.in_memory_mut() {
            Some(b) => (b, range.start * n),
            None => {
                local.center.resize(range.len() * n, 0.0);
                local.radius.resize(range.len() * n, 0.0);
                (&mut local, 0)
            }
        };
        let e = a + range.len() * n;
        pool.install(|| {
            pairs.status[range.clone()]
                .par_iter_mut()
                .zip(into.center[a..e].par_chunks_mut(n))
                .zip(into.radius[a..e].par_chunks_mut(n))
                .enumerate()
                .with_min_len(1024)
                .for_each_init(
                    || vec![0.0; n],
                    |x, (i, ((status, c), rad))| {
                        let p = range.start + i;
                        let (cell, u) = (p / n_u, p % n_u);
                        grid.center(cell, x);
                        post(u).post_into(x, &params.inputs[u], c, rad);
                        *status = if c.iter().chain(rad.iter()).all(|v| v.is_finite()) {
                            PairStatus::Valid
                        } else {
                            PairStatus::NonFinite
                        };
                    },
                )
        });
        if in_file {
            pairs.bounds.put_part(range.start, &local)?;
        }
    }
    Ok(if kind == GrowthBoundKind::Exact {
        0
    } else {
        pairs.status.len() as u64
    })
}

/// Every pair's bound from samples, through the executor (revision `SAMPLING`). Each result is
/// checked before it is stored: its dimension, a refuted M (the run stops), a slope above a
/// given L (the run stops). Returns the simulations made.
fn sampled_bounds(
    r: &Resolved,
    plan: &Plan,
    params: &SamplingParams,
    exec: &mut dyn Executor,
    pairs: &mut Pairs,
) -> Result<u64> {
    let grid = &r.state_grid;
    let (n, n_x, n_u) = (pairs.n, grid.len(), pairs.n_u);
    let given = plan.lipschitz_source == LipschitzSource::Given;
    let cover_mode = params.cover.is_some();
    let all = PairList::All {
        cells: n_x as u32,
        inputs: n_u as u32,
    };
    let revision = ddabs_common::protocol::revision::SAMPLING;
    bound_each(exec, params, revision, all, &mut |res: &PairResult| {
        let b = &res.bound;
        let u = res.input as usize;
        if b.status == PairStatus::NonFinite && pairs.nonfinite_detail.is_none() {
            pairs.nonfinite_detail = Some(format!("first at cell {}, input {u}", res.cell));
        }
        pairs.max_slope[u] = pairs.max_slope[u].max(b.max_slope);
        if let Some(m) = &b.m_refuted {
            let given = plan
                .cover
                .as_ref()
                .is_none_or(|c| c.m_source == LipschitzSource::Given);
            let d = params.cover.as_ref().map_or(0, |c| c.counts.len());
            let e = m.k as usize * d + m.j as usize;
            if given || e >= n * d {
                bail!(
                    "{}",
                    m_refuted_message(grid, params, res.cell, u, m, plan.cover.as_ref())
                );
            }
            // an estimated M is raised once every bound is in (raise_estimated_m)
            let (cells, worst) = &mut pairs.m_refuted[u];
            worst.resize(n * d, 0.0);
            worst[e] = worst[e].max(m.slope);
            cells.push(res.cell);
        }
        // L plays no part in the covering guarantee
        if !cover_mode && given && b.max_slope > plan.lipschitz[u] * (1.0 + 1e-9) {
            bail!(
                "cell {} (centre {:?}), input {} ({:?}): observed slope {} exceeds the Lipschitz constant {} \
                 given in the configuration; the guarantee would not hold. Give a larger `lipschitz.value`, or \
                 leave it out to estimate it.",
                res.cell,
                grid.center_vec(res.cell as usize),
                u,
                params.inputs[u],
                b.max_slope,
                plan.lipschitz[u],
            );
        }
        pairs.store(res, true)
    })
    .and_then(|sims| {
        no_data_no_bound(&pairs.status, n_x, n_u, params)?;
        Ok(sims)
    })
}

/// No data, no bound: an input every one of whose pairs had non-finite successors stops the run
/// (a simulator answering NaN for everything is broken, not a system without a controller).
fn no_data_no_bound(
    status: &[PairStatus],
    n_x: usize,
    n_u: usize,
    params: &SamplingParams,
) -> Result<()> {
    for u in 0..n_u {
        let bad = (0..n_x)
            .filter(|c| status[c * n_u + u] == PairStatus::NonFinite)
            .count();
        if n_x > 0 && bad == n_x {
            bail!(
                "input {u} ({:?}): every one of the {n_x} pairs had non-finite successors ({} samples each), \
                 so no growth bound of this input can be claimed; a simulator that answers NaN or infinity \
                 at every state is broken (or the system leaves every bound at once): check the simulator \
                 at these states",
                params.inputs[u],
                params.samples
            );
        }
    }
    Ok(())
}

/// An estimated M is never left below a slope the data showed: once every bound is in (so that
/// nothing depends on the order of the results), each refuted entry `M_kj` of input `u` is raised
/// to the largest slope the refutations showed times the estimate's own margin (its estimate over
/// the largest slope the estimation observed for that entry, at least 1 + 1e-9), the padding
/// `Σ_j M_kj c_j` follows, and every pair of the input is padded again: a pair solved in closed
/// form (`λ_k = max_i e_i + pad_k`) by the padding's increase, every other pair and every pair the
/// check refuted re-solved with the check run again. A refutation reports a pair's worst entry
/// only, so a re-solved pair may refute another entry: that is raised in the same way, round after
/// round (round `r` of input `u` under revision `after_raise(r·n_u + u)`), at most
/// [`M_RAISE_ROUNDS`] rounds. Takes the plan and parameters and gives their new revision and the
/// simulations made.
fn raise_estimated_m(
    r: &Resolved,
    plan: Plan,
    params: SamplingParams,
    exec: &mut dyn Executor,
    pairs: &mut Pairs,
) -> Result<(Plan, SamplingParams, u64)> {
    let (mut plan, mut params) = (plan, params);
    let grid = &r.state_grid;
    let (n, n_x, n_u) = (pairs.n, grid.len(), pairs.n_u);
    let refuted = std::mem::take(&mut pairs.m_refuted);
    let mut simulations = 0;
    for (u, (first_cells, first_worst)) in refuted.into_iter().enumerate() {
        let (mut cells, mut worst) = (first_cells, first_worst);
        // in arrival order: sorted, so that nothing depends on it
        cells.sort_unstable();
        let mut round = 0usize;
        while !cells.is_empty() {
            let slot = round * n_u + u;
            if round >= M_RAISE_ROUNDS || slot >= ddabs_common::protocol::revision::MAX_INPUTS {
                bail!(
                    "input {u}: the estimated M was raised {round} times and the data still refutes it (at cell {}); \
                     estimate it with more batches or a smaller `cover.delta`, or give `cover.m`",
                    cells[0]
                );
            }
            let (Some(cp), Some(grid_c)) = (plan.cover.as_ref(), params.cover.as_ref()) else {
                break;
            };
            let Some(terms) = params.growth[u].cover.as_mut() else {
                break;
            };
            let d = grid_c.counts.len();
            let mut raises = Vec::new();
            for e in 0..n * d {
                let (k, j) = (e / d, e % d);
                let old = terms.m[e];
                // (written so that a NaN slope raises nothing)
                let seen = worst.get(e).copied().unwrap_or(0.0);
                if seen.partial_cmp(&old) != Some(std::cmp::Ordering::Greater) {
                    continue;
                }
                let observed = cp.m_max_observed.get(u).map_or(0.0, |m| m[k][j]);
                let estimate = cp.m[u][k][j];
                let margin = if observed > 0.0 && estimate > observed {
                    estimate / observed
                } else {
                    1.0
                }
                .max(1.0 + 1e-9);
                let new = worst[e] * margin;
                terms.m[e] = new;
                raises.push((k, j, old, new));
            }
            let old_pad = terms.padding.clone();
            for k in 0..n {
                terms.padding[k] = (0..d)
                    .map(|j| terms.m[k * d + j] * grid_c.half_spacing[j])
                    .sum();
            }
            let pad = terms.padding.clone();
            plan = plan.with_raised_m(MRaise {
                input: u,
                raises: &raises,
                old_padding: &old_pad,
                padding: &pad,
                cell_radius: &grid.radius(),
                refuted_pairs: cells.len(),
                again: round > 0,
            });
            let mut redo: Vec<(u32, u32)> = cells.iter().map(|&c| (c, u as u32)).collect();
            let method = &pairs.method;
            pairs.bounds.update(|p, _, rad| {
                let closed = p % n_u == u && method[p] == LpMethod::ClosedForm;
                if closed {
                    for k in 0..n {
                        rad[k] += pad[k] - old_pad[k];
                    }
                }
                closed
            })?;
            for c in 0..n_x {
                if pairs.method[c * n_u + u] != LpMethod::ClosedForm {
                    redo.push((c as u32, u as u32));
                }
            }
            redo.sort_unstable();
            redo.dedup();
            let revision = ddabs_common::protocol::revision::after_raise(slot as u32);
            let (mut next_cells, mut next_worst) = (Vec::new(), vec![0.0f64; n * d]);
            let redo = PairList::Listed(&redo);
            simulations += bound_each(exec, &params, revision, redo, &mut |res: &PairResult| {
                if let Some(m) = &res.bound.m_refuted {
                    let e = m.k as usize * d + m.j as usize;
                    if e >= n * d {
                        bail!("a refutation of M names entry ({}, {}) outside M", m.k, m.j);
                    }
                    next_worst[e] = next_worst[e].max(m.slope);
                    next_cells.push(res.cell);
                }
                pairs.store(res, false)
            })?;
            next_cells.sort_unstable();
            (cells, worst) = (next_cells, next_worst);
            round += 1;
        }
    }
    Ok((plan.restated(), params, simulations))
}

/// The most rounds of raising an estimated M (each raises every entry the last round's
/// refutations showed too low).
pub const M_RAISE_ROUNDS: usize = 16;

/// An estimated L is never left below a slope the data showed: it is raised, and γ with it, and
/// the pairs whose radius γ does not simply shift are re-solved under the revision
/// `after_raise(u)`. Takes the plan and parameters and gives their new revision, the inputs raised
/// and the simulations made.
fn raise_estimated_l(
    r: &Resolved,
    plan: Plan,
    params: SamplingParams,
    exec: &mut dyn Executor,
    pairs: &mut Pairs,
) -> Result<(Plan, SamplingParams, Vec<bool>, u64)> {
    let (mut plan, mut params) = (plan, params);
    let grid = &r.state_grid;
    let (n_x, n_u) = (grid.len(), pairs.n_u);
    let given = plan.lipschitz_source == LipschitzSource::Given;
    let cover_mode = params.cover.is_some();
    // only the scenario and pairwise bounds carry a bias that depends on L
    let biased = matches!(
        plan.growth_bound,
        GrowthBoundKind::Scenario | GrowthBoundKind::Pairwise
    );
    let mut raised = vec![false; n_u];
    let mut simulations = 0;
    for u in 0..n_u {
        let slope = pairs.max_slope[u];
        // (written so that a NaN slope raises nothing)
        let above = slope > plan.lipschitz[u];
        if !biased || given || cover_mode || !above {
            continue;
        }
        raised[u] = true;
        let g = &r.config.growth;
        let old_gamma = plan.gamma[u];
        let bias;
        (plan, bias) =
            plan.with_raised_l(g, params.pairwise, u, slope, &grid.radius(), &params.w_bar);
        params.growth[u].lipschitz = slope;
        params.growth[u].gamma = bias.gamma;
        let shift = (bias.gamma - old_gamma)
            * if g.radius == RadiusMode::Paper {
                2.0
            } else {
                1.0
            };
        let mut redo = Vec::new();
        // lambda = max_i e_i + gamma: only gamma moves
        let method = &pairs.method;
        pairs.bounds.update(|p, _, rad| {
            let closed = p % n_u == u && method[p] == LpMethod::ClosedForm;
            if closed {
                for v in rad.iter_mut() {
                    *v += shift;
                }
            }
            closed
        })?;
        for c in 0..n_x {
            let p = c * n_u + u;
            if pairs.method[p] == LpMethod::ClosedForm {
                if params.pairwise {
                    for v in &mut pairs.theta[p].2 {
                        *v += bias.gamma - old_gamma;
                    }
                }
            } else {
                redo.push((c as u32, u as u32));
            }
        }
        if !redo.is_empty() {
            let revision = ddabs_common::protocol::revision::after_raise(u as u32);
            let redo = PairList::Listed(&redo);
            simulations += bound_each(exec, &params, revision, redo, &mut |res: &PairResult| {
                pairs.store(res, false)
            })?;
        }
    }
    Ok((plan.restated(), params, raised, simulations))
}

/// `growth.radius_scale` (a test hook for `ddabs falsify`): every post radius scaled, and the
/// plan's revision that says so ([`Plan::radius_scaled`]).
fn state_radius_scale(scale: f64, plan: Plan, bounds: &mut BoundStore) -> Result<Plan> {
    if scale == 1.0 {
        return Ok(plan);
    }
    bounds.update(|_, _, rad| {
        for v in rad.iter_mut() {
            *v *= scale;
        }
        true
    })?;
    Ok(plan.radius_scaled(scale))
}

/// The file of the output folder the growth bounds are streamed to while a run goes on; it
/// becomes `abstraction.bin` when the outputs are written (and is deleted if the run fails).
pub const BOUNDS_FILE: &str = "abstraction.bounds.partial";

/// A sample-free baseline's posts for cells of radius `r`:
/// - `model`: SCOTS v0.2's: the radius starts at `r + eta·1e-10`, goes through the model's growth
///   bound, and the post is `x' ± (r' + eta·1e-10)` about the nominal successor `x'`;
/// - `exact`: the interval hull of the linear model's reachable set;
/// - `lipschitz`: `x' ± L·max(r, w̄)`.
pub struct BaselinePost<'a> {
    /// Which baseline.
    pub kind: GrowthBoundKind,
    /// The built-in model.
    pub model: &'a Model,
    /// The cell radius.
    pub r: &'a [f64],
    /// The disturbance bound w̄.
    pub w_bar: &'a [f64],
    /// The grid's cell width (SCOTS's padding).
    pub eta: &'a [f64],
    /// L of the input (`lipschitz`).
    pub l: f64,
}

impl BaselinePost<'_> {
    /// The post `(centre, radius)` of the cell centred at `x` under input `u`.
    pub fn of(&self, x: &[f64], u: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = x.len();
        let (mut c, mut rad) = (vec![0.0; n], vec![0.0; n]);
        self.post_into(x, u, &mut c, &mut rad);
        (c, rad)
    }

    /// [`BaselinePost::of`] into `c` and `rad` (the state's dimension each), allocating only for
    /// the exact hull.
    pub fn post_into(&self, x: &[f64], u: &[f64], c: &mut [f64], rad: &mut [f64]) {
        let (m, r, w_bar) = (self.model, self.r, self.w_bar);
        if self.kind == GrowthBoundKind::Exact {
            let lin = m.linear.as_ref().expect("checked by the plan");
            let (hc, hr) = lin.exact_hull(x, r, u, w_bar);
            c.copy_from_slice(&hc);
            rad.copy_from_slice(&hr);
            return;
        }
        // the undisturbed successor: w = 0 in every disturbance coordinate
        const ON_STACK: usize = 16;
        let zeros;
        let zero: &[f64] = if w_bar.len() <= ON_STACK {
            &[0.0; ON_STACK][..w_bar.len()]
        } else {
            zeros = vec![0.0; w_bar.len()];
            &zeros
        };
        match self.kind {
            GrowthBoundKind::Model => {
                // SCOTS's padding: eta·1e-10 on the radius before and after the growth bound
                let (mut stack, mut heap) = ([0.0; ON_STACK], Vec::new());
                let r0: &mut [f64] = if r.len() <= ON_STACK {
                    &mut stack[..r.len()]
                } else {
                    heap.resize(r.len(), 0.0);
                    &mut heap
                };
                for (k, r0k) in r0.iter_mut().enumerate() {
                    *r0k = r[k] + self.eta[k] * 1e-10;
                }
                let mb = m
                    .model_based
                    .as_ref()
                    .expect("checked by the plan: a model-based bound needs one");
                if !mb.successor_and_growth(x, u, r0, w_bar, c, rad) {
                    m.sim.step(x, u, zero, c);
                    mb.growth_bound_into(r0, u, w_bar, rad);
                }
                for (k, v) in rad.iter_mut().enumerate() {
                    *v += self.eta[k] * 1e-10;
                }
            }
            _ => {
                m.sim.step(x, u, zero, c);
                let spread = r.iter().chain(w_bar).cloned().fold(0.0, f64::max);
                rad.fill(self.l * spread);
            }
        }
    }
}

/// The error of a run whose matrix M the neighbour check refuted, with everything a user needs
/// to act on it.
pub fn m_refuted_message(
    grid: &ddabs_common::grid::Grid,
    params: &SamplingParams,
    cell: u32,
    input: usize,
    m: &ddabs_common::growth::MRefutation,
    cover: Option<&CoverPlan>,
) -> String {
    let n = grid.dim();
    let j = m.j as usize;
    let wrt = if j < n {
        format!("x_{j}")
    } else {
        format!("w_{}", j - n)
    };
    format!(
        "cell {cell} (centre {:?}, eta {:?}), input {input} ({:?}): neighbouring grid samples {:?} and {:?} show a \
         slope {} of successor coordinate x_{} with respect to {wrt} above M = {}; the covering guarantee would not \
         hold. {}",
        grid.center_vec(cell as usize),
        grid.eta,
        params.inputs[input],
        m.points[0],
        m.points[1],
        m.slope,
        m.k,
        m.m,
        if cover.is_some_and(|c| c.m_source == LipschitzSource::Given) {
            "M was given in the configuration: give a larger `cover.m`"
        } else {
            "M was estimated: estimate it with more batches or a smaller `cover.delta`, or give `cover.m`"
        },
    )
}
