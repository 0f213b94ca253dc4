//! Planning a run: grid sizes, sample counts, Lipschitz constants (given, or estimated by
//! Algorithm 2 on the workers' code), bias per input, and what the result will be able to claim.

use crate::estimate::Estimate;
use crate::host::Host;
use crate::model::System;
use anyhow::{bail, Context, Result};
use ddabs_common::abstraction::Abstraction;
use ddabs_common::config::{BiasMode, GrowthBoundKind, Guarantee, Resolved};
use ddabs_common::cover::{choose_grid, grid_weights, padding, CoverGrid};
use ddabs_common::growth::{CoverTerms, GrowthParams, Objective, RadiusMode};
use ddabs_common::lipschitz::{fit_reverse_weibull, WeibullFit};
use ddabs_common::scenario::{
    bias_nominal, sample_plan, Bias, BoundForm, InverseKind, SampleBound,
};
use ddabs_common::task::SamplingParams;
use ddabs_sim::Model;
use serde::Serialize;

/// Where the Lipschitz constants come from.
#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum LipschitzSource {
    /// Given in the configuration.
    Given,
    /// Estimated by Algorithm 2.
    Estimated,
    /// The growth bound does not use one (`model`, `exact`).
    NotUsed,
}

/// [`Plan::disturbance`] of a built-in model's disturbance left out by the configuration.
pub const HELD_AT_ZERO: &str = "held at zero";

/// The plan of a run; every key of `ddabs plan --json`.
#[derive(Clone, Debug, Serialize)]
pub struct Plan {
    /// Simulator key.
    pub simulator: String,
    /// State dimension.
    pub n: usize,
    /// Number of cells.
    pub n_x: usize,
    /// Number of inputs.
    pub n_u: usize,
    /// Cells per dimension.
    pub cells_per_dim: Vec<u32>,
    /// Grid convention.
    pub grid: String,
    /// Whether the cells tile X exactly (else the last cell reaches past ub).
    pub grid_tiles_exactly: bool,
    /// Cell radius (eta / 2).
    pub cell_radius: Vec<f64>,
    /// Input points.
    pub inputs: Vec<Vec<f64>>,
    /// Disturbance bound w̄.
    pub w_bar: Vec<f64>,
    /// Where W comes from: `"given"` (`[disturbance] bound`), `"none"` (the model has no
    /// disturbance) or `"held at zero"` (a built-in model with a disturbance, run without
    /// `[disturbance]`: w = 0, the guarantee is for the undisturbed system).
    pub disturbance: String,
    /// Sampling time.
    pub tau: f64,
    /// Run seed.
    pub seed: u64,
    /// `scenario` (the paper's, confidence 1 - β given L) or `cover` (every point, given M).
    pub guarantee: Guarantee,
    /// Where the growth bounds come from: `scenario`, `pairwise`, `model`, `exact`, `pac`,
    /// `lipschitz`.
    pub growth_bound: GrowthBoundKind,
    /// `valid` or `paper-code` (the authors' closed form even where it is not valid).
    pub bias: BiasMode,
    /// The covering guarantee's grid, M and padding (`null` under the scenario guarantee).
    pub cover: Option<CoverPlan>,
    /// The refinement levels (`null` without `[refinement]`).
    pub refinement: Option<RefinementPlan>,
    /// Bound form.
    pub bound_form: BoundForm,
    /// Sample-bound mode.
    pub sample_bound: SampleBound,
    /// LP objective.
    pub objective: Objective,
    /// Radius mode.
    pub radius: RadiusMode,
    /// Decision variables per scenario program.
    pub q: u32,
    /// β of each program.
    pub beta_program: f64,
    /// N.
    pub samples_per_pair: u64,
    /// ε.
    pub epsilon: f64,
    /// β.
    pub beta: f64,
    /// γ per input.
    pub gamma: Vec<f64>,
    /// What the paper's closed form would give per input.
    pub gamma_closed_form: Vec<f64>,
    /// Whether the closed form of h⁻¹ held.
    pub gamma_inverse: InverseKind,
    /// L per input.
    pub lipschitz: Vec<f64>,
    /// Given or estimated.
    pub lipschitz_source: LipschitzSource,
    /// The reverse-Weibull fits when estimated.
    pub lipschitz_fit: Vec<WeibullFit>,
    /// δ of the estimation.
    pub lipschitz_delta: Option<f64>,
    /// θ̄ per coordinate.
    pub theta_max: Vec<f64>,
    /// Simulations of the run (samples, nominal successors, Lipschitz pairs).
    pub simulations: u64,
    /// Of which for the Lipschitz estimation.
    pub lipschitz_simulations: u64,
    /// Expected size in bytes of a full recording of the run's samples.
    pub recording_bytes: u64,
    /// The coordinator's peak memory.
    pub memory: MemoryEstimate,
    /// The confidence statement in words.
    pub confidence: String,
    /// Warnings a user must read.
    pub warnings: Vec<String>,
    /// Per input: what the bias does to the posts before any sample is drawn.
    pub diagnostics: Vec<InputDiagnostic>,
    /// Whether a controller can come out at all, and why not.
    pub verdict: Verdict,
}

/// The bias γ of a scenario run for Lipschitz constant `l`: nominal or pairwise, the valid one or
/// (`bias = "paper-code"`) the authors' closed form even outside its range.
pub fn bias_for(
    g: &ddabs_common::config::GrowthSection,
    pairwise: bool,
    l: f64,
    radius: &[f64],
    w_bar: &[f64],
) -> Bias {
    let mut b = if pairwise {
        ddabs_common::scenario::bias_pairwise(l, g.epsilon, g.bound_form, radius, w_bar)
    } else {
        bias_nominal(l, g.epsilon, g.bound_form, radius, w_bar)
    };
    if g.bias == BiasMode::PaperCode {
        b.gamma = b.gamma_closed_form;
    }
    b
}

/// Xue et al.'s PAC sample count `N ≥ (2/ε)(ln(1/β) + q)`.
pub fn pac_samples(eps: f64, beta: f64, q: u32) -> u64 {
    ((2.0 / eps) * ((1.0 / beta).ln() + q as f64)).ceil() as u64
}

/// The refinement's plan (`plan --json` key `refinement`).
#[derive(Clone, Debug, Serialize)]
pub struct RefinementPlan {
    /// Levels at most.
    pub max_levels: u32,
    /// Cells halve per level.
    pub factor: u32,
    /// How finer levels get their growth bounds.
    pub bound: String,
    /// The radius the LP objective weighs theta_1 with (the finest level's, pairwise).
    pub objective_radius: Vec<f64>,
    /// Per level: eta and cells.
    pub levels: Vec<LevelPlan>,
}

/// One refinement level.
#[derive(Clone, Debug, Serialize)]
pub struct LevelPlan {
    /// Level (0 = the starting grid).
    pub level: u32,
    /// Cell width.
    pub eta: Vec<f64>,
    /// Cells.
    pub cells: usize,
    /// Cells per dimension.
    pub cells_per_dim: Vec<u32>,
}

/// The covering guarantee's plan (`plan --json` key `cover`).
#[derive(Clone, Debug, Serialize)]
pub struct CoverPlan {
    /// Grid points per coordinate of `cell × W` (state coordinates, then disturbance).
    pub counts: Vec<u32>,
    /// `c_j`: every point of `cell × W` lies within `c_j` of a grid point in coordinate j.
    pub half_spacing: Vec<f64>,
    /// Grid points per pair (the nominal point comes on top).
    pub points_per_pair: u64,
    /// `given` in `[cover] counts`, or `chosen` from `pad_ratio` and `max_points`.
    pub grid_source: String,
    /// Target padding against the cell radius.
    pub pad_ratio: f64,
    /// Cap on the grid points per pair.
    pub max_points: u64,
    /// M per input: `n` rows (successor coordinates) of `D` columns.
    pub m: Vec<Vec<Vec<f64>>>,
    /// Given or estimated.
    pub m_source: LipschitzSource,
    /// Per input, the largest single-coordinate slope observed by the estimation (`n × D`; empty
    /// when M was given).
    pub m_max_observed: Vec<Vec<Vec<f64>>>,
    /// Neighbour offset of the estimation, as a fraction of each side of the domain.
    pub m_delta: Option<f64>,
    /// Per input, the entries of M in whose coordinate the map showed a constant slope (affine
    /// there): more grid points in that coordinate do not narrow the posts, so none are spent.
    pub affine_entries: Vec<Vec<(usize, usize)>>,
    /// Padding `Σ_j M_kj c_j` per input and successor coordinate.
    pub padding: Vec<Vec<f64>>,
    /// Padding against the cell radius, per input and coordinate.
    pub padding_over_cell_radius: Vec<Vec<f64>>,
    /// Domain (grid extent × W) on which M must hold.
    pub domain_lo: Vec<f64>,
    /// Upper corner of that domain.
    pub domain_hi: Vec<f64>,
}

/// What the bias alone does to one input's posts.
#[derive(Clone, Debug, Serialize)]
pub struct InputDiagnostic {
    /// Input index.
    pub input: usize,
    /// γ of the input (0 under the covering guarantee).
    pub gamma: f64,
    /// Smallest possible post radius, the largest over the coordinates (γ, or 2γ with
    /// `radius = "paper"`; the padding under the covering guarantee).
    pub min_post_radius: f64,
    /// Smallest possible post radius per coordinate.
    pub min_post_radius_per_coordinate: Vec<f64>,
    /// That radius against the cell radius, per coordinate.
    pub min_radius_over_cell_radius: Vec<f64>,
    /// The smallest post width (2 × radius) against the width of the domain, per coordinate.
    pub min_width_over_domain: Vec<f64>,
    /// The smallest post width in cells, per coordinate (a lower bound on the typical width).
    pub min_post_cells: Vec<u64>,
    /// Whether every post of this input must leave the domain.
    pub every_post_leaves: bool,
    /// Reach-type games: whether a post of this input can lie inside the target at all (`false`:
    /// every post is wider than the target's bounding box in some coordinate); `null` for other
    /// games.
    pub post_fits_target: Option<bool>,
}

/// Whether a controller can come out (`plan --json` key `verdict`).
#[derive(Clone, Debug, Serialize)]
pub struct Verdict {
    /// False when no (cell, input) pair can be valid, so no controller can come out.
    pub possible: bool,
    /// In words.
    pub reason: String,
    /// The sample-space sides that set the bias (the widest ones).
    pub dominant: Vec<String>,
    /// What would help.
    pub suggestions: Vec<String>,
}

/// Share of the domain's width above which the plan warns that posts are too wide to be useful.
pub const WIDE_POST_SHARE: f64 = 0.5;

/// Most sample pairs [`pairwise_floor`] looks at before sampling.
pub const PAIRWISE_FLOOR_BUDGET: u64 = 400_000_000;

/// The affine pairwise bound's floor per input, from the points the run will draw (the seed's, no
/// simulation): for each pair (cell, input), `s = min_i max_j (|x_a,i - x_b,i|_j - r_j)⁺` over its
/// N sample pairs at the radius `r` (the finest level's). Each LP row gives `θ₂[k] ≥ γₑ + |Δ_i|_k -
/// θ₁[k,:]·|x_a,i - x_b,i| ≥ γₑ - θ₁[k,:]·|x_a,i - x_b,i|`; with `θ₁ ≥ 0` and row sums at most L
/// (both constraints of the LP), every post `θ₁ r + θ₂` is at least `γₑ - L s` wide in each
/// coordinate (plus γₑ with `radius = "paper"`). Coarser levels have
/// larger radii, smaller s and so at least this floor. Returns the smallest floor over the cells,
/// per input; `None` when there are more than [`PAIRWISE_FLOOR_BUDGET`] sample pairs.
pub fn pairwise_floor(params: &SamplingParams, r: &[f64]) -> Option<Vec<f64>> {
    use rayon::prelude::*;
    let n = params.n();
    let n_x = params.grid.len();
    let n_u = params.inputs.len();
    let np = (params.samples / 2) as usize;
    if (n_x * n_u) as u64 * np as u64 > PAIRWISE_FLOOR_BUDGET {
        return None;
    }
    let per_pair: Vec<f64> = (0..n_x * n_u)
        .into_par_iter()
        .map(|p| {
            let (c, u) = (p / n_u, p % n_u);
            let (mut xs, mut ws) = (Vec::new(), Vec::new());
            params.samples_of(c, u, &mut xs, &mut ws);
            let mut s = f64::INFINITY;
            for i in 0..np {
                let mut m = 0.0f64;
                for j in 0..n {
                    let d = (xs[i * n + j] - xs[(np + i) * n + j]).abs();
                    m = m.max(d - r[j]);
                }
                s = s.min(m);
            }
            let g = &params.growth[u];
            let mut lam = (g.gamma - g.lipschitz * s.max(0.0)).max(0.0);
            if g.radius_mode == RadiusMode::Paper {
                lam += g.gamma;
            }
            lam
        })
        .collect();
    Some(
        (0..n_u)
            .map(|u| {
                (0..n_x)
                    .map(|c| per_pair[c * n_u + u])
                    .fold(f64::INFINITY, f64::min)
            })
            .collect(),
    )
}

/// Reach-avoid and reach-and-stay: per coordinate, the width of the target's bounding box within
/// the grid's extent (a half-space member counts as the whole extent). Every target cell lies in
/// that box, so a post wider than it in some coordinate cannot lie inside the target's cells.
/// `None` for other games and for an empty target.
pub fn target_widths(
    spec: &ddabs_common::config::Spec,
    grid: &ddabs_common::grid::Grid,
) -> Option<Vec<f64>> {
    use ddabs_common::config::Spec;
    use ddabs_common::sets::Shape;
    // every kind named: a new game kind must say here whether it has a target
    let target = match spec {
        Spec::ReachAvoid(s) => &s.target,
        Spec::ReachAndStay(s) => &s.target,
        Spec::Safety(_) | Spec::Recurrence(_) | Spec::Ltl(_) => return None,
    };
    if target.is_empty() {
        return None;
    }
    let ext = grid.extent();
    let n = grid.dim();
    let mut lo = vec![f64::INFINITY; n];
    let mut hi = vec![f64::NEG_INFINITY; n];
    for shape in &target.shapes {
        let (slo, shi) = match shape {
            Shape::Box(b) => (b.lo.clone(), b.hi.clone()),
            Shape::Polytope(_) => (ext.lo.clone(), ext.hi.clone()),
        };
        if (0..n).any(|k| slo[k].max(ext.lo[k]) > shi[k].min(ext.hi[k])) {
            continue; // outside the grid: holds no cell
        }
        for k in 0..n {
            lo[k] = lo[k].min(slo[k].max(ext.lo[k]));
            hi[k] = hi[k].max(shi[k].min(ext.hi[k]));
        }
    }
    Some(
        (0..n)
            .map(|k| if hi[k] >= lo[k] { hi[k] - lo[k] } else { 0.0 })
            .collect(),
    )
}

/// The verdict's reason and suggestions when the specification's goal (the target of a reach
/// game, the safe set of a safety game) holds no cell of `grid`: no bias, epsilon or sample count
/// can change that, only the set or the grid.
fn empty_goal(r: &Resolved, grid: &ddabs_common::grid::Grid) -> Option<(String, Vec<String>)> {
    let ddabs_common::spec::Goal { set, what, key } = r.spec.goal()?;
    // counted per coordinate, not cell by cell: the plan runs before the grid's size is checked
    if set.cells_inside_boxes(grid) != Some(0) {
        return None;
    }
    let ext = grid.extent();
    let outside = set.shapes.iter().all(|s| match s {
        ddabs_common::sets::Shape::Box(b) => {
            (0..grid.dim()).any(|k| b.lo[k].max(ext.lo[k]) >= b.hi[k].min(ext.hi[k]))
        }
        ddabs_common::sets::Shape::Polytope(_) => false,
    });
    let reason = if outside {
        format!(
            "no controller can come out: the {what} (`{key}`) lies outside the state space X ({:?} .. {:?}), so it \
             holds no cell of the grid",
            ext.lo, ext.hi
        )
    } else {
        format!(
            "no controller can come out: the {what} (`{key}`) holds no whole cell of the grid (cells {:?} wide), and \
             only cells wholly inside it count as in it",
            grid.eta
        )
    };
    let suggestions = if outside {
        vec![format!(
            "a {what} inside X, or an X (`state.lb`, `state.ub`) that contains it"
        )]
    } else {
        vec![format!(
            "a finer state grid (`state.eta` smaller than the {what}'s widths) or a larger {what}"
        )]
    };
    Some((reason, suggestions))
}

/// Whether a post of radius `lam` can lie inside a target of bounding widths `widths` (rounding
/// slack of 1e-9 of the grid's extent): a post wider in some coordinate cannot.
pub fn post_can_fit(lam: &[f64], widths: &[f64], extent: &[f64]) -> bool {
    (0..lam.len()).all(|k| 2.0 * lam[k] <= widths[k] + 1e-9 * extent[k])
}

/// What the diagnosis looks at.
struct Diagnosis<'a> {
    grid: &'a ddabs_common::grid::Grid,
    w_bar: &'a [f64],
    biases: &'a [Bias],
    /// `lams[u][k]`: the smallest post radius input u can have in coordinate k.
    lams: &'a [Vec<f64>],
    cover: Option<&'a CoverPlan>,
    /// The target's widths, for reach-type games.
    target: Option<&'a [f64]>,
    epsilon: f64,
    beta_program: f64,
    q: u32,
}

/// The bias's (or the padding's) consequences per input, and the verdict.
fn diagnose(d: &Diagnosis, warnings: &mut Vec<String>) -> (Vec<InputDiagnostic>, Verdict) {
    let Diagnosis {
        grid,
        biases,
        lams,
        cover,
        target,
        ..
    } = *d;
    let n = grid.dim();
    let r = grid.radius();
    // the domain a post must stay in: X for tile grids, SCOTS's extent for scots grids
    let width: Vec<f64> = (0..n)
        .map(|k| match grid.convention {
            ddabs_common::grid::GridConvention::Tile => grid.ub[k] - grid.lb[k],
            ddabs_common::grid::GridConvention::Scots => grid.n[k] as f64 * grid.eta[k],
        })
        .collect();
    let what = if cover.is_some() {
        "the padding"
    } else {
        "the bias"
    };
    let mut diags = Vec::new();
    for (u, lam) in lams.iter().enumerate() {
        let over_w: Vec<f64> = (0..n).map(|k| 2.0 * lam[k] / width[k]).collect();
        let every = over_w.iter().any(|v| *v > 1.0);
        if !every {
            if let Some(k) = (0..n).find(|&k| over_w[k] > WIDE_POST_SHARE) {
                warnings.push(format!(
                    "input {u}: {what} alone makes every post at least {:.0} % as wide as the domain in coordinate {k}; \
                     a useful controller is unlikely",
                    100.0 * over_w[k]
                ));
            }
        }
        diags.push(InputDiagnostic {
            input: u,
            gamma: biases.get(u).map(|b| b.gamma).unwrap_or(0.0),
            min_post_radius: lam.iter().cloned().fold(0.0, f64::max),
            min_post_radius_per_coordinate: lam.clone(),
            min_radius_over_cell_radius: (0..n).map(|k| lam[k] / r[k]).collect(),
            min_width_over_domain: over_w,
            min_post_cells: (0..n)
                .map(|k| ((2.0 * lam[k] / grid.eta[k]).ceil() as u64).max(1))
                .collect(),
            every_post_leaves: every,
            post_fits_target: target.map(|t| post_can_fit(lam, t, &width)),
        });
    }
    let fits = |d: &InputDiagnostic| d.post_fits_target != Some(false);
    let possible = diags.iter().any(|d| !d.every_post_leaves && fits(d));
    let (dominant, suggestions) = dominant_and_suggestions(d);
    let reason = if possible {
        "some pairs can have posts inside the domain; whether a controller wins depends on the samples".to_string()
    } else {
        no_controller_reason(d, &diags, &dominant)
    };
    (
        diags,
        Verdict {
            possible,
            reason,
            dominant,
            suggestions,
        },
    )
}

/// What dominates the posts' width (the sides of the sample space, or the cover grid's
/// coordinates) and what would help.
fn dominant_and_suggestions(d: &Diagnosis) -> (Vec<String>, Vec<String>) {
    let (grid, w_bar, biases, cover) = (d.grid, d.w_bar, d.biases, d.cover);
    let (epsilon, beta_program, q) = (d.epsilon, d.beta_program, d.q);
    let n = grid.dim();
    let r = grid.radius();
    let mut dominant = Vec::new();
    let mut suggestions = Vec::new();
    if let Some(c) = cover {
        // the padding is set by the columns j with the largest M_kj c_j
        let d = c.counts.len();
        let mut contrib = vec![0.0f64; d];
        for m in &c.m {
            for row in m {
                for j in 0..d {
                    contrib[j] = contrib[j].max(row[j] * c.half_spacing[j]);
                }
            }
        }
        let top = contrib.iter().cloned().fold(0.0, f64::max);
        for (j, v) in contrib.iter().enumerate() {
            if *v > 0.0 && *v >= 0.25 * top {
                let name = if j < n {
                    format!("x_{j}")
                } else {
                    format!("w_{}", j - n)
                };
                dominant.push(format!(
                    "{name} (padding up to {v:.3e} with {} grid points)",
                    c.counts[j]
                ));
            }
        }
        suggestions.push(format!(
            "more grid points in the dominant coordinates (lower `cover.pad_ratio`, raise `cover.max_points` = {}, \
             or give `cover.counts`); padding in coordinates where the map is affine does not shrink with more points",
            c.max_points
        ));
        if w_bar.iter().any(|w| *w > 0.0) {
            suggestions.push("a smaller disturbance set W".to_string());
        }
        suggestions.push("a finer state grid (smaller cells, smaller padding)".to_string());
    } else {
        // the bias is set by the sides wider than the eps-ball (the piecewise inverse's wide sides)
        let delta = biases.first().map(|b| b.h_inv).unwrap_or(0.0);
        for (k, rk) in r.iter().enumerate() {
            if 2.0 * rk > delta {
                dominant.push(format!("x_{k} (cell half-width {rk})"));
            }
        }
        for (j, w) in w_bar.iter().enumerate() {
            if *w > 0.0 && 2.0 * w > delta {
                dominant.push(format!("w_{j} (disturbance half-width {w})"));
            }
        }
        if w_bar.iter().any(|w| *w > 0.0) {
            suggestions.push(
                "a smaller disturbance set W (the bias grows with the widest sides of cell x W)"
                    .to_string(),
            );
        }
        let eps2 = epsilon / 10.0;
        if let Ok(n2) = ddabs_common::scenario::sample_count(eps2, beta_program, q) {
            suggestions.push(format!(
                "a smaller epsilon: epsilon = {eps2} needs N = {n2} samples per pair and divides h^-1 by up to {:.1}",
                10f64.powf(1.0 / biases.first().map(|b| b.sample_dim.max(1)).unwrap_or(1) as f64)
            ));
        }
        suggestions.push(
            "the covering guarantee (`growth.guarantee = \"cover\"`): sound at every point of every cell, no epsilon, \
             no beta, conditional on a coordinate-wise Lipschitz matrix M (docs/method.md)"
                .to_string(),
        );
    }
    (dominant, suggestions)
}

/// Why no controller can come out, in words (the verdict when every input's posts leave the
/// domain or none fits inside the target).
fn no_controller_reason(d: &Diagnosis, diags: &[InputDiagnostic], dominant: &[String]) -> String {
    let (target, cover) = (d.target, d.cover);
    let n = d.grid.dim();
    let what = if cover.is_some() {
        "the padding"
    } else {
        "the bias"
    };
    let k = (0..n)
        .max_by(|&a, &b| {
            diags[0].min_width_over_domain[a].total_cmp(&diags[0].min_width_over_domain[b])
        })
        .unwrap_or(0);
    let dom = if dominant.is_empty() {
        "the sample space as a whole".to_string()
    } else {
        dominant.join(", ")
    };
    let leaves = diags.iter().all(|d| d.every_post_leaves);
    if !leaves {
        // some posts stay in the domain, but none fits inside the target
        let t = target.unwrap_or(&[]);
        let d = diags
            .iter()
            .find(|d| !d.every_post_leaves)
            .unwrap_or(&diags[0]);
        let k = (0..n)
            .max_by(|&a, &b| {
                (d.min_post_radius_per_coordinate[a] / t.get(a).copied().unwrap_or(1.0).max(1e-300))
                    .total_cmp(
                        &(d.min_post_radius_per_coordinate[b]
                            / t.get(b).copied().unwrap_or(1.0).max(1e-300)),
                    )
            })
            .unwrap_or(0);
        format!(
            "no controller can come out from outside the target: for every input {what} alone makes every post \
             wider than the target's bounding box in some coordinate (input {}: at least {:.4} wide in coordinate \
             {k} against the target's {:.4}), so no post lies inside the target, no cell outside it can reach it in \
             one step and hence in any number of steps; the posts' width is dominated by {}",
            d.input,
            2.0 * d.min_post_radius_per_coordinate[k],
            t.get(k).copied().unwrap_or(0.0),
            if dominant.is_empty() { "the sample space as a whole".to_string() } else { dominant.join(", ") },
        )
    } else if cover.is_some() {
        format!(
            "no controller can come out: for every input the covering padding alone makes every post wider \
             than the domain ({:.1} times its width in coordinate {k}), so every (cell, input) pair leaves the \
             state space and is invalid; the padding is dominated by {dom}",
            diags[0].min_width_over_domain[k],
        )
    } else {
        format!(
            "no controller can come out: for every input the bias gamma (smallest {:.4}) alone makes every post wider \
             than the domain ({:.1} times its width in coordinate {k}), so every (cell, input) pair leaves the state \
             space and is invalid; the bias is dominated by {dom}",
            diags.iter().map(|d| d.gamma).fold(f64::INFINITY, f64::min),
            diags[0].min_width_over_domain[k],
        )
    }
}

/// The coordinator's peak memory for a run, from the figures measured on this machine kind
/// (docs/benchmarks.md, "The coordinator's memory"). The starting grid's growth bounds are
/// streamed to the output folder's `abstraction.bin` as they arrive and tasks are made from
/// ranges of pairs, so while sampling a pair holds its status and LP method (2 bytes) and about 4
/// more of allocator slack (results in flight are a few tasks, in the fixed part); while solving,
/// the abstraction ([`Abstraction::bytes_per_pair`]), the game's reverse index (4), its counters
/// (1 byte while every post has fewer than 255 cells) and bit sets (1.5 together), and per
/// product pair of an LTL game about 32.5 bytes (its counters, strategy and sets). A refinement's
/// finer levels hold their bounds in memory (`16 n` more, and the statuses, 1). Measured on
/// `vehicle-cover.toml` (n = 3): 14.3 bytes a pair at the peak, in the game.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MemoryEstimate {
    /// Pairs of the largest level.
    pub pairs: u64,
    /// Bytes a pair while sampling.
    pub sampling_bytes_per_pair: f64,
    /// Bytes a pair while the game is solved.
    pub synthesis_bytes_per_pair: f64,
    /// The peak: the larger phase, plus the process's fixed part.
    pub peak_bytes: f64,
}

/// The process's memory besides the per-pair arrays (Zenoh, the runtimes, the worker's threads).
const FIXED_BYTES: f64 = 150e6;

/// The coordinator's peak memory for `pairs` pairs of dimension `n` (`product_states`: the
/// automaton's states of an LTL game, 0 for the built-in games); see [`MemoryEstimate`].
///
/// `bounds_in_memory`: the largest level's bounds are held in memory (a refinement's finer level).
pub fn memory_estimate(
    n: usize,
    pairs: u64,
    product_states: usize,
    bounds_in_memory: bool,
) -> MemoryEstimate {
    let n = n as f64;
    let held = if bounds_in_memory {
        16.0 * n + 1.0
    } else {
        0.0
    };
    let sampling = held + 2.0 + 4.0;
    let synthesis =
        held + Abstraction::bytes_per_pair(n as usize) + 4.0 + 1.5 + 32.5 * product_states as f64;
    MemoryEstimate {
        pairs,
        sampling_bytes_per_pair: sampling,
        synthesis_bytes_per_pair: synthesis,
        peak_bytes: FIXED_BYTES + pairs as f64 * sampling.max(synthesis),
    }
}

/// The coordinator's peak memory for the largest of `level_grids`; refuses a run that this
/// machine's memory cannot hold, with the numbers.
fn check_memory(
    r: &Resolved,
    host: &Host,
    level_grids: &[ddabs_common::grid::Grid],
    n_u: usize,
) -> Result<MemoryEstimate> {
    let max_cells = level_grids.iter().map(|g| g.len()).max().unwrap_or(0);
    let product_states = r.spec.ltl().map_or(0, |l| l.dfa.states);
    let levels = level_grids.len();
    let est = memory_estimate(r.n(), (max_cells * n_u) as u64, product_states, levels > 1);
    if est.pairs > u32::MAX as u64 {
        bail!(
            "{} pairs are more than the {} a run may have (the game's reverse index holds a pair \
             in 32 bits): choose a larger `state.eta` (or `input.eta`)",
            est.pairs,
            u32::MAX
        );
    }
    let Some(total) = host.memory_bytes else {
        return Ok(est);
    };
    if est.peak_bytes > total {
        let cells = r.state_grid.len();
        bail!(
            "{} pairs{} need about {:.1} GB at the coordinator's peak ({:.0} bytes a pair while \
             sampling, {:.0} while solving the game), and this machine has {:.1} GB: choose a larger \
             `state.eta` (or `input.eta`){}",
            est.pairs,
            if levels > 1 {
                " (the finest level)".to_string()
            } else {
                format!(" ({cells} cells)")
            },
            est.peak_bytes / 1e9,
            est.sampling_bytes_per_pair,
            est.synthesis_bytes_per_pair,
            total / 1e9,
            if levels > 1 { ", or fewer refinement levels" } else { "" }
        );
    }
    Ok(est)
}

/// Refuses more samples per pair than [`MAX_SAMPLES_PER_PAIR`], naming the keys that ask for them.
fn check_samples(r: &Resolved, samples_per_pair: u64, n_w: usize) -> Result<()> {
    let g = &r.config.growth;
    let n = r.n();
    if samples_per_pair > MAX_SAMPLES_PER_PAIR {
        bail!(
            "`growth.epsilon` = {} and `growth.beta` = {} need N = {samples_per_pair} samples per pair, more than the \
             {MAX_SAMPLES_PER_PAIR} allowed (a pair's samples are held in memory: {:.1} GB each); choose a larger \
             epsilon or beta",
            g.epsilon,
            g.beta,
            samples_per_pair as f64 * (n + n_w) as f64 * 8.0 / 1e9
        );
    }
    Ok(())
}

/// The most samples one (cell, input) pair may have: they are held in memory while it is
/// bounded.
pub const MAX_SAMPLES_PER_PAIR: u64 = 10_000_000;

/// A plan with what the workers need.
pub struct Prepared {
    /// The plan.
    pub plan: Plan,
    /// Sampling parameters for the workers.
    pub params: SamplingParams,
    /// The model (built-in simulators only).
    pub model: Option<Model>,
    /// Seconds spent estimating L.
    pub lipschitz_seconds: f64,
}

/// Stage 2, *plan*: a pure function of the resolved configuration, the seed and the
/// [`Estimate`] (fits of L or M from its maxima, N, γ, the cover grid, diagnostics, the verdict,
/// the confidence statement). No executor, no simulation, no file: the machine's memory comes
/// in `host`, the estimation's domain from `est`.
pub fn plan(
    r: &Resolved,
    seed: u64,
    est: &Estimate,
    system: System,
    host: &Host,
) -> Result<Prepared> {
    let System { model, info, w_bar } = system;
    let g = &r.config.growth;
    let n = r.n();
    let n_x = r.state_grid.len();
    let n_u = r.input_grid.len();
    let inputs = r.inputs();
    let levels = r.config.refinement.as_ref().map_or(1, |x| x.max_levels);
    let refining = r.config.refinement.is_some();
    // the paper's refinement reuses a pairwise bound of the coarse cells at every level; under
    // the covering guarantee every level is re-solved where it is not yet winning
    let pairwise = (refining && g.guarantee == Guarantee::Scenario)
        || g.growth_bound == GrowthBoundKind::Pairwise;
    check_baseline_model(r, model.as_ref())?;
    let level_grids = level_grids(r, levels)?;
    let finest_radius = level_grids.last().map(|g| g.radius()).unwrap_or_default();
    let sp = sample_plan(
        g.sample_bound,
        g.bound_form,
        n,
        w_bar.iter().any(|w| *w > 0.0),
        pairwise,
        n_x,
        n_u,
        g.epsilon,
        g.beta,
    )?;
    let mut warnings = grid_warnings(r);
    let cover_mode = g.guarantee == Guarantee::Cover;
    // Lipschitz constants (scenario) or the covering matrices M (cover)
    let radius = r.state_grid.radius();
    let Constants {
        lipschitz,
        source,
        fits,
        delta,
        lip_sims,
        cover_plan,
    } = constants(r, est, &inputs, &w_bar)?;
    let (biases, gamma_inverse) = biases(r, pairwise, &lipschitz, &w_bar, &mut warnings);
    let growth = growth_params(
        r,
        &biases,
        &lipschitz,
        pairwise,
        &finest_radius,
        cover_plan.as_ref(),
    );
    let floors = Floors {
        r,
        seed,
        cover: cover_plan.as_ref(),
        lipschitz: &lipschitz,
        biases: &biases,
        growth: &growth,
        inputs: &inputs,
        w_bar: &w_bar,
        samples_per_pair: sp.samples_per_pair,
        pairwise,
        finest_radius: &finest_radius,
    };
    let finest = level_grids.last().unwrap_or(&r.state_grid);
    let (diagnostics, verdict) = diagnosed(&floors, finest, &sp, refining, &mut warnings);
    let samples_per_pair = samples_per_pair(g, cover_plan.as_ref(), &sp, pairwise);
    let memory = check_memory(r, host, &level_grids, n_u)?;
    check_samples(r, samples_per_pair, w_bar.len())?;
    let pairs = (n_x * n_u) as u64;
    let simulations = simulations(&level_grids, n_u, samples_per_pair, pairwise) + lip_sims;
    let refinement =
        refining.then(|| refinement_plan(levels, pairwise, &level_grids, &finest_radius, &radius));
    if pairwise {
        warnings.push(pairwise_warning(&biases));
    }
    let recording_bytes = recording_bytes(pairs, n, samples_per_pair, lip_sims);
    let plan = Plan {
        simulator: info.name.clone(),
        n,
        n_x,
        n_u,
        cells_per_dim: r.state_grid.n.clone(),
        grid: format!("{:?}", r.state_grid.convention).to_lowercase(),
        grid_tiles_exactly: r.state_grid.tiles_exactly(),
        cell_radius: radius.clone(),
        inputs: inputs.clone(),
        w_bar: w_bar.clone(),
        disturbance: disturbance_words(r, &w_bar),
        tau: info.tau,
        seed,
        guarantee: g.guarantee,
        growth_bound: g.growth_bound,
        bias: g.bias,
        cover: cover_plan.clone(),
        refinement,
        bound_form: g.bound_form,
        sample_bound: g.sample_bound,
        objective: g.objective,
        radius: g.radius,
        q: if cover_mode { 0 } else { sp.q },
        beta_program: if cover_mode { 0.0 } else { sp.beta_program },
        samples_per_pair,
        epsilon: g.epsilon,
        beta: g.beta,
        gamma: (0..n_u)
            .map(|u| biases.get(u).map_or(0.0, |b| b.gamma))
            .collect(),
        gamma_closed_form: (0..n_u)
            .map(|u| biases.get(u).map_or(0.0, |b| b.gamma_closed_form))
            .collect(),
        gamma_inverse,
        lipschitz: lipschitz.clone(),
        lipschitz_source: source,
        lipschitz_fit: fits,
        lipschitz_delta: delta,
        theta_max: r.theta_max.clone(),
        simulations,
        lipschitz_simulations: lip_sims,
        recording_bytes,
        memory,
        confidence: String::new(),
        warnings,
        diagnostics,
        verdict,
    };
    let plan = plan.restated();
    let cover_grid = cover_plan
        .as_ref()
        .map(|c| CoverGrid::new(c.counts.clone(), &half_widths(&radius, &w_bar)));
    let params = SamplingParams {
        seed,
        grid: r.state_grid.clone(),
        inputs,
        w_bar,
        samples: samples_per_pair,
        growth,
        cover: cover_grid,
        pairwise,
    };
    Ok(Prepared {
        plan,
        params,
        model,
        lipschitz_seconds: est.seconds,
    })
}

/// The constants the posts rest on: L per input (scenario), or the covering matrices M and the
/// row-sum constants they imply (cover).
struct Constants {
    lipschitz: Vec<f64>,
    source: LipschitzSource,
    fits: Vec<WeibullFit>,
    delta: Option<f64>,
    lip_sims: u64,
    cover_plan: Option<CoverPlan>,
}

/// [`Constants`] from the estimate (or the configuration's given values).
fn constants(
    r: &Resolved,
    est: &Estimate,
    inputs: &[Vec<f64>],
    w_bar: &[f64],
) -> Result<Constants> {
    // on the estimation's domain (X × W, or the grid's extent × W under the covering guarantee)
    let (lo, hi) = (&est.estimation.spec.lo, &est.estimation.spec.hi);
    if r.config.growth.guarantee == Guarantee::Cover {
        let (cp, lip_sims) = plan_cover(r, inputs, w_bar, lo, hi, est)?;
        // theta_1's row-sum bound: the infinity-norm constant M implies
        let lipschitz: Vec<f64> =
            cp.m.iter()
                .map(|m| {
                    m.iter()
                        .map(|row| row.iter().sum::<f64>())
                        .fold(0.0, f64::max)
                        .max(1e-12)
                })
                .collect();
        Ok(Constants {
            lipschitz,
            source: cp.m_source,
            fits: Vec::new(),
            delta: cp.m_delta,
            lip_sims,
            cover_plan: Some(cp),
        })
    } else {
        let (lipschitz, source, fits, delta, lip_sims) = lipschitz_constants(r, est, inputs)?;
        Ok(Constants {
            lipschitz,
            source,
            fits,
            delta,
            lip_sims,
            cover_plan: None,
        })
    }
}

/// The diagnosis per input and the verdict: the post floors against the domain and the target
/// of the finest grid, the affine pairwise bound's and an empty goal's reasons said.
fn diagnosed(
    f: &Floors,
    finest: &ddabs_common::grid::Grid,
    sp: &ddabs_common::scenario::SamplePlan,
    refining: bool,
    warnings: &mut Vec<String>,
) -> (Vec<InputDiagnostic>, Verdict) {
    let r = f.r;
    let g = &r.config.growth;
    let lams = scaled_post_floors(f, warnings);
    let widths = target_widths(&r.spec, finest);
    let (diagnostics, mut verdict) = diagnose(
        &Diagnosis {
            grid: &r.state_grid,
            w_bar: f.w_bar,
            biases: f.biases,
            lams: &lams,
            cover: f.cover,
            target: widths.as_deref(),
            epsilon: g.epsilon,
            beta_program: sp.beta_program,
            q: sp.q,
        },
        warnings,
    );
    if f.pairwise && g.bound_form == BoundForm::Affine && f.cover.is_none() {
        verdict.reason = affine_pairwise_reason(&verdict, refining);
    }
    (diagnostics, with_empty_goal(r, finest, verdict))
}

/// The post floors, each scaled by the `radius_scale` test hook as every post is.
fn scaled_post_floors(f: &Floors, warnings: &mut Vec<String>) -> Vec<Vec<f64>> {
    let scale = f.r.config.growth.radius_scale;
    post_floors(f, warnings)
        .into_iter()
        .map(|l| l.into_iter().map(|v| v * scale).collect())
        .collect()
}

/// The verdict when the goal holds no cell of `grid`: said first (no ε and no sample count can
/// help it), what the verdict said of its own after it.
fn with_empty_goal(r: &Resolved, grid: &ddabs_common::grid::Grid, verdict: Verdict) -> Verdict {
    let mut verdict = verdict;
    if let Some(why) = empty_goal(r, grid) {
        // first: no epsilon and no sample count can help a goal that holds no cell; what the
        // bias does besides is said after it
        // the old verdict's reason stays when it says something of its own (every post leaves
        // the domain); one about posts not fitting the target is this one, misread
        let other = !verdict.possible && !verdict.reason.contains("from outside the target");
        let reason = if other {
            let old = verdict
                .reason
                .trim_start_matches("no controller can come out: ");
            format!("{}; besides, {old}", why.0)
        } else {
            why.0
        };
        let mut suggestions = why.1;
        if other {
            suggestions.append(&mut verdict.suggestions);
        }
        verdict = Verdict {
            possible: false,
            reason,
            dominant: std::mem::take(&mut verdict.dominant),
            suggestions,
        };
    }
    verdict
}

/// Samples per pair: the cover grid's points, none for a sample-free bound, the PAC count, or the
/// scenario count (twice for the pairwise bound, which draws pairs).
fn samples_per_pair(
    g: &ddabs_common::config::GrowthSection,
    cover: Option<&CoverPlan>,
    sp: &ddabs_common::scenario::SamplePlan,
    pairwise: bool,
) -> u64 {
    let gb = g.growth_bound;
    match cover {
        Some(c) => c.points_per_pair,
        None if gb.sample_free() => 0,
        None if gb == GrowthBoundKind::Pac => pac_samples(g.epsilon, sp.beta_program, sp.q),
        None if pairwise => 2 * sp.samples_per_pair,
        None => sp.samples_per_pair,
    }
}

/// The simulations of the sampling on every level (the estimation's not included): each pair's
/// samples and nominal point on the starting grid; on finer levels one nominal successor per pair
/// (pairwise), at most a re-solve of every pair (cover).
fn simulations(
    level_grids: &[ddabs_common::grid::Grid],
    n_u: usize,
    samples_per_pair: u64,
    pairwise: bool,
) -> u64 {
    let per_pair = |level: usize| {
        if level > 0 && pairwise {
            1
        } else {
            samples_per_pair + 1
        }
    };
    level_grids
        .iter()
        .enumerate()
        .map(|(l, lg)| (lg.len() * n_u) as u64 * per_pair(l))
        .sum()
}

/// What the pairwise bound's θ₂ must cover, said with the biases.
fn pairwise_warning(biases: &[Bias]) -> String {
    format!(
        "refinement reuses the pairwise bound: two draws may differ by the whole disturbance range, so a valid \
         theta_2 is at least the spread of the successors over cell x W (gamma_e = {:?})",
        biases.iter().map(|b| b.gamma).collect::<Vec<_>>()
    )
}

/// `plan.disturbance`: given, none, or held at zero (the model has one, the configuration none).
fn disturbance_words(r: &Resolved, w_bar: &[f64]) -> String {
    if !r.w_bar.is_empty() {
        "given".to_string()
    } else if w_bar.is_empty() {
        "none".to_string()
    } else {
        HELD_AT_ZERO.to_string()
    }
}

/// Half-widths of `cell × W`.
fn half_widths(cell_radius: &[f64], w_bar: &[f64]) -> Vec<f64> {
    cell_radius.iter().chain(w_bar).copied().collect()
}

/// The covering guarantee's plan: M (given, or estimated from single-coordinate slopes), the grid
/// (given, or chosen from the padding it buys), and the padding per input. Returns the plan, the
/// simulations of the estimation.
fn plan_cover(
    r: &Resolved,
    inputs: &[Vec<f64>],
    w_bar: &[f64],
    lo: &[f64],
    hi: &[f64],
    est: &Estimate,
) -> Result<(CoverPlan, u64)> {
    let cv = &r.config.cover;
    let n = r.n();
    let d = n + w_bar.len();
    let n_u = inputs.len();
    let radius = r.state_grid.radius();
    let rho = half_widths(&radius, w_bar);
    let mut affine_entries: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n_u];
    let (m, source, observed, weights, sims) = match r.given_m() {
        Some(ms) => {
            if ms.len() != n_u {
                bail!(
                    "`cover.m` gives {} matrices, the run has {n_u} inputs",
                    ms.len()
                );
            }
            for (u, m) in ms.iter().enumerate() {
                if m.len() != n || m.iter().any(|row| row.len() != d) {
                    bail!(
                        "`cover.m` (input {u}) must have {n} rows (successor coordinates) of {d} columns \
                         (the {n} state coordinates, then the {} disturbance coordinates)",
                        d - n
                    );
                }
            }
            let w: Vec<f64> = ms
                .iter()
                .map(|m| m.concat())
                .fold(vec![0.0; n * d], |a, m| {
                    a.iter().zip(&m).map(|(x, y)| x.max(*y)).collect()
                });
            (ms, LipschitzSource::Given, Vec::new(), w, 0u64)
        }
        None => {
            let jobs = &est.estimation.jobs;
            let all = &est.maxima;
            if all.len() != jobs.len() || jobs.len() != n_u {
                bail!(
                    "the estimation of M returned maxima for {} of {n_u} inputs",
                    all.len()
                );
            }
            let mut ms = Vec::with_capacity(n_u);
            let mut observed = Vec::with_capacity(n_u);
            let mut weights = vec![0.0f64; n * d];
            for (ui, mx) in all.iter().enumerate() {
                if mx.len() != cv.batches * n * d {
                    bail!(
                        "the estimation of M for input {ui} returned {} maxima, {} expected",
                        mx.len(),
                        cv.batches * n * d
                    );
                }
                if mx.iter().any(|v| !v.is_finite()) {
                    bail!(
                        "estimating M for input {ui} ({:?}): the simulator returned non-finite successors",
                        inputs[ui]
                    );
                }
                let mut m = vec![0.0f64; n * d];
                let mut obs = vec![0.0f64; n * d];
                for e in 0..n * d {
                    let col: Vec<f64> = mx.chunks_exact(n * d).map(|b| b[e]).collect();
                    let fit = fit_reverse_weibull(&col);
                    // a relative margin of 1e-9 covers floating-point rounding of the slopes
                    m[e] = fit.estimate * (1.0 + 1e-9);
                    obs[e] = fit.max_observed;
                }
                let w = grid_weights(&m, mx);
                for e in 0..n * d {
                    weights[e] = weights[e].max(w[e]);
                    if m[e] > 0.0 && w[e] == 0.0 {
                        affine_entries[ui].push((e / d, e % d));
                    }
                }
                ms.push(m.chunks(d).map(|row| row.to_vec()).collect::<Vec<_>>());
                observed.push(obs.chunks(d).map(|row| row.to_vec()).collect::<Vec<_>>());
            }
            let sims = jobs.iter().map(|j| j.simulations()).sum();
            (ms, LipschitzSource::Estimated, observed, weights, sims)
        }
    };
    let (grid, grid_source) = match &cv.counts {
        Some(c) => {
            let c = c.get_ref();
            if c.len() != d {
                bail!(
                    "`cover.counts` has {} entries; the sample space cell x W has {d} coordinates ({n} state, {} disturbance)",
                    c.len(),
                    d - n
                );
            }
            if let Some(j) = (0..d).find(|&j| rho[j] == 0.0 && c[j] != 1) {
                bail!("`cover.counts`: coordinate {j} has zero width, so it takes exactly 1 point");
            }
            (CoverGrid::new(c.clone(), &rho), "given")
        }
        None => (
            choose_grid(&weights, n, &rho, &radius, cv.pad_ratio, cv.max_points),
            "chosen",
        ),
    };
    let pads: Vec<Vec<f64>> = m
        .iter()
        .map(|mu| padding(&mu.concat(), n, &grid.half_spacing))
        .collect();
    let cp = CoverPlan {
        counts: grid.counts.clone(),
        half_spacing: grid.half_spacing.clone(),
        points_per_pair: grid.points(),
        grid_source: grid_source.into(),
        pad_ratio: cv.pad_ratio,
        max_points: cv.max_points,
        padding_over_cell_radius: pads
            .iter()
            .map(|p| p.iter().zip(&radius).map(|(a, b)| a / b).collect())
            .collect(),
        padding: pads,
        m,
        m_source: source,
        m_max_observed: observed,
        m_delta: (source == LipschitzSource::Estimated).then_some(cv.delta),
        affine_entries,
        domain_lo: lo.to_vec(),
        domain_hi: hi.to_vec(),
    };
    Ok((cp, sims))
}

/// `[a, b, ...]` in scientific notation with 4 decimals.
fn sci(v: &[f64]) -> String {
    format!(
        "[{}]",
        v.iter()
            .map(|x| format!("{x:.4e}"))
            .collect::<Vec<_>>()
            .join(", ")
    )
}

/// A raise of an estimated L by at most this share of L is floating-point rounding of the same
/// maximum (the estimate and the sampled slope are computed in different orders): it is still made,
/// and `summary.json` has the exact figures, but no warning is given.
pub const ROUNDING_RAISE: f64 = 1e-6;

/// A raise of an estimated M for one input, as the bounds stage found it necessary.
pub struct MRaise<'a> {
    /// The input.
    pub input: usize,
    /// The entries raised: (row, column, old, new).
    pub raises: &'a [(usize, usize, f64, f64)],
    /// The padding before.
    pub old_padding: &'a [f64],
    /// The padding after.
    pub padding: &'a [f64],
    /// The cell radius (the padding's ratio to it is stated).
    pub cell_radius: &'a [f64],
    /// The pairs whose neighbouring samples refuted M.
    pub refuted_pairs: usize,
    /// Whether M had been raised before for this input.
    pub again: bool,
}

impl Plan {
    /// The plan's next revision after the data showed a slope above the estimated L of input
    /// `u`: L raised to `slope` and γ to what it gives ([`bias_for`]), the diagnosis's γ with it,
    /// a warning unless the raise is only rounding ([`ROUNDING_RAISE`]). Returns
    /// the revision and the new bias. The confidence statement is restated by [`Plan::restated`].
    pub fn with_raised_l(
        mut self,
        g: &ddabs_common::config::GrowthSection,
        pairwise: bool,
        u: usize,
        slope: f64,
        cell_radius: &[f64],
        w_bar: &[f64],
    ) -> (Plan, Bias) {
        let old_gamma = self.gamma[u];
        let bias = bias_for(g, pairwise, slope, cell_radius, w_bar);
        let rel = (slope - self.lipschitz[u]) / self.lipschitz[u].abs().max(f64::MIN_POSITIVE);
        if rel > ROUNDING_RAISE {
            self.warnings.push(format!(
                "input {u}: a sampled slope {slope} exceeded the estimated L {} by {:.3e} ({rel:.2e} of L); L was \
                 raised to it and gamma from {old_gamma} to {}",
                self.lipschitz[u],
                slope - self.lipschitz[u],
                bias.gamma
            ));
        } else {
            // the same maximum, rounded differently: raised (the summary has the exact figures),
            // but nothing a user needs to act on
            tracing::debug!(
                input = u,
                "L raised by rounding only: {} -> {slope}",
                self.lipschitz[u]
            );
        }
        self.lipschitz[u] = slope;
        self.gamma[u] = bias.gamma;
        self.gamma_closed_form[u] = bias.gamma_closed_form;
        // the diagnosis states the γ the posts have (its post floors stay lower bounds)
        if let Some(d) = self.diagnostics.iter_mut().find(|d| d.input == u) {
            d.gamma = bias.gamma;
        }
        (self, bias)
    }

    /// The plan's next revision after neighbouring grid samples refuted an estimated M: the
    /// raised entries, the padding and its ratio to the cell radius, and a warning that says so.
    pub fn with_raised_m(mut self, m: MRaise) -> Plan {
        let u = m.input;
        if let Some(cp) = self.cover.as_mut() {
            for &(k, j, _, new) in m.raises {
                cp.m[u][k][j] = new;
            }
            cp.padding[u] = m.padding.to_vec();
            cp.padding_over_cell_radius[u] = m
                .padding
                .iter()
                .zip(m.cell_radius)
                .map(|(p, r)| p / r)
                .collect();
        }
        let raised: Vec<String> = m
            .raises
            .iter()
            .map(|(k, j, old, new)| format!("M[{k}][{j}] {old} -> {new}"))
            .collect();
        self.warnings.push(format!(
            "input {u}: neighbouring grid samples of {} pairs showed slopes above the estimated M{}; M was \
             raised ({}) with the estimate's margin, the padding from {:?} to {:?}, and every pair \
             of the input was padded again",
            m.refuted_pairs,
            if m.again { " as raised before" } else { "" },
            raised.join(", "),
            m.old_padding,
            m.padding,
        ));
        tracing::warn!("{}", self.warnings.last().map(String::as_str).unwrap_or(""));
        self
    }

    /// The revision whose posts were all scaled by `growth.radius_scale` (NOT VALID below 1).
    pub fn radius_scaled(mut self, scale: f64) -> Plan {
        let w = format!(
            "growth.radius_scale = {scale}: every post radius was scaled; {}",
            if scale < 1.0 {
                "THE GUARANTEE DOES NOT HOLD (a test hook for ddabs falsify)"
            } else {
                "posts are wider than the method's"
            }
        );
        if scale < 1.0 {
            self.confidence = format!("NOT VALID: {w}. {}", self.confidence);
        }
        self.warnings.push(w);
        self
    }

    /// The same plan with its confidence statement written again from what it now holds (after
    /// the raises of the bounds stage).
    pub fn restated(mut self) -> Plan {
        self.confidence = self.confidence_text();
        self
    }
}

impl Plan {
    /// The confidence statement in words, from the plan's numbers, with what it says of W.
    pub fn confidence_text(&self) -> String {
        let text = self.confidence_body();
        if self.disturbance == HELD_AT_ZERO {
            format!(
                "{text} The model's {} disturbance coordinates are held at w = 0 (the configuration has no \
                 [disturbance]): the guarantee is for the undisturbed system.",
                self.w_bar.len()
            )
        } else {
            text
        }
    }

    fn confidence_body(&self) -> String {
        if let Some(c) = &self.cover {
            return format!(
                "Covering guarantee: every growth bound of the abstraction holds at every point of its cell and every \
                 disturbance in W, with no probability involved (no epsilon, no beta: they do not apply), so a \
                 controller that wins on the abstraction satisfies the specification at the sampling instants. Each \
                 bound comes from a product grid of {} points per pair ({:?} per coordinate of cell x W, half-spacing \
                 {:?}) padded by sum_j M_kj c_j; the statement is conditional on the coordinate-wise Lipschitz \
                 matrices M(u) ({}) bounding the system's one-coordinate difference quotients on {:?}..{:?}. {}",
                c.points_per_pair,
                c.counts,
                c.half_spacing,
                match c.m_source {
                    LipschitzSource::Given => "given in the configuration",
                    LipschitzSource::Estimated | LipschitzSource::NotUsed => {
                        "estimated by extreme-value theory on single-coordinate slopes"
                    }
                },
                c.domain_lo,
                c.domain_hi,
                if c.points_per_pair > 1 {
                    "Every pair of neighbouring grid samples is checked against M (a check that can refute M, never \
                     confirm it)."
                } else {
                    "With one grid point per pair there are no neighbouring samples to check M against: it rests on \
                     the estimation (or the configuration) alone."
                }
            );
        }
        match self.growth_bound {
            GrowthBoundKind::Model => {
                return "Model-based baseline (growth_bound = \"model\", SCOTS v0.2's growth bound from the model's \
                        Jacobian bound): every post contains the model's reachable set at the sampling instants, \
                        given the model; no data, no confidence parameters."
                    .to_string()
            }
            GrowthBoundKind::Exact => {
                return "Exact baseline (growth_bound = \"exact\"): every post is the interval hull of the linear \
                        model's true reachable set (matrix exponential), the tightest box post there is; no data, no \
                        confidence parameters. Every sound abstraction's winning domain on this grid lies inside this \
                        one's."
                    .to_string()
            }
            GrowthBoundKind::Lipschitz => {
                return format!(
                    "Lipschitz baseline (growth_bound = \"lipschitz\", theta_1 = L, no LP): every post has radius \
                     L(u) max(r, w_bar) about the nominal successor, which holds at every point of every cell \
                     conditional on L(u) = {:?} ({}) bounding the slopes with respect to (x, w).",
                    self.lipschitz,
                    match self.lipschitz_source {
                        LipschitzSource::Given => "given in the configuration",
                        _ => "estimated by extreme-value theory, Algorithm 2",
                    }
                )
            }
            GrowthBoundKind::Pac => {
                return format!(
                    "PAC baseline (growth_bound = \"pac\", Xue et al.): N = {} samples per pair from \
                     N >= (2/epsilon)(ln(1/beta) + q) with epsilon = {}, beta per program {:.3e}, q = {}, and no bias: \
                     with confidence 1 - beta each bound holds for all but a share epsilon of cell x W. NOT a bound at \
                     every point: a controller built on it is not guaranteed at every state.",
                    self.samples_per_pair, self.epsilon, self.beta_program, self.q
                )
            }
            GrowthBoundKind::Scenario | GrowthBoundKind::Pairwise => {}
        }
        let pairs = (self.n_x * self.n_u) as u64;
        let text = format!(
            "With confidence at least {:.6} (1 - beta, beta = {}), every growth bound of the abstraction holds \
             at every point of its cell and every disturbance in W, so a controller that wins on the abstraction \
             satisfies the specification at the sampling instants. Each of the {} scenario programs has \
             confidence 1 - {:.3e} with epsilon = {}, q = {} and N = {} samples; the statement is conditional on \
             the Lipschitz constants L(u) = {:?} ({}) being true bounds of the system's slopes with respect to \
             (x, w).",
            1.0 - self.beta,
            self.beta,
            match self.sample_bound {
                SampleBound::Rows => pairs * self.n as u64,
                _ => pairs,
            },
            self.beta_program,
            self.epsilon,
            self.q,
            self.samples_per_pair,
            self.lipschitz,
            match self.lipschitz_source {
                LipschitzSource::Given => "given in the configuration",
                LipschitzSource::Estimated => "estimated by extreme-value theory, Algorithm 2",
                LipschitzSource::NotUsed => "not used",
            }
        );
        let text = if self.sample_bound == SampleBound::PaperCode {
            format!("NOT COVERED BY THE THEOREM (paper-code sample counts). {text}")
        } else {
            text
        };
        if self.bias == BiasMode::PaperCode && self.gamma_inverse == InverseKind::Piecewise {
            format!(
                "NOT VALID: bias = \"paper-code\" uses the authors' closed-form gamma outside its range, so the growth \
                 bounds do not hold with the confidence stated below; this run reproduces the paper's numbers only. {text}"
            )
        } else {
            text
        }
    }

    /// The plan for people.
    pub fn render(&self) -> String {
        let mut s = String::new();
        let mut line = |k: &str, v: String| s.push_str(&format!("{k:<22} {v}\n"));
        line(
            "simulator",
            format!("{} (tau = {})", self.simulator, self.tau),
        );
        line(
            "state grid",
            format!(
                "{} cells {:?} ({}{}), radius {:?}",
                self.n_x,
                self.cells_per_dim,
                self.grid,
                if self.grid_tiles_exactly {
                    ""
                } else {
                    ", reaches past ub"
                },
                self.cell_radius
            ),
        );
        line("inputs", format!("{} {:?}", self.n_u, self.inputs));
        line(
            "disturbance w_bar",
            match self.disturbance.as_str() {
                HELD_AT_ZERO => format!(
                    "{:?} (held at w = 0: the model has {} disturbance coordinates and the configuration \
                     no [disturbance]; the guarantee is for the undisturbed system)",
                    self.w_bar,
                    self.w_bar.len()
                ),
                _ => format!("{:?}", self.w_bar),
            },
        );
        line(
            "bound form",
            format!("{:?}", self.bound_form).to_lowercase(),
        );
        if self.cover.is_none() {
            line(
                "sample bound",
                format!(
                    "{}: q = {}, beta per program = {:.4e}",
                    match self.sample_bound {
                        SampleBound::Rows => "one scenario program per row",
                        SampleBound::Joint => "one joint program per pair (Theorem 1)",
                        SampleBound::PaperCode =>
                            "the authors' code's counts (not covered by the theorem)",
                    },
                    self.q,
                    self.beta_program
                ),
            );
        }
        if let Some(c) = &self.cover {
            self.render_cover(c, &mut line);
        } else {
            line("epsilon, beta", format!("{}, {}", self.epsilon, self.beta));
        }
        line("samples per pair N", self.samples_per_pair.to_string());
        if let Some(rf) = &self.refinement {
            line(
                "refinement",
                format!(
                    "up to {} levels, cells halve per level; {}",
                    rf.max_levels, rf.bound
                ),
            );
            for l in &rf.levels {
                line(
                    &format!("  level {}", l.level),
                    format!("eta {:?}, {} cells {:?}", l.eta, l.cells, l.cells_per_dim),
                );
            }
        }
        line(
            "lipschitz L(u)",
            format!(
                "{:?} ({})",
                self.lipschitz,
                match self.lipschitz_source {
                    LipschitzSource::Given => "given",
                    LipschitzSource::Estimated => "estimated",
                    LipschitzSource::NotUsed => "not used",
                }
            ),
        );
        for (u, f) in self.lipschitz_fit.iter().enumerate() {
            line(&format!("  fit input {u}"), fit_words(f));
        }
        if self.cover.is_none() {
            line(
                "gamma(u)",
                format!(
                    "{:?} ({})",
                    self.gamma,
                    match self.gamma_inverse {
                        InverseKind::ClosedForm => "the paper's closed form holds",
                        InverseKind::Piecewise =>
                            "the exact inverse of h: the paper's closed form is out of its range here",
                        InverseKind::Degenerate => "no sampled dimension has positive width",
                    }
                ),
            );
        }
        line("simulations", self.simulations.to_string());
        line(
            "recording size",
            format!(
                "{} ({} bytes, with --record samples)",
                human_bytes(self.recording_bytes as f64),
                self.recording_bytes
            ),
        );
        line(
            "coordinator memory",
            format!(
                "about {} at its peak ({} pairs: {:.0} bytes a pair while sampling, {:.0} while \
                 solving the game)",
                human_bytes(self.memory.peak_bytes),
                self.memory.pairs,
                self.memory.sampling_bytes_per_pair,
                self.memory.synthesis_bytes_per_pair
            ),
        );
        self.render_verdict(&mut line);
        s.push_str(&format!("\n{}\n", self.confidence));
        for w in &self.warnings {
            s.push_str(&format!("warning: {w}\n"));
        }
        s
    }

    /// The covering guarantee's lines of [`Plan::render`].
    fn render_cover(&self, c: &CoverPlan, line: &mut dyn FnMut(&str, String)) {
        line(
            "guarantee",
            "cover (every point of every cell, conditional on M; no epsilon, no beta)".into(),
        );
        line(
            "cover grid",
            format!(
                "{:?} points per coordinate of cell x W ({}), {} per pair, half-spacing {:?}",
                c.counts, c.grid_source, c.points_per_pair, c.half_spacing
            ),
        );
        line(
            "  target",
            format!(
                "padding <= {} x cell radius, at most {} points",
                c.pad_ratio, c.max_points
            ),
        );
        line(
            "matrix M(u)",
            format!(
                "{} on {:?}..{:?}{}",
                match c.m_source {
                    LipschitzSource::Given => "given".to_string(),
                    LipschitzSource::Estimated | LipschitzSource::NotUsed => format!(
                        "estimated (neighbour offset {} of each side)",
                        c.m_delta.unwrap_or(0.0)
                    ),
                },
                c.domain_lo,
                c.domain_hi,
                if self.n_u > 4 {
                    ", inputs 0 and last shown"
                } else {
                    ""
                }
            ),
        );
        for (u, m) in c.m.iter().enumerate() {
            if self.n_u > 4 && u != 0 && u + 1 != self.n_u {
                continue;
            }
            line(
                &format!("  M input {u}"),
                format!(
                    "[{}]",
                    m.iter().map(|row| sci(row)).collect::<Vec<_>>().join(", ")
                ),
            );
            line(
                &format!("  padding input {u}"),
                format!(
                    "{} = {:.3?} x cell radius{}",
                    sci(&c.padding[u]),
                    c.padding_over_cell_radius[u],
                    if c.affine_entries[u].is_empty() {
                        String::new()
                    } else {
                        format!(
                            "; affine in entries (k, j) {:?}: more points buy nothing there",
                            c.affine_entries[u]
                        )
                    }
                ),
            );
        }
    }

    /// The per-input diagnostics and the verdict, for [`Plan::render`].
    fn render_verdict(&self, line: &mut dyn FnMut(&str, String)) {
        for d in &self.diagnostics {
            line(
            &format!("  input {}", d.input),
            format!(
                "post radius >= {:.3e} = {:.2} x cell radius, >= {:.1} % of the domain, >= {:?} cells wide{}",
                d.min_post_radius,
                d.min_radius_over_cell_radius.iter().cloned().fold(0.0, f64::max),
                100.0 * d.min_width_over_domain.iter().cloned().fold(0.0, f64::max),
                d.min_post_cells,
                if d.every_post_leaves { " (every post leaves the domain)" } else { "" }
            ),
        );
        }
        line(
            "verdict",
            format!(
                "{}: {}",
                if self.verdict.possible {
                    "possible"
                } else {
                    "NO CONTROLLER"
                },
                self.verdict.reason
            ),
        );
        if !self.verdict.dominant.is_empty() {
            line("  posts set by", self.verdict.dominant.join(", "));
        }
        let label = if self.verdict.possible {
            "  for tighter posts"
        } else {
            "  would help"
        };
        for sg in &self.verdict.suggestions {
            line(label, sg.clone());
        }
    }
}

/// A size for people: `2.1 GB`, `340 MB`, `12 kB`, `512 bytes` (decimal units).
pub fn human_bytes(b: f64) -> String {
    match b {
        b if b >= 1e12 => format!("{:.1} TB", b / 1e12),
        b if b >= 1e9 => format!("{:.1} GB", b / 1e9),
        b if b >= 1e6 => format!("{:.0} MB", b / 1e6),
        b if b >= 1e3 => format!("{:.0} kB", b / 1e3),
        b => format!("{b:.0} bytes"),
    }
}

/// L(u) under the scenario guarantee: not used by the model and exact baselines, given by the
/// configuration, or fitted to the estimate's batch maxima (a reverse Weibull per input, its
/// estimate with a relative margin of 1e-9). Gives (L, source, fits, δ, simulations).
#[allow(clippy::type_complexity)]
fn lipschitz_constants(
    r: &Resolved,
    est: &Estimate,
    inputs: &[Vec<f64>],
) -> Result<(Vec<f64>, LipschitzSource, Vec<WeibullFit>, Option<f64>, u64)> {
    let n_u = inputs.len();
    let gb = r.config.growth.growth_bound;
    if matches!(gb, GrowthBoundKind::Model | GrowthBoundKind::Exact) {
        return Ok((
            vec![0.0; n_u],
            LipschitzSource::NotUsed,
            Vec::new(),
            None,
            0,
        ));
    }
    if let Some(l) = r.given_lipschitz() {
        return Ok((l, LipschitzSource::Given, Vec::new(), None, 0));
    }
    let jobs = &est.estimation.jobs;
    let all = &est.maxima;
    if all.len() != jobs.len() || jobs.len() != n_u {
        bail!(
            "the Lipschitz estimation returned maxima for {} of {n_u} inputs",
            all.len()
        );
    }
    let mut ls = Vec::with_capacity(n_u);
    let mut fits = Vec::with_capacity(n_u);
    for (ui, m) in all.iter().enumerate() {
        // a NaN maximum: no pair of that batch had finite successors
        let m: Vec<f64> = m.iter().copied().filter(|v| !v.is_nan()).collect();
        let (batches, empty) = (all[ui].len(), all[ui].len() - m.len());
        if m.is_empty() {
            bail!(
                "Lipschitz estimation for input {ui} ({:?}): every one of the {batches} batches ({} pairs) had \
                 non-finite successors, so the data say nothing about L; the simulator gives no finite successor \
                 for this input near the sampled points (check it, or give `lipschitz.value`)",
                inputs[ui],
                batches * r.config.lipschitz.pairs_per_batch
            );
        }
        if m.iter().any(|v| v.is_infinite()) {
            bail!(
                "Lipschitz estimation for input {ui} ({:?}): a slope overflowed (the simulator returned huge \
                 successors)",
                inputs[ui]
            );
        }
        if empty > 0 {
            tracing::warn!(
                input = ui,
                "{empty} of {batches} Lipschitz batches had no pair with finite successors; L is fitted to the other {}",
                m.len()
            );
        }
        let fit = fit_reverse_weibull(&m);
        // a relative margin of 1e-9 covers floating-point rounding of the slopes (a linear
        // system's slopes tie with the estimate up to rounding)
        ls.push(fit.estimate * (1.0 + 1e-9));
        fits.push(fit);
    }
    let sims = jobs.iter().map(|j| j.simulations()).sum();
    Ok((
        ls,
        LipschitzSource::Estimated,
        fits,
        Some(est.estimation.spec.delta),
        sims,
    ))
}

/// The recording's expected size (docs/recording.md): per pair a sample block (36-byte header,
/// the N successors and the nominal one) and its growth bound as JSON (about 150 + 50n bytes),
/// each with 31 bytes of MCAP message header; per Lipschitz point its successor; plus task
/// messages.
fn recording_bytes(pairs: u64, n: usize, samples_per_pair: u64, lip_sims: u64) -> u64 {
    pairs * (36 + 31 + 8 * n as u64 * (samples_per_pair + 1) + 31 + 150 + 50 * n as u64)
        + lip_sims * 8 * n as u64
        + pairs / 64 * 600
}

/// The refinement part of the plan: the levels' grids and how each level is bounded.
fn refinement_plan(
    levels: u32,
    pairwise: bool,
    level_grids: &[ddabs_common::grid::Grid],
    finest_radius: &[f64],
    radius: &[f64],
) -> RefinementPlan {
    RefinementPlan {
        max_levels: levels,
        factor: 2,
        bound: if pairwise {
            "pairwise: 2N samples per coarse pair once; every finer cell gets theta_1 r + theta_2 around its own \
             nominal successor"
                .into()
        } else {
            "cover: each level re-solves (nominal cover bound) every pair of the cells not yet winning; cells \
             inside the previous level's winning domain keep their parent's post"
                .into()
        },
        objective_radius: if pairwise {
            finest_radius.to_vec()
        } else {
            radius.to_vec()
        },
        levels: level_grids
            .iter()
            .enumerate()
            .map(|(l, lg)| LevelPlan {
                level: l as u32,
                eta: lg.eta.clone(),
                cells: lg.len(),
                cells_per_dim: lg.n.clone(),
            })
            .collect(),
    }
}

/// What the floors of the posts depend on.
struct Floors<'a> {
    r: &'a Resolved,
    seed: u64,
    cover: Option<&'a CoverPlan>,
    lipschitz: &'a [f64],
    biases: &'a [Bias],
    growth: &'a [GrowthParams],
    inputs: &'a [Vec<f64>],
    w_bar: &'a [f64],
    samples_per_pair: u64,
    pairwise: bool,
    finest_radius: &'a [f64],
}

/// The floor of every post radius per input and coordinate, before any simulation: the cover
/// padding, the Lipschitz baseline's radius, the bias (doubled by the paper's radius), or the
/// affine pairwise bound's floor from the seed's points.
fn post_floors(f: &Floors, warnings: &mut Vec<String>) -> Vec<Vec<f64>> {
    let (r, seed) = (f.r, f.seed);
    let g = &r.config.growth;
    let gb = g.growth_bound;
    let n = r.n();
    let n_u = f.inputs.len();
    let radius = r.state_grid.radius();
    let (lipschitz, biases, w_bar, pairwise) = (f.lipschitz, f.biases, f.w_bar, f.pairwise);
    match f.cover {
        Some(c) => c.padding.clone(),
        None if gb == GrowthBoundKind::Lipschitz => lipschitz
            .iter()
            .map(|&l| vec![l * radius.iter().chain(w_bar).cloned().fold(0.0, f64::max); n])
            .collect(),
        None if biases.is_empty() => vec![vec![0.0; n]; n_u],
        // the affine pairwise bound's rows bind only at the sampled pair distances: its floor
        // comes from the seed's points (no simulation), or is 0 when that is too much work
        None if pairwise && g.bound_form == BoundForm::Affine => {
            let probe = SamplingParams {
                seed,
                grid: r.state_grid.clone(),
                inputs: f.inputs.to_vec(),
                w_bar: w_bar.to_vec(),
                samples: 2 * f.samples_per_pair,
                growth: f.growth.to_vec(),
                cover: None,
                pairwise: true,
            };
            match pairwise_floor(&probe, f.finest_radius) {
                Some(floor) => floor.into_iter().map(|f| vec![f; n]).collect(),
                None => {
                    warnings.push(format!(
                        "the affine pairwise bound's floor was not computed before sampling (more than {PAIRWISE_FLOOR_BUDGET} \
                         sample pairs to look at); the run decides after the starting level"
                    ));
                    biases
                        .iter()
                        .map(|b| {
                            vec![
                                if g.radius == RadiusMode::Paper {
                                    b.gamma
                                } else {
                                    0.0
                                };
                                n
                            ]
                        })
                        .collect()
                }
            }
        }
        None => biases
            .iter()
            .map(|b| {
                vec![
                    b.gamma
                        * if g.radius == RadiusMode::Paper {
                            2.0
                        } else {
                            1.0
                        };
                    n
                ]
            })
            .collect(),
    }
}

/// The bias γ per input and which inverse of h gave it (none under the covering guarantee, which
/// pads instead, and for the baselines); warns where the paper's closed form is out of range.
fn biases(
    r: &Resolved,
    pairwise: bool,
    lipschitz: &[f64],
    w_bar: &[f64],
    warnings: &mut Vec<String>,
) -> (Vec<Bias>, InverseKind) {
    let g = &r.config.growth;
    let gb = g.growth_bound;
    let cover_mode = g.guarantee == Guarantee::Cover;
    let radius = r.state_grid.radius();
    let biases: Vec<Bias> = if cover_mode || gb.sample_free() || gb == GrowthBoundKind::Pac {
        // no bias: the covering guarantee pads instead; the baselines have none
        Vec::new()
    } else {
        lipschitz
            .iter()
            .map(|&l| bias_for(g, pairwise, l, &radius, w_bar))
            .collect()
    };
    let gamma_inverse = biases
        .first()
        .map(|b| b.kind)
        .unwrap_or(InverseKind::ClosedForm);
    if gamma_inverse == InverseKind::Piecewise && g.bias == BiasMode::PaperCode {
        warnings.push(format!(
            "bias = \"paper-code\": the authors' closed-form bias gamma = {:?} is used outside its range (its eps-ball \
             is wider than a side of cell x W); THE BOUND IS NOT VALID HERE — the valid gamma would be larger. This \
             run only reproduces the paper's numbers",
            biases.iter().map(|b| b.gamma).collect::<Vec<_>>()
        ));
    } else if gamma_inverse == InverseKind::Piecewise {
        warnings.push(format!(
            "the paper's closed-form bias is not valid here (its eps-ball is wider than a side of cell x W): \
             it would give gamma = {:?}; the valid gamma is {:?}",
            biases.iter().map(|b| b.gamma_closed_form).collect::<Vec<_>>(),
            biases.iter().map(|b| b.gamma).collect::<Vec<_>>()
        ));
    }
    (biases, gamma_inverse)
}

/// The growth-bound parameters per input, as the workers receive them.
fn growth_params(
    r: &Resolved,
    biases: &[Bias],
    lipschitz: &[f64],
    pairwise: bool,
    finest_radius: &[f64],
    cover_plan: Option<&CoverPlan>,
) -> Vec<GrowthParams> {
    let g = &r.config.growth;
    let (n, n_u) = (r.n(), lipschitz.len());
    let radius = r.state_grid.radius();
    (0..n_u)
        .map(|u| GrowthParams {
            form: g.bound_form,
            objective: g.objective,
            radius_mode: g.radius,
            gamma: biases.get(u).map(|b| b.gamma).unwrap_or(0.0),
            lipschitz: lipschitz[u],
            theta_max: r.theta_max.clone(),
            cell_radius: radius.clone(),
            weight_radius: if pairwise {
                finest_radius.to_vec()
            } else {
                radius.clone()
            },
            cover: cover_plan.map(|c| CoverTerms {
                shrink: c.half_spacing[..n].to_vec(),
                padding: c.padding[u].clone(),
                m: c.m[u].concat(),
            }),
        })
        .collect()
}

/// The verdict's reason for the affine pairwise bound, whose floor is known only from the seed's
/// points (and whose refinement decides after the starting level).
fn affine_pairwise_reason(verdict: &Verdict, refining: bool) -> String {
    let how = "the affine pairwise bound's posts theta_1 r + theta_2 are at least gamma_e - L s, s the smallest \
               excess over the finest cell radius of a pair's sampled distances |x_a - x_b| (the seed's points, \
               known before any simulation; theta_1 >= 0 with row sums <= L, theta_2 >= gamma_e - theta_1 |x_a - x_b|)";
    if verdict.possible && refining {
        format!(
            "not decided before sampling: {how}, and some pairs' floors fit; after the starting level's bounds the \
             run checks every finer level's posts and stops there when none can serve the specification"
        )
    } else if verdict.possible {
        format!("not decided before sampling: {how}, and some pairs' floors fit")
    } else {
        format!("{} (the floor: {how})", verdict.reason)
    }
}

/// The baselines that need the model itself: `model` and `exact` need a built-in model, `exact`
/// a linear one.
fn check_baseline_model(r: &Resolved, model: Option<&Model>) -> Result<()> {
    let gb = r.config.growth.growth_bound;
    if matches!(gb, GrowthBoundKind::Model | GrowthBoundKind::Exact) {
        match model {
            None => bail!(
                "`growth_bound = {gb:?}` needs a built-in model; `{}` is an external simulator",
                r.config.system.simulator
            ),
            Some(m) if gb == GrowthBoundKind::Exact && m.linear.is_none() => bail!(
                "`growth_bound = \"exact\"` needs a linear model (dcdc, power3a3m, rooms); `{}` is not linear",
                r.config.system.simulator
            ),
            Some(m) if gb == GrowthBoundKind::Model && m.model_based.is_none() => bail!(
                "`growth_bound = \"model\"` needs a model-based growth bound; `{}` has none (dcdc, vehicle, power3a3m and rooms do)",
                r.config.system.simulator
            ),
            _ => {}
        }
    }
    Ok(())
}

/// The grid of every refinement level, the starting one first.
fn level_grids(r: &Resolved, levels: u32) -> Result<Vec<ddabs_common::grid::Grid>> {
    let mut level_grids = vec![r.state_grid.clone()];
    for _ in 1..levels {
        let next = level_grids
            .last()
            .and_then(|g| g.refined())
            .context("refinement: the grid cannot be refined")?;
        level_grids.push(next);
    }
    Ok(level_grids)
}

/// What the configuration's grid and sample bound need said.
fn grid_warnings(r: &Resolved) -> Vec<String> {
    let g = &r.config.growth;
    let mut warnings = Vec::new();
    if r.state_grid.convention == ddabs_common::grid::GridConvention::Tile
        && !r.state_grid.tiles_exactly()
    {
        warnings.push(format!(
            "eta does not divide X: the last cell of some dimension reaches past ub (grid extent {:?})",
            r.state_grid.extent().hi
        ));
    }
    if let Some(x0) = &r.initial {
        if r.state_grid.cell_of(x0).is_none() {
            warnings.push(format!(
                "the initial state {x0:?} lies outside the state space X ({:?} .. {:?}): no controller can promise \
                 anything from there",
                r.state_grid.lb, r.state_grid.ub
            ));
        }
    }
    if g.sample_bound == SampleBound::PaperCode {
        warnings.push(
            "sample_bound = \"paper-code\" reproduces the authors' sample counts; they are not covered by the \
             scenario theorem for this abstraction"
                .into(),
        );
    }
    warnings
}

/// A reverse-Weibull fit in words, leaving out the figures the fit does not define.
fn fit_words(f: &ddabs_common::lipschitz::WeibullFit) -> String {
    use ddabs_common::lipschitz::FitKind;
    let finite = |v: f64| v.is_finite();
    match f.kind {
        FitKind::Interior if finite(f.shape) && finite(f.log_likelihood) => format!(
            "reverse-Weibull fit of {} batch maxima: upper end {:.6} (largest observed {:.6}), scale {:.3e}, shape {:.3}",
            f.samples, f.location, f.max_observed, f.scale, f.shape
        ),
        FitKind::Interior | FitKind::Boundary => format!(
            "the {} batch maxima fit no reverse Weibull with an upper end above them: L is the largest observed, {:.6}",
            f.samples, f.max_observed
        ),
        FitKind::Degenerate => format!(
            "all {} batch maxima are equal (the map's slope is reached everywhere): L is their value, {:.6}",
            f.samples, f.max_observed
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DCDC: &str = r#"
[system]
simulator = "dcdc"
[state]
lb = [1.15, 5.45]
ub = [1.55, 5.85]
eta = [0.01, 0.01]
[input]
lb = [1]
ub = [2]
eta = [1]
[lipschitz]
batches = 100
[spec]
kind = "safety"
safe = [{ lo = [1.15, 5.45], hi = [1.55, 5.85] }]
"#;

    fn planned(r: &Resolved, memory: Option<f64>) -> Result<Prepared> {
        let system = crate::model::system(r).unwrap();
        let mut exec =
            crate::executor::InProcess::new(system.simulator().unwrap(), None, None).unwrap();
        let est = crate::estimate::estimate(r, 3, &system.w_bar, &mut exec).unwrap();
        let host = Host {
            memory_bytes: memory,
        };
        plan(r, 3, &est, system, &host)
    }

    /// The plan states the coordinator's peak and refuses a run that does not fit, with the
    /// numbers, exactly where the estimate passes the machine's memory.
    #[test]
    fn a_run_the_coordinator_cannot_hold_is_refused_with_the_numbers() {
        let r = Resolved::parse(DCDC).unwrap();
        let pairs = (r.state_grid.len() * 2) as u64;
        let est = memory_estimate(2, pairs, 0, false);
        assert_eq!(est.sampling_bytes_per_pair, 6.0);
        assert_eq!(est.synthesis_bytes_per_pair, 4.5 + 4.0 + 1.5);
        assert_eq!(est.peak_bytes, FIXED_BYTES + pairs as f64 * 10.0);
        // a finer level's bounds in memory
        assert_eq!(
            memory_estimate(2, pairs, 0, true).sampling_bytes_per_pair,
            32.0 + 1.0 + 6.0
        );
        let prep = planned(&r, Some(est.peak_bytes + 1.0)).unwrap();
        assert_eq!(prep.plan.memory, est);
        assert!(prep.plan.render().contains("coordinator memory"));
        let err = planned(&r, Some(est.peak_bytes - 1.0))
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains(&format!("{pairs} pairs"))
                && err.contains("GB at the coordinator's peak")
                && err.contains("6 bytes a pair while sampling, 10 while solving"),
            "{err}"
        );
        // an LTL game's product adds per automaton state
        assert_eq!(
            memory_estimate(3, 1, 5, false).synthesis_bytes_per_pair,
            6.5 + 4.0 + 1.5 + 162.5
        );
    }
}
