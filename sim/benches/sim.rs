//! Criterion benchmarks: integration steps per second for each friction model (reported as
//! elements/s = steps/s), whole jobs, and the per-job handling around a tiny job. Run:
//! `cargo bench -p capsubot-sim --bench sim`.

use std::hint::black_box;

use capsubot_sim::simulate;
use capsubot_sim::spec::{FrictionSpec, JobSpec};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

fn example(name: &str) -> JobSpec {
    let text =
        std::fs::read_to_string(format!("{}/../examples/{name}", env!("CARGO_MANIFEST_DIR")))
            .unwrap();
    JobSpec::from_json(&text).unwrap().normalize().unwrap()
}

fn friction_models(c: &mut Criterion) {
    let base = example("bench_lugre_ground_1s.json");
    let models = [
        ("none", FrictionSpec::None {}),
        (
            "coulomb",
            FrictionSpec::Coulomb {
                mu: 0.1,
                mu_static: Some(0.15),
            },
        ),
        (
            "stribeck",
            FrictionSpec::Stribeck {
                mu: 0.1,
                mu_static: Some(0.15),
                stribeck_velocity: 1e-3,
                delta: 2.0,
                viscous: 0.4,
            },
        ),
        ("lugre", base.friction.ground.clone()),
    ];
    let mut group = c.benchmark_group("one_second_of_utorque");
    for (name, ground) in models {
        let mut spec = base.clone();
        spec.friction.ground = ground;
        let steps = simulate(&spec).unwrap().summary.steps;
        group.throughput(Throughput::Elements(steps));
        group.bench_function(format!("ground_{name}"), |b| {
            b.iter(|| simulate(black_box(&spec)).unwrap())
        });
    }
    group.finish();
}

fn whole_jobs(c: &mut Criterion) {
    let mut group = c.benchmark_group("job");
    group.sample_size(10);
    for name in [
        "thesis_triangle_coulomb.json",
        "canonical_lugre_triangle.json",
    ] {
        let spec = example(name);
        let steps = simulate(&spec).unwrap().summary.steps;
        group.throughput(Throughput::Elements(steps));
        group.bench_function(name.trim_end_matches(".json"), |b| {
            b.iter(|| simulate(black_box(&spec)).unwrap())
        });
    }
    group.finish();
}

/// What the service does per job besides integrating, for the tiny job: parse + normalize the
/// spec, hash it, and serialize the result document it stores.
fn per_job_handling(c: &mut Criterion) {
    let text = std::fs::read_to_string(format!(
        "{}/../examples/utorque_forward_cycle.json",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let spec = JobSpec::from_json(&text).unwrap().normalize().unwrap();
    let normalized = serde_json::to_string(&spec).unwrap();
    let result = simulate(&spec).unwrap();
    let mut group = c.benchmark_group("per_job");
    group.bench_function("parse_normalize", |b| {
        b.iter(|| {
            JobSpec::from_json(black_box(&normalized))
                .unwrap()
                .normalize()
                .unwrap()
        })
    });
    group.bench_function("hash", |b| b.iter(|| black_box(&spec).hash()));
    group.bench_function("simulate", |b| {
        b.iter(|| simulate(black_box(&spec)).unwrap())
    });
    group.bench_function("result_document", |b| {
        b.iter(|| serde_json::to_vec(black_box(&result)).unwrap())
    });
    group.finish();
}

criterion_group!(benches, friction_models, whole_jobs, per_job_handling);
criterion_main!(benches);
