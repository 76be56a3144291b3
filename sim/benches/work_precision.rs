//! Work-precision measurement of the integrators (a bench binary, not a test: wall times
//! on shared machines are noisy). Run: `cargo bench -p capsubot-sim --bench work_precision`.
//!
//! For each job, a reference run (Dopri5, rtol 1e-13) gives the final shell position; every
//! setting is then run several times and its best wall time and final-position error are
//! printed as a table. docs/integrator.md records the numbers and the defaults chosen.
//!
//! Then the C floors of ../shared/perf (when that directory is there; `CAPSUBOT_PERF_DIR`
//! points elsewhere): the same work (1 s of utorque cycles, ideal drive, canonical LuGre ground
//! with sigma0 x k, sigma1 x sqrt k, k = 1, 10, 100) solved by compiled C Dormand-Prince (FSAL,
//! no output stops) and RODAS4 over the schedule of capsubot's own run, at a ladder of
//! tolerances; printed: capsubot at its defaults, the cheapest C run at equal or better error
//! (the largest error over the end times 0.5, 0.6, ..., 1 s: see `END_TIMES`), and the ratio
//! of their median wall times, and in parentheses the ratio to the C's time at capsubot's
//! error exactly (log-log between that run and the looser one before it).
//! `cargo bench ... -- c_floors` runs only that.

// Error ratios and log-log interpolation of the measurements, not the core's numerics.
#![allow(clippy::disallowed_methods)]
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
    if filter.as_deref() == Some("unscaled_triangle") {
        return unscaled_triangle();
    }
    if filter.as_deref() != Some("c_floors") {
        examples(filter.as_deref());
        unscaled_triangle();
    }
    c_floors();
}

/// The canonical triangle with the unscaled 1995 LuGre values on both contacts (sigma0 =
/// 1e5 N/m, sigma1 = 316 N s/m, sigma2 = 0.4 N s/m): the stiffest setting of
/// docs/integrator.md, whole job (its simulated database included), best of 5, each method
/// at its default tolerances. `cargo bench ... -- unscaled_triangle` runs only this.
fn unscaled_triangle() {
    let mut base = load("canonical_lugre_triangle.json");
    for f in [&mut base.friction.ground, &mut base.friction.inner] {
        if let capsubot_sim::spec::FrictionSpec::Lugre {
            sigma0,
            sigma1,
            sigma2,
            ..
        } = f
        {
            (*sigma0, *sigma1, *sigma2) = (1e5, 316.0, 0.4);
        }
    }
    println!("\nunscaled canonical LuGre triangle (sigma0 = 1e5 N/m on both contacts), best of 5:");
    println!(
        "{:<10} {:>10} {:>22} {:>10}",
        "method", "time [s]", "x_M(end) [m]", "steps"
    );
    for method in [Method::Auto, Method::Rodas4, Method::Dopri5] {
        let mut s = base.clone();
        s.integrator.method = method;
        let (x, t, n) = run(&s);
        let name = format!("{method:?}").to_lowercase();
        println!("{name:<10} {t:>10.3} {x:>22.15e} {n:>10}");
    }
}

fn examples(filter: Option<&str>) {
    for name in [
        "bench_lugre_ground_1s.json",
        "canonical_lugre_triangle.json",
        "thesis_triangle_coulomb.json",
    ] {
        if filter.is_some_and(|f| !name.contains(f)) {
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
        let settings = [1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11]
            .map(|rtol| (Method::Dopri5, rtol))
            .into_iter()
            .chain([1e-6, 1e-8, 1e-10].map(|rtol| (Method::Rodas4, rtol)))
            .chain([1e-6, 1e-8, 1e-10].map(|rtol| (Method::Auto, rtol)));
        for (method, rtol) in settings {
            let mut s = base.clone();
            s.integrator.method = method;
            s.integrator.rtol = rtol;
            s.integrator.atol = rtol * 1e-2;
            let (x, t, n) = run(&s);
            let name = format!("{method:?}").to_lowercase();
            println!(
                "{:<34} {:>12.3e} {:>10.3} {:>10}",
                format!("{name} rtol {rtol:e} atol {:e}", rtol * 1e-2),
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

/// The job of the C floors at stiffness `k` (their constants: M = 0.396 kg, m = 0.05 kg, the
/// ground loaded by the shell alone, F_c = 0.1 M g, F_s = 1.5 F_c, v_s = 1e-3 m/s, sigma0 =
/// 1e5 F_c k [N/m], sigma1 = sqrt(1e5 k) F_c [N s/m], sigma2 = 0.4 F_c [N s/m]).
fn floor_job(k: f64) -> JobSpec {
    let fc = 0.1 * 0.396 * 9.81;
    let text = serde_json::json!({
        "name": format!("C floor job, k = {k}"),
        "plant": {"capsule_mass": 0.396, "inner_mass": 0.05, "half_stroke": 0.009, "ground_load": "shell"},
        "friction": {
            "ground": {"model": "lugre", "mu": 0.1, "mu_static": 0.15, "stribeck_velocity": 1e-3,
                       "sigma0": 1e5 * fc * k, "sigma1": (1e5 * k).sqrt() * fc, "sigma2": 0.4 * fc},
            "inner": {"model": "none"}
        },
        "motion": [{"profile": "utorque_forward", "accelerations": [4, 22, 22, 4], "cycles": 6}],
        "duration": 1.0,
        "controller": {"law": "ideal"},
    })
    .to_string();
    JobSpec::from_json(&text).unwrap().normalize().unwrap()
}

/// The end times [s] whose largest error is a run's error in the C-floor comparison: the
/// job (1 s) and five cuts of it.
const END_TIMES: [f64; 6] = [0.5, 0.6, 0.7, 0.8, 0.9, 1.0];

/// Median wall time [s] of `f` over `n` runs, and its last value.
fn median<T>(n: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut times = Vec::with_capacity(n);
    let mut last = None;
    for _ in 0..n {
        let t0 = Instant::now();
        last = Some(std::hint::black_box(f()));
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    (times[n / 2], last.unwrap())
}

fn c_floors() {
    let dir = std::env::var("CAPSUBOT_PERF_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|_| {
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/perf")
        });
    if !dir.join("lugre_dopri5.c").exists() {
        println!("\n(no C floors: {} has no lugre_dopri5.c)", dir.display());
        return;
    }
    let out = std::env::temp_dir().join(format!("capsubot-perf-{}", std::process::id()));
    std::fs::create_dir_all(&out).unwrap();
    for prog in ["lugre_dopri5", "lugre_rodas4"] {
        let ok = std::process::Command::new("cc")
            .args(["-O2", "-o"])
            .arg(out.join(prog))
            .arg(dir.join(format!("{prog}.c")))
            .arg("-lm")
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "cc could not build {prog}");
    }
    println!(
        "\nC floors (median wall time per run of the 1 s job; C: median of 11 self-timings of 20 runs; error = the largest |x_M(T) - reference(T)| over T = 0.5, 0.6, ..., 1 s; reference: capsubot dopri5 rtol 1e-13)"
    );
    println!(
        "| k | capsubot auto (the default): error [m] / time [ms] / steps (implicit, switches) | capsubot dopri5 | capsubot rodas4 | auto / the better of the two | C Dopri5 FSAL at equal or better error: rtol / error / time [ms] | auto / C Dopri5 (at equal error, interpolated) | C RODAS4 at equal or better error | auto / C RODAS4 (at equal error) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for k in [1.0, 10.0, 100.0] {
        let spec = floor_job(k);
        // Accuracy is the largest error over several end times, not the error at one: near
        // the tolerance an end point's error is a signed sum of local errors, not monotone
        // in rtol, and it moves tenfold under a rounding-level change of the input (the C
        // Dopri5 at k = 1 ended 3.8e-12 m off at rtol 1e-8 and 7.8e-11 m at 3e-9; over
        // these six ends its largest errors are 1.5e-10 and 7.9e-11 m).
        let ends: Vec<(f64, f64, std::path::PathBuf)> = END_TIMES
            .iter()
            .map(|&end| {
                let mut tight = spec.clone();
                tight.duration = Some(end);
                tight.integrator.method = Method::Dopri5;
                tight.integrator.rtol = 1e-13;
                tight.integrator.atol = 1e-16;
                let reference = simulate(&tight).unwrap();
                let schedule = out.join(format!("schedule-{k}-{end}.txt"));
                std::fs::write(&schedule, schedule_of(&reference)).unwrap();
                (
                    end,
                    reference.summary.final_state.capsule_position,
                    schedule,
                )
            })
            .collect();
        let measure = |method: Method| {
            let mut s = spec.clone();
            s.integrator.method = method;
            let (t, r) = median(21, || simulate(&s).unwrap());
            let err = ends
                .iter()
                .map(|(end, x_ref, _)| {
                    let mut cut = s.clone();
                    cut.duration = Some(*end);
                    let x = simulate(&cut).unwrap().summary.final_state.capsule_position;
                    (x - x_ref).abs()
                })
                .fold(0.0, f64::max);
            (t, err, r.summary)
        };
        assert_eq!(spec.integrator.method, Method::Auto, "auto is the default");
        let (t_ours, err_ours, auto) = measure(Method::Auto);
        let (t_dp, err_dp, dp) = measure(Method::Dopri5);
        let (t_ro, err_ro, ro) = measure(Method::Rodas4);
        // (rtol, error, time) of the cheapest C run at least as accurate as ours, and the C's
        // time at our error exactly: interpolated in log-log between that run and the looser
        // one before it (a rung of the ladder is a factor of ~1.25 in cost, so "equal or
        // better" alone overstates the C's cost by up to that much).
        let floor = |prog: &str, fsal: bool| -> Option<(f64, f64, f64, f64)> {
            // The program times its own repetitions (no process start-up in the time).
            let run = |schedule: &std::path::Path, rtol: f64, reps: u32| {
                let mut cmd = std::process::Command::new(out.join(prog));
                cmd.arg(schedule).args([
                    format!("{rtol:e}"),
                    format!("{:e}", rtol * 1e-2),
                    "1e-2".into(),
                    reps.to_string(),
                ]);
                if fsal {
                    cmd.args(["1", &k.to_string(), "3", "0"]);
                } else {
                    cmd.arg(k.to_string());
                }
                let v: serde_json::Value =
                    serde_json::from_slice(&cmd.output().unwrap().stdout).unwrap();
                (
                    v["xM"].as_f64().unwrap(),
                    v["wall_per_run_s"].as_f64().unwrap(),
                )
            };
            // Timed on the whole second, the job capsubot is timed on.
            let full = &ends.last().expect("1 s is an end time").2;
            let time = |rtol: f64| {
                let mut times: Vec<f64> = (0..11).map(|_| run(full, rtol, 20).1).collect();
                times.sort_by(f64::total_cmp);
                times[5]
            };
            let mut looser: Option<(f64, f64)> = None;
            // From loose to tight: the first run at least as accurate as ours is the cheapest.
            for rtol in [
                1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10, 3e-11, 1e-11, 1e-12,
            ] {
                let err = ends
                    .iter()
                    .map(|(_, x_ref, schedule)| (run(schedule, rtol, 1).0 - x_ref).abs())
                    .fold(0.0, f64::max);
                if err <= err_ours {
                    let t = time(rtol);
                    let at_ours = match looser {
                        // The looser run missed ours: e0 > err_ours >= err.
                        Some((rtol0, e0)) if err > 0.0 => {
                            let t0 = time(rtol0);
                            let f = (err_ours / e0).ln() / (err / e0).ln();
                            (t0.ln() + f * (t / t0).ln()).exp()
                        }
                        _ => t,
                    };
                    return Some((rtol, err, t, at_ours));
                }
                looser = Some((rtol, err));
            }
            None
        };
        let cell = |f: Option<(f64, f64, f64, f64)>| match f {
            Some((rtol, err, t, at_ours)) => (
                format!("{rtol:e} / {err:.1e} / {:.3}", 1e3 * t),
                format!("{:.2}x ({:.2}x)", t_ours / t, t_ours / at_ours),
            ),
            None => ("not reached".into(), "-".into()),
        };
        let (c_dp, c_dp_ratio) = cell(floor("lugre_dopri5", true));
        let (c_ro, c_ro_ratio) = cell(floor("lugre_rodas4", false));
        println!(
            "| {k} | {err_ours:.1e} / {:.3} / {} ({}, {}) | {err_dp:.1e} / {:.3} / {} | {err_ro:.1e} / {:.3} / {} | {:.2}x | {c_dp} | {c_dp_ratio} | {c_ro} | {c_ro_ratio} |",
            1e3 * t_ours,
            auto.steps,
            auto.implicit_steps,
            auto.method_switches,
            1e3 * t_dp,
            dp.steps,
            1e3 * t_ro,
            ro.steps,
            t_ours / t_dp.min(t_ro),
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// The run's inner-mass acceleration as `t0 t1 a` lines [s, s, m/s^2]: each utorque_forward
/// cycle's four steps (signs +, -, -, +), cut at the run's end, then a = 0 to the end.
fn schedule_of(r: &capsubot_sim::SimResult) -> String {
    let end = r.summary.duration;
    let mut lines = String::new();
    let mut t = 0.0;
    for c in &r.cycles {
        assert!((c.start - t).abs() < 1e-12, "contiguous cycles");
        t = c.start;
        for (i, (d, a)) in c.step_durations.iter().zip(&c.accelerations).enumerate() {
            if t >= end {
                return lines;
            }
            let sign = if i == 1 || i == 2 { -1.0 } else { 1.0 };
            let t1 = (t + d).min(end);
            lines.push_str(&format!("{t:.17e} {t1:.17e} {:.17e}\n", sign * a));
            t = t1;
        }
    }
    if t < end {
        lines.push_str(&format!("{t:.17e} {end:.17e} 0\n"));
    }
    lines
}
