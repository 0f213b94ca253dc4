//! The `ddabs` binary as a user runs it.

mod common;
use common::Tmp;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn ddabs(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ddabs"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("running ddabs")
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn example(name: &str) -> String {
    root().join("examples").join(name).display().to_string()
}

fn tmp(name: &str) -> Tmp {
    common::scratch("cli", name)
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}
fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn samples_prints_n_alone() {
    let o = ddabs(&[
        "samples",
        "--q",
        "2",
        "--epsilon",
        "0.01",
        "--beta",
        "2.5e-7",
    ]);
    assert!(o.status.success());
    assert_eq!(stdout(&o), "1807\n");
    let o = ddabs(&[
        "samples",
        "--q",
        "4",
        "--epsilon",
        "0.01",
        "--beta",
        "2.5e-7",
    ]);
    assert_eq!(stdout(&o), "2285\n");
    let o = ddabs(&["samples", "--q", "1", "--epsilon", "1.5", "--beta", "0.1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("epsilon"));
    let o = ddabs(&["samples", "--q", "x"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn plan_json_has_the_documented_keys() {
    let o = ddabs(&["plan", &example("dcdc.toml"), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    for k in [
        "n_x",
        "n_u",
        "bound_form",
        "sample_bound",
        "q",
        "beta_program",
        "samples_per_pair",
        "gamma",
        "lipschitz",
        "epsilon",
        "beta",
        "simulations",
        "recording_bytes",
        "confidence",
    ] {
        assert!(v.get(k).is_some(), "missing key {k}");
    }
    assert_eq!(v["n_x"], 40_000);
    assert_eq!(v["n_u"], 2);
    assert_eq!(v["q"], 1);
    assert_eq!(v["gamma"].as_array().unwrap().len(), 2);
    assert_eq!(v["lipschitz"].as_array().unwrap().len(), 2);
    let g = v["gamma"][0].as_f64().unwrap();
    assert!((g - 0.0005).abs() < 2e-5, "gamma {g}");
    assert_eq!(v["samples_per_pair"], 1651);
    let o = ddabs(&["plan", &example("dcdc.toml")]);
    assert!(stdout(&o).contains("conditional on"));
}

fn run_quick(dir: &Path, extra: &[&str]) -> serde_json::Value {
    let cfg = example("dcdc-quick.toml");
    let d = dir.display().to_string();
    let mut args = vec!["run", cfg.as_str(), "--out", d.as_str()];
    args.extend_from_slice(extra);
    let o = ddabs(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    common::summary(dir)
}

#[test]
fn run_writes_outputs_and_is_deterministic_across_thread_counts() {
    let a = tmp("run-a");
    let b = tmp("run-b");
    let sa = run_quick(&a, &["--threads", "1"]);
    let sb = run_quick(&b, &["--threads", "2"]);
    for k in [
        "winning_cells",
        "initial_state_winning",
        "valid_pairs",
        "seconds",
        "simulations",
        "gamma",
        "lipschitz",
    ] {
        assert!(sa.get(k).is_some(), "summary lacks {k}");
    }
    for f in ["controller.scs", "abstraction.bin"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs"
        );
    }
    let mut sa2 = sa.clone();
    let mut sb2 = sb.clone();
    for k in ["seconds", "workers", "simulators", "resumed"] {
        sa2.as_object_mut().unwrap().remove(k);
        sb2.as_object_mut().unwrap().remove(k);
    }
    assert_eq!(sa2, sb2);
    // the controller file is SCOTS's StaticController format and lists only winning cells
    let scs = std::fs::read_to_string(a.join("controller.scs")).unwrap();
    assert!(scs.starts_with("#SCOTS:v0.2\n#TYPE:STATICCONTROLLER\n#SCOTS:STATE_SPACE\n"));
    assert!(scs.contains("#MATRIX:DATA\n#BEGIN:400 2\n"));
    let rows = scs
        .split("#BEGIN:400 2\n")
        .nth(1)
        .unwrap()
        .lines()
        .take_while(|l| *l != "#END")
        .count();
    assert!(rows as u64 <= sa["winning_cells"].as_u64().unwrap());
    // a different seed gives a different sample set, but the same kind of result
    let c = tmp("run-c");
    let sc = run_quick(&c, &["--seed", "7"]);
    assert_eq!(sc["seed"], 7);
}

#[test]
fn config_errors_name_key_and_line() {
    let d = tmp("bad");
    let text = std::fs::read_to_string(example("dcdc-quick.toml")).unwrap();
    let bad = text.replace("[input]\n", "[input]\nstep = 3\n");
    let p = d.join("bad.toml");
    std::fs::write(&p, &bad).unwrap();
    let o = ddabs(&["plan", p.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    let line = bad.lines().position(|l| l.starts_with("step")).unwrap() + 1;
    assert!(
        e.contains("step") && e.contains(&format!("line {line}")),
        "{e}"
    );
    let bad = text.replace("simulator = \"dcdc\"", "simulator = \"vehicle\"");
    std::fs::write(&p, &bad).unwrap();
    let o = ddabs(&["plan", p.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("dimensions"), "{}", stderr(&o));
}

#[test]
fn a_given_lipschitz_constant_below_the_data_stops_the_run() {
    let d = tmp("lip");
    let text = std::fs::read_to_string(example("dcdc-quick.toml")).unwrap();
    // the paper's 0.9935 is below mode 2's true constant (about 1.028)
    let bad = text.replace("# value = 1.1", "value = 0.9935");
    let p = d.join("lip.toml");
    std::fs::write(&p, &bad).unwrap();
    let o = ddabs(&[
        "run",
        p.to_str().unwrap(),
        "--out",
        d.join("out").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("exceeds the Lipschitz constant 0.9935") && e.contains("input 1"),
        "{e}"
    );
    assert!(
        !d.join("out").join("summary.json").exists(),
        "no result may be presented"
    );
}

#[test]
fn bus_and_in_process_runs_give_identical_outputs() {
    let a = tmp("ip");
    let b = tmp("bus");
    let c = tmp("bus-sim");
    run_quick(&a, &["--in-process"]);
    run_quick(&b, &["--workers", "2"]);
    run_quick(&c, &["--sim-on-bus"]);
    for f in ["controller.scs", "abstraction.bin"] {
        let x = std::fs::read(a.join(f)).unwrap();
        assert_eq!(
            x,
            std::fs::read(b.join(f)).unwrap(),
            "{f}: bus differs from in-process"
        );
        assert_eq!(
            x,
            std::fs::read(c.join(f)).unwrap(),
            "{f}: bus simulator differs from in-process"
        );
    }
}

#[test]
fn export_writes_bounds_controller_and_winning() {
    let d = tmp("export");
    let s = run_quick(&d, &[]);
    let dir = d.display().to_string();
    let o = ddabs(&["export", &dir, "bounds"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "cell,input,status,x_0,x_1,u_0,center_0,center_1,radius_0,radius_1"
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 800);
    let valid = rows
        .iter()
        .filter(|r| r.split(',').nth(2) == Some("valid"))
        .count();
    assert_eq!(valid as u64, s["valid_pairs"].as_u64().unwrap());
    let o = ddabs(&["export", &dir, "bounds", "--format", "json"]);
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 800);
    assert!(v[0]["radius_1"].as_f64().unwrap() > 0.0);
    let o = ddabs(&["export", &dir, "winning"]);
    assert_eq!(
        stdout(&o).lines().count() as u64,
        1 + s["winning_cells"].as_u64().unwrap()
    );
    let o = ddabs(&["export", &dir, "controller", "--format", "json"]);
    assert!(o.status.success());
    let o = ddabs(&["export", "/nonexistent", "bounds"]);
    assert_eq!(o.status.code(), Some(1));
}

fn same_files(a: &Path, b: &Path) {
    for f in ["controller.scs", "abstraction.bin"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs"
        );
    }
}

#[test]
fn a_recorded_run_replays_to_identical_outputs() {
    let d = tmp("replay");
    run_quick(&d, &[]);
    let rec = d.join("recording");
    assert!(rec.join("manifest.json").exists());
    let out = tmp("replay-out");
    let o = ddabs(&[
        "replay",
        rec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    same_files(&d, &out);
    let o = ddabs(&["recording", "info", rec.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(info["replayable"], true);
    // 400 cells x 2 inputs x (N + 1) plus 2 x 1000 x 100 Lipschitz pairs' points
    assert_eq!(info["samples"], 400 * 2 * (1193 + 1) + 2 * 1000 * 100 * 2);
    assert!(
        info["bytes_per_sample"].as_f64().unwrap() < 2.0 * 8.0 * 1.2,
        "{}",
        info["bytes_per_sample"]
    );
}

#[test]
fn a_replay_with_another_objective_equals_a_fresh_run_with_it() {
    let d = tmp("obj");
    run_quick(&d, &["--in-process"]);
    let replayed = tmp("obj-replay");
    let o = ddabs(&[
        "replay",
        d.join("recording").to_str().unwrap(),
        "--out",
        replayed.to_str().unwrap(),
        "--set",
        "objective=paper",
        "--set",
        "radius=paper",
        "--set",
        "epsilon=0.02",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(example("dcdc-quick.toml"))
        .unwrap()
        .replace("objective = \"radius\"", "objective = \"paper\"")
        .replace("radius = \"theorem\"", "radius = \"paper\"")
        .replace("epsilon = 0.01", "epsilon = 0.02");
    let cfg = d.join("paper.toml");
    std::fs::write(&cfg, text).unwrap();
    let fresh = tmp("obj-fresh");
    let o = ddabs(&[
        "run",
        cfg.to_str().unwrap(),
        "--out",
        fresh.to_str().unwrap(),
        "--record",
        "none",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!fresh.join("recording").exists());
    same_files(&replayed, &fresh);
}

#[test]
fn replays_that_need_other_samples_are_refused() {
    let d = tmp("refuse");
    run_quick(&d, &[]);
    let rec = d.join("recording").display().to_string();
    let o = ddabs(&[
        "replay",
        &rec,
        "--out",
        tmp("refuse-a").to_str().unwrap(),
        "--set",
        "epsilon=0.005",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("samples per pair"), "{}", stderr(&o));
    let o = ddabs(&[
        "replay",
        &rec,
        "--out",
        tmp("refuse-b").to_str().unwrap(),
        "--set",
        "state.eta=[0.025, 0.05]",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("samples"), "{}", stderr(&o));
    // a bounds-only recording cannot be replayed
    let b = tmp("bounds-only");
    run_quick(&b, &["--record", "bounds"]);
    let o = ddabs(&[
        "replay",
        b.join("recording").to_str().unwrap(),
        "--out",
        tmp("refuse-c").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--record bounds") || stderr(&o).contains("Lipschitz"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn damaged_recordings_give_clear_errors_and_no_panic() {
    let d = tmp("damage");
    run_quick(&d, &["--in-process"]);
    let rec = d.join("recording");
    let file = rec.join("inprocess.mcap");
    let bytes = std::fs::read(&file).unwrap();
    // truncated: info still reports what is readable; replay says what is missing
    // the manifests are copied without their digests (as an older recording's), so that the
    // tolerant reader's own findings are what is tested here; the digests have their own test
    let no_digest = |to: &Path| {
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(rec.join("manifest.json")).unwrap())
                .unwrap();
        m.as_object_mut().unwrap().remove("digest");
        std::fs::write(to.join("manifest.json"), m.to_string()).unwrap();
    };
    let cut = tmp("cut");
    no_digest(&cut);
    std::fs::write(cut.join("inprocess.mcap"), &bytes[..bytes.len() / 2]).unwrap();
    let o = ddabs(&["recording", "info", cut.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "not replayable: {}", stderr(&o));
    assert!(
        stdout(&o).contains("NOT closed properly") && stdout(&o).contains("replayable: no"),
        "{}",
        stdout(&o)
    );
    let o = ddabs(&[
        "replay",
        cut.to_str().unwrap(),
        "--allow-no-digest",
        "--out",
        tmp("cut-out").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("lacks"), "{}", stderr(&o));
    // a flipped bit in the data section: the chunk checksum catches it
    let flip = tmp("flip");
    no_digest(&flip);
    let mut b2 = bytes.clone();
    let at = b2.len() / 3;
    b2[at] ^= 0x10;
    std::fs::write(flip.join("inprocess.mcap"), &b2).unwrap();
    let o = ddabs(&["recording", "info", flip.to_str().unwrap()]);
    assert!(
        o.status.code() == Some(0) || o.status.code() == Some(1),
        "no panic"
    );
    let text = stdout(&o) + &stderr(&o);
    assert!(text.contains("damaged") || text.contains("error"), "{text}");
    let o = ddabs(&[
        "replay",
        flip.to_str().unwrap(),
        "--allow-no-digest",
        "--out",
        tmp("flip-out").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
}

#[test]
fn the_official_python_mcap_reader_counts_every_sample() {
    let d = tmp("pymcap");
    let s = run_quick(&d, &[]);
    let rec = d.join("recording");
    let script = r#"
import glob, struct, sys
from mcap.reader import make_reader
total = 0
for path in sorted(glob.glob(sys.argv[1] + "/*.mcap")):
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic == "/ddabs/samples":
                total += struct.unpack_from("<I", message.data, 32)[0] + 1
            elif channel.topic == "/ddabs/lipschitz":
                total += 2 * struct.unpack_from("<I", message.data, 16)[0]
print(total)
"#;
    let o = Command::new(common::python())
        .args(["-c", script, rec.to_str().unwrap()])
        .output()
        .expect("running python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let n = s["samples_per_pair"].as_u64().unwrap();
    let expected = 400 * 2 * (n + 1) + 2 * 1000 * 100 * 2;
    assert_eq!(stdout(&o).trim(), expected.to_string());
}

#[test]
fn a_run_can_take_its_samples_from_a_recording() {
    let d = tmp("samples-from");
    run_quick(&d, &[]);
    let rec = d.join("recording").display().to_string();
    let out = tmp("samples-from-out");
    let o = ddabs(&[
        "run",
        &example("dcdc-quick.toml"),
        "--samples-from",
        &rec,
        "--workers",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    same_files(&d, &out);
    // a recording of other points is refused
    let o = ddabs(&[
        "run",
        &example("dcdc-quick.toml"),
        "--seed",
        "9",
        "--samples-from",
        &rec,
        "--out",
        tmp("sf-bad").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("seed"), "{}", stderr(&o));
}

fn previous_recordings(d: &Path) -> usize {
    std::fs::read_dir(d)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with("recording.previous-")
        })
        .count()
}

/// The recording of `d` holds one run's files only and every task it lists is complete.
fn one_runs_recording(d: &Path) {
    let o = ddabs(&[
        "recording",
        "info",
        d.join("recording").to_str().unwrap(),
        "--json",
    ]);
    let info: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(
        info["tasks_complete"].as_u64().unwrap() as usize,
        info["files"][0]["messages"]["/ddabs/task"]
            .as_u64()
            .unwrap() as usize
    );
    assert_eq!(
        info["files"].as_array().unwrap().len(),
        1,
        "no files of the first run mixed in"
    );
}

#[test]
fn a_second_run_into_the_same_folder_replaces_the_first_recording() {
    let d = tmp("twice");
    run_quick(&d, &[]);
    run_quick(&d, &[]);
    assert_eq!(previous_recordings(&d), 0, "nothing kept by default");
    one_runs_recording(&d);
    // --keep-previous keeps it aside
    run_quick(&d, &["--keep-previous"]);
    assert_eq!(previous_recordings(&d), 1);
    one_runs_recording(&d);
    // a foreign file in the recording folder is never deleted: the run refuses
    std::fs::write(d.join("recording").join("notes.txt"), "mine").unwrap();
    let cfg = example("dcdc-quick.toml");
    let o = ddabs(&["run", &cfg, "--out", d.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("notes.txt"), "{}", stderr(&o));
    assert!(d.join("recording").join("notes.txt").exists());
    // a run that would replace the recording it reads is refused
    std::fs::remove_file(d.join("recording").join("notes.txt")).unwrap();
    let rec = d.join("recording").display().to_string();
    let o = ddabs(&[
        "run",
        &cfg,
        "--out",
        d.to_str().unwrap(),
        "--samples-from",
        &rec,
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("would replace"), "{}", stderr(&o));
}

#[test]
fn a_replay_can_solve_another_specification() {
    let d = tmp("spec");
    run_quick(&d, &["--in-process"]);
    let spec = d.join("safety.toml");
    std::fs::write(&spec, "[spec]\nkind = \"safety\"\ninitial = [1.0, 5.5]\nsafe = [{ lo = [0.65, 4.95], hi = [1.65, 5.95] }]\n").unwrap();
    let out = tmp("spec-out");
    let o = ddabs(&[
        "replay",
        d.join("recording").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--spec",
        spec.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s: serde_json::Value = common::summary(&out);
    assert_eq!(s["spec"], "safety");
    assert_eq!(s["cells"]["safe"], 400);
    // the abstraction is the recorded one; only the game changed
    let a = std::fs::read_to_string(d.join("summary.json")).unwrap();
    let a: serde_json::Value = serde_json::from_str(&a).unwrap();
    assert_eq!(a["valid_pairs"], s["valid_pairs"]);
}

#[test]
fn the_power_system_plan_says_no_controller_can_come_out_and_why() {
    let o = ddabs(&["plan", &example("power3a3m-quick.toml"), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["verdict"]["possible"], false);
    let reason = v["verdict"]["reason"].as_str().unwrap();
    assert!(
        reason.contains("no controller") && reason.contains("w_1"),
        "{reason}"
    );
    assert!(
        v["gamma"][0].as_f64().unwrap() > 0.04,
        "the valid gamma is wider than X"
    );
    assert!(v["gamma_closed_form"][0].as_f64().unwrap() < v["gamma"][0].as_f64().unwrap());
    assert_eq!(v["gamma_inverse"], "piecewise");
    // the run stops before sampling and says so, honestly, with exit 0
    let d = tmp("power-verdict");
    let o = ddabs(&[
        "run",
        &example("power3a3m-quick.toml"),
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("No controller can come out"),
        "{}",
        stdout(&o)
    );
    let s: serde_json::Value = common::summary(&d);
    // target cells count as winning (the specification already holds there); nothing else wins
    assert_eq!(s["winning_cells_outside_target"], 0);
    assert_eq!(s["winning_cells"], s["cells"]["target"]);
    assert_eq!(s["valid_pairs"], 0);
    assert_eq!(
        s["simulations_done"], s["lipschitz_simulations"],
        "only the Lipschitz estimation was simulated"
    );
    // the DC-DC plan is possible
    let o = ddabs(&["plan", &example("dcdc-quick.toml"), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["verdict"]["possible"], true);
}

#[test]
fn falsify_finds_nothing_on_dcdc_and_the_planted_violation_on_a_shrunk_post() {
    let good = tmp("falsify-good");
    run_in_process(&example("dcdc.toml"), &good);
    let o = ddabs(&[
        "falsify",
        good.to_str().unwrap(),
        "--trials",
        "300",
        "--fresh",
        "500",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}{}", stdout(&o), stderr(&o));
    let rep: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(rep["violations"].as_array().unwrap().len(), 0);
    assert!(rep["steps"].as_u64().unwrap() > 1000);
    assert!(rep["pairs_checked"].as_u64().unwrap() > 100);
    assert_eq!(rep["rows_refuting"], 0);
    assert!(
        rep["mean_violation_share"].as_f64().unwrap() < 0.01,
        "{}",
        rep["mean_violation_share"]
    );

    let d = tmp("falsify-bad");
    let text = std::fs::read_to_string(example("dcdc.toml"))
        .unwrap()
        .replace("\nbeta = 0.01\n", "\nbeta = 0.01\nradius_scale = 0.5\n");
    let cfg = d.join("shrunk.toml");
    std::fs::write(&cfg, text).unwrap();
    let out = d.join("out");
    run_in_process(cfg.to_str().unwrap(), &out);
    let s: serde_json::Value = common::summary(&out);
    assert!(s["confidence"].as_str().unwrap().starts_with("NOT VALID"));
    let o = ddabs(&[
        "falsify",
        out.to_str().unwrap(),
        "--trials",
        "300",
        "--fresh",
        "200",
    ]);
    assert_eq!(o.status.code(), Some(3), "{}{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("VIOLATION") && stdout(&o).contains("outside the promised post"),
        "{}",
        stdout(&o)
    );
}

/// Copies run folder `src` to `dst` with every post radius in `abstraction.bin` scaled by
/// `factor` (the controller unchanged): closed loops then leave the promised posts.
fn plant_shrunk_posts(src: &Path, dst: &Path, factor: f64) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }
    use ddabs_coordinator::pipeline::output;
    let mut f = output::read_abstraction(&dst.join("abstraction.bin")).unwrap();
    f.radius.iter_mut().for_each(|r| *r *= factor);
    let r = output::AbstractionRef {
        state_grid: &f.state_grid,
        input_grid: &f.input_grid,
        abstraction: &f.abstraction,
        center: &f.center,
        radius: &f.radius,
        game: &f.game,
        target: &f.target,
    };
    output::write_abstraction(&dst.join("abstraction.bin"), &r).unwrap();
}

/// Plants posts shrunk to half ([`plant_shrunk_posts`]) into a copy `bad` of run folder `out`
/// and requires `ddabs falsify` (20 closed loops, no fresh samples, `extra` flags) to find a
/// successor outside its promised post (exit code 3).
fn falsify_catches_shrunk_posts(out: &Path, bad: &Path, extra: &[&str]) {
    plant_shrunk_posts(out, bad, 0.5);
    let mut args = vec![
        "falsify",
        bad.to_str().unwrap(),
        "--trials",
        "20",
        "--fresh",
        "0",
    ];
    args.extend_from_slice(extra);
    let o = ddabs(&args);
    assert_eq!(o.status.code(), Some(3), "{}\n{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("outside the promised post"),
        "{}",
        stdout(&o)
    );
}

/// `ddabs run CONFIG --in-process --record none --out DIR`, which must succeed.
fn run_in_process(config: &str, out: &Path) {
    run_in_process_with(config, out, &[]);
}

/// [`run_in_process`] with more flags (e.g. `--force`).
fn run_in_process_with(config: &str, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "run",
        config,
        "--in-process",
        "--record",
        "none",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = ddabs(&args);
    assert!(o.status.success(), "{config}: {}", stderr(&o));
}

fn run_cover_quick(dir: &Path, extra: &[&str]) -> serde_json::Value {
    let cfg = example("dcdc-cover-quick.toml");
    let d = dir.display().to_string();
    let mut args = vec!["run", cfg.as_str(), "--out", d.as_str()];
    args.extend_from_slice(extra);
    let o = ddabs(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    common::summary(dir)
}

#[test]
fn the_cover_plan_shows_grid_padding_and_simulations() {
    let o = ddabs(&["plan", &example("dcdc-cover.toml"), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["guarantee"], "cover");
    let c = &v["cover"];
    // dcdc is linear: one point per coordinate, the padding is the whole exact hull radius
    assert_eq!(c["counts"], serde_json::json!([1, 1, 1, 1]));
    assert_eq!(c["points_per_pair"], 1);
    assert_eq!(v["samples_per_pair"], 1);
    assert_eq!(c["padding"].as_array().unwrap().len(), 2);
    assert!(!c["affine_entries"][0].as_array().unwrap().is_empty());
    assert_eq!(v["verdict"]["possible"], true);
    // 40,000 cells x 2 inputs x (1 + nominal) plus the estimation of M
    let sims = v["simulations"].as_u64().unwrap();
    assert_eq!(
        sims,
        40_000 * 2 * 2 + v["lipschitz_simulations"].as_u64().unwrap()
    );
    assert!(v["confidence"].as_str().unwrap().contains("no beta"));
    let o = ddabs(&["plan", &example("dcdc-cover.toml")]);
    let t = stdout(&o);
    assert!(
        t.contains("cover grid") && t.contains("padding input 1"),
        "{t}"
    );
}

#[test]
fn cover_runs_agree_across_executors_and_replay() {
    let a = tmp("cover-ip");
    let b = tmp("cover-bus");
    let c = tmp("cover-bus-sim");
    let sa = run_cover_quick(&a, &["--in-process"]);
    run_cover_quick(&b, &["--workers", "2"]);
    let sc = run_cover_quick(&c, &["--sim-on-bus"]);
    assert_eq!(sa["guarantee"], "cover");
    assert_eq!(sa["samples_per_pair"], 6);
    same_files(&a, &b);
    same_files(&a, &c);
    // the recording holds every simulated point: grid samples, nominal points, the estimation of M
    let rec = c.join("recording");
    let o = ddabs(&["recording", "info", rec.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(info["samples"], sc["simulations_done"]);
    assert_eq!(info["replayable"], true);
    let out = tmp("cover-replay");
    let o = ddabs(&[
        "replay",
        rec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    same_files(&a, &out);
    // another grid is other points: refused, with the reason
    let o = ddabs(&[
        "replay",
        rec.to_str().unwrap(),
        "--set",
        "cover.counts=[3, 3, 1, 1]",
        "--out",
        tmp("cover-replay-bad").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("cover grid"), "{}", stderr(&o));
    // and so is the scenario guarantee on cover samples
    let o = ddabs(&[
        "replay",
        rec.to_str().unwrap(),
        "--set",
        "growth.guarantee=\"scenario\"",
        "--set",
        "lipschitz=1.1",
        "--out",
        tmp("cover-replay-bad2").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
}

#[test]
fn a_given_m_below_the_data_is_caught_by_the_neighbour_check() {
    let d = tmp("cover-m");
    let text = std::fs::read_to_string(example("dcdc-cover-quick.toml")).unwrap();
    // dcdc's diagonal slopes are about 0.99: claim 0.9
    let bad = text.replace(
        "# m = [[1.0, 0.05, 0.0, 0.0], [0.05, 1.0, 0.0, 0.0]]",
        "m = [[0.9, 0.05, 0.0, 0.0], [0.05, 0.9, 0.0, 0.0]]\n#",
    );
    assert_ne!(bad, text);
    let p = d.join("m.toml");
    std::fs::write(&p, &bad).unwrap();
    let o = ddabs(&[
        "run",
        p.to_str().unwrap(),
        "--in-process",
        "--out",
        d.join("out").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("above M = 0.9") && e.contains("input 0") && e.contains("with respect to x_"),
        "{e}"
    );
    assert!(!d.join("out").join("summary.json").exists());
    // a matrix of the wrong shape is a clear error before any sampling
    let bad = text.replace(
        "# m = [[1.0, 0.05, 0.0, 0.0], [0.05, 1.0, 0.0, 0.0]]",
        "m = [[1.0, 0.02], [0.1, 1.0]]\n#",
    );
    std::fs::write(&p, &bad).unwrap();
    let o = ddabs(&["plan", p.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("4 columns"), "{}", stderr(&o));
}

const REFINE_COVER: &str = r#"
seed = 1
[system]
simulator = "dcdc"
[state]
lb = [0.65, 4.95]
ub = [1.65, 5.95]
eta = [0.04, 0.04]
[input]
lb = [1]
ub = [2]
eta = [1]
[growth]
guarantee = "cover"
[cover]
counts = [2, 2, 1, 1]
batches = 50
[refinement]
max_levels = 4
[spec]
kind = "reach-and-stay"
initial = [0.7, 5.4]
target = [{ lo = [1.1, 5.4], hi = [1.6, 5.9] }]
"#;

#[test]
fn a_refinement_run_stops_at_the_winning_level_and_replays() {
    let d = tmp("refine");
    let cfg = d.join("refine.toml");
    std::fs::write(&cfg, REFINE_COVER).unwrap();
    let cfg = cfg.display().to_string();
    let (a, b) = (d.join("ip"), d.join("bus"));
    let o = ddabs(&["run", &cfg, "--in-process", "--out", a.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("level 2:"), "{}", stdout(&o));
    let o = ddabs(&["run", &cfg, "--sim-on-bus", "--out", b.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    same_files(&a, &b);
    let s: serde_json::Value = common::summary(&a);
    assert_eq!(s["winning_level"], 2);
    let levels = s["levels"].as_array().unwrap();
    assert_eq!(levels.len(), 3, "stops at the first winning level");
    assert_eq!(levels[2]["cells"], 10_000);
    assert_eq!(levels[2]["initial_state_winning"], true);
    for k in [
        "eta",
        "valid_pairs",
        "winning_cells",
        "seconds",
        "pairs_reused",
        "pairs_solved",
        "bounds",
    ] {
        assert!(levels[0].get(k).is_some(), "{k}");
    }
    assert_eq!(s["refinement"]["levels"].as_array().unwrap().len(), 4);
    // the controller is on the winning level's grid
    let scs = std::fs::read_to_string(a.join("controller.scs")).unwrap();
    assert!(
        scs.contains("0.01"),
        "the finest eta in the controller's grid"
    );
    // a recording of every level replays to the same outputs
    let out = d.join("replay");
    let o = ddabs(&[
        "replay",
        b.join("recording").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    same_files(&a, &out);
}

#[test]
fn the_disturbed_dcdc_wins_under_the_covering_guarantee() {
    let d = tmp("dcdc-cover-disturbed");
    run_in_process(&example("dcdc-cover-disturbed.toml"), &d);
    let s: serde_json::Value = common::summary(&d);
    assert_eq!(s["guarantee"], "cover");
    assert_eq!(s["w_bar"], serde_json::json!([0.01, 0.0]));
    assert_eq!(s["initial_state_winning"], true);
    assert!(s["winning_cells"].as_u64().unwrap() > 30_000);
}

#[test]
fn scots_parity_vehicle_and_dcdc_give_scots_counts_exactly() {
    let d = tmp("parity");
    let (v, c) = (d.join("vehicle"), d.join("dcdc"));
    for (cfg, out) in [
        ("vehicle-scots-model.toml", &v),
        ("dcdc-scots-model.toml", &c),
    ] {
        run_in_process(&example(cfg), out);
    }
    let s = common::summary(&v);
    assert_eq!(s["cells_per_dim"], serde_json::json!([51, 51, 35]));
    assert_eq!(s["n_u"], 49);
    assert_eq!(s["cells"]["obstacle"], 25_690);
    assert_eq!(s["cells"]["target"], 140);
    // SCOTS v0.2 does not count the target cells as winning
    assert_eq!(s["winning_cells_outside_target"], 48_018);
    let s = common::summary(&c);
    assert_eq!(s["cells_per_dim"], serde_json::json!([800, 799]));
    assert_eq!(s["winning_cells"], 593_089);
    assert!(s["confidence"]
        .as_str()
        .unwrap()
        .contains("Model-based baseline"));
}

#[test]
fn data_driven_winning_domains_lie_inside_the_exact_one() {
    let d = tmp("exact");
    let run = |cfg: &str, name: &str| {
        let out = d.join(name);
        run_in_process(cfg, &out);
        out
    };
    let exact = run(&example("dcdc-exact.toml"), "exact");
    let cover = run(&example("dcdc-cover.toml"), "cover");
    let o = ddabs(&[
        "compare",
        exact.to_str().unwrap(),
        cover.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let c: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(c["runs"][0]["method"], "exact");
    assert_eq!(c["runs"][1]["method"], "cover");
    assert!(c["runs"][1]["winning_cells"].as_u64().unwrap() > 30_000);
    assert_eq!(
        c["pairs"][0]["only_b"], 0,
        "cover claims a cell the exact abstraction does not"
    );
    let o = ddabs(&["compare", exact.to_str().unwrap(), cover.to_str().unwrap()]);
    assert!(stdout(&o).contains("row \\ col"), "{}", stdout(&o));
    assert_eq!(c["runs"][0]["name"], "exact");
    // two runs of one method are told apart by their folders
    let cover2 = run(&example("dcdc-cover.toml"), "cover-again");
    let o = ddabs(&["compare", cover.to_str().unwrap(), cover2.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = stdout(&o);
    assert!(
        table.contains("[0] cover ") && table.contains("[1] cover-again"),
        "{table}"
    );
    // runs on other grids are not compared
    let quick = run(&example("dcdc-cover-quick.toml"), "quick");
    let o = ddabs(&["compare", exact.to_str().unwrap(), quick.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("different grids"), "{}", stderr(&o));
}

#[test]
fn a_closed_loop_of_the_disturbed_dcdc_reaches_and_stays() {
    let d = tmp("simulate");
    let run = d.join("run");
    run_in_process(&example("dcdc-cover-disturbed.toml"), &run);
    for dist in ["zero", "max", "random"] {
        let csv = d.join(format!("{dist}.csv"));
        let o = ddabs(&[
            "simulate",
            run.to_str().unwrap(),
            "--from",
            "0.7,5.4",
            "--steps",
            "150",
            "--disturbance",
            dist,
            "--out",
            csv.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{dist}: {}{}", stdout(&o), stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(v["met"], true, "{v}");
        assert!(v["reached_at"].as_u64().unwrap() > 0);
        assert!(v["left_winning_at"].is_null(), "{v}");
        let text = std::fs::read_to_string(&csv).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 152, "header and 151 states");
        assert!(lines[0].starts_with("step,t,x_0,x_1,u_0,w_0,w_1,cell,winning,in_target,in_avoid"));
        if dist == "max" {
            assert!(lines[5].contains(",0.01,0,"), "w = w_bar: {}", lines[5]);
        }
    }
    // the pictures, both with their labels
    for ext in ["svg", "png"] {
        let fig = d.join(format!("fig.{ext}"));
        let o = ddabs(&[
            "plot",
            run.to_str().unwrap(),
            "--trajectory",
            d.join("max.csv").to_str().unwrap(),
            "--out",
            fig.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{ext}: {}", stderr(&o));
        let bytes = std::fs::read(&fig).unwrap();
        if ext == "svg" {
            let t = String::from_utf8_lossy(&bytes);
            assert!(
                t.contains("<svg") && t.contains("<polyline") && t.contains("losing: no guarantee")
            );
        } else {
            assert_eq!(&bytes[1..4], b"PNG");
            // the caption's glyphs: near-black pixels in the band above the chart, where only
            // text is drawn (cells are blue, green or grey (90), trajectories red)
            let img = image::load_from_memory(&bytes).unwrap().to_rgb8();
            let dark = (0..img.width())
                .flat_map(|x| (0..36).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|c| *c < 60))
                .count();
            assert!(
                dark > 200,
                "only {dark} dark pixels in the caption band: no text?"
            );
        }
    }
    let o = ddabs(&[
        "plot",
        run.to_str().unwrap(),
        "--dims",
        "0,5",
        "--out",
        d.join("x.svg").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    // a state the controller does not claim: the loop says so, exit code 3
    let o = ddabs(&[
        "simulate",
        run.to_str().unwrap(),
        "--from",
        "1.64,4.96",
        "--steps",
        "20",
        "--out",
        d.join("bad.csv").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}{}", stdout(&o), stderr(&o));
}

#[test]
fn a_target_narrower_than_every_post_gives_the_plans_verdict_and_a_forced_run_agrees() {
    // dcdc-disturbed-quick with w̄ = 0.1 (gamma 0.0255 > the cell radius 0.025) and a target one
    // cell wide: every post is at least 0.0509 wide, so none lies inside the target
    let text = std::fs::read_to_string(example("dcdc-disturbed-quick.toml"))
        .unwrap()
        .replace("bound = [0.01, 0.0]", "bound = [0.1, 0.0]")
        .replace("kind = \"reach-and-stay\"", "kind = \"reach-avoid\"")
        .replace(
            "target = [{ lo = [1.1, 5.4], hi = [1.6, 5.9] }]",
            "target = [{ lo = [1.1, 5.4], hi = [1.15, 5.45] }]",
        );
    assert!(text.contains("hi = [1.15, 5.45]") && text.contains("[0.1, 0.0]"));
    let d = tmp("narrow-target");
    let cfg = d.join("narrow.toml");
    std::fs::write(&cfg, &text).unwrap();
    let cfg = cfg.to_str().unwrap();
    let o = ddabs(&["plan", cfg, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["verdict"]["possible"], false, "{}", v["verdict"]);
    let reason = v["verdict"]["reason"].as_str().unwrap();
    assert!(reason.contains("target's bounding box"), "{reason}");
    for dg in v["diagnostics"].as_array().unwrap() {
        assert_eq!(dg["post_fits_target"], false);
        assert_eq!(dg["every_post_leaves"], false);
    }
    // the run samples nothing and says so
    let out = d.join("run");
    run_in_process(cfg, &out);
    let s = common::summary(&out);
    assert!(
        s["result"]
            .as_str()
            .unwrap()
            .starts_with("No controller can come out"),
        "{}",
        s["result"]
    );
    assert_eq!(s["pair_status"]["not-sampled"], 800);
    assert_eq!(s["winning_cells_outside_target"], 0);
    assert_eq!(s["winning_cells"], 1, "the one target cell");
    // forced: the sampled posts agree with the verdict (none lies inside the target)
    let forced = d.join("forced");
    run_in_process_with(cfg, &forced, &["--force"]);
    let f = common::summary(&forced);
    assert!(
        f["valid_pairs"].as_u64().unwrap() > 0,
        "posts stay in the domain"
    );
    assert_eq!(f["winning_cells_outside_target"], 0);
    assert_eq!(f["pair_status"].get("not-sampled"), None);
}

#[test]
fn the_vehicles_refinement_plan_says_no_controller_and_a_forced_run_agrees() {
    let d = tmp("vehicle-refinement-verdict");
    let cfg = example("vehicle-quick.toml");
    // the affine pairwise bound's floor from the seed's points: every post leaves the domain
    let o = ddabs(&["plan", &cfg, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["verdict"]["possible"], false, "{}", v["verdict"]);
    let reason = v["verdict"]["reason"].as_str().unwrap();
    assert!(reason.contains("gamma_e - L s"), "{reason}");
    let out = d.join("run");
    run_in_process(&cfg, &out);
    let s = common::summary(&out);
    assert!(s["result"]
        .as_str()
        .unwrap()
        .starts_with("No controller can come out"));
    assert_eq!(s["simulations_done"], s["lipschitz_simulations"]);
    assert_eq!(s["levels"].as_array().unwrap().len(), 1);
    // forced through every level: the floor holds (no post is narrower than the plan said) and no
    // cell outside the target wins on any level
    let forced = d.join("forced");
    run_in_process_with(&cfg, &forced, &["--force"]);
    let f = common::summary(&forced);
    assert_eq!(f["refinement_verdict"], serde_json::Value::Null);
    let levels = f["levels"].as_array().unwrap();
    assert_eq!(levels.len(), 3);
    assert_eq!(f["winning_cells_outside_target"], 0);
}

#[test]
fn abstraction_bin_is_streamed_in_its_documented_encoding() {
    // the run streams abstraction.bin from borrowed parts; decoding it and encoding the decoded
    // file the documented way gives the same bytes
    let d = tmp("abstraction-bytes");
    let out = d.join("run");
    run_in_process(&example("dcdc-quick.toml"), &out);
    let path = out.join("abstraction.bin");
    let bytes = std::fs::read(&path).unwrap();
    let file = ddabs_coordinator::pipeline::output::read_abstraction(&path).unwrap();
    let again = ddabs_coordinator::pipeline::output::abstraction_bin(&file).unwrap();
    assert_eq!(again.len(), bytes.len());
    assert!(
        again == bytes,
        "the streamed file differs from the documented encoding"
    );
    assert!(!out.join("abstraction.partial").exists());
    assert!(
        !out.join("abstraction.bounds.partial").exists(),
        "the streamed bounds became abstraction.bin"
    );
}

/// `winning_cells_outside_target` for every game kind, against a count from the exported winning
/// cells and the target classified here from the cell centres (faces chosen mid-cell, so there is
/// no face on a grid line to argue about).
#[test]
fn winning_cells_outside_target_is_counted_against_the_classified_target_for_every_game() {
    let d = tmp("outside");
    let cfg = example("dcdc-cover.toml");
    let o = ddabs(&["run", &cfg, "--in-process", "--out", d.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r = 0.0025; // the cell radius of dcdc-cover.toml (eta 0.005)
    type B = ([f64; 2], [f64; 2]);
    let inside = |x: &[f64], b: &B| (0..2).all(|k| x[k] - r >= b.0[k] && x[k] + r <= b.1[k]);
    let meets = |x: &[f64], b: &B| (0..2).all(|k| x[k] + r >= b.0[k] && x[k] - r <= b.1[k]);
    let t1: B = ([1.1025, 5.4025], [1.6025, 5.9025]);
    let t2: B = ([0.7025, 5.0025], [0.9025, 5.3025]);
    let avoid: B = ([1.3025, 5.1025], [1.4025, 5.2025]);
    let b = |b: &B| format!("{{ lo = {:?}, hi = {:?} }}", b.0, b.1);
    let cases: Vec<(&str, String, Vec<B>, Option<B>)> = vec![
        (
            "safety",
            format!("safe = [{}]", b(&([0.7025, 5.0025], [1.6025, 5.9025]))),
            vec![],
            None,
        ),
        (
            "reach-avoid",
            format!("target = [{}]\navoid = [{}]", b(&t1), b(&avoid)),
            vec![t1],
            Some(avoid),
        ),
        (
            "reach-and-stay",
            format!("target = [{}]", b(&t1)),
            vec![t1],
            None,
        ),
        (
            "recurrence",
            format!("targets = [[{}], [{}]]", b(&t1), b(&t2)),
            vec![t1, t2],
            None,
        ),
    ];
    for (kind, sets, targets, avoid) in cases {
        let spec = d.join(format!("{kind}.toml"));
        std::fs::write(&spec, format!("[spec]\nkind = \"{kind}\"\n{sets}\n")).unwrap();
        let out = tmp(&format!("outside-{kind}"));
        let o = ddabs(&[
            "replay",
            d.join("recording").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--spec",
            spec.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{kind}: {}", stderr(&o));
        let s = common::summary(&out);
        let o = ddabs(&["export", out.to_str().unwrap(), "winning"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let winning: Vec<Vec<f64>> = stdout(&o)
            .lines()
            .skip(1)
            .map(|l| l.split(',').skip(2).map(|v| v.parse().unwrap()).collect())
            .collect();
        assert!(!winning.is_empty(), "{kind}: something wins");
        let in_target = |x: &[f64]| {
            targets.iter().any(|t| inside(x, t)) && !avoid.as_ref().is_some_and(|a| meets(x, a))
        };
        let outside = winning.iter().filter(|x| !in_target(x)).count();
        assert_eq!(s["winning_cells"], winning.len(), "{kind}");
        assert_eq!(s["winning_cells_outside_target"], outside, "{kind}");
        if kind != "safety" {
            assert!(outside < winning.len(), "{kind}: target cells win too");
        }
    }
}

/// Sizes that come from input are checked before anything is allocated or started: each of these
/// used to abort with "memory allocation failed" (exit 134) or run for minutes.
#[test]
fn sizes_from_input_are_refused_before_anything_is_allocated() {
    let o = ddabs(&[
        "samples",
        "--q",
        "4294967295",
        "--epsilon",
        "0.01",
        "--beta",
        "0.01",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("q = 4294967295"), "{}", stderr(&o));
    let base = std::fs::read_to_string(example("dcdc-quick.toml")).unwrap();
    let d = tmp("sizes");
    let cases: [(&str, String, &str); 6] = [
        (
            "epsilon",
            base.replace("epsilon = 0.01", "epsilon = 1e-12"),
            "`growth.epsilon`",
        ),
        (
            "pairs",
            base.replace("pairs_per_batch = 100", "pairs_per_batch = 1000000000"),
            "`lipschitz.pairs_per_batch`",
        ),
        (
            "steps",
            base.replace(
                "simulator = \"dcdc\"",
                "simulator = \"dcdc\"\noptions = { steps = 1000000000 }",
            ),
            "`steps`",
        ),
        (
            "cells",
            base.replace("eta = [0.05, 0.05]", "eta = [1.6e-5, 1.6e-5]"), // 3.9e9 cells: about 640 GB
            "`state.eta`",
        ),
        (
            "ids",
            base.replace("eta = [0.05, 0.05]", "eta = [1e-6, 1e-6]"),
            "more than a 32-bit cell id can name",
        ),
        (
            "batches",
            base.replace("batches = 1000", "batches = 4000000000"),
            "`lipschitz.batches`",
        ),
    ];
    for (tag, text, key) in cases {
        let cfg = d.join(format!("{tag}.toml"));
        std::fs::write(&cfg, text).unwrap();
        let o = ddabs(&["plan", cfg.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(1), "{tag}: {}", stderr(&o));
        assert!(stderr(&o).contains(key), "{tag}: {}", stderr(&o));
    }
    // an output folder that cannot be written is refused before any computation
    let file = d.join("a-file");
    std::fs::write(&file, "x").unwrap();
    let o = ddabs(&[
        "run",
        &example("dcdc-quick.toml"),
        "--out",
        file.join("out").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("--out"), "{}", stderr(&o));
}

/// The manifest's digests: an edited seed in manifest.json, or a file changed after the run, is
/// refused by `replay` and `recording info` (an edited seed used to replay with exit 0 and other
/// outputs); the untouched recording replays.
#[test]
fn a_recording_that_does_not_match_its_digests_is_refused() {
    let d = tmp("digest");
    run_quick(&d, &["--in-process"]);
    let rec = d.join("recording");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["digest"]["algorithm"], "sha256");
    assert!(
        m["digest"]["files"]["inprocess.mcap"]
            .as_str()
            .unwrap()
            .len()
            == 64
    );
    let replay = |from: &Path, tag: &str| {
        ddabs(&[
            "replay",
            from.to_str().unwrap(),
            "--out",
            tmp(tag).to_str().unwrap(),
        ])
    };
    let o = replay(&rec, "digest-ok");
    assert!(o.status.success(), "{}", stderr(&o));
    // an edited seed
    let edited = tmp("digest-seed");
    std::fs::copy(rec.join("inprocess.mcap"), edited.join("inprocess.mcap")).unwrap();
    let text = std::fs::read_to_string(rec.join("manifest.json"))
        .unwrap()
        .replace("\"seed\": 1,", "\"seed\": 2,");
    std::fs::write(edited.join("manifest.json"), text).unwrap();
    let o = replay(&edited, "digest-seed-out");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("seed"), "{}", stderr(&o));
    let o = ddabs(&["recording", "info", edited.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    // a file changed after the run (one byte of a successor, same length)
    let changed = tmp("digest-file");
    std::fs::copy(rec.join("manifest.json"), changed.join("manifest.json")).unwrap();
    let mut bytes = std::fs::read(rec.join("inprocess.mcap")).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x01;
    std::fs::write(changed.join("inprocess.mcap"), &bytes).unwrap();
    let o = replay(&changed, "digest-file-out");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("inprocess.mcap"), "{}", stderr(&o));
}

/// A recording replays only what its manifest vouches for (issue 24): an `.mcap` of another
/// seed's recording copied in under a name that sorts first is refused by `replay` (it used to
/// replay with exit 0 and other outputs) and makes `recording info` say "not replayable"; with
/// `--allow-unlisted` it is used and the outputs say so. A manifest with `complete: false`, or
/// without digests, is refused by both unless the user says otherwise.
#[test]
fn a_recording_replays_only_what_its_manifest_vouches_for() {
    let d = tmp("vouch");
    run_quick(&d, &["--in-process"]);
    let rec = d.join("recording");
    let other = tmp("vouch-other");
    run_quick(&other, &["--in-process", "--seed", "5"]);
    let replay = |from: &Path, tag: &str, extra: &[&str]| {
        let out = tmp(tag);
        let mut args = vec![
            "replay",
            from.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(extra);
        (ddabs(&args), out)
    };
    let info = |from: &Path| {
        let o = ddabs(&["recording", "info", from.to_str().unwrap(), "--json"]);
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let copy = |tag: &str| {
        let c = tmp(tag);
        for f in ["manifest.json", "inprocess.mcap"] {
            std::fs::copy(rec.join(f), c.join(f)).unwrap();
        }
        c
    };
    // an unlisted file
    let mixed = copy("vouch-mixed");
    std::fs::copy(
        other.join("recording/inprocess.mcap"),
        mixed.join("aaa-first.mcap"),
    )
    .unwrap();
    let (o, _) = replay(&mixed, "vouch-mixed-out", &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("aaa-first.mcap") && stderr(&o).contains("--allow-unlisted"),
        "{}",
        stderr(&o)
    );
    let i = info(&mixed);
    assert_eq!(i["replayable"], false, "{i}");
    assert!(
        i["reason"].as_str().unwrap().contains("aaa-first.mcap"),
        "{i}"
    );
    let (o, out) = replay(&mixed, "vouch-mixed-allowed", &["--allow-unlisted"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = common::summary(&out);
    assert!(
        s["caveats"][0].as_str().unwrap().contains("aaa-first.mcap")
            && s["result"].as_str().unwrap().contains("--allow-unlisted"),
        "{s}"
    );
    // the untouched recording replays with no caveat
    let (o, out) = replay(&rec, "vouch-ok", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(common::summary(&out)["caveats"], serde_json::json!([]));
    // complete: false
    let open = copy("vouch-incomplete");
    let text = std::fs::read_to_string(open.join("manifest.json")).unwrap();
    assert!(text.contains("\"complete\": true"));
    std::fs::write(
        open.join("manifest.json"),
        text.replace("\"complete\": true", "\"complete\": false"),
    )
    .unwrap();
    let (o, _) = replay(&open, "vouch-incomplete-out", &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("did not complete"), "{}", stderr(&o));
    assert_eq!(info(&open)["replayable"], false);
    let (o, out) = replay(&open, "vouch-incomplete-allowed", &["--allow-incomplete"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(common::summary(&out)["caveats"][0]
        .as_str()
        .unwrap()
        .contains("did not complete"));
    // no digests
    let bare = copy("vouch-bare");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bare.join("manifest.json")).unwrap())
            .unwrap();
    m.as_object_mut().unwrap().remove("digest");
    std::fs::write(bare.join("manifest.json"), m.to_string()).unwrap();
    let (o, _) = replay(&bare, "vouch-bare-out", &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("no digests"), "{}", stderr(&o));
    assert_eq!(info(&bare)["replayable"], false);
    let (o, out) = replay(&bare, "vouch-bare-allowed", &["--allow-no-digest"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(common::summary(&out)["caveats"][0]
        .as_str()
        .unwrap()
        .contains("no digests"));
}

/// Plain TCP off loopback needs `--insecure-tcp` (issue 24: a reader of the wire could forge
/// accepted results), for every role; with it the run's result and `summary.json` say that
/// anyone on that network could have changed the result. Loopback needs nothing.
#[test]
fn plain_tcp_off_loopback_is_refused_without_insecure_tcp_and_said_with_it() {
    let port = |_: ()| {
        std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port()
    };
    for args in [
        &["worker", "--connect", "tcp/192.0.2.1:7447"][..],
        &["sim", "dcdc", "--connect", "tcp/192.0.2.1:7447"][..],
        &["router", "--listen", "tcp/0.0.0.0:7447"][..],
    ] {
        let o = ddabs(args);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("plain TCP off this machine")
                && stderr(&o).contains("--insecure-tcp"),
            "{args:?}: {}",
            stderr(&o)
        );
    }
    let d = tmp("plaintext");
    let cfg = example("dcdc-quick.toml");
    let ep = format!("tcp/0.0.0.0:{}", port(()));
    let out = d.join("out");
    let o = ddabs(&["run", &cfg, "--listen", &ep, "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(!out.join("summary.json").exists());
    let o = ddabs(&[
        "run",
        &cfg,
        "--listen",
        &ep,
        "--insecure-tcp",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("Warning: plain TCP off loopback"),
        "{}",
        stdout(&o)
    );
    let s = common::summary(&out);
    assert_eq!(
        s["network"]["plaintext_off_loopback"],
        serde_json::json!([ep])
    );
    assert!(s["result"]
        .as_str()
        .unwrap()
        .contains("could have changed this result"));
    // loopback: nothing to accept, nothing to say
    let lo = d.join("lo");
    let ep = format!("tcp/127.0.0.1:{}", port(()));
    let o = ddabs(&["run", &cfg, "--listen", &ep, "--out", lo.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = common::summary(&lo);
    assert_eq!(
        s["network"]["plaintext_off_loopback"],
        serde_json::json!([])
    );
    assert!(!s["result"].as_str().unwrap().contains("Warning"));
}

#[test]
fn a_finished_run_resumed_reuses_every_result_and_refuses_what_it_cannot_resume() {
    let d = tmp("resume");
    let out = d.join("out");
    let o = ddabs(&[
        "run",
        &example("dcdc-quick.toml"),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let first = common::summary(&out);
    let scs = std::fs::read(out.join("controller.scs")).unwrap();
    let o = ddabs(&[
        "run",
        &example("dcdc-quick.toml"),
        "--out",
        out.to_str().unwrap(),
        "--resume",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let again = common::summary(&out);
    assert_eq!(std::fs::read(out.join("controller.scs")).unwrap(), scs);
    assert_eq!(again["simulations_done"], first["simulations_done"]);
    assert_eq!(
        again["resumed"]["simulations_saved"],
        first["simulations_done"]
    );
    assert_eq!(first["resumed"]["tasks"], 0);
    // the recording was continued, not replaced: it still replays
    let o = ddabs(&[
        "replay",
        out.join("recording").to_str().unwrap(),
        "--out",
        d.join("replay").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read(d.join("replay/controller.scs")).unwrap(), scs);
    // what differs is named; nothing to resume and --in-process are refused with the reason
    let refused = |args: &[&str], needle: &str| {
        let o = ddabs(args);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(
            stderr(&o).contains(needle),
            "{needle:?} not in {}",
            stderr(&o)
        );
    };
    let (quick, dcdc) = (example("dcdc-quick.toml"), example("dcdc.toml"));
    let (out, empty) = (out.to_str().unwrap(), d.join("empty"));
    let empty = empty.to_str().unwrap();
    refused(
        &[
            "run", &quick, "--out", out, "--resume", "--record", "bounds",
        ],
        "--record samples in the journal, bounds now",
    );
    refused(
        &["run", &dcdc, "--out", out, "--resume"],
        "the configuration (",
    );
    refused(
        &["run", &quick, "--out", empty, "--resume"],
        "--resume needs it",
    );
    refused(
        &["run", &quick, "--out", empty, "--resume", "--in-process"],
        "keeps no journal",
    );
}

/// An LTL specification with memory end to end: `ddabs run` writes controller.json and no
/// controller.scs; `ddabs simulate` tracks the automaton from the states' labels, uses the
/// controller's mode of each automaton state, and meets the specification; `ddabs falsify` runs
/// closed loops through the automaton; a HOA automaton is copied next to the run's
/// configuration, so the run folder is self-contained.
#[test]
fn an_ltl_controller_with_memory_is_simulated_through_its_automaton() {
    let d = tmp("ltl");
    let out = d.join("out");
    run_in_process(&example("dcdc-ltl.toml"), &out);
    assert!(out.join("controller.json").exists());
    assert!(!out.join("controller.scs").exists());
    let trace = d.join("trace.csv");
    let o = ddabs(&[
        "simulate",
        out.to_str().unwrap(),
        "--from",
        "0.7,5.7",
        "--steps",
        "200",
        "--out",
        trace.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["met"], true, "{v}");
    assert!(v["ltl"]["met_at"].as_u64().is_some(), "{v}");
    assert_eq!(v["ltl"]["broken_at"], serde_json::Value::Null);
    let csv = std::fs::read_to_string(&trace).unwrap();
    let head: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    assert!(head.contains(&"automaton_state"), "{csv}");
    // a column per proposition, against the configuration's boxes
    let boxes = [
        ("high", [1.3, 4.95], [1.6, 5.95]),
        ("settle", [1.1, 5.4], [1.6, 5.9]),
        ("low", [0.65, 4.95], [1.65, 5.0]),
    ];
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
    let (x0, x1) = (col("x_0"), col("x_1"));
    let mut seen = [0usize; 3];
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let x = [f[x0].parse::<f64>().unwrap(), f[x1].parse::<f64>().unwrap()];
        for (k, (name, lo, hi)) in boxes.iter().enumerate() {
            let inside = (0..2).all(|d| lo[d] <= x[d] && x[d] <= hi[d]);
            assert_eq!(
                f[col(&format!("in_{name}"))],
                if inside { "1" } else { "0" },
                "{name} at {x:?}"
            );
            seen[k] += inside as usize;
        }
    }
    assert!(
        seen[0] > 0 && seen[1] > 0,
        "the trace visits high and settle: {seen:?}"
    );
    // export: the controller with a `mode` column, the same (mode, cell, inputs) as
    // controller.json; the labels against an independent classification of the cells
    let o = ddabs(&["export", out.to_str().unwrap(), "controller"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.starts_with("mode,cell,input,x_0,x_1,u_0\n"), "{text}");
    let mut exported: Vec<(u64, u64, u64)> = text
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<u64> = l.split(',').take(3).map(|v| v.parse().unwrap()).collect();
            (f[0], f[1], f[2])
        })
        .collect();
    let cj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("controller.json")).unwrap())
            .unwrap();
    let mut listed = Vec::new();
    for m in cj["modes"].as_array().unwrap() {
        let q = m["state"].as_u64().unwrap();
        for cell in m["cells"].as_array().unwrap() {
            for u in cell[1].as_array().unwrap() {
                listed.push((q, cell[0].as_u64().unwrap(), u.as_u64().unwrap()));
            }
        }
    }
    exported.sort_unstable();
    listed.sort_unstable();
    assert!(!listed.is_empty());
    assert_eq!(exported, listed);
    assert!(
        exported.iter().any(|e| e.0 != 0),
        "the controller uses its memory"
    );
    let o = ddabs(&[
        "export",
        out.to_str().unwrap(),
        "labels",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 20 * 20);
    // the sets of dcdc-ltl.toml; cells of radius 0.025
    let sets = [
        ("high", [1.3, 4.95], [1.6, 5.95]),
        ("settle", [1.1, 5.4], [1.6, 5.9]),
        ("low", [0.65, 4.95], [1.65, 5.0]),
    ];
    let mut seen = std::collections::BTreeMap::new();
    for row in rows {
        let x = [row["x_0"].as_f64().unwrap(), row["x_1"].as_f64().unwrap()];
        for (name, lo, hi) in &sets {
            let (r, tol) = (0.025, 1e-9);
            let inside = (0..2).all(|k| x[k] - r >= lo[k] - tol && x[k] + r <= hi[k] + tol);
            let apart = (0..2).any(|k| x[k] + r < lo[k] - tol || x[k] - r > hi[k] + tol);
            let want = if inside {
                "1"
            } else if apart {
                "0"
            } else {
                "?"
            };
            // a face on a grid line is for the implementation's own rule; skip such cells
            let on_face = (0..2).any(|k| {
                [lo[k], hi[k]]
                    .iter()
                    .any(|f| ((x[k] - r) - f).abs() < tol || ((x[k] + r) - f).abs() < tol)
            });
            let got = row[name].to_string().trim_matches('"').to_string();
            if !on_face {
                assert_eq!(got, want, "{name} at {x:?}");
            }
            *seen.entry((name.to_string(), got)).or_insert(0) += 1;
        }
    }
    assert!(
        seen.keys().any(|k| k.1 == "1") && seen.keys().any(|k| k.1 == "0"),
        "{seen:?}"
    );
    // plot: every proposition in the caption, the domain of another automaton state, and a
    // mode the controller does not have refused
    let svg = d.join("plot.svg");
    let o = ddabs(&[
        "plot",
        out.to_str().unwrap(),
        "--trajectory",
        trace.to_str().unwrap(),
        "--mode",
        "2",
        "--out",
        svg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let pic = std::fs::read_to_string(&svg).unwrap();
    for name in [
        "proposition high",
        "proposition settle",
        "proposition low",
        "automaton state 2",
    ] {
        assert!(pic.contains(name), "{name} not in the plot");
    }
    let o = ddabs(&[
        "plot",
        out.to_str().unwrap(),
        "--mode",
        "99",
        "--out",
        svg.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("--mode 99"), "{}", stderr(&o));
    // from a cell outside the winning domain the closed loop has no input: not met, exit 3
    let o = ddabs(&[
        "simulate",
        out.to_str().unwrap(),
        "--from",
        "1.6,4.97",
        "--steps",
        "50",
        "--out",
        trace.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}\n{}", stdout(&o), stderr(&o));
    // falsify: closed loops from random winning states through the automaton, every step in
    // its promised post, each meeting the specification
    let o = ddabs(&[
        "falsify",
        out.to_str().unwrap(),
        "--trials",
        "20",
        "--fresh",
        "0",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    assert!(
        stdout(&o).contains("20 met the specification") && stdout(&o).contains(", 0 violations"),
        "{}",
        stdout(&o)
    );
    // a co-safe formula is met at an accepting state, and such a loop has followed the
    // controller as far as there was anything to follow
    assert!(
        stdout(&o).contains("20 at an accepting automaton state")
            && stdout(&o).contains("20 followed the controller to the horizon or to acceptance")
            && !stdout(&o).contains("good transition"),
        "{}",
        stdout(&o)
    );
    // and catch posts shrunk after synthesis
    falsify_catches_shrunk_posts(&out, &d.join("bad"), &[]);
    // a HOA automaton travels with the run
    let cfg = std::fs::read_to_string(example("dcdc-patrol.toml"))
        .unwrap()
        .replace(
            "formula = \"G F a & G F b & G !low\"",
            "automaton = \"hoa/patrol.hoa\"",
        )
        .replace("eta = [0.005, 0.005]", "eta = [0.05, 0.05]");
    std::fs::create_dir_all(d.join("cfg/hoa")).unwrap();
    std::fs::copy(
        root().join("examples/hoa/patrol.hoa"),
        d.join("cfg/hoa/patrol.hoa"),
    )
    .unwrap();
    std::fs::write(d.join("cfg/patrol.toml"), cfg).unwrap();
    let out2 = d.join("out2");
    run_in_process(d.join("cfg/patrol.toml").to_str().unwrap(), &out2);
    assert!(out2.join("hoa/patrol.hoa").exists());
    let o = ddabs(&[
        "simulate",
        out2.to_str().unwrap(),
        "--from",
        "1.2,5.6",
        "--steps",
        "5",
        "--out",
        trace.to_str().unwrap(),
    ]);
    // the coarse grid wins nowhere: not met (exit 3), but the run folder parses
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
}

/// The built-in recurrence game has memory (one mode per target): its controller goes to
/// controller.json (modes with their cells and where the mode advances), not controller.scs, and
/// `ddabs simulate` follows the modes, completing round after round through the targets.
#[test]
fn a_recurrence_controller_goes_to_controller_json_and_is_simulated_round_after_round() {
    let d = tmp("recurrence");
    // examples/dcdc-patrol.toml's sets as a built-in recurrence game
    let mut cfg = String::new();
    for line in std::fs::read_to_string(example("dcdc-patrol.toml"))
        .unwrap()
        .lines()
    {
        if line.starts_with("kind") {
            cfg.push_str("kind = \"recurrence\"\n");
        } else if line.starts_with("formula") {
        } else if let Some(rest) = line.strip_prefix("labels.a = ") {
            cfg.push_str(&format!("targets = [{rest}, "));
        } else if let Some(rest) = line.strip_prefix("labels.b = ") {
            cfg.push_str(&format!("{rest}]\n"));
        } else if let Some(rest) = line.strip_prefix("labels.low = ") {
            cfg.push_str(&format!("avoid = {rest}\n"));
        } else {
            cfg.push_str(line);
            cfg.push('\n');
        }
    }
    std::fs::write(d.join("rec.toml"), cfg).unwrap();
    let out = d.join("out");
    run_in_process(d.join("rec.toml").to_str().unwrap(), &out);
    assert!(!out.join("controller.scs").exists());
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("controller.json")).unwrap())
            .unwrap();
    assert_eq!(c["spec"]["kind"], "recurrence");
    assert_eq!(c["modes"].as_array().unwrap().len(), 2);
    assert!(!c["modes"][0]["advance"].as_array().unwrap().is_empty());
    let o = ddabs(&[
        "simulate",
        out.to_str().unwrap(),
        "--from",
        "1.2,5.6",
        "--steps",
        "200",
        "--out",
        d.join("trace.csv").to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["met"], true, "{v}");
    let rounds: u64 = v["verdict"]
        .as_str()
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(rounds >= 5, "{v}");
    // falsify follows the modes too: every step in its promised post, rounds completed
    let o = ddabs(&[
        "falsify",
        out.to_str().unwrap(),
        "--trials",
        "20",
        "--steps",
        "200",
        "--fresh",
        "0",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}\n{}", stdout(&o), stderr(&o));
    let rep: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(rep["skipped"].is_null(), "{rep}");
    assert_eq!(rep["violations"].as_array().unwrap().len(), 0, "{rep}");
    assert_eq!(rep["stayed_safe"], 20, "{rep}");
    assert_eq!(rep["reached"], 20, "{rep}");
    assert!(rep["rounds"].as_u64().unwrap() >= 20 * 5, "{rep}");
    // the same closed loops catch a post shrunk after synthesis (a planted violation)
    falsify_catches_shrunk_posts(&out, &d.join("bad"), &["--steps", "200"]);
}

/// The plots as pictures: PNGs checked by their pixels at known points. A winning cell inside
/// the safe set shows as winning (the set is an outline, not a fill over the result), a losing
/// target cell as losing, a projected cell that wins for some of the hidden coordinates as
/// partly winning; the sets' outlines lie on their faces; a trajectory that leaves the axes is
/// clipped to them, and starts at its marker.
#[test]
fn plots_show_the_result_at_known_points() {
    use ddabs_coordinator::pipeline::output::read_abstraction;
    use ddabs_coordinator::tools::plot::{self, GOAL, LOSING, PARTLY, WINNING};
    let d = tmp("pictures");
    let colour = |img: &image::RgbImage, (x, y): (i32, i32)| img.get_pixel(x as u32, y as u32).0;
    let rgb = |c: plotters::style::RGBColor| [c.0, c.1, c.2];
    // Van der Pol (safety, the safe set is X): winning and losing cells at their centres
    let vdp = d.join("vdp");
    run_in_process(&example("vanderpol-quick.toml"), &vdp);
    let png = d.join("vdp.png");
    let layout = plot::plot(&vdp, &[], (0, 1), 0, &png).unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    let f = read_abstraction(&vdp.join("abstraction.bin")).unwrap();
    let g = &f.state_grid;
    let (mut won, mut lost) = (0, 0);
    for c in (0..g.len()).step_by(37) {
        let b = g.cell_box(c);
        let centre = (0.5 * (b.lo[0] + b.hi[0]), 0.5 * (b.lo[1] + b.hi[1]));
        let px = layout.pixel(centre.0, centre.1);
        let want = if f.game.winning[c] { WINNING } else { LOSING };
        // away from the safe set's outline (the faces of X)
        let (x0, y0) = layout.px_lo;
        let (x1, y1) = layout.px_hi;
        if (px.0 - x0).abs() < 6
            || (px.0 - x1).abs() < 6
            || (px.1 - y0).abs() < 6
            || (px.1 - y1).abs() < 6
        {
            continue;
        }
        assert_eq!(
            colour(&img, px),
            rgb(want),
            "cell {c} at {centre:?}, pixel {px:?}"
        );
        if f.game.winning[c] {
            won += 1
        } else {
            lost += 1
        }
    }
    assert!(
        won > 50 && lost > 20,
        "{won} winning and {lost} losing cells checked"
    );
    // the safe set's outline on X's left face
    let mid = layout.pixel(g.lb[0], 0.0);
    assert_eq!(colour(&img, (mid.0 + 1, mid.1)), rgb(GOAL));
    // DC-DC quick: nothing wins, so the target's cells show as losing, inside its outline; a
    // trajectory far outside X is clipped to the axes
    let dcdc = d.join("dcdc");
    run_in_process(&example("dcdc-quick.toml"), &dcdc);
    let trace = d.join("far.csv");
    std::fs::write(
        &trace,
        "step,t,x_0,x_1\n0,0,1.2,5.5\n1,0.5,1.3,5.7\n2,1,9.0,15.0\n3,1.5,1.25,5.6\n",
    )
    .unwrap();
    let png = d.join("dcdc.png");
    let layout = plot::plot(&dcdc, &[trace], (0, 1), 0, &png).unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    // target [1.1, 1.6] x [5.4, 5.9]: a cell well inside it, and its left face
    assert_eq!(colour(&img, layout.pixel(1.45, 5.8)), rgb(LOSING));
    let face = layout.pixel(1.1, 5.55);
    assert!(
        (-1..=1).any(|dx| colour(&img, (face.0 + dx, face.1)) == rgb(GOAL)),
        "the target's outline at {face:?}"
    );
    // the start marker in the trajectory's colour; nothing red outside the chart
    let red = colour(&img, layout.pixel(1.2, 5.5));
    assert!(red[0] > 180 && red[1] < 60 && red[2] < 60, "{red:?}");
    let (x0, y1) = layout.px_lo;
    let (x1, y0) = layout.px_hi;
    let outside_red = img
        .enumerate_pixels()
        .filter(|(x, y, p)| {
            let (x, y) = (*x as i32, *y as i32);
            let out = x < x0 - 2 || x > x1 + 2 || y < y0 - 2 || y > y1 + 2;
            // the legend's swatch of the trajectory lies right of the chart: leave it out
            out && x < x1 + 10 && p.0[0] > 180 && p.0[1] < 60 && p.0[2] < 60
        })
        .count();
    assert_eq!(outside_red, 0, "trajectory pixels outside the axes");
    // the power system (3 coordinates) on (x_0, x_1): a column that wins for every x_2, one
    // that wins for some only, as the abstraction says
    let power = d.join("power");
    run_in_process(&example("power3a3m-quick.toml"), &power);
    let png = d.join("power.png");
    let layout = plot::plot(&power, &[], (0, 1), 0, &png).unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    let f = read_abstraction(&power.join("abstraction.bin")).unwrap();
    let g = &f.state_grid;
    let (na, nb, nc) = (g.n[0] as usize, g.n[1] as usize, g.n[2] as usize);
    let mut idx = vec![0u32; 3];
    let mut count = vec![0usize; na * nb];
    for c in 0..g.len() {
        g.index(c, &mut idx);
        count[idx[0] as usize + na * idx[1] as usize] += f.game.winning[c] as usize;
    }
    let mut seen = [false; 3];
    for (q, &k) in count.iter().enumerate() {
        let (i, j) = (q % na, q / na);
        // away from the outlines: the inner columns only
        if i < 2 || j < 2 || i + 2 >= na || j + 2 >= nb {
            continue;
        }
        let x = g.first[0] + i as f64 * g.eta[0];
        let y = g.first[1] + j as f64 * g.eta[1];
        let (want, slot) = match k {
            0 => (LOSING, 0),
            k if k == nc => (WINNING, 1),
            _ => (PARTLY, 2),
        };
        let got = colour(&img, layout.pixel(x, y));
        if got == rgb(GOAL) || got[0] < 60 && got[1] < 60 {
            continue; // an outline passes here
        }
        assert_eq!(got, rgb(want), "column ({i}, {j}): {k} of {nc} cells win");
        seen[slot] = true;
    }
    assert!(
        seen[1] && seen[2],
        "winning and partly winning columns checked: {seen:?}"
    );
}

/// `ddabs replay --set lipschitz=…` re-solves a scenario recording with another L (the recorded
/// estimation's batches are not needed and not read): it succeeds, γ scales with L (γ = L_d
/// h⁻¹(ε) is linear in L), the winning domain under a larger L lies inside the recorded one,
/// and the outputs equal a fresh run with that `lipschitz.value` (the same samples, drawn from
/// the same keys). Both spellings of the key.
#[test]
fn a_replay_with_another_lipschitz_constant_re_solves_and_equals_a_fresh_run() {
    use ddabs_coordinator::pipeline::output::read_abstraction;
    let d = tmp("replay-l");
    let rec_run = d.join("recorded");
    let o = ddabs(&[
        "run",
        &example("vanderpol-quick.toml"),
        "--in-process",
        "--out",
        rec_run.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s0 = common::summary(&rec_run);
    let l0 = s0["lipschitz"][0].as_f64().unwrap();
    let g0 = s0["gamma"][0].as_f64().unwrap();
    let w0 = s0["winning_cells"].as_u64().unwrap();
    assert!(w0 > 0);
    let l1 = (1.25 * l0 * 1e6).round() / 1e6;
    for key in ["lipschitz", "lipschitz.value"] {
        let out = d.join(format!("replay-{key}"));
        let o = ddabs(&[
            "replay",
            rec_run.join("recording").to_str().unwrap(),
            "--set",
            &format!("{key}={l1}"),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{key}: {}", stderr(&o));
        let s1 = common::summary(&out);
        assert_eq!(s1["lipschitz"][0].as_f64().unwrap(), l1, "{key}");
        assert_eq!(s1["lipschitz_source"], "given", "{key}");
        let g1 = s1["gamma"][0].as_f64().unwrap();
        assert!(
            (g1 / g0 - l1 / l0).abs() < 1e-9,
            "{key}: gamma {g0} -> {g1} for L {l0} -> {l1}"
        );
        assert_eq!(s1["diagnostics"][0]["gamma"].as_f64().unwrap(), g1);
        let (a, b) = (
            read_abstraction(&rec_run.join("abstraction.bin")).unwrap(),
            read_abstraction(&out.join("abstraction.bin")).unwrap(),
        );
        let w1 = s1["winning_cells"].as_u64().unwrap();
        assert!(
            w1 < w0,
            "{key}: a larger L wins from {w1} cells, the recorded {w0}"
        );
        assert!(
            (0..a.game.winning.len()).all(|c| !b.game.winning[c] || a.game.winning[c]),
            "{key}: a cell wins under the larger L only"
        );
    }
    // a fresh run with that L gives the same outputs
    let text = std::fs::read_to_string(example("vanderpol-quick.toml"))
        .unwrap()
        .replace("[lipschitz]\n", &format!("[lipschitz]\nvalue = {l1}\n"));
    let cfg = d.join("given.toml");
    std::fs::write(&cfg, text).unwrap();
    let fresh = d.join("fresh");
    run_in_process(cfg.to_str().unwrap(), &fresh);
    for f in ["controller.scs", "abstraction.bin"] {
        assert_eq!(
            std::fs::read(fresh.join(f)).unwrap(),
            std::fs::read(d.join("replay-lipschitz").join(f)).unwrap(),
            "{f}"
        );
    }
}

/// An LTL controller with inputs in one automaton state only needs no memory: `G F a & G !low`
/// is a parity automaton whose other state is the rejecting sink, so `controller.json` says
/// `needs_memory: false` and `controller.scs` is written, that state's controller, the same
/// cells and inputs as the only mode of `controller.json`.
#[test]
fn an_ltl_controller_of_one_live_state_is_written_as_controller_scs() {
    let d = tmp("ltl-one-state");
    let text = std::fs::read_to_string(example("dcdc-patrol.toml"))
        .unwrap()
        .replace("G F a & G F b & G !low", "G F a & G !low")
        .replace("labels.b = [{ lo = [1.35, 5.4], hi = [1.6, 5.9] }]\n", "")
        .replace("eta = [0.005, 0.005]", "eta = [0.01, 0.01]");
    let cfg = d.join("one.toml");
    std::fs::write(&cfg, text).unwrap();
    let out = d.join("out");
    run_in_process(cfg.to_str().unwrap(), &out);
    let cj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("controller.json")).unwrap())
            .unwrap();
    assert_eq!(cj["needs_memory"], false, "{}", cj["automaton"]);
    assert!(cj["automaton"]["states"].as_u64().unwrap() >= 2);
    let with_inputs: Vec<&serde_json::Value> = cj["modes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| !m["cells"].as_array().unwrap().is_empty())
        .collect();
    assert_eq!(with_inputs.len(), 1, "{}", cj["modes"]);
    let scs = std::fs::read_to_string(out.join("controller.scs")).expect("controller.scs");
    // SCOTS's layout: after #MATRIX:DATA and #BEGIN:<n_x> <n_u> one line per cell, "<cell> <inputs...>" where it wins
    let listed: Vec<(u64, Vec<u64>)> = scs
        .lines()
        .skip_while(|l| *l != "#MATRIX:DATA")
        .skip(2)
        .take_while(|l| !l.starts_with("#END"))
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let mut f = l.split_whitespace().map(|v| v.parse::<u64>().unwrap());
            (f.next().unwrap(), f.collect())
        })
        .collect();
    let mode: Vec<(u64, Vec<u64>)> = with_inputs[0]["cells"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c[0].as_u64().unwrap(),
                c[1].as_array()
                    .unwrap()
                    .iter()
                    .map(|u| u.as_u64().unwrap())
                    .collect(),
            )
        })
        .collect();
    assert!(!mode.is_empty());
    assert_eq!(listed, mode);
}

/// Diagnoses point the right way: a target outside X is "the target holds no cell", not advice
/// on epsilon; one narrower than a cell says so; an initial state outside X is named as outside
/// X, not as a losing cell.
#[test]
fn a_target_or_initial_state_outside_x_is_diagnosed_as_such() {
    let d = tmp("outside-x");
    let base = std::fs::read_to_string(example("dcdc-quick.toml")).unwrap();
    let plan = |name: &str, text: String| {
        let cfg = d.join(name);
        std::fs::write(&cfg, text).unwrap();
        let o = ddabs(&["plan", cfg.to_str().unwrap(), "--json"]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        (cfg, v)
    };
    let (cfg, v) = plan(
        "far.toml",
        base.replace(
            "target = [{ lo = [1.1, 5.4], hi = [1.6, 5.9] }]",
            "target = [{ lo = [3.0, 7.0], hi = [3.5, 7.5] }]",
        ),
    );
    assert_eq!(v["verdict"]["possible"], false, "{}", v["verdict"]);
    let reason = v["verdict"]["reason"].as_str().unwrap();
    assert!(
        reason.contains("lies outside the state space X"),
        "{reason}"
    );
    let advice = v["verdict"]["suggestions"].to_string();
    assert!(
        !advice.contains("epsilon") && advice.contains("inside X"),
        "{advice}"
    );
    // the run stops before sampling with that reason
    let out = d.join("far-run");
    run_in_process(cfg.to_str().unwrap(), &out);
    let s = common::summary(&out);
    assert!(
        s["result"]
            .as_str()
            .unwrap()
            .contains("lies outside the state space X"),
        "{}",
        s["result"]
    );
    // narrower than a cell (cells are 0.05 wide)
    let (_, v) = plan(
        "narrow.toml",
        base.replace(
            "target = [{ lo = [1.1, 5.4], hi = [1.6, 5.9] }]",
            "target = [{ lo = [1.11, 5.41], hi = [1.13, 5.43] }]",
        ),
    );
    assert_eq!(v["verdict"]["possible"], false);
    assert!(
        v["verdict"]["reason"]
            .as_str()
            .unwrap()
            .contains("holds no whole cell"),
        "{}",
        v["verdict"]
    );
    // an initial state outside X, on a run that wins (Van der Pol)
    let vdp = std::fs::read_to_string(example("vanderpol-quick.toml")).unwrap();
    let moved = vdp.replace("initial = [2.0, 0.0]", "initial = [5.0, 0.0]");
    assert_ne!(moved, vdp);
    let (cfg, v) = plan("init.toml", moved);
    assert!(
        v["warnings"]
            .to_string()
            .contains("lies outside the state space X"),
        "{}",
        v["warnings"]
    );
    let out = d.join("init-run");
    run_in_process(cfg.to_str().unwrap(), &out);
    let s = common::summary(&out);
    let result = s["result"].as_str().unwrap();
    assert!(
        result.contains("the initial state [5.0, 0.0] lies outside the state space X"),
        "{result}"
    );
    assert_eq!(s["initial_state_winning"], false);
}

/// Negative numbers are values, not flags: `--from -1.0,-2.5` and `--hold-input -1` reach the
/// command (here a state outside X, which the closed loop reports), and `--seed -1` is refused
/// with what a seed is instead of clap's "unexpected argument".
#[test]
fn negative_numbers_are_read_as_values() {
    let d = tmp("negative");
    let out = d.join("vdp");
    run_in_process(&example("vanderpol-quick.toml"), &out);
    let o = ddabs(&[
        "simulate",
        out.to_str().unwrap(),
        "--from",
        "-1.0,-2.5",
        "--steps",
        "5",
        "--out",
        d.join("t.csv").to_str().unwrap(),
    ]);
    assert_ne!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        !stderr(&o).contains("unexpected argument"),
        "{}",
        stderr(&o)
    );
    let csv = std::fs::read_to_string(d.join("t.csv")).unwrap();
    assert!(
        csv.lines().nth(1).unwrap().starts_with("0,0,-1,-2.5"),
        "{csv}"
    );
    let o = ddabs(&["run", &example("vanderpol-quick.toml"), "--seed", "-1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("is not a seed"), "{}", stderr(&o));
}

/// `falsify` on a covering run: no epsilon (JSON `null`; the text does not print one), and its
/// fresh samples, every one of which must lie inside its bound, refute nothing.
#[test]
fn falsify_on_a_covering_run_has_no_epsilon() {
    let d = tmp("falsify-cover");
    let out = d.join("out");
    run_in_process(&example("dcdc-cover-quick.toml"), &out);
    let o = ddabs(&[
        "falsify",
        out.to_str().unwrap(),
        "--trials",
        "0",
        "--fresh",
        "20",
        "--json",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let rep: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(rep["epsilon"], serde_json::Value::Null, "{rep}");
    assert!(rep["pairs_checked"].as_u64().unwrap() > 0, "{rep}");
    assert_eq!(rep["rows_refuting"], 0, "{rep}");
    assert_eq!(rep["non_finite_successors"], 0, "{rep}");
    let o = ddabs(&[
        "falsify",
        out.to_str().unwrap(),
        "--trials",
        "0",
        "--fresh",
        "20",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("covering guarantee: no epsilon") && !stdout(&o).contains("epsilon ="),
        "{}",
        stdout(&o)
    );
}
