//! The linearized model beside the nonlinear one (`linear_comparison`): exact where the
//! plant is linear, against closed forms, in the presliding regime of LuGre where the
//! nonlinearity is second order, and the comparison block against its own columns.

use capsubot_sim::footprint;
use capsubot_sim::{JobSpec, SimError, SimResult, simulate};
use serde_json::{Value, json};

use crate::common::{example, max_diff};

/// The one-cycle example with `edit` applied, dopri5 at tight tolerances and a linear run.
fn job(edit: impl FnOnce(&mut Value)) -> JobSpec {
    let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    v["integrator"] = json!({"method": "dopri5", "rtol": 1e-11, "atol": 1e-14});
    v["linear_comparison"] = json!({});
    edit(&mut v);
    JobSpec::from_json(&v.to_string()).unwrap()
}

fn frictionless(v: &mut Value) {
    v["friction"] = json!({"ground": {"model": "none"}, "inner": {"model": "none"}});
}

fn linear(r: &SimResult) -> (&[f64], &[f64], &[f64], &[f64]) {
    let s = &r.series;
    (
        s.capsule_position_linear.as_deref().unwrap(),
        s.capsule_velocity_linear.as_deref().unwrap(),
        s.inner_position_linear.as_deref().unwrap(),
        s.inner_velocity_linear.as_deref().unwrap(),
    )
}

/// Without friction the plant is linear: under the ideal drive replaying a bang-bang inner
/// acceleration (the force m a_d jumps between the output samples, at 10.5, 31.5 and
/// 42.0 ms) the linear model follows the nonlinear run to 1e-9 m and 1e-9 m/s at every
/// sample.
#[test]
fn without_friction_the_linear_model_is_the_nonlinear_one() {
    let r = simulate(&job(|v| {
        frictionless(v);
        v.as_object_mut().unwrap().remove("motion");
        v.as_object_mut().unwrap().remove("controller");
        v["input"] = json!({"inner_acceleration": [
            [0.0, 0.0105, 20.0], [0.0105, 0.0315, -20.0], [0.0315, 0.042, 20.0],
            [0.042, 0.05, 0.0]]});
    }))
    .unwrap();
    assert!(r.events.iter().all(|e| e.contact != "end_stop"));
    let s = &r.series;
    let (xm, vm, xi, vi) = linear(&r);
    assert_eq!(xm.len(), s.t.len());
    assert!(max_diff(xm, &s.capsule_position) < 1e-9);
    assert!(max_diff(vm, &s.capsule_velocity) < 1e-9);
    assert!(max_diff(xi, &s.inner_position) < 1e-9);
    assert!(max_diff(vi, &s.inner_velocity) < 1e-9);
    let lc = r.summary.linear_comparison.as_ref().unwrap();
    assert!(lc.max_abs_difference < 1e-9, "{lc:?}");
    assert_eq!(lc.exceeds_threshold_at, None);
    // The shell moves: the agreement is not two zeros.
    assert!(s.capsule_position.iter().any(|x| x.abs() > 1e-4));
    assert!(s.force.iter().any(|f| (f - 1.0).abs() < 1e-12));
}

/// A frictionless force input against the closed form x_m = x0 + F t^2 / (2m),
/// x_M = -F t^2 / (2M) (then constant velocities after the force stops), to 1e-12 m.
#[test]
fn a_frictionless_force_input_follows_the_closed_form_in_the_linear_model() {
    let (big_m, m, f, x0) = (0.396, 0.05, 0.02, -0.009);
    let spec = job(|v| {
        frictionless(v);
        v.as_object_mut().unwrap().remove("motion");
        v.as_object_mut().unwrap().remove("controller");
        v["input"] = json!({"force": [[0.0, 0.03, f], [0.03, 0.0625, 0.0]]});
    });
    let r = simulate(&spec).unwrap();
    let (xm, _, xi, _) = linear(&r);
    let t_on = 0.03;
    for (k, &t) in r.series.t.iter().enumerate() {
        let (on, off) = (t.min(t_on), (t - t_on).max(0.0));
        let shell = -f / big_m * (0.5 * on * on + on * off);
        let inner = x0 + f / m * (0.5 * on * on + on * off);
        assert!((xm[k] - shell).abs() < 1e-12, "x_M({t})");
        assert!((xi[k] - inner).abs() < 1e-12, "x_m({t})");
    }
}

/// LuGre below break-away (presliding): the linear model is the bristle spring-damper, and
/// the nonlinear term sigma0 |v| z / g(v) is second order in the amplitude. A tenfold force
/// gives a relative difference between 5 and 20 times larger, both small.
#[test]
fn lugre_presliding_is_linear_to_second_order() {
    let run = |f: f64| {
        let spec = job(|v| {
            v["friction"] = json!({
                "ground": {"model": "lugre", "mu": 0.1, "mu_static": 0.15,
                           "stribeck_velocity": 1e-3, "sigma0": 3885.0, "sigma1": 12.3,
                           "sigma2": 0.016},
                "inner": {"model": "none"}});
            v.as_object_mut().unwrap().remove("motion");
            v.as_object_mut().unwrap().remove("controller");
            v["input"] = json!({"force": [[0.0, 0.02, f], [0.02, 0.04, -f], [0.04, 0.06, 0.0]]});
        });
        let r = simulate(&spec).unwrap();
        let scale = r
            .series
            .capsule_position
            .iter()
            .fold(0.0f64, |a, x| a.max(x.abs()));
        let lc = r.summary.linear_comparison.clone().unwrap();
        (lc.max_abs_difference / scale, scale)
    };
    let (small, s1) = run(1e-3);
    let (large, s2) = run(1e-2);
    assert!(s1 > 0.0 && s2 > 5.0 * s1, "the shell deflects: {s1} {s2}");
    assert!(small < 1e-2, "relative difference {small}");
    let ratio = large / small;
    assert!((5.0..20.0).contains(&ratio), "{small} -> {large}: x{ratio}");
}

/// Coulomb friction sticks the shell below break-away, where the linear model (the smooth
/// sign's slope: a viscous damper mu N k) creeps: the block's numbers are those of the
/// columns, recomputed here.
#[test]
fn the_comparison_block_is_computed_from_the_columns() {
    let spec = job(|v| {
        v["linear_comparison"] = json!({"sharpness": 5.0});
    })
    .normalize()
    .unwrap();
    let r = simulate(&spec).unwrap();
    let s = &r.series;
    let (xm, _, _, _) = linear(&r);
    let d: Vec<f64> = s
        .capsule_position
        .iter()
        .zip(xm)
        .map(|(a, b)| (a - b).abs())
        .collect();
    let lc = r.summary.linear_comparison.as_ref().unwrap();
    // The admission estimate counts the four extra columns.
    assert_eq!(footprint::columns(&spec) as usize, s.columns().len());
    let max = d.iter().cloned().fold(0.0, f64::max);
    let rms = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
    assert_eq!(lc.max_abs_difference, max);
    assert!((lc.rms_difference - rms).abs() <= 1e-15 * rms.max(1.0));
    assert!(max > 1e-5, "Coulomb is not linear: {max}");
    assert_eq!(lc.threshold, 0.2 * 0.009);
    let first = d.iter().position(|x| *x > lc.threshold).map(|k| s.t[k]);
    assert_eq!(lc.exceeds_threshold_at, first);
    assert_eq!(lc.final_capsule_position, *xm.last().unwrap());
    assert_eq!(lc.eigenvalues.len(), 4);
}

#[test]
fn linear_comparison_settings_are_validated() {
    for (edit, field) in [
        (json!({"sharpness": 0.0}), "linear_comparison.sharpness"),
        (
            json!({"operating_point": {"capsule_velocity": 1e9}}),
            "linear_comparison.operating_point.capsule_velocity",
        ),
        (json!({"sharpnes": 3.0}), "linear_comparison.sharpnes"),
    ] {
        let text = {
            let mut v: Value =
                serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
            v["linear_comparison"] = edit;
            v.to_string()
        };
        let err = JobSpec::from_json(&text).and_then(|s| s.normalize());
        match err {
            Err(SimError::InvalidSpec { path, .. }) => assert_eq!(path, field),
            other => panic!("{field}: {other:?}"),
        }
    }
    let stribeck = job(|v| {
        v["friction"]["ground"] = json!({"model": "stribeck", "mu": 0.1, "mu_static": 0.15,
                                         "stribeck_velocity": 1e-3, "delta": 0.5});
    });
    match stribeck.normalize() {
        Err(SimError::InvalidSpec { path, .. }) => assert_eq!(path, "friction.ground.delta"),
        other => panic!("{other:?}"),
    }
}

/// Tracing the force for the linear model does not touch the nonlinear run: every other
/// column and the summary are bit for bit those of the run without it.
#[test]
fn the_nonlinear_run_is_the_same_with_or_without_the_comparison() {
    let with = simulate(&job(|_| {})).unwrap();
    let without = simulate(&job(|v| {
        v.as_object_mut().unwrap().remove("linear_comparison");
    }))
    .unwrap();
    let mut stripped = with.clone();
    stripped.summary.linear_comparison = None;
    stripped.series.capsule_position_linear = None;
    stripped.series.capsule_velocity_linear = None;
    stripped.series.inner_position_linear = None;
    stripped.series.inner_velocity_linear = None;
    stripped.spec_hash = without.spec_hash.clone();
    assert_eq!(stripped, without);
    assert_ne!(with.spec_hash, without.spec_hash);
}
