//! capsubot-server: the job service around capsubot-sim. HTTP/JSON (axum) and gRPC (tonic)
//! share one port, routed by content type; jobs are queued in SQLite and run by a worker pool.

pub mod auth;
mod body;
mod claims;
mod columns;
pub mod config;
pub mod dashboard;
mod document;
pub mod error;
mod follow;
pub mod grpc;
pub mod guard;
mod handoff;
pub mod http;
pub mod hub;
pub mod job;
pub mod listener;
pub mod metrics;
pub mod notify;
pub mod openapi;
mod reads;
pub mod service;
pub mod state;
mod stop;
pub mod store;
pub mod view;
pub mod worker;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::extract::Request;
use axum::http::header::CONTENT_TYPE;
use capsubot_proto::v1 as pb;
use tokio::sync::{Notify, watch};
use tower::ServiceExt;

pub use config::Config;
use state::{AppState, Shared};

/// How often the SQLite write-ahead log is checkpointed (the writer itself never does).
const CHECKPOINT_EVERY: Duration = Duration::from_millis(500);

/// Connections of the probe listener (`--probe-listen`).
const PROBE_CONNECTIONS: usize = 64;

/// How often a store that refused a write for want of space is probed with a write.
const STORE_PROBE_EVERY: Duration = Duration::from_secs(1);

/// A started server: its address, and the handle that stops it.
#[derive(Debug)]
pub struct RunningServer {
    pub addr: SocketAddr,
    pub state: AppState,
    stop: watch::Sender<bool>,
    done: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl RunningServer {
    /// Graceful shutdown: stop accepting, let running jobs finish within the grace period,
    /// requeue the rest, and wait until everything has stopped.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let _ = self.stop.send(true);
        self.done.await?
    }

    /// Waits until the server stops by itself (it does not, unless shut down).
    pub async fn wait(self) -> anyhow::Result<()> {
        self.done.await?
    }

    pub fn stopper(&self) -> watch::Sender<bool> {
        self.stop.clone()
    }
}

/// The whole application as one router: gRPC requests (content-type application/grpc*) go
/// to tonic's router, everything else to the HTTP router. (`Router::merge` does not work:
/// tonic installs its own fallback.)
pub fn app(state: AppState) -> Router {
    if !state.config.role.serves_api() {
        return http::probes(state);
    }
    let (health, health_svc) = tonic_health::server::health_reporter();
    tokio::spawn(async move {
        health
            .set_serving::<pb::simulation_service_server::SimulationServiceServer<grpc::GrpcService>>()
            .await;
    });
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .expect("valid descriptor set");
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .expect("valid descriptor set");
    let limit = state.config.body_limit;
    let sim = pb::simulation_service_server::SimulationServiceServer::new(grpc::GrpcService {
        state: state.clone(),
    })
    .max_decoding_message_size(limit)
    .max_encoding_message_size(256 * 1024 * 1024);
    let grpc = tonic::service::Routes::new(sim)
        .add_service(health_svc)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .prepare()
        .into_axum_router()
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            grpc::guard_reflection,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            grpc::count_call,
        ))
        .layer(tower_http::trace::TraceLayer::new_for_grpc());
    let rest = http::router(state, openapi::router());
    Router::new().fallback_service(tower::service_fn(move |req: Request| {
        let is_grpc = req
            .headers()
            .get(CONTENT_TYPE)
            .is_some_and(|v| v.as_bytes().starts_with(b"application/grpc"));
        let target = if is_grpc { grpc.clone() } else { rest.clone() };
        target.oneshot(req)
    }))
}

/// Opens the store, requeues expired leases, starts the workers and the listener.
pub async fn start(config: Config) -> anyhow::Result<RunningServer> {
    let store = store::Store::open_with(&config.database, config.pool_options()).await?;
    let swept = store.sweep_expired().await?;
    if swept != store::Swept::default() {
        tracing::warn!(
            requeued = swept.requeued,
            failed = swept.failed,
            "jobs whose lease expired: queued again, or failed after their last attempt"
        );
    }
    let workers = if config.role.runs_jobs() {
        config.worker_count()
    } else {
        0
    };
    let instance = uuid::Uuid::now_v7().simple().to_string()[20..].to_string();
    // On PostgreSQL the replicas hear of a start and a success from their statements.
    let store = store.notifying_replicas(notify::CHANNEL, &instance);
    let (stop_tx, stop_rx) = watch::channel(false);
    let state: AppState = Arc::new(Shared {
        store,
        hub: hub::Hub::default(),
        metrics: metrics::Metrics::default(),
        instance,
        wake: Notify::new(),
        idle: handoff::IdleWorkers::default(),
        claims: claims::ClaimGroups::default(),
        running: Mutex::new(HashMap::new()),
        build_locks: Mutex::new(HashMap::new()),
        shutting_down: AtomicBool::new(false),
        logins: auth::Logins::default(),
        stop: stop_rx.clone(),
        reads: reads::ReadBudget::new(config.read_memory_bytes),
        config,
    });
    let listener = tokio::net::TcpListener::bind(state.config.listen).await?;
    let addr = listener.local_addr()?;
    let probe_listener = match state.config.probe_listen {
        Some(a) => {
            let l = tokio::net::TcpListener::bind(a).await?;
            tracing::info!(addr = %l.local_addr()?, "listening for probes (/healthz, /readyz, /metrics)");
            Some(l)
        }
        None => None,
    };
    if let Some(f) = &state.config.addr_file {
        std::fs::write(f, addr.to_string())?;
    }
    tracing::info!(%addr, workers, database = %state.config.database, "listening (HTTP and gRPC)");
    if let Some(pool) = state.store.postgres() {
        notify::start(&state, pool.clone());
    }
    let worker_handles = worker::spawn(&state, workers, stop_rx.clone());

    let sweeper = {
        let state = state.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(state.config.lease() / 2);
            loop {
                tick.tick().await;
                match state.store.sweep_expired().await {
                    Ok(s) if s != store::Swept::default() => tracing::warn!(
                        requeued = s.requeued,
                        failed = s.failed,
                        "expired leases swept"
                    ),
                    Err(e) => tracing::error!(error = %e, "lease sweep failed"),
                    _ => {}
                }
            }
        })
    };

    // One check of the store for all the jobs watched here, not one per watcher.
    let watched = tokio::spawn(follow::check_watched(state.clone()));

    // While a write was refused for want of space, probe every second: the first write that
    // commits makes the server ready again without waiting for a client to try.
    let probes = {
        let state = state.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(STORE_PROBE_EVERY);
            loop {
                tick.tick().await;
                if state.store.health().full() {
                    match state.store.probe_write(&state.instance).await {
                        Ok(()) => tracing::info!("the store takes writes again: ready"),
                        Err(e) => tracing::debug!(error = %e, "the store still refuses writes"),
                    }
                }
            }
        })
    };

    let checkpoints = {
        let state = state.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(CHECKPOINT_EVERY);
            loop {
                tick.tick().await;
                if let Err(e) = state.store.checkpoint().await {
                    tracing::warn!(error = %e, "WAL checkpoint failed; retrying");
                }
            }
        })
    };

    let app = app(state.clone());
    let done = {
        let state = state.clone();
        let mut stop = stop_rx;
        tokio::spawn(async move {
            let limits = listener::Limits {
                per_client: state.config.max_connections_per_client.max(1),
                body: state.config.body_time(),
                header_timeout: state.config.header_timeout(),
                idle_timeout: state.config.idle_timeout(),
                http2_keepalive: state.config.http2_keepalive(),
                max_connections: listener::fit_to_descriptors(state.config.max_connections),
            };
            tracing::info!(
                max_connections = limits.max_connections,
                "connection limits"
            );
            let serve = tokio::spawn(listener::serve(
                listener,
                app,
                limits,
                state.clone(),
                stop.clone(),
            ));
            // Its own connections and no per-client limit: a prober shares no budget with
            // the clients of --listen.
            let probe_serve = probe_listener.map(|l| {
                let probe_limits = listener::Limits {
                    per_client: PROBE_CONNECTIONS,
                    max_connections: PROBE_CONNECTIONS,
                    ..limits
                };
                tokio::spawn(listener::serve(
                    l,
                    http::probes(state.clone()),
                    probe_limits,
                    state.clone(),
                    stop.clone(),
                ))
            });
            let _ = stop.wait_for(|s| *s).await;
            state.shutting_down.store(true, Ordering::SeqCst);
            tracing::info!("shutting down: no new jobs; waiting for running jobs");
            let grace = state.config.shutdown_grace();
            let all = futures::future::join_all(worker_handles);
            tokio::pin!(all);
            if tokio::time::timeout(grace, &mut all).await.is_err() {
                let flags: Vec<_> = state
                    .running
                    .lock()
                    .expect("running lock")
                    .values()
                    .cloned()
                    .collect();
                tracing::warn!(
                    jobs = flags.len(),
                    "grace period over: requeueing running jobs"
                );
                for f in flags {
                    f.raise(stop::Stop::Shutdown);
                }
                all.await;
            }
            sweeper.abort();
            watched.abort();
            checkpoints.abort();
            probes.abort();
            // Open streams (SSE, WatchJob) would hold the listener: give them a moment.
            let _ = tokio::time::timeout(Duration::from_secs(5), serve).await;
            if let Some(p) = probe_serve {
                let _ = tokio::time::timeout(Duration::from_secs(1), p).await;
            }
            tracing::info!("stopped");
            Ok(())
        })
    };
    Ok(RunningServer {
        addr,
        state,
        stop: stop_tx,
        done,
    })
}
