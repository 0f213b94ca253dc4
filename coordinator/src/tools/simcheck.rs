//! `ddabs sim-check`: takes every simulator of a model on the bus through each rule docs/protocol.md
//! gives a simulator and says what is wrong, naming the section of the rule each check proves. It
//! changes nothing and writes nothing.
//!
//! The checks, per simulator: its liveliness token (version, threads); the `Info` handshake (what it
//! serves, a refusal of another model, and another τ or other options, which `Points` and `Keyed`
//! must then serve or refuse as `Info` said); `Points` (length, the same bits when asked twice, an
//! empty and a large batch, the zero disturbance of a run without `[disturbance]`); `Keyed` with
//! and without disturbance, whose successors must equal those of the points the sample generator
//! gives (so a wrong generator is found); requests that must be refused (wrong dimensions, a
//! disturbance of another dimension, lo above hi, start + count beyond u64, non-finite numbers, a
//! reply past the message limit, blocks of two sample dimensions, another protocol version, bytes
//! that are no message, an unknown variant, trailing bytes, a truncated message, a payload shorter
//! than the version prefix), a query under a wildcard key, and that the simulator still answers
//! after them.

use anyhow::{bail, Context, Result};
use ddabs_common::protocol::{self, keys, KeyedBlock, SimInfo, SimReply, SimRequest};
use serde::Serialize;
use std::time::Duration;

/// What to check against.
#[derive(Clone, Debug)]
pub struct Setup {
    /// The model name.
    pub model: String,
    /// τ the checks ask for.
    pub tau: f64,
    /// Model options, canonical form.
    pub options: String,
    /// Only this simulator id (default: every simulator of the model).
    pub sim: Option<String>,
    /// How long to wait for a simulator of the model to appear.
    pub wait: Duration,
    /// Points of the large batch.
    pub large: usize,
}

/// One check's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct Check {
    /// What was checked.
    pub check: String,
    /// The rule it proves: the section of docs/protocol.md that states it.
    pub rule: String,
    /// Whether it passed.
    pub ok: bool,
    /// What was seen (what is wrong, when it failed).
    pub detail: String,
}

/// The checks of one simulator.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// The simulator's id.
    pub sim: String,
    /// Its checks, in order.
    pub checks: Vec<Check>,
}

impl Report {
    /// Whether every check passed.
    pub fn ok(&self) -> bool {
        self.checks.iter().all(|c| c.ok)
    }
}

/// The run id the checker's queries carry (simulators answer on `ddabs/*/sim/<model>/<id>`).
const RUN: &str = "sim-check";

/// Timeout of one query.
const QUERY: Duration = Duration::from_secs(60);

/// Checks every live simulator of `setup.model` (or the one `setup.sim` names).
pub fn sim_check(opts: &ddabs_bus::BusOptions, setup: &Setup) -> Result<Vec<Report>> {
    let rt = crate::bus::embedded::runtime()?;
    let session = rt
        .block_on(ddabs_bus::open(opts))
        .context("joining the bus")?;
    let prefix = format!("{}/live/sim/{}", keys::ROOT, setup.model);
    let start = std::time::Instant::now();
    let tokens = loop {
        let mut found: Vec<(String, Vec<String>)> = rt.block_on(async {
            let mut v = Vec::new();
            if let Ok(replies) = session
                .liveliness()
                .get(format!("{prefix}/**"))
                .timeout(Duration::from_secs(2))
                .await
            {
                while let Ok(r) = replies.recv_async().await {
                    if let Ok(s) = r.result() {
                        let ch = ddabs_bus::key_chunks(s.key_expr().as_str(), &prefix);
                        if let Some(id) = ch.first().filter(|id| keys::valid_chunk(id)) {
                            v.push((
                                id.to_string(),
                                ch[1..].iter().map(|c| c.to_string()).collect(),
                            ));
                        }
                    }
                }
            }
            v
        });
        found.retain(|(id, _)| setup.sim.as_ref().is_none_or(|s| s == id));
        found.sort();
        found.dedup();
        if !found.is_empty() {
            break found;
        }
        if start.elapsed() > setup.wait {
            bail!(
                "no simulator of model `{}`{} is on the bus after {} s",
                setup.model,
                setup
                    .sim
                    .as_ref()
                    .map(|s| format!(" with id `{s}`"))
                    .unwrap_or_default(),
                setup.wait.as_secs()
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    Ok(tokens
        .into_iter()
        .map(|(id, rest)| {
            let ask = |bytes: Vec<u8>| -> Result<Vec<u8>, String> {
                rt.block_on(ddabs_bus::query(
                    &session,
                    &keys::sim(RUN, &setup.model, &id),
                    bytes,
                    QUERY,
                ))
                .map_err(|e| e.to_string())?
                .ok_or_else(|| format!("no answer within {} s", QUERY.as_secs()))
            };
            // the same simulator under a key with a wildcard: no worker's query
            let wild = format!("{}/*/sim/{}/{id}", keys::ROOT, setup.model);
            let ask_wild = |bytes: Vec<u8>| -> Result<Vec<u8>, String> {
                rt.block_on(ddabs_bus::query(&session, &wild, bytes, QUERY))
                    .map_err(|e| e.to_string())?
                    .ok_or_else(|| format!("no answer within {} s", QUERY.as_secs()))
            };
            Report {
                checks: check_one(setup, &rest, &ask, &ask_wild),
                sim: id,
            }
        })
        .collect())
}

/// A check's result as a [`Check`].
/// The sections of docs/protocol.md the checks prove.
const TOKEN: &str = "Key expressions (the liveliness token)";
const SETUP: &str = "Simulator setup (the `Info` handshake)";
const REQUESTS: &str = "Simulator rules (`Points`, `Keyed`)";
const DIMENSIONS: &str = "Simulator rules (Dimensions)";
const REFUSED: &str = "Simulator rules (Refused requests)";
const MALFORMED: &str = "Encoding; Simulator rules (Another version, or no message)";
const REPLY: &str = "Simulator rules (The reply)";

/// The rule a check proves, from its name.
fn rule_of(name: &str) -> &'static str {
    if name.starts_with("liveliness") {
        TOKEN
    } else if name.starts_with("Info") {
        SETUP
    } else if name.starts_with("Points") || name.starts_with("Keyed") {
        REQUESTS
    } else if name.contains("dimension") || name.contains("multiple of n") {
        DIMENSIONS
    } else if name.contains("version") || name.contains("no message") {
        MALFORMED
    } else {
        REPLY
    }
}

fn check(name: impl Into<String>, r: Result<String, String>) -> Check {
    let name = name.into();
    checked(rule_of(&name), name, r)
}

/// A check of the rule `rule`.
fn checked(rule: &str, name: impl Into<String>, r: Result<String, String>) -> Check {
    // a peer's text is shown without its control characters (an error reply's raw bytes)
    let clean = |t: String| t.chars().filter(|c| !c.is_control()).collect::<String>();
    Check {
        rule: rule.to_string(),
        check: name.into(),
        ok: r.is_ok(),
        detail: clean(r.unwrap_or_else(|e| e)),
    }
}

/// The checks of one simulator whose token ends in `token` (version, threads), asked through `ask`:
/// the token, the handshake, then (once the handshake says what it serves) the requests it must
/// answer and those it must refuse. A failed token or handshake ends the checks.
fn check_one(
    setup: &Setup,
    token: &[String],
    ask: &dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>,
    ask_wild: &dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>,
) -> Vec<Check> {
    let mut out = vec![check("liveliness token", check_token(token))];
    if !out[0].ok {
        return out;
    }
    let (handshake, served) = check_info(setup, ask);
    out.push(handshake);
    let Some(served) = served else {
        return out;
    };
    let p = Probe {
        setup,
        ask,
        n: served.state_dim as usize,
        m: served.input_dim as usize,
        nw: served.dist_dim as usize,
    };
    out.push(check(
        "Info of another model is refused",
        refused(
            ask,
            &SimRequest::Info(SimInfo {
                model: format!("not-{}", setup.model),
                ..wanted(setup)
            }),
        ),
    ));
    out.extend(check_points(&p));
    out.push(check_keyed(&p, 0));
    if p.nw > 0 {
        out.push(check_keyed(&p, p.nw));
    }
    out.extend(check_refusals(&p));
    out.extend(check_setup_refusals(&p, Other::Tau));
    out.extend(check_setup_refusals(&p, Other::Options));
    out.extend(check_silent_points(&p));
    out.push(check_version(&p, protocol::PROTOCOL_VERSION + 1));
    out.push(check(
        "refuses bytes that are no message (no ddabs version prefix)",
        check_garbage(ask),
    ));
    out.extend(check_malformed(&p));
    out.push(checked(
        REPLY,
        "answers a query under a wildcard key with an error reply",
        check_wildcard(&p, ask_wild),
    ));
    out.push(check(
        "still answers after the refusals",
        p.successors(&p.points(2, true), 2)
            .map(|_| "yes".to_string()),
    ));
    out
}

/// The liveliness token's version and thread count.
fn check_token(token: &[String]) -> Result<String, String> {
    let version = protocol::PROTOCOL_VERSION.to_string();
    match token {
        [v, threads] if *v == version => match threads.parse::<usize>() {
            Ok(t) if t >= 1 => Ok(format!("protocol version {v}, {t} threads declared")),
            _ => Err(format!(
                "declares {threads:?} threads: not a positive count"
            )),
        },
        [v] if *v == version => Ok(format!(
            "protocol version {v}, no threads declared (counted as 1)"
        )),
        [v, ..] => Err(format!(
            "its token says protocol version {v}; this ddabs speaks version {version}"
        )),
        [] => Err("its token carries no protocol version".into()),
    }
}

/// The handshake sim-check asks for: the run's model, τ and options (the dimensions asked for
/// are placeholders; a simulator answers with its own).
fn wanted(setup: &Setup) -> SimInfo {
    SimInfo {
        model: setup.model.clone(),
        state_dim: 1,
        input_dim: 0,
        dist_dim: 0,
        tau: setup.tau,
        options: setup.options.clone(),
    }
}

/// The `Info` handshake: what the simulator serves, which must be the model, τ and options
/// asked for (`None` when it is not).
fn check_info(
    setup: &Setup,
    ask: &dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>,
) -> (Check, Option<SimInfo>) {
    let want = wanted(setup);
    let served = reply(ask, &SimRequest::Info(want.clone())).and_then(|r| match r {
        SimReply::Info(s) => Ok(s),
        SimReply::Error(e) => Err(format!("refused the setup: {e}")),
        SimReply::Successors(_) => Err("answered Info with successors".into()),
    });
    let s = match served {
        Ok(s) => s,
        Err(e) => return (check("Info handshake", Err(e)), None),
    };
    let mut wrong = Vec::new();
    if s.model != want.model {
        wrong.push(format!("model `{}`", s.model));
    }
    if s.tau.to_bits() != want.tau.to_bits() {
        wrong.push(format!("tau = {} (asked tau = {})", s.tau, want.tau));
    }
    if s.options != want.options {
        wrong.push(format!("options {} (asked {})", s.options, want.options));
    }
    let detail = format!(
        "serves n = {}, m = {}, n_w = {}, tau = {}, options {}",
        s.state_dim, s.input_dim, s.dist_dim, s.tau, s.options
    );
    if wrong.is_empty() {
        (check("Info handshake", Ok(detail)), Some(s))
    } else {
        let e = format!(
            "{detail}: answers with {} instead of what was asked",
            wrong.join(", ")
        );
        (check("Info handshake", Err(e)), None)
    }
}

/// A simulator that passed the handshake, with the dimensions it serves.
struct Probe<'a> {
    setup: &'a Setup,
    ask: &'a dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>,
    n: usize,
    m: usize,
    nw: usize,
}

impl Probe<'_> {
    /// `k` points of the generator in [-1, 1]^(n + n_w), with or without their disturbance.
    fn points(&self, k: usize, with_w: bool) -> SimRequest {
        let (n, d) = (self.n, self.n + self.nw);
        let mut p = vec![0.0; d];
        let (lo, hi) = (vec![-1.0; d], vec![1.0; d]);
        let (mut xs, mut ws) = (Vec::new(), Vec::new());
        for i in 0..k {
            let key = ddabs_common::rng::key_raw(42, 9, 1, 0, i as u64);
            ddabs_common::rng::point_in_box(key, &lo, &hi, &mut p);
            xs.extend_from_slice(&p[..n]);
            if with_w {
                ws.extend_from_slice(&p[n..]);
            }
        }
        self.explicit(xs, vec![0.0; k * self.m], ws)
    }

    /// A `Points` request under the setup's τ and options.
    fn explicit(&self, xs: Vec<f64>, us: Vec<f64>, ws: Vec<f64>) -> SimRequest {
        SimRequest::Points {
            tau: self.setup.tau,
            options: self.setup.options.clone(),
            xs,
            us,
            ws,
        }
    }

    /// The successors of `req`, which must be `k` points of dimension n.
    /// A keyed request of one block of `count` generated points (no extra), with disturbance.
    fn keyed_request(&self, count: u64) -> SimRequest {
        let d = self.n + self.nw;
        SimRequest::Keyed {
            tau: self.setup.tau,
            options: self.setup.options.clone(),
            seed: 42,
            n: self.n as u32,
            blocks: vec![KeyedBlock {
                stream: 1,
                cell: 3,
                input: 0,
                start: 0,
                count,
                lo: vec![-1.0; d],
                hi: vec![1.0; d],
                u: vec![0.0; self.m],
                extra: Vec::new(),
            }],
        }
    }

    fn successors(&self, req: &SimRequest, k: usize) -> Result<Vec<f64>, String> {
        let n = self.n;
        match reply(self.ask, req)? {
            SimReply::Successors(v) if v.len() == k * n => Ok(v),
            SimReply::Successors(v) => Err(format!(
                "{} values for {k} points of dimension {n} ({} expected)",
                v.len(),
                k * n
            )),
            SimReply::Error(e) => Err(format!("refused: {e}")),
            SimReply::Info(_) => Err("answered with its description".into()),
        }
    }
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The `Points` a simulator must answer: a batch, the same batch again (the same bits), an empty
/// and a large batch, and without disturbance the successors of w = 0.
fn check_points(p: &Probe) -> Vec<Check> {
    let mut out = Vec::new();
    let first = p.successors(&p.points(5, true), 5);
    out.push(check(
        "Points",
        first
            .as_ref()
            .map(|v| {
                let finite = v.iter().filter(|x| x.is_finite()).count();
                format!(
                    "5 points in [-1, 1]^{}: {} successor values, {finite} finite",
                    p.n + p.nw,
                    v.len()
                )
            })
            .map_err(Clone::clone),
    ));
    if let Ok(a) = &first {
        out.push(check(
            "Points asked twice give the same bits",
            p.successors(&p.points(5, true), 5).and_then(|b| {
                if bits(a) == bits(&b) {
                    Ok("identical".into())
                } else {
                    Err("the second answer differs: the simulator is not deterministic".into())
                }
            }),
        ));
    }
    out.push(check(
        "Points, empty batch",
        p.successors(&p.points(0, true), 0)
            .map(|_| "no successors, as asked".into()),
    ));
    let large = p.setup.large;
    out.push(check(
        format!("Points, large batch ({large} points)"),
        p.successors(&p.points(large, true), large)
            .map(|v| format!("{} successor values", v.len())),
    ));
    if p.nw > 0 {
        // a run without [disturbance] sends no disturbance: w = 0
        out.push(check(
            "Points without disturbance (n_w = 0: w = 0)",
            p.successors(&p.points(5, false), 5).and_then(|a| {
                let zero = match p.points(5, true) {
                    SimRequest::Points { xs, us, .. } => p.explicit(xs, us, vec![0.0; 5 * p.nw]),
                    other => other,
                };
                let b = p.successors(&zero, 5)?;
                if bits(&a) == bits(&b) {
                    Ok("the successors of w = 0".into())
                } else {
                    Err("differ from the successors with w = 0 given explicitly".into())
                }
            }),
        ));
    }
    out
}

/// A keyed block (with `dw` disturbance coordinates): the successors of the generator's points,
/// checked against `Points` of the points this side regenerates.
fn check_keyed(p: &Probe, dw: usize) -> Check {
    let (n, m) = (p.n, p.m);
    let d = n + dw;
    let mut extra = vec![0.25; d];
    extra[..n].iter_mut().for_each(|v| *v = 0.5);
    let block = KeyedBlock {
        stream: 1,
        cell: 7,
        input: 1,
        start: 3,
        count: 6,
        lo: vec![-1.0; d],
        hi: vec![1.0; d],
        u: vec![0.0; m],
        extra,
    };
    let (xs, ws) = ddabs_sim_adapters::node::keyed_points(42, &block, n);
    let k = xs.len() / n;
    let name = if dw > 0 {
        "Keyed with disturbance"
    } else {
        "Keyed without disturbance (n_w = 0)"
    };
    let req = SimRequest::Keyed {
        tau: p.setup.tau,
        options: p.setup.options.clone(),
        seed: 42,
        n: n as u32,
        blocks: vec![block],
    };
    let ws = if dw > 0 { ws } else { vec![0.0; k * p.nw] };
    let explicit = p.explicit(xs, vec![0.0; k * m], ws);
    let r = p.successors(&req, k).and_then(|a| {
        let b = p.successors(&explicit, k)?;
        if bits(&a) == bits(&b) {
            Ok(format!(
                "{k} successors, those of the generator's points (docs/protocol.md, \"Sample generator\")"
            ))
        } else {
            Err("the successors differ from those of the points the sample generator gives: check mix, key, word and unit against the document's test vectors".into())
        }
    });
    check(name, r)
}

/// The requests of wrong dimensions a simulator must refuse.
fn check_refusals(p: &Probe) -> Vec<Check> {
    let (n, m, nw) = (p.n, p.m, p.nw);
    let must_refuse =
        |what: &str, req: SimRequest| check(format!("refuses {what}"), refused(p.ask, &req));
    vec![
        must_refuse(
            "Points whose states are not a multiple of n",
            p.explicit(vec![0.0; 2 * n + 1], vec![0.0; 2 * m], vec![0.0; 2 * nw]),
        ),
        must_refuse(
            "Points of another disturbance dimension",
            p.explicit(vec![0.0; 2 * n], vec![0.0; 2 * m], vec![0.0; 2 * (nw + 1)]),
        ),
        must_refuse(
            "Keyed of another state dimension",
            SimRequest::Keyed {
                tau: p.setup.tau,
                options: p.setup.options.clone(),
                seed: 1,
                n: n as u32 + 1,
                blocks: vec![KeyedBlock {
                    stream: 1,
                    cell: 0,
                    input: 0,
                    start: 0,
                    count: 2,
                    lo: vec![-1.0; n + 1 + nw],
                    hi: vec![1.0; n + 1 + nw],
                    u: vec![0.0; m],
                    extra: Vec::new(),
                }],
            },
        ),
    ]
}

/// A request of protocol version `v` must be refused.
fn check_version(p: &Probe, v: u32) -> Check {
    let bytes = protocol::encode_with_version(&p.points(1, true), v);
    let r = match (p.ask)(bytes) {
        // a reply in our version refusing it, or a Zenoh error reply: both are refusals
        Err(e) if e.contains("error reply") => Ok(format!("an error reply: {e}")),
        Err(e) => Err(e),
        Ok(b) => match protocol::decode::<SimReply>(&b, "sim-check", "simulator") {
            Ok(SimReply::Error(e)) => Ok(format!("refused: {e}")),
            Ok(_) => Err(format!("answered a request of protocol version {v}")),
            Err(e) => Err(format!("answered with {e}")),
        },
    };
    check(format!("refuses a request of protocol version {v}"), r)
}

/// Bytes that are no message must be refused.
fn check_garbage(ask: &dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>) -> Result<String, String> {
    match ask(b"not a ddabs message".to_vec()) {
        Err(e) if e.contains("error reply") => Ok(format!("an error reply: {e}")),
        Err(e) => Err(e),
        Ok(b) => match protocol::decode::<SimReply>(&b, "sim-check", "simulator") {
            Ok(SimReply::Error(e)) => Ok(format!("refused: {e}")),
            Ok(_) => Err("answered bytes that are no message as if they were one".into()),
            Err(e) => Err(format!("answered with {e}")),
        },
    }
}

/// Sends `req` and decodes the reply (of this protocol version).
/// Which part of the setup a check asks another value of.
#[derive(Clone, Copy)]
enum Other {
    Tau,
    Options,
}

/// Another τ (twice the setup's) or options no model has: `Info` with it must be answered with
/// it (the simulator serves it) or refused (an `Info` of what it serves instead, or `Error`);
/// `Points` and `Keyed` with it must then be served, or refused, alike. A simulator that serves
/// two τ must simulate with the one asked (its successors differ).
fn check_setup_refusals(p: &Probe, other: Other) -> Vec<Check> {
    let setup = p.setup;
    let (tau, options, what) = match other {
        Other::Tau => (setup.tau * 2.0, setup.options.clone(), "another tau"),
        Other::Options => (
            setup.tau,
            "{ ddabs-sim-check-unknown = 1 }".to_string(),
            "other options",
        ),
    };
    let asked = SimInfo {
        tau,
        options: options.clone(),
        ..wanted(setup)
    };
    let serves = match reply(p.ask, &SimRequest::Info(asked)) {
        Ok(SimReply::Info(s)) => Ok(s.tau.to_bits() == tau.to_bits() && s.options == options),
        Ok(SimReply::Error(_)) => Ok(false),
        Ok(SimReply::Successors(_)) => Err("answered Info with successors".to_string()),
        Err(e) if e.contains("error reply") => Ok(false),
        Err(e) => Err(e),
    };
    let mut out = vec![checked(
        SETUP,
        format!("Info with {what}"),
        serves.clone().map(|s| {
            if s {
                format!("serves it (tau = {tau}, options {options})")
            } else {
                format!("does not serve it (tau = {tau}, options {options})")
            }
        }),
    )];
    let Ok(serves) = serves else {
        return out;
    };
    let k = 3;
    let (points, keyed) = (p.points(k, true), p.keyed_request(k as u64));
    let with = |r: SimRequest| match r {
        SimRequest::Points { xs, us, ws, .. } => SimRequest::Points {
            tau,
            options: options.clone(),
            xs,
            us,
            ws,
        },
        SimRequest::Keyed {
            seed, n, blocks, ..
        } => SimRequest::Keyed {
            tau,
            options: options.clone(),
            seed,
            n,
            blocks,
        },
        other => other,
    };
    for (kind, req) in [("Points", points), ("Keyed", keyed)] {
        let asked = with(req.clone());
        let r = if serves {
            p.successors(&asked, k).and_then(|a| match other {
                Other::Tau => {
                    let b = p.successors(&req, k)?;
                    if bits(&a) != bits(&b) {
                        Ok("served, with the tau asked".to_string())
                    } else {
                        Err(format!("the successors under tau = {tau} equal those under tau = {}: a simulator that ignores the request's tau must serve one tau only (and say so in Info)", setup.tau))
                    }
                }
                Other::Options => Ok("served".to_string()),
            })
        } else {
            refused(p.ask, &asked)
        };
        let name = if serves {
            format!("{kind} with {what}, which it serves")
        } else {
            format!("{kind} with {what}, which it does not serve, is refused")
        };
        out.push(checked(SETUP, name, r));
    }
    out
}

/// The requests docs/protocol.md ("Refused requests") decides must be refused.
fn check_silent_points(p: &Probe) -> Vec<Check> {
    let block = |f: &dyn Fn(&mut KeyedBlock)| {
        let mut r = p.keyed_request(2);
        if let SimRequest::Keyed { blocks, .. } = &mut r {
            f(&mut blocks[0]);
        }
        r
    };
    let mut out = vec![
        (
            "a keyed block whose lo is above its hi",
            block(&|b| {
                b.lo[0] = 0.5;
                b.hi[0] = -0.5;
            }),
        ),
        (
            "a keyed block whose start + count is beyond u64",
            block(&|b| b.start = u64::MAX),
        ),
        (
            "a keyed block with a non-finite bound",
            block(&|b| b.hi[0] = f64::INFINITY),
        ),
        ("Points with a non-finite state", {
            let mut r = p.points(2, true);
            if let SimRequest::Points { xs, .. } = &mut r {
                xs[0] = f64::NAN;
            }
            r
        }),
        (
            "a keyed request whose reply would pass the message limit",
            block(&|b| {
                b.count = (protocol::MAX_MESSAGE as u64 - 16) / (8 * p.n as u64) + 1;
                b.extra.clear();
            }),
        ),
    ];
    // blocks of two sample dimensions in one request: n + n_w and n (a simulator with n_w = 0
    // sees n and n + 1, which is also wrong)
    let mut mixed = p.keyed_request(2);
    if let SimRequest::Keyed { blocks, .. } = &mut mixed {
        let mut other = blocks[0].clone();
        let d = if p.nw > 0 { p.n } else { p.n + 1 };
        other.lo.truncate(p.n);
        other.lo.resize(d, -1.0);
        other.hi.truncate(p.n);
        other.hi.resize(d, 1.0);
        other.extra.clear();
        blocks.push(other);
    }
    out.push((
        "keyed blocks of two sample dimensions in one request",
        mixed,
    ));
    out.into_iter()
        .map(|(what, req)| checked(REFUSED, format!("refuses {what}"), refused(p.ask, &req)))
        .collect()
}

/// Payloads of the right version that are no message: an unknown variant, trailing bytes, a
/// truncated message, and a payload shorter than the version prefix.
fn check_malformed(p: &Probe) -> Vec<Check> {
    let good = protocol::encode(&p.points(2, true));
    let mut unknown = protocol::PROTOCOL_VERSION.to_le_bytes().to_vec();
    unknown.extend(9u32.to_le_bytes());
    let mut trailing = good.clone();
    trailing.push(0);
    let truncated = good[..good.len() - 4].to_vec();
    [
        ("an unknown request variant (9)", unknown),
        ("a request with a trailing byte", trailing),
        ("a truncated request", truncated),
        ("a payload shorter than the version prefix", vec![4, 0]),
    ]
    .into_iter()
    .map(|(what, bytes)| {
        checked(
            MALFORMED,
            format!("refuses {what}"),
            refused_bytes(p.ask, bytes, "a malformed message"),
        )
    })
    .collect()
}

/// A query whose key holds a wildcard gets an error reply, or an `Error` message.
fn check_wildcard(
    p: &Probe,
    ask_wild: &dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>,
) -> Result<String, String> {
    refused_bytes(
        ask_wild,
        protocol::encode(&p.points(1, true)),
        "a query under a wildcard key",
    )
}

/// `bytes` must be refused: an error reply, or `Error` in our version.
fn refused_bytes(
    ask: &dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>,
    bytes: Vec<u8>,
    what: &str,
) -> Result<String, String> {
    match ask(bytes) {
        Err(e) if e.contains("error reply") => Ok(format!("an error reply: {e}")),
        Err(e) => Err(e),
        Ok(b) => match protocol::decode::<SimReply>(&b, "sim-check", "simulator") {
            Ok(SimReply::Error(e)) => Ok(format!("refused: {e}")),
            Ok(_) => Err(format!("answered {what} as if it were a request")),
            Err(e) => Err(format!("answered with {e}")),
        },
    }
}

fn reply(
    ask: &dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>,
    req: &SimRequest,
) -> Result<SimReply, String> {
    let b = ask(protocol::encode(req))?;
    protocol::decode_sim_reply(&b, "sim-check", "simulator").map_err(|e| e.to_string())
}

/// `Ok` when the simulator refuses `req` (an `Error` reply, or a Zenoh error reply).
fn refused(
    ask: &dyn Fn(Vec<u8>) -> Result<Vec<u8>, String>,
    req: &SimRequest,
) -> Result<String, String> {
    match ask(protocol::encode(req)) {
        Err(e) if e.contains("error reply") => Ok(format!("an error reply: {e}")),
        Err(e) => Err(e),
        Ok(b) => match protocol::decode_sim_reply(&b, "sim-check", "simulator") {
            Ok(SimReply::Error(e)) => Ok(format!("refused: {e}")),
            Ok(SimReply::Successors(v)) => Err(format!(
                "answered with {} successor values instead of refusing",
                v.len()
            )),
            Ok(SimReply::Info(_)) => {
                Err("answered with its description instead of refusing".into())
            }
            Err(e) => Err(format!("answered with {e}")),
        },
    }
}
