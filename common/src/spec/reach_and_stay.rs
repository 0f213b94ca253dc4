//! Reach-and-stay: eventually always in the target, never in the avoid set. Its game reaches the
//! greatest safe subset of the target ([`crate::games::reach_and_stay`]); its controller acts in
//! the target too.

use super::{count, Classified, ClosedLoop, ConfigError, Goal, Sets};
use crate::abstraction::Abstraction;
use crate::games::{self, GameResult};
use crate::sets::Region;
use std::collections::BTreeMap;

/// `kind = "reach-and-stay"`.
#[derive(Clone, Debug, PartialEq)]
pub struct ReachAndStay {
    /// The target.
    pub target: Region,
    /// The avoid set.
    pub avoid: Region,
}

impl ReachAndStay {
    /// `spec.target` (needed) and `spec.avoid`; a safe set or targets are refused.
    pub(super) fn resolve(sets: &Sets) -> Result<Self, ConfigError> {
        let (target, avoid) = sets.target_and_avoid("a reach-and-stay spec")?;
        Ok(ReachAndStay { target, avoid })
    }

    pub(super) fn goal(&self) -> Goal<'_> {
        Goal::target(&self.target)
    }

    pub(super) fn solve(
        &self,
        abs: &Abstraction,
        sets: &Classified,
        cells: &mut BTreeMap<String, usize>,
    ) -> (GameResult, Vec<bool>) {
        cells.insert("target".into(), count(&sets.target));
        (
            games::reach_and_stay(abs, &sets.target, &sets.avoid),
            vec![false; sets.target.len()],
        )
    }

    /// Met over a finite horizon when the loop reached the target, never met the avoid set and
    /// is in the target at the end.
    pub(super) fn judge(&self, run: &ClosedLoop, tau: f64) -> (bool, String) {
        let t = |s: u64| s as f64 * tau;
        match (run.reached_at, run.avoided_failed_at, run.ends_in_target) {
            (_, Some(a), _) => (false, format!("entered the avoid set at step {a}")),
            (Some(k), None, true) => (
                true,
                format!(
                    "reached the target at step {k} (t = {}) and is in it at the end",
                    t(k)
                ),
            ),
            (Some(k), None, false) => (
                false,
                format!("reached the target at step {k} but is outside it at the end"),
            ),
            (None, None, _) => (
                false,
                format!("did not reach the target in {} steps", run.steps),
            ),
        }
    }
}
