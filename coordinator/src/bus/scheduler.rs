//! The coordinator on the bus: hands out tasks to whichever worker asks (a faster worker asks
//! more often), tracks leases and worker liveliness, re-issues lost tasks, ignores late and
//! duplicate results, and feeds accepted results to the run in task order-independent form.

use crate::pipeline::estimate::Estimation;
use crate::pipeline::executor::Executor;
use anyhow::{anyhow, bail, Result};
use ddabs_bus as bus;
use ddabs_common::config::Resolved;
use ddabs_common::growth::GrowthParams;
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

#[derive(Default)]
struct Phase {
    revision: u32,
    batch_width: usize,
    tasks: Vec<TaskKind>,
    done: Vec<bool>,
    pending: VecDeque<usize>,
    leased: HashMap<usize, (String, Instant)>,
}

#[derive(Default)]
struct State {
    params: HashMap<u32, Vec<u8>>,
    phase: Option<Phase>,
    finished: bool,
    /// tasks done per worker
    workers: BTreeMap<String, u64>,
    alive: BTreeMap<String, bool>,
}

/// A coordinator's presence on the bus for one run.
pub struct BusCoordinator {
    /// The run id.
    pub run: String,
    session: zenoh::Session,
    state: Arc<Mutex<State>>,
    results: mpsc::UnboundedReceiver<(usize, TaskResult)>,
    lease: Duration,
    _token: zenoh::liveliness::LivelinessToken,
    tasks: Vec<tokio::task::JoinHandle<()>>,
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
        let zerr = |e: zenoh::Error| anyhow!("zenoh: {e}");
        let work = session
            .declare_queryable(keys::work(&run))
            .await
            .map_err(zerr)?;
        let result = session
            .declare_queryable(keys::result(&run))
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
        let mut tasks = Vec::new();
        {
            let st = state.clone();
            tasks.push(tokio::spawn(async move {
                while let Ok(q) = work.recv_async().await {
                    let bytes = q
                        .payload()
                        .map(|p| p.to_bytes().into_owned())
                        .unwrap_or_default();
                    let reply =
                        match protocol::decode::<WorkRequest>(&bytes, "coordinator", "worker") {
                            Ok(req) => hand_out(&st, &req.worker, lease),
                            Err(e) => {
                                tracing::warn!("work request refused: {e}");
                                WorkReply::Wait(1000)
                            }
                        };
                    let _ = q
                        .reply(q.key_expr().clone(), protocol::encode(&reply))
                        .await;
                }
            }));
        }
        {
            let st = state.clone();
            tasks.push(tokio::spawn(async move {
                while let Ok(q) = result.recv_async().await {
                    let bytes = q
                        .payload()
                        .map(|p| p.to_bytes().into_owned())
                        .unwrap_or_default();
                    let ack = match protocol::decode::<TaskResult>(&bytes, "coordinator", "worker")
                    {
                        Ok(res) => accept(&st, res, &tx),
                        Err(e) => ResultAck::Rejected(e.to_string()),
                    };
                    let _ = q.reply(q.key_expr().clone(), protocol::encode(&ack)).await;
                }
            }));
        }
        {
            let st = state.clone();
            tasks.push(tokio::spawn(async move {
                while let Ok(q) = params.recv_async().await {
                    let bytes = q
                        .payload()
                        .map(|p| p.to_bytes().into_owned())
                        .unwrap_or_default();
                    let rev = protocol::decode::<protocol::ParamsRequest>(
                        &bytes,
                        "coordinator",
                        "worker",
                    )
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
            }));
        }
        {
            let st = state.clone();
            let prefix = format!("{}/live/worker", keys::ROOT);
            tasks.push(tokio::spawn(async move {
                while let Ok(s) = workers.recv_async().await {
                    let ch = bus::key_chunks(s.key_expr().as_str(), &prefix);
                    let Some(id) = ch.first().map(|s| s.to_string()) else { continue };
                    let alive = s.kind() == zenoh::sample::SampleKind::Put;
                    let mut g = lock(&st);
                    g.alive.insert(id.clone(), alive);
                    if alive {
                        if let Some(v) = ch.get(1).and_then(|v| v.parse::<u32>().ok()) {
                            if v != protocol::PROTOCOL_VERSION {
                                tracing::error!(
                                    "worker {id} speaks protocol version {v}, this coordinator {}; upgrade the {}",
                                    protocol::PROTOCOL_VERSION,
                                    if v < protocol::PROTOCOL_VERSION { "worker" } else { "coordinator" }
                                );
                            }
                        }
                        tracing::debug!(worker = id, "worker joined");
                    } else {
                        let lost: Vec<usize> = g
                            .phase
                            .as_ref()
                            .map(|p| p.leased.iter().filter(|(_, (w, _))| *w == id).map(|(t, _)| *t).collect())
                            .unwrap_or_default();
                        if let Some(p) = g.phase.as_mut() {
                            for t in &lost {
                                p.leased.remove(t);
                                p.pending.push_front(*t);
                            }
                        }
                        if !lost.is_empty() {
                            tracing::warn!(worker = id, tasks = lost.len(), "worker lost; its tasks are issued again");
                        }
                    }
                }
            }));
        }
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
            lease,
            _token: token,
            tasks,
        })
    }

    /// Publishes a revision of the run parameters.
    pub fn set_params(&self, p: &RunParams) {
        lock(&self.state)
            .params
            .insert(p.revision, protocol::encode(p));
    }

    /// Workers alive now.
    pub fn workers_alive(&self) -> usize {
        lock(&self.state).alive.values().filter(|a| **a).count()
    }

    /// Tasks done per worker so far.
    pub fn worker_tasks(&self) -> BTreeMap<String, u64> {
        lock(&self.state).workers.clone()
    }

    /// Runs one phase: every task is done by some worker; `sink` gets each accepted result once.
    /// `units(task)` counts what the progress bar shows (pairs, batches); a Lipschitz result
    /// carries `batch_width` maxima per batch.
    pub async fn run_phase(
        &mut self,
        what: &str,
        revision: u32,
        batch_width: usize,
        tasks: Vec<TaskKind>,
        units: impl Fn(&TaskKind) -> u64,
        mut sink: impl FnMut(usize, ResultBody) -> Result<()>,
    ) -> Result<u64> {
        let total_tasks = tasks.len();
        let total_units: u64 = tasks.iter().map(&units).sum();
        {
            let mut g = lock(&self.state);
            g.phase = Some(Phase {
                revision,
                batch_width,
                done: vec![false; tasks.len()],
                pending: (0..tasks.len()).collect(),
                leased: HashMap::new(),
                tasks: tasks.clone(),
            });
        }
        let pb = crate::progress::bar(
            total_units,
            what,
            match tasks.first() {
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
        let mut warned_alone = false;
        while done_tasks < total_tasks {
            tokio::select! {
                r = self.results.recv() => {
                    let Some((idx, res)) = r else { bail!("the result channel closed") };
                    if let ResultBody::Failed { message, fatal } = &res.body {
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
                    done_units += units(&tasks[idx]);
                    simulations += res.simulations;
                    sink(idx, res.body)?;
                    if let Some(pb) = &pb { pb.set_position(done_units); }
                }
                _ = tick.tick() => {
                    let alive = self.workers_alive();
                    if let Some(pb) = &pb {
                        let sps = simulations as f64 / started.elapsed().as_secs_f64().max(1e-9);
                        pb.set_prefix(format!("{alive} workers, {sps:.3e} samples/s"));
                    } else if last_log.elapsed() > Duration::from_secs(5) {
                        last_log = Instant::now();
                        tracing::info!(phase = what, done = done_units, total = total_units, workers = alive, "progress");
                    }
                    if alive == 0 && !warned_alone && started.elapsed() > Duration::from_secs(3) {
                        warned_alone = true;
                        tracing::warn!("no worker is connected; waiting for `ddabs worker --connect ...`");
                    }
                    if alive > 0 { warned_alone = false; }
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
        lock(&self.state).phase = None;
        Ok(simulations)
    }

    /// Tells workers the run is over and withdraws from the bus.
    pub async fn finish(self) {
        lock(&self.state).finished = true;
        // let workers that are asking right now hear "done"
        tokio::time::sleep(Duration::from_millis(100)).await;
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

fn hand_out(st: &Mutex<State>, worker: &str, lease: Duration) -> WorkReply {
    let mut g = lock(st);
    if g.finished {
        return WorkReply::Done;
    }
    g.alive.entry(worker.to_string()).or_insert(true);
    let Some(p) = g.phase.as_mut() else {
        return WorkReply::Wait(50);
    };
    // leases that ran out go back to the queue
    let now = Instant::now();
    let expired: Vec<usize> = p
        .leased
        .iter()
        .filter(|(_, (_, d))| *d < now)
        .map(|(t, _)| *t)
        .collect();
    for t in expired {
        tracing::warn!(task = t, "lease ran out; the task is issued again");
        p.leased.remove(&t);
        p.pending.push_back(t);
    }
    while let Some(t) = p.pending.pop_front() {
        if p.done[t] {
            continue;
        }
        p.leased.insert(t, (worker.to_string(), now + lease));
        return WorkReply::Task(Task {
            id: t as u64,
            revision: p.revision,
            lease_ms: lease.as_millis() as u64,
            kind: p.tasks[t].clone(),
        });
    }
    WorkReply::Wait(100)
}

fn accept(
    st: &Mutex<State>,
    res: TaskResult,
    tx: &mpsc::UnboundedSender<(usize, TaskResult)>,
) -> ResultAck {
    let mut g = lock(st);
    let Some(p) = g.phase.as_mut() else {
        return ResultAck::Ignored("no phase is running".into());
    };
    let t = res.task as usize;
    if t >= p.tasks.len() {
        return ResultAck::Rejected(format!("unknown task {t}"));
    }
    if res.revision != p.revision {
        return ResultAck::Ignored(format!(
            "revision {} is not the current {}",
            res.revision, p.revision
        ));
    }
    if p.done[t] {
        return ResultAck::Ignored("duplicate or late".into());
    }
    // the result must fit its task
    let fits = match (&p.tasks[t], &res.body) {
        (TaskKind::Bounds { pairs }, ResultBody::Bounds(rs)) => {
            rs.len() == pairs.len()
                && rs
                    .iter()
                    .zip(pairs)
                    .all(|(r, &(c, u))| r.cell == c && r.input == u)
        }
        (TaskKind::Lipschitz { from, to, .. }, ResultBody::Lipschitz(m)) => {
            m.len() == (*to - *from) as usize * p.batch_width
        }
        (_, ResultBody::Failed { .. }) => true,
        _ => false,
    };
    if !fits {
        return ResultAck::Rejected(format!("the result does not fit task {t}"));
    }
    let failed = matches!(res.body, ResultBody::Failed { .. });
    if !failed {
        p.done[t] = true;
    }
    p.leased.remove(&t);
    if !failed {
        *g.workers.entry(res.worker.clone()).or_default() += 1;
    }
    let _ = tx.send((t, res));
    ResultAck::Accepted
}

/// Pairs per bounds task: `task_pairs` at 2000 samples per pair and more for cheaper pairs
/// (about `task_pairs × 2000` simulations per task), between `task_pairs` and 4096.
pub fn task_size(task_pairs: usize, samples: u64) -> usize {
    let sims = task_pairs.max(1) as u64 * 2000;
    ((sims / (samples + 1)) as usize).clamp(task_pairs.max(1), 4096)
}

/// The executor that hands the work to workers on the bus.
pub struct BusExecutor<'a> {
    /// The coordinator's presence on the bus.
    pub coord: BusCoordinator,
    /// The runtime the bus lives on.
    pub rt: &'a tokio::runtime::Runtime,
    /// Pairs per task for the scenario's thousands of samples per pair; with fewer samples per
    /// pair a task takes more pairs (about `task_pairs × 2000` simulations per task, at most
    /// 4096 pairs), so that the bus round trips do not dominate cheap pairs.
    pub task_pairs: usize,
    /// Lipschitz batches per task.
    pub task_batches: u32,
    /// What workers record, and where.
    pub record: Option<ddabs_common::protocol::RecordSpec>,
    /// The run's model (the simulators workers ask).
    pub model: String,
    /// The run's estimation spec, part of every parameter revision (learnt from the estimation
    /// stage).
    pub spec: Option<LipschitzSpec>,
}

impl BusExecutor<'_> {
    fn publish(&self, revision: u32, sampling: &SamplingParams) {
        self.coord.set_params(&RunParams {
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
            record: self.record.clone(),
        });
    }
}

impl Executor for BusExecutor<'_> {
    fn lipschitz(&mut self, r: &Resolved, est: &Estimation) -> Result<Vec<Vec<f64>>> {
        self.spec = Some(est.spec.clone());
        let jobs = &est.jobs;
        let Some(j0) = jobs.first() else {
            return Ok(Vec::new());
        };
        let n = r.n();
        let w_bar: Vec<f64> = j0.hi[n..].to_vec();
        // revision 0: only what Algorithm 2 needs (no N, γ or L yet)
        let placeholder = GrowthParams {
            form: r.config.growth.bound_form,
            objective: r.config.growth.objective,
            radius_mode: r.config.growth.radius,
            gamma: 0.0,
            lipschitz: 1.0,
            theta_max: r.theta_max.clone(),
            cell_radius: r.state_grid.radius(),
            weight_radius: r.state_grid.radius(),
            cover: None,
        };
        let sampling = SamplingParams {
            seed: j0.seed,
            grid: r.state_grid.clone(),
            inputs: jobs.iter().map(|j| j.input.clone()).collect(),
            w_bar,
            samples: 1,
            growth: vec![placeholder; jobs.len()],
            cover: None,
            pairwise: false,
        };
        self.publish(protocol::revision::ESTIMATION, &sampling);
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
        self.rt.block_on(
            coord.run_phase("lipschitz", 0, width, tasks, units, |i, body| {
                let (TaskKind::Lipschitz { input, from, .. }, ResultBody::Lipschitz(m)) =
                    (&t2[i], body)
                else {
                    bail!("task {i}: a result of the wrong kind");
                };
                for (k, v) in m.into_iter().enumerate() {
                    out[*input as usize][*from as usize * width + k] = v;
                }
                Ok(())
            }),
        )?;
        Ok(out)
    }

    fn bounds(
        &mut self,
        params: &SamplingParams,
        revision: u32,
        pairs: &[(u32, u32)],
        sink: &mut dyn FnMut(PairResult) -> Result<()>,
    ) -> Result<u64> {
        self.publish(revision, params);
        let per_task = task_size(self.task_pairs, params.samples);
        let tasks: Vec<TaskKind> = pairs
            .chunks(per_task)
            .map(|c| TaskKind::Bounds { pairs: c.to_vec() })
            .collect();
        let units = |t: &TaskKind| match t {
            TaskKind::Bounds { pairs } => pairs.len() as u64,
            TaskKind::Lipschitz { from, to, .. } => (*to - *from) as u64,
        };
        let coord = &mut self.coord;
        self.rt.block_on(
            coord.run_phase("sampling", revision, 1, tasks, units, |_, body| {
                let ResultBody::Bounds(rs) = body else {
                    bail!("a result of the wrong kind")
                };
                for r in rs {
                    sink(r)?;
                }
                Ok(())
            }),
        )
    }

    fn workers(&self) -> BTreeMap<String, u64> {
        self.coord.worker_tasks()
    }
}
