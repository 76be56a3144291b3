//! Replayed inputs (`input.inner_acceleration`, `input.force`) against closed forms of the
//! Coulomb model, against the motion job they replay, and their validation.

use capsubot_sim::{JobSpec, SimError, simulate};
use serde_json::{Value, json};

use crate::common::example;

/// The one-cycle example's plant and friction (M = 0.396 kg, m = 0.05 kg, Coulomb ground
/// mu 0.1 on the shell's weight, inner mu 0.2) with a replayed input instead of its motion.
fn input_job(input: Value, extra: impl FnOnce(&mut Value)) -> JobSpec {
    let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    let o = v.as_object_mut().unwrap();
    o.remove("motion");
    o.remove("controller");
    o.insert("input".into(), input);
    o.insert(
        "integrator".into(),
        json!({"method": "dopri5", "rtol": 1e-10, "atol": 1e-13, "output_dt": 1e-3}),
    );
    extra(&mut v);
    JobSpec::from_json(&v.to_string())
        .unwrap()
        .normalize()
        .unwrap()
}

fn at(series: &[f64], t: &[f64], when: f64) -> f64 {
    series[t.iter().position(|&x| (x - when).abs() < 1e-12).unwrap()]
}

/// A constant inner-mass acceleration small enough that the shell sticks (m a < mu M g):
/// x_M = 0 and x_m = x0 + a t^2 / 2; then one large enough that the shell slides backward
/// at once: M a_M = -m a + mu M g, so x_M = a_M t^2 / 2 while v_M < 0. Both to 1e-10 m.
#[test]
fn an_inner_acceleration_replay_follows_the_closed_form() {
    let (big_m, m, g, mu) = (0.396, 0.05, 9.81, 0.1);
    let x0 = -0.009;
    let a_stick = 0.5 * mu * big_m * g / m; // half the break-away acceleration
    // 50 ms: the inner mass stays clear of the end stop (x_m = -4.2 mm at the end).
    let spec = input_job(
        json!({"inner_acceleration": [[0.0, 0.05, a_stick]]}),
        |_| {},
    );
    assert_eq!(spec.input.as_ref().unwrap().relative_position, Some(x0));
    let r = simulate(&spec).unwrap();
    let s = &r.series;
    for &t in &[0.02, 0.04, 0.05] {
        assert!(
            at(&s.capsule_position, &s.t, t).abs() < 1e-12,
            "the shell sticks"
        );
        let want = x0 + 0.5 * a_stick * t * t;
        let got = at(&s.inner_position, &s.t, t);
        assert!(
            (got - want).abs() < 1e-10,
            "x_m({t}) = {got}, closed form {want}"
        );
    }
    assert_eq!(r.summary.duration, 0.05);

    let a_slide = 4.0 * mu * big_m * g / m;
    let a_shell = (-m * a_slide + mu * big_m * g) / big_m;
    let spec = input_job(
        json!({"inner_acceleration": [[0.0, 0.02, a_slide]]}),
        |_| {},
    );
    let r = simulate(&spec).unwrap();
    let s = &r.series;
    for &t in &[0.005, 0.01, 0.02] {
        let want = 0.5 * a_shell * t * t;
        let got = at(&s.capsule_position, &s.t, t);
        assert!(
            (got - want).abs() < 1e-10,
            "x_M({t}) = {got}, closed form {want}"
        );
        assert!((at(&s.inner_position, &s.t, t) - (x0 + 0.5 * a_slide * t * t)).abs() < 1e-10);
    }
}

/// A constant force on the inner mass, with the shell held by the ground: the inner mass
/// slides forward against its contact, m a_m = F - mu_i m g (x_m closed form to 1e-10 m), and
/// the force series is F.
#[test]
fn a_force_replay_follows_the_closed_form() {
    let (big_m, m, g, mu_i, mu_g) = (0.396, 0.05, 9.81, 0.2, 0.1);
    let f = 0.5 * (mu_i * m * g + mu_g * big_m * g); // beyond the inner contact, within the ground's
    assert!(f > mu_i * m * g && f - mu_i * m * g < mu_g * big_m * g);
    let spec = input_job(
        json!({"force": [[0.0, 0.05, f]], "relative_position": -0.008}),
        |v| {
            v["actuator"] = json!({"max_force": 10.0});
        },
    );
    assert_eq!(
        serde_json::to_value(&spec.controller).unwrap()["law"],
        "open_loop",
        "the input sets the drive"
    );
    let r = simulate(&spec).unwrap();
    let s = &r.series;
    let a = (f - mu_i * m * g) / m;
    for &t in &[0.01, 0.03, 0.05] {
        let want = -0.008 + 0.5 * a * t * t;
        let got = at(&s.inner_position, &s.t, t);
        assert!(
            (got - want).abs() < 1e-10,
            "x_m({t}) = {got}, closed form {want}"
        );
        assert!(at(&s.capsule_position, &s.t, t).abs() < 1e-12);
        assert!((at(&s.force, &s.t, t) - f).abs() < 1e-12 * f);
    }
}

/// The designed accelerations of a utorque cycle, replayed as an input, move the robot as
/// the motion job does (to 1e-9 m at every sample), and the run lasts the input's segments.
#[test]
fn a_replayed_cycle_moves_the_robot_as_the_motion_job() {
    let motion = JobSpec::from_json(&example("utorque_forward_cycle.json"))
        .unwrap()
        .normalize()
        .unwrap();
    let r0 = simulate(&motion).unwrap();
    let c = &r0.cycles[0];
    let signs = [1.0, -1.0, -1.0, 1.0];
    let mut t = 0.0;
    let mut rows = Vec::new();
    for ((d, a), s) in c.step_durations.iter().zip(&c.accelerations).zip(signs) {
        rows.push(json!([t, t + d, s * a]));
        t += d;
    }
    let mut v: Value = serde_json::to_value(&motion).unwrap();
    let o = v.as_object_mut().unwrap();
    o.remove("motion");
    o.insert("input".into(), json!({"inner_acceleration": rows}));
    let replay = JobSpec::from_json(&v.to_string())
        .unwrap()
        .normalize()
        .unwrap();
    let r1 = simulate(&replay).unwrap();
    assert!((r1.summary.duration - t).abs() < 1e-12);
    assert!(r1.cycles.is_empty());
    let n = r0.series.t.len().min(r1.series.t.len());
    assert!(
        n + 1 >= r0.series.t.len(),
        "{n} of {} samples",
        r0.series.t.len()
    );
    for i in 0..n {
        let (a, b) = (r0.series.capsule_position[i], r1.series.capsule_position[i]);
        assert!((a - b).abs() < 1e-9, "sample {i}: motion {a}, replay {b}");
    }
    let (a, b) = (
        r0.summary.final_state.capsule_position,
        r1.summary.final_state.capsule_position,
    );
    assert!((a - b).abs() < 1e-9, "final: motion {a}, replay {b}");
}

/// Bad inputs name the field with the segment's index.
#[test]
fn inputs_are_validated_with_the_segment_index() {
    let cases = [
        (
            json!({"force": [[0.0, 0.1, 1.0], [0.2, 0.3, 1.0]]}),
            "input.force[1][0]",
            "contiguous",
        ),
        (
            json!({"force": [[0.1, 0.2, 1.0]]}),
            "input.force[0][0]",
            "t = 0",
        ),
        (
            json!({"inner_acceleration": [[0.0, 0.1, 1.0], [0.1, 0.1, 2.0]]}),
            "input.inner_acceleration[1][1]",
            "end after",
        ),
        (
            json!({"inner_acceleration": [[0.0, 0.1, 1e9]]}),
            "input.inner_acceleration[0][2]",
            "at most",
        ),
        (
            json!({"inner_acceleration": [[0.0, 0.1, 1.0]], "force": [[0.0, 0.1, 1.0]]}),
            "input.force",
            "not both",
        ),
        (json!({}), "input.inner_acceleration", "needs"),
        (json!({"force": []}), "input.force", "segments"),
        (
            json!({"force": [[0.0, 0.1, 1.0]], "relative_position": 0.5}),
            "input.relative_position",
            "end stops",
        ),
    ];
    for (input, field, words) in cases {
        let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
        v.as_object_mut().unwrap().remove("motion");
        v["input"] = input.clone();
        let e = JobSpec::from_json(&v.to_string())
            .unwrap()
            .normalize()
            .unwrap_err();
        let SimError::InvalidSpec { path, reason } = e else {
            panic!("{input}: {e}");
        };
        assert_eq!(path, field, "{input}: {reason}");
        assert!(reason.contains(words), "{input}: {reason}");
    }
    let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    v["input"] = json!({"force": [[0.0, 0.1, 1.0]]});
    let e = JobSpec::from_json(&v.to_string())
        .unwrap()
        .normalize()
        .unwrap_err();
    assert!(e.to_string().contains("not both motion and input"), "{e}");
}
