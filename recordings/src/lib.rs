//! `ddabs-recordings`: MCAP recordings of every sample, read back for replay and inspection.
//!
//! Layout and message formats: `docs/recording.md`. A recording is a folder with a
//! `manifest.json` and one MCAP file per writer (each worker writes its own samples). A task's
//! samples are followed by a `/ddabs/task` message; a reader trusts only samples whose task message
//! it has read, so a file cut short by a killed worker still gives every task it completed, and a
//! task done twice (re-issued) is read once.

#![warn(missing_docs)]

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Format version of recordings (the manifest's `version`).
pub const RECORDING_VERSION: u32 = 1;

/// Topics.
pub mod topics {
    /// Sample blocks (binary, `x-ddabs-samples-v1`).
    pub const SAMPLES: &str = "/ddabs/samples";
    /// Lipschitz-estimation batches (binary, `x-ddabs-lipschitz-v1`).
    pub const LIPSCHITZ: &str = "/ddabs/lipschitz";
    /// Growth bounds (JSON).
    pub const BOUNDS: &str = "/ddabs/bounds";
    /// Task completion (JSON).
    pub const TASK: &str = "/ddabs/task";
}

/// Errors of recordings.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// I/O on a file.
    #[error("{path}: {source}")]
    Io {
        /// the file
        path: PathBuf,
        /// cause
        source: std::io::Error,
    },
    /// MCAP writing or reading.
    #[error("{path}: {message}")]
    Mcap {
        /// the file
        path: PathBuf,
        /// what went wrong (with the offset where known)
        message: String,
    },
    /// Content that does not fit the format.
    #[error("{path}: {message}")]
    Format {
        /// the file
        path: PathBuf,
        /// what is wrong
        message: String,
    },
}

/// One pair's samples: successors of the keyed points `start..start+count` and of the nominal point.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleBlock {
    /// Cell id.
    pub cell: u32,
    /// Input index.
    pub input: u32,
    /// Generator stream.
    pub stream: u32,
    /// Task id.
    pub task: u64,
    /// Parameter revision.
    pub revision: u32,
    /// First sample index.
    pub start: u64,
    /// Number of keyed samples.
    pub count: u32,
    /// State dimension.
    pub n: u16,
    /// Disturbance dimension.
    pub n_w: u16,
    /// Successors (`count * n` values), then the nominal successor (`n` values).
    pub successors: Vec<f64>,
}

const SAMPLE_HEADER: usize = 4 + 4 + 4 + 8 + 4 + 8 + 4 + 2 + 2;

impl SampleBlock {
    /// Encodes the block (little-endian; docs/recording.md).
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(SAMPLE_HEADER + 8 * self.successors.len());
        b.extend_from_slice(&self.cell.to_le_bytes());
        b.extend_from_slice(&self.input.to_le_bytes());
        b.extend_from_slice(&self.stream.to_le_bytes());
        b.extend_from_slice(&self.task.to_le_bytes());
        b.extend_from_slice(&self.revision.to_le_bytes());
        b.extend_from_slice(&self.start.to_le_bytes());
        b.extend_from_slice(&self.count.to_le_bytes());
        b.extend_from_slice(&self.n.to_le_bytes());
        b.extend_from_slice(&self.n_w.to_le_bytes());
        for v in &self.successors {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    /// Decodes a block, checking its length.
    pub fn decode(d: &[u8]) -> Result<SampleBlock, String> {
        if d.len() < SAMPLE_HEADER {
            return Err(format!("sample block of {} bytes", d.len()));
        }
        let u32_at = |o: usize| u32::from_le_bytes(d[o..o + 4].try_into().expect("4 bytes"));
        let u64_at = |o: usize| u64::from_le_bytes(d[o..o + 8].try_into().expect("8 bytes"));
        let u16_at = |o: usize| u16::from_le_bytes(d[o..o + 2].try_into().expect("2 bytes"));
        let count = u32_at(32);
        let n = u16_at(36);
        let bytes = (count as usize + 1)
            .checked_mul(n as usize)
            .and_then(|v| v.checked_mul(8))
            .and_then(|v| v.checked_add(SAMPLE_HEADER));
        if bytes != Some(d.len()) {
            return Err(format!(
                "sample block of {} bytes for {count} samples of dimension {n}",
                d.len()
            ));
        }
        Ok(SampleBlock {
            cell: u32_at(0),
            input: u32_at(4),
            stream: u32_at(8),
            task: u64_at(12),
            revision: u32_at(20),
            start: u64_at(24),
            count,
            n,
            n_w: u16_at(38),
            successors: f64s(&d[SAMPLE_HEADER..]),
        })
    }
}

fn f64s(d: &[u8]) -> Vec<f64> {
    d.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect()
}

/// One Lipschitz batch: successors of its `points_per_pair * pairs` regenerated points
/// (Algorithm 2: 2 per pair; the covering guarantee's coordinate slopes: a base point and one
/// neighbour per sample-space coordinate, `D + 1`).
#[derive(Clone, Debug, PartialEq)]
pub struct LipschitzBlock {
    /// Input index.
    pub input: u32,
    /// Batch index.
    pub batch: u32,
    /// Task id.
    pub task: u64,
    /// Pairs in the batch.
    pub pairs: u32,
    /// State dimension.
    pub n: u16,
    /// Points per pair (2 for Algorithm 2, `D + 1` for coordinate slopes); stored in the
    /// header's former reserved field, where 0 (older files) means 2.
    pub points_per_pair: u16,
    /// Successors, `points_per_pair * pairs * n` values (pair i's points from
    /// `points_per_pair * i`).
    pub successors: Vec<f64>,
}

const LIP_HEADER: usize = 4 + 4 + 8 + 4 + 2 + 2;

impl LipschitzBlock {
    /// Encodes the block.
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(LIP_HEADER + 8 * self.successors.len());
        b.extend_from_slice(&self.input.to_le_bytes());
        b.extend_from_slice(&self.batch.to_le_bytes());
        b.extend_from_slice(&self.task.to_le_bytes());
        b.extend_from_slice(&self.pairs.to_le_bytes());
        b.extend_from_slice(&self.n.to_le_bytes());
        b.extend_from_slice(&self.points_per_pair.to_le_bytes());
        for v in &self.successors {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    /// Decodes a block, checking its length.
    pub fn decode(d: &[u8]) -> Result<LipschitzBlock, String> {
        if d.len() < LIP_HEADER {
            return Err(format!("Lipschitz block of {} bytes", d.len()));
        }
        let u32_at = |o: usize| u32::from_le_bytes(d[o..o + 4].try_into().expect("4 bytes"));
        let pairs = u32_at(16);
        let n = u16::from_le_bytes([d[20], d[21]]);
        let points_per_pair = match u16::from_le_bytes([d[22], d[23]]) {
            0 => 2,
            p => p,
        };
        // lengths from the file: a product that passes usize is a wrong length, not a panic
        let bytes = (points_per_pair as usize)
            .checked_mul(pairs as usize)
            .and_then(|v| v.checked_mul(n as usize))
            .and_then(|v| v.checked_mul(8))
            .and_then(|v| v.checked_add(LIP_HEADER));
        if bytes != Some(d.len()) {
            return Err(format!(
                "Lipschitz block of {} bytes for {pairs} pairs of dimension {n}",
                d.len()
            ));
        }
        Ok(LipschitzBlock {
            input: u32_at(0),
            batch: u32_at(4),
            task: u64::from_le_bytes(d[8..16].try_into().expect("8 bytes")),
            pairs,
            n,
            points_per_pair,
            successors: f64s(&d[LIP_HEADER..]),
        })
    }
}

/// The `/ddabs/task` message: a task whose samples precede it in the same file is complete.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskRecord {
    /// Task id.
    pub task: u64,
    /// Parameter revision.
    pub revision: u32,
    /// Writer (worker) id.
    pub worker: String,
    /// `"bounds"` or `"lipschitz"`.
    pub kind: String,
    /// Pairs (bounds tasks).
    pub pairs: Vec<(u32, u32)>,
    /// Input and batches `from..to` (Lipschitz tasks).
    pub batches: Option<(u32, u32, u32)>,
    /// Simulations the task ran.
    pub simulations: u64,
}

/// The `/ddabs/bounds` message: one pair's growth bound.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoundRecord {
    /// Task id.
    pub task: u64,
    /// Parameter revision.
    pub revision: u32,
    /// Cell id.
    pub cell: u32,
    /// Input index.
    pub input: u32,
    /// Status name.
    pub status: String,
    /// Nominal successor.
    pub center: Vec<f64>,
    /// Post radius.
    pub radius: Vec<f64>,
    /// θ₂.
    pub theta2: Vec<f64>,
    /// θ₁ row-major (empty in the constant form).
    pub theta1: Vec<f64>,
    /// Largest slope against the nominal successor.
    pub max_slope: f64,
}

fn json_schema(title: &str, props: &[(&str, &str)]) -> Vec<u8> {
    let p: serde_json::Map<String, serde_json::Value> = props
        .iter()
        .map(|(k, t)| {
            let v = match *t {
                "array" => serde_json::json!({ "type": "array" }),
                "object" => serde_json::json!({ "type": "object" }),
                t => serde_json::json!({ "type": t }),
            };
            (k.to_string(), v)
        })
        .collect();
    serde_json::to_vec(&serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": p,
    }))
    .expect("static schema")
}

/// Which chunk compression a writer uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Compression {
    /// zstd chunks.
    Zstd,
    /// Uncompressed chunks (random doubles barely compress).
    None,
}

/// Writes one MCAP file of a recording.
pub struct Writer {
    path: PathBuf,
    inner: mcap::Writer<BufWriter<std::fs::File>>,
    samples: u16,
    lipschitz: u16,
    bounds: u16,
    task: u16,
    seq: u32,
    with_samples: bool,
    scratch: Vec<u8>,
}

fn mcap_err(path: &Path, e: impl std::fmt::Display) -> RecordingError {
    RecordingError::Mcap {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

impl Writer {
    /// Creates `dir/<name>.mcap` (and `dir`). `with_samples = false` records only bounds and tasks.
    pub fn create(
        dir: &Path,
        name: &str,
        with_samples: bool,
        compression: Compression,
    ) -> Result<Writer, RecordingError> {
        std::fs::create_dir_all(dir).map_err(|source| RecordingError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        // never overwrite: a file of that name (an earlier writer) keeps its data
        let mut k = 0;
        let (path, file) = loop {
            let path = if k == 0 {
                dir.join(format!("{name}.mcap"))
            } else {
                dir.join(format!("{name}-{k}.mcap"))
            };
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(f) => break (path, f),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && k < 10_000 => k += 1,
                Err(source) => return Err(RecordingError::Io { path, source }),
            }
        };
        let opts = mcap::WriteOptions::new()
            .compression(match compression {
                Compression::Zstd => Some(mcap::Compression::Zstd),
                Compression::None => None,
            })
            .compression_level(1)
            .chunk_size(Some(4 << 20))
            .profile("ddabs")
            .library(format!("ddabs {}", env!("CARGO_PKG_VERSION")));
        let mut inner = opts
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| mcap_err(&path, e))?;
        let e = |e| mcap_err(&path, e);
        let layout = b"ddabs sample block v1, little-endian: u32 cell, u32 input, u32 stream, u64 task, u32 revision, \
u64 start, u32 count, u16 n, u16 n_w, f64[count*n] successors of the keyed points start..start+count, f64[n] nominal \
successor (docs/recording.md)";
        let s_samples = inner
            .add_schema("ddabs.SampleBlock", "x-ddabs-layout", layout)
            .map_err(e)?;
        let lip_layout = b"ddabs Lipschitz block v1, little-endian: u32 input, u32 batch, u64 task, u32 pairs, u16 n, \
u16 points_per_pair (0 = 2), f64[points_per_pair*pairs*n] successors (docs/recording.md)";
        let s_lip = inner
            .add_schema("ddabs.LipschitzBlock", "x-ddabs-layout", lip_layout)
            .map_err(e)?;
        let s_bounds = inner
            .add_schema(
                "ddabs.GrowthBound",
                "jsonschema",
                &json_schema(
                    "ddabs growth bound",
                    &[
                        ("task", "integer"),
                        ("revision", "integer"),
                        ("cell", "integer"),
                        ("input", "integer"),
                        ("status", "string"),
                        ("center", "array"),
                        ("radius", "array"),
                        ("theta2", "array"),
                        ("theta1", "array"),
                        ("max_slope", "number"),
                    ],
                ),
            )
            .map_err(e)?;
        let s_task = inner
            .add_schema(
                "ddabs.Task",
                "jsonschema",
                &json_schema(
                    "ddabs task",
                    &[
                        ("task", "integer"),
                        ("revision", "integer"),
                        ("worker", "string"),
                        ("kind", "string"),
                        ("pairs", "array"),
                        ("simulations", "integer"),
                    ],
                ),
            )
            .map_err(e)?;
        let none = BTreeMap::new();
        let samples = inner
            .add_channel(s_samples, topics::SAMPLES, "x-ddabs-samples-v1", &none)
            .map_err(e)?;
        let lipschitz = inner
            .add_channel(s_lip, topics::LIPSCHITZ, "x-ddabs-lipschitz-v1", &none)
            .map_err(e)?;
        let bounds = inner
            .add_channel(s_bounds, topics::BOUNDS, "json", &none)
            .map_err(e)?;
        let task = inner
            .add_channel(s_task, topics::TASK, "json", &none)
            .map_err(e)?;
        Ok(Writer {
            path,
            inner,
            samples,
            lipschitz,
            bounds,
            task,
            seq: 0,
            with_samples,
            scratch: Vec::new(),
        })
    }

    fn put(&mut self, channel: u16, data: &[u8]) -> Result<(), RecordingError> {
        self.seq = self.seq.wrapping_add(1);
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: t,
            publish_time: t,
        };
        self.inner
            .write_to_known_channel(&header, data)
            .map_err(|e| mcap_err(&self.path, e))
    }

    /// Writes a pair's samples (skipped when recording bounds only).
    pub fn sample_block(&mut self, b: &SampleBlock) -> Result<(), RecordingError> {
        if self.with_samples {
            self.put(self.samples, &b.encode())?;
        }
        Ok(())
    }

    /// Writes a pair's samples from a borrowed slice of successors (no intermediate copy);
    /// `header` is a [`SampleBlock`] whose `successors` are ignored.
    pub fn sample_block_from(
        &mut self,
        header: &SampleBlock,
        successors: &[f64],
    ) -> Result<(), RecordingError> {
        if !self.with_samples {
            return Ok(());
        }
        let mut buf = std::mem::take(&mut self.scratch);
        buf.clear();
        buf.reserve(SAMPLE_HEADER + 8 * successors.len());
        let h = SampleBlock {
            successors: Vec::new(),
            ..header.clone()
        };
        let enc = h.encode();
        buf.extend_from_slice(&enc[..SAMPLE_HEADER]);
        for v in successors {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        let r = self.put(self.samples, &buf);
        self.scratch = buf;
        r
    }

    /// Writes a Lipschitz batch (skipped when recording bounds only).
    pub fn lipschitz_block(&mut self, b: &LipschitzBlock) -> Result<(), RecordingError> {
        if self.with_samples {
            self.put(self.lipschitz, &b.encode())?;
        }
        Ok(())
    }

    /// Writes a growth bound.
    pub fn bound(&mut self, b: &BoundRecord) -> Result<(), RecordingError> {
        let j = serde_json::to_vec(b).expect("bounds serialise");
        self.put(self.bounds, &j)
    }

    /// Marks a task complete and pushes everything written so far to the operating system, so
    /// that a killed process leaves it readable.
    pub fn task_done(&mut self, t: &TaskRecord) -> Result<(), RecordingError> {
        let j = serde_json::to_vec(t).expect("tasks serialise");
        self.put(self.task, &j)?;
        self.inner.flush().map_err(|e| mcap_err(&self.path, e))
    }

    /// Finishes the file (summary and footer).
    pub fn finish(mut self) -> Result<PathBuf, RecordingError> {
        self.inner.finish().map_err(|e| mcap_err(&self.path, e))?;
        let mut w = self.inner.into_inner();
        w.flush().map_err(|source| RecordingError::Io {
            path: self.path.clone(),
            source,
        })?;
        Ok(self.path)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// `manifest.json` of a recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `"ddabs-recording"`.
    pub format: String,
    /// [`RECORDING_VERSION`].
    pub version: u32,
    /// Run id.
    pub run: String,
    /// The configuration as written.
    pub config: String,
    /// The run seed actually used.
    pub seed: u64,
    /// `samples` or `bounds`.
    pub record: String,
    /// Protocol version.
    pub protocol: u32,
    /// Software version.
    pub software: String,
    /// The resolved plan (JSON, as `ddabs plan --json`).
    pub plan: serde_json::Value,
    /// MCAP files of the recording (names in the folder), as known when the run ended.
    pub files: Vec<String>,
    /// Whether the run completed.
    pub complete: bool,
    /// Digests of the configuration and of each file, written when the run ends (absent in
    /// recordings made before they existed, and while a run is under way).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub digest: Option<Digest>,
    /// The workers that did the run's tasks, with their task counts (a bus run): each records
    /// its samples in `<its --record-dir>/<run id>/` on its own machine, so `recording info` can
    /// name the ones whose files are not in the folder.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub workers: BTreeMap<String, u64>,
}

/// SHA-256 digests of a recording: they catch accidents and edits (a changed seed or
/// configuration in `manifest.json`, a damaged or replaced file), not a forger who rewrites the
/// digests too — they are not keyed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Digest {
    /// `"sha256"`.
    pub algorithm: String,
    /// Of the configuration and the seed ([`config_digest`]).
    pub config: String,
    /// Per MCAP file of the folder when the run ended: the digest of its bytes.
    pub files: BTreeMap<String, String>,
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The digest of a run's configuration text and seed: SHA-256 of the UTF-8 text, a NUL byte and
/// the seed in decimal.
pub fn config_digest(config: &str, seed: u64) -> String {
    use sha2::{Digest as _, Sha256};
    let mut h = Sha256::new();
    h.update(config.as_bytes());
    h.update([0u8]);
    h.update(seed.to_string().as_bytes());
    hex(&h.finalize())
}

/// The SHA-256 of a file's bytes, read in 1 MiB pieces.
pub fn file_digest(path: &Path) -> Result<String, RecordingError> {
    use sha2::{Digest as _, Sha256};
    use std::io::Read;
    let io = |source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let k = f.read(&mut buf).map_err(io)?;
        if k == 0 {
            break;
        }
        h.update(&buf[..k]);
    }
    Ok(hex(&h.finalize()))
}

impl Digest {
    /// The digests of the configuration and of `files` (names in `dir`).
    pub fn of(
        config: &str,
        seed: u64,
        dir: &Path,
        files: &[String],
    ) -> Result<Digest, RecordingError> {
        let mut out = BTreeMap::new();
        for f in files {
            out.insert(f.clone(), file_digest(&dir.join(f))?);
        }
        Ok(Digest {
            algorithm: "sha256".into(),
            config: config_digest(config, seed),
            files: out,
        })
    }
}

impl Manifest {
    /// Checks the recording in `dir` against the manifest's digests: the configuration and seed,
    /// and every file the digest names (present, same bytes). Returns the MCAP files of `dir` the
    /// digest does not name (a remote worker's file gathered after the run, say), which the
    /// caller may use but cannot check. Without a digest (an older recording, or a run that did
    /// not end) nothing is checked and every file is returned.
    pub fn verify(&self, dir: &Path) -> Result<Vec<String>, RecordingError> {
        let present: Vec<String> = files(dir)?
            .iter()
            .filter_map(|p| p.file_name().map(|f| f.to_string_lossy().into_owned()))
            .collect();
        let Some(d) = &self.digest else {
            return Ok(present);
        };
        let bad = |message: String| RecordingError::Format {
            path: dir.join("manifest.json"),
            message,
        };
        if d.algorithm != "sha256" {
            return Err(bad(format!("unknown digest algorithm {:?}", d.algorithm)));
        }
        if config_digest(&self.config, self.seed) != d.config {
            return Err(bad(
                "the configuration or the seed in manifest.json does not match the digest written when the run \
                 ended (edited?): this recording's samples may not be the points that configuration draws"
                    .into(),
            ));
        }
        for (name, want) in &d.files {
            let path = dir.join(name);
            if !path.exists() {
                return Err(bad(format!("{name} is missing (the digest names it)")));
            }
            if &file_digest(&path)? != want {
                return Err(bad(format!(
                    "{name} does not match its digest: it was changed or damaged after the run ended"
                )));
            }
        }
        Ok(present
            .into_iter()
            .filter(|f| !d.files.contains_key(f))
            .collect())
    }

    /// Reads `dir/manifest.json`.
    pub fn read(dir: &Path) -> Result<Manifest, RecordingError> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|source| RecordingError::Io {
            path: path.clone(),
            source,
        })?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| RecordingError::Format {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if m.format != "ddabs-recording" || m.version != RECORDING_VERSION {
            return Err(RecordingError::Format {
                path,
                message: format!("format {:?} version {}, this ddabs reads ddabs-recording version {RECORDING_VERSION}", m.format, m.version),
            });
        }
        Ok(m)
    }

    /// Writes `dir/manifest.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<(), RecordingError> {
        std::fs::create_dir_all(dir).map_err(|source| RecordingError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let path = dir.join("manifest.json");
        let tmp = dir.join("manifest.json.partial");
        let text = serde_json::to_string_pretty(self).expect("manifest serialises") + "\n";
        std::fs::write(&tmp, text).map_err(|source| RecordingError::Io {
            path: tmp.clone(),
            source,
        })?;
        std::fs::rename(&tmp, &path).map_err(|source| RecordingError::Io { path, source })
    }
}

/// A message read from a recording file.
#[derive(Clone, Debug)]
pub enum Record {
    /// Samples of a pair.
    Samples(SampleBlock),
    /// A Lipschitz batch.
    Lipschitz(LipschitzBlock),
    /// A growth bound.
    Bound(BoundRecord),
    /// A task completion.
    Task(TaskRecord),
}

/// What reading a file found, besides its records.
#[derive(Clone, Debug, Default, Serialize)]
pub struct FileReport {
    /// The file.
    pub path: PathBuf,
    /// Bytes on disk.
    pub bytes: u64,
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// Whether the file ended properly (footer and end magic).
    pub complete: bool,
    /// The error that ended reading early, if any (a damaged or truncated file).
    pub error: Option<String>,
    /// Earliest and latest log time (ns since the epoch).
    pub time_range: Option<(u64, u64)>,
}

/// Reads every record of an MCAP file in order, calling `f`; a damaged or truncated file is read
/// up to the damage and the report says where it stopped.
pub fn read_file(path: &Path, mut f: impl FnMut(Record)) -> Result<FileReport, RecordingError> {
    let buf = std::fs::read(path).map_err(|source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut rep = FileReport {
        path: path.to_path_buf(),
        bytes: buf.len() as u64,
        ..Default::default()
    };
    let stream = mcap::MessageStream::new_with_options(
        &buf,
        mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs,
    )
    .map_err(|e| mcap_err(path, e))?;
    rep.complete = buf.len() >= 8 && buf.ends_with(mcap::MAGIC);
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                let at = match first_damage(&buf) {
                    Some((off, why)) => format!("at byte {off}: {why}"),
                    None => "offset unknown".to_string(),
                };
                rep.error = Some(format!(
                    "{e}; {at} (after {} messages)",
                    rep.messages.values().sum::<u64>()
                ));
                rep.complete = false;
                break;
            }
        };
        let topic = m.channel.topic.clone();
        *rep.messages.entry(topic.clone()).or_default() += 1;
        rep.time_range = Some(match rep.time_range {
            None => (m.log_time, m.log_time),
            Some((a, b)) => (a.min(m.log_time), b.max(m.log_time)),
        });
        let bad = |msg: String| RecordingError::Format {
            path: path.to_path_buf(),
            message: format!("message {} on {topic}: {msg}", m.sequence),
        };
        let rec = match topic.as_str() {
            topics::SAMPLES => Record::Samples(SampleBlock::decode(&m.data).map_err(bad)?),
            topics::LIPSCHITZ => Record::Lipschitz(LipschitzBlock::decode(&m.data).map_err(bad)?),
            topics::BOUNDS => {
                Record::Bound(serde_json::from_slice(&m.data).map_err(|e| bad(e.to_string()))?)
            }
            topics::TASK => {
                Record::Task(serde_json::from_slice(&m.data).map_err(|e| bad(e.to_string()))?)
            }
            _ => continue,
        };
        f(rec);
    }
    Ok(rep)
}

/// Reads a file and calls `f(task, records)` for every completed task with the sample and
/// Lipschitz blocks that preceded its task message in the file; blocks of unfinished tasks are
/// dropped (their number is returned with the report).
pub fn read_completed(
    path: &Path,
    mut f: impl FnMut(&TaskRecord, Vec<Record>) -> Result<(), String>,
) -> Result<(FileReport, u64), RecordingError> {
    let mut pending: std::collections::HashMap<u64, Vec<Record>> = std::collections::HashMap::new();
    let mut err: Option<String> = None;
    let rep = read_file(path, |rec| {
        if err.is_some() {
            return;
        }
        match rec {
            Record::Samples(ref b) => pending.entry(b.task).or_default().push(rec),
            Record::Lipschitz(ref b) => pending.entry(b.task).or_default().push(rec),
            Record::Task(t) => {
                let recs = pending.remove(&t.task).unwrap_or_default();
                if let Err(e) = f(&t, recs) {
                    err = Some(e);
                }
            }
            _ => {}
        }
    })?;
    if let Some(message) = err {
        return Err(RecordingError::Format {
            path: path.to_path_buf(),
            message,
        });
    }
    let unfinished = pending.values().map(|v| v.len() as u64).sum();
    Ok((rep, unfinished))
}

/// Where a file's structure first breaks: walks the top-level MCAP records (opcode, u64 length,
/// content) from the start and checks every chunk's CRC; returns the byte offset of the first
/// record that is cut short or whose chunk does not match its checksum, with what is wrong.
pub fn first_damage(buf: &[u8]) -> Option<(u64, String)> {
    if buf.len() < 8 || &buf[..8] != mcap::MAGIC {
        return Some((0, "no MCAP magic at the start".into()));
    }
    let mut pos = 8usize;
    while pos < buf.len() {
        if buf.len() == pos + 8 && &buf[pos..] == mcap::MAGIC {
            return None; // the end magic
        }
        if pos + 9 > buf.len() {
            return Some((pos as u64, "a record header is cut short".into()));
        }
        let op = buf[pos];
        let len = u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().expect("8 bytes")) as usize;
        let Some(end) = (pos + 9).checked_add(len).filter(|e| *e <= buf.len()) else {
            return Some((pos as u64, format!("a record of {len} bytes is cut short")));
        };
        if op == 0x06 {
            if let Some(why) = chunk_damage(&buf[pos + 9..end]) {
                return Some((pos as u64, why));
            }
        }
        pos = end;
    }
    Some((pos as u64, "the file ends without its end magic".into()))
}

fn chunk_damage(c: &[u8]) -> Option<String> {
    // message_start_time u64, message_end_time u64, uncompressed_size u64, uncompressed_crc u32,
    // compression (u32 length + bytes), records (u64 length + bytes)
    // every length comes from the file: checked, never trusted to add up (a file cut while its
    // chunk was written holds any bytes there)
    let rd = |o: usize, n: usize| c.get(o..o.checked_add(n)?);
    let header = || -> Option<(usize, u32, &str, &[u8])> {
        let size = u64::from_le_bytes(rd(16, 8)?.try_into().ok()?) as usize;
        let crc = u32::from_le_bytes(rd(24, 4)?.try_into().ok()?);
        let clen = u32::from_le_bytes(rd(28, 4)?.try_into().ok()?) as usize;
        let comp = std::str::from_utf8(rd(32, clen)?).ok()?;
        let o = 32 + clen;
        let rlen = usize::try_from(u64::from_le_bytes(rd(o, 8)?.try_into().ok()?)).ok()?;
        Some((size, crc, comp, rd(o + 8, rlen)?))
    };
    let Some((size, crc, comp, data)) = header() else {
        return Some("a chunk's header does not fit its record (the file is damaged)".into());
    };
    let plain: std::borrow::Cow<[u8]> = match comp {
        "" => data.into(),
        "zstd" => match zstd::decode_all(data) {
            Ok(v) => v.into(),
            Err(e) => return Some(format!("a zstd chunk does not decompress: {e}")),
        },
        _ => return None,
    };
    if plain.len() != size {
        return Some(format!(
            "a chunk holds {} bytes, its header says {size}",
            plain.len()
        ));
    }
    if crc != 0 && crc32fast::hash(&plain) != crc {
        return Some("a chunk does not match its CRC (the file is damaged)".into());
    }
    None
}

/// The MCAP files of a recording folder, sorted by name.
pub fn files(dir: &Path) -> Result<Vec<PathBuf>, RecordingError> {
    let rd = std::fs::read_dir(dir).map_err(|source| RecordingError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A chunk whose inner lengths are garbage (a file cut while the chunk was written) is
    /// damage found, not a panic: every length that would pass the chunk's record, up to
    /// u64::MAX, and a good chunk is no damage.
    #[test]
    fn a_chunk_with_garbage_lengths_is_damage_not_a_panic() {
        let chunk = |rlen: u64, records: &[u8]| {
            let mut c = Vec::new();
            c.extend(0u64.to_le_bytes()); // message_start_time
            c.extend(0u64.to_le_bytes()); // message_end_time
            c.extend((records.len() as u64).to_le_bytes()); // uncompressed_size
            c.extend(0u32.to_le_bytes()); // uncompressed_crc (0: not checked)
            c.extend(0u32.to_le_bytes()); // compression "" (none)
            c.extend(rlen.to_le_bytes());
            c.extend(records);
            let mut file = mcap::MAGIC.to_vec();
            file.push(0x06);
            file.extend((c.len() as u64).to_le_bytes());
            file.extend(c);
            file.extend(mcap::MAGIC);
            file
        };
        assert_eq!(first_damage(&chunk(3, &[1, 2, 3])), None);
        for rlen in [4, 1 << 40, u64::MAX - 7, u64::MAX] {
            let (at, why) = first_damage(&chunk(rlen, &[1, 2, 3])).expect("damage");
            assert_eq!(at, 8, "{rlen}");
            assert!(why.contains("does not fit its record"), "{rlen}: {why}");
        }
    }

    #[test]
    fn blocks_round_trip_and_reject_bad_lengths() {
        let b = SampleBlock {
            cell: 7,
            input: 1,
            stream: 1,
            task: 3,
            revision: 1,
            start: 0,
            count: 2,
            n: 2,
            n_w: 0,
            successors: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        };
        let e = b.encode();
        assert_eq!(SampleBlock::decode(&e).unwrap(), b);
        assert!(SampleBlock::decode(&e[..e.len() - 1]).is_err());
        assert!(SampleBlock::decode(&e[..10]).is_err());
        let l = LipschitzBlock {
            input: 0,
            batch: 4,
            task: 1,
            pairs: 1,
            points_per_pair: 2,
            n: 2,
            successors: vec![1.0, 2.0, 3.0, 4.0],
        };
        assert_eq!(LipschitzBlock::decode(&l.encode()).unwrap(), l);
        // lengths whose product passes usize are a wrong length, not a panic
        let mut e = l.encode();
        e[16..20].copy_from_slice(&u32::MAX.to_le_bytes()); // pairs
        e[20..22].copy_from_slice(&u16::MAX.to_le_bytes()); // n
        e[22..24].copy_from_slice(&u16::MAX.to_le_bytes()); // points per pair
        assert!(LipschitzBlock::decode(&e).is_err());
    }

    /// Three tasks of one sample block each, written with `compression`.
    fn three_tasks(dir: &Path, name: &str, compression: Compression) -> PathBuf {
        let mut w = Writer::create(dir, name, true, compression).unwrap();
        for t in 0..3u64 {
            let b = SampleBlock {
                cell: t as u32,
                input: 0,
                stream: 1,
                task: t,
                revision: 1,
                start: 0,
                count: 5000,
                n: 2,
                n_w: 0,
                successors: (0..10_002u64)
                    .map(|i| ddabs_common::rng::unit(ddabs_common::rng::mix(i + 10_000 * t)))
                    .collect(),
            };
            w.sample_block(&b).unwrap();
            w.task_done(&TaskRecord {
                task: t,
                revision: 1,
                worker: "w1".into(),
                kind: "bounds".into(),
                pairs: vec![(t as u32, 0)],
                batches: None,
                simulations: 5001,
            })
            .unwrap();
        }
        w.finish().unwrap()
    }

    #[test]
    fn a_flipped_bit_in_an_uncompressed_chunk_is_found_by_its_crc() {
        let dir = std::env::temp_dir().join(format!("ddabs-rec-crc-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let bytes = std::fs::read(three_tasks(&dir, "w1", Compression::None)).unwrap();
        assert!(first_damage(&bytes).is_none());
        let mut flipped = bytes.clone();
        flipped[bytes.len() / 3] ^= 0x04;
        let (off, why) = first_damage(&flipped).expect("damage found");
        assert!(
            off < bytes.len() as u64 / 3 && why.contains("CRC"),
            "{off} {why}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn written_files_read_back_and_truncation_is_reported() {
        let dir = std::env::temp_dir().join(format!("ddabs-rec-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = three_tasks(&dir, "w1", Compression::Zstd);
        let mut n = 0;
        let rep = read_file(&path, |r| {
            if let Record::Samples(_) = r {
                n += 1
            }
        })
        .unwrap();
        assert_eq!(n, 3);
        assert!(rep.complete && rep.error.is_none());
        // cut the file in the middle of the second task
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let mut tasks = 0;
        let rep = read_file(&cut, |r| {
            if let Record::Task(_) = r {
                tasks += 1
            }
        })
        .unwrap();
        assert!(!rep.complete);
        assert!((1..3).contains(&tasks), "{tasks} tasks");
        assert!(
            rep.error.as_deref().unwrap_or("").contains("at byte"),
            "{:?}",
            rep.error
        );
        assert!(first_damage(&bytes).is_none());
        // a flipped bit inside a chunk is found at that chunk's offset: by the chunk's CRC, or, in
        // a zstd chunk, already by the decompressor (where the bit lands depends on the layout)
        let mut flipped = bytes.clone();
        flipped[bytes.len() / 3] ^= 0x04;
        let (off, why) = first_damage(&flipped).expect("damage found");
        assert!(
            off < bytes.len() as u64 / 3
                && (why.contains("CRC") || why.contains("does not decompress")),
            "{off} {why}"
        );
    }
}
