//! Deterministic one-step integrators with exact stops and event location.
//!
//! The caller drives: [`Integrator::advance`] integrates one smooth piece of the hybrid
//! system up to `t_end` (an input breakpoint or an output time, hit exactly) and returns
//! early at the first guard crossing, located by root finding on the step map itself (a
//! shortened step from the step's start), so the state at an event has the method's full
//! order, not that of an interpolant. Sign changes of a watched quantity (the relative
//! velocity) are located the same way and recorded as extrema without stopping.
//!
//! Dormand-Prince is first-same-as-last (the last stage of an accepted step is the first of
//! the next, and its plant evaluation also gives the guards at the step's end) and fills an
//! output grid from its continuous extension (Hairer's 4th-order dense output), so it does not
//! stop at output times. RK4 stops at them (the runner asks it to).

use crate::error::{Result, SimError};
use crate::model::{Guards, N, N_CONTROLLED, NG, Reads, State};

/// A smooth right-hand side with guards, valid between two events.
pub trait Ode {
    fn rhs(&self, t: f64, y: &State) -> State;
    fn guards(&self, t: f64, y: &State) -> Guards;
    /// Both at one point; implementations evaluate the plant once for the two.
    fn rhs_guards(&self, t: f64, y: &State) -> (State, Guards) {
        (self.rhs(t, y), self.guards(t, y))
    }
    /// A quantity whose zero crossings are recorded (not events).
    fn watch(&self, y: &State) -> f64;
    /// The arguments `rhs` reads: the Jacobian of RODAS4 differences only those.
    fn reads(&self) -> Reads {
        Reads::ALL
    }
}

/// Integration method and its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// Classical RK4 with step `dt` [s] (shortened only to land on a stop).
    Rk4 { dt: f64 },
    /// Dormand-Prince 5(4), local extrapolation, elementary step-size controller.
    Dopri5 { rtol: f64, atol: f64, max_step: f64 },
    /// RODAS4 (Hairer & Wanner): L-stable, stiffly accurate Rosenbrock 4(3), six stages, one
    /// LU of W = I / (gamma h) - J a step, no Newton iteration. For stiff contacts.
    Rodas4 { rtol: f64, atol: f64, max_step: f64 },
    /// Dormand-Prince while the problem is not stiff, RODAS4 while it is, switched by
    /// step-size-based stiffness detection (see `Switch`); both with these tolerances.
    Auto { rtol: f64, atol: f64, max_step: f64 },
}

/// The method that takes the steps, `Auto` resolved.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Active {
    Rk4 { dt: f64 },
    Dopri5(Control),
    Rodas4(Control),
}

/// The error control of an adaptive method: tolerances [-] and [state units], largest step
/// [s].
#[derive(Debug, Clone, Copy, PartialEq)]
struct Control {
    rtol: f64,
    atol: f64,
    max_step: f64,
}

/// Hairer's stiffness test (dopri5.f): h |lambda| above this on a step means Dormand-Prince
/// is at its stability boundary there (the real stability interval ends near -3.3).
const STIFF_H_LAMBDA: f64 = 3.25;
/// Stability-bound steps (without six calm ones in between) after which `Auto` switches to
/// RODAS4. dopri5.f uses 15; 30 keeps the short stiff stretches of a sticking LuGre contact
/// at the canonical stiffness explicit, where a RODAS4 step costs ~3.5 explicit ones and
/// would not pay for itself (measured in docs/integrator.md).
const STIFF_STEPS: u32 = 30;
/// Accepted steps after which a stiffness count is forgotten (dopri5.f: 6).
const NONSTIFF_RESET: u32 = 6;
/// `Auto` returns to Dormand-Prince when the step RODAS4 proposes, times the spectral radius,
/// stays below this: the implicit step is then less than ~2x the explicit stable step
/// (|h lambda| ~ 3.3) and no longer pays for its Jacobian and LU.
const NONSTIFF_H_LAMBDA: f64 = 6.0;
/// Consecutive such RODAS4 steps.
const NONSTIFF_STEPS: u32 = 5;

/// `Auto`'s choice and the counts it is decided from (a pure function of the steps taken).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Switch {
    stiff: bool,
    /// Stability-bound steps counted towards switching to RODAS4.
    stiff_steps: u32,
    /// Steps since the last stability-bound one (Dormand-Prince) or consecutive steps well
    /// inside the explicit stability region (RODAS4).
    calm_steps: u32,
}

/// Work counters of one run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stats {
    pub steps: u64,
    pub rejected: u64,
    pub evaluations: u64,
    pub events: u64,
    /// Accepted steps taken by RODAS4 (all of them for `rodas4`, the stiff part for `auto`).
    pub implicit_steps: u64,
    /// Method switches of `auto`.
    pub switches: u64,
}

/// Why `advance` returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Advance {
    /// `t_end` reached exactly.
    Reached,
    /// Guard `j` crossed; the state is just past the crossing.
    Guard(usize),
    /// The output grid's buffer is full (at an accepted point before `t_end`): drain it and
    /// call again.
    Samples,
}

/// An output grid filled from the continuous extension: the times `k * dt` [s] for
/// k = `next`, `next + 1`, ... that lie strictly inside an accepted step and not after
/// `until` [s]. A time that is a step's end is left to the caller (who samples the full-order
/// state there).
#[derive(Debug, Clone, Default)]
pub struct Grid {
    /// Output interval [s].
    pub dt: f64,
    /// Index of the next output time.
    pub next: u64,
    /// Last time to fill [s].
    pub until: f64,
    /// (t [s], state) of each filled time, in order.
    pub taken: Vec<(f64, State)>,
}

/// Filled times after which `advance` returns `Advance::Samples`.
const GRID_CAP: usize = 64;

/// An accepted step from (t, y): its length [s], end time [s] and state, the guards there,
/// and which continuous extension its stages (in `Integrator`) give.
struct Accepted {
    h: f64,
    t1: f64,
    y1: State,
    g1: Guards,
    dense: Dense,
}

/// The continuous extension of an accepted step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Dense {
    /// None (RK4): the caller stops on the output grid.
    None,
    /// Dormand-Prince's 4th-order one from `Integrator::stages` (whose last stage is also the
    /// derivative at the step's end: FSAL).
    Dopri5,
    /// RODAS4's 3rd-order one from `Integrator::rodas`.
    Rodas4,
}

/// An integrator owns its step-size state, statistics and the extrema it located.
#[derive(Debug, Clone)]
pub struct Integrator {
    method: Method,
    /// Proposed next step of the adaptive method [s].
    h: f64,
    max_steps: u64,
    pub stats: Stats,
    /// (t, y) at each located zero of the watched quantity, in time order.
    pub extrema: Vec<(f64, State)>,
    /// The derivative at the current point of this `advance` call (FSAL): reset by every
    /// call, since the right-hand side may differ between calls.
    k1: Option<State>,
    /// The seven stages of the last Dormand-Prince step tried (in place: no copies per step).
    stages: [State; 7],
    /// The six stages K of the last RODAS4 step tried.
    rodas: [State; 6],
    /// RODAS4: the Jacobian and time derivative of the right-hand side at the current step's
    /// start, reused by every trial and root-finding step from that point.
    jacobian: Option<Box<Linearization>>,
    switch: Switch,
}

/// df/dy and df/dt at one point, by forward differences.
#[derive(Debug, Clone)]
struct Linearization {
    /// The derivative f(t, y) there.
    f0: State,
    /// df/dy [1/s per unit], row-major.
    jy: nalgebra::SMatrix<f64, N, N>,
    /// df/dt.
    ft: State,
}

const EPS: f64 = f64::EPSILON;

impl Integrator {
    pub fn new(method: Method, max_steps: u64) -> Integrator {
        let h = match method {
            Method::Rk4 { dt } => dt,
            Method::Dopri5 { max_step, .. } | Method::Auto { max_step, .. } => max_step.min(1e-4),
            Method::Rodas4 { max_step, .. } => max_step.min(1e-5),
        };
        Integrator {
            method,
            h,
            max_steps,
            stats: Stats::default(),
            extrema: Vec::new(),
            k1: None,
            stages: [[0.0; N]; 7],
            rodas: [[0.0; N]; 6],
            jacobian: None,
            switch: Switch::default(),
        }
    }

    /// Whether `advance` fills an output grid (the adaptive methods, from their continuous
    /// extensions) rather than stopping on it (RK4).
    pub fn dense(&self) -> bool {
        !matches!(self.method, Method::Rk4 { .. })
    }

    fn active(&self) -> Active {
        let control = |rtol, atol, max_step| Control {
            rtol,
            atol,
            max_step,
        };
        match self.method {
            Method::Rk4 { dt } => Active::Rk4 { dt },
            Method::Dopri5 {
                rtol,
                atol,
                max_step,
            } => Active::Dopri5(control(rtol, atol, max_step)),
            Method::Rodas4 {
                rtol,
                atol,
                max_step,
            } => Active::Rodas4(control(rtol, atol, max_step)),
            Method::Auto {
                rtol,
                atol,
                max_step,
            } => {
                let c = control(rtol, atol, max_step);
                if self.switch.stiff {
                    Active::Rodas4(c)
                } else {
                    Active::Dopri5(c)
                }
            }
        }
    }

    /// `Auto`: counts an accepted step from `y` towards a switch of method, and makes the
    /// switch when the count is reached; true when it did. Depends only on the steps taken,
    /// so the choice is as deterministic as they are.
    fn observe(&mut self, y: &State, step: &Accepted) -> bool {
        if !matches!(self.method, Method::Auto { .. }) {
            return false;
        }
        let sw = &mut self.switch;
        match step.dense {
            Dense::Dopri5 => {
                if dopri5_h_lambda(y, step.h, &step.y1, &self.stages) > STIFF_H_LAMBDA {
                    sw.calm_steps = 0;
                    sw.stiff_steps += 1;
                    if sw.stiff_steps < STIFF_STEPS {
                        return false;
                    }
                } else {
                    sw.calm_steps += 1;
                    if sw.calm_steps >= NONSTIFF_RESET {
                        sw.stiff_steps = 0;
                    }
                    return false;
                }
            }
            Dense::Rodas4 => {
                let rho = self
                    .jacobian
                    .as_deref()
                    .map_or(f64::INFINITY, |lin| spectral_radius(&lin.jy));
                // The step RODAS4 proposes next, against the explicit stability bound.
                if self.h * rho < NONSTIFF_H_LAMBDA {
                    sw.calm_steps += 1;
                    if sw.calm_steps < NONSTIFF_STEPS {
                        return false;
                    }
                } else {
                    sw.calm_steps = 0;
                    return false;
                }
            }
            Dense::None => return false,
        }
        sw.stiff = !sw.stiff;
        sw.stiff_steps = 0;
        sw.calm_steps = 0;
        self.stats.switches += 1;
        true
    }

    /// Integrates from (t, y) to `t_end`, or to the first armed guard crossing, filling
    /// `grid` (when given, Dormand-Prince only) on the way.
    ///
    /// A guard is armed once it has been > 0 at an accepted point of this call: a mode that
    /// starts on its own boundary (sliding from zero velocity) cannot fire at once, which
    /// keeps a freshly decided mode from chattering on rounding errors.
    pub fn advance(
        &mut self,
        ode: &impl Ode,
        t: &mut f64,
        y: &mut State,
        t_end: f64,
        mut grid: Option<&mut Grid>,
    ) -> Result<Advance> {
        let g0 = match self.active() {
            Active::Dopri5(_) => {
                let (k1, g0) = ode.rhs_guards(*t, y);
                self.stats.evaluations += 1;
                self.k1 = Some(k1);
                g0
            }
            Active::Rk4 { .. } | Active::Rodas4(_) => {
                self.k1 = None;
                ode.guards(*t, y)
            }
        };
        let mut armed = [false; NG];
        for j in 0..NG {
            armed[j] = g0[j] > 0.0;
        }
        let mut w0 = ode.watch(y);
        while *t < t_end {
            let step = self.step_accepted(ode, *t, y, t_end)?;
            let (h, t1, y1, g1) = (step.h, step.t1, step.y1, step.g1);
            let switched = self.observe(y, &step);
            let mut hit: Option<(f64, State, usize)> = None;
            for j in 0..NG {
                if armed[j] && g1[j] <= 0.0 {
                    let (s, ys) = self.locate(
                        ode,
                        *t,
                        y,
                        h,
                        |tt, yy| ode.guards(tt, yy)[j],
                        g0[j],
                        g1[j],
                        &y1,
                    );
                    if hit.as_ref().is_none_or(|(sb, _, _)| s < *sb) {
                        hit = Some((s, ys, j));
                    }
                }
            }
            let (t_stop, y_stop, h_stop) = match &hit {
                Some((s, ys, _)) => (*t + *s, *ys, *s),
                None => (t1, y1, h),
            };
            if let Some(g) = grid.as_deref_mut() {
                match step.dense {
                    Dense::Dopri5 => fill(g, t_stop, |ts| {
                        dopri5_dense(*t, y, h, &y1, &self.stages, ts)
                    }),
                    Dense::Rodas4 => {
                        fill(g, t_stop, |ts| rodas4_dense(*t, y, h, &y1, &self.rodas, ts))
                    }
                    Dense::None => {}
                }
            }
            let w1 = ode.watch(&y_stop);
            if (w0 > 0.0 && w1 < 0.0) || (w0 < 0.0 && w1 > 0.0) {
                let (s, ys) = self.locate(
                    ode,
                    *t,
                    y,
                    h_stop,
                    |_, yy| ode.watch(yy) * w0.signum(),
                    w0.abs(),
                    w1 * w0.signum(),
                    &y_stop,
                );
                self.extrema.push((*t + s, ys));
            }
            self.stats.steps += 1;
            if self.stats.steps > self.max_steps {
                return Err(SimError::StepLimit {
                    t: *t,
                    steps: self.stats.steps,
                    limit: self.max_steps,
                });
            }
            *t = t_stop;
            *y = y_stop;
            w0 = w1;
            if let Some((_, _, j)) = hit {
                self.stats.events += 1;
                return Ok(Advance::Guard(j));
            }
            // First same as last: the step's last stage is the derivative at its end.
            self.k1 = (step.dense == Dense::Dopri5).then_some(self.stages[6]);
            if switched {
                // The other method goes on from here; Dormand-Prince needs its first stage.
                self.k1 = None;
                if let Active::Dopri5(_) = self.active() {
                    self.k1 = Some(ode.rhs(*t, y));
                    self.stats.evaluations += 1;
                }
            }
            for j in 0..NG {
                if g1[j] > 0.0 {
                    armed[j] = true;
                }
            }
            if *t < t_end && grid.as_ref().is_some_and(|g| g.taken.len() >= GRID_CAP) {
                return Ok(Advance::Samples);
            }
        }
        Ok(Advance::Reached)
    }

    /// One accepted step from (t, y) towards `t_end` (landing on it exactly when within a
    /// hair of the proposed step).
    fn step_accepted(&mut self, ode: &impl Ode, t: f64, y: &State, t_end: f64) -> Result<Accepted> {
        let remaining = t_end - t;
        match self.active() {
            Active::Rk4 { dt } => {
                // Take the remainder whole when it is within a hair of one step.
                let last = remaining <= dt * (1.0 + 1e-9);
                let h = if last { remaining } else { dt };
                let y1 = self.rk4(ode, t, y, h);
                check_finite(t, y, &y1).map_err(|e| match e {
                    SimError::NonFinite { t, state, what } => SimError::NonFinite {
                        t,
                        state,
                        what: format!(
                            "{what}; a fixed RK4 step of {dt} s is probably beyond the stability limit of a stiff \
                             contact (about 2.8 F_c / (sigma0 |v|) for LuGre): reduce integrator.dt or use dopri5"
                        ),
                    },
                    other => other,
                })?;
                let t1 = if last { t_end } else { t + h };
                Ok(Accepted {
                    h,
                    t1,
                    y1,
                    g1: ode.guards(t1, &y1),
                    dense: Dense::None,
                })
            }
            Active::Dopri5(Control {
                rtol,
                atol,
                max_step,
            }) => {
                let k1 = self.k1.expect("advance sets the first stage");
                loop {
                    let hp = self.h.min(max_step);
                    let truncated = remaining <= hp * (1.0 + 1e-9);
                    let (h, t1) = if truncated {
                        (remaining, t_end)
                    } else {
                        (hp, t + hp)
                    };
                    let (y1, err, g1) = self.dopri5(ode, t, y, &k1, h, t1, rtol, atol);
                    if !err.is_finite() || err > 1.0 {
                        self.stats.rejected += 1;
                        let factor = if err.is_finite() {
                            (0.9 * err.powf(-0.2)).clamp(0.1, 0.9)
                        } else {
                            0.1
                        };
                        self.h = h * factor;
                        let h_min = 16.0 * EPS * t.abs().max(1e-3);
                        if self.h < h_min {
                            return Err(SimError::StepSizeUnderflow {
                                t,
                                h: self.h,
                                state: y.to_vec(),
                            });
                        }
                        continue;
                    }
                    check_finite(t, y, &y1)?;
                    let factor = if err == 0.0 {
                        5.0
                    } else {
                        (0.9 * err.powf(-0.2)).clamp(0.2, 5.0)
                    };
                    self.h = if truncated {
                        self.h.max(h * factor)
                    } else {
                        h * factor
                    };
                    return Ok(Accepted {
                        h,
                        t1,
                        y1,
                        g1,
                        dense: Dense::Dopri5,
                    });
                }
            }
            Active::Rodas4(Control {
                rtol,
                atol,
                max_step,
            }) => {
                let (lin, evaluations) = linearize(ode, t, y);
                self.jacobian = Some(Box::new(lin));
                self.stats.evaluations += evaluations;
                let mut rejected_last = false;
                loop {
                    let hp = self.h.min(max_step);
                    let truncated = remaining <= hp * (1.0 + 1e-9);
                    let (h, t1) = if truncated {
                        (remaining, t_end)
                    } else {
                        (hp, t + hp)
                    };
                    let lin = self.jacobian.as_deref().expect("set above");
                    let step = rodas4_step(ode, t, y, lin, h, &mut self.rodas);
                    self.stats.evaluations += 5;
                    let k6 = self.rodas[5];
                    let err = match &step {
                        Some(y1) => {
                            let mut sum = 0.0;
                            for i in 0..N_CONTROLLED {
                                let sc = atol + rtol * y[i].abs().max(y1[i].abs());
                                sum += (k6[i] / sc) * (k6[i] / sc);
                            }
                            (sum / N_CONTROLLED as f64).sqrt()
                        }
                        None => f64::INFINITY,
                    };
                    let factor = if err == 0.0 {
                        6.0
                    } else {
                        (0.9 * err.powf(-0.25)).clamp(0.2, 6.0)
                    };
                    if !err.is_finite() || err > 1.0 {
                        self.stats.rejected += 1;
                        rejected_last = true;
                        self.h = h * if err.is_finite() {
                            factor.min(0.9)
                        } else {
                            0.1
                        };
                        let h_min = 16.0 * EPS * t.abs().max(1e-3);
                        if self.h < h_min {
                            return Err(SimError::StepSizeUnderflow {
                                t,
                                h: self.h,
                                state: y.to_vec(),
                            });
                        }
                        continue;
                    }
                    let y1 = step.expect("a finite error has a step");
                    check_finite(t, y, &y1)?;
                    // No growth right after a rejection (Hairer's rodas.f).
                    let factor = if rejected_last {
                        factor.min(1.0)
                    } else {
                        factor
                    };
                    self.h = if truncated {
                        self.h.max(h * factor)
                    } else {
                        h * factor
                    };
                    self.stats.implicit_steps += 1;
                    return Ok(Accepted {
                        h,
                        t1,
                        y1,
                        g1: ode.guards(t1, &y1),
                        dense: Dense::Rodas4,
                    });
                }
            }
        }
    }

    /// Root of `f(t + s, step(y, s))` in (0, h] by the Illinois method on the step map.
    /// `f0 > 0` at s = 0 and `f1 <= 0` at s = h. Returns the bracket end where f <= 0.
    #[allow(clippy::too_many_arguments)]
    fn locate(
        &mut self,
        ode: &impl Ode,
        t: f64,
        y: &State,
        h: f64,
        f: impl Fn(f64, &State) -> f64,
        f0: f64,
        f1: f64,
        y1: &State,
    ) -> (f64, State) {
        let (mut a, mut fa) = (0.0, f0);
        let (mut b, mut fb, mut yb) = (h, f1, *y1);
        let tol = 4.0 * EPS * (t.abs() + h);
        let mut side = 0i8;
        for _ in 0..200 {
            if b - a <= tol || fb == 0.0 {
                break;
            }
            let mut s = if fa.is_finite() && fb.is_finite() && fa != fb {
                (a * fb - b * fa) / (fb - fa)
            } else {
                0.5 * (a + b)
            };
            if !(s > a && s < b) {
                s = 0.5 * (a + b);
            }
            let ys = self.single_step(ode, t, y, s);
            let fs = f(t + s, &ys);
            if fs <= 0.0 {
                b = s;
                fb = fs;
                yb = ys;
                if side == -1 {
                    fa *= 0.5;
                }
                side = -1;
            } else {
                a = s;
                fa = fs;
                if side == 1 {
                    fb *= 0.5;
                }
                side = 1;
            }
        }
        (b, yb)
    }

    /// One step of the method without error control (used inside root finding): for
    /// Dormand-Prince the 5th-order solution from the step's first stage (five evaluations).
    fn single_step(&mut self, ode: &impl Ode, t: f64, y: &State, h: f64) -> State {
        if let (Active::Rodas4(_), Some(lin)) = (self.active(), self.jacobian.as_deref()) {
            // Its own stages: the accepted step's are still needed for the dense output.
            let mut scratch = [[0.0; N]; 6];
            self.stats.evaluations += 5;
            return rodas4_step(ode, t, y, lin, h, &mut scratch).unwrap_or([f64::NAN; N]);
        }
        match (self.active(), self.k1) {
            (Active::Dopri5(_), Some(k1)) => {
                // Its own stages: the accepted step's are still needed for the dense output.
                let mut scratch = [[0.0; N]; 7];
                self.stats.evaluations += 5;
                dopri5_stages(ode, t, y, &k1, h, &mut scratch)
            }
            _ => self.rk4(ode, t, y, h),
        }
    }

    fn rk4(&mut self, ode: &impl Ode, t: f64, y: &State, h: f64) -> State {
        let k1 = ode.rhs(t, y);
        let k2 = ode.rhs(t + 0.5 * h, &axpy(y, 0.5 * h, &k1));
        let k3 = ode.rhs(t + 0.5 * h, &axpy(y, 0.5 * h, &k2));
        let k4 = ode.rhs(t + h, &axpy(y, h, &k3));
        self.stats.evaluations += 4;
        let mut out = *y;
        for i in 0..N {
            out[i] = y[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        out
    }

    /// Dormand-Prince 5(4) step ending at `t1` (= t + h, or the exact stop): (5th-order
    /// solution, scaled RMS error of the 4th-order embedded estimate over the controlled
    /// states, the guards at the end); its seven stages are left in `self.stages`. The last
    /// stage is evaluated at the solution (FSAL), together with the guards.
    #[allow(clippy::too_many_arguments)]
    fn dopri5(
        &mut self,
        ode: &impl Ode,
        t: f64,
        y: &State,
        k1: &State,
        h: f64,
        t1: f64,
        rtol: f64,
        atol: f64,
    ) -> (State, f64, Guards) {
        let k = &mut self.stages;
        let y1 = dopri5_stages(ode, t, y, k1, h, k);
        let (k7, g1) = ode.rhs_guards(t1, &y1);
        k[6] = k7;
        self.stats.evaluations += 6;
        let mut sum = 0.0;
        for i in 0..N_CONTROLLED {
            let e = h
                * (E1 * k[0][i]
                    + E3 * k[2][i]
                    + E4 * k[3][i]
                    + E5 * k[4][i]
                    + E6 * k[5][i]
                    + E7 * k[6][i]);
            let sc = atol + rtol * y[i].abs().max(y1[i].abs());
            sum += (e / sc) * (e / sc);
        }
        (y1, (sum / N_CONTROLLED as f64).sqrt(), g1)
    }
}

const C2: f64 = 1.0 / 5.0;
const C3: f64 = 3.0 / 10.0;
const C4: f64 = 4.0 / 5.0;
const C5: f64 = 8.0 / 9.0;
const A21: f64 = 1.0 / 5.0;
const A31: f64 = 3.0 / 40.0;
const A32: f64 = 9.0 / 40.0;
const A41: f64 = 44.0 / 45.0;
const A42: f64 = -56.0 / 15.0;
const A43: f64 = 32.0 / 9.0;
const A51: f64 = 19372.0 / 6561.0;
const A52: f64 = -25360.0 / 2187.0;
const A53: f64 = 64448.0 / 6561.0;
const A54: f64 = -212.0 / 729.0;
const A61: f64 = 9017.0 / 3168.0;
const A62: f64 = -355.0 / 33.0;
const A63: f64 = 46732.0 / 5247.0;
const A64: f64 = 49.0 / 176.0;
const A65: f64 = -5103.0 / 18656.0;
const B1: f64 = 35.0 / 384.0;
const B3: f64 = 500.0 / 1113.0;
const B4: f64 = 125.0 / 192.0;
const B5: f64 = -2187.0 / 6784.0;
const B6: f64 = 11.0 / 84.0;
const E1: f64 = 71.0 / 57600.0;
const E3: f64 = -71.0 / 16695.0;
const E4: f64 = 71.0 / 1920.0;
const E5: f64 = -17253.0 / 339200.0;
const E6: f64 = 22.0 / 525.0;
const E7: f64 = -1.0 / 40.0;
/// The stages k2..k6 of a Dormand-Prince step of length `h` from (t, y) whose first stage is
/// `k1`, written into `k` (k[0] = k1; k[6] is left alone), and the 5th-order solution.
fn dopri5_stages(
    ode: &impl Ode,
    t: f64,
    y: &State,
    k1: &State,
    h: f64,
    k: &mut [State; 7],
) -> State {
    k[0] = *k1;
    let mut s = *y;
    for i in 0..N {
        s[i] = y[i] + h * A21 * k[0][i];
    }
    k[1] = ode.rhs(t + C2 * h, &s);
    for i in 0..N {
        s[i] = y[i] + h * (A31 * k[0][i] + A32 * k[1][i]);
    }
    k[2] = ode.rhs(t + C3 * h, &s);
    for i in 0..N {
        s[i] = y[i] + h * (A41 * k[0][i] + A42 * k[1][i] + A43 * k[2][i]);
    }
    k[3] = ode.rhs(t + C4 * h, &s);
    for i in 0..N {
        s[i] = y[i] + h * (A51 * k[0][i] + A52 * k[1][i] + A53 * k[2][i] + A54 * k[3][i]);
    }
    k[4] = ode.rhs(t + C5 * h, &s);
    for i in 0..N {
        s[i] = y[i]
            + h * (A61 * k[0][i] + A62 * k[1][i] + A63 * k[2][i] + A64 * k[3][i] + A65 * k[4][i]);
    }
    k[5] = ode.rhs(t + h, &s);
    let mut y1 = *y;
    for i in 0..N {
        y1[i] =
            y[i] + h * (B1 * k[0][i] + B3 * k[2][i] + B4 * k[3][i] + B5 * k[4][i] + B6 * k[5][i]);
    }
    y1
}

/// Hairer's dense-output coefficients of Dormand-Prince 5(4) (dopri5.f, CONTD5).
const D1: f64 = -12715105075.0 / 11282082432.0;
const D3: f64 = 87487479700.0 / 32700410799.0;
const D4: f64 = -10690763975.0 / 1880347072.0;
const D5: f64 = 701980252875.0 / 199316789632.0;
const D6: f64 = -1453857185.0 / 822651844.0;
const D7: f64 = 69997945.0 / 29380423.0;

/// Fills the grid times before `t_stop` (and inside the step whose continuous extension is
/// `at`: the caller samples the grid up to the step's start) from that extension.
fn fill(g: &mut Grid, t_stop: f64, at: impl Fn(f64) -> State) {
    loop {
        let ts = g.next as f64 * g.dt;
        if ts >= t_stop || ts > g.until {
            return;
        }
        g.taken.push((ts, at(ts)));
        g.next += 1;
    }
}

/// The state at `ts` [s] in the Dormand-Prince step (t, y) -> (t + h, y1) with stages `k`.
fn dopri5_dense(t: f64, y: &State, h: f64, y1: &State, k: &[State; 7], ts: f64) -> State {
    debug_assert!(ts > t, "inside the step");
    let th = (ts - t) / h;
    let th1 = 1.0 - th;
    let mut out = [0.0; N];
    for i in 0..N {
        let r2 = y1[i] - y[i];
        let r3 = h * k[0][i] - r2;
        let r4 = r2 - h * k[6][i] - r3;
        let r5 = h
            * (D1 * k[0][i]
                + D3 * k[2][i]
                + D4 * k[3][i]
                + D5 * k[4][i]
                + D6 * k[5][i]
                + D7 * k[6][i]);
        out[i] = y[i] + th * (r2 + th1 * (r3 + th * (r4 + th1 * r5)));
    }
    out
}

/// RODAS4's dense-output coefficients (rodas.f, D21..D35): the two correction terms of its
/// 3rd-order continuous extension, as combinations of the stages K1..K5.
const R_H: [[f64; 5]; 2] = [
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
/// (1 - s) y + s (y1 + (1 - s) (c1 + s c2)), s = (ts - t) / h (rodas.f, CONTRO).
fn rodas4_dense(t: f64, y: &State, h: f64, y1: &State, k: &[State; 6], ts: f64) -> State {
    debug_assert!(ts > t, "inside the step");
    let s = (ts - t) / h;
    let mut out = [0.0; N];
    for i in 0..N {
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

/// Hairer's estimate of h |lambda| for a Dormand-Prince step (t, y) -> (t + h, y1) with
/// stages `k` (dopri5.f): the last two stages are the derivative at one time at two nearby
/// points, the solution and the sixth stage's argument, so their difference quotient
/// estimates the dominant eigenvalue's magnitude.
fn dopri5_h_lambda(y: &State, h: f64, y1: &State, k: &[State; 7]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for i in 0..N_CONTROLLED {
        let y6 = y[i]
            + h * (A61 * k[0][i] + A62 * k[1][i] + A63 * k[2][i] + A64 * k[3][i] + A65 * k[4][i]);
        num += (k[6][i] - k[5][i]) * (k[6][i] - k[5][i]);
        den += (y1[i] - y6) * (y1[i] - y6);
    }
    if den > 0.0 {
        h * (num / den).sqrt()
    } else {
        0.0
    }
}

/// An estimate of the spectral radius [1/s] of `j`: the geometric mean growth of eight
/// power iterations from the all-ones vector (deterministic; a dominant complex pair makes
/// single ratios oscillate, their mean does not).
fn spectral_radius(j: &nalgebra::SMatrix<f64, N, N>) -> f64 {
    const ITERATIONS: usize = 8;
    let mut x = nalgebra::SVector::<f64, N>::repeat(1.0);
    x /= x.norm();
    let mut log_growth = 0.0;
    for _ in 0..ITERATIONS {
        let next = j * x;
        let growth = next.norm();
        if growth == 0.0 {
            return 0.0;
        }
        if !growth.is_finite() {
            return f64::INFINITY;
        }
        log_growth += growth.ln();
        x = next / growth;
    }
    (log_growth / ITERATIONS as f64).exp()
}

/// df/dy and df/dt at (t, y) by forward differences (increments as in Hairer's codes:
/// sqrt(eps max(1e-5, |x|))), and the evaluations spent: one, plus one per argument the
/// right-hand side reads (the other columns are exactly zero).
fn linearize(ode: &impl Ode, t: f64, y: &State) -> (Linearization, u64) {
    let reads = ode.reads();
    let f0 = ode.rhs(t, y);
    let mut evaluations = 1;
    let mut jy = nalgebra::SMatrix::<f64, N, N>::zeros();
    for j in 0..N {
        if !reads.states[j] {
            continue;
        }
        evaluations += 1;
        let d = (EPS * y[j].abs().max(1e-5)).sqrt();
        let mut yp = *y;
        yp[j] += d;
        let d = yp[j] - y[j];
        let fp = ode.rhs(t, &yp);
        for i in 0..N {
            jy[(i, j)] = (fp[i] - f0[i]) / d;
        }
    }
    let mut ft = [0.0; N];
    if reads.time {
        evaluations += 1;
        let dt = (EPS * t.abs().max(1e-5)).sqrt();
        let tp = t + dt;
        let fp = ode.rhs(tp, y);
        for i in 0..N {
            ft[i] = (fp[i] - f0[i]) / (tp - t);
        }
    }
    (Linearization { f0, jy, ft }, evaluations)
}

/// RODAS4's coefficients (Hairer & Wanner, Solving ODEs II, and rodas.f) in the transformed
/// form: stage s solves W K_s = f(t + alpha_s h, y + sum_j A[s][j] K_j)
/// + sum_j C[s][j] / h K_j + h d_s f_t, with W = I / (gamma h) - J.
const R_GAMMA: f64 = 0.25;
const R_ALPHA: [f64; 6] = [0.0, 0.386, 0.21, 0.63, 1.0, 1.0];
const R_D: [f64; 6] = [0.25, -0.1043, 0.1035, -0.036_200_000_000_000_23, 0.0, 0.0];
const R_A: [[f64; 5]; 6] = [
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
const R_C: [[f64; 5]; 6] = [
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
fn rodas4_step(
    ode: &impl Ode,
    t: f64,
    y: &State,
    lin: &Linearization,
    h: f64,
    k: &mut [State; 6],
) -> Option<State> {
    let w = nalgebra::SMatrix::<f64, N, N>::identity() / (R_GAMMA * h) - lin.jy;
    let lu = w.lu();
    for s in 0..6 {
        let mut ys = *y;
        for (j, kj) in k.iter().enumerate().take(s) {
            for i in 0..N {
                ys[i] += R_A[s][j] * kj[i];
            }
        }
        let f = if s == 0 {
            lin.f0
        } else {
            ode.rhs(t + R_ALPHA[s] * h, &ys)
        };
        let mut b = nalgebra::SVector::<f64, N>::zeros();
        for i in 0..N {
            let mut acc = f[i] + h * R_D[s] * lin.ft[i];
            for (j, kj) in k.iter().enumerate().take(s) {
                acc += R_C[s][j] / h * kj[i];
            }
            b[i] = acc;
        }
        let x = lu.solve(&b)?;
        for i in 0..N {
            k[s][i] = x[i];
        }
    }
    // Stiffly accurate: y1 is the last stage's argument plus K6.
    let mut y1 = *y;
    for (j, kj) in k.iter().enumerate().take(5) {
        for i in 0..N {
            y1[i] += R_A[5][j] * kj[i];
        }
    }
    for i in 0..N {
        y1[i] += k[5][i];
    }
    Some(y1)
}

fn axpy(y: &State, h: f64, k: &State) -> State {
    let mut out = *y;
    for i in 0..N {
        out[i] = y[i] + h * k[i];
    }
    out
}

fn check_finite(t: f64, y: &State, y1: &State) -> Result<()> {
    if let Some(i) = y1.iter().position(|v| !v.is_finite()) {
        return Err(SimError::NonFinite {
            t,
            state: y.to_vec(),
            what: format!("state component {i} became {}", y1[i]),
        });
    }
    Ok(())
}
