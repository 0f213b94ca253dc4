//! The terminal of the `ddabs` binary: the progress bars of `ddabs_method::progress`, and the
//! log subscriber that writes around them.

use ddabs_method::progress;
pub use ddabs_method::progress::*;
use std::io::Write;

/// The Zenoh module whose session-close noise is silenced (see [`init_logging`]).
const QUIET_TOKEN_LOG: &str = "zenoh::net::routing::hat::client::token";

/// Installs the `tracing` subscriber of the `ddabs` binary: `RUST_LOG` (default `info`, Zenoh's
/// own logs from `warn`), to stderr, written around the progress bars.
pub fn init_logging() {
    let given = std::env::var("RUST_LOG").unwrap_or_default();
    let mut filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,zenoh=warn,zenoh_transport=warn,zenoh_link_tcp=warn".into());
    // Zenoh's client routing logs `ERROR Unknown token id=…` whenever a session closes while a
    // liveliness token's undeclaration is in flight (every bus run, at its end): upstream noise,
    // not an error of the run. Off unless RUST_LOG names that module itself.
    if !given.contains(QUIET_TOKEN_LOG) {
        if let Ok(d) = format!("{QUIET_TOKEN_LOG}=off").parse() {
            filter = filter.add_directive(d);
        }
    }
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(colour())
        .with_writer(|| LogWriter)
        .init();
}

/// Writes a formatted log event to stderr with the bars suspended (the formatter hands over one
/// whole event per `write`).
struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        progress::suspend(|| std::io::stderr().write_all(buf))?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}
