//! Live job events. Streams are lossy views: the database holds the truth. A watcher first
//! gets a snapshot from the store, then live events from a broadcast channel, then the
//! terminal event; a lagging watcher skips progress ticks but never the terminal event.

use std::collections::HashMap;
use std::sync::Mutex;

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc};

use crate::job::JobState;
use crate::view::JobView;

/// One event of a job's life, as sent over SSE (`event:` = the variant) and gRPC.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobEvent {
    Snapshot(Box<JobView>),
    Started {
        worker: String,
        attempt: i64,
    },
    Progress(ProgressView),
    Finished {
        state: JobState,
        summary: Option<serde_json::Value>,
        error: Option<String>,
        /// The whole final view, for this replica's waiters (never sent on the wire: other
        /// replicas read it from the store).
        #[serde(skip)]
        job: Option<Box<JobView>>,
    },
}

impl JobEvent {
    pub fn name(&self) -> &'static str {
        match self {
            JobEvent::Snapshot(_) => "snapshot",
            JobEvent::Started { .. } => "started",
            JobEvent::Progress(_) => "progress",
            JobEvent::Finished { .. } => "finished",
        }
    }

    /// The event's payload (without the variant name).
    pub fn data(&self) -> serde_json::Value {
        match serde_json::to_value(self) {
            Ok(serde_json::Value::Object(mut m)) => m.remove(self.name()).unwrap_or_default(),
            _ => serde_json::Value::Null,
        }
    }

    pub fn finished_from(job: &JobView) -> JobEvent {
        JobEvent::Finished {
            state: job.state,
            summary: job.summary.clone(),
            error: job.error.clone(),
            job: Some(Box::new(job.clone())),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProgressView {
    /// 0..1 of the simulated duration.
    pub fraction: f64,
    /// [s]
    pub simulated_time: f64,
    pub segment: Option<usize>,
    /// x_M - x_d [m] (path jobs).
    pub tracking_error: Option<f64>,
    /// Integration steps per wall-clock second.
    pub steps_per_second: f64,
    pub steps: u64,
    /// A fit's iteration (fit jobs only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<FitProgressView>,
}

/// Where a fit is: its Levenberg-Marquardt iteration and the cost there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitProgressView {
    pub iteration: u32,
    pub max_iterations: u32,
    /// 1/2 sum of squared residuals [m^2].
    pub cost: f64,
    /// Simulations run so far.
    pub evaluations: u64,
}

/// Broadcast channels by job id, and (with PostgreSQL) the way out to the other replicas.
#[derive(Debug, Default)]
pub struct Hub {
    channels: Mutex<HashMap<String, broadcast::Sender<JobEvent>>>,
    outbox: OnceLock<mpsc::UnboundedSender<Outgoing>>,
}

/// Events a job's channel holds for a slow watcher, which then skips progress ticks (never the
/// terminal event, the last one sent). Every watched job's channel allocates its slots at
/// once (about 130 B each): 20 000 watched jobs at 64 slots held 170 MB, at 16 about 40 MB.
const CAPACITY: usize = 16;

impl Hub {
    fn sender(&self, id: &str) -> broadcast::Sender<JobEvent> {
        let mut map = self.channels.lock().expect("hub lock");
        map.entry(id.to_string())
            .or_insert_with(|| broadcast::channel(CAPACITY).0)
            .clone()
    }

    pub fn subscribe(&self, id: &str) -> broadcast::Receiver<JobEvent> {
        self.sender(id).subscribe()
    }

    /// Publishes to this replica's watchers and, when replicas share a queue, to theirs.
    pub fn publish(&self, id: &str, event: JobEvent) {
        if let Some(out) = self.outbox.get() {
            let msg = match &event {
                // The store holds the final view; the others read it from there.
                JobEvent::Finished { .. } => Outgoing::Finished { job: id.into() },
                _ => Outgoing::Event {
                    job: id.into(),
                    event: event.clone(),
                },
            };
            let _ = out.send(msg);
        }
        self.publish_local(id, event);
    }

    /// Publishes to this replica's watchers only (events that came from another replica).
    /// A job nobody watches here has no channel, and gets none: a watch subscribes first.
    pub fn publish_local(&self, id: &str, event: JobEvent) {
        let tx = self.channels.lock().expect("hub lock").get(id).cloned();
        if let Some(tx) = tx {
            let _ = tx.send(event);
        }
    }

    /// Whether anyone on this replica watches the job.
    pub fn watched(&self, id: &str) -> bool {
        self.channels
            .lock()
            .expect("hub lock")
            .get(id)
            .is_some_and(|tx| tx.receiver_count() > 0)
    }

    /// The jobs someone on this replica watches.
    pub fn watched_ids(&self) -> Vec<String> {
        self.channels
            .lock()
            .expect("hub lock")
            .iter()
            .filter(|(_, tx)| tx.receiver_count() > 0)
            .map(|(id, _)| id.clone())
            .collect()
    }

    /// Sends what other replicas must hear (a queued job, a cancel) when there are any.
    pub fn tell_replicas(&self, msg: Outgoing) {
        if let Some(out) = self.outbox.get() {
            let _ = out.send(msg);
        }
    }

    pub fn set_outbox(&self, out: mpsc::UnboundedSender<Outgoing>) {
        let _ = self.outbox.set(out);
    }

    /// Drops the channel after the terminal event; receivers still drain what was sent.
    pub fn close(&self, id: &str) {
        self.channels.lock().expect("hub lock").remove(id);
    }

    /// Drops the channel of a job nobody watches any more (a watch that ended early), so
    /// that channels of jobs that never run here do not pile up.
    pub fn forget_unwatched(&self, id: &str) {
        let mut map = self.channels.lock().expect("hub lock");
        if map.get(id).is_some_and(|tx| tx.receiver_count() == 0) {
            map.remove(id);
        }
    }
}

/// What one replica tells the others (over notify.rs's LISTEN/NOTIFY channel).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "k", rename_all = "snake_case")]
pub enum Outgoing {
    /// `n` jobs were queued: wake an idle worker, or all of them for several.
    Queued {
        /// (Absent from replicas older than the count: one.)
        #[serde(default = "one")]
        n: u64,
    },
    /// Cancel this job if you run it.
    Cancel { job: String },
    /// A started or progress event of a job.
    Event { job: String, event: JobEvent },
    /// The job reached a terminal state (read it from the store).
    Finished { job: String },
}

fn one() -> u64 {
    1
}

#[cfg(test)]
mod tests {
    use super::*;

    fn progress(i: u64) -> JobEvent {
        JobEvent::Progress(ProgressView {
            fraction: 0.0,
            simulated_time: 0.0,
            segment: None,
            tracking_error: None,
            steps_per_second: 0.0,
            steps: i,
            fit: None,
        })
    }

    /// A subscriber that reads only after 10x the channel capacity of progress ticks misses
    /// ticks (Lagged) but still receives the terminal event, last.
    #[tokio::test]
    async fn a_slow_subscriber_misses_ticks_but_never_the_end() {
        let hub = Hub::default();
        let mut rx = hub.subscribe("j");
        for i in 0..(10 * CAPACITY as u64) {
            hub.publish("j", progress(i));
        }
        hub.publish(
            "j",
            JobEvent::Finished {
                state: crate::job::JobState::Succeeded,
                summary: None,
                error: None,
                job: None,
            },
        );
        hub.close("j");
        let (mut seen, mut lagged, mut last) = (0, false, None);
        loop {
            match rx.recv().await {
                Ok(ev) => {
                    seen += 1;
                    last = Some(ev);
                }
                Err(broadcast::error::RecvError::Lagged(_)) => lagged = true,
                Err(broadcast::error::RecvError::Closed) => break,
            }
        }
        assert!(lagged && seen <= CAPACITY, "seen {seen}");
        assert!(matches!(last, Some(JobEvent::Finished { .. })), "{last:?}");
    }
}
