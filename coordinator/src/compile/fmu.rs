//! The FMU target: an FMI 2.0 co-simulation FMU of the controller, compiled with the C compiler
//! (`cc`, or `$CC`) from the C target's source and a small FMI wrapper, with the FMI 2.0 headers
//! of the Reference FMUs (`sim-adapters/reference-fmus/include`, 2-Clause BSD).
//!
//! Variables: the state `x_k` (real inputs), the input values `u_j` (real outputs), `status`
//! (integer output: the C target's status code), `mode` (integer output: the memory),
//! `guarantee` (boolean output: the status is OK or MET). The outputs follow the inputs at once
//! (the decision for the current state in the current mode); `fmi2DoStep` commits the memory's
//! step for the state of the communication point it starts from. Where the status is not OK the
//! outputs `u_j` keep their last values and `guarantee` is false.

use super::load::Source;
use super::{Compiled, Tables};
use anyhow::{bail, Context, Result};
use ddabs_sim_adapters::fmu::desc::Version;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

const HEADERS: [(&str, &str); 3] = [
    (
        "fmi2Functions.h",
        include_str!("../../../sim-adapters/reference-fmus/include/fmi2Functions.h"),
    ),
    (
        "fmi2FunctionTypes.h",
        include_str!("../../../sim-adapters/reference-fmus/include/fmi2FunctionTypes.h"),
    ),
    (
        "fmi2TypesPlatform.h",
        include_str!("../../../sim-adapters/reference-fmus/include/fmi2TypesPlatform.h"),
    ),
];
const LICENCE: &str = include_str!("../../../sim-adapters/reference-fmus/LICENSE.txt");

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A GUID made from the generated source, so that the same controller gets the same one.
fn guid(text: &str) -> String {
    use sha2::Digest as _;
    let h = sha2::Sha256::digest(text.as_bytes());
    let x: String = h.iter().take(16).map(|b| format!("{b:02x}")).collect();
    format!(
        "{{{}-{}-{}-{}-{}}}",
        &x[..8],
        &x[8..12],
        &x[12..16],
        &x[16..20],
        &x[20..32]
    )
}

/// The sampling time the run used, if the certificate says it.
fn tau(s: &Source) -> Option<f64> {
    s.certificate
        .facts
        .iter()
        .find(|(k, _)| k == "tau")
        .and_then(|(_, v)| v.parse().ok())
        .filter(|t: &f64| t.is_finite() && *t > 0.0)
}

/// `modelDescription.xml`.
pub fn model_description(s: &Source, name: &str, guid: &str) -> String {
    let n = s.grid.dim();
    let m = s.m;
    let mut v = String::new();
    let mut outputs = Vec::new();
    let mut k = 0usize;
    for i in 0..n {
        k += 1;
        let _ = writeln!(
            v,
            "    <ScalarVariable name=\"x_{i}\" valueReference=\"{i}\" causality=\"input\" variability=\"continuous\" description=\"state coordinate {i}\">\n      <Real start=\"{}\"/>\n    </ScalarVariable>",
            super::lit(s.grid.first[i])
        );
    }
    for j in 0..m {
        k += 1;
        outputs.push(k);
        let _ = writeln!(
            v,
            "    <ScalarVariable name=\"u_{j}\" valueReference=\"{}\" causality=\"output\" variability=\"discrete\" initial=\"calculated\" description=\"input coordinate {j} (valid only while guarantee is true)\">\n      <Real/>\n    </ScalarVariable>",
            n + j
        );
    }
    for (vr, nm, what) in [
        (0, "status", "0 OK, 1 specification met, -1 outside the grid, -2 outside the winning domain, -3 specification broken"),
        (1, "mode", "the controller's memory: automaton state or recurrence mode"),
    ] {
        k += 1;
        outputs.push(k);
        let _ = writeln!(
            v,
            "    <ScalarVariable name=\"{nm}\" valueReference=\"{vr}\" causality=\"output\" variability=\"discrete\" initial=\"calculated\" description=\"{what}\">\n      <Integer/>\n    </ScalarVariable>"
        );
    }
    k += 1;
    outputs.push(k);
    v.push_str("    <ScalarVariable name=\"guarantee\" valueReference=\"0\" causality=\"output\" variability=\"discrete\" initial=\"calculated\" description=\"true when the outputs carry the controller's guarantee (status OK or met)\">\n      <Boolean/>\n    </ScalarVariable>\n");
    let description = format!(
        "A controller compiled by ddabs {}: {}. The certificate is in resources/certificate.txt.",
        s.certificate.ddabs_version,
        s.certificate
            .facts
            .iter()
            .filter(|(k, _)| ["guarantee", "specification", "epsilon", "beta"].contains(&k.as_str()))
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join("; ")
    );
    let experiment = tau(s)
        .map(|t| {
            format!(
                "  <DefaultExperiment startTime=\"0\" stepSize=\"{}\"/>\n",
                super::lit(t)
            )
        })
        .unwrap_or_default();
    let outs: String = outputs
        .iter()
        .map(|i| format!("      <Unknown index=\"{i}\"/>\n"))
        .collect();
    format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n\
         <fmiModelDescription fmiVersion=\"2.0\" modelName=\"{name}\" guid=\"{guid}\" description=\"{}\" generationTool=\"ddabs {}\" variableNamingConvention=\"flat\" numberOfEventIndicators=\"0\">\n\
         \x20 <CoSimulation modelIdentifier=\"{name}\" canHandleVariableCommunicationStepSize=\"true\" canNotUseMemoryManagementFunctions=\"false\"/>\n\
         {experiment}\
         \x20 <ModelVariables>\n{v}  </ModelVariables>\n\
         \x20 <ModelStructure>\n    <Outputs>\n{outs}    </Outputs>\n    <InitialUnknowns>\n{outs}    </InitialUnknowns>\n  </ModelStructure>\n\
         </fmiModelDescription>\n",
        xml_escape(&description),
        s.certificate.ddabs_version
    )
}

/// The FMI 2.0 wrapper around the C target (prefix `ctl`).
fn wrapper(n: usize, m: usize) -> String {
    format!(
        r#"/* FMI 2.0 co-simulation wrapper of a ddabs controller (see ctl.c for the certificate) */
#include <string.h>
#include "fmi2Functions.h"
#include "ctl.h"

typedef struct {{
    fmi2CallbackFunctions cb;
    fmi2String name;
    double x[{n}];
    double u[{m}];
    ctl_state s;
    ctl_state pending;
    int status;
    int fresh;
}} inst;

static void decide(inst *c)
{{
    double u[{m}];
    int k;
    c->pending = c->s;
    memcpy(u, c->u, sizeof u);
    c->status = ctl_step(&c->pending, c->x, u);
    if (c->status == CTL_OK) for (k = 0; k < {m}; ++k) c->u[k] = u[k];
    c->fresh = 1;
}}

static int known(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, unsigned lim)
{{
    size_t i;
    if (!c) return 0;
    for (i = 0; i < nvr; ++i) if (vr[i] >= lim) return 0;
    return 1;
}}

const char *fmi2GetTypesPlatform(void) {{ return fmi2TypesPlatform; }}
const char *fmi2GetVersion(void) {{ return fmi2Version; }}
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[])
{{ (void)c; (void)on; (void)n; (void)cat; return fmi2OK; }}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *f, fmi2Boolean vis, fmi2Boolean log)
{{
    inst *c;
    int k;
    (void)guid; (void)res; (void)vis; (void)log;
    if (type != fmi2CoSimulation || !f || !f->allocateMemory || !f->freeMemory) return NULL;
    c = (inst *)f->allocateMemory(1, sizeof(inst));
    if (!c) return NULL;
    c->cb = *f;
    c->name = name;
    for (k = 0; k < {n}; ++k) c->x[k] = 0.0;
    for (k = 0; k < {m}; ++k) c->u[k] = 0.0;
    ctl_init(&c->s);
    c->fresh = 0;
    decide(c);
    return c;
}}

void fmi2FreeInstance(fmi2Component c)
{{
    inst *i = (inst *)c;
    if (i) i->cb.freeMemory(i);
}}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd, fmi2Real t1)
{{ (void)td; (void)tol; (void)t0; (void)sd; (void)t1; return c ? fmi2OK : fmi2Error; }}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) {{ return c ? fmi2OK : fmi2Error; }}
fmi2Status fmi2ExitInitializationMode(fmi2Component c) {{ return c ? fmi2OK : fmi2Error; }}
fmi2Status fmi2Terminate(fmi2Component c) {{ return c ? fmi2OK : fmi2Error; }}
fmi2Status fmi2Reset(fmi2Component c)
{{
    inst *i = (inst *)c;
    if (!i) return fmi2Error;
    ctl_init(&i->s);
    i->fresh = 0;
    return fmi2OK;
}}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real v[])
{{
    inst *i = (inst *)c;
    size_t k;
    if (!known(c, vr, nvr, {n} + {m})) return fmi2Error;
    if (!i->fresh) decide(i);
    for (k = 0; k < nvr; ++k) v[k] = vr[k] < {n} ? i->x[vr[k]] : i->u[vr[k] - {n}];
    return fmi2OK;
}}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer v[])
{{
    inst *i = (inst *)c;
    size_t k;
    if (!known(c, vr, nvr, 2)) return fmi2Error;
    if (!i->fresh) decide(i);
    for (k = 0; k < nvr; ++k) v[k] = vr[k] == 0 ? i->status : (fmi2Integer)i->s.mode;
    return fmi2OK;
}}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean v[])
{{
    inst *i = (inst *)c;
    size_t k;
    if (!known(c, vr, nvr, 1)) return fmi2Error;
    if (!i->fresh) decide(i);
    for (k = 0; k < nvr; ++k) v[k] = (i->status == CTL_OK || i->status == CTL_MET) ? fmi2True : fmi2False;
    return fmi2OK;
}}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String v[])
{{ (void)vr; (void)v; return c && nvr == 0 ? fmi2OK : fmi2Error; }}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real v[])
{{
    inst *i = (inst *)c;
    size_t k;
    if (!known(c, vr, nvr, {n})) return fmi2Error;
    for (k = 0; k < nvr; ++k) i->x[vr[k]] = v[k];
    i->fresh = 0;
    return fmi2OK;
}}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer v[])
{{ (void)vr; (void)v; return c && nvr == 0 ? fmi2OK : fmi2Error; }}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean v[])
{{ (void)vr; (void)v; return c && nvr == 0 ? fmi2OK : fmi2Error; }}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String v[])
{{ (void)vr; (void)v; return c && nvr == 0 ? fmi2OK : fmi2Error; }}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) {{ (void)c; (void)s; return fmi2Error; }}
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) {{ (void)c; (void)s; return fmi2Error; }}
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) {{ (void)c; (void)s; return fmi2Error; }}
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n)
{{ (void)c; (void)s; (void)n; return fmi2Error; }}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
{{ (void)c; (void)s; (void)b; (void)n; return fmi2Error; }}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s)
{{ (void)c; (void)s; (void)b; (void)n; return fmi2Error; }}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference a[], size_t na,
    const fmi2ValueReference b[], size_t nb, const fmi2Real d[], fmi2Real e[])
{{ (void)c; (void)a; (void)na; (void)b; (void)nb; (void)d; (void)e; return fmi2Error; }}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
    const fmi2Integer o[], const fmi2Real v[])
{{ (void)c; (void)vr; (void)nvr; (void)o; (void)v; return fmi2Error; }}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
    const fmi2Integer o[], fmi2Real v[])
{{ (void)c; (void)vr; (void)nvr; (void)o; (void)v; return fmi2Error; }}

/* a step commits the memory's move for the state at the communication point it starts from */
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no)
{{
    inst *i = (inst *)c;
    (void)t; (void)no;
    if (!i || !(h >= 0.0)) return fmi2Error;
    if (!i->fresh) decide(i);
    if (i->status == CTL_OK || i->status == CTL_MET) i->s = i->pending;
    decide(i);
    return fmi2OK;
}}

fmi2Status fmi2CancelStep(fmi2Component c) {{ (void)c; return fmi2Error; }}
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *v)
{{ (void)c; (void)s; (void)v; return fmi2Discard; }}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *v)
{{ (void)c; (void)s; (void)v; return fmi2Discard; }}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *v)
{{ (void)c; (void)s; (void)v; return fmi2Discard; }}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v)
{{ (void)c; (void)s; (void)v; return fmi2Discard; }}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v)
{{ (void)c; (void)s; (void)v; return fmi2Discard; }}
"#
    )
}

/// Builds the FMU archive `out`; its bytes.
pub fn write(c: &Compiled, t: &Tables, out: &Path, name: &str) -> Result<u64> {
    if !super::valid_name(name) {
        bail!("--name {name:?} is not a C identifier (the FMU's model identifier)");
    }
    let s = &c.source;
    let (h, src) = super::c::generate(c, t, "ctl");
    let id = guid(&src);
    let md = model_description(s, name, &id);
    let out = &std::path::absolute(out).with_context(|| format!("resolving {}", out.display()))?;
    let work = out.with_extension(format!("build-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work);
    let r = build_in(&work, s, name, &h, &src, &md, out);
    let _ = std::fs::remove_dir_all(&work);
    r
}

fn build_in(
    work: &Path,
    s: &Source,
    name: &str,
    h: &str,
    src: &str,
    md: &str,
    out: &Path,
) -> Result<u64> {
    std::fs::create_dir_all(work).with_context(|| format!("creating {}", work.display()))?;
    let fmu_c = wrapper(s.grid.dim(), s.m);
    let files: Vec<(String, String)> = HEADERS
        .iter()
        .map(|(p, t)| (p.to_string(), t.to_string()))
        .chain([
            ("ctl.h".into(), h.to_string()),
            ("ctl.c".into(), src.to_string()),
            ("fmu.c".into(), fmu_c.clone()),
        ])
        .collect();
    for (p, text) in &files {
        std::fs::write(work.join(p), text)
            .with_context(|| format!("writing {}", work.join(p).display()))?;
    }
    let platform = ddabs_sim_adapters::fmu::platform(Version::V2);
    let lib_name = format!("{name}{}", std::env::consts::DLL_SUFFIX);
    let lib = work.join(&lib_name);
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".to_string());
    let o = std::process::Command::new(&cc)
        .current_dir(work)
        .args(["-std=c99", "-O2", "-shared", "-fPIC", "-I."])
        .args(["fmu.c", "ctl.c", "-o"])
        .arg(&lib)
        .output()
        .with_context(|| format!("running the C compiler `{cc}` (set CC to another)"))?;
    if !o.status.success() {
        bail!(
            "`{cc}` failed to build the FMU: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let so = std::fs::read(&lib).with_context(|| format!("reading {}", lib.display()))?;
    let cert = s.certificate.lines().join("\n") + "\n";
    let entries: Vec<(String, Vec<u8>)> = vec![
        ("modelDescription.xml".into(), md.as_bytes().to_vec()),
        (format!("binaries/{platform}/{lib_name}"), so),
        ("resources/certificate.txt".into(), cert.into_bytes()),
        ("sources/ctl.h".into(), h.as_bytes().to_vec()),
        ("sources/ctl.c".into(), src.as_bytes().to_vec()),
        ("sources/fmu.c".into(), fmu_c.into_bytes()),
        (
            "documentation/LICENSE-fmi-headers.txt".into(),
            LICENCE.as_bytes().to_vec(),
        ),
    ];
    if let Some(p) = out.parent() {
        std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
    }
    let partial = out.with_extension("fmu.partial");
    let file = std::fs::File::create(&partial)
        .with_context(|| format!("creating {}", partial.display()))?;
    let mut zip = zip::ZipWriter::new(file);
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .last_modified_time(zip::DateTime::default());
    for (p, data) in &entries {
        zip.start_file(p.as_str(), opts)
            .with_context(|| format!("writing {}", partial.display()))?;
        zip.write_all(data)
            .with_context(|| format!("writing {}", partial.display()))?;
    }
    zip.finish()
        .with_context(|| format!("writing {}", partial.display()))?;
    std::fs::rename(&partial, out).with_context(|| format!("writing {}", out.display()))?;
    Ok(std::fs::metadata(out).map(|m| m.len()).unwrap_or(0))
}
