//! `ddabs simulate`: one closed loop of a run's controller against the built-in simulator, at the
//! sampling instants, with a CSV trace and whether (and when) the specification was met.
//!
//! Each step: the state's cell; in the winning domain the listed input whose post promises the
//! quickest progress (reach controllers list only progress-making inputs, so any listed one may
//! be applied; this one takes the fewest steps the abstraction promises); with
//! `--hold-input U`, inside the target (where a reach controller has nothing to say) the last
//! input applied is kept (U before any), the paper's power-system protocol.

use crate::pipeline::output::read_abstraction;
use anyhow::{bail, Context, Result};
use ddabs_common::rng::{self, Stream};
use ddabs_common::spec::ClosedLoop as Run;
pub use ddabs_common::spec::LtlTrace;
use serde::Serialize;
use std::io::Write;
use std::path::Path;

/// The disturbance of a closed loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Disturbance {
    /// w = 0.
    Zero,
    /// w = w̄ throughout (the upper corner of W).
    Max,
    /// Uniform in W, drawn anew each step.
    Random,
}

/// What a closed loop did.
#[derive(Clone, Debug, Serialize)]
pub struct Outcome {
    /// Steps simulated.
    pub steps: u64,
    /// Sampling time.
    pub tau: f64,
    /// Whether the specification was met over the trace.
    pub met: bool,
    /// In words.
    pub verdict: String,
    /// First step at which the state lay in the target (reach-type specifications).
    pub reached_at: Option<u64>,
    /// First step at which the state lay in the avoid set.
    pub avoided_failed_at: Option<u64>,
    /// First step at which the state was outside the controller's winning domain (and not in
    /// the target).
    pub left_winning_at: Option<u64>,
    /// Whether the state was in the target at the last step.
    pub ends_in_target: bool,
    /// LTL: the automaton's transitions of priority 1 (bad) and 2 (good) over the trace, and
    /// the step of the last good one; the step at which the specification was met (an
    /// accept-all automaton state reached) or broken (the rejecting one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ltl: Option<LtlTrace>,
}

/// Among the inputs `listed` for cell `c`, the one whose post's worst value (steps to the target)
/// is smallest, for reach-type games (the quickest promised progress); the first listed one
/// otherwise.
fn fastest(
    f: &crate::pipeline::output::AbstractionFile,
    c: usize,
    listed: &[usize],
) -> Option<usize> {
    let first = *listed.first()?;
    if f.game.value.is_empty() {
        return Some(first);
    }
    let g = &f.state_grid;
    let n_u = f.abstraction.n_u;
    let worst = |u: usize| -> u32 {
        let (lo, hi) = f.abstraction.post(c * n_u + u);
        let mut idx = lo.to_vec();
        let mut w = 0u32;
        loop {
            w = w.max(f.game.value[g.id(&idx)]);
            let mut k = 0;
            loop {
                if k == idx.len() {
                    return w;
                }
                if idx[k] < hi[k] {
                    idx[k] += 1;
                    break;
                }
                idx[k] = lo[k];
                k += 1;
            }
        }
    };
    listed.iter().copied().min_by_key(|&u| (worst(u), u))
}

/// A closed loop to run: from where, how long, under which disturbance.
pub struct ClosedLoop<'a> {
    /// The initial state.
    pub x0: &'a [f64],
    /// Sampling instants to simulate.
    pub steps: u64,
    /// The disturbance: zero, extreme or random.
    pub disturbance: Disturbance,
    /// Seed of the random disturbance and of the choice among allowed inputs.
    pub seed: u64,
    /// Inside the target keep the last input applied (this one before any): the paper's
    /// power-system protocol.
    pub hold_input: Option<&'a [f64]>,
}

/// Runs the closed loop `cl` of the run in `dir`, through the built-in simulator or (with
/// `bus`) a simulator on the bus; writes the trace to `out` (CSV:
/// `step,t,x_..,u_..,w_..,cell,winning,in_target,in_avoid`; an LTL run also `automaton_state` and
/// one `in_<p>` column per proposition `p`, 1 where the state lies in its set).
pub fn simulate(
    dir: &Path,
    cl: &ClosedLoop,
    out: &Path,
    bus: Option<&ddabs_bus::BusOptions>,
) -> Result<Outcome> {
    let ClosedLoop {
        x0,
        steps,
        disturbance,
        seed,
        hold_input,
    } = *cl;
    let text = std::fs::read_to_string(dir.join("config.toml"))
        .with_context(|| format!("reading {}", dir.join("config.toml").display()))?;
    let r = crate::pipeline::model::parse_in(&text, dir).context("the run's configuration")?;
    let f = read_abstraction(&dir.join("abstraction.bin"))?;
    let (sim, info, w_bar) = simulator_of(&r, bus)?;
    let g = &f.state_grid;
    let n = g.dim();
    check_args(x0, hold_input, &f)?;
    let ltl = r.spec.ltl();
    // a recurrence game with several targets: one mode per target, advanced where the
    // controller says (controller.json)
    let modes = f.game.controller.allowed.len();
    let mut mode = 0usize;
    let mut rounds: Vec<u64> = Vec::new();
    // LTL: the letter of a state is its membership in the labels' sets; the automaton's state
    // selects the controller's mode
    let letter = |x: &[f64]| ltl.map_or(0, |l| l.letter(x));
    let rejecting = ltl.map(|l| l.dfa.rejecting()).unwrap_or_default();
    let done = ltl.map(|l| l.dfa.accepts_all()).unwrap_or_default();
    let mut q = 0usize;
    let spec = &r.spec;
    let goal = spec.goal().map(|g| g.set);
    let mut w_file = std::io::BufWriter::new(
        std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?,
    );
    let head = header(n, f.input_grid.dim(), w_bar.len(), ltl);
    writeln!(w_file, "{}", head.join(","))?;
    let mut x = x0.to_vec();
    let mut last_u: Option<Vec<f64>> = hold_input.map(|u| u.to_vec());
    let mut o = Outcome::start(info.tau, ltl.is_some());
    let mut stuck = None;
    for s in 0..=steps {
        let cell = g.cell_of(&x);
        let sigma = letter(&x);
        // LTL: "in the target" is "the specification is met once this letter is read"
        let q_next = ltl.map(|l| l.dfa.step(q, sigma));
        let in_t = match (ltl, q_next) {
            (Some(_), Some(t)) => done[t],
            _ => goal.is_some_and(|t| t.contains(&x)),
        };
        let in_a = spec
            .avoid()
            .is_some_and(|a| !a.is_empty() && a.contains(&x));
        let winning = match ltl {
            // a winning product state has inputs in its mode (or has met the specification)
            Some(_) => cell.is_some_and(|c| in_t || !f.game.controller.inputs(q, c).is_empty()),
            None => cell.map(|c| f.game.winning[c]).unwrap_or(false),
        };
        if in_t && o.reached_at.is_none() {
            o.reached_at = Some(s);
        }
        if in_a && o.avoided_failed_at.is_none() {
            o.avoided_failed_at = Some(s);
        }
        if !winning && !in_t && o.left_winning_at.is_none() {
            o.left_winning_at = Some(s);
        }
        o.ends_in_target = in_t;
        // the input: the controller's where it has one; inside the target with --hold-input the
        // last one applied
        let mode_now = if ltl.is_some() { q } else { mode };
        let u = input_at(
            &f,
            cell,
            mode_now,
            ltl.is_some(),
            in_t,
            hold_input.is_some(),
            &last_u,
        );
        let w = disturbance_at(disturbance, &w_bar, seed, s);
        let flags = [winning, in_t, in_a];
        let row = row(
            s,
            info.tau,
            &x,
            u.as_deref(),
            f.input_grid.dim(),
            &w,
            cell,
            flags,
            ltl.map(|l| (q, sigma, l.dfa.props.len())),
        );
        writeln!(w_file, "{}", row.join(","))?;
        o.steps = s;
        if let (Some(l), Some(t), Some(tr)) = (ltl, q_next, o.ltl.as_mut()) {
            if trace_ltl(tr, l, (q, sigma, t), s, (&done, &rejecting)) {
                break;
            }
        }
        if s == steps {
            break;
        }
        let Some(u) = u else {
            if !(in_t && spec.kind().met_in_target()) {
                stuck = Some(s);
            }
            break; // reach-avoid met (no input needed), or no controller here
        };
        if let Some(t) = q_next {
            q = t;
        }
        if ltl.is_none() && modes > 1 {
            if let Some(c) = cell {
                if f.game.controller.advance.get(mode).is_some_and(|a| a[c]) {
                    mode = (mode + 1) % modes;
                    if mode == 0 {
                        rounds.push(s);
                    }
                }
            }
        }
        let mut y = vec![0.0f64; n];
        sim.simulate(&x, &u, &w, &mut y)?;
        if y.iter().any(|v| !v.is_finite()) {
            bail!("step {s}: the simulator returned a non-finite successor {y:?} of {x:?}");
        }
        last_u = Some(u);
        x = y;
    }
    w_file.flush()?;
    judge(&r.spec, &mut o, (&rounds, modes), stuck);
    Ok(o)
}

/// The objective's verdict on the closed loop `o` (with the recurrence rounds and modes), and
/// a loop whose controller had no input at step `stuck` fails whatever the objective says.
fn judge(
    spec: &ddabs_common::config::Spec,
    o: &mut Outcome,
    (rounds, modes): (&[u64], usize),
    stuck: Option<u64>,
) {
    let run = Run {
        steps: o.steps,
        reached_at: o.reached_at,
        avoided_failed_at: o.avoided_failed_at,
        left_winning_at: o.left_winning_at,
        ends_in_target: o.ends_in_target,
        ltl: o.ltl.as_ref(),
        rounds,
        modes,
    };
    (o.met, o.verdict) = spec.judge(&run, o.tau);
    if let Some(s) = stuck {
        o.met = false;
        o.verdict = format!(
            "{}; the controller had no input at step {s} (state outside its winning domain)",
            o.verdict
        );
    }
}

/// The input of a step: the controller's for `cell` in `mode` (the first listed for LTL, the
/// quickest for reach-type games), or, with `--hold-input`, the last one applied inside the
/// target or where the controller has none; `None`: no input here.
fn input_at(
    f: &crate::pipeline::output::AbstractionFile,
    cell: Option<usize>,
    mode: usize,
    ltl: bool,
    in_target: bool,
    hold: bool,
    last_u: &Option<Vec<f64>>,
) -> Option<Vec<f64>> {
    let listed = cell
        .map(|c| f.game.controller.inputs(mode, c))
        .unwrap_or_default();
    let best = if ltl {
        listed.first().copied()
    } else {
        cell.and_then(|c| fastest(f, c, &listed))
    };
    match (best.as_ref(), in_target, last_u) {
        (_, true, Some(h)) if hold => Some(h.clone()),
        (Some(&ui), _, _) => Some(f.input_grid.center_vec(ui)),
        (None, _, Some(h)) if hold => Some(h.clone()),
        _ => None,
    }
}

impl Outcome {
    /// Before the first step.
    fn start(tau: f64, ltl: bool) -> Outcome {
        Outcome {
            steps: 0,
            tau,
            met: false,
            verdict: String::new(),
            reached_at: None,
            avoided_failed_at: None,
            left_winning_at: None,
            ends_in_target: false,
            ltl: ltl.then(LtlTrace::default),
        }
    }
}

/// One line of the trajectory file (as [`header`]): an empty input where the controller has
/// none; for LTL the automaton's state `q` and the letter's `props` bits.
#[allow(clippy::too_many_arguments)]
fn row(
    s: u64,
    tau: f64,
    x: &[f64],
    u: Option<&[f64]>,
    m: usize,
    w: &[f64],
    cell: Option<usize>,
    flags: [bool; 3],
    ltl: Option<(usize, u64, usize)>,
) -> Vec<String> {
    let mut row = vec![s.to_string(), format!("{}", s as f64 * tau)];
    row.extend(x.iter().map(|v| format!("{v}")));
    match u {
        Some(u) => row.extend(u.iter().map(|v| format!("{v}"))),
        None => row.extend((0..m).map(|_| String::new())),
    }
    row.extend(w.iter().map(|v| format!("{v}")));
    row.push(cell.map(|c| c.to_string()).unwrap_or_default());
    row.extend(flags.map(|b| (b as u8).to_string()));
    if let Some((q, sigma, props)) = ltl {
        row.push(q.to_string());
        row.extend((0..props).map(|i| ((sigma >> i) & 1).to_string()));
    }
    row
}

/// The run's simulator: on the bus when `bus` is given, else its built-in model; with what it is
/// and w̄.
fn simulator_of(
    r: &ddabs_common::config::Resolved,
    bus: Option<&ddabs_bus::BusOptions>,
) -> Result<(
    std::sync::Arc<dyn ddabs_sim_adapters::Simulator>,
    ddabs_sim_adapters::SystemInfo,
    Vec<f64>,
)> {
    let (model, info, w_bar) = crate::pipeline::model::model_for(r)?;
    let sim: std::sync::Arc<dyn ddabs_sim_adapters::Simulator> = match (bus, model) {
        (Some(opts), _) => std::sync::Arc::new(BusSimulator::connect(
            opts,
            &r.config.system.simulator,
            info.clone(),
            ddabs_common::protocol::canonical_options(&r.config.system.options),
            std::time::Duration::from_secs(30),
            "ddabs simulate",
        )?),
        (None, Some(m)) => m.sim,
        (None, None) => bail!(
            "`{}` is not a built-in simulator: serve it on the bus and give --connect",
            r.config.system.simulator
        ),
    };
    Ok((sim, info, w_bar))
}

/// `--from` and `--hold-input` against the run's dimensions.
fn check_args(
    x0: &[f64],
    hold_input: Option<&[f64]>,
    f: &crate::pipeline::output::AbstractionFile,
) -> Result<()> {
    let n = f.state_grid.dim();
    if x0.len() != n {
        bail!("--from has {} coordinates, the state has {n}", x0.len());
    }
    if let Some(u) = hold_input {
        if u.len() != f.input_grid.dim() {
            bail!(
                "--hold-input has {} coordinates, the input has {}",
                u.len(),
                f.input_grid.dim()
            );
        }
    }
    Ok(())
}

/// The trajectory file's header: step, time, state, input, disturbance, the cell and its flags,
/// and for LTL the automaton's state and one column per proposition.
fn header(
    n: usize,
    m: usize,
    n_w: usize,
    ltl: Option<&ddabs_common::config::LtlSpec>,
) -> Vec<String> {
    let mut head = vec!["step".to_string(), "t".to_string()];
    head.extend((0..n).map(|k| format!("x_{k}")));
    head.extend((0..m).map(|k| format!("u_{k}")));
    head.extend((0..n_w).map(|k| format!("w_{k}")));
    head.extend(["cell", "winning", "in_target", "in_avoid"].map(String::from));
    if let Some(l) = ltl {
        head.push("automaton_state".into());
        // one column per proposition: 1 where the state lies in its set
        for p in &l.dfa.props {
            let name = format!("in_{p}");
            head.push(if head.contains(&name) {
                format!("label_{p}")
            } else {
                name
            });
        }
    }
    head
}

/// One step of the LTL trace: the transition `(q, sigma, t)`'s priority counted, when the
/// specification was met or broken for good. Returns whether the closed loop is decided.
fn trace_ltl(
    tr: &mut LtlTrace,
    l: &ddabs_common::config::LtlSpec,
    (q, sigma, t): (usize, u64, usize),
    s: u64,
    (done, rejecting): (&[bool], &[bool]),
) -> bool {
    let letters = l.dfa.letters();
    let pr = l.dfa.priority[q * letters + sigma as usize];
    if pr == 1 {
        tr.bad += 1;
    } else if pr == 2 {
        tr.good += 1;
        tr.last_good_at = Some(s);
    }
    if done[t] && tr.met_at.is_none() {
        tr.met_at = Some(s);
    }
    if rejecting[t] && tr.broken_at.is_none() {
        tr.broken_at = Some(s);
    }
    tr.state = t;
    tr.met_at.is_some() || tr.broken_at.is_some()
}

/// The disturbance at step `s` of a closed loop: zero, the bound w̄, or uniform in W from `seed`.
fn disturbance_at(disturbance: Disturbance, w_bar: &[f64], seed: u64, s: u64) -> Vec<f64> {
    (0..w_bar.len())
        .map(|j| match disturbance {
            Disturbance::Zero => 0.0,
            Disturbance::Max => w_bar[j],
            Disturbance::Random => {
                let v = rng::unit(rng::word(
                    rng::key(seed, Stream::Falsify, 1 << 40, s, 0),
                    j as u64,
                ));
                (2.0 * v - 1.0) * w_bar[j]
            }
        })
        .collect()
}

/// A simulator on the bus as a [`ddabs_sim_adapters::Simulator`]: every batch is one `Points`
/// query to a live simulator of the model (`ddabs simulate --connect`). Replies are validated
/// (version, length); a failing simulator is an error naming it.
pub struct BusSimulator {
    rt: crate::bus::embedded::Rt,
    session: zenoh::Session,
    model: String,
    id: String,
    info: ddabs_sim_adapters::SystemInfo,
    options: String,
    /// Who asks, for messages (`ddabs simulate`, `ddabs plan`, `ddabs falsify`).
    us: &'static str,
}

impl BusSimulator {
    /// Joins the bus and picks a live simulator of `model` (waiting up to `wait`).
    pub fn connect(
        opts: &ddabs_bus::BusOptions,
        model: &str,
        info: ddabs_sim_adapters::SystemInfo,
        options: String,
        wait: std::time::Duration,
        us: &'static str,
    ) -> Result<BusSimulator> {
        use ddabs_common::protocol::keys;
        let rt = crate::bus::embedded::runtime()?;
        let session = rt
            .block_on(ddabs_bus::open(opts))
            .context("joining the bus")?;
        let prefix = format!("{}/live/sim/{model}", keys::ROOT);
        let start = std::time::Instant::now();
        let version = ddabs_common::protocol::PROTOCOL_VERSION.to_string();
        let mut others: Vec<(String, String)> = Vec::new();
        let id = loop {
            let found = rt.block_on(async {
                let mut ids = Vec::new();
                if let Ok(replies) = session
                    .liveliness()
                    .get(format!("{prefix}/**"))
                    .timeout(std::time::Duration::from_secs(2))
                    .await
                {
                    while let Ok(r) = replies.recv_async().await {
                        if let Ok(s) = r.result() {
                            let rest = s.key_expr().as_str().strip_prefix(&prefix).unwrap_or("");
                            let ch: Vec<&str> = rest.trim_start_matches('/').split('/').collect();
                            if (ch.len() == 2 || ch.len() == 3) && ch[1] == version {
                                ids.push(ch[0].to_string());
                            } else if ch.len() == 2 || ch.len() == 3 {
                                others.push((ch[0].to_string(), ch[1].to_string()));
                            }
                        }
                    }
                }
                ids.sort();
                ids.into_iter().next()
            });
            if let Some(id) = found {
                break id;
            }
            if start.elapsed() > wait {
                others.sort();
                others.dedup();
                if let Some((id, theirs)) = others.first() {
                    let older = theirs
                        .parse::<u32>()
                        .is_ok_and(|v| v < ddabs_common::protocol::PROTOCOL_VERSION);
                    bail!(
                        "simulator {id} of model `{model}` speaks protocol version {theirs}, this {us} speaks version {version}; upgrade the {}",
                        if older { "simulator" } else { us }
                    );
                }
                bail!("no simulator of model `{model}` speaking protocol version {version} is on the bus");
            }
            std::thread::sleep(std::time::Duration::from_millis(200));
        };
        let sim = BusSimulator {
            rt,
            session,
            model: model.to_string(),
            id,
            info,
            options,
            us,
        };
        sim.handshake()?;
        Ok(sim)
    }

    /// The `Info` handshake: the simulator must serve the run's dimensions, τ and options.
    fn handshake(&self) -> Result<()> {
        use ddabs_common::protocol::{self, keys, SimInfo, SimReply, SimRequest};
        let want = SimInfo {
            model: self.model.clone(),
            state_dim: self.info.state_dim as u32,
            input_dim: self.info.input_dim as u32,
            dist_dim: self.info.dist_dim as u32,
            tau: self.info.tau,
            options: self.options.clone(),
        };
        let reply = self
            .rt
            .block_on(ddabs_bus::query(
                &self.session,
                &keys::sim("simulate", &self.model, &self.id),
                protocol::encode(&SimRequest::Info(want.clone())),
                std::time::Duration::from_secs(30),
            ))
            .with_context(|| format!("simulator {}", self.id))?
            .ok_or_else(|| anyhow::anyhow!("simulator {} did not answer", self.id))?;
        match protocol::decode::<SimReply>(&reply, self.us, "simulator")? {
            SimReply::Info(served) => match want.mismatch(&served) {
                None => Ok(()),
                Some(d) => bail!("simulator {} serves {d}", self.id),
            },
            SimReply::Error(e) => bail!("simulator {} refused the run's setup: {e}", self.id),
            SimReply::Successors(_) => {
                bail!(
                    "simulator {} answered the Info handshake with successors",
                    self.id
                )
            }
        }
    }
}

impl ddabs_sim_adapters::Simulator for BusSimulator {
    fn info(&self) -> ddabs_sim_adapters::SystemInfo {
        self.info.clone()
    }

    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]) {
        if self.simulate(x, u, w, out).is_err() {
            out.iter_mut().for_each(|v| *v = f64::NAN);
        }
    }

    fn simulate(
        &self,
        xs: &[f64],
        us: &[f64],
        ws: &[f64],
        out: &mut [f64],
    ) -> Result<(), ddabs_sim_adapters::SimError> {
        use ddabs_common::protocol::{self, keys, SimReply, SimRequest};
        use ddabs_sim_adapters::SimError;
        let req = SimRequest::Points {
            tau: self.info.tau,
            options: self.options.clone(),
            xs: xs.to_vec(),
            us: us.to_vec(),
            ws: ws.to_vec(),
        };
        let key = keys::sim("simulate", &self.model, &self.id);
        let reply = self
            .rt
            .block_on(ddabs_bus::query(
                &self.session,
                &key,
                protocol::encode(&req),
                std::time::Duration::from_secs(60),
            ))
            .map_err(|e| SimError::Config(format!("simulator {}: {e}", self.id)))?
            .ok_or_else(|| SimError::Config(format!("simulator {} did not answer", self.id)))?;
        match protocol::decode::<SimReply>(&reply, self.us, "simulator") {
            Ok(SimReply::Successors(v)) if v.len() == out.len() => {
                out.copy_from_slice(&v);
                Ok(())
            }
            Ok(SimReply::Successors(v)) => Err(SimError::Shape(format!(
                "simulator {} returned {} values, {} expected",
                self.id,
                v.len(),
                out.len()
            ))),
            Ok(SimReply::Error(e)) => Err(SimError::Config(format!(
                "simulator {} refused: {e}",
                self.id
            ))),
            Ok(other) => Err(SimError::Config(format!(
                "simulator {} answered {other:?}",
                self.id
            ))),
            Err(e) => Err(SimError::Config(format!("simulator {}: {e}", self.id))),
        }
    }
}
