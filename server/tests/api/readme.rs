//! The README's service example, run as written against a live server.

use crate::common::*;

fn readme_block() -> String {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md")).unwrap();
    let start = readme
        .find("<!-- service-example")
        .expect("README has the service example");
    let block = &readme[start..readme.find("<!-- /service-example -->").unwrap()];
    let code = block.split("```sh\n").nth(1).unwrap();
    code.split("```").next().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_readme_service_example_runs_as_written() {
    let s = start().await;
    let base = format!("http://{}", s.addr);
    let work = std::env::temp_dir().join(format!("capsubot-readme-{}", std::process::id()));
    std::fs::create_dir_all(&work).unwrap();
    let examples = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples");
    let _ = std::fs::remove_file(work.join("examples"));
    std::os::unix::fs::symlink(examples, work.join("examples")).unwrap();
    let script = readme_block();
    let out = tokio::process::Command::new("bash")
        .args(["-euo", "pipefail", "-c", &script])
        .current_dir(&work)
        .env("BASE", &base)
        .output()
        .await
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("event: snapshot") && stdout.contains("event: finished"),
        "{stdout}"
    );
    let result = std::fs::read(work.join("result.json")).unwrap();
    assert!(
        result == local_result_bytes(&example("thesis_triangle_coulomb.json")),
        "result.json differs from the local run"
    );
    let csv = std::fs::read_to_string(work.join("series.csv")).unwrap();
    assert!(
        csv.starts_with("t,capsule_position,"),
        "{}",
        &csv[..80.min(csv.len())]
    );
    let finished: serde_json::Value =
        serde_json::from_slice(&std::fs::read(work.join("finished.json")).unwrap()).unwrap();
    assert_eq!(finished["state"], "succeeded", "{finished}");
    let batch: serde_json::Value =
        serde_json::from_slice(&std::fs::read(work.join("batch.json")).unwrap()).unwrap();
    let jobs = batch["jobs"].as_array().unwrap();
    assert_eq!(jobs.len(), 2, "{batch}");
    assert_eq!(jobs[1]["priority"], 5, "{batch}");
    let _ = std::fs::remove_dir_all(&work);
    s.shutdown().await.unwrap();
}
