//! The OpenAPI 3 document of the HTTP API, built from the route table below. A test checks
//! that every documented operation is routed (and answers something other than 404/405).

use serde_json::{Value, json};

/// One documented operation: (method, path, summary, request-body schema, success (status,
/// description), needs the bearer token).
pub type Operation = (
    &'static str,
    &'static str,
    &'static str,
    Option<&'static str>,
    (u16, &'static str),
    bool,
);

pub const OPERATIONS: &[Operation] = &[
    (
        "post",
        "/v1/jobs",
        "Validate and queue a job spec (body: the job spec). Query: priority, dedupe; header Idempotency-Key.",
        Some("JobSpec"),
        (202, "Queued (200 with existing = true for an existing job)"),
        true,
    ),
    (
        "get",
        "/v1/jobs",
        "List jobs, newest first. Query: state, limit (1..500), cursor.",
        None,
        (200, "A page of jobs"),
        false,
    ),
    (
        "get",
        "/v1/jobs/{id}",
        "A job with its normalized spec.",
        None,
        (200, "The job"),
        false,
    ),
    (
        "get",
        "/v1/jobs/{id}/result",
        "The result document; ?format=csv for the series.",
        None,
        (200, "The result"),
        false,
    ),
    (
        "get",
        "/v1/jobs/{id}/events",
        "Server-Sent Events: snapshot, started, progress, finished.",
        None,
        (200, "An event stream"),
        false,
    ),
    (
        "post",
        "/v1/jobs/{id}/cancel",
        "Cancel a queued or running job.",
        None,
        (200, "The job"),
        true,
    ),
    (
        "post",
        "/v1/design",
        "Design one profile cycle (body: a design spec).",
        Some("DesignSpec"),
        (200, "The design"),
        false,
    ),
    (
        "post",
        "/v1/database",
        "Build or fetch a profile database (body: a database spec).",
        Some("DatabaseSpec"),
        (200, "The database"),
        true,
    ),
    (
        "get",
        "/v1/databases",
        "List stored profile databases.",
        None,
        (200, "Keys, sources, row counts"),
        false,
    ),
    (
        "get",
        "/v1/databases/{key}",
        "A stored profile database.",
        None,
        (200, "The database"),
        false,
    ),
    (
        "post",
        "/v1/linearize",
        "Linearize the smooth-sign model (body: a linearization spec).",
        Some("LinearizeSpec"),
        (200, "A, B, C, D, eigenvalues, controllability"),
        false,
    ),
    ("get", "/healthz", "Liveness.", None, (200, "ok"), false),
    (
        "get",
        "/readyz",
        "Readiness (database reachable, not shutting down).",
        None,
        (200, "ready"),
        false,
    ),
    (
        "get",
        "/metrics",
        "Prometheus metrics.",
        None,
        (200, "Text exposition format"),
        false,
    ),
    (
        "get",
        "/openapi.json",
        "This document.",
        None,
        (200, "OpenAPI 3"),
        false,
    ),
];

pub fn document() -> Value {
    let mut paths = serde_json::Map::new();
    for (method, path, summary, body, (code, desc), auth) in OPERATIONS {
        let mut op = json!({
            "summary": summary,
            "responses": {
                code.to_string(): {"description": desc},
                "400": {"description": "Invalid input: error.field names the JSON path, error.reason says why", "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}},
                "404": {"description": "Unknown id"},
                "500": {"description": "Internal error (details in the server log)"}
            }
        });
        let params: Vec<Value> = path
            .split('/')
            .filter_map(|seg| seg.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
            .map(|name| json!({"name": name, "in": "path", "required": true, "schema": {"type": "string"}}))
            .collect();
        if !params.is_empty() {
            op["parameters"] = Value::Array(params);
        }
        if let Some(schema) = body {
            op["requestBody"] = json!({"required": true, "content": {"application/json": {"schema": {"$ref": format!("#/components/schemas/{schema}")}}}});
        }
        if *auth {
            op["security"] = json!([{"bearer": []}]);
            op["responses"]["401"] =
                json!({"description": "Missing or wrong bearer token (when the server has one)"});
        }
        if *path == "/v1/jobs" && *method == "post" {
            op["responses"]["429"] = json!({"description": "Queue full"});
        }
        paths.entry(path.to_string()).or_insert_with(|| json!({}))[*method] = op;
    }
    let spec_doc = |what: &str| json!({"type": "object", "description": format!("{what}; fields, units and defaults: sim/src/spec.rs and README.md")});
    json!({
        "openapi": "3.0.3",
        "info": {"title": "capsubot", "version": env!("CARGO_PKG_VERSION"), "description": "Capsule-robot simulation jobs. SI units."},
        "paths": paths,
        "components": {
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}},
            "schemas": {
                "JobSpec": spec_doc("A capsubot job spec"),
                "DesignSpec": spec_doc("A profile design spec"),
                "DatabaseSpec": spec_doc("A profile database spec"),
                "LinearizeSpec": spec_doc("A linearization spec"),
                "Error": {"type": "object", "properties": {"error": {"type": "object", "properties": {
                    "code": {"type": "integer"}, "message": {"type": "string"}, "field": {"type": "string"}, "reason": {"type": "string"}}}}}
            }
        }
    })
}
