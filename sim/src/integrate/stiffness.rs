//! The switch of `auto` between Dormand-Prince and RODAS4: step-size-based stiffness
//! detection (h |lambda| from Dormand-Prince's own stages; the spectral radius of the
//! Jacobian from a trace bound or a power iteration) and the thresholds it uses.

use crate::model::{N, State};

use super::dopri5::*;
use super::jacobian::*;

/// Hairer's stiffness test (dopri5.f): h |lambda| above this on a step means Dormand-Prince
/// is at its stability boundary there (the real stability interval ends near -3.3).
pub(super) const STIFF_H_LAMBDA: f64 = 3.25;
/// Stability-bound steps (without six calm ones in between) after which `Auto` switches to
/// RODAS4. dopri5.f uses 15; 30 keeps the short stiff stretches of a sticking LuGre contact
/// at the canonical stiffness explicit, where a RODAS4 step costs ~3.5 explicit ones and
/// would not pay for itself (measured in docs/integrator.md).
pub(super) const STIFF_STEPS: u32 = 30;
/// Accepted steps after which a stiffness count is forgotten (dopri5.f: 6).
pub(super) const NONSTIFF_RESET: u32 = 6;
/// `Auto` returns to Dormand-Prince when the step RODAS4 proposes, times the spectral radius,
/// stays below this: the implicit step is then less than ~2x the explicit stable step
/// (|h lambda| ~ 3.3) and no longer pays for its Jacobian and LU.
pub(super) const NONSTIFF_H_LAMBDA: f64 = 6.0;
/// Consecutive such RODAS4 steps.
pub(super) const NONSTIFF_STEPS: u32 = 5;
/// A RODAS4 step's cost in Dormand-Prince steps (wall time on the unscaled LuGre triangle:
/// 1.41 us against 0.52 us a step, 2.7x; docs/integrator.md).
pub(super) const IMPLICIT_COST: f64 = 3.0;
/// A Dormand-Prince step with h |lambda| above this is shaped by the stiff mode, not by
/// accuracy alone (the error estimate grows well before the boundary at 3.3): the cost test
/// counts it when RODAS4 took steps more than `IMPLICIT_COST` times longer.
pub(super) const NEAR_STIFF_H_LAMBDA: f64 = 2.0;

/// `Auto`'s choice and the counts it is decided from (a pure function of the steps taken).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Switch {
    pub(super) stiff: bool,
    /// Stability-bound steps counted towards switching to RODAS4.
    pub(super) stiff_steps: u32,
    /// Steps since the last stability-bound one (Dormand-Prince) or consecutive steps well
    /// inside the explicit stability region (RODAS4).
    pub(super) calm_steps: u32,
    /// The step RODAS4 proposed when `Auto` last switched back to Dormand-Prince [s]: what the
    /// implicit method achieved in the last stiff stretch, the yardstick of the cost test.
    /// Renewed at every switch back, so a stretch where RODAS4 too took short steps lowers
    /// it, and the test stops handing such stretches over.
    pub(super) implicit_h: Option<f64>,
}

/// Hairer's estimate of h |lambda| for a Dormand-Prince step of length h ending at `y1`,
/// with stages `k` and sixth-stage argument `y6` (dopri5.f): the last two stages are the
/// derivative at one time at two nearby points, y1 and y6, so their difference quotient
/// estimates the dominant eigenvalue's magnitude. x_m, v_m along a `path` are equal at the
/// two points and left out.
pub(super) fn dopri5_h_lambda(
    h: f64,
    y1: &State,
    y6: &State,
    k: &[State; 7],
    path: Option<&Path>,
) -> f64 {
    match path {
        Some(_) => dopri5_h_lambda_of::<Path>(h, y1, y6, k),
        None => dopri5_h_lambda_of::<()>(h, y1, y6, k),
    }
}

/// [`dopri5_h_lambda`] over a [`Layout`].
#[inline(always)]
pub(super) fn dopri5_h_lambda_of<L: Layout>(h: f64, y1: &State, y6: &State, k: &[State; 7]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for &i in L::CONTROLLED {
        num += (k[6][i] - k[5][i]) * (k[6][i] - k[5][i]);
        den += (y1[i] - y6[i]) * (y1[i] - y6[i]);
    }
    if den > 0.0 {
        h * (num / den).sqrt()
    } else {
        0.0
    }
}

/// An estimate of the spectral radius [1/s] of the Jacobian: the geometric mean growth of
/// eight power iterations from the all-ones vector (deterministic; a dominant complex pair
/// makes single ratios oscillate, their mean does not). Over the read states only: with the
/// unread columns zero, J is block-triangular and its other eigenvalues are 0.
pub(super) fn spectral_radius(lin: &Linearization) -> f64 {
    match lin.n_read {
        0 => 0.0,
        1 => spectral_radius_of::<1>(&lin.jrr),
        2 => spectral_radius_of::<2>(&lin.jrr),
        3 => spectral_radius_of::<3>(&lin.jrr),
        4 => spectral_radius_of::<4>(&lin.jrr),
        5 => spectral_radius_of::<5>(&lin.jrr),
        6 => spectral_radius_of::<6>(&lin.jrr),
        7 => spectral_radius_of::<7>(&lin.jrr),
        _ => spectral_radius_of::<N>(&lin.jrr),
    }
}

/// |tr J| / M [1/s] over the M read states, a lower bound of J's spectral radius (the
/// trace is the sum of the eigenvalues).
pub(super) fn trace_bound(lin: &Linearization) -> f64 {
    if lin.n_read == 0 {
        return 0.0;
    }
    let trace: f64 = (0..lin.n_read).map(|a| lin.jrr[a][a]).sum();
    trace.abs() / lin.n_read as f64
}

/// sqrt(|tr J^2| / M) [1/s] over the M read states, a second lower bound of J's spectral
/// radius: tr J^2 is the sum of the squared eigenvalues, |sum lambda^2| <= M rho^2. Unlike
/// |tr J| / M it is not cancelled by eigenvalues of both signs' real parts, nor diluted by
/// the small ones when one is large: a stiff bristle (lambda ~ -2e5 1/s beside four of
/// ~1e3) gives 9e4 1/s, where |tr J| / M gives 4e4.
pub(super) fn trace2_bound(lin: &Linearization) -> f64 {
    let m = lin.n_read;
    if m == 0 {
        return 0.0;
    }
    // The diagonal's squares plus each off-diagonal pair once, doubled: 15 products instead
    // of 25 for the 5 states of a force drive on two LuGre contacts.
    let (mut diag, mut pairs) = (0.0, 0.0);
    for a in 0..m {
        diag += lin.jrr[a][a] * lin.jrr[a][a];
        for b in a + 1..m {
            pairs += lin.jrr[a][b] * lin.jrr[b][a];
        }
    }
    ((diag + 2.0 * pairs).abs() / m as f64).sqrt()
}

/// [`spectral_radius`] of the leading M x M block (M known at compile time: the loops
/// unroll): ||J^8 x|| ^ (1/8) for the unit vector x, which is the geometric mean of the
/// eight iterations' growths. The iterates are not normalized on the way: a normalization
/// (a norm, a square root and M divisions an iteration) put ~70 cycles of latency into each
/// of the eight, for no information. ||J^8 x||^2 stays finite for growths of up to ~1e19
/// an iteration; beyond, the block reads as infinitely stiff, as any step then finds it.
pub(super) fn spectral_radius_of<const M: usize>(j: &[State; N]) -> f64 {
    const ITERATIONS: usize = 8;
    let mut x = [1.0 / (M as f64).sqrt(); M];
    for _ in 0..ITERATIONS {
        let mut next = [0.0; M];
        for a in 0..M {
            let mut acc = 0.0;
            for b in 0..M {
                acc += j[a][b] * x[b];
            }
            next[a] = acc;
        }
        x = next;
    }
    let norm2: f64 = x.iter().map(|v| v * v).sum();
    if !norm2.is_finite() {
        return f64::INFINITY;
    }
    // The 8th root of ||x|| as four square roots of ||x||^2 (see `inverse_fourth_root`).
    const _: () = assert!(ITERATIONS == 8);
    norm2.sqrt().sqrt().sqrt().sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::integrate::ode::uniform;

    /// The spectral radius of the read block from nalgebra's eigenvalues.
    fn eigen_radius(lin: &Linearization) -> f64 {
        let n = lin.n_read;
        nalgebra::DMatrix::<f64>::from_fn(n, n, |a, b| lin.jrr[a][b])
            .complex_eigenvalues()
            .iter()
            .map(|l| l.norm())
            .fold(0.0, f64::max)
    }

    /// The trace bound that lets `auto` skip the power iteration never exceeds the spectral
    /// radius (nalgebra's eigenvalues, an independent computation), for random stiff
    /// non-symmetric blocks of every size, so a step it calls stiff is stiff.
    #[test]
    fn the_trace_bounds_are_below_the_spectral_radius() {
        let mut next = uniform(0x9e37_79b9_7f4a_7c15);
        let (mut tight, mut tight2) = (0, 0);
        for trial in 0..400 {
            let n_read = 1 + trial % N;
            let mut lin = Linearization::zero();
            lin.n_read = n_read;
            for a in 0..n_read {
                lin.read[a] = a;
                for b in 0..n_read {
                    lin.jrr[a][b] = 1e3 * next();
                }
                // A dominant decaying diagonal in half the trials, as a sliding bristle's.
                if trial % 2 == 0 {
                    lin.jrr[a][a] -= 1e5 * next().abs();
                }
            }
            let rho = eigen_radius(&lin);
            let bound = trace_bound(&lin);
            assert!(bound <= rho * (1.0 + 1e-9), "{n_read}: {bound} > {rho}");
            if bound > 0.5 * rho {
                tight += 1;
            }
            let bound2 = trace2_bound(&lin);
            assert!(bound2 <= rho * (1.0 + 1e-9), "{n_read}: {bound2} > {rho}");
            if bound2 > 0.5 * rho {
                tight2 += 1;
            }
        }
        // Not vacuous: on the stiff half the bounds are within a factor 2 of rho most times
        // (the squared trace's more often: it is not diluted by M).
        assert!(tight > 100, "{tight}");
        assert!(tight2 > tight, "{tight2} vs {tight}");
    }

    /// The power iteration's estimate of the spectral radius against nalgebra's eigenvalues
    /// (an independent computation): where one eigenvalue dominates (a sliding bristle's)
    /// within the iteration's own bias, rho |c|^(1/8) for the start vector's component c ~
    /// 1 / sqrt(M) along it (~0.88 rho at M = 8), and never far beyond rho otherwise; 0 for
    /// a zero block, infinite past f64.
    #[test]
    fn the_power_iteration_estimates_the_spectral_radius() {
        let mut next = uniform(0x5851_f42d_4c95_7f2d);
        for trial in 0..400 {
            let n_read = 1 + trial % N;
            let mut lin = Linearization::zero();
            lin.n_read = n_read;
            let dominant = trial % 2 == 0;
            for a in 0..n_read {
                for b in 0..n_read {
                    lin.jrr[a][b] = 1e3 * next();
                }
            }
            if dominant {
                lin.jrr[0][0] -= 1e5 * (1.0 + next().abs());
            }
            let rho = eigen_radius(&lin);
            let estimate = spectral_radius(&lin);
            if dominant {
                let ratio = estimate / rho;
                assert!(
                    (0.85..1.05).contains(&ratio),
                    "{n_read}: {estimate} vs {rho}"
                );
            } else {
                // ||J^8 x||^(1/8) <= ||J||_2 <= sqrt(M) ||J||_max-ish: a loose upper bound.
                assert!(
                    estimate < 3.0 * rho.max(1e3),
                    "{n_read}: {estimate} vs {rho}"
                );
            }
        }
        let mut lin = Linearization::zero();
        lin.n_read = 5;
        assert_eq!(spectral_radius(&lin), 0.0);
        lin.jrr[2][2] = -1e60;
        assert_eq!(spectral_radius(&lin), f64::INFINITY);
    }
}
