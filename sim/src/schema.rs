//! The JSON Schemas (draft 2020-12) of the specs users write: job, design, database,
//! linearization and fit. Generated from the Rust types that parse them (schemars, the deserialize
//! side), so the published schema and the parser agree on every name, type, required field,
//! closed set and default; doc comments, units included, become the descriptions. The
//! plausible ranges that `normalize` checks (bounds.rs) are added as `minimum`/`maximum`.

use schemars::generate::SchemaSettings;
use serde_json::{Map, Value, json};

use crate::bounds::{self, Bound};

use crate::database::DatabaseSpec;
use crate::fit::FitSpec;
use crate::linearize::LinearizeSpec;
use crate::profile::DesignSpec;
use crate::spec::JobSpec;

/// The specs that have a schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SpecKind {
    Job,
    Design,
    Database,
    Linearize,
    Fit,
}

impl SpecKind {
    pub const ALL: [SpecKind; 5] = [
        SpecKind::Job,
        SpecKind::Design,
        SpecKind::Database,
        SpecKind::Linearize,
        SpecKind::Fit,
    ];

    /// The schema's name: its file is `{name}.json`.
    pub fn name(self) -> &'static str {
        match self {
            SpecKind::Job => "job",
            SpecKind::Design => "design",
            SpecKind::Database => "database",
            SpecKind::Linearize => "linearize",
            SpecKind::Fit => "fit",
        }
    }

    pub fn from_name(name: &str) -> Option<SpecKind> {
        SpecKind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The Rust type's name, which is also the schema's name among OpenAPI components.
    pub fn type_name(self) -> &'static str {
        match self {
            SpecKind::Job => "JobSpec",
            SpecKind::Design => "DesignSpec",
            SpecKind::Database => "DatabaseSpec",
            SpecKind::Linearize => "LinearizeSpec",
            SpecKind::Fit => "FitSpec",
        }
    }
}

/// The standalone schema of one spec, its parts under `$defs`.
pub fn json_schema(kind: SpecKind) -> Value {
    let g = SchemaSettings::draft2020_12().into_generator();
    let schema = match kind {
        SpecKind::Job => g.into_root_schema_for::<JobSpec>(),
        SpecKind::Design => g.into_root_schema_for::<DesignSpec>(),
        SpecKind::Database => g.into_root_schema_for::<DatabaseSpec>(),
        SpecKind::Linearize => g.into_root_schema_for::<LinearizeSpec>(),
        SpecKind::Fit => g.into_root_schema_for::<FitSpec>(),
    };
    let mut v = schema.to_value();
    if let Some(defs) = v.get_mut("$defs").and_then(Value::as_object_mut) {
        add_ranges(defs);
    }
    // The root type is the document itself, not one of its definitions.
    let mut top = Map::new();
    top.insert(kind.type_name().to_string(), v);
    add_ranges(&mut top);
    top.remove(kind.type_name()).expect("inserted above")
}

/// The bounded fields: (type, field, its range). A field of a friction law is bounded in
/// every variant that has it; an array field bounds its items.
const RANGES: &[(&str, &str, Bound)] = &[
    ("PlantSpec", "capsule_mass", bounds::MASS),
    ("PlantSpec", "inner_mass", bounds::MASS),
    ("PlantSpec", "half_stroke", bounds::HALF_STROKE),
    ("PlantSpec", "gravity", bounds::GRAVITY),
    ("FrictionSpec", "mu", bounds::FRICTION_COEFFICIENT),
    ("FrictionSpec", "mu_static", bounds::FRICTION_COEFFICIENT),
    (
        "FrictionSpec",
        "stribeck_velocity",
        bounds::STRIBECK_VELOCITY,
    ),
    ("FrictionSpec", "delta", bounds::STRIBECK_DELTA),
    ("FrictionSpec", "viscous", bounds::VISCOUS),
    ("FrictionSpec", "sigma0", bounds::BRISTLE_STIFFNESS),
    ("FrictionSpec", "sigma1", bounds::BRISTLE_DAMPING),
    ("FrictionSpec", "sigma2", bounds::VISCOUS),
    ("FrictionSpec", "z0", bounds::BRISTLE_DEFLECTION),
    ("ActuatorSpec", "max_force", bounds::FORCE),
    ("ActuatorSpec", "max_acceleration", bounds::ACCELERATION),
    ("MotionBlock", "accelerations", bounds::ACCELERATION),
    ("DesignSpec", "accelerations", bounds::ACCELERATION),
    ("PlannerSpec", "segment_time", bounds::SEGMENT_TIME),
    ("JobSpec", "duration", bounds::DURATION),
    ("ControllerSpec", "k1", bounds::GAIN_VELOCITY),
    ("ControllerSpec", "k2", bounds::GAIN_POSITION),
    ("IntegratorSpec", "dt", bounds::TIME_STEP),
    ("IntegratorSpec", "max_step", bounds::TIME_STEP),
    ("IntegratorSpec", "output_dt", bounds::TIME_STEP),
    ("IntegratorSpec", "rtol", bounds::RTOL),
    ("IntegratorSpec", "atol", bounds::ATOL),
    ("LinearizeSpec", "sharpness", bounds::SHARPNESS),
    ("LinearComparisonSpec", "sharpness", bounds::SHARPNESS),
    ("ControllerSpec", "sample_time", bounds::SAMPLE_TIME),
    ("ControllerSpec", "delay", bounds::DELAY),
    ("SensorSpec", "noise_sd", bounds::SENSOR_NOISE),
    ("SensorSpec", "quantization", bounds::SENSOR_NOISE),
    ("OperatingPoint", "capsule_position", bounds::POSITION),
    ("OperatingPoint", "inner_position", bounds::POSITION),
    ("OperatingPoint", "capsule_velocity", bounds::VELOCITY),
    ("OperatingPoint", "inner_velocity", bounds::VELOCITY),
    (
        "OperatingPoint",
        "ground_bristle",
        bounds::BRISTLE_DEFLECTION,
    ),
    (
        "OperatingPoint",
        "inner_bristle",
        bounds::BRISTLE_DEFLECTION,
    ),
    ("OperatingPoint", "force", bounds::OPERATING_FORCE),
];

/// Adds the [`RANGES`] of the types present in `defs` (keyed by type name); returns the
/// entries whose field was not found in a present type (none, when the table is right).
fn add_ranges(defs: &mut Map<String, Value>) -> Vec<String> {
    let mut missing = Vec::new();
    for (ty, field, bound) in RANGES {
        let Some(schema) = defs.get_mut(*ty) else {
            continue;
        };
        let mut found = false;
        let objects: Vec<&mut Value> = if schema.get("oneOf").is_some() {
            schema["oneOf"]
                .as_array_mut()
                .map(|v| v.iter_mut().collect())
                .unwrap_or_default()
        } else {
            vec![schema]
        };
        for object in objects {
            if let Some(p) = object.get_mut("properties").and_then(|p| p.get_mut(*field)) {
                let target = match p.get_mut("items") {
                    Some(items) => items,
                    None => p,
                };
                if let Some(t) = target.as_object_mut() {
                    t.insert("minimum".into(), json!(bound.lo));
                    t.insert("maximum".into(), json!(bound.hi));
                }
                found = true;
            }
        }
        if !found {
            missing.push(format!("{ty}.{field}"));
        }
    }
    missing
}

/// Every spec and every part of one, as OpenAPI 3.1 components (their references point to
/// `#/components/schemas/...`), keyed by type name.
pub fn openapi_components() -> Map<String, Value> {
    components().0
}

/// The [`RANGES`] entries that name no field of the generated schemas (empty unless a field
/// was renamed or removed: checked by a test).
pub fn unmatched_ranges() -> Vec<String> {
    components().1
}

fn components() -> (Map<String, Value>, Vec<String>) {
    let mut g = SchemaSettings::draft2020_12()
        .with(|s| {
            s.definitions_path = "/components/schemas".into();
            s.meta_schema = None;
        })
        .into_generator();
    let _ = g.subschema_for::<JobSpec>();
    let _ = g.subschema_for::<DesignSpec>();
    let _ = g.subschema_for::<DatabaseSpec>();
    let _ = g.subschema_for::<LinearizeSpec>();
    let _ = g.subschema_for::<FitSpec>();
    let mut defs = g.take_definitions(true);
    let mut missing = add_ranges(&mut defs);
    missing.extend(
        RANGES
            .iter()
            .filter(|(ty, _, _)| !defs.contains_key(*ty))
            .map(|(ty, f, _)| format!("{ty}.{f} (no type {ty})")),
    );
    (defs, missing)
}

/// docs/spec.md: every type of every spec with its fields, their types, defaults and
/// descriptions (units in brackets), rendered from [`openapi_components`].
pub fn markdown() -> String {
    let types = openapi_components();
    let mut out = String::from(
        "# Spec reference\n\n\
         Generated from the JSON Schemas by `capsubot_sim::schema::markdown()` (a test fails when \
         this file differs; `CAPSUBOT_BLESS=1 cargo test -p capsubot-sim schema` rewrites it). The \
         schemas are generated from the Rust types that parse the specs, and served by the server \
         at `/v1/schemas/{name}.json`. Units are SI and given in brackets; every physical field \
         must also lie in its plausible range ([spec-ranges.md](spec-ranges.md)); the equations \
         are the thesis's (see [equations.md](equations.md)).\n\n\
         | document | schema | root type |\n|---|---|---|\n",
    );
    for kind in SpecKind::ALL {
        out.push_str(&format!(
            "| {} spec | `/v1/schemas/{}.json` | [{}](#{}) |\n",
            kind.name(),
            kind.name(),
            kind.type_name(),
            kind.type_name().to_lowercase()
        ));
    }
    for (name, schema) in &types {
        out.push_str(&format!("\n## {name}\n\n"));
        if let Some(d) = schema.get("description").and_then(Value::as_str) {
            out.push_str(&format!("{}\n\n", one_line(d)));
        }
        type_body(schema, &mut out);
    }
    out
}

/// The fields of an object type, the values of an enum, or each variant of a tagged enum.
fn type_body(schema: &Value, out: &mut String) {
    if schema.get("properties").is_some() {
        fields(schema, out);
        return;
    }
    let variants = schema
        .get("oneOf")
        .or_else(|| schema.get("anyOf"))
        .and_then(Value::as_array);
    if let Some(variants) = variants {
        let tags: Vec<&Value> = variants
            .iter()
            .filter(|v| v.get("properties").is_some())
            .collect();
        if tags.len() == variants.len() {
            for v in tags {
                let tag = v["properties"]
                    .as_object()
                    .and_then(|p| p.iter().find(|(_, s)| s.get("const").is_some()))
                    .map(|(k, s)| format!("{k} = {}", s["const"]));
                out.push_str(&format!("**{}**", tag.unwrap_or_else(|| "variant".into())));
                if let Some(d) = v.get("description").and_then(Value::as_str) {
                    out.push_str(&format!(": {}", one_line(d)));
                }
                out.push_str("\n\n");
                fields(v, out);
                out.push('\n');
            }
            return;
        }
        out.push_str("| value | meaning |\n|---|---|\n");
        for v in variants {
            let values = v
                .get("const")
                .map(|c| vec![c.clone()])
                .or_else(|| v.get("enum").and_then(Value::as_array).cloned())
                .unwrap_or_default();
            for value in values {
                out.push_str(&format!(
                    "| `{value}` | {} |\n",
                    v.get("description")
                        .and_then(Value::as_str)
                        .map_or(String::new(), one_line)
                ));
            }
        }
        return;
    }
    if let Some(values) = schema.get("enum").and_then(Value::as_array) {
        let list: Vec<String> = values.iter().map(|v| format!("`{v}`")).collect();
        out.push_str(&format!("One of {}.\n", list.join(", ")));
        return;
    }
    out.push_str(&format!("Type: {}.\n", type_of(schema)));
}

fn fields(schema: &Value, out: &mut String) {
    let required: Vec<&str> = schema
        .get("required")
        .and_then(Value::as_array)
        .map(|r| r.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    out.push_str("| field | type | default | description |\n|---|---|---|---|\n");
    let Some(props) = schema.get("properties").and_then(Value::as_object) else {
        return;
    };
    for (name, p) in props {
        let default = match p.get("default") {
            Some(d) => format!("`{d}`"),
            None if required.contains(&name.as_str()) => "required".into(),
            None => "absent".into(),
        };
        out.push_str(&format!(
            "| `{name}` | {} | {default} | {} |\n",
            type_of(p),
            p.get("description")
                .and_then(Value::as_str)
                .map_or(String::new(), one_line)
        ));
    }
}

/// A short rendering of a property's type: a link to a named type, a JSON type, an array of
/// one, a tuple, a constant, or several of these.
fn type_of(p: &Value) -> String {
    if let Some(r) = p.get("$ref").and_then(Value::as_str) {
        let name = r.rsplit('/').next().unwrap_or(r);
        return format!("[{name}](#{})", name.to_lowercase());
    }
    if let Some(c) = p.get("const") {
        return format!("`{c}`");
    }
    if let Some(values) = p.get("enum").and_then(Value::as_array) {
        let list: Vec<String> = values.iter().map(|v| format!("`{v}`")).collect();
        return list.join(" or ");
    }
    if let Some(alts) = p
        .get("anyOf")
        .or_else(|| p.get("oneOf"))
        .and_then(Value::as_array)
    {
        let list: Vec<String> = alts.iter().map(type_of).collect();
        return list.join(" or ");
    }
    let one = |t: &str| -> String {
        match t {
            "array" => {
                if let Some(items) = p.get("prefixItems").and_then(Value::as_array) {
                    let list: Vec<String> = items.iter().map(type_of).collect();
                    format!("[{}]", list.join(", "))
                } else {
                    format!("array of {}", p.get("items").map_or("any".into(), type_of))
                }
            }
            other => other.to_string(),
        }
    };
    let base = match p.get("type") {
        Some(Value::String(t)) => one(t),
        Some(Value::Array(ts)) => {
            let list: Vec<String> = ts.iter().filter_map(Value::as_str).map(one).collect();
            list.join(" or ")
        }
        _ => "any".into(),
    };
    let range = |q: &Value| match (q.get("minimum"), q.get("maximum")) {
        (Some(lo), Some(hi)) => format!(" in [{lo}, {hi}]"),
        _ => String::new(),
    };
    let items = p.get("items").map_or(String::new(), &range);
    format!("{base}{}{items}", range(p))
}

/// A description on one table line.
fn one_line(d: &str) -> String {
    d.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .replace('|', "\\|")
}
