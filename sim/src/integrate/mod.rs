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
//! stop at output times. RK4 stops at them (the runner asks it to). Where the right-hand side
//! prescribes the IM's acceleration (the ideal drive), Dormand-Prince takes x_m and v_m from
//! their closed form instead of integrating them.

use std::ops::ControlFlow;

use crate::error::{Result, SimError};
use crate::math;
use crate::model::{Guards, N, NG, State};

mod dopri5;
mod jacobian;
mod lu;
mod ode;
mod rodas4;
mod stiffness;

use dopri5::*;
use jacobian::*;
use lu::*;
pub use ode::Ode;
use ode::*;
use rodas4::*;
use stiffness::*;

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

/// The PI step-size controller of Dormand-Prince (Gustafsson's, as dopri5.f has it):
/// h_new = h 0.9 err^-(0.2 - 0.75 beta) err_old^beta with beta = 0.04. At the stability
/// boundary of a stiff contact the elementary controller (beta = 0) alternates between too
/// long and too short steps and rejects a fifth of them; the memory term damps that.
const PI_BETA: f64 = 0.04;
const PI_ALPHA: f64 = 0.2 - 0.75 * PI_BETA;
/// Errors below this count as this in the controller (dopri5.f's 1e-4 for err_old).
const PI_ERR_FLOOR: f64 = 1e-4;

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
    /// (t [s], state) of each filled time, in order; the quadratures (from `N_CONTROLLED`
    /// on) are not interpolated and hold the step's starting values.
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
    /// The derivative at the step's end, when the step evaluated it (both adaptive methods:
    /// Dormand-Prince's last stage, RODAS4's evaluation for the guards there); the next step
    /// starts from it.
    f1: Option<State>,
}

impl Accepted {
    /// A placeholder for [`Integrator::step_accepted`] to fill: written in place, the step
    /// is not moved out of a `Result` (a call of memcpy every step).
    const EMPTY: Accepted = Accepted {
        h: 0.0,
        t1: 0.0,
        y1: [0.0; N],
        g1: [0.0; NG],
        dense: Dense::None,
        f1: None,
    };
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
    /// ln of the error of the last accepted Dormand-Prince step (at least 1e-4): the memory
    /// of the PI step-size controller.
    ln_err_old: f64,
    /// Whether the last Dormand-Prince trial was rejected (no growth right after one).
    rejected_last: bool,
    max_steps: u64,
    pub stats: Stats,
    /// (t, y) at each located zero of the watched quantity, in time order.
    pub extrema: Vec<(f64, State)>,
    /// The derivative at the current point of this `advance` call (FSAL): reset by every
    /// call, since the right-hand side may differ between calls.
    k1: Option<State>,
    /// The seven stages of the last Dormand-Prince step tried (in place: no copies per step).
    stages: [State; 7],
    /// The argument of its sixth stage (for the stiffness test).
    stage6_arg: State,
    /// The six stages K of the last RODAS4 step tried.
    rodas: [State; 6],
    /// RODAS4: the Jacobian and time derivative of the right-hand side at the current step's
    /// start (`lins[cur]`), reused by every trial and root-finding step from that point, and
    /// a second buffer for the one at the next step's start. Both in place (1.4 kB each).
    lins: [Linearization; 2],
    cur: usize,
    /// `lins[1 - cur]` holds the linearization at the current point of this `advance` call:
    /// made with the guards there, in one evaluation in jets, at the start of the call or at
    /// the end of the last RODAS4 step (where the guards are needed anyway), so a RODAS4
    /// step spends no plain evaluation at its end. Taken by the next step, whichever method.
    ready: bool,
    /// RODAS4: W of the last step tried, factored in place (half a kilobyte: built and
    /// returned by value it was a copy a step).
    w: Factored,
    switch: Switch,
    /// x_m and v_m over this `advance` call when the right-hand side prescribes the IM's
    /// acceleration: Dormand-Prince reads them from here.
    path: Option<Path>,
}

/// Accepted steps between two polls of [`Integrator::advance_polled`]'s caller: at the
/// stiffest contacts a step costs a few microseconds, so a stop is seen within a few
/// milliseconds, and the poll (an indirect call) costs nothing measurable.
pub const POLL_STEPS: u64 = 512;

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
            ln_err_old: math::ln(PI_ERR_FLOOR),
            rejected_last: false,
            max_steps,
            stats: Stats::default(),
            extrema: Vec::new(),
            k1: None,
            stages: [[0.0; N]; 7],
            stage6_arg: [0.0; N],
            rodas: [[0.0; N]; 6],
            lins: [Linearization::zero(), Linearization::zero()],
            cur: 0,
            ready: false,
            w: Factored::zero(),
            switch: Switch::default(),
            path: None,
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

    /// `Auto`: counts an accepted step towards a switch of method, and makes the
    /// switch when the count is reached. Depends only on the steps taken,
    /// so the choice is as deterministic as they are.
    fn observe(&mut self, step: &Accepted) {
        if !matches!(self.method, Method::Auto { .. }) {
            return;
        }
        let sw = &mut self.switch;
        match step.dense {
            Dense::Dopri5 => {
                // Two tests. Hairer's: the step is at the stability boundary. And the cost
                // test: the stiff mode shapes the step (h |lambda| > 2) and the last stiff
                // stretch's RODAS4 steps were longer by more than a RODAS4 step costs. Without
                // it, a contact that stiffens gradually (LuGre's bristle rate grows with the
                // sliding speed) holds Dormand-Prince just inside its boundary, its step
                // shrinking, for hundreds of steps (the unscaled triangle: 112 000 steps of
                // its 134 000 explicit ones at under a third of RODAS4's step).
                let h_lambda = dopri5_h_lambda(
                    step.h,
                    &step.y1,
                    &self.stage6_arg,
                    &self.stages,
                    self.path.as_ref(),
                );
                let implicit_cheaper = h_lambda > NEAR_STIFF_H_LAMBDA
                    && sw.implicit_h.is_some_and(|hr| step.h * IMPLICIT_COST < hr);
                if h_lambda > STIFF_H_LAMBDA || implicit_cheaper {
                    sw.calm_steps = 0;
                    sw.stiff_steps += 1;
                    if sw.stiff_steps < STIFF_STEPS {
                        return;
                    }
                } else {
                    sw.calm_steps += 1;
                    if sw.calm_steps >= NONSTIFF_RESET {
                        sw.stiff_steps = 0;
                    }
                    return;
                }
            }
            Dense::Rodas4 => {
                // The step RODAS4 proposes next, against the explicit stability bound. The
                // trace is the sum of the eigenvalues, so rho >= |tr J| / M: where that alone
                // puts the step beyond the bound (most stiff steps), the power iteration is
                // not needed (it was 5 % of the unscaled LuGre triangle's instructions).
                let lin = &self.lins[self.cur];
                let calm = self.h * trace_bound(lin) < NONSTIFF_H_LAMBDA
                    && self.h * trace2_bound(lin) < NONSTIFF_H_LAMBDA
                    && self.h * spectral_radius(lin) < NONSTIFF_H_LAMBDA;
                if calm {
                    sw.calm_steps += 1;
                    if sw.calm_steps < NONSTIFF_STEPS {
                        return;
                    }
                } else {
                    sw.calm_steps = 0;
                    return;
                }
                sw.implicit_h = Some(self.h);
            }
            Dense::None => return,
        }
        sw.stiff = !sw.stiff;
        sw.stiff_steps = 0;
        sw.calm_steps = 0;
        self.stats.switches += 1;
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
        grid: Option<&mut Grid>,
    ) -> Result<Advance> {
        self.advance_polled(ode, t, y, t_end, grid, &mut |_| ControlFlow::Continue(()))
    }

    /// [`Integrator::advance`], asking `poll` every [`POLL_STEPS`] accepted steps (with the
    /// steps taken so far) whether to go on: `Break` ends the call with
    /// [`SimError::Cancelled`]. One interval between two output samples can take any number
    /// of steps (a stiff contact, a coarse `output_dt`), so a stop asked for by the caller
    /// (a cancel, a step budget) must not wait for the next sample. Polling changes nothing
    /// in the steps taken.
    pub fn advance_polled(
        &mut self,
        ode: &impl Ode,
        t: &mut f64,
        y: &mut State,
        t_end: f64,
        mut grid: Option<&mut Grid>,
        poll: &mut dyn FnMut(u64) -> ControlFlow<()>,
    ) -> Result<Advance> {
        self.ready = false;
        self.path = ode.prescribed_acceleration().map(|a| Path::from(*t, y, a));
        let g0 = match self.active() {
            Active::Dopri5(_) => {
                let (k1, g0) = ode.rhs_guards(*t, y);
                self.stats.evaluations += 1;
                self.k1 = Some(k1);
                g0
            }
            Active::Rodas4(_) => {
                let (f0, g0) = self.linearize_ahead(ode, *t, y);
                self.k1 = Some(f0);
                g0
            }
            Active::Rk4 { .. } => {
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
            let mut step = Accepted::EMPTY;
            self.step_accepted(ode, *t, y, t_end, &mut step)?;
            let (h, y1, g1) = (step.h, step.y1, step.g1);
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
            // The step whose stages the dense output reads: the full one, unless the step to
            // an event is taken again below.
            let (mut dense_h, mut dense_y1) = (h, y1);
            if let Some((s, ys, _)) = &mut hit {
                // The linearization made at the full step's end is not at the event.
                self.ready = false;
                // The state at an event comes from a step of length s, which the full step's
                // error estimate does not vouch for: a narrow feature just before the event
                // (the Stribeck bump of a contact coming to rest) can sit between the full
                // step's stages. Its own estimate decides; a failed one is a rejected step.
                if let Some((y_s, err)) = self.restep(ode, *t, y, *s) {
                    if !err.is_finite() || err > 1.0 {
                        self.reject_event_step(*t, y, *s, err)?;
                        continue;
                    }
                    *ys = y_s;
                    (dense_h, dense_y1) = (*s, y_s);
                }
                step.h = *s;
                step.t1 = *t + *s;
                step.y1 = *ys;
                step.f1 = None;
            }
            let (t_stop, y_stop, h_stop) = (step.t1, step.y1, step.h);
            if let Some(g) = grid.as_deref_mut() {
                match step.dense {
                    Dense::Dopri5 => fill(g, t_stop, |ts| {
                        dopri5_dense(
                            *t,
                            y,
                            dense_h,
                            &dense_y1,
                            &self.stages,
                            ts,
                            self.path.as_ref(),
                        )
                    }),
                    Dense::Rodas4 => fill(g, t_stop, |ts| {
                        rodas4_dense(*t, y, dense_h, &dense_y1, &self.rodas, ts)
                    }),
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
            // After the extremum's location, which steps with the method that took this
            // step: a switch decided here applies from the next step on (decided before, a
            // switch to RODAS4 had located with the Jacobian of an earlier stiff stretch).
            self.observe(&step);
            self.stats.steps += 1;
            if self.stats.steps > self.max_steps {
                return Err(SimError::StepLimit {
                    t: *t,
                    steps: self.stats.steps,
                    limit: self.max_steps,
                });
            }
            if self.stats.steps.is_multiple_of(POLL_STEPS) && poll(self.stats.steps).is_break() {
                return Err(SimError::Cancelled { t: *t });
            }
            *t = t_stop;
            *y = y_stop;
            w0 = w1;
            if let Some((_, _, j)) = hit {
                self.stats.events += 1;
                return Ok(Advance::Guard(j));
            }
            // First same as last: the step's last stage is the derivative at its end.
            // First same as last, for either method (and across a switch: both read `k1` as
            // f(t, y) at the current point).
            self.k1 = step.f1;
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
    fn step_accepted(
        &mut self,
        ode: &impl Ode,
        t: f64,
        y: &State,
        t_end: f64,
        out: &mut Accepted,
    ) -> Result<()> {
        let remaining = t_end - t;
        let ready = std::mem::take(&mut self.ready);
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
                *out = Accepted {
                    h,
                    t1,
                    y1,
                    g1: ode.guards(t1, &y1),
                    dense: Dense::None,
                    f1: None,
                };
                Ok(())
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
                        self.rejected_last = true;
                        let factor = if err.is_finite() {
                            (0.9 * math::powf(err, -0.2)).clamp(0.1, 0.9)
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
                    let ln_err = math::ln(err.max(PI_ERR_FLOOR));
                    let factor = (0.9 * math::exp(PI_BETA * self.ln_err_old - PI_ALPHA * ln_err))
                        .clamp(0.2, if self.rejected_last { 1.0 } else { 5.0 });
                    self.ln_err_old = ln_err;
                    self.rejected_last = false;
                    self.h = if truncated {
                        self.h.max(h * factor)
                    } else {
                        h * factor
                    };
                    *out = Accepted {
                        h,
                        t1,
                        y1,
                        g1,
                        dense: Dense::Dopri5,
                        f1: Some(self.stages[6]),
                    };
                    return Ok(());
                }
            }
            Active::Rodas4(Control {
                rtol,
                atol,
                max_step,
            }) => {
                if ready {
                    self.cur = 1 - self.cur;
                } else {
                    let lin = &mut self.lins[self.cur];
                    self.stats.evaluations += linearize(ode, t, y, self.k1, lin);
                }
                let mut rejected_last = false;
                loop {
                    let hp = self.h.min(max_step);
                    let truncated = remaining <= hp * (1.0 + 1e-9);
                    let (h, t1) = if truncated {
                        (remaining, t_end)
                    } else {
                        (hp, t + hp)
                    };
                    let lin = &self.lins[self.cur];
                    let step = rodas4_step(ode, t, y, lin, &mut self.w, h, &mut self.rodas);
                    self.stats.evaluations += 5;
                    let err = match &step {
                        Some(y1) => rodas4_error(y, y1, &self.rodas[5], rtol, atol),
                        None => f64::INFINITY,
                    };
                    let factor = if err == 0.0 {
                        6.0
                    } else {
                        (0.9 * inverse_fourth_root(err)).clamp(0.2, 6.0)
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
                    // The guards' evaluation gives the next step's f(t, y) too, and its
                    // Jacobian unless this call ends here (the next has another
                    // right-hand side).
                    let (f1, g1) = if truncated {
                        self.stats.evaluations += 1;
                        ode.rhs_guards(t1, &y1)
                    } else {
                        self.linearize_ahead(ode, t1, &y1)
                    };
                    *out = Accepted {
                        h,
                        t1,
                        y1,
                        g1,
                        dense: Dense::Rodas4,
                        f1: Some(f1),
                    };
                    return Ok(());
                }
            }
        }
    }

    /// The linearization at (t, y) into the spare buffer (`ready`): f(t, y) and the guards
    /// there.
    fn linearize_ahead(&mut self, ode: &impl Ode, t: f64, y: &State) -> (State, Guards) {
        let lin = &mut self.lins[1 - self.cur];
        let (evaluations, g) = linearize_with_guards(ode, t, y, lin);
        self.stats.evaluations += evaluations;
        self.ready = true;
        (lin.f0, g)
    }

    /// The adaptive method's step of length `s` from (t, y) again, with its stages kept for
    /// the dense output and its own error estimate: (state, error norm). None for RK4.
    fn restep(&mut self, ode: &impl Ode, t: f64, y: &State, s: f64) -> Option<(State, f64)> {
        match self.active() {
            Active::Rk4 { .. } => None,
            Active::Dopri5(Control { rtol, atol, .. }) => {
                let k1 = self.k1.expect("advance sets the first stage");
                let (y1, err, _) = self.dopri5(ode, t, y, &k1, s, t + s, rtol, atol);
                Some((y1, err))
            }
            Active::Rodas4(Control { rtol, atol, .. }) => {
                let lin = &self.lins[self.cur];
                self.stats.evaluations += 5;
                let y1 = rodas4_step(ode, t, y, lin, &mut self.w, s, &mut self.rodas)?;
                Some((y1, rodas4_error(y, &y1, &self.rodas[5], rtol, atol)))
            }
        }
    }

    /// Rejects the step of length `s` [s] to an event whose own error norm `err` exceeded 1:
    /// the next trial from (t, y) is shorter, as after any rejected step.
    fn reject_event_step(&mut self, t: f64, y: &State, s: f64, err: f64) -> Result<()> {
        self.stats.rejected += 1;
        self.rejected_last = true;
        let growth = match self.active() {
            Active::Rodas4(_) => inverse_fourth_root(err),
            _ => math::powf(err, -0.2),
        };
        let factor = if err.is_finite() {
            (0.9 * growth).clamp(0.1, 0.9)
        } else {
            0.1
        };
        self.h = s * factor;
        if self.h < 16.0 * EPS * t.abs().max(1e-3) {
            return Err(SimError::StepSizeUnderflow {
                t,
                h: self.h,
                state: y.to_vec(),
            });
        }
        Ok(())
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
        // RODAS4 is active here only for a RODAS4 step (`auto` switches after the location),
        // whose start `lins[cur]` holds.
        if matches!(self.active(), Active::Rodas4(_)) {
            let lin = &self.lins[self.cur];
            // Its own stages: the accepted step's are still needed for the dense output.
            let mut scratch = [[0.0; N]; 6];
            self.stats.evaluations += 5;
            return rodas4_step(ode, t, y, lin, &mut self.w, h, &mut scratch)
                .unwrap_or([f64::NAN; N]);
        }
        match (self.active(), self.k1) {
            (Active::Dopri5(_), Some(k1)) => {
                // Its own stages: the accepted step's are still needed for the dense output.
                let mut scratch = [[0.0; N]; 7];
                self.stats.evaluations += 5;
                dopri5_stages(ode, t, y, &k1, h, &mut scratch, self.path.as_ref()).0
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
        let (y1, y6) = dopri5_stages(ode, t, y, k1, h, k, self.path.as_ref());
        self.stage6_arg = y6;
        let (k7, g1) = ode.rhs_guards(t1, &y1);
        k[6] = k7;
        self.stats.evaluations += 6;
        let err = match self.path {
            Some(_) => dopri5_error::<Path>(h, y, &y1, k, rtol, atol),
            None => dopri5_error::<()>(h, y, &y1, k, rtol, atol),
        };
        (y1, err, g1)
    }
}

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
