//! Prometheus metrics, kept as atomics and rendered as text on /metrics.

use std::fmt::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Upper bounds [s] of the job-duration histogram buckets.
const BUCKETS: [f64; 10] = [0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 60.0, 300.0, 1800.0];

#[derive(Debug, Default)]
pub struct Metrics {
    pub submitted: AtomicU64,
    pub deduplicated: AtomicU64,
    pub rejected_queue_full: AtomicU64,
    pub databases_built: AtomicU64,
    pub databases_reused: AtomicU64,
    pub steps: AtomicU64,
    pub rejected_limits: AtomicU64,
    pub connections_open: AtomicU64,
    pub connections_refused: AtomicU64,
    pub connections_timed_out: AtomicU64,
    /// Integration steps per second of the last finished job, as f64 bits.
    last_steps_per_second: AtomicU64,
    durations: Mutex<Histogram>,
}

#[derive(Debug, Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    count: u64,
    sum: f64,
}

impl Metrics {
    /// Records a finished run: wall time [s] and integration steps.
    pub fn job_finished(&self, seconds: f64, steps: u64) {
        self.steps.fetch_add(steps, Ordering::Relaxed);
        if seconds > 0.0 {
            self.last_steps_per_second
                .store((steps as f64 / seconds).to_bits(), Ordering::Relaxed);
        }
        let mut h = self.durations.lock().expect("metrics lock");
        for (i, b) in BUCKETS.iter().enumerate() {
            if seconds <= *b {
                h.counts[i] += 1;
            }
        }
        h.count += 1;
        h.sum += seconds;
    }

    /// The text exposition format; `states` are the job counts by state, `queued` the depth.
    pub fn render(
        &self,
        states: &[(crate::job::JobState, i64)],
        workers: usize,
        running_here: usize,
    ) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# HELP capsubot_jobs Jobs in the store by state.\n# TYPE capsubot_jobs gauge"
        );
        for st in crate::job::JobState::ALL {
            let n = states.iter().find(|(k, _)| *k == st).map_or(0, |(_, n)| *n);
            let _ = writeln!(s, "capsubot_jobs{{state=\"{st}\"}} {n}");
        }
        let queued = states
            .iter()
            .find(|(k, _)| *k == crate::job::JobState::Queued)
            .map_or(0, |(_, n)| *n);
        let _ = writeln!(
            s,
            "# HELP capsubot_queue_depth Queued jobs.\n# TYPE capsubot_queue_depth gauge\ncapsubot_queue_depth {queued}"
        );
        let _ = writeln!(
            s,
            "# HELP capsubot_workers Simulation workers of this server.\n# TYPE capsubot_workers gauge\ncapsubot_workers {workers}"
        );
        let _ = writeln!(
            s,
            "# HELP capsubot_jobs_running_here Jobs this server is running.\n# TYPE capsubot_jobs_running_here gauge\ncapsubot_jobs_running_here {running_here}"
        );
        let c = |s: &mut String, name: &str, help: &str, v: &AtomicU64| {
            let _ = writeln!(
                s,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}",
                v.load(Ordering::Relaxed)
            );
        };
        c(
            &mut s,
            "capsubot_jobs_submitted_total",
            "Jobs accepted.",
            &self.submitted,
        );
        c(
            &mut s,
            "capsubot_jobs_deduplicated_total",
            "Submissions answered with an existing job.",
            &self.deduplicated,
        );
        c(
            &mut s,
            "capsubot_jobs_rejected_queue_full_total",
            "Submissions refused because the queue was full.",
            &self.rejected_queue_full,
        );
        c(
            &mut s,
            "capsubot_databases_built_total",
            "Profile databases built.",
            &self.databases_built,
        );
        c(
            &mut s,
            "capsubot_databases_reused_total",
            "Profile databases taken from the store.",
            &self.databases_reused,
        );
        c(
            &mut s,
            "capsubot_integration_steps_total",
            "Integration steps of finished runs.",
            &self.steps,
        );
        c(
            &mut s,
            "capsubot_jobs_rejected_limits_total",
            "Submissions refused at the door by an estimate (steps, result bytes, database rows).",
            &self.rejected_limits,
        );
        c(
            &mut s,
            "capsubot_connections_refused_total",
            "Connections closed at once because max-connections were open.",
            &self.connections_refused,
        );
        c(
            &mut s,
            "capsubot_connections_timed_out_total",
            "Connections closed by the header or idle timeout.",
            &self.connections_timed_out,
        );
        let _ = writeln!(
            s,
            "# HELP capsubot_connections_open Open client connections.\n# TYPE capsubot_connections_open gauge\ncapsubot_connections_open {}",
            self.connections_open.load(Ordering::Relaxed)
        );
        let sps = f64::from_bits(self.last_steps_per_second.load(Ordering::Relaxed));
        let _ = writeln!(
            s,
            "# HELP capsubot_integration_steps_per_second Steps per second of the last finished run.\n\
             # TYPE capsubot_integration_steps_per_second gauge\ncapsubot_integration_steps_per_second {sps}"
        );
        let h = self.durations.lock().expect("metrics lock");
        let _ = writeln!(
            s,
            "# HELP capsubot_job_duration_seconds Wall time of job runs.\n# TYPE capsubot_job_duration_seconds histogram"
        );
        for (i, b) in BUCKETS.iter().enumerate() {
            let _ = writeln!(
                s,
                "capsubot_job_duration_seconds_bucket{{le=\"{b}\"}} {}",
                h.counts[i]
            );
        }
        let _ = writeln!(
            s,
            "capsubot_job_duration_seconds_bucket{{le=\"+Inf\"}} {}",
            h.count
        );
        let _ = writeln!(
            s,
            "capsubot_job_duration_seconds_sum {}\ncapsubot_job_duration_seconds_count {}",
            h.sum, h.count
        );
        s
    }
}
