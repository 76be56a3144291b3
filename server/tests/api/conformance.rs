//! One store API, two backends, one behaviour: every test here runs against SQLite and, when
//! a test server is configured (`CAPSUBOT_TEST_POSTGRES_URL`), PostgreSQL.

use std::time::Duration;

use capsubot_server::error::ApiError;
use capsubot_server::job::JobState;
use capsubot_server::store::{EncodedResult, NewJob, Store, now_ms};

use crate::common::*;

/// Runs `test` on a fresh store of each backend.
async fn on_each_backend<F, Fut>(test: F)
where
    F: Fn(Store, &'static str) -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    let (url, dir) = temp_db();
    test(Store::open(&url).await.unwrap(), "sqlite").await;
    let _ = std::fs::remove_dir_all(dir);
    if let Some(pg) = postgres_db().await {
        test(Store::open(&pg.url).await.unwrap(), "postgres").await;
        pg.drop_db().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn claims_go_by_priority_then_age_spend_attempts_and_tell_whether_more_wait() {
    on_each_backend(|store, be| async move {
        for (n, p) in [(0, 0), (1, 5), (2, 0), (3, 5)] {
            insert_job(&store, &new_job(n, p), 100).await.unwrap();
        }
        let mut order = Vec::new();
        let mut more = Vec::new();
        while let Some(c) = store.claim("w", 10_000).await.unwrap() {
            assert_eq!(c.job.state, JobState::Running, "{be}");
            assert_eq!(c.job.attempts, 1, "{be}");
            assert_eq!(c.job.worker.as_deref(), Some("w"), "{be}");
            order.push(c.job.name);
            more.push(c.more);
        }
        assert_eq!(order, ["job 1", "job 3", "job 0", "job 2"], "{be}");
        // Each claim tells whether another job was ready: the worker claims again only then.
        assert_eq!(more, [true, true, true, false], "{be}");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_group_claim_gives_the_best_jobs_to_the_owners_in_order_each_under_its_own_lease() {
    on_each_backend(|store, be| async move {
        for (n, p) in [(0, 0), (1, 5), (2, 0), (3, 5), (4, 0)] {
            insert_job(&store, &new_job(n, p), 100).await.unwrap();
        }
        // (worker, job, more) of each claim.
        let seen = |claims: &[capsubot_server::store::Claimed]| -> Vec<(String, String, bool)> {
            claims
                .iter()
                .map(|c| (c.job.worker.clone().unwrap(), c.job.name.clone(), c.more))
                .collect()
        };
        // Three owners, five ready jobs: the three best in claim order, and more remain.
        let claims = store.claim_group(&["a", "b", "c"], 10_000).await.unwrap();
        assert_eq!(
            seen(&claims),
            [
                ("a", "job 1", true),
                ("b", "job 3", true),
                ("c", "job 0", true)
            ]
            .map(|(w, j, m)| (w.into(), j.into(), m)),
            "{be}"
        );
        for c in &claims {
            assert_eq!(
                (c.job.state, c.job.attempts),
                (JobState::Running, 1),
                "{be}"
            );
            assert_eq!(c.job, store.get_job(&c.job.id).await.unwrap(), "{be}");
            assert_eq!(c.spec_json, "{}", "{be}");
            // Each lease is its owner's alone.
            let owner = c.job.worker.as_deref().unwrap();
            assert!(
                store.heartbeat(&c.job.id, owner, 10_000).await.unwrap(),
                "{be}"
            );
            for other in ["a", "b", "c"].into_iter().filter(|o| *o != owner) {
                assert!(
                    !store.heartbeat(&c.job.id, other, 10_000).await.unwrap(),
                    "{be}"
                );
            }
        }
        // Three owners, two ready jobs: the first two owners get them, and none remains.
        let claims = store.claim_group(&["d", "e", "f"], 10_000).await.unwrap();
        assert_eq!(
            seen(&claims),
            [("d", "job 2", false), ("e", "job 4", false)].map(|(w, j, m)| (w.into(), j.into(), m)),
            "{be}"
        );
        assert!(
            store
                .claim_group(&["g", "h"], 10_000)
                .await
                .unwrap()
                .is_empty(),
            "{be}"
        );
        assert!(store.claim("i", 10_000).await.unwrap().is_none(), "{be}");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_handed_job_runs_at_once_only_when_no_ready_job_would_be_claimed_before_it() {
    on_each_backend(|store, be| async move {
        // An empty queue: the job is inserted running under the worker's lease.
        let (row, claimed) = store
            .insert_handed(&new_job(0, 0), 100, "w", 10_000)
            .await
            .unwrap();
        let claimed = claimed.expect("handed over");
        assert_eq!(row.state, JobState::Running, "{be}");
        assert_eq!(
            (row.attempts, row.worker.as_deref()),
            (1, Some("w")),
            "{be}"
        );
        assert!(row.started_at.is_some_and(|t| t >= row.created_at), "{be}");
        assert_eq!(claimed.job, store.get_job(&row.id).await.unwrap(), "{be}");
        assert!(!claimed.more, "{be}");
        // Its lease fences it as a claim's would.
        assert!(store.heartbeat(&row.id, "w", 10_000).await.unwrap(), "{be}");
        assert!(
            !store.heartbeat(&row.id, "x", 10_000).await.unwrap(),
            "{be}"
        );
        assert!(store.claim("x", 10_000).await.unwrap().is_none(), "{be}");

        // A ready queued job of the same priority goes first: the new one is queued behind it.
        let first = new_job(1, 3);
        insert_job(&store, &first, 100).await.unwrap();
        let (row, claimed) = store
            .insert_handed(&new_job(2, 3), 100, "w", 10_000)
            .await
            .unwrap();
        assert!(claimed.is_none(), "{be}");
        assert_eq!((row.state, row.attempts), (JobState::Queued, 0), "{be}");
        assert_eq!((row.worker, row.started_at), (None, None), "{be}");
        // A job of a higher priority is claimed before them: it may run at once.
        let (row, claimed) = store
            .insert_handed(&new_job(3, 4), 100, "w", 10_000)
            .await
            .unwrap();
        assert!(claimed.is_some(), "{be}");
        assert_eq!(row.state, JobState::Running, "{be}");
        let c = store.claim("x", 10_000).await.unwrap().unwrap();
        assert_eq!(c.job.id, first.id, "{be}: the queue's order is kept");

        // The queue limit holds for a hand-over as for any insert, and nothing is stored.
        let over = new_job(4, 9);
        let err = store
            .insert_handed(&over, 1, "w", 10_000)
            .await
            .unwrap_err();
        assert!(
            matches!(
                err,
                ApiError::QueueFull {
                    queued: 1,
                    limit: 1
                }
            ),
            "{be}: {err:?}"
        );
        assert!(store.get_job(&over.id).await.is_err(), "{be}");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_worker_update_is_fenced_by_the_lease_owner() {
    on_each_backend(|store, be| async move {
        insert_job(&store, &new_job(0, 0), 100).await.unwrap();
        let c = store.claim("a", 10_000).await.unwrap().unwrap();
        let id = c.job.id.as_str();
        assert!(store.heartbeat(id, "a", 10_000).await.unwrap(), "{be}");
        assert!(!store.heartbeat(id, "b", 10_000).await.unwrap(), "{be}");
        assert!(
            store.finish_failed(id, "b", "x").await.unwrap().is_none(),
            "{be}"
        );
        assert!(
            store.finish_cancelled(id, "b").await.unwrap().is_none(),
            "{be}"
        );
        assert!(!store.retry_later(id, "b", 0, "x").await.unwrap(), "{be}");
        assert!(!store.requeue_unspent(id, "b").await.unwrap(), "{be}");
        assert_eq!(store.get_job(id).await.unwrap().state, JobState::Running);
        let returned = store.finish_failed(id, "a", "numerical").await.unwrap();
        let j = store.get_job(id).await.unwrap();
        assert_eq!(
            returned.as_ref(),
            Some(&j),
            "{be}: the returned row is the stored one"
        );
        assert_eq!(j.state, JobState::Failed, "{be}");
        assert_eq!(j.error.as_deref(), Some("numerical"));
        assert!(j.errors.contains("\"numerical\""), "{be}: {}", j.errors);
        // Terminal states never change.
        assert!(
            store.finish_cancelled(id, "a").await.unwrap().is_none(),
            "{be}"
        );
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lost_leases_spend_attempts_until_max_attempts_then_fail() {
    on_each_backend(|store, be| async move {
        let mut j = new_job(0, 0);
        j.max_attempts = 2;
        insert_job(&store, &j, 100).await.unwrap();
        for round in 1..=2 {
            let c = store.claim("dead", 1).await.unwrap().unwrap();
            assert_eq!(c.job.attempts, round, "{be}");
            tokio::time::sleep(Duration::from_millis(20)).await;
            let swept = store.sweep_expired().await.unwrap();
            let expect = if round < 2 { (1, 0) } else { (0, 1) };
            assert_eq!((swept.requeued, swept.failed), expect, "{be} round {round}");
        }
        let row = store.get_job(&j.id).await.unwrap();
        assert_eq!(row.state, JobState::Failed, "{be}");
        let error = row.error.unwrap();
        assert!(
            error.starts_with("worker lost 2 times (max_attempts 2), last on dead at 20"),
            "{be}: {error}"
        );
        let errors: Vec<serde_json::Value> = serde_json::from_str(&row.errors).unwrap();
        assert_eq!(errors.len(), 2, "{be}: {errors:?}");
        assert_eq!(errors[0]["attempt"], 1);
        assert_eq!(errors[1]["attempt"], 2);
        assert_eq!(errors[1]["worker"], "dead");
        assert!(
            errors[0]["error"]
                .as_str()
                .unwrap()
                .starts_with("worker lost (its lease expired at 20")
        );
        // A retry later is not claimable before its time; an unspent requeue gives the attempt back.
        insert_job(&store, &new_job(1, 0), 100).await.unwrap();
        let c = store.claim("w", 10_000).await.unwrap().unwrap();
        assert!(
            store
                .retry_later(&c.job.id, "w", now_ms() + 60_000, "db down")
                .await
                .unwrap()
        );
        assert!(
            store.claim("w", 10_000).await.unwrap().is_none(),
            "{be}: backoff respected"
        );
        insert_job(&store, &new_job(2, 0), 100).await.unwrap();
        let c = store.claim("w", 10_000).await.unwrap().unwrap();
        assert!(store.requeue_unspent(&c.job.id, "w").await.unwrap());
        assert_eq!(store.get_job(&c.job.id).await.unwrap().attempts, 0, "{be}");
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_keys_dedupe_and_the_queue_limit() {
    on_each_backend(|store, be| async move {
        let mut a = new_job(0, 0);
        a.idempotency_key = Some("key-1".into());
        let (row, existing) = insert_job(&store, &a, 100).await.unwrap();
        assert!(!existing);
        let mut again = new_job(1, 0);
        again.idempotency_key = Some("key-1".into());
        again.spec_hash = a.spec_hash.clone();
        let (same, existing) = insert_job(&store, &again, 100).await.unwrap();
        assert!(existing && same.id == row.id, "{be}");
        again.spec_hash = "other".into();
        assert!(
            matches!(
                insert_job(&store, &again, 100).await,
                Err(ApiError::Conflict(_))
            ),
            "{be}"
        );
        let mut d = new_job(2, 0);
        d.spec_hash = a.spec_hash.clone();
        d.dedupe = true;
        let (dd, existing) = insert_job(&store, &d, 100).await.unwrap();
        assert!(existing && dd.id == row.id, "{be}: dedupe by spec hash");
        insert_job(&store, &new_job(3, 0), 2).await.unwrap();
        assert!(
            matches!(
                insert_job(&store, &new_job(4, 0), 2).await,
                Err(ApiError::QueueFull {
                    queued: 2,
                    limit: 2
                })
            ),
            "{be}"
        );
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_inserts_with_one_key_make_one_job_and_concurrent_claims_take_each_job_once() {
    on_each_backend(|store, be| async move {
        let inserts = (0..16).map(|n| {
            let store = store.clone();
            async move {
                let mut j = new_job(100 + n, 0);
                j.idempotency_key = Some("race".into());
                j.spec_hash = "same".into();
                insert_job(&store, &j, 1000).await.unwrap().0.id
            }
        });
        let ids = futures::future::join_all(inserts).await;
        assert!(ids.iter().all(|i| *i == ids[0]), "{be}: {ids:?}");
        for n in 0..40 {
            insert_job(&store, &new_job(n, 0), 1000).await.unwrap();
        }
        let claimers = (0..8).map(|w| {
            let store = store.clone();
            tokio::spawn(async move {
                let mut got = Vec::new();
                while let Some(c) = store.claim(&format!("w{w}"), 10_000).await.unwrap() {
                    got.push(c.job.id);
                }
                got
            })
        });
        let mut all: Vec<String> = Vec::new();
        for h in claimers {
            all.extend(h.await.unwrap());
        }
        let n = all.len();
        all.sort();
        all.dedup();
        assert_eq!(
            (n, all.len()),
            (41, 41),
            "{be}: every job claimed exactly once"
        );
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pagination_filters_results_databases_and_cancel() {
    on_each_backend(|store, be| async move {
        for n in 0..7 {
            let mut j = new_job(n, 0);
            j.name = if n % 2 == 0 {
                format!("Even {n}")
            } else {
                format!("odd {n}")
            };
            insert_job(&store, &j, 100).await.unwrap();
        }
        let mut seen = Vec::new();
        let mut before: Option<String> = None;
        loop {
            let page = store
                .list_jobs(None, None, 3, before.as_deref())
                .await
                .unwrap();
            if page.is_empty() {
                break;
            }
            before = page.last().map(|j| j.id.clone());
            seen.extend(page.into_iter().map(|j| j.id));
        }
        assert_eq!(seen.len(), 7, "{be}");
        assert!(seen.windows(2).all(|w| w[0] > w[1]), "{be}: newest first");
        let even = store.list_jobs(None, Some("even"), 10, None).await.unwrap();
        assert_eq!(even.len(), 4, "{be}: case-insensitive name filter");
        // Result round trip, byte for byte.
        let c = store.claim("w", 10_000).await.unwrap().unwrap();
        let spec =
            capsubot_sim::JobSpec::from_json(&example("utorque_forward_cycle.json")).unwrap();
        let result = capsubot_sim::simulate(&spec).unwrap();
        let done = finish_success(&store, &c.job.id, "w", result.clone())
            .await
            .unwrap()
            .expect("our lease");
        assert_eq!(done, store.get_job(&c.job.id).await.unwrap(), "{be}");
        assert_eq!(done.state, JobState::Succeeded, "{be}");
        assert_eq!(
            store.get_result(&c.job.id).await.unwrap().unwrap(),
            result,
            "{be}"
        );
        // The series are stored once, as columns, apart from the records; the document
        // spliced from the two is the served bytes: what the core's result serializes to.
        let stored = store
            .result_document(&c.job.id, true)
            .await
            .unwrap()
            .unwrap()
            .body
            .unwrap();
        assert!(
            matches!(stored, capsubot_server::store::StoredBody::Apart { .. }),
            "{be}: {stored:?}"
        );
        assert_eq!(
            stored.into_document().unwrap(),
            serde_json::to_vec(&result).unwrap(),
            "{be}"
        );
        let queued = store
            .list_jobs(Some(JobState::Queued), None, 10, None)
            .await
            .unwrap();
        assert_eq!(queued.len(), 6, "{be}");
        // Cancel: a queued job at once, a running one by flag.
        let q = store.cancel(&queued[0].id).await.unwrap();
        assert_eq!(q.state, JobState::Cancelled, "{be}");
        let running = store.claim("w", 10_000).await.unwrap().unwrap();
        let r = store.cancel(&running.job.id).await.unwrap();
        assert_eq!(r.state, JobState::Running);
        assert!(
            store.cancel_requested(&running.job.id).await.unwrap(),
            "{be}"
        );
        let counts = store.counts_by_state().await.unwrap();
        assert!(
            counts.contains(&(JobState::Succeeded, 1))
                && counts.contains(&(JobState::Cancelled, 1)),
            "{be}: {counts:?}"
        );
        // Profile databases: stored once per key.
        let dspec =
            capsubot_sim::database::DatabaseSpec::from_json(&example("database_coulomb.json"))
                .unwrap()
                .normalize()
                .unwrap();
        let db = capsubot_sim::database::build(&dspec).unwrap();
        assert!(store.put_database("{}", &db).await.unwrap(), "{be}");
        assert!(
            !store.put_database("{}", &db).await.unwrap(),
            "{be}: once per key"
        );
        let body = store.get_database(&db.key).await.unwrap().unwrap();
        assert_eq!(body, serde_json::to_string(&db).unwrap());
        let list = store.list_databases().await.unwrap();
        assert_eq!(list.len(), 1);
        assert_eq!(
            list[0].rows as usize,
            db.utorque.len() + db.contrarium.len()
        );
        assert!(store.ping().await);
    })
    .await;
}

/// A batch insert answers in order, fails a conflicting key alone, finds keys and hashes made
/// earlier in the same batch, and is refused whole (nothing stored) when its new jobs do not
/// fit in the queue.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batch_inserts_answer_in_order_and_are_all_or_nothing_for_the_queue() {
    on_each_backend(|store, be| async move {
        let keyed = |n: u32, key: &str, hash: &str| NewJob {
            idempotency_key: Some(key.into()),
            spec_hash: hash.into(),
            ..new_job(n, 0)
        };
        let deduped = |n: u32, hash: &str| NewJob {
            dedupe: true,
            spec_hash: hash.into(),
            ..new_job(n, 0)
        };
        let batch = [
            new_job(0, 0),
            keyed(1, "k", "h1"),
            keyed(2, "k", "other"),
            keyed(3, "k", "h1"),
            deduped(4, "h1"),
            new_job(5, 0),
        ];
        let out = store.insert_jobs(&batch, 100).await.unwrap();
        assert_eq!(out.len(), 6, "{be}");
        let ok = |i: usize| out[i].as_ref().unwrap();
        assert_eq!(ok(0).0.id, batch[0].id, "{be}");
        assert!(!ok(0).1 && !ok(1).1, "{be}");
        assert!(
            matches!(out[2], Err(ApiError::Conflict(_))),
            "{be}: {:?}",
            out[2]
        );
        assert_eq!(
            (ok(3).0.id.as_str(), ok(3).1),
            (batch[1].id.as_str(), true),
            "{be}"
        );
        assert_eq!(
            (ok(4).0.id.as_str(), ok(4).1),
            (batch[1].id.as_str(), true),
            "{be}"
        );
        assert_eq!(ok(5).0.id, batch[5].id, "{be}");
        let stored = store.list_jobs(None, None, 100, None).await.unwrap();
        assert_eq!(stored.len(), 3, "{be}");
        // 3 queued, limit 5: two more fit, three do not, and then none of them is stored; the
        // refusal counts the 3 committed jobs, not the batch's two rolled-back inserts.
        let more: Vec<NewJob> = (10..13).map(|n| new_job(n, 0)).collect();
        assert!(
            matches!(
                store.insert_jobs(&more, 5).await,
                Err(ApiError::QueueFull {
                    queued: 3,
                    limit: 5
                })
            ),
            "{be}"
        );
        assert_eq!(
            store.list_jobs(None, None, 100, None).await.unwrap().len(),
            3,
            "{be}"
        );
        assert_eq!(
            store.insert_jobs(&more[..2], 5).await.unwrap().len(),
            2,
            "{be}"
        );
        // A single plain insert checks the limit in its one statement.
        assert!(
            matches!(
                insert_job(&store, &new_job(20, 0), 5).await,
                Err(ApiError::QueueFull {
                    queued: 5,
                    limit: 5
                })
            ),
            "{be}"
        );
    })
    .await;
}

/// SQLite's writer never checkpoints on commit (that stalled a commit for milliseconds): the
/// log grows past SQLite's automatic threshold of 1000 pages until `checkpoint` copies it, all
/// of it while no reader holds an old snapshot.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sqlite_log_is_checkpointed_off_the_writer() {
    let (url, dir) = temp_db();
    let store = Store::open(&url).await.unwrap();
    store.checkpoint().await.unwrap();
    let big = "x".repeat(20_000);
    let jobs: Vec<NewJob> = (0..300)
        .map(|n| NewJob {
            spec_json: big.clone(),
            ..new_job(n, 0)
        })
        .collect();
    for chunk in jobs.chunks(10) {
        store.insert_jobs(chunk, 1000).await.unwrap();
    }
    let (log, copied) = store.checkpoint().await.unwrap();
    assert!(
        log > 1000,
        "the writer checkpointed by itself: {log} frames"
    );
    assert_eq!(copied, log);
    let _ = std::fs::remove_dir_all(dir);
}

/// Result rows of the two earlier forms are served as the same document a new row is: one
/// written before documents were stored (migration 0004: the result without its series, and
/// the series as columns), and one written before the series were kept apart from the
/// document (migration 0007: the whole document, and the series as columns too).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn result_rows_of_earlier_forms_are_served_unchanged() {
    use sqlx::Connection;
    let (url, dir) = temp_db();
    let store = Store::open(&url).await.unwrap();
    insert_job(&store, &new_job(0, 0), 10).await.unwrap();
    let c = store.claim("w", 10_000).await.unwrap().unwrap();
    let spec = capsubot_sim::JobSpec::from_json(&example("utorque_forward_cycle.json")).unwrap();
    let result = capsubot_sim::simulate(&spec).unwrap();
    finish_success(&store, &c.job.id, "w", result.clone())
        .await
        .unwrap()
        .unwrap();
    let mut rest = result.clone();
    rest.series = Default::default();
    let mut conn = sqlx::SqliteConnection::connect(&url).await.unwrap();
    sqlx::query("UPDATE results SET document = NULL, result = $1 WHERE job_id = $2")
        .bind(serde_json::to_string(&rest).unwrap())
        .bind(&c.job.id)
        .execute(&mut conn)
        .await
        .unwrap();
    let served = || async {
        store
            .result_document(&c.job.id, true)
            .await
            .unwrap()
            .unwrap()
            .body
            .unwrap()
            .into_document()
            .unwrap()
    };
    assert!(served().await == serde_json::to_vec(&result).unwrap());
    sqlx::query(
        "UPDATE results SET document = $1, result = '', series_apart = 0 WHERE job_id = $2",
    )
    .bind(serde_json::to_vec(&result).unwrap())
    .bind(&c.job.id)
    .execute(&mut conn)
    .await
    .unwrap();
    drop(conn);
    assert!(served().await == serde_json::to_vec(&result).unwrap());
    assert_eq!(store.get_result(&c.job.id).await.unwrap().unwrap(), result);
    let _ = std::fs::remove_dir_all(dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_group_of_successes_is_fenced_item_by_item_and_stores_each_result() {
    on_each_backend(|store, be| async move {
        for n in 0..3 {
            insert_job(&store, &new_job(n, 0), 100).await.unwrap();
        }
        let owners = ["w0", "w1", "w2"];
        let mut ids = Vec::new();
        for owner in owners {
            ids.push(store.claim(owner, 10_000).await.unwrap().unwrap().job.id);
        }
        let spec =
            capsubot_sim::JobSpec::from_json(&example("utorque_forward_cycle.json")).unwrap();
        let result = capsubot_sim::simulate(&spec).unwrap();
        let encoded: Vec<_> = (0..3)
            .map(|_| EncodedResult::encode(result.clone()).unwrap())
            .collect();
        // The middle item's lease is not "stranger"'s: it alone is refused.
        let items = [
            (ids[0].as_str(), owners[0], &encoded[0]),
            (ids[1].as_str(), "stranger", &encoded[1]),
            (ids[2].as_str(), owners[2], &encoded[2]),
        ];
        let rows = store.finish_stored_group(&items).await.unwrap();
        assert_eq!(rows.len(), 3, "{be}");
        for (i, row) in rows.iter().enumerate() {
            let stored = store.get_job(&ids[i]).await.unwrap();
            if i == 1 {
                assert!(row.is_none(), "{be}: a foreign lease writes nothing");
                assert_eq!(stored.state, JobState::Running, "{be}");
                let doc = store.result_document(&ids[i], true).await.unwrap().unwrap();
                assert!(doc.body.is_none(), "{be}: no result row was written");
            } else {
                assert_eq!(row.as_ref(), Some(&stored), "{be}: returned = stored");
                assert_eq!(stored.state, JobState::Succeeded, "{be}");
                assert_eq!(
                    store.get_result(&ids[i]).await.unwrap().unwrap(),
                    result,
                    "{be}: item {i}'s result round-trips"
                );
            }
        }
        // The refused job's own worker still finishes it later.
        let late = store
            .finish_stored(&ids[1], owners[1], &encoded[1])
            .await
            .unwrap();
        assert_eq!(late.map(|r| r.state), Some(JobState::Succeeded), "{be}");
    })
    .await;
}
