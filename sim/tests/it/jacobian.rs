//! The plant's right-hand side in jets (the exact Jacobian RODAS4 factors) against central
//! differences of the plain right-hand side, in every kind of mode.

use capsubot_sim::friction::Law;
use capsubot_sim::model::{Contact, Drive, Input, Modes, N, Plant, State, VI, XI, ZG, ZI};
use capsubot_sim::scalar::Jet;
use capsubot_sim::spec::Compensation;

const LUGRE_GROUND: Law = Law::new_lugre(0.4375, 0.656, 1e-3, 1e5, 316.0, 0.4);
const LUGRE_INNER: Law = Law::new_lugre(0.0981, 0.147, 1e-3, 1e5, 316.0, 0.4);
const STRIBECK: Law = Law::Stribeck {
    fc: 0.4,
    fs: 0.6,
    vs: 2e-3,
    delta: 2.0,
    viscous: 0.3,
};

fn plant(ground: Law, inner: Law, drive: Drive) -> Plant {
    Plant {
        shell_mass: 0.396,
        inner_mass: 0.05,
        end_stop: 0.009,
        ground,
        inner,
        drive,
        max_force: 3.0,
    }
}

fn force(compensation: Compensation) -> Drive {
    Drive::Force {
        feedback: true,
        k1: 600.0,
        k2: 9e4,
        compensation,
    }
}

fn modes(ground: Contact, inner: Contact, stop: i8, sat: i8) -> Modes {
    Modes {
        ground,
        inner,
        stop,
        sat,
    }
}

/// The Jacobian [df_i/dy_j (j < N), df_i/dt (j = N)] of `plant.rhs` at (t, y) from one
/// evaluation in jets of N + 1 directions, after checking that its value parts are the plain
/// evaluation bit for bit, and so are the guards made from them (RODAS4 takes a step end's
/// guards from the next step's Jacobian evaluation).
fn jet_jacobian(p: &Plant, t: f64, y: &State, m: &Modes, input: &Input) -> [[f64; N + 1]; N] {
    let yj: [Jet<{ N + 1 }>; N] = std::array::from_fn(|j| Jet::variable(y[j], j));
    let (fj, ev) = p.rhs(Jet::variable(t, N), &yj, m, input);
    let (f, _) = p.rhs(t, y, m, input);
    assert_eq!(fj.map(|x| x.re), f, "value parts");
    assert_eq!(
        p.guards_of(&ev.values(), y, m).map(f64::to_bits),
        p.guards(t, y, m, input).map(f64::to_bits),
        "guards from the value parts"
    );
    std::array::from_fn(|i| fj[i].du)
}

/// Central differences with steps 1e-6 of each argument's scale (second-order accurate).
fn central_jacobian(p: &Plant, t: f64, y: &State, m: &Modes, input: &Input) -> [[f64; N + 1]; N] {
    let mut jac = [[0.0; N + 1]; N];
    for j in 0..=N {
        let x = if j < N { y[j] } else { t };
        let h = 1e-6 * x.abs().max(if j == ZG || j == ZI { 1e-6 } else { 1e-2 });
        let at = |d: f64| {
            let mut yy = *y;
            let mut tt = t;
            if j < N {
                yy[j] += d;
            } else {
                tt += d;
            }
            p.rhs(tt, &yy, m, input).0
        };
        let (fp, fm) = (at(h), at(-h));
        for i in 0..N {
            jac[i][j] = (fp[i] - fm[i]) / (2.0 * h);
        }
    }
    jac
}

/// A desired trajectory accelerating at 21 m/s^2 from t0 = 0.1 s, the shell's nominal one
/// decelerating.
fn sliding_input() -> Input {
    Input {
        t0: 0.1,
        x: -0.004,
        v: 0.03,
        a: 21.0,
        shell_x: 0.001,
        shell_v: 0.004,
        shell_a: -2.0,
        ff_dir: 1.0,
        held: None,
    }
}

/// (x_M, v_M, x_m, v_m, z_g, z_i, work, |work|) at `T` [s]: both contacts sliding, at speeds
/// where the LuGre levels' exponentials matter (|v| of a few v_s).
const SLIDING: State = [0.001, 0.0031, -0.0035, 0.0052, 3.1e-6, 7.4e-7, 0.0, 0.0];
const T: f64 = 0.1012;

#[test]
fn the_jet_jacobian_equals_central_differences_in_every_mode() {
    let input = sliding_input();
    let (t, y) = (T, SLIDING);
    let smooth = modes(Contact::Smooth, Contact::Smooth, 0, 0);
    let held = Input {
        held: Some(0.7),
        ..input
    };
    let cases = [
        (
            "feedback, feed-forward, LuGre both",
            plant(LUGRE_GROUND, LUGRE_INNER, force(Compensation::Feedforward)),
            smooth,
            input,
        ),
        (
            "feedback, model compensation",
            plant(LUGRE_GROUND, LUGRE_INNER, force(Compensation::Model)),
            smooth,
            input,
        ),
        (
            "held force (sampled control)",
            plant(LUGRE_GROUND, LUGRE_INNER, force(Compensation::None)),
            smooth,
            held,
        ),
        (
            "Stribeck ground sliding back, inner sliding",
            plant(STRIBECK, STRIBECK, force(Compensation::Feedforward)),
            modes(Contact::Slide(-1), Contact::Slide(1), 0, 0),
            input,
        ),
        (
            "saturated, ground stuck, inner LuGre",
            plant(STRIBECK, LUGRE_INNER, force(Compensation::Model)),
            modes(Contact::Stick, Contact::Smooth, 0, 1),
            input,
        ),
        (
            "inner stuck, coupled",
            plant(LUGRE_GROUND, STRIBECK, force(Compensation::Feedforward)),
            modes(Contact::Smooth, Contact::Stick, 0, 0),
            input,
        ),
        (
            "ideal drive, LuGre both",
            plant(LUGRE_GROUND, LUGRE_INNER, Drive::Ideal),
            smooth,
            input,
        ),
        (
            "ideal drive against the front stop",
            plant(LUGRE_GROUND, LUGRE_INNER, Drive::Ideal),
            modes(Contact::Smooth, Contact::Smooth, 1, 0),
            input,
        ),
    ];
    for (name, p, m, inp) in cases {
        let exact = jet_jacobian(&p, t, &y, &m, &inp);
        let approx = central_jacobian(&p, t, &y, &m, &inp);
        for i in 0..N {
            let scale = exact[i].iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            for j in 0..=N {
                let d = (exact[i][j] - approx[i][j]).abs();
                assert!(
                    d <= 1e-6 * scale.max(1e-12),
                    "{name}: df{i}/d{j}: jets {:e}, differences {:e}",
                    exact[i][j],
                    approx[i][j]
                );
            }
        }
        // Not vacuous: the accelerations' rows carry derivatives (the friction, the drive).
        assert!(
            exact[1]
                .iter()
                .chain(&exact[3])
                .filter(|v| **v != 0.0)
                .count()
                >= 2,
            "{name}: no derivatives of the accelerations"
        );
    }
}

/// `Plant::prescribed_acceleration` is what Dormand-Prince trusts in place of integrating
/// x_m and v_m (the `Ode` invariant): wherever it says `Some(a)`, the right-hand side gives
/// x_m' = v_m and v_m' = a and reads no x_m (its jets' x_m column is zero, and so is the
/// plant's declared read). It says `Some` for the ideal drive free of the stops only.
#[test]
fn a_prescribed_acceleration_is_the_right_hand_sides() {
    let input = sliding_input();
    let (t, y) = (T, SLIDING);
    let contacts = [
        Contact::Smooth,
        Contact::Stick,
        Contact::Slide(1),
        Contact::Slide(-1),
    ];
    let mut prescribed = 0;
    for drive in [Drive::Ideal, force(Compensation::Model)] {
        for (ground, inner) in [(LUGRE_GROUND, LUGRE_INNER), (STRIBECK, STRIBECK)] {
            let p = plant(ground, inner, drive);
            for g in contacts {
                for i in contacts {
                    for stop in [-1, 0, 1] {
                        let m = modes(g, i, stop, 0);
                        let a = p.prescribed_acceleration(&m, &input);
                        assert_eq!(
                            a.is_some(),
                            drive == Drive::Ideal && stop == 0,
                            "{drive:?} stop {stop}"
                        );
                        let Some(a) = a else { continue };
                        prescribed += 1;
                        let (f, _) = p.rhs(t, &y, &m, &input);
                        assert_eq!((f[XI], f[VI]), (y[VI], a), "{g:?} {i:?}");
                        assert!(!p.reads(&m).states[XI], "{g:?} {i:?}: reads x_m");
                        let jac = jet_jacobian(&p, t, &y, &m, &input);
                        assert!(
                            jac.iter().all(|row| row[XI] == 0.0),
                            "{g:?} {i:?}: depends on x_m"
                        );
                    }
                }
            }
        }
    }
    assert_eq!(
        prescribed,
        2 * 4 * 4,
        "every ideal-drive free mode was checked"
    );
}
