//! The profile database (4.10)-(4.11): average velocities over a grid of (small, big)
//! acceleration magnitudes, from the closed forms or from one simulated cycle per row.

use std::ops::ControlFlow;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::profile::{self, DesignPlant};
use crate::runner;
use crate::spec::{
    self, ActuatorSpec, ControlLaw, ControllerSpec, DatabaseSource, DesignKind, FrictionPair,
    FrictionSpec, GridSpec, IntegratorSpec, JobSpec, MotionBlock, PlannerSpec, PlantSpec,
    ProfileKind,
};

/// What determines a database. A job's database is derived from the job's fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DatabaseSpec {
    pub plant: PlantSpec,
    pub friction: FrictionPair,
    #[serde(default)]
    pub actuator: ActuatorSpec,
    /// Default `stroke_exact`.
    #[serde(default)]
    pub design: DesignKind,
    /// Default `analytic`.
    #[serde(default)]
    pub source: DatabaseSource,
    #[serde(default)]
    pub utorque_grid: GridSpec,
    #[serde(default)]
    pub contrarium_grid: GridSpec,
    /// Integrator of the simulated rows.
    #[serde(default)]
    pub integrator: IntegratorSpec,
}

impl DatabaseSpec {
    pub fn from_json(text: &str) -> Result<DatabaseSpec> {
        spec::parse_json(text)
    }

    /// The database a (normalized) job plans with.
    pub fn for_job(job: &JobSpec) -> DatabaseSpec {
        DatabaseSpec {
            plant: job.plant.clone(),
            friction: job.friction.clone(),
            actuator: job.actuator.clone(),
            design: job.planner.design,
            source: job.planner.database,
            utorque_grid: job.planner.utorque_grid.clone(),
            contrarium_grid: job.planner.contrarium_grid.clone(),
            integrator: job.integrator.clone(),
        }
    }

    pub fn normalize(mut self) -> Result<DatabaseSpec> {
        self.plant.normalize("plant")?;
        self.friction.normalize("friction")?;
        self.actuator.normalize("actuator")?;
        self.utorque_grid.normalize("utorque_grid")?;
        self.contrarium_grid.normalize("contrarium_grid")?;
        self.integrator.normalize("integrator")?;
        Ok(self)
    }

    /// Key of the database: the hash of what determines its rows. No row depends on the
    /// inner friction (analytic rows ignore it, simulated rows run the ideal drive, under
    /// which it does not move the shell) and analytic rows not on the integrator, so those
    /// are left out of the key. The engine revision is in it: rows of another revision are
    /// another database (a cache keyed by this never serves them to this engine).
    pub fn key(&self) -> String {
        #[derive(Serialize)]
        struct Keyed<'a> {
            engine_revision: u32,
            spec: &'a DatabaseSpec,
        }
        let mut k = self.clone();
        k.friction.inner = FrictionSpec::None {};
        if k.source == DatabaseSource::Analytic {
            k.integrator = IntegratorSpec::default();
        }
        spec::hash_json(&Keyed {
            engine_revision: crate::ENGINE_REVISION,
            spec: &k,
        })
    }
}

/// One grid point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Small and big magnitudes [m/s^2].
    pub small: f64,
    pub big: f64,
    /// The forward profile's step magnitudes [m/s^2].
    pub accelerations: Vec<f64>,
    /// [s]
    pub cycle_time: f64,
    /// Shell displacement per forward cycle [m] (backward: the negative).
    pub displacement: f64,
    /// [m/s]
    pub average_velocity: f64,
    /// Largest |x_m - x_M| over the cycle [m].
    pub relative_position_peak: f64,
    pub feasible: bool,
    /// Why not, when infeasible.
    pub violations: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Database {
    /// Hash of the normalized [`DatabaseSpec`] parts that determine the rows and of the
    /// engine revision that computed them.
    pub key: String,
    /// The engine that computed the rows.
    #[serde(default)]
    pub engine: crate::result::Engine,
    pub source: DatabaseSource,
    pub design: DesignKind,
    /// Utorque rows (A1 = A4 = small, A2 = A3 = big), small-major order.
    pub utorque: Vec<Row>,
    /// Contrarium rows (A1 = big, A2 = small), small-major order.
    pub contrarium: Vec<Row>,
}

/// Watches a database build; shared by the rows that run in parallel.
pub trait BuildObserver: Sync {
    /// Called after each row with the integration steps it took (0 for analytic rows).
    /// `Break` stops the build with [`SimError::Cancelled`].
    fn on_row(&self, _steps: u64) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }

    /// Called from a simulated row's thread while it runs, with the integration steps it
    /// took since its last call (about every [`crate::integrate::POLL_STEPS`]): `Break`
    /// stops the build with [`SimError::Cancelled`] without waiting for the row's end.
    fn on_steps(&self, _steps: u64) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }
}

/// A simulated row's observer: reports its steps to the build's observer as it goes, and
/// builds no progress (a row has no one to show it to).
struct RowSteps<'a> {
    build: &'a dyn BuildObserver,
    reported: u64,
}

impl crate::runner::Observer for RowSteps<'_> {
    fn observes(&self) -> bool {
        false
    }

    fn on_steps(&mut self, steps: u64) -> ControlFlow<()> {
        let new = steps - self.reported;
        self.reported = steps;
        self.build.on_steps(new)
    }
}

impl BuildObserver for () {}

/// Builds every row; simulated rows run in parallel and are collected in grid order, so the
/// result does not depend on the thread count.
pub fn build(spec: &DatabaseSpec) -> Result<Database> {
    build_observed(spec, &())
}

/// [`build`], reporting each row to `observer`, which may stop the build.
pub fn build_observed(spec: &DatabaseSpec, observer: &dyn BuildObserver) -> Result<Database> {
    let dp = profile::design_plant(&spec.plant, &spec.friction.ground, Some(&spec.actuator));
    let grid = |g: &GridSpec, profile: ProfileKind| -> Vec<(f64, f64, Vec<f64>, ProfileKind)> {
        let (ns, nb) = (spec::grid_count(g.small), spec::grid_count(g.big));
        let mut out = Vec::with_capacity(ns * nb);
        for i in 0..ns {
            for j in 0..nb {
                let (s, b) = (spec::grid_value(g.small, i), spec::grid_value(g.big, j));
                let acc = if profile.is_utorque() {
                    vec![s, b, b, s]
                } else {
                    vec![b, s]
                };
                out.push((s, b, acc, profile));
            }
        }
        out
    };
    let mut points = grid(&spec.utorque_grid, ProfileKind::UtorqueForward);
    let n_u = points.len();
    points.extend(grid(&spec.contrarium_grid, ProfileKind::ContrariumForward));
    let rows: Vec<Row> = match spec.source {
        DatabaseSource::Analytic => points
            .iter()
            .map(|(s, b, acc, p)| {
                let row = analytic_row(&dp, spec.design, *s, *b, acc, *p);
                stop_if_asked(observer, 0).map(|()| row)
            })
            .collect::<Result<Vec<_>>>()?,
        DatabaseSource::Simulated => points
            .par_iter()
            .map(|(s, b, acc, p)| {
                let (row, steps) = simulated_row(spec, &dp, *s, *b, acc, *p, observer)?;
                stop_if_asked(observer, steps).map(|()| row)
            })
            .collect::<Result<Vec<_>>>()?,
    };
    let mut rows = rows;
    let contrarium = rows.split_off(n_u);
    Ok(Database {
        key: spec.key(),
        engine: crate::result::Engine::current(),
        source: spec.source,
        design: spec.design,
        utorque: rows,
        contrarium,
    })
}

fn stop_if_asked(observer: &dyn BuildObserver, steps: u64) -> Result<()> {
    match observer.on_row(steps) {
        ControlFlow::Continue(()) => Ok(()),
        ControlFlow::Break(()) => Err(SimError::Cancelled { t: 0.0 }),
    }
}

fn analytic_row(
    dp: &DesignPlant,
    kind: DesignKind,
    small: f64,
    big: f64,
    acc: &[f64],
    p: ProfileKind,
) -> Row {
    let d = profile::design(dp, p, acc, kind, None);
    Row {
        small,
        big,
        accelerations: acc.to_vec(),
        cycle_time: d.cycle_time,
        displacement: d.displacement,
        average_velocity: d.average_velocity,
        relative_position_peak: d
            .relative_position_max
            .abs()
            .max(d.relative_position_min.abs()),
        feasible: d.feasible,
        violations: d.violations,
    }
}

/// One cycle with the spec's ground friction, ideal drive, from rest; with its steps.
fn simulated_row(
    spec: &DatabaseSpec,
    dp: &DesignPlant,
    small: f64,
    big: f64,
    acc: &[f64],
    p: ProfileKind,
    observer: &dyn BuildObserver,
) -> Result<(Row, u64)> {
    let mut row = analytic_row(dp, spec.design, small, big, acc, p);
    if row.cycle_time.is_nan() || row.cycle_time <= 0.0 {
        return Ok((row, 0));
    }
    let job = JobSpec {
        name: String::new(),
        plant: spec.plant.clone(),
        // Under the ideal drive the inner friction cancels from the shell's equation
        // (M a_M = -m a_d - f_g, model.rs), and a row reads only the shell and x_m - x_M: the
        // inner contact would cost steps (a stiff LuGre bristle, stick-slip events) and
        // change nothing the row keeps.
        friction: FrictionPair {
            ground: spec.friction.ground.clone(),
            inner: FrictionSpec::None {},
        },
        actuator: spec.actuator.clone(),
        path: None,
        motion: Some(vec![MotionBlock {
            profile: p,
            accelerations: acc.to_vec(),
            cycles: 1,
            design: Some(spec.design),
        }]),
        input: None,
        duration: None,
        planner: PlannerSpec {
            design: spec.design,
            ..PlannerSpec::default()
        },
        controller: ControllerSpec {
            law: ControlLaw::Ideal,
            ..ControllerSpec::default()
        },
        integrator: IntegratorSpec {
            output_dt: row.cycle_time,
            ..spec.integrator.clone()
        },
        linear_comparison: None,
        sensors: None,
    }
    .normalize()?;
    let mut steps = RowSteps {
        build: observer,
        reported: 0,
    };
    let r = runner::run_motion(&job, &mut steps).map_err(|e| match e {
        SimError::NonFinite { t, state, what } => SimError::NonFinite {
            t,
            state,
            what: format!("simulated database row (small {small}, big {big} m/s^2): {what}"),
        },
        other => other,
    })?;
    let disp = r.summary.final_state.capsule_position;
    let peak = r
        .summary
        .relative_position_max
        .abs()
        .max(r.summary.relative_position_min.abs());
    row.displacement = disp;
    row.average_velocity = disp / row.cycle_time;
    row.relative_position_peak = peak;
    if peak > spec.plant.end_stop() * (1.0 + 1e-9) {
        row.violations.push(format!(
            "simulated: the IM reaches the end stop ({peak:.6e} m)"
        ));
    }
    if disp <= 0.0 {
        row.violations.push(format!(
            "simulated: the shell does not move forward ({disp:.6e} m)"
        ));
    }
    row.feasible = row.violations.is_empty();
    Ok((row, r.summary.steps))
}
