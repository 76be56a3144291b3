//! Bad input is rejected with the JSON path of the field and the reason.

use capsubot_sim::JobSpec;
use serde_json::{Value, json};

use crate::common::example;

/// Applies `edit` to the Table 5.1 example and expects an error at `path` mentioning `reason`.
fn check(edit: impl Fn(&mut Value), path: &str, reason: &str) {
    let mut v: Value = serde_json::from_str(&example("thesis_triangle_coulomb.json")).unwrap();
    edit(&mut v);
    let err = JobSpec::from_json(&v.to_string())
        .and_then(JobSpec::normalize)
        .expect_err(&format!("{path} should be rejected"));
    let msg = err.to_string();
    assert!(
        msg.starts_with(&format!("{path}:")),
        "expected path {path}, got: {msg}"
    );
    assert!(
        msg.contains(reason),
        "expected reason '{reason}' for {path}, got: {msg}"
    );
}

fn set(ptr: &'static str, val: Value) -> impl Fn(&mut Value) {
    move |v: &mut Value| *v.pointer_mut(ptr).unwrap_or_else(|| panic!("{ptr}")) = val.clone()
}

fn insert(obj: &'static str, key: &'static str, val: Value) -> impl Fn(&mut Value) {
    move |v: &mut Value| {
        v.pointer_mut(obj)
            .unwrap()
            .as_object_mut()
            .unwrap()
            .insert(key.into(), val.clone());
    }
}

fn remove(obj: &'static str, key: &'static str) -> impl Fn(&mut Value) {
    move |v: &mut Value| {
        v.pointer_mut(obj)
            .unwrap()
            .as_object_mut()
            .unwrap()
            .remove(key);
    }
}

#[test]
fn the_example_is_valid() {
    JobSpec::from_json(&example("thesis_triangle_coulomb.json"))
        .unwrap()
        .normalize()
        .unwrap();
}

#[test]
fn every_field_is_validated() {
    check(
        set("/plant/capsule_mass", json!(-1)),
        "plant.capsule_mass",
        "must be within [1e-6, 1000] kg, got -1",
    );
    check(
        set("/plant/inner_mass", json!(0)),
        "plant.inner_mass",
        "must be within",
    );
    check(
        set("/plant/half_stroke", json!("9 mm")),
        "plant.half_stroke",
        "invalid type",
    );
    check(
        set("/plant/end_stop", json!(0.005)),
        "plant.end_stop",
        "must be >= half_stroke",
    );
    check(
        set("/plant/gravity", json!(-9.81)),
        "plant.gravity",
        "must be within",
    );
    check(
        set("/plant/ground_load", json!("moon")),
        "plant.ground_load",
        "unknown variant",
    );
    check(
        remove("/plant", "capsule_mass"),
        "plant",
        "missing field `capsule_mass`",
    );
    check(
        insert("/plant", "colour", json!("red")),
        "plant.colour",
        "unknown field `colour`",
    );
    check(
        set("/friction/ground/model", json!("ice")),
        "friction.ground.model",
        "unknown variant `ice`",
    );
    check(
        set("/friction/ground/mu", json!(-0.1)),
        "friction.ground.mu",
        "must be within",
    );
    check(
        insert("/friction/ground", "mu_static", json!(0.05)),
        "friction.ground.mu_static",
        "must be >= mu",
    );
    check(
        insert("/friction/ground", "sigma0", json!(1)),
        "friction.ground.sigma0",
        "unknown field `sigma0`",
    );
    // A frictionless contact refuses members like every other law (serde's unit variants
    // took them silently).
    check(
        set(
            "/friction/ground",
            json!({"model": "none", "mu": 0.3, "bogus": 1}),
        ),
        "friction.ground.bogus",
        "unknown field `bogus`",
    );
    check(
        set("/friction/inner/mu", json!(-1)),
        "friction.inner.mu",
        "must be within",
    );
    let stribeck = |k: &'static str, val: Value| {
        move |v: &mut Value| {
            v["friction"]["ground"] = json!({"model": "stribeck", "mu": 0.1});
            v["friction"]["ground"][k] = val.clone();
        }
    };
    check(
        stribeck("stribeck_velocity", json!(0)),
        "friction.ground.stribeck_velocity",
        "must be within",
    );
    check(
        stribeck("delta", json!(-2)),
        "friction.ground.delta",
        "must be within",
    );
    check(
        stribeck("viscous", json!(-1)),
        "friction.ground.viscous",
        "must be within",
    );
    let lugre = |k: &'static str, val: Value| {
        move |v: &mut Value| {
            v["friction"]["inner"] = json!({"model": "lugre", "mu": 0.2});
            v["friction"]["inner"][k] = val.clone();
        }
    };
    check(lugre("mu", json!(0)), "friction.inner.mu", "must be > 0");
    check(
        lugre("stribeck_velocity", json!(-1)),
        "friction.inner.stribeck_velocity",
        "must be within",
    );
    check(
        lugre("sigma0", json!(0)),
        "friction.inner.sigma0",
        "must be within",
    );
    check(
        lugre("sigma1", json!(-1)),
        "friction.inner.sigma1",
        "must be within",
    );
    check(
        lugre("sigma2", json!(-1)),
        "friction.inner.sigma2",
        "must be within",
    );
    check(lugre("z0", json!("x")), "friction.inner.z0", "invalid type");
    check(
        set("/actuator/max_force", json!(0)),
        "actuator.max_force",
        "must be within",
    );
    check(
        set("/actuator/max_acceleration", json!(-30)),
        "actuator.max_acceleration",
        "must be within",
    );
    check(
        set("/path/waypoints", json!([[0, 0]])),
        "path.waypoints",
        "at least 2 waypoints",
    );
    check(
        set("/path/waypoints", json!([[1, 0], [2, 1]])),
        "path.waypoints[0][0]",
        "start at t = 0",
    );
    check(
        set("/path/waypoints", json!([[0, 0], [8, 0.025], [8, 0]])),
        "path.waypoints[2][0]",
        "increase strictly",
    );
    check(
        set("/path/waypoints", json!([[0, 0], [8]])),
        "path.waypoints[1]",
        "invalid length",
    );
    check(
        set("/planner/segment_time", json!(0)),
        "planner.segment_time",
        "must be within",
    );
    check(
        set("/planner/feedback", json!("sideways")),
        "planner.feedback",
        "unknown variant",
    );
    check(
        set("/planner/design", json!("best")),
        "planner.design",
        "unknown variant",
    );
    check(
        set("/planner/database", json!("cloud")),
        "planner.database",
        "unknown variant",
    );
    check(
        insert("/planner", "selection", json!("random")),
        "planner.selection",
        "unknown variant",
    );
    check(
        set("/planner/utorque_grid/small", json!([1, 7, 0])),
        "planner.utorque_grid.small[2]",
        "must be within",
    );
    check(
        set("/planner/utorque_grid/big", json!([10, 5, 1])),
        "planner.utorque_grid.big[1]",
        "must be >= min",
    );
    check(
        set("/planner/contrarium_grid/small", json!([-1, 7, 0.5])),
        "planner.contrarium_grid.small[0]",
        "must be within",
    );
    check(
        set("/planner/contrarium_grid/big", json!([1, 1e5, 1])),
        "planner.contrarium_grid.big",
        "more than 10000",
    );
    check(
        set("/controller/law", json!("pid")),
        "controller.law",
        "unknown variant",
    );
    check(
        set("/controller/k1", json!(-600)),
        "controller.k1",
        "must be within",
    );
    check(
        set("/controller/k2", json!(-1)),
        "controller.k2",
        "must be within",
    );
    check(
        set("/controller/compensation", json!("magic")),
        "controller.compensation",
        "unknown variant",
    );
    check(
        set("/integrator/method", json!("euler")),
        "integrator.method",
        "unknown variant",
    );
    check(
        insert("/integrator", "dt", json!(0)),
        "integrator.dt",
        "must be within",
    );
    check(
        insert("/integrator", "rtol", json!(0)),
        "integrator.rtol",
        "must be within",
    );
    check(
        insert("/integrator", "atol", json!(-1)),
        "integrator.atol",
        "must be within",
    );
    check(
        insert("/integrator", "max_step", json!(0)),
        "integrator.max_step",
        "must be within",
    );
    check(
        set("/integrator/output_dt", json!(0)),
        "integrator.output_dt",
        "must be within",
    );
    check(
        insert("/integrator", "max_steps", json!(0)),
        "integrator.max_steps",
        "must be > 0",
    );
    check(
        insert("/integrator", "max_steps", json!(-5)),
        "integrator.max_steps",
        "invalid value",
    );
    check(
        insert("", "colour", json!("red")),
        "colour",
        "unknown field `colour`",
    );
    check(
        insert("", "duration", json!(3)),
        "duration",
        "path job ends at its last waypoint",
    );
    check(remove("", "plant"), "(document)", "missing field `plant`");
}

fn motion(edit: impl Fn(&mut Value), path: &str, reason: &str) {
    check(
        move |v: &mut Value| {
            v.as_object_mut().unwrap().remove("path");
            v["motion"] = json!([{"profile": "utorque_forward", "accelerations": [5, 20, 20, 5], "cycles": 2}]);
            edit(v);
        },
        path,
        reason,
    );
}

#[test]
fn motion_fields_are_validated() {
    motion(
        set("/motion/0/accelerations", json!([5, 20, 20])),
        "motion[0].accelerations",
        "needs 4 accelerations, got 3",
    );
    motion(
        set("/motion/0/accelerations", json!([5, -20, 20, 5])),
        "motion[0].accelerations[1]",
        "must be within",
    );
    motion(
        set("/motion/0/cycles", json!(0)),
        "motion[0].cycles",
        "must be >= 1",
    );
    motion(
        set("/motion/0/profile", json!("moonwalk")),
        "motion[0].profile",
        "unknown variant",
    );
    motion(
        insert("/motion/0", "design", json!("other")),
        "motion[0].design",
        "unknown variant",
    );
    motion(set("/motion", json!([])), "motion", "at least one block");
    motion(
        insert("", "duration", json!(-1)),
        "duration",
        "must be within",
    );
    motion(
        insert("", "path", json!({"waypoints": [[0, 0], [1, 0]]})),
        "motion",
        "not both",
    );
    check(
        remove("", "path"),
        "path",
        "needs a path, a motion or an input",
    );
}

#[test]
fn design_database_and_linearize_specs_are_validated() {
    use capsubot_sim::database::DatabaseSpec;
    use capsubot_sim::linearize::LinearizeSpec;
    use capsubot_sim::profile::DesignSpec;
    let err =
        |r: Result<(), capsubot_sim::SimError>| r.expect_err("should be rejected").to_string();
    let design = |edit: &dyn Fn(&mut Value)| {
        let mut v: Value = serde_json::from_str(&example("design_utorque.json")).unwrap();
        edit(&mut v);
        err(DesignSpec::from_json(&v.to_string())
            .and_then(DesignSpec::normalize)
            .map(|_| ()))
    };
    assert!(
        design(&|v| v["accelerations"] = json!([5, 20]))
            .starts_with("accelerations: utorque_forward needs 4")
    );
    assert!(
        design(&|v| v["accelerations"] = json!([5, 20, 0, 5]))
            .starts_with("accelerations[2]: must be within")
    );
    assert!(
        design(&|v| v["start_relative_position"] = json!(0.5))
            .starts_with("start_relative_position: must lie within")
    );
    assert!(design(&|v| v["profile"] = json!("sideways")).starts_with("profile: unknown variant"));
    assert!(
        design(&|v| v["friction"]["ground"]["mu"] = json!(-1))
            .starts_with("friction.ground.mu: must be within")
    );
    let db = |edit: &dyn Fn(&mut Value)| {
        let mut v: Value = serde_json::from_str(&example("database_coulomb.json")).unwrap();
        edit(&mut v);
        err(DatabaseSpec::from_json(&v.to_string())
            .and_then(DatabaseSpec::normalize)
            .map(|_| ()))
    };
    assert!(db(&|v| v["source"] = json!("guess")).starts_with("source: unknown variant"));
    assert!(
        db(&|v| v["utorque_grid"]["big"] = json!([10, 30, -1]))
            .starts_with("utorque_grid.big[2]: must be within")
    );
    assert!(
        db(&|v| v["plant"]["inner_mass"] = json!(-1))
            .starts_with("plant.inner_mass: must be within")
    );
    let lin = |edit: &dyn Fn(&mut Value)| {
        let mut v: Value = serde_json::from_str(&example("linearize_coulomb.json")).unwrap();
        edit(&mut v);
        err(LinearizeSpec::from_json(&v.to_string())
            .and_then(LinearizeSpec::normalize)
            .map(|_| ()))
    };
    assert!(lin(&|v| v["sharpness"] = json!(0)).starts_with("sharpness: must be within"));
    assert!(
        lin(&|v| v["operating_point"] = json!({"speed": 1}))
            .starts_with("operating_point.speed: unknown field")
    );
    assert!(
        lin(&|v| v["friction"]["ground"] = json!({"model": "stribeck", "mu": 0.1, "delta": 0.5}))
            .starts_with("friction.ground.delta: must be >= 1 to linearize")
    );
}
