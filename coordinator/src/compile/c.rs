//! The C99 target: one header and one source, no heap, no global that changes (every table is
//! `static const`; a controller's memory is the caller's `NAME_state`). docs/compile.md says how
//! to call it.

use super::load::{Memory, Source};
use super::{lit, status, Compiled, Tables};
use anyhow::{bail, Context, Result};
use ddabs_common::sets::Shape;
use std::fmt::Write as _;
use std::path::Path;

/// Writes `OUT/NAME.h` and `OUT/NAME.c`; their bytes.
pub fn write(c: &Compiled, t: &Tables, out: &Path, name: &str) -> Result<u64> {
    if !super::valid_name(name) {
        bail!("--name {name:?} is not a C identifier");
    }
    let (h, src) = generate(c, t, name);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let a = super::write_file(&out.join(format!("{name}.h")), h.as_bytes())?;
    let b = super::write_file(&out.join(format!("{name}.c")), src.as_bytes())?;
    Ok(a + b)
}

/// A comment block of the certificate's lines.
pub fn comment(s: &Source, c: &Compiled) -> String {
    let mut out = String::from("/*\n");
    let mut lines = s.certificate.lines();
    lines.push(String::new());
    lines.push(format!("memory: {}", super::memory_words(&s.memory)));
    lines.push(format!(
        "determinisation: {:?}; {} nodes (domain tree {}, decision tree {}); checked exactly at every (mode, cell) before it was written",
        c.determinize,
        c.nodes(),
        c.domain.size(),
        c.decision.size()
    ));
    for l in lines {
        // no comment terminator inside the comment
        let line = format!(" * {}", l.replace("*/", "* /"));
        let _ = writeln!(out, "{}", line.trim_end());
    }
    out.push_str(" */\n");
    out
}

fn table_i32<const K: usize>(s: &mut String, decl: &str, rows: &[[i32; K]]) {
    let _ = writeln!(s, "{decl}[{}][{K}] = {{", rows.len().max(1));
    if rows.is_empty() {
        let _ = writeln!(s, "    {{{}}}", vec!["0"; K].join(", "));
    }
    for r in rows {
        let v: Vec<String> = r.iter().map(|x| x.to_string()).collect();
        let _ = writeln!(s, "    {{{}}},", v.join(", "));
    }
    s.push_str("};\n");
}

fn list<T: std::fmt::Display>(v: &[T]) -> String {
    if v.is_empty() {
        return "0".into();
    }
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The membership test of one proposition's set, as `Region::contains` decides it.
fn region_c(s: &mut String, fname: &str, r: &ddabs_common::sets::Region) {
    let _ = writeln!(s, "static int {fname}(const double x[])\n{{");
    if r.shapes.is_empty() {
        s.push_str("    (void)x;\n");
    }
    for shape in &r.shapes {
        match shape {
            Shape::Box(b) => {
                let conds: Vec<String> = (0..b.lo.len())
                    .map(|k| format!("x[{k}] >= {} && x[{k}] <= {}", lit(b.lo[k]), lit(b.hi[k])))
                    .collect();
                let _ = writeln!(s, "    if ({}) return 1;", conds.join(" && "));
            }
            Shape::Polytope(p) => {
                s.push_str("    {\n        int in = 1;\n");
                for (row, rhs) in p.h_mat.iter().zip(&p.h_vec) {
                    s.push_str("        {\n            double v = 0.0;\n");
                    for (j, a) in row.iter().enumerate() {
                        let _ = writeln!(s, "            v += {} * x[{j}];", lit(*a));
                    }
                    let op = if p.strict { "<" } else { "<=" };
                    let _ = writeln!(
                        s,
                        "            if (!(v {op} {})) in = 0;\n        }}",
                        lit(*rhs)
                    );
                }
                s.push_str("        if (in) return 1;\n    }\n");
            }
        }
    }
    s.push_str("    return 0;\n}\n");
}

/// The header and the source.
pub fn generate(c: &Compiled, t: &Tables, p: &str) -> (String, String) {
    let src = tables(c, t, p) + &step(&c.source, p) + &allowed(&c.source, p);
    (header(c, p), src)
}

/// The header.
fn header(c: &Compiled, p: &str) -> String {
    let s = &c.source;
    let g = &s.grid;
    let n = g.dim();
    let m = s.m;
    let up = p.to_uppercase();
    let mut h = comment(s, c);
    let _ = write!(
        h,
        "#ifndef {up}_H\n#define {up}_H\n\n#include <stdint.h>\n\n\
         /* state and input dimensions, inputs, modes */\n\
         #define {up}_N {n}\n#define {up}_M {m}\n#define {up}_INPUTS {}\n#define {up}_MODES {}\n\n\
         /* status codes: only {up}_OK comes with an input that carries the guarantee */\n\
         #define {up}_OK {}            /* u written: apply it */\n\
         #define {up}_MET {}           /* the specification is met here; no input needed, u untouched */\n\
         #define {up}_OUTSIDE ({})     /* no guarantee: outside the grid (outside X) or not a number */\n\
         #define {up}_NO_GUARANTEE ({}) /* no guarantee: outside the winning domain (of this mode) */\n\
         #define {up}_BROKEN ({})      /* no guarantee: the automaton rejected, the specification is broken */\n\n\
         /* the controller's memory: the automaton state or recurrence mode (0 without memory) */\n\
         typedef struct {{ uint32_t mode; }} {p}_state;\n\n\
         /* sets the memory to the start (mode 0) */\n\
         void {p}_init({p}_state *s);\n\n\
         /* one sampling instant: the input for state x in u, then the memory advances\n\
          * (only when the status is {up}_OK or {up}_MET); returns a status code */\n\
         int {p}_step({p}_state *s, const double x[{up}_N], double u[{up}_M]);\n\n\
         /* every input the controller allows at x in the current mode (ids into\n\
          * {p}_input_value; the first is the one {p}_step applies): the status, and on\n\
          * {up}_OK *inputs and *count; the memory does not change */\n\
         int {p}_allowed(const {p}_state *s, const double x[{up}_N], const uint32_t **inputs, int *count);\n\n\
         /* the value of each input id */\n\
         extern const double {p}_input_value[{up}_INPUTS][{up}_M];\n",
        s.inputs.len(),
        s.modes,
        status::OK,
        status::MET,
        status::OUTSIDE,
        status::NO_GUARANTEE,
        status::BROKEN,
    );
    if matches!(s.memory, Memory::None) {
        let _ = write!(
            h,
            "\n/* a controller without memory: {p}_step without the state */\n\
             int {p}_control(const double x[{up}_N], double u[{up}_M]);\n"
        );
    }
    h.push_str("\n#endif\n");
    h
}

/// The source up to the step: the certificate, the grid, the tables, the cell and tree lookups.
fn tables(c: &Compiled, t: &Tables, p: &str) -> String {
    let s = &c.source;
    let g = &s.grid;
    let n = g.dim();
    let up = p.to_uppercase();
    let mut src = comment(s, c);
    let _ = write!(src, "#include \"{p}.h\"\n\n");
    let edge0: Vec<String> = (0..n).map(|k| lit(g.edge0(k))).collect();
    let eta: Vec<String> = g.eta.iter().map(|v| lit(*v)).collect();
    let _ = writeln!(
        src,
        "/* the grid: cell index k of x is floor((x[k] - edge0[k]) / eta[k]), the last cell closed */\n\
         static const double {p}_edge0[{up}_N] = {{{}}};\n\
         static const double {p}_eta[{up}_N] = {{{}}};\n\
         static const uint32_t {p}_cells[{up}_N] = {{{}}};\n",
        edge0.join(", "),
        eta.join(", "),
        list(&g.n)
    );
    let _ = writeln!(
        src,
        "const double {p}_input_value[{up}_INPUTS][{up}_M] = {{"
    );
    for u in &s.inputs {
        let v: Vec<String> = u.iter().map(|x| lit(*x)).collect();
        let _ = writeln!(src, "    {{{}}},", v.join(", "));
    }
    src.push_str("};\n\n");
    src.push_str("/* nodes in preorder: {axis, threshold, right child}, index < threshold goes to the next node;\n * a leaf is {-1, leaf, 0}; axis N is the mode */\n");
    table_i32(
        &mut src,
        &format!("static const int32_t {p}_node"),
        &t.nodes,
    );
    src.push_str("/* leaves: {status, advance the mode, first input in the list, count} */\n");
    table_i32(
        &mut src,
        &format!("static const int32_t {p}_leaf"),
        &t.leaves,
    );
    let _ = writeln!(
        src,
        "static const uint32_t {p}_list[{}] = {{{}}};\n\
         /* per mode: the root of the domain tree, of the decision tree */\n\
         static const uint32_t {p}_droot[{up}_MODES] = {{{}}};\n\
         static const uint32_t {p}_root[{up}_MODES] = {{{}}};\n",
        t.list.len().max(1),
        list(&t.list),
        list(&t.domain_roots),
        list(&t.roots)
    );
    let _ = write!(
        src,
        "static int {p}_cell(const double x[{up}_N], uint32_t idx[{up}_N])\n{{\n\
         \x20   int k;\n\
         \x20   for (k = 0; k < {up}_N; ++k) {{\n\
         \x20       double t = (x[k] - {p}_edge0[k]) / {p}_eta[k];\n\
         \x20       if (!(t >= 0.0) || t > (double){p}_cells[k]) return 0;\n\
         \x20       idx[k] = (uint32_t)t;\n\
         \x20       if (idx[k] >= {p}_cells[k]) idx[k] = {p}_cells[k] - 1u;\n\
         \x20   }}\n\
         \x20   return 1;\n}}\n\n\
         static int32_t {p}_find(const uint32_t *root, uint32_t mode, const uint32_t idx[{up}_N])\n{{\n\
         \x20   int32_t i = (int32_t)root[mode];\n\
         \x20   while ({p}_node[i][0] >= 0) {{\n\
         \x20       int32_t a = {p}_node[i][0];\n\
         \x20       uint32_t v = a < {up}_N ? idx[a] : mode;\n\
         \x20       i = v < (uint32_t){p}_node[i][1] ? i + 1 : {p}_node[i][2];\n\
         \x20   }}\n\
         \x20   return {p}_node[i][1];\n}}\n\n\
         /* the leaf with the input in mode q at cell idx, or -1 and the status in *st */\n\
         static int32_t {p}_lookup(uint32_t q, const uint32_t idx[{up}_N], int *st)\n{{\n\
         \x20   int32_t l = {p}_find({p}_droot, q, idx);\n\
         \x20   if ({p}_leaf[l][0] != {up}_OK) {{ *st = {p}_leaf[l][0]; return -1; }}\n\
         \x20   l = {p}_find({p}_root, q, idx);\n\
         \x20   /* one tree for both (the domain's a single leaf), or an input */\n\
         \x20   if ({p}_leaf[l][0] != {up}_OK) {{ *st = {p}_leaf[l][0]; return -1; }}\n\
         \x20   if ({p}_leaf[l][3] < 1) {{ *st = {up}_NO_GUARANTEE; return -1; }}\n\
         \x20   *st = {up}_OK;\n\
         \x20   return l;\n}}\n\n\
         void {p}_init({p}_state *s)\n{{\n    s->mode = 0u;\n}}\n\n"
    );
    src
}

/// The step: the leaf, then the memory's move (the automaton reads the state's letter).
fn step(s: &Source, p: &str) -> String {
    let up = p.to_uppercase();
    let mut src = String::new();
    // the memory's step: what comes after the leaf
    match &s.memory {
        Memory::Automaton(a) => {
            for (i, r) in a.labels.iter().enumerate() {
                let _ = writeln!(
                    src,
                    "/* proposition {i}: {} */",
                    a.props[i].replace("*/", "* /")
                );
                region_c(&mut src, &format!("{p}_in_{i}"), r);
                src.push('\n');
            }
            let next: Vec<String> = a.next.iter().map(|v| v.to_string()).collect();
            let _ = writeln!(
                src,
                "/* the automaton: next[q * letters + letter], bit i of a letter is proposition i */\n\
                 static const uint32_t {p}_next[{}] = {{{}}};\n\
                 static const unsigned char {p}_met[{}] = {{{}}};\n\
                 static const unsigned char {p}_broken[{}] = {{{}}};\n",
                next.len(),
                next.join(", "),
                a.states,
                list(&a.met.iter().map(|&b| b as u8).collect::<Vec<_>>()),
                a.states,
                list(&a.broken.iter().map(|&b| b as u8).collect::<Vec<_>>()),
            );
            let _ = writeln!(
                src,
                "static uint32_t {p}_letter(const double x[{up}_N])\n{{\n    uint32_t l = 0u;"
            );
            for i in 0..a.labels.len() {
                let _ = writeln!(src, "    if ({p}_in_{i}(x)) l |= {}u;", 1u64 << i);
            }
            let _ = write!(
                src,
                "    return l;\n}}\n\n\
                 int {p}_step({p}_state *s, const double x[{up}_N], double u[{up}_M])\n{{\n\
                 \x20   uint32_t idx[{up}_N];\n\
                 \x20   uint32_t q, qn;\n\
                 \x20   int32_t l;\n\
                 \x20   int k, st;\n\
                 \x20   q = s->mode < {up}_MODES ? s->mode : 0u;\n\
                 \x20   qn = {p}_next[q * {}u + {p}_letter(x)];\n\
                 \x20   if ({p}_met[qn]) {{ s->mode = qn; return {up}_MET; }}\n\
                 \x20   if ({p}_broken[qn]) return {up}_BROKEN;\n\
                 \x20   if (!{p}_cell(x, idx)) return {up}_OUTSIDE;\n\
                 \x20   l = {p}_lookup(q, idx, &st);\n\
                 \x20   if (l < 0) return st;\n\
                 \x20   for (k = 0; k < {up}_M; ++k) u[k] = {p}_input_value[{p}_list[{p}_leaf[l][2]]][k];\n\
                 \x20   s->mode = qn;\n\
                 \x20   return {up}_OK;\n}}\n\n",
                a.letters()
            );
        }
        Memory::Recurrence { .. } | Memory::None => {
            let _ = write!(
                src,
                "int {p}_step({p}_state *s, const double x[{up}_N], double u[{up}_M])\n{{\n\
                 \x20   uint32_t idx[{up}_N];\n\
                 \x20   uint32_t q;\n\
                 \x20   int32_t l;\n\
                 \x20   int k, st;\n\
                 \x20   q = s->mode < {up}_MODES ? s->mode : 0u;\n\
                 \x20   if (!{p}_cell(x, idx)) return {up}_OUTSIDE;\n\
                 \x20   l = {p}_lookup(q, idx, &st);\n\
                 \x20   if (l < 0) return st;\n\
                 \x20   for (k = 0; k < {up}_M; ++k) u[k] = {p}_input_value[{p}_list[{p}_leaf[l][2]]][k];\n\
                 \x20   if ({p}_leaf[l][1]) s->mode = (q + 1u) % {up}_MODES;\n\
                 \x20   return {up}_OK;\n}}\n\n"
            );
        }
    }
    src
}

/// `NAME_allowed`, and `NAME_control` without memory.
fn allowed(s: &Source, p: &str) -> String {
    let up = p.to_uppercase();
    let mut src = String::new();
    let _ = write!(
        src,
        "int {p}_allowed(const {p}_state *s, const double x[{up}_N], const uint32_t **inputs, int *count)\n{{\n\
         \x20   uint32_t idx[{up}_N];\n\
         \x20   uint32_t q = s->mode < {up}_MODES ? s->mode : 0u;\n\
         \x20   int32_t l;\n\
         \x20   int st;\n\
         \x20   if (!{p}_cell(x, idx)) return {up}_OUTSIDE;\n\
         \x20   l = {p}_lookup(q, idx, &st);\n\
         \x20   if (l < 0) return st;\n\
         \x20   *inputs = &{p}_list[{p}_leaf[l][2]];\n\
         \x20   *count = {p}_leaf[l][3];\n\
         \x20   return {up}_OK;\n}}\n"
    );
    if matches!(s.memory, Memory::None) {
        let _ = write!(
            src,
            "\nint {p}_control(const double x[{up}_N], double u[{up}_M])\n{{\n\
             \x20   {p}_state s;\n\
             \x20   s.mode = 0u;\n\
             \x20   return {p}_step(&s, x, u);\n}}\n"
        );
    }
    src
}
