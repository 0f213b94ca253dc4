//! `ddabs-bus`: the Zenoh plumbing every ddabs role shares — sessions with explicit endpoints
//! and multicast scouting off, the options of `--listen`, `--connect` and `--zenoh-config`, node
//! ids and the reliable, blocking query. It knows no message of the protocol (those are
//! `ddabs_common::protocol`), only how bytes travel.

#![warn(missing_docs)]

use std::path::PathBuf;
use std::time::Duration;

/// Errors opening or using the bus.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// Configuration rejected by Zenoh.
    #[error("zenoh configuration: {0}")]
    Config(String),
    /// The session could not be opened.
    #[error("opening the zenoh session: {0}")]
    Open(String),
    /// A declaration or query failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// How a role joins the bus.
#[derive(Clone, Debug, Default)]
pub struct BusOptions {
    /// Endpoints to listen on (e.g. `tcp/127.0.0.1:7447`). A role that listens runs as a router.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// A full Zenoh JSON5 configuration (routers, TLS, access control); `listen`/`connect` are
    /// added to it.
    pub config_file: Option<PathBuf>,
}

fn json_list(v: &[String]) -> String {
    let items: Vec<String> = v.iter().map(|e| format!("{e:?}")).collect();
    format!("[{}]", items.join(","))
}

/// Builds the Zenoh configuration of a role.
pub fn config(opts: &BusOptions) -> Result<zenoh::Config, BusError> {
    let mut c = match &opts.config_file {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| BusError::Config(format!("{}: {e}", p.display())))?,
        None => {
            let mut c = zenoh::Config::default();
            let mode = if opts.listen.is_empty() {
                "client"
            } else {
                "router"
            };
            let set = |c: &mut zenoh::Config, k: &str, v: &str| {
                c.insert_json5(k, v)
                    .map_err(|e| BusError::Config(format!("{k}: {e}")))
            };
            set(&mut c, "mode", &format!("{mode:?}"))?;
            set(&mut c, "scouting/multicast/enabled", "false")?;
            set(&mut c, "scouting/delay", "0")?;
            // a client waits for its router instead of failing at once
            set(&mut c, "connect/timeout_ms", "-1")?;
            set(&mut c, "connect/exit_on_failure", "false")?;
            set(&mut c, "listen/endpoints", &json_list(&opts.listen))?;
            c
        }
    };
    if !opts.connect.is_empty() {
        c.insert_json5("connect/endpoints", &json_list(&opts.connect))
            .map_err(|e| BusError::Config(format!("connect/endpoints: {e}")))?;
    }
    if opts.config_file.is_some() && !opts.listen.is_empty() {
        c.insert_json5("listen/endpoints", &json_list(&opts.listen))
            .map_err(|e| BusError::Config(format!("listen/endpoints: {e}")))?;
    }
    Ok(c)
}

/// Opens a session for a role.
pub async fn open(opts: &BusOptions) -> Result<zenoh::Session, BusError> {
    let c = config(opts)?;
    zenoh::open(c)
        .await
        .map_err(|e| BusError::Open(e.to_string()))
}

/// A free TCP port on loopback (bound and released; the embedded run listens on it).
pub fn free_loopback_port() -> std::io::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(l.local_addr()?.port())
}

/// A process-unique id for a node: `<role>-<pid>-<n>`.
pub fn node_id(role: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or(Duration::ZERO)
        .subsec_nanos();
    format!("{role}-{}-{n}-{:x}", std::process::id(), t & 0xffff)
}

/// Sends a query with reliable, blocking delivery and returns the first reply's payload.
pub async fn query(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    timeout: Duration,
) -> Result<Option<Vec<u8>>, BusError> {
    let replies = session
        .get(key)
        .payload(payload)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .target(zenoh::query::QueryTarget::BestMatching)
        .timeout(timeout)
        .await
        .map_err(|e| BusError::Zenoh(e.to_string()))?;
    // the first reply decides (one queryable answers each key)
    let Ok(reply) = replies.recv_async().await else {
        return Ok(None);
    };
    match reply.result() {
        Ok(sample) => Ok(Some(sample.payload().to_bytes().into_owned())),
        Err(e) => Err(BusError::Zenoh(format!(
            "error reply: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        ))),
    }
}

/// The chunks of a liveliness key after its prefix (`ddabs/live/sim/<model>/<id>/<v>` ->
/// `[<model>, <id>, <v>]`).
pub fn key_chunks<'a>(key: &'a str, prefix: &str) -> Vec<&'a str> {
    key.strip_prefix(prefix)
        .map(|r| r.trim_start_matches('/').split('/').collect())
        .unwrap_or_default()
}
