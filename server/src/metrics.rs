//! Prometheus metrics (the prometheus-client crate), rendered in the OpenMetrics text format
//! on /metrics. Names follow the Prometheus conventions: the `capsubot_` prefix, base units
//! in the name (`_seconds`), `_total` on counters; rates (steps per second, requests per
//! second) are `rate()` of the counters, not gauges.

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::{Family, MetricConstructor};
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::{Registry, Unit};

use crate::job::JobState;

/// Upper bounds [s] of the job-duration histogram buckets.
const JOB_BUCKETS: [f64; 10] = [0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 60.0, 300.0, 1800.0];
/// Upper bounds [s] of the request-duration histogram buckets.
const REQUEST_BUCKETS: [f64; 10] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.5, 2.5,
];

/// The media type of the exposition.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StateLabel {
    state: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct OutcomeLabel {
    /// succeeded, failed, cancelled, retried, requeued or lease_lost.
    outcome: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct HttpLabels {
    /// The route as declared (`/v1/jobs/{id}`), so that ids do not make new series.
    route: String,
    method: String,
    status: u16,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct HttpRouteLabels {
    route: String,
    method: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct GrpcLabels {
    /// The full method, `/capsubot.v1.SimulationService/SubmitJob`.
    method: String,
    /// The gRPC status code name (`OK`, `INVALID_ARGUMENT`, ...).
    code: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct GrpcMethodLabel {
    method: String,
}

/// Makes histograms with one set of buckets (a `Family` needs a constructor).
#[derive(Clone)]
struct Buckets(&'static [f64]);

impl MetricConstructor<Histogram> for Buckets {
    fn new_metric(&self) -> Histogram {
        Histogram::new(self.0.iter().copied())
    }
}

pub struct Metrics {
    registry: Registry,
    pub submitted: Counter,
    pub deduplicated: Counter,
    pub handed_over: Counter,
    pub claim_statements: Counter,
    pub jobs_claimed: Counter,
    pub rejected_queue_full: Counter,
    pub rejected_limits: Counter,
    pub databases_built: Counter,
    pub databases_reused: Counter,
    pub steps: Counter,
    pub connections_open: Gauge,
    pub connections_refused: Counter,
    pub connections_refused_per_client: Counter,
    pub connections_timed_out: Counter,
    jobs: Family<StateLabel, Gauge>,
    queue_depth: Gauge,
    store_up: Gauge,
    store_full: Gauge,
    workers: Gauge,
    workers_parked: Gauge,
    running_here: Gauge,
    job_duration: Family<OutcomeLabel, Histogram, Buckets>,
    http_requests: Family<HttpLabels, Counter>,
    http_duration: Family<HttpRouteLabels, Histogram, Buckets>,
    grpc_requests: Family<GrpcLabels, Counter>,
    grpc_duration: Family<GrpcMethodLabel, Histogram, Buckets>,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").finish_non_exhaustive()
    }
}

impl Default for Metrics {
    fn default() -> Metrics {
        let mut registry = Registry::with_prefix("capsubot");
        let counter = |registry: &mut Registry, name: &str, help: &str| {
            let c = Counter::default();
            registry.register(name, help, c.clone());
            c
        };
        let gauge = |registry: &mut Registry, name: &str, help: &str| {
            let g = Gauge::default();
            registry.register(name, help, g.clone());
            g
        };
        let r = &mut registry;
        r.register(
            "build",
            "The release version and the engine revision (capsubot_sim::ENGINE_REVISION: bumped whenever a result's bytes change) of this server",
            prometheus_client::metrics::info::Info::new(vec![
                ("version", capsubot_sim::ENGINE_VERSION.to_string()),
                ("revision", capsubot_sim::ENGINE_REVISION.to_string()),
            ]),
        );
        let submitted = counter(r, "jobs_submitted", "Jobs accepted");
        let deduplicated = counter(
            r,
            "jobs_deduplicated",
            "Submissions answered with an existing job",
        );
        let handed_over = counter(
            r,
            "jobs_handed_over",
            "Submissions handed straight to an idle worker of this server (inserted running, not claimed)",
        );
        let claim_statements = counter(
            r,
            "claim_statements",
            "Claim statements this server's workers made (one serves every worker that asked at once)",
        );
        let jobs_claimed = counter(
            r,
            "jobs_claimed",
            "Jobs this server's workers claimed from the queue (not counting hand-overs)",
        );
        let rejected_queue_full = counter(
            r,
            "jobs_rejected_queue_full",
            "Submissions refused because the queue was full",
        );
        let rejected_limits = counter(
            r,
            "jobs_rejected_limits",
            "Submissions refused at the door by an estimate (steps, result bytes, database rows)",
        );
        let databases_built = counter(r, "databases_built", "Profile databases built");
        let databases_reused = counter(
            r,
            "databases_reused",
            "Profile databases taken from the store",
        );
        let steps = counter(
            r,
            "integration_steps",
            "Integration steps of finished runs (rate() is steps per second)",
        );
        let connections_open = gauge(r, "connections_open", "Open client connections");
        let connections_refused = counter(
            r,
            "connections_refused",
            "Connections closed at once because max-connections were open",
        );
        let connections_refused_per_client = counter(
            r,
            "connections_refused_per_client",
            "Connections closed at once because their client address had max-connections-per-client open",
        );
        let connections_timed_out = counter(
            r,
            "connections_timed_out",
            "Connections closed by the header or idle timeout",
        );
        let jobs = Family::<StateLabel, Gauge>::default();
        r.register("jobs", "Jobs in the store by state", jobs.clone());
        let queue_depth = gauge(r, "queue_depth", "Queued jobs");
        let store_up = gauge(
            r,
            "store_up",
            "1 when the database answered this scrape's count of jobs, 0 when it did not (the job gauges then keep their last values)",
        );
        let store_full = gauge(
            r,
            "store_full",
            "1 while the store refuses writes for want of space (the last write failed with a full disk)",
        );
        let workers = gauge(r, "workers", "Simulation workers of this server");
        let workers_parked = gauge(
            r,
            "workers_parked",
            "Idle workers of this server waiting for a job to be handed to them",
        );
        let running_here = gauge(r, "jobs_running_here", "Jobs this server is running");
        let job_duration = Family::new_with_constructor(Buckets(&JOB_BUCKETS));
        r.register_with_unit(
            "job_duration",
            "Wall time of job runs, by outcome",
            Unit::Seconds,
            job_duration.clone(),
        );
        let http_requests = Family::<HttpLabels, Counter>::default();
        r.register(
            "http_requests",
            "HTTP requests by route, method and status",
            http_requests.clone(),
        );
        let http_duration = Family::new_with_constructor(Buckets(&REQUEST_BUCKETS));
        r.register_with_unit(
            "http_request_duration",
            "Time to the response head of HTTP requests, by route and method",
            Unit::Seconds,
            http_duration.clone(),
        );
        let grpc_requests = Family::<GrpcLabels, Counter>::default();
        r.register(
            "grpc_requests",
            "gRPC calls by method and status code (of the response head: a stream that fails later counts as OK)",
            grpc_requests.clone(),
        );
        let grpc_duration = Family::new_with_constructor(Buckets(&REQUEST_BUCKETS));
        r.register_with_unit(
            "grpc_request_duration",
            "Time to the response head of gRPC calls, by method",
            Unit::Seconds,
            grpc_duration.clone(),
        );
        Metrics {
            registry,
            submitted,
            deduplicated,
            handed_over,
            claim_statements,
            jobs_claimed,
            rejected_queue_full,
            rejected_limits,
            databases_built,
            databases_reused,
            steps,
            connections_open,
            connections_refused,
            connections_refused_per_client,
            connections_timed_out,
            jobs,
            queue_depth,
            store_up,
            store_full,
            workers,
            workers_parked,
            running_here,
            job_duration,
            http_requests,
            http_duration,
            grpc_requests,
            grpc_duration,
        }
    }
}

impl Metrics {
    /// Records a finished run: its outcome, wall time [s] and integration steps.
    pub fn job_finished(&self, outcome: &'static str, seconds: f64, steps: u64) {
        self.steps.inc_by(steps);
        self.job_duration
            .get_or_create(&OutcomeLabel { outcome })
            .observe(seconds);
    }

    /// Records an HTTP request: the declared route (or `unmatched`), method, status and the
    /// time to the response head.
    pub fn http_request(&self, route: &str, method: &str, status: u16, elapsed: Duration) {
        self.http_requests
            .get_or_create(&HttpLabels {
                route: route.to_string(),
                method: method.to_string(),
                status,
            })
            .inc();
        self.http_duration
            .get_or_create(&HttpRouteLabels {
                route: route.to_string(),
                method: method.to_string(),
            })
            .observe(elapsed.as_secs_f64());
    }

    /// Records a gRPC call: its full method, status code and the time to the response head.
    pub fn grpc_request(&self, method: &str, code: tonic::Code, elapsed: Duration) {
        self.grpc_requests
            .get_or_create(&GrpcLabels {
                method: method.to_string(),
                code: code_name(code),
            })
            .inc();
        self.grpc_duration
            .get_or_create(&GrpcMethodLabel {
                method: method.to_string(),
            })
            .observe(elapsed.as_secs_f64());
    }

    /// The exposition; `states` are the job counts by state.
    /// The exposition. `states` is None when the database did not answer: the job gauges
    /// keep their last values and `capsubot_store_up` says 0, so a scrape during an outage
    /// is answered from memory at once.
    pub fn render(
        &self,
        states: Option<&[(JobState, i64)]>,
        store_full: bool,
        workers: usize,
        running_here: usize,
        parked: usize,
    ) -> String {
        self.store_up.set(i64::from(states.is_some()));
        self.store_full.set(i64::from(store_full));
        for st in JobState::ALL {
            let Some(states) = states else { break };
            let n = states.iter().find(|(k, _)| *k == st).map_or(0, |(_, n)| *n);
            self.jobs
                .get_or_create(&StateLabel { state: st.as_str() })
                .set(n);
            if st == JobState::Queued {
                self.queue_depth.set(n);
            }
        }
        self.workers.set(i64::try_from(workers).unwrap_or(i64::MAX));
        self.running_here
            .set(i64::try_from(running_here).unwrap_or(i64::MAX));
        self.workers_parked
            .set(i64::try_from(parked).unwrap_or(i64::MAX));
        let mut text = String::new();
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut text, &self.registry);
        text
    }
}

/// The canonical name of a gRPC status code, as in the gRPC specification.
fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code;
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}
