//! The two-stage planner on the thesis's triangle path.

use capsubot_sim::spec::*;
use capsubot_sim::{JobSpec, simulate};

use crate::common::example;

/// (4.10)/(4.11) in floating point: floor((0.5 - 0.2) / 0.1 + 1) would give 3.
#[test]
fn grid_count_rounds_with_tolerance() {
    assert_eq!(grid_count([0.2, 0.5, 0.1]), 4);
    assert_eq!(grid_count([1.0, 7.0, 0.5]), 13);
    assert_eq!(grid_count([10.0, 30.0, 1.0]), 21);
    assert_eq!(grid_count([1.0, 1.0, 0.5]), 1);
}

/// Table 5.1, closed loop: the capsule follows 0 -> 25 mm in 8 s -> 0 in 16 s with final
/// and RMS tracking errors under 1 mm; exactly one contrarium cycle (at the turn).
#[test]
fn coulomb_triangle_is_tracked_within_a_millimetre() {
    let spec = JobSpec::from_json(&example("thesis_triangle_coulomb.json")).unwrap();
    let r = simulate(&spec).unwrap();
    let tr = r.summary.tracking.unwrap();
    assert!(tr.final_error.abs() < 1e-3 && tr.rms_error < 1e-3, "{tr:?}");
    assert_eq!(r.segments.len(), 16);
    assert_eq!(r.segments.iter().filter(|s| s.contrarium).count(), 1);
    assert!(
        r.segments[8].contrarium,
        "the contrarium cycle belongs to the first backward segment"
    );
    assert!(
        r.cycles
            .iter()
            .filter(|c| c.profile == ProfileKind::ContrariumBackward)
            .count()
            == 1
    );
}

/// Canonical LuGre with the simulated database also tracks within 1 mm.
#[test]
fn canonical_lugre_triangle_is_tracked_within_a_millimetre() {
    let spec = JobSpec::from_json(&example("canonical_lugre_triangle.json")).unwrap();
    let r = simulate(&spec).unwrap();
    let tr = r.summary.tracking.unwrap();
    assert!(tr.final_error.abs() < 1e-3 && tr.rms_error < 1e-3, "{tr:?}");
}

/// Under the ideal drive the inner friction is internal: the shell obeys
/// (M + m) a_M = -m a_r - f_g whatever the inner contact does (and the simulated database
/// leans on this to leave it out). Checked on the unscaled, stiff LuGre inner contact
/// (sigma0 = 1e5 N/m) against a frictionless one and a Coulomb one: the shell's samples agree
/// to 1e-9 m (the integrators' tolerance), while the actuator force, which does carry the
/// inner friction, differs by at least its Coulomb level. Then the simulated database rows
/// of the canonical triangle equal a whole cycle run with both contacts, to 1e-9 m.
#[test]
fn the_inner_friction_does_not_move_the_shell_under_an_ideal_drive() {
    let triangle = JobSpec::from_json(&example("canonical_lugre_triangle.json")).unwrap();
    let cycle = |inner: FrictionSpec, accelerations: Vec<f64>, design| {
        let mut spec = triangle.clone();
        spec.path = None;
        spec.friction.inner = inner;
        spec.controller.law = ControlLaw::Ideal;
        spec.motion = Some(vec![MotionBlock {
            profile: ProfileKind::UtorqueForward,
            accelerations,
            cycles: 1,
            design,
        }]);
        simulate(&spec).unwrap()
    };
    let stiff = FrictionSpec::Lugre {
        mu: 0.2,
        mu_static: Some(0.3),
        stribeck_velocity: 1e-3,
        sigma0: 1e5,
        sigma1: 316.0,
        sigma2: 0.4,
        z0: 0.0,
    };
    let coulomb = FrictionSpec::Coulomb {
        mu: 0.2,
        mu_static: None,
    };
    let acc = vec![2.5, 21.0, 21.0, 2.5];
    let free = cycle(FrictionSpec::None {}, acc.clone(), None);
    let inner_fc = 0.2 * triangle.plant.inner_mass * 9.81;
    for inner in [stiff, coulomb] {
        let r = cycle(inner, acc.clone(), None);
        assert_eq!(r.series.t, free.series.t);
        let dx = r
            .series
            .capsule_position
            .iter()
            .zip(&free.series.capsule_position)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            dx < 1e-9,
            "the shell moved by {dx:e} m with the inner friction"
        );
        let df = r
            .series
            .force
            .iter()
            .zip(&free.series.force)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            df > 0.9 * inner_fc,
            "the inner friction is not acting: force difference {df:e} N"
        );
    }
    let db = capsubot_sim::database::build(&capsubot_sim::database::DatabaseSpec::for_job(
        &triangle.clone().normalize().unwrap(),
    ))
    .unwrap();
    let rows: Vec<_> = db.utorque.iter().filter(|r| r.feasible).collect();
    assert!(rows.len() > 10);
    for row in [rows[0], rows[rows.len() / 2], rows[rows.len() - 1]] {
        let r = cycle(
            triangle.friction.inner.clone(),
            row.accelerations.clone(),
            Some(db.design),
        );
        let d = r.summary.final_state.capsule_position - row.displacement;
        assert!(d.abs() < 1e-9, "row {row:?}: {d:e} m");
    }
}

/// A path that stays put is held: no cycles, the capsule does not move.
#[test]
fn a_still_path_is_held() {
    let mut spec = JobSpec::from_json(&example("thesis_triangle_coulomb.json")).unwrap();
    spec.path = Some(PathSpec {
        waypoints: vec![[0.0, 0.0], [3.0, 0.0]],
    });
    let r = simulate(&spec).unwrap();
    assert!(r.cycles.is_empty());
    assert_eq!(r.summary.final_state.capsule_position, 0.0);
    assert!(
        r.segments
            .iter()
            .all(|s| s.cycles == 0 && s.profile.is_none())
    );
}

/// Closed loop (4.13 corrected) follows the path more closely than open loop (4.12), which
/// cannot see the shortfall of earlier segments: smaller RMS and maximum errors.
#[test]
fn closed_loop_beats_open_loop() {
    let mut spec = JobSpec::from_json(&example("thesis_triangle_coulomb.json")).unwrap();
    spec.planner.selection = Selection::MeanVelocity;
    let closed = simulate(&spec).unwrap().summary.tracking.unwrap();
    spec.planner.feedback = Feedback::OpenLoop;
    let open = simulate(&spec).unwrap().summary.tracking.unwrap();
    assert!(
        closed.rms_error < 0.5 * open.rms_error,
        "closed {closed:?} open {open:?}"
    );
    assert!(
        closed.max_abs_error < open.max_abs_error,
        "closed {closed:?} open {open:?}"
    );
}
