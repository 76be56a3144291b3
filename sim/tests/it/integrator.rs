//! The Dormand-Prince integrator's dense output and first-same-as-last stage, against closed
//! forms and against the same method stopped on every output time.

use capsubot_sim::integrate::{Advance, Grid, Integrator, Method, Ode};
use capsubot_sim::model::{Guards, NG, State};
use capsubot_sim::{JobSpec, simulate};

use crate::common::example;

/// A harmonic oscillator x'' = -w^2 x in states 0 and 1: x = cos(w t), v = -w sin(w t).
struct Oscillator {
    w: f64,
}

impl Ode for Oscillator {
    fn rhs(&self, _t: f64, y: &State) -> State {
        let mut d = [0.0; 8];
        d[0] = y[1];
        d[1] = -self.w * self.w * y[0];
        d
    }
    fn guards(&self, _t: f64, _y: &State) -> Guards {
        [f64::INFINITY; NG]
    }
    fn watch(&self, _y: &State) -> f64 {
        1.0
    }
}

fn dopri5(rtol: f64) -> Integrator {
    Integrator::new(
        Method::Dopri5 {
            rtol,
            atol: rtol * 1e-3,
            max_step: 1.0,
        },
        1_000_000,
    )
}

/// The continuous extension is 4th order: at rtol 1e-10 the filled samples of two periods
/// agree with cos/sin to 2e-9 (amplitude 1; measured 2.6e-10, where a linear
/// interpolation between the ~360 steps would be off by ~1e-4), and the step ends (full order) to 1e-9.
#[test]
fn dense_samples_of_an_oscillator_match_the_closed_form() {
    let ode = Oscillator {
        w: 2.0 * std::f64::consts::PI,
    };
    let mut integ = dopri5(1e-10);
    let (mut t, mut y) = (0.0, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let mut grid = Grid {
        dt: 1e-3,
        next: 1,
        until: 2.0,
        taken: Vec::new(),
    };
    let mut samples = Vec::new();
    loop {
        let adv = integ
            .advance(&ode, &mut t, &mut y, 2.0, Some(&mut grid))
            .unwrap();
        samples.append(&mut grid.taken);
        let (c, s) = ((ode.w * t).cos(), (ode.w * t).sin());
        assert!((y[0] - c).abs() < 1e-9, "step end t = {t}: {} vs {c}", y[0]);
        assert!((y[1] + ode.w * s).abs() < 1e-8 * ode.w);
        match adv {
            Advance::Reached => break,
            Advance::Samples => continue,
            Advance::Guard(j) => panic!("no guards here, got {j}"),
        }
    }
    // Every grid time strictly before the end is filled once, in order; 2 s itself is the
    // end of the last step, left to the caller.
    assert_eq!(samples.len(), 1999);
    let mut worst: f64 = 0.0;
    for (k, (ts, ys)) in samples.iter().enumerate() {
        assert_eq!(*ts, (k + 1) as f64 * 1e-3, "grid times are k * dt exactly");
        worst = worst.max((ys[0] - (ode.w * ts).cos()).abs());
    }
    assert!(worst < 2e-9, "dense output error {worst:e}");
    assert!(worst > 0.0, "the samples are interpolated, not copied");
    // Far fewer steps than samples: the integrator did not stop on the grid.
    assert!(integ.stats.steps < 500, "{} steps", integ.stats.steps);
}

/// First same as last: a step costs six evaluations (plus one at the start of each call), and
/// reusing the last stage gives the same solution as recomputing it (the stages are the same
/// numbers).
#[test]
fn each_step_costs_six_evaluations() {
    let ode = Oscillator { w: 3.0 };
    let mut integ = dopri5(1e-8);
    let (mut t, mut y) = (0.0, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(
        integ.advance(&ode, &mut t, &mut y, 5.0, None).unwrap(),
        Advance::Reached
    );
    let st = integ.stats;
    assert_eq!(st.evaluations, 1 + 6 * (st.steps + st.rejected));
    assert!((y[0] - (3.0f64 * 5.0).cos()).abs() < 1e-6);
}

/// A whole job: samples filled from the dense output agree with the same job stopped on every
/// output time (RK4 at a tiny step: an independent method) to the tolerance's order.
#[test]
fn dense_samples_of_a_job_agree_with_a_tight_rk4_run() {
    let mut spec = JobSpec::from_json(&example("utorque_forward_cycle.json"))
        .unwrap()
        .normalize()
        .unwrap();
    spec.integrator.method = capsubot_sim::spec::Method::Dopri5;
    let dense = simulate(&spec).unwrap();
    spec.integrator.method = capsubot_sim::spec::Method::Rk4;
    spec.integrator.dt = 1e-6;
    let tight = simulate(&spec).unwrap();
    let (a, b) = (&dense.series, &tight.series);
    assert_eq!(a.t, b.t, "the same output grid");
    for (name, x, y) in [
        ("capsule_position", &a.capsule_position, &b.capsule_position),
        ("inner_position", &a.inner_position, &b.inner_position),
    ] {
        let worst = x
            .iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "{name}: {worst:e} m");
    }
}

/// y' = f(t, y) in state 0 only.
struct Scalar<F: Fn(f64, f64) -> f64>(F);

impl<F: Fn(f64, f64) -> f64> Ode for Scalar<F> {
    fn rhs(&self, t: f64, y: &State) -> State {
        let mut d = [0.0; 8];
        d[0] = (self.0)(t, y[0]);
        d
    }
    fn guards(&self, _t: f64, _y: &State) -> Guards {
        [f64::INFINITY; NG]
    }
    fn watch(&self, _y: &State) -> f64 {
        1.0
    }
}

fn rodas4(rtol: f64, max_step: f64) -> Integrator {
    Integrator::new(
        Method::Rodas4 {
            rtol,
            atol: rtol,
            max_step,
        },
        10_000_000,
    )
}

/// RODAS4 is of order 4, time-dependent terms included: on y' = cos(t) y (y = exp(sin t)),
/// with fixed steps (a tolerance it always meets, steps capped by max_step), halving the step
/// from 0.05 s divides the error at t = 2 by about 2^4 = 16 (measured 14.0 and 15.4; accepted:
/// 11..22; a wrong time-derivative coefficient would show as order 2 or less).
#[test]
fn rodas4_has_order_four_on_a_time_dependent_problem() {
    let ode = Scalar(|t: f64, y: f64| t.cos() * y);
    let err = |h: f64| {
        let mut integ = rodas4(1e3, h);
        let (mut t, mut y) = (0.0, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        integ.advance(&ode, &mut t, &mut y, 2.0, None).unwrap();
        assert_eq!(integ.stats.rejected, 0);
        (y[0] - 2f64.sin().exp()).abs()
    };
    let e: Vec<f64> = [0.1, 0.05, 0.025, 0.0125].map(err).to_vec();
    for (a, b) in [(e[1], e[2]), (e[2], e[3])] {
        let ratio = a / b;
        assert!(
            (11.0..22.0).contains(&ratio),
            "error ratio {ratio} ({a:e} -> {b:e})"
        );
    }
}

/// Stiffness: y' = -1e5 (y - sin t) + cos t (y = sin t from 0). Dormand-Prince is held at its
/// stability limit (~3.3e-5 s: tens of thousands of steps over 2 s); L-stable RODAS4 takes
/// steps set by accuracy alone, at the same tolerance and an error as small.
#[test]
fn rodas4_takes_accuracy_sized_steps_on_a_stiff_problem() {
    let ode = Scalar(|t: f64, y: f64| -1e5 * (y - t.sin()) + t.cos());
    let run = |mut integ: Integrator| {
        let (mut t, mut y) = (0.0, [0.0; 8]);
        integ.advance(&ode, &mut t, &mut y, 2.0, None).unwrap();
        ((y[0] - 2f64.sin()).abs(), integ.stats.steps)
    };
    let (e_ro, n_ro) = run(rodas4(1e-8, 0.1));
    let (e_dp, n_dp) = run(Integrator::new(
        Method::Dopri5 {
            rtol: 1e-8,
            atol: 1e-8,
            max_step: 0.1,
        },
        10_000_000,
    ));
    assert!(e_ro < 1e-8, "rodas4 error {e_ro:e}");
    assert!(e_dp < 1e-7, "dopri5 error {e_dp:e}");
    assert!(n_ro < 500, "rodas4 steps {n_ro}");
    assert!(n_dp > 20_000, "dopri5 steps {n_dp}");
}

/// A whole stiff job (canonical LuGre ground with sigma0 x 100) by RODAS4 agrees with a tight
/// Dormand-Prince run (an independent method) at every output sample to 1e-9 m, in far fewer
/// steps than Dormand-Prince at the same tolerance.
#[test]
fn rodas4_runs_a_stiff_job_like_a_tight_dopri5() {
    let fc = 0.1 * 0.446 * 9.81;
    let mut v: serde_json::Value =
        serde_json::from_str(&example("bench_lugre_ground_1s.json")).unwrap();
    v["friction"]["ground"]["sigma0"] = (1e7 * fc).into();
    v["friction"]["ground"]["sigma1"] = (1e7f64.sqrt() * fc).into();
    v["duration"] = 0.3.into();
    let spec = JobSpec::from_json(&v.to_string())
        .unwrap()
        .normalize()
        .unwrap();
    let mut tight = spec.clone();
    tight.integrator.rtol = 1e-12;
    tight.integrator.atol = 1e-14;
    let reference = simulate(&tight).unwrap();
    let dopri5 = simulate(&spec).unwrap();
    let mut stiff = spec.clone();
    stiff.integrator.method = capsubot_sim::spec::Method::Rodas4;
    let r = simulate(&stiff).unwrap();
    assert_eq!(r.series.t, reference.series.t);
    let worst = r
        .series
        .capsule_position
        .iter()
        .zip(&reference.series.capsule_position)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-9, "rodas4 vs tight dopri5: {worst:e} m");
    assert!(
        r.summary.steps * 3 < dopri5.summary.steps,
        "rodas4 {} steps, dopri5 {}",
        r.summary.steps,
        dopri5.summary.steps
    );
}
