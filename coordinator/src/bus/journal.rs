//! The coordinator's journal (`DIR/journal.bin`): every result the run accepted, on disk before
//! the worker hears `Accepted`, so that `--resume` can continue a run whose coordinator died —
//! whichever machines the workers and their recording files are on (docs/recording.md,
//! "Journal").
//!
//! The file is the 8 bytes `DDABSJNL`, a little-endian `u32` format version, then entries, each a
//! little-endian `u32` length, the CRC-32 (IEEE) of the entry's bytes, and the
//! entry (the protocol's encoding of [`Entry`], version prefix included). The first entry is the
//! [`Header`]. A reader stops at the first entry that is cut short or does not match its checksum
//! (a coordinator killed while writing): what precedes it stands.

use anyhow::{bail, Context, Result};
use ddabs_common::protocol::{self, ResultBody, RunParams, TaskKind, TaskResult, Validate};
use serde::{Deserialize, Serialize};
use sha2::{Digest as _, Sha256};
use std::collections::HashMap;
use std::io::{Read as _, Seek as _, Write as _};
use std::path::{Path, PathBuf};

/// The journal's file name in the output folder.
pub const JOURNAL_FILE: &str = "journal.bin";
const MAGIC: &[u8; 8] = b"DDABSJNL";
const FORMAT: u32 = 3;
/// The largest entry a reader accepts (a bounds task of 4096 pairs of dimension 7 is about 4 MB).
const MAX_ENTRY: usize = protocol::MAX_MESSAGE;

/// A task's identity across coordinators: SHA-256 over its parameter revision's setup
/// ([`setup_digest`]) and the task.
pub type TaskKey = [u8; 32];

/// What the journal's run was: compared with a resuming run's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// The run id (a resumed run keeps it).
    pub run: String,
    /// The configuration's text.
    pub config: String,
    /// The seed.
    pub seed: u64,
    /// What the run records: `samples`, `bounds` or `none`.
    pub record: String,
    /// The software that wrote it (`ddabs X.Y.Z`): results are compared byte for byte, so a
    /// resume continues only with the same version.
    pub software: String,
    /// The audit draw's key (from the operating system's random source; never sent to a
    /// worker): a resumed run continues the same draw. Not compared by [`differences`].
    pub audit_secret: [u8; 32],
}

/// One journal entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Entry {
    /// The run (first entry).
    Header(Header),
    /// A result the run accepted.
    Result {
        /// The task.
        key: TaskKey,
        /// Its parameter revision.
        revision: u32,
        /// The task itself (to match it against a recording).
        kind: TaskKind,
        /// The worker whose result it is.
        worker: String,
        /// Simulations it ran.
        simulations: u64,
        /// The result.
        body: ResultBody,
    },
    /// A result taken back (the audit set its worker aside): its task is done again.
    Undo {
        /// The task.
        key: TaskKey,
    },
    /// The run finished.
    Finished,
}

impl Validate for Entry {
    fn validate(&self) -> Result<(), String> {
        match self {
            Entry::Result {
                worker, body, kind, ..
            } => {
                if matches!(body, ResultBody::Failed { .. }) {
                    return Err("a failure is never journaled".into());
                }
                if let (TaskKind::Bounds { pairs }, ResultBody::Bounds(rs)) = (kind, body) {
                    if rs.len() != pairs.len()
                        || rs
                            .iter()
                            .zip(pairs)
                            .any(|(r, &(c, u))| r.cell != c || r.input != u)
                    {
                        return Err("a bounds result that does not fit its task".into());
                    }
                }
                TaskResult {
                    task: 0,
                    lease: [0; 16],
                    revision: 0,
                    worker: worker.clone(),
                    simulations: 0,
                    sims: Vec::new(),
                    body: body.clone(),
                }
                .validate()
            }
            Entry::Header(h) if h.config.len() > 16 << 20 => Err("an implausible header".into()),
            _ => Ok(()),
        }
    }
}

/// The digest of a parameter revision's setup: everything a task's result depends on besides
/// the task (model, sampling parameters, estimation spec, τ, options), not the run id or what
/// workers record.
pub fn setup_digest(p: &RunParams) -> [u8; 32] {
    let neutral = RunParams {
        run: String::new(),
        record: None,
        ..p.clone()
    };
    Sha256::digest(protocol::encode(&neutral)).into()
}

/// The key of `kind` under the setup `setup`.
pub fn task_key(setup: &[u8; 32], kind: &TaskKind) -> TaskKey {
    let mut h = Sha256::new();
    h.update(setup);
    h.update(protocol::encode(kind));
    h.finalize().into()
}

/// A journaled result, as resume uses it.
#[derive(Clone, Debug)]
pub struct Journaled {
    /// Parameter revision.
    pub revision: u32,
    /// The task.
    pub kind: TaskKind,
    /// The worker whose result it is.
    pub worker: String,
    /// Simulations it ran.
    pub simulations: u64,
    /// The result.
    pub body: ResultBody,
}

/// What an existing journal holds.
#[derive(Debug)]
pub struct Contents {
    /// Its run.
    pub header: Header,
    /// Results by task (undone ones removed).
    pub results: HashMap<TaskKey, Journaled>,
    /// Whether the run finished.
    pub finished: bool,
    /// Bytes of a torn last entry that were dropped (a coordinator killed while writing).
    pub torn: u64,
    /// Where the good entries end.
    end: u64,
}

/// An open journal, appending.
pub struct Journal {
    file: std::fs::File,
    path: PathBuf,
}

/// An entry to write, borrowing what it holds: encoded, it is byte for byte the [`Entry`] it
/// stands for (the same variants in the same order), without copying a result to journal it.
#[derive(Clone, Copy, Debug, Serialize)]
pub enum EntryRef<'a> {
    /// [`Entry::Header`].
    Header(&'a Header),
    /// [`Entry::Result`].
    Result {
        /// The task.
        key: &'a TaskKey,
        /// Its parameter revision.
        revision: u32,
        /// The task itself.
        kind: &'a TaskKind,
        /// The worker whose result it is.
        worker: &'a str,
        /// Simulations it ran.
        simulations: u64,
        /// The result.
        body: &'a ResultBody,
    },
    /// [`Entry::Undo`].
    Undo {
        /// The task.
        key: &'a TaskKey,
    },
    /// [`Entry::Finished`].
    Finished,
}

impl<'a> From<&'a Entry> for EntryRef<'a> {
    fn from(e: &'a Entry) -> Self {
        match e {
            Entry::Header(h) => EntryRef::Header(h),
            Entry::Result {
                key,
                revision,
                kind,
                worker,
                simulations,
                body,
            } => EntryRef::Result {
                key,
                revision: *revision,
                kind,
                worker,
                simulations: *simulations,
                body,
            },
            Entry::Undo { key } => EntryRef::Undo { key },
            Entry::Finished => EntryRef::Finished,
        }
    }
}

/// Bytes before each entry: its length and its CRC-32, little-endian `u32`s.
const FRAME_HEAD: usize = 8;

/// An entry framed: `[u32 length][u32 CRC-32 of the entry][the entry]`, in one buffer.
fn frame(e: EntryRef<'_>) -> Vec<u8> {
    frame_with(e, None)
}

/// [`frame`]; for a result, `body` may give its body already encoded (the tail of the worker's
/// message, [`TaskResult::body_offset`]), which is then copied instead of encoded again.
fn frame_with(e: EntryRef<'_>, body: Option<&[u8]>) -> Vec<u8> {
    let mut out = vec![0u8; FRAME_HEAD];
    match (e, body) {
        (
            EntryRef::Result {
                key,
                revision,
                kind,
                worker,
                simulations,
                body: _,
            },
            Some(encoded),
        ) => {
            // the entry's encoding up to its last field, the body: the variant's index, then
            // the fields in order (bincode's fixed-width layout)
            let pairs = match kind {
                TaskKind::Bounds { pairs } => pairs.len(),
                TaskKind::Lipschitz { .. } => 0,
            };
            out.reserve(64 + worker.len() + 8 * pairs + encoded.len());
            protocol::encode_into(&(1u32, key, revision, kind, worker, simulations), &mut out);
            out.extend_from_slice(encoded);
        }
        (e, _) => protocol::encode_into(&e, &mut out),
    }
    let len = (out.len() - FRAME_HEAD) as u32;
    let crc = crc32fast::hash(&out[FRAME_HEAD..]);
    out[..4].copy_from_slice(&len.to_le_bytes());
    out[4..8].copy_from_slice(&crc.to_le_bytes());
    out
}

impl Journal {
    /// The journal's path in output folder `dir`.
    pub fn path_in(dir: &Path) -> PathBuf {
        dir.join(JOURNAL_FILE)
    }

    /// Starts a new journal in `dir` (replacing an earlier one) for the run `header` describes.
    pub fn create(dir: &Path, header: Header) -> Result<Journal> {
        let path = Self::path_in(dir);
        let tmp = dir.join(format!(".{JOURNAL_FILE}.tmp"));
        let mut f = std::fs::File::create(&tmp)
            .with_context(|| format!("creating the journal {}", tmp.display()))?;
        f.write_all(MAGIC)?;
        f.write_all(&FORMAT.to_le_bytes())?;
        f.write_all(&frame(EntryRef::Header(&header)))?;
        f.sync_all()
            .with_context(|| format!("writing the journal {}", tmp.display()))?;
        std::fs::rename(&tmp, &path)
            .with_context(|| format!("creating the journal {}", path.display()))?;
        sync_dir(dir);
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("opening the journal {}", path.display()))?;
        Ok(Journal { file, path })
    }

    /// Reads the journal in `dir`.
    pub fn read(dir: &Path) -> Result<Contents> {
        let path = Self::path_in(dir);
        let mut f = std::fs::File::open(&path).with_context(|| {
            format!(
                "reading the journal {} (a run on the bus writes it; --resume needs it)",
                path.display()
            )
        })?;
        let len = f.metadata()?.len();
        let mut head = [0u8; 12];
        if f.read_exact(&mut head).is_err() || &head[..8] != MAGIC {
            bail!("{} is not a ddabs journal", path.display());
        }
        let format = u32::from_le_bytes([head[8], head[9], head[10], head[11]]);
        if format != FORMAT {
            bail!(
                "{} is a journal of format {format}; this ddabs reads format {FORMAT}",
                path.display()
            );
        }
        let mut pos = 12u64;
        let mut header = None;
        let mut results = HashMap::new();
        let mut finished = false;
        loop {
            let mut fh = [0u8; FRAME_HEAD];
            if pos == len || f.read_exact(&mut fh).is_err() {
                break;
            }
            let n = u32::from_le_bytes([fh[0], fh[1], fh[2], fh[3]]) as usize;
            // the size comes from the file: checked against the limit and what is left first
            if n > MAX_ENTRY || pos + (FRAME_HEAD + n) as u64 > len {
                break;
            }
            let mut bytes = vec![0u8; n];
            let crc = u32::from_le_bytes([fh[4], fh[5], fh[6], fh[7]]);
            if f.read_exact(&mut bytes).is_err() || crc32fast::hash(&bytes) != crc {
                break;
            }
            let e: Entry = protocol::decode(&bytes, "coordinator", "journal")
                .map_err(|e| anyhow::anyhow!("{}: entry at byte {pos}: {e}", path.display()))?;
            pos += (FRAME_HEAD + n) as u64;
            match e {
                Entry::Header(h) if header.is_none() => header = Some(h),
                Entry::Header(_) => bail!("{}: a second header at byte {pos}", path.display()),
                _ if header.is_none() => bail!("{}: no header", path.display()),
                Entry::Result {
                    key,
                    revision,
                    kind,
                    worker,
                    simulations,
                    body,
                } => {
                    results.insert(
                        key,
                        Journaled {
                            revision,
                            kind,
                            worker,
                            simulations,
                            body,
                        },
                    );
                }
                Entry::Undo { key } => {
                    results.remove(&key);
                }
                Entry::Finished => finished = true,
            }
        }
        let Some(header) = header else {
            bail!("{}: no header (the journal is cut short)", path.display());
        };
        Ok(Contents {
            header,
            results,
            finished,
            torn: len - pos,
            end: pos,
        })
    }

    /// Continues the journal in `dir` whose contents `c` are, after its last good entry (a torn
    /// last entry is cut off).
    pub fn resume(dir: &Path, c: &Contents) -> Result<Journal> {
        let path = Self::path_in(dir);
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .with_context(|| format!("opening the journal {}", path.display()))?;
        file.set_len(c.end)
            .with_context(|| format!("cutting the torn end of {}", path.display()))?;
        file.seek(std::io::SeekFrom::End(0))?;
        Ok(Journal { file, path })
    }

    /// Appends `e` and waits until it is on disk.
    pub fn append<'a>(&mut self, e: impl Into<EntryRef<'a>>) -> Result<()> {
        self.write(e.into())?;
        self.file
            .sync_data()
            .with_context(|| format!("writing the journal {}", self.path.display()))
    }

    /// Appends `e` without waiting for the disk: [`Journal::syncer`] makes it durable (several
    /// writers then share one `fdatasync`).
    pub fn write(&mut self, e: EntryRef<'_>) -> Result<()> {
        self.write_with(e, None)
    }

    /// [`Journal::write`]; a result's body may come already encoded: `body` is then the tail of
    /// the worker's message from [`TaskResult::body_offset`], the encoding of `e`'s body.
    pub fn write_with(&mut self, e: EntryRef<'_>, body: Option<&[u8]>) -> Result<()> {
        self.file
            .write_all(&frame_with(e, body))
            .with_context(|| format!("writing the journal {}", self.path.display()))
    }

    /// A handle whose `sync_data` makes everything written so far durable, usable outside the
    /// lock that guards the journal.
    pub fn syncer(&self) -> Result<std::fs::File> {
        self.file
            .try_clone()
            .with_context(|| format!("opening the journal {}", self.path.display()))
    }

    /// The journal's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// What differs between a journal's run and a resuming one, in words (empty: the same run).
pub fn differences(journal: &Header, now: &Header) -> Vec<String> {
    let mut d = Vec::new();
    if journal.seed != now.seed {
        d.push(format!(
            "the seed ({} in the journal, {} now)",
            journal.seed, now.seed
        ));
    }
    if journal.config != now.config {
        let parse = |t: &str| t.parse::<toml::Table>().unwrap_or_default();
        let (a, b) = (parse(&journal.config), parse(&now.config));
        let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
        keys.sort();
        keys.dedup();
        let tables: Vec<String> = keys
            .into_iter()
            .filter(|k| a.get(*k) != b.get(*k))
            .map(|k| match a.get(k).or(b.get(k)) {
                Some(toml::Value::Table(_)) => format!("[{k}]"),
                _ => k.clone(),
            })
            .collect();
        if !tables.is_empty() {
            d.push(format!("the configuration ({})", tables.join(", ")));
        }
    }
    if journal.record != now.record {
        d.push(format!(
            "what is recorded (--record {} in the journal, {} now)",
            journal.record, now.record
        ));
    }
    if journal.software != now.software {
        d.push(format!(
            "the software ({} wrote the journal, this is {})",
            journal.software, now.software
        ));
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use ddabs_common::growth::{GrowthBound, PairStatus};
    use ddabs_common::task::PairResult;

    fn header() -> Header {
        Header {
            run: "run-1".into(),
            config: "seed = 1\n[grid]\neta = [1]\n".into(),
            seed: 1,
            record: "samples".into(),
            software: "ddabs 0".into(),
            audit_secret: [7; 32],
        }
    }

    fn result(k: u8, cell: u32) -> Entry {
        Entry::Result {
            key: [k; 32],
            revision: 1,
            kind: TaskKind::Bounds {
                pairs: vec![(cell, 0)],
            },
            worker: "w1".into(),
            simulations: 7,
            body: ResultBody::Bounds(vec![PairResult {
                cell,
                input: 0,
                bound: GrowthBound {
                    status: PairStatus::Valid,
                    center: vec![0.5],
                    radius: vec![0.25],
                    theta2: vec![1.0],
                    theta1: Vec::new(),
                    max_slope: 1.0,
                    method: ddabs_common::lp::LpMethod::ClosedForm,
                    detail: None,
                    m_refuted: None,
                },
            }]),
        }
    }

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("ddabs-journal-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_borrowed_entry_encodes_as_the_entry_it_stands_for() {
        for e in [
            Entry::Header(header()),
            result(4, 9),
            Entry::Undo { key: [3; 32] },
            Entry::Finished,
        ] {
            let framed = {
                let bytes = protocol::encode(&e);
                let mut out = (bytes.len() as u32).to_le_bytes().to_vec();
                out.extend(crc32fast::hash(&bytes).to_le_bytes());
                out.extend(bytes);
                out
            };
            assert_eq!(frame((&e).into()), framed);
            if let Entry::Result {
                worker,
                simulations,
                body,
                revision,
                ..
            } = &e
            {
                // the body copied from the worker's message frames to the same bytes
                let res = TaskResult {
                    task: 17,
                    lease: [9; 16],
                    revision: *revision,
                    worker: worker.clone(),
                    simulations: *simulations,
                    sims: vec!["sim-a".into(), "in-process:w".into()],
                    body: body.clone(),
                };
                let msg = protocol::encode(&res);
                let tail = &msg[res.body_offset()..];
                assert_eq!(tail, &protocol::encode(body)[4..]);
                assert_eq!(frame_with((&e).into(), Some(tail)), framed);
            }
        }
    }

    #[test]
    fn entries_read_back_undone_ones_are_gone_and_a_torn_end_is_cut() {
        let d = scratch("torn");
        let mut j = Journal::create(&d, header()).unwrap();
        j.append(&result(1, 3)).unwrap();
        j.append(&result(2, 4)).unwrap();
        j.append(&Entry::Undo { key: [1; 32] }).unwrap();
        j.append(&result(3, 5)).unwrap();
        drop(j);
        // a coordinator killed while writing the last entry: half of it reached the disk
        let p = Journal::path_in(&d);
        let full = std::fs::metadata(&p).unwrap().len();
        let last = frame((&result(3, 5)).into()).len() as u64;
        let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
        f.set_len(full - last / 2).unwrap();
        drop(f);
        let c = Journal::read(&d).unwrap();
        assert_eq!(c.header, header());
        assert_eq!(c.results.len(), 1, "key 1 undone, key 3 torn");
        assert!(c.results.contains_key(&[2; 32]));
        assert_eq!(c.torn, last - last / 2);
        assert!(!c.finished);
        // continuing cuts the torn end off and appends after the good entries
        let mut j = Journal::resume(&d, &c).unwrap();
        j.append(&result(3, 5)).unwrap();
        j.append(&Entry::Finished).unwrap();
        let c = Journal::read(&d).unwrap();
        assert_eq!(c.results.len(), 2);
        assert_eq!(c.torn, 0);
        assert!(c.finished);
        let Journaled {
            simulations, kind, ..
        } = &c.results[&[3; 32]];
        assert_eq!(*simulations, 7);
        assert_eq!(
            *kind,
            TaskKind::Bounds {
                pairs: vec![(5, 0)]
            }
        );
    }

    #[test]
    fn a_flipped_bit_ends_the_good_entries_and_a_foreign_file_is_refused() {
        let d = scratch("flip");
        let mut j = Journal::create(&d, header()).unwrap();
        j.append(&result(1, 3)).unwrap();
        j.append(&result(2, 4)).unwrap();
        drop(j);
        let p = Journal::path_in(&d);
        let mut b = std::fs::read(&p).unwrap();
        let at = b.len() - 20;
        b[at] ^= 1;
        std::fs::write(&p, &b).unwrap();
        let c = Journal::read(&d).unwrap();
        assert_eq!(c.results.len(), 1);
        assert!(c.torn > 0);
        std::fs::write(&p, b"not a journal at all").unwrap();
        let e = Journal::read(&d).unwrap_err().to_string();
        assert!(e.contains("not a ddabs journal"), "{e}");
        // an entry that claims more bytes than the file has is not allocated, just torn
        let mut b = MAGIC.to_vec();
        b.extend(FORMAT.to_le_bytes());
        b.extend(frame(EntryRef::Header(&header())));
        b.extend(u32::MAX.to_le_bytes());
        b.extend([0u8; 4]);
        std::fs::write(&p, &b).unwrap();
        assert_eq!(Journal::read(&d).unwrap().torn, FRAME_HEAD as u64);
    }

    #[test]
    fn keys_depend_on_the_setup_and_the_task_not_the_run_or_the_recording() {
        let p = RunParams {
            run: "a".into(),
            revision: 1,
            model: "dcdc".into(),
            sampling: ddabs_common::task::SamplingParams {
                seed: 1,
                grid: ddabs_common::grid::Grid::new(
                    ddabs_common::grid::GridConvention::Tile,
                    &[0.0],
                    &[1.0],
                    &[0.5],
                )
                .unwrap(),
                inputs: vec![vec![0.0]],
                w_bar: Vec::new(),
                samples: 3,
                growth: Vec::new(),
                cover: None,
                pairwise: false,
            },
            lipschitz: protocol::LipschitzSpec {
                lo: Vec::new(),
                hi: Vec::new(),
                batches: 0,
                pairs_per_batch: 0,
                delta: 0.0,
                coordinate: false,
            },
            record: None,
            tau: 0.5,
            options: "{}".into(),
        };
        let other_run = RunParams {
            run: "b".into(),
            record: Some(protocol::RecordSpec {
                dir: "b".into(),
                samples: true,
                zstd: false,
            }),
            ..p.clone()
        };
        assert_eq!(setup_digest(&p), setup_digest(&other_run));
        let tau = RunParams {
            tau: 0.4,
            ..p.clone()
        };
        assert_ne!(setup_digest(&p), setup_digest(&tau));
        let s = setup_digest(&p);
        let a = TaskKind::Bounds {
            pairs: vec![(1, 0)],
        };
        let b = TaskKind::Bounds {
            pairs: vec![(2, 0)],
        };
        assert_ne!(task_key(&s, &a), task_key(&s, &b));
        assert_ne!(task_key(&s, &a), task_key(&setup_digest(&tau), &a));
    }

    #[test]
    fn differences_name_the_seed_the_tables_the_recording_and_the_software() {
        let a = header();
        assert!(differences(&a, &a).is_empty());
        let comment = Header {
            config: format!("# a comment\n{}", a.config),
            ..a.clone()
        };
        assert!(
            differences(&a, &comment).is_empty(),
            "a comment is no difference"
        );
        let b = Header {
            seed: 2,
            config: "seed = 1\n[grid]\neta = [2]\n".into(),
            record: "none".into(),
            software: "ddabs 9".into(),
            ..a.clone()
        };
        let d = differences(&a, &b).join("; ");
        for needle in [
            "seed (1 in the journal, 2 now)",
            "[grid]",
            "--record samples",
            "ddabs 9",
        ] {
            assert!(d.contains(needle), "{needle} not in {d}");
        }
    }
}
