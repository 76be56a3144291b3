//! Friction laws against each other and against their closed forms.

use capsubot_sim::friction::Law;
use capsubot_sim::integrate::{Advance, Integrator, Method as M, Ode};
use capsubot_sim::model::{Guards, NG, State, ZI};
use capsubot_sim::simulate;
use capsubot_sim::spec::*;

use crate::common::*;

/// Stribeck with F_s = F_c and no viscous term is Coulomb: the same run, to the last bit
/// (the Stribeck term is (F_s - F_c) exp(..) = 0 exactly).
#[test]
fn stribeck_with_equal_levels_is_coulomb() {
    let blocks = vec![
        block(
            ProfileKind::UtorqueForward,
            &[4.0, 20.0, 20.0, 4.0],
            DesignKind::StrokeExact,
        ),
        block(
            ProfileKind::ContrariumBackward,
            &[20.0, 4.0],
            DesignKind::StrokeExact,
        ),
    ];
    let stribeck = |mu| FrictionSpec::Stribeck {
        mu,
        mu_static: None,
        stribeck_velocity: 1e-3,
        delta: 2.0,
        viscous: 0.0,
    };
    let a = simulate(&motion_job(
        plant(GroundLoad::Total),
        coulomb(0.1),
        coulomb(0.2),
        blocks.clone(),
    ))
    .unwrap();
    let b = simulate(&motion_job(
        plant(GroundLoad::Total),
        stribeck(0.1),
        stribeck(0.2),
        blocks,
    ))
    .unwrap();
    assert_eq!(a.series, b.series);
    assert_eq!(a.summary.final_state, b.summary.final_state);
}

fn lugre_ground(sigma0: f64) -> FrictionSpec {
    // Bristle mode critically damped for the whole robot's mass: sigma1 = 2 sqrt(sigma0 (M + m)).
    FrictionSpec::Lugre {
        mu: 0.1,
        mu_static: Some(0.15),
        stribeck_velocity: 1e-3,
        sigma0,
        sigma1: 2.0 * (sigma0 * 0.446).sqrt(),
        sigma2: 0.0,
        z0: 0.0,
    }
}

/// LuGre tends to the switch-model Stribeck law (same F_c, F_s, v_s, delta = 2) as the
/// bristles stiffen: the one-cycle displacement error falls with sigma0, below 5 % at 1e6 N/m (it falls about
/// threefold per decade).
#[test]
fn lugre_converges_to_stribeck_as_sigma0_grows() {
    let blk = vec![block(
        ProfileKind::UtorqueForward,
        &[4.0, 22.0, 22.0, 4.0],
        DesignKind::StrokeExact,
    )];
    let stribeck = FrictionSpec::Stribeck {
        mu: 0.1,
        mu_static: Some(0.15),
        stribeck_velocity: 1e-3,
        delta: 2.0,
        viscous: 0.0,
    };
    let mut job = motion_job(
        plant(GroundLoad::Total),
        stribeck,
        coulomb(0.2),
        blk.clone(),
    );
    job.duration = Some(0.5);
    let x_ref = simulate(&job).unwrap().summary.final_state.capsule_position;
    let mut errs = Vec::new();
    for s0 in [1e3, 1e4, 1e5, 1e6] {
        let mut job = motion_job(
            plant(GroundLoad::Total),
            lugre_ground(s0),
            coulomb(0.2),
            blk.clone(),
        );
        job.duration = Some(0.5);
        let x = simulate(&job).unwrap().summary.final_state.capsule_position;
        errs.push(((x - x_ref) / x_ref).abs());
    }
    for w in errs.windows(2) {
        assert!(w[1] < w[0], "error does not fall with sigma0: {errs:?}");
    }
    assert!(errs[3] < 0.05, "{errs:?}");
}

/// z' of one LuGre contact at a fixed sliding velocity (the rest of the state frozen).
struct Bristle {
    law: Law,
    v: f64,
}

impl Ode for Bristle {
    fn rhs(&self, _t: f64, y: &State) -> State {
        let mut d = [0.0; 8];
        d[ZI] = self.law.lugre(self.v, y[ZI]).1;
        d
    }
    fn guards(&self, _t: f64, _y: &State) -> Guards {
        [f64::INFINITY; NG]
    }
    fn watch(&self, _y: &State) -> f64 {
        1.0
    }
}

/// The steady-state LuGre force at constant velocity is sgn(v) g(v) + sigma2 v (closed form
/// z_ss = sgn(v) g(v) / sigma0), reached by integrating z' (tolerance 1e-9 relative).
#[test]
fn lugre_steady_state_force_is_g_plus_viscous() {
    let law = Law::new_lugre(1.0, 1.5, 1e-3, 1e5, 1e5_f64.sqrt(), 0.4);
    for v in [-0.1, -0.01, -1e-3, 5e-4, 2e-3, 0.05] {
        let ode = Bristle { law, v };
        let mut integ = Integrator::new(
            M::Dopri5 {
                rtol: 1e-12,
                atol: 1e-16,
                max_step: 1.0,
            },
            10_000_000,
        );
        let (mut t, mut y) = (0.0, [0.0; 8]);
        let t_end = 60.0 * law.lugre_g(v) / (1e5 * v.abs());
        assert_eq!(
            integ.advance(&ode, &mut t, &mut y, t_end, None).unwrap(),
            Advance::Reached
        );
        let f = law.lugre(v, y[ZI]).0;
        let want = v.signum() * law.lugre_g(v) + 0.4 * v;
        assert_close(&format!("f_ss at v = {v}"), f, want, 0.0, 1e-9);
        assert_close("steady_state()", law.steady_state(v), want, 0.0, 1e-15);
    }
}
