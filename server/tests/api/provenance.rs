//! Provenance (issue 33, part 2): every result, job view and database names the engine that
//! made it, and no cache hands out another engine revision's bytes. The server is run against
//! a store written under another revision: its rows are rewritten to look as revision 1's
//! (the release before revisions) would, then the server is started on it again.

use capsubot_sim::database::DatabaseSpec;
use capsubot_sim::spec::FrictionSpec;
use capsubot_sim::{ENGINE_REVISION, ENGINE_VERSION};
use serde_json::{Value, json};

use crate::common::*;

/// A small simulated database (3 x 3 rows of each profile).
fn simulated_database() -> String {
    let mut v: Value = serde_json::from_str(&example("database_coulomb.json")).unwrap();
    v["source"] = json!("simulated");
    v["utorque_grid"] = json!({"small": [1, 3, 1], "big": [10, 12, 1]});
    v["contrarium_grid"] = json!({"small": [1, 3, 1], "big": [10, 12, 1]});
    v.to_string()
}

/// The key revision 1 gave a simulated database: the hash of the spec without the inner
/// friction, and without a revision.
fn revision_1_key(spec: &str) -> String {
    let mut k = DatabaseSpec::from_json(spec).unwrap().normalize().unwrap();
    k.friction.inner = FrictionSpec::None {};
    capsubot_sim::spec::hash_json(&k)
}

fn current() -> Value {
    json!({"revision": ENGINE_REVISION, "version": ENGINE_VERSION})
}

async fn serve(url: &str) -> capsubot_server::RunningServer {
    let mut c = capsubot_server::Config::for_tests(url);
    c.workers = Some(1);
    capsubot_server::start(c).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_of_another_revision_is_read_but_never_served_from_its_caches() {
    let (url, _dir) = temp_db();
    let mut targets = vec![(url, "sqlite")];
    let pg = postgres_db().await;
    if let Some(db) = &pg {
        targets.push((db.url.clone(), "postgres"));
    }
    let spec = example("utorque_forward_cycle.json");
    let database = simulated_database();
    for (url, dialect) in targets {
        // Under this engine: the job, its result, the database and the metrics name it.
        let s = serve(&url).await;
        let base = format!("http://{}", s.addr);
        let r = post_body(format!("{base}/v1/jobs?wait=60"), spec.clone()).await;
        assert_eq!(r.status(), 200, "{dialect}");
        let old: Value = r.json().await.unwrap();
        assert_eq!(old["engine"], current(), "{dialect}: {old}");
        let old_id = old["id"].as_str().unwrap().to_string();
        let old_bytes = result_bytes(&base, &old_id).await;
        let result: Value = serde_json::from_slice(&old_bytes).unwrap();
        assert_eq!(result["engine"], current(), "{dialect}");
        let again: Value = post_body(format!("{base}/v1/jobs?dedupe=true"), spec.clone())
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(
            again["id"], old["id"],
            "{dialect}: dedupe within a revision"
        );
        let r = post_body(format!("{base}/v1/databases?wait=60"), database.clone()).await;
        assert_eq!(r.status(), 200, "{dialect}");
        let built: Value = r.json().await.unwrap();
        assert_eq!(built["engine"], current(), "{dialect}");
        let key = built["key"].as_str().unwrap().to_string();
        let old_key = revision_1_key(&database);
        assert_ne!(key, old_key, "{dialect}: the revision is part of the key");
        let metrics = get(format!("{base}/metrics")).await.text().await.unwrap();
        let info = format!(
            "capsubot_build_info{{version=\"{ENGINE_VERSION}\",revision=\"{ENGINE_REVISION}\"}} 1"
        );
        assert!(metrics.contains(&info), "{dialect}: {info} in /metrics");
        s.shutdown().await.unwrap();

        // The store as revision 1 left it: rows without a version, the database under the
        // key revision 1 computed.
        let db = Db::connect(&url).await;
        db.exec("UPDATE jobs SET engine_revision = 1, engine_version = NULL")
            .await
            .unwrap();
        db.exec(&format!(
            "UPDATE databases SET key = '{old_key}', engine_revision = 1, engine_version = NULL \
             WHERE key = '{key}'"
        ))
        .await
        .unwrap();
        db.close().await;

        let s = serve(&url).await;
        let base = format!("http://{}", s.addr);
        let j = job(&base, &old_id).await;
        assert_eq!(
            j["engine"],
            json!({"revision": 1, "version": "0.1.0"}),
            "{dialect}: an old job names its engine"
        );
        assert_eq!(
            result_bytes(&base, &old_id).await,
            old_bytes,
            "{dialect}: nothing stored is rewritten"
        );
        let r = post_body(format!("{base}/v1/jobs?dedupe=true&wait=60"), spec.clone()).await;
        let new: Value = r.json().await.unwrap();
        assert_ne!(
            new["id"], old["id"],
            "{dialect}: dedupe skips another revision's job"
        );
        assert_eq!(new["state"], "succeeded", "{dialect}: {new}");
        assert_eq!(new["engine"], current(), "{dialect}");
        let again: Value = post_body(format!("{base}/v1/jobs?dedupe=true"), spec.clone())
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(again["id"], new["id"], "{dialect}: and dedupes to this one");

        let r = post_body(format!("{base}/v1/databases?wait=60"), database.clone()).await;
        assert_eq!(r.status(), 200, "{dialect}");
        let rebuilt: Value = r.json().await.unwrap();
        assert_eq!(
            rebuilt["key"], key,
            "{dialect}: rebuilt under this revision's key"
        );
        assert_eq!(rebuilt["engine"], current(), "{dialect}");
        let kept = get(format!("{base}/v1/databases/{old_key}")).await;
        assert_eq!(
            kept.status(),
            200,
            "{dialect}: the old database stays readable"
        );
        let listed: Value = get(format!("{base}/v1/databases"))
            .await
            .json()
            .await
            .unwrap();
        let mut revisions: Vec<(String, i64)> = listed["databases"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| {
                (
                    d["key"].as_str().unwrap().to_string(),
                    d["engine_revision"].as_i64().unwrap(),
                )
            })
            .collect();
        revisions.sort();
        let mut want = vec![
            (old_key.clone(), 1),
            (key.clone(), i64::from(ENGINE_REVISION)),
        ];
        want.sort();
        assert_eq!(
            revisions, want,
            "{dialect}: both listed with their revisions"
        );
        let page = get(format!("{base}/jobs/{old_id}"))
            .await
            .text()
            .await
            .unwrap();
        assert!(
            page.contains("revision 1 (release 0.1.0)"),
            "{dialect}: the dashboard's job page names the engine"
        );
        s.shutdown().await.unwrap();
    }
    if let Some(db) = pg {
        db.drop_db().await;
    }
}
