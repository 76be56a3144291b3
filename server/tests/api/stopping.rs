//! Every job can be stopped, even one whose samples are far apart: a stiff contact with one
//! output sample takes millions of steps between two samples, and the step limit, a cancel
//! and the shutdown's grace period all reach it inside the integrator's step loop.

use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::common::*;
use crate::crash::{address, spawn_server_with};

/// The job: one second of a LuGre ground with sigma0 = 1e12 N/m under Dopri5, one
/// output sample, a spec step budget of 1e15 (each value within docs/spec-ranges.md).
fn unstoppable() -> Value {
    let mut v: Value = serde_json::from_str(&example("bench_lugre_ground_1s.json")).unwrap();
    v["name"] = json!("stiff, one sample");
    v["friction"]["ground"]["sigma0"] = json!(1e12);
    v["friction"]["ground"]["sigma1"] = json!(1e6);
    v["integrator"] =
        json!({"method": "dopri5", "output_dt": 1.0, "max_steps": 1_000_000_000_000_000u64});
    v["duration"] = json!(1.0);
    v
}

/// The same stiff ground in a simulated database spec (each row one cycle, one sample).
fn unstoppable_database() -> Value {
    let job = unstoppable();
    json!({
        "plant": job["plant"],
        "friction": {"ground": job["friction"]["ground"], "inner": {"model": "coulomb", "mu": 0.2}},
        "design": "stroke_exact",
        "source": "simulated",
        "integrator": {"method": "dopri5", "output_dt": 1.0, "max_steps": 1_000_000_000_000_000u64},
        "utorque_grid": {"small": [2, 4, 1], "big": [20, 22, 1]},
        "contrarium_grid": {"small": [2, 4, 1], "big": [20, 22, 1]}
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_servers_step_limit_stops_a_job_between_samples_whatever_the_spec_declares() {
    let s = start_with(|c| c.max_steps = 200_000).await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &unstoppable().to_string()).await;
    let j = wait_for(&base, &id, 60.0, terminal).await;
    assert_eq!(j["state"], "failed", "{j}");
    let error = j["error"].as_str().unwrap();
    assert!(
        error.contains("max-steps 200000"),
        "the server's limit, not the spec's larger one: {error}"
    );
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_stops_a_job_between_samples() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &unstoppable().to_string()).await;
    wait_for(&base, &id, 30.0, |j| j["state"] == "running").await;
    // Well inside the interval to the one sample.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let asked = Instant::now();
    let r = post_body(format!("{base}/v1/jobs/{id}/cancel"), "").await;
    assert_eq!(r.status(), 200);
    let j = wait_for(&base, &id, 10.0, terminal).await;
    let took = asked.elapsed();
    assert_eq!(j["state"], "cancelled", "{j}");
    // The bound is 0.5 s; the slack is for a loaded test machine (before, the job
    // never stopped).
    assert!(took < Duration::from_secs(3), "cancel took {took:?}");
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_simulated_database_build_and_a_fit_are_stopped_by_the_step_limit_inside_a_run() {
    let s = start_with(|c| c.max_steps = 300_000).await;
    let base = format!("http://{}", s.addr);
    let r = post_body(
        format!("{base}/v1/databases?wait=60"),
        unstoppable_database().to_string(),
    )
    .await;
    // The build's job failed well within the wait: the answer names its failure.
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, 409, "{body}");
    let detail = body["detail"].as_str().unwrap();
    assert!(
        detail.contains("failed") && detail.contains("max-steps 300000"),
        "{body}"
    );

    let mut fit = crate::fits::fit_example();
    let stiff = unstoppable();
    fit["job"]["friction"]["ground"] = stiff["friction"]["ground"].clone();
    fit["job"]["integrator"] =
        json!({"method": "dopri5", "output_dt": 0.2, "max_steps": 1_000_000_000_000_000u64});
    fit["parameters"] = json!({"friction.ground.mu": {"initial": 0.1, "min": 0.05, "max": 0.15}});
    let r = post_body(format!("{base}/v1/fits"), fit.to_string()).await;
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, 202, "{body}");
    let j = wait_for(&base, body["id"].as_str().unwrap(), 60.0, terminal).await;
    assert_eq!(j["state"], "failed", "{j}");
    assert!(
        j["error"].as_str().unwrap().contains("max-steps 300000"),
        "{j}"
    );
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_honours_the_grace_period_and_requeues_a_job_between_samples() {
    let (db, dir) = temp_db();
    let addr_file = dir.join("addr");
    let mut child = KillOnDrop(spawn_server_with(
        &db,
        &addr_file,
        &["--shutdown-grace-seconds", "2", "--lease-seconds", "15"],
    ));
    let base = address(&addr_file).await;
    let id = submit_id(&base, &unstoppable().to_string()).await;
    wait_for(&base, &id, 30.0, |j| j["state"] == "running").await;
    let asked = Instant::now();
    let pid = child.0.id().to_string();
    assert!(
        std::process::Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let deadline = Instant::now() + Duration::from_secs(20);
    let code = loop {
        if let Some(status) = child.0.try_wait().unwrap() {
            break status.code();
        }
        if Instant::now() > deadline {
            panic!("SIGTERM with a 2 s grace period left the process running");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let took = asked.elapsed();
    assert_eq!(code, Some(0));
    // 2 s of grace, then the job stops within its next poll; the listener's drain is up
    // to 5 s more.
    assert!(took < Duration::from_secs(10), "exited after {took:?}");
    // Back in the queue, its attempt not spent: the next start runs it.
    let store = capsubot_server::store::Store::open(&db).await.unwrap();
    let row = store.get_job(&id).await.unwrap();
    assert_eq!(row.state, capsubot_server::job::JobState::Queued, "{row:?}");
    assert_eq!(row.attempts, 0, "{row:?}");
}

/// Shutdown answers what waits on a job instead of dropping it: an in-flight `?wait`
/// submission gets its job (202, still running) and an event stream ends cleanly.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_answers_waiting_submissions_and_closes_event_streams_cleanly() {
    let s = start_with(|c| {
        c.workers = Some(1);
        c.shutdown_grace_seconds = 1.0;
    })
    .await;
    let base = format!("http://{}", s.addr);
    let waiting = {
        let url = format!("{base}/v1/jobs?wait=120");
        let body = unstoppable().to_string();
        tokio::spawn(async move { post_body(url, body).await })
    };
    let id = loop {
        let listed = get_json(format!("{base}/v1/jobs")).await;
        if let Some(id) = listed["jobs"][0]["id"].as_str() {
            break id.to_string();
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    wait_for(&base, &id, 30.0, |j| j["state"] == "running").await;
    let events = get(format!("{base}/v1/jobs/{id}/events")).await;
    assert_eq!(events.status(), 200);
    let stream = tokio::spawn(async move {
        use futures::StreamExt;
        let mut body = events.bytes_stream();
        let mut text = Vec::new();
        while let Some(chunk) = body.next().await {
            text.extend_from_slice(&chunk.map_err(|e| e.to_string())?);
        }
        Ok::<_, String>(String::from_utf8_lossy(&text).into_owned())
    });
    tokio::time::sleep(Duration::from_millis(200)).await;
    let shutdown = tokio::spawn(s.shutdown());
    let answered = tokio::time::timeout(Duration::from_secs(5), waiting)
        .await
        .expect("the waiting submission was answered at shutdown")
        .unwrap();
    assert_eq!(answered.status(), 202);
    let job: Value = answered.json().await.unwrap();
    assert_eq!(job["id"], id.as_str());
    assert_eq!(job["state"], "running", "{job}");
    let streamed = tokio::time::timeout(Duration::from_secs(5), stream)
        .await
        .expect("the event stream ended at shutdown")
        .unwrap()
        .expect("the event stream closed cleanly, not reset");
    assert!(streamed.contains("event: snapshot"), "{streamed}");
    shutdown.await.unwrap().unwrap();
}
