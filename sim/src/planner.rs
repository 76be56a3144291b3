//! Two-stage control, first stage (ch. 4): per segment of length T, the desired mean
//! velocity (4.12)/(4.13) and the choice of profile and database row (4.15)-(4.17).

use crate::database::{Database, Row};
use crate::spec::{ProfileKind, Selection};

/// What one segment will run.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentPlan {
    /// Desired mean velocity over the time available [m/s].
    pub desired_velocity: f64,
    /// Mean velocity the plan nominally achieves [m/s].
    pub chosen_velocity: f64,
    /// A contrarium cycle first (profile, row index), to bring the IM to the other end.
    pub contrarium: Option<(ProfileKind, usize)>,
    /// Then `cycles` utorque cycles of a row (profile, row index, cycles).
    pub utorque: Option<(ProfileKind, usize, u32)>,
}

/// Whole number of cycles of length `cycle` [s] that fit in `time` [s], (4.17), with a
/// tolerance so that a cycle that fits exactly is not lost to rounding.
pub fn cycles_in(time: f64, cycle: f64) -> u32 {
    if cycle.is_nan() || cycle <= 0.0 || time <= 0.0 {
        return 0;
    }
    let n = (time / cycle * (1.0 + 1e-12)).floor();
    n.clamp(0.0, u32::MAX as f64) as u32
}

/// Plans one segment.
///
/// * `desired` [m]: displacement wanted by the segment end ((4.12) open loop: from the
///   desired path alone; (4.13) corrected, closed loop: from the simulated position).
/// * `time` [s]: time available until the segment end.
/// * `side`: the IM's current end, -1 (x_r = -k) or +1.
///
/// A contrarium cycle is inserted when the direction needs the IM at the other end; the
/// plan with it is compared against holding still, and the better nominal end error wins.
pub fn plan_segment(
    db: &Database,
    selection: Selection,
    desired: f64,
    time: f64,
    side: f64,
) -> SegmentPlan {
    let desired_velocity = if time > 0.0 { desired / time } else { 0.0 };
    let hold = SegmentPlan {
        desired_velocity,
        chosen_velocity: 0.0,
        contrarium: None,
        utorque: None,
    };
    if desired == 0.0 || time <= 0.0 {
        return hold;
    }
    let dir = desired.signum();
    let (utorque, contrarium) = if dir > 0.0 {
        (ProfileKind::UtorqueForward, ProfileKind::ContrariumForward)
    } else {
        (
            ProfileKind::UtorqueBackward,
            ProfileKind::ContrariumBackward,
        )
    };
    let needed_side = -dir;
    let mut left = desired;
    let mut t_left = time;
    let mut c_choice = None;
    if side != needed_side {
        // (4.16) corrected: the contrarium row nearest the desired mean velocity.
        let Some(j) = nearest_velocity(&db.contrarium, desired_velocity * dir) else {
            return hold;
        };
        let r = &db.contrarium[j];
        left -= dir * r.displacement;
        t_left -= r.cycle_time;
        c_choice = Some((contrarium, j));
    }
    let mut u_choice = None;
    let mut achieved = desired - left;
    if t_left > 0.0 {
        let pick = match selection {
            Selection::Displacement => nearest_displacement(&db.utorque, left * dir, t_left),
            Selection::MeanVelocity => nearest_velocity_or_hold(&db.utorque, left * dir / t_left),
        };
        if let Some(j) = pick {
            let n = cycles_in(t_left, db.utorque[j].cycle_time);
            if n > 0 {
                u_choice = Some((utorque, j, n));
                achieved += dir * f64::from(n) * db.utorque[j].displacement;
            }
        }
    }
    if c_choice.is_some() && (desired - achieved).abs() >= desired.abs() {
        return hold;
    }
    SegmentPlan {
        desired_velocity,
        chosen_velocity: achieved / time,
        contrarium: c_choice,
        utorque: u_choice,
    }
}

fn feasible(rows: &[Row]) -> impl Iterator<Item = (usize, &Row)> {
    rows.iter()
        .enumerate()
        .filter(|(_, r)| r.feasible && r.cycle_time > 0.0)
}

/// Feasible row whose average velocity is nearest `v` (first on ties).
fn nearest_velocity(rows: &[Row], v: f64) -> Option<usize> {
    let mut best: Option<(f64, usize)> = None;
    for (j, r) in feasible(rows) {
        let e = (v - r.average_velocity).abs();
        if best.is_none_or(|(b, _)| e < b) {
            best = Some((e, j));
        }
    }
    best.map(|(_, j)| j)
}

/// (4.15): nearest average velocity, where holding still (0 m/s) is a candidate too.
fn nearest_velocity_or_hold(rows: &[Row], v: f64) -> Option<usize> {
    let j = nearest_velocity(rows, v)?;
    if v.abs() < (v - rows[j].average_velocity).abs() {
        None
    } else {
        Some(j)
    }
}

/// The row whose whole cycles in `time` land nearest the displacement `d` (> 0); holding
/// still (0 m) is a candidate too.
fn nearest_displacement(rows: &[Row], d: f64, time: f64) -> Option<usize> {
    let mut best: (f64, Option<usize>) = (d.abs(), None);
    for (j, r) in feasible(rows) {
        let n = cycles_in(time, r.cycle_time);
        let e = (d - f64::from(n) * r.displacement).abs();
        if e < best.0 {
            best = (e, Some(j));
        }
    }
    best.1
}
