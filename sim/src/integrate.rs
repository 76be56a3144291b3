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
use crate::model::{
    AWORK, Guards, N, N_CONTROLLED, NG, Reads, State, VI, VM, WORK, XI, XM, ZG, ZI,
};
use crate::scalar::{Jet, Scalar};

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

/// The most directions a Jacobian is taken in jets: the most arguments the plant's
/// right-hand side reads (v_M, v_m, both bristles and x_m, and the time; `Plant::reads`).
/// Beyond it, forward differences.
const JET: usize = 6;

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
/// A RODAS4 step's cost in Dormand-Prince steps (wall time on the unscaled LuGre triangle:
/// 1.41 us against 0.52 us a step, 2.7x; docs/integrator.md).
const IMPLICIT_COST: f64 = 3.0;
/// A Dormand-Prince step with h |lambda| above this is shaped by the stiff mode, not by
/// accuracy alone (the error estimate grows well before the boundary at 3.3): the cost test
/// counts it when RODAS4 took steps more than `IMPLICIT_COST` times longer.
const NEAR_STIFF_H_LAMBDA: f64 = 2.0;

/// `Auto`'s choice and the counts it is decided from (a pure function of the steps taken).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Switch {
    stiff: bool,
    /// Stability-bound steps counted towards switching to RODAS4.
    stiff_steps: u32,
    /// Steps since the last stability-bound one (Dormand-Prince) or consecutive steps well
    /// inside the explicit stability region (RODAS4).
    calm_steps: u32,
    /// The step RODAS4 proposed when `Auto` last switched back to Dormand-Prince [s]: what the
    /// implicit method achieved in the last stiff stretch, the yardstick of the cost test.
    /// Renewed at every switch back, so a stretch where RODAS4 too took short steps lowers
    /// it, and the test stops handing such stretches over.
    implicit_h: Option<f64>,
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

/// df/dy and df/dt at one point, by forward differences.
#[derive(Debug, Clone)]
struct Linearization {
    /// The derivative f(t, y) there.
    f0: State,
    /// df/dt.
    ft: State,
    /// The states the right-hand side reads (`read[..n_read]`, ascending) and the others
    /// (`unread[..N - n_read]`): the columns of df/dy of the others are exactly zero.
    read: [usize; N],
    n_read: usize,
    unread: [usize; N],
    /// df/dy [1/s per unit] in those coordinates: `jrr[a][b]` = df_read[a] / dy_read[b],
    /// `jur[c][b]` = df_unread[c] / dy_read[b].
    jrr: [State; N],
    jur: [State; N],
}

const EPS: f64 = f64::EPSILON;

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

/// The scaled RMS error of a Dormand-Prince step's embedded 4th-order estimate over the
/// states `L` integrates (a prescribed x_m, v_m have none), divided by all the
/// controlled ones either way: a step along a prescribed path is the one that integrating
/// x_m and v_m took, up to rounding.
#[inline(always)]
fn dopri5_error<L: Layout>(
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
fn stage_sum(k: &[State; 7], w: &[f64; 6], i: usize) -> f64 {
    w[0] * k[0][i]
        + w[1] * k[2][i]
        + w[2] * k[3][i]
        + w[3] * k[4][i]
        + w[4] * k[5][i]
        + w[5] * k[6][i]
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

/// The IM's motion under a prescribed acceleration `a` [m/s^2] from `x0` [m], `v0` [m/s] at
/// `t0` [s] ([`Ode::prescribed_acceleration`]): what a Dormand-Prince step reads for x_m and
/// v_m instead of integrating them.
#[derive(Debug, Clone, Copy)]
struct Path {
    t0: f64,
    x0: f64,
    v0: f64,
    a: f64,
}

impl Path {
    /// At `t0` from the state `y` there.
    fn from(t0: f64, y: &State, a: f64) -> Path {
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
trait Layout: Copy {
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
fn dopri5_stages(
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
fn dopri5_stages_of<L: Layout>(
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

/// The state at `ts` [s] in the Dormand-Prince step (t, y) -> (t + h, y1) with stages `k`,
/// over the controlled states (x_m and v_m from `path` when it is given): an output sample's
/// reader (the plant's right-hand side and the series) never reads the quadratures (the `Ode`
/// invariant), which keep the step's starting values, as in the stages' arguments.
fn dopri5_dense(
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
fn dopri5_dense_of<L: Layout>(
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
/// (1 - s) y + s (y1 + (1 - s) (c1 + s c2)), s = (ts - t) / h (rodas.f, CONTRO); over the
/// controlled states, as [`dopri5_dense`].
fn rodas4_dense(t: f64, y: &State, h: f64, y1: &State, k: &[State; 6], ts: f64) -> State {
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

/// Hairer's estimate of h |lambda| for a Dormand-Prince step of length h ending at `y1`,
/// with stages `k` and sixth-stage argument `y6` (dopri5.f): the last two stages are the
/// derivative at one time at two nearby points, y1 and y6, so their difference quotient
/// estimates the dominant eigenvalue's magnitude. x_m, v_m along a `path` are equal at the
/// two points and left out.
fn dopri5_h_lambda(h: f64, y1: &State, y6: &State, k: &[State; 7], path: Option<&Path>) -> f64 {
    match path {
        Some(_) => dopri5_h_lambda_of::<Path>(h, y1, y6, k),
        None => dopri5_h_lambda_of::<()>(h, y1, y6, k),
    }
}

/// [`dopri5_h_lambda`] over a [`Layout`].
#[inline(always)]
fn dopri5_h_lambda_of<L: Layout>(h: f64, y1: &State, y6: &State, k: &[State; 7]) -> f64 {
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
fn spectral_radius(lin: &Linearization) -> f64 {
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
fn trace_bound(lin: &Linearization) -> f64 {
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
fn trace2_bound(lin: &Linearization) -> f64 {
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
fn spectral_radius_of<const M: usize>(j: &[State; N]) -> f64 {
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

/// err^(-1/4), RODAS4's step-size factor, from two square roots: operations that IEEE 754
/// rounds correctly on every platform, where a libm's `pow` need not (so RODAS4's steps do
/// not depend on the libm); `pow` took ~290 instructions (11 M of the unscaled LuGre
/// triangle's 656 M).
fn inverse_fourth_root(err: f64) -> f64 {
    1.0 / err.sqrt().sqrt()
}

/// Column C of the LU factorization with partial pivoting of an M x M array (rows below
/// the pivot eliminated, the row swap recorded in `perm`, the pivot's reciprocal, which the
/// elimination needs anyway, in `inv_pivot` for the solves); false at a zero or non-finite
/// pivot. C is a constant so that the pivot search and the updates have fixed lengths and
/// unroll (as loops of run-time length they were half of the LU's instructions: 66 M of the
/// unscaled triangle's run, now 30 M). Nothing for C >= M.
#[inline(always)]
fn eliminate<const M: usize, const C: usize>(
    lu: &mut [[f64; M]; M],
    perm: &mut [usize; M],
    inv_pivot: &mut [f64; M],
) -> bool {
    if C >= M {
        return true;
    }
    let c = C;
    // The largest magnitude so far is kept, not reloaded through its row index: each
    // comparison then waits for a compare, not for a load whose address the last one chose.
    let (mut p, mut largest) = (c, lu[c][c].abs());
    for a in c + 1..M {
        let v = lu[a][c].abs();
        if v > largest {
            (p, largest) = (a, v);
        }
    }
    if largest == 0.0 || !largest.is_finite() {
        return false;
    }
    lu.swap(c, p);
    perm.swap(c, p);
    let inv = 1.0 / lu[c][c];
    inv_pivot[c] = inv;
    for a in c + 1..M {
        let l = lu[a][c] * inv;
        lu[a][c] = l;
        for b in c + 1..M {
            lu[a][b] -= l * lu[c][b];
        }
    }
    true
}

/// W = I / (gamma h) - J factored for the RODAS4 stages. Only the read states need an LU:
/// their block W_RR couples them; a state nobody reads has a zero column in J, so its
/// component follows from the others, x_u = gamma h (b_u + J_uR x_R). For the ideal drive
/// that is 3 of the 8 states, for a force drive on two LuGre contacts 5.
#[derive(Debug, Clone)]
struct Factored {
    /// LU factors of W_RR in place (unit lower triangle below the diagonal), rows permuted.
    lu: [State; N],
    /// Row permutation of partial pivoting composed with the read states: row a of `lu` is
    /// the equation of state `src[a]` (one lookup a row in each solve instead of two).
    src: [usize; N],
    /// 1 / U's diagonal: the back substitution multiplies (a chain of five divisions, at
    /// ~13 cycles each, was the latency of every RODAS4 stage's solve).
    inv_pivot: [f64; N],
    /// gamma h [s].
    gh: f64,
}

impl Factored {
    fn zero() -> Factored {
        Factored {
            lu: [[0.0; N]; N],
            src: [0; N],
            inv_pivot: [0.0; N],
            gh: 0.0,
        }
    }

    #[cfg(test)]
    fn new(lin: &Linearization, h: f64) -> Option<Factored> {
        let mut w = Factored::zero();
        w.refactor(lin, h).then_some(w)
    }

    /// Factors W for a step of length `h` [s] in place; false when W_RR is singular (a zero
    /// pivot).
    fn refactor(&mut self, lin: &Linearization, h: f64) -> bool {
        self.gh = R_GAMMA * h;
        match lin.n_read {
            0 => true,
            1 => self.factor::<1>(lin),
            2 => self.factor::<2>(lin),
            3 => self.factor::<3>(lin),
            4 => self.factor::<4>(lin),
            5 => self.factor::<5>(lin),
            6 => self.factor::<6>(lin),
            7 => self.factor::<7>(lin),
            _ => self.factor::<N>(lin),
        }
    }

    /// LU factors with partial pivoting of W_RR = I / gh - J_RR (the leading M x M block
    /// of `lin.jrr`) into `self`; false at a zero pivot. Worked on an M x M array: rows of
    /// length M swap and eliminate, not of length 8.
    fn factor<const M: usize>(&mut self, lin: &Linearization) -> bool {
        let inv_gh = 1.0 / self.gh;
        let mut lu = [[0.0; M]; M];
        for a in 0..M {
            for b in 0..M {
                lu[a][b] = -lin.jrr[a][b];
            }
            lu[a][a] += inv_gh;
        }
        let mut perm = [0; M];
        for (a, p) in perm.iter_mut().enumerate() {
            *p = a;
        }
        let mut inv = [0.0; M];
        let pivots = eliminate::<M, 0>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 1>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 2>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 3>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 4>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 5>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 6>(&mut lu, &mut perm, &mut inv)
            && eliminate::<M, 7>(&mut lu, &mut perm, &mut inv);
        if !pivots {
            return false;
        }
        for a in 0..M {
            self.lu[a][..M].copy_from_slice(&lu[a]);
            self.src[a] = lin.read[perm[a]];
        }
        self.inv_pivot[..M].copy_from_slice(&inv);
        true
    }

    /// x with W x = b.
    fn solve(&self, lin: &Linearization, b: &State) -> State {
        match lin.n_read {
            0 => self.solve_of::<0>(lin, b),
            1 => self.solve_of::<1>(lin, b),
            2 => self.solve_of::<2>(lin, b),
            3 => self.solve_of::<3>(lin, b),
            4 => self.solve_of::<4>(lin, b),
            5 => self.solve_of::<5>(lin, b),
            6 => self.solve_of::<6>(lin, b),
            7 => self.solve_of::<7>(lin, b),
            _ => self.solve_of::<N>(lin, b),
        }
    }

    /// [`Factored::solve`] with M = `lin.n_read` read states.
    fn solve_of<const M: usize>(&self, lin: &Linearization, b: &State) -> State {
        let r = &lin.read;
        let mut z = [0.0; M];
        for a in 0..M {
            let mut acc = b[self.src[a]];
            for c in 0..a {
                acc -= self.lu[a][c] * z[c];
            }
            z[a] = acc;
        }
        // Each sum takes its terms in the order the unknowns become known, the newest last
        // (here from the bottom row up), so that a row waits for one product after the row
        // before it, not for a chain of all of them: the back substitution's latency is
        // then linear in M instead of quadratic.
        for a in (0..M).rev() {
            let mut acc = z[a];
            for c in (a + 1..M).rev() {
                acc -= self.lu[a][c] * z[c];
            }
            z[a] = acc * self.inv_pivot[a];
        }
        let mut x = [0.0; N];
        for a in 0..M {
            x[r[a]] = z[a];
        }
        for c in 0..N - M {
            let u = lin.unread[c];
            let mut acc = b[u];
            for a in (0..M).rev() {
                acc += lin.jur[c][a] * z[a];
            }
            x[u] = self.gh * acc;
        }
        x
    }
}

/// df/dy and df/dt at (t, y) into `lin`, and the evaluations spent: exact from one
/// evaluation in jets where the right-hand side offers it ([`linearize_in_jets`]), else by
/// forward differences (increments as in Hairer's codes: sqrt(eps max(1e-5, |x|))), one
/// evaluation for f(t, y) unless `f0` is it (the previous step's evaluation at its end) plus
/// one per argument the right-hand side reads. The other columns are exactly zero.
fn linearize(ode: &impl Ode, t: f64, y: &State, f0: Option<State>, lin: &mut Linearization) -> u64 {
    let time = set_reads(ode, lin);
    if linearize_in_jets(ode, t, y, f0, time, lin).is_some() {
        return 1;
    }
    differences(ode, t, y, f0, time, lin)
}

/// [`linearize`] where f(t, y) is not at hand, with the guards at (t, y): (evaluations,
/// guards). The jets' value parts give both; else one plain evaluation does.
fn linearize_with_guards(
    ode: &impl Ode,
    t: f64,
    y: &State,
    lin: &mut Linearization,
) -> (u64, Guards) {
    let time = set_reads(ode, lin);
    if let Some(g) = linearize_in_jets(ode, t, y, None, time, lin) {
        return (1, g);
    }
    let (f0, g) = ode.rhs_guards(t, y);
    (1 + differences(ode, t, y, Some(f0), time, lin), g)
}

/// The read and unread states of `lin` from `ode.reads()`; whether the time is read.
fn set_reads(ode: &impl Ode, lin: &mut Linearization) -> bool {
    let reads = ode.reads();
    let (mut n_read, mut n_unread) = (0, 0);
    for j in 0..N {
        if reads.states[j] {
            lin.read[n_read] = j;
            n_read += 1;
        } else {
            lin.unread[n_unread] = j;
            n_unread += 1;
        }
    }
    lin.n_read = n_read;
    reads.time
}

/// [`linearize`] by forward differences (`lin`'s reads set): the evaluations spent.
fn differences(
    ode: &impl Ode,
    t: f64,
    y: &State,
    f0: Option<State>,
    time: bool,
    lin: &mut Linearization,
) -> u64 {
    let n_read = lin.n_read;
    let mut evaluations = 0;
    lin.f0 = match f0 {
        Some(f0) => f0,
        None => {
            evaluations += 1;
            ode.rhs(t, y)
        }
    };
    let f0 = &lin.f0;
    // Column b of df/dy: row a of `jrr` is the read state read[a], row c of `jur` unread[c].
    for b in 0..n_read {
        let j = lin.read[b];
        evaluations += 1;
        let d = (EPS * y[j].abs().max(1e-5)).sqrt();
        let mut yp = *y;
        yp[j] += d;
        let d = yp[j] - y[j];
        let fp = ode.rhs(t, &yp);
        for a in 0..n_read {
            let i = lin.read[a];
            lin.jrr[a][b] = (fp[i] - f0[i]) / d;
        }
        for c in 0..N - n_read {
            let i = lin.unread[c];
            lin.jur[c][b] = (fp[i] - f0[i]) / d;
        }
    }
    lin.ft = [0.0; N];
    if time {
        evaluations += 1;
        let dt = (EPS * t.abs().max(1e-5)).sqrt();
        let tp = t + dt;
        let fp = ode.rhs(tp, y);
        for i in 0..N {
            lin.ft[i] = (fp[i] - f0[i]) / (tp - t);
        }
    }
    evaluations
}

/// [`linearize`] from one evaluation in jets (the read states' and the time's columns,
/// exact) when the right-hand side offers it and reads at most [`JET`] arguments: the
/// guards at (t, y), or `None` for the differences. `lin`'s read and unread states are set.
fn linearize_in_jets(
    ode: &impl Ode,
    t: f64,
    y: &State,
    f0: Option<State>,
    time: bool,
    lin: &mut Linearization,
) -> Option<Guards> {
    // As many directions as arguments: a jet's cost grows with its length.
    match lin.n_read + usize::from(time) {
        0 | 1 => jets::<1>(ode, t, y, f0, time, lin),
        2 => jets::<2>(ode, t, y, f0, time, lin),
        3 => jets::<3>(ode, t, y, f0, time, lin),
        4 => jets::<4>(ode, t, y, f0, time, lin),
        5 => jets::<5>(ode, t, y, f0, time, lin),
        JET => jets::<JET>(ode, t, y, f0, time, lin),
        _ => None,
    }
}

/// [`linearize_in_jets`] in jets of K directions (K >= the read states plus the time).
fn jets<const K: usize>(
    ode: &impl Ode,
    t: f64,
    y: &State,
    f0: Option<State>,
    time: bool,
    lin: &mut Linearization,
) -> Option<Guards> {
    let n_read = lin.n_read;
    let tj = if time {
        Jet::variable(t, n_read)
    } else {
        Jet::c(t)
    };
    let mut yj = y.map(Jet::<K>::c);
    for (b, &j) in lin.read[..n_read].iter().enumerate() {
        yj[j] = Jet::variable(y[j], b);
    }
    let mut fj = [Jet::<K>::c(0.0); N];
    let g = ode.rhs_jet(tj, &yj, &mut fj)?;
    // The value parts are the plain evaluation, bit for bit: the given f0 is the same.
    lin.f0 = f0.unwrap_or_else(|| fj.map(|x| x.re));
    // Rows of K entries (a fixed length: moves, not calls of memcpy); the entries from
    // `n_read` on are beyond the block that anything reads.
    for a in 0..n_read {
        lin.jrr[a][..K].copy_from_slice(&fj[lin.read[a]].du);
    }
    for c in 0..N - n_read {
        lin.jur[c][..K].copy_from_slice(&fj[lin.unread[c]].du);
    }
    for i in 0..N {
        lin.ft[i] = if time { fj[i].du[n_read] } else { 0.0 };
    }
    Some(g)
}

impl Linearization {
    fn zero() -> Linearization {
        Linearization {
            f0: [0.0; N],
            ft: [0.0; N],
            read: [0; N],
            n_read: 0,
            unread: [0; N],
            jrr: [[0.0; N]; N],
            jur: [[0.0; N]; N],
        }
    }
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
    w: &mut Factored,
    h: f64,
    k: &mut [State; 6],
) -> Option<State> {
    if !w.refactor(lin, h) {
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
fn rodas4_stage<const S: usize>(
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
fn stage_argument<const S: usize, const LEN: usize>(y: &State, k: &[State; 6]) -> State {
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
fn rodas4_error(y: &State, y1: &State, k6: &State, rtol: f64, atol: f64) -> f64 {
    let mut sum = 0.0;
    for i in 0..N_CONTROLLED {
        let sc = atol + rtol * y[i].abs().max(y1[i].abs());
        sum += (k6[i] / sc) * (k6[i] / sc);
    }
    (sum / N_CONTROLLED as f64).sqrt()
}

fn axpy(y: &State, h: f64, k: &State) -> State {
    let mut out = *y;
    for i in 0..N {
        out[i] = y[i] + h * k[i];
    }
    out
}

fn check_finite(t: f64, y: &State, y1: &State) -> Result<()> {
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
mod tests {
    use super::*;

    /// Uniform numbers in [-1, 1) from an xorshift generator: fixed test data, no dependency.
    fn uniform(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        }
    }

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

    /// The block solve over the read states equals a dense LU solve of the whole 8 x 8
    /// W = I / (gamma h) - J (nalgebra, an independent computation), for every count of read
    /// states, with the unread columns of J zero as `linearize` leaves them.
    #[test]
    fn the_block_solve_equals_a_dense_solve_of_w() {
        let h = 1e-3;
        let mut next = uniform(0x2545_f491_4f6c_dd1d);
        for n_read in 0..=N {
            // Read states: every other index first, so that the read set is not a prefix.
            let order = [1, 3, 5, 7, 0, 2, 4, 6];
            let mut read = [0; N];
            let mut unread = [0; N];
            let mut is_read = [false; N];
            for &i in &order[..n_read] {
                is_read[i] = true;
            }
            let (mut a, mut b) = (0, 0);
            for i in 0..N {
                if is_read[i] {
                    read[a] = i;
                    a += 1;
                } else {
                    unread[b] = i;
                    b += 1;
                }
            }
            let mut jy = [[0.0; N]; N];
            for row in &mut jy {
                for (j, v) in row.iter_mut().enumerate() {
                    if is_read[j] {
                        // Stiff and non-symmetric, as a sliding LuGre contact is.
                        *v = 1e4 * next();
                    }
                }
            }
            let (mut jrr, mut jur) = ([[0.0; N]; N], [[0.0; N]; N]);
            for (ra, &i) in read[..n_read].iter().enumerate() {
                for (rb, &j) in read[..n_read].iter().enumerate() {
                    jrr[ra][rb] = jy[i][j];
                }
            }
            for (c, &u) in unread[..N - n_read].iter().enumerate() {
                for (rb, &j) in read[..n_read].iter().enumerate() {
                    jur[c][rb] = jy[u][j];
                }
            }
            let lin = Linearization {
                f0: [0.0; N],
                ft: [0.0; N],
                read,
                n_read,
                unread,
                jrr,
                jur,
            };
            let rhs: State = std::array::from_fn(|_| next());
            let x = Factored::new(&lin, h).unwrap().solve(&lin, &rhs);
            let w = nalgebra::SMatrix::<f64, N, N>::from_fn(|i, j| {
                f64::from(u8::from(i == j)) / (R_GAMMA * h) - jy[i][j]
            });
            let dense = w.lu().solve(&nalgebra::SVector::from(rhs)).unwrap();
            for i in 0..N {
                let scale = dense[i].abs().max(1e-300);
                assert!(
                    (x[i] - dense[i]).abs() <= 1e-10 * scale.max(dense.amax()),
                    "{n_read} read states, component {i}: {} vs {}",
                    x[i],
                    dense[i]
                );
            }
        }
    }
}
