//! Decision trees over cell indices (and the mode), learned greedily and checked exactly.
//!
//! Every split tests one axis's *integer* index against a threshold (`index < at` goes left):
//! on a state axis that is a cell face, so each cell lies wholly inside one leaf and the tree is
//! right for every point of a cell as soon as it is right for the cell's index. The check
//! ([`check`]) evaluates the finished tree at every (mode, cell) — nothing is sampled — and
//! compares it with the controller.
//!
//! The learner is the classic greedy one (split that minimises the weighted entropy of the
//! points' labels, stop when a node is pure), with two differences from dtControl: the domain
//! is every cell of the grid (cells without a controller must come out as "no guarantee", not
//! as whatever input the tree happens to give them), and a node is pure as soon as one leaf can
//! be right for all its cells (one common input when determinising). Nodes are boxes of
//! indices, so the candidate splits of a node are scored in one pass per axis.

use serde::Serialize;

/// What a controller says in one (mode, cell).
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum Class {
    /// No input is guaranteed: outside the winning domain (or no controller in this mode).
    NoGuarantee,
    /// The specification is met here: no input is needed (a reach-avoid target).
    Met,
    /// These inputs are allowed (sorted input ids); `advance`: a recurrence controller moves to
    /// its next mode after the step.
    Inputs {
        /// Allowed input ids, sorted.
        set: Vec<u32>,
        /// Whether the mode advances after the step.
        advance: bool,
    },
}

/// How the compiled controller chooses among the allowed inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Determinize {
    /// Keep every allowed input: each leaf lists the set (the permissive controller).
    KeepAll,
    /// One input per cell, chosen to make the tree small (the most frequent allowed input of a
    /// node's cells, as dtControl's MaxFreq, decided again at every node).
    OneInput,
}

/// A leaf's decision.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum Leaf {
    /// "No guarantee here".
    NoGuarantee,
    /// The specification is met; no input is needed.
    Met,
    /// Apply one of these inputs (the first is the one applied); advance the mode after the
    /// step when `advance`.
    Inputs {
        /// Input ids (a single one when determinised).
        inputs: Vec<u32>,
        /// Whether the mode advances after the step.
        advance: bool,
    },
}

/// A node in preorder: a split's left child is the next node.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub enum Node {
    /// `index[axis] < at` goes to the next node, else to `right`.
    Split {
        /// Axis: a state dimension, or (= the state dimension) the mode.
        axis: u32,
        /// Threshold.
        at: u32,
        /// Index of the right child.
        right: u32,
    },
    /// A decision.
    Leaf(Leaf),
}

/// A forest: one root per mode (several roots may be the same tree, whose splits on the mode
/// axis then tell the modes apart).
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Forest {
    /// Nodes in preorder of each tree.
    pub nodes: Vec<Node>,
    /// Root of each mode.
    pub roots: Vec<u32>,
    /// Number of state axes.
    pub dim: usize,
}

impl Forest {
    /// The leaf for `mode` and the cell of indices `idx`.
    pub fn eval(&self, mode: usize, idx: &[u32]) -> &Leaf {
        let mut i = self.roots[mode] as usize;
        loop {
            match &self.nodes[i] {
                Node::Split { axis, at, right } => {
                    let a = *axis as usize;
                    let v = if a < self.dim { idx[a] } else { mode as u32 };
                    i = if v < *at { i + 1 } else { *right as usize };
                }
                Node::Leaf(l) => return l,
            }
        }
    }

    /// Distinct nodes (inner nodes and leaves).
    pub fn size(&self) -> usize {
        self.nodes.len()
    }

    /// Leaves.
    pub fn leaves(&self) -> usize {
        self.nodes
            .iter()
            .filter(|n| matches!(n, Node::Leaf(_)))
            .count()
    }

    /// The longest path from a root to a leaf, in splits.
    pub fn depth(&self) -> usize {
        let mut best = 0;
        let mut roots: Vec<u32> = self.roots.clone();
        roots.sort_unstable();
        roots.dedup();
        for r in roots {
            let mut stack = vec![(r as usize, 0usize)];
            while let Some((i, d)) = stack.pop() {
                match &self.nodes[i] {
                    Node::Split { right, .. } => {
                        stack.push((i + 1, d + 1));
                        stack.push((*right as usize, d + 1));
                    }
                    Node::Leaf(_) => best = best.max(d),
                }
            }
        }
        best
    }
}

/// A labelled box of points: `dims` sizes per axis (axis 0 fastest), a class per point.
pub struct Problem<'a> {
    /// Sizes per axis.
    pub dims: Vec<u32>,
    /// Class of each point.
    pub class: &'a [u32],
    /// The classes.
    pub classes: &'a [Class],
    /// Classes whose points any leaf may take (the cells outside the domain, for the decision
    /// tree that a domain tree guards); empty: none.
    pub dont_care: &'a [bool],
}

/// `c ln c`, the entropy's summand.
fn xlx(c: u32) -> f64 {
    if c == 0 {
        0.0
    } else {
        let c = c as f64;
        c * c.ln()
    }
}

/// Calls `f(point)` for every point of the box `[lo, hi]` (inclusive), axis 0 fastest.
fn for_each(lo: &[u32], hi: &[u32], strides: &[usize], mut f: impl FnMut(usize)) {
    let d = lo.len();
    let mut idx = lo.to_vec();
    let base: usize = (0..d).map(|k| lo[k] as usize * strides[k]).sum();
    let mut p = base;
    loop {
        f(p);
        let mut k = 0;
        loop {
            if k == d {
                return;
            }
            if idx[k] < hi[k] {
                idx[k] += 1;
                p += strides[k];
                break;
            }
            p -= (idx[k] - lo[k]) as usize * strides[k];
            idx[k] = lo[k];
            k += 1;
        }
    }
}

/// How the learner scores a split and labels the points of a node when determinising.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heuristic {
    /// Gini impurity instead of entropy.
    pub gini: bool,
    /// MaxFreq over the whole problem (decided once) instead of over each node's cells.
    pub global: bool,
}

/// The heuristics [`learn_best`] tries.
pub const HEURISTICS: [Heuristic; 4] = [
    Heuristic {
        gini: false,
        global: false,
    },
    Heuristic {
        gini: false,
        global: true,
    },
    Heuristic {
        gini: true,
        global: false,
    },
    Heuristic {
        gini: true,
        global: true,
    },
];

/// The smallest of the trees [`learn`] makes with each heuristic (only those that matter for
/// `how`: the frequencies are used only when determinising); ties go to the first.
pub fn learn_best(problem: &Problem, how: Determinize) -> Vec<Node> {
    let hs: Vec<Heuristic> = HEURISTICS
        .iter()
        .copied()
        .filter(|h| how == Determinize::OneInput || !h.global)
        .collect();
    let trees: Vec<Vec<Node>> = {
        use rayon::prelude::*;
        hs.par_iter().map(|h| learn(problem, how, *h)).collect()
    };
    trees
        .into_iter()
        .min_by_key(|t| t.len())
        .expect("at least one heuristic")
}

/// Learns a tree for the whole `problem` with the heuristic `h`.
pub fn learn(problem: &Problem, how: Determinize, h: Heuristic) -> Vec<Node> {
    let d = problem.dims.len();
    let mut strides = vec![1usize; d];
    for k in 1..d {
        strides[k] = strides[k - 1] * problem.dims[k - 1] as usize;
    }
    let n_cls = problem.classes.len();
    let n_inputs = problem
        .classes
        .iter()
        .filter_map(|c| match c {
            Class::Inputs { set, .. } => set.last().map(|&u| u as usize + 1),
            _ => None,
        })
        .max()
        .unwrap_or(0);
    let mut ws = Work {
        hist: vec![0u32; n_cls],
        freq: vec![0u32; n_inputs],
        rep: vec![0u32; n_cls],
        left: Vec::new(),
        right: Vec::new(),
        global: None,
        touched: Vec::new(),
        h,
    };
    let mut nodes: Vec<Node> = Vec::new();
    // (lo, hi, the index of the split whose right child this is)
    let mut stack: Vec<(Vec<u32>, Vec<u32>, Option<usize>)> = vec![(
        vec![0; d],
        problem.dims.iter().map(|&n| n - 1).collect(),
        None,
    )];
    while let Some((lo, hi, parent)) = stack.pop() {
        let here = nodes.len();
        if let Some(p) = parent {
            if let Node::Split { right, .. } = &mut nodes[p] {
                *right = here as u32;
            }
        }
        match decide(problem, how, &lo, &hi, &strides, &mut ws) {
            Ok(leaf) => nodes.push(Node::Leaf(leaf)),
            Err((axis, at)) => {
                nodes.push(Node::Split {
                    axis: axis as u32,
                    at,
                    right: 0,
                });
                let (mut l_hi, mut r_lo) = (hi.clone(), lo.clone());
                l_hi[axis] = at - 1;
                r_lo[axis] = at;
                // the left child is visited first, so it comes next in preorder
                stack.push((r_lo, hi, Some(here)));
                stack.push((lo, l_hi, None));
            }
        }
    }
    nodes
}

/// Scratch space of the learner.
struct Work {
    hist: Vec<u32>,
    freq: Vec<u32>,
    rep: Vec<u32>,
    left: Vec<u32>,
    right: Vec<u32>,
    /// The root's input frequencies, when MaxFreq is global.
    global: Option<Vec<u32>>,
    /// The classes whose `hist` entries the last node set.
    touched: Vec<usize>,
    h: Heuristic,
}

/// A leaf right for every point of the box, or the best split `(axis, at)`.
fn decide(
    problem: &Problem,
    how: Determinize,
    lo: &[u32],
    hi: &[u32],
    strides: &[usize],
    ws: &mut Work,
) -> Result<Leaf, (usize, u32)> {
    let cls = problem.classes;
    // the classes of the box, counted (only the entries the last node touched are reset: a
    // controller kept whole can have a hundred thousand classes)
    for &c in &ws.touched {
        ws.hist[c] = 0;
    }
    ws.touched.clear();
    {
        let (hist, touched) = (&mut ws.hist, &mut ws.touched);
        for_each(lo, hi, strides, |p| {
            let c = problem.class[p] as usize;
            if hist[c] == 0 {
                touched.push(c);
            }
            hist[c] += 1;
        });
    }
    let care = |c: usize| problem.dont_care.get(c).is_none_or(|d| !d);
    let mut present: Vec<usize> = ws.touched.iter().copied().filter(|&c| care(c)).collect();
    present.sort_unstable();
    if present.is_empty() {
        return Ok(Leaf::NoGuarantee);
    }
    // input frequencies among the node's cells (MaxFreq)
    ws.freq.iter_mut().for_each(|f| *f = 0);
    for &c in &present {
        if let Class::Inputs { set, .. } = &cls[c] {
            for &u in set {
                ws.freq[u as usize] += ws.hist[c];
            }
        }
    }
    if ws.h.global {
        match &ws.global {
            Some(g) => ws.freq.copy_from_slice(g),
            None => ws.global = Some(ws.freq.clone()),
        }
    }
    if let Some(leaf) = pure(cls, &present, how, &ws.freq) {
        return Ok(leaf);
    }
    let labels = label_points(cls, how, &present, ws);
    Err(best_split(problem, lo, hi, strides, &present, labels, ws))
}

/// Sets `ws.rep` for the classes present: each point's label for the impurity — its class, or
/// (determinising) its most frequent allowed input with the advance bit; returns how many labels
/// there can be.
fn label_points(cls: &[Class], how: Determinize, present: &[usize], ws: &mut Work) -> usize {
    match how {
        Determinize::KeepAll => {
            for &c in present {
                ws.rep[c] = c as u32;
            }
            cls.len()
        }
        Determinize::OneInput => {
            for &c in present {
                ws.rep[c] = match &cls[c] {
                    Class::NoGuarantee => 0,
                    Class::Met => 1,
                    Class::Inputs { set, advance } => {
                        let u = *set
                            .iter()
                            .max_by_key(|&&u| (ws.freq[u as usize], std::cmp::Reverse(u)))
                            .expect("a non-empty set");
                        2 + 2 * u + *advance as u32
                    }
                };
            }
            2 + 2 * ws.freq.len()
        }
    }
}

/// The split `(axis, at)` of the box with the least weighted impurity of the labels of its cared points
/// (ties: the first axis, the lowest threshold), in one pass per axis.
fn best_split(
    problem: &Problem,
    lo: &[u32],
    hi: &[u32],
    strides: &[usize],
    present: &[usize],
    labels: usize,
    ws: &mut Work,
) -> (usize, u32) {
    let care = |c: usize| problem.dont_care.get(c).is_none_or(|d| !d);
    let gini = ws.h.gini;
    // the impurity's summand and a side's impurity from its count and summed summands
    let f = |c: u32| {
        if gini {
            (c as f64) * (c as f64)
        } else {
            xlx(c)
        }
    };
    let side = |n: u32, sum: f64| {
        if n == 0 {
            0.0
        } else if gini {
            n as f64 - sum / n as f64
        } else {
            xlx(n) - sum
        }
    };
    if ws.left.len() < labels {
        ws.left.resize(labels, 0);
        ws.right.resize(labels, 0);
    }
    // the labels present, in ascending order (sums over them equal sums over every label)
    let mut used: Vec<usize> = present.iter().map(|&c| ws.rep[c] as usize).collect();
    used.sort_unstable();
    used.dedup();
    let mut best: Option<(f64, usize, u32)> = None;
    let total: u32 = present.iter().map(|&c| ws.hist[c]).sum();
    for axis in 0..lo.len() {
        if lo[axis] == hi[axis] {
            continue;
        }
        for &l in &used {
            ws.left[l] = 0;
            ws.right[l] = 0;
        }
        for &c in present {
            ws.right[ws.rep[c] as usize] += ws.hist[c];
        }
        let mut s_right: f64 = used.iter().map(|&l| f(ws.right[l])).sum();
        let mut s_left = 0.0;
        let mut n_left = 0u32;
        let (mut slo, mut shi) = (lo.to_vec(), hi.to_vec());
        for i in lo[axis]..hi[axis] {
            slo[axis] = i;
            shi[axis] = i;
            for_each(&slo, &shi, strides, |p| {
                let c = problem.class[p] as usize;
                if !care(c) {
                    return;
                }
                let l = ws.rep[c] as usize;
                s_left += f(ws.left[l] + 1) - f(ws.left[l]);
                s_right += f(ws.right[l] - 1) - f(ws.right[l]);
                ws.left[l] += 1;
                ws.right[l] -= 1;
                n_left += 1;
            });
            let n_right = total - n_left;
            let score = side(n_left, s_left) + side(n_right, s_right);
            if best.is_none_or(|(b, _, _)| score < b - 1e-9 * b.abs().max(1.0)) {
                best = Some((score, axis, i + 1));
            }
        }
    }
    let (_, axis, at) = best.expect("an impure box has more than one point");
    (axis, at)
}

/// The one leaf right for every class present, if there is one.
fn pure(cls: &[Class], present: &[usize], how: Determinize, freq: &[u32]) -> Option<Leaf> {
    let first = &cls[present[0]];
    if present.len() == 1 {
        return Some(match first {
            Class::NoGuarantee => Leaf::NoGuarantee,
            Class::Met => Leaf::Met,
            Class::Inputs { set, advance } => Leaf::Inputs {
                inputs: match how {
                    Determinize::KeepAll => set.clone(),
                    Determinize::OneInput => vec![*set
                        .iter()
                        .max_by_key(|&&u| (freq[u as usize], std::cmp::Reverse(u)))
                        .expect("a non-empty set")],
                },
                advance: *advance,
            },
        });
    }
    if how == Determinize::KeepAll {
        return None;
    }
    // determinising: one input allowed in every class present, all with the same advance bit
    let Class::Inputs { advance, .. } = first else {
        return None;
    };
    let mut common: Vec<u32> = Vec::new();
    for (k, &c) in present.iter().enumerate() {
        let Class::Inputs { set, advance: a } = &cls[c] else {
            return None;
        };
        if a != advance {
            return None;
        }
        if k == 0 {
            common = set.clone();
        } else {
            common.retain(|u| set.binary_search(u).is_ok());
        }
        if common.is_empty() {
            return None;
        }
    }
    let u = *common
        .iter()
        .max_by_key(|&&u| (freq[u as usize], std::cmp::Reverse(u)))
        .expect("non-empty");
    Some(Leaf::Inputs {
        inputs: vec![u],
        advance: *advance,
    })
}

/// Where a compiled controller is wrong.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("the compiled controller is wrong in mode {mode}, cell {cell} (indices {idx:?}): the controller says {expected}, the tree {got}")]
pub struct Wrong {
    /// The mode.
    pub mode: usize,
    /// The cell id.
    pub cell: usize,
    /// Its indices.
    pub idx: Vec<u32>,
    /// What the controller says there.
    pub expected: String,
    /// What the tree says.
    pub got: String,
}

/// Whether `leaf` is right for `class` (`keep_all`: the leaf must list exactly the allowed set).
pub fn right_for(leaf: &Leaf, class: &Class, keep_all: bool) -> bool {
    match (leaf, class) {
        (Leaf::NoGuarantee, Class::NoGuarantee) | (Leaf::Met, Class::Met) => true,
        (Leaf::Inputs { inputs, advance }, Class::Inputs { set, advance: a }) => {
            advance == a
                && !inputs.is_empty()
                && inputs.iter().all(|u| set.binary_search(u).is_ok())
                && (!keep_all || inputs.len() == set.len())
        }
        _ => false,
    }
}

/// The exact check: the forest's decision at every (mode, cell) of `n` (cells per axis) is one
/// the controller allows there. A cell's every point has the cell's indices (the splits lie on
/// faces), so this covers every state of the grid.
pub fn check(
    forest: &Forest,
    n: &[u32],
    modes: usize,
    class: &[u32],
    classes: &[Class],
    keep_all: bool,
) -> Result<(), Wrong> {
    check_with(n, modes, class, classes, keep_all, |q, idx| {
        forest.eval(q, idx).clone()
    })
}

/// [`check`] of any decision `eval(mode, indices)`.
pub fn check_with(
    n: &[u32],
    modes: usize,
    class: &[u32],
    classes: &[Class],
    keep_all: bool,
    eval: impl Fn(usize, &[u32]) -> Leaf,
) -> Result<(), Wrong> {
    let cells: usize = n.iter().map(|&c| c as usize).product();
    let mut idx = vec![0u32; n.len()];
    for c in 0..cells {
        let mut rest = c;
        for k in 0..n.len() {
            idx[k] = (rest % n[k] as usize) as u32;
            rest /= n[k] as usize;
        }
        for q in 0..modes {
            let want = &classes[class[q * cells + c] as usize];
            let got = eval(q, &idx);
            if !right_for(&got, want, keep_all) {
                return Err(Wrong {
                    mode: q,
                    cell: c,
                    idx: idx.clone(),
                    expected: format!("{want:?}"),
                    got: format!("{got:?}"),
                });
            }
        }
    }
    Ok(())
}

/// How a controller with several modes is laid out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum MemoryLayout {
    /// Whichever of the two is smaller.
    Auto,
    /// One tree per mode.
    PerMode,
    /// One tree with the mode as an axis it may split on.
    ModeSplit,
}

/// Learns the forest of a controller with `modes` modes over cells `n`, laid out as `layout`
/// says (`Auto`: both, the smaller kept; ties go to one tree per mode).
pub fn forest(
    n: &[u32],
    modes: usize,
    class: &[u32],
    classes: &[Class],
    dont_care: &[bool],
    how: Determinize,
    layout: MemoryLayout,
) -> Forest {
    let cells: usize = n.iter().map(|&c| c as usize).product();
    let per_mode = || {
        let mut nodes = Vec::new();
        let mut roots = Vec::with_capacity(modes);
        for q in 0..modes {
            let p = Problem {
                dims: n.to_vec(),
                class: &class[q * cells..(q + 1) * cells],
                classes,
                dont_care,
            };
            let base = nodes.len() as u32;
            roots.push(base);
            nodes.extend(learn_best(&p, how).into_iter().map(|mut nd| {
                if let Node::Split { right, .. } = &mut nd {
                    *right += base;
                }
                nd
            }));
        }
        Forest {
            nodes,
            roots,
            dim: n.len(),
        }
    };
    let split = || {
        let mut dims = n.to_vec();
        dims.push(modes as u32);
        let p = Problem {
            dims,
            class,
            classes,
            dont_care,
        };
        Forest {
            nodes: learn_best(&p, how),
            roots: vec![0; modes],
            dim: n.len(),
        }
    };
    match (layout, modes) {
        (_, 1) | (MemoryLayout::PerMode, _) => per_mode(),
        (MemoryLayout::ModeSplit, _) => split(),
        (MemoryLayout::Auto, _) => {
            let (a, b) = (per_mode(), split());
            if b.size() < a.size() {
                b
            } else {
                a
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tiny deterministic generator for the tests.
    fn lcg(s: &mut u64) -> u64 {
        *s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *s >> 33
    }

    /// Random controllers of 1 to 3 axes and 1 to 3 modes: every learned forest passes the
    /// exact check, in both determinisations and all layouts, and a brute-force walk over the
    /// points agrees with `eval` on which leaf is right.
    #[test]
    fn learned_forests_are_right_everywhere() {
        let mut s = 7u64;
        for trial in 0..200 {
            let d = 1 + (lcg(&mut s) % 3) as usize;
            let n: Vec<u32> = (0..d).map(|_| 1 + (lcg(&mut s) % 7) as u32).collect();
            let modes = 1 + (lcg(&mut s) % 3) as usize;
            let cells: usize = n.iter().map(|&c| c as usize).product();
            let mut classes = vec![Class::NoGuarantee, Class::Met];
            for _ in 0..(1 + lcg(&mut s) % 5) {
                let mut set: Vec<u32> = (0..4).filter(|_| lcg(&mut s).is_multiple_of(2)).collect();
                if set.is_empty() {
                    set.push(0);
                }
                classes.push(Class::Inputs {
                    set,
                    advance: lcg(&mut s).is_multiple_of(4),
                });
            }
            // blocks of classes, so that trees have something to compress
            let class: Vec<u32> = (0..cells * modes)
                .map(|p| {
                    let c = p % cells;
                    let q = p / cells;
                    ((c / 3 + q + trial) % classes.len()) as u32
                })
                .collect();
            for how in [Determinize::KeepAll, Determinize::OneInput] {
                for layout in [
                    MemoryLayout::PerMode,
                    MemoryLayout::ModeSplit,
                    MemoryLayout::Auto,
                ] {
                    let f = forest(&n, modes, &class, &classes, &[], how, layout);
                    check(&f, &n, modes, &class, &classes, how == Determinize::KeepAll)
                        .unwrap_or_else(|e| panic!("trial {trial} {how:?} {layout:?}: {e}"));
                    // binary trees: each has one leaf more than it has splits
                    let mut roots = f.roots.clone();
                    roots.dedup();
                    assert_eq!(f.size(), 2 * f.leaves() - roots.len());
                }
            }
        }
    }

    /// A planted wrong leaf is found, with its mode and cell.
    #[test]
    fn a_wrong_leaf_is_found() {
        let n = [4u32, 3];
        let classes = vec![
            Class::NoGuarantee,
            Class::Inputs {
                set: vec![1],
                advance: false,
            },
        ];
        // one controlled cell at (2, 1)
        let mut class = vec![0u32; 12];
        class[2 + 4] = 1;
        let mut f = forest(
            &n,
            1,
            &class,
            &classes,
            &[],
            Determinize::OneInput,
            MemoryLayout::Auto,
        );
        check(&f, &n, 1, &class, &classes, false).unwrap();
        let leaf = f
            .nodes
            .iter_mut()
            .find(|nd| matches!(nd, Node::Leaf(Leaf::Inputs { .. })))
            .unwrap();
        *leaf = Node::Leaf(Leaf::Inputs {
            inputs: vec![0],
            advance: false,
        });
        let e = check(&f, &n, 1, &class, &classes, false).unwrap_err();
        assert_eq!((e.mode, e.cell, e.idx.clone()), (0, 6, vec![2, 1]));
    }

    /// One-input determinisation finds the one common input of a checkerboard of two sets that
    /// share it: a single leaf, where keeping every input needs one leaf per cell.
    #[test]
    fn a_common_input_makes_one_leaf() {
        let n = [4u32, 4];
        let classes = vec![
            Class::Inputs {
                set: vec![0, 2],
                advance: false,
            },
            Class::Inputs {
                set: vec![1, 2],
                advance: false,
            },
        ];
        let class: Vec<u32> = (0..16).map(|c| ((c % 4 + c / 4) % 2) as u32).collect();
        let one = forest(
            &n,
            1,
            &class,
            &classes,
            &[],
            Determinize::OneInput,
            MemoryLayout::Auto,
        );
        assert_eq!(
            one.nodes,
            vec![Node::Leaf(Leaf::Inputs {
                inputs: vec![2],
                advance: false
            })]
        );
        let all = forest(
            &n,
            1,
            &class,
            &classes,
            &[],
            Determinize::KeepAll,
            MemoryLayout::Auto,
        );
        assert_eq!(all.leaves(), 16);
        check(&all, &n, 1, &class, &classes, true).unwrap();
    }
}
