//! Jacobians of the smooth-sign model against central differences and the corrected
//! (3.40) / (3.47) closed forms (errata).

use capsubot_sim::linearize::*;
use capsubot_sim::spec::*;

use crate::common::*;

fn spec(ground: FrictionSpec, inner: FrictionSpec) -> LinearizeSpec {
    LinearizeSpec {
        plant: plant(GroundLoad::Shell),
        friction: FrictionPair { ground, inner },
        sharpness: 30.0,
        operating_point: OperatingPoint::default(),
    }
    .normalize()
    .unwrap()
}

/// A and B equal the closed forms (1e-12 relative), and automatic differentiation equals
/// central differences (1e-6 relative).
fn assert_model<const N: usize>(l: &Linearization, want_a: &[[f64; N]; N], want_b: &[f64; N]) {
    for i in 0..N {
        for j in 0..N {
            assert_close(
                &format!("A[{i}][{j}]"),
                l.a[i][j],
                want_a[i][j],
                1e-12,
                1e-12,
            );
        }
        assert_close(&format!("B[{i}]"), l.b[i][0], want_b[i], 1e-12, 1e-12);
    }
    assert!(
        l.finite_difference_deviation < 1e-6,
        "{}",
        l.finite_difference_deviation
    );
}

/// (3.35) as printed equals tanh(k artanh x), and (3.37) is its derivative (central
/// differences, 1e-7 relative).
#[test]
fn smooth_sign_and_its_slope() {
    for x in [-0.9, -0.3, -0.01, 0.0, 0.004, 0.2, 0.7] {
        assert_close(
            "sgn_k",
            smooth_sign(x, 30.0),
            smooth_sign_thesis(x, 30.0),
            1e-14,
            1e-12,
        );
        let h = 1e-6;
        let fd = (smooth_sign(x + h, 30.0) - smooth_sign(x - h, 30.0)) / (2.0 * h);
        assert_close("(3.37)", smooth_sign_slope(x, 30.0), fd, 1e-6, 1e-6);
        let a = 1.0 + x;
        let b = 1.0 - x;
        let printed = 4.0 * 30.0 * (1.0 - x * x).powf(29.0) / (a.powf(30.0) + b.powf(30.0)).powi(2);
        assert_close(
            "(3.37) printed",
            smooth_sign_slope(x, 30.0),
            printed,
            1e-12,
            1e-10,
        );
    }
    assert_eq!(smooth_sign(1.5, 30.0), 1.0);
}

/// Corrected (3.40): the 4-state Coulomb model at rest (errata), to 1e-12 relative.
#[test]
fn coulomb_jacobian_is_corrected_3_40() {
    let l = linearize(&spec(coulomb(0.1), coulomb(0.2)));
    assert_eq!(l.state_names, ["x_M", "v_M", "x_m", "v_m"]);
    let (mm, m, g, k) = (0.396, 0.05, 9.81, 30.0);
    let ng = mm * g;
    let want_a = [
        [0.0, 1.0, 0.0, 0.0],
        [
            0.0,
            -k * (0.1 * ng + 0.2 * m * g) / mm,
            0.0,
            k * 0.2 * m * g / mm,
        ],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, k * 0.2 * g, 0.0, -k * 0.2 * g],
    ];
    let want_b = [0.0, -1.0 / mm, 0.0, 1.0 / m];
    assert_model(&l, &want_a, &want_b);
    // Two position integrators: two zero eigenvalues; the trace is the sum of the others.
    let trace: f64 = (0..4).map(|i| l.a[i][i]).sum();
    let sum: f64 = l.eigenvalues.iter().map(|e| e[0]).sum();
    assert_close("trace", sum, trace, 1e-9, 1e-12);
    assert_eq!(
        l.eigenvalues
            .iter()
            .filter(|e| e[0].abs() < 1e-9 && e[1].abs() < 1e-9)
            .count(),
        2
    );
    // Smooth-sign friction is linear damping at rest, and a linear capsule cannot crawl:
    // d/dt (M v_M + m v_m) = -k F_cg v_M makes w = (k F_cg, M, 0, m) a left null vector of
    // both A and B, so one direction is uncontrollable and the rank is 3, not 4.
    let w = [k * 0.1 * ng, mm, 0.0, m];
    for j in 0..4 {
        let wa: f64 = (0..4).map(|i| w[i] * l.a[i][j]).sum();
        assert!(wa.abs() < 1e-9, "w A[{j}] = {wa}");
    }
    let wb: f64 = (0..4).map(|i| w[i] * l.b[i][0]).sum();
    assert!(wb.abs() < 1e-12, "w B = {wb}");
    assert_eq!(l.controllability_rank, 3);
}

/// Corrected (3.47): the 6-state LuGre model at rest (errata), to 1e-12 relative.
#[test]
fn lugre_jacobian_is_corrected_3_47() {
    let lg = |s0, s1, s2| FrictionSpec::Lugre {
        mu: 0.1,
        mu_static: Some(0.15),
        stribeck_velocity: 1e-3,
        sigma0: s0,
        sigma1: s1,
        sigma2: s2,
        z0: 0.0,
    };
    let (s0g, s1g, s2g) = (4.0e4, 130.0, 0.2);
    let (s0i, s1i, s2i) = (9.0e3, 30.0, 0.05);
    let l = linearize(&spec(lg(s0g, s1g, s2g), lg(s0i, s1i, s2i)));
    assert_eq!(l.state_names, ["x_M", "v_M", "z_g", "x_m", "v_m", "z_i"]);
    let (mm, m) = (0.396, 0.05);
    let want_a = [
        [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        [
            0.0,
            -(s1g + s2g + s1i + s2i) / mm,
            -s0g / mm,
            0.0,
            (s1i + s2i) / mm,
            s0i / mm,
        ],
        [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        [0.0, (s1i + s2i) / m, 0.0, 0.0, -(s1i + s2i) / m, -s0i / m],
        [0.0, -1.0, 0.0, 0.0, 1.0, 0.0],
    ];
    let want_b = [0.0, -1.0 / mm, 0.0, 0.0, 1.0 / m, 0.0];
    assert_model(&l, &want_a, &want_b);
    // z_g - x_M and z_i - (x_m - x_M) are conserved by the linear model (their rows of A are
    // differences of identical rows and B has no entry there): rank 6 - 2 = 4.
    assert_eq!(l.controllability_rank, 4);
}

/// Away from rest (sliding, Stribeck, bristles deflected) automatic differentiation still
/// equals central differences (1e-6 relative).
#[test]
fn jacobians_match_central_differences_at_moving_points() {
    let stribeck = FrictionSpec::Stribeck {
        mu: 0.1,
        mu_static: Some(0.15),
        stribeck_velocity: 0.01,
        delta: 2.0,
        viscous: 0.1,
    };
    let lg = FrictionSpec::Lugre {
        mu: 0.2,
        mu_static: Some(0.3),
        stribeck_velocity: 0.01,
        sigma0: 1e4,
        sigma1: 30.0,
        sigma2: 0.05,
        z0: 0.0,
    };
    for (g, i) in [
        (stribeck.clone(), coulomb(0.2)),
        (stribeck, lg.clone()),
        (lg.clone(), lg),
    ] {
        let mut s = spec(g, i);
        s.operating_point = OperatingPoint {
            capsule_position: 0.01,
            capsule_velocity: 0.02,
            ground_bristle: 2e-6,
            inner_position: 0.015,
            inner_velocity: -0.05,
            inner_bristle: -1e-6,
            force: 0.3,
        };
        let l = linearize(&s);
        assert!(
            l.finite_difference_deviation < 1e-6,
            "{:?}: {}",
            l.state_names,
            l.finite_difference_deviation
        );
    }
}

/// Without friction the total momentum M v_M + m v_m is conserved whatever F does, so the
/// pair is not controllable: rank 2 of 4 ([B, AB] span it, A^2 B = 0).
#[test]
fn frictionless_capsule_is_not_controllable() {
    let l = linearize(&spec(FrictionSpec::None {}, FrictionSpec::None {}));
    assert_eq!(l.controllability_rank, 2);
    assert!(!l.controllable);
}
