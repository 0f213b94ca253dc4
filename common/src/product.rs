//! Games on the product of an abstraction and a deterministic automaton (issue 15; not yet wired
//! to `[spec]`): co-safety (reach an accepting automaton state) and safety (never reach the
//! rejecting one), with sound labels.
//!
//! A product state is (cell c, automaton state q), q being the state before c's label is read.
//! From (c, q) the controller picks an input u whose pair is valid; the adversary picks the label
//! σ of c among those possible (a cell that straddles a proposition's set may have it or not) and
//! the successor cell c' in post(c, u); the play moves to (c', δ(q, σ)). Memory is linear in
//! cells × automaton states × inputs (one counter or flag per product pair), and the solvers are
//! worklists over the reverse index of the posts, as the built-in games.

use crate::abstraction::Abstraction;
use crate::games::{ReverseIndex, INF};
use crate::ltl::{Dfa, Fragment};
use std::collections::VecDeque;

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
    let mut count: Vec<u64> = vec![u64::MAX; abs.n_x * nq * n_u];
    let mut value = vec![INF; abs.n_x * nq];
    let mut done_at = vec![INF; abs.n_x * nq * n_u];
    let mut queue = VecDeque::new();
    for c in 0..abs.n_x {
        for q in 0..nq {
            let k = succ(c, q).len() as u64;
            if k == 0 {
                value[c * nq + q] = 0;
                queue.push_back(c * nq + q);
                continue;
            }
            for u in 0..n_u {
                let p = c * n_u + u;
                if abs.valid(p) {
                    count[(c * nq + q) * n_u + u] = k * abs.post_volume(p);
                }
            }
        }
    }
    while let Some(s) = queue.pop_front() {
        let (c2, q2) = (s / nq, s % nq);
        let v = value[s];
        rev.for_each_containing(abs, c2, |p| {
            let (c, u) = (p / n_u, p % n_u);
            for &q in &mv.pred[labels.cell[c] as usize][q2] {
                let i = (c * nq + q as usize) * n_u + u;
                if count[i] == u64::MAX || count[i] == 0 {
                    continue;
                }
                count[i] -= 1;
                if count[i] == 0 {
                    done_at[i] = v;
                    let t = c * nq + q as usize;
                    if value[t] == INF {
                        value[t] = v + 1;
                        queue.push_back(t);
                    }
                }
            }
        });
    }
    let allowed = (0..abs.n_x * nq * n_u)
        .map(|i| {
            let v = value[i / n_u];
            v != INF && v != 0 && done_at[i] < v
        })
        .collect();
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
    let mut in_z = vec![true; abs.n_x * nq];
    let mut inside = vec![false; abs.n_x * nq * n_u];
    let mut alive = vec![0u32; abs.n_x * nq];
    let mut queue = VecDeque::new();
    for c in 0..abs.n_x {
        for q in 0..nq {
            let s = c * nq + q;
            if mv.next[labels.cell[c] as usize * nq + q].is_none() {
                in_z[s] = false;
                queue.push_back(s);
                continue;
            }
            for u in 0..n_u {
                if abs.valid(c * n_u + u) {
                    inside[s * n_u + u] = true;
                    alive[s] += 1;
                }
            }
            if alive[s] == 0 {
                in_z[s] = false;
                queue.push_back(s);
            }
        }
    }
    while let Some(s) = queue.pop_front() {
        let (c2, q2) = (s / nq, s % nq);
        rev.for_each_containing(abs, c2, |p| {
            let (c, u) = (p / n_u, p % n_u);
            for &q in &mv.pred[labels.cell[c] as usize][q2] {
                let t = c * nq + q as usize;
                let i = t * n_u + u;
                if inside[i] {
                    inside[i] = false;
                    alive[t] -= 1;
                    if alive[t] == 0 && in_z[t] {
                        in_z[t] = false;
                        queue.push_back(t);
                    }
                }
            }
        });
    }
    let allowed = (0..abs.n_x * nq * n_u)
        .map(|i| in_z[i / n_u] && inside[i])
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
            let bit = |name: &str| 1u64 << dfa.props.iter().position(|p| p == name).unwrap();
            let mut sets: Vec<Vec<u64>> = Vec::new();
            let cell = (0..abs.n_x)
                .map(|c| {
                    let l = vec![
                        if target[c] { bit("target") } else { 0 }
                            | if avoid[c] { bit("avoid") } else { 0 },
                    ];
                    let i = sets.iter().position(|x| *x == l).unwrap_or_else(|| {
                        sets.push(l.clone());
                        sets.len() - 1
                    });
                    i as u32
                })
                .collect();
            let labels = Labels { cell, sets };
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
