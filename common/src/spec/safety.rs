//! Safety: stay in the safe set forever, never in the avoid set. Its game is the greatest fixed
//! point of the safe cells' controllable predecessor ([`crate::games::safety`]).

use super::{count, Classified, ClosedLoop, ConfigError, Goal, Sets};
use crate::abstraction::Abstraction;
use crate::games::{self, GameResult};
use crate::sets::Region;
use std::collections::BTreeMap;

/// `kind = "safety"`.
#[derive(Clone, Debug, PartialEq)]
pub struct Safety {
    /// The safe set.
    pub safe: Region,
    /// The avoid set (taken out of the safe cells).
    pub avoid: Region,
}

impl Safety {
    /// `spec.safe` (needed) and `spec.avoid`; a target is refused.
    pub(super) fn resolve(sets: &Sets) -> Result<Self, ConfigError> {
        sets.unused(
            &["target", "targets"],
            "a safety spec has `spec.safe` and `spec.avoid`",
        )?;
        Ok(Safety {
            safe: sets.needed("safe", "a safety spec")?,
            avoid: sets.avoid()?,
        })
    }

    pub(super) fn goal(&self) -> Goal<'_> {
        Goal {
            set: &self.safe,
            what: "safe set",
            key: "spec.safe",
        }
    }

    pub(super) fn solve(
        &self,
        abs: &Abstraction,
        sets: &Classified,
        cells: &mut BTreeMap<String, usize>,
    ) -> (GameResult, Vec<bool>) {
        cells.insert("safe".into(), count(&sets.safe));
        (games::safety(abs, &sets.safe), vec![false; sets.safe.len()])
    }

    /// Met when the loop never left the winning domain nor met the avoid set.
    pub(super) fn judge(&self, run: &ClosedLoop) -> (bool, String) {
        match run.left_winning_at {
            None if run.avoided_failed_at.is_none() => {
                (true, format!("stayed safe for {} steps", run.steps))
            }
            _ => (false, "left the safe set".to_string()),
        }
    }
}
