//! The memory reads of stored results may hold at once. A whole result, a CSV download, a
//! plot window or a dashboard page each reserve what they will hold (their estimate, in
//! bytes) before they read, and give it back when their answer is built; a read that cannot
//! get its share within [`READ_WAIT`] is refused with 503 (`/problems/reads-busy`) instead of
//! piling up. Without it ten concurrent reads of one large result held ten copies of it.

use std::time::Duration;

use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::{ApiError, ApiResult};

/// How long a read waits for its share of the budget before it is refused.
pub const READ_WAIT: Duration = Duration::from_secs(5);

/// One permit is this many bytes: the semaphore counts KiB, so that budgets of many GiB fit.
const UNIT: u64 = 1024;

/// The budget (`--read-memory-bytes`) as a semaphore of KiB.
#[derive(Debug)]
pub struct ReadBudget {
    permits: Arc<Semaphore>,
    total: u32,
}

impl ReadBudget {
    /// A budget of `bytes` [B] (at least one unit).
    pub fn new(bytes: u64) -> ReadBudget {
        let total = (bytes / UNIT).clamp(1, u64::from(u32::MAX >> 3)) as u32;
        ReadBudget {
            permits: Arc::new(Semaphore::new(total as usize)),
            total,
        }
    }

    /// Reserves `bytes` [B] for one read, waiting at most [`READ_WAIT`]. A read larger than the
    /// whole budget takes all of it, and so runs alone. `what` names the read in the refusal.
    /// The share is given back when the permit is dropped (a streamed answer holds it to its end).
    pub async fn reserve(&self, bytes: u64, what: &str) -> ApiResult<OwnedSemaphorePermit> {
        self.reserve_within(bytes, what, READ_WAIT).await
    }

    async fn reserve_within(
        &self,
        bytes: u64,
        what: &str,
        wait: Duration,
    ) -> ApiResult<OwnedSemaphorePermit> {
        let units = bytes.div_ceil(UNIT).clamp(1, u64::from(self.total)) as u32;
        match tokio::time::timeout(wait, self.permits.clone().acquire_many_owned(units)).await {
            Ok(Ok(permit)) => Ok(permit),
            Ok(Err(_)) => Err(ApiError::Unavailable),
            Err(_) => Err(ApiError::ReadsBusy(format!(
                "{what} needs {} KiB of the {} KiB read budget, and other reads held it for {:?}",
                units, self.total, wait
            ))),
        }
    }

    /// Bytes [B] reserved by reads in flight now.
    pub fn in_use(&self) -> u64 {
        u64::from(self.total).saturating_sub(self.permits.available_permits() as u64) * UNIT
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A read waits while others hold the budget, goes ahead once they are done, and one
    /// larger than the budget still runs (alone).
    #[tokio::test]
    async fn reads_share_the_budget_and_wait_their_turn() {
        let budget = std::sync::Arc::new(ReadBudget::new(10 * UNIT));
        let wait = Duration::from_millis(20);
        let first = budget.reserve(6 * UNIT, "a").await.unwrap();
        assert_eq!(budget.in_use(), 6 * UNIT);
        let refused = budget
            .reserve_within(6 * UNIT, "b", wait)
            .await
            .unwrap_err();
        assert!(matches!(refused, ApiError::ReadsBusy(_)), "{refused:?}");
        let small = budget.reserve_within(4 * UNIT, "c", wait).await.unwrap();
        // A waiting read goes ahead when the holder is done.
        let waiter = {
            let budget = budget.clone();
            tokio::spawn(async move { budget.reserve(6 * UNIT, "e").await.map(drop) })
        };
        tokio::task::yield_now().await;
        drop(first);
        waiter.await.unwrap().unwrap();
        drop(small);
        let huge = budget.reserve(1000 * UNIT, "d").await.unwrap();
        assert_eq!(budget.in_use(), 10 * UNIT);
        drop(huge);
        assert_eq!(budget.in_use(), 0);
    }
}
