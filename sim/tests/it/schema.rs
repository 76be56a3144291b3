//! The published JSON Schemas agree with the parser: every example is valid under its
//! schema, and documents the parser refuses for their shape (unknown fields, values outside a
//! closed set, missing fields, wrong types) the schema refuses too. docs/spec.md is generated
//! from the schemas (`CAPSUBOT_BLESS=1` rewrites it).

use capsubot_sim::schema::{self, SpecKind};
use serde_json::{Value, json};

use crate::common::example;

fn validator(kind: SpecKind) -> jsonschema::Validator {
    jsonschema::validator_for(&schema::json_schema(kind)).unwrap()
}

fn kind_of(file: &str) -> SpecKind {
    if file.starts_with("design_") {
        SpecKind::Design
    } else if file.starts_with("database_") {
        SpecKind::Database
    } else if file.starts_with("linearize_") {
        SpecKind::Linearize
    } else if file.starts_with("fit_") {
        SpecKind::Fit
    } else {
        SpecKind::Job
    }
}

/// Whether the parser of `kind` accepts the document's shape (before range checks).
fn parses(kind: SpecKind, v: &Value) -> bool {
    let text = v.to_string();
    match kind {
        SpecKind::Job => capsubot_sim::JobSpec::from_json(&text).is_ok(),
        SpecKind::Design => capsubot_sim::profile::DesignSpec::from_json(&text).is_ok(),
        SpecKind::Database => capsubot_sim::database::DatabaseSpec::from_json(&text).is_ok(),
        SpecKind::Linearize => capsubot_sim::linearize::LinearizeSpec::from_json(&text).is_ok(),
        SpecKind::Fit => capsubot_sim::fit::FitSpec::from_json(&text).is_ok(),
    }
}

#[test]
fn every_example_is_valid_under_its_schema() {
    let dir = format!("{}/../examples", env!("CARGO_MANIFEST_DIR"));
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let file = path.file_name().unwrap().to_str().unwrap().to_string();
        let kind = kind_of(&file);
        let v: Value = serde_json::from_str(&example(&file)).unwrap();
        let errors: Vec<String> = validator(kind)
            .iter_errors(&v)
            .map(|e| e.to_string())
            .collect();
        assert!(
            errors.is_empty(),
            "{file} under {}: {errors:?}",
            kind.name()
        );
        assert!(parses(kind, &v), "{file} parses");
        checked += 1;
    }
    assert!(checked >= 10, "{checked} examples");
}

/// A change to a valid document.
type Edit = Box<dyn Fn(&mut Value)>;

#[test]
fn documents_the_parser_refuses_the_schema_refuses() {
    let base: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    let edits: Vec<(&str, Edit)> = vec![
        (
            "an unknown top-level field",
            Box::new(|v| v["priorty"] = json!(1)),
        ),
        (
            "an unknown nested field",
            Box::new(|v| v["plant"]["mass"] = json!(1.0)),
        ),
        (
            "a method outside the closed set",
            Box::new(|v| v["integrator"] = json!({"method": "euler"})),
        ),
        (
            "a friction model outside the set",
            Box::new(|v| v["friction"]["ground"] = json!({"model": "magic", "mu": 0.1})),
        ),
        (
            "a field of another friction model",
            Box::new(|v| {
                v["friction"]["ground"] = json!({"model": "coulomb", "mu": 0.1, "sigma0": 1.0})
            }),
        ),
        (
            "a missing required block",
            Box::new(|v| {
                v.as_object_mut().unwrap().remove("plant");
            }),
        ),
        (
            "a number given as a string",
            Box::new(|v| v["plant"]["capsule_mass"] = json!("0.4")),
        ),
        (
            "a count given as a fraction",
            Box::new(|v| v["motion"][0]["cycles"] = json!(1.5)),
        ),
    ];
    let job = validator(SpecKind::Job);
    assert!(job.is_valid(&base) && parses(SpecKind::Job, &base));
    for (what, edit) in edits {
        let mut v = base.clone();
        edit(&mut v);
        assert!(!parses(SpecKind::Job, &v), "the parser refuses {what}");
        assert!(!job.is_valid(&v), "the schema refuses {what}: {v}");
    }
}

/// The plausible ranges `normalize` checks are the schema's `minimum`/`maximum`: a value just
/// outside is refused by both, the bounds themselves are accepted by both.
#[test]
fn the_schemas_state_the_ranges_that_normalize_checks() {
    assert_eq!(schema::unmatched_ranges(), Vec::<String>::new());
    let base: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    let job = validator(SpecKind::Job);
    let normalizes = |v: &Value| {
        capsubot_sim::JobSpec::from_json(&v.to_string())
            .and_then(|s| s.normalize())
            .is_ok()
    };
    let lugre = json!({"model": "lugre", "mu": 0.1, "sigma0": 1e5, "sigma1": 316.0, "sigma2": 0.4});
    let cases: Vec<(&str, Edit, Edit)> = vec![
        (
            "plant.capsule_mass",
            Box::new(|v| v["plant"]["capsule_mass"] = json!(1e3)),
            Box::new(|v| v["plant"]["capsule_mass"] = json!(1.001e3)),
        ),
        (
            "integrator.rtol",
            Box::new(|v| v["integrator"] = json!({"rtol": 1.0})),
            Box::new(|v| v["integrator"] = json!({"rtol": 1.5})),
        ),
        (
            "motion[0].accelerations[1]",
            Box::new(|v| v["motion"][0]["accelerations"][1] = json!(1e5)),
            Box::new(|v| v["motion"][0]["accelerations"][1] = json!(2e5)),
        ),
        (
            "friction.ground.sigma0",
            {
                let l = lugre.clone();
                Box::new(move |v| {
                    v["friction"]["ground"] = l.clone();
                    v["friction"]["ground"]["sigma0"] = json!(1e12);
                })
            },
            {
                let l = lugre.clone();
                Box::new(move |v| {
                    v["friction"]["ground"] = l.clone();
                    v["friction"]["ground"]["sigma0"] = json!(2e12);
                })
            },
        ),
    ];
    for (field, inside, outside) in cases {
        let (mut a, mut b) = (base.clone(), base.clone());
        inside(&mut a);
        outside(&mut b);
        assert!(
            job.is_valid(&a) && normalizes(&a),
            "{field} at its bound is accepted"
        );
        assert!(
            !normalizes(&b),
            "normalize refuses {field} beyond its bound"
        );
        assert!(
            !job.is_valid(&b),
            "the schema refuses {field} beyond its bound"
        );
    }
}

#[test]
fn the_schemas_carry_the_units_and_defaults_of_the_fields() {
    let s = schema::json_schema(SpecKind::Job);
    let text = s.to_string();
    assert_eq!(s["$schema"], "https://json-schema.org/draft/2020-12/schema");
    for needle in ["[kg]", "[m/s]", "[N s/m]", "\"default\":1e-8"] {
        assert!(text.contains(needle), "the job schema mentions {needle}");
    }
    for kind in SpecKind::ALL {
        assert_eq!(SpecKind::from_name(kind.name()), Some(kind));
        assert!(schema::openapi_components().contains_key(kind.type_name()));
    }
}

#[test]
fn the_spec_reference_is_generated_from_the_schemas() {
    let path = format!("{}/../docs/spec.md", env!("CARGO_MANIFEST_DIR"));
    let generated = schema::markdown();
    if std::env::var_os("CAPSUBOT_BLESS").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "docs/spec.md differs from schema::markdown(); run with CAPSUBOT_BLESS=1 to rewrite it"
    );
}
