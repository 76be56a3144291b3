//! A PostgreSQL outage under two replicas: requests that need the database answer 503 with
//! Retry-After and a problem document within about the acquire timeout, `/readyz` answers
//! within a second, `/metrics` is served from memory, and everything recovers by itself.
//! The outage is a TCP proxy in front of the test server that drops every connection and
//! refuses new ones, as a stopped database does. Skipped without `CAPSUBOT_TEST_POSTGRES_URL`.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::Value;
use tokio::net::{TcpListener, TcpStream};
use tokio::task::JoinHandle;

use crate::common::*;

/// Forwards 127.0.0.1:`port` to the database; `stop` drops every connection and closes the
/// port (connections are refused), `start` opens it again on the same port.
struct Proxy {
    port: u16,
    target: String,
    tasks: Arc<std::sync::Mutex<Vec<JoinHandle<()>>>>,
}

impl Proxy {
    async fn new(target: &str) -> Proxy {
        let l = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = l.local_addr().unwrap().port();
        let p = Proxy {
            port,
            target: target.to_string(),
            tasks: Arc::default(),
        };
        p.serve(l);
        p
    }

    fn serve(&self, l: TcpListener) {
        let target = self.target.clone();
        let tasks = self.tasks.clone();
        let accept = tokio::spawn(async move {
            while let Ok((mut client, _)) = l.accept().await {
                let target = target.clone();
                let conn = tokio::spawn(async move {
                    if let Ok(mut db) = TcpStream::connect(&target).await {
                        let _ = tokio::io::copy_bidirectional(&mut client, &mut db).await;
                    }
                });
                tasks.lock().unwrap().push(conn);
            }
        });
        self.tasks.lock().unwrap().push(accept);
    }

    fn stop(&self) {
        for t in self.tasks.lock().unwrap().drain(..) {
            t.abort();
        }
    }

    async fn start(&self) {
        let l = TcpListener::bind(("127.0.0.1", self.port)).await.unwrap();
        self.serve(l);
    }
}

/// (status, seconds taken, Retry-After, body) of a request.
async fn timed(req: reqwest::RequestBuilder) -> (u16, f64, Option<String>, String) {
    let t = Instant::now();
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    let retry = r
        .headers()
        .get(reqwest::header::RETRY_AFTER)
        .map(|v| v.to_str().unwrap().to_string());
    let body = r.text().await.unwrap();
    (status, t.elapsed().as_secs_f64(), retry, body)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_outage_answers_503_at_once_and_recovers_by_itself() {
    let Some(pg) = postgres_db().await else {
        return;
    };
    let (host_port, db_name) = {
        let rest = pg.url.split_once("@").unwrap().1;
        let (hp, name) = rest.split_once('/').unwrap();
        (hp.to_string(), name.to_string())
    };
    let proxy = Proxy::new(&host_port).await;
    let user = pg
        .url
        .split_once("://")
        .unwrap()
        .1
        .split_once('@')
        .unwrap()
        .0;
    let url = format!("postgres://{user}@127.0.0.1:{}/{db_name}", proxy.port);
    let mut replicas = Vec::new();
    for _ in 0..2 {
        let mut c = capsubot_server::Config::for_tests(&url);
        c.workers = Some(1);
        c.lease_seconds = 30.0;
        c.shutdown_grace_seconds = 1.0;
        c.database_acquire_timeout_seconds = 1.0;
        replicas.push(capsubot_server::start(c).await.unwrap());
    }
    let bases: Vec<String> = replicas
        .iter()
        .map(|s| format!("http://{}", s.addr))
        .collect();
    let spec = example("utorque_forward_cycle.json");
    let before = submit_id(&bases[0], &spec).await;
    wait_for(&bases[1], &before, 30.0, terminal).await;
    // A scrape while the database answers, so that the job gauges have values to keep.
    for b in &bases {
        assert_eq!(get(format!("{b}/metrics")).await.status(), 200);
    }

    proxy.stop();
    for b in &bases {
        let (status, secs, retry, body) =
            timed(http().post(format!("{b}/v1/jobs")).body(spec.clone())).await;
        assert_eq!(status, 503, "{body}");
        assert!(secs < 3.0, "a submission took {secs} s to fail");
        assert!(retry.is_some(), "503 without Retry-After");
        let doc: Value = serde_json::from_str(&body).unwrap();
        assert_eq!(doc["type"], "/problems/store-unavailable", "{doc}");
        assert!(
            doc["detail"].as_str().unwrap().contains("unreachable"),
            "{doc}"
        );

        let (status, secs, retry, body) = timed(http().get(format!("{b}/v1/jobs/{before}"))).await;
        assert_eq!(status, 503, "{body}");
        assert!(secs < 3.0, "a read took {secs} s to fail");
        assert!(retry.is_some());

        let (status, secs, _, body) = timed(http().get(format!("{b}/"))).await;
        assert_eq!(status, 503, "the dashboard: {body}");
        assert!(secs < 3.0, "the dashboard took {secs} s");

        let (status, secs, _, body) = timed(http().get(format!("{b}/readyz"))).await;
        assert_eq!(status, 503, "{body}");
        assert!(secs < 1.5, "/readyz took {secs} s");

        let (status, secs, _, body) = timed(http().get(format!("{b}/metrics"))).await;
        assert_eq!(status, 200, "{body}");
        assert!(secs < 1.5, "/metrics took {secs} s");
        assert!(body.contains("capsubot_store_up 0"), "{body}");
        assert!(
            body.contains("capsubot_jobs{state=\"succeeded\"} 1"),
            "{body}"
        );
    }

    proxy.start().await;
    let deadline = Instant::now() + Duration::from_secs(20);
    for b in &bases {
        while get(format!("{b}/readyz")).await.status() != 200 {
            assert!(Instant::now() < deadline, "{b} did not recover");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    let after = submit_id(&bases[1], &spec).await;
    let j = wait_for(&bases[0], &after, 30.0, terminal).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    let m = get(format!("{}/metrics", bases[0]))
        .await
        .text()
        .await
        .unwrap();
    assert!(m.contains("capsubot_store_up 1"), "{m}");
    for s in replicas {
        s.shutdown().await.unwrap();
    }
    pg.drop_db().await;
}
