//! LP benchmark: solves per second of the row LP for the DC-DC size (n = 2, N ≈ 2200) and a
//! 3-state size (N ≈ 3500), for the closed form, the active-set simplex (forced by objective
//! weights below the sample spread) and clarabel on the full LP, in the same run.
//!
//! Run: `cargo run --release -p ddabs-common --example lp_bench`

use ddabs_common::lp::RowLp;
use ddabs_common::rng::{key, point_in_box, Stream};
use std::time::Instant;

struct Inst {
    d: Vec<f64>,
    e: Vec<f64>,
    n: usize,
}

fn instance(seed: u64, n: usize, ns: usize) -> Inst {
    // samples of a linear map in a cell of radius 0.0025: e_i = |A (x_i - x̂)|_0 + gamma
    let r = 0.0025;
    let lo = vec![-r; n];
    let hi = vec![r; n];
    let mut p = vec![0.0; n];
    let mut d = Vec::with_capacity(ns * n);
    let mut e = Vec::with_capacity(ns);
    for i in 0..ns {
        point_in_box(key(seed, Stream::Nominal, 0, 0, i as u64), &lo, &hi, &mut p);
        let v: f64 = p
            .iter()
            .enumerate()
            .map(|(j, x)| x * (1.0 - 0.3 * j as f64))
            .sum();
        d.extend(p.iter().map(|x| x.abs()));
        e.push(v.abs() + 0.0005);
    }
    Inst { d, e, n }
}

fn bench(name: &str, inst: &Inst, weights: &[f64], which: &str, reps: usize) -> f64 {
    let lp = RowLp {
        d: &inst.d,
        e: &inst.e,
        n_a: inst.n,
        c_a: weights,
        c_b: 1.0,
        l: 1.1,
        theta_max: 1e9,
    };
    let t = Instant::now();
    let mut obj = 0.0;
    for _ in 0..reps {
        let s = match which {
            "auto" => lp.solve(),
            "simplex" => lp.solve_simplex().expect("simplex"),
            _ => lp.solve_clarabel(),
        };
        obj += s.objective;
    }
    let per = t.elapsed().as_secs_f64() / reps as f64;
    println!(
        "{name:<34} {which:<8} {:>10.1} solves/s  {:>9.2} µs/solve  objective {:.9}",
        1.0 / per,
        per * 1e6,
        obj / reps as f64
    );
    per
}

fn main() {
    for &(n, ns) in &[(2usize, 2200usize), (3, 3500)] {
        let inst = instance(1, n, ns);
        let radius = vec![0.0025; n];
        let small = vec![0.0005; n]; // weights below the spread: theta_1 > 0 pays, the LP is needed
        println!("n = {n}, N = {ns}");
        let cf = bench(
            "  radius objective (closed form)",
            &inst,
            &radius,
            "auto",
            20_000,
        );
        let sx = bench("  finer weights (simplex)", &inst, &small, "simplex", 2_000);
        let cl = bench(
            "  finer weights (clarabel full LP)",
            &inst,
            &small,
            "clarabel",
            50,
        );
        println!(
            "  speed-up over clarabel: simplex {:.0}x, closed form {:.0}x\n",
            cl / sx,
            cl / cf
        );
    }
}
