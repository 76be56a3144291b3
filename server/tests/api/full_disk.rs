//! The real binary on an SQLite file in a small file system that fills up: nothing is ever
//! acknowledged that was not stored, a refused write answers 507 with a problem document,
//! `/readyz` turns not ready, results that ran meanwhile are kept and written once space
//! returns, and the server recovers by itself.

use std::io::Write;
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::common::*;
use crate::crash::{address, spawn_server_with};

/// A small file system mounted for one test (tmpfs; a loop-mounted ext2 image where tmpfs
/// cannot be mounted), unmounted on drop.
struct SmallFs {
    dir: PathBuf,
    image: Option<PathBuf>,
}

impl SmallFs {
    /// None (saying why) when this process may not mount (not root).
    fn mount(bytes: u64) -> Option<SmallFs> {
        let (_, parent) = temp_db();
        let dir = parent.join("fs");
        std::fs::create_dir_all(&dir).unwrap();
        let size = format!("size={bytes}");
        let ok = |c: &mut Command| c.status().is_ok_and(|s| s.success());
        if ok(Command::new("mount")
            .args(["-t", "tmpfs", "-o", &size, "tmpfs"])
            .arg(&dir))
        {
            return Some(SmallFs { dir, image: None });
        }
        let image = parent.join("fs.img");
        let made = std::fs::File::create(&image).and_then(|f| f.set_len(bytes));
        if made.is_ok()
            && ok(Command::new("mkfs.ext2").args(["-q", "-F"]).arg(&image))
            && ok(Command::new("mount")
                .args(["-o", "loop"])
                .arg(&image)
                .arg(&dir))
        {
            return Some(SmallFs {
                dir,
                image: Some(image),
            });
        }
        let root = Command::new("id")
            .arg("-u")
            .output()
            .is_ok_and(|o| o.stdout.starts_with(b"0\n"));
        assert!(
            !root,
            "running as root, yet neither a tmpfs nor a loop image could be mounted"
        );
        eprintln!("skipped: mounting a small file system needs root (CI runs as root)");
        None
    }

    /// Writes zeros into `filler` until the file system refuses; returns the bytes written.
    fn fill(&self) -> u64 {
        let mut f = std::fs::File::create(self.filler()).unwrap();
        let chunk = vec![0u8; 16 * 1024];
        let mut n = 0;
        while f.write_all(&chunk).is_ok() {
            n += chunk.len() as u64;
        }
        // Whatever is left below a chunk, byte by byte less coarsely.
        let small = [0u8; 512];
        while f.write_all(&small).is_ok() {
            n += small.len() as u64;
        }
        let _ = f.sync_all();
        n
    }

    fn free(&self) {
        std::fs::remove_file(self.filler()).unwrap();
    }

    fn filler(&self) -> PathBuf {
        self.dir.join("filler")
    }
}

impl Drop for SmallFs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.dir).status();
        if let Some(image) = &self.image {
            let _ = std::fs::remove_file(image);
        }
    }
}

/// What one request answered: the ids it acknowledged (2xx), and its status.
async fn acknowledged(r: reqwest::Response) -> (reqwest::StatusCode, Vec<String>, Value) {
    let status = r.status();
    let problem_type = r
        .headers()
        .get(reqwest::header::CONTENT_TYPE)
        .map(|v| v.to_str().unwrap_or("").to_string());
    let body: Value = r.json().await.unwrap_or(Value::Null);
    if !status.is_success() {
        assert_eq!(
            status, 507,
            "a refused write answers 507 Insufficient Storage: {body}"
        );
        assert_eq!(problem_type.as_deref(), Some("application/problem+json"));
        assert_eq!(body["type"], "/problems/insufficient-storage", "{body}");
        assert!(
            body["detail"]
                .as_str()
                .unwrap_or("")
                .contains("out of space"),
            "{body}"
        );
        return (status, Vec::new(), body);
    }
    let mut ids = Vec::new();
    if let Some(jobs) = body["jobs"].as_array() {
        // A batch is one transaction: stored whole (every entry has its id) or refused whole.
        for j in jobs {
            let id = j["id"].as_str();
            ids.push(
                id.unwrap_or_else(|| panic!("a batch entry without its job: {j}"))
                    .to_string(),
            );
        }
    } else if let Some(id) = body["id"].as_str() {
        ids.push(id.to_string());
    }
    assert!(!ids.is_empty(), "a 2xx answer names its job: {body}");
    (status, ids, body)
}

async fn readyz(base: &str) -> (u16, String) {
    let r = get(format!("{base}/readyz")).await;
    (r.status().as_u16(), r.text().await.unwrap())
}

fn spec(name: &str) -> String {
    let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    v["name"] = json!(name);
    v.to_string()
}

fn database_spec(n: usize) -> String {
    let mut v: Value = serde_json::from_str(&example("database_coulomb.json")).unwrap();
    v["friction"]["ground"]["mu"] = json!(0.1 + 0.001 * n as f64);
    v.to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_never_acknowledges_a_job_it_did_not_store() {
    let Some(fs) = SmallFs::mount(24 << 20) else {
        return;
    };
    let db = format!("sqlite://{}", fs.dir.join("capsubot.db").display());
    fill_and_check(&db, &fs).await;
}

/// PostgreSQL with its database in a tablespace on the small file system (its WAL stays on
/// the machine's disk, as with a full data volume): a relation that cannot grow is
/// `disk_full` (53100), and the same promises hold.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_postgres_tablespace_never_acknowledges_a_job_it_did_not_store() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let Some(fs) = SmallFs::mount(24 << 20) else {
        pg.drop_db().await;
        return;
    };
    let ok = |c: &mut Command| c.status().is_ok_and(|s| s.success());
    assert!(
        ok(Command::new("chown").arg("postgres:postgres").arg(&fs.dir)),
        "chown the tablespace"
    );
    let name = pg.url.rsplit('/').next().unwrap().to_string();
    let space = format!("{name}_space");
    let full = format!("{name}_full");
    let admin = std::env::var(PG_ENV).unwrap();
    {
        use sqlx::Connection;
        let mut conn = sqlx::PgConnection::connect(&admin).await.unwrap();
        for q in [
            format!("CREATE TABLESPACE {space} LOCATION '{}'", fs.dir.display()),
            format!("CREATE DATABASE {full} TABLESPACE {space}"),
        ] {
            sqlx::query(sqlx::AssertSqlSafe(q))
                .execute(&mut conn)
                .await
                .unwrap();
        }
    }
    let cleanup = PgCleanup {
        admin: admin.clone(),
        statements: vec![
            format!("DROP DATABASE IF EXISTS {full} WITH (FORCE)"),
            format!("DROP TABLESPACE IF EXISTS {space}"),
        ],
    };
    let db = format!("{}/{full}", admin.rsplit_once('/').unwrap().0);
    fill_and_check(&db, &fs).await;
    drop(cleanup);
    pg.drop_db().await;
}

/// Drops what a test made on the PostgreSQL server, also when it fails: statements run by a
/// fresh connection on a runtime of its own.
struct PgCleanup {
    admin: String,
    statements: Vec<String>,
}

impl Drop for PgCleanup {
    fn drop(&mut self) {
        let (admin, statements) = (self.admin.clone(), std::mem::take(&mut self.statements));
        let _ = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async {
                use sqlx::Connection;
                if let Ok(mut conn) = sqlx::PgConnection::connect(&admin).await {
                    for q in statements {
                        let _ = sqlx::query(sqlx::AssertSqlSafe(q)).execute(&mut conn).await;
                    }
                }
            });
        })
        .join();
    }
}

/// Runs the real server on `db` (whose data lie on `fs`), fills the file system under it and
/// checks every promise: no 2xx for what was not stored, 507 problem documents, `/readyz`
/// not ready, every acknowledged id readable, and after space returns, recovery without a
/// restart and every job succeeded.
async fn fill_and_check(db: &str, fs: &SmallFs) {
    let addr_file = fs.dir.parent().unwrap().join("addr");
    let _child = KillOnDrop(spawn_server_with(db, &addr_file, &["--lease-seconds", "3"]));
    let base = address(&addr_file).await;
    let mut ids: Vec<String> = Vec::new();
    // Before: stored and run as usual.
    ids.push(submit_id(&base, &spec("before")).await);
    wait_for(&base, &ids[0], 30.0, |j| j["state"] == "succeeded").await;
    // Jobs that run while the disk fills: their results must wait, not vanish.
    let mut running = Vec::new();
    for i in 0..2 {
        running.push(submit_id(&base, &slow_spec(&format!("running {i}"))).await);
    }
    wait_for(&base, &running[0], 30.0, |j| j["state"] == "running").await;
    ids.extend(running.iter().cloned());

    let filled = fs.fill();
    assert!(filled > 0);
    let mut refused = 0;
    let mut note = |status: reqwest::StatusCode, got: Vec<String>, ids: &mut Vec<String>| {
        if status == 507 {
            refused += 1;
        }
        ids.extend(got);
    };
    for i in 0..40 {
        let r = post_body(format!("{base}/v1/jobs"), spec(&format!("single {i}"))).await;
        let (status, got, _) = acknowledged(r).await;
        note(status, got, &mut ids);
    }
    for i in 0..5 {
        let batch = json!({"jobs": (0..4).map(|k| json!({"spec": serde_json::from_str::<Value>(&spec(&format!("batch {i}.{k}"))).unwrap()})).collect::<Vec<_>>()});
        let r = post_body(format!("{base}/v1/jobs:batch"), batch.to_string()).await;
        let (status, got, _) = acknowledged(r).await;
        note(status, got, &mut ids);
    }
    for i in 0..5 {
        let r = post_body(format!("{base}/v1/jobs?wait=5"), spec(&format!("wait {i}"))).await;
        let (status, got, _) = acknowledged(r).await;
        note(status, got, &mut ids);
    }
    for _ in 0..2 {
        let r = post_body(
            format!("{base}/v1/fits"),
            crate::fits::fit_example().to_string(),
        )
        .await;
        let (status, got, _) = acknowledged(r).await;
        note(status, got, &mut ids);
    }
    for n in 0..2 {
        let r = post_body(format!("{base}/v1/databases?wait=0"), database_spec(n)).await;
        let (status, got, _) = acknowledged(r).await;
        note(status, got, &mut ids);
    }
    assert!(
        refused > 0,
        "the full disk refused no write: nothing was tested"
    );
    // Not ready while the store refuses writes (a refusal sets it at once).
    let (code, text) = readyz(&base).await;
    assert_eq!(code, 503, "{text}");
    assert!(text.contains("out of space"), "{text}");
    // Every acknowledged id is there even now.
    for id in &ids {
        let r = get(format!("{base}/v1/jobs/{id}")).await;
        assert_eq!(r.status(), 200, "acknowledged job {id} is not stored");
    }

    fs.free();
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        if readyz(&base).await.0 == 200 {
            break;
        }
        assert!(Instant::now() < deadline, "the server did not recover");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Writes are taken again, and every acknowledged job ends as it would have.
    ids.push(submit_id(&base, &spec("after")).await);
    for id in &ids {
        let j = wait_for(&base, id, 120.0, terminal).await;
        assert_eq!(j["state"], "succeeded", "{j}");
    }
    for id in &running {
        let r = get(format!("{base}/v1/jobs/{id}/result")).await;
        assert_eq!(r.status(), 200);
    }
}
