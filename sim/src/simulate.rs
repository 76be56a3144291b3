//! Runs a job: builds the profile database a path job plans with, plans each segment and
//! runs the chosen cycles on a [`Runner`]. The top of the core: it uses the database, the
//! planner and the runner, and nothing below uses it.

use crate::database::{self, Database, DatabaseSpec};
use crate::error::{Result, SimError};
use crate::model;
use crate::planner;
use crate::result::{SegmentRecord, SimResult};
use crate::runner::Runner;
use crate::spec::{Feedback, JobSpec, PathSpec};

pub use crate::runner::{
    Observer, Progress, RigSample, estimate_min_steps, nominal_duration, plant_of, run_rig,
};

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
    simulate_hashed(spec, spec.hash(), db, observer)
}

/// [`simulate_planned`] for a caller that holds the spec's hash ([`JobSpec::hash`])
/// already: the server computed it from the text it stored, and hashing the spec again was
/// 3 % of a tiny job's instructions there. The result carries `spec_hash`.
pub fn simulate_hashed(
    spec: &JobSpec,
    spec_hash: String,
    db: Option<&Database>,
    observer: &mut dyn Observer,
) -> Result<SimResult> {
    let mut result = match &spec.path {
        None => crate::runner::run_motion(spec, observer)?,
        Some(path) => {
            let db = db.ok_or_else(|| {
                SimError::invalid("planner.database", "a path job needs a profile database")
            })?;
            let mut r = Runner::new(spec, observer);
            run_path(&mut r, path, db)?;
            r.finish()
        }
    };
    // Stamped here, not by the runner: a simulated database row runs a job of its own and
    // keeps four numbers of it, and hashing its spec was an eighth of a row's instructions.
    result.spec_hash = spec_hash;
    Ok(result)
}

/// Plans each segment of the path from the database and runs the chosen cycles.
fn run_path(r: &mut Runner<'_>, path: &PathSpec, db: &Database) -> Result<()> {
    let big_t = r.spec.planner.segment_time;
    let t_end = r.t_end;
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
        if r.t >= seg_end {
            continue;
        }
        r.segment = Some(i);
        let x_start = r.y[model::XM];
        let t_seg_start = (i as f64) * big_t;
        let desired = match r.spec.planner.feedback {
            Feedback::OpenLoop => path.position(seg_end) - path.position(t_seg_start),
            Feedback::ClosedLoop => path.position(seg_end) - r.capsule_reading(),
        };
        let time = seg_end - r.t;
        let plan = planner::plan_segment(db, r.spec.planner.selection, desired, time, r.side);
        if plan.desired_velocity.abs() > fastest * (1.0 + 1e-9) {
            too_fast += 1;
        }
        let seg_t0 = r.t;
        let kind = r.spec.planner.design;
        if let Some((p, j)) = plan.contrarium {
            let row = &db.contrarium[j];
            r.run_cycle(
                p,
                &row.accelerations.clone(),
                kind,
                Some(p.direction() * row.displacement),
            )?;
        }
        if let Some((p, j, n)) = plan.utorque {
            let row = db.utorque[j].clone();
            for _ in 0..n {
                if r.t >= seg_end * (1.0 + 1e-12) || r.done() {
                    break;
                }
                r.run_cycle(
                    p,
                    &row.accelerations,
                    kind,
                    Some(p.direction() * row.displacement),
                )?;
            }
        }
        r.run_hold(seg_end)?;
        r.rec.segments.push(SegmentRecord {
            index: i,
            start: seg_t0,
            end: r.t,
            desired_velocity: plan.desired_velocity,
            chosen_velocity: plan.chosen_velocity,
            profile: plan.utorque.map(|u| u.0),
            row: plan.utorque.map(|u| u.1),
            cycles: plan.utorque.map_or(0, |u| u.2),
            contrarium: plan.contrarium.is_some(),
            capsule_start: x_start,
            capsule_end: r.y[model::XM],
        });
    }
    if fastest == 0.0 {
        let why = db
            .utorque
            .first()
            .and_then(|r| r.violations.first())
            .cloned()
            .unwrap_or_default();
        r.rec.warnings.push(format!(
            "the profile database has no feasible utorque row, so the capsule held still (first row: {why})"
        ));
    } else if too_fast > 0 {
        r.rec.warnings.push(format!(
            "{too_fast} segment(s) asked for more than the fastest feasible row ({fastest:.6e} m/s); widen the grids or slow the path"
        ));
    }
    Ok(())
}
