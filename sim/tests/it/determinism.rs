//! Same spec in, same bytes out: across runs and across thread counts.

use capsubot_sim::database::{self, DatabaseSpec};
use capsubot_sim::{JobSpec, simulate};
use sha2::{Digest, Sha256};

use crate::common::example;

fn bytes(spec: &JobSpec) -> Vec<u8> {
    serde_json::to_vec(&simulate(spec).unwrap()).unwrap()
}

#[test]
fn repeated_runs_give_identical_bytes() {
    let spec = JobSpec::from_json(&example("thesis_triangle_coulomb.json")).unwrap();
    assert_eq!(bytes(&spec), bytes(&spec));
}

/// The simulated database builds its rows in parallel; 1 and 2 threads give the same bytes.
#[test]
fn simulated_database_is_independent_of_thread_count() {
    let mut spec = JobSpec::from_json(&example("canonical_lugre_triangle.json"))
        .unwrap()
        .normalize()
        .unwrap();
    spec.planner.utorque_grid.small = [2.0, 6.0, 1.0];
    spec.planner.utorque_grid.big = [12.0, 24.0, 4.0];
    spec.planner.contrarium_grid = spec.planner.utorque_grid.clone();
    let dbspec = DatabaseSpec::for_job(&spec);
    let build = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| serde_json::to_vec(&database::build(&dbspec).unwrap()).unwrap())
    };
    assert_eq!(build(1), build(2));
}

/// Golden bytes: one Coulomb cycle (only +, -, *, / and sqrt, all correctly rounded in
/// IEEE 754, so the bytes are the same on every conforming platform). A change here means
/// the numerics changed: check why before updating the hash.
#[test]
fn golden_result_hash() {
    let spec = JobSpec::from_json(&example("utorque_forward_cycle.json")).unwrap();
    let digest = Sha256::digest(bytes(&spec));
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(hex, GOLDEN);
}

const GOLDEN: &str = "63f52e2cf930b4c7a84599672eed25343b47f14abcab8485cb99fe71193404d5";
