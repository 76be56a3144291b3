//! The 1995 LuGre paper's test rigs, a conservation law, and the inner-mass controller.
//!
//! Rig: a unit mass (the IM, m = 1 kg, gravity 1 m/s^2 so that mu = F / 1 N) on a shell so
//! heavy and so firmly stuck that it is the ground, pulled through a spring k = 2 N/m whose
//! end moves at v0 = 0.1 m/s. The spring is the feedback-linearization law with k1 = 0,
//! k2 = k / m and a desired trajectory x_d = v0 t: F = -k (x - v0 t).

use capsubot_sim::friction::Law;
use capsubot_sim::integrate::Method as M;
use capsubot_sim::model::{Contact, Drive, Input, Plant, VI, XI};
use capsubot_sim::simulate::{self, RigSample, run_rig};
use capsubot_sim::spec::*;

use crate::common::*;

const K: f64 = 2.0;
const V0: f64 = 0.1;

fn rig(inner: Law) -> Plant {
    Plant {
        shell_mass: 1e6,
        inner_mass: 1.0,
        end_stop: 1e6,
        ground: Law::Coulomb { fc: 1e9, fs: 1e9 },
        inner,
        drive: Drive::Force {
            feedback: true,
            k1: 0.0,
            k2: K,
            compensation: Compensation::None,
        },
        max_force: 1e12,
    }
}

fn pull(plant: &Plant, t_end: f64, method: M) -> Vec<RigSample> {
    let input = Input {
        t0: 0.0,
        x: 0.0,
        v: V0,
        a: 0.0,
        shell_x: 0.0,
        shell_v: 0.0,
        shell_a: 0.0,
        ff_dir: 0.0,
        held: None,
    };
    run_rig(plant, [0.0; 8], &input, t_end, method, 1e-3).unwrap()
}

/// Ideal Coulomb stick-slip has a closed-form period: slip lasts (pi + 2 alpha) / omega with
/// omega = sqrt(k/m), alpha = atan((v0/omega) / ((F_s - F_c)/k)); stick lasts
/// 2 (F_s - F_c) / (k v0). With F_c = 1 N, F_s = 1.5 N: 2.6113 s + 5 s. The event-located
/// simulator reproduces it to 1e-9 s, and the first slip starts at F_s / (k v0) = 7.5 s.
#[test]
fn coulomb_stick_slip_period_matches_closed_form() {
    let (fc, fs) = (1.0, 1.5);
    let run = pull(
        &rig(Law::Coulomb { fc, fs }),
        40.0,
        M::Dopri5 {
            rtol: 1e-10,
            atol: 1e-12,
            max_step: 0.1,
        },
    );
    let slips: Vec<f64> = run
        .windows(2)
        .filter(|w| {
            w[0].modes.inner == Contact::Stick && matches!(w[1].modes.inner, Contact::Slide(_))
        })
        .map(|w| w[1].t)
        .collect();
    assert!(slips.len() >= 4, "{slips:?}");
    assert_close("first break-away", slips[0], fs / (K * V0), 1e-9, 0.0);
    let omega = K.sqrt();
    let alpha = ((V0 / omega) / ((fs - fc) / K)).atan();
    let period = (std::f64::consts::PI + 2.0 * alpha) / omega + 2.0 * (fs - fc) / (K * V0);
    for w in slips.windows(2) {
        assert_close("stick-slip period", w[1] - w[0], period, 1e-9, 0.0);
    }
    // While stuck the velocity is exactly zero: no creep, no chatter.
    assert!(
        run.iter()
            .filter(|s| s.modes.inner == Contact::Stick)
            .all(|s| s.y[VI] == 0.0)
    );
}

/// Upward crossings of v = v0 / 2 by the mass (linear interpolation between samples).
fn crossings(run: &[RigSample]) -> Vec<f64> {
    let half = V0 / 2.0;
    run.windows(2)
        .filter(|w| w[0].y[VI] < half && w[1].y[VI] >= half)
        .map(|w| w[0].t + (half - w[0].y[VI]) / (w[1].y[VI] - w[0].y[VI]) * (w[1].t - w[0].t))
        .collect()
}

/// LuGre (canonical 1995 parameters) gives a periodic stick-slip: successive periods agree
/// to 1e-4 s, the mass nearly stops for a large part of each period, and the period is within
/// 5 % of the switch-model Stribeck law with the same F_c, F_s, v_s and viscous term (the
/// bristles add only presliding compliance).
#[test]
fn lugre_stick_slip_is_periodic() {
    let law = Law::new_lugre(1.0, 1.5, 1e-3, 1e5, 1e5_f64.sqrt(), 0.4);
    let run = pull(
        &rig(law),
        40.0,
        M::Dopri5 {
            rtol: 1e-8,
            atol: 1e-12,
            max_step: 0.01,
        },
    );
    let ups = crossings(&run);
    assert!(ups.len() >= 4, "{ups:?}");
    let periods: Vec<f64> = ups.windows(2).map(|w| w[1] - w[0]).collect();
    for w in periods.windows(2).skip(1) {
        assert_close("LuGre period repeats", w[1], w[0], 1e-4, 0.0);
    }
    let stribeck = Law::Stribeck {
        fc: 1.0,
        fs: 1.5,
        vs: 1e-3,
        delta: 2.0,
        viscous: 0.4,
    };
    let srun = pull(
        &rig(stribeck),
        40.0,
        M::Dopri5 {
            rtol: 1e-10,
            atol: 1e-12,
            max_step: 0.01,
        },
    );
    let sups = crossings(&srun);
    let sp = sups[sups.len() - 1] - sups[sups.len() - 2];
    let p = *periods.last().unwrap();
    assert!(
        (p - sp).abs() < 0.05 * sp,
        "LuGre period {p} vs switch-model Stribeck {sp}"
    );
    let (t0, t1) = (ups[ups.len() - 2], ups[ups.len() - 1]);
    let in_period: Vec<&RigSample> = run.iter().filter(|s| s.t >= t0 && s.t < t1).collect();
    let slow =
        in_period.iter().filter(|s| s.y[VI].abs() < 1e-3).count() as f64 / in_period.len() as f64;
    assert!(slow > 0.4, "fraction of the period nearly stuck: {slow}");
}

/// Presliding: a LuGre contact at rest under a slow force ramp to 95 % of F_s creeps only by
/// the bristle deflection. Quasi-statically (|v| << v_s, so g = F_s, and sigma1 z', sigma2 v
/// negligible) dx = dz / (1 - sigma0 z / F_s) with sigma0 z = F, so
/// x = -(F_s / sigma0) ln(1 - F / F_s): 4.49e-5 m at 95 %, against 0.71 m of spring travel.
/// Tolerance 2 %.
#[test]
fn lugre_presliding_displacement_is_bristle_deflection() {
    let s0 = 1e5;
    let law = Law::new_lugre(1.0, 1.5, 1e-3, s0, s0.sqrt(), 0.4);
    let t_end = 0.95 * 1.5 / (K * V0);
    let run = pull(
        &rig(law),
        t_end,
        M::Dopri5 {
            rtol: 1e-10,
            atol: 1e-14,
            max_step: 0.01,
        },
    );
    let last = run.last().unwrap();
    let force = K * (V0 * last.t - last.y[XI]);
    let want = -(1.5 / s0) * (1.0 - force / 1.5).ln();
    assert_close("presliding x", last.y[XI], want, 0.0, 0.02);
}

/// Momentum balance: with purely viscous ground friction (c v), P' = -c v_M, so a closed
/// internal cycle from rest to rest cannot move the shell: x_M(end) = x_M(0) exactly
/// (tolerance 1e-10 m against a ~1 mm stroke of the shell during the cycle).
#[test]
fn viscous_ground_gives_no_net_motion() {
    let viscous = FrictionSpec::Stribeck {
        mu: 0.0,
        mu_static: None,
        stribeck_velocity: 1e-3,
        delta: 2.0,
        viscous: 0.5,
    };
    let mut job = motion_job(
        plant(GroundLoad::Total),
        viscous,
        coulomb(0.2),
        vec![block(
            ProfileKind::UtorqueForward,
            &[4.0, 22.0, 22.0, 4.0],
            DesignKind::StrokeExact,
        )],
    );
    job.duration = Some(40.0);
    job.integrator.output_dt = 0.01;
    let r = simulate::simulate(&job).unwrap();
    let peak = r
        .series
        .capsule_position
        .iter()
        .fold(0.0f64, |a, x| a.max(x.abs()));
    assert!(
        peak > 1e-4,
        "the shell should move during the cycle: {peak}"
    );
    assert!(
        r.summary.final_state.capsule_position.abs() < 1e-10,
        "{}",
        r.summary.final_state.capsule_position
    );
}

fn controlled(comp: Compensation) -> JobSpec {
    let mut job = motion_job(
        plant(GroundLoad::Total),
        coulomb(0.1),
        coulomb(0.2),
        vec![block(
            ProfileKind::UtorqueForward,
            &[4.0, 22.0, 22.0, 4.0],
            DesignKind::StrokeExact,
        )],
    );
    job.controller = ControllerSpec {
        law: ControlLaw::FeedbackLinearization,
        k1: 600.0,
        k2: 9e4,
        compensation: comp,
        ..ControllerSpec::default()
    };
    job
}

/// (4.21) corrected: e'' + k1 e' + k2 e = -f_i / m without compensation, so the IM lags by
/// F_c,i / (m k2) while sliding (errata); critically damped, it never overshoots that level
/// (max within [0.95, 1.001] of it). Feed-forward compensation removes most of it.
#[test]
fn feedback_linearization_steady_error_is_friction_over_gain() {
    let e_ss = 0.2 * 0.05 * 9.81 / (0.05 * 9e4);
    let r = simulate::simulate(&controlled(Compensation::None)).unwrap();
    let e = r.summary.inner_tracking.unwrap().max_abs_error;
    assert!(
        e > 0.95 * e_ss && e < 1.001 * e_ss,
        "max |e| = {e:e}, F_c/(m k2) = {e_ss:e}"
    );
    let r = simulate::simulate(&controlled(Compensation::Feedforward)).unwrap();
    let e = r.summary.inner_tracking.unwrap().max_abs_error;
    assert!(e < 0.05 * e_ss, "with feed-forward: {e:e}");
    let r = simulate::simulate(&controlled(Compensation::Model)).unwrap();
    let e = r.summary.inner_tracking.unwrap().max_abs_error;
    assert!(e < 0.05 * e_ss, "with model compensation: {e:e}");
}

/// The actuator saturates at max_force: the force never exceeds it, the time is reported.
#[test]
fn actuator_saturation_is_enforced_and_reported() {
    let mut job = controlled(Compensation::Feedforward);
    job.actuator.max_force = 0.5;
    let r = simulate::simulate(&job).unwrap();
    assert!(r.summary.saturated_time > 0.0);
    assert!(r.series.force.iter().all(|f| f.abs() <= 0.5 + 1e-12));
    assert!(
        r.events
            .iter()
            .any(|e| e.mode == "saturated+" || e.mode == "saturated-")
    );
    assert!(r.warnings.iter().any(|w| w.contains("saturated")));
}

/// Without ground friction only internal forces act, so the centre of mass
/// (M x_M + m x_m) / (M + m) never moves: not during the cycles, and not through the end-stop
/// impacts, whose map conserves momentum (tolerance 1e-15 m). Here e = k and the thesis
/// design overshoots, so the IM hits the front stop every cycle.
#[test]
fn frictionless_centre_of_mass_is_fixed_through_impacts() {
    let mut p = plant(GroundLoad::Total);
    p.end_stop = Some(p.half_stroke);
    let mut blk = block(
        ProfileKind::UtorqueForward,
        &[4.0, 22.0, 22.0, 4.0],
        DesignKind::Thesis,
    );
    blk.cycles = 3;
    let mut job = motion_job(p, FrictionSpec::None {}, coulomb(0.2), vec![blk]);
    job.integrator.output_dt = 1e-4;
    let r = simulate::simulate(&job).unwrap();
    assert!(
        r.events.iter().filter(|e| e.mode == "impact").count() >= 1,
        "{:?}",
        r.events
    );
    let (mm, m) = (0.396, 0.05);
    let com0 = m * -0.009 / (mm + m);
    for (xm, xi) in r
        .series
        .capsule_position
        .iter()
        .zip(&r.series.inner_position)
    {
        let com = (mm * xm + m * xi) / (mm + m);
        assert!(
            (com - com0).abs() < 1e-15,
            "centre of mass moved to {com:e}"
        );
    }
}
