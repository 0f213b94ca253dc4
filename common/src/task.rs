//! What a worker needs to compute growth bounds: the sampling parameters of a run, and the
//! deterministic sample points of a (cell, input) pair.

use crate::cover::CoverGrid;
use crate::grid::Grid;
use crate::growth::{GrowthBound, GrowthParams};
use crate::rng::{self, Stream};
use serde::{Deserialize, Serialize};

/// Sample points a simulator regenerates from their keys (docs/protocol.md, "Sample generator").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyedBlock {
    /// Generator stream (1 = nominal samples).
    pub stream: u64,
    /// Cell id.
    pub cell: u64,
    /// Input index.
    pub input: u64,
    /// First sample index.
    pub start: u64,
    /// Number of samples.
    pub count: u64,
    /// Lower corner of the sample space (state coordinates, then disturbance).
    pub lo: Vec<f64>,
    /// Upper corner.
    pub hi: Vec<f64>,
    /// The input applied.
    pub u: Vec<f64>,
    /// Explicit (x, w) points simulated after the keyed ones (e.g. the nominal point).
    pub extra: Vec<f64>,
}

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

    /// The sample space of a pair: `cell × W`, lower and upper corners (state coordinates, then
    /// disturbance).
    pub fn sample_box(&self, cell: usize) -> (Vec<f64>, Vec<f64>) {
        let b = self.grid.cell_box(cell);
        let (mut lo, mut hi) = (b.lo, b.hi);
        lo.extend(self.w_bar.iter().map(|w| 0.0 - w));
        hi.extend(self.w_bar.iter().copied());
        (lo, hi)
    }

    /// The keyed draws of a pair's samples, in order, as `(stream, count)`: the pairwise bound's
    /// `N/2` first draws then `N/2` second draws, otherwise `N` nominal samples. Under the covering
    /// guarantee the samples are the cover grid's points, not keyed: no draws. The one place the
    /// keys of a pair's samples are decided (the worker's requests, its recording and
    /// [`SamplingParams::samples_of`] follow it).
    pub fn draws(&self) -> Vec<(Stream, u64)> {
        if self.cover.is_some() {
            Vec::new()
        } else if self.pairwise {
            vec![
                (Stream::PairFirst, self.samples / 2),
                (Stream::PairSecond, self.samples / 2),
            ]
        } else {
            vec![(Stream::Nominal, self.samples)]
        }
    }

    /// The stream a recording names for a pair's sample block: [`crate::cover::GRID_STREAM`]
    /// under the covering guarantee, else the first draw's.
    pub fn recorded_stream(&self) -> u32 {
        match self.draws().first() {
            Some(&(stream, _)) => stream as u32,
            None => crate::cover::GRID_STREAM,
        }
    }

    /// The keyed blocks that ask a simulator for a pair's samples and its nominal successor
    /// (docs/protocol.md, "Sample generator"): one block per draw over `cell × W`, the nominal
    /// point (cell centre, w = 0) as the last block's explicit point. Not for the covering
    /// guarantee, whose points are sent explicitly.
    pub fn keyed_blocks(&self, cell: u32, input: u32) -> Vec<KeyedBlock> {
        let (lo, hi) = self.sample_box(cell as usize);
        let draws = self.draws();
        draws
            .iter()
            .enumerate()
            .map(|(i, &(stream, count))| KeyedBlock {
                stream: stream as u64,
                cell: cell as u64,
                input: input as u64,
                start: 0,
                count,
                lo: lo.clone(),
                hi: hi.clone(),
                u: self.inputs[input as usize].clone(),
                extra: if i + 1 == draws.len() {
                    let mut x = self.grid.center_vec(cell as usize);
                    x.extend(std::iter::repeat_n(0.0, self.n_w()));
                    x
                } else {
                    Vec::new()
                },
            })
            .collect()
    }

    /// Fills `xs` (N x n) and `ws` (N x n_w) with the samples of pair (cell, input): the draws of
    /// [`SamplingParams::draws`], sample k of a draw being `key(seed, stream, cell, input, k)`,
    /// coordinates 0..n in the cell box, n..n+n_w in W = [-w̄, w̄]. Under the covering guarantee
    /// the samples are the points of the cover grid over `cell × W` instead
    /// ([`CoverGrid::samples`]).
    pub fn samples_of(&self, cell: usize, input: usize, xs: &mut Vec<f64>, ws: &mut Vec<f64>) {
        let n = self.n();
        let nw = self.n_w();
        let (lo, hi) = self.sample_box(cell);
        xs.clear();
        ws.clear();
        if let Some(g) = &self.cover {
            for p in g.samples(&lo, &hi).chunks_exact(n + nw) {
                xs.extend_from_slice(&p[..n]);
                ws.extend_from_slice(&p[n..]);
            }
            return;
        }
        let draws = self.draws();
        let total = draws.iter().map(|d| d.1 as usize).sum::<usize>();
        // room for the nominal point a caller may append
        xs.reserve((total + 1) * n);
        ws.reserve((total + 1) * nw);
        xs.resize(total * n, 0.0);
        ws.resize(total * nw, 0.0);
        let mut i = 0;
        for &(stream, count) in &draws {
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
