//! Server configuration: flags with environment variables, defaults that start a working
//! service with no arguments.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;

/// capsubot-server: HTTP/JSON and gRPC on one port, jobs queued in SQLite.
#[derive(Debug, Clone, Parser)]
#[command(name = "capsubot-server", version, about)]
pub struct Config {
    /// Address to listen on (HTTP/1.1, h2c and gRPC on the same port). Port 0 picks a free one.
    #[arg(long, env = "CAPSUBOT_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// SQLite database URL; the file is created if missing.
    #[arg(
        long,
        env = "CAPSUBOT_DATABASE",
        default_value = "sqlite://capsubot.db"
    )]
    pub database: String,
    /// Simulation workers. Default: the number of available cores.
    #[arg(long, env = "CAPSUBOT_WORKERS")]
    pub workers: Option<usize>,
    /// Most queued jobs; further submissions get 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "CAPSUBOT_QUEUE_LIMIT", default_value_t = 1000)]
    pub queue_limit: u64,
    /// Most integration steps one job may take (estimated before running, enforced while running).
    #[arg(long, env = "CAPSUBOT_MAX_STEPS", default_value_t = 50_000_000)]
    pub max_steps: u64,
    /// Bearer token required by every mutating call (HTTP and gRPC). Unset: no authentication.
    #[arg(long, env = "CAPSUBOT_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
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
}

impl Config {
    /// Defaults for an in-process server (tests): port 0, the given database.
    pub fn for_tests(database: &str) -> Config {
        let mut c = Config::parse_from(["capsubot-server"]);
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
