//! `capsubot`: the command-line tool. Local subcommands run the simulation core in-process.

use std::io::{IsTerminal, Read, Write};
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use capsubot_sim::database::{self, DatabaseSpec};
use capsubot_sim::linearize::{self, LinearizeSpec};
use capsubot_sim::profile::DesignSpec;
use capsubot_sim::{JobSpec, Observer, Progress, SimError};
use clap::{Parser, Subcommand, ValueEnum};

/// Simulation and planning for a 1D capsule robot (capsubot). SI units throughout.
#[derive(Debug, Parser)]
#[command(name = "capsubot", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a job spec locally and print the result (JSON, or the series as CSV).
    Simulate {
        /// Job spec file, or - for standard input.
        spec: String,
        /// Write the result here instead of standard output.
        #[arg(short, long)]
        output: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = Format::Json)]
        format: Format,
        /// Indent the JSON.
        #[arg(long)]
        pretty: bool,
    },
    /// Design one profile cycle from the closed forms (3.48)-(3.60).
    Design {
        /// Design spec file, or -.
        spec: String,
    },
    /// Build a profile database (4.10)-(4.11).
    Database {
        /// Database spec file, or -.
        spec: String,
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
    /// Linearize the smooth-sign model at an operating point.
    Linearize {
        /// Linearization spec file, or -.
        spec: String,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Format {
    Json,
    Csv,
}

/// Errors the user caused: exit code 2.
#[derive(Debug)]
struct BadInput(String);

impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("capsubot: {e:#}");
            if e.downcast_ref::<BadInput>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

fn read_spec(source: &str) -> anyhow::Result<String> {
    if source == "-" {
        let mut s = String::new();
        std::io::stdin()
            .read_to_string(&mut s)
            .map_err(|e| BadInput(format!("reading standard input: {e}")))?;
        Ok(s)
    } else {
        std::fs::read_to_string(source).map_err(|e| BadInput(format!("{source}: {e}")).into())
    }
}

/// Sim errors caused by the input become `BadInput`, prefixed with the spec's name.
fn input_err(source: &str) -> impl Fn(SimError) -> anyhow::Error + '_ {
    move |e| {
        if e.is_invalid_input() {
            BadInput(format!("{source}: {e}")).into()
        } else {
            anyhow::Error::new(e).context(source.to_string())
        }
    }
}

fn write_out(output: Option<&PathBuf>, text: &str) -> anyhow::Result<()> {
    match output {
        Some(p) => std::fs::write(p, text).with_context(|| format!("writing {}", p.display())),
        None => {
            let mut out = std::io::stdout().lock();
            out.write_all(text.as_bytes())?;
            if !text.ends_with('\n') {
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
            let filled = (p.fraction * width as f64).round() as usize;
            let mut err = std::io::stderr().lock();
            let _ = write!(
                err,
                "\r[{}{}] {:5.1}%  t = {:.3} / {:.3} s  steps {}  {:.1} s",
                "#".repeat(filled),
                " ".repeat(width - filled.min(width)),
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

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Simulate {
            spec,
            output,
            format,
            pretty,
        } => {
            let text = read_spec(&spec)?;
            let job = JobSpec::from_json(&text)
                .and_then(JobSpec::normalize)
                .map_err(input_err(&spec))?;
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
            .map_err(input_err(&spec))?;
            let text = match format {
                Format::Csv => result.series.to_csv(),
                Format::Json if pretty => serde_json::to_string_pretty(&result)?,
                Format::Json => serde_json::to_string(&result)?,
            };
            write_out(output.as_ref(), &text)
        }
        Command::Design { spec } => {
            let text = read_spec(&spec)?;
            let d = DesignSpec::from_json(&text)
                .and_then(DesignSpec::normalize)
                .map_err(input_err(&spec))?;
            write_out(None, &serde_json::to_string_pretty(&d.run())?)
        }
        Command::Database { spec, output } => {
            let text = read_spec(&spec)?;
            let d = DatabaseSpec::from_json(&text)
                .and_then(DatabaseSpec::normalize)
                .map_err(input_err(&spec))?;
            let db = database::build(&d).map_err(input_err(&spec))?;
            write_out(output.as_ref(), &serde_json::to_string_pretty(&db)?)
        }
        Command::Linearize { spec } => {
            let text = read_spec(&spec)?;
            let l = LinearizeSpec::from_json(&text)
                .and_then(LinearizeSpec::normalize)
                .map_err(input_err(&spec))?;
            write_out(
                None,
                &serde_json::to_string_pretty(&linearize::linearize(&l))?,
            )
        }
    }
}
