//! Submissions, claims, leases, cancellation and retries: the queue half of
//! the store. Runs are the unit of work; an experiment's state follows them.

use std::time::Duration;

use sqlx::AnyConnection;
use sqlx::Row;

use super::group::Submission;
use super::submission::{admit, earlier_submission, insert_experiment};
use super::{
    Admission, Claim, Db, ExperimentRow, Idempotency, Isolation, Store, SweepRow, new_id_bits, parse_experiment,
    sha256_hex,
};
use crate::engine::spec::Experiment;
use crate::engine::train::CurvePoint;
use crate::service::clock::{now_ms, now_rfc3339};
use crate::service::error::{Result, ServiceError};

impl Store {
    /// Commits one experiment and its queued runs before answering, in a
    /// group with the submissions that arrive meanwhile (`group`). With an
    /// idempotency key already used for the same request, returns that
    /// experiment instead (`false`: nothing new was created).
    pub async fn create_experiment(
        &self,
        exp: &Experiment,
        channel: Option<&str>,
        priority: i64,
        idempotency: Option<Idempotency<'_>>,
        admission: Admission,
    ) -> Result<(ExperimentRow, bool)> {
        let submission = Submission {
            experiment: exp.clone(),
            channel: channel.map(str::to_string),
            priority,
            idempotency: idempotency.map(|k| (k.key.to_string(), k.request_sha256.to_string())),
            admission,
        };
        let (id, created) = self.submit_in_group(submission).await?;
        Ok((self.get_experiment(&id).await?, created))
    }

    /// A sweep and all its children in one transaction: either every child
    /// is accepted or none is.
    pub async fn create_sweep(
        &self,
        name: Option<&str>,
        doc: &str,
        children: &[Experiment],
        idempotency: Option<Idempotency<'_>>,
        admission: Admission,
    ) -> Result<(SweepRow, bool)> {
        let (id, created) = self
            .write("create sweep", async |c| {
                if let Some(key) = idempotency
                    && let Some(id) = earlier_submission(c, "sweeps", key).await?
                {
                    return Ok((id, false));
                }
                admit(c, children.iter().map(|e| e.runs as i64).sum(), admission).await?;
                let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM sweeps").fetch_one(&mut *c).await?;
                let id = format!("swp_{:016x}", new_id_bits(n + 1));
                sqlx::query(
                    "INSERT INTO sweeps (id, name, spec_json, created_at, idempotency_key, request_sha256) VALUES ($1, $2, $3, $4, $5, $6)",
                )
                .bind(&id)
                .bind(name)
                .bind(doc)
                .bind(now_rfc3339())
                .bind(idempotency.map(|k| k.key))
                .bind(idempotency.map(|k| k.request_sha256))
                .execute(&mut *c)
                .await
                .db("INSERT INTO sweeps")?;
                for child in children {
                    insert_experiment(c, child, None, 0, Some(&id), None).await?;
                }
                Ok((id, true))
            })
            .await?;
        Ok((self.get_sweep(&id).await?, created))
    }

    pub async fn cancel(&self, id: &str) -> Result<ExperimentRow> {
        self.write("cancel", async |c| {
            let state = experiment_state(c, id).await?;
            if !matches!(state.as_str(), "queued" | "running") {
                return Err(ServiceError::FailedPrecondition(format!(
                    "experiment {id} has already {state}; only queued or running experiments can be cancelled"
                )));
            }
            sqlx::query("UPDATE experiments SET state = 'cancelled', updated_at = $1 WHERE id = $2")
                .bind(now_rfc3339())
                .bind(id)
                .execute(&mut *c)
                .await?;
            sqlx::query("UPDATE runs SET state = 'cancelled', lock_by = NULL WHERE experiment_id = $1 AND state IN ('queued', 'running')")
                .bind(id)
                .execute(&mut *c)
                .await?;
            Ok(())
        })
        .await?;
        self.get_experiment(id).await
    }

    /// Queues a failed or cancelled experiment again: its unfinished runs
    /// resume from their newest checkpoints, with fresh attempt counts and
    /// wall-time budgets; finished runs are kept.
    /// The runs queued again count against `--max-queued-runs` as a new
    /// submission's do, so cancelling and retrying cannot grow the queue
    /// past its cap.
    pub async fn retry(&self, id: &str, admission: Admission) -> Result<ExperimentRow> {
        self.write("retry", async |c| {
            let state = experiment_state(c, id).await?;
            if !matches!(state.as_str(), "failed" | "cancelled") {
                return Err(ServiceError::FailedPrecondition(format!(
                    "experiment {id} is {state}; only failed or cancelled experiments can be retried"
                )));
            }
            let requeued: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM runs WHERE experiment_id = $1 AND state IN ('failed', 'cancelled', 'running')",
            )
            .bind(id)
            .fetch_one(&mut *c)
            .await
            .db("SELECT runs to retry")?;
            admit(c, requeued, admission).await?;
            sqlx::query(
                "UPDATE runs SET state = 'queued', lock_by = NULL, lock_until = NULL, failures = 0, train_ms = 0, error = NULL \
                 WHERE experiment_id = $1 AND state IN ('failed', 'cancelled', 'running')",
            )
            .bind(id)
            .execute(&mut *c)
            .await?;
            sqlx::query("UPDATE experiments SET state = 'queued', error = NULL, updated_at = $1 WHERE id = $2")
                .bind(now_rfc3339())
                .bind(id)
                .execute(&mut *c)
                .await?;
            Ok(())
        })
        .await?;
        self.get_experiment(id).await
    }

    /// Claims the next run (highest priority, then submission order), taking
    /// over runs whose lease expired. A takeover counts as a failure only
    /// when the lost attempt made no progress; runs with `max_attempts`
    /// failures fail.
    pub async fn claim(&self, owner: &str, lease: Duration, max_attempts: i64) -> Result<Option<Claim>> {
        loop {
            let now = now_ms();
            let claimed = self
                .write_isolated("claim", Isolation::Rows, async |c| {
                    let row = sqlx::query(&format!(
                        "UPDATE runs SET state = 'running', lock_by = $1, lock_until = $2, attempts = attempts + 1, \
                         failures = failures + CASE WHEN state = 'running' AND updates_done <= claimed_updates THEN 1 ELSE 0 END, \
                         claimed_updates = updates_done \
                         WHERE (experiment_id, run_index) = (SELECT experiment_id, run_index FROM runs \
                                        WHERE state = 'queued' OR (state = 'running' AND lock_until < $3) \
                                        ORDER BY priority DESC, seq, run_index LIMIT 1 {SKIP_LOCKED}) \
                         RETURNING experiment_id, run_index, attempts, failures, train_ms",
                        SKIP_LOCKED = self.skip_locked()
                    ))
                    .bind(owner)
                    .bind(now + lease.as_millis() as i64)
                    .bind(now)
                    .fetch_optional(&mut *c)
                    .await
                    .db("UPDATE runs (claim)")?;
                    let Some(row) = row else { return Ok(None) };
                    let (experiment_id, run_index, attempts, failures, train_ms): (String, i64, i64, i64, i64) =
                        (row.try_get(0)?, row.try_get(1)?, row.try_get(2)?, row.try_get(3)?, row.try_get(4)?);
                    let spec_json: String = sqlx::query_scalar("SELECT spec_json FROM experiments WHERE id = $1")
                        .bind(&experiment_id)
                        .fetch_one(&mut *c)
                        .await?;
                    sqlx::query(
                        "UPDATE experiments SET state = 'running', updated_at = $1 WHERE id = $2 AND state = 'queued'",
                    )
                    .bind(now_rfc3339())
                    .bind(&experiment_id)
                    .execute(&mut *c)
                    .await?;
                    Ok(Some((experiment_id, run_index, attempts, failures, train_ms, spec_json)))
                })
                .await?;
            let Some((experiment_id, run_index, attempts, failures, train_ms, spec_json)) = claimed else {
                return Ok(None);
            };
            let run_index = run_index as usize;
            let experiment = match parse_experiment(&spec_json) {
                Ok(e) => e,
                Err(e) => {
                    // Never leave it claimed and unreadable: it would come back forever.
                    let why = format!("run {run_index}: the stored spec cannot be read by this version ({e})");
                    self.fail_run(&experiment_id, run_index, owner, &why).await?;
                    continue;
                }
            };
            if failures >= max_attempts {
                let why = format!(
                    "run {run_index} stopped without progress {failures} times (--max-attempts {max_attempts}); retry it once the cause is fixed"
                );
                self.fail_run(&experiment_id, run_index, owner, &why).await?;
                continue;
            }
            return Ok(Some(Claim { experiment, experiment_id, run_index, owner: owner.into(), attempts, train_ms }));
        }
    }

    /// Records progress (and optionally a checkpoint) and extends the lease.
    /// `Ok(false)`: the lease is lost (cancelled, or taken over): stop.
    #[allow(clippy::too_many_arguments)]
    pub async fn save_progress(
        &self,
        claim: &Claim,
        lease: Duration,
        updates: u64,
        train_ms: i64,
        points: &[CurvePoint],
        checkpoint: Option<&[u8]>,
        keep: i64,
    ) -> Result<bool> {
        self.write_isolated("save progress", Isolation::Rows, async |c| {
            if !fence(c, claim, now_ms() + lease.as_millis() as i64, updates, train_ms).await? {
                return Ok(false);
            }
            insert_points(c, claim, points).await?;
            if let Some(state) = checkpoint {
                insert_checkpoint(c, claim, updates, state, false, keep).await?;
            }
            Ok(true)
        })
        .await
    }

    /// Gives the run back to the queue (graceful shutdown after a checkpoint).
    pub async fn release(&self, claim: &Claim) -> Result<()> {
        self.write_isolated("release", Isolation::Rows, async |c| {
            sqlx::query(
                "UPDATE runs SET state = 'queued', lock_by = NULL, lock_until = NULL, attempts = CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END \
                 WHERE experiment_id = $1 AND run_index = $2 AND lock_by = $3 AND state = 'running'",
            )
            .bind(&claim.experiment_id)
            .bind(claim.run_index as i64)
            .bind(&claim.owner)
            .execute(&mut *c)
            .await?;
            Ok(())
        })
        .await
    }

    /// The newest checkpoint of a run whose checksum verifies.
    pub async fn latest_checkpoint(&self, experiment_id: &str, run_index: usize) -> Result<Option<(u64, Vec<u8>)>> {
        let rows = sqlx::query(
            "SELECT updates, state, sha256 FROM checkpoints WHERE experiment_id = $1 AND run_index = $2 ORDER BY updates DESC",
        )
        .bind(experiment_id)
        .bind(run_index as i64)
        .fetch_all(&self.reader)
        .await
        .db("SELECT checkpoints")?;
        for row in rows {
            let (updates, state, sum): (i64, Vec<u8>, String) = (row.try_get(0)?, row.try_get(1)?, row.try_get(2)?);
            if sha256_hex(&state) == sum {
                return Ok(Some((updates as u64, state)));
            }
            tracing::warn!(experiment_id, run_index, updates, "checkpoint checksum mismatch; trying an older one");
        }
        Ok(None)
    }

    /// Fails a run held by `owner` (fenced) and with it the experiment; the
    /// other runs are cancelled. `Ok(false)` when the lease was not held.
    pub async fn fail_run(&self, experiment_id: &str, run_index: usize, owner: &str, why: &str) -> Result<bool> {
        self.write("fail run", async |c| {
            let done = sqlx::query(
                "UPDATE runs SET state = 'failed', error = $1, lock_by = NULL \
                 WHERE experiment_id = $2 AND run_index = $3 AND lock_by = $4 AND state = 'running'",
            )
            .bind(why)
            .bind(experiment_id)
            .bind(run_index as i64)
            .bind(owner)
            .execute(&mut *c)
            .await?;
            if done.rows_affected() != 1 {
                return Ok(false);
            }
            sqlx::query("UPDATE runs SET state = 'cancelled', lock_by = NULL WHERE experiment_id = $1 AND state IN ('queued', 'running')")
                .bind(experiment_id)
                .execute(&mut *c)
                .await?;
            sqlx::query("UPDATE experiments SET state = 'failed', error = $1, updated_at = $2 WHERE id = $3 AND state IN ('queued', 'running')")
                .bind(why)
                .bind(now_rfc3339())
                .bind(experiment_id)
                .execute(&mut *c)
                .await?;
            Ok(true)
        })
        .await
    }
}

async fn experiment_state(c: &mut AnyConnection, id: &str) -> Result<String> {
    sqlx::query_scalar("SELECT state FROM experiments WHERE id = $1")
        .bind(id)
        .fetch_optional(&mut *c)
        .await?
        .ok_or_else(|| ServiceError::NotFound { what: "experiment", id: id.to_string() })
}

/// Extends the lease and books progress if `claim` still holds the run.
pub(super) async fn fence(
    c: &mut AnyConnection,
    claim: &Claim,
    lease_until: i64,
    updates: u64,
    train_ms: i64,
) -> Result<bool> {
    let done = sqlx::query(
        "UPDATE runs SET lock_until = $1, updates_done = CASE WHEN updates_done > $2 THEN updates_done ELSE $2 END, \
         train_ms = CASE WHEN train_ms > $3 THEN train_ms ELSE $3 END \
         WHERE experiment_id = $4 AND run_index = $5 AND lock_by = $6 AND state = 'running'",
    )
    .bind(lease_until)
    .bind(updates as i64)
    .bind(train_ms)
    .bind(&claim.experiment_id)
    .bind(claim.run_index as i64)
    .bind(&claim.owner)
    .execute(&mut *c)
    .await
    .db("UPDATE runs (fence)")?;
    Ok(done.rows_affected() == 1)
}

/// Stores curve points; a non-finite value is stored as NULL (absent).
pub(super) async fn insert_points(c: &mut AnyConnection, claim: &Claim, points: &[CurvePoint]) -> Result<()> {
    let finite = |x: f64| x.is_finite().then_some(x);
    for p in points {
        // Replayed after a resume: the same deterministic values again.
        sqlx::query(
            "INSERT INTO curve_points (experiment_id, run_index, update_index, mean_steps, mean_reward, \
             gradient_norm_sq, steps_during_learning, step_size) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) \
             ON CONFLICT (experiment_id, run_index, update_index) DO UPDATE SET mean_steps = excluded.mean_steps, \
             mean_reward = excluded.mean_reward, gradient_norm_sq = excluded.gradient_norm_sq, \
             steps_during_learning = excluded.steps_during_learning, step_size = excluded.step_size",
        )
        .bind(&claim.experiment_id)
        .bind(claim.run_index as i64)
        .bind(p.update as i64)
        .bind(finite(p.mean_steps))
        .bind(finite(p.mean_reward))
        .bind(finite(p.gradient_norm_sq))
        .bind(p.steps_during_learning as i64)
        .bind(finite(p.step_size))
        .execute(&mut *c)
        .await
        .db("INSERT INTO curve_points")?;
    }
    Ok(())
}

pub(super) async fn insert_checkpoint(
    c: &mut AnyConnection,
    claim: &Claim,
    updates: u64,
    state: &[u8],
    is_final: bool,
    keep: i64,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO checkpoints (experiment_id, run_index, updates, state, sha256, is_final, created_at) \
         VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (experiment_id, run_index, updates) DO UPDATE SET \
         state = excluded.state, sha256 = excluded.sha256, is_final = excluded.is_final, created_at = excluded.created_at",
    )
    .bind(&claim.experiment_id)
    .bind(claim.run_index as i64)
    .bind(updates as i64)
    .bind(state)
    .bind(sha256_hex(state))
    .bind(i64::from(is_final))
    .bind(now_rfc3339())
    .execute(&mut *c)
    .await
    .db("INSERT INTO checkpoints")?;
    // Retention: the newest `keep` plus the final one.
    sqlx::query(
        "DELETE FROM checkpoints WHERE experiment_id = $1 AND run_index = $2 AND is_final = 0 AND updates NOT IN \
         (SELECT updates FROM checkpoints WHERE experiment_id = $1 AND run_index = $2 AND is_final = 0 ORDER BY updates DESC LIMIT $3)",
    )
    .bind(&claim.experiment_id)
    .bind(claim.run_index as i64)
    .bind(keep)
    .execute(&mut *c)
    .await
    .db("DELETE FROM checkpoints (retention)")?;
    Ok(())
}
