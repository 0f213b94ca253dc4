//! Distributed recordings in one place: every worker of a bus run records its samples in its own
//! folder, on its own machine (`<its --record-dir>/<run id>/`); at the end of the run the
//! coordinator asks each worker that took part for its files over the bus, in chunks, checks
//! each file's SHA-256 and writes it into the run's recording folder (the manifest then lists it
//! with its digest). `ddabs recording gather` does the same later, for a run whose workers were
//! not reachable at its end. A worker that does not answer is named, with where its files are.

use anyhow::{bail, Context, Result};
use ddabs_common::protocol::{self, keys, FileEntry, FileReply, FileRequest};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// What gathering did.
#[derive(Debug, Default)]
pub struct Gathered {
    /// Files brought into the folder (names).
    pub fetched: Vec<String>,
    /// Files that were there already, with the digest the worker gave.
    pub present: Vec<String>,
    /// Workers whose files could not be brought, with why and where their files are.
    pub missing: Vec<(String, String)>,
}

/// How long a worker has to answer one request.
const ANSWER: Duration = Duration::from_secs(20);

/// Whether the folder already holds a file of worker `id` (`<id>.mcap`, `<id>-<k>.mcap`): the
/// embedded workers of `ddabs run` write into the run's folder directly.
fn has_files_of(dir: &Path, id: &str) -> bool {
    std::fs::read_dir(dir).is_ok_and(|es| {
        es.flatten().any(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.strip_prefix(id)
                .is_some_and(|r| r == ".mcap" || (r.starts_with('-') && r.ends_with(".mcap")))
        })
    })
}

async fn ask(
    session: &zenoh::Session,
    run: &str,
    worker: &str,
    req: &FileRequest,
) -> Result<FileReply> {
    let key = keys::files(run, worker);
    match ddabs_bus::query(session, &key, protocol::encode(req), ANSWER).await? {
        None => bail!(
            "no answer within {} s (the worker is gone, or it is a ddabs without file requests)",
            ANSWER.as_secs()
        ),
        Some(b) => match protocol::decode::<FileReply>(&b, "coordinator", "worker")? {
            FileReply::Error(e) => bail!("refused: {e}"),
            r => Ok(r),
        },
    }
}

/// Brings one file into `dir`: chunk by chunk into a hidden part file, its size and SHA-256
/// checked against the list, then renamed into place.
async fn fetch(
    session: &zenoh::Session,
    run: &str,
    worker: &str,
    f: &FileEntry,
    dir: &Path,
) -> Result<()> {
    use sha2::{Digest, Sha256};
    use std::io::Write;
    let part = dir.join(format!(".{}.part", f.name));
    let mut out =
        std::fs::File::create(&part).with_context(|| format!("creating {}", part.display()))?;
    let mut h = Sha256::new();
    let mut offset = 0u64;
    while offset < f.size {
        let len = (f.size - offset).min(protocol::MAX_FILE_CHUNK as u64) as u32;
        let req = FileRequest::Chunk {
            name: f.name.clone(),
            offset,
            len,
        };
        let FileReply::Chunk(bytes) = ask(session, run, worker, &req).await? else {
            bail!(
                "{}: the worker answered a chunk request with something else",
                f.name
            );
        };
        if bytes.is_empty() || bytes.len() > len as usize {
            bail!(
                "{}: {} bytes at offset {offset}, {len} asked for",
                f.name,
                bytes.len()
            );
        }
        h.update(&bytes);
        out.write_all(&bytes)
            .with_context(|| format!("writing {}", part.display()))?;
        offset += bytes.len() as u64;
    }
    out.sync_all()
        .with_context(|| format!("writing {}", part.display()))?;
    drop(out);
    let got: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    if got != f.sha256 {
        let _ = std::fs::remove_file(&part);
        bail!(
            "{}: SHA-256 {got} of the bytes received, the worker listed {}",
            f.name,
            f.sha256
        );
    }
    let dest = dir.join(&f.name);
    std::fs::rename(&part, &dest).with_context(|| format!("writing {}", dest.display()))?;
    Ok(())
}

/// Gathers the files of `run` from each of `workers` (ids, with the tasks they did) into `dir`.
/// `close`: the run is over, so each worker first finishes its file of the run.
pub async fn gather(
    session: &zenoh::Session,
    run: &str,
    workers: &BTreeMap<String, u64>,
    dir: &Path,
    close: bool,
) -> Result<Gathered> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut g = Gathered::default();
    for id in workers.keys() {
        if !keys::valid_chunk(id) || has_files_of(dir, id) {
            continue;
        }
        let listed = match ask(session, run, id, &FileRequest::List { close }).await {
            Ok(FileReply::List { folder, files }) => (folder, files),
            Ok(_) => {
                g.missing.push((
                    id.clone(),
                    "answered a list request with something else".into(),
                ));
                continue;
            }
            Err(e) => {
                g.missing.push((
                    id.clone(),
                    format!("{e:#}; its files are in `<its --record-dir, default ddabs-recordings>/{run}/` on its machine"),
                ));
                continue;
            }
        };
        let (folder, files) = listed;
        if files.is_empty() {
            g.missing.push((
                id.clone(),
                format!("it holds no file of the run in {folder}"),
            ));
            continue;
        }
        for f in &files {
            let dest = dir.join(&f.name);
            if dest.is_file() && ddabs_recordings::file_digest(&dest).is_ok_and(|d| d == f.sha256) {
                g.present.push(f.name.clone());
                continue;
            }
            match fetch(session, run, id, f, dir).await {
                Ok(()) => g.fetched.push(f.name.clone()),
                Err(e) => g.missing.push((
                    id.clone(),
                    format!("{e:#} (its files are in {folder} on its machine)"),
                )),
            }
        }
    }
    Ok(g)
}
