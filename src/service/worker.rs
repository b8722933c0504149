//! The worker pool: claims runs, trains them on blocking threads (never on
//! the async runtime), streams curve points and checkpoints into the store
//! under the run's lease, and publishes the policy when an experiment ends.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, watch};
use tracing::{Instrument, info, info_span, warn};

use super::app::App;
use super::store::Claim;
use crate::engine::conj::{CurvePoint, Trainer};
use crate::engine::experiment::{RunOutcome, finish_run};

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

pub async fn worker_loop(app: Arc<App>, worker: String, mut shutdown: watch::Receiver<bool>) {
    loop {
        if *shutdown.borrow() || app.shutting_down.load(Ordering::Relaxed) {
            break;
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
                warn!(error = %e, "claim failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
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
    let teams = exp.team_problems();
    let trainer = match checkpoint {
        Some(bytes) => match Trainer::from_bytes(&problem, exp.optimizer, &bytes) {
            Ok(t) => t.with_teams(&teams),
            Err(e) => {
                let _ = tx.blocking_send(Report::Failed(format!("cannot resume run {}: {e}", claim.run_index)));
                return;
            }
        },
        None => Trainer::new(&problem, exp.optimizer, exp.run_seed(claim.run_index)).with_teams(&teams),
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

async fn run_claim(app: &Arc<App>, claim: Claim) {
    let settings = app.settings.clone();
    let checkpoint = match app.store.latest_checkpoint(&claim.experiment_id, claim.run_index).await {
        Ok(c) => c,
        Err(e) => {
            warn!(error = %e, "reading checkpoint failed; releasing the run");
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
        .and_then(|(_, b)| crate::engine::conj::TrainingState::from_bytes(b).ok())
        .map_or(0, |s| s.steps_during_learning);
    let stop = Arc::new(AtomicBool::new(false));
    if let Ok(mut running) = app.running.lock() {
        running.entry(claim.experiment_id.clone()).or_default().push(stop.clone());
    }
    let (tx, mut rx) = mpsc::channel(1024);
    let thread = {
        let (claim, stop) = (claim.clone(), stop.clone());
        let checkpoint = checkpoint.map(|(_, b)| b);
        tokio::task::spawn_blocking(move || train_blocking(claim, checkpoint, stop, settings.checkpoint_every, tx))
    };
    let agents = claim.experiment.agents as u64;
    let mut pending: Vec<CurvePoint> = Vec::new();
    let mut last_flush = Instant::now();
    let mut last_steps = resumed_steps;
    let mut heartbeat = tokio::time::interval(settings.lease / 3);
    loop {
        let report = tokio::select! {
            r = rx.recv() => r,
            _ = heartbeat.tick() => {
                if app.shutting_down.load(Ordering::Relaxed) {
                    stop.store(true, Ordering::Relaxed);
                }
                let updates = pending.last().map_or(0, |p| p.update);
                if !flush(app, &claim, updates, &mut pending, None).await {
                    stop.store(true, Ordering::Relaxed);
                }
                last_flush = Instant::now();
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
                pending.push(p);
                if last_flush.elapsed() >= FLUSH_EVERY {
                    let run = claim.run_index;
                    if !flush(app, &claim, p.update, &mut pending, None).await {
                        stop.store(true, Ordering::Relaxed);
                    }
                    app.notify(&claim.experiment_id, Some(run), Some(p));
                    last_flush = Instant::now();
                }
            }
            Report::Checkpoint(updates, state) => {
                if !flush(app, &claim, updates, &mut pending, Some(&state)).await {
                    stop.store(true, Ordering::Relaxed);
                }
                last_flush = Instant::now();
            }
            Report::Stopped(updates, state) => {
                if app.shutting_down.load(Ordering::Relaxed)
                    && flush(app, &claim, updates, &mut pending, Some(&state)).await
                {
                    info!(updates, "checkpointed for shutdown");
                    let _ = app.store.release(&claim).await;
                }
                break;
            }
            Report::Finished(outcome, state, optima) => {
                match app.store.finish_run(&claim, &outcome, &state, &pending, settings.checkpoints_kept, optima).await
                {
                    Ok(Some((channel, version))) => {
                        info!(%channel, version, "experiment succeeded; policy published");
                        app.on_published(channel, version);
                    }
                    Ok(None) => info!(mean_steps = outcome.mean_steps, "run finished"),
                    Err(e) => warn!(error = %e, "storing the finished run failed"),
                }
                app.metrics.checkpoint_writes.fetch_add(1, Ordering::Relaxed);
                app.notify(&claim.experiment_id, Some(claim.run_index), None);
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

/// Writes pending points (and a checkpoint) under the lease; false when the
/// lease is gone and the run must stop.
async fn flush(
    app: &App,
    claim: &Claim,
    updates: u64,
    pending: &mut Vec<CurvePoint>,
    checkpoint: Option<&[u8]>,
) -> bool {
    let s = &app.settings;
    match app.store.save_progress(claim, s.lease, updates, pending, checkpoint, s.checkpoints_kept).await {
        Ok(true) => {
            pending.clear();
            if checkpoint.is_some() {
                app.metrics.checkpoint_writes.fetch_add(1, Ordering::Relaxed);
            }
            true
        }
        Ok(false) => {
            info!("lease lost (cancelled or taken over); stopping");
            false
        }
        Err(e) => {
            warn!(error = %e, "saving progress failed");
            true
        }
    }
}
