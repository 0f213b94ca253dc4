//! Lipschitz-constant estimation (the paper's Algorithm 2): batch maxima of slopes between nearby
//! pairs, a three-parameter reverse-Weibull fit by maximum likelihood, and the location parameter
//! as the estimate — never below the largest observed slope.
//!
//! Reverse Weibull: `G(s) = exp(-((a - s)/b)^c)` for `s < a`. For fixed location `a` the MLE of
//! `(b, c)` is the two-parameter Weibull MLE of `y = a - s`; the location maximises the profile
//! likelihood. For shape `c <= 1` the likelihood has no interior maximum (it grows without bound
//! as `a` approaches the largest observation): then the estimate is the largest observation and the
//! fit says so ([`FitKind::Boundary`]). When all batch maxima coincide (a diagonal map reaches its
//! supremum on a set of positive probability) the estimate is that common value
//! ([`FitKind::Degenerate`]).

use crate::rng::{self, Stream};
use serde::{Deserialize, Serialize};

/// How the fit ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FitKind {
    /// An interior maximum of the likelihood (shape > 1).
    Interior,
    /// No interior maximum (shape <= 1): estimate = largest observation.
    Boundary,
    /// All batch maxima (nearly) equal: estimate = their value.
    Degenerate,
}

/// A reverse-Weibull fit to batch maxima.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WeibullFit {
    /// Location a (upper end of the support).
    pub location: f64,
    /// Scale b.
    pub scale: f64,
    /// Shape c.
    pub shape: f64,
    /// Log-likelihood at the fit.
    pub log_likelihood: f64,
    /// Largest observation.
    pub max_observed: f64,
    /// Number of observations.
    pub samples: usize,
    /// How the fit ended.
    pub kind: FitKind,
    /// The estimate: `max(location, max_observed)`.
    pub estimate: f64,
}

/// Two-parameter Weibull MLE of positive data `y`: returns (scale, shape, log-likelihood).
fn weibull2_mle(y: &[f64]) -> (f64, f64, f64) {
    let n = y.len() as f64;
    let ymax = y.iter().cloned().fold(0.0, f64::max);
    // work on t = y / ymax in (0, 1] for numerical range
    let lt: Vec<f64> = y.iter().map(|v| (v / ymax).ln()).collect();
    let mean_lt = lt.iter().sum::<f64>() / n;
    // g(c) = sum t^c ln t / sum t^c - 1/c - mean ln t, increasing in c
    let g = |c: f64| {
        let (mut s0, mut s1) = (0.0, 0.0);
        for &l in &lt {
            let w = (c * l).exp();
            s0 += w;
            s1 += w * l;
        }
        s1 / s0 - 1.0 / c - mean_lt
    };
    let (mut lo, mut hi) = (1e-3, 1.0);
    while g(hi) < 0.0 && hi < 1e4 {
        lo = hi;
        hi *= 2.0;
    }
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if g(mid) < 0.0 {
            lo = mid
        } else {
            hi = mid
        }
    }
    let c = 0.5 * (lo + hi);
    let mean_tc = lt.iter().map(|l| (c * l).exp()).sum::<f64>() / n;
    let b = ymax * mean_tc.powf(1.0 / c);
    let sum_ly: f64 = y.iter().map(|v| v.ln()).sum();
    let ll = n * c.ln() - n * c * b.ln() + (c - 1.0) * sum_ly - n;
    (b, c, ll)
}

/// Fits a reverse Weibull to the batch maxima `gamma` by maximum likelihood.
pub fn fit_reverse_weibull(gamma: &[f64]) -> WeibullFit {
    let n = gamma.len();
    let max = gamma.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let min = gamma.iter().cloned().fold(f64::INFINITY, f64::min);
    let spread = max - min;
    let degenerate = WeibullFit {
        location: max,
        scale: 0.0,
        shape: f64::INFINITY,
        log_likelihood: f64::NAN,
        max_observed: max,
        samples: n,
        kind: FitKind::Degenerate,
        estimate: max,
    };
    // a point mass at the supremum (e.g. a diagonal map): at least half of the maxima equal it
    let at_max = gamma
        .iter()
        .filter(|&&g| max - g <= 1e-9 * max.abs())
        .count();
    if n < 3
        || spread.partial_cmp(&(1e-12 * max.abs().max(1e-300))) != Some(std::cmp::Ordering::Greater)
        || 2 * at_max >= n
    {
        return degenerate;
    }
    // distinct values: with ties at the maximum the offset of a above max matters little
    let prof = |off: f64| -> (f64, f64, f64) {
        let a = max + off;
        let y: Vec<f64> = gamma.iter().map(|s| a - s).collect();
        weibull2_mle(&y)
    };
    // log-spaced grid of offsets above the maximum, then golden-section refinement
    let lo_exp = (spread * 1e-8).ln();
    let hi_exp = (spread * 20.0).ln();
    let steps = 80;
    let mut best = (f64::NEG_INFINITY, 0usize);
    let mut vals = Vec::with_capacity(steps + 1);
    for k in 0..=steps {
        let off = (lo_exp + (hi_exp - lo_exp) * k as f64 / steps as f64).exp();
        let (_, _, ll) = prof(off);
        vals.push(ll);
        if ll > best.0 {
            best = (ll, k);
        }
    }
    let at = |k: usize| (lo_exp + (hi_exp - lo_exp) * k as f64 / steps as f64).exp();
    if best.1 == 0 {
        // likelihood grows towards a = max: no interior maximum (shape <= 1)
        let (b, c, ll) = prof(at(0));
        return WeibullFit {
            location: max,
            scale: b,
            shape: c,
            log_likelihood: ll,
            max_observed: max,
            samples: n,
            kind: FitKind::Boundary,
            estimate: max,
        };
    }
    // golden section on log offset in the bracket around the best grid point
    let k = best.1;
    let (mut a, mut b) = (at(k - 1).ln(), at((k + 1).min(steps)).ln());
    let phi = 0.5 * (5f64.sqrt() - 1.0);
    let f = |lx: f64| prof(lx.exp()).2;
    let mut x1 = b - phi * (b - a);
    let mut x2 = a + phi * (b - a);
    let (mut f1, mut f2) = (f(x1), f(x2));
    for _ in 0..100 {
        if f1 < f2 {
            a = x1;
            x1 = x2;
            f1 = f2;
            x2 = a + phi * (b - a);
            f2 = f(x2);
        } else {
            b = x2;
            x2 = x1;
            f2 = f1;
            x1 = b - phi * (b - a);
            f1 = f(x1);
        }
    }
    let off = (0.5 * (a + b)).exp();
    let (scale, shape, ll) = prof(off);
    let location = max + off;
    let kind = if shape <= 1.0 {
        FitKind::Boundary
    } else {
        FitKind::Interior
    };
    let estimate = if kind == FitKind::Boundary {
        max
    } else {
        location.max(max)
    };
    WeibullFit {
        location: if kind == FitKind::Boundary {
            max
        } else {
            location
        },
        scale,
        shape,
        log_likelihood: ll,
        max_observed: max,
        samples: n,
        kind,
        estimate,
    }
}

/// Parameters of Algorithm 2.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LipschitzParams {
    /// Batches m (default 1000, as the authors' script).
    pub batches: usize,
    /// Pairs per batch n (default 100).
    pub pairs_per_batch: usize,
    /// Pair distance bound delta (infinity norm over (x, w), absolute units).
    pub delta: f64,
}

/// The default delta: 1 % of the smallest positive side of X x W, so that pairs are local but
/// far above rounding noise.
pub fn default_delta(x_lb: &[f64], x_ub: &[f64], w_bar: &[f64]) -> f64 {
    let sides = x_lb
        .iter()
        .zip(x_ub)
        .map(|(l, u)| u - l)
        .chain(w_bar.iter().map(|w| 2.0 * w))
        .filter(|s| *s > 0.0);
    0.01 * sides.fold(f64::INFINITY, f64::min)
}

/// Generates pair `(batch, i)` of Algorithm 2 for input `input`: a base point uniform in
/// X x W and a second point within `delta` (infinity norm) of it, reflected back into the box
/// (clamped when a side is narrower than delta). Points are `(x, w)` concatenated.
#[allow(clippy::too_many_arguments)]
pub fn lipschitz_pair(
    seed: u64,
    input: u64,
    batch: u64,
    i: u64,
    pairs_per_batch: u64,
    lo: &[f64],
    hi: &[f64],
    delta: f64,
    p: &mut [f64],
    q: &mut [f64],
) {
    let idx = batch * pairs_per_batch + i;
    rng::point_in_box(
        rng::key(seed, Stream::LipschitzBase, 0, input, idx),
        lo,
        hi,
        p,
    );
    let k2 = rng::key(seed, Stream::LipschitzOffset, 0, input, idx);
    for j in 0..p.len() {
        if hi[j] <= lo[j] {
            q[j] = p[j];
            continue;
        }
        let off = (2.0 * rng::unit(rng::word(k2, j as u64)) - 1.0) * delta;
        let mut v = p[j] + off;
        if v > hi[j] || v < lo[j] {
            v = p[j] - off;
        }
        q[j] = v.clamp(lo[j], hi[j]);
    }
}

/// The slope `||f(p) - f(q)||_inf / ||p - q||_inf`, or `None` when p = q.
pub fn slope(p: &[f64], q: &[f64], fp: &[f64], fq: &[f64]) -> Option<f64> {
    let dx = p
        .iter()
        .zip(q)
        .fold(0.0f64, |s, (a, b)| s.max((a - b).abs()));
    if dx == 0.0 {
        return None;
    }
    let df = fp
        .iter()
        .zip(fq)
        .fold(0.0f64, |s, (a, b)| s.max((a - b).abs()));
    Some(df / dx)
}

/// A Lipschitz-estimation job for one input (Algorithm 2 over X × W).
#[derive(Clone, Debug)]
pub struct LipschitzJob {
    /// Run seed.
    pub seed: u64,
    /// Input index (keys the generator).
    pub input_index: u64,
    /// The input point.
    pub input: Vec<f64>,
    /// Lower corner of X × W (state coordinates, then disturbance).
    pub lo: Vec<f64>,
    /// Upper corner of X × W.
    pub hi: Vec<f64>,
    /// State dimension.
    pub n: usize,
    /// Batches m.
    pub batches: usize,
    /// Pairs per batch.
    pub pairs_per_batch: usize,
    /// Pair distance δ (for `coordinate` jobs: the neighbour's offset as a fraction of each side).
    pub delta: f64,
    /// Single-coordinate slopes for the covering guarantee's M (each batch gives `n × D`
    /// maxima) instead of Algorithm 2's pairs (one maximum per batch).
    pub coordinate: bool,
}

impl LipschitzJob {
    /// Sample-space dimension D (state, then disturbance).
    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    /// Maxima per batch: 1 for Algorithm 2, `n × D` for coordinate slopes.
    pub fn width(&self) -> usize {
        if self.coordinate {
            self.n * self.dim()
        } else {
            1
        }
    }

    /// Points simulated per base point: 2 for a pair, `D + 1` for a base point and its
    /// neighbours.
    pub fn points_per_group(&self) -> usize {
        if self.coordinate {
            self.dim() + 1
        } else {
            2
        }
    }

    /// Simulations of the whole job.
    pub fn simulations(&self) -> u64 {
        (self.batches * self.pairs_per_batch * self.points_per_group()) as u64
    }
}

impl crate::protocol::LipschitzSpec {
    /// The estimation job of input `input_index` (the point `input`) of a run with seed `seed`
    /// and state dimension `n`: the one way every role builds it from the wire's spec.
    pub fn job(&self, seed: u64, input_index: u64, input: &[f64], n: usize) -> LipschitzJob {
        LipschitzJob {
            seed,
            input_index,
            input: input.to_vec(),
            lo: self.lo.clone(),
            hi: self.hi.clone(),
            n,
            batches: self.batches as usize,
            pairs_per_batch: self.pairs_per_batch as usize,
            delta: self.delta,
            coordinate: self.coordinate,
        }
    }
}

/// The maxima of one batch from its points and successors: Algorithm 2's largest slope, or the
/// `n × D` largest single-coordinate slopes of a `coordinate` job.
pub fn batch_maxima(job: &LipschitzJob, pts: &[f64], succ: &[f64]) -> Vec<f64> {
    if job.coordinate {
        coordinate_batch_max(job, pts, succ)
    } else {
        vec![lipschitz_batch_max(job, pts, succ)]
    }
}

/// The points of batch `b` of a Lipschitz job: `(xs, us, ws, points)`; `points` are the (x, w)
/// concatenations. Algorithm 2: the two points of pair i at positions 2i and 2i+1. Coordinate
/// jobs: base point i at `i (D + 1)`, followed by its neighbour in each coordinate.
pub fn lipschitz_points(job: &LipschitzJob, b: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    if job.coordinate {
        return coordinate_points(job, b);
    }
    let d = job.lo.len();
    let n = job.n;
    let np = job.pairs_per_batch;
    let mut xs = Vec::with_capacity(2 * np * n);
    let mut ws = Vec::with_capacity(2 * np * (d - n));
    let mut pts = Vec::with_capacity(2 * np * d);
    let (mut p, mut q) = (vec![0.0; d], vec![0.0; d]);
    for i in 0..np {
        lipschitz_pair(
            job.seed,
            job.input_index,
            b as u64,
            i as u64,
            np as u64,
            &job.lo,
            &job.hi,
            job.delta,
            &mut p,
            &mut q,
        );
        for v in [&p, &q] {
            xs.extend_from_slice(&v[..n]);
            ws.extend_from_slice(&v[n..]);
            pts.extend_from_slice(v);
        }
    }
    let us: Vec<f64> = (0..2 * np)
        .flat_map(|_| job.input.iter().copied())
        .collect();
    (xs, us, ws, pts)
}

/// The largest slope of a batch from its points and successors over the pairs whose successors
/// are all finite; NaN when no pair of the batch has finite successors (the batch says nothing),
/// infinite when a slope overflows.
pub fn lipschitz_batch_max(job: &LipschitzJob, pts: &[f64], succ: &[f64]) -> f64 {
    let d = job.lo.len();
    let n = job.n;
    let mut mx = 0.0f64;
    let mut informative = false;
    for i in 0..job.pairs_per_batch {
        let (a, b2) = (2 * i, 2 * i + 1);
        // a pair with a non-finite successor carries no slope (f64::max would ignore a NaN
        // difference and report a slope of 0): it is skipped, and a batch of such pairs only
        // has no maximum
        let fa = &succ[a * n..(a + 1) * n];
        let fb = &succ[b2 * n..(b2 + 1) * n];
        if fa.iter().chain(fb).any(|v| !v.is_finite()) {
            continue;
        }
        informative = true;
        if let Some(s) = slope(
            &pts[a * d..(a + 1) * d],
            &pts[b2 * d..(b2 + 1) * d],
            &succ[a * n..(a + 1) * n],
            &succ[b2 * n..(b2 + 1) * n],
        ) {
            mx = if s.is_finite() {
                mx.max(s)
            } else {
                f64::INFINITY
            };
        }
    }
    if informative {
        mx
    } else {
        f64::NAN
    }
}

/// The points of batch `b` of a coordinate job: per base point (uniform in `lo..hi`, keyed by
/// stream `CoordinateSlope`), the point itself and one neighbour per coordinate j that differs in
/// j only, by an offset of magnitude uniform in `[delta/2, delta]·side_j` and random sign
/// (reflected to stay inside the box).
fn coordinate_points(job: &LipschitzJob, b: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    use crate::rng::{key, point_in_box, unit, word, Stream};
    let d = job.dim();
    let n = job.n;
    let np = job.pairs_per_batch;
    let mut xs = Vec::with_capacity(np * (d + 1) * n);
    let mut ws = Vec::with_capacity(np * (d + 1) * (d - n));
    let mut pts = Vec::with_capacity(np * (d + 1) * d);
    let mut base = vec![0.0; d];
    for i in 0..np {
        let k0 = key(
            job.seed,
            Stream::CoordinateSlope,
            0,
            job.input_index,
            (b * np + i) as u64,
        );
        point_in_box(k0, &job.lo, &job.hi, &mut base);
        for pt in 0..=d {
            let mut q = base.clone();
            if pt > 0 {
                let j = pt - 1;
                let side = job.hi[j] - job.lo[j];
                if side > 0.0 {
                    // magnitude in [delta/2, delta]·side: tiny offsets would turn rounding into slope
                    let t = 2.0 * unit(word(k0, (d + j) as u64)) - 1.0;
                    let off = t.signum() * (0.5 + 0.5 * t.abs()) * job.delta * side;
                    let mut v = base[j] + off;
                    if v > job.hi[j] || v < job.lo[j] {
                        v = base[j] - off;
                    }
                    q[j] = v.clamp(job.lo[j], job.hi[j]);
                }
            }
            xs.extend_from_slice(&q[..n]);
            ws.extend_from_slice(&q[n..]);
            pts.extend_from_slice(&q);
        }
    }
    let us: Vec<f64> = (0..np * (d + 1))
        .flat_map(|_| job.input.iter().copied())
        .collect();
    (xs, us, ws, pts)
}

/// The `n × D` largest single-coordinate slopes of a coordinate batch (row k: successor
/// coordinate, column j: state then disturbance coordinate; zero-width columns stay 0; a
/// non-finite successor makes its entries infinite).
pub fn coordinate_batch_max(job: &LipschitzJob, pts: &[f64], succ: &[f64]) -> Vec<f64> {
    let d = job.dim();
    let n = job.n;
    let mut mx = vec![0.0f64; n * d];
    for i in 0..job.pairs_per_batch {
        let b0 = i * (d + 1);
        for j in 0..d {
            let gap = (pts[(b0 + 1 + j) * d + j] - pts[b0 * d + j]).abs();
            if gap <= 0.0 {
                continue;
            }
            for k in 0..n {
                let s = (succ[(b0 + 1 + j) * n + k] - succ[b0 * n + k]).abs() / gap;
                mx[k * d + j] = if s.is_finite() {
                    mx[k * d + j].max(s)
                } else {
                    f64::INFINITY
                };
            }
        }
    }
    mx
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A job of `pairs` pairs on [0, 1]² (no disturbance), the map x ↦ 2x (slope 2 exactly).
    fn doubling(pairs: usize) -> (LipschitzJob, Vec<f64>, Vec<f64>) {
        let spec = crate::protocol::LipschitzSpec {
            lo: vec![0.0, 0.0],
            hi: vec![1.0, 1.0],
            batches: 1,
            pairs_per_batch: pairs as u32,
            delta: 0.01,
            coordinate: false,
        };
        let job = spec.job(7, 0, &[0.0], 2);
        let (xs, _, _, pts) = lipschitz_points(&job, 0);
        let succ: Vec<f64> = xs.iter().map(|x| 2.0 * x).collect();
        (job, pts, succ)
    }

    #[test]
    fn a_pair_with_a_non_finite_successor_is_skipped_and_a_batch_of_them_has_no_maximum() {
        let (job, pts, succ) = doubling(4);
        let m = lipschitz_batch_max(&job, &pts, &succ);
        assert!((m - 2.0).abs() < 1e-9, "{m}");
        // one NaN coordinate in every pair but the last: the slope comes from the last pair alone,
        // never from the finite coordinate of a broken successor (f64::max would ignore the NaN)
        let mut some = succ.clone();
        for i in 0..3 {
            some[(2 * i) * 2] = f64::NAN;
        }
        let m = lipschitz_batch_max(&job, &pts, &some);
        assert!((m - 2.0).abs() < 1e-9, "{m}");
        // every successor NaN: the batch says nothing (it used to give a slope of 0, so L = 0)
        let all = vec![f64::NAN; succ.len()];
        assert!(lipschitz_batch_max(&job, &pts, &all).is_nan());
        // an infinite successor is no slope either
        let mut inf = succ.clone();
        inf[0] = f64::INFINITY;
        let m = lipschitz_batch_max(&job, &pts, &inf);
        assert!((m - 2.0).abs() < 1e-9, "{m}");
    }

    fn rw_sample(a: f64, b: f64, c: f64, u: f64) -> f64 {
        // inverse CDF of G(s) = exp(-((a-s)/b)^c): s = a - b (-ln u)^(1/c)
        a - b * (-u.ln()).powf(1.0 / c)
    }

    #[test]
    fn recovers_known_location() {
        for (seed, &(a, b, c)) in [
            (2.0, 0.5, 3.0),
            (1.028, 0.05, 2.5),
            (10.0, 0.5, 3.0),
            (0.5, 0.02, 2.2),
        ]
        .iter()
        .enumerate()
        {
            let data: Vec<f64> = (0..1000u64)
                .map(|i| {
                    let u = rng::unit(rng::word(
                        rng::key(seed as u64, Stream::Nominal, 0, 0, i),
                        0,
                    ));
                    rw_sample(a, b, c, u.max(1e-300))
                })
                .collect();
            let fit = fit_reverse_weibull(&data);
            assert!(
                (fit.estimate - a).abs() / a < 0.01,
                "a={a} b={b} c={c}: fit {fit:?}"
            );
            assert!(fit.estimate >= fit.max_observed);
            assert_eq!(fit.kind, FitKind::Interior);
            assert!((fit.shape - c).abs() / c < 0.3, "shape {}", fit.shape);
        }
    }

    #[test]
    fn degenerate_data_gives_a_sound_answer() {
        let data = vec![0.95; 1000];
        let fit = fit_reverse_weibull(&data);
        assert_eq!(fit.kind, FitKind::Degenerate);
        assert_eq!(fit.estimate, 0.95);
        let mut data = vec![0.95; 999];
        data.push(0.9);
        let fit = fit_reverse_weibull(&data);
        assert!(fit.estimate >= 0.95);
    }

    #[test]
    fn shape_below_one_is_handled() {
        // c = 0.7: density unbounded at a; the estimate must stay >= max observed
        let data: Vec<f64> = (0..1000u64)
            .map(|i| {
                rw_sample(
                    1.0,
                    0.2,
                    0.7,
                    rng::unit(rng::word(rng::key(9, Stream::Nominal, 0, 0, i), 0)).max(1e-300),
                )
            })
            .collect();
        let fit = fit_reverse_weibull(&data);
        let mx = data.iter().cloned().fold(f64::MIN, f64::max);
        assert!(fit.estimate >= mx);
        assert!(fit.estimate <= 1.0 + 1e-6);
    }

    #[test]
    fn pairs_stay_in_the_box_and_within_delta() {
        let lo = [0.0, 0.0, -0.1];
        let hi = [1.0, 1.0, 0.1];
        let (mut p, mut q) = ([0.0; 3], [0.0; 3]);
        for i in 0..1000 {
            lipschitz_pair(1, 0, 0, i, 100, &lo, &hi, 0.05, &mut p, &mut q);
            for j in 0..3 {
                assert!(q[j] >= lo[j] && q[j] <= hi[j]);
                assert!((p[j] - q[j]).abs() <= 0.05 + 1e-15);
            }
        }
    }
}
