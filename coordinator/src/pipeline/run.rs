//! Running the method in-process: sample and bound every pair, build the abstraction, solve the
//! game, write the outputs.

use crate::pipeline::bounds::{bound, Bounded};
use crate::pipeline::estimate::estimate;
use crate::pipeline::executor::{Executor, InProcess, TaskRecorder};
use crate::pipeline::host::Host;
use crate::pipeline::level::synthesize;
use crate::pipeline::model::{system, System};
use crate::pipeline::plan::{plan as make_plan, Plan, Prepared};
use crate::pipeline::refine;
use crate::pipeline::report::{self, RunOutput};
use anyhow::{bail, Context, Result};
use ddabs_common::config::Resolved;
use ddabs_common::protocol::RecordSpec;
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
    /// The output folder, where a run on the bus keeps its journal (`journal.bin`).
    pub journal: Option<PathBuf>,
    /// Continue the run whose journal is in [`RunOptions::journal`] (its coordinator died).
    pub resume: bool,
    /// The output folder the growth bounds are streamed to as they arrive (its
    /// `abstraction.bounds.partial`, which becomes its `abstraction.bin` when the outputs are
    /// written there); `None` holds them in memory.
    pub bounds_in: Option<PathBuf>,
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

/// What to do with an earlier run's recording in the output folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Previous {
    /// Delete its files before this run writes its own.
    Replace,
    /// Move it aside to `DIR/recording.previous-<unix time>`.
    Keep,
    /// Continue it: this run is the same run, resumed.
    Continue,
}

/// The recording spec for an output folder (`DIR/recording`), or `None`.
///
/// An earlier run's recording in that folder is replaced: its files are deleted now, before this
/// run writes its own ([`replace_previous_recording`]); with [`Previous::Keep`] it is moved aside
/// to `DIR/recording.previous-<unix time>` and kept; with [`Previous::Continue`] (`--resume`) it
/// is left as it is and this run adds its files.
pub fn record_spec(
    mode: RecordMode,
    out: &Path,
    zstd: bool,
    previous: Previous,
) -> Result<Option<RecordSpec>> {
    if mode == RecordMode::None {
        return Ok(None);
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let dir = std::fs::canonicalize(out)
        .with_context(|| format!("resolving {}", out.display()))?
        .join("recording");
    if previous == Previous::Continue {
        // only a recording's own files may be there
        previous_recording(&dir)?;
    } else if previous == Previous::Keep && !dir_is_empty(&dir) {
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
            || name == "manifest.json.partial"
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

/// Estimates and plans with the built-in simulator in this process (`ddabs plan`), on a pool of
/// `threads` (default: every core).
pub fn plan_in_process(r: &Resolved, seed: u64, threads: Option<usize>) -> Result<Prepared> {
    let system = system(r)?;
    let exec = InProcess::new(system.simulator()?, threads, None)?;
    plan_with(r, seed, system, exec)
}

/// The plan of `system` with the estimation run through `exec` (e.g. an [`InProcess`] with a
/// simulator on the bus, for a model that is not built in).
pub fn plan_with(r: &Resolved, seed: u64, system: System, mut exec: InProcess) -> Result<Prepared> {
    let est = estimate(r, seed, &system.w_bar, &mut exec)?;
    make_plan(r, seed, &est, system, &Host::this_machine())
}

/// The recorder of an in-process run (`None` unless `opts.record`).
fn recorder(opts: &RunOptions) -> Result<Option<Box<dyn TaskRecorder>>> {
    let Some(spec) = &opts.record else {
        return Ok(None);
    };
    let compression = if spec.zstd {
        ddabs_recordings::Compression::Zstd
    } else {
        ddabs_recordings::Compression::None
    };
    let w = ddabs_recordings::Writer::create(
        Path::new(&spec.dir),
        "inprocess",
        spec.samples,
        compression,
    )?;
    Ok(Some(Box::new(ddabs_worker::record::Recorder(w))))
}

/// Runs a configuration in-process (built-in simulators) and returns its outputs; the model is
/// built once, here, and shared by the executor and the stages.
pub fn run(r: &Resolved, opts: &RunOptions) -> Result<RunOutput> {
    let system = system(r)?;
    let mut exec = InProcess::new(system.simulator()?, opts.threads, recorder(opts)?)?;
    write_manifest(r, opts, "inprocess", None)?;
    let out = run_system(r, opts, system, &mut exec);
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
        digest: match out {
            Some(_) => Some(ddabs_recordings::Digest::of(
                &r.text,
                opts.seed.unwrap_or(r.config.seed),
                dir,
                &files,
            )?),
            None => None,
        },
        files,
        complete: out.is_some(),
        workers: out.map(|o| o.summary.workers.clone()).unwrap_or_default(),
    };
    m.write(dir)?;
    Ok(())
}

/// The bytes the journal of a bus run takes: one encoded growth bound and its pair per pair
/// (the entries' headers add a few bytes per task).
pub fn journal_bytes(r: &Resolved) -> u64 {
    use ddabs_common::growth::{GrowthBound, PairStatus};
    let n = r.n();
    let theta1 = match r.config.growth.bound_form {
        ddabs_common::scenario::BoundForm::Affine => n * n,
        ddabs_common::scenario::BoundForm::Constant => 0,
    };
    let one = ddabs_common::task::PairResult {
        cell: 0,
        input: 0,
        bound: GrowthBound {
            status: PairStatus::Valid,
            center: vec![0.0; n],
            radius: vec![0.0; n],
            theta1: vec![0.0; theta1],
            theta2: vec![0.0; n],
            max_slope: 0.0,
            method: ddabs_common::lp::LpMethod::ClosedForm,
            detail: None,
            m_refuted: None,
        },
    };
    // the encoded bound (less its version prefix) and the pair in the entry's task
    let per_pair = ddabs_common::protocol::encode(&one).len() as u64 - 4 + 8;
    (r.state_grid.len() * r.input_grid.len()) as u64 * (per_pair + 1)
}

/// Refuses a run whose recording (and, on the bus, journal) would not fit on its disk, before
/// anything is sampled.
fn check_disk(r: &Resolved, plan: &Plan, opts: &RunOptions, skip: bool) -> Result<()> {
    if skip {
        return Ok(());
    }
    let mut need = 0u64;
    let mut what = Vec::new();
    let mut at = None;
    if let Some(spec) = &opts.record {
        let dir = Path::new(&spec.dir);
        need += if spec.samples {
            plan.recording_bytes
        } else {
            (r.state_grid.len() * r.input_grid.len()) as u64 * 400
        };
        what.push("the recording");
        at = Some(dir.parent().unwrap_or(dir).to_path_buf());
    }
    if let Some(dir) = &opts.journal {
        need += journal_bytes(r);
        what.push("the journal of the accepted results");
        at.get_or_insert_with(|| dir.clone());
    }
    if let (Some(at), true) = (at, need > 0) {
        if let Some(free) = free_bytes(&at) {
            if need > free {
                bail!(
                    "{} need about {need} bytes ({:.2} GB) but {} has {free} bytes ({:.2} GB) free; free space, \
                     write elsewhere (--out), or use --record bounds or --record none",
                    what.join(" and "),
                    need as f64 / 1e9,
                    at.display(),
                    free as f64 / 1e9
                );
            }
        }
    }
    Ok(())
}

/// Memory the sampling freed goes back to the system before the abstraction and the game are
/// built: mimalloc (the binary's allocator) purges freed memory only some time after, and only
/// when it is called again, which the bus's threads, idle from now on, never do. A forced
/// collection purges what every thread freed (issue 28: the run's peak is the game's). Nothing
/// happens under another allocator.
fn give_back_freed_memory() {
    /// mimalloc's `mi_option_purge_delay` (the same number in the v2 and v3 headers it bundles).
    const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    // SAFETY: mi_collect has no precondition and frees nothing in use; mi_option_set sets an
    // option mimalloc reads atomically
    unsafe {
        libmimalloc_sys::mi_collect(true);
        // from here on the run frees big arrays, few and far between: at once, not later
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            libmimalloc_sys::mi_option_set(PURGE_DELAY, 0);
        }
    }
}

/// Runs a configuration with the given executor and returns its outputs (nothing written): the
/// stages in order — estimate, plan, bounds, synthesis (abstraction and game), refinement (which
/// composes the same stages on finer grids), report. The executor is the only thing that differs
/// between an in-process, a bus and a replayed run.
pub fn run_with(r: &Resolved, opts: &RunOptions, exec: &mut dyn Executor) -> Result<RunOutput> {
    run_system(r, opts, system(r)?, exec)
}

/// [`run_with`] for the run's [`System`], built once by the caller.
pub fn run_system(
    r: &Resolved,
    opts: &RunOptions,
    system: System,
    exec: &mut dyn Executor,
) -> Result<RunOutput> {
    let t0 = Instant::now();
    let seed = opts.seed.unwrap_or(r.config.seed);
    let est = estimate(r, seed, &system.w_bar, exec)?;
    let prep = make_plan(r, seed, &est, system, &Host::this_machine())?;
    let mut seconds = BTreeMap::new();
    seconds.insert("lipschitz".to_string(), prep.lipschitz_seconds);
    let (plan, params, model) = (prep.plan, prep.params, prep.model);
    let skip = !plan.verdict.possible && !opts.force;
    check_disk(r, &plan, opts, skip)?;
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
        simulations,
        nonfinite_detail,
    } = bound(
        r,
        plan,
        params,
        model.as_ref(),
        skip,
        opts.threads,
        opts.bounds_in
            .as_ref()
            .map(|d| d.join(crate::pipeline::bounds::BOUNDS_FILE))
            .as_deref(),
        exec,
    )?;
    let grid = &r.state_grid;
    give_back_freed_memory();
    let (level0, _, t_game) = synthesize(r, grid, params.inputs.len(), status, bounds)?;
    seconds.insert("sampling".to_string(), t_s.elapsed().as_secs_f64() - t_game);
    seconds.insert("synthesis".to_string(), t_game);
    let start = refine::Start {
        params: &params,
        theta: &theta,
        radius_scale: r.config.growth.radius_scale,
        cover: plan.cover.as_ref(),
    };
    let starting = refine::StartingLevel {
        level: level0,
        simulations,
        seconds: t0.elapsed().as_secs_f64(),
    };
    let refined = refine::refine(r, exec, &start, starting, skip, opts.force)?;
    if let Some(t) = refined.seconds {
        seconds.insert("refinement".to_string(), t);
    }
    seconds.insert("total".to_string(), t0.elapsed().as_secs_f64());
    Ok(report::report(
        r,
        plan,
        refined.level,
        report::Facts {
            skipped: skip,
            methods,
            max_slope,
            raised,
            simulations: simulations + refined.simulations,
            nonfinite_detail,
            workers: exec.workers(),
            simulators: exec.simulators(),
            audit: exec.audit(),
            resumed: exec.resumed(),
            network: exec.network(),
            caveats: exec.caveats(),
            seconds,
            levels: refined.levels,
            winning_level: refined.winning_level,
            refinement_verdict: refined.verdict,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_journal_estimate_is_what_a_journaled_task_takes() {
        // a bounds task of 3 pairs journaled, against 3 pairs' estimate
        let text = "seed = 1\n[system]\nsimulator = \"dcdc\"\n[state]\nlb = [0.0, 0.0]\nub = [3.0, 1.0]\neta = [1.0, 1.0]\n\
                    [input]\nlb = [1.0]\nub = [1.0]\neta = [1.0]\n[spec]\nkind = \"safety\"\nsafe = [{ lo = [0.0, 0.0], hi = [3.0, 1.0] }]\n";
        let r = Resolved::parse(text).unwrap();
        let est = journal_bytes(&r);
        let pairs: Vec<(u32, u32)> = (0..3).map(|c| (c, 0)).collect();
        let n = r.n();
        let bound = |c: u32| ddabs_common::task::PairResult {
            cell: c,
            input: 0,
            bound: ddabs_common::growth::GrowthBound {
                status: ddabs_common::growth::PairStatus::Valid,
                center: vec![0.5; n],
                radius: vec![0.5; n],
                theta1: Vec::new(),
                theta2: vec![1.0; n],
                max_slope: 1.0,
                method: ddabs_common::lp::LpMethod::Simplex,
                detail: None,
                m_refuted: None,
            },
        };
        let entry = crate::bus::journal::Entry::Result {
            key: [0; 32],
            revision: 1,
            kind: ddabs_common::protocol::TaskKind::Bounds {
                pairs: pairs.clone(),
            },
            worker: "worker-1-0-ab".into(),
            simulations: 1,
            body: ddabs_common::protocol::ResultBody::Bounds(
                pairs.iter().map(|p| bound(p.0)).collect(),
            ),
        };
        let actual = ddabs_common::protocol::encode(&entry).len() as u64;
        assert_eq!(r.state_grid.len() * r.input_grid.len(), 3);
        // within the entry's own header (key, revision, worker, counts)
        assert!(
            est <= actual && actual <= est + 100,
            "estimate {est}, actual {actual}"
        );
    }
}
