//! Friction identification: parameters of a simulated experiment with seeded measurement
//! noise are recovered within their standard errors; a parameter the data cannot see is
//! reported as not identifiable; validation names the field.

use capsubot_sim::fit::{FitSpec, fit};
use capsubot_sim::{JobSpec, SimError, simulate};
use serde_json::{Value, json};

use crate::common::example;

/// Seeded standard normals (SplitMix64 + Box-Muller), independent of the core's generator.
fn normals(seed: u64, n: usize) -> Vec<f64> {
    let mut state = seed;
    let mut next = || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        (((z ^ (z >> 31)) >> 11) + 1) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let (a, b) = (next(), next());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        })
        .collect()
}

/// The replayed-force example on a Stribeck ground with a viscous term: the "true"
/// experiment.
fn experiment(mu: f64, viscous: f64) -> Value {
    let mut v: Value = serde_json::from_str(&example("replay_force.json")).unwrap();
    v["friction"]["ground"] = json!({"model": "stribeck", "mu": mu, "mu_static": 0.15,
                                     "stribeck_velocity": 1e-3, "viscous": viscous});
    // Bang-bang pushes strong enough to slide the shell (|F - f_i| > mu_static N).
    v["input"]["force"] = json!([
        [0.0, 0.02, 1.2],
        [0.02, 0.06, -1.2],
        [0.06, 0.08, 1.2],
        [0.08, 0.12, 0.0]
    ]);
    v
}

/// Measured data: the true run's capsule position every 2 ms plus N(0, sd^2) noise.
fn measured(job: &Value, sd: f64, seed: u64) -> Value {
    let r = simulate(&JobSpec::from_json(&job.to_string()).unwrap()).unwrap();
    let s = &r.series;
    let keep: Vec<usize> = (0..s.t.len()).step_by(2).collect();
    let noise = normals(seed, keep.len());
    json!({
        "t": keep.iter().map(|&i| s.t[i]).collect::<Vec<_>>(),
        "capsule_position": keep.iter().zip(&noise).map(|(&i, n)| s.capsule_position[i] + sd * n).collect::<Vec<_>>(),
    })
}

fn fit_spec(job: Value, data: Value, parameters: Value) -> FitSpec {
    FitSpec::from_json(&json!({"job": job, "data": data, "parameters": parameters}).to_string())
        .unwrap()
}

/// mu = 0.1 and viscous = 0.3 N s/m from a start at 0.05 and 1.0, with 10 um of noise on
/// 101 points: each estimate within three standard errors of the truth, the residual RMS
/// the noise's to 20 %, converged. The same fit on two threads and on one is bit-identical.
/// Over ten noise seeds the errors in standard errors, z = (estimate - truth) / se, have a
/// mean within +-0.95 (3 / sqrt 10) and an RMS within [0.5, 1.6]: the standard errors are
/// the estimates' spread, not a formality.
#[test]
fn known_parameters_are_recovered_within_their_standard_errors() {
    let (mu, viscous, sd) = (0.1, 0.3, 1e-5);
    let truth = experiment(mu, viscous);
    let data = measured(&truth, sd, 11);
    let spec = fit_spec(
        experiment(0.05, 1.0),
        data,
        json!({"friction.ground.mu": {"initial": 0.05, "min": 0.01, "max": 0.15},
               "friction.ground.viscous": {"initial": 1.0, "min": 0.0, "max": 10.0}}),
    );
    let r = fit(&spec).unwrap();
    assert!(r.converged, "{}", r.message);
    for (name, want) in [
        ("friction.ground.mu", mu),
        ("friction.ground.viscous", viscous),
    ] {
        let got = r.parameters[name];
        let se = r.standard_errors[name].unwrap();
        assert!(se > 0.0 && se < 0.1 * want, "{name}: se {se}");
        assert!(
            (got - want).abs() < 3.0 * se,
            "{name}: {got} vs {want} (se {se})"
        );
    }
    assert!(
        (r.residual_rms / sd - 1.0).abs() < 0.2,
        "rms {}",
        r.residual_rms
    );
    assert_eq!(r.names.len(), 2);
    assert!((r.correlation[0][0].unwrap() - 1.0).abs() < 1e-12);
    assert_eq!(r.correlation[0][1], r.correlation[1][0]);
    assert!(r.correlation[0][1].unwrap().abs() < 0.9);
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| fit(&spec).unwrap());
    assert_eq!(one, r, "the thread count changed the fit");

    let mut z: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    for seed in 11..21 {
        let spec = FitSpec {
            data: serde_json::from_value(measured(&truth, sd, seed)).unwrap(),
            ..spec.clone()
        };
        let r = fit(&spec).unwrap();
        assert!(r.converged, "seed {seed}: {}", r.message);
        for (k, (name, want)) in [
            ("friction.ground.mu", mu),
            ("friction.ground.viscous", viscous),
        ]
        .into_iter()
        .enumerate()
        {
            z[k].push((r.parameters[name] - want) / r.standard_errors[name].unwrap());
        }
    }
    for zs in &z {
        let mean = zs.iter().sum::<f64>() / zs.len() as f64;
        let rms = (zs.iter().map(|x| x * x).sum::<f64>() / zs.len() as f64).sqrt();
        assert!(mean.abs() < 0.95 && (0.5..1.6).contains(&rms), "z {zs:?}");
    }
}

/// On a Coulomb ground the static coefficient acts only where the shell is at rest, and the
/// pulses' force on the shell (|F - f_i| = 1.1 N) exceeds every break-away level of the box
/// (mu_static M g <= 0.97 N): no threshold is crossed, so the data cannot see mu_static. It
/// is reported as not identifiable (no standard error, no correlation, a warning), while mu,
/// fitted beside it, is recovered within three standard errors.
#[test]
fn a_parameter_the_data_cannot_see_is_reported_not_identifiable() {
    let mut truth = experiment(0.1, 0.0);
    truth["friction"]["ground"] = json!({"model": "coulomb", "mu": 0.1, "mu_static": 0.15});
    let data = measured(&truth, 1e-5, 3);
    let mut start = truth.clone();
    start["friction"]["ground"] = json!({"model": "coulomb", "mu": 0.05, "mu_static": 0.2});
    let spec = fit_spec(
        start,
        data,
        json!({"friction.ground.mu": {"initial": 0.05, "min": 0.01, "max": 0.12},
               "friction.ground.mu_static": {"initial": 0.2, "min": 0.12, "max": 0.25}}),
    );
    let r = fit(&spec).unwrap();
    assert!(r.converged, "{}", r.message);
    let se = r.standard_errors["friction.ground.mu"].unwrap();
    assert!(
        (r.parameters["friction.ground.mu"] - 0.1).abs() < 3.0 * se,
        "{r:?}"
    );
    assert_eq!(r.standard_errors["friction.ground.mu_static"], None);
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("friction.ground.mu_static is not identifiable")),
        "{:?}",
        r.warnings
    );
    assert_eq!(r.names[1], "friction.ground.mu_static");
    assert_eq!(r.correlation[1][1], None);
    assert_eq!(r.correlation[0][0], Some(1.0));
}

#[test]
fn fit_specs_are_validated() {
    let job = experiment(0.1, 0.3);
    let data = json!({"t": [0.0, 0.01, 0.02], "capsule_position": [0.0, 0.0, 0.0]});
    let p = |v: Value| json!({"friction.ground.mu": v});
    let cases = [
        (
            json!({"plant.capsule_mass": {"initial": 0.4, "min": 0.1, "max": 1.0}}),
            data.clone(),
            "parameters.plant.capsule_mass",
        ),
        (
            p(json!({"initial": 0.5, "min": 0.01, "max": 0.15})),
            data.clone(),
            "parameters.friction.ground.mu.initial",
        ),
        (
            p(json!({"initial": 0.1, "min": 0.15, "max": 0.01})),
            data.clone(),
            "parameters.friction.ground.mu.max",
        ),
        // mu beyond mu_static (0.15) at the top of the box.
        (
            p(json!({"initial": 0.1, "min": 0.01, "max": 0.5})),
            data.clone(),
            "parameters.friction.ground.mu",
        ),
        (
            json!({"friction.ground.sigma0": {"initial": 1.0, "min": 0.5, "max": 2.0}}),
            data.clone(),
            "parameters.friction.ground.sigma0",
        ),
        (
            p(json!({"initial": 0.1, "min": 0.01, "max": 0.15})),
            json!({"t": [0.0, 0.02, 0.01], "capsule_position": [0.0, 0.0, 0.0]}),
            "data.t[2]",
        ),
        (
            p(json!({"initial": 0.1, "min": 0.01, "max": 0.15})),
            json!({"t": [0.0, 0.01, 5.0], "capsule_position": [0.0, 0.0, 0.0]}),
            "data.t[2]",
        ),
        (
            p(json!({"initial": 0.1, "min": 0.01, "max": 0.15})),
            json!({"t": [0.0, 0.01], "capsule_position": [0.0]}),
            "data.capsule_position",
        ),
        (
            p(json!({"initial": 0.1, "min": 0.01, "max": 0.15})),
            json!("measured.csv"),
            "data",
        ),
    ];
    for (params, data, field) in cases {
        let spec = fit_spec(job.clone(), data, params);
        match spec.normalize() {
            Err(SimError::InvalidSpec { path, .. }) => assert_eq!(path, field),
            other => panic!("{field}: {other:?}"),
        }
    }
}
/// A fit needs positions that are continuous in the parameters. Regression: when the
/// shell came to rest while the inner mass was locked against an end stop, only the
/// shell's velocity was zeroed; the pair then looked like it slid apart, no mode could hold
/// the stop, the old sliding mode was kept with an infinite force imbalance, and the shell
/// slid on with the wrong friction direction (the final position jumped by 0.24 mm between
/// mu = 0.100036084 and 0.100036104). Now every nearby mu gives the same events and a final
/// position whose second differences are rounding (< 1e-13 m).
#[test]
fn positions_are_continuous_in_the_parameters_through_a_locked_stop() {
    let mut job = experiment(0.1, 0.0);
    let finals: Vec<f64> = (-5..=5)
        .map(|k| {
            let mu = 0.100036184 + f64::from(k) * 2e-8;
            job["friction"]["ground"] = json!({"model": "coulomb", "mu": mu, "mu_static": 0.2});
            let r = simulate(&JobSpec::from_json(&job.to_string()).unwrap()).unwrap();
            assert_eq!(r.events.len(), 13, "mu {mu}: {:?}", r.events);
            assert!(r.events.iter().any(|e| e.mode == "locked_front"));
            assert!(
                r.warnings
                    .iter()
                    .all(|w| !w.contains("balanced only approximately")),
                "mu {mu}: {:?}",
                r.warnings
            );
            *r.series.capsule_position.last().unwrap()
        })
        .collect();
    for w in finals.windows(3) {
        assert!((w[2] - 2.0 * w[1] + w[0]).abs() < 1e-13, "{finals:?}");
    }
}

/// Half the steps of the experiment at the starting values: every trial simulation of the
/// fit takes at least about as many (the parameters change the steps by far less than 2x).
fn single_steps_lower_bound(spec: &FitSpec) -> u64 {
    let job = JobSpec::from_json(&serde_json::to_string(&spec.job).unwrap()).unwrap();
    simulate(&job).unwrap().summary.steps / 2
}

/// Stops after `after` polls; counts the polls and the iterations it saw.
struct StopAfter {
    after: u64,
    polls: std::sync::atomic::AtomicU64,
    iterations: Vec<capsubot_sim::fit::FitProgress>,
}

impl capsubot_sim::fit::FitObserver for StopAfter {
    fn on_iteration(&mut self, p: &capsubot_sim::fit::FitProgress) -> std::ops::ControlFlow<()> {
        self.iterations.push(*p);
        std::ops::ControlFlow::Continue(())
    }

    fn stop_requested(&self) -> bool {
        self.polls.fetch_add(1, std::sync::atomic::Ordering::SeqCst) >= self.after
    }
}

/// The observer sees each iteration that lowered the cost (iterations increasing, costs
/// falling, simulations and steps counted); a stop asked for inside a simulation ends the
/// fit there, as cancelled, within the simulations then running (not at the iteration's end).
#[test]
fn a_fit_reports_its_iterations_and_stops_inside_a_simulation() {
    let spec = fit_spec(
        experiment(0.05, 1.0),
        measured(&experiment(0.1, 0.3), 1e-5, 3),
        json!({"friction.ground.mu": {"initial": 0.05, "min": 0.01, "max": 0.15},
               "friction.ground.viscous": {"initial": 1.0, "min": 0.0, "max": 10.0}}),
    );
    let mut watch = StopAfter {
        after: u64::MAX,
        polls: Default::default(),
        iterations: Vec::new(),
    };
    let r = capsubot_sim::fit::fit_with(&spec, &mut watch).unwrap();
    assert_eq!(r, fit(&spec).unwrap(), "watching changes nothing");
    let seen = &watch.iterations;
    assert!(!seen.is_empty());
    assert!(seen.windows(2).all(|w| w[0].iteration < w[1].iteration
        && w[0].cost > w[1].cost
        && w[0].evaluations < w[1].evaluations
        && w[0].steps < w[1].steps));
    let last = seen.last().unwrap();
    assert!(last.iteration <= r.iterations && last.evaluations <= r.evaluations);
    assert!(last.steps <= r.steps && r.steps >= r.evaluations * single_steps_lower_bound(&spec));
    let single =
        simulate(&JobSpec::from_json(&serde_json::to_string(&spec.job).unwrap()).unwrap()).unwrap();
    assert!(last.steps >= last.evaluations * single.summary.steps / 2);
    let polls_per_run = watch.polls.into_inner() / r.evaluations;
    assert!(
        polls_per_run >= 2,
        "polled {polls_per_run} times a simulation"
    );

    let mut stop = StopAfter {
        after: 0,
        polls: Default::default(),
        iterations: Vec::new(),
    };
    match capsubot_sim::fit::fit_with(&spec, &mut stop) {
        Err(SimError::Cancelled { .. }) => {}
        other => panic!("expected a cancelled fit, got {other:?}"),
    }
    assert!(
        stop.iterations.is_empty(),
        "stopped in the first simulation"
    );
    assert_eq!(stop.polls.into_inner(), 1, "at its first poll");
}

/// A Coulomb or Stribeck ground whose `mu_static` is left out (docs/spec.md: "Default: mu")
/// keeps that meaning at every trial: mu fitted alone over [0.01, 1], a box whose top is far
/// above the start, is accepted and recovered within two standard errors (10 um of noise on
/// 101 points). Regression: the default was filled in once from the start value and then held
/// fixed, so any box above the start was refused ("mu_static: must be >= mu"). A box crossing
/// a mu_static the user gave is still refused (`fit_specs_are_validated`).
#[test]
fn a_coefficient_whose_static_default_follows_it_is_fitted_alone() {
    let (mu, sd) = (0.1, 1e-5);
    for law in [
        json!({"model": "coulomb"}),
        json!({"model": "stribeck", "stribeck_velocity": 1e-3, "viscous": 0.3}),
    ] {
        let job = |m: f64| {
            let mut v = experiment(m, 0.0);
            let mut ground = law.clone();
            ground["mu"] = json!(m);
            v["friction"]["ground"] = ground;
            v
        };
        let data = measured(&job(mu), sd, 5);
        let spec = fit_spec(
            job(0.05),
            data,
            json!({"friction.ground.mu": {"initial": 0.05, "min": 0.01, "max": 1.0}}),
        );
        let normalized = spec.clone().normalize().unwrap();
        assert_eq!(
            normalized.job.friction.ground.coefficients(),
            (0.05, 0.05),
            "{law}: mu_static stays the default"
        );
        assert_eq!(
            serde_json::to_value(&normalized.job).unwrap()["friction"]["ground"]["mu_static"],
            Value::Null,
            "{law}: and stays absent"
        );
        let r = fit(&spec).unwrap();
        assert!(r.converged, "{law}: {}", r.message);
        let (got, se) = (
            r.parameters["friction.ground.mu"],
            r.standard_errors["friction.ground.mu"].unwrap(),
        );
        assert!(se > 0.0 && se < 0.05 * mu, "{law}: se {se}");
        assert!(
            (got - mu).abs() < 2.0 * se,
            "{law}: {got} vs {mu} (se {se})"
        );
    }
}
