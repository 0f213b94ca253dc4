//! Multi-process tests: coordinator, workers and simulators as separate OS processes on loopback.

mod common;
use common::Tmp;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_ddabs")
}

fn example(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .join("examples")
        .join(name)
        .display()
        .to_string()
}

fn tmp(name: &str) -> Tmp {
    common::scratch("proc", name)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A child process killed when dropped, with its stdout and stderr in files (a pipe nobody reads
/// until the end could fill up and block the process).
struct Proc(Child, PathBuf);

/// These tests start many processes each; on a small machine running them all at once starves
/// the processes of CPU until their Zenoh sessions time out. They take turns instead.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str]) -> Proc {
    spawn_logging(args, "warn")
}

/// [`spawn`] with another `RUST_LOG`.
fn spawn_logging(args: &[&str], rust_log: &str) -> Proc {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let logs = std::env::temp_dir().join(format!("ddabs-proc-logs-{}", std::process::id()));
    std::fs::create_dir_all(&logs).unwrap();
    let base = logs.join(format!("{k}"));
    let out = std::fs::File::create(base.with_extension("out")).unwrap();
    let err = std::fs::File::create(base.with_extension("err")).unwrap();
    Proc(
        Command::new(bin())
            .args(args)
            .env("RUST_LOG", rust_log)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .expect("starting ddabs"),
        base,
    )
}

/// Waits until the process's log holds `line` (panics after `limit` or if it exits first).
fn wait_for_log(p: &mut Proc, line: &str, limit: Duration) {
    let start = Instant::now();
    while start.elapsed() < limit {
        let err = std::fs::read_to_string(p.1.with_extension("err")).unwrap_or_default();
        if err.contains(line) {
            return;
        }
        if let Some(st) = p.0.try_wait().unwrap() {
            panic!("the process exited ({st}) before logging {line:?}: {err}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("no {line:?} in the log after {limit:?}");
}

fn wait(p: &mut Proc, limit: Duration) -> Output {
    let start = Instant::now();
    while start.elapsed() < limit {
        if p.0.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    if p.0.try_wait().unwrap().is_none() {
        let _ = p.0.kill();
    }
    let status = p.0.wait().unwrap();
    Output {
        status,
        stdout: std::fs::read(p.1.with_extension("out")).unwrap_or_default(),
        stderr: std::fs::read(p.1.with_extension("err")).unwrap_or_default(),
    }
}

fn start_coordinator(cfg: &str, ep: &str, out: &Path) -> Proc {
    spawn(&[
        "coordinator",
        cfg,
        "--listen",
        ep,
        "--out",
        out.to_str().unwrap(),
    ])
}

fn assert_ok(o: &Output, who: &str) {
    assert!(
        o.status.success(),
        "{who}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn embedded(cfg: &str, dir: &Path) {
    let o = Command::new(bin())
        .args([
            "run",
            cfg,
            "--sim-on-bus",
            "--workers",
            "2",
            "--out",
            dir.to_str().unwrap(),
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn same_outputs(a: &Path, b: &Path) {
    for f in ["controller.scs", "abstraction.bin"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs"
        );
    }
    let strip = |p: &Path| {
        let mut v: serde_json::Value = common::summary(p);
        let o = v.as_object_mut().unwrap();
        o.remove("seconds");
        o.remove("workers");
        v
    };
    assert_eq!(
        strip(a),
        strip(b),
        "summary.json differs beyond seconds and workers"
    );
}

fn medium_config(dir: &Path) -> String {
    // dcdc on a 100 x 100 grid: long enough to kill a worker half-way
    let text = std::fs::read_to_string(example("dcdc-quick.toml"))
        .unwrap()
        .replace("eta = [0.05, 0.05]", "eta = [0.01, 0.01]");
    let p = dir.join("medium.toml");
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

#[test]
fn separate_processes_match_the_embedded_run() {
    let _turn = serial();
    let d = tmp("sep");
    let cfg = medium_config(&d);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let _w1 = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let _w2 = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let o = wait(&mut coord, Duration::from_secs(120));
    assert_ok(&o, "coordinator");
    let emb = d.join("embedded");
    embedded(&cfg, &emb);
    same_outputs(&out, &emb);
    let s: serde_json::Value = common::summary(&out);
    assert_eq!(
        s["workers"].as_object().unwrap().len(),
        2,
        "both workers should have worked: {}",
        s["workers"]
    );
}

#[test]
fn a_worker_killed_half_way_changes_nothing() {
    let _turn = serial();
    let d = tmp("kill");
    let cfg = medium_config(&d);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let mut victim = spawn(&["worker", "--connect", &ep, "--threads", "1", "--slots", "1"]);
    std::thread::sleep(Duration::from_millis(2500));
    assert!(
        coord.0.try_wait().unwrap().is_none(),
        "the run finished before the worker could be killed"
    );
    victim.0.kill().unwrap(); // SIGKILL
    let _ = victim.0.wait();
    let _rescuer = spawn(&["worker", "--connect", &ep, "--threads", "2"]);
    let o = wait(&mut coord, Duration::from_secs(300));
    assert_ok(&o, "coordinator");
    let emb = d.join("embedded");
    embedded(&cfg, &emb);
    same_outputs(&out, &emb);
    // the killed worker's file is cut short; what it completed still counts, once
    let rep = d.join("replay");
    let o = Command::new(bin())
        .args([
            "replay",
            out.join("recording").to_str().unwrap(),
            "--out",
            rep.to_str().unwrap(),
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert_ok(&o, "replay");
    for f in ["controller.scs", "abstraction.bin"] {
        assert_eq!(
            std::fs::read(out.join(f)).unwrap(),
            std::fs::read(rep.join(f)).unwrap(),
            "replayed {f} differs"
        );
    }
    let files = std::fs::read_dir(out.join("recording"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "mcap")
        })
        .count();
    assert_eq!(files, 2, "one recording file per worker");
}

fn run_with_sim(tag: &str, sims: &[&[&str]]) -> (Output, PathBuf, Tmp) {
    let d = tmp(tag);
    let cfg = example("dcdc-quick.toml");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("out");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let mut keep = Vec::new();
    for extra in sims {
        let mut args = vec!["sim", "dcdc", "--connect", ep.as_str(), "--threads", "1"];
        args.extend_from_slice(extra);
        keep.push(spawn_logging(&args, "info"));
    }
    // every simulator serves before the worker looks for one: otherwise a worker may meet a
    // faulty simulator alone and, rightly, stop the run
    for p in &mut keep {
        wait_for_log(p, "simulator serving", Duration::from_secs(60));
    }
    let _w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    (wait(&mut coord, Duration::from_secs(120)), out, d)
}

#[test]
fn a_simulator_answering_nan_makes_pairs_invalid_not_the_run() {
    let _turn = serial();
    let (o, out, _dir) = run_with_sim("nan", &[&["--fault", "nan"]]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value = common::summary(&out);
    assert!(
        s["non_finite_pairs"].as_u64().unwrap() > 0,
        "{}",
        s["pair_status"]
    );
    assert_eq!(s["pair_status"]["non-finite"], s["non_finite_pairs"]);
}

/// No data, no bound: a simulator answering NaN for everything used to give L = γ = 0 and exit 0.
#[test]
fn a_simulator_answering_nan_for_everything_stops_the_run_with_a_clear_error() {
    let _turn = serial();
    let (o, out, _dir) = run_with_sim("allnan", &[&["--fault", "all-nan"]]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("input 0")
            && e.contains("every one of the 1000 batches")
            && e.contains("non-finite"),
        "{e}"
    );
    assert!(!out.join("summary.json").exists(), "no result is written");
}

#[test]
fn a_simulator_answering_the_wrong_length_stops_the_run_with_a_clear_error() {
    let _turn = serial();
    let (o, out, _dir) = run_with_sim("short", &[&["--fault", "short"]]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("values") && e.contains("expected") && e.contains("input") && e.contains("sim-"),
        "{e}"
    );
    assert!(
        !out.join("summary.json").exists(),
        "nothing half-done may be presented as a result"
    );
}

#[test]
fn a_simulator_of_an_old_protocol_version_is_named() {
    let _turn = serial();
    let (o, out, _dir) = run_with_sim("old", &[&["--fault", "old-version"]]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("version 0") && e.contains("upgrade the simulator"),
        "{e}"
    );
    assert!(!out.join("summary.json").exists());
}

#[test]
fn a_bad_simulator_next_to_a_good_one_is_routed_around() {
    let _turn = serial();
    let (o, out, _dir) = run_with_sim("mixed", &[&["--fault", "short"], &[]]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let emb = out.parent().unwrap().join("embedded");
    embedded(&example("dcdc-quick.toml"), &emb);
    same_outputs(&out, &emb);
}

fn python_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .join("sim-adapters")
        .join("python")
}

#[test]
fn the_python_generator_matches_the_test_vectors() {
    let _turn = serial();
    // the same vectors as common/src/rng.rs, from the Python implementation of docs/protocol.md
    let o = Command::new(common::python())
        .current_dir(python_dir())
        .args([
            "-c",
            "import ddabs_protocol as p\n\
             k = p.key(42, 1, 7, 1, 0)\n\
             assert p.mix(0) == 0xE220A8397B1DCDAF\n\
             assert k == 0x571392CA9DB519A4, hex(k)\n\
             assert p.word(k, 0) == 0x6A8513E5B70A8A5D\n\
             assert p.point_in_box(k, [0.0, -1.0], [1.0, 1.0]) == [0.4160931049182556, -0.2741940348930354]\n",
        ])
        .output()
        .expect("running python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn the_python_simulator_serves_a_run_to_completion() {
    let _turn = serial();
    let d = tmp("python");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("out");
    let mut coord = start_coordinator(&example("pendulum.toml"), &ep, &out);
    let py = Command::new(common::python())
        .arg(python_dir().join("pendulum_sim.py"))
        .args(["--connect", &ep])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("running python");
    let _py = Proc(py, d.join("python"));
    let _w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let o = wait(&mut coord, Duration::from_secs(120));
    assert!(
        o.status.success(),
        "coordinator: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let s: serde_json::Value = common::summary(&out);
    assert_eq!(s["simulator"], "pendulum");
    assert_eq!(s["n_x"], 100);
    assert_eq!(s["n_u"], 3);
    let pairs = s["pair_status"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum::<u64>();
    assert_eq!(pairs, 300);
    assert!(s["valid_pairs"].as_u64().unwrap() > 0);
}

#[test]
fn a_simulator_lost_half_way_is_waited_for_and_the_run_goes_on() {
    let _turn = serial();
    let d = tmp("simloss");
    let cfg = medium_config(&d);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let mut sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let mut w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    std::thread::sleep(Duration::from_millis(2500));
    assert!(
        coord.0.try_wait().unwrap().is_none(),
        "the run finished before the simulator could be killed"
    );
    sim.0.kill().unwrap();
    let _ = sim.0.wait();
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        coord.0.try_wait().unwrap().is_none(),
        "the run must wait for a simulator"
    );
    let _sim2 = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "2"]);
    let o = wait(&mut coord, Duration::from_secs(300));
    assert_ok(&o, "coordinator");
    let _ = w.0.kill();
    let wo = wait(&mut w, Duration::from_secs(5));
    let wlog = String::from_utf8_lossy(&wo.stderr);
    assert!(
        wlog.contains("waiting for a simulator"),
        "the worker should say it waits: {wlog}"
    );
    let emb = d.join("embedded");
    embedded(&cfg, &emb);
    same_outputs(&out, &emb);
}

#[test]
fn two_runs_share_one_network_without_mixing() {
    let _turn = serial();
    let d = tmp("tworuns");
    let quick = example("dcdc-quick.toml");
    let other = d.join("other.toml");
    std::fs::write(
        &other,
        std::fs::read_to_string(&quick)
            .unwrap()
            .replace("seed = 1", "seed = 5"),
    )
    .unwrap();
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let (oa, ob) = (d.join("a"), d.join("b"));
    // a router of its own, so that neither run's end takes the network away from the other
    let _router = spawn(&["router", "--listen", &ep]);
    let mut ca = spawn(&[
        "coordinator",
        &quick,
        "--connect",
        &ep,
        "--out",
        oa.to_str().unwrap(),
    ]);
    let mut cb = spawn(&[
        "coordinator",
        other.to_str().unwrap(),
        "--connect",
        &ep,
        "--out",
        ob.to_str().unwrap(),
    ]);
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let _w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let a = wait(&mut ca, Duration::from_secs(120));
    let b = wait(&mut cb, Duration::from_secs(120));
    assert!(a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    assert!(b.status.success(), "{}", String::from_utf8_lossy(&b.stderr));
    let (ea, eb) = (d.join("ea"), d.join("eb"));
    embedded(&quick, &ea);
    embedded(other.to_str().unwrap(), &eb);
    same_outputs(&oa, &ea);
    same_outputs(&ob, &eb);
}

#[test]
fn a_closed_loop_through_a_simulator_on_the_bus_equals_the_built_in_one() {
    let _turn = serial();
    let d = tmp("simulate-bus");
    let run = d.join("run");
    let o = Command::new(bin())
        .args([
            "run",
            &example("dcdc-cover-disturbed.toml"),
            "--in-process",
            "--record",
            "none",
            "--out",
            run.to_str().unwrap(),
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _sim = spawn(&["sim", "dcdc", "--listen", &ep, "--threads", "1"]);
    let (a, b) = (d.join("local.csv"), d.join("bus.csv"));
    let args = |out: &Path| -> Vec<String> {
        [
            "simulate",
            run.to_str().unwrap(),
            "--from",
            "0.7,5.4",
            "--steps",
            "60",
            "--disturbance",
            "random",
            "--out",
            out.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let o = Command::new(bin()).args(args(&a)).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut bus_args = args(&b);
    bus_args.extend(["--connect".to_string(), ep.clone()]);
    let o = Command::new(bin()).args(&bus_args).output().unwrap();
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(
        std::fs::read_to_string(&a).unwrap(),
        std::fs::read_to_string(&b).unwrap(),
        "the bus simulator's trace differs from the built-in one's"
    );
}
