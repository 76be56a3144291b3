use std::time::SystemTime;

use capsubot_proto::v1 as pb;
use capsubot_proto::v1::watch_job_response::Event;
use capsubot_sim::result::SimResult;
use pb::simulation_service_client::SimulationServiceClient;
use tonic::Code;
use tonic_types::StatusExt;

use crate::common::*;

type Client = SimulationServiceClient<tonic::transport::Channel>;

async fn client(addr: std::net::SocketAddr) -> Client {
    SimulationServiceClient::connect(format!("http://{addr}"))
        .await
        .unwrap()
}

fn time(t: Option<prost_types::Timestamp>) -> SystemTime {
    SystemTime::try_from(t.expect("a timestamp")).unwrap()
}

/// Submits a spec and returns the queued job.
async fn submit_job(c: &mut Client, spec_json: String) -> pb::Job {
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
    // Queued, or already running when an idle worker was handed it (then with its start and
    // worker).
    let running = job.state() == pb::JobState::Running;
    assert!(running || job.state() == pb::JobState::Queued, "{job:?}");
    assert_eq!(job.kind(), pb::JobKind::Simulation);
    assert!(job.create_time.is_some() && job.finish_time.is_none());
    assert_eq!(job.start_time.is_some(), running, "{job:?}");
    assert_eq!(job.worker.is_some(), running, "{job:?}");
    assert_eq!(job.error.as_deref(), None);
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
    assert_eq!(f.state(), pb::JobState::Succeeded);
    let Some(pb::finished::Summary::SimulationSummary(summary)) = f.summary else {
        panic!("no simulation summary: {:?}", f.summary);
    };
    let local: SimResult = serde_json::from_slice(&local_result_bytes(&spec)).unwrap();
    assert_eq!(
        capsubot_sim::result::Summary::from(&summary),
        local.summary,
        "the typed summary is the result's"
    );
    assert!(summary.tracking.unwrap().rms_error < 1e-3);
    let r = c
        .get_result(pb::GetResultRequest {
            id: job.id.clone(),
            format: pb::ResultFormat::Unspecified as i32,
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
        .into_inner()
        .job
        .unwrap();
    assert_eq!(j.state(), pb::JobState::Succeeded);
    assert_eq!(j.attempts, 1);
    assert!(j.worker.is_some());
    assert!(time(j.create_time) <= time(j.start_time));
    assert!(time(j.start_time) <= time(j.finish_time));
    let list = c
        .list_jobs(pb::ListJobsRequest {
            state: pb::JobState::Succeeded as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(list.jobs.len(), 1);
    let none = c
        .list_jobs(pb::ListJobsRequest {
            state: pb::JobState::Failed as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(none.jobs.is_empty() && none.next_page_token.is_empty());
    s.shutdown().await.unwrap();
}

/// StreamResult's header and chunks rebuild the result exactly: every column, bit for bit,
/// in chunks of the asked size, with each column's unit; the records as in the JSON result.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_typed_result_streams_in_chunks_of_packed_columns() {
    let s = start().await;
    let mut c = client(s.addr).await;
    let mut spec: serde_json::Value =
        serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    let lugre: serde_json::Value =
        serde_json::from_str(&example("canonical_lugre_triangle.json")).unwrap();
    spec["friction"]["ground"] = lugre["friction"]["ground"].clone();
    let spec = spec.to_string();
    let job = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: spec.clone(),
            wait_seconds: 30.0,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap();
    assert_eq!(job.state(), pb::JobState::Succeeded, "{job:?}");
    let local: SimResult = serde_json::from_slice(&local_result_bytes(&spec)).unwrap();
    let cols = local.series.columns();
    assert!(
        cols.iter().any(|(n, _)| *n == "ground_bristle"),
        "a LuGre column"
    );
    let rows = local.series.t.len();
    let chunk_rows = 97;
    let mut stream = c
        .stream_result(pb::StreamResultRequest {
            id: job.id.clone(),
            chunk_rows,
        })
        .await
        .unwrap()
        .into_inner();
    let Some(pb::stream_result_response::Part::Header(h)) =
        stream.message().await.unwrap().unwrap().part
    else {
        panic!("the first message is not the header");
    };
    assert_eq!(h.rows as usize, rows);
    assert_eq!(h.spec_hash, local.spec_hash);
    assert_eq!(
        capsubot_sim::result::Summary::from(h.summary.as_ref().unwrap()),
        local.summary
    );
    assert_eq!(h.cycles.len(), local.cycles.len());
    assert_eq!(h.cycles[0].profile(), pb::ProfileKind::UtorqueForward);
    assert_eq!(h.cycles[0].step_durations, local.cycles[0].step_durations);
    assert_eq!(h.events.len(), local.events.len());
    assert_eq!(h.warnings, local.warnings);
    let names: Vec<&str> = h.columns.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, cols.iter().map(|(n, _)| *n).collect::<Vec<_>>());
    let unit = |n: &str| h.columns.iter().find(|c| c.name == n).unwrap().unit.clone();
    assert_eq!(
        [
            unit("t"),
            unit("capsule_velocity"),
            unit("inner_acceleration"),
            unit("force"),
            unit("ground_bristle")
        ],
        ["s", "m/s", "m/s^2", "N", "m"]
    );
    let mut got = vec![Vec::<f64>::new(); cols.len()];
    let mut chunks = 0;
    while let Some(m) = stream.message().await.unwrap() {
        let Some(pb::stream_result_response::Part::Chunk(ch)) = m.part else {
            panic!("a second header");
        };
        assert_eq!(ch.first_row as usize, got[0].len(), "chunks in order");
        assert_eq!(ch.columns.len(), cols.len());
        for (g, c) in got.iter_mut().zip(ch.columns) {
            assert!(c.values.len() <= chunk_rows as usize);
            g.extend(c.values);
        }
        chunks += 1;
    }
    assert_eq!(chunks, rows.div_ceil(chunk_rows as usize));
    for ((name, want), g) in cols.iter().zip(&got) {
        let same =
            want.len() == g.len() && want.iter().zip(g).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "column {name} differs");
    }
    let e = c
        .stream_result(pb::StreamResultRequest {
            id: job.id.clone(),
            chunk_rows: 1 << 20,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_eq!(
        e.get_details_bad_request().unwrap().field_violations[0].field,
        "chunk_rows"
    );
    s.shutdown().await.unwrap();
}

/// AIP-158 paging: page_size bounds the page, next_page_token continues it, every job once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn list_jobs_pages_with_page_tokens() {
    let s = start_with(|c| c.workers = Some(1)).await;
    let mut c = client(s.addr).await;
    let mut ids = Vec::new();
    for i in 0..5 {
        ids.push(submit_job(&mut c, slow_spec(&format!("page{i}"))).await.id);
    }
    let (mut seen, mut token, mut pages) = (Vec::new(), String::new(), 0);
    loop {
        let page = c
            .list_jobs(pb::ListJobsRequest {
                page_size: 2,
                page_token: token.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert!(page.jobs.len() <= 2);
        seen.extend(page.jobs.into_iter().map(|j| j.id));
        pages += 1;
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    ids.reverse();
    assert_eq!((seen, pages), (ids, 3), "newest first, each job once");
    let e = c
        .list_jobs(pb::ListJobsRequest {
            page_size: 501,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_eq!(
        e.get_details_bad_request().unwrap().field_violations[0].field,
        "page_size"
    );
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
    let details = e.get_error_details();
    let v = &details
        .bad_request()
        .expect("a BadRequest detail")
        .field_violations;
    assert_eq!(v.len(), 1);
    assert_eq!(v[0].field, "plant");
    assert!(e.message().ends_with(&v[0].description), "{v:?}");
    let info = details.error_info().expect("an ErrorInfo detail");
    assert_eq!(
        (info.domain.as_str(), info.reason.as_str()),
        ("capsubot", "INVALID_ARGUMENT")
    );
    assert!(
        details.retry_info().is_none(),
        "bad input is not worth a retry"
    );
    let e = c
        .get_job(pb::GetJobRequest {
            id: "missing".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert_eq!(e.get_details_error_info().unwrap().reason, "NOT_FOUND");
    let e = c
        .watch_job(pb::WatchJobRequest {
            id: "missing".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let d = c
        .design(pb::DesignRequest {
            spec_json: example("design_utorque.json"),
        })
        .await
        .unwrap()
        .into_inner();
    let v: serde_json::Value = serde_json::from_str(&d.result_json).unwrap();
    assert_eq!(v["feasible"], true);
    let l = c
        .linearize(pb::LinearizeRequest {
            spec_json: example("linearize_coulomb.json"),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(l.result_json.contains("\"state_names\""));
    let e = c
        .build_database(pb::BuildDatabaseRequest {
            spec_json: example("database_coulomb.json"),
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
    let retry = e.get_details_retry_info().expect("a RetryInfo detail");
    assert_eq!(retry.retry_delay, Some(std::time::Duration::from_secs(1)));
    let info = e.get_details_error_info().unwrap();
    assert_eq!(info.reason, "QUEUE_FULL");
    // The counts of the HTTP problem document, for a client to split a batch that never fits.
    assert_eq!(
        (
            info.metadata["queued"].as_str(),
            info.metadata["limit"].as_str()
        ),
        ("1", "1")
    );
    for id in [a.id, b.id] {
        c.cancel_job(pb::CancelJobRequest { id }).await.unwrap();
    }
    s.shutdown().await.unwrap();
}
