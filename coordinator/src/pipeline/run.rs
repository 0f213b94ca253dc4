//! Running the method in-process: sample and bound every pair, build the abstraction, solve the
//! game, write the outputs.

use crate::pipeline::estimate::estimate;
use crate::pipeline::executor::{Executor, InProcess};
use crate::pipeline::output;
use crate::pipeline::plan::{model_for, plan as make_plan, LipschitzSource, Plan};
use crate::pipeline::refine;
use anyhow::{bail, Context, Result};
use ddabs_common::abstraction::Abstraction;
use ddabs_common::config::{GrowthBoundKind, Resolved, SpecKind};
use ddabs_common::games::GameResult;
use ddabs_common::growth::{PairStatus, RadiusMode};
use ddabs_common::lp::LpMethod;
use ddabs_common::protocol::RecordSpec;
use ddabs_common::synthesis::{build_abstraction, solve_game, Bounds, Solved};
use ddabs_common::task::{PairResult, SamplingParams};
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

/// A raise of an estimated L by at most this share of L is floating-point rounding of the same
/// maximum (the estimate and the sampled slope are computed in different orders): it is still made,
/// and `summary.json` has the exact figures, but no warning is given.
pub const ROUNDING_RAISE: f64 = 1e-6;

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
    let lspec = prep.lipschitz_spec;
    let model = r.config.system.simulator.clone();
    let skip = !plan.verdict.possible && !opts.force;
    if let (Some(spec), false) = (&opts.record, skip) {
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
    let grid = &r.state_grid;
    let (n, n_x, n_u) = (grid.dim(), grid.len(), params.inputs.len());
    tracing::info!(
        n_x,
        n_u,
        samples = params.samples,
        "sampling and bounding every pair"
    );

    // sampling and LPs; memory stays bounded by the abstraction
    let t_s = Instant::now();
    let mut bounds = Bounds {
        center: vec![0.0; n_x * n_u * n],
        radius: vec![0.0; n_x * n_u * n],
    };
    let mut max_slope = vec![0.0f64; n_u];
    let mut status = vec![PairStatus::Valid; n_x * n_u];
    let mut method = vec![LpMethod::ClosedForm; n_x * n_u];
    let mut nonfinite_detail: Option<String> = None;
    let pairs: Vec<(u32, u32)> = (0..n_x as u32)
        .flat_map(|c| (0..n_u as u32).map(move |u| (c, u)))
        .collect();
    let given = plan.lipschitz_source == LipschitzSource::Given;
    let cover_mode = params.cover.is_some();
    // the pairwise bound's theta per pair, reused by finer refinement levels
    let mut theta: Vec<(PairStatus, Vec<f64>, Vec<f64>)> = if params.pairwise {
        vec![(PairStatus::LpFailed, Vec::new(), Vec::new()); n_x * n_u]
    } else {
        Vec::new()
    };
    let mut simulations = plan.lipschitz_simulations;
    if skip {
        // every post provably leaves the domain (out of domain), or none can lie inside the
        // target (not sampled): no sample needed
        tracing::warn!(
            "{}; nothing is sampled (--force samples anyway)",
            plan.verdict.reason
        );
        for u in 0..n_u {
            let lam = plan.diagnostics[u].min_post_radius;
            let st = if plan.diagnostics[u].every_post_leaves {
                PairStatus::OutOfDomain
            } else {
                PairStatus::NotSampled
            };
            for c in 0..n_x {
                let p = c * n_u + u;
                status[p] = st;
                bounds.center[p * n..(p + 1) * n]
                    .iter_mut()
                    .for_each(|v| *v = f64::NAN);
                bounds.radius[p * n..(p + 1) * n]
                    .iter_mut()
                    .for_each(|v| *v = lam);
            }
        }
    }
    let baseline = plan.growth_bound.sample_free();
    if baseline && !skip {
        // model, exact and Lipschitz posts need the model (or one nominal successor), no samples
        let (m, _, _) = model_for(r)?;
        let m = m.context("this growth bound needs a built-in model")?;
        let kind = plan.growth_bound;
        let radius0 = grid.radius();
        let w_bar = params.w_bar.clone();
        let results: Vec<(Vec<f64>, Vec<f64>)> = {
            use rayon::prelude::*;
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(opts.threads.unwrap_or(0))
                .build()
                .context("building the thread pool")?;
            pool.install(|| {
                (0..n_x * n_u)
                    .into_par_iter()
                    .map(|p| {
                        let (c, u) = (p / n_u, p % n_u);
                        let x = grid.center_vec(c);
                        let inp = &params.inputs[u];
                        baseline_post(
                            kind,
                            &m,
                            &x,
                            &radius0,
                            inp,
                            &w_bar,
                            &grid.eta,
                            plan.lipschitz[u],
                        )
                    })
                    .collect()
            })
        };
        for (p, (c, rad)) in results.into_iter().enumerate() {
            status[p] = if c.iter().chain(&rad).all(|v| v.is_finite()) {
                PairStatus::Valid
            } else {
                PairStatus::NonFinite
            };
            bounds.center[p * n..(p + 1) * n].copy_from_slice(&c);
            bounds.radius[p * n..(p + 1) * n].copy_from_slice(&rad);
        }
        if kind != ddabs_common::config::GrowthBoundKind::Exact {
            simulations += (n_x * n_u) as u64;
        }
    }
    if !skip && !baseline {
        simulations += exec.bounds(&params, &lspec, &model, ddabs_common::protocol::revision::SAMPLING, &pairs, &mut |res: PairResult| {
        let p = res.cell as usize * n_u + res.input as usize;
        let b = &res.bound;
        let u = res.input as usize;
        if b.center.len() != n || b.radius.len() != n {
            bail!("a growth bound for cell {}, input {u} has dimension {}, not {n}", res.cell, b.center.len());
        }
        if b.status == PairStatus::NonFinite && nonfinite_detail.is_none() {
            nonfinite_detail = Some(format!("first at cell {}, input {u}", res.cell));
        }
        max_slope[u] = max_slope[u].max(b.max_slope);
        if let Some(m) = &b.m_refuted {
            bail!(
                "{}",
                m_refuted_message(grid, &params, res.cell, u, m, plan.cover.as_ref())
            );
        }
        if cover_mode {
            // L plays no part in the covering guarantee
        } else if given && b.max_slope > plan.lipschitz[u] * (1.0 + 1e-9) {
            bail!(
                "cell {} (centre {:?}), input {} ({:?}): observed slope {} exceeds the Lipschitz constant {} \
                 given in the configuration; the guarantee would not hold. Give a larger `lipschitz.value`, or \
                 leave it out to estimate it.",
                res.cell,
                grid.center_vec(res.cell as usize),
                u,
                params.inputs[u],
                b.max_slope,
                plan.lipschitz[u],
            );
        }
        method[p] = b.method;
        status[p] = b.status;
        bounds.center[p * n..(p + 1) * n].copy_from_slice(&b.center);
        bounds.radius[p * n..(p + 1) * n].copy_from_slice(&b.radius);
        if params.pairwise {
            theta[p] = (b.status, b.theta1.clone(), b.theta2.clone());
        }
        Ok(())
    })?;
    }
    // An estimated L is never left below a slope the data showed: raise it, and with it gamma.
    let mut plan = plan;
    let mut params = params;
    let mut raised = vec![false; n_u];
    for u in 0..n_u {
        // only the scenario and pairwise bounds carry a bias that depends on L
        let biased = matches!(
            plan.growth_bound,
            GrowthBoundKind::Scenario | GrowthBoundKind::Pairwise
        );
        if biased && !given && !cover_mode && max_slope[u] > plan.lipschitz[u] {
            raised[u] = true;
            let g = &r.config.growth;
            let old_gamma = plan.gamma[u];
            let bias = crate::pipeline::plan::bias_for(
                g,
                params.pairwise,
                max_slope[u],
                &grid.radius(),
                &params.w_bar,
            );
            let rel =
                (max_slope[u] - plan.lipschitz[u]) / plan.lipschitz[u].abs().max(f64::MIN_POSITIVE);
            if rel > ROUNDING_RAISE {
                plan.warnings.push(format!(
                    "input {u}: a sampled slope {} exceeded the estimated L {} by {:.3e} ({:.2e} of L); L was raised \
                     to it and gamma from {} to {}",
                    max_slope[u],
                    plan.lipschitz[u],
                    max_slope[u] - plan.lipschitz[u],
                    rel,
                    old_gamma,
                    bias.gamma
                ));
            } else {
                // the same maximum, rounded differently: raised (the summary has the exact figures),
                // but nothing a user needs to act on
                tracing::debug!(
                    input = u,
                    "L raised by rounding only: {} -> {}",
                    plan.lipschitz[u],
                    max_slope[u]
                );
            }
            plan.lipschitz[u] = max_slope[u];
            plan.gamma[u] = bias.gamma;
            plan.gamma_closed_form[u] = bias.gamma_closed_form;
            params.growth[u].lipschitz = max_slope[u];
            params.growth[u].gamma = bias.gamma;
            let shift = (bias.gamma - old_gamma)
                * if g.radius == RadiusMode::Paper {
                    2.0
                } else {
                    1.0
                };
            let mut redo = Vec::new();
            for c in 0..n_x {
                let p = c * n_u + u;
                if method[p] == LpMethod::ClosedForm {
                    // lambda = max_i e_i + gamma: only gamma moves
                    for v in &mut bounds.radius[p * n..(p + 1) * n] {
                        *v += shift;
                    }
                    if params.pairwise {
                        for v in &mut theta[p].2 {
                            *v += bias.gamma - old_gamma;
                        }
                    }
                } else {
                    redo.push((c as u32, u as u32));
                }
            }
            if !redo.is_empty() {
                simulations += exec.bounds(
                    &params,
                    &lspec,
                    &model,
                    ddabs_common::protocol::revision::after_raise(u as u32),
                    &redo,
                    &mut |res: PairResult| {
                        let p = res.cell as usize * n_u + res.input as usize;
                        method[p] = res.bound.method;
                        status[p] = res.bound.status;
                        bounds.radius[p * n..(p + 1) * n].copy_from_slice(&res.bound.radius);
                        if params.pairwise {
                            let b = &res.bound;
                            theta[p] = (b.status, b.theta1.clone(), b.theta2.clone());
                        }
                        Ok(())
                    },
                )?;
            }
        }
    }
    plan.confidence = plan.confidence_text();
    let scale = r.config.growth.radius_scale;
    if scale != 1.0 {
        for v in &mut bounds.radius {
            *v *= scale;
        }
        let w = format!(
            "growth.radius_scale = {scale}: every post radius was scaled; {}",
            if scale < 1.0 {
                "THE GUARANTEE DOES NOT HOLD (a test hook for ddabs falsify)"
            } else {
                "posts are wider than the method's"
            }
        );
        if scale < 1.0 {
            plan.confidence = format!("NOT VALID: {w}. {}", plan.confidence);
        }
        plan.warnings.push(w);
    }
    let mut methods: BTreeMap<String, usize> = BTreeMap::new();
    for m in &method {
        let name = match m {
            LpMethod::ClosedForm => "closed-form",
            LpMethod::Simplex => "simplex",
            LpMethod::Clarabel => "clarabel",
        };
        *methods.entry(name.to_string()).or_default() += 1;
    }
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
                lspec: &lspec,
                model: &model,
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

/// The post of a sample-free baseline for the cell centred at `x` with radius `r` under input
/// `u`: `(centre, radius)`.
/// - `model`: SCOTS v0.2's: the radius starts at `r + eta·1e-10`, goes through the model's growth
///   bound, and the post is `x' ± (r' + eta·1e-10)` about the nominal successor `x'`;
/// - `exact`: the interval hull of the linear model's reachable set;
/// - `lipschitz`: `x' ± L·max(r, w̄)`.
#[allow(clippy::too_many_arguments)]
pub fn baseline_post(
    kind: ddabs_common::config::GrowthBoundKind,
    m: &ddabs_sim_adapters::Model,
    x: &[f64],
    r: &[f64],
    u: &[f64],
    w_bar: &[f64],
    eta: &[f64],
    l: f64,
) -> (Vec<f64>, Vec<f64>) {
    use ddabs_common::config::GrowthBoundKind as K;
    let n = x.len();
    if kind == K::Exact {
        let lin = m.linear.as_ref().expect("checked by the plan");
        return lin.exact_hull(x, r, u, w_bar);
    }
    let mut xs = vec![0.0; n];
    m.sim.step(x, u, &vec![0.0; w_bar.len()], &mut xs);
    let rad = match kind {
        K::Model => {
            let z: Vec<f64> = eta.iter().map(|e| e * 1e-10).collect();
            let r0: Vec<f64> = r.iter().zip(&z).map(|(a, b)| a + b).collect();
            m.model_based
                .growth_bound(&r0, u, w_bar)
                .iter()
                .zip(&z)
                .map(|(a, b)| a + b)
                .collect()
        }
        _ => {
            let spread = r.iter().chain(w_bar).cloned().fold(0.0, f64::max);
            vec![l * spread; n]
        }
    };
    (xs, rad)
}

/// The error of a run whose matrix M the neighbour check refuted, with everything a user needs
/// to act on it.
pub fn m_refuted_message(
    grid: &ddabs_common::grid::Grid,
    params: &SamplingParams,
    cell: u32,
    input: usize,
    m: &ddabs_common::growth::MRefutation,
    cover: Option<&crate::pipeline::plan::CoverPlan>,
) -> String {
    let n = grid.dim();
    let j = m.j as usize;
    let wrt = if j < n {
        format!("x_{j}")
    } else {
        format!("w_{}", j - n)
    };
    format!(
        "cell {cell} (centre {:?}, eta {:?}), input {input} ({:?}): neighbouring grid samples {:?} and {:?} show a \
         slope {} of successor coordinate x_{} with respect to {wrt} above M = {}; the covering guarantee would not \
         hold. {}",
        grid.center_vec(cell as usize),
        grid.eta,
        params.inputs[input],
        m.points[0],
        m.points[1],
        m.slope,
        m.k,
        m.m,
        if cover.is_some_and(|c| c.m_source == LipschitzSource::Given) {
            "M was given in the configuration: give a larger `cover.m`"
        } else {
            "M was estimated: estimate it with more batches or a smaller `cover.delta`, or give `cover.m`"
        },
    )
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
