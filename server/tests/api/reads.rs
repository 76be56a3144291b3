//! Reads of long stored results, part by part (issue 32, part 5): windows, CSV and pages of
//! a series longer than one part agree with the whole result on both backends; a read that
//! cannot get its share of the read budget is refused, not queued forever; watchers learn of
//! an end that nobody announced from the one shared check of the store.

use std::time::{Duration, Instant};

use capsubot_server::config::Role;
use serde_json::Value;

use crate::common::*;

/// 6 s at output_dt = 1e-4 s: 60 001 samples, four parts of a window and eight of a CSV.
fn long_spec(seconds: f64) -> String {
    let mut v: Value = serde_json::from_str(&example("utorque_forward_cycle.json")).unwrap();
    v["motion"][0]["cycles"] = Value::from((seconds * 6.0) as u64);
    v["duration"] = Value::from(seconds);
    v["integrator"] = serde_json::json!({"method": "dopri5", "output_dt": 1e-4});
    v.to_string()
}

/// The window over whole columns, written out independently of the server's envelope: every
/// sample of the window (and one beyond each edge), or per bucket its first and last sample
/// and each column's first minimum and first maximum.
fn reference_window(t: &[f64], cols: &[&[f64]], t0: f64, t1: f64, points: usize) -> Vec<usize> {
    let lo = t.iter().take_while(|&&x| x < t0).count().saturating_sub(1);
    let hi = (t.iter().take_while(|&&x| x <= t1).count() + 1).min(t.len());
    if hi <= lo {
        return vec![];
    }
    if hi - lo <= points {
        return (lo..hi).collect();
    }
    let buckets = (points / (2 + 2 * cols.len())).max(1);
    let mut keep = std::collections::BTreeSet::new();
    for b in 0..buckets {
        let (a, z) = (
            lo + (hi - lo) * b / buckets,
            lo + (hi - lo) * (b + 1) / buckets,
        );
        keep.insert(a);
        keep.insert(z - 1);
        for c in cols {
            let seg = &c[a..z];
            let min = seg.iter().cloned().fold(f64::INFINITY, f64::min);
            let max = seg.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            keep.insert(a + seg.iter().position(|&v| v == min).unwrap());
            keep.insert(a + seg.iter().position(|&v| v == max).unwrap());
        }
    }
    keep.into_iter().collect()
}

async fn long_series_agree_with_the_whole_result(base: &str) {
    let spec = long_spec(6.0);
    let r = post_body(format!("{base}/v1/jobs?wait=60"), spec.clone()).await;
    let job: Value = r.json().await.unwrap();
    assert_eq!(job["state"], "succeeded", "{job}");
    let id = job["id"].as_str().unwrap();
    let bytes = result_bytes(base, id).await;
    assert!(
        bytes == local_result_bytes(&spec),
        "the whole result is the core's"
    );
    let whole: capsubot_sim::SimResult = serde_json::from_slice(&bytes).unwrap();
    let series = &whole.series;
    assert!(series.t.len() > 60_000, "{} samples", series.t.len());
    let columns = series.columns();
    let column = |name: &str| columns.iter().find(|(n, _)| *n == name).unwrap().1;
    for (t0, t1, points, names) in [
        (f64::NEG_INFINITY, f64::INFINITY, 20_000, vec!["force"]),
        (
            0.5,
            5.7,
            2000,
            vec!["capsule_position", "inner_velocity", "force"],
        ),
        (1.0, 1.5, 10_000, vec!["capsule_velocity"]),
        (2.0, 3.6, 1000, vec![]),
        (7.0, 9.0, 100, vec!["force"]),
    ] {
        let q = format!(
            "{base}/v1/jobs/{id}/series?t0={t0}&t1={t1}&points={points}&columns={}",
            names.join(",")
        );
        let w = get_json(q.replace("inf", "1e300")).await;
        let cols: Vec<&[f64]> = names.iter().map(|n| column(n)).collect();
        let keep = reference_window(&series.t, &cols, t0, t1, points);
        let got: Vec<f64> = serde_json::from_value(w["columns"]["t"].clone()).unwrap();
        let want: Vec<f64> = keep.iter().map(|&i| series.t[i]).collect();
        assert_eq!(got, want, "t of {t0}..{t1} at {points} points");
        for n in &names {
            let got: Vec<f64> = serde_json::from_value(w["columns"][n].clone()).unwrap();
            let want: Vec<f64> = keep.iter().map(|&i| column(n)[i]).collect();
            assert_eq!(got, want, "{n} of {t0}..{t1} at {points} points");
        }
        assert_eq!(w["decimated"], keep.windows(2).any(|k| k[1] != k[0] + 1));
    }
    let csv = get(format!("{base}/v1/jobs/{id}/result?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    assert_eq!(csv, series.to_csv(), "the CSV, written part by part");
    let page = get(format!("{base}/jobs/{id}")).await;
    let status = page.status();
    let page = page.text().await.unwrap();
    assert_eq!(status, 200, "{page}");
    assert!(
        page.contains("<h3>Plots</h3>") && page.contains("<svg"),
        "a page with plots"
    );
}

/// Windows, CSV and dashboard pages of a series four parts long: the same samples as the
/// whole result, on SQLite (blob reads in place) and PostgreSQL (`substring`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn long_series_are_read_part_by_part_on_both_backends() {
    let s = start().await;
    long_series_agree_with_the_whole_result(&format!("http://{}", s.addr)).await;
    s.shutdown().await.unwrap();
    if let Some(pg) = postgres_db().await {
        let url = pg.url.clone();
        let s = capsubot_server::start(capsubot_server::Config::for_tests(&url))
            .await
            .unwrap();
        long_series_agree_with_the_whole_result(&format!("http://{}", s.addr)).await;
        s.shutdown().await.unwrap();
        pg.drop_db().await;
    }
}

/// With a read budget smaller than any read, a CSV download the client does not read holds
/// it: another read waits, then is refused with 503 `reads-busy` and `Retry-After`; once the
/// download is dropped, reads go ahead again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_read_that_cannot_get_its_share_of_the_budget_is_refused() {
    let s = start_with(|c| c.read_memory_bytes = 1024).await;
    let base = format!("http://{}", s.addr);
    let r = post_body(format!("{base}/v1/jobs?wait=60"), long_spec(20.0)).await;
    let job: Value = r.json().await.unwrap();
    assert_eq!(job["state"], "succeeded", "{job}");
    let id = job["id"].as_str().unwrap();
    // 200 001 rows, about 30 MB of CSV: more than the sockets buffer, so the download stays
    // in flight while nobody reads it.
    let held = get(format!("{base}/v1/jobs/{id}/result?format=csv")).await;
    assert_eq!(held.status(), 200);
    let asked = Instant::now();
    let refused = get(format!("{base}/v1/jobs/{id}/series?points=100")).await;
    assert_eq!(refused.status(), 503);
    assert!(asked.elapsed() >= Duration::from_secs(4), "it waited first");
    assert!(refused.headers().contains_key("retry-after"));
    let doc: Value = refused.json().await.unwrap();
    assert_eq!(doc["type"], "/problems/reads-busy", "{doc}");
    drop(held);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let r = get(format!("{base}/v1/jobs/{id}/series?points=100")).await;
        if r.status() == 200 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the budget came back: {}",
            r.status()
        );
    }
    s.shutdown().await.unwrap();
}

/// A job that ends with no event for its watchers (here: cancelled in the store directly,
/// as another process on the file would) reaches every watcher through the shared check of
/// the store: one stream of many jobs and a single-job stream alike.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watchers_learn_of_an_unannounced_end_from_the_shared_store_check() {
    let s = start_with(|c| c.role = Role::Api).await;
    let base = format!("http://{}", s.addr);
    let spec = example("utorque_forward_cycle.json");
    let mut ids = Vec::new();
    for _ in 0..3 {
        ids.push(submit_id(&base, &spec).await);
    }
    let many = get(format!("{base}/v1/events?ids={}", ids.join(","))).await;
    let one = get(format!("{base}/v1/jobs/{}/events", ids[0])).await;
    assert_eq!((many.status().as_u16(), one.status().as_u16()), (200, 200));
    for id in &ids {
        s.state.store.cancel(id).await.unwrap();
    }
    let read = |r: reqwest::Response| async move {
        tokio::time::timeout(Duration::from_secs(10), r.text())
            .await
            .expect("the stream ends once every job has ended")
            .unwrap()
    };
    let (many, one) = (read(many).await, read(one).await);
    for id in &ids {
        assert!(
            many.contains("event: finished") && many.contains(&format!("\"id\":\"{id}\"")),
            "{many}"
        );
    }
    assert_eq!(many.matches("event: finished").count(), 3, "{many}");
    assert!(
        one.contains("event: finished") && one.contains("cancelled"),
        "{one}"
    );
    let unknown = get(format!("{base}/v1/events?ids={},nope", ids[0])).await;
    assert_eq!(unknown.status(), 404);
    s.shutdown().await.unwrap();
}

/// A database of the release before (migrations up to 0008: the series blob before
/// `document` and `series_apart` in each row) opens with its results rebuilt series-last, and
/// serves them as before: the whole document, its windows and its CSV.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_stored_before_the_series_moved_last_are_served_after_the_rebuild() {
    use sqlx::Row;
    let (url, dir) = temp_db();
    let old = migrations_before(&dir, "sqlite", "series_last");
    let pool = sqlx::SqlitePool::connect(&format!("{url}?mode=rwc"))
        .await
        .unwrap();
    sqlx::migrate::Migrator::new(old.as_path())
        .await
        .unwrap()
        .run(&pool)
        .await
        .unwrap();
    let spec = long_spec(3.0);
    let document = local_result_bytes(&spec);
    let result: capsubot_sim::SimResult = serde_json::from_slice(&document).unwrap();
    let columns = result.series.columns();
    let blob: Vec<u8> = columns
        .iter()
        .flat_map(|(_, c)| c.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    let id = "00000000-0000-7000-8000-00000000000a";
    sqlx::query(
        "INSERT INTO jobs (id, name, state, priority, spec, spec_hash, ground_friction, inner_friction, created_at, kind) \
         VALUES ($1, 'old', 'succeeded', 0, $2, 'h', 'coulomb', 'coulomb', 1, 'simulation')",
    )
    .bind(id)
    .bind(&spec)
    .execute(&pool)
    .await
    .unwrap();
    sqlx::query(
        "INSERT INTO results (job_id, result, series_columns, series_len, series, document, series_apart) \
         VALUES ($1, '', $2, $3, $4, $5, 0)",
    )
    .bind(id)
    .bind(columns.iter().map(|c| c.0).collect::<Vec<_>>().join(","))
    .bind(result.series.t.len() as i64)
    .bind(&blob)
    .bind(&document)
    .execute(&pool)
    .await
    .unwrap();
    pool.close().await;

    let s = capsubot_server::start(capsubot_server::Config::for_tests(&url))
        .await
        .unwrap();
    let base = format!("http://{}", s.addr);
    assert!(result_bytes(&base, id).await == document, "the document");
    let csv = get(format!("{base}/v1/jobs/{id}/result?format=csv")).await;
    assert_eq!(csv.text().await.unwrap(), result.series.to_csv());
    let w = get_json(format!(
        "{base}/v1/jobs/{id}/series?columns=force&t0=1&t1=1.01"
    ))
    .await;
    let t: Vec<f64> = serde_json::from_value(w["columns"]["t"].clone()).unwrap();
    let first = result.series.t.iter().position(|&x| x == t[0]).unwrap();
    assert_eq!(t, result.series.t[first..first + t.len()]);
    let page = get(format!("{base}/jobs/{id}")).await;
    assert_eq!(page.status(), 200);
    s.shutdown().await.unwrap();

    let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
    let order: Vec<String> =
        sqlx::query("SELECT name FROM pragma_table_info('results') ORDER BY cid")
            .fetch_all(&pool)
            .await
            .unwrap()
            .iter()
            .map(|r| r.get::<String, _>(0))
            .collect();
    assert_eq!(
        order.last().map(String::as_str),
        Some("series"),
        "{order:?}"
    );
    pool.close().await;
}
