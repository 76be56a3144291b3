//! What servers rely on before they run anything: one JSON document per spec, full paths in
//! every error, plausible ranges, and footprint estimates that match what a run produces.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicU64, Ordering};

use capsubot_sim::database::{self, BuildObserver, DatabaseSpec};
use capsubot_sim::footprint;
use capsubot_sim::linearize::LinearizeSpec;
use capsubot_sim::profile::DesignSpec;
use capsubot_sim::{JobSpec, Observer, Progress, SimError, simulate_with};
use serde_json::{Value, json};

use crate::common::example;

fn job_error(text: &str) -> String {
    JobSpec::from_json(text)
        .and_then(JobSpec::normalize)
        .expect_err("must be rejected")
        .to_string()
}

fn edited(file: &str, edit: impl Fn(&mut Value)) -> String {
    let mut v: Value = serde_json::from_str(&example(file)).unwrap();
    edit(&mut v);
    v.to_string()
}

#[test]
fn trailing_data_after_the_document_is_rejected() {
    type Parse = fn(&str) -> Option<SimError>;
    let parsers: [(&str, Parse); 4] = [
        ("thesis_triangle_coulomb.json", |t| {
            JobSpec::from_json(t).err()
        }),
        ("design_utorque.json", |t| DesignSpec::from_json(t).err()),
        ("database_coulomb.json", |t| {
            DatabaseSpec::from_json(t).err()
        }),
        ("linearize_coulomb.json", |t| {
            LinearizeSpec::from_json(t).err()
        }),
    ];
    for (file, parse) in parsers {
        let text = example(file);
        assert!(
            parse(&format!("{text} \n\t")).is_none(),
            "{file}: whitespace is fine"
        );
        for bad in [format!("{text} xyz"), format!("{text}{text}")] {
            let msg = parse(&bad)
                .expect("trailing data must be rejected")
                .to_string();
            assert!(
                msg.starts_with("(document): invalid JSON: trailing characters at line"),
                "{file}: {msg}"
            );
        }
    }
}

#[test]
fn syntax_errors_name_line_and_column() {
    let msg = job_error("{\n  \"name\": \"x\",\n  \"plant\": {\"capsule_mass\": 0.3,,}\n}");
    assert!(
        msg.starts_with("(document): invalid JSON:") && msg.contains("line 3 column"),
        "{msg}"
    );
    let msg = job_error("{\"name\": ");
    assert!(
        msg.contains("EOF") && msg.contains("line 1 column"),
        "{msg}"
    );
}

#[test]
fn errors_inside_friction_blocks_name_the_field() {
    let cases = [
        (
            "/friction/inner/mu",
            json!(null),
            "friction.inner.mu",
            "invalid type: null",
        ),
        (
            "/friction/ground/mu",
            json!("0.1"),
            "friction.ground.mu",
            "invalid type: string",
        ),
        (
            "/friction/ground/model",
            json!("dahl"),
            "friction.ground.model",
            "unknown variant",
        ),
    ];
    for (ptr, val, path, reason) in cases {
        let msg = job_error(&edited("thesis_triangle_coulomb.json", |v| {
            *v.pointer_mut(ptr).unwrap() = val.clone()
        }));
        assert!(msg.starts_with(&format!("{path}: ")), "{path}: {msg}");
        assert!(msg.contains(reason), "{path}: {msg}");
    }
    let msg = job_error(&edited("thesis_triangle_coulomb.json", |v| {
        v["friction"]["inner"].as_object_mut().unwrap().remove("mu");
    }));
    assert!(
        msg.starts_with("friction.inner.mu: missing field `mu`"),
        "{msg}"
    );
    // The same in the other specs that carry friction blocks.
    let msg = DesignSpec::from_json(&edited("design_utorque.json", |v| {
        v["friction"]["ground"]["mu"] = json!(null)
    }))
    .unwrap_err()
    .to_string();
    assert!(
        msg.starts_with("friction.ground.mu: invalid type: null"),
        "{msg}"
    );
}

#[test]
fn absurd_finite_values_are_rejected_with_the_range() {
    let cases = [
        (
            "/plant/capsule_mass",
            "plant.capsule_mass",
            "[1e-6, 1000] kg",
        ),
        ("/plant/gravity", "plant.gravity", "[0, 100] m/s^2"),
        ("/friction/ground/mu", "friction.ground.mu", "[0, 10] -"),
        ("/actuator/max_force", "actuator.max_force", "[1e-9, 1e6] N"),
    ];
    for (ptr, path, range) in cases {
        let msg = job_error(&edited("thesis_triangle_coulomb.json", |v| {
            match v.pointer_mut(ptr) {
                Some(slot) => *slot = json!(1e308),
                None => {
                    let (obj, key) = ptr.rsplit_once('/').unwrap();
                    v.pointer_mut(obj).unwrap()[key] = json!(1e308);
                }
            }
        }));
        assert!(
            msg.starts_with(&format!("{path}: must be within {range}, got 1000")),
            "{msg}"
        );
    }
    let msg = job_error(&edited("utorque_forward_cycle.json", |v| {
        v["motion"][0]["accelerations"] = json!([5, 1e308, 20, 5])
    }));
    assert!(
        msg.starts_with("motion[0].accelerations[1]: must be within [1e-6, 1e5] m/s^2"),
        "{msg}"
    );
    // The thesis's and the examples' values are all inside the ranges.
    for file in [
        "thesis_triangle_coulomb.json",
        "thesis_triangle_lugre.json",
        "canonical_lugre_triangle.json",
        "bench_lugre_ground_1s.json",
    ] {
        JobSpec::from_json(&example(file))
            .and_then(JobSpec::normalize)
            .unwrap_or_else(|e| panic!("{file}: {e}"));
    }
}

#[test]
fn names_are_bounded() {
    let ok = edited("utorque_forward_cycle.json", |v| {
        v["name"] = json!("é".repeat(200))
    });
    JobSpec::from_json(&ok).unwrap().normalize().unwrap();
    let msg = job_error(&edited("utorque_forward_cycle.json", |v| {
        v["name"] = json!("x".repeat(201))
    }));
    assert_eq!(msg, "name: must be at most 200 characters, got 201");
}

#[test]
fn the_ranges_table_in_the_docs_is_the_code_s() {
    let docs = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/spec-ranges.md"
    ))
    .unwrap();
    assert!(
        docs.contains(&capsubot_sim::bounds::markdown_table()),
        "docs/spec-ranges.md is out of date; regenerate its table from bounds::markdown_table()"
    );
}

/// Counts what the observer saw last.
#[derive(Default)]
struct Last(Option<Progress>);

impl Observer for Last {
    fn on_progress(&mut self, p: &Progress) -> ControlFlow<()> {
        self.0 = Some(*p);
        ControlFlow::Continue(())
    }
}

#[test]
fn footprint_estimates_match_the_run() {
    let jobs = [
        edited("utorque_forward_cycle.json", |v| {
            v["motion"][0]["cycles"] = json!(40);
        }),
        edited("utorque_forward_cycle.json", |v| {
            v["motion"][0]["cycles"] = json!(100_000);
            v["duration"] = json!(0.7);
            v["integrator"] = json!({"output_dt": 1e-4});
        }),
        example("thesis_triangle_coulomb.json"),
        example("canonical_lugre_triangle.json"),
    ];
    for text in jobs {
        let spec = JobSpec::from_json(&text).unwrap().normalize().unwrap();
        let est = footprint::estimate(&spec);
        let mut last = Last::default();
        let r = simulate_with(&spec, &mut last).unwrap();
        let samples = r.series.t.len() as u64;
        let columns = r.series.columns().len() as u64;
        let records = (r.cycles.len() + r.segments.len() + r.events.len()) as u64;
        // Samples sit at i output_dt: the count is exact, up to the final sample at t_end.
        assert!(
            est.samples.abs_diff(samples) <= 1,
            "{} vs {samples}",
            est.samples
        );
        assert_eq!(est.columns, columns);
        // Records: an upper bound. For motion jobs (known cycles, eight events a cycle)
        // within a factor of 3; for path jobs it assumes the shortest cycle of the grid
        // everywhere, while the planner picks longer cycles and holds: loose, and a record
        // is small (400 bytes) next to the series.
        assert!(est.records >= records, "{} vs {records}", est.records);
        if spec.motion.is_some() {
            assert!(
                est.records <= 3 * records + 2,
                "{} vs {records}",
                est.records
            );
        }
        // The observer's running counts end at the result's.
        let p = last.0.unwrap();
        assert_eq!(p.samples, samples);
        assert!(p.records <= records);
        // The served document is no larger than the estimate says (values, not records).
        let series_json = serde_json::to_vec(&r.series).unwrap().len() as u64;
        assert!(series_json <= samples * columns * footprint::BYTES_PER_VALUE);
    }
}

struct StopAfter {
    rows: AtomicU64,
    limit: u64,
    steps: AtomicU64,
}

impl BuildObserver for StopAfter {
    fn on_row(&self, steps: u64) -> ControlFlow<()> {
        self.steps.fetch_add(steps, Ordering::SeqCst);
        if self.rows.fetch_add(1, Ordering::SeqCst) + 1 >= self.limit {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }
}

#[test]
fn database_builds_report_rows_and_stop_when_asked() {
    let mut spec = DatabaseSpec::from_json(&example("database_coulomb.json"))
        .unwrap()
        .normalize()
        .unwrap();
    spec.source = capsubot_sim::spec::DatabaseSource::Simulated;
    spec.utorque_grid.small = [1.0, 3.0, 1.0];
    spec.utorque_grid.big = [10.0, 20.0, 5.0];
    spec.contrarium_grid = spec.utorque_grid.clone();
    let rows = footprint::database_rows(&spec.utorque_grid, &spec.contrarium_grid);
    assert_eq!(rows, 18);
    let all = StopAfter {
        rows: AtomicU64::new(0),
        limit: u64::MAX,
        steps: AtomicU64::new(0),
    };
    let db = database::build_observed(&spec, &all).unwrap();
    assert_eq!((db.utorque.len() + db.contrarium.len()) as u64, rows);
    assert_eq!(all.rows.load(Ordering::SeqCst), rows);
    assert!(
        all.steps.load(Ordering::SeqCst) >= rows,
        "every simulated row takes steps"
    );
    assert_eq!(
        db,
        database::build(&spec).unwrap(),
        "observing changes nothing"
    );
    let stop = StopAfter {
        rows: AtomicU64::new(0),
        limit: 3,
        steps: AtomicU64::new(0),
    };
    assert!(matches!(
        database::build_observed(&spec, &stop),
        Err(SimError::Cancelled { .. })
    ));
    assert!(stop.rows.load(Ordering::SeqCst) < rows);
}
