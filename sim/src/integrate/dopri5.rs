//! Dormand-Prince 5(4): the tableau (Dormand & Prince 1980, as Hairer's dopri5.f has it),
//! the stages over the states a step integrates, the error estimate and the dense output.

use crate::model::{AWORK, N, N_CONTROLLED, State, VI, VM, WORK, XI, XM, ZG, ZI};

use super::ode::*;

/// The scaled RMS error of a Dormand-Prince step's embedded 4th-order estimate over the
/// states `L` integrates (a prescribed x_m, v_m have none), divided by all the
/// controlled ones either way: a step along a prescribed path is the one that integrating
/// x_m and v_m took, up to rounding.
#[inline(always)]
pub(super) fn dopri5_error<L: Layout>(
    h: f64,
    y: &State,
    y1: &State,
    k: &[State; 7],
    rtol: f64,
    atol: f64,
) -> f64 {
    let mut sum = 0.0;
    for &i in L::CONTROLLED {
        let e = h * stage_sum(k, &[E1, E3, E4, E5, E6, E7], i);
        let sc = atol + rtol * y[i].abs().max(y1[i].abs());
        sum += (e / sc) * (e / sc);
    }
    (sum / N_CONTROLLED as f64).sqrt()
}

/// w . (k1, k3, k4, k5, k6, k7) in component `i`, summed left to right: the combinations
/// of the error estimate and the dense output (k2's weight is zero in both).
#[inline(always)]
pub(super) fn stage_sum(k: &[State; 7], w: &[f64; 6], i: usize) -> f64 {
    w[0] * k[0][i]
        + w[1] * k[2][i]
        + w[2] * k[3][i]
        + w[3] * k[4][i]
        + w[4] * k[5][i]
        + w[5] * k[6][i]
}

pub(super) const C2: f64 = 1.0 / 5.0;
pub(super) const C3: f64 = 3.0 / 10.0;
pub(super) const C4: f64 = 4.0 / 5.0;
pub(super) const C5: f64 = 8.0 / 9.0;
pub(super) const A21: f64 = 1.0 / 5.0;
pub(super) const A31: f64 = 3.0 / 40.0;
pub(super) const A32: f64 = 9.0 / 40.0;
pub(super) const A41: f64 = 44.0 / 45.0;
pub(super) const A42: f64 = -56.0 / 15.0;
pub(super) const A43: f64 = 32.0 / 9.0;
pub(super) const A51: f64 = 19372.0 / 6561.0;
pub(super) const A52: f64 = -25360.0 / 2187.0;
pub(super) const A53: f64 = 64448.0 / 6561.0;
pub(super) const A54: f64 = -212.0 / 729.0;
pub(super) const A61: f64 = 9017.0 / 3168.0;
pub(super) const A62: f64 = -355.0 / 33.0;
pub(super) const A63: f64 = 46732.0 / 5247.0;
pub(super) const A64: f64 = 49.0 / 176.0;
pub(super) const A65: f64 = -5103.0 / 18656.0;
pub(super) const B1: f64 = 35.0 / 384.0;
pub(super) const B3: f64 = 500.0 / 1113.0;
pub(super) const B4: f64 = 125.0 / 192.0;
pub(super) const B5: f64 = -2187.0 / 6784.0;
pub(super) const B6: f64 = 11.0 / 84.0;
pub(super) const E1: f64 = 71.0 / 57600.0;
pub(super) const E3: f64 = -71.0 / 16695.0;
pub(super) const E4: f64 = 71.0 / 1920.0;
pub(super) const E5: f64 = -17253.0 / 339200.0;
pub(super) const E6: f64 = 22.0 / 525.0;
pub(super) const E7: f64 = -1.0 / 40.0;

/// The IM's motion under a prescribed acceleration `a` [m/s^2] from `x0` [m], `v0` [m/s] at
/// `t0` [s] ([`Ode::prescribed_acceleration`]): what a Dormand-Prince step reads for x_m and
/// v_m instead of integrating them.
#[derive(Debug, Clone, Copy)]
pub(super) struct Path {
    pub(super) t0: f64,
    pub(super) x0: f64,
    pub(super) v0: f64,
    pub(super) a: f64,
}

impl Path {
    /// At `t0` from the state `y` there.
    pub(super) fn from(t0: f64, y: &State, a: f64) -> Path {
        Path {
            t0,
            x0: y[XI],
            v0: y[VI],
            a,
        }
    }
}

/// The states a Dormand-Prince step integrates, and where it takes the others: `()`
/// integrates every state; a [`Path`] all but x_m and v_m, which it writes. The index lists
/// are constants, so that the loops over them unroll to the components they name: the
/// k = 1 floor job's stage sums run over four components, not six.
pub(super) trait Layout: Copy {
    /// The error-controlled states it integrates, ascending (the error norm's order).
    const CONTROLLED: &'static [usize];
    /// Those and the quadratures: the solution's components.
    const SOLVED: &'static [usize];
    /// Writes what a stage's argument at `t` [s] reads of the states not integrated.
    fn stage(&self, t: f64, y: &mut State);
    /// Writes the states not integrated at `t` [s] into a solution or a sample.
    fn state(&self, t: f64, y: &mut State);
}

impl Layout for () {
    const CONTROLLED: &'static [usize] = &[XM, VM, XI, VI, ZG, ZI];
    const SOLVED: &'static [usize] = &[XM, VM, XI, VI, ZG, ZI, WORK, AWORK];
    #[inline(always)]
    fn stage(&self, _t: f64, _y: &mut State) {}
    #[inline(always)]
    fn state(&self, _t: f64, _y: &mut State) {}
}

impl Layout for Path {
    const CONTROLLED: &'static [usize] = &[XM, VM, ZG, ZI];
    const SOLVED: &'static [usize] = &[XM, VM, ZG, ZI, WORK, AWORK];
    /// v_m only: the right-hand side reads no x_m (the `Ode` invariant).
    #[inline(always)]
    fn stage(&self, t: f64, y: &mut State) {
        y[VI] = self.v0 + (t - self.t0) * self.a;
    }
    #[inline(always)]
    fn state(&self, t: f64, y: &mut State) {
        let s = t - self.t0;
        y[XI] = self.x0 + s * self.v0 + s * (0.5 * self.a) * s;
        y[VI] = self.v0 + s * self.a;
    }
}

const _: () = assert!(<() as Layout>::CONTROLLED.len() == N_CONTROLLED);
const _: () = assert!(<() as Layout>::SOLVED.len() == N);

/// The stages k2..k6 of a Dormand-Prince step of length `h` from (t, y) whose first stage is
/// `k1`, written into `k` (k[0] = k1; k[6] is left alone), and the 5th-order solution with
/// the sixth stage's argument; x_m and v_m from `path` when it is given.
pub(super) fn dopri5_stages(
    ode: &impl Ode,
    t: f64,
    y: &State,
    k1: &State,
    h: f64,
    k: &mut [State; 7],
    path: Option<&Path>,
) -> (State, State) {
    match path {
        Some(p) => dopri5_stages_of(ode, t, y, k1, h, k, p),
        None => dopri5_stages_of(ode, t, y, k1, h, k, &()),
    }
}

/// [`dopri5_stages`] over a [`Layout`].
#[inline(always)]
pub(super) fn dopri5_stages_of<L: Layout>(
    ode: &impl Ode,
    t: f64,
    y: &State,
    k1: &State,
    h: f64,
    k: &mut [State; 7],
    layout: &L,
) -> (State, State) {
    k[0] = *k1;
    // Arguments over the controlled states only (the quadratures are read by nobody: see
    // `Ode`); `s` keeps y's quadratures.
    let mut s = *y;
    for &i in L::CONTROLLED {
        s[i] = y[i] + h * A21 * k[0][i];
    }
    layout.stage(t + C2 * h, &mut s);
    k[1] = ode.rhs(t + C2 * h, &s);
    for &i in L::CONTROLLED {
        s[i] = y[i] + h * (A31 * k[0][i] + A32 * k[1][i]);
    }
    layout.stage(t + C3 * h, &mut s);
    k[2] = ode.rhs(t + C3 * h, &s);
    for &i in L::CONTROLLED {
        s[i] = y[i] + h * (A41 * k[0][i] + A42 * k[1][i] + A43 * k[2][i]);
    }
    layout.stage(t + C4 * h, &mut s);
    k[3] = ode.rhs(t + C4 * h, &s);
    for &i in L::CONTROLLED {
        s[i] = y[i] + h * (A51 * k[0][i] + A52 * k[1][i] + A53 * k[2][i] + A54 * k[3][i]);
    }
    layout.stage(t + C5 * h, &mut s);
    k[4] = ode.rhs(t + C5 * h, &s);
    for &i in L::CONTROLLED {
        s[i] = y[i]
            + h * (A61 * k[0][i] + A62 * k[1][i] + A63 * k[2][i] + A64 * k[3][i] + A65 * k[4][i]);
    }
    layout.stage(t + h, &mut s);
    k[5] = ode.rhs(t + h, &s);
    let mut y1 = *y;
    for &i in L::SOLVED {
        y1[i] =
            y[i] + h * (B1 * k[0][i] + B3 * k[2][i] + B4 * k[3][i] + B5 * k[4][i] + B6 * k[5][i]);
    }
    layout.state(t + h, &mut y1);
    (y1, s)
}

/// Hairer's dense-output coefficients of Dormand-Prince 5(4) (dopri5.f, CONTD5).
pub(super) const D1: f64 = -12715105075.0 / 11282082432.0;
pub(super) const D3: f64 = 87487479700.0 / 32700410799.0;
pub(super) const D4: f64 = -10690763975.0 / 1880347072.0;
pub(super) const D5: f64 = 701980252875.0 / 199316789632.0;
pub(super) const D6: f64 = -1453857185.0 / 822651844.0;
pub(super) const D7: f64 = 69997945.0 / 29380423.0;

/// The state at `ts` [s] in the Dormand-Prince step (t, y) -> (t + h, y1) with stages `k`,
/// over the controlled states (x_m and v_m from `path` when it is given): an output sample's
/// reader (the plant's right-hand side and the series) never reads the quadratures (the `Ode`
/// invariant), which keep the step's starting values, as in the stages' arguments.
pub(super) fn dopri5_dense(
    t: f64,
    y: &State,
    h: f64,
    y1: &State,
    k: &[State; 7],
    ts: f64,
    path: Option<&Path>,
) -> State {
    let mut out = *y;
    match path {
        Some(p) => {
            p.state(ts, &mut out);
            dopri5_dense_of::<Path>(t, y, h, y1, k, ts, out)
        }
        None => dopri5_dense_of::<()>(t, y, h, y1, k, ts, out),
    }
}

/// [`dopri5_dense`] over a [`Layout`], into `out` (which holds the states `L` does not
/// integrate).
#[inline(always)]
pub(super) fn dopri5_dense_of<L: Layout>(
    t: f64,
    y: &State,
    h: f64,
    y1: &State,
    k: &[State; 7],
    ts: f64,
    mut out: State,
) -> State {
    debug_assert!(ts > t, "inside the step");
    let th = (ts - t) / h;
    let th1 = 1.0 - th;
    for &i in L::CONTROLLED {
        let r2 = y1[i] - y[i];
        let r3 = h * k[0][i] - r2;
        let r4 = r2 - h * k[6][i] - r3;
        let r5 = h * stage_sum(k, &[D1, D3, D4, D5, D6, D7], i);
        out[i] = y[i] + th * (r2 + th1 * (r3 + th * (r4 + th1 * r5)));
    }
    out
}
