//! Against the real binary: slow clients cannot exhaust the server, and two processes on one
//! SQLite file share the queue without errors.

use std::time::{Duration, Instant};

use futures::StreamExt;
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::common::*;
use crate::crash::{address, spawn_server_with};

/// True once the server has closed the socket (EOF or reset), waiting at most `within`.
async fn closed_within(s: &mut TcpStream, within: Duration) -> bool {
    let mut buf = [0u8; 512];
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, s.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            Ok(Ok(_)) => continue,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_open_connections_are_closed_by_the_header_timeout_while_healthz_answers() {
    rlimit::increase_nofile_limit(4096).unwrap();
    let (db, dir) = temp_db();
    let addr_file = dir.join("addr");
    // A soft limit of 1024 descriptors, as many systems start services with; the server
    // raises it to the hard limit itself.
    let _ = std::fs::remove_file(&addr_file);
    let mut child = std::process::Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -S -n 1024 && exec {} --listen 127.0.0.1:0 --database {db} --workers 1 \
             --header-timeout-seconds 2 --max-connections-per-client 4096 --addr-file {}",
            env!("CARGO_BIN_EXE_capsubot-server"),
            addr_file.display()
        ))
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let base = address(&addr_file).await;
    let addr = base.trim_start_matches("http://").to_string();
    let opened = Instant::now();
    let mut socks = Vec::new();
    for i in 0..1000 {
        let mut s = TcpStream::connect(&addr).await.unwrap();
        if i % 2 == 0 {
            // Half a request header, never finished.
            s.write_all(b"GET /v1/jobs HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                .await
                .unwrap();
        }
        socks.push(s);
    }
    // Every one of them is still held open, and a new client is served at once.
    for _ in 0..5 {
        let t = Instant::now();
        let r = reqwest::Client::new()
            .get(format!("{base}/healthz"))
            .timeout(Duration::from_secs(2))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        assert!(
            t.elapsed() < Duration::from_secs(1),
            "healthz took {:?}",
            t.elapsed()
        );
    }
    let m = get(format!("{base}/metrics")).await.text().await.unwrap();
    assert!(m.contains("capsubot_connections_refused_total 0\n"), "{m}");
    // All closed by the server within the 2 s header timeout (plus the watchdog's tick and
    // scheduling slack).
    let mut still_open = 0;
    for s in &mut socks {
        let left = Duration::from_secs(5).saturating_sub(opened.elapsed());
        if !closed_within(s, left).await {
            still_open += 1;
        }
    }
    assert_eq!(
        still_open, 0,
        "connections the server did not close in time"
    );
    let r = get(format!("{base}/healthz")).await;
    assert_eq!(r.status(), 200);
    child.kill().unwrap();
    child.wait().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn beyond_max_connections_new_connections_are_refused_quickly() {
    let (db, dir) = temp_db();
    let addr_file = dir.join("addr");
    let mut child = spawn_server_with(&db, &addr_file, &["--max-connections", "20"]);
    let base = address(&addr_file).await;
    let addr = base.trim_start_matches("http://").to_string();
    let mut held = Vec::new();
    for _ in 0..20 {
        held.push(TcpStream::connect(&addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut extra = TcpStream::connect(&addr).await.unwrap();
    assert!(
        closed_within(&mut extra, Duration::from_secs(1)).await,
        "the 21st connection is closed at once, not left waiting"
    );
    drop(held);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let m = get(format!("{base}/metrics")).await.text().await.unwrap();
    assert!(!m.contains("capsubot_connections_refused_total 0\n"), "{m}");
    child.kill().unwrap();
    child.wait().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_processes_on_one_sqlite_file_take_concurrent_submissions_without_errors() {
    let (db, dir) = temp_db();
    let (fa, fb) = (dir.join("a"), dir.join("b"));
    let mut a = spawn_server_with(&db, &fa, &["--workers", "1"]);
    let base_a = address(&fa).await;
    let mut b = spawn_server_with(&db, &fb, &["--workers", "1"]);
    let base_b = address(&fb).await;
    let spec: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    let n = 500;
    let statuses: Vec<(u16, String)> = futures::stream::iter(0..n)
        .map(|i| {
            let base = if i % 2 == 0 { &base_a } else { &base_b };
            let mut s = spec.clone();
            s["name"] = Value::from(format!("two processes {i}"));
            let url = format!("{base}/v1/jobs");
            async move {
                let r = post_body(url, s.to_string()).await;
                let status = r.status().as_u16();
                let body: Value = r.json().await.unwrap_or_default();
                (status, body["id"].as_str().unwrap_or_default().to_string())
            }
        })
        .buffer_unordered(32)
        .collect()
        .await;
    let bad: Vec<_> = statuses.iter().filter(|(s, _)| *s != 202).collect();
    assert!(
        bad.is_empty(),
        "{} submissions failed: {:?}",
        bad.len(),
        &bad[..bad.len().min(5)]
    );
    for (_, id) in &statuses {
        let j = wait_for(&base_a, id, 120.0, terminal).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        assert_eq!(j["attempts"], 1, "run once: {j}");
    }
    // Both processes did work.
    let page: Value = get_json(format!("{base_b}/v1/jobs?limit=500")).await;
    let workers: std::collections::HashSet<_> = page["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|j| {
            j["worker"]
                .as_str()
                .map(|w| w.split('/').next().unwrap().to_string())
        })
        .collect();
    assert_eq!(workers.len(), 2, "{workers:?}");
    for c in [&mut a, &mut b] {
        c.kill().unwrap();
        c.wait().unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_replicas_on_postgres_survive_a_kill_with_every_job_succeeding_once() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("capsubot-replicas-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let flags = ["--workers", "1"];
    let files: Vec<_> = (0..3).map(|i| dir.join(format!("addr{i}"))).collect();
    let mut children = Vec::new();
    let mut bases = Vec::new();
    for f in &files {
        children.push(spawn_server_with(&pg.url, f, &flags));
        bases.push(address(f).await);
    }
    // Ten distinct specs, thirty jobs each (~20 ms of work apiece), round-robin.
    let specs: Vec<String> = (0..10)
        .map(|i| {
            let mut v: Value =
                serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
            v["name"] = Value::from(format!("replicated {i}"));
            v["integrator"] = serde_json::json!({"method": "rk4", "dt": 1e-6});
            v.to_string()
        })
        .collect();
    let mut jobs = Vec::new();
    for n in 0..300 {
        let spec = n % specs.len();
        jobs.push((submit_id(&bases[n % 3], &specs[spec]).await, spec));
    }
    // Kill one replica while the queue is busy, and start it again.
    tokio::time::sleep(Duration::from_millis(500)).await;
    children[1].kill().unwrap();
    children[1].wait().unwrap();
    children[1] = spawn_server_with(&pg.url, &files[1], &flags);
    bases[1] = address(&files[1]).await;
    let locals: Vec<Vec<u8>> = specs.iter().map(|s| local_result_bytes(s)).collect();
    let mut owners = std::collections::HashMap::<String, usize>::new();
    let mut rerun = 0;
    for (id, spec) in &jobs {
        let j = wait_for(&bases[0], id, 120.0, terminal).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        let attempts = j["attempts"].as_i64().unwrap();
        assert!(attempts <= 2, "{j}");
        if attempts == 2 {
            rerun += 1;
            assert!(
                j["errors"][0]["error"]
                    .as_str()
                    .unwrap()
                    .starts_with("worker lost"),
                "{j}"
            );
        }
        *owners
            .entry(
                j["worker"]
                    .as_str()
                    .unwrap()
                    .split('/')
                    .next()
                    .unwrap()
                    .to_string(),
            )
            .or_default() += 1;
        let body = get(format!("{}/v1/jobs/{id}/result", bases[2]))
            .await
            .bytes()
            .await
            .unwrap();
        assert!(
            body.as_ref() == locals[*spec].as_slice(),
            "job {id}: result differs from the local run"
        );
    }
    // The killed replica's instance id changes on restart, so up to four owners.
    assert!(
        owners.len() >= 3,
        "work spread over the replicas: {owners:?}"
    );
    eprintln!(
        "300 jobs on 3 replicas, one killed: {rerun} ran twice after the kill, owners {owners:?}"
    );
    for c in &mut children {
        c.kill().unwrap();
        c.wait().unwrap();
    }
    let _ = std::fs::remove_dir_all(&dir);
    pg.drop_db().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_recovers_when_its_postgres_connections_are_killed() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("capsubot-pgkill-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("addr");
    let mut child = spawn_server_with(&pg.url, &f, &["--workers", "1"]);
    let base = address(&f).await;
    let running = submit_id(&base, &slow_spec("through a database outage")).await;
    wait_for(&base, &running, 30.0, |j| j["state"] == "running").await;
    // Kill every connection of the server (the listener's too).
    use sqlx::Connection;
    let mut admin = sqlx::PgConnection::connect(&pg.url).await.unwrap();
    let killed: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM (SELECT pg_terminate_backend(pid) FROM pg_stat_activity \
         WHERE datname = current_database() AND pid <> pg_backend_pid()) t",
    )
    .fetch_one(&mut admin)
    .await
    .unwrap();
    assert!(killed >= 1, "the server had connections");
    drop(admin);
    // The running job finishes (its heartbeats and finish reconnect), and new work runs.
    let j = wait_for(&base, &running, 60.0, terminal).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    let id = submit_id(&base, &example("utorque_forward_cycle.json")).await;
    assert_eq!(
        wait_for(&base, &id, 30.0, terminal).await["state"],
        "succeeded"
    );
    child.kill().unwrap();
    child.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    pg.drop_db().await;
}

/// A free loopback port (bound, then released for the server to bind).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The first bytes the server answers on `s` within `within` (empty: closed or nothing).
async fn answer_within(s: &mut TcpStream, within: Duration) -> String {
    let mut buf = vec![0u8; 4096];
    match tokio::time::timeout(within, s.read(&mut buf)).await {
        Ok(Ok(n)) => String::from_utf8_lossy(&buf[..n]).into_owned(),
        _ => String::new(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_bodies_are_cut_off_one_client_cannot_hold_every_connection_and_probes_answer() {
    let (db, dir) = temp_db();
    let addr_file = dir.join("addr");
    let probe_port = free_port();
    let _child = KillOnDrop(spawn_server_with(
        &db,
        &addr_file,
        &[
            "--max-connections-per-client",
            "50",
            "--body-timeout-seconds",
            "2",
            "--probe-listen",
            &format!("127.0.0.1:{probe_port}"),
        ],
    ));
    let base = address(&addr_file).await;
    let addr = base.trim_start_matches("http://").to_string();
    let head = "POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n";
    let started = Instant::now();
    let mut slow = Vec::new();
    for _ in 0..50 {
        let mut s = TcpStream::connect(&addr).await.unwrap();
        s.write_all(head.as_bytes()).await.unwrap();
        s.write_all(b"{").await.unwrap();
        slow.push(s);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    // The 51st connection of this client is closed at once.
    let mut extra = TcpStream::connect(&addr).await.unwrap();
    assert!(closed_within(&mut extra, Duration::from_secs(1)).await);
    // The probes answer on their own listener meanwhile, every time.
    let probe = format!("http://127.0.0.1:{probe_port}");
    for path in ["/healthz", "/readyz", "/metrics"] {
        let r = reqwest::Client::new()
            .get(format!("{probe}{path}"))
            .timeout(Duration::from_secs(2))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{path}");
    }
    // Each slow body answers 408 by its deadline (2 s + 100000 B at 64 KiB/s), however
    // often it sends a byte, and its connection closes.
    let mut answers = Vec::new();
    for s in &mut slow {
        let _ = s.write_all(b" ").await;
        let left = Duration::from_secs(8).saturating_sub(started.elapsed());
        answers.push(answer_within(s, left).await);
    }
    let timed_out = answers
        .iter()
        .filter(|a| a.starts_with("HTTP/1.1 408"))
        .count();
    assert_eq!(timed_out, 50, "answers: {:?}", &answers[..3]);
    assert!(
        answers[0].contains("/problems/request-timeout"),
        "{}",
        answers[0]
    );
    for s in &mut slow {
        assert!(closed_within(s, Duration::from_secs(2)).await);
    }
    drop(slow);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let m = get(format!("{probe}/metrics")).await.text().await.unwrap();
    assert!(
        !m.contains("capsubot_connections_refused_per_client_total 0\n"),
        "{m}"
    );
    // The main port serves again once the client let go.
    assert_eq!(get(format!("{base}/healthz")).await.status(), 200);

    // Expect: 100-continue with a body over the limit: 413 at once, never 100.
    let mut s = TcpStream::connect(&addr).await.unwrap();
    s.write_all(
        b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 999999999\r\nExpect: 100-continue\r\n\r\n",
    )
    .await
    .unwrap();
    let a = answer_within(&mut s, Duration::from_secs(2)).await;
    assert!(a.starts_with("HTTP/1.1 413"), "{a}");
    // A POST to no route is 404, to a route without POST 405: routing comes before the
    // content-type check.
    let r = reqwest::Client::new()
        .post(format!("{base}/v1/nowhere"))
        .body("x")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let r = reqwest::Client::new()
        .post(format!("{base}/v1/schemas/job.json"))
        .body("x")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 405);
}

/// A worker paused past its lease (SIGSTOP) whose job another replica took sends no stale
/// progress when it resumes: after the new worker's `started`, the watched simulated time
/// never goes back. PostgreSQL, three real processes (an API replica and two workers).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_paused_worker_that_lost_its_lease_sends_no_progress() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let (_, dir) = temp_db();
    let file = |n: &str| dir.join(format!("addr-{n}"));
    let paused = KillOnDrop(spawn_server_with(
        &pg.url,
        &file("a"),
        &[
            "--role",
            "worker",
            "--workers",
            "1",
            "--max-steps",
            "300000000",
        ],
    ));
    let _a = address(&file("a")).await;
    let _api = KillOnDrop(spawn_server_with(
        &pg.url,
        &file("api"),
        &["--role", "api", "--max-steps", "300000000"],
    ));
    let base = address(&file("api")).await;
    // Ten seconds of work with a sample every millisecond of simulated time.
    let mut spec: Value = serde_json::from_str(&slow_spec("paused")).unwrap();
    spec["integrator"]["dt"] = Value::from(1e-7);
    spec["integrator"]["max_steps"] = Value::from(200_000_000u64);
    let id = submit_id(&base, &spec.to_string()).await;
    wait_for(&base, &id, 30.0, |j| j["state"] == "running").await;
    let events = get(format!("{base}/v1/jobs/{id}/events")).await;
    let collected = tokio::spawn(async move {
        use futures::StreamExt;
        let mut body = events.bytes_stream();
        let mut text = String::new();
        let until = Instant::now() + Duration::from_secs(12);
        while let Ok(Some(Ok(chunk))) =
            tokio::time::timeout(until.saturating_duration_since(Instant::now()), body.next()).await
        {
            text.push_str(&String::from_utf8_lossy(&chunk));
        }
        text
    });
    tokio::time::sleep(Duration::from_secs(3)).await;
    let pid = paused.0.id().to_string();
    let signal = |sig: &str| {
        assert!(
            std::process::Command::new("kill")
                .args([sig, &pid])
                .status()
                .unwrap()
                .success()
        )
    };
    signal("-STOP");
    // Another worker takes the job once the paused one's 1 s lease has expired.
    let _b = KillOnDrop(spawn_server_with(
        &pg.url,
        &file("b"),
        &[
            "--role",
            "worker",
            "--workers",
            "1",
            "--max-steps",
            "300000000",
        ],
    ));
    let taken = wait_for(&base, &id, 30.0, |j| {
        j["attempts"] == 2 && j["state"] == "running"
    })
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    signal("-CONT");
    let text = collected.await.unwrap();
    // Progress after the last `started` (the new worker's) only moves forward.
    let after = text
        .rsplit_once("event: started")
        .map(|(_, rest)| rest)
        .unwrap_or_else(|| panic!("no started event: {text}"));
    let times: Vec<f64> = after
        .split("event: progress")
        .skip(1)
        .filter_map(|e| {
            let data = e.lines().find_map(|l| l.strip_prefix("data: "))?;
            serde_json::from_str::<Value>(data).ok()?["simulated_time"].as_f64()
        })
        .collect();
    assert!(times.len() >= 3, "too few progress events: {times:?}");
    for w in times.windows(2) {
        assert!(
            w[1] >= w[0],
            "a stale progress event from the paused worker: {times:?} (taken over: {taken})"
        );
    }
    pg.drop_db().await;
}
