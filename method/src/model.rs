//! The run's simulator: the built-in model named by `[system] simulator`, or the description of
//! an external one, and the configuration's dimensions checked against it.

use anyhow::{bail, Context, Result};
use ddabs_common::config::Resolved;
use ddabs_common::protocol;
use ddabs_sim::{builtin, Model, SystemInfo, BUILTIN};

/// Parses and checks a configuration whose files (`[spec] automaton`) are relative to `dir`,
/// the configuration's folder (or a run's output folder, where they are copied).
pub fn parse_in(
    text: &str,
    dir: &std::path::Path,
) -> Result<Resolved, ddabs_common::config::ConfigError> {
    Resolved::parse_with(text, &|p: &str| {
        std::fs::read_to_string(dir.join(p)).map_err(|e| format!("{}: {e}", dir.join(p).display()))
    })
}

/// The run's simulator as the stages need it.
pub struct System {
    /// The built-in model (`None` for an external simulator that serves the bus).
    pub model: Option<Model>,
    /// What it is: name, dimensions, τ.
    pub info: SystemInfo,
    /// The disturbance bound w̄, one entry per disturbance coordinate of the model.
    pub w_bar: Vec<f64>,
}

impl System {
    /// The built-in model's simulator, shared (an in-process executor calls it).
    pub fn simulator(&self) -> Result<std::sync::Arc<dyn ddabs_sim::Simulator>> {
        match &self.model {
            Some(m) => Ok(m.sim.clone()),
            None => bail!(
                "simulator `{}` is not built in; it can only serve a run on the bus",
                self.info.name
            ),
        }
    }
}

/// The τ a run serves, without building its model: `[system] tau`, or the built-in model's
/// default (from [`ddabs_sim::BUILTIN_TABLE`]).
pub fn tau_of(r: &Resolved) -> Result<f64> {
    let sys = &r.config.system;
    match (sys.tau, ddabs_sim::builtin_info(&sys.simulator)) {
        (Some(t), _) => Ok(t),
        (None, Some(b)) => Ok(b.default_tau),
        (None, None) => bail!(
            "[system] tau is required for the external simulator `{}`",
            sys.simulator
        ),
    }
}

/// [`model_for`] as a [`System`].
pub fn system(r: &Resolved) -> Result<System> {
    let (model, info, w_bar) = model_for(r)?;
    Ok(System { model, info, w_bar })
}

/// Builds the model (built-in simulators only; `None` for an external simulator that serves the
/// bus) and checks the configuration's dimensions against it. For an external simulator the
/// dimensions come from the configuration and its replies are checked against them.
pub fn model_for(r: &Resolved) -> Result<(Option<Model>, SystemInfo, Vec<f64>)> {
    let sys = &r.config.system;
    if !BUILTIN.contains(&sys.simulator.as_str()) {
        if !protocol::keys::valid_chunk(&sys.simulator) {
            bail!(
                "[system] simulator {:?} is not a valid model name (letters, digits, - _ .)",
                sys.simulator
            );
        }
        let Some(tau) = sys.tau else {
            bail!(
                "[system] tau is required for the external simulator `{}`",
                sys.simulator
            );
        };
        let info = SystemInfo {
            name: sys.simulator.clone(),
            state_dim: r.n(),
            input_dim: r.input_grid.dim(),
            dist_dim: r.w_bar.len(),
            tau,
        };
        return Ok((None, info, r.w_bar.clone()));
    }
    let model = builtin(&sys.simulator, sys.tau, &sys.options).context("[system]")?;
    let info = model.sim.info();
    if r.n() != info.state_dim {
        bail!(
            "[state] has {} dimensions but simulator `{}` has {} state coordinates",
            r.n(),
            info.name,
            info.state_dim
        );
    }
    if r.input_grid.dim() != info.input_dim {
        bail!(
            "[input] has {} dimensions but simulator `{}` takes {} inputs",
            r.input_grid.dim(),
            info.name,
            info.input_dim
        );
    }
    let w_bar = if r.w_bar.is_empty() {
        vec![0.0; info.dist_dim]
    } else if r.w_bar.len() == info.dist_dim {
        r.w_bar.clone()
    } else {
        bail!(
            "`disturbance.bound` has {} entries but simulator `{}` has {} disturbance coordinates",
            r.w_bar.len(),
            info.name,
            info.dist_dim
        );
    };
    Ok((Some(model), info, w_bar))
}
