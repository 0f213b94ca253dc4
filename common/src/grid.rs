//! Axis-aligned boxes and uniform grids.
//!
//! Two state-grid conventions exist (docs/design.md, "Grid"):
//! - [`GridConvention::Tile`] (default): cells start at `lb`; `n_i = ceil((ub_i-lb_i)/eta_i - 1e-9)`,
//!   centres `lb_i + (k+1/2) eta_i`. When `eta` does not divide the range the last cell reaches past `ub`.
//! - [`GridConvention::Scots`]: SCOTS v0.2 `UniformGrid`: grid points are integer multiples of `eta`
//!   inside `[lb, ub]`, with SCOTS's own floating-point rounding, so that SCOTS users get
//!   cell-for-cell identical grids.
//!
//! Cell ids are `sum_k idx_k * prod_{j<k} n_j` (dimension 0 fastest), as in SCOTS.

use serde::{Deserialize, Serialize};

/// A closed axis-aligned box `[lo, hi]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    /// Lower corner.
    pub lo: Vec<f64>,
    /// Upper corner.
    pub hi: Vec<f64>,
}

impl Aabb {
    /// A box from its corners (no validation; see [`Aabb::validate`]).
    pub fn new(lo: Vec<f64>, hi: Vec<f64>) -> Self {
        Aabb { lo, hi }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    /// Checks matching dimensions, finite numbers and `lo <= hi`.
    pub fn validate(&self) -> Result<(), String> {
        if self.lo.len() != self.hi.len() {
            return Err(format!(
                "box corners have different dimensions ({} and {})",
                self.lo.len(),
                self.hi.len()
            ));
        }
        for (i, (l, h)) in self.lo.iter().zip(&self.hi).enumerate() {
            if !l.is_finite() || !h.is_finite() {
                return Err(format!("box bound {i} is not finite"));
            }
            if l > h {
                return Err(format!(
                    "box lower bound {l} exceeds upper bound {h} in dimension {i}"
                ));
            }
        }
        Ok(())
    }

    /// Whether the closed boxes share at least one point.
    pub fn meets(&self, other: &Aabb) -> bool {
        self.lo
            .iter()
            .zip(&self.hi)
            .zip(other.lo.iter().zip(&other.hi))
            .all(|((a0, a1), (b0, b1))| a0 <= b1 && b0 <= a1)
    }

    /// Whether `self` lies inside the closed box `other`.
    pub fn inside(&self, other: &Aabb) -> bool {
        self.lo
            .iter()
            .zip(&self.hi)
            .zip(other.lo.iter().zip(&other.hi))
            .all(|((a0, a1), (b0, b1))| a0 >= b0 && a1 <= b1)
    }

    /// Whether `self` lies inside `other` widened by `tol[k]` on both faces of dimension `k`.
    pub fn inside_within(&self, other: &Aabb, tol: &[f64]) -> bool {
        self.lo
            .iter()
            .zip(&self.hi)
            .zip(other.lo.iter().zip(&other.hi))
            .zip(tol)
            .all(|(((a0, a1), (b0, b1)), t)| *a0 >= b0 - t && *a1 <= b1 + t)
    }

    /// Whether the point lies in the closed box.
    pub fn contains(&self, x: &[f64]) -> bool {
        x.iter()
            .zip(self.lo.iter().zip(&self.hi))
            .all(|(v, (l, h))| *v >= *l && *v <= *h)
    }
}

/// How state cells are laid over `[lb, ub]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum GridConvention {
    /// Cells start at `lb` and tile the range (the last cell may reach past `ub`).
    #[default]
    Tile,
    /// SCOTS v0.2's `UniformGrid`: centres at integer multiples of `eta` inside `[lb, ub]`.
    Scots,
}

/// Errors building a grid.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GridError {
    /// Vectors of different lengths.
    #[error("grid vectors have different lengths: lb {lb}, ub {ub}, eta {eta}")]
    Dimension {
        /// length of lb
        lb: usize,
        /// length of ub
        ub: usize,
        /// length of eta
        eta: usize,
    },
    /// A non-positive or non-finite eta, or a reversed/non-finite bound.
    #[error("invalid grid in dimension {dim}: {reason}")]
    Invalid {
        /// dimension index
        dim: usize,
        /// what is wrong
        reason: String,
    },
    /// No grid point in some dimension.
    #[error("the grid has no point in dimension {dim} (lb {lb}, ub {ub}, eta {eta})")]
    Empty {
        /// dimension
        dim: usize,
        /// lower bound
        lb: f64,
        /// upper bound
        ub: f64,
        /// grid spacing
        eta: f64,
    },
    /// More cells than a `u32` id can name.
    #[error("the grid has {0} cells, more than a 32-bit cell id can name")]
    TooLarge(u128),
}

/// A uniform grid of cells (or of points, for input grids).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    /// Convention used to build it.
    pub convention: GridConvention,
    /// The box the grid was asked to cover.
    pub lb: Vec<f64>,
    /// Upper bound of the requested box.
    pub ub: Vec<f64>,
    /// Full cell width per dimension.
    pub eta: Vec<f64>,
    /// Centre (grid point) of the first cell per dimension.
    pub first: Vec<f64>,
    /// Number of cells per dimension.
    pub n: Vec<u32>,
    /// Strides: `nn[k] = prod_{j<k} n[j]`.
    pub nn: Vec<u64>,
}

impl Grid {
    /// Builds a grid with the given convention.
    pub fn new(
        convention: GridConvention,
        lb: &[f64],
        ub: &[f64],
        eta: &[f64],
    ) -> Result<Grid, GridError> {
        if lb.len() != ub.len() || lb.len() != eta.len() || lb.is_empty() {
            return Err(GridError::Dimension {
                lb: lb.len(),
                ub: ub.len(),
                eta: eta.len(),
            });
        }
        let d = lb.len();
        let mut first = Vec::with_capacity(d);
        let mut n = Vec::with_capacity(d);
        for k in 0..d {
            let (l, u, e) = (lb[k], ub[k], eta[k]);
            if !(e.is_finite() && e > 0.0) {
                return Err(GridError::Invalid {
                    dim: k,
                    reason: format!("eta must be positive and finite, got {e}"),
                });
            }
            if !l.is_finite() || !u.is_finite() || l > u {
                return Err(GridError::Invalid {
                    dim: k,
                    reason: format!("bounds must be finite with lb <= ub, got [{l}, {u}]"),
                });
            }
            match convention {
                GridConvention::Tile => {
                    let cnt = ((u - l) / e - 1e-9).ceil().max(1.0);
                    if cnt > u32::MAX as f64 {
                        return Err(GridError::TooLarge(cnt as u128));
                    }
                    first.push(l + 0.5 * e);
                    n.push(cnt as u32);
                }
                GridConvention::Scots => {
                    let (f, cnt) = scots_points(l, u, e);
                    if cnt <= 0 {
                        return Err(GridError::Empty {
                            dim: k,
                            lb: l,
                            ub: u,
                            eta: e,
                        });
                    }
                    if cnt > u32::MAX as i64 {
                        return Err(GridError::TooLarge(cnt as u128));
                    }
                    first.push(f);
                    n.push(cnt as u32);
                }
            }
        }
        let mut nn = Vec::with_capacity(d);
        let mut total: u128 = 1;
        for &c in &n {
            nn.push(total as u64);
            total *= c as u128;
        }
        if total > u32::MAX as u128 {
            return Err(GridError::TooLarge(total));
        }
        Ok(Grid {
            convention,
            lb: lb.to_vec(),
            ub: ub.to_vec(),
            eta: eta.to_vec(),
            first,
            n,
            nn,
        })
    }

    /// The input grid: always SCOTS's points at multiples of `eta` inside `[lb, ub]`.
    pub fn input_grid(lb: &[f64], ub: &[f64], eta: &[f64]) -> Result<Grid, GridError> {
        Grid::new(GridConvention::Scots, lb, ub, eta)
    }

    /// The input grid of a model without input: one point, of dimension 0.
    pub fn no_input() -> Grid {
        Grid {
            convention: GridConvention::Scots,
            lb: Vec::new(),
            ub: Vec::new(),
            eta: Vec::new(),
            first: Vec::new(),
            n: Vec::new(),
            nn: Vec::new(),
        }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.n.len()
    }

    /// Total number of cells.
    pub fn len(&self) -> usize {
        self.n.iter().map(|&c| c as usize).product()
    }

    /// Never true for a constructed grid.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Cell radius (half the width) per dimension.
    pub fn radius(&self) -> Vec<f64> {
        self.eta.iter().map(|e| 0.5 * e).collect()
    }

    /// The next refinement level of a `tile` grid: every cell split into 2ⁿ children of half the
    /// width (same lb and ub; a grid whose last cell reached past ub keeps reaching exactly as
    /// far). Faces stay exact: `lb + 2k·(eta/2) = lb + k·eta` in floating point.
    pub fn refined(&self) -> Option<Grid> {
        if self.convention != GridConvention::Tile {
            return None;
        }
        let eta: Vec<f64> = self.eta.iter().map(|e| 0.5 * e).collect();
        let n: Vec<u32> = self
            .n
            .iter()
            .map(|&c| c.checked_mul(2))
            .collect::<Option<_>>()?;
        let mut nn = Vec::with_capacity(n.len());
        let mut total: u128 = 1;
        for &c in &n {
            nn.push(total as u64);
            total *= c as u128;
        }
        if total > u32::MAX as u128 {
            return None;
        }
        Some(Grid {
            convention: GridConvention::Tile,
            lb: self.lb.clone(),
            ub: self.ub.clone(),
            first: self.lb.iter().zip(&eta).map(|(l, e)| l + 0.5 * e).collect(),
            eta,
            n,
            nn,
        })
    }

    /// The cell of `coarse` (the grid this one refines) that holds cell `id` of this grid.
    pub fn parent(&self, coarse: &Grid, id: usize) -> usize {
        let mut idx = vec![0u32; self.dim()];
        self.index(id, &mut idx);
        for v in &mut idx {
            *v /= 2;
        }
        coarse.id(&idx)
    }

    /// Multi-index of a cell id (dimension 0 fastest).
    pub fn index(&self, id: usize, out: &mut [u32]) {
        let mut rest = id;
        for k in 0..self.dim() {
            let c = self.n[k] as usize;
            out[k] = (rest % c) as u32;
            rest /= c;
        }
    }

    /// Cell id of a multi-index.
    pub fn id(&self, idx: &[u32]) -> usize {
        idx.iter()
            .zip(&self.nn)
            .map(|(&i, &s)| i as usize * s as usize)
            .sum()
    }

    /// Centre of the cell with the given id.
    pub fn center(&self, id: usize, out: &mut [f64]) {
        let mut rest = id;
        for k in 0..self.dim() {
            let c = self.n[k] as usize;
            let i = rest % c;
            rest /= c;
            out[k] = self.first[k] + i as f64 * self.eta[k];
        }
    }

    /// Centre of cell `id` as a new vector.
    pub fn center_vec(&self, id: usize) -> Vec<f64> {
        let mut v = vec![0.0; self.dim()];
        self.center(id, &mut v);
        v
    }

    /// How far a computed cell face may lie from the grid line it stands for, per dimension:
    /// 4 ulps of the largest coordinate of the grid (a face is `lb + k·eta`, two roundings and
    /// eta's own representation error, each at most half an ulp of that magnitude). A set's face
    /// within this distance of a cell face counts as lying on it (docs/method.md, "Sets on the
    /// grid").
    pub fn face_tolerance(&self) -> Vec<f64> {
        (0..self.dim())
            .map(|k| {
                let (lo, hi) = (self.lb[k], self.lb[k] + self.n[k] as f64 * self.eta[k]);
                let far = self.first[k]
                    .abs()
                    .max(lo.abs())
                    .max(hi.abs())
                    .max(self.ub[k].abs());
                4.0 * f64::EPSILON * far
            })
            .collect()
    }

    /// The closed box of cell `id`. For `tile` grids the faces are `lb + k·eta` (so that cells
    /// share faces exactly and the grid's outer faces are `lb` and, when eta divides the range,
    /// `ub`, without a rounding error of the centre ± eta/2); for `scots` grids they are
    /// `first + (k ∓ 1/2)·eta`.
    pub fn cell_box(&self, id: usize) -> Aabb {
        let d = self.dim();
        let mut lo = vec![0.0; d];
        let mut hi = vec![0.0; d];
        let mut rest = id;
        for k in 0..d {
            let c = self.n[k] as usize;
            (lo[k], hi[k]) = self.cell_interval(k, (rest % c) as u32);
            rest /= c;
        }
        Aabb { lo, hi }
    }

    /// The faces in dimension `k` of the cells whose index there is `i` (what [`Grid::cell_box`]
    /// gives, coordinate by coordinate).
    pub fn cell_interval(&self, k: usize, i: u32) -> (f64, f64) {
        let i = i as f64;
        match self.convention {
            GridConvention::Tile => (
                self.lb[k] + i * self.eta[k],
                self.lb[k] + (i + 1.0) * self.eta[k],
            ),
            GridConvention::Scots => (
                self.first[k] + (i - 0.5) * self.eta[k],
                self.first[k] + (i + 0.5) * self.eta[k],
            ),
        }
    }

    /// Lower edge of the first cell in dimension `k`.
    pub fn edge0(&self, k: usize) -> f64 {
        match self.convention {
            GridConvention::Tile => self.lb[k],
            GridConvention::Scots => self.first[k] - 0.5 * self.eta[k],
        }
    }

    /// The box covered by all cells together.
    pub fn extent(&self) -> Aabb {
        let lo = (0..self.dim()).map(|k| self.edge0(k)).collect();
        let hi = (0..self.dim())
            .map(|k| self.edge0(k) + self.n[k] as f64 * self.eta[k])
            .collect();
        Aabb { lo, hi }
    }

    /// Whether the cells tile `[lb, ub]` exactly (no cell reaches past `ub`, within 1e-9 eta).
    pub fn tiles_exactly(&self) -> bool {
        let ext = self.extent();
        (0..self.dim()).all(|k| {
            (ext.lo[k] - self.lb[k]).abs() <= 1e-9 * self.eta[k]
                && (ext.hi[k] - self.ub[k]).abs() <= 1e-9 * self.eta[k]
        })
    }

    /// The cell containing `x` (half-open cells `[edge, edge+eta)`, the last one closed), if any.
    pub fn cell_of(&self, x: &[f64]) -> Option<usize> {
        let mut id = 0usize;
        for k in 0..self.dim() {
            let t = (x[k] - self.edge0(k)) / self.eta[k];
            if !t.is_finite() || t < 0.0 {
                return None;
            }
            let mut i = t.floor() as u64;
            if i >= self.n[k] as u64 {
                // the upper face of the last cell still belongs to it
                if t <= self.n[k] as f64 {
                    i = self.n[k] as u64 - 1;
                } else {
                    return None;
                }
            }
            id += i as usize * self.nn[k] as usize;
        }
        Some(id)
    }

    /// The box of cell indices (inclusive) that the closed box `[lo, hi]` meets, clipped to the
    /// grid; `None` if it meets no cell. Cells are closed, so a box touching a cell's face meets it.
    pub fn cells_meeting(
        &self,
        lo: &[f64],
        hi: &[f64],
        out_lo: &mut [u32],
        out_hi: &mut [u32],
    ) -> bool {
        for k in 0..self.dim() {
            match self.cells_meeting_dim(k, lo[k], hi[k]) {
                Some((l, h)) => (out_lo[k], out_hi[k]) = (l, h),
                None => return false,
            }
        }
        true
    }

    /// [`Grid::cells_meeting`] in dimension `k` alone: the index range of the cells that meet
    /// `[lo, hi]`, `None` when none does.
    #[inline]
    pub fn cells_meeting_dim(&self, k: usize, lo: f64, hi: f64) -> Option<(u32, u32)> {
        let e0 = self.edge0(k);
        let tl = (lo - e0) / self.eta[k];
        let th = (hi - e0) / self.eta[k];
        // first cell whose upper face >= lo: index ceil(tl) - 1
        let il = (tl.ceil() - 1.0).max(0.0);
        let ih = th.floor().min(self.n[k] as f64 - 1.0);
        if il > ih || il.is_nan() || ih.is_nan() || th < 0.0 || tl > self.n[k] as f64 {
            return None;
        }
        Some((il as u32, ih as u32))
    }
}

/// SCOTS v0.2 `UniformGrid` point count in one dimension: returns (first point, count).
/// `no_l = llround(|lb|/eta + sign(lb)(0.5-delta))`, `no_u = llround(|ub|/eta - sign(ub)(0.5-delta))`,
/// `delta = eta/1e10`, count `sign_u*no_u - sign_l*no_l + 1`, first `sign_l*no_l*eta`.
pub fn scots_points(lb: f64, ub: f64, eta: f64) -> (f64, i64) {
    let delta = eta / 1e10;
    let sign = |v: f64| -> i64 {
        if v > 0.0 {
            1
        } else if v < 0.0 {
            -1
        } else {
            0
        }
    };
    let sl = sign(lb);
    let su = sign(ub);
    // llround rounds half away from zero, like f64::round
    let no_l = (lb.abs() / eta + sl as f64 * (0.5 - delta)).round() as i64;
    let no_u = (ub.abs() / eta - su as f64 * (0.5 - delta)).round() as i64;
    let count = su * no_u - sl * no_l + 1;
    let first = sl as f64 * no_l as f64 * eta;
    (first, count)
}

#[cfg(test)]
mod refine_tests {
    use super::*;

    #[test]
    fn refined_cells_nest_exactly_in_their_parents() {
        let g = Grid::new(GridConvention::Tile, &[0.0, -1.0], &[1.0, 0.3], &[0.3, 0.7]).unwrap();
        let f = g.refined().unwrap();
        assert_eq!(f.n, vec![2 * g.n[0], 2 * g.n[1]]);
        assert_eq!(f.extent(), g.extent());
        let mut children = vec![0usize; g.len()];
        for c in 0..f.len() {
            let p = f.parent(&g, c);
            children[p] += 1;
            let (cb, pb) = (f.cell_box(c), g.cell_box(p));
            for k in 0..2 {
                assert!(cb.lo[k] >= pb.lo[k] && cb.hi[k] <= pb.hi[k], "{c} in {p}");
            }
        }
        assert!(children.iter().all(|&k| k == 4));
        let s = Grid::new(GridConvention::Scots, &[0.0], &[1.0], &[0.1]).unwrap();
        assert!(s.refined().is_none());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tile_grid_dcdc() {
        let g = Grid::new(
            GridConvention::Tile,
            &[0.65, 4.95],
            &[1.65, 5.95],
            &[0.005, 0.005],
        )
        .unwrap();
        assert_eq!(g.n, vec![200, 200]);
        assert!(g.tiles_exactly());
        let c = g.center_vec(0);
        assert!((c[0] - 0.6525).abs() < 1e-12 && (c[1] - 4.9525).abs() < 1e-12);
        let id = g.id(&[3, 7]);
        assert_eq!(id, 3 + 7 * 200);
        let mut idx = [0u32; 2];
        g.index(id, &mut idx);
        assert_eq!(idx, [3, 7]);
        assert_eq!(g.cell_of(&g.center_vec(id)), Some(id));
    }

    #[test]
    fn tile_cells_end_exactly_at_ub() {
        // regression: centre + eta/2 of the last cell was 1.6500000000000001 > ub = 1.65, so a
        // set equal to X lost its last row of cells
        let g = Grid::new(
            GridConvention::Tile,
            &[0.65, 4.95],
            &[1.65, 5.95],
            &[0.05, 0.05],
        )
        .unwrap();
        let last = g.cell_box(g.len() - 1);
        assert_eq!(last.hi, vec![1.65, 5.95]);
        assert_eq!(g.cell_box(0).lo, vec![0.65, 4.95]);
        // neighbours share faces exactly
        assert_eq!(g.cell_box(0).hi[0], g.cell_box(1).lo[0]);
    }

    #[test]
    fn tile_grid_overhang() {
        let g = Grid::new(GridConvention::Tile, &[0.0], &[1.0], &[0.3]).unwrap();
        assert_eq!(g.n, vec![4]);
        assert!(!g.tiles_exactly());
        assert!((g.extent().hi[0] - 1.2).abs() < 1e-12);
    }

    #[test]
    fn input_grids_follow_scots_points() {
        let g = Grid::input_grid(&[1.0], &[2.0], &[1.0]).unwrap();
        assert_eq!(g.n, vec![2]);
        assert_eq!(g.center_vec(0), vec![1.0]);
        assert_eq!(g.center_vec(1), vec![2.0]);
        let g = Grid::input_grid(&[-1.0], &[1.0], &[0.3]).unwrap();
        assert_eq!(g.n, vec![7]);
        assert!((g.center_vec(0)[0] + 0.9).abs() < 1e-12);
        assert!((g.center_vec(6)[0] - 0.9).abs() < 1e-12);
        let g = Grid::input_grid(&[0.0], &[0.5], &[0.025]).unwrap();
        assert_eq!(g.n, vec![21]);
    }

    #[test]
    fn scots_grids_match_scots_counts() {
        // SCOTS's vehicle: lb (0,0,-3.5) ub (10,10,3.5) eta 0.2 -> 51 x 51 x 35
        let g = Grid::new(
            GridConvention::Scots,
            &[0.0, 0.0, -3.5],
            &[10.0, 10.0, 3.5],
            &[0.2, 0.2, 0.2],
        )
        .unwrap();
        assert_eq!(g.n, vec![51, 51, 35]);
        assert_eq!(g.len(), 91035);
        // SCOTS's dcdc safety example: 800 x 799 after rounding
        let g = Grid::new(
            GridConvention::Scots,
            &[1.15, 5.45],
            &[1.55, 5.85],
            &[0.0005, 0.0005],
        )
        .unwrap();
        assert_eq!(g.n, vec![800, 799]);
        // the power system's 291,249 cells
        let g = Grid::new(
            GridConvention::Scots,
            &[-0.02, -0.05, -0.12],
            &[0.02, 0.05, 0.12],
            &[0.0015, 0.0015, 0.0015],
        )
        .unwrap();
        assert_eq!(g.len(), 291_249);
    }

    #[test]
    fn cells_meeting_includes_touching_cells() {
        let g = Grid::new(GridConvention::Tile, &[0.0], &[1.0], &[0.25]).unwrap();
        let (mut lo, mut hi) = ([0u32], [0u32]);
        assert!(g.cells_meeting(&[0.25], &[0.5], &mut lo, &mut hi));
        assert_eq!((lo[0], hi[0]), (0, 2));
        assert!(g.cells_meeting(&[0.3], &[0.4], &mut lo, &mut hi));
        assert_eq!((lo[0], hi[0]), (1, 1));
        assert!(!g.cells_meeting(&[1.1], &[1.2], &mut lo, &mut hi));
        assert!(g.cells_meeting(&[-1.0], &[0.0], &mut lo, &mut hi));
        assert_eq!((lo[0], hi[0]), (0, 0));
    }

    #[test]
    fn invalid_grids_are_errors() {
        assert!(Grid::new(GridConvention::Tile, &[0.0], &[1.0], &[0.0]).is_err());
        assert!(Grid::new(GridConvention::Tile, &[1.0], &[0.0], &[0.1]).is_err());
        assert!(Grid::new(GridConvention::Tile, &[0.0, 1.0], &[1.0], &[0.1]).is_err());
        assert!(Grid::new(GridConvention::Scots, &[0.1], &[0.15], &[1.0]).is_err());
    }
}
