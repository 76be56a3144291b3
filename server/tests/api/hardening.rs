//! The door: every request that would make the server spend too much is refused before any
//! work, every bad input names its field, and every answer carries the security headers.

use capsubot_proto::v1 as pb;
use capsubot_sim::footprint;
use serde_json::{Value, json};

use crate::common::*;

async fn rejected(base: &str, body: String) -> Value {
    let r = post_body(format!("{base}/v1/jobs"), body).await;
    assert_eq!(r.status(), 400);
    r.json().await.unwrap()
}

async fn database_count(base: &str) -> usize {
    get_json(format!("{base}/v1/databases")).await["databases"]
        .as_array()
        .unwrap()
        .len()
}

fn edited(file: &str, edit: impl Fn(&mut Value)) -> String {
    let mut v: Value = serde_json::from_str(&example(file)).unwrap();
    edit(&mut v);
    v.to_string()
}

/// The memory bomb: 13 s sampled every microsecond (~13 million samples).
fn memory_bomb() -> String {
    edited("utorque_forward_cycle.json", |v| {
        v["duration"] = json!(13);
        v["motion"][0]["cycles"] = json!(100_000);
        v["integrator"] = json!({"output_dt": 1e-6});
    })
}

fn bytes_of(spec: &str) -> u64 {
    let s = capsubot_sim::JobSpec::from_json(spec)
        .unwrap()
        .normalize()
        .unwrap();
    footprint::estimate(&s).bytes()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_memory_bomb_is_refused_at_the_door_and_a_job_just_under_the_limit_runs() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let e = rejected(&base, memory_bomb()).await;
    assert_eq!(e["field"], "integrator.output_dt", "{e}");
    let reason = e["reason"].as_str().unwrap();
    assert!(
        reason.contains("13000001 samples x 10 columns")
            && reason.contains("max-result-bytes 268435456"),
        "{e}"
    );
    assert_eq!(job_count(&base).await, 0, "nothing stored");
    s.shutdown().await.unwrap();

    // A server whose limit is exactly one job's estimate runs it, and refuses a job with
    // slightly finer sampling.
    let under = edited("utorque_forward_cycle.json", |v| {
        v["motion"][0]["cycles"] = json!(3);
        v["integrator"] = json!({"output_dt": 1e-4});
    });
    let over = edited("utorque_forward_cycle.json", |v| {
        v["motion"][0]["cycles"] = json!(3);
        v["integrator"] = json!({"output_dt": 0.9e-4});
    });
    let limit = bytes_of(&under);
    assert!(bytes_of(&over) > limit);
    let s = start_with(|c| c.max_result_bytes = limit).await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &under).await;
    let j = wait_for(&base, &id, 30.0, terminal).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    let body = result_bytes(&base, &id).await;
    assert!(
        body.len() as u64 <= limit,
        "the estimate bounds the served document"
    );
    let e = rejected(&base, over).await;
    assert_eq!(e["field"], "integrator.output_dt", "{e}");
    let m = get(format!("{base}/metrics")).await.text().await.unwrap();
    assert!(m.contains("capsubot_jobs_rejected_limits_total 1\n"), "{m}");
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_huge_grid_is_refused_at_submission_and_by_the_database_endpoint() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let grid = json!({"small": [1, 1001, 1], "big": [1, 1001, 1]});
    let e = rejected(
        &base,
        edited("thesis_triangle_coulomb.json", |v| {
            v["planner"]["utorque_grid"] = grid.clone()
        }),
    )
    .await;
    assert_eq!(e["field"], "planner.utorque_grid", "{e}");
    assert!(
        e["reason"].as_str().unwrap().contains("1002274 rows")
            && e["reason"]
                .as_str()
                .unwrap()
                .contains("max-database-rows 100000"),
        "{e}"
    );
    let r = post_body(
        format!("{base}/v1/databases"),
        edited("database_coulomb.json", |v| {
            v["utorque_grid"] = grid.clone()
        }),
    )
    .await;
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["field"], "utorque_grid", "{e}");
    assert_eq!(database_count(&base).await, 0, "nothing stored");
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_documents_and_fields_are_named_and_nothing_is_stored() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let spec = example("utorque_forward_cycle.json");
    // Trailing data.
    for body in [format!("{spec} xyz"), format!("{spec}{spec}")] {
        let e = rejected(&base, body).await;
        assert_eq!(e["field"], "(document)");
        assert!(
            e["reason"]
                .as_str()
                .unwrap()
                .starts_with("invalid JSON: trailing characters at line"),
            "{e}"
        );
    }
    // A null inside a tagged friction block names the field.
    let e = rejected(
        &base,
        edited("utorque_forward_cycle.json", |v| {
            v["friction"]["inner"]["mu"] = Value::Null
        }),
    )
    .await;
    assert_eq!(e["field"], "friction.inner.mu", "{e}");
    // Absurd but finite values.
    for (ptr, field) in [
        ("/plant/capsule_mass", "plant.capsule_mass"),
        ("/friction/ground/mu", "friction.ground.mu"),
        ("/motion/0/accelerations/1", "motion[0].accelerations[1]"),
    ] {
        let e = rejected(
            &base,
            edited("utorque_forward_cycle.json", |v| {
                *v.pointer_mut(ptr).unwrap() = json!(1e308)
            }),
        )
        .await;
        assert_eq!(e["field"], field, "{e}");
        assert!(e["reason"].as_str().unwrap().contains("must be within"));
    }
    // Names are bounded.
    let e = rejected(
        &base,
        edited("utorque_forward_cycle.json", |v| {
            v["name"] = json!("x".repeat(3_900_000))
        }),
    )
    .await;
    assert_eq!(e["field"], "name", "{e}");
    // Idempotency keys: visible ASCII, at most 200 characters.
    for key in ["clé", "a b", &"k".repeat(201)] {
        let r = http()
            .post(format!("{base}/v1/jobs"))
            .header(
                "idempotency-key",
                reqwest::header::HeaderValue::from_bytes(key.as_bytes()).unwrap(),
            )
            .body(spec.clone())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 400, "key {key:?}");
        let e: Value = r.json().await.unwrap();
        assert!(
            e["field"]
                .as_str()
                .unwrap()
                .eq_ignore_ascii_case("idempotency-key")
                || e["field"] == "idempotency_key",
            "{e}"
        );
    }
    // Non-JSON content types (a cross-site form or text/plain POST) are refused.
    for ct in [
        "text/plain",
        "application/x-www-form-urlencoded",
        "multipart/form-data; boundary=x",
    ] {
        for path in ["/v1/jobs", "/v1/design", "/v1/databases", "/v1/linearize"] {
            let r = reqwest::Client::new()
                .post(format!("{base}{path}"))
                .header("content-type", ct)
                .body(spec.clone())
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 415, "{ct} {path}");
        }
    }
    let r = reqwest::Client::new()
        .post(format!("{base}/v1/jobs"))
        .body(spec.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415, "no content type at all");
    let r = reqwest::Client::new()
        .post(format!("{base}/v1/jobs"))
        .header("content-type", "application/json; charset=utf-8")
        .body(spec.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202, "JSON with a charset is fine");
    assert_eq!(
        job_count(&base).await,
        1,
        "only the last submission was stored"
    );
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_refuses_undecodable_messages_and_trailing_data_as_invalid_argument() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    // A frame whose payload is not a protobuf message (field 15, wire type 7 does not exist).
    let frame: Vec<u8> = vec![0, 0, 0, 0, 4, 0xff, 0xff, 0xff, 0xff];
    let client = reqwest::Client::builder()
        .http2_prior_knowledge()
        .build()
        .unwrap();
    let r = client
        .post(format!("{base}/capsubot.v1.SimulationService/SubmitJob"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(frame)
        .send()
        .await
        .unwrap();
    let status = r
        .headers()
        .get("grpc-status")
        .map(|v| v.to_str().unwrap().to_string());
    assert_eq!(
        status.as_deref(),
        Some("3"),
        "INVALID_ARGUMENT: {:?}",
        r.headers()
    );

    let mut c = pb::simulation_service_client::SimulationServiceClient::connect(base.clone())
        .await
        .unwrap();
    let spec = example("utorque_forward_cycle.json");
    for bad in [format!("{spec} xyz"), "{\n \"plant\": ,}".to_string()] {
        let e = c
            .submit_job(pb::SubmitJobRequest {
                spec_json: bad,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(
            e.message().starts_with("(document): invalid JSON:") && e.message().contains("line"),
            "{}",
            e.message()
        );
    }
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_answer_carries_the_security_headers() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    for path in ["/", "/databases", "/v1/jobs", "/v1/jobs/nope"] {
        let r = get(format!("{base}{path}")).await;
        let h = r.headers();
        let csp = h["content-security-policy"].to_str().unwrap();
        assert!(
            csp.contains("default-src 'none'") && csp.contains("frame-ancestors 'none'"),
            "{csp}"
        );
        assert!(csp.contains(&capsubot_server::guard::csp_hash(
            capsubot_server::dashboard::LIVE_SCRIPT
        )));
        assert_eq!(h["x-content-type-options"], "nosniff");
        assert_eq!(h["x-frame-options"], "DENY");
    }
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn read_authentication_guards_specs_results_and_the_dashboard() {
    let s = start_with(|c| {
        c.auth_token = Some("s3cret".into());
        c.auth_reads = true;
    })
    .await;
    let base = format!("http://{}", s.addr);
    let bare = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    for path in ["/v1/jobs", "/v1/databases", "/openapi.json"] {
        let r = bare.get(format!("{base}{path}")).send().await.unwrap();
        assert_eq!(r.status(), 401, "{path}");
    }
    for path in ["/healthz", "/readyz", "/metrics", "/login"] {
        let r = bare.get(format!("{base}{path}")).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path} stays open");
    }
    let r = bare.get(format!("{base}/")).send().await.unwrap();
    assert_eq!(r.status(), 303);
    assert_eq!(r.headers()["location"], "/login");
    let r = bare
        .get(format!("{base}/v1/jobs"))
        .bearer_auth("s3cret")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // Signing in keeps the token in an HttpOnly cookie that opens the dashboard.
    let r = bare
        .post(format!("{base}/login"))
        .form(&[("token", "wrong")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let r = bare
        .post(format!("{base}/login"))
        .form(&[("token", "s3cret")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 303);
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    // A signed session that expires, never the token itself.
    assert!(cookie.contains("Max-Age=43200"), "{cookie}");
    assert!(!cookie.contains("s3cret"), "{cookie}");
    let pair = cookie.split(';').next().unwrap().to_string();
    for forged in ["capsubot_token=s3cret", "capsubot_session=s3cret"] {
        let r = bare
            .get(format!("{base}/v1/jobs"))
            .header("cookie", forged)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 401, "{forged}");
    }
    let r = bare
        .get(format!("{base}/"))
        .header("cookie", &pair)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // The cookie opens reads only: a mutation needs the bearer header.
    let r = bare
        .post(format!("{base}/v1/jobs"))
        .header("cookie", &pair)
        .header("content-type", "application/json")
        .body(example("utorque_forward_cycle.json"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    // gRPC reads need the token too.
    let mut c = pb::simulation_service_client::SimulationServiceClient::connect(base.clone())
        .await
        .unwrap();
    let e = c
        .list_jobs(pb::ListJobsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated);
    let mut req = tonic::Request::new(pb::ListJobsRequest::default());
    req.metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    c.list_jobs(req).await.unwrap();
    s.shutdown().await.unwrap();
}

/// A simulated database slow enough to watch and cancel: RK4 at 1 us on every row.
fn slow_database() -> String {
    edited("database_coulomb.json", |v| {
        v["source"] = json!("simulated");
        v["integrator"] = json!({"method": "rk4", "dt": 1e-6});
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn database_builds_are_jobs_with_progress_cancel_and_a_bounded_wait() {
    let s = start_with(|c| c.max_steps = 2_000_000_000).await;
    let base = format!("http://{}", s.addr);
    // wait=0: the build is queued as a job and answered at once with 202 and its id.
    let r = post_body(format!("{base}/v1/databases?wait=0"), slow_database()).await;
    assert_eq!(r.status(), 202);
    let j: Value = r.json().await.unwrap();
    assert_eq!(j["kind"], "database", "{j}");
    let id = j["id"].as_str().unwrap().to_string();
    // The same request again joins the same job instead of building twice.
    let again: Value = post_body(format!("{base}/v1/databases?wait=0"), slow_database())
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(again["id"], id.as_str());
    // Progress arrives as rows are built (SSE, the same stream as simulations).
    let mut events = http()
        .get(format!("{base}/v1/jobs/{id}/events"))
        .send()
        .await
        .unwrap();
    let mut seen = String::new();
    while !seen.contains("event: progress") {
        let chunk = tokio::time::timeout(std::time::Duration::from_secs(30), events.chunk())
            .await
            .expect("progress within 30 s")
            .unwrap()
            .expect("stream open");
        seen.push_str(&String::from_utf8_lossy(&chunk));
    }
    assert!(seen.contains("\"fraction\":"), "{seen}");
    // Cancellable like any job.
    let r = post_body(format!("{base}/v1/jobs/{id}/cancel"), "").await;
    assert_eq!(r.status(), 200);
    let j = wait_for(&base, &id, 30.0, terminal).await;
    assert_eq!(j["state"], "cancelled", "{j}");
    assert_eq!(database_count(&base).await, 0, "nothing stored");
    // A bad wait is named.
    let r = post_body(
        format!("{base}/v1/databases?wait=301"),
        example("database_coulomb.json"),
    )
    .await;
    assert_eq!(r.status(), 400);
    // A small build within the wait answers 200 with the database, the same as a local build;
    // its job's result is the same database.
    let small = edited("database_coulomb.json", |v| {
        v["source"] = json!("simulated")
    });
    let r = post_body(format!("{base}/v1/databases?wait=60"), small.clone()).await;
    assert_eq!(r.status(), 200);
    let served: Value = r.json().await.unwrap();
    let spec = capsubot_sim::database::DatabaseSpec::from_json(&small)
        .unwrap()
        .normalize()
        .unwrap();
    let local = serde_json::to_value(capsubot_sim::database::build(&spec).unwrap()).unwrap();
    assert_eq!(served, local);
    let page: Value = get_json(format!("{base}/v1/jobs?limit=10")).await;
    let done = page["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|j| j["kind"] == "database" && j["state"] == "succeeded")
        .expect("the small build's job")
        .clone();
    let body: Value = get_json(format!(
        "{base}/v1/jobs/{}/result",
        done["id"].as_str().unwrap()
    ))
    .await;
    assert_eq!(body, local);
    let html = get(format!("{base}/jobs/{}", done["id"].as_str().unwrap()))
        .await
        .text()
        .await
        .unwrap();
    assert!(
        html.contains(&format!("/databases/{}", spec.key())),
        "the job page links the database"
    );
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_simulated_database_over_max_steps_fails_without_being_stored() {
    let s = start_with(|c| c.max_steps = 1_000_000).await;
    let base = format!("http://{}", s.addr);
    let r = post_body(format!("{base}/v1/databases?wait=60"), slow_database()).await;
    assert_eq!(r.status(), 409);
    let e: Value = r.json().await.unwrap();
    let msg = e["detail"].as_str().unwrap();
    assert!(
        msg.contains("failed") && msg.contains("max-steps 1000000"),
        "{e}"
    );
    assert_eq!(database_count(&base).await, 0, "nothing stored");
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn synchronous_submission_returns_the_finished_job_or_the_queued_one() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let r = post_body(
        format!("{base}/v1/jobs?wait=30"),
        example("utorque_forward_cycle.json"),
    )
    .await;
    assert_eq!(r.status(), 200);
    let j: Value = r.json().await.unwrap();
    assert_eq!(j["state"], "succeeded", "{j}");
    assert!(j["summary"]["final"]["capsule_position"].is_number(), "{j}");
    // A job longer than the wait: 202 with the job as it is.
    let r = post_body(format!("{base}/v1/jobs?wait=0.2"), slow_spec("long")).await;
    assert_eq!(r.status(), 202);
    let j: Value = r.json().await.unwrap();
    assert!(
        matches!(j["state"].as_str(), Some("queued" | "running")),
        "{j}"
    );
    let r = post_body(
        format!("{base}/v1/jobs?wait=301"),
        example("utorque_forward_cycle.json"),
    )
    .await;
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["field"], "wait");
    // gRPC: the same with wait_seconds.
    let mut c = pb::simulation_service_client::SimulationServiceClient::connect(base.clone())
        .await
        .unwrap();
    let mut v: Value = serde_json::from_str(&example("utorque_backward_cycle.json")).unwrap();
    v["name"] = json!("grpc sync");
    let r = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: v.to_string(),
            wait_seconds: 30.0,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.job.unwrap().state(), pb::JobState::Succeeded);
    s.shutdown().await.unwrap();
}

/// With --auth-reads, gRPC server reflection needs the token (as /openapi.json does);
/// health checking stays open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn read_authentication_guards_grpc_reflection() {
    let s = start_with(|c| {
        c.auth_token = Some("s3cret".into());
        c.auth_reads = true;
    })
    .await;
    let base = format!("http://{}", s.addr);
    let h2 = reqwest::Client::builder()
        .http2_prior_knowledge()
        .build()
        .unwrap();
    // One empty gRPC message frame: the guard answers before anything is decoded.
    let call = |path: &str, token: Option<&str>| {
        let mut r = h2
            .post(format!("{base}{path}"))
            .header("content-type", "application/grpc")
            .header("te", "trailers")
            .body(vec![0u8, 0, 0, 0, 0]);
        if let Some(t) = token {
            r = r.header("authorization", format!("Bearer {t}"));
        }
        r.send()
    };
    let status = |r: &reqwest::Response| {
        r.headers()
            .get("grpc-status")
            .map(|v| v.to_str().unwrap().to_string())
    };
    for version in ["v1", "v1alpha"] {
        let path = format!("/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo");
        let r = call(&path, None).await.unwrap();
        assert_eq!(status(&r).as_deref(), Some("16"), "{path}: UNAUTHENTICATED");
        let r = call(&path, Some("wrong")).await.unwrap();
        assert_eq!(status(&r).as_deref(), Some("16"), "{path}: a wrong token");
        let r = call(&path, Some("s3cret")).await.unwrap();
        assert_ne!(status(&r).as_deref(), Some("16"), "{path} with the token");
    }
    let r = call("/grpc.health.v1.Health/Check", None).await.unwrap();
    assert_ne!(status(&r).as_deref(), Some("16"), "health stays open");
    s.shutdown().await.unwrap();
}

/// `/login` takes at most ten wrong tokens a minute from one address, then answers 429 with
/// Retry-After (the right token too, until the window ends).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_sign_ins_are_limited_per_client_address() {
    let s = start_with(|c| {
        c.auth_token = Some("s3cret".into());
        c.auth_reads = true;
    })
    .await;
    let base = format!("http://{}", s.addr);
    let client = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let login = |token: &'static str| {
        client
            .post(format!("{base}/login"))
            .form(&[("token", token)])
            .send()
    };
    for _ in 0..capsubot_server::auth::LOGIN_ATTEMPTS {
        assert_eq!(login("wrong").await.unwrap().status(), 401);
    }
    let r = login("wrong").await.unwrap();
    assert_eq!(r.status(), 429);
    let retry: u64 = r.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=60).contains(&retry), "{retry}");
    assert_eq!(login("s3cret").await.unwrap().status(), 429);
    s.shutdown().await.unwrap();
}
