//! Exit codes: 2 for bad input (a bad spec, an unknown id, a wrong argument), 1 for everything
//! else (server unreachable, wrong token, a job that failed).

use std::fmt;

/// Errors the user caused: exit code 2.
#[derive(Debug)]
pub struct BadInput(pub String);

impl fmt::Display for BadInput {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

pub fn bad(msg: impl Into<String>) -> anyhow::Error {
    BadInput(msg.into()).into()
}

/// One clear line for a gRPC status; bad input keeps exit code 2.
pub fn status(server: &str, s: tonic::Status) -> anyhow::Error {
    use tonic::Code;
    match s.code() {
        Code::InvalidArgument => bad(s.message().to_string()),
        Code::NotFound => bad(s.message().to_string()),
        Code::Unauthenticated => anyhow::anyhow!(
            "the server at {server} refused the request: {} (set --token or CAPSUBOT_TOKEN)",
            s.message()
        ),
        Code::ResourceExhausted => anyhow::anyhow!("the server is busy: {}", s.message()),
        Code::Unavailable => {
            anyhow::anyhow!("cannot reach the server at {server}: {}", s.message())
        }
        Code::FailedPrecondition => anyhow::anyhow!("{}", s.message()),
        _ => anyhow::anyhow!("server error ({:?}): {}", s.code(), s.message()),
    }
}
