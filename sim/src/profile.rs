//! Step durations of the utorque and contrarium profiles from the corrected selection
//! formulas (3.48)-(3.60), and the per-cycle quantities (4.1)-(4.9).
//!
//! Everything is derived in the forward frame (shell moving +x) and mirrored for the
//! backward profiles. The closed forms assume Coulomb ground friction (mu, mu_static) and an
//! IM that follows its absolute acceleration exactly (ideal drive); the inner friction is
//! internal and does not enter them.

use serde::{Deserialize, Serialize};

use crate::spec::{ActuatorSpec, DesignKind, FrictionSpec, PlantSpec, ProfileKind};

/// What the closed forms need to know about the plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesignPlant {
    /// Shell mass M [kg].
    pub shell_mass: f64,
    /// IM mass m [kg].
    pub inner_mass: f64,
    /// Half stroke k [m].
    pub half_stroke: f64,
    /// End stop [m].
    pub end_stop: f64,
    /// Ground normal load N_g [N].
    pub ground_load: f64,
    /// Ground kinetic and static coefficients.
    pub mu: f64,
    pub mu_static: f64,
    /// Largest IM acceleration magnitude [m/s^2], if limited.
    pub max_acceleration: Option<f64>,
}

/// One designed cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Design {
    pub profile: ProfileKind,
    pub design: DesignKind,
    /// Step acceleration magnitudes [m/s^2] as given.
    pub accelerations: Vec<f64>,
    /// Absolute IM acceleration of each step [m/s^2] (signed).
    pub inner_accelerations: Vec<f64>,
    /// Nominal shell acceleration of each step while it slides [m/s^2] (0 where it sticks).
    pub capsule_accelerations: Vec<f64>,
    /// Duration of each step [s].
    pub durations: Vec<f64>,
    /// Cycle time t_u4 (4.3) or t_c2 (4.6) [s].
    pub cycle_time: f64,
    /// Time from the cycle start at which the shell stops again, (3.50) corrected / (3.57) [s].
    pub shell_stop_time: f64,
    /// Peak IM velocities [m/s]: utorque (v_IMu12, v_IMu34), contrarium (v_IMc).
    pub inner_velocities: Vec<f64>,
    /// Shell velocities [m/s]: utorque (v_Mu12, v_Mu34) (3.53)/(3.54), contrarium (v_Mc) (3.58).
    pub capsule_velocities: Vec<f64>,
    /// Shell displacement per cycle [m], (4.2)/(4.8).
    pub displacement: f64,
    /// displacement / cycle_time [m/s], (4.1)/(4.4).
    pub average_velocity: f64,
    /// Relative IM position x_m - x_M at the cycle start [m].
    pub relative_position_start: f64,
    /// Extremes of x_m - x_M over the cycle [m].
    pub relative_position_min: f64,
    pub relative_position_max: f64,
    /// The validity conditions all hold.
    pub feasible: bool,
    /// Failed validity conditions, one sentence each.
    pub violations: Vec<String>,
    /// Conditions worth knowing that do not make the design infeasible.
    pub warnings: Vec<String>,
}

impl Design {
    /// Constant-acceleration pieces of the cycle: (duration [s], IM acceleration [m/s^2],
    /// nominal shell acceleration [m/s^2]), with the last sliding step split where the shell
    /// stops.
    pub fn pieces(&self) -> Vec<(f64, f64, f64)> {
        let mut out = Vec::with_capacity(self.durations.len() + 1);
        let mut t = 0.0;
        for i in 0..self.durations.len() {
            let (d, a, s) = (
                self.durations[i],
                self.inner_accelerations[i],
                self.capsule_accelerations[i],
            );
            let t_end = t + d;
            if s != 0.0 && self.shell_stop_time > t && self.shell_stop_time < t_end {
                out.push((self.shell_stop_time - t, a, s));
                out.push((t_end - self.shell_stop_time, a, 0.0));
            } else {
                out.push((d, a, if self.shell_stop_time <= t { 0.0 } else { s }));
            }
            t = t_end;
        }
        out
    }
}

/// The closed-form inputs for a plant and its ground friction.
pub fn design_plant(
    plant: &PlantSpec,
    ground: &FrictionSpec,
    actuator: Option<&ActuatorSpec>,
) -> DesignPlant {
    let (mu, mu_static) = ground.coefficients();
    DesignPlant {
        shell_mass: plant.capsule_mass,
        inner_mass: plant.inner_mass,
        half_stroke: plant.half_stroke,
        end_stop: plant.end_stop(),
        ground_load: plant.ground_normal_load(),
        mu,
        mu_static,
        max_acceleration: actuator.map(|a| a.max_acceleration),
    }
}

/// Designs one cycle. `start` is the relative IM position at the cycle start [m]; `None`
/// means the profile's nominal end (-k for utorque forward). The return always ends at the
/// profile's nominal finishing end, so a cycle started off its end corrects the offset.
pub fn design(
    p: &DesignPlant,
    profile: ProfileKind,
    acc: &[f64],
    kind: DesignKind,
    start: Option<f64>,
) -> Design {
    let dir = profile.direction();
    let k = p.half_stroke;
    let start = start.unwrap_or(profile.start_end() * k);
    // Forward frame: mirror a backward profile's relative position.
    let x0 = dir * start;
    let mut d = if profile.is_utorque() {
        utorque(p, acc, kind, x0)
    } else {
        contrarium(p, acc, x0)
    };
    d.profile = profile;
    if dir < 0.0 {
        for v in d
            .inner_accelerations
            .iter_mut()
            .chain(d.capsule_accelerations.iter_mut())
        {
            *v = -*v;
        }
        for v in d
            .inner_velocities
            .iter_mut()
            .chain(d.capsule_velocities.iter_mut())
        {
            *v = -*v;
        }
        d.displacement = -d.displacement;
        d.average_velocity = -d.average_velocity;
        let (lo, hi) = (d.relative_position_min, d.relative_position_max);
        d.relative_position_min = -hi;
        d.relative_position_max = -lo;
        d.relative_position_start = -d.relative_position_start;
    }
    check_common(p, &mut d);
    d.feasible = d.violations.is_empty();
    d
}

fn shell_acc(p: &DesignPlant, im_acc: f64) -> f64 {
    (-p.inner_mass * im_acc - p.mu * p.ground_load) / p.shell_mass
}

fn empty(kind: DesignKind, acc: &[f64], x0: f64) -> Design {
    Design {
        profile: ProfileKind::UtorqueForward,
        design: kind,
        accelerations: acc.to_vec(),
        inner_accelerations: Vec::new(),
        capsule_accelerations: Vec::new(),
        durations: Vec::new(),
        cycle_time: 0.0,
        shell_stop_time: 0.0,
        inner_velocities: Vec::new(),
        capsule_velocities: Vec::new(),
        displacement: 0.0,
        average_velocity: 0.0,
        relative_position_start: x0,
        relative_position_min: 0.0,
        relative_position_max: 0.0,
        feasible: false,
        violations: Vec::new(),
        warnings: Vec::new(),
    }
}

/// Utorque forward (+A1, -A2, -A3, +A4) from relative position x0 (nominally -k).
fn utorque(p: &DesignPlant, acc: &[f64], kind: DesignKind, x0: f64) -> Design {
    let (a1, a2, a3, a4) = (acc[0], acc[1], acc[2], acc[3]);
    let (m, k) = (p.inner_mass, p.half_stroke);
    let fs = p.mu_static * p.ground_load;
    let fc = p.mu * p.ground_load;
    let mut d = empty(kind, acc, x0);
    // (3.52) with a_IMu2 = -A2 and so on; clamped where the shell would not slide.
    let am2 = shell_acc(p, -a2);
    let am3 = shell_acc(p, -a3);
    let am4 = shell_acc(p, a4);
    let am2e = am2.max(0.0);
    let stroke_up = k - x0;
    // (3.51) as printed puts x_r = +k at the end of step 2; the stroke-exact design puts
    // the peak (where v_m = v_M, inside step 2) at +k.
    let v12sq = match kind {
        DesignKind::StrokeExact => 2.0 * stroke_up * a1 * (a2 + am2e) / (a1 + a2 + am2e),
        DesignKind::Thesis => 2.0 * stroke_up * a1 * a2 * a2 / (a2 * a2 + a1 * a2 - a1 * am2e),
    };
    let v12 = v12sq.max(0.0).sqrt();
    let t1 = v12 / a1;
    let t2 = v12 / a2;
    let u = am2e * t2; // (3.53)
    let p2 = 0.5 * am2e * t2 * t2;
    // Closure: IM and shell displacements over the cycle differ by (-k - x0). With s = |v_IMu34|,
    // step 3 lasts s/A3 and step 4 s/A4; the shell decelerates at |a_Mu4| until it stops.
    let c3 = am3 / a3;
    let am4m = -am4;
    let alpha = 0.5 * (1.0 / a3 + 1.0 / a4) + c3 / (2.0 * a3) + c3 * c3 / (2.0 * am4m);
    let beta = u / a3 + u * c3 / am4m;
    let d_rel = -k - x0;
    let gamma = 0.5 * v12sq * (1.0 / a1 + 1.0 / a2) - p2 - u * u / (2.0 * am4m) - d_rel;
    let s = if gamma > 0.0 && alpha > 0.0 {
        2.0 * gamma / (beta + (beta * beta + 4.0 * alpha * gamma).sqrt())
    } else {
        0.0
    };
    if !(gamma > 0.0 && alpha > 0.0) {
        d.violations.push(
            "the return journey cannot close the cycle (no positive root of the (3.55) closure)"
                .into(),
        );
    }
    let t3 = s / a3;
    let t4 = s / a4;
    let vm34 = u + am3 * t3; // (3.54) corrected
    let stop_after = vm34.max(0.0) / am4m; // (3.50) corrected: a_Mu4, not a_Mu3
    let t_us = t1 + t2 + t3 + stop_after;
    let cycle = t1 + t2 + t3 + t4;
    let disp34 = u * t3 + 0.5 * am3 * t3 * t3;
    let disp4 = if stop_after <= t4 {
        vm34 * vm34 / (2.0 * am4m)
    } else {
        vm34 * t4 + 0.5 * am4 * t4 * t4
    };
    d.displacement = p2 + disp34 + disp4; // (4.2)
    d.durations = vec![t1, t2, t3, t4];
    d.cycle_time = cycle;
    d.shell_stop_time = t_us;
    d.inner_accelerations = vec![a1, -a2, -a3, a4];
    d.capsule_accelerations = vec![0.0, am2e, am3, am4];
    d.inner_velocities = vec![v12, -s];
    d.capsule_velocities = vec![u, vm34];
    d.average_velocity = if cycle > 0.0 {
        d.displacement / cycle
    } else {
        0.0
    };
    let peak = x0 + 0.5 * v12sq * (1.0 / a1 + 1.0 / (a2 + am2e));
    d.relative_position_max = peak;
    d.relative_position_min = x0.min(-k);
    if m * a1 > fs {
        d.violations.push(format!("step 1: m A1 = {:.6} N exceeds the static ground friction mu_static N_g = {fs:.6} N (the shell would slide backward)", m * a1));
    }
    if m * a2 <= fs {
        d.violations.push(format!("step 2: m A2 = {:.6} N does not exceed mu_static N_g = {fs:.6} N (the shell does not break away)", m * a2));
    }
    if m * a3 <= fc {
        d.violations.push(format!(
            "step 3: m A3 = {:.6} N does not exceed mu N_g = {fc:.6} N (the shell stops sliding)",
            m * a3
        ));
    }
    if m * a4 > fs {
        d.violations.push(format!("step 4: m A4 = {:.6} N exceeds mu_static N_g = {fs:.6} N (the shell would slide backward after stopping)", m * a4));
    }
    if stop_after > t4 * (1.0 + 1e-12) {
        d.violations.push(format!("the shell is still sliding at the end of the cycle (stops {:.6} s after step 3, step 4 lasts {t4:.6} s)", stop_after));
    }
    d
}

/// Contrarium forward (-A1, +A2) from relative position x0 (nominally +k) to -k.
fn contrarium(p: &DesignPlant, acc: &[f64], x0: f64) -> Design {
    let (a1, a2) = (acc[0], acc[1]);
    let (m, k) = (p.inner_mass, p.half_stroke);
    let fs = p.mu_static * p.ground_load;
    let mut d = empty(DesignKind::StrokeExact, acc, x0);
    let am1 = shell_acc(p, -a1);
    let am2 = shell_acc(p, a2);
    let am1e = am1.max(0.0);
    let am2m = -am2;
    let stroke = x0 + k;
    // (3.59) with the denominator's sign corrected (plus, not minus).
    let denom = 1.0 / a1 + 1.0 / a2 + am1e / (a1 * a1) + am1e * am1e / (a1 * a1 * am2m);
    let vsq = (2.0 * stroke / denom).max(0.0);
    let v = vsq.sqrt();
    let t1 = v / a1;
    let t2 = v / a2;
    let vm = am1e * t1; // (3.58)
    let stop_after = vm / am2m;
    d.durations = vec![t1, t2];
    d.cycle_time = t1 + t2;
    d.shell_stop_time = t1 + stop_after; // (3.57)
    d.inner_accelerations = vec![-a1, a2];
    d.capsule_accelerations = vec![am1e, am2];
    d.inner_velocities = vec![-v];
    d.capsule_velocities = vec![vm];
    let disp2 = if stop_after <= t2 {
        vm * vm / (2.0 * am2m)
    } else {
        vm * t2 + 0.5 * am2 * t2 * t2
    };
    d.displacement = 0.5 * am1e * t1 * t1 + disp2; // (4.8)
    d.average_velocity = if d.cycle_time > 0.0 {
        d.displacement / d.cycle_time
    } else {
        0.0
    };
    d.relative_position_max = x0.max(-k);
    d.relative_position_min = -k;
    if m * a1 <= fs {
        d.violations.push(format!("step 1: m A1 = {:.6} N does not exceed mu_static N_g = {fs:.6} N (the shell does not break away)", m * a1));
    }
    if m * a2 > fs {
        d.violations.push(format!("step 2: m A2 = {:.6} N exceeds mu_static N_g = {fs:.6} N (the shell would slide backward after stopping)", m * a2));
    }
    if stop_after > t2 * (1.0 + 1e-12) {
        d.violations.push(format!("the shell is still sliding at the end of the cycle (stops {stop_after:.6} s after step 1, step 2 lasts {t2:.6} s)"));
    }
    d
}

fn check_common(p: &DesignPlant, d: &mut Design) {
    let peak = d
        .relative_position_max
        .abs()
        .max(d.relative_position_min.abs());
    if peak > p.end_stop * (1.0 + 1e-12) {
        d.violations.push(format!(
            "the IM's relative position reaches {peak:.6e} m, beyond the end stop {:.6e} m",
            p.end_stop
        ));
    } else if peak > p.half_stroke * (1.0 + 1e-9) {
        d.warnings.push(format!(
            "the IM's relative position reaches {peak:.6e} m, beyond the half stroke {:.6e} m (within the end stop)",
            p.half_stroke
        ));
    }
    if let Some(amax) = p.max_acceleration {
        for (i, a) in d.accelerations.iter().enumerate() {
            if *a > amax {
                d.violations.push(format!("step {}: |A{}| = {a} m/s^2 exceeds the actuator's max_acceleration {amax} m/s^2", i + 1, i + 1));
            }
        }
    }
    if p.mu == 0.0 {
        d.violations
            .push("the ground is frictionless: the closed forms need mu > 0".into());
    }
}

/// Input of a stand-alone design (`capsubot design`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DesignSpec {
    pub plant: PlantSpec,
    /// The job's friction block; only `ground` enters the closed forms.
    pub friction: DesignFriction,
    #[serde(default)]
    pub actuator: ActuatorSpec,
    pub profile: ProfileKind,
    /// Step magnitudes [m/s^2]: four for utorque, two for contrarium.
    pub accelerations: Vec<f64>,
    /// Default `stroke_exact`.
    #[serde(default)]
    pub design: DesignKind,
    /// Relative IM position at the cycle start [m]. Default: the profile's nominal end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_relative_position: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DesignFriction {
    pub ground: FrictionSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner: Option<FrictionSpec>,
}

impl DesignSpec {
    pub fn from_json(text: &str) -> crate::Result<DesignSpec> {
        crate::spec::parse_json(text)
    }

    pub fn normalize(mut self) -> crate::Result<DesignSpec> {
        self.plant.normalize("plant")?;
        self.friction.ground.normalize("friction.ground")?;
        if let Some(inner) = &mut self.friction.inner {
            inner.normalize("friction.inner")?;
        }
        self.actuator.normalize("actuator")?;
        crate::spec::check_accelerations("accelerations", self.profile, &self.accelerations)?;
        if let Some(x) = self.start_relative_position {
            crate::spec::check_finite("start_relative_position", x)?;
            let e = self.plant.end_stop();
            if x.abs() > e {
                return Err(crate::SimError::invalid(
                    "start_relative_position",
                    format!("must lie within the end stops (|x| <= {e}), got {x}"),
                ));
            }
        }
        Ok(self)
    }

    /// Designs the cycle of a normalized spec.
    pub fn run(&self) -> Design {
        let dp = design_plant(&self.plant, &self.friction.ground, Some(&self.actuator));
        let mut d = design(
            &dp,
            self.profile,
            &self.accelerations,
            self.design,
            self.start_relative_position,
        );
        if !matches!(self.friction.ground, FrictionSpec::Coulomb { .. }) {
            d.warnings.push(format!(
                "the closed forms assume Coulomb ground friction; mu and mu_static of the {} law were used",
                self.friction.ground.model_name()
            ));
        }
        d
    }
}
