//! The finite abstraction: per (cell, input) a status and the post as a box of cell indices
//! (two corners), never explicit transition lists.

use crate::grid::{Grid, GridConvention};
use crate::growth::PairStatus;
use serde::{Deserialize, Serialize};

/// The abstraction of a run. Pair `p = cell * n_u + input`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Abstraction {
    /// State dimension.
    pub dim: usize,
    /// Number of cells.
    pub n_x: usize,
    /// Number of inputs.
    pub n_u: usize,
    /// Cells per dimension.
    pub n: Vec<u32>,
    /// Status per pair.
    pub status: Vec<PairStatus>,
    /// Lower corner (cell indices) of each pair's post, `dim` entries per pair.
    pub post_lo: Vec<u32>,
    /// Upper corner (inclusive).
    pub post_hi: Vec<u32>,
}

impl Abstraction {
    /// An abstraction with every pair out of domain (to be filled).
    pub fn new(grid: &Grid, n_u: usize) -> Abstraction {
        let n_x = grid.len();
        let dim = grid.dim();
        Abstraction {
            dim,
            n_x,
            n_u,
            n: grid.n.clone(),
            status: vec![PairStatus::OutOfDomain; n_x * n_u],
            post_lo: vec![0; n_x * n_u * dim],
            post_hi: vec![0; n_x * n_u * dim],
        }
    }

    /// Whether pair p has a valid post.
    #[inline]
    pub fn valid(&self, p: usize) -> bool {
        self.status[p] == PairStatus::Valid
    }

    /// Post corners of pair p.
    #[inline]
    pub fn post(&self, p: usize) -> (&[u32], &[u32]) {
        let d = self.dim;
        (
            &self.post_lo[p * d..(p + 1) * d],
            &self.post_hi[p * d..(p + 1) * d],
        )
    }

    /// Number of cells in the post of pair p.
    pub fn post_volume(&self, p: usize) -> u64 {
        let (lo, hi) = self.post(p);
        lo.iter().zip(hi).map(|(l, h)| (h - l + 1) as u64).product()
    }

    /// Sets pair p.
    pub fn set(&mut self, p: usize, status: PairStatus, lo: &[u32], hi: &[u32]) {
        let d = self.dim;
        self.status[p] = status;
        self.post_lo[p * d..(p + 1) * d].copy_from_slice(lo);
        self.post_hi[p * d..(p + 1) * d].copy_from_slice(hi);
    }

    /// Number of valid pairs.
    pub fn valid_pairs(&self) -> usize {
        self.status
            .iter()
            .filter(|s| **s == PairStatus::Valid)
            .count()
    }

    /// Number of explicit transitions the posts stand for (sum of post volumes of valid pairs).
    pub fn transitions(&self) -> u64 {
        (0..self.status.len())
            .filter(|&p| self.valid(p))
            .map(|p| self.post_volume(p))
            .sum()
    }

    /// Calls `f(cell)` for every cell of the post of pair p.
    pub fn for_each_post_cell(&self, p: usize, strides: &[u64], mut f: impl FnMut(usize)) {
        let (lo, hi) = self.post(p);
        let d = self.dim;
        let mut idx: Vec<u32> = lo.to_vec();
        loop {
            let id: u64 = idx.iter().zip(strides).map(|(&i, &s)| i as u64 * s).sum();
            f(id as usize);
            let mut k = 0;
            loop {
                if k == d {
                    return;
                }
                if idx[k] < hi[k] {
                    idx[k] += 1;
                    break;
                }
                idx[k] = lo[k];
                k += 1;
            }
        }
    }
}

/// The cells a post box `[center - radius, center + radius]` meets, or `None` when it leaves
/// the domain:
/// - `tile` grids: the post must lie inside X = [lb, ub] (closed);
/// - `scots` grids: SCOTS's rule, out when it reaches `first - eta/2` or `last + eta/2`.
pub fn post_cells(
    grid: &Grid,
    center: &[f64],
    radius: &[f64],
    lo: &mut [u32],
    hi: &mut [u32],
) -> bool {
    let d = grid.dim();
    let mut plo = vec![0.0; d];
    let mut phi = vec![0.0; d];
    for k in 0..d {
        plo[k] = center[k] - radius[k];
        phi[k] = center[k] + radius[k];
        if !(plo[k].is_finite() && phi[k].is_finite()) {
            return false;
        }
        match grid.convention {
            GridConvention::Tile => {
                if plo[k] < grid.lb[k] || phi[k] > grid.ub[k] {
                    return false;
                }
            }
            GridConvention::Scots => {
                let first = grid.first[k] - 0.5 * grid.eta[k];
                let last = grid.first[k] + (grid.n[k] as f64 - 0.5) * grid.eta[k];
                if plo[k] <= first || phi[k] >= last {
                    return false;
                }
            }
        }
    }
    grid.cells_meeting(&plo, &phi, lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn posts_and_domain() {
        let g = Grid::new(GridConvention::Tile, &[0.0, 0.0], &[1.0, 1.0], &[0.1, 0.1]).unwrap();
        let (mut lo, mut hi) = ([0u32; 2], [0u32; 2]);
        assert!(post_cells(
            &g,
            &[0.55, 0.55],
            &[0.05, 0.01],
            &mut lo,
            &mut hi
        ));
        assert_eq!((lo, hi), ([4, 5], [6, 5]));
        assert!(!post_cells(
            &g,
            &[0.98, 0.5],
            &[0.05, 0.01],
            &mut lo,
            &mut hi
        ));
        let mut a = Abstraction::new(&g, 2);
        a.set(3, PairStatus::Valid, &[4, 5], &[6, 5]);
        assert_eq!(a.post_volume(3), 3);
        let mut cells = vec![];
        a.for_each_post_cell(3, &[1, 10], |c| cells.push(c));
        assert_eq!(cells, vec![54, 55, 56]);
        assert_eq!(a.valid_pairs(), 1);
        assert_eq!(a.transitions(), 3);
    }
}
