//! Running on the bus: the coordinator role, and the embedded default of `ddabs run` that starts
//! the coordinator, K workers and the built-in simulator in one process, talking over real Zenoh
//! sessions on loopback.

use crate::bus::scheduler::{BusCoordinator, BusExecutor, DEFAULT_LEASE};
use crate::pipeline::report::RunOutput;
use crate::pipeline::run::{run_with, write_manifest, RunOptions};
use anyhow::{Context, Result};
use ddabs_bus::{self as bus, BusOptions};
use ddabs_common::config::Resolved;
use ddabs_common::protocol::keys;
use ddabs_sim_adapters::BUILTIN;
use ddabs_worker::node::{run_worker, RecordTarget, WorkerOptions};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// What to start next to the coordinator.
#[derive(Clone, Debug)]
pub struct Embedded {
    /// Workers to start (when none is there already).
    pub workers: usize,
    /// Solver threads per worker (default: cores / workers).
    pub threads: Option<usize>,
    /// Whether workers may call the built-in simulator in-process instead of over the bus.
    pub local_sim: bool,
    /// Whether to start anything at all (false for `ddabs coordinator`).
    pub start_nodes: bool,
    /// Take the samples from this recording instead of a simulator.
    pub samples_from: Option<std::path::PathBuf>,
}

/// Checks that a recording was made with the same sampling setup as `r` (system, grids,
/// disturbance, seed, Lipschitz estimation), so that its successors belong to this run's points.
pub fn check_recording_matches(r: &Resolved, seed: u64, dir: &std::path::Path) -> Result<()> {
    let m = ddabs_recordings::Manifest::read(dir)?;
    m.verify(dir)
        .with_context(|| format!("--samples-from {}", dir.display()))?;
    let rec = Resolved::parse(&m.config).context("the recording's configuration")?;
    let mut diffs = Vec::new();
    if m.seed != seed {
        diffs.push(format!("seed {} (recording) vs {seed}", m.seed));
    }
    if rec.config.system != r.config.system {
        diffs.push("[system]".to_string());
    }
    if rec.state_grid != r.state_grid {
        diffs.push("the state grid".to_string());
    }
    if rec.input_grid != r.input_grid {
        diffs.push("the input grid".to_string());
    }
    if rec.w_bar != r.w_bar {
        diffs.push("[disturbance]".to_string());
    }
    let (a, b) = (&rec.config.lipschitz, &r.config.lipschitz);
    if r.given_lipschitz().is_none()
        && (a.batches != b.batches || a.pairs_per_batch != b.pairs_per_batch || a.delta != b.delta)
    {
        diffs.push("the Lipschitz estimation settings".to_string());
    }
    let (ga, gb) = (rec.config.growth.guarantee, r.config.growth.guarantee);
    if ga != gb {
        diffs.push(format!("guarantee ({ga:?} vs {gb:?})"));
    } else if gb == ddabs_common::config::Guarantee::Cover && rec.config.cover != r.config.cover {
        diffs.push("[cover] (it decides the sample grid)".to_string());
    }
    if !diffs.is_empty() {
        anyhow::bail!(
            "{} was recorded with another {}: its samples are not this run's points",
            dir.display(),
            diffs.join(", ")
        );
    }
    Ok(())
}

/// A tokio runtime for the bus roles.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

fn run_id() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    format!(
        "run-{:x}-{:x}",
        std::process::id(),
        t.as_nanos() & 0xffff_ffff
    )
}

async fn live(session: &zenoh::Session, key: &str) -> usize {
    let Ok(r) = session
        .liveliness()
        .get(key)
        .timeout(Duration::from_secs(1))
        .await
    else {
        return 0;
    };
    let mut n = 0;
    while r.recv_async().await.is_ok() {
        n += 1;
    }
    n
}

/// Runs a configuration on the bus. With no endpoints, it listens on a free loopback port and
/// starts everything itself; with `--connect` it joins a deployment and starts only what is not
/// there.
pub fn run_on_bus(
    r: &Resolved,
    opts: &RunOptions,
    mut bus_opts: BusOptions,
    emb: Embedded,
) -> Result<RunOutput> {
    let rt = runtime()?;
    let standalone =
        bus_opts.listen.is_empty() && bus_opts.connect.is_empty() && bus_opts.config_file.is_none();
    if standalone {
        let port = bus::free_loopback_port().context("finding a free loopback port")?;
        bus_opts.listen = vec![format!("tcp/127.0.0.1:{port}")];
    }
    let session = rt.block_on(bus::open(&bus_opts))?;
    let endpoint: Vec<String> = if !bus_opts.listen.is_empty() {
        bus_opts.listen.clone()
    } else {
        bus_opts.connect.clone()
    };
    let (stop_tx, stop_rx) = watch::channel(false);
    let run = run_id();
    let mut handles = Vec::new();
    let recorded = match &emb.samples_from {
        Some(dir) => {
            check_recording_matches(r, opts.seed.unwrap_or(r.config.seed), dir)?;
            tracing::info!(recording = %dir.display(), "loading recorded samples");
            Some(Arc::new(ddabs_worker::node::RecordedSamples::load(dir)?))
        }
        None => None,
    };
    if emb.start_nodes {
        let model = r.config.system.simulator.clone();
        let (have_workers, have_sims) = rt.block_on(async {
            (
                live(&session, &format!("{}/live/worker/**", keys::ROOT)).await,
                live(&session, &format!("{}/live/sim/{model}/**", keys::ROOT)).await,
            )
        });
        let node_opts = BusOptions {
            listen: Vec::new(),
            connect: endpoint.clone(),
            config_file: if standalone {
                None
            } else {
                bus_opts.config_file.clone()
            },
        };
        let builtin = BUILTIN.contains(&model.as_str());
        // the embedded simulator and in-process simulators serve whatever τ and options a run
        // asks for (each request names them), like `ddabs sim MODEL`
        let catalogue = if builtin {
            Some(Arc::new(ddabs_sim_adapters::node::Catalogue::builtin(
                &model, None, None,
            )?))
        } else {
            None
        };
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2);
        if recorded.is_some() {
            tracing::info!("samples come from the recording; no simulator is started");
        } else if have_sims == 0 && builtin && !emb.local_sim {
            let sess = rt.block_on(bus::open(&node_opts))?;
            let mut stop = stop_rx.clone();
            let cat = catalogue.clone().expect("built-in");
            let threads = emb.threads.unwrap_or(cores);
            handles.push(rt.spawn(async move {
                let _ = ddabs_sim_adapters::node::serve(sess, cat, Some(threads), async move {
                    let _ = stop.wait_for(|s| *s).await;
                })
                .await;
            }));
        } else if have_sims == 0 && !builtin {
            tracing::info!(
                "waiting for a simulator of model `{model}` to connect ({})",
                endpoint.join(", ")
            );
        }
        if have_workers == 0 || recorded.is_some() {
            let k = emb.workers.max(1);
            let threads = emb.threads.unwrap_or((cores / k).max(1));
            let local = if emb.local_sim { catalogue } else { None };
            for _ in 0..k {
                let sess = rt.block_on(bus::open(&node_opts))?;
                let mut stop = stop_rx.clone();
                let wo = WorkerOptions {
                    threads,
                    slots: 2,
                    local_sim: local.clone(),
                    max_tasks: None,
                    samples_from: recorded.clone(),
                    runs: Some(vec![run.clone()]),
                    fault: None,
                    // nothing is recorded without a spec; the folder is then never made
                    record: RecordTarget::Exact(
                        opts.record
                            .as_ref()
                            .map(|r| r.dir.clone())
                            .unwrap_or_default()
                            .into(),
                    ),
                };
                handles.push(rt.spawn(async move {
                    let _ = run_worker(sess, wo, async move {
                        let _ = stop.wait_for(|s| *s).await;
                    })
                    .await;
                }));
            }
        }
    }
    let coord = rt.block_on(BusCoordinator::start(session, run, DEFAULT_LEASE))?;
    tracing::info!(
        run = coord.run,
        endpoints = endpoint.join(", "),
        "coordinator ready"
    );
    let mut exec = BusExecutor {
        coord,
        rt: &rt,
        task_pairs: 64,
        task_batches: 50,
        record: opts.record.clone(),
        model: r.config.system.simulator.clone(),
        tau: crate::pipeline::model::system(r)?.info.tau,
        options: ddabs_common::protocol::canonical_options(&r.config.system.options),
        spec: None,
    };
    // the audit checks workers and simulators that are not this process's own
    let trusted = standalone && emb.start_nodes;
    exec.coord.set_audit(
        r.config.run.audit,
        opts.seed.unwrap_or(r.config.seed),
        trusted.then(|| "every worker and simulator runs inside this process".to_string()),
    );
    let run = exec.coord.run.clone();
    write_manifest(r, opts, &run, None)?;
    let out = run_with(r, opts, &mut exec);
    let BusExecutor { coord, .. } = exec;
    rt.block_on(coord.finish());
    let _ = stop_tx.send(true);
    rt.block_on(async {
        for h in handles {
            let _ = tokio::time::timeout(Duration::from_secs(5), h).await;
        }
    });
    rt.shutdown_timeout(Duration::from_secs(2));
    let out = out?;
    write_manifest(r, opts, &run, Some(&out))?;
    Ok(out)
}
