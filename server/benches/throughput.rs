//! Per-job overhead of the service for tiny jobs (a bench binary, not a test):
//!
//!   CAPSUBOT_TEST_POSTGRES_URL=postgres://postgres@127.0.0.1:5432/postgres \
//!     cargo bench -p capsubot-server --bench throughput
//!
//! The server runs as its own process (the release `capsubot-server` binary, 2 workers, a
//! fresh database, its default logging sent to /dev/null), so its CPU time is read from
//! /proc apart from the client's. The tiny job is one utorque cycle (examples/
//! utorque_forward_cycle.json). Reported, per backend:
//! * sequential latency, one job at a time: `POST /v1/jobs?wait=30` + `GET .../result` over
//!   HTTP/1.1, and `SubmitJob{wait_seconds}` + `GetResult` over gRPC: median and p99;
//! * server CPU per job in the sequential HTTP phase, and beyond the simulation itself (the
//!   core's own time for the job, measured here);
//! * jobs/s server-side for 3000 jobs submitted in batches of 500 (`POST /v1/jobs:batch`),
//!   from the stored times (first created to last finished), and server CPU per job there;
//! * on PostgreSQL, the WAL written and the result bytes stored per job of the batch.
//!
//! PostgreSQL runs two replicas (one worker each, then four each) on one queue; SQLite one
//! server with two. `CAPSUBOT_BENCH_ROWS=sqlite,pg,pg4` picks rows (default all), and
//! `CAPSUBOT_BENCH_SERVER` another server build to measure.

use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use capsubot_proto::v1 as pb;
use pb::simulation_service_client::SimulationServiceClient as SimulationClient;
use serde_json::{Value, json};

const SEQUENTIAL: usize = 400;
const BATCH_JOBS: usize = 3000;
const BATCH_SIZE: usize = 500;

struct Server {
    child: Child,
    addr: SocketAddr,
}

impl Server {
    fn start(database: &str, workers: usize, tag: &str) -> Server {
        let dir =
            std::env::temp_dir().join(format!("capsubot-throughput-{}-{tag}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let addr_file = dir.join("addr");
        let _ = std::fs::remove_file(&addr_file);
        // CAPSUBOT_BENCH_SERVER: another build of the server to measure (A/B of a change
        // with one bench binary, runs alternating); default the one built with the bench.
        let binary = std::env::var("CAPSUBOT_BENCH_SERVER")
            .unwrap_or_else(|_| env!("CARGO_BIN_EXE_capsubot-server").to_string());
        let child = Command::new(binary)
            .args(["--database", database, "--listen", "127.0.0.1:0"])
            .arg("--addr-file")
            .arg(&addr_file)
            .args(["--workers", &workers.to_string()])
            .args(["--queue-limit", "100000", "--max-batch-jobs", "1000"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(30);
        let addr = loop {
            if let Ok(s) = std::fs::read_to_string(&addr_file)
                && let Ok(a) = s.trim().parse()
            {
                break a;
            }
            assert!(Instant::now() < deadline, "server did not start");
            std::thread::sleep(Duration::from_millis(20));
        };
        Server { child, addr }
    }

    /// User + system CPU time of the server process so far [s].
    fn cpu_seconds(&self) -> f64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.child.id())).unwrap();
        cpu_ticks(&stat, false) / clock_ticks()
    }

    fn base(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn clock_ticks() -> f64 {
    let out = Command::new("getconf").arg("CLK_TCK").output().unwrap();
    String::from_utf8_lossy(&out.stdout).trim().parse().unwrap()
}

/// A process's user + system CPU ticks from its /proc/<pid>/stat text, with its waited-for
/// children's when `children`. The fields after the command name (in parentheses, which may
/// hold spaces): utime, stime, cutime, cstime are the 14th to 17th fields.
fn cpu_ticks(stat: &str, children: bool) -> f64 {
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let end = if children { 15 } else { 13 };
    f[11..end].iter().map(|v| v.parse::<f64>().unwrap()).sum()
}

/// CPU time of every PostgreSQL process on this machine so far [s], with that of the
/// backends that have exited (the postmaster's children's time): the server runs here and
/// only the bench uses it.
fn postgres_cpu_seconds() -> f64 {
    let mut ticks = 0.0;
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let path = entry.path();
        if std::fs::read_to_string(path.join("comm")).is_ok_and(|c| c.trim() == "postgres")
            && let Ok(stat) = std::fs::read_to_string(path.join("stat"))
        {
            ticks += cpu_ticks(&stat, true);
        }
    }
    ticks / clock_ticks()
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn ms(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (quantile(v, 0.5) * 1e3, quantile(v, 0.99) * 1e3)
}

async fn http_job(c: &reqwest::Client, base: &str, spec: &str) -> usize {
    let r = c
        .post(format!("{base}/v1/jobs?wait=30"))
        .header("content-type", "application/json")
        .body(spec.to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let job: Value = r.json().await.unwrap();
    assert_eq!(job["state"], "succeeded", "{job}");
    let id = job["id"].as_str().unwrap();
    let body = c
        .get(format!("{base}/v1/jobs/{id}/result"))
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    body.len()
}

async fn grpc_job(c: &mut SimulationClient<tonic::transport::Channel>, spec: &str) -> usize {
    let job = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: spec.to_string(),
            wait_seconds: 30.0,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap();
    assert_eq!(job.state(), pb::JobState::Succeeded);
    c.get_result(pb::GetResultRequest {
        id: job.id,
        format: pb::ResultFormat::Json as i32,
    })
    .await
    .unwrap()
    .into_inner()
    .body
    .len()
}

fn unix_ms(rfc3339: &str) -> f64 {
    humantime::parse_rfc3339(rfc3339)
        .unwrap()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
        * 1e3
}

/// The Prometheus text of a server's /metrics.
async fn metrics_text(c: &reqwest::Client, base: &str) -> String {
    c.get(format!("{base}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

/// The sum over `servers` of a counter of their /metrics (its name without the prefix).
async fn counter_sum(c: &reqwest::Client, servers: &[Server], name: &str) -> f64 {
    let mut sum = 0.0;
    for s in servers {
        let m = metrics_text(c, &s.base()).await;
        let line = format!("capsubot_{name}_total ");
        sum += m
            .lines()
            .find_map(|l| l.strip_prefix(&line))
            .map_or(0.0, |v| v.parse::<f64>().unwrap());
    }
    sum
}

/// Submits BATCH_JOBS jobs in batches and waits for all; jobs/s from the stored times.
async fn batch_phase(c: &reqwest::Client, base: &str, spec: &Value) -> f64 {
    let mut ids = std::collections::HashSet::with_capacity(BATCH_JOBS);
    for _ in 0..BATCH_JOBS / BATCH_SIZE {
        let jobs: Vec<Value> = (0..BATCH_SIZE).map(|_| json!({ "spec": spec })).collect();
        let r: Value = c
            .post(format!("{base}/v1/jobs:batch"))
            .json(&json!({ "jobs": jobs }))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        for j in r["jobs"].as_array().unwrap() {
            ids.insert(j["id"].as_str().expect("a queued job").to_string());
        }
    }
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        let m = metrics_text(c, base).await;
        let count = |state: &str| -> f64 {
            m.lines()
                .find_map(|l| l.strip_prefix(&format!("capsubot_jobs{{state=\"{state}\"}} ")))
                .map_or(0.0, |v| v.parse().unwrap())
        };
        if count("queued") + count("running") == 0.0 {
            break;
        }
        assert!(Instant::now() < deadline, "batch did not finish");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (mut first, mut last) = (f64::INFINITY, 0f64);
    let mut cursor: Option<String> = None;
    let mut seen = 0;
    loop {
        let mut url = format!("{base}/v1/jobs?limit=500");
        if let Some(c) = &cursor {
            url.push_str(&format!("&cursor={c}"));
        }
        let page: Value = c.get(url).send().await.unwrap().json().await.unwrap();
        for j in page["jobs"].as_array().unwrap() {
            if !ids.contains(j["id"].as_str().unwrap()) {
                continue;
            }
            assert_eq!(j["state"], "succeeded", "{j}");
            seen += 1;
            first = first.min(unix_ms(j["created_at"].as_str().unwrap()));
            last = last.max(unix_ms(j["finished_at"].as_str().unwrap()));
        }
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(seen, BATCH_JOBS);
    BATCH_JOBS as f64 / ((last - first).max(1.0) / 1e3)
}

struct Row {
    backend: &'static str,
    http: (f64, f64),
    grpc: (f64, f64),
    cpu_seq_ms: f64,
    jobs_per_s: f64,
    cpu_batch_ms: f64,
    /// Jobs claimed per claim statement in the batch (workers that ask at once share one).
    claims_per_statement: f64,
    /// PostgreSQL only.
    storage: Option<PgCost>,
}

/// What PostgreSQL spent per job of the batch.
struct PgCost {
    /// The database's own CPU [ms].
    cpu_ms: f64,
    /// Write transactions (a statement outside a transaction is one).
    write_transactions: f64,
    /// WAL written [bytes] (the whole server's WAL: nothing else runs meanwhile).
    wal: f64,
    /// The results table with its TOAST and index [bytes].
    stored: f64,
}

/// One BIGINT that `query` reads from the PostgreSQL server at `url`.
async fn pg_scalar(url: &str, query: &'static str) -> i64 {
    use sqlx::Connection;
    let mut conn = sqlx::PgConnection::connect(url).await.unwrap();
    sqlx::query_scalar(query)
        .fetch_one(&mut conn)
        .await
        .unwrap()
}

/// PostgreSQL's current WAL position [bytes].
async fn wal_position(url: &str) -> i64 {
    pg_scalar(
        url,
        "SELECT pg_wal_lsn_diff(pg_current_wal_lsn(), '0/0')::bigint",
    )
    .await
}

/// The next transaction id of the PostgreSQL server (read without taking one): the write
/// transactions so far, a NOTIFY's included (nothing else uses the server meanwhile).
async fn write_transactions(url: &str) -> i64 {
    pg_scalar(
        url,
        "SELECT pg_snapshot_xmax(pg_current_snapshot())::text::bigint",
    )
    .await
}

/// Bytes of the results table (heap, TOAST, index) per stored result.
async fn stored_result_bytes(url: &str) -> f64 {
    use sqlx::Connection;
    let mut conn = sqlx::PgConnection::connect(url).await.unwrap();
    let (size, rows): (i64, i64) =
        sqlx::query_as("SELECT pg_total_relation_size('results'), (SELECT count(*) FROM results)")
            .fetch_one(&mut conn)
            .await
            .unwrap();
    size as f64 / rows.max(1) as f64
}

async fn measure(backend: &'static str, urls: &[String], workers: usize, spec: &str) -> Row {
    let servers: Vec<Server> = urls
        .iter()
        .enumerate()
        .map(|(i, u)| Server::start(u, workers, &format!("{backend}-{i}")))
        .collect();
    let s = &servers[0];
    let base = s.base();
    let http = reqwest::Client::new();
    let mut grpc = SimulationClient::connect(base.clone()).await.unwrap();
    for _ in 0..50 {
        http_job(&http, &base, spec).await;
        grpc_job(&mut grpc, spec).await;
    }
    let cpu = |servers: &[Server]| servers.iter().map(Server::cpu_seconds).sum::<f64>();
    let mut lat = Vec::with_capacity(SEQUENTIAL);
    let c0 = cpu(&servers);
    for _ in 0..SEQUENTIAL {
        let t = Instant::now();
        http_job(&http, &base, spec).await;
        lat.push(t.elapsed().as_secs_f64());
    }
    let cpu_seq_ms = (cpu(&servers) - c0) / SEQUENTIAL as f64 * 1e3;
    let http_ms = ms(&mut lat);
    lat.clear();
    for _ in 0..SEQUENTIAL {
        let t = Instant::now();
        grpc_job(&mut grpc, spec).await;
        lat.push(t.elapsed().as_secs_f64());
    }
    let grpc_ms = ms(&mut lat);
    let spec_value: Value = serde_json::from_str(spec).unwrap();
    let pg = urls[0].starts_with("postgres").then_some(urls[0].as_str());
    let c0 = cpu(&servers);
    let (wal0, xid0) = match pg {
        Some(url) => (wal_position(url).await, write_transactions(url).await),
        None => (0, 0),
    };
    let pg_cpu0 = postgres_cpu_seconds();
    let claims0 = counter_sum(&http, &servers, "jobs_claimed").await;
    let statements0 = counter_sum(&http, &servers, "claim_statements").await;
    let jobs_per_s = batch_phase(&http, &base, &spec_value).await;
    let cpu_batch_ms = (cpu(&servers) - c0) / BATCH_JOBS as f64 * 1e3;
    let pg_cpu_ms = (postgres_cpu_seconds() - pg_cpu0) / BATCH_JOBS as f64 * 1e3;
    let claims_per_statement = (counter_sum(&http, &servers, "jobs_claimed").await - claims0)
        / (counter_sum(&http, &servers, "claim_statements").await - statements0).max(1.0);
    let storage = match pg {
        Some(url) => Some(PgCost {
            cpu_ms: pg_cpu_ms,
            write_transactions: (write_transactions(url).await - xid0) as f64 / BATCH_JOBS as f64,
            wal: (wal_position(url).await - wal0) as f64 / BATCH_JOBS as f64,
            stored: stored_result_bytes(url).await,
        }),
        None => None,
    };
    Row {
        backend,
        http: http_ms,
        grpc: grpc_ms,
        cpu_seq_ms,
        jobs_per_s,
        cpu_batch_ms,
        claims_per_statement,
        storage,
    }
}

async fn fresh_pg(admin: &str, name: &str) -> String {
    use sqlx::Connection;
    let mut conn = sqlx::PgConnection::connect(admin).await.unwrap();
    for q in [
        format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"),
        format!("CREATE DATABASE {name}"),
    ] {
        sqlx::query(sqlx::AssertSqlSafe(q))
            .execute(&mut conn)
            .await
            .unwrap();
    }
    let base = admin.rsplit_once('/').map_or(admin, |(b, _)| b);
    format!("{base}/{name}")
}

#[tokio::main]
async fn main() {
    let spec = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/utorque_forward_cycle.json"
    ))
    .unwrap();
    let job = capsubot_sim::JobSpec::from_json(&spec).unwrap();
    let mut core = Vec::new();
    for _ in 0..1000 {
        let t = Instant::now();
        std::hint::black_box(capsubot_sim::simulate(&job).unwrap());
        core.push(t.elapsed().as_secs_f64());
    }
    let (core_ms, _) = ms(&mut core);
    let dir = std::env::temp_dir().join(format!("capsubot-throughput-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // CAPSUBOT_BENCH_ROWS: which rows to measure (comma-separated `sqlite`, `pg`, `pg4`;
    // default all), for A/B runs of one backend.
    let only = std::env::var("CAPSUBOT_BENCH_ROWS").ok();
    let wanted = |row: &str| {
        only.as_deref()
            .is_none_or(|o| o.split(',').any(|r| r == row))
    };
    let mut rows = Vec::new();
    if wanted("sqlite") {
        rows.push(
            measure(
                "SQLite",
                &[format!("sqlite://{}/bench.db", dir.display())],
                2,
                &spec,
            )
            .await,
        );
    }
    let pg_db = format!("capsubot_throughput_{}", std::process::id());
    let pg = std::env::var("CAPSUBOT_TEST_POSTGRES_URL").ok();
    if let Some(admin) = &pg {
        if wanted("pg") {
            let url = fresh_pg(admin, &pg_db).await;
            rows.push(
                measure(
                    "PostgreSQL, 2 replicas",
                    &[url.clone(), url.clone()],
                    1,
                    &spec,
                )
                .await,
            );
        }
        // Four workers per replica: outcomes that finish together are written in one
        // statement, and claims made together too.
        if wanted("pg4") {
            let url = fresh_pg(admin, &format!("{pg_db}_4")).await;
            rows.push(
                measure(
                    "PostgreSQL, 2 replicas x 4 workers",
                    &[url.clone(), url],
                    4,
                    &spec,
                )
                .await,
            );
        }
    }
    println!(
        "tiny job: one utorque cycle, core time {core_ms:.3} ms (median of 1000 in this process)"
    );
    println!(
        "| backend | HTTP POST ?wait + result: median / p99 [ms] | gRPC SubmitJob wait + GetResult: median / p99 [ms] \
         | server CPU per job, sequential [ms] (beyond the simulation) | batch: jobs/s (3000 jobs) | server CPU per job, batch [ms] (beyond) \
         | batch: jobs per claim statement | batch, per job: PostgreSQL's CPU [ms] / write transactions / WAL [kB] / results stored [kB] |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for r in &rows {
        let storage = r.storage.as_ref().map_or("-".to_string(), |c| {
            format!(
                "{:.2} / {:.2} / {:.1} / {:.1}",
                c.cpu_ms,
                c.write_transactions,
                c.wal / 1e3,
                c.stored / 1e3
            )
        });
        println!(
            "| {} | {:.2} / {:.2} | {:.2} / {:.2} | {:.2} ({:.2}) | {:.0} | {:.2} ({:.2}) | {:.2} | {storage} |",
            r.backend,
            r.http.0,
            r.http.1,
            r.grpc.0,
            r.grpc.1,
            r.cpu_seq_ms,
            r.cpu_seq_ms - core_ms,
            r.jobs_per_s,
            r.cpu_batch_ms,
            r.cpu_batch_ms - core_ms,
            r.claims_per_statement
        );
    }
    if pg.is_none() {
        println!("(set CAPSUBOT_TEST_POSTGRES_URL for the PostgreSQL row)");
    }
    if let Some(admin) = &pg {
        use sqlx::Connection;
        let mut conn = sqlx::PgConnection::connect(admin).await.unwrap();
        for db in [pg_db.clone(), format!("{pg_db}_4")] {
            let _ = sqlx::query(sqlx::AssertSqlSafe(format!(
                "DROP DATABASE IF EXISTS {db} WITH (FORCE)"
            )))
            .execute(&mut conn)
            .await;
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
