//! The coordinator on the bus: hands out tasks to whichever worker asks (a faster worker asks
//! more often), tracks leases and worker liveliness, re-issues lost tasks, ignores late and
//! duplicate results, and feeds accepted results to the run in task order-independent form.

use crate::bus::journal::{self, Entry, EntryRef, Journal, Journaled, TaskKey};
use crate::pipeline::executor::Estimation;
use crate::pipeline::executor::{Executor, PairList};
use anyhow::{anyhow, bail, Result};
use ddabs_bus as bus;
use ddabs_common::protocol::LipschitzSpec;
use ddabs_common::protocol::{
    self, keys, ResultAck, ResultBody, RunParams, Task, TaskKind, TaskResult, WorkReply,
    WorkRequest,
};
use ddabs_common::task::{PairResult, SamplingParams};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// How long a worker may hold a task before it is issued again.
pub const DEFAULT_LEASE: Duration = Duration::from_secs(120);

/// A lease token: 128 bits from the operating system's random source.
type Token = [u8; 16];

/// One task leased to one worker.
struct Lease {
    task: usize,
    worker: String,
    /// the holder's identity (the key chunk it asked under: docs/security.md)
    identity: String,
    issued: Instant,
    deadline: Instant,
}

/// A phase's tasks: listed, or the bounds of every pair of a grid in tasks of `per` consecutive
/// pairs, each made when it is needed (a run of 10⁸ pairs holds no list of its pairs).
#[derive(Clone, Debug)]
pub enum Tasks {
    /// These tasks.
    Listed(Arc<Vec<TaskKind>>),
    /// Task `t`: the pairs `t · per ..` of `total`, pair `i` being `(i / inputs, i % inputs)`.
    Pairs {
        /// Inputs.
        inputs: u32,
        /// Pairs.
        total: u64,
        /// Pairs a task.
        per: u64,
    },
}

impl Tasks {
    /// How many tasks.
    pub fn len(&self) -> usize {
        match self {
            Tasks::Listed(t) => t.len(),
            Tasks::Pairs { total, per, .. } => total.div_ceil(*per) as usize,
        }
    }

    /// Whether there is none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Task `t`.
    pub fn get(&self, t: usize) -> std::borrow::Cow<'_, TaskKind> {
        match self {
            Tasks::Listed(l) => std::borrow::Cow::Borrowed(&l[t]),
            Tasks::Pairs { inputs, total, per } => {
                let from = t as u64 * per;
                let to = (from + per).min(*total);
                let u = *inputs as u64;
                std::borrow::Cow::Owned(TaskKind::Bounds {
                    pairs: (from..to)
                        .map(|i| ((i / u) as u32, (i % u) as u32))
                        .collect(),
                })
            }
        }
    }
}

impl Default for Tasks {
    fn default() -> Tasks {
        Tasks::Listed(Arc::new(Vec::new()))
    }
}

impl From<Vec<TaskKind>> for Tasks {
    fn from(v: Vec<TaskKind>) -> Tasks {
        Tasks::Listed(Arc::new(v))
    }
}

#[derive(Default)]
struct Phase {
    revision: u32,
    batch_width: usize,
    tasks: Tasks,
    done: Vec<bool>,
    pending: VecDeque<usize>,
    /// live leases by token (a task may have a second, backup lease: see [`hand_out`])
    leases: HashMap<Token, Lease>,
    /// time from lease to accepted result, summed, and the number of such results
    took: (Duration, u32),
    /// tasks to be done twice and compared (the audit)
    audited: Vec<bool>,
    /// first results of audited tasks, waiting for their replica
    first: HashMap<usize, TaskResult>,
    /// audited tasks whose two results differed, waiting for a third
    disputed: HashMap<usize, (TaskResult, TaskResult)>,
    /// the worker and simulators of each task's accepted result
    by: Vec<Option<(String, Vec<String>)>>,
    /// each task's key in the journal (empty: not journaled)
    keys: Vec<TaskKey>,
}

impl Phase {
    /// How long a lease is held before an idle worker may back it up: twice the mean task time,
    /// at least [`BACKUP_AFTER`].
    fn backup_after(&self) -> Duration {
        let mean = match self.took {
            (d, k) if k > 0 => d / k,
            _ => Duration::ZERO,
        };
        (mean * 2).max(BACKUP_AFTER)
    }

    /// `None` when `task` is leased to nobody; otherwise whether every lease of it was issued
    /// more than `limit` before `now`.
    fn overdue(&self, task: usize, now: Instant, limit: Duration) -> Option<bool> {
        let mut leases = self.leases.values().filter(|l| l.task == task).peekable();
        leases.peek()?;
        Some(leases.all(|l| now.duration_since(l.issued) > limit))
    }

    fn leases_of(&self, task: usize) -> usize {
        self.leases.values().filter(|l| l.task == task).count()
    }

    /// Ends the leases `which` selects (their tokens go to `ended`); returns their tasks that
    /// are neither done nor leased to anyone else, to be issued again.
    fn end_leases(&mut self, ended: &mut Ended, which: impl Fn(&Lease) -> bool) -> Vec<usize> {
        let gone: Vec<Token> = self
            .leases
            .iter()
            .filter(|(_, l)| which(l))
            .map(|(t, _)| *t)
            .collect();
        let mut orphans = Vec::new();
        for t in gone {
            if let Some(l) = self.leases.remove(&t) {
                ended.insert(t);
                if !self.done[l.task] && self.leases_of(l.task) == 0 {
                    orphans.push(l.task);
                }
            }
        }
        orphans.sort_unstable();
        orphans.dedup();
        orphans
    }
}

/// Tokens of leases that ended (ran out, lost, or their task was done by another worker): a
/// result carrying one is answered `Ignored`, not `Rejected`. Bounded; forgetting old tokens
/// only turns a very late `Ignored` into a `Rejected`.
#[derive(Default)]
struct Ended(std::collections::HashSet<Token>);

impl Ended {
    const MAX: usize = 1 << 20;
    fn insert(&mut self, t: Token) {
        if self.0.len() >= Self::MAX {
            self.0.clear();
        }
        self.0.insert(t);
    }
}

#[derive(Default)]
struct State {
    params: HashMap<u32, Vec<u8>>,
    phase: Option<Phase>,
    finished: bool,
    /// tasks done per worker
    workers: BTreeMap<String, u64>,
    /// tasks whose accepted result came through each simulator
    simulators: BTreeMap<String, u64>,
    alive: BTreeMap<String, bool>,
    /// threads each worker's token declares
    threads: HashMap<String, usize>,
    /// identities (the work key's last chunk, which a router's access control binds to a
    /// certificate or user name) of the workers that asked, and what each identity answered
    ids: Identities,
    /// identities whose leases ran out unanswered (cleared by their next accepted result)
    strikes: HashMap<String, u32>,
    ended: Ended,
    log: bus::LogLimit,
    audit: AuditState,
    /// workers and simulators an audit set aside for the run
    banned_workers: std::collections::BTreeSet<String>,
    banned_sims: std::collections::BTreeSet<String>,
    /// workers and simulators whose results an earlier phase used
    contributed: std::collections::HashSet<String>,
    /// simulators alive now (from their tokens)
    live_sims: std::collections::BTreeSet<String>,
    /// where accepted results go before their worker hears `Accepted`
    journal: Option<Journal>,
    /// results of an earlier coordinator of this run, by task key (`--resume`)
    resume: HashMap<TaskKey, Journaled>,
    /// which of them a local recording must also hold
    resume_filter: Option<ResumeFilter>,
    /// what resuming saved
    resumed: crate::pipeline::executor::ResumeSummary,
}

/// The tasks a recording in the output folder holds complete, and the workers that wrote it:
/// a journaled result of one of those workers is taken only when its task is complete in the
/// recording (a killed `ddabs run` loses the last part of its workers' files; those tasks are
/// sampled again so that the recording stays whole).
#[derive(Clone, Debug, Default)]
pub struct ResumeFilter {
    /// Workers with a file in the recording.
    pub local_workers: std::collections::HashSet<String>,
    /// (revision, task) of every task complete in it.
    pub complete: std::collections::HashSet<(u32, TaskKind)>,
}

impl ResumeFilter {
    fn allows(&self, j: &Journaled) -> bool {
        !self.local_workers.contains(&j.worker)
            || self.complete.contains(&(j.revision, j.kind.clone()))
    }
}

/// Which identity each worker id asked under, and how many results each identity had
/// accepted: shares, limits and the slow start count per identity, not per claimed id (one
/// certificate may declare any number of ids).
#[derive(Default)]
struct Identities {
    of: HashMap<String, String>,
    answered: HashMap<String, u64>,
}

impl Identities {
    /// The most worker ids the coordinator tracks (a flood of claimed ids gets `Wait`).
    const MAX: usize = 1 << 16;

    /// The identity `worker` asked under (its own id when it never asked).
    fn of<'a>(&'a self, worker: &'a str) -> &'a str {
        self.of.get(worker).map(String::as_str).unwrap_or(worker)
    }

    /// Whether two worker ids are of one identity.
    fn same(&self, a: &str, b: &str) -> bool {
        self.of(a) == self.of(b)
    }

    /// Whether `worker`'s identity has had a result accepted in this run.
    fn proven(&self, worker: &str) -> bool {
        self.answered.get(self.of(worker)).is_some_and(|n| *n > 0)
    }
}

/// Whether a worker is alive that is of none of the identities of `not`, not set aside, and
/// (with `proven`) of an identity that has answered.
fn another_alive(
    alive: &BTreeMap<String, bool>,
    ids: &Identities,
    banned: &std::collections::BTreeSet<String>,
    not: &[&str],
    proven: bool,
) -> bool {
    alive.iter().any(|(w, a)| {
        *a && !banned.contains(w)
            && !banned.contains(ids.of(w))
            && not.iter().all(|n| !ids.same(w, n))
            && (!proven || ids.proven(w))
    })
}

/// The audit's settings and counts (docs/security.md).
#[derive(Default)]
struct AuditState {
    share: f64,
    /// the draw's key: from the operating system's random source, kept by the coordinator
    /// (and its journal, so that `--resume` continues the same draw), never sent to a worker
    secret: [u8; 32],
    /// why no task is audited (nothing untrusted on the bus), when so
    off: Option<String>,
    report: crate::pipeline::executor::AuditSummary,
}

/// Worker name of the messages the audit sends to the running phase.
const AUDIT: &str = "(audit)";

/// Which tasks of a phase the audit re-executes: each with probability `share`, drawn from the
/// coordinator's `secret`, the revision and the task, and at least one. Nothing a worker
/// receives determines it (the run's seed does not), so a worker cannot tell which of its
/// tasks will be done again; the outputs do not depend on it.
fn audit_draw(share: f64, secret: &[u8; 32], revision: u32, tasks: usize) -> Vec<bool> {
    use sha2::{Digest as _, Sha256};
    if share <= 0.0 || tasks == 0 {
        return vec![false; tasks];
    }
    let h = |t: usize| {
        let mut d = Sha256::new();
        d.update(b"ddabs audit draw");
        d.update(secret);
        d.update(revision.to_le_bytes());
        d.update((t as u64).to_le_bytes());
        let b: [u8; 32] = d.finalize().into();
        u64::from_le_bytes(b[..8].try_into().expect("8 bytes"))
    };
    let mut a: Vec<bool> = (0..tasks)
        .map(|t| ddabs_common::rng::unit(h(t)) < share)
        .collect();
    if !a.contains(&true) {
        let t = (0..tasks).min_by_key(|&t| h(t)).expect("tasks > 0");
        a[t] = true;
    }
    a
}

impl State {
    /// Logs `msg` about `sender`, at most once per sender and kind per minute.
    fn warn(&mut self, kind: &str, sender: &str, msg: impl FnOnce() -> String) {
        self.log.warn(&format!("{kind}/{sender}"), msg);
    }
}

impl State {
    /// Journals `res`, the accepted result of task `t` of the running phase (an undo takes back
    /// the task's result); an error when the journal cannot be written.
    fn journal(
        &mut self,
        t: usize,
        res: &TaskResult,
        encoded: Option<&[u8]>,
    ) -> Result<(), String> {
        let (Some(j), Some(p)) = (self.journal.as_mut(), self.phase.as_ref()) else {
            return Ok(());
        };
        let Some(key) = p.keys.get(t) else {
            return Ok(());
        };
        let kind = p.tasks.get(t);
        let entry = match (&res.body, res.worker.as_str()) {
            (ResultBody::Failed { .. }, _) | (_, AUDIT) => return Ok(()),
            (_, UNDO) => EntryRef::Undo { key },
            (body, worker) => EntryRef::Result {
                key,
                revision: p.revision,
                kind: &kind,
                worker,
                simulations: res.simulations,
                body,
            },
        };
        // durable before its worker hears `Accepted`: see the result queryable
        j.write_with(entry, encoded).map_err(|e| format!("{e:#}"))
    }

    /// `res` journaled, or, when the journal cannot be written, a failure that stops the run.
    fn journaled(&mut self, t: usize, res: TaskResult) -> TaskResult {
        self.journaled_encoded(t, res, None)
    }

    /// [`State::journaled`], with the body already encoded (`encoded`: as in
    /// [`journal::Journal::write_with`]).
    fn journaled_encoded(
        &mut self,
        t: usize,
        res: TaskResult,
        encoded: Option<&[u8]>,
    ) -> TaskResult {
        match self.journal(t, &res, encoded) {
            Ok(()) => res,
            Err(message) => {
                tracing::error!("{message}");
                TaskResult {
                    worker: AUDIT.to_string(),
                    body: ResultBody::Failed {
                        message: format!(
                            "{message}; the run stops (no accepted result may be lost)"
                        ),
                        fatal: true,
                    },
                    ..res
                }
            }
        }
    }

    /// Marks the tasks of the new phase whose results an earlier coordinator of this run
    /// journaled as done, and returns them.
    fn take_resumed(&mut self) -> Vec<(usize, Journaled)> {
        let Some(p) = self.phase.as_mut() else {
            return Vec::new();
        };
        let mut out = Vec::new();
        for t in 0..p.keys.len() {
            let Some(j) = self.resume.get(&p.keys[t]) else {
                continue;
            };
            let ok = j.revision == p.revision
                && j.kind == *p.tasks.get(t)
                && fits(&p.tasks.get(t), &j.body, p.batch_width)
                && self.resume_filter.as_ref().is_none_or(|f| f.allows(j));
            if !ok {
                continue;
            }
            let j = self.resume.remove(&p.keys[t]).expect("present");
            p.done[t] = true;
            self.resumed.tasks += 1;
            self.resumed.simulations_saved += j.simulations;
            out.push((t, j));
        }
        p.pending.retain(|t| !p.done[*t]);
        out
    }
}

impl State {
    /// First results of audited tasks whose replica no live worker but the first one could do:
    /// they are taken as they are (and counted as skipped audits).
    fn release_unauditable(&mut self) -> Vec<(usize, TaskResult)> {
        let Some(p) = self.phase.as_mut() else {
            return Vec::new();
        };
        let others = |not: &[&str], proven: bool| {
            another_alive(&self.alive, &self.ids, &self.banned_workers, not, proven)
        };
        // a replica nobody but the first worker's identity could do, or whose lease has been
        // held too long (a worker that takes replicas and never answers must not stall the
        // run), or that only identities which never answered could do once nothing else is
        // left to do
        let after = p.backup_after();
        let now = Instant::now();
        let fresh_work = p
            .pending
            .iter()
            .any(|t| !p.done[*t] && !p.first.contains_key(t) && !p.disputed.contains_key(t));
        let stuck: Vec<usize> = p
            .first
            .iter()
            .filter(|(t, f)| {
                p.overdue(**t, now, after * 2) == Some(true)
                    || !others(&[&f.worker], false)
                    || (!fresh_work && !others(&[&f.worker], true))
            })
            .map(|(t, _)| *t)
            .collect();
        let mut out = Vec::new();
        // a dispute no third worker can decide (none left, or it did not answer in time) stops
        // the run
        let undecided: Vec<usize> = p
            .disputed
            .iter()
            .filter(|(t, (a, b))| match p.overdue(**t, now, after * 2) {
                Some(late) => late,
                None => !others(&[&a.worker, &b.worker], false),
            })
            .map(|(t, _)| *t)
            .collect();
        for t in undecided {
            if let Some((a, b)) = p.disputed.remove(&t) {
                let message = format!(
                    "audit: task {t} gave different results on worker {} (simulators {}) and worker {} (simulators {}), \
                     and no third worker decided in time; the run stops",
                    a.worker,
                    a.sims.join(", "),
                    b.worker,
                    b.sims.join(", ")
                );
                tracing::error!("{message}");
                out.push((
                    t,
                    TaskResult {
                        worker: AUDIT.to_string(),
                        body: ResultBody::Failed {
                            message,
                            fatal: true,
                        },
                        ..b
                    },
                ));
            }
        }
        for t in stuck {
            if let Some(f) = p.first.remove(&t) {
                p.done[t] = true;
                p.end_leases(&mut self.ended, |l| l.task == t);
                self.audit.report.skipped += 1;
                *self.workers.entry(f.worker.clone()).or_default() += 1;
                p.by[t] = Some((f.worker.clone(), f.sims.clone()));
                out.push((t, f));
            }
        }
        out.into_iter()
            .map(|(t, r)| (t, self.journaled(t, r)))
            .collect()
    }
}

/// The identity a work or result query came under: its key's last chunk
/// (`ddabs/<run>/work/<identity>`; Zenoh delivers only keys the queryable's `*` matches).
fn identity_of(key: &str) -> &str {
    key.rsplit('/').next().unwrap_or("")
}

/// A fresh lease token.
fn token() -> Token {
    let mut t = [0u8; 16];
    getrandom::fill(&mut t).expect("the operating system's random source");
    t
}

/// A coordinator's presence on the bus for one run.
pub struct BusCoordinator {
    /// The run id.
    pub run: String,
    session: zenoh::Session,
    state: Arc<Mutex<State>>,
    results: mpsc::UnboundedReceiver<(usize, TaskResult)>,
    tx: mpsc::UnboundedSender<(usize, TaskResult)>,
    lease: Duration,
    _token: zenoh::liveliness::LivelinessToken,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    /// Give up when no worker is connected for this long (`--connect-timeout`).
    pub connect_timeout: Option<Duration>,
    /// Where workers connect, for messages.
    pub endpoint: String,
}

/// A queryable's queries.
type Queries = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;
/// A liveliness subscriber's samples.
type Samples =
    zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// Keeps the set of live simulators (a dispute needs a third one when two disagree).
async fn watch_sims(st: Arc<Mutex<State>>, sims: Samples) {
    // simulators alive (a dispute needs a third one when two simulators disagree)
    let prefix = format!("{}/live/sim", keys::ROOT);
    while let Ok(s) = sims.recv_async().await {
        let ch = bus::key_chunks(s.key_expr().as_str(), &prefix);
        let Some(id) = ch.get(1).map(|s| s.to_string()) else {
            continue;
        };
        let mut g = lock(&st);
        if s.kind() == zenoh::sample::SampleKind::Put {
            if g.live_sims.len() < 4096 {
                g.live_sims.insert(id);
            }
        } else {
            g.live_sims.remove(&id);
        }
    }
}

/// Answers work requests: a lease of a task to the identity that asks, or "wait".
async fn serve_work(st: Arc<Mutex<State>>, work: Queries, lease: Duration) {
    while let Ok(q) = work.recv_async().await {
        let bytes = q
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let identity = identity_of(q.key_expr().as_str());
        let reply = match protocol::decode::<WorkRequest>(&bytes, "coordinator", "worker") {
            Ok(req) if keys::valid_chunk(&req.worker) => {
                hand_out_as(&st, identity, &req.worker, lease)
            }
            Ok(req) => {
                lock(&st).warn("work", identity, || {
                    format!(
                        "work request refused: worker id {:?} is not a key chunk",
                        req.worker
                    )
                });
                WorkReply::Wait(1000)
            }
            Err(e) => {
                lock(&st).warn("work", identity, || format!("work request refused: {e}"));
                WorkReply::Wait(1000)
            }
        };
        let _ = q
            .reply(q.key_expr().clone(), protocol::encode(&reply))
            .await;
    }
}

/// Takes results: decoded, accepted and made durable several at a time (one result's
/// `fdatasync` does not hold up the next one's decoding, and results written together share a
/// sync), at most [`RESULT_HANDLERS`] at once; `Accepted` only once the journal is on disk.
async fn serve_results(
    st: Arc<Mutex<State>>,
    result: Queries,
    tx: mpsc::UnboundedSender<(usize, TaskResult)>,
) {
    // results are decoded, accepted and made durable several at a time (one result's
    // `fdatasync` does not hold up the next one's decoding, and results written together
    // share a sync), at most RESULT_HANDLERS at once
    let handlers = std::sync::Arc::new(tokio::sync::Semaphore::new(RESULT_HANDLERS));
    while let Ok(q) = result.recv_async().await {
        let Ok(permit) = handlers.clone().acquire_owned().await else {
            break;
        };
        let (st, tx) = (st.clone(), tx.clone());
        tokio::spawn(async move {
            let _permit = permit;
            let decoded = {
                let (st, tx) = (st.clone(), tx.clone());
                let q = q.clone();
                tokio::task::spawn_blocking(move || {
                    let bytes = q.payload().map(|p| p.to_bytes()).unwrap_or_default();
                    let identity = identity_of(q.key_expr().as_str());
                    match protocol::decode::<TaskResult>(&bytes, "coordinator", "worker") {
                        Ok(res) => {
                            let body = bytes.get(res.body_offset()..);
                            accept_encoded(&st, identity, res, body, &tx)
                        }
                        Err(e) => {
                            lock(&st).warn("result", identity, || format!("result refused: {e}"));
                            ResultAck::Rejected(e.to_string())
                        }
                    }
                })
                .await
            };
            let Ok(mut ack) = decoded else {
                return;
            };
            // what `accept` journaled is on disk before the worker hears `Accepted`
            // (outside the lock: concurrent results share one fdatasync)
            let syncer = lock(&st)
                .journal
                .as_ref()
                .map(|j| (j.syncer(), j.path().display().to_string()));
            if let (ResultAck::Accepted, Some((syncer, path))) = (&ack, syncer) {
                let synced = match syncer {
                    Ok(f) => tokio::task::spawn_blocking(move || f.sync_data())
                        .await
                        .map_err(|e| e.to_string())
                        .and_then(|r| r.map_err(|e| e.to_string())),
                    Err(e) => Err(format!("{e:#}")),
                };
                if let Err(e) = synced {
                    let message = format!("writing the journal {path}: {e}; the run stops (no accepted result may be lost)");
                    tracing::error!("{message}");
                    let _ = tx.send((
                        0,
                        TaskResult {
                            task: 0,
                            lease: [0; 16],
                            revision: 0,
                            worker: AUDIT.to_string(),
                            simulations: 0,
                            sims: Vec::new(),
                            body: ResultBody::Failed {
                                message: message.clone(),
                                fatal: true,
                            },
                        },
                    ));
                    ack = ResultAck::Rejected(message);
                }
            }
            let _ = q.reply(q.key_expr().clone(), protocol::encode(&ack)).await;
        });
    }
}

/// Answers parameter requests with the encoded revision asked for.
async fn serve_params(st: Arc<Mutex<State>>, params: Queries) {
    while let Ok(q) = params.recv_async().await {
        let bytes = q
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let rev = protocol::decode::<protocol::ParamsRequest>(&bytes, "coordinator", "worker")
            .ok()
            .map(|r| r.revision);
        let payload = rev.and_then(|r| lock(&st).params.get(&r).cloned());
        match payload {
            Some(p) => {
                let _ = q.reply(q.key_expr().clone(), p).await;
            }
            None => {
                let _ = q.reply_err(b"unknown parameter revision".to_vec()).await;
            }
        }
    }
}

/// Keeps the live workers and their threads; a worker lost gives its leased tasks back.
async fn watch_workers(st: Arc<Mutex<State>>, workers: Samples) {
    let prefix = format!("{}/live/worker", keys::ROOT);
    while let Ok(s) = workers.recv_async().await {
        let ch = bus::key_chunks(s.key_expr().as_str(), &prefix);
        let Some(id) = ch.first().map(|s| s.to_string()) else {
            continue;
        };
        let alive = s.kind() == zenoh::sample::SampleKind::Put;
        let mut g = lock(&st);
        g.alive.insert(id.clone(), alive);
        if let Some(t) = ch.get(2).and_then(|t| t.parse::<usize>().ok()) {
            g.threads.insert(id.clone(), t);
        }
        if alive {
            if let Some(v) = ch.get(1).and_then(|v| v.parse::<u32>().ok()) {
                if v != protocol::PROTOCOL_VERSION {
                    g.log.error(&format!("version/{id}"), || format!(
                            "worker {id} speaks protocol version {v}, this coordinator {}; upgrade the {}",
                            protocol::PROTOCOL_VERSION,
                            if v < protocol::PROTOCOL_VERSION { "worker" } else { "coordinator" }
                        ));
                }
            }
            tracing::debug!(worker = id, "worker joined");
        } else {
            let g = &mut *g;
            let mut lost = Vec::new();
            if let Some(p) = g.phase.as_mut() {
                lost = p.end_leases(&mut g.ended, |l| l.worker == id);
                for t in lost.iter().rev() {
                    p.pending.push_front(*t);
                }
            }
            if !lost.is_empty() {
                let n = lost.len();
                g.log.warn(&format!("lost/{id}"), || {
                    format!("worker {id} lost; its {n} tasks are issued again")
                });
            }
        }
    }
}

fn lock(s: &Mutex<State>) -> std::sync::MutexGuard<'_, State> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

impl BusCoordinator {
    /// Declares the run's queryables and token.
    pub async fn start(
        session: zenoh::Session,
        run: String,
        lease: Duration,
    ) -> Result<BusCoordinator> {
        if !keys::valid_chunk(&run) {
            bail!("bad run id {run:?}");
        }
        let state = Arc::new(Mutex::new(State::default()));
        let (tx, rx) = mpsc::unbounded_channel();
        let tx_keep = tx.clone();
        let zerr = |e: zenoh::Error| anyhow!("zenoh: {e}");
        let work = session
            .declare_queryable(keys::work(&run, "*"))
            .await
            .map_err(zerr)?;
        let result = session
            .declare_queryable(keys::result(&run, "*"))
            .await
            .map_err(zerr)?;
        let params = session
            .declare_queryable(keys::params(&run))
            .await
            .map_err(zerr)?;
        let workers = session
            .liveliness()
            .declare_subscriber(format!("{}/live/worker/**", keys::ROOT))
            .history(true)
            .await
            .map_err(zerr)?;
        let sims = session
            .liveliness()
            .declare_subscriber(format!("{}/live/sim/**", keys::ROOT))
            .history(true)
            .await
            .map_err(zerr)?;
        let tasks = vec![
            tokio::spawn(watch_sims(state.clone(), sims)),
            tokio::spawn(serve_work(state.clone(), work, lease)),
            tokio::spawn(serve_results(state.clone(), result, tx.clone())),
            tokio::spawn(serve_params(state.clone(), params)),
            tokio::spawn(watch_workers(state.clone(), workers)),
        ];
        let token = session
            .liveliness()
            .declare_token(keys::live_coordinator(&run))
            .await
            .map_err(|e| anyhow!("zenoh: {e}"))?;
        Ok(BusCoordinator {
            run,
            session,
            state,
            results: rx,
            tx: tx_keep,
            lease,
            _token: token,
            tasks,
            connect_timeout: None,
            endpoint: String::new(),
        })
    }

    /// Publishes a revision of the run parameters.
    pub fn set_params(&self, p: &RunParams) {
        lock(&self.state)
            .params
            .insert(p.revision, protocol::encode(p));
    }

    /// Sets the audit: `share` of each phase's tasks, drawn with the coordinator's `secret`
    /// (never sent to a worker), are done twice (`off`: the reason none is, e.g. nothing
    /// untrusted is on the bus).
    pub fn set_audit(&self, share: f64, secret: [u8; 32], off: Option<String>) {
        let mut g = lock(&self.state);
        g.audit.share = share;
        g.audit.secret = secret;
        g.audit.report.share = share;
        g.audit.report.note = match (&off, share > 0.0) {
            (Some(why), _) => format!("skipped: {why}"),
            (None, false) => "off (run.audit = 0)".to_string(),
            (None, true) => String::new(),
        };
        g.audit.off = off.or_else(|| (share <= 0.0).then(|| "run.audit = 0".to_string()));
    }

    /// What the audit did so far.
    pub fn audit_report(&self) -> crate::pipeline::executor::AuditSummary {
        let g = lock(&self.state);
        let mut r = g.audit.report.clone();
        if r.note.is_empty() {
            r.note = format!(
                "{} tasks done twice on different workers ({} also through different simulators), {} mismatches{}",
                r.tasks_audited,
                r.different_simulators,
                r.mismatches,
                if r.skipped > 0 {
                    format!(
                        ", {} audits skipped for want of a second worker or of its answer in time",
                        r.skipped
                    )
                } else {
                    String::new()
                }
            );
        }
        r
    }

    /// Journals every accepted result in `journal` from now on; `resume` holds the results an
    /// earlier coordinator of this run journaled, taken instead of issuing their tasks (those
    /// `filter` allows).
    pub fn set_journal(
        &self,
        journal: Journal,
        resume: HashMap<TaskKey, Journaled>,
        filter: Option<ResumeFilter>,
    ) {
        let mut g = lock(&self.state);
        g.resumed.journal = journal.path().display().to_string();
        g.journal = Some(journal);
        g.resume = resume;
        g.resume_filter = filter;
    }

    /// Marks the journal finished (the run's outputs are written).
    pub fn finish_journal(&self) -> Result<()> {
        match lock(&self.state).journal.as_mut() {
            Some(j) => j.append(&Entry::Finished),
            None => Ok(()),
        }
    }

    /// What resuming saved.
    pub fn resume_report(&self) -> crate::pipeline::executor::ResumeSummary {
        lock(&self.state).resumed.clone()
    }

    /// Workers alive now.
    pub fn workers_alive(&self) -> usize {
        lock(&self.state).alive.values().filter(|a| **a).count()
    }

    /// Tasks done per worker so far.
    pub fn worker_tasks(&self) -> BTreeMap<String, u64> {
        lock(&self.state).workers.clone()
    }

    /// Tasks whose accepted result came through each simulator so far.
    pub fn simulator_tasks(&self) -> BTreeMap<String, u64> {
        lock(&self.state).simulators.clone()
    }

    /// Runs one phase: every task is done by some worker; `sink` gets each accepted result once.
    /// `units(task)` counts what the progress bar shows (pairs, batches); a Lipschitz result
    /// carries `batch_width` maxima per batch.
    #[allow(clippy::too_many_arguments)]
    pub async fn run_phase(
        &mut self,
        what: &str,
        revision: u32,
        setup: &[u8; 32],
        batch_width: usize,
        tasks: Tasks,
        units: impl Fn(&TaskKind) -> u64,
        mut sink: impl FnMut(usize, ResultBody) -> Result<()>,
    ) -> Result<u64> {
        let total_tasks = tasks.len();
        let total_units: u64 = (0..total_tasks).map(|t| units(&tasks.get(t))).sum();
        {
            let mut g = lock(&self.state);
            let g = &mut *g;
            g.phase = Some(Phase {
                revision,
                batch_width,
                done: vec![false; tasks.len()],
                pending: (0..tasks.len()).collect(),
                leases: HashMap::new(),
                took: (Duration::ZERO, 0),
                audited: if g.audit.off.is_some() {
                    vec![false; tasks.len()]
                } else {
                    audit_draw(g.audit.share, &g.audit.secret, revision, tasks.len())
                },
                first: HashMap::new(),
                disputed: HashMap::new(),
                by: vec![None; tasks.len()],
                keys: (0..total_tasks)
                    .map(|t| journal::task_key(setup, &tasks.get(t)))
                    .collect(),
                tasks: tasks.clone(),
            });
        }
        let resumed = lock(&self.state).take_resumed();
        let pb = crate::progress::bar(
            total_units,
            what,
            match (total_tasks > 0).then(|| tasks.get(0)).as_deref() {
                Some(TaskKind::Lipschitz { .. }) => "batches",
                _ => "pairs",
            },
        );
        let started = Instant::now();
        let mut last_log = Instant::now();
        let mut done_tasks = 0usize;
        let mut done_units = 0u64;
        let mut simulations = 0u64;
        let mut tick = tokio::time::interval(Duration::from_millis(500));
        let mut waiting: Option<bus::Waiting> = None;
        if !resumed.is_empty() {
            let saved: u64 = resumed.iter().map(|(_, j)| j.simulations).sum();
            tracing::info!(
                phase = what,
                tasks = resumed.len(),
                of = total_tasks,
                simulations = saved,
                "resumed from the journal"
            );
        }
        for (idx, j) in resumed {
            done_tasks += 1;
            done_units += units(&tasks.get(idx));
            simulations += j.simulations;
            sink(idx, j.body)?;
        }
        if let Some(pb) = &pb {
            pb.set_position(done_units);
        }
        while done_tasks < total_tasks {
            tokio::select! {
                r = self.results.recv() => {
                    let Some((idx, res)) = r else { bail!("the result channel closed") };
                    if res.worker == UNDO {
                        // a result of a worker the audit set aside: its task is done again
                        done_tasks -= 1;
                        done_units -= units(&tasks.get(idx));
                        continue;
                    }
                    if let ResultBody::Failed { message, fatal } = &res.body {
                        if res.worker == AUDIT {
                            bail!("{message}");
                        }
                        if *fatal {
                            bail!("worker {} failed on task {}: {message}", res.worker, res.task);
                        }
                        // retryable: issue again
                        let mut g = lock(&self.state);
                        if let Some(p) = g.phase.as_mut() {
                            p.done[idx] = false;
                            p.pending.push_back(idx);
                        }
                        continue;
                    }
                    done_tasks += 1;
                    done_units += units(&tasks.get(idx));
                    simulations += res.simulations;
                    sink(idx, res.body)?;
                    if let Some(pb) = &pb { pb.set_position(done_units); }
                }
                _ = tick.tick() => {
                    lock(&self.state).log.flush();
                    for (t, res) in lock(&self.state).release_unauditable() {
                        let _ = self.tx.send((t, res));
                    }
                    let alive = self.workers_alive();
                    if let Some(pb) = &pb {
                        let sps = simulations as f64 / started.elapsed().as_secs_f64().max(1e-9);
                        pb.set_prefix(format!("{alive} workers, {sps:.3e} samples/s"));
                    } else if last_log.elapsed() > Duration::from_secs(5) {
                        last_log = Instant::now();
                        tracing::info!(phase = what, done = done_units, total = total_units, workers = alive, "progress");
                    }
                    if alive == 0 && started.elapsed() > Duration::from_secs(3) {
                        let w = waiting.get_or_insert_with(|| {
                            tracing::warn!("no worker is connected; waiting for `ddabs worker --connect {}`", self.endpoint);
                            bus::Waiting::new(self.connect_timeout)
                        });
                        w.tick(&format!("a worker (`ddabs worker --connect {}`)", self.endpoint))?;
                    }
                    if alive > 0 { waiting = None; }
                }
                _ = tokio::signal::ctrl_c() => {
                    if let Some(pb) = &pb { pb.abandon(); }
                    bail!(Interrupted(format!("{what}: {done_units} of {total_units} done")));
                }
            }
        }
        if let Some(pb) = pb {
            pb.finish_and_clear();
        }
        {
            // leases still out (backups of done tasks) end with the phase
            let mut g = lock(&self.state);
            let g = &mut *g;
            if let Some(p) = g.phase.take() {
                for t in p.leases.into_keys() {
                    g.ended.insert(t);
                }
                for (w, sims) in p.by.into_iter().flatten() {
                    g.contributed.insert(w);
                    g.contributed.extend(sims);
                }
            }
        }
        Ok(simulations)
    }

    /// The coordinator's Zenoh session (for what comes after the run: gathering recordings).
    pub fn session(&self) -> zenoh::Session {
        self.session.clone()
    }

    /// Tells workers the run is over and withdraws from the bus, after `grace` in which workers
    /// that are asking hear "done".
    pub async fn finish(self, grace: Duration) {
        lock(&self.state).finished = true;
        lock(&self.state).log.finish();
        // let workers that are asking right now hear "done"
        if !grace.is_zero() {
            tokio::time::sleep(grace).await;
        }
        for t in self.tasks {
            t.abort();
        }
        drop(self._token);
        let _ = self.session;
        let _ = self.lease;
    }
}

/// The run was interrupted (Ctrl-C).
#[derive(Debug)]
pub struct Interrupted(pub String);

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "interrupted ({})", self.0)
    }
}

impl std::error::Error for Interrupted {}

/// The most tasks a worker that declares `threads` threads may hold at once (a worker that
/// takes tasks and never answers cannot take them all).
fn max_leases(threads: usize) -> usize {
    (2 * threads).clamp(4, 256)
}

/// A worker with an unanswered lease that ran out holds at most this many tasks until it
/// answers again.
const STRUCK_SLOTS: usize = 1;

/// [`hand_out_as`] for a worker whose identity is its own id.
#[cfg(test)]
fn hand_out(st: &Mutex<State>, worker: &str, lease: Duration) -> WorkReply {
    hand_out_as(st, worker, worker, lease)
}

/// Hands a task to `worker`, which asked under `identity` (the work key's last chunk): the next
/// pending one, or, when none is pending, a backup lease on a task leased to another identity
/// (at once when every holder of the task is of an identity that has not answered yet, so that
/// workers that take tasks and never answer cost honest ones nothing; otherwise after twice the
/// mean task time and at least [`BACKUP_AFTER`], and then only to identities that have answered
/// while one is alive). Only workers with a liveliness token get tasks. Per identity: a *slow
/// start* (one task held until a result is accepted, then one more per accepted result, up to
/// each id's share), and at most [`STRUCK_SLOTS`] while a lease of it ran out unanswered.
fn hand_out_as(st: &Mutex<State>, identity: &str, worker: &str, lease: Duration) -> WorkReply {
    let mut guard = lock(st);
    let g = &mut *guard;
    if g.finished {
        return WorkReply::Done;
    }
    if g.banned_workers.contains(worker) || g.banned_workers.contains(identity) {
        return WorkReply::Done;
    }
    if g.alive.get(worker) != Some(&true) {
        // no liveliness token (yet): the subscriber may not have seen it; ask again soon
        return WorkReply::Wait(200);
    }
    match g.ids.of.get(worker) {
        Some(known) if known != identity => {
            let known = known.clone();
            g.warn("identity", identity, || {
                format!(
                    "worker id {worker} asked under identity {identity}, but it asked under {known} before; it gets no task under {identity}"
                )
            });
            return WorkReply::Wait(1000);
        }
        Some(_) => {}
        None if g.ids.of.len() >= Identities::MAX => return WorkReply::Wait(1000),
        None => {
            g.ids.of.insert(worker.to_string(), identity.to_string());
        }
    }
    if g.phase.is_none() {
        return WorkReply::Wait(50);
    }
    let now = Instant::now();
    end_lapsed(g, now);
    let p = g.phase.as_mut().expect("checked above");
    let held = p.leases.values().filter(|l| l.worker == worker).count();
    let held_identity = p.leases.values().filter(|l| l.identity == identity).count();
    let answered = g.ids.answered.get(identity).copied().unwrap_or(0);
    if g.strikes.get(identity).is_some_and(|s| *s > 0) && held_identity >= STRUCK_SLOTS {
        return WorkReply::Wait(500);
    }
    // slow start: one task until the identity has answered, then one more per answer
    if held_identity as u64 > answered {
        return WorkReply::Wait(200);
    }
    if held >= max_leases(g.threads.get(worker).copied().unwrap_or(1)) {
        return WorkReply::Wait(200);
    }
    let next = next_pending(p, &g.ids, identity).or_else(|| {
        let proven_alive = g
            .alive
            .iter()
            .any(|(w, a)| *a && g.ids.proven(w) && !g.banned_workers.contains(w));
        backup(p, &g.ids, identity, answered > 0, proven_alive, now)
    });
    let Some(t) = next else {
        return WorkReply::Wait(100);
    };
    let tok = token();
    // a replica names the simulators of its first execution to avoid (which tells a worker it
    // is a replica; that gains a liar nothing: docs/security.md, "What the audit catches")
    let avoid_sims = match (p.first.get(&t), p.disputed.get(&t)) {
        (Some(f), _) => f.sims.clone(),
        (None, Some((a, b))) => a.sims.iter().chain(&b.sims).cloned().collect(),
        (None, None) => Vec::new(),
    };
    p.leases.insert(
        tok,
        Lease {
            task: t,
            worker: worker.to_string(),
            identity: identity.to_string(),
            issued: now,
            deadline: now + lease,
        },
    );
    WorkReply::Task(Task {
        id: t as u64,
        revision: p.revision,
        lease_ms: lease.as_millis() as u64,
        lease: tok,
        avoid_sims,
        banned_sims: g.banned_sims.iter().cloned().collect(),
        kind: p.tasks.get(t).into_owned(),
    })
}

/// Ends the leases that ran out: their tasks go back to the queue, their holders' identities
/// are struck (at most [`STRUCK_SLOTS`] until they answer).
fn end_lapsed(g: &mut State, now: Instant) {
    let Some(p) = g.phase.as_mut() else { return };
    let expired: Vec<(usize, String, String)> = p
        .leases
        .values()
        .filter(|l| l.deadline < now)
        .map(|l| (l.task, l.worker.clone(), l.identity.clone()))
        .collect();
    if expired.is_empty() {
        return;
    }
    let again = p.end_leases(&mut g.ended, |l| l.deadline < now);
    p.pending.extend(again);
    for (task, w, id) in expired {
        *g.strikes.entry(id.clone()).or_default() += 1;
        g.log.warn(&format!("expired/{id}"), || {
            format!(
                "lease of task {task} ran out unanswered by worker {w}; the task is issued again and identity {id} \
                 gets at most {STRUCK_SLOTS} task until it answers"
            )
        });
    }
}

/// Whether a first or disputed execution of `t` is `identity`'s (its replica or referee must
/// be another identity's).
fn did_it(p: &Phase, ids: &Identities, identity: &str, t: usize) -> bool {
    let mine = |w: &str| ids.of(w) == identity;
    p.first.get(&t).is_some_and(|f| mine(&f.worker))
        || p.disputed
            .get(&t)
            .is_some_and(|(a, b)| mine(&a.worker) || mine(&b.worker))
}

/// The next pending task `identity` may do (an audit replica goes to another identity than the
/// first execution's, a referee to a third one), taken off the queue.
fn next_pending(p: &mut Phase, ids: &Identities, identity: &str) -> Option<usize> {
    let mut next = None;
    let mut not_for_this_one = Vec::new();
    while let Some(t) = p.pending.pop_front() {
        if p.done[t] {
            continue;
        }
        if did_it(p, ids, identity, t) {
            not_for_this_one.push(t);
            continue;
        }
        next = Some(t);
        break;
    }
    for t in not_for_this_one.into_iter().rev() {
        p.pending.push_front(t);
    }
    next
}

/// A task to back up for `identity` when nothing is pending (see [`hand_out_as`]): at once one
/// held only by identities that never answered, when `proven` (this identity has answered);
/// otherwise the one leased longest ago, held for more than the backup time by another identity
/// with fewer than two leases — for identities that never answered only while no `proven_alive`.
fn backup(
    p: &Phase,
    ids: &Identities,
    identity: &str,
    proven: bool,
    proven_alive: bool,
    now: Instant,
) -> Option<usize> {
    let after = p.backup_after();
    let unproven = |task: usize| {
        p.leases
            .values()
            .filter(|o| o.task == task)
            .all(|o| !ids.answered.contains_key(&o.identity))
    };
    p.leases
        .values()
        .filter(|l| {
            !p.done[l.task]
                && !did_it(p, ids, identity, l.task)
                && p.leases
                    .values()
                    .all(|o| o.task != l.task || o.identity != identity)
                && ((proven && unproven(l.task))
                    || (p.leases_of(l.task) < 2
                        && (proven || !proven_alive)
                        && now.duration_since(l.issued) > after))
        })
        .min_by_key(|l| (l.issued, l.task))
        .map(|l| l.task)
}

/// The least time a task is leased before a backup lease may be issued for it.
pub const BACKUP_AFTER: Duration = Duration::from_secs(2);

/// Checks a result against its lease and task; `Accepted` ones go to the running phase.
#[cfg(test)]
fn accept(
    st: &Mutex<State>,
    res: TaskResult,
    tx: &mpsc::UnboundedSender<(usize, TaskResult)>,
) -> ResultAck {
    let identity = lock(st).ids.of(&res.worker).to_string();
    accept_encoded(st, &identity, res, None, tx)
}

/// [`accept`], with the body as the worker's message encoded it (its tail from
/// [`TaskResult::body_offset`]), journaled as it is instead of encoded again.
fn accept_encoded(
    st: &Mutex<State>,
    identity: &str,
    res: TaskResult,
    body: Option<&[u8]>,
    tx: &mpsc::UnboundedSender<(usize, TaskResult)>,
) -> ResultAck {
    let mut guard = lock(st);
    let g = &mut *guard;
    let ack = check_result(g, identity, &res);
    match &ack {
        Ok(()) => {}
        Err(ResultAck::Rejected(why)) => {
            let w = res.worker.clone();
            let why = why.clone();
            g.warn("rejected", &w, || {
                format!("result for task {} from {w} rejected: {why}", res.task)
            });
        }
        Err(_) => {}
    }
    if let Err(a) = ack {
        return a;
    }
    let p = g.phase.as_mut().expect("checked");
    let t = res.task as usize;
    let lease = p.leases.remove(&res.lease).expect("checked");
    g.ended.insert(res.lease);
    let failed = matches!(res.body, ResultBody::Failed { .. });
    if !failed {
        // the slow start: an identity holds one more task per accepted result
        *g.ids.answered.entry(lease.identity.clone()).or_default() += 1;
        g.strikes.remove(&lease.identity);
    }
    if !failed && p.audited.get(t).copied().unwrap_or(false) {
        if let Some(ack) = audit_result(g, t, res.clone(), lease.issued, tx) {
            return ack;
        }
        g.audit.report.skipped += 1;
    }
    let p = g.phase.as_mut().expect("checked");
    if !failed {
        p.done[t] = true;
        // a backup lease of the same task is over: its result will be ignored
        p.end_leases(&mut g.ended, |l| l.task == t);
        p.took.0 += lease.issued.elapsed();
        p.took.1 += 1;
        *g.workers.entry(res.worker.clone()).or_default() += 1;
        for s in &res.sims {
            *g.simulators.entry(s.clone()).or_default() += 1;
        }
        p.by[t] = Some((res.worker.clone(), res.sims.clone()));
    } else if p.leases_of(t) > 0 {
        // another worker holds the task too: let it finish (a fatal failure still stops the run)
        if !matches!(res.body, ResultBody::Failed { fatal: true, .. }) {
            return ResultAck::Accepted;
        }
    }
    // on disk before the worker hears `Accepted`
    let res = g.journaled_encoded(t, res, body);
    let _ = tx.send((t, res));
    ResultAck::Accepted
}

/// The audit's part in accepting `res` for audited task `t`: `None` when the task cannot be
/// audited (no other live worker) and `res` is to be taken as it is; otherwise the answer, with
/// the first result held, the two compared, a dispute sent to a third worker, or decided.
fn audit_result(
    g: &mut State,
    t: usize,
    res: TaskResult,
    issued: Instant,
    tx: &mpsc::UnboundedSender<(usize, TaskResult)>,
) -> Option<ResultAck> {
    let p = g.phase.as_mut().expect("a phase is running");
    if let Some((first, second)) = p.disputed.remove(&t) {
        decide(g, t, first, second, res, tx);
        return Some(ResultAck::Accepted);
    }
    let Some(first) = p.first.remove(&t) else {
        if !another_alive(&g.alive, &g.ids, &g.banned_workers, &[&res.worker], false) {
            return None;
        }
        // hold it: the task is done again by another worker, then compared
        p.end_leases(&mut g.ended, |l| l.task == t);
        p.first.insert(t, res);
        p.pending.push_front(t);
        return Some(ResultAck::Accepted);
    };
    g.audit.report.tasks_audited += 1;
    if first.sims.iter().all(|s| !res.sims.contains(s)) {
        g.audit.report.different_simulators += 1;
    }
    if protocol::encode(&first.body) != protocol::encode(&res.body) {
        g.audit.report.mismatches += 1;
        // a third worker, and a third simulator where the two used different ones, decides
        let third_worker = another_alive(
            &g.alive,
            &g.ids,
            &g.banned_workers,
            &[&first.worker, &res.worker],
            false,
        );
        let sims_differ = first.sims != res.sims;
        let third_sim = !sims_differ
            || g.live_sims.iter().any(|s| {
                !first.sims.contains(s) && !res.sims.contains(s) && !g.banned_sims.contains(s)
            })
            || first
                .sims
                .iter()
                .chain(&res.sims)
                .any(|s| s.starts_with("in-process:"));
        let message = format!(
            "audit: task {t} gave different results on worker {} (simulators {}) and worker {} (simulators {})",
            first.worker,
            first.sims.join(", "),
            res.worker,
            res.sims.join(", ")
        );
        if third_worker && third_sim {
            tracing::warn!("{message}; a third worker decides");
            p.end_leases(&mut g.ended, |l| l.task == t);
            p.disputed.insert(t, (first, res));
            p.pending.push_front(t);
            return Some(ResultAck::Accepted);
        }
        stop(
            tx,
            t,
            res,
            format!(
                "{message}; one of them (or its simulator) is wrong, and with no third worker{} to decide the run \
                 stops; set the odd one aside and run again",
                if third_worker { " and simulator" } else { "" }
            ),
        );
        return Some(ResultAck::Accepted);
    }
    // agreed: the first result stands (the same bytes)
    p.done[t] = true;
    p.end_leases(&mut g.ended, |l| l.task == t);
    p.took.0 += issued.elapsed();
    p.took.1 += 1;
    p.by[t] = Some((first.worker.clone(), first.sims.clone()));
    for w in [&first.worker, &res.worker] {
        *g.workers.entry(w.clone()).or_default() += 1;
    }
    for s in &first.sims {
        *g.simulators.entry(s.clone()).or_default() += 1;
    }
    let first = g.journaled(t, first);
    let _ = tx.send((t, first));
    Some(ResultAck::Accepted)
}

/// Stops the run with `message` (the audit never resolves a dispute silently).
fn stop(
    tx: &mpsc::UnboundedSender<(usize, TaskResult)>,
    t: usize,
    res: TaskResult,
    message: String,
) {
    tracing::error!("{message}");
    let _ = tx.send((
        t,
        TaskResult {
            worker: AUDIT.to_string(),
            body: ResultBody::Failed {
                message,
                fatal: true,
            },
            ..res
        },
    ));
}

/// A third execution `third` decides a dispute between `first` and `second`: the result two of
/// them share stands; the odd one's worker, and its simulators the majority did not use, are set
/// aside for the run, and every task of this phase they did is done again (a task of an earlier
/// phase, whose results are already used, stops the run instead). Three different results stop
/// the run.
fn decide(
    g: &mut State,
    t: usize,
    first: TaskResult,
    second: TaskResult,
    third: TaskResult,
    tx: &mpsc::UnboundedSender<(usize, TaskResult)>,
) {
    let same =
        |a: &TaskResult, b: &TaskResult| protocol::encode(&a.body) == protocol::encode(&b.body);
    let (majority, odd) = if same(&third, &first) {
        (first, second)
    } else if same(&third, &second) {
        (second, first)
    } else {
        let m = format!(
            "audit: task {t} gave three different results, on workers {}, {} and {} (simulators {}; {}; {}); \
             the run stops",
            first.worker,
            second.worker,
            third.worker,
            first.sims.join(", "),
            second.sims.join(", "),
            third.sims.join(", ")
        );
        stop(tx, t, third, m);
        return;
    };
    let bad_sims: Vec<String> = odd
        .sims
        .iter()
        .filter(|s| !majority.sims.contains(s) && !third.sims.contains(s))
        .cloned()
        .collect();
    let suspects: Vec<&String> = std::iter::once(&odd.worker).chain(&bad_sims).collect();
    if let Some(s) = suspects.iter().find(|s| g.contributed.contains(**s)) {
        let m = format!(
            "audit: task {t}: worker {} (simulators {}) was outvoted by {} and {}; {s} also did tasks of an \
             earlier phase, whose results are already used, so the run stops; run again without it",
            odd.worker,
            odd.sims.join(", "),
            majority.worker,
            third.worker
        );
        stop(tx, t, third, m);
        return;
    }
    tracing::warn!(
        "audit: task {t}: worker {} (simulators {}) was outvoted by {} and {}; it is set aside for this run and \
         every task it did is done again",
        odd.worker,
        odd.sims.join(", "),
        majority.worker,
        third.worker
    );
    for name in std::iter::once(&odd.worker).chain(&bad_sims) {
        if !g.audit.report.set_aside.contains(name) {
            g.audit.report.set_aside.push(name.clone());
        }
    }
    // every id of the odd one's identity
    g.banned_workers.insert(odd.worker.clone());
    g.banned_workers.insert(g.ids.of(&odd.worker).to_string());
    g.banned_sims.extend(bad_sims.iter().cloned());
    let p = g.phase.as_mut().expect("a phase is running");
    // the odd one's leases end; what it did is done again
    let odd_identity = g.ids.of(&odd.worker).to_string();
    let again = p.end_leases(&mut g.ended, |l| l.identity == odd_identity);
    p.pending.extend(again);
    let ids = &g.ids;
    p.first.retain(|task, f| {
        let drop = ids.of(&f.worker) == odd_identity || f.sims.iter().any(|s| bad_sims.contains(s));
        if drop && !p.pending.contains(task) {
            p.pending.push_back(*task);
        }
        !drop
    });
    let redo: Vec<usize> = (0..p.by.len())
        .filter(|&k| {
            p.by[k].as_ref().is_some_and(|(w, sims)| {
                ids.of(w) == odd_identity || sims.iter().any(|s| bad_sims.contains(s))
            })
        })
        .collect();
    for k in &redo {
        p.done[*k] = false;
        p.by[*k] = None;
        p.pending.push_back(*k);
    }
    for k in redo {
        let undo = g.journaled(
            k,
            TaskResult {
                worker: UNDO.to_string(),
                ..majority.clone()
            },
        );
        let _ = tx.send((k, undo));
    }
    let p = g.phase.as_mut().expect("a phase is running");
    p.done[t] = true;
    p.end_leases(&mut g.ended, |l| l.task == t);
    p.by[t] = Some((majority.worker.clone(), majority.sims.clone()));
    for w in [&majority.worker, &third.worker] {
        *g.workers.entry(w.clone()).or_default() += 1;
    }
    for s in &majority.sims {
        *g.simulators.entry(s.clone()).or_default() += 1;
    }
    let majority = g.journaled(t, majority);
    let _ = tx.send((t, majority));
}

/// Worker name of the message that takes back a result of a worker set aside (its task is done
/// again).
const UNDO: &str = "(undo)";

/// `Ok` when `res` comes with the token of a live lease of its task, from the lease's holder,
/// and fits the task; otherwise the answer to send.
fn check_result(g: &State, identity: &str, res: &TaskResult) -> Result<(), ResultAck> {
    if g.banned_workers.contains(&res.worker) || g.banned_workers.contains(identity) {
        return Err(ResultAck::Rejected(
            "this worker was set aside by the audit for this run".into(),
        ));
    }
    let t = res.task as usize;
    let Some(lease) = g.phase.as_ref().and_then(|p| p.leases.get(&res.lease)) else {
        return Err(if g.ended.0.contains(&res.lease) {
            ResultAck::Ignored("the lease ended (ran out, or the task was done)".into())
        } else {
            ResultAck::Rejected("no live lease has this token".into())
        });
    };
    let p = g.phase.as_ref().expect("a lease lives in a phase");
    if lease.task != t || lease.worker != res.worker || lease.identity != identity {
        return Err(ResultAck::Rejected(format!(
            "the lease is not for task {t} of worker {} under identity {identity}",
            res.worker
        )));
    }
    if res.revision != p.revision {
        return Err(ResultAck::Rejected(format!(
            "revision {} is not the task's {}",
            res.revision, p.revision
        )));
    }
    if p.done[t] {
        return Err(ResultAck::Ignored("duplicate or late".into()));
    }
    // the result must fit its task
    if !matches!(res.body, ResultBody::Failed { .. })
        && !fits(&p.tasks.get(t), &res.body, p.batch_width)
    {
        return Err(ResultAck::Rejected(format!(
            "the result does not fit task {t}"
        )));
    }
    Ok(())
}

/// Whether `body` is a result of `task` (its pairs in order, or `batch_width` maxima per batch).
fn fits(task: &TaskKind, body: &ResultBody, batch_width: usize) -> bool {
    match (task, body) {
        (TaskKind::Bounds { pairs }, ResultBody::Bounds(rs)) => {
            rs.len() == pairs.len()
                && rs
                    .iter()
                    .zip(pairs)
                    .all(|(r, &(c, u))| r.cell == c && r.input == u)
        }
        (TaskKind::Lipschitz { from, to, .. }, ResultBody::Lipschitz(m)) => {
            m.len() == (*to - *from) as usize * batch_width
        }
        _ => false,
    }
}

/// Pairs per bounds task: `task_pairs` at 2000 samples per pair and more for cheaper pairs
/// (about `task_pairs × 2000` simulations per task), between `task_pairs` and
/// [`MAX_TASK_PAIRS`].
pub fn task_size(task_pairs: usize, samples: u64) -> usize {
    let sims = task_pairs.max(1) as u64 * 2000;
    ((sims / (samples + 1)) as usize).clamp(task_pairs.max(1), MAX_TASK_PAIRS)
}

/// The most pairs a bounds task takes: a result of that many pairs is a few megabytes
/// (about 140 bytes per pair for three states), well inside [`protocol::MAX_MESSAGE`].
pub const MAX_TASK_PAIRS: usize = 32_768;

/// Results handled at once by the coordinator's result queryable.
const RESULT_HANDLERS: usize = 8;

/// The executor that hands the work to workers on the bus.
pub struct BusExecutor<'a> {
    /// The coordinator's presence on the bus.
    pub coord: BusCoordinator,
    /// The runtime the bus lives on.
    pub rt: &'a tokio::runtime::Runtime,
    /// Pairs per task for the scenario's thousands of samples per pair; with fewer samples per
    /// pair a task takes more pairs (about `task_pairs × 2000` simulations per task, at most
    /// [`MAX_TASK_PAIRS`]), so that the bus round trips do not dominate cheap pairs.
    pub task_pairs: usize,
    /// Lipschitz batches per task.
    pub task_batches: u32,
    /// What workers record, and where.
    pub record: Option<ddabs_common::protocol::RecordSpec>,
    /// The run's model (the simulators workers ask).
    pub model: String,
    /// The τ every simulator must serve.
    pub tau: f64,
    /// `[system] options`, canonical form.
    pub options: String,
    /// The run's estimation spec, part of every parameter revision (learnt from the estimation
    /// stage).
    pub spec: Option<LipschitzSpec>,
    /// The plain-TCP endpoints off loopback the coordinator uses (`--insecure-tcp`).
    pub plaintext: Vec<String>,
}

impl BusExecutor<'_> {
    /// Publishes a parameter revision; returns its setup digest (the journal's task keys).
    fn publish(&self, revision: u32, sampling: &SamplingParams) -> [u8; 32] {
        let p = RunParams {
            run: self.coord.run.clone(),
            revision,
            model: self.model.clone(),
            sampling: sampling.clone(),
            lipschitz: self.spec.clone().unwrap_or_else(|| LipschitzSpec {
                lo: Vec::new(),
                hi: Vec::new(),
                batches: 0,
                pairs_per_batch: 0,
                delta: 0.0,
                coordinate: false,
            }),
            // workers are told a folder name, never a path: their files go under their own
            // recording folder (embedded workers write to this run's folder directly)
            record: self.record.as_ref().map(|r| protocol::RecordSpec {
                dir: self.coord.run.clone(),
                ..r.clone()
            }),
            tau: self.tau,
            options: self.options.clone(),
        };
        self.coord.set_params(&p);
        journal::setup_digest(&p)
    }
}

impl Executor for BusExecutor<'_> {
    fn lipschitz(&mut self, est: &Estimation) -> Result<Vec<Vec<f64>>> {
        self.spec = Some(est.spec.clone());
        let jobs = &est.jobs;
        let (Some(j0), Some(sampling)) = (jobs.first(), &est.params) else {
            return Ok(Vec::new());
        };
        let setup = self.publish(protocol::revision::ESTIMATION, sampling);
        let mut tasks = Vec::new();
        for (u, j) in jobs.iter().enumerate() {
            let mut b = 0u32;
            while (b as usize) < j.batches {
                let e = (b + self.task_batches).min(j.batches as u32);
                tasks.push(TaskKind::Lipschitz {
                    input: u as u32,
                    from: b,
                    to: e,
                });
                b = e;
            }
        }
        let width = j0.width();
        let mut out: Vec<Vec<f64>> = jobs
            .iter()
            .map(|j| vec![f64::NAN; j.batches * width])
            .collect();
        let t2 = tasks.clone();
        let units = |t: &TaskKind| match t {
            TaskKind::Lipschitz { from, to, .. } => (*to - *from) as u64,
            TaskKind::Bounds { pairs } => pairs.len() as u64,
        };
        let coord = &mut self.coord;
        self.rt.block_on(coord.run_phase(
            "lipschitz",
            0,
            &setup,
            width,
            tasks.into(),
            units,
            |i, body| {
                let (TaskKind::Lipschitz { input, from, .. }, ResultBody::Lipschitz(m)) =
                    (&t2[i], body)
                else {
                    bail!("task {i}: a result of the wrong kind");
                };
                for (k, v) in m.into_iter().enumerate() {
                    out[*input as usize][*from as usize * width + k] = v;
                }
                Ok(())
            },
        ))?;
        Ok(out)
    }

    fn bounds(
        &mut self,
        params: &SamplingParams,
        revision: u32,
        pairs: PairList<'_>,
        sink: &mut dyn FnMut(PairResult) -> Result<()>,
    ) -> Result<u64> {
        let setup = self.publish(revision, params);
        let per_task = task_size(self.task_pairs, params.samples);
        let tasks = match pairs {
            PairList::All { cells, inputs } => Tasks::Pairs {
                inputs,
                total: cells as u64 * inputs as u64,
                per: per_task.max(1) as u64,
            },
            PairList::Listed(l) => l
                .chunks(per_task.max(1))
                .map(|c| TaskKind::Bounds { pairs: c.to_vec() })
                .collect::<Vec<_>>()
                .into(),
        };
        let units = |t: &TaskKind| match t {
            TaskKind::Bounds { pairs } => pairs.len() as u64,
            TaskKind::Lipschitz { from, to, .. } => (*to - *from) as u64,
        };
        let coord = &mut self.coord;
        self.rt.block_on(coord.run_phase(
            "sampling",
            revision,
            &setup,
            1,
            tasks,
            units,
            |_, body| {
                let ResultBody::Bounds(rs) = body else {
                    bail!("a result of the wrong kind")
                };
                for r in rs {
                    sink(r)?;
                }
                Ok(())
            },
        ))
    }

    fn workers(&self) -> BTreeMap<String, u64> {
        self.coord.worker_tasks()
    }

    fn network(&self) -> crate::pipeline::executor::NetworkSummary {
        crate::pipeline::executor::NetworkSummary::over(self.plaintext.clone())
    }

    fn audit(&self) -> crate::pipeline::executor::AuditSummary {
        self.coord.audit_report()
    }

    fn simulators(&self) -> BTreeMap<String, u64> {
        self.coord.simulator_tasks()
    }

    fn resumed(&self) -> crate::pipeline::executor::ResumeSummary {
        self.coord.resume_report()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A phase of `tasks` tasks and live `workers` (id, threads), each of an identity that has
    /// answered (past its slow start: see the test of that).
    fn state(tasks: usize, workers: &[(&str, usize)]) -> Mutex<State> {
        let mut g = State::default();
        for (w, t) in workers {
            g.alive.insert(w.to_string(), true);
            g.threads.insert(w.to_string(), *t);
            g.ids.answered.insert(w.to_string(), 1000);
        }
        g.phase = Some(Phase {
            revision: 1,
            batch_width: 1,
            tasks: (0..tasks)
                .map(|i| TaskKind::Lipschitz {
                    input: 0,
                    from: i as u32,
                    to: i as u32 + 1,
                })
                .collect::<Vec<_>>()
                .into(),
            done: vec![false; tasks],
            pending: (0..tasks).collect(),
            audited: vec![false; tasks],
            by: vec![None; tasks],
            ..Phase::default()
        });
        Mutex::new(g)
    }

    fn task(r: WorkReply) -> Task {
        match r {
            WorkReply::Task(t) => t,
            other => panic!("no task: {other:?}"),
        }
    }

    fn result(t: &Task, worker: &str, body: ResultBody) -> TaskResult {
        TaskResult {
            task: t.id,
            lease: t.lease,
            revision: t.revision,
            worker: worker.into(),
            simulations: 1,
            sims: vec![format!("sim-of-{worker}")],
            body,
        }
    }

    const LEASE: Duration = Duration::from_secs(60);

    /// Tasks made from a range of pairs are the tasks of the listed pairs cut into the same
    /// chunks, the last one short.
    #[test]
    fn tasks_from_a_range_are_the_listed_pairs_in_chunks() {
        let (cells, inputs, per) = (37u32, 3u32, 10usize);
        let all: Vec<(u32, u32)> = (0..cells)
            .flat_map(|c| (0..inputs).map(move |u| (c, u)))
            .collect();
        let listed: Tasks = all
            .chunks(per)
            .map(|c| TaskKind::Bounds { pairs: c.to_vec() })
            .collect::<Vec<_>>()
            .into();
        let made = Tasks::Pairs {
            inputs,
            total: all.len() as u64,
            per: per as u64,
        };
        assert_eq!(made.len(), listed.len());
        assert_eq!(made.len(), 12);
        for t in 0..made.len() {
            assert_eq!(made.get(t), listed.get(t), "task {t}");
        }
        let TaskKind::Bounds { pairs } = made.get(11).into_owned() else {
            panic!("a bounds task")
        };
        assert_eq!(pairs, vec![(36, 2)], "111 pairs: the last task holds one");
    }

    #[test]
    fn accepted_results_are_journaled_and_a_new_coordinator_takes_them_and_only_them() {
        let dir = std::env::temp_dir().join(format!("ddabs-sched-journal-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let header = journal::Header {
            run: "r".into(),
            config: String::new(),
            seed: 1,
            record: "none".into(),
            software: "t".into(),
            audit_secret: [0; 32],
        };
        let setup = [7u8; 32];
        let st = state(4, &[("w1", 4)]);
        {
            let mut g = lock(&st);
            g.journal = Some(Journal::create(&dir, header).unwrap());
            let p = g.phase.as_mut().unwrap();
            p.keys = (0..p.tasks.len())
                .map(|t| journal::task_key(&setup, &p.tasks.get(t)))
                .collect();
        }
        let (tx, mut rx) = mpsc::unbounded_channel();
        // tasks 0 and 1 done; task 2 leased when the coordinator dies
        for _ in 0..2 {
            let t = task(hand_out(&st, "w1", LEASE));
            let r = result(&t, "w1", ResultBody::Lipschitz(vec![t.id as f64]));
            assert_eq!(accept(&st, r, &tx), ResultAck::Accepted);
        }
        let leased = task(hand_out(&st, "w1", LEASE));
        assert_eq!(rx.try_recv().unwrap().0, 0);
        drop(st);
        let c = Journal::read(&dir).unwrap();
        assert_eq!(c.results.len(), 2, "accepted results are on disk");
        // the new coordinator: the same phase again, with the journal's results
        let st = state(4, &[("w1", 4)]);
        let mut resume = c.results.clone();
        // a journaled result of a worker that wrote into the local recording, whose task the
        // recording does not hold complete, is not taken
        let filter = ResumeFilter {
            local_workers: ["w1".to_string()].into(),
            complete: [(
                1,
                TaskKind::Lipschitz {
                    input: 0,
                    from: 0,
                    to: 1,
                },
            )]
            .into(),
        };
        {
            let mut g = lock(&st);
            g.resume = std::mem::take(&mut resume);
            g.resume_filter = Some(filter);
            let p = g.phase.as_mut().unwrap();
            p.keys = (0..p.tasks.len())
                .map(|t| journal::task_key(&setup, &p.tasks.get(t)))
                .collect();
            let taken = g.take_resumed();
            assert_eq!(taken.len(), 1);
            assert_eq!(
                (taken[0].0, &taken[0].1.body),
                (0, &ResultBody::Lipschitz(vec![0.0]))
            );
            assert_eq!(g.resumed.tasks, 1);
            let p = g.phase.as_ref().unwrap();
            assert_eq!(p.done, vec![true, false, false, false]);
            assert_eq!(p.pending, VecDeque::from(vec![1, 2, 3]));
        }
        // the dead coordinator's lease is unknown here: its result is rejected
        let late = result(&leased, "w1", ResultBody::Lipschitz(vec![2.0]));
        let (tx2, _rx2) = mpsc::unbounded_channel();
        assert!(matches!(accept(&st, late, &tx2), ResultAck::Rejected(_)));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_result_needs_the_token_of_a_live_lease_from_its_holder() {
        let st = state(3, &[("a", 1), ("b", 1)]);
        let (tx, mut rx) = mpsc::unbounded_channel();
        let t = task(hand_out(&st, "a", LEASE));
        assert_ne!(t.lease, [0; 16]);
        let t2 = task(hand_out(&st, "a", LEASE));
        assert_ne!(t.lease, t2.lease, "every lease has its own token");
        // no token, a made-up token, another worker with the right token, another task's token
        let mut forged = result(&t, "a", ResultBody::Lipschitz(vec![1.0]));
        forged.lease = [0; 16];
        assert!(matches!(accept(&st, forged, &tx), ResultAck::Rejected(_)));
        let by_b = result(&t, "b", ResultBody::Lipschitz(vec![1.0]));
        assert!(matches!(accept(&st, by_b, &tx), ResultAck::Rejected(_)));
        let mut crossed = result(&t, "a", ResultBody::Lipschitz(vec![1.0]));
        crossed.task = t2.id;
        assert!(matches!(accept(&st, crossed, &tx), ResultAck::Rejected(_)));
        // a fatal failure from anyone but the holder changes nothing
        let fatal = result(
            &t,
            "b",
            ResultBody::Failed {
                message: "forged".into(),
                fatal: true,
            },
        );
        assert!(matches!(accept(&st, fatal, &tx), ResultAck::Rejected(_)));
        assert!(rx.try_recv().is_err(), "nothing reached the run");
        // the holder's result is accepted once; a repeat is ignored, not rejected
        let ok = result(&t, "a", ResultBody::Lipschitz(vec![1.0]));
        assert_eq!(accept(&st, ok.clone(), &tx), ResultAck::Accepted);
        assert_eq!(rx.try_recv().unwrap().0, t.id as usize);
        assert!(matches!(accept(&st, ok, &tx), ResultAck::Ignored(_)));
        // a result that does not fit its task is rejected even with the right token
        let bad = result(&t2, "a", ResultBody::Lipschitz(vec![1.0, 2.0]));
        assert!(matches!(accept(&st, bad, &tx), ResultAck::Rejected(_)));
    }

    #[test]
    fn only_workers_with_a_token_get_tasks_and_no_more_than_their_share() {
        let st = state(40, &[("a", 1)]);
        assert!(matches!(hand_out(&st, "ghost", LEASE), WorkReply::Wait(_)));
        let held = (0..40)
            .take_while(|_| matches!(hand_out(&st, "a", LEASE), WorkReply::Task(_)))
            .count();
        assert_eq!(held, max_leases(1));
    }

    /// An identity that has not answered holds one task, however many worker ids it declares,
    /// then one more per accepted result; a worker that has answered backs up the tasks of
    /// identities that have not at once (no wait) when nothing is pending, and only those.
    #[test]
    fn an_identity_starts_with_one_task_and_answered_workers_back_up_the_others_at_once() {
        let st = state(4, &[("honest", 1)]);
        let (tx, mut rx) = mpsc::unbounded_channel();
        {
            let mut g = lock(&st);
            g.ids.answered.clear();
            for k in 0..50 {
                g.alive.insert(format!("hog-{k}"), true);
            }
            g.alive.insert("fresh".into(), true);
        }
        // fifty ids behind one identity: one task between them
        let held: Vec<Task> = (0..50)
            .filter_map(
                |k| match hand_out_as(&st, "one-cert", &format!("hog-{k}"), LEASE) {
                    WorkReply::Task(t) => Some(t),
                    _ => None,
                },
            )
            .collect();
        assert_eq!(
            held.len(),
            1,
            "one task for an identity that never answered"
        );
        // an id that asked under one identity gets nothing under another
        assert!(matches!(
            hand_out_as(&st, "other", "hog-0", LEASE),
            WorkReply::Wait(_)
        ));
        // slow start: one, then one more per accepted result
        let a = task(hand_out(&st, "honest", LEASE));
        assert!(matches!(hand_out(&st, "honest", LEASE), WorkReply::Wait(_)));
        let ok = |t: &Task| result(t, "honest", ResultBody::Lipschitz(vec![1.0]));
        assert_eq!(accept(&st, ok(&a), &tx), ResultAck::Accepted);
        let b = task(hand_out(&st, "honest", LEASE));
        let c = task(hand_out(&st, "honest", LEASE));
        assert!(matches!(hand_out(&st, "honest", LEASE), WorkReply::Wait(_)));
        assert_eq!(accept(&st, ok(&b), &tx), ResultAck::Accepted);
        assert_eq!(accept(&st, ok(&c), &tx), ResultAck::Accepted);
        // a second hoarder's backup of that task (taken while nobody had answered) does not keep
        // the honest worker out
        let now = Instant::now();
        lock(&st).phase.as_mut().unwrap().leases.insert(
            [9; 16],
            Lease {
                task: held[0].id as usize,
                worker: "hog-9".into(),
                identity: "another-cert".into(),
                issued: now,
                deadline: now + LEASE,
            },
        );
        // nothing pending: the honest worker backs up the hoarders' task at once, a worker that
        // has not answered gets no backup while one that has is alive
        assert!(matches!(hand_out(&st, "fresh", LEASE), WorkReply::Wait(_)));
        let backup = task(hand_out(&st, "honest", LEASE));
        assert_eq!(backup.id, held[0].id);
        assert_eq!(accept(&st, ok(&backup), &tx), ResultAck::Accepted);
        let late = result(&held[0], "hog-0", ResultBody::Lipschitz(vec![1.0]));
        assert!(matches!(accept(&st, late, &tx), ResultAck::Ignored(_)));
        let mut n = 0;
        while rx.try_recv().is_ok() {
            n += 1;
        }
        assert_eq!(n, 4, "every task once");
    }

    #[test]
    fn a_worker_that_lets_leases_run_out_gets_one_task_until_it_answers() {
        let st = state(10, &[("slow", 1), ("b", 1)]);
        let (tx, _rx) = mpsc::unbounded_channel();
        let lost = task(hand_out(&st, "slow", Duration::ZERO));
        std::thread::sleep(Duration::from_millis(2));
        // the expired lease is noticed at the next hand-out; its task is issued again
        let again = task(hand_out(&st, "b", LEASE));
        let mut seen = vec![again.id];
        while let WorkReply::Task(t) = hand_out(&st, "b", LEASE) {
            seen.push(t.id);
        }
        assert!(
            seen.contains(&lost.id)
                || lock(&st)
                    .phase
                    .as_ref()
                    .unwrap()
                    .pending
                    .contains(&(lost.id as usize)),
            "the lost task is issued again"
        );
        assert_eq!(lock(&st).strikes.get("slow"), Some(&1));
        let one = task(hand_out(&st, "slow", LEASE));
        assert!(
            matches!(hand_out(&st, "slow", LEASE), WorkReply::Wait(_)),
            "a struck worker holds one task"
        );
        // its late result of the expired lease is ignored; an answer restores its share
        let late = result(&lost, "slow", ResultBody::Lipschitz(vec![1.0]));
        assert!(matches!(accept(&st, late, &tx), ResultAck::Ignored(_)));
        let answer = result(&one, "slow", ResultBody::Lipschitz(vec![1.0]));
        assert_eq!(accept(&st, answer, &tx), ResultAck::Accepted);
        assert_eq!(lock(&st).strikes.get("slow"), None);
        assert!(matches!(hand_out(&st, "slow", LEASE), WorkReply::Task(_)));
        assert!(matches!(hand_out(&st, "slow", LEASE), WorkReply::Task(_)));
    }

    #[test]
    fn an_idle_worker_backs_up_a_task_held_too_long_and_the_first_result_wins() {
        let st = state(1, &[("hog", 1), ("b", 1)]);
        let (tx, mut rx) = mpsc::unbounded_channel();
        let t = task(hand_out(&st, "hog", LEASE));
        assert!(matches!(hand_out(&st, "b", LEASE), WorkReply::Wait(_)));
        // pretend the lease was issued long ago
        for l in lock(&st).phase.as_mut().unwrap().leases.values_mut() {
            l.issued -= BACKUP_AFTER * 2;
        }
        assert!(
            matches!(hand_out(&st, "hog", LEASE), WorkReply::Wait(_)),
            "never a backup of one's own task"
        );
        let backup = task(hand_out(&st, "b", LEASE));
        assert_eq!(backup.id, t.id);
        assert_ne!(backup.lease, t.lease);
        assert!(matches!(hand_out(&st, "b", LEASE), WorkReply::Wait(_)));
        let first = result(&backup, "b", ResultBody::Lipschitz(vec![1.0]));
        assert_eq!(accept(&st, first, &tx), ResultAck::Accepted);
        let second = result(&t, "hog", ResultBody::Lipschitz(vec![1.0]));
        assert!(matches!(accept(&st, second, &tx), ResultAck::Ignored(_)));
        assert!(
            rx.try_recv().is_ok() && rx.try_recv().is_err(),
            "one result reaches the run"
        );
    }

    #[test]
    fn the_audit_draw_is_the_secrets_and_never_empty() {
        let (k7, k8) = ([7u8; 32], [8u8; 32]);
        let a = audit_draw(0.02, &k7, 1, 1000);
        assert_eq!(a, audit_draw(0.02, &k7, 1, 1000));
        assert_ne!(a, audit_draw(0.02, &k8, 1, 1000));
        assert_ne!(a, audit_draw(0.02, &k7, 2, 1000));
        let k = a.iter().filter(|x| **x).count();
        assert!((5..=40).contains(&k), "{k} of 1000 at 2 %");
        for n in 1..20 {
            assert_eq!(
                audit_draw(1e-9, &k7, 0, n).iter().filter(|x| **x).count(),
                1
            );
        }
        assert!(!audit_draw(0.0, &k7, 0, 10).contains(&true));
        assert!(audit_draw(1.0, &k7, 0, 10).iter().all(|x| *x));
    }

    /// A liar that knows everything a worker receives (the seed, the revision, the task) and
    /// computes the draw of the old, seed-keyed audit lies only where that draw says "not
    /// audited": with the coordinator's secret, each of its lies is still audited with
    /// probability `share` (measured over 400 secrets: 0.02 ± 5σ), where the old draw caught
    /// none.
    #[test]
    fn a_liar_that_predicts_the_seeds_draw_is_caught_at_the_audit_share() {
        use sha2::{Digest as _, Sha256};
        let share = 0.02;
        let old = |seed: u64, revision: u32, t: usize| {
            let mix = ddabs_common::rng::mix;
            let h = mix(mix(seed ^ 0x6175_6469_7400_0000) ^ ((revision as u64) << 32) ^ t as u64);
            ddabs_common::rng::unit(h) < share
        };
        let (mut lies, mut caught) = (0u64, 0u64);
        for run in 0..400u64 {
            let secret: [u8; 32] = Sha256::digest(run.to_le_bytes()).into();
            let drawn = audit_draw(share, &secret, 1, 500);
            for (t, audited) in drawn.iter().enumerate() {
                if !old(run, 1, t) {
                    lies += 1;
                    caught += *audited as u64;
                }
            }
        }
        let rate = caught as f64 / lies as f64;
        let sigma = (share * (1.0 - share) / lies as f64).sqrt();
        eprintln!("{caught} of {lies} lies audited: {rate:.4} (share {share})");
        assert!(
            (rate - share).abs() < 5.0 * sigma,
            "{caught} of {lies} lies audited ({rate:.4}, expected {share} ± {:.4})",
            5.0 * sigma
        );
    }

    /// An audited task is done again by another worker, through other simulators, and one
    /// result reaches the run when the two agree; a disagreement stops the run naming both.
    #[test]
    fn an_audited_task_is_done_twice_and_compared() {
        for agree in [true, false] {
            let st = state(1, &[("a", 1), ("b", 1)]);
            lock(&st).phase.as_mut().unwrap().audited = vec![true];
            let (tx, mut rx) = mpsc::unbounded_channel();
            let t = task(hand_out(&st, "a", LEASE));
            let r1 = result(&t, "a", ResultBody::Lipschitz(vec![1.0]));
            assert_eq!(accept(&st, r1, &tx), ResultAck::Accepted);
            assert!(rx.try_recv().is_err(), "held until the replica is in");
            assert!(
                matches!(hand_out(&st, "a", LEASE), WorkReply::Wait(_)),
                "the replica goes to another worker"
            );
            let t2 = task(hand_out(&st, "b", LEASE));
            assert_eq!(t2.id, t.id);
            assert_eq!(t2.avoid_sims, vec!["sim-of-a".to_string()]);
            let r2 = result(
                &t2,
                "b",
                ResultBody::Lipschitz(vec![if agree { 1.0 } else { 1.002 }]),
            );
            assert_eq!(accept(&st, r2, &tx), ResultAck::Accepted);
            let (_, got) = rx.try_recv().unwrap();
            let rep = lock(&st).audit.report.clone();
            assert_eq!((rep.tasks_audited, rep.different_simulators), (1, 1));
            if agree {
                assert_eq!(got.worker, "a");
                assert_eq!(rep.mismatches, 0);
            } else {
                assert_eq!(got.worker, AUDIT);
                let ResultBody::Failed { message, fatal } = got.body else {
                    panic!("{:?}", got.body)
                };
                assert!(fatal && message.contains("worker a") && message.contains("worker b"));
                assert!(message.contains("sim-of-a") && message.contains("sim-of-b"));
                assert_eq!(rep.mismatches, 1);
            }
            assert!(rx.try_recv().is_err());
        }
    }

    /// A dispute goes to a third worker; the odd one is set aside (its later results rejected,
    /// its earlier tasks of the phase done again) and the majority's result stands.
    #[test]
    fn a_third_worker_decides_a_dispute_and_the_odd_one_is_set_aside() {
        let st = state(2, &[("bad", 1), ("a", 1), ("b", 1)]);
        {
            let mut g = lock(&st);
            g.phase.as_mut().unwrap().audited = vec![true, false];
            for w in ["bad", "a", "b"] {
                g.live_sims.insert(format!("sim-of-{w}"));
            }
        }
        let (tx, mut rx) = mpsc::unbounded_channel();
        let right = || ResultBody::Lipschitz(vec![1.0]);
        let wrong = || ResultBody::Lipschitz(vec![1.001]);
        let t0 = task(hand_out(&st, "bad", LEASE));
        let t1 = task(hand_out(&st, "bad", LEASE));
        assert_eq!((t0.id, t1.id), (0, 1));
        // task 1 (not audited) is taken as it comes; task 0 is held
        accept(&st, result(&t1, "bad", wrong()), &tx);
        assert_eq!(rx.try_recv().unwrap().0, 1);
        accept(&st, result(&t0, "bad", wrong()), &tx);
        let r = task(hand_out(&st, "a", LEASE));
        assert_eq!(r.id, 0);
        accept(&st, result(&r, "a", right()), &tx);
        assert!(
            rx.try_recv().is_err(),
            "a dispute is not resolved by itself"
        );
        assert!(matches!(hand_out(&st, "bad", LEASE), WorkReply::Wait(_)));
        assert!(matches!(hand_out(&st, "a", LEASE), WorkReply::Wait(_)));
        let referee = task(hand_out(&st, "b", LEASE));
        assert_eq!(referee.id, 0);
        let mut avoid = referee.avoid_sims.clone();
        avoid.sort();
        assert_eq!(
            avoid,
            vec!["sim-of-a".to_string(), "sim-of-bad".to_string()]
        );
        accept(&st, result(&referee, "b", right()), &tx);
        // task 1, done by the odd worker, is taken back and issued again; task 0's majority stands
        let (k, undo) = rx.try_recv().unwrap();
        assert_eq!((k, undo.worker.as_str()), (1, UNDO));
        let (k, kept) = rx.try_recv().unwrap();
        assert_eq!((k, kept.worker.as_str()), (0, "a"));
        assert_eq!(kept.body, right());
        let g = lock(&st);
        assert!(g.banned_workers.contains("bad") && g.banned_sims.contains("sim-of-bad"));
        assert_eq!(g.audit.report.set_aside, vec!["bad", "sim-of-bad"]);
        assert!(g.phase.as_ref().unwrap().pending.contains(&1));
        drop(g);
        assert_eq!(hand_out(&st, "bad", LEASE), WorkReply::Done);
        let again = task(hand_out(&st, "a", LEASE));
        assert_eq!(again.id, 1);
        assert_eq!(again.banned_sims, vec!["sim-of-bad".to_string()]);
        assert!(matches!(
            accept(&st, result(&again, "bad", right()), &tx),
            ResultAck::Rejected(_)
        ));
    }

    #[test]
    fn an_audit_with_no_second_worker_is_skipped_not_stuck() {
        let st = state(1, &[("a", 1)]);
        lock(&st).phase.as_mut().unwrap().audited = vec![true];
        let (tx, mut rx) = mpsc::unbounded_channel();
        let t = task(hand_out(&st, "a", LEASE));
        assert_eq!(
            accept(&st, result(&t, "a", ResultBody::Lipschitz(vec![1.0])), &tx),
            ResultAck::Accepted
        );
        assert_eq!(rx.try_recv().unwrap().1.worker, "a");
        assert_eq!(lock(&st).audit.report.skipped, 1);
        // a second worker that leaves before the replica: released at the next tick
        let st = state(1, &[("a", 1), ("b", 1)]);
        lock(&st).phase.as_mut().unwrap().audited = vec![true];
        let t = task(hand_out(&st, "a", LEASE));
        accept(&st, result(&t, "a", ResultBody::Lipschitz(vec![1.0])), &tx);
        assert!(lock(&st).release_unauditable().is_empty());
        lock(&st).alive.insert("b".into(), false);
        let released = lock(&st).release_unauditable();
        assert_eq!(released.len(), 1);
        assert_eq!(lock(&st).audit.report.skipped, 1);
    }
}
