//! `ddabs falsify`: checking a run's guarantee empirically, through the simulator.
//!
//! - Closed loops: from random states of the winning domain, under random or extreme piecewise-
//!   constant disturbances, the controller's inputs are applied; every step must land in the post
//!   the abstraction promised for (cell, input) and stay in the winning domain (reach games stop
//!   on the target). Every breach is reported with state, step and input.
//! - Scenario runs: fresh samples per (cell, input), drawn from a stream no LP saw, count how often
//!   the growth bound without its bias γ is violated; the scenario theorem promises a share below
//!   ε per program (with confidence 1 - β).

use crate::pipeline::output::AbstractionFile;
use anyhow::{bail, Context, Result};
use ddabs_common::config::{Resolved, SpecKind};
use ddabs_common::growth::RadiusMode;
use ddabs_common::rng::{self, Stream};
use ddabs_sim_adapters::Simulator;
use rayon::prelude::*;
use serde::Serialize;

/// One broken promise.
#[derive(Clone, Debug, Serialize)]
pub struct Violation {
    /// Trial.
    pub trial: u64,
    /// Step within the trial.
    pub step: u64,
    /// State before the step.
    pub state: Vec<f64>,
    /// Its cell.
    pub cell: Option<usize>,
    /// Input index applied.
    pub input: Option<usize>,
    /// What went wrong.
    pub what: String,
}

/// The report of `ddabs falsify`.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// Closed-loop trials.
    pub trials: u64,
    /// Steps simulated.
    pub steps: u64,
    /// The specification's kind.
    pub kind: SpecKind,
    /// What the closed loops are checked against, in words.
    pub objective: String,
    /// Trials that reached the target (reach-avoid, reach-and-stay), met the specification
    /// (LTL: reached an automaton state that accepts everything; an ω-objective over the finite
    /// horizon: took a good transition, priority 2, in its second half, as `ddabs simulate`
    /// judges), or went round every target at least once (recurrence).
    pub reached: u64,
    /// LTL: trials that met the specification at an automaton state that accepts everything
    /// (a co-safe formula's acceptance: every continuation satisfies it), a part of `reached`.
    pub met_at_accepting: u64,
    /// Recurrence: rounds through every target, summed over the trials.
    pub rounds: u64,
    /// Reach-and-stay: trials that were inside the target at the end of the horizon.
    pub in_target_at_end: u64,
    /// Safety, LTL, recurrence: trials that stayed in the winning domain (followed the
    /// controller) for every step of the horizon.
    pub stayed_safe: u64,
    /// Why the closed loops were not run, when they were not.
    pub skipped: Option<String>,
    /// Broken promises.
    pub violations: Vec<Violation>,
    /// Pairs checked with fresh samples (scenario runs).
    pub pairs_checked: u64,
    /// Fresh samples per checked pair.
    pub fresh_samples: u64,
    /// Largest share of fresh samples violating a row's bound without γ, over pairs and rows.
    pub max_violation_share: f64,
    /// Mean share.
    pub mean_violation_share: f64,
    /// Rows (pair, coordinate) whose share exceeded ε (expected now and then: the theorem bounds
    /// the probability, not the share of a finite sample).
    pub rows_above_epsilon: u64,
    /// Fresh samples of valid pairs whose successor is not finite (NaN or infinite): each one a
    /// violation, since the abstraction calls the pair's successors bounded.
    pub non_finite_successors: u64,
    /// Rows whose share exceeds ε significantly: a one-sided binomial test against ε at level
    /// 0.01 / rows checked (Bonferroni). Any such row refutes the bound.
    pub rows_refuting: u64,
    /// ε of the run (scenario runs; `null` under the covering guarantee, where it does not
    /// apply and every fresh sample outside its bound refutes it).
    pub epsilon: Option<f64>,
}

fn unit(seed: u64, a: u64, b: u64, c: u64, j: u64) -> f64 {
    rng::unit(rng::word(rng::key(seed, Stream::Falsify, a, b, c), j))
}

/// Runs the checks on a run folder, through the built-in simulator or, with `bus`, a simulator
/// of the run's model on the bus.
pub fn falsify(
    dir: &std::path::Path,
    trials: u64,
    steps: u64,
    fresh: u64,
    seed: u64,
    bus: Option<&ddabs_bus::BusOptions>,
) -> Result<Report> {
    let text = std::fs::read_to_string(dir.join("config.toml")).with_context(|| {
        format!(
            "reading {} (written by ddabs run)",
            dir.join("config.toml").display()
        )
    })?;
    let r = crate::pipeline::model::parse_in(&text, dir).context("the run's configuration")?;
    let f = crate::pipeline::output::read_abstraction(&dir.join("abstraction.bin"))?;
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("summary.json")).context("reading summary.json")?,
    )?;
    let (model, info, w_bar) = crate::pipeline::model::model_for(&r)?;
    let sim: std::sync::Arc<dyn Simulator> = match (bus, model) {
        (Some(opts), _) => std::sync::Arc::new(crate::tools::simulate::BusSimulator::connect(
            opts,
            &r.config.system.simulator,
            info,
            ddabs_common::protocol::canonical_options(&r.config.system.options),
            std::time::Duration::from_secs(opts.connect_timeout.map_or(30, |t| t.as_secs())),
            "ddabs falsify",
        )?),
        (None, Some(m)) => m.sim,
        (None, None) => bail!(
            "`{}` is not a built-in simulator: serve it on the bus and give --connect ENDPOINT",
            r.config.system.simulator
        ),
    };
    let sim = sim.as_ref();
    let mut rep = closed_loops(&r, &f, sim, &w_bar, trials, steps, seed)?;
    // fresh-sample check of the scenario bounds
    let gammas: Vec<f64> = summary["gamma"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_f64()).collect())
        .unwrap_or_default();
    let mult = if r.config.growth.radius == RadiusMode::Paper {
        2.0
    } else {
        1.0
    };
    let cover = r.config.growth.guarantee == ddabs_common::config::Guarantee::Cover;
    rep.epsilon = (!cover).then_some(r.config.growth.epsilon);
    if gammas.len() == f.input_grid.len() && fresh > 0 {
        let check = Fresh {
            gammas: &gammas,
            mult,
            fresh,
            seed,
        };
        fresh_check(&f, sim, &w_bar, &check, &mut rep)?;
    }
    Ok(rep)
}

/// What one closed-loop trial did.
struct Trial {
    steps: u64,
    reached: bool,
    met_at_accepting: bool,
    rounds: u64,
    in_target_at_end: bool,
    completed: bool,
    violations: Vec<Violation>,
}

fn closed_loops(
    r: &Resolved,
    f: &AbstractionFile,
    sim: &dyn Simulator,
    w_bar: &[f64],
    trials: u64,
    steps: u64,
    seed: u64,
) -> Result<Report> {
    let g = &f.state_grid;
    let kind = r.spec.kind();
    let mut rep = Report::empty(kind, r.spec.objective(steps));
    // reach-avoid trials start outside the target (inside it the specification already holds)
    let start_cells: Vec<usize> = (0..g.len())
        .filter(|&c| f.game.winning[c] && !f.target[c])
        .collect();
    if start_cells.is_empty() {
        rep.skipped = Some(if f.game.winning.iter().any(|&w| w) {
            "only target cells win, where the specification already holds: nothing to check".into()
        } else {
            "no cell wins, so the controller promises nothing to check".into()
        });
        return Ok(rep);
    }
    let ltl = r.spec.ltl();
    let loops = Loops {
        f,
        sim,
        w_bar,
        steps,
        seed,
        kind,
        target: r.spec.classify(g).target_set(),
        start_cells,
        ltl,
        done: ltl.map(|l| l.dfa.accepts_all()).unwrap_or_default(),
        rejecting: ltl.map(|l| l.dfa.rejecting()).unwrap_or_default(),
    };
    let results: Vec<Trial> = (0..trials)
        .into_par_iter()
        .map(|t| loops.trial(t))
        .collect();
    for tr in results {
        rep.trials += 1;
        rep.steps += tr.steps;
        rep.reached += tr.reached as u64;
        rep.met_at_accepting += tr.met_at_accepting as u64;
        rep.rounds += tr.rounds;
        rep.in_target_at_end += (tr.completed && tr.in_target_at_end) as u64;
        // an LTL loop that met the specification at an accepting state has nothing left to
        // follow: it counts as having followed the controller
        rep.stayed_safe +=
            (kind.followed_is_kept() && (tr.completed || tr.met_at_accepting)) as u64;
        rep.violations.extend(tr.violations);
    }
    Ok(rep)
}

impl Report {
    /// Nothing checked yet.
    fn empty(kind: SpecKind, objective: String) -> Report {
        Report {
            kind,
            objective,
            trials: 0,
            steps: 0,
            reached: 0,
            met_at_accepting: 0,
            rounds: 0,
            in_target_at_end: 0,
            stayed_safe: 0,
            skipped: None,
            violations: Vec::new(),
            pairs_checked: 0,
            fresh_samples: 0,
            max_violation_share: 0.0,
            mean_violation_share: 0.0,
            rows_above_epsilon: 0,
            non_finite_successors: 0,
            rows_refuting: 0,
            epsilon: None,
        }
    }
}

/// A violation at step `s` of trial `t` from state `x`.
fn violation(
    (t, s): (u64, u64),
    x: &[f64],
    cell: Option<usize>,
    input: Option<usize>,
    what: impl Into<String>,
) -> Violation {
    Violation {
        trial: t,
        step: s,
        state: x.to_vec(),
        cell,
        input,
        what: what.into(),
    }
}

/// The closed loops' shared setup: the run, its simulator, the trials' start cells, and for LTL
/// the automaton's accept-all and rejecting states.
struct Loops<'a> {
    f: &'a AbstractionFile,
    sim: &'a dyn Simulator,
    w_bar: &'a [f64],
    steps: u64,
    seed: u64,
    kind: SpecKind,
    target: Vec<bool>,
    start_cells: Vec<usize>,
    ltl: Option<&'a ddabs_common::config::LtlSpec>,
    done: Vec<bool>,
    rejecting: Vec<bool>,
}

impl Loops<'_> {
    /// Trial `t`: a start drawn in a winning cell, inputs drawn among the controller's, the
    /// disturbance random or extreme (odd trials), every successor checked against the post the
    /// abstraction promised. A recurrence game with several targets has one mode per target,
    /// advanced after a step from the mode's `advance` cells; LTL's automaton state picks the
    /// mode, and an accept-all state meets the specification, a rejecting one breaks it.
    fn trial(&self, t: u64) -> Trial {
        let (f, sim, w_bar, steps, seed, kind) = (
            self.f, self.sim, self.w_bar, self.steps, self.seed, self.kind,
        );
        let (target, ltl, done, rejecting) = (&self.target, self.ltl, &self.done, &self.rejecting);
        let g = &f.state_grid;
        let n = g.dim();
        let n_u = f.abstraction.n_u;
        let modes = f.game.controller.allowed.len();
        let recurrence = ltl.is_none() && modes > 1;
        let letter = |x: &[f64]| ltl.map_or(0, |l| l.letter(x));
        let c0 = self.start_cells[(unit(seed, t, 0, 0, 0) * self.start_cells.len() as f64)
            as usize
            % self.start_cells.len()];
        let b = g.cell_box(c0);
        let mut x: Vec<f64> = (0..n)
            .map(|k| b.lo[k] + unit(seed, t, 1, 0, k as u64) * (b.hi[k] - b.lo[k]))
            .collect();
        let extreme = t % 2 == 1;
        let mut tr = Trial {
            steps: 0,
            reached: false,
            met_at_accepting: false,
            rounds: 0,
            in_target_at_end: false,
            completed: false,
            violations: Vec::new(),
        };
        let mut q = 0usize;
        let mut mode = 0usize;
        for s in 0..steps {
            let Some(c) = g.cell_of(&x) else {
                tr.violations
                    .push(violation((t, s), &x, None, None, "left the state space"));
                return tr;
            };
            let q_next = ltl.map(|l| l.dfa.step(q, letter(&x)));
            if let Some(t2) = q_next {
                if rejecting[t2] {
                    tr.violations.push(violation((t, s), &x, Some(c), None, format!("broke the LTL specification (automaton state {q} to the rejecting {t2})")));
                    return tr;
                }
                if done[t2] {
                    tr.reached = true;
                    tr.met_at_accepting = true;
                    return tr;
                }
            } else if target[c] && kind.reaches() {
                tr.reached = true;
                if kind.met_in_target() {
                    return tr;
                }
            }
            let ins = f
                .game
                .controller
                .inputs(if ltl.is_some() { q } else { mode }, c);
            let memory = ltl.is_some() || recurrence;
            if !memory && !f.game.winning[c] || memory && ins.is_empty() {
                let what = match ltl {
                    Some(_) => format!("left the winning domain (no input in automaton state {q})"),
                    None if recurrence => {
                        format!("left the winning domain (no input in mode {mode})")
                    }
                    None => "left the winning domain".into(),
                };
                tr.violations
                    .push(violation((t, s), &x, Some(c), None, what));
                return tr;
            }
            if ins.is_empty() {
                tr.violations.push(violation(
                    (t, s),
                    &x,
                    Some(c),
                    None,
                    "the controller allows no input in a winning cell",
                ));
                return tr;
            }
            let u = ins[(unit(seed, t, 2, s, 0) * ins.len() as f64) as usize % ins.len()];
            let w: Vec<f64> = (0..w_bar.len())
                .map(|j| {
                    let v = unit(seed, t, 3, s, j as u64);
                    if extreme {
                        if v < 0.5 {
                            -w_bar[j]
                        } else {
                            w_bar[j]
                        }
                    } else {
                        (2.0 * v - 1.0) * w_bar[j]
                    }
                })
                .collect();
            let mut y = vec![0.0; n];
            if let Err(e) = sim.simulate(&x, &f.input_grid.center_vec(u), &w, &mut y) {
                tr.violations.push(violation(
                    (t, s),
                    &x,
                    Some(c),
                    Some(u),
                    format!("simulator: {e}"),
                ));
                return tr;
            }
            tr.steps += 1;
            if let Some(l) = ltl {
                if l.dfa.priority[q * l.dfa.letters() + letter(&x) as usize] == 2
                    && 2 * (s + 1) >= steps
                {
                    tr.reached = true;
                }
            }
            let p = c * n_u + u;
            let inside = (0..n).all(|k| {
                let (cc, rr) = (f.center[p * n + k], f.radius[p * n + k]);
                y[k] >= cc - rr && y[k] <= cc + rr
            });
            if !inside {
                tr.violations.push(violation((t, s), &x, Some(c), Some(u), format!("the successor {y:?} lies outside the promised post (centre {:?}, radius {:?})",
                    &f.center[p * n..(p + 1) * n], &f.radius[p * n..(p + 1) * n])));
                return tr;
            }
            x = y;
            if let Some(t2) = q_next {
                q = t2;
            }
            if recurrence && f.game.controller.advance.get(mode).is_some_and(|a| a[c]) {
                mode = (mode + 1) % modes;
                if mode == 0 {
                    tr.rounds += 1;
                    tr.reached = true;
                }
            }
        }
        tr.completed = true;
        tr.in_target_at_end = g.cell_of(&x).is_some_and(|c| target[c]);
        tr
    }
}

/// The fresh-sample check of a scenario run's bounds: its γ per input, counted `mult` times
/// (twice with the paper's radius), `fresh` samples per checked pair drawn from `seed`.
struct Fresh<'a> {
    gammas: &'a [f64],
    mult: f64,
    fresh: u64,
    seed: u64,
}

fn fresh_check(
    f: &AbstractionFile,
    sim: &dyn Simulator,
    w_bar: &[f64],
    check: &Fresh,
    rep: &mut Report,
) -> Result<()> {
    let Fresh {
        gammas,
        mult,
        fresh,
        seed,
    } = *check;
    let g = &f.state_grid;
    let n = g.dim();
    let n_u = f.abstraction.n_u;
    let pairs: Vec<usize> = (0..f.abstraction.pairs())
        .filter(|&p| f.abstraction.valid(p))
        .collect();
    // at most 2,000 pairs, spread evenly
    let step = pairs.len().div_ceil(2000).max(1);
    let chosen: Vec<usize> = pairs.iter().step_by(step).copied().collect();
    let shares: Vec<(Vec<f64>, u64)> = chosen
        .par_iter()
        .map(|&p| {
            let (c, u) = (p / n_u, p % n_u);
            let b = g.cell_box(c);
            let mut lo = b.lo.clone();
            let mut hi = b.hi.clone();
            lo.extend(w_bar.iter().map(|w| -w));
            hi.extend(w_bar.iter().copied());
            let mut xs = Vec::new();
            let mut ws = Vec::new();
            let mut pt = vec![0.0; lo.len()];
            for i in 0..fresh {
                rng::point_in_box(
                    rng::key(seed, Stream::Validation, c as u64, u as u64, i),
                    &lo,
                    &hi,
                    &mut pt,
                );
                xs.extend_from_slice(&pt[..n]);
                ws.extend_from_slice(&pt[n..]);
            }
            let uvec = f.input_grid.center_vec(u);
            let us: Vec<f64> = (0..fresh).flat_map(|_| uvec.iter().copied()).collect();
            let mut ys = vec![0.0; xs.len()];
            if sim.simulate(&xs, &us, &ws, &mut ys).is_err() {
                return (vec![1.0; n], fresh);
            }
            // a successor that is not finite is outside every bound (NaN compares false, so the
            // test is written as "not inside")
            let non_finite = (0..fresh as usize)
                .filter(|&i| ys[i * n..(i + 1) * n].iter().any(|y| !y.is_finite()))
                .count() as u64;
            let share = (0..n)
                .map(|k| {
                    let bound = f.radius[p * n + k] - mult * gammas[u];
                    let cc = f.center[p * n + k];
                    let bad = (0..fresh as usize)
                        .filter(|&i| {
                            let d = (ys[i * n + k] - cc).abs();
                            d.is_nan() || d > bound
                        })
                        .count();
                    bad as f64 / fresh as f64
                })
                .collect();
            (share, non_finite)
        })
        .collect();
    rep.non_finite_successors = shares.iter().map(|(_, k)| k).sum();
    let all: Vec<f64> = shares.iter().flat_map(|(s, _)| s).copied().collect();
    rep.pairs_checked = chosen.len() as u64;
    rep.fresh_samples = fresh;
    rep.max_violation_share = all.iter().copied().fold(0.0, f64::max);
    rep.mean_violation_share = if all.is_empty() {
        0.0
    } else {
        all.iter().sum::<f64>() / all.len() as f64
    };
    let Some(eps) = rep.epsilon else {
        // the covering guarantee has no epsilon: every sample outside its bound refutes it
        rep.rows_refuting = all.iter().filter(|s| **s > 0.0).count() as u64;
        return Ok(());
    };
    rep.rows_above_epsilon = all.iter().filter(|s| **s > eps).count() as u64;
    let level = (0.01 / all.len().max(1) as f64).ln();
    rep.rows_refuting = all
        .iter()
        .filter(|s| {
            let k = (**s * fresh as f64).round() as u64;
            **s > eps && log_upper_tail(fresh, eps, k) < level
        })
        .count() as u64;
    Ok(())
}

/// ln P(X >= k) for X ~ Binomial(m, p), in log space.
pub fn log_upper_tail(m: u64, p: f64, k: u64) -> f64 {
    if k == 0 {
        return 0.0;
    }
    let (lp, lq) = (p.ln(), (-p).ln_1p());
    // ln C(m, i) incrementally from i = 0
    let mut lc = 0.0f64;
    let mut terms = Vec::new();
    for i in 0..=m {
        if i > 0 {
            lc += ((m - i + 1) as f64).ln() - (i as f64).ln();
        }
        if i >= k {
            terms.push(lc + i as f64 * lp + (m - i) as f64 * lq);
        }
    }
    let mx = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    mx + terms.iter().map(|t| (t - mx).exp()).sum::<f64>().ln()
}

impl Report {
    /// For people.
    pub fn render(&self) -> String {
        let mut s = format!("closed loops (objective: {}): ", self.objective);
        if let Some(why) = &self.skipped {
            s.push_str(&format!("not run: {why}\n"));
        } else {
            s.push_str(&format!("{} trials, {} steps", self.trials, self.steps));
            match self.kind {
                SpecKind::Safety => s.push_str(&format!(
                    ", {} stayed safe to the horizon",
                    self.stayed_safe
                )),
                SpecKind::ReachAvoid => {
                    s.push_str(&format!(", {} reached the target", self.reached))
                }
                SpecKind::ReachAndStay => s.push_str(&format!(
                    ", {} reached the target, {} of them inside it at the horizon",
                    self.reached, self.in_target_at_end
                )),
                SpecKind::Ltl => {
                    let (acc, good) = (self.met_at_accepting, self.reached - self.met_at_accepting);
                    let mut how = Vec::new();
                    if acc > 0 || good == 0 {
                        how.push(format!(
                            "{acc} at an accepting automaton state, after which every continuation satisfies it"
                        ));
                    }
                    if good > 0 {
                        how.push(format!(
                            "{good} by a good transition in the second half of the horizon, the finite-horizon \
                             reading of an ω-objective"
                        ));
                    }
                    s.push_str(&format!(
                        ", {} met the specification ({}), {} followed the controller to the horizon or to acceptance",
                        self.reached,
                        how.join("; "),
                        self.stayed_safe
                    ))
                }
                SpecKind::Recurrence => s.push_str(&format!(
                    ", {} went round every target at least once ({} rounds in all), {} followed \
                     the controller to the horizon",
                    self.reached, self.rounds, self.stayed_safe
                )),
            }
            s.push_str(&format!(", {} violations\n", self.violations.len()));
        }
        for v in self.violations.iter().take(20) {
            s.push_str(&format!(
                "  VIOLATION trial {} step {}: state {:?}, cell {:?}, input {:?}: {}\n",
                v.trial, v.step, v.state, v.cell, v.input, v.what
            ));
        }
        if self.pairs_checked > 0 {
            match self.epsilon {
                Some(eps) => s.push_str(&format!(
                    "fresh samples: {} pairs x {} samples; share violating the bound without gamma: max {:.4}, mean \
                     {:.5}, rows above epsilon = {eps}: {} (significantly above, refuting the bound: {}); non-finite \
                     successors: {}\n",
                    self.pairs_checked,
                    self.fresh_samples,
                    self.max_violation_share,
                    self.mean_violation_share,
                    self.rows_above_epsilon,
                    self.rows_refuting,
                    self.non_finite_successors
                )),
                None => s.push_str(&format!(
                    "fresh samples: {} pairs x {} samples against bounds that hold at every point (covering guarantee: \
                     no epsilon); rows with a sample outside, each refuting its bound: {}; largest share outside {:.4}; \
                     non-finite successors: {}\n",
                    self.pairs_checked,
                    self.fresh_samples,
                    self.rows_refuting,
                    self.max_violation_share,
                    self.non_finite_successors
                )),
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::log_upper_tail;

    #[test]
    fn binomial_tail_against_direct_sums() {
        let (m, p) = (50u64, 0.1f64);
        for k in [0u64, 1, 5, 10, 20] {
            let direct: f64 = (k..=m)
                .map(|i| {
                    let c: f64 = (0..i).map(|j| (m - j) as f64 / (j + 1) as f64).product();
                    c * p.powi(i as i32) * (1.0 - p).powi((m - i) as i32)
                })
                .sum();
            assert!(
                (log_upper_tail(m, p, k).exp() - direct).abs() < 1e-12 * direct.max(1e-300) + 1e-15,
                "k {k}"
            );
        }
    }
}
