//! What ddabs reads of an FMU's `modelDescription.xml` (FMI 2.0 and 3.0): the interfaces, the
//! variables (value reference, type, causality, variability, start, array dimensions), the
//! continuous states in their order and the number of event indicators.

use super::FmuError;

/// The FMI version of an FMU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    /// FMI 2.0.
    V2,
    /// FMI 3.0.
    V3,
}

impl std::fmt::Display for Version {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Version::V2 => "FMI 2.0",
            Version::V3 => "FMI 3.0",
        })
    }
}

/// A variable's type, as far as ddabs sets or reads it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VarType {
    /// FMI 2 `Real`, FMI 3 `Float64`.
    Real,
    /// FMI 2 `Integer` and `Enumeration`, FMI 3 `Int32` (and `Enumeration`, which is Int64 in FMI 3: see [`VarType::Int64`]).
    Int32,
    /// FMI 3 `Int64` and `Enumeration`.
    Int64,
    /// FMI 3 `UInt32`.
    UInt32,
    /// FMI 3 `UInt64`.
    UInt64,
    /// `Boolean`.
    Bool,
    /// Any other type (`String`, `Float32`, `Int8`, `Binary`, `Clock`, ...): not set or read by ddabs.
    Other,
}

/// One array dimension of an FMI 3 variable.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Dim {
    /// A fixed size.
    Fixed(u64),
    /// The value of the (structural) parameter with this value reference.
    Ref(u32),
}

/// A model variable.
#[derive(Clone, Debug)]
pub struct Variable {
    /// Its name.
    pub name: String,
    /// Its value reference.
    pub vr: u32,
    /// Its type.
    pub ty: VarType,
    /// The element name of its type (`Float64`, `Real`, `String`, ...), for messages.
    pub type_name: String,
    /// `causality` (default `local`).
    pub causality: String,
    /// `variability` (default `continuous` for reals, `discrete` otherwise).
    pub variability: String,
    /// The `start` attribute as written (space-separated for FMI 3 arrays).
    pub start: Option<String>,
    /// The `initial` attribute (`exact`, `approx`, `calculated`), when written.
    pub initial: Option<String>,
    /// FMI 3 array dimensions (empty: a scalar).
    pub dims: Vec<Dim>,
    /// The index (in [`Description::variables`]) of the state this variable is the derivative of.
    pub derivative_of: Option<usize>,
}

/// The parts of a model description ddabs uses.
#[derive(Clone, Debug)]
pub struct Description {
    /// FMI version.
    pub version: Version,
    /// `modelName`.
    pub model_name: String,
    /// FMI 2 `guid` / FMI 3 `instantiationToken`.
    pub token: String,
    /// The co-simulation interface's `modelIdentifier`, if it has one.
    pub co_simulation: Option<String>,
    /// The model-exchange interface's `modelIdentifier`, if it has one.
    pub model_exchange: Option<String>,
    /// `canBeInstantiatedOnlyOncePerProcess` of the interface (either).
    pub once_per_process: bool,
    /// FMI 3 co-simulation `hasEventMode`.
    pub has_event_mode: bool,
    /// Event indicators (FMI 2 `numberOfEventIndicators`, FMI 3 `<EventIndicator>` elements).
    pub event_indicators: usize,
    /// The variables in their order.
    pub variables: Vec<Variable>,
    /// The continuous states (indices in [`Description::variables`]), in the order of the
    /// derivatives in `<ModelStructure>` (the order of `fmiSetContinuousStates`).
    pub states: Vec<usize>,
}

/// The largest `modelDescription.xml` read (bytes): it is checked before it is read.
pub const MAX_DESCRIPTION_BYTES: u64 = 64 << 20;

fn bad(msg: impl Into<String>) -> FmuError {
    FmuError::Description(msg.into())
}

fn flag(node: roxmltree::Node, name: &str) -> bool {
    node.attribute(name) == Some("true")
}

fn parse_u32(s: &str, what: &str) -> Result<u32, FmuError> {
    s.trim()
        .parse::<u32>()
        .map_err(|_| bad(format!("{what} {s:?} is not an unsigned integer")))
}

/// The variables, continuous states and event indicators of an FMI 2.0 description.
fn variables_v2(
    root: roxmltree::Node,
    vars: roxmltree::Node,
    structure: Option<roxmltree::Node>,
) -> Result<(Vec<Variable>, Vec<usize>, usize), FmuError> {
    let mut variables = Vec::new();
    let mut states = Vec::new();
    let mut index_derivative: Vec<Option<usize>> = Vec::new();
    for sv in vars.children().filter(|c| c.has_tag_name("ScalarVariable")) {
        let name = sv
            .attribute("name")
            .ok_or_else(|| bad("a <ScalarVariable> without a name"))?;
        let vr = parse_u32(
            sv.attribute("valueReference")
                .ok_or_else(|| bad(format!("variable {name:?} has no valueReference")))?,
            "valueReference",
        )?;
        let t = sv
            .children()
            .find(|c| c.is_element())
            .ok_or_else(|| bad(format!("variable {name:?} has no type element")))?;
        let type_name = t.tag_name().name().to_string();
        let ty = match type_name.as_str() {
            "Real" => VarType::Real,
            "Integer" | "Enumeration" => VarType::Int32,
            "Boolean" => VarType::Bool,
            _ => VarType::Other,
        };
        let derivative = match t.attribute("derivative") {
            Some(d) => Some(parse_u32(d, "derivative")? as usize),
            None => None,
        };
        index_derivative.push(derivative);
        variables.push(Variable {
            name: name.to_string(),
            vr,
            ty,
            type_name,
            causality: sv.attribute("causality").unwrap_or("local").to_string(),
            variability: sv
                .attribute("variability")
                .unwrap_or(if ty == VarType::Real {
                    "continuous"
                } else {
                    "discrete"
                })
                .to_string(),
            start: t.attribute("start").map(str::to_string),
            initial: sv.attribute("initial").map(str::to_string),
            dims: Vec::new(),
            derivative_of: None,
        });
    }
    // derivative="k" names the state by its 1-based index
    for (i, d) in index_derivative.iter().enumerate() {
        if let Some(k) = *d {
            if k == 0 || k > variables.len() {
                return Err(bad(format!(
                    "variable {:?} is the derivative of variable index {k}, which does not exist",
                    variables[i].name
                )));
            }
            variables[i].derivative_of = Some(k - 1);
        }
    }
    let event_indicators = match root.attribute("numberOfEventIndicators") {
        Some(s) => s
            .trim()
            .parse()
            .map_err(|_| bad(format!("numberOfEventIndicators {s:?}")))?,
        None => 0,
    };
    if let Some(ders) = structure.and_then(|s| s.children().find(|c| c.has_tag_name("Derivatives")))
    {
        for u in ders.children().filter(|c| c.has_tag_name("Unknown")) {
            let k = parse_u32(
                u.attribute("index")
                    .ok_or_else(|| bad("a derivative <Unknown> without index"))?,
                "index",
            )? as usize;
            let v = variables.get(k.wrapping_sub(1)).ok_or_else(|| {
                bad(format!(
                    "<Derivatives> names variable index {k}, which does not exist"
                ))
            })?;
            states.push(v.derivative_of.ok_or_else(|| {
                bad(format!(
                    "<Derivatives> names {:?}, which is no derivative",
                    v.name
                ))
            })?);
        }
    }
    Ok((variables, states, event_indicators))
}

/// The variables, continuous states and event indicators of an FMI 3.0 description.
fn variables_v3(
    vars: roxmltree::Node,
    structure: Option<roxmltree::Node>,
) -> Result<(Vec<Variable>, Vec<usize>, usize), FmuError> {
    let mut variables = Vec::new();
    let mut states = Vec::new();
    let mut event_indicators = 0;
    let mut derivative_vrs = Vec::new();
    for v in vars.children().filter(|c| c.is_element()) {
        let type_name = v.tag_name().name().to_string();
        let name = v
            .attribute("name")
            .ok_or_else(|| bad(format!("a <{type_name}> variable without a name")))?;
        let vr = parse_u32(
            v.attribute("valueReference")
                .ok_or_else(|| bad(format!("variable {name:?} has no valueReference")))?,
            "valueReference",
        )?;
        let ty = match type_name.as_str() {
            "Float64" => VarType::Real,
            "Int32" => VarType::Int32,
            "Int64" | "Enumeration" => VarType::Int64,
            "UInt32" => VarType::UInt32,
            "UInt64" => VarType::UInt64,
            "Boolean" => VarType::Bool,
            _ => VarType::Other,
        };
        let mut dims = Vec::new();
        for d in v.children().filter(|c| c.has_tag_name("Dimension")) {
            dims.push(match (d.attribute("start"), d.attribute("valueReference")) {
                (Some(s), None) => Dim::Fixed(s.trim().parse().map_err(|_| {
                    bad(format!("variable {name:?}: dimension start {s:?}"))
                })?),
                (None, Some(r)) => Dim::Ref(parse_u32(r, "dimension valueReference")?),
                _ => {
                    return Err(bad(format!(
                        "variable {name:?}: a <Dimension> needs exactly one of start and valueReference"
                    )))
                }
            });
        }
        let derivative_vr = match v.attribute("derivative") {
            Some(d) => Some(parse_u32(d, "derivative")?),
            None => None,
        };
        derivative_vrs.push(derivative_vr);
        variables.push(Variable {
            name: name.to_string(),
            vr,
            ty,
            type_name,
            causality: v.attribute("causality").unwrap_or("local").to_string(),
            variability: v
                .attribute("variability")
                .unwrap_or(if matches!(ty, VarType::Real) {
                    "continuous"
                } else {
                    "discrete"
                })
                .to_string(),
            start: v.attribute("start").map(str::to_string),
            initial: v.attribute("initial").map(str::to_string),
            dims,
            derivative_of: None,
        });
    }
    for (i, d) in derivative_vrs.iter().enumerate() {
        if let Some(r) = *d {
            let k = variables.iter().position(|v| v.vr == r).ok_or_else(|| {
                bad(format!(
                    "variable {:?} is the derivative of value reference {r}, which no variable has",
                    variables[i].name
                ))
            })?;
            variables[i].derivative_of = Some(k);
        }
    }
    if let Some(s) = structure {
        for c in s.children().filter(|c| c.is_element()) {
            match c.tag_name().name() {
                "ContinuousStateDerivative" => {
                    let r = parse_u32(
                        c.attribute("valueReference").ok_or_else(|| {
                            bad("a <ContinuousStateDerivative> without valueReference")
                        })?,
                        "valueReference",
                    )?;
                    let v = variables.iter().find(|v| v.vr == r).ok_or_else(|| {
                        bad(format!("<ContinuousStateDerivative> names value reference {r}, which no variable has"))
                    })?;
                    states.push(v.derivative_of.ok_or_else(|| {
                        bad(format!("<ContinuousStateDerivative> names {:?}, which has no derivative attribute", v.name))
                    })?);
                }
                "EventIndicator" => event_indicators += 1,
                _ => {}
            }
        }
    }
    Ok((variables, states, event_indicators))
}

impl Description {
    /// Parses a model description.
    pub fn parse(text: &str) -> Result<Description, FmuError> {
        let doc = roxmltree::Document::parse(text).map_err(|e| bad(format!("not XML: {e}")))?;
        let root = doc.root_element();
        if root.tag_name().name() != "fmiModelDescription" {
            return Err(bad(format!(
                "the root element is <{}>, not <fmiModelDescription>",
                root.tag_name().name()
            )));
        }
        let version = match root.attribute("fmiVersion") {
            Some(v) if v.starts_with("2.") => Version::V2,
            Some(v) if v.starts_with("3.") => Version::V3,
            Some(v) => {
                return Err(bad(format!(
                    "fmiVersion {v:?}: ddabs serves FMI 2.0 and 3.0 FMUs"
                )))
            }
            None => return Err(bad("no fmiVersion attribute")),
        };
        let model_name = root
            .attribute("modelName")
            .ok_or_else(|| bad("no modelName attribute"))?
            .to_string();
        let token = root
            .attribute(match version {
                Version::V2 => "guid",
                Version::V3 => "instantiationToken",
            })
            .ok_or_else(|| {
                bad(match version {
                    Version::V2 => "no guid attribute",
                    Version::V3 => "no instantiationToken attribute",
                })
            })?
            .to_string();
        let child = |name: &str| root.children().find(|c| c.has_tag_name(name));
        let ident = |name: &str| -> Result<Option<String>, FmuError> {
            match child(name) {
                None => Ok(None),
                Some(n) => n
                    .attribute("modelIdentifier")
                    .map(|s| Some(s.to_string()))
                    .ok_or_else(|| bad(format!("<{name}> without modelIdentifier"))),
            }
        };
        let co_simulation = ident("CoSimulation")?;
        let model_exchange = ident("ModelExchange")?;
        if co_simulation.is_none() && model_exchange.is_none() {
            return Err(bad(
                "neither <CoSimulation> nor <ModelExchange>: the FMU offers no interface ddabs can use",
            ));
        }
        let once_per_process = ["CoSimulation", "ModelExchange"]
            .iter()
            .filter_map(|n| child(n))
            .any(|n| flag(n, "canBeInstantiatedOnlyOncePerProcess"));
        let has_event_mode = child("CoSimulation").is_some_and(|n| flag(n, "hasEventMode"));
        let vars = child("ModelVariables").ok_or_else(|| bad("no <ModelVariables>"))?;
        let structure = child("ModelStructure");
        let (variables, states, event_indicators) = match version {
            Version::V2 => variables_v2(root, vars, structure)?,
            Version::V3 => variables_v3(vars, structure)?,
        };
        Ok(Description {
            version,
            model_name,
            token,
            co_simulation,
            model_exchange,
            once_per_process,
            has_event_mode,
            event_indicators,
            variables,
            states,
        })
    }

    /// The variable called `name`.
    pub fn variable(&self, name: &str) -> Option<&Variable> {
        self.variables.iter().find(|v| v.name == name)
    }

    /// The index of the integer variable with value reference `vr` (an FMI 3 array dimension's
    /// structural parameter).
    pub fn integer_by_vr(&self, vr: u32) -> Option<usize> {
        self.variables.iter().position(|v| {
            v.vr == vr
                && matches!(
                    v.ty,
                    VarType::Int32 | VarType::Int64 | VarType::UInt32 | VarType::UInt64
                )
        })
    }
}
