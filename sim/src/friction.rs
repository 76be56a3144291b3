//! Friction laws of one contact, with forces resolved from the contact's normal load.
//!
//! Coulomb and Stribeck are used as hybrid laws: the force below is the *sliding* force,
//! and the integrator keeps a separate stick mode in which the force is whatever keeps the
//! sliding velocity exactly zero (up to the break-away level F_s). That is why no sgn
//! function appears here: the sliding direction comes from the mode, not from the sign of a
//! velocity that is zero up to rounding. LuGre is smooth and carries a bristle state z.
//!
//! Each law is written once, generic over [`Scalar`]: the hybrid model evaluates it in `f64`
//! with the exact |v| and the mode's direction, the linearization in dual numbers with the
//! smooth sign of (3.35) in their place.

use crate::scalar::Scalar;
use crate::spec::FrictionSpec;

/// A contact's friction law in forces [N] (levels already multiplied by the normal load).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Law {
    None,
    /// Kinetic level F_c [N], break-away level F_s [N].
    Coulomb {
        fc: f64,
        fs: f64,
    },
    /// F_c, F_s [N]; Stribeck velocity v_s [m/s]; exponent delta; viscous [N s/m].
    Stribeck {
        fc: f64,
        fs: f64,
        vs: f64,
        delta: f64,
        viscous: f64,
    },
    /// F_c, F_s [N]; v_s [m/s]; sigma0 [N/m], sigma1 [N s/m], sigma2 [N s/m]. Made by
    /// [`Law::new_lugre`], which derives `flat` and `inv_vs`.
    Lugre {
        fc: f64,
        fs: f64,
        vs: f64,
        s0: f64,
        s1: f64,
        s2: f64,
        /// 38.5 F_c + |F_s - F_c| [N]: where (v / v_s)^2 F_c exceeds it, g(v) is F_c exactly
        /// (`lugre_g`). Kept with the law: computed at every evaluation it was a tenth of the
        /// unscaled LuGre triangle's friction instructions.
        flat: f64,
        /// 1 / v_s [s/m]: `lugre_g` multiplies, a division being the longest operation in the
        /// latency chain of a plant evaluation.
        inv_vs: f64,
    },
}

/// Below it, e^-x comes from its Taylor series ([`exp_neg`]).
const SERIES_BOUND: f64 = 1e-2;

/// e^-x for x >= 0. Under [`SERIES_BOUND`] from the Taylor polynomial of degree 6, whose
/// remainder x^7 / 7! is below 2e-18 (under a fiftieth of an ulp of the result, so the value
/// is as close to e^-x as the libm's); elsewhere from the libm. A contact sticking on its
/// bristles slides at |v| << v_s, and there the library's exp was the largest part of a plant
/// evaluation (the unscaled LuGre triangle: 60 % of its levels fall under the bound).
///
/// The small part q = e^-x - 1 is summed first, in Estrin's order (x^2 and x^4 times short
/// polynomials, so that the products run side by side: ~6 operations deep instead of Horner's
/// 12, in the latency chain of every plant evaluation), and 1 + q rounded once.
fn exp_neg<T: Scalar>(x: T) -> T {
    if x.value() < SERIES_BOUND {
        let x2 = x * x;
        let u = T::c(0.5) - x * (1.0 / 6.0);
        let w = T::c(1.0 / 24.0) - x * (1.0 / 120.0) + x2 * (1.0 / 720.0);
        let q = x2 * u - x + x2 * x2 * w;
        return T::c(1.0) + q;
    }
    (-x).exp()
}

impl Law {
    /// Resolves a (normalized) spec with the contact's normal load [N].
    pub fn new(spec: &FrictionSpec, normal_load: f64) -> Law {
        let (mu, mus) = spec.coefficients();
        let (fc, fs) = (mu * normal_load, mus * normal_load);
        match *spec {
            FrictionSpec::None {} => Law::None,
            FrictionSpec::Coulomb { .. } => Law::Coulomb { fc, fs },
            FrictionSpec::Stribeck {
                stribeck_velocity,
                delta,
                viscous,
                ..
            } => Law::Stribeck {
                fc,
                fs,
                vs: stribeck_velocity,
                delta,
                viscous,
            },
            FrictionSpec::Lugre {
                stribeck_velocity,
                sigma0,
                sigma1,
                sigma2,
                ..
            } => Law::new_lugre(fc, fs, stribeck_velocity, sigma0, sigma1, sigma2),
        }
    }

    /// A LuGre law: levels F_c, F_s [N], Stribeck velocity v_s [m/s], sigma0 [N/m], sigma1
    /// [N s/m], sigma2 [N s/m].
    pub const fn new_lugre(fc: f64, fs: f64, vs: f64, s0: f64, s1: f64, s2: f64) -> Law {
        Law::Lugre {
            fc,
            fs,
            vs,
            s0,
            s1,
            s2,
            flat: 38.5 * fc + (fs - fc).abs(),
            inv_vs: 1.0 / vs,
        }
    }

    /// True for the laws with a stick mode (Coulomb, Stribeck).
    pub fn has_stick(&self) -> bool {
        matches!(self, Law::Coulomb { .. } | Law::Stribeck { .. })
    }

    pub fn is_lugre(&self) -> bool {
        matches!(self, Law::Lugre { .. })
    }

    /// Break-away level F_s [N] (0 for `none`).
    pub fn static_level(&self) -> f64 {
        match *self {
            Law::None => 0.0,
            Law::Coulomb { fs, .. } | Law::Stribeck { fs, .. } | Law::Lugre { fs, .. } => fs,
        }
    }

    /// Kinetic level F_c [N] (0 for `none`).
    pub fn kinetic_level(&self) -> f64 {
        match *self {
            Law::None => 0.0,
            Law::Coulomb { fc, .. } | Law::Stribeck { fc, .. } | Law::Lugre { fc, .. } => fc,
        }
    }

    /// Sliding force [N] of a Coulomb/Stribeck contact sliding in direction `dir` (+1/-1)
    /// at velocity v [m/s]. The magnitude uses |v|, the sign comes from the mode.
    pub fn sliding_force(&self, v: f64, dir: f64) -> f64 {
        self.sliding(v, v.abs(), dir)
    }

    /// The Coulomb/Stribeck sliding force [N], `dir` F(speed) + viscous v, at velocity v
    /// [m/s] with `speed` = |v| [m/s] and `dir` = sgn(v) as the caller defines them (exact in
    /// the hybrid model, smooth in the linearization). 0 for the other laws.
    pub fn sliding<T: Scalar>(&self, v: T, speed: T, dir: T) -> T {
        match *self {
            Law::Coulomb { fc, .. } => dir * fc,
            Law::Stribeck {
                fc,
                fs,
                vs,
                delta,
                viscous,
            } => dir * (T::c(fc) + (-(speed / vs).powf(delta)).exp() * (fs - fc)) + v * viscous,
            Law::None | Law::Lugre { .. } => T::c(0.0),
        }
    }

    /// LuGre Stribeck level g(v) [N] = F_c + (F_s - F_c) exp(-(v/v_s)^2), always > 0.
    ///
    /// The thesis multiplies F_c by sgn(v) here ((3.13), (3.16), (3.21), (3.26)); that makes
    /// g negative for v < 0 and the bristle state diverge. g is a level, not a signed force.
    pub fn lugre_g<T: Scalar>(&self, v: T) -> T {
        match *self {
            Law::Lugre {
                fc,
                fs,
                flat,
                inv_vs,
                ..
            } => {
                let r = v * inv_vs;
                let r2 = r * r;
                // Beyond r^2 = 38.5 + |F_s - F_c| / F_c (> 37.4 + ln(|F_s - F_c| / F_c) + 1)
                // the decaying term is below e^-39.5 F_c, far under half an ulp of F_c: the
                // sum is F_c exactly, so the exp (a third of a plant evaluation) is skipped
                // without changing a bit of the value. (In dual numbers the derivative it
                // drops is below e^-39 |F_s - F_c| 2 |r| / v_s: nothing at these speeds.)
                if r2.value() * fc > flat {
                    return T::c(fc);
                }
                T::c(fc) + exp_neg(r2) * (fs - fc)
            }
            _ => T::c(0.0),
        }
    }

    /// LuGre (force [N], dz/dt [m/s]) at sliding velocity v [m/s] and bristle deflection z [m]:
    /// z' = v - sigma0 |v| z / g(v), f = sigma0 z + sigma1 z' + sigma2 v.
    pub fn lugre(&self, v: f64, z: f64) -> (f64, f64) {
        self.lugre_with(v, v.abs(), z)
    }

    /// [`Law::lugre`] with `speed` = |v| [m/s] as the caller defines it. (0, 0) for the other
    /// laws.
    pub fn lugre_with<T: Scalar>(&self, v: T, speed: T, z: T) -> (T, T) {
        match *self {
            Law::Lugre { s0, s1, s2, .. } => {
                let zdot = v - speed * s0 * z / self.lugre_g(v);
                (z * s0 + zdot * s1 + v * s2, zdot)
            }
            _ => (T::c(0.0), T::c(0.0)),
        }
    }

    /// Steady-state (constant velocity) friction force [N] at velocity v [m/s]:
    /// sgn(v) F(|v|) + viscous v; 0 at v = 0. For LuGre, z_ss = sgn(v) g(v) / sigma0 gives
    /// f_ss = sgn(v) g(v) + sigma2 v.
    pub fn steady_state(&self, v: f64) -> f64 {
        if v == 0.0 {
            return 0.0;
        }
        let s = v.signum();
        match *self {
            Law::None => 0.0,
            Law::Coulomb { .. } | Law::Stribeck { .. } => self.sliding_force(v, s),
            Law::Lugre { s2, .. } => s * self.lugre_g(v) + s2 * v,
        }
    }

    /// Bristle deflection [m] at which a resting LuGre contact breaks away: F_s / sigma0.
    pub fn lugre_breakaway_deflection(&self) -> Option<f64> {
        match *self {
            Law::Lugre { fs, s0, .. } => Some(fs / s0),
            _ => None,
        }
    }

    /// The fast eigenvalue magnitude [1/s] of a sliding LuGre contact, sigma0 |v| / F_c.
    pub fn lugre_stiffness(&self, v: f64) -> f64 {
        match *self {
            Law::Lugre { fc, s0, .. } if fc > 0.0 => s0 * v.abs() / fc,
            _ => 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The series agrees with the libm's exp (another algorithm: a table and a polynomial
    /// after range reduction) to one ulp over its whole range, and equals it in almost every
    /// case (both are within half an ulp and a hair of e^-x); at the bound the two branches
    /// meet within one ulp, so g(v) has no step where it changes branch.
    #[test]
    fn the_series_is_the_exponential_to_an_ulp() {
        let ulp = |v: f64| f64::from_bits(v.to_bits() + 1) - v;
        let (mut equal, n) = (0, 100_000);
        for i in 0..n {
            // Uniform in [0, bound) and, for the tiny arguments of a sticking contact,
            // logarithmic down to 1e-30.
            for x in [
                SERIES_BOUND * (i as f64 / n as f64),
                SERIES_BOUND * crate::math::powf(10.0, -28.0 * i as f64 / n as f64),
            ] {
                let (series, libm) = (exp_neg(x), crate::math::exp(-x));
                assert!(
                    x >= SERIES_BOUND || (series - libm).abs() <= ulp(libm),
                    "{x}"
                );
                equal += usize::from(series == libm);
            }
        }
        assert!(equal > 2 * n * 99 / 100, "{equal} of {}", 2 * n);
        let below = exp_neg(SERIES_BOUND * (1.0 - f64::EPSILON));
        assert!((below - exp_neg(SERIES_BOUND)).abs() <= 2.0 * ulp(below));
    }
}
