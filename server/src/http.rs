//! HTTP/JSON API under /v1, plus health, readiness, metrics and the OpenAPI document.

use std::convert::Infallible;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::rejection::QueryRejection;
use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures::{Stream, StreamExt};
use serde::Deserialize;
use serde_json::json;

use crate::error::ErrorBody;
use crate::error::{ApiError, ApiResult};
use crate::follow;
use crate::service::{
    BatchItem, DatabaseAnswer, JobPage, ResultBody, ResultFormat, SeriesQuery, SeriesWindow,
    SubmitOptions,
};
use crate::state::AppState;
use crate::view::JobView;

/// The HTTP API and the dashboard with `above`'s routes (the OpenAPI document, which is
/// built from this module's handlers and so is served from above it) behind one set of
/// layers. The deprecated alias is routed on purpose (for one more version).
#[allow(deprecated)]
pub fn router(state: AppState, above: Router<AppState>) -> Router {
    let limit = state.config.body_limit;
    Router::new()
        .route("/v1/jobs", post(submit).get(list))
        .route("/v1/jobs:batch", post(submit_batch))
        .route("/v1/fits", post(submit_fit))
        .route("/v1/jobs/{id}", get(get_job))
        .route("/v1/jobs/{id}/result", get(result))
        .route("/v1/jobs/{id}/events", get(events))
        .route("/v1/jobs/{id}/series", get(series))
        .route("/v1/events", get(events_of_many))
        .route("/v1/jobs/{id}/cancel", post(cancel))
        .route("/v1/design", post(design))
        .route("/v1/databases", post(database).get(list_databases))
        // The singular path of earlier versions, kept as an alias for one version.
        .route("/v1/database", post(database_alias))
        .route("/problems/{slug}", get(problem_page))
        .route("/v1/schemas/{file}", get(spec_schema))
        .route("/v1/databases/{key}", get(get_database))
        .route("/v1/linearize", post(linearize))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route(
            "/login",
            get(crate::guard::login_page).post(crate::guard::login),
        )
        .merge(crate::dashboard::router())
        .merge(above)
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn_with_state(
            limit,
            crate::body::read_whole,
        ))
        .layer(middleware::from_fn(problems))
        .layer(middleware::from_fn(crate::guard::json_only))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            crate::guard::auth,
        ))
        .layer(middleware::from_fn(crate::guard::security_headers))
        .layer(middleware::from_fn_with_state(state.clone(), count_request))
        // gzip or brotli as the client accepts (the default predicate leaves event streams,
        // images and tiny bodies alone).
        .layer(tower_http::compression::CompressionLayer::new())
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

/// Counts the request under its declared route (`/v1/jobs/{id}`, not the id), method and
/// status, with the time to the response head.
async fn count_request(
    State(state): State<AppState>,
    req: axum::extract::Request,
    next: middleware::Next,
) -> Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or("unmatched", |m| m.as_str())
        .to_string();
    let method = req.method().clone();
    let start = std::time::Instant::now();
    let resp = next.run(req).await;
    state.metrics.http_request(
        &route,
        method.as_str(),
        resp.status().as_u16(),
        start.elapsed(),
    );
    resp
}

async fn not_found(uri: axum::http::Uri) -> ApiError {
    ApiError::NotFound(format!("route {}", uri.path()))
}

/// Answers that the framework made itself (a body over the limit, a method the route does
/// not have) carry plain text or nothing; every error of the API is a problem document, so
/// they are rewritten as one, their text kept as the `detail`. HTML pages (the dashboard's
/// own 404) and problem documents pass unchanged.
async fn problems(req: axum::extract::Request, next: middleware::Next) -> Response {
    // The probes answer plain text, for load balancers.
    let probe = matches!(req.uri().path(), "/healthz" | "/readyz");
    let resp = next.run(req).await;
    if probe {
        return resp;
    }
    let status = resp.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return resp;
    }
    let plain = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_none_or(|ct| ct.starts_with("text/plain"));
    if !plain {
        return resp;
    }
    let (parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 64 * 1024)
        .await
        .unwrap_or_default();
    let problem = crate::error::Problem::of_status(status);
    let detail = String::from_utf8_lossy(&text).trim().to_string();
    let detail = if detail.is_empty() {
        problem.title().to_string()
    } else {
        detail
    };
    let mut out = crate::error::problem_response(status, &problem.document(&detail));
    for (name, value) in &parts.headers {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            out.headers_mut().insert(name.clone(), value.clone());
        }
    }
    out
}

/// The JSON Schema (draft 2020-12) of a spec: `job.json`, `design.json`, `database.json` or
/// `linearize.json`.
#[utoipa::path(get, path = "/v1/schemas/{file}", tag = "operations",
    params(("file" = String, Path, description = "job.json, design.json, database.json or linearize.json")),
    responses((status = 200, description = "The schema (application/schema+json)"),
              (status = 404, description = "No such schema", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn spec_schema(Path(file): Path<String>) -> ApiResult<Response> {
    let kind = file
        .strip_suffix(".json")
        .and_then(capsubot_sim::schema::SpecKind::from_name)
        .ok_or_else(|| ApiError::NotFound(format!("schema {file:?}")))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/schema+json"),
            (header::CACHE_CONTROL, "public, max-age=3600"),
        ],
        capsubot_sim::schema::json_schema(kind).to_string(),
    )
        .into_response())
}

/// The page a problem document's `type` points to.
async fn problem_page(Path(slug): Path<String>) -> ApiResult<Response> {
    let p = crate::error::Problem::from_slug(&slug)
        .ok_or_else(|| ApiError::NotFound(format!("problem type {slug:?}")))?;
    Ok((
        [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
        format!(
            "{} ({} {})\n\n{}\n",
            p.title(),
            p.status().as_u16(),
            p.status().canonical_reason().unwrap_or(""),
            p.description()
        ),
    )
        .into_response())
}

/// The whole HTTP surface of a `--role worker` replica: probes and metrics.
pub fn probes(state: AppState) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .layer(middleware::from_fn(crate::guard::security_headers))
        .with_state(state)
}

/// A malformed or unknown query parameter is bad input like any other: a JSON 400.
fn query_error(e: QueryRejection) -> ApiError {
    ApiError::invalid("(query)", e.body_text())
}

fn body_text(body: &Bytes) -> ApiResult<&str> {
    std::str::from_utf8(body).map_err(|e| ApiError::invalid("(body)", format!("not UTF-8: {e}")))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SubmitQuery {
    #[serde(default)]
    priority: i64,
    #[serde(default)]
    dedupe: bool,
    idempotency_key: Option<String>,
    /// Seconds to wait for the job to end (0..=300).
    wait: Option<f64>,
}

/// Validate and queue a job spec.
///
/// The body is the job spec itself (JSON, SI units). Options: `?priority=N` (higher runs first),
/// `?dedupe=true` (return a job with the same spec hash), header `Idempotency-Key`.
#[utoipa::path(post, path = "/v1/jobs", tag = "jobs",
    params(("priority" = Option<i64>, Query, description = "Higher runs first, -1000..=1000"),
           ("dedupe" = Option<bool>, Query, description = "Return an existing job with the same spec hash"),
           ("wait" = Option<f64>, Query, description = "Seconds (0..=300) to wait for the job to end: 200 with the finished job if it does, else 202"),
           ("Idempotency-Key" = Option<String>, Header, description = "The same key returns the same job")),
    request_body(content = Object, description = "A capsubot job spec", content_type = "application/json"),
    responses((status = 202, description = "Queued", body = JobView), (status = 200, description = "An existing job (idempotency key or dedupe)", body = JobView),
              (status = 400, description = "Invalid spec: error.field is the JSON path", body = ErrorBody, content_type = "application/problem+json"), (status = 401, description = "Missing or wrong bearer token", body = ErrorBody, content_type = "application/problem+json"),
              (status = 409, description = "Idempotency key used with another spec", body = ErrorBody, content_type = "application/problem+json"), (status = 429, description = "Queue full", body = ErrorBody, content_type = "application/problem+json")),
    security((), ("bearer" = [])))]
pub(crate) async fn submit(
    State(state): State<AppState>,
    headers: HeaderMap,
    q: Result<Query<SubmitQuery>, QueryRejection>,
    body: Bytes,
) -> ApiResult<Response> {
    let Query(q) = q.map_err(query_error)?;
    let wait = crate::service::check_wait(q.wait.unwrap_or(0.0))?;
    let (job, existing) = state
        .submit_and_wait(body_text(&body)?, submit_options(&headers, q)?, wait)
        .await?;
    submitted(job, existing)
}

/// Validate and queue a friction identification.
///
/// The body is the fit itself (the JSON of `capsubot fit`, its `data` inline). Options as for
/// `POST /v1/jobs`. The job's progress events carry `fit` (iteration, cost); its result is
/// the fit JSON, or (`?format=csv`) the measured and fitted trajectory.
#[utoipa::path(post, path = "/v1/fits", tag = "jobs",
    params(("priority" = Option<i64>, Query, description = "Higher runs first, -1000..=1000"),
           ("dedupe" = Option<bool>, Query, description = "Return an existing fit with the same spec hash"),
           ("wait" = Option<f64>, Query, description = "Seconds (0..=300) to wait for the fit to end: 200 with the finished job if it does, else 202"),
           ("Idempotency-Key" = Option<String>, Header, description = "The same key returns the same job")),
    request_body(content = Object, description = "A capsubot fit spec (/v1/schemas/fit.json, the FitSpec schema), data inline: a file name is the CLI's and answers 400 here", content_type = "application/json"),
    responses((status = 202, description = "Queued", body = JobView), (status = 200, description = "Finished within `wait`, or an existing job (idempotency key or dedupe)", body = JobView),
              (status = 400, description = "Invalid fit: error.field is the JSON path", body = ErrorBody, content_type = "application/problem+json"), (status = 401, description = "Missing or wrong bearer token", body = ErrorBody, content_type = "application/problem+json"),
              (status = 409, description = "Idempotency key used with another spec", body = ErrorBody, content_type = "application/problem+json"), (status = 429, description = "Queue full", body = ErrorBody, content_type = "application/problem+json")),
    security((), ("bearer" = [])))]
pub(crate) async fn submit_fit(
    State(state): State<AppState>,
    headers: HeaderMap,
    q: Result<Query<SubmitQuery>, QueryRejection>,
    body: Bytes,
) -> ApiResult<Response> {
    let Query(q) = q.map_err(query_error)?;
    let wait = crate::service::check_wait(q.wait.unwrap_or(0.0))?;
    let (job, existing) = state
        .submit_fit(body_text(&body)?, submit_options(&headers, q)?, wait)
        .await?;
    submitted(job, existing)
}

/// The options of a submission: the query's, with the `Idempotency-Key` header before the
/// query's key. A key that is not visible ASCII is refused, never dropped: a retry would
/// duplicate the job.
fn submit_options(headers: &HeaderMap, q: SubmitQuery) -> ApiResult<SubmitOptions> {
    let key = match headers.get("idempotency-key") {
        Some(v) => Some(
            v.to_str()
                .map_err(|_| {
                    ApiError::invalid(
                        "Idempotency-Key",
                        "must be visible ASCII (0x21-0x7e) of at most 200 characters",
                    )
                })?
                .to_string(),
        ),
        None => q.idempotency_key,
    };
    Ok(SubmitOptions {
        priority: q.priority,
        idempotency_key: key,
        dedupe: q.dedupe,
    })
}

/// A finished job (waited for, or found by key or dedupe) is 200; a queued one (or one handed
/// straight to an idle worker, already running) 202.
fn submitted(job: JobView, existing: bool) -> ApiResult<Response> {
    let status = if existing || job.state.is_terminal() {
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

/// A batch submission: up to max-batch-jobs jobs, queued in one transaction.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub(crate) struct BatchRequest {
    jobs: Vec<BatchJob>,
}

#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub(crate) struct BatchJob {
    /// A capsubot job spec.
    #[schema(value_type = Object)]
    spec: Box<serde_json::value::RawValue>,
    /// Higher runs first, -1000..=1000.
    #[serde(default)]
    priority: i64,
    /// The same key returns the same job.
    idempotency_key: Option<String>,
    /// Return an existing job with the same spec hash.
    #[serde(default)]
    dedupe: bool,
}

/// Validate and queue several job specs at once.
///
/// Answers 200 with one entry per job, in order: the job (with `existing`), or `{"error":
/// problem}` (an RFC 9457 problem document) for a job that is invalid (`field` is its path in this body, e.g.
/// `jobs[3].spec.integrator.dt`) or whose idempotency key was used with another spec. Valid
/// jobs are queued in one transaction; when they do not fit in the queue the whole batch is
/// refused (429) and nothing is stored.
#[utoipa::path(post, path = "/v1/jobs:batch", tag = "jobs",
    request_body(content = BatchRequest, content_type = "application/json"),
    responses((status = 200, description = "One entry per job, in order: a job or an error"),
              (status = 400, description = "Not a batch, or more jobs than max-batch-jobs", body = ErrorBody, content_type = "application/problem+json"),
              (status = 401, description = "Missing or wrong bearer token", body = ErrorBody, content_type = "application/problem+json"),
              (status = 429, description = "Queue full: nothing was stored", body = ErrorBody, content_type = "application/problem+json")),
    security((), ("bearer" = [])))]
pub(crate) async fn submit_batch(
    State(state): State<AppState>,
    body: Bytes,
) -> ApiResult<Response> {
    let text = body_text(&body)?;
    let req: BatchRequest = serde_path_to_error::deserialize(
        &mut serde_json::Deserializer::from_str(text),
    )
    .map_err(|e| {
        let path = e.path().to_string();
        let field = if path == "." {
            "(body)".to_string()
        } else {
            path
        };
        ApiError::invalid(field, e.into_inner().to_string())
    })?;
    let items = req
        .jobs
        .into_iter()
        .map(|j| BatchItem {
            spec: j.spec.get().to_string(),
            options: SubmitOptions {
                priority: j.priority,
                idempotency_key: j.idempotency_key,
                dedupe: j.dedupe,
            },
        })
        .collect();
    let answers = state.submit_batch(items).await?;
    let jobs = answers
        .into_iter()
        .map(|a| match a {
            Ok((job, existing)) => {
                let mut v = serde_json::to_value(&job)?;
                v["existing"] = json!(existing);
                Ok(v)
            }
            Err(e) => Ok(json!({ "error": e.body() })),
        })
        .collect::<ApiResult<Vec<_>>>()?;
    Ok(Json(json!({ "jobs": jobs })).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ListQuery {
    state: Option<String>,
    limit: Option<i64>,
    cursor: Option<String>,
}

/// List jobs, newest first.
#[utoipa::path(get, path = "/v1/jobs", tag = "jobs",
    params(("state" = Option<String>, Query, description = "queued, running, succeeded, failed or cancelled"),
           ("limit" = Option<i64>, Query, description = "Page size 1..=500, default 50"),
           ("cursor" = Option<String>, Query, description = "next_cursor of the previous page")),
    responses((status = 200, description = "A page of jobs", body = JobPage), (status = 400, description = "Bad filter", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn list(
    State(state): State<AppState>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q.map_err(query_error)?;
    Ok(Json(
        state
            .list(q.state.as_deref(), q.limit, q.cursor.as_deref())
            .await?,
    )
    .into_response())
}

/// A job with its normalized spec.
#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs", params(("id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The job, with `spec`", body = JobView), (status = 404, description = "Unknown id", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn get_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let job = state.job_view(&id).await?;
    let spec: serde_json::Value = serde_json::from_str(&state.store.get_spec(&id).await?)?;
    let mut body = serde_json::to_value(&job)?;
    body["spec"] = spec;
    Ok(Json(body).into_response())
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ResultQuery {
    format: Option<String>,
}

/// The stored result: the same bytes `capsubot simulate` prints, or the series as CSV.
#[utoipa::path(get, path = "/v1/jobs/{id}/result", tag = "jobs",
    params(("id" = String, Path, description = "Job id"), ("format" = Option<String>, Query, description = "json (default) or csv")),
    responses((status = 200, description = "The result document (application/json) or the series (text/csv), with an ETag and Cache-Control: immutable"),
              (status = 304, description = "Not modified: If-None-Match named this result's ETag"),
              (status = 404, description = "Unknown id", body = ErrorBody, content_type = "application/problem+json"), (status = 409, description = "The job has not succeeded", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn result(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    q: Result<Query<ResultQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q.map_err(query_error)?;
    let format = ResultFormat::parse(q.format.as_deref())?;
    // A succeeded job's result never changes, so one validator per (job, format, server
    // version) is exact, and caches may keep it for good. It is weak because the compression
    // layer may send the same result gzip- or brotli-coded under it.
    let etag = format!("W/\"{id}.{}.{}\"", format.name(), env!("CARGO_PKG_VERSION"));
    let cache = if state.config.auth_reads {
        "private, max-age=31536000, immutable"
    } else {
        "public, max-age=31536000, immutable"
    };
    let validators = [
        (header::ETAG, etag.clone()),
        (header::CACHE_CONTROL, cache.into()),
    ];
    if if_none_match(&headers, &etag) {
        // Still answer 404/409 for a job that is gone or has no result.
        state.result_ready(&id, format).await?;
        return Ok((StatusCode::NOT_MODIFIED, validators).into_response());
    }
    Ok(match state.result_body(&id, format).await? {
        ResultBody::Json(bytes) => (
            validators,
            [(header::CONTENT_TYPE, "application/json")],
            bytes,
        )
            .into_response(),
        ResultBody::Csv(chunks) => {
            // A part the store cannot read ends the download with an error (the client sees
            // a truncated transfer, never a short file that looks whole).
            let stream = chunks.map(|c| {
                c.map(Bytes::from).map_err(|e| {
                    e.log();
                    std::io::Error::other(e.public_message())
                })
            });
            (
                validators,
                [(header::CONTENT_TYPE, "text/csv; charset=utf-8")],
                axum::body::Body::from_stream(stream),
            )
                .into_response()
        }
    })
}

/// Whether an `If-None-Match` header matches `etag` (weak comparison, RFC 9110 13.1.2: the
/// opaque tags are compared, `W/` ignored on both sides).
fn if_none_match(headers: &HeaderMap, etag: &str) -> bool {
    let opaque = etag.strip_prefix("W/").unwrap_or(etag);
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(str::trim)
        .any(|t| t == "*" || t.strip_prefix("W/").unwrap_or(t) == opaque)
}

/// Server-Sent Events: `snapshot`, then `started` / `progress`, then `finished`.
#[utoipa::path(get, path = "/v1/jobs/{id}/events", tag = "jobs", params(("id" = String, Path, description = "Job id")),
    responses((status = 200, description = "text/event-stream"), (status = 404, description = "Unknown id", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn events(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let stream = follow::watch(state, id).await?.map(|ev| {
        Ok(Event::default()
            .event(ev.name())
            .json_data(ev.data())
            .unwrap_or_default())
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

/// Jobs one stream may follow (a dashboard page lists 50).
pub const MAX_WATCHED_JOBS: usize = 100;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct EventsQuery {
    ids: String,
}

/// Follow several jobs on one stream: for each, its snapshot, live events and terminal event
/// (as on `/v1/jobs/{id}/events`), interleaved; every event's data carries the job's `id`.
/// The stream ends when every job has ended. One connection for a whole page of live jobs
/// (a browser allows six per host over HTTP/1.1).
#[utoipa::path(get, path = "/v1/events", tag = "jobs",
    params(("ids" = String, Query, description = "Comma-separated job ids, 1 to 100")),
    responses((status = 200, description = "Server-sent events: snapshot, started, progress, finished, each with `id`", content_type = "text/event-stream"),
              (status = 400, description = "No ids or too many", body = ErrorBody, content_type = "application/problem+json"),
              (status = 404, description = "An unknown id", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn events_of_many(
    State(state): State<AppState>,
    q: Result<Query<EventsQuery>, QueryRejection>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let Query(q) = q.map_err(query_error)?;
    let ids: Vec<&str> = q.ids.split(',').filter(|s| !s.is_empty()).collect();
    if ids.is_empty() || ids.len() > MAX_WATCHED_JOBS {
        return Err(ApiError::invalid(
            "ids",
            format!("give 1 to {MAX_WATCHED_JOBS} job ids, got {}", ids.len()),
        ));
    }
    let streams: Vec<_> = follow::watch_many(state, &ids)
        .await?
        .into_iter()
        .map(|(id, events)| events.map(move |ev| (id.clone(), ev)).boxed())
        .collect();
    let stream = futures::stream::select_all(streams).map(|(id, ev)| {
        let mut data = ev.data();
        data["id"] = serde_json::Value::from(id);
        Ok(Event::default()
            .event(ev.name())
            .json_data(data)
            .unwrap_or_default())
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

/// A window of a succeeded simulation's series, for plots: every sample of `[t0, t1]`, or
/// when there are more than about `points`, each bucket's first, last and per-column
/// minimum and maximum (so no peak is lost). Values as stored (SI units).
#[utoipa::path(get, path = "/v1/jobs/{id}/series", tag = "jobs",
    params(("id" = String, Path, description = "Job id"), SeriesQuery),
    responses((status = 200, description = "The window", body = SeriesWindow),
              (status = 400, description = "Unknown column, bad window or points", body = ErrorBody, content_type = "application/problem+json"),
              (status = 404, description = "Unknown id", body = ErrorBody, content_type = "application/problem+json"),
              (status = 409, description = "Not a succeeded simulation", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn series(
    State(state): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<SeriesQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q.map_err(query_error)?;
    Ok(Json(state.series_window(&id, &q).await?).into_response())
}

/// Cancel a queued or running job (a finished job is returned unchanged).
#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", tag = "jobs", params(("id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The job", body = JobView), (status = 401, description = "Missing or wrong bearer token", body = ErrorBody, content_type = "application/problem+json"),
              (status = 404, description = "Unknown id", body = ErrorBody, content_type = "application/problem+json")),
    security((), ("bearer" = [])))]
pub(crate) async fn cancel(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    Ok(Json(state.cancel(&id).await?).into_response())
}

fn json_text(s: String) -> Response {
    ([(header::CONTENT_TYPE, "application/json")], s).into_response()
}

/// Design one profile cycle from the closed forms (body: a design spec).
#[utoipa::path(post, path = "/v1/design", tag = "compute",
    request_body(content = Object, description = "A design spec", content_type = "application/json"),
    responses((status = 200, description = "The design: durations, cycle_time, shell_stop_time, displacement, ..."), (status = 400, description = "Invalid spec", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn design(State(state): State<AppState>, body: Bytes) -> ApiResult<Response> {
    Ok(json_text(state.design(body_text(&body)?).await?))
}

/// Linearize the smooth-sign model (body: a linearization spec).
#[utoipa::path(post, path = "/v1/linearize", tag = "compute",
    request_body(content = Object, description = "A linearization spec", content_type = "application/json"),
    responses((status = 200, description = "A, B, C, D, eigenvalues, controllability"), (status = 400, description = "Invalid spec", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn linearize(State(state): State<AppState>, body: Bytes) -> ApiResult<Response> {
    Ok(json_text(state.linearize(body_text(&body)?).await?))
}

/// Fetch the stored profile database for a database spec, or build it as a job (queued on the
/// worker pool, cancellable, with progress) and wait for it up to `?wait=SECONDS`.
#[utoipa::path(post, path = "/v1/databases", tag = "databases",
    params(("wait" = Option<f64>, Query, description = "Most seconds to wait for a build, 0..=300, default 30")),
    request_body(content = Object, description = "A database spec", content_type = "application/json"),
    responses((status = 200, description = "The database"), (status = 202, description = "Still building: the database job", body = JobView),
              (status = 400, description = "Invalid spec", body = ErrorBody, content_type = "application/problem+json"), (status = 409, description = "The build failed or was cancelled", body = ErrorBody, content_type = "application/problem+json"),
              (status = 401, description = "Missing or wrong bearer token", body = ErrorBody, content_type = "application/problem+json")),
    security((), ("bearer" = [])))]
pub(crate) async fn database(
    State(state): State<AppState>,
    q: Result<Query<DatabaseQuery>, QueryRejection>,
    body: Bytes,
) -> ApiResult<Response> {
    let Query(q) = q.map_err(query_error)?;
    let wait = crate::service::check_wait(q.wait.unwrap_or(30.0))?;
    match state.database(body_text(&body)?, wait).await? {
        DatabaseAnswer::Ready(body) => Ok(json_text(body)),
        DatabaseAnswer::Pending(job) => Ok((
            StatusCode::ACCEPTED,
            [(header::LOCATION, format!("/v1/jobs/{}", job.id))],
            Json(*job),
        )
            .into_response()),
    }
}

/// The singular path of earlier versions: the same operation as `POST /v1/databases`, kept
/// as an alias for one version (removed in the next).
#[utoipa::path(post, path = "/v1/database", tag = "databases",
    params(("wait" = Option<f64>, Query, description = "Most seconds to wait for a build, 0..=300, default 30")),
    request_body(content = Object, description = "A database spec", content_type = "application/json"),
    responses((status = 200, description = "The database"), (status = 202, description = "Still building: the database job", body = JobView)),
    security((), ("bearer" = [])))]
#[deprecated = "POST /v1/databases"]
pub(crate) async fn database_alias(
    state: State<AppState>,
    q: Result<Query<DatabaseQuery>, QueryRejection>,
    body: Bytes,
) -> ApiResult<Response> {
    database(state, q, body).await
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct DatabaseQuery {
    /// Most seconds to wait for a build, 0..=300 (default 30).
    wait: Option<f64>,
}

/// Stored profile databases.
#[utoipa::path(get, path = "/v1/databases", tag = "databases", responses((status = 200, description = "Keys, sources, row counts, creation times")))]
pub(crate) async fn list_databases(State(state): State<AppState>) -> ApiResult<Response> {
    Ok(Json(json!({ "databases": state.store.list_databases().await? })).into_response())
}

/// A stored profile database.
#[utoipa::path(get, path = "/v1/databases/{key}", tag = "databases", params(("key" = String, Path, description = "Database key")),
    responses((status = 200, description = "The database"), (status = 404, description = "Unknown key", body = ErrorBody, content_type = "application/problem+json")))]
pub(crate) async fn get_database(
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

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "operations", responses((status = 200, description = "ok")))]
pub(crate) async fn healthz() -> &'static str {
    "ok\n"
}

/// Readiness: the server is not shutting down, its last write was not refused for want of
/// space, and the database answers a read within [`READY_PING`]. The body says which.
#[utoipa::path(get, path = "/readyz", tag = "operations", responses((status = 200, description = "ready"), (status = 503, description = "not ready: shutting down, the store out of space, or the database unreachable")))]
pub(crate) async fn readyz(State(state): State<AppState>) -> Response {
    let not_ready = |why: &str| {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            format!("not ready: {why}\n"),
        )
            .into_response()
    };
    if state
        .shutting_down
        .load(std::sync::atomic::Ordering::Relaxed)
    {
        return not_ready("shutting down");
    }
    if state.store.health().full() {
        return not_ready("the store is out of space");
    }
    match tokio::time::timeout(READY_PING, state.store.ping()).await {
        Ok(true) => (StatusCode::OK, "ready\n").into_response(),
        _ => not_ready("the database does not answer"),
    }
}

/// Longest `/readyz` waits for the database's answer: a probe must answer within its own
/// timeout (Kubernetes' default is 1 s) even while the database hangs.
const READY_PING: std::time::Duration = std::time::Duration::from_millis(800);

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = "operations", responses((status = 200, description = "Jobs by state, queue depth, job durations, integration steps/s")))]
pub(crate) async fn metrics(State(state): State<AppState>) -> ApiResult<Response> {
    let counts = tokio::time::timeout(READY_PING, state.store.counts_by_state())
        .await
        .ok()
        .and_then(Result::ok);
    let running = state.running.lock().expect("running lock").len();
    let text = state.metrics.render(
        counts.as_deref(),
        state.store.health().full(),
        state.config.worker_count(),
        running,
        state.idle.count(),
    );
    Ok(([(header::CONTENT_TYPE, crate::metrics::CONTENT_TYPE)], text).into_response())
}
