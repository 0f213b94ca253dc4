//! Scenario-theory quantities: the sample count `N(eps, beta, q)`, its split of `beta` over the
//! programs of a run (`sample_bound` modes), and the bias `gamma = L_d h^-1(eps)`.

use serde::{Deserialize, Serialize};

/// Log of `sum_{i<q} C(N,i) eps^i (1-eps)^(N-i)`, the probability that the scenario solution
/// violates more than `eps` (Campi & Garatti), computed in log space.
pub fn log_tail(n: u64, eps: f64, q: u32) -> f64 {
    let ln_e = eps.ln();
    let ln_1e = (-eps).ln_1p();
    // a streaming log-sum-exp: no allocation whatever q is
    let (mut mx, mut sum) = (f64::NEG_INFINITY, 0.0f64);
    let mut ln_c = 0.0f64; // ln C(n, 0)
    for i in 0..(q as u64).min(n + 1) {
        if i > 0 {
            ln_c += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        let t = ln_c + i as f64 * ln_e + (n - i) as f64 * ln_1e;
        if t > mx {
            sum = sum * (mx - t).exp() + 1.0;
            mx = t;
        } else {
            sum += (t - mx).exp();
        }
    }
    mx + sum.ln()
}

/// The most decision variables a scenario program may have here: the joint affine bound of an
/// n-dimensional system has n² + n, so this allows n up to about 1,000.
pub const MAX_Q: u32 = 1_000_000;

/// Errors in scenario parameters.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ScenarioError {
    /// eps or beta outside (0, 1).
    #[error("{name} must lie strictly between 0 and 1, got {value}")]
    Range {
        /// parameter name
        name: &'static str,
        /// its value
        value: f64,
    },
    /// q = 0.
    #[error("the number of decision variables q must be at least 1")]
    ZeroQ,
    /// N beyond any practical size.
    #[error("the sample count exceeds 2^53")]
    TooLarge,
    /// More decision variables than [`MAX_Q`].
    #[error(
        "q = {0} decision variables is more than the {MAX_Q} a scenario program may have here"
    )]
    QTooLarge(u32),
}

/// `N(eps, beta, q) = min{N : sum_{i<q} C(N,i) eps^i (1-eps)^(N-i) <= beta}`.
pub fn sample_count(eps: f64, beta: f64, q: u32) -> Result<u64, ScenarioError> {
    if !(eps > 0.0 && eps < 1.0) {
        return Err(ScenarioError::Range {
            name: "epsilon",
            value: eps,
        });
    }
    if !(beta > 0.0 && beta < 1.0) {
        return Err(ScenarioError::Range {
            name: "beta",
            value: beta,
        });
    }
    if q == 0 {
        return Err(ScenarioError::ZeroQ);
    }
    if q > MAX_Q {
        return Err(ScenarioError::QTooLarge(q));
    }
    let lb = beta.ln();
    let ok = |n: u64| log_tail(n, eps, q) <= lb;
    // the tail is non-increasing in N for N >= q-1; find an upper bracket by doubling
    let mut hi = (q as u64).max(1);
    while !ok(hi) {
        hi *= 2;
        if hi > (1u64 << 53) {
            return Err(ScenarioError::TooLarge);
        }
    }
    let mut lo = (q as u64).saturating_sub(1); // tail(q-1) = 1 > beta
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if ok(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Ok(hi)
}

/// Which form the growth bound takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum BoundForm {
    /// kappa = theta_2 alone: one decision variable per row, L_d = L (ours, the default).
    #[default]
    Constant,
    /// kappa = theta_1 r + theta_2 (the paper's): n+1 variables per row, L_d = 2L.
    Affine,
}

/// How the confidence is split and how many decision variables a program counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SampleBound {
    /// One scenario program per row: q = n+1 (affine) or 1 (constant), beta/(n n_x n_u).
    #[default]
    Rows,
    /// Theorem 1 literally: q = n^2+n (affine) or n (constant), beta/(n_x n_u).
    Joint,
    /// The counts of the authors' code: q = sample-space dimension (n, or 2n with a disturbance,
    /// doubled for the pairwise bound), beta/(n_x n_u). Not covered by the theorem.
    PaperCode,
}

/// The sample count plan for one run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplePlan {
    /// Decision variables per scenario program.
    pub q: u32,
    /// Confidence parameter of each program.
    pub beta_program: f64,
    /// Samples per (cell, input) pair (per program; pairs for the pairwise bound).
    pub samples_per_pair: u64,
}

/// Computes q, the per-program beta and N for a run.
///
/// `n` state dimension, `has_disturbance` whether some w̄_j > 0, `pairwise` the §5 bound.
#[allow(clippy::too_many_arguments)]
pub fn sample_plan(
    mode: SampleBound,
    form: BoundForm,
    n: usize,
    has_disturbance: bool,
    pairwise: bool,
    n_x: usize,
    n_u: usize,
    eps: f64,
    beta: f64,
) -> Result<SamplePlan, ScenarioError> {
    let pairs = (n_x as f64) * (n_u as f64);
    let (q, beta_program) = match mode {
        SampleBound::Rows => {
            let q = match form {
                BoundForm::Constant => 1,
                BoundForm::Affine => n as u32 + 1,
            };
            (q, beta / (n as f64 * pairs))
        }
        SampleBound::Joint => {
            let q = match form {
                BoundForm::Constant => n as u32,
                BoundForm::Affine => (n * n + n) as u32,
            };
            (q, beta / pairs)
        }
        SampleBound::PaperCode => {
            let mut q = if has_disturbance { 2 * n } else { n } as u32;
            if pairwise {
                q *= 2;
            }
            (q, beta / pairs)
        }
    };
    let samples_per_pair = sample_count(eps, beta_program, q)?;
    Ok(SamplePlan {
        q,
        beta_program,
        samples_per_pair,
    })
}

/// `h(delta) = prod_j min(delta, 2 rho_j) / (2 rho_j)` over the dimensions with `rho_j > 0`:
/// a lower bound on the uniform probability of an infinity-norm delta-ball about any point of a
/// box with half-widths rho (attained at a corner).
pub fn h(delta: f64, rho: &[f64]) -> f64 {
    rho.iter()
        .filter(|&&r| r > 0.0)
        .map(|&r| (delta.min(2.0 * r) / (2.0 * r)).max(0.0))
        .product()
}

/// How `h^-1` was obtained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InverseKind {
    /// The paper's closed form `2 (eps prod rho)^(1/D)` holds (the ball fits every side).
    ClosedForm,
    /// The ball is wider than some side: the piecewise inverse of the general h.
    Piecewise,
    /// eps >= 1 or no dimension of positive width.
    Degenerate,
}

/// The paper's closed form `2 (eps prod rho)^(1/D)`, valid only while it is `<= 2 min rho`.
pub fn h_inv_closed_form(eps: f64, rho: &[f64]) -> f64 {
    let pos: Vec<f64> = rho.iter().cloned().filter(|&r| r > 0.0).collect();
    if pos.is_empty() {
        return 0.0;
    }
    let d = pos.len() as f64;
    let log_prod: f64 = pos.iter().map(|r| r.ln()).sum();
    2.0 * ((eps.ln() + log_prod) / d).exp()
}

/// The exact inverse of [`h`]: the smallest delta with `h(delta) >= eps`.
///
/// On the piece where the sides `2 rho_j <= delta` contribute 1, `h = delta^m / prod_{big} 2 rho_j`
/// with `m` the number of wider sides, so each piece inverts in closed form.
pub fn h_inv(eps: f64, rho: &[f64]) -> (f64, InverseKind) {
    let mut sides: Vec<f64> = rho.iter().filter(|&&r| r > 0.0).map(|&r| 2.0 * r).collect();
    if sides.is_empty() {
        return (0.0, InverseKind::Degenerate);
    }
    sides.sort_by(|a, b| a.partial_cmp(b).unwrap());
    if eps >= 1.0 {
        return (*sides.last().unwrap(), InverseKind::Degenerate);
    }
    let d = sides.len();
    // piece p: delta in [sides[p-1], sides[p]] (sides[-1] = 0); sides p.. are wider than delta
    for p in 0..d {
        let m = (d - p) as f64;
        let log_prod: f64 = sides[p..].iter().map(|s| s.ln()).sum();
        let delta = ((eps.ln() + log_prod) / m).exp();
        let lo = if p == 0 { 0.0 } else { sides[p - 1] };
        if delta >= lo && delta <= sides[p] {
            let kind = if p == 0 {
                InverseKind::ClosedForm
            } else {
                InverseKind::Piecewise
            };
            return (delta, kind);
        }
    }
    (*sides.last().unwrap(), InverseKind::Degenerate)
}

/// A bias with how it was obtained.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bias {
    /// gamma = L_d * h^-1(eps).
    pub gamma: f64,
    /// L_d, the Lipschitz constant of the constraint function g.
    pub l_d: f64,
    /// h^-1(eps).
    pub h_inv: f64,
    /// Whether the closed form held.
    pub kind: InverseKind,
    /// What the paper's closed form would give (equal to `gamma` when it holds).
    pub gamma_closed_form: f64,
    /// Dimension D of the sample space (positive-width dimensions).
    pub sample_dim: usize,
}

/// The half-widths of the sample space `cell x W` (cell radii then w̄), for the nominal bound.
pub fn sample_space(cell_radius: &[f64], w_bar: &[f64]) -> Vec<f64> {
    cell_radius.iter().chain(w_bar).cloned().collect()
}

/// gamma for the nominal growth bound (§4): `L_d = 2L` (affine) or `L` (constant), D = cell x W.
pub fn bias_nominal(l: f64, eps: f64, form: BoundForm, cell_radius: &[f64], w_bar: &[f64]) -> Bias {
    let l_d = match form {
        BoundForm::Affine => 2.0 * l,
        BoundForm::Constant => l,
    };
    bias_with(l_d, eps, &sample_space(cell_radius, w_bar))
}

/// gamma for the pairwise growth bound (§5): two independent draws, so D is doubled;
/// `L_d = 4L` (affine) or `2L` (constant).
pub fn bias_pairwise(
    l: f64,
    eps: f64,
    form: BoundForm,
    cell_radius: &[f64],
    w_bar: &[f64],
) -> Bias {
    let l_d = match form {
        BoundForm::Affine => 4.0 * l,
        BoundForm::Constant => 2.0 * l,
    };
    let one = sample_space(cell_radius, w_bar);
    let two: Vec<f64> = one.iter().chain(&one).cloned().collect();
    bias_with(l_d, eps, &two)
}

fn bias_with(l_d: f64, eps: f64, rho: &[f64]) -> Bias {
    let (hi, kind) = h_inv(eps, rho);
    Bias {
        gamma: l_d * hi,
        l_d,
        h_inv: hi,
        kind,
        gamma_closed_form: l_d * h_inv_closed_form(eps, rho),
        sample_dim: rho.iter().filter(|&&r| r > 0.0).count(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct binomial sum with exact-ish products (independent of the log-space code).
    fn direct_tail(n: u64, eps: f64, q: u32) -> f64 {
        let mut s = 0.0;
        for i in 0..q as u64 {
            let mut c = 1.0f64;
            for j in 0..i {
                c *= (n - j) as f64 / (j + 1) as f64;
            }
            s += c * eps.powi(i as i32) * (1.0 - eps).powi((n - i) as i32);
        }
        s
    }

    #[test]
    fn sample_count_matches_direct_sums() {
        for &(eps, beta, q) in &[
            (0.1, 0.1, 1u32),
            (0.05, 1e-3, 3),
            (0.01, 1e-5, 2),
            (0.2, 1e-6, 5),
            (0.01, 0.01, 1),
        ] {
            let n = sample_count(eps, beta, q).unwrap();
            assert!(direct_tail(n, eps, q) <= beta, "N={n} violates beta");
            assert!(
                direct_tail(n - 1, eps, q) > beta,
                "N-1={} also suffices",
                n - 1
            );
        }
    }

    #[test]
    fn paper_counts_in_paper_code_mode() {
        assert_eq!(sample_count(0.01, 2.5e-7, 2).unwrap(), 1807);
        assert_eq!(sample_count(0.01, 2.5e-7, 4).unwrap(), 2285);
        // DC-DC as the authors' code plugged it in: 40,000 cells x 1 input
        let p = sample_plan(
            SampleBound::PaperCode,
            BoundForm::Affine,
            2,
            false,
            false,
            40_000,
            1,
            0.01,
            0.01,
        )
        .unwrap();
        assert_eq!((p.q, p.samples_per_pair), (2, 1807));
        let p = sample_plan(
            SampleBound::PaperCode,
            BoundForm::Affine,
            2,
            true,
            false,
            40_000,
            1,
            0.01,
            0.01,
        )
        .unwrap();
        assert_eq!((p.q, p.samples_per_pair), (4, 2285));
    }

    /// The paper's whole N column, from the grid sizes the authors' code plugged in: DC-DC
    /// 40,000 × 1 (without and with disturbance), the vehicle's §5 pairwise bound 90,000 × 16
    /// (without and with disturbance), the power system 289,440 × 20 (fixed grid, and §5).
    #[test]
    fn paper_code_mode_reproduces_the_papers_n_column() {
        let n = |dim, dist, pairwise, n_x, n_u| {
            sample_plan(
                SampleBound::PaperCode,
                BoundForm::Affine,
                dim,
                dist,
                pairwise,
                n_x,
                n_u,
                0.01,
                0.01,
            )
            .unwrap()
            .samples_per_pair
        };
        assert_eq!(n(2, false, false, 40_000, 1), 1807);
        assert_eq!(n(2, true, false, 40_000, 1), 2285);
        assert_eq!(n(3, false, true, 90_000, 16), 3127);
        assert_eq!(n(3, true, true, 90_000, 16), 4277);
        assert_eq!(n(3, true, false, 289_440, 20), 3290);
        assert_eq!(n(3, true, true, 289_440, 20), 4460);
    }

    #[test]
    fn constant_rows_count_is_about_ln_over_eps() {
        let p = sample_plan(
            SampleBound::Rows,
            BoundForm::Constant,
            2,
            false,
            false,
            40_000,
            2,
            0.01,
            0.01,
        )
        .unwrap();
        assert_eq!(p.q, 1);
        assert!((p.beta_program - 0.01 / 160_000.0).abs() < 1e-18);
        let approx = (1.0 / p.beta_program).ln() / 0.01;
        assert!((p.samples_per_pair as f64 - approx).abs() / approx < 0.01);
    }

    #[test]
    fn bad_parameters_are_errors() {
        assert!(sample_count(0.0, 0.1, 1).is_err());
        assert!(sample_count(0.1, 1.0, 1).is_err());
        assert!(sample_count(0.1, 0.1, 0).is_err());
    }

    fn h_inv_bisect(eps: f64, rho: &[f64]) -> f64 {
        let (mut lo, mut hi) = (0.0, 2.0 * rho.iter().cloned().fold(0.0, f64::max));
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if h(mid, rho) >= eps {
                hi = mid
            } else {
                lo = mid
            }
        }
        hi
    }

    #[test]
    fn closed_form_agrees_with_numeric_inverse_in_range() {
        let rho = [0.0025, 0.0025];
        let (d, kind) = h_inv(0.01, &rho);
        assert_eq!(kind, InverseKind::ClosedForm);
        assert!((d - h_inv_closed_form(0.01, &rho)).abs() < 1e-15);
        assert!((d - h_inv_bisect(0.01, &rho)).abs() < 1e-12);
        // gamma for dcdc: constant 0.0005, affine 0.001 (L about 1)
        let b = bias_nominal(1.0, 0.01, BoundForm::Constant, &rho, &[0.0, 0.0]);
        assert!((b.gamma - 0.0005).abs() < 1e-12);
        let b = bias_nominal(1.0, 0.01, BoundForm::Affine, &rho, &[0.0, 0.0]);
        assert!((b.gamma - 0.001).abs() < 1e-12);
    }

    #[test]
    fn power_system_bias_outside_the_closed_form() {
        // rho = 0.00075 three times, then 0.2 and 0.3 (docs/design.md)
        let rho = [0.00075, 0.00075, 0.00075, 0.2, 0.3];
        let cf = h_inv_closed_form(0.01, &rho);
        assert!(
            cf > 2.0 * 0.00075,
            "closed form {cf} should leave its range"
        );
        let (d, kind) = h_inv(0.01, &rho);
        assert_eq!(kind, InverseKind::Piecewise);
        assert!((d - (0.01f64 * 0.4 * 0.6).sqrt()).abs() < 1e-12);
        assert!((d - h_inv_bisect(0.01, &rho)).abs() < 1e-10);
        assert!((d - 0.049).abs() < 1e-3);
    }

    #[test]
    fn zero_width_dimensions_are_left_out() {
        let with_zero = bias_nominal(1.0, 0.01, BoundForm::Constant, &[0.1, 0.1], &[0.0, 0.0]);
        let without = bias_nominal(1.0, 0.01, BoundForm::Constant, &[0.1, 0.1], &[]);
        assert_eq!(with_zero.gamma, without.gamma);
        assert!(with_zero.gamma > 0.0);
        assert_eq!(with_zero.sample_dim, 2);
        // random boxes: piecewise inverse against bisection
        let mut s = 12345u64;
        for _ in 0..200 {
            let mut rho = vec![];
            for _ in 0..4 {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                rho.push(((s >> 11) as f64 / (1u64 << 53) as f64) * 0.5);
            }
            let eps = 0.001 + (s % 1000) as f64 / 1100.0;
            let (d, _) = h_inv(eps, &rho);
            assert!(
                (d - h_inv_bisect(eps, &rho)).abs() < 1e-9,
                "rho {rho:?} eps {eps}"
            );
        }
    }

    #[test]
    fn pairwise_bias_doubles_the_dimension() {
        let b = bias_pairwise(
            1.0,
            0.01,
            BoundForm::Affine,
            &[0.8, 0.8, 0.8],
            &[0.0, 0.0, 0.0],
        );
        assert_eq!(b.sample_dim, 6);
        assert_eq!(b.l_d, 4.0);
    }
}
