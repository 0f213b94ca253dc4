//! Running on the bus: the coordinator role, and the embedded default of `ddabs run` that starts
//! the coordinator, K workers and the built-in simulator in one process, talking over real Zenoh
//! sessions on loopback.

use crate::bus::journal::{self, Header, Journal};
use crate::bus::scheduler::{BusCoordinator, BusExecutor, ResumeFilter, DEFAULT_LEASE};
use crate::pipeline::report::RunOutput;
use crate::pipeline::run::{run_with, write_manifest, RunOptions};
use anyhow::{Context, Result};
use ddabs_bus::{self as bus, BusOptions};
use ddabs_common::config::Resolved;
use ddabs_common::protocol::{keys, TaskKind};
use ddabs_sim_adapters::BUILTIN;
use ddabs_worker::node::{run_worker, RecordTarget, WorkerOptions};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// What to start next to the coordinator.
#[derive(Clone, Debug)]
pub struct Embedded {
    /// Workers to start (when none is there already).
    pub workers: usize,
    /// Solver threads per worker (default: cores / workers).
    pub threads: Option<usize>,
    /// Whether workers may call the built-in simulator in-process instead of over the bus.
    pub local_sim: bool,
    /// Whether to start anything at all (false for `ddabs coordinator`).
    pub start_nodes: bool,
    /// Take the samples from this recording instead of a simulator.
    pub samples_from: Option<std::path::PathBuf>,
}

/// Checks that a recording was made with the same sampling setup as `r` (system, grids,
/// disturbance, seed, Lipschitz estimation), so that its successors belong to this run's points.
pub fn check_recording_matches(r: &Resolved, seed: u64, dir: &std::path::Path) -> Result<()> {
    let m = ddabs_recordings::Manifest::read(dir)?;
    m.verify(dir)
        .with_context(|| format!("--samples-from {}", dir.display()))?;
    let rec = Resolved::parse(&m.config).context("the recording's configuration")?;
    let mut diffs = Vec::new();
    if m.seed != seed {
        diffs.push(format!("seed {} (recording) vs {seed}", m.seed));
    }
    if rec.config.system != r.config.system {
        diffs.push("[system]".to_string());
    }
    if rec.state_grid != r.state_grid {
        diffs.push("the state grid".to_string());
    }
    if rec.input_grid != r.input_grid {
        diffs.push("the input grid".to_string());
    }
    if rec.w_bar != r.w_bar {
        diffs.push("[disturbance]".to_string());
    }
    let (a, b) = (&rec.config.lipschitz, &r.config.lipschitz);
    if r.given_lipschitz().is_none()
        && (a.batches != b.batches || a.pairs_per_batch != b.pairs_per_batch || a.delta != b.delta)
    {
        diffs.push("the Lipschitz estimation settings".to_string());
    }
    let (ga, gb) = (rec.config.growth.guarantee, r.config.growth.guarantee);
    if ga != gb {
        diffs.push(format!("guarantee ({ga:?} vs {gb:?})"));
    } else if gb == ddabs_common::config::Guarantee::Cover && rec.config.cover != r.config.cover {
        diffs.push("[cover] (it decides the sample grid)".to_string());
    }
    if !diffs.is_empty() {
        anyhow::bail!(
            "{} was recorded with another {}: its samples are not this run's points",
            dir.display(),
            diffs.join(", ")
        );
    }
    Ok(())
}

/// The run's journal: a new one, or the one `--resume` continues.
struct JournalPlan {
    /// The run id (a resumed run keeps its own).
    run: String,
    dir: Option<std::path::PathBuf>,
    header: Option<Header>,
    /// what `--resume` found
    found: Option<journal::Contents>,
    filter: Option<ResumeFilter>,
}

/// A fresh key for the audit's draw, from the operating system's random source.
fn audit_secret() -> [u8; 32] {
    let mut k = [0u8; 32];
    getrandom::fill(&mut k).expect("the operating system's random source");
    k
}

impl JournalPlan {
    /// The audit draw's key: the journal's (a resumed run continues the same draw), or a fresh
    /// one when the run keeps no journal.
    fn audit_secret(&self) -> [u8; 32] {
        self.header
            .as_ref()
            .map(|h| h.audit_secret)
            .unwrap_or_else(audit_secret)
    }

    fn new(r: &Resolved, opts: &RunOptions) -> Result<JournalPlan> {
        let Some(dir) = opts.journal.clone() else {
            if opts.resume {
                anyhow::bail!("--resume needs the output folder of the run (--out)");
            }
            return Ok(JournalPlan {
                run: run_id(),
                dir: None,
                header: None,
                found: None,
                filter: None,
            });
        };
        let mut header = Header {
            run: String::new(),
            config: r.text.clone(),
            seed: opts.seed.unwrap_or(r.config.seed),
            record: match &opts.record {
                None => "none",
                Some(s) if s.samples => "samples",
                Some(_) => "bounds",
            }
            .to_string(),
            software: format!("ddabs {}", env!("CARGO_PKG_VERSION")),
            audit_secret: audit_secret(),
        };
        if !opts.resume {
            if let Ok(c) = Journal::read(&dir) {
                if !c.finished {
                    tracing::warn!(
                        "{} held the journal of run {}, which did not finish; this run starts over and replaces \
                 it (--resume would have continued it)",
                        Journal::path_in(&dir).display(),
                        c.header.run
                    );
                }
            }
            header.run = run_id();
            return Ok(JournalPlan {
                run: header.run.clone(),
                dir: Some(dir),
                header: Some(header),
                found: None,
                filter: None,
            });
        }
        let c = Journal::read(&dir).context("--resume")?;
        header.run = c.header.run.clone();
        // the same audit draw as the coordinator that died
        header.audit_secret = c.header.audit_secret;
        let diffs = journal::differences(&c.header, &header);
        if !diffs.is_empty() {
            anyhow::bail!(
                "--resume: the run in {} differs from this one in {}; resume it with its own configuration, seed and \
                 --record, or start a new run without --resume",
                dir.display(),
                diffs.join("; ")
            );
        }
        if c.torn > 0 {
            tracing::warn!(
                bytes = c.torn,
                "the journal's last entry was cut short (the coordinator died while writing it); it is dropped"
            );
        }
        let filter = match &opts.record {
            Some(spec) => Some(recorded_tasks(std::path::Path::new(&spec.dir))?),
            None => None,
        };
        tracing::info!(
            run = c.header.run,
            results = c.results.len(),
            finished = c.finished,
            "resuming from {}",
            Journal::path_in(&dir).display()
        );
        Ok(JournalPlan {
            run: c.header.run.clone(),
            dir: Some(dir),
            header: Some(header),
            found: Some(c),
            filter,
        })
    }

    /// Opens the journal and hands it (and what it held) to the coordinator.
    fn start(self, coord: &BusCoordinator) -> Result<()> {
        let (Some(dir), Some(header)) = (self.dir, self.header) else {
            return Ok(());
        };
        match self.found {
            Some(c) => {
                let j = Journal::resume(&dir, &c)?;
                coord.set_journal(j, c.results, self.filter);
            }
            None => coord.set_journal(Journal::create(&dir, header)?, Default::default(), None),
        }
        Ok(())
    }
}

/// The tasks complete in the recording folder `dir` and the workers that wrote there.
fn recorded_tasks(dir: &std::path::Path) -> Result<ResumeFilter> {
    let mut f = ResumeFilter::default();
    if !dir.exists() {
        return Ok(f);
    }
    for path in ddabs_recordings::files(dir)? {
        // a worker's file is named by its id (`worker-<pid>-<n>-<hex>`, `-<k>` added when the
        // name was taken): a file cut short before its first task still names its worker
        if let Some(stem) = path.file_stem().and_then(|s| s.to_str()) {
            let id: Vec<&str> = stem.split('-').take(4).collect();
            f.local_workers.insert(id.join("-"));
        }
        let (rep, _) = ddabs_recordings::read_completed(&path, |t, _| {
            f.local_workers.insert(t.worker.clone());
            let kind = match (t.kind.as_str(), t.batches) {
                ("lipschitz", Some((input, from, to))) => TaskKind::Lipschitz { input, from, to },
                _ => TaskKind::Bounds {
                    pairs: t.pairs.clone(),
                },
            };
            f.complete.insert((t.revision, kind));
            Ok(())
        })?;
        if let Some(e) = rep.error {
            tracing::info!(
                file = %path.display(),
                "read up to where the file is cut short ({e}); the tasks after it are sampled again"
            );
        }
    }
    Ok(f)
}

/// How long a run whose workers may be other processes' waits, when it is over, for the workers
/// that are asking right now to hear "done".
const FINISH_GRACE: Duration = Duration::from_millis(100);

/// A tokio runtime for the bus roles, shut down with a time limit when dropped: a session that
/// is still opening blocks one of its threads (Zenoh retries inside), and a plain drop would wait
/// for it for ever, after `--connect-timeout` gave up too.
pub struct Rt(Option<tokio::runtime::Runtime>);

impl std::ops::Deref for Rt {
    type Target = tokio::runtime::Runtime;
    fn deref(&self) -> &tokio::runtime::Runtime {
        self.0.as_ref().expect("taken only on drop")
    }
}

impl Drop for Rt {
    fn drop(&mut self) {
        if let Some(rt) = self.0.take() {
            rt.shutdown_timeout(Duration::from_secs(2));
        }
    }
}

/// A tokio runtime for the bus roles.
pub fn runtime() -> Result<Rt> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map(|rt| Rt(Some(rt)))
        .context("starting the async runtime")
}

fn run_id() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    format!(
        "run-{:x}-{:x}",
        std::process::id(),
        t.as_nanos() & 0xffff_ffff
    )
}

/// What starting the embedded roles of a bus run needs.
struct Nodes<'a> {
    rt: &'a tokio::runtime::Runtime,
    session: &'a zenoh::Session,
    bus_opts: &'a BusOptions,
    standalone: bool,
    endpoint: &'a [String],
    run: &'a str,
    stop: &'a watch::Receiver<bool>,
    recorded: Option<Arc<ddabs_worker::node::RecordedSamples>>,
}

impl Nodes<'_> {
    /// Starts what the bus lacks: a simulator of a built-in model (unless the workers call it
    /// in-process or a recording stands in for it) and the embedded workers; for a model that is
    /// not built in, says where a simulator must connect. Returns their tasks.
    fn start(
        &self,
        r: &Resolved,
        opts: &RunOptions,
        emb: &Embedded,
    ) -> Result<Vec<tokio::task::JoinHandle<()>>> {
        let mut handles = Vec::new();
        let model = r.config.system.simulator.clone();
        let (have_workers, have_sims) = self.rt.block_on(async {
            (
                live(self.session, &format!("{}/live/worker/**", keys::ROOT)).await,
                live(self.session, &format!("{}/live/sim/{model}/**", keys::ROOT)).await,
            )
        });
        let node_opts = BusOptions {
            listen: Vec::new(),
            connect: self.endpoint.to_vec(),
            connect_timeout: self.bus_opts.connect_timeout,
            config_file: if self.standalone {
                None
            } else {
                self.bus_opts.config_file.clone()
            },
            insecure_tcp: self.bus_opts.insecure_tcp,
        };
        let builtin = BUILTIN.contains(&model.as_str());
        // the embedded simulator and in-process simulators serve whatever τ and options a run
        // asks for (each request names them), like `ddabs sim MODEL`
        let catalogue = if builtin {
            Some(Arc::new(ddabs_sim_adapters::node::Catalogue::builtin(
                &model, None, None,
            )?))
        } else {
            None
        };
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2);
        if self.recorded.is_some() {
            tracing::info!("samples come from the recording; no simulator is started");
        } else if have_sims == 0 && builtin && !emb.local_sim {
            let sess = self.rt.block_on(bus::open(&node_opts))?;
            let mut stop = self.stop.clone();
            let cat = catalogue.clone().expect("built-in");
            let threads = emb.threads.unwrap_or(cores);
            handles.push(self.rt.spawn(async move {
                let _ = ddabs_sim_adapters::node::serve(sess, cat, Some(threads), async move {
                    let _ = stop.wait_for(|s| *s).await;
                })
                .await;
            }));
        } else if have_sims == 0 && !builtin {
            // the endpoint may be a free port picked for this run: say where, and what to start
            let ep = self
                .endpoint
                .iter()
                .find(|e| e.starts_with("tcp/") || e.starts_with("tls/") || e.starts_with("quic/"))
                .cloned()
                .unwrap_or_else(|| self.endpoint.join(", "));
            let ep = ep.replace("0.0.0.0", "127.0.0.1");
            tracing::warn!(
                "waiting for a simulator of model `{model}`: start one that connects to {ep}, e.g. \
                 `ddabs sim fmu MODEL.fmu --map MAP.toml --connect {ep}` (a map whose `model` is \
                 \"{model}\") or a Python simulator with `ddabs_sim.serve(step, model=\"{model}\", ..., \
                 connect=\"{ep}\")`; give `--listen tcp/HOST:PORT` to choose the endpoint"
            );
        }
        if have_workers == 0 || self.recorded.is_some() {
            let k = emb.workers.max(1);
            let threads = emb.threads.unwrap_or((cores / k).max(1));
            let local = if emb.local_sim { catalogue } else { None };
            for _ in 0..k {
                let sess = self.rt.block_on(bus::open(&node_opts))?;
                let mut stop = self.stop.clone();
                let wo = WorkerOptions {
                    threads,
                    slots: 4,
                    local_sim: local.clone(),
                    max_tasks: None,
                    samples_from: self.recorded.clone(),
                    runs: Some(vec![self.run.to_string()]),
                    fault: None,
                    connect_timeout: self.bus_opts.connect_timeout,
                    endpoint: self.endpoint.join(", "),
                    identity: None,
                    // nothing is recorded without a spec; the folder is then never made
                    record: RecordTarget::Exact(
                        opts.record
                            .as_ref()
                            .map(|r| r.dir.clone())
                            .unwrap_or_default()
                            .into(),
                    ),
                };
                handles.push(self.rt.spawn(async move {
                    let _ = run_worker(sess, wo, async move {
                        let _ = stop.wait_for(|s| *s).await;
                    })
                    .await;
                }));
            }
        }
        Ok(handles)
    }
}

/// Brings the recording files of the workers that recorded elsewhere into `dir`, saying which it
/// cannot reach and how to fetch them later.
fn gather_recording(
    rt: &tokio::runtime::Runtime,
    session: &zenoh::Session,
    run: &str,
    workers: &std::collections::BTreeMap<String, u64>,
    dir: &std::path::Path,
) {
    match rt.block_on(super::gather::gather(session, run, workers, dir, true)) {
        Ok(g) => {
            if !g.fetched.is_empty() {
                tracing::info!(
                    files = g.fetched.len(),
                    "recording files of the workers brought into {}",
                    dir.display()
                );
            }
            for (w, why) in &g.missing {
                tracing::warn!(
                    "the recording files of worker {w} are not in {}: {why}; `ddabs recording gather --connect \
                     ENDPOINT {run} {}` fetches them while the worker runs",
                    dir.display(),
                    dir.display()
                );
            }
        }
        Err(e) => tracing::warn!("gathering the workers' recording files: {e:#}"),
    }
}

async fn live(session: &zenoh::Session, key: &str) -> usize {
    let Ok(r) = session
        .liveliness()
        .get(key)
        .timeout(Duration::from_secs(1))
        .await
    else {
        return 0;
    };
    let mut n = 0;
    while r.recv_async().await.is_ok() {
        n += 1;
    }
    n
}

/// Runs a configuration on the bus. With no endpoints, it listens on a free loopback port and
/// starts everything itself; with `--connect` it joins a deployment and starts only what is not
/// there.
pub fn run_on_bus(
    r: &Resolved,
    opts: &RunOptions,
    mut bus_opts: BusOptions,
    emb: Embedded,
) -> Result<RunOutput> {
    let rt = runtime()?;
    let standalone =
        bus_opts.listen.is_empty() && bus_opts.connect.is_empty() && bus_opts.config_file.is_none();
    if standalone {
        let port = bus::free_loopback_port().context("finding a free loopback port")?;
        bus_opts.listen = vec![format!("tcp/127.0.0.1:{port}")];
    }
    let session = rt.block_on(bus::open(&bus_opts))?;
    let endpoint: Vec<String> = if !bus_opts.listen.is_empty() {
        bus_opts.listen.clone()
    } else {
        bus_opts.connect.clone()
    };
    let (stop_tx, stop_rx) = watch::channel(false);
    let journal = JournalPlan::new(r, opts)?;
    let run = journal.run.clone();
    let mut handles = Vec::new();
    let recorded = match &emb.samples_from {
        Some(dir) => {
            check_recording_matches(r, opts.seed.unwrap_or(r.config.seed), dir)?;
            tracing::info!(recording = %dir.display(), "loading recorded samples");
            Some(Arc::new(ddabs_worker::node::RecordedSamples::load(dir)?))
        }
        None => None,
    };
    if emb.start_nodes {
        let nodes = Nodes {
            rt: &rt,
            session: &session,
            bus_opts: &bus_opts,
            standalone,
            endpoint: &endpoint,
            run: &run,
            stop: &stop_rx,
            recorded,
        };
        handles = nodes.start(r, opts, &emb)?;
    }
    let mut coord = rt.block_on(BusCoordinator::start(session, run, DEFAULT_LEASE))?;
    coord.connect_timeout = bus_opts.connect_timeout;
    coord.endpoint = endpoint.join(", ");
    tracing::info!(
        run = coord.run,
        endpoints = endpoint.join(", "),
        "coordinator ready"
    );
    let mut exec = BusExecutor {
        coord,
        rt: &rt,
        task_pairs: 128,
        task_batches: 50,
        record: opts.record.clone(),
        model: r.config.system.simulator.clone(),
        tau: crate::pipeline::model::tau_of(r)?,
        options: ddabs_common::protocol::canonical_options(&r.config.system.options),
        spec: None,
        plaintext: bus_opts.plaintext_off_loopback(),
    };
    // the audit checks workers and simulators that are not this process's own
    let trusted = standalone && emb.start_nodes;
    exec.coord.set_audit(
        r.config.run.audit,
        journal.audit_secret(),
        trusted.then(|| "every worker and simulator runs inside this process".to_string()),
    );
    let run = exec.coord.run.clone();
    journal.start(&exec.coord)?;
    write_manifest(r, opts, &run, None)?;
    let out = run_with(r, opts, &mut exec);
    if out.is_ok() {
        exec.coord.finish_journal()?;
    }
    let BusExecutor { coord, .. } = exec;
    let session = coord.session();
    // workers of other processes that are asking right now get 100 ms to hear "done"; a run
    // whose every worker is this process's own stops them itself (`stop_tx`)
    rt.block_on(coord.finish(if trusted {
        Duration::ZERO
    } else {
        FINISH_GRACE
    }));
    let _ = stop_tx.send(true);
    rt.block_on(async {
        for h in handles {
            let _ = tokio::time::timeout(Duration::from_secs(5), h).await;
        }
    });
    // every sample in one place: the files of the workers that recorded elsewhere
    if let (Ok(o), Some(spec)) = (&out, &opts.record) {
        gather_recording(
            &rt,
            &session,
            &run,
            &o.summary.workers,
            std::path::Path::new(&spec.dir),
        );
    }
    drop(rt);
    let out = out?;
    write_manifest(r, opts, &run, Some(&out))?;
    Ok(out)
}
