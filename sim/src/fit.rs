//! Friction identification from measured data (docs/fit.md): the thesis's LuGre parameters
//! were assumed, not measured (its section 1.19); this estimates friction parameters of a job
//! from a measured capsule trajectory.
//!
//! Bounded nonlinear least squares on the capsule (and optionally inner-mass) position at the
//! data's times: Levenberg-Marquardt in coordinates scaled to each parameter's box, steps
//! projected onto the box, the Jacobian by central differences of whole simulations
//! (evaluated in parallel, collected in order, so the result does not depend on the thread
//! count). At the end, the covariance from the Jacobian's singular values: a direction the
//! data do not see (a parameter with no effect, or two that trade off exactly) is reported as
//! not identifiable instead of being given a value that means nothing.

use std::collections::BTreeMap;
use std::ops::ControlFlow;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::runner::{Observer, Progress, nominal_duration};
use crate::simulate::simulate_with;
use crate::spec::{self, FrictionSpec, JobSpec};

/// Most parameters one fit may estimate.
pub const MAX_PARAMETERS: usize = 8;
/// Most data points one fit may hold.
pub const MAX_POINTS: usize = 100_000;
/// Most iterations one fit may take.
pub const MAX_ITERATIONS: u32 = 500;

/// A friction identification: the experiment, what was measured, what to estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FitSpec {
    /// The experiment as a job (usually a replayed `input`): its named fields are estimated,
    /// the rest is taken as known.
    pub job: JobSpec,
    /// The measured trajectory, inline. (The CLI also accepts a CSV file name here and reads
    /// it before the fit starts.)
    pub data: FitData,
    /// The fields to estimate, by dotted path into the job's friction blocks
    /// (`friction.ground.mu`, `friction.inner.sigma0`), each with its start and bounds.
    pub parameters: BTreeMap<String, ParameterSpec>,
    /// Most Levenberg-Marquardt iterations [-]. Default 100, at most 500.
    #[serde(default = "default_max_iterations")]
    pub max_iterations: u32,
}

fn default_max_iterations() -> u32 {
    100
}

/// The data: inline columns, or (in a CLI file) the name of a CSV file with the columns
/// `t, capsule_position[, inner_position]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum FitData {
    Inline(MeasuredData),
    File(String),
}

/// A measured trajectory, SI units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MeasuredData {
    /// Sample times [s], strictly increasing, within the job's duration.
    pub t: Vec<f64>,
    /// Capsule position x_M at each time [m].
    pub capsule_position: Vec<f64>,
    /// Inner-mass position x_m at each time [m], when it was measured too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner_position: Option<Vec<f64>>,
}

/// One estimated field: its start and its box [field's SI unit].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ParameterSpec {
    pub initial: f64,
    pub min: f64,
    pub max: f64,
}

/// What a fit found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitResult {
    /// The engine that made this result.
    #[serde(default)]
    pub engine: crate::result::Engine,
    /// The estimates [field's unit], by path.
    pub parameters: BTreeMap<String, f64>,
    /// One standard error of each estimate [field's unit]; null when the data do not
    /// determine it (see `warnings`).
    pub standard_errors: BTreeMap<String, Option<f64>>,
    /// The order of `correlation`'s rows and columns.
    pub names: Vec<String>,
    /// Correlation of the estimates; null for a parameter that is not identifiable.
    pub correlation: Vec<Vec<Option<f64>>>,
    /// RMS of the residuals at the estimates [m].
    pub residual_rms: f64,
    /// Simulations run.
    pub evaluations: u64,
    /// Integration steps of all simulations together.
    pub steps: u64,
    /// Levenberg-Marquardt iterations taken.
    pub iterations: u32,
    pub converged: bool,
    /// Why the iteration stopped.
    pub message: String,
    /// Parameters at a bound, not identifiable or poorly determined.
    pub warnings: Vec<String>,
    /// The measured and fitted capsule positions at the data's times [s], [m], [m], [m].
    pub fitted: Fitted,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fitted {
    pub t: Vec<f64>,
    pub capsule_position_measured: Vec<f64>,
    pub capsule_position_fitted: Vec<f64>,
    /// fitted - measured [m].
    pub residual: Vec<f64>,
}

/// A fit's outcome without the data: what a job listing shows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitSummary {
    /// The estimates [field's unit], by path.
    pub parameters: BTreeMap<String, f64>,
    /// One standard error of each estimate [field's unit]; null when not identifiable.
    pub standard_errors: BTreeMap<String, Option<f64>>,
    /// RMS of the residuals at the estimates [m].
    pub residual_rms: f64,
    pub evaluations: u64,
    pub iterations: u32,
    pub converged: bool,
    pub message: String,
    pub warnings: Vec<String>,
}

impl FitResult {
    pub fn summary(&self) -> FitSummary {
        FitSummary {
            parameters: self.parameters.clone(),
            standard_errors: self.standard_errors.clone(),
            residual_rms: self.residual_rms,
            evaluations: self.evaluations,
            iterations: self.iterations,
            converged: self.converged,
            message: self.message.clone(),
            warnings: self.warnings.clone(),
        }
    }
}

/// Progress of a fit: the iteration and its cost 1/2 sum r^2 [m^2].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitProgress {
    pub iteration: u32,
    pub max_iterations: u32,
    pub cost: f64,
    pub evaluations: u64,
    /// Integration steps of all simulations so far.
    pub steps: u64,
}

/// Receives progress; `Break` cancels the fit. `()` ignores it.
pub trait FitObserver: Sync {
    fn on_iteration(&mut self, _p: &FitProgress) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }

    /// Polled during every simulation, from the threads that run them, so that a stop does
    /// not wait for the end of an iteration (2n + up to 12 whole simulations): true ends the
    /// fit with [`SimError::Cancelled`].
    fn stop_requested(&self) -> bool {
        false
    }

    /// Called from a trial simulation's thread while it runs, with the integration steps it
    /// took since its last call (about every [`crate::integrate::POLL_STEPS`]): a budget of
    /// the fit's steps is checked within an iteration, not after it. `Break` ends the fit
    /// with [`SimError::Cancelled`].
    fn on_steps(&self, _steps: u64) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }
}

/// Ends a trial simulation when the fit's observer asks to stop, and reports its steps.
struct StopCheck<'a> {
    fit: &'a dyn FitObserver,
    reported: u64,
}

impl Observer for StopCheck<'_> {
    fn on_progress(&mut self, _p: &Progress) -> ControlFlow<()> {
        if self.fit.stop_requested() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }

    fn on_steps(&mut self, steps: u64) -> ControlFlow<()> {
        let new = steps - self.reported;
        self.reported = steps;
        if self.fit.on_steps(new).is_break() || self.fit.stop_requested() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }
}

impl FitObserver for () {}

impl FitSpec {
    pub fn from_json(text: &str) -> Result<FitSpec> {
        spec::parse_json(text)
    }

    /// Validates everything before any simulation runs: the paths, boxes and starts, the job
    /// with the starting values, the data against the job's duration. Idempotent.
    pub fn normalize(mut self) -> Result<FitSpec> {
        if !(1..=MAX_ITERATIONS).contains(&self.max_iterations) {
            return Err(SimError::invalid(
                "max_iterations",
                format!(
                    "must be within 1..={MAX_ITERATIONS}, got {}",
                    self.max_iterations
                ),
            ));
        }
        let n = self.parameters.len();
        if n == 0 || n > MAX_PARAMETERS {
            return Err(SimError::invalid(
                "parameters",
                format!("name 1 to {MAX_PARAMETERS} fields to estimate, got {n}"),
            ));
        }
        for (path, p) in &self.parameters {
            let at = format!("parameters.{path}");
            field_of(path).ok_or_else(|| {
                SimError::invalid(
                    &at,
                    "must name a numeric field of a friction block: friction.ground.<field> or friction.inner.<field>",
                )
            })?;
            if !(p.min.is_finite() && p.max.is_finite() && p.min < p.max) {
                return Err(SimError::invalid(
                    format!("{at}.max"),
                    format!("min < max, both finite, got [{}, {}]", p.min, p.max),
                ));
            }
            if !(p.min..=p.max).contains(&p.initial) {
                return Err(SimError::invalid(
                    format!("{at}.initial"),
                    format!("must be within [{}, {}], got {}", p.min, p.max, p.initial),
                ));
            }
        }
        let starts: Vec<(&str, f64)> = self
            .parameters
            .iter()
            .map(|(k, p)| (k.as_str(), p.initial))
            .collect();
        // An error in an estimated field is the parameter's; any other the job's.
        let parameters = &self.parameters;
        let absent = absent_static_coefficients(&self.job);
        self.job = with_values(&self.job, starts).map_err(|e| match e {
            SimError::InvalidSpec { path, reason } if parameters.contains_key(&path) => {
                SimError::invalid(format!("parameters.{path}"), reason)
            }
            SimError::InvalidSpec { path, reason } => {
                SimError::invalid(format!("job.{path}"), reason)
            }
            other => other,
        })?;
        // A default the user left out keeps meaning what the docs say at every trial: an
        // absent mu_static is mu, whatever mu the fit tries (normalizing filled it in once,
        // from the start, and a trial would then have moved mu against a fixed mu_static).
        let laws = [&mut self.job.friction.ground, &mut self.job.friction.inner];
        for (law, absent) in laws.into_iter().zip(absent) {
            if absent {
                clear_static_coefficient(law);
            }
        }
        // Both ends of each box must make a valid job (so that no step can leave it).
        for (path, p) in &self.parameters {
            for v in [p.min, p.max] {
                with_values(&self.job, [(path.as_str(), v)]).map_err(|e| {
                    SimError::invalid(format!("parameters.{path}"), format!("at {v}: {e}"))
                })?;
            }
        }
        let FitData::Inline(d) = &self.data else {
            return Err(SimError::invalid(
                "data",
                "give the data inline ({\"t\": [...], \"capsule_position\": [...]}); a file name is read by the CLI",
            ));
        };
        let m = d.t.len();
        if m > MAX_POINTS {
            return Err(SimError::invalid(
                "data.t",
                format!("at most {MAX_POINTS} points, got {m}"),
            ));
        }
        let residuals = m * (1 + usize::from(d.inner_position.is_some()));
        if residuals <= n {
            return Err(SimError::invalid(
                "data.t",
                format!("needs more measurements than parameters ({n}), got {residuals}"),
            ));
        }
        for (name, col) in [
            ("capsule_position", Some(&d.capsule_position)),
            ("inner_position", d.inner_position.as_ref()),
        ] {
            if let Some(c) = col {
                if c.len() != m {
                    return Err(SimError::invalid(
                        format!("data.{name}"),
                        format!("needs one value per time ({m}), got {}", c.len()),
                    ));
                }
                if let Some(i) = c.iter().position(|x| !x.is_finite()) {
                    return Err(SimError::invalid(
                        format!("data.{name}[{i}]"),
                        "must be a finite number",
                    ));
                }
            }
        }
        let end = nominal_duration(&self.job);
        for (i, &t) in d.t.iter().enumerate() {
            let ordered = i == 0 || t > d.t[i - 1];
            if !t.is_finite() || t < 0.0 || t > end || !ordered {
                return Err(SimError::invalid(
                    format!("data.t[{i}]"),
                    format!("times must increase strictly within the job's [0, {end}] s, got {t}"),
                ));
            }
        }
        Ok(self)
    }

    /// SHA-256 of the normalized fit's JSON text: equal fits, equal hashes.
    pub fn hash(&self) -> String {
        spec::hash_json(self)
    }

    /// The most simulations this fit can run: the start and the final Jacobian, then per
    /// iteration a central difference per parameter and at most [`MAX_TRIES`] trial steps.
    pub fn max_evaluations(&self) -> u64 {
        let n = self.parameters.len() as u64;
        1 + 2 * n + u64::from(self.max_iterations) * (2 * n + u64::from(MAX_TRIES))
    }
}

/// The field a parameter path names in a friction block (`friction.ground.mu` -> `mu`).
fn field_of(path: &str) -> Option<&str> {
    let rest = path
        .strip_prefix("friction.ground.")
        .or_else(|| path.strip_prefix("friction.inner."))?;
    (!rest.is_empty() && rest != "model" && !rest.contains('.')).then_some(rest)
}

/// The friction laws of a job (ground, inner) whose `mu_static` is absent: the derived
/// default "mu". The laws' other defaults are constants, which filling in cannot change.
fn absent_static_coefficients(job: &JobSpec) -> [bool; 2] {
    [&job.friction.ground, &job.friction.inner].map(|law| {
        matches!(
            law,
            FrictionSpec::Coulomb {
                mu_static: None,
                ..
            } | FrictionSpec::Stribeck {
                mu_static: None,
                ..
            } | FrictionSpec::Lugre {
                mu_static: None,
                ..
            }
        )
    })
}

fn clear_static_coefficient(law: &mut FrictionSpec) {
    match law {
        FrictionSpec::Coulomb { mu_static, .. }
        | FrictionSpec::Stribeck { mu_static, .. }
        | FrictionSpec::Lugre { mu_static, .. } => *mu_static = None,
        FrictionSpec::None {} => {}
    }
}

/// The job with the named friction fields set, normalized.
fn with_values<'a>(
    job: &JobSpec,
    values: impl IntoIterator<Item = (&'a str, f64)>,
) -> Result<JobSpec> {
    let mut v = serde_json::to_value(job).expect("specs always serialize");
    for (path, x) in values {
        let mut parts = path.split('.');
        let (Some(_), Some(contact), Some(field)) = (parts.next(), parts.next(), parts.next())
        else {
            return Err(SimError::invalid(path, "not a friction field"));
        };
        v["friction"][contact][field] = serde_json::json!(x);
    }
    spec::parse_json::<JobSpec>(&v.to_string())?.normalize()
}

/// Trial steps per iteration before the fit gives up on descending further.
const MAX_TRIES: u32 = 12;
/// Central-difference step in the scaled coordinates (a fraction of each box), and the
/// wider one an iteration that found no descent is retried with.
const DIFF_STEP: f64 = 1e-6;
const WIDE_DIFF_STEP: f64 = 1e-4;
/// A singular value of the scaled Jacobian below this fraction of the largest is a
/// direction the data do not determine.
const NULL_DIRECTION: f64 = 1e-7;

struct Problem<'a> {
    spec: &'a FitSpec,
    data: &'a MeasuredData,
    names: Vec<&'a str>,
    lo: Vec<f64>,
    range: Vec<f64>,
}

impl Problem<'_> {
    fn values(&self, u: &[f64]) -> Vec<(&str, f64)> {
        self.names
            .iter()
            .zip(u)
            .enumerate()
            .map(|(j, (n, uj))| (*n, self.lo[j] + uj * self.range[j]))
            .collect()
    }

    /// Simulated minus measured positions at the data's times, for scaled parameters `u`,
    /// the simulated capsule positions and the integration steps taken.
    fn residuals(&self, u: &[f64], stop: &dyn FitObserver) -> Result<Evaluation> {
        let job = with_values(&self.spec.job, self.values(u))?;
        let r = simulate_with(
            &job,
            &mut StopCheck {
                fit: stop,
                reported: 0,
            },
        )?;
        let s = &r.series;
        let capsule = hermite(&s.t, &s.capsule_position, &s.capsule_velocity, &self.data.t);
        let mut res: Vec<f64> = capsule
            .iter()
            .zip(&self.data.capsule_position)
            .map(|(a, b)| a - b)
            .collect();
        if let Some(inner) = &self.data.inner_position {
            let x = hermite(&s.t, &s.inner_position, &s.inner_velocity, &self.data.t);
            res.extend(x.iter().zip(inner).map(|(a, b)| a - b));
        }
        Ok(Evaluation {
            residuals: res,
            capsule,
            steps: r.summary.steps,
        })
    }
}

struct Evaluation {
    residuals: Vec<f64>,
    capsule: Vec<f64>,
    steps: u64,
}

/// Cubic Hermite interpolation of a sampled position with its velocity, at `at` (all within
/// the samples): exact to O(dt^4), far below any measurement's noise at 1 kHz.
fn hermite(t: &[f64], x: &[f64], v: &[f64], at: &[f64]) -> Vec<f64> {
    at.iter()
        .map(|&q| {
            let k = t
                .partition_point(|&ti| ti <= q)
                .clamp(1, t.len().max(2) - 1);
            if t.len() < 2 {
                return x[0];
            }
            let (t0, t1) = (t[k - 1], t[k]);
            let h = t1 - t0;
            let s = (q - t0) / h;
            let r2 = (1.0 - s) * (1.0 - s);
            let (h00, h10) = ((1.0 + 2.0 * s) * r2, s * r2);
            let (h01, h11) = (s * s * (3.0 - 2.0 * s), s * s * (s - 1.0));
            h00 * x[k - 1] + h10 * h * v[k - 1] + h01 * x[k] + h11 * h * v[k]
        })
        .collect()
}

fn cost(r: &[f64]) -> f64 {
    0.5 * r.iter().map(|x| x * x).sum::<f64>()
}

/// Runs a normalized fit with no observer.
pub fn fit(spec: &FitSpec) -> Result<FitResult> {
    fit_with(spec, &mut ())
}

/// Runs a fit (normalizing it first), reporting each iteration to `observer`.
pub fn fit_with(spec: &FitSpec, observer: &mut dyn FitObserver) -> Result<FitResult> {
    let spec = spec.clone().normalize()?;
    let FitData::Inline(data) = &spec.data else {
        unreachable!("normalize refuses a file name")
    };
    let names: Vec<&str> = spec.parameters.keys().map(String::as_str).collect();
    let boxes: Vec<ParameterSpec> = spec.parameters.values().copied().collect();
    let p = Problem {
        spec: &spec,
        data,
        names,
        lo: boxes.iter().map(|b| b.min).collect(),
        range: boxes.iter().map(|b| b.max - b.min).collect(),
    };
    let n = boxes.len();
    let mut u: Vec<f64> = boxes
        .iter()
        .map(|b| (b.initial - b.min) / (b.max - b.min))
        .collect();
    let first = p.residuals(&u, &*observer)?;
    let (mut r, mut fitted) = (first.residuals, first.capsule);
    let mut c = cost(&r);
    let mut count = Count {
        evaluations: 1,
        steps: first.steps,
    };
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut converged = false;
    let mut message = format!("stopped after {} iterations", spec.max_iterations);
    let mut jac = DMatrix::zeros(r.len(), n);
    // The difference step: a failed iteration is retried once with a wider one (the hybrid
    // model's positions have kinks in the parameters, where a narrow difference can point
    // the wrong way).
    let mut diff_step = DIFF_STEP;
    let mut trial_error: Option<String> = None;
    'outer: while iterations < spec.max_iterations {
        iterations += 1;
        jac = jacobian(&p, &u, diff_step, &mut count, &*observer)?;
        let rv = DVector::from_column_slice(&r);
        let g = jac.transpose() * &rv;
        let h = jac.transpose() * &jac;
        // Converged when no parameter can move downhill within its box.
        let stuck = (0..n).all(|j| {
            g[j].abs() <= 1e-12 * (c.max(f64::MIN_POSITIVE)).sqrt()
                || (u[j] <= 0.0 && g[j] > 0.0)
                || (u[j] >= 1.0 && g[j] < 0.0)
        });
        if stuck {
            converged = true;
            message = "the gradient vanishes within the bounds".into();
            break;
        }
        for _ in 0..MAX_TRIES {
            let mut a = h.clone();
            for j in 0..n {
                a[(j, j)] += lambda * h[(j, j)].max(1e-12);
            }
            let Some(step) = a.lu().solve(&(-&g)) else {
                lambda *= 10.0;
                continue;
            };
            let trial: Vec<f64> = (0..n).map(|j| (u[j] + step[j]).clamp(0.0, 1.0)).collect();
            let moved = (0..n).map(|j| (trial[j] - u[j]).abs()).fold(0.0, f64::max);
            if moved < 1e-12 {
                converged = true;
                message = "the step became negligible".into();
                break 'outer;
            }
            count.evaluations += 1;
            let (r_new, f_new) = match p.residuals(&trial, &*observer) {
                Ok(x) => {
                    count.steps += x.steps;
                    (x.residuals, x.capsule)
                }
                Err(e @ SimError::Cancelled { .. }) => return Err(e),
                // A simulation that fails there is a step too far (and said so if the fit
                // ends on it).
                Err(e) => {
                    trial_error = Some(e.to_string());
                    lambda *= 4.0;
                    continue;
                }
            };
            let c_new = cost(&r_new);
            if c_new < c {
                let gain = (c - c_new) / c.max(f64::MIN_POSITIVE);
                u = trial;
                r = r_new;
                fitted = f_new;
                c = c_new;
                lambda = (lambda / 3.0).max(1e-12);
                let progress = FitProgress {
                    iteration: iterations,
                    max_iterations: spec.max_iterations,
                    cost: c,
                    evaluations: count.evaluations,
                    steps: count.steps,
                };
                if observer.on_iteration(&progress).is_break() {
                    return Err(SimError::Cancelled { t: 0.0 });
                }
                if gain < 1e-12 || moved < 1e-10 {
                    converged = true;
                    message = "the cost stopped decreasing".into();
                    break 'outer;
                }
                diff_step = DIFF_STEP;
                continue 'outer;
            }
            lambda *= 4.0;
        }
        if diff_step == DIFF_STEP {
            diff_step = WIDE_DIFF_STEP;
            lambda = 1e-3;
            continue;
        }
        converged = true;
        message = match &trial_error {
            Some(e) => format!(
                "no step within the bounds decreases the cost further (a trial's simulation failed: {e})"
            ),
            None => "no step within the bounds decreases the cost further".into(),
        };
        break;
    }
    if iterations == 0 {
        jac = jacobian(&p, &u, DIFF_STEP, &mut count, &*observer)?;
    }
    Ok(summarize(
        &p,
        &u,
        &r,
        &jac,
        fitted,
        Outcome {
            evaluations: count.evaluations,
            steps: count.steps,
            iterations,
            converged,
            message,
        },
    ))
}

/// Simulations run and their integration steps, so far.
struct Count {
    evaluations: u64,
    steps: u64,
}

/// Central differences in the scaled coordinates, one-sided at a bound; the 2n simulations
/// run in parallel and are collected in order.
fn jacobian(
    p: &Problem<'_>,
    u: &[f64],
    step: f64,
    count: &mut Count,
    stop: &dyn FitObserver,
) -> Result<DMatrix<f64>> {
    let n = u.len();
    let points: Vec<(usize, f64)> = (0..n)
        .flat_map(|j| {
            let up = (u[j] + step).min(1.0);
            let down = (u[j] - step).max(0.0);
            [(j, up), (j, down)]
        })
        .collect();
    let runs: Vec<Result<Evaluation>> = points
        .par_iter()
        .map(|&(j, x)| {
            let mut v = u.to_vec();
            v[j] = x;
            p.residuals(&v, stop)
        })
        .collect();
    count.evaluations += runs.len() as u64;
    count.steps += runs.iter().flatten().map(|r| r.steps).sum::<u64>();
    let m = p.data.t.len() * (1 + usize::from(p.data.inner_position.is_some()));
    let mut jac = DMatrix::zeros(m, n);
    for j in 0..n {
        let (up, down) = (&runs[2 * j], &runs[2 * j + 1]);
        let (up, down) = (
            &up.as_ref().map_err(Clone::clone)?.residuals,
            &down.as_ref().map_err(Clone::clone)?.residuals,
        );
        let h = points[2 * j].1 - points[2 * j + 1].1;
        for i in 0..m {
            jac[(i, j)] = (up[i] - down[i]) / h;
        }
    }
    Ok(jac)
}

struct Outcome {
    evaluations: u64,
    steps: u64,
    iterations: u32,
    converged: bool,
    message: String,
}

/// Estimates, standard errors and correlations at the solution. The covariance is
/// s^2 (J^T J)^-1 with s^2 the residual variance, taken from the SVD of the Jacobian in the
/// scaled coordinates so that a direction the data do not see is named, not inverted.
fn summarize(
    p: &Problem<'_>,
    u: &[f64],
    r: &[f64],
    jac: &DMatrix<f64>,
    fitted: Vec<f64>,
    o: Outcome,
) -> FitResult {
    let (m, n) = (r.len(), u.len());
    let dof = (m - n).max(1) as f64;
    let s2 = 2.0 * cost(r) / dof;
    let svd = jac.clone().svd(false, true);
    let v_t = svd.v_t.expect("asked for V");
    let s_max = svd.singular_values.iter().cloned().fold(0.0, f64::max);
    let mut identifiable = vec![true; n];
    let mut cov = DMatrix::<f64>::zeros(n, n);
    for (k, &s) in svd.singular_values.iter().enumerate() {
        let row = v_t.row(k);
        if s <= NULL_DIRECTION * s_max || s == 0.0 {
            for j in 0..n {
                if row[j].abs() > 1e-3 {
                    identifiable[j] = false;
                }
            }
            continue;
        }
        for a in 0..n {
            for b in 0..n {
                cov[(a, b)] += row[a] * row[b] / (s * s);
            }
        }
    }
    cov *= s2;
    let mut warnings = Vec::new();
    let mut parameters = BTreeMap::new();
    let mut standard_errors = BTreeMap::new();
    for (j, name) in p.names.iter().enumerate() {
        let value = p.lo[j] + u[j] * p.range[j];
        parameters.insert(name.to_string(), value);
        let se = identifiable[j].then(|| cov[(j, j)].max(0.0).sqrt() * p.range[j]);
        standard_errors.insert(name.to_string(), se);
        if !identifiable[j] {
            warnings.push(format!(
                "{name} is not identifiable from these data: the measured positions do not change with it (or only together with another parameter); its value {value} is the start or wherever the others left it"
            ));
        } else if let Some(se) = se
            && se > value.abs()
        {
            warnings.push(format!(
                "{name} is poorly determined: standard error {se:.3e} exceeds the estimate {value:.6e}"
            ));
        }
        if u[j] <= 0.0 || u[j] >= 1.0 {
            warnings.push(format!(
                "{name} ended at its bound {value}: the best fit may lie beyond it"
            ));
        }
    }
    let correlation = (0..n)
        .map(|a| {
            (0..n)
                .map(|b| {
                    (identifiable[a] && identifiable[b]).then(|| {
                        let d = (cov[(a, a)] * cov[(b, b)]).sqrt();
                        if d > 0.0 { cov[(a, b)] / d } else { 0.0 }
                    })
                })
                .collect()
        })
        .collect();
    let measured = &p.data.capsule_position;
    FitResult {
        engine: crate::result::Engine::current(),
        parameters,
        standard_errors,
        names: p.names.iter().map(|s| s.to_string()).collect(),
        correlation,
        residual_rms: (2.0 * cost(r) / m as f64).sqrt(),
        evaluations: o.evaluations,
        steps: o.steps,
        iterations: o.iterations,
        converged: o.converged,
        message: o.message,
        warnings,
        fitted: Fitted {
            t: p.data.t.clone(),
            residual: fitted.iter().zip(measured).map(|(a, b)| a - b).collect(),
            capsule_position_measured: measured.clone(),
            capsule_position_fitted: fitted,
        },
    }
}
