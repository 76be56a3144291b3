//! The store: the job queue (claim, lease, heartbeat, fenced updates, the lease sweeper),
//! results and profile databases, on one of two backends with one behaviour:
//!
//! - SQLite (the embedded default): WAL mode, a busy timeout, every write through one
//!   connection (SQLite has a single writer), reads from a pool of their own. Every write
//!   transaction starts with `BEGIN IMMEDIATE`: it takes the write lock first, so the busy
//!   timeout applies and several processes on one file only wait for each other (a deferred
//!   transaction that reads, then writes, fails at once with SQLITE_BUSY when another
//!   process wrote in between, whatever the timeout).
//! - PostgreSQL (several replicas on one queue): one pool; claims take the row with
//!   `FOR UPDATE SKIP LOCKED`, so replicas never wait for each other's claims; inserts that
//!   look up an idempotency key or a spec hash first hold a transaction-level advisory lock
//!   on it, so two replicas cannot both insert.
//!
//! Each query is written once, with `$n` placeholders and SQL both dialects accept; the few
//! differences are the [`Dialect`]'s. `on_pools!` type-checks every body once per backend.

use std::str::FromStr;
use std::time::Duration;

use capsubot_sim::SimResult;
use capsubot_sim::database::Database;
use capsubot_sim::result::Series;
use serde::Serialize;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

use crate::error::{ApiError, ApiResult};
use crate::job::{JobKind, JobState};

/// A job as stored (without its spec).
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct JobRow {
    pub id: String,
    pub kind: JobKind,
    pub name: String,
    pub state: JobState,
    pub priority: i64,
    pub spec_hash: String,
    pub idempotency_key: Option<String>,
    pub ground_friction: String,
    pub inner_friction: String,
    /// Unix milliseconds.
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    pub worker: Option<String>,
    pub attempts: i64,
    pub max_attempts: i64,
    /// The last error.
    pub error: Option<String>,
    /// Every failed attempt's error: a JSON array of [`StoredAttemptError`].
    pub errors: String,
    pub summary: Option<String>,
    pub cancel_requested: bool,
}

/// One element of `jobs.errors`.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct StoredAttemptError {
    pub attempt: i64,
    /// Unix milliseconds.
    pub at: i64,
    pub worker: Option<String>,
    pub error: String,
}

const JOB_COLUMNS: &str = "id, kind, name, state, priority, spec_hash, idempotency_key, ground_friction, inner_friction, \
     created_at, started_at, finished_at, worker, attempts, max_attempts, error, errors, summary, cancel_requested";

/// What the two SQL dialects spell differently.
#[derive(Debug)]
struct Dialect {
    /// Starts a write transaction.
    begin: &'static str,
    /// Appended to the claim's inner SELECT.
    claim_lock: &'static str,
    /// Larger of two integers.
    greatest: &'static str,
    /// Case-insensitive substring test of `name` against `$4`.
    name_contains: &'static str,
    /// Statement run first in an insert transaction, with the lock key as `$1` (or empty).
    insert_lock: &'static str,
    sqlite: bool,
}

const SQLITE: Dialect = Dialect {
    begin: "BEGIN IMMEDIATE",
    claim_lock: "",
    greatest: "MAX",
    name_contains: "instr(lower(name), lower($4)) > 0",
    insert_lock: "",
    sqlite: true,
};

const POSTGRES: Dialect = Dialect {
    begin: "BEGIN",
    claim_lock: " FOR UPDATE SKIP LOCKED",
    greatest: "GREATEST",
    name_contains: "strpos(lower(name), lower($4)) > 0",
    insert_lock: "SELECT pg_advisory_xact_lock(hashtextextended($1, 0))",
    sqlite: false,
};

impl Dialect {
    /// SQL expression: `errors` (JSON text) with one more element for the current attempt;
    /// `error` is the error text and `at` the time [unix ms] (SQL expressions).
    fn append_error(&self, error: &str, at: &str) -> String {
        if self.sqlite {
            format!(
                "json_insert(errors, '$[#]', json_object('attempt', attempts, 'at', CAST({at} AS BIGINT), \
                 'worker', worker, 'error', CAST({error} AS TEXT)))"
            )
        } else {
            format!(
                "(errors::jsonb || jsonb_build_array(jsonb_build_object('attempt', attempts, 'at', CAST({at} AS BIGINT), \
                 'worker', worker, 'error', CAST({error} AS TEXT))))::text"
            )
        }
    }

    /// SQL expression: a unix-ms column as RFC 3339 UTC text.
    fn iso_time(&self, col: &str) -> String {
        if self.sqlite {
            format!("strftime('%Y-%m-%dT%H:%M:%fZ', {col} / 1000.0, 'unixepoch')")
        } else {
            format!(
                "to_char(to_timestamp({col} / 1000.0) AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"')"
            )
        }
    }
}

#[derive(Debug, Clone)]
enum Pools {
    Sqlite { write: SqlitePool, read: SqlitePool },
    Postgres(PgPool),
}

/// Runs `$body` with `$w` (the writer) and `$r` (the reader) bound to the backend's pools;
/// the body is compiled once per backend.
macro_rules! on_pools {
    ($self:expr, |$w:ident, $r:ident| $body:expr) => {
        match &$self.pools {
            Pools::Sqlite { write, read } => {
                #[allow(unused_variables)]
                let ($w, $r) = (write, read);
                $body
            }
            Pools::Postgres(pool) => {
                #[allow(unused_variables)]
                let ($w, $r) = (pool, pool);
                $body
            }
        }
    };
}

/// The job with this id, through any connection or transaction of either backend.
macro_rules! job_by_id {
    ($e:expr, $id:expr) => {{
        let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1");
        sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
            .bind($id)
            .fetch_optional($e)
            .await
    }};
}

/// A validated job ready to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: String,
    pub kind: JobKind,
    pub name: String,
    pub priority: i64,
    pub spec_json: String,
    pub spec_hash: String,
    pub idempotency_key: Option<String>,
    pub dedupe: bool,
    pub ground_friction: String,
    pub inner_friction: String,
    pub created_at: i64,
    pub max_attempts: i64,
}

/// What the lease sweeper did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Swept {
    /// Jobs put back in the queue.
    pub requeued: u64,
    /// Jobs that had used all their attempts and failed.
    pub failed: u64,
}

/// A claimed job: its row and its normalized spec.
#[derive(Debug, Clone)]
pub struct Claimed {
    pub job: JobRow,
    pub spec_json: String,
}

#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct DatabaseInfo {
    pub key: String,
    pub source: String,
    pub rows: i64,
    pub created_at: i64,
}

#[derive(Debug, Clone)]
pub struct Store {
    pools: Pools,
    dialect: &'static Dialect,
}

/// A lock taken by [`Store::lock_key`].
#[derive(Debug)]
pub struct KeyLock(Option<sqlx::pool::PoolConnection<sqlx::Postgres>>);

impl Drop for KeyLock {
    fn drop(&mut self) {
        if let Some(conn) = self.0.take() {
            // Out of the pool and closed: PostgreSQL releases the session's locks.
            drop(conn.detach());
        }
    }
}

/// Pool sizes and timeouts of the store (PostgreSQL; SQLite uses one writer and four readers).
#[derive(Debug, Clone, Copy)]
pub struct PoolOptions {
    pub max_connections: u32,
    /// Longest statement [ms]; 0 = no limit.
    pub statement_timeout_ms: u64,
    /// Longest wait for a pooled connection.
    pub acquire_timeout: Duration,
}

impl Default for PoolOptions {
    fn default() -> Self {
        PoolOptions {
            max_connections: 10,
            statement_timeout_ms: 30_000,
            acquire_timeout: Duration::from_secs(10),
        }
    }
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

impl Store {
    /// Opens (creating if needed) the database and runs the embedded migrations.
    pub async fn open(url: &str) -> anyhow::Result<Store> {
        Store::open_with(url, PoolOptions::default()).await
    }

    /// [`Store::open`] with pool options. `postgres://` / `postgresql://` URLs select
    /// PostgreSQL, anything else SQLite. Migrations are safe when several replicas start at
    /// once (sqlx's migrator takes an advisory lock on PostgreSQL).
    pub async fn open_with(url: &str, options: PoolOptions) -> anyhow::Result<Store> {
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            let mut opts = PgConnectOptions::from_str(url)?;
            if options.statement_timeout_ms > 0 {
                opts = opts.options([(
                    "statement_timeout",
                    options.statement_timeout_ms.to_string(),
                )]);
            }
            let pool = PgPoolOptions::new()
                .max_connections(options.max_connections.max(2))
                .acquire_timeout(options.acquire_timeout)
                .connect_with(opts)
                .await?;
            sqlx::migrate!("../migrations/postgres").run(&pool).await?;
            return Ok(Store {
                pools: Pools::Postgres(pool),
                dialect: &POSTGRES,
            });
        }
        let opts = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let memory = url.contains(":memory:");
        let write = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(opts.clone())
            .await?;
        sqlx::migrate!("../migrations/sqlite").run(&write).await?;
        // An in-memory database exists once per connection: share the writer.
        let read = if memory {
            write.clone()
        } else {
            SqlitePoolOptions::new()
                .max_connections(4)
                .connect_with(opts.read_only(true))
                .await?
        };
        Ok(Store {
            pools: Pools::Sqlite { write, read },
            dialect: &SQLITE,
        })
    }

    /// The PostgreSQL pool, for LISTEN/NOTIFY (None on SQLite).
    pub fn postgres(&self) -> Option<&PgPool> {
        match &self.pools {
            Pools::Postgres(p) => Some(p),
            Pools::Sqlite { .. } => None,
        }
    }

    /// Holds a session-level advisory lock on `key` across replicas until dropped (PostgreSQL;
    /// on SQLite one process owns the file's work and the lock is a no-op). Dropping closes the
    /// lock's connection, which releases the lock even if the holder panicked.
    pub async fn lock_key(&self, key: &str) -> ApiResult<KeyLock> {
        let Pools::Postgres(pool) = &self.pools else {
            return Ok(KeyLock(None));
        };
        let mut conn = pool.acquire().await?;
        sqlx::query("SELECT pg_advisory_lock(hashtextextended($1, 1))")
            .bind(key)
            .execute(&mut *conn)
            .await?;
        Ok(KeyLock(Some(conn)))
    }

    pub async fn ping(&self) -> bool {
        on_pools!(self, |w, r| {
            sqlx::query("SELECT 1").execute(r).await.is_ok()
        })
    }

    /// Inserts a job, or returns an existing one (same idempotency key, or same spec hash with
    /// `dedupe`). The queue limit applies to new jobs only. Returns (job, existing).
    pub async fn insert_job(&self, new: &NewJob, queue_limit: u64) -> ApiResult<(JobRow, bool)> {
        on_pools!(self, |w, r| {
            let mut tx = w.begin_with(self.dialect.begin).await?;
            if !self.dialect.insert_lock.is_empty() {
                let keys = [
                    new.idempotency_key.as_deref(),
                    new.dedupe.then_some(new.spec_hash.as_str()),
                ];
                for k in keys.into_iter().flatten() {
                    sqlx::query(self.dialect.insert_lock)
                        .bind(k)
                        .execute(&mut *tx)
                        .await?;
                }
            }
            if let Some(key) = &new.idempotency_key {
                let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE idempotency_key = $1");
                if let Some(row) = sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
                    .bind(key)
                    .fetch_optional(&mut *tx)
                    .await?
                {
                    if row.spec_hash != new.spec_hash {
                        return Err(ApiError::Conflict(format!(
                            "idempotency key {key:?} was used for job {} with a different spec (hash {})",
                            row.id, row.spec_hash
                        )));
                    }
                    return Ok((row, true));
                }
            }
            if new.dedupe {
                let q = format!(
                    "SELECT {JOB_COLUMNS} FROM jobs WHERE spec_hash = $1 AND state IN ('queued', 'running', 'succeeded') \
                 ORDER BY id DESC LIMIT 1"
                );
                if let Some(row) = sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
                    .bind(&new.spec_hash)
                    .fetch_optional(&mut *tx)
                    .await?
                {
                    return Ok((row, true));
                }
            }
            let queued: i64 =
                sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")
                    .fetch_one(&mut *tx)
                    .await?;
            if queued as u64 >= queue_limit {
                return Err(ApiError::QueueFull {
                    queued: queued as u64,
                    limit: queue_limit,
                });
            }
            sqlx::query(
            "INSERT INTO jobs (id, name, state, priority, spec, spec_hash, idempotency_key, ground_friction, inner_friction, created_at, max_attempts, kind) \
             VALUES ($1, $2, 'queued', $3, $4, $5, $6, $7, $8, $9, $10, $11)",
        )
        .bind(&new.id)
        .bind(&new.name)
        .bind(new.priority)
        .bind(&new.spec_json)
        .bind(&new.spec_hash)
        .bind(&new.idempotency_key)
        .bind(&new.ground_friction)
        .bind(&new.inner_friction)
        .bind(new.created_at)
        .bind(new.max_attempts)
        .bind(new.kind)
        .execute(&mut *tx)
        .await?;
            let row = job_by_id!(&mut *tx, &new.id)?
                .ok_or_else(|| ApiError::Internal("inserted job vanished".into()))?;
            tx.commit().await?;
            Ok((row, false))
        })
    }

    pub async fn get_job(&self, id: &str) -> ApiResult<JobRow> {
        on_pools!(self, |w, r| {
            job_by_id!(r, id)?.ok_or_else(|| ApiError::NotFound(format!("job {id}")))
        })
    }

    pub async fn get_spec(&self, id: &str) -> ApiResult<String> {
        on_pools!(self, |w, r| {
            sqlx::query_scalar("SELECT spec FROM jobs WHERE id = $1")
                .bind(id)
                .fetch_optional(r)
                .await?
                .ok_or_else(|| ApiError::NotFound(format!("job {id}")))
        })
    }

    /// Newest first; `before` is the id of the last job of the previous page; `name` filters
    /// by a case-insensitive substring of the job's name.
    pub async fn list_jobs(
        &self,
        state: Option<JobState>,
        name: Option<&str>,
        limit: i64,
        before: Option<&str>,
    ) -> ApiResult<Vec<JobRow>> {
        on_pools!(self, |w, r| {
            let q = format!(
                "SELECT {JOB_COLUMNS} FROM jobs WHERE ($1 IS NULL OR state = $1) AND ($2 IS NULL OR id < $2) \
             AND ($4 IS NULL OR {}) ORDER BY id DESC LIMIT $3",
                self.dialect.name_contains
            );
            Ok(sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
                .bind(state)
                .bind(before)
                .bind(limit)
                .bind(name)
                .fetch_all(r)
                .await?)
        })
    }

    /// Atomically claims the best queued job (highest priority, then oldest) for `owner`.
    pub async fn claim(&self, owner: &str, lease_ms: i64) -> ApiResult<Option<Claimed>> {
        on_pools!(self, |w, r| {
            let now = now_ms();
            let q = format!(
                "UPDATE jobs SET state = 'running', lease_owner = $1, worker = $1, lease_expires_at = $2, \
             started_at = COALESCE(started_at, $3), attempts = attempts + 1 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' AND not_before <= $3 \
                         ORDER BY priority DESC, created_at, id LIMIT 1{}) \
             RETURNING {JOB_COLUMNS}, spec",
                self.dialect.claim_lock
            );
            let row = sqlx::query(sqlx::AssertSqlSafe(q))
                .bind(owner)
                .bind(now + lease_ms)
                .bind(now)
                .fetch_optional(w)
                .await?;
            let Some(row) = row else { return Ok(None) };
            use sqlx::{FromRow, Row};
            let job = JobRow::from_row(&row)?;
            let spec_json: String = row.try_get("spec")?;
            Ok(Some(Claimed { job, spec_json }))
        })
    }

    /// Extends the lease; false when it is no longer ours (requeued after expiry).
    pub async fn heartbeat(&self, id: &str, owner: &str, lease_ms: i64) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let r = sqlx::query("UPDATE jobs SET lease_expires_at = $1 WHERE id = $2 AND lease_owner = $3 AND state = 'running'")
            .bind(now_ms() + lease_ms)
            .bind(id)
            .bind(owner)
            .execute(w)
            .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    pub async fn cancel_requested(&self, id: &str) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            Ok(
                sqlx::query_scalar::<_, bool>("SELECT cancel_requested FROM jobs WHERE id = $1")
                    .bind(id)
                    .fetch_optional(r)
                    .await?
                    .unwrap_or(false),
            )
        })
    }

    /// Stores the result and marks the job succeeded, if the lease is still ours.
    /// Takes the result by value: the series is encoded once and dropped, never copied.
    pub async fn finish_success(
        &self,
        id: &str,
        owner: &str,
        mut result: SimResult,
    ) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let summary = serde_json::to_string(&result.summary)?;
            let series = std::mem::take(&mut result.series);
            let (columns, len, blob) = encode_series(&series);
            drop(series);
            let rest = serde_json::to_string(&result)?;
            drop(result);
            let mut tx = w.begin_with(self.dialect.begin).await?;
            let r = sqlx::query(
            "UPDATE jobs SET state = 'succeeded', finished_at = $1, summary = $2, error = NULL, lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $3 AND lease_owner = $4 AND state = 'running'",
        )
        .bind(now_ms())
        .bind(&summary)
        .bind(id)
        .bind(owner)
        .execute(&mut *tx)
        .await?;
            if r.rows_affected() != 1 {
                return Ok(false);
            }
            sqlx::query("INSERT INTO results (job_id, result, series_columns, series_len, series) VALUES ($1, $2, $3, $4, $5) \
             ON CONFLICT (job_id) DO UPDATE SET result = excluded.result, series_columns = excluded.series_columns, \
             series_len = excluded.series_len, series = excluded.series")
            .bind(id)
            .bind(&rest)
            .bind(&columns)
            .bind(len as i64)
            .bind(&blob)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            Ok(true)
        })
    }

    /// Marks a database job succeeded (its database is stored under its spec_hash), if the
    /// lease is still ours. `summary` is the job's summary JSON (key, rows).
    pub async fn finish_database(&self, id: &str, owner: &str, summary: &str) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let r = sqlx::query(
            "UPDATE jobs SET state = 'succeeded', finished_at = $1, summary = $2, error = NULL, lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $3 AND lease_owner = $4 AND state = 'running' AND kind = 'database'",
        )
        .bind(now_ms())
        .bind(summary)
        .bind(id)
        .bind(owner)
        .execute(w)
        .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// Ends a job as cancelled, if the lease is still ours.
    pub async fn finish_cancelled(&self, id: &str, owner: &str) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let r = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', finished_at = $1, lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $2 AND lease_owner = $3 AND state = 'running'",
        )
        .bind(now_ms())
        .bind(id)
        .bind(owner)
        .execute(w)
        .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// Ends a job as failed with `error` (also kept in its error list), if the lease is
    /// still ours.
    pub async fn finish_failed(&self, id: &str, owner: &str, error: &str) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let q = format!(
                "UPDATE jobs SET state = 'failed', finished_at = $1, error = $2, errors = {}, \
             lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $3 AND lease_owner = $4 AND state = 'running'",
                self.dialect.append_error("$2", "$1")
            );
            let r = sqlx::query(sqlx::AssertSqlSafe(q))
                .bind(now_ms())
                .bind(error)
                .bind(id)
                .bind(owner)
                .execute(w)
                .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// Puts a running job back in the queue after a failed attempt (kept in its error list),
    /// claimable again from `not_before` [unix ms].
    pub async fn retry_later(
        &self,
        id: &str,
        owner: &str,
        not_before: i64,
        error: &str,
    ) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let q = format!(
                "UPDATE jobs SET state = 'queued', not_before = $1, error = $2, errors = {}, \
             lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $3 AND lease_owner = $4 AND state = 'running'",
                self.dialect.append_error("$2", "$5")
            );
            let r = sqlx::query(sqlx::AssertSqlSafe(q))
                .bind(not_before)
                .bind(error)
                .bind(id)
                .bind(owner)
                .bind(now_ms())
                .execute(w)
                .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// Puts a running job back in the queue at once without spending its attempt (this
    /// server is shutting down; the job did nothing wrong).
    pub async fn requeue_unspent(&self, id: &str, owner: &str) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let q = format!(
                "UPDATE jobs SET state = 'queued', not_before = 0, attempts = {}(attempts - 1, 0), \
             lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $1 AND lease_owner = $2 AND state = 'running'",
                self.dialect.greatest
            );
            let r = sqlx::query(sqlx::AssertSqlSafe(q))
                .bind(id)
                .bind(owner)
                .execute(w)
                .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// Jobs whose lease expired (their worker died: crash, kill, out of memory) lose that
    /// attempt: they go back to the queue while attempts < max_attempts and fail otherwise,
    /// with "worker lost" in their error list either way.
    pub async fn sweep_expired(&self) -> ApiResult<Swept> {
        on_pools!(self, |w, r| {
            let now = now_ms();
            let expired_at = self.dialect.iso_time("lease_expires_at");
            let lost = format!("'worker lost (its lease expired at ' || {expired_at} || ')'");
            let mut tx = w.begin_with(self.dialect.begin).await?;
            let q = format!(
                "UPDATE jobs SET state = 'failed', finished_at = $1, \
             error = 'worker lost ' || attempts || ' times (max_attempts ' || max_attempts || '), last on ' || \
                     COALESCE(worker, '?') || ' at ' || {expired_at}, \
             errors = {}, lease_owner = NULL, lease_expires_at = NULL \
             WHERE state = 'running' AND lease_expires_at < $1 AND attempts >= max_attempts",
                self.dialect.append_error(&lost, "$1")
            );
            let failed = sqlx::query(sqlx::AssertSqlSafe(q))
                .bind(now)
                .execute(&mut *tx)
                .await?
                .rows_affected();
            let q = format!(
                "UPDATE jobs SET state = 'queued', error = {lost}, errors = {}, lease_owner = NULL, lease_expires_at = NULL \
             WHERE state = 'running' AND lease_expires_at < $1",
                self.dialect.append_error(&lost, "$1")
            );
            let requeued = sqlx::query(sqlx::AssertSqlSafe(q))
                .bind(now)
                .execute(&mut *tx)
                .await?
                .rows_affected();
            tx.commit().await?;
            Ok(Swept { requeued, failed })
        })
    }

    /// Cancels a queued job at once; flags a running one (its worker stops at the next check).
    pub async fn cancel(&self, id: &str) -> ApiResult<JobRow> {
        on_pools!(self, |w, r| {
            sqlx::query("UPDATE jobs SET state = 'cancelled', finished_at = $1, cancel_requested = TRUE WHERE id = $2 AND state = 'queued'")
            .bind(now_ms())
            .bind(id)
            .execute(w)
            .await?;
            sqlx::query(
                "UPDATE jobs SET cancel_requested = TRUE WHERE id = $1 AND state = 'running'",
            )
            .bind(id)
            .execute(w)
            .await?;
            job_by_id!(w, id)?.ok_or_else(|| ApiError::NotFound(format!("job {id}")))
        })
    }

    pub async fn counts_by_state(&self) -> ApiResult<Vec<(JobState, i64)>> {
        on_pools!(self, |w, r| {
            Ok(sqlx::query_as::<_, (JobState, i64)>(
                "SELECT state, COUNT(*) FROM jobs GROUP BY state ORDER BY state",
            )
            .fetch_all(r)
            .await?)
        })
    }

    /// The stored result of a succeeded job, rebuilt exactly (series decoded from the blob).
    pub async fn get_result(&self, id: &str) -> ApiResult<Option<SimResult>> {
        on_pools!(self, |w, r| {
            let row: Option<(String, String, i64, Vec<u8>)> = sqlx::query_as(
                "SELECT result, series_columns, series_len, series FROM results WHERE job_id = $1",
            )
            .bind(id)
            .fetch_optional(r)
            .await?;
            let Some((rest, columns, len, blob)) = row else {
                return Ok(None);
            };
            let mut result: SimResult = serde_json::from_str(&rest)?;
            result.series =
                decode_series(&columns, len as usize, &blob).map_err(ApiError::Internal)?;
            Ok(Some(result))
        })
    }

    pub async fn get_database(&self, key: &str) -> ApiResult<Option<String>> {
        on_pools!(self, |w, r| {
            Ok(
                sqlx::query_scalar("SELECT body FROM databases WHERE key = $1")
                    .bind(key)
                    .fetch_optional(r)
                    .await?,
            )
        })
    }

    /// Stores a database unless one with the key exists (rows are deterministic: equal keys,
    /// equal bodies). Returns true if it was inserted.
    pub async fn put_database(&self, spec_json: &str, db: &Database) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let body = serde_json::to_string(db)?;
            let source = serde_json::to_value(db.source)?
                .as_str()
                .unwrap_or_default()
                .to_string();
            let r = sqlx::query("INSERT INTO databases (key, spec, body, source, rows, created_at) VALUES ($1, $2, $3, $4, $5, $6) \
             ON CONFLICT (key) DO NOTHING")
            .bind(&db.key)
            .bind(spec_json)
            .bind(&body)
            .bind(source)
            .bind((db.utorque.len() + db.contrarium.len()) as i64)
            .bind(now_ms())
            .execute(w)
            .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    pub async fn list_databases(&self) -> ApiResult<Vec<DatabaseInfo>> {
        on_pools!(self, |w, r| {
            Ok(sqlx::query_as::<_, DatabaseInfo>(
                "SELECT key, source, rows, created_at FROM databases ORDER BY created_at, key",
            )
            .fetch_all(r)
            .await?)
        })
    }
}

/// Series as (comma-separated column names, samples, little-endian f64 columns one after
/// another): 8 bytes a value, no per-sample rows.
pub fn encode_series(s: &Series) -> (String, usize, Vec<u8>) {
    let cols = s.columns();
    let len = s.t.len();
    let mut blob = Vec::with_capacity(cols.len() * len * 8);
    for (_, c) in &cols {
        for v in c.iter() {
            blob.extend_from_slice(&v.to_le_bytes());
        }
    }
    (
        cols.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(","),
        len,
        blob,
    )
}

pub fn decode_series(columns: &str, len: usize, blob: &[u8]) -> Result<Series, String> {
    let names: Vec<&str> = if columns.is_empty() {
        Vec::new()
    } else {
        columns.split(',').collect()
    };
    if blob.len() != names.len() * len * 8 {
        return Err(format!(
            "series blob has {} bytes, expected {}",
            blob.len(),
            names.len() * len * 8
        ));
    }
    let mut cols = Vec::with_capacity(names.len());
    for (i, n) in names.iter().enumerate() {
        let chunk = &blob[i * len * 8..(i + 1) * len * 8];
        let col = chunk
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect();
        cols.push((n.to_string(), col));
    }
    Series::from_columns(cols)
}
