//! The house's rules (ARCHITECTURE.md) as tests, so that breaking one fails the suite:
//!
//! 1. the crate graph, from `cargo metadata`: the method and simulator crates reach no Zenoh, no
//!    MCAP and no scheduler; `common` depends on math, serde, parsing and rayon only;
//! 2. no two modules of the pipeline (`ddabs-method`, the coordinator's `pipeline/`), and no two
//!    modules of `common`, import each other, directly or round a circle;
//! 3. no file system access in `common` or in the plan;
//! 4. no function over [`MAX_FN_LINES`] lines outside tests and vendored code, but for the
//!    exceptions in [`LONG_FUNCTIONS`], each with its reason.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate sits in the workspace")
        .to_path_buf()
}

// ---------------------------------------------------------------------------------------------
// 1. The crate graph

/// The workspace's resolved graph: package name -> the names of its normal (not dev, not
/// build) dependencies, over every package cargo resolved.
fn normal_deps() -> BTreeMap<String, BTreeSet<String>> {
    // this machine's platform only: another platform's packages need not be downloaded
    let platform = format!("{}-unknown-linux-gnu", std::env::consts::ARCH);
    let out = std::process::Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--offline", "--locked"])
        .args(["--filter-platform", &platform])
        .current_dir(root())
        .output()
        .expect("running cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("cargo metadata's JSON");
    let name_of: BTreeMap<String, String> = v["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| {
            (
                p["id"].as_str().unwrap().to_string(),
                p["name"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for node in v["resolve"]["nodes"].as_array().expect("resolve nodes") {
        let me = name_of[node["id"].as_str().unwrap()].clone();
        let deps = graph.entry(me).or_default();
        for d in node["deps"].as_array().unwrap() {
            let normal = d["dep_kinds"]
                .as_array()
                .unwrap()
                .iter()
                .any(|k| k["kind"].is_null());
            if normal {
                deps.insert(name_of[d["pkg"].as_str().unwrap()].clone());
            }
        }
    }
    graph
}

/// Every package `from` reaches through normal dependencies.
fn reach(graph: &BTreeMap<String, BTreeSet<String>>, from: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = vec![from.to_string()];
    while let Some(p) = todo.pop() {
        for d in graph.get(&p).into_iter().flatten() {
            if seen.insert(d.clone()) {
                todo.push(d.clone());
            }
        }
    }
    seen
}

/// Packages the Zenoh-free crates must never reach.
const BUS_AND_FORMATS: &[&str] = &[
    "zenoh",
    "mcap",
    "ddabs-bus",
    "ddabs-coordinator",
    "ddabs-worker",
    "ddabs-recordings",
    "ddabs-sim-adapters",
    "libloading",
    "tokio",
];

#[test]
fn the_method_and_simulator_crates_reach_no_bus_no_recording_format_and_no_scheduler() {
    let graph = normal_deps();
    for krate in ["ddabs-method", "ddabs-sim", "ddabs-common"] {
        assert!(graph.contains_key(krate), "{krate} is not in the workspace");
        let r = reach(&graph, krate);
        let bad: Vec<&&str> = BUS_AND_FORMATS.iter().filter(|p| r.contains(**p)).collect();
        assert!(bad.is_empty(), "{krate} depends on {bad:?}");
    }
    // the scheduler lives in the coordinator; the method must not reach it, and the worker, which
    // runs tasks with the method's code, must not either
    assert!(!reach(&graph, "ddabs-worker").contains("ddabs-coordinator"));
}

/// `common`'s direct dependencies, each with why it may be there.
const COMMON_DEPS: &[(&str, &str)] = &[
    (
        "nalgebra",
        "math: matrices of the linear models and Lipschitz matrices",
    ),
    ("clarabel", "math: the row LP's interior-point solver"),
    ("serde", "the wire and file types' derives"),
    (
        "bincode",
        "the protocol's versioned encoding of those types",
    ),
    ("toml", "parsing a configuration's text (no file is read)"),
    ("thiserror", "typed errors"),
    (
        "rayon",
        "data parallelism on the caller's pool: the abstraction's build and the games",
    ),
];

#[test]
fn common_depends_on_math_serde_and_parsing_only() {
    let graph = normal_deps();
    let allowed: BTreeSet<&str> = COMMON_DEPS.iter().map(|(d, _)| *d).collect();
    let direct = &graph["ddabs-common"];
    let extra: Vec<&String> = direct
        .iter()
        .filter(|d| !allowed.contains(d.as_str()))
        .collect();
    assert!(
        extra.is_empty(),
        "ddabs-common depends on {extra:?}; it may depend on {allowed:?} only (ARCHITECTURE.md)"
    );
    assert!(
        !direct.iter().any(|d| d.starts_with("ddabs-")),
        "common depends on no other ddabs crate"
    );
}

// ---------------------------------------------------------------------------------------------
// 2. No module cycles

/// Code without its comments (line comments, doc comments and block comments), strings kept.
fn without_comments(src: &str) -> String {
    let mut out = String::with_capacity(src.len());
    let b = src.as_bytes();
    let mut i = 0;
    let mut in_str = false;
    while i < b.len() {
        let c = b[i];
        if in_str {
            out.push(c as char);
            if c == b'\\' && i + 1 < b.len() {
                out.push(b[i + 1] as char);
                i += 2;
                continue;
            }
            if c == b'"' {
                in_str = false;
            }
            i += 1;
        } else if c == b'"' {
            in_str = true;
            out.push('"');
            i += 1;
        } else if src[i..].starts_with("//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if src[i..].starts_with("/*") {
            let end = src[i + 2..].find("*/").map_or(b.len(), |e| i + 2 + e + 2);
            i = end;
        } else {
            out.push(c as char);
            i += 1;
        }
    }
    out
}

/// The modules of one crate folder (`dir/*.rs`, a `dir/name/mod.rs` as `name`) that each module
/// names: `crate::<module>` or, in `prefix`, `crate::<prefix>::<module>`, and `super::<module>`.
fn module_graph(dir: &Path, prefix: &str) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "rs") {
            let name = p.file_stem().unwrap().to_string_lossy().into_owned();
            if name != "lib" && name != "mod" && name != "main" {
                files.insert(name, p);
            }
        } else if p.join("mod.rs").exists() {
            files.insert(
                p.file_name().unwrap().to_string_lossy().into_owned(),
                p.join("mod.rs"),
            );
        }
    }
    let names: BTreeSet<String> = files.keys().cloned().collect();
    let mut graph = BTreeMap::new();
    for (name, path) in &files {
        let code = without_comments(&std::fs::read_to_string(path).unwrap());
        // a folder module's other files belong to it: what they name from the crate counts
        // (their `super::` is the folder module itself)
        let mut nested = String::new();
        if path.ends_with("mod.rs") {
            for f in rust_files(path.parent().unwrap()) {
                if f != *path {
                    nested += &without_comments(&std::fs::read_to_string(&f).unwrap());
                }
            }
        }
        let mut uses = BTreeSet::new();
        for (lead, text) in [
            (format!("crate::{prefix}"), &code),
            ("super::".to_string(), &code),
            (format!("crate::{prefix}"), &nested),
        ] {
            for (at, _) in text.match_indices(&lead) {
                let rest = &text[at + lead.len()..];
                let m: String = rest
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if names.contains(&m) && m != *name {
                    uses.insert(m);
                }
            }
        }
        graph.insert(name.clone(), uses);
    }
    graph
}

/// A circle of imports in `graph`, if there is one.
fn cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        g: &BTreeMap<String, BTreeSet<String>>,
        n: &str,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == n) {
            let mut c = path[i..].to_vec();
            c.push(n.to_string());
            return Some(c);
        }
        if done.contains(n) {
            return None;
        }
        path.push(n.to_string());
        for d in g.get(n).into_iter().flatten() {
            if let Some(c) = visit(g, d, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(n.to_string());
        None
    }
    let mut done = BTreeSet::new();
    for n in graph.keys() {
        if let Some(c) = visit(graph, n, &mut Vec::new(), &mut done) {
            return Some(c);
        }
    }
    None
}

#[test]
fn no_two_modules_of_the_pipeline_or_of_common_import_each_other() {
    for (dir, prefix) in [
        ("method/src", ""),
        ("coordinator/src/pipeline", "pipeline::"),
        ("common/src", ""),
    ] {
        let g = module_graph(&root().join(dir), prefix);
        assert!(g.len() >= 2, "{dir}: found only {:?}", g.keys());
        if let Some(c) = cycle(&g) {
            panic!("{dir}: the modules import each other: {}", c.join(" -> "));
        }
    }
    // the graph finder sees what it must: the bounds stage uses the executor
    let g = module_graph(&root().join("method/src"), "");
    assert!(g["bounds"].contains("executor") && g["report"].contains("level"));
    // and a folder module's files: the objectives (common/src/spec/*.rs) use the games
    let g = module_graph(&root().join("common/src"), "");
    assert!(g["spec"].contains("games") && g["config"].contains("spec"));
}

#[test]
fn the_cycle_finder_finds_a_planted_circle() {
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    g.insert("a".into(), ["b".to_string()].into());
    g.insert("b".into(), ["c".to_string()].into());
    g.insert("c".into(), BTreeSet::new());
    assert!(cycle(&g).is_none());
    g.get_mut("c").unwrap().insert("a".into());
    assert_eq!(cycle(&g).unwrap(), ["a", "b", "c", "a"]);
}

// ---------------------------------------------------------------------------------------------
// 3. No file system access in common or in the plan

/// What reading or writing a file looks like in Rust source.
const FILE_ACCESS: &[&str] = &[
    "std::fs",
    "fs::read",
    "fs::write",
    "File::open",
    "File::create",
    "OpenOptions",
    "/proc/",
    "read_dir",
    "std::env::var",
];

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

#[test]
fn common_and_the_plan_touch_no_file() {
    let mut files = rust_files(&root().join("common/src"));
    files.push(root().join("method/src/plan.rs"));
    for f in files {
        let code = without_comments(&std::fs::read_to_string(&f).unwrap());
        for pat in FILE_ACCESS {
            assert!(
                !code.contains(pat),
                "{} uses `{pat}`: common and the plan read no file (the caller passes what they need)",
                f.display()
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 4. Function length

/// The longest function body allowed, in lines from `fn` to its closing brace.
const MAX_FN_LINES: usize = 150;

/// Functions allowed to be longer, each with its reason (file relative to the workspace, name).
const LONG_FUNCTIONS: &[(&str, &str, &str)] = &[
    ("coordinator/src/compile/fmu.rs", "wrapper", "one C source file written as a single format string: splitting it splits the C text, not the logic"),
];

/// Every function (free, in an impl or a trait, nested too) of `path` outside `#[cfg(test)]`
/// modules and `#[test]` functions: (name, first line, lines).
fn functions(path: &Path) -> Vec<(String, usize, usize)> {
    use syn::visit::Visit;
    struct V(Vec<(String, usize, usize)>);
    fn is_test(attrs: &[syn::Attribute]) -> bool {
        attrs.iter().any(|a| {
            a.path().is_ident("test")
                || (a.path().is_ident("cfg")
                    && a.parse_args::<syn::Ident>().is_ok_and(|i| i == "test"))
        })
    }
    fn span_lines(s: proc_macro2::Span, e: proc_macro2::Span) -> (usize, usize) {
        let (a, b) = (s.start().line, e.end().line);
        (a, b + 1 - a)
    }
    impl<'a> Visit<'a> for V {
        fn visit_item_mod(&mut self, m: &'a syn::ItemMod) {
            if !is_test(&m.attrs) {
                syn::visit::visit_item_mod(self, m);
            }
        }
        fn visit_item_fn(&mut self, f: &'a syn::ItemFn) {
            if is_test(&f.attrs) {
                return;
            }
            let (a, n) = span_lines(
                syn::spanned::Spanned::span(&f.sig.fn_token),
                f.block.brace_token.span.close(),
            );
            self.0.push((f.sig.ident.to_string(), a, n));
            syn::visit::visit_item_fn(self, f);
        }
        fn visit_impl_item_fn(&mut self, f: &'a syn::ImplItemFn) {
            if is_test(&f.attrs) {
                return;
            }
            let (a, n) = span_lines(
                syn::spanned::Spanned::span(&f.sig.fn_token),
                f.block.brace_token.span.close(),
            );
            self.0.push((f.sig.ident.to_string(), a, n));
            syn::visit::visit_impl_item_fn(self, f);
        }
        fn visit_trait_item_fn(&mut self, f: &'a syn::TraitItemFn) {
            if let Some(b) = &f.default {
                let (a, n) = span_lines(
                    syn::spanned::Spanned::span(&f.sig.fn_token),
                    b.brace_token.span.close(),
                );
                self.0.push((f.sig.ident.to_string(), a, n));
            }
            syn::visit::visit_trait_item_fn(self, f);
        }
    }
    let text = std::fs::read_to_string(path).unwrap();
    let file = syn::parse_file(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut v = V(Vec::new());
    v.visit_file(&file);
    v.0
}

/// The source folders the rule covers: every crate's `src/` and `examples/` (integration tests
/// under `tests/` folders are tests; the Reference FMUs are vendored C).
fn covered_files() -> Vec<PathBuf> {
    let mut out = Vec::new();
    for krate in [
        "common",
        "sim",
        "method",
        "bus",
        "sim-adapters",
        "worker",
        "coordinator",
        "recordings",
    ] {
        for sub in ["src", "examples"] {
            let d = root().join(krate).join(sub);
            if d.exists() {
                out.extend(rust_files(&d));
            }
        }
    }
    out
}

#[test]
fn no_function_is_longer_than_150_lines_but_the_stated_exceptions() {
    let mut long = Vec::new();
    let mut seen_exceptions = BTreeSet::new();
    for f in covered_files() {
        let rel = f
            .strip_prefix(root())
            .unwrap()
            .to_string_lossy()
            .into_owned();
        for (name, line, lines) in functions(&f) {
            if lines <= MAX_FN_LINES {
                continue;
            }
            if LONG_FUNCTIONS
                .iter()
                .any(|(file, n, _)| *file == rel && *n == name)
            {
                seen_exceptions.insert((rel.clone(), name));
                continue;
            }
            long.push(format!("{rel}:{line} `{name}` has {lines} lines"));
        }
    }
    assert!(
        long.is_empty(),
        "functions over {MAX_FN_LINES} lines (split them by what they do, or state the exception \
         with its reason in LONG_FUNCTIONS):\n{}",
        long.join("\n")
    );
    for (file, name, _) in LONG_FUNCTIONS {
        assert!(
            seen_exceptions.contains(&(file.to_string(), name.to_string())),
            "the exception {file} `{name}` is no longer needed: remove it"
        );
    }
}

#[test]
fn the_length_rule_measures_what_it_says() {
    let dir = std::env::temp_dir().join(format!("ddabs-arch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let body: String = (0..200)
        .map(|i| format!("    let _x{i} = {i};\n"))
        .collect();
    let src = format!(
        "fn short() {{}}\nimpl S {{\n    fn long() {{\n{body}    }}\n}}\n#[cfg(test)]\nmod tests {{\n    fn long_test() {{\n{body}    }}\n}}\n"
    );
    let p = dir.join("x.rs");
    std::fs::write(&p, src).unwrap();
    let fs = functions(&p);
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(fs.len(), 2, "{fs:?}");
    assert_eq!(fs[0], ("short".into(), 1, 1));
    assert_eq!(fs[1], ("long".into(), 3, 202));
}
