//! Recurrence: visit every target infinitely often, never the avoid set. Its game is a
//! generalised Büchi game ([`crate::games::recurrence`]); with several targets the controller
//! has one mode per target, advanced where it says.

use super::{count, err, region, Classified, ClosedLoop, ConfigError, Sets};
use crate::abstraction::Abstraction;
use crate::games::{self, GameResult};
use crate::sets::Region;
use std::collections::BTreeMap;

/// `kind = "recurrence"`.
#[derive(Clone, Debug, PartialEq)]
pub struct Recurrence {
    /// The targets, each visited again and again.
    pub targets: Vec<Region>,
    /// The avoid set.
    pub avoid: Region,
}

impl Recurrence {
    /// `spec.targets` (at least one, none empty) and `spec.avoid`; a target or a safe set is
    /// refused.
    pub(super) fn resolve(sets: &Sets) -> Result<Self, ConfigError> {
        sets.unused(
            &["target", "safe"],
            "a recurrence spec has `spec.targets` (a list of sets) and `spec.avoid`",
        )?;
        let targets: Vec<Region> = sets
            .sp
            .targets
            .iter()
            .enumerate()
            .map(|(i, t)| region(sets.text, &format!("spec.targets[{i}]"), t, sets.n))
            .collect::<Result<_, _>>()?;
        if targets.is_empty() {
            return Err(err("a recurrence spec needs `spec.targets`"));
        }
        if let Some(i) = targets.iter().position(|t| t.is_empty()) {
            return Err(err(format!(
                "`spec.targets[{i}]` is empty: each target of a recurrence spec needs a set member"
            )));
        }
        Ok(Recurrence {
            targets,
            avoid: sets.avoid()?,
        })
    }

    pub(super) fn solve(
        &self,
        abs: &Abstraction,
        sets: &Classified,
        cells: &mut BTreeMap<String, usize>,
    ) -> (GameResult, Vec<bool>) {
        for (i, t) in sets.targets.iter().enumerate() {
            cells.insert(format!("target_{i}"), count(t));
        }
        (
            games::recurrence(abs, &sets.targets, &sets.avoid),
            vec![false; sets.avoid.len()],
        )
    }

    /// Over a finite horizon: met when the loop stayed in the winning domain and went round
    /// every target in the second half of the horizon (with one target the mode never
    /// changes, and staying in the domain is all a finite trace shows).
    pub(super) fn judge(&self, run: &ClosedLoop) -> (bool, String) {
        let recent = run.rounds.last().is_some_and(|&r| r * 2 >= run.steps);
        let met = run.left_winning_at.is_none() && (recent || run.modes == 1);
        let verdict = format!(
            "{} rounds through all {} targets in {} steps (the last at step {}){}",
            run.rounds.len(),
            run.modes,
            run.steps,
            run.rounds
                .last()
                .map_or("none".to_string(), |r| r.to_string()),
            if run.modes == 1 {
                "; one target: the mode never changes"
            } else {
                ""
            }
        );
        (met, verdict)
    }
}
