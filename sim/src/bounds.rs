//! Plausible ranges of every physical spec field.
//!
//! A finite value can still be absurd (1e308 kg overflows every product it enters, 1e-300 s
//! makes a job of 1e300 steps). Each field gets a closed range wide enough for any capsule
//! robot from a millimetre pill to a metre-sized crawler, and narrow enough that products of
//! fields stay far from overflow. docs/spec-ranges.md lists the same table for users; the
//! test `bounds_table_matches_docs` keeps the two in step.

use crate::error::{Result, SimError};

/// A closed range [lo, hi] in the field's SI unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bound {
    pub lo: f64,
    pub hi: f64,
    /// SI unit, for messages and docs ("kg", "m/s^2", "-" for dimensionless).
    pub unit: &'static str,
}

const fn b(lo: f64, hi: f64, unit: &'static str) -> Bound {
    Bound { lo, hi, unit }
}

pub const MASS: Bound = b(1e-6, 1e3, "kg");
pub const HALF_STROKE: Bound = b(1e-6, 1.0, "m");
/// Distance of the end stops beyond the half stroke.
pub const END_STOP_MARGIN: Bound = b(0.0, 1.0, "m");
pub const GRAVITY: Bound = b(0.0, 100.0, "m/s^2");
pub const FRICTION_COEFFICIENT: Bound = b(0.0, 10.0, "-");
pub const STRIBECK_VELOCITY: Bound = b(1e-9, 10.0, "m/s");
pub const STRIBECK_DELTA: Bound = b(0.1, 10.0, "-");
pub const VISCOUS: Bound = b(0.0, 1e6, "N s/m");
pub const BRISTLE_STIFFNESS: Bound = b(1e-9, 1e12, "N/m");
pub const BRISTLE_DAMPING: Bound = b(0.0, 1e9, "N s/m");
pub const BRISTLE_DEFLECTION: Bound = b(-1.0, 1.0, "m");
pub const FORCE: Bound = b(1e-9, 1e6, "N");
/// Force at a linearization operating point (may be negative or zero).
pub const OPERATING_FORCE: Bound = b(-1e6, 1e6, "N");
pub const ACCELERATION: Bound = b(1e-6, 1e5, "m/s^2");
pub const POSITION: Bound = b(-1e3, 1e3, "m");
pub const VELOCITY: Bound = b(-1e3, 1e3, "m/s");
pub const SEGMENT_TIME: Bound = b(1e-3, 1e4, "s");
pub const DURATION: Bound = b(1e-9, 1e5, "s");
pub const GAIN_VELOCITY: Bound = b(0.0, 1e7, "1/s");
pub const GAIN_POSITION: Bound = b(0.0, 1e12, "1/s^2");
pub const TIME_STEP: Bound = b(1e-9, 1e3, "s");
pub const RTOL: Bound = b(1e-15, 1.0, "-");
pub const ATOL: Bound = b(1e-20, 1.0, "state units");
pub const SHARPNESS: Bound = b(1e-6, 1e9, "s/m");
pub const SAMPLE_TIME: Bound = b(1e-6, 1.0, "s");
pub const DELAY: Bound = b(0.0, 1.0, "s");
pub const SENSOR_NOISE: Bound = b(0.0, 1.0, "m");

/// Every bound with the spec fields it applies to, for the documentation table.
pub const TABLE: &[(&str, Bound)] = &[
    ("plant.capsule_mass, plant.inner_mass", MASS),
    ("plant.half_stroke", HALF_STROKE),
    ("plant.end_stop - plant.half_stroke", END_STOP_MARGIN),
    ("plant.gravity", GRAVITY),
    ("friction.*.mu, friction.*.mu_static", FRICTION_COEFFICIENT),
    ("friction.*.stribeck_velocity", STRIBECK_VELOCITY),
    ("friction.*.delta", STRIBECK_DELTA),
    ("friction.*.viscous, friction.*.sigma2", VISCOUS),
    ("friction.*.sigma0", BRISTLE_STIFFNESS),
    ("friction.*.sigma1", BRISTLE_DAMPING),
    (
        "friction.*.z0, operating_point.*_bristle",
        BRISTLE_DEFLECTION,
    ),
    ("actuator.max_force", FORCE),
    ("operating_point.force", OPERATING_FORCE),
    (
        "actuator.max_acceleration, motion[*].accelerations, accelerations, grid values",
        ACCELERATION,
    ),
    ("path.waypoints[*][1], operating_point.*_position", POSITION),
    ("operating_point.*_velocity", VELOCITY),
    ("planner.segment_time", SEGMENT_TIME),
    ("duration", DURATION),
    ("controller.k1", GAIN_VELOCITY),
    ("controller.k2", GAIN_POSITION),
    (
        "integrator.dt, integrator.max_step, integrator.output_dt",
        TIME_STEP,
    ),
    ("integrator.rtol", RTOL),
    ("integrator.atol", ATOL),
    ("sharpness, linear_comparison.sharpness", SHARPNESS),
    ("controller.sample_time", SAMPLE_TIME),
    ("controller.delay", DELAY),
    ("sensors.*.noise_sd, sensors.*.quantization", SENSOR_NOISE),
];

/// Checks that `v` is finite and within `bound`, naming `path` otherwise. The path is
/// formatted only for an error (`format_args!` at the call sites): normalizing a spec checks
/// ~40 fields, and formatting each path on success was a few per cent of a small job.
pub fn check(path: impl std::fmt::Display, v: f64, bound: Bound) -> Result<()> {
    if !v.is_finite() {
        return Err(SimError::invalid(
            path.to_string(),
            format!("must be a finite number, got {v}"),
        ));
    }
    if v < bound.lo || v > bound.hi {
        return Err(SimError::invalid(
            path.to_string(),
            format!(
                "must be within [{}, {}] {}, got {v}",
                num(bound.lo),
                num(bound.hi),
                bound.unit
            ),
        ));
    }
    Ok(())
}

/// Markdown table of [`TABLE`], the body of docs/spec-ranges.md.
pub fn markdown_table() -> String {
    let mut s = String::from("| field | min | max | unit |\n|---|---|---|---|\n");
    for (field, b) in TABLE {
        s.push_str(&format!(
            "| {field} | {} | {} | {} |\n",
            num(b.lo),
            num(b.hi),
            b.unit
        ));
    }
    s
}

/// Plain notation for ordinary magnitudes, exponent notation for the rest.
fn num(v: f64) -> String {
    if v == 0.0 || (1e-3..1e4).contains(&v.abs()) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}
