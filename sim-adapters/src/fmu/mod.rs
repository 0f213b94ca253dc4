//! FMUs as simulators: any FMI 2.0 or 3.0 FMU, co-simulation or model exchange, served as a
//! [`Simulator`] under the model name its map file gives (docs/fmu.md).
//!
//! The map (`MAP.toml`, [`MapFile`]) names the FMU variables that form the state (set before
//! each step, read back after it), the inputs and the disturbances, and fixes other parameters.
//! Each sample runs on a fresh start of an instance: reset, configuration (FMI 3 structural
//! parameters), initialisation with the parameters, the state (or, for FMI 3 co-simulation with
//! `set_in = "event-mode"`, the state in Event Mode), the input and the disturbance, then one
//! `doStep` of τ (co-simulation) or the adapter's own fixed-step RK4 over the continuous states
//! (model exchange; FMUs with event indicators are refused). Before every step the state is read
//! back: an FMU that did not take it is an error, not a wrong successor. Instances are pooled
//! (one per thread in use) and freed with the FMU.

pub mod build;
pub mod desc;
mod ffi;

use crate::{SimError, Simulator, SystemInfo};
use desc::{Description, Dim, VarType, Variable, Version};
use ffi::{status_name, LogSink, Status};
use serde::Deserialize;
use std::ffi::{c_int, c_void, CString};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};

/// Errors of loading or running an FMU.
#[derive(Debug, thiserror::Error)]
pub enum FmuError {
    /// A file could not be read or written.
    #[error("{0}")]
    Io(String),
    /// The FMU is not a readable zip archive of an FMU.
    #[error("{0}")]
    Archive(String),
    /// `modelDescription.xml` is malformed or incomplete.
    #[error("modelDescription.xml: {0}")]
    Description(String),
    /// The map file does not fit the FMU.
    #[error("map {path}: {msg}")]
    Map {
        /// The map file.
        path: String,
        /// What is wrong.
        msg: String,
    },
    /// The FMU asks for something the adapter does not do.
    #[error("{0}")]
    Unsupported(String),
    /// A call into the FMU did not return OK or Warning.
    #[error("{function}{what} returned {status}{log}")]
    Call {
        /// The FMI function.
        function: &'static str,
        /// The variables concerned (" of x, u"), or empty.
        what: String,
        /// The FMI status.
        status: &'static str,
        /// What the FMU logged meanwhile (": message; message"), or empty.
        log: String,
    },
    /// The FMU did not take the state it was given.
    #[error("the FMU did not take the state: {set} = {given:?} was set, {read} read back {got:?} before the step (is {set} the variable that starts the state? docs/fmu.md)")]
    StateNotTaken {
        /// The state variables set.
        set: String,
        /// The state variables read.
        read: String,
        /// The values set.
        given: Vec<f64>,
        /// The values read back.
        got: Vec<f64>,
    },
}

impl From<FmuError> for SimError {
    fn from(e: FmuError) -> SimError {
        SimError::Failed(e.to_string())
    }
}

/// The largest array a variable of the map may have (elements).
pub const MAX_ELEMENTS: u64 = 1 << 20;

/// The largest FMU unpacked (bytes, all files).
pub const MAX_UNPACKED_BYTES: u64 = 4 << 30;

/// The map file (`--map MAP.toml`): how the FMU's variables form ddabs's `(x, u, w) ↦ x⁺`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapFile {
    /// The model name on the bus (default: the FMU's `modelName`).
    pub model: Option<String>,
    /// `"co-simulation"` or `"model-exchange"` (default: co-simulation when the FMU has it).
    pub interface: Option<String>,
    /// The state.
    pub state: StateMap,
    /// The inputs.
    #[serde(default)]
    pub input: VarsMap,
    /// The disturbances.
    #[serde(default)]
    pub disturbance: VarsMap,
    /// Other variables fixed for every sample (structural parameters are set in configuration
    /// mode): a number, a boolean, or an array of them (nested arrays are read row by row).
    #[serde(default)]
    pub parameters: toml::Table,
    /// Model exchange: the adapter's RK4.
    #[serde(default)]
    pub model_exchange: MeMap,
}

/// `[state]` of the map.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateMap {
    /// The variables set before the step, in order (arrays whole).
    pub set: Vec<String>,
    /// The variables read after the step (default: `set`); as many values as `set`.
    pub read: Option<Vec<String>>,
    /// When the state is set (co-simulation): `"initialization"` (default) or `"event-mode"`
    /// (FMI 3 with `hasEventMode`: after initialisation, in Event Mode, for FMUs such as the
    /// Reference `StateSpace` whose state can be set only there).
    pub set_in: Option<String>,
}

/// `[input]` or `[disturbance]` of the map.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VarsMap {
    /// The variables, in order (arrays whole): inputs or (tunable) parameters.
    #[serde(default)]
    pub variables: Vec<String>,
}

/// `[model_exchange]` of the map.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeMap {
    /// RK4 steps per τ (default 10).
    pub steps: Option<usize>,
}

/// How τ is stepped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interface {
    /// `doStep(0, τ)`.
    CoSimulation,
    /// The adapter's RK4 over the continuous states, `steps` equal steps.
    ModelExchange {
        /// Steps per τ.
        steps: usize,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum SetIn {
    Initialization,
    EventMode,
}

/// Real variables set or read together.
#[derive(Clone, Debug, Default)]
struct Group {
    names: Vec<String>,
    vrs: Vec<u32>,
    len: usize,
}

impl Group {
    fn label(&self) -> String {
        self.names.join(", ")
    }
}

#[derive(Clone, Debug)]
enum Values {
    Real(Vec<f64>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U32(Vec<u32>),
    U64(Vec<u64>),
    Bool(Vec<bool>),
}

#[derive(Clone, Debug)]
struct Setting {
    name: String,
    vr: u32,
    values: Values,
}

/// An FMU with its map: what [`FmuSimulator`] runs.
pub struct Fmu {
    /// Samples the FMU discarded so far (fmi2Discard, fmi3Discard), for the warnings.
    discards: std::sync::atomic::AtomicU64,
    name: String,
    version: Version,
    interface: Interface,
    set_in: SetIn,
    structural: Vec<Setting>,
    parameters: Vec<Setting>,
    state_set: Group,
    state_read: Group,
    input: Group,
    disturbance: Group,
    token: CString,
    resources: Option<CString>,
    once_per_process: bool,
    pool: Mutex<Pool>,
    freed: Condvar,
    api: Arc<Api>,
    // last: removed after the instances and the library are gone
    _unpacked: Unpacked,
}

#[derive(Default)]
struct Pool {
    idle: Vec<Instance>,
    live: usize,
    made: u64,
}

enum Api {
    V2(ffi::Fmi2),
    V3(ffi::Fmi3),
}

/// The FMU's files: the folder given, or a temporary folder it was unpacked into (removed on drop).
struct Unpacked {
    dir: PathBuf,
    remove: bool,
}

impl Drop for Unpacked {
    fn drop(&mut self) {
        if self.remove {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

fn io(what: &str, path: &Path, e: impl std::fmt::Display) -> FmuError {
    FmuError::Io(format!("{what} {}: {e}", path.display()))
}

fn unpack(path: &Path) -> Result<Unpacked, FmuError> {
    if path.is_dir() {
        return Ok(Unpacked {
            dir: path.to_path_buf(),
            remove: false,
        });
    }
    let file = std::fs::File::open(path).map_err(|e| io("cannot open the FMU", path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(|e| {
        FmuError::Archive(format!(
            "{} is not an FMU (an FMU is a zip archive): {e}",
            path.display()
        ))
    })?;
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let dir = loop {
        let d = std::env::temp_dir().join(format!(
            "ddabs-fmu-{}-{}",
            std::process::id(),
            NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
        ));
        match std::fs::create_dir(&d) {
            Ok(()) => break d,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(io("cannot create the folder", &d, e)),
        }
    };
    let unpacked = Unpacked { dir, remove: true };
    let mut total = 0u64;
    for i in 0..zip.len() {
        let mut f = zip
            .by_index(i)
            .map_err(|e| FmuError::Archive(format!("{}: entry {i}: {e}", path.display())))?;
        let Some(rel) = f.enclosed_name() else {
            return Err(FmuError::Archive(format!(
                "{}: entry {:?} points outside the archive",
                path.display(),
                f.name()
            )));
        };
        let target = unpacked.dir.join(rel);
        if f.is_dir() {
            std::fs::create_dir_all(&target).map_err(|e| io("cannot create", &target, e))?;
            continue;
        }
        total = total.saturating_add(f.size());
        if total > MAX_UNPACKED_BYTES {
            return Err(FmuError::Archive(format!(
                "{}: more than {MAX_UNPACKED_BYTES} bytes unpacked",
                path.display()
            )));
        }
        if let Some(p) = target.parent() {
            std::fs::create_dir_all(p).map_err(|e| io("cannot create", p, e))?;
        }
        let mut out = std::fs::File::create(&target).map_err(|e| io("cannot write", &target, e))?;
        // the declared size is checked above; the copy stops one byte past it
        let declared = f.size();
        let copied = std::io::copy(&mut std::io::Read::take(&mut f, 1 + declared), &mut out)
            .map_err(|e| io("cannot unpack", &target, e))?;
        if copied > declared {
            return Err(FmuError::Archive(format!(
                "{}: entry {:?} is longer than it says",
                path.display(),
                f.name()
            )));
        }
    }
    Ok(unpacked)
}

/// The platform folder of `binaries/` for this machine.
pub fn platform(version: Version) -> &'static str {
    match (version, std::env::consts::ARCH, std::env::consts::OS) {
        (Version::V2, "x86_64", "linux") => "linux64",
        (Version::V2, "x86", "linux") => "linux32",
        (Version::V2, "x86_64", "macos") => "darwin64",
        (Version::V2, "x86_64", "windows") => "win64",
        (_, "x86_64", "linux") => "x86_64-linux",
        (_, "aarch64", "linux") => "aarch64-linux",
        (_, "x86_64", "macos") => "x86_64-darwin",
        (_, "aarch64", "macos") => "aarch64-darwin",
        (_, "x86_64", "windows") => "x86_64-windows",
        _ => "unknown-platform",
    }
}

/// A value of the map's `[parameters]`, flattened.
fn flatten(v: &toml::Value, out: &mut Vec<toml::Value>) {
    match v {
        toml::Value::Array(a) => a.iter().for_each(|x| flatten(x, out)),
        other => out.push(other.clone()),
    }
}

fn number(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Float(f) => Some(*f),
        toml::Value::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

impl Fmu {
    /// Opens an FMU (a `.fmu` archive or its unpacked folder) with the map file `map`.
    pub fn open(fmu: &Path, map: &Path) -> Result<Fmu, FmuError> {
        let text = std::fs::read_to_string(map).map_err(|e| io("cannot read the map", map, e))?;
        let parsed: MapFile = toml::from_str(&text).map_err(|e| FmuError::Map {
            path: map.display().to_string(),
            msg: e.to_string(),
        })?;
        Fmu::with_map(fmu, &parsed, &map.display().to_string())
    }

    /// Opens an FMU with a parsed map (`map_name` names it in messages): its description read,
    /// the map checked against it section by section, its library loaded with every function the
    /// map needs, and a first instance initialised to show that the map's calls are accepted.
    pub fn with_map(fmu: &Path, map: &MapFile, map_name: &str) -> Result<Fmu, FmuError> {
        let unpacked = unpack(fmu)?;
        let d = read_description(&unpacked)?;
        let cx = MapCheck { d: &d, map_name };
        let name = map.model.clone().unwrap_or_else(|| d.model_name.clone());
        if !ddabs_common::protocol::keys::valid_chunk(&name) {
            return Err(cx.err(format!(
                "the model name {name:?} is not a valid name on the bus (letters, digits, - _ .); give one with model = \"...\""
            )));
        }
        let (interface, identifier) = cx.interface(map)?;
        let set_in = cx.set_in(map, interface)?;
        let (structural, parameters, used) = cx.parameters(map)?;
        let groups = cx.groups(map, &structural, used)?;
        if let Interface::ModelExchange { .. } = interface {
            cx.model_exchange_states(&groups)?;
        }
        let needs = Needs {
            interface,
            set_in,
            structural: &structural,
            parameters: &parameters,
        };
        let api = load_api(&unpacked, &d, &identifier, &needs)?;
        let resources = resources(&unpacked, &d)?;
        let [state_set, state_read, input, disturbance] = groups;
        let fmu = Fmu {
            name,
            version: d.version,
            interface,
            set_in,
            structural,
            parameters,
            state_set,
            state_read,
            input,
            disturbance,
            token: CString::new(d.token.as_str()).map_err(|_| {
                FmuError::Description("the instantiation token contains a NUL byte".into())
            })?,
            resources,
            once_per_process: d.once_per_process,
            pool: Mutex::new(Pool::default()),
            discards: std::sync::atomic::AtomicU64::new(0),
            freed: Condvar::new(),
            api: Arc::new(api),
            _unpacked: unpacked,
        };
        fmu.probe()?;
        Ok(fmu)
    }

    /// A first instance, initialised with the start values: the map's calls are all accepted and
    /// the state is taken (the step itself is not tried: τ comes with each run).
    fn probe(&self) -> Result<(), FmuError> {
        let mut probe = self.instance()?;
        // 0.5 + k/16, not 0 and not one value for all: a state variable the FMU ignores reads
        // back its start value, often 0, and one the map names in the wrong order reads back
        // another coordinate's value
        let x0: Vec<f64> = (0..self.state_set.len)
            .map(|k| 0.5 + k as f64 / 16.0)
            .collect();
        let u0 = vec![0.0; self.input.len];
        let w0 = vec![0.0; self.disturbance.len];
        probe.sample(
            self,
            None,
            &x0,
            &u0,
            &w0,
            &mut vec![0.0; self.state_read.len],
        )?;
        self.give_back(probe);
        Ok(())
    }

    /// The model name on the bus.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// FMI version.
    pub fn version(&self) -> Version {
        self.version
    }

    /// How τ is stepped.
    pub fn interface(&self) -> Interface {
        self.interface
    }

    /// State, input and disturbance dimensions.
    pub fn dims(&self) -> (usize, usize, usize) {
        (self.state_set.len, self.input.len, self.disturbance.len)
    }

    /// A one-line description for logs.
    pub fn describe(&self) -> String {
        format!(
            "{}, {}, state [{}] ({} values), input [{}] ({}), disturbance [{}] ({})",
            self.version,
            match self.interface {
                Interface::CoSimulation => "co-simulation (doStep)".to_string(),
                Interface::ModelExchange { steps } =>
                    format!("model exchange (the adapter's RK4, {steps} steps per tau)"),
            },
            self.state_read.label(),
            self.state_read.len,
            self.input.label(),
            self.input.len,
            self.disturbance.label(),
            self.disturbance.len
        )
    }

    fn instance(&self) -> Result<Instance, FmuError> {
        {
            let mut p = self.pool.lock().unwrap_or_else(|p| p.into_inner());
            loop {
                if let Some(i) = p.idle.pop() {
                    return Ok(i);
                }
                if !self.once_per_process || p.live == 0 {
                    p.live += 1;
                    p.made += 1;
                    break;
                }
                p = self.freed.wait(p).unwrap_or_else(|p| p.into_inner());
            }
        }
        let made = Instance::new(self);
        if made.is_err() {
            self.pool.lock().unwrap_or_else(|p| p.into_inner()).live -= 1;
            self.freed.notify_one();
        }
        made
    }

    fn give_back(&self, i: Instance) {
        self.pool
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .idle
            .push(i);
        self.freed.notify_one();
    }

    fn discard(&self, i: Instance) {
        drop(i);
        self.pool.lock().unwrap_or_else(|p| p.into_inner()).live -= 1;
        self.freed.notify_one();
    }

    /// Counts a sample the FMU discarded and says so: on the first, then at every power of ten
    /// (a model that discards often would otherwise flood the log).
    fn note_discard(&self, x: &[f64]) {
        let k = self
            .discards
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
            + 1;
        let mut p = 1u64;
        while p < k {
            p = p.saturating_mul(10);
        }
        if p == k {
            tracing::warn!(
                model = %self.name,
                "the FMU discarded {k} sample{} so far (the last from x = {x:?}): each is answered with a NaN \
                 successor, so its pair counts as non-finite (summary.json `pair_status`)",
                if k == 1 { "" } else { "s" }
            );
        }
    }

    /// Samples the FMU discarded so far.
    pub fn discards(&self) -> u64 {
        self.discards.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Instances made so far (for tests of the pool).
    pub fn instances_made(&self) -> u64 {
        self.pool.lock().unwrap_or_else(|p| p.into_inner()).made
    }

    /// One successor; `Ok(false)` when the FMU discarded the step (the successor is NaN).
    pub fn successor(
        &self,
        tau: f64,
        x: &[f64],
        u: &[f64],
        w: &[f64],
        out: &mut [f64],
    ) -> Result<bool, FmuError> {
        let mut i = self.instance()?;
        match i.sample(self, Some(tau), x, u, w, out) {
            Ok(done) => {
                self.give_back(i);
                if !done {
                    self.note_discard(x);
                }
                Ok(done)
            }
            Err(e) => {
                self.discard(i);
                Err(e)
            }
        }
    }
}

/// `modelDescription.xml` of an unpacked FMU, its size checked before it is read.
fn read_description(unpacked: &Unpacked) -> Result<Description, FmuError> {
    let md = unpacked.dir.join("modelDescription.xml");
    let size = std::fs::metadata(&md)
        .map_err(|e| io("the FMU has no readable", &md, e))?
        .len();
    if size > desc::MAX_DESCRIPTION_BYTES {
        return Err(FmuError::Description(format!(
            "{size} bytes, more than the {} ddabs reads",
            desc::MAX_DESCRIPTION_BYTES
        )));
    }
    let text = std::fs::read_to_string(&md).map_err(|e| io("cannot read", &md, e))?;
    Description::parse(&text)
}

/// `[parameters]` as set: the structural ones, the others, and the names used.
type Parameters = (Vec<Setting>, Vec<Setting>, Vec<String>);

/// The map checked against an FMU's description, one section at a time; errors name the map.
struct MapCheck<'a> {
    d: &'a Description,
    map_name: &'a str,
}

impl MapCheck<'_> {
    fn err(&self, msg: String) -> FmuError {
        FmuError::Map {
            path: self.map_name.to_string(),
            msg,
        }
    }

    /// The interface served (`interface`, default co-simulation when the FMU has it) and its
    /// model identifier.
    fn interface(&self, map: &MapFile) -> Result<(Interface, String), FmuError> {
        let d = self.d;
        let err = |m: String| self.err(m);
        let interface = match map.interface.as_deref() {
            None if d.co_simulation.is_some() => "co-simulation",
            None => "model-exchange",
            Some(s) => s,
        };
        Ok(match interface {
            "co-simulation" => (
                Interface::CoSimulation,
                d.co_simulation.clone().ok_or_else(|| {
                    err(
                        "interface = \"co-simulation\" but the FMU has no co-simulation interface"
                            .into(),
                    )
                })?,
            ),
            "model-exchange" => {
                let steps = map.model_exchange.steps.unwrap_or(10);
                if steps == 0 || steps > crate::MAX_STEPS {
                    return Err(err(format!(
                        "[model_exchange] steps must be from 1 to {}, got {steps}",
                        crate::MAX_STEPS
                    )));
                }
                if d.event_indicators > 0 {
                    return Err(FmuError::Unsupported(format!(
                    "the FMU has {} event indicator(s): under model exchange the adapter's fixed-step RK4 does not locate events; serve its co-simulation interface instead",
                    d.event_indicators
                )));
                }
                (
                Interface::ModelExchange { steps },
                d.model_exchange.clone().ok_or_else(|| {
                    err("interface = \"model-exchange\" but the FMU has no model-exchange interface".into())
                })?,
            )
            }
            other => {
                return Err(err(format!(
                    "interface {other:?}: \"co-simulation\" or \"model-exchange\""
                )))
            }
        })
    }

    /// When the state is set: in initialisation (default) or in FMI 3's event mode.
    fn set_in(&self, map: &MapFile, interface: Interface) -> Result<SetIn, FmuError> {
        let d = self.d;
        let err = |m: String| self.err(m);
        Ok(match map.state.set_in.as_deref() {
            None | Some("initialization") => SetIn::Initialization,
            Some("event-mode") => {
                if d.version != Version::V3
                    || interface != Interface::CoSimulation
                    || !d.has_event_mode
                {
                    return Err(err(
                    "set_in = \"event-mode\" needs an FMI 3.0 co-simulation FMU with hasEventMode".into(),
                ));
                }
                SetIn::EventMode
            }
            Some(other) => {
                return Err(err(format!(
                    "[state] set_in {other:?}: \"initialization\" or \"event-mode\""
                )))
            }
        })
    }

    /// A variable of the FMU by name.
    fn var(&self, n: &str) -> Result<&Variable, FmuError> {
        self.d.variable(n).ok_or_else(|| {
            self.err(format!(
                "the FMU has no variable {n:?} (its variables: {})",
                self.d
                    .variables
                    .iter()
                    .map(|v| v.name.as_str())
                    .take(40)
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })
    }

    /// The elements of a variable (an array's dimensions from their fixed sizes, the structural
    /// parameters set in the map, or their start values).
    fn size(&self, v: &Variable, structural: &[Setting]) -> Result<usize, FmuError> {
        let d = self.d;
        let mut n: u64 = 1;
        for dim in &v.dims {
            let k = match dim {
                Dim::Fixed(k) => *k,
                Dim::Ref(r) => {
                    let i = d.integer_by_vr(*r).ok_or_else(|| {
                        FmuError::Description(format!(
                            "variable {:?}: its dimension refers to value reference {r}, which is no integer variable",
                            v.name
                        ))
                    })?;
                    let p = &d.variables[i];
                    match structural.iter().find(|s| s.vr == *r) {
                        Some(s) => match &s.values {
                            Values::I32(a) => a[0].max(0) as u64,
                            Values::I64(a) => a[0].max(0) as u64,
                            Values::U32(a) => a[0] as u64,
                            Values::U64(a) => a[0],
                            _ => 0,
                        },
                        None => p
                            .start
                            .as_deref()
                            .and_then(|s| s.trim().parse::<u64>().ok())
                            .ok_or_else(|| {
                                self.err(format!(
                                    "variable {:?}'s size is the structural parameter {:?}, which has no start value: set it in [parameters]",
                                    v.name, p.name
                                ))
                            })?,
                    }
                }
            };
            n = n.saturating_mul(k);
        }
        if n > MAX_ELEMENTS {
            return Err(self.err(format!(
                "variable {:?} has {n} elements, more than {MAX_ELEMENTS}",
                v.name
            )));
        }
        Ok(n as usize)
    }

    /// `[parameters]`: the structural ones first (array sizes depend on them), then the others;
    /// and the names they use.
    fn parameters(&self, map: &MapFile) -> Result<Parameters, FmuError> {
        let err = |m: String| self.err(m);
        let mut structural = Vec::new();
        let mut parameters = Vec::new();
        let mut used = Vec::new();
        for (k, v) in &map.parameters {
            let x = self.var(k)?;
            if x.causality == "structuralParameter" {
                structural.push(setting(x, v, 1).map_err(err)?);
            }
        }
        for (k, v) in &map.parameters {
            let x = self.var(k)?;
            if x.causality == "structuralParameter" {
                used.push(k.clone());
                continue;
            }
            if !matches!(x.causality.as_str(), "parameter" | "input") {
                return Err(self.err(format!(
                    "[parameters] {k}: variable {k:?} has causality {}, so it cannot be set (parameters and inputs can)",
                    x.causality
                )));
            }
            parameters.push(setting(x, v, self.size(x, &structural)?).map_err(err)?);
            used.push(k.clone());
        }
        Ok((structural, parameters, used))
    }

    /// A group of real variables (the state set or read, the inputs, the disturbances); a
    /// settable group's variables must be settable and named once in the map.
    fn group(
        &self,
        names: &[String],
        what: &str,
        settable: bool,
        structural: &[Setting],
        used: &mut Vec<String>,
    ) -> Result<Group, FmuError> {
        let mut g = Group::default();
        for n in names {
            let x = self.var(n)?;
            if x.ty != VarType::Real {
                return Err(self.err(format!(
                    "{what}: variable {n:?} is {}, ddabs sets and reads real (Float64) variables",
                    x.type_name
                )));
            }
            if settable {
                if used.iter().any(|u| u == n) {
                    return Err(
                        self.err(format!("{what}: variable {n:?} is named twice in the map"))
                    );
                }
                if matches!(
                    x.causality.as_str(),
                    "independent" | "calculatedParameter" | "structuralParameter"
                ) {
                    return Err(self.err(format!(
                        "{what}: variable {n:?} has causality {}, so it cannot be set",
                        x.causality
                    )));
                }
                used.push(n.clone());
            }
            g.names.push(n.clone());
            g.vrs.push(x.vr);
            g.len += self.size(x, structural)?;
        }
        Ok(g)
    }

    /// FMI 2 sets the state before initialisation ends, which the standard allows only for a
    /// continuous Real whose `initial` is `exact` or `approx` (a start value with no `initial`
    /// counts as one); a `calculated` one the FMU computes itself and would ignore what is set.
    fn settable_states(&self, names: &[String]) -> Result<(), FmuError> {
        for n in names {
            let x = self.var(n)?;
            let initial_ok = match x.initial.as_deref() {
                Some("exact" | "approx") => true,
                Some(_) => false,
                None => x.start.is_some(),
            };
            if x.variability != "continuous" || !initial_ok {
                return Err(self.err(format!(
                    "[state] set: variable {n:?} has variability {} and initial {}; an FMI 2 state \
                     is set before initialisation ends, which the standard allows only for a \
                     continuous Real with initial = \"exact\" or \"approx\" (docs/fmu.md)",
                    x.variability,
                    x.initial.as_deref().unwrap_or(if x.start.is_some() {
                        "(not given, with a start value)"
                    } else {
                        "(not given, no start value: calculated)"
                    })
                )));
            }
        }
        Ok(())
    }

    /// Inputs and disturbances are input variables or parameters.
    fn io_causality(&self, g: &[String], what: &str) -> Result<(), FmuError> {
        for n in g {
            let x = self.var(n)?;
            if !matches!(x.causality.as_str(), "input" | "parameter") {
                return Err(self.err(format!(
                    "{what}: variable {n:?} has causality {}; inputs and disturbances are input variables or parameters",
                    x.causality
                )));
            }
        }
        Ok(())
    }

    /// `[state]`, `[input]` and `[disturbance]` as groups: state set, state read, input,
    /// disturbance.
    fn groups(
        &self,
        map: &MapFile,
        structural: &[Setting],
        mut used: Vec<String>,
    ) -> Result<[Group; 4], FmuError> {
        if map.state.set.is_empty() {
            return Err(self.err("[state] set names no variable".into()));
        }
        let state_set = self.group(&map.state.set, "[state] set", true, structural, &mut used)?;
        if self.d.version == Version::V2 {
            self.settable_states(&map.state.set)?;
        }
        let state_read = self.group(
            map.state.read.as_ref().unwrap_or(&map.state.set),
            "[state] read",
            false,
            structural,
            &mut used,
        )?;
        if state_read.len != state_set.len {
            return Err(self.err(format!(
                "[state] set has {} values ({}) but read has {} ({})",
                state_set.len,
                state_set.label(),
                state_read.len,
                state_read.label()
            )));
        }
        self.io_causality(&map.input.variables, "[input] variables")?;
        self.io_causality(&map.disturbance.variables, "[disturbance] variables")?;
        let input = self.group(
            &map.input.variables,
            "[input] variables",
            true,
            structural,
            &mut used,
        )?;
        let disturbance = self.group(
            &map.disturbance.variables,
            "[disturbance] variables",
            true,
            structural,
            &mut used,
        )?;
        Ok([state_set, state_read, input, disturbance])
    }

    /// Under model exchange the state is the FMU's continuous states, in order.
    fn model_exchange_states(&self, groups: &[Group; 4]) -> Result<(), FmuError> {
        let d = self.d;
        let states: Vec<&str> = d
            .states
            .iter()
            .map(|&i| d.variables[i].name.as_str())
            .collect();
        for (g, what) in [(&groups[0], "set"), (&groups[1], "read")] {
            if g.names
                .iter()
                .map(String::as_str)
                .ne(states.iter().copied())
            {
                return Err(self.err(format!(
                    "[state] {what} = [{}], but under model exchange the state is the FMU's continuous states, in order: [{}]",
                    g.label(),
                    states.join(", ")
                )));
            }
        }
        Ok(())
    }
}

/// What the library must export for a map: its interface, when the state is set, the
/// parameters' types.
struct Needs<'a> {
    interface: Interface,
    set_in: SetIn,
    structural: &'a [Setting],
    parameters: &'a [Setting],
}

impl Needs<'_> {
    fn me(&self) -> bool {
        matches!(self.interface, Interface::ModelExchange { .. })
    }

    /// The FMI 2.0 functions.
    fn fmi2(&self) -> Vec<&'static str> {
        let mut need = vec![
            "fmi2Instantiate",
            "fmi2FreeInstance",
            "fmi2SetupExperiment",
            "fmi2EnterInitializationMode",
            "fmi2ExitInitializationMode",
            "fmi2Reset",
            "fmi2SetReal",
            "fmi2GetReal",
        ];
        if self.me() {
            need.extend([
                "fmi2NewDiscreteStates",
                "fmi2EnterContinuousTimeMode",
                "fmi2CompletedIntegratorStep",
                "fmi2SetTime",
                "fmi2SetContinuousStates",
                "fmi2GetDerivatives",
            ]);
        } else {
            need.push("fmi2DoStep");
        }
        if self
            .parameters
            .iter()
            .any(|p| matches!(p.values, Values::I32(_)))
        {
            need.push("fmi2SetInteger");
        }
        if self
            .parameters
            .iter()
            .any(|p| matches!(p.values, Values::Bool(_)))
        {
            need.push("fmi2SetBoolean");
        }
        need
    }

    /// The FMI 3.0 functions.
    fn fmi3(&self) -> Vec<&'static str> {
        let mut need = vec![
            "fmi3FreeInstance",
            "fmi3EnterInitializationMode",
            "fmi3ExitInitializationMode",
            "fmi3Reset",
            "fmi3SetFloat64",
            "fmi3GetFloat64",
        ];
        if self.me() {
            need.extend([
                "fmi3InstantiateModelExchange",
                "fmi3UpdateDiscreteStates",
                "fmi3EnterContinuousTimeMode",
                "fmi3CompletedIntegratorStep",
                "fmi3SetTime",
                "fmi3SetContinuousStates",
                "fmi3GetContinuousStateDerivatives",
            ]);
        } else {
            need.extend(["fmi3InstantiateCoSimulation", "fmi3DoStep"]);
        }
        if self.set_in == SetIn::EventMode {
            need.push("fmi3EnterStepMode");
        }
        if !self.structural.is_empty() {
            need.extend(["fmi3EnterConfigurationMode", "fmi3ExitConfigurationMode"]);
        }
        for p in self.structural.iter().chain(self.parameters) {
            need.push(match p.values {
                Values::Real(_) => "fmi3SetFloat64",
                Values::I32(_) => "fmi3SetInt32",
                Values::I64(_) => "fmi3SetInt64",
                Values::U32(_) => "fmi3SetUInt32",
                Values::U64(_) => "fmi3SetUInt64",
                Values::Bool(_) => "fmi3SetBoolean",
            });
        }
        need
    }
}

/// The FMU's library for this machine, loaded, with every function `needs` names.
fn load_api(
    unpacked: &Unpacked,
    d: &Description,
    identifier: &str,
    needs: &Needs,
) -> Result<Api, FmuError> {
    let lib_path = unpacked
        .dir
        .join("binaries")
        .join(platform(d.version))
        .join(format!("{identifier}{}", std::env::consts::DLL_SUFFIX));
    if !lib_path.is_file() {
        let have: Vec<String> = std::fs::read_dir(unpacked.dir.join("binaries"))
            .map(|r| {
                r.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        return Err(FmuError::Unsupported(format!(
            "the FMU has no binary for this machine ({} missing; its binaries: {})",
            lib_path.display(),
            if have.is_empty() {
                "none".to_string()
            } else {
                have.join(", ")
            }
        )));
    }
    // SAFETY: loading a shared library runs its initialisers; an FMU is code the user chose to run
    let lib = Arc::new(
        unsafe { libloading::Library::new(&lib_path) }
            .map_err(|e| io("cannot load", &lib_path, e))?,
    );
    Ok(match d.version {
        Version::V2 => {
            let a = ffi::Fmi2::load(lib);
            check_missing(a.missing(&needs.fmi2()), &lib_path)?;
            Api::V2(a)
        }
        Version::V3 => {
            let a = ffi::Fmi3::load(lib);
            check_missing(a.missing(&needs.fmi3()), &lib_path)?;
            Api::V3(a)
        }
    })
}

/// The FMU's `resources` folder as FMI wants it named (FMI 2: a `file://` URI), if it has one.
fn resources(unpacked: &Unpacked, d: &Description) -> Result<Option<CString>, FmuError> {
    let res = unpacked.dir.join("resources");
    Ok(if res.is_dir() {
        let abs = std::fs::canonicalize(&res).map_err(|e| io("cannot resolve", &res, e))?;
        let s = abs.to_string_lossy();
        let s = match d.version {
            Version::V2 => format!("file://{s}/"),
            Version::V3 => format!("{s}/"),
        };
        Some(CString::new(s).map_err(|_| io("path with a NUL byte", &res, ""))?)
    } else {
        None
    })
}

fn check_missing(missing: Vec<String>, lib: &Path) -> Result<(), FmuError> {
    if missing.is_empty() {
        Ok(())
    } else {
        Err(FmuError::Unsupported(format!(
            "{} does not export {}",
            lib.display(),
            missing.join(", ")
        )))
    }
}

/// A `[parameters]` entry as the values to set.
fn setting(x: &Variable, v: &toml::Value, len: usize) -> Result<Setting, String> {
    let mut flat = Vec::new();
    flatten(v, &mut flat);
    if flat.len() != len {
        return Err(format!(
            "[parameters] {}: {} value(s) given, the variable has {len}",
            x.name,
            flat.len()
        ));
    }
    let bad = |what: &str| {
        format!(
            "[parameters] {}: {what} (the variable is {})",
            x.name, x.type_name
        )
    };
    let ints = || -> Result<Vec<i64>, String> {
        flat.iter()
            .map(|v| v.as_integer().ok_or_else(|| bad("an integer is needed")))
            .collect()
    };
    let values = match x.ty {
        VarType::Real => Values::Real(
            flat.iter()
                .map(|v| {
                    number(v)
                        .filter(|f| f.is_finite())
                        .ok_or_else(|| bad("a finite number is needed"))
                })
                .collect::<Result<_, _>>()?,
        ),
        VarType::Int32 => Values::I32(
            ints()?
                .into_iter()
                .map(|i| i32::try_from(i).map_err(|_| bad("out of the range of Int32")))
                .collect::<Result<_, _>>()?,
        ),
        VarType::Int64 => Values::I64(ints()?),
        VarType::UInt32 => Values::U32(
            ints()?
                .into_iter()
                .map(|i| u32::try_from(i).map_err(|_| bad("out of the range of UInt32")))
                .collect::<Result<_, _>>()?,
        ),
        VarType::UInt64 => Values::U64(
            ints()?
                .into_iter()
                .map(|i| u64::try_from(i).map_err(|_| bad("negative")))
                .collect::<Result<_, _>>()?,
        ),
        VarType::Bool => Values::Bool(
            flat.iter()
                .map(|v| v.as_bool().ok_or_else(|| bad("true or false is needed")))
                .collect::<Result<_, _>>()?,
        ),
        VarType::Other => {
            return Err(bad(
                "ddabs sets Float64, integer and Boolean variables only",
            ))
        }
    };
    Ok(Setting {
        name: x.name.clone(),
        vr: x.vr,
        values,
    })
}

/// One FMU instance with its log.
struct Instance {
    api: Arc<Api>,
    raw: *mut c_void,
    // boxed: the FMU keeps pointers to them
    log: Box<LogSink>,
    _callbacks: Option<Box<ffi::Callbacks2>>,
    fresh: bool,
    buf: Vec<f64>,
}

// SAFETY: an instance is used by one thread at a time (it is taken from the pool and given
// back); FMI instances are not bound to the thread that made them
unsafe impl Send for Instance {}

impl Drop for Instance {
    fn drop(&mut self) {
        // SAFETY: raw is a live instance of this library, freed once
        unsafe {
            match &*self.api {
                Api::V2(a) => {
                    if let Some(f) = a.free_instance {
                        f(self.raw)
                    }
                }
                Api::V3(a) => {
                    if let Some(f) = a.free_instance {
                        f(self.raw)
                    }
                }
            }
        }
    }
}

/// Calls an FMI function that must exist (checked when the FMU was opened).
/// `ok!(call)`: a call that failed (`false`) ends the sample with `Ok(false)` (the FMU
/// refused; the instance is discarded), an error ends it with the error.
macro_rules! ok {
    ($e:expr) => {
        if !$e {
            return Ok(false);
        }
    };
}

macro_rules! call {
    ($self:ident, $api:ident . $f:ident, $name:literal, $what:expr $(, $arg:expr)*) => {{
        let f = $api.$f.expect(concat!($name, " was checked when the FMU was opened"));
        // SAFETY: the instance is live, the arguments have the standard's types and lengths
        let s = unsafe { f($self.raw $(, $arg)*) };
        $self.check($name, s, || $what.to_string())?
    }};
}

impl Instance {
    fn new(f: &Fmu) -> Result<Instance, FmuError> {
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let name = CString::new(format!(
            "ddabs-{}",
            NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
        ))
        .expect("no NUL byte");
        let log = Box::<LogSink>::default();
        let env = &*log as *const LogSink as *mut c_void;
        let res = f
            .resources
            .as_ref()
            .map_or(std::ptr::null(), |c| c.as_ptr());
        let (raw, callbacks) = match &*f.api {
            Api::V2(a) => {
                let cb = Box::new(ffi::Callbacks2::new(&*log));
                let kind: c_int = match f.interface {
                    Interface::ModelExchange { .. } => 0,
                    Interface::CoSimulation => 1,
                };
                let inst = a.instantiate.expect("checked");
                // SAFETY: strings are NUL-terminated and outlive the call; cb outlives the instance
                let raw = unsafe {
                    inst(
                        name.as_ptr(),
                        kind,
                        f.token.as_ptr(),
                        if res.is_null() { f.token.as_ptr() } else { res },
                        &*cb,
                        0,
                        0,
                    )
                };
                (raw, Some(cb))
            }
            Api::V3(a) => {
                // SAFETY: as above; the log sink outlives the instance
                let raw = unsafe {
                    match f.interface {
                        Interface::ModelExchange { .. } => {
                            a.instantiate_model_exchange.expect("checked")(
                                name.as_ptr(),
                                f.token.as_ptr(),
                                res,
                                false,
                                false,
                                env,
                                ffi::LOGGER3,
                            )
                        }
                        Interface::CoSimulation => a.instantiate_co_simulation.expect("checked")(
                            name.as_ptr(),
                            f.token.as_ptr(),
                            res,
                            false,
                            false,
                            f.set_in == SetIn::EventMode,
                            false,
                            std::ptr::null(),
                            0,
                            env,
                            ffi::LOGGER3,
                            None,
                        ),
                    }
                };
                (raw, None)
            }
        };
        if raw.is_null() {
            let msgs = log.take();
            return Err(FmuError::Call {
                function: match f.version {
                    Version::V2 => "fmi2Instantiate",
                    Version::V3 => match f.interface {
                        Interface::CoSimulation => "fmi3InstantiateCoSimulation",
                        Interface::ModelExchange { .. } => "fmi3InstantiateModelExchange",
                    },
                },
                what: String::new(),
                status: "no instance",
                log: join_log(msgs),
            });
        }
        Ok(Instance {
            api: f.api.clone(),
            raw,
            log,
            _callbacks: callbacks,
            fresh: true,
            buf: Vec::new(),
        })
    }

    /// Ok(true) on OK and Warning, Ok(false) on Discard, an error otherwise (`what` names the
    /// variables concerned; it is built only for the error).
    fn check(
        &self,
        function: &'static str,
        s: Status,
        what: impl FnOnce() -> String,
    ) -> Result<bool, FmuError> {
        match s {
            0 | 1 => Ok(true),
            2 => Ok(false),
            _ => Err(FmuError::Call {
                function,
                what: {
                    let w = what();
                    if w.is_empty() {
                        w
                    } else {
                        format!(" of {w}")
                    }
                },
                status: status_name(s),
                log: join_log(self.log.take()),
            }),
        }
    }

    fn set_reals(&self, g: &Group, v: &[f64], what: &str) -> Result<bool, FmuError> {
        if g.vrs.is_empty() {
            return Ok(true);
        }
        let label = Label(what, g);
        Ok(match &*self.api {
            Api::V2(a) => call!(
                self,
                a.set_real,
                "fmi2SetReal",
                &label,
                g.vrs.as_ptr(),
                g.vrs.len(),
                v.as_ptr()
            ),
            Api::V3(a) => call!(
                self,
                a.set_float64,
                "fmi3SetFloat64",
                &label,
                g.vrs.as_ptr(),
                g.vrs.len(),
                v.as_ptr(),
                v.len()
            ),
        })
    }

    fn get_reals(&self, g: &Group, out: &mut [f64]) -> Result<bool, FmuError> {
        let label = Label("the state", g);
        Ok(match &*self.api {
            Api::V2(a) => call!(
                self,
                a.get_real,
                "fmi2GetReal",
                &label,
                g.vrs.as_ptr(),
                g.vrs.len(),
                out.as_mut_ptr()
            ),
            Api::V3(a) => call!(
                self,
                a.get_float64,
                "fmi3GetFloat64",
                &label,
                g.vrs.as_ptr(),
                g.vrs.len(),
                out.as_mut_ptr(),
                out.len()
            ),
        })
    }

    fn set(&self, s: &Setting) -> Result<bool, FmuError> {
        let vr = [s.vr];
        let what = format_args!("parameter {}", s.name);
        Ok(match (&*self.api, &s.values) {
            (Api::V2(a), Values::Real(v)) => call!(
                self,
                a.set_real,
                "fmi2SetReal",
                &what,
                vr.as_ptr(),
                1,
                v.as_ptr()
            ),
            (Api::V2(a), Values::I32(v)) => {
                let v: Vec<c_int> = v.iter().map(|&x| x as c_int).collect();
                call!(
                    self,
                    a.set_integer,
                    "fmi2SetInteger",
                    &what,
                    vr.as_ptr(),
                    1,
                    v.as_ptr()
                )
            }
            (Api::V2(a), Values::Bool(v)) => {
                let v: Vec<c_int> = v.iter().map(|&x| x as c_int).collect();
                call!(
                    self,
                    a.set_boolean,
                    "fmi2SetBoolean",
                    &what,
                    vr.as_ptr(),
                    1,
                    v.as_ptr()
                )
            }
            (Api::V2(_), _) => unreachable!("FMI 2 has no such type"),
            (Api::V3(a), Values::Real(v)) => call!(
                self,
                a.set_float64,
                "fmi3SetFloat64",
                &what,
                vr.as_ptr(),
                1,
                v.as_ptr(),
                v.len()
            ),
            (Api::V3(a), Values::I32(v)) => call!(
                self,
                a.set_int32,
                "fmi3SetInt32",
                &what,
                vr.as_ptr(),
                1,
                v.as_ptr(),
                v.len()
            ),
            (Api::V3(a), Values::I64(v)) => call!(
                self,
                a.set_int64,
                "fmi3SetInt64",
                &what,
                vr.as_ptr(),
                1,
                v.as_ptr(),
                v.len()
            ),
            (Api::V3(a), Values::U32(v)) => call!(
                self,
                a.set_uint32,
                "fmi3SetUInt32",
                &what,
                vr.as_ptr(),
                1,
                v.as_ptr(),
                v.len()
            ),
            (Api::V3(a), Values::U64(v)) => call!(
                self,
                a.set_uint64,
                "fmi3SetUInt64",
                &what,
                vr.as_ptr(),
                1,
                v.as_ptr(),
                v.len()
            ),
            (Api::V3(a), Values::Bool(v)) => call!(
                self,
                a.set_boolean,
                "fmi3SetBoolean",
                &what,
                vr.as_ptr(),
                1,
                v.as_ptr(),
                v.len()
            ),
        })
    }

    /// One sample from a fresh start: `tau = None` only initialises and checks that the state
    /// was taken (the probe when the FMU is opened). `Ok(false)`: the FMU discarded a call; the
    /// successor is NaN.
    fn sample(
        &mut self,
        f: &Fmu,
        tau: Option<f64>,
        x: &[f64],
        u: &[f64],
        w: &[f64],
        out: &mut [f64],
    ) -> Result<bool, FmuError> {
        let r = self.sample_inner(f, tau, x, u, w, out);
        if let Ok(false) = r {
            out.fill(f64::NAN);
        }
        r
    }

    fn sample_inner(
        &mut self,
        f: &Fmu,
        tau: Option<f64>,
        x: &[f64],
        u: &[f64],
        w: &[f64],
        out: &mut [f64],
    ) -> Result<bool, FmuError> {
        self.log.take();
        let fresh = std::mem::replace(&mut self.fresh, false);
        let mut buf = std::mem::take(&mut self.buf);
        let r = self.run_sample(f, fresh, tau, x, u, w, out, &mut buf);
        self.buf = buf;
        r
    }

    #[allow(clippy::too_many_arguments)]
    fn run_sample(
        &self,
        f: &Fmu,
        fresh: bool,
        tau: Option<f64>,
        x: &[f64],
        u: &[f64],
        w: &[f64],
        out: &mut [f64],
        buf: &mut Vec<f64>,
    ) -> Result<bool, FmuError> {
        ok!(self.initialise(f, fresh, x, u, w)?);
        match f.interface {
            Interface::CoSimulation => self.co_simulation_step(f, tau, x, out, buf),
            Interface::ModelExchange { steps } => {
                ok!(self.initial_events(tau)?);
                let Some(tau) = tau else {
                    ok!(self.derivatives(0.0, x, out)?);
                    return Ok(true);
                };
                self.rk4(steps, tau, x, out)
            }
        }
    }

    /// Reset (unless `fresh`), configuration (FMI 3's structural parameters), initialisation
    /// with the parameters, and the state (co-simulation, set in initialisation), input and
    /// disturbance set.
    fn initialise(
        &self,
        f: &Fmu,
        fresh: bool,
        x: &[f64],
        u: &[f64],
        w: &[f64],
    ) -> Result<bool, FmuError> {
        let api = &*self.api;
        if !fresh {
            match api {
                Api::V2(a) => ok!(call!(self, a.reset, "fmi2Reset", "")),
                Api::V3(a) => ok!(call!(self, a.reset, "fmi3Reset", "")),
            }
        }
        match api {
            Api::V2(a) => {
                ok!(call!(
                    self,
                    a.setup_experiment,
                    "fmi2SetupExperiment",
                    "",
                    0,
                    0.0,
                    0.0,
                    0,
                    0.0
                ));
                ok!(call!(
                    self,
                    a.enter_initialization_mode,
                    "fmi2EnterInitializationMode",
                    ""
                ));
            }
            Api::V3(a) => {
                if !f.structural.is_empty() {
                    ok!(call!(
                        self,
                        a.enter_configuration_mode,
                        "fmi3EnterConfigurationMode",
                        ""
                    ));
                    for s in &f.structural {
                        ok!(self.set(s)?);
                    }
                    ok!(call!(
                        self,
                        a.exit_configuration_mode,
                        "fmi3ExitConfigurationMode",
                        ""
                    ));
                }
                ok!(call!(
                    self,
                    a.enter_initialization_mode,
                    "fmi3EnterInitializationMode",
                    "",
                    false,
                    0.0,
                    0.0,
                    false,
                    0.0
                ));
            }
        }
        for s in &f.parameters {
            ok!(self.set(s)?);
        }
        let cs = f.interface == Interface::CoSimulation;
        if cs && f.set_in == SetIn::Initialization {
            ok!(self.set_reals(&f.state_set, x, "the state")?);
        }
        ok!(self.set_reals(&f.input, u, "the input")?);
        ok!(self.set_reals(&f.disturbance, w, "the disturbance")?);
        match api {
            Api::V2(a) => ok!(call!(
                self,
                a.exit_initialization_mode,
                "fmi2ExitInitializationMode",
                ""
            )),
            Api::V3(a) => ok!(call!(
                self,
                a.exit_initialization_mode,
                "fmi3ExitInitializationMode",
                ""
            )),
        }
        Ok(true)
    }

    /// Co-simulation: the state set in event mode if so mapped, read back and compared with what
    /// was set, then one `doStep` of τ (none when `tau` is `None`: the probe) and the state read.
    fn co_simulation_step(
        &self,
        f: &Fmu,
        tau: Option<f64>,
        x: &[f64],
        out: &mut [f64],
        buf: &mut Vec<f64>,
    ) -> Result<bool, FmuError> {
        let api = &*self.api;
        if f.set_in == SetIn::EventMode {
            ok!(self.set_reals(&f.state_set, x, "the state")?);
            if let Api::V3(a) = api {
                ok!(call!(self, a.enter_step_mode, "fmi3EnterStepMode", ""));
            }
        }
        buf.resize(f.state_read.len, 0.0);
        ok!(self.get_reals(&f.state_read, buf)?);
        if buf.iter().zip(x).any(|(a, b)| a.to_bits() != b.to_bits()) {
            return Err(FmuError::StateNotTaken {
                set: f.state_set.label(),
                read: f.state_read.label(),
                given: x.to_vec(),
                got: buf.clone(),
            });
        }
        let Some(tau) = tau else { return Ok(true) };
        match api {
            Api::V2(a) => ok!(call!(self, a.do_step, "fmi2DoStep", "", 0.0, tau, 1)),
            Api::V3(a) => {
                let (mut event, mut terminate, mut early, mut last) = (false, false, false, 0.0);
                ok!(call!(
                    self,
                    a.do_step,
                    "fmi3DoStep",
                    "",
                    0.0,
                    tau,
                    true,
                    &mut event,
                    &mut terminate,
                    &mut early,
                    &mut last
                ));
                if event || terminate || early {
                    return Err(FmuError::Unsupported(format!(
                        "fmi3DoStep of {tau} ended at {last} asking for {}: the adapter steps tau at once without events",
                        if terminate { "the end of the simulation" } else if event { "event handling" } else { "an early return" }
                    )));
                }
            }
        }
        ok!(self.get_reals(&f.state_read, out)?);
        Ok(true)
    }

    /// Model exchange: the event iteration at the start (a time event within τ refused), then
    /// continuous time mode.
    fn initial_events(&self, tau: Option<f64>) -> Result<bool, FmuError> {
        let api = &*self.api;
        // event iteration at the start, then continuous time only
        for _ in 0..=100 {
            let (need, terminate, next_defined, next) = match api {
                Api::V2(a) => {
                    let mut e = ffi::EventInfo2::default();
                    ok!(call!(
                        self,
                        a.new_discrete_states,
                        "fmi2NewDiscreteStates",
                        "",
                        &mut e
                    ));
                    (
                        e.new_discrete_states_needed != 0,
                        e.terminate_simulation != 0,
                        e.next_event_time_defined != 0,
                        e.next_event_time,
                    )
                }
                Api::V3(a) => {
                    let (mut need, mut term, mut nom, mut val, mut def, mut next) =
                        (false, false, false, false, false, 0.0);
                    ok!(call!(
                        self,
                        a.update_discrete_states,
                        "fmi3UpdateDiscreteStates",
                        "",
                        &mut need,
                        &mut term,
                        &mut nom,
                        &mut val,
                        &mut def,
                        &mut next
                    ));
                    (need, term, def, next)
                }
            };
            if terminate {
                return Err(FmuError::Unsupported(
                    "the FMU asked to terminate during its initial event iteration".into(),
                ));
            }
            if next_defined && tau.is_some_and(|t| next <= t) {
                return Err(FmuError::Unsupported(format!(
                    "the FMU has a time event at {next}, within tau: the adapter's RK4 does not handle events; serve its co-simulation interface"
                )));
            }
            if !need {
                break;
            }
        }
        match api {
            Api::V2(a) => ok!(call!(
                self,
                a.enter_continuous_time_mode,
                "fmi2EnterContinuousTimeMode",
                ""
            )),
            Api::V3(a) => ok!(call!(
                self,
                a.enter_continuous_time_mode,
                "fmi3EnterContinuousTimeMode",
                ""
            )),
        }
        Ok(true)
    }

    /// Model exchange: the adapter's RK4 over τ in `steps` steps from `x`, each step completed.
    fn rk4(&self, steps: usize, tau: f64, x: &[f64], out: &mut [f64]) -> Result<bool, FmuError> {
        let n = x.len();
        let h = tau / steps as f64;
        let mut s = x.to_vec();
        let (mut k1, mut k2, mut k3, mut k4) =
            (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let mut t = vec![0.0; n];
        for step in 0..steps {
            let t0 = step as f64 * h;
            ok!(self.derivatives(t0, &s, &mut k1)?);
            for i in 0..n {
                t[i] = s[i] + 0.5 * h * k1[i];
            }
            ok!(self.derivatives(t0 + 0.5 * h, &t, &mut k2)?);
            for i in 0..n {
                t[i] = s[i] + 0.5 * h * k2[i];
            }
            ok!(self.derivatives(t0 + 0.5 * h, &t, &mut k3)?);
            for i in 0..n {
                t[i] = s[i] + h * k3[i];
            }
            ok!(self.derivatives(t0 + h, &t, &mut k4)?);
            for i in 0..n {
                s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
            ok!(self.completed(t0 + h, &s)?);
        }
        out.copy_from_slice(&s);
        Ok(true)
    }

    /// `dx = f(t, x)` under model exchange.
    fn derivatives(&self, time: f64, x: &[f64], dx: &mut [f64]) -> Result<bool, FmuError> {
        match &*self.api {
            Api::V2(a) => {
                if !call!(self, a.set_time, "fmi2SetTime", "", time) {
                    return Ok(false);
                }
                if !call!(
                    self,
                    a.set_continuous_states,
                    "fmi2SetContinuousStates",
                    "",
                    x.as_ptr(),
                    x.len()
                ) {
                    return Ok(false);
                }
                Ok(call!(
                    self,
                    a.get_derivatives,
                    "fmi2GetDerivatives",
                    "",
                    dx.as_mut_ptr(),
                    dx.len()
                ))
            }
            Api::V3(a) => {
                if !call!(self, a.set_time, "fmi3SetTime", "", time) {
                    return Ok(false);
                }
                if !call!(
                    self,
                    a.set_continuous_states,
                    "fmi3SetContinuousStates",
                    "",
                    x.as_ptr(),
                    x.len()
                ) {
                    return Ok(false);
                }
                Ok(call!(
                    self,
                    a.get_continuous_state_derivatives,
                    "fmi3GetContinuousStateDerivatives",
                    "",
                    dx.as_mut_ptr(),
                    dx.len()
                ))
            }
        }
    }

    /// Tells the FMU an integrator step ended at `time` in `x`; an event it asks for is an error.
    fn completed(&self, time: f64, x: &[f64]) -> Result<bool, FmuError> {
        let (event, terminate) = match &*self.api {
            Api::V2(a) => {
                if !call!(self, a.set_time, "fmi2SetTime", "", time)
                    || !call!(
                        self,
                        a.set_continuous_states,
                        "fmi2SetContinuousStates",
                        "",
                        x.as_ptr(),
                        x.len()
                    )
                {
                    return Ok(false);
                }
                let (mut e, mut t) = (0, 0);
                if !call!(
                    self,
                    a.completed_integrator_step,
                    "fmi2CompletedIntegratorStep",
                    "",
                    1,
                    &mut e,
                    &mut t
                ) {
                    return Ok(false);
                }
                (e != 0, t != 0)
            }
            Api::V3(a) => {
                if !call!(self, a.set_time, "fmi3SetTime", "", time)
                    || !call!(
                        self,
                        a.set_continuous_states,
                        "fmi3SetContinuousStates",
                        "",
                        x.as_ptr(),
                        x.len()
                    )
                {
                    return Ok(false);
                }
                let (mut e, mut t) = (false, false);
                if !call!(
                    self,
                    a.completed_integrator_step,
                    "fmi3CompletedIntegratorStep",
                    "",
                    true,
                    &mut e,
                    &mut t
                ) {
                    return Ok(false);
                }
                (e, t)
            }
        };
        if event || terminate {
            return Err(FmuError::Unsupported(format!(
                "at t = {time} the FMU asked for {}: the adapter's RK4 does not handle events; serve its co-simulation interface",
                if terminate { "the end of the simulation" } else { "an event" }
            )));
        }
        Ok(true)
    }
}

/// "the state x, y" for an error message, built only when one is.
struct Label<'a>(&'a str, &'a Group);

impl std::fmt::Display for Label<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}", self.0, self.1.label())
    }
}

fn join_log(msgs: Vec<String>) -> String {
    if msgs.is_empty() {
        String::new()
    } else {
        format!(": {}", msgs.join("; "))
    }
}

/// An FMU served at one τ: the [`Simulator`] of an [`Fmu`].
pub struct FmuSimulator {
    fmu: Arc<Fmu>,
    tau: f64,
}

impl FmuSimulator {
    /// The FMU stepped by `tau`.
    pub fn new(fmu: Arc<Fmu>, tau: f64) -> Result<FmuSimulator, SimError> {
        if !(tau.is_finite() && tau > 0.0) {
            return Err(SimError::Config(format!("tau must be positive, got {tau}")));
        }
        Ok(FmuSimulator { fmu, tau })
    }
}

impl Simulator for FmuSimulator {
    fn info(&self) -> SystemInfo {
        let (n, m, nw) = self.fmu.dims();
        SystemInfo {
            name: self.fmu.name.clone(),
            state_dim: n,
            input_dim: m,
            dist_dim: nw,
            tau: self.tau,
        }
    }

    fn simulate(
        &self,
        xs: &[f64],
        us: &[f64],
        ws: &[f64],
        out: &mut [f64],
    ) -> Result<(), SimError> {
        let info = self.info();
        let k = crate::check_batch(&info, xs, us, ws, out)?;
        let (n, m, nw) = (info.state_dim, info.input_dim, info.dist_dim);
        if k == 0 {
            return Ok(());
        }
        let f = &self.fmu;
        let mut inst = f.instance()?;
        for i in 0..k {
            let r = inst.sample(
                f,
                Some(self.tau),
                &xs[i * n..(i + 1) * n],
                &us[i * m..(i + 1) * m],
                &ws[i * nw..(i + 1) * nw],
                &mut out[i * n..(i + 1) * n],
            );
            match r {
                Err(e) => {
                    f.discard(inst);
                    return Err(e.into());
                }
                Ok(false) => f.note_discard(&xs[i * n..(i + 1) * n]),
                Ok(true) => {}
            }
        }
        f.give_back(inst);
        Ok(())
    }

    fn step(&self, x: &[f64], u: &[f64], w: &[f64], out: &mut [f64]) {
        if self.simulate(x, u, w, out).is_err() {
            out.fill(f64::NAN);
        }
    }
}
