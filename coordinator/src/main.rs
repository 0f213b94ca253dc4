//! `ddabs`: data-driven abstractions and controllers with stated confidence.
//!
//! Exit codes: 0 success (a run that ends with "no controller" is a success: the result is
//! honest), 1 error (bad configuration, simulator failure, a violated Lipschitz bound, I/O),
//! 2 usage error, 3 `ddabs falsify` found a broken promise, `ddabs simulate`'s closed loop did
//! not meet the specification or `ddabs sim-check` found a simulator failing a check,
//! 130 interrupted (Ctrl-C; nothing is written).

mod cli;

use clap::Parser;
use cli::args::Cli;
use cli::commands::{dispatch, Findings};
use std::process::ExitCode;

/// mimalloc instead of the system allocator: a run allocates and frees a handful of small
/// vectors per (cell, input) pair, tens of millions of them on the vehicle example, where
/// glibc's allocator took a quarter of the CPU time (docs/benchmarks.md).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc's `mi_option_purge_delay` (the same number in the v2 and v3 headers it bundles).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// A run of at least this many pairs frees memory eagerly ([`free_eagerly`]).
pub(crate) const EAGER_FREE_PAIRS: usize = 10_000_000;

/// From now on memory a thread frees goes back to the system at once, not after a delay that an
/// idle thread never reaches: a large run's sampling messages are freed on the bus's threads,
/// which sit idle while the game runs, and held their pages through the run's peak (issue 28:
/// 584 MB against 497 MB on the vehicle). It costs page faults (about 0.1 s on SCOTS's DC-DC
/// example, a tenth of the system time of a cheap simulator's run), so only a run on the bus
/// (where those threads are) of [`EAGER_FREE_PAIRS`] pairs or more asks for it. An explicit
/// `MIMALLOC_PURGE_DELAY` in the environment wins.
pub(crate) fn free_eagerly(pairs: usize) {
    if pairs >= EAGER_FREE_PAIRS && std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets an allocator option, which mimalloc reads atomically
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, 0) };
    }
}

fn main() -> ExitCode {
    ddabs_coordinator::progress::init_logging();
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if broken_pipe(&e) => {
            // a reader that went away (`ddabs export ... | head`) is not an error
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<ddabs_coordinator::bus::scheduler::Interrupted>()
                .is_some()
            {
                ExitCode::from(130)
            } else if e.downcast_ref::<Findings>().is_some() {
                ExitCode::from(3)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

fn broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            || c.downcast_ref::<serde_json::Error>()
                .is_some_and(|j| j.io_error_kind() == Some(std::io::ErrorKind::BrokenPipe))
    })
}
