use capsubot_sim::spec::*;

/// Thesis Table 5.1 plant with the given load convention.
pub fn plant(load: GroundLoad) -> PlantSpec {
    PlantSpec {
        capsule_mass: 0.396,
        inner_mass: 0.05,
        half_stroke: 0.009,
        end_stop: None,
        gravity: 9.81,
        ground_load: load,
    }
}

pub fn coulomb(mu: f64) -> FrictionSpec {
    FrictionSpec::Coulomb {
        mu,
        mu_static: None,
    }
}

/// A motion job with an ideal drive.
pub fn motion_job(
    plant: PlantSpec,
    ground: FrictionSpec,
    inner: FrictionSpec,
    blocks: Vec<MotionBlock>,
) -> JobSpec {
    JobSpec {
        name: "test".into(),
        plant,
        friction: FrictionPair { ground, inner },
        actuator: ActuatorSpec::default(),
        path: None,
        motion: Some(blocks),
        input: None,
        duration: None,
        planner: PlannerSpec::default(),
        controller: ControllerSpec {
            law: ControlLaw::Ideal,
            ..ControllerSpec::default()
        },
        integrator: IntegratorSpec::default(),
        linear_comparison: None,
        sensors: None,
    }
}

pub fn block(profile: ProfileKind, acc: &[f64], design: DesignKind) -> MotionBlock {
    MotionBlock {
        profile,
        accelerations: acc.to_vec(),
        cycles: 1,
        design: Some(design),
    }
}

pub fn example(name: &str) -> String {
    std::fs::read_to_string(format!("{}/../examples/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

pub fn assert_close(what: &str, got: f64, want: f64, abs: f64, rel: f64) {
    let tol = abs + rel * want.abs();
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got:e}, want {want:e} (|diff| {:e} > tol {tol:e})",
        (got - want).abs()
    );
}

/// Largest |a_i - b_i| of two equally long columns.
pub fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
