//! The server on PostgreSQL, and several replicas sharing one queue (in-process servers on
//! one test database). Skipped, with one line, without `CAPSUBOT_TEST_POSTGRES_URL`.

use std::time::{Duration, Instant};

use capsubot_server::config::Role;
use serde_json::Value;

use crate::common::*;

/// A replica with a 30 s lease: heartbeats (which also read cancel flags) come every 10 s, so
/// anything faster travelled by NOTIFY.
async fn replica(url: &str, role: Role, workers: usize) -> capsubot_server::RunningServer {
    let mut c = capsubot_server::Config::for_tests(url);
    c.role = role;
    c.workers = Some(workers);
    c.lease_seconds = 30.0;
    c.shutdown_grace_seconds = 1.0;
    capsubot_server::start(c).await.unwrap()
}

fn base(s: &capsubot_server::RunningServer) -> String {
    format!("http://{}", s.addr)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_runs_on_postgres_with_identical_results() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let s = replica(&pg.url, Role::All, 2).await;
    let b = base(&s);
    let spec = example("thesis_triangle_coulomb.json");
    let id = submit_id(&b, &spec).await;
    let j = wait_for(&b, &id, 60.0, terminal).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    let body = result_bytes(&b, &id).await;
    assert!(
        body == local_result_bytes(&spec),
        "result differs from the local run"
    );
    // The second job with the same database reuses it.
    let mut v: Value = serde_json::from_str(&spec).unwrap();
    v["name"] = Value::from("again");
    let id2 = submit_id(&b, &v.to_string()).await;
    assert_eq!(
        wait_for(&b, &id2, 60.0, terminal).await["state"],
        "succeeded"
    );
    let m = get(format!("{b}/metrics")).await.text().await.unwrap();
    assert!(
        m.contains("capsubot_databases_built_total 1\n")
            && m.contains("capsubot_databases_reused_total 1\n"),
        "{m}"
    );
    s.shutdown().await.unwrap();
    pg.drop_db().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submitted_on_one_replica_watched_on_a_second_cancelled_on_a_third() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let a = replica(&pg.url, Role::Api, 0).await;
    let b = replica(&pg.url, Role::Api, 0).await;
    let c = replica(&pg.url, Role::Api, 0).await;
    let w = replica(&pg.url, Role::Worker, 1).await;
    // A worker replica serves only the probes.
    assert_eq!(get(format!("{}/v1/jobs", base(&w))).await.status(), 404);
    assert_eq!(get(format!("{}/healthz", base(&w))).await.status(), 200);
    let id = submit_id(&base(&a), &slow_spec("across replicas")).await;
    let mut events = http()
        .get(format!("{}/v1/jobs/{id}/events", base(&b)))
        .send()
        .await
        .unwrap();
    let mut seen = String::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !(seen.contains("event: started") && seen.contains("event: progress")) {
        let left = deadline.saturating_duration_since(Instant::now());
        let chunk = tokio::time::timeout(left, events.chunk())
            .await
            .expect("started and progress through the second replica")
            .unwrap()
            .expect("stream open");
        seen.push_str(&String::from_utf8_lossy(&chunk));
    }
    assert!(
        seen.starts_with("event: snapshot"),
        "snapshot first: {seen}"
    );
    let t = Instant::now();
    let r = post_body(format!("{}/v1/jobs/{id}/cancel", base(&c)), "").await;
    assert_eq!(r.status(), 200);
    let j = wait_for(&base(&a), &id, 10.0, terminal).await;
    assert_eq!(j["state"], "cancelled", "{j}");
    let took = t.elapsed();
    assert!(
        took < Duration::from_secs(1),
        "cancel reached the worker replica in {took:?}"
    );
    // The watcher on the second replica gets the terminal event.
    while !seen.contains("event: finished") {
        let chunk = tokio::time::timeout(Duration::from_secs(10), events.chunk())
            .await
            .expect("finished through the second replica")
            .unwrap()
            .expect("stream open until finished");
        seen.push_str(&String::from_utf8_lossy(&chunk));
    }
    assert!(seen.contains("\"state\":\"cancelled\""), "{seen}");
    for s in [a, b, c, w] {
        s.shutdown().await.unwrap();
    }
    pg.drop_db().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_share_work_keys_and_database_builds() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let a = replica(&pg.url, Role::All, 1).await;
    let b = replica(&pg.url, Role::All, 1).await;
    let (ba, bb) = (base(&a), base(&b));
    // One idempotency key sent to both at the same moment: one job.
    let spec = example("utorque_forward_cycle.json");
    let send = |b: String| {
        let spec = spec.clone();
        async move {
            let r = http()
                .post(format!("{b}/v1/jobs"))
                .header("idempotency-key", "same-moment")
                .body(spec)
                .send()
                .await
                .unwrap();
            let v: Value = r.json().await.unwrap();
            v["id"].as_str().unwrap().to_string()
        }
    };
    let (x, y) = tokio::join!(send(ba.clone()), send(bb.clone()));
    assert_eq!(x, y, "one job for one key");
    // Work spreads over both replicas.
    let mut ids = Vec::new();
    for i in 0..30 {
        let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
        v["name"] = Value::from(format!("spread {i}"));
        v["integrator"] = serde_json::json!({"method": "rk4", "dt": 2e-6});
        ids.push(submit_id(if i % 2 == 0 { &ba } else { &bb }, &v.to_string()).await);
    }
    let mut owners = std::collections::HashSet::new();
    for id in &ids {
        let j = wait_for(&ba, id, 60.0, terminal).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        assert_eq!(j["attempts"], 1, "{j}");
        owners.insert(
            j["worker"]
                .as_str()
                .unwrap()
                .split('/')
                .next()
                .unwrap()
                .to_string(),
        );
    }
    assert_eq!(owners.len(), 2, "both replicas ran jobs: {owners:?}");
    // Two replicas asked for the same database at once: one build, both answers equal.
    let db = example("database_coulomb.json").replace("\"analytic\"", "\"simulated\"");
    let (ra, rb) = tokio::join!(
        post_body(format!("{ba}/v1/databases?wait=60"), db.clone()),
        post_body(format!("{bb}/v1/databases?wait=60"), db.clone())
    );
    assert_eq!((ra.status().as_u16(), rb.status().as_u16()), (200, 200));
    let (da, dbody) = (ra.text().await.unwrap(), rb.text().await.unwrap());
    assert_eq!(da, dbody);
    let page: Value = get_json(format!("{ba}/v1/jobs?limit=100")).await;
    let builds = page["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|j| j["kind"] == "database")
        .count();
    assert_eq!(builds, 1, "one database job for one key");
    for s in [a, b] {
        s.shutdown().await.unwrap();
    }
    pg.drop_db().await;
}

fn metric(text: &str, name: &str) -> u64 {
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{name} ")))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{name} missing"))
}

/// Two path jobs that need the same missing (simulated) database, started at the same time:
/// `bases` are the replicas they go to (one server with two workers, or two replicas).
async fn built_once(bases: &[String]) {
    let spec = example("canonical_lugre_triangle.json");
    let mut ids = Vec::new();
    for (i, b) in bases.iter().cycle().take(2).enumerate() {
        let mut v: Value = serde_json::from_str(&spec).unwrap();
        v["name"] = Value::from(format!("racer {i}"));
        ids.push((b.clone(), submit_id(b, &v.to_string()).await));
    }
    for (b, id) in &ids {
        let j = wait_for(b, id, 120.0, terminal).await;
        assert_eq!(j["state"], "succeeded", "{j}");
    }
    let (mut built, mut reused) = (0, 0);
    for b in bases {
        let m = get(format!("{b}/metrics")).await.text().await.unwrap();
        built += metric(&m, "capsubot_databases_built_total");
        reused += metric(&m, "capsubot_databases_reused_total");
    }
    assert_eq!((built, reused), (1, 1), "one build, one reuse");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_database_is_built_once_by_racing_workers_and_replicas() {
    let s = start().await;
    built_once(&[base(&s)]).await;
    s.shutdown().await.unwrap();
    let Some(pg) = postgres_db().await else {
        return;
    };
    let a = replica(&pg.url, Role::All, 1).await;
    let b = replica(&pg.url, Role::All, 1).await;
    built_once(&[base(&a), base(&b)]).await;
    for s in [a, b] {
        s.shutdown().await.unwrap();
    }
    pg.drop_db().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_starting_together_migrate_once_and_compress_the_series() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let (a, b, c) = tokio::join!(
        replica(&pg.url, Role::All, 1),
        replica(&pg.url, Role::Api, 0),
        replica(&pg.url, Role::Worker, 1)
    );
    let id = submit_id(&base(&b), &example("utorque_forward_cycle.json")).await;
    assert_eq!(
        wait_for(&base(&a), &id, 30.0, terminal).await["state"],
        "succeeded"
    );
    use sqlx::Connection;
    let mut conn = sqlx::PgConnection::connect(&pg.url).await.unwrap();
    let applied: i64 = sqlx::query_scalar("SELECT count(*) FROM _sqlx_migrations")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    let files = std::fs::read_dir(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../migrations/postgres"
    ))
    .unwrap()
    .count() as i64;
    assert_eq!(applied, files, "each PostgreSQL migration applied once");
    // The series of a finished job are stored lz4-compressed where the server has lz4
    // (migration 0005), and still served as computed (the tests of results read them back).
    let has_lz4 = sqlx::query("SET default_toast_compression = lz4")
        .execute(&mut conn)
        .await
        .is_ok();
    let compression: Option<String> =
        sqlx::query_scalar("SELECT pg_column_compression(series) FROM results WHERE job_id = $1")
            .bind(&id)
            .fetch_one(&mut conn)
            .await
            .unwrap();
    if has_lz4 {
        assert_eq!(compression.as_deref(), Some("lz4"), "series of {id}");
    }
    drop(conn);
    for s in [a, b, c] {
        s.shutdown().await.unwrap();
    }
    pg.drop_db().await;
}

/// A success's finishing statement itself sends the replicas' `finished` message (in the
/// wire form the listeners read), and a finish refused by the lease sends nothing.
/// The messages that arrive until the channel has been quiet for 300 ms.
async fn drain(listener: &mut sqlx::postgres::PgListener) -> Vec<Value> {
    let mut got = Vec::new();
    while let Ok(n) = tokio::time::timeout(Duration::from_millis(300), listener.recv()).await {
        got.push(serde_json::from_str(n.unwrap().payload()).unwrap());
    }
    got
}

/// notify.rs's wire form of a message from "replica-a".
fn wire(m: capsubot_server::hub::Outgoing) -> Value {
    let mut v = serde_json::to_value(m).unwrap();
    v["o"] = Value::from("replica-a");
    v
}

fn started(job: &str, worker: &str) -> Value {
    use capsubot_server::hub::JobEvent;
    wire(capsubot_server::hub::Outgoing::Event {
        job: job.into(),
        event: JobEvent::Started {
            worker: worker.into(),
            attempt: 1,
        },
    })
}

fn finished(job: &str) -> Value {
    wire(capsubot_server::hub::Outgoing::Finished { job: job.into() })
}

fn sorted(mut v: Vec<Value>) -> Vec<Value> {
    v.sort_by_key(|m| m.to_string());
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn starts_and_successes_tell_the_replicas_in_their_own_statements() {
    use capsubot_server::notify::CHANNEL;
    use capsubot_server::store::{EncodedResult, Store};
    let Some(pg) = postgres_db().await else {
        return;
    };
    let store = Store::open(&pg.url)
        .await
        .unwrap()
        .notifying_replicas(CHANNEL, "replica-a");
    assert!(store.notifies_replicas());
    let mut listener = sqlx::postgres::PgListener::connect(&pg.url).await.unwrap();
    listener.listen(CHANNEL).await.unwrap();
    let spec = capsubot_sim::JobSpec::from_json(&example("utorque_forward_cycle.json")).unwrap();
    let result = capsubot_sim::simulate(&spec).unwrap();
    let stored = EncodedResult::encode(result).unwrap();

    // A claim: its statement sends the job's `started`.
    let mut ids = Vec::new();
    for n in 0..2 {
        insert_job(&store, &new_job(n, 0), 100).await.unwrap();
        let claimed = store.claim("a/w0", 10_000).await.unwrap().unwrap();
        assert!(claimed.told, "the claim told the replicas");
        ids.push(claimed.job.id);
    }
    assert_eq!(
        drain(&mut listener).await,
        [started(&ids[0], "a/w0"), started(&ids[1], "a/w0")]
    );
    // A finish refused (not this lease's owner) sends nothing; a success its `finished`.
    assert!(
        store
            .finish_stored(&ids[0], "b/w0", &stored)
            .await
            .unwrap()
            .is_none()
    );
    let row = store
        .finish_stored(&ids[1], "a/w0", &stored)
        .await
        .unwrap()
        .expect("finished");
    assert_eq!(row.state, capsubot_server::job::JobState::Succeeded);
    assert_eq!(drain(&mut listener).await, [finished(&ids[1])]);

    // A group claim: one `started` for each job it claimed, with that job's worker.
    for n in 2..5 {
        insert_job(&store, &new_job(n, 0), 100).await.unwrap();
    }
    let owners = ["a/w1", "a/w2", "a/w3", "a/w4"];
    let group = store.claim_group(&owners, 10_000).await.unwrap();
    assert_eq!(group.len(), 3);
    assert!(group.iter().all(|c| c.told));
    let want: Vec<_> = group
        .iter()
        .map(|c| started(&c.job.id, c.job.worker.as_deref().unwrap()))
        .collect();
    assert_eq!(sorted(drain(&mut listener).await), sorted(want));
    // A group finish (one statement): one `finished` for each job it finished, none for the
    // item whose lease is not its owner's.
    let items = [
        (group[0].job.id.as_str(), owners[0], &stored),
        (group[1].job.id.as_str(), "b/w0", &stored),
        (group[2].job.id.as_str(), owners[2], &stored),
    ];
    let rows = store.finish_stored_group(&items).await.unwrap();
    let done: Vec<_> = rows
        .iter()
        .map(|r| r.as_ref().map(|r| r.id.clone()))
        .collect();
    assert_eq!(
        done,
        [
            Some(group[0].job.id.clone()),
            None,
            Some(group[2].job.id.clone())
        ]
    );
    assert_eq!(
        sorted(drain(&mut listener).await),
        sorted(vec![finished(&group[0].job.id), finished(&group[2].job.id)])
    );

    // A hand-over starts its job in the insert: `started` from that statement; a job the
    // same statement queues instead (a ready job waits before it) sends nothing.
    let (row, claimed) = store
        .insert_handed(&new_job(5, 0), 100, "a/w5", 10_000)
        .await
        .unwrap();
    assert!(claimed.expect("handed over").told);
    assert_eq!(drain(&mut listener).await, [started(&row.id, "a/w5")]);
    insert_job(&store, &new_job(6, 9), 100).await.unwrap();
    let (_, claimed) = store
        .insert_handed(&new_job(7, 0), 100, "a/w6", 10_000)
        .await
        .unwrap();
    assert!(claimed.is_none(), "queued behind job 6");
    assert_eq!(drain(&mut listener).await, Vec::<Value>::new());
    drop(listener);
    drop(store);
    pg.drop_db().await;
}
