//! `ddabs`: data-driven abstractions and controllers with stated confidence.
//!
//! Exit codes: 0 success (a run that ends with "no controller" is a success: the result is
//! honest), 1 error (bad configuration, simulator failure, a violated Lipschitz bound, I/O),
//! 2 usage error, 3 `ddabs falsify` found a broken promise, 130 interrupted (Ctrl-C; nothing is
//! written).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use ddabs_common::config::Resolved;
use ddabs_common::scenario::sample_count;
use ddabs_coordinator::bus::embedded::{run_on_bus, runtime, Embedded};
use ddabs_coordinator::pipeline::plan::prepare;
use ddabs_coordinator::pipeline::run::{record_spec, run, write_outputs, RecordMode, RunOptions};
use ddabs_sim_adapters::bus::BusOptions;
use ddabs_worker::node::{run_worker, WorkerOptions};
use std::io::Write as _;

/// MCAP chunk compression.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Compression {
    /// Uncompressed chunks.
    None,
    /// zstd chunks.
    Zstd,
}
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
    /// abstraction.bin. Starts the coordinator, K workers and the built-in simulator in one process
    /// on loopback Zenoh sessions, or joins a deployment with --connect.
    Run {
        /// Run configuration (TOML).
        config: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Workers to start.
        #[arg(long, default_value_t = 1)]
        workers: usize,
        /// Solver threads per worker (default: cores / workers).
        #[arg(long)]
        threads: Option<usize>,
        /// Override the configuration's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Serve the built-in simulator as its own node and query it over the bus (by default the
        /// embedded workers call a built-in simulator in-process, which is faster; external
        /// simulators are always queried over the bus).
        #[arg(long)]
        sim_on_bus: bool,
        /// What to record in DIR/recording: every sample, only the growth bounds, or nothing.
        #[arg(long, value_enum, default_value = "samples")]
        record: RecordMode,
        /// MCAP chunk compression: none (default; random doubles barely compress) or zstd.
        #[arg(long, value_enum, default_value = "none")]
        compression: Compression,
        /// Keep an earlier recording in DIR/recording as DIR/recording.previous-<time> (by
        /// default this run's recording replaces it).
        #[arg(long)]
        keep_previous: bool,
        /// Take every sample from a recording (DIR/recording) instead of a simulator: the whole
        /// distributed path, offline. The recording must be of the same system, grids and seed.
        #[arg(long, conflicts_with = "in_process")]
        samples_from: Option<PathBuf>,
        /// Sample even when the plan says no controller can come out.
        #[arg(long)]
        force: bool,
        /// No bus at all: everything in this process, directly (for comparison and debugging).
        #[arg(long, conflicts_with_all = ["connect", "zenoh_config"])]
        in_process: bool,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// Rebuild the abstraction and the controller from a recording, with no simulator and no bus.
    Replay {
        /// The recording folder (DIR/recording).
        recording: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "out-replay")]
        out: PathBuf,
        /// Change a setting: objective, radius, lipschitz, epsilon, beta, bound_form, sample_bound,
        /// or any dotted key (growth.theta_max=[...]). Changes that need other samples are refused.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// A TOML file whose `[spec]` replaces the recorded specification.
        #[arg(long)]
        spec: Option<PathBuf>,
        /// Threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Bound the pairs even when the plan says no controller can come out (as the recorded
        /// run did if it was forced).
        #[arg(long)]
        force: bool,
    },
    /// Check a run's guarantee empirically: closed loops through the simulator from random states
    /// of the winning domain under random and extreme disturbances, and (scenario runs) fresh
    /// samples against the growth bounds without their bias. Exit code 3 when anything broke.
    Falsify {
        /// A run's output folder.
        dir: PathBuf,
        /// Closed-loop trials.
        #[arg(long, default_value_t = 1000)]
        trials: u64,
        /// Steps per trial at most.
        #[arg(long, default_value_t = 200)]
        steps: u64,
        /// Fresh samples per checked pair (0: skip that check).
        #[arg(long, default_value_t = 1000)]
        fresh: u64,
        /// Seed of the trials (independent of the run's).
        #[arg(long, default_value_t = 2)]
        seed: u64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Inspect recordings.
    Recording {
        #[command(subcommand)]
        command: RecordingCommand,
    },
    /// Write a run's bounds, controller or winning domain for people and other tools.
    Export {
        /// A run's output folder (with abstraction.bin).
        dir: PathBuf,
        /// What to write.
        what: ddabs_coordinator::pipeline::output::ExportWhat,
        /// Format.
        #[arg(long, value_enum, default_value = "csv")]
        format: ddabs_coordinator::pipeline::output::ExportFormat,
        /// Output file (default: stdout).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Draw a run's winning domain, target and obstacles (projected on two state coordinates) and
    /// closed-loop trajectories; for the power system also the frequency over time.
    Plot {
        /// A run's output folder.
        dir: PathBuf,
        /// Trajectories written by `ddabs simulate` (repeatable).
        #[arg(long)]
        trajectory: Vec<PathBuf>,
        /// The two state coordinates to draw.
        #[arg(long, value_delimiter = ',', default_value = "0,1")]
        dims: Vec<usize>,
        /// The figure: FILE.svg (with labels) or FILE.png (without text).
        #[arg(long)]
        out: PathBuf,
    },
    /// Compare the winning domains of runs on the same grid, pairwise (the paper's Table 5): cells
    /// in both, in one only, shares, and a few states one controller claims and another does not.
    Compare {
        /// Two or more run output folders.
        #[arg(required = true, num_args = 2..)]
        dirs: Vec<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Run a run's controller in closed loop against the built-in simulator from a state; write the
    /// trace as CSV and say whether (and when) the specification was met. Exit code 3 when not.
    Simulate {
        /// A run's output folder.
        dir: PathBuf,
        /// Initial state, comma-separated (e.g. 0,1.2,0).
        #[arg(
            long,
            value_delimiter = ',',
            allow_negative_numbers = true,
            required = true
        )]
        from: Vec<f64>,
        /// Steps (sampling instants) at most.
        #[arg(long, default_value_t = 100)]
        steps: u64,
        /// Disturbance: zero, max (w = w̄ throughout) or random (uniform in W each step).
        #[arg(long, value_enum, default_value = "zero")]
        disturbance: ddabs_coordinator::tools::simulate::Disturbance,
        /// Seed of a random disturbance.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Inside the target keep the last input applied (this one before any), the paper's
        /// power-system protocol; comma-separated.
        #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
        hold_input: Option<Vec<f64>>,
        /// The CSV trace.
        #[arg(long)]
        out: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Simulate through a simulator on the bus (`--connect ENDPOINT`) instead of the built-in
        /// model.
        #[command(flatten)]
        bus: BusArgs,
    },
    /// The coordinator role alone: plans, hands out tasks, writes the outputs.
    Coordinator {
        /// Run configuration (TOML).
        config: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Override the configuration's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// What to record in DIR/recording.
        #[arg(long, value_enum, default_value = "samples")]
        record: RecordMode,
        /// MCAP chunk compression: none (default) or zstd.
        #[arg(long, value_enum, default_value = "none")]
        compression: Compression,
        /// Keep an earlier recording in DIR/recording as DIR/recording.previous-<time> (by
        /// default this run's recording replaces it).
        #[arg(long)]
        keep_previous: bool,
        /// Sample even when the plan says no controller can come out.
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// A solver worker: takes tasks from every coordinator it finds until stopped (Ctrl-C).
    Worker {
        /// Solver threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Tasks in flight at once.
        #[arg(long, default_value_t = 2)]
        slots: usize,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// A plain Zenoh router for a deployment, until stopped (Ctrl-C): coordinators, workers and
    /// simulators connect to it, and it outlives any one run.
    Router {
        #[command(flatten)]
        bus: BusArgs,
    },
    /// Serve a built-in simulator on the bus until stopped (Ctrl-C).
    Sim {
        /// Model: dcdc, vehicle, power3a3m.
        model: String,
        /// Simulation threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Sampling time (default: the model's).
        #[arg(long)]
        tau: Option<f64>,
        /// Inject a fault into every reply (tests only): nan, short, old-version.
        #[arg(long, hide = true)]
        fault: Option<ddabs_sim_adapters::node::Fault>,
        #[command(flatten)]
        bus: BusArgs,
    },
}

#[derive(Subcommand)]
enum RecordingCommand {
    /// Files, channels and message counts, samples, tasks, time range, size, and whether the
    /// recording can be replayed.
    Info {
        /// A recording folder or one of its MCAP files.
        path: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

/// How a role joins the bus.
#[derive(clap::Args, Clone, Debug, Default)]
struct BusArgs {
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (a listening role runs as a Zenoh router).
    #[arg(long)]
    listen: Vec<String>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    connect: Vec<String>,
    /// A Zenoh JSON5 configuration file (routers, TLS, access control).
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
}

impl BusArgs {
    fn options(&self) -> BusOptions {
        BusOptions {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            config_file: self.zenoh_config.clone(),
        }
    }
}

/// Whether two existing paths name the same file or folder.
fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

fn load(path: &Path) -> Result<Resolved> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Resolved::parse(&text).with_context(|| format!("in {}", path.display()))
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

/// `ddabs falsify` found broken promises, or `ddabs simulate`'s closed loop missed the
/// specification (exit code 3).
#[derive(Debug)]
struct Findings(String);

impl std::fmt::Display for Findings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}

impl std::error::Error for Findings {}

fn broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            || c.downcast_ref::<serde_json::Error>()
                .is_some_and(|j| j.io_error_kind() == Some(std::io::ErrorKind::BrokenPipe))
    })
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
            workers,
            threads,
            seed,
            sim_on_bus,
            in_process,
            record,
            compression,
            keep_previous,
            samples_from,
            force,
            bus,
        } => {
            let r = load(&config)?;
            if let (Some(src), RecordMode::Samples | RecordMode::Bounds) = (&samples_from, record) {
                let ours = out.join("recording");
                if ours.exists() && same_file(src, &ours) {
                    anyhow::bail!(
                        "--samples-from {} is the recording this run would replace: choose another --out (or \
                         --record none)",
                        src.display()
                    );
                }
            }
            let opts = RunOptions {
                threads,
                seed,
                record: record_spec(
                    record,
                    &out,
                    compression == Compression::Zstd,
                    keep_previous,
                )?,
                force,
            };
            let res = if in_process {
                run(&r, &opts)?
            } else {
                let emb = Embedded {
                    workers,
                    threads,
                    local_sim: !sim_on_bus,
                    start_nodes: true,
                    samples_from,
                };
                run_on_bus(&r, &opts, bus.options(), emb)?
            };
            finish_run(&r, &res, &out)
        }
        Command::Replay {
            recording,
            out,
            sets,
            spec,
            threads,
            force,
        } => {
            let m = ddabs_recordings::Manifest::read(&recording)?;
            let text =
                ddabs_coordinator::pipeline::replay::modified_config(&m, &sets, spec.as_deref())?;
            let r = Resolved::parse(&text).context("the replayed configuration")?;
            let opts = RunOptions {
                threads,
                seed: Some(m.seed),
                record: None,
                force,
            };
            let mut exec =
                ddabs_coordinator::pipeline::replay::ReplayExecutor::new(&recording, threads)?;
            let res = ddabs_coordinator::pipeline::run::run_with(&r, &opts, &mut exec)?;
            finish_run(&r, &res, &out)
        }
        Command::Falsify {
            dir,
            trials,
            steps,
            fresh,
            seed,
            json,
        } => {
            let rep = ddabs_coordinator::tools::falsify::falsify(&dir, trials, steps, fresh, seed)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                print!("{}", rep.render());
            }
            if !rep.violations.is_empty() || rep.rows_refuting > 0 {
                return Err(anyhow::Error::new(Findings(format!(
                    "falsification found {} closed-loop violations, {} bound rows refuted by fresh samples",
                    rep.violations.len(),
                    rep.rows_refuting
                ))));
            }
            Ok(())
        }
        Command::Recording {
            command: RecordingCommand::Info { path, json },
        } => {
            let info = ddabs_coordinator::pipeline::replay::info(&path)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
            } else {
                print!("{}", info.render());
            }
            Ok(())
        }
        Command::Simulate {
            dir,
            from,
            steps,
            disturbance,
            seed,
            hold_input,
            out,
            json,
            bus,
        } => {
            let opts = bus.options();
            let on_bus =
                !opts.connect.is_empty() || !opts.listen.is_empty() || opts.config_file.is_some();
            let o = ddabs_coordinator::tools::simulate::simulate(
                &dir,
                &from,
                steps,
                disturbance,
                seed,
                hold_input.as_deref(),
                &out,
                on_bus.then_some(&opts),
            )?;
            if json {
                println!("{}", serde_json::to_string_pretty(&o)?);
            } else {
                println!(
                    "{}: {} ({} steps of tau = {}; trace in {})",
                    if o.met {
                        "specification met"
                    } else {
                        "specification NOT met"
                    },
                    o.verdict,
                    o.steps,
                    o.tau,
                    out.display()
                );
            }
            if !o.met {
                return Err(anyhow::Error::new(Findings(format!(
                    "the closed loop did not meet the specification: {}",
                    o.verdict
                ))));
            }
            Ok(())
        }
        Command::Plot {
            dir,
            trajectory,
            dims,
            out,
        } => {
            if dims.len() != 2 {
                anyhow::bail!("--dims takes two coordinates, e.g. 0,1");
            }
            ddabs_coordinator::tools::plot::plot(&dir, &trajectory, (dims[0], dims[1]), &out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Compare { dirs, json } => {
            let c = ddabs_coordinator::tools::compare::compare(&dirs)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&c)?);
            } else {
                print!("{}", c.render());
            }
            Ok(())
        }
        Command::Export {
            dir,
            what,
            format,
            out,
        } => {
            let f = ddabs_coordinator::pipeline::output::read_abstraction(
                &dir.join("abstraction.bin"),
            )?;
            let mut w: Box<dyn std::io::Write> = match &out {
                Some(p) => Box::new(std::io::BufWriter::new(
                    std::fs::File::create(p)
                        .with_context(|| format!("creating {}", p.display()))?,
                )),
                None => Box::new(std::io::BufWriter::new(std::io::stdout().lock())),
            };
            ddabs_coordinator::pipeline::output::export(&f, what, format, &mut w)?;
            w.flush()?;
            Ok(())
        }
        Command::Coordinator {
            config,
            out,
            seed,
            record,
            compression,
            keep_previous,
            force,
            bus,
        } => {
            let r = load(&config)?;
            if bus.listen.is_empty() && bus.connect.is_empty() && bus.zenoh_config.is_none() {
                anyhow::bail!("the coordinator needs --listen, --connect or --zenoh-config");
            }
            let opts = RunOptions {
                threads: None,
                seed,
                record: record_spec(
                    record,
                    &out,
                    compression == Compression::Zstd,
                    keep_previous,
                )?,
                force,
            };
            let emb = Embedded {
                workers: 0,
                threads: None,
                local_sim: false,
                start_nodes: false,
                samples_from: None,
            };
            let res = run_on_bus(&r, &opts, bus.options(), emb)?;
            finish_run(&r, &res, &out)
        }
        Command::Router { bus } => {
            if bus.listen.is_empty() && bus.zenoh_config.is_none() {
                anyhow::bail!(
                    "the router needs --listen ENDPOINT (or a --zenoh-config that listens)"
                );
            }
            let rt = runtime()?;
            rt.block_on(async {
                let session = ddabs_sim_adapters::bus::open(&bus.options()).await?;
                tracing::info!(
                    endpoints = bus.listen.join(", "),
                    id = %session.zid(),
                    "router ready"
                );
                let _ = tokio::signal::ctrl_c().await;
                session
                    .close()
                    .await
                    .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
                Ok::<(), anyhow::Error>(())
            })
        }
        Command::Worker {
            threads,
            slots,
            bus,
        } => {
            let rt = runtime()?;
            rt.block_on(async {
                let session = ddabs_sim_adapters::bus::open(&bus.options()).await?;
                let threads = threads.unwrap_or_else(|| {
                    std::thread::available_parallelism()
                        .map(|n| n.get())
                        .unwrap_or(1)
                });
                let opts = WorkerOptions {
                    threads,
                    slots,
                    local_sim: None,
                    max_tasks: None,
                    samples_from: None,
                };
                run_worker(session, opts, async {
                    let _ = tokio::signal::ctrl_c().await;
                })
                .await?;
                Ok::<(), anyhow::Error>(())
            })
        }
        Command::Sim {
            model,
            threads,
            tau,
            fault,
            bus,
        } => {
            let m = ddabs_sim_adapters::builtin(&model, tau, &toml::Table::new())?;
            let rt = runtime()?;
            rt.block_on(async {
                let session = ddabs_sim_adapters::bus::open(&bus.options()).await?;
                let sim: std::sync::Arc<dyn ddabs_sim_adapters::Simulator> =
                    std::sync::Arc::from(m.sim);
                ddabs_sim_adapters::node::serve_with_fault(
                    session,
                    model,
                    sim,
                    threads,
                    fault,
                    async {
                        let _ = tokio::signal::ctrl_c().await;
                    },
                )
                .await?;
                Ok::<(), anyhow::Error>(())
            })
        }
    }
}

fn finish_run(
    r: &Resolved,
    res: &ddabs_coordinator::pipeline::run::RunOutput,
    out: &Path,
) -> Result<()> {
    ddabs_coordinator::progress::phase("writing", || write_outputs(r, res, out))?;
    let s = &res.summary;
    println!("{}", s.result);
    if let Some(levels) = &s.levels {
        for l in levels {
            println!(
                "level {}: eta {:?}, {} cells, {} valid pairs, {} winning{}, {:.2} s; {}",
                l.level,
                l.eta,
                l.cells,
                l.valid_pairs,
                l.winning_cells,
                if l.initial_state_winning == Some(true) {
                    ", initial state winning"
                } else {
                    ""
                },
                l.seconds,
                l.bounds
            );
        }
    }
    println!(
        "winning cells {} of {}, valid pairs {} of {}, {:.2} s; outputs in {}",
        s.winning_cells,
        res.grid.len(),
        s.valid_pairs,
        res.grid.len() * s.plan.n_u,
        s.seconds.get("total").copied().unwrap_or(0.0),
        out.display()
    );
    println!("{}", s.plan.confidence);
    Ok(())
}
