//! Byte-identical outputs: every `examples/*-quick.toml`, run four ways — the default `ddabs run`,
//! `--in-process`, `--sim-on-bus`, and `ddabs replay` of the default run's recording — gives the
//! `controller.scs` and `abstraction.bin` whose SHA-256 is recorded in `golden/quick-examples.json`,
//! and every recorded `summary.json` value (all keys but `seconds`, `workers`, `simulators` and
//! `audit`, which say who did the work, at any depth;
//! new keys are allowed).
//!
//! A change that alters an output on purpose re-records the values in the same commit and says
//! why in its message: `DDABS_RECORD_GOLDEN=1 cargo test -p ddabs-coordinator --test golden`
//! (the four ways must still agree with each other).

mod common;
use serde_json::{Map, Value};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn golden_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/quick-examples.json")
}

fn ddabs(args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_ddabs"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("running ddabs");
    assert!(
        o.status.success(),
        "ddabs {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn sha256(p: &Path) -> String {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// `v` without the keys that may differ between runs (`seconds`, and who did the work:
/// `workers`, `simulators`, `audit`, `resumed`), at every depth.
fn stable(v: &Value) -> Value {
    match v {
        Value::Object(m) => Value::Object(
            m.iter()
                .filter(|(k, _)| {
                    !["seconds", "workers", "simulators", "audit", "resumed"].contains(&k.as_str())
                })
                .map(|(k, v)| (k.clone(), stable(v)))
                .collect(),
        ),
        Value::Array(a) => Value::Array(a.iter().map(stable).collect()),
        other => other.clone(),
    }
}

/// The fingerprint of a run folder.
fn fingerprint(dir: &Path) -> Value {
    let mut m = Map::new();
    m.insert(
        "controller.scs".into(),
        sha256(&dir.join("controller.scs")).into(),
    );
    m.insert(
        "abstraction.bin".into(),
        sha256(&dir.join("abstraction.bin")).into(),
    );
    // the same values in the format before version 2 (the bounds after the abstraction): what
    // the recordings before it hashed as `abstraction.bin`, so the two compare across the change
    use ddabs_coordinator::pipeline::output;
    let file = output::read_abstraction(&dir.join("abstraction.bin")).expect("abstraction.bin");
    let v1 = output::abstraction_bin_v1(&file).expect("the version 1 encoding");
    m.insert(
        "abstraction.bin version 1".into(),
        format!("{:x}", Sha256::digest(&v1)).into(),
    );
    m.insert("summary".into(), stable(&common::summary(dir)));
    Value::Object(m)
}

/// Every value of `want` is in `got` with the same value (objects recursively; `got` may have
/// more keys). Returns the first difference.
fn contains(got: &Value, want: &Value, at: &str) -> Result<(), String> {
    match (got, want) {
        (Value::Object(g), Value::Object(w)) => {
            for (k, wv) in w {
                let here = format!("{at}.{k}");
                let gv = g.get(k).ok_or_else(|| format!("{here}: missing"))?;
                contains(gv, wv, &here)?;
            }
            Ok(())
        }
        (Value::Array(g), Value::Array(w)) if g.len() == w.len() => g
            .iter()
            .zip(w)
            .enumerate()
            .try_for_each(|(i, (g, w))| contains(g, w, &format!("{at}[{i}]"))),
        _ if got == want => Ok(()),
        _ => Err(format!("{at}: {got} instead of {want}")),
    }
}

fn quick_examples() -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(root().join("examples"))
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.ends_with("-quick.toml"))
        .collect();
    names.sort();
    names
}

#[test]
fn every_quick_example_gives_the_recorded_outputs_four_ways() {
    let record = std::env::var_os("DDABS_RECORD_GOLDEN").is_some_and(|v| !v.is_empty());
    let golden: Map<String, Value> = if record {
        Map::new()
    } else {
        serde_json::from_str(&std::fs::read_to_string(golden_path()).expect("the recorded values"))
            .expect("golden/quick-examples.json")
    };
    let names = quick_examples();
    assert!(names.len() >= 15, "{names:?}");
    let d = common::scratch("golden", "quick");
    let mut recorded = Map::new();
    let mut failures = Vec::new();
    for name in &names {
        let stem = name.trim_end_matches(".toml");
        let cfg = root().join("examples").join(name).display().to_string();
        let base = d.join(stem);
        let dir = |way: &str| base.join(way).display().to_string();
        ddabs(&["run", &cfg, "--out", &dir("default")]);
        ddabs(&["run", &cfg, "--in-process", "--out", &dir("in-process")]);
        ddabs(&["run", &cfg, "--sim-on-bus", "--out", &dir("sim-on-bus")]);
        // sample-free baselines and runs stopped by the plan's verdict record no samples: there is
        // nothing to replay, and whether a run had something is itself a recorded value
        let rec = base.join("default").join("recording");
        let replayable = std::fs::read_dir(&rec).is_ok_and(|d| {
            d.filter_map(|e| e.ok())
                .any(|e| e.file_name().to_string_lossy().ends_with(".mcap"))
        });
        if replayable {
            ddabs(&[
                "replay",
                &rec.display().to_string(),
                "--out",
                &dir("replay"),
            ]);
        }
        let want = if record {
            let mut f = fingerprint(&base.join("default"));
            f["replayed"] = replayable.into();
            f
        } else {
            match golden.get(stem) {
                Some(v) => v.clone(),
                None => {
                    failures.push(format!(
                        "{stem}: no recorded values (re-record, see the module doc)"
                    ));
                    continue;
                }
            }
        };
        if want["replayed"] != Value::Bool(replayable) {
            failures.push(format!(
                "{stem}: replayable {replayable}, recorded {}",
                want["replayed"]
            ));
        }
        let ways: &[&str] = if replayable {
            &["default", "in-process", "sim-on-bus", "replay"]
        } else {
            &["default", "in-process", "sim-on-bus"]
        };
        for way in ways {
            let mut got = fingerprint(&base.join(way));
            got["replayed"] = replayable.into();
            if let Err(e) = contains(&got, &want, &format!("{stem} ({way})")) {
                failures.push(e);
            }
        }
        recorded.insert(stem.to_string(), want);
    }
    if record && failures.is_empty() {
        let text = serde_json::to_string_pretty(&Value::Object(recorded)).unwrap() + "\n";
        std::fs::write(golden_path(), text).unwrap();
    }
    assert!(
        failures.is_empty(),
        "outputs differ:\n{}",
        failures.join("\n")
    );
}
