//! Replicas on one PostgreSQL queue hear each other through LISTEN/NOTIFY on one channel: a
//! queued job wakes idle workers everywhere, a cancel reaches the replica that runs the job,
//! and progress events reach watchers on every replica. NOTIFY is lossy (nothing is kept for a
//! listener that is reconnecting), so each use has a fallback: workers still poll slowly,
//! heartbeats read `cancel_requested`, watchers ask the store for the terminal state.
//! Payloads are small (ids and progress), far below PostgreSQL's 8000-byte limit.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use sqlx::postgres::{PgListener, PgPool};
use tokio::sync::mpsc;

use crate::hub::{JobEvent, Outgoing};
use crate::state::AppState;
use crate::stop::Stop;

pub const CHANNEL: &str = "capsubot_events";

/// Largest payload sent [bytes]; longer ones are dropped (they are progress ticks).
const MAX_PAYLOAD: usize = 7900;

/// Most messages sent in one statement.
const MAX_BATCH: usize = 256;

#[derive(Debug, Serialize, Deserialize)]
struct Wire {
    /// The sending replica's instance id.
    o: String,
    #[serde(flatten)]
    m: Outgoing,
}

/// Starts the sender and the listener of this replica.
pub fn start(state: &AppState, pool: PgPool) {
    let (tx, rx) = mpsc::unbounded_channel();
    state.hub.set_outbox(tx);
    tokio::spawn(send_loop(state.instance.clone(), pool.clone(), rx));
    tokio::spawn(listen_loop(state.clone(), pool));
}

/// Sends what is waiting in one statement (one transaction, one round trip): under load
/// the replica's messages queue up while a statement is in flight, and one statement a
/// message made two of the four statements (and commits) a tiny job cost PostgreSQL.
/// Within a transaction the notifications keep their order; identical payloads collapse
/// into one, which only `Queued` can repeat, and one wake-up per batch is what it asks for.
async fn send_loop(origin: String, pool: PgPool, mut rx: mpsc::UnboundedReceiver<Outgoing>) {
    let mut batch = Vec::new();
    while let Some(first) = rx.recv().await {
        batch.clear();
        let mut next = Some(first);
        while let Some(m) = next {
            if let Ok(payload) = serde_json::to_string(&Wire {
                o: origin.clone(),
                m,
            }) && payload.len() <= MAX_PAYLOAD
            {
                batch.push(payload);
            }
            next = if batch.len() < MAX_BATCH {
                rx.try_recv().ok()
            } else {
                None
            };
        }
        if batch.is_empty() {
            continue;
        }
        if let Err(e) = sqlx::query("SELECT count(pg_notify($1, p)) FROM unnest($2::text[]) AS p")
            .bind(CHANNEL)
            .bind(&batch)
            .execute(&pool)
            .await
        {
            tracing::warn!(error = %e, "notify failed; other replicas fall back to polling");
        }
    }
}

async fn listen_loop(state: AppState, pool: PgPool) {
    loop {
        let mut listener = match PgListener::connect_with(&pool).await {
            Ok(l) => l,
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for other replicas; retrying");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        if let Err(e) = listener.listen(CHANNEL).await {
            tracing::warn!(error = %e, "LISTEN failed; retrying");
            tokio::time::sleep(Duration::from_secs(1)).await;
            continue;
        }
        loop {
            match listener.recv().await {
                Ok(n) => handle(&state, n.payload()).await,
                Err(e) => {
                    // sqlx reconnects on the next recv; what was sent meanwhile is lost, and the
                    // fallbacks cover it. Wake the workers in case a job was queued.
                    tracing::warn!(error = %e, "listener connection lost");
                    state.wake.notify_waiters();
                    state.wake.notify_one();
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    break;
                }
            }
        }
    }
}

async fn handle(state: &AppState, payload: &str) {
    let Ok(w) = serde_json::from_str::<Wire>(payload) else {
        return;
    };
    if w.o == state.instance {
        return;
    }
    match w.m {
        Outgoing::Queued { n } => {
            if n > 1 {
                state.wake.notify_waiters();
            }
            state.wake.notify_one();
        }
        Outgoing::Cancel { job } => {
            let flag = state
                .running
                .lock()
                .expect("running lock")
                .get(&job)
                .cloned();
            if let Some(flag) = flag {
                flag.raise(Stop::Cancel);
            }
        }
        Outgoing::Event { job, event } => state.hub.publish_local(&job, event),
        // Read the final view only for a job watched here: a watch that starts later reads
        // the store itself after subscribing, and the store is written before the NOTIFY.
        Outgoing::Finished { job } if !state.hub.watched(&job) => state.hub.close(&job),
        Outgoing::Finished { job } => {
            if let Ok(view) = state.job_view(&job).await
                && view.state.is_terminal()
            {
                state
                    .hub
                    .publish_local(&job, JobEvent::finished_from(&view));
                state.hub.close(&job);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A replica of the previous version sends `queued` without a count: one job.
    #[test]
    fn a_queued_message_without_a_count_is_one_job() {
        let w: Wire = serde_json::from_str(r#"{"o":"r1","k":"queued"}"#).unwrap();
        assert_eq!(w.m, Outgoing::Queued { n: 1 });
        let w: Wire = serde_json::from_str(r#"{"o":"r1","k":"queued","n":3000}"#).unwrap();
        assert_eq!(w.m, Outgoing::Queued { n: 3000 });
    }

    /// ... and reads this version's `queued` (with its count) as its unit message.
    #[test]
    fn a_replica_of_the_previous_version_reads_a_counted_queued_message() {
        #[derive(Debug, PartialEq, Deserialize)]
        #[serde(tag = "k", rename_all = "snake_case")]
        enum Previous {
            Queued,
        }
        let payload = serde_json::to_string(&Wire {
            o: "r2".into(),
            m: Outgoing::Queued { n: 7 },
        })
        .unwrap();
        assert_eq!(
            serde_json::from_str::<Previous>(&payload).unwrap(),
            Previous::Queued
        );
    }
}
