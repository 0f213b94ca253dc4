//! The FMU adapter against independent oracles, on the FMI standard's Reference FMUs built here
//! with the C compiler: StateSpace's co-simulation against `(I + hA)^N` (forward Euler at its
//! internal step h = 1e-3), its model exchange under the adapter's RK4 against the RK4 matrix
//! polynomial, VanDerPol (FMI 2.0 and 3.0) against the built-in `vanderpol`; and the refusals.

use ddabs_sim_adapters::fmu::desc::Version;
use ddabs_sim_adapters::fmu::{build, Fmu, FmuError, FmuSimulator, MapFile};
use ddabs_sim_adapters::Simulator;
use nalgebra::{DMatrix, DVector};
use std::path::PathBuf;
use std::sync::Arc;

/// Builds a Reference FMU once per test process.
fn fmu(model: &str, version: Version) -> PathBuf {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _g = LOCK.lock().unwrap_or_else(|p| p.into_inner());
    let dir =
        PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("fmus-{}", std::process::id()));
    let v = match version {
        Version::V2 => 2,
        Version::V3 => 3,
    };
    let out = dir.join(format!("{model}-fmi{v}.fmu"));
    if !out.exists() {
        build::reference_fmu(model, version, &out).unwrap();
    }
    out
}

fn open(path: &std::path::Path, map: &str) -> Result<Fmu, FmuError> {
    let m: MapFile = toml::from_str(map).unwrap();
    Fmu::with_map(path, &m, "the test's map")
}

const A: [[f64; 2]; 2] = [[0.0, 1.0], [-2.0, -0.5]];
const B: [f64; 2] = [0.0, 1.0];

fn statespace_map(interface: &str) -> String {
    format!(
        r#"
model = "statespace"
interface = "{interface}"
[state]
set = ["x"]
{set_in}
[input]
variables = ["u"]
[parameters]
n = 2
m = 1
r = 1
A = [[0.0, 1.0], [-2.0, -0.5]]
B = [0.0, 1.0]
[model_exchange]
steps = 8
"#,
        set_in = if interface == "co-simulation" {
            "set_in = \"event-mode\""
        } else {
            ""
        }
    )
}

fn points(k: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    // a small LCG: the points only need to spread
    let mut s = seed;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let xs = (0..2 * k).map(|_| 4.0 * next() - 2.0).collect();
    let us = (0..k).map(|_| 2.0 * next() - 1.0).collect();
    (xs, us)
}

#[test]
fn statespace_co_simulation_is_forward_euler_at_its_internal_step() {
    let f = Arc::new(
        open(
            &fmu("StateSpace", Version::V3),
            &statespace_map("co-simulation"),
        )
        .unwrap(),
    );
    assert_eq!(f.dims(), (2, 1, 0));
    let tau = 0.1;
    let sim = FmuSimulator::new(f.clone(), tau).unwrap();
    let (xs, us) = points(200, 1);
    let mut out = vec![0.0; xs.len()];
    sim.simulate(&xs, &us, &[], &mut out).unwrap();
    // oracle: x+ = P^N x + sum_j P^j h B u with P = I + hA, N = tau / h
    let h = 1e-3;
    let n_steps = (tau / h).round() as usize;
    let a = DMatrix::from_fn(2, 2, |i, j| A[i][j]);
    let p = DMatrix::identity(2, 2) + a * h;
    let b = DVector::from_column_slice(&B) * h;
    let mut pn = DMatrix::identity(2, 2);
    let mut g = DVector::zeros(2);
    for _ in 0..n_steps {
        g += &pn * &b;
        pn = &p * pn;
    }
    let mut worst: f64 = 0.0;
    for i in 0..200 {
        let x = DVector::from_column_slice(&xs[2 * i..2 * i + 2]);
        let e = &pn * x + &g * us[i];
        for d in 0..2 {
            worst = worst.max((out[2 * i + d] - e[d]).abs());
        }
    }
    assert!(worst < 1e-12, "largest difference from (I + hA)^N: {worst}");
    // the matrix exponential is not the FMU's map: Euler at h = 1e-3 is off by ~1e-4 here
    let exact = (DMatrix::from_fn(2, 2, |i, j| A[i][j]) * tau).exp();
    let x = DVector::from_column_slice(&xs[..2]);
    let off = (&exact * &x - &pn * &x).amax();
    assert!(off > 1e-6, "Euler and the exponential should differ: {off}");
    // one instance per thread in use, plus none for the probe (it is reused)
    assert!(f.instances_made() <= 2, "{} instances", f.instances_made());
}

#[test]
fn statespace_model_exchange_is_the_rk4_matrix_polynomial() {
    let f = Arc::new(
        open(
            &fmu("StateSpace", Version::V3),
            &statespace_map("model-exchange"),
        )
        .unwrap(),
    );
    let tau = 0.1;
    let sim = FmuSimulator::new(f, tau).unwrap();
    let (xs, us) = points(100, 2);
    let mut out = vec![0.0; xs.len()];
    sim.simulate(&xs, &us, &[], &mut out).unwrap();
    // RK4 on x' = Ax + Bu with step h: x+ = R x + S B u, R = sum_{k<=4} (hA)^k / k!,
    // S = h sum_{k<=3} (hA)^k / (k+1)!
    let h = tau / 8.0;
    let ha = DMatrix::from_fn(2, 2, |i, j| A[i][j]) * h;
    let i2 = DMatrix::<f64>::identity(2, 2);
    let ha2 = &ha * &ha;
    let ha3 = &ha2 * &ha;
    let ha4 = &ha3 * &ha;
    let r = &i2 + &ha + &ha2 / 2.0 + &ha3 / 6.0 + &ha4 / 24.0;
    let s = (&i2 + &ha / 2.0 + &ha2 / 6.0 + &ha3 / 24.0) * h;
    let mut rn = i2.clone();
    let mut g = DVector::zeros(2);
    let sb = &s * DVector::from_column_slice(&B);
    for _ in 0..8 {
        g = &r * g + &sb;
        rn = &r * rn;
    }
    let mut worst: f64 = 0.0;
    for i in 0..100 {
        let e = &rn * DVector::from_column_slice(&xs[2 * i..2 * i + 2]) + &g * us[i];
        for d in 0..2 {
            worst = worst.max((out[2 * i + d] - e[d]).abs());
        }
    }
    assert!(
        worst < 1e-12,
        "largest difference from the RK4 polynomial: {worst}"
    );
}

#[test]
fn vanderpol_fmus_agree_with_the_built_in_model() {
    let builtin = ddabs_sim_adapters::builtin("vanderpol", Some(0.1), &Default::default())
        .unwrap()
        .sim;
    let mut xs = Vec::new();
    for i in 0..21 {
        for j in 0..21 {
            xs.extend([-3.0 + 0.3 * i as f64, -4.0 + 0.4 * j as f64]);
        }
    }
    let k = xs.len() / 2;
    let mut reference = vec![0.0; xs.len()];
    builtin.simulate(&xs, &[], &[], &mut reference).unwrap();
    for version in [Version::V2, Version::V3] {
        let path = fmu("VanDerPol", version);
        // model exchange with the adapter's RK4 (10 steps, as the built-in): the same arithmetic
        let me = open(
            &path,
            r#"
model = "vanderpol"
interface = "model-exchange"
[state]
set = ["x0", "x1"]
"#,
        )
        .unwrap();
        let sim = FmuSimulator::new(Arc::new(me), 0.1).unwrap();
        let mut out = vec![0.0; xs.len()];
        sim.simulate(&xs, &[], &[], &mut out).unwrap();
        let worst = out
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            worst <= 1e-12,
            "{version} model exchange vs built-in: {worst}"
        );
        // co-simulation: forward Euler at h = 1e-2 inside the FMU, so within Euler's error
        let cs = open(
            &path,
            r#"
model = "vanderpol"
[state]
set = ["x0", "x1"]
"#,
        )
        .unwrap();
        let sim = FmuSimulator::new(Arc::new(cs), 0.1).unwrap();
        let mut out = vec![0.0; xs.len()];
        sim.simulate(&xs, &[], &[], &mut out).unwrap();
        let mut worst: f64 = 0.0;
        for i in 0..k {
            for d in 0..2 {
                // relative to the state's size: Euler's local error grows with |x''|
                let scale = 1.0 + reference[2 * i].abs().powi(3) + reference[2 * i + 1].abs();
                worst = worst.max((out[2 * i + d] - reference[2 * i + d]).abs() / scale);
            }
        }
        assert!(worst < 0.02, "{version} co-simulation vs built-in: {worst}");
        assert!(worst > 1e-6, "Euler should differ from RK4: {worst}");
        println!("{version} co-simulation: largest scaled difference {worst:.2e}");
    }
}

#[test]
fn a_state_the_fmu_does_not_take_is_an_error_naming_it() {
    // StateSpace never copies x0 into x at this commit of the Reference FMUs
    let map = statespace_map("co-simulation")
        .replace("set = [\"x\"]", "set = [\"x0\"]\nread = [\"x\"]")
        .replace("set_in = \"event-mode\"", "");
    let e = open(&fmu("StateSpace", Version::V3), &map)
        .err()
        .expect("refused");
    let msg = e.to_string();
    assert!(matches!(e, FmuError::StateNotTaken { .. }), "{msg}");
    assert!(
        msg.contains("x0 = [0.5, 0.5625] was set, x read back [0.0, 0.0]"),
        "{msg}"
    );
    // and setting x in initialisation mode is refused by the FMU, which says why
    let map = statespace_map("co-simulation").replace("set_in = \"event-mode\"", "");
    let msg = open(&fmu("StateSpace", Version::V3), &map)
        .err()
        .expect("refused")
        .to_string();
    assert!(
        msg.contains("fmi3SetFloat64 of the state x returned Error")
            && msg.contains("can only be set in Continuous Time Mode and Event Mode"),
        "{msg}"
    );
}

#[test]
fn the_map_is_checked_against_the_fmu() {
    let path = fmu("StateSpace", Version::V3);
    let base = statespace_map("co-simulation");
    let cases = [
        (
            base.replace("variables = [\"u\"]", "variables = [\"v\"]"),
            "no variable \"v\"",
        ),
        (
            base.replace("B = [0.0, 1.0]", "B = [0.0, 1.0, 2.0]"),
            "B: 3 value(s) given, the variable has 2",
        ),
        (base.replace("n = 2", "n = 2.5"), "n: an integer is needed"),
        (
            base.replace("variables = [\"u\"]", "variables = [\"y\"]"),
            "\"y\" has causality output",
        ),
        (
            base.replace("set = [\"x\"]", "set = [\"x\"]\nread = [\"u\"]"),
            "set has 2 values (x) but read has 1 (u)",
        ),
        (
            base.replace("variables = [\"u\"]", "variables = [\"x\"]"),
            "has causality local",
        ),
        (
            base.replace("model = \"statespace\"", "model = \"state space\""),
            "not a valid name on the bus",
        ),
        (
            base.replace("interface = \"co-simulation\"", "interface = \"both\""),
            "interface \"both\"",
        ),
    ];
    for (map, want) in cases {
        let msg = open(&path, &map).err().expect("refused").to_string();
        assert!(msg.contains(want), "{want:?} not in {msg:?}");
    }
    // model exchange: the state is the continuous states
    let map = statespace_map("model-exchange").replace("set = [\"x\"]", "set = [\"der(x)\"]");
    let msg = open(&path, &map).err().expect("refused").to_string();
    assert!(
        msg.contains("the FMU's continuous states, in order: [x]"),
        "{msg}"
    );
}

/// FMI 2 states are set before initialisation ends: only continuous Reals with initial exact or
/// approx may be (docs/fmu.md, "The map"); VanDerPol's x0 and x1 are, der(x0) (calculated) and the
/// parameter mu (fixed) are not.
#[test]
fn an_fmi2_state_must_be_a_continuous_real_with_initial_exact_or_approx() {
    let path = fmu("VanDerPol", Version::V2);
    let map = |set: &str| format!("model = \"vanderpol\"\n[state]\nset = {set}\n");
    if let Err(e) = open(&path, &map("[\"x0\", \"x1\"]")) {
        panic!("{e}");
    }
    for (set, says) in [
        (
            "[\"der(x0)\", \"x1\"]",
            "\"der(x0)\" has variability continuous and initial calculated",
        ),
        (
            "[\"x0\", \"mu\"]",
            "\"mu\" has variability fixed and initial exact",
        ),
    ] {
        let msg = open(&path, &map(set)).err().expect("refused").to_string();
        assert!(
            msg.contains(says) && msg.contains("initial = \"exact\" or \"approx\""),
            "{msg}"
        );
    }
}

#[test]
fn model_exchange_with_events_is_refused_and_co_simulation_serves() {
    let path = fmu("BouncingBall", Version::V3);
    let msg = open(
        &path,
        "interface = \"model-exchange\"\n[state]\nset = [\"h\", \"v\"]\n",
    )
    .err()
    .expect("refused")
    .to_string();
    assert!(msg.contains("1 event indicator(s)"), "{msg}");
    let f = open(&path, "[state]\nset = [\"h\", \"v\"]\n").unwrap();
    assert_eq!(f.name(), "BouncingBall");
    let sim = FmuSimulator::new(Arc::new(f), 0.1).unwrap();
    let mut out = [0.0; 2];
    sim.simulate(&[1.0, 0.0], &[], &[], &mut out).unwrap();
    // falling for 0.1 s from 1 m (g = 9.81), Euler at 1e-3: about 1 - g t^2 / 2
    assert!((out[0] - (1.0 - 9.81 * 0.01 / 2.0)).abs() < 2e-3, "{out:?}");
}

#[test]
fn not_an_fmu_is_a_clear_error() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let p = dir.join(format!("not-an-fmu-{}.fmu", std::process::id()));
    std::fs::write(&p, b"hello").unwrap();
    let msg = open(&p, "[state]\nset = [\"x\"]\n")
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("is not an FMU (an FMU is a zip archive)"),
        "{msg}"
    );
    std::fs::remove_file(&p).unwrap();
    let msg = open(&dir.join("missing.fmu"), "[state]\nset = [\"x\"]\n")
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("cannot open the FMU"), "{msg}");
}
