//! The typed messages of capsubot.v1 and the core's types, in both directions where a side
//! needs them: the server builds messages from results, the CLI reads them back into the
//! JSON shapes the HTTP API and `capsubot simulate` print.

use std::time::{Duration, SystemTime};

use capsubot_sim::result;
use capsubot_sim::spec::ProfileKind;

use crate::v1;

impl v1::JobState {
    /// The state as the HTTP API and the CLI write it (`queued`, ..., `cancelled`).
    pub fn name(self) -> &'static str {
        match self {
            v1::JobState::Unspecified => "unspecified",
            v1::JobState::Queued => "queued",
            v1::JobState::Running => "running",
            v1::JobState::Succeeded => "succeeded",
            v1::JobState::Failed => "failed",
            v1::JobState::Cancelled => "cancelled",
        }
    }
}

impl v1::JobKind {
    /// The kind as the HTTP API writes it (`simulation`, `database`, `fit`).
    pub fn name(self) -> &'static str {
        match self {
            v1::JobKind::Unspecified => "unspecified",
            v1::JobKind::Simulation => "simulation",
            v1::JobKind::Database => "database",
            v1::JobKind::Fit => "fit",
        }
    }
}

impl v1::Job {
    /// Wall time from start to finish, once both are known.
    pub fn wall_time(&self) -> Option<Duration> {
        let start = SystemTime::try_from(self.start_time?).ok()?;
        let finish = SystemTime::try_from(self.finish_time?).ok()?;
        finish.duration_since(start).ok()
    }
}

/// A Timestamp from an RFC 3339 time as the store writes it; `None` for an unparsable one.
pub fn timestamp(rfc3339: &str) -> Option<prost_types::Timestamp> {
    humantime::parse_rfc3339_weak(rfc3339)
        .ok()
        .map(prost_types::Timestamp::from)
}

/// An RFC 3339 time (UTC, milliseconds) of a Timestamp, or "" without one.
pub fn rfc3339(ts: Option<prost_types::Timestamp>) -> String {
    ts.and_then(|t| SystemTime::try_from(t).ok())
        .map(|t| humantime::format_rfc3339_millis(t).to_string())
        .unwrap_or_default()
}

impl From<ProfileKind> for v1::ProfileKind {
    fn from(p: ProfileKind) -> Self {
        match p {
            ProfileKind::UtorqueForward => v1::ProfileKind::UtorqueForward,
            ProfileKind::UtorqueBackward => v1::ProfileKind::UtorqueBackward,
            ProfileKind::ContrariumForward => v1::ProfileKind::ContrariumForward,
            ProfileKind::ContrariumBackward => v1::ProfileKind::ContrariumBackward,
        }
    }
}

impl From<&result::Summary> for v1::Summary {
    fn from(s: &result::Summary) -> Self {
        let f = s.final_state;
        v1::Summary {
            duration: s.duration,
            final_state: Some(v1::FinalState {
                capsule_position: f.capsule_position,
                capsule_velocity: f.capsule_velocity,
                inner_position: f.inner_position,
                inner_velocity: f.inner_velocity,
            }),
            relative_position_min: s.relative_position_min,
            relative_position_max: s.relative_position_max,
            peak_force: s.peak_force,
            energy: s.energy,
            energy_absolute: s.energy_absolute,
            saturated_time: s.saturated_time,
            steps: s.steps,
            rejected_steps: s.rejected_steps,
            evaluations: s.evaluations,
            event_count: s.event_count,
            implicit_steps: s.implicit_steps,
            method_switches: s.method_switches,
            tracking: s.tracking.map(|t| v1::Tracking {
                rms_error: t.rms_error,
                max_abs_error: t.max_abs_error,
                final_error: t.final_error,
            }),
            inner_tracking: s.inner_tracking.map(|t| v1::InnerTracking {
                rms_error: t.rms_error,
                max_abs_error: t.max_abs_error,
            }),
            linear_comparison: s.linear_comparison.as_ref().map(|l| v1::LinearComparison {
                max_abs_difference: l.max_abs_difference,
                rms_difference: l.rms_difference,
                threshold: l.threshold,
                exceeds_threshold_at: l.exceeds_threshold_at,
                final_capsule_position: l.final_capsule_position,
                eigenvalues: l
                    .eigenvalues
                    .iter()
                    .map(|&[re, im]| v1::Complex { re, im })
                    .collect(),
            }),
        }
    }
}

impl From<&v1::Summary> for result::Summary {
    fn from(s: &v1::Summary) -> Self {
        let f = s.final_state.unwrap_or_default();
        result::Summary {
            duration: s.duration,
            final_state: result::FinalState {
                capsule_position: f.capsule_position,
                capsule_velocity: f.capsule_velocity,
                inner_position: f.inner_position,
                inner_velocity: f.inner_velocity,
            },
            relative_position_min: s.relative_position_min,
            relative_position_max: s.relative_position_max,
            peak_force: s.peak_force,
            energy: s.energy,
            energy_absolute: s.energy_absolute,
            saturated_time: s.saturated_time,
            steps: s.steps,
            rejected_steps: s.rejected_steps,
            evaluations: s.evaluations,
            event_count: s.event_count,
            implicit_steps: s.implicit_steps,
            method_switches: s.method_switches,
            tracking: s.tracking.map(|t| result::Tracking {
                rms_error: t.rms_error,
                max_abs_error: t.max_abs_error,
                final_error: t.final_error,
            }),
            inner_tracking: s.inner_tracking.map(|t| result::InnerTracking {
                rms_error: t.rms_error,
                max_abs_error: t.max_abs_error,
            }),
            linear_comparison: s
                .linear_comparison
                .as_ref()
                .map(|l| result::LinearComparison {
                    max_abs_difference: l.max_abs_difference,
                    rms_difference: l.rms_difference,
                    threshold: l.threshold,
                    exceeds_threshold_at: l.exceeds_threshold_at,
                    final_capsule_position: l.final_capsule_position,
                    eigenvalues: l.eigenvalues.iter().map(|c| [c.re, c.im]).collect(),
                }),
        }
    }
}

impl From<&result::CycleRecord> for v1::Cycle {
    fn from(c: &result::CycleRecord) -> Self {
        v1::Cycle {
            profile: v1::ProfileKind::from(c.profile) as i32,
            accelerations: c.accelerations.clone(),
            start: c.start,
            duration: c.duration,
            step_durations: c.step_durations.clone(),
            capsule_displacement: c.capsule_displacement,
            nominal_displacement: c.nominal_displacement,
            relative_position_start: c.relative_position_start,
        }
    }
}

impl From<&result::SegmentRecord> for v1::Segment {
    fn from(s: &result::SegmentRecord) -> Self {
        v1::Segment {
            index: s.index as u32,
            start: s.start,
            end: s.end,
            desired_velocity: s.desired_velocity,
            chosen_velocity: s.chosen_velocity,
            profile: s.profile.map(|p| v1::ProfileKind::from(p) as i32),
            row: s.row.map(|r| r as u32),
            cycles: s.cycles,
            contrarium: s.contrarium,
            capsule_start: s.capsule_start,
            capsule_end: s.capsule_end,
        }
    }
}

impl From<&result::EventRecord> for v1::Event {
    fn from(e: &result::EventRecord) -> Self {
        v1::Event {
            time: e.t,
            contact: e.contact.clone(),
            mode: e.mode.clone(),
            speed: e.speed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_summary_survives_the_round_trip_through_its_message() {
        let s = result::Summary {
            duration: 2.5,
            final_state: result::FinalState {
                capsule_position: 0.0123,
                capsule_velocity: -1e-3,
                inner_position: 0.02,
                inner_velocity: 0.5,
            },
            relative_position_min: -0.009,
            relative_position_max: 0.0089,
            peak_force: 1.25,
            energy: 0.3,
            energy_absolute: 0.7,
            saturated_time: 0.01,
            steps: 1234,
            rejected_steps: 5,
            evaluations: 7000,
            event_count: 40,
            implicit_steps: 100,
            method_switches: 2,
            tracking: Some(result::Tracking {
                rms_error: 1e-4,
                max_abs_error: 3e-4,
                final_error: -2e-5,
            }),
            inner_tracking: None,
            linear_comparison: Some(result::LinearComparison {
                max_abs_difference: 2e-3,
                rms_difference: 1e-3,
                threshold: 1.8e-3,
                exceeds_threshold_at: Some(0.25),
                final_capsule_position: 0.01,
                eigenvalues: vec![[-5.0, 0.0], [0.0, 0.0]],
            }),
        };
        let back = result::Summary::from(&v1::Summary::from(&s));
        assert_eq!(back, s);
    }

    #[test]
    fn timestamps_keep_the_millisecond() {
        let t = "2026-12-16T17:03:04.567Z";
        assert_eq!(rfc3339(timestamp(t)), t);
        assert_eq!(rfc3339(None), "");
        assert!(timestamp("yesterday").is_none());
    }
}
