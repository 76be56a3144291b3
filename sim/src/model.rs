//! The capsubot as a hybrid system: Newton's law for the two bodies plus the discrete
//! contact modes that make Coulomb/Stribeck stick exactly and the end stops hard.
//!
//! Newton (errata; the thesis's (3.2) counts f_m twice):
//!   m v_m' =  F - f_i - q
//!   M v_M' = -F + f_i + q - f_g
//! F is the actuator force on the IM (its reaction acts on the shell), f_i the inner
//! friction on the IM (opposing v_r = v_m - v_M), f_g the ground friction on the shell, and q
//! the constraint force the IM exerts on the shell while the two are coupled (inner contact
//! stuck, or IM resting against an end stop). Adding the two lines, M v_M' + m v_m' = -f_g:
//! the actuator and the inner friction are internal.

use crate::friction::Law;
use crate::scalar::Scalar;
use crate::spec::Compensation;

/// Number of continuous states.
pub const N: usize = 8;
/// Continuous state: positions [m], velocities [m/s], bristle deflections [m], and two
/// quadratures of the actuator power [J].
pub type State = [f64; N];
/// Shell position x_M [m].
pub const XM: usize = 0;
/// Shell velocity v_M [m/s].
pub const VM: usize = 1;
/// IM position x_m [m].
pub const XI: usize = 2;
/// IM velocity v_m [m/s].
pub const VI: usize = 3;
/// Ground-contact LuGre bristle z_g [m].
pub const ZG: usize = 4;
/// Inner-contact LuGre bristle z_i [m].
pub const ZI: usize = 5;
/// Net actuator work, the integral of F v_r [J].
pub const WORK: usize = 6;
/// Absolute actuator work, the integral of |F v_r| [J].
pub const AWORK: usize = 7;
/// States that take part in error control (the quadratures do not).
pub const N_CONTROLLED: usize = 6;

/// Number of guard functions.
pub const NG: usize = 5;
/// Ground contact: sliding velocity (slide) or stick margin F_s - |f| (stick).
pub const G_GROUND: usize = 0;
/// Inner contact: relative velocity (slide) or stick margin (stick).
pub const G_INNER: usize = 1;
/// Front end stop: gap e - x_r (free) or contact force q (locked).
pub const G_FRONT: usize = 2;
/// Back end stop: gap e + x_r (free) or contact force -q (locked).
pub const G_BACK: usize = 3;
/// Actuator saturation margin.
pub const G_SAT: usize = 4;
/// Guard values; each is > 0 while the current mode is valid.
pub type Guards = [f64; NG];

/// Mode of one contact.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Contact {
    /// A law without stick mode (none, LuGre): the force is a function of the state.
    Smooth,
    /// Sliding velocity exactly zero; the force is a constraint force up to F_s.
    Stick,
    /// Sliding in direction +1 or -1.
    Slide(i8),
}

impl Contact {
    pub fn name(self) -> &'static str {
        match self {
            Contact::Smooth => "smooth",
            Contact::Stick => "stick",
            Contact::Slide(d) if d > 0 => "slide+",
            Contact::Slide(_) => "slide-",
        }
    }
}

/// The discrete state of the hybrid system.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Modes {
    pub ground: Contact,
    pub inner: Contact,
    /// 0 free, +1 IM locked against the front stop, -1 against the back stop.
    pub stop: i8,
    /// 0 unsaturated, +1/-1 actuator force at +/- max_force.
    pub sat: i8,
}

/// How the IM is driven.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Drive {
    /// The IM's absolute acceleration is the desired one (an ideal acceleration source);
    /// F = m a_d + f_i is what the actuator has to deliver for that.
    Ideal,
    /// Force-controlled: F = m tau + beta, tau = a_d - k1 e' - k2 e (feedback) or a_d.
    Force {
        feedback: bool,
        k1: f64,
        k2: f64,
        compensation: Compensation,
    },
}

/// Desired IM trajectory and nominal shell trajectory over one interval of constant
/// accelerations, starting at `t0` [s].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Input {
    pub t0: f64,
    /// Desired IM position [m], velocity [m/s] at t0 and acceleration [m/s^2].
    pub x: f64,
    pub v: f64,
    pub a: f64,
    /// Nominal shell position [m], velocity [m/s] at t0 and acceleration [m/s^2].
    pub shell_x: f64,
    pub shell_v: f64,
    pub shell_a: f64,
    /// Sign of the desired relative velocity over the interval (feed-forward compensation).
    pub ff_dir: f64,
    /// The force [N] a sampled controller holds over this piece (before saturation);
    /// `None`: a force drive evaluates its law continuously.
    pub held: Option<f64>,
}

impl Input {
    /// Desired IM (position, velocity, acceleration) at t.
    pub fn inner(&self, t: f64) -> (f64, f64, f64) {
        self.inner_at(t)
    }

    /// [`Input::inner`] over any [`Scalar`] time.
    fn inner_at<T: Scalar>(&self, t: T) -> (T, T, T) {
        let s = t - T::c(self.t0);
        (
            T::c(self.x) + s * self.v + s * (0.5 * self.a) * s,
            T::c(self.v) + s * self.a,
            T::c(self.a),
        )
    }

    /// Nominal shell (position, velocity) at t.
    pub fn shell(&self, t: f64) -> (f64, f64) {
        self.shell_at(t)
    }

    /// [`Input::shell`] over any [`Scalar`] time.
    fn shell_at<T: Scalar>(&self, t: T) -> (T, T) {
        let s = t - T::c(self.t0);
        (
            T::c(self.shell_x) + s * self.shell_v + s * (0.5 * self.shell_a) * s,
            T::c(self.shell_v) + s * self.shell_a,
        )
    }
}

/// The outcome of re-deciding the modes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resolution {
    pub modes: Modes,
    /// Relative impact speed [m/s] when an end stop was hit.
    pub impact: Option<f64>,
    /// Force imbalance [N] of the chosen modes: 0 when they are consistent.
    pub violation: f64,
}

/// Everything the dynamics compute at one point, beyond the derivative; over `f64`, or over
/// jets for the Jacobian.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eval<T = f64> {
    /// Shell and IM accelerations [m/s^2].
    pub a_shell: T,
    pub a_inner: T,
    /// Actuator force after saturation [N], and before it.
    pub force: T,
    pub raw_force: T,
    /// Ground friction on the shell [N] (the required force when stuck).
    pub f_ground: T,
    /// Inner friction on the IM [N] (its known part when coupled).
    pub f_inner: T,
    /// Constraint force of the IM on the shell while coupled [N].
    pub q: T,
    pub zg_dot: T,
    pub zi_dot: T,
}

impl<T: Scalar> Eval<T> {
    /// The value parts (of an evaluation in jets: the plain evaluation, bit for bit).
    pub fn values(&self) -> Eval {
        Eval {
            a_shell: self.a_shell.value(),
            a_inner: self.a_inner.value(),
            force: self.force.value(),
            raw_force: self.raw_force.value(),
            f_ground: self.f_ground.value(),
            f_inner: self.f_inner.value(),
            q: self.q.value(),
            zg_dot: self.zg_dot.value(),
            zi_dot: self.zi_dot.value(),
        }
    }
}

/// The arguments a right-hand side depends on (see [`Plant::reads`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reads {
    /// `states[i]`: the derivative may change with state i.
    pub states: [bool; N],
    /// The derivative may change with the time.
    pub time: bool,
}

impl Reads {
    /// Every argument (when nothing better is known).
    pub const ALL: Reads = Reads {
        states: [true; N],
        time: true,
    };
}

/// The plant with its friction laws and drive, ready to integrate.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    /// Shell mass M [kg].
    pub shell_mass: f64,
    /// IM mass m [kg].
    pub inner_mass: f64,
    /// End stop e [m].
    pub end_stop: f64,
    pub ground: Law,
    pub inner: Law,
    pub drive: Drive,
    /// Actuator force limit [N] (force drives only).
    pub max_force: f64,
}

/// Tolerance [N] under which a force-balance violation counts as rounding.
const FORCE_TOL: f64 = 1e-12;

fn sign(x: f64) -> i8 {
    if x > 0.0 {
        1
    } else if x < 0.0 {
        -1
    } else {
        0
    }
}

impl Plant {
    /// Friction parts that are functions of the state for these modes:
    /// (f_g, z_g', f_i, z_i'). Stuck contacts contribute 0 (their force is a constraint).
    #[inline(always)]
    fn state_frictions<T: Scalar>(&self, y: &[T; N], modes: &Modes) -> (T, T, T, T) {
        let vr = y[VI] - y[VM];
        let zero = T::c(0.0);
        // lugre_with / sliding with |v| as `lugre` / `sliding_force` compute it.
        let (fg, zg) = match modes.ground {
            Contact::Smooth => self.ground.lugre_with(y[VM], y[VM].abs(), y[ZG]),
            Contact::Slide(d) => (
                self.ground.sliding(y[VM], y[VM].abs(), T::c(f64::from(d))),
                zero,
            ),
            Contact::Stick => (zero, zero),
        };
        let (fi, zi) = match modes.inner {
            Contact::Smooth => self.inner.lugre_with(vr, vr.abs(), y[ZI]),
            Contact::Slide(d) => (self.inner.sliding(vr, vr.abs(), T::c(f64::from(d))), zero),
            Contact::Stick => (zero, zero),
        };
        (fg, zg, fi, zi)
    }

    /// Unsaturated control force [N] of a force drive: the held command, or the law.
    fn control_force<T: Scalar>(&self, t: T, y: &[T; N], input: &Input, f_inner_model: T) -> T {
        match input.held {
            Some(f) => T::c(f),
            None => self.law(t, y[XI], y[VI], input, f_inner_model),
        }
    }

    /// The command [N] a sampled controller computes at t from its measured IM position
    /// `x` [m] and velocity `v` [m/s]; the model compensation reads the plant's state `y`
    /// (it is the model's own friction, in every case).
    pub fn command(&self, t: f64, y: &State, modes: &Modes, input: &Input, x: f64, v: f64) -> f64 {
        let (_, _, fi, _) = self.state_frictions(y, modes);
        self.law(t, x, v, input, fi)
    }

    /// The control law (4.21) at IM position `x` [m] and velocity `v` [m/s].
    fn law<T: Scalar>(&self, t: T, x: T, v: T, input: &Input, f_inner_model: T) -> T {
        let Drive::Force {
            feedback,
            k1,
            k2,
            compensation,
        } = self.drive
        else {
            return T::c(0.0);
        };
        let (xd, vd, ad) = input.inner_at(t);
        let beta = match compensation {
            Compensation::None => T::c(0.0),
            Compensation::Feedforward => {
                let (_, sv) = input.shell_at(t);
                feedforward_friction(&self.inner, vd - sv, input.ff_dir)
            }
            Compensation::Model => f_inner_model,
        };
        let tau = if feedback {
            ad - (v - vd) * k1 - (x - xd) * k2
        } else {
            ad
        };
        tau * self.inner_mass + beta
    }

    /// Accelerations and forces at (t, y) in the given modes.
    #[inline(always)]
    pub fn evaluate<T: Scalar>(&self, t: T, y: &[T; N], modes: &Modes, input: &Input) -> Eval<T> {
        let (mm, m) = (self.shell_mass, self.inner_mass);
        let zero = T::c(0.0);
        let (fg, zg_dot, fi, zi_dot) = self.state_frictions(y, modes);
        let ground_stuck = modes.ground == Contact::Stick;
        let mut ev = Eval {
            a_shell: zero,
            a_inner: zero,
            force: zero,
            raw_force: zero,
            f_ground: fg,
            f_inner: fi,
            q: zero,
            zg_dot,
            zi_dot,
        };
        match self.drive {
            Drive::Ideal => {
                let ad = T::c(input.a);
                ev.force = ad * m + fi;
                ev.raw_force = ev.force;
                if modes.stop == 0 {
                    // The inner friction cancels from the shell's equation: M a_M = -m a_d - f_g.
                    ev.a_inner = ad;
                    if ground_stuck {
                        ev.f_ground = ad * -m;
                    } else {
                        ev.a_shell = (ad * -m - fg) / mm;
                    }
                } else {
                    // Locked against a stop: the pair moves as one body under ground friction,
                    // and the stop carries what the drive pushes beyond that.
                    let a = if ground_stuck { zero } else { -fg / (mm + m) };
                    if ground_stuck {
                        ev.f_ground = zero;
                    }
                    ev.a_inner = a;
                    ev.a_shell = a;
                    ev.q = (ad - a) * m;
                }
            }
            Drive::Force { .. } => {
                ev.raw_force = self.control_force(t, y, input, fi);
                ev.force = match modes.sat {
                    0 => ev.raw_force,
                    s => T::c(f64::from(s) * self.max_force),
                };
                let coupled = modes.inner == Contact::Stick || modes.stop != 0;
                if !coupled {
                    ev.a_inner = (ev.force - fi) / m;
                    if ground_stuck {
                        ev.f_ground = -ev.force + fi;
                    } else {
                        ev.a_shell = (-ev.force + fi - fg) / mm;
                    }
                } else {
                    let a = if ground_stuck { zero } else { -fg / (mm + m) };
                    if ground_stuck {
                        ev.f_ground = zero;
                    }
                    ev.q = ev.force - fi - a * m;
                    ev.a_inner = a;
                    ev.a_shell = a;
                }
            }
        }
        ev
    }

    /// Time derivative of the state, and the evaluation it came from; over `f64`, or over
    /// jets for the exact Jacobian (the value parts are the `f64` evaluation, bit for bit).
    #[inline(always)]
    pub fn rhs<T: Scalar>(
        &self,
        t: T,
        y: &[T; N],
        modes: &Modes,
        input: &Input,
    ) -> ([T; N], Eval<T>) {
        let ev = self.evaluate(t, y, modes, input);
        let power = ev.force * (y[VI] - y[VM]);
        let dy = [
            y[VM],
            ev.a_shell,
            y[VI],
            ev.a_inner,
            ev.zg_dot,
            ev.zi_dot,
            power,
            power.abs(),
        ];
        (dy, ev)
    }

    /// The IM's acceleration [m/s^2] when these modes prescribe it: an ideal drive away from
    /// the end stops (`evaluate`'s a_inner = a_d; against a stop the IM moves with the
    /// shell).
    pub fn prescribed_acceleration(&self, modes: &Modes, input: &Input) -> Option<f64> {
        (self.drive == Drive::Ideal && modes.stop == 0).then_some(input.a)
    }

    /// Which states [`Plant::rhs`] reads in these modes, and whether it reads the time: a
    /// Jacobian needs only these columns, the others are exactly zero. Nothing reads x_M or
    /// the work quadratures; a bristle only while its contact is LuGre; x_m and t only a
    /// force drive's control law.
    pub fn reads(&self, modes: &Modes) -> Reads {
        let mut states = [false; N];
        states[VM] = true;
        states[VI] = true;
        states[ZG] = modes.ground == Contact::Smooth && self.ground.is_lugre();
        states[ZI] = modes.inner == Contact::Smooth && self.inner.is_lugre();
        let force = matches!(self.drive, Drive::Force { .. });
        states[XI] = matches!(self.drive, Drive::Force { feedback: true, .. });
        Reads {
            states,
            time: force,
        }
    }

    /// Guard functions: each stays > 0 while `modes` is valid; a crossing to <= 0 is an event.
    pub fn guards(&self, t: f64, y: &State, modes: &Modes, input: &Input) -> Guards {
        let ev = self.evaluate(t, y, modes, input);
        self.guards_of(&ev, y, modes)
    }

    /// The guards at a point whose evaluation `ev` is at hand (from the derivative there).
    pub fn guards_of(&self, ev: &Eval, y: &State, modes: &Modes) -> Guards {
        let mut g = [f64::INFINITY; NG];
        let vr = y[VI] - y[VM];
        let xr = y[XI] - y[XM];
        match modes.ground {
            Contact::Slide(d) => g[G_GROUND] = f64::from(d) * y[VM],
            Contact::Stick => g[G_GROUND] = self.ground.static_level() - ev.f_ground.abs(),
            Contact::Smooth => {}
        }
        let force_drive = matches!(self.drive, Drive::Force { .. });
        match modes.inner {
            Contact::Slide(d) => g[G_INNER] = f64::from(d) * vr,
            Contact::Stick if force_drive && modes.stop == 0 => {
                g[G_INNER] = self.inner.static_level() - ev.q.abs()
            }
            _ => {}
        }
        match modes.stop {
            0 => {
                g[G_FRONT] = self.end_stop - xr;
                g[G_BACK] = self.end_stop + xr;
            }
            1 => g[G_FRONT] = ev.q,
            _ => g[G_BACK] = -ev.q,
        }
        if force_drive {
            g[G_SAT] = match modes.sat {
                0 => self.max_force - ev.raw_force.abs(),
                1 => ev.raw_force - self.max_force,
                _ => -self.max_force - ev.raw_force,
            };
        }
        g
    }

    /// Modes at the start of the run: at rest every stick contact sticks if it can.
    pub fn initial_modes(&self, t: f64, y: &mut State, input: &Input) -> Modes {
        let start = Modes {
            ground: if self.ground.has_stick() {
                Contact::Stick
            } else {
                Contact::Smooth
            },
            inner: if self.inner.has_stick() {
                Contact::Stick
            } else {
                Contact::Smooth
            },
            stop: 0,
            sat: 0,
        };
        self.resolve(t, y, start, input, None).modes
    }

    /// Re-decides the modes after an event (`trigger` = the guard that fired) or an input
    /// change (`None`). Applies the impact map when an end stop is reached. Returns the new
    /// modes and the relative impact speed [m/s] if there was an impact.
    ///
    /// Candidate modes are tried in order of preference (locked before free, stick before
    /// slide) and the first one whose force balance is consistent wins; for two contacts and
    /// one stop this small enumeration is an exact solution of the 1D complementarity problem.
    pub fn resolve(
        &self,
        t: f64,
        y: &mut State,
        old: Modes,
        input: &Input,
        trigger: Option<usize>,
    ) -> Resolution {
        let (mm, m) = (self.shell_mass, self.inner_mass);
        let force_drive = matches!(self.drive, Drive::Force { .. });
        let mut impact = None;
        let mut stop_side = 0i8;
        let stop_c: &[i8] = match trigger {
            Some(j @ (G_FRONT | G_BACK)) if old.stop == 0 => {
                let side = if j == G_FRONT { 1 } else { -1 };
                impact = Some(y[VI] - y[VM]);
                let v = (m * y[VI] + mm * y[VM]) / (m + mm);
                y[VI] = v;
                y[VM] = v;
                y[XI] = y[XM] + f64::from(side) * self.end_stop;
                stop_side = side;
                if side == 1 { &[1, 0] } else { &[-1, 0] }
            }
            Some(G_FRONT | G_BACK) => {
                stop_side = old.stop;
                &[0]
            }
            _ => match old.stop {
                1 => &[1],
                -1 => &[-1],
                _ => &[0],
            },
        };

        let mut ground_c: Vec<Contact> = Vec::with_capacity(3);
        let mut ground_zero = false;
        if self.ground.has_stick() {
            if trigger == Some(G_GROUND) && matches!(old.ground, Contact::Slide(_)) {
                // Coupled bodies (locked against a stop, or a stuck inner contact under a
                // force drive) share one velocity: both come to rest, or the inner contact
                // would look like it slides and no candidate below could hold the stop.
                let coupled = old.stop != 0 || (force_drive && old.inner == Contact::Stick);
                if coupled {
                    y[VI] = 0.0;
                }
                y[VM] = 0.0;
            }
            if y[VM] == 0.0 {
                ground_zero = true;
                if !(trigger == Some(G_GROUND) && old.ground == Contact::Stick) {
                    ground_c.push(Contact::Stick);
                }
                ground_c.extend([Contact::Slide(1), Contact::Slide(-1)]);
            } else {
                ground_c.push(Contact::Slide(sign(y[VM])));
            }
        } else {
            ground_c.push(Contact::Smooth);
        }

        let mut inner_c: Vec<Contact> = Vec::with_capacity(3);
        let mut inner_zero = false;
        if self.inner.has_stick() {
            let crossed = trigger == Some(G_INNER) && matches!(old.inner, Contact::Slide(_));
            if crossed && force_drive {
                y[VI] = y[VM];
            }
            if crossed || y[VI] - y[VM] == 0.0 {
                inner_zero = true;
                if !(trigger == Some(G_INNER) && old.inner == Contact::Stick) {
                    inner_c.push(Contact::Stick);
                }
                inner_c.extend([Contact::Slide(1), Contact::Slide(-1)]);
            } else {
                inner_c.push(Contact::Slide(sign(y[VI] - y[VM])));
            }
        } else {
            inner_c.push(Contact::Smooth);
        }

        let sat_fixed = if trigger == Some(G_SAT) {
            let raw = self.evaluate(t, y, &old, input).raw_force;
            Some(if old.sat == 0 { sign(raw) } else { 0 })
        } else {
            None
        };

        let mut best: Option<(f64, Modes)> = None;
        for &stop in stop_c {
            for &ground in &ground_c {
                for &inner in &inner_c {
                    if stop != 0 && self.inner.has_stick() && inner != Contact::Stick {
                        continue;
                    }
                    let mut modes = Modes {
                        ground,
                        inner,
                        stop,
                        sat: sat_fixed.unwrap_or(0),
                    };
                    let mut ev = self.evaluate(t, y, &modes, input);
                    if force_drive && sat_fixed.is_none() && ev.raw_force.abs() > self.max_force {
                        modes.sat = sign(ev.raw_force);
                        ev = self.evaluate(t, y, &modes, input);
                    }
                    let viol = self.violation(&modes, &ev, ground_zero, inner_zero, stop_side);
                    if viol <= FORCE_TOL {
                        return Resolution {
                            modes,
                            impact,
                            violation: 0.0,
                        };
                    }
                    if best.is_none_or(|(b, _)| viol < b) {
                        best = Some((viol, modes));
                    }
                }
            }
        }
        // No candidate balances exactly (rounding at a degenerate instant): take the closest
        // and report by how much, so the runner can warn.
        match best {
            Some((violation, modes)) => Resolution {
                modes,
                impact,
                violation,
            },
            None => Resolution {
                modes: old,
                impact,
                violation: f64::INFINITY,
            },
        }
    }

    /// How far [N] a candidate's force balance is from consistent (0 = consistent).
    fn violation(
        &self,
        modes: &Modes,
        ev: &Eval,
        ground_zero: bool,
        inner_zero: bool,
        stop_side: i8,
    ) -> f64 {
        let (mm, m) = (self.shell_mass, self.inner_mass);
        let force_drive = matches!(self.drive, Drive::Force { .. });
        let a_rel = ev.a_inner - ev.a_shell;
        let mut v = 0.0;
        match modes.ground {
            Contact::Stick => {
                v += (ev.f_ground.abs() - self.ground.static_level() * (1.0 + 1e-12)).max(0.0)
            }
            Contact::Slide(d) if ground_zero => v += (-f64::from(d) * ev.a_shell * mm).max(0.0),
            _ => {}
        }
        if modes.stop == 0 {
            match modes.inner {
                Contact::Stick if force_drive => {
                    v += (ev.q.abs() - self.inner.static_level() * (1.0 + 1e-12)).max(0.0)
                }
                Contact::Stick => v += (a_rel * m).abs(),
                Contact::Slide(d) if inner_zero => v += (-f64::from(d) * a_rel * m).max(0.0),
                _ => {}
            }
            if stop_side != 0 {
                v += (f64::from(stop_side) * a_rel * m).max(0.0);
            }
        } else {
            v += (-f64::from(modes.stop) * ev.q).max(0.0);
        }
        v
    }
}

/// Friction the feed-forward compensation (4.18) expects at desired relative velocity v
/// [m/s] moving in direction `dir`: the contact's steady-state force.
pub fn feedforward_friction<T: Scalar>(law: &Law, v: T, dir: f64) -> T {
    if dir == 0.0 {
        return T::c(0.0);
    }
    match *law {
        Law::None => T::c(0.0),
        Law::Coulomb { .. } | Law::Stribeck { .. } => law.sliding(v, v.abs(), T::c(dir)),
        Law::Lugre { s2, .. } => law.lugre_g(v) * dir + v * s2,
    }
}
