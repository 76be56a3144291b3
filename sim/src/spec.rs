//! The job spec: one JSON document, SI units, every optional field with a documented
//! default. Parsing rejects unknown fields; [`JobSpec::normalize`] fills the defaults and
//! validates every field, naming its JSON path in the error.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::bounds;
use crate::error::{Result, SimError};

/// Longest job name [characters]: names are shown in every listing row.
pub const MAX_NAME_CHARS: usize = 200;

/// Standard gravity [m/s^2], the default of `plant.gravity`.
pub const STANDARD_GRAVITY: f64 = 9.81;

/// A trajectory-tracking or explicit-motion job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    /// Free-form label shown in listings, at most 200 characters. Default: empty.
    #[serde(default)]
    pub name: String,
    pub plant: PlantSpec,
    pub friction: FrictionPair,
    #[serde(default)]
    pub actuator: ActuatorSpec,
    /// Desired capsule path (two-stage control). Exactly one of `path`, `motion`, `input`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<PathSpec>,
    /// Explicit motion blocks, run in order. Exactly one of `path`, `motion`, `input`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<Vec<MotionBlock>>,
    /// A fixed input replayed as given (a measured or externally designed command).
    /// Exactly one of `path`, `motion`, `input`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input: Option<InputSpec>,
    /// Total simulated time [s] of a motion or input job. Default: the end of the last cycle
    /// (motion) or of the last input segment (input; after it the input is zero).
    /// Path jobs end at the last waypoint and reject this field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration: Option<f64>,
    #[serde(default)]
    pub planner: PlannerSpec,
    #[serde(default)]
    pub controller: ControllerSpec,
    #[serde(default)]
    pub integrator: IntegratorSpec,
    /// Also simulate the linearized model under the same actuator force and compare
    /// (docs/linear.md). Default: absent (no linear run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linear_comparison: Option<LinearComparisonSpec>,
    /// Sensors of the sampled controller and of the planner: noise and quantization of what
    /// they measure (docs/sampled.md). Default: absent (exact measurements).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensors: Option<SensorsSpec>,
}

/// What the controllers measure, and how badly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SensorsSpec {
    /// The inner mass's absolute position, read by a sampled feedback controller at every
    /// sample (its velocity is the backward difference of two readings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner_position: Option<SensorSpec>,
    /// The capsule's position, read by the closed-loop planner at every segment start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capsule_position: Option<SensorSpec>,
    /// Seed of the noise (each sensor draws from its own stream). Default 0.
    #[serde(default)]
    pub seed: u64,
}

/// One position sensor: reading = q round((x + n) / q), n ~ N(0, noise_sd^2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    /// Standard deviation of the additive Gaussian noise [m]. Default 0.
    #[serde(default)]
    pub noise_sd: f64,
    /// Quantization step q [m] (0: none). Default 0.
    #[serde(default)]
    pub quantization: f64,
}

/// A replayed input: exactly one of `inner_acceleration` and `force`, each a list of
/// piecewise-constant segments `[t0 [s], t1 [s], value]`, ordered and contiguous from t = 0.
/// The shell starts at rest at 0, the inner mass at rest at `relative_position`. The input
/// sets the drive, and normalization writes it into `controller`: `inner_acceleration` is the
/// ideal drive (law `ideal`), `force` the open-loop force drive without compensation (law
/// `open_loop`, compensation `none`); the actuator's force limit applies to a force input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    /// Absolute inner-mass acceleration segments `[t0 [s], t1 [s], a [m/s^2]]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner_acceleration: Option<Vec<[f64; 3]>>,
    /// Actuator force segments `[t0 [s], t1 [s], F [N]]` (F > 0 pushes the inner mass
    /// forward and the shell back).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force: Option<Vec<[f64; 3]>>,
    /// Initial relative inner-mass position x_m - x_M [m], at rest. Default: -half_stroke.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relative_position: Option<f64>,
}

/// What an input replays, with its segments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InputKind<'a> {
    /// Absolute inner-mass acceleration [m/s^2] per segment.
    InnerAcceleration(&'a [[f64; 3]]),
    /// Actuator force [N] per segment.
    Force(&'a [[f64; 3]]),
}

/// Most segments of one input (a 4 MiB request holds about 100 000).
pub const MAX_INPUT_SEGMENTS: usize = 1_000_000;

impl InputSpec {
    /// The input's kind and segments (of a normalized spec: exactly one is given).
    pub fn kind(&self) -> InputKind<'_> {
        match (&self.inner_acceleration, &self.force) {
            (Some(a), _) => InputKind::InnerAcceleration(a),
            (None, Some(f)) => InputKind::Force(f),
            (None, None) => InputKind::InnerAcceleration(&[]),
        }
    }

    /// The end of the last segment [s].
    pub fn end_time(&self) -> f64 {
        let (InputKind::InnerAcceleration(rows) | InputKind::Force(rows)) = self.kind();
        rows.last().map_or(0.0, |r| r[1])
    }

    fn normalize(&mut self, path: &str, plant: &PlantSpec) -> Result<()> {
        let (name, rows, bound) = match (&self.inner_acceleration, &self.force) {
            (Some(_), Some(_)) => {
                return Err(SimError::invalid(
                    format!("{path}.force"),
                    "give either inner_acceleration or force, not both",
                ));
            }
            (None, None) => {
                return Err(SimError::invalid(
                    format!("{path}.inner_acceleration"),
                    "an input needs inner_acceleration or force segments",
                ));
            }
            (Some(a), None) => ("inner_acceleration", a, bounds::ACCELERATION),
            (None, Some(f)) => ("force", f, bounds::FORCE),
        };
        let at = |i: usize, j: usize| format!("{path}.{name}[{i}][{j}]");
        if rows.is_empty() || rows.len() > MAX_INPUT_SEGMENTS {
            return Err(SimError::invalid(
                format!("{path}.{name}"),
                format!(
                    "needs 1 to {MAX_INPUT_SEGMENTS} segments, got {}",
                    rows.len()
                ),
            ));
        }
        for (i, &[t0, t1, v]) in rows.iter().enumerate() {
            check_finite(&at(i, 0), t0)?;
            check_finite(&at(i, 1), t1)?;
            check_finite(&at(i, 2), v)?;
            let expected = if i == 0 { 0.0 } else { rows[i - 1][1] };
            if t0 != expected {
                return Err(SimError::invalid(
                    at(i, 0),
                    if i == 0 {
                        format!("the input must start at t = 0, got {t0}")
                    } else {
                        format!(
                            "segments must be ordered and contiguous: starts at {t0}, the previous ends at {expected}"
                        )
                    },
                ));
            }
            if t1 <= t0 {
                return Err(SimError::invalid(
                    at(i, 1),
                    format!("a segment must end after it starts, got {t0} .. {t1}"),
                ));
            }
            if v.abs() > bound.hi {
                return Err(SimError::invalid(
                    at(i, 2),
                    format!(
                        "|value| must be at most {} {}, got {v}",
                        bound.hi, bound.unit
                    ),
                ));
            }
        }
        bounds::check(
            at(rows.len() - 1, 1),
            rows[rows.len() - 1][1],
            bounds::DURATION,
        )?;
        let x0 = *self.relative_position.get_or_insert(-plant.half_stroke);
        let stop = plant.end_stop();
        if !x0.is_finite() || x0.abs() > stop {
            return Err(SimError::invalid(
                format!("{path}.relative_position"),
                format!("must be within the end stops, |x| <= {stop} m, got {x0}"),
            ));
        }
        Ok(())
    }
}

/// Masses, stroke and load convention.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    /// Shell mass M [kg]: everything but the inner mass.
    pub capsule_mass: f64,
    /// Inner mass m [kg].
    pub inner_mass: f64,
    /// Half stroke k [m] used by the profile design: the IM travels between -k and +k.
    pub half_stroke: f64,
    /// Hard end stops at |x_m - x_M| = end_stop [m]. Default: half_stroke + 1 mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub end_stop: Option<f64>,
    /// Gravitational acceleration [m/s^2]. Default 9.81.
    #[serde(default = "default_gravity")]
    pub gravity: f64,
    /// Normal load of the ground contact. Default `total`.
    #[serde(default)]
    pub ground_load: GroundLoad,
}

fn default_gravity() -> f64 {
    STANDARD_GRAVITY
}

/// Which weight presses the shell on the ground.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum GroundLoad {
    /// (M + m) g: the IM's weight reaches the floor through the shell (physical).
    #[default]
    Total,
    /// M g: the thesis's and Huda & Yu's convention, (3.4), (3.52), (3.60).
    Shell,
}

/// Friction models of the two contacts, chosen independently.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FrictionPair {
    /// Shell against the ground; normal load from `plant.ground_load`.
    pub ground: FrictionSpec,
    /// Inner mass against the shell; normal load m g.
    pub inner: FrictionSpec,
}

/// One contact's friction law. Coefficients are dimensionless (F_c = mu N, F_s = mu_static N);
/// everything else is absolute.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum FrictionSpec {
    // A struct variant with no fields, not a unit variant: serde's internally tagged unit
    // variants take any other member silently, out of `deny_unknown_fields`' reach.
    /// Frictionless contact.
    None {},
    /// Coulomb with a true stick state; break-away at mu_static N.
    Coulomb {
        /// Kinetic coefficient [-].
        mu: f64,
        /// Static coefficient [-]. Default: mu.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        mu_static: Option<f64>,
    },
    /// Stribeck curve plus viscous term, with a true stick state.
    Stribeck {
        /// Kinetic coefficient [-].
        mu: f64,
        /// Static coefficient [-]. Default: mu.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        mu_static: Option<f64>,
        /// Stribeck velocity v_s [m/s]. Default 1e-3.
        #[serde(default = "default_stribeck_velocity")]
        stribeck_velocity: f64,
        /// Shape exponent delta [-] (2 Gaussian, 1 Tustin). Default 2.
        #[serde(default = "default_delta")]
        delta: f64,
        /// Viscous coefficient [N s/m]. Default 0.
        #[serde(default)]
        viscous: f64,
    },
    /// LuGre (Canudas de Wit et al. 1995): one bristle state per contact.
    Lugre {
        /// Kinetic coefficient [-].
        mu: f64,
        /// Static coefficient [-]. Default: mu.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        mu_static: Option<f64>,
        /// Stribeck velocity v_s [m/s]. Default 1e-3.
        #[serde(default = "default_stribeck_velocity")]
        stribeck_velocity: f64,
        /// Bristle stiffness sigma0 [N/m]. Default 1e5.
        #[serde(default = "default_sigma0")]
        sigma0: f64,
        /// Bristle damping sigma1 [N s/m]. Default sqrt(1e5).
        #[serde(default = "default_sigma1")]
        sigma1: f64,
        /// Viscous coefficient sigma2 [N s/m]. Default 0.
        #[serde(default)]
        sigma2: f64,
        /// Initial bristle deflection z(0) [m]. Default 0.
        #[serde(default)]
        z0: f64,
    },
}

fn default_stribeck_velocity() -> f64 {
    1e-3
}
fn default_delta() -> f64 {
    2.0
}
fn default_sigma0() -> f64 {
    1e5
}
fn default_sigma1() -> f64 {
    1e5_f64.sqrt()
}

impl FrictionSpec {
    /// Kinetic and static coefficients (mu, mu_static); (0, 0) for `none`.
    pub fn coefficients(&self) -> (f64, f64) {
        match *self {
            FrictionSpec::None {} => (0.0, 0.0),
            FrictionSpec::Coulomb { mu, mu_static }
            | FrictionSpec::Stribeck { mu, mu_static, .. }
            | FrictionSpec::Lugre { mu, mu_static, .. } => (mu, mu_static.unwrap_or(mu)),
        }
    }

    /// Name of the model as written in the spec.
    pub fn model_name(&self) -> &'static str {
        match self {
            FrictionSpec::None {} => "none",
            FrictionSpec::Coulomb { .. } => "coulomb",
            FrictionSpec::Stribeck { .. } => "stribeck",
            FrictionSpec::Lugre { .. } => "lugre",
        }
    }

    pub fn normalize(&mut self, path: &str) -> Result<()> {
        match self {
            FrictionSpec::None {} => {}
            FrictionSpec::Coulomb { mu, mu_static } => {
                bounds::check(format_args!("{path}.mu"), *mu, bounds::FRICTION_COEFFICIENT)?;
                let s = *mu_static.get_or_insert(*mu);
                check_static(path, *mu, s)?;
            }
            FrictionSpec::Stribeck {
                mu,
                mu_static,
                stribeck_velocity,
                delta,
                viscous,
            } => {
                bounds::check(format_args!("{path}.mu"), *mu, bounds::FRICTION_COEFFICIENT)?;
                let s = *mu_static.get_or_insert(*mu);
                check_static(path, *mu, s)?;
                bounds::check(
                    format_args!("{path}.stribeck_velocity"),
                    *stribeck_velocity,
                    bounds::STRIBECK_VELOCITY,
                )?;
                bounds::check(format_args!("{path}.delta"), *delta, bounds::STRIBECK_DELTA)?;
                bounds::check(format_args!("{path}.viscous"), *viscous, bounds::VISCOUS)?;
            }
            FrictionSpec::Lugre {
                mu,
                mu_static,
                stribeck_velocity,
                sigma0,
                sigma1,
                sigma2,
                z0,
            } => {
                check_pos(&format!("{path}.mu"), *mu)?;
                bounds::check(format_args!("{path}.mu"), *mu, bounds::FRICTION_COEFFICIENT)?;
                let s = *mu_static.get_or_insert(*mu);
                check_static(path, *mu, s)?;
                bounds::check(
                    format_args!("{path}.stribeck_velocity"),
                    *stribeck_velocity,
                    bounds::STRIBECK_VELOCITY,
                )?;
                bounds::check(
                    format_args!("{path}.sigma0"),
                    *sigma0,
                    bounds::BRISTLE_STIFFNESS,
                )?;
                bounds::check(
                    format_args!("{path}.sigma1"),
                    *sigma1,
                    bounds::BRISTLE_DAMPING,
                )?;
                bounds::check(format_args!("{path}.sigma2"), *sigma2, bounds::VISCOUS)?;
                bounds::check(format_args!("{path}.z0"), *z0, bounds::BRISTLE_DEFLECTION)?;
            }
        }
        Ok(())
    }
}

fn check_static(path: &str, mu: f64, mu_static: f64) -> Result<()> {
    bounds::check(
        format_args!("{path}.mu_static"),
        mu_static,
        bounds::FRICTION_COEFFICIENT,
    )?;
    if mu_static < mu {
        return Err(SimError::invalid(
            format!("{path}.mu_static"),
            format!("must be >= mu ({mu}), got {mu_static}"),
        ));
    }
    Ok(())
}

/// Actuator limits (thesis Table 5.3 defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ActuatorSpec {
    /// Peak actuator force [N]; controlled drives saturate at it. Default 9.26.
    #[serde(default = "default_max_force")]
    pub max_force: f64,
    /// Largest IM acceleration magnitude a profile may command [m/s^2]. Default 30.
    #[serde(default = "default_max_acceleration")]
    pub max_acceleration: f64,
}

fn default_max_force() -> f64 {
    9.26
}
fn default_max_acceleration() -> f64 {
    30.0
}

impl Default for ActuatorSpec {
    fn default() -> Self {
        ActuatorSpec {
            max_force: default_max_force(),
            max_acceleration: default_max_acceleration(),
        }
    }
}

/// Desired capsule path: piecewise-linear waypoints `[t [s], x [m]]`, t strictly increasing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PathSpec {
    pub waypoints: Vec<[f64; 2]>,
}

impl PathSpec {
    /// Desired capsule position [m] at time t [s] (held constant outside the waypoints).
    pub fn position(&self, t: f64) -> f64 {
        let w = &self.waypoints;
        if t <= w[0][0] {
            return w[0][1];
        }
        for pair in w.windows(2) {
            let ([t0, x0], [t1, x1]) = (pair[0], pair[1]);
            if t <= t1 {
                return x0 + (x1 - x0) * (t - t0) / (t1 - t0);
            }
        }
        w[w.len() - 1][1]
    }

    /// Last waypoint time [s].
    pub fn end_time(&self) -> f64 {
        self.waypoints[self.waypoints.len() - 1][0]
    }
}

/// The four acceleration profiles (absolute IM accelerations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ProfileKind {
    /// (+A1, -A2, -A3, +A4), IM from x_r = -k back to -k; shell moves forward.
    UtorqueForward,
    /// (-A1, +A2, +A3, -A4), IM from +k back to +k; shell moves backward.
    UtorqueBackward,
    /// (-A1, +A2), IM from +k to -k; shell moves forward.
    ContrariumForward,
    /// (+A1, -A2), IM from -k to +k; shell moves backward.
    ContrariumBackward,
}

impl ProfileKind {
    /// Number of constant-acceleration steps in one cycle.
    pub fn steps(self) -> usize {
        match self {
            ProfileKind::UtorqueForward | ProfileKind::UtorqueBackward => 4,
            ProfileKind::ContrariumForward | ProfileKind::ContrariumBackward => 2,
        }
    }

    /// +1 for profiles that move the shell forward, -1 backward.
    pub fn direction(self) -> f64 {
        match self {
            ProfileKind::UtorqueForward | ProfileKind::ContrariumForward => 1.0,
            ProfileKind::UtorqueBackward | ProfileKind::ContrariumBackward => -1.0,
        }
    }

    /// Relative IM position at the start of a cycle, in units of the half stroke.
    pub fn start_end(self) -> f64 {
        match self {
            ProfileKind::UtorqueForward | ProfileKind::ContrariumBackward => -1.0,
            ProfileKind::UtorqueBackward | ProfileKind::ContrariumForward => 1.0,
        }
    }

    /// Relative IM position at the end of a cycle, in units of the half stroke.
    pub fn finish_end(self) -> f64 {
        match self {
            ProfileKind::UtorqueForward | ProfileKind::ContrariumForward => -1.0,
            ProfileKind::UtorqueBackward | ProfileKind::ContrariumBackward => 1.0,
        }
    }

    pub fn is_utorque(self) -> bool {
        matches!(
            self,
            ProfileKind::UtorqueForward | ProfileKind::UtorqueBackward
        )
    }

    pub fn name(self) -> &'static str {
        match self {
            ProfileKind::UtorqueForward => "utorque_forward",
            ProfileKind::UtorqueBackward => "utorque_backward",
            ProfileKind::ContrariumForward => "contrarium_forward",
            ProfileKind::ContrariumBackward => "contrarium_backward",
        }
    }
}

/// How the step durations of a utorque cycle are designed.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum DesignKind {
    /// The IM's relative position peaks exactly at +k (never exceeds the stroke).
    #[default]
    StrokeExact,
    /// (3.51) as printed: x_r = +k at the end of step 2 (overshoots by up to ~30 um).
    Thesis,
}

/// An explicit block of identical cycles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MotionBlock {
    pub profile: ProfileKind,
    /// Step acceleration magnitudes [m/s^2], all > 0: four for utorque, two for contrarium.
    pub accelerations: Vec<f64>,
    /// Number of cycles. Default 1.
    #[serde(default = "default_cycles")]
    pub cycles: u32,
    /// Design of the step durations. Default: `planner.design`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design: Option<DesignKind>,
}

fn default_cycles() -> u32 {
    1
}

/// Segment-wise desired mean velocity (4.12) or (4.13).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Feedback {
    /// (4.12): from the desired path only.
    OpenLoop,
    /// (4.13) corrected: from the simulated capsule position at the segment start.
    #[default]
    ClosedLoop,
}

/// Where the planner's average velocities come from.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum DatabaseSource {
    /// Closed forms (4.1)-(4.9), which assume Coulomb ground friction.
    #[default]
    Analytic,
    /// One cycle of every row simulated with the job's friction models (ideal drive).
    Simulated,
}

/// How a row is chosen for a segment.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// (4.15): the row whose average velocity is nearest the desired one; then (4.17).
    MeanVelocity,
    /// The row whose whole number of cycles in the segment (4.17) lands nearest the
    /// desired displacement. Default: it accounts for the time lost to (4.17)'s floor.
    #[default]
    Displacement,
}

/// An acceleration grid `[min, max, step]` [m/s^2] for the small and the big magnitudes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    /// Small magnitude: utorque A1 = A4, contrarium A2 (the shell sticks).
    pub small: [f64; 3],
    /// Big magnitude: utorque A2 = A3, contrarium A1 (the shell slides).
    pub big: [f64; 3],
}

impl Default for GridSpec {
    fn default() -> Self {
        GridSpec {
            small: [1.0, 7.0, 0.5],
            big: [10.0, 30.0, 1.0],
        }
    }
}

impl GridSpec {
    pub fn normalize(&self, path: &str) -> Result<()> {
        // Field paths are formatted only for an error: a simulated database normalizes the
        // job of each of its rows.
        for (name, g) in [("small", self.small), ("big", self.big)] {
            for (i, v) in g.iter().enumerate() {
                bounds::check(format_args!("{path}.{name}[{i}]"), *v, bounds::ACCELERATION)?;
            }
            if g[1] < g[0] {
                return Err(SimError::invalid(
                    format!("{path}.{name}[1]"),
                    format!("must be >= min ({}), got {}", g[0], g[1]),
                ));
            }
            if grid_count(g) > 10_000 {
                return Err(SimError::invalid(
                    format!("{path}.{name}"),
                    format!("more than 10000 values ({})", grid_count(g)),
                ));
            }
        }
        Ok(())
    }
}

/// Number of grid values (4.10)/(4.11), rounded with a tolerance: in floating point
/// (0.5 - 0.2) / 0.1 is 2.9999999999999996, and a plain floor would lose the last value.
pub fn grid_count(g: [f64; 3]) -> usize {
    let n = (g[1] - g[0]) / g[2];
    (n + 1e-9).floor() as usize + 1
}

/// The i-th grid value, computed as min + i step (never by repeated addition).
pub fn grid_value(g: [f64; 3], i: usize) -> f64 {
    g[0] + i as f64 * g[2]
}

/// Two-stage planner settings (ch. 4). The thesis gives none of these values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlannerSpec {
    /// Segment length T [s]. Default 1.
    #[serde(default = "default_segment_time")]
    pub segment_time: f64,
    /// Default `closed_loop`.
    #[serde(default)]
    pub feedback: Feedback,
    /// Default `stroke_exact`.
    #[serde(default)]
    pub design: DesignKind,
    /// Default `analytic`.
    #[serde(default)]
    pub database: DatabaseSource,
    /// Default `displacement`.
    #[serde(default)]
    pub selection: Selection,
    /// Default small [1, 7, 0.5], big [10, 30, 1] m/s^2.
    #[serde(default)]
    pub utorque_grid: GridSpec,
    /// Default small [1, 7, 0.5], big [10, 30, 1] m/s^2.
    #[serde(default)]
    pub contrarium_grid: GridSpec,
}

fn default_segment_time() -> f64 {
    1.0
}

impl Default for PlannerSpec {
    fn default() -> Self {
        PlannerSpec {
            segment_time: default_segment_time(),
            feedback: Feedback::default(),
            design: DesignKind::default(),
            database: DatabaseSource::default(),
            selection: Selection::default(),
            utorque_grid: GridSpec::default(),
            contrarium_grid: GridSpec::default(),
        }
    }
}

/// Inner-mass drive.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum ControlLaw {
    /// The IM's absolute acceleration equals the desired one (kinematic drive).
    Ideal,
    /// (4.18)/(4.19) feed-forward: F = m a_d + beta.
    OpenLoop,
    /// (4.20) with the corrected (4.21): F = m (a_d - k1 e' - k2 e) + beta.
    #[default]
    FeedbackLinearization,
}

/// Friction compensation beta of the controlled drives.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Compensation {
    None,
    /// (4.18): the inner contact's steady-state friction at the desired relative velocity.
    #[default]
    Feedforward,
    /// (4.19): the model's own friction force, from its internal (unmeasurable) state.
    Model,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ControllerSpec {
    /// Default `feedback_linearization`.
    #[serde(default)]
    pub law: ControlLaw,
    /// Velocity gain k1 [1/s]. Default 600.
    #[serde(default = "default_k1")]
    pub k1: f64,
    /// Position gain k2 [1/s^2]. Default 9e4 (critically damped with k1 = 600).
    #[serde(default = "default_k2")]
    pub k2: f64,
    /// Default `feedforward`.
    #[serde(default)]
    pub compensation: Compensation,
    /// Sampling period of a digital controller [s] (force drives): the law is evaluated at
    /// t_k = k sample_time from the measured values and its force held (zero-order hold)
    /// until the next command. Default: absent (the continuous law). docs/sampled.md.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sample_time: Option<f64>,
    /// Measurement-to-actuation delay [s] of the sampled controller: the command computed
    /// at t_k acts from t_k + delay; before the first one the force is 0. Needs
    /// `sample_time`. Default: absent (0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delay: Option<f64>,
}

fn default_k1() -> f64 {
    600.0
}
fn default_k2() -> f64 {
    9e4
}

impl Default for ControllerSpec {
    fn default() -> Self {
        ControllerSpec {
            law: ControlLaw::default(),
            k1: default_k1(),
            k2: default_k2(),
            compensation: Compensation::default(),
            sample_time: None,
            delay: None,
        }
    }
}

/// Integration method.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Classical Runge-Kutta 4 with fixed step `dt`.
    Rk4,
    /// Dormand-Prince 5(4) with error control (`rtol`, `atol`, `max_step`).
    Dopri5,
    /// RODAS4, L-stable Rosenbrock 4(3) with error control (`rtol`, `atol`, `max_step`): for
    /// stiff contacts (LuGre with large sigma0), where Dormand-Prince is stability-bound.
    Rodas4,
    /// Dormand-Prince, switching to RODAS4 while the steps are stability-bound and back when
    /// they are not (the rule is in docs/integrator.md); same tolerances.
    #[default]
    Auto,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IntegratorSpec {
    /// Default `auto` (the choice rule and its measurement are in docs/integrator.md).
    #[serde(default)]
    pub method: Method,
    /// RK4 step [s]. Default 2e-5 (docs/integrator.md).
    #[serde(default = "default_dt")]
    pub dt: f64,
    /// Relative tolerance of the adaptive methods (auto, dopri5, rodas4) [-]. Default 1e-8.
    #[serde(default = "default_rtol")]
    pub rtol: f64,
    /// Absolute tolerance of the adaptive methods [SI units of each state]. Default 1e-10.
    #[serde(default = "default_atol")]
    pub atol: f64,
    /// Largest step of the adaptive methods [s]. Default 1e-2.
    #[serde(default = "default_max_step")]
    pub max_step: f64,
    /// Sampling interval of the stored series [s]. Default 1e-3.
    #[serde(default = "default_output_dt")]
    pub output_dt: f64,
    /// Most integration steps one run may take. Default 2e7.
    #[serde(default = "default_max_steps")]
    pub max_steps: u64,
}

fn default_dt() -> f64 {
    2e-5
}
fn default_rtol() -> f64 {
    1e-8
}
fn default_atol() -> f64 {
    1e-10
}
fn default_max_step() -> f64 {
    1e-2
}
fn default_output_dt() -> f64 {
    1e-3
}
fn default_max_steps() -> u64 {
    20_000_000
}

impl Default for IntegratorSpec {
    fn default() -> Self {
        IntegratorSpec {
            method: Method::default(),
            dt: default_dt(),
            rtol: default_rtol(),
            atol: default_atol(),
            max_step: default_max_step(),
            output_dt: default_output_dt(),
            max_steps: default_max_steps(),
        }
    }
}

impl IntegratorSpec {
    pub fn normalize(&self, path: &str) -> Result<()> {
        bounds::check(format_args!("{path}.dt"), self.dt, bounds::TIME_STEP)?;
        bounds::check(format_args!("{path}.rtol"), self.rtol, bounds::RTOL)?;
        bounds::check(format_args!("{path}.atol"), self.atol, bounds::ATOL)?;
        bounds::check(
            format_args!("{path}.max_step"),
            self.max_step,
            bounds::TIME_STEP,
        )?;
        bounds::check(
            format_args!("{path}.output_dt"),
            self.output_dt,
            bounds::TIME_STEP,
        )?;
        if self.max_steps == 0 {
            return Err(SimError::invalid(
                format!("{path}.max_steps"),
                "must be > 0, got 0",
            ));
        }
        Ok(())
    }
}

impl PlantSpec {
    pub fn normalize(&mut self, path: &str) -> Result<()> {
        bounds::check(
            format_args!("{path}.capsule_mass"),
            self.capsule_mass,
            bounds::MASS,
        )?;
        bounds::check(
            format_args!("{path}.inner_mass"),
            self.inner_mass,
            bounds::MASS,
        )?;
        bounds::check(
            format_args!("{path}.half_stroke"),
            self.half_stroke,
            bounds::HALF_STROKE,
        )?;
        let e = *self.end_stop.get_or_insert(self.half_stroke + 1e-3);
        check_finite(&format!("{path}.end_stop"), e)?;
        if e < self.half_stroke {
            return Err(SimError::invalid(
                format!("{path}.end_stop"),
                format!("must be >= half_stroke ({}), got {e}", self.half_stroke),
            ));
        }
        if e - self.half_stroke > bounds::END_STOP_MARGIN.hi {
            return Err(SimError::invalid(
                format!("{path}.end_stop"),
                format!(
                    "must be at most {} m beyond half_stroke ({}), got {e}",
                    bounds::END_STOP_MARGIN.hi,
                    self.half_stroke
                ),
            ));
        }
        bounds::check(
            format_args!("{path}.gravity"),
            self.gravity,
            bounds::GRAVITY,
        )?;
        Ok(())
    }

    /// Ground normal load [N].
    pub fn ground_normal_load(&self) -> f64 {
        match self.ground_load {
            GroundLoad::Total => (self.capsule_mass + self.inner_mass) * self.gravity,
            GroundLoad::Shell => self.capsule_mass * self.gravity,
        }
    }

    /// Inner contact normal load m g [N].
    pub fn inner_normal_load(&self) -> f64 {
        self.inner_mass * self.gravity
    }

    /// End stop [m] (after normalization).
    pub fn end_stop(&self) -> f64 {
        self.end_stop.unwrap_or(self.half_stroke + 1e-3)
    }
}

impl ActuatorSpec {
    pub fn normalize(&self, path: &str) -> Result<()> {
        bounds::check(
            format_args!("{path}.max_force"),
            self.max_force,
            bounds::FORCE,
        )?;
        bounds::check(
            format_args!("{path}.max_acceleration"),
            self.max_acceleration,
            bounds::ACCELERATION,
        )?;
        Ok(())
    }
}

impl FrictionPair {
    pub fn normalize(&mut self, path: &str) -> Result<()> {
        self.ground.normalize(&format!("{path}.ground"))?;
        self.inner.normalize(&format!("{path}.inner"))
    }
}

/// Validates a profile's accelerations (count and sign), shared by jobs and design specs.
pub(crate) fn check_accelerations(path: &str, profile: ProfileKind, acc: &[f64]) -> Result<()> {
    if acc.len() != profile.steps() {
        return Err(SimError::invalid(
            path,
            format!(
                "{} needs {} accelerations, got {}",
                profile.name(),
                profile.steps(),
                acc.len()
            ),
        ));
    }
    for (i, a) in acc.iter().enumerate() {
        bounds::check(format_args!("{path}[{i}]"), *a, bounds::ACCELERATION)?;
    }
    Ok(())
}

/// Smooth-sign sharpness k [s/m] of a linearization by default: the thesis's k = 30.
pub(crate) fn default_sharpness() -> f64 {
    30.0
}

/// Operating point of a linearization; every field defaults to 0 (rest, F = 0).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct OperatingPoint {
    /// [m]
    #[serde(default)]
    pub capsule_position: f64,
    /// [m/s]
    #[serde(default)]
    pub capsule_velocity: f64,
    /// [m] (only with LuGre ground friction)
    #[serde(default)]
    pub ground_bristle: f64,
    /// [m]
    #[serde(default)]
    pub inner_position: f64,
    /// [m/s]
    #[serde(default)]
    pub inner_velocity: f64,
    /// [m] (only with LuGre inner friction)
    #[serde(default)]
    pub inner_bristle: f64,
    /// Actuator force [N].
    #[serde(default)]
    pub force: f64,
}

impl OperatingPoint {
    /// Checks every field against its plausible range; `path` is the block's JSON path.
    pub(crate) fn check(&self, path: &str) -> Result<()> {
        for (name, v, bound) in [
            ("capsule_position", self.capsule_position, bounds::POSITION),
            ("capsule_velocity", self.capsule_velocity, bounds::VELOCITY),
            (
                "ground_bristle",
                self.ground_bristle,
                bounds::BRISTLE_DEFLECTION,
            ),
            ("inner_position", self.inner_position, bounds::POSITION),
            ("inner_velocity", self.inner_velocity, bounds::VELOCITY),
            (
                "inner_bristle",
                self.inner_bristle,
                bounds::BRISTLE_DEFLECTION,
            ),
            ("force", self.force, bounds::OPERATING_FORCE),
        ] {
            bounds::check(format_args!("{path}.{name}"), v, bound)?;
        }
        Ok(())
    }
}

/// Refuses friction laws the smooth model cannot linearize: a Stribeck curve with
/// delta < 1 has an infinite slope at rest.
pub(crate) fn check_linearizable(friction: &FrictionPair, path: &str) -> Result<()> {
    for (name, f) in [("ground", &friction.ground), ("inner", &friction.inner)] {
        if let FrictionSpec::Stribeck { delta, .. } = f
            && *delta < 1.0
        {
            return Err(SimError::invalid(
                format!("{path}.{name}.delta"),
                format!(
                    "must be >= 1 to linearize (the Stribeck term has an infinite slope at rest), got {delta}"
                ),
            ));
        }
    }
    Ok(())
}

/// The linearized model run beside the nonlinear one (docs/linear.md): the linear model
/// (A, B of `linearize` at `operating_point`) driven by the nonlinear run's actuator force.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LinearComparisonSpec {
    /// Smooth-sign sharpness k [s/m] of the linearization. Default 30 (the thesis's).
    #[serde(default = "default_sharpness")]
    pub sharpness: f64,
    /// Where the model is linearized. Default: rest (every state 0, F = 0).
    #[serde(default)]
    pub operating_point: OperatingPoint,
}

impl LinearComparisonSpec {
    fn normalize(&self, path: &str, friction: &FrictionPair) -> Result<()> {
        bounds::check(
            format_args!("{path}.sharpness"),
            self.sharpness,
            bounds::SHARPNESS,
        )?;
        self.operating_point
            .check(&format!("{path}.operating_point"))?;
        check_linearizable(friction, "friction")
    }
}

impl JobSpec {
    /// Parses a JSON document, naming the JSON path of the first bad field.
    pub fn from_json(text: &str) -> Result<JobSpec> {
        parse_json(text)
    }

    /// Fills every default and validates every field. Idempotent.
    pub fn normalize(self) -> Result<JobSpec> {
        let spec = self.normalize_blocks()?;
        spec.check_sampling()?;
        Ok(spec)
    }

    /// The sampled controller and the sensors, once the drive is known: each setting must
    /// have something that reads it.
    fn check_sampling(&self) -> Result<()> {
        let c = &self.controller;
        if let Some(t) = c.sample_time {
            bounds::check("controller.sample_time", t, bounds::SAMPLE_TIME)?;
            if c.law == ControlLaw::Ideal {
                return Err(SimError::invalid(
                    "controller.sample_time",
                    "the ideal drive has no controller to sample; use law open_loop or feedback_linearization",
                ));
            }
        }
        if let Some(d) = c.delay {
            bounds::check("controller.delay", d, bounds::DELAY)?;
            if c.sample_time.is_none() {
                return Err(SimError::invalid(
                    "controller.delay",
                    "a delay needs a sampled controller: set controller.sample_time",
                ));
            }
        }
        let Some(sensors) = &self.sensors else {
            return Ok(());
        };
        for (name, sensor) in [
            ("inner_position", &sensors.inner_position),
            ("capsule_position", &sensors.capsule_position),
        ] {
            if let Some(sn) = sensor {
                bounds::check(
                    format_args!("sensors.{name}.noise_sd"),
                    sn.noise_sd,
                    bounds::SENSOR_NOISE,
                )?;
                bounds::check(
                    format_args!("sensors.{name}.quantization"),
                    sn.quantization,
                    bounds::SENSOR_NOISE,
                )?;
            }
        }
        if sensors.inner_position.is_some()
            && (c.sample_time.is_none() || c.law != ControlLaw::FeedbackLinearization)
        {
            return Err(SimError::invalid(
                "sensors.inner_position",
                "only a sampled feedback controller reads the inner position: set controller.sample_time and law feedback_linearization",
            ));
        }
        if sensors.capsule_position.is_some()
            && (self.path.is_none() || self.planner.feedback != Feedback::ClosedLoop)
        {
            return Err(SimError::invalid(
                "sensors.capsule_position",
                "only the closed-loop planner of a path job reads the capsule position",
            ));
        }
        Ok(())
    }

    fn normalize_blocks(mut self) -> Result<JobSpec> {
        let name_chars = self.name.chars().count();
        if name_chars > MAX_NAME_CHARS {
            return Err(SimError::invalid(
                "name",
                format!("must be at most {MAX_NAME_CHARS} characters, got {name_chars}"),
            ));
        }
        self.plant.normalize("plant")?;
        self.friction.normalize("friction")?;
        self.actuator.normalize("actuator")?;
        let p = &self.planner;
        bounds::check("planner.segment_time", p.segment_time, bounds::SEGMENT_TIME)?;
        p.utorque_grid.normalize("planner.utorque_grid")?;
        p.contrarium_grid.normalize("planner.contrarium_grid")?;
        bounds::check("controller.k1", self.controller.k1, bounds::GAIN_VELOCITY)?;
        bounds::check("controller.k2", self.controller.k2, bounds::GAIN_POSITION)?;
        self.integrator.normalize("integrator")?;
        if let Some(lc) = &self.linear_comparison {
            lc.normalize("linear_comparison", &self.friction)?;
        }
        let given = [
            self.path.is_some(),
            self.motion.is_some(),
            self.input.is_some(),
        ];
        if given.iter().filter(|g| **g).count() > 1 {
            let names: Vec<&str> = ["path", "motion", "input"]
                .into_iter()
                .zip(given)
                .filter_map(|(n, g)| g.then_some(n))
                .collect();
            return Err(SimError::invalid(
                names[1],
                if names.len() == 2 {
                    format!(
                        "give one of path, motion and input, not both {} and {}",
                        names[0], names[1]
                    )
                } else {
                    "give one of path, motion and input, not all three".to_string()
                },
            ));
        }
        if let Some(input) = &mut self.input {
            input.normalize("input", &self.plant)?;
            self.controller.law = match input.kind() {
                InputKind::InnerAcceleration(_) => ControlLaw::Ideal,
                InputKind::Force(_) => ControlLaw::OpenLoop,
            };
            self.controller.compensation = Compensation::None;
            if let Some(d) = self.duration {
                bounds::check("duration", d, bounds::DURATION)?;
            }
            return Ok(self);
        }
        match (&self.path, &mut self.motion) {
            (Some(_), Some(_)) => unreachable!("refused above"),
            (None, None) => {
                return Err(SimError::invalid(
                    "path",
                    "a job needs a path, a motion or an input",
                ));
            }
            (Some(path), None) => {
                let w = &path.waypoints;
                if w.len() < 2 {
                    return Err(SimError::invalid(
                        "path.waypoints",
                        format!("needs at least 2 waypoints, got {}", w.len()),
                    ));
                }
                for (i, [t, x]) in w.iter().enumerate() {
                    check_finite(&format!("path.waypoints[{i}][0]"), *t)?;
                    bounds::check(format_args!("path.waypoints[{i}][1]"), *x, bounds::POSITION)?;
                }
                if w[0][0] != 0.0 {
                    return Err(SimError::invalid(
                        "path.waypoints[0][0]",
                        format!("the path must start at t = 0, got {}", w[0][0]),
                    ));
                }
                for i in 1..w.len() {
                    if w[i][0] <= w[i - 1][0] {
                        return Err(SimError::invalid(
                            format!("path.waypoints[{i}][0]"),
                            format!(
                                "times must increase strictly, got {} after {}",
                                w[i][0],
                                w[i - 1][0]
                            ),
                        ));
                    }
                }
                if self.duration.is_some() {
                    return Err(SimError::invalid(
                        "duration",
                        "a path job ends at its last waypoint; remove duration",
                    ));
                }
                let t_end = path.end_time();
                if t_end > 1e5 {
                    return Err(SimError::invalid(
                        "path.waypoints",
                        format!("the path lasts {t_end} s, more than 1e5 s"),
                    ));
                }
            }
            (None, Some(blocks)) => {
                if blocks.is_empty() {
                    return Err(SimError::invalid("motion", "needs at least one block"));
                }
                for (i, b) in blocks.iter_mut().enumerate() {
                    check_accelerations(
                        &format!("motion[{i}].accelerations"),
                        b.profile,
                        &b.accelerations,
                    )?;
                    if b.cycles == 0 {
                        return Err(SimError::invalid(
                            format!("motion[{i}].cycles"),
                            "must be >= 1, got 0",
                        ));
                    }
                    b.design.get_or_insert(self.planner.design);
                }
                if let Some(d) = self.duration {
                    bounds::check("duration", d, bounds::DURATION)?;
                }
            }
        }
        Ok(self)
    }

    /// SHA-256 (hex) of the normalized spec's canonical JSON: equal specs, equal hashes.
    pub fn hash(&self) -> String {
        hash_json(self)
    }
}

/// SHA-256 of a value's serde_json text (struct fields in declaration order, no maps).
pub fn hash_json<T: Serialize>(value: &T) -> String {
    hash_text(&serde_json::to_vec(value).expect("specs always serialize"))
}

/// [`hash_json`] of the value whose serde_json text `text` is: a caller that serializes a
/// spec anyway (to store it) hashes that text instead of serializing it a second time.
pub fn hash_text(text: &[u8]) -> String {
    const HEX: &[u8; 16] = b"0123456789abcdef";
    let mut hex = String::with_capacity(64);
    for b in Sha256::digest(text) {
        hex.push(char::from(HEX[usize::from(b >> 4)]));
        hex.push(char::from(HEX[usize::from(b & 15)]));
    }
    hex
}

/// Deserializes one JSON document (nothing but whitespace after it), naming the JSON path of
/// the first bad field in the error; syntax errors name the line and column instead.
pub fn parse_json<T: serde::de::DeserializeOwned>(text: &str) -> Result<T> {
    let de = &mut serde_json::Deserializer::from_str(text);
    let value = serde_path_to_error::deserialize(&mut *de)
        .map_err(|e| (e.path().to_string(), e.into_inner()))
        .and_then(|v| de.end().map(|()| v).map_err(|e| (".".to_string(), e)));
    value.map_err(|(path, inner)| {
        if inner.is_syntax() || inner.is_eof() {
            // serde_json's message ends with " at line L column C".
            return SimError::invalid("(document)", format!("invalid JSON: {inner}"));
        }
        let path = if path == "." {
            "(document)".to_string()
        } else {
            tagged_field_path(text, path, &inner.to_string())
        };
        SimError::invalid(path, inner.to_string())
    })
}

/// serde buffers an internally tagged block (`{"model": "coulomb", "mu": ...}`) before it
/// reads the fields, so an error inside one names only the block. Finds the field: the one
/// that a missing/unknown-field message quotes, else the first non-numeric value (every
/// field of a friction block but `model` is a number).
fn tagged_field_path(text: &str, path: String, msg: &str) -> String {
    let Ok(doc) = serde_json::from_str::<serde_json::Value>(text) else {
        return path;
    };
    let mut node = &doc;
    for seg in path.split('.') {
        let next = match seg.strip_suffix(']').and_then(|s| s.split_once('[')) {
            Some((key, idx)) => node
                .get(key)
                .and_then(|n| n.get(idx.parse::<usize>().ok()?)),
            None => node.get(seg),
        };
        match next {
            Some(n) => node = n,
            None => return path,
        }
    }
    let Some(block) = node.as_object().filter(|o| o.contains_key("model")) else {
        return path;
    };
    for prefix in ["missing field `", "unknown field `"] {
        if let Some(rest) = msg.strip_prefix(prefix)
            && let Some((field, _)) = rest.split_once('`')
        {
            return format!("{path}.{field}");
        }
    }
    if msg.contains("unknown variant") || msg.contains("missing field `model`") {
        return format!("{path}.model");
    }
    match block
        .iter()
        .find(|(k, v)| k.as_str() != "model" && !v.is_number())
    {
        Some((k, _)) => format!("{path}.{k}"),
        None => path,
    }
}

pub(crate) fn check_finite(path: &str, v: f64) -> Result<()> {
    if !v.is_finite() {
        return Err(SimError::invalid(
            path,
            format!("must be a finite number, got {v}"),
        ));
    }
    Ok(())
}

pub(crate) fn check_pos(path: &str, v: f64) -> Result<()> {
    check_finite(path, v)?;
    if v <= 0.0 {
        return Err(SimError::invalid(path, format!("must be > 0, got {v}")));
    }
    Ok(())
}
