//! The operations behind both APIs (HTTP and gRPC call the same functions), and the shared
//! application state.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use capsubot_sim::JobSpec;
use capsubot_sim::database::{self, BuildObserver, DatabaseSpec};
use capsubot_sim::fit::FitSpec;
use capsubot_sim::footprint;
use capsubot_sim::linearize::{self, LinearizeSpec};
use capsubot_sim::profile::DesignSpec;
use capsubot_sim::simulate::estimate_min_steps;
use futures::StreamExt;
use serde::{Deserialize, Serialize};

pub use crate::document::ResultRecords;
use crate::error::{ApiError, ApiResult};
use crate::job::{JobKind, JobState};
use crate::state::{AppState, LeaseClock, Shared};
use crate::stop::{Stop, StopFlag};
use crate::store::NewJob;
use crate::view::JobView;

/// Options of a submission besides the spec.
#[derive(Debug, Clone, Default)]
pub struct SubmitOptions {
    pub priority: i64,
    pub idempotency_key: Option<String>,
    pub dedupe: bool,
}

impl SubmitOptions {
    /// `new` with these options.
    fn apply(self, new: NewJob) -> NewJob {
        NewJob {
            priority: self.priority,
            idempotency_key: self.idempotency_key,
            dedupe: self.dedupe,
            ..new
        }
    }
}

/// How a result is served.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResultFormat {
    Json,
    Csv,
}

impl ResultFormat {
    /// `json` (also the default: absent or empty) or `csv`.
    pub fn parse(s: Option<&str>) -> ApiResult<ResultFormat> {
        match s.unwrap_or("") {
            "" | "json" => Ok(ResultFormat::Json),
            "csv" => Ok(ResultFormat::Csv),
            other => Err(ApiError::invalid(
                "format",
                format!("must be json or csv, got {other:?}"),
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ResultFormat::Json => "json",
            ResultFormat::Csv => "csv",
        }
    }
}

/// A result as served.
pub enum ResultBody {
    /// `application/json`: the stored document.
    Json(Vec<u8>),
    /// `text/csv`: the series, part by part, each read from the store as it is sent.
    Csv(futures::stream::BoxStream<'static, ApiResult<Vec<u8>>>),
}

impl std::fmt::Debug for ResultBody {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ResultBody::Json(b) => write!(f, "Json({} bytes)", b.len()),
            ResultBody::Csv(_) => f.write_str("Csv(..)"),
        }
    }
}

/// A result as records and stored series columns (little-endian f64, column after column).
#[derive(Debug)]
pub struct ResultParts {
    pub records: ResultRecords,
    pub columns: Vec<String>,
    pub rows: usize,
    pub blob: Vec<u8>,
    /// Its share of the read budget, held until the last part is sent.
    pub held: Option<tokio::sync::OwnedSemaphorePermit>,
}

/// Bounds of a series window request: samples sent, columns asked.
pub const MIN_POINTS: usize = 10;
pub const MAX_POINTS: usize = 20_000;
pub const MAX_COLUMNS: usize = 16;
/// Samples of each column a series window reads at once (128 KiB a column).
const SERIES_PART: usize = 16_384;

/// `GET /v1/jobs/{id}/series`: which columns, over which window [s], at about how many
/// samples.
#[derive(Debug, Clone, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
pub struct SeriesQuery {
    /// Comma-separated column names (`capsule_position,force`); `t` is always sent.
    #[serde(default)]
    pub columns: String,
    /// Window start [s]; default: the start.
    #[serde(default = "neg_inf")]
    pub t0: f64,
    /// Window end [s]; default: the end.
    #[serde(default = "pos_inf")]
    pub t1: f64,
    /// About how many samples to send (10..=20000, default 2000).
    #[serde(default = "default_points")]
    pub points: usize,
}

fn neg_inf() -> f64 {
    f64::NEG_INFINITY
}

fn pos_inf() -> f64 {
    f64::INFINITY
}

fn default_points() -> usize {
    2000
}

/// A window of a stored series: every sample in it, or its envelope (`decimated`).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct SeriesWindow {
    /// Samples of the whole series.
    pub rows: usize,
    /// True when samples inside the window were left out (each bucket's first, last and
    /// per-column extremes sent).
    pub decimated: bool,
    /// `t` [s] and the asked columns (SI units), the same samples each.
    #[schema(value_type = Object)]
    pub columns: std::collections::BTreeMap<String, Vec<f64>>,
}

/// One job of a batch submission: its spec (JSON text) and options.
#[derive(Debug, Clone)]
pub struct BatchItem {
    pub spec: String,
    pub options: SubmitOptions,
}

/// One page of jobs.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct JobPage {
    pub jobs: Vec<JobView>,
    /// Pass as `cursor` for the next page; absent on the last.
    pub next_cursor: Option<String>,
}

impl Shared {
    pub async fn job_view(&self, id: &str) -> ApiResult<JobView> {
        Ok(self.store.get_job(id).await?.into())
    }

    /// Validates and queues a spec. Nothing is stored when it is invalid.
    pub async fn submit(&self, spec_text: &str, opts: SubmitOptions) -> ApiResult<(JobView, bool)> {
        let new = self.prepare(spec_text, opts)?;
        self.enqueue(new).await
    }

    /// [`Shared::submit`], then waits up to `wait` for the job to end: the finished job when
    /// it ends in time, else the job as it is then. The job's channel is subscribed before it
    /// is inserted, so its end cannot slip between the two; the finished view arrives with
    /// the terminal event (no read of the store on this replica's jobs).
    pub async fn submit_and_wait(
        self: &Arc<Self>,
        spec_text: &str,
        opts: SubmitOptions,
        wait: std::time::Duration,
    ) -> ApiResult<(JobView, bool)> {
        let new = self.prepare(spec_text, opts)?;
        self.enqueue_and_wait(new, wait).await
    }

    /// Validates and queues a fit (data inline), then waits as [`Shared::submit_and_wait`].
    pub async fn submit_fit(
        self: &Arc<Self>,
        text: &str,
        opts: SubmitOptions,
        wait: std::time::Duration,
    ) -> ApiResult<(JobView, bool)> {
        let new = self.prepare_fit(text, opts)?;
        self.enqueue_and_wait(new, wait).await
    }

    async fn enqueue_and_wait(
        self: &Arc<Self>,
        new: NewJob,
        wait: std::time::Duration,
    ) -> ApiResult<(JobView, bool)> {
        if wait.is_zero() {
            return self.enqueue(new).await;
        }
        let id = new.id.clone();
        let live = self.hub.subscribe(&id);
        let queued = self.enqueue(new).await;
        match queued {
            Ok((job, false)) if !job.state.is_terminal() => {
                Ok((self.await_live(&id, live, wait).await?, false))
            }
            other => {
                drop(live);
                self.hub.forget_unwatched(&id);
                let (job, existing) = other?;
                if job.state.is_terminal() {
                    return Ok((job, existing));
                }
                Ok((self.await_terminal(&job.id, wait).await?, existing))
            }
        }
    }

    /// Validates a batch and queues its valid jobs in one transaction, answering item by
    /// item in order: a bad item fails alone (its error's field is its full path in the
    /// batch, `jobs[i].spec.<field>`), a full queue fails the whole batch before anything is
    /// stored.
    pub async fn submit_batch(
        &self,
        items: Vec<BatchItem>,
    ) -> ApiResult<Vec<ApiResult<(JobView, bool)>>> {
        if items.len() as u64 > self.config.max_batch_jobs {
            return Err(ApiError::invalid(
                "jobs",
                format!(
                    "at most {} jobs per batch (this server's max-batch-jobs), got {}",
                    self.config.max_batch_jobs,
                    items.len()
                ),
            ));
        }
        let mut slots: Vec<Option<ApiResult<(JobView, bool)>>> = Vec::with_capacity(items.len());
        let mut news = Vec::with_capacity(items.len());
        for (i, item) in items.into_iter().enumerate() {
            match self.prepare(&item.spec, item.options) {
                Ok(new) => {
                    news.push(new);
                    slots.push(None);
                }
                Err(ApiError::InvalidArgument { field, reason }) => {
                    let field = match field.as_str() {
                        "(document)" => format!("jobs[{i}].spec"),
                        "priority" | "idempotency_key" => format!("jobs[{i}].{field}"),
                        _ => format!("jobs[{i}].spec.{field}"),
                    };
                    slots.push(Some(Err(ApiError::InvalidArgument { field, reason })));
                }
                Err(e @ ApiError::Unavailable) => return Err(e),
                Err(e) => slots.push(Some(Err(e))),
            }
        }
        let mut stored = if news.is_empty() {
            Vec::new()
        } else {
            self.insert(&news).await?
        }
        .into_iter();
        Ok(slots
            .into_iter()
            .map(|slot| {
                slot.unwrap_or_else(|| {
                    stored
                        .next()
                        .unwrap_or_else(|| Err(ApiError::Internal("batch answer missing".into())))
                })
            })
            .collect())
    }

    /// Checks a spec and its options against this server's limits and builds the row to
    /// insert: the spec is parsed, normalized and hashed here, once.
    fn prepare(&self, spec_text: &str, opts: SubmitOptions) -> ApiResult<NewJob> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ApiError::Unavailable);
        }
        let spec = JobSpec::from_json(spec_text)?.normalize()?;
        if let Err(e) = self.admit(&spec) {
            self.metrics.rejected_limits.inc();
            return Err(e);
        }
        check_options(&opts)?;
        // The hash of a spec is that of its JSON text: the text stored is hashed, not
        // serialized again.
        let spec_json = serde_json::to_string(&spec)?;
        let hash = capsubot_sim::spec::hash_text(spec_json.as_bytes());
        let friction = [
            spec.friction.ground.model_name(),
            spec.friction.inner.model_name(),
        ];
        let new = NewJob::new(
            JobKind::Simulation,
            spec.name.clone(),
            spec_json,
            hash,
            friction,
            self.config.max_attempts,
        );
        Ok(opts.apply(new))
    }

    /// [`Shared::prepare`] for a fit: the fit is normalized (so that nothing runs on a bad
    /// one), its experiment admitted as a job, and all its simulations together as steps.
    fn prepare_fit(&self, text: &str, opts: SubmitOptions) -> ApiResult<NewJob> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ApiError::Unavailable);
        }
        let spec = FitSpec::from_json(text)?.normalize()?;
        if let Err(e) = self.admit_fit(&spec) {
            self.metrics.rejected_limits.inc();
            return Err(e);
        }
        check_options(&opts)?;
        let n = spec.parameters.len();
        let name = if spec.job.name.is_empty() {
            format!("fit of {n} parameters")
        } else {
            format!("fit: {}", spec.job.name)
        };
        let spec_json = serde_json::to_string(&spec)?;
        let hash = capsubot_sim::spec::hash_text(spec_json.as_bytes());
        let friction = [
            spec.job.friction.ground.model_name(),
            spec.job.friction.inner.model_name(),
        ];
        let new = NewJob::new(
            JobKind::Fit,
            name,
            spec_json,
            hash,
            friction,
            self.config.max_attempts,
        );
        Ok(opts.apply(new))
    }

    /// A fit runs its experiment up to [`FitSpec::max_evaluations`] times: each run is
    /// admitted as a job (errors name `job.<field>`), and all of them together must fit in
    /// max-steps; the stored result (four columns at the data's times, in binary and JSON)
    /// in max-result-bytes.
    fn admit_fit(&self, spec: &FitSpec) -> ApiResult<()> {
        self.admit(&spec.job).map_err(|e| match e {
            ApiError::InvalidArgument { field, reason } => ApiError::InvalidArgument {
                field: format!("job.{field}"),
                reason,
            },
            other => other,
        })?;
        let c = &self.config;
        let runs = spec.max_evaluations();
        let steps = estimate_min_steps(&spec.job).saturating_mul(runs);
        if steps > c.max_steps {
            return Err(ApiError::invalid(
                "max_iterations",
                format!(
                    "the fit may run its job {runs} times ({} iterations x {} parameters), at least {steps} integration steps, \
                     more than this server's max-steps {}; use fewer iterations, fewer parameters or a shorter job",
                    spec.max_iterations,
                    spec.parameters.len(),
                    c.max_steps
                ),
            ));
        }
        let points = match &spec.data {
            capsubot_sim::fit::FitData::Inline(d) => d.t.len() as u64,
            capsubot_sim::fit::FitData::File(_) => 0,
        };
        // Four columns: 8 bytes each in the series, at most 25 as JSON text.
        let bytes = points.saturating_mul(4 * (8 + 25));
        if bytes > c.max_result_bytes {
            return Err(ApiError::invalid(
                "data.t",
                format!(
                    "the result would be about {bytes} bytes ({points} points x 4 columns), more than this server's max-result-bytes {}",
                    c.max_result_bytes
                ),
            ));
        }
        Ok(())
    }

    /// Inserts a validated job (or finds the existing one) and wakes a worker; a plain job
    /// (no key to look up) goes straight to an idle worker of this server when one is parked.
    async fn enqueue(&self, new: NewJob) -> ApiResult<(JobView, bool)> {
        if new.idempotency_key.is_none()
            && !new.dedupe
            && let Some(taken) = self.idle.take()
        {
            return self.hand_over(new, taken).await;
        }
        self.insert(std::slice::from_ref(&new))
            .await?
            .pop()
            .ok_or_else(|| ApiError::Internal("insert returned nothing".into()))?
    }

    /// Inserts a job for the worker `taken`: running under its lease when that keeps the
    /// queue's order, else queued (the worker, its channel closed, claims then).
    async fn hand_over(
        &self,
        new: NewJob,
        taken: crate::handoff::Taken,
    ) -> ApiResult<(JobView, bool)> {
        let store = self.store.clone();
        let (limit, lease_ms) = (
            self.config.queue_limit,
            self.config.lease().as_millis() as i64,
        );
        // On a task of its own: the request's future may be dropped (the client went away),
        // but a job inserted as running must reach its worker (the invariant in handoff.rs).
        let inserted = tokio::spawn(async move {
            let inserted = store.insert_handed(&new, limit, &taken.owner, lease_ms).await;
            match inserted {
                Ok((row, Some(claimed))) => {
                    if !taken.hand(claimed) {
                        tracing::warn!(job = %row.id, "the worker handed a job is gone; the job runs again when its lease expires");
                    }
                    Ok((row, true))
                }
                Ok((row, None)) => Ok((row, false)),
                Err(e) => Err(e),
            }
        })
        .await
        .map_err(|e| ApiError::Internal(format!("handing a job over: {e}")))?;
        let (row, handed) = match inserted {
            Err(e @ ApiError::QueueFull { .. }) => {
                self.metrics.rejected_queue_full.inc();
                return Err(e);
            }
            other => other?,
        };
        self.metrics.submitted.inc();
        tracing::debug!(job = %row.id, handed, "submitted");
        if handed {
            self.metrics.handed_over.inc();
        } else {
            // The taken worker claims when its channel closes: no wake-up here.
            self.hub
                .tell_replicas(crate::hub::Outgoing::Queued { n: 1 });
        }
        Ok((JobView::from(row), false))
    }

    /// Inserts validated jobs in one transaction, counts them and wakes the workers.
    async fn insert(&self, news: &[NewJob]) -> ApiResult<Vec<ApiResult<(JobView, bool)>>> {
        let rows = match self.store.insert_jobs(news, self.config.queue_limit).await {
            Err(e @ ApiError::QueueFull { .. }) => {
                self.metrics.rejected_queue_full.inc();
                return Err(e);
            }
            other => other?,
        };
        let mut queued = 0;
        let out = rows
            .into_iter()
            .map(|r| {
                let (row, existing) = r?;
                if existing {
                    self.metrics.deduplicated.inc();
                } else {
                    queued += 1;
                }
                tracing::debug!(job = %row.id, existing, "submitted");
                Ok((JobView::from(row), existing))
            })
            .collect();
        if queued > 0 {
            self.metrics.submitted.inc_by(queued);
            if queued > 1 {
                self.wake.notify_waiters();
            }
            self.wake.notify_one();
            self.hub
                .tell_replicas(crate::hub::Outgoing::Queued { n: queued });
        }
        Ok(out)
    }

    pub async fn list(
        &self,
        state: Option<&str>,
        limit: Option<i64>,
        cursor: Option<&str>,
    ) -> ApiResult<JobPage> {
        self.list_named(state, None, limit, cursor).await
    }

    /// `list` with a name filter (case-insensitive substring).
    pub async fn list_named(
        &self,
        state: Option<&str>,
        name: Option<&str>,
        limit: Option<i64>,
        cursor: Option<&str>,
    ) -> ApiResult<JobPage> {
        let state = state
            .map(JobState::parse)
            .transpose()
            .map_err(|reason| ApiError::invalid("state", reason))?;
        let limit = limit.unwrap_or(50);
        if !(1..=500).contains(&limit) {
            return Err(ApiError::invalid(
                "limit",
                format!("must be within 1..=500, got {limit}"),
            ));
        }
        let name = name.filter(|n| !n.is_empty());
        let rows = self.store.list_jobs(state, name, limit + 1, cursor).await?;
        let more = rows.len() as i64 > limit;
        let jobs: Vec<JobView> = rows
            .into_iter()
            .take(limit as usize)
            .map(JobView::from)
            .collect();
        let next_cursor = if more {
            jobs.last().map(|j| j.id.clone())
        } else {
            None
        };
        Ok(JobPage { jobs, next_cursor })
    }

    pub async fn cancel(&self, id: &str) -> ApiResult<JobView> {
        let row = self.store.cancel(id).await?;
        if row.state == JobState::Running {
            let here = self.running.lock().expect("running lock").get(id).cloned();
            match here {
                Some(flag) => flag.raise(Stop::Cancel),
                // Another replica runs it: tell it now rather than at its next heartbeat.
                None => self.hub.tell_replicas(crate::hub::Outgoing::Cancel {
                    job: id.to_string(),
                }),
            }
        }
        if row.state == JobState::Cancelled {
            // A queued job ended here: tell its watchers.
            let view: JobView = row.clone().into();
            self.hub
                .publish(id, crate::hub::JobEvent::finished_from(&view));
            self.hub.close(id);
        }
        Ok(row.into())
    }

    /// A job's stored result as served: 404 for an unknown job, 409 while it has not
    /// succeeded. The JSON document is the stored bytes (no parsing); CSV is written from
    /// the stored columns in chunks. A database job's result is its database (JSON only).
    /// Checks that job `id` has a result in `format` (the answer to a conditional request
    /// that matched), without reading it.
    pub async fn result_ready(&self, id: &str, format: ResultFormat) -> ApiResult<()> {
        self.stored_result(id, format, false).await.map(|_| ())
    }

    /// The job's stored result row, checked: it exists, it succeeded, and it has `format`.
    async fn stored_result(
        &self,
        id: &str,
        format: ResultFormat,
        document: bool,
    ) -> ApiResult<crate::store::StoredResult> {
        let stored = self
            .store
            .result_document(id, document)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("job {id}")))?;
        if stored.state != JobState::Succeeded {
            return Err(ApiError::Conflict(format!(
                "job {id} is {}; only succeeded jobs have a result",
                stored.state
            )));
        }
        if stored.kind == JobKind::Database && format != ResultFormat::Json {
            return Err(ApiError::invalid(
                "format",
                "a database job's result is JSON only, got \"csv\"",
            ));
        }
        Ok(stored)
    }

    /// The result as served. A whole JSON document is read within its share of the read
    /// budget (the stored series, and the document written from it); a CSV download holds
    /// one part of the series at a time (read as it is sent) and its share until it ends.
    pub async fn result_body(&self, id: &str, format: ResultFormat) -> ApiResult<ResultBody> {
        let missing = || ApiError::Internal(format!("result of succeeded job {id} is missing"));
        if format == ResultFormat::Csv {
            self.stored_result(id, format, false).await?;
            let at = self.store.series_location(id).await?.ok_or_else(missing)?;
            let width = at.names.len() as u64;
            let held = self
                .reads
                .reserve(
                    width * crate::columns::CSV_ROWS_PER_PART as u64 * 48,
                    "a CSV download",
                )
                .await?;
            let header = crate::columns::csv_header(&at.names.join(","));
            let all: Vec<usize> = (0..at.names.len()).collect();
            let reader = std::sync::Arc::new(self.store.series_reader(&at));
            let rows = at.rows;
            let parts = futures::stream::try_unfold(0, move |from| {
                let (reader, all) = (reader.clone(), all.clone());
                async move {
                    if from >= rows {
                        return Ok(None);
                    }
                    let to = (from + crate::columns::CSV_ROWS_PER_PART).min(rows);
                    let part = reader.part(&all, from, to).await?;
                    Ok(Some((crate::columns::csv_rows(&part), to)))
                }
            });
            let chunks = futures::stream::once(async { Ok(header) })
                .chain(parts)
                .map(move |chunk| {
                    let _ = &held;
                    chunk
                });
            return Ok(ResultBody::Csv(Box::pin(chunks)));
        }
        let held = match self.store.series_location(id).await? {
            // The series, the document written from it (about 2.5 bytes of text a byte).
            Some(at) => Some(self.reads.reserve(at.bytes() * 4, "a whole result").await?),
            None => None,
        };
        let stored = self.stored_result(id, format, true).await?;
        if stored.kind == JobKind::Database {
            let body = self
                .store
                .get_database(&stored.spec_hash)
                .await?
                .ok_or_else(|| ApiError::Internal(format!("database of job {id} is missing")))?;
            return Ok(ResultBody::Json(body.into_bytes()));
        }
        let document = stored.body.ok_or_else(missing)?.into_document()?;
        drop(held);
        Ok(ResultBody::Json(document))
    }

    /// A simulation job's result in the parts the typed gRPC stream sends: the records (the
    /// stored document read without its series) and the series' stored columns.
    pub async fn result_parts(&self, id: &str) -> ApiResult<ResultParts> {
        let held = match self.store.series_location(id).await? {
            // The series, and one message's share of it at a time.
            Some(at) => Some(
                self.reads
                    .reserve(at.bytes() * 2, "a result stream")
                    .await?,
            ),
            None => None,
        };
        let stored = self.stored_result(id, ResultFormat::Json, true).await?;
        match stored.kind {
            JobKind::Simulation => {}
            JobKind::Database => {
                return Err(ApiError::Conflict(format!(
                    "job {id} is a database build: its result is the database JSON (GetResult)"
                )));
            }
            JobKind::Fit => {
                return Err(ApiError::Conflict(format!(
                    "job {id} is a fit: its result is the fit JSON or its fitted trajectory as CSV (GetResult)"
                )));
            }
        }
        let missing = || ApiError::Internal(format!("result of succeeded job {id} is missing"));
        let (records, (columns, rows, blob)) = match stored.body.ok_or_else(missing)? {
            crate::store::StoredBody::Apart {
                records,
                columns,
                len,
                blob,
            } => (serde_json::from_slice(&records)?, (columns, len, blob)),
            crate::store::StoredBody::Whole(document) => (
                serde_json::from_slice::<ResultRecords>(&document)?,
                self.store.series_columns(id).await?.ok_or_else(missing)?,
            ),
        };
        let columns: Vec<String> = columns
            .split(',')
            .filter(|c| !c.is_empty())
            .map(String::from)
            .collect();
        if blob.len() != columns.len() * rows * 8 {
            return Err(ApiError::Internal(format!(
                "series of job {id}: {} bytes for {} columns of {rows}",
                blob.len(),
                columns.len()
            )));
        }
        Ok(ResultParts {
            records,
            columns,
            rows,
            blob,
            held,
        })
    }

    /// The stored series of a succeeded simulation (or a fit's measured and fitted
    /// trajectory), for a plot of `[t0, t1]` [s]: `columns`
    /// (besides `t`, always sent) at about `points` samples (see [`crate::columns::window`]).
    pub async fn series_window(&self, id: &str, q: &SeriesQuery) -> ApiResult<SeriesWindow> {
        if !(MIN_POINTS..=MAX_POINTS).contains(&q.points) {
            return Err(ApiError::invalid(
                "points",
                format!(
                    "must be within {MIN_POINTS}..={MAX_POINTS}, got {}",
                    q.points
                ),
            ));
        }
        if q.t0.is_nan() || q.t1.is_nan() || q.t0 > q.t1 {
            return Err(ApiError::invalid(
                "t1",
                format!("the window must have t0 <= t1, got {} .. {}", q.t0, q.t1),
            ));
        }
        let stored = self.stored_result(id, ResultFormat::Json, false).await?;
        if stored.kind == JobKind::Database {
            return Err(ApiError::Conflict(format!(
                "job {id} is a database build: it has no series"
            )));
        }
        let missing = || ApiError::Internal(format!("series of succeeded job {id} is missing"));
        let at = self.store.series_location(id).await?.ok_or_else(missing)?;
        let mut wanted: Vec<&str> = vec!["t"];
        for c in q
            .columns
            .split(',')
            .map(str::trim)
            .filter(|c| !c.is_empty())
        {
            if !wanted.contains(&c) {
                wanted.push(c);
            }
        }
        if wanted.len() > MAX_COLUMNS + 1 {
            return Err(ApiError::invalid(
                "columns",
                format!("at most {MAX_COLUMNS} columns, got {}", wanted.len() - 1),
            ));
        }
        let columns: Vec<usize> = wanted
            .iter()
            .map(|name| {
                at.column(name).ok_or_else(|| {
                    ApiError::invalid(
                        "columns",
                        format!(
                            "this result has no column {name:?}; it has {}",
                            at.names.join(", ")
                        ),
                    )
                })
            })
            .collect::<ApiResult<_>>()?;
        let (keep, values) = self
            .series_envelope(&at, &columns, q.t0, q.t1, q.points)
            .await?;
        let decimated = keep.windows(2).any(|w| w[1] != w[0] + 1);
        Ok(SeriesWindow {
            rows: at.rows,
            decimated,
            columns: wanted
                .iter()
                .zip(values)
                .map(|(n, v)| (n.to_string(), v))
                .collect(),
        })
    }

    /// A succeeded simulation's result for a page: its records whole, its series cut to the
    /// envelope of about [`MAX_POINTS`] samples (every sample of a shorter run), so that a
    /// page of a long run never holds its whole series. None when it has no result.
    pub async fn result_preview(&self, id: &str) -> ApiResult<Option<capsubot_sim::SimResult>> {
        let Some(at) = self.store.series_location(id).await? else {
            return Ok(None);
        };
        // A whole document (stored before results were kept apart) carries its series as
        // JSON too: its share is its size, twice (bytes, then parsed records).
        let records_bytes = self.store.result_records_bytes(id).await?;
        let _held = self
            .reads
            .reserve(records_bytes * 2, "a result's records")
            .await?;
        let Some(records) = self.store.result_records(id).await? else {
            return Ok(None);
        };
        let records: crate::document::ResultRecords = serde_json::from_slice(&records)?;
        let all: Vec<usize> = (0..at.names.len()).collect();
        let t = at
            .column("t")
            .ok_or_else(|| ApiError::Internal(format!("series of job {id} has no t")))?;
        let mut columns = vec![t];
        columns.extend(all.into_iter().filter(|&c| c != t));
        let (_, values) = self
            .series_envelope(&at, &columns, f64::NEG_INFINITY, f64::INFINITY, MAX_POINTS)
            .await?;
        let series = capsubot_sim::result::Series::from_columns(
            columns
                .iter()
                .map(|&c| at.names[c].clone())
                .zip(values)
                .collect(),
        )
        .map_err(ApiError::Internal)?;
        Ok(Some(records.join(series)))
    }

    /// The samples of `[t0, t1]` [s] a plot of `columns` (indices into the series, `t` first)
    /// needs at about `points` samples ([`crate::columns::Envelope`]): the kept indices and
    /// each column's values there. Reads the series part by part, holding one part at a time,
    /// within its share of the read budget.
    async fn series_envelope(
        &self,
        at: &crate::store::SeriesLocation,
        columns: &[usize],
        t0: f64,
        t1: f64,
        points: usize,
    ) -> ApiResult<(Vec<usize>, Vec<Vec<f64>>)> {
        let width = columns.len() as u64;
        // A part as bytes and as values, and the kept rows twice (rows, then columns).
        let bytes = width * (SERIES_PART as u64 * 16 + points as u64 * 16);
        let _held = self.reads.reserve(bytes, "a series window").await?;
        let t = columns[0];
        let reader = self.store.series_reader(at);
        let lo = series_partition(&reader, at.rows, t, |x| x < t0)
            .await?
            .saturating_sub(1);
        let hi = (series_partition(&reader, at.rows, t, |x| x <= t1).await? + 1).min(at.rows);
        let mut envelope = crate::columns::Envelope::new(lo, hi, columns.len() - 1, points);
        let mut from = lo;
        while from < hi {
            let to = (from + SERIES_PART).min(hi);
            let part = reader.part(columns, from, to).await?;
            envelope.feed(from, &part);
            from = to;
        }
        Ok(envelope.finish())
    }

    pub async fn design(&self, text: &str) -> ApiResult<String> {
        let spec = DesignSpec::from_json(text)?.normalize()?;
        Ok(serde_json::to_string(&spec.run())?)
    }

    pub async fn linearize(&self, text: &str) -> ApiResult<String> {
        let spec = LinearizeSpec::from_json(text)?.normalize()?;
        Ok(serde_json::to_string(&linearize::linearize(&spec))?)
    }

    /// Returns the stored database for a spec, building and storing it first if needed.
    /// A stored database is answered at once; otherwise a database job is queued (or the
    /// identical one already queued or running is joined) and awaited for at most `wait`.
    pub async fn database(
        self: &Arc<Self>,
        text: &str,
        wait: std::time::Duration,
    ) -> ApiResult<DatabaseAnswer> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ApiError::Unavailable);
        }
        let spec = DatabaseSpec::from_json(text)?.normalize()?;
        self.admit_database(&spec.utorque_grid, &spec.contrarium_grid, "")?;
        let key = spec.key();
        if let Some(body) = self.store.get_database(&key).await? {
            self.metrics.databases_reused.inc();
            return Ok(DatabaseAnswer::Ready(body));
        }
        let rows = footprint::database_rows(&spec.utorque_grid, &spec.contrarium_grid);
        let source = match spec.source {
            capsubot_sim::spec::DatabaseSource::Analytic => "analytic",
            capsubot_sim::spec::DatabaseSource::Simulated => "simulated",
        };
        // Deduped by its key: a build already queued or running is joined.
        let new = NewJob {
            dedupe: true,
            ..NewJob::new(
                JobKind::Database,
                format!("{source} database, {rows} rows"),
                serde_json::to_string(&spec)?,
                key.clone(),
                [
                    spec.friction.ground.model_name(),
                    spec.friction.inner.model_name(),
                ],
                self.config.max_attempts,
            )
        };
        let (job, _) = self.enqueue(new).await?;
        let job = self.await_terminal(&job.id, wait).await?;
        match job.state {
            JobState::Succeeded => self
                .store
                .get_database(&key)
                .await?
                .map(DatabaseAnswer::Ready)
                .ok_or_else(|| {
                    ApiError::Internal(format!("database {key} of job {} is missing", job.id))
                }),
            JobState::Failed => Err(ApiError::Conflict(format!(
                "database job {} failed: {}",
                job.id,
                job.error.as_deref().unwrap_or("unknown error")
            ))),
            JobState::Cancelled => Err(ApiError::Conflict(format!(
                "database job {} was cancelled",
                job.id
            ))),
            JobState::Queued | JobState::Running => Ok(DatabaseAnswer::Pending(Box::new(job))),
        }
    }

    /// The job once it is terminal, or as it is when `wait` runs out.
    pub async fn await_terminal(
        self: &Arc<Self>,
        id: &str,
        wait: std::time::Duration,
    ) -> ApiResult<JobView> {
        let live = self.hub.subscribe(id);
        let job = self.job_view(id).await;
        match job {
            Ok(job) if !job.state.is_terminal() => self.await_live(id, live, wait).await,
            other => {
                drop(live);
                self.hub.forget_unwatched(id);
                other
            }
        }
    }

    /// Waits on a job's channel (subscribed while the job had not ended) for its terminal
    /// event, at most `wait`; then the job as it is.
    async fn await_live(
        self: &Arc<Self>,
        id: &str,
        mut live: tokio::sync::broadcast::Receiver<crate::hub::JobEvent>,
        wait: std::time::Duration,
    ) -> ApiResult<JobView> {
        let end = tokio::time::timeout(wait, async {
            while let Some(ev) = crate::follow::next_event(self, id, &mut live).await {
                if let crate::hub::JobEvent::Finished { job, .. } = ev {
                    return job;
                }
            }
            None
        })
        .await;
        drop(live);
        self.hub.forget_unwatched(id);
        match end {
            Ok(Some(job)) => Ok(*job),
            _ => self.job_view(id).await,
        }
    }

    /// Refuses, before any work, a job whose steps, result or database would exceed this
    /// server's limits; the error names the field to change, the estimate and the limit.
    pub fn admit(&self, spec: &JobSpec) -> ApiResult<()> {
        let c = &self.config;
        let min_steps = estimate_min_steps(spec);
        let own = spec.integrator.max_steps;
        if min_steps > own.min(c.max_steps) {
            let (field, limit) = if own < c.max_steps {
                (
                    "integrator.max_steps",
                    format!("the spec's own integrator.max_steps {own}"),
                )
            } else {
                (
                    "integrator",
                    format!("this server's max-steps {}", c.max_steps),
                )
            };
            return Err(ApiError::invalid(
                field,
                format!(
                    "the job needs at least {min_steps} integration steps, more than {limit}; \
                     use a larger output_dt / max_step / dt or a shorter job"
                ),
            ));
        }
        let fp = footprint::estimate(spec);
        if fp.bytes() > c.max_result_bytes {
            let series = fp.samples.saturating_mul(fp.columns) * footprint::BYTES_PER_VALUE;
            let field = if series >= fp.bytes() / 2 {
                "integrator.output_dt"
            } else if spec.path.is_some() {
                "path.waypoints"
            } else if spec.input.is_some() {
                "input"
            } else {
                "motion"
            };
            return Err(ApiError::invalid(
                field,
                format!(
                    "the result would be about {} bytes ({} samples x {} columns, {} cycle/segment records), \
                     more than this server's max-result-bytes {}; use a larger output_dt or a shorter job",
                    fp.bytes(),
                    fp.samples,
                    fp.columns,
                    fp.records,
                    c.max_result_bytes
                ),
            ));
        }
        if spec.path.is_some() {
            self.admit_database(
                &spec.planner.utorque_grid,
                &spec.planner.contrarium_grid,
                "planner.",
            )?;
        }
        Ok(())
    }

    fn admit_database(
        &self,
        utorque: &capsubot_sim::spec::GridSpec,
        contrarium: &capsubot_sim::spec::GridSpec,
        prefix: &str,
    ) -> ApiResult<()> {
        let rows = footprint::database_rows(utorque, contrarium);
        let limit = self.config.max_database_rows;
        if rows > limit {
            let field = if footprint::grid_rows(utorque) >= footprint::grid_rows(contrarium) {
                "utorque_grid"
            } else {
                "contrarium_grid"
            };
            return Err(ApiError::invalid(
                format!("{prefix}{field}"),
                format!(
                    "the profile database would have {rows} rows (small x big values of both grids), \
                     more than this server's max-database-rows {limit}; use coarser grid steps"
                ),
            ));
        }
        Ok(())
    }

    /// (database JSON, built now) for a normalized database spec. The build stops when `flag`
    /// is raised, and fails when its rows take more than max-steps integration steps.
    pub async fn database_for(
        self: &Arc<Self>,
        spec: &DatabaseSpec,
        flag: Arc<StopFlag>,
        progress_of: Option<(&str, Arc<LeaseClock>)>,
    ) -> ApiResult<(String, bool)> {
        let key = spec.key();
        if let Some(body) = self.store.get_database(&key).await? {
            self.metrics.databases_reused.inc();
            return Ok((body, false));
        }
        // Build once: whoever holds the key's locks builds, the others wait and reuse.
        let local = self
            .build_locks
            .lock()
            .expect("build locks")
            .entry(key.clone())
            .or_default()
            .clone();
        let _local = local.lock().await;
        let _remote = self.store.lock_key(&key).await?;
        if let Some(body) = self.store.get_database(&key).await? {
            self.metrics.databases_reused.inc();
            return Ok((body, false));
        }
        let s = spec.clone();
        let limit = BuildLimit {
            flag,
            steps: AtomicU64::new(0),
            running: AtomicU64::new(0),
            max_steps: self.config.max_steps,
            rows_done: AtomicU64::new(0),
            rows: footprint::database_rows(&spec.utorque_grid, &spec.contrarium_grid),
            progress: progress_of.map(|(id, lease)| BuildProgress {
                state: self.clone(),
                id: id.to_string(),
                lease,
                started: std::time::Instant::now(),
                last: Mutex::new(None),
            }),
        };
        let db = tokio::task::spawn_blocking(move || {
            let r = database::build_observed(&s, &limit);
            (r, limit)
        })
        .await
        .map_err(|e| ApiError::Internal(format!("database build panicked: {e}")))?;
        let db = match db {
            (Ok(db), _) => db,
            (Err(capsubot_sim::SimError::Cancelled { .. }), limit) => {
                let steps = limit
                    .steps
                    .load(Ordering::SeqCst)
                    .max(limit.running.load(Ordering::SeqCst));
                return Err(if steps > limit.max_steps {
                    ApiError::invalid(
                        "integrator",
                        format!(
                            "the simulated database needs more than this server's max-steps {} integration steps; \
                             use coarser grids or the analytic source",
                            limit.max_steps
                        ),
                    )
                } else {
                    ApiError::Conflict("the database build was stopped".into())
                });
            }
            (Err(e), _) => return Err(e.into()),
        };
        self.metrics.databases_built.inc();
        self.store
            .put_database(&serde_json::to_string(spec)?, &db)
            .await?;
        tracing::info!(key = %key, rows = db.utorque.len() + db.contrarium.len(), "database built");
        Ok((serde_json::to_string(&db)?, true))
    }
}

/// What `POST /v1/database` answers: the database, or its job while it is being built.
#[derive(Debug)]
pub enum DatabaseAnswer {
    Ready(String),
    Pending(Box<JobView>),
}

/// Longest wait of a synchronous call (`POST /v1/jobs?wait=`, `POST /v1/database?wait=`) [s].
pub const MAX_WAIT_SECONDS: f64 = 300.0;

/// A client's wait [s], checked: 0..=300.
pub fn check_wait(seconds: f64) -> ApiResult<std::time::Duration> {
    if !(0.0..=MAX_WAIT_SECONDS).contains(&seconds) {
        return Err(ApiError::invalid(
            "wait",
            format!("must be within 0..={MAX_WAIT_SECONDS} s, got {seconds}"),
        ));
    }
    Ok(std::time::Duration::from_secs_f64(seconds))
}

/// Stops a database build at the step limit or when its job is stopped, and reports the
/// rows done as the job's progress (at most five times a second).
struct BuildLimit {
    flag: Arc<StopFlag>,
    /// Steps of the rows done.
    steps: AtomicU64,
    /// Steps reported by the simulated rows as they run (all but each row's last few
    /// hundred): the budget is checked inside a row too.
    running: AtomicU64,
    max_steps: u64,
    rows_done: AtomicU64,
    rows: u64,
    progress: Option<BuildProgress>,
}

struct BuildProgress {
    state: AppState,
    id: String,
    lease: Arc<LeaseClock>,
    started: std::time::Instant,
    last: Mutex<Option<std::time::Instant>>,
}

impl BuildLimit {
    fn report(&self, done: u64, steps: u64) {
        let Some(p) = self.progress.as_ref().filter(|p| p.lease.held()) else {
            return;
        };
        let now = std::time::Instant::now();
        {
            let mut last = p.last.lock().expect("progress lock");
            if last.is_some_and(|l| now - l < std::time::Duration::from_millis(200))
                && done < self.rows
            {
                return;
            }
            *last = Some(now);
        }
        let secs = (now - p.started).as_secs_f64();
        p.state.hub.publish(
            &p.id,
            crate::hub::JobEvent::Progress(crate::hub::ProgressView {
                fraction: if self.rows > 0 {
                    done as f64 / self.rows as f64
                } else {
                    1.0
                },
                simulated_time: 0.0,
                segment: None,
                tracking_error: None,
                steps_per_second: if secs > 0.0 { steps as f64 / secs } else { 0.0 },
                steps,
                fit: None,
            }),
        );
    }
}

impl BuildObserver for BuildLimit {
    fn on_steps(&self, steps: u64) -> ControlFlow<()> {
        let total = self.running.fetch_add(steps, Ordering::Relaxed) + steps;
        if total > self.max_steps || !self.flag.running() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }

    fn on_row(&self, steps: u64) -> ControlFlow<()> {
        let total = self.steps.fetch_add(steps, Ordering::SeqCst) + steps;
        let done = self.rows_done.fetch_add(1, Ordering::SeqCst) + 1;
        self.report(done, total);
        if total > self.max_steps || self.flag.get() != Stop::Run {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }
}

/// The options every submission takes: a valid idempotency key and priority.
fn check_options(opts: &SubmitOptions) -> ApiResult<()> {
    if let Some(k) = &opts.idempotency_key {
        check_idempotency_key(k)?;
    }
    if !(-1000..=1000).contains(&opts.priority) {
        return Err(ApiError::invalid(
            "priority",
            format!("must be within -1000..=1000, got {}", opts.priority),
        ));
    }
    Ok(())
}

/// Longest idempotency key [characters].
pub const MAX_IDEMPOTENCY_KEY: usize = 200;

/// Keys are 1 to 200 visible ASCII characters: anything else cannot travel in an HTTP header
/// unchanged, and a key that is silently dropped would let a retry duplicate the job.
pub fn check_idempotency_key(k: &str) -> ApiResult<()> {
    if k.is_empty() || k.len() > MAX_IDEMPOTENCY_KEY {
        return Err(ApiError::invalid(
            "idempotency_key",
            format!(
                "must be 1 to {MAX_IDEMPOTENCY_KEY} characters, got {}",
                k.chars().count()
            ),
        ));
    }
    if let Some((i, c)) = k.char_indices().find(|(_, c)| !c.is_ascii_graphic()) {
        return Err(ApiError::invalid(
            "idempotency_key",
            format!("must be visible ASCII (0x21-0x7e), got {c:?} at byte {i}"),
        ));
    }
    Ok(())
}

/// `partition_point` over the stored column `column` (ascending, as `t` is) of a series of
/// `rows` samples: the first index where `pred` is false. Bisects with single samples down to
/// one part, then reads that part.
async fn series_partition(
    reader: &crate::store::SeriesReader,
    rows: usize,
    column: usize,
    pred: impl Fn(f64) -> bool,
) -> ApiResult<usize> {
    let (mut lo, mut hi) = (0, rows);
    while hi - lo > SERIES_PART {
        let mid = lo + (hi - lo) / 2;
        let v = reader.part(&[column], mid, mid + 1).await?[0][0];
        if pred(v) {
            lo = mid + 1;
        } else {
            hi = mid;
        }
    }
    let part = reader.part(&[column], lo, hi).await?;
    Ok(lo + part[0].partition_point(|&x| pred(x)))
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::LeaseClock;

    #[test]
    fn a_lease_holds_until_nine_tenths_of_it_after_the_last_renewal() {
        let lease = Duration::from_secs(10);
        let now = Instant::now();
        assert!(LeaseClock::new(now, lease).held());
        // Taken 9.5 s ago: past nine tenths, it may be another worker's.
        let stale = LeaseClock::new(now - Duration::from_millis(9500), lease);
        assert!(!stale.held());
        // A heartbeat renews it; an older one than the last changes nothing.
        stale.renewed(Instant::now());
        assert!(stale.held());
        stale.renewed(now - Duration::from_secs(60));
        assert!(stale.held());
    }
}
