//! The simulator node: serves any [`Simulator`] on the bus for every run that asks.
//!
//! It announces itself with the liveliness token `ddabs/live/sim/<model>/<id>/<version>/<threads>` and
//! answers queries on `ddabs/*/sim/<model>/<id>` ([`SimRequest`] in, [`SimReply`] out). Requests
//! are decoded and validated before anything is computed; simulation runs on a rayon pool, never
//! on Zenoh's threads.

use crate::Simulator;
use ddabs_bus::BusError;
use ddabs_common::protocol::{self, keys, KeyedBlock, SimInfo, SimReply, SimRequest};
use ddabs_common::rng;
use rayon::prelude::*;
use std::sync::Arc;
use std::time::Duration;

/// Faults a test simulator injects into its replies (for tests of the workers' validation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// Every 7th successor value is NaN in every other reply (data, not a protocol error: the
    /// pairs of those replies are invalid, the others are not).
    Nan,
    /// Every successor value is NaN.
    AllNan,
    /// One value too few.
    Short,
    /// Replies carry protocol version 0.
    OldVersion,
    /// Every successor value is off by +0.002 (a wrong simulator that looks right).
    Offset,
    /// Answers the `Info` handshake, then holds every other query open and never answers (a
    /// simulator that hangs).
    Hang,
}

impl std::str::FromStr for Fault {
    type Err = String;
    fn from_str(s: &str) -> Result<Fault, String> {
        match s {
            "nan" => Ok(Fault::Nan),
            "all-nan" => Ok(Fault::AllNan),
            "short" => Ok(Fault::Short),
            "old-version" => Ok(Fault::OldVersion),
            "offset" => Ok(Fault::Offset),
            "hang" => Ok(Fault::Hang),
            _ => Err(format!(
                "unknown fault {s:?} (nan, all-nan, short, old-version, offset, hang)"
            )),
        }
    }
}

/// What a simulator node serves: its model, built for the τ and options each request names
/// (a run asks for its own; docs/protocol.md, "Simulator setup"), or refused when the node was
/// pinned to other values. Models are built once per setup and kept (at most [`KEPT`]).
pub struct Catalogue {
    model: String,
    build: Builder,
    built: std::sync::Mutex<Vec<Built>>,
}

/// A model built for one setup: τ's bits, the canonical options, the simulator.
type Built = (u64, String, Arc<dyn Simulator>);

/// Builds the model for a τ and an options table, or says why it cannot.
pub type Builder =
    Box<dyn Fn(f64, &toml::Table) -> Result<Arc<dyn Simulator>, String> + Send + Sync>;

/// Setups a [`Catalogue`] keeps built.
pub const KEPT: usize = 8;

impl Catalogue {
    /// A catalogue of model `model` built by `build`.
    pub fn new(model: impl Into<String>, build: Builder) -> Catalogue {
        Catalogue {
            model: model.into(),
            build,
            built: std::sync::Mutex::new(Vec::new()),
        }
    }

    /// One simulator that serves only its own τ and the options `options` (canonical form).
    pub fn fixed(model: impl Into<String>, sim: Arc<dyn Simulator>, options: String) -> Catalogue {
        let model = model.into();
        let name = model.clone();
        Catalogue::new(
            model,
            Box::new(move |tau, opts| {
                let own = sim.info().tau;
                let asked = protocol::canonical_options(opts);
                if own.to_bits() != tau.to_bits() {
                    return Err(format!(
                        "this simulator of `{name}` serves tau = {own} only; the run asks for tau = {tau}"
                    ));
                }
                if asked != options {
                    return Err(format!(
                        "this simulator of `{name}` serves options {options} only; the run asks for {asked}"
                    ));
                }
                Ok(sim.clone())
            }),
        )
    }

    /// A built-in model that serves whatever τ and options a run asks for, except where pinned
    /// (`tau`, `options`: the values given when the node was started). The pinned values are
    /// checked at once, so a bad model name or option fails before the node serves.
    pub fn builtin(
        model: &str,
        tau: Option<f64>,
        options: Option<toml::Table>,
    ) -> Result<Catalogue, crate::SimError> {
        crate::builtin(model, tau, options.as_ref().unwrap_or(&toml::Table::new()))?;
        let name = model.to_string();
        let pinned = options.as_ref().map(protocol::canonical_options);
        Ok(Catalogue::new(
            model,
            Box::new(move |t, opts| {
                if let Some(p) = tau {
                    if p.to_bits() != t.to_bits() {
                        return Err(format!(
                            "this simulator of `{name}` was started with --tau {p} and serves tau = {p} only; the run asks for tau = {t}"
                        ));
                    }
                }
                if let Some(p) = &pinned {
                    let asked = protocol::canonical_options(opts);
                    if *p != asked {
                        return Err(format!(
                            "this simulator of `{name}` was started with --options {p} and serves those only; the run asks for {asked}"
                        ));
                    }
                }
                crate::builtin(&name, Some(t), opts)
                    .map(|m| m.sim)
                    .map_err(|e| {
                        format!(
                            "model `{name}` cannot serve tau = {t}, options {}: {e}",
                            protocol::canonical_options(opts)
                        )
                    })
            }),
        ))
    }

    /// An FMU that serves whatever τ a run asks for (unless pinned to `tau`) and no options (its
    /// parameters are in its map file).
    pub fn fmu(fmu: Arc<crate::fmu::Fmu>, tau: Option<f64>) -> Result<Catalogue, crate::SimError> {
        if let Some(t) = tau {
            crate::fmu::FmuSimulator::new(fmu.clone(), t)?;
        }
        let name = fmu.name().to_string();
        Ok(Catalogue::new(
            name.clone(),
            Box::new(move |t, opts| {
                if let Some(p) = tau {
                    if p.to_bits() != t.to_bits() {
                        return Err(format!(
                            "this simulator of `{name}` was started with --tau {p} and serves tau = {p} only; the run asks for tau = {t}"
                        ));
                    }
                }
                if !opts.is_empty() {
                    return Err(format!(
                        "this simulator of `{name}` is an FMU: it takes its parameters from its map file, not from options; the run asks for {}",
                        protocol::canonical_options(opts)
                    ));
                }
                let sim =
                    crate::fmu::FmuSimulator::new(fmu.clone(), t).map_err(|e| e.to_string())?;
                Ok(Arc::new(sim) as Arc<dyn Simulator>)
            }),
        ))
    }

    /// The model's name.
    pub fn model(&self) -> &str {
        &self.model
    }

    /// The simulator for a setup (built on first use).
    pub fn get(&self, tau: f64, options: &str) -> Result<Arc<dyn Simulator>, String> {
        let key = tau.to_bits();
        {
            let g = self.built.lock().unwrap_or_else(|p| p.into_inner());
            if let Some((_, _, s)) = g.iter().find(|(t, o, _)| *t == key && o == options) {
                return Ok(s.clone());
            }
        }
        let table = protocol::parse_options(options)?;
        let sim = (self.build)(tau, &table)?;
        let mut g = self.built.lock().unwrap_or_else(|p| p.into_inner());
        if g.len() >= KEPT {
            g.remove(0);
        }
        g.push((key, options.to_string(), sim.clone()));
        Ok(sim)
    }
}

/// Serves `catalogue` until `stop` resolves.
pub async fn serve(
    session: zenoh::Session,
    catalogue: Arc<Catalogue>,
    threads: Option<usize>,
    stop: impl std::future::Future<Output = ()>,
) -> Result<(), BusError> {
    serve_with_fault(session, catalogue, threads, None, stop).await
}

/// [`serve`], optionally injecting a [`Fault`] into every reply.
pub async fn serve_with_fault(
    session: zenoh::Session,
    catalogue: Arc<Catalogue>,
    threads: Option<usize>,
    fault: Option<Fault>,
    stop: impl std::future::Future<Output = ()>,
) -> Result<(), BusError> {
    let model = catalogue.model().to_string();
    if !keys::valid_chunk(&model) {
        return Err(BusError::Config(format!("bad model name {model:?}")));
    }
    let pool = Arc::new(build_pool(threads)?);
    let id = ddabs_bus::node_id("sim");
    let queryable = session
        .declare_queryable(keys::sim("*", &model, &id))
        .await
        .map_err(|e| BusError::Zenoh(e.to_string()))?;
    let _token = session
        .liveliness()
        .declare_token(keys::live_sim(&model, &id, pool.current_num_threads()))
        .await
        .map_err(|e| BusError::Zenoh(e.to_string()))?;
    tracing::info!(model, id, "simulator serving");
    let replies = Arc::new(std::sync::atomic::AtomicU64::new(0));
    tokio::pin!(stop);
    loop {
        tokio::select! {
            _ = &mut stop => break,
            q = queryable.recv_async() => {
                let Ok(query) = q else { break };
                let cat = catalogue.clone();
                let pool = pool.clone();
                let k = replies.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                tokio::spawn(async move {
                    let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                    let mut reply = tokio::task::spawn_blocking(move || pool.install(|| answer(&cat, &bytes)))
                        .await
                        .unwrap_or_else(|e| SimReply::Error(format!("simulator task failed: {e}")));
                    let mut version = protocol::PROTOCOL_VERSION;
                    match (fault, &mut reply) {
                        (Some(Fault::Nan), SimReply::Successors(v)) if k % 2 == 1 => {
                            for x in v.iter_mut().step_by(7) {
                                *x = f64::NAN;
                            }
                        }
                        (Some(Fault::AllNan), SimReply::Successors(v)) => v.fill(f64::NAN),
                        (Some(Fault::Offset), SimReply::Successors(v)) => {
                            v.iter_mut().for_each(|x| *x += 0.002)
                        }
                        (Some(Fault::Short), SimReply::Successors(v)) => {
                            v.pop();
                        }
                        (Some(Fault::OldVersion), _) => version = 0,
                        (Some(Fault::Hang), SimReply::Successors(_)) => {
                            // hold the query (it is answered when the querier gives up)
                            tokio::time::sleep(Duration::from_secs(24 * 3600)).await;
                            return;
                        }
                        _ => {}
                    }
                    let payload = protocol::encode_sim_reply(&reply, version);
                    // a reply goes on the query's key, which a worker's query names in full; a
                    // query with a wildcard is no worker's and gets an error reply, which needs
                    // no key (docs/protocol.md, "Simulator rules")
                    let sent = if query.key_expr().as_str().contains('*') {
                        query.reply_err(protocol::encode_sim_reply(
                            &SimReply::Error("a query's key must name one run and one simulator, without wildcards".into()),
                            version,
                        )).await
                    } else {
                        query.reply(query.key_expr().clone(), payload).await
                    };
                    if let Err(e) = sent {
                        tracing::warn!("reply failed: {e}");
                    }
                });
            }
        }
    }
    tracing::info!(id, "simulator stopped");
    Ok(())
}

fn build_pool(threads: Option<usize>) -> Result<rayon::ThreadPool, BusError> {
    crate::thread_pool(threads).map_err(|e| BusError::Config(e.to_string()))
}

/// Decodes, validates and answers one request (never panics on remote input).
pub fn answer(catalogue: &Catalogue, bytes: &[u8]) -> SimReply {
    let req: SimRequest = match protocol::decode(bytes, "simulator", "worker") {
        Ok(r) => r,
        Err(e) => return SimReply::Error(e.to_string()),
    };
    let (tau, options) = match &req {
        SimRequest::Info(i) => {
            if i.model != catalogue.model() {
                return SimReply::Error(format!(
                    "this simulator serves model `{}`, not `{}`",
                    catalogue.model(),
                    i.model
                ));
            }
            (i.tau, i.options.as_str())
        }
        SimRequest::Points { tau, options, .. } | SimRequest::Keyed { tau, options, .. } => {
            (*tau, options.as_str())
        }
    };
    let sim = match catalogue.get(tau, options) {
        Ok(s) => s,
        Err(e) => return SimReply::Error(e),
    };
    let sim = sim.as_ref();
    let info = sim.info();
    let (n, m, nw) = (info.state_dim, info.input_dim, info.dist_dim);
    match req {
        SimRequest::Info(_) => SimReply::Info(SimInfo {
            model: catalogue.model().to_string(),
            state_dim: n as u32,
            input_dim: m as u32,
            dist_dim: nw as u32,
            tau: info.tau,
            options: match protocol::parse_options(options) {
                Ok(t) => protocol::canonical_options(&t),
                Err(e) => return SimReply::Error(e),
            },
        }),
        SimRequest::Points { xs, us, ws, .. } => {
            let k = xs.len() / n;
            // n_w is the run's disturbance dimension: the model's, or 0 for a run without
            // `[disturbance]`, whose disturbance is zero (docs/protocol.md)
            let ws = if ws.is_empty() && k > 0 && nw > 0 {
                vec![0.0; k * nw]
            } else {
                ws
            };
            if xs.len() != k * n || us.len() != k * m || ws.len() != k * nw {
                return SimReply::Error(format!(
                    "points of the wrong dimensions: {} state, {} input, {} disturbance values for n = {n}, m = {m}, n_w = {nw}",
                    xs.len(),
                    us.len(),
                    ws.len()
                ));
            }
            let mut out = vec![0.0; k * n];
            let chunk = 256;
            let res: Result<(), String> =
                out.par_chunks_mut(chunk * n)
                    .enumerate()
                    .try_for_each(|(c, o)| {
                        let a = c * chunk;
                        let b = a + o.len() / n;
                        sim.simulate(&xs[a * n..b * n], &us[a * m..b * m], &ws[a * nw..b * nw], o)
                            .map_err(|e| e.to_string())
                    });
            match res {
                Ok(()) => SimReply::Successors(out),
                Err(e) => SimReply::Error(e),
            }
        }
        SimRequest::Keyed {
            seed,
            n: kn,
            blocks,
            ..
        } => {
            if kn as usize != n
                || blocks
                    .iter()
                    .any(|b| (b.lo.len() != n + nw && b.lo.len() != n) || b.u.len() != m)
            {
                return SimReply::Error(format!(
                    "keyed request of the wrong dimensions for this simulator (n = {n}, m = {m}, n_w = {nw})"
                ));
            }
            let parts: Result<Vec<Vec<f64>>, String> = blocks
                .par_iter()
                .map(|b| {
                    let (xs, ws) = keyed_points(seed, b, n);
                    let k = xs.len() / n;
                    // a block of a run without disturbance: w = 0
                    let ws = if ws.len() != k * nw {
                        vec![0.0; k * nw]
                    } else {
                        ws
                    };
                    let us: Vec<f64> = (0..k).flat_map(|_| b.u.iter().copied()).collect();
                    let mut out = vec![0.0; k * n];
                    sim.simulate(&xs, &us, &ws, &mut out)
                        .map_err(|e| e.to_string())?;
                    Ok(out)
                })
                .collect();
            match parts {
                Ok(p) => SimReply::Successors(p.concat()),
                Err(e) => SimReply::Error(e),
            }
        }
    }
}

/// The points of a keyed block: sample `start + k` is `key(seed, stream, cell, input, start+k)`
/// mapped into `[lo, hi]`, then the explicit extra points. Returns (states, disturbances).
pub fn keyed_points(seed: u64, b: &KeyedBlock, n: usize) -> (Vec<f64>, Vec<f64>) {
    let d = b.lo.len();
    let mut xs = Vec::with_capacity((b.count as usize + b.extra.len() / d) * n);
    let mut ws = Vec::with_capacity((b.count as usize + b.extra.len() / d) * (d - n));
    let mut p = vec![0.0; d];
    for k in 0..b.count {
        let key = rng::key_raw(seed, b.stream, b.cell, b.input, b.start + k);
        rng::point_in_box(key, &b.lo, &b.hi, &mut p);
        xs.extend_from_slice(&p[..n]);
        ws.extend_from_slice(&p[n..]);
    }
    for e in b.extra.chunks_exact(d) {
        xs.extend_from_slice(&e[..n]);
        ws.extend_from_slice(&e[n..]);
    }
    (xs, ws)
}
