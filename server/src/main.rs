//! `capsubot-server`: with no arguments, a working service on 127.0.0.1:8080 with its data
//! in ./capsubot.db. SIGINT/SIGTERM shut it down gracefully. `capsubot-server healthcheck`
//! is the container's health probe.

mod probe;

use std::process::ExitCode;

use capsubot_server::config::LogFormat;
use clap::Parser;
use tracing_subscriber::EnvFilter;

/// Probe the server's /healthz: exit 0 when it answers 200, 1 otherwise (the image's
/// HEALTHCHECK).
#[derive(Debug, Parser)]
#[command(name = "capsubot-server healthcheck")]
struct Healthcheck {
    /// The address the server listens on; the same flag and variable as the server's own.
    #[arg(long, env = "CAPSUBOT_LISTEN", default_value = "127.0.0.1:8080")]
    listen: std::net::SocketAddr,
    /// Give up after this long [s].
    #[arg(long, default_value_t = 3.0)]
    timeout_seconds: f64,
}

fn main() -> anyhow::Result<ExitCode> {
    if std::env::args().nth(1).as_deref() == Some("healthcheck") {
        let h = Healthcheck::parse_from(std::env::args().skip(1));
        let timeout = std::time::Duration::from_secs_f64(h.timeout_seconds.clamp(0.01, 60.0));
        return Ok(match probe::healthz(h.listen, timeout) {
            Ok(status) => {
                println!("healthy: {status}");
                ExitCode::SUCCESS
            }
            Err(why) => {
                eprintln!("unhealthy: {why}");
                ExitCode::from(1)
            }
        });
    }
    serve()?;
    Ok(ExitCode::SUCCESS)
}

#[tokio::main]
async fn serve() -> anyhow::Result<()> {
    let config = capsubot_server::Config::parse();
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    match config.log_format {
        LogFormat::Text => tracing_subscriber::fmt().with_env_filter(filter).init(),
        // One object per line, with the fields of the enclosing spans (request, job).
        LogFormat::Json => tracing_subscriber::fmt()
            .json()
            .with_current_span(true)
            .with_span_list(true)
            .with_env_filter(filter)
            .init(),
    }
    let server = capsubot_server::start(config).await?;
    let stop = server.stopper();
    tokio::spawn(async move {
        shutdown_signal().await;
        let _ = stop.send(true);
    });
    server.wait().await
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
