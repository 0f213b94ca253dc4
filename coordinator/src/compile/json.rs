//! The JSON target: the checked tree itself, for other tools (format in docs/compile.md).

use super::load::Memory;
use super::{Compiled, Tables};
use anyhow::Result;
use std::path::Path;

/// The document.
pub fn document(c: &Compiled, t: &Tables) -> serde_json::Value {
    let s = &c.source;
    let g = &s.grid;
    let memory = match &s.memory {
        Memory::None => serde_json::json!({ "kind": "none" }),
        Memory::Recurrence { modes } => serde_json::json!({ "kind": "recurrence", "modes": modes }),
        Memory::Automaton(a) => serde_json::json!({
            "kind": "automaton",
            "states": a.states,
            "start": 0,
            "propositions": a.props,
            "labels": a.labels,
            "letters": a.letters(),
            "next": a.next,
            "met": a.met,
            "broken": a.broken,
        }),
    };
    serde_json::json!({
        "format": "ddabs-compiled-controller",
        "version": 1,
        "certificate": {
            "source": s.certificate.source,
            "ddabs_version": s.certificate.ddabs_version,
            "facts": s.certificate.facts.iter().map(|(k, v)| serde_json::json!([k, v])).collect::<Vec<_>>(),
            "confidence": s.certificate.confidence,
        },
        "checked": "exactly, at every (mode, cell), before this file was written",
        "determinize": c.determinize,
        "grid": {
            "edge0": (0..g.dim()).map(|k| g.edge0(k)).collect::<Vec<_>>(),
            "eta": g.eta,
            "cells": g.n,
            "convention": g.convention,
        },
        "n": g.dim(),
        "m": s.m,
        "inputs": s.inputs,
        "modes": s.modes,
        "memory": memory,
        "status": {
            "ok": super::status::OK,
            "met": super::status::MET,
            "outside": super::status::OUTSIDE,
            "no_guarantee": super::status::NO_GUARANTEE,
            "broken": super::status::BROKEN,
        },
        "domain_roots": t.domain_roots,
        "roots": t.roots,
        "nodes": t.nodes,
        "leaves": t.leaves,
        "list": t.list,
    })
}

/// Writes the document to `out`; its bytes.
pub fn write(c: &Compiled, t: &Tables, out: &Path) -> Result<u64> {
    let text = serde_json::to_string(&document(c, t))? + "\n";
    super::write_file(out, text.as_bytes())
}
