//! Reach-avoid: reach the target without meeting the avoid set. Its game is the least fixed
//! point of the target's attractor outside the avoid cells ([`crate::games::reach_avoid`]); in
//! the target the specification already holds, so its cells need no input.

use super::{count, Classified, ClosedLoop, ConfigError, Goal, Sets};
use crate::abstraction::Abstraction;
use crate::games::{self, GameResult};
use crate::sets::Region;
use std::collections::BTreeMap;

/// `kind = "reach-avoid"`.
#[derive(Clone, Debug, PartialEq)]
pub struct ReachAvoid {
    /// The target.
    pub target: Region,
    /// The avoid set.
    pub avoid: Region,
}

impl ReachAvoid {
    /// `spec.target` (needed) and `spec.avoid`; a safe set or targets are refused.
    pub(super) fn resolve(sets: &Sets) -> Result<Self, ConfigError> {
        let (target, avoid) = sets.target_and_avoid("a reach-avoid spec")?;
        Ok(ReachAvoid { target, avoid })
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
            games::reach_avoid(abs, &sets.target, &sets.avoid),
            sets.target.clone(),
        )
    }

    /// Met when the loop reached the target before it met the avoid set (after the target the
    /// specification holds, whatever follows).
    pub(super) fn judge(&self, run: &ClosedLoop, tau: f64) -> (bool, String) {
        let t = |s: u64| s as f64 * tau;
        match (run.reached_at, run.avoided_failed_at) {
            (Some(k), None) => (true, format!("reached the target at step {k} (t = {}), never entered the avoid set", t(k))),
            (Some(k), Some(a)) if a > k => (true, format!("reached the target at step {k} (t = {}); entered the avoid set later, at step {a}, after the specification was met", t(k))),
            (_, Some(a)) => (false, format!("entered the avoid set at step {a} (t = {})", t(a))),
            (None, None) => (false, format!("did not reach the target in {} steps", run.steps)),
        }
    }
}
