//! The CLI as a remote client, against an in-process capsubot-server on port 0.

use std::process::Output;
use std::time::Duration;

use capsubot_server::{Config, RunningServer};
use serde_json::Value;
use tokio::process::Command;

fn root() -> String {
    format!("{}/..", env!("CARGO_MANIFEST_DIR"))
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("capsubot-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

async fn server(name: &str, edit: impl FnOnce(&mut Config)) -> RunningServer {
    let d = tmp(name);
    let _ = std::fs::remove_file(d.join("t.db"));
    let mut c = Config::for_tests(&format!("sqlite://{}/t.db", d.display()));
    edit(&mut c);
    capsubot_server::start(c).await.unwrap()
}

async fn cli(addr: &str, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_capsubot"))
        .arg("--server")
        .arg(addr)
        .args(args)
        .current_dir(root())
        .output()
        .await
        .unwrap()
}

fn out(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn err(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn local_bytes(spec_file: &str) -> Vec<u8> {
    let text = std::fs::read_to_string(format!("{}/{spec_file}", root())).unwrap();
    serde_json::to_vec(
        &capsubot_sim::simulate(&capsubot_sim::JobSpec::from_json(&text).unwrap()).unwrap(),
    )
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_watch_status_list_and_result() {
    let s = server("basic", |_| {}).await;
    let addr = format!("http://{}", s.addr);
    let o = cli(
        &addr,
        &["submit", "--watch", "examples/thesis_triangle_coulomb.json"],
    )
    .await;
    assert!(o.status.success(), "{}", err(&o));
    let line = out(&o);
    let (id, state) = line.trim().split_once("  ").unwrap();
    assert_eq!(state, "succeeded");
    let o = cli(&addr, &["--output", "json", "status", id]).await;
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["state"], "succeeded");
    assert!(v["summary"]["tracking"]["rms_error"].as_f64().unwrap() < 1e-3);
    let o = cli(&addr, &["list", "--state", "succeeded"]).await;
    assert!(
        out(&o).lines().nth(1).unwrap().starts_with(id),
        "{}",
        out(&o)
    );
    let o = cli(&addr, &["result", id]).await;
    assert!(
        o.stdout.strip_suffix(b"\n").unwrap()
            == local_bytes("examples/thesis_triangle_coulomb.json").as_slice()
    );
    let csv = tmp("basic").join("series.csv");
    let o = cli(
        &addr,
        &["result", id, "--format", "csv", "-o", csv.to_str().unwrap()],
    )
    .await;
    assert!(o.status.success(), "{}", err(&o));
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with("t,capsule_position,"));
    assert_eq!(text.lines().count(), 16002);
    // Remote design / database / linearize give what the local ones give.
    for (cmd, spec) in [
        ("design", "examples/design_utorque.json"),
        ("linearize", "examples/linearize_coulomb.json"),
        ("database", "examples/database_coulomb.json"),
    ] {
        let remote: Value =
            serde_json::from_slice(&cli(&addr, &[cmd, spec, "--remote"]).await.stdout).unwrap();
        let local: Value = serde_json::from_slice(&cli(&addr, &[cmd, spec]).await.stdout).unwrap();
        assert_eq!(remote, local, "{cmd}");
    }
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_and_clear_errors() {
    let s = server("errors", |c| c.auth_token = Some("tok".into())).await;
    let addr = format!("http://{}", s.addr);
    // Wrong token: one clear line, non-zero.
    let o = cli(&addr, &["submit", "examples/utorque_forward_cycle.json"]).await;
    assert_eq!(o.status.code(), Some(1));
    assert!(
        err(&o).contains("refused") && err(&o).trim().lines().count() == 1,
        "{}",
        err(&o)
    );
    // Bad spec: exit 2 with the field.
    let bad = tmp("errors").join("bad.json");
    std::fs::write(&bad, r#"{"plant": {"capsule_mass": -1, "inner_mass": 0.05, "half_stroke": 0.009}, "friction": {"ground": {"model": "none"}, "inner": {"model": "none"}}, "motion": [{"profile": "utorque_forward", "accelerations": [1, 2, 3, 4]}]}"#).unwrap();
    let o = cli(&addr, &["--token", "tok", "submit", bad.to_str().unwrap()]).await;
    assert_eq!(o.status.code(), Some(2));
    assert!(
        err(&o).contains("plant.capsule_mass: must be within [1e-6, 1000] kg, got -1"),
        "{}",
        err(&o)
    );
    // Unknown id: exit 2.
    let o = cli(&addr, &["status", "no-such-job"]).await;
    assert_eq!(o.status.code(), Some(2));
    assert!(err(&o).contains("not found"), "{}", err(&o));
    // Cancel a running job.
    let mut v: Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{}/examples/thesis_triangle_coulomb.json", root()))
            .unwrap(),
    )
    .unwrap();
    v["integrator"] = serde_json::json!({"method": "rk4", "dt": 1e-6});
    let slow = tmp("errors").join("slow.json");
    std::fs::write(&slow, v.to_string()).unwrap();
    let o = cli(&addr, &["--token", "tok", "submit", slow.to_str().unwrap()]).await;
    let id = out(&o).trim().to_string();
    let o = cli(&addr, &["--token", "tok", "cancel", &id]).await;
    assert!(o.status.success(), "{}", err(&o));
    let o = cli(&addr, &["watch", &id]).await;
    assert_eq!(o.status.code(), Some(1), "a cancelled job is not a success");
    assert!(out(&o).contains("cancelled"), "{}", out(&o));
    s.shutdown().await.unwrap();
    // Server down, no retries: one clear line, non-zero.
    let o = cli(&addr, &["--retries", "0", "list"]).await;
    assert_eq!(o.status.code(), Some(1));
    assert!(
        err(&o).starts_with("capsubot: cannot reach the server at"),
        "{}",
        err(&o)
    );
    assert_eq!(err(&o).trim().lines().count(), 1);
    // With retries: a line per wait, then the error and why it stopped.
    let o = cli(&addr, &["--retries", "2", "list"]).await;
    assert_eq!(o.status.code(), Some(1));
    let e = err(&o);
    let lines: Vec<&str> = e.trim().lines().collect();
    assert_eq!(lines.len(), 3, "{e}");
    assert!(lines[..2].iter().all(|l| l.contains("retrying in")), "{e}");
    assert!(
        lines[2].starts_with("capsubot: cannot reach the server at")
            && lines[2].ends_with("gave up after 3 attempts (--retries 2)"),
        "{e}"
    );
    // And the total deadline ends a long series of retries.
    let t0 = std::time::Instant::now();
    let o = cli(
        &addr,
        &["--retries", "100", "--retry-deadline", "2", "list"],
    )
    .await;
    assert_eq!(o.status.code(), Some(1));
    assert!(
        err(&o).trim().ends_with("(--retry-deadline 2 s)"),
        "{}",
        err(&o)
    );
    assert!(t0.elapsed() < std::time::Duration::from_secs(30));
    let o = cli(&addr, &["--retry-deadline", "-1", "list"]).await;
    assert_eq!(o.status.code(), Some(2), "a bad deadline is bad input");
}

/// A sweep of 200 jobs against a queue limit of 10 with 50 jobs in flight: every batch of
/// 50 can never fit, so it is split into batches of 10, and each refused batch waits as the
/// server says instead of failing: every row ends succeeded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_larger_than_the_queue_waits_and_splits_instead_of_failing() {
    let s = server("queue-limit", |c| {
        c.workers = Some(2);
        c.queue_limit = 10;
    })
    .await;
    let addr = format!("http://{}", s.addr);
    let dir = tmp("queue-limit");
    let base: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{}/examples/utorque_forward_cycle.json", root()))
            .unwrap(),
    )
    .unwrap();
    let values: Vec<f64> = (0..200).map(|i| 0.1 + 0.001 * f64::from(i)).collect();
    let sweep = serde_json::json!({
        "name": "queue limit",
        "base": base,
        "parameters": [{"path": "friction.ground.mu", "values": values}]
    });
    let file = dir.join("sweep.json");
    std::fs::write(&file, sweep.to_string()).unwrap();
    let csv = dir.join("results.csv");
    let o = cli(
        &addr,
        &[
            "sweep",
            file.to_str().unwrap(),
            "--concurrency",
            "50",
            "-o",
            csv.to_str().unwrap(),
        ],
    )
    .await;
    let e = err(&o);
    assert!(o.status.success(), "{e}");
    assert!(
        e.contains("a batch of 50 jobs cannot fit the server's queue limit of 10"),
        "{e}"
    );
    assert!(
        e.contains("retrying in"),
        "a full queue was waited for: {e}"
    );
    let mut rows = csv::Reader::from_path(&csv).unwrap();
    let header = rows.headers().unwrap().clone();
    let state = header.iter().position(|h| h == "state").unwrap();
    let revision = header.iter().position(|h| h == "engine_revision").unwrap();
    let records: Vec<csv::StringRecord> = rows.records().map(Result::unwrap).collect();
    assert_eq!(records.len(), 200);
    assert!(records.iter().all(|r| &r[state] == "succeeded"));
    assert!(
        records
            .iter()
            .all(|r| r[revision] == capsubot_sim::ENGINE_REVISION.to_string()),
        "every row names the engine revision"
    );
    s.shutdown().await.unwrap();
}

fn sweep_file(dir: &std::path::Path) -> std::path::PathBuf {
    // 20 jobs of ~0.2 s each: enough to interrupt the sweep half way.
    let sweep = serde_json::json!({
        "name": "resume test",
        "base": {
            "name": "cycle",
            "plant": {"capsule_mass": 0.396, "inner_mass": 0.05, "half_stroke": 0.009, "ground_load": "shell"},
            "friction": {"ground": {"model": "coulomb", "mu": 0.1}, "inner": {"model": "coulomb", "mu": 0.2}},
            "motion": [{"profile": "utorque_forward", "accelerations": [4, 20, 20, 4], "cycles": 12}],
            "controller": {"law": "ideal"},
            "integrator": {"method": "rk4", "dt": 1e-6}
        },
        "parameters": [
            {"path": "motion.0.accelerations.1", "range": {"from": 15, "to": 24, "step": 1}},
            {"path": "plant.ground_load", "values": ["shell", "total"]}
        ]
    });
    let f = dir.join("sweep.json");
    std::fs::write(&f, sweep.to_string()).unwrap();
    f
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interrupted_sweep_resumes_without_running_anything_twice() {
    let s = server("sweep", |c| c.workers = Some(2)).await;
    let addr = format!("http://{}", s.addr);
    let dir = tmp("sweep");
    let file = sweep_file(&dir);
    let csv = dir.join("results.csv");
    let mut child = Command::new(env!("CARGO_BIN_EXE_capsubot"))
        .args([
            "--server",
            &addr,
            "sweep",
            file.to_str().unwrap(),
            "--concurrency",
            "4",
            "-o",
            csv.to_str().unwrap(),
        ])
        .spawn()
        .unwrap();
    // Interrupt (SIGINT, as Ctrl-C) once a few jobs have finished.
    loop {
        let o = cli(
            &addr,
            &[
                "--output",
                "json",
                "list",
                "--state",
                "succeeded",
                "--limit",
                "500",
            ],
        )
        .await;
        let n = serde_json::from_slice::<Value>(&o.stdout)
            .map(|v| v.as_array().map_or(0, Vec::len))
            .unwrap_or(0);
        if n >= 3 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let pid = child.id().unwrap().to_string();
    Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .await
        .unwrap();
    let status = tokio::time::timeout(Duration::from_secs(30), child.wait())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(status.code(), Some(130), "an interrupted sweep exits 130");
    let partial = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(
        partial.lines().count(),
        21,
        "the partial CSV still lists every job"
    );
    let before: Value = serde_json::from_slice(
        &cli(&addr, &["--output", "json", "list", "--limit", "500"])
            .await
            .stdout,
    )
    .unwrap();
    let submitted = before.as_array().unwrap().len();
    assert!(
        submitted < 20,
        "the sweep was interrupted before submitting everything ({submitted})"
    );
    // Let the server finish what the first run submitted, so that the resumed sweep's first
    // batch holds only finished jobs: the resume must go on submitting the rest.
    let mut finished = 0;
    for _ in 0..600 {
        let o = cli(&addr, &["--output", "json", "list", "--limit", "500"]).await;
        let listed: Value = serde_json::from_slice(&o.stdout).unwrap();
        finished = listed
            .as_array()
            .unwrap()
            .iter()
            .filter(|j| j["state"] == "succeeded")
            .count();
        if finished == submitted {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(
        finished, submitted,
        "the first run's jobs finish on the server"
    );

    let o = cli(
        &addr,
        &[
            "sweep",
            file.to_str().unwrap(),
            "--concurrency",
            "4",
            "-o",
            csv.to_str().unwrap(),
        ],
    )
    .await;
    assert!(o.status.success(), "{}", err(&o));
    assert!(err(&o).contains("20 succeeded"), "{}", err(&o));
    let all: Value = serde_json::from_slice(
        &cli(&addr, &["--output", "json", "list", "--limit", "500"])
            .await
            .stdout,
    )
    .unwrap();
    let all = all.as_array().unwrap();
    assert_eq!(all.len(), 20, "no job was submitted twice");
    assert!(
        all.iter()
            .all(|j| j["attempts"] == 1 && j["state"] == "succeeded"),
        "no job ran twice"
    );
    for j in before.as_array().unwrap() {
        assert!(
            all.iter().any(|k| k["id"] == j["id"]),
            "jobs of the first run are reused"
        );
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert!(
        header.starts_with("motion.0.accelerations.1,plant.ground_load,job_id,state,rms_error"),
        "{header}"
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 20);
    assert!(
        rows.iter()
            .all(|r| r.split(',').nth(3) == Some("succeeded")),
        "{text}"
    );
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plot_writes_the_thesis_figures() {
    let dir = tmp("plot");
    let a = dir.join("coulomb.json");
    let b = dir.join("cycle.json");
    std::fs::write(&a, local_bytes("examples/thesis_triangle_coulomb.json")).unwrap();
    std::fs::write(&b, local_bytes("examples/utorque_forward_cycle.json")).unwrap();
    let svg = dir.join("fig.svg");
    let addr = "http://127.0.0.1:9";
    let o = cli(
        addr,
        &[
            "plot",
            a.to_str().unwrap(),
            "--compare",
            b.to_str().unwrap(),
            "-o",
            svg.to_str().unwrap(),
        ],
    )
    .await;
    assert!(o.status.success(), "{}", err(&o));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg"));
    for key in [
        "capsule_position",
        "capsule_velocity",
        "capsule_acceleration",
        "inner_position",
        "inner_velocity",
        "inner_acceleration",
    ] {
        for label in ["coulomb", "cycle"] {
            let tag = format!("data-series=\"{key}\" data-label=\"{label}\"");
            assert!(text.contains(&tag), "missing {tag}");
        }
    }
    assert!(text.contains("data-series=\"capsule_position_desired\" data-label=\"desired\""));
    for title in [
        "Fig. 5.1", "Fig. 5.2", "Fig. 5.3", "Fig. 5.4", "Fig. 5.5", "Fig. 5.6", "t [s]", "x_M [mm]",
    ] {
        assert!(text.contains(title), "missing {title}");
    }
    let png = dir.join("fig.png");
    let o = cli(
        addr,
        &["plot", a.to_str().unwrap(), "-o", png.to_str().unwrap()],
    )
    .await;
    assert!(o.status.success(), "{}", err(&o));
    assert!(
        std::fs::read(&png)
            .unwrap()
            .starts_with(b"\x89PNG\r\n\x1a\n")
    );
    let o = cli(
        addr,
        &[
            "plot",
            a.to_str().unwrap(),
            "-o",
            dir.join("fig.pdf").to_str().unwrap(),
        ],
    )
    .await;
    assert_eq!(o.status.code(), Some(2));
}

/// `submit SPEC...` is one batch: the ids come back in the order of the files; with a bad
/// file among them the good ones are still queued (and said so), the bad one is named with
/// its field, and the exit code is 2.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_of_several_specs_is_one_batch() {
    let s = server("several", |c| {
        c.role = capsubot_server::config::Role::Api;
    })
    .await;
    let addr = format!("http://{}", s.addr);
    let dir = tmp("several");
    let mut bad: Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{}/examples/utorque_forward_cycle.json", root()))
            .unwrap(),
    )
    .unwrap();
    bad["plant"]["capsule_mass"] = Value::from(-1.0);
    let bad_file = dir.join("bad.json");
    std::fs::write(&bad_file, bad.to_string()).unwrap();
    let good = "examples/utorque_forward_cycle.json";
    let o = cli(
        &addr,
        &["submit", good, "examples/thesis_triangle_coulomb.json"],
    )
    .await;
    assert!(o.status.success(), "{}", err(&o));
    let ids: Vec<String> = out(&o).lines().map(str::to_string).collect();
    assert_eq!(ids.len(), 2);
    for (id, word) in ids.iter().zip(["utorque", "triangle"]) {
        let job = s.state.store.get_job(id).await.unwrap();
        assert!(
            job.name.contains(word),
            "{} should be the {word} job",
            job.name
        );
    }
    let o = cli(&addr, &["submit", good, bad_file.to_str().unwrap(), good]).await;
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    let e = err(&o);
    assert!(
        e.contains("bad.json") && e.contains("plant.capsule_mass"),
        "{e}"
    );
    assert_eq!(e.matches("queued ").count(), 2, "{e}");
    let all = s
        .state
        .store
        .list_jobs(None, None, 100, None)
        .await
        .unwrap();
    assert_eq!(
        all.len(),
        4,
        "the two good jobs of the second call were queued"
    );
    s.shutdown().await.unwrap();
}

/// A TLS-terminating proxy in front of `backend`, as a reverse proxy stands in front of the
/// server in production: a self-signed certificate for `localhost`, HTTP/2 by ALPN. Returns
/// its port and the certificate (PEM).
async fn tls_proxy(backend: std::net::SocketAddr) -> (u16, String) {
    use std::sync::Arc;
    use tokio_rustls::rustls;
    use tokio_rustls::rustls::pki_types::{PrivateKeyDer, PrivatePkcs8KeyDer};

    let certified = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let key = PrivateKeyDer::Pkcs8(PrivatePkcs8KeyDer::from(
        certified.signing_key.serialize_der(),
    ));
    // ring, the provider tonic's tls-ring feature uses too (aws-lc would need a C toolchain
    // build of its own); rustls deprecates it only for lacking post-quantum key exchange.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let mut config = rustls::ServerConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_no_client_auth()
        .with_single_cert(vec![certified.cert.der().clone()], key)
        .unwrap();
    config.alpn_protocols = vec![b"h2".to_vec()];
    let acceptor = tokio_rustls::TlsAcceptor::from(Arc::new(config));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    tokio::spawn(async move {
        while let Ok((tcp, _)) = listener.accept().await {
            let acceptor = acceptor.clone();
            tokio::spawn(async move {
                let Ok(mut tls) = acceptor.accept(tcp).await else {
                    return;
                };
                let mut plain = tokio::net::TcpStream::connect(backend).await.unwrap();
                let _ = tokio::io::copy_bidirectional(&mut tls, &mut plain).await;
            });
        }
    });
    (port, certified.cert.pem())
}

/// An https:// server is reached over TLS: trusted through --ca-cert (a private CA beside the
/// system's roots), refused with a certificate error without it; --ca-cert with an http://
/// server is bad input.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_https_server_is_reached_over_tls() {
    let s = server("tls", |_| {}).await;
    let (port, pem) = tls_proxy(s.addr).await;
    let ca = tmp("tls").join("ca.pem");
    std::fs::write(&ca, pem).unwrap();
    let url = format!("https://localhost:{port}");
    let ca_arg = ca.to_str().unwrap();
    let o = cli(
        &url,
        &[
            "--ca-cert",
            ca_arg,
            "submit",
            "--watch",
            "examples/utorque_forward_cycle.json",
        ],
    )
    .await;
    assert!(o.status.success(), "{}", err(&o));
    let line = out(&o);
    assert!(line.trim_end().ends_with("succeeded"), "{line}");
    let id = line.split_whitespace().next().unwrap().to_string();
    let o = cli(&url, &["--ca-cert", ca_arg, "result", &id]).await;
    assert!(o.status.success(), "{}", err(&o));
    assert!(
        o.stdout.trim_ascii_end() == local_bytes("examples/utorque_forward_cycle.json").as_slice(),
        "the result over TLS is not the local run's"
    );

    let o = cli(&url, &["list"]).await;
    assert_eq!(o.status.code(), Some(1), "{}", err(&o));
    assert!(err(&o).contains("cannot reach the server"), "{}", err(&o));
    assert!(
        err(&o).to_lowercase().contains("certificate"),
        "names the certificate: {}",
        err(&o)
    );

    let o = cli(
        &format!("http://{}", s.addr),
        &["--ca-cert", ca_arg, "list"],
    )
    .await;
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("--ca-cert"), "{}", err(&o));
    s.shutdown().await.unwrap();
}

/// The shipped sample-time sweep (examples/sweeps/sample_time.json) runs as the README says:
/// one row per sample time, the continuous controller first (`null`); the tracking holds up
/// to 2 ms and breaks down beyond the inner loop's discrete-time stability limit (2.34 ms,
/// docs/sampled.md).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sample_time_sweep_shows_the_stability_limit() {
    let s = server("sample-time", |c| c.workers = Some(2)).await;
    let addr = format!("http://{}", s.addr);
    let csv = tmp("sample-time").join("sample_time.csv");
    let sweep = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/sweeps/sample_time.json"
    );
    let o = cli(&addr, &["sweep", sweep, "-o", csv.to_str().unwrap()]).await;
    assert!(o.status.success(), "{}", err(&o));
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    assert_eq!(rows.len(), 7);
    let rms: Vec<f64> = rows
        .iter()
        .map(|r| r[col("rms_error")].parse().unwrap())
        .collect();
    assert_eq!(rows[0][col("controller.sample_time")], "null");
    assert!(rows.iter().all(|r| r[col("state")] == "succeeded"));
    // Continuous, 0.5, 1 and 2 ms: within 0.2 mm of one another (thesis: 0.39 mm RMS).
    for r in &rms[1..4] {
        assert!((r - rms[0]).abs() < 2e-4, "{rms:?}");
    }
    // 3, 4, 5 ms: the inner loop is unstable and the capsule wanders.
    for r in &rms[4..] {
        assert!(*r > 10.0 * rms[0], "{rms:?}");
    }
    s.shutdown().await.unwrap();
}

/// `capsubot fit --remote`: the CSV beside the fit file is read by the CLI and sent inline,
/// the server's fit job prints what the local fit prints, byte for byte; a fit the server
/// refuses exits 2 naming the field.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_remote_fit_prints_what_the_local_fit_prints() {
    let s = server("fit", |c| c.workers = Some(1)).await;
    let addr = format!("http://{}", s.addr);
    let fit = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/fit_friction.json");
    let remote = cli(&addr, &["fit", fit, "--remote"]).await;
    assert!(remote.status.success(), "{}", err(&remote));
    let local = cli(&addr, &["fit", fit]).await;
    assert!(local.status.success(), "{}", err(&local));
    assert!(
        remote.stdout == local.stdout,
        "the server's fit is not the local one"
    );
    let r: serde_json::Value = serde_json::from_slice(&remote.stdout).unwrap();
    assert_eq!(r["converged"], true);

    let dir = tmp("fit-remote");
    let mut bad: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fit).unwrap()).unwrap();
    bad["max_iterations"] = 501.into();
    bad["data"] = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/fit_friction.csv").into();
    let file = dir.join("bad_fit.json");
    std::fs::write(&file, bad.to_string()).unwrap();
    let o = cli(&addr, &["fit", file.to_str().unwrap(), "--remote"]).await;
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("max_iterations"), "{}", err(&o));
}
