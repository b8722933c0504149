//! The worker pool: claims runs, trains them on blocking threads (never on
//! the async runtime), streams curve points and checkpoints into the store
//! under the run's lease, and publishes the policy when an experiment ends.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, watch};
use tracing::{Instrument, info, info_span, warn};

use super::app::App;
use super::error::ServiceError;
use super::store::Claim;
use crate::engine::experiment::{RunOutcome, finish_run};
use crate::engine::train::{CurvePoint, Trainer};

/// What a training thread reports to its run's async side.
enum Report {
    Point(CurvePoint),
    Checkpoint(u64, Vec<u8>),
    /// Stopped before the end (shutdown, cancel, lost lease): state to keep.
    Stopped(u64, Vec<u8>),
    /// The outcome, the final state, and the exact optima (single, two).
    Finished(Box<RunOutcome>, Vec<u8>, crate::engine::experiment::Optima),
    Failed(String),
}

/// Flush curve points to the store at least this often.
const FLUSH_EVERY: Duration = Duration::from_millis(500);
/// Longest wait between attempts to save while the database refuses writes.
const MAX_BACKOFF: Duration = Duration::from_secs(5);

pub async fn worker_loop(app: Arc<App>, worker: String, mut shutdown: watch::Receiver<bool>) {
    loop {
        if *shutdown.borrow() || app.shutting_down.load(Ordering::Relaxed) {
            break;
        }
        // No claims while the database cannot be written: a claim would fail,
        // and a run claimed now could not save its progress.
        if !app.store.writable() && !app.store.probe_writable().await {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                _ = shutdown.changed() => {}
            }
            continue;
        }
        match app.store.claim(&worker, app.settings.lease, app.settings.max_attempts).await {
            Ok(Some(claim)) => {
                let span =
                    info_span!("run", experiment = %claim.experiment_id, run = claim.run_index, worker = %worker);
                run_claim(&app, claim).instrument(span).await;
            }
            Ok(None) => {
                tokio::select! {
                    _ = app.work_available.notified() => {}
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = shutdown.changed() => {}
                }
            }
            Err(e) => {
                warn!(error = format!("{:#}", anyhow::Error::from(e)), "claim failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

/// Lowers the calling thread's CPU priority: SCHED_IDLE when `idle`, else
/// nice value `nice` (Linux: both are per thread). Best effort: a sandbox
/// that forbids it leaves training at normal priority.
fn lower_priority(nice: i32, idle: bool) {
    if idle {
        use thread_priority::{NormalThreadSchedulePolicy, ThreadPriority, ThreadSchedulePolicy};
        let policy = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Idle);
        // SCHED_IDLE takes static priority 0, which `Min` is for it.
        match thread_priority::set_thread_priority_and_policy(
            thread_priority::thread_native_id(),
            ThreadPriority::Min,
            policy,
        ) {
            Ok(()) => return,
            Err(e) => warn!(error = ?e, "cannot put the training thread under SCHED_IDLE; using its nice value"),
        }
    }
    if nice == 0 {
        return;
    }
    if let Err(e) = rustix::process::setpriority_process(Some(rustix::thread::gettid()), nice) {
        warn!(error = %e, nice, "cannot lower the training thread's priority");
    }
}

fn train_blocking(
    claim: Claim,
    checkpoint: Option<Vec<u8>>,
    stop: Arc<AtomicBool>,
    every: u64,
    tx: mpsc::Sender<Report>,
) {
    let exp = &claim.experiment;
    let problem = exp.problem();
    let training = exp.training_set();
    let trainer = match checkpoint {
        Some(bytes) => match Trainer::from_bytes(&problem, exp.optimizer, &bytes) {
            Ok(t) => t.with_training(&training),
            Err(e) => {
                let _ = tx.blocking_send(Report::Failed(format!("cannot resume run {}: {e}", claim.run_index)));
                return;
            }
        },
        None => Trainer::new(&problem, exp.optimizer, exp.run_seed(claim.run_index)).with_training(&training),
    };
    let mut trainer = trainer.with_stop(&stop);
    loop {
        if stop.load(Ordering::Relaxed) {
            let state = trainer.state();
            let _ = tx.blocking_send(Report::Stopped(state.updates, state.to_bytes()));
            return;
        }
        let Some(point) = trainer.update() else { break };
        if tx.blocking_send(Report::Point(point)).is_err() {
            return;
        }
        if point.update % every == 0 {
            let _ = tx.blocking_send(Report::Checkpoint(point.update, trainer.state().to_bytes()));
        }
    }
    let updates = trainer.state().updates;
    let final_state = trainer.state().to_bytes();
    // An update abandoned on the flag breaks the loop too: finish_run then
    // sees the flag at once.
    let Ok(outcome) = finish_run(&problem, exp, claim.run_index, trainer, Vec::new(), Some(&*stop)) else {
        let _ = tx.blocking_send(Report::Stopped(updates, final_state));
        return;
    };
    // Computed here, on the blocking thread: the two-agent solver can take a while.
    let optima = crate::engine::experiment::optima(exp);
    let _ = tx.blocking_send(Report::Finished(Box::new(outcome), final_state, optima));
}

/// Hands the training thread the map's optima when the database has them
/// (another run, here or on another node, solved them): the two-agent
/// solver then does not run again. Whether the database has them.
async fn share_optima(app: &App, experiment: &crate::engine::spec::Experiment) -> bool {
    let key = crate::engine::experiment::optima_key(experiment);
    match app.store.map_optima(&key).await {
        Ok(Some(optima)) => {
            crate::engine::experiment::remember_optima(experiment, optima);
            true
        }
        Ok(None) => false,
        Err(e) => {
            warn!(error = %e, "cannot read the map optima cache; solving instead");
            false
        }
    }
}

/// Why the async side asked a run to stop (the stop flag says only that).
#[derive(Clone, Copy, PartialEq, Eq)]
enum StopCause {
    /// Cancelled, or the lease was taken over: nothing more to write.
    LeaseLost,
    /// Past its wall-time budget: the run fails with that reason.
    OverBudget,
}

async fn run_claim(app: &Arc<App>, claim: Claim) {
    let settings = app.settings.clone();
    let checkpoint = match app.store.latest_checkpoint(&claim.experiment_id, claim.run_index).await {
        Ok(c) => c,
        Err(e) => {
            warn!(error = format!("{:#}", anyhow::Error::from(e)), "reading checkpoint failed; releasing the run");
            let _ = app.store.release(&claim).await;
            tokio::time::sleep(Duration::from_secs(1)).await;
            return;
        }
    };
    match &checkpoint {
        Some((updates, _)) => info!(updates, attempt = claim.attempts, "resuming from checkpoint"),
        None => info!(attempt = claim.attempts, "starting"),
    }
    // Steps already counted before this resume, so the metric counts each step once.
    let resumed_steps = checkpoint
        .as_ref()
        .and_then(|(_, b)| crate::engine::train::TrainingState::from_bytes(b).ok())
        .map_or(0, |s| s.steps_during_learning);
    let budget = match claim.experiment.max_wall_seconds {
        Some(s) => settings.run_wall_budget.min(Duration::from_secs_f64(s)),
        None => settings.run_wall_budget,
    };
    let started = Instant::now();
    let train_ms = |started: Instant| claim.train_ms.saturating_add(started.elapsed().as_millis() as i64);
    let stop = Arc::new(AtomicBool::new(false));
    if let Ok(mut running) = app.running.lock() {
        running.entry(claim.experiment_id.clone()).or_default().push(stop.clone());
    }
    let optima_stored = share_optima(app, &claim.experiment).await;
    let (tx, mut rx) = mpsc::channel(1024);
    let thread = {
        let (run_claim, stop) = (claim.clone(), stop.clone());
        let (nice, idle, every) = (settings.training_nice, settings.training_idle, settings.checkpoint_every);
        let checkpoint = checkpoint.map(|(_, b)| b);
        let (done, finished) = tokio::sync::oneshot::channel::<()>();
        // Its own thread, not the blocking pool: its lowered priority must
        // not outlive the run and slow later blocking work (Act's tables).
        let spawned = std::thread::Builder::new().name("sweep-train".into()).spawn(move || {
            lower_priority(nice, idle);
            train_blocking(run_claim, checkpoint, stop, every, tx);
            let _ = done.send(());
        });
        if let Err(e) = spawned {
            warn!(error = %e, "cannot start a training thread; releasing the run");
            let _ = app.store.release(&claim).await;
            tokio::time::sleep(Duration::from_secs(1)).await;
            return;
        }
        finished
    };
    let agents = claim.experiment.agents as u64;
    let mut saver = Saver::new(&claim);
    let mut last_steps = resumed_steps;
    let mut cause = None;
    let mut heartbeat = tokio::time::interval(settings.lease / 3);
    loop {
        let report = tokio::select! {
            r = rx.recv() => r,
            _ = heartbeat.tick() => {
                if app.shutting_down.load(Ordering::Relaxed) {
                    stop.store(true, Ordering::Relaxed);
                }
                if cause.is_none() && claim.train_ms as u128 + started.elapsed().as_millis() > budget.as_millis() {
                    warn!(budget_seconds = budget.as_secs_f64(), "run past its wall-time budget; stopping");
                    cause = Some(StopCause::OverBudget);
                    stop.store(true, Ordering::Relaxed);
                }
                if saver.due() && saver.save(app, train_ms(started), None).await == Saved::LeaseLost {
                    cause.get_or_insert(StopCause::LeaseLost);
                    stop.store(true, Ordering::Relaxed);
                }
                continue;
            }
        };
        let Some(report) = report else { break };
        match report {
            Report::Point(p) => {
                app.metrics.policy_updates.fetch_add(1, Ordering::Relaxed);
                app.metrics
                    .training_agent_steps
                    .fetch_add(agents * p.steps_during_learning.saturating_sub(last_steps), Ordering::Relaxed);
                last_steps = p.steps_during_learning;
                saver.push(p);
                if saver.due() {
                    if saver.save(app, train_ms(started), None).await == Saved::LeaseLost {
                        cause.get_or_insert(StopCause::LeaseLost);
                        stop.store(true, Ordering::Relaxed);
                    }
                    app.notify(&claim.experiment_id, Some(claim.run_index), Some(p));
                }
            }
            Report::Checkpoint(updates, state) => {
                saver.updates = saver.updates.max(updates);
                if saver.save(app, train_ms(started), Some(&state)).await == Saved::LeaseLost {
                    cause.get_or_insert(StopCause::LeaseLost);
                    stop.store(true, Ordering::Relaxed);
                }
                // A save postpones the next flush: watchers hear of it here,
                // or frequent checkpoints would keep them waiting for the poll.
                app.notify(&claim.experiment_id, Some(claim.run_index), None);
            }
            Report::Stopped(updates, state) => {
                saver.updates = saver.updates.max(updates);
                match cause {
                    Some(StopCause::OverBudget) => {
                        let why = format!(
                            "run {} exceeded its wall-time budget of {} s (spec max_wall_seconds, server --run-wall-seconds) after {updates} updates; retry to continue from its checkpoint",
                            claim.run_index,
                            budget.as_secs()
                        );
                        let _ = saver.save(app, train_ms(started), Some(&state)).await;
                        let _ = app.store.fail_run(&claim.experiment_id, claim.run_index, &claim.owner, &why).await;
                        app.notify(&claim.experiment_id, Some(claim.run_index), None);
                    }
                    Some(StopCause::LeaseLost) => {}
                    None if app.shutting_down.load(Ordering::Relaxed)
                        && saver.save(app, train_ms(started), Some(&state)).await == Saved::Yes =>
                    {
                        info!(updates, "checkpointed for shutdown");
                        let _ = app.store.release(&claim).await;
                    }
                    None => {}
                }
                break;
            }
            Report::Finished(outcome, state, optima) => {
                // Kept before the run's result, so that whoever sees the
                // experiment finished finds its map's optima cached too.
                if !optima_stored {
                    let key = crate::engine::experiment::optima_key(&claim.experiment);
                    if let Err(e) = app.store.save_map_optima(&key, &optima).await {
                        warn!(error = %e, "cannot keep the map's optima for later runs");
                    }
                }
                store_finished(app, &claim, &outcome, &state, &mut saver, train_ms(started), optima).await;
                break;
            }
            Report::Failed(why) => {
                warn!(%why, "run failed");
                let _ = app.store.fail_run(&claim.experiment_id, claim.run_index, &claim.owner, &why).await;
                app.notify(&claim.experiment_id, Some(claim.run_index), None);
                break;
            }
        }
    }
    if thread.await.is_err() {
        warn!("training thread panicked");
        let _ = app
            .store
            .fail_run(&claim.experiment_id, claim.run_index, &claim.owner, "training stopped unexpectedly")
            .await;
        app.notify(&claim.experiment_id, Some(claim.run_index), None);
    }
    if let Ok(mut running) = app.running.lock()
        && let Some(flags) = running.get_mut(&claim.experiment_id)
    {
        flags.retain(|f| !Arc::ptr_eq(f, &stop));
        if flags.is_empty() {
            running.remove(&claim.experiment_id);
        }
    }
    app.work_available.notify_waiters();
}

/// Commits a finished run, retrying with backoff while the database refuses
/// writes: the result exists only in memory until then, and nothing is
/// reported before it is committed. Gives up on shutdown (the lease then
/// expires and the run resumes from its last checkpoint).
async fn store_finished(
    app: &App,
    claim: &Claim,
    outcome: &RunOutcome,
    state: &[u8],
    saver: &mut Saver<'_>,
    train_ms: i64,
    optima: crate::engine::experiment::Optima,
) {
    let keep = app.settings.checkpoints_kept;
    let mut backoff = FLUSH_EVERY;
    loop {
        match app.store.finish_run(claim, outcome, state, &saver.pending, keep, train_ms, optima).await {
            Ok(published) => {
                app.metrics.checkpoint_writes.fetch_add(1, Ordering::Relaxed);
                match published {
                    Some(p) => {
                        info!(channel = %p.channel, version = p.version, promoted = p.promoted, "experiment succeeded; policy published");
                        app.on_published(p.channel, p.version);
                    }
                    None => info!(mean_steps = outcome.mean_steps, "run finished"),
                }
                app.notify(&claim.experiment_id, Some(claim.run_index), None);
                return;
            }
            Err(e @ ServiceError::StorageUnavailable(_)) if !app.shutting_down.load(Ordering::Relaxed) => {
                warn!(error = %e, retry_in = ?backoff, "storing the finished run failed; retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(MAX_BACKOFF);
            }
            Err(e) => {
                warn!(error = format!("{:#}", anyhow::Error::from(e)), "storing the finished run failed");
                return;
            }
        }
    }
}

/// Curve points and checkpoints on their way to the store, with backoff
/// while the database refuses writes (points stay in memory meanwhile).
struct Saver<'c> {
    claim: &'c Claim,
    pending: Vec<CurvePoint>,
    /// Newest update reported (the lease's progress mark).
    updates: u64,
    next_at: Instant,
    backoff: Duration,
}

impl<'c> Saver<'c> {
    fn new(claim: &'c Claim) -> Saver<'c> {
        Saver { claim, pending: Vec::new(), updates: 0, next_at: Instant::now() + FLUSH_EVERY, backoff: FLUSH_EVERY }
    }

    fn push(&mut self, p: CurvePoint) {
        self.updates = self.updates.max(p.update);
        self.pending.push(p);
    }

    fn due(&self) -> bool {
        Instant::now() >= self.next_at
    }

    /// Writes pending points (and a checkpoint) under the lease and extends
    /// it. A storage fault keeps everything pending and backs off.
    async fn save(&mut self, app: &App, train_ms: i64, checkpoint: Option<&[u8]>) -> Saved {
        let s = &app.settings;
        let result = app
            .store
            .save_progress(self.claim, s.lease, self.updates, train_ms, &self.pending, checkpoint, s.checkpoints_kept)
            .await;
        match result {
            Ok(true) => {
                self.pending.clear();
                if checkpoint.is_some() {
                    app.metrics.checkpoint_writes.fetch_add(1, Ordering::Relaxed);
                }
                self.backoff = FLUSH_EVERY;
                self.next_at = Instant::now() + FLUSH_EVERY;
                Saved::Yes
            }
            Ok(false) => {
                info!("lease lost (cancelled or taken over); stopping");
                Saved::LeaseLost
            }
            Err(e) => {
                warn!(error = %e, retry_in = ?self.backoff, pending = self.pending.len(), "saving progress failed");
                self.next_at = Instant::now() + self.backoff;
                self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
                Saved::Deferred
            }
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Saved {
    Yes,
    /// Cancelled or taken over: the run must stop.
    LeaseLost,
    /// The database refused the write; kept for the next attempt.
    Deferred,
}
