//! What the machine a run is planned on offers, read once by the caller and handed to the
//! plan, which stays a pure function of its inputs (it reads no file).

/// The machine's resources the plan checks a run against.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Host {
    /// Total memory in bytes (`None`: unknown, nothing is refused for memory).
    pub memory_bytes: Option<f64>,
}

impl Host {
    /// This machine: `MemTotal` of `/proc/meminfo` (Linux; unknown elsewhere).
    pub fn this_machine() -> Host {
        let memory_bytes = std::fs::read_to_string("/proc/meminfo").ok().and_then(|m| {
            m.lines()
                .find(|l| l.starts_with("MemTotal:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
                .map(|kib| kib * 1024.0)
        });
        Host { memory_bytes }
    }
}
