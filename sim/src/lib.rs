//! capsubot-sim: the pure simulation core of capsubot.
//!
//! A 1D capsule robot: a shell of mass M on the ground, an inner mass m driven inside it by
//! an actuator. Friction (none, Coulomb, Stribeck, LuGre) at both contacts, hard end stops,
//! the utorque and contrarium acceleration profiles, a profile database, the two-stage
//! segment planner, inner-mass control and linearization.
//!
//! Invariant: this crate does no I/O, never awaits, never reads a clock and has no global
//! state. The same normalized spec gives bit-identical results on any thread count.

pub mod bounds;
pub mod database;
pub mod error;
pub mod fit;
pub mod footprint;
pub mod friction;
pub mod integrate;
mod linear;
pub mod linearize;
pub mod model;
pub mod planner;
pub mod profile;
pub mod result;
mod runner;
pub mod scalar;
pub mod schema;
mod sensors;
pub mod simulate;
pub mod spec;

pub use error::{Result, SimError};
pub use result::SimResult;
pub use simulate::{Observer, Progress, simulate, simulate_with};
pub use spec::JobSpec;
