//! Output files: SCOTS v0.2's StaticController text format, the binary abstraction, atomic writes.

use anyhow::{Context, Result};
use ddabs_common::abstraction::Abstraction;
use ddabs_common::games::GameResult;
use ddabs_common::grid::Grid;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::Path;

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// C's `%.17g` (what SCOTS's `setprecision(max_digits10)` prints for a double).
pub fn fmt_g17(v: f64) -> String {
    if v == 0.0 {
        return if v.is_sign_negative() {
            "-0".into()
        } else {
            "0".into()
        };
    }
    if !v.is_finite() {
        return if v.is_nan() {
            "nan".into()
        } else if v > 0.0 {
            "inf".into()
        } else {
            "-inf".into()
        };
    }
    let p = 17i32;
    let e = format!("{:.*e}", (p - 1) as usize, v);
    let (mant, exp) = e.split_once('e').expect("exponent");
    let x: i32 = exp.parse().expect("exponent digits");
    let strip = |s: String| -> String {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    };
    if x < -4 || x >= p {
        let m = strip(mant.to_string());
        format!("{m}e{}{:02}", if x < 0 { '-' } else { '+' }, x.abs())
    } else {
        strip(format!("{:.*}", (p - 1 - x) as usize, v))
    }
}

fn grid_block(s: &mut String, title: &str, dim: usize, eta: &[f64], ll: &[f64], ur: &[f64]) {
    let vec = |s: &mut String, name: &str, v: &[f64]| {
        let _ = writeln!(s, "#VECTOR:{name}\n#BEGIN:{}", v.len());
        for x in v {
            let _ = writeln!(s, "{}", fmt_g17(*x));
        }
        s.push_str("#END\n");
    };
    let _ = writeln!(s, "#SCOTS:{title}\n#TYPE:UNIFORMGRID\n#MEMBER:DIM\n{dim}");
    vec(s, "ETA", eta);
    vec(s, "LOWER_LEFT", ll);
    vec(s, "UPPER_RIGHT", ur);
}

fn corners(g: &Grid) -> (Vec<f64>, Vec<f64>) {
    let ll = g.first.clone();
    let ur = (0..g.dim())
        .map(|k| g.first[k] + g.eta[k] * (g.n[k] as f64 - 1.0))
        .collect();
    (ll, ur)
}

/// The controller in SCOTS v0.2's StaticController format: winning states with at least one
/// allowed input (for reach games the target cells, where the specification is already met, are
/// not listed, as in SCOTS), each row `i j_0 j_1 ...`.
///
/// LOWER_LEFT is the centre of the first cell and UPPER_RIGHT that of the last, so any reader that
/// takes LOWER_LEFT + k·ETA gets the right cells. SCOTS's own reader rebuilds the grid from
/// multiples of ETA, so it reads back exactly only `scots`-convention grids.
pub fn controller_scs(state: &Grid, input: &Grid, game: &GameResult, target: &[bool]) -> String {
    let mut s = String::with_capacity(64 * 1024);
    s.push_str("#SCOTS:v0.2\n#TYPE:STATICCONTROLLER\n");
    let (ll, ur) = corners(state);
    grid_block(&mut s, "STATE_SPACE", state.dim(), &state.eta, &ll, &ur);
    let (ll, ur) = corners(input);
    grid_block(&mut s, "INPUT_SPACE", input.dim(), &input.eta, &ll, &ur);
    let n_x = state.len();
    let n_u = input.len();
    let _ = writeln!(
        s,
        "#TYPE:WINNINGDOMAIN\n#SCOTS:i (state) j_0 ... j_n (valid inputs)\n#MATRIX:DATA\n#BEGIN:{n_x} {n_u}"
    );
    // the rows in chunks of cells on the pool, joined in order (SCOTS's DC-DC has 593,089 rows)
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 14;
    let rows: Vec<String> = (0..n_x.div_ceil(CHUNK))
        .into_par_iter()
        .map(|i| {
            let mut out = String::new();
            let mut num = itoa::Buffer::new();
            for c in i * CHUNK..((i + 1) * CHUNK).min(n_x) {
                if !game.winning[c] || target[c] {
                    continue;
                }
                let mut first = true;
                for u in (0..n_u).filter(|&u| game.controller.is_allowed(0, c, u)) {
                    if first {
                        out.push_str(num.format(c));
                        out.push(' ');
                        first = false;
                    }
                    out.push_str(num.format(u));
                    out.push(' ');
                }
                if !first {
                    out.push('\n');
                }
            }
            out
        })
        .collect();
    s.reserve(rows.iter().map(String::len).sum::<usize>() + 8);
    for r in rows {
        s.push_str(&r);
    }
    s.push_str("#END\n");
    s
}

/// Whether an LTL specification's controller needs memory: it does when the solved game has
/// inputs in more than one automaton state (a live state of `Dfa::live` with no winning cell, a
/// rejecting sink or an accepting state never needs an input). With inputs in one state only, a
/// closed loop that leaves that state has met the specification or lost already, so the
/// controller of that state alone (`controller.scs`) is the whole controller.
pub fn ltl_needs_memory(ltl: &ddabs_common::config::LtlSpec, game: &GameResult) -> bool {
    let live = ltl.dfa.live();
    (0..ltl.dfa.states)
        .filter(|&q| {
            live[q]
                && game
                    .controller
                    .allowed
                    .get(q)
                    .is_some_and(|bits| bits.iter().any(|w| *w != 0))
        })
        .count()
        > 1
}

/// `controller.json` of an LTL specification (format in the README, "Outputs"): the automaton,
/// and per automaton state the winning cells with their allowed inputs. The controller reads
/// the label of the current state, moves the automaton (`next[q][letter]`), and applies an
/// allowed input of (cell, new state).
pub fn controller_json(
    ltl: &ddabs_common::config::LtlSpec,
    state: &Grid,
    input: &Grid,
    game: &GameResult,
) -> String {
    let d = &ltl.dfa;
    let letters = d.letters();
    let next: Vec<Vec<u32>> = (0..d.states)
        .map(|q| d.next[q * letters..(q + 1) * letters].to_vec())
        .collect();
    let goal: Vec<usize> = (0..d.states).filter(|&q| d.goal[q]).collect();
    let priorities: Vec<Vec<u8>> = (0..d.states)
        .map(|q| d.priority[q * letters..(q + 1) * letters].to_vec())
        .collect();
    let live = d.live();
    let modes: Vec<serde_json::Value> = (0..d.states)
        .filter(|&q| live[q])
        .map(|q| serde_json::json!({ "state": q, "cells": mode_cells(state, game, q) }))
        .collect();
    let (ll, _) = corners(state);
    let inputs: Vec<Vec<f64>> = (0..input.len()).map(|u| input.center_vec(u)).collect();
    let v = serde_json::json!({
        "format": "ddabs-controller",
        "version": 1,
        "spec": {
            "kind": "ltl",
            "formula": ltl.formula,
            "fragment": d.fragment,
        },
        "propositions": d.props,
        "automaton": {
            "states": d.states,
            "start": 0,
            "letters": letters,
            "next": next,
            match d.fragment {
                ddabs_common::ltl::Fragment::CoSafety => "accepting",
                ddabs_common::ltl::Fragment::Safety => "rejecting",
                ddabs_common::ltl::Fragment::Parity => "unused",
            }: goal,
            "priorities": priorities,
        },
        "needs_memory": ltl_needs_memory(ltl, game),
        "state_grid": { "first_center": ll, "eta": state.eta, "cells": state.n },
        "inputs": inputs,
        "modes": modes,
    });
    serde_json::to_string_pretty(&v).expect("plain JSON") + "\n"
}

/// The cells with inputs in a controller's mode, as `[cell, [inputs...]]`.
fn mode_cells(state: &Grid, game: &GameResult, mode: usize) -> Vec<serde_json::Value> {
    (0..state.len())
        .filter_map(|c| {
            let ins = game.controller.inputs(mode, c);
            (!ins.is_empty()).then(|| serde_json::json!([c, ins]))
        })
        .collect()
}

/// `controller.json` of a recurrence game with several targets (README, "Outputs"): per mode i
/// (steering towards target i), the cells with their allowed inputs and the cells where, after the
/// step, the mode advances to i + 1 (mod the number of targets).
pub fn controller_json_recurrence(state: &Grid, input: &Grid, game: &GameResult) -> String {
    let modes: Vec<serde_json::Value> = (0..game.controller.allowed.len())
        .map(|i| {
            let cells = mode_cells(state, game, i);
            let advance: Vec<usize> = game
                .controller
                .advance
                .get(i)
                .map(|a| (0..state.len()).filter(|&c| a[c]).collect())
                .unwrap_or_default();
            serde_json::json!({ "mode": i, "cells": cells, "advance": advance })
        })
        .collect();
    let (ll, _) = corners(state);
    let inputs: Vec<Vec<f64>> = (0..input.len()).map(|u| input.center_vec(u)).collect();
    let v = serde_json::json!({
        "format": "ddabs-controller",
        "version": 1,
        "spec": { "kind": "recurrence", "targets": modes.len() },
        "needs_memory": true,
        "state_grid": { "first_center": ll, "eta": state.eta, "cells": state.n },
        "inputs": inputs,
        "modes": modes,
    });
    serde_json::to_string_pretty(&v).expect("plain JSON") + "\n"
}

/// Magic of `abstraction.bin`.
pub const ABSTRACTION_MAGIC: &[u8; 8] = b"DDABSABS";
/// Format version of `abstraction.bin` this ddabs writes: the growth bounds first, at offsets
/// known before any bound is in, so that a run streams them into the file as they arrive.
pub const ABSTRACTION_VERSION: u32 = 2;
/// The format version before (the growth bounds after the abstraction), which
/// [`read_abstraction`] still reads.
pub const ABSTRACTION_VERSION_1: u32 = 1;

/// Everything `abstraction.bin` holds: the grids, the abstraction, the growth bounds and the
/// synthesised controller, so that `ddabs export` and other tools need nothing else. Version 1
/// is this struct in bincode; version 2 the same values with the bounds first.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AbstractionFile {
    /// State grid.
    pub state_grid: Grid,
    /// Input grid.
    pub input_grid: Grid,
    /// Status and post box per pair.
    pub abstraction: Abstraction,
    /// Nominal successor per pair (`n` values each).
    pub center: Vec<f64>,
    /// Post radius λ per pair.
    pub radius: Vec<f64>,
    /// The game's result (winning cells, values, controller).
    pub game: GameResult,
    /// Cells counted as target of a reach game.
    pub target: Vec<bool>,
}

fn bin_cfg() -> impl bincode::config::Config {
    bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
}

/// [`AbstractionFile`] borrowed from a run's outputs, without copying gigabytes first.
#[derive(Serialize)]
pub struct AbstractionRef<'a> {
    /// State grid.
    pub state_grid: &'a Grid,
    /// Input grid.
    pub input_grid: &'a Grid,
    /// Status and post box per pair.
    pub abstraction: &'a Abstraction,
    /// Nominal successor per pair.
    pub center: &'a [f64],
    /// Post radius per pair.
    pub radius: &'a [f64],
    /// The game's result.
    pub game: &'a GameResult,
    /// Cells counted as target of a reach game.
    pub target: &'a [bool],
}

/// What follows the growth bounds in `abstraction.bin` version 2, borrowed.
#[derive(Serialize)]
pub struct TailRef<'a> {
    /// State grid.
    pub state_grid: &'a Grid,
    /// Input grid.
    pub input_grid: &'a Grid,
    /// Status and post box per pair.
    pub abstraction: &'a Abstraction,
    /// The game's result.
    pub game: &'a GameResult,
    /// Cells counted as target of a reach game.
    pub target: &'a [bool],
}

/// What follows the growth bounds in `abstraction.bin` version 2.
#[derive(Deserialize)]
struct Tail {
    state_grid: Grid,
    input_grid: Grid,
    abstraction: Abstraction,
    game: GameResult,
    target: Vec<bool>,
}

/// `abstraction.bin` version 2: magic, u32 version, u32 state dimension `n`, u64 pairs `P`, then
/// the `P n` centres and the `P n` radii (f64, little-endian, pair by pair), then [`TailRef`] in
/// bincode 2 with little-endian fixed-width integers.
pub fn abstraction_bin(file: &AbstractionFile) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    write_v2(&mut out, &file_ref(file))?;
    Ok(out)
}

/// `abstraction.bin` version 1: magic, u32 version 1, then [`AbstractionFile`] in bincode 2 with
/// little-endian fixed-width integers (the format before the bounds came first; the golden test
/// compares a run's outputs to earlier versions' through it).
pub fn abstraction_bin_v1(file: &AbstractionFile) -> Result<Vec<u8>> {
    let mut out = ABSTRACTION_MAGIC.to_vec();
    out.extend_from_slice(&ABSTRACTION_VERSION_1.to_le_bytes());
    out.extend(bincode::serde::encode_to_vec(file, bin_cfg()).context("encoding the abstraction")?);
    Ok(out)
}

fn file_ref(file: &AbstractionFile) -> AbstractionRef<'_> {
    AbstractionRef {
        state_grid: &file.state_grid,
        input_grid: &file.input_grid,
        abstraction: &file.abstraction,
        center: &file.center,
        radius: &file.radius,
        game: &file.game,
        target: &file.target,
    }
}

/// The tail of `file`.
pub fn tail_of<'a>(file: &AbstractionRef<'a>) -> TailRef<'a> {
    TailRef {
        state_grid: file.state_grid,
        input_grid: file.input_grid,
        abstraction: file.abstraction,
        game: file.game,
        target: file.target,
    }
}

/// Version 2's bytes of `file` into `w`.
fn write_v2(w: &mut impl std::io::Write, file: &AbstractionRef) -> Result<()> {
    let a = file.abstraction;
    w.write_all(ABSTRACTION_MAGIC)?;
    w.write_all(&ABSTRACTION_VERSION.to_le_bytes())?;
    w.write_all(&(a.dim as u32).to_le_bytes())?;
    w.write_all(&(a.pairs() as u64).to_le_bytes())?;
    for values in [file.center, file.radius] {
        in_batches(w, values.len(), 1 << 14, 64, |i, out| {
            out.extend_from_slice(&values[i].to_le_bytes())
        })?;
    }
    encode_tail(w, &tail_of(file), 1 << 14, 64)
}

/// Writes `abstraction.bin` (the bytes of [`abstraction_bin`]) to `path`, streamed through a
/// temporary file and a rename.
pub fn write_abstraction(path: &Path, file: &AbstractionRef) -> Result<()> {
    let tmp = path.with_extension("partial");
    let f = std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut w = std::io::BufWriter::with_capacity(1 << 22, f);
    write_v2(&mut w, file).with_context(|| format!("writing {}", tmp.display()))?;
    w.into_inner()
        .map_err(|e| e.into_error())
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// The tail in bincode, as `bincode::serde` encodes [`TailRef`], with the arrays that have an
/// entry per pair (statuses, post corners) encoded on the pool in batches: bincode puts a
/// struct's fields one after the other with nothing between them, and a sequence as its length
/// (`u64`) then its elements, so each part can be encoded on its own. The serde encoding is the
/// test's oracle.
pub fn encode_tail(
    w: &mut (impl std::io::Write + ?Sized),
    file: &TailRef,
    chunk: usize,
    batch: usize,
) -> Result<()> {
    use ddabs_common::growth::PairStatus;
    fn put<T: Serialize + ?Sized>(w: &mut (impl std::io::Write + ?Sized), v: &T) -> Result<()> {
        let bytes = bincode::serde::encode_to_vec(v, bin_cfg())?;
        w.write_all(&bytes)?;
        Ok(())
    }
    let a = file.abstraction;
    let (d, pairs) = (a.dim, a.pairs());
    put(w, file.state_grid)?;
    put(w, file.input_grid)?;
    put(w, &a.dim)?;
    put(w, &a.n_x)?;
    put(w, &a.n_u)?;
    put(w, &a.n)?;
    let status: Vec<Vec<u8>> = PairStatus::ALL
        .iter()
        .map(|s| bincode::serde::encode_to_vec(s, bin_cfg()))
        .collect::<Result<_, _>>()?;
    put(w, &pairs)?;
    in_batches(w, pairs, chunk, batch, |p, out| {
        out.extend_from_slice(&status[a.status(p) as usize])
    })?;
    for upper in [false, true] {
        put(w, &(pairs * d))?;
        in_batches(w, pairs, chunk, batch, |p, out| {
            let mut stack = ([0u32; 32], [0u32; 32]);
            let mut heap: (Vec<u32>, Vec<u32>);
            let (lo, hi): (&mut [u32], &mut [u32]) = if d <= 32 {
                (&mut stack.0[..d], &mut stack.1[..d])
            } else {
                heap = (vec![0; d], vec![0; d]);
                (&mut heap.0, &mut heap.1)
            };
            if a.valid(p) {
                a.post_into(p, lo, hi);
            }
            for v in if upper { &*hi } else { &*lo } {
                out.extend_from_slice(&v.to_le_bytes());
            }
        })?;
    }
    put(w, file.game)?;
    put(w, file.target)
}

/// Writes `f(i, out)` for every `i` in `0..n`, in order, computed on the pool in chunks of
/// `chunk` items, `batch` chunks at a time (so that memory stays one batch whatever `n` is).
fn in_batches(
    w: &mut (impl std::io::Write + ?Sized),
    n: usize,
    chunk: usize,
    batch: usize,
    f: impl Fn(usize, &mut Vec<u8>) + Sync,
) -> Result<()> {
    use rayon::prelude::*;
    for start in (0..n).step_by(batch * chunk) {
        let end = (start + batch * chunk).min(n);
        let parts: Vec<Vec<u8>> = (start..end)
            .step_by(chunk)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|c| {
                let mut out = Vec::new();
                for i in c..(c + chunk).min(end) {
                    f(i, &mut out);
                }
                out
            })
            .collect();
        for part in parts {
            w.write_all(&part)?;
        }
    }
    Ok(())
}

/// Reads `abstraction.bin`, of format version 2 or 1, checking every size before it allocates.
pub fn read_abstraction(path: &Path) -> Result<AbstractionFile> {
    use std::io::Read as _;
    let what = || path.display().to_string();
    let mut f = std::fs::File::open(path).with_context(|| format!("reading {}", what()))?;
    let len = f
        .metadata()
        .with_context(|| format!("reading {}", what()))?
        .len();
    let mut head = [0u8; 12];
    if len < 12 || f.read_exact(&mut head).is_err() || &head[..8] != ABSTRACTION_MAGIC {
        anyhow::bail!("{} is not a ddabs abstraction file", what());
    }
    let v = u32::from_le_bytes([head[8], head[9], head[10], head[11]]);
    let file = match v {
        ABSTRACTION_VERSION_1 => {
            let mut bytes = Vec::new();
            f.read_to_end(&mut bytes)
                .with_context(|| format!("reading {}", what()))?;
            let (file, _): (AbstractionFile, usize) =
                bincode::serde::decode_from_slice(&bytes, bin_cfg())
                    .with_context(|| format!("decoding {}", what()))?;
            file
        }
        ABSTRACTION_VERSION => {
            let mut more = [0u8; 12];
            f.read_exact(&mut more)
                .with_context(|| format!("{}: the header is cut short", what()))?;
            let n = u32::from_le_bytes(more[..4].try_into().expect("four bytes")) as u64;
            let pairs = u64::from_le_bytes(more[4..].try_into().expect("eight bytes"));
            let values = pairs.checked_mul(n).filter(|v| {
                v.checked_mul(16)
                    .is_some_and(|b| b <= len.saturating_sub(24))
            });
            let Some(values) = values else {
                anyhow::bail!(
                    "{}: {pairs} pairs of dimension {n} do not fit its {len} bytes",
                    what()
                );
            };
            let mut read_f64 = |count: u64| -> Result<Vec<f64>> {
                let mut out = Vec::with_capacity(count as usize);
                let mut buf = vec![0u8; 1 << 20];
                let mut left = count as usize * 8;
                while left > 0 {
                    let k = left.min(buf.len());
                    f.read_exact(&mut buf[..k])
                        .with_context(|| format!("reading {}", what()))?;
                    out.extend(
                        buf[..k]
                            .chunks_exact(8)
                            .map(|b| f64::from_le_bytes(b.try_into().expect("eight bytes"))),
                    );
                    left -= k;
                }
                Ok(out)
            };
            let center = read_f64(values)?;
            let radius = read_f64(values)?;
            let mut bytes = Vec::new();
            f.read_to_end(&mut bytes)
                .with_context(|| format!("reading {}", what()))?;
            let (t, _): (Tail, usize) = bincode::serde::decode_from_slice(&bytes, bin_cfg())
                .with_context(|| format!("decoding {}", what()))?;
            if t.abstraction.pairs() as u64 != pairs || t.abstraction.dim as u64 != n {
                anyhow::bail!(
                    "{}: the header says {pairs} pairs of dimension {n}, the abstraction {} of {}",
                    what(),
                    t.abstraction.pairs(),
                    t.abstraction.dim
                );
            }
            AbstractionFile {
                state_grid: t.state_grid,
                input_grid: t.input_grid,
                abstraction: t.abstraction,
                center,
                radius,
                game: t.game,
                target: t.target,
            }
        }
        _ => anyhow::bail!(
            "{}: format version {v}, this ddabs reads versions {ABSTRACTION_VERSION_1} and {ABSTRACTION_VERSION}",
            what()
        ),
    };
    let pairs = file.abstraction.n_x * file.abstraction.n_u;
    let n = file.abstraction.dim;
    if file.center.len() != pairs * n
        || file.radius.len() != pairs * n
        || file.game.winning.len() != file.abstraction.n_x
    {
        anyhow::bail!("{}: inconsistent sizes", what());
    }
    Ok(file)
}

/// The state and input grids of the `abstraction.bin` open in `f` (read from `path`), of format
/// version 2 or 1, without reading the rest (version 2's growth bounds are skipped).
pub fn read_grids(f: std::fs::File, path: &Path) -> Result<(Grid, Grid)> {
    use std::io::{Read as _, Seek as _};
    let what = || path.display().to_string();
    let len = f
        .metadata()
        .with_context(|| format!("reading {}", what()))?
        .len();
    let mut r = std::io::BufReader::new(f);
    let mut head = [0u8; 12];
    if r.read_exact(&mut head).is_err() || &head[..8] != ABSTRACTION_MAGIC {
        anyhow::bail!("{} is not a ddabs abstraction file", what());
    }
    match u32::from_le_bytes([head[8], head[9], head[10], head[11]]) {
        ABSTRACTION_VERSION_1 => {}
        ABSTRACTION_VERSION => {
            let mut more = [0u8; 12];
            r.read_exact(&mut more)
                .with_context(|| format!("{}: the header is cut short", what()))?;
            let n = u32::from_le_bytes(more[..4].try_into().expect("four bytes")) as u64;
            let pairs = u64::from_le_bytes(more[4..].try_into().expect("eight bytes"));
            let skip = pairs
                .checked_mul(n)
                .and_then(|v| v.checked_mul(16))
                .filter(|&b| b <= len.saturating_sub(24));
            let Some(skip) = skip else {
                anyhow::bail!("{}: {pairs} pairs of dimension {n} do not fit its {len} bytes", what());
            };
            r.seek(std::io::SeekFrom::Start(24 + skip))
                .with_context(|| format!("reading {}", what()))?;
        }
        v => anyhow::bail!(
            "{}: format version {v}, this ddabs reads versions {ABSTRACTION_VERSION_1} and {ABSTRACTION_VERSION}",
            what()
        ),
    }
    let cfg = bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
        .with_limit::<{ 1 << 20 }>();
    bincode::serde::decode_from_std_read(&mut r.take(1 << 20), cfg)
        .with_context(|| format!("decoding the grids of {}", what()))
}

/// What `ddabs export` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum ExportWhat {
    /// One row per (cell, input): `cell,input,status,x_0..,u_0..,center_0..,radius_0..`.
    Bounds,
    /// One row per allowed (cell, input) of the controller: `cell,input,x_0..,u_0..`; a
    /// controller with memory (LTL, recurrence with several targets) gets a first column `mode`
    /// (the automaton state, or the recurrence mode) and a row per allowed (mode, cell, input).
    Controller,
    /// One row per winning cell (from the automaton's start state, for LTL):
    /// `cell,value,x_0..`.
    Winning,
    /// LTL runs: one row per cell, `cell,x_0..,` then a column per proposition: `1` when it
    /// holds in the whole cell, `0` when nowhere in it, `?` when the cell straddles its set
    /// (the game lets the adversary choose).
    Labels,
}

/// Output format of `ddabs export`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum ExportFormat {
    /// Comma-separated values with a header line.
    Csv,
    /// A JSON array of objects.
    Json,
}

/// Writes an export to `w`; `spec` is the run's configuration (needed for `labels` only).
pub fn export(
    f: &AbstractionFile,
    spec: Option<&ddabs_common::config::Resolved>,
    what: ExportWhat,
    format: ExportFormat,
    w: &mut dyn std::io::Write,
) -> Result<()> {
    let n = f.state_grid.dim();
    let m = f.input_grid.dim();
    let n_u = f.abstraction.n_u;
    let names = |p: &str, k: usize| (0..k).map(|i| format!("{p}_{i}")).collect::<Vec<_>>();
    let mut header: Vec<String> = Vec::new();
    let mut rows: Vec<Vec<String>> = Vec::new();
    let num = |v: f64| format!("{v:?}");
    match what {
        ExportWhat::Bounds => {
            header.extend(["cell", "input", "status"].map(String::from));
            header.extend(names("x", n));
            header.extend(names("u", m));
            header.extend(names("center", n));
            header.extend(names("radius", n));
            for c in 0..f.abstraction.n_x {
                let x = f.state_grid.center_vec(c);
                for u in 0..n_u {
                    let p = c * n_u + u;
                    let mut r = vec![
                        c.to_string(),
                        u.to_string(),
                        f.abstraction.status(p).name().to_string(),
                    ];
                    r.extend(x.iter().map(|v| num(*v)));
                    r.extend(f.input_grid.center_vec(u).iter().map(|v| num(*v)));
                    r.extend(f.center[p * n..(p + 1) * n].iter().map(|v| num(*v)));
                    r.extend(f.radius[p * n..(p + 1) * n].iter().map(|v| num(*v)));
                    rows.push(r);
                }
            }
        }
        ExportWhat::Controller => {
            let modes = f.game.controller.allowed.len();
            if modes > 1 {
                header.push("mode".into());
            }
            header.extend(["cell", "input"].map(String::from));
            header.extend(names("x", n));
            header.extend(names("u", m));
            for mode in 0..modes {
                for c in 0..f.abstraction.n_x {
                    if modes == 1 && !f.game.winning[c] {
                        continue;
                    }
                    let ins = f.game.controller.inputs(mode, c);
                    if ins.is_empty() {
                        continue;
                    }
                    let x = f.state_grid.center_vec(c);
                    for u in ins {
                        let mut r = if modes > 1 {
                            vec![mode.to_string()]
                        } else {
                            vec![]
                        };
                        r.extend([c.to_string(), u.to_string()]);
                        r.extend(x.iter().map(|v| num(*v)));
                        r.extend(f.input_grid.center_vec(u).iter().map(|v| num(*v)));
                        rows.push(r);
                    }
                }
            }
        }
        ExportWhat::Labels => {
            let ltl = match spec.and_then(|r| r.spec.ltl()) {
                Some(l) => l,
                None => anyhow::bail!(
                    "`labels` exports the propositions of an LTL specification; this run has none"
                ),
            };
            header.push("cell".into());
            header.extend(names("x", n));
            header.extend(ltl.dfa.props.iter().cloned());
            let labels = ddabs_common::synthesis::cell_labels(ltl, &f.state_grid);
            for c in 0..f.abstraction.n_x {
                let set = &labels.sets[labels.cell[c] as usize];
                let mut r = vec![c.to_string()];
                r.extend(f.state_grid.center_vec(c).iter().map(|v| num(*v)));
                for i in 0..ltl.dfa.props.len() {
                    let holds = set.iter().filter(|&&a| (a >> i) & 1 == 1).count();
                    r.push(match holds {
                        0 => "0".into(),
                        k if k == set.len() => "1".into(),
                        _ => "?".into(),
                    });
                }
                rows.push(r);
            }
        }
        ExportWhat::Winning => {
            header.extend(["cell", "value"].map(String::from));
            header.extend(names("x", n));
            for c in 0..f.abstraction.n_x {
                if !f.game.winning[c] {
                    continue;
                }
                let value = f
                    .game
                    .value
                    .get(c)
                    .map(|v| v.to_string())
                    .unwrap_or_default();
                let mut r = vec![c.to_string(), value];
                r.extend(f.state_grid.center_vec(c).iter().map(|v| num(*v)));
                rows.push(r);
            }
        }
    }
    match format {
        ExportFormat::Csv => {
            writeln!(w, "{}", header.join(","))?;
            for r in rows {
                writeln!(w, "{}", r.join(","))?;
            }
        }
        ExportFormat::Json => {
            let arr: Vec<serde_json::Value> = rows
                .into_iter()
                .map(|r| {
                    let obj: serde_json::Map<String, serde_json::Value> = header
                        .iter()
                        .zip(r)
                        .map(|(k, v)| {
                            let val = if let Ok(i) = v.parse::<i64>() {
                                serde_json::Value::from(i)
                            } else if let Ok(x) = v.parse::<f64>() {
                                serde_json::Value::from(x)
                            } else {
                                serde_json::Value::from(v)
                            };
                            (k.clone(), val)
                        })
                        .collect();
                    serde_json::Value::Object(obj)
                })
                .collect();
            serde_json::to_writer_pretty(&mut *w, &arr)?;
            writeln!(w)?;
        }
    }
    Ok(())
}
#[cfg(test)]
mod tests {
    use super::*;
    use ddabs_common::growth::PairStatus;

    /// The batched encoder of `abstraction.bin` gives the bytes of the serde encoding (its
    /// oracle), for posts near and far (the side table), pairs that are not valid, non-finite
    /// bounds, and pair counts that are not a multiple of the chunk or of the batch.
    #[test]
    fn the_batched_abstraction_encoder_matches_serde() {
        use ddabs_common::grid::{Grid, GridConvention};
        // 300 cells a row: posts more than 127 cells from their cell go to the side table
        for (nx, ny, n_u) in [(9u32, 7u32, 3usize), (1, 1, 1), (40, 3, 2), (300, 2, 1)] {
            let g = Grid::new(
                GridConvention::Tile,
                &[0.0, 0.0],
                &[nx as f64, ny as f64],
                &[1.0, 1.0],
            )
            .unwrap();
            let mut abs = Abstraction::new(&g, n_u);
            let (mut center, mut radius) = (Vec::new(), Vec::new());
            for p in 0..abs.pairs() {
                let r = ddabs_common::rng::mix(p as u64 + 1000 * nx as u64);
                let status = PairStatus::ALL[(r % 6) as usize];
                let lo = [(r >> 8) as u32 % nx, (r >> 16) as u32 % ny];
                let hi = [
                    (lo[0] + (r >> 24) as u32 % 3).min(nx - 1),
                    (lo[1] + (r >> 32) as u32 % 3).min(ny - 1),
                ];
                abs.set(p, status, &lo, &hi);
                for k in 0..2 {
                    center.push(if r.is_multiple_of(11) {
                        f64::NAN
                    } else {
                        r as f64 / 7.0 + k as f64
                    });
                    radius.push((r >> 40) as f64 * 1e-3);
                }
            }
            let safe: Vec<bool> = (0..abs.n_x).map(|c| c % 3 != 0).collect();
            let game = ddabs_common::games::safety(&abs, &safe);
            let file = AbstractionRef {
                state_grid: &g,
                input_grid: &g,
                abstraction: &abs,
                center: &center,
                radius: &radius,
                game: &game,
                target: &safe,
            };
            if nx == 300 {
                assert!(abs.wide_posts() > 0, "the test must reach the side table");
            }
            let tail = tail_of(&file);
            let oracle = bincode::serde::encode_to_vec(&tail, bin_cfg()).unwrap();
            for (chunk, batch) in [(1, 1), (7, 3), (1 << 14, 64)] {
                let mut got = Vec::new();
                encode_tail(&mut got, &tail, chunk, batch).unwrap();
                assert!(
                    got == oracle,
                    "{nx}x{ny}, {n_u} inputs, chunk {chunk}, batch {batch}"
                );
            }
            // version 2 and version 1 both read back as the same file (NaN centres compared by
            // their bits)
            let owned = AbstractionFile {
                state_grid: g.clone(),
                input_grid: g.clone(),
                abstraction: abs.clone(),
                center: center.clone(),
                radius: radius.clone(),
                game: game.clone(),
                target: safe.clone(),
            };
            let dir = std::env::temp_dir().join(format!("ddabs-abs-{}-{nx}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            for (name, bytes) in [
                ("v2", abstraction_bin(&owned).unwrap()),
                ("v1", abstraction_bin_v1(&owned).unwrap()),
            ] {
                let path = dir.join(name);
                std::fs::write(&path, &bytes).unwrap();
                let back = read_abstraction(&path).unwrap();
                let grids = read_grids(std::fs::File::open(&path).unwrap(), &path).unwrap();
                assert_eq!(grids, (g.clone(), g.clone()), "{name}: the grids alone");
                assert_eq!(bits(&back.center), bits(&owned.center), "{name}");
                assert_eq!(back.radius, owned.radius, "{name}");
                assert_eq!(back.abstraction, owned.abstraction, "{name}");
                assert_eq!(back.game, owned.game, "{name}");
                assert_eq!(back.target, owned.target, "{name}");
                // cut short, or with a header that claims more pairs than the file holds
                std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
                assert!(read_abstraction(&path).is_err(), "{name} cut short");
            }
            let mut v2 = abstraction_bin(&owned).unwrap();
            v2[16..24].copy_from_slice(&u64::MAX.to_le_bytes());
            std::fs::write(dir.join("big"), &v2).unwrap();
            let e = read_abstraction(&dir.join("big")).unwrap_err().to_string();
            assert!(e.contains("do not fit"), "{e}");
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }

    #[test]
    fn g17_matches_c() {
        // values checked against printf("%.17g")
        assert_eq!(fmt_g17(0.005), "0.0050000000000000001");
        assert_eq!(fmt_g17(1.0), "1");
        assert_eq!(fmt_g17(2.0), "2");
        assert_eq!(fmt_g17(0.6525), "0.65249999999999997");
        assert_eq!(fmt_g17(-3.5), "-3.5");
        assert_eq!(fmt_g17(1e-5), "1.0000000000000001e-05");
        assert_eq!(fmt_g17(1e20), "1e+20");
        assert_eq!(fmt_g17(0.1), "0.10000000000000001");
    }
}
