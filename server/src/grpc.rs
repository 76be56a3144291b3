//! The gRPC `Simulation` service: the same operations as HTTP, specs and results as JSON text.

use std::pin::Pin;

use capsubot_proto::v1 as pb;
use futures::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use crate::error::ApiError;
use crate::hub::{self, JobEvent};
use crate::service::{AppState, BatchItem, JobView, ResultBody, ResultFormat, SubmitOptions};

#[derive(Debug, Clone)]
pub struct GrpcService {
    pub state: AppState,
}

fn job_pb(j: JobView) -> pb::Job {
    pb::Job {
        id: j.id,
        state: j.state.to_string(),
        spec_hash: j.spec_hash,
        name: j.name,
        priority: j.priority as i32,
        created_at: j.created_at,
        started_at: j.started_at.unwrap_or_default(),
        finished_at: j.finished_at.unwrap_or_default(),
        worker: j.worker.unwrap_or_default(),
        attempts: j.attempts as i32,
        error: j.error.unwrap_or_default(),
        ground_friction: j.ground_friction,
        inner_friction: j.inner_friction,
        summary_json: j.summary.map(|s| s.to_string()).unwrap_or_default(),
        max_attempts: j.max_attempts as i32,
        errors: j
            .errors
            .into_iter()
            .map(|e| pb::AttemptError {
                attempt: e.attempt as i32,
                at: e.at,
                worker: e.worker.unwrap_or_default(),
                error: e.error,
            })
            .collect(),
    }
}

fn item_error_pb(e: &ApiError) -> pb::ItemError {
    e.log();
    let (field, reason) = match e {
        ApiError::InvalidArgument { field, reason } => (field.clone(), reason.clone()),
        _ => Default::default(),
    };
    pb::ItemError {
        code: e.grpc_code() as i32,
        message: e.public_message(),
        field,
        reason,
    }
}

fn event_pb(ev: JobEvent) -> pb::JobEvent {
    use pb::job_event::Event;
    let event = match ev {
        JobEvent::Snapshot(j) => Event::Snapshot(job_pb(*j)),
        JobEvent::Started { worker, attempt } => Event::Started(pb::Started {
            worker,
            attempt: attempt as i32,
        }),
        JobEvent::Progress(p) => Event::Progress(pb::Progress {
            fraction: p.fraction,
            simulated_time: p.simulated_time,
            segment: p.segment.map_or(-1, |s| s as i32),
            tracking_error: p.tracking_error.unwrap_or(0.0),
            steps_per_second: p.steps_per_second,
            steps: p.steps,
        }),
        JobEvent::Finished {
            state,
            summary,
            error,
            ..
        } => Event::Finished(pb::Finished {
            state: state.to_string(),
            summary_json: summary.map(|s| s.to_string()).unwrap_or_default(),
            error: error.unwrap_or_default(),
        }),
    };
    pb::JobEvent { event: Some(event) }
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
        let ok = crate::service::bearer_matches(value, token);
        if ok {
            Ok(())
        } else {
            Err(ApiError::Unauthenticated.into())
        }
    }
}

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl pb::simulation_server::Simulation for GrpcService {
    async fn submit_job(
        &self,
        req: Request<pb::SubmitJobRequest>,
    ) -> Result<Response<pb::SubmitJobResponse>, Status> {
        self.authorize(&req)?;
        let r = req.into_inner();
        let key = (!r.idempotency_key.is_empty()).then_some(r.idempotency_key);
        let wait = crate::service::check_wait(r.wait_seconds)?;
        let (job, existing) = self
            .state
            .submit_and_wait(
                &r.spec_json,
                SubmitOptions {
                    priority: i64::from(r.priority),
                    idempotency_key: key,
                    dedupe: r.dedupe,
                },
                wait,
            )
            .await?;
        Ok(Response::new(pb::SubmitJobResponse {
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
                options: SubmitOptions {
                    priority: i64::from(j.priority),
                    idempotency_key: (!j.idempotency_key.is_empty()).then_some(j.idempotency_key),
                    dedupe: j.dedupe,
                },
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

    async fn get_job(&self, req: Request<pb::GetJobRequest>) -> Result<Response<pb::Job>, Status> {
        self.authorize_read(&req)?;
        Ok(Response::new(job_pb(
            self.state.job_view(&req.into_inner().id).await?,
        )))
    }

    async fn list_jobs(
        &self,
        req: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsResponse>, Status> {
        self.authorize_read(&req)?;
        let r = req.into_inner();
        let state = (!r.state.is_empty()).then_some(r.state);
        let limit = (r.limit != 0).then_some(i64::from(r.limit));
        let cursor = (!r.page_token.is_empty()).then_some(r.page_token);
        let page = self
            .state
            .list(state.as_deref(), limit, cursor.as_deref())
            .await?;
        Ok(Response::new(pb::ListJobsResponse {
            jobs: page.jobs.into_iter().map(job_pb).collect(),
            next_page_token: page.next_cursor.unwrap_or_default(),
        }))
    }

    async fn cancel_job(
        &self,
        req: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        self.authorize(&req)?;
        Ok(Response::new(job_pb(
            self.state.cancel(&req.into_inner().id).await?,
        )))
    }

    type WatchJobStream = EventStream;

    async fn watch_job(
        &self,
        req: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        self.authorize_read(&req)?;
        let id = req.into_inner().id;
        let stream = hub::watch(self.state.clone(), id)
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
        let format = ResultFormat::parse(Some(&r.format))?;
        let (content_type, body) = match self.state.result_body(&r.id, format).await? {
            ResultBody::Json(bytes) => ("application/json", bytes),
            ResultBody::Csv(chunks) => ("text/csv", chunks.flatten().collect()),
        };
        Ok(Response::new(pb::GetResultResponse {
            content_type: content_type.into(),
            body,
        }))
    }

    async fn design(
        &self,
        req: Request<pb::JsonRequest>,
    ) -> Result<Response<pb::JsonResponse>, Status> {
        self.authorize_read(&req)?;
        Ok(Response::new(pb::JsonResponse {
            json: self.state.design(&req.into_inner().json).await?,
        }))
    }

    async fn build_database(
        &self,
        req: Request<pb::JsonRequest>,
    ) -> Result<Response<pb::JsonResponse>, Status> {
        self.authorize(&req)?;
        let answer = self
            .state
            .database(&req.into_inner().json, std::time::Duration::from_secs(30))
            .await?;
        match answer {
            crate::service::DatabaseAnswer::Ready(json) => {
                Ok(Response::new(pb::JsonResponse { json }))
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
        req: Request<pb::JsonRequest>,
    ) -> Result<Response<pb::JsonResponse>, Status> {
        self.authorize_read(&req)?;
        Ok(Response::new(pb::JsonResponse {
            json: self.state.linearize(&req.into_inner().json).await?,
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
