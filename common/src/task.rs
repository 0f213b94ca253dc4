//! What a worker needs to compute growth bounds: the sampling parameters of a run, and the
//! deterministic sample points of a (cell, input) pair.

use crate::cover::CoverGrid;
use crate::grid::Grid;
use crate::growth::{GrowthBound, GrowthParams};
use crate::rng::{self, Stream};
use serde::{Deserialize, Serialize};

/// Everything needed to sample and bound any (cell, input) pair of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplingParams {
    /// Run seed.
    pub seed: u64,
    /// State grid.
    pub grid: Grid,
    /// Input points (one vector per input).
    pub inputs: Vec<Vec<f64>>,
    /// Disturbance bound w̄ (its length is the disturbance dimension).
    pub w_bar: Vec<f64>,
    /// Samples N per pair.
    pub samples: u64,
    /// Growth-bound parameters per input (γ and L differ per input).
    pub growth: Vec<GrowthParams>,
    /// The covering guarantee's sample grid over `cell × W` (then `samples` is its number of
    /// points); `None`: random samples, the scenario guarantee.
    pub cover: Option<CoverGrid>,
    /// The pairwise growth bound of refinement (§5): the samples are `samples / 2` independent
    /// pairs, all first draws (stream 2) and then all second draws (stream 3).
    pub pairwise: bool,
}

impl SamplingParams {
    /// State dimension.
    pub fn n(&self) -> usize {
        self.grid.dim()
    }

    /// Disturbance dimension.
    pub fn n_w(&self) -> usize {
        self.w_bar.len()
    }

    /// Fills `xs` (N x n) and `ws` (N x n_w) with the samples of pair (cell, input):
    /// sample k is `key(seed, Nominal, cell, input, k)`, coordinates 0..n in the cell box,
    /// n..n+n_w in W = [-w̄, w̄]. Under the covering guarantee the samples are the points of the
    /// cover grid over `cell × W` instead ([`CoverGrid::samples`]).
    pub fn samples_of(&self, cell: usize, input: usize, xs: &mut Vec<f64>, ws: &mut Vec<f64>) {
        let n = self.n();
        let nw = self.n_w();
        let b = self.grid.cell_box(cell);
        let mut lo = b.lo.clone();
        let mut hi = b.hi.clone();
        lo.extend(self.w_bar.iter().map(|w| 0.0 - w));
        hi.extend(self.w_bar.iter().copied());
        xs.clear();
        ws.clear();
        if let Some(g) = &self.cover {
            for p in g.samples(&lo, &hi).chunks_exact(n + nw) {
                xs.extend_from_slice(&p[..n]);
                ws.extend_from_slice(&p[n..]);
            }
            return;
        }
        let draws: &[(Stream, u64)] = if self.pairwise {
            &[
                (Stream::PairFirst, self.samples / 2),
                (Stream::PairSecond, self.samples / 2),
            ]
        } else {
            &[(Stream::Nominal, self.samples)]
        };
        let total = draws.iter().map(|d| d.1 as usize).sum::<usize>();
        // room for the nominal point a caller may append
        xs.reserve((total + 1) * n);
        ws.reserve((total + 1) * nw);
        xs.resize(total * n, 0.0);
        ws.resize(total * nw, 0.0);
        let mut i = 0;
        for &(stream, count) in draws {
            let pre = rng::prefix(self.seed, stream, cell as u64, input as u64);
            for k in 0..count {
                // rng::point_in_box of (x, w), written in place
                let key = rng::key_at(pre, k);
                for (j, v) in xs[i * n..(i + 1) * n].iter_mut().enumerate() {
                    *v = rng::coordinate(key, j, lo[j], hi[j]);
                }
                for (j, v) in ws[i * nw..(i + 1) * nw].iter_mut().enumerate() {
                    *v = rng::coordinate(key, n + j, lo[n + j], hi[n + j]);
                }
                i += 1;
            }
        }
    }
}

/// The growth bound of one pair as a worker returns it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairResult {
    /// Cell id.
    pub cell: u32,
    /// Input index.
    pub input: u32,
    /// The bound.
    pub bound: GrowthBound,
}
