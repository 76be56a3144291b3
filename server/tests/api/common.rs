use std::time::Duration;

use capsubot_server::{Config, RunningServer};
use serde_json::Value;

/// A fresh database file under the system temp dir.
pub fn temp_db() -> (String, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("capsubot-test-{}", uuid_like()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("test.db");
    (format!("sqlite://{}", path.display()), dir)
}

fn uuid_like() -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    format!(
        "{}-{t}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

pub async fn start_with(edit: impl FnOnce(&mut Config)) -> RunningServer {
    let (url, _dir) = temp_db();
    let mut c = Config::for_tests(&url);
    c.lease_seconds = 2.0;
    c.shutdown_grace_seconds = 5.0;
    edit(&mut c);
    capsubot_server::start(c).await.unwrap()
}

pub async fn start() -> RunningServer {
    start_with(|_| {}).await
}

/// A directory under `dir` holding the `dialect`'s migrations of an older release: those
/// before the first whose name contains `first_new`.
pub fn migrations_before(
    dir: &std::path::Path,
    dialect: &str,
    first_new: &str,
) -> std::path::PathBuf {
    let src = format!("{}/../migrations/{dialect}", env!("CARGO_MANIFEST_DIR"));
    let old = dir.join(format!("old-{dialect}"));
    std::fs::create_dir_all(&old).unwrap();
    let mut names: Vec<String> = std::fs::read_dir(&src)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    for name in names.iter().take_while(|n| !n.contains(first_new)) {
        std::fs::copy(format!("{src}/{name}"), old.join(name)).unwrap();
    }
    old
}

pub fn example(name: &str) -> String {
    std::fs::read_to_string(format!("{}/../examples/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

/// The Coulomb triangle with a tiny fixed step: ~16 million steps, about a second of work.
pub fn slow_spec(name: &str) -> String {
    let mut v: Value = serde_json::from_str(&example("thesis_triangle_coulomb.json")).unwrap();
    v["name"] = Value::from(name);
    v["integrator"] = serde_json::json!({"method": "rk4", "dt": 1e-6, "output_dt": 1e-3});
    v.to_string()
}

/// The same spec run by the core locally: the bytes the server must return.
pub fn local_result_bytes(spec: &str) -> Vec<u8> {
    let s = capsubot_sim::JobSpec::from_json(spec).unwrap();
    serde_json::to_vec(&capsubot_sim::simulate(&s).unwrap()).unwrap()
}

/// A client that sends JSON bodies, as the API requires of every POST.
pub fn http() -> reqwest::Client {
    let mut headers = reqwest::header::HeaderMap::new();
    headers.insert(
        reqwest::header::CONTENT_TYPE,
        reqwest::header::HeaderValue::from_static("application/json"),
    );
    reqwest::Client::builder()
        .default_headers(headers)
        .timeout(Duration::from_secs(60))
        .build()
        .unwrap()
}

pub async fn job(base: &str, id: &str) -> Value {
    http()
        .get(format!("{base}/v1/jobs/{id}"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

/// Polls a job until `pred` holds (or panics after `secs`).
pub async fn wait_for(base: &str, id: &str, secs: f64, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = std::time::Instant::now() + Duration::from_secs_f64(secs);
    loop {
        let j = job(base, id).await;
        if pred(&j) {
            return j;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "timed out waiting for job {id}: {j}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

pub fn terminal(j: &Value) -> bool {
    matches!(
        j["state"].as_str(),
        Some("succeeded" | "failed" | "cancelled")
    )
}

pub async fn submit(base: &str, spec: &str) -> Value {
    let r = http()
        .post(format!("{base}/v1/jobs"))
        .body(spec.to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
    r.json().await.unwrap()
}

/// Submits and returns the new job's id.
pub async fn submit_id(base: &str, spec: &str) -> String {
    submit(base, spec).await["id"].as_str().unwrap().to_string()
}

/// POST a body, panicking on transport errors (the status is the caller's to check).
pub async fn post_body(
    url: impl reqwest::IntoUrl,
    body: impl Into<reqwest::Body>,
) -> reqwest::Response {
    http().post(url).body(body).send().await.unwrap()
}

/// GET, panicking on transport errors.
pub async fn get(url: impl reqwest::IntoUrl) -> reqwest::Response {
    http().get(url).send().await.unwrap()
}

/// A database of its own on the test PostgreSQL server, dropped by [`PgDb::drop_db`].
#[derive(Debug)]
pub struct PgDb {
    pub url: String,
    admin: String,
    name: String,
}

/// The environment variable naming the test PostgreSQL server (an admin URL, e.g.
/// `postgres://postgres@127.0.0.1:5432/postgres`).
pub const PG_ENV: &str = "CAPSUBOT_TEST_POSTGRES_URL";

/// A fresh PostgreSQL database, or None (with one line saying how to enable the tests) when
/// no server is configured. Under CI=true a missing or unreachable server fails the test.
pub async fn postgres_db() -> Option<PgDb> {
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    let admin = match std::env::var(PG_ENV) {
        Ok(u) if !u.is_empty() => u,
        _ => {
            assert!(
                !ci,
                "CI=true but {PG_ENV} is not set: the PostgreSQL tests must run"
            );
            eprintln!(
                "skipping the PostgreSQL half of this test: set {PG_ENV}=postgres://postgres@127.0.0.1:5432/postgres to run it"
            );
            return None;
        }
    };
    use sqlx::Connection;
    let mut conn = sqlx::PgConnection::connect(&admin)
        .await
        .unwrap_or_else(|e| panic!("{PG_ENV}={admin} is unreachable: {e}"));
    let name = format!("capsubot_test_{}", uuid_like().replace('-', "_"));
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .execute(&mut conn)
        .await
        .unwrap();
    let base = admin.rsplit_once('/').map_or(admin.as_str(), |(b, _)| b);
    Some(PgDb {
        url: format!("{base}/{name}"),
        admin,
        name,
    })
}

impl PgDb {
    pub async fn drop_db(self) {
        use sqlx::Connection;
        let mut conn = sqlx::PgConnection::connect(&self.admin).await.unwrap();
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "DROP DATABASE IF EXISTS {} WITH (FORCE)",
            self.name
        )))
        .execute(&mut conn)
        .await
        .unwrap();
    }
}

/// GET a JSON document.
pub async fn get_json(url: impl reqwest::IntoUrl) -> Value {
    get(url).await.json().await.unwrap()
}

/// The served result document of a job.
pub async fn result_bytes(base: &str, id: &str) -> Vec<u8> {
    get(format!("{base}/v1/jobs/{id}/result"))
        .await
        .bytes()
        .await
        .unwrap()
        .to_vec()
}

/// How many jobs the server lists (at most 500).
pub async fn job_count(base: &str) -> usize {
    get_json(format!("{base}/v1/jobs?limit=500")).await["jobs"]
        .as_array()
        .unwrap()
        .len()
}

/// A plain queued job for the store tests: job `n` (ids and creation times in order).
pub fn new_job(n: u32, priority: i64) -> capsubot_server::store::NewJob {
    use capsubot_server::store::{NewJob, now_ms};
    NewJob {
        id: format!("{:020}-{n:04}", now_ms()),
        priority,
        created_at: now_ms() + i64::from(n),
        ..NewJob::new(
            capsubot_server::job::JobKind::Simulation,
            format!("job {n}"),
            "{}".into(),
            format!("hash-{n}"),
            ["coulomb", "none"],
            3,
        )
    }
}

/// A server process killed when dropped: a test that panics leaves no process behind.
pub struct KillOnDrop(pub std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A connection pool of either backend, for the statements of the migration tests.
pub enum Db {
    Sqlite(sqlx::SqlitePool),
    Postgres(sqlx::PgPool),
}

impl Db {
    pub async fn connect(url: &str) -> Db {
        if url.starts_with("postgres") {
            Db::Postgres(sqlx::PgPool::connect(url).await.unwrap())
        } else {
            Db::Sqlite(
                sqlx::SqlitePool::connect(&format!("{url}?mode=rwc"))
                    .await
                    .unwrap(),
            )
        }
    }

    pub async fn migrate(&self, dir: &std::path::Path) {
        let m = sqlx::migrate::Migrator::new(dir).await.unwrap();
        match self {
            Db::Sqlite(p) => m.run(p).await.unwrap(),
            Db::Postgres(p) => m.run(p).await.unwrap(),
        }
    }

    pub async fn exec(&self, sql: &str) -> Result<(), sqlx::Error> {
        let q = || sqlx::AssertSqlSafe(sql.to_string());
        match self {
            Db::Sqlite(p) => sqlx::query(q()).execute(p).await.map(drop),
            Db::Postgres(p) => sqlx::query(q()).execute(p).await.map(drop),
        }
    }

    /// A byte-string literal of this dialect.
    pub fn bytes(&self, hex: &str) -> String {
        match self {
            Db::Sqlite(_) => format!("X'{hex}'"),
            Db::Postgres(_) => format!("'\\x{hex}'::bytea"),
        }
    }

    pub async fn close(self) {
        match self {
            Db::Sqlite(p) => p.close().await,
            Db::Postgres(p) => p.close().await,
        }
    }
}

/// One job inserted as a submission of one would be: the store's batch insert of one.
pub async fn insert_job(
    store: &capsubot_server::store::Store,
    new: &capsubot_server::store::NewJob,
    queue_limit: u64,
) -> capsubot_server::error::ApiResult<(capsubot_server::store::JobRow, bool)> {
    store
        .insert_jobs(std::slice::from_ref(new), queue_limit)
        .await?
        .pop()
        .expect("one answer for one job")
}

/// Stores a simulation's result and marks its job succeeded, as a worker does.
pub async fn finish_success(
    store: &capsubot_server::store::Store,
    id: &str,
    owner: &str,
    result: capsubot_sim::SimResult,
) -> capsubot_server::error::ApiResult<Option<capsubot_server::store::JobRow>> {
    let stored = capsubot_server::store::EncodedResult::encode(result)?;
    store.finish_stored(id, owner, &stored).await
}
