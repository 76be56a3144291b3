//! Server configuration: flags with environment variables, defaults that start a working
//! service with no arguments.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;

/// capsubot-server: HTTP/JSON and gRPC on one port, jobs queued in SQLite.
#[derive(Debug, Clone, Parser)]
#[command(
    name = "capsubot-server",
    version,
    about,
    args_override_self = true,
    after_help = "`capsubot-server healthcheck [--listen ADDR]` probes a running server's /healthz \
                  (exit 0 when healthy): the container's HEALTHCHECK."
)]
pub struct Config {
    /// Address to listen on (HTTP/1.1, h2c and gRPC on the same port). Port 0 picks a free one.
    #[arg(long, env = "CAPSUBOT_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Database URL: `sqlite://FILE` (created if missing; the embedded default) or
    /// `postgres://USER@HOST/DB` (several replicas sharing one queue).
    #[arg(
        long,
        env = "CAPSUBOT_DATABASE",
        default_value = "sqlite://capsubot.db"
    )]
    pub database: String,
    /// What this replica does: `all` (APIs, dashboard and jobs), `api` (APIs and dashboard,
    /// runs no jobs) or `worker` (runs jobs; serves only /healthz, /readyz and /metrics).
    #[arg(long, env = "CAPSUBOT_ROLE", value_enum, default_value_t = Role::All)]
    pub role: Role,
    /// Most PostgreSQL connections of this replica.
    #[arg(long, env = "CAPSUBOT_DATABASE_CONNECTIONS", default_value_t = 10)]
    pub database_connections: u32,
    /// Longest wait for a PostgreSQL connection from the pool [s]: while the database is
    /// down a request answers 503 / UNAVAILABLE (with Retry-After) after this long instead
    /// of hanging.
    #[arg(
        long,
        env = "CAPSUBOT_DATABASE_ACQUIRE_TIMEOUT_SECONDS",
        default_value_t = 1.0
    )]
    pub database_acquire_timeout_seconds: f64,
    /// Longest PostgreSQL statement [s]; 0 = no limit.
    #[arg(
        long,
        env = "CAPSUBOT_STATEMENT_TIMEOUT_SECONDS",
        default_value_t = 30.0
    )]
    pub statement_timeout_seconds: f64,
    /// Simulation workers. Default: the number of available cores.
    #[arg(long, env = "CAPSUBOT_WORKERS")]
    pub workers: Option<usize>,
    /// Most queued jobs; further submissions get 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "CAPSUBOT_QUEUE_LIMIT", default_value_t = 1000)]
    pub queue_limit: u64,
    /// Most jobs in one batch submission (`POST /v1/jobs:batch`, gRPC `SubmitJobs`); the
    /// request body limit applies too.
    #[arg(long, env = "CAPSUBOT_MAX_BATCH_JOBS", default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub max_batch_jobs: u64,
    /// Most integration steps one job may take (estimated before running, enforced while running).
    #[arg(long, env = "CAPSUBOT_MAX_STEPS", default_value_t = 50_000_000)]
    pub max_steps: u64,
    /// Largest result one job may produce [bytes of the served JSON document]: estimated at
    /// submission (samples x columns, cycle records), enforced while running. Default 256 MiB.
    #[arg(long, env = "CAPSUBOT_MAX_RESULT_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_result_bytes: u64,
    /// Memory the reads of stored results may hold at once [bytes]: each whole result, CSV
    /// download, plot window or dashboard page reserves its estimate before it reads, and
    /// waits (5 s at most, then 503 `/problems/reads-busy`) while others hold the rest. A read
    /// larger than this runs alone. Default 512 MiB, twice the default `--max-result-bytes`.
    #[arg(long, env = "CAPSUBOT_READ_MEMORY_BYTES", default_value_t = 512 * 1024 * 1024, value_parser = clap::value_parser!(u64).range(1024..))]
    pub read_memory_bytes: u64,
    /// Most rows of one profile database (both grids together), checked at submission.
    #[arg(long, env = "CAPSUBOT_MAX_DATABASE_ROWS", default_value_t = 100_000)]
    pub max_database_rows: u64,
    /// Attempts a job gets: a run that loses its worker (crash, kill, out of memory) or meets
    /// an infrastructure fault uses one; after the last the job fails. Default 3.
    #[arg(long, env = "CAPSUBOT_MAX_ATTEMPTS", default_value_t = 3, value_parser = clap::value_parser!(i64).range(1..=100))]
    pub max_attempts: i64,
    /// Bearer token required by every mutating call (HTTP and gRPC). Unset: no authentication.
    #[arg(long, env = "CAPSUBOT_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
    /// Require the token for reads too (job specs, results, databases, the dashboard); only
    /// /healthz, /readyz and /metrics stay open. Needs --auth-token.
    #[arg(long, env = "CAPSUBOT_AUTH_READS", requires = "auth_token")]
    pub auth_reads: bool,
    /// Time a client has to send a request's headers, and most idle time between requests
    /// on a kept-alive HTTP/1.1 connection [s].
    #[arg(long, env = "CAPSUBOT_HEADER_TIMEOUT_SECONDS", default_value_t = 10.0)]
    pub header_timeout_seconds: f64,
    /// A connection with no bytes in either direction for this long is closed gracefully
    /// (requests in flight finish first) [s].
    #[arg(long, env = "CAPSUBOT_IDLE_TIMEOUT_SECONDS", default_value_t = 120.0)]
    pub idle_timeout_seconds: f64,
    /// Interval of HTTP/2 keep-alive pings [s]; a peer that does not answer within the same
    /// time is disconnected.
    #[arg(long, env = "CAPSUBOT_HTTP2_KEEPALIVE_SECONDS", default_value_t = 30.0)]
    pub http2_keepalive_seconds: f64,
    /// Most open client connections; beyond it new connections are closed at once. Also
    /// capped by the file-descriptor limit (less a reserve of 128).
    #[arg(long, env = "CAPSUBOT_MAX_CONNECTIONS", default_value_t = 4096)]
    pub max_connections: usize,
    /// Most open connections from one client address (IPv4 address or IPv6 address; behind
    /// a reverse proxy every client is the proxy: raise it there). Beyond it that client's
    /// new connections are closed at once, and the others are still served.
    #[arg(
        long,
        env = "CAPSUBOT_MAX_CONNECTIONS_PER_CLIENT",
        default_value_t = 256
    )]
    pub max_connections_per_client: usize,
    /// Time a request body gets beyond what its length needs at --body-min-rate [s]: the
    /// whole body must arrive within this plus length / rate of its headers, or the request
    /// answers 408 and its connection closes.
    #[arg(long, env = "CAPSUBOT_BODY_TIMEOUT_SECONDS", default_value_t = 10.0)]
    pub body_timeout_seconds: f64,
    /// Slowest rate a request body may arrive at [bytes/s] (see --body-timeout-seconds).
    #[arg(long, env = "CAPSUBOT_BODY_MIN_RATE", default_value_t = 65_536, value_parser = clap::value_parser!(u64).range(1..))]
    pub body_min_rate: u64,
    /// A second address serving only /healthz, /readyz and /metrics, with no per-client
    /// limit and connections of its own: probes are answered while clients hold every
    /// connection of --listen. Unset: the probes are served on --listen only.
    #[arg(long, env = "CAPSUBOT_PROBE_LISTEN")]
    pub probe_listen: Option<SocketAddr>,
    /// Lease of a running job [s]; a job whose lease expires (a crashed server) is queued again.
    #[arg(long, env = "CAPSUBOT_LEASE_SECONDS", default_value_t = 15.0)]
    pub lease_seconds: f64,
    /// Time running jobs get to finish on SIGINT/SIGTERM [s]; the rest stay queued.
    #[arg(long, env = "CAPSUBOT_SHUTDOWN_GRACE_SECONDS", default_value_t = 30.0)]
    pub shutdown_grace_seconds: f64,
    /// Largest request body [bytes].
    #[arg(long, env = "CAPSUBOT_BODY_LIMIT", default_value_t = 4 * 1024 * 1024)]
    pub body_limit: usize,
    /// Write the bound address to this file once listening (for scripts and tests).
    #[arg(long, env = "CAPSUBOT_ADDR_FILE")]
    pub addr_file: Option<PathBuf>,
    /// Log lines as text for people, or one JSON object per line for a log pipeline (the
    /// level filter is RUST_LOG, default info).
    #[arg(long, env = "CAPSUBOT_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// What a replica does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    All,
    Api,
    Worker,
}

impl Role {
    pub fn runs_jobs(self) -> bool {
        matches!(self, Role::All | Role::Worker)
    }

    pub fn serves_api(self) -> bool {
        matches!(self, Role::All | Role::Api)
    }
}

impl Config {
    /// Defaults for an in-process server (tests): port 0, the given database, and the flags'
    /// defaults only: no `CAPSUBOT_*` variable of the environment the tests run in reaches it.
    pub fn for_tests(database: &str) -> Config {
        let matches = hermetic_command().get_matches_from(["capsubot-server"]);
        let mut c = <Config as clap::FromArgMatches>::from_arg_matches(&matches)
            .expect("the defaults parse");
        c.listen = "127.0.0.1:0".parse().expect("valid address");
        c.database = database.to_string();
        c.workers = Some(2);
        c
    }

    pub fn worker_count(&self) -> usize {
        self.workers
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()))
            .max(1)
    }

    pub fn lease(&self) -> Duration {
        Duration::from_secs_f64(self.lease_seconds.max(0.1))
    }

    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_secs_f64(self.shutdown_grace_seconds.max(0.0))
    }
}

/// The command line without its environment variables.
fn hermetic_command() -> clap::Command {
    <Config as clap::CommandFactory>::command().mut_args(|a| a.env(None))
}

impl Config {
    pub fn pool_options(&self) -> crate::store::PoolOptions {
        crate::store::PoolOptions {
            max_connections: self.database_connections,
            statement_timeout_ms: (self.statement_timeout_seconds.max(0.0) * 1e3) as u64,
            acquire_timeout: Duration::from_secs_f64(
                self.database_acquire_timeout_seconds.clamp(0.05, 600.0),
            ),
        }
    }

    pub fn header_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.header_timeout_seconds.max(0.1))
    }

    pub fn idle_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.idle_timeout_seconds.max(0.1))
    }

    pub fn body_time(&self) -> crate::body::BodyTime {
        crate::body::BodyTime {
            timeout: Duration::from_secs_f64(self.body_timeout_seconds.clamp(0.1, 3600.0)),
            min_rate: self.body_min_rate,
            limit: self.body_limit,
        }
    }

    pub fn http2_keepalive(&self) -> Duration {
        Duration::from_secs_f64(self.http2_keepalive_seconds.max(1.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tests' configs read no environment: every flag of the command they parse has its
    /// variable removed (the real command has them).
    #[test]
    fn the_test_config_reads_no_environment() {
        let real = <Config as clap::CommandFactory>::command();
        assert!(real.get_arguments().any(|a| a.get_env().is_some()));
        assert!(
            hermetic_command()
                .get_arguments()
                .all(|a| a.get_env().is_none())
        );
        let c = Config::for_tests("sqlite://x");
        assert_eq!((c.database.as_str(), c.listen.port()), ("sqlite://x", 0));
    }
}
