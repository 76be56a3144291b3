//! Retries of what the server refused for now, and of lost connections where repeating the
//! call cannot do it twice.
//!
//! The server refuses with RESOURCE_EXHAUSTED (a full queue, reads busy, a full disk) or
//! UNAVAILABLE (a replica shutting down, its store unreachable) and says when to come back in
//! `google.rpc.RetryInfo`; such a refusal stored nothing, so any call may be repeated after it.
//! A connection that failed or broke is different: a submission without an idempotency key
//! may have been stored before the answer was lost, so only calls that are safe to repeat
//! (reads, cancels, keyed submissions: [`Safety::Repeatable`]) are retried after one. Waits are
//! the server's delay plus up to a quarter of it, else capped exponential backoff with jitter
//! (so that a sweep's many tasks do not come back in step), within a total deadline per call;
//! each wait is said on stderr.

use std::future::Future;
use std::time::{Duration, Instant};

use tonic::{Code, Status};
use tonic_types::StatusExt;

/// `--retries` and `--retry-deadline`.
#[derive(Debug, Clone, Copy)]
pub struct Policy {
    /// Retries after the first attempt (0: none).
    pub retries: u32,
    /// The most time one call may take with its waits [s].
    pub deadline: Duration,
}

/// Whether a call may be repeated after its connection failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Safety {
    /// Reads, cancels, stateless computations and submissions with an idempotency key.
    Repeatable,
    /// Submissions without a key: repeated only after a refusal, which stored nothing.
    RefusalsOnly,
}

/// First backoff without a server delay [s], doubled per retry up to [`BACKOFF_CAP`].
const BACKOFF_FIRST: Duration = Duration::from_millis(250);
const BACKOFF_CAP: Duration = Duration::from_secs(10);

/// Why a failed call may be tried again, and after how long the server asked for.
#[derive(Debug, Clone, PartialEq)]
pub struct Retryable {
    pub why: String,
    pub server_delay: Option<Duration>,
}

/// Whether a status was the capsubot server's own answer (its problem details name the
/// `capsubot` domain) rather than a transport's or a proxy's.
fn from_server(s: &Status) -> bool {
    s.get_details_error_info()
        .is_some_and(|i| i.domain == "capsubot")
}

/// What `s` says about trying again (None: do not).
pub fn retryable(s: &Status, safety: Safety) -> Option<Retryable> {
    let server_delay = s.get_details_retry_info().and_then(|r| r.retry_delay);
    let refused = from_server(s);
    match s.code() {
        Code::ResourceExhausted if refused => Some(Retryable {
            why: format!("the server is busy: {}", s.message()),
            server_delay,
        }),
        Code::Unavailable if refused => Some(Retryable {
            why: format!("the server is unavailable: {}", s.message()),
            server_delay,
        }),
        Code::Unavailable | Code::Unknown if safety == Safety::Repeatable && connection_lost(s) => {
            Some(Retryable {
                why: format!("the connection failed: {}", s.message()),
                server_delay: None,
            })
        }
        _ => None,
    }
}

/// A transport failure (refused, reset, timed out), not a certificate or protocol mismatch
/// that a retry cannot mend.
fn connection_lost(s: &Status) -> bool {
    if s.code() == Code::Unavailable && !from_server(s) {
        return !mentions_tls(&chain(s));
    }
    let text = chain(s);
    ["connection", "broken pipe", "transport error", "timed out"]
        .iter()
        .any(|w| text.contains(w))
        && !mentions_tls(&text)
}

fn mentions_tls(text: &str) -> bool {
    text.contains("certificate") || text.contains("tls") || text.contains("handshake")
}

fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut s = e.to_string().to_lowercase();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string().to_lowercase());
        cur = c.source();
    }
    s
}

/// Whether an error of `Channel::connect` is a transport failure worth retrying.
pub fn connect_failed_for_now(e: &(dyn std::error::Error + 'static)) -> bool {
    let text = chain(e);
    !mentions_tls(&text)
        && ["refused", "reset", "timed out", "connection", "unreachable"]
            .iter()
            .any(|w| text.contains(w))
}

/// The wait before retry `n` (1-based): the server's delay and up to a quarter more, else
/// `BACKOFF_FIRST * 2^(n-1)` capped at `BACKOFF_CAP`, drawn from its upper half.
pub fn delay(n: u32, server_delay: Option<Duration>, jitter: f64) -> Duration {
    match server_delay {
        Some(d) => d.mul_f64(1.0 + 0.25 * jitter),
        None => {
            let d = BACKOFF_FIRST
                .saturating_mul(1u32 << (n.saturating_sub(1)).min(16))
                .min(BACKOFF_CAP);
            d.mul_f64(0.5 + 0.5 * jitter)
        }
    }
}

/// A number in [0, 1) that differs between processes and calls: jitter needs no more.
fn jitter() -> f64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static STATE: AtomicU64 = AtomicU64::new(0);
    let seed = STATE.fetch_add(0x9E37_79B9_7F4A_7C15, Ordering::Relaxed)
        ^ u64::from(std::process::id()).rotate_left(32)
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
}

/// A call that gave up: its last error (a status, or a connection's error) and why it stopped
/// waiting.
#[derive(Debug)]
pub struct GaveUp<E = Status> {
    pub status: E,
    /// Why it stopped retrying, when it had been retrying.
    pub reason: Option<String>,
}

/// Runs `call` until it succeeds, fails in a way a retry cannot help (or that `hopeless`
/// says waiting cannot mend), or the policy's retries or deadline are spent.
pub async fn run<T, F, Fut>(
    policy: &Policy,
    safety: Safety,
    hopeless: impl Fn(&Status) -> bool,
    call: F,
) -> Result<T, GaveUp>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, Status>>,
{
    retrying(
        policy,
        |s| retryable(s, safety).filter(|_| !hopeless(s)),
        call,
    )
    .await
}

/// The loop of [`run`] for any error: `classify` says whether (and why) an error is worth
/// another attempt; the waits and the stop are the policy's.
pub async fn retrying<T, E, F, Fut>(
    policy: &Policy,
    classify: impl Fn(&E) -> Option<Retryable>,
    mut call: F,
) -> Result<T, GaveUp<E>>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, E>>,
{
    let start = Instant::now();
    let mut n = 0;
    loop {
        let status = match call().await {
            Ok(v) => return Ok(v),
            Err(s) => s,
        };
        let Some(r) = classify(&status) else {
            return Err(GaveUp {
                status,
                reason: None,
            });
        };
        if n >= policy.retries {
            return Err(GaveUp {
                status,
                reason: (n > 0).then(|| {
                    format!(
                        "gave up after {} attempts (--retries {})",
                        n + 1,
                        policy.retries
                    )
                }),
            });
        }
        n += 1;
        let wait = delay(n, r.server_delay, jitter());
        if start.elapsed() + wait > policy.deadline {
            return Err(GaveUp {
                status,
                reason: Some(format!(
                    "gave up after {n} attempts in {:.1} s (--retry-deadline {} s)",
                    start.elapsed().as_secs_f64(),
                    policy.deadline.as_secs_f64()
                )),
            });
        }
        eprintln!(
            "capsubot: {}; retrying in {:.1} s (retry {n} of {})",
            r.why,
            wait.as_secs_f64(),
            policy.retries
        );
        tokio::time::sleep(wait).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic_types::ErrorDetails;

    fn refused(code: Code, delay: Option<Duration>) -> Status {
        let mut d = ErrorDetails::new();
        d.set_error_info("QUEUE_FULL", "capsubot", std::collections::HashMap::new());
        if let Some(delay) = delay {
            d.set_retry_info(Some(delay));
        }
        Status::with_error_details(code, "the queue is full", d)
    }

    #[test]
    fn refusals_are_retried_for_any_call_and_lost_connections_for_safe_ones() {
        let busy = refused(Code::ResourceExhausted, Some(Duration::from_secs(1)));
        for safety in [Safety::Repeatable, Safety::RefusalsOnly] {
            let r = retryable(&busy, safety).expect("a refusal stored nothing");
            assert_eq!(r.server_delay, Some(Duration::from_secs(1)));
        }
        let lost = Status::unavailable("tcp connect error: Connection refused (os error 111)");
        assert!(retryable(&lost, Safety::Repeatable).is_some());
        assert!(
            retryable(&lost, Safety::RefusalsOnly).is_none(),
            "an unkeyed submission may have been stored"
        );
        let cert = Status::unavailable("invalid peer certificate: UnknownIssuer");
        assert!(retryable(&cert, Safety::Repeatable).is_none());
        let bad = Status::invalid_argument("plant.capsule_mass: must be > 0");
        assert!(retryable(&bad, Safety::Repeatable).is_none());
        // A proxy's RESOURCE_EXHAUSTED without the server's details is not a refusal of ours.
        assert!(retryable(&Status::resource_exhausted("x"), Safety::Repeatable).is_none());
    }

    #[test]
    fn waits_follow_the_server_else_back_off_exponentially_with_a_cap() {
        let one = Some(Duration::from_secs(1));
        assert_eq!(delay(3, one, 0.0), Duration::from_secs(1));
        assert_eq!(delay(3, one, 1.0), Duration::from_millis(1250));
        assert_eq!(delay(1, None, 1.0), BACKOFF_FIRST);
        assert_eq!(delay(1, None, 0.0), BACKOFF_FIRST / 2);
        assert_eq!(delay(3, None, 1.0), BACKOFF_FIRST * 4);
        assert_eq!(delay(30, None, 1.0), BACKOFF_CAP);
        let draws: Vec<f64> = (0..64).map(|_| jitter()).collect();
        assert!(draws.iter().all(|j| (0.0..1.0).contains(j)));
        assert!(draws.windows(2).any(|w| w[0] != w[1]), "the jitter varies");
    }

    #[tokio::test]
    async fn a_call_is_retried_until_it_succeeds_or_its_retries_are_spent() {
        let policy = Policy {
            retries: 3,
            deadline: Duration::from_secs(30),
        };
        let mut calls = 0;
        let got = run(
            &policy,
            Safety::RefusalsOnly,
            |_| false,
            || {
                calls += 1;
                let answer = if calls < 3 {
                    Err(refused(Code::Unavailable, Some(Duration::from_millis(10))))
                } else {
                    Ok(calls)
                };
                async move { answer }
            },
        )
        .await
        .unwrap();
        assert_eq!(got, 3);
        let mut calls = 0;
        let e = run(
            &policy,
            Safety::RefusalsOnly,
            |_| false,
            || {
                calls += 1;
                async {
                    Err::<(), _>(refused(
                        Code::ResourceExhausted,
                        Some(Duration::from_millis(5)),
                    ))
                }
            },
        )
        .await
        .unwrap_err();
        assert_eq!(calls, 4, "the first attempt and three retries");
        assert!(e.reason.unwrap().contains("--retries 3"));
        let short = Policy {
            retries: 10,
            deadline: Duration::from_millis(50),
        };
        let e = run(
            &short,
            Safety::RefusalsOnly,
            |_| false,
            || async {
                Err::<(), _>(refused(
                    Code::ResourceExhausted,
                    Some(Duration::from_secs(1)),
                ))
            },
        )
        .await
        .unwrap_err();
        assert!(
            e.reason.unwrap().contains("--retry-deadline"),
            "the deadline ends it"
        );
    }
}
