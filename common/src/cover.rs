//! The sound covering guarantee (docs/design.md, "A sound covering guarantee"): samples on a product
//! grid over `cell × W`, a coordinate-wise Lipschitz matrix M, and growth bounds padded by
//! `Σ_j M_kj c_j` that hold at every point of the cell, conditional on M, with no β.
//!
//! With `|φ_k(d) - φ_k(d')| ≤ Σ_j M_kj |d_j - d'_j|` on `D = cell × W` and every point of D within
//! `c_j` (coordinate-wise) of a grid sample, for every `d ∈ D`:
//! `|φ_k(d) - φ_k(x̂, 0)| ≤ max_i |φ_k(d_i) - φ_k(x̂, 0)| + Σ_j M_kj c_j`.
//! With the radius objective θ₁ = 0 is optimal, so the post radius is exactly that.

use serde::{Deserialize, Serialize};

/// The `stream` a recording's sample block carries when its points are the run's cover grid
/// (regenerated from the grid, not from generator keys).
pub const GRID_STREAM: u32 = 0;

/// A product grid over a box of half-widths ρ: `counts[j]` points per coordinate at the centres
/// of equal sub-intervals, so that every point is within `half_spacing[j] = ρ_j / counts[j]` of a
/// sample in coordinate j. Zero-width coordinates get one point and no spacing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CoverGrid {
    /// Points per coordinate.
    pub counts: Vec<u32>,
    /// c_j.
    pub half_spacing: Vec<f64>,
}

impl CoverGrid {
    /// A grid with the given counts over half-widths `rho`.
    pub fn new(counts: Vec<u32>, rho: &[f64]) -> CoverGrid {
        let half_spacing = counts
            .iter()
            .zip(rho)
            .map(|(&g, &r)| if r > 0.0 { r / g.max(1) as f64 } else { 0.0 })
            .collect();
        CoverGrid {
            counts,
            half_spacing,
        }
    }

    /// Number of samples.
    pub fn points(&self) -> u64 {
        self.counts.iter().map(|&g| g.max(1) as u64).product()
    }

    /// The samples in the box `[lo, hi]`, row-major, coordinate 0 fastest.
    pub fn samples(&self, lo: &[f64], hi: &[f64]) -> Vec<f64> {
        let d = self.counts.len();
        let total = self.points() as usize;
        let mut out = Vec::with_capacity(total * d);
        let mut idx = vec![0u32; d];
        for _ in 0..total {
            for j in 0..d {
                let g = self.counts[j].max(1) as f64;
                let w = hi[j] - lo[j];
                out.push(if w > 0.0 {
                    lo[j] + (idx[j] as f64 + 0.5) * w / g
                } else {
                    lo[j]
                });
            }
            for j in 0..d {
                idx[j] += 1;
                if idx[j] < self.counts[j].max(1) {
                    break;
                }
                idx[j] = 0;
            }
        }
        out
    }
}

/// The padding `Σ_j M_kj c_j` per successor coordinate k (M is `n × D`, row-major).
pub fn padding(m: &[f64], n: usize, c: &[f64]) -> Vec<f64> {
    let d = c.len();
    (0..n)
        .map(|k| (0..d).map(|j| m[k * d + j] * c[j]).sum())
        .collect()
}

/// Chooses the grid: starting from one point per coordinate, adds points to the coordinate that
/// lowers the worst padding-to-radius ratio most, until every `pad_k ≤ pad_ratio · r_k` or the
/// grid would exceed `max_points`. `rho` are the half-widths of `cell × W`, `r` the cell radii.
pub fn choose_grid(
    m: &[f64],
    n: usize,
    rho: &[f64],
    r: &[f64],
    pad_ratio: f64,
    max_points: u64,
) -> CoverGrid {
    let d = rho.len();
    let mut counts = vec![1u32; d];
    let worst = |counts: &[u32]| -> f64 {
        let g = CoverGrid::new(counts.to_vec(), rho);
        padding(m, n, &g.half_spacing)
            .iter()
            .zip(r)
            .map(|(p, rk)| p / rk)
            .fold(0.0, f64::max)
    };
    loop {
        let now = worst(&counts);
        if now <= pad_ratio {
            break;
        }
        let mut best: Option<(f64, usize)> = None;
        for j in 0..d {
            if rho[j] <= 0.0 {
                continue;
            }
            let mut trial = counts.clone();
            trial[j] += 1;
            if CoverGrid::new(trial.clone(), rho).points() > max_points {
                continue;
            }
            let w = worst(&trial);
            if best.is_none_or(|(bw, _)| w < bw) {
                best = Some((w, j));
            }
        }
        match best {
            Some((w, j)) if w < now => counts[j] += 1,
            _ => break,
        }
    }
    CoverGrid::new(counts, rho)
}

/// The covered post radius per coordinate: `max_i |x'_i - x'_nom|_k + pad_k` (θ₁ = 0, the
/// optimum under the radius objective). `succ` is `N × n`.
pub fn cover_radius(succ: &[f64], nominal: &[f64], pad: &[f64]) -> Vec<f64> {
    let n = nominal.len();
    let mut lam = pad.to_vec();
    let mut mx = vec![0.0f64; n];
    for s in succ.chunks_exact(n) {
        for k in 0..n {
            mx[k] = mx[k].max((s[k] - nominal[k]).abs());
        }
    }
    for k in 0..n {
        lam[k] += mx[k];
    }
    lam
}

/// The largest single-coordinate slope between neighbouring grid samples (samples that differ in
/// coordinate j only), per (k, j): the data's check of M. `pts` is `P × D`, `succ` `P × n`, in the
/// order of [`CoverGrid::samples`].
pub fn neighbour_slopes(grid: &CoverGrid, pts: &[f64], succ: &[f64], n: usize) -> Vec<f64> {
    let d = grid.counts.len();
    let total = grid.points() as usize;
    let mut out = vec![0.0f64; n * d];
    let mut stride = 1usize;
    for j in 0..d {
        let g = grid.counts[j].max(1) as usize;
        if g > 1 {
            for p in 0..total {
                if (p / stride) % g + 1 < g {
                    let q = p + stride;
                    let dx = (pts[q * d + j] - pts[p * d + j]).abs();
                    if dx > 0.0 {
                        for k in 0..n {
                            let s = (succ[q * n + k] - succ[p * n + k]).abs() / dx;
                            out[k * d + j] = out[k * d + j].max(s);
                        }
                    }
                }
            }
        }
        stride *= g;
    }
    out
}

/// Relative slack of the neighbour check for floating-point rounding: a difference
/// `|φ_k(q) - φ_k(p)|` refutes M only when it exceeds `M_kj |q_j - p_j|` by more than
/// `ROUNDING · (|φ_k(p)| + |φ_k(q)|)` (a few units in the last place of the successors).
pub const ROUNDING: f64 = 1e-12;

/// The neighbour check of M: among all pairs of grid samples that differ in one coordinate j
/// only, the one whose difference quotient exceeds `M_kj` by most (relative to M), or `None`.
/// `pts` is `P × D` and `succ` `P × n` in the order of [`CoverGrid::samples`]; `m` is `n × D`.
/// A non-finite successor is not checked here (the pair is invalid anyway).
pub fn refute(
    grid: &CoverGrid,
    pts: &[f64],
    succ: &[f64],
    n: usize,
    m: &[f64],
) -> Option<crate::growth::MRefutation> {
    let d = grid.counts.len();
    let total = grid.points() as usize;
    let mut worst: Option<(f64, usize, usize, usize, usize, f64)> = None;
    let mut stride = 1usize;
    for j in 0..d {
        let g = grid.counts[j].max(1) as usize;
        if g > 1 {
            for p in 0..total {
                if (p / stride) % g + 1 >= g {
                    continue;
                }
                let q = p + stride;
                let dx = (pts[q * d + j] - pts[p * d + j]).abs();
                if dx <= 0.0 {
                    continue;
                }
                for k in 0..n {
                    let (a, b) = (succ[p * n + k], succ[q * n + k]);
                    if !(a.is_finite() && b.is_finite()) {
                        continue;
                    }
                    let diff = (b - a).abs();
                    let allowed = m[k * d + j] * dx + ROUNDING * (a.abs() + b.abs());
                    if diff > allowed {
                        let excess = diff / allowed.max(f64::MIN_POSITIVE);
                        if worst.is_none_or(|w| excess > w.0) {
                            worst = Some((excess, k, j, p, q, diff / dx));
                        }
                    }
                }
            }
        }
        stride *= g;
    }
    worst.map(|(_, k, j, p, q, slope)| crate::growth::MRefutation {
        k: k as u16,
        j: j as u16,
        slope,
        m: m[k * d + j],
        points: [
            pts[p * d..(p + 1) * d].to_vec(),
            pts[q * d..(q + 1) * d].to_vec(),
        ],
    })
}

/// The part of M that more grid points can buy padding back from: entries whose estimated
/// slopes were the same in every batch (`max - min ≤ 1e-9 · max` over the batch maxima) belong to
/// coordinates in which the map is affine, where the covered radius equals the exact hull for any
/// grid, so they are set to 0 for choosing the grid. `batch_maxima` holds `B` rows of `n × D`.
pub fn grid_weights(m: &[f64], batch_maxima: &[f64]) -> Vec<f64> {
    let w = m.len();
    if w == 0 || batch_maxima.len() < w {
        return m.to_vec();
    }
    (0..w)
        .map(|e| {
            let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
            for row in batch_maxima.chunks_exact(w) {
                lo = lo.min(row[e]);
                hi = hi.max(row[e]);
            }
            if hi - lo <= 1e-9 * hi {
                0.0
            } else {
                m[e]
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An affine map x' = A d + b on D: exact M = |A|; the covered radius must equal the exact
    /// interval hull radius Σ_j |A_kj| ρ_j for any grid, one sample included.
    #[test]
    fn exact_m_gives_the_exact_hull_for_any_grid() {
        let a = [0.9, -0.3, 0.05, 0.2, 1.1, -0.4]; // 2 × 3
        let (n, d) = (2usize, 3usize);
        let centre = [1.0, -2.0, 0.0];
        let rho = [0.1, 0.05, 0.2];
        let m: Vec<f64> = a.iter().map(|v: &f64| v.abs()).collect();
        let f = |x: &[f64]| -> Vec<f64> {
            (0..n)
                .map(|k| (0..d).map(|j| a[k * d + j] * x[j]).sum::<f64>() + 0.5)
                .collect()
        };
        let lo: Vec<f64> = (0..d).map(|j| centre[j] - rho[j]).collect();
        let hi: Vec<f64> = (0..d).map(|j| centre[j] + rho[j]).collect();
        let nominal = f(&centre);
        let exact: Vec<f64> = (0..n)
            .map(|k| (0..d).map(|j| a[k * d + j].abs() * rho[j]).sum())
            .collect();
        for counts in [vec![1, 1, 1], vec![2, 1, 3], vec![4, 4, 4], vec![1, 5, 2]] {
            let g = CoverGrid::new(counts, &rho);
            let pts = g.samples(&lo, &hi);
            let succ: Vec<f64> = pts.chunks_exact(d).flat_map(f).collect();
            let lam = cover_radius(&succ, &nominal, &padding(&m, n, &g.half_spacing));
            for k in 0..n {
                assert!(
                    (lam[k] - exact[k]).abs() < 1e-12,
                    "{:?}: {lam:?} vs {exact:?}",
                    g.counts
                );
            }
            // the neighbour check recovers M exactly where the grid has neighbours
            let s = neighbour_slopes(&g, &pts, &succ, n);
            for k in 0..n {
                for j in 0..d {
                    if g.counts[j] > 1 {
                        assert!((s[k * d + j] - m[k * d + j]).abs() < 1e-9);
                    }
                }
            }
        }
    }

    #[test]
    fn a_too_small_m_is_caught_by_the_neighbour_check() {
        let g = CoverGrid::new(vec![3, 1], &[0.1, 0.0]);
        let pts = g.samples(&[0.0, 0.0], &[0.2, 0.0]);
        let succ: Vec<f64> = pts.chunks_exact(2).map(|p| 2.0 * p[0]).collect();
        let s = neighbour_slopes(&g, &pts, &succ, 1);
        let m_claimed = 1.5;
        assert!(
            s[0] > m_claimed,
            "slope {} must refute M = {m_claimed}",
            s[0]
        );
        let r = refute(&g, &pts, &succ, 1, &[m_claimed, 0.0]).expect("refuted");
        assert_eq!((r.k, r.j), (0, 0));
        assert!((r.slope - 2.0).abs() < 1e-12 && r.m == m_claimed);
        assert!((r.points[1][0] - r.points[0][0]).abs() > 0.0);
        // the true M (and anything above it) is not refuted, rounding included
        assert!(refute(&g, &pts, &succ, 1, &[2.0, 0.0]).is_none());
    }

    #[test]
    fn constant_slopes_buy_nothing_from_more_points() {
        let m = [1.0, 2.0];
        // entry 0 constant over batches (affine), entry 1 varies
        let maxima = [1.0, 1.5, 1.0, 2.0, 1.0, 1.8];
        assert_eq!(grid_weights(&m, &maxima), vec![0.0, 2.0]);
    }

    #[test]
    fn the_grid_spends_points_where_they_buy_padding() {
        // coordinate 0 matters a lot, coordinate 1 not at all
        let m = [1.0, 0.0];
        let g = choose_grid(&m, 1, &[0.1, 0.3], &[0.1], 0.2, 1000);
        assert_eq!(
            g.counts[1], 1,
            "no points where they buy nothing: {:?}",
            g.counts
        );
        assert_eq!(g.counts[0], 5);
        let pad = padding(&m, 1, &g.half_spacing);
        assert!(pad[0] <= 0.2 * 0.1 + 1e-15);
        // a cap on the points is honoured
        let g = choose_grid(&m, 1, &[0.1, 0.3], &[0.1], 0.001, 16);
        assert!(g.points() <= 16);
    }
}
