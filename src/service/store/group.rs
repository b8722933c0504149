//! Group commit of submissions. Every submission must be durable before it
//! is acknowledged, and with one fsync'd transaction each, the disk's flush
//! time caps how many a server takes per second. Here the submissions that
//! arrive while a commit is in flight wait together and go into the next
//! transaction as one group, one flush for all of them; each is still
//! answered only after the COMMIT that holds it returned.
//!
//! Inside a group, each submission's rules (its idempotency key, the
//! queue's cap) are checked before anything of it is written, so one that
//! is refused leaves nothing to undo and is answered with its own error,
//! while the others go on. The queue's depth and the next submission order
//! are read once per group and carried forward, so a group costs two
//! statements per submission (experiment and runs) plus one flush. A
//! storage fault fails the whole group and nothing in it is acknowledged
//! (its clients retry, with their idempotency keys). A lone submission
//! waits for nobody: the group is whatever is queued when the writer is
//! free, never a timer.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use sqlx::AnyConnection;
use tokio::sync::{mpsc, oneshot};

use super::submission::{check_admission, earlier_submission, insert_experiment_at, next_seq, queued_runs};
use super::{Admission, Idempotency, Store};
use crate::engine::spec::Experiment;
use crate::service::error::{Result, ServiceError};

/// The most submissions one transaction holds (each is a few rows).
const MAX_GROUP: usize = 64;

/// Submissions waiting for the committer beyond which new ones wait to be
/// queued (back-pressure, so the queue is bounded).
const QUEUE: usize = 1024;

/// One experiment submission, as the store receives it.
pub(super) struct Submission {
    pub experiment: Experiment,
    pub channel: Option<String>,
    pub priority: i64,
    /// (key, sha256 of the request)
    pub idempotency: Option<(String, String)>,
    pub admission: Admission,
}

/// A submission waiting for its group, and where its answer goes:
/// (experiment id, newly created), sent after the COMMIT.
struct Pending {
    submission: Submission,
    reply: oneshot::Sender<Result<(String, bool)>>,
}

/// The handle submissions are queued through; the committer task ends once
/// every handle (every clone of the store that owns one) is gone.
pub(super) struct Submitter {
    queue: mpsc::Sender<Pending>,
}

/// Submissions grouped so far and the groups they made, for the metrics.
#[derive(Debug, Default)]
pub struct GroupStats {
    pub groups: std::sync::atomic::AtomicU64,
    pub submissions: std::sync::atomic::AtomicU64,
}

impl Submitter {
    /// Starts the committer for `store` (a copy without a submitter of its
    /// own, so the task does not keep its own queue open).
    pub(super) fn start(store: Store) -> Submitter {
        let (queue, rx) = mpsc::channel(QUEUE);
        tokio::spawn(commit_groups(store, rx));
        Submitter { queue }
    }
}

async fn commit_groups(store: Store, mut rx: mpsc::Receiver<Pending>) {
    while let Some(first) = rx.recv().await {
        let mut group = vec![first];
        while group.len() < MAX_GROUP {
            match rx.try_recv() {
                Ok(p) => group.push(p),
                Err(_) => break,
            }
        }
        store.commit_group(group).await;
    }
}

impl Store {
    /// Queues `submission` for the next group and answers once the COMMIT
    /// that holds it returned.
    pub(super) async fn submit_in_group(&self, submission: Submission) -> Result<(String, bool)> {
        // The wait in the queue counts against the write timeout too: when
        // commits stall, a submission behind many groups must not wait for
        // each of their timeouts in turn.
        let timeout = self.options.write_timeout;
        match tokio::time::timeout(timeout, self.queue_and_wait(submission)).await {
            Ok(answer) => answer,
            Err(_) => Err(self.not_committed_in_time("create experiment", timeout)),
        }
    }

    async fn queue_and_wait(&self, submission: Submission) -> Result<(String, bool)> {
        let (reply, answer) = oneshot::channel();
        let pending = Pending { submission, reply };
        match &self.submitter {
            Some(submitter) => {
                if submitter.queue.send(pending).await.is_err() {
                    return Err(ServiceError::Unavailable);
                }
            }
            // The committer's own copy of the store: a group of one.
            None => self.commit_group(vec![pending]).await,
        }
        // A dropped reply means the committer stopped (the runtime is
        // shutting down) before answering: not acknowledged.
        answer.await.unwrap_or(Err(ServiceError::Unavailable))
    }

    async fn commit_group(&self, mut group: Vec<Pending>) {
        // A submitter that gave up (its wait timed out, its client left) was
        // answered 503: storing it now would only make a duplicate of its
        // retry without a key.
        group.retain(|p| !p.reply.is_closed());
        if group.is_empty() {
            return;
        }
        let outcome = self
            .write("create experiments", async |c| {
                let mut answers = Vec::with_capacity(group.len());
                let mut seq = next_seq(c).await?;
                let mut queued = None;
                for p in &group {
                    match one_submission(c, &p.submission, seq, &mut queued).await {
                        Ok(done) => {
                            seq += i64::from(done.1);
                            answers.push(Ok(done));
                        }
                        Err(e @ (ServiceError::StorageUnavailable(_) | ServiceError::Internal(_))) => return Err(e),
                        Err(refused) => answers.push(Err(refused)),
                    }
                }
                Ok(answers)
            })
            .await;
        self.group_stats.groups.fetch_add(1, Ordering::Relaxed);
        self.group_stats.submissions.fetch_add(group.len() as u64, Ordering::Relaxed);
        match outcome {
            Ok(answers) => {
                for (p, answer) in group.into_iter().zip(answers) {
                    let _ = p.reply.send(answer);
                }
            }
            Err(e) => {
                for p in group {
                    let _ = p.reply.send(Err(each(&e)));
                }
            }
        }
    }

    /// Submissions grouped into transactions so far.
    pub fn group_stats(&self) -> Arc<GroupStats> {
        self.group_stats.clone()
    }
}

/// The group's error, once for each of its submissions.
fn each(e: &ServiceError) -> ServiceError {
    match e {
        ServiceError::StorageUnavailable(cause) => ServiceError::StorageUnavailable(anyhow::anyhow!("{cause:#}")),
        other => ServiceError::Internal(anyhow::anyhow!("{other}")),
    }
}

/// One submission of a group, as submission order `seq`; `queued` is the
/// queue's depth as this transaction sees it, read on first need.
async fn one_submission(
    c: &mut AnyConnection,
    p: &Submission,
    seq: i64,
    queued: &mut Option<i64>,
) -> Result<(String, bool)> {
    let idempotency = p.idempotency.as_ref().map(|(key, sha)| Idempotency { key, request_sha256: sha });
    if let Some(key) = idempotency
        && let Some(id) = earlier_submission(c, "experiments", key).await?
    {
        return Ok((id, false));
    }
    let runs = p.experiment.runs as i64;
    if p.admission.max_queued_runs != i64::MAX {
        let depth = match *queued {
            Some(depth) => depth,
            None => queued_runs(c).await?,
        };
        check_admission(depth, runs, p.admission)?;
        *queued = Some(depth);
    }
    let id = insert_experiment_at(c, seq, &p.experiment, p.channel.as_deref(), p.priority, None, idempotency).await?;
    *queued = queued.map(|depth| depth + runs);
    Ok((id, true))
}
