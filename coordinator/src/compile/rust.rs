//! The Rust target: a `no_std` crate without `alloc` (`OUT/Cargo.toml`, `OUT/src/lib.rs`), the
//! same tables and the same step as the C target.

use super::load::Memory;
use super::load::Source;
use super::{lit, status, Compiled, Tables};
use anyhow::{bail, Result};
use ddabs_common::sets::Shape;
use std::fmt::Write as _;
use std::path::Path;

/// Writes the crate; the bytes of `lib.rs`.
pub fn write(c: &Compiled, t: &Tables, out: &Path, name: &str) -> Result<u64> {
    if !super::valid_name(name) {
        bail!("--name {name:?} is not a Rust crate name");
    }
    let lib = generate(c, t);
    let toml = format!(
        "[package]\nname = \"{name}\"\nversion = \"0.1.0\"\nedition = \"2021\"\npublish = false\n\
         description = \"A controller compiled by ddabs {} (see the certificate in src/lib.rs)\"\n\n\
         [lib]\npath = \"src/lib.rs\"\n\n[workspace]\n",
        env!("CARGO_PKG_VERSION")
    );
    super::write_file(&out.join("Cargo.toml"), toml.as_bytes())?;
    super::write_file(&out.join("src/lib.rs"), lib.as_bytes())
}

fn rows<const K: usize>(rows: &[[i32; K]]) -> String {
    rows.iter()
        .map(|r| {
            format!(
                "[{}]",
                r.iter()
                    .map(|x| x.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
        .collect::<Vec<_>>()
        .join(",\n    ")
}

fn join<T: std::fmt::Display>(v: &[T]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// `src/lib.rs`.
pub fn generate(c: &Compiled, t: &Tables) -> String {
    let s = &c.source;
    let mut o = prelude(c) + &tables(s, t) + &lookups() + &state() + &step(s);
    if matches!(s.memory, Memory::None) {
        o.push_str(
            "\n/// A controller without memory: [`State::step`] without the state.\n\
             pub fn control(x: &[f64; N], u: &mut [f64; M]) -> Status {\n    State::new().step(x, u)\n}\n",
        );
    }
    o
}

/// The certificate, the attributes, the dimensions and `Status`.
fn prelude(c: &Compiled) -> String {
    let s = &c.source;
    let g = &s.grid;
    let n = g.dim();
    let m = s.m;
    let mut o = String::new();
    for l in super::c::comment(s, c).lines() {
        let l = l
            .trim_start_matches("/*")
            .trim_start_matches(" */")
            .trim_start_matches(" *");
        let _ = writeln!(
            o,
            "//!{}{}",
            if l.is_empty() { "" } else { " " },
            l.trim_start()
        );
    }
    let _ = write!(
        o,
        "//!\n//! `State::step` gives the input for a state and advances the memory; only `Status::Ok`\n\
         //! comes with an input that carries the guarantee.\n\
         #![no_std]\n#![forbid(unsafe_code)]\n\n\
         /// State dimension.\npub const N: usize = {n};\n\
         /// Input dimension.\npub const M: usize = {m};\n\
         /// Number of inputs.\npub const INPUTS: usize = {};\n\
         /// Modes (automaton states, recurrence targets; 1 without memory).\npub const MODES: usize = {};\n\n\
         /// What a step says.\n#[derive(Clone, Copy, Debug, PartialEq, Eq)]\n#[repr(i32)]\npub enum Status {{\n\
         \x20   /// `u` was written: apply it.\n    Ok = {},\n\
         \x20   /// The specification is met here: no input needed, `u` untouched.\n    Met = {},\n\
         \x20   /// No guarantee: outside the grid (outside X), or not a number.\n    Outside = {},\n\
         \x20   /// No guarantee: outside the winning domain (of this mode).\n    NoGuarantee = {},\n\
         \x20   /// No guarantee: the automaton rejected, the specification is broken.\n    Broken = {},\n}}\n\n",
        s.inputs.len(),
        s.modes,
        status::OK,
        status::MET,
        status::OUTSIDE,
        status::NO_GUARANTEE,
        status::BROKEN
    );
    o
}

/// The grid and the tables.
fn tables(s: &Source, t: &Tables) -> String {
    let g = &s.grid;
    let n = g.dim();
    let mut o = String::new();
    let edge0: Vec<String> = (0..n).map(|k| lit(g.edge0(k))).collect();
    let eta: Vec<String> = g.eta.iter().map(|v| lit(*v)).collect();
    let inputs: Vec<String> = s
        .inputs
        .iter()
        .map(|u| {
            format!(
                "[{}]",
                u.iter().map(|v| lit(*v)).collect::<Vec<_>>().join(", ")
            )
        })
        .collect();
    let _ = write!(
        o,
        "const EDGE0: [f64; N] = [{}];\nconst ETA: [f64; N] = [{}];\nconst CELLS: [u32; N] = [{}];\n\
         /// The value of each input id.\npub const INPUT_VALUE: [[f64; M]; INPUTS] = [\n    {}\n];\n\
         /// Nodes in preorder: `[axis, threshold, right]` (index < threshold: the next node); a\n\
         /// leaf `[-1, leaf, 0]`; axis `N` is the mode.\n\
         const NODE: [[i32; 3]; {}] = [\n    {}\n];\n\
         /// Leaves: `[status, advance the mode, first input in LIST, count]`.\n\
         const LEAF: [[i32; 4]; {}] = [\n    {}\n];\n\
         const LIST: [u32; {}] = [{}];\n\
         /// Per mode: the root of the domain tree, of the decision tree.\n\
         const DROOT: [u32; MODES] = [{}];\nconst ROOT: [u32; MODES] = [{}];\n\n",
        edge0.join(", "),
        eta.join(", "),
        join(&g.n),
        inputs.join(",\n    "),
        t.nodes.len(),
        rows(&t.nodes),
        t.leaves.len(),
        rows(&t.leaves),
        t.list.len(),
        join(&t.list),
        join(&t.domain_roots),
        join(&t.roots)
    );
    o
}

/// The cell of a state, the tree walk, the leaf of a mode and cell.
fn lookups() -> String {
    let mut o = String::new();
    o.push_str(
        "fn cell(x: &[f64; N]) -> Option<[u32; N]> {\n\
         \x20   let mut idx = [0u32; N];\n\
         \x20   for k in 0..N {\n\
         \x20       let t = (x[k] - EDGE0[k]) / ETA[k];\n\
         \x20       if !(t >= 0.0) || t > CELLS[k] as f64 {\n\
         \x20           return None;\n\
         \x20       }\n\
         \x20       idx[k] = (t as u32).min(CELLS[k] - 1);\n\
         \x20   }\n\
         \x20   Some(idx)\n}\n\n\
         fn find(root: &[u32; MODES], mode: u32, idx: &[u32; N]) -> usize {\n\
         \x20   let mut i = root[mode as usize] as usize;\n\
         \x20   while NODE[i][0] >= 0 {\n\
         \x20       let a = NODE[i][0] as usize;\n\
         \x20       let v = if a < N { idx[a] } else { mode };\n\
         \x20       i = if v < NODE[i][1] as u32 { i + 1 } else { NODE[i][2] as usize };\n\
         \x20   }\n\
         \x20   NODE[i][1] as usize\n}\n\n\
         /// The leaf with the input in mode `q` at cell `idx`, or the status.\n\
         fn lookup(q: u32, idx: &[u32; N]) -> Result<usize, Status> {\n\
         \x20   let l = find(&DROOT, q, idx);\n\
         \x20   if LEAF[l][0] != 0 {\n        return Err(status(LEAF[l][0]));\n    }\n\
         \x20   let l = find(&ROOT, q, idx);\n\
         \x20   // one tree for both (the domain's a single leaf), or an input\n\
         \x20   if LEAF[l][0] != 0 {\n        return Err(status(LEAF[l][0]));\n    }\n\
         \x20   if LEAF[l][3] < 1 {\n        return Err(Status::NoGuarantee);\n    }\n\
         \x20   Ok(l)\n}\n\n\
         fn status(code: i32) -> Status {\n\
         \x20   match code {\n        0 => Status::Ok,\n        1 => Status::Met,\n        -1 => Status::Outside,\n        -3 => Status::Broken,\n        _ => Status::NoGuarantee,\n    }\n}\n\n",
    );
    o
}

/// `State::step`: the leaf, then the memory's move (the automaton reads the state's letter).
fn step(s: &Source) -> String {
    match &s.memory {
        Memory::Automaton(a) => {
            let mut f = String::new();
            for (i, r) in a.labels.iter().enumerate() {
                let _ = writeln!(f, "/// Proposition {i}: `{}`.\nfn in_{i}(x: &[f64; N]) -> bool {{", a.props[i]);
                for shape in &r.shapes {
                    match shape {
                        Shape::Box(b) => {
                            let conds: Vec<String> = (0..b.lo.len())
                                .map(|k| format!("x[{k}] >= {} && x[{k}] <= {}", lit(b.lo[k]), lit(b.hi[k])))
                                .collect();
                            let _ = writeln!(f, "    if {} {{\n        return true;\n    }}", conds.join(" && "));
                        }
                        Shape::Polytope(p) => {
                            f.push_str("    if true");
                            for (row, rhs) in p.h_mat.iter().zip(&p.h_vec) {
                                let terms: Vec<String> = row
                                    .iter()
                                    .enumerate()
                                    .map(|(j, a)| format!("{} * x[{j}]", lit(*a)))
                                    .collect();
                                let op = if p.strict { "<" } else { "<=" };
                                let _ = write!(f, " && (0.0 {}) {op} {}", terms.iter().map(|t| format!("+ {t}")).collect::<String>(), lit(*rhs));
                            }
                            f.push_str(" {\n        return true;\n    }\n");
                        }
                    }
                }
                f.push_str("    let _ = x;\n    false\n}\n\n");
            }
            let _ = write!(
                f,
                "const NEXT: [u32; {}] = [{}];\nconst MET: [bool; MODES] = [{}];\nconst BROKEN: [bool; MODES] = [{}];\n\n\
                 fn letter(x: &[f64; N]) -> usize {{\n    let mut l = 0usize;\n",
                a.next.len(),
                join(&a.next),
                join(&a.met),
                join(&a.broken)
            );
            for i in 0..a.labels.len() {
                let _ = writeln!(f, "    if in_{i}(x) {{\n        l |= {};\n    }}", 1u64 << i);
            }
            let _ = write!(
                f,
                "    l\n}}\n\n\
                 impl State {{\n\
                 \x20   /// One sampling instant: the input for `x` in `u`, then the automaton reads the\n\
                 \x20   /// letter of `x` (only on `Ok` and `Met`).\n\
                 \x20   pub fn step(&mut self, x: &[f64; N], u: &mut [f64; M]) -> Status {{\n\
                 \x20       let q = if (self.mode as usize) < MODES {{ self.mode }} else {{ 0 }};\n\
                 \x20       let qn = NEXT[q as usize * {} + letter(x)];\n\
                 \x20       if MET[qn as usize] {{\n            self.mode = qn;\n            return Status::Met;\n        }}\n\
                 \x20       if BROKEN[qn as usize] {{\n            return Status::Broken;\n        }}\n\
                 \x20       let Some(idx) = cell(x) else {{\n            return Status::Outside;\n        }};\n\
                 \x20       let l = match lookup(q, &idx) {{\n            Ok(l) => l,\n            Err(s) => return s,\n        }};\n\
                 \x20       *u = INPUT_VALUE[LIST[LEAF[l][2] as usize] as usize];\n\
                 \x20       self.mode = qn;\n\
                 \x20       Status::Ok\n    }}\n}}\n",
                a.letters()
            );
            f
        }
        _ => "impl State {\n\
              \x20   /// One sampling instant: the input for `x` in `u`, then the mode advances where the\n\
              \x20   /// controller says (recurrence).\n\
              \x20   pub fn step(&mut self, x: &[f64; N], u: &mut [f64; M]) -> Status {\n\
              \x20       let q = if (self.mode as usize) < MODES { self.mode } else { 0 };\n\
              \x20       let Some(idx) = cell(x) else {\n            return Status::Outside;\n        };\n\
              \x20       let l = match lookup(q, &idx) {\n            Ok(l) => l,\n            Err(s) => return s,\n        };\n\
              \x20       *u = INPUT_VALUE[LIST[LEAF[l][2] as usize] as usize];\n\
              \x20       if LEAF[l][1] != 0 {\n            self.mode = (q + 1) % MODES as u32;\n        }\n\
              \x20       Status::Ok\n    }\n}\n"
            .to_string(),
    }
}

/// `State` and `State::allowed`.
fn state() -> String {
    let mut o = String::new();
    o.push_str(
        "/// The controller's memory: the automaton state or recurrence mode (0 without memory).\n\
         #[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]\npub struct State {\n    /// The mode.\n    pub mode: u32,\n}\n\n\
         impl State {\n\
         \x20   /// The start.\n    pub const fn new() -> State {\n        State { mode: 0 }\n    }\n\n\
         \x20   /// Every input allowed at `x` in the current mode (ids into `INPUT_VALUE`; the first is\n\
         \x20   /// the one `step` applies), or why there is none. The memory does not change.\n\
         \x20   pub fn allowed(&self, x: &[f64; N]) -> Result<&'static [u32], Status> {\n\
         \x20       let q = if (self.mode as usize) < MODES { self.mode } else { 0 };\n\
         \x20       let idx = cell(x).ok_or(Status::Outside)?;\n\
         \x20       let l = lookup(q, &idx)?;\n\
         \x20       let first = LEAF[l][2] as usize;\n\
         \x20       Ok(&LIST[first..first + LEAF[l][3] as usize])\n    }\n}\n\n",
    );
    o
}
