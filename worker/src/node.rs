//! The worker node: asks coordinators for tasks, asks simulators for successors, solves the LPs
//! and sends the results back until each run is done.
//!
//! Tokens and keys (docs/protocol.md): the worker announces `ddabs/live/worker/<id>/<v>/<threads>`,
//! finds runs by the coordinators' tokens `ddabs/live/coordinator/<run>`, asks for work on
//! `ddabs/<run>/work`, fetches `ddabs/<run>/params`, queries simulators found by their tokens
//! `ddabs/live/sim/<model>/<id>/<v>` on `ddabs/<run>/sim/<model>/<id>`, and delivers results on
//! `ddabs/<run>/result` until the coordinator acknowledges them.

use crate::record;
use ddabs_bus::{self as bus, BusError};
use ddabs_common::protocol::{
    self, keys, ResultAck, ResultBody, RunParams, SimReply, SimRequest, Task, TaskKind, TaskResult,
    WorkReply, WorkRequest, PROTOCOL_VERSION,
};
use ddabs_common::task::PairResult;
use ddabs_method::work::{self, Done};
use ddabs_sim_adapters::node::Catalogue;
use ddabs_sim_adapters::Simulator;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::Mutex;

/// Options of a worker node.
#[derive(Clone)]
pub struct WorkerOptions {
    /// Solver threads.
    pub threads: usize,
    /// Tasks in flight at once.
    pub slots: usize,
    /// In-process simulators to use instead of the bus, for runs of their model whose τ and
    /// options they serve.
    pub local_sim: Option<Arc<Catalogue>>,
    /// Stop after this many tasks (tests of worker loss); `None` runs on.
    pub max_tasks: Option<u64>,
    /// Take successors from a recording instead of any simulator.
    pub samples_from: Option<Arc<RecordedSamples>>,
    /// Serve only these runs (`ddabs worker --run ID`); `None` serves every run it can see.
    pub runs: Option<Vec<String>>,
    /// Where this worker's recording files go.
    pub record: RecordTarget,
    /// Tests only: corrupt every result (a wrong worker that looks right).
    pub fault: Option<WorkerFault>,
    /// Give up (exit) when no coordinator, or no simulator a task needs, is there within this
    /// time (`--connect-timeout`); `None` waits, saying so every few seconds.
    pub connect_timeout: Option<Duration>,
    /// Where the worker is connected, for messages about what it waits for.
    pub endpoint: String,
    /// The identity it asks for work under (`--identity`; default: its id). Under access
    /// control, the router lets a certificate or user ask only under its own name
    /// (docs/security.md), and the coordinator's shares and limits count per identity.
    pub identity: Option<String>,
}

/// Faults a test worker injects into its results (for tests of the audit).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum WorkerFault {
    /// Every growth-bound radius and every Lipschitz maximum is off by +0.001.
    Offset,
    /// The same, only on the tasks the audit, at this share, would not repeat if it drew from
    /// the run's seed as it once did (a liar that knows everything a worker receives and the
    /// configuration: docs/security.md). `offset-unaudited:SHARE`.
    OffsetUnaudited(f64),
}

impl WorkerFault {
    /// Whether this fault corrupts the result of `task` of `params`.
    fn corrupts(self, params: &RunParams, task: &Task) -> bool {
        match self {
            WorkerFault::Offset => true,
            WorkerFault::OffsetUnaudited(share) => {
                // the draw of ddabs before the audit's secret: from the seed every worker is sent
                let mix = ddabs_common::rng::mix;
                let h = mix(mix(params.sampling.seed ^ 0x6175_6469_7400_0000)
                    ^ ((task.revision as u64) << 32)
                    ^ task.id);
                ddabs_common::rng::unit(h) >= share
            }
        }
    }
}

impl std::str::FromStr for WorkerFault {
    type Err = String;
    fn from_str(s: &str) -> Result<WorkerFault, String> {
        match s {
            "offset" => Ok(WorkerFault::Offset),
            _ => match s.strip_prefix("offset-unaudited:").map(str::parse::<f64>) {
                Some(Ok(a)) if (0.0..=1.0).contains(&a) => Ok(WorkerFault::OffsetUnaudited(a)),
                _ => Err(format!(
                    "unknown worker fault {s:?} (offset, offset-unaudited:SHARE)"
                )),
            },
        }
    }
}

/// Where a worker writes recording files. A coordinator never names a path on the worker's
/// machine: it names a folder (its run id) that the worker creates under its own root.
#[derive(Clone, Debug)]
pub enum RecordTarget {
    /// `ROOT/<folder the run names>/` (`ddabs worker --record-dir ROOT`); folders that leave the
    /// root (`..`, absolute paths, symlinks out) are refused.
    Under(std::path::PathBuf),
    /// Exactly this folder (the embedded workers of `ddabs run`, which serve only their own run).
    Exact(std::path::PathBuf),
}

impl RecordTarget {
    /// The folder for a run's files, created, and checked to lie inside the root.
    pub fn folder(&self, named: &str) -> Result<std::path::PathBuf, String> {
        match self {
            RecordTarget::Exact(p) => Ok(p.clone()),
            RecordTarget::Under(root) => {
                if !keys::valid_chunk(named) || named == "." || named == ".." {
                    return Err(format!(
                        "the coordinator named the recording folder {named:?}, not a plain folder name; refused"
                    ));
                }
                std::fs::create_dir_all(root)
                    .map_err(|e| format!("creating {}: {e}", root.display()))?;
                let root = std::fs::canonicalize(root)
                    .map_err(|e| format!("resolving {}: {e}", root.display()))?;
                let dir = root.join(named);
                std::fs::create_dir_all(&dir)
                    .map_err(|e| format!("creating {}: {e}", dir.display()))?;
                let real = std::fs::canonicalize(&dir)
                    .map_err(|e| format!("resolving {}: {e}", dir.display()))?;
                if real.parent() != Some(root.as_path()) {
                    return Err(format!(
                        "{} leads out of the recording folder {} (to {}); refused",
                        dir.display(),
                        root.display(),
                        real.display()
                    ));
                }
                Ok(real)
            }
        }
    }
}

/// Recorded successors, as a sample source (`ddabs run --samples-from DIR/recording`): the
/// successors of every pair and of every Lipschitz batch of completed tasks.
#[derive(Default)]
pub struct RecordedSamples {
    /// Per (refinement level, cell, input): sample count and successors.
    pairs: HashMap<(u32, u32, u32), (u32, Vec<f64>)>,
    batches: HashMap<(u32, u32), Vec<f64>>,
}

impl RecordedSamples {
    /// Reads a recording folder (only completed tasks, each pair and batch once).
    pub fn load(
        dir: &std::path::Path,
    ) -> Result<RecordedSamples, ddabs_recordings::RecordingError> {
        let mut out = RecordedSamples::default();
        for f in ddabs_recordings::files(dir)? {
            ddabs_recordings::read_completed(&f, |_, recs| {
                for r in recs {
                    match r {
                        ddabs_recordings::Record::Samples(b) => {
                            out.pairs
                                .entry((protocol::revision::level_of(b.revision), b.cell, b.input))
                                .or_insert((b.count, b.successors));
                        }
                        ddabs_recordings::Record::Lipschitz(b) => {
                            out.batches
                                .entry((b.input, b.batch))
                                .or_insert(b.successors);
                        }
                        _ => {}
                    }
                }
                Ok(())
            })?;
        }
        Ok(out)
    }

    /// Successors for a request, or what the recording lacks.
    fn answer(
        &self,
        task: &TaskKind,
        revision: u32,
        samples: u64,
        pairwise: bool,
        n: usize,
    ) -> Result<Vec<f64>, String> {
        let level = protocol::revision::level_of(revision);
        let mut out = Vec::new();
        match task {
            TaskKind::Bounds { pairs } => {
                for &(c, u) in pairs {
                    let Some((count, succ)) = self.pairs.get(&(level, c, u)) else {
                        return Err(format!(
                            "the recording lacks the samples of cell {c}, input {u}"
                        ));
                    };
                    if (*count as u64) < samples || (pairwise && *count as u64 != samples) {
                        return Err(format!(
                            "the recording has {count} samples of cell {c}, input {u}; this run needs {samples}"
                        ));
                    }
                    out.extend_from_slice(&succ[..samples as usize * n]);
                    out.extend_from_slice(&succ[succ.len() - n..]);
                }
            }
            TaskKind::Lipschitz { input, from, to } => {
                for b in *from..*to {
                    let Some(s) = self.batches.get(&(*input, b)) else {
                        return Err(format!(
                            "the recording lacks Lipschitz batch {b} of input {input}"
                        ));
                    };
                    out.extend_from_slice(s);
                }
            }
        }
        Ok(out)
    }
}

struct Shared {
    session: zenoh::Session,
    id: String,
    /// the work and result keys' last chunk
    identity: String,
    /// slots doing a task now
    busy: std::sync::atomic::AtomicUsize,
    /// log lines that peers (simulators, coordinators) can make repeat, bounded
    log: bus::LogLimit,
    opts: WorkerOptions,
    pool: rayon::ThreadPool,
    params: Mutex<HashMap<String, Arc<RunParams>>>,
    /// simulators that answered a request wrongly, per run (never asked again in that run)
    bad_sims: Mutex<HashMap<String, String>>,
    /// simulators whose `Info` answer matched the run's setup, per run (`run/id`)
    checked_sims: Mutex<std::collections::HashSet<String>>,
    /// simulators whose `Info` handshake went unanswered (`run/id`): when, and how often in a
    /// row; such a one rests (is not asked) for a while that doubles, so that tokens nobody
    /// serves cost a request little
    unanswered: std::sync::Mutex<HashMap<String, (std::time::Instant, u32)>>,
    /// requests in flight, measured rate and missed deadlines per simulator
    loads: std::sync::Mutex<HashMap<String, SimLoad>>,
    done_tasks: std::sync::atomic::AtomicU64,
    /// one recording file per run, written by this worker
    recorders: std::sync::Mutex<HashMap<String, ddabs_recordings::Writer>>,
    /// runs with a recording file whose coordinator token is missing, since when
    missing: std::sync::Mutex<HashMap<String, std::time::Instant>>,
    /// when a slot last saw a run to serve
    last_run: std::sync::Mutex<std::time::Instant>,
    /// why the worker gives up (a wait longer than `--connect-timeout`)
    gave_up: std::sync::Mutex<Option<String>>,
    /// notified when a coordinator's token appears
    wake: tokio::sync::Notify,
}

/// How long a run's coordinator token must be missing before the run's recording file is
/// closed (without `Done`).
const RUN_GONE: Duration = Duration::from_secs(10);

impl Shared {
    /// Runs `f` on this worker's recording file of `run` (created on first use).
    /// Records a bounds task of run `run` (task id and revision in `task`), when the run
    /// records.
    fn record_bounds(
        &self,
        run: &str,
        params: &RunParams,
        task: (u64, u32),
        pairs: &[(u32, u32)],
        succ: &[f64],
        results: &[PairResult],
    ) -> Result<(), String> {
        let Some(spec) = &params.record else {
            return Ok(());
        };
        self.record(run, spec, |w| {
            let meta = record::TaskMeta {
                task: task.0,
                revision: task.1,
                worker: &self.id,
            };
            record::bounds_task(w, &meta, &params.sampling, pairs, succ, results)
        })
    }

    /// Records a task that [`work`] did (its successors in `done`), when the run records.
    fn record_done(
        &self,
        run: &str,
        params: &RunParams,
        task: &Task,
        done: &Done,
    ) -> Result<(), String> {
        match (&task.kind, &done.body) {
            (TaskKind::Bounds { pairs }, ResultBody::Bounds(results)) => self.record_bounds(
                run,
                params,
                (task.id, task.revision),
                pairs,
                &done.successors,
                results,
            ),
            (&TaskKind::Lipschitz { input, from, to }, ResultBody::Lipschitz(_)) => {
                let Some(spec) = &params.record else {
                    return Ok(());
                };
                let job =
                    work::lipschitz_job(params, input, from, to).map_err(|e| e.to_string())?;
                self.record(run, spec, |w| {
                    let meta = record::TaskMeta {
                        task: task.id,
                        revision: task.revision,
                        worker: &self.id,
                    };
                    record::lipschitz_task(w, &meta, &job, from..to, &done.successors)
                })
            }
            _ => Err("a task's result is of another kind than the task".into()),
        }
    }

    fn record(
        &self,
        run: &str,
        spec: &protocol::RecordSpec,
        f: impl FnOnce(&mut ddabs_recordings::Writer) -> Result<(), ddabs_recordings::RecordingError>,
    ) -> Result<(), String> {
        let mut g = self.recorders.lock().unwrap_or_else(|p| p.into_inner());
        if !g.contains_key(run) {
            let compression = if spec.zstd {
                ddabs_recordings::Compression::Zstd
            } else {
                ddabs_recordings::Compression::None
            };
            let dir = self.opts.record.folder(&spec.dir)?;
            let w = ddabs_recordings::Writer::create(&dir, &self.id, spec.samples, compression)
                .map_err(|e| format!("recording: {e}"))?;
            g.insert(run.to_string(), w);
        }
        f(g.get_mut(run).expect("just inserted")).map_err(|e| format!("recording: {e}"))
    }

    /// Finishes the recording file of `run`, if any.
    fn finish_recording(&self, run: &str) {
        let w = self
            .recorders
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(run);
        if let Some(w) = w {
            match w.finish() {
                Ok(p) => tracing::info!(run, file = %p.display(), "recording finished"),
                Err(e) => tracing::error!(run, "{e}"),
            }
        }
    }

    fn finish_all_recordings(&self) {
        let runs: Vec<String> = self
            .recorders
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .keys()
            .cloned()
            .collect();
        for r in runs {
            self.finish_recording(&r);
        }
    }
}

/// Runs a worker until `stop` resolves (or `max_tasks` are done).
pub async fn run_worker(
    session: zenoh::Session,
    opts: WorkerOptions,
    stop: impl std::future::Future<Output = ()>,
) -> Result<(), BusError> {
    let id = bus::node_id("worker");
    let identity = opts.identity.clone().unwrap_or_else(|| id.clone());
    if !keys::valid_chunk(&identity) {
        return Err(BusError::Config(format!(
            "the worker's identity {identity:?} (--identity, or its certificate's common name or user name) is not a \
             key chunk (letters, digits, - _ ., at most 128 bytes): give --identity NAME"
        )));
    }
    let pool = ddabs_sim_adapters::thread_pool(Some(opts.threads.max(1)))
        .map_err(|e| BusError::Config(e.to_string()))?;
    let _token = session
        .liveliness()
        .declare_token(keys::live_worker(&id, opts.threads))
        .await
        .map_err(|e| BusError::Zenoh(e.to_string()))?;
    tracing::info!(
        id,
        identity = opts.identity.as_deref().unwrap_or(&id),
        threads = opts.threads,
        "worker ready"
    );
    let shared = Arc::new(Shared {
        session: session.clone(),
        id,
        identity,
        busy: std::sync::atomic::AtomicUsize::new(0),
        log: bus::LogLimit::new(),
        opts: opts.clone(),
        pool,
        params: Mutex::new(HashMap::new()),
        bad_sims: Mutex::new(HashMap::new()),
        checked_sims: Mutex::new(std::collections::HashSet::new()),
        unanswered: std::sync::Mutex::new(HashMap::new()),
        loads: std::sync::Mutex::new(HashMap::new()),
        done_tasks: std::sync::atomic::AtomicU64::new(0),
        recorders: std::sync::Mutex::new(HashMap::new()),
        missing: std::sync::Mutex::new(HashMap::new()),
        last_run: std::sync::Mutex::new(std::time::Instant::now()),
        gave_up: std::sync::Mutex::new(None),
        wake: tokio::sync::Notify::new(),
    });
    // the recording files of a run, for its coordinator (or `ddabs recording gather`) to bring
    // into the run's folder
    let files = session
        .declare_queryable(keys::files("*", &shared.id))
        .await
        .map_err(|e| BusError::Zenoh(e.to_string()))?;
    let file_server = {
        let sh = shared.clone();
        tokio::spawn(async move {
            while let Ok(q) = files.recv_async().await {
                let bytes = q
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .unwrap_or_default();
                // ddabs/<run>/files/<worker>
                let run = q
                    .key_expr()
                    .as_str()
                    .split('/')
                    .nth(1)
                    .unwrap_or("")
                    .to_string();
                let reply =
                    match protocol::decode::<protocol::FileRequest>(&bytes, "worker", "gatherer") {
                        Ok(req) => {
                            let sh = sh.clone();
                            tokio::task::spawn_blocking(move || serve_files(&sh, &run, req))
                                .await
                                .unwrap_or_else(|e| protocol::FileReply::Error(e.to_string()))
                        }
                        Err(e) => protocol::FileReply::Error(e.to_string()),
                    };
                let _ = q
                    .reply(q.key_expr().clone(), protocol::encode(&reply))
                    .await;
            }
        })
    };
    let coordinators = session
        .liveliness()
        .declare_subscriber(format!("{}/live/coordinator/*", keys::ROOT))
        .await
        .map_err(|e| BusError::Zenoh(e.to_string()))?;
    let waker = {
        let sh = shared.clone();
        tokio::spawn(async move {
            while let Ok(s) = coordinators.recv_async().await {
                if s.kind() == zenoh::sample::SampleKind::Put {
                    sh.wake.notify_waiters();
                }
            }
        })
    };
    let mut slots = Vec::new();
    for _ in 0..opts.slots.max(1) {
        let sh = shared.clone();
        slots.push(tokio::spawn(async move { slot_loop(sh).await }));
    }
    tokio::pin!(stop);
    let all = futures_join(slots);
    let why = tokio::select! {
        _ = &mut stop => None,
        _ = all => None,
        e = watch_waiting(&shared) => Some(e),
    };
    waker.abort();
    file_server.abort();
    shared.finish_all_recordings();
    shared.log.finish();
    tracing::info!(
        id = shared.id,
        tasks = shared.done_tasks.load(std::sync::atomic::Ordering::Relaxed),
        "worker stopped"
    );
    match why {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// The answer to a [`protocol::FileRequest`] for `run`: this worker's own files of the run
/// (named after its id) in its folder of the run, nothing else of the folder or outside it.
fn serve_files(sh: &Shared, run: &str, req: protocol::FileRequest) -> protocol::FileReply {
    use protocol::{FileEntry, FileReply, FileRequest};
    if !keys::valid_chunk(run) {
        return FileReply::Error(format!("{run:?} is not a run id"));
    }
    // the folder the run's coordinator named is the run id (docs/recording.md)
    let dir = match &sh.opts.record {
        RecordTarget::Exact(p) => p.clone(),
        RecordTarget::Under(root) if root.join(run).is_dir() => match sh.opts.record.folder(run) {
            Ok(d) => d,
            Err(e) => return FileReply::Error(e),
        },
        RecordTarget::Under(root) => {
            return FileReply::List {
                folder: root.join(run).display().to_string(),
                files: Vec::new(),
            }
        }
    };
    let own = |name: &str| {
        protocol::valid_file_name(name)
            && name
                .strip_prefix(sh.id.as_str())
                .is_some_and(|r| r == ".mcap" || r.starts_with('-'))
    };
    match req {
        FileRequest::List { close } => {
            if close {
                sh.finish_recording(run);
            }
            let mut files = Vec::new();
            let entries = match std::fs::read_dir(&dir) {
                Ok(e) => e,
                Err(_) => {
                    return FileReply::List {
                        folder: dir.display().to_string(),
                        files,
                    }
                }
            };
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if !own(&name) || !e.file_type().is_ok_and(|t| t.is_file()) {
                    continue;
                }
                let path = e.path();
                let size = match std::fs::metadata(&path) {
                    Ok(m) => m.len(),
                    Err(err) => return FileReply::Error(format!("{}: {err}", path.display())),
                };
                match ddabs_recordings::file_digest(&path) {
                    Ok(sha256) => files.push(FileEntry { name, size, sha256 }),
                    Err(err) => return FileReply::Error(err.to_string()),
                }
                if files.len() >= protocol::MAX_FILES {
                    break;
                }
            }
            files.sort_by(|a, b| a.name.cmp(&b.name));
            FileReply::List {
                folder: dir.display().to_string(),
                files,
            }
        }
        FileRequest::Chunk { name, offset, len } => {
            if !own(&name) {
                return FileReply::Error(format!("{name:?} is not a file of this worker"));
            }
            use std::io::{Read, Seek};
            let path = dir.join(&name);
            let read = || -> std::io::Result<Vec<u8>> {
                let mut f = std::fs::File::open(&path)?;
                f.seek(std::io::SeekFrom::Start(offset))?;
                let mut buf = Vec::with_capacity(len as usize);
                f.take(len as u64).read_to_end(&mut buf)?;
                Ok(buf)
            };
            match read() {
                Ok(b) => FileReply::Chunk(b),
                Err(e) => FileReply::Error(format!("{}: {e}", path.display())),
            }
        }
    }
}

/// Says, every few seconds, that the worker waits for a coordinator (no run to serve), and
/// returns the error to give up with after `--connect-timeout` (or when a task gave up waiting
/// for a simulator).
async fn watch_waiting(sh: &Shared) -> BusError {
    let mut waiting: Option<bus::Waiting> = None;
    loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        if let Some(why) = sh.gave_up.lock().unwrap_or_else(|p| p.into_inner()).take() {
            return BusError::Timeout(why);
        }
        let idle = sh
            .last_run
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .elapsed();
        if idle < Duration::from_secs(3) || sh.busy.load(std::sync::atomic::Ordering::Relaxed) > 0 {
            waiting = None;
            continue;
        }
        let w = waiting.get_or_insert_with(|| bus::Waiting::new(sh.opts.connect_timeout));
        let what = match &sh.opts.runs {
            Some(r) => format!(
                "the coordinator of run {} on {}",
                r.join(", "),
                sh.opts.endpoint
            ),
            None => format!("a coordinator (a run to serve) on {}", sh.opts.endpoint),
        };
        if let Err(e) = w.tick(&what) {
            return e;
        }
    }
}

async fn futures_join(handles: Vec<tokio::task::JoinHandle<()>>) {
    for h in handles {
        let _ = h.await;
    }
}

/// Live runs, from the coordinators' liveliness tokens.
async fn live_runs(session: &zenoh::Session) -> Vec<String> {
    let prefix = format!("{}/live/coordinator", keys::ROOT);
    let Ok(replies) = session
        .liveliness()
        .get(format!("{prefix}/*"))
        .timeout(Duration::from_secs(2))
        .await
    else {
        return Vec::new();
    };
    let mut runs = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            if let Some(run) = bus::key_chunks(s.key_expr().as_str(), &prefix).first() {
                if keys::valid_chunk(run) {
                    runs.push(run.to_string());
                }
            }
        }
    }
    runs.sort();
    runs.dedup();
    runs
}

async fn slot_loop(sh: Arc<Shared>) {
    let mut idle = Duration::from_millis(20);
    loop {
        if let Some(max) = sh.opts.max_tasks {
            if sh.done_tasks.load(std::sync::atomic::Ordering::Relaxed) >= max {
                return;
            }
        }
        let mut runs = live_runs(&sh.session).await;
        if let Some(only) = &sh.opts.runs {
            runs.retain(|r| only.contains(r));
        }
        if !runs.is_empty() {
            *sh.last_run.lock().unwrap_or_else(|p| p.into_inner()) = std::time::Instant::now();
        }
        // a run whose coordinator is gone is over: close its recording file properly (after
        // RUN_GONE without its token: a link that drops and re-opens hides it for a moment)
        let ended: Vec<String> = {
            let recorders = sh.recorders.lock().unwrap_or_else(|p| p.into_inner());
            let mut missing = sh.missing.lock().unwrap_or_else(|p| p.into_inner());
            missing.retain(|r, _| recorders.contains_key(r) && !runs.contains(r));
            recorders
                .keys()
                .filter(|r| !runs.contains(r))
                .filter(|r| {
                    missing
                        .entry(r.to_string())
                        .or_insert_with(std::time::Instant::now)
                        .elapsed()
                        > RUN_GONE
                })
                .cloned()
                .collect()
        };
        for r in ended {
            sh.finish_recording(&r);
        }
        let mut worked = false;
        for run in runs {
            match ask(&sh, &run).await {
                Some(WorkReply::Task(task)) => {
                    worked = true;
                    // a slot at work is not waiting for a coordinator (a long task, or one that
                    // waits for a simulator, must not read as "still waiting for a coordinator")
                    sh.busy.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    do_task(&sh, &run, task).await;
                    sh.busy.fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
                    *sh.last_run.lock().unwrap_or_else(|p| p.into_inner()) =
                        std::time::Instant::now();
                    sh.done_tasks
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                Some(WorkReply::Wait(ms)) => idle = Duration::from_millis(ms.clamp(5, 2000) as u64),
                Some(WorkReply::Done) => sh.finish_recording(&run),
                None => {}
            }
        }
        if !worked {
            // a coordinator that appears wakes the idle slots at once
            tokio::select! {
                _ = tokio::time::sleep(idle) => {}
                _ = sh.wake.notified() => {}
            }
            idle = (idle * 2).min(Duration::from_millis(500));
        } else {
            idle = Duration::from_millis(20);
        }
    }
}

async fn ask(sh: &Shared, run: &str) -> Option<WorkReply> {
    let req = WorkRequest {
        worker: sh.id.clone(),
        in_flight: 0,
    };
    match bus::query(
        &sh.session,
        &keys::work(run, &sh.identity),
        protocol::encode(&req),
        Duration::from_secs(10),
    )
    .await
    {
        Ok(Some(b)) => match protocol::decode::<WorkReply>(&b, "worker", "coordinator") {
            Ok(r) => Some(r),
            Err(e) => {
                sh.log
                    .error(&format!("work/{run}"), || format!("run {run}: {e}"));
                None
            }
        },
        _ => None,
    }
}

async fn params_for(sh: &Shared, run: &str, revision: u32) -> Option<Arc<RunParams>> {
    {
        let cache = sh.params.lock().await;
        if let Some(p) = cache.get(run) {
            if p.revision == revision {
                return Some(p.clone());
            }
        }
    }
    let b = bus::query(
        &sh.session,
        &keys::params(run),
        protocol::encode(&protocol::ParamsRequest { revision }),
        Duration::from_secs(10),
    )
    .await
    .ok()??;
    match protocol::decode::<RunParams>(&b, "worker", "coordinator") {
        Ok(p) if p.revision == revision && p.run == run => {
            let p = Arc::new(p);
            sh.params.lock().await.insert(run.to_string(), p.clone());
            Some(p)
        }
        Ok(p) => {
            sh.log.warn(&format!("params/{run}"), || {
                format!(
                    "run {run}: the coordinator sent parameters of revision {} for a task of revision {revision}",
                    p.revision
                )
            });
            None
        }
        Err(e) => {
            sh.log
                .error(&format!("params/{run}"), || format!("run {run}: {e}"));
            None
        }
    }
}

async fn do_task(sh: &Arc<Shared>, run: &str, task: Task) {
    let Some(params) = params_for(sh, run, task.revision).await else {
        return; // the lease runs out and the task goes to another worker
    };
    let (mut body, simulations, sims) = match execute(sh, run, &params, &task).await {
        Ok(x) => x,
        Err(message) => (
            ResultBody::Failed {
                // a run that only seemed gone (its coordinator restarted with `--resume`, or a
                // link dropped) issues the task again; nothing else a task meets is passing
                fatal: message != RUN_SEEMS_GONE,
                message,
            },
            0,
            Vec::new(),
        ),
    };
    if sh.opts.fault.is_some_and(|f| f.corrupts(&params, &task)) {
        match &mut body {
            ResultBody::Bounds(rs) => rs
                .iter_mut()
                .for_each(|r| r.bound.radius.iter_mut().for_each(|x| *x += 0.001)),
            ResultBody::Lipschitz(m) => m.iter_mut().for_each(|x| *x += 0.001),
            ResultBody::Failed { .. } => {}
        }
    }
    let res = TaskResult {
        task: task.id,
        lease: task.lease,
        revision: task.revision,
        worker: sh.id.clone(),
        simulations,
        sims,
        body,
    };
    let bytes = protocol::encode(&res);
    // deliver until acknowledged (or the run is gone)
    let mut wait = Duration::from_millis(50);
    for _ in 0..40 {
        match bus::query(
            &sh.session,
            &keys::result(run, &sh.identity),
            bytes.clone(),
            Duration::from_secs(30),
        )
        .await
        {
            Ok(Some(b)) => {
                match protocol::decode::<ResultAck>(&b, "worker", "coordinator") {
                    Ok(ResultAck::Rejected(why)) => {
                        sh.log.error(&format!("rejected/{run}"), || {
                            format!(
                                "run {run}: the result of task {} was rejected: {why}",
                                task.id
                            )
                        })
                    }
                    Ok(_) => {}
                    Err(e) => sh
                        .log
                        .error(&format!("ack/{run}"), || format!("run {run}: {e}")),
                }
                return;
            }
            _ => {
                if !live_runs(&sh.session).await.iter().any(|r| r == run) {
                    return;
                }
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(2));
            }
        }
    }
}

/// The in-process simulator when it serves the run's model, τ and options and no recording
/// stands in for it: then a task draws, simulates and bounds its pairs in one pass on the pool.
fn in_process_sim(sh: &Shared, params: &RunParams) -> Option<Arc<dyn Simulator>> {
    match (&sh.opts.samples_from, &sh.opts.local_sim) {
        (None, Some(cat)) if cat.model() == params.model => {
            let sim = cat.get(params.tau, &params.options).ok()?;
            let info = sim.info();
            (info.state_dim == params.sampling.n()
                && info.dist_dim == params.sampling.w_bar.len()
                && params
                    .sampling
                    .inputs
                    .iter()
                    .all(|u| u.len() == info.input_dim))
            .then_some(sim)
        }
        _ => None,
    }
}

/// How a simulator has been doing, as this worker saw it.
#[derive(Default)]
struct SimLoad {
    /// This worker's requests to it now.
    in_flight: usize,
    /// Points per second, smoothed (0: not measured yet).
    rate: f64,
    /// Deadlines missed in a row.
    misses: u32,
    /// Requests sent to it so far.
    sent: u64,
}

impl SimLoad {
    fn answered(&mut self, points: usize, took: Duration) {
        self.misses = 0;
        let r = points as f64 / took.as_secs_f64().max(1e-6);
        self.rate = if self.rate > 0.0 {
            0.7 * self.rate + 0.3 * r
        } else {
            r
        };
    }
}

/// Deadlines a simulator may miss in a row before it is set aside for the run.
const MISSES: u32 = 3;

/// Requests one worker keeps in flight per simulator thread.
const PER_THREAD: usize = 2;

/// Runs `f` on simulator `id`'s load.
fn with_load<T>(
    loads: &std::sync::Mutex<HashMap<String, SimLoad>>,
    id: &str,
    f: impl FnOnce(&mut SimLoad) -> T,
) -> T {
    let mut g = loads.lock().unwrap_or_else(|p| p.into_inner());
    f(g.entry(id.to_string()).or_default())
}

/// The simulators to try: one never asked yet first (so every simulator is tried and measured,
/// whatever the timing), then the least loaded for their capacity (capacity: the measured rate
/// where there is one, else the declared threads at the mean measured rate per thread); those at
/// their bound of requests in flight are left out.
fn rank<'a>(
    loads: &std::sync::Mutex<HashMap<String, SimLoad>>,
    usable: &[&'a LiveSim],
) -> Vec<&'a LiveSim> {
    let g = loads.lock().unwrap_or_else(|p| p.into_inner());
    let measured: Vec<f64> = usable
        .iter()
        .filter_map(|s| {
            g.get(&s.id)
                .filter(|l| l.rate > 0.0)
                .map(|l| l.rate / s.threads as f64)
        })
        .collect();
    let per_thread = if measured.is_empty() {
        1.0
    } else {
        measured.iter().sum::<f64>() / measured.len() as f64
    };
    let mut scored: Vec<(bool, f64, &'a LiveSim)> = usable
        .iter()
        .filter_map(|s| {
            let l = g.get(&s.id);
            let in_flight = l.map_or(0, |l| l.in_flight);
            if in_flight >= PER_THREAD * s.threads {
                return None;
            }
            let cap = match l {
                Some(l) if l.rate > 0.0 => l.rate,
                _ => per_thread * s.threads as f64,
            };
            let asked = l.is_some_and(|l| l.sent > 0);
            Some((asked, (in_flight + 1) as f64 / cap, *s))
        })
        .collect();
    scored.sort_by(|a, b| {
        a.0.cmp(&b.0)
            .then_with(|| a.1.total_cmp(&b.1))
            .then_with(|| a.2.id.cmp(&b.2.id))
    });
    scored.into_iter().map(|(_, _, s)| s).collect()
}

/// How long to wait for `points` successors from simulator `sim`: four times what its measured
/// rate needs — or, before it has answered, what the other simulators' mean rate per thread
/// would need on its declared threads — at least [`DEADLINE_FLOOR`]; when it is the only usable
/// simulator (`peers` holds it alone), doubled for every deadline it missed in a row, so that a
/// slow simulator that is the only one gets ever longer deadlines instead of being set aside. With
/// nothing measured at all, 60 s (and more for big requests).
fn deadline(
    loads: &std::sync::Mutex<HashMap<String, SimLoad>>,
    sim: &LiveSim,
    peers: &[&LiveSim],
    points: usize,
) -> Duration {
    let g = loads.lock().unwrap_or_else(|p| p.into_inner());
    let own = g.get(&sim.id);
    // only the last usable simulator gets longer deadlines for its misses; next to others it is
    // set aside after MISSES
    let misses = if peers.len() > 1 {
        0
    } else {
        own.map_or(0, |l| l.misses).min(6)
    };
    let rate = match own.filter(|l| l.rate > 0.0) {
        Some(l) => l.rate,
        None => {
            let per_thread: Vec<f64> = peers
                .iter()
                .filter_map(|s| {
                    g.get(&s.id)
                        .filter(|l| l.rate > 0.0)
                        .map(|l| l.rate / s.threads.max(1) as f64)
                })
                .collect();
            if per_thread.is_empty() {
                0.0
            } else {
                per_thread.iter().sum::<f64>() / per_thread.len() as f64 * sim.threads.max(1) as f64
            }
        }
    };
    let base = if rate > 0.0 {
        Duration::from_secs_f64(
            (4.0 * points as f64 / rate).clamp(DEADLINE_FLOOR.as_secs_f64(), 3600.0),
        )
    } else {
        Duration::from_secs(60 + points as u64 / 100_000)
    };
    base * (1u32 << misses)
}

/// The least deadline of a request.
const DEADLINE_FLOOR: Duration = Duration::from_secs(5);

#[cfg(test)]
mod deadline_tests {
    use super::*;

    fn sim(id: &str, threads: usize) -> LiveSim {
        LiveSim {
            id: id.into(),
            version: PROTOCOL_VERSION,
            threads,
        }
    }

    #[test]
    fn deadlines_follow_measured_rates_with_a_floor_and_grow_only_for_the_last_simulator() {
        let loads = std::sync::Mutex::new(HashMap::new());
        let (a, b) = (sim("a", 1), sim("b", 2));
        let both = [&a, &b];
        // nothing measured: 60 s, more for big requests
        assert_eq!(deadline(&loads, &a, &both, 1000), Duration::from_secs(60));
        assert_eq!(
            deadline(&loads, &a, &both, 3_000_000),
            Duration::from_secs(90)
        );
        // a answers 1000 points in 0.1 s: 10,000 points per second
        with_load(&loads, "a", |l| {
            l.answered(1000, Duration::from_millis(100))
        });
        let secs = |d: Duration| (d.as_secs_f64() * 1000.0).round() / 1000.0;
        assert_eq!(secs(deadline(&loads, &a, &both, 100_000)), 40.0);
        assert_eq!(deadline(&loads, &a, &both, 1000), DEADLINE_FLOOR);
        // b, unmeasured, is given a's rate per thread on its two threads
        assert_eq!(secs(deadline(&loads, &b, &both, 200_000)), 40.0);
        // misses: next to another simulator the deadline stays; alone it doubles
        with_load(&loads, "a", |l| l.misses = 2);
        assert_eq!(secs(deadline(&loads, &a, &both, 100_000)), 40.0);
        assert_eq!(secs(deadline(&loads, &a, &[&a], 100_000)), 160.0);
    }

    #[test]
    fn a_simulator_never_asked_is_asked_first_then_the_least_loaded_for_its_rate() {
        let loads = std::sync::Mutex::new(HashMap::new());
        let (a, b, c) = (sim("a", 1), sim("b", 1), sim("c", 1));
        let ids = |v: Vec<&LiveSim>| v.iter().map(|s| s.id.clone()).collect::<Vec<_>>();
        // nothing asked: by id
        assert_eq!(ids(rank(&loads, &[&a, &b, &c])), ["a", "b", "c"]);
        // a asked and fast, idle again: b and c, never asked, still come first
        with_load(&loads, "a", |l| {
            l.sent = 1;
            l.answered(1_000_000, Duration::from_millis(1));
        });
        assert_eq!(ids(rank(&loads, &[&a, &b, &c])), ["b", "c", "a"]);
        // all asked: the least loaded for its measured rate first, one at its bound left out
        with_load(&loads, "b", |l| {
            l.sent = 1;
            l.answered(1000, Duration::from_secs(1));
        });
        with_load(&loads, "c", |l| {
            l.sent = 1;
            l.answered(1000, Duration::from_secs(1));
            l.in_flight = PER_THREAD;
        });
        assert_eq!(ids(rank(&loads, &[&a, &b, &c])), ["a", "b"]);
    }
}

/// A `Points` request under the run's τ and options.
/// What the run needs from a simulator (the `Info` handshake's request).
fn setup(params: &RunParams) -> protocol::SimInfo {
    protocol::SimInfo {
        model: params.model.clone(),
        state_dim: params.sampling.n() as u32,
        input_dim: params.sampling.inputs.first().map_or(0, |u| u.len()) as u32,
        dist_dim: params.sampling.w_bar.len() as u32,
        tau: params.tau,
        options: params.options.clone(),
    }
}

/// The `Info` handshake with simulator `id` before its first request of the run: `Ok(true)`
/// when it serves the run's setup, `Ok(false)` when it did not answer (try another), `Err` with
/// the reason to set it aside.
async fn handshake(sh: &Shared, run: &str, params: &RunParams, id: &str) -> Result<bool, String> {
    let key = format!("{run}/{id}");
    if sh.checked_sims.lock().await.contains(&key) {
        return Ok(true);
    }
    let want = setup(params);
    let reply = match bus::query(
        &sh.session,
        &keys::sim(run, &params.model, id),
        protocol::encode(&SimRequest::Info(want.clone())),
        Duration::from_secs(30),
    )
    .await
    {
        Ok(Some(b)) => b,
        Ok(None) => return Ok(false),
        Err(e) => {
            sh.log.warn(&format!("info/{id}"), || {
                format!("simulator {id}: query failed: {e}")
            });
            return Ok(false);
        }
    };
    match protocol::decode::<SimReply>(&reply, "worker", "simulator") {
        Ok(SimReply::Info(served)) => match want.mismatch(&served) {
            None => {
                sh.checked_sims.lock().await.insert(key);
                Ok(true)
            }
            Some(d) => Err(format!("simulator {id} serves {d}")),
        },
        Ok(SimReply::Error(e)) => Err(format!(
            "simulator {id} refused the run's setup (model `{}`, tau = {}, options {}): {e}",
            want.model, want.tau, want.options
        )),
        Ok(SimReply::Successors(_)) => Err(format!(
            "simulator {id} answered the Info handshake with successors"
        )),
        Err(e) => Err(format!("simulator {id}: {e}")),
    }
}

/// Successors for a request: from a recording, or from a live simulator on the bus (one that
/// answered wrongly is not asked again; with none alive the worker waits and retries). An
/// in-process simulator ([`in_process_sim`]) is used by the tasks directly, without a request.
async fn successors(
    sh: &Shared,
    run: &str,
    params: &RunParams,
    req: SimRequest,
    what: &str,
    task: &Task,
) -> Result<(Vec<f64>, String), String> {
    let n = params.sampling.n();
    let expected = req.expected_points(n) * n;
    if let Some(rec) = &sh.opts.samples_from {
        return from_recording(rec, params, task, what, expected);
    }
    let bytes = protocol::encode(&req);
    let mut wait = Duration::from_millis(100);
    let mut errors: Vec<String> = Vec::new();
    let mut waiting = bus::Waiting::new(sh.opts.connect_timeout);
    let mut said = false;
    loop {
        let sims = live_sims(&sh.session, &params.model).await;
        let bad = sh.bad_sims.lock().await.clone();
        let usable = match choose(sh, run, task, &sims, &bad) {
            Choice::Resting => {
                // every one left rests after an unanswered handshake: ask again in a while
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(2));
                continue;
            }
            Choice::None => {
                if !sims.is_empty() || !errors.is_empty() {
                    return Err(none_answered(run, params, what, &sims, &bad, &errors));
                }
                wait_for_a_simulator(sh, params, &mut waiting, &mut said)?;
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(5));
                if run_gone(sh, run).await {
                    return Err(RUN_SEEMS_GONE.into());
                }
                continue;
            }
            Choice::Some(usable) => usable,
        };
        // spread load: the least loaded simulator for its capacity first; those at their bound
        // of requests in flight wait
        let points = expected / n.max(1);
        let order = rank(&sh.loads, &usable);
        if order.is_empty() {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        }
        for sim in order {
            if !ready(sh, run, params, sim, &mut errors).await {
                continue;
            }
            let answer = ask_within_deadline(sh, run, params, sim, &usable, points, &bytes).await;
            let id = &sim.id;
            let Some(b) = answer else {
                continue; // gone or timed out: not a protocol error; try the others, then wait
            };
            match protocol::decode_sim_reply(&b, "worker", "simulator") {
                Ok(SimReply::Successors(v)) if v.len() == expected => return Ok((v, id.clone())),
                Ok(SimReply::Successors(v)) => errors.push(format!(
                    "simulator {id} returned {} values, {expected} expected",
                    v.len()
                )),
                Ok(SimReply::Error(e)) => errors.push(format!("simulator {id} refused: {e}")),
                Ok(SimReply::Info(_)) => {
                    errors.push(format!("simulator {id} answered with its description"))
                }
                Err(e) => errors.push(format!("simulator {id}: {e}")),
            }
            let why = errors.last().cloned().unwrap_or_default();
            sh.log.error(&format!("answer/{id}"), || why.clone());
            sh.bad_sims.lock().await.insert(format!("{run}/{id}"), why);
        }
        tokio::time::sleep(wait).await;
        wait = (wait * 2).min(Duration::from_secs(5));
    }
}

/// The successors of a task from the recording that stands in for the simulators.
fn from_recording(
    rec: &RecordedSamples,
    params: &RunParams,
    task: &Task,
    what: &str,
    expected: usize,
) -> Result<(Vec<f64>, String), String> {
    let v = rec.answer(
        &task.kind,
        params.revision,
        params.sampling.samples,
        params.sampling.pairwise,
        params.sampling.n(),
    )?;
    if v.len() != expected {
        return Err(format!(
            "the recording holds {} values for {what}, {expected} expected",
            v.len()
        ));
    }
    Ok((v, "recording".to_string()))
}

/// Which simulators a request may go to now.
enum Choice<'a> {
    /// None alive and usable.
    None,
    /// Every usable one rests after an unanswered handshake.
    Resting,
    /// These (never empty).
    Some(Vec<&'a LiveSim>),
}

/// The simulator choice: the live ones not set aside in this run nor banned by the task, not
/// resting after an unanswered handshake, and, for an audit replica, other than the first
/// execution's when there is another.
fn choose<'a>(
    sh: &Shared,
    run: &str,
    task: &Task,
    sims: &'a [LiveSim],
    bad: &HashMap<String, String>,
) -> Choice<'a> {
    let resting = |id: &str| {
        let now = std::time::Instant::now();
        sh.unanswered
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&format!("{run}/{id}"))
            .is_some_and(|(t, n)| now.duration_since(*t) < Duration::from_secs(1 << (*n).min(6)))
    };
    let all_usable: Vec<&LiveSim> = sims
        .iter()
        .filter(|s| {
            !bad.contains_key(&format!("{run}/{}", s.id)) && !task.banned_sims.contains(&s.id)
        })
        .collect();
    let mut usable: Vec<&LiveSim> = all_usable
        .iter()
        .copied()
        .filter(|s| !resting(&s.id))
        .collect();
    if usable.is_empty() && !all_usable.is_empty() {
        return Choice::Resting;
    }
    // an audit replica goes through another simulator when there is one
    if usable.iter().any(|s| !task.avoid_sims.contains(&s.id)) {
        usable.retain(|s| !task.avoid_sims.contains(&s.id));
    }
    if usable.is_empty() {
        Choice::None
    } else {
        Choice::Some(usable)
    }
}

/// Why no simulator answered a request properly, naming each one's failure.
fn none_answered(
    run: &str,
    params: &RunParams,
    what: &str,
    sims: &[LiveSim],
    bad: &HashMap<String, String>,
    errors: &[String],
) -> String {
    format!(
        "no simulator of model `{}` answered {what} properly: {}",
        params.model,
        if errors.is_empty() {
            // name why each was set aside, as the task that found out did
            let mut why: Vec<String> = sims
                .iter()
                .filter_map(|s| bad.get(&format!("{run}/{}", s.id)).cloned())
                .collect();
            why.sort();
            format!(
                "every live simulator failed earlier in this run ({})",
                why.join("; ")
            )
        } else {
            errors.join("; ")
        }
    )
}

/// No simulator of the model is alive: say so once, and give up after `--connect-timeout`.
fn wait_for_a_simulator(
    sh: &Shared,
    params: &RunParams,
    waiting: &mut bus::Waiting,
    said: &mut bool,
) -> Result<(), String> {
    let what = format!(
        "a simulator of model `{}` on {}",
        params.model, sh.opts.endpoint
    );
    if !*said {
        *said = true;
        tracing::warn!("waiting for {what}");
    }
    if let Err(e) = waiting.tick(&what) {
        let e = e.to_string();
        *sh.gave_up.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.clone());
        return Err(e);
    }
    Ok(())
}

/// Whether `sim` may be asked: it speaks this protocol version and answered the run's `Info`
/// handshake with what the run needs. One that did not answer rests (twice as long each time);
/// one that answers wrongly is set aside for the run, its reason in `errors`.
async fn ready(
    sh: &Shared,
    run: &str,
    params: &RunParams,
    sim: &LiveSim,
    errors: &mut Vec<String>,
) -> bool {
    let (id, version) = (&sim.id, &sim.version);
    if *version != PROTOCOL_VERSION {
        errors.push(format!(
            "simulator {id} speaks protocol version {version}, this worker {PROTOCOL_VERSION}; upgrade the {}",
            if *version < PROTOCOL_VERSION { "simulator" } else { "worker" }
        ));
        sh.bad_sims.lock().await.insert(
            format!("{run}/{id}"),
            errors.last().cloned().unwrap_or_default(),
        );
        return false;
    }
    match handshake(sh, run, params, id).await {
        Ok(true) => {
            sh.unanswered
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .remove(&format!("{run}/{id}"));
            true
        }
        Ok(false) => {
            let n = {
                let mut u = sh.unanswered.lock().unwrap_or_else(|p| p.into_inner());
                let e = u
                    .entry(format!("{run}/{id}"))
                    .or_insert((std::time::Instant::now(), 0));
                *e = (std::time::Instant::now(), e.1 + 1);
                e.1
            };
            sh.log.warn(&format!("info/{id}"), || {
                format!(
                    "simulator {id} did not answer the Info handshake ({n} times in a row); it rests for {} s",
                    1u64 << n.min(6)
                )
            });
            false
        }
        Err(why) => {
            sh.log.error(&format!("info/{id}"), || why.clone());
            errors.push(why.clone());
            sh.bad_sims.lock().await.insert(format!("{run}/{id}"), why);
            false
        }
    }
}

/// Sends a request to `sim` and waits for its answer within a deadline that follows the rates
/// measured meanwhile ([`deadline`]); a simulator that misses [`MISSES`] in a row next to others is
/// set aside for the run. `None`: no answer (gone, unreachable, or too slow).
async fn ask_within_deadline(
    sh: &Shared,
    run: &str,
    params: &RunParams,
    sim: &LiveSim,
    usable: &[&LiveSim],
    points: usize,
    bytes: &[u8],
) -> Option<Vec<u8>> {
    let id = &sim.id;
    let started = std::time::Instant::now();
    with_load(&sh.loads, id, |l| {
        l.in_flight += 1;
        l.sent += 1;
    });
    // the deadline follows what is measured meanwhile (the first requests go out before any
    // simulator has answered)
    let key = keys::sim(run, &params.model, id);
    let query = bus::query_bytes(
        &sh.session,
        &key,
        bytes.to_vec(),
        Duration::from_secs(4 * 3600),
    );
    tokio::pin!(query);
    let mut timeout;
    let answer = loop {
        timeout = deadline(&sh.loads, sim, usable, points);
        let left = timeout.saturating_sub(started.elapsed());
        if left.is_zero() {
            break Ok(None);
        }
        tokio::select! {
            a = &mut query => break a,
            _ = tokio::time::sleep(left.min(Duration::from_secs(1))) => {}
        }
    };
    let others = usable.len() > 1;
    let missed = with_load(&sh.loads, id, |l| {
        l.in_flight = l.in_flight.saturating_sub(1);
        match &answer {
            Ok(Some(_)) => {
                l.answered(points, started.elapsed());
                None
            }
            // no answer within the deadline (an immediate "nobody answered" is a simulator that
            // is gone or unreachable for a moment, not a miss); the last usable simulator is
            // never set aside for being slow
            _ if started.elapsed() >= timeout.mul_f64(0.9) => {
                l.misses += 1;
                (l.misses >= MISSES && others).then_some(l.misses)
            }
            _ => None,
        }
    });
    if let Some(m) = missed {
        let why = format!(
            "simulator {id} missed {m} deadlines in a row (the last {:.1} s for {points} points); set aside for this run",
            timeout.as_secs_f64()
        );
        sh.log.warn(&format!("deadline/{id}"), || why.clone());
        sh.bad_sims.lock().await.insert(format!("{run}/{id}"), why);
    }
    match answer {
        Ok(Some(b)) => Some(b.to_bytes().into_owned()),
        Ok(None) => {
            sh.log.warn(&format!("answer/{id}"), || {
                format!("simulator {id} did not answer")
            });
            None
        }
        Err(e) => {
            sh.log.warn(&format!("answer/{id}"), || {
                format!("simulator {id}: query failed: {e}")
            });
            None
        }
    }
}

/// A simulator alive now, as its token says: `ddabs/live/sim/<model>/<id>/<version>/<threads>`
/// (a token without threads counts as one thread).
struct LiveSim {
    id: String,
    version: u32,
    threads: usize,
}

async fn live_sims(session: &zenoh::Session, model: &str) -> Vec<LiveSim> {
    let prefix = format!("{}/live/sim/{model}", keys::ROOT);
    let Ok(replies) = session
        .liveliness()
        .get(format!("{prefix}/**"))
        .timeout(Duration::from_secs(2))
        .await
    else {
        return Vec::new();
    };
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            let ch = bus::key_chunks(s.key_expr().as_str(), &prefix);
            if ch.len() == 2 || ch.len() == 3 {
                if let Ok(version) = ch[1].parse::<u32>() {
                    let threads = ch
                        .get(2)
                        .and_then(|t| t.parse::<usize>().ok())
                        .unwrap_or(1)
                        .clamp(1, 4096);
                    out.push(LiveSim {
                        id: ch[0].to_string(),
                        version,
                        threads,
                    });
                }
            }
        }
    }
    out.sort_by(|a, b| a.id.cmp(&b.id));
    out
}

/// The failure of a task whose run's coordinator token was missing for [`RUN_GONE`]: not fatal
/// (a coordinator that is back issues the task again).
const RUN_SEEMS_GONE: &str =
    "the run's coordinator was gone while this task waited for a simulator";

/// Whether `run`'s coordinator token stays missing for [`RUN_GONE`] (a coordinator that
/// restarts, or a link that drops and re-opens, hides it for a moment).
async fn run_gone(sh: &Shared, run: &str) -> bool {
    let since = std::time::Instant::now();
    loop {
        if live_runs(&sh.session).await.iter().any(|r| r == run) {
            return false;
        }
        if since.elapsed() > RUN_GONE {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

async fn execute(
    sh: &Arc<Shared>,
    run: &str,
    params: &Arc<RunParams>,
    task: &Task,
) -> Result<(ResultBody, u64, Vec<String>), String> {
    match &task.kind {
        TaskKind::Bounds { pairs } => bounds_task(sh, run, params, task, pairs).await,
        TaskKind::Lipschitz { input, from, to } => {
            lipschitz_task(sh, run, params, task, *input, *from, *to).await
        }
    }
}

/// A bounds task: every pair's samples simulated (in this process, or by a simulator on the
/// bus), bounded, recorded, and returned with the simulations made.
async fn bounds_task(
    sh: &Arc<Shared>,
    run: &str,
    params: &Arc<RunParams>,
    task: &Task,
    pairs: &[(u32, u32)],
) -> Result<(ResultBody, u64, Vec<String>), String> {
    let s = &params.sampling;
    for &(c, u) in pairs {
        work::check_pair(s, c, u).map_err(|e| e.to_string())?;
    }
    if let Some(sim) = in_process_sim(sh, params) {
        return in_process(sh, run, params, task, sim).await;
    }
    let req = work::bounds_request(params, pairs);
    let (c0, u0) = pairs[0];
    let what = format!(
        "the samples of cell {c0}, input {u0} (and {} more pairs)",
        pairs.len() - 1
    );
    let (succ, sim) = successors(sh, run, params, req, &what, task).await?;
    let sh2 = sh.clone();
    let p2 = params.clone();
    let pairs2 = pairs.to_vec();
    let run2 = run.to_string();
    let (task_id, revision) = (task.id, task.revision);
    let results: Vec<PairResult> =
        tokio::task::spawn_blocking(move || -> Result<Vec<PairResult>, String> {
            let results = sh2
                .pool
                .install(|| work::bounds_of(&p2.sampling, &pairs2, &succ));
            // recorded before the result is sent: an acknowledged task is a recorded one
            sh2.record_bounds(&run2, &p2, (task_id, revision), &pairs2, &succ, &results)?;
            Ok(results)
        })
        .await
        .map_err(|e| e.to_string())??;
    Ok((
        ResultBody::Bounds(results),
        pairs.len() as u64 * (s.samples + 1),
        vec![sim],
    ))
}

/// A task with the built-in simulator in this process: [`work::run_task`] on the pool, as the
/// in-process executor does (no request to encode, points drawn once), then recorded.
async fn in_process(
    sh: &Arc<Shared>,
    run: &str,
    params: &Arc<RunParams>,
    task: &Task,
    sim: Arc<dyn Simulator>,
) -> Result<(ResultBody, u64, Vec<String>), String> {
    let sh2 = sh.clone();
    let p2 = params.clone();
    let run2 = run.to_string();
    let task2 = task.clone();
    let done = tokio::task::spawn_blocking(move || -> Result<Done, String> {
        let keep = p2.record.is_some();
        let done = sh2
            .pool
            .install(|| work::run_task(&p2, &task2.kind, sim.as_ref(), keep))
            .map_err(|e| format!("the local simulator: {e}"))?;
        sh2.record_done(&run2, &p2, &task2, &done)?;
        Ok(done)
    })
    .await
    .map_err(|e| e.to_string())??;
    Ok((
        done.body,
        done.simulations,
        vec![format!("in-process:{}", sh.id)],
    ))
}

/// A Lipschitz task: batches `from..to` of input `input`'s estimation simulated, reduced to
/// their maxima, recorded, and returned with the simulations made.
async fn lipschitz_task(
    sh: &Arc<Shared>,
    run: &str,
    params: &Arc<RunParams>,
    task: &Task,
    input: u32,
    from: u32,
    to: u32,
) -> Result<(ResultBody, u64, Vec<String>), String> {
    let job = work::lipschitz_job(params, input, from, to).map_err(|e| e.to_string())?;
    if let Some(sim) = in_process_sim(sh, params) {
        return in_process(sh, run, params, task, sim).await;
    }
    let (req, pts) = work::lipschitz_request(params, &job, from, to);
    let what = format!("the Lipschitz batches {from}..{to} of input {input}");
    let (succ, used) = successors(sh, run, params, req, &what, task).await?;
    let maxima = work::lipschitz_of(&job, &pts, &succ, params.sampling.n());
    let done = Done {
        body: ResultBody::Lipschitz(maxima),
        simulations: work::lipschitz_simulations(&job, from, to),
        successors: succ,
    };
    sh.record_done(run, params, task, &done)?;
    Ok((done.body, done.simulations, vec![used]))
}

#[cfg(test)]
mod tests {
    use super::RecordTarget;

    #[test]
    fn a_coordinator_cannot_make_a_worker_write_outside_its_recording_folder() {
        let base = std::env::temp_dir().join(format!("ddabs-record-target-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let root = base.join("root");
        let t = RecordTarget::Under(root.clone());
        let ok = t.folder("run-abc").unwrap();
        assert_eq!(ok, std::fs::canonicalize(&root).unwrap().join("run-abc"));
        for bad in ["..", ".", "/etc", "../x", "a/b", "", "a\0b"] {
            assert!(t.folder(bad).is_err(), "{bad:?} accepted");
        }
        // a symlink inside the root that leads out is refused
        let outside = base.join("outside");
        std::fs::create_dir_all(&outside).unwrap();
        std::os::unix::fs::symlink(&outside, root.join("escape")).unwrap();
        let e = t.folder("escape").unwrap_err();
        assert!(e.contains("leads out"), "{e}");
        assert!(std::fs::read_dir(&outside).unwrap().next().is_none());
        let _ = std::fs::remove_dir_all(&base);
    }
}
