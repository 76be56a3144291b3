//! The physics and API tests of capsubot-sim, in one test binary.
//!
//! Every physics test compares the simulator against an independent computation (a closed
//! form, a second method, a conservation law) with the tolerance stated next to it.

// The platform's functions serve as the independent reference here; the core itself uses
// crate::math (sim/clippy.toml).
#![allow(clippy::disallowed_methods)]

mod admission;
mod common;
mod determinism;
mod fit;
mod friction;
mod input;
mod integrator;
mod jacobian;
mod layers;
mod linear;
mod linearization;
mod planning;
mod polling;
mod profiles;
mod rigs;
mod sampled;
mod schema;
mod validation;
