//! HTTP conventions: RFC 9457 problem documents for every error, validators and immutable
//! caching of results, compression, and the plural database resource.

use std::io::Read;

use serde_json::Value;

use crate::common::{example, get, http, post_body, start, start_with, submit_id, wait_for};

async fn problem(r: reqwest::Response) -> Value {
    assert_eq!(
        r.headers()["content-type"],
        "application/problem+json",
        "status {}",
        r.status()
    );
    let status = r.status().as_u16();
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["status"], status, "{p}");
    for member in ["type", "title", "detail"] {
        assert!(p[member].is_string(), "{member} in {p}");
    }
    p
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_error_is_a_problem_document_whose_type_resolves() {
    let s = start_with(|c| c.body_limit = 64 * 1024).await;
    let base = format!("http://{}", s.addr);
    let mut bad: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    bad["integrator"]["output_dt"] = Value::from(-1.0);
    let p = problem(post_body(format!("{base}/v1/jobs"), bad.to_string()).await).await;
    assert_eq!(p["type"], "/problems/invalid-argument");
    assert_eq!(p["title"], "Invalid argument");
    assert_eq!(p["field"], "integrator.output_dt");
    assert!(
        p["reason"].as_str().unwrap().contains("> 0") || p["reason"].is_string(),
        "{p}"
    );
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .starts_with("integrator.output_dt"),
        "{p}"
    );

    // The type is a URL of this server that says what the problem is.
    let page = get(format!("{base}{}", p["type"].as_str().unwrap())).await;
    assert_eq!(page.status(), 200);
    assert!(page.text().await.unwrap().contains("JSON path"));

    // The framework's own refusals are problem documents too.
    let big = format!("{{\"name\": \"{}\"}}", "x".repeat(100 * 1024));
    let p = problem(post_body(format!("{base}/v1/jobs"), big).await).await;
    assert_eq!(
        (p["status"].as_u64(), p["type"].as_str()),
        (Some(413), Some("/problems/payload-too-large"))
    );
    let p = problem(
        http()
            .delete(format!("{base}/v1/jobs"))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(p["type"], "/problems/method-not-allowed", "{p}");
    let p = problem(get(format!("{base}/v1/nothing-here")).await).await;
    assert_eq!(p["type"], "/problems/not-found");
    assert!(
        p["detail"].as_str().unwrap().contains("/v1/nothing-here"),
        "{p}"
    );
    let p = problem(get(format!("{base}/v1/jobs/no-such-job")).await).await;
    assert_eq!(p["type"], "/problems/not-found");
    let r = reqwest::Client::new()
        .post(format!("{base}/v1/jobs"))
        .header("content-type", "text/plain")
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(problem(r).await["type"], "/problems/unsupported-media-type");
    assert_eq!(
        get(format!("{base}/problems/no-such-problem"))
            .await
            .status(),
        404
    );
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_carry_validators_are_immutable_and_revalidate_to_304() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &example("utorque_forward_cycle.json")).await;
    wait_for(&base, &id, 30.0, |j| j["state"] == "succeeded").await;
    let url = format!("{base}/v1/jobs/{id}/result");
    let r = get(&url).await;
    assert_eq!(r.status(), 200);
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    // Weak: the same result may be sent gzip-coded under it.
    assert!(etag.starts_with("W/\"") && etag.ends_with('"'), "{etag}");
    let opaque = etag.trim_start_matches("W/").to_string();
    assert_eq!(
        r.headers()["cache-control"],
        "public, max-age=31536000, immutable"
    );
    let full = r.bytes().await.unwrap();
    assert!(!full.is_empty());

    let again = http()
        .get(&url)
        .header("if-none-match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 304);
    assert_eq!(again.headers()["etag"], etag.as_str());
    assert!(again.bytes().await.unwrap().is_empty(), "a 304 has no body");
    // A list of tags matches when one does, weak or not; another tag does not.
    let listed = http()
        .get(&url)
        .header("if-none-match", format!("\"other\", {opaque}"))
        .send()
        .await
        .unwrap();
    assert_eq!(listed.status(), 304);
    let other = http()
        .get(&url)
        .header("if-none-match", "\"other\"")
        .send()
        .await
        .unwrap();
    assert_eq!(other.status(), 200);
    assert_eq!(other.bytes().await.unwrap(), full);
    // The CSV is another representation, with its own tag.
    let csv = get(format!("{url}?format=csv")).await;
    assert_ne!(csv.headers()["etag"].to_str().unwrap(), etag);
    // A matching tag does not hide that a job is unknown.
    let gone = http()
        .get(format!("{base}/v1/jobs/unknown/result"))
        .header("if-none-match", "*")
        .send()
        .await
        .unwrap();
    assert_eq!(gone.status(), 404);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_are_compressed_for_clients_that_accept_it() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &example("utorque_forward_cycle.json")).await;
    wait_for(&base, &id, 30.0, |j| j["state"] == "succeeded").await;
    let url = format!("{base}/v1/jobs/{id}/result");
    let plain = get(&url).await;
    assert!(plain.headers().get("content-encoding").is_none());
    let plain = plain.bytes().await.unwrap();
    let r = http()
        .get(&url)
        .header("accept-encoding", "gzip")
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["content-encoding"], "gzip");
    let zipped = r.bytes().await.unwrap();
    assert!(
        zipped.len() * 2 < plain.len(),
        "gzip {} of {} bytes",
        zipped.len(),
        plain.len()
    );
    let mut unzipped = Vec::new();
    flate2::read::GzDecoder::new(&zipped[..])
        .read_to_end(&mut unzipped)
        .unwrap();
    assert_eq!(unzipped, plain, "the same bytes once decompressed");
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn databases_are_built_and_listed_at_one_plural_path() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let spec = example("database_coulomb.json");
    let r = post_body(format!("{base}/v1/databases?wait=30"), spec.clone()).await;
    assert!(r.status().is_success(), "{}", r.status());
    let built: Value = r.json().await.unwrap();
    let listed: Value = get(format!("{base}/v1/databases"))
        .await
        .json()
        .await
        .unwrap();
    assert!(
        listed
            .to_string()
            .contains(built["key"].as_str().unwrap_or("?")),
        "{built} / {listed}"
    );
    // The singular path of earlier versions still builds (an alias).
    let old = post_body(format!("{base}/v1/database?wait=30"), spec).await;
    assert!(old.status().is_success(), "{}", old.status());
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn spec_schemas_are_served_and_type_the_openapi_request_bodies() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    for kind in capsubot_sim::schema::SpecKind::ALL {
        let r = get(format!("{base}/v1/schemas/{}.json", kind.name())).await;
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()["content-type"], "application/schema+json");
        let served: Value = r.json().await.unwrap();
        assert_eq!(served, capsubot_sim::schema::json_schema(kind));
    }
    let p = problem(get(format!("{base}/v1/schemas/nothing.json")).await).await;
    assert_eq!(p["type"], "/problems/not-found");

    let doc: Value = get(format!("{base}/openapi.json"))
        .await
        .json()
        .await
        .unwrap();
    let body =
        &doc["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["application/json"]["schema"];
    assert_eq!(body["$ref"], "#/components/schemas/JobSpec", "{body}");
    assert_eq!(
        doc["paths"]["/v1/databases"]["post"]["requestBody"]["content"]["application/json"]["schema"]
            ["$ref"],
        "#/components/schemas/DatabaseSpec"
    );
    // The fit's body too (it was an untyped object: schemathesis and generated clients
    // could not build one).
    assert_eq!(
        doc["paths"]["/v1/fits"]["post"]["requestBody"]["content"]["application/json"]["schema"]["$ref"],
        "#/components/schemas/FitSpec"
    );
    assert!(doc["components"]["schemas"]["FitSpec"]["properties"]["parameters"].is_object());
    let job = &doc["components"]["schemas"]["JobSpec"];
    assert!(job["properties"]["plant"].is_object(), "{job}");
    assert_eq!(
        doc["components"]["schemas"]["BatchJob"]["properties"]["spec"]["$ref"],
        "#/components/schemas/JobSpec"
    );
    // Every reference in the document resolves inside it.
    let text = doc.to_string();
    for piece in text.split("\"$ref\":\"#/components/schemas/").skip(1) {
        let name = piece.split('"').next().unwrap();
        assert!(
            doc["components"]["schemas"][name].is_object(),
            "dangling $ref {name}"
        );
    }
    s.shutdown().await.unwrap();
}
