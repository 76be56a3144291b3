use capsubot_sim::*;
#[test]
fn scratch() {
    for f in ["../examples/utorque_forward_cycle.json", "../examples/thesis_triangle_coulomb.json"] {
        let spec = JobSpec::from_json(&std::fs::read_to_string(f).unwrap()).unwrap();
        let r = simulate(&spec).unwrap();
        let mut s = serde_json::to_value(&r.summary).unwrap();
        println!("{f}: {}", serde_json::to_string_pretty(&s).unwrap());
        println!("cycles {:?}", r.cycles.iter().take(3).collect::<Vec<_>>());
        println!("events {:?}", r.events.iter().take(12).collect::<Vec<_>>());
        println!("warnings {:?}", r.warnings);
        s = serde_json::Value::Null; let _ = s;
    }
}
