//! Closed-form cycles (3.48)-(3.60), (4.1)-(4.9) against the event-located simulator.

use capsubot_sim::profile::design;
use capsubot_sim::profile::design_plant;
use capsubot_sim::simulate;
use capsubot_sim::spec::*;

use crate::common::*;

/// Grid of (small, big) magnitudes over which the closed forms are checked.
fn grid() -> Vec<(f64, f64)> {
    let mut g = Vec::new();
    for i in 0..10 {
        for j in 0..8 {
            g.push((0.5 + 0.7 * i as f64, 9.0 + 3.0 * j as f64));
        }
    }
    g
}

/// (4.2)/(4.8) against one simulated cycle (ideal drive, Coulomb ground), for both designs,
/// both load conventions, all four profiles. Tolerance: 1e-12 m + 1e-9 relative; the
/// simulator integrates piecewise-constant accelerations with events located to ~1e-15 s,
/// so it reproduces the closed form to rounding.
#[test]
fn one_cycle_displacement_matches_closed_form() {
    let mut checked = 0;
    for load in [GroundLoad::Total, GroundLoad::Shell] {
        let p = plant(load);
        let mut pn = p.clone();
        pn.normalize("plant").unwrap();
        let dp = design_plant(&pn, &coulomb(0.1), None);
        for kind in [DesignKind::StrokeExact, DesignKind::Thesis] {
            for (small, big) in grid() {
                for profile in [
                    ProfileKind::UtorqueForward,
                    ProfileKind::UtorqueBackward,
                    ProfileKind::ContrariumForward,
                    ProfileKind::ContrariumBackward,
                ] {
                    let acc = if profile.is_utorque() {
                        vec![small, big, big, small]
                    } else {
                        vec![big, small]
                    };
                    let d = design(&dp, profile, &acc, kind, None);
                    if !d.feasible {
                        continue;
                    }
                    let job = motion_job(
                        p.clone(),
                        coulomb(0.1),
                        coulomb(0.2),
                        vec![block(profile, &acc, kind)],
                    );
                    let r = simulate(&job).unwrap();
                    let x = r.summary.final_state.capsule_position;
                    assert_close(
                        &format!("{load:?} {kind:?} {profile:?} {acc:?} displacement"),
                        x,
                        d.displacement,
                        1e-12,
                        1e-9,
                    );
                    // The cycle closes: the IM is back at its finishing end, at rest.
                    let xr = r.summary.final_state.inner_position - x;
                    assert_close(
                        "cycle closure x_r",
                        xr,
                        profile.finish_end() * 0.009,
                        1e-12,
                        0.0,
                    );
                    assert!(
                        r.summary.final_state.capsule_velocity == 0.0,
                        "shell at rest (stuck) at the cycle end"
                    );
                    // The extremes located by the simulator equal the designed ones.
                    assert_close(
                        "x_r max",
                        r.summary.relative_position_max,
                        d.relative_position_max,
                        1e-12,
                        1e-9,
                    );
                    assert_close(
                        "x_r min",
                        r.summary.relative_position_min,
                        d.relative_position_min,
                        1e-12,
                        1e-9,
                    );
                    checked += 1;
                }
            }
        }
    }
    assert!(
        checked >= 4 * 50,
        "only {checked} feasible designs were checked"
    );
}

/// The stroke-exact design never exceeds k, located where v_r = 0 (tolerance 1e-15 m);
/// the thesis design (3.51) overshoots by v_Mu12^2 / (2 (a_Mu2 + A2)) (errata), which the
/// simulator reproduces to 1e-12 m.
#[test]
fn stroke_exact_never_exceeds_half_stroke_and_thesis_overshoot_is_as_predicted() {
    let p = plant(GroundLoad::Shell);
    let k = p.half_stroke;
    let mut pn = p.clone();
    pn.normalize("plant").unwrap();
    let dp = design_plant(&pn, &coulomb(0.1), None);
    let mut n = 0;
    for (small, big) in grid() {
        let acc = [small, big, big, small];
        let d = design(
            &dp,
            ProfileKind::UtorqueForward,
            &acc,
            DesignKind::StrokeExact,
            None,
        );
        if !d.feasible {
            continue;
        }
        let r = simulate(&motion_job(
            p.clone(),
            coulomb(0.1),
            coulomb(0.2),
            vec![block(
                ProfileKind::UtorqueForward,
                &acc,
                DesignKind::StrokeExact,
            )],
        ))
        .unwrap();
        assert!(
            r.summary.relative_position_max <= k + 1e-15,
            "{acc:?}: peak {} > k",
            r.summary.relative_position_max
        );
        assert_close(
            "stroke-exact peak",
            r.summary.relative_position_max,
            k,
            1e-15,
            0.0,
        );

        let dt = design(
            &dp,
            ProfileKind::UtorqueForward,
            &acc,
            DesignKind::Thesis,
            None,
        );
        let a_m2 = dt.capsule_accelerations[1];
        let v_m12 = dt.capsule_velocities[0];
        let overshoot = v_m12 * v_m12 / (2.0 * (a_m2 + big));
        let rt = simulate(&motion_job(
            p.clone(),
            coulomb(0.1),
            coulomb(0.2),
            vec![block(ProfileKind::UtorqueForward, &acc, DesignKind::Thesis)],
        ))
        .unwrap();
        assert_close(
            "thesis overshoot",
            rt.summary.relative_position_max - k,
            overshoot,
            1e-12,
            1e-6,
        );
        n += 1;
    }
    assert!(n >= 20);
}

/// The worked example printed by `capsubot design`: closure and the corrected (3.50).
#[test]
fn design_reports_consistent_times() {
    let mut p = plant(GroundLoad::Shell);
    p.normalize("plant").unwrap();
    let dp = design_plant(&p, &coulomb(0.1), None);
    let d = design(
        &dp,
        ProfileKind::UtorqueForward,
        &[5.0, 20.0, 20.0, 5.0],
        DesignKind::StrokeExact,
        None,
    );
    assert!(d.feasible, "{:?}", d.violations);
    let sum: f64 = d.durations.iter().sum();
    assert_close(
        "cycle time = sum of steps (4.3)",
        d.cycle_time,
        sum,
        0.0,
        1e-15,
    );
    // (3.50) corrected: the shell stops |v_Mu34| / |a_Mu4| after step 3.
    let t3: f64 = d.durations[..3].iter().sum();
    assert_close(
        "t_us",
        d.shell_stop_time,
        t3 + d.capsule_velocities[1] / -d.capsule_accelerations[3],
        0.0,
        1e-14,
    );
    // (4.2) written out from the step velocities.
    let (u, v34) = (d.capsule_velocities[0], d.capsule_velocities[1]);
    let (a2, a3, a4) = (
        d.capsule_accelerations[1],
        d.capsule_accelerations[2],
        d.capsule_accelerations[3],
    );
    let x = u * u / (2.0 * a2) + (v34 * v34 - u * u) / (2.0 * a3) - v34 * v34 / (2.0 * a4);
    assert_close("(4.2)", d.displacement, x, 0.0, 1e-12);
    assert_close(
        "(4.1)",
        d.average_velocity,
        d.displacement / d.cycle_time,
        0.0,
        1e-15,
    );
}

/// Validity conditions: break-away in step 1 and the end stop are reported.
#[test]
fn infeasible_designs_name_their_violations() {
    let mut p = plant(GroundLoad::Shell);
    p.normalize("plant").unwrap();
    let dp = design_plant(&p, &coulomb(0.1), Some(&ActuatorSpec::default()));
    // m A1 = 0.05 * 10 = 0.5 N > mu M g = 0.388 N: the shell slides backward in step 1.
    let d = design(
        &dp,
        ProfileKind::UtorqueForward,
        &[10.0, 20.0, 20.0, 5.0],
        DesignKind::StrokeExact,
        None,
    );
    assert!(!d.feasible);
    assert!(
        d.violations.iter().any(|v| v.starts_with("step 1")),
        "{:?}",
        d.violations
    );
    let d = design(
        &dp,
        ProfileKind::UtorqueForward,
        &[5.0, 40.0, 40.0, 5.0],
        DesignKind::StrokeExact,
        None,
    );
    assert!(
        d.violations.iter().any(|v| v.contains("max_acceleration")),
        "{:?}",
        d.violations
    );
}

/// An infeasible explicit block still runs (with a warning) and the hard end stop holds:
/// e = k makes the thesis design's overshoot hit it.
#[test]
fn infeasible_block_runs_and_end_stop_holds() {
    let mut p = plant(GroundLoad::Shell);
    p.end_stop = Some(p.half_stroke);
    let job = motion_job(
        p,
        coulomb(0.1),
        coulomb(0.2),
        vec![block(
            ProfileKind::UtorqueForward,
            &[5.0, 20.0, 20.0, 5.0],
            DesignKind::Thesis,
        )],
    );
    let r = simulate(&job).unwrap();
    assert!(
        r.events.iter().any(|e| e.mode == "impact"),
        "no impact event"
    );
    assert!(
        r.warnings.iter().any(|w| w.contains("impact")),
        "{:?}",
        r.warnings
    );
    assert!(
        r.warnings.iter().any(|w| w.contains("infeasible")),
        "{:?}",
        r.warnings
    );
    assert!(
        r.summary.relative_position_max <= 0.009 + 1e-12,
        "{}",
        r.summary.relative_position_max
    );
}

/// RK4 with a fixed step and Dopri5 agree on a cycle (tolerance 1e-11 m): the inputs are
/// piecewise constant and both methods stop exactly at the breakpoints and events.
#[test]
fn rk4_and_dopri5_agree() {
    let p = plant(GroundLoad::Total);
    let mut job = motion_job(
        p,
        coulomb(0.1),
        coulomb(0.2),
        vec![block(
            ProfileKind::UtorqueForward,
            &[4.0, 22.0, 22.0, 4.0],
            DesignKind::StrokeExact,
        )],
    );
    let a = simulate(&job).unwrap();
    job.integrator.method = Method::Rk4;
    job.integrator.dt = 1e-4;
    let b = simulate(&job).unwrap();
    assert_close(
        "rk4 vs dopri5",
        b.summary.final_state.capsule_position,
        a.summary.final_state.capsule_position,
        1e-11,
        0.0,
    );
}

/// Energy balance of a rest-to-rest cycle: the actuator's net work equals what friction
/// dissipates, F_c,g times the distance the shell slid plus F_c,i times the relative travel
/// of the IM (4k for a stroke-exact utorque cycle, 2k for contrarium). Tolerance 1e-12 J.
#[test]
fn actuator_work_equals_friction_dissipation() {
    let p = plant(GroundLoad::Total);
    let (mm, m, g, k) = (0.396, 0.05, 9.81, 0.009);
    let (fcg, fci) = (0.1 * (mm + m) * g, 0.2 * m * g);
    for (profile, acc, travel) in [
        (
            ProfileKind::UtorqueForward,
            vec![4.0, 22.0, 22.0, 4.0],
            4.0 * k,
        ),
        (
            ProfileKind::UtorqueBackward,
            vec![6.0, 14.0, 18.0, 3.0],
            4.0 * k,
        ),
        (ProfileKind::ContrariumForward, vec![20.0, 5.0], 2.0 * k),
        (ProfileKind::ContrariumBackward, vec![12.0, 2.0], 2.0 * k),
    ] {
        let r = simulate(&motion_job(
            p.clone(),
            coulomb(0.1),
            coulomb(0.2),
            vec![block(profile, &acc, DesignKind::StrokeExact)],
        ))
        .unwrap();
        let x = r.summary.final_state.capsule_position;
        assert_close(
            &format!("{profile:?} work"),
            r.summary.energy,
            fcg * x.abs() + fci * travel,
            1e-12,
            0.0,
        );
        assert!(r.summary.energy_absolute >= r.summary.energy);
    }
}
