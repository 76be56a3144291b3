//! Friction identification as a job kind: `POST /v1/fits`, gRPC `SubmitFit`, the worker's
//! progress and stop, the stored result, and the migration that admits the kind.

use capsubot_proto::v1 as pb;
use capsubot_sim::fit::{FitResult, FitSpec};
use pb::simulation_service_client::SimulationServiceClient;
use serde_json::{Value, json};

use crate::common::*;

/// The shipped fit with its CSV data inline (the server takes no file names).
pub(crate) fn fit_example() -> Value {
    let mut v: Value = serde_json::from_str(&example("fit_friction.json")).unwrap();
    let csv = example("fit_friction.csv");
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,capsule_position"));
    let (mut t, mut x) = (Vec::new(), Vec::new());
    for l in lines.filter(|l| !l.is_empty()) {
        let (a, b) = l.split_once(',').unwrap();
        t.push(a.parse::<f64>().unwrap());
        x.push(b.parse::<f64>().unwrap());
    }
    v["data"] = json!({"t": t, "capsule_position": x});
    v
}

/// The fit run by the core in this process.
fn local_fit(fit: &Value) -> FitResult {
    capsubot_sim::fit::fit(&FitSpec::from_json(&fit.to_string()).unwrap()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fit_runs_on_the_server_as_in_the_core() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let fit = fit_example();
    let r = post_body(format!("{base}/v1/fits?wait=120"), fit.to_string()).await;
    assert_eq!(r.status(), 200);
    let job: Value = r.json().await.unwrap();
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["kind"], "fit");
    assert_eq!(
        job["name"],
        "fit: push-pull experiment on a Stribeck ground"
    );
    let local = local_fit(&fit);
    // The summary: the estimates and their standard errors, not the data.
    let summary = &job["summary"];
    for (path, value) in &local.parameters {
        assert_eq!(summary["parameters"][path].as_f64(), Some(*value), "{path}");
        assert_eq!(
            summary["standard_errors"][path].as_f64(),
            local.standard_errors[path],
            "{path}"
        );
    }
    assert!(summary.get("fitted").is_none() && summary.get("correlation").is_none());
    let id = job["id"].as_str().unwrap();

    // The document is the core's, byte for byte.
    assert_eq!(
        result_bytes(&base, id).await,
        serde_json::to_vec(&local).unwrap()
    );

    // CSV: the measured and fitted trajectory, one row per data point.
    let csv = get(format!("{base}/v1/jobs/{id}/result?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("t,capsule_position_measured,capsule_position_fitted,residual")
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), local.fitted.t.len());
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row[0], local.fitted.t[i]);
        assert_eq!(row[1], local.fitted.capsule_position_measured[i]);
        assert_eq!(row[2], local.fitted.capsule_position_fitted[i]);
        assert_eq!(row[3], local.fitted.residual[i]);
    }

    // The plot endpoint reads the same columns.
    let w = get_json(format!(
        "{base}/v1/jobs/{id}/series?columns=capsule_position_fitted,residual"
    ))
    .await;
    let fitted: Vec<f64> = serde_json::from_value(w["columns"]["capsule_position_fitted"].clone())
        .expect("a column of numbers");
    assert_eq!(fitted, local.fitted.capsule_position_fitted);

    // The dashboard page: each estimate with its standard error and interval, the plots.
    let html = get(format!("{base}/jobs/{id}")).await.text().await.unwrap();
    for (path, value) in &local.parameters {
        let se = local.standard_errors[path].unwrap();
        assert!(
            html.contains(&format!("data-parameter=\"{path}\"")),
            "{path}"
        );
        assert!(html.contains(&format!("{value:.6e}")), "{path} = {value}");
        assert!(html.contains(&format!("{se:.3e}")), "{path} se {se}");
        assert!(
            html.contains(&format!(
                "{:.6e} .. {:.6e}",
                value - 1.96 * se,
                value + 1.96 * se
            )),
            "{path} interval"
        );
    }
    assert!(html.contains("data-panels=") && html.contains("data-series=\"residual\""));
    // A fit is not a simulation to compare: a clear 409, not a server error.
    let compare = get(format!("{base}/compare?ids={id}")).await;
    assert_eq!(compare.status(), 409);

    // The same fit again with dedupe is the stored job.
    let again = post_body(format!("{base}/v1/fits?dedupe=true"), fit.to_string()).await;
    assert_eq!(again.status(), 200);
    let again: Value = again.json().await.unwrap();
    assert_eq!(
        (again["id"].as_str(), again["existing"].as_bool()),
        (Some(id), Some(true))
    );

    // gRPC: the typed summary, and GetResult's bytes.
    let mut c = SimulationServiceClient::connect(format!("http://{}", s.addr))
        .await
        .unwrap();
    let g = c
        .get_job(pb::GetJobRequest { id: id.into() })
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap();
    assert_eq!(g.kind(), pb::JobKind::Fit);
    let Some(pb::job::Summary::FitSummary(f)) = g.summary else {
        panic!("a fit summary: {g:?}");
    };
    let paths: Vec<&str> = f.estimates.iter().map(|e| e.path.as_str()).collect();
    assert_eq!(
        paths,
        local.names.iter().map(String::as_str).collect::<Vec<_>>()
    );
    for e in &f.estimates {
        assert_eq!(e.value, local.parameters[&e.path]);
        assert_eq!(e.standard_error, local.standard_errors[&e.path]);
    }
    assert_eq!(f.residual_rms, local.residual_rms);
    assert_eq!(
        (f.iterations, f.converged),
        (local.iterations, local.converged)
    );
    let body = c
        .get_result(pb::GetResultRequest {
            id: id.into(),
            format: pb::ResultFormat::Json as i32,
        })
        .await
        .unwrap()
        .into_inner()
        .body;
    assert_eq!(body, serde_json::to_vec(&local).unwrap());
    let stream = c
        .stream_result(pb::StreamResultRequest {
            id: id.into(),
            chunk_rows: 0,
        })
        .await;
    let code = match stream {
        Err(e) => e.code(),
        Ok(s) => s.into_inner().message().await.unwrap_err().code(),
    };
    assert_eq!(code, tonic::Code::FailedPrecondition);

    // SubmitFit waits like SubmitJob; the same key is the same job.
    let resp = c
        .submit_fit(pb::SubmitFitRequest {
            fit_json: fit.to_string(),
            idempotency_key: Some("fit-1".into()),
            wait_seconds: 120.0,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let j = resp.job.unwrap();
    assert_eq!(
        (j.state(), j.kind()),
        (pb::JobState::Succeeded, pb::JobKind::Fit)
    );
    assert!(!resp.existing);
    let bad = c
        .submit_fit(pb::SubmitFitRequest {
            fit_json: json!({"job": {}, "data": "measured.csv", "parameters": {}}).to_string(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fits_are_refused_at_the_door_naming_the_field() {
    // A step limit between what the example needs with its 100 iterations and with 500.
    let spec = FitSpec::from_json(&fit_example().to_string())
        .unwrap()
        .normalize()
        .unwrap();
    let per_run = capsubot_sim::simulate::estimate_min_steps(&spec.job);
    let needs = |iterations: u32| {
        let mut s = spec.clone();
        s.max_iterations = iterations;
        per_run * s.max_evaluations()
    };
    assert!(needs(100) < needs(500));
    let limit = (needs(100) + needs(500)) / 2;
    let s = start_with(|c| c.max_steps = limit).await;
    let base = format!("http://{}", s.addr);
    let with = |edit: &dyn Fn(&mut Value)| {
        let mut v = fit_example();
        edit(&mut v);
        v.to_string()
    };
    let cases: Vec<(String, &str)> = vec![
        (
            with(&|v| v["parameters"]["friction.ground.mu"]["initial"] = json!(5.0)),
            "parameters.friction.ground.mu.initial",
        ),
        (
            with(&|v| {
                v["parameters"]["friction.ground.model"] = json!({"initial": 1, "min": 0, "max": 2})
            }),
            "parameters.friction.ground.model",
        ),
        (with(&|v| v["data"] = json!("measured.csv")), "data"),
        (with(&|v| v["data"]["t"][3] = json!(-1.0)), "data.t[3]"),
        (
            with(&|v| v["job"]["plant"]["capsule_mass"] = json!(-1.0)),
            "job.plant.capsule_mass",
        ),
        (with(&|v| v["max_iterations"] = json!(0)), "max_iterations"),
        // 1 + 2n + 500 (2n + 12) simulations: beyond this server's max-steps.
        (
            with(&|v| v["max_iterations"] = json!(500)),
            "max_iterations",
        ),
    ];
    for (body, field) in cases {
        let r = post_body(format!("{base}/v1/fits"), body).await;
        assert_eq!(r.status(), 400, "{field}");
        let e: Value = r.json().await.unwrap();
        assert_eq!(e["field"], field, "{e}");
    }
    assert_eq!(job_count(&base).await, 0, "nothing is stored");
    // Within the limit it runs.
    let r = post_body(
        format!("{base}/v1/fits?wait=120"),
        fit_example().to_string(),
    )
    .await;
    assert_eq!(r.status(), 200);
    s.shutdown().await.unwrap();
}

/// A fit whose every simulation is slow: a tiny fixed step over the example's experiment
/// (600 000 steps a run; 37 runs at most, within the default max-steps).
fn slow_fit() -> Value {
    let mut v = fit_example();
    v["job"]["integrator"] = json!({"method": "rk4", "dt": 2e-7, "output_dt": 1e-3});
    v["max_iterations"] = json!(2);
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fit_reports_its_iterations_and_stops_when_cancelled() {
    let s = start_with(|c| c.workers = Some(1)).await;
    let base = format!("http://{}", s.addr);
    // The one worker is busy first, so that the fit's events are watched from its start.
    let blocker = submit_id(&base, &slow_spec("blocker")).await;
    let r = post_body(format!("{base}/v1/fits"), fit_example().to_string()).await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let events = sse_events(&format!("{base}/v1/jobs/{id}/events")).await;
    let iterations: Vec<u64> = events
        .iter()
        .filter(|(e, _)| e == "progress")
        .map(|(_, d)| d["fit"]["iteration"].as_u64().expect("a fit iteration"))
        .collect();
    let done = job(&base, &id).await;
    assert_eq!(done["state"], "succeeded");
    let taken = done["summary"]["iterations"].as_u64().unwrap();
    // One event per iteration that lowered the cost, in order, the last at most the count.
    assert!(!iterations.is_empty(), "{events:?}");
    assert!(iterations.windows(2).all(|w| w[0] < w[1]), "{iterations:?}");
    assert!(*iterations.last().unwrap() <= taken);
    assert_eq!(job(&base, &blocker).await["state"], "succeeded");

    // A cancelled fit ends cancelled, with no result.
    let r = post_body(format!("{base}/v1/fits"), slow_fit().to_string()).await;
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    wait_for(&base, &id, 60.0, |j| j["state"] == "running").await;
    let c = post_body(format!("{base}/v1/jobs/{id}/cancel"), "").await;
    assert!(c.status().is_success());
    let end = wait_for(&base, &id, 60.0, terminal).await;
    assert_eq!(end["state"], "cancelled", "{end}");
    assert_eq!(
        get(format!("{base}/v1/jobs/{id}/result")).await.status(),
        409
    );
    s.shutdown().await.unwrap();
}

/// (event, data) pairs of an SSE stream until its `finished` event.
async fn sse_events(url: &str) -> Vec<(String, Value)> {
    use futures::StreamExt;
    let mut stream = get(url).await.bytes_stream();
    let (mut buf, mut out) = (String::new(), Vec::new());
    while let Some(chunk) = stream.next().await {
        buf.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let event = block.lines().find_map(|l| l.strip_prefix("event: "));
            let data: String = block
                .lines()
                .filter_map(|l| l.strip_prefix("data: "))
                .collect();
            let Some(event) = event else { continue };
            out.push((event.to_string(), serde_json::from_str(&data).unwrap()));
            if event == "finished" {
                return out;
            }
        }
    }
    panic!("the stream ended without a finished event: {out:?}");
}

const OLD_SUCCEEDED: &str = "00000000-0000-7000-8000-000000000001";
const OLD_QUEUED: &str = "00000000-0000-7000-8000-000000000002";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_older_database_migrates_to_the_fit_kind_with_its_rows() {
    let (url, dir) = temp_db();
    let mut targets = vec![(url, "sqlite")];
    let pg = postgres_db().await;
    if let Some(db) = &pg {
        targets.push((db.url.clone(), "postgres"));
    }
    for (url, dialect) in targets {
        // The migrations of the release before the fit kind (not the ones after it either).
        let old = migrations_before(&dir, dialect, "fit_kind");
        let db = Db::connect(&url).await;
        db.migrate(&old).await;
        for (id, state, kind) in [
            (OLD_SUCCEEDED, "succeeded", "simulation"),
            (OLD_QUEUED, "queued", "database"),
        ] {
            db.exec(&format!(
                "INSERT INTO jobs (id, name, state, priority, spec, spec_hash, ground_friction, inner_friction, created_at, kind) \
                 VALUES ('{id}', 'old', '{state}', 0, '{{}}', 'h-{id}', 'coulomb', 'none', 1, '{kind}')"
            ))
            .await
            .unwrap();
        }
        db.exec(&format!(
            "INSERT INTO results (job_id, result, series_columns, series_len, series, document) \
             VALUES ('{OLD_SUCCEEDED}', '', 't', 0, {}, {})",
            db.bytes(""),
            db.bytes("7b7d")
        ))
        .await
        .unwrap();
        let refused = db
            .exec(&format!(
                "UPDATE jobs SET kind = 'fit' WHERE id = '{OLD_QUEUED}'"
            ))
            .await;
        assert!(
            refused.is_err(),
            "{dialect}: the old CHECK refuses the new kind"
        );
        // The queued database job would be run by the server below: it is not a valid spec.
        db.exec(&format!(
            "UPDATE jobs SET state = 'cancelled' WHERE id = '{OLD_QUEUED}'"
        ))
        .await
        .unwrap();
        db.close().await;

        // The server opens it: the rows and the result are there, and a fit runs.
        let mut c = capsubot_server::Config::for_tests(&url);
        c.workers = Some(1);
        let s = capsubot_server::start(c).await.unwrap();
        let base = format!("http://{}", s.addr);
        let j = job(&base, OLD_SUCCEEDED).await;
        assert_eq!(
            (j["state"].as_str(), j["kind"].as_str()),
            (Some("succeeded"), Some("simulation")),
            "{dialect}"
        );
        assert_eq!(result_bytes(&base, OLD_SUCCEEDED).await, b"{}");
        assert_eq!(job(&base, OLD_QUEUED).await["kind"], "database");
        let r = post_body(
            format!("{base}/v1/fits?wait=120"),
            fit_example().to_string(),
        )
        .await;
        assert_eq!(r.status(), 200, "{dialect}");
        let fit: Value = r.json().await.unwrap();
        assert_eq!(fit["state"], "succeeded", "{dialect}: {fit}");
        s.shutdown().await.unwrap();

        // The rebuilt table kept its constraints and indexes.
        let db = Db::connect(&url).await;
        let orphan = db
            .exec(&format!(
                "INSERT INTO results (job_id, result, series_columns, series_len, series) \
                 VALUES ('no-such-job', '', '', 0, {})",
                db.bytes("")
            ))
            .await;
        assert!(
            orphan.is_err(),
            "{dialect}: results.job_id still refers to jobs"
        );
        let bad_kind = db
            .exec(&format!(
                "UPDATE jobs SET kind = 'other' WHERE id = '{OLD_QUEUED}'"
            ))
            .await;
        assert!(bad_kind.is_err(), "{dialect}: the kind is still checked");
        if let Db::Sqlite(p) = &db {
            let indexes: Vec<(String,)> = sqlx::query_as(
                "SELECT name FROM sqlite_master WHERE type = 'index' AND tbl_name = 'jobs' \
                 AND name NOT LIKE 'sqlite_%' ORDER BY name",
            )
            .fetch_all(p)
            .await
            .unwrap();
            let names: Vec<&str> = indexes.iter().map(|(n,)| n.as_str()).collect();
            assert_eq!(
                names,
                ["jobs_claim", "jobs_lease", "jobs_queued", "jobs_spec_hash"]
            );
            let unique: Vec<(String,)> = sqlx::query_as(
                "SELECT name FROM pragma_index_list('jobs') WHERE \"unique\" = 1 AND origin = 'u'",
            )
            .fetch_all(p)
            .await
            .unwrap();
            assert_eq!(unique.len(), 1, "idempotency_key stays unique");
        }
        db.close().await;
    }
    if let Some(db) = pg {
        db.drop_db().await;
    }
}
