//! Helpers shared by the coordinator's integration tests.

// each test binary uses some of these helpers
#![allow(dead_code)]

pub mod net;

use std::path::{Path, PathBuf};

/// A scratch folder, removed when the test passes (kept after a failure, to look at).
pub struct Tmp(pub PathBuf);

impl std::ops::Deref for Tmp {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Tmp {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Tmp {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A fresh scratch folder `ddabs-<suite>-<name>-<pid>` in the temporary directory.
pub fn scratch(suite: &str, name: &str) -> Tmp {
    let d = std::env::temp_dir().join(format!("ddabs-{suite}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Tmp(d)
}

/// A run's `summary.json`.
pub fn summary(dir: &Path) -> serde_json::Value {
    let p = dir.join("summary.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

/// The Python packages the interoperability tests need, pinned (the Zenoh package has the
/// crate's version).
pub const PYTHON_PACKAGES: &[&str] = &["eclipse-zenoh==1.10.2", "mcap", "fmpy==0.3.32", "numpy"];

/// A Python 3 interpreter with [`PYTHON_PACKAGES`]: `DDABS_PYTHON` if set, else `python3` when it
/// has them, else a virtual environment that the tests make once and keep in the target folder
/// (`pip install` from the package index; later runs reuse it). Panics at once, with the install
/// line and pip's output, when none can be had — never after a long wait.
pub fn python() -> PathBuf {
    static PY: std::sync::OnceLock<Result<PathBuf, String>> = std::sync::OnceLock::new();
    PY.get_or_init(find_python)
        .clone()
        .unwrap_or_else(|e| panic!("{e}"))
}

fn has_packages(py: &Path) -> bool {
    let check = "import importlib.metadata as m, sys\n\
                 ok = m.version('eclipse-zenoh') == '1.10.2' and m.version('mcap')\n\
                 ok = ok and m.version('fmpy') == '0.3.32'\n\
                 import zenoh, mcap, fmpy, numpy\n\
                 sys.exit(0 if ok else 1)\n";
    std::process::Command::new(py)
        .args(["-c", check])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

fn find_python() -> Result<PathBuf, String> {
    let install = format!("python3 -m pip install {}", PYTHON_PACKAGES.join(" "));
    if let Some(p) = std::env::var_os("DDABS_PYTHON") {
        let p = PathBuf::from(p);
        return if has_packages(&p) {
            Ok(p)
        } else {
            Err(format!(
                "DDABS_PYTHON={} lacks the packages the interoperability tests need: {install}",
                p.display()
            ))
        };
    }
    let system = PathBuf::from("python3");
    if has_packages(&system) {
        return Ok(system);
    }
    // one virtual environment per target folder, made under a lock (tests run in parallel)
    let base = Path::new(env!("CARGO_TARGET_TMPDIR")).join("ddabs-python");
    std::fs::create_dir_all(&base).map_err(|e| format!("{}: {e}", base.display()))?;
    let lock = std::fs::File::create(base.join("lock")).map_err(|e| e.to_string())?;
    let _guard = FileLock::exclusive(&lock);
    let venv = base.join("venv");
    let py = venv.join("bin").join("python3");
    if has_packages(&py) {
        return Ok(py);
    }
    let run = |cmd: &mut std::process::Command| -> Result<(), String> {
        let o = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
        if o.status.success() {
            Ok(())
        } else {
            Err(format!(
                "{cmd:?} failed:\n{}{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            ))
        }
    };
    let made = run(std::process::Command::new("python3")
        .args(["-m", "venv", "--clear"])
        .arg(&venv))
    .and_then(|_| {
        run(std::process::Command::new(&py)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
            ])
            .args(PYTHON_PACKAGES))
    });
    match made {
        Ok(()) if has_packages(&py) => Ok(py),
        Ok(()) => Err(format!("{} still lacks the packages after pip: {install}", venv.display())),
        Err(e) => Err(format!(
            "the interoperability tests need Python 3 with {}; making a virtual environment for them in {} \
             failed (install them yourself with `{install}`, or point DDABS_PYTHON at a Python that has them):\n{e}",
            PYTHON_PACKAGES.join(" "),
            venv.display()
        )),
    }
}

/// An exclusive `flock` on a file, released on drop.
struct FileLock<'a>(&'a std::fs::File);

impl<'a> FileLock<'a> {
    fn exclusive(f: &'a std::fs::File) -> Self {
        use std::os::fd::AsRawFd;
        // SAFETY: a valid open file descriptor; flock has no memory effects.
        unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) };
        FileLock(f)
    }
}

impl Drop for FileLock<'_> {
    fn drop(&mut self) {
        use std::os::fd::AsRawFd;
        // SAFETY: as above.
        unsafe { libc::flock(self.0.as_raw_fd(), libc::LOCK_UN) };
    }
}
