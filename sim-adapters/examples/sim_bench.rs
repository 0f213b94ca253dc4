//! The bare simulation floor: how long the built-in dcdc simulator alone needs for the samples of
//! `examples/dcdc.toml` (40,000 cells x 2 inputs x (N + 1) = 132.1 M successors, N = 1651), on all
//! cores, with no sampling, LP or bus.
//!
//! Run: `cargo run --release -p ddabs-sim-adapters --example sim_bench`

use ddabs_sim_adapters::{Dcdc, Simulator};
use rayon::prelude::*;
use std::time::Instant;

fn main() {
    let sim = Dcdc::new(0.5, 5);
    let pairs = 80_000usize;
    let per = 1652usize;
    let t = Instant::now();
    let sum: f64 = (0..pairs)
        .into_par_iter()
        .map(|p| {
            let xs: Vec<f64> = (0..per)
                .flat_map(|i| [0.7 + (p % 200) as f64 * 0.005 + i as f64 * 1e-6, 5.0])
                .collect();
            let us = vec![1.0 + (p % 2) as f64; per];
            let ws = vec![0.0; 2 * per];
            let mut out = vec![0.0; 2 * per];
            sim.simulate(&xs, &us, &ws, &mut out).unwrap();
            out[0]
        })
        .sum();
    let s = t.elapsed().as_secs_f64();
    let n = (pairs * per) as f64;
    println!(
        "{n:.4e} successors in {s:.3} s on {} threads: {:.3e} per second (checksum {sum:.3})",
        rayon::current_num_threads(),
        n / s
    );
}
