//! Stage 1, *estimate*: the batch maxima from which the plan fits the Lipschitz constants L(u)
//! (Algorithm 2) or, under the covering guarantee, the matrices M(u).
//!
//! Takes the resolved configuration and the seed; gives an [`Estimate`]: the estimation's spec
//! (X × W, batches, pairs, δ, as the workers receive it), its jobs (one per input; none when L or
//! M is given or not used) and their maxima, run through an [`Executor`]. Nothing is fitted here
//! (the plan does that, purely), and nothing but the executor simulates.

use crate::executor::{Estimation, Executor};
use anyhow::Result;
use ddabs_common::config::{GrowthBoundKind, Guarantee, Resolved};
use ddabs_common::growth::GrowthParams;
use ddabs_common::lipschitz::{default_delta, LipschitzJob};
use ddabs_common::protocol::LipschitzSpec;
use ddabs_common::task::SamplingParams;
use std::time::Instant;

/// What the estimation stage gave.
#[derive(Clone, Debug)]
pub struct Estimate {
    /// The spec and jobs that ran.
    pub estimation: Estimation,
    /// The batch maxima per job (flattened, [`LipschitzJob::width`] per batch).
    pub maxima: Vec<Vec<f64>>,
    /// Seconds spent.
    pub seconds: f64,
}

/// The estimation of a run: Algorithm 2 over X × W (scenario guarantee, L not given, a bound
/// that uses L), single-coordinate slopes over the grid's extent × W (covering guarantee, M not
/// given), or nothing to run.
pub fn estimation(r: &Resolved, seed: u64, w_bar: &[f64]) -> Result<Estimation> {
    let g = &r.config.growth;
    let cover = g.guarantee == Guarantee::Cover;
    // M must hold on every cell x W, also where a tile cell reaches past X
    let (mut lo, mut hi) = if cover {
        let ext = r.state_grid.extent();
        (ext.lo, ext.hi)
    } else {
        (r.state_grid.lb.clone(), r.state_grid.ub.clone())
    };
    lo.extend(w_bar.iter().map(|w| 0.0 - w));
    hi.extend(w_bar.iter().copied());
    let (spec, run) = if cover {
        let cv = &r.config.cover;
        let spec = LipschitzSpec {
            lo,
            hi,
            batches: cv.batches as u32,
            pairs_per_batch: cv.pairs_per_batch as u32,
            delta: cv.delta,
            coordinate: true,
        };
        (spec, r.given_m().is_none())
    } else {
        let cl = &r.config.lipschitz;
        let not_used = matches!(
            g.growth_bound,
            GrowthBoundKind::Model | GrowthBoundKind::Exact
        );
        let run = !not_used && r.given_lipschitz().is_none();
        let delta = if run {
            cl.delta
                .unwrap_or_else(|| default_delta(&r.state_grid.lb, &r.state_grid.ub, w_bar))
        } else {
            0.0
        };
        let spec = LipschitzSpec {
            lo,
            hi,
            batches: cl.batches as u32,
            pairs_per_batch: cl.pairs_per_batch as u32,
            delta,
            coordinate: false,
        };
        (spec, run)
    };
    let jobs = if run {
        r.inputs()
            .iter()
            .enumerate()
            .map(|(u, x)| spec.job(seed, u as u64, x, r.n()))
            .collect()
    } else {
        Vec::new()
    };
    let params = revision_zero(r, &jobs);
    Ok(Estimation { spec, jobs, params })
}

/// Revision 0 of the sampling parameters: the grid, the inputs, w̄ and the seed Algorithm 2's
/// points need; N, γ and L are placeholders the estimation never reads.
fn revision_zero(r: &Resolved, jobs: &[LipschitzJob]) -> Option<SamplingParams> {
    let j0 = jobs.first()?;
    let placeholder = GrowthParams {
        form: r.config.growth.bound_form,
        objective: r.config.growth.objective,
        radius_mode: r.config.growth.radius,
        gamma: 0.0,
        lipschitz: 1.0,
        theta_max: r.theta_max.clone(),
        cell_radius: r.state_grid.radius(),
        weight_radius: r.state_grid.radius(),
        cover: None,
    };
    Some(SamplingParams {
        seed: j0.seed,
        grid: r.state_grid.clone(),
        inputs: jobs.iter().map(|j| j.input.clone()).collect(),
        w_bar: j0.hi[r.n()..].to_vec(),
        samples: 1,
        growth: vec![placeholder; jobs.len()],
        cover: None,
        pairwise: false,
    })
}

/// Runs the estimation of a run through `exec` (`w_bar`: the system's disturbance bound).
pub fn estimate(
    r: &Resolved,
    seed: u64,
    w_bar: &[f64],
    exec: &mut dyn Executor,
) -> Result<Estimate> {
    let started = Instant::now();
    let estimation = estimation(r, seed, w_bar)?;
    let maxima = exec.lipschitz(&estimation)?;
    Ok(Estimate {
        estimation,
        maxima,
        seconds: started.elapsed().as_secs_f64(),
    })
}
