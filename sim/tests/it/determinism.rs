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

/// A result names the normalized spec it came from, on both paths through `simulate` (a
/// motion job and a path job, whose database rows run unhashed jobs of their own).
#[test]
fn a_result_carries_the_hash_of_its_normalized_spec() {
    for name in ["utorque_forward_cycle.json", "thesis_triangle_coulomb.json"] {
        let spec = JobSpec::from_json(&example(name)).unwrap();
        let expected = spec.clone().normalize().unwrap().hash();
        assert_eq!(expected.len(), 64, "{name}: a SHA-256 in hex");
        assert_eq!(simulate(&spec).unwrap().spec_hash, expected, "{name}");
    }
}

/// Golden bytes: one Coulomb cycle (its dynamics use only +, -, *, / and sqrt, all
/// correctly rounded in IEEE 754; the step-size controller's exp and ln come from the
/// pure-Rust libm, the same on every target). A change here means the numerics changed:
/// check why, bump `ENGINE_REVISION`, and update both together.
/// The pair (engine revision, hash of the result's bytes) is pinned, so that the numerics
/// cannot change without a new revision, nor the revision without a reason. The release
/// version is blanked before hashing: a release that changes no number keeps the hash.
#[test]
fn golden_result_hash() {
    let spec = JobSpec::from_json(&example("utorque_forward_cycle.json")).unwrap();
    let mut result = simulate(&spec).unwrap();
    assert_eq!(result.engine, capsubot_sim::Engine::current());
    result.engine.version.clear();
    let digest = Sha256::digest(serde_json::to_vec(&result).unwrap());
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!((capsubot_sim::ENGINE_REVISION, hex.as_str()), GOLDEN);
}

/// `auto` on a problem that never becomes stiff is Dormand-Prince step for step: the same
/// samples, bit for bit, and the same work.
#[test]
fn auto_is_dopri5_on_a_non_stiff_job() {
    let spec = JobSpec::from_json(&example("utorque_forward_cycle.json"))
        .unwrap()
        .normalize()
        .unwrap();
    assert_eq!(spec.integrator.method, capsubot_sim::spec::Method::Auto);
    let mut explicit = spec.clone();
    explicit.integrator.method = capsubot_sim::spec::Method::Dopri5;
    let (a, d) = (simulate(&spec).unwrap(), simulate(&explicit).unwrap());
    assert_eq!(a.series, d.series);
    assert_eq!(
        (a.summary.steps, a.summary.evaluations),
        (d.summary.steps, d.summary.evaluations)
    );
    assert_eq!(a.summary.implicit_steps, 0);
}

/// Changed on 2026-12-16 (from 63f52e2c...): Dormand-Prince became first-same-as-last and
/// fills the output grid from its dense output instead of stopping on it, so the steps, the
/// evaluation count and the sampled values changed (by < 1e-10 m, within the tolerance).
/// Changed again on 2026-12-16 (from 91480881...) when `auto` became the default method: the
/// summary gained `implicit_steps` and `method_switches` and the spec echoes `"auto"`; this
/// Coulomb cycle is not stiff, so auto takes the same Dormand-Prince steps and every number
/// is unchanged.
/// Changed on 2026-12-17 (from 98d19efa...): the state at an event is now error-controlled
/// as a step of its own (the step to each of this cycle's three events is computed once more
/// with its stages and estimate: 197 -> 215 evaluations, 27 -> 28 steps) and Dormand-Prince
/// has a PI step-size controller; every sample moved by < 1e-16 (rounding).
/// Changed on 2026-12-18 (from 800601ce...): under the ideal drive Dormand-Prince takes the
/// IM's x_m and v_m in closed form instead of integrating them (`Ode::prescribed_acceleration`):
/// 28 -> 27 steps, 215 -> 219 evaluations, every sample moved by < 5e-16 (rounding). The IM's
/// velocity at the cycle's end, zero in exact arithmetic, now rounds to +1.1e-16 m/s where the
/// integrated one rounded to -3.3e-16, so the inner contact's sliding guard crosses at the
/// last step's end: the event list gains the `slide+` that every cycle's end but the run's last
/// already recorded (a 5-cycle run: 20 -> 21 events, the other 20 unchanged).
/// Changed on 2026-12-22 (from 7b6bee01..., now revision 2): the result names its engine
/// (`"engine": {"revision": 2, "version": ""}` once the version is blanked), and the step-size
/// controller's exp, ln and powf come from the pure-Rust libm instead of the platform's
/// (see the revision's entry in CHANGELOG.md for what moved).
const GOLDEN: (u32, &str) = (
    2,
    "9a92da4956de5360b187dee5267e1f0e83876a63a5f81d7b03fc7fdf88545ca7",
);

/// Numerical breakdown is an error that says where: y' = y^2 from y(0) = 1 blows up at t = 1.
#[test]
fn blow_up_and_step_underflow_report_time_and_state() {
    use capsubot_sim::SimError;
    use capsubot_sim::integrate::{Integrator, Method, Ode};
    use capsubot_sim::model::{Guards, NG, State};
    struct BlowUp;
    impl Ode for BlowUp {
        fn rhs(&self, _t: f64, y: &State) -> State {
            let mut d = [0.0; 8];
            d[0] = y[0] * y[0];
            d
        }
        fn guards(&self, _t: f64, _y: &State) -> Guards {
            [f64::INFINITY; NG]
        }
        fn watch(&self, _y: &State) -> f64 {
            1.0
        }
    }
    let mut y = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let mut t = 0.0;
    let e = Integrator::new(Method::Rk4 { dt: 0.01 }, 1_000_000)
        .advance(&BlowUp, &mut t, &mut y, 2.0, None)
        .unwrap_err();
    match e {
        SimError::NonFinite { t, ref state, .. } => {
            assert!(t > 0.9 && t < 1.1, "{e}");
            assert!(state[0] > 10.0, "{e}");
        }
        other => panic!("expected NonFinite, got {other}"),
    }
    let mut y = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let mut t = 0.0;
    let e = Integrator::new(
        Method::Dopri5 {
            rtol: 1e-10,
            atol: 1e-12,
            max_step: 0.1,
        },
        1_000_000,
    )
    .advance(&BlowUp, &mut t, &mut y, 2.0, None)
    .unwrap_err();
    assert!(
        matches!(e, SimError::StepSizeUnderflow { t, .. } | SimError::NonFinite { t, .. } if t > 0.99 && t < 1.0 + 1e-9),
        "{e}"
    );
    assert!(e.to_string().contains("t = 0.99"), "{e}");
}

/// Table 5.2's LuGre values are flagged, and (as docs/equations.md derives from the momentum
/// balance) the capsule cannot crawl with them: it stays within 2 mm of the start (it only
/// drifts as the initial bristle deflections z0 relax), against the 25 mm the path asks for.
#[test]
fn thesis_lugre_parameters_are_flagged_and_do_not_crawl() {
    let spec = JobSpec::from_json(&example("thesis_triangle_lugre.json")).unwrap();
    let r = simulate(&spec).unwrap();
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("implausible LuGre parameters")),
        "{:?}",
        r.warnings
    );
    let far = r
        .series
        .capsule_position
        .iter()
        .fold(0.0f64, |a, x| a.max(x.abs()));
    assert!(far < 2e-3, "{far}");
}
