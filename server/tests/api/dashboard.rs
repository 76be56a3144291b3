//! The dashboard in a real browser: headless Chromium renders the pages, the DOM it produced
//! is checked, and screenshots are saved under target/screenshots/.

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;

use crate::common::*;

fn screenshots() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/screenshots");
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs headless Chromium (Debian's `chromium`, installed by .ci/run) with a fresh profile.
fn chromium(args: &[&str]) -> String {
    let profile = std::env::temp_dir().join(format!(
        "capsubot-chromium-{}-{}",
        std::process::id(),
        args.len()
    ));
    let bin = std::env::var("CHROMIUM").unwrap_or_else(|_| "chromium".into());
    // coreutils `timeout` ends a browser that hangs instead of the whole test run.
    let out = Command::new("timeout")
        .args(["120", &bin])
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {bin} (apt-get install chromium): {e}"));
    let _ = std::fs::remove_dir_all(&profile);
    assert!(
        out.status.success(),
        "chromium failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn dom(url: &str) -> String {
    chromium(&["--virtual-time-budget=3000", "--dump-dom", url])
}

fn shot(url: &str, name: &str, height: u32) {
    let path = screenshots().join(name);
    chromium(&[
        &format!("--window-size=1400,{height}"),
        &format!("--screenshot={}", path.display()),
        url,
    ]);
    assert!(
        std::fs::metadata(&path).unwrap().len() > 10_000,
        "screenshot {name} is empty"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_renders_lists_jobs_comparisons_and_databases() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let mut ids = Vec::new();
    for f in [
        "thesis_triangle_coulomb.json",
        "canonical_lugre_triangle.json",
        "thesis_triangle_lugre.json",
    ] {
        ids.push(submit_id(&base, &example(f)).await);
    }
    let mut jobs = Vec::new();
    for id in &ids {
        let j = wait_for(&base, id, 120.0, terminal).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        jobs.push(j);
    }
    let (coulomb, lugre) = (&ids[0], &ids[1]);

    // The list: every job, its state and its RMS error as the API reports it.
    let html = tokio::task::spawn_blocking({
        let u = format!("{base}/");
        move || dom(&u)
    })
    .await
    .unwrap();
    for j in &jobs {
        assert!(
            html.contains(&format!(
                "<a href=\"/jobs/{}\">{}</a>",
                j["id"].as_str().unwrap(),
                j["name"].as_str().unwrap()
            )),
            "job link missing"
        );
        let rms = j["summary"]["tracking"]["rms_error"].as_f64().unwrap();
        assert!(
            html.contains(&format!("data-metric=\"rms\">{:.3}</td>", rms * 1e3)),
            "rms {rms} missing"
        );
    }
    assert_eq!(html.matches("data-state=\"succeeded\"").count(), 3);
    let filtered = tokio::task::spawn_blocking({
        let u = format!("{base}/?name=coulomb");
        move || dom(&u)
    })
    .await
    .unwrap();
    assert_eq!(
        filtered.matches("data-job-row=").count(),
        1,
        "the name filter keeps the Coulomb job only"
    );

    // A job page: summary values, segments, the plots with their series, the downloads.
    let u = format!("{base}/jobs/{coulomb}");
    let html = tokio::task::spawn_blocking(move || dom(&u)).await.unwrap();
    let rms = jobs[0]["summary"]["tracking"]["rms_error"]
        .as_f64()
        .unwrap();
    assert!(html.contains(&format!(
        "<th scope=\"row\">tracking RMS error [mm]</th><td class=\"num\">{:.4}</td>",
        rms * 1e3
    )));
    for key in [
        "capsule_position",
        "capsule_position_desired",
        "inner_position",
        "capsule_velocity",
        "capsule_acceleration",
        "inner_acceleration",
        "tracking_error",
        "relative_position",
        "force",
    ] {
        assert!(
            html.contains(&format!("data-series=\"{key}\"")),
            "series {key} missing on the job page"
        );
    }
    assert!(
        html.contains("end stop") && html.contains("max force"),
        "limits drawn"
    );
    assert_eq!(
        html.matches("<tr data-segment").count(),
        16,
        "one row per planner segment"
    );
    assert!(html.contains(&format!("href=\"/v1/jobs/{coulomb}/result?format=csv\"")));

    // The comparison: both runs in the table and in every plot.
    let u = format!("{base}/compare?ids={coulomb},{lugre}");
    let html = tokio::task::spawn_blocking(move || dom(&u)).await.unwrap();
    for j in &jobs[..2] {
        let name = j["name"].as_str().unwrap();
        assert!(
            html.contains(&format!(
                "data-series=\"capsule_position\" data-label=\"{name}\""
            )),
            "{name} not overlaid"
        );
    }
    assert!(
        html.contains("data-series=\"inner_bristle\""),
        "LuGre bristles plotted"
    );
    // The list's "Compare selected" form sends ids=a&ids=b.
    let r = get(format!("{base}/compare?ids={coulomb}&ids={lugre}")).await;
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.text()
            .await
            .unwrap()
            .matches("data-series=\"capsule_position\" data-label=")
            .count(),
        2
    );

    // A database page: every row in the tables, feasible and infeasible told apart in the plot.
    let dbs: Value = get(format!("{base}/v1/databases"))
        .await
        .json()
        .await
        .unwrap();
    let key = dbs["databases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["source"] == "analytic")
        .unwrap()["key"]
        .as_str()
        .unwrap()
        .to_string();
    let u = format!("{base}/databases/{key}");
    let html = tokio::task::spawn_blocking(move || dom(&u)).await.unwrap();
    assert!(
        html.contains("data-series=\"utorque_feasible\"")
            && html.contains("data-series=\"utorque_infeasible\"")
    );
    let rows = html.matches("<tr><td class=\"num\">").count()
        + html
            .matches("<tr class=\"cancelled\"><td class=\"num\">")
            .count();
    assert_eq!(rows, 2 * 13 * 21, "every grid row is listed");

    // Screenshots for people (and for the README, see docs/README-screenshots.md).
    let pages = [
        (format!("{base}/"), "list.png", 700),
        (format!("{base}/jobs/{coulomb}"), "job.png", 2600),
        (
            format!("{base}/compare?ids={coulomb},{lugre}"),
            "compare.png",
            2000,
        ),
        (format!("{base}/databases/{key}"), "database.png", 1100),
    ];
    tokio::task::spawn_blocking(move || {
        for (u, name, h) in pages {
            shot(&u, name, h);
        }
    })
    .await
    .unwrap();
    s.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_running_job_page_follows_its_progress() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let id = submit_id(&base, &slow_spec("live")).await;
    wait_for(&base, &id, 20.0, |j| j["state"] == "running").await;
    let u = format!("{base}/jobs/{id}");
    let html = tokio::task::spawn_blocking(move || dom(&u)).await.unwrap();
    // Loaded while running: either the bar moved with the SSE progress events, or the job
    // ended within the browser's time budget and the page reloaded itself to the final plots
    // (the server-rendered page said "running" and had no plots).
    let moved = html.contains("data-live=\"progress\"");
    let reloaded = html.contains("data-state=\"succeeded\"")
        && html.contains("data-series=\"capsule_position\"");
    assert!(
        moved || reloaded,
        "no live update: {}",
        &html[..html.len().min(3000)]
    );
    post_body(format!("{base}/v1/jobs/{id}/cancel"), "").await;
    s.shutdown().await.unwrap();
}
