//! Synthesis: from growth bounds to a controller. The post boxes of every pair become the
//! abstraction (a post that leaves the domain makes the pair out of domain), the specification's
//! sets are classified soundly on the grid (docs/design.md, "Synthesis"), and the game of the
//! specification's kind is solved on the abstraction ([`crate::games`]).
//!
//! Takes a grid, per-pair statuses and [`Bounds`], and a resolved configuration; gives a
//! [`Solved`] game. Everything here is deterministic: the same bounds give the same bytes, whatever the
//! size of the rayon pool the abstraction is built and the games are solved on.

use crate::abstraction::{post_cells, Abstraction};
use crate::config::Resolved;
use crate::grid::Grid;
use crate::growth::PairStatus;

/// Per-pair growth bounds of a grid: centre and radius, `n` each per pair.
pub struct Bounds {
    /// Nominal successors.
    pub center: Vec<f64>,
    /// Post radii.
    pub radius: Vec<f64>,
}

/// The abstraction of `grid` from per-pair statuses and growth bounds: valid pairs get the cells
/// their post box meets; a post that leaves the domain makes the pair out of domain.
pub fn build_abstraction(
    grid: &Grid,
    n_u: usize,
    status: &[PairStatus],
    bounds: &Bounds,
) -> Abstraction {
    let mut abs = Abstraction::new(grid, n_u);
    abs.fill(|p, lo, hi| pair_post(grid, status[p], bounds, p, lo, hi));
    abs
}

/// [`build_abstraction`] with the growth bounds coming a part at a time (read back from a
/// file): `load(range)` gives the centres and radii of the pairs of `range` (from its first
/// pair on), for consecutive ranges of about `chunk` pairs. The same abstraction.
pub fn build_abstraction_chunked<E>(
    grid: &Grid,
    n_u: usize,
    status: &[PairStatus],
    chunk: usize,
    mut load: impl FnMut(std::ops::Range<usize>) -> Result<Bounds, E>,
) -> Result<Abstraction, E> {
    let mut abs = Abstraction::new(grid, n_u);
    abs.fill_chunked(
        chunk,
        |r| load(r.clone()).map(|b| (r.start, b)),
        |(first, b), p, lo, hi| pair_post(grid, status[p], b, p - first, lo, hi),
    )?;
    Ok(abs)
}

/// A pair's status after the domain check and, when valid, its post's cells: `status` as
/// bounded, the bounds' entry `i`.
fn pair_post(
    grid: &Grid,
    status: PairStatus,
    bounds: &Bounds,
    i: usize,
    lo: &mut [u32],
    hi: &mut [u32],
) -> PairStatus {
    let n = grid.dim();
    if status != PairStatus::Valid {
        status
    } else if post_cells(
        grid,
        &bounds.center[i * n..(i + 1) * n],
        &bounds.radius[i * n..(i + 1) * n],
        lo,
        hi,
    ) {
        PairStatus::Valid
    } else {
        PairStatus::OutOfDomain
    }
}

pub use crate::spec::ltl::cell_labels;
pub use crate::spec::{Classified, Solved};

/// Classifies the specification's sets on `grid` and solves the game on `abs`
/// ([`crate::spec::Spec::solve`]).
pub fn solve_game(r: &Resolved, grid: &Grid, abs: &Abstraction) -> Solved {
    r.spec.solve(grid, abs)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A label box whose faces lie on grid lines keeps every cell inside it, although the cell
    /// faces round off the lines: [-1.2, -0.9] on a grid from -5 with eta 0.05 has its top cell
    /// face at -5 + 82·0.05 = -0.8999999999999995. Counted against the cells' index ranges.
    #[test]
    fn label_faces_on_grid_lines_keep_their_cells() {
        let text = r#"
[system]
simulator = "dcdc"
[state]
lb = [-5.0, -5.0]
ub = [5.0, 5.0]
eta = [0.05, 0.05]
[input]
lb = [0.0]
ub = [1.0]
eta = [1.0]
[spec]
kind = "ltl"
formula = "F a"
labels.a = [{ lo = [-1.2, 0.0], hi = [-0.9, 0.9] }]
"#;
        let r = Resolved::parse(text).unwrap();
        let g = &r.state_grid;
        // the rounding this test is about: the cell face the grid computes lies above -0.9
        let top = g.cell_box(81 + 100 * 200).hi[0];
        assert!(top > -0.9 && top - -0.9 < 1e-12, "{top}");
        let ltl = r.spec.ltl().unwrap();
        let labels = cell_labels(ltl, g);
        let a = 1u64; // the only proposition
        let mut idx = vec![0u32; 2];
        let (mut sure, mut expected) = (0, 0);
        for c in 0..g.len() {
            g.index(c, &mut idx);
            // columns 76..82 (x from -1.2 to -0.9), rows 100..118 (y from 0 to 0.9)
            let inside = (76..82).contains(&idx[0]) && (100..118).contains(&idx[1]);
            expected += inside as usize;
            let letters = &labels.sets[labels.cell[c] as usize];
            let always = letters.iter().all(|l| l & a != 0);
            assert_eq!(always, inside, "cell {idx:?}");
            sure += always as usize;
            // outside the box's cells the label is never sure; cells touching its faces may
            // meet it and stay undecided, the others never carry it
            if !inside {
                let next_to = (75..=82).contains(&idx[0]) && (99..=118).contains(&idx[1]);
                if !next_to {
                    assert!(letters.iter().all(|l| l & a == 0), "cell {idx:?}");
                }
            }
        }
        assert_eq!((sure, expected), (108, 108));
    }
}
