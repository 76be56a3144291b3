//! The linearized model simulated beside the nonlinear one (docs/linear.md): the thesis's
//! future work "a simulation can be developed for the linear model and compared with the
//! nonlinear model" (section 1.19).
//!
//! The linear model is the Jacobian linearization of [`crate::linearize`] at an operating
//! point: dx' = A dx + B du, with x = (x_M, v_M, [z_g], x_m, v_m, [z_i]) and u = F. It is
//! driven by the nonlinear run's own actuator force, so the two differ only where the
//! model is nonlinear (friction, end stops). That force is known at every output sample and
//! at both sides of every breakpoint and event (the runner's [`ForceTrace`]); between those
//! points it is taken as linear, and the linear model is advanced over each piece exactly,
//! by the matrix exponential of the system augmented with the force and its slope. A force
//! that is piecewise constant or piecewise linear between the traced points (every drive
//! without friction) is therefore followed exactly, up to rounding.

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector};

use crate::linearize::{self, LinearizeSpec};
use crate::math;
use crate::model::{self, State};
use crate::result::{LinearComparison, Series};
use crate::spec::{JobSpec, LinearComparisonSpec};

/// One traced value of the actuator force.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TracePoint {
    /// [s]
    t: f64,
    /// Actuator force [N].
    force: f64,
    /// This point is an output sample (the linear state is recorded here).
    sample: bool,
}

/// The actuator force of a run at its output samples and on both sides of its breakpoints
/// and events, in time order (two points at one time are a jump: left, then right limit).
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct ForceTrace {
    points: Vec<TracePoint>,
}

impl ForceTrace {
    /// Records the force [N] at time `t` [s]; `sample` marks an output sample.
    pub(crate) fn push(&mut self, t: f64, force: f64, sample: bool) {
        self.points.push(TracePoint { t, force, sample });
    }
}

/// Fraction of the stroke (2 half_stroke) whose crossing by the position difference is
/// reported.
const STROKE_FRACTION: f64 = 0.1;

/// Simulates the linear model of `lc` from the nonlinear run's initial state `y0` under the
/// traced force, and adds its columns and the comparison to `series`. The spec must be
/// normalized.
pub(crate) fn compare(
    spec: &JobSpec,
    lc: &LinearComparisonSpec,
    y0: &State,
    trace: &ForceTrace,
    series: &mut Series,
) -> LinearComparison {
    let lin = linearize::linearize(&LinearizeSpec {
        plant: spec.plant.clone(),
        friction: spec.friction.clone(),
        sharpness: lc.sharpness,
        operating_point: lc.operating_point.clone(),
    });
    let n = lin.a.len();
    let op = &lc.operating_point;
    // Indices of the nonlinear state and operating point behind each linear state.
    let mut slots = vec![
        (model::XM, op.capsule_position),
        (model::VM, op.capsule_velocity),
    ];
    if lin.state_names.iter().any(|s| s == "z_g") {
        slots.push((model::ZG, op.ground_bristle));
    }
    let xi = slots.len();
    slots.extend([
        (model::XI, op.inner_position),
        (model::VI, op.inner_velocity),
    ]);
    if lin.state_names.iter().any(|s| s == "z_i") {
        slots.push((model::ZI, op.inner_bristle));
    }
    debug_assert_eq!(slots.len(), n, "the linear state matches its names");
    // Augmented generator [[A, B, 0], [0, 0, 1], [0, 0, 0]] on (dx, du, du').
    let generator = DMatrix::from_fn(n + 2, n + 2, |i, j| match (i, j) {
        (i, j) if i < n && j < n => lin.a[i][j],
        (i, j) if i < n && j == n => lin.b[i][0],
        (i, j) if i == n && j == n + 1 => 1.0,
        _ => 0.0,
    });
    let mut propagators: BTreeMap<u64, DMatrix<f64>> = BTreeMap::new();
    let mut dx = DVector::from_fn(n, |i, _| y0[slots[i].0] - slots[i].1);
    let mut z = DVector::zeros(n + 2);
    let samples = series.t.len();
    let mut cols: [Vec<f64>; 4] = std::array::from_fn(|_| Vec::with_capacity(samples));
    let mut record = |dx: &DVector<f64>| {
        for (c, i) in cols.iter_mut().zip([0, 1, xi, xi + 1]) {
            c.push(dx[i] + slots[i].1);
        }
    };
    let mut last: Option<TracePoint> = None;
    for p in &trace.points {
        let du = p.force - op.force;
        if let Some(q) = last {
            let h = p.t - q.t;
            if h > 0.0 {
                let e = propagators
                    .entry(h.to_bits())
                    .or_insert_with(|| math::expm(&(&generator * h)));
                z.rows_mut(0, n).copy_from(&dx);
                z[n] = q.force - op.force;
                z[n + 1] = (du - z[n]) / h;
                let next = &*e * &z;
                dx.copy_from(&next.rows(0, n));
            }
        }
        if p.sample {
            record(&dx);
        }
        last = Some(*p);
    }
    debug_assert_eq!(cols[0].len(), samples, "one linear state per sample");
    let [xm, vm, xim, vim] = cols;
    let threshold = STROKE_FRACTION * 2.0 * spec.plant.half_stroke;
    let (mut sum, mut max, mut first) = (0.0, 0.0f64, None);
    for ((t, a), b) in series.t.iter().zip(&series.capsule_position).zip(&xm) {
        let d = (a - b).abs();
        sum += d * d;
        max = max.max(d);
        if first.is_none() && d > threshold {
            first = Some(*t);
        }
    }
    let comparison = LinearComparison {
        max_abs_difference: max,
        rms_difference: if xm.is_empty() {
            0.0
        } else {
            (sum / xm.len() as f64).sqrt()
        },
        threshold,
        exceeds_threshold_at: first,
        final_capsule_position: xm.last().copied().unwrap_or(y0[model::XM]),
        eigenvalues: lin.eigenvalues,
    };
    series.capsule_position_linear = Some(xm);
    series.capsule_velocity_linear = Some(vm);
    series.inner_position_linear = Some(xim);
    series.inner_velocity_linear = Some(vim);
    comparison
}
