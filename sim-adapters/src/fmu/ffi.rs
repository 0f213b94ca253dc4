//! The few FMI 2.0 and FMI 3.0 functions the adapter calls, looked up in an FMU's shared library
//! with `libloading`. The signatures follow the standard's headers (`fmi2FunctionTypes.h`,
//! `fmi3FunctionTypes.h`; copies in `sim-adapters/reference-fmus/include/`).
//!
//! Written by hand rather than with the `fmi` crate: its `fmi-sys` runs bindgen at build time,
//! which needs libclang (not on a fresh machine, and not installable by `cargo` alone), and ddabs
//! needs about twenty functions of the two standards.
//!
//! Nothing here is safe to call with a wrong instance pointer; [`super::instance`] owns every
//! instance and calls these only in the order the standard's state machines allow.

use libloading::Library;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::sync::Mutex;

/// `fmi2Status` / `fmi3Status` (C enums: OK, Warning, Discard, Error, Fatal, and FMI 2's Pending).
pub type Status = c_int;

/// The name of a status, as the standard spells it.
pub fn status_name(s: Status) -> &'static str {
    match s {
        0 => "OK",
        1 => "Warning",
        2 => "Discard",
        3 => "Error",
        4 => "Fatal",
        5 => "Pending",
        _ => "an unknown status",
    }
}

/// Messages an instance's FMU logged (through the logger callback), kept for error messages.
#[derive(Default)]
pub struct LogSink {
    messages: Mutex<Vec<String>>,
}

/// Messages kept per instance (the oldest are dropped).
const KEPT_MESSAGES: usize = 16;

impl LogSink {
    fn push(&self, status: Status, category: *const c_char, message: *const c_char) {
        let text = |p: *const c_char| {
            if p.is_null() {
                String::new()
            } else {
                // SAFETY: the FMU passes NUL-terminated strings valid for the call
                unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
            }
        };
        let line = format!(
            "[{} {}] {}",
            status_name(status),
            text(category),
            text(message)
        );
        let mut g = self.messages.lock().unwrap_or_else(|p| p.into_inner());
        if g.len() >= KEPT_MESSAGES {
            g.remove(0);
        }
        g.push(line);
    }

    /// Takes the messages logged since the last call.
    pub fn take(&self) -> Vec<String> {
        std::mem::take(&mut *self.messages.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

extern "C" {
    /// FMI 2's variadic logger (src/fmu/logger2.c): formats `message` with its printf arguments
    /// and passes the text to [`ddabs_fmi2_log_formatted`].
    fn ddabs_fmi2_logger(
        env: *mut c_void,
        instance: *const c_char,
        status: Status,
        category: *const c_char,
        message: *const c_char,
        ...
    );
}

/// Where the C logger hands a formatted FMI 2 message: the instance's [`LogSink`].
///
/// # Safety
/// `env` is null or the `LogSink` the instance was created with; the strings are NUL-terminated
/// (or null) and valid for the call.
#[no_mangle]
pub unsafe extern "C" fn ddabs_fmi2_log_formatted(
    env: *mut c_void,
    status: Status,
    category: *const c_char,
    message: *const c_char,
) {
    if !env.is_null() {
        // SAFETY: env is the LogSink the instance was created with and outlives it
        unsafe { &*(env as *const LogSink) }.push(status, category, message);
    }
}

unsafe extern "C" fn log3(
    env: *mut c_void,
    status: Status,
    category: *const c_char,
    message: *const c_char,
) {
    if !env.is_null() {
        // SAFETY: as in log2
        unsafe { &*(env as *const LogSink) }.push(status, category, message);
    }
}

extern "C" {
    fn calloc(n: usize, size: usize) -> *mut c_void;
    fn free(p: *mut c_void);
}

unsafe extern "C" fn alloc2(n: usize, size: usize) -> *mut c_void {
    // SAFETY: libc's calloc
    unsafe { calloc(n, size) }
}

unsafe extern "C" fn free2(p: *mut c_void) {
    // SAFETY: p came from alloc2 (or is null)
    unsafe { free(p) }
}

/// The variadic logger type of `fmi2CallbackFunctions`.
pub type Logger2 =
    unsafe extern "C" fn(*mut c_void, *const c_char, Status, *const c_char, *const c_char, ...);

/// `fmi2CallbackFunctions`.
#[repr(C)]
pub struct Callbacks2 {
    logger: Logger2,
    allocate_memory: unsafe extern "C" fn(usize, usize) -> *mut c_void,
    free_memory: unsafe extern "C" fn(*mut c_void),
    step_finished: Option<unsafe extern "C" fn(*mut c_void, Status)>,
    component_environment: *mut c_void,
}

impl Callbacks2 {
    /// The callbacks of one instance, logging into `sink`.
    pub fn new(sink: *const LogSink) -> Callbacks2 {
        let logger: Logger2 = ddabs_fmi2_logger;
        Callbacks2 {
            logger,
            allocate_memory: alloc2,
            free_memory: free2,
            step_finished: None,
            component_environment: sink as *mut c_void,
        }
    }
}

/// FMI 3's log callback.
pub type Logger3 = unsafe extern "C" fn(*mut c_void, Status, *const c_char, *const c_char);

/// The FMI 3 logger.
pub const LOGGER3: Logger3 = log3;

/// `fmi2EventInfo`.
#[repr(C)]
#[derive(Default)]
pub struct EventInfo2 {
    /// newDiscreteStatesNeeded
    pub new_discrete_states_needed: c_int,
    /// terminateSimulation
    pub terminate_simulation: c_int,
    /// nominalsOfContinuousStatesChanged
    pub nominals_changed: c_int,
    /// valuesOfContinuousStatesChanged
    pub values_changed: c_int,
    /// nextEventTimeDefined
    pub next_event_time_defined: c_int,
    /// nextEventTime
    pub next_event_time: f64,
}

type Ptr = *mut c_void;
type Vr = u32;

macro_rules! api {
    ($(#[$m:meta])* $name:ident { $($field:ident : $sym:literal => fn($($arg:ty),*) $(-> $ret:ty)?;)* }) => {
        $(#[$m])*
        #[allow(missing_docs)]
        pub struct $name {
            _lib: std::sync::Arc<Library>,
            $(pub $field: Option<unsafe extern "C" fn($($arg),*) $(-> $ret)?>,)*
        }

        impl $name {
            /// Looks every function up (a missing one is `None`; the caller says which it needs).
            pub fn load(lib: std::sync::Arc<Library>) -> $name {
                $name {
                    $($field: {
                        // SAFETY: the symbol, if present, has the standard's signature; the
                        // library is kept alive by `_lib` as long as the pointer is
                        unsafe { lib.get::<unsafe extern "C" fn($($arg),*) $(-> $ret)?>($sym) }
                            .ok()
                            .map(|s| *s)
                    },)*
                    _lib: lib,
                }
            }

            /// The name of every function that `needed` lists but the library lacks.
            pub fn missing(&self, needed: &[&str]) -> Vec<String> {
                let mut out = Vec::new();
                $(
                    let name = std::str::from_utf8(&$sym[..$sym.len() - 1]).unwrap_or("?");
                    if self.$field.is_none() && needed.contains(&name) {
                        out.push(name.to_string());
                    }
                )*
                out
            }
        }
    };
}

api! {
    /// The FMI 2.0 functions ddabs calls.
    Fmi2 {
        instantiate: b"fmi2Instantiate\0" => fn(*const c_char, c_int, *const c_char, *const c_char, *const Callbacks2, c_int, c_int) -> Ptr;
        free_instance: b"fmi2FreeInstance\0" => fn(Ptr);
        setup_experiment: b"fmi2SetupExperiment\0" => fn(Ptr, c_int, f64, f64, c_int, f64) -> Status;
        enter_initialization_mode: b"fmi2EnterInitializationMode\0" => fn(Ptr) -> Status;
        exit_initialization_mode: b"fmi2ExitInitializationMode\0" => fn(Ptr) -> Status;
        reset: b"fmi2Reset\0" => fn(Ptr) -> Status;
        set_real: b"fmi2SetReal\0" => fn(Ptr, *const Vr, usize, *const f64) -> Status;
        get_real: b"fmi2GetReal\0" => fn(Ptr, *const Vr, usize, *mut f64) -> Status;
        set_integer: b"fmi2SetInteger\0" => fn(Ptr, *const Vr, usize, *const c_int) -> Status;
        set_boolean: b"fmi2SetBoolean\0" => fn(Ptr, *const Vr, usize, *const c_int) -> Status;
        do_step: b"fmi2DoStep\0" => fn(Ptr, f64, f64, c_int) -> Status;
        new_discrete_states: b"fmi2NewDiscreteStates\0" => fn(Ptr, *mut EventInfo2) -> Status;
        enter_continuous_time_mode: b"fmi2EnterContinuousTimeMode\0" => fn(Ptr) -> Status;
        completed_integrator_step: b"fmi2CompletedIntegratorStep\0" => fn(Ptr, c_int, *mut c_int, *mut c_int) -> Status;
        set_time: b"fmi2SetTime\0" => fn(Ptr, f64) -> Status;
        set_continuous_states: b"fmi2SetContinuousStates\0" => fn(Ptr, *const f64, usize) -> Status;
        get_derivatives: b"fmi2GetDerivatives\0" => fn(Ptr, *mut f64, usize) -> Status;
    }
}

api! {
    /// The FMI 3.0 functions ddabs calls.
    Fmi3 {
        instantiate_model_exchange: b"fmi3InstantiateModelExchange\0" => fn(*const c_char, *const c_char, *const c_char, bool, bool, Ptr, Logger3) -> Ptr;
        instantiate_co_simulation: b"fmi3InstantiateCoSimulation\0" => fn(*const c_char, *const c_char, *const c_char, bool, bool, bool, bool, *const Vr, usize, Ptr, Logger3, Option<unsafe extern "C" fn()>) -> Ptr;
        free_instance: b"fmi3FreeInstance\0" => fn(Ptr);
        enter_initialization_mode: b"fmi3EnterInitializationMode\0" => fn(Ptr, bool, f64, f64, bool, f64) -> Status;
        exit_initialization_mode: b"fmi3ExitInitializationMode\0" => fn(Ptr) -> Status;
        enter_configuration_mode: b"fmi3EnterConfigurationMode\0" => fn(Ptr) -> Status;
        exit_configuration_mode: b"fmi3ExitConfigurationMode\0" => fn(Ptr) -> Status;
        reset: b"fmi3Reset\0" => fn(Ptr) -> Status;
        set_float64: b"fmi3SetFloat64\0" => fn(Ptr, *const Vr, usize, *const f64, usize) -> Status;
        get_float64: b"fmi3GetFloat64\0" => fn(Ptr, *const Vr, usize, *mut f64, usize) -> Status;
        set_int32: b"fmi3SetInt32\0" => fn(Ptr, *const Vr, usize, *const i32, usize) -> Status;
        set_int64: b"fmi3SetInt64\0" => fn(Ptr, *const Vr, usize, *const i64, usize) -> Status;
        set_uint32: b"fmi3SetUInt32\0" => fn(Ptr, *const Vr, usize, *const u32, usize) -> Status;
        set_uint64: b"fmi3SetUInt64\0" => fn(Ptr, *const Vr, usize, *const u64, usize) -> Status;
        set_boolean: b"fmi3SetBoolean\0" => fn(Ptr, *const Vr, usize, *const bool, usize) -> Status;
        enter_step_mode: b"fmi3EnterStepMode\0" => fn(Ptr) -> Status;
        do_step: b"fmi3DoStep\0" => fn(Ptr, f64, f64, bool, *mut bool, *mut bool, *mut bool, *mut f64) -> Status;
        update_discrete_states: b"fmi3UpdateDiscreteStates\0" => fn(Ptr, *mut bool, *mut bool, *mut bool, *mut bool, *mut bool, *mut f64) -> Status;
        enter_continuous_time_mode: b"fmi3EnterContinuousTimeMode\0" => fn(Ptr) -> Status;
        completed_integrator_step: b"fmi3CompletedIntegratorStep\0" => fn(Ptr, bool, *mut bool, *mut bool) -> Status;
        set_time: b"fmi3SetTime\0" => fn(Ptr, f64) -> Status;
        set_continuous_states: b"fmi3SetContinuousStates\0" => fn(Ptr, *const f64, usize) -> Status;
        get_continuous_state_derivatives: b"fmi3GetContinuousStateDerivatives\0" => fn(Ptr, *mut f64, usize) -> Status;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An FMI 2 log message with printf arguments reaches the sink formatted, as an FMU calls the
    /// logger (through the callbacks' function pointer, with variadic arguments).
    #[test]
    fn fmi2_log_messages_are_shown_with_their_arguments() {
        let sink = LogSink::default();
        let cb = Callbacks2::new(&sink);
        // SAFETY: the callbacks' logger with NUL-terminated strings and arguments of the types
        // the format names
        unsafe {
            (cb.logger)(
                cb.component_environment,
                c"inst".as_ptr(),
                1,
                c"logStatusWarning".as_ptr(),
                c"h = %g at t = %.3f, %d steps, %s".as_ptr(),
                0.125f64,
                2.5f64,
                7 as c_int,
                c"rejected".as_ptr(),
            );
            (cb.logger)(
                cb.component_environment,
                c"inst".as_ptr(),
                0,
                c"logAll".as_ptr(),
                std::ptr::null(),
            );
        }
        assert_eq!(
            sink.take(),
            [
                "[Warning logStatusWarning] h = 0.125 at t = 2.500, 7 steps, rejected",
                "[OK logAll] "
            ]
        );
    }
}
