//! Claims of this replica's workers that ask at the same time, made in one statement.
//!
//! In a busy queue every worker claims again as soon as its job is done, and with several
//! workers a replica those claims come together: on PostgreSQL each was a statement and a
//! commit of its own, on SQLite a hop to the writer's thread. As in a group commit, the
//! worker that asks while no claim of this replica is in flight makes one
//! [`Store::claim_group`] for every worker waiting then, and those that ask meanwhile wait
//! for the next one. A worker that asks alone makes the same single claim as before.
//!
//! Invariant: every job a group statement claimed reaches the worker it was claimed for,
//! or goes back to the queue at once, its attempt unspent, when that worker stopped waiting.
//! The worker that makes the statement is never cancelled during it (worker loops await
//! their claims to the end); were it, the jobs would wait for their leases to expire, as a
//! single claim's would.

use std::sync::Mutex;

use tokio::sync::oneshot;

use crate::error::{ApiError, ApiResult};
use crate::metrics::Metrics;
use crate::store::{Claimed, Store};

type Answer = ApiResult<Option<Claimed>>;

/// The workers waiting for a claim, and the turn to make the next statement.
#[derive(Debug, Default)]
pub(crate) struct ClaimGroups {
    waiting: Mutex<Vec<(String, oneshot::Sender<Answer>)>>,
    turn: tokio::sync::Mutex<()>,
}

impl ClaimGroups {
    /// Claims the best ready job for `owner` (None: none is ready), alone or in a group.
    pub(crate) async fn claim(
        &self,
        store: &Store,
        metrics: &Metrics,
        owner: &str,
        lease_ms: i64,
    ) -> Answer {
        let (tx, mut rx) = oneshot::channel();
        self.waiting
            .lock()
            .expect("claim waiters lock")
            .push((owner.to_string(), tx));
        let turn = self.turn.lock().await;
        // Whoever took the waiting list answered every worker in it before giving the turn
        // up; a worker not answered by then is still in the list and leads the next group.
        match rx.try_recv() {
            Ok(answer) => return answer,
            Err(oneshot::error::TryRecvError::Closed) => {
                return Err(ApiError::Internal("a group claim was interrupted".into()));
            }
            Err(oneshot::error::TryRecvError::Empty) => {}
        }
        let group = std::mem::take(&mut *self.waiting.lock().expect("claim waiters lock"));
        let owners: Vec<&str> = group.iter().map(|(o, _)| o.as_str()).collect();
        metrics.claim_statements.inc();
        match store.claim_group(&owners, lease_ms).await {
            Ok(claims) => {
                metrics.jobs_claimed.inc_by(claims.len() as u64);
                // The claims come in the owners' order and go to the first of them.
                let mut claims = claims.into_iter();
                for (owner, answer) in group {
                    if let Err(Ok(Some(unwanted))) = answer.send(Ok(claims.next())) {
                        requeue(store, &owner, unwanted).await;
                    }
                }
            }
            Err(e) => {
                let reason = e.to_string();
                for (_, answer) in group {
                    let _ = answer.send(Err(ApiError::Internal(reason.clone())));
                }
            }
        }
        drop(turn);
        rx.try_recv()
            .unwrap_or_else(|_| Err(ApiError::Internal("a group claim lost its answer".into())))
    }
}

/// A job claimed for a worker that stopped waiting goes back to the queue now, not when its
/// lease expires.
async fn requeue(store: &Store, owner: &str, claimed: Claimed) {
    if let Err(e) = store.requeue_unspent(&claimed.job.id, owner).await {
        tracing::warn!(error = %e, job = %claimed.job.id, "a claimed job nobody waited for stays running until its lease expires");
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use super::*;
    use crate::job::{JobKind, JobState};
    use crate::store::NewJob;

    async fn store_with_jobs(n: u32) -> (Store, std::path::PathBuf) {
        let dir = std::env::temp_dir().join(format!(
            "capsubot-claims-{}-{}",
            std::process::id(),
            crate::store::now_ms()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let store = Store::open(&format!("sqlite://{}", dir.join("t.db").display()))
            .await
            .unwrap();
        for i in 0..n {
            let job = NewJob {
                id: format!("job-{i}"),
                created_at: i64::from(i),
                ..NewJob::new(
                    JobKind::Simulation,
                    format!("job {i}"),
                    "{}".into(),
                    format!("hash-{i}"),
                    ["coulomb", "none"],
                    3,
                )
            };
            store
                .insert_jobs(&[job], 100)
                .await
                .unwrap()
                .pop()
                .unwrap()
                .unwrap();
        }
        (store, dir)
    }

    /// Waits until `n` workers are in the waiting list; their owners in the list's order.
    async fn until_waiting(groups: &ClaimGroups, n: usize) -> Vec<String> {
        loop {
            let owners: Vec<_> = groups
                .waiting
                .lock()
                .unwrap()
                .iter()
                .map(|(o, _)| o.clone())
                .collect();
            if owners.len() >= n {
                return owners;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }

    type Shared = (Arc<ClaimGroups>, Arc<Store>, Arc<Metrics>);

    /// A worker asking for a job on a task of its own.
    fn ask(shared: &Shared, owner: &'static str) -> tokio::task::JoinHandle<Answer> {
        let (groups, store, metrics) = shared.clone();
        tokio::spawn(async move { groups.claim(&store, &metrics, owner, 10_000).await })
    }

    async fn shared_with_jobs(n: u32) -> (Shared, std::path::PathBuf) {
        let (store, dir) = store_with_jobs(n).await;
        let shared = (
            Arc::new(ClaimGroups::default()),
            Arc::new(store),
            Arc::new(Metrics::default()),
        );
        (shared, dir)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn workers_that_ask_during_a_claim_share_the_next_statement() {
        let (shared, dir) = shared_with_jobs(4).await;
        let (groups, store, metrics) = &shared;
        // A claim in flight: the turn is taken.
        let turn = groups.turn.lock().await;
        let asks: Vec<_> = ["a", "b", "c"].map(|owner| ask(&shared, owner)).into();
        let order = until_waiting(groups, 3).await;
        drop(turn);
        let mut got = Vec::new();
        for ask in asks {
            let claimed = ask.await.unwrap().unwrap().expect("a job for each");
            assert_eq!(claimed.job.state, JobState::Running);
            assert!(claimed.more, "job 3 is still ready");
            got.push((claimed.job.worker.unwrap(), claimed.job.id));
        }
        // The best job to the first to ask, and so on.
        got.sort_by_key(|(worker, _)| order.iter().position(|o| o == worker));
        let ids: Vec<_> = got.iter().map(|(_, id)| id.as_str()).collect();
        assert_eq!(ids, ["job-0", "job-1", "job-2"]);
        assert_eq!(
            metrics.claim_statements.get(),
            1,
            "one statement for the three"
        );
        assert_eq!(metrics.jobs_claimed.get(), 3);
        // A worker asking alone makes a claim of its own; an empty queue answers None.
        let last = groups.claim(store, metrics, "d", 10_000).await.unwrap();
        assert_eq!(last.map(|c| c.job.id).as_deref(), Some("job-3"));
        let none = groups.claim(store, metrics, "e", 10_000).await.unwrap();
        assert!(none.is_none());
        assert_eq!(metrics.claim_statements.get(), 3);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_job_claimed_for_a_worker_that_stopped_waiting_goes_back_to_the_queue() {
        let (shared, dir) = shared_with_jobs(2).await;
        let (groups, store, metrics) = &shared;
        let turn = groups.turn.lock().await;
        let a = ask(&shared, "a");
        until_waiting(groups, 1).await;
        let b = ask(&shared, "b");
        until_waiting(groups, 2).await;
        // b gives up while waiting for its turn: its answer has no receiver.
        b.abort();
        assert!(b.await.unwrap_err().is_cancelled());
        drop(turn);
        let claimed = a.await.unwrap().unwrap().expect("a's job");
        assert_eq!(claimed.job.id, "job-0");
        assert_eq!(
            metrics.jobs_claimed.get(),
            2,
            "one statement claimed for both"
        );
        let unwanted = store.get_job("job-1").await.unwrap();
        assert_eq!(unwanted.state, JobState::Queued, "b's job is queued again");
        assert_eq!(unwanted.attempts, 0, "its attempt unspent");
        let next = groups.claim(store, metrics, "c", 10_000).await.unwrap();
        assert_eq!(next.map(|c| c.job.id).as_deref(), Some("job-1"));
        let _ = std::fs::remove_dir_all(dir);
    }
}
