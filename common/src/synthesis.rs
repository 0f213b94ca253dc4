//! Synthesis: from growth bounds to a controller. The post boxes of every pair become the
//! abstraction (a post that leaves the domain makes the pair out of domain), the specification's
//! sets are classified soundly on the grid (docs/design.md, "Synthesis"), and the game of the
//! specification's kind is solved on the abstraction ([`crate::games`]).
//!
//! Takes a grid, per-pair statuses and [`Bounds`], and a resolved configuration; gives a
//! [`Solved`] game. Everything here is deterministic and single-threaded, so the same bounds give
//! the same bytes.

use crate::abstraction::{post_cells, Abstraction};
use crate::config::{Resolved, SpecKind};
use crate::games::{self, GameResult};
use crate::grid::Grid;
use crate::growth::PairStatus;
use std::collections::BTreeMap;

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
    let n = grid.dim();
    let n_x = grid.len();
    let mut abs = Abstraction::new(grid, n_u);
    let mut lo = vec![0u32; n];
    let mut hi = vec![0u32; n];
    for p in 0..n_x * n_u {
        let st = if status[p] != PairStatus::Valid {
            status[p]
        } else if post_cells(
            grid,
            &bounds.center[p * n..(p + 1) * n],
            &bounds.radius[p * n..(p + 1) * n],
            &mut lo,
            &mut hi,
        ) {
            PairStatus::Valid
        } else {
            PairStatus::OutOfDomain
        };
        if st == PairStatus::Valid {
            abs.set(p, st, &lo, &hi);
        } else {
            abs.status[p] = st;
        }
    }
    abs
}

/// A game solved on one grid, with the classified sets its outputs need.
pub struct Solved {
    /// The game's result.
    pub game: GameResult,
    /// Cells where a reach-avoid specification already holds: left out of `controller.scs`
    /// and marked as target in `abstraction.bin` (all false for the other games, whose
    /// controllers act in the target too).
    pub met_cells: Vec<bool>,
    /// Cells that lie inside the specification's target (reach-avoid, reach-and-stay) or
    /// inside one of its targets (recurrence); all false for safety, which has none. What
    /// `winning_cells_outside_target` counts against.
    pub target_set: Vec<bool>,
    /// Cells per class.
    pub cells: BTreeMap<String, usize>,
}

/// The specification's sets classified soundly on a grid (avoid members widened to every cell
/// they may meet; target and safe cells only where they lie wholly inside, minus avoid cells).
pub struct Classified {
    /// Cells that may meet the avoid set.
    pub avoid: Vec<bool>,
    /// Safe cells (safety).
    pub safe: Vec<bool>,
    /// Target cells (reach-avoid, reach-and-stay).
    pub target: Vec<bool>,
    /// Target cells per target (recurrence).
    pub targets: Vec<Vec<bool>>,
}

impl Classified {
    /// Classifies the sets `r`'s specification kind uses on `grid`.
    pub fn new(r: &Resolved, grid: &Grid) -> Self {
        let n_x = grid.len();
        let spec = &r.spec;
        let avoid = if spec.avoid.is_empty() {
            vec![false; n_x]
        } else {
            spec.avoid.cells_meeting(grid)
        };
        let minus_avoid = |v: Vec<bool>| -> Vec<bool> {
            v.into_iter().zip(&avoid).map(|(a, b)| a && !b).collect()
        };
        let none = || vec![false; n_x];
        let (safe, target, targets) = match spec.kind {
            SpecKind::Safety => (
                minus_avoid(spec.safe.cells_inside(grid)),
                none(),
                Vec::new(),
            ),
            SpecKind::ReachAvoid | SpecKind::ReachAndStay => (
                none(),
                minus_avoid(spec.target.cells_inside(grid)),
                Vec::new(),
            ),
            SpecKind::Ltl => (none(), none(), Vec::new()),
            SpecKind::Recurrence => (
                none(),
                none(),
                spec.targets
                    .iter()
                    .map(|t| minus_avoid(t.cells_inside(grid)))
                    .collect(),
            ),
        };
        Classified {
            avoid,
            safe,
            target,
            targets,
        }
    }

    /// Cells inside the target, or inside any of the recurrence targets; none for safety.
    pub fn target_set(&self) -> Vec<bool> {
        if self.targets.is_empty() {
            self.target.clone()
        } else {
            (0..self.target.len())
                .map(|c| self.targets.iter().any(|t| t[c]))
                .collect()
        }
    }
}

/// The letters each cell may carry under an LTL specification's labels: a proposition holds
/// for sure in a cell inside its set, may hold in a cell that meets it (the adversary chooses),
/// and does not hold elsewhere (docs/method.md, "LTL specifications"). A label box's face that
/// lies on a grid line up to the rounding of the cell faces counts as on it, as a target's does
/// ([`crate::sets::Region::cells_inside`]); meeting is decided exactly (a cell that may meet a
/// set stays undecided).
pub fn cell_labels(ltl: &crate::config::LtlSpec, grid: &Grid) -> crate::product::Labels {
    let n_x = grid.len();
    let mut sure = vec![0u64; n_x];
    let mut maybe = vec![0u64; n_x];
    let tol = grid.face_tolerance();
    for (i, set) in ltl.labels.iter().enumerate() {
        for c in 0..n_x {
            let b = grid.cell_box(c);
            if set.contains_box_within(&b, &tol) {
                sure[c] |= 1 << i;
            } else if set.may_meet_box(&b) {
                maybe[c] |= 1 << i;
            }
        }
    }
    let mut index: std::collections::HashMap<Vec<u64>, u32> = Default::default();
    let mut sets = Vec::new();
    let cell = (0..n_x)
        .map(|c| {
            // every subset of the undecided propositions, on top of the sure ones
            let m = maybe[c];
            let mut letters = Vec::new();
            let mut sub = m;
            loop {
                letters.push(sure[c] | sub);
                if sub == 0 {
                    break;
                }
                sub = (sub - 1) & m;
            }
            letters.sort_unstable();
            *index.entry(letters.clone()).or_insert_with(|| {
                sets.push(letters);
                (sets.len() - 1) as u32
            })
        })
        .collect();
    crate::product::Labels { cell, sets }
}

/// Classifies the specification's sets on `grid` and solves the game on `abs`.
pub fn solve_game(r: &Resolved, grid: &Grid, abs: &Abstraction) -> Solved {
    let n_x = grid.len();
    let sets = Classified::new(r, grid);
    let count = |v: &[bool]| v.iter().filter(|&&b| b).count();
    let mut cells = BTreeMap::new();
    cells.insert("obstacle".to_string(), count(&sets.avoid));
    let target_set = sets.target_set();
    let (game, met_cells) = match r.spec.kind {
        SpecKind::Ltl => {
            let ltl = r
                .spec
                .ltl
                .as_ref()
                .expect("an ltl spec is translated when parsed");
            let labels = cell_labels(ltl, grid);
            for (name, set) in ltl.dfa.props.iter().zip(&ltl.labels) {
                cells.insert(format!("label_{name}"), count(&set.cells_meeting(grid)));
            }
            let prod = crate::product::solve(abs, &ltl.dfa, &labels);
            let nq = prod.states;
            let met: Vec<bool> = (0..n_x)
                .map(|c| !prod.value.is_empty() && prod.value[c * nq] == 0)
                .collect();
            let game = GameResult {
                winning: (0..n_x).map(|c| prod.wins_from_start(c)).collect(),
                value: if prod.value.is_empty() {
                    Vec::new()
                } else {
                    (0..n_x).map(|c| prod.value[c * nq]).collect()
                },
                controller: games::Controller::from_product(n_x, abs.n_u, nq, &prod.allowed),
            };
            (game, met)
        }
        SpecKind::Safety => {
            cells.insert("safe".into(), count(&sets.safe));
            (games::safety(abs, &sets.safe), vec![false; n_x])
        }
        SpecKind::ReachAvoid => {
            cells.insert("target".into(), count(&sets.target));
            (
                games::reach_avoid(abs, &sets.target, &sets.avoid),
                sets.target.clone(),
            )
        }
        SpecKind::ReachAndStay => {
            cells.insert("target".into(), count(&sets.target));
            (
                games::reach_and_stay(abs, &sets.target, &sets.avoid),
                vec![false; n_x],
            )
        }
        SpecKind::Recurrence => {
            for (i, t) in sets.targets.iter().enumerate() {
                cells.insert(format!("target_{i}"), count(t));
            }
            (
                games::recurrence(abs, &sets.targets, &sets.avoid),
                vec![false; n_x],
            )
        }
    };
    Solved {
        game,
        met_cells,
        target_set,
        cells,
    }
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
        let ltl = r.spec.ltl.as_ref().unwrap();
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
