//! Builds the FMI standard's Reference FMUs (`sim-adapters/reference-fmus/`, 2-Clause BSD) with
//! the C compiler: for tests, examples and benchmarks, and for users who want an FMU to try
//! (`ddabs reference-fmu`). The sources are compiled into ddabs, so no checkout is needed.

use super::desc::Version;
use super::FmuError;
use std::io::Write;
use std::path::{Path, PathBuf};

macro_rules! src {
    ($($p:literal),* $(,)?) => {
        &[$(($p, include_str!(concat!("../../reference-fmus/", $p)))),*]
    };
}

/// Source files: (path, text).
type Files = &'static [(&'static str, &'static str)];

/// The shared sources.
const COMMON: Files = src![
    "LICENSE.txt",
    "include/cosimulation.h",
    "include/fmi2FunctionTypes.h",
    "include/fmi2Functions.h",
    "include/fmi2TypesPlatform.h",
    "include/fmi3FunctionTypes.h",
    "include/fmi3Functions.h",
    "include/fmi3PlatformTypes.h",
    "include/model.h",
    "src/cosimulation.c",
    "src/fmi2Functions.c",
    "src/fmi3Functions.c",
];

/// Each model's sources: (model, files, FMI 2 description if any).
const MODELS: &[(&str, Files, bool)] = &[
    (
        "StateSpace",
        src![
            "StateSpace/config.h",
            "StateSpace/model.c",
            "StateSpace/FMI3.xml"
        ],
        false,
    ),
    (
        "VanDerPol",
        src![
            "VanDerPol/config.h",
            "VanDerPol/model.c",
            "VanDerPol/FMI2.xml",
            "VanDerPol/FMI3.xml"
        ],
        true,
    ),
    (
        "Dahlquist",
        src![
            "Dahlquist/config.h",
            "Dahlquist/model.c",
            "Dahlquist/FMI2.xml",
            "Dahlquist/FMI3.xml"
        ],
        true,
    ),
    (
        "BouncingBall",
        src![
            "BouncingBall/config.h",
            "BouncingBall/model.c",
            "BouncingBall/FMI2.xml",
            "BouncingBall/FMI3.xml"
        ],
        true,
    ),
];

/// The Reference FMUs that can be built, with the FMI versions of each.
pub fn models() -> Vec<(&'static str, Vec<Version>)> {
    MODELS
        .iter()
        .map(|(m, _, v2)| {
            let mut v = vec![Version::V3];
            if *v2 {
                v.insert(0, Version::V2);
            }
            (*m, v)
        })
        .collect()
}

fn io(what: &str, p: &Path, e: impl std::fmt::Display) -> FmuError {
    FmuError::Io(format!("{what} {}: {e}", p.display()))
}

/// Builds Reference FMU `model` for `version` into the archive `out` (a `.fmu` file), compiling
/// in a folder next to it that is removed afterwards. `cc` (or `$CC`) must be on `PATH`.
pub fn reference_fmu(model: &str, version: Version, out: &Path) -> Result<PathBuf, FmuError> {
    let (name, files, v2) = MODELS
        .iter()
        .find(|(m, _, _)| m.eq_ignore_ascii_case(model))
        .ok_or_else(|| {
            FmuError::Unsupported(format!(
                "no Reference FMU {model:?} (there are {})",
                MODELS.iter().map(|m| m.0).collect::<Vec<_>>().join(", ")
            ))
        })?;
    if version == Version::V2 && !v2 {
        return Err(FmuError::Unsupported(format!(
            "the Reference FMU {name} exists for FMI 3.0 only"
        )));
    }
    // absolute: the compiler runs in the sources' folder
    let out = &std::path::absolute(out).map_err(|e| io("cannot resolve", out, e))?;
    let work = out.with_extension(format!("build-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work);
    let result = build_in(name, files, version, &work, out);
    let _ = std::fs::remove_dir_all(&work);
    result.map(|()| out.to_path_buf())
}

fn build_in(
    name: &str,
    files: &[(&str, &str)],
    version: Version,
    work: &Path,
    out: &Path,
) -> Result<(), FmuError> {
    for (p, text) in COMMON.iter().chain(files) {
        let target = work.join("src").join(p);
        std::fs::create_dir_all(target.parent().expect("a file in a folder"))
            .map_err(|e| io("cannot create", &target, e))?;
        std::fs::write(&target, text).map_err(|e| io("cannot write", &target, e))?;
    }
    let src = work.join("src");
    let (v, functions, xml) = match version {
        Version::V2 => (2, "src/fmi2Functions.c", "FMI2.xml"),
        Version::V3 => (3, "src/fmi3Functions.c", "FMI3.xml"),
    };
    let platform = super::platform(version);
    let bin = work.join("fmu").join("binaries").join(platform);
    std::fs::create_dir_all(&bin).map_err(|e| io("cannot create", &bin, e))?;
    let lib = bin.join(format!("{name}{}", std::env::consts::DLL_SUFFIX));
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".to_string());
    let output = std::process::Command::new(&cc)
        .current_dir(&src)
        .args(["-O2", "-shared", "-fPIC", "-DDISABLE_PREFIX"])
        .arg(format!("-DFMI_VERSION={v}"))
        .arg("-Iinclude")
        .arg(format!("-I{name}"))
        .arg(format!("{name}/model.c"))
        .arg(functions)
        .arg("src/cosimulation.c")
        .arg("-o")
        .arg(&lib)
        .arg("-lm")
        .output()
        .map_err(|e| {
            FmuError::Io(format!(
                "cannot run the C compiler `{cc}` (set CC to another): {e}"
            ))
        })?;
    if !output.status.success() {
        return Err(FmuError::Io(format!(
            "`{cc}` failed to build the Reference FMU {name}: {}",
            String::from_utf8_lossy(&output.stderr)
        )));
    }
    let md = src.join(name).join(xml);
    let md = std::fs::read(&md).map_err(|e| io("cannot read", &md, e))?;
    let licence = std::fs::read(src.join("LICENSE.txt")).map_err(|e| io("cannot read", &src, e))?;
    let so = std::fs::read(&lib).map_err(|e| io("cannot read", &lib, e))?;
    if let Some(p) = out.parent() {
        if !p.as_os_str().is_empty() {
            std::fs::create_dir_all(p).map_err(|e| io("cannot create", p, e))?;
        }
    }
    let partial = out.with_extension("fmu.part");
    let file = std::fs::File::create(&partial).map_err(|e| io("cannot create", &partial, e))?;
    let mut zip = zip::ZipWriter::new(file);
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    let entries: [(String, &[u8]); 3] = [
        ("modelDescription.xml".into(), &md),
        ("documentation/LICENSE.txt".into(), &licence),
        (
            format!("binaries/{platform}/{name}{}", std::env::consts::DLL_SUFFIX),
            &so,
        ),
    ];
    for (p, data) in entries {
        zip.start_file(p.as_str(), opts)
            .and_then(|()| zip.write_all(data).map_err(zip::result::ZipError::Io))
            .map_err(|e| io("cannot write", &partial, e))?;
    }
    zip.finish().map_err(|e| io("cannot write", &partial, e))?;
    std::fs::rename(&partial, out).map_err(|e| io("cannot write", out, e))?;
    Ok(())
}
