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
