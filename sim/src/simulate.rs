//! Runs a job: plans (path jobs), drives the hybrid integrator piece by piece, samples the
//! series and collects the summary. Sequential and free of clocks and I/O, so the same
//! normalized spec gives the same result bytes on any machine and thread count.

use std::ops::ControlFlow;

use crate::database::{self, Database, DatabaseSpec};
use crate::error::{Result, SimError};
use crate::friction::Law;
use crate::integrate::{Advance, Grid, Integrator, Method as IntegratorMethod, Ode};
use crate::model::{self, Contact, Drive, Guards, Input, Modes, Plant, State};
use crate::planner;
use crate::profile::{self, DesignPlant};
use crate::result::{
    CycleRecord, EventRecord, FinalState, InnerTracking, SegmentRecord, Series, SimResult, Summary,
    Tracking,
};
use crate::spec::{
    ControlLaw, DesignKind, Feedback, FrictionSpec, JobSpec, Method, PathSpec, ProfileKind,
};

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
}

impl Observer for () {}

/// Runs a job (normalizing it first) with no observer.
pub fn simulate(spec: &JobSpec) -> Result<SimResult> {
    simulate_with(spec, &mut ())
}

/// Runs a job, reporting progress to `observer`.
pub fn simulate_with(spec: &JobSpec, observer: &mut dyn Observer) -> Result<SimResult> {
    let spec = spec.clone().normalize()?;
    let db = match &spec.path {
        Some(_) => Some(database::build(&DatabaseSpec::for_job(&spec))?),
        None => None,
    };
    simulate_planned(&spec, db.as_ref(), observer)
}

/// Runs a normalized job with a database already built (path jobs need one).
pub fn simulate_planned(
    spec: &JobSpec,
    db: Option<&Database>,
    observer: &mut dyn Observer,
) -> Result<SimResult> {
    let mut r = Runner::new(spec, observer);
    if let Some(path) = &spec.path {
        let db = db.ok_or_else(|| {
            SimError::invalid("planner.database", "a path job needs a profile database")
        })?;
        r.run_path(path, db)?;
    } else if let Some(blocks) = &spec.motion {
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
    match (&spec.path, &spec.motion) {
        (Some(p), _) => p.end_time(),
        (None, Some(blocks)) => spec.duration.unwrap_or_else(|| {
            let dp =
                database::design_plant(&spec.plant, &spec.friction.ground, Some(&spec.actuator));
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
/// (they fill the samples from their continuous extensions). Events and step-size control
/// only add steps. The server rejects jobs whose bound exceeds its limit.
pub fn estimate_min_steps(spec: &JobSpec) -> u64 {
    let i = &spec.integrator;
    let per_step = match i.method {
        Method::Rk4 => i.dt.min(i.output_dt),
        Method::Dopri5 | Method::Rodas4 | Method::Auto => i.max_step,
    };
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
    fn rhs(&self, t: f64, y: &State) -> State {
        self.plant.rhs(t, y, &self.modes, &self.input).0
    }
    fn guards(&self, t: f64, y: &State) -> Guards {
        self.plant.guards(t, y, &self.modes, &self.input)
    }
    fn rhs_guards(&self, t: f64, y: &State) -> (State, Guards) {
        let (dy, ev) = self.plant.rhs(t, y, &self.modes, &self.input);
        (dy, self.plant.guards_of(&ev, y, &self.modes))
    }
    fn watch(&self, y: &State) -> f64 {
        y[model::VI] - y[model::VM]
    }
    fn reads(&self) -> model::Reads {
        self.plant.reads(&self.modes)
    }
}

/// Most mode switches allowed at one instant before the run is declared chattering.
const MAX_SWITCHES_AT_ONCE: u32 = 64;

struct Runner<'a> {
    spec: &'a JobSpec,
    plant: Plant,
    dplant: DesignPlant,
    integ: Integrator,
    /// The output grid the integrator fills between stops (its buffer reused).
    grid: Grid,
    t: f64,
    y: State,
    modes: Modes,
    /// Desired IM position [m] and velocity [m/s] at `t`.
    xd: f64,
    vd: f64,
    /// Nominal shell position [m] and velocity [m/s] at `t`.
    sx: f64,
    sv: f64,
    /// End of the run [s]; infinite while a motion job without `duration` runs its cycles.
    t_end: f64,
    /// Expected end [s], for progress fractions.
    t_nominal: f64,
    next_sample: u64,
    series: Series,
    events: Vec<EventRecord>,
    warnings: Vec<String>,
    cycles: Vec<CycleRecord>,
    segments: Vec<SegmentRecord>,
    xr_min: f64,
    xr_max: f64,
    peak_force: f64,
    sat_since: Option<f64>,
    sat_time: f64,
    impacts: u32,
    infeasible_cycles: u32,
    first_infeasible: Option<String>,
    segment: Option<usize>,
    /// IM end: -1 at x_r = -k, +1 at +k.
    side: f64,
    switches_here: (f64, u32),
    /// Mode decisions that balanced only approximately, and the worst imbalance [N].
    inconsistent: u32,
    worst_violation: f64,
    observer: &'a mut dyn Observer,
}

impl<'a> Runner<'a> {
    fn new(spec: &'a JobSpec, observer: &'a mut dyn Observer) -> Runner<'a> {
        let plant = plant_of(spec);
        let dplant =
            database::design_plant(&spec.plant, &spec.friction.ground, Some(&spec.actuator));
        let k = spec.plant.half_stroke;
        let (side, (t_end, t_nominal)) = match (&spec.path, &spec.motion) {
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
        y[model::XI] = side * k;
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
        let lugre = |f: &FrictionSpec| matches!(f, FrictionSpec::Lugre { .. });
        let series = Series {
            ground_bristle: lugre(&spec.friction.ground).then(Vec::new),
            inner_bristle: lugre(&spec.friction.inner).then(Vec::new),
            ..Series::default()
        };
        let mut r = Runner {
            spec,
            dplant,
            integ,
            grid: Grid::default(),
            t: 0.0,
            xd: y[model::XI],
            vd: 0.0,
            sx: 0.0,
            sv: 0.0,
            t_end,
            t_nominal,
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
            segment: None,
            side,
            switches_here: (f64::NAN, 0),
            inconsistent: 0,
            worst_violation: 0.0,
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
        r.plausibility_warnings();
        r
    }

    fn done(&self) -> bool {
        self.t >= self.t_end
    }

    fn plausibility_warnings(&mut self) {
        let k = self.spec.plant.half_stroke;
        for (name, law) in [("ground", self.plant.ground), ("inner", self.plant.inner)] {
            if let Some(zb) = law.lugre_breakaway_deflection()
                && zb > 0.1 * k
            {
                self.warnings.push(format!(
                    "friction.{name}: implausible LuGre parameters: the bristles deflect {zb:.3e} m before break-away \
                     (F_s / sigma0), more than a tenth of the half stroke {k:.3e} m; the contact acts as a soft \
                     spring and damper rather than sticking and sliding"
                ));
            }
        }
    }

    fn input(&self, a: f64, shell_a: f64, dur: f64) -> Input {
        let vr0 = self.vd - self.sv;
        let vr_mid = vr0 + (a - shell_a) * 0.5 * dur;
        let ff = if dur > 0.0 { vr_mid } else { vr0 };
        Input {
            t0: self.t,
            x: self.xd,
            v: self.vd,
            a,
            shell_x: self.sx,
            shell_v: self.sv,
            shell_a,
            ff_dir: ff.signum() * f64::from(ff != 0.0),
        }
    }

    /// Runs one designed cycle from the current state; the design starts from the current
    /// desired relative position so that an offset left by the previous cycle is corrected.
    fn run_cycle(
        &mut self,
        profile: ProfileKind,
        acc: &[f64],
        kind: DesignKind,
        row_disp: Option<f64>,
    ) -> Result<()> {
        if matches!(self.plant.drive, Drive::Ideal) {
            // An acceleration source cannot correct position: plan from where the IM is
            // (where it was meant to be, unless an end stop overrode the drive).
            self.xd = self.y[model::XI];
            self.vd = self.y[model::VI];
        }
        let start_rel = self.xd - self.y[model::XM];
        let d = profile::design(&self.dplant, profile, acc, kind, Some(start_rel));
        if !d.feasible {
            self.infeasible_cycles += 1;
            if self.first_infeasible.is_none() {
                self.first_infeasible = Some(format!(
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
        if self.vd.abs() < 1e-12 {
            self.vd = 0.0;
        }
        self.sv = 0.0;
        self.side = profile.finish_end();
        self.cycles.push(CycleRecord {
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
    fn run_hold(&mut self, until: f64) -> Result<()> {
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
        let vr0 = self.vd - self.sv;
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
            self.xd = input.x + input.v * s + 0.5 * a * s * s;
            self.vd = input.v + a * s;
            self.sx = input.shell_x + input.shell_v * s + 0.5 * sa * s * s;
            self.sv = input.shell_v + sa * s;
        }
        Ok(())
    }

    fn integrate_to(&mut self, t_stop: f64, input: &Input) -> Result<()> {
        let old = self.modes;
        let r = self.plant.resolve(self.t, &mut self.y, old, input, None);
        self.switch(old, r);
        loop {
            let dt_out = self.spec.integrator.output_dt;
            let t_out = self.next_sample as f64 * dt_out;
            if t_out <= self.t && t_out <= self.t_end {
                self.sample_with(input)?;
                continue;
            }
            if self.t >= t_stop {
                break;
            }
            let phase = Phase {
                plant: &self.plant,
                modes: self.modes,
                input: *input,
            };
            // The adaptive methods fill the output grid from their dense output; RK4 stops on it.
            let dense = self.integ.dense();
            let target = if dense { t_stop } else { t_stop.min(t_out) };
            self.grid.dt = dt_out;
            self.grid.next = self.next_sample;
            self.grid.until = self.t_end;
            let adv = self.integ.advance(
                &phase,
                &mut self.t,
                &mut self.y,
                target,
                dense.then_some(&mut self.grid),
            )?;
            let mut taken = std::mem::take(&mut self.grid.taken);
            for (ts, ys) in taken.drain(..) {
                self.sample_at(ts, &ys, input)?;
            }
            self.grid.taken = taken;
            for (_, ye) in self.integ.extrema.drain(..) {
                let xr = ye[model::XI] - ye[model::XM];
                self.xr_min = self.xr_min.min(xr);
                self.xr_max = self.xr_max.max(xr);
            }
            self.track_boundary(input);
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
                let r = self.plant.resolve(self.t, &mut self.y, old, input, Some(j));
                self.switch(old, r);
                self.track_boundary(input);
            }
        }
        Ok(())
    }

    fn track_boundary(&mut self, input: &Input) {
        let xr = self.y[model::XI] - self.y[model::XM];
        self.xr_min = self.xr_min.min(xr);
        self.xr_max = self.xr_max.max(xr);
        let ev = self.plant.evaluate(self.t, &self.y, &self.modes, input);
        self.peak_force = self.peak_force.max(ev.force.abs());
    }

    fn switch(&mut self, old: Modes, r: model::Resolution) {
        let (new, impact) = (r.modes, r.impact);
        let t = self.t;
        if r.violation > 1e-9 {
            self.inconsistent += 1;
            self.worst_violation = self.worst_violation.max(r.violation);
        }
        if let Some(speed) = impact {
            self.impacts += 1;
            self.events.push(EventRecord {
                t,
                contact: "end_stop".into(),
                mode: "impact".into(),
                speed: Some(speed),
            });
        }
        if old.ground != new.ground {
            self.events.push(EventRecord {
                t,
                contact: "ground".into(),
                mode: new.ground.name().into(),
                speed: None,
            });
        }
        if old.inner != new.inner {
            self.events.push(EventRecord {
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
            self.events.push(EventRecord {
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
            self.events.push(EventRecord {
                t,
                contact: "actuator".into(),
                mode: mode.into(),
                speed: None,
            });
            match (old.sat, new.sat) {
                (0, _) => self.sat_since = Some(t),
                (_, 0) => {
                    if let Some(s) = self.sat_since.take() {
                        self.sat_time += t - s;
                    }
                }
                _ => {}
            }
        }
        self.modes = new;
    }

    /// Takes the sample due at the current time, if any (a run that ends on the grid).
    fn sample_due(&mut self) -> Result<()> {
        if self.next_sample as f64 * self.spec.integrator.output_dt <= self.t {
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
        let s = &mut self.series;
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
        if let Some(z) = &mut s.ground_bristle {
            z.push(y[model::ZG]);
        }
        if let Some(z) = &mut s.inner_bristle {
            z.push(y[model::ZI]);
        }
        self.peak_force = self.peak_force.max(ev.force.abs());
        self.next_sample += 1;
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
            samples: self.next_sample,
            records: (self.cycles.len() + self.segments.len() + self.events.len()) as u64,
        };
        if self.observer.on_progress(&p).is_break() {
            return Err(SimError::Cancelled { t });
        }
        Ok(())
    }

    fn run_path(&mut self, path: &PathSpec, db: &Database) -> Result<()> {
        let big_t = self.spec.planner.segment_time;
        let t_end = self.t_end;
        let n_seg = ((t_end / big_t) * (1.0 - 1e-12)).ceil().max(1.0) as usize;
        let fastest = db
            .utorque
            .iter()
            .filter(|r| r.feasible)
            .map(|r| r.average_velocity.abs())
            .fold(0.0, f64::max);
        let mut too_fast = 0u32;
        for i in 0..n_seg {
            let seg_end = (((i + 1) as f64) * big_t).min(t_end);
            if self.t >= seg_end {
                continue;
            }
            self.segment = Some(i);
            let x_start = self.y[model::XM];
            let t_seg_start = (i as f64) * big_t;
            let desired = match self.spec.planner.feedback {
                Feedback::OpenLoop => path.position(seg_end) - path.position(t_seg_start),
                Feedback::ClosedLoop => path.position(seg_end) - x_start,
            };
            let time = seg_end - self.t;
            let plan =
                planner::plan_segment(db, self.spec.planner.selection, desired, time, self.side);
            if plan.desired_velocity.abs() > fastest * (1.0 + 1e-9) {
                too_fast += 1;
            }
            let seg_t0 = self.t;
            let kind = self.spec.planner.design;
            if let Some((p, j)) = plan.contrarium {
                let row = &db.contrarium[j];
                self.run_cycle(
                    p,
                    &row.accelerations.clone(),
                    kind,
                    Some(p.direction() * row.displacement),
                )?;
            }
            if let Some((p, j, n)) = plan.utorque {
                let row = db.utorque[j].clone();
                for _ in 0..n {
                    if self.t >= seg_end * (1.0 + 1e-12) || self.done() {
                        break;
                    }
                    self.run_cycle(
                        p,
                        &row.accelerations,
                        kind,
                        Some(p.direction() * row.displacement),
                    )?;
                }
            }
            self.run_hold(seg_end)?;
            self.segments.push(SegmentRecord {
                index: i,
                start: seg_t0,
                end: self.t,
                desired_velocity: plan.desired_velocity,
                chosen_velocity: plan.chosen_velocity,
                profile: plan.utorque.map(|u| u.0),
                row: plan.utorque.map(|u| u.1),
                cycles: plan.utorque.map_or(0, |u| u.2),
                contrarium: plan.contrarium.is_some(),
                capsule_start: x_start,
                capsule_end: self.y[model::XM],
            });
        }
        if fastest == 0.0 {
            let why = db
                .utorque
                .first()
                .and_then(|r| r.violations.first())
                .cloned()
                .unwrap_or_default();
            self.warnings.push(format!(
                "the profile database has no feasible utorque row, so the capsule held still (first row: {why})"
            ));
        } else if too_fast > 0 {
            self.warnings.push(format!(
                "{too_fast} segment(s) asked for more than the fastest feasible row ({fastest:.6e} m/s); widen the grids or slow the path"
            ));
        }
        Ok(())
    }

    fn finish(mut self) -> SimResult {
        if let Some(s) = self.sat_since.take() {
            self.sat_time += self.t - s;
        }
        if self.impacts > 0 {
            let first = self
                .events
                .iter()
                .find(|e| e.mode == "impact")
                .map_or(0.0, |e| e.t);
            self.warnings.push(format!(
                "{} end-stop impact(s), the first at t = {first} s",
                self.impacts
            ));
        }
        if self.inconsistent > 0 {
            self.warnings.push(format!(
                "{} mode decision(s) balanced only approximately (worst force imbalance {:.3e} N)",
                self.inconsistent, self.worst_violation
            ));
        }
        if self.infeasible_cycles > 0 {
            self.warnings.push(format!(
                "{} cycle(s) ran with an infeasible design; the first: {}",
                self.infeasible_cycles,
                self.first_infeasible.take().unwrap_or_default()
            ));
        }
        let max_f = self.spec.actuator.max_force;
        if matches!(self.plant.drive, Drive::Ideal) && self.peak_force > max_f {
            self.warnings.push(format!(
                "the ideal drive needed {:.6} N, more than the actuator's max_force {max_f} N",
                self.peak_force
            ));
        }
        if self.sat_time > 0.0 {
            self.warnings.push(format!(
                "the actuator force saturated at {max_f} N for {:.6} s",
                self.sat_time
            ));
        }
        let s = &self.series;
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
        let st = self.integ.stats;
        let summary = Summary {
            duration: self.t,
            final_state: FinalState {
                capsule_position: self.y[model::XM],
                capsule_velocity: self.y[model::VM],
                inner_position: self.y[model::XI],
                inner_velocity: self.y[model::VI],
            },
            relative_position_min: self.xr_min,
            relative_position_max: self.xr_max,
            peak_force: self.peak_force,
            energy: self.y[model::WORK],
            energy_absolute: self.y[model::AWORK],
            saturated_time: self.sat_time,
            steps: st.steps,
            rejected_steps: st.rejected,
            evaluations: st.evaluations,
            event_count: st.events,
            implicit_steps: st.implicit_steps,
            method_switches: st.switches,
            tracking,
            inner_tracking,
        };
        SimResult {
            spec_hash: self.spec.hash(),
            summary,
            cycles: self.cycles,
            segments: self.segments,
            events: self.events,
            warnings: self.warnings,
            series: self.series,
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
