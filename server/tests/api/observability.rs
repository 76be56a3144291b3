//! Metrics and logs as operators read them: the OpenMetrics exposition with per-route and
//! per-method request counts and outcome-labelled job durations, and JSON log lines.

use std::time::Duration;

use capsubot_proto::v1 as pb;
use pb::simulation_service_client::SimulationServiceClient as SimulationClient;
use serde_json::Value;

use crate::common::*;
use crate::crash::address;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_requests_by_route_and_method_and_jobs_by_outcome() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &example("utorque_forward_cycle.json")).await;
    wait_for(&base, &id, 30.0, |j| j["state"] == "succeeded").await;
    assert_eq!(get(format!("{base}/v1/jobs/nope")).await.status(), 404);
    let mut c = SimulationClient::connect(base.clone()).await.unwrap();
    let bad = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: "{}".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);

    let r = get(format!("{base}/metrics")).await;
    assert_eq!(
        r.headers()["content-type"],
        "application/openmetrics-text; version=1.0.0; charset=utf-8"
    );
    let m = r.text().await.unwrap();
    assert!(m.ends_with("# EOF\n"), "a complete exposition");
    for line in [
        // The route as declared: ids make no new series.
        "capsubot_http_requests_total{route=\"/v1/jobs/{id}\",method=\"GET\",status=\"404\"} 1",
        "capsubot_http_requests_total{route=\"/v1/jobs\",method=\"POST\",status=\"202\"} 1",
        "capsubot_grpc_requests_total{method=\"/capsubot.v1.SimulationService/SubmitJob\",code=\"INVALID_ARGUMENT\"} 1",
        "capsubot_job_duration_seconds_count{outcome=\"succeeded\"} 1",
        "capsubot_jobs{state=\"succeeded\"} 1",
        "capsubot_jobs_submitted_total 1",
        "# TYPE capsubot_job_duration_seconds histogram",
        "# UNIT capsubot_job_duration_seconds seconds",
    ] {
        assert!(m.contains(line), "missing {line:?} in\n{m}");
    }
    assert!(
        m.contains(
            "capsubot_http_request_duration_seconds_count{route=\"/v1/jobs/{id}\",method=\"GET\"}"
        ),
        "{m}"
    );
    let steps = m
        .lines()
        .find_map(|l| l.strip_prefix("capsubot_integration_steps_total "))
        .map(|v| v.parse::<f64>().unwrap());
    assert!(steps.is_some_and(|n| n > 0.0), "steps counted: {m}");
    assert!(
        !m.contains("steps_per_second"),
        "a rate is rate() of the counter"
    );
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_logs_are_one_object_per_line_with_the_request_span() {
    let (db, dir) = temp_db();
    let addr_file = dir.join("addr");
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_capsubot-server"))
        .args([
            "--listen",
            "127.0.0.1:0",
            "--database",
            &db,
            "--workers",
            "1",
        ])
        .arg("--addr-file")
        .arg(&addr_file)
        .args(["--log-format", "json"])
        .env("RUST_LOG", "info,tower_http=debug")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .unwrap();
    let base = address(&addr_file).await;
    let id = submit_id(&base, &example("utorque_forward_cycle.json")).await;
    wait_for(&base, &id, 30.0, terminal).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    child.start_kill().unwrap();
    let out = child.wait_with_output().await.unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    assert!(
        lines.len() >= 3,
        "stdout: {text}\nstderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for l in &lines {
        let v: Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}"));
        assert!(v["level"].is_string() && v["timestamp"].is_string(), "{l}");
        assert!(v["fields"].is_object(), "{l}");
    }
    assert!(
        lines
            .iter()
            .any(|l| l.contains("\"spans\"") && l.contains("/v1/jobs")),
        "a request's lines carry its span: {text}"
    );
}
