//! Throughput of tiny jobs through the whole service (a bench binary, not a test).
//! Run: `cargo bench -p capsubot-server --bench throughput`.
//!
//! An in-process server (2 workers, fresh SQLite file) and a gRPC client on loopback:
//! * sequential: submit -> WatchJob to the terminal event -> GetResult, one job at a time;
//!   overhead per job = mean latency - the core's own time for the same job.
//! * concurrent: 32 jobs in flight; jobs per second from first submit to last result.

use std::time::Instant;

use capsubot_proto::v1 as pb;
use capsubot_server::Config;
use pb::simulation_client::SimulationClient;

type Client = SimulationClient<tonic::transport::Channel>;

async fn one(c: &mut Client, spec: &str) -> usize {
    let job = c
        .submit_job(pb::SubmitJobRequest {
            spec_json: spec.to_string(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .job
        .unwrap();
    let mut s = c
        .watch_job(pb::WatchJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    while let Some(ev) = s.message().await.unwrap() {
        if let Some(pb::job_event::Event::Finished(f)) = ev.event {
            assert_eq!(f.state, "succeeded");
        }
    }
    c.get_result(pb::GetResultRequest {
        id: job.id,
        format: String::new(),
    })
    .await
    .unwrap()
    .into_inner()
    .body
    .len()
}

#[tokio::main]
async fn main() {
    let spec = std::fs::read_to_string(format!(
        "{}/../examples/utorque_forward_cycle.json",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let dir = std::env::temp_dir().join(format!("capsubot-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut config = Config::for_tests(&format!("sqlite://{}/bench.db", dir.display()));
    config.workers = Some(2);
    config.queue_limit = 100_000;
    let server = capsubot_server::start(config).await.unwrap();
    let mut c = SimulationClient::connect(format!("http://{}", server.addr))
        .await
        .unwrap();

    let job = capsubot_sim::JobSpec::from_json(&spec).unwrap();
    let n_core = 2000;
    let t0 = Instant::now();
    for _ in 0..n_core {
        std::hint::black_box(capsubot_sim::simulate(&job).unwrap());
    }
    let core = t0.elapsed().as_secs_f64() / n_core as f64;

    for _ in 0..20 {
        one(&mut c, &spec).await;
    }
    let n_seq = 300;
    let t0 = Instant::now();
    let mut bytes = 0;
    for _ in 0..n_seq {
        bytes = one(&mut c, &spec).await;
    }
    let latency = t0.elapsed().as_secs_f64() / n_seq as f64;

    let n_conc = 2000;
    let in_flight = 32;
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for k in 0..in_flight {
        let mut c = c.clone();
        let spec = spec.clone();
        tasks.push(tokio::spawn(async move {
            for _ in (k..n_conc).step_by(in_flight) {
                one(&mut c, &spec).await;
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "tiny job: one utorque cycle, {bytes} result bytes, core time {:.1} us",
        core * 1e6
    );
    println!(
        "sequential: mean submit-to-result latency {:.2} ms, overhead beyond the simulation {:.2} ms per job",
        latency * 1e3,
        (latency - core) * 1e3
    );
    println!(
        "concurrent ({in_flight} in flight, 2 workers): {:.0} jobs/s ({n_conc} jobs in {wall:.2} s)",
        n_conc as f64 / wall
    );
    server.shutdown().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
