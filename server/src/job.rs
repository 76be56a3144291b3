//! The job model shared by the store, the workers and both APIs: typed states and the
//! attempt history (after river's job model: a job has attempts and max_attempts, and keeps
//! the error of every failed attempt).

use serde::{Deserialize, Serialize};

/// Where a job is in its life. Terminal states never change.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, sqlx::Type, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
#[sqlx(type_name = "text", rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }

    /// Parses a state as written in the API, or says which states exist.
    pub fn parse(s: &str) -> Result<JobState, String> {
        JobState::ALL
            .into_iter()
            .find(|st| st.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<_> = JobState::ALL.iter().map(|s| s.as_str()).collect();
                format!("must be one of {}, got {s:?}", names.join(", "))
            })
    }
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What a job computes.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, sqlx::Type, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
#[sqlx(type_name = "text", rename_all = "lowercase")]
pub enum JobKind {
    /// A simulation: the spec is a job spec, the result a simulation result.
    Simulation,
    /// A profile-database build: the spec is a database spec, the result the stored
    /// database (`GET /v1/databases/{key}`; the job's spec_hash is the key).
    Database,
    /// A friction identification: the spec is a fit spec (data inline), the result the
    /// estimates with the measured and fitted trajectory as its series.
    Fit,
}

impl JobKind {
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Simulation => "simulation",
            JobKind::Database => "database",
            JobKind::Fit => "fit",
        }
    }
}

/// The error of one failed attempt, as kept in the job's `errors` list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct AttemptError {
    /// The attempt (1 = the first run).
    pub attempt: i64,
    /// When the attempt ended (RFC 3339, UTC).
    pub at: String,
    /// The worker that ran it (`<instance>/w<index>`), when known.
    pub worker: Option<String>,
    pub error: String,
}
