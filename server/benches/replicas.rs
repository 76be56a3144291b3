//! Run throughput of the queue: jobs/s with 1, 2 and 3 worker replicas on PostgreSQL, and one
//! on SQLite, for tiny jobs (~0.4 ms of simulation) and ~50 ms jobs. Measured server-side from
//! the stored timestamps (first start to last finish), with every job queued before the
//! workers start, so the submitting client is not part of the number.
//!
//!   CAPSUBOT_TEST_POSTGRES_URL=postgres://postgres@127.0.0.1:5432/postgres \
//!     cargo bench -p capsubot-server --bench replicas
//!
//! In-process replicas (one worker each) on one machine: they share its cores, so this
//! measures the queue's overhead and scaling on this machine, not a cluster's capacity.

use std::time::{Duration, Instant};

use capsubot_server::config::Role;
use capsubot_server::job::JobState;
use capsubot_server::service::SubmitOptions;
use sqlx::Connection;

fn spec(dt: Option<f64>) -> String {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/utorque_forward_cycle.json"
    ))
    .unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    if let Some(dt) = dt {
        v["integrator"] = serde_json::json!({"method": "rk4", "dt": dt});
    }
    v.to_string()
}

async fn server(url: &str, role: Role, workers: usize) -> capsubot_server::RunningServer {
    let mut c = capsubot_server::Config::for_tests(url);
    c.role = role;
    c.workers = Some(workers);
    c.queue_limit = 100_000;
    c.shutdown_grace_seconds = 5.0;
    capsubot_server::start(c).await.unwrap()
}

/// Jobs per second of `replicas` worker replicas draining `jobs` queued copies of `spec`.
async fn run(url: &str, replicas: usize, spec: &str, jobs: usize) -> f64 {
    let api = server(url, Role::Api, 0).await;
    for _ in 0..jobs {
        api.state
            .submit(spec, SubmitOptions::default())
            .await
            .unwrap();
    }
    let mut workers = Vec::new();
    for _ in 0..replicas {
        workers.push(server(url, Role::Worker, 1).await);
    }
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        let counts = api.state.store.counts_by_state().await.unwrap();
        let done: i64 = counts
            .iter()
            .filter(|(s, _)| s.is_terminal())
            .map(|(_, n)| n)
            .sum();
        if done as usize >= jobs {
            break;
        }
        assert!(Instant::now() < deadline, "jobs did not finish");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let page = api
        .state
        .store
        .list_jobs(None, None, jobs as i64, None)
        .await
        .unwrap();
    assert!(page.iter().all(|j| j.state == JobState::Succeeded));
    let first = page.iter().filter_map(|j| j.started_at).min().unwrap();
    let last = page.iter().filter_map(|j| j.finished_at).max().unwrap();
    for w in workers {
        w.shutdown().await.unwrap();
    }
    api.shutdown().await.unwrap();
    jobs as f64 / ((last - first).max(1) as f64 / 1e3)
}

async fn fresh_pg(admin: &str, n: usize) -> (String, String) {
    let mut conn = sqlx::PgConnection::connect(admin).await.unwrap();
    let name = format!("capsubot_bench_{}_{n}", std::process::id());
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "DROP DATABASE IF EXISTS {name} WITH (FORCE)"
    )))
    .execute(&mut conn)
    .await
    .unwrap();
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .execute(&mut conn)
        .await
        .unwrap();
    let base = admin.rsplit_once('/').map_or(admin, |(b, _)| b);
    (format!("{base}/{name}"), name)
}

async fn drop_pg(admin: &str, name: &str) {
    let mut conn = sqlx::PgConnection::connect(admin).await.unwrap();
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "DROP DATABASE IF EXISTS {name} WITH (FORCE)"
    )))
    .execute(&mut conn)
    .await
    .unwrap();
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let pg = std::env::var("CAPSUBOT_TEST_POSTGRES_URL").ok();
        let kinds = [
            ("tiny (~0.4 ms)", spec(None), 600),
            ("~50 ms (RK4, dt 3e-7 s)", spec(Some(3e-7)), 60),
        ];
        println!("| jobs | backend | worker replicas | jobs/s |");
        println!("|---|---|---|---|");
        let mut n = 0;
        for (label, spec, jobs) in &kinds {
            let dir = std::env::temp_dir().join(format!("capsubot-bench-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let url = format!("sqlite://{}/bench-{n}.db", dir.display());
            let r = run(&url, 1, spec, *jobs).await;
            println!("| {label} | SQLite | 1 | {r:.0} |");
            let _ = std::fs::remove_dir_all(&dir);
            let Some(admin) = &pg else {
                println!("(set CAPSUBOT_TEST_POSTGRES_URL for the PostgreSQL rows)");
                continue;
            };
            for replicas in 1..=3 {
                n += 1;
                let (url, name) = fresh_pg(admin, n).await;
                let r = run(&url, replicas, spec, *jobs).await;
                println!("| {label} | PostgreSQL | {replicas} | {r:.0} |");
                drop_pg(admin, &name).await;
            }
        }
    });
}
