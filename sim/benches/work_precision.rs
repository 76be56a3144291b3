//! Work-precision measurement of the integrators (a bench binary, not a test: wall times
//! on shared machines are noisy). Run: `cargo bench -p capsubot-sim --bench work_precision`.
//!
//! For each job, a reference run (Dopri5, rtol 1e-13) gives the final shell position; every
//! setting is then run several times and its best wall time and final-position error are
//! printed as a table. docs/integrator.md records the numbers and the defaults chosen.

use std::time::Instant;

use capsubot_sim::spec::Method;
use capsubot_sim::{JobSpec, simulate};

fn load(name: &str) -> JobSpec {
    let text =
        std::fs::read_to_string(format!("{}/../examples/{name}", env!("CARGO_MANIFEST_DIR")))
            .unwrap();
    JobSpec::from_json(&text).unwrap().normalize().unwrap()
}

fn run(spec: &JobSpec) -> (f64, f64, u64) {
    let mut best = f64::INFINITY;
    let mut x = 0.0;
    let mut steps = 0;
    for _ in 0..5 {
        let t0 = Instant::now();
        let r = simulate(spec).unwrap();
        best = best.min(t0.elapsed().as_secs_f64());
        x = r.summary.final_state.capsule_position;
        steps = r.summary.steps;
    }
    (x, best, steps)
}

fn main() {
    let filter = std::env::args().nth(1).filter(|a| !a.starts_with('-'));
    for name in [
        "bench_lugre_ground_1s.json",
        "canonical_lugre_triangle.json",
        "thesis_triangle_coulomb.json",
    ] {
        if filter.as_ref().is_some_and(|f| !name.contains(f.as_str())) {
            continue;
        }
        let base = load(name);
        let mut reference = base.clone();
        reference.integrator.method = Method::Dopri5;
        reference.integrator.rtol = 1e-13;
        reference.integrator.atol = 1e-15;
        let (x_ref, t_ref, _) = run(&reference);
        println!("\n{name}: reference x_M(end) = {x_ref:.15e} m ({t_ref:.3} s)");
        println!(
            "{:<34} {:>12} {:>10} {:>10}",
            "setting", "error [m]", "time [ms]", "steps"
        );
        for rtol in [1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11] {
            let mut s = base.clone();
            s.integrator.method = Method::Dopri5;
            s.integrator.rtol = rtol;
            s.integrator.atol = rtol * 1e-2;
            let (x, t, n) = run(&s);
            println!(
                "{:<34} {:>12.3e} {:>10.3} {:>10}",
                format!("dopri5 rtol {rtol:e} atol {:e}", rtol * 1e-2),
                (x - x_ref).abs(),
                1e3 * t,
                n
            );
        }
        for dt in [1e-4, 3e-5, 1e-5, 3e-6, 1e-6] {
            let mut s = base.clone();
            s.integrator.method = Method::Rk4;
            s.integrator.dt = dt;
            let r = std::panic::catch_unwind(|| run(&s));
            match r {
                Ok((x, t, n)) => println!(
                    "{:<34} {:>12.3e} {:>10.3} {:>10}",
                    format!("rk4 dt {dt:e}"),
                    (x - x_ref).abs(),
                    1e3 * t,
                    n
                ),
                Err(_) => println!("{:<34} {:>12}", format!("rk4 dt {dt:e}"), "failed"),
            }
        }
    }
}
