//! Benchmark of the synthesis stage on every core count: rebuilds a run's abstraction from the
//! growth bounds in its `abstraction.bin` and solves the game of each given configuration (on
//! the same grids: the run's own, or another specification, e.g. an LTL formula over the
//! vehicle's grid) on rayon pools of the given sizes, and prints the best time of each step.
//! Every pool size must give the same abstraction and the same game, bit for bit; the benchmark
//! fails otherwise.
//!
//! Run: `cargo run --release -p ddabs-coordinator --example synthesis_bench -- RUN_DIR CONFIG
//! [CONFIG ...] [--threads 1,2] [--repeats N]`
//! (docs/benchmarks.md, "Games on every core", for the figures on the vehicle).

use anyhow::{bail, Context, Result};
use ddabs_common::synthesis::{self, Bounds};
use std::time::Instant;

fn main() -> Result<()> {
    let usage = "usage: synthesis_bench RUN_DIR CONFIG [CONFIG ...] [--threads 1,2] [--repeats N]";
    let mut args = std::env::args().skip(1);
    let (mut pos, mut threads, mut repeats) = (Vec::new(), vec![1usize, 2], 3usize);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--threads" => {
                threads = args
                    .next()
                    .context(usage)?
                    .split(',')
                    .map(|t| t.parse::<usize>().context("--threads"))
                    .collect::<Result<_>>()?
            }
            "--repeats" => repeats = args.next().context(usage)?.parse().context("--repeats")?,
            _ => pos.push(a),
        }
    }
    if pos.len() < 2 {
        bail!(usage);
    }
    let dir = std::path::Path::new(&pos[0]);
    let t = Instant::now();
    let f = ddabs_coordinator::pipeline::output::read_abstraction(&dir.join("abstraction.bin"))?;
    let abs = &f.abstraction;
    println!(
        "{}: {} cells x {} inputs, {} valid pairs (read in {:.1} s)",
        dir.display(),
        abs.n_x,
        abs.n_u,
        abs.valid_pairs(),
        t.elapsed().as_secs_f64()
    );
    let status: Vec<_> = abs.statuses().collect();
    let bounds = Bounds {
        center: f.center.clone(),
        radius: f.radius.clone(),
    };
    let grid = &f.state_grid;
    let mut first_abs = None;
    for config in &pos[1..] {
        let r = parse(std::path::Path::new(config))?;
        if &r.state_grid != grid {
            bail!("{config} has another state grid than {}", dir.display());
        }
        let mut first_game = None;
        for &n in &threads {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build()?;
            let (mut tb, mut tg) = (f64::INFINITY, f64::INFINITY);
            for _ in 0..repeats {
                let (built, solved, b, g) = pool.install(|| {
                    let t = Instant::now();
                    let built = synthesis::build_abstraction(grid, abs.n_u, &status, &bounds);
                    let b = t.elapsed().as_secs_f64();
                    let t = Instant::now();
                    let solved = synthesis::solve_game(&r, grid, &built);
                    (built, solved, b, t.elapsed().as_secs_f64())
                });
                tb = tb.min(b);
                tg = tg.min(g);
                if built != *first_abs.get_or_insert_with(|| built.clone()) {
                    bail!("{n} threads built another abstraction");
                }
                if solved.game != *first_game.get_or_insert_with(|| solved.game.clone()) {
                    bail!("{config}: {n} threads solved another game");
                }
            }
            let won = first_game.as_ref().map_or(0, |g| g.winning_cells());
            println!(
                "{config} ({:?}), {n} thread(s): winning cells {won}; best of {repeats}: \
                 abstraction {tb:.2} s, game {tg:.2} s",
                r.spec.kind()
            );
        }
    }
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
