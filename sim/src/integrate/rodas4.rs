//! RODAS4 (Hairer & Wanner, Solving ODEs II, VI.4): the L-stable, stiffly accurate
//! Rosenbrock 4(3) in six stages, its coefficients as published, its error estimate and its
//! dense output.

use crate::model::{N, N_CONTROLLED, State};

use super::jacobian::*;
use super::lu::*;
use super::ode::*;

/// RODAS4's dense-output coefficients (rodas.f, D21..D35): the two correction terms of its
/// 3rd-order continuous extension, as combinations of the stages K1..K5.
pub(super) const R_H: [[f64; 5]; 2] = [
    [
        10.126_235_083_445_86,
        -7.487_995_877_610_167,
        -34.800_918_615_557_47,
        -7.992_771_707_568_823,
        1.025_137_723_295_662,
    ],
    [
        -0.676_280_339_280_125_3,
        6.087_714_651_680_015,
        16.430_843_208_924_78,
        24.767_225_114_183_86,
        -6.594_389_125_716_872,
    ],
];

/// The state at `ts` [s] in the RODAS4 step (t, y) -> (t + h, y1) with stages `k`:
/// (1 - s) y + s (y1 + (1 - s) (c1 + s c2)), s = (ts - t) / h (rodas.f, CONTRO); over the
/// controlled states, as [`dopri5_dense`].
pub(super) fn rodas4_dense(
    t: f64,
    y: &State,
    h: f64,
    y1: &State,
    k: &[State; 6],
    ts: f64,
) -> State {
    debug_assert!(ts > t, "inside the step");
    let s = (ts - t) / h;
    let mut out = *y;
    for i in 0..N_CONTROLLED {
        let mut c1 = 0.0;
        let mut c2 = 0.0;
        for j in 0..5 {
            c1 += R_H[0][j] * k[j][i];
            c2 += R_H[1][j] * k[j][i];
        }
        out[i] = (1.0 - s) * y[i] + s * (y1[i] + (1.0 - s) * (c1 + s * c2));
    }
    out
}

/// err^(-1/4), RODAS4's step-size factor, from two square roots: operations that IEEE 754
/// rounds correctly on every platform, where a libm's `pow` need not (so RODAS4's steps do
/// not depend on the libm); `pow` took ~290 instructions (11 M of the unscaled LuGre
/// triangle's 656 M).
pub(super) fn inverse_fourth_root(err: f64) -> f64 {
    1.0 / err.sqrt().sqrt()
}

/// RODAS4's coefficients (Hairer & Wanner, Solving ODEs II, and rodas.f) in the transformed
/// form: stage s solves W K_s = f(t + alpha_s h, y + sum_j A[s][j] K_j)
/// + sum_j C[s][j] / h K_j + h d_s f_t, with W = I / (gamma h) - J.
pub(super) const R_GAMMA: f64 = 0.25;
pub(super) const R_ALPHA: [f64; 6] = [0.0, 0.386, 0.21, 0.63, 1.0, 1.0];
pub(super) const R_D: [f64; 6] = [0.25, -0.1043, 0.1035, -0.036_200_000_000_000_23, 0.0, 0.0];
pub(super) const R_A: [[f64; 5]; 6] = [
    [0.0; 5],
    [1.544, 0.0, 0.0, 0.0, 0.0],
    [
        0.946_678_528_081_582_6,
        0.255_701_169_898_328_4,
        0.0,
        0.0,
        0.0,
    ],
    [
        3.314_825_187_068_521,
        2.896_124_015_972_201,
        0.998_641_913_997_781_7,
        0.0,
        0.0,
    ],
    [
        1.221_224_509_226_641,
        6.019_134_481_288_629,
        12.537_083_329_320_87,
        -0.687_886_036_105_895,
        0.0,
    ],
    [
        1.221_224_509_226_641,
        6.019_134_481_288_629,
        12.537_083_329_320_87,
        -0.687_886_036_105_895,
        1.0,
    ],
];
pub(super) const R_C: [[f64; 5]; 6] = [
    [0.0; 5],
    [-5.6688, 0.0, 0.0, 0.0, 0.0],
    [
        -2.430_093_356_833_875,
        -0.206_359_915_709_191_5,
        0.0,
        0.0,
        0.0,
    ],
    [
        -0.107_352_905_815_137_5,
        -9.594_562_251_023_355,
        -20.470_286_148_096_16,
        0.0,
        0.0,
    ],
    [
        7.496_443_313_967_647,
        -10.246_804_314_643_52,
        -33.999_903_528_199_05,
        11.708_908_932_061_6,
        0.0,
    ],
    [
        8.083_246_795_921_522,
        -7.981_132_988_064_893,
        -31.521_594_328_743_71,
        16.319_305_431_231_36,
        -6.058_818_238_834_054,
    ],
];

/// One RODAS4 step of length `h` from (t, y) linearized by `lin`: the solution, with the
/// stages K1..K6 left in `k` (K6 is the embedded error estimate of a stiffly accurate
/// method); None when W is singular. Five evaluations (the first stage's is `lin.f0`).
pub(super) fn rodas4_step(
    ode: &impl Ode,
    t: f64,
    y: &State,
    lin: &Linearization,
    w: &mut Factored,
    h: f64,
    k: &mut [State; 6],
) -> Option<State> {
    if !w.refactor(lin, R_GAMMA * h) {
        return None;
    }
    let w = &*w;
    rodas4_stage::<0>(ode, t, y, lin, w, h, k);
    rodas4_stage::<1>(ode, t, y, lin, w, h, k);
    rodas4_stage::<2>(ode, t, y, lin, w, h, k);
    rodas4_stage::<3>(ode, t, y, lin, w, h, k);
    rodas4_stage::<4>(ode, t, y, lin, w, h, k);
    rodas4_stage::<5>(ode, t, y, lin, w, h, k);
    // Stiffly accurate: y1 is the last stage's argument plus K6.
    let mut y1 = stage_argument::<5, N>(y, k);
    for i in 0..N {
        y1[i] += k[5][i];
    }
    Some(y1)
}

/// Stage S of [`rodas4_step`]: K_S from the stages before it. S is a constant so that the
/// sums over the earlier stages unroll (they were a third of RODAS4's own instructions as
/// loops of run-time length).
#[inline(always)]
pub(super) fn rodas4_stage<const S: usize>(
    ode: &impl Ode,
    t: f64,
    y: &State,
    lin: &Linearization,
    w: &Factored,
    h: f64,
    k: &mut [State; 6],
) {
    let f = if S == 0 {
        lin.f0
    } else {
        ode.rhs(t + R_ALPHA[S] * h, &stage_argument::<S, N_CONTROLLED>(y, k))
    };
    let mut c = [0.0; 5];
    for j in 0..S {
        c[j] = R_C[S][j] / h;
    }
    let dh = h * R_D[S];
    let mut b = [0.0; N];
    for i in 0..N {
        let mut acc = f[i] + dh * lin.ft[i];
        for j in 0..S {
            acc += c[j] * k[j][i];
        }
        b[i] = acc;
    }
    k[S] = w.solve(lin, &b);
}

/// y + sum_{j < S} A[S][j] K_j in the first LEN components (N for the solution,
/// `N_CONTROLLED` for a stage's argument: see `Ode`), summed in the order of j.
#[inline(always)]
pub(super) fn stage_argument<const S: usize, const LEN: usize>(y: &State, k: &[State; 6]) -> State {
    let mut ys = *y;
    for j in 0..S {
        for i in 0..LEN {
            ys[i] += R_A[S][j] * k[j][i];
        }
    }
    ys
}

/// RODAS4's error norm of a step y -> y1 whose last stage is `k6` (the embedded estimate of
/// a stiffly accurate method): RMS over the controlled states.
pub(super) fn rodas4_error(y: &State, y1: &State, k6: &State, rtol: f64, atol: f64) -> f64 {
    let mut sum = 0.0;
    for i in 0..N_CONTROLLED {
        let sc = atol + rtol * y[i].abs().max(y1[i].abs());
        sum += (k6[i] / sc) * (k6[i] / sc);
    }
    (sum / N_CONTROLLED as f64).sqrt()
}
