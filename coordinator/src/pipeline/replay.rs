//! Replay: a recording as the sample source. The [`ReplayExecutor`] answers the run's Lipschitz
//! and bounds phases from recorded successors (the points regenerated from their keys), so a
//! replay runs exactly the pipeline of a live run and, with the recorded configuration, gives
//! byte-identical outputs. Only samples of completed tasks are used, each pair once.

use crate::pipeline::executor::Estimation;
use crate::pipeline::executor::{Executor, PairList};
use anyhow::{bail, Context, Result};
use ddabs_common::protocol::revision;
use ddabs_common::task::{PairResult, SamplingParams};
use ddabs_recordings::{FileReport, Manifest, Record, SampleBlock};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Replays a recording folder.
pub struct ReplayExecutor {
    files: Vec<PathBuf>,
    /// What the outputs must say about the recording (files used that no digest vouches for).
    pub caveats: Vec<String>,
    pool: rayon::ThreadPool,
    /// The cover grid the recording was made with (from its manifest), if any.
    recorded_cover: Option<Vec<u32>>,
}

impl ReplayExecutor {
    /// For a recording folder: every MCAP file in it (what a manifest vouches for is the
    /// caller's to check: see [`ReplayExecutor::of_files`]).
    pub fn new(dir: &Path, threads: Option<usize>) -> Result<ReplayExecutor> {
        Self::of_files(dir, ddabs_recordings::files(dir)?, threads)
    }

    /// For the MCAP files `files` of the recording folder `dir` (its manifest gives the cover
    /// grid).
    pub fn of_files(
        dir: &Path,
        files: Vec<PathBuf>,
        threads: Option<usize>,
    ) -> Result<ReplayExecutor> {
        if files.is_empty() {
            bail!("{} holds no MCAP files", dir.display());
        }
        let recorded_cover = Manifest::read(dir).ok().and_then(|m| {
            let c = m.plan.get("cover")?.get("counts")?.as_array()?.clone();
            c.iter()
                .map(|v| v.as_u64().map(|x| x as u32))
                .collect::<Option<Vec<u32>>>()
        });
        Ok(ReplayExecutor {
            files,
            caveats: Vec::new(),
            pool: ddabs_sim_adapters::thread_pool(threads)?,
            recorded_cover,
        })
    }

    /// Calls `f(task_kind, blocks)` for every completed task in every file, with the records that
    /// preceded its completion message in the same file.
    fn completed(&self, mut f: impl FnMut(&str, Vec<Record>) -> Result<()>) -> Result<()> {
        for path in &self.files {
            let (rep, _) = ddabs_recordings::read_completed(path, |t, recs| {
                f(&t.kind, recs).map_err(|e| format!("{e:#}"))
            })?;
            if let Some(e) = rep.error {
                tracing::warn!(file = %path.display(), "read up to a damaged or truncated part: {e}");
            }
        }
        Ok(())
    }
}

impl Executor for ReplayExecutor {
    fn caveats(&self) -> Vec<String> {
        self.caveats.clone()
    }

    fn lipschitz(&mut self, est: &Estimation) -> Result<Vec<Vec<f64>>> {
        let jobs = &est.jobs;
        if jobs.is_empty() {
            // every constant is given (`--set lipschitz=…`, `cover.m`): the recorded batches
            // are not needed, and not read
            return Ok(Vec::new());
        }
        let mut succ: Vec<Vec<Option<Vec<f64>>>> =
            jobs.iter().map(|j| vec![None; j.batches]).collect();
        self.completed(|kind, recs| {
            if kind != "lipschitz" {
                return Ok(());
            }
            for r in recs {
                if let Record::Lipschitz(b) = r {
                    let (u, k) = (b.input as usize, b.batch as usize);
                    let Some(j) = jobs.get(u) else { bail!("the recording has Lipschitz batches of input {u}, the run has {} inputs", jobs.len()) };
                    if b.points_per_pair as usize != j.points_per_group() {
                        bail!(
                            "the recording's slope estimation is of another kind ({} points per pair, this run needs {}): \
                             a change of `growth.guarantee` needs a new run, or give the constants (`lipschitz.value`, `cover.m`)",
                            b.points_per_pair,
                            j.points_per_group()
                        );
                    }
                    if k < j.batches && b.pairs as usize == j.pairs_per_batch && succ[u][k].is_none() {
                        succ[u][k] = Some(b.successors);
                    } else if b.pairs as usize != j.pairs_per_batch {
                        bail!(
                            "the recording's Lipschitz batches have {} pairs, the configuration asks for {}",
                            b.pairs,
                            j.pairs_per_batch
                        );
                    }
                }
            }
            Ok(())
        })?;
        let mut out = Vec::with_capacity(jobs.len());
        for (u, j) in jobs.iter().enumerate() {
            if let Some(k) = succ[u].iter().position(|s| s.is_none()) {
                bail!(
                    "the recording lacks Lipschitz batch {k} of input {u} (it has {} of {}); give `lipschitz.value` \
                     (e.g. --set lipschitz=...) or replay a complete recording",
                    succ[u].iter().filter(|s| s.is_some()).count(),
                    j.batches
                );
            }
            let maxima: Vec<Vec<f64>> = self.pool.install(|| {
                succ[u]
                    .par_iter()
                    .enumerate()
                    .map(|(k, s)| {
                        let (_, _, _, pts) = ddabs_common::lipschitz::lipschitz_points(j, k);
                        ddabs_common::lipschitz::batch_maxima(
                            j,
                            &pts,
                            s.as_ref().expect("checked above"),
                        )
                    })
                    .collect()
            });
            out.push(maxima.concat());
        }
        Ok(out)
    }

    fn bounds(
        &mut self,
        params: &SamplingParams,
        revision: u32,
        pairs: PairList<'_>,
        sink: &mut dyn FnMut(PairResult) -> Result<()>,
    ) -> Result<u64> {
        let n_x = params.grid.len();
        let n_u = params.inputs.len();
        let n = params.n();
        let mut wanted = vec![false; n_x * n_u];
        for (c, u) in pairs.iter() {
            wanted[c as usize * n_u + u as usize] = true;
        }
        let mut done = vec![false; n_x * n_u];
        let mut found_samples = false;
        if let Some(c) = &params.cover {
            match &self.recorded_cover {
                Some(rc) if *rc == c.counts => {}
                Some(rc) => bail!(
                    "the recording's cover grid has {rc:?} points per coordinate, this replay's has {:?}: \
                     a changed cover grid (pad_ratio, max_points, counts or M) needs a new run",
                    c.counts
                ),
                None => bail!(
                    "the recording's manifest does not name a cover grid (not a cover run, or not finished): \
                     its samples cannot be checked against this replay's grid"
                ),
            }
        }
        let grid_stream = ddabs_common::cover::GRID_STREAM;
        let pool = &self.pool;
        self.completed(|kind, recs| {
            if kind != "bounds" {
                return Ok(());
            }
            let mut blocks: Vec<SampleBlock> = Vec::new();
            for r in recs {
                if let Record::Samples(b) = r {
                    // a refinement level's samples only
                    if revision::level_of(b.revision) != revision::level_of(revision) {
                        continue;
                    }
                    found_samples = true;
                    let (c, u) = (b.cell as usize, b.input as usize);
                    if c >= n_x || u >= n_u || b.n as usize != n {
                        bail!(
                            "the recording has samples of cell {c}, input {u} (dimension {}), outside this run's grid \
                             ({n_x} cells, {n_u} inputs, dimension {n}): the grid was changed",
                            b.n
                        );
                    }
                    let p = c * n_u + u;
                    if !wanted[p] || done[p] {
                        continue;
                    }
                    if (b.stream == grid_stream) != params.cover.is_some() {
                        bail!(
                            "the recording holds {} samples, this replay needs {} ones: a change of `growth.guarantee` \
                             needs a new run",
                            if b.stream == grid_stream { "cover-grid" } else { "random" },
                            if params.cover.is_some() { "cover-grid" } else { "random" },
                        );
                    }
                    if (params.cover.is_some() || params.pairwise) && b.count as u64 != params.samples {
                        bail!(
                            "the recording has {} cover-grid or pairwise samples per pair, this replay needs {}",
                            b.count,
                            params.samples
                        );
                    }
                    if (b.count as u64) < params.samples || b.start != 0 {
                        bail!(
                            "this replay needs {} samples per pair, the recording has {} (cell {c}, input {u}): \
                             a change of epsilon, beta, bound form or sample bound that asks for more samples \
                             needs a new run",
                            params.samples,
                            b.count
                        );
                    }
                    // fewer samples: the first N of the recorded ones are exactly those a fresh run
                    // with that N would draw (same keys); the nominal successor comes last
                    let mut b = b;
                    if b.count as u64 > params.samples {
                        let keep = params.samples as usize * n;
                        let nominal = b.successors[b.successors.len() - n..].to_vec();
                        b.successors.truncate(keep);
                        b.successors.extend(nominal);
                        b.count = params.samples as u32;
                    }
                    done[p] = true;
                    blocks.push(b);
                }
            }
            let results: Vec<PairResult> = pool.install(|| {
                blocks
                    .par_iter()
                    .map(|b| {
                        let (xs, ws) = ddabs_method::work::pair_points(params, b.cell, b.input);
                        ddabs_method::work::bound_from_successors(params, b.cell, b.input, &xs, &ws, &b.successors)
                    })
                    .collect()
            });
            for r in results {
                sink(r)?;
            }
            Ok(())
        })?;
        if !found_samples {
            bail!("the recording holds no samples (it was made with --record bounds): replay needs --record samples");
        }
        if let Some(p) = (0..wanted.len()).find(|&p| wanted[p] && !done[p]) {
            let missing = (0..wanted.len()).filter(|&p| wanted[p] && !done[p]).count();
            bail!(
                "the recording lacks the samples of cell {}, input {} ({missing} pairs missing): it is incomplete, \
                 or the grid or inputs were changed",
                p / n_u,
                p % n_u
            );
        }
        Ok(pairs.len() as u64 * (params.samples + 1))
    }

    fn workers(&self) -> BTreeMap<String, u64> {
        BTreeMap::new()
    }
}

/// The recorded configuration with `--set key=value` changes and a `--spec` file applied.
pub fn modified_config(
    manifest: &Manifest,
    sets: &[String],
    spec: Option<&Path>,
) -> Result<String> {
    if sets.is_empty() && spec.is_none() {
        return Ok(manifest.config.clone());
    }
    let mut t: toml::Table =
        toml::from_str(&manifest.config).context("the recorded configuration")?;
    for s in sets {
        let Some((k, v)) = s.split_once('=') else {
            bail!("--set {s:?}: expected KEY=VALUE")
        };
        let path: Vec<&str> = match k.trim() {
            "objective" | "radius" | "bound_form" | "sample_bound" | "epsilon" | "beta" => {
                vec!["growth", k.trim()]
            }
            "lipschitz" => vec!["lipschitz", "value"],
            "seed" => {
                bail!("--set seed: the seed decides the samples; a replay keeps the recorded one")
            }
            other => other.split('.').collect(),
        };
        // a TOML value (number, array, quoted string, boolean), else a bare string
        let v = v.trim();
        let mut value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {v}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(v.to_string()));
        if let (Some(&"value"), toml::Value::Integer(i)) = (path.last(), &value) {
            value = toml::Value::Float(*i as f64); // a Lipschitz constant is a number
        }
        let mut cur = &mut t;
        for part in &path[..path.len() - 1] {
            cur = cur
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .with_context(|| format!("--set {k}: `{part}` is not a table"))?;
        }
        cur.insert(path[path.len() - 1].to_string(), value);
    }
    if let Some(p) = spec {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        let st: toml::Table =
            toml::from_str(&text).with_context(|| format!("in {}", p.display()))?;
        let section = match st.get("spec") {
            Some(toml::Value::Table(s)) => s.clone(),
            _ => st,
        };
        t.insert("spec".into(), toml::Value::Table(section));
    }
    Ok(toml::to_string(&t)?)
}

/// What `ddabs recording info` reports.
#[derive(Clone, Debug, Serialize)]
pub struct Info {
    /// The manifest, if the folder has one.
    pub manifest: Option<serde_json::Value>,
    /// Per file.
    pub files: Vec<FileReport>,
    /// Samples (successors) recorded in completed tasks.
    pub samples: u64,
    /// Completed tasks.
    pub tasks_complete: u64,
    /// Sample blocks whose task never completed (a killed worker's last task).
    pub blocks_incomplete: u64,
    /// Distinct pairs with recorded samples.
    pub pairs_recorded: u64,
    /// Bytes on disk.
    pub bytes: u64,
    /// Raw f64 payload of the successors.
    pub payload_bytes: u64,
    /// Bytes on disk per recorded sample.
    pub bytes_per_sample: f64,
    /// payload / bytes on disk.
    pub compression_ratio: f64,
    /// Whether every pair of the run has samples (a replay needs that).
    pub replayable: bool,
    /// Why not, when not.
    pub reason: Option<String>,
}

/// Where the missing samples are: the workers of the manifest none of whose files (named after
/// the worker, `<id>.mcap` or `<id>-<k>.mcap`) is in the folder.
fn elsewhere(m: &Manifest, files: &[PathBuf]) -> String {
    let here: Vec<String> = files
        .iter()
        .filter_map(|f| f.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .collect();
    let away: Vec<String> = m
        .workers
        .iter()
        .filter(|(id, _)| {
            !here.iter().any(|h| {
                h == *id
                    || h.strip_prefix(id.as_str())
                        .is_some_and(|r| r.starts_with('-'))
            })
        })
        .map(|(id, tasks)| format!("{id} ({tasks} tasks)"))
        .collect();
    if away.is_empty() {
        return String::new();
    }
    format!(
        "; the files of {} are not in this folder: each worker writes its samples in `<its --record-dir, default \
         ddabs-recordings>/{}/` on its own machine; `ddabs recording gather {} FOLDER --connect ENDPOINT` brings \
         them here while the workers run (or copy those .mcap files here)",
        away.join(", "),
        m.run,
        m.run
    )
}

/// Inspects a recording folder or one MCAP file.
pub fn info(path: &Path) -> Result<Info> {
    let (dir, files) = if path.is_dir() {
        (Some(path.to_path_buf()), ddabs_recordings::files(path)?)
    } else {
        (None, vec![path.to_path_buf()])
    };
    let manifest = dir.as_ref().and_then(|d| Manifest::read(d).ok());
    let mut reports = Vec::new();
    let (mut samples, mut tasks, mut incomplete, mut payload) = (0u64, 0u64, 0u64, 0u64);
    let mut pairs = std::collections::HashSet::new();
    for f in &files {
        let (rep, unfinished) = ddabs_recordings::read_completed(f, |_, recs| {
            tasks += 1;
            for r in recs {
                match r {
                    Record::Samples(b) => {
                        samples += b.count as u64 + 1;
                        pairs.insert((b.cell, b.input));
                    }
                    Record::Lipschitz(b) => samples += b.points_per_pair as u64 * b.pairs as u64,
                    _ => {}
                }
            }
            Ok(())
        })
        .with_context(|| format!("reading {}", f.display()))?;
        incomplete += unfinished;
        reports.push(rep);
    }
    let n = manifest
        .as_ref()
        .and_then(|m| m.plan.get("n").and_then(|v| v.as_u64()))
        .unwrap_or(1);
    payload += samples * 8 * n;
    let bytes: u64 = reports.iter().map(|r| r.bytes).sum();
    let expected = manifest.as_ref().and_then(|m| {
        let p = &m.plan;
        Some(p.get("n_x")?.as_u64()? * p.get("n_u")?.as_u64()?)
    });
    // the files and configuration against the digests written when the run ended
    let (digest_error, unlisted) = match (&manifest, &dir) {
        (Some(m), Some(d)) => match m.verify(d) {
            Ok(u) => (None, u),
            Err(e) => (Some(e.to_string()), Vec::new()),
        },
        _ => (None, Vec::new()),
    };
    let (replayable, reason) = match (&manifest, expected) {
        (None, _) => (
            false,
            Some("no manifest.json (inspect a recording folder, not a single file)".to_string()),
        ),
        (Some(m), _) if m.record != "samples" => (
            false,
            Some("recorded with --record bounds: no samples".into()),
        ),
        (Some(m), _) if !m.complete => (
            false,
            Some("the run did not complete (ddabs replay refuses it without --allow-incomplete)".into()),
        ),
        (Some(m), _) if m.digest.is_none() => (
            false,
            Some("the manifest has no digests (ddabs replay refuses it without --allow-no-digest)".into()),
        ),
        (Some(m), _) if digest_error.is_some() => (
            false,
            digest_error
                .clone()
                .map(|e| format!("{e}{}", elsewhere(m, &files))),
        ),
        (Some(_), _) if !unlisted.is_empty() => (
            false,
            Some(format!(
                "files the manifest's digest does not name: {} (ddabs replay refuses them without --allow-unlisted)",
                unlisted.join(", ")
            )),
        ),
        (Some(m), Some(e)) if (pairs.len() as u64) < e => (
            false,
            Some(format!(
                "samples of {} of {e} pairs{}",
                pairs.len(),
                elsewhere(m, &files)
            )),
        ),
        (Some(_), None) => (false, Some("the manifest has no plan".into())),
        _ => (true, None),
    };
    Ok(Info {
        manifest: manifest.map(|m| serde_json::to_value(&m).unwrap_or_default()),
        files: reports,
        samples,
        tasks_complete: tasks,
        blocks_incomplete: incomplete,
        pairs_recorded: pairs.len() as u64,
        bytes,
        payload_bytes: payload,
        bytes_per_sample: if samples > 0 {
            bytes as f64 / samples as f64
        } else {
            0.0
        },
        compression_ratio: if bytes > 0 {
            payload as f64 / bytes as f64
        } else {
            0.0
        },
        replayable,
        reason,
    })
}

impl Info {
    /// For people.
    pub fn render(&self) -> String {
        let mut s = String::new();
        if let Some(m) = &self.manifest {
            s.push_str(&format!(
                "run {} (seed {}, record {}, protocol {}, {}), complete: {}\n",
                m["run"].as_str().unwrap_or("?"),
                m["seed"],
                m["record"].as_str().unwrap_or("?"),
                m["protocol"],
                m["software"].as_str().unwrap_or("?"),
                m["complete"]
            ));
            let p = &m["plan"];
            if !p.is_null() {
                s.push_str(&format!(
                    "config: simulator {}, {} cells x {} inputs, N = {}, epsilon {}, beta {}, gamma {}, L {}\n",
                    p["simulator"], p["n_x"], p["n_u"], p["samples_per_pair"], p["epsilon"], p["beta"], p["gamma"], p["lipschitz"]
                ));
            }
        }
        for f in &self.files {
            s.push_str(&format!(
                "file {} ({} bytes){}\n",
                f.path.display(),
                f.bytes,
                if f.complete {
                    ""
                } else {
                    ", NOT closed properly"
                }
            ));
            for (t, c) in &f.messages {
                s.push_str(&format!("  {t:<18} {c} messages\n"));
            }
            if let Some((a, b)) = f.time_range {
                s.push_str(&format!(
                    "  time range         {:.3} s\n",
                    (b - a) as f64 / 1e9
                ));
            }
            if let Some(e) = &f.error {
                s.push_str(&format!("  damaged: {e}\n"));
            }
        }
        s.push_str(&format!(
            "samples {} in {} completed tasks ({} blocks of unfinished tasks ignored), {} pairs\n",
            self.samples, self.tasks_complete, self.blocks_incomplete, self.pairs_recorded
        ));
        s.push_str(&format!(
            "{} bytes on disk, {:.2} bytes per sample, payload/disk {:.3}\n",
            self.bytes, self.bytes_per_sample, self.compression_ratio
        ));
        match &self.reason {
            None => s.push_str("replayable: yes\n"),
            Some(r) => s.push_str(&format!("replayable: no ({r})\n")),
        }
        s
    }
}
