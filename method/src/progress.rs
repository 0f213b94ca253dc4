//! The terminal: one progress style for every phase, and log lines that never run into a bar.
//!
//! Bars live in one [`MultiProgress`]; the binary's log writer prints each line while the bars
//! are [`suspend`]ed (cleared, then redrawn below it). Nothing is drawn when stderr is not a terminal, and
//! log lines carry ANSI colours only on a terminal and when `NO_COLOR` is unset or empty.

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::sync::OnceLock;
use std::time::Duration;

fn multi() -> &'static MultiProgress {
    static M: OnceLock<MultiProgress> = OnceLock::new();
    M.get_or_init(MultiProgress::new)
}

/// Whether progress is drawn: stderr is a terminal.
pub fn drawn() -> bool {
    std::io::stderr().is_terminal()
}

/// Whether log lines may carry colour codes: stderr is a terminal and `NO_COLOR` is unset or
/// empty (<https://no-color.org>).
pub fn colour() -> bool {
    drawn() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

/// Runs `f` with the bars cleared, then draws them again below what it printed (the log
/// writer of the `ddabs` binary prints each line so).
pub fn suspend<R>(f: impl FnOnce() -> R) -> R {
    multi().suspend(f)
}

/// A bar for a phase of `total` units (`unit`: "pairs", "tasks", ...), or `None` off a terminal.
/// `{prefix}` is free for the phase's own figures.
pub fn bar(total: u64, phase: &str, unit: &str) -> Option<ProgressBar> {
    if !drawn() {
        return None;
    }
    let pb = multi().add(ProgressBar::new(total));
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{{msg:>11}} [{{bar:30}}] {{pos}}/{{len}} {unit}, ETA {{eta}} {{prefix}}"
        ))
        .expect("static template")
        .progress_chars("=> "),
    );
    pb.set_message(phase.to_string());
    Some(pb)
}

/// A spinner for a phase whose amount of work is not known in advance (building the
/// abstraction, solving the game, writing the outputs), or `None` off a terminal.
pub fn spinner(phase: &str) -> Option<ProgressBar> {
    if !drawn() {
        return None;
    }
    let pb = multi().add(ProgressBar::new_spinner());
    pb.set_style(
        ProgressStyle::with_template("{msg:>11} {spinner} {elapsed} {prefix}")
            .expect("static template"),
    );
    pb.set_message(phase.to_string());
    pb.enable_steady_tick(Duration::from_millis(120));
    Some(pb)
}

/// Runs `f` under a spinner for `phase`, cleared when `f` returns; logs its time at debug level
/// (`RUST_LOG=ddabs_method=debug`).
pub fn phase<T>(phase: &str, f: impl FnOnce() -> T) -> T {
    let pb = spinner(phase);
    let t = std::time::Instant::now();
    let out = f();
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    tracing::debug!(phase, seconds = t.elapsed().as_secs_f64(), "phase done");
    out
}
