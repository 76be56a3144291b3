//! kill -9 while jobs run: a restarted server finishes every job, with results identical to
//! an uninterrupted run (the integrator is deterministic).

use std::process::{Child, Command, Stdio};
use std::time::Duration;

use crate::common::*;

fn spawn_server(db: &str, addr_file: &std::path::Path) -> Child {
    spawn_server_with(db, addr_file, &[])
}

/// The real binary on `db` with a 1 s lease, two workers and `extra` flags.
pub fn spawn_server_with(db: &str, addr_file: &std::path::Path, extra: &[&str]) -> Child {
    let _ = std::fs::remove_file(addr_file);
    Command::new(env!("CARGO_BIN_EXE_capsubot-server"))
        .args([
            "--listen",
            "127.0.0.1:0",
            "--database",
            db,
            "--workers",
            "2",
            "--lease-seconds",
            "1",
        ])
        .arg("--addr-file")
        .arg(addr_file)
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

pub async fn address(addr_file: &std::path::Path) -> String {
    for _ in 0..500 {
        if let Ok(a) = std::fs::read_to_string(addr_file)
            && !a.is_empty()
        {
            return format!("http://{a}");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("server did not start");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_restarts_and_finishes_every_job_identically() {
    let (db, dir) = temp_db();
    let addr_file = dir.join("addr");
    let mut child = spawn_server(&db, &addr_file);
    let base = address(&addr_file).await;
    let specs: Vec<String> = (0..3).map(|i| slow_spec(&format!("crash {i}"))).collect();
    let mut ids = Vec::new();
    for s in &specs {
        ids.push(submit_id(&base, s).await);
    }
    wait_for(&base, &ids[0], 30.0, |j| j["state"] == "running").await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    child.kill().unwrap();
    child.wait().unwrap();

    let mut child = spawn_server(&db, &addr_file);
    let base = address(&addr_file).await;
    for (id, spec) in ids.iter().zip(&specs) {
        let j = wait_for(&base, id, 120.0, terminal).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        let body = result_bytes(&base, id).await;
        assert!(
            body == local_result_bytes(spec),
            "job {id}: result differs from an uninterrupted run"
        );
    }
    let first = job(&base, &ids[0]).await;
    assert!(
        first["attempts"].as_i64().unwrap() >= 2,
        "the interrupted job ran again: {first}"
    );
    child.kill().unwrap();
    child.wait().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_worker_keeps_dying_fails_after_max_attempts_with_its_history() {
    let (db, dir) = temp_db();
    let addr_file = dir.join("addr");
    let flags = ["--max-attempts", "3", "--workers", "1"];
    let mut child = spawn_server_with(&db, &addr_file, &flags);
    let mut base = address(&addr_file).await;
    let id = submit_id(&base, &slow_spec("doomed")).await;
    let mut kills = 0;
    loop {
        let j = wait_for(&base, &id, 60.0, |j| j["state"] != "queued").await;
        if j["state"] != "running" {
            break;
        }
        child.kill().unwrap();
        child.wait().unwrap();
        kills += 1;
        assert!(kills <= 4, "still running after 4 kills: {j}");
        // Let the 1 s lease expire, then start again: the sweep at start sees it.
        tokio::time::sleep(Duration::from_millis(1200)).await;
        child = spawn_server_with(&db, &addr_file, &flags);
        base = address(&addr_file).await;
    }
    let j = wait_for(&base, &id, 30.0, terminal).await;
    assert_eq!(kills, 3, "three attempts, each lost: {j}");
    assert_eq!(j["state"], "failed", "{j}");
    assert_eq!(j["attempts"], 3);
    let error = j["error"].as_str().unwrap();
    assert!(
        error.starts_with("worker lost 3 times (max_attempts 3), last on ")
            && error.contains(" at 20"),
        "{j}"
    );
    let errors = j["errors"].as_array().unwrap();
    assert_eq!(errors.len(), 3, "one error per attempt: {j}");
    for (i, e) in errors.iter().enumerate() {
        assert_eq!(e["attempt"], i as i64 + 1);
        assert!(
            e["error"].as_str().unwrap().starts_with("worker lost"),
            "{e}"
        );
        assert!(
            e["worker"].as_str().is_some_and(|w| w.ends_with("/w0")),
            "{e}"
        );
    }
    let page = get(format!("{base}/jobs/{id}")).await.text().await.unwrap();
    assert!(
        page.contains("Failed attempts") && page.matches("worker lost").count() >= 3,
        "the job page shows the history"
    );
    child.kill().unwrap();
    child.wait().unwrap();
}
