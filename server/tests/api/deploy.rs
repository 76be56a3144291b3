//! The deployment files name only settings the server has (no Docker engine here to run
//! them, so at least what they say is checked).

use clap::{CommandFactory, Parser};

fn known_env_vars() -> Vec<String> {
    capsubot_server::Config::command()
        .get_arguments()
        .filter_map(|a| a.get_env().map(|e| e.to_string_lossy().into_owned()))
        .collect()
}

#[test]
fn compose_files_and_the_env_sample_use_existing_settings() {
    let known = known_env_vars();
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    for file in [
        "docker/compose.yaml",
        "docker/compose.sqlite.yaml",
        "docker/Dockerfile",
        ".env.sample",
    ] {
        let text = std::fs::read_to_string(format!("{root}/{file}")).unwrap();
        let mut found = 0;
        for word in
            text.split(|c: char| !(c.is_ascii_uppercase() || c == '_' || c.is_ascii_digit()))
        {
            if word.starts_with("CAPSUBOT_") {
                found += 1;
                assert!(
                    known.iter().any(|k| k == word),
                    "{file}: {word} is not a setting of capsubot-server"
                );
            }
        }
        assert!(found > 0, "{file} sets nothing");
    }
    let compose = std::fs::read_to_string(format!("{root}/docker/compose.yaml")).unwrap();
    for role in ["CAPSUBOT_ROLE: api", "CAPSUBOT_ROLE: worker"] {
        assert!(compose.contains(role), "{role}");
    }
    // Every role value written there parses.
    for role in ["all", "api", "worker"] {
        capsubot_server::Config::try_parse_from(["capsubot-server", "--role", role]).unwrap();
    }
}

/// The image's HEALTHCHECK, taken from the Dockerfile and run as the image runs it (the
/// image's CAPSUBOT_LISTEN form, 0.0.0.0:PORT, in the environment; no shell): healthy while
/// the server runs, unhealthy (exit 1) once it is gone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_image_healthcheck_probes_the_server_as_the_image_runs_it() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let dockerfile = std::fs::read_to_string(format!("{root}/docker/Dockerfile")).unwrap();
    let joined = dockerfile.replace("\\\n", " ");
    let line = joined
        .lines()
        .find(|l| l.starts_with("HEALTHCHECK"))
        .expect("a HEALTHCHECK");
    let exec: Vec<String> =
        serde_json::from_str(line.split_once(" CMD ").expect("CMD form").1.trim()).unwrap();
    assert_eq!(exec[0], "/usr/local/bin/capsubot-server", "{exec:?}");
    assert!(dockerfile.contains("CAPSUBOT_LISTEN=0.0.0.0:8080"));

    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let listen = format!("0.0.0.0:{port}");
    let (db, dir) = crate::common::temp_db();
    let addr_file = dir.join("addr");
    let _ = std::fs::remove_file(&addr_file);
    let bin = env!("CARGO_BIN_EXE_capsubot-server");
    let mut server = std::process::Command::new(bin)
        .env("CAPSUBOT_LISTEN", &listen)
        .env("CAPSUBOT_DATABASE", &db)
        .env("CAPSUBOT_WORKERS", "1")
        .arg("--addr-file")
        .arg(&addr_file)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    for _ in 0..500 {
        if std::fs::read_to_string(&addr_file).is_ok_and(|s| !s.is_empty()) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    let probe = || {
        std::process::Command::new(bin)
            .args(&exec[1..])
            .env_clear()
            .env("CAPSUBOT_LISTEN", &listen)
            .output()
            .unwrap()
    };
    let healthy = probe();
    assert!(
        healthy.status.success(),
        "{}",
        String::from_utf8_lossy(&healthy.stderr)
    );
    assert!(String::from_utf8_lossy(&healthy.stdout).starts_with("healthy: HTTP/1.0 200"));
    server.kill().unwrap();
    server.wait().unwrap();
    let gone = probe();
    assert_eq!(gone.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&gone.stderr).contains("unhealthy"));
}
