//! `ddabs`: data-driven abstractions and controllers with stated confidence.
//!
//! Exit codes: 0 success (a run that ends with "no controller" is a success: the result is
//! honest), 1 error (bad configuration, simulator failure, a violated Lipschitz bound, I/O),
//! 2 usage error.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use ddabs_common::config::Resolved;
use ddabs_common::scenario::sample_count;
use ddabs_coordinator::plan::prepare;
use ddabs_coordinator::run::{run, write_outputs, RunOptions};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "ddabs",
    version,
    about = "Data-driven abstractions and controllers with stated confidence"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the scenario sample count N(epsilon, beta, q) alone on stdout.
    Samples {
        /// Decision variables of the scenario program.
        #[arg(long)]
        q: u32,
        /// Violation level epsilon in (0, 1).
        #[arg(long)]
        epsilon: f64,
        /// Confidence parameter beta in (0, 1).
        #[arg(long)]
        beta: f64,
    },
    /// Print the plan of a run: grid, N, gamma, L, simulations, confidence.
    Plan {
        /// Run configuration (TOML).
        config: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// Worker threads for the Lipschitz estimation (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Override the configuration's seed.
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Run the method: sample, bound, abstract, synthesise; write summary.json, controller.scs,
    /// abstraction.bin.
    Run {
        /// Run configuration (TOML).
        config: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Override the configuration's seed.
        #[arg(long)]
        seed: Option<u64>,
    },
}

fn load(path: &Path) -> Result<Resolved> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Resolved::parse(&text).with_context(|| format!("in {}", path.display()))
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn dispatch(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Samples { q, epsilon, beta } => {
            println!("{}", sample_count(epsilon, beta, q)?);
            Ok(())
        }
        Command::Plan {
            config,
            json,
            threads,
            seed,
        } => {
            let r = load(&config)?;
            let mut pool = rayon::ThreadPoolBuilder::new();
            if let Some(t) = threads {
                pool = pool.num_threads(t);
            }
            let pool = pool.build()?;
            let prep = pool.install(|| prepare(&r, seed.unwrap_or(r.config.seed)))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&prep.plan)?);
            } else {
                print!("{}", prep.plan.render());
            }
            Ok(())
        }
        Command::Run {
            config,
            out,
            threads,
            seed,
        } => {
            let r = load(&config)?;
            let res = run(&r, &RunOptions { threads, seed })?;
            write_outputs(&r, &res, &out)?;
            let s = &res.summary;
            println!("{}", s.result);
            println!(
                "winning cells {} of {}, valid pairs {} of {}, {:.2} s; outputs in {}",
                s.winning_cells,
                s.plan.n_x,
                s.valid_pairs,
                s.plan.n_x * s.plan.n_u,
                s.seconds.get("total").copied().unwrap_or(0.0),
                out.display()
            );
            println!("{}", s.plan.confidence);
            Ok(())
        }
    }
}
