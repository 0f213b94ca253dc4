//! Soundness against an independent oracle: for the linear built-in models, every post box the
//! data-driven growth bound gives must contain the exact interval hull of the cell's reachable
//! set, computed from the matrix exponential (not from the simulator's RK4).

use ddabs_common::grid::{Grid, GridConvention};
use ddabs_common::growth::{GrowthParams, Objective, RadiusMode};
use ddabs_common::lipschitz::fit_reverse_weibull;
use ddabs_common::lipschitz::LipschitzJob;
use ddabs_common::scenario::{bias_nominal, sample_plan, BoundForm, SampleBound};
use ddabs_common::task::SamplingParams;
use ddabs_method::work::{lipschitz_maxima, solve_pairs};
use ddabs_sim_adapters::{Dcdc, Discretisation, Linear, Power3a3m, Simulator};

/// The exact Lipschitz constant of `x' = Phi x + G w` with respect to (x, w) in the infinity
/// norm: the largest absolute row sum of `[Phi G]` (only the disturbance columns with w̄ > 0).
fn exact_lipschitz(lin: &dyn Linear, u: &[f64], w_bar: &[f64]) -> f64 {
    let (phi, _, g) = lin.affine(u);
    (0..phi.nrows())
        .map(|i| {
            (0..phi.ncols()).map(|j| phi[(i, j)].abs()).sum::<f64>()
                + (0..g.ncols())
                    .filter(|&j| w_bar[j] > 0.0)
                    .map(|j| g[(i, j)].abs())
                    .sum::<f64>()
        })
        .fold(0.0, f64::max)
}

#[allow(clippy::too_many_arguments)]
fn check_hulls(
    sim: &dyn Simulator,
    lin: &dyn Linear,
    grid: Grid,
    inputs: Vec<Vec<f64>>,
    w_bar: Vec<f64>,
    form: BoundForm,
    objective: Objective,
    tol: f64,
    use_bias: bool,
) -> (usize, usize, f64) {
    let (eps, beta) = (0.01, 0.01);
    let n = grid.dim();
    let has_dist = w_bar.iter().any(|w| *w > 0.0);
    let sp = sample_plan(
        SampleBound::Rows,
        form,
        n,
        has_dist,
        false,
        grid.len(),
        inputs.len(),
        eps,
        beta,
    )
    .unwrap();
    let growth = inputs
        .iter()
        .map(|u| {
            let l = exact_lipschitz(lin, u, &w_bar);
            let b = bias_nominal(l, eps, form, &grid.radius(), &w_bar);
            GrowthParams {
                form,
                objective,
                radius_mode: RadiusMode::Theorem,
                gamma: if use_bias { b.gamma } else { 0.0 },
                lipschitz: l,
                theta_max: vec![1e3; n],
                cell_radius: grid.radius(),
                weight_radius: grid.radius(),
                cover: None,
            }
        })
        .collect();
    let params = SamplingParams {
        seed: 42,
        grid: grid.clone(),
        inputs: inputs.clone(),
        w_bar: w_bar.clone(),
        samples: sp.samples_per_pair,
        growth,
        cover: None,
        pairwise: false,
    };
    let pairs: Vec<(u32, u32)> = (0..grid.len() as u32)
        .flat_map(|c| (0..inputs.len() as u32).map(move |u| (c, u)))
        .collect();
    let results = solve_pairs(&params, sim, &pairs).unwrap();
    let mut worst_margin = f64::INFINITY;
    let mut misses = 0;
    for res in &results {
        let u = &inputs[res.input as usize];
        let centre = grid.center_vec(res.cell as usize);
        let (ec, er) = lin.exact_hull(&centre, &grid.radius(), u, &w_bar);
        let b = &res.bound;
        for k in 0..n {
            let lo_ok = b.center[k] - b.radius[k] <= ec[k] - er[k] + tol;
            let hi_ok = b.center[k] + b.radius[k] >= ec[k] + er[k] - tol;
            if !(lo_ok && hi_ok) {
                misses += 1;
                if use_bias {
                    panic!(
                        "cell {} input {:?} coordinate {k}: post [{}, {}] misses exact hull [{}, {}]",
                        res.cell,
                        u,
                        b.center[k] - b.radius[k],
                        b.center[k] + b.radius[k],
                        ec[k] - er[k],
                        ec[k] + er[k]
                    );
                }
            }
            worst_margin = worst_margin.min(b.radius[k] - er[k]);
        }
    }
    (results.len(), misses, worst_margin)
}

/// dcdc's X = [0.65,1.65] x [4.95,5.95] with square cells of width `eta`.
fn dcdc_grid(eta: f64) -> Grid {
    Grid::new(
        GridConvention::Tile,
        &[0.65, 4.95],
        &[1.65, 5.95],
        &[eta, eta],
    )
    .unwrap()
}

/// Algorithm 2's job over dcdc's X (no disturbance) for input `u`.
fn dcdc_job(seed: u64, u: &[f64], batches: usize, pairs_per_batch: usize) -> LipschitzJob {
    LipschitzJob {
        seed,
        input_index: u[0] as u64,
        input: u.to_vec(),
        lo: vec![0.65, 4.95, 0.0, 0.0],
        hi: vec![1.65, 5.95, 0.0, 0.0],
        n: 2,
        batches,
        pairs_per_batch,
        delta: 0.01,
        coordinate: false,
    }
}

// The simulator integrates with RK4; the oracle is the exact solution. They differ by ~1e-9.
const RK4_TOL: f64 = 1e-8;

#[test]
fn dcdc_posts_contain_exact_hulls() {
    let sim = Dcdc::new(0.5, 5);
    let grid = dcdc_grid(0.05);
    for form in [BoundForm::Constant, BoundForm::Affine] {
        let (pairs, _, margin) = check_hulls(
            &sim,
            &sim,
            grid.clone(),
            vec![vec![1.0], vec![2.0]],
            vec![0.0, 0.0],
            form,
            Objective::Radius,
            RK4_TOL,
            true,
        );
        assert_eq!(pairs, 800);
        assert!(margin > -RK4_TOL, "{form:?}: margin {margin}");
    }
}

#[test]
fn dcdc_disturbed_posts_contain_exact_hulls() {
    let sim = Dcdc::new(0.5, 5);
    let grid = dcdc_grid(0.1);
    check_hulls(
        &sim,
        &sim,
        grid,
        vec![vec![1.0], vec![2.0]],
        vec![0.01, 0.0],
        BoundForm::Constant,
        Objective::Paper,
        RK4_TOL,
        true,
    );
}

#[test]
fn power_posts_contain_exact_hulls() {
    let sim = Power3a3m::new(0.4, Discretisation::Exact);
    let grid = Grid::new(
        GridConvention::Scots,
        &[-0.02, -0.05, -0.12],
        &[0.02, 0.05, 0.12],
        &[0.01, 0.02, 0.04],
    )
    .unwrap();
    // a small disturbance keeps gamma meaningful (the paper's W makes it cover X)
    for (form, w) in [
        (BoundForm::Constant, vec![0.002, 0.003]),
        (BoundForm::Affine, vec![0.0, 0.0]),
    ] {
        check_hulls(
            &sim,
            &sim,
            grid.clone(),
            vec![vec![0.0], vec![0.25], vec![0.5]],
            w,
            form,
            Objective::Radius,
            1e-12,
            true,
        );
    }
}

#[test]
fn dcdc_lipschitz_estimate_within_two_percent_of_exact() {
    let sim = Dcdc::new(0.5, 5);
    for u in [vec![1.0], vec![2.0]] {
        let exact = exact_lipschitz(&sim, &u, &[0.0, 0.0]);
        let job = dcdc_job(1, &u, 1000, 100);
        let maxima = lipschitz_maxima(&job, &sim, 0, 1000).unwrap();
        let fit = fit_reverse_weibull(&maxima);
        let rel = (fit.estimate - exact).abs() / exact;
        assert!(
            rel < 0.02,
            "input {u:?}: estimate {} vs exact {exact} ({fit:?})",
            fit.estimate
        );
        assert!(fit.estimate >= fit.max_observed);
    }
}

/// The oracle test can fail: without the bias gamma the sampled posts miss the exact hull.
#[test]
fn without_the_bias_posts_miss_the_exact_hull() {
    let sim = Dcdc::new(0.5, 5);
    let grid = dcdc_grid(0.1);
    let (_, misses, _) = check_hulls(
        &sim,
        &sim,
        grid,
        vec![vec![1.0], vec![2.0]],
        vec![0.0, 0.0],
        BoundForm::Constant,
        Objective::Radius,
        RK4_TOL,
        false,
    );
    assert!(
        misses > 0,
        "every post contained the hull even without gamma"
    );
}

/// The covering guarantee on the power system (exactly discretised, so affine): with the exact
/// coordinate-wise matrix M = |[Φ ΓE]| the covered post equals the exact interval hull, for any
/// grid, over a whole coarse grid of cells and the paper's full disturbance set.
#[test]
fn power_cover_posts_equal_exact_hulls_with_exact_m() {
    use ddabs_common::cover::{cover_radius, padding, CoverGrid};
    let sim = Power3a3m::new(0.4, Discretisation::Exact);
    let grid = Grid::new(
        GridConvention::Scots,
        &[-0.02, -0.05, -0.12],
        &[0.02, 0.05, 0.12],
        &[0.01, 0.02, 0.04],
    )
    .unwrap();
    let w_bar = [0.2, 0.3];
    for u in [[0.0], [0.25], [0.5]] {
        let (phi, _, g) = sim.affine(&u);
        let mut m = Vec::with_capacity(15);
        for k in 0..3 {
            for j in 0..3 {
                m.push(phi[(k, j)].abs());
            }
            for j in 0..2 {
                m.push(g[(k, j)].abs());
            }
        }
        for counts in [vec![1, 1, 1, 1, 1], vec![2, 3, 1, 4, 2]] {
            for cell in 0..grid.len() {
                let b = grid.cell_box(cell);
                let mut lo = b.lo.clone();
                let mut hi = b.hi.clone();
                lo.extend(w_bar.iter().map(|w| -w));
                hi.extend(w_bar.iter().copied());
                let rho: Vec<f64> = lo.iter().zip(&hi).map(|(l, h)| 0.5 * (h - l)).collect();
                let cg = CoverGrid::new(counts.clone(), &rho);
                let pts = cg.samples(&lo, &hi);
                let k = pts.len() / 5;
                let xs: Vec<f64> = pts.chunks_exact(5).flat_map(|p| p[..3].to_vec()).collect();
                let ws: Vec<f64> = pts.chunks_exact(5).flat_map(|p| p[3..].to_vec()).collect();
                let us = vec![u[0]; k];
                let mut succ = vec![0.0; 3 * k];
                sim.simulate(&xs, &us, &ws, &mut succ).unwrap();
                let centre = grid.center_vec(cell);
                let mut nominal = [0.0; 3];
                sim.simulate(&centre, &u, &[0.0, 0.0], &mut nominal)
                    .unwrap();
                let lam = cover_radius(&succ, &nominal, &padding(&m, 3, &cg.half_spacing));
                let (_, er) = sim.exact_hull(&centre, &grid.radius(), &u, &w_bar);
                for c in 0..3 {
                    assert!(
                        (lam[c] - er[c]).abs() <= 1e-12 + 1e-9 * er[c],
                        "cell {cell} u {u:?} {counts:?}: {lam:?} vs {er:?}"
                    );
                }
            }
        }
    }
}

/// The coordinate-wise Lipschitz matrix M of the covering guarantee, estimated as Algorithm 2
/// does L (batch maxima, reverse-Weibull fit per entry), against the exact |Φ| of dcdc's modes.
#[test]
fn dcdc_coordinate_lipschitz_matrix_matches_the_exact_one() {
    let sim = Dcdc::new(0.5, 5);
    for u in [vec![1.0], vec![2.0]] {
        let job = LipschitzJob {
            coordinate: true,
            ..dcdc_job(3, &u, 200, 50)
        };
        let flat = lipschitz_maxima(&job, &sim, 0, 200).unwrap();
        let maxima: Vec<&[f64]> = flat.chunks_exact(8).collect();
        let (phi, _, _) = sim.affine(&u);
        for k in 0..2 {
            for j in 0..2 {
                let col: Vec<f64> = maxima.iter().map(|m| m[k * 4 + j]).collect();
                let est = fit_reverse_weibull(&col).estimate;
                let exact = phi[(k, j)].abs();
                assert!(
                    (est - exact).abs() <= 1e-5, // the simulator is RK4, the oracle exact
                    "input {u:?} M[{k}][{j}]: estimate {est} vs exact {exact}"
                );
            }
            // zero-width disturbance columns stay zero
            assert_eq!(maxima[0][k * 4 + 2], 0.0);
        }
    }
}

/// The sampling parameters `ddabs plan` gives a configuration (the covering guarantee's grid and
/// M chosen or estimated exactly as a run does).
fn planned(text: &str) -> (std::sync::Arc<dyn Simulator>, SamplingParams) {
    let r = ddabs_common::config::Resolved::parse(text).unwrap();
    let prep = ddabs_coordinator::pipeline::run::plan_in_process(&r, r.config.seed, None).unwrap();
    (prep.model.expect("a built-in model").sim, prep.params)
}

/// All pairs of a run.
fn all_pairs(params: &SamplingParams) -> Vec<(u32, u32)> {
    let n_u = params.inputs.len() as u32;
    (0..params.grid.len() as u32)
        .flat_map(|c| (0..n_u).map(move |u| (c, u)))
        .collect()
}

/// Every post of `params` contains the exact interval hull of its cell's reachable set; returns
/// the largest excess of a post radius over the hull radius, relative to the hull radius.
fn cover_posts_contain_hulls(
    sim: &dyn Simulator,
    lin: &dyn Linear,
    params: &SamplingParams,
    tol: f64,
) -> f64 {
    let grid = &params.grid;
    let n = grid.dim();
    let mut worst = 0.0f64;
    for res in solve_pairs(params, sim, &all_pairs(params)).unwrap() {
        let u = &params.inputs[res.input as usize];
        let centre = grid.center_vec(res.cell as usize);
        let (ec, er) = lin.exact_hull(&centre, &grid.radius(), u, &params.w_bar);
        let b = &res.bound;
        assert!(b.m_refuted.is_none(), "M refuted: {:?}", b.m_refuted);
        for k in 0..n {
            let (lo, hi) = (b.center[k] - b.radius[k], b.center[k] + b.radius[k]);
            assert!(
                lo <= ec[k] - er[k] + tol && hi >= ec[k] + er[k] - tol,
                "cell {} input {u:?} coordinate {k}: post [{lo}, {hi}] misses exact hull [{}, {}]",
                res.cell,
                ec[k] - er[k],
                ec[k] + er[k]
            );
            worst = worst.max((b.radius[k] - er[k]) / er[k].max(1e-300));
        }
    }
    worst
}

/// A dcdc configuration: X of the core example with square cells of width `eta`, inputs
/// {1, 2}, reach-and-stay, and the sections `extra` (growth, cover, refinement, ...).
fn dcdc_config(seed: u64, eta: f64, extra: &str) -> String {
    format!(
        r#"
seed = {seed}
[system]
simulator = "dcdc"
[state]
lb = [0.65, 4.95]
ub = [1.65, 5.95]
eta = [{eta}, {eta}]
[input]
lb = [1]
ub = [2]
eta = [1]
{extra}
[spec]
kind = "reach-and-stay"
target = [{{ lo = [1.1, 5.4], hi = [1.6, 5.9] }}]
"#
    )
}

const DCDC_COVER: &str =
    "[growth]\nguarantee = \"cover\"\n[cover]\nbatches = 100\npairs_per_batch = 50\n";

/// The covering guarantee end to end on dcdc (plan: M estimated, grid chosen; worker: grid
/// samples, padded bound), with and without a disturbance and in both bound forms: every post
/// contains the exact hull (matrix exponential), and, the system being linear, is no wider than
/// it by more than the estimate's error.
#[test]
fn dcdc_cover_posts_contain_exact_hulls() {
    let sim = Dcdc::new(0.5, 5);
    for extra in [
        "",
        "bound_form = \"affine\"\n",
        "[disturbance]\nbound = [0.01, 0.0]\n",
    ] {
        let sections = if extra.starts_with('[') {
            format!("{DCDC_COVER}{extra}")
        } else {
            DCDC_COVER.replace(
                "guarantee = \"cover\"\n",
                &format!("guarantee = \"cover\"\n{extra}"),
            )
        };
        let text = dcdc_config(5, 0.1, &sections);
        let (_, params) = planned(&text);
        assert!(params.cover.is_some());
        let worst = cover_posts_contain_hulls(&sim, &sim, &params, RK4_TOL);
        assert!(
            worst < 1e-3,
            "{extra:?}: posts wider than the hull by {worst}"
        );
    }
}

/// The covering guarantee end to end on the power system (exact discretisation, the paper's full
/// W): posts contain and, M being estimated from exactly constant slopes, equal the exact hulls.
#[test]
fn power_cover_pipeline_posts_equal_exact_hulls() {
    let text = r#"
seed = 2
[system]
simulator = "power3a3m"
options = { discretisation = "exact" }
[state]
lb = [-0.02, -0.05, -0.12]
ub = [0.02, 0.05, 0.12]
eta = [0.01, 0.02, 0.04]
grid = "scots"
[input]
lb = [0]
ub = [0.5]
eta = [0.25]
[disturbance]
bound = [0.2, 0.3]
[growth]
guarantee = "cover"
[cover]
batches = 60
pairs_per_batch = 20
[spec]
kind = "reach-avoid"
target = [{ h = [[1.0, 0.0, 0.0]], rhs = [0.008] }]
"#;
    let (_, params) = planned(text);
    let g = params.cover.as_ref().unwrap();
    assert_eq!(
        g.points(),
        1,
        "an affine system gets one grid point: more buy nothing ({:?})",
        g.counts
    );
    let sim = Power3a3m::new(0.4, Discretisation::Exact);
    let worst = cover_posts_contain_hulls(&sim, &sim, &params, 1e-12);
    assert!(worst < 1e-6, "posts wider than the exact hull by {worst}");
}

/// On the nonlinear vehicle: every successor of a dense set of test points per cell (a 6×6×6
/// lattice plus random points, disturbances at the corners of W too) lies in its post.
#[test]
fn vehicle_cover_posts_contain_dense_successors() {
    use ddabs_common::rng::{key, point_in_box, Stream};
    let text = r#"
seed = 4
[system]
simulator = "vehicle"
[state]
lb = [0.0, 0.0, -3.5]
ub = [10.0, 10.0, 3.5]
eta = [0.2, 0.2, 0.2]
[input]
lb = [-1, -1]
ub = [1, 1]
eta = [1, 1]
[disturbance]
bound = [0.01, 0.0, 0.0]
[growth]
guarantee = "cover"
[cover]
pad_ratio = 0.3
batches = 60
pairs_per_batch = 50
[spec]
kind = "reach-avoid"
target = [{ lo = [9.0, 0.0, -3.5], hi = [9.6, 0.6, 3.5] }]
"#;
    let (sim, params) = planned(text);
    let sim = sim.as_ref();
    let g = params.cover.as_ref().unwrap();
    assert!(
        g.points() > 1,
        "a nonlinear system needs a grid: {:?}",
        g.counts
    );
    let grid = &params.grid;
    let n_u = params.inputs.len();
    // cells spread over the map, every input
    let cells: Vec<u32> = (0..40).map(|i| (i * 7919 % grid.len()) as u32).collect();
    let pairs: Vec<(u32, u32)> = cells
        .iter()
        .flat_map(|&c| (0..n_u as u32).map(move |u| (c, u)))
        .collect();
    // control: the same posts without the padding must miss some successor, or the test could
    // not fail
    let mut bare = params.clone();
    for gp in &mut bare.growth {
        if let Some(t) = &mut gp.cover {
            t.padding.iter_mut().for_each(|p| *p = 0.0);
        }
    }
    let results = solve_pairs(&params, sim, &pairs).unwrap();
    let bare_results = solve_pairs(&bare, sim, &pairs).unwrap();
    let mut checked = 0usize;
    let mut bare_misses = 0usize;
    for (res, bare_res) in results.iter().zip(&bare_results) {
        let b = &res.bound;
        assert!(b.m_refuted.is_none(), "M refuted: {:?}", b.m_refuted);
        let cb = grid.cell_box(res.cell as usize);
        let u = &params.inputs[res.input as usize];
        let (mut xs, mut ws) = (Vec::new(), Vec::new());
        let steps = 6;
        for a in 0..steps {
            for bb in 0..steps {
                for c in 0..steps {
                    let idx = [a, bb, c];
                    for j in 0..3 {
                        let t = idx[j] as f64 / (steps - 1) as f64;
                        xs.push(cb.lo[j] + t * (cb.hi[j] - cb.lo[j]));
                    }
                    let sgn = if (a + bb + c) % 2 == 0 { 1.0 } else { -1.0 };
                    ws.extend([sgn * params.w_bar[0], 0.0, 0.0]);
                }
            }
        }
        let mut lo = cb.lo.clone();
        let mut hi = cb.hi.clone();
        lo.extend(params.w_bar.iter().map(|w| -w));
        hi.extend(params.w_bar.iter().copied());
        let mut p = vec![0.0; 6];
        for i in 0..200 {
            point_in_box(
                key(99, Stream::Validation, res.cell as u64, res.input as u64, i),
                &lo,
                &hi,
                &mut p,
            );
            xs.extend_from_slice(&p[..3]);
            ws.extend_from_slice(&p[3..]);
        }
        let k = xs.len() / 3;
        let us: Vec<f64> = (0..k).flat_map(|_| u.iter().copied()).collect();
        let mut succ = vec![0.0; xs.len()];
        sim.simulate(&xs, &us, &ws, &mut succ).unwrap();
        for (i, s) in succ.chunks_exact(3).enumerate() {
            let bb = &bare_res.bound;
            if (0..3).any(|j| (s[j] - bb.center[j]).abs() > bb.radius[j]) {
                bare_misses += 1;
            }
            for j in 0..3 {
                assert!(
                    (s[j] - b.center[j]).abs() <= b.radius[j] * (1.0 + 1e-12),
                    "cell {} input {u:?}: successor {s:?} of test point {i} leaves the post {:?} ± {:?}",
                    res.cell,
                    b.center,
                    b.radius
                );
            }
            checked += 1;
        }
    }
    assert!(checked > 100_000, "{checked}");
    assert!(
        bare_misses > 0,
        "without the padding no successor left its post"
    );
    eprintln!(
        "grid {:?}: {checked} successors inside their posts; {bare_misses} outside without the padding",
        g.counts
    );
}

/// For an affine map with exact M the covered post equals the exact hull whatever the grid,
/// through the whole bound (LP rows with shrunk spreads and padding, both bound forms).
#[test]
fn cover_bound_with_exact_m_equals_the_exact_hull_for_any_grid() {
    use ddabs_common::cover::{padding, CoverGrid};
    use ddabs_common::growth::CoverTerms;
    let sim = Dcdc::new(0.5, 5);
    let grid = dcdc_grid(0.1);
    let w_bar = vec![0.0, 0.0];
    for form in [BoundForm::Constant, BoundForm::Affine] {
        for counts in [vec![1, 1, 1, 1], vec![2, 1, 1, 1], vec![3, 4, 1, 1]] {
            let rho: Vec<f64> = grid.radius().into_iter().chain([0.0, 0.0]).collect();
            let cg = CoverGrid::new(counts.clone(), &rho);
            let inputs = vec![vec![1.0], vec![2.0]];
            let growth = inputs
                .iter()
                .map(|u| {
                    let (phi, _, gm) = sim.affine(u);
                    let mut m = Vec::new();
                    for k in 0..2 {
                        for j in 0..2 {
                            m.push(phi[(k, j)].abs() * (1.0 + 1e-9));
                        }
                        for j in 0..2 {
                            m.push(gm[(k, j)].abs());
                        }
                    }
                    GrowthParams {
                        form,
                        objective: Objective::Radius,
                        radius_mode: RadiusMode::Theorem,
                        gamma: 0.0,
                        lipschitz: 2.0,
                        theta_max: vec![10.0; 2],
                        cell_radius: grid.radius(),
                        weight_radius: grid.radius(),
                        cover: Some(CoverTerms {
                            shrink: cg.half_spacing[..2].to_vec(),
                            padding: padding(&m, 2, &cg.half_spacing),
                            m,
                        }),
                    }
                })
                .collect();
            let params = SamplingParams {
                seed: 1,
                grid: grid.clone(),
                inputs,
                w_bar: w_bar.clone(),
                samples: cg.points(),
                growth,
                cover: Some(cg),
                pairwise: false,
            };
            let worst = cover_posts_contain_hulls(&sim, &sim, &params, RK4_TOL);
            assert!(
                worst < 1e-6,
                "{form:?} {counts:?}: wider than the hull by {worst}"
            );
        }
    }
}

/// A whole refinement run in-process; returns the finest level's grid, statuses and bounds.
fn refined_run(text: &str) -> ddabs_coordinator::pipeline::report::RunOutput {
    refined_run_with(text, false)
}

/// `force`: run every level even when the starting level shows that none can win.
fn refined_run_with(text: &str, force: bool) -> ddabs_coordinator::pipeline::report::RunOutput {
    let r = ddabs_common::config::Resolved::parse(text).unwrap();
    let opts = ddabs_coordinator::pipeline::run::RunOptions {
        force,
        ..Default::default()
    };
    ddabs_coordinator::pipeline::run::run(&r, &opts).unwrap()
}

/// Every valid post of the last level of a refinement run contains the exact hull.
fn refined_posts_contain_hulls(
    out: &ddabs_coordinator::pipeline::report::RunOutput,
    lin: &dyn Linear,
) -> usize {
    let grid = &out.grid;
    let n = grid.dim();
    let n_u = out.plan.n_u;
    let mut checked = 0;
    for c in 0..grid.len() {
        for u in 0..n_u {
            let p = c * n_u + u;
            if !out.abstraction.valid(p) {
                continue;
            }
            let centre = grid.center_vec(c);
            let (ec, er) = lin.exact_hull(
                &centre,
                &grid.radius(),
                &out.plan.inputs[u],
                &out.plan.w_bar,
            );
            for k in 0..n {
                let (cc, rr) = (
                    out.bounds.in_memory().unwrap().center[p * n + k],
                    out.bounds.in_memory().unwrap().radius[p * n + k],
                );
                assert!(
                    cc - rr <= ec[k] - er[k] + RK4_TOL && cc + rr >= ec[k] + er[k] - RK4_TOL,
                    "level grid {:?}, cell {c}, input {u}, coordinate {k}: post [{}, {}] misses the exact hull [{}, {}]",
                    grid.eta,
                    cc - rr,
                    cc + rr,
                    ec[k] - er[k],
                    ec[k] + er[k]
                );
            }
            checked += 1;
        }
    }
    checked
}

const DCDC_REFINE: &str =
    "[growth]\nbound_form = \"affine\"\n[lipschitz]\nbatches = 100\n[refinement]\nmax_levels = 3\n";

/// Refinement with the paper's pairwise bound (2N samples per coarse pair, θ reused with finer
/// radii around each fine cell's own nominal successor): the finest level's posts contain the
/// exact hulls of their cells.
#[test]
fn refinement_reusing_the_pairwise_bound_contains_exact_hulls() {
    // the plan's floor of the affine pairwise posts (from the seed's points) is wider than the
    // target (0.5): nothing is sampled
    let text = dcdc_config(3, 0.2, DCDC_REFINE);
    let first = refined_run(&text);
    assert!(!first.plan.verdict.possible);
    assert_eq!(
        first.summary.simulations_done,
        first.plan.lipschitz_simulations
    );
    // forced through every level: the verdict holds (reach-and-stay: not even the target's cells
    // can stay), every post is at least the floor, and the posts contain the exact hulls
    let out = refined_run_with(&text, true);
    let levels = out.summary.levels.as_ref().unwrap();
    assert_eq!(levels.len(), 3, "no initial state: every level runs");
    assert!(levels.iter().all(|l| l.winning_cells == 0), "{levels:?}");
    let n = out.grid.dim();
    let mut above = 0;
    for p in 0..out.grid.len() * out.plan.n_u {
        if !out.abstraction.valid(p) {
            continue;
        }
        let floor = &out.plan.diagnostics[p % out.plan.n_u].min_post_radius_per_coordinate;
        for k in 0..n {
            assert!(
                out.bounds.in_memory().unwrap().radius[p * n + k] >= floor[k],
                "pair {p}, coordinate {k}: post radius {} below the plan's floor {}",
                out.bounds.in_memory().unwrap().radius[p * n + k],
                floor[k]
            );
        }
        above += 1;
    }
    assert!(above > 0);
    assert_eq!(out.grid.n, vec![20, 20]);
    assert!(levels[2].pairs_reused == 800 && levels[2].pairs_solved == 0);
    let checked = refined_posts_contain_hulls(&out, &Dcdc::new(0.5, 5));
    assert!(checked > 0, "no valid pair to check");
}

/// Refinement under the covering guarantee (re-solved where not yet winning, parent posts kept
/// inside the winning domain): the finest level's posts contain the exact hulls.
#[test]
fn refinement_under_the_covering_guarantee_contains_exact_hulls() {
    let sections = DCDC_REFINE
        .replace("bound_form = \"affine\"", "guarantee = \"cover\"")
        .replace("max_levels = 3", "max_levels = 7");
    let text = dcdc_config(3, 0.2, &sections);
    let out = refined_run(&text);
    let levels = out.summary.levels.as_ref().unwrap();
    assert_eq!(levels.len(), 7);
    assert!(
        levels[6].winning_cells >= levels[5].winning_cells * 4,
        "{levels:?}"
    );
    // cells winning at a level keep their parent's post at the next one
    let kept: u64 = levels[1..].iter().map(|l| l.pairs_reused).sum();
    assert!(kept > 0, "{levels:?}");
    let checked = refined_posts_contain_hulls(&out, &Dcdc::new(0.5, 5));
    assert!(checked > 1000, "{checked}");
}

/// Every example's target and safe cells are those of the exact comparison, on every
/// refinement level: none has a face within the grid's face tolerance of a grid line from
/// outside, so the tolerance (docs/method.md, "Sets on the grid") changes no example's results
/// — but statespace-fmu.toml, whose target is on grid lines on purpose and gets the cells a
/// person expects.
#[test]
fn the_face_tolerance_changes_no_example() {
    use ddabs_common::sets::Region;
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
    let mut checked = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        if path.extension().is_none_or(|x| x != "toml") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let r = ddabs_common::config::Resolved::parse(&text)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let levels = r.config.refinement.as_ref().map_or(1, |f| f.max_levels);
        let mut grid = r.state_grid.clone();
        for level in 0..levels {
            let exact = |set: &Region| -> Vec<bool> {
                (0..grid.len())
                    .map(|c| set.contains_box(&grid.cell_box(c)))
                    .collect()
            };
            // the goal (target or safe set) and the recurrence targets: the sets classified
            // by lying inside a cell
            let mut sets: Vec<&Region> = r.spec.goal().map(|g| g.set).into_iter().collect();
            if let ddabs_common::config::Spec::Recurrence(rc) = &r.spec {
                sets.extend(&rc.targets);
            }
            for set in sets {
                if path.ends_with("statespace-fmu.toml") && !set.is_empty() {
                    // its target [-0.3, 0.3]² lies on grid lines on purpose (from -2, eta 0.05,
                    // with faces a few ulps off): the tolerance gives it its 12 × 12 cells, the
                    // exact comparison fewer
                    let count = |v: Vec<bool>| v.into_iter().filter(|&b| b).count();
                    assert_eq!(count(set.cells_inside(&grid)), 144);
                    assert!(count(exact(set)) < 144);
                    continue;
                }
                assert!(
                    set.cells_inside(&grid) == exact(set),
                    "{} level {level}: the tolerance changed a set's cells",
                    path.display()
                );
            }
            if level + 1 < levels {
                grid = grid.refined().unwrap();
            }
        }
        checked += 1;
    }
    assert!(checked >= 30, "{checked} examples");
}

/// Van der Pol under the covering guarantee: the neighbour check refutes the estimated M (a
/// slope 1.0707603 above M = 1.0707077 in x_0 with respect to x_0, cell 116 on this grid), which
/// used to stop the run. Now M is raised with the estimate's margin and every pair of the input
/// padded again: the run finishes, says so, and every valid post contains the successors of a
/// dense grid of points of its cell (the oracle: the simulator itself, 11 × 11 points per cell,
/// its faces included).
#[test]
fn an_estimated_m_refuted_by_the_data_is_raised_and_the_posts_hold() {
    let text = r#"
seed = 1
[system]
simulator = "vanderpol"
[state]
lb = [-3.0, -4.0]
ub = [3.0, 4.0]
eta = [0.05, 0.05]
[growth]
guarantee = "cover"
[cover]
batches = 100
pairs_per_batch = 100
[spec]
kind = "safety"
safe = [{ lo = [-3.0, -4.0], hi = [3.0, 4.0] }]
"#;
    let r = ddabs_common::config::Resolved::parse(text).unwrap();
    let out = ddabs_coordinator::pipeline::run::run(&r, &Default::default()).unwrap();
    let warned: Vec<&String> = out
        .plan
        .warnings
        .iter()
        .filter(|w| w.contains("M was raised"))
        .collect();
    // two rounds: the first raises the entries the refutations reported (M[0][0], M[1][1]); a
    // refuted pair reports its worst entry only, and re-solved, four pairs refute M[0][1]
    assert_eq!(warned.len(), 2, "{:?}", out.plan.warnings);
    assert!(warned[1].contains("as raised before") && warned[1].contains("M[0][1]"));
    let cover = out.plan.cover.as_ref().unwrap();
    // raised above what the estimation alone gave
    assert!(cover.m[0][0][0] > 1.0707603172016584, "{:?}", cover.m);
    let sim = ddabs_sim_adapters::builtin("vanderpol", None, &Default::default())
        .unwrap()
        .sim;
    let grid = &out.grid;
    let (n, k_pts) = (2, 11);
    let mut checked = 0;
    for c in 0..grid.len() {
        if !out.abstraction.valid(c) {
            continue;
        }
        let b = grid.cell_box(c);
        let mut xs = Vec::with_capacity(k_pts * k_pts * n);
        for i in 0..k_pts {
            for j in 0..k_pts {
                let t = |q: usize, d: usize| {
                    b.lo[d] + (b.hi[d] - b.lo[d]) * q as f64 / (k_pts - 1) as f64
                };
                xs.extend([t(i, 0), t(j, 1)]);
            }
        }
        let k = xs.len() / n;
        let mut succ = vec![0.0; xs.len()];
        sim.simulate(&xs, &[], &[], &mut succ).unwrap();
        for i in 0..k {
            for d in 0..n {
                let (cc, rr) = (
                    out.bounds.in_memory().unwrap().center[c * n + d],
                    out.bounds.in_memory().unwrap().radius[c * n + d],
                );
                let v = succ[i * n + d];
                assert!(
                    v >= cc - rr - 1e-12 && v <= cc + rr + 1e-12,
                    "cell {c}: successor {v} of {:?} outside the post [{}, {}]",
                    &xs[i * n..(i + 1) * n],
                    cc - rr,
                    cc + rr
                );
            }
        }
        checked += 1;
    }
    assert!(checked > 15_000, "{checked} valid pairs checked");
}

/// The rooms' quick example, as the repository has it.
fn rooms_quick() -> String {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/rooms-cover-quick.toml"
    );
    std::fs::read_to_string(path).unwrap()
}

/// Four rooms under the covering guarantee (an affine map, one grid point a pair): every post
/// contains the exact hull of its cell's reachable set, from the matrix exponential.
#[test]
fn rooms_cover_posts_contain_exact_hulls() {
    let (_, params) = planned(&rooms_quick());
    let sim = ddabs_sim_adapters::Rooms::new(0.25, 10);
    // the simulator integrates with RK4 (10 steps), the hull with the matrix exponential: they
    // differ by about 1e-8
    cover_posts_contain_hulls(&sim, &sim, &params, 1e-6);
}

/// The quick rooms example's controller, in closed loop with the exact discretisation (the matrix
/// exponential, not the simulator's RK4), from the centre of every winning cell and from the
/// initial state: 200 steps, the first allowed input of the cell the state is in each time, and
/// every state stays in the comfort band and in winning cells. The same loop with every heater
/// off leaves the band: the check can fail.
#[test]
fn a_rooms_controller_keeps_the_exact_closed_loop_in_the_band() {
    use nalgebra::DVector;
    let text = rooms_quick();
    let r = ddabs_common::config::Resolved::parse(&text).unwrap();
    let out = ddabs_coordinator::pipeline::run::run(&r, &Default::default()).unwrap();
    let (grid, game) = (&out.grid, &out.game);
    let inputs: Vec<Vec<f64>> = (0..r.input_grid.len())
        .map(|u| r.input_grid.center_vec(u))
        .collect();
    let m = ddabs_sim_adapters::Rooms::new(0.25, 10);
    let step = |x: &DVector<f64>, u: &[f64]| {
        let (phi, c, _) = m.affine(u);
        &phi * x + c
    };
    let in_band = |x: &DVector<f64>| x.iter().all(|&v| (19.0..=21.0).contains(&v));
    let mut starts: Vec<Vec<f64>> = (0..grid.len())
        .filter(|&c| game.winning[c])
        .map(|c| grid.center_vec(c))
        .collect();
    assert_eq!(
        starts.len(),
        256,
        "every cell of the band wins on this grid"
    );
    starts.push(vec![20.0; 4]);
    for x0 in &starts {
        let mut x = DVector::from_column_slice(x0);
        for k in 0..200 {
            let c = grid.cell_of(x.as_slice()).expect("inside the grid");
            assert!(
                game.winning[c],
                "from {x0:?}, step {k}: {x} is in a losing cell"
            );
            let u = game.controller.inputs(0, c)[0];
            x = step(&x, &inputs[u]);
            assert!(in_band(&x), "from {x0:?}, step {k}: {x} left the band");
        }
    }
    let mut x = DVector::from_column_slice(&[20.0; 4]);
    let left = (0..200).any(|_| {
        x = step(&x, &[0.0; 4]);
        !in_band(&x)
    });
    assert!(left, "with the heaters off the rooms cool out of the band");
}
