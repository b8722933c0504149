//! Writing one submission, inside the caller's transaction: the rules
//! checked before anything is written (an idempotency key used before, the
//! queue's cap) and the rows (the experiment and its queued runs). Used by
//! single submissions in groups (`group`) and by sweeps (`queue`).

use sqlx::AnyConnection;
use sqlx::Row;

use super::{Admission, Db, Idempotency, new_id_bits};
use crate::engine::spec::Experiment;
use crate::service::clock::now_rfc3339;
use crate::service::error::{Result, ServiceError};

/// Seconds a client refused for a full queue is asked to wait.
const FULL_QUEUE_RETRY_AFTER: u64 = 30;

/// The id an idempotency key was first used for; refuses a key reused for
/// a different request.
pub(super) async fn earlier_submission(
    c: &mut AnyConnection,
    table: &'static str,
    key: Idempotency<'_>,
) -> Result<Option<String>> {
    let sql = if table == "sweeps" {
        "SELECT id, request_sha256 FROM sweeps WHERE idempotency_key = $1"
    } else {
        "SELECT id, request_sha256 FROM experiments WHERE idempotency_key = $1"
    };
    let row = sqlx::query(sql).bind(key.key).fetch_optional(&mut *c).await.db("SELECT idempotency key")?;
    let Some(row) = row else { return Ok(None) };
    let (id, sum): (String, Option<String>) = (row.try_get(0)?, row.try_get(1)?);
    if sum.as_deref() != Some(key.request_sha256) {
        return Err(ServiceError::FailedPrecondition(format!(
            "idempotency key {:?} was already used for a different request ({id}); use a new key for a new submission",
            crate::service::error::short(key.key)
        )));
    }
    Ok(Some(id))
}

/// Refuses a submission that would take the queue past its cap.
pub(super) async fn admit(c: &mut AnyConnection, runs: i64, admission: Admission) -> Result<()> {
    if admission.max_queued_runs == i64::MAX {
        return Ok(());
    }
    check_admission(queued_runs(c).await?, runs, admission)
}

/// Runs waiting for a worker, as this transaction sees them.
pub(super) async fn queued_runs(c: &mut AnyConnection) -> Result<i64> {
    sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE state = 'queued'")
        .fetch_one(&mut *c)
        .await
        .db("SELECT queued runs")
}

/// The cap's verdict on `runs` more with `queued` already waiting.
pub(super) fn check_admission(queued: i64, runs: i64, admission: Admission) -> Result<()> {
    if queued + runs > admission.max_queued_runs {
        return Err(ServiceError::ResourceExhausted {
            message: format!(
                "the queue holds {queued} runs and takes at most {} (--max-queued-runs); this submission adds {runs}; retry later",
                admission.max_queued_runs
            ),
            retry_after_seconds: FULL_QUEUE_RETRY_AFTER,
        });
    }
    Ok(())
}

/// The next experiment's submission order.
pub(super) async fn next_seq(c: &mut AnyConnection) -> Result<i64> {
    sqlx::query_scalar("SELECT COALESCE(MAX(seq), 0) + 1 FROM experiments").fetch_one(&mut *c).await.db("SELECT seq")
}

pub(super) async fn insert_experiment(
    c: &mut AnyConnection,
    exp: &Experiment,
    channel: Option<&str>,
    priority: i64,
    sweep_id: Option<&str>,
    idempotency: Option<Idempotency<'_>>,
) -> Result<String> {
    let seq = next_seq(c).await?;
    insert_experiment_at(c, seq, exp, channel, priority, sweep_id, idempotency).await
}

/// Inserts the experiment with submission order `seq` (unused so far in
/// this transaction) and its queued runs.
pub(super) async fn insert_experiment_at(
    c: &mut AnyConnection,
    seq: i64,
    exp: &Experiment,
    channel: Option<&str>,
    priority: i64,
    sweep_id: Option<&str>,
    idempotency: Option<Idempotency<'_>>,
) -> Result<String> {
    let spec_json = serde_json::to_string(exp).map_err(super::internal)?;
    let now = now_rfc3339();
    let id = format!("exp_{:016x}", new_id_bits(seq));
    let channel = channel.map_or_else(|| id.clone(), str::to_string);
    let updates_max = (exp.runs as i64).saturating_mul(exp.optimizer.max_updates as i64);
    sqlx::query(
        "INSERT INTO experiments (id, seq, name, spec_json, policy_channel, priority, state, runs_total, updates_max, \
         created_at, updated_at, sweep_id, idempotency_key, request_sha256) \
         VALUES ($1, $2, $3, $4, $5, $6, 'queued', $7, $8, $9, $10, $11, $12, $13)",
    )
    .bind(&id)
    .bind(seq)
    .bind(&exp.name)
    .bind(&spec_json)
    .bind(&channel)
    .bind(priority)
    .bind(exp.runs as i64)
    .bind(updates_max)
    .bind(&now)
    .bind(&now)
    .bind(sweep_id)
    .bind(idempotency.map(|k| k.key))
    .bind(idempotency.map(|k| k.request_sha256))
    .execute(&mut *c)
    .await
    .db("INSERT INTO experiments")?;
    for run in 0..exp.runs {
        sqlx::query(
            "INSERT INTO runs (experiment_id, run_index, priority, seq, state) VALUES ($1, $2, $3, $4, 'queued')",
        )
        .bind(&id)
        .bind(run as i64)
        .bind(priority)
        .bind(seq)
        .execute(&mut *c)
        .await
        .db("INSERT INTO runs")?;
    }
    Ok(id)
}
