//! The gRPC client side: connection with the bearer token, and the job commands.

use std::time::Duration;

use capsubot_proto::v1 as pb;
use capsubot_proto::v1::watch_job_response::Event;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use pb::simulation_service_client::SimulationServiceClient;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

use crate::error::status;
use crate::retry::{self, GaveUp, Policy, Safety};

/// Adds `authorization: Bearer <token>` to every call when a token is configured.
#[derive(Debug, Clone)]
pub struct Auth(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

pub type Client = SimulationServiceClient<InterceptedService<Channel, Auth>>;

/// Jobs per batch request: below the server's default max-batch-jobs (1000).
pub const BATCH: usize = 500;

/// A connected client, the address it talks to (for messages) and how it retries.
#[derive(Debug, Clone)]
pub struct Remote {
    pub client: Client,
    pub server: String,
    pub policy: Policy,
}

/// Where the remote commands go: the `--server`, `--token` and `--ca-cert` of the command line.
#[derive(Debug, Clone)]
pub struct Target {
    pub server: String,
    pub token: Option<String>,
    pub ca_cert: Option<std::path::PathBuf>,
    pub policy: Policy,
}

impl Target {
    pub async fn connect(&self) -> anyhow::Result<Remote> {
        connect(
            &self.server,
            self.token.as_deref(),
            self.ca_cert.as_deref(),
            self.policy,
        )
        .await
    }
}

/// Connects to `server` (`http://` or `https://`). Over TLS the server's certificate is
/// checked against the system's roots, and the PEM certificates of `ca_cert` beside them (a
/// private CA). A connection refused, reset or timed out is retried as the policy says.
pub async fn connect(
    server: &str,
    token: Option<&str>,
    ca_cert: Option<&std::path::Path>,
    policy: Policy,
) -> anyhow::Result<Remote> {
    let mut endpoint = Channel::from_shared(server.to_string())
        .map_err(|e| crate::error::bad(format!("--server {server}: {e}")))?
        .connect_timeout(Duration::from_secs(5));
    if server.starts_with("https://") {
        let mut tls = ClientTlsConfig::new().with_native_roots();
        if let Some(path) = ca_cert {
            let pem = std::fs::read(path)
                .map_err(|e| crate::error::bad(format!("--ca-cert {}: {e}", path.display())))?;
            tls = tls.ca_certificate(Certificate::from_pem(pem));
        }
        endpoint = endpoint
            .tls_config(tls)
            .map_err(|e| crate::error::bad(format!("--server {server}: {}", source_chain(&e))))?;
    } else if ca_cert.is_some() {
        return Err(crate::error::bad(format!(
            "--ca-cert is for an https:// server, not {server}"
        )));
    }
    let unreachable = |e: &tonic::transport::Error| {
        format!("cannot reach the server at {server}: {}", source_chain(e))
    };
    let connected = retry::retrying(
        &policy,
        |e| {
            retry::connect_failed_for_now(e).then(|| retry::Retryable {
                why: unreachable(e),
                server_delay: None,
            })
        },
        || endpoint.connect(),
    )
    .await;
    let channel = match connected {
        Ok(c) => c,
        Err(g) => match g.reason {
            Some(r) => anyhow::bail!("{}; {r}", unreachable(&g.status)),
            None => anyhow::bail!("{}", unreachable(&g.status)),
        },
    };
    let auth = match token {
        Some(t) => Some(
            format!("Bearer {t}")
                .parse()
                .map_err(|_| crate::error::bad("--token: not a valid header value"))?,
        ),
        None => None,
    };
    let client = SimulationServiceClient::with_interceptor(channel, Auth(auth))
        .max_decoding_message_size(512 * 1024 * 1024);
    Ok(Remote {
        client,
        server: server.to_string(),
        policy,
    })
}

fn source_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

impl Remote {
    /// The error of a call that gave up: its status as one line, and why it stopped waiting.
    fn failed(&self, g: GaveUp) -> anyhow::Error {
        let e = status(&self.server, g.status);
        match g.reason {
            Some(r) => anyhow::anyhow!("{e}; {r}"),
            None => e,
        }
    }

    /// Runs one unary call with the retry policy.
    async fn call<T, F, Fut>(&self, safety: Safety, f: F) -> anyhow::Result<T>
    where
        F: FnMut(Client) -> Fut,
        Fut: std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    {
        let mut f = f;
        retry::run(&self.policy, safety, |_| false, || f(self.client.clone()))
            .await
            .map(tonic::Response::into_inner)
            .map_err(|g| self.failed(g))
    }

    /// Submits jobs in batches of [`BATCH`] (one transaction each on the server), answering
    /// one result per job in order. A batch the queue refuses is retried; one larger than the
    /// server's queue limit (which could never fit) is split into batches of that size first.
    pub async fn submit_batch(
        &mut self,
        jobs: Vec<pb::BatchJob>,
    ) -> anyhow::Result<Vec<anyhow::Result<(pb::Job, bool)>>> {
        let mut out = Vec::with_capacity(jobs.len());
        let mut pending: std::collections::VecDeque<Vec<pb::BatchJob>> =
            jobs.chunks(BATCH).map(<[pb::BatchJob]>::to_vec).collect();
        while let Some(chunk) = pending.pop_front() {
            let n = chunk.len();
            let safety = if chunk.iter().all(|j| j.idempotency_key.is_some()) {
                Safety::Repeatable
            } else {
                Safety::RefusalsOnly
            };
            let never_fits = |s: &tonic::Status| queue_limit(s).is_some_and(|l| n as u64 > l);
            let answer = retry::run(&self.policy, safety, never_fits, || {
                let mut c = self.client.clone();
                let jobs = chunk.clone();
                async move { c.submit_jobs(pb::SubmitJobsRequest { jobs }).await }
            })
            .await;
            let r = match answer {
                Ok(r) => r.into_inner(),
                Err(g) => match queue_limit(&g.status) {
                    Some(limit) if n as u64 > limit => {
                        let size = usize::try_from(limit.max(1)).unwrap_or(1);
                        eprintln!(
                            "capsubot: a batch of {n} jobs cannot fit the server's queue limit of {limit}: sending it in batches of {size}"
                        );
                        for piece in chunk.chunks(size).rev() {
                            pending.push_front(piece.to_vec());
                        }
                        continue;
                    }
                    _ => return Err(self.failed(g)),
                },
            };
            if r.results.len() != n {
                anyhow::bail!("server answered {} results for {n} jobs", r.results.len());
            }
            for res in r.results {
                out.push(match res.result {
                    Some(pb::batch_result::Result::Job(j)) => j
                        .job
                        .map(|job| (job, j.existing))
                        .ok_or_else(|| anyhow::anyhow!("server sent no job")),
                    Some(pb::batch_result::Result::Error(e)) => Err(status(
                        &self.server,
                        tonic::Status::new(tonic::Code::from(e.code), e.message),
                    )),
                    None => Err(anyhow::anyhow!("server sent an empty result")),
                });
            }
        }
        Ok(out)
    }

    pub async fn job(&mut self, id: &str) -> anyhow::Result<pb::Job> {
        self.call(Safety::Repeatable, |mut c| {
            let id = id.to_string();
            async move { c.get_job(pb::GetJobRequest { id }).await }
        })
        .await?
        .job
        .ok_or_else(|| anyhow::anyhow!("server sent no job"))
    }

    /// The newest `page_size` jobs (in `state`, when given).
    pub async fn list(
        &mut self,
        state: Option<pb::JobState>,
        page_size: i32,
    ) -> anyhow::Result<Vec<pb::Job>> {
        let req = pb::ListJobsRequest {
            state: state.unwrap_or(pb::JobState::Unspecified) as i32,
            page_size,
            page_token: String::new(),
        };
        Ok(self
            .call(Safety::Repeatable, |mut c| {
                let req = req.clone();
                async move { c.list_jobs(req).await }
            })
            .await?
            .jobs)
    }

    pub async fn cancel(&mut self, id: &str) -> anyhow::Result<pb::Job> {
        self.call(Safety::Repeatable, |mut c| {
            let id = id.to_string();
            async move { c.cancel_job(pb::CancelJobRequest { id }).await }
        })
        .await?
        .job
        .ok_or_else(|| anyhow::anyhow!("server sent no job"))
    }

    pub async fn result(&mut self, id: &str, format: pb::ResultFormat) -> anyhow::Result<Vec<u8>> {
        Ok(self
            .call(Safety::Repeatable, |mut c| {
                let req = pb::GetResultRequest {
                    id: id.into(),
                    format: format as i32,
                };
                async move { c.get_result(req).await }
            })
            .await?
            .body)
    }

    /// Queues a fit (data inline) and returns its job.
    pub async fn submit_fit(&mut self, fit_json: String) -> anyhow::Result<pb::Job> {
        self.call(Safety::RefusalsOnly, |mut c| {
            let req = pb::SubmitFitRequest {
                fit_json: fit_json.clone(),
                ..Default::default()
            };
            async move { c.submit_fit(req).await }
        })
        .await?
        .job
        .ok_or_else(|| anyhow::anyhow!("the server answered SubmitFit without a job"))
    }

    pub async fn design(&mut self, spec_json: String) -> anyhow::Result<String> {
        Ok(self
            .call(Safety::Repeatable, |mut c| {
                let spec_json = spec_json.clone();
                async move { c.design(pb::DesignRequest { spec_json }).await }
            })
            .await?
            .result_json)
    }

    /// A database build is keyed by its spec on the server: repeating it joins the build.
    pub async fn database(&mut self, spec_json: String) -> anyhow::Result<String> {
        Ok(self
            .call(Safety::Repeatable, |mut c| {
                let spec_json = spec_json.clone();
                async move {
                    c.build_database(pb::BuildDatabaseRequest { spec_json })
                        .await
                }
            })
            .await?
            .database_json)
    }

    pub async fn linearize(&mut self, spec_json: String) -> anyhow::Result<String> {
        Ok(self
            .call(Safety::Repeatable, |mut c| {
                let spec_json = spec_json.clone();
                async move { c.linearize(pb::LinearizeRequest { spec_json }).await }
            })
            .await?
            .result_json)
    }

    /// Follows a job's WatchJob stream to its terminal event, moving `bar` along.
    /// Returns the final state and its error message ("" without one).
    pub async fn watch(
        &mut self,
        id: &str,
        bar: &ProgressBar,
    ) -> anyhow::Result<(pb::JobState, String)> {
        let mut stream = self
            .call(Safety::Repeatable, |mut c| {
                let id = id.to_string();
                async move { c.watch_job(pb::WatchJobRequest { id }).await }
            })
            .await?;
        while let Some(ev) = stream
            .message()
            .await
            .map_err(|s| status(&self.server, s))?
        {
            match ev.event {
                Some(Event::Snapshot(j)) => {
                    bar.set_message(format!("{} {}", j.state().name(), j.name))
                }
                Some(Event::Started(s)) => bar.set_message(format!("running on {}", s.worker)),
                Some(Event::Progress(p)) if p.fit.is_some() => {
                    let f = p.fit.unwrap_or_default();
                    bar.set_position((p.fraction * 1000.0).round() as u64);
                    bar.set_message(format!(
                        "iteration {}/{}  cost {:.4e} m^2  {} simulations",
                        f.iteration, f.max_iterations, f.cost, f.evaluations
                    ));
                }
                Some(Event::Progress(p)) => {
                    bar.set_position((p.fraction * 1000.0).round() as u64);
                    let err = p
                        .tracking_error
                        .map(|e| format!("  error {:+.3} mm", e * 1e3))
                        .unwrap_or_default();
                    bar.set_message(format!(
                        "t = {:.2} s  {:.2e} steps/s{err}",
                        p.simulated_time, p.steps_per_second
                    ));
                }
                Some(Event::Finished(f)) => {
                    let state = f.state();
                    if state == pb::JobState::Succeeded {
                        bar.set_position(1000);
                    }
                    let error = f.error.unwrap_or_default();
                    bar.finish_with_message(if error.is_empty() {
                        state.name().to_string()
                    } else {
                        format!("{}: {error}", state.name())
                    });
                    return Ok((state, error));
                }
                None => {}
            }
        }
        anyhow::bail!("the event stream of job {id} ended without a terminal event")
    }
}

/// The server's queue limit, from a queue-full refusal's `ErrorInfo` metadata.
fn queue_limit(s: &tonic::Status) -> Option<u64> {
    use tonic_types::StatusExt;
    let info = s.get_details_error_info()?;
    (info.domain == "capsubot" && info.reason == "QUEUE_FULL")
        .then(|| info.metadata.get("limit")?.parse().ok())
        .flatten()
}

/// A progress bar per job (hidden when stderr is not a terminal).
pub fn bar(multi: &MultiProgress, id: &str) -> ProgressBar {
    let b = multi.add(ProgressBar::new(1000));
    b.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {percent:>3}% {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    // UUIDv7 ids begin with the time: their tail tells jobs submitted together apart.
    let tail: String = id
        .chars()
        .rev()
        .take(12)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    b.set_prefix(tail);
    b
}
