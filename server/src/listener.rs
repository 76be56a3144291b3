//! The accept loop and per-connection limits. axum's `serve` has none of these: a client
//! that connects and sends nothing (or half a header) holds a socket and a descriptor for
//! ever, and enough of them starve everyone else ("Too many open files").
//!
//! - At most `max_connections` connections at once (also capped by the descriptor limit):
//!   beyond it a new connection is accepted and closed at once, so clients learn it quickly
//!   instead of waiting in the backlog.
//! - A connection must deliver its first request's headers within the header timeout, and
//!   HTTP/1.1 every later request's headers too (hyper's header-read timer, which also runs
//!   while a kept-alive connection waits for its next request).
//! - A connection with no bytes in either direction for the idle timeout is shut down
//!   gracefully (requests in flight finish). SSE keep-alive comments and HTTP/2 pings count
//!   as traffic, so live streams and answering HTTP/2 peers stay.
//! - HTTP/2 keep-alive pings; a peer that does not answer is disconnected.
//! - At most `per_client` connections from one client address: one client (a slowloris
//!   that reopens what is shed) cannot take the others' connections.
//! - Every request body has a deadline (crate::body): a body sent a byte at a time cannot
//!   hold its connection past it.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use axum::Router;
use axum::body::Body;
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, watch};
use tower::ServiceExt;

use crate::metrics::Metrics;
use crate::state::AppState;

/// Connection limits, from the configuration.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub header_timeout: Duration,
    /// Most connections of one client address.
    pub per_client: usize,
    pub body: crate::body::BodyTime,
    pub idle_timeout: Duration,
    pub http2_keepalive: Duration,
    pub max_connections: usize,
}

/// Descriptors kept free for the database, the log and the listener itself.
const FD_RESERVE: u64 = 128;

/// Raises the soft RLIMIT_NOFILE to the hard limit, and returns the connection cap that
/// fits under it.
pub fn fit_to_descriptors(wanted: usize) -> usize {
    let soft = rlimit::increase_nofile_limit(u64::MAX).unwrap_or(1024);
    let fit = soft.saturating_sub(FD_RESERVE).max(1);
    wanted
        .min(usize::try_from(fit).unwrap_or(usize::MAX))
        .max(1)
}

/// Serves `app` until `stop` turns true, then asks every connection to finish gracefully and
/// waits for them (the caller bounds the wait).
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: Limits,
    state: AppState,
    mut stop: watch::Receiver<bool>,
) {
    let permits = Arc::new(Semaphore::new(limits.max_connections));
    let clients = Arc::new(Clients::default());
    let (drain_tx, drain_rx) = watch::channel(false);
    let epoch = Instant::now();
    loop {
        let accepted = tokio::select! {
            _ = stop.wait_for(|s| *s) => break,
            a = listener.accept() => a,
        };
        let (tcp, peer) = match accepted {
            Ok(a) => a,
            Err(e) => {
                // EMFILE and friends: the connection waits in the backlog; try again soon.
                tracing::warn!(error = %e, "accept failed");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let Some(client) = Clients::enter(&clients, peer.ip(), limits.per_client) else {
            state.metrics.connections_refused_per_client.inc();
            drop(tcp);
            continue;
        };
        let Ok(permit) = permits.clone().try_acquire_owned() else {
            state.metrics.connections_refused.inc();
            drop(tcp);
            continue;
        };
        let _ = tcp.set_nodelay(true);
        let (app, drain, state) = (app.clone(), drain_rx.clone(), state.clone());
        tokio::spawn(async move {
            let metrics = &state.metrics;
            metrics.connections_open.inc();
            connection(tcp, peer, app, limits, drain, epoch, metrics).await;
            metrics.connections_open.dec();
            drop(permit);
            drop(client);
        });
    }
    let _ = drain_tx.send(true);
    // Every connection holds a permit until it has closed.
    let _ = permits
        .acquire_many(u32::try_from(limits.max_connections).unwrap_or(u32::MAX))
        .await;
}

async fn connection(
    tcp: TcpStream,
    peer: std::net::SocketAddr,
    app: Router,
    limits: Limits,
    mut drain: watch::Receiver<bool>,
    epoch: Instant,
    metrics: &Metrics,
) {
    let opened = Instant::now();
    let last = Arc::new(AtomicU64::new(millis(epoch)));
    let io = TokioIo::new(Tracked {
        inner: tcp,
        last: last.clone(),
        epoch,
    });
    let served = Arc::new(AtomicBool::new(false));
    let svc = {
        let served = served.clone();
        hyper::service::service_fn(move |mut req: hyper::Request<Incoming>| {
            served.store(true, Ordering::Relaxed);
            req.extensions_mut()
                .insert(axum::extract::ConnectInfo(peer));
            let app = app.clone();
            let req = if http_body::Body::is_end_stream(req.body()) {
                req.map(Body::new)
            } else {
                let allowed = limits.body.allowed(req.headers());
                req.map(|b| Body::new(crate::body::Deadline::new(b, allowed)))
            };
            async move { app.oneshot(req).await }
        })
    };
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout)
        .keep_alive(true);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(limits.http2_keepalive)
        .keep_alive_timeout(limits.http2_keepalive);
    let conn = builder.serve_connection_with_upgrades(io, svc);
    tokio::pin!(conn);
    let tick_every =
        (limits.header_timeout.min(limits.idle_timeout) / 4).max(Duration::from_millis(50));
    let mut tick = tokio::time::interval(tick_every);
    let mut closing = false;
    loop {
        tokio::select! {
            _ = conn.as_mut() => return,
            _ = drain.wait_for(|d| *d), if !closing => {
                closing = true;
                conn.as_mut().graceful_shutdown();
            }
            _ = tick.tick() => {
                if !served.load(Ordering::Relaxed) && opened.elapsed() > limits.header_timeout {
                    // Nothing usable arrived in time: close without ceremony.
                    metrics.connections_timed_out.inc();
                    return;
                }
                let idle = millis(epoch).saturating_sub(last.load(Ordering::Relaxed));
                if !closing && Duration::from_millis(idle) > limits.idle_timeout {
                    closing = true;
                    metrics.connections_timed_out.inc();
                    conn.as_mut().graceful_shutdown();
                }
            }
        }
    }
}

/// Open connections by client address.
#[derive(Debug, Default)]
struct Clients(std::sync::Mutex<std::collections::HashMap<std::net::IpAddr, usize>>);

/// One open connection of a client, counted until dropped.
struct ClientSlot {
    clients: Arc<Clients>,
    ip: std::net::IpAddr,
}

impl Clients {
    /// A slot for one more connection of `ip`, or None when it has `limit` already.
    fn enter(clients: &Arc<Clients>, ip: std::net::IpAddr, limit: usize) -> Option<ClientSlot> {
        let mut map = clients.0.lock().expect("clients lock");
        let n = map.entry(ip).or_insert(0);
        if *n >= limit {
            return None;
        }
        *n += 1;
        Some(ClientSlot {
            clients: clients.clone(),
            ip,
        })
    }
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        let mut map = self.clients.0.lock().expect("clients lock");
        if let Some(n) = map.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                map.remove(&self.ip);
            }
        }
    }
}

fn millis(epoch: Instant) -> u64 {
    u64::try_from(epoch.elapsed().as_millis()).unwrap_or(u64::MAX)
}

/// A socket that records when bytes last moved, for the idle timeout.
struct Tracked {
    inner: TcpStream,
    last: Arc<AtomicU64>,
    epoch: Instant,
}

impl Tracked {
    fn touch(&self) {
        self.last.store(millis(self.epoch), Ordering::Relaxed);
    }
}

impl AsyncRead for Tracked {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.inner).poll_read(cx, buf);
        if buf.filled().len() > before {
            self.touch();
        }
        r
    }
}

impl AsyncWrite for Tracked {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.inner).poll_write(cx, data);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            self.touch();
        }
        r
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.inner).poll_write_vectored(cx, bufs);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            self.touch();
        }
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}
