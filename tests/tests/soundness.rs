//! Soundness against an independent oracle: for the linear built-in models, every post box the
//! data-driven growth bound gives must contain the exact interval hull of the cell's reachable
//! set, computed from the matrix exponential (not from the simulator's RK4).

use ddabs_common::grid::{Grid, GridConvention};
use ddabs_common::growth::{GrowthParams, Objective, RadiusMode};
use ddabs_common::lipschitz::fit_reverse_weibull;
use ddabs_common::scenario::{bias_nominal, sample_plan, BoundForm, SampleBound};
use ddabs_common::task::SamplingParams;
use ddabs_sim_adapters::{Dcdc, Discretisation, Linear, Power3a3m, Simulator};
use ddabs_worker::{lipschitz_maxima, solve_pairs, LipschitzJob};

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
    use ddabs_worker::coordinate_slope_maxima;
    let sim = Dcdc::new(0.5, 5);
    for u in [vec![1.0], vec![2.0]] {
        let job = dcdc_job(3, &u, 200, 50);
        let maxima = coordinate_slope_maxima(&job, &sim, 0, 200).unwrap();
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
