//! Memory and latency of reads of one long stored result, and of many event streams (a bench
//! binary, not a test):
//!
//!   cargo bench -p capsubot-server --bench reads
//!
//! A job of 1e6 samples x 10 columns (100 s of utorque cycles at output_dt = 1e-4 s, an 80 MB
//! stored series) runs on a server with workers; then a fresh `--role api` process on the
//! same SQLite file serves the reads, so that its peak resident memory (VmHWM, reset through
//! /proc/<pid>/clear_refs before each phase) is the reads' alone. Reported, per phase: the
//! answer's size, the peak RSS during the phase and the RSS after it:
//! * 10 concurrent `GET /v1/jobs/{id}/series?points=20000` (the case: `t` only), and
//!   10 with every column;
//! * 5 concurrent dashboard pages of the job (`GET /jobs/{id}`);
//! * 3 concurrent whole results (JSON) and 3 concurrent CSV downloads;
//! * 200 event streams of 100 queued jobs each (`GET /v1/events?ids=`): the time to each
//!   stream's headers, and the latency of 50 other reads (`GET /v1/jobs/{id}`) while they are
//!   open.
//!
//! `CAPSUBOT_BENCH_SERVER` measures another build of the server (the same bench binary, for
//! a before/after of a change).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use futures::StreamExt;
use serde_json::{Value, json};

const STREAMS: usize = 200;
const IDS_PER_STREAM: usize = 100;

struct Server {
    child: Child,
    base: String,
}

impl Server {
    fn start(database: &str, args: &[&str], dir: &std::path::Path) -> Server {
        let addr_file = dir.join("addr");
        let _ = std::fs::remove_file(&addr_file);
        let binary = std::env::var("CAPSUBOT_BENCH_SERVER")
            .unwrap_or_else(|_| env!("CARGO_BIN_EXE_capsubot-server").to_string());
        let child = Command::new(binary)
            .args(["--database", database, "--listen", "127.0.0.1:0"])
            .arg("--addr-file")
            .arg(&addr_file)
            .args([
                "--max-result-bytes",
                "1000000000",
                "--queue-limit",
                "100000",
            ])
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(30);
        let base = loop {
            if let Ok(s) = std::fs::read_to_string(&addr_file)
                && !s.trim().is_empty()
            {
                break format!("http://{}", s.trim());
            }
            assert!(Instant::now() < deadline, "server did not start");
            std::thread::sleep(Duration::from_millis(20));
        };
        Server { child, base }
    }

    /// (VmRSS, VmHWM) [MB].
    fn rss(&self) -> (f64, f64) {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        let kb = |key: &str| -> f64 {
            status
                .lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
                .unwrap_or(f64::NAN)
                / 1024.0
        };
        (kb("VmRSS:"), kb("VmHWM:"))
    }

    /// Starts a new peak: VmHWM becomes VmRSS.
    fn reset_peak(&self) {
        std::fs::write(format!("/proc/{}/clear_refs", self.child.id()), "5").unwrap();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn long_job() -> String {
    json!({
        "name": "reads bench: 1e6 samples",
        "plant": {"capsule_mass": 0.396, "inner_mass": 0.05, "half_stroke": 0.009, "ground_load": "shell"},
        "friction": {"ground": {"model": "coulomb", "mu": 0.1}, "inner": {"model": "coulomb", "mu": 0.2}},
        "motion": [{"profile": "utorque_forward", "accelerations": [4, 22, 22, 4], "cycles": 600}],
        "duration": 100.0,
        "controller": {"law": "ideal"},
        "integrator": {"method": "dopri5", "output_dt": 1e-4}
    })
    .to_string()
}

/// Runs `n` copies of `get(url)` at once; returns the answer size [B] and whether all were 200.
async fn concurrent(c: &reqwest::Client, url: &str, n: usize) -> (usize, Vec<u16>) {
    let answers = futures::future::join_all((0..n).map(|_| async {
        let r = c.get(url).send().await.unwrap();
        let status = r.status().as_u16();
        (r.bytes().await.map_or(0, |b| b.len()), status)
    }))
    .await;
    (
        answers.iter().map(|a| a.0).max().unwrap_or(0),
        answers.iter().map(|a| a.1).collect(),
    )
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

#[tokio::main]
async fn main() {
    let dir = std::env::temp_dir().join(format!("capsubot-reads-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let db = format!("sqlite://{}", dir.join("reads.db").display());
    let c = reqwest::Client::builder()
        .pool_max_idle_per_host(400)
        .build()
        .unwrap();

    let id = {
        let workers = Server::start(&db, &["--workers", "1"], &dir);
        let t = Instant::now();
        let r = c
            .post(format!("{}/v1/jobs?wait=300", workers.base))
            .header("content-type", "application/json")
            .body(long_job())
            .send()
            .await
            .unwrap();
        let job: Value = r.json().await.unwrap();
        assert_eq!(job["state"], "succeeded", "{job}");
        println!(
            "long job: {} s to run and store",
            (t.elapsed().as_secs_f64() * 10.0).round() / 10.0
        );
        job["id"].as_str().unwrap().to_string()
    };

    let s = Server::start(&db, &["--role", "api"], &dir);
    let (base_rss, _) = s.rss();
    println!("api server at rest: {base_rss:.0} MB resident");
    println!(
        "{:<44} {:>12} {:>14} {:>12}  statuses",
        "phase", "answer [KB]", "peak RSS [MB]", "after [MB]"
    );
    let all = "capsule_position,capsule_velocity,capsule_acceleration,inner_position,inner_velocity,\
               inner_acceleration,capsule_position_desired,inner_position_desired,force";
    let phases: [(&str, String, usize); 6] = [
        (
            "10 x series?points=20000 (t)",
            format!("{}/v1/jobs/{id}/series?points=20000", s.base),
            10,
        ),
        (
            "10 x series?points=20000 (all columns)",
            format!("{}/v1/jobs/{id}/series?points=20000&columns={all}", s.base),
            10,
        ),
        ("5 x dashboard page", format!("{}/jobs/{id}", s.base), 5),
        (
            "3 x whole result (JSON)",
            format!("{}/v1/jobs/{id}/result", s.base),
            3,
        ),
        (
            "3 x result as CSV",
            format!("{}/v1/jobs/{id}/result?format=csv", s.base),
            3,
        ),
        (
            "1 x series?points=20000 (t), after",
            format!("{}/v1/jobs/{id}/series?points=20000", s.base),
            1,
        ),
    ];
    for (name, url, n) in phases {
        s.reset_peak();
        let (bytes, statuses) = concurrent(&c, &url, n).await;
        let (after, peak) = s.rss();
        statuses
            .iter()
            .for_each(|&st| assert!(st == 200 || st == 503, "{name}: {st}"));
        println!(
            "{name:<44} {:>12.0} {peak:>14.0} {after:>12.0}  {statuses:?}",
            bytes as f64 / 1e3
        );
    }

    // Queued jobs to follow (no workers here: they stay queued).
    let spec: Value =
        serde_json::from_str(include_str!("../../examples/utorque_forward_cycle.json")).unwrap();
    let mut ids = Vec::new();
    while ids.len() < STREAMS * IDS_PER_STREAM {
        let jobs: Vec<Value> = (0..1000).map(|_| json!({"spec": spec})).collect();
        let r = c
            .post(format!("{}/v1/jobs:batch", s.base))
            .json(&json!({"jobs": jobs}))
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success(), "{}", r.status());
        let v: Value = r.json().await.unwrap();
        ids.extend(
            v["jobs"]
                .as_array()
                .unwrap()
                .iter()
                .map(|j| j["id"].as_str().unwrap().to_string()),
        );
    }
    s.reset_peak();
    let opened = Instant::now();
    let streams = futures::future::join_all(ids.chunks(IDS_PER_STREAM).map(|chunk| {
        let url = format!("{}/v1/events?ids={}", s.base, chunk.join(","));
        let c = c.clone();
        async move {
            let t = Instant::now();
            let r = c.get(url).send().await.unwrap();
            assert_eq!(r.status(), 200);
            let headers = t.elapsed().as_secs_f64();
            let drain = tokio::spawn(async move {
                let mut body = r.bytes_stream();
                while body.next().await.is_some() {}
            });
            (headers, drain)
        }
    }))
    .await;
    let mut headers: Vec<f64> = streams.iter().map(|s| s.0).collect();
    headers.sort_by(f64::total_cmp);
    println!(
        "{STREAMS} streams of {IDS_PER_STREAM} jobs: all open after {:.2} s; time to headers median {:.0} ms, max {:.0} ms",
        opened.elapsed().as_secs_f64(),
        quantile(&headers, 0.5) * 1e3,
        quantile(&headers, 1.0) * 1e3
    );
    let mut reads = Vec::new();
    for i in 0..50 {
        let t = Instant::now();
        let r = c
            .get(format!("{}/v1/jobs/{}", s.base, ids[i * 311]))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        r.bytes().await.unwrap();
        reads.push(t.elapsed().as_secs_f64());
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    reads.sort_by(f64::total_cmp);
    let (after, peak) = s.rss();
    println!(
        "other reads while they are open: median {:.1} ms, p99 {:.1} ms, max {:.1} ms; peak RSS {peak:.0} MB, after {after:.0} MB",
        quantile(&reads, 0.5) * 1e3,
        quantile(&reads, 0.99) * 1e3,
        quantile(&reads, 1.0) * 1e3
    );
    for (_, drain) in streams {
        drain.abort();
    }
    drop(s);
    let _ = std::fs::remove_dir_all(&dir);
}
