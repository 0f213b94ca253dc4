//! Where a level's growth bounds live while a run goes on: in memory, or streamed as they arrive
//! into the file that becomes `abstraction.bin` (format version 2 puts the centres and radii
//! first, at offsets known before any bound is in), so that a run of 10⁸ pairs does not hold
//! 16 n bytes a pair (issue 28).
//!
//! Takes each pair's centre and radius as the executor delivers them (in any order); gives them
//! back a part at a time (the abstraction is built from the parts, [`BoundStore::for_parts`]),
//! or one pair at a time. A file store turns into `abstraction.bin` by having the rest of the file
//! appended and being renamed ([`BoundStore::finish_file`]); one that never does is deleted when
//! it is dropped, so a failed run leaves no partial file behind.

use crate::output::{ABSTRACTION_MAGIC, ABSTRACTION_VERSION};
use anyhow::{Context, Result};
use ddabs_common::synthesis::Bounds;
use std::fs::File;
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex};

/// What the writer thread is asked.
enum Msg {
    /// Write these values from this index on.
    Write(u64, Vec<f64>),
    /// Answer once everything asked before is written.
    Barrier(SyncSender<()>),
}

/// Writes what [`Spill`] sends into the file that becomes `abstraction.bin`, in order; the first error
/// is kept for the store to report.
fn writer(file: Arc<File>, rx: Receiver<Msg>, error: Arc<Mutex<Option<String>>>) {
    let mut bytes = Vec::new();
    for m in rx {
        match m {
            Msg::Write(at, vals) => {
                if error.lock().unwrap_or_else(|e| e.into_inner()).is_some() {
                    continue;
                }
                bytes.clear();
                for v in &vals {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
                if let Err(e) = file.write_all_at(&bytes, HEADER_BYTES + 8 * at) {
                    *error.lock().unwrap_or_else(|e| e.into_inner()) = Some(e.to_string());
                }
            }
            Msg::Barrier(done) => {
                let _ = done.send(());
            }
        }
    }
}

/// Bytes before the centres in `abstraction.bin` version 2: the magic, the version (u32), the
/// state dimension (u32) and the number of pairs (u64).
pub const HEADER_BYTES: u64 = 24;

/// Pairs a part of [`BoundStore::for_parts`] holds at most (16 n bytes each while it is used).
pub const PART_PAIRS: usize = 1 << 18;

/// Values buffered before a file store writes them out.
const BUFFERED: usize = 1 << 20;

/// Runs of consecutive values a file store buffers at once (results arrive a task at a time, in
/// any order of the tasks).
const RUNS: usize = 64;

/// A level's growth bounds: `n` centre and `n` radius values for each of `pairs` pairs.
pub struct BoundStore {
    n: usize,
    pairs: usize,
    kind: Kind,
}

enum Kind {
    Memory(Bounds),
    File(Spill),
}

/// The bounds in a file being written: `abstraction.bin` version 2's header, then every centre,
/// then every radius, each an f64 in little-endian order. A thread of its own writes them, so that
/// the run goes on while the kernel takes the bytes (a run of 10⁸ pairs writes 10 GB).
struct Spill {
    file: Arc<File>,
    /// To the writer thread (taken when the store is dropped).
    tx: Option<SyncSender<Msg>>,
    writer: Option<std::thread::JoinHandle<()>>,
    /// The writer's first error.
    error: Arc<Mutex<Option<String>>>,
    /// Where the file is now (the partial file, then `abstraction.bin` once finished).
    path: Mutex<PathBuf>,
    /// Whether the file became `abstraction.bin` (it is then kept).
    finished: Mutex<bool>,
    /// Runs of values not yet written: their first value's index and the values (the run
    /// extended last is searched first).
    runs: Vec<(u64, Vec<f64>)>,
    buffered: usize,
}

impl BoundStore {
    /// Bounds held in memory (every value 0 until set).
    pub fn memory(n: usize, pairs: usize) -> BoundStore {
        BoundStore {
            n,
            pairs,
            kind: Kind::Memory(Bounds {
                center: vec![0.0; pairs * n],
                radius: vec![0.0; pairs * n],
            }),
        }
    }

    /// Bounds streamed to a new file at `path` (every value 0 until set; the file is as long as
    /// its bounds from the start, and sparse where nothing is written yet).
    pub fn file(path: &Path, n: usize, pairs: usize) -> Result<BoundStore> {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(path)
            .with_context(|| format!("creating {}", path.display()))?;
        let mut head = Vec::with_capacity(HEADER_BYTES as usize);
        head.extend_from_slice(ABSTRACTION_MAGIC);
        head.extend_from_slice(&ABSTRACTION_VERSION.to_le_bytes());
        head.extend_from_slice(&(n as u32).to_le_bytes());
        head.extend_from_slice(&(pairs as u64).to_le_bytes());
        let len = HEADER_BYTES + 16 * (pairs as u64) * (n as u64);
        file.write_all_at(&head, 0)
            .and_then(|_| file.set_len(len))
            .with_context(|| format!("writing {}", path.display()))?;
        let file = Arc::new(file);
        let error = Arc::new(Mutex::new(None));
        // at most a few buffers in flight: memory stays bounded whatever the disk's pace
        let (tx, rx) = sync_channel(4);
        let writer = {
            let (file, error) = (file.clone(), error.clone());
            std::thread::Builder::new()
                .name("ddabs-bounds-writer".into())
                .spawn(move || writer(file, rx, error))
                .context("starting the thread that writes the growth bounds")?
        };
        Ok(BoundStore {
            n,
            pairs,
            kind: Kind::File(Spill {
                file,
                tx: Some(tx),
                writer: Some(writer),
                error,
                path: Mutex::new(path.to_path_buf()),
                finished: Mutex::new(false),
                runs: Vec::new(),
                buffered: 0,
            }),
        })
    }

    /// Bounds that are already in memory.
    pub fn of(bounds: Bounds, n: usize) -> BoundStore {
        let pairs = bounds.center.len() / n.max(1);
        BoundStore {
            n,
            pairs,
            kind: Kind::Memory(bounds),
        }
    }

    /// The state dimension.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The number of pairs.
    pub fn pairs(&self) -> usize {
        self.pairs
    }

    /// The bounds, when they are held in memory.
    pub fn in_memory(&self) -> Option<&Bounds> {
        match &self.kind {
            Kind::Memory(b) => Some(b),
            Kind::File(_) => None,
        }
    }

    /// The bounds held in memory, to be written in place (a file store gives `None`).
    pub fn in_memory_mut(&mut self) -> Option<&mut Bounds> {
        match &mut self.kind {
            Kind::Memory(b) => Some(b),
            Kind::File(_) => None,
        }
    }

    /// Sets pair `p`'s radius and, when given, its centre.
    pub fn put(&mut self, p: usize, center: Option<&[f64]>, radius: &[f64]) -> Result<()> {
        let (n, pairs) = (self.n, self.pairs);
        match &mut self.kind {
            Kind::Memory(b) => {
                if let Some(c) = center {
                    b.center[p * n..(p + 1) * n].copy_from_slice(c);
                }
                b.radius[p * n..(p + 1) * n].copy_from_slice(radius);
                Ok(())
            }
            Kind::File(s) => {
                if let Some(c) = center {
                    s.push((p * n) as u64, c)?;
                }
                s.push(((pairs + p) * n) as u64, radius)
            }
        }
    }

    /// Sets the bounds of the pairs `first..first + part's pairs` at once, from `part` (the
    /// range's first pair first).
    pub fn put_part(&mut self, first: usize, part: &Bounds) -> Result<()> {
        let (n, pairs) = (self.n, self.pairs);
        let (a, e) = (first * n, first * n + part.center.len());
        match &mut self.kind {
            Kind::Memory(b) => {
                b.center[a..e].copy_from_slice(&part.center);
                b.radius[a..e].copy_from_slice(&part.radius);
                Ok(())
            }
            Kind::File(s) => {
                s.drain()?;
                s.send(a as u64, part.center.clone())?;
                s.send((pairs * n + a) as u64, part.radius.clone())
            }
        }
    }

    /// Writes out what a file store buffers (before its bounds are read back).
    pub fn flush(&mut self) -> Result<()> {
        match &mut self.kind {
            Kind::Memory(_) => Ok(()),
            Kind::File(s) => s.flush(),
        }
    }

    /// Pair `p`'s centre and radius into `c` and `r` (a file store must have been flushed).
    pub fn get(&self, p: usize, c: &mut [f64], r: &mut [f64]) -> Result<()> {
        let n = self.n;
        match &self.kind {
            Kind::Memory(b) => {
                c.copy_from_slice(&b.center[p * n..(p + 1) * n]);
                r.copy_from_slice(&b.radius[p * n..(p + 1) * n]);
                Ok(())
            }
            Kind::File(s) => {
                s.read((p * n) as u64, c)?;
                s.read(((self.pairs + p) * n) as u64, r)
            }
        }
    }

    /// The bounds of the pairs of `range`, the range's first pair first.
    pub fn part(&self, range: Range<usize>) -> Result<Bounds> {
        let n = self.n;
        let (a, b) = (range.start * n, range.end * n);
        match &self.kind {
            Kind::Memory(m) => Ok(Bounds {
                center: m.center[a..b].to_vec(),
                radius: m.radius[a..b].to_vec(),
            }),
            Kind::File(s) => {
                let mut out = Bounds {
                    center: vec![0.0; b - a],
                    radius: vec![0.0; b - a],
                };
                s.read(a as u64, &mut out.center)?;
                s.read((self.pairs * n + a) as u64, &mut out.radius)?;
                Ok(out)
            }
        }
    }

    /// Every radius of the pairs for which `f(p, centre, radius)` says so changed in place by
    /// it, a part of [`PART_PAIRS`] pairs at a time (a file store reads and writes each part).
    pub fn update(&mut self, mut f: impl FnMut(usize, &[f64], &mut [f64]) -> bool) -> Result<()> {
        let n = self.n;
        self.flush()?;
        for start in (0..self.pairs).step_by(PART_PAIRS) {
            let range = start..(start + PART_PAIRS).min(self.pairs);
            match &mut self.kind {
                Kind::Memory(b) => {
                    for p in range {
                        f(
                            p,
                            &b.center[p * n..(p + 1) * n],
                            &mut b.radius[p * n..(p + 1) * n],
                        );
                    }
                }
                Kind::File(s) => {
                    let (a, e) = (range.start * n, range.end * n);
                    let (mut c, mut r) = (vec![0.0; e - a], vec![0.0; e - a]);
                    s.read(a as u64, &mut c)?;
                    let at = (self.pairs * n + a) as u64;
                    s.read(at, &mut r)?;
                    let mut changed = false;
                    for p in range.clone() {
                        let i = (p - range.start) * n;
                        changed |= f(p, &c[i..i + n], &mut r[i..i + n]);
                    }
                    if changed {
                        s.send(at, r)?;
                    }
                }
            }
        }
        self.flush()
    }

    /// `f(range, bounds)` for consecutive parts of about `chunk` pairs, in order.
    pub fn for_parts(
        &self,
        chunk: usize,
        mut f: impl FnMut(Range<usize>, &Bounds) -> Result<()>,
    ) -> Result<()> {
        let chunk = chunk.max(1);
        for start in (0..self.pairs).step_by(chunk) {
            let range = start..(start + chunk).min(self.pairs);
            let part = self.part(range.clone())?;
            f(range, &part)?;
        }
        Ok(())
    }

    /// Whether the bounds are in a file (which [`BoundStore::finish_file`] turns into
    /// `abstraction.bin`).
    pub fn is_file(&self) -> bool {
        matches!(self.kind, Kind::File(_))
    }

    /// A file store's file made `dest` (`abstraction.bin` version 2): `rest(w)` writes what
    /// follows the bounds, the file is cut to that length and renamed to `dest` (copied when
    /// it was finished before, into another folder). A memory store: an error.
    pub fn finish_file(
        &self,
        dest: &Path,
        rest: impl FnOnce(&mut dyn std::io::Write) -> Result<()>,
    ) -> Result<()> {
        let Kind::File(s) = &self.kind else {
            anyhow::bail!("these growth bounds are in memory, not in a file");
        };
        anyhow::ensure!(s.runs.is_empty(), "the growth bounds were not flushed");
        s.barrier()?;
        let mut finished = s.finished.lock().unwrap_or_else(|e| e.into_inner());
        let mut path = s.path.lock().unwrap_or_else(|e| e.into_inner());
        if *finished {
            if *path != dest {
                let tmp = dest.with_extension("partial");
                std::fs::copy(&*path, &tmp)
                    .and_then(|_| std::fs::rename(&tmp, dest))
                    .with_context(|| format!("copying {} to {}", path.display(), dest.display()))?;
            }
            return Ok(());
        }
        let end = HEADER_BYTES + 16 * (self.pairs as u64) * (self.n as u64);
        let mut w = std::io::BufWriter::with_capacity(
            1 << 22,
            At {
                file: &s.file,
                at: end,
            },
        );
        rest(&mut w).with_context(|| format!("writing {}", path.display()))?;
        let at = w
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("writing {}", path.display()))?
            .at;
        s.file
            .set_len(at)
            .with_context(|| format!("writing {}", path.display()))?;
        if std::fs::rename(&*path, dest).is_err() {
            // another file system: copy, then remove the partial file
            let tmp = dest.with_extension("partial");
            std::fs::copy(&*path, &tmp)
                .and_then(|_| std::fs::rename(&tmp, dest))
                .with_context(|| format!("copying {} to {}", path.display(), dest.display()))?;
            let _ = std::fs::remove_file(&*path);
        }
        *path = dest.to_path_buf();
        *finished = true;
        Ok(())
    }
}

impl Drop for Spill {
    fn drop(&mut self) {
        drop(self.tx.take());
        if let Some(w) = self.writer.take() {
            let _ = w.join();
        }
        let finished = *self.finished.get_mut().unwrap_or_else(|e| e.into_inner());
        if !finished {
            let path = self.path.get_mut().unwrap_or_else(|e| e.into_inner());
            let _ = std::fs::remove_file(&*path);
        }
    }
}

impl Spill {
    /// Buffers `vals` for the values from index `at` on.
    fn push(&mut self, at: u64, vals: &[f64]) -> Result<()> {
        match self
            .runs
            .iter()
            .rposition(|(first, run)| first + run.len() as u64 == at)
        {
            Some(i) => self.runs[i].1.extend_from_slice(vals),
            None => {
                if self.runs.len() >= RUNS {
                    self.drain()?;
                }
                self.runs.push((at, vals.to_vec()));
            }
        }
        self.buffered += vals.len();
        if self.buffered >= BUFFERED {
            self.drain()?;
        }
        Ok(())
    }

    /// Sends every buffered run to the writer.
    fn drain(&mut self) -> Result<()> {
        for (first, run) in std::mem::take(&mut self.runs) {
            self.send(first, run)?;
        }
        self.buffered = 0;
        Ok(())
    }

    /// Writes every buffered run and waits until the file holds everything sent.
    fn flush(&mut self) -> Result<()> {
        self.drain()?;
        self.barrier()
    }

    /// Waits until the writer has written everything sent; its error, if it had one.
    fn barrier(&self) -> Result<()> {
        let (done, wait) = sync_channel(1);
        if self.to_writer(Msg::Barrier(done)).is_ok() {
            let _ = wait.recv();
        }
        self.failed()
    }

    /// Sends `vals`, the values from index `at` on, to the writer.
    fn send(&self, at: u64, vals: Vec<f64>) -> Result<()> {
        self.failed()?;
        self.to_writer(Msg::Write(at, vals))
    }

    fn to_writer(&self, m: Msg) -> Result<()> {
        let tx = self.tx.as_ref().context("the bounds writer is gone")?;
        tx.send(m)
            .map_err(|_| anyhow::anyhow!("the thread writing {} stopped", self.path()))
    }

    /// The writer's error, if it had one.
    fn failed(&self) -> Result<()> {
        match &*self.error.lock().unwrap_or_else(|e| e.into_inner()) {
            Some(e) => anyhow::bail!("writing {}: {e}", self.path()),
            None => Ok(()),
        }
    }

    /// Reads the values from index `at` on into `out`.
    fn read(&self, at: u64, out: &mut [f64]) -> Result<()> {
        debug_assert!(self.runs.is_empty(), "read after a flush");
        let mut bytes = vec![0u8; out.len() * 8];
        self.file
            .read_exact_at(&mut bytes, HEADER_BYTES + 8 * at)
            .with_context(|| format!("reading {}", self.path()))?;
        for (v, b) in out.iter_mut().zip(bytes.chunks_exact(8)) {
            *v = f64::from_le_bytes(b.try_into().expect("eight bytes"));
        }
        Ok(())
    }

    fn path(&self) -> String {
        self.path
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .display()
            .to_string()
    }
}

/// A writer at a position of a file.
struct At<'a> {
    file: &'a File,
    at: u64,
}

impl std::io::Write for At<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.write_all_at(buf, self.at)?;
        self.at += buf.len() as u64;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values put in any order, in runs and alone, read back the same from a file store as from
    /// a memory store; an update changes only what it says; a store never finished leaves no
    /// file.
    #[test]
    fn a_file_store_gives_back_what_a_memory_store_does() {
        let dir = std::env::temp_dir().join(format!("ddabs-store-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bounds.partial");
        let (n, pairs) = (3usize, 70_000usize);
        let mut mem = BoundStore::memory(n, pairs);
        let mut file = BoundStore::file(&path, n, pairs).unwrap();
        // tasks of 100 pairs, in a scrambled order; then a few radii again without the centre
        let mut order: Vec<usize> = (0..pairs / 100).collect();
        let mut s = 1u64;
        for i in (1..order.len()).rev() {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            order.swap(i, (s >> 33) as usize % (i + 1));
        }
        let val = |p: usize, k: usize, what: f64| (p * 7 + k) as f64 * what + 0.25;
        for t in order {
            for p in t * 100..(t + 1) * 100 {
                let c: Vec<f64> = (0..n).map(|k| val(p, k, 1.0)).collect();
                let r: Vec<f64> = (0..n).map(|k| val(p, k, -0.5)).collect();
                mem.put(p, Some(&c), &r).unwrap();
                file.put(p, Some(&c), &r).unwrap();
            }
        }
        for p in (0..pairs).step_by(997) {
            let r = vec![p as f64; n];
            mem.put(p, None, &r).unwrap();
            file.put(p, None, &r).unwrap();
        }
        // a part at once, after single pairs still buffered
        let part = Bounds {
            center: (0..5 * n).map(|i| -(i as f64)).collect(),
            radius: (0..5 * n).map(|i| i as f64 * 0.5).collect(),
        };
        for st in [&mut mem, &mut file] {
            st.put(40_001, None, &[9.0; 3]).unwrap();
            st.put_part(40_000, &part).unwrap();
        }
        for st in [&mut mem, &mut file] {
            st.update(|p, c, r| {
                let hit = p % 5 == 0;
                if hit {
                    r[0] += c[1];
                }
                hit
            })
            .unwrap();
        }
        let (mut c1, mut r1, mut c2, mut r2) =
            (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for p in [0, 1, 997, 5 * 997, 40_001, 40_004, pairs - 1] {
            mem.get(p, &mut c1, &mut r1).unwrap();
            file.get(p, &mut c2, &mut r2).unwrap();
            assert_eq!((&c1, &r1), (&c2, &r2), "pair {p}");
        }
        assert_eq!(c1[2], val(pairs - 1, 2, 1.0));
        file.get(40_001, &mut c2, &mut r2).unwrap();
        assert_eq!(
            (c2[0], r2[0]),
            (-3.0, 1.5),
            "the part wins over the single pair put before"
        );
        let mut seen = 0;
        file.for_parts(30_001, |range, part| {
            let whole = mem.part(range.clone()).unwrap();
            assert_eq!(part.center, whole.center);
            assert_eq!(part.radius, whole.radius);
            assert_eq!(range.start, seen);
            seen = range.end;
            Ok(())
        })
        .unwrap();
        assert_eq!(seen, pairs);
        let m = mem.in_memory().unwrap();
        assert_eq!(m.radius[5 * n], val(5, 0, -0.5) + val(5, 1, 1.0));
        drop(file);
        assert!(!path.exists(), "an unfinished store leaves no file");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
