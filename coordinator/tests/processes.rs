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

/// The test's turn, or `None` when `DDABS_FAST_TESTS=1` leaves the process tests out (a fast
/// subset while working, docs/testing.md; the README's command and CI never set it).
fn serial() -> Option<std::sync::MutexGuard<'static, ()>> {
    if std::env::var_os("DDABS_FAST_TESTS").is_some_and(|v| v == "1") {
        eprintln!("SKIPPED: DDABS_FAST_TESTS=1 leaves the process tests out");
        return None;
    }
    Some(SERIAL.lock().unwrap_or_else(|p| p.into_inner()))
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
        // the process's own working folder holds what it wrote by default (a worker's
        // recordings: up to half a gigabyte); kept for a look only when the test failed
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(self.1.with_extension("d"));
        }
    }
}

fn spawn(args: &[&str]) -> Proc {
    spawn_logging(args, "warn")
}

/// [`spawn`] with another `RUST_LOG`.
fn spawn_logging(args: &[&str], rust_log: &str) -> Proc {
    spawn_with(args, rust_log, None)
}

/// Starts `ddabs ARGS` with `RUST_LOG=rust_log` in the working directory `cwd` (default: a
/// fresh folder of its own).
fn spawn_with(args: &[&str], rust_log: &str, cwd: Option<&Path>) -> Proc {
    spawn_cmd(Command::new(bin()), args, rust_log, cwd)
}

/// [`spawn`] inside network namespace `ns`.
fn spawn_ns(ns: &str, args: &[&str]) -> Proc {
    spawn_cmd(common::net::Net::command(ns, bin()), args, "warn", None)
}

fn spawn_cmd(mut cmd: Command, args: &[&str], rust_log: &str, cwd: Option<&Path>) -> Proc {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let logs = std::env::temp_dir().join(format!("ddabs-proc-logs-{}", std::process::id()));
    std::fs::create_dir_all(&logs).unwrap();
    let base = logs.join(format!("{k}"));
    let out = std::fs::File::create(base.with_extension("out")).unwrap();
    let err = std::fs::File::create(base.with_extension("err")).unwrap();
    // each process in its own working directory (a worker's default recording folder is there)
    let cwd = cwd
        .map(Path::to_path_buf)
        .unwrap_or_else(|| base.with_extension("d"));
    std::fs::create_dir_all(&cwd).unwrap();
    Proc(
        cmd.current_dir(cwd)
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
    let killed = p.0.try_wait().unwrap().is_none();
    if killed {
        let _ = p.0.kill();
    }
    let status = p.0.wait().unwrap();
    let mut stderr = std::fs::read(p.1.with_extension("err")).unwrap_or_default();
    if killed {
        // said, so that a process that hung is not mistaken for one that failed quietly
        stderr.extend(format!("\n[the test killed it: still running after {limit:?}]").bytes());
    }
    Output {
        status,
        stdout: std::fs::read(p.1.with_extension("out")).unwrap_or_default(),
        stderr,
    }
}

/// Ctrl-C to `p` (a worker then closes its recording files) and what it printed.
fn interrupt(p: &mut Proc) -> Output {
    unsafe { libc::kill(p.0.id() as i32, libc::SIGINT) };
    wait(p, Duration::from_secs(30))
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

/// The outputs in `out` are those of the embedded run of `cfg` (made in `dir/embedded`).
fn same_as_embedded(dir: &Path, cfg: &str, out: &Path) {
    let emb = dir.join("embedded");
    embedded(cfg, &emb);
    same_outputs(out, &emb);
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
        o.remove("simulators");
        o.remove("audit");
        o.remove("resumed");
        v
    };
    assert_eq!(
        strip(a),
        strip(b),
        "summary.json differs beyond seconds, workers, simulators, audit and resumed"
    );
}

/// `dir/name`: examples/dcdc-quick.toml as `edit` changes it; returns its path.
fn quick_variant(dir: &Path, name: &str, edit: impl FnOnce(String) -> String) -> String {
    let text = edit(std::fs::read_to_string(example("dcdc-quick.toml")).unwrap());
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

fn medium_config(dir: &Path) -> String {
    // dcdc on a 100 x 100 grid: long enough to kill a worker half-way
    quick_variant(dir, "medium.toml", |t| {
        t.replace("eta = [0.05, 0.05]", "eta = [0.01, 0.01]")
    })
}

#[test]
fn separate_processes_match_the_embedded_run() {
    let Some(_turn) = serial() else { return };
    let d = tmp("sep");
    let cfg = medium_config(&d);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let _w1 = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let _w2 = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    // (the run ends by bringing the workers' 400 MB of samples into its folder)
    let o = wait(&mut coord, Duration::from_secs(300));
    assert_ok(&o, "coordinator");
    same_as_embedded(&d, &cfg, &out);
    let s: serde_json::Value = common::summary(&out);
    assert_eq!(
        s["workers"].as_object().unwrap().len(),
        2,
        "both workers should have worked: {}",
        s["workers"]
    );
    // the default audit ran (two workers) and found nothing; the embedded run had none to do
    let a = &s["audit"];
    assert!(
        a["tasks_audited"].as_u64().unwrap() >= 2 && a["mismatches"] == 0,
        "{a}"
    );
    let e = common::summary(&d.join("embedded"));
    assert!(
        e["audit"]["note"].as_str().unwrap().starts_with("skipped"),
        "{}",
        e["audit"]
    );
}

/// A simulator off by +0.002 next to an honest one used to change the controller silently; the
/// audit (a higher share than the default, so that the test is quick) compares tasks done
/// through both and stops the run, naming the task, both workers and both simulators.
#[test]
fn a_simulator_off_by_a_little_is_caught_by_the_audit() {
    let Some(_turn) = serial() else { return };
    let d = tmp("audit");
    let cfg = quick_variant(&d, "audited.toml", |t| t + "\n[run]\naudit = 0.2\n");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("out");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let mut honest = spawn_logging(&["sim", "dcdc", "--connect", &ep, "--threads", "1"], "info");
    let mut wrong = spawn_logging(
        &[
            "sim",
            "dcdc",
            "--connect",
            &ep,
            "--threads",
            "1",
            "--fault",
            "offset",
        ],
        "info",
    );
    for p in [&mut honest, &mut wrong] {
        wait_for_log(p, "simulator serving", Duration::from_secs(60));
    }
    let _w1 = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let _w2 = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let o = wait(&mut coord, Duration::from_secs(120));
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("audit: task")
            && e.contains("different results")
            && e.matches("sim-").count() >= 2,
        "{e}"
    );
    assert!(
        !out.join("summary.json").exists(),
        "no controller is written"
    );
    assert!(
        !out.join("controller.scs").exists(),
        "no controller is written"
    );
}

#[test]
fn a_worker_killed_half_way_changes_nothing() {
    let Some(_turn) = serial() else { return };
    let d = tmp("kill");
    let cfg = medium_config(&d);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    // the workers' own recording folder: a run's files go to <rec>/<run id>/
    let rec = d.join("worker-recordings");
    let rec_arg = rec.to_str().unwrap();
    let mut victim = spawn(&[
        "worker",
        "--connect",
        &ep,
        "--threads",
        "1",
        "--slots",
        "1",
        "--record-dir",
        rec_arg,
    ]);
    std::thread::sleep(Duration::from_millis(2500));
    assert!(
        coord.0.try_wait().unwrap().is_none(),
        "the run finished before the worker could be killed"
    );
    victim.0.kill().unwrap(); // SIGKILL
    let _ = victim.0.wait();
    let mut rescuer = spawn(&[
        "worker",
        "--connect",
        &ep,
        "--threads",
        "2",
        "--record-dir",
        rec_arg,
    ]);
    let o = wait(&mut coord, Duration::from_secs(300));
    assert_ok(&o, "coordinator");
    // Ctrl-C: the worker closes its recording files and exits
    let o = interrupt(&mut rescuer);
    assert_ok(&o, "rescuing worker");
    // as from workers on other machines: their files are copied into the run's recording
    let runs: Vec<_> = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(runs.len(), 1, "one folder per run: {runs:?}");
    for f in std::fs::read_dir(&runs[0]).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, out.join("recording").join(f.file_name().unwrap())).unwrap();
    }
    same_as_embedded(&d, &cfg, &out);
    // the killed worker's file is cut short; what it completed still counts, once. Copied by
    // hand (the run's end could not gather it from a dead worker), no digest vouches for it:
    // the replay needs --allow-unlisted and says so
    let rep = d.join("replay");
    let replay = |extra: &[&str]| {
        Command::new(bin())
            .args([
                "replay",
                out.join("recording").to_str().unwrap(),
                "--out",
                rep.to_str().unwrap(),
            ])
            .args(extra)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    };
    let o = replay(&[]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("--allow-unlisted"));
    let o = replay(&["--allow-unlisted"]);
    assert_ok(&o, "replay");
    assert_eq!(
        common::summary(&rep)["caveats"].as_array().unwrap().len(),
        1
    );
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

#[test]
fn a_coordinator_killed_half_way_is_resumed_with_identical_outputs() {
    let Some(_turn) = serial() else { return };
    let d = tmp("resume");
    let cfg = medium_config(&d);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let out_arg = out.to_str().unwrap();
    let rec = d.join("worker-recordings");
    let rec_arg = rec.to_str().unwrap();
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    // half-way without timing: a worker that stops after 60 of the run's 159 tasks, then the
    // coordinator waits for another one
    let mut first = spawn(&[
        "worker",
        "--connect",
        &ep,
        "--threads",
        "1",
        "--slots",
        "1",
        "--max-tasks",
        "60",
        "--record-dir",
        rec_arg,
    ]);
    let o = wait(&mut first, Duration::from_secs(300));
    assert_ok(&o, "worker stopping after 60 tasks");
    assert!(
        coord.0.try_wait().unwrap().is_none(),
        "the run finished with 60 tasks"
    );
    coord.0.kill().unwrap(); // SIGKILL
    let _ = coord.0.wait();
    let run_before = std::fs::read_to_string(out.join("recording/manifest.json")).unwrap();
    // a resume under another seed or configuration is refused, naming what differs
    let o = Command::new(bin())
        .args(["coordinator", &cfg, "--listen", &ep, "--out", out_arg])
        .args(["--resume", "--seed", "7"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("the seed (1 in the journal, 7 now)"), "{err}");
    let mut coord = spawn(&[
        "coordinator",
        &cfg,
        "--listen",
        &ep,
        "--out",
        out_arg,
        "--resume",
    ]);
    let mut second = spawn(&[
        "worker",
        "--connect",
        &ep,
        "--threads",
        "2",
        "--record-dir",
        rec_arg,
    ]);
    let o = wait(&mut coord, Duration::from_secs(300));
    assert_ok(&o, "resumed coordinator");
    assert_ok(&interrupt(&mut second), "second worker");
    let s = common::summary(&out);
    let resumed = &s["resumed"];
    let tasks = resumed["tasks"].as_u64().unwrap();
    // 60 done; the audit may hold a first result that died with the coordinator
    assert!((50..=60).contains(&tasks), "{resumed}");
    assert!(
        resumed["simulations_saved"].as_u64().unwrap() > 400_000,
        "{resumed}"
    );
    // the same run: same id, one folder of worker files
    let run_id = |m: &str| {
        let v: serde_json::Value = serde_json::from_str(m).unwrap();
        v["run"].as_str().unwrap().to_string()
    };
    let run_after = std::fs::read_to_string(out.join("recording/manifest.json")).unwrap();
    assert_eq!(run_id(&run_before), run_id(&run_after));
    assert_eq!(std::fs::read_dir(&rec).unwrap().count(), 1);
    // outputs and simulations_done are those of an undisturbed run
    same_as_embedded(&d, &cfg, &out);
    assert_eq!(
        s["simulations_done"],
        common::summary(&d.join("embedded"))["simulations_done"]
    );
}

/// Resume after resume: the coordinator is killed ten times, in both phases, and resumed each
/// time (a second `--resume` used to fail about one time in three: a worker waiting for a
/// simulator just after the coordinator restarted took the run for gone and sent a fatal
/// failure). Each round's worker starts before its coordinator, does two or three tasks
/// (`--max-tasks`, no timing) and stops; the simulator lives through every restart. The outputs
/// are the undisturbed run's.
#[test]
fn a_coordinator_killed_ten_times_in_both_phases_is_resumed_with_identical_outputs() {
    let Some(_turn) = serial() else { return };
    let d = tmp("resume-ten");
    // 18 Lipschitz tasks, then 4 bounds tasks
    let cfg = quick_variant(&d, "resume.toml", |t| {
        t.replace("batches = 1000", "batches = 450")
    });
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let out_arg = out.to_str().unwrap();
    let coordinator = |resume: bool| {
        let mut args = vec![
            "coordinator",
            cfg.as_str(),
            "--listen",
            &ep,
            "--out",
            out_arg,
        ];
        args.extend(["--record", "none"]);
        if resume {
            args.push("--resume");
        }
        spawn(&args)
    };
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let mut phases = std::collections::BTreeSet::new();
    for (round, tasks) in [2, 2, 2, 2, 2, 2, 2, 2, 3, 1].iter().enumerate() {
        let n = tasks.to_string();
        let mut w = spawn(&[
            "worker",
            "--connect",
            &ep,
            "--threads",
            "1",
            "--slots",
            "1",
            "--max-tasks",
            &n,
        ]);
        let mut coord = coordinator(round > 0);
        let o = wait(&mut w, Duration::from_secs(300));
        assert_ok(&o, &format!("round {round}: the worker of {tasks} tasks"));
        assert!(
            coord.0.try_wait().unwrap().is_none(),
            "round {round}: the run ended early ({})",
            String::from_utf8_lossy(&wait(&mut coord, Duration::ZERO).stderr)
        );
        coord.0.kill().unwrap(); // SIGKILL
        let _ = coord.0.wait();
        let j = ddabs_coordinator::bus::journal::Journal::read(&out).unwrap();
        eprintln!("round {round}: {} results journaled", j.results.len());
        assert!(!j.finished, "round {round}: the run finished");
        phases.extend(j.results.values().map(|r| r.revision));
    }
    assert!(
        phases.len() >= 2,
        "killed in the phases of revisions {phases:?} only"
    );
    let mut coord = coordinator(true);
    let mut w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let o = wait(&mut coord, Duration::from_secs(300));
    assert_ok(&o, "the last resumed coordinator");
    assert_ok(&interrupt(&mut w), "the last worker");
    let s = common::summary(&out);
    assert!(
        s["resumed"]["tasks"].as_u64().unwrap() >= 15,
        "{}",
        s["resumed"]
    );
    same_as_embedded(&d, &cfg, &out);
}

/// A simulator that takes requests and never answers is set aside after three missed deadlines
/// (derived from the other simulator's measured rate, at least 5 s each), and the run goes on
/// with the other one; it used to cost 60 s per request, again and again.
#[test]
fn a_hanging_simulator_is_set_aside_and_the_run_goes_on() {
    let Some(_turn) = serial() else { return };
    let d = tmp("hang");
    // about 30 s of simulation on one thread (1 µs per successor): longer than three deadlines
    let cfg = quick_variant(&d, "hang.toml", |t| {
        t.replace("eta = [0.05, 0.05]", "eta = [0.01, 0.01]")
            .replace("[system]\n", "[system]\noptions = { cost_us = 1 }\n")
    });
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let _good = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let _hung = spawn(&[
        "sim",
        "dcdc",
        "--connect",
        &ep,
        "--threads",
        "1",
        "--fault",
        "hang",
    ]);
    let mut w = spawn(&["worker", "--connect", &ep, "--threads", "1", "--slots", "2"]);
    let o = wait(&mut coord, Duration::from_secs(600));
    assert_ok(&o, "coordinator");
    let wo = interrupt(&mut w);
    let wlog = String::from_utf8_lossy(&wo.stderr);
    assert!(
        wlog.contains("missed 3 deadlines in a row") && wlog.contains("set aside for this run"),
        "the worker should set the hanging simulator aside: {wlog}"
    );
    // busy with tasks that wait for a simulator, it does not claim to wait for a coordinator
    // (it may once the run is over)
    let set_aside = wlog.find("set aside for this run").unwrap();
    assert!(
        wlog.find("still waiting for a coordinator")
            .is_none_or(|w| w > set_aside),
        "a busy worker said it waits for a coordinator: {wlog}"
    );
    let s = common::summary(&out);
    assert_eq!(
        s["simulators"].as_object().unwrap().len(),
        1,
        "every result came through the simulator that answers: {}",
        s["simulators"]
    );
    same_as_embedded(&d, &cfg, &out);
}

/// The network the tests build, or why not (said on stderr: the test is skipped, not passed
/// silently).
fn real_network(tag: &str, hosts: usize, coordinator_port: u16) -> Option<common::net::Net> {
    match common::net::Net::new(tag, hosts, free_port(), coordinator_port) {
        Ok(n) => Some(n),
        Err(why) => {
            // straight to the process's stderr: the test harness hides what a passing test
            // prints with eprintln!
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {tag}: no real network on this machine ({why})"
            );
            None
        }
    }
}

/// `ddabs ROLE ...` with one thread on host `ns`, connected to `ep` (and `extra`).
fn spawn_role_ns(ns: &str, role: &[&str], ep: &str, extra: &[&str]) -> Proc {
    let mut args: Vec<&str> = role.to_vec();
    // the hosts reach each other over plain TCP off loopback: allowed, on this test network
    args.extend(["--connect", ep, "--threads", "1", "--insecure-tcp"]);
    args.extend(extra);
    spawn_ns(ns, &args)
}

/// Coordinator, worker and simulator on three hosts (network namespaces) joined by links of
/// 100 Mbit/s with 1 % packet loss and 20 ms of delay each way: the outputs are loopback's.
#[test]
fn over_a_lossy_slow_network_the_outputs_are_those_of_loopback() {
    let Some(_turn) = serial() else { return };
    let port = free_port();
    let Some(net) = real_network("lossy", 2, port) else {
        return;
    };
    let d = tmp("lossy");
    let cfg = example("dcdc-quick.toml");
    let out = d.join("bus");
    let mut coord = spawn_ns(
        &net.hub,
        &[
            "coordinator",
            &cfg,
            "--listen",
            &format!("tcp/127.0.0.1:{port}"),
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let _w = spawn_role_ns(&net.hosts[0], &["worker"], &net.endpoint(0), &[]);
    let _s = spawn_role_ns(&net.hosts[1], &["sim", "dcdc"], &net.endpoint(1), &[]);
    assert_ok(&wait(&mut coord, Duration::from_secs(600)), "coordinator");
    let s = common::summary(&out);
    assert!(
        s["simulators"]
            .as_object()
            .unwrap()
            .keys()
            .all(|k| k.starts_with("sim-")),
        "every successor came across the network from the simulator host: {}",
        s["simulators"]
    );
    same_as_embedded(&d, &cfg, &out);
}

/// A worker's and a simulator's traffic cut for three times the Zenoh lease (2 s in this test)
/// and restored: their sessions drop, they re-join, are used again, and the run finishes with
/// the outputs of an undisturbed one.
#[test]
fn a_worker_and_a_simulator_cut_off_longer_than_the_lease_rejoin() {
    let Some(_turn) = serial() else { return };
    let port = free_port();
    let Some(net) = real_network("rejoin", 2, port) else {
        return;
    };
    let d = tmp("rejoin");
    // 50 x 50 cells: about 110 tasks, the first 40 of the estimation
    let cfg = quick_variant(&d, "rejoin.toml", |t| {
        t.replace("eta = [0.05, 0.05]", "eta = [0.02, 0.02]")
    });
    let zc = d.join("short-lease.json5");
    std::fs::write(
        &zc,
        "{ transport: { link: { tx: { lease: 2000, keep_alive: 4 } } } }\n",
    )
    .unwrap();
    let zc = zc.to_str().unwrap();
    let out = d.join("bus");
    let mut coord = spawn_ns(
        &net.hub,
        &[
            "coordinator",
            &cfg,
            "--listen",
            &format!("tcp/127.0.0.1:{port}"),
            "--zenoh-config",
            zc,
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let zenoh = ["--zenoh-config", zc];
    let mut w = spawn_role_ns(&net.hosts[0], &["worker"], &net.endpoint(0), &zenoh);
    let _s = spawn_role_ns(&net.hosts[1], &["sim", "dcdc"], &net.endpoint(1), &zenoh);
    // part of the run done (the journal says how much), then the cut
    let results = || {
        ddabs_coordinator::bus::journal::Journal::read(&out)
            .map(|c| c.results.len())
            .unwrap_or(0)
    };
    let start = Instant::now();
    while results() < 45 {
        assert!(start.elapsed() < Duration::from_secs(300), "no progress");
        assert!(
            coord.0.try_wait().unwrap().is_none(),
            "the coordinator ended"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    net.cut(0, true);
    net.cut(1, true);
    std::thread::sleep(Duration::from_secs(6));
    assert!(
        coord.0.try_wait().unwrap().is_none(),
        "the run finished in spite of the cut"
    );
    net.cut(0, false);
    net.cut(1, false);
    assert_ok(&wait(&mut coord, Duration::from_secs(600)), "coordinator");
    let wo = interrupt(&mut w);
    let clog = std::fs::read_to_string(coord.1.with_extension("err")).unwrap_or_default();
    // (`worker lost` when it held tasks at that moment)
    assert!(
        clog.contains("worker lost") || clog.contains("no worker is connected"),
        "the cut should have cost the worker its session: {clog}\nworker: {}",
        String::from_utf8_lossy(&wo.stderr)
    );
    same_as_embedded(&d, &cfg, &out);
}

/// Benchmark (not a test; `cargo test --release -p ddabs-coordinator --test processes --
/// --ignored --nocapture benchmark_dcdc_with_the_simulator_across_the_link`): examples/dcdc.toml
/// with coordinator and worker on one host and the simulator on another, across a link of
/// 100 Mbit/s, 1 % loss and 20 ms each way; prints the summary's seconds (docs/benchmarks.md).
#[test]
#[ignore = "a benchmark of several minutes"]
fn benchmark_dcdc_with_the_simulator_across_the_link() {
    let port = free_port();
    let net = real_network("bench", 1, port).expect("a real network");
    let d = tmp("netbench");
    let out = d.join("bus");
    let t0 = Instant::now();
    let mut coord = spawn_ns(
        &net.hub,
        &[
            "coordinator",
            &example("dcdc.toml"),
            "--listen",
            &format!("tcp/127.0.0.1:{port}"),
            "--out",
            out.to_str().unwrap(),
            "--record",
            "none",
        ],
    );
    let local = format!("tcp/127.0.0.1:{port}");
    let _w = spawn_role_ns(&net.hub, &["worker"], &local, &[]);
    let _s = spawn_role_ns(&net.hosts[0], &["sim", "dcdc"], &net.endpoint(0), &[]);
    assert_ok(&wait(&mut coord, Duration::from_secs(3600)), "coordinator");
    let s = common::summary(&out);
    println!(
        "wall {:.1} s, seconds {}, simulations {}",
        t0.elapsed().as_secs_f64(),
        s["seconds"],
        s["simulations_done"]
    );
}

/// `ddabs worker --in-process-sim dcdc` needs no simulator on the bus, and gives the same outputs.
#[test]
fn a_worker_with_the_simulator_inside_needs_none_on_the_bus() {
    let Some(_turn) = serial() else { return };
    let d = tmp("insim");
    let cfg = example("dcdc-quick.toml");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let _w = spawn(&[
        "worker",
        "--connect",
        &ep,
        "--threads",
        "1",
        "--in-process-sim",
        "dcdc",
    ]);
    assert_ok(&wait(&mut coord, Duration::from_secs(300)), "coordinator");
    let s = common::summary(&out);
    let sims: Vec<&String> = s["simulators"].as_object().unwrap().keys().collect();
    assert!(
        sims.len() == 1 && sims[0].starts_with("in-process:worker-"),
        "{sims:?}"
    );
    same_as_embedded(&d, &cfg, &out);
}

fn run_with_sim(tag: &str, sims: &[&[&str]]) -> (Output, PathBuf, Tmp) {
    run_config_with_sim(tag, |_| example("dcdc-quick.toml"), sims)
}

/// A coordinator on the configuration `cfg` writes (into the test's folder), the simulators
/// `sims` (extra arguments of `ddabs sim dcdc`) and one worker.
fn run_config_with_sim(
    tag: &str,
    cfg: impl FnOnce(&Path) -> String,
    sims: &[&[&str]],
) -> (Output, PathBuf, Tmp) {
    let d = tmp(tag);
    let cfg = cfg(&d);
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
    let Some(_turn) = serial() else { return };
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
    let Some(_turn) = serial() else { return };
    let (o, out, _dir) = run_with_sim("allnan", &[&["--fault", "all-nan"]]);
    assert_stops_with(
        &o,
        &out,
        &["input 0", "every one of the 1000 batches", "non-finite"],
    );
}

/// The run failed (exit 1) with every one of `needles` in its error, and wrote no result.
fn assert_stops_with(o: &Output, out: &Path, needles: &[&str]) {
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(needles.iter().all(|n| e.contains(n)), "{needles:?} in {e}");
    assert!(!out.join("summary.json").exists(), "no result is written");
}

/// The same with L given, so that the first data are the pairs' samples: an input none of whose
/// pairs has a finite successor stops the run (it used to end as "no controller", exit 0).
#[test]
fn a_simulator_answering_nan_for_every_sample_stops_the_run_at_the_bounds() {
    let Some(_turn) = serial() else { return };
    let given_l = |d: &Path| {
        quick_variant(d, "given-l.toml", |t| {
            t.replace("# value = 1.1 ", "value = 1.1 ")
        })
    };
    let (o, out, _dir) = run_config_with_sim("allnan-bounds", given_l, &[&["--fault", "all-nan"]]);
    assert_stops_with(
        &o,
        &out,
        &["input 0", "every one of the 400 pairs", "non-finite"],
    );
}

#[test]
fn a_simulator_answering_the_wrong_length_stops_the_run_with_a_clear_error() {
    let Some(_turn) = serial() else { return };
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
    let Some(_turn) = serial() else { return };
    let (o, out, _dir) = run_with_sim("old", &[&["--fault", "old-version"]]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("version 0") && e.contains("upgrade the simulator"),
        "{e}"
    );
    assert!(!out.join("summary.json").exists());
    // ddabs plan through such a simulator names itself, not another command
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _sim = faulty_dcdc_sim(&ep, "old-version");
    let plan = ddabs_output(&["plan", &example("dcdc-quick.toml"), "--connect", &ep]);
    assert_eq!(plan.0, Some(1), "{}", plan.2);
    assert!(
        plan.2.contains("this ddabs plan speaks version")
            && plan.2.contains("upgrade the simulator"),
        "{}",
        plan.2
    );
}

#[test]
fn a_bad_simulator_next_to_a_good_one_is_routed_around() {
    let Some(_turn) = serial() else { return };
    let (o, out, _dir) = run_with_sim("mixed", &[&["--fault", "short"], &[]]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let emb = out.parent().unwrap().join("embedded");
    embedded(&example("dcdc-quick.toml"), &emb);
    same_outputs(&out, &emb);
}

/// dcdc-quick with another τ and integration steps than the model's defaults (0.5, 5).
fn dcdc_tau_04(dir: &Path) -> String {
    quick_variant(dir, "tau04.toml", |t| {
        t.replace(
            "simulator = \"dcdc\"",
            "simulator = \"dcdc\"\ntau = 0.4\noptions = { steps = 50 }",
        )
    })
}

/// `ddabs sim dcdc` serves the τ and options the run asks for (it used to answer with its own
/// defaults, and the run wrote the τ = 0.5 abstraction under a summary saying 0.4).
#[test]
fn a_simulator_serves_the_runs_tau_and_options() {
    let Some(_turn) = serial() else { return };
    let (o, out, d) = run_config_with_sim("tau-served", dcdc_tau_04, &[&[]]);
    assert_ok(&o, "coordinator");
    let local = d.join("in-process");
    let o = Command::new(bin())
        .args(["run", &dcdc_tau_04(&d), "--in-process", "--out"])
        .arg(&local)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert_ok(&o, "in-process run");
    same_outputs(&out, &local);
    // and the τ matters: the default τ gives another abstraction
    let default = d.join("default");
    let o = Command::new(bin())
        .args(["run", &example("dcdc-quick.toml"), "--in-process", "--out"])
        .arg(&default)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert_ok(&o, "default run");
    assert_ne!(
        std::fs::read(out.join("abstraction.bin")).unwrap(),
        std::fs::read(default.join("abstraction.bin")).unwrap()
    );
}

/// A simulator pinned to another τ is refused at the `Info` handshake, naming both values; with
/// no other simulator the run stops with that error.
#[test]
fn a_simulator_of_another_tau_is_refused_naming_both_values() {
    let Some(_turn) = serial() else { return };
    let (o, out, _d) = run_config_with_sim(
        "tau-pinned",
        dcdc_tau_04,
        &[&["--tau", "0.5", "--options", "{ steps = 50 }"]],
    );
    assert_stops_with(&o, &out, &["tau = 0.5", "tau = 0.4", "sim-"]);
    // options are checked the same way
    let (o, out, _d) = run_config_with_sim(
        "options-pinned",
        dcdc_tau_04,
        &[&["--options", "{ steps = 5 }"]],
    );
    assert_stops_with(&o, &out, &["{ steps = 5 }", "{ steps = 50 }"]);
}

/// Requests spread over every live simulator of the model (the second one used to do nothing):
/// with two simulators and one worker both serve, and the outputs are the same.
#[test]
fn two_simulators_both_serve_a_run() {
    let Some(_turn) = serial() else { return };
    let (o, out, d) = run_with_sim("two-sims", &[&[], &[]]);
    assert_ok(&o, "coordinator");
    let s = common::summary(&out);
    let sims = s["simulators"].as_object().unwrap();
    let counts: Vec<u64> = sims.values().map(|n| n.as_u64().unwrap()).collect();
    // a simulator never asked is asked first, so both serve whatever the timing; the rest is
    // shared by measured rates, which depend on the machine's load (a share asserted here
    // failed once on a loaded machine: 1 of 44 tasks), so only "both serve" is the property,
    // and the outputs must not depend on who served what
    assert!(
        counts.len() == 2 && counts.iter().all(|&c| c >= 1),
        "each simulator should serve at least one task: {sims:?}"
    );
    same_as_embedded(&d, &example("dcdc-quick.toml"), &out);
}

/// Waiting is not silent: a worker (and a run) that connects to an endpoint nobody listens on
/// says so, naming the endpoint (it used to wait for ever without a line).
#[test]
fn connecting_to_nobody_says_so() {
    let Some(_turn) = serial() else { return };
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut w = spawn(&["worker", "--connect", &ep]);
    wait_for_log(
        &mut w,
        &format!("still connecting to {ep}"),
        Duration::from_secs(60),
    );
    let d = tmp("nobody");
    let out = d.join("out");
    let mut r = spawn(&[
        "run",
        &example("dcdc-quick.toml"),
        "--connect",
        &ep,
        "--out",
        out.to_str().unwrap(),
    ]);
    wait_for_log(
        &mut r,
        &format!("still connecting to {ep}"),
        Duration::from_secs(60),
    );
}

/// `--connect-timeout` makes a node give up, with exit 1 and what it waited for: the endpoint,
/// a coordinator, a worker.
#[test]
fn connect_timeout_gives_up_naming_what_was_missing() {
    let Some(_turn) = serial() else { return };
    let gives_up = |p: &mut Proc, needle: &str| {
        let o = wait(p, Duration::from_secs(120));
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(needle), "{needle:?} not in: {err}");
    };
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut w = spawn(&["worker", "--connect", &ep, "--connect-timeout", "2"]);
    gives_up(&mut w, &format!("could not connect to {ep} within 2 s"));
    // a router with nobody else: the worker waits for a coordinator, the coordinator for a worker
    let _router = spawn(&["router", "--listen", &ep]);
    let mut w = spawn(&["worker", "--connect", &ep, "--connect-timeout", "4"]);
    gives_up(
        &mut w,
        &format!("gave up waiting for a coordinator (a run to serve) on {ep}"),
    );
    let d = tmp("patience");
    let mut c = spawn(&[
        "coordinator",
        &example("dcdc-quick.toml"),
        "--connect",
        &ep,
        "--out",
        d.join("out").to_str().unwrap(),
        "--connect-timeout",
        "5",
    ]);
    gives_up(
        &mut c,
        "gave up waiting for a worker (`ddabs worker --connect",
    );
}

fn python_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .join("sim-adapters")
        .join("python")
}

/// The Python package's own tests (sim-adapters/python/tests): the sample generator against the
/// test vectors of common/src/rng.rs, and every answer and refusal of its server.
#[test]
fn the_python_package_passes_its_tests() {
    let o = Command::new(common::python())
        .current_dir(python_dir())
        .args(["-m", "unittest", "discover", "-s", "tests", "-v"])
        .output()
        .expect("running python");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("Ran 8 tests") && err.contains("OK"), "{err}");
}

/// `pip install ./sim-adapters/python` installs the package (from a copy, so the checkout gets
/// no build folder), and the installed one imports and answers.
#[test]
fn the_python_package_installs_with_pip() {
    let d = tmp("pip");
    let src = d.join("src");
    for f in [
        "pyproject.toml",
        "README.md",
        "ddabs_sim/__init__.py",
        "ddabs_sim/protocol.py",
    ] {
        std::fs::create_dir_all(src.join(f).parent().unwrap()).unwrap();
        std::fs::copy(python_dir().join(f), src.join(f)).unwrap();
    }
    let target = d.join("site");
    let o = Command::new(common::python())
        .args(["-m", "pip", "install", "-q", "--no-deps", "--target"])
        .arg(&target)
        .arg(&src)
        .output()
        .expect("running pip");
    assert!(
        o.status.success(),
        "pip: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = Command::new(common::python())
        .current_dir(&d)
        .env("PYTHONPATH", &target)
        .args([
            "-c",
            "import sys, ddabs_sim\n\
             assert ddabs_sim.__file__.startswith(sys.argv[1]), ddabs_sim.__file__\n\
             s = ddabs_sim.Server(lambda x, u, w: x, 'm', 1, 0, 0, 0.5)\n\
             r = s.answer(b'\\x04\\x00\\x00\\x00')\n\
             assert b'shorter' in r or b'message too short' in r, r\n\
             print('installed', ddabs_sim.PROTOCOL_VERSION)\n",
        ])
        .arg(&target)
        .output()
        .expect("running python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        String::from_utf8_lossy(&o.stdout).trim(),
        format!("installed {}", ddabs_common::protocol::PROTOCOL_VERSION)
    );
    // and the source tree is as it was: no build/, no *.egg-info
    let mut left: Vec<String> = std::fs::read_dir(&src)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(
        left,
        ["README.md", "ddabs_sim", "pyproject.toml"],
        "pip wrote into the sources"
    );
}

#[test]
fn the_python_simulator_serves_a_run_to_completion() {
    let Some(_turn) = serial() else { return };
    let d = tmp("python");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("out");
    let mut coord = start_coordinator(&example("pendulum.toml"), &ep, &out);
    let py = Command::new(common::python())
        .arg(python_dir().join("examples").join("pendulum_sim.py"))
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

/// `ddabs sim dcdc --fault FAULT` listening on `ep`, once it serves.
fn faulty_dcdc_sim(ep: &str, fault: &str) -> Proc {
    let mut sim = spawn_logging(
        &[
            "sim",
            "dcdc",
            "--listen",
            ep,
            "--threads",
            "1",
            "--fault",
            fault,
        ],
        "info",
    );
    wait_for_log(&mut sim, "simulator serving", Duration::from_secs(60));
    sim
}

/// Runs `ddabs sim-check ARGS` to completion.
fn sim_check(args: &[&str]) -> Output {
    let mut p = spawn(&[&["sim-check"], args].concat());
    wait(&mut p, Duration::from_secs(180))
}

/// [`sim_check`] that must pass: its standard output.
fn sim_check_passes(args: &[&str]) -> String {
    let o = sim_check(args);
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    stdout
}

#[test]
fn sim_check_passes_the_built_in_and_the_python_simulators_and_finds_a_short_reply() {
    let Some(_turn) = serial() else { return };
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _router = spawn(&["router", "--listen", &ep]);
    let good = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let stdout = sim_check_passes(&[
        "--connect",
        &ep,
        "--model",
        "dcdc",
        "--large",
        "20000",
        "--json",
    ]);
    let reports: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let checks = reports[0]["checks"].as_array().unwrap();
    // every request kind, with and without disturbance (dcdc has n_w = 2), and the refusals
    assert!(checks.len() >= 15, "{stdout}");
    assert!(checks.iter().all(|c| c["ok"] == true), "{stdout}");
    drop(good);
    // one value too few in every reply: found, exit code 3
    let _short = spawn(&[
        "sim",
        "dcdc",
        "--connect",
        &ep,
        "--threads",
        "1",
        "--fault",
        "short",
    ]);
    let o = sim_check(&["--connect", &ep, "--model", "dcdc", "--large", "2000"]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(3), "{stdout}");
    assert!(
        stdout.contains("FAIL Points: 9 values for 5 points"),
        "{stdout}"
    );
    // the Python reference simulator, written from docs/protocol.md
    let py = Command::new(common::python())
        .arg(python_dir().join("examples").join("pendulum_sim.py"))
        .args(["--connect", &ep])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("running python");
    let _py = Proc(py, tmp("simcheck-py").join("python"));
    let stdout = sim_check_passes(&[
        "--connect",
        &ep,
        "--model",
        "pendulum",
        "--tau",
        "0.1",
        "--large",
        "5000",
    ]);
    assert!(stdout.contains("Keyed without disturbance"), "{stdout}");
    drop(_py);
    // the same simulator breaking one rule of the document at a time (the package's test hook):
    // sim-check fails on the check of that rule, and names the rule's section
    for (fault, fails) in [
        (
            "ignore-tau",
            "FAIL Points with another tau, which it does not serve, is refused",
        ),
        (
            "lo-above-hi",
            "FAIL refuses a keyed block whose lo is above its hi",
        ),
        (
            "mixed",
            "FAIL refuses keyed blocks of two sample dimensions in one request",
        ),
        ("non-finite", "FAIL refuses Points with a non-finite state"),
        ("trailing", "FAIL refuses a request with a trailing byte"),
        (
            "wildcard",
            "FAIL answers a query under a wildcard key with an error reply",
        ),
    ] {
        let py = Command::new(common::python())
            .arg(python_dir().join("examples").join("pendulum_sim.py"))
            .args(["--connect", &ep])
            .env("DDABS_SIM_FAULT", fault)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("running python");
        let _py = Proc(py, tmp(&format!("simcheck-py-{fault}")).join("python"));
        let o = sim_check(&[
            "--connect",
            &ep,
            "--model",
            "pendulum",
            "--tau",
            "0.1",
            "--large",
            "500",
        ]);
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert_eq!(o.status.code(), Some(3), "{fault}: {stdout}");
        assert!(stdout.contains(fails), "{fault}: {stdout}");
        let failed: Vec<&str> = stdout.lines().filter(|l| l.contains("FAIL")).collect();
        assert!(
            failed.iter().all(|l| l.contains("[docs/protocol.md, ")),
            "{fault}: {stdout}"
        );
        // only the broken rule's checks fail
        let rule = |l: &str| {
            l.rsplit("[docs/protocol.md, ")
                .next()
                .unwrap_or("")
                .to_string()
        };
        let rules: std::collections::BTreeSet<String> = failed.iter().map(|l| rule(l)).collect();
        assert_eq!(rules.len(), 1, "{fault}: {stdout}");
    }
    // a model nobody serves: an error (exit 1) naming it, after the wait
    let o = sim_check(&[
        "--connect",
        &ep,
        "--model",
        "nobody",
        "--tau",
        "1",
        "--wait",
        "1",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no simulator of model `nobody`"));
}

/// Runs `ddabs ARGS` to completion: (exit code, stdout, stderr).
/// `ddabs run CONFIG --in-process --record none --out OUT`, which must succeed.
fn in_process_run(cfg: &str, out: &Path) {
    let o = ddabs_output(&[
        "run",
        cfg,
        "--out",
        out.to_str().unwrap(),
        "--in-process",
        "--record",
        "none",
    ]);
    assert_eq!(o.0, Some(0), "{}", o.2);
}

/// The Reference FMU StateSpace built into `dir` (by `ddabs reference-fmu`); its path.
fn statespace_fmu(dir: &Path) -> String {
    let fmu = dir.join("StateSpace.fmu").display().to_string();
    let built = ddabs_output(&["reference-fmu", "StateSpace", "--out", &fmu]);
    assert_eq!(built.0, Some(0), "{}", built.2);
    fmu
}

fn ddabs_output(args: &[&str]) -> (Option<i32>, String, String) {
    let mut p = spawn(args);
    let o = wait(&mut p, Duration::from_secs(300));
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn plan_and_falsify_through_a_simulator_on_the_bus_equal_the_built_in_ones() {
    let Some(_turn) = serial() else { return };
    let d = tmp("plan-bus");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _sim = spawn(&["sim", "power3a3m", "--listen", &ep, "--threads", "1"]);
    // the plan's estimation (Algorithm 2, and the covering guarantee's M) over the bus
    for cfg in ["power3a3m-quick.toml", "power3a3m-cover-quick.toml"] {
        let cfg = example(cfg);
        let here = ddabs_output(&["plan", &cfg, "--json"]);
        let bus = ddabs_output(&["plan", &cfg, "--json", "--connect", &ep]);
        assert_eq!(here.0, Some(0), "{}", here.2);
        assert_eq!(bus.0, Some(0), "{}", bus.2);
        assert_eq!(here.1, bus.1, "{cfg}: the plan over the bus differs");
    }
    // falsify: the closed loops through the simulator on the bus check the same
    let out = d.join("run");
    let out_s = out.display().to_string();
    in_process_run(&example("power3a3m-cover-quick.toml"), &out);
    let args = [
        "falsify", &out_s, "--trials", "20", "--fresh", "0", "--json",
    ];
    let here = ddabs_output(&args);
    let bus = ddabs_output(&[&args[..], &["--connect", &ep]].concat());
    assert_eq!(here.0, Some(0), "{}", here.2);
    assert_eq!(bus.0, Some(0), "{}", bus.2);
    let rep: serde_json::Value = serde_json::from_str(&bus.1).unwrap();
    assert_eq!(rep["trials"], 20, "{}", bus.1);
    assert_eq!(here.1, bus.1);
    // a model that is not built in needs the bus when its plan simulates, and says so; with
    // its constants given (the pendulum's L) it needs none
    let none = ddabs_output(&["plan", &example("statespace-fmu.toml")]);
    assert_eq!(none.0, Some(1));
    assert!(
        none.2.contains("give --connect ENDPOINT") && none.2.contains("ddabs router --listen"),
        "{}",
        none.2
    );
    let given = ddabs_output(&["plan", &example("pendulum.toml"), "--json"]);
    assert_eq!(given.0, Some(0), "{}", given.2);
    let p: serde_json::Value = serde_json::from_str(&given.1).unwrap();
    assert_eq!(p["lipschitz_source"], "given", "{}", given.1);
}

#[test]
fn a_simulator_lost_half_way_is_waited_for_and_the_run_goes_on() {
    let Some(_turn) = serial() else { return };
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
    // a bound on a hang only: the run takes about 2 minutes alone, far longer on a loaded machine
    let o = wait(&mut coord, Duration::from_secs(1800));
    assert_ok(&o, "coordinator");
    let _ = w.0.kill();
    let wo = wait(&mut w, Duration::from_secs(5));
    let wlog = String::from_utf8_lossy(&wo.stderr);
    assert!(
        wlog.contains("waiting for a simulator"),
        "the worker should say it waits: {wlog}"
    );
    same_as_embedded(&d, &cfg, &out);
}

#[test]
fn two_runs_share_one_network_without_mixing() {
    let Some(_turn) = serial() else { return };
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
    let Some(_turn) = serial() else { return };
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

/// A client on the bus that was never given a task: it sends results for every task id, with no
/// lease token, with a made-up one, and fatal failures, racing the honest worker. Returns every
/// answer it got.
fn forge_results(ep: &str, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Vec<String> {
    use ddabs_common::protocol::{self, keys, ResultAck, ResultBody, TaskResult};
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let session = ddabs_bus::open(&ddabs_bus::BusOptions {
            listen: Vec::new(),
            connect: vec![ep.to_string()],
            ..Default::default()
        })
        .await
        .unwrap();
        let prefix = format!("{}/live/coordinator", keys::ROOT);
        let run = loop {
            let replies = session
                .liveliness()
                .get(format!("{prefix}/*"))
                .await
                .unwrap();
            if let Ok(r) = replies.recv_async().await {
                if let Ok(s) = r.result() {
                    break ddabs_bus::key_chunks(s.key_expr().as_str(), &prefix)[0].to_string();
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        let mut acks = Vec::new();
        let mut k = 0u8;
        while !stop.load(std::sync::atomic::Ordering::Relaxed) && acks.len() < 3000 {
            for task in 0..8u64 {
                k = k.wrapping_add(1);
                let body = match k % 3 {
                    0 => ResultBody::Failed {
                        message: "forged".into(),
                        fatal: true,
                    },
                    1 => ResultBody::Lipschitz(vec![0.0; 50]),
                    _ => ResultBody::Bounds(Vec::new()),
                };
                let res = TaskResult {
                    task,
                    lease: if k.is_multiple_of(2) {
                        [0; 16]
                    } else {
                        [k; 16]
                    },
                    revision: 0,
                    worker: "worker-forger".into(),
                    simulations: 1,
                    sims: Vec::new(),
                    body,
                };
                if let Ok(Some(b)) = ddabs_bus::query(
                    &session,
                    &keys::result(&run, "worker-forger"),
                    protocol::encode(&res),
                    Duration::from_secs(5),
                )
                .await
                {
                    match protocol::decode::<ResultAck>(&b, "forger", "coordinator") {
                        Ok(a) => acks.push(format!("{a:?}")),
                        Err(e) => acks.push(e.to_string()),
                    }
                }
            }
        }
        acks
    })
}

/// Results bound to their lease: forged results (right task ids, no lease token or a made-up
/// one, fatal failures) used to be accepted and decide the run; now every one is rejected, the
/// outputs are the honest run's, and the coordinator logs the rejections once per sender per
/// minute, not per message.
#[test]
fn forged_results_are_rejected_and_change_nothing() {
    let Some(_turn) = serial() else { return };
    let d = tmp("forged");
    let cfg = example("dcdc-quick.toml");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = spawn(&[
        "coordinator",
        &cfg,
        "--listen",
        &ep,
        "--out",
        out.to_str().unwrap(),
    ]);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let forger = {
        let (ep, stop) = (ep.clone(), stop.clone());
        std::thread::spawn(move || forge_results(&ep, stop))
    };
    // the forger has the run to itself for a while, then races the honest nodes
    std::thread::sleep(Duration::from_millis(1500));
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let _w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let o = wait(&mut coord, Duration::from_secs(120));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let acks = forger.join().unwrap();
    assert_ok(&o, "coordinator");
    assert!(acks.len() >= 8, "the forger got {} answers", acks.len());
    assert!(
        acks.iter().all(|a| a.starts_with("Rejected")),
        "{:?}",
        acks.iter().find(|a| !a.starts_with("Rejected"))
    );
    same_as_embedded(&d, &cfg, &out);
    let log = String::from_utf8_lossy(&o.stderr);
    let lines = log.lines().filter(|l| l.contains("rejected")).count();
    assert!(
        (1..=2).contains(&lines),
        "{lines} log lines for {} rejected results: {log}",
        acks.len()
    );
}

/// A certificate authority and, signed by it, a certificate per role with the common name the
/// shipped ACL enrols (`coordinator`, `worker`, `simulator`, `client`), the router's (`router`,
/// subject alternative names `localhost` and `127.0.0.1`), and one for `intruder`, a name the
/// ACL does not enrol. Written as `DIR/certs/<name>.pem` and `<name>-key.pem`, the paths of
/// examples/zenoh/*-mtls.json5 relative to the working directory.
fn make_certs(dir: &Path) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, KeyPair};
    let certs = dir.join("certs");
    std::fs::create_dir_all(&certs).unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(DnType::CommonName, "ddabs test CA");
    let ca_key = KeyPair::generate().unwrap();
    let ca = ca_params.self_signed(&ca_key).unwrap();
    std::fs::write(certs.join("ca.pem"), ca.pem()).unwrap();
    for name in [
        "router",
        "coordinator",
        "worker",
        "worker-b",
        "simulator",
        "client",
        "intruder",
    ] {
        let mut p =
            CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
        p.distinguished_name.push(DnType::CommonName, name);
        let key = KeyPair::generate().unwrap();
        let cert = p.signed_by(&key, &ca, &ca_key).unwrap();
        std::fs::write(certs.join(format!("{name}.pem")), cert.pem()).unwrap();
        std::fs::write(certs.join(format!("{name}-key.pem")), key.serialize_pem()).unwrap();
    }
}

fn zenoh_example(name: &str) -> String {
    example(&format!("zenoh/{name}"))
}

/// The shipped mutual-TLS router configuration with a second worker name enrolled as its
/// comments say: `name` joins the workers and may ask for work only under its own name.
fn enrol_worker(dir: &Path, name: &str) -> String {
    let text = std::fs::read_to_string(zenoh_example("router-mtls.json5")).unwrap();
    let edits = [
        (
            r#"{ id: "workers", cert_common_names: ["worker"] },"#,
            format!(
                r#"{{ id: "workers", cert_common_names: ["worker", "{name}"] }}, {{ id: "{name}", cert_common_names: ["{name}"] }},"#
            ),
        ),
        (
            "    ],\n    subjects: [",
            format!(
                r#"      {{ id: "{name}-as", permission: "allow", flows: ["ingress"], messages: ["query"], key_exprs: ["ddabs/*/work/{name}", "ddabs/*/result/{name}"] }},
      {{ id: "{name}-answered", permission: "allow", flows: ["egress"], messages: ["reply"], key_exprs: ["ddabs/*/work/{name}", "ddabs/*/result/{name}"] }},
    ],
    subjects: ["#
            ),
        ),
        (
            "    policies: [",
            format!(
                r#"    policies: [ {{ rules: ["{name}-as", "{name}-answered"], subjects: ["{name}"] }},"#
            ),
        ),
    ];
    let mut text = text;
    for (from, to) in edits {
        assert!(
            text.contains(from),
            "router-mtls.json5 no longer holds {from}"
        );
        text = text.replacen(from, &to, 1);
    }
    let p = dir.join(format!("router-{name}.json5"));
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

/// [`spawn`] with the working directory `dir` (where `certs/` is).
fn spawn_in(dir: &Path, args: &[&str]) -> Proc {
    spawn_with(args, "warn", Some(dir))
}

/// A session with the client configuration `role-mtls.json5` but the certificate `cert` (None:
/// no client certificate), from the working directory `dir`, giving up after 5 s.
async fn tls_session(dir: &Path, cert: Option<&str>, ep: &str) -> Result<zenoh::Session, String> {
    let certs = dir.join("certs");
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).unwrap();
    set(&mut c, "mode", "\"client\"".into());
    set(&mut c, "scouting/multicast/enabled", "false".into());
    set(&mut c, "connect/endpoints", format!("[\"{ep}\"]"));
    set(&mut c, "connect/timeout_ms", "5000".into());
    set(&mut c, "connect/exit_on_failure", "true".into());
    let ca = certs.join("ca.pem");
    set(
        &mut c,
        "transport/link/tls/root_ca_certificate",
        format!("{:?}", ca.to_str().unwrap()),
    );
    if let Some(name) = cert {
        set(&mut c, "transport/link/tls/enable_mtls", "true".into());
        for (k, f) in [
            ("connect_certificate", format!("{name}.pem")),
            ("connect_private_key", format!("{name}-key.pem")),
        ] {
            let p = certs.join(f);
            set(
                &mut c,
                &format!("transport/link/tls/{k}"),
                format!("{:?}", p.to_str().unwrap()),
            );
        }
    }
    zenoh::open(c).await.map_err(|e| e.to_string())
}

/// What a session can see of the run: coordinator tokens, and whether `work` and `result`
/// answer when asked under `identity`.
async fn probe(session: &zenoh::Session, identity: &str) -> (Vec<String>, bool) {
    use ddabs_common::protocol::{self, keys, WorkRequest};
    let mut runs = Vec::new();
    if let Ok(r) = session
        .liveliness()
        .get("ddabs/live/coordinator/*")
        .timeout(Duration::from_secs(3))
        .await
    {
        while let Ok(x) = r.recv_async().await {
            if let Ok(s) = x.result() {
                runs.push(s.key_expr().to_string());
            }
        }
    }
    let run = runs
        .first()
        .and_then(|k| k.rsplit('/').next())
        .unwrap_or("*")
        .to_string();
    let req = WorkRequest {
        worker: "worker-probe".into(),
        in_flight: 0,
    };
    let mut answered = true;
    // both the work and the result queryable must answer (a malformed result is answered too)
    for (key, payload) in [
        (keys::work(&run, identity), protocol::encode(&req)),
        (keys::result(&run, identity), protocol::encode(&req)),
    ] {
        answered &= matches!(
            ddabs_bus::query(session, &key, payload, Duration::from_secs(3)).await,
            Ok(Some(_))
        );
    }
    (runs, answered)
}

/// A deployment through a router in `dir` (where `certs/` or `users.txt` is): the router with
/// its configuration, then the coordinator of `cfg`; [`Deployment::finish`] starts a simulator
/// and a worker and checks the outputs against the loopback run's.
struct Deployment<'a> {
    dir: &'a Path,
    cfg: String,
    ep: String,
    out: PathBuf,
    _router: Proc,
    coord: Proc,
}

impl<'a> Deployment<'a> {
    fn start(dir: &'a Path, listen: &str, ep: &str, router: &str, coordinator: &str) -> Self {
        let cfg = example("dcdc-quick.toml");
        let out = dir.join("out");
        let _router = spawn_in(
            dir,
            &["router", "--listen", listen, "--zenoh-config", router],
        );
        let coord = spawn_in(
            dir,
            &[
                "coordinator",
                &cfg,
                "--connect",
                ep,
                "--zenoh-config",
                coordinator,
                "--out",
                out.to_str().unwrap(),
            ],
        );
        Deployment {
            dir,
            cfg,
            ep: ep.to_string(),
            out,
            _router,
            coord,
        }
    }

    /// Starts the simulator and the worker with their configurations; the run must end with the
    /// loopback outputs.
    /// Runs the simulator and the worker, checks the run's outputs against the embedded run's,
    /// and with `client` (a client configuration), while the simulator still serves, `ddabs
    /// plan` and `ddabs falsify` through it under the access control, against the built-in ones.
    fn finish(mut self, simulator: &str, worker: &str, client: Option<&str>) {
        let ep = self.ep.clone();
        let _sim = spawn_in(
            self.dir,
            &[
                "sim",
                "dcdc",
                "--connect",
                &ep,
                "--threads",
                "1",
                "--zenoh-config",
                simulator,
            ],
        );
        let _w = spawn_in(
            self.dir,
            &[
                "worker",
                "--connect",
                &ep,
                "--threads",
                "1",
                "--zenoh-config",
                worker,
            ],
        );
        let o = wait(&mut self.coord, Duration::from_secs(120));
        assert_ok(&o, "coordinator");
        let emb = self.dir.join("embedded");
        embedded(&self.cfg, &emb);
        same_outputs(&self.out, &emb);
        let Some(client) = client else { return };
        let out = self.out.to_str().unwrap();
        let falsify = ["falsify", out, "--trials", "10", "--fresh", "0", "--json"];
        for args in [&["plan", self.cfg.as_str(), "--json"][..], &falsify[..]] {
            let here = wait(&mut spawn_in(self.dir, args), Duration::from_secs(300));
            let bus_args = [
                args,
                &[
                    "--connect",
                    &ep,
                    "--zenoh-config",
                    client,
                    "--connect-timeout",
                    "60",
                ],
            ]
            .concat();
            let bus = wait(&mut spawn_in(self.dir, &bus_args), Duration::from_secs(300));
            assert_ok(&here, args[0]);
            assert_ok(&bus, &format!("{} through the ACL", args[0]));
            assert_eq!(here.stdout, bus.stdout, "{} under the ACL differs", args[0]);
        }
    }
}

/// The mutual-TLS deployment of docs/security.md with the shipped configurations and ACL: a
/// router, a coordinator, a simulator and a worker, each with its own certificate, give the
/// loopback run's outputs, and `ddabs plan` and `ddabs falsify` with the client certificate give
/// the built-in ones through the simulator; a client without a certificate cannot connect; a client with a valid
/// certificate that the ACL does not enrol sees no run and reaches no `work` (while an enrolled
/// one, on the same path, does: denials are silent, so the probe is checked to work).
#[test]
fn an_mtls_deployment_with_access_control_gives_the_loopback_outputs() {
    let Some(_turn) = serial() else { return };
    let d = tmp("mtls");
    make_certs(&d);
    let port = free_port();
    // QUIC with the TLS certificates: zenoh 1.10's tls/ link drops links under load
    // (eclipse-zenoh/zenoh#2557), QUIC's does not (docs/security.md)
    let listen = format!("quic/127.0.0.1:{port}");
    let ep = format!("quic/localhost:{port}");
    // a second worker name enrolled as the configuration's comments say
    let router = enrol_worker(&d, "worker-b");
    let dep = Deployment::start(
        &d,
        &listen,
        &ep,
        &router,
        &zenoh_example("coordinator-mtls.json5"),
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        // nothing connects without a certificate
        assert!(
            tls_session(&d, None, &ep).await.is_err(),
            "a client without a certificate connected"
        );
        // an enrolled worker identity sees the run (retrying until the coordinator is up)
        let worker = tls_session(&d, Some("worker"), &ep).await.unwrap();
        let start = Instant::now();
        let (runs, answered) = loop {
            let p = probe(&worker, "worker").await;
            if p.1 || start.elapsed() > Duration::from_secs(60) {
                break p;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        assert!(
            runs.len() == 1 && answered,
            "the enrolled worker sees {runs:?}, answered {answered}"
        );
        // a valid certificate the ACL does not enrol: no run, no work
        let intruder = tls_session(&d, Some("intruder"), &ep).await.unwrap();
        let (runs, answered) = probe(&intruder, "worker").await;
        assert!(
            runs.is_empty() && !answered,
            "the intruder sees {runs:?}, answered {answered}"
        );
        // the enrolled worker asks for work only under its own name
        let (_, answered) = probe(&worker, "worker-b").await;
        assert!(
            !answered,
            "the worker certificate got work under another identity"
        );
        let b = tls_session(&d, Some("worker-b"), &ep).await.unwrap();
        assert!(
            probe(&b, "worker-b").await.1,
            "the enrolled worker-b gets no work"
        );
        let _ = worker.close().await;
        let _ = intruder.close().await;
        let _ = b.close().await;
    });
    // 50 worker ids behind the enrolled certificate worker-b take tasks and never answer: they
    // share one identity's slow start, so the run ends with the loopback outputs, never waiting
    // for their leases to run out
    let dd = d.to_path_buf();
    let e = ep.clone();
    let hog = hoarders(
        async move { tls_session(&dd, Some("worker-b"), &e).await.unwrap() },
        50,
        Some("worker-b"),
    );
    // they hold worker-b's first task before the honest ones start
    hog.wait_for(1);
    dep.finish(
        &zenoh_example("simulator-mtls.json5"),
        &zenoh_example("worker-mtls.json5"),
        Some(&zenoh_example("client-mtls.json5")),
    );
    hog.stop();
}

/// The user/password deployment of docs/security.md with the shipped router configuration and
/// ACL: enrolled users complete the run with the loopback outputs; a wrong password does not
/// connect.
#[test]
fn a_user_password_deployment_with_access_control_gives_the_loopback_outputs() {
    let Some(_turn) = serial() else { return };
    let d = tmp("usrpwd");
    let roles = ["coordinator", "worker", "simulator"];
    let users: String = roles.iter().map(|r| format!("{r}:pw-{r}\n")).collect();
    std::fs::write(d.join("users.txt"), users).unwrap();
    let template = std::fs::read_to_string(zenoh_example("worker-usrpwd.json5")).unwrap();
    for r in roles {
        let text = template
            .replace("user: \"worker\"", &format!("user: \"{r}\""))
            .replace("CHANGE-ME", &format!("pw-{r}"));
        std::fs::write(d.join(format!("{r}.json5")), text).unwrap();
    }
    let wrong = template.replace("CHANGE-ME", "wrong");
    std::fs::write(d.join("wrong.json5"), wrong).unwrap();
    let conf = |r: &str| d.join(format!("{r}.json5")).display().to_string();
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let dep = Deployment::start(
        &d,
        &ep,
        &ep,
        &zenoh_example("router-usrpwd.json5"),
        &conf("coordinator"),
    );
    // a wrong password: the session is refused (a client that may not connect waits for ever,
    // so give it a deadline)
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut c = zenoh::Config::from_file(d.join("wrong.json5")).unwrap();
        for (k, v) in [
            ("connect/endpoints", format!("[\"{ep}\"]")),
            ("connect/timeout_ms", "5000".into()),
            ("connect/exit_on_failure", "true".into()),
            ("scouting/multicast/enabled", "false".into()),
        ] {
            c.insert_json5(k, &v).unwrap();
        }
        assert!(zenoh::open(c).await.is_err(), "a wrong password connected");
    });
    dep.finish(&conf("simulator"), &conf("worker"), None);
}

/// `ids` worker ids on `session`, each with a liveliness token, that ask for work under
/// `identity` (`None`: each under its own id) until `stop`, take what they are given and never
/// answer; returns the tasks taken.
async fn hoard(
    session: zenoh::Session,
    ids: usize,
    identity: Option<&str>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    taken: std::sync::Arc<std::sync::atomic::AtomicU64>,
) {
    use ddabs_common::protocol::{self, keys, WorkReply, WorkRequest};
    let names: Vec<String> = (0..ids).map(|k| format!("worker-hog-{k}")).collect();
    let mut tokens = Vec::new();
    for id in &names {
        tokens.push(
            session
                .liveliness()
                .declare_token(keys::live_worker(id, 64))
                .await
                .unwrap(),
        );
    }
    let prefix = format!("{}/live/coordinator", keys::ROOT);
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let Ok(replies) = session.liveliness().get(format!("{prefix}/*")).await else {
            continue;
        };
        let mut runs = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.result() {
                runs.push(ddabs_bus::key_chunks(s.key_expr().as_str(), &prefix)[0].to_string());
            }
        }
        for run in runs {
            for id in &names {
                let req = WorkRequest {
                    worker: id.clone(),
                    in_flight: 0,
                };
                let key = keys::work(&run, identity.unwrap_or(id));
                if let Ok(Some(b)) = ddabs_bus::query(
                    &session,
                    &key,
                    protocol::encode(&req),
                    Duration::from_secs(5),
                )
                .await
                {
                    if let Ok(WorkReply::Task(_)) =
                        protocol::decode::<WorkReply>(&b, "hog", "coordinator")
                    {
                        taken.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    drop(tokens);
}

/// Hoarders running on a thread of their own: how many tasks they took so far, and how to stop
/// them.
struct Hoarders {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    taken: std::sync::Arc<std::sync::atomic::AtomicU64>,
    thread: std::thread::JoinHandle<()>,
}

impl Hoarders {
    /// Waits (without a deadline that load could break: up to 5 minutes) until the hoarders
    /// hold at least `n` tasks, so that what follows is tested with them in the way.
    fn wait_for(&self, n: u64) {
        let t = Instant::now();
        while self.taken.load(std::sync::atomic::Ordering::Relaxed) < n {
            assert!(
                t.elapsed() < Duration::from_secs(300),
                "the hoarders took {} tasks in 5 minutes, not {n}",
                self.taken.load(std::sync::atomic::Ordering::Relaxed)
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Stops them and gives how many tasks they took in all.
    fn stop(self) -> u64 {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.join().unwrap();
        self.taken.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// Runs [`hoard`] on a thread of its own, with a session `open` makes.
fn hoarders<F>(open: F, ids: usize, identity: Option<&'static str>) -> Hoarders
where
    F: std::future::Future<Output = zenoh::Session> + Send + 'static,
{
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let taken = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let (s, t) = (stop.clone(), taken.clone());
    let thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let session = open.await;
            hoard(session, ids, identity, s, t).await
        })
    });
    Hoarders {
        stop,
        taken,
        thread,
    }
}

/// 50 worker ids that take tasks and never answer (one client declares them all; a run used to
/// take 697 s instead of 1 s): each holds one task until it answers (slow start), and a worker
/// that has answered backs up their tasks at once when nothing is pending, so the run ends with
/// the honest outputs, never waiting for their leases (120 s) to run out. How much slower it is
/// is measured in docs/security.md, not here.
#[test]
fn fifty_worker_ids_that_take_tasks_and_never_answer_delay_the_run_little() {
    let Some(_turn) = serial() else { return };
    let d = tmp("hog");
    let cfg = example("dcdc-quick.toml");
    // the same run without them, for the figure this test prints
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let plain = d.join("plain");
    let mut coord = start_coordinator(&cfg, &ep, &plain);
    let sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let started = Instant::now();
    let w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    assert_ok(&wait(&mut coord, Duration::from_secs(100)), "coordinator");
    let without = started.elapsed().as_secs_f64();
    drop((sim, w));
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = spawn_logging(
        &[
            "coordinator",
            &cfg,
            "--listen",
            &ep,
            "--out",
            out.to_str().unwrap(),
        ],
        "info",
    );
    let e = ep.clone();
    let hog = hoarders(
        async move {
            ddabs_bus::open(&ddabs_bus::BusOptions {
                connect: vec![e],
                ..Default::default()
            })
            .await
            .unwrap()
        },
        50,
        None,
    );
    // the hoarders have the run to themselves first: each of the 50 holds a task
    hog.wait_for(50);
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let started = Instant::now();
    let _w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let o = wait(&mut coord, Duration::from_secs(100));
    let with = started.elapsed().as_secs_f64();
    eprintln!("dcdc-quick from the worker's start: {without:.1} s alone, {with:.1} s with 50 hoarding ids ({:.1}x)", with / without);
    hog.stop();
    assert_ok(&o, "coordinator");
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(!log.contains("lease ran out"), "a lease ran out: {log}");
    same_as_embedded(&d, &cfg, &out);
}

/// A flood of 40,000 malformed work and result messages under 20,000 claimed identities, and
/// 100 simulator tokens nobody serves, during a run: every role's log stays under 50 KB a
/// minute (the coordinator's used to take about 600 KB a minute, a worker's grew by a line per
/// failed handshake), each says what it dropped in a summary line, and the outputs are the
/// honest run's.
#[test]
fn a_flood_of_malformed_messages_and_claimed_ids_keeps_every_log_small() {
    use ddabs_common::protocol::keys;
    let Some(_turn) = serial() else { return };
    let d = tmp("flood");
    let cfg = example("dcdc-quick.toml");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("bus");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let started = Instant::now();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flooded = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flood = {
        let (ep, stop, flooded) = (ep.clone(), stop.clone(), flooded.clone());
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async {
                let session = ddabs_bus::open(&ddabs_bus::BusOptions {
                    connect: vec![ep],
                    ..Default::default()
                })
                .await
                .unwrap();
                let mut fakes = Vec::new();
                for k in 0..100 {
                    fakes.push(
                        session
                            .liveliness()
                            .declare_token(keys::live_sim("dcdc", &format!("sim-fake-{k}"), 1))
                            .await
                            .unwrap(),
                    );
                }
                let prefix = format!("{}/live/coordinator", keys::ROOT);
                let run = loop {
                    let r = session
                        .liveliness()
                        .get(format!("{prefix}/*"))
                        .await
                        .unwrap();
                    if let Ok(x) = r.recv_async().await {
                        if let Ok(s) = x.result() {
                            break ddabs_bus::key_chunks(s.key_expr().as_str(), &prefix)[0]
                                .to_string();
                        }
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                };
                // eight senders, each waiting for its answers (a flood that never waits for
                // answers overwhelms the router itself: docs/security.md)
                let mut senders = Vec::new();
                for s in 0..8u32 {
                    let (session, run) = (session.clone(), run.clone());
                    senders.push(tokio::spawn(async move {
                        let mut sent = 0u32;
                        for k in (s..20_000).step_by(8) {
                            let id = format!("id-{k}");
                            for key in [keys::work(&run, &id), keys::result(&run, &id)] {
                                // malformed: a version word and a few bytes
                                let payload = vec![4u8, 0, 0, 0, (k & 0xff) as u8, 0xff, 0xff];
                                let r = ddabs_bus::query(
                                    &session,
                                    &key,
                                    payload,
                                    Duration::from_secs(10),
                                )
                                .await;
                                sent += matches!(r, Ok(Some(_))) as u32;
                            }
                        }
                        sent
                    }));
                }
                let mut sent = 0;
                for h in senders {
                    sent += h.await.unwrap();
                }
                flooded.store(true, std::sync::atomic::Ordering::Relaxed);
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                drop(fakes);
                sent
            })
        })
    };
    // the run's work starts when the 40,000 are answered (the run would end before them); the
    // simulator tokens nobody serves stay
    while !flooded.load(std::sync::atomic::Ordering::Relaxed) && !flood.is_finished() {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let mut w = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let o = wait(&mut coord, Duration::from_secs(300));
    let minutes = (started.elapsed().as_secs_f64() / 60.0).ceil();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let sent = flood.join().unwrap();
    assert_ok(&o, "coordinator");
    assert_eq!(sent, 40_000, "every malformed message is answered");
    let wo = interrupt(&mut w);
    for (who, log) in [("coordinator", &o.stderr), ("worker", &wo.stderr)] {
        let text = String::from_utf8_lossy(log);
        assert!(
            (log.len() as f64) < 50e3 * minutes,
            "the {who} logged {} bytes in {minutes} minutes:\n{}",
            log.len(),
            &text[..text.len().min(3000)]
        );
        assert!(
            text.contains("log lines about peers were dropped"),
            "the {who} does not say what it dropped:\n{text}"
        );
        eprintln!("{who}: {} bytes of log in {minutes} minute(s)", log.len());
    }
    same_as_embedded(&d, &cfg, &out);
}

/// dcdc-quick with `[run] audit = share` on the bus: a simulator, a worker with `--fault fault`
/// (started first), two honest workers; the coordinator's output, the configuration, the output
/// folder and the wrong worker.
fn run_with_a_wrong_worker(d: &Path, share: f64, fault: &str) -> (Output, String, PathBuf, Proc) {
    let cfg = quick_variant(d, "audited.toml", |t| {
        format!("{t}\n[run]\naudit = {share}\n")
    });
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let out = d.join("out");
    let mut coord = start_coordinator(&cfg, &ep, &out);
    let mut sim = spawn_logging(&["sim", "dcdc", "--connect", &ep, "--threads", "1"], "info");
    wait_for_log(&mut sim, "simulator serving", Duration::from_secs(60));
    let mut wrong = spawn_logging(
        &[
            "worker",
            "--connect",
            &ep,
            "--threads",
            "1",
            "--fault",
            fault,
        ],
        "info",
    );
    wait_for_log(&mut wrong, "worker ready", Duration::from_secs(60));
    let _w1 = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let _w2 = spawn(&["worker", "--connect", &ep, "--threads", "1"]);
    let o = wait(&mut coord, Duration::from_secs(180));
    (o, cfg, out, wrong)
}

/// A worker whose every result is slightly wrong, among two honest ones: with every task audited
/// the first dispute goes to the third worker, the odd one is set aside and what it did is done
/// again, and the run ends with the honest outputs (the summary names the worker set aside).
#[test]
fn a_wrong_worker_is_outvoted_set_aside_and_its_tasks_done_again() {
    let Some(_turn) = serial() else { return };
    let d = tmp("outvoted");
    let (o, cfg, out, wrong) = run_with_a_wrong_worker(&d, 1.0, "offset");
    let cfg = cfg.as_str();
    assert_ok(&o, "coordinator");
    same_as_embedded(&d, cfg, &out);
    let s = common::summary(&out);
    let a = &s["audit"];
    let log = std::fs::read_to_string(wrong.1.with_extension("err")).unwrap();
    let id = log
        .split("id=\"")
        .nth(1)
        .and_then(|r| r.split('"').next())
        .expect("the wrong worker logs its id");
    assert!(
        a["set_aside"].as_array().unwrap().iter().any(|w| w == id)
            && a["mismatches"].as_u64().unwrap() >= 1,
        "{a}"
    );
}

/// A liar that knows everything a worker receives (the seed, every task) and the audit's share,
/// and lies only on the tasks the seed-keyed draw of earlier versions would not have repeated
/// (it escaped that audit every time: issue 24), among two honest workers, with half the tasks
/// audited: the draw from the coordinator's secret catches it (each lie is audited with
/// probability 1/2; about 15 lies escape together with probability 3e-5), and the run either ends
/// with the honest outputs, the liar set aside, or stops naming the mismatch; never a quiet
/// wrong result.
#[test]
fn a_liar_that_predicts_the_seeds_audit_draw_is_caught() {
    let Some(_turn) = serial() else { return };
    let d = tmp("liar");
    let (o, cfg, out, _liar) = run_with_a_wrong_worker(&d, 0.5, "offset-unaudited:0.5");
    let cfg = cfg.as_str();
    let err = String::from_utf8_lossy(&o.stderr);
    if o.status.success() {
        same_as_embedded(&d, cfg, &out);
        let a = &common::summary(&out)["audit"];
        assert!(
            a["mismatches"].as_u64().unwrap() >= 1
                && !a["set_aside"].as_array().unwrap().is_empty(),
            "{a}"
        );
    } else {
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains("audit: task"), "{err}");
        assert!(!out.join("controller.scs").exists());
    }
}

/// An FMU as a simulator on the bus: the Reference FMU `StateSpace`, built by `ddabs
/// reference-fmu`, served by `ddabs sim fmu` with the example's map, passes `ddabs sim-check`,
/// gives `ddabs plan` a verdict and `ddabs run` a controller, identical with one simulator and
/// two, and `ddabs falsify` finds nothing against it.
#[test]
fn an_fmu_serves_sim_check_plan_run_and_falsify_on_the_bus() {
    let Some(_turn) = serial() else { return };
    let d = tmp("fmu");
    let fmu = d.join("StateSpace.fmu");
    let fmu_s = fmu.display().to_string();
    let built = ddabs_output(&["reference-fmu", "StateSpace", "--out", &fmu_s]);
    assert_eq!(built.0, Some(0), "{}", built.2);
    assert!(built.1.contains("(FMI 3.0) written to"), "{}", built.1);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _router = spawn(&["router", "--listen", &ep]);
    let map = example("fmu/statespace.map.toml");
    let sim_args = [
        "sim",
        "fmu",
        &fmu_s,
        "--map",
        &map,
        "--connect",
        &ep,
        "--threads",
        "1",
    ];
    let mut sim = spawn_logging(&sim_args, "info");
    wait_for_log(&mut sim, "simulator serving", Duration::from_secs(60));
    let stdout = sim_check_passes(&[
        "--connect",
        &ep,
        "--model",
        "statespace",
        "--tau",
        "0.1",
        "--large",
        "5000",
    ]);
    assert!(stdout.contains("Keyed without disturbance"), "{stdout}");
    let cfg = example("statespace-fmu.toml");
    let plan = ddabs_output(&["plan", &cfg, "--json", "--connect", &ep]);
    assert_eq!(plan.0, Some(0), "{}", plan.2);
    let p: serde_json::Value = serde_json::from_str(&plan.1).unwrap();
    assert_eq!(p["verdict"]["possible"], true, "{}", plan.1);
    let run = |out: &Path, workers: &str| {
        let o = ddabs_output(&[
            "run",
            &cfg,
            "--connect",
            &ep,
            "--out",
            out.to_str().unwrap(),
            "--workers",
            workers,
            "--record",
            "none",
        ]);
        assert_eq!(o.0, Some(0), "{}", o.2);
    };
    let one = d.join("one");
    run(&one, "1");
    let s: serde_json::Value = common::summary(&one);
    assert_eq!(s["simulator"], "statespace");
    assert!(s["winning_cells"].as_u64().unwrap() > 1000, "{s}");
    assert_eq!(s["initial_state_winning"], true, "{s}");
    fmu_controller_closes_the_loop_without_ddabs(&d, &one, &fmu, &ep);
    // a second simulator of the FMU, two workers: the same bytes
    let mut sim2 = spawn_logging(&sim_args, "info");
    wait_for_log(&mut sim2, "simulator serving", Duration::from_secs(60));
    let two = d.join("two");
    run(&two, "2");
    same_outputs(&one, &two);
    let f = ddabs_output(&[
        "falsify",
        one.to_str().unwrap(),
        "--trials",
        "20",
        "--fresh",
        "0",
        "--json",
        "--connect",
        &ep,
    ]);
    assert_eq!(f.0, Some(0), "{}\n{}", f.1, f.2);
    let rep: serde_json::Value = serde_json::from_str(&f.1).unwrap();
    assert_eq!(rep["trials"], 20, "{}", f.1);
}

/// `ddabs compile --to fmu` of the StateSpace run, validated by FMPy and stepped by it together
/// with the plant FMU — no ddabs in the loop — from the configuration's initial state: the loop
/// reaches the target (status 1, "met") without entering the obstacle, as `ddabs simulate` says
/// it does.
fn fmu_controller_closes_the_loop_without_ddabs(d: &Path, run: &Path, plant: &Path, ep: &str) {
    let ctl = d.join("controller.fmu");
    let o = ddabs_output(&[
        "compile",
        run.to_str().unwrap(),
        "--to",
        "fmu",
        "--out",
        ctl.to_str().unwrap(),
        "--name",
        "statespace_controller",
    ]);
    assert_eq!(o.0, Some(0), "{}", o.2);
    let sim = ddabs_output(&[
        "simulate",
        run.to_str().unwrap(),
        "--from",
        "-1.5,1.0",
        "--steps",
        "200",
        "--out",
        d.join("trace.csv").to_str().unwrap(),
        "--json",
        "--connect",
        ep,
    ]);
    assert_eq!(sim.0, Some(0), "{}", sim.2);
    let v: serde_json::Value = serde_json::from_str(&sim.1).unwrap();
    assert_eq!(v["met"], true, "{v}");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/common/closed_loop_fmus.py");
    let o = Command::new(common::python())
        .arg(&script)
        .args([
            plant.to_str().unwrap(),
            ctl.to_str().unwrap(),
            "-1.5",
            "1.0",
            "200",
        ])
        .output()
        .expect("running python");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let rows: Vec<Vec<f64>> = out
        .lines()
        .map(|l| l.split_whitespace().map(|t| t.parse().unwrap()).collect())
        .collect();
    let last = rows.last().expect("a step");
    assert_eq!(last[3], 1.0, "the FMU loop did not reach the target: {out}");
    for r in &rows {
        let in_obstacle = (-0.9..=-0.5).contains(&r[1]) && (-0.6..=0.6).contains(&r[2]);
        assert!(!in_obstacle, "the FMU loop entered the obstacle: {out}");
        assert_eq!(r[4], 1.0, "a step without the guarantee: {out}");
    }
    eprintln!(
        "FMU closed loop: met at step {}; ddabs simulate (its quickest input): step {}",
        last[0], v["reached_at"]
    );
}

/// The FMU adapter against an independent FMU runner: FMPy (the tests' Python environment) steps
/// the Reference FMU `VanDerPol`, FMI 2.0 and 3.0 co-simulation, by one communication step of τ
/// from each of 25 states; the adapter's successors are the same bits.
#[test]
fn fmpy_steps_the_vanderpol_fmu_to_the_adapters_successors() {
    use ddabs_sim_adapters::fmu::{build, desc::Version, Fmu, FmuSimulator};
    use ddabs_sim_adapters::Simulator;
    let d = tmp("fmpy");
    let mut xs = Vec::new();
    for i in 0..5 {
        for j in 0..5 {
            xs.extend([-2.5 + 1.25 * i as f64, -3.0 + 1.5 * j as f64]);
        }
    }
    let tau = 0.1;
    let map = example("fmu/vanderpol.map.toml");
    for (version, tag) in [(Version::V2, "2"), (Version::V3, "3")] {
        let path =
            build::reference_fmu("VanDerPol", version, &d.join(format!("VanDerPol{tag}.fmu")))
                .unwrap();
        let fmu = Fmu::open(&path, Path::new(&map)).unwrap();
        let sim = FmuSimulator::new(std::sync::Arc::new(fmu), tau).unwrap();
        let mut ours = vec![0.0; xs.len()];
        sim.simulate(&xs, &[], &[], &mut ours).unwrap();
        let script = format!(
            "import fmpy, sys\n\
             xs = [float(v) for v in sys.argv[1].split(',')]\n\
             for k in range(0, len(xs), 2):\n\
             \x20   r = fmpy.simulate_fmu(sys.argv[2], start_time=0, stop_time={tau}, output_interval={tau},\n\
             \x20       start_values={{'x0': xs[k], 'x1': xs[k + 1], 'mu': 1.0}}, fmi_type='CoSimulation')\n\
             \x20   print(repr(float(r[-1]['x0'])), repr(float(r[-1]['x1'])))\n"
        );
        let arg: Vec<String> = xs.iter().map(|v| format!("{v:?}")).collect();
        let o = Command::new(common::python())
            .args(["-c", &script, &arg.join(","), path.to_str().unwrap()])
            .output()
            .expect("running python");
        assert!(
            o.status.success(),
            "fmpy: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let theirs: Vec<f64> = String::from_utf8_lossy(&o.stdout)
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect();
        assert_eq!(
            theirs.len(),
            xs.len(),
            "{}",
            String::from_utf8_lossy(&o.stdout)
        );
        for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "FMI {tag}, value {k}: the adapter {a}, fmpy {b}"
            );
        }
        // and the step did something
        assert!(ours.iter().zip(&xs).any(|(a, b)| (a - b).abs() > 0.01));
    }
}

/// A disturbance the simulator has and the run leaves out is never silently zero: a run without
/// `[disturbance]` stops at the handshake naming both dimensions and how to ask for w = 0, and
/// with `bound = [0.0]` (w = 0 on purpose) the same run goes through. For an FMU whose map makes
/// StateSpace's force a disturbance (no input), and for the Python pendulum (`dist_dim = 1`).
#[test]
fn a_disturbance_the_run_leaves_out_is_refused_for_an_fmu_and_a_python_simulator() {
    let Some(_turn) = serial() else { return };
    let d = tmp("no-dist");
    let fmu_s = statespace_fmu(&d);
    let map = std::fs::read_to_string(example("fmu/statespace.map.toml"))
        .unwrap()
        .replace("model = \"statespace\"", "model = \"statespace-w\"")
        .replace("[input]", "[disturbance]");
    let map_path = d.join("w.map.toml");
    std::fs::write(&map_path, map).unwrap();
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _router = spawn(&["router", "--listen", &ep]);
    let mut sim = spawn_logging(
        &[
            "sim",
            "fmu",
            &fmu_s,
            "--map",
            map_path.to_str().unwrap(),
            "--connect",
            &ep,
            "--threads",
            "1",
        ],
        "info",
    );
    wait_for_log(&mut sim, "simulator serving", Duration::from_secs(60));
    let cfg = |name: &str, dist: &str| {
        let text = format!(
            "seed = 1\n[system]\nsimulator = \"statespace-w\"\ntau = 0.1\n\
             [state]\nlb = [-2.0, -2.0]\nub = [2.0, 2.0]\neta = [0.5, 0.5]\n{dist}\
             [growth]\nguarantee = \"cover\"\n[cover]\nbatches = 10\npairs_per_batch = 10\n\
             [spec]\nkind = \"safety\"\nsafe = [{{ lo = [-2.0, -2.0], hi = [2.0, 2.0] }}]\n"
        );
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    };
    let run = |cfg: &str, out: &str| {
        let out = d.join(out);
        let o = ddabs_output(&[
            "run",
            cfg,
            "--connect",
            &ep,
            "--out",
            out.to_str().unwrap(),
            "--record",
            "none",
        ]);
        (o, out)
    };
    let ((code, _, err), out) = run(&cfg("none.toml", ""), "none");
    assert_eq!(code, Some(1), "{err}");
    for needle in ["disturbance dimension 1", "bound = [0.0]", "[disturbance]"] {
        assert!(err.contains(needle), "{needle:?} in {err}");
    }
    assert!(!out.join("summary.json").exists(), "no result is written");
    let ((code, _, err), out) = run(&cfg("zero.toml", "[disturbance]\nbound = [0.0]\n"), "zero");
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(common::summary(&out)["disturbance"], "given");
    drop(sim);
    // the Python pendulum declares dist_dim = 1
    let text = std::fs::read_to_string(example("pendulum.toml")).unwrap();
    let cut = text.replace("[disturbance]\nbound = [0.05]\n", "");
    assert_ne!(cut, text, "pendulum.toml has its disturbance section");
    let p = d.join("pendulum-none.toml");
    std::fs::write(&p, cut).unwrap();
    let py = Command::new(common::python())
        .arg(python_dir().join("examples").join("pendulum_sim.py"))
        .args(["--connect", &ep])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("running python");
    let _py = Proc(py, d.join("python"));
    let ((code, _, err), out) = run(p.to_str().unwrap(), "pendulum");
    assert_eq!(code, Some(1), "{err}");
    for needle in ["disturbance dimension 1", "bound = [0.0]"] {
        assert!(err.contains(needle), "{needle:?} in {err}");
    }
    assert!(!out.join("summary.json").exists());
}

/// A simulator answering NaN for every fresh sample is caught by `falsify`'s fresh-sample check
/// (NaN compares false with every bound, so it used to pass as inside): exit 3, each non-finite
/// successor counted, and every checked row refuted.
#[test]
fn falsify_counts_non_finite_fresh_successors_as_violations() {
    let Some(_turn) = serial() else { return };
    let d = tmp("falsify-nan");
    let out = d.join("run");
    let out_s = out.display().to_string();
    in_process_run(&example("dcdc-quick.toml"), &out);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _sim = faulty_dcdc_sim(&ep, "all-nan");
    let args = [
        "falsify",
        &out_s,
        "--trials",
        "0",
        "--fresh",
        "50",
        "--json",
        "--connect",
        &ep,
    ];
    let (code, stdout, stderr) = ddabs_output(&args);
    assert_eq!(code, Some(3), "{stdout}\n{stderr}");
    let rep: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let pairs = rep["pairs_checked"].as_u64().unwrap();
    assert!(pairs > 100, "{stdout}");
    assert_eq!(rep["non_finite_successors"], pairs * 50, "{stdout}");
    assert_eq!(rep["max_violation_share"], 1.0, "{stdout}");
    assert_eq!(rep["rows_refuting"], pairs * 2, "{stdout}");
    assert!(stderr.contains("non-finite successors"), "{stderr}");
}

/// `ddabs sim fmu` stopped by SIGTERM (`kill`, `timeout`, systemd, containers) or SIGHUP (a
/// closed terminal) removes the folder it unpacked the FMU into, as Ctrl-C does, and exits 0.
#[test]
fn an_fmu_simulator_removes_its_unpacked_folder_on_sigterm_and_sighup() {
    let Some(_turn) = serial() else { return };
    let d = tmp("fmu-signals");
    let fmu_s = statespace_fmu(&d);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _router = spawn(&["router", "--listen", &ep]);
    let map = example("fmu/statespace.map.toml");
    for sig in [libc::SIGTERM, libc::SIGHUP, libc::SIGINT] {
        let tmpdir = d.join(format!("tmp-{sig}"));
        std::fs::create_dir_all(&tmpdir).unwrap();
        let mut cmd = Command::new(bin());
        cmd.env("TMPDIR", &tmpdir);
        let mut sim = spawn_cmd(
            cmd,
            &["sim", "fmu", &fmu_s, "--map", &map, "--connect", &ep],
            "info",
            None,
        );
        wait_for_log(&mut sim, "simulator serving", Duration::from_secs(60));
        let unpacked: Vec<_> = std::fs::read_dir(&tmpdir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with("ddabs-fmu-"))
            .collect();
        assert_eq!(unpacked.len(), 1, "the FMU is unpacked under TMPDIR");
        unsafe { libc::kill(sim.0.id() as i32, sig) };
        let o = wait(&mut sim, Duration::from_secs(30));
        assert!(
            o.status.success(),
            "signal {sig}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            !unpacked[0].path().exists(),
            "signal {sig}: {} is left behind",
            unpacked[0].path().display()
        );
    }
}

/// Distributed recordings end up in one place: a coordinator, a simulator and two workers with
/// their own record folders, all attached to a router; when the run ends the coordinator brings
/// both workers' files into `DIR/recording` (SHA-256 checked, listed in the manifest), and the
/// folder replays to the run's outputs byte for byte. Files lost from it are brought back by
/// `ddabs recording gather` while the workers run; a worker that is gone is named.
#[test]
fn a_distributed_runs_recording_is_gathered_in_one_place_and_replays_identically() {
    let Some(_turn) = serial() else { return };
    let d = tmp("gather");
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let _router = spawn(&["router", "--listen", &ep]);
    let out = d.join("out");
    let cfg = example("dcdc-quick.toml");
    let mut coord = spawn(&[
        "coordinator",
        &cfg,
        "--connect",
        &ep,
        "--out",
        out.to_str().unwrap(),
    ]);
    let _sim = spawn(&["sim", "dcdc", "--connect", &ep, "--threads", "1"]);
    let (w1, w2) = (d.join("w1"), d.join("w2"));
    let mut workers: Vec<Proc> = [&w1, &w2]
        .iter()
        .map(|w| {
            spawn(&[
                "worker",
                "--connect",
                &ep,
                "--threads",
                "1",
                "--record-dir",
                w.to_str().unwrap(),
            ])
        })
        .collect();
    let o = wait(&mut coord, Duration::from_secs(300));
    assert_ok(&o, "coordinator");
    // a successful run prints no ERROR (Zenoh's "Unknown token" at session close included)
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(!log.contains("ERROR"), "{log}");
    let rec = out.join("recording");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("manifest.json")).unwrap()).unwrap();
    let run = manifest["run"].as_str().unwrap().to_string();
    let took_part = manifest["workers"].as_object().unwrap().len();
    let mcaps = |dir: &Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .map(|es| {
                es.flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.ends_with(".mcap"))
                    .collect()
            })
            .unwrap_or_default();
        v.sort();
        v
    };
    let here = mcaps(&rec);
    assert_eq!(
        here.len(),
        took_part,
        "one file per worker that took part: {here:?}"
    );
    let mut theirs: Vec<String> = [&w1, &w2]
        .iter()
        .flat_map(|w| mcaps(&w.join(&run)))
        .collect();
    theirs.sort();
    assert_eq!(here, theirs, "the workers' files, by name");
    let replay = |to: &Path| {
        let o = ddabs_output(&[
            "replay",
            rec.to_str().unwrap(),
            "--out",
            to.to_str().unwrap(),
        ]);
        assert_eq!(o.0, Some(0), "replay: {}", o.2);
    };
    let first = d.join("replay");
    replay(&first);
    for f in ["controller.scs", "abstraction.bin"] {
        assert_eq!(
            std::fs::read(out.join(f)).unwrap(),
            std::fs::read(first.join(f)).unwrap(),
            "{f}"
        );
    }
    // lost from the folder: recording info names the workers and the command; gather fetches
    for f in &here {
        std::fs::remove_file(rec.join(f)).unwrap();
    }
    let info = ddabs_output(&["recording", "info", rec.to_str().unwrap()]);
    assert_eq!(info.0, Some(1));
    assert!(info.1.contains("ddabs recording gather"), "{}", info.1);
    let gather = || {
        ddabs_output(&[
            "recording",
            "gather",
            &run,
            rec.to_str().unwrap(),
            "--connect",
            &ep,
        ])
    };
    let g = gather();
    assert_eq!(g.0, Some(0), "gather: {}\n{}", g.1, g.2);
    assert_eq!(mcaps(&rec), here);
    let second = d.join("replay2");
    replay(&second);
    assert_eq!(
        std::fs::read(out.join("abstraction.bin")).unwrap(),
        std::fs::read(second.join("abstraction.bin")).unwrap()
    );
    // a worker that is gone is named, with where its files are
    // (one that took part: under load one worker may have done every task)
    let k = [&w1, &w2]
        .iter()
        .position(|w| !mcaps(&w.join(&run)).is_empty())
        .unwrap();
    let its = mcaps(&[&w1, &w2][k].join(&run));
    drop(workers.remove(k));
    std::fs::remove_file(rec.join(&its[0])).unwrap();
    let g = gather();
    assert_eq!(g.0, Some(1), "{}\n{}", g.1, g.2);
    assert!(g.2.contains("no answer") && g.2.contains(&run), "{}", g.2);
}

// ---------------------------------------------------------------------------------------------
// A worker from the document alone: an independent decoder of the task and result stream

/// An f64 as the decoder prints it: its bits.
fn f(x: f64) -> serde_json::Value {
    x.to_bits().into()
}

fn fs(v: &[f64]) -> serde_json::Value {
    v.iter().map(|&x| f(x)).collect()
}

/// What docs/protocol.md says a RunParams holds, as the independent decoder prints it.
fn run_params_json(p: &ddabs_common::protocol::RunParams) -> serde_json::Value {
    use serde_json::json;
    let s = &p.sampling;
    let g = &s.grid;
    let growth: Vec<_> = s
        .growth
        .iter()
        .map(|gp| {
            json!({
                "form": format!("{:?}", gp.form), "objective": format!("{:?}", gp.objective),
                "radius_mode": format!("{:?}", gp.radius_mode), "gamma": f(gp.gamma),
                "lipschitz": f(gp.lipschitz), "theta_max": fs(&gp.theta_max),
                "cell_radius": fs(&gp.cell_radius), "weight_radius": fs(&gp.weight_radius),
                "cover": gp.cover.as_ref().map(|c| json!({
                    "shrink": fs(&c.shrink), "padding": fs(&c.padding), "m": fs(&c.m)})),
            })
        })
        .collect();
    json!({
        "run": p.run, "revision": p.revision, "model": p.model,
        "sampling": {
            "seed": s.seed,
            "grid": {"convention": format!("{:?}", g.convention), "lb": fs(&g.lb), "ub": fs(&g.ub),
                     "eta": fs(&g.eta), "first": fs(&g.first), "n": g.n, "nn": g.nn},
            "inputs": s.inputs.iter().map(|u| fs(u)).collect::<Vec<_>>(), "w_bar": fs(&s.w_bar),
            "samples": s.samples, "growth": growth,
            "cover": s.cover.as_ref().map(|c| json!({"counts": c.counts, "half_spacing": fs(&c.half_spacing)})),
            "pairwise": s.pairwise,
        },
        "lipschitz": {"lo": fs(&p.lipschitz.lo), "hi": fs(&p.lipschitz.hi), "batches": p.lipschitz.batches,
                      "pairs_per_batch": p.lipschitz.pairs_per_batch, "delta": f(p.lipschitz.delta),
                      "coordinate": p.lipschitz.coordinate},
        "record": p.record.as_ref().map(|r| json!({"dir": r.dir, "samples": r.samples, "zstd": r.zstd})),
        "tau": f(p.tau), "options": p.options,
    })
}

fn hex16(b: &[u8; 16]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn task_json(t: &ddabs_common::protocol::Task) -> serde_json::Value {
    use ddabs_common::protocol::TaskKind;
    use serde_json::json;
    let kind = match &t.kind {
        TaskKind::Bounds { pairs } => {
            json!({"Bounds": {"pairs": pairs.iter().map(|&(c, u)| json!([c, u])).collect::<Vec<_>>()}})
        }
        TaskKind::Lipschitz { input, from, to } => {
            json!({"Lipschitz": {"input": input, "from": from, "to": to}})
        }
    };
    json!({"Task": {"id": t.id, "revision": t.revision, "lease_ms": t.lease_ms, "lease": hex16(&t.lease),
                    "avoid_sims": t.avoid_sims, "banned_sims": t.banned_sims, "kind": kind}})
}

fn result_json(r: &ddabs_common::protocol::TaskResult) -> serde_json::Value {
    use ddabs_common::protocol::ResultBody;
    use serde_json::json;
    let body = match &r.body {
        ResultBody::Bounds(v) => json!({"Bounds": v.iter().map(|p| {
            let b = &p.bound;
            json!({"cell": p.cell, "input": p.input, "bound": {
                "status": format!("{:?}", b.status), "center": fs(&b.center), "radius": fs(&b.radius),
                "theta1": fs(&b.theta1), "theta2": fs(&b.theta2), "max_slope": f(b.max_slope),
                "method": format!("{:?}", b.method), "detail": b.detail,
                "m_refuted": b.m_refuted.as_ref().map(|m| json!({"k": m.k, "j": m.j, "slope": f(m.slope),
                    "m": f(m.m), "points": [fs(&m.points[0]), fs(&m.points[1])]})),
            }})
        }).collect::<Vec<_>>()}),
        ResultBody::Lipschitz(v) => json!({"Lipschitz": fs(v)}),
        ResultBody::Failed { message, fatal } => {
            json!({"Failed": {"message": message, "fatal": fatal}})
        }
    };
    json!({"task": r.task, "lease": hex16(&r.lease), "revision": r.revision, "worker": r.worker,
           "simulations": r.simulations, "sims": r.sims, "body": body})
}

/// A worker in another language needs only docs/protocol.md: the tasks and results of two real
/// runs (a scenario and a covering one: every part of RunParams, both task kinds, every result
/// body), encoded by the Rust types, are decoded by `common/wire_decoder.py` — written from the
/// document, sharing no code with ddabs — to exactly the values they hold, every f64 bit for bit.
#[test]
fn an_independent_decoder_written_from_the_document_reads_tasks_and_results() {
    use ddabs_common::protocol::{
        self, LipschitzSpec, RecordSpec, ResultBody, RunParams, Task, TaskKind, TaskResult,
        WorkReply,
    };
    let d = tmp("wire");
    let mut stream = Vec::new();
    let mut expected = Vec::new();
    let mut record = |kind: u8, bytes: Vec<u8>, want: serde_json::Value| {
        stream.extend((bytes.len() as u32).to_le_bytes());
        stream.push(kind);
        stream.extend(bytes);
        expected.push(want);
    };
    for (i, cfg) in ["dcdc-quick.toml", "power3a3m-cover-quick.toml"]
        .iter()
        .enumerate()
    {
        let text = std::fs::read_to_string(example(cfg)).unwrap();
        let r = ddabs_common::config::Resolved::parse(&text).unwrap();
        let prep =
            ddabs_coordinator::pipeline::run::plan_in_process(&r, r.config.seed, Some(1)).unwrap();
        let sim = prep.model.expect("a built-in model").sim;
        let (lo, hi) = prep.params.sample_box(0);
        let params = RunParams {
            run: format!("wire-{i}"),
            revision: 0,
            model: r.config.system.simulator.clone(),
            sampling: prep.params,
            lipschitz: LipschitzSpec {
                lo,
                hi,
                batches: 4,
                pairs_per_batch: 3,
                delta: 0.01,
                coordinate: i == 1,
            },
            record: (i == 0).then(|| RecordSpec {
                dir: "wire-0".into(),
                samples: true,
                zstd: false,
            }),
            tau: r.config.system.tau.unwrap_or(0.5),
            options: protocol::canonical_options(&r.config.system.options),
        };
        record(0, protocol::encode(&params), run_params_json(&params));
        let n_u = params.sampling.inputs.len() as u32;
        let kinds = [
            TaskKind::Bounds {
                pairs: vec![(0, 0), (1, n_u - 1), (7, 0)],
            },
            TaskKind::Lipschitz {
                input: 0,
                from: 0,
                to: 2,
            },
        ];
        for (k, kind) in kinds.into_iter().enumerate() {
            let task = Task {
                id: 10 * i as u64 + k as u64,
                revision: 0,
                lease_ms: 30_000,
                lease: [k as u8 + 0x3c; 16],
                avoid_sims: vec!["sim-a".into()],
                banned_sims: vec![],
                kind,
            };
            record(
                1,
                protocol::encode(&WorkReply::Task(task.clone())),
                task_json(&task),
            );
            let body = match ddabs_method::work::run_task(&params, &task.kind, sim.as_ref(), false)
            {
                Ok(done) => done.body,
                Err(e) => ResultBody::Failed {
                    message: e.to_string(),
                    fatal: false,
                },
            };
            let result = TaskResult {
                task: task.id,
                lease: task.lease,
                revision: 0,
                worker: "w-wire".into(),
                simulations: 9,
                sims: vec!["in-process:w-wire".into()],
                body,
            };
            record(2, protocol::encode(&result), result_json(&result));
        }
    }
    let failed = TaskResult {
        task: 99,
        lease: [7; 16],
        revision: 1,
        worker: "w-wire".into(),
        simulations: 0,
        sims: vec![],
        body: ResultBody::Failed {
            message: "no simulator of model `dcdc` answered".into(),
            fatal: true,
        },
    };
    record(2, protocol::encode(&failed), result_json(&failed));
    record(
        1,
        protocol::encode(&WorkReply::Wait(250)),
        serde_json::json!({"Wait": 250}),
    );
    record(
        1,
        protocol::encode(&WorkReply::Done),
        serde_json::json!("Done"),
    );
    let path = d.join("stream.bin");
    std::fs::write(&path, &stream).unwrap();
    let decoder = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/common/wire_decoder.py");
    let o = Command::new(common::python())
        .arg(&decoder)
        .arg(&path)
        .output()
        .expect("running python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(got.len(), expected.len());
    for (i, (g, w)) in got.iter().zip(&expected).enumerate() {
        assert_eq!(g, w, "record {i}");
    }
    // both kinds of result body were exercised, and a covering run's terms
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("\"Lipschitz\": [") && text.contains("\"shrink\""),
        "{text}"
    );
    // the decoder is strict: a trailing byte is an error
    let mut bad = stream[..0].to_vec();
    let one = protocol::encode(&WorkReply::Done);
    bad.extend((one.len() as u32 + 1).to_le_bytes());
    bad.push(1);
    bad.extend(one);
    bad.push(0);
    std::fs::write(&path, &bad).unwrap();
    let o = Command::new(common::python())
        .arg(&decoder)
        .arg(&path)
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("1 trailing bytes"));
}
