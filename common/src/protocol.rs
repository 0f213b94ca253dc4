//! The wire protocol: key expressions, messages and their encoding (docs/protocol.md).
//!
//! Every payload is `[u32 little-endian protocol version][bincode 2 body]`, the body encoded with
//! little-endian fixed-width integers (`bincode::config::standard().with_little_endian()
//! .with_fixed_int_encoding()`), at most [`MAX_MESSAGE`] bytes. The version is checked before
//! the body is decoded, so a mismatch is reported as such, naming both versions and the side to
//! upgrade. Every decoded message is then validated ([`Validate`]); nothing from the bus is
//! trusted before that.

use crate::growth::{GrowthBound, PairStatus};
pub use crate::task::KeyedBlock;
use crate::task::{PairResult, SamplingParams};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The protocol version carried by every message.
pub const PROTOCOL_VERSION: u32 = 4;

/// Parameter revisions: which `RunParams` a task needs (docs/protocol.md, "Revisions").
///
/// Level `l` of a refinement owns the revisions `LEVEL_STRIDE·l ..< LEVEL_STRIDE·(l + 1)`. On
/// level 0: [`ESTIMATION`], [`SAMPLING`], and [`after_raise`]`(u)` once the data raised an
/// estimated Lipschitz constant of input `u`; finer levels use their first revision only. A
/// recording's samples belong to the level of their revision ([`level_of`]).
pub mod revision {
    /// What the Lipschitz (or M) estimation needs.
    pub const ESTIMATION: u32 = 0;
    /// The full sampling plan of the starting grid.
    pub const SAMPLING: u32 = 1;
    /// Revisions per refinement level.
    pub const LEVEL_STRIDE: u32 = 1000;
    /// The most inputs a run may have: [`after_raise`] must stay below [`LEVEL_STRIDE`].
    pub const MAX_INPUTS: usize = (LEVEL_STRIDE - 2) as usize;

    /// The revision that re-solves input `input`'s pairs after its estimated L was raised.
    pub fn after_raise(input: u32) -> u32 {
        debug_assert!(
            (input as usize) < MAX_INPUTS,
            "checked by the configuration"
        );
        SAMPLING + 1 + input
    }

    /// The first revision of refinement level `level`.
    pub fn level(level: u32) -> u32 {
        LEVEL_STRIDE * level
    }

    /// The refinement level a revision belongs to.
    pub fn level_of(revision: u32) -> u32 {
        revision / LEVEL_STRIDE
    }
}

/// Largest payload accepted (bytes).
pub const MAX_MESSAGE: usize = 64 << 20;

/// The most points one `Keyed` request may ask for, `extra` points included (and its reply must
/// also fit in [`MAX_MESSAGE`], which binds first for n ≥ 1: see [`successors_bytes`]).
pub const MAX_POINTS: u64 = 1 << 24;

/// The size of a `SimReply::Successors` payload of `points` successors of dimension `n`: the
/// version (4), the variant (4), the length (8) and 8 bytes per value.
pub fn successors_bytes(points: u64, n: u64) -> u64 {
    points
        .saturating_mul(n)
        .saturating_mul(8)
        .saturating_add(16)
}

/// Protocol errors.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ProtocolError {
    /// The peer speaks another protocol version.
    #[error(
        "protocol version mismatch: the {peer} speaks version {theirs}, this {us} speaks version {ours}; upgrade the {}",
        if theirs < ours { peer } else { us }
    )]
    Version {
        /// Our version.
        ours: u32,
        /// Theirs.
        theirs: u32,
        /// Our role.
        us: &'static str,
        /// The sender's role.
        peer: &'static str,
    },
    /// Too short, too long or undecodable.
    #[error("malformed message from the {peer}: {reason}")]
    Malformed {
        /// The sender's role.
        peer: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Decoded, but inconsistent (wrong lengths, dimensions, non-finite numbers where not allowed).
    #[error("invalid message from the {peer}: {reason}")]
    Invalid {
        /// The sender's role.
        peer: &'static str,
        /// What is wrong.
        reason: String,
    },
}

fn cfg() -> impl bincode::config::Config {
    bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
        .with_limit::<MAX_MESSAGE>()
}

/// Encodes a message with the version prefix.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut out = PROTOCOL_VERSION.to_le_bytes().to_vec();
    out.extend(bincode::serde::encode_to_vec(msg, cfg()).expect("protocol messages always encode"));
    out
}

/// Appends a message with the version prefix to `out` (the bytes of [`encode`], without a
/// buffer of its own).
pub fn encode_into<T: Serialize>(msg: &T, out: &mut Vec<u8>) {
    out.extend(PROTOCOL_VERSION.to_le_bytes());
    bincode::serde::encode_into_std_write(msg, out, cfg())
        .expect("protocol messages always encode");
}

/// Encodes a message with another version prefix (tests of version handling).
pub fn encode_with_version<T: Serialize>(msg: &T, version: u32) -> Vec<u8> {
    let mut out = version.to_le_bytes().to_vec();
    out.extend(bincode::serde::encode_to_vec(msg, cfg()).expect("protocol messages always encode"));
    out
}

/// Decodes and validates a message; `us` and `peer` name the roles for error messages.
pub fn decode<T: DeserializeOwned + Validate>(
    bytes: &[u8],
    us: &'static str,
    peer: &'static str,
) -> Result<T, ProtocolError> {
    if bytes.len() < 4 {
        return Err(ProtocolError::Malformed {
            peer,
            reason: format!("{} bytes, shorter than the version prefix", bytes.len()),
        });
    }
    if bytes.len() > MAX_MESSAGE {
        return Err(ProtocolError::Malformed {
            peer,
            reason: format!("{} bytes, above the limit of {MAX_MESSAGE}", bytes.len()),
        });
    }
    let theirs = u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
    if theirs != PROTOCOL_VERSION {
        return Err(ProtocolError::Version {
            ours: PROTOCOL_VERSION,
            theirs,
            us,
            peer,
        });
    }
    let (msg, used): (T, usize) =
        bincode::serde::decode_from_slice(&bytes[4..], cfg()).map_err(|e| {
            ProtocolError::Malformed {
                peer,
                reason: e.to_string(),
            }
        })?;
    if used != bytes.len() - 4 {
        return Err(ProtocolError::Malformed {
            peer,
            reason: format!("{} trailing bytes", bytes.len() - 4 - used),
        });
    }
    msg.validate()
        .map_err(|reason| ProtocolError::Invalid { peer, reason })?;
    Ok(msg)
}

/// Structural validation of a decoded message.
pub trait Validate {
    /// `Err(reason)` when the message is inconsistent.
    fn validate(&self) -> Result<(), String>;
}

fn finite(name: &str, v: &[f64]) -> Result<(), String> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(format!("{name}[{i}] is not finite")),
        None => Ok(()),
    }
}

/// Key expressions. `run` is the run id; every key of a run carries it.
pub mod keys {
    /// Root of every key.
    pub const ROOT: &str = "ddabs";
    /// Coordinator's work queryable, as a worker of `identity` queries it (`identity` may be
    /// `*`: the coordinator's declaration). The identity chunk is what a router's access control
    /// binds to a certificate or user name (docs/security.md): shares and limits are counted per
    /// identity.
    pub fn work(run: &str, identity: &str) -> String {
        format!("{ROOT}/{run}/work/{identity}")
    }
    /// Coordinator's result queryable, as a worker of `identity` queries it (`*`: declared).
    pub fn result(run: &str, identity: &str) -> String {
        format!("{ROOT}/{run}/result/{identity}")
    }
    /// Coordinator's run-parameters queryable.
    pub fn params(run: &str) -> String {
        format!("{ROOT}/{run}/params")
    }
    /// A simulator's queryable for a run (`run` may be `*`).
    pub fn sim(run: &str, model: &str, sim: &str) -> String {
        format!("{ROOT}/{run}/sim/{model}/{sim}")
    }
    /// Liveliness token of a coordinator.
    pub fn live_coordinator(run: &str) -> String {
        format!("{ROOT}/live/coordinator/{run}")
    }
    /// Liveliness token of a worker: `ddabs/live/worker/<id>/<version>/<threads>`.
    pub fn live_worker(id: &str, threads: usize) -> String {
        format!(
            "{ROOT}/live/worker/{id}/{}/{threads}",
            super::PROTOCOL_VERSION
        )
    }
    /// Liveliness token of a simulator: `ddabs/live/sim/<model>/<id>/<version>/<threads>`.
    pub fn live_sim(model: &str, id: &str, threads: usize) -> String {
        format!(
            "{ROOT}/live/sim/{model}/{id}/{}/{threads}",
            super::PROTOCOL_VERSION
        )
    }
    /// A worker's queryable for its recording files of a run (`run` may be `*`).
    pub fn files(run: &str, worker: &str) -> String {
        format!("{ROOT}/{run}/files/{worker}")
    }
    /// Checks that an id or model name is a single safe key chunk.
    pub fn valid_chunk(s: &str) -> bool {
        !s.is_empty()
            && s.len() <= 128
            && s.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || b == b'.')
    }
}

/// Worker -> coordinator (`ddabs/<run>/work`): asking for a task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorkRequest {
    /// The worker's id (its liveliness token names it).
    pub worker: String,
    /// Tasks the worker has in flight.
    pub in_flight: u32,
}

impl Validate for WorkRequest {
    fn validate(&self) -> Result<(), String> {
        if !keys::valid_chunk(&self.worker) {
            return Err(format!("bad worker id {:?}", self.worker));
        }
        Ok(())
    }
}

/// What a task asks for.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum TaskKind {
    /// Growth bounds of these (cell, input) pairs.
    Bounds {
        /// The pairs.
        pairs: Vec<(u32, u32)>,
    },
    /// Batch maxima `from..to` of Algorithm 2 for one input.
    Lipschitz {
        /// Input index.
        input: u32,
        /// First batch.
        from: u32,
        /// One past the last batch.
        to: u32,
    },
}

/// A task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Task {
    /// Task id, unique within the run.
    pub id: u64,
    /// Revision of the run parameters the task needs.
    pub revision: u32,
    /// Lease: after this many milliseconds without a result the task is issued again.
    pub lease_ms: u64,
    /// The lease token: 128 random bits, fresh for every lease. A result is accepted only with
    /// the token of a live lease, from the worker it was leased to.
    pub lease: [u8; 16],
    /// Simulators not to use when another one of the model is alive (an audit replica names
    /// those of the first execution).
    pub avoid_sims: Vec<String>,
    /// Simulators never to use (an audit set them aside).
    pub banned_sims: Vec<String>,
    /// What to do.
    pub kind: TaskKind,
}

/// Coordinator -> worker: the reply to a [`WorkRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum WorkReply {
    /// Do this.
    Task(Task),
    /// Nothing to hand out now; ask again after this many milliseconds.
    Wait(u32),
    /// The run is over.
    Done,
}

impl Validate for WorkReply {
    fn validate(&self) -> Result<(), String> {
        if let WorkReply::Task(t) = self {
            if t.avoid_sims.len() > 16
                || t.banned_sims.len() > 1024
                || t.avoid_sims
                    .iter()
                    .chain(&t.banned_sims)
                    .any(|s| s.len() > 160)
            {
                return Err("an implausible list of simulators to avoid".into());
            }
            match &t.kind {
                TaskKind::Bounds { pairs } if pairs.is_empty() || pairs.len() > 1 << 20 => {
                    return Err(format!("a task with {} pairs", pairs.len()))
                }
                TaskKind::Lipschitz { from, to, .. } if from >= to => {
                    return Err("an empty Lipschitz task".into())
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// Worker -> coordinator (`ddabs/<run>/params`): which revision of the run parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamsRequest {
    /// The revision a task named.
    pub revision: u32,
}

impl Validate for ParamsRequest {
    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
}

/// Algorithm 2's job description for one run (the parts shared by all inputs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LipschitzSpec {
    /// Lower corner of X × W.
    pub lo: Vec<f64>,
    /// Upper corner of X × W.
    pub hi: Vec<f64>,
    /// Batches m.
    pub batches: u32,
    /// Pairs per batch.
    pub pairs_per_batch: u32,
    /// δ.
    pub delta: f64,
    /// Single-coordinate slopes (the covering guarantee's M) instead of Algorithm 2's pairs.
    pub coordinate: bool,
}

/// Coordinator -> worker (`ddabs/<run>/params`): what every task of a run needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunParams {
    /// Run id.
    pub run: String,
    /// Revision (raised when L, and with it γ, changes).
    pub revision: u32,
    /// The simulator model the run needs.
    pub model: String,
    /// Sampling parameters (γ and L may be placeholders before the Lipschitz phase ends).
    pub sampling: SamplingParams,
    /// Algorithm 2's domain and sizes.
    pub lipschitz: LipschitzSpec,
    /// Where and what workers record (`None`: no recording).
    pub record: Option<RecordSpec>,
    /// The sampling time τ every simulator must serve.
    pub tau: f64,
    /// `[system] options` in canonical form ([`canonical_options`]); every simulator must serve
    /// exactly these.
    pub options: String,
}

/// Longest canonical options text accepted (bytes).
pub const MAX_OPTIONS: usize = 1 << 16;

/// The canonical form of a model's options: a TOML inline table with every key sorted at every
/// level, `{ a = 1, b = "x" }`, `{}` when empty (docs/protocol.md, "Simulator setup"). Two
/// configurations ask for the same simulator exactly when their canonical forms are equal.
pub fn canonical_options(options: &toml::Table) -> String {
    fn value(v: &toml::Value, out: &mut String) {
        match v {
            toml::Value::Table(t) => table(t, out),
            toml::Value::Array(a) => {
                out.push('[');
                for (i, x) in a.iter().enumerate() {
                    if i > 0 {
                        out.push_str(", ");
                    }
                    value(x, out);
                }
                out.push(']');
            }
            scalar => out.push_str(&scalar.to_string()),
        }
    }
    fn table(t: &toml::Table, out: &mut String) {
        if t.is_empty() {
            out.push_str("{}");
            return;
        }
        let mut keys: Vec<&String> = t.keys().collect();
        keys.sort();
        out.push_str("{ ");
        for (i, k) in keys.into_iter().enumerate() {
            if i > 0 {
                out.push_str(", ");
            }
            let bare = !k.is_empty()
                && k.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
            if bare {
                out.push_str(k);
            } else {
                out.push_str(&toml::Value::String(k.clone()).to_string());
            }
            out.push_str(" = ");
            value(&t[k.as_str()], out);
        }
        out.push_str(" }");
    }
    let mut out = String::new();
    table(options, &mut out);
    out
}

/// Parses the canonical options text of a request back into a table.
pub fn parse_options(text: &str) -> Result<toml::Table, String> {
    if text.len() > MAX_OPTIONS {
        return Err(format!("{} bytes of options", text.len()));
    }
    let mut doc: toml::Table = toml::from_str(&format!("options = {text}"))
        .map_err(|e| format!("options {text:?} are not a TOML inline table: {e}"))?;
    match doc.remove("options") {
        Some(toml::Value::Table(t)) if doc.is_empty() => Ok(t),
        _ => Err(format!("options {text:?} are not a TOML inline table")),
    }
}

fn check_setup(tau: f64, options: &str) -> Result<(), String> {
    if !(tau.is_finite() && tau > 0.0) {
        return Err(format!("tau = {tau} is not a positive number"));
    }
    if options.len() > MAX_OPTIONS {
        return Err(format!("{} bytes of options", options.len()));
    }
    Ok(())
}

/// What workers record and where (docs/recording.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecordSpec {
    /// On the wire: the folder, under the worker's own recording folder, that the run's files go
    /// into (the run id; a plain name, never a path). In a coordinator's run options: its own
    /// recording folder.
    pub dir: String,
    /// Record the samples (true) or only the growth bounds (false).
    pub samples: bool,
    /// zstd chunks (true) or uncompressed chunks (false).
    pub zstd: bool,
}

impl Validate for RunParams {
    fn validate(&self) -> Result<(), String> {
        let s = &self.sampling;
        let n = s.grid.dim();
        if n == 0
            || n > 64
            || s.grid.n.len() != n
            || s.grid.eta.len() != n
            || s.grid.first.len() != n
        {
            return Err("inconsistent grid".into());
        }
        if s.inputs.is_empty() || s.growth.len() != s.inputs.len() {
            return Err("inputs and growth parameters disagree".into());
        }
        let m = s.inputs[0].len();
        if s.inputs.iter().any(|u| u.len() != m) {
            return Err("inputs of different dimensions".into());
        }
        for u in &s.inputs {
            finite("input", u)?;
        }
        finite("eta", &s.grid.eta)?;
        finite("first", &s.grid.first)?;
        finite("lb", &s.grid.lb)?;
        finite("ub", &s.grid.ub)?;
        if s.grid.lb.len() != n || s.grid.ub.len() != n || s.grid.nn.len() != n {
            return Err("inconsistent grid bounds".into());
        }
        if s.grid.n.contains(&0) || s.grid.eta.iter().any(|&e| e <= 0.0) {
            return Err("a grid dimension without cells".into());
        }
        if s.grid.n.iter().map(|&c| c as u128).product::<u128>() > u32::MAX as u128 {
            return Err("a grid with more cells than a 32-bit id can name".into());
        }
        finite("w_bar", &s.w_bar)?;
        if s.samples > 1 << 32 || (s.pairwise && !s.samples.is_multiple_of(2)) {
            return Err(format!("{} samples per pair", s.samples));
        }
        if s.pairwise && s.cover.is_some() {
            return Err("a pairwise cover bound is not defined".into());
        }
        let d = n + s.w_bar.len();
        if let Some(c) = &s.cover {
            if c.counts.len() != d || c.half_spacing.len() != d {
                return Err("cover grid of the wrong dimension".into());
            }
            if c.counts.contains(&0) || c.points() != s.samples {
                return Err("cover grid and samples per pair disagree".into());
            }
            finite("cover half-spacing", &c.half_spacing)?;
        }
        for g in &s.growth {
            if g.cell_radius.len() != n || g.weight_radius.len() != n || g.theta_max.len() != n {
                return Err("growth parameters of the wrong dimension".into());
            }
            finite("gamma", &[g.gamma, g.lipschitz])?;
            match (&g.cover, &s.cover) {
                (None, None) => {}
                (Some(t), Some(_)) => {
                    if t.shrink.len() != n || t.padding.len() != n || t.m.len() != n * d {
                        return Err("cover terms of the wrong dimension".into());
                    }
                    finite("cover terms", &t.shrink)?;
                    finite("cover terms", &t.padding)?;
                    finite("cover terms", &t.m)?;
                }
                _ => return Err("cover grid and cover terms disagree".into()),
            }
        }
        if self.lipschitz.lo.len() != d || self.lipschitz.hi.len() != d {
            return Err("Lipschitz domain of the wrong dimension".into());
        }
        if !keys::valid_chunk(&self.model) {
            return Err(format!("bad model name {:?}", self.model));
        }
        check_setup(self.tau, &self.options)?;
        if let Some(r) = &self.record {
            if !keys::valid_chunk(&r.dir) || r.dir == "." || r.dir == ".." {
                return Err(format!(
                    "the recording folder {:?} is not a plain folder name",
                    r.dir
                ));
            }
        }
        Ok(())
    }
}

/// What a worker sends back.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ResultBody {
    /// Growth bounds, in the task's pair order.
    Bounds(Vec<PairResult>),
    /// Batch maxima, in batch order.
    Lipschitz(Vec<f64>),
    /// The task could not be done; `fatal` stops the run.
    Failed {
        /// What went wrong (names cell, input and simulator where it can).
        message: String,
        /// Whether no retry can help.
        fatal: bool,
    },
}

/// Worker -> coordinator (`ddabs/<run>/result`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    /// Task id.
    pub task: u64,
    /// The token of the lease the task came with.
    pub lease: [u8; 16],
    /// Parameter revision used.
    pub revision: u32,
    /// Worker id.
    pub worker: String,
    /// Simulations the task ran.
    pub simulations: u64,
    /// The simulators whose successors the result comes from (`in-process:<worker>` for a
    /// simulator inside the worker, `recording` for recorded successors).
    pub sims: Vec<String>,
    /// The result.
    pub body: ResultBody,
}

impl TaskResult {
    /// Where the body starts in the message's encoding ([`encode`]: version prefix included):
    /// the body is the last field, so `encode(self)[self.body_offset()..]` is the body's own
    /// encoding, which the coordinator's journal copies instead of encoding it again.
    pub fn body_offset(&self) -> usize {
        // version, task, lease, revision, worker (length + bytes), simulations, sims (length,
        // then length + bytes each): bincode's fixed-width layout
        4 + 8
            + 16
            + 4
            + 8
            + self.worker.len()
            + 8
            + 8
            + self.sims.iter().map(|s| 8 + s.len()).sum::<usize>()
    }
}

impl Validate for TaskResult {
    fn validate(&self) -> Result<(), String> {
        if !keys::valid_chunk(&self.worker) {
            return Err(format!("bad worker id {:?}", self.worker));
        }
        if self.sims.len() > 16 || self.sims.iter().any(|s| s.len() > 160) {
            return Err("an implausible list of simulators".into());
        }
        if let ResultBody::Bounds(rs) = &self.body {
            for r in rs {
                validate_bound(&r.bound)?;
            }
        }
        Ok(())
    }
}

fn validate_bound(b: &GrowthBound) -> Result<(), String> {
    let n = b.center.len();
    if n == 0
        || b.radius.len() != n
        || b.theta2.len() != n
        || !(b.theta1.is_empty() || b.theta1.len() == n * n)
    {
        return Err("growth bound of inconsistent dimensions".into());
    }
    if b.status == PairStatus::Valid {
        finite("center", &b.center)?;
        finite("radius", &b.radius)?;
        if b.radius.iter().any(|r| *r < 0.0) {
            return Err("negative radius".into());
        }
    }
    Ok(())
}

/// The coordinator's answer to a [`TaskResult`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ResultAck {
    /// Stored.
    Accepted,
    /// Not needed (late, duplicate, or of an old revision).
    Ignored(String),
    /// Refused: the result does not fit its task.
    Rejected(String),
}

impl Validate for ResultAck {
    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
}

/// Worker -> simulator (`ddabs/<run>/sim/<model>/<sim>`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum SimRequest {
    /// The handshake: what the run needs (model, dimensions, τ, options). The simulator answers
    /// with what it will serve ([`SimReply::Info`]) or refuses ([`SimReply::Error`]).
    Info(SimInfo),
    /// Explicit points: `xs` (k × n), `us` (k × m), `ws` (k × n_w).
    Points {
        /// τ to simulate over.
        tau: f64,
        /// Model options, canonical form ([`canonical_options`]).
        options: String,
        /// States.
        xs: Vec<f64>,
        /// Inputs.
        us: Vec<f64>,
        /// Disturbances.
        ws: Vec<f64>,
    },
    /// Points the simulator regenerates from their keys.
    Keyed {
        /// τ to simulate over.
        tau: f64,
        /// Model options, canonical form ([`canonical_options`]).
        options: String,
        /// Run seed.
        seed: u64,
        /// State dimension (the first `n` coordinates of each point).
        n: u32,
        /// Blocks of samples.
        blocks: Vec<KeyedBlock>,
    },
}

impl Validate for SimRequest {
    fn validate(&self) -> Result<(), String> {
        match self {
            SimRequest::Info(i) => i.validate(),
            SimRequest::Points {
                tau,
                options,
                xs,
                us,
                ws,
            } => {
                check_setup(*tau, options)?;
                finite("xs", xs)?;
                finite("us", us)?;
                finite("ws", ws)
            }
            SimRequest::Keyed {
                tau,
                options,
                n,
                blocks,
                ..
            } => {
                check_setup(*tau, options)?;
                let mut total = 0u64;
                let dim = blocks.first().map_or(0, |b| b.lo.len());
                for b in blocks {
                    let d = b.lo.len();
                    if d < *n as usize || b.hi.len() != d || b.extra.len() % d.max(1) != 0 {
                        return Err("keyed block of inconsistent dimensions".into());
                    }
                    if d != dim {
                        return Err(format!(
                            "keyed blocks of different sample dimensions ({dim} and {d}) in one request"
                        ));
                    }
                    finite("lo", &b.lo)?;
                    finite("hi", &b.hi)?;
                    finite("u", &b.u)?;
                    finite("extra", &b.extra)?;
                    if let Some(k) = (0..d).find(|&k| b.lo[k] > b.hi[k]) {
                        return Err(format!(
                            "keyed block with lo[{k}] = {} above hi[{k}] = {}",
                            b.lo[k], b.hi[k]
                        ));
                    }
                    if b.start.checked_add(b.count).is_none() {
                        return Err(format!(
                            "keyed block with start {} + count {} beyond u64",
                            b.start, b.count
                        ));
                    }
                    total = total
                        .saturating_add(b.count)
                        .saturating_add((b.extra.len() / d.max(1)) as u64);
                }
                if total > MAX_POINTS {
                    return Err(format!(
                        "{total} points in one request, more than {MAX_POINTS} (extra points count)"
                    ));
                }
                let reply = successors_bytes(total, *n as u64);
                if reply > MAX_MESSAGE as u64 {
                    return Err(format!(
                        "{total} successors of dimension {n} make a {reply}-byte reply, above the \
                         {MAX_MESSAGE}-byte message limit"
                    ));
                }
                Ok(())
            }
        }
    }
}

impl SimRequest {
    /// Number of points (successors of dimension `n` the reply must carry).
    pub fn expected_points(&self, n: usize) -> usize {
        match self {
            SimRequest::Info(_) => 0,
            SimRequest::Points { xs, .. } => xs.len() / n.max(1),
            SimRequest::Keyed { blocks, .. } => blocks
                .iter()
                .map(|b| b.count as usize + b.extra.len() / b.lo.len().max(1))
                .sum(),
        }
    }
}

/// A simulator setup: what a run asks for in [`SimRequest::Info`], and what a simulator will serve
/// in [`SimReply::Info`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimInfo {
    /// Model name.
    pub model: String,
    /// State dimension.
    pub state_dim: u32,
    /// Input dimension.
    pub input_dim: u32,
    /// Disturbance dimension.
    pub dist_dim: u32,
    /// τ.
    pub tau: f64,
    /// Model options, canonical form ([`canonical_options`]).
    pub options: String,
}

impl SimInfo {
    /// How `served` differs from this setup, in words (`None`: it serves exactly this).
    pub fn mismatch(&self, served: &SimInfo) -> Option<String> {
        let mut d = Vec::new();
        if served.model != self.model {
            d.push(format!(
                "model `{}` (the run needs `{}`)",
                served.model, self.model
            ));
        }
        for (what, theirs, ours) in [
            ("state dimension", served.state_dim, self.state_dim),
            ("input dimension", served.input_dim, self.input_dim),
            ("disturbance dimension", served.dist_dim, self.dist_dim),
        ] {
            if theirs == ours {
                continue;
            }
            if what == "disturbance dimension" && ours == 0 {
                // never a silent w = 0: the run must say so (docs/protocol.md, "Info")
                d.push(format!(
                    "disturbance dimension {theirs} (the run has none: its configuration has no \
                     [disturbance]; give `[disturbance] bound = [...]` with {theirs} entries, or \
                     `bound = [{}]` to run with w = 0 on purpose)",
                    vec!["0.0"; theirs as usize].join(", ")
                ));
            } else {
                d.push(format!("{what} {theirs} (the run needs {ours})"));
            }
        }
        if served.tau.to_bits() != self.tau.to_bits() {
            d.push(format!(
                "tau = {} (the run needs tau = {})",
                served.tau, self.tau
            ));
        }
        if served.options != self.options {
            d.push(format!(
                "options {} (the run needs {})",
                served.options, self.options
            ));
        }
        (!d.is_empty()).then(|| d.join(", "))
    }
}

impl Validate for SimInfo {
    fn validate(&self) -> Result<(), String> {
        if self.state_dim == 0
            || self.state_dim > 64
            || self.input_dim > 64
            || self.dist_dim > 64
            || !keys::valid_chunk(&self.model)
        {
            return Err("implausible simulator description".into());
        }
        check_setup(self.tau, &self.options)
    }
}

/// Simulator -> worker.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum SimReply {
    /// The setup the simulator will serve (the handshake's answer).
    Info(SimInfo),
    /// Successors, `n` per point, in request order (may be non-finite: that is data).
    Successors(Vec<f64>),
    /// The simulator refused the request.
    Error(String),
}

/// The variant index of [`SimReply::Successors`] in the encoding (bincode writes an enum's
/// variant as a `u32`).
const SUCCESSORS_VARIANT: u32 = 1;

/// Encodes a simulator's reply with version prefix `version`: the bytes of
/// [`encode_with_version`], successors written in one pass into a buffer of their exact size.
pub fn encode_sim_reply(reply: &SimReply, version: u32) -> Vec<u8> {
    match reply {
        SimReply::Successors(v) => {
            let mut out = Vec::with_capacity(16 + 8 * v.len());
            out.extend(version.to_le_bytes());
            out.extend(SUCCESSORS_VARIANT.to_le_bytes());
            out.extend((v.len() as u64).to_le_bytes());
            for x in v {
                out.extend_from_slice(&x.to_le_bytes());
            }
            out
        }
        other => encode_with_version(other, version),
    }
}

/// Decodes and validates a simulator's reply ([`decode`]); successors are read in one pass, their
/// count checked against the message's length before anything is allocated.
pub fn decode_sim_reply(
    bytes: &[u8],
    us: &'static str,
    peer: &'static str,
) -> Result<SimReply, ProtocolError> {
    let word =
        |at: usize| u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]);
    if bytes.len() < 16
        || bytes.len() > MAX_MESSAGE
        || word(0) != PROTOCOL_VERSION
        || word(4) != SUCCESSORS_VARIANT
    {
        return decode(bytes, us, peer);
    }
    let mut count = [0u8; 8];
    count.copy_from_slice(&bytes[8..16]);
    let count = u64::from_le_bytes(count);
    let values = &bytes[16..];
    if count.checked_mul(8) != Some(values.len() as u64) {
        return Err(ProtocolError::Malformed {
            peer,
            reason: format!(
                "successors: {count} values announced, {} bytes follow",
                values.len()
            ),
        });
    }
    let v = values
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect();
    Ok(SimReply::Successors(v))
}

impl Validate for SimReply {
    fn validate(&self) -> Result<(), String> {
        match self {
            SimReply::Info(i) => i.validate(),
            SimReply::Error(e) if e.len() > MAX_OPTIONS => {
                Err(format!("an error message of {} bytes", e.len()))
            }
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn successors_in_one_pass_are_the_generic_encoding_and_decode_alike() {
        let odd = f64::from_bits(0x7ff8_0000_dead_beef); // a NaN with a payload: data, kept
        for v in [
            vec![],
            vec![1.5],
            vec![0.1, -2.0, f64::INFINITY, odd, -0.0, f64::MIN_POSITIVE],
        ] {
            let r = SimReply::Successors(v.clone());
            let fast = encode_sim_reply(&r, PROTOCOL_VERSION);
            assert_eq!(fast, encode(&r));
            let SimReply::Successors(back) =
                decode_sim_reply(&fast, "worker", "simulator").unwrap()
            else {
                panic!("not successors");
            };
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&back), bits(&v));
            // the other replies take the generic path, both ways
            for other in [
                SimReply::Error("no".into()),
                SimReply::Info(SimInfo {
                    model: "m".into(),
                    state_dim: 2,
                    input_dim: 1,
                    dist_dim: 0,
                    tau: 0.5,
                    options: "{}".into(),
                }),
            ] {
                let b = encode_sim_reply(&other, PROTOCOL_VERSION);
                assert_eq!(b, encode(&other));
                assert_eq!(decode_sim_reply(&b, "worker", "simulator").unwrap(), other);
            }
            // another version is refused as such
            let old = encode_sim_reply(&r, PROTOCOL_VERSION - 1);
            assert!(matches!(
                decode_sim_reply(&old, "worker", "simulator"),
                Err(ProtocolError::Version { .. })
            ));
            // a count that does not fit the bytes is refused without allocating it
            let mut lying = fast.clone();
            lying[8..16].copy_from_slice(&u64::MAX.to_le_bytes());
            assert!(matches!(
                decode_sim_reply(&lying, "worker", "simulator"),
                Err(ProtocolError::Malformed { .. })
            ));
            let mut short = fast.clone();
            short.pop();
            assert!(decode_sim_reply(&short, "worker", "simulator").is_err());
            assert!(decode_sim_reply(&fast[..10], "worker", "simulator").is_err());
        }
    }

    #[test]
    fn round_trip_and_version_errors() {
        let m = WorkRequest {
            worker: "w1".into(),
            in_flight: 2,
        };
        let b = encode(&m);
        assert_eq!(&b[..4], &PROTOCOL_VERSION.to_le_bytes());
        let d: WorkRequest = decode(&b, "coordinator", "worker").unwrap();
        assert_eq!(d, m);
        let old = encode_with_version(&m, 0);
        let e = decode::<WorkRequest>(&old, "coordinator", "worker").unwrap_err();
        assert!(e.to_string().contains("upgrade the worker"), "{e}");
        let new = encode_with_version(&m, 9);
        let e = decode::<WorkRequest>(&new, "coordinator", "worker").unwrap_err();
        assert!(e.to_string().contains("upgrade the coordinator"), "{e}");
        assert!(decode::<WorkRequest>(&b[..3], "c", "w").is_err());
        assert!(decode::<WorkRequest>(&b[..b.len() - 1], "c", "w").is_err());
        let mut extra = b.clone();
        extra.push(0);
        assert!(decode::<WorkRequest>(&extra, "c", "w").is_err());
        let bad = encode(&WorkRequest {
            worker: "a/b".into(),
            in_flight: 0,
        });
        assert!(matches!(
            decode::<WorkRequest>(&bad, "c", "w"),
            Err(ProtocolError::Invalid { .. })
        ));
    }

    #[test]
    fn canonical_options_sort_keys_and_round_trip() {
        let t: toml::Table =
            toml::from_str("z = 1\na = { y = \"s\", b = [1.0, 2] }\n\"odd key\" = true").unwrap();
        let c = canonical_options(&t);
        assert_eq!(
            c,
            r#"{ a = { b = [1.0, 2], y = "s" }, "odd key" = true, z = 1 }"#
        );
        assert_eq!(parse_options(&c).unwrap(), t);
        assert_eq!(canonical_options(&parse_options(&c).unwrap()), c);
        assert_eq!(canonical_options(&toml::Table::new()), "{}");
        assert!(parse_options("{}").unwrap().is_empty());
        // 50 and 50.0 are different options
        assert_ne!(
            canonical_options(&toml::from_str("steps = 50").unwrap()),
            canonical_options(&toml::from_str("steps = 50.0").unwrap())
        );
        assert!(parse_options("steps = 5").is_err());
        assert!(parse_options("{ a = 1 }\nb = 2").is_err());
    }

    #[test]
    fn a_setup_mismatch_names_both_values() {
        let want = SimInfo {
            model: "dcdc".into(),
            state_dim: 2,
            input_dim: 1,
            dist_dim: 2,
            tau: 0.4,
            options: "{ steps = 50 }".into(),
        };
        assert_eq!(want.mismatch(&want), None);
        let served = SimInfo {
            tau: 0.5,
            options: "{}".into(),
            dist_dim: 0,
            ..want.clone()
        };
        let d = want.mismatch(&served).unwrap();
        assert!(d.contains("tau = 0.5 (the run needs tau = 0.4)"), "{d}");
        assert!(
            d.contains("options {} (the run needs { steps = 50 })"),
            "{d}"
        );
        assert!(
            d.contains("disturbance dimension 0 (the run needs 2)"),
            "{d}"
        );
        let b = encode(&SimRequest::Info(want.clone()));
        assert_eq!(
            decode::<SimRequest>(&b, "simulator", "worker").unwrap(),
            SimRequest::Info(want.clone())
        );
        let bad = encode(&SimRequest::Info(SimInfo { tau: -1.0, ..want }));
        assert!(decode::<SimRequest>(&bad, "simulator", "worker").is_err());
    }

    /// A keyed request of `blocks` for n = 2 under τ = 0.5.
    fn keyed(blocks: Vec<KeyedBlock>) -> SimRequest {
        SimRequest::Keyed {
            tau: 0.5,
            options: "{}".into(),
            seed: 1,
            n: 2,
            blocks,
        }
    }

    fn block(d: usize, count: u64) -> KeyedBlock {
        KeyedBlock {
            stream: 1,
            cell: 0,
            input: 0,
            start: 0,
            count,
            lo: vec![0.0; d],
            hi: vec![1.0; d],
            u: vec![0.5],
            extra: Vec::new(),
        }
    }

    /// The silent points of a `Keyed` request, decided (docs/protocol.md, "Simulator rules"):
    /// each refused with a reason, and the limits on points and reply size where they bind.
    #[test]
    fn keyed_requests_are_refused_where_the_document_says() {
        let refused = |r: SimRequest, says: &str| {
            let e = r.validate().unwrap_err();
            assert!(e.contains(says), "{e}");
        };
        assert!(keyed(vec![block(2, 3), block(2, 4)]).validate().is_ok());
        let mut b = block(3, 2);
        b.lo[2] = 0.25;
        b.hi[2] = -0.25;
        refused(keyed(vec![b]), "lo[2] = 0.25 above hi[2] = -0.25");
        refused(
            keyed(vec![block(2, 1), block(3, 1)]),
            "different sample dimensions (2 and 3)",
        );
        let mut b = block(2, 2);
        b.start = u64::MAX;
        refused(keyed(vec![b]), "beyond u64");
        let mut b = block(2, 1);
        b.extra = vec![f64::NAN, 0.0];
        refused(keyed(vec![b]), "extra");
        // the point limit counts extra points: 2^24 - 1 generated and 2 explicit
        let mut b = block(2, MAX_POINTS - 1);
        b.extra = vec![0.0; 4];
        refused(keyed(vec![b]), "more than 16777216 (extra points count)");
        // for n = 2 the reply limit binds first: 2^22 successors are 64 MiB of values + 16
        refused(keyed(vec![block(2, 1 << 22)]), "67108880-byte reply");
        let most = (MAX_MESSAGE as u64 - 16) / 16;
        assert!(keyed(vec![block(2, most)]).validate().is_ok());
        refused(
            keyed(vec![block(2, most + 1)]),
            "above the 67108864-byte message limit",
        );
        assert_eq!(successors_bytes(most, 2), MAX_MESSAGE as u64);
    }

    #[test]
    fn garbage_never_panics() {
        let mut s = 1u64;
        for len in 0..2000usize {
            let mut bytes = PROTOCOL_VERSION.to_le_bytes().to_vec();
            for _ in 0..len % 97 {
                s = crate::rng::mix(s);
                bytes.push(s as u8);
            }
            let _ = decode::<SimReply>(&bytes, "worker", "simulator");
            let _ = decode::<TaskResult>(&bytes, "coordinator", "worker");
            let _ = decode::<RunParams>(&bytes, "worker", "coordinator");
            let _ = decode::<SimRequest>(&bytes, "simulator", "worker");
        }
    }
}

/// The most bytes one [`FileRequest::Chunk`] asks for.
pub const MAX_FILE_CHUNK: u32 = 4 << 20;

/// The most files one [`FileReply::List`] names.
pub const MAX_FILES: usize = 10_000;

/// Coordinator (or `ddabs recording gather`) -> worker (`ddabs/<run>/files/<worker>`): the
/// worker's recording files of the run, so that every sample ends up in the run's folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum FileRequest {
    /// The files this worker recorded for the run, with their sizes and SHA-256; `close`: the
    /// run is over, so the worker first finishes (closes) its file of the run.
    List {
        /// Finish the run's file first.
        close: bool,
    },
    /// `len` bytes of file `name` (a name of the list) from `offset`.
    Chunk {
        /// The file's name.
        name: String,
        /// Where the chunk starts.
        offset: u64,
        /// Bytes asked for, at most [`MAX_FILE_CHUNK`].
        len: u32,
    },
}

/// One recording file a worker holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    /// The file's name in the worker's folder of the run (`<worker id>.mcap`, ...).
    pub name: String,
    /// Its size in bytes.
    pub size: u64,
    /// SHA-256 of its bytes, 64 lowercase hex digits.
    pub sha256: String,
}

/// Worker -> coordinator: the answer to a [`FileRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum FileReply {
    /// The worker's files of the run and the folder they are in (for messages).
    List {
        /// The folder on the worker's machine.
        folder: String,
        /// The files.
        files: Vec<FileEntry>,
    },
    /// The bytes asked for (fewer at the end of the file).
    Chunk(Vec<u8>),
    /// Refused, with the reason.
    Error(String),
}

/// Whether `name` is a recording file's plain name: a safe key chunk ending in `.mcap`.
pub fn valid_file_name(name: &str) -> bool {
    keys::valid_chunk(name) && name.ends_with(".mcap") && !name.starts_with('.')
}

impl Validate for FileRequest {
    fn validate(&self) -> Result<(), String> {
        match self {
            FileRequest::List { .. } => Ok(()),
            FileRequest::Chunk { name, len, offset } => {
                if !valid_file_name(name) {
                    return Err(format!("{name:?} is not a recording file's name"));
                }
                if *len == 0 || *len > MAX_FILE_CHUNK {
                    return Err(format!("a chunk of {len} bytes (1 to {MAX_FILE_CHUNK})"));
                }
                offset
                    .checked_add(*len as u64)
                    .map(|_| ())
                    .ok_or_else(|| "offset + len overflows".to_string())
            }
        }
    }
}

impl Validate for FileReply {
    fn validate(&self) -> Result<(), String> {
        match self {
            FileReply::List { files, folder } => {
                if files.len() > MAX_FILES {
                    return Err(format!("{} files (at most {MAX_FILES})", files.len()));
                }
                if folder.len() > 4096 {
                    return Err("a folder name above 4096 bytes".into());
                }
                for f in files {
                    if !valid_file_name(&f.name) {
                        return Err(format!("{:?} is not a recording file's name", f.name));
                    }
                    if f.sha256.len() != 64
                        || !f
                            .sha256
                            .bytes()
                            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
                    {
                        return Err(format!(
                            "{}: {:?} is not a SHA-256 in hex",
                            f.name, f.sha256
                        ));
                    }
                }
                Ok(())
            }
            FileReply::Chunk(b) if b.len() > MAX_FILE_CHUNK as usize => Err(format!(
                "a chunk of {} bytes (at most {MAX_FILE_CHUNK})",
                b.len()
            )),
            FileReply::Chunk(_) | FileReply::Error(_) => Ok(()),
        }
    }
}
