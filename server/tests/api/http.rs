use std::time::Duration;

use futures::StreamExt;
use serde_json::Value;

use crate::common::*;

/// Reads an SSE stream into (event, data) pairs until the `finished` event.
async fn sse(url: &str) -> Vec<(String, Value)> {
    sse_until(url, 1).await
}

/// Reads an SSE stream into (event, data) pairs until `finishes` `finished` events.
async fn sse_until(url: &str, finishes: usize) -> Vec<(String, Value)> {
    let mut left = finishes;
    let resp = get(url).await;
    assert_eq!(resp.status(), 200);
    assert!(
        resp.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let mut stream = resp.bytes_stream();
    let mut buf = String::new();
    let mut out = Vec::new();
    while let Some(chunk) = stream.next().await {
        buf.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let mut event = String::new();
            let mut data = String::new();
            for line in block.lines() {
                if let Some(e) = line.strip_prefix("event: ") {
                    event = e.to_string();
                } else if let Some(d) = line.strip_prefix("data: ") {
                    data.push_str(d);
                }
            }
            if event.is_empty() {
                continue;
            }
            if event == "finished" {
                left -= 1;
            }
            out.push((event, serde_json::from_str(&data).unwrap()));
            if left == 0 {
                return out;
            }
        }
    }
    panic!("stream ended without a finished event: {out:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_watch_over_sse_and_fetch_the_same_result_as_the_core() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let spec = slow_spec("sse");
    let job = submit(&base, &spec).await;
    // Queued, or already running when an idle worker was handed it.
    assert!(
        ["queued", "running"].contains(&job["state"].as_str().unwrap()),
        "{job}"
    );
    assert_eq!(job["spec_hash"].as_str().unwrap().len(), 64);
    let id = job["id"].as_str().unwrap().to_string();
    let events = sse(&format!("{base}/v1/jobs/{id}/events")).await;
    assert_eq!(events[0].0, "snapshot");
    assert!(
        events.iter().any(|(e, _)| e == "progress"),
        "no progress events: {events:?}"
    );
    let (last, data) = events.last().unwrap();
    assert_eq!(last, "finished");
    assert_eq!(data["state"], "succeeded");
    let progress: Vec<f64> = events
        .iter()
        .filter(|(e, _)| e == "progress")
        .map(|(_, d)| d["fraction"].as_f64().unwrap())
        .collect();
    assert!(progress.windows(2).all(|w| w[1] >= w[0]), "{progress:?}");
    // A watcher that joins after the end gets the snapshot and the terminal event at once.
    let late = sse(&format!("{base}/v1/jobs/{id}/events")).await;
    assert_eq!(
        late.iter().map(|(e, _)| e.as_str()).collect::<Vec<_>>(),
        ["snapshot", "finished"]
    );
    // The stored result is byte for byte the core's local result.
    let local = capsubot_sim::simulate(&capsubot_sim::JobSpec::from_json(&spec).unwrap()).unwrap();
    let body = result_bytes(&base, &id).await;
    assert!(
        body == serde_json::to_vec(&local).unwrap(),
        "result bytes differ from the local run"
    );
    // The job names the spec its result names (the server hashes the spec text it stores).
    assert_eq!(job["spec_hash"].as_str().unwrap(), local.spec_hash);
    // CSV, streamed from the stored columns in chunks, is the local series' CSV byte for byte.
    let csv = get(format!("{base}/v1/jobs/{id}/result?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    assert_eq!(csv.lines().count(), 16002);
    assert!(
        csv == local.series.to_csv(),
        "CSV differs from the local run"
    );
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_specs_are_rejected_with_the_field_and_nothing_is_stored() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let mut v: Value = serde_json::from_str(&example("thesis_triangle_coulomb.json")).unwrap();
    v["plant"]["capsule_mass"] = Value::from(-1);
    for (body, field) in [
        (v.to_string(), "plant.capsule_mass"),
        ("{\"plant\": ".to_string(), "(document)"),
        (
            example("thesis_triangle_coulomb.json")
                .replace("\"rk4\"", "\"x\"")
                .replace("\"dopri5\"", "\"euler\""),
            "integrator.method",
        ),
    ] {
        let r = post_body(format!("{base}/v1/jobs"), body).await;
        assert_eq!(r.status(), 400);
        let e: Value = r.json().await.unwrap();
        assert_eq!(e["field"], field, "{e}");
        assert!(e["detail"].as_str().unwrap().starts_with(field), "{e}");
    }
    // Too many steps for the server's limit: estimated before anything is stored.
    let mut v: Value = serde_json::from_str(&example("thesis_triangle_coulomb.json")).unwrap();
    v["integrator"] = serde_json::json!({"method": "rk4", "dt": 1e-8});
    let r = post_body(format!("{base}/v1/jobs"), v.to_string()).await;
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["field"], "integrator.max_steps", "{e}");
    assert!(
        e["reason"]
            .as_str()
            .unwrap()
            .contains("integration steps, more than the spec's own integrator.max_steps"),
        "{e}"
    );
    let list: Value = get(format!("{base}/v1/jobs")).await.json().await.unwrap();
    assert_eq!(
        list["jobs"].as_array().unwrap().len(),
        0,
        "nothing stored: {list}"
    );
    let r = get(format!("{base}/v1/jobs?state=lost")).await;
    assert_eq!(r.status(), 400);
    let r = post_body(
        format!("{base}/v1/jobs?priorty=5"),
        example("utorque_forward_cycle.json"),
    )
    .await;
    assert_eq!(r.status(), 400, "an unknown query parameter is refused");
    let e: Value = r.json().await.unwrap();
    assert!(e["reason"].as_str().unwrap().contains("priorty"), "{e}");
    let r = get(format!("{base}/v1/jobs?state=lost")).await;
    assert_eq!(r.status(), 400);
    let r = get(format!("{base}/v1/jobs/nope")).await;
    assert_eq!(r.status(), 404);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_running_job_can_be_cancelled_and_the_api_stays_responsive() {
    let s = start_with(|c| c.workers = Some(1)).await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &slow_spec("to cancel")).await;
    wait_for(&base, &id, 20.0, |j| j["state"] == "running").await;
    // The only worker is busy: the HTTP side still answers at once.
    let t0 = std::time::Instant::now();
    let r = get(format!("{base}/healthz")).await;
    assert_eq!(r.status(), 200);
    assert!(t0.elapsed() < Duration::from_secs(2));
    let r = post_body(format!("{base}/v1/jobs/{id}/cancel"), "").await;
    assert_eq!(r.status(), 200);
    let j = wait_for(&base, &id, 20.0, terminal).await;
    assert_eq!(j["state"], "cancelled");
    // Terminal states never change: cancelling again returns it unchanged.
    let again: Value = post_body(format!("{base}/v1/jobs/{id}/cancel"), "")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(again["state"], "cancelled");
    let r = get(format!("{base}/v1/jobs/{id}/result")).await;
    assert_eq!(r.status(), 409);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_429() {
    let s = start_with(|c| {
        c.workers = Some(1);
        c.queue_limit = 1;
    })
    .await;
    let base = format!("http://{}", s.addr);
    let a = submit_id(&base, &slow_spec("a")).await;
    wait_for(&base, &a, 20.0, |j| j["state"] == "running").await;
    let b = submit_id(&base, &slow_spec("b")).await;
    let r = post_body(format!("{base}/v1/jobs"), slow_spec("c")).await;
    assert_eq!(r.status(), 429);
    assert_eq!(r.headers()["retry-after"], "1", "a 429 says when to retry");
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["type"], "/problems/queue-full", "{e}");
    assert!(e["detail"].as_str().unwrap().contains("queue full"), "{e}");
    for id in [&a, &b] {
        post_body(format!("{base}/v1/jobs/{id}/cancel"), "").await;
    }
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_auth_token_guards_mutating_calls() {
    let s = start_with(|c| c.auth_token = Some("s3cret".into())).await;
    let base = format!("http://{}", s.addr);
    let spec = example("utorque_forward_cycle.json");
    let r = post_body(format!("{base}/v1/jobs"), spec.clone()).await;
    assert_eq!(r.status(), 401);
    let r = http()
        .post(format!("{base}/v1/jobs"))
        .bearer_auth("wrong")
        .body(spec.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let r = http()
        .post(format!("{base}/v1/jobs"))
        .bearer_auth("s3cret")
        .body(spec)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let r = get(format!("{base}/v1/jobs")).await;
    assert_eq!(r.status(), 200, "reads stay open");
    let r = post_body(format!("{base}/v1/design"), example("design_utorque.json")).await;
    assert_eq!(r.status(), 200, "pure computations stay open");
    for path in ["/v1/databases", "/v1/database"] {
        let r = post_body(format!("{base}{path}"), example("database_coulomb.json")).await;
        assert_eq!(r.status(), 401, "{path}");
    }
    let batch = format!(
        "{{\"jobs\": [{{\"spec\": {}}}]}}",
        example("utorque_forward_cycle.json")
    );
    let r = post_body(format!("{base}/v1/jobs:batch"), batch).await;
    assert_eq!(r.status(), 401, "a batch is a submission");
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_keys_and_dedupe_return_the_existing_job() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let spec = example("utorque_forward_cycle.json");
    let post = |q: &'static str, key: Option<&'static str>| {
        let mut rb = http().post(format!("{base}/v1/jobs{q}")).body(spec.clone());
        if let Some(k) = key {
            rb = rb.header("Idempotency-Key", k);
        }
        rb.send()
    };
    let a: Value = post("", Some("k1")).await.unwrap().json().await.unwrap();
    let r = post("", Some("k1")).await.unwrap();
    assert_eq!(r.status(), 200);
    let b: Value = r.json().await.unwrap();
    assert_eq!(a["id"], b["id"]);
    assert_eq!(b["existing"], true);
    let c: Value = post("?dedupe=true", None)
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(c["id"], a["id"]);
    let d: Value = post("", None).await.unwrap().json().await.unwrap();
    assert_ne!(
        d["id"], a["id"],
        "without a key or dedupe a new job is created"
    );
    // The same key with another spec is a conflict.
    let r = http()
        .post(format!("{base}/v1/jobs"))
        .header("Idempotency-Key", "k1")
        .body(example("utorque_backward_cycle.json"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_profile_database_is_built_once_and_reused() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let spec = example("thesis_triangle_coulomb.json");
    for _ in 0..2 {
        let id = submit_id(&base, &spec).await;
        let j = wait_for(&base, &id, 60.0, terminal).await;
        assert_eq!(j["state"], "succeeded", "{j}");
    }
    let dbs: Value = get(format!("{base}/v1/databases"))
        .await
        .json()
        .await
        .unwrap();
    let list = dbs["databases"].as_array().unwrap();
    assert_eq!(list.len(), 1, "{dbs}");
    let metrics = get(format!("{base}/metrics")).await.text().await.unwrap();
    assert!(
        metrics.contains("capsubot_databases_built_total 1\n"),
        "{metrics}"
    );
    assert!(
        metrics.contains("capsubot_databases_reused_total 1\n"),
        "{metrics}"
    );
    assert!(
        metrics.contains("capsubot_jobs{state=\"succeeded\"} 2\n"),
        "{metrics}"
    );
    assert!(
        metrics.contains("capsubot_job_duration_seconds_count{outcome=\"succeeded\"} 2\n"),
        "{metrics}"
    );
    // The stored database is fetchable and equals a local build.
    let key = list[0]["key"].as_str().unwrap();
    let body = get(format!("{base}/v1/databases/{key}"))
        .await
        .text()
        .await
        .unwrap();
    let job = capsubot_sim::JobSpec::from_json(&spec)
        .unwrap()
        .normalize()
        .unwrap();
    let local = capsubot_sim::database::build(&capsubot_sim::database::DatabaseSpec::for_job(&job))
        .unwrap();
    assert_eq!(body, serde_json::to_string(&local).unwrap());
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_documented_operation_is_routed() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let doc: Value = get(format!("{base}/openapi.json"))
        .await
        .json()
        .await
        .unwrap();
    assert!(
        doc["openapi"].as_str().unwrap().starts_with("3."),
        "{}",
        doc["openapi"]
    );
    let paths = doc["paths"].as_object().unwrap();
    assert!(paths.len() >= 13, "{:?}", paths.keys());
    assert!(doc["paths"]["/v1/jobs"]["post"]["responses"]["429"].is_object());
    assert!(
        doc["paths"]["/v1/jobs:batch"]["post"]["requestBody"].is_object(),
        "the batch is documented"
    );
    assert!(doc["components"]["securitySchemes"]["bearer"].is_object());
    for (path, ops) in paths {
        for method in ops.as_object().unwrap().keys() {
            let url = format!(
                "{base}{}",
                path.replace("{id}", "00000000-none")
                    .replace("{key}", "none")
            );
            let req = if method == "post" {
                http().post(&url).body("{}")
            } else {
                http().get(&url)
            };
            let r = req.send().await.unwrap();
            let status = r.status().as_u16();
            assert_ne!(status, 405, "{method} {path}");
            if status == 404 {
                let body: Value = r.json().await.unwrap_or_default();
                let detail = body["detail"].as_str().unwrap_or("route");
                assert!(
                    !detail.starts_with("route "),
                    "{method} {path}: 404 is not ours (not routed): {body}"
                );
            }
        }
    }
    let ready = get(format!("{base}/readyz")).await;
    assert_eq!(ready.status(), 200);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn higher_priority_runs_first() {
    let s = start_with(|c| c.workers = Some(1)).await;
    let base = format!("http://{}", s.addr);
    let busy = submit_id(&base, &slow_spec("busy")).await;
    wait_for(&base, &busy, 20.0, |j| j["state"] == "running").await;
    let post = |q: &'static str| {
        http()
            .post(format!("{base}/v1/jobs{q}"))
            .body(example("utorque_forward_cycle.json"))
            .send()
    };
    let low: Value = post("?priority=-5").await.unwrap().json().await.unwrap();
    let high: Value = post("?priority=7").await.unwrap().json().await.unwrap();
    post_body(format!("{base}/v1/jobs/{busy}/cancel"), "").await;
    let low = wait_for(&base, low["id"].as_str().unwrap(), 20.0, terminal).await;
    let high = wait_for(&base, high["id"].as_str().unwrap(), 20.0, terminal).await;
    assert!(
        high["started_at"].as_str().unwrap() <= low["started_at"].as_str().unwrap(),
        "high {high} low {low}"
    );
    assert_eq!(high["priority"], 7);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn numerical_failures_are_final_and_the_step_limit_is_enforced_while_running() {
    // The Coulomb triangle needs at least 1 600 steps (one per max_step) but takes ~28 000.
    let s = start_with(|c| c.max_steps = 20_000).await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &example("thesis_triangle_coulomb.json")).await;
    let j = wait_for(&base, &id, 30.0, terminal).await;
    assert_eq!(j["state"], "failed");
    assert!(
        j["error"].as_str().unwrap().contains("max-steps 20000"),
        "{j}"
    );
    assert_eq!(j["attempts"], 1, "a deterministic failure is not retried");
    // The spec's own step limit is checked at the door against the same estimate...
    let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    v["integrator"] = serde_json::json!({"max_steps": 10});
    let r = post_body(format!("{base}/v1/jobs"), v.to_string()).await;
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["field"], "integrator.max_steps", "{e}");
    assert!(
        e["reason"].as_str().unwrap().contains(
            "at least 19 integration steps, more than the spec's own integrator.max_steps 10"
        ),
        "{e}"
    );
    // ...and, above the estimate (the cycle takes 27 steps), is a numerical failure while
    // running.
    v["integrator"] = serde_json::json!({"max_steps": 20});
    let id = submit_id(&base, &v.to_string()).await;
    let j = wait_for(&base, &id, 30.0, terminal).await;
    assert_eq!(j["state"], "failed");
    assert!(
        j["error"].as_str().unwrap().contains("step limit exceeded"),
        "{j}"
    );
    assert_eq!(j["attempts"], 1);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_leaves_unfinished_jobs_queued_for_the_next_start() {
    let (url, _dir) = temp_db();
    let mut c = capsubot_server::Config::for_tests(&url);
    c.workers = Some(1);
    c.shutdown_grace_seconds = 0.2;
    let s = capsubot_server::start(c.clone()).await.unwrap();
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &slow_spec("interrupted")).await;
    let queued = submit_id(&base, &slow_spec("waiting")).await;
    wait_for(&base, &id, 20.0, |j| j["state"] == "running").await;
    s.shutdown().await.unwrap();
    let store = capsubot_server::store::Store::open(&url).await.unwrap();
    assert_eq!(
        store.get_job(&id).await.unwrap().state,
        capsubot_server::job::JobState::Queued,
        "the running job went back to the queue"
    );
    assert_eq!(
        store.get_job(&queued).await.unwrap().state,
        capsubot_server::job::JobState::Queued
    );
    // The next start runs both to completion.
    let s = capsubot_server::start(c).await.unwrap();
    let base = format!("http://{}", s.addr);
    for j in [&id, &queued] {
        assert_eq!(
            wait_for(&base, j, 60.0, terminal).await["state"],
            "succeeded"
        );
    }
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_bodies_are_refused() {
    let s = start_with(|c| c.body_limit = 1024).await;
    let base = format!("http://{}", s.addr);
    let big = format!("{{\"name\": \"{}\"}}", "x".repeat(4096));
    let r = post_body(format!("{base}/v1/jobs"), big).await;
    assert_eq!(r.status(), 413);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn listing_pages_through_every_job_once() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let mut submitted = Vec::new();
    for i in 0..120 {
        let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
        v["name"] = Value::from(format!("page test {i}"));
        submitted.push(submit_id(&base, &v.to_string()).await);
    }
    let mut seen = Vec::new();
    let mut cursor: Option<String> = None;
    let mut pages = 0;
    loop {
        let url = match &cursor {
            Some(c) => format!("{base}/v1/jobs?limit=50&cursor={c}"),
            None => format!("{base}/v1/jobs?limit=50"),
        };
        let page: Value = get(url).await.json().await.unwrap();
        pages += 1;
        seen.extend(
            page["jobs"]
                .as_array()
                .unwrap()
                .iter()
                .map(|j| j["id"].as_str().unwrap().to_string()),
        );
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(pages, 3);
    submitted.reverse();
    assert_eq!(seen, submitted, "newest first, every job exactly once");
    s.shutdown().await.unwrap();
}

/// One stream follows several jobs: each job's snapshot, progress and finished events, each
/// carrying its id; the stream's ids are checked before anything is watched.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_event_stream_follows_several_jobs() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let ids: Vec<String> = futures::future::join_all((0..3).map(|i| {
        submit_id(
            &base,
            Box::leak(slow_spec(&format!("many {i}")).into_boxed_str()),
        )
    }))
    .await;
    let events = sse_until(&format!("{base}/v1/events?ids={}", ids.join(",")), 3).await;
    for id in &ids {
        let mine: Vec<&str> = events
            .iter()
            .filter(|(_, d)| d["id"] == id.as_str())
            .map(|(e, _)| e.as_str())
            .collect();
        assert_eq!(mine.first(), Some(&"snapshot"), "{id}: {mine:?}");
        assert_eq!(mine.last(), Some(&"finished"), "{id}: {mine:?}");
        assert!(mine.contains(&"progress"), "{id}: {mine:?}");
    }
    assert!(events.iter().all(|(_, d)| d["id"].is_string()));
    let finished: Vec<&Value> = events
        .iter()
        .filter(|(e, _)| e == "finished")
        .map(|(_, d)| d)
        .collect();
    assert!(
        finished.iter().all(|d| d["state"] == "succeeded"),
        "{finished:?}"
    );
    for (query, status, field) in [
        ("ids=".to_string(), 400, Some("ids")),
        (
            format!("ids={}", vec!["x"; 101].join(",")),
            400,
            Some("ids"),
        ),
        (format!("ids={},no-such-job", ids[0]), 404, None),
    ] {
        let r = get(format!("{base}/v1/events?{query}")).await;
        assert_eq!(r.status(), status, "{query}");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["field"].as_str(), field, "{body}");
    }
    s.shutdown().await.unwrap();
}

/// The plots' series windows: a narrow window is every stored sample of it, bit for bit; a
/// wide one its envelope within the asked size; bad columns, windows and sizes are 400s
/// naming the parameter.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn series_windows_are_the_stored_samples_or_their_envelope() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &example("thesis_triangle_coulomb.json")).await;
    assert_eq!(
        wait_for(&base, &id, 60.0, terminal).await["state"],
        "succeeded"
    );
    let stored: Value = serde_json::from_slice(&result_bytes(&base, &id).await).unwrap();
    let t: Vec<f64> = serde_json::from_value(stored["series"]["t"].clone()).unwrap();
    let x: Vec<f64> = serde_json::from_value(stored["series"]["capsule_position"].clone()).unwrap();
    let url = |q: &str| format!("{base}/v1/jobs/{id}/series?{q}");
    let w = get_json(url("columns=capsule_position,force&t0=2.0&t1=2.2")).await;
    assert_eq!(w["decimated"], false);
    assert_eq!(w["rows"].as_u64().unwrap() as usize, t.len());
    let wt: Vec<f64> = serde_json::from_value(w["columns"]["t"].clone()).unwrap();
    let wx: Vec<f64> = serde_json::from_value(w["columns"]["capsule_position"].clone()).unwrap();
    let first = t.iter().position(|&v| v == wt[0]).unwrap();
    assert!(
        t[first] < 2.0 && *wt.last().unwrap() > 2.2,
        "one sample beyond each edge"
    );
    assert_eq!(wt, t[first..first + wt.len()]);
    assert_eq!(wx, x[first..first + wx.len()]);
    let all = get_json(url("columns=capsule_position&points=500")).await;
    assert_eq!(all["decimated"], true);
    let ax: Vec<f64> = serde_json::from_value(all["columns"]["capsule_position"].clone()).unwrap();
    assert!(ax.len() <= 500, "{}", ax.len());
    let max = x.iter().cloned().fold(f64::MIN, f64::max);
    let min = x.iter().cloned().fold(f64::MAX, f64::min);
    assert_eq!(
        ax.iter().cloned().fold(f64::MIN, f64::max),
        max,
        "the envelope keeps the maximum"
    );
    assert_eq!(ax.iter().cloned().fold(f64::MAX, f64::min), min);
    for (q, field) in [
        ("columns=nonsense", "columns"),
        ("columns=force&points=5", "points"),
        ("columns=force&t0=3&t1=1", "t1"),
    ] {
        let r = get(url(q)).await;
        assert_eq!(r.status(), 400, "{q}");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["field"], field, "{q}: {body}");
    }
    s.shutdown().await.unwrap();
}

/// A replayed-input job runs on the server as locally: the same result bytes over HTTP, and
/// a bad segment is a 400 naming it (with its index), stored nowhere.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replayed_input_job_runs_on_the_server_as_locally() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let spec = example("replay_force.json");
    let r = post_body(format!("{base}/v1/jobs?wait=30"), spec.clone()).await;
    assert_eq!(r.status(), 200, "finished within the wait");
    let job: Value = r.json().await.unwrap();
    assert_eq!(job["state"], "succeeded", "{job}");
    let id = job["id"].as_str().unwrap();
    assert!(
        result_bytes(&base, id).await == local_result_bytes(&spec),
        "the server's result differs from the local run"
    );
    let mut bad: Value = serde_json::from_str(&spec).unwrap();
    bad["input"]["force"][2][0] = serde_json::json!(0.09);
    let r = post_body(format!("{base}/v1/jobs"), bad.to_string()).await;
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["field"], "input.force[2][0]", "{e}");
    assert_eq!(job_count(&base).await, 1);
    s.shutdown().await.unwrap();
}

/// A job with `linear_comparison` runs on the server as locally; its linear columns are in
/// the stored series (the plot endpoint serves them) and the job page overlays them and
/// shows the comparison.
#[tokio::test]
async fn a_linear_comparison_job_serves_its_linear_columns() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let spec = example("linear_comparison.json");
    let r = post_body(format!("{base}/v1/jobs?wait=30"), spec.clone()).await;
    assert_eq!(r.status(), 200);
    let job: Value = r.json().await.unwrap();
    let id = job["id"].as_str().unwrap();
    let bytes = result_bytes(&base, id).await;
    assert!(bytes == local_result_bytes(&spec));
    let result: Value = serde_json::from_slice(&bytes).unwrap();
    let lc = &result["summary"]["linear_comparison"];
    assert!(lc["max_abs_difference"].as_f64().unwrap() > 0.0, "{lc}");
    let w = get_json(format!(
        "{base}/v1/jobs/{id}/series?columns=capsule_position_linear,inner_velocity_linear&points=20000"
    ))
    .await;
    assert_eq!(
        w["columns"]["capsule_position_linear"], result["series"]["capsule_position_linear"],
        "every stored sample of the linear column"
    );
    let page = get(format!("{base}/jobs/{id}")).await.text().await.unwrap();
    assert!(page.contains("data-linear=\"1\""));
    assert!(page.contains("linear model: max / RMS"));
    let csv = get(format!("{base}/v1/jobs/{id}/result?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    assert!(
        csv.lines()
            .next()
            .unwrap()
            .ends_with("capsule_position_linear,capsule_velocity_linear,inner_position_linear,inner_velocity_linear")
    );
    s.shutdown().await.unwrap();
}

/// A sampled controller with a noisy inner sensor runs on the server as locally; the
/// readings are a stored column and the job page overlays them.
#[tokio::test]
async fn a_sampled_job_with_sensors_serves_its_readings() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let mut spec: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    spec["controller"] =
        serde_json::json!({"law": "feedback_linearization", "sample_time": 1e-3, "delay": 2e-4});
    spec["sensors"] =
        serde_json::json!({"inner_position": {"noise_sd": 1e-5, "quantization": 1e-6}, "seed": 3});
    let spec = spec.to_string();
    let r = post_body(format!("{base}/v1/jobs?wait=30"), spec.clone()).await;
    assert_eq!(r.status(), 200);
    let job: Value = r.json().await.unwrap();
    let id = job["id"].as_str().unwrap();
    let bytes = result_bytes(&base, id).await;
    assert!(
        bytes == local_result_bytes(&spec),
        "the server's result differs from the local run"
    );
    let result: Value = serde_json::from_slice(&bytes).unwrap();
    let w = get_json(format!(
        "{base}/v1/jobs/{id}/series?columns=inner_position_measured&points=20000"
    ))
    .await;
    assert_eq!(
        w["columns"]["inner_position_measured"],
        result["series"]["inner_position_measured"]
    );
    let page = get(format!("{base}/jobs/{id}")).await.text().await.unwrap();
    assert!(page.contains("data-measured=\"1\""));
    let mut bad: Value = serde_json::from_str(&spec).unwrap();
    bad["controller"]["delay"] = serde_json::json!(2.0);
    let r = post_body(format!("{base}/v1/jobs"), bad.to_string()).await;
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["field"], "controller.delay", "{e}");
    s.shutdown().await.unwrap();
}

/// A frictionless contact with members it does not have is refused like any other law, in
/// every body that takes friction (jobs, linearizations, databases), and nothing is stored.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frictionless_block_with_unknown_members_is_refused_everywhere() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let none = serde_json::json!({"model": "none", "mu": 0.3, "bogus": 1});
    for (path, example_file) in [
        ("/v1/jobs", "utorque_forward_cycle.json"),
        ("/v1/linearize", "linearize_coulomb.json"),
        ("/v1/databases", "database_coulomb.json"),
    ] {
        let mut spec: Value = serde_json::from_str(&example(example_file)).unwrap();
        spec["friction"]["inner"] = none.clone();
        let r = post_body(format!("{base}{path}"), spec.to_string()).await;
        assert_eq!(r.status(), 400, "{path}");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["field"], "friction.inner.bogus", "{path}: {body}");
    }
    assert_eq!(job_count(&base).await, 0);
    s.shutdown().await.unwrap();
}
