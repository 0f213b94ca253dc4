//! `ddabs-sim`: the [`Simulator`] contract and the built-in models, with no bus, no FFI and no
//! files: a program that implements a simulator, or calls one, needs nothing else.
//!
//! A simulator is a black box `phi(x, u, w)`: the state after one sampling time τ from `x` under
//! the input `u` held constant and the disturbance `w` held constant. Calls are batched.
//!
//! Built-in models (constants from docs/design.md and the paper):
//! - [`Dcdc`]: SCOTS v0.2's boost converter, two modes, additive disturbance, RK4 with 5 steps.
//! - [`Vehicle`]: the kinematic vehicle of SCOTS, additive disturbance, RK4 with 10 steps.
//! - [`Power3a3m`]: the paper's three-state reduction of the three-area three-machine power system,
//!   exact discretisation (matrix exponential) or RK4.
//! - [`VanDerPol`]: the Van der Pol oscillator, RK4.
//! - [`Rooms`]: four heated rooms in a ring (Fehnker and Ivančić's room-heating benchmark), linear.
//! - [`CartPole`]: a cart on a track with a pole (Barto, Sutton and Anderson 1983, Florian's
//!   corrected equations), four states, RK4.
//!
//! Each model also exposes SCOTS's model-based growth bound ([`ModelBased`]), and the linear ones
//! their exact affine discretisation ([`Linear`]) so that tests and baselines can compute exact
//! reachable sets. [`BUILTIN_TABLE`] gives every built-in model's dimensions and default τ
//! without building it.

#![warn(missing_docs)]

/// The one way ddabs builds a thread pool: `threads` threads, or rayon's default (one per core)
/// when `None` or 0. The roles' sampling and solver work runs in such a pool; the coordinator's
/// abstraction, games and output files run on the pool of the thread that calls them (in `ddabs
/// run`, rayon's global one: every core).
pub fn thread_pool(
    threads: Option<usize>,
) -> Result<rayon::ThreadPool, rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
}

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// What a simulator offers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SystemInfo {
    /// Model key.
    pub name: String,
    /// State dimension n.
    pub state_dim: usize,
    /// Input dimension.
    pub input_dim: usize,
    /// Disturbance dimension.
    pub dist_dim: usize,
    /// Sampling time τ.
    pub tau: f64,
}

/// Errors of a simulator call.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SimError {
    /// Array lengths do not fit the model's dimensions.
    #[error("batch has inconsistent lengths: {0}")]
    Shape(String),
    /// Unknown model or bad option.
    #[error("{0}")]
    Config(String),
    /// The simulator could not compute a batch (e.g. an FMU call failed).
    #[error("{0}")]
    Failed(String),
}

/// Checks a batch's lengths against a simulator's dimensions; returns the number of points.
pub fn check_batch(
    info: &SystemInfo,
    xs: &[f64],
    us: &[f64],
    ws: &[f64],
    out: &[f64],
) -> Result<usize, SimError> {
    let (n, m, nw) = (info.state_dim, info.input_dim, info.dist_dim);
    if n == 0 || !xs.len().is_multiple_of(n) {
        return Err(SimError::Shape(format!(
            "{} state values for dimension {n}",
            xs.len()
        )));
    }
    let k = xs.len() / n;
    if us.len() != k * m || ws.len() != k * nw || out.len() != k * n {
        return Err(SimError::Shape(format!(
            "{k} states but {} inputs, {} disturbances and {} outputs (dimensions {m}, {nw}, {n})",
            us.len(),
            ws.len(),
            out.len()
        )));
    }
    Ok(k)
}

/// The simulator contract: a batch of `(x, u, w)` in, successors out.
pub trait Simulator: Send + Sync {
    /// Dimensions and τ.
    fn info(&self) -> SystemInfo;

    /// Successors of a batch: `xs` is `N x n`, `us` `N x m`, `ws` `N x n_w` (row-major), `out`
    /// `N x n`. A successor may be non-finite (the caller treats that as data).
    fn simulate(
        &self,
        xs: &[f64],
        us: &[f64],
        ws: &[f64],
        out: &mut [f64],
    ) -> Result<(), SimError> {
        let info = self.info();
        let (n, m, nw) = (info.state_dim, info.input_dim, info.dist_dim);
        let k = check_batch(&info, xs, us, ws, out)?;
        for i in 0..k {
            self.step(
                &xs[i * n..(i + 1) * n],
                &us[i * m..(i + 1) * m],
                &ws[i * nw..(i + 1) * nw],
                &mut out[i * n..(i + 1) * n],
            );
        }
        Ok(())
    }

    /// One successor (dimensions already checked).
    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]);
}

/// SCOTS's model-based growth bound: the post radius after τ from radius `r` under input `u`
/// with disturbance bound `w_bar`, from the model's Jacobian bound L(u).
pub trait ModelBased {
    /// Radius after one step, into `out` (the state's dimension).
    fn growth_bound_into(&self, r: &[f64], u: &[f64], w_bar: &[f64], out: &mut [f64]);

    /// Radius after one step.
    fn growth_bound(&self, r: &[f64], u: &[f64], w_bar: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; r.len()];
        self.growth_bound_into(r, u, w_bar, &mut out);
        out
    }

    /// For a model that is its own simulator: the undisturbed successor of `x` under `u` into `c`
    /// (what its [`Simulator::step`] gives with w = 0) and the growth bound of `r` into `rad`,
    /// computed together (the two integrations are independent, so one loop lets the processor
    /// overlap them), bit for bit what the two calls give. `false`: not provided, make the calls.
    fn successor_and_growth(
        &self,
        _x: &[f64],
        _u: &[f64],
        _r: &[f64],
        _w_bar: &[f64],
        _c: &mut [f64],
        _rad: &mut [f64],
    ) -> bool {
        false
    }
}

/// An affine discrete-time map `x' = Phi x + c(u) + G w` (exact for linear ODEs).
pub trait Linear {
    /// `(Phi, c(u), G)` for input `u`.
    fn affine(&self, u: &[f64]) -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>);

    /// The exact interval hull of the reachable set from the box `center ± r` under any
    /// `w ∈ [-w_bar, w_bar]`: (centre, radius).
    fn exact_hull(
        &self,
        center: &[f64],
        r: &[f64],
        u: &[f64],
        w_bar: &[f64],
    ) -> (Vec<f64>, Vec<f64>) {
        let (phi, c, g) = self.affine(u);
        let n = center.len();
        let x = DVector::from_column_slice(center);
        let y = &phi * x + c;
        let mut rad = vec![0.0; n];
        for i in 0..n {
            let mut s = 0.0;
            for j in 0..n {
                s += phi[(i, j)].abs() * r[j];
            }
            for j in 0..w_bar.len() {
                s += g[(i, j)].abs() * w_bar[j];
            }
            rad[i] = s;
        }
        (y.as_slice().to_vec(), rad)
    }
}

/// `(e^{A τ}, ∫_0^τ e^{A s} ds)` via the exponential of the augmented matrix `[[A, I], [0, 0]]`.
pub fn exp_and_integral(a: &DMatrix<f64>, tau: f64) -> (DMatrix<f64>, DMatrix<f64>) {
    let n = a.nrows();
    let mut m = DMatrix::zeros(2 * n, 2 * n);
    m.view_mut((0, 0), (n, n)).copy_from(&(a * tau));
    for i in 0..n {
        m[(i, n + i)] = tau;
    }
    let e = m.exp();
    (
        e.view((0, 0), (n, n)).into_owned(),
        e.view((0, n), (n, n)).into_owned(),
    )
}

/// Classic RK4 over `steps` equal steps of `ẋ = f(x)`, on a fixed-size state (no allocation).
#[inline]
pub fn rk4<const N: usize>(
    x: &mut [f64; N],
    tau: f64,
    steps: usize,
    f: impl Fn(&[f64; N], &mut [f64; N]),
) {
    let h = tau / steps as f64;
    let mut k1 = [0.0; N];
    let mut k2 = [0.0; N];
    let mut k3 = [0.0; N];
    let mut k4 = [0.0; N];
    let mut t = [0.0; N];
    for _ in 0..steps {
        f(x, &mut k1);
        for i in 0..N {
            t[i] = x[i] + 0.5 * h * k1[i];
        }
        f(&t, &mut k2);
        for i in 0..N {
            t[i] = x[i] + 0.5 * h * k2[i];
        }
        f(&t, &mut k3);
        for i in 0..N {
            t[i] = x[i] + h * k3[i];
        }
        f(&t, &mut k4);
        for i in 0..N {
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
    }
}

/// Copies a slice into a fixed-size array (the caller has checked the length).
#[inline]
fn arr<const N: usize>(x: &[f64]) -> [f64; N] {
    let mut a = [0.0; N];
    a.copy_from_slice(&x[..N]);
    a
}

/// The most integration steps a built-in model takes per sampling interval.
pub const MAX_STEPS: usize = 100_000;

fn opt_usize(options: &toml::Table, key: &str, default: usize) -> Result<usize, SimError> {
    match options.get(key) {
        None => Ok(default),
        Some(toml::Value::Integer(v)) if *v >= 1 && *v as u64 <= MAX_STEPS as u64 => Ok(*v as usize),
        Some(v) => Err(SimError::Config(format!(
            "option `{key}` must be an integer from 1 to {MAX_STEPS}, got {v} (every simulation would take \
             that many integration steps)"
        ))),
    }
}

fn check_options(options: &toml::Table, model: &str, allowed: &[&str]) -> Result<(), SimError> {
    for k in options.keys() {
        if !allowed.contains(&k.as_str()) {
            return Err(SimError::Config(format!(
                "unknown option `{k}` for model `{model}` (known: {})",
                if allowed.is_empty() {
                    "none".to_string()
                } else {
                    allowed.join(", ")
                }
            )));
        }
    }
    Ok(())
}

/// SCOTS v0.2's DC-DC boost converter: `ẋ = A_u x + b + w`, u ∈ {1, 2} picks the mode.
#[derive(Clone, Debug)]
pub struct Dcdc {
    /// τ.
    pub tau: f64,
    /// RK4 steps.
    pub steps: usize,
    a: [DMatrix<f64>; 2],
    b: [f64; 2],
}

impl Dcdc {
    /// The model with τ (default 0.5) and RK4 steps (default 5).
    pub fn new(tau: f64, steps: usize) -> Dcdc {
        let (xc, xl, rc, rl, ro, vs) = (70.0, 3.0, 0.005, 0.05, 1.0, 1.0);
        let a1 = DMatrix::from_row_slice(2, 2, &[-rl / xl, 0.0, 0.0, -1.0 / (xc * (ro + rc))]);
        let a2 = DMatrix::from_row_slice(
            2,
            2,
            &[
                -(1.0 / xl) * (rl + ro * rc / (ro + rc)),
                -(1.0 / xl) * (ro / (5.0 * (ro + rc))),
                (1.0 / xc) * 5.0 * ro / (ro + rc),
                -(1.0 / xc) * (1.0 / (ro + rc)),
            ],
        );
        Dcdc {
            tau,
            steps,
            a: [a1, a2],
            b: [vs / xl, 0.0],
        }
    }

    fn mode(u: &[f64]) -> usize {
        // u = 1 -> mode 0, u = 2 -> mode 1 (nearest)
        if u[0] < 1.5 {
            0
        } else {
            1
        }
    }

    /// The system matrix of the mode chosen by `u`.
    pub fn matrix(&self, u: &[f64]) -> &DMatrix<f64> {
        &self.a[Self::mode(u)]
    }
}

impl Simulator for Dcdc {
    fn info(&self) -> SystemInfo {
        SystemInfo {
            name: "dcdc".into(),
            state_dim: 2,
            input_dim: 1,
            dist_dim: 2,
            tau: self.tau,
        }
    }

    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]) {
        let a = &self.a[Self::mode(u)];
        let (a00, a01, a10, a11) = (a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)]);
        let (b0, b1) = (self.b[0] + w[0], self.b[1] + w[1]);
        let mut s2 = arr::<2>(x);
        rk4(&mut s2, self.tau, self.steps, |s, d| {
            d[0] = a00 * s[0] + a01 * s[1] + b0;
            d[1] = a10 * s[0] + a11 * s[1] + b1;
        });
        out.copy_from_slice(&s2);
    }
}

impl Linear for Dcdc {
    fn affine(&self, u: &[f64]) -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>) {
        let (phi, gam) = exp_and_integral(&self.a[Self::mode(u)], self.tau);
        let c = &gam * DVector::from_column_slice(&self.b);
        (phi, c, gam)
    }
}

/// SCOTS's Jacobian bound: diagonal as is, off-diagonal entries in absolute value.
pub fn jacobian_bound(a: &DMatrix<f64>) -> DMatrix<f64> {
    let mut l = a.clone();
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            if i != j {
                l[(i, j)] = a[(i, j)].abs();
            }
        }
    }
    l
}

impl ModelBased for Dcdc {
    /// SCOTS's dcdc: `ṙ = L(u) r + w̄` integrated with the same RK4 as the state.
    fn growth_bound_into(&self, r: &[f64], u: &[f64], w_bar: &[f64], out: &mut [f64]) {
        // jacobian_bound's entries, without its allocation (this runs once a pair)
        let a = &self.a[Self::mode(u)];
        let (l00, l01, l10, l11) = (a[(0, 0)], a[(0, 1)].abs(), a[(1, 0)].abs(), a[(1, 1)]);
        let wb = |i: usize| w_bar.get(i).copied().unwrap_or(0.0);
        let (wb0, wb1) = (wb(0), wb(1));
        let mut s2 = arr::<2>(r);
        rk4(&mut s2, self.tau, self.steps, |s, d| {
            d[0] = l00 * s[0] + l01 * s[1] + wb0;
            d[1] = l10 * s[0] + l11 * s[1] + wb1;
        });
        out.copy_from_slice(&s2);
    }

    /// The state and the radius as one 4-D RK4: every component's arithmetic is that of its own
    /// integration (RK4 works coordinate by coordinate, and neither part's derivative reads the
    /// other's), so the results are bit for bit those of `step` and `growth_bound_into`.
    fn successor_and_growth(
        &self,
        x: &[f64],
        u: &[f64],
        r: &[f64],
        w_bar: &[f64],
        c: &mut [f64],
        rad: &mut [f64],
    ) -> bool {
        let a = &self.a[Self::mode(u)];
        let (a00, a01, a10, a11) = (a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)]);
        let (l00, l01, l10, l11) = (a00, a01.abs(), a10.abs(), a11);
        // w = 0 in the state's drift, as `step` with a zero disturbance adds it
        let (b0, b1) = (self.b[0] + 0.0, self.b[1] + 0.0);
        let wb = |i: usize| w_bar.get(i).copied().unwrap_or(0.0);
        let (wb0, wb1) = (wb(0), wb(1));
        let mut s4 = [x[0], x[1], r[0], r[1]];
        rk4(&mut s4, self.tau, self.steps, |s, d| {
            d[0] = a00 * s[0] + a01 * s[1] + b0;
            d[1] = a10 * s[0] + a11 * s[1] + b1;
            d[2] = l00 * s[2] + l01 * s[3] + wb0;
            d[3] = l10 * s[2] + l11 * s[3] + wb1;
        });
        c.copy_from_slice(&s4[..2]);
        rad.copy_from_slice(&s4[2..]);
        true
    }
}

/// The kinematic vehicle: `α = atan(tan(u₁)/2)`, `ẋ = u₀ cos(α+θ)/cos(α) + w₀`,
/// `ẏ = u₀ sin(α+θ)/cos(α) + w₁`, `θ̇ = u₀ tan(u₁) + w₂`.
#[derive(Clone, Debug)]
pub struct Vehicle {
    /// τ.
    pub tau: f64,
    /// RK4 steps.
    pub steps: usize,
}

impl Simulator for Vehicle {
    fn info(&self) -> SystemInfo {
        SystemInfo {
            name: "vehicle".into(),
            state_dim: 3,
            input_dim: 2,
            dist_dim: 3,
            tau: self.tau,
        }
    }

    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]) {
        let (u0, u1) = (u[0], u[1]);
        let alpha = (u1.tan() / 2.0).atan();
        let ca = alpha.cos();
        let tu = u1.tan();
        let (w0, w1, w2) = (w[0], w[1], w[2]);
        let mut s3 = arr::<3>(x);
        rk4(&mut s3, self.tau, self.steps, |s, d| {
            let (sn, cs) = (alpha + s[2]).sin_cos();
            d[0] = u0 * cs / ca + w0;
            d[1] = u0 * sn / ca + w1;
            d[2] = u0 * tu + w2;
        });
        out.copy_from_slice(&s3);
    }
}

/// The cart-pole (a cart on a track with a pole hinged on it), in the equations of Barto, Sutton
/// and Anderson (1983, "Neuronlike adaptive elements that can solve difficult learning control
/// problems", IEEE SMC-13) as corrected by Florian (2007, "Correct equations for the dynamics of
/// the cart-pole system"), frictionless: with M = m_c + m_p,
/// `θ̈ = (g sin θ − cos θ (F + m_p l θ̇² sin θ) / M) / (l (4/3 − m_p cos² θ / M))`,
/// `ẍ = (F + m_p l (θ̇² sin θ − θ̈ cos θ)) / M`. The state is `(x, ẋ, θ, θ̇)` (cart position and
/// velocity, pole angle from upright and its rate), the input the force F on the cart, and the
/// disturbance `w` adds to each derivative. Barto's constants: g = 9.8, m_c = 1, m_p = 0.1, l = 0.5
/// (half the pole's length, a uniform rod), τ = 0.02; RK4 in `steps` steps (default 4). With no
/// force and no disturbance the energy `M ẋ²/2 + m_p l ẋ θ̇ cos θ + (2/3) m_p l² θ̇² + m_p g l
/// cos θ` and the momentum `M ẋ + m_p l θ̇ cos θ` are conserved (the tests' oracle), and the
/// momentum grows by `F τ` under a force F.
#[derive(Clone, Debug)]
pub struct CartPole {
    /// Sampling time.
    pub tau: f64,
    /// RK4 steps per τ.
    pub steps: usize,
}

impl CartPole {
    /// Gravity.
    pub const G: f64 = 9.8;
    /// Mass of the cart.
    pub const M_CART: f64 = 1.0;
    /// Mass of the pole.
    pub const M_POLE: f64 = 0.1;
    /// Half the pole's length.
    pub const L: f64 = 0.5;

    /// `(ẋ, ẍ, θ̇, θ̈)` at state `s` under force `f`.
    fn derivative(s: &[f64; 4], f: f64, w: &[f64; 4], d: &mut [f64; 4]) {
        let (mp, l) = (Self::M_POLE, Self::L);
        let m = Self::M_CART + mp;
        let (sn, cs) = s[2].sin_cos();
        let tmp = (f + mp * l * s[3] * s[3] * sn) / m;
        let th_acc = (Self::G * sn - cs * tmp) / (l * (4.0 / 3.0 - mp * cs * cs / m));
        let x_acc = tmp - mp * l * th_acc * cs / m;
        d[0] = s[1] + w[0];
        d[1] = x_acc + w[1];
        d[2] = s[3] + w[2];
        d[3] = th_acc + w[3];
    }
}

impl Simulator for CartPole {
    fn info(&self) -> SystemInfo {
        SystemInfo {
            name: "cartpole".into(),
            state_dim: 4,
            input_dim: 1,
            dist_dim: 4,
            tau: self.tau,
        }
    }

    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]) {
        let (f, w) = (u[0], arr::<4>(w));
        let mut s = arr::<4>(x);
        rk4(&mut s, self.tau, self.steps, |s, d| {
            Self::derivative(s, f, &w, d)
        });
        out.copy_from_slice(&s);
    }
}

/// Four rooms in a ring, a heater in each: the room-heating benchmark of Fehnker and Ivančić
/// (HSCC 2004, "Benchmarks for hybrid systems verification"),
/// `ẋᵢ = c hᵢ + b (T_out − xᵢ) + a (xᵢ₋₁ + xᵢ₊₁ − 2 xᵢ) + wᵢ` (indices modulo 4), with every room
/// heated (the input is the four heaters' levels `hᵢ ∈ [0, 1]`, the benchmark's heaters that move
/// between rooms left out) and the constants of CORA's model of the benchmark's rooms: a = 0.5
/// between neighbours, b = 0.3 to the outside, c = 7 per heater; the outside temperature T_out = 4
/// is ours. Linear: RK4 in `steps` steps (default 10) for the simulator, the exact discretisation
/// ([`Linear`]) and SCOTS's growth bound (the system matrix is Metzler, so its bound is itself,
/// solved exactly) for the baselines and the tests. With every heater on the rooms settle at
/// T_out + c / b, with every heater off at T_out.
#[derive(Clone, Debug)]
pub struct Rooms {
    /// Sampling time.
    pub tau: f64,
    /// RK4 steps per τ.
    pub steps: usize,
    a: DMatrix<f64>,
    phi: DMatrix<f64>,
    gam: DMatrix<f64>,
}

impl Rooms {
    /// Heat exchange between neighbouring rooms.
    pub const A: f64 = 0.5;
    /// Heat loss to the outside.
    pub const B: f64 = 0.3;
    /// A heater's power at level 1.
    pub const C: f64 = 7.0;
    /// The outside temperature.
    pub const T_OUT: f64 = 4.0;

    /// The model with sampling time `tau` and `steps` RK4 steps.
    pub fn new(tau: f64, steps: usize) -> Rooms {
        let a = DMatrix::from_fn(4, 4, |i, j| {
            if i == j {
                -(Self::B + 2.0 * Self::A)
            } else if (i + 1) % 4 == j || (j + 1) % 4 == i {
                Self::A
            } else {
                0.0
            }
        });
        let (phi, gam) = exp_and_integral(&a, tau);
        Rooms {
            tau,
            steps,
            a,
            phi,
            gam,
        }
    }

    /// The system matrix A (`ẋ = A x + c h + b T_out + w`).
    pub fn a(&self) -> &DMatrix<f64> {
        &self.a
    }

    /// The constant part of the derivative under heater levels `h`: `c h + b T_out`.
    fn drive(h: &[f64]) -> [f64; 4] {
        std::array::from_fn(|i| Self::C * h[i] + Self::B * Self::T_OUT)
    }
}

impl Simulator for Rooms {
    fn info(&self) -> SystemInfo {
        SystemInfo {
            name: "rooms".into(),
            state_dim: 4,
            input_dim: 4,
            dist_dim: 4,
            tau: self.tau,
        }
    }

    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]) {
        let k = Self::drive(u);
        let d0: [f64; 4] = std::array::from_fn(|i| k[i] + w[i]);
        let (a, b) = (Self::A, -(Self::B + 2.0 * Self::A));
        let mut s = arr::<4>(x);
        rk4(&mut s, self.tau, self.steps, |s, d| {
            for i in 0..4 {
                d[i] = b * s[i] + a * (s[(i + 3) % 4] + s[(i + 1) % 4]) + d0[i];
            }
        });
        out.copy_from_slice(&s);
    }
}

impl Linear for Rooms {
    fn affine(&self, u: &[f64]) -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>) {
        let c = &self.gam * DVector::from_column_slice(&Self::drive(u));
        (self.phi.clone(), c, self.gam.clone())
    }
}

impl ModelBased for Rooms {
    /// `ṙ = L r + w̄` with L the system matrix itself (Metzler), solved exactly:
    /// `r' = e^{Lτ} r + ∫e^{Ls}ds w̄`.
    fn growth_bound_into(&self, r: &[f64], _u: &[f64], w_bar: &[f64], out: &mut [f64]) {
        let wb = DVector::from_iterator(4, (0..4).map(|i| w_bar.get(i).copied().unwrap_or(0.0)));
        let r2 = &self.phi * DVector::from_column_slice(r) + &self.gam * wb;
        out.copy_from_slice(r2.as_slice());
    }
}

/// The Van der Pol oscillator `x₀' = x₁`, `x₁' = μ (1 − x₀²) x₁ − x₀` (μ = 1 by default, as the
/// FMI Reference FMU `VanDerPol`), RK4 over τ (default 0.1) in `steps` steps (default 10). No
/// input and no disturbance: a run gives it one dummy input point. It has no model-based growth
/// bound (its Jacobian is unbounded on the plane).
#[derive(Clone, Debug)]
pub struct VanDerPol {
    /// Sampling time.
    pub tau: f64,
    /// RK4 steps per τ.
    pub steps: usize,
    /// μ.
    pub mu: f64,
}

impl Simulator for VanDerPol {
    fn info(&self) -> SystemInfo {
        SystemInfo {
            name: "vanderpol".into(),
            state_dim: 2,
            input_dim: 0,
            dist_dim: 0,
            tau: self.tau,
        }
    }

    fn step(&self, x: &[f64], _u: &[f64], _w: &[f64], out: &mut [f64]) {
        let mu = self.mu;
        let mut s = arr::<2>(x);
        rk4(&mut s, self.tau, self.steps, |s, d| {
            d[0] = s[1];
            d[1] = mu * (1.0 - s[0] * s[0]) * s[1] - s[0];
        });
        out.copy_from_slice(&s);
    }
}

impl ModelBased for Vehicle {
    /// SCOTS's closed form: `r₀ += c r₂ τ`, `r₁ += c r₂ τ`, `c = |u₀| √(tan²(u₁)/4 + 1)`; plus
    /// `w̄ τ` for the additive disturbance.
    fn growth_bound_into(&self, r: &[f64], u: &[f64], w_bar: &[f64], out: &mut [f64]) {
        let c = u[0].abs() * ((u[1].tan().powi(2)) / 4.0 + 1.0).sqrt();
        let wb = |i: usize| w_bar.get(i).copied().unwrap_or(0.0) * self.tau;
        out.copy_from_slice(&[
            r[0] + c * r[2] * self.tau + wb(0),
            r[1] + c * r[2] * self.tau + wb(1),
            r[2] + wb(2),
        ]);
    }
}

/// How [`Power3a3m`] discretises.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Discretisation {
    /// Matrix exponential (exact).
    Exact,
    /// RK4 with the given number of steps.
    Rk4(usize),
}

/// The paper's three-state power system: `ẋ = A x − B u + E w`, `y = C x`.
#[derive(Clone, Debug)]
pub struct Power3a3m {
    /// τ.
    pub tau: f64,
    /// Discretisation.
    pub disc: Discretisation,
    a: DMatrix<f64>,
    b: DVector<f64>,
    e: DMatrix<f64>,
    phi: DMatrix<f64>,
    gam: DMatrix<f64>,
    // the same matrices as plain arrays for the hot step (row-major)
    phi_a: [[f64; 3]; 3],
    gam_a: [[f64; 3]; 3],
    b_a: [f64; 3],
    e_a: [[f64; 2]; 3],
}

impl Power3a3m {
    /// Output matrix C.
    pub const C: [f64; 3] = [-0.0115, -0.2296, 0.0412];

    /// The model with τ (default 0.4).
    pub fn new(tau: f64, disc: Discretisation) -> Power3a3m {
        let a = DMatrix::from_row_slice(
            3,
            3,
            &[
                2.7563e-4, 0.0, 0.0, 0.0, -0.3951, 0.687, 0.0, -0.6869, -0.016,
            ],
        );
        let b = DVector::from_column_slice(&[3.1166e-4, 0.1359, 0.0230]);
        let e = DMatrix::from_row_slice(
            3,
            2,
            &[3.3103e-4, 3.1244e-4, 0.1309, 0.1308, 0.0250, 0.0233],
        );
        let (phi, gam) = exp_and_integral(&a, tau);
        let rows3 = |m: &DMatrix<f64>| std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]));
        Power3a3m {
            tau,
            disc,
            phi_a: rows3(&phi),
            gam_a: rows3(&gam),
            b_a: std::array::from_fn(|i| b[i]),
            e_a: std::array::from_fn(|i| [e[(i, 0)], e[(i, 1)]]),
            a,
            b,
            e,
            phi,
            gam,
        }
    }

    /// The system matrix A.
    pub fn a(&self) -> &DMatrix<f64> {
        &self.a
    }
}

impl Simulator for Power3a3m {
    fn info(&self) -> SystemInfo {
        SystemInfo {
            name: "power3a3m".into(),
            state_dim: 3,
            input_dim: 1,
            dist_dim: 2,
            tau: self.tau,
        }
    }

    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]) {
        let (x, w, out) = (&x[..3], &w[..2], &mut out[..3]);
        let mut v = [0.0; 3];
        for i in 0..3 {
            v[i] = -self.b_a[i] * u[0] + self.e_a[i][0] * w[0] + self.e_a[i][1] * w[1];
        }
        match self.disc {
            Discretisation::Exact => {
                for i in 0..3 {
                    let mut s = 0.0;
                    for j in 0..3 {
                        s += self.phi_a[i][j] * x[j] + self.gam_a[i][j] * v[j];
                    }
                    out[i] = s;
                }
            }
            Discretisation::Rk4(steps) => {
                let mut s3 = arr::<3>(x);
                let a = &self.a;
                rk4(&mut s3, self.tau, steps, |s, d| {
                    for i in 0..3 {
                        d[i] = a[(i, 0)] * s[0] + a[(i, 1)] * s[1] + a[(i, 2)] * s[2] + v[i];
                    }
                });
                out.copy_from_slice(&s3);
            }
        }
    }
}

impl Linear for Power3a3m {
    fn affine(&self, u: &[f64]) -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>) {
        let c = &self.gam * (&self.b * -u[0]);
        (self.phi.clone(), c, &self.gam * &self.e)
    }
}

impl ModelBased for Power3a3m {
    /// `ṙ = L r + |E| w̄` solved exactly: `r' = e^{Lτ} r + ∫e^{Ls}ds |E| w̄`.
    fn growth_bound_into(&self, r: &[f64], _u: &[f64], w_bar: &[f64], out: &mut [f64]) {
        let l = jacobian_bound(&self.a);
        let (el, il) = exp_and_integral(&l, self.tau);
        let wb = DVector::from_iterator(2, (0..2).map(|i| w_bar.get(i).copied().unwrap_or(0.0)));
        let ew = self.e.abs() * wb;
        let r2 = el * DVector::from_column_slice(r) + il * ew;
        out.copy_from_slice(r2.as_slice());
    }
}

/// A built-in model with everything the tools need from it.
pub struct Model {
    /// The simulator (shared: the run's executor and its baselines call the same one).
    pub sim: std::sync::Arc<dyn Simulator>,
    /// Its model-based growth bound (`None`: the model has none, e.g. Van der Pol, whose
    /// Jacobian is unbounded on the plane).
    pub model_based: Option<Box<dyn ModelBased + Send + Sync>>,
    /// Its exact affine map, for linear models.
    pub linear: Option<Box<dyn Linear + Send + Sync>>,
}

/// Names of the built-in models.
pub const BUILTIN: &[&str] = &[
    "dcdc",
    "vehicle",
    "power3a3m",
    "vanderpol",
    "cartpole",
    "rooms",
];

/// What a built-in model is without building it: its dimensions and its default τ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Builtin {
    /// Key (`system.simulator`).
    pub name: &'static str,
    /// State dimension n.
    pub state_dim: usize,
    /// Input dimension m.
    pub input_dim: usize,
    /// Disturbance dimension n_w.
    pub dist_dim: usize,
    /// τ when the configuration gives none.
    pub default_tau: f64,
}

/// Every built-in model's dimensions and default τ, in the order of [`BUILTIN`]; a test checks
/// it against the models' own [`Simulator::info`].
pub const BUILTIN_TABLE: &[Builtin] = &[
    Builtin {
        name: "dcdc",
        state_dim: 2,
        input_dim: 1,
        dist_dim: 2,
        default_tau: 0.5,
    },
    Builtin {
        name: "vehicle",
        state_dim: 3,
        input_dim: 2,
        dist_dim: 3,
        default_tau: 0.3,
    },
    Builtin {
        name: "power3a3m",
        state_dim: 3,
        input_dim: 1,
        dist_dim: 2,
        default_tau: 0.4,
    },
    Builtin {
        name: "vanderpol",
        state_dim: 2,
        input_dim: 0,
        dist_dim: 0,
        default_tau: 0.1,
    },
    Builtin {
        name: "cartpole",
        state_dim: 4,
        input_dim: 1,
        dist_dim: 4,
        default_tau: 0.02,
    },
    Builtin {
        name: "rooms",
        state_dim: 4,
        input_dim: 4,
        dist_dim: 4,
        default_tau: 0.25,
    },
];

/// The table row of a built-in model (`None`: not built in).
pub fn builtin_info(name: &str) -> Option<&'static Builtin> {
    BUILTIN_TABLE.iter().find(|b| b.name == name)
}

/// A simulator that spends a fixed CPU time on every successor (the benchmark option
/// `cost_us`): it stands in for an expensive simulator; its successors are the inner model's.
pub struct Costly {
    inner: std::sync::Arc<dyn Simulator>,
    cost: std::time::Duration,
}

impl Simulator for Costly {
    fn info(&self) -> SystemInfo {
        self.inner.info()
    }

    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]) {
        let t = std::time::Instant::now();
        self.inner.step(x, u, w, out);
        while t.elapsed() < self.cost {
            std::hint::spin_loop();
        }
    }
}

/// The most CPU time `cost_us` may give one successor (µs).
pub const MAX_COST_US: u64 = 1_000_000;

/// Builds a built-in model by key, with an optional τ and model options. Every model also takes
/// `cost_us` (benchmarks: each successor costs that much CPU time, the successors unchanged).
pub fn builtin(name: &str, tau: Option<f64>, options: &toml::Table) -> Result<Model, SimError> {
    let mut options = options.clone();
    let cost = match options.remove("cost_us") {
        None => None,
        Some(toml::Value::Integer(v)) if v >= 1 && v as u64 <= MAX_COST_US => {
            Some(std::time::Duration::from_micros(v as u64))
        }
        Some(v) => {
            return Err(SimError::Config(format!(
                "option `cost_us` must be an integer from 1 to {MAX_COST_US} (microseconds of CPU per successor), got {v}"
            )))
        }
    };
    let mut m = builtin_model(name, tau, &options)?;
    if let Some(cost) = cost {
        m.sim = std::sync::Arc::new(Costly { inner: m.sim, cost });
    }
    Ok(m)
}

fn default_tau(name: &str) -> f64 {
    builtin_info(name).map_or(f64::NAN, |b| b.default_tau)
}

/// A linear built-in model: its own simulator, model-based growth bound and exact affine map.
fn linear_model<M>(m: M) -> Model
where
    M: Simulator + ModelBased + Linear + Clone + Send + Sync + 'static,
{
    Model {
        sim: std::sync::Arc::new(m.clone()),
        model_based: Some(Box::new(m.clone())),
        linear: Some(Box::new(m)),
    }
}

fn builtin_model(name: &str, tau: Option<f64>, options: &toml::Table) -> Result<Model, SimError> {
    if let Some(t) = tau {
        if !(t.is_finite() && t > 0.0) {
            return Err(SimError::Config(format!("tau must be positive, got {t}")));
        }
    }
    match name {
        "dcdc" => {
            check_options(options, name, &["steps"])?;
            let m = Dcdc::new(
                tau.unwrap_or(default_tau("dcdc")),
                opt_usize(options, "steps", 5)?,
            );
            Ok(linear_model(m))
        }
        "vehicle" => {
            check_options(options, name, &["steps"])?;
            let m = Vehicle {
                tau: tau.unwrap_or(default_tau("vehicle")),
                steps: opt_usize(options, "steps", 10)?,
            };
            Ok(Model {
                sim: std::sync::Arc::new(m.clone()),
                model_based: Some(Box::new(m)),
                linear: None,
            })
        }
        "power3a3m" => {
            check_options(options, name, &["discretisation", "steps"])?;
            let disc = match options.get("discretisation").map(|v| v.as_str()) {
                None | Some(Some("exact")) => Discretisation::Exact,
                Some(Some("rk4")) => Discretisation::Rk4(opt_usize(options, "steps", 10)?),
                Some(v) => {
                    return Err(SimError::Config(format!(
                        "option `discretisation` must be \"exact\" or \"rk4\", got {v:?}"
                    )))
                }
            };
            let m = Power3a3m::new(tau.unwrap_or(default_tau("power3a3m")), disc);
            Ok(linear_model(m))
        }
        "vanderpol" => {
            check_options(options, name, &["steps", "mu"])?;
            let mu = match options.get("mu") {
                None => 1.0,
                Some(toml::Value::Float(v)) if v.is_finite() => *v,
                Some(toml::Value::Integer(v)) => *v as f64,
                Some(v) => {
                    return Err(SimError::Config(format!(
                        "option `mu` must be a finite number, got {v}"
                    )))
                }
            };
            let m = VanDerPol {
                tau: tau.unwrap_or(default_tau("vanderpol")),
                steps: opt_usize(options, "steps", 10)?,
                mu,
            };
            Ok(Model {
                sim: std::sync::Arc::new(m),
                model_based: None,
                linear: None,
            })
        }
        "cartpole" => {
            check_options(options, name, &["steps"])?;
            let m = CartPole {
                tau: tau.unwrap_or(default_tau("cartpole")),
                steps: opt_usize(options, "steps", 4)?,
            };
            Ok(Model {
                sim: std::sync::Arc::new(m),
                model_based: None,
                linear: None,
            })
        }
        "rooms" => {
            check_options(options, name, &["steps"])?;
            let m = Rooms::new(
                tau.unwrap_or(default_tau("rooms")),
                opt_usize(options, "steps", 10)?,
            );
            Ok(linear_model(m))
        }
        other => Err(SimError::Config(format!(
            "unknown simulator `{other}` (built-in: {})",
            BUILTIN.join(", ")
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_static_table_is_what_each_model_says_of_itself() {
        assert_eq!(BUILTIN_TABLE.len(), BUILTIN.len());
        for (row, name) in BUILTIN_TABLE.iter().zip(BUILTIN) {
            assert_eq!(row.name, *name);
            let info = builtin(name, None, &toml::Table::new()).unwrap().sim.info();
            assert_eq!(info.name, row.name);
            assert_eq!(
                (info.state_dim, info.input_dim, info.dist_dim, info.tau),
                (row.state_dim, row.input_dim, row.dist_dim, row.default_tau),
                "{name}"
            );
        }
        assert!(builtin_info("nope").is_none());
    }

    #[test]
    fn van_der_pol_with_mu_zero_is_the_exact_rotation_and_with_mu_one_converges() {
        // mu = 0: x'' = -x, whose flow over tau is the rotation by tau (the oracle)
        let m = VanDerPol {
            tau: 0.1,
            steps: 10,
            mu: 0.0,
        };
        let x = [1.5, -0.5];
        let mut out = [0.0; 2];
        m.step(&x, &[], &[], &mut out);
        let (s, c) = 0.1f64.sin_cos();
        let exact = [c * x[0] + s * x[1], -s * x[0] + c * x[1]];
        for k in 0..2 {
            // RK4's local error at h = 0.01, ten steps: far below 1e-10
            assert!((out[k] - exact[k]).abs() < 1e-10, "{out:?} {exact:?}");
        }
        // mu = 1 against the same integration with 100 times the steps
        let coarse = VanDerPol {
            tau: 0.1,
            steps: 10,
            mu: 1.0,
        };
        let fine = VanDerPol {
            steps: 1000,
            ..coarse.clone()
        };
        let (mut a, mut b) = ([0.0; 2], [0.0; 2]);
        coarse.step(&[2.0, 0.0], &[], &[], &mut a);
        fine.step(&[2.0, 0.0], &[], &[], &mut b);
        assert!(
            (a[0] - b[0]).abs() < 1e-8 && (a[1] - b[1]).abs() < 1e-8,
            "{a:?} {b:?}"
        );
        let info = coarse.info();
        assert_eq!((info.state_dim, info.input_dim, info.dist_dim), (2, 0, 0));
        // built in, with no model-based bound and an option for mu
        let built = builtin("vanderpol", None, &toml::from_str("mu = 1.0").unwrap()).unwrap();
        assert!(built.model_based.is_none() && built.linear.is_none());
        assert!(builtin("vanderpol", None, &toml::from_str("mu = \"x\"").unwrap()).is_err());
    }

    #[test]
    fn dcdc_rk4_matches_matrix_exponential() {
        let m = Dcdc::new(0.5, 5);
        for u in [[1.0], [2.0]] {
            let x = [1.2, 5.5];
            let w = [0.01, -0.005];
            let mut out = [0.0; 2];
            m.step(&x, &u, &w, &mut out);
            let (phi, c, g) = m.affine(&u);
            let exact =
                &phi * DVector::from_column_slice(&x) + c + g * DVector::from_column_slice(&w);
            for i in 0..2 {
                assert!((out[i] - exact[i]).abs() < 1e-8, "{out:?} vs {exact}");
            }
        }
    }

    #[test]
    fn power_exact_and_rk4_agree() {
        let ex = Power3a3m::new(0.4, Discretisation::Exact);
        let rk = Power3a3m::new(0.4, Discretisation::Rk4(20));
        let x = [0.01, -0.02, 0.05];
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        ex.step(&x, &[0.3], &[0.1, -0.2], &mut a);
        rk.step(&x, &[0.3], &[0.1, -0.2], &mut b);
        for i in 0..3 {
            assert!((a[i] - b[i]).abs() < 1e-10);
        }
    }

    #[test]
    fn vehicle_drives_straight() {
        let v = Vehicle {
            tau: 0.3,
            steps: 10,
        };
        let mut out = [0.0; 3];
        v.step(&[1.0, 2.0, 0.0], &[1.0, 0.0], &[0.0; 3], &mut out);
        assert!(
            (out[0] - 1.3).abs() < 1e-12 && (out[1] - 2.0).abs() < 1e-12 && out[2].abs() < 1e-15
        );
    }

    #[test]
    fn batch_shapes_are_checked() {
        let m = builtin("dcdc", None, &toml::Table::new()).unwrap();
        let mut out = vec![0.0; 4];
        assert!(m
            .sim
            .simulate(&[1.0, 5.0, 1.1, 5.1], &[1.0, 2.0], &[0.0; 4], &mut out)
            .is_ok());
        assert!(m
            .sim
            .simulate(&[1.0, 5.0, 1.1], &[1.0], &[0.0; 2], &mut out)
            .is_err());
        assert!(m
            .sim
            .simulate(&[1.0, 5.0], &[1.0, 2.0], &[0.0; 2], &mut out[..2])
            .is_err());
        assert!(builtin("nope", None, &toml::Table::new()).is_err());
        let mut opts = toml::Table::new();
        opts.insert("bogus".into(), toml::Value::Integer(1));
        assert!(builtin("dcdc", None, &opts).is_err());
    }

    #[test]
    fn cost_us_costs_time_and_changes_no_successor() {
        let plain = builtin("vehicle", None, &toml::Table::new()).unwrap();
        let opts: toml::Table = toml::from_str("cost_us = 2000").unwrap();
        let costly = builtin("vehicle", None, &opts).unwrap();
        let (x, u, w) = ([1.0, 2.0, 0.3], [0.5, 0.2], [0.0; 3]);
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        plain.sim.simulate(&x, &u, &w, &mut a).unwrap();
        let t = std::time::Instant::now();
        costly.sim.simulate(&x, &u, &w, &mut b).unwrap();
        assert!(t.elapsed() >= std::time::Duration::from_micros(2000));
        assert_eq!(a, b);
        for bad in ["cost_us = 0", "cost_us = 2.5", "cost_us = 10000000"] {
            assert!(
                builtin("dcdc", None, &toml::from_str(bad).unwrap()).is_err(),
                "{bad}"
            );
        }
    }

    /// The cart-pole against physics: with no force the energy and the horizontal momentum stay
    /// what they were over 10 s (500 steps) from states up to 1.2 rad from upright and spinning
    /// (a sign or a factor wrong in either acceleration breaks one of them), and a force F held
    /// for τ adds F τ to the momentum; the disturbance adds to each derivative.
    #[test]
    fn the_cart_pole_keeps_its_energy_and_momentum() {
        let m = CartPole {
            tau: 0.02,
            steps: 4,
        };
        let (mc, mp, l, g) = (CartPole::M_CART, CartPole::M_POLE, CartPole::L, CartPole::G);
        let mt = mc + mp;
        let energy = |s: &[f64]| {
            0.5 * mt * s[1] * s[1]
                + mp * l * s[1] * s[3] * s[2].cos()
                + (2.0 / 3.0) * mp * l * l * s[3] * s[3]
                + mp * g * l * s[2].cos()
        };
        let momentum = |s: &[f64]| mt * s[1] + mp * l * s[3] * s[2].cos();
        for x0 in [
            [0.0, 0.0, 0.1, 0.0],
            [0.3, -0.5, 1.2, 2.0],
            [-1.0, 1.5, -0.7, -3.0],
        ] {
            let mut s = x0;
            for _ in 0..500 {
                let mut next = [0.0; 4];
                m.step(&s, &[0.0], &[0.0; 4], &mut next);
                s = next;
            }
            assert!(
                (energy(&s) - energy(&x0)).abs() < 1e-7,
                "{x0:?}: energy {} -> {}",
                energy(&x0),
                energy(&s)
            );
            assert!(
                (momentum(&s) - momentum(&x0)).abs() < 1e-7,
                "{x0:?}: momentum {} -> {}",
                momentum(&x0),
                momentum(&s)
            );
            assert!(s != x0, "it moved");
            // a force: the momentum's rate is F
            for f in [-10.0, 3.5, 10.0] {
                let mut next = [0.0; 4];
                m.step(&x0, &[f], &[0.0; 4], &mut next);
                let dp = momentum(&next) - momentum(&x0);
                assert!(
                    (dp - f * 0.02).abs() < 1e-9,
                    "{x0:?}, F = {f}: momentum grew by {dp}"
                );
            }
            // a disturbance on the cart's position rate alone shifts x by w τ, nothing else
            let (mut a, mut b) = ([0.0; 4], [0.0; 4]);
            m.step(&x0, &[1.0], &[0.0; 4], &mut a);
            m.step(&x0, &[1.0], &[0.25, 0.0, 0.0, 0.0], &mut b);
            assert!((b[0] - a[0] - 0.25 * 0.02).abs() < 1e-12 && b[1..] == a[1..]);
        }
    }

    /// The rooms' RK4 against their exact discretisation (the matrix exponential, an independent
    /// integrator) and against their steady states: all heaters on settle at T_out + c/b, all off
    /// at T_out; SCOTS's bound contains the exact hull.
    #[test]
    fn the_rooms_integrate_as_their_matrix_exponential() {
        let m = Rooms::new(0.25, 10);
        for i in 0..50u32 {
            let x: [f64; 4] =
                std::array::from_fn(|k| 18.0 + ((i * 7 + k as u32 * 3) % 17) as f64 * 0.25);
            let u: [f64; 4] = std::array::from_fn(|k| ((i >> k) & 1) as f64);
            let w: [f64; 4] = std::array::from_fn(|k| 0.01 * k as f64);
            let mut rk = [0.0; 4];
            m.step(&x, &u, &w, &mut rk);
            let (phi, c, g) = m.affine(&u);
            let exact =
                &phi * DVector::from_column_slice(&x) + c + g * DVector::from_column_slice(&w);
            for k in 0..4 {
                assert!(
                    (rk[k] - exact[k]).abs() < 1e-7,
                    "{x:?} {u:?}: {rk:?} against {exact}"
                );
            }
            let r = [0.04; 4];
            let (_, hull) = m.exact_hull(&x, &r, &u, &[0.0; 4]);
            let gb = m.growth_bound(&r, &u, &[0.0; 4]);
            assert!(hull.iter().zip(&gb).all(|(h, g)| *h <= g + 1e-15));
        }
        for (h, settle) in [
            (1.0, Rooms::T_OUT + Rooms::C / Rooms::B),
            (0.0, Rooms::T_OUT),
        ] {
            let (x, mut next) = ([settle; 4], [0.0; 4]);
            m.step(&x, &[h; 4], &[0.0; 4], &mut next);
            assert!(
                next.iter().all(|v| (v - settle).abs() < 1e-12),
                "{h}: {next:?}"
            );
        }
    }

    #[test]
    fn dcdc_successor_and_growth_together_are_the_two_calls_bit_for_bit() {
        let m = Dcdc::new(0.5, 5);
        for i in 0..200u32 {
            let x = [1.15 + 0.002 * i as f64, 5.45 + 0.0017 * i as f64];
            let r = [0.00025 + 1e-9 * i as f64, 0.00025];
            let u = [1.0 + (i % 2) as f64];
            let w_bar = [0.0, 1e-4 * (i % 3) as f64];
            let (mut c1, mut r1) = ([0.0; 2], [0.0; 2]);
            assert!(m.successor_and_growth(&x, &u, &r, &w_bar, &mut c1, &mut r1));
            let mut c2 = [0.0; 2];
            m.step(&x, &u, &[0.0, 0.0], &mut c2);
            let r2 = m.growth_bound(&r, &u, &w_bar);
            assert_eq!(c1.map(f64::to_bits), c2.map(f64::to_bits), "{x:?} {u:?}");
            assert_eq!(
                r1.map(f64::to_bits).to_vec(),
                r2.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }

    #[test]
    fn model_growth_bound_contains_exact_hull() {
        // for linear systems SCOTS's bound is an over-approximation of the exact hull radius
        let m = Dcdc::new(0.5, 5);
        for u in [[1.0], [2.0]] {
            let (_, rad) = m.exact_hull(&[1.2, 5.5], &[0.0025, 0.0025], &u, &[0.0, 0.0]);
            let gb = m.growth_bound(&[0.0025, 0.0025], &u, &[0.0, 0.0]);
            for i in 0..2 {
                assert!(gb[i] >= rad[i] - 1e-12, "{gb:?} vs {rad:?}");
            }
        }
    }
}
