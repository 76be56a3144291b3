//! The SQLite store: the job queue (claim, lease, heartbeat, fenced updates, requeue of
//! expired leases), results and profile databases.
//!
//! WAL mode, a busy timeout, and every write through one connection (SQLite has a single
//! writer; funnelling writes avoids "database is locked"); reads use a pool of their own.
//! Every write transaction starts with `BEGIN IMMEDIATE`: it takes the write lock first, so
//! the busy timeout applies and several processes on one file only wait for each other (a
//! deferred transaction that reads, then writes, fails at once with SQLITE_BUSY when
//! another process wrote in between, whatever the timeout).

use std::str::FromStr;
use std::time::Duration;

use capsubot_sim::SimResult;
use capsubot_sim::database::Database;
use capsubot_sim::result::Series;
use serde::Serialize;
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

/// SQL expression: `errors` with one more element for the current attempt; `$E` is the error
/// text and `$T` the time [unix ms] (placeholders substituted by the caller).
fn append_error(error: &str, at: &str) -> String {
    format!(
        "json_insert(errors, '$[#]', json_object('attempt', attempts, 'at', {at}, 'worker', worker, 'error', {error}))"
    )
}

const BEGIN: &str = "BEGIN IMMEDIATE";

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
    write: SqlitePool,
    read: SqlitePool,
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

impl Store {
    /// Opens (creating if needed) the database and runs the embedded migrations.
    pub async fn open(url: &str) -> anyhow::Result<Store> {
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
        sqlx::migrate!("../migrations").run(&write).await?;
        // An in-memory database exists once per connection: share the writer.
        let read = if memory {
            write.clone()
        } else {
            SqlitePoolOptions::new()
                .max_connections(4)
                .connect_with(opts.read_only(true))
                .await?
        };
        Ok(Store { write, read })
    }

    pub async fn ping(&self) -> bool {
        sqlx::query("SELECT 1").execute(&self.read).await.is_ok()
    }

    /// Inserts a job, or returns an existing one (same idempotency key, or same spec hash with
    /// `dedupe`). The queue limit applies to new jobs only. Returns (job, existing).
    pub async fn insert_job(&self, new: &NewJob, queue_limit: u64) -> ApiResult<(JobRow, bool)> {
        let mut tx = self.write.begin_with(BEGIN).await?;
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
        let queued: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")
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
        let row = job_by_id(&mut *tx, &new.id)
            .await?
            .ok_or_else(|| ApiError::Internal("inserted job vanished".into()))?;
        tx.commit().await?;
        Ok((row, false))
    }

    pub async fn get_job(&self, id: &str) -> ApiResult<JobRow> {
        job_by_id(&self.read, id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("job {id}")))
    }

    pub async fn get_spec(&self, id: &str) -> ApiResult<String> {
        sqlx::query_scalar("SELECT spec FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.read)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("job {id}")))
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
        let q = format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE ($1 IS NULL OR state = $1) AND ($2 IS NULL OR id < $2) \
             AND ($4 IS NULL OR instr(lower(name), lower($4)) > 0) ORDER BY id DESC LIMIT $3"
        );
        Ok(sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
            .bind(state)
            .bind(before)
            .bind(limit)
            .bind(name)
            .fetch_all(&self.read)
            .await?)
    }

    /// Atomically claims the best queued job (highest priority, then oldest) for `owner`.
    pub async fn claim(&self, owner: &str, lease_ms: i64) -> ApiResult<Option<Claimed>> {
        let now = now_ms();
        let q = format!(
            "UPDATE jobs SET state = 'running', lease_owner = $1, worker = $1, lease_expires_at = $2, \
             started_at = COALESCE(started_at, $3), attempts = attempts + 1 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' AND not_before <= $3 \
                         ORDER BY priority DESC, created_at, id LIMIT 1) \
             RETURNING {JOB_COLUMNS}, spec"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(owner)
            .bind(now + lease_ms)
            .bind(now)
            .fetch_optional(&self.write)
            .await?;
        let Some(row) = row else { return Ok(None) };
        use sqlx::{FromRow, Row};
        let job = JobRow::from_row(&row)?;
        let spec_json: String = row.try_get("spec")?;
        Ok(Some(Claimed { job, spec_json }))
    }

    /// Extends the lease; false when it is no longer ours (requeued after expiry).
    pub async fn heartbeat(&self, id: &str, owner: &str, lease_ms: i64) -> ApiResult<bool> {
        let r = sqlx::query("UPDATE jobs SET lease_expires_at = $1 WHERE id = $2 AND lease_owner = $3 AND state = 'running'")
            .bind(now_ms() + lease_ms)
            .bind(id)
            .bind(owner)
            .execute(&self.write)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    pub async fn cancel_requested(&self, id: &str) -> ApiResult<bool> {
        Ok(
            sqlx::query_scalar::<_, bool>("SELECT cancel_requested FROM jobs WHERE id = $1")
                .bind(id)
                .fetch_optional(&self.read)
                .await?
                .unwrap_or(false),
        )
    }

    /// Stores the result and marks the job succeeded, if the lease is still ours.
    /// Takes the result by value: the series is encoded once and dropped, never copied.
    pub async fn finish_success(
        &self,
        id: &str,
        owner: &str,
        mut result: SimResult,
    ) -> ApiResult<bool> {
        let summary = serde_json::to_string(&result.summary)?;
        let series = std::mem::take(&mut result.series);
        let (columns, len, blob) = encode_series(&series);
        drop(series);
        let rest = serde_json::to_string(&result)?;
        drop(result);
        let mut tx = self.write.begin_with(BEGIN).await?;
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
        sqlx::query("INSERT OR REPLACE INTO results (job_id, result, series_columns, series_len, series) VALUES ($1, $2, $3, $4, $5)")
            .bind(id)
            .bind(&rest)
            .bind(&columns)
            .bind(len as i64)
            .bind(&blob)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Marks a database job succeeded (its database is stored under its spec_hash), if the
    /// lease is still ours. `summary` is the job's summary JSON (key, rows).
    pub async fn finish_database(&self, id: &str, owner: &str, summary: &str) -> ApiResult<bool> {
        let r = sqlx::query(
            "UPDATE jobs SET state = 'succeeded', finished_at = $1, summary = $2, error = NULL, lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $3 AND lease_owner = $4 AND state = 'running' AND kind = 'database'",
        )
        .bind(now_ms())
        .bind(summary)
        .bind(id)
        .bind(owner)
        .execute(&self.write)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    /// Ends a job as cancelled, if the lease is still ours.
    pub async fn finish_cancelled(&self, id: &str, owner: &str) -> ApiResult<bool> {
        let r = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', finished_at = $1, lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $2 AND lease_owner = $3 AND state = 'running'",
        )
        .bind(now_ms())
        .bind(id)
        .bind(owner)
        .execute(&self.write)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    /// Ends a job as failed with `error` (also kept in its error list), if the lease is
    /// still ours.
    pub async fn finish_failed(&self, id: &str, owner: &str, error: &str) -> ApiResult<bool> {
        let q = format!(
            "UPDATE jobs SET state = 'failed', finished_at = $1, error = $2, errors = {}, \
             lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $3 AND lease_owner = $4 AND state = 'running'",
            append_error("$2", "$1")
        );
        let r = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(now_ms())
            .bind(error)
            .bind(id)
            .bind(owner)
            .execute(&self.write)
            .await?;
        Ok(r.rows_affected() == 1)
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
        let q = format!(
            "UPDATE jobs SET state = 'queued', not_before = $1, error = $2, errors = {}, \
             lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $3 AND lease_owner = $4 AND state = 'running'",
            append_error("$2", "$5")
        );
        let r = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(not_before)
            .bind(error)
            .bind(id)
            .bind(owner)
            .bind(now_ms())
            .execute(&self.write)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    /// Puts a running job back in the queue at once without spending its attempt (this
    /// server is shutting down; the job did nothing wrong).
    pub async fn requeue_unspent(&self, id: &str, owner: &str) -> ApiResult<bool> {
        let r = sqlx::query(
            "UPDATE jobs SET state = 'queued', not_before = 0, attempts = MAX(attempts - 1, 0), \
             lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $1 AND lease_owner = $2 AND state = 'running'",
        )
        .bind(id)
        .bind(owner)
        .execute(&self.write)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    /// Jobs whose lease expired (their worker died: crash, kill, out of memory) lose that
    /// attempt: they go back to the queue while attempts < max_attempts and fail otherwise,
    /// with "worker lost" in their error list either way.
    pub async fn sweep_expired(&self) -> ApiResult<Swept> {
        let now = now_ms();
        let lost = "'worker lost (its lease expired at ' || strftime('%Y-%m-%dT%H:%M:%fZ', lease_expires_at / 1000.0, 'unixepoch') || ')'";
        let mut tx = self.write.begin_with(BEGIN).await?;
        let q = format!(
            "UPDATE jobs SET state = 'failed', finished_at = $1, \
             error = 'worker lost ' || attempts || ' times (max_attempts ' || max_attempts || '), last on ' || \
                     COALESCE(worker, '?') || ' at ' || strftime('%Y-%m-%dT%H:%M:%fZ', lease_expires_at / 1000.0, 'unixepoch'), \
             errors = {}, lease_owner = NULL, lease_expires_at = NULL \
             WHERE state = 'running' AND lease_expires_at < $1 AND attempts >= max_attempts",
            append_error(lost, "$1")
        );
        let failed = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(now)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        let q = format!(
            "UPDATE jobs SET state = 'queued', error = {lost}, errors = {}, lease_owner = NULL, lease_expires_at = NULL \
             WHERE state = 'running' AND lease_expires_at < $1",
            append_error(lost, "$1")
        );
        let requeued = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(now)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        tx.commit().await?;
        Ok(Swept { requeued, failed })
    }

    /// Cancels a queued job at once; flags a running one (its worker stops at the next check).
    pub async fn cancel(&self, id: &str) -> ApiResult<JobRow> {
        sqlx::query("UPDATE jobs SET state = 'cancelled', finished_at = $1, cancel_requested = 1 WHERE id = $2 AND state = 'queued'")
            .bind(now_ms())
            .bind(id)
            .execute(&self.write)
            .await?;
        sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = $1 AND state = 'running'")
            .bind(id)
            .execute(&self.write)
            .await?;
        job_by_id(&self.write, id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("job {id}")))
    }

    pub async fn counts_by_state(&self) -> ApiResult<Vec<(JobState, i64)>> {
        Ok(sqlx::query_as::<_, (JobState, i64)>(
            "SELECT state, COUNT(*) FROM jobs GROUP BY state ORDER BY state",
        )
        .fetch_all(&self.read)
        .await?)
    }

    /// The stored result of a succeeded job, rebuilt exactly (series decoded from the blob).
    pub async fn get_result(&self, id: &str) -> ApiResult<Option<SimResult>> {
        let row: Option<(String, String, i64, Vec<u8>)> = sqlx::query_as(
            "SELECT result, series_columns, series_len, series FROM results WHERE job_id = $1",
        )
        .bind(id)
        .fetch_optional(&self.read)
        .await?;
        let Some((rest, columns, len, blob)) = row else {
            return Ok(None);
        };
        let mut result: SimResult = serde_json::from_str(&rest)?;
        result.series = decode_series(&columns, len as usize, &blob).map_err(ApiError::Internal)?;
        Ok(Some(result))
    }

    pub async fn get_database(&self, key: &str) -> ApiResult<Option<String>> {
        Ok(
            sqlx::query_scalar("SELECT body FROM databases WHERE key = $1")
                .bind(key)
                .fetch_optional(&self.read)
                .await?,
        )
    }

    /// Stores a database unless one with the key exists (rows are deterministic: equal keys,
    /// equal bodies). Returns true if it was inserted.
    pub async fn put_database(&self, spec_json: &str, db: &Database) -> ApiResult<bool> {
        let body = serde_json::to_string(db)?;
        let source = serde_json::to_value(db.source)?
            .as_str()
            .unwrap_or_default()
            .to_string();
        let r = sqlx::query("INSERT OR IGNORE INTO databases (key, spec, body, source, rows, created_at) VALUES ($1, $2, $3, $4, $5, $6)")
            .bind(&db.key)
            .bind(spec_json)
            .bind(&body)
            .bind(source)
            .bind((db.utorque.len() + db.contrarium.len()) as i64)
            .bind(now_ms())
            .execute(&self.write)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    pub async fn list_databases(&self) -> ApiResult<Vec<DatabaseInfo>> {
        Ok(sqlx::query_as::<_, DatabaseInfo>(
            "SELECT key, source, rows, created_at FROM databases ORDER BY created_at, key",
        )
        .fetch_all(&self.read)
        .await?)
    }
}

/// The job with this id, through any connection or transaction.
async fn job_by_id<'e, E: sqlx::Executor<'e, Database = sqlx::Sqlite>>(
    e: E,
    id: &str,
) -> ApiResult<Option<JobRow>> {
    let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1");
    Ok(sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
        .bind(id)
        .fetch_optional(e)
        .await?)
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
