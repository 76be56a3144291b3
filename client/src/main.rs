//! `capsubot`: run jobs locally, or drive a capsubot-server over gRPC (submit, watch, list,
//! cancel, fetch results), run batch sweeps, and plot results.

mod error;
mod fit;
mod local;
mod plot;
mod remote;
mod retry;
mod sweep;

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use capsubot_proto::v1 as pb;
use clap::{CommandFactory, Parser, Subcommand, ValueEnum};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::error::{BadInput, bad};
use crate::remote::Remote;

/// Simulation and planning for a 1D capsule robot (capsubot), locally or through a
/// capsubot-server. SI units throughout. The remote commands speak gRPC (tonic) to the server.
#[derive(Debug, Parser)]
#[command(name = "capsubot", version, about)]
struct Cli {
    /// Server URL (gRPC and HTTP share its port).
    #[arg(
        long,
        global = true,
        env = "CAPSUBOT_SERVER",
        default_value = "http://127.0.0.1:8080"
    )]
    server: String,
    /// Bearer token for the server's mutating calls.
    #[arg(long, global = true, env = "CAPSUBOT_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM file of the CA (or self-signed certificate) that signed an https:// server's
    /// certificate, trusted beside the system's roots.
    #[arg(long, global = true, env = "CAPSUBOT_CA_CERT")]
    ca_cert: Option<PathBuf>,
    /// Retries of a remote call the server refused for now (429-like RESOURCE_EXHAUSTED: a
    /// full queue; UNAVAILABLE: shutting down, store outage) and, for calls safe to repeat,
    /// of a failed connection; 0: none. Waits as the server asks, else exponential backoff.
    #[arg(long, global = true, env = "CAPSUBOT_RETRIES", default_value_t = 10)]
    retries: u32,
    /// The most seconds one remote call may take with its retries.
    #[arg(long, global = true, env = "CAPSUBOT_RETRY_DEADLINE", default_value_t = 120.0, value_parser = deadline_seconds)]
    retry_deadline: f64,
    /// Output of the job commands: a table for people, JSON for scripts.
    #[arg(long = "output", id = "output_mode", global = true, value_enum, default_value_t = Output::Table)]
    output_mode: Output,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Output {
    Table,
    Json,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Json,
    Csv,
}

/// A job's state, as `list --state` filters it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl From<JobState> for pb::JobState {
    fn from(s: JobState) -> Self {
        match s {
            JobState::Queued => pb::JobState::Queued,
            JobState::Running => pb::JobState::Running,
            JobState::Succeeded => pb::JobState::Succeeded,
            JobState::Failed => pb::JobState::Failed,
            JobState::Cancelled => pb::JobState::Cancelled,
        }
    }
}

/// The file of `-o/--out`. A bare `json`, `table` or `csv` is refused: that is what a kubectl
/// or gh user types for an output format (here `--output` or `--format`), and a file of that
/// name is still `./json`.
fn out_file(s: &str) -> Result<PathBuf, String> {
    match s {
        "json" | "table" | "csv" | "yaml" => Err(format!(
            "-o/--out is the output file; for the {s} format write --output {s} (job commands) or \
             --format {s} (results), or ./{s} for a file of that name"
        )),
        _ => Ok(PathBuf::from(s)),
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a job spec locally and print the result (JSON, or the series as CSV).
    Simulate {
        /// Job spec file, or - for standard input.
        spec: String,
        /// Write here instead of standard output.
        #[arg(short = 'o', long = "out", value_parser = out_file)]
        output: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = Format::Json)]
        format: Format,
        /// Indent the JSON.
        #[arg(long)]
        pretty: bool,
    },
    /// Design one profile cycle from the closed forms (3.48)-(3.60).
    Design {
        spec: String,
        /// Compute on the server instead of locally.
        #[arg(long)]
        remote: bool,
    },
    /// Build a profile database (4.10)-(4.11).
    Database {
        spec: String,
        /// Write here instead of standard output.
        #[arg(short = 'o', long = "out", value_parser = out_file)]
        output: Option<PathBuf>,
        /// Build (or fetch the stored one) on the server.
        #[arg(long)]
        remote: bool,
    },
    /// Estimate friction parameters from a measured trajectory (docs/fit.md).
    Fit {
        /// Fit file: the experiment (a job), the data (inline or a CSV file name), the
        /// parameters to estimate with their bounds.
        spec: String,
        /// Write here instead of standard output.
        #[arg(short = 'o', long = "out", value_parser = out_file)]
        output: Option<PathBuf>,
        /// Run on the server as a fit job (progress shown per iteration) instead of locally;
        /// a CSV named by `data` is read here and sent inline.
        #[arg(long)]
        remote: bool,
    },
    /// Linearize the smooth-sign model at an operating point.
    Linearize {
        spec: String,
        #[arg(long)]
        remote: bool,
    },
    /// Submit job specs to the server and print their ids.
    Submit {
        /// Spec files, or - for standard input.
        #[arg(required = true)]
        specs: Vec<String>,
        /// Follow the jobs with progress bars; exit non-zero if one does not succeed.
        #[arg(long)]
        watch: bool,
        /// Higher runs first.
        #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
        priority: i32,
        /// Idempotency key (with several specs, KEY-0, KEY-1, ...).
        #[arg(long)]
        key: Option<String>,
        /// Return an existing job with the same spec instead of running it again.
        #[arg(long)]
        dedupe: bool,
    },
    /// Follow a job to its end.
    Watch { id: String },
    /// Show a job.
    Status { id: String },
    /// List jobs, newest first.
    List {
        #[arg(long, value_enum)]
        state: Option<JobState>,
        #[arg(long, default_value_t = 50)]
        limit: i32,
    },
    /// Cancel a queued or running job.
    Cancel { id: String },
    /// Fetch a job's result.
    Result {
        id: String,
        #[arg(long, value_enum, default_value_t = Format::Json)]
        format: Format,
        /// Write here instead of standard output.
        #[arg(short = 'o', long = "out", value_parser = out_file)]
        output: Option<PathBuf>,
    },
    /// Plot results (a result file or a job id) like the thesis's Figs 5.1-5.6.
    Plot {
        /// Result file or job id.
        input: String,
        /// Output file, .svg or .png.
        #[arg(short = 'o', long = "out", value_parser = out_file)]
        output: PathBuf,
        /// More results (files or ids) to overlay.
        #[arg(long, num_args = 1..)]
        compare: Vec<String>,
        /// Figure title.
        #[arg(long)]
        title: Option<String>,
    },
    /// Run a sweep of jobs on the server and write one CSV row per job; re-running the same
    /// command resumes an interrupted sweep without running anything twice.
    Sweep {
        file: PathBuf,
        /// Jobs in flight at once.
        #[arg(long, default_value_t = 4)]
        concurrency: usize,
        /// Write the CSV here instead of standard output.
        #[arg(short = 'o', long = "out", value_parser = out_file)]
        output: Option<PathBuf>,
    },
    /// Print a completion script for a shell, e.g.
    /// `capsubot completions bash > /etc/bash_completion.d/capsubot`.
    Completions {
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
    /// Print the manual page (roff), e.g. `capsubot man > capsubot.1`.
    Man,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Completions { shell } => {
            clap_complete::generate(
                shell,
                &mut Cli::command(),
                "capsubot",
                &mut std::io::stdout(),
            );
            return ExitCode::SUCCESS;
        }
        Command::Man => {
            return match clap_mangen::Man::new(Cli::command()).render(&mut std::io::stdout()) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("capsubot: writing the manual page: {e}");
                    ExitCode::from(1)
                }
            };
        }
        _ => {}
    }
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("capsubot: cannot start the async runtime: {e}");
            return ExitCode::from(1);
        }
    };
    match rt.block_on(run(cli)) {
        Ok(code) => code,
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

fn target(cli: &Cli) -> remote::Target {
    remote::Target {
        server: cli.server.clone(),
        token: cli.token.clone(),
        ca_cert: cli.ca_cert.clone(),
        policy: retry::Policy {
            retries: cli.retries,
            deadline: std::time::Duration::from_secs_f64(cli.retry_deadline),
        },
    }
}

/// `--retry-deadline`: seconds, finite, 0..=86400.
fn deadline_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("{s:?} is not a number of seconds"))?;
    if (0.0..=86_400.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("must be within 0..=86400 s, got {s}"))
    }
}

async fn remote(cli: &Cli) -> anyhow::Result<Remote> {
    target(cli).connect().await
}

fn multi() -> MultiProgress {
    if std::io::stderr().is_terminal() {
        MultiProgress::new()
    } else {
        MultiProgress::with_draw_target(ProgressDrawTarget::hidden())
    }
}

fn print_jobs(out: Output, jobs: &[pb::Job]) -> anyhow::Result<()> {
    match out {
        Output::Json => {
            let v: Vec<serde_json::Value> = jobs.iter().map(job_json).collect();
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
        Output::Table => {
            println!(
                "{:<36}  {:<9}  {:<8}  {:<8}  {:>8}  {:>9}  NAME",
                "ID", "STATE", "GROUND", "INNER", "RUN [s]", "RMS [mm]"
            );
            for j in jobs {
                let rms = match &j.summary {
                    Some(pb::job::Summary::SimulationSummary(s)) => s.tracking,
                    _ => None,
                }
                .map_or(String::new(), |t| format!("{:.3}", t.rms_error * 1e3));
                let run = j
                    .wall_time()
                    .map_or(String::new(), |d| format!("{:.2}", d.as_secs_f64()));
                println!(
                    "{:<36}  {:<9}  {:<8}  {:<8}  {:>8}  {:>9}  {}",
                    j.id,
                    j.state().name(),
                    j.ground_friction,
                    j.inner_friction,
                    run,
                    rms,
                    j.name
                );
            }
        }
    }
    Ok(())
}

/// A job as the HTTP API writes it (`GET /v1/jobs/{id}`), for `--output json`.
fn job_json(j: &pb::Job) -> serde_json::Value {
    use capsubot_proto::convert::rfc3339;
    let time = |t: Option<prost_types::Timestamp>| Some(rfc3339(t)).filter(|s| !s.is_empty());
    serde_json::json!({
        "id": j.id, "kind": j.kind().name(),
        "state": j.state().name(), "name": j.name, "spec_hash": j.spec_hash, "priority": j.priority,
        "created_at": time(j.create_time), "started_at": time(j.start_time),
        "finished_at": time(j.finish_time), "worker": j.worker, "attempts": j.attempts,
        "max_attempts": j.max_attempts, "error": j.error,
        "errors": j.errors.iter().map(|e| serde_json::json!({
            "attempt": e.attempt, "at": time(e.time), "worker": e.worker, "error": e.error,
        })).collect::<Vec<_>>(),
        "ground_friction": j.ground_friction, "inner_friction": j.inner_friction,
        "summary": summary_json(j),
        "engine": j.engine.as_ref().map(|e| serde_json::json!({"revision": e.revision, "version": e.version})),
    })
}

/// A job's summary in the JSON shape of the result's `summary` (null without one).
fn summary_json(j: &pb::Job) -> serde_json::Value {
    match &j.summary {
        Some(pb::job::Summary::SimulationSummary(s)) => {
            serde_json::to_value(capsubot_sim::result::Summary::from(s)).unwrap_or_default()
        }
        Some(pb::job::Summary::DatabaseSummary(d)) => {
            serde_json::json!({"key": d.key, "rows": d.rows})
        }
        Some(pb::job::Summary::FitSummary(f)) => serde_json::json!({
            "parameters": f.estimates.iter().map(|e| (e.path.clone(), serde_json::json!(e.value))).collect::<serde_json::Map<_, _>>(),
            "standard_errors": f.estimates.iter().map(|e| (e.path.clone(), serde_json::json!(e.standard_error))).collect::<serde_json::Map<_, _>>(),
            "residual_rms": f.residual_rms, "evaluations": f.evaluations, "iterations": f.iterations,
            "converged": f.converged, "message": f.message, "warnings": f.warnings,
        }),
        None => serde_json::Value::Null,
    }
}

fn exit_for(states: &[pb::JobState]) -> ExitCode {
    if states.iter().all(|s| *s == pb::JobState::Succeeded) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match &cli.command {
        Command::Simulate {
            spec,
            output,
            format,
            pretty,
        } => {
            local::simulate(spec, output.as_ref(), *format, *pretty)?;
        }
        Command::Design { spec, remote: r } => {
            let out = if *r {
                remote(&cli).await?.design(local::read_spec(spec)?).await?
            } else {
                local::design(spec)?
            };
            local::write_out(None, out.as_bytes())?;
        }
        Command::Database {
            spec,
            output,
            remote: r,
        } => {
            let out = if *r {
                remote(&cli)
                    .await?
                    .database(local::read_spec(spec)?)
                    .await?
            } else {
                local::database(spec)?
            };
            local::write_out(output.as_ref(), out.as_bytes())?;
        }
        Command::Fit {
            spec,
            output,
            remote: r,
        } => {
            let out = if *r {
                let fit_json = serde_json::to_string(&fit::load(spec)?)?;
                let mut remote = remote(&cli).await?;
                let job = remote.submit_fit(fit_json).await?;
                let bar = remote::bar(&multi(), &job.id);
                let (state, error) = remote.watch(&job.id, &bar).await?;
                if state != pb::JobState::Succeeded {
                    eprintln!("fit job {} {}: {error}", job.id, state.name());
                    return Ok(ExitCode::from(1));
                }
                // Indented as the local fit prints it.
                let doc: capsubot_sim::fit::FitResult =
                    serde_json::from_slice(&remote.result(&job.id, pb::ResultFormat::Json).await?)?;
                serde_json::to_string_pretty(&doc)?
            } else {
                fit::run(spec)?
            };
            local::write_out(output.as_ref(), out.as_bytes())?;
        }
        Command::Linearize { spec, remote: r } => {
            let out = if *r {
                remote(&cli)
                    .await?
                    .linearize(local::read_spec(spec)?)
                    .await?
            } else {
                local::linearize(spec)?
            };
            local::write_out(None, out.as_bytes())?;
        }
        Command::Submit {
            specs,
            watch,
            priority,
            key,
            dedupe,
        } => {
            let texts: Vec<String> = specs
                .iter()
                .map(|s| local::read_spec(s))
                .collect::<anyhow::Result<_>>()?;
            let mut r = remote(&cli).await?;
            let batch = texts
                .into_iter()
                .enumerate()
                .map(|(i, spec_json)| pb::BatchJob {
                    spec_json,
                    priority: *priority,
                    idempotency_key: key.as_ref().map(|k| {
                        if specs.len() == 1 {
                            k.clone()
                        } else {
                            format!("{k}-{i}")
                        }
                    }),
                    dedupe: *dedupe,
                })
                .collect();
            // One batch: the valid specs are queued together, each bad one is named.
            let mut jobs = Vec::new();
            let mut bad_specs = Vec::new();
            for (answer, name) in r.submit_batch(batch).await?.into_iter().zip(specs) {
                match answer {
                    Ok((job, _)) => jobs.push(job),
                    Err(e) => match e.downcast::<BadInput>() {
                        Ok(b) => bad_specs.push(format!("{name}: {b}")),
                        Err(e) => return Err(e.context(name.clone())),
                    },
                }
            }
            if !bad_specs.is_empty() {
                for j in &jobs {
                    eprintln!("capsubot: queued {}", j.id);
                }
                return Err(bad(bad_specs.join("\n")));
            }
            if !*watch {
                match cli.output_mode {
                    Output::Table => jobs.iter().for_each(|j| println!("{}", j.id)),
                    Output::Json => print_jobs(Output::Json, &jobs)?,
                }
                return Ok(ExitCode::SUCCESS);
            }
            let m = multi();
            let mut tasks = tokio::task::JoinSet::new();
            for (i, j) in jobs.iter().enumerate() {
                let (mut r, bar, id) = (r.clone(), remote::bar(&m, &j.id), j.id.clone());
                tasks.spawn(async move { (i, r.watch(&id, &bar).await) });
            }
            let mut states = vec![pb::JobState::Unspecified; jobs.len()];
            while let Some(res) = tasks.join_next().await {
                let (i, w) = res?;
                states[i] = w?.0;
            }
            for (j, s) in jobs.iter().zip(&states) {
                println!("{}  {}", j.id, s.name());
            }
            return Ok(exit_for(&states));
        }
        Command::Watch { id } => {
            let mut r = remote(&cli).await?;
            let m = multi();
            let (state, err) = r.watch(id, &remote::bar(&m, id)).await?;
            println!(
                "{id}  {}{}",
                state.name(),
                if err.is_empty() {
                    String::new()
                } else {
                    format!("  {err}")
                }
            );
            return Ok(exit_for(&[state]));
        }
        Command::Status { id } => {
            let j = remote(&cli).await?.job(id).await?;
            match cli.output_mode {
                Output::Json => println!("{}", serde_json::to_string_pretty(&job_json(&j))?),
                Output::Table => {
                    let v = job_json(&j);
                    for k in [
                        "id",
                        "name",
                        "state",
                        "spec_hash",
                        "created_at",
                        "started_at",
                        "finished_at",
                        "worker",
                        "error",
                    ] {
                        match &v[k] {
                            serde_json::Value::String(s) if !s.is_empty() => {
                                println!("{k:<12} {s}")
                            }
                            _ => {}
                        }
                    }
                    println!("{:<12} {}", "attempts", j.attempts);
                    if j.summary.is_some() {
                        println!("{:<12} {}", "summary", summary_json(&j));
                    }
                }
            }
        }
        Command::List { state, limit } => {
            let state = state.map(pb::JobState::from);
            let jobs = remote(&cli).await?.list(state, *limit).await?;
            print_jobs(cli.output_mode, &jobs)?;
        }
        Command::Cancel { id } => {
            let j = remote(&cli).await?.cancel(id).await?;
            println!("{}  {}", j.id, j.state().name());
        }
        Command::Result { id, format, output } => {
            let f = match format {
                Format::Json => pb::ResultFormat::Json,
                Format::Csv => pb::ResultFormat::Csv,
            };
            let body = remote(&cli).await?.result(id, f).await?;
            local::write_out(output.as_ref(), &body)?;
        }
        Command::Plot {
            input,
            output,
            compare,
            title,
        } => {
            let mut inputs = vec![input.clone()];
            inputs.extend(compare.iter().cloned());
            let bytes = plot::render(&target(&cli), &inputs, output, title.as_deref()).await?;
            std::fs::write(output, bytes)
                .map_err(|e| anyhow::anyhow!("writing {}: {e}", output.display()))?;
        }
        Command::Sweep {
            file,
            concurrency,
            output,
        } => {
            return run_sweep(&cli, file, (*concurrency).max(1), output.as_ref()).await;
        }
        Command::Completions { .. } | Command::Man => unreachable!("answered in main"),
    }
    Ok(ExitCode::SUCCESS)
}

async fn run_sweep(
    cli: &Cli,
    file: &std::path::Path,
    concurrency: usize,
    output: Option<&PathBuf>,
) -> anyhow::Result<ExitCode> {
    let (sweep, points) = sweep::load(file)?;
    let mut r = remote(cli).await?;
    let total = points.len();
    let bar = ProgressBar::with_draw_target(
        Some(total as u64),
        if std::io::stderr().is_terminal() {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        },
    );
    bar.set_style(
        ProgressStyle::with_template("sweep [{bar:30}] {pos}/{len} jobs {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let mut jobs: BTreeMap<usize, pb::Job> = BTreeMap::new();
    let mut tasks = tokio::task::JoinSet::new();
    let mut next = 0;
    let mut reused = 0;
    let interrupt = tokio::signal::ctrl_c();
    tokio::pin!(interrupt);
    let mut interrupted = false;
    loop {
        // Free slots are filled with one batch request: one round trip and one transaction
        // on the server for up to `concurrency` jobs.
        let free = concurrency.saturating_sub(tasks.len()).min(total - next);
        if free > 0 {
            let batch = points[next..next + free]
                .iter()
                .map(|p| {
                    Ok(pb::BatchJob {
                        spec_json: serde_json::to_string(&p.spec)?,
                        priority: 0,
                        idempotency_key: Some(p.key.clone()),
                        dedupe: false,
                    })
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            for (offset, answer) in r.submit_batch(batch).await?.into_iter().enumerate() {
                let i = next + offset;
                let (job, existing) = answer?;
                reused += usize::from(existing);
                if matches!(
                    job.state(),
                    pb::JobState::Succeeded | pb::JobState::Failed | pb::JobState::Cancelled
                ) {
                    jobs.insert(i, job);
                    bar.inc(1);
                } else {
                    let mut rc = r.clone();
                    tasks.spawn(async move {
                        rc.watch(&job.id, &ProgressBar::hidden()).await?;
                        Ok::<_, anyhow::Error>((i, rc.job(&job.id).await?))
                    });
                }
            }
            next += free;
        }
        if tasks.is_empty() {
            // A batch whose jobs had all ended already (a resumed sweep) leaves nothing to
            // wait for: go on submitting until every point has been sent.
            if next == total {
                break;
            }
            continue;
        }
        tokio::select! {
            done = tasks.join_next() => {
                if let Some(done) = done {
                    let (i, job) = done??;
                    jobs.insert(i, job);
                    bar.inc(1);
                    // Take every other job that ended meanwhile, so the next batch is larger.
                    while let Some(done) = tasks.try_join_next() {
                        let (i, job) = done??;
                        jobs.insert(i, job);
                        bar.inc(1);
                    }
                }
            }
            _ = &mut interrupt => {
                interrupted = true;
                break;
            }
        }
    }
    bar.finish_and_clear();
    let csv = sweep::csv(&sweep, &points, &jobs);
    local::write_out(output, csv.as_bytes())?;
    let count = |s: pb::JobState| jobs.values().filter(|j| j.state() == s).count();
    if interrupted {
        eprintln!(
            "capsubot: sweep interrupted: {} of {total} jobs finished; run the same command again to resume",
            jobs.len()
        );
        return Ok(ExitCode::from(130));
    }
    eprintln!(
        "sweep {}: {total} jobs, {} succeeded, {} failed, {} cancelled ({reused} already on the server)",
        sweep.name,
        count(pb::JobState::Succeeded),
        count(pb::JobState::Failed),
        count(pb::JobState::Cancelled)
    );
    Ok(if count(pb::JobState::Succeeded) == total {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
