//! The worker pool: N async loops claim jobs from the store and run each simulation on a
//! blocking thread (`spawn_blocking`), so the HTTP/gRPC side stays responsive while every
//! worker is busy. A heartbeat keeps the lease; cancellation is cooperative, checked by the
//! simulation's observer at every output sample and every few hundred integration steps.

use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use capsubot_sim::database::{Database, DatabaseSpec};
use capsubot_sim::fit::{self, FitObserver, FitProgress, FitResult, FitSpec};
use capsubot_sim::footprint::{self, Footprint};
use capsubot_sim::{JobSpec, Observer, Progress, SimError, simulate};
use tokio::sync::{mpsc, watch};
use tracing::Instrument;

use crate::error::ApiError;
use crate::hub::{JobEvent, ProgressView};
use crate::job::JobKind;
use crate::state::{AppState, LeaseClock};
use crate::stop::{Stop, StopFlag};
use crate::store::{self, Claimed, EncodedResult};

/// Starts `n` workers and the recorder they hand their outcomes to; they stop claiming when
/// `stop` turns true, and return once idle (the recorder once every outcome is written).
pub fn spawn(
    state: &AppState,
    n: usize,
    stop: watch::Receiver<bool>,
) -> Vec<tokio::task::JoinHandle<()>> {
    // Bounded: a worker waits when `n` outcomes are already waiting, so at most about two
    // results per worker (one waiting, one in a group being written) are held beside the runs.
    let (record, outcomes) = mpsc::channel(n.max(1));
    let mut handles: Vec<_> = (0..n)
        .map(|i| {
            let state = state.clone();
            let stop = stop.clone();
            let record = record.clone();
            tokio::spawn(async move { worker_loop(state, i, stop, record).await })
        })
        .collect();
    drop(record);
    let state = state.clone();
    handles.push(tokio::spawn(
        async move { record_loop(state, outcomes).await },
    ));
    handles
}

/// A run's outcome on its way to the store.
struct Record {
    claimed: Claimed,
    owner: String,
    outcome: Ready,
    secs: f64,
    span: tracing::Span,
}

/// An outcome ready to write: a success is encoded by its worker (in parallel with the other
/// workers), so the recorder only writes.
enum Ready {
    Success(EncodedResult),
    Other(Outcome),
}

impl Ready {
    fn of(state: &AppState, outcome: Outcome, secs: f64) -> Ready {
        let (name, steps) = match &outcome {
            Outcome::Succeeded(result) => ("succeeded", result.summary.steps),
            Outcome::Fit(result) => ("succeeded", result.steps),
            Outcome::Database(_) => ("succeeded", 0),
            Outcome::Failed(_) => ("failed", 0),
            Outcome::Cancelled => ("cancelled", 0),
            Outcome::Retry(_) => ("retried", 0),
            Outcome::LeaseLost => ("lease_lost", 0),
            Outcome::Requeue => ("requeued", 0),
        };
        state.metrics.job_finished(name, secs, steps);
        match outcome {
            Outcome::Succeeded(result) => match EncodedResult::encode(*result) {
                Ok(stored) => Ready::Success(stored),
                Err(e) => Ready::Other(Outcome::Failed(format!("storing the result: {e}"))),
            },
            Outcome::Fit(result) => match EncodedResult::encode_fit(*result) {
                Ok(stored) => Ready::Success(stored),
                Err(e) => Ready::Other(Outcome::Failed(format!("storing the result: {e}"))),
            },
            other => Ready::Other(other),
        }
    }
}

/// Most outcomes written in one transaction.
const GROUP_MAX: usize = 64;

async fn worker_loop(
    state: AppState,
    index: usize,
    mut stop: watch::Receiver<bool>,
    record: mpsc::Sender<Record>,
) {
    let owner = format!("{}/w{index}", state.instance);
    let lease_ms = state.config.lease().as_millis() as i64;
    // With PostgreSQL, NOTIFY wakes idle workers; the poll is only the fallback.
    let idle_poll = if state.store.postgres().is_some() {
        Duration::from_secs(2)
    } else {
        Duration::from_millis(250)
    };
    // Claim at once after a job only when the claim saw another ready job; else wait for a
    // wake-up (a submission's notify_one leaves a permit when every worker is busy) or the poll.
    let mut claim_now = true;
    loop {
        if *stop.borrow() {
            return;
        }
        if !claim_now {
            // Parked: a submission may hand its job over, else a wake-up or the poll ends
            // the wait and the worker claims.
            let (ticket, mut handed) = state.idle.park(&owner);
            let (resolved, woken) = tokio::select! {
                job = &mut handed => (Some(job.ok()), false),
                _ = state.wake.notified() => (None, true),
                _ = tokio::time::sleep(idle_poll) => (None, false),
                _ = stop.changed() => (None, false),
            };
            let job = match resolved {
                Some(job) => job,
                None if state.idle.unpark(ticket) => None,
                // Taken by a submission: its job arrives, or the channel closes (queued).
                None => {
                    let job = handed.await.ok();
                    if woken && job.is_some() {
                        // The wake-up was meant for a queued job: pass it on.
                        state.wake.notify_one();
                    }
                    job
                }
            };
            match job {
                Some(claimed) => {
                    if !work(&state, &owner, claimed, &record).await {
                        return;
                    }
                }
                None => claim_now = true,
            }
            continue;
        }
        match state
            .claims
            .claim(&state.store, &state.metrics, &owner, lease_ms)
            .await
        {
            Ok(Some(claimed)) => {
                claim_now = claimed.more;
                if claimed.more {
                    // Pass the baton: another idle worker (here, or the next to finish) takes
                    // the next ready job instead of sleeping until its poll.
                    state.wake.notify_one();
                }
                if !work(&state, &owner, claimed, &record).await {
                    return;
                }
            }
            Ok(None) => claim_now = false,
            Err(e) => {
                tracing::error!(error = %e, "claim failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

/// Runs a claimed job and hands its outcome to the recorder; false when the recorder is gone.
async fn work(
    state: &AppState,
    owner: &str,
    claimed: Claimed,
    record: &mpsc::Sender<Record>,
) -> bool {
    let span = tracing::info_span!("job", id = %claimed.job.id, attempt = claimed.job.attempts, worker = %owner);
    let (claimed, outcome, secs) = run_job(state, owner, claimed)
        .instrument(span.clone())
        .await;
    let outcome = span.in_scope(|| Ready::of(state, outcome, secs));
    let r = Record {
        claimed,
        owner: owner.to_string(),
        outcome,
        secs,
        span,
    };
    if record.send(r).await.is_err() {
        tracing::error!("the recorder is gone; the job runs again when its lease expires");
        return false;
    }
    true
}

/// Writes the workers' outcomes while they claim and run the next jobs, so the store's round
/// trips overlap the work instead of adding to it. Outcomes that arrive while a write is in
/// flight are written together: the successes among them in one transaction (group commit),
/// each still fenced by its own lease. Ends when every worker has ended and all is written.
async fn record_loop(state: AppState, mut outcomes: mpsc::Receiver<Record>) {
    let mut batch = Vec::with_capacity(GROUP_MAX);
    while outcomes.recv_many(&mut batch, GROUP_MAX).await > 0 {
        let mut successes = Vec::new();
        for r in batch.drain(..) {
            match r.outcome {
                Ready::Success(stored) => {
                    successes.push((r.claimed, r.owner, stored, r.secs, r.span))
                }
                Ready::Other(outcome) => {
                    finish(&state, &r.owner, &r.claimed, outcome, r.secs)
                        .instrument(r.span)
                        .await
                }
            }
        }
        record_successes(&state, successes).await;
    }
}

/// Records successes in one transaction; when the group fails, one by one, so that one bad
/// item cannot take the others with it.
async fn record_successes(
    state: &AppState,
    successes: Vec<(Claimed, String, EncodedResult, f64, tracing::Span)>,
) {
    if successes.is_empty() {
        return;
    }
    let items: Vec<_> = successes
        .iter()
        .map(|(c, owner, stored, ..)| (c.job.id.as_str(), owner.as_str(), stored))
        .collect();
    let rows = match state.store.finish_stored_group(&items).await {
        Ok(rows) => rows,
        Err(e) if successes.len() > 1 => {
            tracing::warn!(error = %e, jobs = successes.len(), "writing a group of results failed; writing them one by one");
            for (claimed, owner, stored, secs, span) in &successes {
                let row = record_success(state, owner, claimed, stored)
                    .instrument(span.clone())
                    .await;
                published_success(state, row, *secs, span);
            }
            return;
        }
        Err(e) => {
            let (claimed, owner, stored, secs, span) = &successes[0];
            let row = if e.is_store_fault() {
                record_success(state, owner, claimed, stored)
                    .instrument(span.clone())
                    .await
            } else {
                settle_store_error(state, owner, claimed, e)
                    .instrument(span.clone())
                    .await
            };
            published_success(state, row, *secs, span);
            return;
        }
    };
    for ((.., secs, span), row) in successes.iter().zip(rows) {
        published_success(state, row, *secs, span);
    }
}

/// One success written alone; a store error is settled as in [`finish`].
async fn record_success(
    state: &AppState,
    owner: &str,
    claimed: &Claimed,
    stored: &EncodedResult,
) -> Option<store::JobRow> {
    let id = claimed.job.id.as_str();
    match until_stored(state, id, owner, || {
        state.store.finish_stored(id, owner, stored)
    })
    .await
    {
        Ok(row) => row,
        Err(e) => settle_store_error(state, owner, claimed, e).await,
    }
}

/// Longest wait between two tries of a finishing write that the store refused.
const STORE_RETRY_MAX: Duration = Duration::from_secs(5);

/// Runs a finishing write until the store takes it. While the store is full or unreachable
/// the outcome (a result included) stays in memory and is written again with capped backoff,
/// the lease heart-beaten meanwhile, so that a job that ran is neither lost nor failed for
/// the store's trouble; the recorder waiting here also holds the workers back from claiming
/// more. Gives up only on shutdown (the lease then expires and the job runs again).
async fn until_stored<T, F, Fut>(
    state: &AppState,
    id: &str,
    owner: &str,
    mut write: F,
) -> Result<T, ApiError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, ApiError>>,
{
    let mut wait = Duration::from_millis(250);
    loop {
        match write().await {
            Err(e) if e.is_store_fault() && !state.shutting_down.load(Ordering::Relaxed) => {
                tracing::warn!(error = %e, retry_in_ms = wait.as_millis() as u64, "the store refused the outcome; it is kept and written again");
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(STORE_RETRY_MAX);
                let lease_ms = state.config.lease().as_millis() as i64;
                let _ = state.store.heartbeat(id, owner, lease_ms).await;
            }
            other => return other,
        }
    }
}

/// A result that could not be stored: the same result would fail the same way again (final),
/// or the store is in trouble (retried with backoff).
async fn settle_store_error(
    state: &AppState,
    owner: &str,
    claimed: &Claimed,
    e: ApiError,
) -> Option<store::JobRow> {
    let msg = format!("storing the result: {e}");
    if e.is_deterministic() {
        tracing::warn!(error = %msg, "failed");
        state
            .store
            .finish_failed(&claimed.job.id, owner, &msg)
            .await
            .unwrap_or_else(|e| store_failed(&e))
    } else {
        retry(state, owner, claimed, &msg).await
    }
}

/// The simulation's observer: publishes progress at most five times a second and stops the
/// run when the job's flag says so.
struct JobObserver {
    state: AppState,
    id: String,
    flag: Arc<StopFlag>,
    max_steps: u64,
    /// Series columns of the job, and the result limit [bytes].
    columns: u64,
    max_result_bytes: u64,
    /// No progress is published while the lease may have passed to another worker.
    lease: Arc<LeaseClock>,
    started: Instant,
    /// When progress was last published (at first: the start).
    last: Instant,
}

impl Observer for JobObserver {
    /// Between samples: the step limit and the stop flag, nothing else (cheap).
    fn on_steps(&mut self, steps: u64) -> ControlFlow<()> {
        within_budget(&self.flag, steps, self.max_steps)
    }

    fn on_progress(&mut self, p: &Progress) -> ControlFlow<()> {
        if p.steps > self.max_steps {
            self.flag.raise(Stop::StepLimit);
        }
        let size = Footprint {
            samples: p.samples,
            columns: self.columns,
            records: p.records,
        };
        if size.bytes() > self.max_result_bytes {
            self.flag.raise(Stop::ResultLimit);
        }
        if self.flag.get() != Stop::Run {
            return ControlFlow::Break(());
        }
        let now = Instant::now();
        if now - self.last >= Duration::from_millis(200) && self.lease.held() {
            self.last = now;
            let secs = (now - self.started).as_secs_f64();
            self.state.hub.publish(
                &self.id,
                JobEvent::Progress(ProgressView {
                    fraction: p.fraction,
                    simulated_time: p.t,
                    segment: p.segment,
                    tracking_error: p.tracking_error,
                    steps_per_second: if secs > 0.0 {
                        p.steps as f64 / secs
                    } else {
                        0.0
                    },
                    steps: p.steps,
                    fit: None,
                }),
            );
        }
        ControlFlow::Continue(())
    }
}

/// How a run ended, before it is written to the store.
enum Outcome {
    Succeeded(Box<capsubot_sim::SimResult>),
    /// A fit's estimates and fitted trajectory.
    Fit(Box<FitResult>),
    /// A database job's database is stored; its summary (key, rows, built).
    Database(String),
    /// Final: numerical failure, bad spec, step limit, panic.
    Failed(String),
    Cancelled,
    /// Infrastructure trouble: retry later.
    Retry(String),
    /// The lease is gone: another server owns the job now; write nothing.
    LeaseLost,
    /// Shutting down: back to the queue at once.
    Requeue,
}

/// Runs a claimed job to its outcome (not yet recorded): (the job, the outcome, run seconds).
async fn run_job(state: &AppState, owner: &str, claimed: Claimed) -> (Claimed, Outcome, f64) {
    let id = claimed.job.id.clone();
    let flag = Arc::new(StopFlag::default());
    state
        .running
        .lock()
        .expect("running lock")
        .insert(id.clone(), flag.clone());
    let event = JobEvent::Started {
        worker: owner.to_string(),
        attempt: claimed.job.attempts,
    };
    // The claiming statement may have told the replicas already.
    if claimed.told {
        state.hub.publish_local(&id, event);
    } else {
        state.hub.publish(&id, event);
    }
    tracing::debug!("started");
    let started = Instant::now();
    let lease = Arc::new(LeaseClock::new(started, state.config.lease()));

    // The lease is kept by a future polled beside the run in this task: no task spawned and
    // aborted per job.
    let outcome = tokio::select! {
        outcome = execute(state, &id, &claimed, flag.clone(), lease.clone(), started) => outcome,
        never = keep_lease(state, &id, owner, &flag, &lease) => match never {},
    };
    state.running.lock().expect("running lock").remove(&id);
    (claimed, outcome, started.elapsed().as_secs_f64())
}

/// Extends the job's lease every third of it, raises the flag when the lease is lost, and
/// picks up a cancel that reached another server's API (or arrived before the run). Never
/// ends: it is dropped with the run.
async fn keep_lease(
    state: &AppState,
    id: &str,
    owner: &str,
    flag: &StopFlag,
    clock: &LeaseClock,
) -> std::convert::Infallible {
    let lease = state.config.lease();
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + lease / 3, lease / 3);
    loop {
        tick.tick().await;
        let sent = Instant::now();
        match state
            .store
            .heartbeat(id, owner, lease.as_millis() as i64)
            .await
        {
            Ok(false) => flag.raise(Stop::LeaseLost),
            Ok(true) => clock.renewed(sent),
            Err(e) => tracing::warn!(error = %e, "heartbeat failed"),
        }
        if let Ok(true) = state.store.cancel_requested(id).await {
            flag.raise(Stop::Cancel);
        }
    }
}

async fn execute(
    state: &AppState,
    id: &str,
    claimed: &Claimed,
    flag: Arc<StopFlag>,
    lease: Arc<LeaseClock>,
    started: Instant,
) -> Outcome {
    if claimed.job.cancel_requested {
        return Outcome::Cancelled;
    }
    match claimed.job.kind {
        JobKind::Database => return build_database(state, id, claimed, flag, lease).await,
        JobKind::Fit => return run_fit(state, id, claimed, flag, lease, started).await,
        JobKind::Simulation => {}
    }
    let spec = match JobSpec::from_json(&claimed.spec_json).and_then(JobSpec::normalize) {
        Ok(s) => s,
        Err(e) => return Outcome::Failed(format!("stored spec is invalid: {e}")),
    };
    let db: Option<Database> = if spec.path.is_some() {
        let built = state
            .database_for(&DatabaseSpec::for_job(&spec), flag.clone(), None)
            .await;
        if let Some(stopped) = stopped_by_flag(&flag, 0.0, state.config.max_steps) {
            return stopped;
        }
        match built {
            Ok((body, _)) => match serde_json::from_str(&body) {
                Ok(db) => Some(db),
                Err(e) => return Outcome::Failed(format!("stored database is unreadable: {e}")),
            },
            Err(ApiError::InvalidArgument { field, reason }) => {
                return Outcome::Failed(format!("{field}: {reason}"));
            }
            Err(e) => return Outcome::Retry(format!("profile database: {e}")),
        }
    } else {
        None
    };
    let max_steps = state.config.max_steps;
    let max_result_bytes = state.config.max_result_bytes;
    let mut observer = JobObserver {
        state: state.clone(),
        id: id.to_string(),
        flag: flag.clone(),
        max_steps,
        columns: footprint::columns(&spec),
        max_result_bytes,
        lease,
        started,
        // The first progress tick after 200 ms too: a shorter job reports only its start and
        // end (on PostgreSQL every event is also a NOTIFY to the other replicas).
        last: started,
    };
    // On a blocking thread even when tiny: run inline on the worker's task, a one-cycle job
    // measured 1168-1179 jobs/s against 1432-1680 here (the runtime's threads are then free
    // to drive the other worker's store writes).
    // The stored hash is that of the stored text, which is the normalized spec's (`prepare`).
    let spec_hash = claimed.job.spec_hash.clone();
    let run = tokio::task::spawn_blocking(move || {
        simulate::simulate_hashed(&spec, spec_hash, db.as_ref(), &mut observer)
    })
    .await;
    match run {
        Ok(Ok(result)) => Outcome::Succeeded(Box::new(result)),
        Ok(Err(SimError::Cancelled { t })) => stopped_by_flag(&flag, t, max_steps)
            .unwrap_or_else(|| Outcome::Failed(format!("stopped at t = {t} s"))),
        Ok(Err(e)) => Outcome::Failed(e.to_string()),
        Err(e) if e.is_panic() => Outcome::Failed("internal error: the simulation panicked".into()),
        Err(e) => Outcome::Retry(format!("worker task: {e}")),
    }
}

/// A fit job: the fit on a blocking thread (its trial simulations in parallel on the core's
/// thread pool), progress once an iteration, stopped within one simulation's progress tick by
/// the flag, and failed once its simulations together take more than max-steps.
async fn run_fit(
    state: &AppState,
    id: &str,
    claimed: &Claimed,
    flag: Arc<StopFlag>,
    lease: Arc<LeaseClock>,
    started: Instant,
) -> Outcome {
    let spec = match FitSpec::from_json(&claimed.spec_json).and_then(FitSpec::normalize) {
        Ok(s) => s,
        Err(e) => return Outcome::Failed(format!("stored spec is invalid: {e}")),
    };
    let max_steps = state.config.max_steps;
    let mut observer = FitJobObserver {
        state: state.clone(),
        id: id.to_string(),
        flag: flag.clone(),
        max_steps,
        lease,
        started,
        steps: 0,
        running: std::sync::atomic::AtomicU64::new(0),
    };
    let run = tokio::task::spawn_blocking(move || {
        let r = fit::fit_with(&spec, &mut observer);
        let running = observer.running.load(Ordering::SeqCst);
        (r, observer.steps.max(running))
    })
    .await;
    match run {
        Ok((Ok(result), _)) => Outcome::Fit(Box::new(result)),
        Ok((Err(SimError::Cancelled { .. }), steps)) => stopped_by_flag(&flag, 0.0, max_steps)
            .map(|o| match o {
                Outcome::Failed(_) if flag.get() == Stop::StepLimit => {
                    Outcome::Failed(format!(
                        "step limit exceeded: the fit's simulations took {steps} integration steps, more than this server's max-steps {max_steps}"
                    ))
                }
                other => other,
            })
            .unwrap_or_else(|| Outcome::Failed("the fit was stopped".into())),
        Ok((Err(e), _)) => Outcome::Failed(e.to_string()),
        Err(e) if e.is_panic() => Outcome::Failed("internal error: the fit panicked".into()),
        Err(e) => Outcome::Retry(format!("worker task: {e}")),
    }
}

/// A fit's progress event: `fraction` is iterations over the most allowed (a fit usually
/// converges well before), `fit` the iteration and its cost.
fn fit_progress(fraction: f64, p: &FitProgress, started: Instant, steps: u64) -> JobEvent {
    let secs = started.elapsed().as_secs_f64();
    JobEvent::Progress(ProgressView {
        fraction,
        simulated_time: 0.0,
        segment: None,
        tracking_error: None,
        steps_per_second: if secs > 0.0 { steps as f64 / secs } else { 0.0 },
        steps,
        fit: Some(crate::hub::FitProgressView {
            iteration: p.iteration,
            max_iterations: p.max_iterations,
            cost: p.cost,
            evaluations: p.evaluations,
        }),
    })
}

struct FitJobObserver {
    state: AppState,
    id: String,
    flag: Arc<StopFlag>,
    max_steps: u64,
    /// No progress is published while the lease may have passed to another worker.
    lease: Arc<LeaseClock>,
    started: Instant,
    /// Steps of the simulations of the iterations done.
    steps: u64,
    /// Steps reported by the trial simulations as they run (all of the fit's, but each
    /// simulation's last few hundred).
    running: std::sync::atomic::AtomicU64,
}

impl FitObserver for FitJobObserver {
    fn on_steps(&self, steps: u64) -> ControlFlow<()> {
        let total = self.running.fetch_add(steps, Ordering::Relaxed) + steps;
        within_budget(&self.flag, total, self.max_steps)
    }

    fn on_iteration(&mut self, p: &FitProgress) -> ControlFlow<()> {
        self.steps = p.steps;
        if p.steps > self.max_steps {
            self.flag.raise(Stop::StepLimit);
        }
        if self.flag.get() != Stop::Run {
            return ControlFlow::Break(());
        }
        if self.lease.held() {
            let fraction = f64::from(p.iteration) / f64::from(p.max_iterations.max(1));
            self.state
                .hub
                .publish(&self.id, fit_progress(fraction, p, self.started, p.steps));
        }
        ControlFlow::Continue(())
    }

    fn stop_requested(&self) -> bool {
        !self.flag.running()
    }
}

/// A database job: build (bounded by max-steps, stopped by the flag) and store the database.
async fn build_database(
    state: &AppState,
    id: &str,
    claimed: &Claimed,
    flag: Arc<StopFlag>,
    lease: Arc<LeaseClock>,
) -> Outcome {
    let spec = match DatabaseSpec::from_json(&claimed.spec_json).and_then(DatabaseSpec::normalize) {
        Ok(s) => s,
        Err(e) => return Outcome::Failed(format!("stored spec is invalid: {e}")),
    };
    let built = state
        .database_for(&spec, flag.clone(), Some((id, lease)))
        .await;
    if let Some(stopped) = stopped_by_flag(&flag, 0.0, state.config.max_steps) {
        return stopped;
    }
    match built {
        Ok((_, built)) => Outcome::Database(
            serde_json::json!({
                "key": spec.key(),
                "rows": footprint::database_rows(&spec.utorque_grid, &spec.contrarium_grid),
                "built": built,
            })
            .to_string(),
        ),
        Err(e) if e.is_deterministic() => Outcome::Failed(e.to_string()),
        Err(e) => Outcome::Retry(format!("profile database: {e}")),
    }
}

/// The poll of a run between samples: raises the step limit past `max_steps`, and breaks
/// once the flag asks to stop for any reason.
fn within_budget(flag: &StopFlag, steps: u64, max_steps: u64) -> ControlFlow<()> {
    if steps > max_steps {
        flag.raise(Stop::StepLimit);
    }
    if !flag.running() {
        return ControlFlow::Break(());
    }
    ControlFlow::Continue(())
}

/// The outcome a stop flag asks for; None while no reason was raised.
fn stopped_by_flag(flag: &StopFlag, t: f64, max_steps: u64) -> Option<Outcome> {
    Some(match flag.get() {
        Stop::Run => return None,
        Stop::Cancel => Outcome::Cancelled,
        Stop::LeaseLost => Outcome::LeaseLost,
        Stop::Shutdown => Outcome::Requeue,
        Stop::StepLimit => Outcome::Failed(format!(
            "step limit exceeded at t = {t} s: more than this server's max-steps {max_steps}"
        )),
        Stop::ResultLimit => Outcome::Failed(format!(
            "result limit exceeded at t = {t} s: the result would be larger than this server's max-result-bytes"
        )),
    })
}

/// Records an outcome (successes usually go, encoded, through [`record_successes`]).
async fn finish(state: &AppState, owner: &str, claimed: &Claimed, outcome: Outcome, secs: f64) {
    let id = &claimed.job.id;
    let store = &state.store;
    let failed = |msg: String| async move {
        tracing::warn!(error = %msg, "failed");
        let msg = msg.as_str();
        until_stored(state, id, owner, || store.finish_failed(id, owner, msg))
            .await
            .unwrap_or_else(|e| store_failed(&e))
    };
    let finished = match outcome {
        Outcome::Succeeded(result) => match EncodedResult::encode(*result) {
            Ok(stored) => record_success(state, owner, claimed, &stored).await,
            Err(e) => failed(format!("storing the result: {e}")).await,
        },
        Outcome::Fit(result) => match EncodedResult::encode_fit(*result) {
            Ok(stored) => record_success(state, owner, claimed, &stored).await,
            Err(e) => failed(format!("storing the result: {e}")).await,
        },
        Outcome::Database(summary) => until_stored(state, id, owner, || {
            store.finish_database(id, owner, &summary)
        })
        .await
        .unwrap_or_else(|e| store_failed(&e)),
        Outcome::Failed(msg) => failed(msg).await,
        Outcome::Cancelled => until_stored(state, id, owner, || store.finish_cancelled(id, owner))
            .await
            .unwrap_or_else(|e| store_failed(&e)),
        Outcome::Retry(msg) => retry(state, owner, claimed, &msg).await,
        Outcome::Requeue => {
            if let Err(e) = store.requeue_unspent(id, owner).await {
                store_failed(&e);
            }
            tracing::info!("requeued for the next start");
            None
        }
        Outcome::LeaseLost => {
            tracing::warn!("lease lost; another server runs the job now");
            None
        }
    };
    published(state, finished, secs, &tracing::Span::current(), false);
}

/// Publishes a job's end: the row the finishing statement returned is its final view (no
/// second read). None: nothing was recorded (lease lost, requeued, store error).
/// Publishes a row written by the recorder's success path: a succeeded row's finishing
/// statement has told the replicas already when the store does that (PostgreSQL); a row it
/// fell back to (a failure to store the result) has not.
fn published_success(
    state: &AppState,
    finished: Option<store::JobRow>,
    secs: f64,
    span: &tracing::Span,
) {
    let told = state.store.notifies_replicas()
        && finished
            .as_ref()
            .is_some_and(|r| r.state == crate::job::JobState::Succeeded);
    published(state, finished, secs, span, told);
}

/// Publishes a finished row to this replica's watchers, and to the replicas unless `told`.
fn published(
    state: &AppState,
    finished: Option<store::JobRow>,
    secs: f64,
    span: &tracing::Span,
    told: bool,
) {
    let Some(row) = finished else { return };
    let _in_job = span.enter();
    let job = crate::view::JobView::from(row);
    tracing::info!(state = %job.state, seconds = secs, "finished");
    let event = JobEvent::finished_from(&job);
    if told {
        state.hub.publish_local(&job.id, event);
    } else {
        state.hub.publish(&job.id, event);
    }
    state.hub.close(&job.id);
}

/// Capped exponential backoff for infrastructure failures; after the job's max_attempts it
/// fails (and returns the failed row).
async fn retry(
    state: &AppState,
    owner: &str,
    claimed: &Claimed,
    msg: &str,
) -> Option<store::JobRow> {
    let id = &claimed.job.id;
    tracing::warn!(error = %msg, attempt = claimed.job.attempts, "infrastructure failure");
    if claimed.job.attempts >= claimed.job.max_attempts {
        let m = format!("gave up after {} attempts: {msg}", claimed.job.attempts);
        return state
            .store
            .finish_failed(id, owner, &m)
            .await
            .unwrap_or_else(|e| store_failed(&e));
    }
    let backoff_ms = (1000i64 << claimed.job.attempts.clamp(0, 6)).min(60_000);
    let not_before = store::now_ms() + backoff_ms;
    if let Err(e) = until_stored(state, id, owner, || {
        state.store.retry_later(id, owner, not_before, msg)
    })
    .await
    {
        store_failed(&e);
    }
    None
}

/// A finishing write that failed: the job keeps its (expiring) lease, so the sweeper queues it
/// again and it runs once more; nothing is lost, but say so.
fn store_failed(e: &crate::error::ApiError) -> Option<store::JobRow> {
    tracing::error!(error = %e, "could not record the job's outcome; it will run again when its lease expires");
    None
}
