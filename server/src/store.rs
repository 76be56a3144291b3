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

use capsubot_sim::database::Database;
use capsubot_sim::fit::FitResult;
use capsubot_sim::{ENGINE_REVISION, SimResult};
use serde::Serialize;
use sqlx::Connection;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqlitePool, SqlitePoolOptions,
    SqliteSynchronous,
};

mod series;
pub use series::{SeriesLocation, SeriesReader};

use crate::columns;
use crate::document::{self, ResultRecords};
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
    /// The engine revision: the submitting replica's until the job ends, then the one that
    /// ran it (migration 0010/0008).
    pub engine_revision: i64,
    /// The release that ended the job; None before it ends and for revision-1 rows.
    pub engine_version: Option<String>,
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

/// Bytes of an SQLite database file its connections map into memory for reading [B]: 1 GiB
/// of address space (pages are shared with the OS cache; a larger file reads its tail by
/// copying, as before).
const MMAP_SIZE: u64 = 1 << 30;

const JOB_COLUMNS: &str = "id, kind, name, state, priority, spec_hash, idempotency_key, ground_friction, inner_friction, \
     created_at, started_at, finished_at, worker, attempts, max_attempts, error, errors, summary, cancel_requested, \
     engine_revision, engine_version";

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
    /// Statement run first in an insert transaction: locks every key of `$1` (space-separated),
    /// in one order (so that two batches cannot deadlock); empty when not needed.
    insert_locks: &'static str,
    sqlite: bool,
}

const SQLITE: Dialect = Dialect {
    begin: "BEGIN IMMEDIATE",
    claim_lock: "",
    greatest: "MAX",
    name_contains: "instr(lower(name), lower($4)) > 0",
    insert_locks: "",
    sqlite: true,
};

const POSTGRES: Dialect = Dialect {
    begin: "BEGIN",
    claim_lock: " FOR UPDATE SKIP LOCKED",
    greatest: "GREATEST",
    name_contains: "strpos(lower(name), lower($4)) > 0",
    insert_locks: "SELECT pg_advisory_xact_lock(h) FROM \
                   (SELECT DISTINCT hashtextextended(k, 0) AS h FROM unnest(string_to_array($1, ' ')) AS k ORDER BY h) AS keys",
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
    Sqlite {
        write: std::sync::Arc<tokio::sync::Mutex<SqliteConnection>>,
        read: SqlitePool,
        /// Runs the WAL checkpoints, off the writer's path.
        checkpointer: std::sync::Arc<tokio::sync::Mutex<SqliteConnection>>,
        /// Reads parts of stored series in place.
        blobs: std::sync::Arc<series::BlobReaders>,
    },
    Postgres(PgPool),
}

/// Runs `$body` with `$w` (the writing connection: SQLite's one writer, held for the body;
/// a pooled PostgreSQL connection) and `$r` (the reading pool); the body is compiled once
/// per backend and its outcome told to the store's [`Health`]. SQLite's writer is a plain
/// connection behind a mutex, not a pool of one: a pool checkout and return cost more than
/// the statement itself (measured ~50 us each).
///
/// A statement that writes is read to its end ([`written!`], `execute`, `fetch_all`), never
/// with `fetch_optional` or `fetch_one`: sqlx's SQLite driver stops stepping a statement at
/// the first row those ask for, and an autocommit statement commits on its last step, so a
/// commit that fails (SQLITE_FULL) would go unseen while its row was answered as stored.
macro_rules! on_pools {
    ($self:expr, |$w:ident, $r:ident| $body:expr) => {{
        let out: ApiResult<_> = async {
            match &$self.pools {
                Pools::Sqlite { write, read, .. } => {
                    let mut guard = write.lock().await;
                    #[allow(unused_variables)]
                    let ($w, $r) = (&mut *guard, read);
                    $body
                }
                Pools::Postgres(pool) => {
                    let mut conn = pool.acquire().await?;
                    #[allow(unused_variables)]
                    let ($w, $r) = (&mut *conn, pool);
                    $body
                }
            }
        }
        .await;
        $self.health.wrote(&out);
        out
    }};
}

/// The first row of a writing statement, read to its end so that its commit's error is seen
/// (see [`on_pools!`]): `$query` run on `$e`, a `Result<Option<_>, sqlx::Error>`.
macro_rules! written {
    ($query:expr, $e:expr) => {
        $query
            .fetch_all($e)
            .await
            .map(|rows| rows.into_iter().next())
    };
}

/// Runs `$body` with `$r`, the reading pool of the backend.
macro_rules! on_reader {
    ($self:expr, |$r:ident| $body:expr) => {
        match &$self.pools {
            Pools::Sqlite { read, .. } => {
                let $r = read;
                $body
            }
            Pools::Postgres(pool) => {
                let $r = pool;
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

/// Stores one encoded result (`$stored`: an [`EncodedResult`]) and marks its job succeeded,
/// fenced by the lease, on the connection or transaction `$e`; the job's final row or None.
/// PostgreSQL: one statement (a data-modifying CTE). SQLite has no such CTE: the result is
/// stored first, fenced by the lease, then the job marked succeeded. Outside a transaction a
/// crash between the two leaves a result row of a running job, which nobody serves (only
/// succeeded jobs have results) and whose next attempt overwrites it with the same bytes.
macro_rules! finish_stored_on {
    ($store:expr, $e:expr, $now:expr, $id:expr, $owner:expr, $stored:expr) => {{
        let s: &EncodedResult = $stored;
        let notice = $store.replica_notice.as_deref();
        let finish = end_running_sql(SUCCEEDED, "");
        let q = if !$store.dialect.sqlite {
            let told = if notice.is_some() {
                finished_notice_sql("$10", "$11")
            } else {
                String::new()
            };
            format!(
                "WITH done AS ({finish}), stored AS (INSERT INTO results (job_id, result, document, series_columns, \
                 series_len, series, series_apart) SELECT id, '', $5, $6, $7, $8, $9 FROM done {RESULT_UPSERT}) \
                 SELECT done.* FROM done{told}"
            )
        } else {
            // Two statements in one call (one hop to sqlx's connection thread, not two; each
            // binds its numbered parameters from the one list): the result, fenced by the
            // lease, then the state, whose row the call returns.
            format!(
                "INSERT INTO results (job_id, result, document, series_columns, series_len, series, series_apart) \
                 SELECT $3, '', $5, $6, $7, $8, $9 \
                 WHERE EXISTS (SELECT 1 FROM jobs WHERE id = $3 AND lease_owner = $4 AND state = 'running') {RESULT_UPSERT}; \
                 {finish}"
            )
        };
        let mut query = sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
            .bind($now)
            .bind(&s.summary)
            .bind($id)
            .bind($owner)
            .bind(&s.document)
            .bind(&s.columns)
            .bind(s.len as i64)
            .bind(&s.blob)
            .bind(s.apart);
        if let Some((channel, origin)) = notice {
            query = query.bind(channel).bind(origin);
        }
        written!(query, $e).map_err(ApiError::from)
    }};
}

/// Binds `$1..$10` of an insert of `$new`: id, name, priority, spec, spec_hash,
/// ground_friction, inner_friction, created_at, max_attempts, kind.
macro_rules! bind_new_job {
    ($q:expr, $new:expr) => {
        $q.bind(&$new.id)
            .bind(&$new.name)
            .bind($new.priority)
            .bind(&$new.spec_json)
            .bind(&$new.spec_hash)
            .bind(&$new.ground_friction)
            .bind(&$new.inner_friction)
            .bind($new.created_at)
            .bind($new.max_attempts)
            .bind($new.kind)
    };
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

impl NewJob {
    /// The one way a job to queue is made: a fresh UUIDv7 id, created now, priority 0, no
    /// idempotency key, no dedupe (a submission sets its options over these). `spec_hash` is
    /// its dedupe key (a spec's hash, a database's key); the friction model names are
    /// the ground's and the inner contact's, for listings.
    pub fn new(
        kind: JobKind,
        name: String,
        spec_json: String,
        spec_hash: String,
        friction: [&str; 2],
        max_attempts: i64,
    ) -> NewJob {
        NewJob {
            id: uuid::Uuid::now_v7().to_string(),
            kind,
            name,
            priority: 0,
            spec_json,
            spec_hash,
            idempotency_key: None,
            dedupe: false,
            ground_friction: friction[0].to_string(),
            inner_friction: friction[1].to_string(),
            created_at: now_ms(),
            max_attempts,
        }
    }
}

/// What [`Store::result_document`] found.
#[derive(Debug, Clone)]
pub struct StoredResult {
    pub state: JobState,
    pub kind: JobKind,
    pub spec_hash: String,
    /// The stored result, when asked for: a succeeded simulation's or fit's.
    pub body: Option<StoredBody>,
}

/// A result's stored JSON.
#[derive(Debug, Clone)]
pub enum StoredBody {
    /// The served document itself: a fit's, and a simulation's stored before results were
    /// kept apart (migration 0007 on SQLite, 0006 on PostgreSQL).
    Whole(Vec<u8>),
    /// A simulation's records (JSON) and its series' stored columns (document.rs).
    Apart {
        records: Vec<u8>,
        columns: String,
        len: usize,
        blob: Vec<u8>,
    },
}

impl StoredBody {
    /// The document as served (`application/json`).
    pub fn into_document(self) -> ApiResult<Vec<u8>> {
        match self {
            StoredBody::Whole(d) => Ok(d),
            StoredBody::Apart {
                records,
                columns,
                len,
                blob,
            } => document::splice(&records, &columns, len, &blob).map_err(ApiError::Internal),
        }
    }
}

/// A result in the form it is stored: the summary JSON, the JSON document (a simulation's
/// without its series: `apart`, see document.rs) and the series as binary columns. Encoding
/// is deterministic, so an encoded result can be written again (one by one after a failed
/// group) with the same bytes.
pub struct EncodedResult {
    summary: String,
    document: Vec<u8>,
    columns: String,
    len: usize,
    blob: Vec<u8>,
    apart: bool,
}

impl std::fmt::Debug for EncodedResult {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EncodedResult")
            .field("document_bytes", &self.document.len())
            .field("rows", &self.len)
            .finish_non_exhaustive()
    }
}

impl EncodedResult {
    /// Encodes and drops the result (never copied): its records as JSON and its series as
    /// columns, stored apart.
    pub fn encode(result: SimResult) -> ApiResult<EncodedResult> {
        let summary = serde_json::to_string(&result.summary)?;
        let (records, series) = ResultRecords::split(result);
        let document = serde_json::to_vec(&records)?;
        let (columns, len, blob) = columns::encode(&series);
        Ok(EncodedResult {
            summary,
            document,
            columns,
            len,
            blob,
            apart: true,
        })
    }

    /// A fit's result: its summary, the whole document, and the measured and fitted
    /// trajectory as the series (CSV and plots read it like a simulation's).
    pub fn encode_fit(result: FitResult) -> ApiResult<EncodedResult> {
        let summary = serde_json::to_string(&result.summary())?;
        let document = serde_json::to_vec(&result)?;
        let f = &result.fitted;
        let (columns, len, blob) = columns::encode_named(&[
            ("t", &f.t),
            ("capsule_position_measured", &f.capsule_position_measured),
            ("capsule_position_fitted", &f.capsule_position_fitted),
            ("residual", &f.residual),
        ]);
        Ok(EncodedResult {
            summary,
            document,
            columns,
            len,
            blob,
            apart: false,
        })
    }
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
    /// Whether another job was ready to claim when this one was claimed: a worker claims
    /// again right after its job only then, and otherwise waits for a wake-up (an empty claim
    /// after every job was half the claims of sequential submissions).
    pub more: bool,
    /// Whether the claiming statement told the replicas the job started (PostgreSQL); if
    /// not, the worker does.
    pub told: bool,
}

#[derive(Debug, Clone, Serialize, sqlx::FromRow)]
pub struct DatabaseInfo {
    pub key: String,
    pub source: String,
    pub rows: i64,
    pub created_at: i64,
    /// The engine revision that computed the rows (1 for databases stored before revisions).
    pub engine_revision: i64,
    /// Its release version; None for revision 1 (release 0.1.0).
    pub engine_version: Option<String>,
}

/// Whether the store takes writes, for `/readyz`, the metrics and the write probe: set by a
/// write refused for want of space, cleared by the next write that commits.
#[derive(Debug, Default)]
pub struct Health {
    full: std::sync::atomic::AtomicBool,
}

impl Health {
    fn wrote<T>(&self, out: &ApiResult<T>) {
        use std::sync::atomic::Ordering::Relaxed;
        match out {
            Ok(_) => self.full.store(false, Relaxed),
            Err(ApiError::StorageFull(_)) => {
                if !self.full.swap(true, Relaxed) {
                    tracing::error!("the store is out of space: writes refused, /readyz not ready");
                }
            }
            Err(_) => {}
        }
    }

    /// Whether the last write was refused for want of space.
    pub fn full(&self) -> bool {
        self.full.load(std::sync::atomic::Ordering::Relaxed)
    }
}

#[derive(Debug, Clone)]
pub struct Store {
    pools: Pools,
    health: std::sync::Arc<Health>,
    dialect: &'static Dialect,
    /// On PostgreSQL with replicas: the channel and this replica's origin with which the
    /// statements that start or succeed a job notify the others themselves.
    replica_notice: Option<std::sync::Arc<(String, String)>>,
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
            acquire_timeout: Duration::from_secs(1),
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
                health: Default::default(),
                dialect: &POSTGRES,
                replica_notice: None,
            });
        }
        let opts = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true)
            // Reads map the file instead of copying its pages into each connection's cache:
            // in WAL mode every commit empties the other connections' caches, so a reader
            // used to copy (and page-fault in) the pages of every job it served again.
            .pragma("mmap_size", MMAP_SIZE.to_string());
        if url.contains(":memory:") {
            anyhow::bail!(
                "an in-memory SQLite database is not supported: each connection would see a database of its own; use a file"
            );
        }
        // The writer never checkpoints on commit (a commit that does waits for copying and
        // syncing up to 1000 pages: the p99 of a tiny job); `Store::checkpoint` does, on a
        // connection of its own.
        let mut write =
            SqliteConnection::connect_with(&opts.clone().pragma("wal_autocheckpoint", "0")).await?;
        sqlx::migrate!("../migrations/sqlite")
            .run(&mut write)
            .await?;
        let write = std::sync::Arc::new(tokio::sync::Mutex::new(write));
        let checkpointer = std::sync::Arc::new(tokio::sync::Mutex::new(
            SqliteConnection::connect_with(&opts).await?,
        ));
        let blobs = std::sync::Arc::new(series::BlobReaders::new(opts.get_filename()));
        let read = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(opts.read_only(true))
            .await?;
        Ok(Store {
            health: Default::default(),
            pools: Pools::Sqlite {
                write,
                read,
                checkpointer,
                blobs,
            },
            dialect: &SQLITE,
            replica_notice: None,
        })
    }

    /// On PostgreSQL: the statements that start a job (a claim, a handed-over insert) and a
    /// success's finishing statement also send the replicas' `started` and `finished`
    /// messages (channel `channel`, sender `origin`) in their own transaction: a statement
    /// and a commit fewer for each, and each message goes out exactly when its state
    /// commits. No effect on SQLite (one process, no replicas).
    pub fn notifying_replicas(mut self, channel: &str, origin: &str) -> Store {
        if !self.dialect.sqlite {
            self.replica_notice = Some(std::sync::Arc::new((channel.into(), origin.into())));
        }
        self
    }

    /// Whether the starting and succeeding statements tell the replicas themselves.
    pub fn notifies_replicas(&self) -> bool {
        self.replica_notice.is_some()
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

    /// Copies the SQLite write-ahead log into the database file as far as readers allow,
    /// without blocking the writer (PASSIVE); called periodically. Returns (frames in the log,
    /// frames copied); (0, 0) on PostgreSQL.
    pub async fn checkpoint(&self) -> ApiResult<(i64, i64)> {
        let Pools::Sqlite { checkpointer, .. } = &self.pools else {
            return Ok((0, 0));
        };
        let mut c = checkpointer.lock().await;
        let (_busy, log, copied): (i64, i64, i64) =
            sqlx::query_as("PRAGMA wal_checkpoint(PASSIVE)")
                .fetch_one(&mut *c)
                .await?;
        Ok((log, copied))
    }

    /// Whether the database answers a read.
    pub async fn ping(&self) -> bool {
        on_reader!(self, |r| {
            sqlx::query("SELECT 1").execute(r).await.is_ok()
        })
    }

    /// What the last statements said of the store.
    pub fn health(&self) -> &Health {
        &self.health
    }

    /// Bytes the write probe writes: about a page, so that it needs the space a small job's
    /// insert needs.
    const PROBE_BYTES: usize = 4096;

    /// Rewrites this instance's probe row: Ok once the store can commit a write again (it
    /// clears [`Health::full`]), StorageFull while it cannot.
    pub async fn probe_write(&self, instance: &str) -> ApiResult<()> {
        let pad = vec![0u8; Self::PROBE_BYTES];
        on_pools!(self, |w, r| {
            sqlx::query(
                "INSERT INTO write_probes (instance, at, pad) VALUES ($1, $2, $3) \
                 ON CONFLICT (instance) DO UPDATE SET at = excluded.at, pad = excluded.pad",
            )
            .bind(instance)
            .bind(now_ms())
            .bind(&pad)
            .execute(&mut *w)
            .await?;
            Ok(())
        })
    }

    /// Inserts jobs in one transaction, answering in order: each is a new job, or an existing
    /// one (same idempotency key, or same spec hash of this engine revision with `dedupe`),
    /// with `true`. The queue limit applies to new jobs only. An idempotency conflict fails
    /// its own item only; new jobs beyond the queue limit fail the whole batch and nothing
    /// is stored.
    pub async fn insert_jobs(
        &self,
        news: &[NewJob],
        queue_limit: u64,
    ) -> ApiResult<Vec<ApiResult<(JobRow, bool)>>> {
        if let [new] = news
            && new.idempotency_key.is_none()
            && !new.dedupe
        {
            return Ok(vec![self.insert_one(new, queue_limit).await]);
        }
        on_pools!(self, |w, r| {
            let mut tx = w.begin_with(self.dialect.begin).await?;
            if !self.dialect.insert_locks.is_empty() {
                let mut keys: Vec<&str> = news
                    .iter()
                    .flat_map(|n| {
                        [
                            n.idempotency_key.as_deref(),
                            n.dedupe.then_some(n.spec_hash.as_str()),
                        ]
                    })
                    .flatten()
                    .collect();
                keys.sort_unstable();
                keys.dedup();
                if !keys.is_empty() {
                    // Keys are visible ASCII (idempotency keys) or hex (hashes): a space
                    // separates them.
                    sqlx::query(self.dialect.insert_locks)
                        .bind(keys.join(" "))
                        .execute(&mut *tx)
                        .await?;
                }
            }
            let mut queued: Option<u64> = None;
            let mut inserted = 0u64;
            let mut out = Vec::with_capacity(news.len());
            for new in news {
                if let Some(key) = &new.idempotency_key {
                    let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE idempotency_key = $1");
                    if let Some(row) = sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
                        .bind(key)
                        .fetch_optional(&mut *tx)
                        .await?
                    {
                        out.push(if row.spec_hash != new.spec_hash {
                            Err(ApiError::Conflict(format!(
                                "idempotency key {key:?} was used for job {} with a different spec (hash {})",
                                row.id, row.spec_hash
                            )))
                        } else {
                            Ok((row, true))
                        });
                        continue;
                    }
                }
                if new.dedupe {
                    let q = format!(
                        "SELECT {JOB_COLUMNS} FROM jobs WHERE spec_hash = $1 AND engine_revision = {ENGINE_REVISION} \
                         AND state IN ('queued', 'running', 'succeeded') ORDER BY id DESC LIMIT 1"
                    );
                    if let Some(row) = sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
                        .bind(&new.spec_hash)
                        .fetch_optional(&mut *tx)
                        .await?
                    {
                        out.push(Ok((row, true)));
                        continue;
                    }
                }
                let n = match queued {
                    Some(n) => n,
                    None => {
                        let n: i64 =
                            sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")
                                .fetch_one(&mut *tx)
                                .await?;
                        n as u64
                    }
                };
                if n >= queue_limit {
                    // The count said is the committed jobs': this batch's own inserts roll
                    // back with it.
                    return Err(ApiError::QueueFull {
                        queued: n - inserted,
                        limit: queue_limit,
                    });
                }
                queued = Some(n + 1);
                inserted += 1;
                let q = format!(
                    "INSERT INTO jobs (id, name, state, priority, spec, spec_hash, idempotency_key, ground_friction, \
                     inner_friction, created_at, max_attempts, kind, engine_revision) \
                     VALUES ($1, $2, 'queued', $3, $4, $5, $11, $6, $7, $8, $9, $10, {ENGINE_REVISION}) RETURNING {JOB_COLUMNS}"
                );
                let row = written!(
                    bind_new_job!(sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q)), new)
                        .bind(&new.idempotency_key),
                    &mut *tx
                )?
                .ok_or_else(|| ApiError::Internal("insert returned no row".into()))?;
                out.push(Ok((row, false)));
            }
            tx.commit().await?;
            Ok(out)
        })
    }

    /// A plain new job (no key to look up) in one statement: the queue limit is checked by
    /// the INSERT itself.
    async fn insert_one(&self, new: &NewJob, queue_limit: u64) -> ApiResult<(JobRow, bool)> {
        let row: Option<JobRow> = on_pools!(self, |w, r| {
            let q = format!(
                "INSERT INTO jobs (id, name, state, priority, spec, spec_hash, idempotency_key, ground_friction, \
                 inner_friction, created_at, max_attempts, kind, engine_revision) \
                 SELECT $1, $2, 'queued', $3, $4, $5, NULL, $6, $7, $8, $9, $10, {ENGINE_REVISION} \
                 WHERE (SELECT COUNT(*) FROM jobs WHERE state = 'queued') < $11 RETURNING {JOB_COLUMNS}"
            );
            Ok::<_, ApiError>(written!(
                bind_new_job!(sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q)), new)
                    .bind(i64::try_from(queue_limit).unwrap_or(i64::MAX)),
                &mut *w
            )?)
        })?;
        match row {
            Some(row) => Ok((row, false)),
            None => Err(self.queue_full(queue_limit).await),
        }
    }

    /// The error of an insert the queue limit refused, with the queued count now.
    async fn queue_full(&self, limit: u64) -> ApiError {
        let queued: Result<i64, sqlx::Error> = on_reader!(self, |r| {
            sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")
                .fetch_one(r)
                .await
        });
        match queued {
            Ok(n) => ApiError::QueueFull {
                queued: n as u64,
                limit,
            },
            Err(e) => e.into(),
        }
    }

    /// A plain new job for an idle worker of this replica (see [`crate::handoff`]): inserted
    /// already running under `owner`'s lease, its first attempt begun, when no ready queued
    /// job would be claimed before it (none of at least its priority); else queued, as
    /// [`Store::insert_jobs`] would. One statement either way; the queue limit is checked by
    /// it as for any new job. Returns the row and, when it runs, the job as claimed.
    pub async fn insert_handed(
        &self,
        new: &NewJob,
        queue_limit: u64,
        owner: &str,
        lease_ms: i64,
    ) -> ApiResult<(JobRow, Option<Claimed>)> {
        let notice = self.replica_notice.as_deref();
        let row: Option<JobRow> = on_pools!(self, |w, r| {
            // The lease runs from the insert (as a claim's does), however long the submission
            // waited for the writer.
            let now = now_ms();
            let q = format!(
                "INSERT INTO jobs (id, name, state, priority, spec, spec_hash, idempotency_key, ground_friction, \
                 inner_friction, created_at, max_attempts, kind, lease_owner, worker, lease_expires_at, started_at, attempts, \
                 engine_revision) \
                 SELECT $1, $2, CASE WHEN h.free THEN 'running' ELSE 'queued' END, $3, $4, $5, NULL, $6, $7, $8, $9, $10, \
                 CASE WHEN h.free THEN $12 END, CASE WHEN h.free THEN $12 END, CASE WHEN h.free THEN $13 END, \
                 CASE WHEN h.free THEN $14 END, CASE WHEN h.free THEN 1 ELSE 0 END, {ENGINE_REVISION} \
                 FROM (SELECT NOT EXISTS (SELECT 1 FROM jobs WHERE state = 'queued' AND not_before <= $14 \
                       AND priority >= $3) AS free) AS h \
                 WHERE (SELECT COUNT(*) FROM jobs WHERE state = 'queued') < $11 RETURNING {JOB_COLUMNS}"
            );
            let q = match notice {
                Some(_) => format!(
                    "WITH inserted AS ({q}) SELECT inserted.* FROM inserted{}",
                    started_notice_sql("inserted WHERE state = 'running'", "$15", "$16")
                ),
                None => q,
            };
            let mut query = bind_new_job!(sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q)), new)
                .bind(i64::try_from(queue_limit).unwrap_or(i64::MAX))
                .bind(owner)
                .bind(now + lease_ms)
                .bind(now);
            if let Some((channel, origin)) = notice {
                query = query.bind(channel).bind(origin);
            }
            Ok::<_, ApiError>(written!(query, &mut *w)?)
        })?;
        let Some(row) = row else {
            return Err(self.queue_full(queue_limit).await);
        };
        let claimed = (row.state == JobState::Running).then(|| Claimed {
            job: row.clone(),
            spec_json: new.spec_json.clone(),
            more: false,
            told: notice.is_some(),
        });
        Ok((row, claimed))
    }

    pub async fn get_job(&self, id: &str) -> ApiResult<JobRow> {
        on_reader!(self, |r| {
            job_by_id!(r, id)?.ok_or_else(|| ApiError::NotFound(format!("job {id}")))
        })
    }

    /// The jobs among `ids` that exist (and, with `ended`, have ended), in one statement: the
    /// snapshots of a stream that follows many jobs, and the shared check of every watched
    /// job's end. Order unspecified.
    pub async fn jobs_among(&self, ids: &[&str], ended: bool) -> ApiResult<Vec<JobRow>> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let list = if self.dialect.sqlite {
            "SELECT value FROM json_each($1)"
        } else {
            "SELECT json_array_elements_text($1::json)"
        };
        let also = if ended {
            " AND state IN ('succeeded', 'failed', 'cancelled')"
        } else {
            ""
        };
        let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id IN ({list}){also}");
        let ids = serde_json::to_string(ids)?;
        on_reader!(self, |r| {
            Ok(sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
                .bind(&ids)
                .fetch_all(r)
                .await?)
        })
    }

    pub async fn get_spec(&self, id: &str) -> ApiResult<String> {
        on_reader!(self, |r| {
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
        on_reader!(self, |r| {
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
            let update = format!(
                "UPDATE jobs SET state = 'running', lease_owner = $1, worker = $1, lease_expires_at = $2, \
             started_at = COALESCE(started_at, $3), attempts = attempts + 1 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' AND not_before <= $3 \
                         ORDER BY priority DESC, created_at, id LIMIT 1{}) \
             RETURNING {JOB_COLUMNS}, spec, EXISTS (SELECT 1 FROM jobs AS q WHERE q.state = 'queued' \
                         AND q.not_before <= $3 AND q.id <> jobs.id) AS more",
                self.dialect.claim_lock
            );
            let notice = self.replica_notice.as_deref();
            let q = match notice {
                Some(_) => format!(
                    "WITH claimed AS ({update}) SELECT claimed.* FROM claimed{}",
                    started_notice_sql("claimed", "$4", "$5")
                ),
                None => update,
            };
            let mut query = sqlx::query(sqlx::AssertSqlSafe(q))
                .bind(owner)
                .bind(now + lease_ms)
                .bind(now);
            if let Some((channel, origin)) = notice {
                query = query.bind(channel).bind(origin);
            }
            let row = written!(query, &mut *w)?;
            let Some(row) = row else { return Ok(None) };
            use sqlx::{FromRow, Row};
            let job = JobRow::from_row(&row)?;
            let spec_json: String = row.try_get("spec")?;
            let more: bool = row.try_get("more")?;
            Ok(Some(Claimed {
                job,
                spec_json,
                more,
                told: notice.is_some(),
            }))
        })
    }

    /// Claims up to one job for each of `owners` in one statement: the best queued jobs in
    /// claim order, the first to the first owner, each under its owner's lease as
    /// [`Store::claim`] would; fewer when fewer are ready. `more` (the same on every claim)
    /// tells whether another ready job remains beyond them. One statement serves a replica's
    /// workers that ask at once: on PostgreSQL one commit (and one parse, plan and executor
    /// start) instead of one each, on SQLite one hop to the writer's thread.
    pub async fn claim_group(&self, owners: &[&str], lease_ms: i64) -> ApiResult<Vec<Claimed>> {
        if let [owner] = owners {
            return Ok(self.claim(owner, lease_ms).await?.into_iter().collect());
        }
        on_pools!(self, |w, r| {
            let now = now_ms();
            // The owners travel as one JSON array, numbered from 1 in its order.
            let owned = if self.dialect.sqlite {
                "SELECT value AS o, key + 1 AS n FROM json_each($1)"
            } else {
                "SELECT o, n FROM json_array_elements_text($1::json) WITH ORDINALITY AS t(o, n)"
            };
            let lock = self.dialect.claim_lock;
            // `picked` is materialized: the `more` test must see the jobs chosen before the
            // update, not a second evaluation after it.
            let ctes = format!(
                "WITH owners AS ({owned}), \
                 picked AS MATERIALIZED (SELECT id AS p_id, row_number() OVER (ORDER BY priority DESC, created_at, id) AS n \
                 FROM (SELECT id, priority, created_at FROM jobs WHERE state = 'queued' AND not_before <= $3 \
                       ORDER BY priority DESC, created_at, id LIMIT $4{lock}) AS ready)"
            );
            let update = format!(
                "UPDATE jobs SET state = 'running', lease_owner = owners.o, worker = owners.o, \
                 lease_expires_at = $2, started_at = COALESCE(started_at, $3), attempts = attempts + 1 \
                 FROM picked JOIN owners ON owners.n = picked.n WHERE jobs.id = picked.p_id \
                 RETURNING {JOB_COLUMNS}, spec, EXISTS (SELECT 1 FROM jobs AS q WHERE q.state = 'queued' \
                 AND q.not_before <= $3 AND q.id NOT IN (SELECT p_id FROM picked)) AS more"
            );
            // SQLite has no data-modifying CTE; only PostgreSQL has a notice to join in.
            let notice = self.replica_notice.as_deref();
            let q = match notice {
                Some(_) => format!(
                    "{ctes}, claimed AS ({update}) SELECT claimed.* FROM claimed{}",
                    started_notice_sql("claimed", "$5", "$6")
                ),
                None => format!("{ctes} {update}"),
            };
            let mut query = sqlx::query(sqlx::AssertSqlSafe(q))
                .bind(serde_json::to_string(owners)?)
                .bind(now + lease_ms)
                .bind(now)
                .bind(owners.len() as i64);
            if let Some((channel, origin)) = notice {
                query = query.bind(channel).bind(origin);
            }
            let rows = query.fetch_all(&mut *w).await?;
            use sqlx::{FromRow, Row};
            let mut claims = rows
                .iter()
                .map(|row| {
                    Ok(Claimed {
                        job: JobRow::from_row(row)?,
                        spec_json: row.try_get("spec")?,
                        more: row.try_get("more")?,
                        told: notice.is_some(),
                    })
                })
                .collect::<Result<Vec<_>, sqlx::Error>>()?;
            // RETURNING has no order: put the claims in the owners' order.
            let rank = |c: &Claimed| {
                owners
                    .iter()
                    .position(|o| c.job.worker.as_deref() == Some(*o))
                    .unwrap_or(usize::MAX)
            };
            claims.sort_by_key(rank);
            Ok(claims)
        })
    }

    /// Extends the lease; false when it is no longer ours (requeued after expiry).
    pub async fn heartbeat(&self, id: &str, owner: &str, lease_ms: i64) -> ApiResult<bool> {
        on_pools!(self, |w, r| {
            let r = sqlx::query("UPDATE jobs SET lease_expires_at = $1 WHERE id = $2 AND lease_owner = $3 AND state = 'running'")
            .bind(now_ms() + lease_ms)
            .bind(id)
            .bind(owner)
            .execute(&mut *w)
            .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    pub async fn cancel_requested(&self, id: &str) -> ApiResult<bool> {
        on_reader!(self, |r| {
            Ok(
                sqlx::query_scalar::<_, bool>("SELECT cancel_requested FROM jobs WHERE id = $1")
                    .bind(id)
                    .fetch_optional(r)
                    .await?
                    .unwrap_or(false),
            )
        })
    }

    /// Stores an encoded result and marks the job succeeded, if the lease is still ours;
    /// returns the finished row (None: the lease is gone and nothing was written). One
    /// statement and one commit on PostgreSQL, two autocommit statements on SQLite.
    pub async fn finish_stored(
        &self,
        id: &str,
        owner: &str,
        stored: &EncodedResult,
    ) -> ApiResult<Option<JobRow>> {
        let now = now_ms();
        on_pools!(self, |w, r| {
            finish_stored_on!(self, &mut *w, now, id, owner, stored)
        })
    }

    /// Several successes in one transaction (group commit): each item is fenced by its own
    /// lease exactly as in [`Store::finish_stored`], and the answer is each item's finished
    /// row in order (None: that lease was gone). An error rolls back every item; the caller
    /// may then record them one by one.
    pub async fn finish_stored_group(
        &self,
        items: &[(&str, &str, &EncodedResult)],
    ) -> ApiResult<Vec<Option<JobRow>>> {
        if let [(id, owner, stored)] = items {
            return Ok(vec![self.finish_stored(id, owner, stored).await?]);
        }
        let now = now_ms();
        let out = match &self.pools {
            Pools::Postgres(pool) => self.finish_group_postgres(pool, now, items).await,
            Pools::Sqlite { write, .. } => {
                let mut w = write.lock().await;
                async {
                    let mut tx = sqlx::Connection::begin(&mut *w).await?;
                    let mut rows = Vec::with_capacity(items.len());
                    for (id, owner, stored) in items {
                        rows.push(finish_stored_on!(self, &mut *tx, now, id, owner, stored)?);
                    }
                    tx.commit().await?;
                    Ok(rows)
                }
                .await
            }
        };
        self.health.wrote(&out);
        out
    }

    /// PostgreSQL's group commit is one statement, not one per item: the items travel as
    /// parallel arrays, the fenced UPDATE joins them by id and lease owner, and only the jobs
    /// it finished get a result row (and, with a notice, a `finished` message).
    async fn finish_group_postgres(
        &self,
        pool: &PgPool,
        now: i64,
        items: &[(&str, &str, &EncodedResult)],
    ) -> ApiResult<Vec<Option<JobRow>>> {
        let told = if self.replica_notice.is_some() {
            finished_notice_sql("$10", "$11")
        } else {
            String::new()
        };
        let q = format!(
            "WITH items AS (SELECT * FROM unnest($2::text[], $3::text[], $4::text[], $5::bytea[], $6::text[], \
             $7::bigint[], $8::bytea[], $9::bool[]) AS i(i_id, i_owner, i_summary, i_document, i_columns, i_len, i_series, i_apart)), \
             done AS (UPDATE jobs SET state = 'succeeded', finished_at = $1, summary = items.i_summary, error = NULL, \
             lease_owner = NULL, lease_expires_at = NULL, {ENDED_BY} FROM items \
             WHERE jobs.id = items.i_id AND jobs.lease_owner = items.i_owner AND jobs.state = 'running' \
             RETURNING {JOB_COLUMNS}), \
             stored AS (INSERT INTO results (job_id, result, document, series_columns, series_len, series, series_apart) \
             SELECT i_id, '', i_document, i_columns, i_len, i_series, i_apart FROM items JOIN done ON done.id = items.i_id \
             {RESULT_UPSERT}) \
             SELECT done.* FROM done{told}",
            ENDED_BY = &*ENDED_BY
        );
        let mut query = sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
            .bind(now)
            .bind(items.iter().map(|i| i.0).collect::<Vec<_>>())
            .bind(items.iter().map(|i| i.1).collect::<Vec<_>>())
            .bind(
                items
                    .iter()
                    .map(|i| i.2.summary.as_str())
                    .collect::<Vec<_>>(),
            )
            .bind(
                items
                    .iter()
                    .map(|i| i.2.document.as_slice())
                    .collect::<Vec<_>>(),
            )
            .bind(
                items
                    .iter()
                    .map(|i| i.2.columns.as_str())
                    .collect::<Vec<_>>(),
            )
            .bind(items.iter().map(|i| i.2.len as i64).collect::<Vec<_>>())
            .bind(
                items
                    .iter()
                    .map(|i| i.2.blob.as_slice())
                    .collect::<Vec<_>>(),
            )
            .bind(items.iter().map(|i| i.2.apart).collect::<Vec<_>>());
        if let Some((channel, origin)) = self.replica_notice.as_deref() {
            query = query.bind(channel).bind(origin);
        }
        let mut done = query.fetch_all(pool).await?;
        Ok(items
            .iter()
            .map(|(id, ..)| {
                let at = done.iter().position(|row| row.id == *id)?;
                Some(done.swap_remove(at))
            })
            .collect())
    }

    /// Marks a database job succeeded (its database is stored under its spec_hash), if the
    /// lease is still ours. `summary` is the job's summary JSON (key, rows).
    pub async fn finish_database(
        &self,
        id: &str,
        owner: &str,
        summary: &str,
    ) -> ApiResult<Option<JobRow>> {
        self.end_running(
            SUCCEEDED,
            " AND kind = 'database'",
            id,
            owner,
            Some(summary),
        )
        .await
    }

    /// Ends a job as cancelled, if the lease is still ours.
    pub async fn finish_cancelled(&self, id: &str, owner: &str) -> ApiResult<Option<JobRow>> {
        self.end_running(
            "state = 'cancelled', finished_at = $1, error = COALESCE($2, error)",
            "",
            id,
            owner,
            None,
        )
        .await
    }

    /// Ends a job as failed with `error` (also kept in its error list), if the lease is
    /// still ours.
    pub async fn finish_failed(
        &self,
        id: &str,
        owner: &str,
        error: &str,
    ) -> ApiResult<Option<JobRow>> {
        let set = format!(
            "state = 'failed', finished_at = $1, error = $2, errors = {}",
            self.dialect.append_error("$2", "$1")
        );
        self.end_running(&set, "", id, owner, Some(error)).await
    }

    /// Ends a running job whose lease is `owner`'s in one fenced statement (see
    /// [`end_running_sql`]) and returns its final row; None: the lease is gone and nothing
    /// was written.
    async fn end_running(
        &self,
        set: &str,
        also: &str,
        id: &str,
        owner: &str,
        text: Option<&str>,
    ) -> ApiResult<Option<JobRow>> {
        let q = end_running_sql(set, also);
        on_pools!(self, |w, r| {
            Ok(written!(
                sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(q))
                    .bind(now_ms())
                    .bind(text)
                    .bind(id)
                    .bind(owner),
                &mut *w
            )?)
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
                .execute(&mut *w)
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
                .execute(&mut *w)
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
            .execute(&mut *w)
            .await?;
            sqlx::query(
                "UPDATE jobs SET cancel_requested = TRUE WHERE id = $1 AND state = 'running'",
            )
            .bind(id)
            .execute(&mut *w)
            .await?;
            job_by_id!(&mut *w, id)?.ok_or_else(|| ApiError::NotFound(format!("job {id}")))
        })
    }

    pub async fn counts_by_state(&self) -> ApiResult<Vec<(JobState, i64)>> {
        on_reader!(self, |r| {
            Ok(sqlx::query_as::<_, (JobState, i64)>(
                "SELECT state, COUNT(*) FROM jobs GROUP BY state ORDER BY state",
            )
            .fetch_all(r)
            .await?)
        })
    }

    /// A job's state and, when it succeeded and `document` is asked for, its stored result,
    /// in one read.
    pub async fn result_document(
        &self,
        id: &str,
        document: bool,
    ) -> ApiResult<Option<StoredResult>> {
        on_reader!(self, |r| {
            type Row = (
                JobState,
                JobKind,
                String,
                Option<Vec<u8>>,
                Option<String>,
                Option<String>,
                Option<i64>,
                Option<Vec<u8>>,
                Option<bool>,
            );
            let row: Option<Row> = sqlx::query_as(
                "SELECT j.state, j.kind, j.spec_hash, CASE WHEN $2 THEN r.document END, \
                 CASE WHEN $2 AND r.document IS NULL THEN r.result END, r.series_columns, r.series_len, \
                 CASE WHEN $2 AND (r.document IS NULL OR r.series_apart) THEN r.series END, \
                 CASE WHEN $2 THEN r.series_apart END \
                 FROM jobs j LEFT JOIN results r ON r.job_id = j.id WHERE j.id = $1",
            )
            .bind(id)
            .bind(document)
            .fetch_optional(r)
            .await?;
            let Some((state, kind, spec_hash, document, rest, columns, len, blob, apart)) = row
            else {
                return Ok(None);
            };
            let body = match (document, rest, columns, len, blob, apart) {
                (Some(records), _, Some(columns), Some(len), Some(blob), Some(true)) => {
                    Some(StoredBody::Apart {
                        records,
                        columns,
                        len: len as usize,
                        blob,
                    })
                }
                // Records without their series are not a document: never served as one.
                (Some(_), .., Some(true)) => {
                    return Err(ApiError::Internal(format!(
                        "result of job {id} is stored apart but its series are missing"
                    )));
                }
                (Some(d), ..) => Some(StoredBody::Whole(d)),
                (None, Some(rest), Some(columns), Some(len), Some(blob), _) => Some(
                    StoredBody::Whole(legacy_document(&rest, &columns, len, &blob)?),
                ),
                _ => None,
            };
            Ok(Some(StoredResult {
                state,
                kind,
                spec_hash,
                body,
            }))
        })
    }

    /// The records of a stored result (everything but its series) as JSON: the document of a
    /// result stored apart, a whole document (whose series a reader of the records skips), or
    /// the result of a row written before documents were stored; None without a result row.
    /// Reads only columns stored before the series: on SQLite a column after a large value
    /// (`series_apart`) is reached by walking all of that value's pages.
    pub async fn result_records(&self, id: &str) -> ApiResult<Option<Vec<u8>>> {
        on_reader!(self, |r| {
            let row: Option<(Option<Vec<u8>>, Option<String>)> = sqlx::query_as(
                "SELECT document, CASE WHEN document IS NULL THEN result END FROM results WHERE job_id = $1",
            )
            .bind(id)
            .fetch_optional(r)
            .await?;
            Ok(row.and_then(|(document, rest)| document.or(rest.map(String::into_bytes))))
        })
    }

    /// Bytes of a stored result's records column [B] (see [`Store::result_records`]), read
    /// without the value.
    pub async fn result_records_bytes(&self, id: &str) -> ApiResult<u64> {
        on_reader!(self, |r| {
            let n: Option<i64> = sqlx::query_scalar(
                "SELECT CAST(COALESCE(length(document), length(result)) AS BIGINT) FROM results WHERE job_id = $1",
            )
            .bind(id)
            .fetch_optional(r)
            .await?;
            Ok(n.unwrap_or(0).max(0) as u64)
        })
    }

    /// The stored series of a succeeded job as (column names, samples, column bytes).
    pub async fn series_columns(&self, id: &str) -> ApiResult<Option<(String, usize, Vec<u8>)>> {
        on_reader!(self, |r| {
            let row: Option<(String, i64, Vec<u8>)> = sqlx::query_as(
                "SELECT series_columns, series_len, series FROM results WHERE job_id = $1",
            )
            .bind(id)
            .fetch_optional(r)
            .await?;
            Ok(row.map(|(c, n, b)| (c, n as usize, b)))
        })
    }

    /// The stored result of a succeeded job, rebuilt exactly.
    pub async fn get_result(&self, id: &str) -> ApiResult<Option<SimResult>> {
        match self.result_document(id, true).await? {
            Some(StoredResult { body: Some(b), .. }) => {
                Ok(Some(serde_json::from_slice(&b.into_document()?)?))
            }
            _ => Ok(None),
        }
    }

    pub async fn get_database(&self, key: &str) -> ApiResult<Option<String>> {
        on_reader!(self, |r| {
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
            let r = sqlx::query("INSERT INTO databases (key, spec, body, source, rows, created_at, engine_revision, engine_version) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8) ON CONFLICT (key) DO NOTHING")
            .bind(&db.key)
            .bind(spec_json)
            .bind(&body)
            .bind(source)
            .bind((db.utorque.len() + db.contrarium.len()) as i64)
            .bind(now_ms())
            .bind(i64::from(db.engine.revision))
            .bind(&db.engine.version)
            .execute(&mut *w)
            .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    pub async fn list_databases(&self) -> ApiResult<Vec<DatabaseInfo>> {
        on_reader!(self, |r| {
            Ok(sqlx::query_as::<_, DatabaseInfo>(
                "SELECT key, source, rows, created_at, engine_revision, engine_version FROM databases ORDER BY created_at, key",
            )
            .fetch_all(r)
            .await?)
        })
    }
}

/// A job's result row replaces an earlier attempt's (the same bytes: encoding is
/// deterministic), left by a crash between SQLite's two finishing statements.
const RESULT_UPSERT: &str = "ON CONFLICT (job_id) DO UPDATE SET result = excluded.result, document = excluded.document, \
     series_columns = excluded.series_columns, series_len = excluded.series_len, series = excluded.series, \
     series_apart = excluded.series_apart";

/// The columns that say which engine ended a job: this binary's (its revision and version are
/// constants of the build, not input, so they are written into the statement).
static ENDED_BY: std::sync::LazyLock<String> = std::sync::LazyLock::new(|| {
    format!(
        "engine_revision = {ENGINE_REVISION}, engine_version = '{}'",
        capsubot_sim::ENGINE_VERSION.replace('\'', "''")
    )
});

/// The columns a succeeded job ends with ($1 = now [unix ms], $2 = its summary JSON).
const SUCCEEDED: &str = "state = 'succeeded', finished_at = $1, summary = $2, error = NULL";

/// SQL: a CROSS JOIN that sends the replicas' `finished` message (notify.rs's wire form) for
/// every row of the CTE `done` (the jobs a finishing statement finished), on channel `channel`
/// from sender `origin` (parameters); joined in so that it is evaluated once, and only for
/// jobs finished here.
fn finished_notice_sql(channel: &str, origin: &str) -> String {
    format!(
        " CROSS JOIN (SELECT count(pg_notify({channel}, json_build_object('o', {origin}::text, 'k', 'finished', \
         'job', id)::text)) FROM done) AS told"
    )
}

/// SQL: a CROSS JOIN that sends the replicas' `started` message (notify.rs's wire form of
/// `Outgoing::Event` with `JobEvent::Started`) for every row of `rows` (a CTE with `id`,
/// `worker` and `attempts`, and a WHERE clause if only some rows started), on channel
/// `channel` from sender `origin` (parameters).
fn started_notice_sql(rows: &str, channel: &str, origin: &str) -> String {
    format!(
        " CROSS JOIN (SELECT count(pg_notify({channel}, json_build_object('o', {origin}::text, 'k', 'event', \
         'job', id, 'event', json_build_object('started', json_build_object('worker', worker, 'attempt', attempts)))::text)) \
         FROM {rows}) AS told"
    )
}

/// The statement that ends a running job: `set` assigns columns from `$1` (now [unix ms]) and
/// `$2` (a text), fenced by the job's id (`$3`) and lease owner (`$4`) and narrowed by `also`;
/// it returns the final row.
fn end_running_sql(set: &str, also: &str) -> String {
    format!(
        "UPDATE jobs SET {set}, lease_owner = NULL, lease_expires_at = NULL, {ENDED_BY} \
         WHERE id = $3 AND lease_owner = $4 AND state = 'running'{also} RETURNING {JOB_COLUMNS}",
        ENDED_BY = &*ENDED_BY
    )
}

/// A result row written before documents were stored (migration 0004): the result without its
/// series, and the series as columns; rebuilt into the served document.
fn legacy_document(rest: &str, columns: &str, len: i64, blob: &[u8]) -> ApiResult<Vec<u8>> {
    let mut result: SimResult = serde_json::from_str(rest)?;
    result.series = columns::decode(columns, len as usize, blob).map_err(ApiError::Internal)?;
    Ok(serde_json::to_vec(&result)?)
}

#[cfg(test)]
mod tests {
    /// The rule of [`on_pools!`]: a statement on the writer is read to its end, so that a
    /// commit refused for want of space is seen (sqlx's SQLite driver stops at the first row
    /// `fetch_optional` and `fetch_one` ask for, before the autocommit).
    #[test]
    fn writes_are_read_to_their_end() {
        let source = include_str!("store.rs");
        for call in ["fetch_optional", "fetch_one"] {
            let on_writer = format!(".{call}(&mut *{})", "w");
            assert!(
                !source.contains(&on_writer),
                "a write read with {call}: use written!"
            );
        }
    }
}
