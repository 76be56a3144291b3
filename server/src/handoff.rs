//! Idle workers of this replica, parked where a submission can hand them its job.
//!
//! A sequential submission used to cost two write transactions before its run (the insert,
//! then the claim of the worker it woke) and a wake-up across threads. A submission that
//! finds a worker parked here takes it, inserts its job already running under that worker's
//! lease (one statement, [`crate::store::Store::insert_handed`]) and passes the claimed job
//! over a channel. The store decides, in that same statement, whether the hand-over keeps
//! the queue's order (no ready queued job of at least the new job's priority); when it does
//! not, the job is queued as usual and the taken worker, its channel closed, claims.
//!
//! Invariant: a taken worker waits for its channel to be filled or closed, so a job inserted
//! as running under its lease always reaches it; the submission that took it runs on a task
//! of its own (not the request's), so a client that goes away cannot strand the job between
//! the insert and the hand-over.

use std::sync::Mutex;

use tokio::sync::oneshot;

use crate::store::Claimed;

/// The parked workers, most recently parked last (taken first: its caches are warm).
#[derive(Debug, Default)]
pub struct IdleWorkers {
    parked: Mutex<Parked>,
}

#[derive(Debug, Default)]
struct Parked {
    next: u64,
    workers: Vec<(u64, String, oneshot::Sender<Claimed>)>,
}

/// A parked worker's place: give it back with [`IdleWorkers::unpark`] when woken otherwise.
#[derive(Debug)]
pub struct Ticket(u64);

/// A worker taken by a submission: it waits until [`Taken::hand`] or until this is dropped.
#[derive(Debug)]
pub struct Taken {
    /// The worker's lease owner, `<instance>/w<index>`.
    pub owner: String,
    tx: oneshot::Sender<Claimed>,
}

impl Taken {
    /// Hands the job over; false when the worker is gone (its task ended: the job runs again
    /// after its lease expires, as any job of a worker that died).
    pub fn hand(self, claimed: Claimed) -> bool {
        self.tx.send(claimed).is_ok()
    }
}

impl IdleWorkers {
    /// Parks a worker: returns its place and the channel a job may arrive on.
    pub fn park(&self, owner: &str) -> (Ticket, oneshot::Receiver<Claimed>) {
        let (tx, rx) = oneshot::channel();
        let mut p = self.parked.lock().expect("parked lock");
        let ticket = p.next;
        p.next += 1;
        p.workers.push((ticket, owner.to_string(), tx));
        (Ticket(ticket), rx)
    }

    /// Leaves the parking; false when a submission took the worker first (it must then wait
    /// for its channel).
    pub fn unpark(&self, ticket: Ticket) -> bool {
        let mut p = self.parked.lock().expect("parked lock");
        match p.workers.iter().position(|(t, ..)| *t == ticket.0) {
            Some(i) => {
                p.workers.remove(i);
                true
            }
            None => false,
        }
    }

    /// How many workers are parked now.
    pub fn count(&self) -> usize {
        self.parked.lock().expect("parked lock").workers.len()
    }

    /// Takes the most recently parked worker, if any.
    pub fn take(&self) -> Option<Taken> {
        let mut p = self.parked.lock().expect("parked lock");
        p.workers.pop().map(|(_, owner, tx)| Taken { owner, tx })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_submission_takes_the_last_parked_worker_and_an_unparked_one_is_not_taken() {
        let idle = IdleWorkers::default();
        let (a, _rx_a) = idle.park("x/w0");
        let (b, _rx_b) = idle.park("x/w1");
        assert!(idle.unpark(b), "w1 was parked and not taken");
        let taken = idle.take().expect("w0 is parked");
        assert_eq!(taken.owner, "x/w0");
        assert!(
            !idle.unpark(a),
            "w0 was taken: it must wait for its channel"
        );
        assert!(idle.take().is_none());
    }

    #[test]
    fn a_taken_worker_learns_of_a_queued_job_by_its_closed_channel() {
        let idle = IdleWorkers::default();
        let (_t, mut rx) = idle.park("x/w0");
        drop(idle.take());
        assert!(matches!(
            rx.try_recv(),
            Err(oneshot::error::TryRecvError::Closed)
        ));
    }
}
