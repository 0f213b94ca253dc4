//! The `ddabs` binary as a user runs it.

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

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ddabs-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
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
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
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
    for k in ["seconds", "workers"] {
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
