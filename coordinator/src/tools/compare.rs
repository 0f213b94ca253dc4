//! `ddabs compare`: the winning domains of runs on the same grid, pairwise, in the layout of the
//! paper's Table 5 (cells in both, in one only, with their shares), and a few states one
//! controller claims and another does not.

use crate::pipeline::output::read_abstraction;
use anyhow::{bail, Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One run of a comparison.
#[derive(Clone, Debug, Serialize)]
pub struct RunEntry {
    /// Its output folder.
    pub dir: String,
    /// Its label in the table: the folder's name (its path where two names are the same).
    pub name: String,
    /// Its growth bound and guarantee, from `summary.json` (when there).
    pub method: String,
    /// Winning cells.
    pub winning_cells: usize,
}

/// One pair of runs.
#[derive(Clone, Debug, Serialize)]
pub struct PairEntry {
    /// Index of run A.
    pub a: usize,
    /// Index of run B.
    pub b: usize,
    /// Cells winning in both.
    pub both: usize,
    /// Cells winning in A only.
    pub only_a: usize,
    /// Cells winning in B only.
    pub only_b: usize,
    /// `both` as a share of A's winning cells (per cent).
    pub both_of_a: f64,
    /// `both` as a share of B's winning cells (per cent).
    pub both_of_b: f64,
    /// Up to five cell centres A claims and B does not.
    pub examples_only_a: Vec<Vec<f64>>,
    /// Up to five cell centres B claims and A does not.
    pub examples_only_b: Vec<Vec<f64>>,
}

/// The whole comparison.
#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    /// Cells of the common grid.
    pub cells: usize,
    /// The runs.
    pub runs: Vec<RunEntry>,
    /// Every pair.
    pub pairs: Vec<PairEntry>,
}

fn method_of(dir: &Path) -> String {
    let Ok(text) = std::fs::read_to_string(dir.join("summary.json")) else {
        return "?".into();
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return "?".into();
    };
    let gb = v["growth_bound"].as_str().unwrap_or("scenario");
    let g = v["guarantee"].as_str().unwrap_or("scenario");
    if gb == "scenario" {
        g.to_string()
    } else {
        gb.to_string()
    }
}

fn pct(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        100.0 * a as f64 / b as f64
    }
}

/// Compares the winning domains of the runs in `dirs` (each with an `abstraction.bin`).
pub fn compare(dirs: &[PathBuf]) -> Result<Comparison> {
    if dirs.len() < 2 {
        bail!("compare needs at least two run folders");
    }
    let mut files = Vec::new();
    for d in dirs {
        let f = read_abstraction(&d.join("abstraction.bin"))
            .with_context(|| format!("run folder {}", d.display()))?;
        if let Some((first, d0)) = files
            .first()
            .map(|(f, d): &(crate::pipeline::output::AbstractionFile, PathBuf)| (f, d))
        {
            if first.state_grid != f.state_grid {
                bail!(
                    "{} and {} are on different grids ({:?} cells of {:?} vs {:?} cells of {:?}): only runs on the same \
                     grid can be compared cell for cell",
                    d0.display(),
                    d.display(),
                    first.state_grid.n,
                    first.state_grid.eta,
                    f.state_grid.n,
                    f.state_grid.eta
                );
            }
        }
        files.push((f, d.clone()));
    }
    let grid = files[0].0.state_grid.clone();
    let base = |d: &Path| {
        d.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| d.display().to_string())
    };
    let runs = files
        .iter()
        .map(|(f, d)| {
            let same = files.iter().filter(|(_, e)| base(e) == base(d)).count() > 1;
            RunEntry {
                dir: d.display().to_string(),
                name: if same {
                    d.display().to_string()
                } else {
                    base(d)
                },
                method: method_of(d),
                winning_cells: f.game.winning.iter().filter(|&&w| w).count(),
            }
        })
        .collect();
    let mut pairs = Vec::new();
    for a in 0..files.len() {
        for b in a + 1..files.len() {
            let (wa, wb) = (&files[a].0.game.winning, &files[b].0.game.winning);
            let (mut both, mut only_a, mut only_b) = (0, 0, 0);
            let (mut ex_a, mut ex_b) = (Vec::new(), Vec::new());
            for c in 0..grid.len() {
                match (wa[c], wb[c]) {
                    (true, true) => both += 1,
                    (true, false) => {
                        only_a += 1;
                        if ex_a.len() < 5 {
                            ex_a.push(grid.center_vec(c));
                        }
                    }
                    (false, true) => {
                        only_b += 1;
                        if ex_b.len() < 5 {
                            ex_b.push(grid.center_vec(c));
                        }
                    }
                    _ => {}
                }
            }
            pairs.push(PairEntry {
                a,
                b,
                both,
                only_a,
                only_b,
                both_of_a: pct(both, both + only_a),
                both_of_b: pct(both, both + only_b),
                examples_only_a: ex_a,
                examples_only_b: ex_b,
            });
        }
    }
    Ok(Comparison {
        cells: grid.len(),
        runs,
        pairs,
    })
}

impl Comparison {
    /// The comparison for people: the runs, then one row per pair as in the paper's Table 5.
    pub fn render(&self) -> String {
        let mut s = format!("{} cells on the common grid\n\n", self.cells);
        for (i, r) in self.runs.iter().enumerate() {
            s.push_str(&format!(
                "[{i}] {:<20} {:<10} {:>10} winning cells  {}\n",
                r.name, r.method, r.winning_cells, r.dir
            ));
        }
        // the paper's Table 5: per row R and column C, |R ∩ C| and |R \ C|, then as shares of |R|
        let k = self.runs.len();
        let cell = |i: usize, j: usize| -> (usize, usize) {
            if i == j {
                return (self.runs[i].winning_cells, 0);
            }
            let p = self
                .pairs
                .iter()
                .find(|p| (p.a, p.b) == (i.min(j), i.max(j)))
                .expect("every pair is compared");
            if i == p.a {
                (p.both, p.only_a)
            } else {
                (p.both, p.only_b)
            }
        };
        let label = |i: usize| {
            let mut l = format!("[{i}] {}", self.runs[i].name);
            if l.chars().count() > 25 {
                l = l.chars().take(24).collect::<String>() + "…";
            }
            l
        };
        let w = (0..k)
            .map(|i| label(i).chars().count())
            .max()
            .unwrap_or(0)
            .max(14);
        s.push_str(&format!("\n{:<w$}", "winning domain"));
        for j in 0..k {
            s.push_str(&format!(" | {:^25}", label(j)));
        }
        s.push_str(&format!("\n{:<w$}", ""));
        for _ in 0..k {
            s.push_str(&format!(" | {:>12} {:>12}", "∩", "row \\ col"));
        }
        s.push('\n');
        for i in 0..k {
            let total = self.runs[i].winning_cells;
            s.push_str(&format!("{:<w$}", label(i)));
            for j in 0..k {
                let (b, o) = cell(i, j);
                s.push_str(&format!(" | {b:>12} {o:>12}"));
            }
            s.push_str(&format!("\n{:<w$}", "  %"));
            for j in 0..k {
                let (b, o) = cell(i, j);
                s.push_str(&format!(
                    " | {:>11.2}% {:>11.2}%",
                    pct(b, total),
                    pct(o, total)
                ));
            }
            s.push('\n');
        }
        for p in &self.pairs {
            for (who, not, ex) in [
                (p.a, p.b, &p.examples_only_a),
                (p.b, p.a, &p.examples_only_b),
            ] {
                if !ex.is_empty() {
                    s.push_str(&format!("\nstates [{who}] claims and [{not}] does not: "));
                    let shown: Vec<String> = ex.iter().map(|x| format!("{x:?}")).collect();
                    s.push_str(&shown.join(", "));
                }
            }
        }
        s.push('\n');
        s
    }
}
