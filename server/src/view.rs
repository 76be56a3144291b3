//! A job as both APIs and the dashboard show it: the view of a stored row, with the engine
//! that ended it. Below the hub (whose events carry views) and the application state.

use serde::Serialize;

use crate::job::{AttemptError, JobKind, JobState};
use crate::store::{JobRow, StoredAttemptError};

/// A job as the APIs show it. Times are RFC 3339 (UTC, milliseconds).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct JobView {
    pub id: String,
    pub kind: JobKind,
    pub name: String,
    pub state: JobState,
    pub priority: i64,
    pub spec_hash: String,
    /// The engine that ended the job (succeeded or failed); absent before.
    pub engine: Option<EngineView>,
    pub ground_friction: String,
    pub inner_friction: String,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// Wall time from start to finish [s].
    pub run_seconds: Option<f64>,
    pub worker: Option<String>,
    pub attempts: i64,
    pub max_attempts: i64,
    /// The last error.
    pub error: Option<String>,
    /// The error of every failed attempt, oldest first.
    pub errors: Vec<AttemptError>,
    /// The result's summary (succeeded jobs).
    #[schema(value_type = Option<Object>)]
    pub summary: Option<serde_json::Value>,
}

/// The engine that made a result: `capsubot_sim::ENGINE_REVISION` (bumped whenever a result's
/// bytes change for the same spec) and the release version.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct EngineView {
    pub revision: u32,
    pub version: String,
}

impl EngineView {
    /// A job row's engine: present once the job succeeded or failed. A revision-1 row (stored
    /// before engines were recorded) is release 0.1.0; a later row without a version was
    /// ended by no engine (its lease expired), so it has none.
    fn of(r: &JobRow) -> Option<EngineView> {
        if !matches!(r.state, JobState::Succeeded | JobState::Failed) {
            return None;
        }
        let revision = u32::try_from(r.engine_revision).ok()?;
        match (&r.engine_version, revision) {
            (Some(v), _) => Some(EngineView {
                revision,
                version: v.clone(),
            }),
            (None, 1) => {
                let e = capsubot_sim::Engine::default();
                Some(EngineView {
                    revision: e.revision,
                    version: e.version,
                })
            }
            (None, _) => None,
        }
    }
}

pub fn rfc3339(ms: i64) -> String {
    let t = std::time::UNIX_EPOCH + std::time::Duration::from_millis(ms.max(0) as u64);
    humantime::format_rfc3339_millis(t).to_string()
}

impl From<JobRow> for JobView {
    fn from(r: JobRow) -> Self {
        JobView {
            engine: EngineView::of(&r),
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
            kind: r.kind,
            name: r.name,
            state: r.state,
            priority: r.priority,
            spec_hash: r.spec_hash,
            ground_friction: r.ground_friction,
            inner_friction: r.inner_friction,
            worker: r.worker,
            attempts: r.attempts,
            max_attempts: r.max_attempts,
            error: r.error,
            errors: serde_json::from_str::<Vec<StoredAttemptError>>(&r.errors)
                .unwrap_or_default()
                .into_iter()
                .map(|e| AttemptError {
                    attempt: e.attempt,
                    at: rfc3339(e.at),
                    worker: e.worker,
                    error: e.error,
                })
                .collect(),
        }
    }
}
