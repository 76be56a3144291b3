//! Why a running job stops, and the flag its run polls: a cancel, a lost lease, a shutdown
//! or a limit raises a reason once; the first reason raised is the one reported.

use std::sync::atomic::{AtomicU8, Ordering};

/// Why a running job's observer should stop (`Run`: it should not).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Stop {
    Run = 0,
    Cancel = 1,
    LeaseLost = 2,
    Shutdown = 3,
    StepLimit = 4,
    ResultLimit = 5,
}

/// A running job's stop flag, shared by its worker, its heartbeat, the cancel paths and the
/// shutdown; polled by the run between steps.
#[derive(Debug)]
pub struct StopFlag(AtomicU8);

impl Default for StopFlag {
    fn default() -> StopFlag {
        StopFlag(AtomicU8::new(Stop::Run as u8))
    }
}

impl StopFlag {
    /// Asks the job to stop for `why`, unless a reason was raised already.
    pub fn raise(&self, why: Stop) {
        let _ = self.0.compare_exchange(
            Stop::Run as u8,
            why as u8,
            Ordering::SeqCst,
            Ordering::SeqCst,
        );
    }

    /// The reason raised, or `Run`.
    pub fn get(&self) -> Stop {
        match self.0.load(Ordering::SeqCst) {
            0 => Stop::Run,
            1 => Stop::Cancel,
            2 => Stop::LeaseLost,
            3 => Stop::Shutdown,
            4 => Stop::StepLimit,
            _ => Stop::ResultLimit,
        }
    }

    /// Whether no reason was raised yet: the run's hot poll (a relaxed load; the reason is
    /// read with [`StopFlag::get`] once it stops).
    pub fn running(&self) -> bool {
        self.0.load(Ordering::Relaxed) == Stop::Run as u8
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_reason_raised_is_kept() {
        let f = StopFlag::default();
        assert!(f.running());
        assert_eq!(f.get(), Stop::Run);
        f.raise(Stop::StepLimit);
        f.raise(Stop::Cancel);
        assert!(!f.running());
        assert_eq!(f.get(), Stop::StepLimit);
        for s in [
            Stop::Cancel,
            Stop::LeaseLost,
            Stop::Shutdown,
            Stop::ResultLimit,
        ] {
            let f = StopFlag::default();
            f.raise(s);
            assert_eq!(f.get(), s);
        }
    }
}
