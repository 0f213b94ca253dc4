//! A level: a grid's bounds, its abstraction and the game solved on it — the synthesis stage of
//! a run, and of each refinement level.

use crate::store::{BoundStore, PART_PAIRS};
use anyhow::Result;
use ddabs_common::abstraction::Abstraction;
use ddabs_common::config::Resolved;
use ddabs_common::grid::Grid;
use ddabs_common::growth::PairStatus;
use ddabs_common::synthesis::{build_abstraction, build_abstraction_chunked, solve_game, Solved};
use serde::Serialize;

/// One level of a refinement run, as `summary.json` lists it.
#[derive(Clone, Debug, Serialize)]
pub struct LevelSummary {
    /// Level (0 = the starting grid).
    pub level: u32,
    /// Cell width.
    pub eta: Vec<f64>,
    /// Cells.
    pub cells: usize,
    /// Pairs with a valid post.
    pub valid_pairs: usize,
    /// Winning cells (target cells included for reach-type games).
    pub winning_cells: usize,
    /// Whether the initial state's cell wins.
    pub initial_state_winning: Option<bool>,
    /// Pairs whose growth bound came from a coarser level without new samples.
    pub pairs_reused: u64,
    /// Pairs solved on this level (sampled and bounded).
    pub pairs_solved: u64,
    /// What was reused and what was solved, in words.
    pub bounds: String,
    /// Simulations of this level.
    pub simulations: u64,
    /// Seconds this level took.
    pub seconds: f64,
}

/// A level's abstraction and game.
pub struct Level {
    /// The grid.
    pub grid: Grid,
    /// Per-pair status as bounded (before the domain check), which a finer level reuses; empty
    /// when the configuration has no refinement (a byte a pair less while the game is solved).
    pub status: Vec<PairStatus>,
    /// Growth bounds (in memory, or in the file that becomes `abstraction.bin`).
    pub bounds: BoundStore,
    /// The abstraction.
    pub abs: Abstraction,
    /// The game solved on it.
    pub solved: Solved,
}

/// Whether the initial state's cell wins on `level`.
pub fn initial_wins(r: &Resolved, level: &Level) -> Option<bool> {
    r.initial.as_ref().map(|x0| {
        level
            .grid
            .cell_of(x0)
            .map(|c| level.solved.game.winning[c])
            .unwrap_or(false)
    })
}

/// Whether a level ends the refinement: its controller wins from the initial state, and, when
/// that state lies in the target already, it wins from some cell outside the target too
/// (otherwise the "win" is only the specification holding at time 0).
pub fn won(r: &Resolved, level: &Level) -> bool {
    if !initial_wins(r, level).unwrap_or(false) {
        return false;
    }
    let in_target = r
        .initial
        .as_ref()
        .and_then(|x0| level.grid.cell_of(x0))
        .is_some_and(|c| level.solved.target_set[c]);
    !in_target
        || (0..level.grid.len())
            .any(|c| level.solved.game.winning[c] && !level.solved.target_set[c])
}

/// The synthesis stage: the abstraction of `grid` from its pairs' statuses and bounds, and the
/// game of the specification solved on it, each a phase on the terminal (bounds in a file are
/// read back a part at a time). Returns the level and the seconds the abstraction and the game
/// took.
pub fn synthesize(
    r: &Resolved,
    grid: &Grid,
    n_u: usize,
    status: Vec<PairStatus>,
    bounds: BoundStore,
) -> Result<(Level, f64, f64)> {
    let t = std::time::Instant::now();
    let abs = crate::progress::phase("abstraction", || match bounds.in_memory() {
        Some(b) => Ok(build_abstraction(grid, n_u, &status, b)),
        None => {
            build_abstraction_chunked(grid, n_u, &status, PART_PAIRS, |range| bounds.part(range))
        }
    })?;
    let status = if r.config.refinement.is_some() {
        status
    } else {
        Vec::new()
    };
    let t_abs = t.elapsed().as_secs_f64();
    let t = std::time::Instant::now();
    let solved = crate::progress::phase("game", || solve_game(r, grid, &abs));
    let level = Level {
        grid: grid.clone(),
        status,
        bounds,
        abs,
        solved,
    };
    Ok((level, t_abs, t.elapsed().as_secs_f64()))
}
