//! The parity product game (priorities 1, 2, 3 on the automaton's transitions, min even wins),
//! solved component by component of the automaton.
//!
//! The automaton's strongly connected components are solved bottom-up: a play that leaves a
//! component never comes back, so when a component is solved, every product state of the
//! components below it is known to win or lose, and a move there (an *exit*) is good exactly when
//! it lands on a winning state, whatever its priority (it is taken once). What a play that stays
//! in the component for ever must do depends on the priorities of the component's own
//! transitions:
//!
//! - only odd ones (1, 3) or none: staying loses, so the component is a reachability game to
//!   the winning exits (an attractor with counters);
//! - only 2: staying wins, so it is a safety game (a worklist greatest fixed point);
//! - mixed: the nested fixed point `μX1. νX2. μX3. CPre`, where an internal move of priority i
//!   must land in X_i, each innermost `μX3` an attractor with counters.
//!
//! Every solver is a worklist over the reverse index of the posts, linear in the product pairs
//! (cells × automaton states × inputs) and their posts, except the mixed one, which repeats that
//! for each round of its two outer fixed points.

use super::Labels;
use super::{strides, transitions, ProductResult};
use crate::abstraction::Abstraction;
use crate::games::{AtomicBits, ReverseIndex, INF};
use crate::ltl::Dfa;
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicU64};

/// What the solver of one component sees of the game.
struct Game<'a> {
    abs: &'a Abstraction,
    labels: &'a Labels,
    nq: usize,
    n_u: usize,
    /// Per label set and automaton state, the distinct (successor, priority) of its letters.
    tr: Vec<Vec<(u32, u8)>>,
    strides: Vec<u64>,
    rev: ReverseIndex,
    /// The component of each automaton state.
    comp: Vec<usize>,
    /// Product states known to win (`Some(true)`), to lose (`Some(false)`), or not yet solved.
    known: Vec<Option<bool>>,
    /// Per automaton state, whether some product state with it is known to win.
    wins_at: Vec<bool>,
    /// Product states that have met the specification (every letter reaches an automaton state
    /// that accepts everything): they win and need no input.
    met: Vec<bool>,
}

impl Game<'_> {
    fn moves(&self, c: usize, q: usize) -> &[(u32, u8)] {
        &self.tr[self.labels.cell[c] as usize * self.nq + q]
    }

    /// Whether every move of pair (c, q, u) satisfies `ok(successor, priority, internal)`.
    fn pair_ok(&self, c: usize, q: usize, u: usize, ok: &dyn Fn(usize, u8, bool) -> bool) -> bool {
        let p = c * self.n_u + u;
        if !self.abs.valid(p) {
            return false;
        }
        let t = self.moves(c, q);
        let k = self.comp[q];
        let mut all = true;
        self.abs.for_each_post_cell(p, &self.strides, |c2| {
            if all {
                all = t.iter().all(|&(q2, pr)| {
                    ok(c2 * self.nq + q2 as usize, pr, self.comp[q2 as usize] == k)
                });
            }
        });
        all
    }

    /// Whether an exit (a move out of the component) lands on a winning state.
    fn exit_wins(&self, s2: usize) -> bool {
        self.known[s2] == Some(true)
    }

    /// Per label set and internal successor q2, the states q of the component that reach q2
    /// by a move whose priority `counted` selects (one entry per such (q, q2, priority)).
    fn pred(&self, states: &[usize], counted: impl Fn(u8) -> bool) -> Pred {
        let mut slot = vec![u32::MAX; self.nq];
        for (j, &q) in states.iter().enumerate() {
            slot[q] = j as u32;
        }
        let mut start = vec![0u32];
        let mut pred = Vec::new();
        for l in 0..self.labels.sets.len() {
            for q2 in 0..self.nq {
                for &q in states {
                    for &(t, pr) in &self.tr[l * self.nq + q] {
                        if t as usize == q2 && self.comp[q2] == self.comp[q] && counted(pr) {
                            pred.push(slot[q]);
                        }
                    }
                }
                start.push(pred.len() as u32);
            }
        }
        Pred {
            start,
            pred,
            nq: self.nq,
            m: states.len(),
        }
    }

    /// Calls `f(i)`, i the index of (c, q, u) among the component's pairs ([`local`]), for
    /// every pair (c, u) whose post holds cell `c2` and every move of `pred` from (c, q) to q2.
    /// A component of one automaton state takes the fast path of the built-in games: `f(p)` for
    /// every pair p = (c, u) whose post holds c2, whether or not (c, q) has such a move (the
    /// callers' arrays tell: a pair without one has nothing left to count), and once per cell
    /// however many of its moves lead to q2.
    fn for_each_pred(&self, pred: &Pred, c2: usize, q2: usize, mut f: impl FnMut(usize)) {
        if pred.m == 1 {
            self.rev.for_each_containing(self.abs, c2, f);
            return;
        }
        let n_u = self.n_u;
        self.rev.for_each_containing(self.abs, c2, |p| {
            // pairs are below 2^32 (the reverse index holds them as u32)
            let c = (p as u32 / n_u as u32) as usize;
            let u = p - c * n_u;
            let k = self.labels.cell[c] as usize * pred.nq + q2;
            let (a, b) = (pred.start[k] as usize, pred.start[k + 1] as usize);
            for &j in &pred.pred[a..b] {
                f((c * pred.m + j as usize) * n_u + u);
            }
        });
    }
}

/// Moves into the component's states, by label set and target state (see [`Game::pred`]).
struct Pred {
    /// `pred[start[l * nq + q2] .. start[l * nq + q2 + 1]]`: the slots of the states q of the
    /// component (their index in it) with a move to q2 under label set l.
    start: Vec<u32>,
    pred: Vec<u32>,
    nq: usize,
    m: usize,
}

/// The predecessors of a component's product states, as [`crate::games::attract`] and
/// [`crate::games::remove`] walk them ([`Game::for_each_pred`]).
struct CompPreds<'a> {
    g: &'a Game<'a>,
    pred: &'a Pred,
}

impl crate::games::Preds for CompPreds<'_> {
    fn for_each_pred(&self, s2: usize, f: impl FnMut(usize)) {
        let nq = self.g.nq;
        self.g.for_each_pred(self.pred, s2 / nq, s2 % nq, f);
    }

    fn work(&self) -> usize {
        self.g.rev.work(self.g.n_u)
    }
}

/// The attractor of one component: the states that can force, through internal moves that
/// `counted` selects (each must land in the attractor, at a lower rank), a move set whose other
/// moves all satisfy `fixed`. Returns the ranks of the product states (INF outside the
/// attractor; 0 for met states; by layers, on the rayon pool: [`crate::games::attract`]) and,
/// per pair of the component (indexed by [`local`]), whether it lowers its state's rank (its
/// state has a rank, and the pair's worst move lands one below it).
fn attractor(
    g: &Game,
    states: &[usize],
    counted: &(dyn Fn(u8) -> bool + Sync),
    fixed: &(dyn Fn(usize, u8, bool) -> bool + Sync),
) -> (Vec<u32>, AtomicBits) {
    let (nq, n_u, n) = (g.nq, g.n_u, g.known.len());
    let m = states.len();
    let pred = g.pred(states, counted);
    let mut value = vec![INF; n];
    // per pair of the component: its counted moves not yet in the attractor
    let mut count = vec![u64::MAX; g.abs.n_x * m * n_u];
    let lowers = AtomicBits::new(count.len());
    value
        .par_chunks_mut(nq)
        .zip(count.par_chunks_mut(m * n_u))
        .enumerate()
        .with_min_len(64)
        .for_each(|(c, (value, count))| {
            for (j, &q) in states.iter().enumerate() {
                let s = c * nq + q;
                if g.met[s] {
                    value[q] = 0;
                    continue;
                }
                let t = g.moves(c, q);
                let k3 = t
                    .iter()
                    .filter(|&&(q2, pr)| g.comp[q2 as usize] == g.comp[q] && counted(pr))
                    .count() as u64;
                // when every move is counted, a valid pair needs no look at its post
                let all_counted = k3 == t.len() as u64;
                // the fast path of one automaton state counts a post cell once
                let per_cell = if m == 1 { k3.min(1) } else { k3 };
                for u in 0..n_u {
                    let ok = |s2: usize, pr: u8, internal: bool| {
                        (internal && counted(pr)) || fixed(s2, pr, internal)
                    };
                    let usable = if all_counted {
                        g.abs.valid(c * n_u + u)
                    } else {
                        g.pair_ok(c, q, u, &ok)
                    };
                    if !usable {
                        continue;
                    }
                    let k = per_cell * g.abs.post_volume(c * n_u + u);
                    count[j * n_u + u] = k;
                    if k == 0 {
                        // complete before any move: the state is won in one step
                        lowers.set((c * m + j) * n_u + u);
                        value[q] = 1;
                    }
                }
            }
        });
    let seeds1: Vec<u32> = (0..n)
        .filter(|&s| value[s] == 1)
        .map(|s| s as u32)
        .collect();
    let preds = CompPreds { g, pred: &pred };
    let state_of = product_state(nq, n_u, states);
    crate::games::attract(
        &preds,
        atomic_u64(&mut count),
        &mut value,
        &seeds1,
        state_of,
        &lowers,
    );
    (value, lowers)
}

/// `v` seen as atomics, for the threads' counters.
fn atomic_u64(v: &mut [u64]) -> &[AtomicU64] {
    // SAFETY: AtomicU64 has the size, alignment and bit validity of u64 on the targets ddabs
    // builds for (64-bit), and the exclusive borrow keeps any other access out.
    unsafe { &*(v as *mut [u64] as *const [AtomicU64]) }
}

/// The product state of the component's pair i ([`local`] × inputs + u).
fn product_state(nq: usize, n_u: usize, states: &[usize]) -> impl Fn(usize) -> usize + '_ {
    let m = states.len();
    move |i| {
        let j = i / n_u;
        (j / m) * nq + states[j % m]
    }
}

/// The index of product state (c, q) among the component's: `c * states.len() + slot of q`.
fn local(nq: usize, states: &[usize]) -> impl Fn(usize, usize) -> usize {
    let mut slot = vec![usize::MAX; nq];
    for (j, &q) in states.iter().enumerate() {
        slot[q] = j;
    }
    let m = states.len();
    move |c, q| c * m + slot[q]
}

/// Solves the parity product game (see the module's documentation).
pub(super) fn solve(abs: &Abstraction, dfa: &Dfa, labels: &Labels) -> ProductResult {
    let (nq, n_u, n_x) = (dfa.states, abs.n_u, abs.n_x);
    let n = n_x * nq;
    let tr = transitions(dfa, labels);
    // an automaton state that accepts everything wins outright; a product state whose every
    // possible letter leads to one has met the specification (as the target of a reach game)
    let done = dfa.accepts_all();
    let met: Vec<bool> = (0..n)
        .map(|s| {
            let (c, q) = (s / nq, s % nq);
            done[q]
                || tr[labels.cell[c] as usize * nq + q]
                    .iter()
                    .all(|&(q2, _)| done[q2 as usize])
        })
        .collect();
    let (comp, order) = components(nq, &tr);
    let mut g = Game {
        abs,
        labels,
        nq,
        n_u,
        strides: strides(&abs.n),
        rev: ReverseIndex::new(abs, |_| true),
        comp,
        known: vec![None; n],
        wins_at: vec![false; nq],
        met,
        tr,
    };
    let mut allowed = vec![false; n * n_u];
    for states in order {
        let win = solve_component(&g, &states, &done, &mut allowed);
        for c in 0..n_x {
            for &q in &states {
                let s = c * nq + q;
                g.known[s] = Some(win[s]);
                g.wins_at[q] |= win[s];
            }
        }
    }
    ProductResult {
        states: nq,
        winning: g.known.iter().map(|k| *k == Some(true)).collect(),
        value: Vec::new(),
        allowed,
    }
}

/// Solves one component; returns the winning product states (meaningful on its states only)
/// and writes the strategy of its states into `allowed`.
fn solve_component(g: &Game, states: &[usize], done: &[bool], allowed: &mut [bool]) -> Vec<bool> {
    let (nq, n_u, n_x, n) = (g.nq, g.n_u, g.abs.n_x, g.known.len());
    let mut win = vec![false; n];
    if states.iter().all(|&q| done[q]) {
        for c in 0..n_x {
            for &q in states {
                win[c * nq + q] = true;
            }
        }
        return win;
    }
    // the priorities of the component's own transitions (under the letters the cells may carry)
    let mut prio = [false; 4];
    for l in 0..g.labels.sets.len() {
        for &q in states {
            for &(q2, pr) in &g.tr[l * nq + q] {
                if g.comp[q2 as usize] == g.comp[q] {
                    prio[pr as usize] = true;
                }
            }
        }
    }
    if !prio[2] {
        // staying loses: reach the winning exits; with none and no state that has met the
        // specification, every state of the component loses
        let exits_win = states.iter().any(|&q| {
            (0..g.labels.sets.len()).any(|l| {
                g.tr[l * nq + q]
                    .iter()
                    .any(|&(q2, _)| g.comp[q2 as usize] != g.comp[q] && g.wins_at[q2 as usize])
            })
        });
        if !exits_win && !(0..n_x).any(|c| states.iter().any(|&q| g.met[c * nq + q])) {
            return win;
        }
        let (value, lowers) = attractor(g, states, &|_| true, &|s2, _, _| g.exit_wins(s2));
        let at = local(nq, states);
        for c in 0..n_x {
            for &q in states {
                let s = c * nq + q;
                win[s] = value[s] != INF;
                if value[s] != INF && value[s] != 0 {
                    for u in 0..n_u {
                        allowed[s * n_u + u] = lowers.get(at(c, q) * n_u + u);
                    }
                }
            }
        }
    } else if !prio[1] && !prio[3] {
        safety(g, states, &mut win, allowed);
    } else {
        nested(g, states, &mut win, allowed);
    }
    win
}

/// A component whose own transitions all have priority 2: stay in it, or leave to a winning
/// state, for ever.
fn safety(g: &Game, states: &[usize], win: &mut [bool], allowed: &mut [bool]) {
    let (nq, n_u, n_x) = (g.nq, g.n_u, g.abs.n_x);
    let m = states.len();
    let pred = g.pred(states, |_| true);
    let at = local(nq, states);
    // per pair: inside with moves into the component (taken out when one lands outside), or
    // inside with exits only (never taken out: the fast path of one automaton state reaches
    // such pairs too)
    let inside = AtomicBits::new(n_x * m * n_u);
    let exits_only = AtomicBits::new(n_x * m * n_u);
    let mut alive = vec![0u32; n_x * m];
    win.par_chunks_mut(nq)
        .zip(alive.par_chunks_mut(m))
        .enumerate()
        .with_min_len(64)
        .for_each(|(c, (win, alive))| {
            for (j, &q) in states.iter().enumerate() {
                let s = c * nq + q;
                win[q] = true;
                if g.met[s] {
                    continue;
                }
                let internal = |&&(q2, _): &&(u32, u8)| g.comp[q2 as usize] == g.comp[q];
                let all_internal = g.moves(c, q).iter().all(|m| internal(&m));
                let has_internal = g.moves(c, q).iter().any(|m| internal(&m));
                for u in 0..n_u {
                    let usable = if all_internal {
                        g.abs.valid(c * n_u + u)
                    } else {
                        g.pair_ok(c, q, u, &|s2, _, internal| internal || g.exit_wins(s2))
                    };
                    if usable {
                        let i = (c * m + j) * n_u + u;
                        if has_internal {
                            inside.set(i);
                        } else {
                            exits_only.set(i);
                        }
                        alive[j] += 1;
                    }
                }
                if alive[j] == 0 {
                    win[q] = false;
                }
            }
        });
    let frontier: Vec<u32> = (0..n_x)
        .flat_map(|c| states.iter().map(move |&q| c * nq + q))
        .filter(|&s| !win[s] && !g.met[s])
        .map(|s| s as u32)
        .collect();
    let in_z: Vec<AtomicBool> = win.iter().map(|&w| AtomicBool::new(w)).collect();
    let preds = CompPreds { g, pred: &pred };
    crate::games::remove(
        &preds,
        frontier,
        &inside,
        crate::games::atomic_u32(&mut alive),
        &in_z,
        |i| i / n_u,
        product_state(nq, n_u, states),
        |t| !g.met[t],
    );
    for (w, z) in win.iter_mut().zip(in_z) {
        *w = z.into_inner();
    }
    for c in 0..n_x {
        for &q in states {
            let s = c * nq + q;
            if win[s] && !g.met[s] {
                let j = at(c, q);
                for u in 0..n_u {
                    let i = j * n_u + u;
                    allowed[s * n_u + u] = inside.get(i) || exits_only.get(i);
                }
            }
        }
    }
}

/// A component with mixed priorities: `μX1. νX2. μX3. CPre` on its states, an internal move of
/// priority i landing in X_i, exits on winning states. The strategy is that of the ranks: at a
/// state first won in outer round k with inner rank r (in that round's last pass), an input is
/// allowed when its internal moves of priority 1 land in round k - 1's set, those of priority 2
/// in round k's, and those of priority 3 at inner ranks below r: priority 1 then occurs finitely
/// often, and priority 3 not for ever without a 2 in between.
fn nested(g: &Game, states: &[usize], win: &mut [bool], allowed: &mut [bool]) {
    let (nq, n_u, n_x, n) = (g.nq, g.n_u, g.abs.n_x, g.known.len());
    let mut x1 = vec![false; n];
    let mut first = vec![false; n];
    let three = |pr: u8| pr == 3;
    loop {
        let mut x2: Vec<bool> = vec![false; n];
        for c in 0..n_x {
            for &q in states {
                x2[c * nq + q] = true;
            }
        }
        let mut rank3;
        loop {
            let fixed = |s2: usize, pr: u8, internal: bool| {
                if !internal {
                    return g.exit_wins(s2);
                }
                match pr {
                    1 => x1[s2],
                    _ => x2[s2],
                }
            };
            let (value, _) = attractor(g, states, &three, &fixed);
            rank3 = value;
            let mut same = true;
            for c in 0..n_x {
                for &q in states {
                    let s = c * nq + q;
                    let x3 = rank3[s] != INF;
                    if x3 != x2[s] {
                        same = false;
                        x2[s] = x3;
                    }
                }
            }
            if same {
                break;
            }
        }
        // x2 is this round's set; the states it adds get the strategy of this round (cell by
        // cell on the pool: a cell's states and pairs are its own slices)
        let grew = first
            .par_chunks_mut(nq)
            .zip(allowed.par_chunks_mut(nq * n_u))
            .enumerate()
            .with_min_len(64)
            .map(|(c, (first, allowed))| {
                let mut grew = false;
                for &q in states {
                    let s = c * nq + q;
                    if !x2[s] || first[q] {
                        continue;
                    }
                    grew = true;
                    first[q] = true;
                    if g.met[s] {
                        continue;
                    }
                    let ok = |s2: usize, pr: u8, internal: bool| {
                        if !internal {
                            return g.exit_wins(s2);
                        }
                        match pr {
                            1 => x1[s2],
                            2 => x2[s2],
                            _ => rank3[s2] < rank3[s],
                        }
                    };
                    for u in 0..n_u {
                        allowed[q * n_u + u] = g.pair_ok(c, q, u, &ok);
                    }
                }
                grew
            })
            .reduce(|| false, |a, b| a || b);
        if !grew {
            break;
        }
        x1 = x2;
    }
    for c in 0..n_x {
        for &q in states {
            win[c * nq + q] = x1[c * nq + q];
        }
    }
}

/// The strongly connected components of the automaton's moves (those of letters some cell may
/// carry), and the order to solve them in: every component after those its moves lead to.
fn components(nq: usize, tr: &[Vec<(u32, u8)>]) -> (Vec<usize>, Vec<Vec<usize>>) {
    let mut succ: Vec<Vec<usize>> = vec![Vec::new(); nq];
    for (i, t) in tr.iter().enumerate() {
        let q = i % nq;
        for &(q2, _) in t {
            if !succ[q].contains(&(q2 as usize)) {
                succ[q].push(q2 as usize);
            }
        }
    }
    // Tarjan's algorithm, iterative; it emits components in reverse topological order (a
    // component after every component it reaches), the order they are solved in
    let mut index = vec![usize::MAX; nq];
    let mut low = vec![0usize; nq];
    let mut on = vec![false; nq];
    let mut stack = Vec::new();
    let mut comp = vec![usize::MAX; nq];
    let mut order: Vec<Vec<usize>> = Vec::new();
    let mut next = 0;
    for root in 0..nq {
        if index[root] != usize::MAX {
            continue;
        }
        let mut call: Vec<(usize, usize)> = vec![(root, 0)];
        index[root] = next;
        low[root] = next;
        next += 1;
        stack.push(root);
        on[root] = true;
        while let Some(&mut (v, ref mut i)) = call.last_mut() {
            if *i < succ[v].len() {
                let w = succ[v][*i];
                *i += 1;
                if index[w] == usize::MAX {
                    index[w] = next;
                    low[w] = next;
                    next += 1;
                    stack.push(w);
                    on[w] = true;
                    call.push((w, 0));
                } else if on[w] {
                    low[v] = low[v].min(index[w]);
                }
                continue;
            }
            call.pop();
            if let Some(&(parent, _)) = call.last() {
                low[parent] = low[parent].min(low[v]);
            }
            if low[v] == index[v] {
                let mut members = Vec::new();
                loop {
                    let w = stack.pop().expect("v is on the stack");
                    on[w] = false;
                    comp[w] = order.len();
                    members.push(w);
                    if w == v {
                        break;
                    }
                }
                members.sort_unstable();
                order.push(members);
            }
        }
    }
    (comp, order)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_come_after_the_components_they_reach() {
        // 0 -> 1 <-> 2 -> 3 (self-loop), 4 alone
        let nq = 5;
        let mut tr = vec![Vec::new(); nq];
        tr[0] = vec![(1, 3)];
        tr[1] = vec![(2, 3)];
        tr[2] = vec![(1, 2), (3, 1)];
        tr[3] = vec![(3, 2)];
        tr[4] = vec![(4, 1)];
        let (comp, order) = components(nq, &tr);
        assert_eq!(comp[1], comp[2]);
        let pos = |q: usize| order.iter().position(|m| m.contains(&q)).unwrap();
        assert!(pos(3) < pos(1) && pos(1) < pos(0));
        assert_eq!(order.len(), 4);
        assert_eq!(order[pos(1)], vec![1, 2]);
    }
}
