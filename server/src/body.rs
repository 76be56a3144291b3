//! A request body's limits: its size and the time it may take to arrive. Hyper's header
//! timeout ends when the headers are in, and the idle timeout restarts at every byte, so a
//! client that sends its body a byte every few seconds held a connection for as long as it
//! liked; enough of them held every connection.
//!
//! - Every body (HTTP and gRPC) must be whole within `body_timeout + length / min_rate` of its
//!   headers ([`Deadline`], wrapped around it by the listener); the length is the declared
//!   `Content-Length`, or the body limit when none is declared. Past it the body fails: an
//!   HTTP request answers 408 and its connection closes.
//! - A declared length over the body limit answers 413 before a byte is read, so a client
//!   that sent `Expect: 100-continue` gets 413 instead of 100 ([`read_whole`]).

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::Request;
use axum::http::{HeaderMap, header};
use axum::middleware::Next;
use axum::response::Response;
use http_body::{Body as HttpBody, Frame, SizeHint};

use crate::error::{Problem, problem_response};

/// The time limits of a body, from the configuration.
#[derive(Debug, Clone, Copy)]
pub struct BodyTime {
    /// Time any body gets beyond what its length needs at `min_rate`.
    pub timeout: Duration,
    /// Slowest rate a body may arrive at [bytes/s].
    pub min_rate: u64,
    /// Largest body [bytes]: the length assumed for a body that declares none.
    pub limit: usize,
}

impl BodyTime {
    /// How long a body with these headers may take to arrive.
    pub fn allowed(&self, headers: &HeaderMap) -> Duration {
        let len = declared_length(headers).unwrap_or(self.limit as u64);
        self.timeout + Duration::from_secs_f64(len as f64 / self.min_rate.max(1) as f64)
    }
}

fn declared_length(headers: &HeaderMap) -> Option<u64> {
    headers
        .get(header::CONTENT_LENGTH)?
        .to_str()
        .ok()?
        .parse()
        .ok()
}

/// The error of a body that did not arrive in time.
#[derive(Debug, thiserror::Error)]
#[error("the request body did not arrive within {0:?}")]
pub struct BodyTimedOut(pub Duration);

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// A body that fails with [`BodyTimedOut`] once its time is up.
pub struct Deadline<B> {
    inner: B,
    allowed: Duration,
    sleep: Pin<Box<tokio::time::Sleep>>,
}

impl<B> Deadline<B> {
    pub fn new(inner: B, allowed: Duration) -> Deadline<B> {
        Deadline {
            inner,
            allowed,
            sleep: Box::pin(tokio::time::sleep(allowed)),
        }
    }
}

impl<B> HttpBody for Deadline<B>
where
    B: HttpBody<Data = Bytes> + Unpin,
    B::Error: Into<BoxError>,
{
    type Data = Bytes;
    type Error = BoxError;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, BoxError>>> {
        if let Poll::Ready(frame) = Pin::new(&mut self.inner).poll_frame(cx) {
            return Poll::Ready(frame.map(|f| f.map_err(Into::into)));
        }
        if self.sleep.as_mut().poll(cx).is_ready() {
            let allowed = self.allowed;
            return Poll::Ready(Some(Err(Box::new(BodyTimedOut(allowed)))));
        }
        Poll::Pending
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// Reads an HTTP request's whole body before the handler runs, within the limits: a
/// declared length over the limit answers 413 before reading (no `100 Continue`), a body
/// past its deadline 408, a body that grows over the limit 413. Bodies of the probes and of
/// requests without one pass untouched.
pub async fn read_whole(
    axum::extract::State(limit): axum::extract::State<usize>,
    req: Request,
    next: Next,
) -> Response {
    if req.body().is_end_stream() {
        return next.run(req).await;
    }
    if declared_length(req.headers()).is_some_and(|n| n > limit as u64) {
        return refused(
            Problem::PayloadTooLarge,
            format!("the body is larger than the limit of {limit} bytes"),
        );
    }
    let (parts, body) = req.into_parts();
    match axum::body::to_bytes(body, limit).await {
        Ok(bytes) => {
            next.run(Request::from_parts(parts, Body::from(bytes)))
                .await
        }
        Err(e) => {
            let limit_detail = || format!("the body is larger than the limit of {limit} bytes");
            if let Some(t) = in_chain::<BodyTimedOut>(&e) {
                refused(Problem::RequestTimeout, t.to_string())
            } else if in_chain::<http_body_util::LengthLimitError>(&e).is_some() {
                refused(Problem::PayloadTooLarge, limit_detail())
            } else {
                refused(Problem::InvalidArgument, format!("reading the body: {e}"))
            }
        }
    }
}

/// The first error of type `T` in `e`'s chain of sources (the body's error arrives wrapped
/// once per layer that boxed it).
fn in_chain<T: std::error::Error + 'static>(e: &axum::Error) -> Option<&T> {
    let mut source: Option<&(dyn std::error::Error + 'static)> = std::error::Error::source(e);
    while let Some(s) = source {
        if let Some(t) = s.downcast_ref::<T>() {
            return Some(t);
        }
        source = s.source();
    }
    None
}

/// An answer that also closes the connection: the rest of the body is not read.
fn refused(problem: Problem, detail: String) -> Response {
    let mut resp = problem_response(problem.status(), &problem.document(&detail));
    resp.headers_mut().insert(
        header::CONNECTION,
        header::HeaderValue::from_static("close"),
    );
    resp
}
