//! Running the method in-process: sample and bound every pair, build the abstraction, solve the
//! game, write the outputs.

use crate::pipeline::bounds::{bound, Bounded};
use crate::pipeline::estimate::estimate;
use crate::pipeline::executor::{Executor, InProcess};
use crate::pipeline::output;
use crate::pipeline::plan::{plan as make_plan, Plan};
use crate::pipeline::refine;
use anyhow::{bail, Context, Result};
use ddabs_common::abstraction::Abstraction;
use ddabs_common::config::{Resolved, SpecKind};
use ddabs_common::games::GameResult;
use ddabs_common::growth::PairStatus;
use ddabs_common::protocol::RecordSpec;
use ddabs_common::synthesis::{build_abstraction, solve_game, Bounds, Solved};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Options of `ddabs run`.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Worker threads (default: all cores).
    pub threads: Option<usize>,
    /// Seed override.
    pub seed: Option<u64>,
    /// What to record, and where.
    pub record: Option<RecordSpec>,
    /// Sample even when the plan's verdict says no controller can come out.
    pub force: bool,
}

/// What `--record` keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Default)]
pub enum RecordMode {
    /// Nothing.
    None,
    /// Growth bounds and task summaries only.
    Bounds,
    /// Every sample (default).
    #[default]
    Samples,
}

/// The recording spec for an output folder (`DIR/recording`), or `None`.
///
/// An earlier run's recording in that folder is replaced: its files are deleted now, before this
/// run writes its own ([`replace_previous_recording`]); with `keep_previous` it is moved aside to
/// `DIR/recording.previous-<unix time>` and kept.
pub fn record_spec(
    mode: RecordMode,
    out: &Path,
    zstd: bool,
    keep_previous: bool,
) -> Result<Option<RecordSpec>> {
    if mode == RecordMode::None {
        return Ok(None);
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let dir = std::fs::canonicalize(out)
        .with_context(|| format!("resolving {}", out.display()))?
        .join("recording");
    if keep_previous && !dir_is_empty(&dir) {
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let mut kept = dir.with_file_name(format!("recording.previous-{stamp}"));
        let mut k = 1;
        while kept.exists() {
            kept = dir.with_file_name(format!("recording.previous-{stamp}-{k}"));
            k += 1;
        }
        std::fs::rename(&dir, &kept)
            .with_context(|| format!("moving the earlier recording {} aside", dir.display()))?;
        tracing::info!(
            "{} held an earlier recording; it is kept as {} (--keep-previous)",
            dir.display(),
            kept.display()
        );
    } else {
        replace_previous_recording(&dir)?;
    }
    Ok(Some(RecordSpec {
        dir: dir.display().to_string(),
        samples: mode == RecordMode::Samples,
        zstd,
    }))
}

fn dir_is_empty(dir: &Path) -> bool {
    std::fs::read_dir(dir)
        .map(|mut d| d.next().is_none())
        .unwrap_or(true)
}

/// The files of an earlier recording in `dir` (MCAP files and the manifest) and their total size;
/// an error when `dir` holds anything else, which a rerun never deletes.
fn previous_recording(dir: &Path) -> Result<(Vec<PathBuf>, u64)> {
    let mut files = Vec::new();
    let mut bytes = 0;
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok((files, 0));
    };
    for e in entries {
        let e = e.with_context(|| format!("listing {}", dir.display()))?;
        let path = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        let ours = name == "manifest.json"
            || name.ends_with(".mcap")
            || (name.starts_with('.') && name.ends_with(".tmp"));
        let meta = e
            .metadata()
            .with_context(|| format!("reading {}", path.display()))?;
        if !ours || !meta.is_file() {
            bail!(
                "{} holds {}, which is not part of a ddabs recording; move it away (a rerun replaces only an \
                 earlier recording's files)",
                dir.display(),
                path.display()
            );
        }
        bytes += meta.len();
        files.push(path);
    }
    Ok((files, bytes))
}

/// Deletes an earlier run's recording in `dir` so that this run's replaces it (only a recording's
/// own files; anything else in `dir` is an error).
pub fn replace_previous_recording(dir: &Path) -> Result<()> {
    let (files, bytes) = previous_recording(dir)?;
    if files.is_empty() {
        return Ok(());
    }
    for f in &files {
        std::fs::remove_file(f).with_context(|| format!("removing {}", f.display()))?;
    }
    tracing::info!(
        "replaced the earlier recording in {} ({:.2} GB; --keep-previous keeps it)",
        dir.display(),
        bytes as f64 / 1e9
    );
    Ok(())
}

/// Free bytes on the file system holding `path` (`None` where unknown).
pub fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a valid NUL-terminated path and `st` a properly sized out-parameter.
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (rc == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}

/// Everything a run produced.
pub struct RunOutput {
    /// The plan.
    pub plan: Plan,
    /// The abstraction.
    pub abstraction: Abstraction,
    /// Growth bounds.
    pub bounds: Bounds,
    /// The game's result.
    pub game: GameResult,
    /// Cells where a reach-avoid specification already holds ([`Solved::met_cells`]).
    pub met_cells: Vec<bool>,
    /// Cells inside the specification's target(s) ([`Solved::target_set`]).
    pub target_set: Vec<bool>,
    /// The summary.
    pub summary: Summary,
    /// The grid of the abstraction (the last level's, with refinement).
    pub grid: ddabs_common::grid::Grid,
}

/// `summary.json`: the plan's keys and the results.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// The plan.
    #[serde(flatten)]
    pub plan: Plan,
    /// Specification kind.
    pub spec: SpecKind,
    /// Winning cells (target cells included for reach-type games).
    pub winning_cells: usize,
    /// Winning cells outside the target (SCOTS's count for reach games).
    pub winning_cells_outside_target: usize,
    /// Whether the initial state's cell wins (null when no initial state was given).
    pub initial_state_winning: Option<bool>,
    /// Pairs with a valid post.
    pub valid_pairs: usize,
    /// Pairs per status.
    pub pair_status: BTreeMap<String, usize>,
    /// Pairs per LP method.
    pub lp_methods: BTreeMap<String, usize>,
    /// Largest slope observed against the nominal successor, per input.
    pub max_observed_slope: Vec<f64>,
    /// Per input: whether the sampled slopes raised the estimated L (and gamma).
    pub lipschitz_raised_by_samples: Vec<bool>,
    /// Per input: the median width of the valid posts in cells, per coordinate (empty when the
    /// input has no valid pair).
    pub post_cells_median: Vec<Vec<u32>>,
    /// Explicit transitions the post boxes stand for.
    pub transitions: u64,
    /// Cells classified as target / safe / obstacle.
    pub cells: BTreeMap<String, usize>,
    /// Seconds per phase.
    pub seconds: BTreeMap<String, f64>,
    /// Simulations the run made (samples, nominal successors, Lipschitz pairs, re-solves).
    pub simulations_done: u64,
    /// Pairs whose simulated successors were not finite (invalid, the sound choice).
    pub non_finite_pairs: usize,
    /// Where non-finite successors first appeared.
    pub non_finite_detail: Option<String>,
    /// Tasks done per worker (empty for an in-process run).
    pub workers: BTreeMap<String, u64>,
    /// Refinement: one entry per level run (`null` without `[refinement]`).
    pub levels: Option<Vec<refine::LevelSummary>>,
    /// The first level whose controller wins from the initial state (`null`: none, or no
    /// refinement).
    pub winning_level: Option<u32>,
    /// Refinement: why the finer levels were not run (`null` when they were, or without
    /// refinement).
    pub refinement_verdict: Option<String>,
    /// The result in words.
    pub result: String,
}

/// Runs a configuration in-process (built-in simulators) and returns its outputs.
pub fn run(r: &Resolved, opts: &RunOptions) -> Result<RunOutput> {
    let mut exec = InProcess::new(r, opts.threads, opts.record.clone())?;
    write_manifest(r, opts, "inprocess", None)?;
    let out = run_with(r, opts, &mut exec);
    exec.finish()?;
    let out = out?;
    write_manifest(r, opts, "inprocess", Some(&out))?;
    Ok(out)
}

/// Writes the recording's `manifest.json` (nothing when not recording): before the run with
/// `out = None` (`complete: false`), after it with the run's plan and the files found.
pub fn write_manifest(
    r: &Resolved,
    opts: &RunOptions,
    run: &str,
    out: Option<&RunOutput>,
) -> Result<()> {
    let Some(spec) = &opts.record else {
        return Ok(());
    };
    let dir = Path::new(&spec.dir);
    let files = if dir.exists() {
        ddabs_recordings::files(dir)?
            .iter()
            .filter_map(|p| p.file_name().map(|f| f.to_string_lossy().into_owned()))
            .collect()
    } else {
        Vec::new()
    };
    let m = ddabs_recordings::Manifest {
        format: "ddabs-recording".into(),
        version: ddabs_recordings::RECORDING_VERSION,
        run: run.to_string(),
        config: r.text.clone(),
        seed: opts.seed.unwrap_or(r.config.seed),
        record: if spec.samples {
            "samples".into()
        } else {
            "bounds".into()
        },
        protocol: ddabs_common::protocol::PROTOCOL_VERSION,
        software: format!("ddabs {}", env!("CARGO_PKG_VERSION")),
        plan: out
            .map(|o| serde_json::to_value(&o.plan))
            .transpose()?
            .unwrap_or(serde_json::Value::Null),
        files,
        complete: out.is_some(),
    };
    m.write(dir)?;
    Ok(())
}

/// Refuses a run whose recording would not fit on its disk, before anything is sampled.
fn check_disk(r: &Resolved, plan: &Plan, record: Option<&RecordSpec>, skip: bool) -> Result<()> {
    if let (Some(spec), false) = (record, skip) {
        let dir = Path::new(&spec.dir);
        let need = if spec.samples {
            plan.recording_bytes
        } else {
            (r.state_grid.len() * r.input_grid.len()) as u64 * 400
        };
        if let Some(free) = free_bytes(dir.parent().unwrap_or(dir)) {
            if need > free {
                bail!(
                    "the recording needs about {need} bytes ({:.2} GB) but {} has {free} bytes ({:.2} GB) free; \
                     free space, record elsewhere (--out), or use --record bounds or --record none",
                    need as f64 / 1e9,
                    dir.display(),
                    free as f64 / 1e9
                );
            }
        }
    }
    Ok(())
}

/// Runs a configuration with the given executor and returns its outputs (nothing written).
pub fn run_with(r: &Resolved, opts: &RunOptions, exec: &mut dyn Executor) -> Result<RunOutput> {
    let t0 = Instant::now();
    let seed = opts.seed.unwrap_or(r.config.seed);
    let est = estimate(r, seed, exec)?;
    let prep = make_plan(r, seed, &est)?;
    let mut seconds = BTreeMap::new();
    seconds.insert("lipschitz".to_string(), prep.lipschitz_seconds);
    let plan = prep.plan;
    let params = prep.params;
    let skip = !plan.verdict.possible && !opts.force;
    check_disk(r, &plan, opts.record.as_ref(), skip)?;
    let t_s = Instant::now();
    let Bounded {
        plan,
        params,
        status,
        bounds,
        methods,
        theta,
        max_slope,
        raised,
        mut simulations,
        nonfinite_detail,
    } = bound(r, plan, params, skip, opts.threads, exec)?;
    let grid = &r.state_grid;
    let (n, n_x, n_u) = (grid.dim(), grid.len(), params.inputs.len());
    let scale = r.config.growth.radius_scale;
    let abs = crate::progress::phase("abstraction", || {
        build_abstraction(grid, n_u, &status, &bounds)
    });
    seconds.insert("sampling".to_string(), t_s.elapsed().as_secs_f64());
    let t_g = Instant::now();
    let spec = &r.spec;
    let solved = crate::progress::phase("game", || solve_game(r, grid, &abs));
    seconds.insert("synthesis".to_string(), t_g.elapsed().as_secs_f64());
    let level0 = refine::Level {
        grid: grid.clone(),
        status,
        bounds,
        abs,
        solved,
    };
    let mut hopeless: Option<String> = None;
    let (level, levels, winning_level) = match &r.config.refinement {
        None => (level0, None, None),
        Some(rf) => {
            let s0 = refine::summarize(
                r,
                0,
                &level0,
                0,
                (n_x * n_u) as u64,
                if params.pairwise {
                    "solved the pairwise bound (2N samples per pair) on the starting grid"
                } else {
                    "solved the cover bound of every pair on the starting grid"
                },
                simulations,
                t0.elapsed().as_secs_f64(),
            );
            let start = refine::Start {
                params: &params,
                theta: &theta,
                radius_scale: scale,
                cover: plan.cover.as_ref(),
            };
            let t_r = Instant::now();
            hopeless = if params.pairwise && !skip && !opts.force {
                refine::hopeless(r, &start, grid, rf.max_levels)
            } else {
                None
            };
            if let Some(why) = &hopeless {
                tracing::warn!("refinement stops: {why}");
            }
            let (last, mut more, sims) = if skip || hopeless.is_some() {
                (level0, Vec::new(), 0)
            } else {
                refine::finer_levels(r, exec, &start, level0, rf.max_levels)?
            };
            simulations += sims;
            seconds.insert("refinement".to_string(), t_r.elapsed().as_secs_f64());
            let mut all = vec![s0];
            all.append(&mut more);
            let won = refine::won(r, &last)
                .then(|| all.last().map(|l| l.level))
                .flatten();
            (last, Some(all), won)
        }
    };
    let refine::Level {
        grid: final_grid,
        abs,
        bounds,
        solved:
            Solved {
                game,
                met_cells,
                target_set,
                cells,
            },
        ..
    } = level;
    let grid = &final_grid;
    let n_x = grid.len();
    seconds.insert("total".to_string(), t0.elapsed().as_secs_f64());

    let winning_cells = game.winning_cells();
    let winning_outside = (0..n_x)
        .filter(|&c| game.winning[c] && !target_set[c])
        .count();
    let initial_state_winning = spec
        .initial
        .as_ref()
        .map(|x0| grid.cell_of(x0).map(|c| game.winning[c]).unwrap_or(false));
    let mut pair_status: BTreeMap<String, usize> = BTreeMap::new();
    for s in &abs.status {
        *pair_status.entry(s.name().to_string()).or_default() += 1;
    }
    let valid_pairs = abs.valid_pairs();
    let initial_in_target = spec
        .initial
        .as_ref()
        .and_then(|x0| grid.cell_of(x0))
        .is_some_and(|c| target_set[c]);
    let result = match (winning_cells, initial_state_winning) {
        _ if skip => format!(
            "No controller can come out, so nothing was sampled (--force samples anyway): {}.",
            plan.verdict.reason
        ),
        _ if hopeless.is_some() => format!(
            "No controller from outside the target at any refinement level: {}.",
            hopeless.as_deref().unwrap_or_default()
        ),
        (0, _) => "No controller: no cell wins on this abstraction. This is an honest result, not a failure: \
                   the growth bounds that hold under the stated guarantee are too wide for the specification on \
                   this grid."
            .to_string(),
        (w, Some(true)) if initial_in_target && winning_outside == 0 => format!(
            "No controller outside the target: only the {w} target cells win (the specification already holds \
             there), the initial state's among them."
        ),
        (w, Some(true)) if initial_in_target => format!(
            "A controller wins from {w} cells ({winning_outside} outside the target); the initial state lies in the \
             target already."
        ),
        (w, Some(true)) => format!("A controller wins from {w} cells, the initial state's cell among them."),
        (w, Some(false)) => format!(
            "A controller wins from {w} cells, but not from the initial state's cell: no guarantee from there."
        ),
        (w, None) => format!("A controller wins from {w} cells."),
    };
    let summary = Summary {
        plan: plan.clone(),
        spec: spec.kind,
        winning_cells,
        winning_cells_outside_target: winning_outside,
        initial_state_winning,
        valid_pairs,
        pair_status,
        lp_methods: methods,
        max_observed_slope: max_slope,
        lipschitz_raised_by_samples: raised,
        simulations_done: simulations,
        non_finite_pairs: abs
            .status
            .iter()
            .filter(|s| **s == PairStatus::NonFinite)
            .count(),
        non_finite_detail: nonfinite_detail,
        workers: exec.workers(),
        post_cells_median: (0..n_u)
            .map(|u| {
                (0..n)
                    .map(|k| {
                        let mut w: Vec<u32> = (0..n_x)
                            .map(|c| c * n_u + u)
                            .filter(|&p| abs.valid(p))
                            .map(|p| {
                                let (lo, hi) = abs.post(p);
                                hi[k] - lo[k] + 1
                            })
                            .collect();
                        w.sort_unstable();
                        w.get(w.len() / 2).copied()
                    })
                    .collect::<Option<Vec<u32>>>()
                    .unwrap_or_default()
            })
            .collect(),
        transitions: abs.transitions(),
        cells,
        seconds,
        levels,
        winning_level,
        refinement_verdict: hopeless.clone(),
        result,
    };
    Ok(RunOutput {
        plan,
        abstraction: abs,
        bounds,
        game,
        met_cells,
        target_set,
        summary,
        grid: final_grid.clone(),
    })
}

/// Writes a run's outputs into `dir`: `summary.json`, `controller.scs`, `abstraction.bin`.
/// Each file is written to a temporary name and renamed, so a reader never sees half a file.
pub fn write_outputs(r: &Resolved, out: &RunOutput, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    // the configuration as run, so that `ddabs falsify` can rebuild the simulator
    output::write_atomic(&dir.join("config.toml"), r.text.as_bytes())?;
    let summary = serde_json::to_string_pretty(&out.summary)? + "\n";
    output::write_atomic(&dir.join("summary.json"), summary.as_bytes())?;
    let scs = output::controller_scs(&out.grid, &r.input_grid, &out.game, &out.met_cells);
    output::write_atomic(&dir.join("controller.scs"), scs.as_bytes())?;
    let file = output::AbstractionRef {
        state_grid: &out.grid,
        input_grid: &r.input_grid,
        abstraction: &out.abstraction,
        center: &out.bounds.center,
        radius: &out.bounds.radius,
        game: &out.game,
        target: &out.met_cells,
    };
    output::write_abstraction(&dir.join("abstraction.bin"), &file)?;
    Ok(())
}
