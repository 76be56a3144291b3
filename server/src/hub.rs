//! Live job events. Streams are lossy views: the database holds the truth. A watcher first
//! gets a snapshot from the store, then live events from a broadcast channel, then the
//! terminal event; a lagging watcher skips progress ticks but never the terminal event.

use std::collections::HashMap;
use std::sync::Mutex;

use std::sync::OnceLock;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;

use crate::error::{ApiError, ApiResult};
use crate::job::JobState;
use crate::service::{AppState, JobView};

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
    outbox: OnceLock<mpsc::UnboundedSender<crate::notify::Outgoing>>,
}

/// Events a job's channel holds for a slow watcher, which then skips progress ticks (never the
/// terminal event, the last one sent). Every watched job's channel allocates its slots at
/// once (about 130 B each): 20 000 watched jobs at 64 slots held 170 MB, at 16 about 40 MB.
const CAPACITY: usize = 16;

/// How often the store is asked which watched jobs have ended.
const STORE_CHECK: Duration = Duration::from_secs(2);

/// Watched jobs asked about in one statement.
const CHECK_BATCH: usize = 500;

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
                JobEvent::Finished { .. } => crate::notify::Outgoing::Finished { job: id.into() },
                _ => crate::notify::Outgoing::Event {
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
    pub fn tell_replicas(&self, msg: crate::notify::Outgoing) {
        if let Some(out) = self.outbox.get() {
            let _ = out.send(msg);
        }
    }

    pub fn set_outbox(&self, out: mpsc::UnboundedSender<crate::notify::Outgoing>) {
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

/// The event sequence for a job: snapshot, live events, terminal event. Reads the job once
/// (an unknown job is an error before any stream exists); a finished job's sequence is its
/// snapshot and its terminal event, from that one read.
pub async fn watch(state: AppState, id: String) -> ApiResult<ReceiverStream<JobEvent>> {
    // Subscribe before reading, so that an end between the two is not missed.
    let live = state.hub.subscribe(&id);
    match state.job_view(&id).await {
        Ok(snapshot) => Ok(follow(state, id, live, snapshot)),
        Err(e) => {
            drop(live);
            state.hub.forget_unwatched(&id);
            Err(e)
        }
    }
}

/// [`watch`] for several jobs, with their snapshots read in one statement; an unknown id is an
/// error before any stream exists.
pub async fn watch_many(
    state: AppState,
    ids: &[&str],
) -> ApiResult<Vec<(String, ReceiverStream<JobEvent>)>> {
    let live: Vec<_> = ids.iter().map(|id| state.hub.subscribe(id)).collect();
    let read = state.store.jobs_among(ids, false).await;
    let rows: HashMap<String, crate::store::JobRow> = match read {
        Ok(rows) => rows.into_iter().map(|r| (r.id.clone(), r)).collect(),
        Err(e) => {
            drop(live);
            ids.iter().for_each(|id| state.hub.forget_unwatched(id));
            return Err(e);
        }
    };
    if let Some(missing) = ids.iter().find(|id| !rows.contains_key(**id)) {
        let missing = ApiError::NotFound(format!("job {missing}"));
        drop(live);
        ids.iter().for_each(|id| state.hub.forget_unwatched(id));
        return Err(missing);
    }
    Ok(ids
        .iter()
        .zip(live)
        .map(|(id, live)| {
            // (An id given twice is followed twice, as before.)
            let snapshot = JobView::from(rows[*id].clone());
            let id = id.to_string();
            (id.clone(), follow(state.clone(), id, live, snapshot))
        })
        .collect())
}

/// The events of a job after its `snapshot`, read after `live` was subscribed.
fn follow(
    state: AppState,
    id: String,
    live: broadcast::Receiver<JobEvent>,
    snapshot: JobView,
) -> ReceiverStream<JobEvent> {
    let (tx, rx) = mpsc::channel(16);
    if snapshot.state.is_terminal() {
        drop(live);
        state.hub.forget_unwatched(&id);
        let finished = JobEvent::finished_from(&snapshot);
        let _ = tx.try_send(JobEvent::Snapshot(Box::new(snapshot)));
        let _ = tx.try_send(finished);
        return ReceiverStream::new(rx);
    }
    tokio::spawn(async move {
        if tx
            .send(JobEvent::Snapshot(Box::new(snapshot)))
            .await
            .is_err()
        {
            return;
        }
        let mut live = live;
        while let Some(ev) = next_event(&state, &id, &mut live).await {
            let done = matches!(ev, JobEvent::Finished { .. });
            if tx.send(ev).await.is_err() || done {
                return;
            }
        }
    });
    ReceiverStream::new(rx)
}

/// Asks the store, every [`STORE_CHECK`], which of the jobs watched on this replica have
/// ended, and sends each one's terminal event to its watchers: the end of a job run by another
/// replica whose message was lost (NOTIFY keeps nothing), or one that ended while its channel
/// was being made. One statement per [`CHECK_BATCH`] watched jobs, however many watch them:
/// 200 streams of 100 jobs each used to ask 10 000 times a second.
pub async fn check_watched(state: AppState) {
    let mut tick = tokio::time::interval(STORE_CHECK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let ids = state.hub.watched_ids();
        for batch in ids.chunks(CHECK_BATCH) {
            let batch: Vec<&str> = batch.iter().map(String::as_str).collect();
            match state.store.jobs_among(&batch, true).await {
                Ok(ended) => {
                    for row in ended {
                        let job = JobView::from(row);
                        state
                            .hub
                            .publish_local(&job.id, JobEvent::finished_from(&job));
                        state.hub.close(&job.id);
                    }
                }
                Err(e) => {
                    tracing::warn!(error = %e, "checking watched jobs failed; retrying");
                    break;
                }
            }
        }
    }
}

/// The next event of a job that had not ended when `live` was subscribed: a live event, or
/// the terminal event (from this replica's worker, from another replica, or from
/// [`check_watched`]). None when the job vanished, the store cannot be read, or the server is
/// shutting down.
pub async fn next_event(
    state: &AppState,
    id: &str,
    live: &mut broadcast::Receiver<JobEvent>,
) -> Option<JobEvent> {
    let mut stop = state.stop.clone();
    loop {
        let next = tokio::select! {
            ev = live.recv() => ev,
            // Shutting down: the watch ends here (a stream closes cleanly, a `?wait` answers
            // the job as it is) instead of holding the connection until the process exits.
            _ = async {
                if stop.wait_for(|s| *s).await.is_err() {
                    std::future::pending::<()>().await;
                }
            } => return None,
        };
        match next {
            Ok(ev) => return Some(ev),
            Err(broadcast::error::RecvError::Lagged(_)) => continue,
            Err(broadcast::error::RecvError::Closed) => {
                // The channel went away without our seeing the end: the store knows it.
                match state.job_view(id).await {
                    Ok(job) if job.state.is_terminal() => {
                        return Some(JobEvent::finished_from(&job));
                    }
                    Ok(_) => *live = state.hub.subscribe(id),
                    Err(_) => return None,
                }
            }
        }
    }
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
