//! What every method integrates and checks: the right-hand side ([`Ode`]), the unit
//! roundoff, and the step helpers all of them share.

use crate::error::{Result, SimError};
use crate::model::{Guards, N, Reads, State};
use crate::scalar::Jet;

/// A smooth right-hand side with guards, valid between two events.
///
/// Invariant: `rhs` does not read the quadratures, the states from `N_CONTROLLED` on (the
/// actuator's work): the stages leave them out of their arguments, which then hold the
/// step's starting values there.
pub trait Ode {
    fn rhs(&self, t: f64, y: &State) -> State;
    fn guards(&self, t: f64, y: &State) -> Guards;
    /// Both at one point; implementations evaluate the plant once for the two.
    fn rhs_guards(&self, t: f64, y: &State) -> (State, Guards) {
        (self.rhs(t, y), self.guards(t, y))
    }
    /// A quantity whose zero crossings are recorded (not events).
    fn watch(&self, y: &State) -> f64;
    /// The IM's acceleration [m/s^2] when it is prescribed over the piece (an ideal drive
    /// free of the end stops): x_m and v_m then follow in closed form from their values at
    /// the piece's start, and Dormand-Prince takes them from there instead of integrating
    /// them (the C floor integrates three states where the plant has eight). `None`, the
    /// default: every state is integrated.
    ///
    /// Invariant: while it is `Some(a)`, `rhs` gives x_m' = v_m and v_m' = a, and reads no
    /// x_m (a stage's argument holds the step's starting x_m, as it holds the quadratures).
    fn prescribed_acceleration(&self) -> Option<f64> {
        None
    }
    /// The arguments `rhs` reads: the Jacobian of RODAS4 differences only those.
    fn reads(&self) -> Reads {
        Reads::ALL
    }
    /// `rhs` in jets whose K directions the caller seeds (the read states, then the time),
    /// into `dy`: the exact columns of df/dy and df/dt in one evaluation; returns the guards
    /// at the point (from its value parts, which are the plain evaluation). `None`, the
    /// default: RODAS4 takes forward differences instead.
    fn rhs_jet<const K: usize>(
        &self,
        _t: Jet<K>,
        _y: &[Jet<K>; N],
        _dy: &mut [Jet<K>; N],
    ) -> Option<Guards> {
        None
    }
}

pub(super) const EPS: f64 = f64::EPSILON;

pub(super) fn axpy(y: &State, h: f64, k: &State) -> State {
    let mut out = *y;
    for i in 0..N {
        out[i] = y[i] + h * k[i];
    }
    out
}

pub(super) fn check_finite(t: f64, y: &State, y1: &State) -> Result<()> {
    // A NaN or infinity anywhere makes the sum non-finite: one test per step.
    if y1.iter().sum::<f64>().is_finite() {
        return Ok(());
    }
    if let Some(i) = y1.iter().position(|v| !v.is_finite()) {
        return Err(SimError::NonFinite {
            t,
            state: y.to_vec(),
            what: format!("state component {i} became {}", y1[i]),
        });
    }
    Ok(())
}

#[cfg(test)]
/// Test data: uniform numbers in [-1, 1) from an xorshift generator: fixed test data, no dependency.
pub(super) fn uniform(mut seed: u64) -> impl FnMut() -> f64 {
    move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}
