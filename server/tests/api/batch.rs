//! Batch submission (`POST /v1/jobs:batch`, gRPC `SubmitJobs`) and synchronous submission.

use capsubot_proto::v1 as pb;
use pb::simulation_service_client::SimulationServiceClient as SimulationClient;
use serde_json::{Value, json};

use crate::common::*;

fn tiny(name: &str) -> Value {
    let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    v["name"] = json!(name);
    v
}

async fn batch(base: &str, body: Value) -> reqwest::Response {
    post_body(format!("{base}/v1/jobs:batch"), body.to_string()).await
}

/// Each entry answers its own job, in order: valid jobs are queued and run, a bad spec is
/// named by its full path in the batch, a reused key with another spec is a conflict, and a
/// key repeated inside the batch returns the job the batch itself made.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_answers_each_job_in_order() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let mut bad = tiny("bad");
    bad["integrator"] = json!({"method": "dopri5", "output_dt": -1.0});
    let r = batch(
        &base,
        json!({"jobs": [
            {"spec": tiny("a")},
            {"spec": bad},
            {"spec": tiny("c"), "idempotency_key": "key-c", "priority": 5},
            {"spec": tiny("other"), "idempotency_key": "key-c"},
            {"spec": tiny("c"), "idempotency_key": "key-c"},
            {"spec": tiny("p"), "priority": 5000},
        ]}),
    )
    .await;
    assert_eq!(r.status(), 200);
    let jobs = r.json::<Value>().await.unwrap()["jobs"].clone();
    let jobs = jobs.as_array().unwrap();
    assert_eq!(jobs.len(), 6);
    assert_eq!(jobs[0]["name"], "a");
    assert_eq!(jobs[0]["existing"], false);
    assert_eq!(jobs[1]["error"]["status"], 400);
    assert_eq!(
        jobs[1]["error"]["field"], "jobs[1].spec.integrator.output_dt",
        "{}",
        jobs[1]
    );
    assert_eq!(jobs[2]["priority"], 5);
    assert_eq!(jobs[3]["error"]["status"], 409, "{}", jobs[3]);
    assert_eq!(jobs[4]["id"], jobs[2]["id"]);
    assert_eq!(jobs[4]["existing"], true);
    assert_eq!(jobs[5]["error"]["field"], "jobs[5].priority", "{}", jobs[5]);
    for (i, name) in [(0, "a"), (2, "c")] {
        let id = jobs[i]["id"].as_str().unwrap();
        assert_eq!(
            wait_for(&base, id, 30.0, terminal).await["state"],
            "succeeded"
        );
        assert!(result_bytes(&base, id).await == local_result_bytes(&tiny(name).to_string()));
    }
    assert_eq!(job_count(&base).await, 2, "only the two valid new jobs");
    s.shutdown().await.unwrap();
}

/// A batch whose new jobs do not fit in the queue is refused whole: 429, nothing stored.
/// More jobs than max-batch-jobs, or a body that is not a batch, is a 400 naming the field.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_is_stored_whole_or_not_at_all() {
    let s = start_with(|c| {
        c.role = capsubot_server::config::Role::Api;
        c.queue_limit = 3;
        c.max_batch_jobs = 4;
    })
    .await;
    let base = format!("http://{}", s.addr);
    let four = json!({"jobs": (0..4).map(|i| json!({"spec": tiny(&format!("j{i}"))})).collect::<Vec<_>>()});
    let r = batch(&base, four.clone()).await;
    assert_eq!(r.status(), 429);
    assert_eq!(
        job_count(&base).await,
        0,
        "nothing of a refused batch is stored"
    );
    // The refusal counts the committed jobs, not the batch's own rolled-back inserts (it
    // used to say "3 jobs are queued (limit 3)" with none stored), and says both numbers.
    let e: Value = r.json().await.unwrap();
    assert_eq!(
        (e["queued"].as_u64(), e["limit"].as_u64()),
        (Some(0), Some(3)),
        "{e}"
    );
    assert!(
        e["detail"]
            .as_str()
            .unwrap()
            .contains("0 jobs are queued (limit 3)"),
        "{e}"
    );
    submit(&base, &tiny("one").to_string()).await;
    let e: Value = batch(&base, four).await.json().await.unwrap();
    assert_eq!(e["queued"], 1, "{e}");
    let five = json!({"jobs": (0..5).map(|i| json!({"spec": tiny(&format!("j{i}"))})).collect::<Vec<_>>()});
    let r = batch(&base, five).await;
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["field"], "jobs", "{e}");
    assert!(
        e["reason"].as_str().unwrap().contains("max-batch-jobs"),
        "{e}"
    );
    for (body, field) in [
        (json!({"jobs": [{"spec": tiny("a"), "prio": 1}]}), "jobs[0]"),
        (json!({"specs": []}), "specs"),
        (json!("jobs"), "(body)"),
        (json!({"jobs": [{"priority": 1}]}), "jobs[0]"),
    ] {
        let r = batch(&base, body.clone()).await;
        assert_eq!(r.status(), 400, "{body}");
        let e: Value = r.json().await.unwrap();
        assert!(
            e["field"].as_str().unwrap().starts_with(field),
            "{body}: {e}"
        );
    }
    // With the one queued above, two more fill the queue.
    let two = json!({"jobs": (0..2).map(|i| json!({"spec": tiny(&format!("j{i}"))})).collect::<Vec<_>>()});
    let r = batch(&base, two).await;
    assert_eq!(r.status(), 200);
    assert_eq!(job_count(&base).await, 3);
    s.shutdown().await.unwrap();
}

/// gRPC SubmitJobs: the same answers as HTTP, errors as (code, field) per job.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_jobs_over_grpc() {
    let s = start().await;
    let mut c = SimulationClient::connect(format!("http://{}", s.addr))
        .await
        .unwrap();
    let mut bad = tiny("bad");
    bad["plant"]["capsule_mass"] = json!(-1.0);
    let r = c
        .submit_jobs(pb::SubmitJobsRequest {
            jobs: vec![
                pb::BatchJob {
                    spec_json: tiny("a").to_string(),
                    ..Default::default()
                },
                pb::BatchJob {
                    spec_json: bad.to_string(),
                    ..Default::default()
                },
                pb::BatchJob {
                    spec_json: "{\"plant\":".into(),
                    ..Default::default()
                },
            ],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.results.len(), 3);
    let Some(pb::batch_result::Result::Job(a)) = &r.results[0].result else {
        panic!("{:?}", r.results[0]);
    };
    let id = a.job.as_ref().unwrap().id.clone();
    for (i, field) in [(1, "jobs[1].spec.plant.capsule_mass"), (2, "jobs[2].spec")] {
        let Some(pb::batch_result::Result::Error(e)) = &r.results[i].result else {
            panic!("{:?}", r.results[i]);
        };
        assert_eq!(e.code, tonic::Code::InvalidArgument as i32);
        assert_eq!(e.field.as_deref(), Some(field), "{e:?}");
    }
    let base = format!("http://{}", s.addr);
    assert_eq!(
        wait_for(&base, &id, 30.0, terminal).await["state"],
        "succeeded"
    );
    s.shutdown().await.unwrap();
}

/// `?wait` answers the finished job itself, whose result is then one read away; over gRPC
/// `wait_seconds` does the same.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_waited_submission_returns_the_finished_job() {
    let s = start_with(|c| c.workers = Some(2)).await;
    let base = format!("http://{}", s.addr);
    for i in 0..5 {
        parked(&base, 2).await;
        let r = post_body(
            format!("{base}/v1/jobs?wait=30"),
            tiny(&format!("w{i}")).to_string(),
        )
        .await;
        assert_eq!(r.status(), 200);
        let j: Value = r.json().await.unwrap();
        assert_eq!(j["state"], "succeeded", "{j}");
        assert!(j["summary"].is_object(), "{j}");
        assert_eq!(j, {
            let mut stored = job(&base, j["id"].as_str().unwrap()).await;
            stored.as_object_mut().unwrap().remove("spec");
            stored["existing"] = json!(false);
            stored
        });
    }
    // Each of them found both workers idle: it was handed to one (inserted running, never
    // claimed), as the parked workers and the counter tell.
    assert_eq!(metric(&base, "capsubot_jobs_handed_over_total").await, 5.0);
    let mut c = SimulationClient::connect(base.clone()).await.unwrap();
    let r = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: tiny("g").to_string(),
            wait_seconds: 30.0,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.job.unwrap().state(), pb::JobState::Succeeded);
    s.shutdown().await.unwrap();
}

/// A sample's value in the server's metrics.
async fn metric(base: &str, name: &str) -> f64 {
    let text = get(format!("{base}/metrics")).await.text().await.unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
}

/// Waits until `n` workers are parked (idle, ready to be handed a job).
async fn parked(base: &str, n: usize) {
    for _ in 0..500 {
        if metric(base, "capsubot_workers_parked").await == n as f64 {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    panic!("{n} workers never parked");
}
