//! The data-driven growth bound of one (cell, input) pair from its samples (paper §4).
//!
//! For each successor coordinate k a separate scenario LP (see [`crate::lp`]):
//! `theta_1[k,:] . |x_i - x̂| + theta_2[k] >= |x'_i - x'_nom|_k + gamma`. The post radius is
//! `lambda_k = theta_1[k,:] . r + theta_2[k]` (`radius = "theorem"`), plus gamma once more with
//! `radius = "paper"` (the paper's Algorithm 1). Under the covering guarantee the spreads are
//! reduced by the grid's half-spacing and gamma is replaced by the padding (see [`CoverTerms`]).

use crate::lp::{LpMethod, LpStatus, RowLp};
use crate::scenario::BoundForm;
use serde::{Deserialize, Serialize};

/// The LP objective.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// c = (r, 1): minimise the post radius itself (default).
    #[default]
    Radius,
    /// c = 1, as in the paper.
    Paper,
}

/// How the post radius is formed from the LP's solution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RadiusMode {
    /// lambda = theta_1 r + theta_2 (what the theorem needs; default).
    #[default]
    Theorem,
    /// lambda = theta_1 r + theta_2 + gamma (the paper's Algorithm 1).
    Paper,
}

/// The status of one (cell, input) pair in the abstraction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Hash)]
#[serde(rename_all = "kebab-case")]
#[repr(u8)]
pub enum PairStatus {
    /// A valid post.
    Valid = 0,
    /// The post leaves the state space: the input is not allowed in the cell.
    OutOfDomain = 1,
    /// An LP of the pair failed numerically.
    LpFailed = 2,
    /// The optimal theta_2 reached its upper bound theta_max.
    ThetaBound = 3,
    /// A simulated successor was not finite.
    NonFinite = 4,
    /// No post was computed: before sampling, the plan proved that no post of the pair could serve
    /// the specification (the pair is invalid, the input not allowed in the cell).
    NotSampled = 5,
}

impl PairStatus {
    /// Every status, in the order of their numbers.
    pub const ALL: [PairStatus; 6] = [
        PairStatus::Valid,
        PairStatus::OutOfDomain,
        PairStatus::LpFailed,
        PairStatus::ThetaBound,
        PairStatus::NonFinite,
        PairStatus::NotSampled,
    ];

    /// Lower-case name, as used in exports.
    pub fn name(self) -> &'static str {
        match self {
            PairStatus::Valid => "valid",
            PairStatus::OutOfDomain => "out-of-domain",
            PairStatus::LpFailed => "lp-failed",
            PairStatus::ThetaBound => "theta-bound",
            PairStatus::NonFinite => "non-finite",
            PairStatus::NotSampled => "not-sampled",
        }
    }
}

/// Everything the growth bound of a pair needs besides its samples.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GrowthParams {
    /// Bound form.
    pub form: BoundForm,
    /// Objective.
    pub objective: Objective,
    /// Radius mode.
    pub radius_mode: RadiusMode,
    /// Bias gamma for this input.
    pub gamma: f64,
    /// Lipschitz constant (row-sum bound on theta_1) for this input.
    pub lipschitz: f64,
    /// Upper bound on theta_2 per coordinate.
    pub theta_max: Vec<f64>,
    /// Cell radius r (the post radius is lambda = theta_1 r + theta_2).
    pub cell_radius: Vec<f64>,
    /// Radius the objective weighs theta_1 with (the cell radius, or a finer level's).
    pub weight_radius: Vec<f64>,
    /// The covering guarantee's terms (`None`: the scenario guarantee).
    pub cover: Option<CoverTerms>,
}

/// The covering guarantee's terms of one input (docs/design.md, "A sound covering guarantee"): the
/// rows become `theta_1[k,:] . max(|x_i - x̂| - c_x, 0) + theta_2[k] >= |x'_i - x'_nom|_k + pad_k`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CoverTerms {
    /// c_x: the grid's half-spacing in the state coordinates.
    pub shrink: Vec<f64>,
    /// pad_k = Σ_j M_kj c_j per successor coordinate.
    pub padding: Vec<f64>,
    /// M, `n × D` row-major (rows: successor coordinates; columns: state, then disturbance).
    pub m: Vec<f64>,
}

/// A slope between neighbouring grid samples above M: the data refutes M (the run must stop).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MRefutation {
    /// Successor coordinate k.
    pub k: u16,
    /// Sample-space coordinate j (state coordinates first, then disturbance).
    pub j: u16,
    /// The observed difference quotient.
    pub slope: f64,
    /// `M_kj`.
    pub m: f64,
    /// The two samples (state then disturbance coordinates).
    pub points: [Vec<f64>; 2],
}

/// The growth bound of one pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GrowthBound {
    /// Status (valid unless an LP failed, theta_2 hit its bound or a successor was not finite).
    pub status: PairStatus,
    /// Post centre: the nominal successor.
    pub center: Vec<f64>,
    /// Post radius lambda per coordinate.
    pub radius: Vec<f64>,
    /// theta_1 row-major n x n (empty in the constant form).
    pub theta1: Vec<f64>,
    /// theta_2 per coordinate.
    pub theta2: Vec<f64>,
    /// Largest slope `||x'_i - x'_nom|| / ||(x_i - x̂, w_i)||` over the samples (infinity norms).
    pub max_slope: f64,
    /// How the rows were solved (the slowest method used).
    pub method: LpMethod,
    /// Detail for a failed LP.
    pub detail: Option<String>,
    /// Covering guarantee: the worst slope between neighbouring samples that exceeded M.
    pub m_refuted: Option<MRefutation>,
}

/// Computes the growth bound from `N` samples: `xs`, `ws`, `succ` row-major (`n`, `n_w`, `n`
/// columns), the cell centre `x_hat` and the nominal successor `nominal`.
pub fn growth_bound(
    p: &GrowthParams,
    x_hat: &[f64],
    xs: &[f64],
    ws: &[f64],
    succ: &[f64],
    nominal: &[f64],
) -> GrowthBound {
    let n = x_hat.len();
    let ns = xs.len().checked_div(n).unwrap_or(0);
    let n_w = ws.len().checked_div(ns).unwrap_or(0);
    let mut out = GrowthBound {
        status: PairStatus::Valid,
        center: nominal.to_vec(),
        radius: vec![0.0; n],
        theta1: Vec::new(),
        theta2: vec![0.0; n],
        max_slope: 0.0,
        method: LpMethod::ClosedForm,
        detail: None,
        m_refuted: None,
    };
    if nominal.iter().any(|v| !v.is_finite()) || succ.iter().any(|v| !v.is_finite()) {
        out.status = PairStatus::NonFinite;
        return out;
    }
    // spreads d_i = |x_i - x̂| (less the grid's half-spacing under the covering guarantee) and the
    // slope check
    let affine = p.form == BoundForm::Affine;
    let shrink = p.cover.as_ref().map(|c| c.shrink.as_slice());
    let mut d = if affine {
        vec![0.0; ns * n]
    } else {
        Vec::new()
    };
    // per coordinate the largest |x'_i - x'_nom|: the constant form's only data (max_i (e_i + bias)
    // is (max_i e_i) + bias exactly, rounding being monotone)
    let mut spread = vec![0.0f64; n];
    for i in 0..ns {
        let mut dn = 0.0f64;
        for j in 0..n {
            let v = (xs[i * n + j] - x_hat[j]).abs();
            dn = dn.max(v);
            if affine {
                d[i * n + j] = match shrink {
                    Some(c) => (v - c[j]).max(0.0),
                    None => v,
                };
            }
        }
        for j in 0..n_w {
            dn = dn.max(ws[i * n_w + j].abs());
        }
        let mut df = 0.0f64;
        for k in 0..n {
            let v = (succ[i * n + k] - nominal[k]).abs();
            df = df.max(v);
            spread[k] = spread[k].max(v);
        }
        if dn > 0.0 {
            out.max_slope = out.max_slope.max(df / dn);
        }
    }
    let c_a: Vec<f64> = match p.objective {
        Objective::Radius => p.weight_radius.clone(),
        Objective::Paper => vec![1.0; n],
    };
    if affine {
        out.theta1 = vec![0.0; n * n];
    }
    let mut e = vec![0.0; if affine { ns } else { ns.min(1) }];
    for k in 0..n {
        let bias = match &p.cover {
            Some(c) => c.padding[k],
            None => p.gamma,
        };
        if affine {
            for i in 0..ns {
                e[i] = (succ[i * n + k] - nominal[k]).abs() + bias;
            }
        } else if ns > 0 {
            e[0] = spread[k] + bias;
        }
        let lp = RowLp {
            d: &d,
            e: &e,
            n_a: if affine { n } else { 0 },
            c_a: if affine { &c_a } else { &[] },
            c_b: 1.0,
            l: p.lipschitz,
            theta_max: p.theta_max[k],
        };
        let sol = lp.solve();
        out.method = slower(out.method, sol.method);
        match sol.status {
            LpStatus::Optimal => {}
            LpStatus::ThetaBound => {
                if out.status == PairStatus::Valid {
                    out.status = PairStatus::ThetaBound;
                }
            }
            LpStatus::Failed(msg) => {
                out.status = PairStatus::LpFailed;
                out.detail = Some(format!("row {k}: {msg}"));
            }
        }
        let mut lam = sol.b;
        for j in 0..sol.a.len() {
            out.theta1[k * n + j] = sol.a[j];
            lam += sol.a[j] * p.cell_radius[j];
        }
        if p.radius_mode == RadiusMode::Paper && p.cover.is_none() {
            lam += p.gamma;
        }
        out.theta2[k] = sol.b;
        out.radius[k] = lam;
    }
    out
}

fn slower(a: LpMethod, b: LpMethod) -> LpMethod {
    let rank = |m: LpMethod| match m {
        LpMethod::ClosedForm => 0,
        LpMethod::Simplex => 1,
        LpMethod::Clarabel => 2,
    };
    if rank(b) > rank(a) {
        b
    } else {
        a
    }
}
