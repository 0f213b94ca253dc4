//! Games on the product of an abstraction and a deterministic automaton (`[spec] kind = "ltl"`):
//! co-safety (reach an accepting automaton state), safety (never reach the rejecting one) and
//! parity (priorities 1, 2, 3 on the automaton's transitions), with sound labels.
//!
//! A product state is (cell c, automaton state q), q being the state before c's label is read.
//! From (c, q) the controller picks an input u whose pair is valid; the adversary picks the label
//! σ of c among those possible (a cell that straddles a proposition's set may have it or not) and
//! the successor cell c' in post(c, u); the play moves to (c', δ(q, σ)). Memory is linear in
//! cells × automaton states × inputs (one counter or flag per product pair), and the solvers are
//! worklists over the reverse index of the posts, as the built-in games.

use crate::abstraction::Abstraction;
use crate::games::{self, AtomicBits, ReverseIndex, INF};
use crate::ltl::{Dfa, Fragment};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering::Relaxed};

mod parity;

/// The labels of the cells: per cell an index into `sets`, the distinct sets of letters a cell
/// may carry (bit i of a letter: proposition i holds).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Labels {
    /// Per cell, its label set.
    pub cell: Vec<u32>,
    /// The distinct label sets (each non-empty).
    pub sets: Vec<Vec<u64>>,
}

/// The solution of a product game.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ProductResult {
    /// Automaton states.
    pub states: usize,
    /// Whether (c, q) wins, at `c * states + q`.
    pub winning: Vec<bool>,
    /// Co-safety: steps to acceptance (0 where every label of c accepts), INF where (c, q) loses;
    /// empty for safety.
    pub value: Vec<u32>,
    /// The inputs the controller allows at (c, q): `allowed[(c * states + q) * n_u + u]`.
    pub allowed: Vec<bool>,
}

impl ProductResult {
    /// Whether cell c wins from the automaton's start state.
    pub fn wins_from_start(&self, c: usize) -> bool {
        self.winning[c * self.states]
    }
}

/// Per label set and automaton state, the distinct successor states that still matter (co-safety:
/// not accepting; safety: all, `None` when one rejects), and the reverse: per label set and
/// successor state, the states that lead there.
struct Moves {
    next: Vec<Option<Vec<u32>>>,
    pred: Vec<Vec<Vec<u32>>>,
}

fn moves(dfa: &Dfa, labels: &Labels) -> Moves {
    let nq = dfa.states;
    let mut next = Vec::with_capacity(labels.sets.len() * nq);
    let mut pred = vec![vec![Vec::new(); nq]; labels.sets.len()];
    for (l, set) in labels.sets.iter().enumerate() {
        for q in 0..nq {
            let mut succ: Vec<u32> = Vec::new();
            let mut lost = false;
            for &sigma in set {
                let t = dfa.step(q, sigma);
                match dfa.fragment {
                    Fragment::CoSafety if dfa.goal[t] => continue,
                    Fragment::Safety if dfa.goal[t] => lost = true,
                    _ => {}
                }
                if !succ.contains(&(t as u32)) {
                    succ.push(t as u32);
                }
            }
            if lost {
                next.push(None);
                continue;
            }
            for &t in &succ {
                pred[l][t as usize].push(q as u32);
            }
            next.push(Some(succ));
        }
    }
    Moves { next, pred }
}

/// Solves the product game of `abs` and `dfa` under `labels`.
pub fn solve(abs: &Abstraction, dfa: &Dfa, labels: &Labels) -> ProductResult {
    assert_eq!(labels.cell.len(), abs.n_x, "one label set per cell");
    match dfa.fragment {
        Fragment::CoSafety => reach(abs, dfa, labels),
        Fragment::Safety => safe(abs, dfa, labels),
        Fragment::Parity => parity::solve(abs, dfa, labels),
    }
}

/// Per label set and automaton state, the distinct (successor state, priority) of its letters.
fn transitions(dfa: &Dfa, labels: &Labels) -> Vec<Vec<(u32, u8)>> {
    let nq = dfa.states;
    let l = dfa.letters();
    let mut out = Vec::with_capacity(labels.sets.len() * nq);
    for set in &labels.sets {
        for q in 0..nq {
            let mut t: Vec<(u32, u8)> = set
                .iter()
                .map(|&a| {
                    (
                        dfa.next[q * l + a as usize],
                        dfa.priority[q * l + a as usize],
                    )
                })
                .collect();
            t.sort_unstable();
            t.dedup();
            out.push(t);
        }
    }
    out
}

fn strides(n: &[u32]) -> Vec<u64> {
    let mut s = vec![1u64; n.len()];
    for k in 1..n.len() {
        s[k] = s[k - 1] * n[k - 1] as u64;
    }
    s
}

/// The product games' predecessors: for a product state (c2, q2), the product pairs
/// ((c, q), u) whose post holds c2 and whose automaton state q moves to q2 under c's labels.
struct ProductPreds<'a> {
    abs: &'a Abstraction,
    rev: &'a ReverseIndex,
    labels: &'a Labels,
    pred: &'a [Vec<Vec<u32>>],
    nq: usize,
}

impl games::Preds for ProductPreds<'_> {
    fn for_each_pred(&self, s2: usize, mut f: impl FnMut(usize)) {
        let (nq, n_u) = (self.nq, self.abs.n_u);
        let (c2, q2) = (s2 / nq, s2 % nq);
        self.rev.for_each_containing(self.abs, c2, |p| {
            let (c, u) = (p / n_u, p % n_u);
            for &q in &self.pred[self.labels.cell[c] as usize][q2] {
                f((c * nq + q as usize) * n_u + u);
            }
        });
    }

    fn work(&self) -> usize {
        self.rev.work(self.abs.n_u)
    }
}

fn reach(abs: &Abstraction, dfa: &Dfa, labels: &Labels) -> ProductResult {
    let (nq, n_u) = (dfa.states, abs.n_u);
    let mv = moves(dfa, labels);
    let succ = |c: usize, q: usize| {
        mv.next[labels.cell[c] as usize * nq + q]
            .as_ref()
            .expect("co-safety never loses at once")
    };
    let rev = ReverseIndex::new(abs, |_| true);
    // per product pair, the successor product states not yet winning
    let n = abs.n_x * nq;
    let count: Vec<AtomicU64> = (0..n * n_u)
        .into_par_iter()
        .with_min_len(4096)
        .map(|i| {
            let (s, u) = (i / n_u, i % n_u);
            let (c, q) = (s / nq, s % nq);
            let k = succ(c, q).len() as u64;
            let p = c * n_u + u;
            AtomicU64::new(if k > 0 && abs.valid(p) {
                k * abs.post_volume(p)
            } else {
                u64::MAX
            })
        })
        .collect();
    let mut value: Vec<u32> = (0..n)
        .map(|s| {
            if succ(s / nq, s % nq).is_empty() {
                0
            } else {
                INF
            }
        })
        .collect();
    let lowers = AtomicBits::new(n * n_u);
    let preds = ProductPreds {
        abs,
        rev: &rev,
        labels,
        pred: &mv.pred,
        nq,
    };
    games::attract(&preds, &count, &mut value, &[], |i| i / n_u, &lowers);
    let allowed = (0..n * n_u).map(|i| lowers.get(i)).collect();
    ProductResult {
        states: nq,
        winning: value.iter().map(|&v| v != INF).collect(),
        value,
        allowed,
    }
}

fn safe(abs: &Abstraction, dfa: &Dfa, labels: &Labels) -> ProductResult {
    let (nq, n_u) = (dfa.states, abs.n_u);
    let mv = moves(dfa, labels);
    let rev = ReverseIndex::new(abs, |_| true);
    let n = abs.n_x * nq;
    let lost_at_once = |s: usize| mv.next[labels.cell[s / nq] as usize * nq + s % nq].is_none();
    let inside = AtomicBits::from_fn(n * n_u, 0, |i, _, _| {
        !lost_at_once(i / n_u) && abs.valid((i / n_u / nq) * n_u + i % n_u)
    });
    let alive: Vec<AtomicU32> = (0..n)
        .map(|s| AtomicU32::new((0..n_u).filter(|&u| inside.get(s * n_u + u)).count() as u32))
        .collect();
    let in_z: Vec<AtomicBool> = (0..n)
        .map(|s| AtomicBool::new(alive[s].load(Relaxed) > 0))
        .collect();
    let frontier: Vec<u32> = (0..n)
        .filter(|&s| alive[s].load(Relaxed) == 0)
        .map(|s| s as u32)
        .collect();
    let preds = ProductPreds {
        abs,
        rev: &rev,
        labels,
        pred: &mv.pred,
        nq,
    };
    let state_of = |i: usize| i / n_u;
    games::remove(
        &preds,
        frontier,
        &inside,
        &alive,
        &in_z,
        state_of,
        state_of,
        |_| true,
    );
    let in_z: Vec<bool> = in_z.into_iter().map(AtomicBool::into_inner).collect();
    let allowed = (0..n * n_u)
        .map(|i| in_z[i / n_u] && inside.get(i))
        .collect();
    ProductResult {
        states: nq,
        winning: in_z,
        value: Vec::new(),
        allowed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::games::tests::{posts, random_abs};
    use crate::ltl::{parse, translate};

    fn draw(s: &mut u64) -> u64 {
        *s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *s >> 33
    }

    /// Random labels over `props` propositions; a share of cells straddle (two letters).
    fn random_labels(seed: u64, n_x: usize, props: usize) -> Labels {
        let mut s = seed;
        let mut sets: Vec<Vec<u64>> = Vec::new();
        let mut cell = Vec::new();
        for _ in 0..n_x {
            let a = draw(&mut s) % (1 << props);
            let mut set = vec![a];
            if draw(&mut s).is_multiple_of(4) {
                let b = a ^ (1 << (draw(&mut s) % props as u64));
                set.push(b.min(a));
                set[0] = b.max(a);
            }
            let i = sets.iter().position(|x| *x == set).unwrap_or_else(|| {
                sets.push(set.clone());
                sets.len() - 1
            });
            cell.push(i as u32);
        }
        Labels { cell, sets }
    }

    /// Exact labels (one letter per cell) from each named proposition's cells.
    fn exact_labels(dfa: &Dfa, props: &[(&str, &[bool])]) -> Labels {
        let n_x = props[0].1.len();
        let mut sets: Vec<Vec<u64>> = Vec::new();
        let cell = (0..n_x)
            .map(|c| {
                let l = vec![props
                    .iter()
                    .filter(|(_, cells)| cells[c])
                    .map(|(name, _)| 1u64 << dfa.props.iter().position(|p| p == name).unwrap())
                    .fold(0, |a, b| a | b)];
                let i = sets.iter().position(|x| *x == l).unwrap_or_else(|| {
                    sets.push(l.clone());
                    sets.len() - 1
                });
                i as u32
            })
            .collect();
        Labels { cell, sets }
    }

    /// The explicit product, fixed points computed naively.
    fn brute(abs: &Abstraction, dfa: &Dfa, labels: &Labels) -> Vec<bool> {
        let (nq, n_u) = (dfa.states, abs.n_u);
        let n = abs.n_x * nq;
        let step_ok = |c: usize, q: usize, z: &[bool], sigma: u64, u: usize| {
            let t = dfa.step(q, sigma);
            posts(abs, c * n_u + u).iter().all(|&c2| z[c2 * nq + t])
        };
        match dfa.fragment {
            Fragment::CoSafety => {
                let mut z = vec![false; n];
                loop {
                    let nz: Vec<bool> = (0..n)
                        .map(|s| {
                            let (c, q) = (s / nq, s % nq);
                            let set = &labels.sets[labels.cell[c] as usize];
                            let acc = |sigma: u64| dfa.goal[dfa.step(q, sigma)];
                            set.iter().all(|&g| acc(g))
                                || (0..n_u).any(|u| {
                                    abs.valid(c * n_u + u)
                                        && set.iter().all(|&g| acc(g) || step_ok(c, q, &z, g, u))
                                })
                        })
                        .collect();
                    if nz == z {
                        return z;
                    }
                    z = nz;
                }
            }
            Fragment::Safety => {
                let mut z = vec![true; n];
                loop {
                    let nz: Vec<bool> = (0..n)
                        .map(|s| {
                            let (c, q) = (s / nq, s % nq);
                            let set = &labels.sets[labels.cell[c] as usize];
                            set.iter().all(|&g| !dfa.goal[dfa.step(q, g)])
                                && (0..n_u).any(|u| {
                                    abs.valid(c * n_u + u)
                                        && set.iter().all(|&g| step_ok(c, q, &z, g, u))
                                })
                        })
                        .collect();
                    if nz == z {
                        return z;
                    }
                    z = nz;
                }
            }
            Fragment::Parity => brute_parity(abs, dfa, labels),
        }
    }

    /// The parity game on the explicit product, letter by letter, by the nested fixed point
    /// `μX1. νX2. μX3. CPre` computed naively (whole passes until nothing changes), where a move
    /// of priority i must land in X_i (or on an automaton state that accepts everything).
    fn brute_parity(abs: &Abstraction, dfa: &Dfa, labels: &Labels) -> Vec<bool> {
        let (nq, n_u) = (dfa.states, abs.n_u);
        let n = abs.n_x * nq;
        let l = dfa.letters();
        let done = dfa.accepts_all();
        let cpre = |x: [&[bool]; 3], s: usize| -> bool {
            let (c, q) = (s / nq, s % nq);
            let set = &labels.sets[labels.cell[c] as usize];
            let to = |g: u64| dfa.next[q * l + g as usize] as usize;
            if done[q] || set.iter().all(|&g| done[to(g)]) {
                return true;
            }
            (0..n_u).any(|u| {
                abs.valid(c * n_u + u)
                    && set.iter().all(|&g| {
                        let (t, pr) = (to(g), dfa.priority[q * l + g as usize]);
                        done[t]
                            || posts(abs, c * n_u + u)
                                .iter()
                                .all(|&c2| x[pr as usize - 1][c2 * nq + t])
                    })
            })
        };
        let mut x1 = vec![false; n];
        loop {
            let mut x2 = vec![true; n];
            loop {
                let mut x3 = vec![false; n];
                loop {
                    let nx: Vec<bool> = (0..n).map(|s| cpre([&x1, &x2, &x3], s)).collect();
                    if nx == x3 {
                        break;
                    }
                    x3 = nx;
                }
                if x3 == x2 {
                    break;
                }
                x2 = x3;
            }
            if x2 == x1 {
                return x1;
            }
            x1 = x2;
        }
    }

    #[test]
    fn product_games_agree_with_the_explicit_product() {
        let formulas = [
            "F a",
            "!b U a",
            "F (a & F b)",
            "!c U (a & !c & (!c U (b & !c)))",
            "F a & F b",
            "X X a | F (a & X b)",
            "G !a",
            "G (a -> X b)",
            "G !c & (b R !a)",
            "a W b",
        ];
        let mut s = 11u64;
        let mut won = 0;
        for (k, text) in formulas.iter().enumerate() {
            let dfa = translate(&parse(text).unwrap()).unwrap();
            for trial in 0..6 {
                let seed = draw(&mut s);
                let abs = random_abs(seed, 7, 6, 1 + trial % 3);
                let labels = random_labels(seed ^ k as u64, abs.n_x, dfa.props.len());
                let got = solve(&abs, &dfa, &labels);
                let want = brute(&abs, &dfa, &labels);
                assert_eq!(got.winning, want, "{text}, trial {trial}");
                won += want.iter().filter(|&&w| w).count();
                // the controller's inputs keep winning states winning
                for st in 0..abs.n_x * dfa.states {
                    for u in 0..abs.n_u {
                        if got.allowed[st * abs.n_u + u] {
                            assert!(got.winning[st]);
                        }
                    }
                }
            }
        }
        assert!(
            won > 100,
            "{won} winning product states: the test would not notice much"
        );
    }

    /// Checks a parity strategy independently: from every winning state, the allowed inputs
    /// keep the play among winning states, and the graph of all plays they allow has no cycle
    /// whose smallest priority is odd (SCCs of the edges of priority >= p hold no edge of
    /// priority p, for p = 1 and 3).
    fn strategy_wins(abs: &Abstraction, dfa: &Dfa, labels: &Labels, r: &ProductResult) -> bool {
        let (nq, n_u) = (dfa.states, abs.n_u);
        let n = abs.n_x * nq;
        let mut edges: Vec<(usize, usize, u8)> = Vec::new();
        let done = dfa.accepts_all();
        let l = dfa.letters();
        for s in 0..n {
            let (c, q) = (s / nq, s % nq);
            let met = labels.sets[labels.cell[c] as usize]
                .iter()
                .all(|&a| done[dfa.next[q * l + a as usize] as usize]);
            if !r.winning[s] || done[q] || met {
                continue;
            }
            let (c, q) = (s / nq, s % nq);
            let us: Vec<usize> = (0..n_u).filter(|&u| r.allowed[s * n_u + u]).collect();
            if us.is_empty() {
                return false;
            }
            for u in us {
                for &a in &labels.sets[labels.cell[c] as usize] {
                    let (q2, pr) = (
                        dfa.next[q * l + a as usize] as usize,
                        dfa.priority[q * l + a as usize],
                    );
                    for c2 in posts(abs, c * n_u + u) {
                        if !r.winning[c2 * nq + q2] {
                            return false;
                        }
                        edges.push((s, c2 * nq + q2, pr));
                    }
                }
            }
        }
        for p in [1u8, 3] {
            let sub: Vec<&(usize, usize, u8)> = edges.iter().filter(|e| e.2 >= p).collect();
            let comp = scc(n, &sub);
            if sub.iter().any(|e| e.2 == p && comp[e.0] == comp[e.1]) {
                return false;
            }
        }
        true
    }

    /// Strongly connected components (Kosaraju), component id per node.
    fn scc(n: usize, edges: &[&(usize, usize, u8)]) -> Vec<usize> {
        let mut fwd = vec![Vec::new(); n];
        let mut back = vec![Vec::new(); n];
        for e in edges {
            fwd[e.0].push(e.1);
            back[e.1].push(e.0);
        }
        let mut order = Vec::new();
        let mut seen = vec![false; n];
        for s in 0..n {
            if seen[s] {
                continue;
            }
            // iterative DFS, post-order
            let mut stack = vec![(s, 0usize)];
            seen[s] = true;
            while let Some((v, i)) = stack.pop() {
                if i < fwd[v].len() {
                    stack.push((v, i + 1));
                    let w = fwd[v][i];
                    if !seen[w] {
                        seen[w] = true;
                        stack.push((w, 0));
                    }
                } else {
                    order.push(v);
                }
            }
        }
        let mut comp = vec![usize::MAX; n];
        let mut k = 0;
        for &s in order.iter().rev() {
            if comp[s] != usize::MAX {
                continue;
            }
            let mut stack = vec![s];
            comp[s] = k;
            while let Some(v) = stack.pop() {
                for &w in &back[v] {
                    if comp[w] == usize::MAX {
                        comp[w] = k;
                        stack.push(w);
                    }
                }
            }
            k += 1;
        }
        comp
    }

    #[test]
    fn parity_games_have_winning_strategies_and_recurrence_matches_the_built_in_game() {
        let mut s = 3u64;
        let mut won = 0;
        for trial in 0..20 {
            let seed = draw(&mut s);
            let abs = random_abs(seed, 8, 7, 3 + trial % 2);
            let mut r = seed;
            let t0: Vec<bool> = (0..abs.n_x)
                .map(|_| draw(&mut r).is_multiple_of(2))
                .collect();
            let t1: Vec<bool> = (0..abs.n_x)
                .map(|_| draw(&mut r).is_multiple_of(2))
                .collect();
            let avoid: Vec<bool> = (0..abs.n_x)
                .map(|_| draw(&mut r).is_multiple_of(17))
                .collect();
            let dfa = translate(&parse("G !avoid & G F t0 & G F t1").unwrap()).unwrap();
            assert_eq!(dfa.fragment, Fragment::Parity);
            let labels = exact_labels(&dfa, &[("t0", &t0), ("t1", &t1), ("avoid", &avoid)]);
            let got = solve(&abs, &dfa, &labels);
            assert!(strategy_wins(&abs, &dfa, &labels, &got), "trial {trial}");
            // the built-in recurrence game's targets lie outside the avoid set
            let minus =
                |t: &[bool]| -> Vec<bool> { t.iter().zip(&avoid).map(|(a, b)| *a && !b).collect() };
            let built_in = crate::games::recurrence(&abs, &[minus(&t0), minus(&t1)], &avoid);
            let cells: Vec<bool> = (0..abs.n_x).map(|c| got.wins_from_start(c)).collect();
            assert_eq!(cells, built_in.winning, "recurrence, trial {trial}");
            won += cells.iter().filter(|&&w| w).count();
        }
        assert!(won > 50, "{won}");
        // other parity formulas, with straddling labels: the same winning states as the
        // explicit product's naive fixed point, and the strategies win; between them, the
        // automata have components of every kind (only odd priorities: a reach game; only 2:
        // a safety game; mixed: the nested fixed point)
        let mut won = 0;
        for (k, text) in [
            "F a & G !b",
            "G !c & F (a & F b)",
            "G F a & F G !b",
            "G F (a & X b)",
            "F G a",
            "F G a & G F b & G !c",
            "G F a & G !b & F c",
            "G (a -> F b)",
        ]
        .iter()
        .enumerate()
        {
            let dfa = match translate(&parse(text).unwrap()) {
                Ok(d) => d,
                Err(e) => {
                    // a response formula is not a conjunction of the fragment's parts
                    assert_eq!(*text, "G (a -> F b)", "{e}");
                    continue;
                }
            };
            for trial in 0..8 {
                let seed = draw(&mut s);
                let abs = random_abs(seed, 7, 6, 1 + trial % 3);
                let labels = random_labels(seed ^ k as u64, abs.n_x, dfa.props.len());
                let got = solve(&abs, &dfa, &labels);
                assert_eq!(
                    got.winning,
                    brute(&abs, &dfa, &labels),
                    "{text}, trial {trial}"
                );
                assert!(
                    strategy_wins(&abs, &dfa, &labels, &got),
                    "{text}, trial {trial}"
                );
                won += got.winning.iter().filter(|&&w| w).count();
            }
        }
        assert!(won > 100, "{won} winning product states");
    }

    #[test]
    fn reach_avoid_and_safety_as_formulas_give_the_built_in_winning_cells() {
        let mut s = 5u64;
        for trial in 0..20 {
            let seed = draw(&mut s);
            let abs = random_abs(seed, 8, 7, 1 + trial % 3);
            let mut r = seed;
            let target: Vec<bool> = (0..abs.n_x)
                .map(|_| draw(&mut r).is_multiple_of(6))
                .collect();
            let avoid: Vec<bool> = (0..abs.n_x)
                .map(|_| draw(&mut r).is_multiple_of(9))
                .collect();
            // exact labels, by the propositions' names
            let dfa = translate(&parse("!avoid U (target & !avoid)").unwrap()).unwrap();
            let labels = exact_labels(&dfa, &[("target", &target), ("avoid", &avoid)]);
            let got = solve(&abs, &dfa, &labels);
            let built_in = crate::games::reach_avoid(&abs, &target, &avoid);
            let cells: Vec<bool> = (0..abs.n_x).map(|c| got.wins_from_start(c)).collect();
            // the built-in game counts a target cell inside the avoid set as avoided
            assert_eq!(cells, built_in.winning, "reach-avoid, trial {trial}");
            assert!(cells.iter().any(|&w| w));
            let safe: Vec<bool> = (0..abs.n_x).map(|c| !avoid[c]).collect();
            // the same propositions in the same order, so the same letters
            let dfa = translate(&parse("G !avoid | G !target & G !avoid").unwrap()).unwrap();
            assert_eq!(dfa.props, ["avoid", "target"]);
            let got = solve(&abs, &dfa, &labels);
            let cells: Vec<bool> = (0..abs.n_x).map(|c| got.wins_from_start(c)).collect();
            assert_eq!(
                cells,
                crate::games::safety(&abs, &safe).winning,
                "safety, trial {trial}"
            );
        }
    }
}
