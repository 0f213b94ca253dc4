//! Helpers shared by the coordinator's integration tests.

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
