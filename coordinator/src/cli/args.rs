//! The command line: every command and flag of `ddabs` (clap definitions only; the commands
//! themselves are in `commands`).

use clap::{Parser, Subcommand};
use ddabs_bus::BusOptions;
use ddabs_coordinator::pipeline::run::RecordMode;
use std::path::PathBuf;

/// MCAP chunk compression.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Compression {
    /// Uncompressed chunks.
    None,
    /// zstd chunks.
    Zstd,
}
#[derive(Parser)]
#[command(
    name = "ddabs",
    version,
    about = "Data-driven abstractions and controllers with stated confidence"
)]
pub struct Cli {
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}
#[derive(Subcommand)]
pub enum Command {
    /// Print the scenario sample count N(epsilon, beta, q) alone on stdout.
    Samples(SamplesArgs),
    /// Print the plan of a run: grid, N, gamma, L, simulations, confidence.
    Plan(PlanArgs),
    /// Run the method: sample, bound, abstract, synthesise; write summary.json, controller.scs,
    /// abstraction.bin. Starts the coordinator, K workers and the built-in simulator in one process
    /// on loopback Zenoh sessions, or joins a deployment with --connect.
    Run(RunArgs),
    /// Rebuild the abstraction and the controller from a recording, with no simulator and no bus.
    Replay(ReplayArgs),
    /// Check a run's guarantee empirically: closed loops through the simulator from random states
    /// of the winning domain under random and extreme disturbances, and (scenario runs) fresh
    /// samples against the growth bounds without their bias. Exit code 3 when anything broke.
    Falsify(FalsifyArgs),
    /// Inspect recordings.
    Recording(RecordingArgs),
    /// Write a run's bounds, controller or winning domain for people and other tools.
    Export(ExportArgs),
    /// Compile a run's controller (or a SCOTS `.scs` file) into a decision tree with its splits on
    /// cell faces, check it exactly at every (mode, cell), and write it as C99, a `no_std` Rust
    /// crate, an FMI 2.0 co-simulation FMU or JSON, with the guarantee's certificate
    /// (docs/compile.md).
    Compile(CompileArgs),
    /// Draw a run's winning domain, target and obstacles (projected on two state coordinates) and
    /// closed-loop trajectories; for the power system also the frequency over time.
    Plot(PlotArgs),
    /// Compare the winning domains of runs on the same grid, pairwise (the paper's Table 5): cells
    /// in both, in one only, shares, and a few states one controller claims and another does not.
    Compare(CompareArgs),
    /// Run a run's controller in closed loop against the built-in simulator from a state; write the
    /// trace as CSV and say whether (and when) the specification was met. Exit code 3 when not.
    Simulate(SimulateArgs),
    /// The coordinator role alone: plans, hands out tasks, writes the outputs.
    Coordinator(CoordinatorArgs),
    /// A solver worker: takes tasks from every coordinator it finds until stopped (Ctrl-C).
    Worker(WorkerArgs),
    /// A plain Zenoh router for a deployment, until stopped (Ctrl-C): coordinators, workers and
    /// simulators connect to it, and it outlives any one run.
    Router(RouterArgs),
    /// Serve a built-in simulator, or an FMU (`ddabs sim fmu MODEL.fmu --map MAP.toml`), on the
    /// bus until stopped (Ctrl-C).
    Sim(SimArgs),
    /// Build one of the FMI standard's Reference FMUs (compiled into ddabs) with the C compiler
    /// (`cc`, or `$CC`): StateSpace (FMI 3), VanDerPol, Dahlquist, BouncingBall (FMI 2 and 3).
    ReferenceFmu(ReferenceFmuArgs),
    /// Check every simulator of a model on the bus against the protocol (docs/protocol.md): the
    /// handshake, every request kind, the sample generator, what must be refused. Prints each
    /// check; exit code 0 only when all pass, 3 when one fails.
    SimCheck(SimCheckArgs),
}

/// The arguments of `ddabs sim-check`.
#[derive(clap::Args)]
pub struct SimCheckArgs {
    /// The model name the simulators serve.
    #[arg(long)]
    pub model: String,
    /// The sampling time to ask for (default: the built-in model's; required for another model).
    #[arg(long)]
    pub tau: Option<f64>,
    /// Model options to ask for, a TOML inline table such as `{ steps = 50 }` (default: none).
    #[arg(long, default_value = "{}")]
    pub options: String,
    /// Check only the simulator with this id (default: every simulator of the model).
    #[arg(long)]
    pub sim: Option<String>,
    /// Points of the large batch.
    #[arg(long, default_value_t = 100_000)]
    pub large: usize,
    /// Seconds to wait for a simulator of the model.
    #[arg(long, default_value_t = 30)]
    pub wait: u64,
    /// Print JSON (`[{sim, checks: [{check, ok, detail}]}]`).
    #[arg(long)]
    pub json: bool,
    /// Where the simulators are (`--connect ENDPOINT`).
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The arguments of `ddabs samples`.
#[derive(clap::Args)]
pub struct SamplesArgs {
    /// Decision variables of the scenario program.
    #[arg(long)]
    pub q: u32,
    /// Violation level epsilon in (0, 1).
    #[arg(long)]
    pub epsilon: f64,
    /// Confidence parameter beta in (0, 1).
    #[arg(long)]
    pub beta: f64,
}

/// The arguments of `ddabs plan`.
#[derive(clap::Args)]
pub struct PlanArgs {
    /// Run configuration (TOML).
    pub config: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// Worker threads for the Lipschitz estimation (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Override the configuration's seed.
    #[arg(long, allow_negative_numbers = true, value_parser = seed)]
    pub seed: Option<u64>,
    /// Estimate through a simulator on the bus (`--connect ENDPOINT`): needed for a model that
    /// is not built in.
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The arguments of `ddabs run`.
#[derive(clap::Args)]
pub struct RunArgs {
    /// Run configuration (TOML).
    pub config: PathBuf,
    /// Output folder.
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Workers to start.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Solver threads per worker (default: cores / workers).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Override the configuration's seed.
    #[arg(long, allow_negative_numbers = true, value_parser = seed)]
    pub seed: Option<u64>,
    /// Serve the built-in simulator as its own node and query it over the bus (by default the
    /// embedded workers call a built-in simulator in-process, which is faster; external
    /// simulators are always queried over the bus).
    #[arg(long)]
    pub sim_on_bus: bool,
    /// What to record in DIR/recording: every sample, only the growth bounds, or nothing.
    #[arg(long, value_enum, default_value = "samples")]
    pub record: RecordMode,
    /// MCAP chunk compression: none (default; random doubles barely compress) or zstd.
    #[arg(long, value_enum, default_value = "none")]
    pub compression: Compression,
    /// Keep an earlier recording in DIR/recording as DIR/recording.previous-<time> (by
    /// default this run's recording replaces it).
    #[arg(long)]
    pub keep_previous: bool,
    /// Take every sample from a recording (DIR/recording) instead of a simulator: the whole
    /// distributed path, offline. The recording must be of the same system, grids and seed.
    #[arg(long, conflicts_with = "in_process")]
    pub samples_from: Option<PathBuf>,
    /// Sample even when the plan says no controller can come out.
    #[arg(long)]
    pub force: bool,
    /// No bus at all: everything in this process, directly (for comparison and debugging).
    #[arg(long, conflicts_with_all = ["connect", "zenoh_config"])]
    pub in_process: bool,
    /// Continue the run in DIR whose coordinator died: every result in DIR/journal.bin is
    /// taken from it and only the other tasks are issued; same run id, same outputs.
    #[arg(long, conflicts_with = "keep_previous")]
    pub resume: bool,
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The arguments of `ddabs replay`.
#[derive(clap::Args)]
pub struct ReplayArgs {
    /// The recording folder (DIR/recording).
    pub recording: PathBuf,
    /// Output folder.
    #[arg(long, default_value = "out-replay")]
    pub out: PathBuf,
    /// Change a setting: objective, radius, lipschitz, epsilon, beta, bound_form, sample_bound,
    /// or any dotted key (growth.theta_max=[...]). Changes that need other samples are refused.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// A TOML file whose `[spec]` replaces the recorded specification.
    #[arg(long)]
    pub spec: Option<PathBuf>,
    /// Threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Bound the pairs even when the plan says no controller can come out (as the recorded
    /// run did if it was forced).
    #[arg(long)]
    pub force: bool,
    /// Replay a recording whose manifest says its run did not complete (the outputs say so).
    #[arg(long)]
    pub allow_incomplete: bool,
    /// Replay a recording whose manifest has no digests (the outputs say so).
    #[arg(long)]
    pub allow_no_digest: bool,
    /// Use MCAP files the manifest's digest does not name (the outputs say so and name them);
    /// without it their presence stops the replay.
    #[arg(long)]
    pub allow_unlisted: bool,
}

/// The arguments of `ddabs falsify`.
#[derive(clap::Args)]
pub struct FalsifyArgs {
    /// A run's output folder.
    pub dir: PathBuf,
    /// Closed-loop trials.
    #[arg(long, default_value_t = 1000)]
    pub trials: u64,
    /// Steps per trial at most.
    #[arg(long, default_value_t = 200)]
    pub steps: u64,
    /// Fresh samples per checked pair (0: skip that check).
    #[arg(long, default_value_t = 1000)]
    pub fresh: u64,
    /// Seed of the trials (independent of the run's).
    #[arg(long, allow_negative_numbers = true, value_parser = seed, default_value_t = 2)]
    pub seed: u64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Check through a simulator on the bus (`--connect ENDPOINT`): needed for a model that is
    /// not built in.
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The arguments of `ddabs recording`.
#[derive(clap::Args)]
pub struct RecordingArgs {
    /// What to do with the recording.
    #[command(subcommand)]
    pub command: RecordingCommand,
}

/// The arguments of `ddabs export`.
#[derive(clap::Args)]
pub struct ExportArgs {
    /// A run's output folder (with abstraction.bin).
    pub dir: PathBuf,
    /// What to write.
    pub what: ddabs_coordinator::pipeline::output::ExportWhat,
    /// Format.
    #[arg(long, value_enum, default_value = "csv")]
    pub format: ddabs_coordinator::pipeline::output::ExportFormat,
    /// Output file (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The arguments of `ddabs compile`.
#[derive(clap::Args)]
pub struct CompileArgs {
    /// A finished run's output folder, or a SCOTS v0.2 static controller (`FILE.scs`).
    pub input: PathBuf,
    /// The target.
    #[arg(long, value_enum)]
    pub to: ddabs_coordinator::compile::Target,
    /// Where to write it: a folder for `c` (NAME.h, NAME.c) and `rust` (a crate), a file for
    /// `fmu` and `json`.
    #[arg(long)]
    pub out: PathBuf,
    /// `one-input`: one input per cell, chosen to make the tree small; `keep-all`: every allowed
    /// input (the permissive controller).
    #[arg(long, value_enum, default_value = "one-input")]
    pub determinize: ddabs_coordinator::compile::tree::Determinize,
    /// A controller with memory: one tree per mode, one tree that may split on the mode, or
    /// whichever is smaller.
    #[arg(long, value_enum, default_value = "auto")]
    pub memory: ddabs_coordinator::compile::tree::MemoryLayout,
    /// The generated identifiers' prefix (C), the crate's name (Rust), the FMU's model
    /// identifier.
    #[arg(long, default_value = "ddabs_controller")]
    pub name: String,
    /// Write what was compiled as JSON (nodes, leaves, depth, modes, cells, bytes, seconds).
    #[arg(long)]
    pub stats: Option<PathBuf>,
}

/// The arguments of `ddabs plot`.
#[derive(clap::Args)]
pub struct PlotArgs {
    /// A run's output folder.
    pub dir: PathBuf,
    /// Trajectories written by `ddabs simulate` (repeatable).
    #[arg(long)]
    pub trajectory: Vec<PathBuf>,
    /// The two state coordinates to draw.
    #[arg(long, value_delimiter = ',', default_value = "0,1")]
    pub dims: Vec<usize>,
    /// The figure: FILE.svg or FILE.png (both with their text: caption, axis names, legend).
    #[arg(long)]
    pub out: PathBuf,
    /// A controller with memory: the automaton state (LTL) or mode (recurrence) whose domain is
    /// drawn (the cells where the controller has an input in it; 0, the start, by default).
    #[arg(long, default_value_t = 0)]
    pub mode: usize,
}

/// The arguments of `ddabs compare`.
#[derive(clap::Args)]
pub struct CompareArgs {
    /// Two or more run output folders.
    #[arg(required = true, num_args = 2..)]
    pub dirs: Vec<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The arguments of `ddabs simulate`.
#[derive(clap::Args)]
pub struct SimulateArgs {
    /// A run's output folder.
    pub dir: PathBuf,
    /// Initial state, comma-separated (e.g. 0,1.2,0).
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required = true
    )]
    pub from: Vec<f64>,
    /// Steps (sampling instants) at most.
    #[arg(long, default_value_t = 100)]
    pub steps: u64,
    /// Disturbance: zero, max (w = w̄ throughout) or random (uniform in W each step).
    #[arg(long, value_enum, default_value = "zero")]
    pub disturbance: ddabs_coordinator::tools::simulate::Disturbance,
    /// Seed of a random disturbance.
    #[arg(long, allow_negative_numbers = true, value_parser = seed, default_value_t = 1)]
    pub seed: u64,
    /// Inside the target keep the last input applied (this one before any), the paper's
    /// power-system protocol; comma-separated.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub hold_input: Option<Vec<f64>>,
    /// The CSV trace.
    #[arg(long)]
    pub out: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Simulate through a simulator on the bus (`--connect ENDPOINT`) instead of the built-in
    /// model.
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The arguments of `ddabs coordinator`.
#[derive(clap::Args)]
pub struct CoordinatorArgs {
    /// Run configuration (TOML).
    pub config: PathBuf,
    /// Output folder.
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Override the configuration's seed.
    #[arg(long, allow_negative_numbers = true, value_parser = seed)]
    pub seed: Option<u64>,
    /// What to record in DIR/recording.
    #[arg(long, value_enum, default_value = "samples")]
    pub record: RecordMode,
    /// MCAP chunk compression: none (default) or zstd.
    #[arg(long, value_enum, default_value = "none")]
    pub compression: Compression,
    /// Keep an earlier recording in DIR/recording as DIR/recording.previous-<time> (by
    /// default this run's recording replaces it).
    #[arg(long)]
    pub keep_previous: bool,
    /// Sample even when the plan says no controller can come out.
    #[arg(long)]
    pub force: bool,
    /// Continue the run in DIR whose coordinator died: every result in DIR/journal.bin is
    /// taken from it and only the other tasks are issued; same run id, same outputs.
    #[arg(long, conflicts_with = "keep_previous")]
    pub resume: bool,
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The arguments of `ddabs worker`.
#[derive(clap::Args)]
pub struct WorkerArgs {
    /// Solver threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Tasks in flight at once.
    #[arg(long, default_value_t = 2)]
    pub slots: usize,
    /// Serve only this run (its id, as the coordinator logs it); repeat for several. Default:
    /// every run the network lets this worker see.
    #[arg(long = "run", value_name = "ID")]
    pub runs: Vec<String>,
    /// Stop after this many tasks (and close the recording files).
    #[arg(long, value_name = "N")]
    pub max_tasks: Option<u64>,
    /// Run the built-in simulator MODEL (dcdc, vehicle, power3a3m, vanderpol, cartpole, rooms)
    /// inside this worker for the runs of that model, instead of asking simulators on the bus
    /// (faster; it serves whatever τ and options a run asks for).
    #[arg(long, value_name = "MODEL")]
    pub in_process_sim: Option<String>,
    /// Corrupt results (tests of the audit only): offset, offset-unaudited:SHARE.
    #[arg(long, hide = true)]
    pub fault: Option<ddabs_worker::node::WorkerFault>,
    /// The identity to ask for work under (default: the worker's own id). Under access control
    /// give the certificate's common name or the user name the router's ACL lets it use
    /// (docs/security.md); the coordinator's shares and limits count per identity.
    #[arg(long, value_name = "NAME")]
    pub identity: Option<String>,
    /// This worker's recording folder: a run's files go to `DIR/<run id>/`, and nowhere else.
    #[arg(long, value_name = "DIR", default_value = "ddabs-recordings")]
    pub record_dir: PathBuf,
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The arguments of `ddabs router`.
#[derive(clap::Args)]
pub struct RouterArgs {
    #[command(flatten)]
    pub bus: BusArgs,
}

/// The arguments of `ddabs reference-fmu`.
#[derive(clap::Args)]
pub struct ReferenceFmuArgs {
    /// The model: StateSpace, VanDerPol, Dahlquist, BouncingBall.
    pub model: String,
    /// FMI version: 2 or 3.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u8).range(2..=3))]
    pub fmi: u8,
    /// The FMU file to write (default: MODEL.fmu).
    #[arg(long, short)]
    pub out: Option<PathBuf>,
}

/// The arguments of `ddabs sim`.
#[derive(clap::Args)]
pub struct SimArgs {
    /// Model: dcdc, vehicle, power3a3m, vanderpol, cartpole, rooms; or `fmu` followed by the FMU's
    /// path.
    pub model: String,
    /// With `fmu`: the FMU (a .fmu archive or its unpacked folder), FMI 2.0 or 3.0.
    pub fmu: Option<PathBuf>,
    /// With `fmu`: the map file naming the FMU variables of the state, the input, the
    /// disturbance and the fixed parameters (docs/fmu.md).
    #[arg(long, value_name = "MAP.toml")]
    pub map: Option<PathBuf>,
    /// Simulation threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Serve this sampling time only (default: the τ each run asks for).
    #[arg(long)]
    pub tau: Option<f64>,
    /// Serve these model options only, as a TOML inline table such as `{ steps = 50 }`
    /// (default: the options each run asks for).
    #[arg(long)]
    pub options: Option<String>,
    /// Inject a fault into every reply (tests only): nan, all-nan, short, old-version, offset.
    #[arg(long, hide = true)]
    pub fault: Option<ddabs_sim_adapters::node::Fault>,
    #[command(flatten)]
    pub bus: BusArgs,
}

#[derive(Subcommand)]
pub enum RecordingCommand {
    /// Files, channels and message counts, samples, tasks, time range, size, and whether the
    /// recording can be replayed.
    Info {
        /// A recording folder or one of its MCAP files.
        path: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Bring the recording files of a finished bus run from its workers into the run's
    /// recording folder (each file's SHA-256 checked), and list them in its manifest; for
    /// workers that were not reachable when the run ended.
    Gather {
        /// The run id (`manifest.json` `run`).
        run: String,
        /// The run's recording folder (`DIR/recording`).
        dir: PathBuf,
        /// How to reach the workers.
        #[command(flatten)]
        bus: BusArgs,
    },
}

/// How a role joins the bus.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct BusArgs {
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (a listening role runs as a Zenoh router).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    pub connect: Vec<String>,
    /// A Zenoh JSON5 configuration file (routers, TLS, access control).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Give up with exit 1 when the endpoint cannot be reached, or what this node waits for (a
    /// coordinator, a worker, a simulator) is not there, within SECS seconds (default: wait,
    /// saying so every 10 s).
    #[arg(long, value_name = "SECS")]
    pub connect_timeout: Option<u64>,
    /// Allow plain TCP to or from another machine. Anyone on that network can then read every
    /// message, lease tokens included, and forge accepted results; the run's outputs say so.
    /// Without it, a tcp/ endpoint off loopback is refused: use tls/ or quic/ with mutual TLS
    /// (docs/security.md).
    #[arg(long)]
    pub insecure_tcp: bool,
}

impl BusArgs {
    /// Whether any flag asks for the bus (an endpoint or a Zenoh configuration).
    pub fn on_bus(&self) -> bool {
        !self.connect.is_empty() || !self.listen.is_empty() || self.zenoh_config.is_some()
    }

    /// The bus options of these flags.
    pub fn options(&self) -> BusOptions {
        BusOptions {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            config_file: self.zenoh_config.clone(),
            connect_timeout: self.connect_timeout.map(std::time::Duration::from_secs),
            insecure_tcp: self.insecure_tcp,
        }
    }
}

/// A seed: an integer from 0 to 2^64 - 1 (a negative one gets this message, not clap's "unexpected
/// argument").
fn seed(v: &str) -> Result<u64, String> {
    v.parse::<u64>().map_err(|_| {
        format!(
            "{v:?} is not a seed: give an integer from 0 to {}",
            u64::MAX
        )
    })
}
