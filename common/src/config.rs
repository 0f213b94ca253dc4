//! The TOML run configuration. Parsing a string is not I/O: the binary reads the file.
//!
//! Unknown keys are errors naming the key and its line; dimensions are checked against each
//! other here and against the simulator by the coordinator.

use crate::grid::{Grid, GridConvention};
use crate::growth::{Objective, RadiusMode};
use crate::scenario::{BoundForm, SampleBound};
use serde::{Deserialize, Serialize};
use toml::Spanned;

use crate::located::err_at;
pub use crate::located::{line_of, ConfigError};
pub use crate::spec::{LtlSpec, SetEntry, Spec, SpecKind, SpecSection};

/// The whole configuration as written.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Run seed of the sample generator.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// The system and its simulator.
    pub system: SystemSection,
    /// State space X and its grid.
    pub state: StateSection,
    /// Input space U and its grid.
    #[serde(default)]
    pub input: InputSection,
    /// Disturbance set W = [-bound, bound].
    #[serde(default)]
    pub disturbance: DisturbanceSection,
    /// Growth-bound method.
    #[serde(default)]
    pub growth: GrowthSection,
    /// Lipschitz constant: given or estimated.
    #[serde(default)]
    pub lipschitz: LipschitzSection,
    /// The covering guarantee's grid and Lipschitz matrix (with `growth.guarantee = "cover"`).
    #[serde(default)]
    pub cover: CoverSection,
    /// Abstraction refinement (paper §5): levels of halving cells, from `[state] eta`.
    pub refinement: Option<RefinementSection>,
    /// Specification.
    pub spec: SpecSection,
    /// How the run is carried out (audit of untrusted workers and simulators).
    #[serde(default)]
    pub run: RunSection,
}

/// `[run]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Share of tasks re-executed on another worker (and simulator) and compared byte for byte
    /// (docs/security.md); `0` turns the audit off.
    #[serde(default = "default_audit")]
    pub audit: f64,
}

impl Default for RunSection {
    fn default() -> RunSection {
        RunSection {
            audit: default_audit(),
        }
    }
}

fn default_audit() -> f64 {
    0.02
}

fn default_seed() -> u64 {
    1
}

/// `[system]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SystemSection {
    /// Simulator key: a built-in model (`dcdc`, `vehicle`, `power3a3m`, `vanderpol`, `cartpole`,
    /// `rooms`), or the name of a model served on the bus.
    pub simulator: String,
    /// Sampling time τ (defaults to the model's).
    pub tau: Option<f64>,
    /// Model options, e.g. `{ discretisation = "exact" }` for power3a3m.
    #[serde(default)]
    pub options: toml::Table,
}

/// `[state]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StateSection {
    /// Lower bound of X.
    pub lb: Spanned<Vec<f64>>,
    /// Upper bound of X.
    pub ub: Spanned<Vec<f64>>,
    /// Full cell width.
    pub eta: Spanned<Vec<f64>>,
    /// Grid convention.
    #[serde(default)]
    pub grid: GridConvention,
    /// Names of the state coordinates, for plots and exports (default `x_0`, `x_1`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub names: Option<Spanned<Vec<String>>>,
    /// Units of the state coordinates, for plots (default none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub units: Option<Spanned<Vec<String>>>,
}

/// `[input]`. Left out (or with empty vectors) for a model without input: the run has one dummy
/// input point of dimension 0.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InputSection {
    /// Lower bound of U.
    pub lb: Spanned<Vec<f64>>,
    /// Upper bound of U.
    pub ub: Spanned<Vec<f64>>,
    /// Spacing of the input points (SCOTS convention: multiples of eta inside U).
    pub eta: Spanned<Vec<f64>>,
    /// Names of the input coordinates (default `u_0`, `u_1`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub names: Option<Spanned<Vec<String>>>,
    /// Units of the input coordinates (default none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub units: Option<Spanned<Vec<String>>>,
}

impl Default for InputSection {
    fn default() -> Self {
        let none = || Spanned::new(0..0, Vec::new());
        InputSection {
            lb: none(),
            ub: none(),
            eta: none(),
            names: None,
            units: None,
        }
    }
}

/// `[disturbance]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceSection {
    /// w̄ per disturbance coordinate (W = [-w̄, w̄]); omitted means no disturbance.
    pub bound: Option<Spanned<Vec<f64>>>,
}

/// Which bias γ a scenario run uses.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum BiasMode {
    /// The valid bias: the exact inverse of h (default).
    #[default]
    Valid,
    /// The authors' closed form, used even outside its range (then NOT a valid bound; every
    /// output says so), to reproduce the paper's numbers.
    PaperCode,
}

/// Which guarantee the growth bounds carry.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Guarantee {
    /// The paper's scenario guarantee: confidence 1 - β, conditional on L (default).
    #[default]
    Scenario,
    /// The covering guarantee: every point of every cell, no β, conditional on M (docs/design.md).
    Cover,
}

/// Where the growth bounds come from (the paper's Table 5 compares them).
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum GrowthBoundKind {
    /// The data-driven bound of §4 from samples (default; under `guarantee` scenario or cover).
    #[default]
    Scenario,
    /// The pairwise bound of §5 on a fixed grid: 2N samples per pair, θ₁ r + θ₂ about the nominal.
    Pairwise,
    /// SCOTS's model-based bound from the model's Jacobian bound (built-in models only).
    Model,
    /// The interval hull of the true reachable set (linear built-in models only).
    Exact,
    /// Xue et al.'s PAC bound: N ≥ (2/ε)(ln(1/β) + q) samples, no bias.
    Pac,
    /// θ₁ = L, no LP: the post radius is L·max(r, w̄) about the nominal successor.
    Lipschitz,
}

impl GrowthBoundKind {
    /// Whether the bound needs no samples beyond the nominal successor.
    pub fn sample_free(self) -> bool {
        matches!(
            self,
            GrowthBoundKind::Model | GrowthBoundKind::Exact | GrowthBoundKind::Lipschitz
        )
    }
}

/// `[growth]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GrowthSection {
    /// `scenario` (default), `pairwise`, `model`, `exact`, `pac` or `lipschitz`.
    #[serde(default)]
    pub growth_bound: GrowthBoundKind,
    /// `valid` (default) or `paper-code`.
    #[serde(default)]
    pub bias: BiasMode,
    /// `scenario` (default) or `cover`.
    #[serde(default)]
    pub guarantee: Guarantee,
    /// `constant` (default) or `affine`.
    #[serde(default)]
    pub bound_form: BoundForm,
    /// `rows` (default), `joint` or `paper-code`.
    #[serde(default)]
    pub sample_bound: SampleBound,
    /// `radius` (default) or `paper`.
    #[serde(default)]
    pub objective: Objective,
    /// `theorem` (default) or `paper`.
    #[serde(default)]
    pub radius: RadiusMode,
    /// ε.
    #[serde(default = "default_eps")]
    pub epsilon: f64,
    /// β.
    #[serde(default = "default_eps")]
    pub beta: f64,
    /// Upper bound θ̄ on θ₂ per coordinate (default: twice the width of X).
    pub theta_max: Option<Spanned<Vec<f64>>>,
    /// Test hook for `ddabs falsify`: scales every post radius. Below 1 it voids the guarantee
    /// (every output says so); 1 (default) is the method.
    #[serde(default = "one")]
    pub radius_scale: f64,
}

fn one() -> f64 {
    1.0
}

fn default_eps() -> f64 {
    0.01
}

impl Default for GrowthSection {
    fn default() -> Self {
        GrowthSection {
            growth_bound: GrowthBoundKind::default(),
            bias: BiasMode::default(),
            guarantee: Guarantee::default(),
            bound_form: BoundForm::default(),
            sample_bound: SampleBound::default(),
            objective: Objective::default(),
            radius: RadiusMode::default(),
            epsilon: 0.01,
            beta: 0.01,
            theta_max: None,
            radius_scale: 1.0,
        }
    }
}

/// A Lipschitz constant: one for all inputs or one per input.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(untagged)]
pub enum LipschitzValue {
    /// The same constant for every input.
    One(f64),
    /// One per input, in input order.
    PerInput(Vec<f64>),
}

/// `[lipschitz]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LipschitzSection {
    /// Given constant(s); estimated (Algorithm 2) when absent.
    pub value: Option<Spanned<LipschitzValue>>,
    /// Batches m.
    #[serde(default = "default_batches")]
    pub batches: usize,
    /// Pairs per batch n.
    #[serde(default = "default_pairs")]
    pub pairs_per_batch: usize,
    /// Pair distance δ (default: 1 % of the smallest positive side of X × W).
    pub delta: Option<f64>,
}

fn default_batches() -> usize {
    1000
}
fn default_pairs() -> usize {
    100
}

impl Default for LipschitzSection {
    fn default() -> Self {
        LipschitzSection {
            value: None,
            batches: 1000,
            pairs_per_batch: 100,
            delta: None,
        }
    }
}

/// A coordinate-wise Lipschitz matrix M: one for all inputs or one per input; each `n` rows
/// (successor coordinates) of `n + n_w` columns (state, then disturbance coordinates).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(untagged)]
pub enum MatrixValue {
    /// The same matrix for every input.
    One(Vec<Vec<f64>>),
    /// One per input, in input order.
    PerInput(Vec<Vec<Vec<f64>>>),
}

/// `[cover]`: the covering guarantee's sample grid and Lipschitz matrix M.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CoverSection {
    /// Target padding as a fraction of the cell radius, per coordinate: the grid gets points
    /// until every `Σ_j M_kj c_j ≤ pad_ratio · r_k` (or `max_points` is reached).
    #[serde(default = "default_pad_ratio")]
    pub pad_ratio: f64,
    /// Largest number of grid points per pair.
    #[serde(default = "default_max_points")]
    pub max_points: u64,
    /// The grid given outright: points per coordinate of `cell × W` (overrides `pad_ratio`).
    pub counts: Option<Spanned<Vec<u32>>>,
    /// M given outright; estimated by extreme-value theory when absent.
    pub m: Option<Spanned<MatrixValue>>,
    /// Batches of the estimation of M.
    #[serde(default = "default_cover_batches")]
    pub batches: usize,
    /// Base points per batch (each with one neighbour per coordinate).
    #[serde(default = "default_pairs")]
    pub pairs_per_batch: usize,
    /// Offset of the neighbour in coordinate j, as a fraction of the side of X × W in j.
    #[serde(default = "default_cover_delta")]
    pub delta: f64,
}

fn default_pad_ratio() -> f64 {
    0.25
}
fn default_max_points() -> u64 {
    4096
}
fn default_cover_batches() -> usize {
    200
}
fn default_cover_delta() -> f64 {
    0.01
}

impl Default for CoverSection {
    fn default() -> Self {
        CoverSection {
            pad_ratio: default_pad_ratio(),
            max_points: default_max_points(),
            counts: None,
            m: None,
            batches: default_cover_batches(),
            pairs_per_batch: default_pairs(),
            delta: default_cover_delta(),
        }
    }
}

/// `[refinement]`: the paper's §5. Level 0 is the grid of `[state]` (its eta is the starting
/// eta); each level halves every cell (factor 2); the run stops at the first level whose
/// controller wins from the initial state, or after `max_levels`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RefinementSection {
    /// Number of levels (1 = the starting grid only).
    pub max_levels: u32,
    /// Refinement factor per level; only 2 is supported.
    #[serde(default = "two")]
    pub factor: u32,
}

fn two() -> u32 {
    2
}

/// The most batches, or pairs per batch, an estimation of L or M may have.
pub const MAX_ESTIMATION_SIZE: usize = 1_000_000;

/// A checked configuration with its grids built.
#[derive(Clone, Debug)]
pub struct Resolved {
    /// The configuration as written.
    pub config: Config,
    /// The verbatim text.
    pub text: String,
    /// State grid.
    pub state_grid: Grid,
    /// Input grid.
    pub input_grid: Grid,
    /// w̄ (zeros when no disturbance was given; length from the config or 0).
    pub w_bar: Vec<f64>,
    /// The specification.
    pub spec: Spec,
    /// `[spec] initial`: the state the report says whether the controller wins from.
    pub initial: Option<Vec<f64>>,
    /// θ̄ per coordinate.
    pub theta_max: Vec<f64>,
}

fn unknown_field(message: &str) -> Option<&str> {
    let rest = message.strip_prefix("unknown field `")?;
    rest.split('`').next()
}

fn finite(text: &str, key: &str, v: &Spanned<Vec<f64>>) -> Result<(), ConfigError> {
    if let Some(x) = v.get_ref().iter().find(|x| !x.is_finite()) {
        return Err(err_at(
            text,
            v.span(),
            format!("`{key}` has a non-finite entry {x}"),
        ));
    }
    Ok(())
}

/// `[state]` and `[input]` `names` and `units`: one per coordinate, not empty, and nothing that
/// would break a CSV header (no comma, quote or line break).
fn check_names(text: &str, config: &Config, n: usize, m: usize) -> Result<(), ConfigError> {
    let (st, inp) = (&config.state, &config.input);
    for (key, v, dim) in [
        ("state.names", &st.names, n),
        ("state.units", &st.units, n),
        ("input.names", &inp.names, m),
        ("input.units", &inp.units, m),
    ] {
        let Some(v) = v else { continue };
        if v.get_ref().len() != dim {
            return Err(err_at(
                text,
                v.span(),
                format!(
                    "`{key}` has {} entries for {dim} coordinates",
                    v.get_ref().len()
                ),
            ));
        }
        let names = key.ends_with("names");
        if let Some(bad) = v
            .get_ref()
            .iter()
            .find(|s| (names && s.trim().is_empty()) || s.contains([',', '"', '\n', '\r']))
        {
            return Err(err_at(
                text,
                v.span(),
                format!(
                    "`{key}` entry {bad:?}: {}without a comma, quote or line break",
                    if names {
                        "give a name that is not empty, "
                    } else {
                        ""
                    }
                ),
            ));
        }
    }
    Ok(())
}

/// `name (unit)`, or the name alone.
fn label(
    names: &Option<Spanned<Vec<String>>>,
    units: &Option<Spanned<Vec<String>>>,
    default: String,
    k: usize,
) -> String {
    let name = names
        .as_ref()
        .and_then(|v| v.get_ref().get(k).cloned())
        .unwrap_or(default);
    match units.as_ref().and_then(|v| v.get_ref().get(k)) {
        Some(u) if !u.is_empty() => format!("{name} ({u})"),
        _ => name,
    }
}

/// The TOML read into [`Config`], an error at the line of the key it is about.
fn parse_toml(text: &str) -> Result<Config, ConfigError> {
    toml::from_str(text).map_err(|e| {
        let message = e.message().trim().to_string();
        let mut line = e.span().map(|s| line_of(text, s.start));
        // toml points an unknown field at its table: find the key's own line below it
        if let (Some(l), Some(key)) = (line, unknown_field(&message)) {
            if let Some(k) = text.lines().enumerate().skip(l - 1).find(|(_, t)| {
                t.trim_start()
                    .strip_prefix(key)
                    .is_some_and(|r| r.trim_start().starts_with('='))
            }) {
                line = Some(k.0 + 1);
            }
        }
        ConfigError { line, message }
    })
}

/// `[run]` and `[system]`: the audit's share, and τ positive and finite (a simulator serves
/// no other).
fn check_run_and_system(text: &str, config: &Config) -> Result<(), ConfigError> {
    let audit = config.run.audit;
    if !(0.0..=1.0).contains(&audit) {
        return Err(ConfigError {
            line: text
                .lines()
                .position(|l| l.trim_start().starts_with("audit"))
                .map(|i| i + 1),
            message: format!(
                "`run.audit` must be a share of tasks in [0, 1] (0 turns the audit off), got {audit}"
            ),
        });
    }
    if let Some(tau) = config.system.tau {
        if !(tau.is_finite() && tau > 0.0) {
            return Err(ConfigError {
                line: key_line(text, "system", "tau"),
                message: format!(
                    "`system.tau` must be a positive, finite sampling time in seconds, got {tau}"
                ),
            });
        }
    }
    Ok(())
}

/// The line of `key = ...` inside `[table]` (`None` when it is not found there).
fn key_line(text: &str, table: &str, key: &str) -> Option<usize> {
    let header = format!("[{table}]");
    let mut inside = false;
    for (i, l) in text.lines().enumerate() {
        let t = l.trim_start();
        if t.starts_with('[') {
            inside = t.starts_with(&header);
        } else if inside
            && t.strip_prefix(key)
                .is_some_and(|r| r.trim_start().starts_with('='))
        {
            return Some(i + 1);
        }
    }
    None
}

/// `[state]`: its dimension and its grid.
fn state_grid(text: &str, config: &Config) -> Result<(usize, Grid), ConfigError> {
    let st = &config.state;
    for (k, v) in [
        ("state.lb", &st.lb),
        ("state.ub", &st.ub),
        ("state.eta", &st.eta),
    ] {
        finite(text, k, v)?;
    }
    let n = st.lb.get_ref().len();
    if n == 0 {
        return Err(err_at(text, st.lb.span(), "`state.lb` is empty"));
    }
    for (k, v) in [("state.ub", &st.ub), ("state.eta", &st.eta)] {
        if v.get_ref().len() != n {
            return Err(err_at(
                text,
                v.span(),
                format!(
                    "`{k}` has {} entries but `state.lb` has {n}",
                    v.get_ref().len()
                ),
            ));
        }
    }
    // a coordinate without width has cells that reach outside X (a tile grid's one cell is
    // [lb, lb + eta]): refused, not silently widened
    if let Some(k) = (0..n).find(|&k| st.lb.get_ref()[k] == st.ub.get_ref()[k]) {
        return Err(err_at(
            text,
            st.ub.span(),
            format!(
                "`state.ub[{k}]` equals `state.lb[{k}]` ({}): the state space has no width in coordinate {k}, and \
                 its cells would reach outside it; give lb < ub (a coordinate the model keeps constant belongs in \
                 [system] options, not in the state)",
                st.lb.get_ref()[k]
            ),
        ));
    }
    let state_grid = Grid::new(st.grid, st.lb.get_ref(), st.ub.get_ref(), st.eta.get_ref())
        .map_err(|e| err_at(text, st.eta.span(), format!("state grid: {e}")))?;
    Ok((n, state_grid))
}

/// `[input]`: its dimension and its grid (one point of dimension 0 without inputs); the names
/// of both sets' coordinates checked.
fn input_grid(text: &str, config: &Config, n: usize) -> Result<(usize, Grid), ConfigError> {
    let inp = &config.input;
    for (k, v) in [
        ("input.lb", &inp.lb),
        ("input.ub", &inp.ub),
        ("input.eta", &inp.eta),
    ] {
        finite(text, k, v)?;
    }
    let m = inp.lb.get_ref().len();
    for (k, v) in [("input.ub", &inp.ub), ("input.eta", &inp.eta)] {
        if v.get_ref().len() != m {
            return Err(err_at(
                text,
                v.span(),
                format!(
                    "`{k}` has {} entries but `input.lb` has {m}",
                    v.get_ref().len()
                ),
            ));
        }
    }
    let input_grid = if m == 0 {
        // a model without input: one dummy input point of dimension 0
        Grid::no_input()
    } else {
        Grid::input_grid(inp.lb.get_ref(), inp.ub.get_ref(), inp.eta.get_ref())
            .map_err(|e| err_at(text, inp.eta.span(), format!("input grid: {e}")))?
    };
    check_names(text, config, n, m)?;
    let max_inputs = crate::protocol::revision::MAX_INPUTS;
    if input_grid.len() > max_inputs {
        return Err(err_at(
            text,
            inp.eta.span(),
            format!(
                "the input grid has {} points; a run may have at most {max_inputs} (the protocol's parameter \
                 revisions number them per refinement level): choose a larger `input.eta`",
                input_grid.len()
            ),
        ));
    }
    Ok((m, input_grid))
}

/// `[disturbance] bound`: w̄, empty when left out.
fn disturbance(text: &str, config: &Config) -> Result<Vec<f64>, ConfigError> {
    Ok(match &config.disturbance.bound {
        Some(b) => {
            finite(text, "disturbance.bound", b)?;
            if let Some(x) = b.get_ref().iter().find(|x| **x < 0.0) {
                return Err(err_at(
                    text,
                    b.span(),
                    format!("`disturbance.bound` must be >= 0, got {x}"),
                ));
            }
            b.get_ref().clone()
        }
        None => Vec::new(),
    })
}

/// `[growth]`: ε, β, the radius scale, and θ_max (default: twice the state space's widths).
fn growth(text: &str, config: &Config, n: usize) -> Result<Vec<f64>, ConfigError> {
    let st = &config.state;
    let g = &config.growth;
    for (k, v) in [("growth.epsilon", g.epsilon), ("growth.beta", g.beta)] {
        if !(v > 0.0 && v < 1.0) {
            return Err(ConfigError {
                line: None,
                message: format!("`{k}` must lie strictly between 0 and 1, got {v}"),
            });
        }
    }
    if !(g.radius_scale.is_finite() && g.radius_scale > 0.0) {
        return Err(ConfigError {
            line: None,
            message: format!(
                "`growth.radius_scale` must be positive, got {}",
                g.radius_scale
            ),
        });
    }
    Ok(match &g.theta_max {
        Some(t) => {
            if t.get_ref().len() != n || t.get_ref().iter().any(|v| !(v.is_finite() && *v > 0.0)) {
                return Err(err_at(
                    text,
                    t.span(),
                    format!("`growth.theta_max` needs {n} positive finite entries"),
                ));
            }
            t.get_ref().clone()
        }
        None => st
            .lb
            .get_ref()
            .iter()
            .zip(st.ub.get_ref())
            .map(|(l, u)| 2.0 * (u - l))
            .collect(),
    })
}

/// `[lipschitz]` and the estimation's sizes.
fn lipschitz(text: &str, config: &Config, input_grid: &Grid) -> Result<(), ConfigError> {
    if let Some(v) = &config.lipschitz.value {
        let bad = match v.get_ref() {
            LipschitzValue::One(x) => !(x.is_finite() && *x > 0.0),
            LipschitzValue::PerInput(xs) => {
                xs.len() != input_grid.len() || xs.iter().any(|x| !(x.is_finite() && *x > 0.0))
            }
        };
        if bad {
            return Err(err_at(
                text,
                v.span(),
                format!(
                    "`lipschitz.value` must be one positive number or {} (one per input)",
                    input_grid.len()
                ),
            ));
        }
    }
    for (key, v) in [
        ("lipschitz.batches", config.lipschitz.batches),
        (
            "lipschitz.pairs_per_batch",
            config.lipschitz.pairs_per_batch,
        ),
        ("cover.batches", config.cover.batches),
        ("cover.pairs_per_batch", config.cover.pairs_per_batch),
    ] {
        if v > MAX_ESTIMATION_SIZE {
            return Err(ConfigError {
                line: None,
                message: format!(
                    "`{key}` = {v} is more than the {MAX_ESTIMATION_SIZE} allowed (a batch's points are held in \
                     memory, and {v} of them would take {:.1} GB or hours of simulation)",
                    v as f64 * 2.0 * 8.0 * 8.0 / 1e9
                ),
            });
        }
    }
    if config.lipschitz.batches < 3 || config.lipschitz.pairs_per_batch < 1 {
        return Err(ConfigError {
            line: None,
            message: "`lipschitz.batches` must be >= 3 and `lipschitz.pairs_per_batch` >= 1".into(),
        });
    }
    if let Some(d) = config.lipschitz.delta {
        if !(d.is_finite() && d > 0.0) {
            return Err(ConfigError {
                line: None,
                message: format!("`lipschitz.delta` must be positive, got {d}"),
            });
        }
    }
    Ok(())
}

/// `[cover]`, and which growth bounds go with the covering guarantee.
fn cover(text: &str, config: &Config) -> Result<(), ConfigError> {
    let cv = &config.cover;
    if !(cv.pad_ratio.is_finite() && cv.pad_ratio > 0.0) {
        return Err(ConfigError {
            line: None,
            message: format!("`cover.pad_ratio` must be positive, got {}", cv.pad_ratio),
        });
    }
    if cv.max_points == 0 || cv.max_points > 1 << 24 {
        return Err(ConfigError {
            line: None,
            message: format!(
                "`cover.max_points` must lie in 1..={}, got {}",
                1u64 << 24,
                cv.max_points
            ),
        });
    }
    if let Some(c) = &cv.counts {
        let pts = c.get_ref().iter().map(|&v| v as u128).product::<u128>();
        if c.get_ref().contains(&0) || pts > 1 << 24 {
            return Err(err_at(
                text,
                c.span(),
                "`cover.counts` needs at least one point per coordinate and at most 2^24 points in all",
            ));
        }
    }
    if let Some(m) = &cv.m {
        let rows: Vec<&Vec<f64>> = match m.get_ref() {
            MatrixValue::One(r) => r.iter().collect(),
            MatrixValue::PerInput(ms) => ms.iter().flatten().collect(),
        };
        if rows
            .iter()
            .any(|r| r.iter().any(|v| !(v.is_finite() && *v >= 0.0)))
        {
            return Err(err_at(
                text,
                m.span(),
                "`cover.m` entries must be finite and >= 0",
            ));
        }
    }
    if cv.batches < 3 || cv.pairs_per_batch < 1 || !(cv.delta > 0.0 && cv.delta <= 0.5) {
        return Err(ConfigError {
            line: None,
            message: "`cover.batches` must be >= 3, `cover.pairs_per_batch` >= 1 and `cover.delta` in (0, 0.5]"
                .into(),
        });
    }
    if config.growth.guarantee != Guarantee::Cover && (cv.counts.is_some() || cv.m.is_some()) {
        return Err(ConfigError {
            line: cv.counts.as_ref().map(|c| line_of(text, c.span().start)),
            message: "`[cover]` is set but `growth.guarantee` is not \"cover\"".into(),
        });
    }
    if config.growth.growth_bound != GrowthBoundKind::Scenario
        && config.growth.guarantee == Guarantee::Cover
    {
        return Err(ConfigError {
            line: None,
            message: format!(
                "`growth.growth_bound = {:?}` is its own method; `growth.guarantee = \"cover\"` goes with the \
                 default `scenario` bound",
                config.growth.growth_bound
            ),
        });
    }
    Ok(())
}

/// `[refinement]`: its bound, factor, levels and grid.
fn refinement(config: &Config, state_grid: &Grid) -> Result<(), ConfigError> {
    let st = &config.state;
    if config.refinement.is_some()
        && !matches!(
            config.growth.growth_bound,
            GrowthBoundKind::Scenario | GrowthBoundKind::Pairwise
        )
    {
        return Err(ConfigError {
            line: None,
            message: "`[refinement]` goes with the scenario (pairwise) or cover bounds".into(),
        });
    }
    if let Some(rf) = &config.refinement {
        if rf.factor != 2 {
            return Err(ConfigError {
                line: None,
                message: format!(
                    "`refinement.factor` must be 2 (cells halve per level), got {}",
                    rf.factor
                ),
            });
        }
        if !(1..=12).contains(&rf.max_levels) {
            return Err(ConfigError {
                line: None,
                message: format!(
                    "`refinement.max_levels` must lie in 1..=12, got {}",
                    rf.max_levels
                ),
            });
        }
        if st.grid != GridConvention::Tile {
            return Err(ConfigError {
                line: None,
                message: "`[refinement]` needs `state.grid = \"tile\"` (levels nest by halving tile cells)".into(),
            });
        }
        let mut g = state_grid.clone();
        for _ in 1..rf.max_levels {
            g = g.refined().ok_or_else(|| ConfigError {
                line: None,
                message: format!(
                    "`refinement.max_levels` = {}: the finest grid would have more cells than a 32-bit id can name",
                    rf.max_levels
                ),
            })?;
        }
    }
    Ok(())
}

/// `[spec]`: the sets of its kind, the initial state, the LTL formula or automaton.
/// `[spec] initial`: finite, one entry per state coordinate.
fn initial(text: &str, config: &Config, n: usize) -> Result<Option<Vec<f64>>, ConfigError> {
    let Some(x) = &config.spec.initial else {
        return Ok(None);
    };
    finite(text, "spec.initial", x)?;
    if x.get_ref().len() != n {
        return Err(err_at(
            text,
            x.span(),
            format!(
                "`spec.initial` has {} entries, the state dimension is {n}",
                x.get_ref().len()
            ),
        ));
    }
    Ok(Some(x.get_ref().clone()))
}

impl Resolved {
    /// State coordinate `k` for people: its `[state] names` entry (default `x_k`) with its unit.
    pub fn state_label(&self, k: usize) -> String {
        let st = &self.config.state;
        label(&st.names, &st.units, format!("x_{k}"), k)
    }

    /// Input coordinate `k` for people: its `[input] names` entry (default `u_k`) with its unit.
    pub fn input_label(&self, k: usize) -> String {
        let inp = &self.config.input;
        label(&inp.names, &inp.units, format!("u_{k}"), k)
    }

    /// Parses and checks a configuration that names no file (`[spec] automaton` needs
    /// [`Resolved::parse_with`]).
    pub fn parse(text: &str) -> Result<Resolved, ConfigError> {
        Self::parse_with(text, &|p: &str| {
            Err(format!(
                "this configuration is read without its folder, so {p} cannot be found"
            ))
        })
    }

    /// Parses and checks a configuration; `read` gives the text of a file it names (`[spec]
    /// automaton`, a path relative to the configuration's folder): `common` reads no file.
    pub fn parse_with(
        text: &str,
        read: &dyn Fn(&str) -> Result<String, String>,
    ) -> Result<Resolved, ConfigError> {
        let config = parse_toml(text)?;
        check_run_and_system(text, &config)?;
        let (n, state_grid) = state_grid(text, &config)?;
        let (_, input_grid) = input_grid(text, &config, n)?;
        let w_bar = disturbance(text, &config)?;
        let theta_max = growth(text, &config, n)?;
        lipschitz(text, &config, &input_grid)?;
        cover(text, &config)?;
        refinement(&config, &state_grid)?;
        let initial = initial(text, &config, n)?;
        let spec = Spec::resolve(text, &config.spec, n, read)?;
        Ok(Resolved {
            text: text.to_string(),
            config,
            state_grid,
            input_grid,
            w_bar,
            spec,
            initial,
            theta_max,
        })
    }

    /// State dimension.
    pub fn n(&self) -> usize {
        self.state_grid.dim()
    }

    /// Input points, row-major.
    pub fn inputs(&self) -> Vec<Vec<f64>> {
        (0..self.input_grid.len())
            .map(|u| self.input_grid.center_vec(u))
            .collect()
    }

    /// The given covering matrices M per input (`n` rows each), if any.
    pub fn given_m(&self) -> Option<Vec<Vec<Vec<f64>>>> {
        self.config.cover.m.as_ref().map(|v| match v.get_ref() {
            MatrixValue::One(m) => vec![m.clone(); self.input_grid.len()],
            MatrixValue::PerInput(ms) => ms.clone(),
        })
    }

    /// The given Lipschitz constants per input, if any.
    pub fn given_lipschitz(&self) -> Option<Vec<f64>> {
        self.config
            .lipschitz
            .value
            .as_ref()
            .map(|v| match v.get_ref() {
                LipschitzValue::One(x) => vec![*x; self.input_grid.len()],
                LipschitzValue::PerInput(xs) => xs.clone(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = r#"
seed = 3
[system]
simulator = "dcdc"
[state]
lb = [0.65, 4.95]
ub = [1.65, 5.95]
eta = [0.005, 0.005]
[input]
lb = [1]
ub = [2]
eta = [1]
[spec]
kind = "reach-and-stay"
initial = [0.7, 5.4]
target = [{ lo = [1.1, 5.4], hi = [1.6, 5.9] }]
"#;

    /// `[spec]` with the objective `kind` and the sets `sets` (TOML lines) on BASE's grid.
    fn with_spec(kind: &str, sets: &str) -> String {
        let at = BASE.find("[spec]").unwrap();
        format!("{}[spec]\nkind = \"{kind}\"\n{sets}\n", &BASE[..at])
    }

    const BOX: &str = "{ lo = [1.1, 5.4], hi = [1.6, 5.9] }";

    #[test]
    fn every_objective_refuses_a_set_it_does_not_use_at_its_line() {
        let cases = [
            (
                "safety",
                format!("safe = [{BOX}]\ntarget = [{BOX}]"),
                "spec.target",
                16,
            ),
            (
                "reach-avoid",
                format!("target = [{BOX}]\nsafe = [{BOX}]"),
                "spec.safe",
                16,
            ),
            (
                "reach-and-stay",
                format!("target = [{BOX}]\ntargets = [[{BOX}]]"),
                "spec.targets",
                16,
            ),
            (
                "recurrence",
                format!("targets = [[{BOX}]]\ntarget = [{BOX}]"),
                "spec.target",
                16,
            ),
            (
                "ltl",
                format!("formula = \"F a\"\nlabels.a = [{BOX}]\navoid = [{BOX}]"),
                "spec.avoid",
                17,
            ),
        ];
        for (kind, sets, key, line) in cases {
            let text = with_spec(kind, &sets);
            let e = Resolved::parse(&text).unwrap_err();
            assert!(
                e.message
                    .contains(&format!("`{key}` is not used by this objective")),
                "{kind}: {e}"
            );
            assert_eq!(e.line, Some(line), "{kind}: {e}\n{text}");
        }
        // and each accepts its own sets
        for (kind, sets) in [
            ("safety", format!("safe = [{BOX}]\navoid = [{BOX}]")),
            ("reach-avoid", format!("target = [{BOX}]\navoid = [{BOX}]")),
            ("reach-and-stay", format!("target = [{BOX}]")),
            (
                "recurrence",
                format!("targets = [[{BOX}], [{BOX}]]\navoid = [{BOX}]"),
            ),
            ("ltl", format!("formula = \"F a\"\nlabels.a = [{BOX}]")),
        ] {
            let r = Resolved::parse(&with_spec(kind, &sets)).unwrap();
            assert_eq!(r.spec.kind(), r.config.spec.kind, "{kind}");
        }
    }

    #[test]
    fn every_objective_needs_its_sets() {
        for (kind, sets, says) in [
            ("safety", "", "a safety spec needs `spec.safe`"),
            ("reach-avoid", "", "a reach-avoid spec needs `spec.target`"),
            (
                "reach-and-stay",
                "",
                "a reach-and-stay spec needs `spec.target`",
            ),
            ("recurrence", "", "a recurrence spec needs `spec.targets`"),
            ("recurrence", "targets = [[]]", "`spec.targets[0]` is empty"),
            ("ltl", "", "an ltl spec needs `spec.formula`"),
        ] {
            let e = Resolved::parse(&with_spec(kind, sets)).unwrap_err();
            assert!(e.message.contains(says), "{kind}: {e}");
        }
        // a set of the wrong dimension, at its line, in each objective's own sets
        let bad = "{ lo = [1.1], hi = [1.6] }";
        for (kind, sets) in [
            ("safety", format!("safe = [{bad}]")),
            ("reach-avoid", format!("target = [{BOX}]\navoid = [{bad}]")),
            ("recurrence", format!("targets = [[{BOX}], [{bad}]]")),
        ] {
            let e = Resolved::parse(&with_spec(kind, &sets)).unwrap_err();
            assert!(
                e.message.contains("a box needs 2 coordinates"),
                "{kind}: {e}"
            );
            assert!(e.line.is_some(), "{kind}: {e}");
        }
    }

    #[test]
    fn parses_the_dcdc_example() {
        let r = Resolved::parse(BASE).unwrap();
        assert_eq!(r.state_grid.len(), 40_000);
        assert_eq!(r.input_grid.len(), 2);
        assert_eq!(r.config.seed, 3);
        assert!(r.w_bar.is_empty());
    }

    #[test]
    fn a_state_coordinate_without_width_is_refused_naming_it() {
        // its one tile cell would be [4.95, 4.955], outside X = {4.95} in that coordinate
        let bad = BASE.replace("ub = [1.65, 5.95]", "ub = [1.65, 4.95]");
        let e = Resolved::parse(&bad).unwrap_err();
        assert!(
            e.message
                .contains("`state.ub[1]` equals `state.lb[1]` (4.95)")
                && e.message.contains("no width"),
            "{e}"
        );
        assert_eq!(e.line, Some(7), "{e:?}");
        // a single input point is fine
        let one = BASE.replace("lb = [1]\nub = [2]", "lb = [1]\nub = [1]");
        assert_eq!(Resolved::parse(&one).unwrap().input_grid.len(), 1);
    }

    #[test]
    fn more_inputs_than_the_protocol_numbers_are_refused() {
        // U = [0, 997] with eta 1 has 998 points, the most a run may have; one more is refused
        let ok = BASE.replace("lb = [1]\nub = [2]", "lb = [0]\nub = [997]");
        assert_eq!(Resolved::parse(&ok).unwrap().input_grid.len(), 998);
        let bad = BASE.replace("lb = [1]\nub = [2]", "lb = [0]\nub = [998]");
        let e = Resolved::parse(&bad).unwrap_err();
        assert!(
            e.message.contains("999 points") && e.message.contains("at most 998"),
            "{e}"
        );
        assert_eq!(e.line, Some(12), "{e:?}");
    }

    #[test]
    fn unknown_keys_name_key_and_line() {
        let text = BASE.replace("[input]", "[input]\nfoo = 1");
        let e = Resolved::parse(&text).unwrap_err();
        assert!(e.message.contains("foo"), "{e:?}");
        assert_eq!(e.line, Some(10), "{e:?}");
    }

    #[test]
    fn inconsistent_dimensions_name_key_and_line() {
        let text = BASE.replace("eta = [0.005, 0.005]", "eta = [0.005]");
        let e = Resolved::parse(&text).unwrap_err();
        assert!(e.message.contains("state.eta"), "{e}");
        assert_eq!(e.line, Some(8));
        let text = BASE.replace("initial = [0.7, 5.4]", "initial = [0.7]");
        let e = Resolved::parse(&text).unwrap_err();
        assert!(e.message.contains("spec.initial"), "{e}");
        assert_eq!(e.line, Some(15));
        let text = BASE.replace("hi = [1.6, 5.9]", "hi = [1.6]");
        let e = Resolved::parse(&text).unwrap_err();
        assert!(e.message.contains("spec.target"), "{e}");
    }

    #[test]
    fn bad_values_are_errors() {
        let text = BASE.replace("[spec]", "[growth]\nepsilon = 1.5\n[spec]");
        assert!(Resolved::parse(&text)
            .unwrap_err()
            .message
            .contains("epsilon"));
        let text = BASE.replace("[spec]", "[lipschitz]\nvalue = [1.0]\n[spec]");
        assert!(Resolved::parse(&text)
            .unwrap_err()
            .message
            .contains("lipschitz.value"));
        let text = BASE.replace("[spec]", "[growth]\nobjective = \"fastest\"\n[spec]");
        assert!(Resolved::parse(&text).is_err());
        // the audit share
        assert_eq!(Resolved::parse(BASE).unwrap().config.run.audit, 0.02);
        let text = BASE.replace("[spec]", "[run]\naudit = 1.5\n[spec]");
        let e = Resolved::parse(&text).unwrap_err();
        assert!(e.message.contains("run.audit") && e.line.is_some(), "{e}");
        let text = BASE.replace("[spec]", "[run]\naudit = 0\n[spec]");
        assert_eq!(Resolved::parse(&text).unwrap().config.run.audit, 0.0);
    }

    #[test]
    fn tau_must_be_positive_and_finite_at_parse_time_with_its_line() {
        for bad in ["-1.0", "0.0", "nan", "inf"] {
            let text = BASE.replace(
                "simulator = \"dcdc\"",
                &format!("simulator = \"an-external-model\"\ntau = {bad}"),
            );
            let e = Resolved::parse(&text).unwrap_err();
            assert!(e.message.contains("system.tau"), "{bad}: {e}");
            assert_eq!(e.line, Some(5), "{bad}: {e}");
        }
        let text = BASE.replace("simulator = \"dcdc\"", "simulator = \"dcdc\"\ntau = 0.25");
        assert_eq!(
            Resolved::parse(&text).unwrap().config.system.tau,
            Some(0.25)
        );
    }
}
