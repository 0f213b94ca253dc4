//! LTL: a formula (the safe, co-safe, recurrence and persistence fragments) or a deterministic
//! HOA automaton over labelled sets; its game is the product of the abstraction with the
//! automaton ([`crate::product`]), and a closed loop is judged by the automaton's run.

use super::{err_at, region, ClosedLoop, ConfigError, SpecKind, SpecSection};
use crate::abstraction::Abstraction;
use crate::games::{self, GameResult};
use crate::grid::Grid;
use crate::sets::Region;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// An LTL specification, checked and translated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LtlSpec {
    /// The formula as written (or `automaton FILE`).
    pub formula: String,
    /// The automaton file (`[spec] automaton`) and its text, when it came from one.
    pub automaton: Option<(String, String)>,
    /// Its minimal deterministic automaton (propositions in order of first appearance).
    pub dfa: crate::ltl::Dfa,
    /// The set of each proposition, in the automaton's order.
    pub labels: Vec<Region>,
}

impl LtlSpec {
    /// The letter of a state: bit i when it lies in proposition i's set (closed loops read
    /// the labels of actual states, not of cells).
    pub fn letter(&self, x: &[f64]) -> u64 {
        self.labels
            .iter()
            .enumerate()
            .filter(|(_, set)| set.contains(x))
            .fold(0, |a, (i, _)| a | 1 << i)
    }
}

/// What an LTL specification's automaton did along a closed loop.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LtlTrace {
    /// Transitions of priority 1 (may occur only finitely often).
    pub bad: u64,
    /// Transitions of priority 2 (must occur infinitely often).
    pub good: u64,
    /// The step of the last good transition.
    pub last_good_at: Option<u64>,
    /// The step at which the specification was met for good.
    pub met_at: Option<u64>,
    /// The step at which it was broken for good.
    pub broken_at: Option<u64>,
    /// The automaton's state at the end.
    pub state: usize,
}

impl LtlSpec {
    /// The product game on `abs`: a cell wins from the automaton's start state; the cells
    /// where the specification is already met (value 0 there) and each label's cells counted.
    pub(super) fn solve(
        &self,
        grid: &Grid,
        abs: &Abstraction,
        cells: &mut BTreeMap<String, usize>,
    ) -> (GameResult, Vec<bool>) {
        let n_x = grid.len();
        let labels = cell_labels(self, grid);
        for (name, set) in self.dfa.props.iter().zip(&self.labels) {
            cells.insert(
                format!("label_{name}"),
                super::count(&set.cells_meeting(grid)),
            );
        }
        let prod = crate::product::solve(abs, &self.dfa, &labels);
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

    /// A closed loop met the formula when its automaton reached an accept-all state and never
    /// the rejecting one; over a finite horizon an ω-objective is judged by a good transition
    /// in the second half.
    pub(super) fn judge(&self, run: &ClosedLoop, tau: f64) -> (bool, String) {
        let t = |s: u64| s as f64 * tau;
        let Some(tr) = run.ltl else {
            return (false, "no automaton".into());
        };
        if let Some(k) = tr.broken_at {
            (
                false,
                format!("broke the specification at step {k} (t = {})", t(k)),
            )
        } else if let Some(k) = tr.met_at {
            (
                true,
                format!(
                    "met the specification at step {k} (t = {}): every continuation satisfies it",
                    t(k)
                ),
            )
        } else if run.left_winning_at.is_some() {
            (false, "left the controller's winning domain".to_string())
        } else {
            // an ω-objective over a finite horizon: what the automaton saw
            let recent = tr.last_good_at.is_some_and(|g| g * 2 >= run.steps);
            let met = recent || tr.good == 0 && tr.bad == 0;
            (
                met,
                format!(
                    "followed the controller for {} steps: {} good automaton transitions (priority 2; the last at step {}), {} bad ones (priority 1); an ω-objective is judged here by a good transition in the second half of the horizon",
                    run.steps,
                    tr.good,
                    tr.last_good_at.map_or("none".to_string(), |g| g.to_string()),
                    tr.bad
                ),
            )
        }
    }
}

/// The letters each cell may carry under an LTL specification's labels: a proposition holds
/// for sure in a cell inside its set, may hold in a cell that meets it (the adversary chooses),
/// and does not hold elsewhere (docs/method.md, "LTL specifications"). A label box's face that
/// lies on a grid line up to the rounding of the cell faces counts as on it, as a target's does
/// ([`crate::sets::Region::cells_inside`]); meeting is decided exactly (a cell that may meet a
/// set stays undecided).
pub fn cell_labels(ltl: &LtlSpec, grid: &Grid) -> crate::product::Labels {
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

/// `[spec] formula` and `[spec.labels]`: parsed (errors at the formula's line and column),
/// every proposition labelled, translated.
pub(super) fn resolve(
    text: &str,
    sp: &SpecSection,
    n: usize,
    read: &dyn Fn(&str) -> Result<String, String>,
) -> Result<Option<LtlSpec>, ConfigError> {
    if let Some(a) = &sp.automaton {
        if sp.kind != SpecKind::Ltl {
            return Err(err_at(
                text,
                a.span(),
                "`spec.automaton` needs kind = \"ltl\"",
            ));
        }
        if let Some(f) = &sp.formula {
            return Err(err_at(
                text,
                f.span(),
                "give `spec.formula` or `spec.automaton`, not both",
            ));
        }
        let path = a.get_ref();
        let hoa = read(path).map_err(|e| {
            err_at(
                text,
                a.span(),
                format!("`spec.automaton`: cannot read {path}: {e}"),
            )
        })?;
        let dfa = crate::hoa::parse(&hoa)
            .map_err(|e| err_at(text, a.span(), format!("`spec.automaton` {path}: {e}")))?;
        let mut labels = Vec::new();
        for p in &dfa.props {
            let Some(entries) = sp.labels.get(p) else {
                return Err(err_at(
                    text,
                    a.span(),
                    format!("`spec.automaton`: proposition `{p}` has no set in [spec.labels]"),
                ));
            };
            labels.push(region(text, &format!("spec.labels.{p}"), entries, n)?);
        }
        if let Some(k) = sp.labels.keys().find(|k| !dfa.props.contains(k)) {
            return Err(err_at(
                text,
                a.span(),
                format!("`spec.labels.{k}` is not a proposition of the automaton"),
            ));
        }
        return Ok(Some(LtlSpec {
            formula: format!("automaton {}", a.get_ref()),
            automaton: Some((a.get_ref().clone(), hoa)),
            dfa,
            labels,
        }));
    }
    let Some(f) = &sp.formula else {
        if sp.kind == SpecKind::Ltl {
            return Err(ConfigError {
                line: None,
                message: "an ltl spec needs `spec.formula` (e.g. formula = \"G !obstacle & F goal\") or `spec.automaton` (a HOA file)".into(),
            });
        }
        if let Some((k, v)) = sp.labels.iter().next() {
            let at = v.first().map_or(0, |e| e.span().start);
            return Err(err_at(
                text,
                at..at,
                format!("`spec.labels.{k}` needs kind = \"ltl\""),
            ));
        }
        return Ok(None);
    };
    if sp.kind != SpecKind::Ltl {
        return Err(err_at(
            text,
            f.span(),
            "`spec.formula` needs kind = \"ltl\"",
        ));
    }
    let formula = crate::ltl::parse(f.get_ref()).map_err(|e| {
        err_at(
            text,
            f.span(),
            format!("`spec.formula` {e} (in {:?})", f.get_ref()),
        )
    })?;
    let mut labels = Vec::new();
    for p in &formula.props {
        let Some(entries) = sp.labels.get(p) else {
            return Err(err_at(
                text,
                f.span(),
                format!(
                    "`spec.formula`: proposition `{p}` has no set in [spec.labels] (give e.g. {p} = [{{ lo = [...], hi = [...] }}])"
                ),
            ));
        };
        labels.push(region(text, &format!("spec.labels.{p}"), entries, n)?);
    }
    if let Some(k) = sp.labels.keys().find(|k| !formula.props.contains(k)) {
        return Err(err_at(
            text,
            f.span(),
            format!("`spec.labels.{k}` is not a proposition of the formula"),
        ));
    }
    let dfa = crate::ltl::translate(&formula).map_err(|e| {
        err_at(
            text,
            f.span(),
            format!(
                "`spec.formula`: {e}. Supported: conjunctions of syntactically safe parts (G, R, W, X), co-safe parts (F, U, M, X), recurrence parts G F ψ (ψ co-safe) and persistence parts F G φ (φ Boolean); automata from other translators (HOA files) are not yet"
            ),
        )
    })?;
    Ok(Some(LtlSpec {
        formula: f.get_ref().clone(),
        automaton: None,
        dfa,
        labels,
    }))
}
