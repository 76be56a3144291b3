//! The integrators against closed forms and against each other: Dormand-Prince's dense
//! output and first-same-as-last stage, RODAS4's order, stiffness, dense output and Jacobian
//! columns, and `auto`'s switching between the two.

use capsubot_sim::integrate::{Advance, Grid, Integrator, Method, Ode, Stats};
use capsubot_sim::model::{Guards, NG, Reads, State};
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

/// Two periods of the oscillator with the output grid filled by `integ`'s continuous
/// extension: (worst sample error against cos, steps). Checks on the way that every grid time
/// strictly before the end is filled once, in order, and that step ends (full order) are
/// within `end_tol` of the closed form.
fn oscillator_samples(mut integ: Integrator, end_tol: f64) -> (f64, u64) {
    let ode = Oscillator {
        w: 2.0 * std::f64::consts::PI,
    };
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
        assert!(
            (y[0] - c).abs() < end_tol,
            "step end t = {t}: {} vs {c}",
            y[0]
        );
        assert!((y[1] + ode.w * s).abs() < 10.0 * end_tol * ode.w);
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
    assert!(worst > 0.0, "the samples are interpolated, not copied");
    (worst, integ.stats.steps)
}

/// Dormand-Prince's continuous extension is 4th order: at rtol 1e-10 the filled samples of
/// two periods agree with cos to 2e-9 (amplitude 1; measured 2.6e-10, where a linear
/// interpolation between the ~360 steps would be off by ~1e-4), the step ends to 1e-9.
#[test]
fn dense_samples_of_an_oscillator_match_the_closed_form() {
    let (worst, steps) = oscillator_samples(dopri5(1e-10), 1e-9);
    assert!(worst < 2e-9, "dense output error {worst:e}");
    // Far fewer steps than samples: the integrator did not stop on the grid.
    assert!(steps < 500, "{steps} steps");
}

/// RODAS4's continuous extension (3rd order, rodas.f's) at rtol 1e-10: samples within 2e-8
/// of cos (measured 2.9e-9), step ends within 2e-8, in far fewer steps than the 2000 samples.
#[test]
fn rodas4_dense_samples_of_an_oscillator_match_the_closed_form() {
    let (worst, steps) = oscillator_samples(rodas4(1e-10, 1.0), 2e-8);
    assert!(worst < 2e-8, "dense output error {worst:e}");
    assert!(steps < 1500, "{steps} steps");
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

/// The state at an event has the tolerance's accuracy, not just the step that contains it.
/// A shell pushed and pulled on a Stribeck ground comes to rest and slides back (an event):
/// its friction changes by F_s - F_c within |v| < 3 v_s, a few hundred microseconds before the
/// event, which a long step can hold between its stages. Along a line of (mu, viscous) in the
/// region a friction fit explored, the final position at the default tolerances agrees with
/// a run at rtol 1e-12 to 1e-9 m at every point. (Before the step to an event was
/// error-controlled on its own, points of this scan were off by up to 6.4 um, and positions
/// jumped between neighbouring parameters.)
#[test]
fn the_state_at_an_event_meets_the_tolerance() {
    let mut job: serde_json::Value = serde_json::from_str(&example("replay_force.json")).unwrap();
    job["input"]["force"] = serde_json::json!([
        [0.0, 0.02, 1.2],
        [0.02, 0.06, -1.2],
        [0.06, 0.08, 1.2],
        [0.08, 0.12, 0.0]
    ]);
    let (a, b) = (
        (0.077_310_967_549_929_35, 2.385_718_510_068_261_6),
        (0.1, 0.3),
    );
    for k in 0..16 {
        let f = 0.001 * k as f64;
        job["friction"]["ground"] = serde_json::json!({
            "model": "stribeck", "mu": a.0 + f * (b.0 - a.0), "mu_static": 0.15,
            "stribeck_velocity": 1e-3, "viscous": a.1 + f * (b.1 - a.1)});
        let spec = JobSpec::from_json(&job.to_string())
            .unwrap()
            .normalize()
            .unwrap();
        let mut tight = spec.clone();
        tight.integrator.method = capsubot_sim::spec::Method::Dopri5;
        tight.integrator.rtol = 1e-12;
        tight.integrator.atol = 1e-15;
        let x = simulate(&spec)
            .unwrap()
            .summary
            .final_state
            .capsule_position;
        let reference = simulate(&tight)
            .unwrap()
            .summary
            .final_state
            .capsule_position;
        assert!(
            (x - reference).abs() < 1e-9,
            "point {k}: {x:e} vs {reference:e} m"
        );
    }
}

/// RK4 locates events on its step map too: the stick-slip events of a Coulomb cycle at the
/// default fixed step (2e-5 s) are at the times of a run at rtol 1e-12 to 1e-9 s, not at the
/// end of the step that contains them (one regression put the inner contact's slide- a whole
/// step, 2e-5 s, late). The inner contact comes to relative rest at the cycle's very end by
/// design; whether rounding puts that crossing 1e-13 s before or after the end differs
/// between the methods, so events within 1e-9 s of the end are not compared.
#[test]
fn rk4_stops_at_the_located_event() {
    let spec = JobSpec::from_json(&example("utorque_forward_cycle.json"))
        .unwrap()
        .normalize()
        .unwrap();
    let mut rk4 = spec.clone();
    rk4.integrator.method = capsubot_sim::spec::Method::Rk4;
    let mut tight = spec;
    tight.integrator.method = capsubot_sim::spec::Method::Dopri5;
    tight.integrator.rtol = 1e-12;
    tight.integrator.atol = 1e-15;
    let (a, b) = (simulate(&rk4).unwrap(), simulate(&tight).unwrap());
    let inside = |r: &capsubot_sim::SimResult| -> Vec<_> {
        let end = r.summary.duration - 1e-9;
        r.events.iter().filter(|e| e.t < end).cloned().collect()
    };
    let (a, b) = (inside(&a), inside(&b));
    assert_eq!(a.len(), b.len());
    assert!(a.len() >= 3, "the cycle has stick-slip events");
    for (x, y) in a.iter().zip(&b) {
        assert!((x.t - y.t).abs() < 1e-9, "{x:?} vs {y:?}");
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
    fn reads(&self) -> Reads {
        let mut states = [false; 8];
        states[0] = true;
        Reads { states, time: true }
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
    let mut integ = rodas4(1e-8, 0.1);
    let (mut t, mut y) = (0.0, [0.0; 8]);
    integ.advance(&ode, &mut t, &mut y, 2.0, None).unwrap();
    // The Jacobian differences only what the right-hand side reads (y0 and t): three
    // evaluations at each accepted step's end (f there, which gives the guards, and the next
    // step's two Jacobian columns; the last step's end only f), three at the start, five a
    // step attempt.
    let st = integ.stats;
    assert_eq!(
        st.evaluations,
        1 + 3 * st.steps + 5 * (st.steps + st.rejected)
    );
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
    let with = |method| {
        let mut s = spec.clone();
        s.integrator.method = method;
        s
    };
    use capsubot_sim::spec::Method as M;
    let mut tight = with(M::Dopri5);
    tight.integrator.rtol = 1e-12;
    tight.integrator.atol = 1e-14;
    let reference = simulate(&tight).unwrap();
    let dopri5 = simulate(&with(M::Dopri5)).unwrap();
    assert_eq!(dopri5.summary.implicit_steps, 0);
    for method in [M::Rodas4, M::Auto] {
        let r = simulate(&with(method)).unwrap();
        assert_eq!(r.series.t, reference.series.t);
        let worst = r
            .series
            .capsule_position
            .iter()
            .zip(&reference.series.capsule_position)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "{method:?} vs tight dopri5: {worst:e} m");
        assert!(
            r.summary.steps * 3 < dopri5.summary.steps,
            "{method:?} {} steps, dopri5 {}",
            r.summary.steps,
            dopri5.summary.steps
        );
        // RODAS4 takes every step; auto found the contact stiff (in its stick phases) and
        // took RODAS4 steps there.
        let (implicit, switched) = match method {
            M::Rodas4 => (r.summary.implicit_steps == r.summary.steps, true),
            _ => (r.summary.implicit_steps > 0, r.summary.method_switches > 0),
        };
        assert!(
            implicit && switched,
            "{method:?}: {} of {} steps implicit, {} switches",
            r.summary.implicit_steps,
            r.summary.steps,
            r.summary.method_switches
        );
    }
}

fn auto(rtol: f64) -> Integrator {
    Integrator::new(
        Method::Auto {
            rtol,
            atol: rtol,
            max_step: 0.1,
        },
        10_000_000,
    )
}

/// `auto` on a problem that is stiff, then not: y' = -L(t) (y - sin t) + cos t with
/// L = 1e5 exp(-10 t) (y = sin t for every L). It starts explicit, finds the steps
/// stability-bound and switches to RODAS4, and switches back once L has decayed (h L < 6 for
/// five steps): two switches, an error like either method's alone, and far fewer steps
/// than Dormand-Prince alone. On the (non-stiff) oscillator it never leaves Dormand-Prince.
#[test]
fn auto_switches_to_rodas4_while_stiff_and_back() {
    let ode = Scalar(|t: f64, y: f64| -1e5 * (-10.0 * t).exp() * (y - t.sin()) + t.cos());
    let run = |mut integ: Integrator| {
        let (mut t, mut y) = (0.0, [0.0; 8]);
        integ.advance(&ode, &mut t, &mut y, 3.0, None).unwrap();
        ((y[0] - 3f64.sin()).abs(), integ.stats)
    };
    let (e_auto, st) = run(auto(1e-8));
    let (e_dp, st_dp) = run(Integrator::new(
        Method::Dopri5 {
            rtol: 1e-8,
            atol: 1e-8,
            max_step: 0.1,
        },
        10_000_000,
    ));
    assert_eq!(st.switches, 2, "{st:?}");
    assert!(
        st.implicit_steps > 0 && st.implicit_steps < st.steps,
        "{st:?}"
    );
    assert!(e_auto < 1e-7, "auto error {e_auto:e}");
    assert!(e_dp < 1e-7, "dopri5 error {e_dp:e}");
    assert!(st.steps * 5 < st_dp.steps, "auto {st:?}, dopri5 {st_dp:?}");

    let osc = Oscillator { w: 3.0 };
    let mut integ = auto(1e-8);
    let (mut t, mut y) = (0.0, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    integ.advance(&osc, &mut t, &mut y, 5.0, None).unwrap();
    assert_eq!((integ.stats.switches, integ.stats.implicit_steps), (0, 0));
    assert_eq!(
        integ.stats.evaluations,
        1 + 6 * (integ.stats.steps + integ.stats.rejected),
        "auto costs Dormand-Prince's evaluations while it is explicit"
    );
}

/// `auto`'s cost test on a contact that stiffens gradually, again and again:
/// y' = -L(t) (y - sin t) + cos t with L = 4e4 sin^2(pi t) (y = sin t for every L). In the
/// first period only Hairer's test can switch, after Dormand-Prince has ridden its shrinking
/// stable step up to the boundary; from the second on, the steps RODAS4 reached in the first
/// stiff stretch are the yardstick, and Dormand-Prince hands over as soon as its step falls
/// below a third of them. The same stiffness, period after period, so the later periods must
/// take far fewer explicit steps than the first, at the closed form's accuracy.
#[test]
fn auto_hands_a_stiffening_contact_to_rodas4_by_cost_after_its_first_stiff_stretch() {
    let ode = Scalar(|t: f64, y: f64| {
        let s = (std::f64::consts::PI * t).sin();
        -4e4 * s * s * (y - t.sin()) + t.cos()
    });
    let mut integ = auto(1e-8);
    let (mut t, mut y) = (0.0, [0.0; 8]);
    let mut explicit = Vec::new();
    for period in 1..=3 {
        let before = integ.stats;
        integ
            .advance(&ode, &mut t, &mut y, f64::from(period), None)
            .unwrap();
        let explicit_so_far = |st: Stats| st.steps - st.implicit_steps;
        explicit.push(explicit_so_far(integ.stats) - explicit_so_far(before));
        let err = (y[0] - t.sin()).abs();
        assert!(err < 1e-7, "period {period}: error {err:e}");
    }
    assert!(integ.stats.switches >= 5, "{:?}", integ.stats);
    assert!(
        explicit[1] * 2 < explicit[0] && explicit[2] * 2 < explicit[0],
        "explicit steps per period {explicit:?}"
    );
}

/// A body under a prescribed acceleration (states 2, 3: x, v with x'' = A) and a first-order
/// lag driven by its velocity (state 4: z' = v - K z), with a guard at x = X_EVENT: the shape of
/// an ideal drive's IM and a bristle that reads its velocity.
struct Prescribed {
    declare: bool,
}

const A: f64 = 3.0;
const K: f64 = 40.0;
const X_EVENT: f64 = 0.5;
const V0: f64 = -0.25;

impl Ode for Prescribed {
    fn rhs(&self, _t: f64, y: &State) -> State {
        let mut d = [0.0; 8];
        d[2] = y[3];
        d[3] = A;
        d[4] = y[3] - K * y[4];
        d
    }
    fn guards(&self, _t: f64, y: &State) -> Guards {
        let mut g = [f64::INFINITY; NG];
        g[0] = X_EVENT - y[2];
        g
    }
    fn watch(&self, y: &State) -> f64 {
        y[3]
    }
    fn prescribed_acceleration(&self) -> Option<f64> {
        self.declare.then_some(A)
    }
}

/// z(t) from z(0) = 0 under z' = V0 + A t - K z: the particular solution a + b t plus the
/// decay of its initial offset.
fn lag(t: f64) -> f64 {
    let b = A / K;
    let a = (V0 - b) / K;
    a + b * t - a * (-K * t).exp()
}

/// Dormand-Prince along a prescribed path: x and v are the closed form at step ends, samples
/// and the event (to rounding), the lag that reads v meets the tolerance against its closed
/// form, and the run agrees with integrating x and v to the tolerance.
#[test]
fn a_prescribed_path_is_the_closed_form_and_the_integrated_run() {
    let run = |declare: bool| {
        let ode = Prescribed { declare };
        let mut integ = dopri5(1e-10);
        let (mut t, mut y) = (0.0, [0.0, 0.0, 0.0, V0, 0.0, 0.0, 0.0, 0.0]);
        let mut grid = Grid {
            dt: 1e-2,
            next: 1,
            until: 2.0,
            taken: Vec::new(),
        };
        let mut samples = Vec::new();
        let mut ends = Vec::new();
        let event = loop {
            let adv = integ
                .advance(&ode, &mut t, &mut y, 2.0, Some(&mut grid))
                .unwrap();
            samples.append(&mut grid.taken);
            ends.push((t, y));
            match adv {
                Advance::Samples => continue,
                Advance::Guard(0) => break t,
                other => panic!("the guard fires before 2 s, got {other:?}"),
            }
        };
        (event, y, samples, ends, integ.extrema.len())
    };
    let x = |t: f64| V0 * t + 0.5 * A * t * t;
    let v = |t: f64| V0 + A * t;
    let (event, y, samples, ends, extrema) = run(true);
    // x = X_EVENT at the positive root of 0.5 A t^2 + V0 t - X_EVENT.
    let t_event = (-V0 + (V0 * V0 + 2.0 * A * X_EVENT).sqrt()) / A;
    assert!((event - t_event).abs() < 1e-12, "{event} vs {t_event}");
    assert!(samples.len() > 30, "{} samples", samples.len());
    for (t, s) in samples.iter().chain(&ends) {
        assert!(
            (s[2] - x(*t)).abs() < 1e-15,
            "x at {t}: {} vs {}",
            s[2],
            x(*t)
        );
        assert!((s[3] - v(*t)).abs() < 1e-15, "v at {t}");
        assert!(
            (s[4] - lag(*t)).abs() < 1e-11,
            "z at {t}: {} vs {}",
            s[4],
            lag(*t)
        );
    }
    // The velocity's zero at -V0 / A is watched and located.
    assert_eq!(extrema, 1);
    let (event_i, y_i, samples_i, _, _) = run(false);
    assert!((event - event_i).abs() < 1e-12);
    assert_eq!(samples.len(), samples_i.len());
    let pairs = samples
        .iter()
        .map(|(t, a)| (*t, a))
        .zip(samples_i.iter().map(|(t, b)| (*t, b)));
    for ((t, a), (ti, b)) in pairs.chain([((event, &y), (event_i, &y_i))]) {
        assert!((t - ti).abs() < 1e-12, "{t} vs {ti}");
        for j in 2..5 {
            assert!(
                (a[j] - b[j]).abs() < 1e-11,
                "state {j} at {t}: {} vs {}",
                a[j],
                b[j]
            );
        }
    }
}
