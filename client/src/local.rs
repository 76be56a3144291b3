//! Subcommands that run the simulation core in-process.

use std::io::{IsTerminal, Read, Write};
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use capsubot_sim::database::{self, DatabaseSpec};
use capsubot_sim::linearize::{self, LinearizeSpec};
use capsubot_sim::profile::DesignSpec;
use capsubot_sim::{JobSpec, Observer, Progress, SimError};

use crate::Format;
use crate::error::{BadInput, bad};

pub fn read_spec(source: &str) -> anyhow::Result<String> {
    if source == "-" {
        let mut s = String::new();
        std::io::stdin()
            .read_to_string(&mut s)
            .map_err(|e| bad(format!("reading standard input: {e}")))?;
        Ok(s)
    } else {
        std::fs::read_to_string(source).map_err(|e| bad(format!("{source}: {e}")))
    }
}

/// Sim errors caused by the input become `BadInput`, prefixed with the spec's name.
pub fn input_err(source: &str) -> impl Fn(SimError) -> anyhow::Error + '_ {
    move |e| {
        if e.is_invalid_input() {
            BadInput(format!("{source}: {e}")).into()
        } else {
            anyhow::Error::new(e).context(source.to_string())
        }
    }
}

pub fn write_out(output: Option<&PathBuf>, bytes: &[u8]) -> anyhow::Result<()> {
    match output {
        Some(p) => std::fs::write(p, bytes).with_context(|| format!("writing {}", p.display())),
        None => {
            let mut out = std::io::stdout().lock();
            out.write_all(bytes)?;
            if !bytes.ends_with(b"\n") {
                out.write_all(b"\n")?;
            }
            Ok(())
        }
    }
}

/// A one-line progress bar on stderr, redrawn at most ten times a second.
struct Bar {
    last: Option<Instant>,
    started: Instant,
}

impl Observer for Bar {
    fn on_progress(&mut self, p: &Progress) -> ControlFlow<()> {
        let now = Instant::now();
        if self
            .last
            .is_none_or(|l| now - l >= Duration::from_millis(100))
            || p.fraction >= 1.0
        {
            self.last = Some(now);
            let width = 30;
            let filled = ((p.fraction * width as f64).round() as usize).min(width);
            let mut err = std::io::stderr().lock();
            let _ = write!(
                err,
                "\r[{}{}] {:5.1}%  t = {:.3} / {:.3} s  steps {}  {:.1} s",
                "#".repeat(filled),
                " ".repeat(width - filled),
                100.0 * p.fraction,
                p.t,
                p.duration,
                p.steps,
                (now - self.started).as_secs_f64()
            );
            let _ = err.flush();
        }
        ControlFlow::Continue(())
    }
}

pub fn simulate(
    spec: &str,
    output: Option<&PathBuf>,
    format: Format,
    pretty: bool,
) -> anyhow::Result<()> {
    let text = read_spec(spec)?;
    let job = JobSpec::from_json(&text)
        .and_then(JobSpec::normalize)
        .map_err(input_err(spec))?;
    let result = if std::io::stderr().is_terminal() {
        let mut bar = Bar {
            last: None,
            started: Instant::now(),
        };
        let r = capsubot_sim::simulate_with(&job, &mut bar);
        eprintln!();
        r
    } else {
        capsubot_sim::simulate(&job)
    }
    .map_err(input_err(spec))?;
    let bytes = match format {
        Format::Csv => result.series.to_csv().into_bytes(),
        Format::Json if pretty => serde_json::to_vec_pretty(&result)?,
        Format::Json => serde_json::to_vec(&result)?,
    };
    write_out(output, &bytes)
}

pub fn design(spec: &str) -> anyhow::Result<String> {
    let text = read_spec(spec)?;
    let d = DesignSpec::from_json(&text)
        .and_then(DesignSpec::normalize)
        .map_err(input_err(spec))?;
    Ok(serde_json::to_string_pretty(&d.run())?)
}

pub fn database(spec: &str) -> anyhow::Result<String> {
    let text = read_spec(spec)?;
    let d = DatabaseSpec::from_json(&text)
        .and_then(DatabaseSpec::normalize)
        .map_err(input_err(spec))?;
    let db = database::build(&d).map_err(input_err(spec))?;
    Ok(serde_json::to_string_pretty(&db)?)
}

pub fn linearize(spec: &str) -> anyhow::Result<String> {
    let text = read_spec(spec)?;
    let l = LinearizeSpec::from_json(&text)
        .and_then(LinearizeSpec::normalize)
        .map_err(input_err(spec))?;
    Ok(serde_json::to_string_pretty(&linearize::linearize(&l))?)
}
