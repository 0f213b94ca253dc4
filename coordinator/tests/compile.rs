//! `ddabs compile` as a user runs it: every target built and run, not read. The C target is
//! compiled with `cc -std=c99 -Wall -Wextra -Werror -pedantic` into a harness, the Rust target
//! is built as a `no_std` crate under a harness binary, and both are compared with the
//! controller file at every (mode, controlled cell) — its centre and points just inside its
//! faces — at every cell's centre, and at random states in and around the grid (outside X, not a
//! number). The reference here is the run's controller as `load` reads it and ddabs's own
//! `Grid::cell_of` and `Region::contains`, never the compiled tree.

mod common;
use common::Tmp;
use ddabs_coordinator::compile::load::{self, Memory, Source};
use ddabs_coordinator::compile::tree::Class;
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

fn ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what}: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `ddabs compile INPUT --to TO --out OUT EXTRA...`, which must succeed.
fn compile(input: &Path, to: &str, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "compile",
        input.to_str().unwrap(),
        "--to",
        to,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    ok(&ddabs(&args), &format!("ddabs compile --to {to}"));
}

/// Runs `config` into `out` (no recording).
fn run(config: &Path, out: &Path) {
    let o = ddabs(&[
        "run",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--record",
        "none",
    ]);
    ok(&o, "ddabs run");
}

/// examples/dcdc-patrol.toml on a 100 x 100 grid with the model's growth bound (quick), as
/// LTL or, with its labels as targets and avoid set, as a built-in recurrence game.
fn patrol(d: &Path, recurrence: bool) -> PathBuf {
    let text = std::fs::read_to_string(root().join("examples/dcdc-patrol.toml")).unwrap();
    let mut cfg = String::new();
    let mut skip = false;
    for line in text.lines() {
        if line.starts_with('[') {
            skip = line == "[lipschitz]" || line == "[growth]";
            if line == "[growth]" {
                cfg.push_str("[growth]\ngrowth_bound = \"model\"\n\n");
            }
            if skip {
                continue;
            }
        }
        if skip {
            continue;
        }
        let line = line.replace("eta = [0.005, 0.005]", "eta = [0.01, 0.01]");
        if recurrence && line.starts_with("kind") {
            cfg.push_str("kind = \"recurrence\"\n");
        } else if recurrence && line.starts_with("formula") {
        } else if let Some(rest) = line.strip_prefix("labels.a = ").filter(|_| recurrence) {
            cfg.push_str(&format!("targets = [{rest}, "));
        } else if let Some(rest) = line.strip_prefix("labels.b = ").filter(|_| recurrence) {
            cfg.push_str(&format!("{rest}]\n"));
        } else if let Some(rest) = line.strip_prefix("labels.low = ").filter(|_| recurrence) {
            cfg.push_str(&format!("avoid = {rest}\n"));
        } else if line.starts_with("labels.low = ") {
            // the same set as a polytope (v_C <= 5 on X, written with a tilt that vanishes on
            // it), so that the generated half-space tests are compared too
            cfg.push_str("labels.low = [{ h = [[0.0, 1.0], [-1.0, 0.0]], rhs = [5.0, 0.0] }]\n");
        } else {
            cfg.push_str(&line);
            cfg.push('\n');
        }
    }
    let p = d.join(if recurrence { "rec.toml" } else { "ltl.toml" });
    std::fs::write(&p, cfg).unwrap();
    p
}

/// A run of an example (or of a configuration written by the test) in a scratch folder.
fn finished(name: &str, config: impl FnOnce(&Path) -> PathBuf) -> (Tmp, PathBuf) {
    let d = common::scratch("compile", name);
    let cfg = config(&d);
    let out = d.join("run");
    run(&cfg, &out);
    (d, out)
}

fn example(name: &str) -> impl FnOnce(&Path) -> PathBuf {
    let p = root().join("examples").join(name);
    move |_| p
}

/// What the controller does in `mode` at `x`, computed from the controller file: the status, the
/// allowed inputs (ids) when there are some, and the mode after the step.
fn expected(s: &Source, mode: usize, x: &[f64]) -> (i32, Vec<u32>, usize) {
    let cells = s.grid.len();
    let class = |q: usize, c: usize| &s.classes[s.class[q * cells + c] as usize];
    match &s.memory {
        Memory::Automaton(a) => {
            let letter = a
                .labels
                .iter()
                .enumerate()
                .filter(|(_, r)| r.contains(x))
                .fold(0usize, |l, (i, _)| l | 1 << i);
            let qn = a.next[mode * a.letters() + letter] as usize;
            if a.met[qn] {
                return (1, vec![], qn);
            }
            if a.broken[qn] {
                return (-3, vec![], mode);
            }
            let Some(c) = s.grid.cell_of(x) else {
                return (-1, vec![], mode);
            };
            match class(mode, c) {
                Class::Inputs { set, .. } => (0, set.clone(), qn),
                Class::Met => (1, vec![], mode),
                Class::NoGuarantee => (-2, vec![], mode),
            }
        }
        _ => {
            let Some(c) = s.grid.cell_of(x) else {
                return (-1, vec![], mode);
            };
            match class(mode, c) {
                Class::Inputs { set, advance } => {
                    let next = if *advance { (mode + 1) % s.modes } else { mode };
                    (0, set.clone(), next)
                }
                Class::Met => (1, vec![], mode),
                Class::NoGuarantee => (-2, vec![], mode),
            }
        }
    }
}

/// The states to compare at, with their modes: every (mode, controlled cell)'s centre and two
/// points just inside its faces, every cell's centre in every mode, random states in a box 20 %
/// wider than the grid, and states that are not numbers.
fn probes(s: &Source) -> Vec<(usize, Vec<f64>)> {
    let g = &s.grid;
    let n = g.dim();
    let cells = g.len();
    let mut v = Vec::new();
    for q in 0..s.modes {
        for c in 0..cells {
            v.push((q, g.center_vec(c)));
            if matches!(
                s.classes[s.class[q * cells + c] as usize],
                Class::Inputs { .. }
            ) {
                let b = g.cell_box(c);
                let lo: Vec<f64> = (0..n).map(|k| b.lo[k] + 1e-9 * g.eta[k]).collect();
                let hi: Vec<f64> = (0..n).map(|k| b.hi[k] - 1e-9 * g.eta[k]).collect();
                v.push((q, lo));
                v.push((q, hi));
            }
        }
    }
    let ext = g.extent();
    let mut seed = 0x5eed_u64;
    let mut next = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    for k in 0..2000 {
        let x: Vec<f64> = (0..n)
            .map(|j| {
                let w = ext.hi[j] - ext.lo[j];
                ext.lo[j] - 0.2 * w + 1.4 * w * next()
            })
            .collect();
        v.push((k % s.modes, x));
    }
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut x = g.center_vec(0);
        x[n - 1] = bad;
        v.push((0, x));
    }
    v
}

/// The lines a harness reads: `mode x_0 .. x_{n-1}`.
fn input_lines(p: &[(usize, Vec<f64>)]) -> String {
    let mut s = String::new();
    for (q, x) in p {
        s.push_str(&q.to_string());
        for v in x {
            s.push_str(&format!(" {v:?}"));
        }
        s.push('\n');
    }
    s.replace("NaN", "nan")
}

/// Compares a harness's output (`status mode_after allowed_status count ids... ; u_0 ..`) with
/// the controller, probe by probe; `keep_all`: the allowed list must be the whole set.
fn compare(s: &Source, p: &[(usize, Vec<f64>)], out: &str, keep_all: bool, what: &str) {
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), p.len(), "{what}: one line per probe");
    let mut ok_count = 0;
    for ((q, x), line) in p.iter().zip(&lines) {
        let (head, u) = line.split_once(';').unwrap();
        let h: Vec<i64> = head
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        let u: Vec<f64> = u.split_whitespace().map(|t| t.parse().unwrap()).collect();
        let (st, set, next) = expected(s, *q, x);
        let at = format!("{what}: mode {q}, x = {x:?}: line {line:?}, expected status {st}, inputs {set:?}, next mode {next}");
        assert_eq!(h[0], st as i64, "{at}");
        assert_eq!(h[1], next as i64, "{at}");
        if st == 0 {
            ok_count += 1;
            assert!(
                set.iter().any(|&j| s.inputs[j as usize] == u),
                "{at}: u = {u:?} is no allowed input"
            );
            let count = h[3] as usize;
            let listed: Vec<u32> = h[4..4 + count].iter().map(|&v| v as u32).collect();
            assert!(
                listed.iter().all(|j| set.contains(j)),
                "{at}: allowed {listed:?}"
            );
            assert!(!listed.is_empty(), "{at}");
            if keep_all {
                assert_eq!(listed, set, "{at}: the permissive list");
            } else {
                assert_eq!(listed.len(), 1, "{at}");
            }
        } else {
            assert!(
                u.iter().all(|v| *v == -12345.0),
                "{at}: u written without an input"
            );
        }
    }
    assert!(
        ok_count > 0,
        "{what}: no probe had an input; the test tests little"
    );
}

const C_HARNESS: &str = r#"#include <stdio.h>
#include "ddabs_controller.h"
int main(void)
{
    unsigned q;
    while (scanf("%u", &q) == 1) {
        double x[DDABS_CONTROLLER_N], u[DDABS_CONTROLLER_M];
        ddabs_controller_state s, t;
        const uint32_t *ids = 0;
        int k, st, ast, count = 0;
        for (k = 0; k < DDABS_CONTROLLER_N; ++k)
            if (scanf("%lf", &x[k]) != 1) return 2;
        for (k = 0; k < DDABS_CONTROLLER_M; ++k) u[k] = -12345.0;
        ddabs_controller_init(&s);
        s.mode = q;
        t = s;
        ast = ddabs_controller_allowed(&t, x, &ids, &count);
        if (t.mode != s.mode) return 3;
        st = ddabs_controller_step(&s, x, u);
        printf("%d %u %d %d", st, s.mode, ast, ast == DDABS_CONTROLLER_OK ? count : 0);
        for (k = 0; ast == DDABS_CONTROLLER_OK && k < count; ++k) printf(" %u", ids[k]);
        printf(" ;");
        for (k = 0; k < DDABS_CONTROLLER_M; ++k) printf(" %.17g", u[k]);
        printf("\n");
    }
    return 0;
}
"#;

fn run_with_input(cmd: &mut Command, input: &str) -> String {
    use std::io::Write;
    let mut child = cmd
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("starting the harness");
    let mut stdin = child.stdin.take().unwrap();
    let text = input.to_string();
    let feeder = std::thread::spawn(move || stdin.write_all(text.as_bytes()));
    let o = child.wait_with_output().unwrap();
    feeder.join().unwrap().unwrap();
    ok(&o, "the harness");
    String::from_utf8(o.stdout).unwrap()
}

/// Compiles the C target of `run` and compares it with the controller.
fn c_target(d: &Path, run: &Path, determinize: &str) -> serde_json::Value {
    let out = d.join(format!("c-{determinize}"));
    let stats = d.join(format!("c-{determinize}.json"));
    compile(
        run,
        "c",
        &out,
        &[
            "--determinize",
            determinize,
            "--stats",
            stats.to_str().unwrap(),
        ],
    );
    std::fs::write(out.join("harness.c"), C_HARNESS).unwrap();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let o = Command::new(&cc)
        .current_dir(&out)
        .args([
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-O2",
            "harness.c",
            "ddabs_controller.c",
            "-o",
            "harness",
        ])
        .output()
        .expect("running the C compiler");
    ok(&o, "cc");
    let s = load::load(run).unwrap();
    let p = probes(&s);
    let text = run_with_input(&mut Command::new(out.join("harness")), &input_lines(&p));
    compare(&s, &p, &text, determinize == "keep-all", "C");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    for k in [
        "nodes", "leaves", "depth", "modes", "cells", "bytes", "seconds",
    ] {
        assert!(v[k].is_number(), "--stats lacks {k}: {v}");
    }
    let written: u64 = ["ddabs_controller.c", "ddabs_controller.h"]
        .iter()
        .map(|f| std::fs::metadata(out.join(f)).unwrap().len())
        .sum();
    assert_eq!(v["bytes"], written);
    assert_eq!(v["modes"], s.modes);
    v
}

const RUST_HARNESS: &str = r#"use std::io::BufRead;
fn main() {
    use ctl::{State, Status, M, N};
    for line in std::io::stdin().lock().lines() {
        let line = line.unwrap();
        let mut it = line.split_whitespace();
        let q: u32 = it.next().unwrap().parse().unwrap();
        let mut x = [0.0f64; N];
        for v in x.iter_mut() {
            *v = it.next().unwrap().parse().unwrap();
        }
        let mut u = [-12345.0f64; M];
        let mut s = State::new();
        s.mode = q;
        let allowed = s.allowed(&x);
        let st = s.step(&x, &mut u);
        let (a, ids): (i32, &[u32]) = match allowed {
            Ok(ids) => (0, ids),
            Err(e) => (e as i32, &[]),
        };
        let _ = Status::Ok;
        print!("{} {} {} {}", st as i32, s.mode, a, ids.len());
        for i in ids {
            print!(" {i}");
        }
        print!(" ;");
        for v in u {
            print!(" {v:?}");
        }
        println!();
    }
}
"#;

/// Builds the Rust target of `run` as a `no_std` crate under a harness and compares it with the
/// controller.
fn rust_target(d: &Path, run: &Path) {
    let krate = d.join("ctl");
    compile(run, "rust", &krate, &["--name", "ctl"]);
    let lib = std::fs::read_to_string(krate.join("src/lib.rs")).unwrap();
    assert!(
        lib.contains("#![no_std]") && !lib.contains("alloc"),
        "not no_std without alloc"
    );
    let h = d.join("harness");
    std::fs::create_dir_all(h.join("src")).unwrap();
    std::fs::write(
        h.join("Cargo.toml"),
        "[package]\nname = \"harness\"\nversion = \"0.1.0\"\nedition = \"2021\"\n\n[dependencies]\nctl = { path = \"../ctl\" }\n\n[workspace]\n",
    )
    .unwrap();
    std::fs::write(h.join("src/main.rs"), RUST_HARNESS).unwrap();
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let o = Command::new(&cargo)
        .current_dir(&h)
        .args(["build", "--offline", "--quiet"])
        .env("CARGO_TARGET_DIR", h.join("target"))
        .env_remove("RUSTFLAGS")
        .output()
        .expect("running cargo");
    ok(&o, "cargo build of the generated crate");
    let s = load::load(run).unwrap();
    let p = probes(&s);
    let text = run_with_input(
        &mut Command::new(h.join("target/debug/harness")),
        &input_lines(&p),
    );
    compare(&s, &p, &text, false, "Rust");
}

/// A safety controller without memory (the quick SCOTS DC-DC model): C in both
/// determinisations, Rust, and the JSON document.
#[test]
fn a_controller_without_memory_compiles_to_c_and_rust_that_agree_with_it_everywhere() {
    let (d, run) = finished("safety", example("dcdc-scots-model-quick.toml"));
    let one = c_target(&d, &run, "one-input");
    let all = c_target(&d, &run, "keep-all");
    assert!(one["nodes"].as_u64() <= all["nodes"].as_u64());
    rust_target(&d, &run);
    let j = d.join("tree.json");
    compile(&run, "json", &j, &[]);
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&j).unwrap()).unwrap();
    assert_eq!(v["format"], "ddabs-compiled-controller");
    assert!(v["certificate"]["confidence"]
        .as_str()
        .unwrap()
        .contains("confidence"));
    // the same controller, from a copy of the run elsewhere: the same bytes (nothing depends on
    // where the run lies or when it was compiled)
    let copy = d.join("copy");
    std::fs::create_dir_all(&copy).unwrap();
    for f in [
        "config.toml",
        "summary.json",
        "controller.scs",
        "abstraction.bin",
    ] {
        std::fs::copy(run.join(f), copy.join(f)).unwrap();
    }
    let again = d.join("again");
    compile(&copy, "c", &again, &[]);
    for f in ["ddabs_controller.c", "ddabs_controller.h"] {
        assert_eq!(
            std::fs::read(again.join(f)).unwrap(),
            std::fs::read(d.join("c-one-input").join(f)).unwrap(),
            "{f} differs"
        );
    }
    // the certificate in the C source: guarantee, epsilon, beta, L, digest, version
    let c = std::fs::read_to_string(d.join("c-one-input/ddabs_controller.c")).unwrap();
    for w in [
        "growth bound: model",
        "specification: safety",
        "configuration digest",
        "compiled by ddabs",
    ] {
        assert!(c.contains(w), "the C certificate lacks {w:?}");
    }
}

/// A reach-avoid controller (the quick SCOTS DC-DC model steered into a box around an
/// obstacle): its target cells come out as "met", not as an input and not as "no guarantee".
#[test]
fn a_reach_avoid_controller_says_met_in_its_target() {
    let (d, run) = finished("reach", |d| {
        let s =
            std::fs::read_to_string(root().join("examples/dcdc-scots-model-quick.toml")).unwrap();
        let spec = s.find("[spec]").unwrap();
        let p = d.join("reach.toml");
        std::fs::write(
            &p,
            format!(
                "{}[spec]\nkind = \"reach-avoid\"\ntarget = [{{ lo = [1.3, 5.6], hi = [1.4, 5.7] }}]\navoid = [{{ lo = [1.15, 5.45], hi = [1.2, 5.5] }}]\n",
                &s[..spec]
            ),
        )
        .unwrap();
        p
    });
    c_target(&d, &run, "one-input");
    let s = load::load(&run).unwrap();
    assert!(
        s.classes.contains(&Class::Met),
        "no target cell: the test tests little"
    );
}

/// An LTL controller with memory (the patrol's automaton): the automaton reads the labels from
/// the state as ddabs does; every (automaton state, cell) is compared.
#[test]
fn an_ltl_controller_with_memory_compiles_with_its_automaton() {
    let (d, run) = finished("ltl", |d| patrol(d, false));
    let s = load::load(&run).unwrap();
    assert!(matches!(s.memory, Memory::Automaton(_)) && s.modes > 1);
    c_target(&d, &run, "one-input");
    c_target(&d, &run, "keep-all");
    rust_target(&d, &run);
}

/// A recurrence controller with two targets: the mode advances where controller.json says.
#[test]
fn a_recurrence_controller_compiles_with_its_modes() {
    let (d, run) = finished("recurrence", |d| patrol(d, true));
    let s = load::load(&run).unwrap();
    assert!(matches!(s.memory, Memory::Recurrence { modes: 2 }));
    c_target(&d, &run, "one-input");
    rust_target(&d, &run);
}

/// A SCOTS `.scs` file on its own compiles (no run folder: no certificate beyond the file's).
#[test]
fn a_scots_file_compiles_on_its_own() {
    let (d, run) = finished("scs", example("dcdc-scots-model-quick.toml"));
    let scs = d.join("alone.scs");
    std::fs::copy(run.join("controller.scs"), &scs).unwrap();
    let out = d.join("c");
    compile(&scs, "c", &out, &[]);
    let c = std::fs::read_to_string(out.join("ddabs_controller.c")).unwrap();
    assert!(c.contains("ddabs adds none"));
    // a row naming an input the file does not have is refused with its line
    let text = std::fs::read_to_string(run.join("controller.scs")).unwrap();
    let at = text
        .find("#BEGIN:6561 2\n")
        .expect("the quick model's data block")
        + 14;
    std::fs::write(&scs, format!("{}5 7\n{}", &text[..at], &text[at..])).unwrap();
    let o = ddabs(&[
        "compile",
        scs.to_str().unwrap(),
        "--to",
        "c",
        "--out",
        d.join("c2").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("input 7 of 2 inputs") && e.contains("line "),
        "{e}"
    );
    assert!(!d.join("c2").exists());
}

/// A wrong leaf planted in a compiled controller: the exact check refuses to write anything and
/// names a cell and a mode.
#[test]
fn a_planted_wrong_leaf_is_refused_before_anything_is_written() {
    use ddabs_coordinator::compile::tree::{Determinize, Leaf, MemoryLayout, Node};
    let (d, run) = finished("planted", |d| patrol(d, false));
    let mut c =
        ddabs_coordinator::compile::build(&run, Determinize::OneInput, MemoryLayout::Auto).unwrap();
    c.check().unwrap();
    // a leaf's input becomes another one, in the first leaf where that is wrong somewhere
    let n_u = c.source.inputs.len() as u32;
    let mut planted = false;
    for i in 0..c.decision.nodes.len() {
        let Node::Leaf(Leaf::Inputs { inputs, advance }) = c.decision.nodes[i].clone() else {
            continue;
        };
        let wrong = Leaf::Inputs {
            inputs: vec![(inputs[0] + 1) % n_u],
            advance,
        };
        c.decision.nodes[i] = Node::Leaf(wrong);
        if c.check().is_err() {
            planted = true;
            break;
        }
        c.decision.nodes[i] = Node::Leaf(Leaf::Inputs { inputs, advance });
    }
    assert!(planted, "no leaf could be made wrong");
    let out = d.join("never");
    let opts = ddabs_coordinator::compile::Options {
        to: ddabs_coordinator::compile::Target::C,
        out: out.clone(),
        determinize: Determinize::OneInput,
        memory: MemoryLayout::Auto,
        name: "ddabs_controller".into(),
    };
    let e = format!("{:#}", c.write(&opts).unwrap_err());
    assert!(e.contains("mode ") && e.contains("cell "), "{e}");
    assert!(!out.exists(), "something was written");
}
