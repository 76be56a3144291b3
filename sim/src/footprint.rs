//! What a job's result will hold, estimated from its spec before it runs: servers admit or
//! refuse work by it, and bound a running job by the same measure.
//!
//! The measure is the size of the result document as served (JSON): every series value
//! costs at most [`BYTES_PER_VALUE`] (the shortest round-trip f64 is at most 24 characters,
//! plus a separator), every cycle, segment or event record about [`BYTES_PER_RECORD`].
//! The in-memory and stored forms (8 bytes a value) are smaller.

use crate::profile;
use crate::runner::nominal_duration;
use crate::spec::{
    FrictionSpec, GridSpec, InputKind, JobSpec, ProfileKind, grid_count, grid_value,
};

/// Bytes of one series value in the served JSON document (upper bound).
pub const BYTES_PER_VALUE: u64 = 25;
/// Bytes of one cycle/segment/event record in the served JSON document (typical).
pub const BYTES_PER_RECORD: u64 = 400;

/// Mode-switch events allowed for in the estimate, per cycle.
pub const EVENTS_PER_CYCLE: u64 = 8;

/// Sizes of a result: series samples and columns, and records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Footprint {
    pub samples: u64,
    pub columns: u64,
    /// Cycle, segment and event records expected. Events cannot be known before the run;
    /// the estimate allows [`EVENTS_PER_CYCLE`] a cycle (a stick-slip cycle has four to six).
    pub records: u64,
}

impl Footprint {
    /// Size of the served result document [bytes].
    pub fn bytes(&self) -> u64 {
        self.samples
            .saturating_mul(self.columns)
            .saturating_mul(BYTES_PER_VALUE)
            .saturating_add(self.records.saturating_mul(BYTES_PER_RECORD))
    }
}

/// Series columns of a job: ten, plus one per LuGre contact, four for a linear comparison
/// and one for a measured inner position.
pub fn columns(spec: &JobSpec) -> u64 {
    let lugre = |f: &FrictionSpec| u64::from(matches!(f, FrictionSpec::Lugre { .. }));
    let linear = if spec.linear_comparison.is_some() {
        4
    } else {
        0
    };
    let measured = spec
        .sensors
        .as_ref()
        .map_or(0, |s| u64::from(s.inner_position.is_some()));
    10 + lugre(&spec.friction.ground) + lugre(&spec.friction.inner) + linear + measured
}

/// Footprint of a normalized job, before it runs.
pub fn estimate(spec: &JobSpec) -> Footprint {
    let duration = nominal_duration(spec);
    let samples = to_count(duration / spec.integrator.output_dt) + 1;
    let records = match (&spec.path, &spec.motion) {
        // A replayed input has no cycles or segments; its events are bounded like a cycle's
        // per input segment (each may switch every contact a few times).
        _ if spec.input.is_some() => {
            let segments = spec.input.as_ref().map_or(0, |i| {
                let (InputKind::InnerAcceleration(rows) | InputKind::Force(rows)) = i.kind();
                rows.len() as u64
            });
            segments.saturating_add(1).saturating_mul(EVENTS_PER_CYCLE)
        }
        (Some(_), _) => {
            let shortest = shortest_cycle(spec, &spec.planner.utorque_grid, true)
                .min(shortest_cycle(spec, &spec.planner.contrarium_grid, false));
            let segments = to_count(duration / spec.planner.segment_time) + 1;
            let cycles = to_count(duration / shortest);
            segments.saturating_add(cycles.saturating_mul(1 + EVENTS_PER_CYCLE))
        }
        (None, Some(blocks)) => {
            let dp =
                profile::design_plant(&spec.plant, &spec.friction.ground, Some(&spec.actuator));
            let mut left = duration;
            let mut n = 0u64;
            for b in blocks {
                let kind = b.design.unwrap_or(spec.planner.design);
                let ct = profile::design(&dp, b.profile, &b.accelerations, kind, None).cycle_time;
                let fit = if ct > 0.0 { to_count(left / ct) + 1 } else { 1 };
                let run = u64::from(b.cycles).min(fit);
                n = n.saturating_add(run);
                left -= run as f64 * ct;
                if left <= 0.0 {
                    break;
                }
            }
            n.saturating_mul(1 + EVENTS_PER_CYCLE)
        }
        (None, None) => 0,
    };
    Footprint {
        samples,
        columns: columns(spec),
        records,
    }
}

/// The shortest cycle [s] of a grid: its strongest corner (largest magnitudes).
fn shortest_cycle(spec: &JobSpec, g: &GridSpec, utorque: bool) -> f64 {
    let dp = profile::design_plant(&spec.plant, &spec.friction.ground, Some(&spec.actuator));
    let (s, b) = (
        grid_value(g.small, grid_count(g.small) - 1),
        grid_value(g.big, grid_count(g.big) - 1),
    );
    let (profile, acc) = if utorque {
        (ProfileKind::UtorqueForward, vec![s, b, b, s])
    } else {
        (ProfileKind::ContrariumForward, vec![b, s])
    };
    let ct = profile::design(&dp, profile, &acc, spec.planner.design, None).cycle_time;
    if ct.is_finite() && ct > 0.0 {
        ct
    } else {
        f64::INFINITY
    }
}

fn to_count(x: f64) -> u64 {
    if x.is_nan() || x <= 0.0 {
        0
    } else if x >= u64::MAX as f64 {
        u64::MAX
    } else {
        x.floor() as u64
    }
}

/// Rows of one grid: small values x big values.
pub fn grid_rows(g: &GridSpec) -> u64 {
    (grid_count(g.small) as u64) * (grid_count(g.big) as u64)
}

/// Rows of a database spec's two grids.
pub fn database_rows(utorque: &GridSpec, contrarium: &GridSpec) -> u64 {
    grid_rows(utorque) + grid_rows(contrarium)
}
