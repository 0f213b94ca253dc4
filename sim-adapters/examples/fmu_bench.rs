//! Successors per second through an FMU against the built-in model: the Reference FMU
//! `VanDerPol` (built here with the C compiler), FMI 2.0 and 3.0, co-simulation (one `doStep` of
//! τ = 0.1: ten Euler steps inside the FMU) and model exchange (the adapter's RK4, 10 steps: 40
//! derivative calls), against the built-in `vanderpol` (RK4, 10 steps), in batches of 256 as a
//! simulator node computes them, on 1 thread and on every core.
//!
//! Run: `cargo run --release -p ddabs-sim-adapters --example fmu_bench`

use ddabs_sim_adapters::fmu::{build, desc::Version, Fmu, FmuSimulator, MapFile};
use ddabs_sim_adapters::Simulator;
use rayon::prelude::*;
use std::sync::Arc;
use std::time::Instant;

fn rate(sim: &dyn Simulator, threads: usize, total: usize) -> f64 {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let batch = 256;
    let t = Instant::now();
    let sum: f64 = pool.install(|| {
        (0..total / batch)
            .into_par_iter()
            .map(|b| {
                let xs: Vec<f64> = (0..batch)
                    .flat_map(|i| {
                        let k = (b * batch + i) as f64;
                        [
                            -2.5 + (k * 0.618).fract() * 5.0,
                            -3.0 + (k * 0.414).fract() * 6.0,
                        ]
                    })
                    .collect();
                let mut out = vec![0.0; xs.len()];
                sim.simulate(&xs, &[], &[], &mut out).unwrap();
                out[0]
            })
            .sum()
    });
    std::hint::black_box(sum);
    total as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    let dir = std::env::temp_dir().join(format!("ddabs-fmu-bench-{}", std::process::id()));
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let builtin = ddabs_sim_adapters::builtin("vanderpol", Some(0.1), &Default::default())
        .unwrap()
        .sim;
    let total = 400_000;
    println!("successors per second, tau = 0.1, batches of 256 ({total} per row)");
    println!(
        "{:<44} {:>12} {:>12}",
        "simulator",
        "1 thread",
        format!("{cores} threads")
    );
    let row = |name: &str, sim: &dyn Simulator| {
        let one = rate(sim, 1, total);
        let all = rate(sim, cores, total);
        println!("{name:<44} {one:>12.3e} {all:>12.3e}");
    };
    row("built-in vanderpol (RK4, 10 steps)", builtin.as_ref());
    for (version, tag) in [(Version::V2, "2.0"), (Version::V3, "3.0")] {
        let path = build::reference_fmu(
            "VanDerPol",
            version,
            &dir.join(format!("VanDerPol-{tag}.fmu")),
        )
        .unwrap();
        for (interface, label) in [
            ("co-simulation", "co-simulation (Euler 1e-2 inside)"),
            ("model-exchange", "model exchange (adapter's RK4, 10)"),
        ] {
            let map: MapFile = toml::from_str(&format!(
                "model = \"vdp\"\ninterface = \"{interface}\"\n[state]\nset = [\"x0\", \"x1\"]\n"
            ))
            .unwrap();
            let fmu = Fmu::with_map(&path, &map, "bench").unwrap();
            let sim = FmuSimulator::new(Arc::new(fmu), 0.1).unwrap();
            row(&format!("FMI {tag} {label}"), &sim);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
