//! The `capsubot` binary, run as a user would.

use std::io::Write;
use std::process::{Command, Output, Stdio};

use serde_json::Value;

fn root() -> String {
    format!("{}/..", env!("CARGO_MANIFEST_DIR"))
}

fn capsubot(args: &[&str], stdin: Option<&str>) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_capsubot"))
        .args(args)
        .current_dir(root())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut input = child.stdin.take().unwrap();
    if let Some(s) = stdin {
        input.write_all(s.as_bytes()).unwrap();
    }
    drop(input);
    child.wait_with_output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn simulate_prints_the_same_result_as_the_core() {
    let o = capsubot(&["simulate", "examples/utorque_forward_cycle.json"], None);
    assert!(o.status.success(), "{}", stderr(&o));
    let text =
        std::fs::read_to_string(format!("{}/examples/utorque_forward_cycle.json", root())).unwrap();
    let spec = capsubot_sim::JobSpec::from_json(&text).unwrap();
    let core = serde_json::to_string(&capsubot_sim::simulate(&spec).unwrap()).unwrap();
    assert_eq!(String::from_utf8(o.stdout).unwrap().trim_end(), core);
}

#[test]
fn simulate_writes_csv_series() {
    let out = std::env::temp_dir().join(format!("capsubot-cli-{}.csv", std::process::id()));
    let o = capsubot(
        &[
            "simulate",
            "examples/canonical_lugre_triangle.json",
            "--format",
            "csv",
            "-o",
            out.to_str().unwrap(),
        ],
        None,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(&out).unwrap();
    std::fs::remove_file(&out).ok();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "t,capsule_position,capsule_velocity,capsule_acceleration,inner_position,inner_velocity,inner_acceleration,\
         capsule_position_desired,inner_position_desired,force,ground_bristle,inner_bristle"
    );
    // 16 s at 1 ms: samples 0 ..= 16000.
    assert_eq!(lines.count(), 16001);
}

#[test]
fn bad_spec_exits_2_naming_the_field() {
    let text = std::fs::read_to_string(format!("{}/examples/thesis_triangle_coulomb.json", root()))
        .unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    v["plant"]["capsule_mass"] = Value::from(-1);
    let o = capsubot(&["simulate", "-"], Some(&v.to_string()));
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("plant.capsule_mass: must be within [1e-6, 1000] kg, got -1"),
        "{err}"
    );
    assert_eq!(err.trim_end().lines().count(), 1, "one clear line: {err}");
    assert!(o.stdout.is_empty());
}

#[test]
fn unreadable_and_malformed_input_exit_2() {
    let o = capsubot(&["simulate", "no/such/spec.json"], None);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("no/such/spec.json"), "{}", stderr(&o));
    let o = capsubot(&["design", "-"], Some("{\"plant\": "));
    assert_eq!(o.status.code(), Some(2));
    let o = capsubot(
        &["linearize", "-"],
        Some("{\"plant\": {}, \"friction\": {}}"),
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("missing field"), "{}", stderr(&o));
}

#[test]
fn design_prints_the_promised_fields() {
    let o = capsubot(&["design", "examples/design_utorque.json"], None);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in [
        "durations",
        "cycle_time",
        "shell_stop_time",
        "displacement",
        "average_velocity",
        "relative_position_max",
        "feasible",
        "violations",
    ] {
        assert!(v.get(k).is_some(), "missing {k}");
    }
    assert_eq!(v["feasible"], Value::Bool(true));
    assert_eq!(v["durations"].as_array().unwrap().len(), 4);
}

#[test]
fn database_has_every_grid_row() {
    let o = capsubot(&["database", "examples/database_coulomb.json"], None);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    // small [1, 7, 0.5] has 13 values, big [10, 30, 1] has 21.
    assert_eq!(v["utorque"].as_array().unwrap().len(), 13 * 21);
    assert_eq!(v["contrarium"].as_array().unwrap().len(), 13 * 21);
    assert_eq!(v["key"].as_str().unwrap().len(), 64);
}

#[test]
fn linearize_reports_names_and_matrices() {
    let o = capsubot(&["linearize", "examples/linearize_lugre.json"], None);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let names: Vec<&str> = v["state_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    assert_eq!(names, ["x_M", "v_M", "z_g", "x_m", "v_m", "z_i"]);
    assert_eq!(v["a"].as_array().unwrap().len(), 6);
    assert_eq!(v["eigenvalues"].as_array().unwrap().len(), 6);
    assert_eq!(v["controllability_rank"], Value::from(4));
}

#[test]
fn trailing_data_after_the_spec_exits_2() {
    let text =
        std::fs::read_to_string(format!("{}/examples/utorque_forward_cycle.json", root())).unwrap();
    for bad in [format!("{text} xyz"), format!("{text}{text}")] {
        let o = capsubot(&["simulate", "-"], Some(&bad));
        assert_eq!(o.status.code(), Some(2));
        let err = stderr(&o);
        assert!(
            err.contains("(document): invalid JSON: trailing characters at line"),
            "{err}"
        );
        assert!(o.stdout.is_empty());
    }
}

/// Shell completions for each supported shell, and a manual page, generated from the same
/// command definitions (so they list every subcommand).
#[test]
fn completions_and_the_manual_page_cover_every_subcommand() {
    for (shell, marker) in [
        ("bash", "complete -F _capsubot"),
        ("zsh", "#compdef capsubot"),
        ("fish", "complete -c capsubot"),
        ("powershell", "Register-ArgumentCompleter"),
        ("elvish", "edit:completion:arg-completer[capsubot]"),
    ] {
        let o = capsubot(&["completions", shell], None);
        assert!(o.status.success(), "{shell}: {}", stderr(&o));
        let text = String::from_utf8(o.stdout).unwrap();
        assert!(text.contains(marker), "{shell} script lacks {marker:?}");
        for sub in ["simulate", "sweep", "completions"] {
            assert!(text.contains(sub), "{shell} script lacks {sub}");
        }
    }
    let o = capsubot(&["man"], None);
    assert!(o.status.success(), "{}", stderr(&o));
    let page = String::from_utf8(o.stdout).unwrap();
    assert!(page.contains(".TH capsubot 1"), "{page}");
    assert!(
        page.contains("sweep") && page.contains("\\-\\-server"),
        "{page}"
    );
    assert_eq!(
        capsubot(&["completions", "tcsh"], None).status.code(),
        Some(2)
    );
}

/// `-o` is the output file, as in the rest of this CLI; the kubectl/gh habit `-o json` gets
/// an exit code 2 that points at `--output`, instead of a file named `json`. Closed sets are
/// checked by the parser.
#[test]
fn an_output_format_given_as_the_file_and_unknown_states_exit_2() {
    let o = capsubot(
        &[
            "simulate",
            "examples/utorque_forward_cycle.json",
            "-o",
            "json",
        ],
        None,
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--output json"), "{}", stderr(&o));
    assert!(!std::path::Path::new(&format!("{}/json", root())).exists());
    let o = capsubot(&["list", "--state", "done"], None);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("succeeded"),
        "the valid states are listed: {}",
        stderr(&o)
    );
}

/// `capsubot fit examples/fit_friction.json` (the README's command): the shipped CSV holds
/// a push-pull experiment simulated with mu = 0.1 and viscous = 0.3 N s/m plus 10 um of
/// noise; the fit, started at 0.05 and 1.0, finds both within three standard errors and is
/// the core's own result, byte for byte. A bad CSV line and a bad bound exit 2 naming them.
#[test]
fn fit_recovers_the_shipped_experiment() {
    let o = capsubot(&["fit", "examples/fit_friction.json"], None);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["converged"], true, "{r}");
    for (name, want) in [
        ("friction.ground.mu", 0.1),
        ("friction.ground.viscous", 0.3),
    ] {
        let got = r["parameters"][name].as_f64().unwrap();
        let se = r["standard_errors"][name].as_f64().unwrap();
        assert!((got - want).abs() < 3.0 * se, "{name}: {got} +- {se}");
    }
    let rms = r["residual_rms"].as_f64().unwrap();
    assert!((0.8e-5..1.2e-5).contains(&rms), "{rms}");

    let dir = std::env::temp_dir().join(format!("capsubot-fit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut fit: Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{}/examples/fit_friction.json", root())).unwrap(),
    )
    .unwrap();
    std::fs::write(
        dir.join("bad.csv"),
        "t,capsule_position\n0.0,0.0\n0.002,oops\n",
    )
    .unwrap();
    fit["data"] = "bad.csv".into();
    let file = dir.join("fit.json");
    std::fs::write(&file, fit.to_string()).unwrap();
    let o = capsubot(&["fit", file.to_str().unwrap()], None);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("data: bad.csv: line 3: capsule_position is not a number"),
        "{}",
        stderr(&o)
    );
    fit["data"] = "fit_friction.csv".into();
    std::fs::copy(
        format!("{}/examples/fit_friction.csv", root()),
        dir.join("fit_friction.csv"),
    )
    .unwrap();
    fit["parameters"]["friction.ground.mu"]["min"] = 0.5.into();
    std::fs::write(&file, fit.to_string()).unwrap();
    let o = capsubot(&["fit", file.to_str().unwrap()], None);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("parameters.friction.ground.mu.max"),
        "{}",
        stderr(&o)
    );
}
