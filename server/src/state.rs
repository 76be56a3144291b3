//! The application state every API, the workers and the background services share. Below
//! the operations (service.rs, whose `impl Shared` they are), the APIs and the workers.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::Notify;

use crate::config::Config;
use crate::hub::Hub;
use crate::metrics::Metrics;
use crate::stop::StopFlag;
use crate::store::Store;

/// Until when a running job's lease surely holds, by this process's monotonic clock: its
/// start or its last successful heartbeat, plus the lease, less a tenth of it for the time
/// between the statement and the reading here. A worker paused past it (SIGSTOP, a long
/// stall) may have lost the job to another replica, so it publishes no progress until a
/// heartbeat renews it (or finds the lease gone and stops the run).
#[derive(Debug)]
pub struct LeaseClock {
    epoch: std::time::Instant,
    /// Milliseconds after `epoch`.
    until_ms: AtomicU64,
    /// The lease less a tenth.
    holds_for: std::time::Duration,
}

impl LeaseClock {
    /// A lease taken at `at` for `lease`.
    pub fn new(at: std::time::Instant, lease: std::time::Duration) -> LeaseClock {
        let c = LeaseClock {
            epoch: at,
            until_ms: AtomicU64::new(0),
            holds_for: lease.saturating_sub(lease / 10),
        };
        c.renewed(at);
        c
    }

    /// A heartbeat sent at `sent` extended the lease.
    pub fn renewed(&self, sent: std::time::Instant) {
        let until = (sent + self.holds_for).saturating_duration_since(self.epoch);
        self.until_ms
            .fetch_max(until.as_millis() as u64, Ordering::Relaxed);
    }

    /// Whether the lease surely still holds now.
    pub fn held(&self) -> bool {
        let now = self.epoch.elapsed().as_millis() as u64;
        now < self.until_ms.load(Ordering::Relaxed)
    }
}

#[derive(Debug)]
pub struct Shared {
    pub config: Config,
    pub store: Store,
    pub hub: Hub,
    pub metrics: Metrics,
    /// This process's identity in lease owners: `<instance>/w<index>`.
    pub instance: String,
    /// Wakes idle workers when a job is queued.
    pub wake: Notify,
    /// Idle workers a plain submission can hand its job to.
    pub(crate) idle: crate::handoff::IdleWorkers,
    /// Claims of this server's workers that ask at once, made in one statement.
    pub(crate) claims: crate::claims::ClaimGroups,
    /// Stop flags of the jobs this server runs, by job id.
    pub running: Mutex<HashMap<String, Arc<StopFlag>>>,
    /// One lock per database key: workers of this replica that need the same missing
    /// database build it once (the store's key lock does the same across replicas).
    pub build_locks: Mutex<HashMap<String, Arc<tokio::sync::Mutex<()>>>>,
    pub shutting_down: AtomicBool,
    /// Wrong `/login` attempts by client address.
    pub logins: crate::auth::Logins,
    /// Turns true when the server starts shutting down: watches and `?wait`s end on it.
    pub stop: tokio::sync::watch::Receiver<bool>,
    /// The memory reads of stored results may hold at once (`--read-memory-bytes`).
    pub reads: crate::reads::ReadBudget,
}

pub type AppState = Arc<Shared>;
