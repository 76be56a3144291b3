//! The gRPC `SimulationService`: the same operations as HTTP, typed. The job spec arrives as
//! JSON text (the HTTP body); everything answered is a message of capsubot.v1, built here
//! from the service's views.

use std::pin::Pin;

use capsubot_proto::convert::timestamp;
use capsubot_proto::v1 as pb;
use capsubot_sim::fit::FitSummary;
use capsubot_sim::result::{Series, Summary};
use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use crate::error::ApiError;
use crate::follow;
use crate::hub::JobEvent;
use crate::job::{JobKind, JobState};
use crate::service::{BatchItem, ResultBody, ResultFormat, ResultParts, SubmitOptions};
use crate::state::AppState;
use crate::view::JobView;

/// Rows per `SeriesChunk` by default, and at most: 32768 rows of twelve columns are 3.1 MB,
/// under the 4 MiB a gRPC client takes in one message by default.
const CHUNK_ROWS: u32 = 4096;
const MAX_CHUNK_ROWS: u32 = 32_768;

#[derive(Debug, Clone)]
pub struct GrpcService {
    pub state: AppState,
}

fn state_pb(s: JobState) -> pb::JobState {
    match s {
        JobState::Queued => pb::JobState::Queued,
        JobState::Running => pb::JobState::Running,
        JobState::Succeeded => pb::JobState::Succeeded,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
    }
}

/// A job's or a finished event's summary: a simulation's, a fit's, or a database build's
/// key and rows.
enum SummaryPb {
    Simulation(Box<pb::Summary>),
    Fit(pb::FitSummary),
    Database(pb::DatabaseSummary),
}

/// The summary, typed by its shape (a finished event from another replica carries no kind).
fn summary_pb(v: Option<serde_json::Value>) -> Option<SummaryPb> {
    let v = v?;
    if v.get("residual_rms").is_some()
        && let Ok(f) = serde_json::from_value::<FitSummary>(v.clone())
    {
        return Some(SummaryPb::Fit(pb::FitSummary {
            estimates: f
                .parameters
                .iter()
                .map(|(path, &value)| pb::ParameterEstimate {
                    path: path.clone(),
                    value,
                    standard_error: f.standard_errors.get(path).copied().flatten(),
                })
                .collect(),
            residual_rms: f.residual_rms,
            evaluations: f.evaluations,
            iterations: f.iterations,
            converged: f.converged,
            message: f.message,
            warnings: f.warnings,
        }));
    }
    if let Ok(s) = serde_json::from_value::<Summary>(v.clone()) {
        return Some(SummaryPb::Simulation(Box::new(pb::Summary::from(&s))));
    }
    Some(SummaryPb::Database(pb::DatabaseSummary {
        key: v["key"].as_str()?.to_string(),
        rows: v["rows"].as_u64()?,
    }))
}

fn job_pb(j: JobView) -> pb::Job {
    use pb::job::Summary as S;
    pb::Job {
        id: j.id,
        state: state_pb(j.state) as i32,
        spec_hash: j.spec_hash,
        name: j.name,
        priority: j.priority as i32,
        create_time: timestamp(&j.created_at),
        start_time: j.started_at.as_deref().and_then(timestamp),
        finish_time: j.finished_at.as_deref().and_then(timestamp),
        worker: j.worker,
        attempts: j.attempts as i32,
        max_attempts: j.max_attempts as i32,
        error: j.error,
        errors: j
            .errors
            .into_iter()
            .map(|e| pb::AttemptError {
                attempt: e.attempt as i32,
                time: timestamp(&e.at),
                worker: e.worker,
                error: e.error,
            })
            .collect(),
        ground_friction: j.ground_friction,
        inner_friction: j.inner_friction,
        kind: match j.kind {
            JobKind::Simulation => pb::JobKind::Simulation,
            JobKind::Database => pb::JobKind::Database,
            JobKind::Fit => pb::JobKind::Fit,
        } as i32,
        summary: summary_pb(j.summary).map(|s| match s {
            SummaryPb::Simulation(s) => S::SimulationSummary(*s),
            SummaryPb::Fit(f) => S::FitSummary(f),
            SummaryPb::Database(d) => S::DatabaseSummary(d),
        }),
        engine: j.engine.map(|e| pb::Engine {
            revision: e.revision,
            version: e.version,
        }),
    }
}

fn item_error_pb(e: &ApiError) -> pb::ItemError {
    e.log();
    let (field, reason) = match e {
        ApiError::InvalidArgument { field, reason } => (Some(field.clone()), Some(reason.clone())),
        _ => (None, None),
    };
    pb::ItemError {
        code: e.grpc_code() as i32,
        message: e.public_message(),
        field,
        reason,
    }
}

fn event_pb(ev: JobEvent) -> pb::WatchJobResponse {
    use pb::watch_job_response::Event;
    let event = match ev {
        JobEvent::Snapshot(j) => Event::Snapshot(job_pb(*j)),
        JobEvent::Started { worker, attempt } => Event::Started(pb::Started {
            worker,
            attempt: attempt as i32,
        }),
        JobEvent::Progress(p) => Event::Progress(pb::Progress {
            fraction: p.fraction,
            simulated_time: p.simulated_time,
            segment: p.segment.map(|s| s as u32),
            tracking_error: p.tracking_error,
            steps_per_second: p.steps_per_second,
            steps: p.steps,
            fit: p.fit.map(|f| pb::FitIteration {
                iteration: f.iteration,
                max_iterations: f.max_iterations,
                cost: f.cost,
                evaluations: f.evaluations,
            }),
        }),
        JobEvent::Finished {
            state,
            summary,
            error,
            ..
        } => Event::Finished(pb::Finished {
            state: state_pb(state) as i32,
            error,
            summary: summary_pb(summary).map(|s| match s {
                SummaryPb::Simulation(s) => pb::finished::Summary::SimulationSummary(*s),
                SummaryPb::Fit(f) => pb::finished::Summary::FitSummary(f),
                SummaryPb::Database(d) => pb::finished::Summary::DatabaseSummary(d),
            }),
        }),
    };
    pb::WatchJobResponse { event: Some(event) }
}

/// The typed result: the header, then the series `chunk_rows` samples at a time.
fn result_messages(
    parts: ResultParts,
    chunk_rows: usize,
) -> impl Iterator<Item = pb::StreamResultResponse> {
    use pb::stream_result_response::Part;
    let ResultParts {
        records: r,
        columns,
        rows,
        blob,
        held,
    } = parts;
    let header = pb::ResultHeader {
        spec_hash: r.spec_hash,
        summary: Some(pb::Summary::from(&r.summary)),
        cycles: r.cycles.iter().map(pb::Cycle::from).collect(),
        segments: r.segments.iter().map(pb::Segment::from).collect(),
        events: r.events.iter().map(pb::Event::from).collect(),
        warnings: r.warnings,
        columns: columns
            .iter()
            .map(|name| pb::Column {
                name: name.clone(),
                unit: Series::unit(name).unwrap_or_default().to_string(),
            })
            .collect(),
        rows: rows as u64,
    };
    let n_columns = columns.len();
    let chunks = (0..rows).step_by(chunk_rows).map(move |first| {
        let _ = &held;
        let last = (first + chunk_rows).min(rows);
        let columns = (0..n_columns)
            .map(|c| pb::ColumnValues {
                values: blob[(c * rows + first) * 8..(c * rows + last) * 8]
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
                    .collect(),
            })
            .collect();
        pb::StreamResultResponse {
            part: Some(Part::Chunk(pb::SeriesChunk {
                first_row: first as u64,
                columns,
            })),
        }
    });
    std::iter::once(pb::StreamResultResponse {
        part: Some(Part::Header(header)),
    })
    .chain(chunks)
}

impl GrpcService {
    /// With --auth-reads every call needs the token, as mutations always do.
    fn authorize_read<T>(&self, req: &Request<T>) -> Result<(), Status> {
        if self.state.config.auth_reads {
            self.authorize(req)
        } else {
            Ok(())
        }
    }

    /// Mutating calls need `authorization: Bearer <token>` metadata when a token is set.
    fn authorize<T>(&self, req: &Request<T>) -> Result<(), Status> {
        let Some(token) = &self.state.config.auth_token else {
            return Ok(());
        };
        let value = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        let ok = crate::auth::bearer_matches(value, token);
        if ok {
            Ok(())
        } else {
            Err(ApiError::Unauthenticated.into())
        }
    }
}

type Streamed<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// An absent or empty idempotency key is no key.
/// A request's submission options; an empty idempotency key is none.
fn options(priority: i32, key: Option<String>, dedupe: bool) -> SubmitOptions {
    SubmitOptions {
        priority: i64::from(priority),
        idempotency_key: key.filter(|k| !k.is_empty()),
        dedupe,
    }
}

#[tonic::async_trait]
impl pb::simulation_service_server::SimulationService for GrpcService {
    async fn submit_job(
        &self,
        req: Request<pb::SubmitJobRequest>,
    ) -> Result<Response<pb::SubmitJobResponse>, Status> {
        self.authorize(&req)?;
        let r = req.into_inner();
        let wait = crate::service::check_wait(r.wait_seconds)?;
        let (job, existing) = self
            .state
            .submit_and_wait(
                &r.spec_json,
                options(r.priority, r.idempotency_key, r.dedupe),
                wait,
            )
            .await?;
        Ok(Response::new(pb::SubmitJobResponse {
            job: Some(job_pb(job)),
            existing,
        }))
    }

    async fn submit_fit(
        &self,
        req: Request<pb::SubmitFitRequest>,
    ) -> Result<Response<pb::SubmitFitResponse>, Status> {
        self.authorize(&req)?;
        let r = req.into_inner();
        let wait = crate::service::check_wait(r.wait_seconds)?;
        let (job, existing) = self
            .state
            .submit_fit(
                &r.fit_json,
                options(r.priority, r.idempotency_key, r.dedupe),
                wait,
            )
            .await?;
        Ok(Response::new(pb::SubmitFitResponse {
            job: Some(job_pb(job)),
            existing,
        }))
    }

    async fn submit_jobs(
        &self,
        req: Request<pb::SubmitJobsRequest>,
    ) -> Result<Response<pb::SubmitJobsResponse>, Status> {
        self.authorize(&req)?;
        let items = req
            .into_inner()
            .jobs
            .into_iter()
            .map(|j| BatchItem {
                spec: j.spec_json,
                options: options(j.priority, j.idempotency_key, j.dedupe),
            })
            .collect();
        let results = self
            .state
            .submit_batch(items)
            .await?
            .into_iter()
            .map(|a| pb::BatchResult {
                result: Some(match a {
                    Ok((job, existing)) => pb::batch_result::Result::Job(pb::SubmitJobResponse {
                        job: Some(job_pb(job)),
                        existing,
                    }),
                    Err(e) => pb::batch_result::Result::Error(item_error_pb(&e)),
                }),
            })
            .collect();
        Ok(Response::new(pb::SubmitJobsResponse { results }))
    }

    async fn get_job(
        &self,
        req: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::GetJobResponse>, Status> {
        self.authorize_read(&req)?;
        let job = self.state.job_view(&req.into_inner().id).await?;
        Ok(Response::new(pb::GetJobResponse {
            job: Some(job_pb(job)),
        }))
    }

    async fn list_jobs(
        &self,
        req: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsResponse>, Status> {
        self.authorize_read(&req)?;
        let r = req.into_inner();
        let state = match pb::JobState::try_from(r.state) {
            Ok(pb::JobState::Unspecified) => None,
            Ok(s) => Some(s.name()),
            Err(_) => {
                return Err(
                    ApiError::invalid("state", format!("unknown JobState {}", r.state)).into(),
                );
            }
        };
        if !(0..=500).contains(&r.page_size) {
            return Err(ApiError::invalid(
                "page_size",
                format!(
                    "must be within 0..=500 (0: the default, 50), got {}",
                    r.page_size
                ),
            )
            .into());
        }
        let limit = (r.page_size != 0).then_some(i64::from(r.page_size));
        let cursor = (!r.page_token.is_empty()).then_some(r.page_token);
        let page = self.state.list(state, limit, cursor.as_deref()).await?;
        Ok(Response::new(pb::ListJobsResponse {
            jobs: page.jobs.into_iter().map(job_pb).collect(),
            next_page_token: page.next_cursor.unwrap_or_default(),
        }))
    }

    async fn cancel_job(
        &self,
        req: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::CancelJobResponse>, Status> {
        self.authorize(&req)?;
        let job = self.state.cancel(&req.into_inner().id).await?;
        Ok(Response::new(pb::CancelJobResponse {
            job: Some(job_pb(job)),
        }))
    }

    type WatchJobStream = Streamed<pb::WatchJobResponse>;

    async fn watch_job(
        &self,
        req: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        self.authorize_read(&req)?;
        let id = req.into_inner().id;
        let stream = follow::watch(self.state.clone(), id)
            .await?
            .map(|ev| Ok(event_pb(ev)));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn get_result(
        &self,
        req: Request<pb::GetResultRequest>,
    ) -> Result<Response<pb::GetResultResponse>, Status> {
        self.authorize_read(&req)?;
        let r = req.into_inner();
        let format = match pb::ResultFormat::try_from(r.format) {
            Ok(pb::ResultFormat::Unspecified | pb::ResultFormat::Json) => ResultFormat::Json,
            Ok(pb::ResultFormat::Csv) => ResultFormat::Csv,
            Err(_) => {
                return Err(ApiError::invalid(
                    "format",
                    format!("unknown ResultFormat {}", r.format),
                )
                .into());
            }
        };
        let (content_type, body) = match self.state.result_body(&r.id, format).await? {
            ResultBody::Json(bytes) => ("application/json", bytes),
            ResultBody::Csv(chunks) => (
                "text/csv",
                futures::TryStreamExt::try_collect::<Vec<Vec<u8>>>(chunks)
                    .await?
                    .into_iter()
                    .flatten()
                    .collect(),
            ),
        };
        Ok(Response::new(pb::GetResultResponse {
            content_type: content_type.into(),
            body,
        }))
    }

    type StreamResultStream = Streamed<pb::StreamResultResponse>;

    async fn stream_result(
        &self,
        req: Request<pb::StreamResultRequest>,
    ) -> Result<Response<Self::StreamResultStream>, Status> {
        self.authorize_read(&req)?;
        let r = req.into_inner();
        let chunk_rows = match r.chunk_rows {
            0 => CHUNK_ROWS,
            n if n <= MAX_CHUNK_ROWS => n,
            n => {
                return Err(ApiError::invalid(
                    "chunk_rows",
                    format!("must be within 0..={MAX_CHUNK_ROWS} (0: the default, {CHUNK_ROWS}), got {n}"),
                )
                .into());
            }
        };
        let parts = self.state.result_parts(&r.id).await?;
        let messages = result_messages(parts, chunk_rows as usize).map(Ok);
        Ok(Response::new(Box::pin(futures::stream::iter(messages))))
    }

    async fn design(
        &self,
        req: Request<pb::DesignRequest>,
    ) -> Result<Response<pb::DesignResponse>, Status> {
        self.authorize_read(&req)?;
        Ok(Response::new(pb::DesignResponse {
            result_json: self.state.design(&req.into_inner().spec_json).await?,
        }))
    }

    async fn build_database(
        &self,
        req: Request<pb::BuildDatabaseRequest>,
    ) -> Result<Response<pb::BuildDatabaseResponse>, Status> {
        self.authorize(&req)?;
        let answer = self
            .state
            .database(
                &req.into_inner().spec_json,
                std::time::Duration::from_secs(30),
            )
            .await?;
        match answer {
            crate::service::DatabaseAnswer::Ready(database_json) => {
                Ok(Response::new(pb::BuildDatabaseResponse { database_json }))
            }
            crate::service::DatabaseAnswer::Pending(job) => {
                Err(Status::deadline_exceeded(format!(
                    "database job {} is still {} after 30 s; follow it with WatchJob and fetch it with GetResult",
                    job.id, job.state
                )))
            }
        }
    }

    async fn linearize(
        &self,
        req: Request<pb::LinearizeRequest>,
    ) -> Result<Response<pb::LinearizeResponse>, Status> {
        self.authorize_read(&req)?;
        Ok(Response::new(pb::LinearizeResponse {
            result_json: self.state.linearize(&req.into_inner().spec_json).await?,
        }))
    }
}

/// Counts a call under its full method and the status code of its response head (a unary
/// error is a trailers-only response, its `grpc-status` in the head; absent there, the call
/// went on as OK).
pub(crate) async fn count_call(
    axum::extract::State(state): axum::extract::State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let method = req.uri().path().to_string();
    let start = std::time::Instant::now();
    let resp = next.run(req).await;
    let code = resp
        .headers()
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<i32>().ok())
        .map_or(tonic::Code::Ok, tonic::Code::from_i32);
    state.metrics.grpc_request(&method, code, start.elapsed());
    resp
}

/// With --auth-reads, server reflection (which describes the whole API) needs the token as
/// `/openapi.json` does; health checking stays open, like `/healthz`.
pub(crate) async fn guard_reflection(
    axum::extract::State(state): axum::extract::State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    if state.config.auth_reads
        && req.uri().path().starts_with("/grpc.reflection.")
        && let Some(token) = &state.config.auth_token
    {
        let value = req
            .headers()
            .get(axum::http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        if !crate::auth::bearer_matches(value, token) {
            let status: Status = ApiError::Unauthenticated.into();
            return status.into_http();
        }
    }
    next.run(req).await
}
