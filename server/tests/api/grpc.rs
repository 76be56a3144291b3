use capsubot_proto::v1 as pb;
use capsubot_proto::v1::job_event::Event;
use pb::simulation_client::SimulationClient;
use tonic::Code;

use crate::common::*;

async fn client(addr: std::net::SocketAddr) -> SimulationClient<tonic::transport::Channel> {
    SimulationClient::connect(format!("http://{addr}"))
        .await
        .unwrap()
}

/// Submits a spec and returns the queued job.
async fn submit_job(
    c: &mut SimulationClient<tonic::transport::Channel>,
    spec_json: String,
) -> pb::Job {
    let req = pb::SubmitJobRequest {
        spec_json,
        ..Default::default()
    };
    c.submit_job(req).await.unwrap().into_inner().job.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_watch_and_fetch_over_grpc() {
    let s = start().await;
    let mut c = client(s.addr).await;
    let spec = slow_spec("grpc");
    let resp = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: spec.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let job = resp.job.unwrap();
    assert!(!resp.existing);
    assert_eq!(job.state, "queued");
    let mut stream = c
        .watch_job(pb::WatchJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut kinds = Vec::new();
    let mut finished = None;
    while let Some(ev) = stream.message().await.unwrap() {
        match ev.event.unwrap() {
            Event::Snapshot(_) => kinds.push("snapshot"),
            Event::Started(_) => kinds.push("started"),
            Event::Progress(p) => {
                assert!(p.fraction >= 0.0 && p.fraction <= 1.0);
                kinds.push("progress")
            }
            Event::Finished(f) => {
                kinds.push("finished");
                finished = Some(f);
            }
        }
    }
    assert_eq!(kinds[0], "snapshot");
    assert_eq!(*kinds.last().unwrap(), "finished");
    assert!(kinds.contains(&"progress"), "{kinds:?}");
    let f = finished.unwrap();
    assert_eq!(f.state, "succeeded");
    let summary: serde_json::Value = serde_json::from_str(&f.summary_json).unwrap();
    assert!(summary["tracking"]["rms_error"].as_f64().unwrap() < 1e-3);
    let r = c
        .get_result(pb::GetResultRequest {
            id: job.id.clone(),
            format: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.content_type, "application/json");
    assert!(
        r.body == local_result_bytes(&spec),
        "result bytes differ from the local run"
    );
    let j = c
        .get_job(pb::GetJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(j.state, "succeeded");
    assert_eq!(j.attempts, 1);
    let list = c
        .list_jobs(pb::ListJobsRequest {
            state: "succeeded".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(list.jobs.len(), 1);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_errors_map_to_codes() {
    let s = start_with(|c| c.auth_token = Some("tok".into())).await;
    let mut c = client(s.addr).await;
    let e = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: example("utorque_forward_cycle.json"),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let mut req = tonic::Request::new(pb::SubmitJobRequest {
        spec_json: "{\"plant\": 3}".into(),
        ..Default::default()
    });
    req.metadata_mut()
        .insert("authorization", "Bearer tok".parse().unwrap());
    let e = c.submit_job(req).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("plant:"), "{}", e.message());
    let e = c
        .get_job(pb::GetJobRequest {
            id: "missing".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = c
        .watch_job(pb::WatchJobRequest {
            id: "missing".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let d = c
        .design(pb::JsonRequest {
            json: example("design_utorque.json"),
        })
        .await
        .unwrap()
        .into_inner();
    let v: serde_json::Value = serde_json::from_str(&d.json).unwrap();
    assert_eq!(v["feasible"], true);
    let l = c
        .linearize(pb::JsonRequest {
            json: example("linearize_coulomb.json"),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(l.json.contains("\"state_names\""));
    let e = c
        .build_database(pb::JsonRequest {
            json: example("database_coulomb.json"),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_queue_full_is_resource_exhausted() {
    let s = start_with(|c| {
        c.workers = Some(1);
        c.queue_limit = 1;
    })
    .await;
    let base = format!("http://{}", s.addr);
    let mut c = client(s.addr).await;
    let a = submit_job(&mut c, slow_spec("a")).await;
    wait_for(&base, &a.id, 20.0, |j| j["state"] == "running").await;
    let b = submit_job(&mut c, slow_spec("b")).await;
    let e = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: slow_spec("c"),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    for id in [a.id, b.id] {
        c.cancel_job(pb::CancelJobRequest { id }).await.unwrap();
    }
    s.shutdown().await.unwrap();
}
