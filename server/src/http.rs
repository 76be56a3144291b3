//! HTTP/JSON API under /v1, plus health, readiness, metrics and the OpenAPI document.

use std::convert::Infallible;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures::{Stream, StreamExt};
use serde::Deserialize;
use serde_json::json;

use crate::error::{ApiError, ApiResult};
use crate::hub;
use crate::service::{AppState, SubmitOptions};

pub fn router(state: AppState) -> Router {
    let limit = state.config.body_limit;
    Router::new()
        .route("/v1/jobs", post(submit).get(list))
        .route("/v1/jobs/{id}", get(get_job))
        .route("/v1/jobs/{id}/result", get(result))
        .route("/v1/jobs/{id}/events", get(events))
        .route("/v1/jobs/{id}/cancel", post(cancel))
        .route("/v1/design", post(design))
        .route("/v1/database", post(database))
        .route("/v1/databases", get(list_databases))
        .route("/v1/databases/{key}", get(get_database))
        .route("/v1/linearize", post(linearize))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .merge(crate::dashboard::router())
        .layer(middleware::from_fn_with_state(state.clone(), auth))
        .layer(DefaultBodyLimit::max(limit))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

/// Mutating calls need `Authorization: Bearer <token>` when the server has a token.
/// (design and linearize only compute; they are open.)
async fn auth(State(state): State<AppState>, req: Request, next: Next) -> Response {
    if let Some(token) = &state.config.auth_token {
        let path = req.uri().path();
        let mutating = req.method() == Method::POST
            && (path == "/v1/jobs" || path.ends_with("/cancel") || path == "/v1/database");
        if mutating && !bearer_ok(req.headers(), token) {
            return ApiError::Unauthenticated.into_response();
        }
    }
    next.run(req).await
}

pub fn bearer_ok(headers: &HeaderMap, token: &str) -> bool {
    headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes()))
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn body_text(body: &Bytes) -> ApiResult<&str> {
    std::str::from_utf8(body).map_err(|e| ApiError::invalid("(body)", format!("not UTF-8: {e}")))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SubmitQuery {
    #[serde(default)]
    priority: i64,
    #[serde(default)]
    dedupe: bool,
    idempotency_key: Option<String>,
}

/// The body is the job spec itself. Options: `?priority=N&dedupe=true`, and the
/// `Idempotency-Key` header (or `?idempotency_key=`).
async fn submit(
    State(state): State<AppState>,
    headers: HeaderMap,
    Query(q): Query<SubmitQuery>,
    body: Bytes,
) -> ApiResult<Response> {
    let key = headers
        .get("idempotency-key")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string)
        .or(q.idempotency_key);
    let (job, existing) = state
        .submit(
            body_text(&body)?,
            SubmitOptions {
                priority: q.priority,
                idempotency_key: key,
                dedupe: q.dedupe,
            },
        )
        .await?;
    let status = if existing {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    let mut body = serde_json::to_value(&job)?;
    body["existing"] = json!(existing);
    Ok((
        status,
        [(header::LOCATION, format!("/v1/jobs/{}", job.id))],
        Json(body),
    )
        .into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    state: Option<String>,
    limit: Option<i64>,
    cursor: Option<String>,
}

async fn list(State(state): State<AppState>, Query(q): Query<ListQuery>) -> ApiResult<Response> {
    Ok(Json(
        state
            .list(q.state.as_deref(), q.limit, q.cursor.as_deref())
            .await?,
    )
    .into_response())
}

async fn get_job(State(state): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let job = state.job_view(&id).await?;
    let spec: serde_json::Value = serde_json::from_str(&state.store.get_spec(&id).await?)?;
    let mut body = serde_json::to_value(&job)?;
    body["spec"] = spec;
    Ok(Json(body).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ResultQuery {
    format: Option<String>,
}

/// The result document (JSON, byte for byte what the CLI prints) or `?format=csv` the series.
async fn result(
    State(state): State<AppState>,
    Path(id): Path<String>,
    Query(q): Query<ResultQuery>,
) -> ApiResult<Response> {
    let r = state.result(&id).await?;
    match q.format.as_deref().unwrap_or("json") {
        "json" => Ok((
            [(header::CONTENT_TYPE, "application/json")],
            serde_json::to_vec(&r)?,
        )
            .into_response()),
        "csv" => Ok((
            [(header::CONTENT_TYPE, "text/csv; charset=utf-8")],
            r.series.to_csv(),
        )
            .into_response()),
        other => Err(ApiError::invalid(
            "format",
            format!("must be json or csv, got {other:?}"),
        )),
    }
}

/// Server-Sent Events: `snapshot`, then `started` / `progress`, then `finished`.
async fn events(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    state.store.get_job(&id).await?;
    let stream = hub::watch(state, id).map(|ev| {
        Ok(Event::default()
            .event(ev.name())
            .json_data(ev.data())
            .unwrap_or_default())
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

async fn cancel(State(state): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    Ok(Json(state.cancel(&id).await?).into_response())
}

fn json_text(s: String) -> Response {
    ([(header::CONTENT_TYPE, "application/json")], s).into_response()
}

async fn design(State(state): State<AppState>, body: Bytes) -> ApiResult<Response> {
    Ok(json_text(state.design(body_text(&body)?).await?))
}

async fn linearize(State(state): State<AppState>, body: Bytes) -> ApiResult<Response> {
    Ok(json_text(state.linearize(body_text(&body)?).await?))
}

async fn database(State(state): State<AppState>, body: Bytes) -> ApiResult<Response> {
    Ok(json_text(state.database(body_text(&body)?).await?))
}

async fn list_databases(State(state): State<AppState>) -> ApiResult<Response> {
    Ok(Json(json!({ "databases": state.store.list_databases().await? })).into_response())
}

async fn get_database(
    State(state): State<AppState>,
    Path(key): Path<String>,
) -> ApiResult<Response> {
    let body = state
        .store
        .get_database(&key)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("database {key}")))?;
    Ok(json_text(body))
}

async fn healthz() -> &'static str {
    "ok\n"
}

async fn readyz(State(state): State<AppState>) -> Response {
    let shutting = state
        .shutting_down
        .load(std::sync::atomic::Ordering::Relaxed);
    if !shutting && state.store.ping().await {
        (StatusCode::OK, "ready\n").into_response()
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "not ready\n").into_response()
    }
}

async fn metrics(State(state): State<AppState>) -> ApiResult<Response> {
    let counts = state.store.counts_by_state().await?;
    let running = state.running.lock().expect("running lock").len();
    let text = state
        .metrics
        .render(&counts, state.config.worker_count(), running);
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response())
}

async fn openapi() -> Response {
    Json(crate::openapi::document()).into_response()
}
