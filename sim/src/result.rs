//! What a run produces. Serialized with serde_json, whose float formatting is the shortest
//! round-trip form: the same run gives the same bytes.

use serde::{Deserialize, Serialize};

use crate::spec::ProfileKind;

/// The engine that made a result: [`crate::ENGINE_REVISION`] and [`crate::ENGINE_VERSION`].
/// A result stored before results named their engine reads as revision 1, version 0.1.0
/// (the only release of revision 1).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Engine {
    pub revision: u32,
    pub version: String,
}

impl Engine {
    /// This build's engine.
    pub fn current() -> Engine {
        Engine {
            revision: crate::ENGINE_REVISION,
            version: crate::ENGINE_VERSION.to_string(),
        }
    }

    /// The engine of a revision as stored: `version` when the store kept it, else the
    /// version revision 1 shipped in (later revisions always store theirs).
    pub fn stored(revision: u32, version: Option<String>) -> Engine {
        Engine {
            revision,
            version: version.unwrap_or_else(|| "0.1.0".to_string()),
        }
    }
}

impl Default for Engine {
    /// What a result without an `engine` field was made by.
    fn default() -> Engine {
        Engine::stored(1, None)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimResult {
    /// SHA-256 of the normalized spec.
    pub spec_hash: String,
    /// The engine that made this result.
    #[serde(default)]
    pub engine: Engine,
    pub summary: Summary,
    /// One row per executed cycle.
    pub cycles: Vec<CycleRecord>,
    /// One row per planner segment (path jobs).
    pub segments: Vec<SegmentRecord>,
    /// Mode switches: stick/slip, end-stop contacts, actuator saturation.
    pub events: Vec<EventRecord>,
    pub warnings: Vec<String>,
    pub series: Series,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Simulated time [s].
    pub duration: f64,
    #[serde(rename = "final")]
    pub final_state: FinalState,
    /// True extremes of x_m - x_M [m], located where the relative velocity crosses zero.
    pub relative_position_min: f64,
    pub relative_position_max: f64,
    /// Largest |F| [N] at any step end, event or sample.
    pub peak_force: f64,
    /// Net actuator work, integral of F (v_m - v_M) dt [J].
    pub energy: f64,
    /// Integral of |F (v_m - v_M)| dt [J]: the work without regeneration.
    pub energy_absolute: f64,
    /// Time the actuator spent saturated [s].
    pub saturated_time: f64,
    /// Accepted and rejected integration steps, right-hand-side evaluations, located events.
    pub steps: u64,
    pub rejected_steps: u64,
    pub evaluations: u64,
    pub event_count: u64,
    /// Accepted steps taken by RODAS4 (method `rodas4`: all; `auto`: its stiff stretches).
    /// (Absent, so 0, in results stored before it existed.)
    #[serde(default)]
    pub implicit_steps: u64,
    /// Switches between Dormand-Prince and RODAS4 (method `auto`).
    #[serde(default)]
    pub method_switches: u64,
    /// Capsule against the desired path (path jobs), over the output samples.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracking: Option<Tracking>,
    /// IM against its desired trajectory (controlled drives), over the output samples.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub inner_tracking: Option<InnerTracking>,
    /// The linearized model against this run (jobs with `linear_comparison`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linear_comparison: Option<LinearComparison>,
}

/// The linear model's capsule position against the nonlinear run's, over the output samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearComparison {
    /// Largest |x_M - x_M,linear| [m].
    pub max_abs_difference: f64,
    /// RMS of x_M - x_M,linear [m].
    pub rms_difference: f64,
    /// A tenth of the stroke (0.2 half_stroke) [m].
    pub threshold: f64,
    /// First sample time [s] where |x_M - x_M,linear| exceeds `threshold`; absent when it never does.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exceeds_threshold_at: Option<f64>,
    /// The linear model's capsule position at the end [m].
    pub final_capsule_position: f64,
    /// Eigenvalues of the linear model's A as [re, im] [1/s], sorted.
    pub eigenvalues: Vec<[f64; 2]>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FinalState {
    /// [m]
    pub capsule_position: f64,
    /// [m/s]
    pub capsule_velocity: f64,
    /// [m]
    pub inner_position: f64,
    /// [m/s]
    pub inner_velocity: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Tracking {
    /// RMS of x_M - x_d over the samples [m].
    pub rms_error: f64,
    /// Largest |x_M - x_d| over the samples [m].
    pub max_abs_error: f64,
    /// x_M - x_d at the end [m].
    pub final_error: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InnerTracking {
    /// RMS of x_m - x_md over the samples [m].
    pub rms_error: f64,
    /// Largest |x_m - x_md| over the samples [m].
    pub max_abs_error: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CycleRecord {
    pub profile: ProfileKind,
    /// Step acceleration magnitudes [m/s^2].
    pub accelerations: Vec<f64>,
    /// Start time [s].
    pub start: f64,
    /// Designed duration [s].
    pub duration: f64,
    /// Step durations actually run [s] (designed from the relative position at the start).
    pub step_durations: Vec<f64>,
    /// Simulated shell displacement over the cycle [m].
    pub capsule_displacement: f64,
    /// Displacement the design predicted [m].
    pub nominal_displacement: f64,
    /// Relative IM position at the cycle start [m].
    pub relative_position_start: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentRecord {
    pub index: usize,
    /// Segment start and end [s].
    pub start: f64,
    pub end: f64,
    /// Desired mean velocity (4.12)/(4.13) [m/s].
    pub desired_velocity: f64,
    /// Mean velocity the chosen plan nominally gives [m/s].
    pub chosen_velocity: f64,
    /// Utorque profile used (or null when holding still).
    pub profile: Option<ProfileKind>,
    /// Index of the chosen database row, null when holding still.
    pub row: Option<usize>,
    /// Utorque cycles run.
    pub cycles: u32,
    /// A contrarium cycle was inserted to move the IM to the other end.
    pub contrarium: bool,
    /// Shell position at the segment start and end [m].
    pub capsule_start: f64,
    pub capsule_end: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    /// [s]
    pub t: f64,
    /// `ground`, `inner`, `end_stop` or `actuator`.
    pub contact: String,
    /// New mode: `stick`, `slide+`, `slide-`, `locked_front`, `locked_back`, `free`,
    /// `saturated+`, `saturated-`, `unsaturated`, `impact`.
    pub mode: String,
    /// Impact speed [m/s] for `impact`, else absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speed: Option<f64>,
}

/// Columns sampled every `integrator.output_dt` at t_i = i output_dt.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Series {
    /// [s]
    pub t: Vec<f64>,
    /// [m]
    pub capsule_position: Vec<f64>,
    /// [m/s]
    pub capsule_velocity: Vec<f64>,
    /// [m/s^2]
    pub capsule_acceleration: Vec<f64>,
    /// [m]
    pub inner_position: Vec<f64>,
    /// [m/s]
    pub inner_velocity: Vec<f64>,
    /// [m/s^2]
    pub inner_acceleration: Vec<f64>,
    /// Desired path (path jobs) or nominal shell trajectory (motion jobs) [m].
    pub capsule_position_desired: Vec<f64>,
    /// [m]
    pub inner_position_desired: Vec<f64>,
    /// Actuator force [N].
    pub force: Vec<f64>,
    /// LuGre bristle deflections [m], present for LuGre contacts.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ground_bristle: Option<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub inner_bristle: Option<Vec<f64>>,
    /// What the sampled controller read of the IM position, held between samples [m]
    /// (jobs with `sensors.inner_position`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner_position_measured: Option<Vec<f64>>,
    /// The linear model under the same force (jobs with `linear_comparison`) [m], [m/s].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capsule_position_linear: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capsule_velocity_linear: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner_position_linear: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inner_velocity_linear: Option<Vec<f64>>,
}

impl Series {
    /// Column names and columns, in CSV order.
    pub fn columns(&self) -> Vec<(&'static str, &[f64])> {
        let mut cols: Vec<(&'static str, &[f64])> = vec![
            ("t", &self.t),
            ("capsule_position", &self.capsule_position),
            ("capsule_velocity", &self.capsule_velocity),
            ("capsule_acceleration", &self.capsule_acceleration),
            ("inner_position", &self.inner_position),
            ("inner_velocity", &self.inner_velocity),
            ("inner_acceleration", &self.inner_acceleration),
            ("capsule_position_desired", &self.capsule_position_desired),
            ("inner_position_desired", &self.inner_position_desired),
            ("force", &self.force),
        ];
        if let Some(z) = &self.ground_bristle {
            cols.push(("ground_bristle", z));
        }
        if let Some(z) = &self.inner_bristle {
            cols.push(("inner_bristle", z));
        }
        for (name, col) in [
            ("inner_position_measured", &self.inner_position_measured),
            ("capsule_position_linear", &self.capsule_position_linear),
            ("capsule_velocity_linear", &self.capsule_velocity_linear),
            ("inner_position_linear", &self.inner_position_linear),
            ("inner_velocity_linear", &self.inner_velocity_linear),
        ] {
            if let Some(c) = col {
                cols.push((name, c));
            }
        }
        cols
    }

    /// The SI unit of a column of [`Series::columns`], by name (`None` for an unknown name).
    pub fn unit(name: &str) -> Option<&'static str> {
        Some(match name {
            "t" => "s",
            "capsule_position"
            | "inner_position"
            | "capsule_position_desired"
            | "inner_position_desired"
            | "ground_bristle"
            | "inner_bristle"
            | "inner_position_measured"
            | "capsule_position_linear"
            | "inner_position_linear" => "m",
            "capsule_velocity"
            | "inner_velocity"
            | "capsule_velocity_linear"
            | "inner_velocity_linear" => "m/s",
            "capsule_acceleration" | "inner_acceleration" => "m/s^2",
            "force" => "N",
            _ => return None,
        })
    }

    /// Rebuilds a series from named columns (the inverse of [`Series::columns`]).
    pub fn from_columns(cols: Vec<(String, Vec<f64>)>) -> Result<Series, String> {
        let mut s = Series::default();
        for (name, col) in cols {
            let slot = match name.as_str() {
                "t" => &mut s.t,
                "capsule_position" => &mut s.capsule_position,
                "capsule_velocity" => &mut s.capsule_velocity,
                "capsule_acceleration" => &mut s.capsule_acceleration,
                "inner_position" => &mut s.inner_position,
                "inner_velocity" => &mut s.inner_velocity,
                "inner_acceleration" => &mut s.inner_acceleration,
                "capsule_position_desired" => &mut s.capsule_position_desired,
                "inner_position_desired" => &mut s.inner_position_desired,
                "force" => &mut s.force,
                "ground_bristle" => s.ground_bristle.get_or_insert_with(Vec::new),
                "inner_bristle" => s.inner_bristle.get_or_insert_with(Vec::new),
                "inner_position_measured" => s.inner_position_measured.get_or_insert_with(Vec::new),
                "capsule_position_linear" => s.capsule_position_linear.get_or_insert_with(Vec::new),
                "capsule_velocity_linear" => s.capsule_velocity_linear.get_or_insert_with(Vec::new),
                "inner_position_linear" => s.inner_position_linear.get_or_insert_with(Vec::new),
                "inner_velocity_linear" => s.inner_velocity_linear.get_or_insert_with(Vec::new),
                other => return Err(format!("unknown series column {other}")),
            };
            *slot = col;
        }
        Ok(s)
    }

    /// The series as CSV: a header line, then one line per sample (shortest round-trip floats).
    pub fn to_csv(&self) -> String {
        let cols = self.columns();
        let mut out = String::with_capacity(self.t.len() * cols.len() * 12);
        out.push_str(&cols.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(","));
        out.push('\n');
        for i in 0..self.t.len() {
            for (j, (_, c)) in cols.iter().enumerate() {
                if j > 0 {
                    out.push(',');
                }
                out.push_str(&c[i].to_string());
            }
            out.push('\n');
        }
        out
    }
}
