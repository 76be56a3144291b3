//! The server's error type, and the one place where it maps to HTTP statuses and gRPC codes.
//! HTTP errors are RFC 9457 problem documents (`application/problem+json`) whose `type` names
//! one of a closed set of problems, each documented at its own URL (`/problems/{slug}`).
//! 5xx answers stay generic; the real error is logged inside the request's span.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use capsubot_sim::SimError;
use serde_json::json;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// Bad input: the field (JSON path) and the reason.
    #[error("{field}: {reason}")]
    InvalidArgument { field: String, reason: String },
    #[error("{0} not found")]
    NotFound(String),
    #[error("queue full: {queued} jobs are queued (limit {limit}); retry later")]
    QueueFull { queued: u64, limit: u64 },
    #[error("missing or wrong bearer token")]
    Unauthenticated,
    #[error("{0}")]
    Conflict(String),
    #[error("the server is shutting down")]
    Unavailable,
    /// The store refused a write for want of space (SQLITE_FULL, PostgreSQL `disk_full`):
    /// nothing was stored; worth a retry once space is freed.
    #[error("the store is out of space: {0}")]
    StorageFull(String),
    /// The store did not answer in time or refused the connection (an outage, a restart):
    /// nothing was read or written; worth a retry.
    #[error("the store is unreachable: {0}")]
    StoreUnavailable(String),
    /// The reads in flight hold the server's read memory budget (`--read-memory-bytes`) and
    /// did not free enough of it in time: nothing was read; worth a retry.
    #[error("the server's read memory is taken by other reads: {0}")]
    ReadsBusy(String),
    #[error("internal error: {0}")]
    Internal(String),
    /// An internal failure that would repeat with the same input (a result too large for the
    /// database, a value that cannot be serialized): never worth a retry.
    #[error("internal error: {0}")]
    Deterministic(String),
    #[error("unsupported content type {0:?}: send application/json")]
    UnsupportedMediaType(String),
}

impl From<SimError> for ApiError {
    fn from(e: SimError) -> Self {
        match e {
            SimError::InvalidSpec { path, reason } => ApiError::InvalidArgument {
                field: path,
                reason,
            },
            other => ApiError::Internal(other.to_string()),
        }
    }
}

impl From<sqlx::Error> for ApiError {
    fn from(e: sqlx::Error) -> Self {
        let code = e.as_database_error().and_then(|d| d.code());
        let code = code.as_deref().unwrap_or("");
        // SQLite's codes are its extended result codes, at most four digits (the primary code
        // in the low byte); PostgreSQL's are five-character SQLSTATEs.
        let sqlite_primary = (code.len() < 5)
            .then(|| code.parse::<i32>().ok())
            .flatten()
            .map(|c| c & 0xff);
        match (&e, sqlite_primary) {
            // SQLITE_FULL (13), PostgreSQL disk_full (53100).
            (_, Some(13)) => ApiError::StorageFull(format!("database: {e}")),
            _ if code == "53100" => ApiError::StorageFull(format!("database: {e}")),
            // SQLITE_TOOBIG (18), PostgreSQL program_limit_exceeded (54000): too large to
            // store, whatever the space.
            (_, Some(18)) => ApiError::Deterministic(format!("database: {e}")),
            _ if code == "54000" => ApiError::Deterministic(format!("database: {e}")),
            // No connection within the acquire timeout, a connection that broke, a server
            // that is starting or shutting down (57P01-57P03) or a lost connection (08*).
            (
                sqlx::Error::PoolTimedOut
                | sqlx::Error::PoolClosed
                | sqlx::Error::Io(_)
                | sqlx::Error::Tls(_)
                | sqlx::Error::Protocol(_)
                | sqlx::Error::WorkerCrashed,
                _,
            ) => ApiError::StoreUnavailable(format!("database: {e}")),
            _ if code.starts_with("57P") || code.starts_with("08") => {
                ApiError::StoreUnavailable(format!("database: {e}"))
            }
            _ => ApiError::Internal(format!("database: {e}")),
        }
    }
}

impl From<serde_json::Error> for ApiError {
    fn from(e: serde_json::Error) -> Self {
        ApiError::Deterministic(format!("json: {e}"))
    }
}

impl ApiError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ApiError::InvalidArgument {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// True when the store could not take or answer the statement (out of space,
    /// unreachable): the same statement is worth another try later.
    pub fn is_store_fault(&self) -> bool {
        matches!(
            self,
            ApiError::StorageFull(_) | ApiError::StoreUnavailable(_)
        )
    }

    /// True when the same work would fail the same way again.
    pub fn is_deterministic(&self) -> bool {
        matches!(
            self,
            ApiError::Deterministic(_) | ApiError::InvalidArgument { .. }
        )
    }

    fn problem(&self) -> Problem {
        match self {
            ApiError::InvalidArgument { .. } => Problem::InvalidArgument,
            ApiError::NotFound(_) => Problem::NotFound,
            ApiError::QueueFull { .. } => Problem::QueueFull,
            ApiError::Unauthenticated => Problem::Unauthenticated,
            ApiError::Conflict(_) => Problem::Conflict,
            ApiError::Unavailable => Problem::Unavailable,
            ApiError::StorageFull(_) => Problem::InsufficientStorage,
            ApiError::StoreUnavailable(_) => Problem::StoreUnavailable,
            ApiError::ReadsBusy(_) => Problem::ReadsBusy,
            ApiError::Internal(_) | ApiError::Deterministic(_) => Problem::Internal,
            ApiError::UnsupportedMediaType(_) => Problem::UnsupportedMediaType,
        }
    }

    fn status(&self) -> StatusCode {
        self.problem().status()
    }

    /// What the client may see: everything but internal details.
    pub(crate) fn public_message(&self) -> String {
        match self {
            ApiError::Internal(_) | ApiError::Deterministic(_) => "internal error".to_string(),
            ApiError::StorageFull(_) => {
                "the store is out of space: nothing was stored; retry once space is freed"
                    .to_string()
            }
            ApiError::StoreUnavailable(_) => {
                "the store (database) is unreachable: nothing was read or stored; retry later"
                    .to_string()
            }
            other => other.to_string(),
        }
    }

    pub(crate) fn log(&self) {
        match self {
            ApiError::Internal(msg) | ApiError::Deterministic(msg) => {
                tracing::error!(error = %msg, "request failed")
            }
            ApiError::StorageFull(msg) | ApiError::StoreUnavailable(msg) => {
                tracing::warn!(error = %msg, "request failed: the store")
            }
            _ => {}
        }
    }
}

impl ApiError {
    /// The error as an RFC 9457 problem document: `type`, `title`, `status`, `detail`, and
    /// for bad input the extension members `field` (the JSON path) and `reason`. The whole
    /// body of a failed request, or the `error` of one entry of a batch answer.
    pub fn body(&self) -> serde_json::Value {
        self.log();
        let mut body = self.problem().document(&self.public_message());
        match self {
            ApiError::InvalidArgument { field, reason } => {
                body["field"] = json!(field);
                body["reason"] = json!(reason);
            }
            // So that a client can tell a request that can never fit (split it) from one that
            // must wait.
            ApiError::QueueFull { queued, limit } => {
                body["queued"] = json!(queued);
                body["limit"] = json!(limit);
            }
            _ => {}
        }
        body
    }

    /// The gRPC status code of this error.
    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            ApiError::InvalidArgument { .. } | ApiError::UnsupportedMediaType(_) => {
                tonic::Code::InvalidArgument
            }
            ApiError::NotFound(_) => tonic::Code::NotFound,
            ApiError::QueueFull { .. } | ApiError::StorageFull(_) | ApiError::ReadsBusy(_) => {
                tonic::Code::ResourceExhausted
            }
            ApiError::Unauthenticated => tonic::Code::Unauthenticated,
            ApiError::Conflict(_) => tonic::Code::FailedPrecondition,
            ApiError::Unavailable | ApiError::StoreUnavailable(_) => tonic::Code::Unavailable,
            ApiError::Internal(_) | ApiError::Deterministic(_) => tonic::Code::Internal,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut resp = problem_response(self.status(), &self.body());
        let headers = resp.headers_mut();
        match self {
            ApiError::Unauthenticated => {
                headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            ApiError::QueueFull { .. }
            | ApiError::Unavailable
            | ApiError::StorageFull(_)
            | ApiError::StoreUnavailable(_)
            | ApiError::ReadsBusy(_) => {
                headers.insert(
                    header::RETRY_AFTER,
                    HeaderValue::from(RETRY_AFTER.as_secs()),
                );
            }
            _ => {}
        }
        resp
    }
}

/// A problem document as the whole answer, with its media type.
pub(crate) fn problem_response(status: StatusCode, body: &serde_json::Value) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, PROBLEM_JSON)],
        body.to_string(),
    )
        .into_response()
}

/// The media type of RFC 9457 problem documents.
pub(crate) const PROBLEM_JSON: &str = "application/problem+json";

/// The closed set of problems an HTTP answer reports: the `type` of its problem document.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Problem {
    InvalidArgument,
    Unauthenticated,
    NotFound,
    MethodNotAllowed,
    Conflict,
    PayloadTooLarge,
    UnsupportedMediaType,
    QueueFull,
    Internal,
    Unavailable,
    InsufficientStorage,
    StoreUnavailable,
    RequestTimeout,
    ReadsBusy,
}

impl Problem {
    pub const ALL: [Problem; 14] = [
        Problem::InvalidArgument,
        Problem::Unauthenticated,
        Problem::NotFound,
        Problem::MethodNotAllowed,
        Problem::Conflict,
        Problem::PayloadTooLarge,
        Problem::UnsupportedMediaType,
        Problem::QueueFull,
        Problem::Internal,
        Problem::Unavailable,
        Problem::InsufficientStorage,
        Problem::StoreUnavailable,
        Problem::RequestTimeout,
        Problem::ReadsBusy,
    ];

    /// The last path segment of the problem's `type` URL.
    pub fn slug(self) -> &'static str {
        match self {
            Problem::InvalidArgument => "invalid-argument",
            Problem::Unauthenticated => "unauthenticated",
            Problem::NotFound => "not-found",
            Problem::MethodNotAllowed => "method-not-allowed",
            Problem::Conflict => "conflict",
            Problem::PayloadTooLarge => "payload-too-large",
            Problem::UnsupportedMediaType => "unsupported-media-type",
            Problem::QueueFull => "queue-full",
            Problem::Internal => "internal",
            Problem::Unavailable => "unavailable",
            Problem::InsufficientStorage => "insufficient-storage",
            Problem::StoreUnavailable => "store-unavailable",
            Problem::RequestTimeout => "request-timeout",
            Problem::ReadsBusy => "reads-busy",
        }
    }

    pub fn from_slug(slug: &str) -> Option<Problem> {
        Problem::ALL.into_iter().find(|p| p.slug() == slug)
    }

    /// The `type` member: a URL of this server, resolved against the request's.
    pub fn type_url(self) -> String {
        format!("/problems/{}", self.slug())
    }

    pub fn title(self) -> &'static str {
        match self {
            Problem::InvalidArgument => "Invalid argument",
            Problem::Unauthenticated => "Unauthenticated",
            Problem::NotFound => "Not found",
            Problem::MethodNotAllowed => "Method not allowed",
            Problem::Conflict => "Conflict",
            Problem::PayloadTooLarge => "Payload too large",
            Problem::UnsupportedMediaType => "Unsupported media type",
            Problem::QueueFull => "Queue full",
            Problem::Internal => "Internal error",
            Problem::Unavailable => "Unavailable",
            Problem::InsufficientStorage => "Insufficient storage",
            Problem::StoreUnavailable => "Store unavailable",
            Problem::RequestTimeout => "Request timeout",
            Problem::ReadsBusy => "Reads busy",
        }
    }

    pub fn status(self) -> StatusCode {
        match self {
            Problem::InvalidArgument => StatusCode::BAD_REQUEST,
            Problem::Unauthenticated => StatusCode::UNAUTHORIZED,
            Problem::NotFound => StatusCode::NOT_FOUND,
            Problem::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            Problem::Conflict => StatusCode::CONFLICT,
            Problem::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            Problem::UnsupportedMediaType => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Problem::QueueFull => StatusCode::TOO_MANY_REQUESTS,
            Problem::Internal => StatusCode::INTERNAL_SERVER_ERROR,
            Problem::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            Problem::InsufficientStorage => StatusCode::INSUFFICIENT_STORAGE,
            Problem::StoreUnavailable => StatusCode::SERVICE_UNAVAILABLE,
            Problem::RequestTimeout => StatusCode::REQUEST_TIMEOUT,
            Problem::ReadsBusy => StatusCode::SERVICE_UNAVAILABLE,
        }
    }

    /// What the problem means and what to do about it (the page at its `type` URL).
    pub fn description(self) -> &'static str {
        match self {
            Problem::InvalidArgument => {
                "The request or its spec is invalid. `field` is the JSON path of the offending \
                 value (for example `integrator.output_dt`, or `jobs[2].spec.plant.inner_mass` in a \
                 batch) and `reason` says what is wrong with it. Nothing was stored. Fix the value \
                 and send the request again."
            }
            Problem::Unauthenticated => {
                "The request needs a bearer token (`Authorization: Bearer ...`), and none or a \
                 wrong one was sent."
            }
            Problem::NotFound => "No such job, database, route or problem type.",
            Problem::MethodNotAllowed => "The route exists, but not with this HTTP method.",
            Problem::Conflict => {
                "The resource is not in a state that allows this: a result of a job that has not \
                 succeeded, an idempotency key sent before with another spec, a cancel of a \
                 finished job."
            }
            Problem::PayloadTooLarge => {
                "The body is larger than the server's limit (`--body-limit`)."
            }
            Problem::UnsupportedMediaType => "POST bodies under /v1 must be `application/json`.",
            Problem::QueueFull => {
                "The job queue is at its limit (`--queue-limit`); nothing was stored. Retry after \
                 the `Retry-After` seconds."
            }
            Problem::Internal => {
                "The server failed; the detail is in its log, in the span of this request."
            }
            Problem::Unavailable => {
                "The server is shutting down or not ready; retry (another replica may answer)."
            }
            Problem::InsufficientStorage => {
                "The store refused the write for want of disk space. Nothing was stored and no id \
                 was given out; `/readyz` answers 503 until a write succeeds again. Retry after \
                 the `Retry-After` seconds, once the operator has freed space."
            }
            Problem::StoreUnavailable => {
                "The database did not answer within the store's acquire timeout \
                 (`--database-acquire-timeout-seconds`) or refused the connection. Nothing was \
                 read or stored. Retry after the `Retry-After` seconds; the server reconnects by \
                 itself."
            }
            Problem::RequestTimeout => {
                "The request body did not arrive in time: every body must be whole within \
                 `--body-timeout-seconds` plus its length at `--body-min-rate` bytes per second \
                 after its headers. Nothing was stored; the connection is closed."
            }
            Problem::ReadsBusy => {
                "Large reads in flight (whole results, CSV, plot windows, dashboard pages of long \
                 series) hold the memory this server sets aside for them (`--read-memory-bytes`), \
                 and not enough of it came free within a few seconds. Nothing was read. Retry \
                 after the `Retry-After` seconds."
            }
        }
    }

    /// The problem document with this `detail` (and no extension members).
    pub fn document(self, detail: &str) -> serde_json::Value {
        json!({
            "type": self.type_url(),
            "title": self.title(),
            "status": self.status().as_u16(),
            "detail": detail,
        })
    }

    /// The problem of an error status that was not answered with a problem document (the
    /// framework's own rejections: body limit, method, unknown route).
    pub fn of_status(status: StatusCode) -> Problem {
        Problem::ALL
            .into_iter()
            .find(|p| p.status() == status)
            .unwrap_or(if status.is_server_error() {
                Problem::Internal
            } else {
                Problem::InvalidArgument
            })
    }
}

/// The retry delay suggested with a full queue or a replica shutting down, over both APIs
/// (HTTP `Retry-After`, gRPC `google.rpc.RetryInfo`): the queue drains, or the client's next
/// connection reaches another replica, within about this long.
pub const RETRY_AFTER: std::time::Duration = std::time::Duration::from_secs(1);

impl From<ApiError> for tonic::Status {
    /// The status with google.rpc details: `ErrorInfo` (domain `capsubot`, reason the problem
    /// slug in upper snake case) always, `BadRequest` with the field's JSON path for bad
    /// input, `RetryInfo` where a retry helps.
    fn from(e: ApiError) -> Self {
        use tonic_types::{ErrorDetails, StatusExt};
        e.log();
        let mut details = ErrorDetails::new();
        let reason = e.problem().slug().replace('-', "_").to_ascii_uppercase();
        // A queue-full refusal says the counts the HTTP problem document carries, so that a
        // client can tell a batch that never fits (more new jobs than `limit`) and split it.
        let metadata = match &e {
            ApiError::QueueFull { queued, limit } => std::collections::HashMap::from([
                ("queued".to_string(), queued.to_string()),
                ("limit".to_string(), limit.to_string()),
            ]),
            _ => std::collections::HashMap::new(),
        };
        details.set_error_info(reason, "capsubot", metadata);
        match &e {
            ApiError::InvalidArgument { field, reason } => {
                details.add_bad_request_violation(field.clone(), reason.clone());
            }
            ApiError::QueueFull { .. }
            | ApiError::Unavailable
            | ApiError::StorageFull(_)
            | ApiError::StoreUnavailable(_)
            | ApiError::ReadsBusy(_) => {
                details.set_retry_info(Some(RETRY_AFTER));
            }
            _ => {}
        }
        tonic::Status::with_error_details(e.grpc_code(), e.public_message(), details)
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

/// The body of every error answer: an RFC 9457 problem document, served as
/// `application/problem+json` (documentation type for the OpenAPI document).
#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    /// The problem's URL, `/problems/{slug}` on this server, where it is described.
    pub r#type: String,
    /// The problem's short name.
    pub title: String,
    /// The HTTP status.
    pub status: u16,
    /// What went wrong in this request.
    pub detail: String,
    /// JSON path of the bad field (invalid-argument only).
    pub field: Option<String>,
    /// Why the field is bad (invalid-argument only).
    pub reason: Option<String>,
    /// Jobs queued now, committed ones only (queue-full only).
    pub queued: Option<u64>,
    /// The server's `--queue-limit` (queue-full only): a batch with more new jobs than this
    /// never fits; split it.
    pub limit: Option<u64>,
}
