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
mod math;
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
pub use result::Engine;

/// The revision of the numerics: bumped whenever the bytes of some spec's result change (a
/// step, a sample, an event, a summary field), and never otherwise. It is part of every cache
/// key (the server's dedupe key and profile-database key) and stamped into every result, so
/// that a result names the engine that made it and no cache hands out another engine's bytes.
/// The golden-hash test pins it together with the hash. History (CHANGELOG.md):
/// 1: every engine before revisions were counted (0.1.0);
/// 2: transcendental functions from the pure-Rust libm, the linear model's propagators from
///    a fixed-degree Padé exponential (0.2.0).
pub const ENGINE_REVISION: u32 = 2;

/// The crate's version (the workspace's): says which release made a result.
pub const ENGINE_VERSION: &str = env!("CARGO_PKG_VERSION");
pub use result::SimResult;
pub use simulate::{Observer, Progress, simulate, simulate_with};
pub use spec::JobSpec;
