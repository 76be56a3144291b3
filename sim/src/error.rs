//! The one error type of the simulation core.
//!
//! Every variant carries the data a user needs to act on it: the JSON path of a bad field,
//! or the simulated time and state where the numerics broke down.

use thiserror::Error;

/// Everything that can go wrong in `capsubot-sim`.
#[derive(Debug, Clone, Error, PartialEq)]
pub enum SimError {
    /// A spec field is missing, malformed or out of range. `path` is the JSON path
    /// (`plant.capsule_mass`), `reason` says what is wrong and what was given.
    #[error("{path}: {reason}")]
    InvalidSpec { path: String, reason: String },

    /// A state or derivative became NaN or infinite.
    #[error(
        "non-finite value at t = {t} s (state [x_M, v_M, x_m, v_m, z_g, z_i, work, |work|] = {state:?}): {what}"
    )]
    NonFinite {
        t: f64,
        state: Vec<f64>,
        what: String,
    },

    /// The adaptive step size fell below the smallest step allowed at this time.
    #[error(
        "step size underflow at t = {t} s: h = {h} s (state {state:?}); loosen rtol/atol or use a fixed step"
    )]
    StepSizeUnderflow { t: f64, h: f64, state: Vec<f64> },

    /// More integration steps were needed than `integrator.max_steps` allows.
    #[error("step limit exceeded at t = {t} s: {steps} steps taken, limit {limit}")]
    StepLimit { t: f64, steps: u64, limit: u64 },

    /// Too many mode switches at one instant (a Zeno-like chatter of the hybrid model).
    #[error(
        "mode switching did not settle at t = {t} s after {switches} switches (state {state:?})"
    )]
    ModeChatter {
        t: f64,
        switches: u32,
        state: Vec<f64>,
    },

    /// The observer asked the run to stop (the job was cancelled).
    #[error("cancelled at t = {t} s")]
    Cancelled { t: f64 },
}

impl SimError {
    /// Shorthand used by validation code.
    pub fn invalid(path: impl Into<String>, reason: impl Into<String>) -> Self {
        SimError::InvalidSpec {
            path: path.into(),
            reason: reason.into(),
        }
    }

    /// True for errors caused by the input (the caller should answer "bad request").
    pub fn is_invalid_input(&self) -> bool {
        matches!(self, SimError::InvalidSpec { .. })
    }
}

pub type Result<T, E = SimError> = std::result::Result<T, E>;
