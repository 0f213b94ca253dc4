//! Games on the abstraction (SCOTS's fixed points), working on the post boxes directly.
//!
//! Memory stays `O(n_x n_u)`: instead of explicit predecessor lists, pairs are bucketed by the
//! lower corner of their post box ([`ReverseIndex`]); the pairs whose post contains a cell `c` are
//! found among the buckets of the window `[c - E + 1, c]`, E the largest post extent. Box
//! containment in a set uses summed-area tables ([`PrefixCount`]).
//!
//! `pre(Z)` = pairs whose post is valid (non-empty, inside X) and inside Z. With an avoid set A every
//! pre is taken minus A.
//! - safety: `nu Z. S ∩ pre(Z)`; controller: every safe input.
//! - reach-avoid: `mu Z. (T ∪ pre(Z)) \ A`, a target cell meeting A does not count; controller: only
//!   inputs that lower the value (steps to the target), since other choices can cycle.
//! - reach-and-stay: `mu Z. nu Y. [(S ∩ pre(Y)) ∪ pre(Z)] \ A`; controller at a cell first won in
//!   outer iterate k: inputs entering `Z_{k-1}`, or, in S, inputs staying in `Z_k`.
//! - recurrence (visit every `T_i` infinitely often, avoiding A):
//!   `nu Z. ∩_i mu Y. [(T_i ∩ pre(Z)) ∪ pre(Y)] \ A`, with a controller that remembers which target
//!   is next.

use crate::abstraction::Abstraction;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Value of a cell that does not win.
pub const INF: u32 = u32::MAX;

/// Pairs bucketed by the lower corner of their post.
pub struct ReverseIndex {
    start: Vec<u64>,
    pairs: Vec<u32>,
    extent: Vec<u32>,
    strides: Vec<u64>,
    n: Vec<u32>,
}

impl ReverseIndex {
    /// Builds the index over the valid pairs for which `keep(pair)` holds.
    pub fn new(abs: &Abstraction, keep: impl Fn(usize) -> bool) -> ReverseIndex {
        let d = abs.dim;
        let strides = strides(&abs.n);
        let mut count = vec![0u64; abs.n_x + 1];
        let mut extent = vec![1u32; d];
        let np = abs.n_x * abs.n_u;
        let corner = |p: usize| -> usize {
            let (lo, _) = abs.post(p);
            lo.iter()
                .zip(&strides)
                .map(|(&i, &s)| i as u64 * s)
                .sum::<u64>() as usize
        };
        for p in 0..np {
            if abs.valid(p) && keep(p) {
                count[corner(p) + 1] += 1;
                let (lo, hi) = abs.post(p);
                for k in 0..d {
                    extent[k] = extent[k].max(hi[k] - lo[k] + 1);
                }
            }
        }
        for c in 0..abs.n_x {
            count[c + 1] += count[c];
        }
        let start = count.clone();
        let mut fill = count;
        let mut pairs = vec![0u32; start[abs.n_x] as usize];
        for p in 0..np {
            if abs.valid(p) && keep(p) {
                let c = corner(p);
                pairs[fill[c] as usize] = p as u32;
                fill[c] += 1;
            }
        }
        ReverseIndex {
            start,
            pairs,
            extent,
            strides,
            n: abs.n.clone(),
        }
    }

    /// Calls `f(pair)` for every indexed pair whose post contains cell `c`.
    pub fn for_each_containing(&self, abs: &Abstraction, c: usize, mut f: impl FnMut(usize)) {
        let d = self.n.len();
        let mut ci = vec![0u32; d];
        let mut rest = c;
        for k in 0..d {
            ci[k] = (rest % self.n[k] as usize) as u32;
            rest /= self.n[k] as usize;
        }
        let wlo: Vec<u32> = (0..d)
            .map(|k| ci[k].saturating_sub(self.extent[k] - 1))
            .collect();
        let mut idx = wlo.clone();
        loop {
            let id: u64 = idx
                .iter()
                .zip(&self.strides)
                .map(|(&i, &s)| i as u64 * s)
                .sum();
            let (s, e) = (
                self.start[id as usize] as usize,
                self.start[id as usize + 1] as usize,
            );
            for &p in &self.pairs[s..e] {
                let (_, hi) = abs.post(p as usize);
                if hi.iter().zip(&ci).all(|(h, c)| h >= c) {
                    f(p as usize);
                }
            }
            let mut k = 0;
            loop {
                if k == d {
                    return;
                }
                if idx[k] < ci[k] {
                    idx[k] += 1;
                    break;
                }
                idx[k] = wlo[k];
                k += 1;
            }
        }
    }
}

fn strides(n: &[u32]) -> Vec<u64> {
    let mut s = Vec::with_capacity(n.len());
    let mut t = 1u64;
    for &c in n {
        s.push(t);
        t *= c as u64;
    }
    s
}

/// A summed-area table over a cell set: counts set cells in any box of cell indices.
pub struct PrefixCount {
    table: Vec<u32>,
    tstrides: Vec<u64>,
}

impl PrefixCount {
    /// Builds the table of the set `member` over a grid with `n` cells per dimension.
    pub fn new(n: &[u32], member: &[bool]) -> PrefixCount {
        let d = n.len();
        let tn: Vec<u32> = n.iter().map(|c| c + 1).collect();
        let tstrides = strides(&tn);
        let size: u64 = tn.iter().map(|&c| c as u64).product();
        let mut table = vec![0u32; size as usize];
        let cs = strides(n);
        // place the indicator at table index (i+1)
        let mut idx = vec![0u32; d];
        for (c, &m) in member.iter().enumerate() {
            if m {
                let mut rest = c;
                for k in 0..d {
                    idx[k] = (rest % n[k] as usize) as u32;
                    rest /= n[k] as usize;
                }
                let t: u64 = idx
                    .iter()
                    .zip(&tstrides)
                    .map(|(&i, &s)| (i as u64 + 1) * s)
                    .sum();
                table[t as usize] = 1;
            }
        }
        let _ = cs;
        // cumulative sums along each dimension
        for k in 0..d {
            let s = tstrides[k] as usize;
            let len = tn[k] as usize;
            for t in 0..table.len() {
                let ik = (t / s) % len;
                if ik > 0 {
                    table[t] += table[t - s];
                }
            }
        }
        PrefixCount { table, tstrides }
    }

    /// Number of member cells in the inclusive box `[lo, hi]`.
    pub fn count(&self, lo: &[u32], hi: &[u32]) -> u64 {
        let d = lo.len();
        let mut total: i64 = 0;
        for mask in 0..(1u32 << d) {
            let mut t = 0u64;
            let mut neg = false;
            for k in 0..d {
                let v = if mask & (1 << k) != 0 {
                    neg = !neg;
                    lo[k] as u64
                } else {
                    hi[k] as u64 + 1
                };
                t += v * self.tstrides[k];
            }
            let x = self.table[t as usize] as i64;
            if neg {
                total -= x
            } else {
                total += x
            }
        }
        total as u64
    }
}

/// A controller: per mode, the allowed inputs of every cell, and the cells where applying an
/// allowed input advances the mode (recurrence only).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Controller {
    /// Number of inputs.
    pub n_u: usize,
    /// Allowed pairs per mode, bitset over `cell * n_u + input`.
    pub allowed: Vec<Vec<u64>>,
    /// Cells where the mode advances to the next one after the step (empty for one mode).
    pub advance: Vec<Vec<bool>>,
}

impl Controller {
    fn new(n_x: usize, n_u: usize, modes: usize) -> Controller {
        let words = (n_x * n_u).div_ceil(64);
        Controller {
            n_u,
            allowed: vec![vec![0u64; words]; modes],
            advance: if modes > 1 {
                vec![vec![false; n_x]; modes]
            } else {
                Vec::new()
            },
        }
    }

    /// The controller of a product game: one mode per automaton state, `allowed[(c * modes + q)
    /// * n_u + u]`; the mode is the automaton's state, updated by the labels (no `advance`).
    pub fn from_product(n_x: usize, n_u: usize, modes: usize, allowed: &[bool]) -> Controller {
        let mut ctl = Controller::new(n_x, n_u, modes);
        ctl.advance = Vec::new();
        for c in 0..n_x {
            for q in 0..modes {
                for u in 0..n_u {
                    if allowed[(c * modes + q) * n_u + u] {
                        ctl.allow(q, c * n_u + u);
                    }
                }
            }
        }
        ctl
    }

    fn allow(&mut self, mode: usize, p: usize) {
        self.allowed[mode][p / 64] |= 1 << (p % 64);
    }

    /// Whether input `u` is allowed in `cell` in `mode`.
    pub fn is_allowed(&self, mode: usize, cell: usize, u: usize) -> bool {
        let p = cell * self.n_u + u;
        self.allowed[mode][p / 64] & (1 << (p % 64)) != 0
    }

    /// Allowed inputs of a cell in a mode.
    pub fn inputs(&self, mode: usize, cell: usize) -> Vec<usize> {
        (0..self.n_u)
            .filter(|&u| self.is_allowed(mode, cell, u))
            .collect()
    }
}

/// Result of a game.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GameResult {
    /// Winning cells.
    pub winning: Vec<bool>,
    /// Reach games: steps to the target; reach-and-stay: the outer iterate that first won the cell
    /// (1-based); `INF` where the cell loses. Empty for safety and recurrence.
    pub value: Vec<u32>,
    /// The controller.
    pub controller: Controller,
}

impl GameResult {
    /// Number of winning cells.
    pub fn winning_cells(&self) -> usize {
        self.winning.iter().filter(|&&w| w).count()
    }
}

/// Cells with some valid pair whose post lies inside `z` (and the cell itself not in `avoid`).
pub fn pre_cells(abs: &Abstraction, z: &[bool], avoid: &[bool]) -> Vec<bool> {
    let pc = PrefixCount::new(&abs.n, z);
    (0..abs.n_x)
        .map(|c| {
            !avoid[c]
                && (0..abs.n_u).any(|u| {
                    let p = c * abs.n_u + u;
                    abs.valid(p) && {
                        let (lo, hi) = abs.post(p);
                        pc.count(lo, hi) == abs.post_volume(p)
                    }
                })
        })
        .collect()
}

/// Reach-avoid `mu Z. (T ∪ pre(Z)) \ A`, by a breadth-first worklist with per-pair counters
/// (SCOTS's algorithm). Value = steps to the target (0 on the target); controller lists, for
/// every winning non-target cell, the inputs whose worst successor value is smaller.
pub fn reach_avoid(abs: &Abstraction, target: &[bool], avoid: &[bool]) -> GameResult {
    let (value, done_at) = reach_values(abs, target, avoid);
    let mut ctl = Controller::new(abs.n_x, abs.n_u, 1);
    for c in 0..abs.n_x {
        let v = value[c];
        if v == INF || v == 0 {
            continue;
        }
        for u in 0..abs.n_u {
            let p = c * abs.n_u + u;
            if done_at[p] != INF && done_at[p] < v {
                ctl.allow(0, p);
            }
        }
    }
    GameResult {
        winning: value.iter().map(|&v| v != INF).collect(),
        value,
        controller: ctl,
    }
}

/// Reach values and, per pair, the largest successor value (INF when some successor loses).
fn reach_values(abs: &Abstraction, target: &[bool], avoid: &[bool]) -> (Vec<u32>, Vec<u32>) {
    let n_u = abs.n_u;
    let keep = |p: usize| !avoid[p / n_u];
    let rev = ReverseIndex::new(abs, keep);
    let np = abs.n_x * n_u;
    let mut count: Vec<u32> = (0..np)
        .map(|p| {
            if abs.valid(p) && keep(p) {
                abs.post_volume(p) as u32
            } else {
                u32::MAX
            }
        })
        .collect();
    let mut done_at = vec![INF; np];
    let mut value = vec![INF; abs.n_x];
    let mut queue = VecDeque::new();
    for c in 0..abs.n_x {
        if target[c] && !avoid[c] {
            value[c] = 0;
            queue.push_back(c);
        }
    }
    while let Some(c) = queue.pop_front() {
        let vc = value[c];
        rev.for_each_containing(abs, c, |p| {
            if count[p] == u32::MAX || count[p] == 0 {
                return;
            }
            count[p] -= 1;
            if count[p] == 0 {
                done_at[p] = vc;
                let s = p / n_u;
                if value[s] == INF && !avoid[s] {
                    value[s] = vc + 1;
                    queue.push_back(s);
                }
            }
        });
    }
    (value, done_at)
}

/// Largest safe region inside `safe` where the cells in `keep_always` never drop out:
/// `nu Y. (safe ∩ pre(Y)) ∪ keep_always`. Returns the region and, per pair, whether its post lies
/// inside it (valid pairs only).
fn nu_safe(
    abs: &Abstraction,
    safe: &[bool],
    keep_always: &[bool],
    avoid: &[bool],
) -> (Vec<bool>, Vec<bool>) {
    let n_u = abs.n_u;
    let np = abs.n_x * n_u;
    let mut in_y: Vec<bool> = (0..abs.n_x)
        .map(|c| !avoid[c] && (safe[c] || keep_always[c]))
        .collect();
    let pc = PrefixCount::new(&abs.n, &in_y);
    let mut inside: Vec<bool> = (0..np)
        .map(|p| {
            abs.valid(p) && !avoid[p / n_u] && {
                let (lo, hi) = abs.post(p);
                pc.count(lo, hi) == abs.post_volume(p)
            }
        })
        .collect();
    let mut alive: Vec<u32> = (0..abs.n_x)
        .map(|c| (0..n_u).filter(|&u| inside[c * n_u + u]).count() as u32)
        .collect();
    let mut queue = VecDeque::new();
    for c in 0..abs.n_x {
        if in_y[c] && !keep_always[c] && alive[c] == 0 {
            in_y[c] = false;
            queue.push_back(c);
        }
    }
    let rev = ReverseIndex::new(abs, |p| !avoid[p / n_u]);
    while let Some(c) = queue.pop_front() {
        rev.for_each_containing(abs, c, |p| {
            if inside[p] {
                inside[p] = false;
                let s = p / n_u;
                alive[s] -= 1;
                if alive[s] == 0 && in_y[s] && !keep_always[s] {
                    in_y[s] = false;
                    queue.push_back(s);
                }
            }
        });
    }
    (in_y, inside)
}

/// Safety `nu Z. S ∩ pre(Z)`; the controller allows every input that keeps the state in Z.
pub fn safety(abs: &Abstraction, safe: &[bool]) -> GameResult {
    let none = vec![false; abs.n_x];
    let (win, inside) = nu_safe(abs, safe, &none, &none);
    let mut ctl = Controller::new(abs.n_x, abs.n_u, 1);
    for (p, &ok) in inside.iter().enumerate() {
        if ok && win[p / abs.n_u] {
            ctl.allow(0, p);
        }
    }
    GameResult {
        winning: win,
        value: Vec::new(),
        controller: ctl,
    }
}

/// Reach-and-stay (eventually always S, avoiding A throughout):
/// `mu Z. nu Y. [(S ∩ pre(Y)) ∪ pre(Z)] \ A`.
pub fn reach_and_stay(abs: &Abstraction, stay: &[bool], avoid: &[bool]) -> GameResult {
    let n_x = abs.n_x;
    let n_u = abs.n_u;
    let mut rank = vec![INF; n_x];
    let mut z = vec![false; n_x];
    let mut k = 0u32;
    loop {
        k += 1;
        let pz = pre_cells(abs, &z, avoid);
        let (y, _) = nu_safe(abs, stay, &pz, avoid);
        let mut grew = false;
        for c in 0..n_x {
            if y[c] && !z[c] {
                z[c] = true;
                rank[c] = k;
                grew = true;
            }
        }
        if !grew {
            break;
        }
    }
    // controller: worst rank over each post
    let st = strides(&abs.n);
    let mut ctl = Controller::new(n_x, n_u, 1);
    for c in 0..n_x {
        let r = rank[c];
        if r == INF {
            continue;
        }
        for u in 0..n_u {
            let p = c * n_u + u;
            if !abs.valid(p) {
                continue;
            }
            let mut worst = 0u32;
            abs.for_each_post_cell(p, &st, |s| worst = worst.max(rank[s]));
            if worst < r || (stay[c] && worst <= r) {
                ctl.allow(0, p);
            }
        }
    }
    GameResult {
        winning: z,
        value: rank,
        controller: ctl,
    }
}

/// Recurrence: visit every target infinitely often while avoiding A (generalised Büchi).
/// The controller has one mode per target: in mode i it steers towards `T_i`; in a cell of
/// `T_i ∩ pre(Z)` it applies an input whose post stays in the winning set Z and advances to mode
/// i+1 (mod the number of targets).
pub fn recurrence(abs: &Abstraction, targets: &[Vec<bool>], avoid: &[bool]) -> GameResult {
    let n_x = abs.n_x;
    let n_u = abs.n_u;
    let m = targets.len().max(1);
    let mut z: Vec<bool> = (0..n_x).map(|c| !avoid[c]).collect();
    let mut reach: Vec<(Vec<bool>, Vec<u32>, Vec<u32>)> = Vec::new();
    loop {
        let pz = pre_cells(abs, &z, avoid);
        reach.clear();
        let mut next = z.clone();
        for t in targets {
            let b: Vec<bool> = (0..n_x).map(|c| t[c] && pz[c]).collect();
            let (value, done_at) = reach_values(abs, &b, avoid);
            for c in 0..n_x {
                next[c] = next[c] && value[c] != INF;
            }
            reach.push((b, value, done_at));
        }
        if next == z {
            break;
        }
        z = next;
    }
    let pc = PrefixCount::new(&abs.n, &z);
    let mut ctl = Controller::new(n_x, n_u, m);
    for (i, (b, value, done_at)) in reach.iter().enumerate() {
        for c in 0..n_x {
            if value[c] == INF {
                continue;
            }
            for u in 0..n_u {
                let p = c * n_u + u;
                if !abs.valid(p) {
                    continue;
                }
                if b[c] {
                    let (lo, hi) = abs.post(p);
                    if pc.count(lo, hi) == abs.post_volume(p) {
                        ctl.allow(i, p);
                    }
                } else if done_at[p] != INF && done_at[p] < value[c] {
                    ctl.allow(i, p);
                }
            }
            if b[c] {
                ctl.advance[i][c] = true;
            }
        }
    }
    if targets.len() <= 1 {
        ctl.advance.clear();
    }
    GameResult {
        winning: z,
        value: Vec::new(),
        controller: ctl,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::grid::{Grid, GridConvention};
    use crate::growth::PairStatus;

    /// A random abstraction on a small 2-D grid with posts of size 1..3 per dimension.
    pub(crate) fn random_abs(seed: u64, nx: u32, ny: u32, n_u: usize) -> Abstraction {
        let g = Grid::new(
            GridConvention::Tile,
            &[0.0, 0.0],
            &[nx as f64, ny as f64],
            &[1.0, 1.0],
        )
        .unwrap();
        let mut a = Abstraction::new(&g, n_u);
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as u32
        };
        for p in 0..a.n_x * n_u {
            if next() % 7 == 0 {
                continue; // out of domain
            }
            let lo = [next() % nx, next() % ny];
            let hi = [
                (lo[0] + next() % 2).min(nx - 1),
                (lo[1] + next() % 3).min(ny - 1),
            ];
            a.set(p, PairStatus::Valid, &lo, &hi);
        }
        a
    }

    pub(crate) fn posts(a: &Abstraction, p: usize) -> Vec<usize> {
        let mut v = vec![];
        a.for_each_post_cell(p, &strides(&a.n), |c| v.push(c));
        v
    }

    fn bf_pre(a: &Abstraction, z: &[bool], avoid: &[bool]) -> Vec<bool> {
        (0..a.n_x)
            .map(|c| {
                !avoid[c]
                    && (0..a.n_u).any(|u| {
                        a.valid(c * a.n_u + u) && posts(a, c * a.n_u + u).iter().all(|&s| z[s])
                    })
            })
            .collect()
    }

    fn bf_mu(f: impl Fn(&[bool]) -> Vec<bool>, n: usize) -> Vec<bool> {
        let mut z = vec![false; n];
        loop {
            let nz = f(&z);
            if nz == z {
                return z;
            }
            z = nz;
        }
    }

    fn bf_nu(f: impl Fn(&[bool]) -> Vec<bool>, n: usize) -> Vec<bool> {
        let mut z = vec![true; n];
        loop {
            let nz = f(&z);
            if nz == z {
                return z;
            }
            z = nz;
        }
    }

    fn or(a: &[bool], b: &[bool]) -> Vec<bool> {
        a.iter().zip(b).map(|(x, y)| *x || *y).collect()
    }
    fn and(a: &[bool], b: &[bool]) -> Vec<bool> {
        a.iter().zip(b).map(|(x, y)| *x && *y).collect()
    }
    fn not(a: &[bool]) -> Vec<bool> {
        a.iter().map(|x| !x).collect()
    }

    fn random_set(seed: u64, n: usize, density: u64) -> Vec<bool> {
        let mut s = seed ^ 0x5555;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 33) % 100 < density
            })
            .collect()
    }

    #[test]
    fn prefix_counts() {
        let n = [5u32, 4, 3];
        let set = random_set(1, 60, 40);
        let pc = PrefixCount::new(&n, &set);
        for lo0 in 0..5u32 {
            for hi0 in lo0..5 {
                let (lo, hi) = ([lo0, 1, 0], [hi0, 3, 2]);
                let mut bf = 0;
                for x in lo[0]..=hi[0] {
                    for y in lo[1]..=hi[1] {
                        for z in lo[2]..=hi[2] {
                            if set[(x + 5 * y + 20 * z) as usize] {
                                bf += 1;
                            }
                        }
                    }
                }
                assert_eq!(pc.count(&lo, &hi), bf);
            }
        }
    }

    #[test]
    fn games_match_brute_force_on_random_abstractions() {
        for seed in 0..40u64 {
            let a = random_abs(seed, 7, 6, 1 + (seed % 3) as usize);
            let n = a.n_x;
            let t = random_set(seed + 100, n, 15);
            let av = random_set(seed + 200, n, 10);
            let s = random_set(seed + 300, n, 70);
            let none = vec![false; n];
            // reach-avoid
            let r = reach_avoid(&a, &t, &av);
            let bf = bf_mu(
                |z| and(&or(&and(&t, &not(&av)), &bf_pre(&a, z, &av)), &not(&av)),
                n,
            );
            assert_eq!(r.winning, bf, "reach-avoid seed {seed}");
            // safety
            let sg = safety(&a, &s);
            let bf = bf_nu(|z| and(&s, &bf_pre(&a, z, &none)), n);
            assert_eq!(sg.winning, bf, "safety seed {seed}");
            // reach-and-stay with avoid
            let rs = reach_and_stay(&a, &s, &av);
            let bf = bf_mu(
                |z| {
                    bf_nu(
                        |y| {
                            and(
                                &or(&and(&s, &bf_pre(&a, y, &av)), &bf_pre(&a, z, &av)),
                                &not(&av),
                            )
                        },
                        n,
                    )
                },
                n,
            );
            assert_eq!(rs.winning, bf, "reach-and-stay seed {seed}");
            // recurrence with two targets
            let t2 = random_set(seed + 400, n, 20);
            let rc = recurrence(&a, &[t.clone(), t2.clone()], &av);
            let bf = bf_nu(
                |z| {
                    let pz = bf_pre(&a, z, &av);
                    let r1 = bf_mu(
                        |y| and(&or(&and(&t, &pz), &bf_pre(&a, y, &av)), &not(&av)),
                        n,
                    );
                    let r2 = bf_mu(
                        |y| and(&or(&and(&t2, &pz), &bf_pre(&a, y, &av)), &not(&av)),
                        n,
                    );
                    and(&and(&r1, &r2), &not(&av))
                },
                n,
            );
            assert_eq!(rc.winning, bf, "recurrence seed {seed}");
            check_controllers(&a, &r, &sg, &rs, &s, &av);
        }
    }

    /// Every controlled step stays winning; reach steps lower the value.
    fn check_controllers(
        a: &Abstraction,
        r: &GameResult,
        sg: &GameResult,
        rs: &GameResult,
        s: &[bool],
        av: &[bool],
    ) {
        for c in 0..a.n_x {
            for u in 0..a.n_u {
                let p = c * a.n_u + u;
                if r.controller.is_allowed(0, c, u) {
                    assert!(posts(a, p).iter().all(|&q| r.value[q] < r.value[c]));
                }
                if sg.controller.is_allowed(0, c, u) {
                    assert!(posts(a, p).iter().all(|&q| sg.winning[q]));
                }
                if rs.controller.is_allowed(0, c, u) {
                    let post = posts(a, p);
                    assert!(post.iter().all(|&q| rs.winning[q] && !av[q]));
                    let worst = post.iter().map(|&q| rs.value[q]).max().unwrap();
                    assert!(worst < rs.value[c] || (s[c] && worst <= rs.value[c]));
                }
            }
            if r.winning[c] && r.value[c] > 0 {
                assert!(!r.controller.inputs(0, c).is_empty());
            }
            if sg.winning[c] {
                assert!(!sg.controller.inputs(0, c).is_empty());
            }
            if rs.winning[c] {
                assert!(!rs.controller.inputs(0, c).is_empty());
            }
        }
    }

    #[test]
    fn hand_made_chain() {
        // 1-D chain of 5 cells, input 0 moves one cell right, input 1 stays; target cell 4
        let g = Grid::new(GridConvention::Tile, &[0.0], &[5.0], &[1.0]).unwrap();
        let mut a = Abstraction::new(&g, 2);
        for c in 0..5u32 {
            let r = (c + 1).min(4);
            a.set(c as usize * 2, PairStatus::Valid, &[r], &[r]);
            a.set(c as usize * 2 + 1, PairStatus::Valid, &[c], &[c]);
        }
        let t = vec![false, false, false, false, true];
        let none = vec![false; 5];
        let r = reach_avoid(&a, &t, &none);
        assert_eq!(r.value, vec![4, 3, 2, 1, 0]);
        // staying never makes progress: only input 0 is listed
        for c in 0..4 {
            assert_eq!(r.controller.inputs(0, c), vec![0]);
        }
        assert!(r.controller.inputs(0, 4).is_empty());
        // an obstacle at 2 cuts cells 0 and 1 off
        let av = vec![false, false, true, false, false];
        let r = reach_avoid(&a, &t, &av);
        assert_eq!(r.winning, vec![false, false, false, true, true]);
        // a target cell that is also an obstacle does not count
        let r = reach_avoid(&a, &t, &[false, false, false, false, true]);
        assert_eq!(r.winning_cells(), 0);
        // reach-and-stay in {3, 4}: everybody wins; in cell 3 staying is allowed (in S)
        let s = vec![false, false, false, true, true];
        let rs = reach_and_stay(&a, &s, &none);
        assert!(rs.winning.iter().all(|&w| w));
        assert_eq!(rs.controller.inputs(0, 3), vec![0, 1]);
        assert_eq!(rs.controller.inputs(0, 0), vec![0]);
        // safety in {0, 1}: only by staying
        let sg = safety(&a, &[true, true, false, false, false]);
        assert_eq!(sg.winning, vec![true, true, false, false, false]);
        assert_eq!(sg.controller.inputs(0, 1), vec![1]);
    }

    #[test]
    fn recurrence_needs_memory() {
        // 1-D ring of 4 cells: input 0 moves right (wrapping), input 1 moves left; targets 0 and 2
        let g = Grid::new(GridConvention::Tile, &[0.0], &[4.0], &[1.0]).unwrap();
        let mut a = Abstraction::new(&g, 2);
        for c in 0..4u32 {
            a.set(
                c as usize * 2,
                PairStatus::Valid,
                &[(c + 1) % 4],
                &[(c + 1) % 4],
            );
            a.set(
                c as usize * 2 + 1,
                PairStatus::Valid,
                &[(c + 3) % 4],
                &[(c + 3) % 4],
            );
        }
        let t0 = vec![true, false, false, false];
        let t2 = vec![false, false, true, false];
        let none = vec![false; 4];
        let r = recurrence(&a, &[t0, t2], &none);
        assert!(r.winning.iter().all(|&w| w));
        assert!(r.controller.advance[0][0]);
        assert!(r.controller.advance[1][2]);
        // obstacle at 1 and 3: cannot move between the targets
        let r = recurrence(
            &a,
            &[
                vec![true, false, false, false],
                vec![false, false, true, false],
            ],
            &[false, true, false, true],
        );
        assert_eq!(r.winning_cells(), 0);
    }
}
