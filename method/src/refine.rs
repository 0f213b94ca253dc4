//! Abstraction refinement (paper §5): levels of halving cells after the starting grid.
//!
//! - Scenario guarantee: the starting level's pairs carry the pairwise bound (θ₁, θ₂ from 2N
//!   samples); every finer cell gets the radius `θ₁ r_fine + θ₂` of its parent pair around one
//!   simulated successor of its own centre (w = 0). No new LP.
//! - Covering guarantee: the pairs of cells not yet winning are re-solved with the nominal cover
//!   bound on the finer grid (padding halves with the cells); cells inside the previous level's
//!   winning domain keep their parent's post box, which contains their reachable set (sound) and
//!   keeps them winning.
//!
//! The run stops at the first level whose controller wins from the initial state.

use crate::bounds::{bound_each, cover_params, m_refuted_message, nominal_params};
use crate::executor::Executor;
use crate::level::{initial_wins, won, Level, LevelSummary};
use anyhow::{bail, Result};
use ddabs_common::config::Resolved;
use ddabs_common::grid::Grid;
use ddabs_common::growth::{PairStatus, RadiusMode};
use ddabs_common::synthesis::Bounds;
use ddabs_common::task::{PairResult, SamplingParams};
use std::time::Instant;

/// What a level cost and how its bounds came about.
pub struct LevelAccount<'a> {
    /// The level (0: the starting grid).
    pub level: u32,
    /// Pairs that kept a bound from the level before.
    pub reused: u64,
    /// Pairs bounded anew.
    pub solved: u64,
    /// How the bounds came about, in words.
    pub bounds: &'a str,
    /// Simulations of the level.
    pub simulations: u64,
    /// Seconds of the level.
    pub seconds: f64,
}

/// The summary entry of a level.
pub fn summarize(r: &Resolved, level: &Level, a: LevelAccount) -> LevelSummary {
    LevelSummary {
        level: a.level,
        eta: level.grid.eta.clone(),
        cells: level.grid.len(),
        valid_pairs: level.abs.valid_pairs(),
        winning_cells: level.solved.game.winning_cells(),
        initial_state_winning: initial_wins(r, level),
        pairs_reused: a.reused,
        pairs_solved: a.solved,
        bounds: a.bounds.to_string(),
        simulations: a.simulations,
        seconds: a.seconds,
    }
}

/// Everything the finer levels need from the starting one.
pub struct Start<'a> {
    /// The run's (level-0) sampling parameters.
    pub params: &'a SamplingParams,
    /// Status, θ₁ (row-major n × n, empty in the constant form) and θ₂ per level-0 pair
    /// (pairwise).
    pub theta: &'a [(PairStatus, Vec<f64>, Vec<f64>)],
    /// Scale applied to every post radius (the `radius_scale` test hook).
    pub radius_scale: f64,
    /// The covering guarantee's plan (for error messages).
    pub cover: Option<&'a crate::plan::CoverPlan>,
}

/// Pairwise refinement, after the starting level's bounds: why no finer level down to
/// `max_levels` can win from a cell outside the target, or `None` when one might.
///
/// Every finer post of a level-0 pair has radius `θ₁ r_l + θ₂` (known now, before any nominal
/// successor is simulated). A pair is hopeless when, on every finer level, its bound is invalid,
/// its post is wider than the grid's extent (it leaves the domain) or, for reach-type games, wider
/// than the target's bounding box in some coordinate (it cannot lie inside the target). When every
/// pair is hopeless, no post of any finer level lies inside the target, so no cell outside the
/// target reaches it in one step, hence in any number of steps (reach-avoid: the winning domain is
/// the target; reach-and-stay: the invariant part needs posts inside the target too).
pub fn hopeless(r: &Resolved, start: &Start, coarse0: &Grid, max_levels: u32) -> Option<String> {
    let params = start.params;
    if !params.pairwise || max_levels < 2 {
        return None;
    }
    let n = params.n();
    let n_u = params.inputs.len();
    let mut grids = Vec::new();
    let mut g = coarse0.clone();
    for _ in 1..max_levels {
        g = g.refined()?;
        grids.push(g.clone());
    }
    let finest = grids.last()?;
    let ext = finest.extent();
    let width: Vec<f64> = (0..n).map(|k| ext.hi[k] - ext.lo[k]).collect();
    let target = crate::plan::target_widths(&r.spec, finest);
    let (mut invalid, mut leaves, mut nofit) = (0u64, 0u64, 0u64);
    let mut smallest = vec![f64::INFINITY; n];
    let mut lam = vec![0.0; n];
    for (p, (st, th1, th2)) in start.theta.iter().enumerate() {
        if *st != PairStatus::Valid {
            invalid += 1;
            continue;
        }
        let u = p % n_u;
        let mut left = false;
        let mut unfit = false;
        for (l, lg) in grids.iter().enumerate() {
            let rl = lg.radius();
            fine_radius(params, u, th1, th2, &rl, start.radius_scale, &mut lam);
            if l + 1 == grids.len() {
                for k in 0..n {
                    smallest[k] = smallest[k].min(2.0 * lam[k]);
                }
            }
            let out = (0..n).any(|k| 2.0 * lam[k] > width[k] * (1.0 + 1e-9));
            let fits = target
                .as_ref()
                .is_none_or(|t| crate::plan::post_can_fit(&lam, t, &width));
            if !out && fits {
                return None;
            }
            // counted by what holds on the finest level
            left = out;
            unfit = !fits;
        }
        if left {
            leaves += 1;
        } else if unfit {
            nofit += 1;
        }
    }
    let total = start.theta.len() as u64;
    let against = match &target {
        Some(t) => format!(" against the target's bounding box {t:.4?}"),
        None => String::new(),
    };
    Some(format!(
        "after the starting level's pairwise bounds, every finer post \
         theta_1 r + theta_2 of the {total} pairs, on each of the levels down to eta {:?}, is wider than the domain \
         ({leaves} pairs), wider than the target's bounding box in some coordinate ({nofit} pairs), or has an \
         invalid bound ({invalid} pairs); the narrowest post of the finest level is {smallest:.4?} wide per \
         coordinate{against}. So no post lies inside the target and no cell outside it can reach it; the finer \
         levels were not run (--force runs them)",
        finest.eta
    ))
}

/// Runs the finer levels after `first`, until the initial state wins or `max_levels` is reached.
/// Returns the last level, one summary per finer level and the simulations made.
pub fn finer_levels(
    r: &Resolved,
    exec: &mut dyn Executor,
    start: &Start,
    first: Level,
    max_levels: u32,
) -> Result<(Level, Vec<LevelSummary>, u64)> {
    let params = start.params;
    let n_u = params.inputs.len();
    let mut cur = first;
    let mut out = Vec::new();
    let mut simulations = 0u64;
    let coarse0 = cur.grid.clone();
    for l in 1..max_levels {
        if won(r, &cur) {
            break;
        }
        let t = Instant::now();
        let Some(fine) = cur.grid.refined() else {
            bail!("refinement level {l}: the grid cannot be refined further");
        };
        let revision = ddabs_common::protocol::revision::level(l);
        let fb = if params.pairwise {
            pairwise_level(exec, start, &coarse0, &fine, revision)?
        } else {
            cover_level(exec, start, &cur, &fine, l, revision)?
        };
        let FineBounds {
            status,
            bounds,
            reused,
            solved,
            simulations: sims,
            words,
        } = fb;
        let n = params.n();
        let bounds = crate::store::BoundStore::of(bounds, n);
        let (level, _, _) = crate::level::synthesize(r, &fine, n_u, status, bounds)?;
        simulations += sims;
        let s = summarize(
            r,
            &level,
            LevelAccount {
                level: l,
                reused,
                solved,
                bounds: &words,
                simulations: sims,
                seconds: t.elapsed().as_secs_f64(),
            },
        );
        tracing::info!(
            level = l,
            cells = s.cells,
            winning = s.winning_cells,
            initial = ?s.initial_state_winning,
            "refinement level done"
        );
        out.push(s);
        cur = level;
    }
    Ok((cur, out, simulations))
}

/// A finer level's bounds and how they came about.
struct FineBounds {
    status: Vec<PairStatus>,
    bounds: Bounds,
    reused: u64,
    solved: u64,
    simulations: u64,
    words: String,
}

impl FineBounds {
    fn new(n: usize, n_x: usize, n_u: usize) -> FineBounds {
        FineBounds {
            status: vec![PairStatus::Valid; n_x * n_u],
            bounds: Bounds {
                center: vec![0.0; n_x * n_u * n],
                radius: vec![0.0; n_x * n_u * n],
            },
            reused: 0,
            solved: 0,
            simulations: 0,
            words: String::new(),
        }
    }
}

/// A finer level under the pairwise bound: one nominal successor per fine pair, the radius from
/// the θ of its level-0 ancestor.
fn pairwise_level(
    exec: &mut dyn Executor,
    start: &Start,
    coarse0: &Grid,
    fine: &Grid,
    revision: u32,
) -> Result<FineBounds> {
    let params = start.params;
    let (n, n_x, n_u) = (params.n(), fine.len(), params.inputs.len());
    let r_fine = fine.radius();
    let mut fb = FineBounds::new(n, n_x, n_u);
    let (status, bounds) = (&mut fb.status, &mut fb.bounds);
    // one nominal successor per fine pair; theta of the level-0 ancestor
    let p = nominal_params(params, fine);
    let pairs = crate::executor::PairList::All {
        cells: n_x as u32,
        inputs: n_u as u32,
    };
    let level0: Vec<usize> = (0..n_x).map(|c| ancestor(fine, coarse0, c)).collect();
    fb.simulations = bound_each(exec, &p, revision, pairs, &mut |res: &PairResult| {
        let c = res.cell as usize;
        let u = res.input as usize;
        let q = c * n_u + u;
        let parent = level0[c] * n_u + u;
        let b = &res.bound;
        let (st0, th1, th2) = &start.theta[parent];
        bounds.center[q * n..(q + 1) * n].copy_from_slice(&b.center);
        fine_radius(
            params,
            u,
            th1,
            th2,
            &r_fine,
            start.radius_scale,
            &mut bounds.radius[q * n..(q + 1) * n],
        );
        // an invalid ancestor bound (LP failed, θ₂ at its bound, non-finite) stays invalid
        status[q] = if b.status != PairStatus::Valid {
            b.status
        } else {
            *st0
        };
        Ok(())
    })?;
    fb.reused = (n_x * n_u) as u64;
    fb.words = format!(
        "reused the level-0 pairwise bound (theta_1 r + theta_2 with r = {r_fine:?}) around one nominal \
         successor per pair"
    );
    Ok(fb)
}

/// A finer level under the covering guarantee: the pairs of cells not yet winning re-solved with
/// the fine cells' padding; cells inside the previous winning domain keep their parent's post.
fn cover_level(
    exec: &mut dyn Executor,
    start: &Start,
    cur: &Level,
    fine: &Grid,
    l: u32,
    revision: u32,
) -> Result<FineBounds> {
    let params = start.params;
    let (n, n_x, n_u) = (params.n(), fine.len(), params.inputs.len());
    let r_fine = fine.radius();
    let mut fb = FineBounds::new(n, n_x, n_u);
    let (status, bounds) = (&mut fb.status, &mut fb.bounds);
    // covering guarantee: re-solve the pairs of cells not yet winning
    let p = cover_params(params, fine)?;
    let mut redo = Vec::new();
    let mut kept = 0u64;
    for c in 0..n_x {
        let pc = fine.parent(&cur.grid, c);
        for u in 0..n_u {
            let q = c * n_u + u;
            if cur.solved.game.winning[pc] {
                let pq = pc * n_u + u;
                status[q] = cur.status[pq];
                cur.bounds.get(
                    pq,
                    &mut bounds.center[q * n..(q + 1) * n],
                    &mut bounds.radius[q * n..(q + 1) * n],
                )?;
                kept += 1;
            } else {
                redo.push((c as u32, u as u32));
            }
        }
    }
    let listed = crate::executor::PairList::Listed(&redo);
    fb.simulations = bound_each(exec, &p, revision, listed, &mut |res: &PairResult| {
        let q = res.cell as usize * n_u + res.input as usize;
        let b = &res.bound;
        if let Some(m) = &b.m_refuted {
            bail!(
                "refinement level {l}: {}",
                m_refuted_message(fine, &p, res.cell, res.input as usize, m, start.cover)
            );
        }
        status[q] = b.status;
        bounds.center[q * n..(q + 1) * n].copy_from_slice(&b.center);
        for k in 0..n {
            bounds.radius[q * n + k] = b.radius[k] * start.radius_scale;
        }
        Ok(())
    })?;
    fb.reused = kept;
    fb.solved = redo.len() as u64;
    let solved = fb.solved;
    fb.words = format!(
        "re-solved the cover bound of the {solved} pairs of cells not yet winning (padding for cells of radius \
         {r_fine:?}); the {kept} pairs of cells inside the previous winning domain kept their parent's post"
    );
    Ok(fb)
}

/// The post radius a level-0 pair's pairwise bound gives a cell of radius `r`:
/// `θ₁ r + θ₂` (plus γ with `radius = "paper"`), times `scale`, into `out`.
fn fine_radius(
    params: &SamplingParams,
    u: usize,
    th1: &[f64],
    th2: &[f64],
    r: &[f64],
    scale: f64,
    out: &mut [f64],
) {
    let n = r.len();
    for (k, o) in out.iter_mut().enumerate() {
        let mut v = th2[k];
        if !th1.is_empty() {
            for j in 0..n {
                v += th1[k * n + j] * r[j];
            }
        }
        if params.growth[u].radius_mode == RadiusMode::Paper {
            v += params.growth[u].gamma;
        }
        *o = v * scale;
    }
}

/// The level-0 cell holding cell `c` of a finer grid `fine`.
fn ancestor(fine: &Grid, coarse0: &Grid, c: usize) -> usize {
    let d = fine.dim();
    let mut idx = vec![0u32; d];
    fine.index(c, &mut idx);
    for k in 0..d {
        let f = fine.n[k] / coarse0.n[k];
        idx[k] /= f.max(1);
    }
    coarse0.id(&idx)
}

/// The starting level of a run and what it cost.
pub struct StartingLevel {
    /// The level.
    pub level: Level,
    /// Simulations so far.
    pub simulations: u64,
    /// Seconds so far.
    pub seconds: f64,
}

/// What refinement gave: the last level run and its account.
pub struct Refined {
    /// The last level run (the starting level without `[refinement]`).
    pub level: Level,
    /// One entry per level run (`None` without `[refinement]`).
    pub levels: Option<Vec<LevelSummary>>,
    /// The first level that won from the initial state.
    pub winning_level: Option<u32>,
    /// Why the finer levels were not run, when the starting level shows none can serve.
    pub verdict: Option<String>,
    /// Simulations of the finer levels.
    pub simulations: u64,
    /// Seconds of the finer levels (`None` without `[refinement]`).
    pub seconds: Option<f64>,
}

/// Refinement (§5) composed of the stages: the finer levels of `[refinement]` from the starting
/// one, unless the plan's verdict stopped the run (`skip`) or, without `force`, the starting
/// level shows that no finer post can serve ([`hopeless`]).
pub fn refine(
    r: &Resolved,
    exec: &mut dyn Executor,
    start: &Start,
    starting: StartingLevel,
    skip: bool,
    force: bool,
) -> Result<Refined> {
    let Some(rf) = &r.config.refinement else {
        return Ok(Refined {
            level: starting.level,
            levels: None,
            winning_level: None,
            verdict: None,
            simulations: 0,
            seconds: None,
        });
    };
    let grid = &r.state_grid;
    let pairs = (grid.len() * start.params.inputs.len()) as u64;
    let level0 = starting.level;
    let s0 = summarize(
        r,
        &level0,
        LevelAccount {
            level: 0,
            reused: 0,
            solved: pairs,
            bounds: if start.params.pairwise {
                "solved the pairwise bound (2N samples per pair) on the starting grid"
            } else {
                "solved the cover bound of every pair on the starting grid"
            },
            simulations: starting.simulations,
            seconds: starting.seconds,
        },
    );
    let t_r = std::time::Instant::now();
    let verdict = if start.params.pairwise && !skip && !force {
        hopeless(r, start, grid, rf.max_levels)
    } else {
        None
    };
    if let Some(why) = &verdict {
        tracing::warn!("refinement stops: {why}");
    }
    let (last, mut more, sims) = if skip || verdict.is_some() {
        (level0, Vec::new(), 0)
    } else {
        finer_levels(r, exec, start, level0, rf.max_levels)?
    };
    let mut all = vec![s0];
    all.append(&mut more);
    let winning_level = won(r, &last).then(|| all.last().map(|l| l.level)).flatten();
    Ok(Refined {
        level: last,
        levels: Some(all),
        winning_level,
        verdict,
        simulations: sims,
        seconds: Some(t_r.elapsed().as_secs_f64()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const DCDC: &str = r#"
seed = 3
[system]
simulator = "dcdc"
[state]
lb = [0.65, 4.95]
ub = [1.65, 5.95]
eta = [0.2, 0.2]
[input]
lb = [1]
ub = [2]
eta = [1]
[growth]
bound_form = "affine"
[lipschitz]
batches = 100
[refinement]
max_levels = 3
[spec]
kind = "reach-avoid"
target = [{ lo = [1.1, 5.4], hi = [1.6, 5.9] }]
"#;

    /// `hopeless` against posts of known width: the grid's extent is 1.0 wide, the target 0.5.
    #[test]
    fn hopeless_knows_which_posts_can_serve() {
        let r = Resolved::parse(DCDC).unwrap();
        let prep = {
            let system = crate::model::system(&r).unwrap();
            let mut exec =
                crate::executor::InProcess::new(system.simulator().unwrap(), None, None).unwrap();
            let est = crate::estimate::estimate(&r, 3, &system.w_bar, &mut exec).unwrap();
            crate::plan::plan(&r, 3, &est, system, &crate::host::Host::default()).unwrap()
        };
        assert!(prep.params.pairwise);
        let n_pairs = r.state_grid.len() * prep.params.inputs.len();
        let check_levels = |st: PairStatus, th1: f64, th2: f64, levels: u32| {
            let theta = vec![(st, vec![th1; 4], vec![th2; 2]); n_pairs];
            let start = Start {
                params: &prep.params,
                theta: &theta,
                radius_scale: 1.0,
                cover: None,
            };
            hopeless(&r, &start, &r.state_grid, levels)
        };
        let check = |st, th1, th2| check_levels(st, th1, th2, 3);
        // a post 0.02 wide fits the target: not hopeless
        assert!(check(PairStatus::Valid, 0.0, 0.01).is_none());
        // 0.6 wide: stays in the domain but never fits the target
        let why = check(PairStatus::Valid, 0.0, 0.3).expect("hopeless");
        assert!(
            why.contains(&format!(
                "target's bounding box in some coordinate ({n_pairs} pairs)"
            )),
            "{why}"
        );
        // 1.2 wide: leaves the domain
        let why = check(PairStatus::Valid, 0.0, 0.6).expect("hopeless");
        assert!(
            why.contains(&format!("wider than the domain ({n_pairs} pairs)")),
            "{why}"
        );
        // theta_1 counts with the finest radius 0.025: 0.1 + 2 * 2 * 0.025 = 0.2 (0.4 wide, fits),
        // 0.16 + 0.1 = 0.26 (0.52 wide, does not; the coarser levels are wider still)
        assert!(check(PairStatus::Valid, 2.0, 0.1).is_none());
        assert!(check(PairStatus::Valid, 2.0, 0.16).is_some());
        // invalid bounds never serve
        let why = check(PairStatus::LpFailed, 0.0, 0.01).expect("hopeless");
        assert!(
            why.contains(&format!("invalid bound ({n_pairs} pairs)")),
            "{why}"
        );
        // a single level has nothing finer to decide
        assert!(check_levels(PairStatus::Valid, 0.0, 0.6, 1).is_none());
    }
}
