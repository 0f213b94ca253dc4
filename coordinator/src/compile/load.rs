//! Reading the controller to compile: a finished run's folder (`controller.scs`, or
//! `controller.json` for the controllers with memory, with the run's grids, configuration and
//! summary) or a SCOTS v0.2 `.scs` file on its own.
//!
//! Everything read is checked before it is used: sizes before allocation, every cell and input
//! id against its grid, the file's grid against the run's.

use super::tree::Class;
use crate::pipeline::output::fmt_g17;
use anyhow::{bail, ensure, Context, Result};
use ddabs_common::config::Resolved;
use ddabs_common::grid::{Grid, GridConvention};
use ddabs_common::sets::Region;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The most cells a compiled controller's grid may have (a `u32` cell id, as ddabs's grids).
const MAX_CELLS: u64 = u32::MAX as u64;
/// The most modes (automaton states, recurrence targets) a controller may have.
const MAX_MODES: usize = 1 << 16;

/// What the controller remembers between steps.
#[derive(Clone, Debug)]
pub enum Memory {
    /// Nothing: one mode.
    None,
    /// A recurrence game with several targets: the mode is the target steered to, advanced
    /// where the leaf says.
    Recurrence {
        /// Number of targets (modes).
        modes: usize,
    },
    /// An LTL specification's automaton: the mode is its state.
    Automaton(Automaton),
}

/// An LTL controller's automaton and the sets its propositions are read from.
#[derive(Clone, Debug)]
pub struct Automaton {
    /// Propositions: bit i of a letter is proposition i.
    pub props: Vec<String>,
    /// The set of each proposition (from the run's configuration).
    pub labels: Vec<Region>,
    /// Number of states; 0 is the start.
    pub states: usize,
    /// `next[q * letters + letter]`.
    pub next: Vec<u32>,
    /// States from which every continuation satisfies the specification (met).
    pub met: Vec<bool>,
    /// States from which none does (broken).
    pub broken: Vec<bool>,
}

impl Automaton {
    /// Letters: 2^propositions.
    pub fn letters(&self) -> usize {
        1 << self.props.len()
    }
}

/// What the certificate of a compiled controller says: the guarantee and everything it is
/// conditional on, in the words of the run's summary.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Certificate {
    /// Where the controller came from.
    pub source: String,
    /// The ddabs version that compiled it.
    pub ddabs_version: String,
    /// Key/value lines of the run (guarantee, ε, β, L or M, grid, specification, digest, …),
    /// in a fixed order.
    pub facts: Vec<(String, String)>,
    /// The confidence statement in words.
    pub confidence: String,
}

impl Certificate {
    /// The certificate as plain text lines (the comment block of the C and Rust targets).
    pub fn lines(&self) -> Vec<String> {
        let mut v = vec![
            format!("ddabs controller compiled by ddabs {}", self.ddabs_version),
            format!("source: {}", self.source),
        ];
        v.extend(self.facts.iter().map(|(k, x)| format!("{k}: {x}")));
        v.push(String::new());
        v.extend(wrap(&self.confidence, 92));
        v
    }
}

/// Splits `text` into lines of at most `width` characters at spaces.
fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut out = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        if !line.is_empty() && line.len() + 1 + word.len() > width {
            out.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    if !line.is_empty() {
        out.push(line);
    }
    out
}

/// A controller as the compiler sees it: per mode and cell a [`Class`] (an index into
/// `classes`), the grids, the memory and the certificate.
#[derive(Clone, Debug)]
pub struct Source {
    /// The state grid (its `cell_of` is the generated code's point → cell map).
    pub grid: Grid,
    /// The value of each input id.
    pub inputs: Vec<Vec<f64>>,
    /// Input dimension.
    pub m: usize,
    /// `class[mode * cells + cell]`.
    pub class: Vec<u32>,
    /// The distinct classes.
    pub classes: Vec<Class>,
    /// Number of modes.
    pub modes: usize,
    /// The memory.
    pub memory: Memory,
    /// The certificate.
    pub certificate: Certificate,
}

impl Source {
    /// Cells with an input in some mode.
    pub fn controlled_cells(&self) -> usize {
        let n = self.grid.len();
        (0..n)
            .filter(|&c| {
                (0..self.modes).any(|q| {
                    matches!(
                        self.classes[self.class[q * n + c] as usize],
                        Class::Inputs { .. }
                    )
                })
            })
            .count()
    }
}

/// Interns classes: the same class gets the same id.
#[derive(Default)]
struct Classes {
    ids: HashMap<Class, u32>,
    list: Vec<Class>,
}

impl Classes {
    fn id(&mut self, c: Class) -> u32 {
        if let Some(&i) = self.ids.get(&c) {
            return i;
        }
        let i = self.list.len() as u32;
        self.ids.insert(c.clone(), i);
        self.list.push(c);
        i
    }
}

/// Reads what `path` names: a run's folder or a SCOTS `.scs` file.
pub fn load(path: &Path) -> Result<Source> {
    if path.is_dir() {
        load_run(path)
    } else {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let scs = parse_scs(&text).with_context(|| format!("reading {}", path.display()))?;
        let grid = scots_grid(&scs.state)?;
        let input = scots_grid(&scs.input)?;
        let certificate = Certificate {
            source: format!(
                "the SCOTS controller {}",
                path.file_name()
                    .map(|f| f.to_string_lossy().into_owned())
                    .unwrap_or_default()
            ),
            ddabs_version: env!("CARGO_PKG_VERSION").to_string(),
            facts: vec![
                (
                    "guarantee".into(),
                    "that of the program that wrote the file: ddabs adds none".into(),
                ),
                ("grid".into(), grid_words(&grid)),
            ],
            confidence: "The file does not say what its controller guarantees; the compiled \
                         controller gives, in every cell, an input the file allows there, and \
                         \"no guarantee\" in every cell it does not list."
                .into(),
        };
        from_table(grid, &input, &scs, &[], Memory::None, certificate)
    }
}

/// A state or input space block of a `.scs` file.
#[derive(Clone, Debug, Default)]
pub struct ScsGrid {
    /// Cell widths.
    pub eta: Vec<f64>,
    /// Centre of the first cell.
    pub lower_left: Vec<f64>,
    /// Centre of the last cell.
    pub upper_right: Vec<f64>,
}

/// A parsed `.scs` static controller.
#[derive(Clone, Debug, Default)]
pub struct Scs {
    /// The state space.
    pub state: ScsGrid,
    /// The input space.
    pub input: ScsGrid,
    /// `#BEGIN:n_x n_u` of the data.
    pub n_x: u64,
    /// Number of inputs.
    pub n_u: u64,
    /// Rows: cell and its allowed inputs (sorted, distinct).
    pub rows: Vec<(u32, Vec<u32>)>,
}

/// Parses SCOTS v0.2's StaticController format (what ddabs writes as `controller.scs`).
pub fn parse_scs(text: &str) -> Result<Scs> {
    let mut lines = text.lines().enumerate().peekable();
    let mut s = Scs::default();
    let mut which: Option<bool> = None; // Some(true): state space, Some(false): input space
    let mut saw_type = false;
    let mut data = false;
    while let Some((no, line)) = lines.next() {
        let line = line.trim();
        let at = || format!("line {}", no + 1);
        if line == "#TYPE:STATICCONTROLLER" {
            saw_type = true;
        } else if line == "#SCOTS:STATE_SPACE" {
            which = Some(true);
        } else if line == "#SCOTS:INPUT_SPACE" {
            which = Some(false);
        } else if let Some(name) = line.strip_prefix("#VECTOR:") {
            let Some(w) = which else {
                bail!("{}: a vector outside a state or input space", at());
            };
            let (_, b) = lines
                .next()
                .with_context(|| format!("{}: the file ends", at()))?;
            let k: usize = b
                .trim()
                .strip_prefix("#BEGIN:")
                .and_then(|v| v.trim().parse().ok())
                .with_context(|| format!("{}: expected #BEGIN:<length>", at()))?;
            ensure!(k <= 64, "{}: a vector of {k} entries (at most 64)", at());
            let mut v = Vec::with_capacity(k);
            for _ in 0..k {
                let (n2, t) = lines
                    .next()
                    .with_context(|| format!("{}: the file ends", at()))?;
                let x: f64 = t
                    .trim()
                    .parse()
                    .with_context(|| format!("line {}: not a number: {t:?}", n2 + 1))?;
                ensure!(x.is_finite(), "line {}: not a finite number", n2 + 1);
                v.push(x);
            }
            let g = if w { &mut s.state } else { &mut s.input };
            match name {
                "ETA" => g.eta = v,
                "LOWER_LEFT" => g.lower_left = v,
                "UPPER_RIGHT" => g.upper_right = v,
                _ => {}
            }
        } else if line == "#MATRIX:DATA" {
            let (_, b) = lines.next().context("the file ends after #MATRIX:DATA")?;
            let dims: Vec<u64> = b
                .trim()
                .strip_prefix("#BEGIN:")
                .map(|v| {
                    v.split_whitespace()
                        .filter_map(|t| t.parse().ok())
                        .collect()
                })
                .unwrap_or_default();
            ensure!(
                dims.len() == 2,
                "{}: expected #BEGIN:<states> <inputs>",
                at()
            );
            (s.n_x, s.n_u) = (dims[0], dims[1]);
            ensure!(
                s.n_x <= MAX_CELLS && s.n_u <= MAX_CELLS,
                "{}: {} states and {} inputs are too many",
                at(),
                s.n_x,
                s.n_u
            );
            data = true;
            for (n2, row) in lines.by_ref() {
                let row = row.trim();
                if row == "#END" {
                    break;
                }
                let mut it = row.split_whitespace().map(|t| t.parse::<u64>());
                let bad = || format!("line {}: expected a cell id and its input ids", n2 + 1);
                let c = it.next().with_context(bad)?.ok().with_context(bad)?;
                ensure!(c < s.n_x, "line {}: cell {c} of {} cells", n2 + 1, s.n_x);
                let mut ins = Vec::new();
                for u in it {
                    let u = u.ok().with_context(bad)?;
                    ensure!(u < s.n_u, "line {}: input {u} of {} inputs", n2 + 1, s.n_u);
                    ins.push(u as u32);
                }
                ins.sort_unstable();
                ins.dedup();
                s.rows.push((c as u32, ins));
            }
            break;
        }
    }
    ensure!(
        saw_type,
        "not a SCOTS static controller (no #TYPE:STATICCONTROLLER)"
    );
    ensure!(data, "no #MATRIX:DATA block");
    for (g, what) in [(&s.state, "state"), (&s.input, "input")] {
        ensure!(
            !g.eta.is_empty()
                && g.eta.len() == g.lower_left.len()
                && g.eta.len() == g.upper_right.len(),
            "the {what} space has no ETA, LOWER_LEFT and UPPER_RIGHT of one length"
        );
    }
    Ok(s)
}

/// The grid a SCOTS file's space block stands for (SCOTS's convention: centres
/// `LOWER_LEFT + i·ETA` up to `UPPER_RIGHT`).
pub fn scots_grid(g: &ScsGrid) -> Result<Grid> {
    let d = g.eta.len();
    let mut n = Vec::with_capacity(d);
    for k in 0..d {
        ensure!(g.eta[k] > 0.0, "ETA[{k}] = {} is not positive", g.eta[k]);
        let c = ((g.upper_right[k] - g.lower_left[k]) / g.eta[k]).round() + 1.0;
        ensure!(
            (1.0..=MAX_CELLS as f64).contains(&c),
            "dimension {k}: {c} cells between LOWER_LEFT and UPPER_RIGHT"
        );
        n.push(c as u32);
    }
    let mut nn = Vec::with_capacity(d);
    let mut total: u128 = 1;
    for &c in &n {
        nn.push(total as u64);
        total *= c as u128;
    }
    ensure!(total <= MAX_CELLS as u128, "{total} cells are too many");
    Ok(Grid {
        convention: GridConvention::Scots,
        lb: (0..d).map(|k| g.lower_left[k] - 0.5 * g.eta[k]).collect(),
        ub: (0..d)
            .map(|k| g.lower_left[k] + (n[k] as f64 - 0.5) * g.eta[k])
            .collect(),
        eta: g.eta.clone(),
        first: g.lower_left.clone(),
        n,
        nn,
    })
}

/// The grid in words: cells per dimension, the first cell's centre, the widths.
pub fn grid_words(g: &Grid) -> String {
    let f = |v: &[f64]| v.iter().map(|x| fmt_g17(*x)).collect::<Vec<_>>().join(", ");
    format!(
        "{} cells ({}), first centre [{}], widths [{}], {:?} convention",
        g.len(),
        g.n.iter()
            .map(|c| c.to_string())
            .collect::<Vec<_>>()
            .join(" x "),
        f(&g.first),
        f(&g.eta),
        g.convention
    )
}

/// Builds a one-mode [`Source`] from a `.scs` table; `met` marks the cells where the
/// specification is already met (a reach-avoid target), empty for none.
fn from_table(
    grid: Grid,
    input: &Grid,
    scs: &Scs,
    met: &[bool],
    memory: Memory,
    certificate: Certificate,
) -> Result<Source> {
    let n = grid.len();
    ensure!(
        scs.n_x == n as u64,
        "the data block has {} states, the grid {n}",
        scs.n_x
    );
    ensure!(
        scs.n_u == input.len() as u64,
        "the data block has {} inputs, the input grid {}",
        scs.n_u,
        input.len()
    );
    let mut classes = Classes::default();
    let none = classes.id(Class::NoGuarantee);
    let mut class = vec![none; n];
    if !met.is_empty() {
        let m = classes.id(Class::Met);
        for c in 0..n {
            if met[c] {
                class[c] = m;
            }
        }
    }
    for (c, ins) in &scs.rows {
        if ins.is_empty() {
            continue;
        }
        class[*c as usize] = classes.id(Class::Inputs {
            set: ins.clone(),
            advance: false,
        });
    }
    Ok(Source {
        inputs: (0..input.len()).map(|u| input.center_vec(u)).collect(),
        m: input.dim(),
        grid,
        class,
        classes: classes.list,
        modes: 1,
        memory,
        certificate,
    })
}

/// The run's grids as `abstraction.bin` holds them, without reading the rest.
fn run_grids(dir: &Path) -> Result<Option<(Grid, Grid)>> {
    let p = dir.join("abstraction.bin");
    match std::fs::File::open(&p) {
        Ok(f) => crate::pipeline::output::read_grids(f, &p).map(Some),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("opening {}", p.display())),
    }
}

/// Whether `g` is the grid a file's header describes (the same widths, cell counts and first
/// centre, as the header prints them).
fn same_grid(g: &Grid, eta: &[f64], first: &[f64], n: &[u32]) -> bool {
    g.eta.len() == eta.len()
        && g.n == n
        && (0..eta.len()).all(|k| {
            fmt_g17(g.eta[k]) == fmt_g17(eta[k]) && fmt_g17(g.first[k]) == fmt_g17(first[k])
        })
}

fn load_run(dir: &Path) -> Result<Source> {
    let cfg_path = dir.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path).with_context(|| {
        format!(
            "reading {} ({} is not a finished run's folder)",
            cfg_path.display(),
            dir.display()
        )
    })?;
    let r = crate::pipeline::model::parse_in(&text, dir).context("the run's configuration")?;
    let summary_path = dir.join("summary.json");
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&summary_path)
            .with_context(|| format!("reading {}", summary_path.display()))?,
    )
    .with_context(|| format!("decoding {}", summary_path.display()))?;
    let grids = run_grids(dir)?;
    let json_path = dir.join("controller.json");
    let scs_path = dir.join("controller.scs");
    let certificate = certificate(dir, &r, &summary)?;
    if json_path.exists() {
        let f = std::fs::File::open(&json_path)
            .with_context(|| format!("reading {}", json_path.display()))?;
        let v: JsonController = serde_json::from_reader(std::io::BufReader::new(f))
            .with_context(|| format!("decoding {}", json_path.display()))?;
        from_json(&v, &r, grids, certificate)
            .with_context(|| format!("reading {}", json_path.display()))
    } else if scs_path.exists() {
        let text = std::fs::read_to_string(&scs_path)
            .with_context(|| format!("reading {}", scs_path.display()))?;
        let scs = parse_scs(&text).with_context(|| format!("reading {}", scs_path.display()))?;
        let file_grid = scots_grid(&scs.state)?;
        let (grid, input) = pick_grids(grids, &r, &file_grid)
            .with_context(|| format!("the grid of {}", scs_path.display()))?;
        let met = if r.spec.kind().met_in_target() {
            r.spec.classify(&grid).target
        } else {
            Vec::new()
        };
        from_table(grid, &input, &scs, &met, Memory::None, certificate)
            .with_context(|| format!("reading {}", scs_path.display()))
    } else {
        bail!(
            "{} has neither controller.scs nor controller.json (has the run finished?)",
            dir.display()
        )
    }
}

/// The run's own grids when they are the file's (from `abstraction.bin`, else the
/// configuration's), so that the generated code maps points to cells exactly as ddabs does.
fn pick_grids(grids: Option<(Grid, Grid)>, r: &Resolved, file: &Grid) -> Result<(Grid, Grid)> {
    let (g, u) = grids.unwrap_or_else(|| (r.state_grid.clone(), r.input_grid.clone()));
    ensure!(
        same_grid(&g, &file.eta, &file.first, &file.n),
        "the controller's grid ({}) is not the run's ({})",
        grid_words(file),
        grid_words(&g)
    );
    Ok((g, u))
}

/// `controller.json` as the compiler reads it (the README's "Outputs" format), decoded straight
/// into these types: a controller of millions of (mode, cell) rows is not held as a JSON tree.
#[derive(serde::Deserialize)]
struct JsonController {
    format: String,
    version: u32,
    spec: JsonSpec,
    #[serde(default)]
    propositions: Option<Vec<String>>,
    #[serde(default)]
    automaton: Option<JsonAutomaton>,
    state_grid: JsonGrid,
    modes: Vec<JsonMode>,
}

#[derive(serde::Deserialize)]
struct JsonSpec {
    kind: String,
}

#[derive(serde::Deserialize)]
struct JsonAutomaton {
    states: usize,
}

#[derive(serde::Deserialize)]
struct JsonGrid {
    first_center: Vec<f64>,
    eta: Vec<f64>,
    cells: Vec<u32>,
}

#[derive(serde::Deserialize)]
struct JsonMode {
    #[serde(default)]
    state: Option<usize>,
    #[serde(default)]
    mode: Option<usize>,
    cells: Vec<(u64, Vec<u64>)>,
    #[serde(default)]
    advance: Option<Vec<u64>>,
}

fn from_json(
    v: &JsonController,
    r: &Resolved,
    grids: Option<(Grid, Grid)>,
    certificate: Certificate,
) -> Result<Source> {
    ensure!(
        v.format == "ddabs-controller" && v.version == 1,
        "not a ddabs controller of format version 1"
    );
    let sg = &v.state_grid;
    let (grid, input) = grids.unwrap_or_else(|| (r.state_grid.clone(), r.input_grid.clone()));
    ensure!(
        same_grid(&grid, &sg.eta, &sg.first_center, &sg.cells),
        "its grid is not the run's ({})",
        grid_words(&grid)
    );
    let cells = grid.len();
    let n_u = input.len();
    let kind = v.spec.kind.as_str();
    let (modes, memory) = match kind {
        "ltl" => {
            let ltl = r.spec.ltl().context(
                "controller.json is an LTL controller, the configuration has no LTL specification",
            )?;
            let d = &ltl.dfa;
            ensure!(d.states <= MAX_MODES, "{} automaton states", d.states);
            ensure!(
                v.automaton.as_ref().map(|a| a.states) == Some(d.states)
                    && v.propositions.as_ref() == Some(&d.props),
                "its automaton is not the configuration's"
            );
            (
                d.states,
                Memory::Automaton(Automaton {
                    props: d.props.clone(),
                    labels: ltl.labels.clone(),
                    states: d.states,
                    next: d.next.clone(),
                    met: d.accepts_all(),
                    broken: d.rejecting(),
                }),
            )
        }
        "recurrence" => {
            let k = v.modes.len();
            ensure!(k > 0 && k <= MAX_MODES, "{k} modes");
            (k, Memory::Recurrence { modes: k })
        }
        k => bail!("a controller of kind {k:?} (this ddabs compiles \"ltl\" and \"recurrence\")"),
    };
    let mut classes = Classes::default();
    let none = classes.id(Class::NoGuarantee);
    let total = (modes as u64) * cells as u64;
    ensure!(
        total <= 1 << 34,
        "{modes} modes of {cells} cells are too many"
    );
    let mut class = vec![none; modes * cells];
    for (k, m) in v.modes.iter().enumerate() {
        let q = match kind {
            "ltl" => m.state.context("a mode without its state")?,
            _ => m.mode.context("a mode without its number")?,
        };
        ensure!(q < modes, "mode {q} of {modes}");
        ensure!(kind == "ltl" || q == k, "modes out of order");
        let mut advance = vec![false; if m.advance.is_some() { cells } else { 0 }];
        for &c in m.advance.iter().flatten() {
            ensure!(c < cells as u64, "advance cell {c} of {cells}");
            advance[c as usize] = true;
        }
        for (c, ins) in &m.cells {
            ensure!(*c < cells as u64, "cell {c} of {cells}");
            let mut set = Vec::with_capacity(ins.len());
            for &u in ins {
                ensure!(u < n_u as u64, "input {u} of {n_u}");
                set.push(u as u32);
            }
            set.sort_unstable();
            set.dedup();
            if set.is_empty() {
                continue;
            }
            let c = *c as usize;
            class[q * cells + c] = classes.id(Class::Inputs {
                set,
                advance: advance.get(c).copied().unwrap_or(false),
            });
        }
    }
    Ok(Source {
        inputs: (0..n_u).map(|u| input.center_vec(u)).collect(),
        m: input.dim(),
        grid,
        class,
        classes: classes.list,
        modes,
        memory,
        certificate,
    })
}

/// The certificate of a run: the summary's guarantee, confidence and parameters, the grid, the
/// specification and the configuration's digest (the recording manifest's when there is one).
fn certificate(dir: &Path, r: &Resolved, s: &serde_json::Value) -> Result<Certificate> {
    let text = |k: &str| -> String {
        match &s[k] {
            serde_json::Value::String(t) => t.clone(),
            serde_json::Value::Null => "none".into(),
            v => v.to_string(),
        }
    };
    let seed = s["seed"].as_u64().context("summary.json has no seed")?;
    let digest = ddabs_recordings::config_digest(&r.text, seed);
    let manifest = find_manifest(dir);
    if let Some(m) = &manifest {
        if let Some(d) = m["digest"]["config"].as_str() {
            ensure!(
                d == digest,
                "the recording manifest's configuration digest {d} is not the run's {digest}"
            );
        }
    }
    let growth = text("growth_bound");
    let mut facts = vec![
        ("guarantee".to_string(), text("guarantee")),
        ("growth bound".to_string(), growth.clone()),
        ("specification".to_string(), spec_words(r)),
        ("result".to_string(), text("result")),
    ];
    if growth == "model" || growth == "exact" {
        // a baseline from the model: no data, no confidence parameters
    } else if s["guarantee"] == "cover" {
        let m = &s["cover"]["m"];
        let largest = m
            .as_array()
            .into_iter()
            .flatten()
            .flat_map(|a| a.as_array().into_iter().flatten())
            .flat_map(|row| row.as_array().into_iter().flatten())
            .filter_map(|v| v.as_f64())
            .fold(0.0f64, f64::max);
        facts.push((
            "M (cover)".to_string(),
            format!(
                "{}, largest entry {}; every entry in summary.json (cover.m)",
                s["cover"]["m_source"].as_str().unwrap_or("unknown"),
                fmt_g17(largest)
            ),
        ));
    } else {
        facts.extend([
            ("epsilon".to_string(), text("epsilon")),
            ("beta".to_string(), text("beta")),
            ("samples per pair".to_string(), text("samples_per_pair")),
            ("L per input".to_string(), text("lipschitz")),
            ("L source".to_string(), text("lipschitz_source")),
        ]);
    }
    let summary_digest = {
        use sha2::Digest as _;
        let bytes = std::fs::read(dir.join("summary.json")).unwrap_or_default();
        sha2::Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    };
    facts.push(("summary.json SHA-256".to_string(), summary_digest));
    facts.extend([
        ("tau".to_string(), text("tau")),
        ("disturbance".to_string(), text("disturbance")),
        ("simulator".to_string(), text("simulator")),
        ("grid".to_string(), text("grid")),
        (
            "configuration digest (SHA-256 of config.toml, NUL, seed)".to_string(),
            digest,
        ),
        ("seed".to_string(), seed.to_string()),
    ]);
    for (i, w) in s["warnings"].as_array().into_iter().flatten().enumerate() {
        facts.push((
            format!("warning {}", i + 1),
            w.as_str().unwrap_or_default().into(),
        ));
    }
    for (i, w) in s["caveats"].as_array().into_iter().flatten().enumerate() {
        facts.push((
            format!("caveat {}", i + 1),
            w.as_str().unwrap_or_default().into(),
        ));
    }
    if let Some(w) = s["network"]["warning"].as_str() {
        facts.push(("network".into(), w.into()));
    }
    Ok(Certificate {
        source: format!(
            "a ddabs run of simulator {} (configuration digest below)",
            text("simulator")
        ),
        ddabs_version: env!("CARGO_PKG_VERSION").to_string(),
        facts,
        confidence: text("confidence"),
    })
}

/// The specification in words.
fn spec_words(r: &Resolved) -> String {
    match r.spec.ltl() {
        Some(l) => format!("LTL {}", l.formula),
        None => format!("{:?}", r.spec.kind()).to_lowercase(),
    }
}

/// The recording manifest of a run's folder, if it was recorded next to it.
fn find_manifest(dir: &Path) -> Option<serde_json::Value> {
    let candidates: [PathBuf; 2] = [
        dir.join("manifest.json"),
        dir.join("recording/manifest.json"),
    ];
    candidates
        .iter()
        .find_map(|p| std::fs::read_to_string(p).ok())
        .and_then(|t| serde_json::from_str(&t).ok())
}
