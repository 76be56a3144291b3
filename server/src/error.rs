//! The server's error type, and the one place where it maps to HTTP statuses and gRPC codes.
//! 5xx answers stay generic; the real error is logged inside the request's span.

use axum::Json;
use axum::http::StatusCode;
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
        // SQLITE_TOOBIG (18), PostgreSQL program_limit_exceeded (54000): too large to store.
        let too_big = e
            .as_database_error()
            .and_then(|d| d.code())
            .is_some_and(|c| c == "18" || c == "54000");
        if too_big {
            ApiError::Deterministic(format!("database: {e}"))
        } else {
            ApiError::Internal(format!("database: {e}"))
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

    /// True when the same work would fail the same way again.
    pub fn is_deterministic(&self) -> bool {
        matches!(
            self,
            ApiError::Deterministic(_) | ApiError::InvalidArgument { .. }
        )
    }

    fn status(&self) -> StatusCode {
        match self {
            ApiError::InvalidArgument { .. } => StatusCode::BAD_REQUEST,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::QueueFull { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::Unauthenticated => StatusCode::UNAUTHORIZED,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) | ApiError::Deterministic(_) => StatusCode::INTERNAL_SERVER_ERROR,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        }
    }

    /// What the client may see: everything but internal details.
    pub(crate) fn public_message(&self) -> String {
        match self {
            ApiError::Internal(_) | ApiError::Deterministic(_) => "internal error".to_string(),
            other => other.to_string(),
        }
    }

    pub(crate) fn log(&self) {
        if let ApiError::Internal(msg) | ApiError::Deterministic(msg) = self {
            tracing::error!(error = %msg, "request failed");
        }
    }
}

impl ApiError {
    /// The error as an HTTP body, `{"error": {code, message[, field, reason]}}`: the whole
    /// answer of a failed request, or one entry of a batch answer.
    pub fn body(&self) -> serde_json::Value {
        self.log();
        let mut body = json!({ "error": { "code": self.status().as_u16(), "message": self.public_message() } });
        if let ApiError::InvalidArgument { field, reason } = self {
            body["error"]["field"] = json!(field);
            body["error"]["reason"] = json!(reason);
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
            ApiError::QueueFull { .. } => tonic::Code::ResourceExhausted,
            ApiError::Unauthenticated => tonic::Code::Unauthenticated,
            ApiError::Conflict(_) => tonic::Code::FailedPrecondition,
            ApiError::Unavailable => tonic::Code::Unavailable,
            ApiError::Internal(_) | ApiError::Deterministic(_) => tonic::Code::Internal,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = self.body();
        let mut resp = (self.status(), Json(body)).into_response();
        if matches!(self, ApiError::Unauthenticated) {
            resp.headers_mut().insert(
                "www-authenticate",
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        resp
    }
}

impl From<ApiError> for tonic::Status {
    fn from(e: ApiError) -> Self {
        e.log();
        tonic::Status::new(e.grpc_code(), e.public_message())
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

/// The body of every error answer (documentation type for the OpenAPI document).
#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ErrorDetail {
    /// The HTTP status.
    pub code: u16,
    pub message: String,
    /// JSON path of the bad field (400 only).
    pub field: Option<String>,
    /// Why the field is bad (400 only).
    pub reason: Option<String>,
}
