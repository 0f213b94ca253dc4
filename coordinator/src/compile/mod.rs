//! `ddabs compile`: a finished run's controller (or a SCOTS `.scs` file) as a decision tree
//! whose splits lie on cell faces, checked exactly against the controller at every (mode, cell),
//! then emitted as C99, a `no_std` Rust crate, an FMI 2.0 co-simulation FMU or JSON
//! (docs/compile.md). It reads the run and never changes it.
//!
//! `load` reads the controller, `tree` learns and checks the forest, [`Tables`] is the flat form
//! every target prints, `c`, `rust`, `json` and `fmu` print it.

pub mod c;
pub mod fmu;
pub mod json;
pub mod load;
pub mod rust;
pub mod tree;

use anyhow::{bail, Context, Result};
use load::{Memory, Source};
use serde::Serialize;
use std::path::{Path, PathBuf};
use tree::{Determinize, Forest, Leaf, MemoryLayout, Node};

/// The targets of `ddabs compile`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Target {
    /// C99: `OUT/NAME.h` and `OUT/NAME.c`.
    C,
    /// A `no_std` Rust crate without `alloc` in the folder `OUT`.
    Rust,
    /// An FMI 2.0 co-simulation FMU `OUT` (needs a C compiler).
    Fmu,
    /// The tree as JSON in the file `OUT`.
    Json,
}

/// What to compile and how.
#[derive(Clone, Debug)]
pub struct Options {
    /// The target.
    pub to: Target,
    /// Where to write it.
    pub out: PathBuf,
    /// How inputs are chosen.
    pub determinize: Determinize,
    /// How modes are laid out.
    pub memory: MemoryLayout,
    /// The generated identifiers' prefix (C), the crate's name (Rust), the FMU's model name.
    pub name: String,
}

/// `--stats`: what was compiled.
#[derive(Clone, Debug, Serialize)]
pub struct Stats {
    /// Nodes of both trees (domain and decision): inner nodes plus leaves.
    pub nodes: usize,
    /// Nodes of the decision tree: the inputs on the winning domain (the tree dtControl
    /// learns; it has no domain tree).
    pub decision_nodes: usize,
    /// Nodes of the domain tree: where there is no guarantee, where the specification is met
    /// (1 when one tree does both).
    pub domain_nodes: usize,
    /// Nodes of the two layouts tried, the smaller kept: `[domain, decision]` with two trees
    /// (the decision tree is the one to compare with dtControl's), and one tree for both.
    pub split: (usize, usize),
    /// Nodes of one tree that decides the domain and the inputs.
    pub merged: usize,
    /// Leaves.
    pub leaves: usize,
    /// The longest path through the domain tree plus the longest through the decision tree,
    /// in splits (the most comparisons a call makes).
    pub depth: usize,
    /// Modes (automaton states, recurrence targets; 1 without memory).
    pub modes: usize,
    /// Cells with an input in some mode (the controller's winning domain).
    pub cells: usize,
    /// Cells of the grid.
    pub grid_cells: usize,
    /// Bytes of the generated code (the `.c` and `.h`, the crate's `lib.rs`, the JSON, the
    /// FMU's archive).
    pub bytes: u64,
    /// Seconds from reading the controller to the written artefact.
    pub seconds: f64,
    /// The determinisation.
    pub determinize: Determinize,
    /// The layout of the modes that was kept: `one mode`, `per-mode`, `mode-split`, or each
    /// tree's when they differ.
    pub memory: String,
    /// Whether the exact check passed (always true in a written file: nothing is written
    /// otherwise).
    pub checked: bool,
    /// The target.
    pub target: Target,
    /// What was written.
    pub out: String,
}

/// Status codes of every target.
pub mod status {
    /// An input was written: it carries the guarantee.
    pub const OK: i32 = 0;
    /// The specification is met here; no input is needed (and none was written).
    pub const MET: i32 = 1;
    /// No guarantee: the state lies outside the grid (outside X), or is not a number.
    pub const OUTSIDE: i32 = -1;
    /// No guarantee: the state's cell is outside the winning domain (of the current mode).
    pub const NO_GUARANTEE: i32 = -2;
    /// No guarantee: the automaton has rejected (the specification is broken for good).
    pub const BROKEN: i32 = -3;
}

/// The flat form every target prints: nodes as `[axis, at, right]` (a leaf `[-1, leaf, 0]`),
/// leaves as `[status, advance, first, count]` into `list`; per mode the root of its domain
/// tree (whose leaves say no guarantee, met, or controlled: status OK with no input) and of its
/// decision tree (consulted only where the domain says controlled).
#[derive(Clone, Debug, Serialize)]
pub struct Tables {
    /// Nodes in preorder of each tree (a split's left child is the next node).
    pub nodes: Vec<[i32; 3]>,
    /// Distinct leaves.
    pub leaves: Vec<[i32; 4]>,
    /// Input ids of the leaves.
    pub list: Vec<u32>,
    /// Root of the domain tree per mode.
    pub domain_roots: Vec<u32>,
    /// Root of the decision tree per mode.
    pub roots: Vec<u32>,
}

impl Tables {
    /// Flattens a compiled controller's two forests into one table of nodes.
    pub fn new(c: &Compiled) -> Result<Tables> {
        let total = c.domain.nodes.len() + c.decision.nodes.len();
        if total >= i32::MAX as usize {
            bail!("{total} nodes do not fit the generated tables");
        }
        let mut t = Tables {
            nodes: Vec::with_capacity(total),
            leaves: Vec::new(),
            list: Vec::new(),
            domain_roots: c.domain.roots.clone(),
            roots: Vec::new(),
        };
        let mut seen: std::collections::HashMap<Leaf, i32> = Default::default();
        for (f, domain) in [(&c.domain, true), (&c.decision, false)] {
            let base = t.nodes.len() as i32;
            if !domain {
                t.roots = f.roots.iter().map(|r| r + base as u32).collect();
            }
            for nd in &f.nodes {
                let row = match nd {
                    Node::Split { axis, at, right } => {
                        [*axis as i32, *at as i32, *right as i32 + base]
                    }
                    Node::Leaf(l) => {
                        // the domain's "controlled" leaf is status OK with no input
                        let l = match (domain, l) {
                            (true, Leaf::Inputs { .. }) => Leaf::Inputs {
                                inputs: Vec::new(),
                                advance: false,
                            },
                            _ => l.clone(),
                        };
                        let next = t.leaves.len() as i32;
                        let id = *seen.entry(l.clone()).or_insert(next);
                        if id == next {
                            t.leaves.push(match &l {
                                Leaf::NoGuarantee => [status::NO_GUARANTEE, 0, 0, 0],
                                Leaf::Met => [status::MET, 0, 0, 0],
                                Leaf::Inputs { inputs, advance } => {
                                    let first = t.list.len() as i32;
                                    t.list.extend(inputs);
                                    [status::OK, *advance as i32, first, inputs.len() as i32]
                                }
                            });
                        }
                        [-1, id, 0]
                    }
                };
                t.nodes.push(row);
            }
        }
        Ok(t)
    }
}

/// A checked compiled controller, ready to be written.
pub struct Compiled {
    /// The controller it was compiled from.
    pub source: Source,
    /// Per mode: where the controller has no guarantee, is met, or decides (a leaf `Inputs`).
    pub domain: Forest,
    /// Per mode: the input, on the cells the domain says the controller decides (elsewhere its
    /// leaves are whatever made it small).
    pub decision: Forest,
    /// The determinisation.
    pub determinize: Determinize,
    /// The layout kept (as [`Stats::memory`]).
    pub layout: String,
    /// Nodes of the two ways to lay it out: (domain tree, decision tree) and one tree for both.
    pub alternatives: ((usize, usize), usize),
}

impl Compiled {
    /// What the compiled controller does in `mode` at the cell of indices `idx`: the domain's
    /// leaf, or where it says "decide" the decision's.
    pub fn decide(&self, mode: usize, idx: &[u32]) -> Leaf {
        match self.domain.eval(mode, idx) {
            Leaf::Inputs { .. } => self.decision.eval(mode, idx).clone(),
            l => l.clone(),
        }
    }

    /// Runs the exact check of the compiled controller against the controller: the error
    /// names the first (mode, cell) where they differ.
    pub fn check(&self) -> Result<(), tree::Wrong> {
        let s = &self.source;
        tree::check_with(
            &s.grid.n,
            s.modes,
            &s.class,
            &s.classes,
            self.determinize == Determinize::KeepAll,
            |q, idx| self.decide(q, idx),
        )
    }

    /// Nodes of both forests.
    pub fn nodes(&self) -> usize {
        self.domain.size() + self.decision.size()
    }

    /// Checks, then writes the target: nothing is written when the check fails. Returns the
    /// bytes of the generated code.
    pub fn write(&self, opts: &Options) -> Result<u64> {
        crate::progress::phase("checking", || self.check()).context(
            "the exact check refused the compiled controller (nothing was written); this is a \
             bug in ddabs compile, please report it",
        )?;
        let tables = Tables::new(self)?;
        crate::progress::phase("writing", || match opts.to {
            Target::C => c::write(self, &tables, &opts.out, &opts.name),
            Target::Rust => rust::write(self, &tables, &opts.out, &opts.name),
            Target::Json => json::write(self, &tables, &opts.out),
            Target::Fmu => fmu::write(self, &tables, &opts.out, &opts.name),
        })
    }
}

/// Reads the controller at `input` and learns its forests: a domain tree and a decision tree
/// that may give any leaf outside the domain, or one tree that does both (its domain tree a
/// single leaf), whichever has fewer nodes in all.
pub fn build(input: &Path, determinize: Determinize, layout: MemoryLayout) -> Result<Compiled> {
    let source = crate::progress::phase("reading", || load::load(input))?;
    if source.m == 0 {
        bail!("the controller has no input dimension: there is nothing to compile");
    }
    let s = &source;
    let n = &s.grid.n;
    // the domain: 0 no guarantee, 1 met, 2 decided
    let domain_classes = [
        tree::Class::NoGuarantee,
        tree::Class::Met,
        tree::Class::Inputs {
            set: vec![0],
            advance: false,
        },
    ];
    let kind: Vec<u32> = s
        .classes
        .iter()
        .map(|c| match c {
            tree::Class::NoGuarantee => 0,
            tree::Class::Met => 1,
            tree::Class::Inputs { .. } => 2,
        })
        .collect();
    let domain_class: Vec<u32> = s.class.iter().map(|&c| kind[c as usize]).collect();
    let outside: Vec<bool> = kind.iter().map(|&k| k != 2).collect();
    let (domain, decision, whole) = crate::progress::phase("learning", || {
        let domain = tree::forest(
            n,
            s.modes,
            &domain_class,
            &domain_classes,
            &[],
            Determinize::KeepAll,
            layout,
        );
        let decision = tree::forest(
            n,
            s.modes,
            &s.class,
            &s.classes,
            &outside,
            determinize,
            layout,
        );
        let whole = tree::forest(n, s.modes, &s.class, &s.classes, &[], determinize, layout);
        (domain, decision, whole)
    });
    let everywhere = Forest {
        nodes: vec![Node::Leaf(Leaf::Inputs {
            inputs: Vec::new(),
            advance: false,
        })],
        roots: vec![0; s.modes],
        dim: n.len(),
    };
    let alternatives = ((domain.size(), decision.size()), whole.size());
    let (domain, decision) = if whole.size() + 1 < domain.size() + decision.size() {
        (everywhere, whole)
    } else {
        (domain, decision)
    };
    let of = |f: &Forest| {
        if s.modes == 1 {
            "one mode"
        } else if f.roots.iter().all(|&r| r == f.roots[0]) {
            "mode-split"
        } else {
            "per-mode"
        }
    };
    let layout = if of(&domain) == of(&decision) {
        of(&decision).to_string()
    } else {
        format!("domain {}, decision {}", of(&domain), of(&decision))
    };
    Ok(Compiled {
        source,
        domain,
        decision,
        determinize,
        layout,
        alternatives,
    })
}

/// `ddabs compile`: build, check, write; the stats of what was written.
pub fn compile(input: &Path, opts: &Options) -> Result<Stats> {
    let t = std::time::Instant::now();
    let c = build(input, opts.determinize, opts.memory)?;
    let bytes = c.write(opts)?;
    Ok(Stats {
        nodes: c.nodes(),
        decision_nodes: c.decision.size(),
        domain_nodes: c.domain.size(),
        split: c.alternatives.0,
        merged: c.alternatives.1,
        leaves: c.domain.leaves() + c.decision.leaves(),
        depth: c.domain.depth() + c.decision.depth(),
        modes: c.source.modes,
        cells: c.source.controlled_cells(),
        grid_cells: c.source.grid.len(),
        bytes,
        seconds: t.elapsed().as_secs_f64(),
        determinize: opts.determinize,
        memory: c.layout.clone(),
        checked: true,
        target: opts.to,
        out: opts.out.display().to_string(),
    })
}

/// Whether `name` is a usable identifier prefix (C and Rust): ASCII letters, digits and `_`,
/// not starting with a digit.
pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        && !name.starts_with(|c: char| c.is_ascii_digit())
}

/// A double as a literal that reads back as the same double (C and Rust).
pub fn lit(v: f64) -> String {
    let s = format!("{v:?}");
    if s.contains('.') || s.contains('e') || s.contains("inf") || s.contains("NaN") {
        s
    } else {
        format!("{s}.0")
    }
}

/// What the memory is, in words, for comments.
pub fn memory_words(m: &Memory) -> String {
    match m {
        Memory::None => "none (one mode)".into(),
        Memory::Recurrence { modes } => format!(
            "recurrence over {modes} targets: the mode is the target steered to; it advances after a step where the leaf says so"
        ),
        Memory::Automaton(a) => format!(
            "the specification's automaton ({} states, propositions {}): the input comes from the current state and the cell, then the automaton reads the letter of the state it leaves",
            a.states,
            a.props.join(", ")
        ),
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<u64> {
    if let Some(p) = path.parent() {
        if !p.as_os_str().is_empty() {
            std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
        }
    }
    crate::pipeline::output::write_atomic(path, bytes)?;
    Ok(bytes.len() as u64)
}
