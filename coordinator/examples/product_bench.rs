//! Benchmark of the LTL product game: solves the product of a run's abstraction (its
//! `abstraction.bin`) and the automaton of an LTL configuration on the same grids, and prints
//! the time of each stage (labels, product game, the whole synthesis step) and the sizes.
//!
//! With `--compare OTHER.toml` (a built-in specification on the same grids, e.g. the reach-avoid
//! game the LTL formula refines), that game's synthesis step is timed on the same abstraction.
//!
//! Run: `cargo run --release -p ddabs-coordinator --example product_bench -- RUN_DIR CONFIG
//! [--compare OTHER.toml] [--repeats N]`
//! (docs/benchmarks.md, "The LTL product game", for the figures on the vehicle).

use anyhow::{bail, Context, Result};
use ddabs_common::{product, synthesis};
use std::time::Instant;

fn main() -> Result<()> {
    let usage = "usage: product_bench RUN_DIR CONFIG [--compare OTHER.toml] [--repeats N]";
    let mut args = std::env::args().skip(1);
    let (mut pos, mut compare, mut repeats) = (Vec::new(), None, 3usize);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--compare" => compare = Some(args.next().context(usage)?),
            "--repeats" => repeats = args.next().context(usage)?.parse().context("--repeats")?,
            _ => pos.push(a),
        }
    }
    if pos.len() != 2 {
        bail!(usage);
    }
    let dir = std::path::Path::new(&pos[0]);
    let config = std::path::Path::new(&pos[1]);
    let r = parse(config)?;
    let Some(ltl) = r.spec.ltl() else {
        bail!("{}: not an LTL specification", config.display());
    };
    let t = Instant::now();
    let f = ddabs_coordinator::pipeline::output::read_abstraction(&dir.join("abstraction.bin"))?;
    let read = t.elapsed().as_secs_f64();
    if f.state_grid != r.state_grid {
        bail!(
            "{} holds another state grid than {}",
            dir.display(),
            config.display()
        );
    }
    let grid = r.state_grid.clone();
    let abs = &f.abstraction;
    println!(
        "abstraction: {} cells x {} inputs, {} valid pairs (read in {read:.1} s); automaton: {} \
         states, {:?}",
        abs.n_x,
        abs.n_u,
        abs.valid_pairs(),
        ltl.dfa.states,
        ltl.dfa.fragment
    );
    let mut best = [f64::INFINITY; 3];
    let mut won = 0;
    for _ in 0..repeats {
        let t = Instant::now();
        let labels = synthesis::cell_labels(ltl, &grid);
        let tl = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let prod = product::solve(abs, &ltl.dfa, &labels);
        let tp = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let solved = synthesis::solve_game(&r, &grid, abs);
        let ts = t.elapsed().as_secs_f64();
        won = (0..abs.n_x).filter(|&c| prod.wins_from_start(c)).count();
        assert_eq!(won, solved.game.winning.iter().filter(|&&w| w).count());
        for (b, v) in best.iter_mut().zip([tl, tp, ts]) {
            *b = b.min(v);
        }
    }
    if let Some(other) = compare {
        let o = parse(std::path::Path::new(&other))?;
        if o.state_grid != r.state_grid {
            bail!("{other} has another state grid than {}", config.display());
        }
        let mut tb = f64::INFINITY;
        let mut won = 0;
        for _ in 0..repeats {
            let t = Instant::now();
            let solved = synthesis::solve_game(&o, &grid, abs);
            tb = tb.min(t.elapsed().as_secs_f64());
            won = solved.game.winning.iter().filter(|&&w| w).count();
        }
        println!(
            "{other} ({:?}): winning cells {won}, best of {repeats}: synthesis step {tb:.2} s",
            o.spec.kind()
        );
    }
    println!(
        "winning cells (from the automaton's start): {won}\n\
         best of {repeats}: labels {:.2} s, product game {:.2} s, synthesis step (labels, game, \
         controller) {:.2} s",
        best[0], best[1], best[2]
    );
    Ok(())
}

fn parse(config: &std::path::Path) -> Result<ddabs_common::config::Resolved> {
    let text =
        std::fs::read_to_string(config).with_context(|| format!("reading {}", config.display()))?;
    Ok(ddabs_coordinator::pipeline::model::parse_in(
        &text,
        config.parent().unwrap_or(std::path::Path::new(".")),
    )?)
}
