//! `ddabs-bus`: the Zenoh plumbing every ddabs role shares — sessions with explicit endpoints
//! and multicast scouting off, the options of `--listen`, `--connect` and `--zenoh-config`, node
//! ids and the reliable, blocking query. It knows no message of the protocol (those are
//! `ddabs_common::protocol`), only how bytes travel.

#![warn(missing_docs)]

use std::path::PathBuf;
use std::time::Duration;

pub mod log;
pub use log::LogLimit;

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
    /// What the node waited for did not come within `--connect-timeout`.
    #[error("{0}")]
    Timeout(String),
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
    /// Give up (with [`BusError::Timeout`]) when the endpoint, or what the node waits for on the
    /// bus (a coordinator, a worker, a simulator), is not there within this time; `None` waits
    /// and says so every few seconds.
    pub connect_timeout: Option<Duration>,
    /// Allow plain `tcp/` endpoints off loopback (`--insecure-tcp`): anyone on that network can
    /// read every message, lease tokens included, and forge accepted results.
    pub insecure_tcp: bool,
}

impl BusOptions {
    /// The name a router's authentication knows this node by, from its `--zenoh-config`: the
    /// common name of its TLS certificate (`transport/link/tls/connect_certificate`) or its
    /// user name (`transport/auth/usrpwd/user`); `None` without either. A worker asks for work
    /// under it by default (docs/security.md).
    pub fn authenticated_name(&self) -> Result<Option<String>, BusError> {
        let Some(p) = &self.config_file else {
            return Ok(None);
        };
        let text = std::fs::read_to_string(p)
            .map_err(|e| BusError::Config(format!("reading {}: {e}", p.display())))?;
        let file =
            check_file(&text).map_err(|e| BusError::Config(format!("{}: {e}", p.display())))?;
        if let Some((_, cert)) = file
            .files
            .iter()
            .find(|(k, _)| k == "transport/link/tls/connect_certificate")
        {
            return common_name(std::path::Path::new(cert)).map(Some);
        }
        Ok(file.user)
    }

    /// The plain-TCP endpoints off loopback among the flags' and the configuration file's
    /// (what `--insecure-tcp` allows; empty when the node reaches nothing else in plaintext).
    pub fn plaintext_off_loopback(&self) -> Vec<String> {
        let mut eps: Vec<String> = self.listen.iter().chain(&self.connect).cloned().collect();
        if let Some(p) = &self.config_file {
            if let Some(f) = std::fs::read_to_string(p)
                .ok()
                .and_then(|t| check_file(&t).ok())
            {
                eps.extend(f.endpoints);
            }
        }
        eps.retain(|e| plaintext_off_loopback(e));
        eps.sort();
        eps.dedup();
        eps
    }

    /// Where this node connects (or listens), for messages.
    pub fn where_(&self) -> String {
        match (self.connect.is_empty(), self.listen.is_empty()) {
            (false, _) => self.connect.join(", "),
            (true, false) => format!("listening on {}", self.listen.join(", ")),
            (true, true) => "the endpoints of the Zenoh configuration".to_string(),
        }
    }
}

/// Says every few seconds that a node still waits for something, and gives up after a timeout.
#[derive(Debug)]
pub struct Waiting {
    since: std::time::Instant,
    next: Duration,
    timeout: Option<Duration>,
}

impl Waiting {
    /// Starts waiting now (`timeout`: `--connect-timeout`).
    pub fn new(timeout: Option<Duration>) -> Waiting {
        Waiting {
            since: std::time::Instant::now(),
            next: Duration::from_secs(2),
            timeout,
        }
    }

    /// Seconds waited so far.
    pub fn seconds(&self) -> u64 {
        self.since.elapsed().as_secs()
    }

    /// Called while still waiting for `what` (e.g. "a coordinator on tcp/…"): logs
    /// "still waiting for WHAT after N s" after 2 s and then every 10 s, and returns the error to
    /// give up with once the timeout has passed.
    pub fn tick(&mut self, what: &str) -> Result<(), BusError> {
        let waited = self.since.elapsed();
        if let Some(t) = self.timeout {
            if waited >= t {
                return Err(BusError::Timeout(format!(
                    "gave up waiting for {what} after {} s (--connect-timeout {})",
                    waited.as_secs(),
                    t.as_secs()
                )));
            }
        }
        if waited >= self.next {
            tracing::warn!("still waiting for {what} after {} s", waited.as_secs());
            self.next = waited + Duration::from_secs(10);
        }
        Ok(())
    }
}

fn json_list(v: &[String]) -> String {
    let items: Vec<String> = v.iter().map(|e| format!("{e:?}")).collect();
    format!("[{}]", items.join(","))
}

/// Builds the Zenoh configuration of a role.
///
/// Without a file: client mode (router mode when the role listens), multicast scouting off, and
/// a client that waits for its router. With `--zenoh-config FILE` the file is the base and
/// ddabs's rules still hold ([`check_file`]): `peer` mode is refused (peers may talk to each
/// other past a router's access control), the mode is `router` for a role that listens and
/// `client` otherwise unless the file names one of those, multicast scouting stays off and a
/// client waits for its router unless the file says otherwise, and settings this build cannot
/// enforce are errors.
pub fn config(opts: &BusOptions) -> Result<zenoh::Config, BusError> {
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v)
            .map_err(|e| BusError::Config(format!("{k}: {}", clean(&e.to_string()))))
    };
    for (flag, list) in [("--connect", &opts.connect), ("--listen", &opts.listen)] {
        for e in list {
            check_endpoint(e).map_err(|why| BusError::Config(format!("{flag} {e}: {why}")))?;
        }
    }
    let plain = opts.plaintext_off_loopback();
    if !plain.is_empty() && !opts.insecure_tcp {
        return Err(BusError::Config(format!(
            "{} {} plain TCP off this machine: anyone on that network could read every message, lease tokens \
             included, and forge results the run accepts (docs/security.md). Use tls/ or quic/ with mutual TLS \
             (--zenoh-config examples/zenoh/*-mtls.json5), or pass --insecure-tcp to accept that risk (the run's \
             outputs then say so)",
            plain.join(", "),
            if plain.len() == 1 { "is" } else { "are" }
        )));
    }
    if opts.connect.is_empty() && opts.listen.is_empty() && opts.config_file.is_none() {
        return Err(BusError::Config(
            "no endpoint: give --connect tcp/HOST:PORT, the router or listening coordinator to join (`ddabs router \
             --listen tcp/0.0.0.0:7447` starts a router), or --zenoh-config FILE with connect/endpoints"
                .into(),
        ));
    }
    let ours = if opts.listen.is_empty() {
        "client"
    } else {
        "router"
    };
    let mut c = match &opts.config_file {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| BusError::Config(format!("reading {}: {e}", p.display())))?;
            let file: FileSettings =
                check_file(&text).map_err(|e| BusError::Config(format!("{}: {e}", p.display())))?;
            // Zenoh takes relative paths from the working folder
            for (key, f) in &file.files {
                if !std::path::Path::new(f).is_file() {
                    let here = std::env::current_dir()
                        .map(|d| d.display().to_string())
                        .unwrap_or_default();
                    return Err(BusError::Config(format!(
                        "{}: {key} names {f:?}, which is not a file (relative paths are taken from the working \
                         folder, {here}); give the file, or run from the folder that holds it",
                        p.display()
                    )));
                }
            }
            let mut c = zenoh::Config::from_file(p).map_err(|e| {
                BusError::Config(format!("{}: {}", p.display(), clean(&e.to_string())))
            })?;
            if file.mode.is_none() {
                set(&mut c, "mode", &format!("{ours:?}"))?;
            }
            if !file.multicast {
                set(&mut c, "scouting/multicast/enabled", "false")?;
            }
            let client = file.mode.as_deref().unwrap_or(ours) == "client";
            if client && !file.connect_timeout {
                set(&mut c, "connect/timeout_ms", "-1")?;
                set(&mut c, "connect/exit_on_failure", "false")?;
            }
            c
        }
        None => {
            let mut c = zenoh::Config::default();
            set(&mut c, "mode", &format!("{ours:?}"))?;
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
        set(&mut c, "connect/endpoints", &json_list(&opts.connect))?;
    }
    if opts.config_file.is_some() && !opts.listen.is_empty() {
        set(&mut c, "listen/endpoints", &json_list(&opts.listen))?;
    }
    Ok(c)
}

/// Whether `e` is a `tcp/` endpoint whose host is not a loopback address (`127.0.0.0/8`,
/// `::1`, `localhost`): plaintext that other machines can read.
pub fn plaintext_off_loopback(e: &str) -> bool {
    let Some(rest) = e.strip_prefix("tcp/") else {
        return false;
    };
    let addr = rest.split(['?', '#']).next().unwrap_or("");
    let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.eq_ignore_ascii_case("localhost") {
        return false;
    }
    match host.parse::<std::net::IpAddr>() {
        Ok(ip) => !ip.is_loopback(),
        Err(_) => true,
    }
}

/// An endpoint as ddabs takes it: `tcp/`, `tls/` or `quic/`, then `HOST:PORT` (Zenoh's own
/// `?metadata` and `#config` suffixes allowed), so that a typo gets a plain answer instead of
/// Zenoh's nested parse error.
pub fn check_endpoint(e: &str) -> Result<(), String> {
    const FORM: &str =
        "an endpoint is PROTOCOL/HOST:PORT with PROTOCOL tcp, tls or quic, e.g. tcp/127.0.0.1:7447";
    let Some((proto, rest)) = e.split_once('/') else {
        return Err(FORM.to_string());
    };
    if !["tcp", "tls", "quic"].contains(&proto) {
        return Err(format!("{FORM} (this build has no transport {proto:?})"));
    }
    let addr = rest.split(['?', '#']).next().unwrap_or("");
    let port = addr.rsplit_once(':');
    match port {
        Some((host, p)) if !host.is_empty() && p.parse::<u16>().is_ok() => Ok(()),
        _ => Err(FORM.to_string()),
    }
}

/// A Zenoh error message without the source locations it carries (` at /…/file.rs:123.`, paths
/// of the build machine's cargo registry that say nothing to a user).
pub fn clean(message: &str) -> String {
    let mut s = message.to_string();
    while let Some(i) = s.find(" at /") {
        let rest = &s[i + 4..];
        let Some(rs) = rest.find(".rs:") else { break };
        let digits = rest[rs + 4..]
            .find(|c: char| !c.is_ascii_digit())
            .unwrap_or(rest.len() - rs - 4);
        let mut end = i + 4 + rs + 4 + digits;
        if s[end..].starts_with('.') {
            end += 1;
        }
        s.replace_range(i..end, "");
    }
    s.trim().to_string()
}

/// What ddabs needs to know of a `--zenoh-config` file.
#[derive(Debug, Default, PartialEq)]
pub struct FileSettings {
    /// `mode`, when the file names it (`client` or `router`).
    pub mode: Option<String>,
    /// Whether the file sets `scouting/multicast/enabled` itself.
    pub multicast: bool,
    /// Whether the file sets `connect/timeout_ms` itself.
    pub connect_timeout: bool,
    /// The files the configuration names (TLS certificates and keys, the user/password
    /// dictionary), as `(key, path)`.
    pub files: Vec<(String, String)>,
    /// Whether the file sets up TLS, or user/password authentication.
    pub tls: bool,
    /// Whether the file sets up user/password authentication.
    pub usrpwd: bool,
    /// The endpoints it listens on and connects to.
    pub endpoints: Vec<String>,
    /// `transport/auth/usrpwd/user`, when set.
    pub user: Option<String>,
}

/// The subject common name of the first certificate in the PEM file `path`.
fn common_name(path: &std::path::Path) -> Result<String, BusError> {
    let bad = |why: String| BusError::Config(format!("{}: {why}", path.display()));
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    let (_, pem) = x509_parser::pem::parse_x509_pem(&bytes)
        .map_err(|e| bad(format!("not a PEM certificate: {e}")))?;
    let cert = pem
        .parse_x509()
        .map_err(|e| bad(format!("not an X.509 certificate: {e}")))?;
    let cn = cert
        .subject()
        .iter_common_name()
        .next()
        .and_then(|c| c.as_str().ok())
        .ok_or_else(|| bad("the certificate's subject has no common name".into()))?;
    Ok(cn.to_string())
}

/// Checks a Zenoh JSON5 configuration against ddabs's rules: no `peer` mode, no authentication
/// or transport this build does not include (public-key authentication; endpoints other than
/// tcp/, tls/ and quic/), no access-control
/// subject keyed on Zenoh ids (they are not authenticated: any node may claim one).
pub fn check_file(text: &str) -> Result<FileSettings, String> {
    let v: serde_json::Value =
        json5::from_str(text).map_err(|e| format!("not a JSON5 configuration: {e}"))?;
    let at = |path: &[&str]| {
        let mut x = &v;
        for k in path {
            x = x.get(k)?;
        }
        (!x.is_null()).then_some(x)
    };
    let mode = match at(&["mode"]) {
        None => None,
        Some(serde_json::Value::String(m)) if m == "client" || m == "router" => Some(m.clone()),
        Some(serde_json::Value::String(m)) if m == "peer" => {
            return Err("mode \"peer\" is refused: peers may talk to each other past a router's access control; ddabs nodes run as clients of a router (or as the router)".into())
        }
        Some(m) => return Err(format!("mode {m} is not \"client\" or \"router\"")),
    };
    if let Some(pk) = at(&["transport", "auth", "pubkey"]) {
        if pk
            .as_object()
            .is_some_and(|o| o.values().any(|x| !x.is_null()))
        {
            return Err("transport/auth/pubkey asks for public-key authentication, which this build of ddabs does not include (it would be ignored, not enforced); use mutual TLS or user/password".into());
        }
    }
    let mut endpoints = Vec::new();
    for list in [&["listen", "endpoints"][..], &["connect", "endpoints"][..]] {
        let eps: Vec<String> = match at(list) {
            Some(serde_json::Value::Array(a)) => a
                .iter()
                .filter_map(|e| e.as_str().map(String::from))
                .collect(),
            // per-mode endpoint maps: { router: [...], client: [...] }
            Some(serde_json::Value::Object(o)) => o
                .values()
                .filter_map(|a| a.as_array())
                .flatten()
                .filter_map(|e| e.as_str().map(String::from))
                .collect(),
            _ => Vec::new(),
        };
        if let Some(e) = eps
            .iter()
            .find(|e| !["tcp/", "tls/", "quic/"].iter().any(|p| e.starts_with(p)))
        {
            return Err(format!(
                "{}: endpoint {e:?} uses a transport this build does not include (tcp/, tls/ and quic/ only)",
                list.join("/")
            ));
        }
        endpoints.extend(eps);
    }
    if let Some(acl) = at(&["access_control"]) {
        let enabled = acl
            .get("enabled")
            .and_then(|e| e.as_bool())
            .unwrap_or(false);
        let subjects = acl.get("subjects").and_then(|s| s.as_array());
        if enabled {
            for s in subjects.into_iter().flatten() {
                if s.get("zids").is_some_and(|z| !z.is_null()) {
                    return Err(format!(
                        "access_control subject {} is keyed on Zenoh ids, which are not authenticated (any node may claim one); key subjects on cert_common_names (mutual TLS) or usernames (user/password)",
                        s.get("id").map(|i| i.to_string()).unwrap_or_default()
                    ));
                }
            }
        }
    }
    let mut files = Vec::new();
    if let Some(serde_json::Value::Object(tls)) = at(&["transport", "link", "tls"]) {
        for (k, v) in tls {
            if let (true, Some(p)) = (
                k.ends_with("_certificate") || k.ends_with("_private_key"),
                v.as_str(),
            ) {
                files.push((format!("transport/link/tls/{k}"), p.to_string()));
            }
        }
    }
    if let Some(p) =
        at(&["transport", "auth", "usrpwd", "dictionary_file"]).and_then(|v| v.as_str())
    {
        files.push((
            "transport/auth/usrpwd/dictionary_file".into(),
            p.to_string(),
        ));
    }
    Ok(FileSettings {
        mode,
        multicast: at(&["scouting", "multicast", "enabled"]).is_some(),
        connect_timeout: at(&["connect", "timeout_ms"]).is_some(),
        tls: files.iter().any(|(k, _)| k.contains("/tls/")),
        usrpwd: at(&["transport", "auth", "usrpwd"]).is_some(),
        files,
        endpoints,
        user: at(&["transport", "auth", "usrpwd", "user"])
            .and_then(|v| v.as_str())
            .map(String::from),
    })
}

/// Opens a session for a role. A client waits for its router as long as it takes (unless its
/// configuration says otherwise) and says so: after 2 s, then every 10 s, naming the endpoints.
pub async fn open(opts: &BusOptions) -> Result<zenoh::Session, BusError> {
    let c = config(opts)?;
    // zenoh's open blocks its thread while it retries: on a task of its own, so that this one
    // can speak meanwhile
    let mut open = tokio::spawn(async move { zenoh::open(c).await });
    let started = std::time::Instant::now();
    let mut next = Duration::from_secs(2);
    let to = if opts.connect.is_empty() {
        "the endpoints of the Zenoh configuration".to_string()
    } else {
        opts.connect.join(", ")
    };
    let hint = waiting_hint(opts);
    loop {
        let wake = match opts.connect_timeout {
            Some(t) => next.min(t),
            None => next,
        };
        tokio::select! {
            s = &mut open => {
                return match s {
                    Ok(s) => s.map_err(|e| BusError::Open(clean(&e.to_string()))),
                    Err(e) => Err(BusError::Open(format!("the opening task failed: {e}"))),
                }
            }
            _ = tokio::time::sleep_until(tokio::time::Instant::from_std(started + wake)) => {
                let waited = started.elapsed();
                if let Some(t) = opts.connect_timeout.filter(|t| waited >= *t) {
                    open.abort();
                    return Err(BusError::Timeout(format!(
                        "could not connect to {to} within {} s (--connect-timeout): {hint}",
                        t.as_secs()
                    )));
                }
                if waited >= next {
                    tracing::warn!(
                        "still connecting to {to} after {} s: {hint}",
                        waited.as_secs()
                    );
                    next += Duration::from_secs(10);
                }
            }
        }
    }
}

/// What may keep a node from connecting, in words: the listener, and what its configuration's
/// authentication needs.
fn waiting_hint(opts: &BusOptions) -> String {
    let file = opts
        .config_file
        .as_ref()
        .and_then(|p| std::fs::read_to_string(p).ok())
        .and_then(|t| check_file(&t).ok())
        .unwrap_or_default();
    let mut s =
        "is a router or coordinator listening there (`ddabs router --listen ...`)?".to_string();
    if file.tls {
        s.push_str(
            " With TLS the router refuses a node whose certificate its root CA did not sign (or whose common \
             name its access control does not enrol), and this node refuses a router whose certificate its \
             root_ca_certificate did not sign or that does not name the host connected to; the router's log says which.",
        );
    }
    if file.usrpwd {
        s.push_str(
            " With user/password the router refuses a user or password its dictionary file does not hold: check \
             transport/auth/usrpwd user and password.",
        );
    }
    if !file.tls && !file.usrpwd {
        s.push_str(" (Does it let this node in?)");
    }
    s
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
    Ok(query_bytes(session, key, payload, timeout)
        .await?
        .map(|b| b.to_bytes().into_owned()))
}

/// [`query`], giving the reply's payload as Zenoh holds it: a large reply is read in place
/// (`ZBytes::to_bytes` borrows it when it is contiguous) instead of copied first.
pub async fn query_bytes(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    timeout: Duration,
) -> Result<Option<zenoh::bytes::ZBytes>, BusError> {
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
    match reply.into_result() {
        Ok(sample) => Ok(Some(sample.payload().clone())),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_checked_with_a_plain_answer() {
        for ok in [
            "tcp/127.0.0.1:7447",
            "tls/router.example:7447",
            "quic/[::1]:7447",
            "tcp/0.0.0.0:7447#iface=lo",
        ] {
            assert_eq!(check_endpoint(ok), Ok(()), "{ok}");
        }
        for bad in [
            "127.0.0.1:7447",
            "udp/127.0.0.1:7447",
            "tcp/127.0.0.1",
            "tcp/:7447",
            "tcp/host:port",
        ] {
            let e = check_endpoint(bad).unwrap_err();
            assert!(e.contains("PROTOCOL/HOST:PORT"), "{bad}: {e}");
        }
        let opts = BusOptions {
            connect: vec!["127.0.0.1:7447".into()],
            ..Default::default()
        };
        let e = config(&opts).unwrap_err().to_string();
        assert!(
            e.contains("--connect 127.0.0.1:7447") && !e.contains("Json5"),
            "{e}"
        );
        // no endpoint at all: what to give, not Zenoh's scouting message
        let e = config(&BusOptions::default()).unwrap_err().to_string();
        assert!(e.contains("give --connect tcp/HOST:PORT"), "{e}");
    }

    #[test]
    fn zenoh_messages_lose_their_source_locations() {
        let raw = "No peer specified and multicast scouting deactivated! at /root/.cargo/registry/src/index.crates.io-1949cf8c6b5b557f/zenoh-1.10.2/src/net/runtime/orchestrator.rs:241.";
        assert_eq!(
            clean(raw),
            "No peer specified and multicast scouting deactivated!"
        );
        let nested = "Json5Err(Message { msg: \"bad at /x/y/endpoint.rs:615.\", location: None }) at /a/b/config.rs:86.";
        assert_eq!(
            clean(nested),
            "Json5Err(Message { msg: \"bad\", location: None })"
        );
        assert_eq!(clean("nothing to cut at all"), "nothing to cut at all");
    }

    #[test]
    fn configuration_files_that_ddabs_cannot_enforce_are_refused() {
        assert_eq!(check_file("{}").unwrap(), FileSettings::default());
        let e = check_file(r#"{ mode: "peer" }"#).unwrap_err();
        assert!(e.contains("peer"), "{e}");
        let e = check_file(r#"{ transport: { auth: { pubkey: { public_key_file: "k.pem" } } } }"#)
            .unwrap_err();
        assert!(e.contains("public-key"), "{e}");
        let e = check_file(r#"{ connect: { endpoints: ["udp/127.0.0.1:7447"] } }"#).unwrap_err();
        assert!(e.contains("udp"), "{e}");
        assert!(check_file(r#"{ listen: { endpoints: ["quic/127.0.0.1:7447"] } }"#).is_ok());
        let e = check_file(
            r#"{ access_control: { enabled: true, subjects: [{ id: "s", zids: ["38a4829bce9166ee"] }] } }"#,
        )
        .unwrap_err();
        assert!(e.contains("not authenticated"), "{e}");
        let ok = check_file(
            r#"{ mode: "client", connect: { timeout_ms: 100, endpoints: ["tls/localhost:1"] },
                 transport: { auth: { usrpwd: { user: "w", password: "p" } } } }"#,
        )
        .unwrap();
        assert_eq!(ok.mode.as_deref(), Some("client"));
        assert!(ok.connect_timeout && !ok.multicast);
        assert!(check_file("{ mode: ").is_err());
    }

    #[test]
    fn every_shipped_configuration_is_accepted_by_ddabs_and_by_zenoh() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/zenoh");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "json5") {
                let text = std::fs::read_to_string(&p).unwrap();
                let f = check_file(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                let router = p
                    .file_name()
                    .unwrap()
                    .to_str()
                    .unwrap()
                    .starts_with("router");
                assert_eq!(
                    f.mode.as_deref(),
                    Some(if router { "router" } else { "client" })
                );
                zenoh::Config::from_file(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                n += 1;
            }
        }
        assert!(n >= 7, "{n} configurations");
    }

    #[test]
    fn a_file_keeps_ddabs_defaults_unless_it_says_otherwise() {
        let dir = std::env::temp_dir().join(format!("ddabs-bus-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("c.json5");
        std::fs::write(&f, "{ }").unwrap();
        let opts = BusOptions {
            listen: Vec::new(),
            connect: vec!["tcp/127.0.0.1:1".into()],
            config_file: Some(f.clone()),
            ..Default::default()
        };
        let c = config(&opts).unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        std::fs::write(&f, r#"{ mode: "peer" }"#).unwrap();
        assert!(config(&opts).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
