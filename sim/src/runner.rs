//! Runs the hybrid system through cycles, holds and constant-acceleration intervals: the
//! integrator driven piece by piece between breakpoints and events, the modes re-decided at
//! each, the samples and records kept by a [`Recorder`]. Below the profile database and the
//! planner (which call it, the database to simulate one cycle a row) and free of clocks and
//! I/O, so the same normalized spec gives the same bytes on any machine and thread count
//! (its transcendental functions come from `crate::math`, the same on every target).

use std::ops::ControlFlow;

use crate::error::{Result, SimError};
use crate::friction::Law;
use crate::integrate::{Advance, Grid, Integrator, Method as IntegratorMethod, Ode};
use crate::linear::{self, ForceTrace};
use crate::model::{self, Contact, Drive, Guards, Input, Modes, Plant, State};
use crate::profile::{self, DesignPlant};
use crate::result::{
    CycleRecord, EventRecord, FinalState, InnerTracking, SegmentRecord, Series, SimResult, Summary,
    Tracking,
};
use crate::scalar::Jet;
use crate::sensors::{self, Due, Sampler, Sensor};
use crate::spec::{ControlLaw, DesignKind, FrictionSpec, InputKind, JobSpec, Method, ProfileKind};

/// Progress of a running job, reported at every output sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Simulated time [s] and total [s].
    pub t: f64,
    pub duration: f64,
    /// t / duration.
    pub fraction: f64,
    /// Planner segment (path jobs).
    pub segment: Option<usize>,
    /// x_M - x_d at t [m] (path jobs).
    pub tracking_error: Option<f64>,
    /// Integration steps so far.
    pub steps: u64,
    /// Output samples stored so far.
    pub samples: u64,
    /// Cycle, segment and event records stored so far.
    pub records: u64,
}

/// Receives progress; `Break` cancels the run. `()` is the no-op observer.
pub trait Observer {
    fn on_progress(&mut self, _p: &Progress) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }
    /// False when `on_progress` does nothing: the run then builds no [`Progress`] (at every
    /// output sample, a simulated database row's and a benchmark's runs spent ~1 % of their
    /// instructions on it).
    fn observes(&self) -> bool {
        true
    }

    /// Called every [`crate::integrate::POLL_STEPS`] integration steps with the steps the
    /// run has taken, between samples too (whatever `observes` says): `Break` cancels the
    /// run there. This is how a step budget or a cancel reaches a run whose samples are far
    /// apart; it must be cheap.
    fn on_steps(&mut self, _steps: u64) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }
}

impl Observer for () {
    fn observes(&self) -> bool {
        false
    }
}

/// Runs a normalized job without a path: its motion blocks' cycles, then a hold to
/// `duration` when it is given. The result's `spec_hash` is left empty (see [`Runner::finish`]).
pub(crate) fn run_motion(spec: &JobSpec, observer: &mut dyn Observer) -> Result<SimResult> {
    let mut r = Runner::new(spec, observer);
    if let Some(input) = &spec.input {
        // Each segment is one interval of constant desired inner-mass acceleration: the
        // ideal drive follows it; the open-loop force drive (no compensation) delivers
        // F = m a_d, so a force segment is a_d = F / m.
        let (rows, per_value) = match input.kind() {
            InputKind::InnerAcceleration(rows) => (rows, 1.0),
            InputKind::Force(rows) => (rows, 1.0 / spec.plant.inner_mass),
        };
        for &[t0, t1, value] in rows {
            if r.done() {
                break;
            }
            r.run_interval(t1 - t0, value * per_value, 0.0)?;
        }
        let t_end = r.t_end;
        r.run_hold(t_end)?;
        r.sample_due()?;
        return Ok(r.finish());
    }
    if let Some(blocks) = &spec.motion {
        for b in blocks {
            for _ in 0..b.cycles {
                if r.done() {
                    break;
                }
                r.run_cycle(
                    b.profile,
                    &b.accelerations,
                    b.design.unwrap_or(spec.planner.design),
                    None,
                )?;
            }
        }
        if spec.duration.is_none() {
            r.t_end = r.t;
        }
        let t_end = r.t_end;
        r.run_hold(t_end)?;
        r.sample_due()?;
    }
    Ok(r.finish())
}

/// Simulated time [s] a normalized job is expected to cover: the last waypoint, the
/// `duration`, or the sum of the motion blocks' nominal cycle times.
pub fn nominal_duration(spec: &JobSpec) -> f64 {
    if let Some(input) = &spec.input {
        return spec.duration.unwrap_or_else(|| input.end_time());
    }
    match (&spec.path, &spec.motion) {
        (Some(p), _) => p.end_time(),
        (None, Some(blocks)) => spec.duration.unwrap_or_else(|| {
            let dp =
                profile::design_plant(&spec.plant, &spec.friction.ground, Some(&spec.actuator));
            blocks
                .iter()
                .map(|b| {
                    let kind = b.design.unwrap_or(spec.planner.design);
                    profile::design(&dp, b.profile, &b.accelerations, kind, None).cycle_time
                        * f64::from(b.cycles)
                })
                .sum()
        }),
        (None, None) => 0.0,
    }
}

/// A lower bound of the integration steps a normalized job takes: RK4 stops at every output
/// sample and takes at least one step per dt; the adaptive methods at least one per max_step
/// (they fill the samples from their continuous extensions); all at least one per sample of a
/// sampled controller. Events and step-size control
/// only add steps. The server rejects jobs whose bound exceeds its limit.
pub fn estimate_min_steps(spec: &JobSpec) -> u64 {
    let i = &spec.integrator;
    let per_step = match i.method {
        Method::Rk4 => i.dt.min(i.output_dt),
        Method::Dopri5 | Method::Rodas4 | Method::Auto => i.max_step,
    };
    // A sampled controller stops the integrator at every sample as well.
    let per_step = spec
        .controller
        .sample_time
        .map_or(per_step, |t| per_step.min(t));
    let n = (nominal_duration(spec) / per_step).ceil();
    if n.is_finite() {
        n.clamp(0.0, u64::MAX as f64) as u64
    } else {
        u64::MAX
    }
}

/// Builds the integrable plant of a normalized job.
pub fn plant_of(spec: &JobSpec) -> Plant {
    let c = &spec.controller;
    let drive = match c.law {
        ControlLaw::Ideal => Drive::Ideal,
        ControlLaw::OpenLoop => Drive::Force {
            feedback: false,
            k1: 0.0,
            k2: 0.0,
            compensation: c.compensation,
        },
        ControlLaw::FeedbackLinearization => Drive::Force {
            feedback: true,
            k1: c.k1,
            k2: c.k2,
            compensation: c.compensation,
        },
    };
    Plant {
        shell_mass: spec.plant.capsule_mass,
        inner_mass: spec.plant.inner_mass,
        end_stop: spec.plant.end_stop(),
        ground: Law::new(&spec.friction.ground, spec.plant.ground_normal_load()),
        inner: Law::new(&spec.friction.inner, spec.plant.inner_normal_load()),
        drive,
        max_force: spec.actuator.max_force,
    }
}

/// The plant frozen in one mode with one input: what the integrator sees.
struct Phase<'a> {
    plant: &'a Plant,
    modes: Modes,
    input: Input,
}

impl Ode for Phase<'_> {
    #[inline(always)]
    fn rhs(&self, t: f64, y: &State) -> State {
        self.plant.rhs(t, y, &self.modes, &self.input).0
    }
    fn guards(&self, t: f64, y: &State) -> Guards {
        self.plant.guards(t, y, &self.modes, &self.input)
    }
    #[inline(always)]
    fn rhs_guards(&self, t: f64, y: &State) -> (State, Guards) {
        let (dy, ev) = self.plant.rhs(t, y, &self.modes, &self.input);
        (dy, self.plant.guards_of(&ev, y, &self.modes))
    }
    fn watch(&self, y: &State) -> f64 {
        y[model::VI] - y[model::VM]
    }
    fn prescribed_acceleration(&self) -> Option<f64> {
        self.plant.prescribed_acceleration(&self.modes, &self.input)
    }
    fn reads(&self) -> model::Reads {
        self.plant.reads(&self.modes)
    }
    fn rhs_jet<const K: usize>(
        &self,
        t: Jet<K>,
        y: &[Jet<K>; model::N],
        dy: &mut [Jet<K>; model::N],
    ) -> Option<Guards> {
        let ev;
        (*dy, ev) = self.plant.rhs(t, y, &self.modes, &self.input);
        Some(
            self.plant
                .guards_of(&ev.values(), &y.map(|x| x.re), &self.modes),
        )
    }
}

/// The state of a run: the hybrid system's continuous state and modes, the reference the
/// drive follows, the integrator, and the [`Recorder`] of what is kept. One cycle, hold or
/// interval at a time is driven by the methods below; path planning drives them from
/// `simulate`.
pub(crate) struct Runner<'a> {
    pub(crate) spec: &'a JobSpec,
    plant: Plant,
    dplant: DesignPlant,
    integ: Integrator,
    /// The output grid the integrator fills between stops (its buffer reused).
    grid: Grid,
    /// Time [s], continuous state and modes.
    pub(crate) t: f64,
    pub(crate) y: State,
    modes: Modes,
    /// The desired IM and nominal shell motion at `t`.
    reference: Reference,
    /// End of the run [s]; infinite while a motion job without `duration` runs its cycles.
    pub(crate) t_end: f64,
    /// Expected end [s], for progress fractions.
    t_nominal: f64,
    /// Planner segment being run (path jobs), for progress.
    pub(crate) segment: Option<usize>,
    /// IM end: -1 at x_r = -k, +1 at +k.
    pub(crate) side: f64,
    /// (time [s], count) of the mode switches at one instant, against chattering.
    switches_here: (f64, u32),
    /// The sampled controller (`controller.sample_time`), and the planner's capsule sensor.
    sampler: Option<Sampler>,
    capsule_sensor: Option<Sensor>,
    pub(crate) rec: Recorder,
    observer: &'a mut dyn Observer,
    /// `observer.observes()`, asked once.
    observing: bool,
}

/// Desired IM position [m] and velocity [m/s], nominal shell position [m] and velocity [m/s],
/// at the runner's current time.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Reference {
    x: f64,
    v: f64,
    shell_x: f64,
    shell_v: f64,
}

/// What a run keeps: the sampled series, the records of cycles, segments and events, the
/// warnings, and the running extremes and totals of the summary.
pub(crate) struct Recorder {
    /// Index of the next output sample (at `next_sample * output_dt`).
    next_sample: u64,
    series: Series,
    events: Vec<EventRecord>,
    pub(crate) warnings: Vec<String>,
    cycles: Vec<CycleRecord>,
    pub(crate) segments: Vec<SegmentRecord>,
    /// Extremes of x_r [m] and of |F| [N].
    xr_min: f64,
    xr_max: f64,
    peak_force: f64,
    /// Saturation: since when [s] (while saturated) and in all [s].
    sat_since: Option<f64>,
    sat_time: f64,
    impacts: u32,
    infeasible_cycles: u32,
    first_infeasible: Option<String>,
    /// Mode decisions that balanced only approximately, and the worst imbalance [N].
    inconsistent: u32,
    worst_violation: f64,
    /// The state at t = 0 and the actuator force history, kept for the linear model
    /// (jobs with `linear_comparison`).
    initial: State,
    trace: Option<ForceTrace>,
}

/// Most mode switches allowed at one instant before the run is declared chattering.
const MAX_SWITCHES_AT_ONCE: u32 = 64;

impl<'a> Runner<'a> {
    pub(crate) fn new(spec: &'a JobSpec, observer: &'a mut dyn Observer) -> Runner<'a> {
        let plant = plant_of(spec);
        let dplant =
            profile::design_plant(&spec.plant, &spec.friction.ground, Some(&spec.actuator));
        let k = spec.plant.half_stroke;
        let (side, (t_end, t_nominal)) = match (&spec.path, &spec.motion) {
            _ if spec.input.is_some() => {
                let end = nominal_duration(spec);
                (-1.0, (end, end))
            }
            (Some(p), _) => {
                let first =
                    p.position(spec.planner.segment_time.min(p.end_time())) - p.position(0.0);
                let side = if first < 0.0 { 1.0 } else { -1.0 };
                (side, (p.end_time(), p.end_time()))
            }
            (None, Some(blocks)) => {
                let end = spec.duration.unwrap_or(f64::INFINITY);
                (blocks[0].profile.start_end(), (end, nominal_duration(spec)))
            }
            (None, None) => (-1.0, (0.0, 0.0)),
        };
        let z0 = |f: &FrictionSpec| {
            if let FrictionSpec::Lugre { z0, .. } = f {
                *z0
            } else {
                0.0
            }
        };
        let mut y = [0.0; model::N];
        y[model::XI] = match &spec.input {
            Some(input) => input.relative_position.unwrap_or(-k),
            None => side * k,
        };
        y[model::ZG] = z0(&spec.friction.ground);
        y[model::ZI] = z0(&spec.friction.inner);
        let integ = Integrator::new(
            match spec.integrator.method {
                Method::Rk4 => IntegratorMethod::Rk4 {
                    dt: spec.integrator.dt,
                },
                Method::Dopri5 => IntegratorMethod::Dopri5 {
                    rtol: spec.integrator.rtol,
                    atol: spec.integrator.atol,
                    max_step: spec.integrator.max_step,
                },
                Method::Rodas4 => IntegratorMethod::Rodas4 {
                    rtol: spec.integrator.rtol,
                    atol: spec.integrator.atol,
                    max_step: spec.integrator.max_step,
                },
                Method::Auto => IntegratorMethod::Auto {
                    rtol: spec.integrator.rtol,
                    atol: spec.integrator.atol,
                    max_step: spec.integrator.max_step,
                },
            },
            spec.integrator.max_steps,
        );
        // The columns hold one sample per output time of the nominal run: reserved at once
        // (growing eleven vectors by doubling costs a tenth of a small job), at most 2^20.
        let samples = ((t_nominal / spec.integrator.output_dt).ceil() as usize)
            .saturating_add(2)
            .min(1 << 20);
        let column = || Vec::with_capacity(samples);
        let lugre = |f: &FrictionSpec| matches!(f, FrictionSpec::Lugre { .. });
        let series = Series {
            t: column(),
            capsule_position: column(),
            capsule_velocity: column(),
            capsule_acceleration: column(),
            inner_position: column(),
            inner_velocity: column(),
            inner_acceleration: column(),
            capsule_position_desired: column(),
            inner_position_desired: column(),
            force: column(),
            ground_bristle: lugre(&spec.friction.ground).then(column),
            inner_bristle: lugre(&spec.friction.inner).then(column),
            ..Series::default()
        };
        let seed = spec.sensors.as_ref().map_or(0, |s| s.seed);
        let sensor = |pick: fn(&crate::spec::SensorsSpec) -> Option<&crate::spec::SensorSpec>,
                      stream: u64| {
            spec.sensors
                .as_ref()
                .and_then(pick)
                .map(|s| Sensor::new(s, seed, stream))
        };
        let inner_sensor = sensor(|s| s.inner_position.as_ref(), sensors::INNER_STREAM);
        let measured = inner_sensor.is_some();
        let sampler = spec.controller.sample_time.map(|period| {
            Sampler::new(
                period,
                spec.controller.delay.unwrap_or(0.0),
                inner_sensor,
                y[model::XI],
            )
        });
        let capsule_sensor = sensor(|s| s.capsule_position.as_ref(), sensors::CAPSULE_STREAM);
        let series = Series {
            inner_position_measured: measured.then(column),
            ..series
        };
        let mut r = Runner {
            spec,
            dplant,
            sampler,
            capsule_sensor,
            integ,
            grid: Grid::default(),
            t: 0.0,
            reference: Reference {
                x: y[model::XI],
                v: 0.0,
                shell_x: 0.0,
                shell_v: 0.0,
            },
            t_end,
            t_nominal,
            segment: None,
            side,
            switches_here: (f64::NAN, 0),
            rec: Recorder {
                next_sample: 0,
                series,
                events: Vec::new(),
                warnings: Vec::new(),
                cycles: Vec::new(),
                segments: Vec::new(),
                xr_min: y[model::XI],
                xr_max: y[model::XI],
                peak_force: 0.0,
                sat_since: None,
                sat_time: 0.0,
                impacts: 0,
                infeasible_cycles: 0,
                first_infeasible: None,
                inconsistent: 0,
                worst_violation: 0.0,
                initial: y,
                trace: spec
                    .linear_comparison
                    .as_ref()
                    .map(|_| ForceTrace::default()),
            },
            observing: observer.observes(),
            observer,
            modes: Modes {
                ground: Contact::Smooth,
                inner: Contact::Smooth,
                stop: 0,
                sat: 0,
            },
            y,
            plant,
        };
        let input = r.input(0.0, 0.0, 0.0);
        r.modes = r.plant.initial_modes(0.0, &mut r.y, &input);
        r.rec.initial = r.y;
        r.plausibility_warnings();
        r
    }

    pub(crate) fn done(&self) -> bool {
        self.t >= self.t_end
    }

    fn plausibility_warnings(&mut self) {
        let k = self.spec.plant.half_stroke;
        for (name, law) in [("ground", self.plant.ground), ("inner", self.plant.inner)] {
            if let Some(zb) = law.lugre_breakaway_deflection()
                && zb > 0.1 * k
            {
                self.rec.warnings.push(format!(
                    "friction.{name}: implausible LuGre parameters: the bristles deflect {zb:.3e} m before break-away \
                     (F_s / sigma0), more than a tenth of the half stroke {k:.3e} m; the contact acts as a soft \
                     spring and damper rather than sticking and sliding"
                ));
            }
        }
    }

    fn input(&self, a: f64, shell_a: f64, dur: f64) -> Input {
        let vr0 = self.reference.v - self.reference.shell_v;
        let vr_mid = vr0 + (a - shell_a) * 0.5 * dur;
        let ff = if dur > 0.0 { vr_mid } else { vr0 };
        Input {
            t0: self.t,
            x: self.reference.x,
            v: self.reference.v,
            a,
            shell_x: self.reference.shell_x,
            shell_v: self.reference.shell_v,
            shell_a,
            ff_dir: ff.signum() * f64::from(ff != 0.0),
            held: self.sampler.as_ref().map(|s| s.held),
        }
    }

    /// Runs one designed cycle from the current state; the design starts from the current
    /// desired relative position so that an offset left by the previous cycle is corrected.
    pub(crate) fn run_cycle(
        &mut self,
        profile: ProfileKind,
        acc: &[f64],
        kind: DesignKind,
        row_disp: Option<f64>,
    ) -> Result<()> {
        if matches!(self.plant.drive, Drive::Ideal) {
            // An acceleration source cannot correct position: plan from where the IM is
            // (where it was meant to be, unless an end stop overrode the drive).
            self.reference.x = self.y[model::XI];
            self.reference.v = self.y[model::VI];
        }
        let start_rel = self.reference.x - self.y[model::XM];
        let d = profile::design(&self.dplant, profile, acc, kind, Some(start_rel));
        if !d.feasible {
            self.rec.infeasible_cycles += 1;
            if self.rec.first_infeasible.is_none() {
                self.rec.first_infeasible = Some(format!(
                    "{} {:?} at t = {} s: {}",
                    profile.name(),
                    acc,
                    self.t,
                    d.violations.join("; ")
                ));
            }
        }
        let (t0, x0) = (self.t, self.y[model::XM]);
        for (dur, a, sa) in d.pieces() {
            if self.done() {
                break;
            }
            self.run_interval(dur, a, sa)?;
        }
        // The cycle ends at rest by design; remove the rounding residue of the sums.
        if self.reference.v.abs() < 1e-12 {
            self.reference.v = 0.0;
        }
        self.reference.shell_v = 0.0;
        self.side = profile.finish_end();
        self.rec.cycles.push(CycleRecord {
            profile,
            accelerations: acc.to_vec(),
            start: t0,
            duration: d.cycle_time,
            step_durations: d.durations.clone(),
            capsule_displacement: self.y[model::XM] - x0,
            nominal_displacement: row_disp.unwrap_or(d.displacement),
            relative_position_start: start_rel,
        });
        Ok(())
    }

    /// Holds the IM still (desired acceleration 0) until `until` [s].
    pub(crate) fn run_hold(&mut self, until: f64) -> Result<()> {
        let until = until.min(self.t_end);
        if until > self.t {
            self.run_interval(until - self.t, 0.0, 0.0)?;
        }
        Ok(())
    }

    /// One interval of constant desired accelerations, split where the desired relative
    /// velocity changes sign (the feed-forward friction switches there).
    fn run_interval(&mut self, dur: f64, a: f64, sa: f64) -> Result<()> {
        let t_start = self.t;
        let t_stop = (t_start + dur).min(self.t_end);
        let vr0 = self.reference.v - self.reference.shell_v;
        let ar = a - sa;
        let mut cuts = Vec::with_capacity(2);
        if ar != 0.0 {
            let tc = t_start - vr0 / ar;
            if tc > t_start && tc < t_stop {
                cuts.push(tc);
            }
        }
        cuts.push(t_stop);
        for tc in cuts {
            let input = self.input(a, sa, tc - self.t);
            self.integrate_to(tc, &input)?;
            let s = tc - input.t0;
            self.reference.x = input.x + input.v * s + 0.5 * a * s * s;
            self.reference.v = input.v + a * s;
            self.reference.shell_x = input.shell_x + input.shell_v * s + 0.5 * sa * s * s;
            self.reference.shell_v = input.shell_v + sa * s;
        }
        Ok(())
    }

    fn integrate_to(&mut self, t_stop: f64, input: &Input) -> Result<()> {
        let mut input = *input;
        let old = self.modes;
        let r = self.plant.resolve(self.t, &mut self.y, old, &input, None);
        self.switch(old, r);
        self.trace_force(&input);
        loop {
            if self.t < t_stop && self.sample_control(&mut input) {
                let old = self.modes;
                let r = self.plant.resolve(self.t, &mut self.y, old, &input, None);
                self.switch(old, r);
                self.track_boundary(&input);
            }
            let dt_out = self.spec.integrator.output_dt;
            let t_out = self.rec.next_sample as f64 * dt_out;
            // A controller instant at the end of this piece belongs to the next one (it reads
            // the next reference); a sample at that time waits for it, so that a sample shows
            // what the controller did at its time.
            let control_next = self.t >= t_stop
                && self
                    .sampler
                    .as_ref()
                    .is_some_and(|s| s.next_instant() <= self.t);
            if t_out <= self.t && t_out <= self.t_end && !control_next {
                self.sample_with(&input)?;
                continue;
            }
            if self.t >= t_stop {
                break;
            }
            let phase = Phase {
                plant: &self.plant,
                modes: self.modes,
                input,
            };
            // The adaptive methods fill the output grid from their dense output; RK4 stops on it.
            let dense = self.integ.dense();
            let mut target = if dense { t_stop } else { t_stop.min(t_out) };
            if let Some(s) = &self.sampler {
                target = target.min(s.next_instant());
            }
            self.grid.dt = dt_out;
            self.grid.next = self.rec.next_sample;
            self.grid.until = self.t_end;
            let observer = &mut *self.observer;
            let adv = self.integ.advance_polled(
                &phase,
                &mut self.t,
                &mut self.y,
                target,
                dense.then_some(&mut self.grid),
                &mut |steps| observer.on_steps(steps),
            )?;
            let mut taken = std::mem::take(&mut self.grid.taken);
            for (ts, ys) in taken.drain(..) {
                self.sample_at(ts, &ys, &input)?;
            }
            self.grid.taken = taken;
            for (_, ye) in self.integ.extrema.drain(..) {
                let xr = ye[model::XI] - ye[model::XM];
                self.rec.xr_min = self.rec.xr_min.min(xr);
                self.rec.xr_max = self.rec.xr_max.max(xr);
            }
            self.track_boundary(&input);
            if let Advance::Guard(j) = adv {
                if self.switches_here.0 == self.t {
                    self.switches_here.1 += 1;
                    if self.switches_here.1 > MAX_SWITCHES_AT_ONCE {
                        return Err(SimError::ModeChatter {
                            t: self.t,
                            switches: self.switches_here.1,
                            state: self.y.to_vec(),
                        });
                    }
                } else {
                    self.switches_here = (self.t, 1);
                }
                let old = self.modes;
                let r = self
                    .plant
                    .resolve(self.t, &mut self.y, old, &input, Some(j));
                self.switch(old, r);
                self.track_boundary(&input);
            }
        }
        Ok(())
    }

    /// Runs the sampled controller's instants due now: reads the IM and computes the
    /// command at a sample, applies a command that arrived. True when the held force
    /// changed (the modes must be re-decided).
    fn sample_control(&mut self, input: &mut Input) -> bool {
        let Some(s) = &mut self.sampler else {
            return false;
        };
        let mut changed = false;
        while let Some(due) = s.due(self.t) {
            match due {
                Due::Apply => {
                    input.held = Some(s.held);
                    changed = true;
                }
                Due::Measure => {
                    let (x, v) = s.measure(self.y[model::XI]);
                    let f = self
                        .plant
                        .command(self.t, &self.y, &self.modes, input, x, v);
                    s.command(f);
                }
            }
        }
        changed
    }

    /// The capsule position [m] as the planner reads it (through its sensor, if any).
    pub(crate) fn capsule_reading(&mut self) -> f64 {
        match &mut self.capsule_sensor {
            Some(s) => s.read(self.y[model::XM]),
            None => self.y[model::XM],
        }
    }

    fn track_boundary(&mut self, input: &Input) {
        let xr = self.y[model::XI] - self.y[model::XM];
        self.rec.xr_min = self.rec.xr_min.min(xr);
        self.rec.xr_max = self.rec.xr_max.max(xr);
        let ev = self.plant.evaluate(self.t, &self.y, &self.modes, input);
        self.rec.peak_force = self.rec.peak_force.max(ev.force.abs());
        if let Some(trace) = &mut self.rec.trace {
            trace.push(self.t, ev.force, false);
        }
    }

    /// Traces the force at the current time in the current modes (the right limit at the
    /// start of an interval).
    fn trace_force(&mut self, input: &Input) {
        if let Some(trace) = &mut self.rec.trace {
            let ev = self.plant.evaluate(self.t, &self.y, &self.modes, input);
            trace.push(self.t, ev.force, false);
        }
    }

    fn switch(&mut self, old: Modes, r: model::Resolution) {
        let (new, impact) = (r.modes, r.impact);
        let t = self.t;
        if r.violation > 1e-9 {
            self.rec.inconsistent += 1;
            self.rec.worst_violation = self.rec.worst_violation.max(r.violation);
        }
        if let Some(speed) = impact {
            self.rec.impacts += 1;
            self.rec.events.push(EventRecord {
                t,
                contact: "end_stop".into(),
                mode: "impact".into(),
                speed: Some(speed),
            });
        }
        if old.ground != new.ground {
            self.rec.events.push(EventRecord {
                t,
                contact: "ground".into(),
                mode: new.ground.name().into(),
                speed: None,
            });
        }
        if old.inner != new.inner {
            self.rec.events.push(EventRecord {
                t,
                contact: "inner".into(),
                mode: new.inner.name().into(),
                speed: None,
            });
        }
        if old.stop != new.stop {
            let mode = match new.stop {
                1 => "locked_front",
                -1 => "locked_back",
                _ => "free",
            };
            self.rec.events.push(EventRecord {
                t,
                contact: "end_stop".into(),
                mode: mode.into(),
                speed: None,
            });
        }
        if old.sat != new.sat {
            let mode = match new.sat {
                1 => "saturated+",
                -1 => "saturated-",
                _ => "unsaturated",
            };
            self.rec.events.push(EventRecord {
                t,
                contact: "actuator".into(),
                mode: mode.into(),
                speed: None,
            });
            match (old.sat, new.sat) {
                (0, _) => self.rec.sat_since = Some(t),
                (_, 0) => {
                    if let Some(s) = self.rec.sat_since.take() {
                        self.rec.sat_time += t - s;
                    }
                }
                _ => {}
            }
        }
        self.modes = new;
    }

    /// Takes the sample due at the current time, if any (a run that ends on the grid).
    pub(crate) fn sample_due(&mut self) -> Result<()> {
        if self.rec.next_sample as f64 * self.spec.integrator.output_dt <= self.t {
            let input = self.input(0.0, 0.0, 0.0);
            self.sample_with(&input)?;
        }
        Ok(())
    }

    fn sample_with(&mut self, input: &Input) -> Result<()> {
        let (t, y) = (self.t, self.y);
        self.sample_at(t, &y, input)
    }

    /// Records the output sample at grid time `t` [s] with state `y`, in the current modes.
    fn sample_at(&mut self, t: f64, y: &State, input: &Input) -> Result<()> {
        let (dy, ev) = self.plant.rhs(t, y, &self.modes, input);
        let (xd, _, _) = input.inner(t);
        let desired = match &self.spec.path {
            Some(p) => p.position(t),
            None => input.shell(t).0,
        };
        let s = &mut self.rec.series;
        s.t.push(t);
        s.capsule_position.push(y[model::XM]);
        s.capsule_velocity.push(y[model::VM]);
        s.capsule_acceleration.push(dy[model::VM]);
        s.inner_position.push(y[model::XI]);
        s.inner_velocity.push(y[model::VI]);
        s.inner_acceleration.push(dy[model::VI]);
        s.capsule_position_desired.push(desired);
        s.inner_position_desired.push(xd);
        s.force.push(ev.force);
        if let Some(trace) = &mut self.rec.trace {
            trace.push(t, ev.force, true);
        }
        if let (Some(m), Some(sampler)) = (&mut s.inner_position_measured, &self.sampler) {
            m.push(sampler.reading);
        }
        if let Some(z) = &mut s.ground_bristle {
            z.push(y[model::ZG]);
        }
        if let Some(z) = &mut s.inner_bristle {
            z.push(y[model::ZI]);
        }
        self.rec.peak_force = self.rec.peak_force.max(ev.force.abs());
        self.rec.next_sample += 1;
        if self.observing {
            let p = Progress {
                t,
                duration: self.t_nominal,
                fraction: if self.t_nominal > 0.0 {
                    (t / self.t_nominal).min(1.0)
                } else {
                    1.0
                },
                segment: self.segment,
                tracking_error: self.spec.path.as_ref().map(|_| y[model::XM] - desired),
                steps: self.integ.stats.steps,
                samples: self.rec.next_sample,
                records: (self.rec.cycles.len() + self.rec.segments.len() + self.rec.events.len())
                    as u64,
            };
            if self.observer.on_progress(&p).is_break() {
                return Err(SimError::Cancelled { t });
            }
        }
        Ok(())
    }

    /// The result, its `spec_hash` empty: the public entry points stamp it
    /// (`simulate::simulate_planned`), internal runs such as a database row need not.
    pub(crate) fn finish(mut self) -> SimResult {
        if let Some(s) = self.rec.sat_since.take() {
            self.rec.sat_time += self.t - s;
        }
        if self.rec.impacts > 0 {
            let first = self
                .rec
                .events
                .iter()
                .find(|e| e.mode == "impact")
                .map_or(0.0, |e| e.t);
            self.rec.warnings.push(format!(
                "{} end-stop impact(s), the first at t = {first} s",
                self.rec.impacts
            ));
        }
        if self.rec.inconsistent > 0 {
            self.rec.warnings.push(format!(
                "{} mode decision(s) balanced only approximately (worst force imbalance {:.3e} N)",
                self.rec.inconsistent, self.rec.worst_violation
            ));
        }
        if self.rec.infeasible_cycles > 0 {
            self.rec.warnings.push(format!(
                "{} cycle(s) ran with an infeasible design; the first: {}",
                self.rec.infeasible_cycles,
                self.rec.first_infeasible.take().unwrap_or_default()
            ));
        }
        let max_f = self.spec.actuator.max_force;
        if matches!(self.plant.drive, Drive::Ideal) && self.rec.peak_force > max_f {
            self.rec.warnings.push(format!(
                "the ideal drive needed {:.6} N, more than the actuator's max_force {max_f} N",
                self.rec.peak_force
            ));
        }
        if self.rec.sat_time > 0.0 {
            self.rec.warnings.push(format!(
                "the actuator force saturated at {max_f} N for {:.6} s",
                self.rec.sat_time
            ));
        }
        let s = &self.rec.series;
        let tracking = self.spec.path.as_ref().map(|_| {
            let (rms, max) = rms_max(
                s.capsule_position
                    .iter()
                    .zip(&s.capsule_position_desired)
                    .map(|(a, b)| a - b),
            );
            let desired_end = self.spec.path.as_ref().map_or(0.0, |p| p.position(self.t));
            let final_error = self.y[model::XM] - desired_end;
            Tracking {
                rms_error: rms,
                max_abs_error: max,
                final_error,
            }
        });
        let inner_tracking = (!matches!(self.plant.drive, Drive::Ideal)).then(|| {
            let (rms, max) = rms_max(
                s.inner_position
                    .iter()
                    .zip(&s.inner_position_desired)
                    .map(|(a, b)| a - b),
            );
            InnerTracking {
                rms_error: rms,
                max_abs_error: max,
            }
        });
        let linear_comparison = match (&self.spec.linear_comparison, &self.rec.trace) {
            (Some(lc), Some(trace)) => Some(linear::compare(
                self.spec,
                lc,
                &self.rec.initial,
                trace,
                &mut self.rec.series,
            )),
            _ => None,
        };
        let st = self.integ.stats;
        let summary = Summary {
            duration: self.t,
            final_state: FinalState {
                capsule_position: self.y[model::XM],
                capsule_velocity: self.y[model::VM],
                inner_position: self.y[model::XI],
                inner_velocity: self.y[model::VI],
            },
            relative_position_min: self.rec.xr_min,
            relative_position_max: self.rec.xr_max,
            peak_force: self.rec.peak_force,
            energy: self.y[model::WORK],
            energy_absolute: self.y[model::AWORK],
            saturated_time: self.rec.sat_time,
            steps: st.steps,
            rejected_steps: st.rejected,
            evaluations: st.evaluations,
            event_count: st.events,
            implicit_steps: st.implicit_steps,
            method_switches: st.switches,
            tracking,
            inner_tracking,
            linear_comparison,
        };
        SimResult {
            spec_hash: String::new(),
            engine: crate::result::Engine::current(),
            summary,
            cycles: self.rec.cycles,
            segments: self.rec.segments,
            events: self.rec.events,
            warnings: self.rec.warnings,
            series: self.rec.series,
        }
    }
}

fn rms_max(errs: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut sum, mut n, mut max) = (0.0, 0usize, 0.0f64);
    for e in errs {
        sum += e * e;
        n += 1;
        max = max.max(e.abs());
    }
    (if n > 0 { (sum / n as f64).sqrt() } else { 0.0 }, max)
}

/// One recorded point of [`run_rig`].
#[derive(Debug, Clone, PartialEq)]
pub struct RigSample {
    pub t: f64,
    pub y: State,
    pub modes: Modes,
}

/// Integrates a plant under one constant-acceleration input from `y` until `t_end` [s],
/// recording every `output_dt` [s] and every mode switch (after the switch). The runner's
/// inner loop without the planner: for friction test rigs (stick-slip, presliding).
pub fn run_rig(
    plant: &Plant,
    mut y: State,
    input: &Input,
    t_end: f64,
    method: IntegratorMethod,
    output_dt: f64,
) -> Result<Vec<RigSample>> {
    let mut integ = Integrator::new(method, u64::MAX);
    let mut t = input.t0;
    let mut modes = plant.initial_modes(t, &mut y, input);
    let mut out = vec![RigSample { t, y, modes }];
    let mut k = 1u64;
    while t < t_end {
        let target = (input.t0 + k as f64 * output_dt).min(t_end);
        let phase = Phase {
            plant,
            modes,
            input: *input,
        };
        match integ.advance(&phase, &mut t, &mut y, target, None)? {
            Advance::Reached => k += 1,
            // Only a filled grid returns early, and this loop gives none.
            Advance::Samples => continue,
            Advance::Guard(j) => {
                modes = plant.resolve(t, &mut y, modes, input, Some(j)).modes;
            }
        }
        out.push(RigSample { t, y, modes });
    }
    Ok(out)
}
