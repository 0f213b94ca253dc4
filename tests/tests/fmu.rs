//! A whole run on an FMU: the Reference FMU `StateSpace` (built here with the C compiler) served
//! by the FMU adapter, with the example's own configuration and map. Every post of every valid
//! pair must contain the exact interval hull of the FMU's map over the cell — `(I + hA)^N x +
//! sum_j (I + hA)^j h B u`, forward Euler at the FMU's internal step h = 1e-3, computed here
//! independently — and the closed loop of the controller, simulated through the same oracle,
//! must meet the specification.

use ddabs_common::config::Resolved;
use ddabs_coordinator::pipeline::executor::InProcess;
use ddabs_coordinator::pipeline::run::run_with;
use ddabs_sim_adapters::fmu::{build, desc::Version, Fmu, FmuSimulator};
use nalgebra::{DMatrix, DVector};
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn a_reach_avoid_run_on_the_statespace_fmu_holds_against_the_exact_map() {
    let dir =
        PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("fmu-run-{}", std::process::id()));
    let path =
        build::reference_fmu("StateSpace", Version::V3, &dir.join("StateSpace.fmu")).unwrap();
    let fmu = Arc::new(Fmu::open(&path, &root().join("examples/fmu/statespace.map.toml")).unwrap());
    let text = std::fs::read_to_string(root().join("examples/statespace-fmu.toml")).unwrap();
    let r = Resolved::parse(&text).unwrap();
    let tau = r.config.system.tau.unwrap();
    let sim = FmuSimulator::new(fmu, tau).unwrap();
    let mut exec = InProcess::new(std::sync::Arc::new(sim), None, None).unwrap();
    let out = run_with(&r, &Default::default(), &mut exec).unwrap();
    // the oracle: A, B as the map gives them
    let (a, b) = (
        DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -2.0, -0.5]),
        DVector::from_column_slice(&[0.0, 1.0]),
    );
    let h = 1e-3;
    let steps = (tau / h).round() as usize;
    let p = DMatrix::identity(2, 2) + &a * h;
    let mut pn = DMatrix::<f64>::identity(2, 2);
    let mut g = DVector::<f64>::zeros(2);
    for _ in 0..steps {
        g += &pn * &b * h;
        pn = &p * pn;
    }
    let grid = &out.grid;
    let n_u = r.input_grid.len();
    let (mut checked, mut widest) = (0, 0.0f64);
    for c in 0..grid.len() {
        let cell = grid.cell_box(c);
        let xc = DVector::from_fn(2, |d, _| 0.5 * (cell.lo[d] + cell.hi[d]));
        let rc = DVector::from_fn(2, |d, _| 0.5 * (cell.hi[d] - cell.lo[d]));
        for u in 0..n_u {
            let pair = c * n_u + u;
            if !out.abstraction.valid(pair) {
                continue;
            }
            let uv = r.input_grid.center_vec(u)[0];
            let center = &pn * &xc + &g * uv;
            let radius = pn.abs() * &rc;
            for d in 0..2 {
                let (pc, pr) = (
                    out.bounds.in_memory().unwrap().center[pair * 2 + d],
                    out.bounds.in_memory().unwrap().radius[pair * 2 + d],
                );
                let (lo, hi) = (center[d] - radius[d], center[d] + radius[d]);
                assert!(
                    pc - pr <= lo + 1e-12 && hi - 1e-12 <= pc + pr,
                    "cell {c}, u = {uv}: exact hull [{lo}, {hi}] not inside the post [{}, {}]",
                    pc - pr,
                    pc + pr
                );
                widest = widest.max(pr / radius[d]);
            }
            checked += 1;
        }
    }
    assert!(checked > 20_000, "{checked} valid pairs checked");
    println!("{checked} posts hold; the widest is {widest:.3}x the exact radius");
    assert!(out.game.winning_cells() > 0, "{}", out.summary.result);
    // the closed loop through the oracle from the initial state meets the specification
    let ddabs_common::config::Spec::ReachAvoid(spec) = &r.spec else {
        panic!("the example is a reach-avoid specification")
    };
    let init = r.initial.clone().expect("the example has an initial state");
    let mut x = DVector::from_column_slice(&init);
    let mut reached = None;
    for k in 0..500 {
        if spec.target.contains(x.as_slice()) {
            reached = Some(k);
            break;
        }
        assert!(
            !spec.avoid.contains(x.as_slice()),
            "step {k}: {x} in the obstacle"
        );
        let c = grid
            .cell_of(x.as_slice())
            .expect("the closed loop stays in X");
        let u = out.game.controller.inputs(0, c)[0];
        x = &pn * x + &g * r.input_grid.center_vec(u)[0];
    }
    let steps = reached.expect("the closed loop reaches the target");
    println!("the closed loop from {init:?} reaches the target in {steps} steps");
    let _ = std::fs::remove_dir_all(&dir);
}
