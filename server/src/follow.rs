//! Following jobs: a snapshot from the store, then the hub's live events, then the terminal
//! event, for SSE, gRPC streams and `?wait`; and the background check that ends the watches
//! of jobs another replica finished while its notice was lost.

use std::collections::HashMap;
use std::time::Duration;

use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;

use crate::error::{ApiError, ApiResult};
use crate::hub::JobEvent;
use crate::state::AppState;
use crate::view::JobView;

/// How often the store is asked which watched jobs have ended.
const STORE_CHECK: Duration = Duration::from_secs(2);

/// Watched jobs asked about in one statement.
const CHECK_BATCH: usize = 500;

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
