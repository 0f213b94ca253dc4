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
