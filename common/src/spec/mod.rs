//! The specification: one variant per objective, each with its own sets, in a module of its
//! own that holds what the objective means — its sets checked from `[spec]`, their cells
//! classified on a grid, its game, and its judge of a closed loop. A new game kind is one module
//! here and one variant of [`Spec`]; every `match` on [`Spec`] names each variant, so the
//! compiler finds each place that must handle a new one.
//!
//! Parsing a string is not I/O: an automaton file is read by the caller's `read`.

pub mod ltl;
pub mod reach_and_stay;
pub mod reach_avoid;
pub mod recurrence;
pub mod safety;

pub use ltl::{LtlSpec, LtlTrace};
pub use reach_and_stay::ReachAndStay;
pub use reach_avoid::ReachAvoid;
pub use recurrence::Recurrence;
pub use safety::Safety;

use crate::abstraction::Abstraction;
use crate::games::GameResult;
use crate::grid::{Aabb, Grid};
use crate::located::{err, err_at, ConfigError};
use crate::sets::{Polytope, Region, Shape};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use toml::Spanned;

/// One set member: a box `lo`/`hi`, or half-spaces `h x <= rhs` (`< rhs` when `strict`).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SetEntry {
    /// Box lower corner.
    pub lo: Option<Vec<f64>>,
    /// Box upper corner.
    pub hi: Option<Vec<f64>>,
    /// Half-space normals (rows).
    pub h: Option<Vec<Vec<f64>>>,
    /// Half-space offsets.
    pub rhs: Option<Vec<f64>>,
    /// Strict inequalities (open set).
    #[serde(default)]
    pub strict: bool,
}

/// The game to solve.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum SpecKind {
    /// Stay in `safe` forever.
    Safety,
    /// Reach `target` while avoiding `avoid`.
    ReachAvoid,
    /// Eventually always `target`, never `avoid`.
    ReachAndStay,
    /// Visit every set of `targets` infinitely often, never `avoid`.
    Recurrence,
    /// An LTL formula over the propositions of `[spec.labels]` (the syntactically safe and
    /// co-safe fragments so far).
    Ltl,
}

impl SpecKind {
    /// Whether the specification holds for good once the state is in the target (reach-avoid):
    /// the controller has no input there and a closed loop is done.
    pub fn met_in_target(self) -> bool {
        match self {
            SpecKind::ReachAvoid => true,
            SpecKind::Safety | SpecKind::ReachAndStay | SpecKind::Recurrence | SpecKind::Ltl => {
                false
            }
        }
    }

    /// Whether a closed loop that follows the controller to the horizon has done what the
    /// objective asks of a finite trace (safety, recurrence and LTL; a reach objective must
    /// also reach).
    pub fn followed_is_kept(self) -> bool {
        match self {
            SpecKind::Safety | SpecKind::Recurrence | SpecKind::Ltl => true,
            SpecKind::ReachAvoid | SpecKind::ReachAndStay => false,
        }
    }

    /// Whether reaching a target cell counts as "reached" (reach objectives; recurrence counts
    /// rounds instead, safety has no target, LTL reads its automaton).
    pub fn reaches(self) -> bool {
        match self {
            SpecKind::ReachAvoid | SpecKind::ReachAndStay | SpecKind::Safety | SpecKind::Ltl => {
                true
            }
            SpecKind::Recurrence => false,
        }
    }
}

/// `[spec]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpecSection {
    /// The game.
    pub kind: SpecKind,
    /// Initial state (reported: does the controller win from it?).
    pub initial: Option<Spanned<Vec<f64>>>,
    /// Target (reach-avoid, reach-and-stay).
    #[serde(default)]
    pub target: Vec<Spanned<SetEntry>>,
    /// Avoid set.
    #[serde(default)]
    pub avoid: Vec<Spanned<SetEntry>>,
    /// Safe set (safety).
    #[serde(default)]
    pub safe: Vec<Spanned<SetEntry>>,
    /// Targets (recurrence): each a list of set members.
    #[serde(default)]
    pub targets: Vec<Vec<Spanned<SetEntry>>>,
    /// Widens every avoid member by this much in every coordinate (∞-norm) before cells are
    /// classified: more cells become obstacles, never fewer (SCOTS's examples use 1e-10).
    #[serde(default)]
    pub avoid_margin: f64,
    /// The LTL formula (`kind = "ltl"`).
    pub formula: Option<Spanned<String>>,
    /// A deterministic ω-automaton in the HOA format, a file relative to the configuration's
    /// folder (`kind = "ltl"`, instead of `formula`).
    pub automaton: Option<Spanned<String>>,
    /// The propositions of the formula, each a union of boxes or half-spaces (`kind = "ltl"`).
    #[serde(default)]
    pub labels: std::collections::BTreeMap<String, Vec<Spanned<SetEntry>>>,
}

/// The resolved specification, checked: the objective and its sets.
#[derive(Clone, Debug, PartialEq)]
pub enum Spec {
    /// Stay in `safe` forever (never in `avoid`).
    Safety(Safety),
    /// Reach `target` while avoiding `avoid`.
    ReachAvoid(ReachAvoid),
    /// Eventually always `target`, never `avoid`.
    ReachAndStay(ReachAndStay),
    /// Visit every target infinitely often, never `avoid`.
    Recurrence(Recurrence),
    /// An LTL formula or a HOA automaton over labelled sets.
    Ltl(LtlSpec),
}

/// The set a closed loop is "in the target" for, as the plan and the closed-loop tools name it.
pub struct Goal<'a> {
    /// The set.
    pub set: &'a Region,
    /// Its name for people ("target", "safe set").
    pub what: &'static str,
    /// Its key in the configuration.
    pub key: &'static str,
}

impl Goal<'_> {
    /// A reach objective's goal: its target.
    fn target(set: &Region) -> Goal<'_> {
        Goal {
            set,
            what: "target",
            key: "spec.target",
        }
    }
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

    /// `cells` without the cells that may meet the avoid set.
    fn minus_avoid(&self, cells: Vec<bool>) -> Vec<bool> {
        cells
            .into_iter()
            .zip(&self.avoid)
            .map(|(a, b)| a && !b)
            .collect()
    }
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

/// What a closed loop did, as an objective's judge reads it (`ddabs simulate`): the first step
/// in each kind of set, and the automaton's or the recurrence modes' record.
pub struct ClosedLoop<'a> {
    /// Steps simulated.
    pub steps: u64,
    /// First step in the target (for LTL: at which every continuation satisfies the formula).
    pub reached_at: Option<u64>,
    /// First step in the avoid set.
    pub avoided_failed_at: Option<u64>,
    /// First step outside the controller's winning domain (and not in the target).
    pub left_winning_at: Option<u64>,
    /// Whether the last state lay in the target.
    pub ends_in_target: bool,
    /// LTL: what the automaton did.
    pub ltl: Option<&'a LtlTrace>,
    /// Recurrence: the steps at which a round through every target ended.
    pub rounds: &'a [u64],
    /// Recurrence: the controller's modes (one per target).
    pub modes: usize,
}

impl Spec {
    /// Checks `[spec]`'s sets against the state dimension `n` and against the objective (each
    /// set the objective needs is given, none it does not use), with the line of each key.
    pub fn resolve(
        text: &str,
        sp: &SpecSection,
        n: usize,
        read: &dyn Fn(&str) -> Result<String, String>,
    ) -> Result<Spec, ConfigError> {
        let sets = Sets { text, sp, n };
        let ltl = ltl::resolve(text, sp, n, read)?;
        Ok(match sp.kind {
            SpecKind::Safety => Spec::Safety(Safety::resolve(&sets)?),
            SpecKind::ReachAvoid => Spec::ReachAvoid(ReachAvoid::resolve(&sets)?),
            SpecKind::ReachAndStay => Spec::ReachAndStay(ReachAndStay::resolve(&sets)?),
            SpecKind::Recurrence => Spec::Recurrence(Recurrence::resolve(&sets)?),
            SpecKind::Ltl => {
                sets.unused(
                    &["target", "avoid", "safe", "targets"],
                    "an ltl spec names its sets in `spec.labels` (and the formula)",
                )?;
                Spec::Ltl(ltl.expect("an ltl spec has a formula or an automaton"))
            }
        })
    }

    /// The objective's tag, as `[spec] kind` names it.
    pub fn kind(&self) -> SpecKind {
        match self {
            Spec::Safety(_) => SpecKind::Safety,
            Spec::ReachAvoid(_) => SpecKind::ReachAvoid,
            Spec::ReachAndStay(_) => SpecKind::ReachAndStay,
            Spec::Recurrence(_) => SpecKind::Recurrence,
            Spec::Ltl(_) => SpecKind::Ltl,
        }
    }

    /// The avoid set (empty when none was given); `None` for LTL, whose sets are labels.
    pub fn avoid(&self) -> Option<&Region> {
        match self {
            Spec::Safety(s) => Some(&s.avoid),
            Spec::ReachAvoid(s) => Some(&s.avoid),
            Spec::ReachAndStay(s) => Some(&s.avoid),
            Spec::Recurrence(s) => Some(&s.avoid),
            Spec::Ltl(_) => None,
        }
    }

    /// The LTL specification, for `kind = "ltl"`.
    pub fn ltl(&self) -> Option<&LtlSpec> {
        match self {
            Spec::Ltl(l) => Some(l),
            Spec::Safety(_) | Spec::ReachAvoid(_) | Spec::ReachAndStay(_) | Spec::Recurrence(_) => {
                None
            }
        }
    }

    /// The one set a closed loop is judged "in" (the safe set, or the target); none for
    /// recurrence (several targets) and LTL (an automaton).
    pub fn goal(&self) -> Option<Goal<'_>> {
        match self {
            Spec::Safety(s) => Some(s.goal()),
            Spec::ReachAvoid(s) => Some(s.goal()),
            Spec::ReachAndStay(s) => Some(s.goal()),
            Spec::Recurrence(_) | Spec::Ltl(_) => None,
        }
    }

    /// Every set the specification names, with its name: the goal, the targets, the avoid set,
    /// the labels.
    pub fn regions(&self) -> Vec<(String, &Region)> {
        let mut out: Vec<(String, &Region)> = self
            .goal()
            .map(|g| (g.what.to_string(), g.set))
            .into_iter()
            .collect();
        match self {
            Spec::Recurrence(r) => out.extend(
                r.targets
                    .iter()
                    .enumerate()
                    .map(|(i, t)| (format!("target {i}"), t)),
            ),
            Spec::Ltl(l) => out.extend(
                l.dfa
                    .props
                    .iter()
                    .zip(&l.labels)
                    .map(|(p, set)| (format!("label {p}"), set)),
            ),
            Spec::Safety(_) | Spec::ReachAvoid(_) | Spec::ReachAndStay(_) => {}
        }
        out.extend(self.avoid().map(|a| ("avoid set".to_string(), a)));
        out
    }

    /// Classifies the sets the objective uses on `grid`.
    pub fn classify(&self, grid: &Grid) -> Classified {
        let n_x = grid.len();
        let avoid = match self.avoid() {
            Some(a) if !a.is_empty() => a.cells_meeting(grid),
            _ => vec![false; n_x],
        };
        let mut sets = Classified {
            avoid,
            safe: vec![false; n_x],
            target: vec![false; n_x],
            targets: Vec::new(),
        };
        match self {
            Spec::Safety(s) => sets.safe = sets.minus_avoid(s.safe.cells_inside(grid)),
            Spec::ReachAvoid(s) => sets.target = sets.minus_avoid(s.target.cells_inside(grid)),
            Spec::ReachAndStay(s) => sets.target = sets.minus_avoid(s.target.cells_inside(grid)),
            Spec::Recurrence(s) => {
                sets.targets = s
                    .targets
                    .iter()
                    .map(|t| sets.minus_avoid(t.cells_inside(grid)))
                    .collect()
            }
            Spec::Ltl(_) => {}
        }
        sets
    }

    /// Classifies the sets on `grid` and solves the objective's game on `abs`.
    pub fn solve(&self, grid: &Grid, abs: &Abstraction) -> Solved {
        let sets = self.classify(grid);
        let mut cells = BTreeMap::new();
        cells.insert("obstacle".to_string(), count(&sets.avoid));
        let target_set = sets.target_set();
        let (game, met_cells) = match self {
            Spec::Safety(s) => s.solve(abs, &sets, &mut cells),
            Spec::ReachAvoid(s) => s.solve(abs, &sets, &mut cells),
            Spec::ReachAndStay(s) => s.solve(abs, &sets, &mut cells),
            Spec::Recurrence(s) => s.solve(abs, &sets, &mut cells),
            Spec::Ltl(l) => l.solve(grid, abs, &mut cells),
        };
        Solved {
            game,
            met_cells,
            target_set,
            cells,
        }
    }

    /// Whether a closed loop of sampling time `tau` met the objective, and the verdict in words.
    pub fn judge(&self, run: &ClosedLoop, tau: f64) -> (bool, String) {
        match self {
            Spec::Safety(s) => s.judge(run),
            Spec::ReachAvoid(s) => s.judge(run, tau),
            Spec::ReachAndStay(s) => s.judge(run, tau),
            Spec::Recurrence(s) => s.judge(run),
            Spec::Ltl(l) => l.judge(run, tau),
        }
    }

    /// What a closed loop of `steps` steps must do, in words.
    pub fn objective(&self, steps: u64) -> String {
        match self {
            Spec::Safety(_) => format!("stay in the safe set for {steps} steps"),
            Spec::ReachAvoid(_) => "reach the target without meeting an obstacle".to_string(),
            Spec::ReachAndStay(_) => {
                format!("reach the target and stay in it, horizon {steps} steps")
            }
            Spec::Recurrence(_) => "visit every target again and again".to_string(),
            Spec::Ltl(l) => format!("the LTL formula {:?}", l.formula),
        }
    }
}

/// Cells marked in `v`.
fn count(v: &[bool]) -> usize {
    v.iter().filter(|&&b| b).count()
}

/// `[spec]`'s sets as written, for the objectives' `resolve`: each set checked against the
/// state dimension, with its key's line.
struct Sets<'a> {
    text: &'a str,
    sp: &'a SpecSection,
    n: usize,
}

impl Sets<'_> {
    /// The entries of set `key` (`target`, `avoid`, `safe`; `targets` has its own), with the
    /// span of the first.
    fn entries(&self, key: &str) -> &[Spanned<SetEntry>] {
        match key {
            "target" => &self.sp.target,
            "avoid" => &self.sp.avoid,
            "safe" => &self.sp.safe,
            _ => &[],
        }
    }

    /// Set `key` as a region (empty when not given).
    fn region(&self, key: &str) -> Result<Region, ConfigError> {
        region(self.text, &format!("spec.{key}"), self.entries(key), self.n)
    }

    /// The avoid set, widened by `avoid_margin`.
    fn avoid(&self) -> Result<Region, ConfigError> {
        widened(self.region("avoid")?, self.sp.avoid_margin)
    }

    /// A reach objective's sets (`what` names it): `spec.target` (needed) and `spec.avoid`; a
    /// safe set or targets are refused.
    fn target_and_avoid(&self, what: &str) -> Result<(Region, Region), ConfigError> {
        self.unused(
            &["safe", "targets"],
            &format!("{what} has `spec.target` and `spec.avoid`"),
        )?;
        Ok((self.needed("target", what)?, self.avoid()?))
    }

    /// Set `key`, which the objective needs: refused when not given.
    fn needed(&self, key: &str, what: &str) -> Result<Region, ConfigError> {
        let r = self.region(key)?;
        if r.is_empty() {
            return Err(err(format!("{what} needs `spec.{key}`")));
        }
        Ok(r)
    }

    /// Refuses any of the sets `keys` that is given: the objective `what` does not use it, and a
    /// set written but silently left out would be a specification the controller never saw.
    fn unused(&self, keys: &[&str], what: &str) -> Result<(), ConfigError> {
        for key in keys {
            let (given, first) = match *key {
                "targets" => (
                    !self.sp.targets.is_empty(),
                    self.sp.targets.iter().flatten().next(),
                ),
                k => (!self.entries(k).is_empty(), self.entries(k).first()),
            };
            if given {
                let message = format!(
                    "`spec.{key}` is not used by this objective: {what}; remove it or change `spec.kind`"
                );
                return Err(match first {
                    Some(e) => err_at(self.text, e.span(), message),
                    None => err(message),
                });
            }
        }
        Ok(())
    }
}

/// A union of set members as a region, each checked against the state dimension `n`.
fn region(
    text: &str,
    key: &str,
    entries: &[Spanned<SetEntry>],
    n: usize,
) -> Result<Region, ConfigError> {
    let mut shapes = Vec::new();
    for e in entries {
        let at = |m: String| err_at(text, e.span(), format!("`{key}`: {m}"));
        let s = e.get_ref();
        match (&s.lo, &s.hi, &s.h, &s.rhs) {
            (Some(lo), Some(hi), None, None) => {
                if lo.len() != n || hi.len() != n {
                    return Err(at(format!(
                        "a box needs {n} coordinates (the state dimension), got lo {} and hi {}",
                        lo.len(),
                        hi.len()
                    )));
                }
                let b = Aabb::new(lo.clone(), hi.clone());
                b.validate().map_err(at)?;
                shapes.push(Shape::Box(b));
            }
            (None, None, Some(h), Some(rhs)) => {
                if h.len() != rhs.len() || h.is_empty() {
                    return Err(at(format!(
                        "`h` has {} rows but `rhs` has {} entries",
                        h.len(),
                        rhs.len()
                    )));
                }
                if let Some(r) = h.iter().find(|r| r.len() != n) {
                    return Err(at(format!(
                        "a row of `h` has {} entries, the state dimension is {n}",
                        r.len()
                    )));
                }
                if h.iter().flatten().chain(rhs).any(|v| !v.is_finite()) {
                    return Err(at("half-space data must be finite".into()));
                }
                shapes.push(Shape::Polytope(Polytope {
                    h_mat: h.clone(),
                    h_vec: rhs.clone(),
                    strict: s.strict,
                }));
            }
            _ => {
                return Err(at(
                    "each entry is either a box (`lo` and `hi`) or half-spaces (`h` and `rhs`)"
                        .into(),
                ))
            }
        }
    }
    Ok(Region { shapes })
}

/// `region` widened by `margin` in the infinity norm: boxes grow by `margin` per side, half-spaces
/// `h x <= rhs` move out by `margin · Σ_j |h_j|`.
fn widened(mut region: Region, margin: f64) -> Result<Region, ConfigError> {
    if !(margin.is_finite() && margin >= 0.0) {
        return Err(ConfigError {
            line: None,
            message: format!("`spec.avoid_margin` must be finite and >= 0, got {margin}"),
        });
    }
    if margin == 0.0 {
        return Ok(region);
    }
    for s in &mut region.shapes {
        match s {
            Shape::Box(b) => {
                b.lo.iter_mut().for_each(|v| *v -= margin);
                b.hi.iter_mut().for_each(|v| *v += margin);
            }
            Shape::Polytope(p) => {
                for (row, rhs) in p.h_mat.iter().zip(p.h_vec.iter_mut()) {
                    *rhs += margin * row.iter().map(|v| v.abs()).sum::<f64>();
                }
            }
        }
    }
    Ok(region)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One step of a closed loop: in the target, in the avoid set, in the winning domain.
    #[derive(Clone, Copy)]
    struct Step {
        target: bool,
        avoid: bool,
        winning: bool,
    }

    /// Every trace of `len` steps over the three flags.
    fn traces(len: usize) -> Vec<Vec<Step>> {
        (0..1u32 << (3 * len))
            .map(|code| {
                (0..len)
                    .map(|i| Step {
                        target: code >> (3 * i) & 1 == 1,
                        avoid: code >> (3 * i + 1) & 1 == 1,
                        winning: code >> (3 * i + 2) & 1 == 1,
                    })
                    .collect()
            })
            .collect()
    }

    /// The trace as `ddabs simulate` records it: the first step of each kind.
    fn recorded(t: &[Step]) -> ClosedLoop<'static> {
        let first = |f: &dyn Fn(&Step) -> bool| t.iter().position(f).map(|k| k as u64);
        ClosedLoop {
            steps: t.len() as u64 - 1,
            reached_at: first(&|s| s.target),
            avoided_failed_at: first(&|s| s.avoid),
            left_winning_at: first(&|s| !s.winning && !s.target),
            ends_in_target: t.last().unwrap().target,
            ltl: None,
            rounds: &[],
            modes: 1,
        }
    }

    fn empty() -> Region {
        Region { shapes: Vec::new() }
    }

    /// The judges against the objectives' finite-trace meaning, evaluated on every trace of up
    /// to five steps: reach-avoid — some step in the target with no avoid step up to it;
    /// reach-and-stay — some step in the target, no avoid step, the last in the target;
    /// safety — every step in the winning domain (or the target) and none in the avoid set.
    #[test]
    fn the_judges_read_every_short_trace_as_their_objective_means() {
        let reach_avoid = Spec::ReachAvoid(ReachAvoid {
            target: empty(),
            avoid: empty(),
        });
        let reach_stay = Spec::ReachAndStay(ReachAndStay {
            target: empty(),
            avoid: empty(),
        });
        let safety = Spec::Safety(Safety {
            safe: empty(),
            avoid: empty(),
        });
        let mut checked = 0;
        for len in 1..=5 {
            for t in traces(len) {
                let run = recorded(&t);
                let ra = (0..t.len()).any(|k| t[k].target && t[..=k].iter().all(|s| !s.avoid));
                let rs = t.iter().any(|s| s.target)
                    && t.iter().all(|s| !s.avoid)
                    && t[t.len() - 1].target;
                let sf = t.iter().all(|s| (s.winning || s.target) && !s.avoid);
                assert_eq!(reach_avoid.judge(&run, 0.5).0, ra);
                assert_eq!(reach_stay.judge(&run, 0.5).0, rs);
                assert_eq!(safety.judge(&run, 0.5).0, sf);
                checked += 1;
            }
        }
        assert_eq!(checked, 8 + 64 + 512 + 4096 + 32768);
    }

    /// Recurrence over a finite horizon: met when the loop stayed winning and its last round
    /// through every target ended in the second half; LTL: broken, met, or judged by the last
    /// good transition.
    #[test]
    fn recurrence_and_ltl_judges_follow_their_rounds_and_their_automaton() {
        let rec = Spec::Recurrence(Recurrence {
            targets: vec![empty(), empty()],
            avoid: empty(),
        });
        let mut run = recorded(
            &[Step {
                target: false,
                avoid: false,
                winning: true,
            }; 11],
        );
        run.modes = 2;
        for (rounds, met) in [(&[][..], false), (&[3][..], false), (&[3, 5][..], true)] {
            run.rounds = rounds;
            assert_eq!(rec.judge(&run, 1.0).0, met, "{rounds:?}");
        }
        run.modes = 1;
        run.rounds = &[];
        assert!(
            rec.judge(&run, 1.0).0,
            "one target: staying in the domain is all"
        );
        run.left_winning_at = Some(4);
        assert!(!rec.judge(&run, 1.0).0);

        let ltl = Spec::Ltl(LtlSpec {
            formula: "F a".into(),
            automaton: None,
            dfa: crate::ltl::translate(&crate::ltl::parse("F a").unwrap()).unwrap(),
            labels: vec![empty()],
        });
        let judged = |tr: Option<&LtlTrace>| {
            let run = ClosedLoop {
                steps: 10,
                reached_at: None,
                avoided_failed_at: None,
                left_winning_at: None,
                ends_in_target: false,
                ltl: tr,
                rounds: &[],
                modes: 1,
            };
            ltl.judge(&run, 1.0).0
        };
        let trace = |met_at, broken_at, good, last_good_at| LtlTrace {
            met_at,
            broken_at,
            good,
            last_good_at,
            ..Default::default()
        };
        assert!(judged(Some(&trace(Some(3), None, 0, None))));
        assert!(!judged(Some(&trace(Some(3), Some(2), 0, None))), "broken");
        assert!(
            !judged(Some(&trace(None, None, 2, Some(4)))),
            "the last good transition in the first half"
        );
        assert!(judged(Some(&trace(None, None, 2, Some(6)))));
        assert!(judged(Some(&trace(None, None, 0, None))), "nothing seen");
        assert!(!judged(None), "no automaton record");
    }
}
