//! One function per command: each loads what it needs, calls the library, prints the result.

use super::args::*;
use anyhow::{bail, Context, Result};
use ddabs_common::config::Resolved;
use ddabs_common::scenario::sample_count;
use ddabs_coordinator::bus::embedded::{run_on_bus, runtime, Embedded};
use ddabs_coordinator::pipeline;
use ddabs_coordinator::pipeline::report::write_outputs;
use ddabs_coordinator::pipeline::run::{record_spec, Previous, RecordMode, RunOptions};
use ddabs_worker::node::{run_worker, WorkerOptions};
use std::io::Write as _;

use std::path::Path;

/// Checks that the output folder can be written, before any computation: it is made if missing and
/// a probe file is written to it and removed.
fn writable(out: &Path) -> Result<()> {
    std::fs::create_dir_all(out)
        .with_context(|| format!("--out {}: the output folder cannot be made", out.display()))?;
    let probe = out.join(".ddabs-write-probe");
    std::fs::write(&probe, b"")
        .with_context(|| format!("--out {}: the output folder is not writable", out.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// The MCAP files of the recording `dir` a replay may use, and what the outputs must say about
/// them: only the files the manifest's digest names and vouches for (same bytes), and only for a
/// run that completed, unless the user's flags accept more — each acceptance is a caveat that
/// the replay's `summary.json` and result state.
fn vouched(
    m: &ddabs_recordings::Manifest,
    dir: &Path,
    accept: &ReplayAccepts,
) -> Result<(Vec<std::path::PathBuf>, Vec<String>)> {
    let mut caveats = Vec::new();
    if !m.complete {
        if !accept.incomplete {
            anyhow::bail!(
                "{} cannot be replayed: its manifest says the run did not complete (complete: false), so nothing \
                 vouches for its files; --allow-incomplete replays it anyway and says so in the outputs",
                dir.display()
            );
        }
        caveats.push(
            "the recording's run did not complete (replayed with --allow-incomplete): no digest vouches for its files"
                .to_string(),
        );
    }
    let unlisted = m
        .verify(dir)
        .with_context(|| format!("{} cannot be replayed", dir.display()))?;
    let Some(d) = &m.digest else {
        if !accept.no_digest {
            anyhow::bail!(
                "{} cannot be replayed: its manifest has no digests (made before they existed, or its run did not \
                 end), so nothing checks that its files and configuration are the ones recorded; \
                 --allow-no-digest replays it anyway and says so in the outputs",
                dir.display()
            );
        }
        caveats.push(format!(
            "the recording has no digests (replayed with --allow-no-digest): nothing checked that its files ({}) and \
             configuration are the ones recorded",
            unlisted.join(", ")
        ));
        return Ok((unlisted.iter().map(|f| dir.join(f)).collect(), caveats));
    };
    let mut files: Vec<std::path::PathBuf> = d.files.keys().map(|f| dir.join(f)).collect();
    if !unlisted.is_empty() {
        if !accept.unlisted {
            anyhow::bail!(
                "{} cannot be replayed as it is: it holds MCAP files its manifest's digest does not name ({}), which \
                 could change the result; remove them, gather the run's files with `ddabs recording gather` (which \
                 lists them), or pass --allow-unlisted to use them (the outputs then say so)",
                dir.display(),
                unlisted.join(", ")
            );
        }
        caveats.push(format!(
            "files the manifest's digest does not name were used (--allow-unlisted): {}",
            unlisted.join(", ")
        ));
        files.extend(unlisted.iter().map(|f| dir.join(f)));
    }
    files.sort();
    Ok((files, caveats))
}

/// What `ddabs replay` accepts beyond a complete recording whose digest vouches for every file.
struct ReplayAccepts {
    incomplete: bool,
    no_digest: bool,
    unlisted: bool,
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
    let base = path.parent().unwrap_or(Path::new(""));
    ddabs_coordinator::pipeline::model::parse_in(&text, base)
        .with_context(|| format!("in {}", path.display()))
}

/// `ddabs falsify` found broken promises, or `ddabs simulate`'s closed loop missed the
/// specification (exit code 3).
#[derive(Debug)]
pub struct Findings(pub String);

impl std::fmt::Display for Findings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}

impl std::error::Error for Findings {}

/// Runs the command.
pub fn dispatch(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Samples(a) => samples(a),
        Command::Plan(a) => plan(a),
        Command::Run(a) => run(a),
        Command::Replay(a) => replay(a),
        Command::Falsify(a) => falsify(a),
        Command::Recording(a) => recording(a),
        Command::Export(a) => export(a),
        Command::Compile(a) => compile(a),
        Command::Plot(a) => plot(a),
        Command::Compare(a) => compare(a),
        Command::Simulate(a) => simulate(a),
        Command::Coordinator(a) => coordinator(a),
        Command::Worker(a) => worker(a),
        Command::Router(a) => router(a),
        Command::Sim(a) => sim(a),
        Command::ReferenceFmu(a) => reference_fmu(a),
        Command::SimCheck(a) => sim_check(a),
    }
}

/// `ddabs sim-check`.
fn sim_check(a: SimCheckArgs) -> Result<()> {
    use ddabs_coordinator::tools::simcheck::{self, Setup};
    let options = ddabs_common::protocol::parse_options(&a.options)
        .map_err(|e| anyhow::anyhow!("--options: {e}"))?;
    let tau = match a.tau {
        Some(t) if t.is_finite() && t > 0.0 => t,
        Some(t) => bail!("--tau {t}: not a positive number"),
        None => ddabs_sim_adapters::builtin(&a.model, None, &options)
            .map(|m| m.sim.info().tau)
            .map_err(|_| {
                anyhow::anyhow!(
                    "`{}` is not a built-in model: give the sampling time the run uses with --tau",
                    a.model
                )
            })?,
    };
    let setup = Setup {
        model: a.model.clone(),
        tau,
        options: ddabs_common::protocol::canonical_options(&options),
        sim: a.sim.clone(),
        wait: std::time::Duration::from_secs(a.wait),
        large: a.large,
    };
    let reports = simcheck::sim_check(&a.bus.options(), &setup)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
    } else {
        for r in &reports {
            println!(
                "simulator {} (model {}, tau = {tau}, options {}):",
                r.sim, a.model, setup.options
            );
            for c in &r.checks {
                println!(
                    "  {} {}: {} [docs/protocol.md, {}]",
                    if c.ok { "ok  " } else { "FAIL" },
                    c.check,
                    c.detail,
                    c.rule
                );
            }
        }
    }
    let bad: Vec<&str> = reports
        .iter()
        .filter(|r| !r.ok())
        .map(|r| r.sim.as_str())
        .collect();
    if bad.is_empty() {
        Ok(())
    } else {
        Err(Findings(format!(
            "{} of {} simulators failed a check: {}",
            bad.len(),
            reports.len(),
            bad.join(", ")
        ))
        .into())
    }
}

/// `ddabs samples`.
fn samples(a: SamplesArgs) -> Result<()> {
    let SamplesArgs { q, epsilon, beta } = a;
    println!("{}", sample_count(epsilon, beta, q)?);
    Ok(())
}

/// `ddabs plan`.
fn plan(a: PlanArgs) -> Result<()> {
    let PlanArgs {
        config,
        json,
        threads,
        seed,
        bus,
    } = a;
    let r = load(&config)?;
    let seed = seed.unwrap_or(r.config.seed);
    let opts = bus.options();
    let on_bus = bus.on_bus();
    let pool = ddabs_sim_adapters::thread_pool(threads)?;
    // the model is built once: for the estimation and for the plan's baseline checks
    let system = pipeline::model::system(&r)?;
    let prep = if on_bus {
        // the estimation's simulations go to a simulator of the model on the bus
        let sim = ddabs_coordinator::tools::simulate::BusSimulator::connect(
            &opts,
            &r.config.system.simulator,
            system.info.clone(),
            ddabs_common::protocol::canonical_options(&r.config.system.options),
            std::time::Duration::from_secs(opts.connect_timeout.map_or(30, |t| t.as_secs())),
            "ddabs plan",
        )?;
        let exec = pipeline::executor::InProcess::new(std::sync::Arc::new(sim), threads, None)?;
        pool.install(|| ddabs_coordinator::pipeline::run::plan_with(&r, seed, system, exec))?
    } else if system.model.is_none() {
        // an external model: a plan that simulates nothing (the constants given) needs no
        // simulator
        let est = pipeline::estimate::estimation(&r, seed, &system.w_bar)?;
        if !est.jobs.is_empty() {
            bail!(
                "`{}` is not built in, and its plan estimates {} ({} batches per input): give --connect \
                 ENDPOINT, a router or listening coordinator with a simulator of `{}` attached (`ddabs router \
                 --listen tcp/127.0.0.1:7447` starts a router; the simulator then connects to it), or give the \
                 constants in the configuration ({})",
                r.config.system.simulator,
                if r.config.growth.guarantee == ddabs_common::config::Guarantee::Cover {
                    "the Lipschitz matrices M"
                } else {
                    "the Lipschitz constants L"
                },
                est.jobs[0].batches,
                r.config.system.simulator,
                if r.config.growth.guarantee == ddabs_common::config::Guarantee::Cover {
                    "`cover.m`"
                } else {
                    "`lipschitz.value`"
                },
            );
        }
        let exec = pipeline::executor::InProcess::new(
            std::sync::Arc::new(NoSimulator(system.info.clone())),
            threads,
            None,
        )?;
        pool.install(|| ddabs_coordinator::pipeline::run::plan_with(&r, seed, system, exec))?
    } else {
        let exec = pipeline::executor::InProcess::new(system.simulator()?, threads, None)?;
        pool.install(|| ddabs_coordinator::pipeline::run::plan_with(&r, seed, system, exec))?
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&prep.plan)?);
    } else {
        print!("{}", prep.plan.render());
    }
    Ok(())
}

/// The simulator of a plan that simulates nothing: an external model's dimensions, and a clear
/// error should anything ask it for a successor.
struct NoSimulator(ddabs_sim_adapters::SystemInfo);

impl ddabs_sim_adapters::Simulator for NoSimulator {
    fn info(&self) -> ddabs_sim_adapters::SystemInfo {
        self.0.clone()
    }
    fn simulate(
        &self,
        _: &[f64],
        _: &[f64],
        _: &[f64],
        _: &mut [f64],
    ) -> Result<(), ddabs_sim_adapters::SimError> {
        Err(ddabs_sim_adapters::SimError::Failed(format!(
            "this plan of `{}` needs simulations: give --connect ENDPOINT with a simulator of it on the bus",
            self.0.name
        )))
    }
    fn step(&self, _: &[f64], _: &[f64], _: &[f64], out: &mut [f64]) {
        out.fill(f64::NAN);
    }
}

/// What a run does with an earlier recording in its output folder.
fn previous(keep: bool, resume: bool) -> Previous {
    match (keep, resume) {
        (_, true) => Previous::Continue,
        (true, false) => Previous::Keep,
        (false, false) => Previous::Replace,
    }
}

/// `ddabs run`.
fn run(a: RunArgs) -> Result<()> {
    let RunArgs {
        config,
        out,
        workers,
        threads,
        seed,
        sim_on_bus,
        record,
        compression,
        keep_previous,
        samples_from,
        force,
        in_process,
        resume,
        bus,
    } = a;
    if resume && in_process {
        anyhow::bail!(
            "--resume continues a run on the bus, whose coordinator journals every result; an --in-process run \
                 keeps no journal (run without --in-process to be able to resume)"
        );
    }
    let r = load(&config)?;
    writable(&out)?;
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
            previous(keep_previous, resume),
        )?,
        force,
        journal: (!in_process).then(|| out.clone()),
        resume,
        bounds_in: Some(out.clone()),
    };
    let res = if in_process {
        pipeline::run::run(&r, &opts)?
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

/// `ddabs replay`.
fn replay(a: ReplayArgs) -> Result<()> {
    let ReplayArgs {
        recording,
        out,
        sets,
        spec,
        threads,
        force,
        allow_incomplete,
        allow_no_digest,
        allow_unlisted,
    } = a;
    writable(&out)?;
    let m = ddabs_recordings::Manifest::read(&recording)?;
    let accepts = ReplayAccepts {
        incomplete: allow_incomplete,
        no_digest: allow_no_digest,
        unlisted: allow_unlisted,
    };
    let (files, caveats) = vouched(&m, &recording, &accepts)?;
    for c in &caveats {
        tracing::warn!("{c}");
    }
    let text = ddabs_coordinator::pipeline::replay::modified_config(&m, &sets, spec.as_deref())?;
    let r = Resolved::parse(&text).context("the replayed configuration")?;
    let opts = RunOptions {
        threads,
        seed: Some(m.seed),
        record: None,
        force,
        bounds_in: Some(out.clone()),
        ..Default::default()
    };
    let mut exec =
        ddabs_coordinator::pipeline::replay::ReplayExecutor::of_files(&recording, files, threads)?;
    exec.caveats = caveats;
    let res = ddabs_coordinator::pipeline::run::run_with(&r, &opts, &mut exec)?;
    finish_run(&r, &res, &out)
}

/// `ddabs falsify`.
fn falsify(a: FalsifyArgs) -> Result<()> {
    let FalsifyArgs {
        dir,
        trials,
        steps,
        fresh,
        seed,
        json,
        bus,
    } = a;
    let opts = bus.options();
    let on_bus = bus.on_bus();
    let rep = ddabs_coordinator::tools::falsify::falsify(
        &dir,
        trials,
        steps,
        fresh,
        seed,
        on_bus.then_some(&opts),
    )?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        print!("{}", rep.render());
    }
    if !rep.violations.is_empty() || rep.rows_refuting > 0 || rep.non_finite_successors > 0 {
        return Err(anyhow::Error::new(Findings(format!(
            "falsification found {} closed-loop violations, {} bound rows refuted by fresh samples, \
             {} non-finite successors of valid pairs",
            rep.violations.len(),
            rep.rows_refuting,
            rep.non_finite_successors
        ))));
    }
    Ok(())
}

/// `ddabs recording`.
fn recording(a: RecordingArgs) -> Result<()> {
    let (path, json) = match a.command {
        RecordingCommand::Info { path, json } => (path, json),
        RecordingCommand::Gather { run, dir, bus } => return gather(&run, &dir, &bus),
    };
    let info = ddabs_coordinator::pipeline::replay::info(&path)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        print!("{}", info.render());
    }
    if !info.replayable {
        // the report is printed in full; the exit code says that it cannot be replayed
        anyhow::bail!(
            "{} cannot be replayed: {}",
            path.display(),
            info.reason.as_deref().unwrap_or("see the report above")
        );
    }
    Ok(())
}

/// `ddabs recording gather RUN DIR --connect E`.
fn gather(run: &str, dir: &std::path::Path, bus: &BusArgs) -> Result<()> {
    let mut m = ddabs_recordings::Manifest::read(dir).with_context(|| {
        format!(
            "{} is not a recording folder with a manifest",
            dir.display()
        )
    })?;
    if m.run != run {
        bail!(
            "{} is the recording of run {}, not {run}",
            dir.display(),
            m.run
        );
    }
    if m.workers.is_empty() {
        bail!(
            "the manifest of {} names no workers (a run in one process, or made before ddabs recorded them): \
             nothing to gather",
            dir.display()
        );
    }
    if !bus.on_bus() {
        bail!("give --connect ENDPOINT: the router (or a listening coordinator) the run's workers are connected to");
    }
    let mut opts = bus.options();
    // a command, not a server: it does not wait for ever
    opts.connect_timeout = opts
        .connect_timeout
        .or(Some(std::time::Duration::from_secs(30)));
    let rt = runtime()?;
    let g = rt.block_on(async {
        let session = ddabs_bus::open(&opts).await?;
        // a run under way is not over: its workers' files are still being written
        let live = session
            .liveliness()
            .get(ddabs_common::protocol::keys::live_coordinator(run))
            .timeout(std::time::Duration::from_secs(2))
            .await
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        if live.recv_async().await.is_ok() {
            bail!("run {run} is still under way: its coordinator brings the files in when it ends");
        }
        ddabs_coordinator::bus::gather::gather(&session, run, &m.workers, dir, true).await
    })?;
    for f in &g.fetched {
        println!("fetched {f}");
    }
    for f in &g.present {
        println!("already here: {f}");
    }
    // the manifest lists every file of the folder, with its digest
    let files: Vec<String> = ddabs_recordings::files(dir)?
        .iter()
        .filter_map(|p| p.file_name().map(|f| f.to_string_lossy().into_owned()))
        .collect();
    if m.complete {
        m.digest = Some(ddabs_recordings::Digest::of(
            &m.config, m.seed, dir, &files,
        )?);
    }
    m.files = files;
    m.write(dir)?;
    for (w, why) in &g.missing {
        eprintln!("worker {w}: {why}");
    }
    if !g.missing.is_empty() {
        bail!(
            "the files of {} worker{} could not be gathered (above)",
            g.missing.len(),
            if g.missing.len() == 1 { "" } else { "s" }
        );
    }
    println!(
        "{} now holds the files of every worker of run {run}",
        dir.display()
    );
    Ok(())
}

/// `ddabs compile`.
fn compile(a: CompileArgs) -> Result<()> {
    let opts = ddabs_coordinator::compile::Options {
        to: a.to,
        out: a.out,
        determinize: a.determinize,
        memory: a.memory,
        name: a.name,
    };
    let stats = ddabs_coordinator::compile::compile(&a.input, &opts)
        .with_context(|| format!("compiling {}", a.input.display()))?;
    println!(
        "{}: {} nodes ({} leaves, depth {}), {} modes ({}), {} of {} cells controlled, {} bytes, {:.2} s; checked exactly at every (mode, cell)",
        stats.out,
        stats.nodes,
        stats.leaves,
        stats.depth,
        stats.modes,
        stats.memory,
        stats.cells,
        stats.grid_cells,
        stats.bytes,
        stats.seconds
    );
    if let Some(p) = &a.stats {
        let text = serde_json::to_string_pretty(&stats)? + "\n";
        ddabs_coordinator::pipeline::output::write_atomic(p, text.as_bytes())?;
    }
    Ok(())
}

/// `ddabs export`.
fn export(a: ExportArgs) -> Result<()> {
    let ExportArgs {
        dir,
        what,
        format,
        out,
    } = a;
    let f = ddabs_coordinator::pipeline::output::read_abstraction(&dir.join("abstraction.bin"))?;
    // the labels are the configuration's (copied into the run's folder)
    let spec = if what == ddabs_coordinator::pipeline::output::ExportWhat::Labels {
        let path = dir.join("config.toml");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        Some(
            ddabs_coordinator::pipeline::model::parse_in(&text, &dir)
                .with_context(|| format!("{}", path.display()))?,
        )
    } else {
        None
    };
    let mut w: Box<dyn std::io::Write> = match &out {
        Some(p) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => Box::new(std::io::BufWriter::new(std::io::stdout().lock())),
    };
    ddabs_coordinator::pipeline::output::export(&f, spec.as_ref(), what, format, &mut w)?;
    w.flush()?;
    Ok(())
}

/// `ddabs plot`.
fn plot(a: PlotArgs) -> Result<()> {
    let PlotArgs {
        dir,
        trajectory,
        dims,
        out,
        mode,
    } = a;
    if dims.len() != 2 {
        anyhow::bail!("--dims takes two coordinates, e.g. 0,1");
    }
    ddabs_coordinator::tools::plot::plot(&dir, &trajectory, (dims[0], dims[1]), mode, &out)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// `ddabs compare`.
fn compare(a: CompareArgs) -> Result<()> {
    let CompareArgs { dirs, json } = a;
    let c = ddabs_coordinator::tools::compare::compare(&dirs)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&c)?);
    } else {
        print!("{}", c.render());
    }
    Ok(())
}

/// `ddabs simulate`.
fn simulate(a: SimulateArgs) -> Result<()> {
    let SimulateArgs {
        dir,
        from,
        steps,
        disturbance,
        seed,
        hold_input,
        out,
        json,
        bus,
    } = a;
    let opts = bus.options();
    let on_bus = bus.on_bus();
    let cl = ddabs_coordinator::tools::simulate::ClosedLoop {
        x0: &from,
        steps,
        disturbance,
        seed,
        hold_input: hold_input.as_deref(),
    };
    let o = ddabs_coordinator::tools::simulate::simulate(&dir, &cl, &out, on_bus.then_some(&opts))?;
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

/// `ddabs coordinator`.
fn coordinator(a: CoordinatorArgs) -> Result<()> {
    let CoordinatorArgs {
        config,
        out,
        seed,
        record,
        compression,
        keep_previous,
        force,
        resume,
        bus,
    } = a;
    let r = load(&config)?;
    writable(&out)?;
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
            previous(keep_previous, resume),
        )?,
        force,
        journal: Some(out.clone()),
        resume,
        bounds_in: Some(out.clone()),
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

/// `ddabs worker`.
fn worker(a: WorkerArgs) -> Result<()> {
    let WorkerArgs {
        threads,
        slots,
        runs,
        record_dir,
        max_tasks,
        in_process_sim,
        fault,
        identity,
        bus,
    } = a;
    let local_sim = match in_process_sim {
        Some(model) => Some(std::sync::Arc::new(
            ddabs_sim_adapters::node::Catalogue::builtin(&model, None, None)
                .with_context(|| format!("--in-process-sim {model}"))?,
        )),
        None => None,
    };
    if let Some(bad) = runs
        .iter()
        .find(|r| !ddabs_common::protocol::keys::valid_chunk(r))
    {
        anyhow::bail!("--run {bad:?} is not a run id (letters, digits, - _ .)");
    }
    let rt = runtime()?;
    rt.block_on(async {
        let session = ddabs_bus::open(&bus.options()).await?;
        let threads = threads.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        });
        let opts = WorkerOptions {
            threads,
            slots,
            local_sim,
            max_tasks,
            samples_from: None,
            runs: (!runs.is_empty()).then_some(runs),
            record: ddabs_worker::node::RecordTarget::Under(record_dir),
            fault,
            connect_timeout: bus.options().connect_timeout,
            endpoint: bus.options().where_(),
            // the router's access control lets a certificate or user ask only under its name
            identity: match identity {
                Some(i) => Some(i),
                None => bus.options().authenticated_name()?,
            },
        };
        run_worker(session, opts, async {
            let _ = stop_signal().await;
        })
        .await?;
        Ok::<(), anyhow::Error>(())
    })
}

/// `ddabs router`.
fn router(a: RouterArgs) -> Result<()> {
    let RouterArgs { bus } = a;
    if bus.listen.is_empty() && bus.zenoh_config.is_none() {
        anyhow::bail!("the router needs --listen ENDPOINT (or a --zenoh-config that listens)");
    }
    let rt = runtime()?;
    rt.block_on(async {
        let session = ddabs_bus::open(&bus.options()).await?;
        tracing::info!(
            endpoints = bus.listen.join(", "),
            id = %session.zid(),
            "router ready"
        );
        let _ = stop_signal().await;
        session
            .close()
            .await
            .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok::<(), anyhow::Error>(())
    })
}

/// `ddabs sim`.
fn sim(a: SimArgs) -> Result<()> {
    let SimArgs {
        model,
        fmu,
        map,
        threads,
        tau,
        options,
        fault,
        bus,
    } = a;
    let catalogue = if model == "fmu" {
        let Some(path) = fmu else {
            bail!("`ddabs sim fmu` needs the FMU: ddabs sim fmu MODEL.fmu --map MAP.toml");
        };
        let Some(map) = map else {
            bail!(
                "`ddabs sim fmu {}` needs --map MAP.toml: which FMU variables are the state, the input and the disturbance (docs/fmu.md)",
                path.display()
            );
        };
        if options.is_some() {
            bail!(
                "an FMU takes its parameters from the map file ([parameters]), not from --options"
            );
        }
        let f = ddabs_sim_adapters::fmu::Fmu::open(&path, &map)
            .with_context(|| format!("FMU {} with map {}", path.display(), map.display()))?;
        tracing::info!(model = f.name(), "{}: {}", path.display(), f.describe());
        eprintln!(
            "serving {} as model `{}`: {}",
            path.display(),
            f.name(),
            f.describe()
        );
        ddabs_sim_adapters::node::Catalogue::fmu(std::sync::Arc::new(f), tau)?
    } else {
        if fmu.is_some() || map.is_some() {
            bail!("an FMU path and --map go with `ddabs sim fmu MODEL.fmu --map MAP.toml`, not with the built-in `{model}`");
        }
        sim_builtin(&model, tau, options)?
    };
    let catalogue = std::sync::Arc::new(catalogue);
    let rt = runtime()?;
    rt.block_on(async {
        let session = ddabs_bus::open(&bus.options()).await?;
        ddabs_sim_adapters::node::serve_with_fault(session, catalogue, threads, fault, async {
            let _ = stop_signal().await;
        })
        .await?;
        Ok::<(), anyhow::Error>(())
    })
}

/// `ddabs reference-fmu`.
fn reference_fmu(a: ReferenceFmuArgs) -> Result<()> {
    use ddabs_sim_adapters::fmu::{build, desc::Version};
    let version = if a.fmi == 2 { Version::V2 } else { Version::V3 };
    let Some((name, _)) = build::models()
        .into_iter()
        .find(|(m, _)| m.eq_ignore_ascii_case(&a.model))
    else {
        bail!(
            "no Reference FMU {:?} (there are {})",
            a.model,
            build::models()
                .iter()
                .map(|(m, _)| *m)
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    let out = a
        .out
        .unwrap_or_else(|| std::path::PathBuf::from(format!("{name}.fmu")));
    build::reference_fmu(name, version, &out)?;
    println!("{} ({version}) written to {}", name, out.display());
    Ok(())
}

/// The catalogue of a built-in model for `ddabs sim`.
fn sim_builtin(
    model: &str,
    tau: Option<f64>,
    options: Option<String>,
) -> Result<ddabs_sim_adapters::node::Catalogue> {
    let options = options
        .map(|o| {
            ddabs_common::protocol::parse_options(&o).map_err(|e| {
                anyhow::anyhow!("--options: {e} (write e.g. --options '{{ steps = 50 }}')")
            })
        })
        .transpose()?;
    Ok(ddabs_sim_adapters::node::Catalogue::builtin(
        model, tau, options,
    )?)
}

fn finish_run(
    r: &Resolved,
    res: &ddabs_coordinator::pipeline::report::RunOutput,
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

/// Ctrl-C, SIGTERM (`kill`, `timeout`, systemd, containers) or SIGHUP (a closed terminal): a
/// serving role stops cleanly on any of them, so that what it holds is released (an FMU's
/// unpacked folder, its Zenoh session).
async fn stop_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let (mut term, mut hup) = match (
            signal(SignalKind::terminate()),
            signal(SignalKind::hangup()),
        ) {
            (Ok(t), Ok(h)) => (t, h),
            _ => {
                let _ = tokio::signal::ctrl_c().await;
                return;
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
            _ = hup.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
