//! Stage 5, *report*: what a run produced and what it means — `summary.json` (the plan's keys,
//! the counts, the result in words, the confidence statement the plan wrote) and the files of
//! a run folder.
//!
//! Takes the resolved configuration, the plan's final revision, the last level (grid,
//! abstraction, bounds, solved game) and the run's [`Facts`]; gives a [`RunOutput`]. Writes
//! nothing until [`write_outputs`] is called.

use crate::executor::{AuditSummary, NetworkSummary, ResumeSummary};
use crate::level::{Level, LevelSummary};
use crate::output;
use crate::plan::Plan;
use crate::store::BoundStore;
use anyhow::{Context, Result};
use ddabs_common::abstraction::Abstraction;
use ddabs_common::config::{Resolved, SpecKind};
use ddabs_common::games::GameResult;
use ddabs_common::growth::PairStatus;
use ddabs_common::synthesis::Solved;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// What the report needs besides the plan and the last level: what the stages counted.
pub struct Facts {
    /// The plan's verdict stopped the run before sampling.
    pub skipped: bool,
    /// Pairs per LP method.
    pub methods: BTreeMap<String, usize>,
    /// Largest slope observed per input.
    pub max_slope: Vec<f64>,
    /// Per input: whether the data raised the estimated L.
    pub raised: Vec<bool>,
    /// Simulations made.
    pub simulations: u64,
    /// Where non-finite successors first appeared.
    pub nonfinite_detail: Option<String>,
    /// Tasks per worker.
    pub workers: BTreeMap<String, u64>,
    /// Tasks per simulator.
    pub simulators: BTreeMap<String, u64>,
    /// What the audit did.
    pub audit: AuditSummary,
    /// What resuming saved.
    pub resumed: ResumeSummary,
    /// What carried the messages.
    pub network: NetworkSummary,
    /// What else the result is conditional on.
    pub caveats: Vec<String>,
    /// Seconds per phase.
    pub seconds: BTreeMap<String, f64>,
    /// Refinement: one entry per level run.
    pub levels: Option<Vec<LevelSummary>>,
    /// Refinement: the level that won.
    pub winning_level: Option<u32>,
    /// Refinement: why the finer levels were not run.
    pub refinement_verdict: Option<String>,
}

/// Everything a run produced.
pub struct RunOutput {
    /// The plan.
    pub plan: Plan,
    /// The abstraction.
    pub abstraction: Abstraction,
    /// Growth bounds (in memory, or in the file that becomes `abstraction.bin`).
    pub bounds: BoundStore,
    /// The game's result.
    pub game: GameResult,
    /// Cells where a reach-avoid specification already holds ([`Solved::met_cells`]).
    pub met_cells: Vec<bool>,
    /// Cells inside the specification's target(s) ([`Solved::target_set`]).
    pub target_set: Vec<bool>,
    /// The summary.
    pub summary: Summary,
    /// The grid of the abstraction (the last level's, with refinement).
    pub grid: ddabs_common::grid::Grid,
}

/// `summary.json`: the plan's keys and the results.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// The plan.
    #[serde(flatten)]
    pub plan: Plan,
    /// Specification kind.
    pub spec: SpecKind,
    /// Winning cells (target cells included for reach-type games).
    pub winning_cells: usize,
    /// Winning cells outside the target (SCOTS's count for reach games).
    pub winning_cells_outside_target: usize,
    /// Whether the initial state's cell wins (null when no initial state was given).
    pub initial_state_winning: Option<bool>,
    /// Pairs with a valid post.
    pub valid_pairs: usize,
    /// Pairs per status.
    pub pair_status: BTreeMap<String, usize>,
    /// Pairs per LP method.
    pub lp_methods: BTreeMap<String, usize>,
    /// Largest slope observed against the nominal successor, per input.
    pub max_observed_slope: Vec<f64>,
    /// Per input: whether the sampled slopes raised the estimated L (and gamma).
    pub lipschitz_raised_by_samples: Vec<bool>,
    /// Per input: the median width of the valid posts in cells, per coordinate (empty when the
    /// input has no valid pair).
    pub post_cells_median: Vec<Vec<u32>>,
    /// Explicit transitions the post boxes stand for.
    pub transitions: u64,
    /// Cells classified as target / safe / obstacle.
    pub cells: BTreeMap<String, usize>,
    /// Seconds per phase.
    pub seconds: BTreeMap<String, f64>,
    /// Simulations the run made (samples, nominal successors, Lipschitz pairs, re-solves).
    pub simulations_done: u64,
    /// Pairs whose simulated successors were not finite (invalid, the sound choice).
    pub non_finite_pairs: usize,
    /// Where non-finite successors first appeared.
    pub non_finite_detail: Option<String>,
    /// Tasks done per worker (empty for an in-process run).
    pub workers: BTreeMap<String, u64>,
    /// Tasks whose results came through each simulator (`in-process:<worker>` for a simulator
    /// inside a worker; empty for an in-process run).
    pub simulators: BTreeMap<String, u64>,
    /// The audit by replication (docs/security.md).
    pub audit: AuditSummary,
    /// What resuming a run whose coordinator died saved (`--resume`).
    pub resumed: ResumeSummary,
    /// What carried the run's messages (a warning when it was plain TCP off loopback).
    pub network: NetworkSummary,
    /// What else the result is conditional on, beyond the plan's confidence statement (e.g. a
    /// replay of files no digest vouches for); empty for most runs.
    pub caveats: Vec<String>,
    /// Refinement: one entry per level run (`null` without `[refinement]`).
    pub levels: Option<Vec<LevelSummary>>,
    /// The first level whose controller wins from the initial state (`null`: none, or no
    /// refinement).
    pub winning_level: Option<u32>,
    /// Refinement: why the finer levels were not run (`null` when they were, or without
    /// refinement).
    pub refinement_verdict: Option<String>,
    /// The result in words.
    pub result: String,
}

/// The report of a run.
pub fn report(r: &Resolved, plan: Plan, level: Level, facts: Facts) -> RunOutput {
    let Facts {
        skipped: skip,
        methods,
        max_slope,
        raised,
        simulations,
        nonfinite_detail,
        workers,
        simulators,
        audit,
        resumed,
        network,
        caveats,
        seconds,
        levels,
        winning_level,
        refinement_verdict: hopeless,
    } = facts;
    let initial = &r.initial;
    let (n, n_u) = (r.n(), r.input_grid.len());
    let Level {
        grid: final_grid,
        abs,
        bounds,
        solved:
            Solved {
                game,
                met_cells,
                target_set,
                cells,
            },
        ..
    } = level;
    let grid = &final_grid;
    let n_x = grid.len();

    let winning_cells = game.winning_cells();
    let winning_outside = (0..n_x)
        .filter(|&c| game.winning[c] && !target_set[c])
        .count();
    let initial_state_winning = initial
        .as_ref()
        .map(|x0| grid.cell_of(x0).map(|c| game.winning[c]).unwrap_or(false));
    let counts = abs.status_counts();
    let pair_status: BTreeMap<String, usize> = PairStatus::ALL
        .iter()
        .filter(|&&s| counts[s as usize] > 0)
        .map(|&s| (s.name().to_string(), counts[s as usize]))
        .collect();
    let valid_pairs = counts[PairStatus::Valid as usize];
    let outcome = Outcome {
        initial,
        grid,
        target_set: &target_set,
        winning_cells,
        winning_outside,
        initial_state_winning,
    };
    let mut result = if skip {
        format!(
            "No controller can come out, so nothing was sampled (--force samples anyway): {}.",
            plan.verdict.reason
        )
    } else if let Some(h) = &hopeless {
        format!("No controller from outside the target at any refinement level: {h}.")
    } else {
        outcome.words()
    };
    if !network.plaintext_off_loopback.is_empty() {
        result = format!("{result}\nWarning: {}.", network.note);
    }
    for c in &caveats {
        result = format!("{result}\nWarning: {c}.");
    }
    let summary = Summary {
        plan: plan.clone(),
        spec: r.spec.kind(),
        winning_cells,
        winning_cells_outside_target: winning_outside,
        initial_state_winning,
        valid_pairs,
        pair_status,
        lp_methods: methods,
        max_observed_slope: max_slope,
        lipschitz_raised_by_samples: raised,
        simulations_done: simulations,
        non_finite_pairs: counts[PairStatus::NonFinite as usize],
        non_finite_detail: nonfinite_detail,
        workers,
        simulators,
        audit,
        resumed,
        network,
        caveats,
        post_cells_median: post_cells_median(&abs, n, n_x, n_u),
        transitions: abs.transitions(),
        cells,
        seconds,
        levels,
        winning_level,
        refinement_verdict: hopeless.clone(),
        result,
    };
    RunOutput {
        plan,
        abstraction: abs,
        bounds,
        game,
        met_cells,
        target_set,
        summary,
        grid: final_grid,
    }
}

/// What the game gave, for the result in words.
struct Outcome<'a> {
    initial: &'a Option<Vec<f64>>,
    grid: &'a ddabs_common::grid::Grid,
    target_set: &'a [bool],
    winning_cells: usize,
    winning_outside: usize,
    initial_state_winning: Option<bool>,
}

impl Outcome<'_> {
    /// The result in words (`summary.json` `result`), "No controller" said as an honest result.
    fn words(&self) -> String {
        let (initial, grid) = (self.initial, self.grid);
        let winning_outside = self.winning_outside;
        let initial_in_target = initial
            .as_ref()
            .and_then(|x0| grid.cell_of(x0))
            .is_some_and(|c| self.target_set[c]);
        let initial_outside = initial
            .as_ref()
            .is_some_and(|x0| grid.cell_of(x0).is_none());
        match (self.winning_cells, self.initial_state_winning) {
            (0, _) => "No controller: no cell wins on this abstraction. This is an honest result, not a failure: \
                       either the growth bounds that hold under the stated guarantee are too wide for the specification \
                       on this grid (a finer grid, the covering guarantee or a smaller epsilon may then win), or no \
                       controller can meet the specification from any cell, which no grid changes (the plan's verdict \
                       and `summary.json` `diagnostics` say which widths the posts have)."
                .to_string(),
            (w, Some(true)) if initial_in_target && winning_outside == 0 => format!(
                "No controller outside the target: only the {w} target cells win (the specification already holds \
                 there), the initial state's among them."
            ),
            (w, Some(true)) if initial_in_target => format!(
                "A controller wins from {w} cells ({winning_outside} outside the target); the initial state lies in the \
                 target already."
            ),
            (w, Some(true)) => format!("A controller wins from {w} cells, the initial state's cell among them."),
            (w, Some(false)) if initial_outside => format!(
                "A controller wins from {w} cells, but the initial state {:?} lies outside the state space X (no cell of \
                 the grid holds it): no guarantee from there.",
                initial.as_deref().unwrap_or_default()
            ),
            (w, Some(false)) => format!(
                "A controller wins from {w} cells, but not from the initial state's cell: no guarantee from there."
            ),
            (w, None) => format!("A controller wins from {w} cells."),
        }
    }
}

/// Per input and coordinate, the median width of the valid posts in cells (`summary.json`
/// `post_cells_median`; empty for an input without a valid post).
fn post_cells_median(abs: &Abstraction, n: usize, n_x: usize, n_u: usize) -> Vec<Vec<u32>> {
    use rayon::prelude::*;
    // per input and dimension, how many valid posts have each extent: one pass over the pairs in
    // their order, on the pool, whatever the number of inputs
    let add = |mut a: Vec<Vec<u64>>, b: Vec<Vec<u64>>| {
        for (x, y) in a.iter_mut().zip(b) {
            if x.len() < y.len() {
                x.resize(y.len(), 0);
            }
            for (xe, ye) in x.iter_mut().zip(y) {
                *xe += ye;
            }
        }
        a
    };
    let hist = (0..n_x)
        .into_par_iter()
        .with_min_len(1 << 12)
        .fold(
            || vec![Vec::<u64>::new(); n_u * n],
            |mut h, c| {
                for u in 0..n_u {
                    let p = c * n_u + u;
                    if abs.valid(p) {
                        for k in 0..n {
                            let (e, v) = (abs.extent(p, k) as usize, &mut h[u * n + k]);
                            if v.len() <= e {
                                v.resize(e + 1, 0);
                            }
                            v[e] += 1;
                        }
                    }
                }
                h
            },
        )
        .reduce(|| vec![Vec::new(); n_u * n], add);
    (0..n_u)
        .map(|u| {
            (0..n)
                .map(|k| {
                    // the element a sort of the post widths would put at len / 2
                    let h = &hist[u * n + k];
                    let len: u64 = h.iter().sum();
                    let mut seen = 0;
                    h.iter()
                        .position(|&c| {
                            seen += c;
                            seen > len / 2
                        })
                        .map(|e| e as u32 + 1)
                })
                .collect::<Option<Vec<u32>>>()
                .unwrap_or_default()
        })
        .collect()
}

/// Writes a run's outputs into `dir`: `summary.json`, `controller.scs` (not for an LTL
/// specification whose controller needs memory), `controller.json` (LTL specifications),
/// `abstraction.bin`.
/// Each file is written to a temporary name and renamed, so a reader never sees half a file.
pub fn write_outputs(r: &Resolved, out: &RunOutput, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    // the abstraction (the largest file by far) on a thread of its own, beside the others
    std::thread::scope(|scope| {
        let abstraction = scope.spawn(|| {
            let path = dir.join("abstraction.bin");
            let tail = output::TailRef {
                state_grid: &out.grid,
                input_grid: &r.input_grid,
                abstraction: &out.abstraction,
                game: &out.game,
                target: &out.met_cells,
            };
            match out.bounds.in_memory() {
                Some(b) => {
                    let file = output::AbstractionRef {
                        state_grid: tail.state_grid,
                        input_grid: tail.input_grid,
                        abstraction: tail.abstraction,
                        center: &b.center,
                        radius: &b.radius,
                        game: tail.game,
                        target: tail.target,
                    };
                    output::write_abstraction(&path, &file)
                }
                // the bounds are in the file already: the rest goes after them
                None => out
                    .bounds
                    .finish_file(&path, |w| output::encode_tail(w, &tail, 1 << 14, 64)),
            }
        });
        let rest = write_small_outputs(r, out, dir);
        let abstraction = abstraction
            .join()
            .unwrap_or_else(|_| Err(anyhow::anyhow!("writing abstraction.bin panicked")));
        rest.and(abstraction)
    })
}

/// [`write_outputs`]' files but `abstraction.bin`.
fn write_small_outputs(r: &Resolved, out: &RunOutput, dir: &Path) -> Result<()> {
    // the configuration as run, so that `ddabs falsify` can rebuild the simulator
    output::write_atomic(&dir.join("config.toml"), r.text.as_bytes())?;
    let summary = serde_json::to_string_pretty(&out.summary)? + "\n";
    output::write_atomic(&dir.join("summary.json"), summary.as_bytes())?;
    // a HOA automaton next to the copy, where its relative path finds it again
    if let Some((file, hoa)) = r.spec.ltl().and_then(|l| l.automaton.as_ref()) {
        let rel = Path::new(file);
        if rel.is_relative()
            && rel
                .components()
                .all(|c| matches!(c, std::path::Component::Normal(_)))
        {
            let target = dir.join(rel);
            if let Some(p) = target.parent() {
                std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
            }
            output::write_atomic(&target, hoa.as_bytes())?;
        }
    }
    let scs_path = dir.join("controller.scs");
    let json_path = dir.join("controller.json");
    let recurrence_memory = out.game.controller.allowed.len() > 1 && r.spec.ltl().is_none();
    match r.spec.ltl() {
        None if recurrence_memory => {
            let json = output::controller_json_recurrence(&out.grid, &r.input_grid, &out.game);
            output::write_atomic(&json_path, json.as_bytes())?;
            match std::fs::remove_file(&scs_path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(e).with_context(|| format!("removing {}", scs_path.display()))
                }
                _ => {}
            }
        }
        Some(ltl) => {
            let json = output::controller_json(ltl, &out.grid, &r.input_grid, &out.game);
            output::write_atomic(&json_path, json.as_bytes())?;
            if output::ltl_needs_memory(ltl, &out.game) {
                // a controller with memory has no SCOTS form: no stale one from an earlier run
                match std::fs::remove_file(&scs_path) {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                        return Err(e).with_context(|| format!("removing {}", scs_path.display()))
                    }
                    _ => {}
                }
            }
        }
        None => {
            let _ = std::fs::remove_file(&json_path);
        }
    }
    if !recurrence_memory
        && r.spec
            .ltl()
            .is_none_or(|l| !output::ltl_needs_memory(l, &out.game))
    {
        let scs = output::controller_scs(&out.grid, &r.input_grid, &out.game, &out.met_cells);
        output::write_atomic(&scs_path, scs.as_bytes())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ddabs_common::grid::{Grid, GridConvention};

    /// The medians from the extents' counts are those of sorting every valid post's width (the
    /// oracle), input by input and coordinate by coordinate, with an input that has no valid post.
    #[test]
    fn post_medians_are_those_of_a_sort() {
        let g = Grid::new(GridConvention::Tile, &[0.0, 0.0], &[60.0, 9.0], &[1.0, 1.0]).unwrap();
        let n_u = 4;
        let mut abs = Abstraction::new(&g, n_u);
        for p in 0..abs.pairs() {
            let r = ddabs_common::rng::mix(p as u64);
            let valid = p % n_u != 3 && !r.is_multiple_of(5);
            let lo = [(r >> 8) as u32 % 30, (r >> 16) as u32 % 5];
            let hi = [lo[0] + (r >> 24) as u32 % 29, lo[1] + (r >> 32) as u32 % 4];
            let st = if valid {
                PairStatus::Valid
            } else {
                PairStatus::OutOfDomain
            };
            abs.set(p, st, &lo, &hi);
        }
        let oracle: Vec<Vec<u32>> = (0..n_u)
            .map(|u| {
                (0..2)
                    .map(|k| {
                        let mut w: Vec<u32> = (0..abs.n_x)
                            .map(|c| c * n_u + u)
                            .filter(|&p| abs.valid(p))
                            .map(|p| {
                                let (lo, hi) = abs.post(p);
                                hi[k] - lo[k] + 1
                            })
                            .collect();
                        w.sort_unstable();
                        w.get(w.len() / 2).copied()
                    })
                    .collect::<Option<Vec<u32>>>()
                    .unwrap_or_default()
            })
            .collect();
        assert!(oracle[3].is_empty() && !oracle[0].is_empty());
        assert_eq!(post_cells_median(&abs, 2, abs.n_x, n_u), oracle);
        // widths 1, 1, 2, 2: a sort puts 2 at index 2 (the lower middle would be 1)
        let g = Grid::new(GridConvention::Tile, &[0.0], &[4.0], &[1.0]).unwrap();
        let mut abs = Abstraction::new(&g, 1);
        for (p, w) in [1u32, 2, 1, 2].into_iter().enumerate() {
            abs.set(p, PairStatus::Valid, &[0], &[w - 1]);
        }
        assert_eq!(post_cells_median(&abs, 1, 4, 1), vec![vec![2]]);
    }
}
