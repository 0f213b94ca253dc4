//! Sets for specifications: unions of boxes and polytopes `{x : Hx <= h}`, and their sound
//! classification against grid cells.
//!
//! Soundness rules (docs/design.md, "Synthesis"):
//! - a cell belongs to a *target* (or safe set) only if it lies wholly inside one member of the union;
//!   (a cell covered only by several members together is left out: conservative);
//! - a cell is an *obstacle* if it may meet the avoid set: exact for boxes and single half-spaces;
//!   for a polytope of several rows a cell counts as meeting it when it meets every row's half-space
//!   (a superset of the exact answer, so still sound).

use crate::grid::{Aabb, Grid};
use serde::{Deserialize, Serialize};

/// A convex polytope `{x : H x <= h}` (or `< h` when `strict`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Polytope {
    /// Rows of H.
    pub h_mat: Vec<Vec<f64>>,
    /// Right-hand side.
    pub h_vec: Vec<f64>,
    /// Whether the inequalities are strict (open set).
    pub strict: bool,
}

impl Polytope {
    fn row_range(row: &[f64], b: &Aabb) -> (f64, f64) {
        let mut mn = 0.0;
        let mut mx = 0.0;
        for (j, &a) in row.iter().enumerate() {
            if a >= 0.0 {
                mn += a * b.lo[j];
                mx += a * b.hi[j];
            } else {
                mn += a * b.hi[j];
                mx += a * b.lo[j];
            }
        }
        (mn, mx)
    }

    /// Whether the whole box lies inside.
    pub fn contains_box(&self, b: &Aabb) -> bool {
        self.h_mat.iter().zip(&self.h_vec).all(|(row, &rhs)| {
            let (_, mx) = Self::row_range(row, b);
            if self.strict {
                mx < rhs
            } else {
                mx <= rhs
            }
        })
    }

    /// Whether the box may meet the polytope (exact for one row, a superset otherwise).
    pub fn may_meet_box(&self, b: &Aabb) -> bool {
        self.h_mat.iter().zip(&self.h_vec).all(|(row, &rhs)| {
            let (mn, _) = Self::row_range(row, b);
            if self.strict {
                mn < rhs
            } else {
                mn <= rhs
            }
        })
    }

    /// Whether a point lies inside.
    pub fn contains(&self, x: &[f64]) -> bool {
        self.h_mat.iter().zip(&self.h_vec).all(|(row, &rhs)| {
            let v: f64 = row.iter().zip(x).map(|(a, b)| a * b).sum();
            if self.strict {
                v < rhs
            } else {
                v <= rhs
            }
        })
    }
}

/// One member of a [`Region`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// A closed box.
    Box(Aabb),
    /// A polytope.
    Polytope(Polytope),
}

/// A union of boxes and polytopes. The empty union is the empty set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Region {
    /// Members of the union.
    pub shapes: Vec<Shape>,
}

impl Region {
    /// Whether the region has no member.
    pub fn is_empty(&self) -> bool {
        self.shapes.is_empty()
    }

    /// Whether the box lies wholly inside one member.
    pub fn contains_box(&self, b: &Aabb) -> bool {
        self.shapes.iter().any(|s| match s {
            Shape::Box(r) => b.inside(r),
            Shape::Polytope(p) => p.contains_box(b),
        })
    }

    /// Whether the box may meet some member (never false when it does meet one).
    pub fn may_meet_box(&self, b: &Aabb) -> bool {
        self.shapes.iter().any(|s| match s {
            Shape::Box(r) => b.meets(r),
            Shape::Polytope(p) => p.may_meet_box(b),
        })
    }

    /// Whether a point lies in the region.
    pub fn contains(&self, x: &[f64]) -> bool {
        self.shapes.iter().any(|s| match s {
            Shape::Box(r) => r.contains(x),
            Shape::Polytope(p) => p.contains(x),
        })
    }

    /// Cells wholly inside the region (target, safe set). A box's face that lies on a grid line
    /// up to the rounding of the cell faces ([`Grid::face_tolerance`]) counts as on it, so that
    /// `[-0.3, 0.3]` on a grid from -2 with eta 0.05 gets its 12 cells and not 11 (the top cell's
    /// face computes as 0.30000000000000027). Polytopes are compared exactly. Never used for
    /// avoid sets, which [`Region::cells_meeting`] compares exactly.
    pub fn cells_inside(&self, grid: &Grid) -> Vec<bool> {
        let tol = grid.face_tolerance();
        self.cells_by_shape(
            grid,
            |r, k, lo, hi| lo >= r.lo[k] - tol[k] && hi <= r.hi[k] + tol[k],
            |p, b| p.contains_box(b),
        )
    }

    /// How many cells of `grid` lie wholly inside some box member (as [`Region::cells_inside`]
    /// decides it, face tolerance included), counted per coordinate without visiting the cells:
    /// `O(sum of n_k)` per box, whatever the grid's size. `None` when the region has a polytope
    /// member and no box holds a cell (the count is not known then). Cells inside several boxes
    /// are counted once per box, so the figure is exact only for disjoint boxes; zero is exact.
    pub fn cells_inside_boxes(&self, grid: &Grid) -> Option<u64> {
        let tol = grid.face_tolerance();
        let mut total = 0u64;
        let mut polytope = false;
        for s in &self.shapes {
            let Shape::Box(b) = s else {
                polytope = true;
                continue;
            };
            let mut count = 1u64;
            for k in 0..grid.dim() {
                let along = (0..grid.n[k])
                    .filter(|&i| {
                        let (lo, hi) = grid.cell_interval(k, i);
                        lo >= b.lo[k] - tol[k] && hi <= b.hi[k] + tol[k]
                    })
                    .count() as u64;
                count = count.saturating_mul(along);
            }
            total = total.saturating_add(count);
        }
        (total > 0 || !polytope).then_some(total)
    }

    /// Whether the box lies wholly inside one member, a box member's faces widened by `tol`
    /// per coordinate (the rounding of cell faces, [`Grid::face_tolerance`]); polytopes exactly.
    pub fn contains_box_within(&self, b: &Aabb, tol: &[f64]) -> bool {
        self.shapes.iter().any(|s| match s {
            Shape::Box(r) => b.inside_within(r, tol),
            Shape::Polytope(p) => p.contains_box(b),
        })
    }

    /// Cells that may meet the region (obstacles).
    pub fn cells_meeting(&self, grid: &Grid) -> Vec<bool> {
        self.cells_by_shape(
            grid,
            |r, k, lo, hi| lo <= r.hi[k] && r.lo[k] <= hi,
            |p, b| p.may_meet_box(b),
        )
    }

    /// The cells of `grid` for which some member says yes: a box member through `in_box(box, k,
    /// lo, hi)` on the cell's interval `[lo, hi]` in each dimension k (its test is a conjunction
    /// over the dimensions, so it is made once per index of each dimension, with the very faces
    /// [`Grid::cell_box`] gives), a polytope member through `in_poly` on the cell's box.
    fn cells_by_shape(
        &self,
        grid: &Grid,
        in_box: impl Fn(&Aabb, usize, f64, f64) -> bool,
        in_poly: impl Fn(&Polytope, &Aabb) -> bool + Sync,
    ) -> Vec<bool> {
        use rayon::prelude::*;
        let d = grid.dim();
        let masks: Vec<Vec<Vec<bool>>> = self
            .shapes
            .iter()
            .filter_map(|s| match s {
                Shape::Box(r) => Some(
                    (0..d)
                        .map(|k| {
                            (0..grid.n[k])
                                .map(|i| {
                                    let (lo, hi) = grid.cell_interval(k, i);
                                    in_box(r, k, lo, hi)
                                })
                                .collect()
                        })
                        .collect(),
                ),
                Shape::Polytope(_) => None,
            })
            .collect();
        let polys: Vec<&Polytope> = self
            .shapes
            .iter()
            .filter_map(|s| match s {
                Shape::Polytope(p) => Some(p),
                Shape::Box(_) => None,
            })
            .collect();
        (0..grid.len())
            .into_par_iter()
            .with_min_len(1 << 12)
            .map(|c| {
                masks.iter().any(|m| {
                    let mut rest = c;
                    (0..d).all(|k| {
                        let nk = grid.n[k] as usize;
                        let i = rest % nk;
                        rest /= nk;
                        m[k][i]
                    })
                }) || (!polys.is_empty() && {
                    let b = grid.cell_box(c);
                    polys.iter().any(|p| in_poly(p, &b))
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridConvention;

    /// The cells inside and meeting a union of boxes (faces on grid lines, between them, beyond
    /// the grid) and a polytope are those the per-cell box tests give, cell by cell, on both
    /// conventions and in three dimensions.
    #[test]
    fn cells_by_dimension_are_the_cells_one_by_one() {
        let region = Region {
            shapes: vec![
                Shape::Box(Aabb::new(vec![-0.3, -1.0, 0.1], vec![0.3, 0.55, 0.9])),
                Shape::Box(Aabb::new(vec![0.71, -5.0, -5.0], vec![9.0, -0.2, 0.37])),
                Shape::Polytope(Polytope {
                    h_mat: vec![vec![1.0, 1.0, 0.0], vec![-1.0, 0.0, 0.0]],
                    h_vec: vec![0.4, 0.8],
                    strict: false,
                }),
            ],
        };
        for conv in [GridConvention::Tile, GridConvention::Scots] {
            let g = Grid::new(
                conv,
                &[-1.0, -1.0, 0.0],
                &[1.0, 1.0, 1.0],
                &[0.05, 0.1, 0.25],
            )
            .unwrap();
            let tol = g.face_tolerance();
            let inside: Vec<bool> = (0..g.len())
                .map(|c| region.contains_box_within(&g.cell_box(c), &tol))
                .collect();
            let meeting: Vec<bool> = (0..g.len())
                .map(|c| region.may_meet_box(&g.cell_box(c)))
                .collect();
            assert!(inside.iter().any(|&b| b) && meeting.iter().any(|&b| !b));
            assert_eq!(region.cells_inside(&g), inside, "{conv:?}");
            assert_eq!(region.cells_meeting(&g), meeting, "{conv:?}");
        }
    }

    /// The count per coordinate against the cells visited one by one, on boxes whose faces lie
    /// on grid lines (rounding included), between them and outside the grid, for both
    /// conventions.
    #[test]
    fn cells_inside_boxes_counts_what_cells_inside_finds() {
        for conv in [GridConvention::Tile, GridConvention::Scots] {
            let g = Grid::new(conv, &[-5.0, 0.0], &[5.0, 3.0], &[0.05, 0.1]).unwrap();
            let boxes = [
                ([-1.2, 0.0], [-0.9, 0.9]),
                ([-1.23, 0.05], [-0.91, 0.88]),
                ([4.0, 1.0], [9.0, 2.0]),
                ([6.0, 1.0], [9.0, 2.0]),
                ([0.0, 0.0], [0.04, 3.0]),
                ([-5.0, 0.0], [5.0, 3.0]),
            ];
            for (lo, hi) in boxes {
                let r = Region {
                    shapes: vec![Shape::Box(Aabb {
                        lo: lo.to_vec(),
                        hi: hi.to_vec(),
                    })],
                };
                let visited = r.cells_inside(&g).iter().filter(|&&c| c).count() as u64;
                assert_eq!(
                    r.cells_inside_boxes(&g),
                    Some(visited),
                    "{conv:?} {lo:?}..{hi:?}"
                );
            }
        }
    }

    #[test]
    fn classification_is_sound() {
        let g = Grid::new(
            GridConvention::Tile,
            &[0.0, 0.0],
            &[1.0, 1.0],
            &[0.25, 0.25],
        )
        .unwrap();
        let target = Region {
            shapes: vec![Shape::Box(Aabb::new(vec![0.0, 0.0], vec![0.6, 0.5]))],
        };
        let inside = target.cells_inside(&g);
        // cells [0,.25]x[0,.25], [.25,.5]x[0,.25] and their row above: 4 cells; [.5,.75] sticks out
        assert_eq!(inside.iter().filter(|&&b| b).count(), 4);
        let meet = target.cells_meeting(&g);
        // x-cells 0..=2 meet [0,0.6]; y-cells 0..=2 touch [0,0.5] (0.5 is a face of row 2)
        assert_eq!(meet.iter().filter(|&&b| b).count(), 9);
    }

    fn count(v: &[bool]) -> usize {
        v.iter().filter(|&&b| b).count()
    }

    fn boxed(lo: Vec<f64>, hi: Vec<f64>) -> Region {
        Region {
            shapes: vec![Shape::Box(Aabb::new(lo, hi))],
        }
    }

    #[test]
    fn a_set_on_grid_lines_gets_the_cells_inside_it_and_an_avoid_set_is_exact() {
        // the case: from -2 with eta 0.05 the face at 0.3 computes as 0.30000000000000027
        let g = Grid::new(
            GridConvention::Tile,
            &[-2.0, -2.0],
            &[2.0, 2.0],
            &[0.05, 0.05],
        )
        .unwrap();
        let face = -2.0 + 46.0 * 0.05;
        assert!(face > 0.3, "the rounding this test is about");
        let t = boxed(vec![-0.3, -0.3], vec![0.3, 0.3]);
        let inside = t.cells_inside(&g);
        assert_eq!(count(&inside), 12 * 12);
        // exactly the cells whose centres lie in the box (the oracle: integer arithmetic)
        for (c, &v) in inside.iter().enumerate() {
            let (i, j) = ((c % 80) as i64, (c / 80) as i64);
            let on = |k: i64| (34..46).contains(&k);
            assert_eq!(v, on(i) && on(j), "cell {c}");
        }
        // a face clearly off the grid (1e-9 inside a grid line) is compared exactly: one row less
        let off = boxed(vec![-0.3, -0.3], vec![0.3 - 1e-9, 0.3]);
        assert_eq!(count(&off.cells_inside(&g)), 11 * 12);
        // an avoid set is never widened: a box ending one ulp below a cell's face still meets the
        // cell of that face, and one ending a tolerance short of the next cell does not meet it
        let obstacle = boxed(vec![-0.3, -0.3], vec![face - 1e-12, 0.3]);
        let meets = obstacle.cells_meeting(&g);
        let row = |v: &[bool], i: usize| (0..80).any(|j| v[j * 80 + i]);
        assert!(row(&meets, 45) && !row(&meets, 46));
        // the tolerance is tiny: a few ulps of the grid's magnitude
        for t in g.face_tolerance() {
            assert!(t > 0.0 && t < 1e-14, "{t}");
        }
    }

    #[test]
    fn the_tolerance_keeps_faces_off_the_grid_exact_on_a_scots_grid_too() {
        let g = Grid::new(GridConvention::Scots, &[0.0], &[1.0], &[0.1]).unwrap();
        // SCOTS cells are centred on multiples of 0.1: faces at 0.05, 0.15, ...
        let exact = boxed(vec![0.25], vec![0.65]);
        assert_eq!(count(&exact.cells_inside(&g)), 4);
        let short = boxed(vec![0.25], vec![0.65 - 1e-12]);
        assert_eq!(count(&short.cells_inside(&g)), 3);
    }

    #[test]
    fn half_spaces() {
        // |x0 + x1| < 0.5 as two strict half-spaces
        let p = Polytope {
            h_mat: vec![vec![1.0, 1.0], vec![-1.0, -1.0]],
            h_vec: vec![0.5, 0.5],
            strict: true,
        };
        let b = Aabb::new(vec![0.0, 0.0], vec![0.25, 0.25]);
        assert!(!p.contains_box(&b)); // max 0.5 is not < 0.5
        let b = Aabb::new(vec![0.0, 0.0], vec![0.2, 0.2]);
        assert!(p.contains_box(&b));
        let far = Aabb::new(vec![1.0, 1.0], vec![2.0, 2.0]);
        assert!(!p.may_meet_box(&far));
        assert!(p.contains(&[0.1, 0.1]));
        assert!(!p.contains(&[0.3, 0.3]));
    }
}
