//! Games on the abstraction (SCOTS's fixed points), working on the post boxes directly.
//!
//! Memory stays `O(n_x n_u)`: instead of explicit predecessor lists, pairs are bucketed by the
//! lower corner of their post box ([`ReverseIndex`], four bytes a pair); the pairs whose post
//! contains a cell `c` are found among the buckets of the window `[c - E + 1, c]`, E the largest
//! post extent. Box containment in a set uses summed-area tables ([`PrefixCount`]).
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
//!
//! Every fixed point runs on the current rayon pool: the attractors are computed layer by layer
//! (all cells of value k, in parallel, decrement the counters of their predecessors with atomic
//! operations; a cell whose counter reaches zero gets value k + 1), the greatest fixed points
//! remove cells frontier by frontier. A layer's set, and so every value and every controller, is
//! the one the sequential worklist gives, whatever the order the threads take (tested against
//! brute force, and across pool sizes).

use crate::abstraction::Abstraction;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU32, AtomicU64, AtomicU8, Ordering::Relaxed};

/// Value of a cell that does not win.
pub const INF: u32 = u32::MAX;

/// Cells or pairs per parallel task of the per-item loops.
const GRAIN: usize = 4096;

/// Cells per parallel task of the loops over the pairs of a range of cells.
const CELLS: usize = 256;

/// `v` seen as atomics, for the parallel fill of a plain array.
pub(crate) fn atomic_u32(v: &mut [u32]) -> &[AtomicU32] {
    // SAFETY: AtomicU32 has the size, alignment and bit validity of u32, and the exclusive borrow
    // of `v` keeps any other access out for the lifetime of the result.
    unsafe { &*(v as *mut [u32] as *const [AtomicU32]) }
}

/// `v` seen as atomics ([`atomic_u32`] for `u16`).
fn atomic_u16(v: &mut [u16]) -> &[AtomicU16] {
    // SAFETY: AtomicU16 has the size, alignment and bit validity of u16, and the exclusive borrow
    // of `v` keeps any other access out for the lifetime of the result.
    unsafe { &*(v as *mut [u16] as *const [AtomicU16]) }
}

/// `v` seen as atomics ([`atomic_u32`] for `u8`).
fn atomic_u8(v: &mut [u8]) -> &[AtomicU8] {
    // SAFETY: AtomicU8 has the size, alignment and bit validity of u8, and the exclusive borrow
    // of `v` keeps any other access out for the lifetime of the result.
    unsafe { &*(v as *mut [u8] as *const [AtomicU8]) }
}

/// Pairs bucketed by the lower corner of their post.
pub struct ReverseIndex {
    start: Vec<u64>,
    pairs: Vec<u32>,
    extent: Vec<u32>,
    strides: Vec<u64>,
    n: Vec<u32>,
}

impl ReverseIndex {
    /// Builds the index over the valid pairs for which `keep(pair)` holds. Within a bucket the
    /// pairs are in increasing order.
    ///
    /// # Panics
    /// When the abstraction has more than `u32::MAX` pairs (the plan refuses such a run first).
    pub fn new(abs: &Abstraction, keep: impl Fn(usize) -> bool + Sync) -> ReverseIndex {
        let d = abs.dim;
        let strides = strides(&abs.n);
        let np = abs.pairs();
        assert!(np <= u32::MAX as usize, "{np} pairs do not fit the index");
        let count: Vec<AtomicU64> = (0..abs.n_x + 1).map(|_| AtomicU64::new(0)).collect();
        let corner = |lo: &[u32]| -> usize {
            lo.iter()
                .zip(&strides)
                .map(|(&i, &s)| i as u64 * s)
                .sum::<u64>() as usize
        };
        let chunks = abs.n_x.div_ceil(CELLS);
        let cells = |i: usize| i * CELLS..((i + 1) * CELLS).min(abs.n_x);
        let extent = (0..chunks)
            .into_par_iter()
            .map(|i| {
                let mut ext = vec![1u32; d];
                abs.for_each_valid_post(cells(i), |p, lo, hi| {
                    if keep(p) {
                        count[corner(lo) + 1].fetch_add(1, Relaxed);
                        for k in 0..d {
                            ext[k] = ext[k].max(hi[k] - lo[k] + 1);
                        }
                    }
                });
                ext
            })
            .reduce(
                || vec![1u32; d],
                |a, b| a.iter().zip(&b).map(|(x, y)| *x.max(y)).collect(),
            );
        let mut start: Vec<u64> = count.into_iter().map(AtomicU64::into_inner).collect();
        for c in 0..abs.n_x {
            start[c + 1] += start[c];
        }
        let fill: Vec<AtomicU64> = start.iter().map(|&s| AtomicU64::new(s)).collect();
        let mut pairs = vec![0u32; start[abs.n_x] as usize];
        {
            let slots = atomic_u32(&mut pairs);
            (0..chunks).into_par_iter().for_each(|i| {
                abs.for_each_valid_post(cells(i), |p, lo, _| {
                    if keep(p) {
                        let c = corner(lo);
                        slots[fill[c].fetch_add(1, Relaxed) as usize].store(p as u32, Relaxed);
                    }
                });
            });
        }
        // the threads filled each bucket in some order: sorted, the index is the same every time
        let mut buckets: Vec<&mut [u32]> = Vec::with_capacity(abs.n_x);
        let mut rest = pairs.as_mut_slice();
        for c in 0..abs.n_x {
            let (b, r) = rest.split_at_mut((start[c + 1] - start[c]) as usize);
            buckets.push(b);
            rest = r;
        }
        buckets
            .par_iter_mut()
            .with_min_len(GRAIN)
            .for_each(|b| b.sort_unstable());
        drop(buckets);
        ReverseIndex {
            start,
            pairs,
            extent,
            strides,
            n: abs.n.clone(),
        }
    }

    /// About how many pairs [`ReverseIndex::for_each_containing`] looks at for one cell: the cells
    /// of its window (the largest post's extent in each dimension) times the inputs.
    pub(crate) fn work(&self, n_u: usize) -> usize {
        self.extent
            .iter()
            .fold(n_u, |w, &e| w.saturating_mul(e as usize))
    }

    /// Calls `f(pair)` for every indexed pair whose post contains cell `c`.
    pub fn for_each_containing(&self, abs: &Abstraction, c: usize, mut f: impl FnMut(usize)) {
        let d = self.n.len();
        let (mut ci, mut wlo) = (vec![0u32; d], vec![0u32; d]);
        let mut rest = c;
        for k in 0..d {
            ci[k] = (rest % self.n[k] as usize) as u32;
            rest /= self.n[k] as usize;
            wlo[k] = ci[k].saturating_sub(self.extent[k] - 1);
        }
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
                // the bucket is the post's lower corner: its upper corner is idx + extent
                if (0..d).all(|k| idx[k] + abs.extent(p as usize, k) >= ci[k]) {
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
        Controller {
            n_u,
            allowed: (0..modes)
                .map(|q| {
                    bitset_from_fn(n_x * n_u, 0, |p, _, _| {
                        allowed[((p / n_u) * modes + q) * n_u + p % n_u]
                    })
                })
                .collect(),
            advance: Vec::new(),
        }
    }

    /// A controller of one mode with the allowed pairs `allowed` (a bitset over pairs).
    fn single(n_u: usize, allowed: Vec<u64>) -> Controller {
        Controller {
            n_u,
            allowed: vec![allowed],
            advance: Vec::new(),
        }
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

/// A bitset whose bits the threads set and clear concurrently.
pub(crate) struct AtomicBits(Vec<AtomicU64>);

impl AtomicBits {
    /// `n` bits, all clear.
    pub(crate) fn new(n: usize) -> AtomicBits {
        AtomicBits((0..n.div_ceil(64)).map(|_| AtomicU64::new(0)).collect())
    }

    pub(crate) fn from_fn(
        n: usize,
        d: usize,
        f: impl Fn(usize, &mut [u32], &mut [u32]) -> bool + Sync,
    ) -> AtomicBits {
        AtomicBits(
            bitset_from_fn(n, d, f)
                .into_iter()
                .map(AtomicU64::new)
                .collect(),
        )
    }

    pub(crate) fn get(&self, i: usize) -> bool {
        self.0[i / 64].load(Relaxed) & (1 << (i % 64)) != 0
    }

    pub(crate) fn set(&self, i: usize) {
        self.0[i / 64].fetch_or(1 << (i % 64), Relaxed);
    }

    pub(crate) fn into_bits(self) -> Vec<u64> {
        self.0.into_iter().map(AtomicU64::into_inner).collect()
    }

    /// Clears bit i; whether it was set (exactly one caller sees `true`).
    pub(crate) fn take(&self, i: usize) -> bool {
        let m = 1u64 << (i % 64);
        self.0[i / 64].fetch_and(!m, Relaxed) & m != 0
    }
}

/// The bitset of `n` bits with bit i = `f(i, lo, hi)`, each word computed on the rayon pool
/// (`lo` and `hi`: scratch corners of `d` entries for `f`).
fn bitset_from_fn(
    n: usize,
    d: usize,
    f: impl Fn(usize, &mut [u32], &mut [u32]) -> bool + Sync,
) -> Vec<u64> {
    (0..n.div_ceil(64))
        .into_par_iter()
        .with_min_len(GRAIN / 64)
        .map(|w| {
            let (mut lo, mut hi) = (vec![0u32; d], vec![0u32; d]);
            (w * 64..(w * 64 + 64).min(n))
                .filter(|&i| f(i, &mut lo, &mut hi))
                .fold(0u64, |acc, i| acc | 1 << (i % 64))
        })
        .collect()
}

/// `f(i)` for `i` in `0..n` on the rayon pool, in order.
fn par_map<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync + Send) -> Vec<T> {
    (0..n).into_par_iter().with_min_len(GRAIN).map(f).collect()
}

/// Whether valid pair p's post lies inside the set `pc` counts.
fn post_inside(
    abs: &Abstraction,
    pc: &PrefixCount,
    p: usize,
    lo: &mut [u32],
    hi: &mut [u32],
) -> bool {
    abs.post_into(p, lo, hi);
    pc.count(lo, hi) == abs.post_volume(p)
}

/// Cells with some valid pair whose post lies inside `z` (and the cell itself not in `avoid`).
pub fn pre_cells(abs: &Abstraction, z: &[bool], avoid: &[bool]) -> Vec<bool> {
    let pc = PrefixCount::new(&abs.n, z);
    let d = abs.dim;
    (0..abs.n_x)
        .into_par_iter()
        .with_min_len(GRAIN)
        .map_init(
            || (vec![0u32; d], vec![0u32; d]),
            |(lo, hi), c| {
                !avoid[c]
                    && (0..abs.n_u).any(|u| {
                        let p = c * abs.n_u + u;
                        abs.valid(p) && post_inside(abs, &pc, p, lo, hi)
                    })
            },
        )
        .collect()
}

/// Reach-avoid `mu Z. (T ∪ pre(Z)) \ A`, by a breadth-first worklist with per-pair counters
/// (SCOTS's algorithm). Value = steps to the target (0 on the target); controller lists, for
/// every winning non-target cell, the inputs whose worst successor value is smaller.
pub fn reach_avoid(abs: &Abstraction, target: &[bool], avoid: &[bool]) -> GameResult {
    let (value, allowed) = reach_values(abs, target, avoid);
    GameResult {
        winning: value.iter().map(|&v| v != INF).collect(),
        value,
        controller: Controller::single(abs.n_u, allowed),
    }
}

/// Reach values: 0 on the target cells outside `avoid`, k + 1 on a cell outside `avoid` with a
/// pair whose post's worst value is k (and none smaller), `INF` elsewhere; and the pairs of the
/// cells of value k + 1 whose post's worst value is k (a bitset: the inputs that lower the value).
///
/// Layer by layer: the cells of value k, on the pool, decrement the counter of every indexed pair
/// whose post contains them; the pair that reaches zero has a post of worst value k, and its cell,
/// if still without value, gets k + 1. Which thread claims a cell changes nothing: the value is
/// k + 1 whoever does, and a pair lowers the value exactly when its cell's value is k + 1 once
/// its counter reaches zero in layer k (a cell of a smaller value was won by an earlier layer).
fn reach_values(abs: &Abstraction, target: &[bool], avoid: &[bool]) -> (Vec<u32>, Vec<u64>) {
    reach_values_with(abs, target, avoid, 1)
}

/// [`reach_values`] with counters of the fewest bytes, at least `narrowest` (1, 2 or 4), that
/// count every counted post's cells (a quarter of the memory of four-byte counters, the game's
/// largest array, on the vehicle; the values are the same whatever the width).
fn reach_values_with(
    abs: &Abstraction,
    target: &[bool],
    avoid: &[bool],
    narrowest: usize,
) -> (Vec<u32>, Vec<u64>) {
    let n_u = abs.n_u;
    let keep = |p: usize| !avoid[p / n_u];
    let rev = ReverseIndex::new(abs, keep);
    let counted = |p: usize| abs.valid(p) && keep(p);
    let lowers = AtomicBits::new(abs.pairs());
    let mut value: Vec<u32> = (0..abs.n_x)
        .map(|c| if target[c] && !avoid[c] { 0 } else { INF })
        .collect();
    let preds = CellPreds { abs, rev: &rev };
    let largest = (0..abs.pairs())
        .into_par_iter()
        .with_min_len(GRAIN)
        .filter(|&p| counted(p))
        .map(|p| abs.post_volume(p))
        .max()
        .unwrap_or(0);
    let (v, l) = (&mut value, &lowers);
    if narrowest <= 1 && largest < u8::MAX as u64 {
        attract_counting(abs, &preds, counted, u8::MAX, |v| v as u8, atomic_u8, v, l);
    } else if narrowest <= 2 && largest < u16::MAX as u64 {
        attract_counting(
            abs,
            &preds,
            counted,
            u16::MAX,
            |v| v as u16,
            atomic_u16,
            v,
            l,
        );
    } else {
        let of = |v: u64| v.min(u32::MAX as u64 - 1) as u32;
        attract_counting(abs, &preds, counted, u32::MAX, of, atomic_u32, v, l);
    }
    (value, lowers.into_bits())
}

/// [`attract`] from the states of value 0 in `value`, with a counter of type `T` per pair (seen
/// as the atomics `A` by `view`): `of(cells of its post)` for a pair that `counted` says is
/// counted, `none` (the type's largest value: not counted) for any other.
#[allow(clippy::too_many_arguments)]
fn attract_counting<T: Copy + Send + Sync, A: Counter>(
    abs: &Abstraction,
    preds: &impl Preds,
    counted: impl Fn(usize) -> bool + Sync + Send,
    none: T,
    of: impl Fn(u64) -> T + Sync + Send,
    view: fn(&mut [T]) -> &[A],
    value: &mut [u32],
    lowers: &AtomicBits,
) {
    let n_u = abs.n_u;
    let mut count = par_map(abs.pairs(), |p| {
        if counted(p) {
            of(abs.post_volume(p))
        } else {
            none
        }
    });
    attract(preds, view(&mut count), value, &[], |p| p / n_u, lowers);
}

/// The predecessors of the states of a game: for a state, the counters its winning decrements
/// (pairs, or product pairs), each once per post cell it is in.
pub(crate) trait Preds: Sync {
    /// Calls `f(i)` for every counter `i` that state `s` counts in.
    fn for_each_pred(&self, s: usize, f: impl FnMut(usize));

    /// About how many pairs [`Preds::for_each_pred`] looks at for one state (what decides
    /// whether a frontier is worth the pool).
    fn work(&self) -> usize;
}

/// The built-in games' predecessors: the pairs whose post holds a cell.
struct CellPreds<'a> {
    abs: &'a Abstraction,
    rev: &'a ReverseIndex,
}

impl Preds for CellPreds<'_> {
    fn for_each_pred(&self, s: usize, f: impl FnMut(usize)) {
        self.rev.for_each_containing(self.abs, s, f);
    }

    fn work(&self) -> usize {
        self.rev.work(self.abs.n_u)
    }
}

/// A counter the threads decrement; `u32::MAX` / `u64::MAX` stands for "not counted", and a
/// counter at zero (completed before any move: its state is seeded) is left alone. A counted
/// counter starts at the number of decrements it can get, so it never goes below zero.
pub(crate) trait Counter: Sync {
    /// Decrements a counted counter; whether it reached zero (exactly one caller sees `true`).
    fn completes(&self) -> bool;
}

impl Counter for AtomicU8 {
    fn completes(&self) -> bool {
        let c = self.load(Relaxed);
        c != u8::MAX && c != 0 && self.fetch_sub(1, Relaxed) == 1
    }
}

impl Counter for AtomicU16 {
    fn completes(&self) -> bool {
        let c = self.load(Relaxed);
        c != u16::MAX && c != 0 && self.fetch_sub(1, Relaxed) == 1
    }
}

impl Counter for AtomicU32 {
    fn completes(&self) -> bool {
        let c = self.load(Relaxed);
        c != u32::MAX && c != 0 && self.fetch_sub(1, Relaxed) == 1
    }
}

impl Counter for AtomicU64 {
    fn completes(&self) -> bool {
        let c = self.load(Relaxed);
        c != u64::MAX && c != 0 && self.fetch_sub(1, Relaxed) == 1
    }
}

/// The attractor of the states of value 0 in `value` (`INF` elsewhere; the states in `seeds1`
/// already hold value 1: their counters completed before any move), layer by layer on the rayon
/// pool: every state of value k decrements the counters of its predecessors, a counter that
/// reaches zero is the counter `i` of state `state_of(i)`, which gets value k + 1 if it has none
/// yet, and `lowers` gets bit `i` when its state's value is then k + 1 (the counter's last
/// successor is one below the state: the move lowers the value).
///
/// A counter that would be decremented below zero is not counted (`u32::MAX`) or already at zero
/// when its state is seeded. The values are those of a breadth-first search by layers, the same
/// whatever the order the threads take, and so are the bits of `lowers`.
pub(crate) fn attract<C: Counter>(
    preds: &impl Preds,
    count: &[C],
    value: &mut [u32],
    seeds1: &[u32],
    state_of: impl Fn(usize) -> usize + Sync,
    lowers: &AtomicBits,
) {
    let mut frontier: Vec<u32> = (0..value.len())
        .filter(|&s| value[s] == 0)
        .map(|s| s as u32)
        .collect();
    let value = atomic_u32(value);
    let mut k = 0u32;
    // layer 0 may be empty and layer 1 not (the seeds)
    while !frontier.is_empty() || (k == 0 && !seeds1.is_empty()) {
        let mut next = expand(&frontier, preds.work(), |won, s2| {
            preds.for_each_pred(s2 as usize, |i| {
                if !count[i].completes() {
                    return;
                }
                let t = state_of(i);
                match value[t].compare_exchange(INF, k + 1, Relaxed, Relaxed) {
                    Ok(_) => {
                        won.push(t as u32);
                        lowers.set(i);
                    }
                    Err(v) if v == k + 1 => lowers.set(i),
                    Err(_) => {}
                }
            });
        });
        if k == 0 {
            next.extend_from_slice(seeds1);
            next.sort_unstable();
        }
        frontier = next;
        k += 1;
    }
}

/// A frontier whose states look at fewer pairs than this in all is expanded on the calling
/// thread: a dispatch to the pool costs more than it saves there (DC-DC's safety game removes
/// hundreds of thin frontiers), while the vehicle's reach game has frontiers of a few hundred
/// states that each look at thousands of pairs.
const INLINE_WORK: usize = 1 << 14;

/// Below this many states a frontier is sorted on the calling thread.
const INLINE_SORT: usize = 4096;

/// The next frontier, sorted: `step(out, s)` for every state `s` of `frontier`, on the pool when
/// the frontier's work (`work` pairs a state) is large and inline when it is small. The states
/// `step` pushes are claimed atomically (each once), so the sorted result does not depend on
/// which thread pushed what.
fn expand(frontier: &[u32], work: usize, step: impl Fn(&mut Vec<u32>, u32) + Sync) -> Vec<u32> {
    let mut next: Vec<u32> = if frontier.len().saturating_mul(work) < INLINE_WORK {
        let mut out = Vec::new();
        for &s in frontier {
            step(&mut out, s);
        }
        out
    } else {
        frontier
            .par_iter()
            .fold(Vec::new, |mut out, &s| {
                step(&mut out, s);
                out
            })
            .flatten_iter()
            .collect()
    };
    if next.len() < INLINE_SORT {
        next.sort_unstable();
    } else {
        next.par_sort_unstable();
    }
    next
}

/// Largest safe region inside `safe` where the cells in `keep_always` never drop out:
/// `nu Y. (safe ∩ pre(Y)) ∪ keep_always`. Returns the region and, per pair as a bitset, whether
/// its post lies inside it (valid pairs outside `avoid` only).
///
/// Frontier by frontier: each removed cell, on the pool, clears the bit of every pair whose post
/// contains it; the cell whose last such pair is cleared leaves the region too. The greatest
/// fixed point is unique, so the order the threads take does not show.
fn nu_safe(
    abs: &Abstraction,
    safe: &[bool],
    keep_always: &[bool],
    avoid: &[bool],
) -> (Vec<bool>, Vec<u64>) {
    let n_u = abs.n_u;
    let d = abs.dim;
    let in_y0: Vec<bool> = (0..abs.n_x)
        .map(|c| !avoid[c] && (safe[c] || keep_always[c]))
        .collect();
    let pc = PrefixCount::new(&abs.n, &in_y0);
    let inside = AtomicBits::from_fn(abs.pairs(), d, |p, lo, hi| {
        abs.valid(p) && !avoid[p / n_u] && post_inside(abs, &pc, p, lo, hi)
    });
    let mut alive = par_map(abs.n_x, |c| {
        (0..n_u).filter(|&u| inside.get(c * n_u + u)).count() as u32
    });
    let alive = atomic_u32(&mut alive);
    let in_y: Vec<AtomicBool> = in_y0.iter().map(|&b| AtomicBool::new(b)).collect();
    let frontier: Vec<u32> = (0..abs.n_x)
        .filter(|&c| in_y0[c] && !keep_always[c] && alive[c].load(Relaxed) == 0)
        .map(|c| c as u32)
        .collect();
    for &c in &frontier {
        in_y[c as usize].store(false, Relaxed);
    }
    let rev = ReverseIndex::new(abs, |p| !avoid[p / n_u]);
    let preds = CellPreds { abs, rev: &rev };
    let state_of = |p: usize| p / n_u;
    remove(
        &preds,
        frontier,
        &inside,
        alive,
        &in_y,
        state_of,
        state_of,
        |s| !keep_always[s],
    );
    let in_y = in_y.into_iter().map(AtomicBool::into_inner).collect();
    (in_y, inside.into_bits())
}

/// The greatest fixed point's removals, frontier by frontier on the rayon pool: every removed
/// state (starting with `frontier`, already out of `in_z`) clears the bit in `inside` of each of
/// its predecessors' counters; the counter `i` whose bit it clears takes one off
/// `alive[alive_of(i)]`, and when that reaches zero the state `state_of(i)` leaves `in_z` unless
/// `may_leave` says it stays. The fixed point is unique, so the order the threads take does not
/// show in `in_z` or `inside`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn remove(
    preds: &impl Preds,
    mut frontier: Vec<u32>,
    inside: &AtomicBits,
    alive: &[AtomicU32],
    in_z: &[AtomicBool],
    alive_of: impl Fn(usize) -> usize + Sync,
    state_of: impl Fn(usize) -> usize + Sync,
    may_leave: impl Fn(usize) -> bool + Sync,
) {
    while !frontier.is_empty() {
        frontier = expand(&frontier, preds.work(), |out, s2| {
            preds.for_each_pred(s2 as usize, |i| {
                if inside.take(i) && alive[alive_of(i)].fetch_sub(1, Relaxed) == 1 {
                    let t = state_of(i);
                    if may_leave(t) && in_z[t].swap(false, Relaxed) {
                        out.push(t as u32);
                    }
                }
            });
        });
    }
}

fn bit(bits: &[u64], i: usize) -> bool {
    bits[i / 64] & (1 << (i % 64)) != 0
}

/// Safety `nu Z. S ∩ pre(Z)`; the controller allows every input that keeps the state in Z.
pub fn safety(abs: &Abstraction, safe: &[bool]) -> GameResult {
    let none = vec![false; abs.n_x];
    let (win, inside) = nu_safe(abs, safe, &none, &none);
    let n_u = abs.n_u;
    let allowed = bitset_from_fn(abs.pairs(), 0, |p, _, _| bit(&inside, p) && win[p / n_u]);
    GameResult {
        winning: win,
        value: Vec::new(),
        controller: Controller::single(n_u, allowed),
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
    let allowed = bitset_from_fn(abs.pairs(), 0, |p, _, _| {
        let (c, r) = (p / n_u, rank[p / n_u]);
        if r == INF || !abs.valid(p) {
            return false;
        }
        let mut worst = 0u32;
        abs.for_each_post_cell(p, &st, |s| worst = worst.max(rank[s]));
        worst < r || (stay[c] && worst <= r)
    });
    GameResult {
        winning: z,
        value: rank,
        controller: Controller::single(n_u, allowed),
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
    let mut reach: Vec<(Vec<bool>, Vec<u32>, Vec<u64>)> = Vec::new();
    loop {
        let pz = pre_cells(abs, &z, avoid);
        reach.clear();
        let mut next = z.clone();
        for t in targets {
            let b: Vec<bool> = (0..n_x).map(|c| t[c] && pz[c]).collect();
            let (value, lowers) = reach_values(abs, &b, avoid);
            for c in 0..n_x {
                next[c] = next[c] && value[c] != INF;
            }
            reach.push((b, value, lowers));
        }
        if next == z {
            break;
        }
        z = next;
    }
    let pc = PrefixCount::new(&abs.n, &z);
    let d = abs.dim;
    let mut ctl = Controller::new(n_x, n_u, m);
    for (i, (b, value, lowers)) in reach.iter().enumerate() {
        ctl.allowed[i] = bitset_from_fn(abs.pairs(), d, |p, lo, hi| {
            let c = p / n_u;
            if value[c] == INF || !abs.valid(p) {
                return false;
            }
            if b[c] {
                post_inside(abs, &pc, p, lo, hi)
            } else {
                bit(lowers, p)
            }
        });
        for c in 0..n_x {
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

    /// Two- and four-byte counters (taken when a post has more cells than fewer bytes count)
    /// give the values and lowering inputs one-byte counters give, on random abstractions.
    #[test]
    fn counters_of_every_width_give_the_same_game() {
        let mut layered = 0;
        for seed in 0..20u64 {
            let a = random_abs(seed, 7, 6, 1 + (seed % 3) as usize);
            let t = random_set(seed + 100, a.n_x, 15);
            let av = random_set(seed + 200, a.n_x, 10);
            let one = reach_values_with(&a, &t, &av, 1);
            layered += one.0.iter().any(|&v| v > 0 && v != INF) as usize;
            for bytes in [2, 4] {
                assert_eq!(
                    reach_values_with(&a, &t, &av, bytes),
                    one,
                    "seed {seed}, {bytes} bytes"
                );
            }
        }
        assert!(
            layered > 10,
            "most games have layers beyond the target: {layered}"
        );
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

    /// Every game gives the same values and controllers on pools of 1, 2 and 5 threads (the
    /// threads race for the cells of a layer; the result must not show it).
    #[test]
    fn games_do_not_depend_on_the_pool() {
        for seed in 0..6u64 {
            let a = random_abs(seed, 60, 50, 4);
            let n = a.n_x;
            let t = random_set(seed + 100, n, 3);
            let av = random_set(seed + 200, n, 8);
            let s = random_set(seed + 300, n, 80);
            let t2 = random_set(seed + 400, n, 3);
            let solve = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| {
                    vec![
                        reach_avoid(&a, &t, &av),
                        safety(&a, &s),
                        reach_and_stay(&a, &s, &av),
                        recurrence(&a, &[t.clone(), t2.clone()], &av),
                    ]
                })
            };
            let one = solve(1);
            assert!(one[0].winning_cells() > t.iter().filter(|&&x| x).count());
            assert_eq!(solve(2), one, "seed {seed}, 2 threads");
            assert_eq!(solve(5), one, "seed {seed}, 5 threads");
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
                // exactly the inputs whose worst successor value is smaller
                let v = r.value[c];
                let lowers =
                    a.valid(p) && v != INF && v != 0 && posts(a, p).iter().all(|&q| r.value[q] < v);
                assert_eq!(r.controller.is_allowed(0, c, u), lowers, "pair {p}");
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
