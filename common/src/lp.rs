//! The scenario LP of one row (one successor coordinate k) and its exact fast solvers.
//!
//! ```text
//! minimise   c_a . a + c_b b
//! subject to a . d_i + b >= e_i          for every sample i   (e_i already includes gamma)
//!            a >= 0,  0 <= b,  sum_j a_j <= L
//! ```
//! with `a = theta_1[k,:]` (absent in the constant bound form) and `b = theta_2[k]`. The upper
//! bound `b <= theta_max` of the theorem is checked on the optimum: an optimum above it makes the
//! pair invalid ([`LpStatus::ThetaBound`]).
//!
//! Solvers, fastest first:
//! 1. **Closed form.** When every weight `c_a[j] >= max_i d_ij` the point `a = 0, b = max_i e_i` is
//!    optimal (docs/design.md proves it: for the sample attaining the maximum, any feasible point has
//!    objective >= `a.d_{i*} + b >= e_{i*}`). No LP at all.
//! 2. **Active-set simplex** on the `n+1` variables: a vertex-to-vertex walk from `a = 0`, one
//!    ratio test over all samples per pivot, Bland's smallest-index rule against cycling. The
//!    optimum it returns is exact up to floating-point rounding. Ties between optimal vertices are
//!    broken by that fixed rule: the result is the first optimal vertex Bland's rule reaches from
//!    `a = 0`, so the same data always give the same theta.
//! 3. **Clarabel** on the full LP, as reference and as fallback when the simplex meets a
//!    numerically singular basis or its pivot limit.

use serde::{Deserialize, Serialize};

/// One row's LP data. `d` is `N x n_a` row-major (`|x_i - x̂|`), `e` has `N` entries.
#[derive(Clone, Debug)]
pub struct RowLp<'a> {
    /// Sample spreads `|x_i - x̂|`, row-major with `n_a` columns.
    pub d: &'a [f64],
    /// Right-hand sides `e_i + gamma`.
    pub e: &'a [f64],
    /// Number of theta_1 variables (n for the affine form, 0 for the constant form).
    pub n_a: usize,
    /// Objective weights on theta_1.
    pub c_a: &'a [f64],
    /// Objective weight on theta_2.
    pub c_b: f64,
    /// Row-sum bound on theta_1 (the Lipschitz constant).
    pub l: f64,
    /// Upper bound on theta_2.
    pub theta_max: f64,
}

/// Outcome class of a row LP.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "status", content = "detail")]
pub enum LpStatus {
    /// Solved to optimality.
    Optimal,
    /// The optimal theta_2 exceeds theta_max: the pair is invalid.
    ThetaBound,
    /// Neither solver produced a trustworthy optimum.
    Failed(String),
}

/// Which method produced the answer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LpMethod {
    /// `a = 0` proven optimal, no LP.
    ClosedForm,
    /// The active-set simplex.
    Simplex,
    /// Clarabel on the full LP.
    Clarabel,
}

/// A row LP's solution.
#[derive(Clone, Debug, PartialEq)]
pub struct RowSolution {
    /// `theta_1[k,:]` (empty in the constant form).
    pub a: Vec<f64>,
    /// `theta_2[k]`.
    pub b: f64,
    /// Optimal objective.
    pub objective: f64,
    /// Outcome.
    pub status: LpStatus,
    /// Method used.
    pub method: LpMethod,
}

impl<'a> RowLp<'a> {
    /// Number of samples.
    pub fn samples(&self) -> usize {
        self.e.len()
    }

    /// Whether the closed form applies (`c_a[j] >= max_i d_ij` for all j).
    pub fn closed_form_applies(&self) -> bool {
        if self.n_a == 0 {
            return true;
        }
        let mut mx = vec![0.0f64; self.n_a];
        for row in self.d.chunks_exact(self.n_a) {
            for (m, v) in mx.iter_mut().zip(row) {
                if *v > *m {
                    *m = *v;
                }
            }
        }
        mx.iter().zip(self.c_a).all(|(m, c)| c >= m)
    }

    fn max_e(&self) -> (usize, f64) {
        let mut best = (0usize, f64::NEG_INFINITY);
        for (i, &v) in self.e.iter().enumerate() {
            if v > best.1 {
                best = (i, v);
            }
        }
        best
    }

    fn finish(&self, a: Vec<f64>, b: f64, method: LpMethod) -> RowSolution {
        let objective = a.iter().zip(self.c_a).map(|(x, c)| x * c).sum::<f64>() + self.c_b * b;
        let status = if b > self.theta_max {
            LpStatus::ThetaBound
        } else {
            LpStatus::Optimal
        };
        RowSolution {
            a,
            b,
            objective,
            status,
            method,
        }
    }

    /// Solves with the fastest applicable exact method, falling back to clarabel.
    pub fn solve(&self) -> RowSolution {
        if self.e.is_empty() {
            return RowSolution {
                a: vec![0.0; self.n_a],
                b: 0.0,
                objective: 0.0,
                status: LpStatus::Failed("no samples".into()),
                method: LpMethod::ClosedForm,
            };
        }
        if self.closed_form_applies() {
            let (_, b) = self.max_e();
            return self.finish(vec![0.0; self.n_a], b.max(0.0), LpMethod::ClosedForm);
        }
        match self.solve_simplex() {
            Ok(sol) => sol,
            Err(_) => self.solve_clarabel(),
        }
    }

    /// The general constraint `k` as (coefficients over z = (a, b), rhs): `G_k z >= h_k`.
    #[inline]
    fn row(&self, k: usize, g: &mut [f64]) -> f64 {
        let n = self.n_a;
        g.iter_mut().for_each(|v| *v = 0.0);
        if k < n {
            g[k] = 1.0;
            0.0
        } else if k == n {
            g[n] = 1.0;
            0.0
        } else if k == n + 1 {
            for v in g.iter_mut().take(n) {
                *v = -1.0;
            }
            -self.l
        } else {
            let i = k - n - 2;
            g[..n].copy_from_slice(&self.d[i * n..(i + 1) * n]);
            g[n] = 1.0;
            self.e[i]
        }
    }

    /// The active-set simplex (see the module documentation).
    pub fn solve_simplex(&self) -> Result<RowSolution, String> {
        let n = self.n_a;
        let m = n + 1;
        let ns = self.samples();
        let total = n + 2 + ns;
        let (istar, emax) = self.max_e();
        if self.l <= 0.0 || n == 0 {
            // only a = 0 is feasible
            return Ok(self.finish(vec![0.0; n], emax.max(0.0), LpMethod::Simplex));
        }
        // starting vertex: a = 0 (constraints 0..n), b = e_{i*} (sample i*); if e_{i*} < 0 use b >= 0
        let mut basis: Vec<usize> = (0..n).collect();
        basis.push(if emax > 0.0 { n + 2 + istar } else { n });
        let mut z = vec![0.0; m];
        z[n] = emax.max(0.0);
        let mut c = vec![0.0; m];
        c[..n].copy_from_slice(self.c_a);
        c[n] = self.c_b;
        let mut gb = vec![0.0; m * m];
        let mut grow = vec![0.0; m];
        let mut y = vec![0.0; m];
        let mut dir = vec![0.0; m];
        let scale = self
            .e
            .iter()
            .fold(1e-300f64, |s, v| s.max(v.abs()))
            .max(self.l);
        let tol = 1e-12;
        let max_iter = 200 + 20 * m;
        for _ in 0..max_iter {
            // G_B rows
            for (r, &k) in basis.iter().enumerate() {
                self.row(k, &mut grow);
                gb[r * m..(r + 1) * m].copy_from_slice(&grow);
            }
            // multipliers: G_B^T y = c
            solve_small(&gb, m, true, &c, &mut y).ok_or("singular basis")?;
            // leaving constraint: smallest constraint index with a negative multiplier
            let mut leave: Option<usize> = None;
            for r in 0..m {
                if y[r] < -tol * (1.0 + c.iter().fold(0.0f64, |s, v| s.max(v.abs()))) {
                    match leave {
                        None => leave = Some(r),
                        Some(p) if basis[r] < basis[p] => leave = Some(r),
                        _ => {}
                    }
                }
            }
            let Some(lr) = leave else {
                let a = z[..n].iter().map(|v| v.max(0.0)).collect();
                return Ok(self.finish(a, z[n].max(0.0), LpMethod::Simplex));
            };
            // direction: G_B dir = e_lr
            let mut unit = vec![0.0; m];
            unit[lr] = 1.0;
            solve_small(&gb, m, false, &unit, &mut dir).ok_or("singular basis")?;
            // ratio test over every non-basic constraint
            let mut best: Option<(f64, usize)> = None;
            let dnorm = dir.iter().fold(0.0f64, |s, v| s.max(v.abs())).max(1e-300);
            for k in 0..total {
                if basis.contains(&k) {
                    continue;
                }
                let (rate, slack) = if k >= n + 2 {
                    let i = k - n - 2;
                    let di = &self.d[i * n..(i + 1) * n];
                    let mut rate = dir[n];
                    let mut val = z[n];
                    for j in 0..n {
                        rate += di[j] * dir[j];
                        val += di[j] * z[j];
                    }
                    (rate, val - self.e[i])
                } else {
                    let rhs = self.row(k, &mut grow);
                    let rate: f64 = grow.iter().zip(&dir).map(|(g, d)| g * d).sum();
                    let val: f64 = grow.iter().zip(&z).map(|(g, d)| g * d).sum();
                    (rate, val - rhs)
                };
                if rate < -tol * dnorm * 8.0 {
                    let t = slack.max(0.0) / -rate;
                    match best {
                        None => best = Some((t, k)),
                        Some((bt, bk)) => {
                            // ties within rounding go to the smaller index (Bland)
                            let close = (t - bt).abs() <= 1e-13 * scale.max(bt.abs());
                            if (t < bt && !close) || (close && k < bk) {
                                best = Some((t, k));
                            }
                        }
                    }
                }
            }
            let Some((t, k)) = best else {
                return Err("unbounded direction".into());
            };
            for j in 0..m {
                z[j] += t * dir[j];
            }
            basis[lr] = k;
        }
        Err("pivot limit reached".into())
    }

    /// Clarabel on the full LP (reference and fallback).
    pub fn solve_clarabel(&self) -> RowSolution {
        use clarabel::algebra::CscMatrix;
        use clarabel::solver::{
            DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
        };
        let n = self.n_a;
        let m = n + 1;
        let ns = self.samples();
        // rows: samples (ns), a_j >= 0 (n), b >= 0, sum a <= L, b <= theta_max  -> A z <= rhs
        let rows = ns + n + 3;
        let mut colptr = Vec::with_capacity(m + 1);
        let mut rowval = Vec::new();
        let mut nzval = Vec::new();
        for j in 0..m {
            colptr.push(rowval.len());
            for i in 0..ns {
                let v = if j < n { self.d[i * n + j] } else { 1.0 };
                if v != 0.0 {
                    rowval.push(i);
                    nzval.push(-v);
                }
            }
            // bound rows
            rowval.push(ns + j);
            nzval.push(-1.0);
            if j < n {
                rowval.push(ns + m);
                nzval.push(1.0);
            } else {
                rowval.push(ns + m + 1);
                nzval.push(1.0);
            }
        }
        colptr.push(rowval.len());
        let a_mat = CscMatrix::new(rows, m, colptr, rowval, nzval);
        let mut rhs: Vec<f64> = self.e.iter().map(|v| -v).collect();
        rhs.extend(std::iter::repeat_n(0.0, m));
        rhs.push(self.l);
        rhs.push(self.theta_max.max(self.max_e().1.max(0.0)) * 4.0 + 1.0);
        let p = CscMatrix::<f64>::zeros((m, m));
        let mut q = self.c_a.to_vec();
        q.push(self.c_b);
        let cones = [NonnegativeConeT(rows)];
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .tol_gap_abs(1e-10)
            .tol_gap_rel(1e-10)
            .tol_feas(1e-10)
            .max_iter(200)
            .build()
            .expect("static clarabel settings are valid");
        let mut solver = match DefaultSolver::new(&p, &q, &a_mat, &rhs, &cones, settings) {
            Ok(s) => s,
            Err(e) => {
                return RowSolution {
                    a: vec![0.0; n],
                    b: 0.0,
                    objective: f64::NAN,
                    status: LpStatus::Failed(format!("clarabel setup: {e:?}")),
                    method: LpMethod::Clarabel,
                }
            }
        };
        solver.solve();
        let st = solver.solution.status;
        if !matches!(st, SolverStatus::Solved | SolverStatus::AlmostSolved) {
            return RowSolution {
                a: vec![0.0; n],
                b: 0.0,
                objective: f64::NAN,
                status: LpStatus::Failed(format!("clarabel: {st:?}")),
                method: LpMethod::Clarabel,
            };
        }
        let x = &solver.solution.x;
        let a: Vec<f64> = x[..n].iter().map(|v| v.max(0.0)).collect();
        // restore exact feasibility: b = max_i (e_i - a.d_i), never below what clarabel found
        let mut b = x[n].max(0.0);
        for i in 0..ns {
            let s: f64 = (0..n).map(|j| a[j] * self.d[i * n + j]).sum();
            b = b.max(self.e[i] - s);
        }
        self.finish(a, b, LpMethod::Clarabel)
    }
}

/// Solves an `m x m` system `G x = r` (or `G^T x = r`) by Gaussian elimination with partial
/// pivoting. Returns `None` when the matrix is numerically singular.
fn solve_small(g: &[f64], m: usize, transpose: bool, r: &[f64], out: &mut [f64]) -> Option<()> {
    let mut a = vec![0.0; m * (m + 1)];
    for i in 0..m {
        for j in 0..m {
            a[i * (m + 1) + j] = if transpose {
                g[j * m + i]
            } else {
                g[i * m + j]
            };
        }
        a[i * (m + 1) + m] = r[i];
    }
    let w = m + 1;
    let norm = g.iter().fold(0.0f64, |s, v| s.max(v.abs())).max(1e-300);
    for col in 0..m {
        let mut piv = col;
        for i in col + 1..m {
            if a[i * w + col].abs() > a[piv * w + col].abs() {
                piv = i;
            }
        }
        if a[piv * w + col].abs() <= 1e-13 * norm {
            return None;
        }
        if piv != col {
            for j in 0..w {
                a.swap(col * w + j, piv * w + j);
            }
        }
        let p = a[col * w + col];
        for i in col + 1..m {
            let f = a[i * w + col] / p;
            if f != 0.0 {
                for j in col..w {
                    a[i * w + j] -= f * a[col * w + j];
                }
            }
        }
    }
    for i in (0..m).rev() {
        let mut s = a[i * w + m];
        for j in i + 1..m {
            s -= a[i * w + j] * out[j];
        }
        out[i] = s / a[i * w + i];
    }
    Some(())
}

/// Exact optimum by enumerating every vertex (every choice of `n_a+1` active constraints).
/// Exponential; for tests on small instances only. Returns the optimal objective.
pub fn vertex_enumeration(lp: &RowLp) -> Option<f64> {
    let n = lp.n_a;
    let m = n + 1;
    let total = n + 2 + lp.samples();
    let mut best: Option<f64> = None;
    let mut idx: Vec<usize> = (0..m).collect();
    let mut g = vec![0.0; m * m];
    let mut grow = vec![0.0; m];
    let mut rhs = vec![0.0; m];
    let mut z = vec![0.0; m];
    loop {
        for (r, &k) in idx.iter().enumerate() {
            rhs[r] = lp.row(k, &mut grow);
            g[r * m..(r + 1) * m].copy_from_slice(&grow);
        }
        if solve_small(&g, m, false, &rhs, &mut z).is_some() {
            let feasible = (0..total).all(|k| {
                let h = lp.row(k, &mut grow);
                let v: f64 = grow.iter().zip(&z).map(|(a, b)| a * b).sum();
                v >= h - 1e-10 * (1.0 + h.abs())
            });
            if feasible {
                let obj: f64 =
                    z[..n].iter().zip(lp.c_a).map(|(a, c)| a * c).sum::<f64>() + lp.c_b * z[n];
                best = Some(best.map_or(obj, |b: f64| b.min(obj)));
            }
        }
        // next combination
        let mut i = m;
        loop {
            if i == 0 {
                return best;
            }
            i -= 1;
            if idx[i] < total - m + i {
                idx[i] += 1;
                for j in i + 1..m {
                    idx[j] = idx[j - 1] + 1;
                }
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    struct Inst {
        d: Vec<f64>,
        e: Vec<f64>,
        n: usize,
        c_a: Vec<f64>,
        l: f64,
    }

    impl Inst {
        fn lp(&self) -> RowLp<'_> {
            RowLp {
                d: &self.d,
                e: &self.e,
                n_a: self.n,
                c_a: &self.c_a,
                c_b: 1.0,
                l: self.l,
                theta_max: 1e9,
            }
        }
    }

    fn random_inst(rng: &mut ChaCha8Rng, n: usize, ns: usize, kind: u32) -> Inst {
        let r: Vec<f64> = (0..n).map(|_| rng.random_range(0.1..2.0)).collect();
        let mut d = Vec::with_capacity(ns * n);
        let mut e = Vec::with_capacity(ns);
        let slope: Vec<f64> = (0..n).map(|_| rng.random_range(0.0..1.5)).collect();
        for i in 0..ns {
            let row: Vec<f64> = match kind {
                1 if i > 0 => d[..n].to_vec(), // identical samples
                2 => vec![0.0; n],             // zero spread
                3 => (0..n)
                    .map(|j| {
                        if j == 0 {
                            0.5
                        } else {
                            rng.random_range(0.0..r[j])
                        }
                    })
                    .collect(), // constant dim
                _ => (0..n).map(|j| rng.random_range(0.0..r[j])).collect(),
            };
            let base: f64 = row.iter().zip(&slope).map(|(a, b)| a * b).sum();
            let ei = if kind == 1 && i > 0 {
                e[0]
            } else {
                base * rng.random_range(0.2..1.0) + rng.random_range(0.0..0.1)
            };
            d.extend(row);
            e.push(ei);
        }
        // weights below the spread so that theta_1 > 0 can pay off
        let c_a = (0..n).map(|j| r[j] * rng.random_range(0.05..0.9)).collect();
        Inst {
            d,
            e,
            n,
            c_a,
            l: rng.random_range(0.3..2.0),
        }
    }

    #[test]
    fn simplex_matches_vertex_enumeration_on_small_instances() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut used_theta1 = 0;
        for t in 0..300 {
            let n = 1 + t % 3;
            let ns = 3 + t % 7;
            let inst = random_inst(&mut rng, n, ns, (t % 4) as u32);
            let lp = inst.lp();
            let exact = vertex_enumeration(&lp).expect("feasible");
            let s = lp.solve_simplex().expect("simplex solves");
            assert!(
                (s.objective - exact).abs() <= 1e-9 * exact.abs().max(1e-12),
                "instance {t}: simplex {} vs exact {exact}",
                s.objective
            );
            if s.a.iter().any(|&v| v > 1e-9) {
                used_theta1 += 1;
            }
            // feasibility of the returned point
            for i in 0..ns {
                let v: f64 = (0..n).map(|j| s.a[j] * inst.d[i * n + j]).sum::<f64>() + s.b;
                assert!(v >= inst.e[i] - 1e-12, "infeasible");
            }
            assert!(s.a.iter().sum::<f64>() <= inst.l + 1e-12);
        }
        assert!(
            used_theta1 > 50,
            "instances should exercise theta_1 > 0 ({used_theta1})"
        );
    }

    #[test]
    fn simplex_matches_clarabel_on_large_instances() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for t in 0..12 {
            let n = 2 + t % 2;
            let inst = random_inst(&mut rng, n, 2000 + 500 * (t % 3), (t % 4) as u32);
            let lp = inst.lp();
            let s = lp.solve_simplex().unwrap();
            let c = lp.solve_clarabel();
            assert_eq!(c.status, LpStatus::Optimal);
            assert!(
                (s.objective - c.objective).abs() <= 1e-7 * c.objective.abs().max(1.0),
                "instance {t}: simplex {} vs clarabel {}",
                s.objective,
                c.objective
            );
            assert!(s.objective <= c.objective + 1e-12 * c.objective.abs().max(1.0));
        }
    }

    #[test]
    fn closed_form_is_optimal_when_weights_cover_the_spread() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for t in 0..100 {
            let n = 1 + t % 3;
            let mut inst = random_inst(&mut rng, n, 5 + t % 5, (t % 4) as u32);
            // radius objective: weights = cell radius >= spread
            for j in 0..n {
                inst.c_a[j] = (0..inst.e.len())
                    .map(|i| inst.d[i * n + j])
                    .fold(0.0, f64::max)
                    + 0.01 * (t % 2) as f64;
            }
            let lp = inst.lp();
            assert!(lp.closed_form_applies());
            let s = lp.solve();
            assert_eq!(s.method, LpMethod::ClosedForm);
            let exact = vertex_enumeration(&lp).unwrap();
            assert!((s.objective - exact).abs() <= 1e-9 * exact.abs().max(1e-12));
            let emax = inst.e.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            assert_eq!(s.b, emax);
        }
    }

    #[test]
    fn theta_bound_marks_the_row() {
        let d = [0.1, 0.2];
        let e = [5.0, 6.0];
        let lp = RowLp {
            d: &d,
            e: &e,
            n_a: 1,
            c_a: &[1.0],
            c_b: 1.0,
            l: 1.0,
            theta_max: 2.0,
        };
        assert_eq!(lp.solve().status, LpStatus::ThetaBound);
    }

    #[test]
    fn same_data_same_theta() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let inst = random_inst(&mut rng, 3, 500, 0);
        let a = inst.lp().solve();
        let b = inst.lp().solve();
        assert_eq!(a, b);
    }
}
