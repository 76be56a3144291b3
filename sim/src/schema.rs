//! The JSON Schemas (draft 2020-12) of the specs users write: job, design, database and
//! linearization. Generated from the Rust types that parse them (schemars, the deserialize
//! side), so the published schema and the parser agree on every name, type, required field,
//! closed set and default; doc comments, units included, become the descriptions. The
//! plausible ranges are checked by `normalize` and tabled in docs/spec-ranges.md.

use schemars::generate::SchemaSettings;
use serde_json::{Map, Value};

use crate::database::DatabaseSpec;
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
}

impl SpecKind {
    pub const ALL: [SpecKind; 4] = [
        SpecKind::Job,
        SpecKind::Design,
        SpecKind::Database,
        SpecKind::Linearize,
    ];

    /// The schema's name: its file is `{name}.json`.
    pub fn name(self) -> &'static str {
        match self {
            SpecKind::Job => "job",
            SpecKind::Design => "design",
            SpecKind::Database => "database",
            SpecKind::Linearize => "linearize",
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
    };
    schema.to_value()
}

/// Every spec and every part of one, as OpenAPI 3.1 components (their references point to
/// `#/components/schemas/...`), keyed by type name.
pub fn openapi_components() -> Map<String, Value> {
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
    g.take_definitions(true)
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
    match p.get("type") {
        Some(Value::String(t)) => one(t),
        Some(Value::Array(ts)) => {
            let list: Vec<String> = ts.iter().filter_map(Value::as_str).map(one).collect();
            list.join(" or ")
        }
        _ => "any".into(),
    }
}

/// A description on one table line.
fn one_line(d: &str) -> String {
    d.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .replace('|', "\\|")
}
