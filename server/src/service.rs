//! The operations behind both APIs (HTTP and gRPC call the same functions), and the shared
//! application state.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};

use capsubot_sim::database::{self, DatabaseSpec};
use capsubot_sim::linearize::{self, LinearizeSpec};
use capsubot_sim::profile::DesignSpec;
use capsubot_sim::simulate::estimate_min_steps;
use capsubot_sim::{JobSpec, SimResult};
use serde::Serialize;
use tokio::sync::Notify;

use crate::config::Config;
use crate::error::{ApiError, ApiResult};
use crate::hub::Hub;
use crate::metrics::Metrics;
use crate::store::{self, JobRow, NewJob, Store};

/// Why a running job's observer should stop.
pub const RUN: u8 = 0;
pub const STOP_CANCEL: u8 = 1;
pub const STOP_LEASE_LOST: u8 = 2;
pub const STOP_SHUTDOWN: u8 = 3;
pub const STOP_STEP_LIMIT: u8 = 4;

#[derive(Debug)]
pub struct Shared {
    pub config: Config,
    pub store: Store,
    pub hub: Hub,
    pub metrics: Metrics,
    /// This process's identity in lease owners: `<instance>/w<index>`.
    pub instance: String,
    /// Wakes idle workers when a job is queued.
    pub wake: Notify,
    /// Stop flags of the jobs this server runs, by job id.
    pub running: Mutex<HashMap<String, Arc<AtomicU8>>>,
    pub shutting_down: AtomicBool,
}

pub type AppState = Arc<Shared>;

/// A job as the APIs show it. Times are RFC 3339 (UTC, milliseconds).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct JobView {
    pub id: String,
    pub name: String,
    pub state: String,
    pub priority: i64,
    pub spec_hash: String,
    pub ground_friction: String,
    pub inner_friction: String,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// Wall time from start to finish [s].
    pub run_seconds: Option<f64>,
    pub worker: Option<String>,
    pub attempts: i64,
    pub error: Option<String>,
    /// The result's summary (succeeded jobs).
    #[schema(value_type = Option<Object>)]
    pub summary: Option<serde_json::Value>,
}

/// True when an `Authorization` value is `Bearer <token>`; compared in constant time, the
/// same check for HTTP headers and gRPC metadata.
pub fn bearer_matches(value: Option<&str>, token: &str) -> bool {
    let Some(given) = value.and_then(|v| v.strip_prefix("Bearer ")) else {
        return false;
    };
    let (a, b) = (given.as_bytes(), token.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

pub fn rfc3339(ms: i64) -> String {
    let t = std::time::UNIX_EPOCH + std::time::Duration::from_millis(ms.max(0) as u64);
    humantime::format_rfc3339_millis(t).to_string()
}

impl From<JobRow> for JobView {
    fn from(r: JobRow) -> Self {
        JobView {
            run_seconds: match (r.started_at, r.finished_at) {
                (Some(s), Some(f)) => Some((f - s) as f64 / 1e3),
                _ => None,
            },
            summary: r
                .summary
                .as_deref()
                .and_then(|s| serde_json::from_str(s).ok()),
            created_at: rfc3339(r.created_at),
            started_at: r.started_at.map(rfc3339),
            finished_at: r.finished_at.map(rfc3339),
            id: r.id,
            name: r.name,
            state: r.state,
            priority: r.priority,
            spec_hash: r.spec_hash,
            ground_friction: r.ground_friction,
            inner_friction: r.inner_friction,
            worker: r.worker,
            attempts: r.attempts,
            error: r.error,
        }
    }
}

/// Options of a submission besides the spec.
#[derive(Debug, Clone, Default)]
pub struct SubmitOptions {
    pub priority: i64,
    pub idempotency_key: Option<String>,
    pub dedupe: bool,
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
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ApiError::Unavailable);
        }
        let spec = JobSpec::from_json(spec_text)?.normalize()?;
        let min_steps = estimate_min_steps(&spec);
        if min_steps > self.config.max_steps {
            return Err(ApiError::invalid(
                "integrator",
                format!(
                    "the job needs at least {min_steps} integration steps, more than this server's max-steps {}; \
                     use a larger output_dt / max_step / dt or a shorter job",
                    self.config.max_steps
                ),
            ));
        }
        if let Some(k) = &opts.idempotency_key
            && (k.is_empty() || k.len() > 200)
        {
            return Err(ApiError::invalid(
                "idempotency_key",
                format!("must be 1 to 200 characters, got {}", k.len()),
            ));
        }
        if !(-1000..=1000).contains(&opts.priority) {
            return Err(ApiError::invalid(
                "priority",
                format!("must be within -1000..=1000, got {}", opts.priority),
            ));
        }
        let new = NewJob {
            id: uuid::Uuid::now_v7().to_string(),
            name: spec.name.clone(),
            priority: opts.priority,
            spec_json: serde_json::to_string(&spec)?,
            spec_hash: spec.hash(),
            idempotency_key: opts.idempotency_key,
            dedupe: opts.dedupe,
            ground_friction: spec.friction.ground.model_name().to_string(),
            inner_friction: spec.friction.inner.model_name().to_string(),
            created_at: store::now_ms(),
        };
        let (row, existing) = match self.store.insert_job(&new, self.config.queue_limit).await {
            Err(e @ ApiError::QueueFull { .. }) => {
                self.metrics
                    .rejected_queue_full
                    .fetch_add(1, Ordering::Relaxed);
                return Err(e);
            }
            other => other?,
        };
        if existing {
            self.metrics.deduplicated.fetch_add(1, Ordering::Relaxed);
        } else {
            self.metrics.submitted.fetch_add(1, Ordering::Relaxed);
            self.wake.notify_one();
        }
        tracing::info!(job = %row.id, existing, "submitted");
        Ok((row.into(), existing))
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
        if let Some(s) = state
            && !store::STATES.contains(&s)
        {
            return Err(ApiError::invalid(
                "state",
                format!("must be one of {}, got {s:?}", store::STATES.join(", ")),
            ));
        }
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
        if row.state == store::RUNNING
            && let Some(flag) = self.running.lock().expect("running lock").get(id)
        {
            let _ = flag.compare_exchange(RUN, STOP_CANCEL, Ordering::SeqCst, Ordering::SeqCst);
        }
        if row.state == store::CANCELLED {
            // A queued job ended here: tell its watchers.
            let view: JobView = row.clone().into();
            self.hub
                .publish(id, crate::hub::JobEvent::finished_from(&view));
            self.hub.close(id);
        }
        Ok(row.into())
    }

    /// The stored result of a job: 404 for an unknown job, 409 while it is not succeeded.
    pub async fn result(&self, id: &str) -> ApiResult<SimResult> {
        let job = self.store.get_job(id).await?;
        if job.state != store::SUCCEEDED {
            return Err(ApiError::Conflict(format!(
                "job {id} is {}; only succeeded jobs have a result",
                job.state
            )));
        }
        self.store
            .get_result(id)
            .await?
            .ok_or_else(|| ApiError::Internal(format!("result of succeeded job {id} is missing")))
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
    pub async fn database(&self, text: &str) -> ApiResult<String> {
        let spec = DatabaseSpec::from_json(text)?.normalize()?;
        self.database_for(&spec).await.map(|(body, _)| body)
    }

    /// (database JSON, built now) for a normalized database spec.
    pub async fn database_for(&self, spec: &DatabaseSpec) -> ApiResult<(String, bool)> {
        let key = spec.key();
        if let Some(body) = self.store.get_database(&key).await? {
            self.metrics
                .databases_reused
                .fetch_add(1, Ordering::Relaxed);
            return Ok((body, false));
        }
        let s = spec.clone();
        let db = tokio::task::spawn_blocking(move || database::build(&s))
            .await
            .map_err(|e| ApiError::Internal(format!("database build panicked: {e}")))??;
        self.metrics.databases_built.fetch_add(1, Ordering::Relaxed);
        self.store
            .put_database(&serde_json::to_string(spec)?, &db)
            .await?;
        tracing::info!(key = %key, rows = db.utorque.len() + db.contrarium.len(), "database built");
        Ok((serde_json::to_string(&db)?, true))
    }
}
