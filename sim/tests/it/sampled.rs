//! Sampled control (`controller.sample_time`, `controller.delay`) and sensors: the
//! zero-order hold and the delay against their definition, convergence to the continuous
//! controller, the noise and quantization against their statistics, and validation.

use capsubot_sim::{JobSpec, SimError, SimResult, simulate};
use serde_json::{Value, json};

use crate::common::{example, max_diff};

/// The one-cycle example under feedback linearization with `edit` applied.
fn job(edit: impl FnOnce(&mut Value)) -> JobSpec {
    let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    v["controller"] = json!({"law": "feedback_linearization"});
    v["integrator"] = json!({"method": "dopri5", "rtol": 1e-10, "atol": 1e-13});
    edit(&mut v);
    JobSpec::from_json(&v.to_string()).unwrap()
}

fn run(edit: impl FnOnce(&mut Value)) -> SimResult {
    simulate(&job(edit)).unwrap()
}

/// Without inner friction the inner mass's acceleration is F / m, so the series show the held
/// force itself: 0 until the first command arrives at the delay (0.25 ms), then constant
/// between arrivals at k T + delay (T = 1 ms), and changing at every arrival.
#[test]
fn the_force_is_held_between_samples_and_applied_after_the_delay() {
    let (period, delay, dt) = (1e-3, 2.5e-4, 1e-4);
    let r = run(|v| {
        v["friction"]["inner"] = json!({"model": "none"});
        v["controller"]["sample_time"] = json!(period);
        v["controller"]["delay"] = json!(delay);
        v["integrator"]["output_dt"] = json!(dt);
    });
    assert!(
        r.events.iter().all(|e| e.contact != "end_stop"),
        "{:?}",
        r.events
    );
    let s = &r.series;
    let m = 0.05;
    for i in 0..s.t.len() {
        assert!(
            (s.inner_acceleration[i] - s.force[i] / m).abs() <= 1e-9 * s.force[i].abs().max(1.0),
            "a_m = F/m at {}",
            s.t[i]
        );
    }
    assert_eq!(s.force[0], 0.0, "no command before the delay");
    assert_eq!(s.force[2], 0.0);
    let mut changes = 0;
    for i in 1..s.t.len() {
        // Sample i is the first after an arrival when (k T + delay) lies in (t_{i-1}, t_i].
        let k = ((s.t[i] - delay) / period).floor();
        let arrival = k * period + delay;
        let arrived = arrival > s.t[i - 1] && arrival <= s.t[i];
        if s.force[i] != s.force[i - 1] {
            assert!(arrived, "the force changed at {} between arrivals", s.t[i]);
            changes += 1;
        }
    }
    assert!(
        changes > 100,
        "the held force moves with the loop: {changes} changes"
    );
}

/// As the sample time goes to 0 (no noise, no delay) the sampled loop converges to the
/// continuous one, at first order (zero-order hold and a backward-difference velocity are
/// both O(T)): halving T halves the largest IM position difference.
#[test]
fn sampled_control_converges_to_the_continuous_controller() {
    let continuous = run(|_| {});
    let diff = |t: f64| {
        let r = run(|v| v["controller"]["sample_time"] = json!(t));
        max_diff(&r.series.inner_position, &continuous.series.inner_position)
    };
    let e: Vec<f64> = [4e-5, 2e-5, 1e-5].into_iter().map(diff).collect();
    for w in e.windows(2) {
        let ratio = w[0] / w[1];
        assert!((1.6..2.5).contains(&ratio), "errors {e:?}");
    }
    assert!(e[2] < 5e-6, "errors {e:?}");
}

/// The sensor's readings (seen in `inner_position_measured` at the sample instants) are
/// the true position plus N(0, sd^2) noise: mean within 4 sd / sqrt(n), standard deviation
/// within 15 %; a quantizer alone reads multiples of q within q / 2; the same seed gives
/// the same run, another seed another.
#[test]
fn sensor_readings_have_the_noise_and_quantization_asked_for() {
    let sampled = |sensor: Value, seed: u64| {
        run(|v| {
            v["controller"]["sample_time"] = json!(1e-3);
            v["sensors"] = json!({"inner_position": sensor, "seed": seed});
            v["duration"] = json!(0.6);
        })
    };
    let sd = 1e-5;
    let r = sampled(json!({"noise_sd": sd}), 7);
    let s = &r.series;
    let measured = s.inner_position_measured.as_ref().unwrap();
    let n = s.t.len() - 1;
    let res: Vec<f64> = (0..n).map(|i| measured[i] - s.inner_position[i]).collect();
    let mean = res.iter().sum::<f64>() / n as f64;
    let var = res.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1) as f64;
    assert!(n > 500);
    assert!(mean.abs() < 4.0 * sd / (n as f64).sqrt(), "mean {mean}");
    assert!((var.sqrt() / sd - 1.0).abs() < 0.15, "sd {}", var.sqrt());
    assert_eq!(sampled(json!({"noise_sd": sd}), 7), r);
    assert_ne!(
        sampled(json!({"noise_sd": sd}), 8)
            .series
            .inner_position_measured,
        r.series.inner_position_measured
    );

    let q = 1e-5;
    let r = sampled(json!({"quantization": q}), 0);
    let s = &r.series;
    let measured = s.inner_position_measured.as_ref().unwrap();
    for i in 0..s.t.len() - 1 {
        let steps = measured[i] / q;
        assert!(
            (steps - steps.round()).abs() < 1e-6,
            "{} is no multiple of q",
            measured[i]
        );
        assert!((measured[i] - s.inner_position[i]).abs() <= 0.5 * q * (1.0 + 1e-9));
    }
    // The noise reaches the loop: the tracking is worse than without it.
    let clean = run(|v| {
        v["controller"]["sample_time"] = json!(1e-3);
        v["duration"] = json!(0.6);
    });
    let noisy = sampled(json!({"noise_sd": 1e-4}), 1);
    let rms = |r: &SimResult| r.summary.inner_tracking.unwrap().rms_error;
    assert!(
        rms(&noisy) > 1.5 * rms(&clean),
        "{} vs {}",
        rms(&noisy),
        rms(&clean)
    );
}

/// The planner's capsule sensor: a coarse quantizer changes what the closed loop plans
/// (and so the path it makes), deterministically.
#[test]
fn the_planner_reads_the_capsule_through_its_sensor() {
    let triangle = |sensors: Option<Value>| {
        let mut v: Value = serde_json::from_str(&example("thesis_triangle_coulomb.json")).unwrap();
        if let Some(s) = sensors {
            v["sensors"] = s;
        }
        simulate(&JobSpec::from_json(&v.to_string()).unwrap()).unwrap()
    };
    let exact = triangle(None);
    let coarse = json!({"capsule_position": {"quantization": 2e-3}});
    let a = triangle(Some(coarse.clone()));
    assert_ne!(a.segments, exact.segments);
    assert_eq!(a, triangle(Some(coarse)));
    let err = |r: &SimResult| r.summary.tracking.unwrap().rms_error;
    assert!(err(&a) > err(&exact), "{} vs {}", err(&a), err(&exact));
}

#[test]
fn sampling_settings_are_validated() {
    let cases = [
        (
            json!({"controller": {"law": "ideal", "sample_time": 1e-3}}),
            "controller.sample_time",
        ),
        (
            json!({"controller": {"sample_time": 0.0}}),
            "controller.sample_time",
        ),
        (json!({"controller": {"delay": 1e-3}}), "controller.delay"),
        (
            json!({"controller": {"sample_time": 1e-3, "delay": -1.0}}),
            "controller.delay",
        ),
        (
            json!({"sensors": {"inner_position": {"noise_sd": 1e-5}}}),
            "sensors.inner_position",
        ),
        (
            json!({"controller": {"law": "open_loop", "sample_time": 1e-3},
                   "sensors": {"inner_position": {}}}),
            "sensors.inner_position",
        ),
        (
            json!({"controller": {"sample_time": 1e-3},
                   "sensors": {"inner_position": {"noise_sd": -1.0}}}),
            "sensors.inner_position.noise_sd",
        ),
        (
            json!({"sensors": {"capsule_position": {"quantization": 1e-3}}}),
            "sensors.capsule_position",
        ),
        (json!({"sensors": {"seed": -1}}), "sensors.seed"),
    ];
    for (edit, field) in cases {
        let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
        for (k, val) in edit.as_object().unwrap() {
            v[k] = val.clone();
        }
        let got = JobSpec::from_json(&v.to_string()).and_then(|s| s.normalize());
        match got {
            Err(SimError::InvalidSpec { path, .. }) => assert_eq!(path, field, "{edit}"),
            other => panic!("{edit}: {other:?}"),
        }
    }
}

/// The largest stable sample time of the loop, from the discrete-time error dynamics alone:
/// a double integrator under a held command u_k = -k2 e_k - k1 (e_k - e_{k-1}) / T (the
/// exact zero-order-hold map, iterated), bisected on whether the error grows.
fn critical_sample_time(k1: f64, k2: f64) -> f64 {
    let grows = |t: f64| {
        let (mut e, mut ed, mut ep) = (1.0f64, 0.0f64, 1.0f64);
        for _ in 0..20_000 {
            let u = -k2 * e - k1 * (e - ep) / t;
            (e, ed, ep) = (e + t * ed + 0.5 * t * t * u, ed + t * u, e);
            if e.abs() > 1e6 {
                return true;
            }
        }
        false
    };
    let (mut lo, mut hi) = (1e-5, 1e-2);
    while hi - lo > 1e-9 {
        let mid = 0.5 * (lo + hi);
        if grows(mid) { hi = mid } else { lo = mid }
    }
    lo
}

/// Without inner friction the inner loop is that double integrator: after the cycle, while
/// the reference rests, the simulated loop's error dies out at 0.9 of the critical sample
/// time (2.34 ms for k1 = 600, k2 = 9e4) and not at 1.1 of it.
#[test]
fn the_sampled_loop_loses_stability_at_the_discrete_time_limit() {
    let tc = critical_sample_time(600.0, 9e4);
    assert!((2.3e-3..2.4e-3).contains(&tc), "{tc}");
    // Largest |x_m - x_md| over [t0, t1] [m].
    let error = |t: f64| {
        let r = run(|v| {
            v["friction"]["inner"] = json!({"model": "none"});
            v["controller"]["sample_time"] = json!(t);
            v["duration"] = json!(1.5);
        });
        let s = r.series;
        let window = |t0: f64, t1: f64| {
            (0..s.t.len())
                .filter(|&i| s.t[i] >= t0 && s.t[i] <= t1)
                .map(|i| (s.inner_position[i] - s.inner_position_desired[i]).abs())
                .fold(0.0, f64::max)
        };
        (window(0.5, 0.7), window(1.3, 1.5))
    };
    let (early, stable) = error(0.9 * tc);
    assert!(stable < 0.01 * early, "stable: {early} -> {stable}");
    // Beyond the limit the error does not die out: it grows until the actuator saturates
    // and then oscillates at that amplitude.
    let (early, unstable) = error(1.1 * tc);
    assert!(
        unstable > 0.5 * early && unstable > 100.0 * stable,
        "unstable: {early} -> {unstable}"
    );
}
