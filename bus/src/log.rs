//! Log lines that a peer can make repeat, bounded: at most one line per key (a kind of message
//! and its sender) per minute, and at most [`LogLimit::TOTAL`] such lines per minute in all,
//! however many senders a peer claims to be. What is dropped is counted, and said in one summary
//! line when the minute is over (at the next line about a peer, or at [`LogLimit::flush`]).

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// A budget of log lines about peers (see the module documentation).
#[derive(Debug, Default)]
pub struct LogLimit(Mutex<State>);

#[derive(Debug, Default)]
struct State {
    /// per key: when its last line was written, and how many were dropped since
    keys: HashMap<String, (Instant, u64)>,
    /// the current minute: when it began, lines written, lines dropped, keys dropped
    window: Option<Instant>,
    written: u32,
    dropped: u64,
    dropped_keys: u64,
}

/// What [`LogLimit::allow_at`] decided.
#[derive(Debug, PartialEq, Eq)]
pub struct Allowed {
    /// Lines of this key dropped since its last one.
    pub suppressed: u64,
    /// The summary of the minute that just ended, to be logged first: (lines dropped, keys).
    pub summary: Option<(u64, u64)>,
}

impl LogLimit {
    /// The period of the budgets.
    pub const PERIOD: Duration = Duration::from_secs(60);
    /// Lines about peers per period, all keys together (a line is about 300 bytes: this keeps a
    /// flooded role's log near 10 KB a minute).
    pub const TOTAL: u32 = 30;
    /// Keys remembered (more distinct senders share the total budget without a line each).
    pub const KEYS: usize = 4096;

    /// A fresh budget.
    pub fn new() -> LogLimit {
        LogLimit::default()
    }

    /// Whether a line for `key` may be written now.
    pub fn allow(&self, key: &str) -> Option<Allowed> {
        self.allow_at(key, Instant::now())
    }

    /// [`LogLimit::allow`] at the time `now` (for tests).
    pub fn allow_at(&self, key: &str, now: Instant) -> Option<Allowed> {
        let mut g = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let summary = g.roll(now);
        let fresh = match g.keys.get(key) {
            Some((t, _)) => now.duration_since(*t) >= Self::PERIOD,
            None => true,
        };
        if !fresh || g.written >= Self::TOTAL {
            g.dropped += 1;
            if fresh {
                g.dropped_keys += 1;
            }
            if let Some((_, n)) = g.keys.get_mut(key) {
                *n += 1;
            }
            if summary.is_some() {
                // the summary is due even when this line is not
                drop(g);
                log_summary(summary);
            }
            return None;
        }
        if g.keys.len() >= Self::KEYS && !g.keys.contains_key(key) {
            g.keys
                .retain(|_, (t, _)| now.duration_since(*t) < Self::PERIOD);
        }
        let suppressed = match g.keys.get(key) {
            Some((_, n)) => *n,
            None => 0,
        };
        if g.keys.len() < Self::KEYS || g.keys.contains_key(key) {
            g.keys.insert(key.to_string(), (now, 0));
        }
        g.written += 1;
        Some(Allowed {
            suppressed,
            summary,
        })
    }

    /// Logs the summary of a minute that is over, if lines were dropped in it.
    pub fn flush(&self) {
        let summary = self
            .0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .roll(Instant::now());
        log_summary(summary);
    }

    /// Logs the summary of what was dropped so far, the minute over or not (a role that stops).
    pub fn finish(&self) {
        let mut g = self.0.lock().unwrap_or_else(|p| p.into_inner());
        g.window = None;
        let summary = g.roll(Instant::now());
        drop(g);
        log_summary(summary);
    }

    /// Logs `msg()` as a warning when the budget for `key` allows it.
    pub fn warn(&self, key: &str, msg: impl FnOnce() -> String) {
        if let Some(a) = self.allow(key) {
            log_summary(a.summary);
            tracing::warn!("{}{}", msg(), more(a.suppressed));
        }
    }

    /// Logs `msg()` as an error when the budget for `key` allows it.
    pub fn error(&self, key: &str, msg: impl FnOnce() -> String) {
        if let Some(a) = self.allow(key) {
            log_summary(a.summary);
            tracing::error!("{}{}", msg(), more(a.suppressed));
        }
    }
}

impl Drop for LogLimit {
    fn drop(&mut self) {
        self.finish();
    }
}

impl State {
    /// Starts a new minute when the current one is over; returns its summary when it dropped
    /// lines.
    fn roll(&mut self, now: Instant) -> Option<(u64, u64)> {
        match self.window {
            Some(w) if now.duration_since(w) < LogLimit::PERIOD => None,
            _ => {
                self.window = Some(now);
                self.written = 0;
                let s = (self.dropped > 0).then_some((self.dropped, self.dropped_keys));
                self.dropped = 0;
                self.dropped_keys = 0;
                s
            }
        }
    }
}

fn more(suppressed: u64) -> String {
    if suppressed > 0 {
        format!(" ({suppressed} more like it in the last minute)")
    } else {
        String::new()
    }
}

fn log_summary(summary: Option<(u64, u64)>) {
    if let Some((lines, keys)) = summary {
        tracing::warn!(
            "{lines} log lines about peers were dropped since the last such summary ({keys} of them the first of their \
             kind and sender): a peer repeats refused messages or claims many identities"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_per_key_per_minute_and_a_total_budget_with_a_summary() {
        let l = LogLimit::new();
        let t0 = Instant::now();
        // one key repeated: one line, then nothing for a minute
        assert!(l.allow_at("result/a", t0).is_some());
        for _ in 0..100 {
            assert!(l.allow_at("result/a", t0).is_none());
        }
        // 40,000 claimed senders: the total budget, no more
        let written = (0..40_000)
            .filter(|k| l.allow_at(&format!("work/id-{k}"), t0).is_some())
            .count();
        assert_eq!(written as u32, LogLimit::TOTAL - 1);
        // a minute later: the summary of what was dropped, and the repeated key says how many
        let next = t0 + LogLimit::PERIOD;
        let a = l.allow_at("result/a", next).expect("a new minute");
        assert_eq!(a.suppressed, 100);
        let dropped = 100 + 40_000 - written as u64;
        assert_eq!(a.summary, Some((dropped, 40_000 - written as u64)));
        // and no summary when nothing was dropped
        let later = next + LogLimit::PERIOD;
        assert_eq!(l.allow_at("x", later).unwrap().summary, None);
    }
}
