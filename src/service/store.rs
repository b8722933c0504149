//! The durable queue and results store (SQLite through sqlx).
//!
//! Writes go through a single-connection pool, so they are serialised in
//! process and never meet "database is locked"; reads use their own pool (WAL
//! lets them run beside the writer). Every write a worker makes is fenced by
//! its lease: `AND lock_by = ?` plus a rows-affected check.

use std::str::FromStr;
use std::time::Duration;

use anyhow::Context;
use serde::Serialize;
use sha2::{Digest, Sha256};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteRow, SqliteSynchronous,
};
use sqlx::{Row, Sqlite, Transaction};

use super::clock::{now_ms, now_rfc3339};
use super::error::{Result, ServiceError};
use crate::engine::conj::CurvePoint;
use crate::engine::experiment::{self, RunOutcome};
use crate::engine::spec::Experiment;

/// Lifecycle of experiments and of runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl State {
    pub const ALL: [State; 5] = [State::Queued, State::Running, State::Succeeded, State::Failed, State::Cancelled];

    pub fn as_str(self) -> &'static str {
        match self {
            State::Queued => "queued",
            State::Running => "running",
            State::Succeeded => "succeeded",
            State::Failed => "failed",
            State::Cancelled => "cancelled",
        }
    }

    pub fn parse(s: &str) -> Option<State> {
        State::ALL.into_iter().find(|st| st.as_str() == s)
    }

    pub fn is_final(self) -> bool {
        matches!(self, State::Succeeded | State::Failed | State::Cancelled)
    }
}

/// An experiment as stored.
#[derive(Clone, Debug, Serialize)]
pub struct ExperimentRow {
    pub id: String,
    #[serde(skip)]
    pub seq: i64,
    pub name: Option<String>,
    pub state: State,
    pub policy_channel: String,
    pub priority: i64,
    pub runs_total: i64,
    pub runs_done: i64,
    pub updates_done: i64,
    pub updates_max: i64,
    pub progress: f64,
    /// Checkpoints stored for its runs (the last few per run plus finals).
    pub checkpoints: i64,
    pub error: Option<String>,
    pub created_at: String,
    pub updated_at: String,
    pub spec: serde_json::Value,
    pub summary: Option<serde_json::Value>,
    /// The sweep this experiment is a child of.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sweep_id: Option<String>,
}

/// A sweep and its children.
#[derive(Clone, Debug, Serialize)]
pub struct SweepRow {
    pub id: String,
    pub name: Option<String>,
    pub spec: serde_json::Value,
    pub created_at: String,
    pub experiments: Vec<ExperimentRow>,
}

/// One stored checkpoint (without its bytes).
#[derive(Clone, Debug, Serialize)]
pub struct CheckpointInfo {
    pub run_index: i64,
    pub updates: i64,
    pub sha256: String,
    pub is_final: bool,
    pub created_at: String,
}

/// One published version of a policy channel (without its parameters).
#[derive(Clone, Debug, Serialize)]
pub struct PolicyVersion {
    pub version: i64,
    pub experiment_id: String,
    pub run_index: i64,
    pub sha256: String,
    pub created_at: String,
}

/// A run claimed by a worker, with its lease.
#[derive(Clone, Debug)]
pub struct Claim {
    pub experiment_id: String,
    pub run_index: usize,
    pub owner: String,
    pub attempts: i64,
    pub experiment: Experiment,
}

/// A published policy version.
#[derive(Clone, Debug)]
pub struct PolicyRow {
    pub channel: String,
    pub version: i64,
    pub experiment_id: String,
    pub run_index: i64,
    pub theta: Vec<f64>,
    pub sha256: String,
    pub experiment: Experiment,
    pub created_at: String,
}

#[derive(Clone)]
pub struct Store {
    writer: SqlitePool,
    reader: SqlitePool,
}

fn theta_bytes(theta: &[f64]) -> Vec<u8> {
    theta.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn theta_from(bytes: &[u8]) -> Vec<f64> {
    bytes.chunks_exact(8).map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])).collect()
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn internal(e: impl Into<anyhow::Error>) -> ServiceError {
    ServiceError::Internal(e.into())
}

fn parse_experiment(spec_json: &str) -> Result<Experiment> {
    Experiment::from_json(spec_json).map_err(|e| internal(anyhow::anyhow!("stored spec no longer valid: {e}")))
}

const EXPERIMENT_COLUMNS: &str = "e.id, e.seq, e.name, e.state, e.policy_channel, e.priority, e.runs_total, e.updates_max, \
    e.error, e.created_at, e.updated_at, e.spec_json, e.summary_json, e.sweep_id, \
    (SELECT COUNT(*) FROM runs r WHERE r.experiment_id = e.id AND r.state = 'succeeded') AS runs_done, \
    (SELECT COALESCE(SUM(r.updates_done), 0) FROM runs r WHERE r.experiment_id = e.id) AS updates_done, \
    (SELECT COUNT(*) FROM checkpoints c WHERE c.experiment_id = e.id) AS checkpoints";

fn experiment_row(row: &SqliteRow) -> Result<ExperimentRow> {
    let state: String = row.try_get("state")?;
    let spec_json: String = row.try_get("spec_json")?;
    let summary_json: Option<String> = row.try_get("summary_json")?;
    let (runs_total, updates_max): (i64, i64) = (row.try_get("runs_total")?, row.try_get("updates_max")?);
    let (runs_done, updates_done): (i64, i64) = (row.try_get("runs_done")?, row.try_get("updates_done")?);
    let state = State::parse(&state).ok_or_else(|| internal(anyhow::anyhow!("bad state {state}")))?;
    let progress = match state {
        State::Succeeded => 1.0,
        _ if updates_max > 0 => (updates_done as f64 / updates_max as f64).min(1.0),
        _ => 0.0,
    };
    Ok(ExperimentRow {
        id: row.try_get("id")?,
        seq: row.try_get("seq")?,
        name: row.try_get("name")?,
        state,
        policy_channel: row.try_get("policy_channel")?,
        priority: row.try_get("priority")?,
        runs_total,
        runs_done,
        updates_done,
        updates_max,
        progress,
        checkpoints: row.try_get("checkpoints")?,
        error: row.try_get("error")?,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
        spec: serde_json::from_str(&spec_json).map_err(internal)?,
        summary: summary_json.map(|s| serde_json::from_str(&s)).transpose().map_err(internal)?,
        sweep_id: row.try_get("sweep_id")?,
    })
}

impl Store {
    /// Opens (creating if needed) and migrates the database at `path`.
    pub async fn open(path: &str) -> anyhow::Result<Store> {
        let options = SqliteConnectOptions::from_str(&format!("sqlite://{path}"))
            .with_context(|| format!("database path {path}"))?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: an acknowledged submission survives a power cut, not just a crash.
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(30));
        let writer = SqlitePoolOptions::new().max_connections(1).connect_with(options.clone()).await?;
        sqlx::migrate!("./migrations").run(&writer).await.context("migrating the database")?;
        let reader = SqlitePoolOptions::new().max_connections(4).connect_with(options.read_only(true)).await?;
        Ok(Store { writer, reader })
    }

    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.reader).await?;
        Ok(())
    }

    pub async fn create_experiment(
        &self,
        exp: &Experiment,
        channel: Option<&str>,
        priority: i64,
    ) -> Result<ExperimentRow> {
        let mut tx = self.writer.begin().await?;
        let id = Self::insert_experiment(&mut tx, exp, channel, priority, None).await?;
        tx.commit().await?;
        self.get_experiment(&id).await
    }

    /// A sweep and all its children in one transaction: either every child
    /// is accepted or none is.
    pub async fn create_sweep(&self, name: Option<&str>, doc: &str, children: &[Experiment]) -> Result<SweepRow> {
        let mut tx = self.writer.begin().await?;
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM sweeps").fetch_one(&mut *tx).await?;
        let id = format!("swp_{:016x}", new_id_bits(n + 1));
        sqlx::query("INSERT INTO sweeps (id, name, spec_json, created_at) VALUES (?, ?, ?, ?)")
            .bind(&id)
            .bind(name)
            .bind(doc)
            .bind(now_rfc3339())
            .execute(&mut *tx)
            .await?;
        for child in children {
            Self::insert_experiment(&mut tx, child, None, 0, Some(&id)).await?;
        }
        tx.commit().await?;
        self.get_sweep(&id).await
    }

    pub async fn get_sweep(&self, id: &str) -> Result<SweepRow> {
        let row = sqlx::query("SELECT id, name, spec_json, created_at FROM sweeps WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.writer)
            .await?
            .ok_or_else(|| ServiceError::NotFound { what: "sweep", id: id.to_string() })?;
        let spec_json: String = row.try_get(2)?;
        let children =
            sqlx::query(&format!("SELECT {EXPERIMENT_COLUMNS} FROM experiments e WHERE e.sweep_id = ? ORDER BY e.seq"))
                .bind(id)
                .fetch_all(&self.writer)
                .await?;
        Ok(SweepRow {
            id: row.try_get(0)?,
            name: row.try_get(1)?,
            spec: serde_json::from_str(&spec_json).map_err(internal)?,
            created_at: row.try_get(3)?,
            experiments: children.iter().map(experiment_row).collect::<Result<_>>()?,
        })
    }

    async fn insert_experiment(
        tx: &mut Transaction<'_, Sqlite>,
        exp: &Experiment,
        channel: Option<&str>,
        priority: i64,
        sweep_id: Option<&str>,
    ) -> Result<String> {
        let spec_json = serde_json::to_string(exp).map_err(internal)?;
        let now = now_rfc3339();
        let seq: i64 =
            sqlx::query_scalar("SELECT COALESCE(MAX(seq), 0) + 1 FROM experiments").fetch_one(&mut **tx).await?;
        let id = format!("exp_{:016x}", new_id_bits(seq));
        let channel = channel.map_or_else(|| id.clone(), str::to_string);
        let updates_max = (exp.runs as i64).saturating_mul(exp.optimizer.max_updates as i64);
        sqlx::query(
            "INSERT INTO experiments (id, seq, name, spec_json, policy_channel, priority, state, runs_total, updates_max, created_at, updated_at, sweep_id) \
             VALUES (?, ?, ?, ?, ?, ?, 'queued', ?, ?, ?, ?, ?)",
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
        .execute(&mut **tx)
        .await?;
        for run in 0..exp.runs {
            sqlx::query(
                "INSERT INTO runs (experiment_id, run_index, priority, seq, state) VALUES (?, ?, ?, ?, 'queued')",
            )
            .bind(&id)
            .bind(run as i64)
            .bind(priority)
            .bind(seq)
            .execute(&mut **tx)
            .await?;
        }
        Ok(id)
    }

    pub async fn get_experiment(&self, id: &str) -> Result<ExperimentRow> {
        let row = sqlx::query(&format!("SELECT {EXPERIMENT_COLUMNS} FROM experiments e WHERE e.id = ?"))
            .bind(id)
            .fetch_optional(&self.writer)
            .await?
            .ok_or_else(|| ServiceError::NotFound { what: "experiment", id: id.to_string() })?;
        experiment_row(&row)
    }

    /// Newest first; `before_seq` continues a page.
    pub async fn list_experiments(
        &self,
        state: Option<State>,
        limit: i64,
        before_seq: Option<i64>,
    ) -> Result<Vec<ExperimentRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {EXPERIMENT_COLUMNS} FROM experiments e WHERE (?1 IS NULL OR e.state = ?1) AND (?2 IS NULL OR e.seq < ?2) \
             ORDER BY e.seq DESC LIMIT ?3"
        ))
        .bind(state.map(State::as_str))
        .bind(before_seq)
        .bind(limit)
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(experiment_row).collect()
    }

    pub async fn cancel(&self, id: &str) -> Result<ExperimentRow> {
        let current = self.get_experiment(id).await?;
        if current.state.is_final() {
            return Err(ServiceError::FailedPrecondition(format!(
                "experiment {id} has already {}; only queued or running experiments can be cancelled",
                current.state.as_str()
            )));
        }
        let mut tx = self.writer.begin().await?;
        let done = sqlx::query("UPDATE experiments SET state = 'cancelled', updated_at = ? WHERE id = ? AND state IN ('queued', 'running')")
            .bind(now_rfc3339())
            .bind(id)
            .execute(&mut *tx)
            .await?;
        if done.rows_affected() != 1 {
            // It finished between the check above and this transaction.
            return Err(ServiceError::FailedPrecondition(format!(
                "experiment {id} has already finished; nothing to cancel"
            )));
        }
        sqlx::query("UPDATE runs SET state = 'cancelled', lock_by = NULL WHERE experiment_id = ? AND state IN ('queued', 'running')")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        self.get_experiment(id).await
    }

    /// Claims the next run (highest priority, then submission order), taking
    /// over runs whose lease expired. Runs past `max_attempts` fail.
    pub async fn claim(&self, owner: &str, lease: Duration, max_attempts: i64) -> Result<Option<Claim>> {
        loop {
            let now = now_ms();
            let row = sqlx::query(
                "UPDATE runs SET state = 'running', lock_by = ?1, lock_until = ?2, attempts = attempts + 1 \
                 WHERE rowid = (SELECT rowid FROM runs WHERE state = 'queued' OR (state = 'running' AND lock_until < ?3) \
                                ORDER BY priority DESC, seq, run_index LIMIT 1) \
                 RETURNING experiment_id, run_index, attempts",
            )
            .bind(owner)
            .bind(now + lease.as_millis() as i64)
            .bind(now)
            .fetch_optional(&self.writer)
            .await?;
            let Some(row) = row else { return Ok(None) };
            let (experiment_id, run_index, attempts): (String, i64, i64) =
                (row.try_get(0)?, row.try_get(1)?, row.try_get(2)?);
            let spec_json: String = sqlx::query_scalar("SELECT spec_json FROM experiments WHERE id = ?")
                .bind(&experiment_id)
                .fetch_one(&self.writer)
                .await?;
            let experiment = match parse_experiment(&spec_json) {
                Ok(e) => e,
                Err(e) => {
                    // Never leave it claimed and unreadable: it would come back forever.
                    let why = format!("run {run_index}: the stored spec cannot be read by this version ({e})");
                    self.fail_run(&experiment_id, run_index as usize, owner, &why).await?;
                    continue;
                }
            };
            let claim =
                Claim { experiment, experiment_id, run_index: run_index as usize, owner: owner.into(), attempts };
            if attempts > max_attempts {
                let why = format!("run {run_index} did not finish after {max_attempts} attempts");
                self.fail_run(&claim.experiment_id, claim.run_index, owner, &why).await?;
                continue;
            }
            sqlx::query("UPDATE experiments SET state = 'running', updated_at = ? WHERE id = ? AND state = 'queued'")
                .bind(now_rfc3339())
                .bind(&claim.experiment_id)
                .execute(&self.writer)
                .await?;
            return Ok(Some(claim));
        }
    }

    async fn fence(tx: &mut Transaction<'_, Sqlite>, claim: &Claim, lease_until: i64, updates: u64) -> Result<bool> {
        let done = sqlx::query(
            "UPDATE runs SET lock_until = ?, updates_done = MAX(updates_done, ?) \
             WHERE experiment_id = ? AND run_index = ? AND lock_by = ? AND state = 'running'",
        )
        .bind(lease_until)
        .bind(updates as i64)
        .bind(&claim.experiment_id)
        .bind(claim.run_index as i64)
        .bind(&claim.owner)
        .execute(&mut **tx)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn insert_points(tx: &mut Transaction<'_, Sqlite>, claim: &Claim, points: &[CurvePoint]) -> Result<()> {
        for p in points {
            // Replayed after a resume: the same deterministic values again.
            sqlx::query(
                "INSERT OR REPLACE INTO curve_points (experiment_id, run_index, update_index, mean_steps, mean_reward, \
                 gradient_norm_sq, steps_during_learning, step_size) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(&claim.experiment_id)
            .bind(claim.run_index as i64)
            .bind(p.update as i64)
            .bind(p.mean_steps)
            .bind(p.mean_reward)
            .bind(p.gradient_norm_sq)
            .bind(p.steps_during_learning as i64)
            .bind(p.step_size)
            .execute(&mut **tx)
            .await?;
        }
        Ok(())
    }

    async fn insert_checkpoint(
        tx: &mut Transaction<'_, Sqlite>,
        claim: &Claim,
        updates: u64,
        state: &[u8],
        is_final: bool,
        keep: i64,
    ) -> Result<()> {
        sqlx::query(
            "INSERT OR REPLACE INTO checkpoints (experiment_id, run_index, updates, state, sha256, is_final, created_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&claim.experiment_id)
        .bind(claim.run_index as i64)
        .bind(updates as i64)
        .bind(state)
        .bind(sha256_hex(state))
        .bind(is_final)
        .bind(now_rfc3339())
        .execute(&mut **tx)
        .await?;
        // Retention: the newest `keep` plus the final one.
        sqlx::query(
            "DELETE FROM checkpoints WHERE experiment_id = ?1 AND run_index = ?2 AND is_final = 0 AND updates NOT IN \
             (SELECT updates FROM checkpoints WHERE experiment_id = ?1 AND run_index = ?2 AND is_final = 0 ORDER BY updates DESC LIMIT ?3)",
        )
        .bind(&claim.experiment_id)
        .bind(claim.run_index as i64)
        .bind(keep)
        .execute(&mut **tx)
        .await?;
        Ok(())
    }

    /// Records progress (and optionally a checkpoint) and extends the lease.
    /// `Ok(false)`: the lease is lost (cancelled, or taken over): stop.
    pub async fn save_progress(
        &self,
        claim: &Claim,
        lease: Duration,
        updates: u64,
        points: &[CurvePoint],
        checkpoint: Option<&[u8]>,
        keep: i64,
    ) -> Result<bool> {
        let mut tx = self.writer.begin().await?;
        if !Self::fence(&mut tx, claim, now_ms() + lease.as_millis() as i64, updates).await? {
            return Ok(false);
        }
        Self::insert_points(&mut tx, claim, points).await?;
        if let Some(state) = checkpoint {
            Self::insert_checkpoint(&mut tx, claim, updates, state, false, keep).await?;
        }
        tx.commit().await?;
        Ok(true)
    }

    /// Gives the run back to the queue (graceful shutdown after a checkpoint).
    pub async fn release(&self, claim: &Claim) -> Result<()> {
        sqlx::query(
            "UPDATE runs SET state = 'queued', lock_by = NULL, lock_until = NULL, attempts = MAX(attempts - 1, 0) \
                     WHERE experiment_id = ? AND run_index = ? AND lock_by = ? AND state = 'running'",
        )
        .bind(&claim.experiment_id)
        .bind(claim.run_index as i64)
        .bind(&claim.owner)
        .execute(&self.writer)
        .await?;
        Ok(())
    }

    /// The newest checkpoint of a run whose checksum verifies.
    pub async fn latest_checkpoint(&self, experiment_id: &str, run_index: usize) -> Result<Option<(u64, Vec<u8>)>> {
        let rows = sqlx::query("SELECT updates, state, sha256 FROM checkpoints WHERE experiment_id = ? AND run_index = ? ORDER BY updates DESC")
            .bind(experiment_id)
            .bind(run_index as i64)
            .fetch_all(&self.writer)
            .await?;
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
        let mut tx = self.writer.begin().await?;
        let done = sqlx::query(
            "UPDATE runs SET state = 'failed', error = ?, lock_by = NULL \
             WHERE experiment_id = ? AND run_index = ? AND lock_by = ? AND state = 'running'",
        )
        .bind(why)
        .bind(experiment_id)
        .bind(run_index as i64)
        .bind(owner)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() != 1 {
            return Ok(false);
        }
        sqlx::query("UPDATE runs SET state = 'cancelled', lock_by = NULL WHERE experiment_id = ? AND state IN ('queued', 'running')")
            .bind(experiment_id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("UPDATE experiments SET state = 'failed', error = ?, updated_at = ? WHERE id = ? AND state IN ('queued', 'running')")
            .bind(why)
            .bind(now_rfc3339())
            .bind(experiment_id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Stores a finished run; when it is the experiment's last, summarises
    /// the experiment and publishes its best policy in the same transaction.
    /// Returns the published (channel, version) if any; `Ok(None)` also when
    /// the lease was lost. `optima` (single, two agents) are computed by the
    /// caller off the async runtime, not inside the write transaction.
    #[allow(clippy::too_many_arguments)]
    pub async fn finish_run(
        &self,
        claim: &Claim,
        outcome: &RunOutcome,
        final_state: &[u8],
        points: &[CurvePoint],
        keep: i64,
        optima: experiment::Optima,
    ) -> Result<Option<(String, i64)>> {
        let mut tx = self.writer.begin().await?;
        if !Self::fence(&mut tx, claim, now_ms(), outcome.policy_updates).await? {
            return Ok(None);
        }
        Self::insert_points(&mut tx, claim, points).await?;
        Self::insert_checkpoint(&mut tx, claim, outcome.policy_updates, final_state, true, keep).await?;
        sqlx::query("UPDATE runs SET state = 'succeeded', outcome_json = ?, theta = ?, lock_by = NULL WHERE experiment_id = ? AND run_index = ?")
            .bind(serde_json::to_string(outcome).map_err(internal)?)
            .bind(theta_bytes(&outcome.theta))
            .bind(&claim.experiment_id)
            .bind(claim.run_index as i64)
            .execute(&mut *tx)
            .await?;
        let open: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE experiment_id = ? AND state != 'succeeded'")
                .bind(&claim.experiment_id)
                .fetch_one(&mut *tx)
                .await?;
        let published = if open == 0 { Some(Self::finish_experiment(&mut tx, claim, optima).await?) } else { None };
        tx.commit().await?;
        Ok(published)
    }

    async fn finish_experiment(
        tx: &mut Transaction<'_, Sqlite>,
        claim: &Claim,
        optima: experiment::Optima,
    ) -> Result<(String, i64)> {
        let exp = &claim.experiment;
        let rows = sqlx::query("SELECT outcome_json, theta FROM runs WHERE experiment_id = ? ORDER BY run_index")
            .bind(&claim.experiment_id)
            .fetch_all(&mut **tx)
            .await?;
        let mut runs = Vec::with_capacity(rows.len());
        for row in rows {
            let (json, theta): (String, Vec<u8>) = (row.try_get(0)?, row.try_get(1)?);
            let mut outcome: RunOutcome = serde_json::from_str(&json).map_err(internal)?;
            outcome.theta = theta_from(&theta);
            runs.push(outcome);
        }
        let summary = experiment::summarise(&mut runs, exp, &optima);
        let best = runs
            .iter()
            .filter(|r| !r.bad)
            .min_by(|a, b| a.mean_steps.total_cmp(&b.mean_steps))
            .or_else(|| runs.first())
            .ok_or_else(|| internal(anyhow::anyhow!("experiment without runs")))?;
        let evaluation = serde_json::json!({
            "summary": summary, "runs": runs,
            "optimal_average_steps": optima.single, "optimal_two_agent_average_steps": optima.two,
            "lower_bound_average_steps": optima.single_lower_bound,
            "best_run": best.index,
        });
        let now = now_rfc3339();
        let channel: String = sqlx::query_scalar("SELECT policy_channel FROM experiments WHERE id = ?")
            .bind(&claim.experiment_id)
            .fetch_one(&mut **tx)
            .await?;
        let version: i64 = sqlx::query_scalar("SELECT COALESCE(MAX(version), 0) + 1 FROM policies WHERE channel = ?")
            .bind(&channel)
            .fetch_one(&mut **tx)
            .await?;
        let theta = theta_bytes(&best.theta);
        sqlx::query("INSERT INTO policies (channel, version, experiment_id, run_index, theta, sha256, spec_json, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)")
            .bind(&channel)
            .bind(version)
            .bind(&claim.experiment_id)
            .bind(best.index as i64)
            .bind(&theta)
            .bind(&best.parameters_sha256)
            .bind(serde_json::to_string(exp).map_err(internal)?)
            .bind(&now)
            .execute(&mut **tx)
            .await?;
        sqlx::query("UPDATE experiments SET state = 'succeeded', summary_json = ?, evaluation_json = ?, updated_at = ? WHERE id = ?")
            .bind(serde_json::to_string(&summary).map_err(internal)?)
            .bind(evaluation.to_string())
            .bind(&now)
            .bind(&claim.experiment_id)
            .execute(&mut **tx)
            .await?;
        Ok((channel, version))
    }

    /// Every run's curve, each downsampled to at most `max_points` by
    /// averaging buckets of equal update ranges (thesis 5.1's plotting;
    /// 0 = every point). Runs store one point per update, so this equals
    /// [`downsample`]. SQLite does the bucketing: a long curve never crosses
    /// into Rust point by point.
    pub async fn curve(&self, id: &str, max_points: usize) -> Result<Vec<(usize, Vec<CurvePoint>)>> {
        let exp = self.get_experiment(id).await?;
        let mut out = Vec::new();
        for run in 0..exp.runs_total {
            let (first, last): (Option<i64>, Option<i64>) = sqlx::query_as(
                "SELECT MIN(update_index), MAX(update_index) FROM curve_points WHERE experiment_id = ? AND run_index = ?",
            )
            .bind(id)
            .bind(run)
            .fetch_one(&self.reader)
            .await?;
            let (Some(first), Some(last)) = (first, last) else {
                out.push((run as usize, Vec::new()));
                continue;
            };
            let span = last - first + 1;
            let bucket = if max_points == 0 { 1 } else { (span + max_points as i64 - 1) / max_points as i64 };
            let rows = sqlx::query(
                "SELECT MAX(update_index), AVG(mean_steps), AVG(mean_reward), AVG(gradient_norm_sq), \
                        MAX(steps_during_learning), AVG(step_size) \
                 FROM curve_points WHERE experiment_id = ? AND run_index = ? \
                 GROUP BY (update_index - ?) / ? ORDER BY 1",
            )
            .bind(id)
            .bind(run)
            .bind(first)
            .bind(bucket.max(1))
            .fetch_all(&self.reader)
            .await?;
            let mut points = Vec::with_capacity(rows.len());
            for r in rows {
                points.push(CurvePoint {
                    update: r.try_get::<i64, _>(0)? as u64,
                    mean_steps: r.try_get(1)?,
                    mean_reward: r.try_get(2)?,
                    gradient_norm_sq: r.try_get(3)?,
                    steps_during_learning: r.try_get::<i64, _>(4)? as u64,
                    step_size: r.try_get(5)?,
                });
            }
            out.push((run as usize, points));
        }
        Ok(out)
    }

    pub async fn evaluation(&self, id: &str) -> Result<serde_json::Value> {
        let exp = self.get_experiment(id).await?;
        let json: Option<String> = sqlx::query_scalar("SELECT evaluation_json FROM experiments WHERE id = ?")
            .bind(id)
            .fetch_one(&self.reader)
            .await?;
        match json {
            Some(j) => serde_json::from_str(&j).map_err(internal),
            None => Err(ServiceError::FailedPrecondition(format!(
                "experiment {id} is {}; its evaluation exists once it has succeeded",
                exp.state.as_str()
            ))),
        }
    }

    /// A policy by channel (version 0 = newest) or by experiment id.
    pub async fn policy(&self, channel: Option<&str>, experiment_id: Option<&str>, version: i64) -> Result<PolicyRow> {
        let cols = "channel, version, experiment_id, run_index, theta, sha256, spec_json, created_at";
        let row = match (channel, experiment_id) {
            (Some(ch), _) => sqlx::query(&format!(
                "SELECT {cols} FROM policies WHERE channel = ? AND (? = 0 OR version = ?) ORDER BY version DESC LIMIT 1"
            ))
            .bind(ch)
            .bind(version)
            .bind(version)
            .fetch_optional(&self.reader)
            .await?,
            (None, Some(id)) => {
                sqlx::query(&format!(
                    "SELECT {cols} FROM policies WHERE experiment_id = ? ORDER BY version DESC LIMIT 1"
                ))
                .bind(id)
                .fetch_optional(&self.reader)
                .await?
            }
            (None, None) => return Err(ServiceError::invalid("channel", "give a channel name or an experiment id")),
        };
        let what = if channel.is_some() { "policy channel" } else { "policy of experiment" };
        let row = row.ok_or_else(|| ServiceError::NotFound {
            what,
            id: channel.or(experiment_id).unwrap_or_default().to_string(),
        })?;
        let spec_json: String = row.try_get(6)?;
        Ok(PolicyRow {
            channel: row.try_get(0)?,
            version: row.try_get(1)?,
            experiment_id: row.try_get(2)?,
            run_index: row.try_get(3)?,
            theta: theta_from(&row.try_get::<Vec<u8>, _>(4)?),
            sha256: row.try_get(5)?,
            experiment: parse_experiment(&spec_json)?,
            created_at: row.try_get(7)?,
        })
    }

    /// The most recently published version of any channel (alias `latest`).
    pub async fn latest_policy(&self) -> Result<PolicyRow> {
        let channel: Option<String> =
            sqlx::query_scalar("SELECT channel FROM policies ORDER BY created_at DESC, rowid DESC LIMIT 1")
                .fetch_optional(&self.reader)
                .await?;
        match channel {
            Some(ch) => self.policy(Some(&ch), None, 0).await,
            None => Err(ServiceError::NotFound { what: "policy channel", id: "latest".into() }),
        }
    }

    pub async fn counts_by_state(&self) -> Result<Vec<(State, i64)>> {
        let rows =
            sqlx::query("SELECT state, COUNT(*) FROM experiments GROUP BY state").fetch_all(&self.reader).await?;
        let mut out: Vec<(State, i64)> = State::ALL.iter().map(|s| (*s, 0)).collect();
        for r in rows {
            let (s, n): (String, i64) = (r.try_get(0)?, r.try_get(1)?);
            if let Some(slot) = out.iter_mut().find(|(st, _)| st.as_str() == s) {
                slot.1 = n;
            }
        }
        Ok(out)
    }

    pub async fn queued_runs(&self) -> Result<i64> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE state = 'queued'").fetch_one(&self.reader).await?)
    }

    /// The checkpoints kept for an experiment's runs, newest first per run.
    pub async fn checkpoints(&self, id: &str) -> Result<Vec<CheckpointInfo>> {
        let rows = sqlx::query(
            "SELECT run_index, updates, sha256, is_final, created_at FROM checkpoints \
             WHERE experiment_id = ? ORDER BY run_index, updates DESC",
        )
        .bind(id)
        .fetch_all(&self.reader)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(CheckpointInfo {
                    run_index: r.try_get(0)?,
                    updates: r.try_get(1)?,
                    sha256: r.try_get(2)?,
                    is_final: r.try_get::<i64, _>(3)? != 0,
                    created_at: r.try_get(4)?,
                })
            })
            .collect()
    }

    /// A channel's newest published versions (the dashboard's history).
    pub async fn policy_versions(&self, channel: &str, limit: i64) -> Result<Vec<PolicyVersion>> {
        let rows = sqlx::query(
            "SELECT version, experiment_id, run_index, sha256, created_at FROM policies \
             WHERE channel = ? ORDER BY version DESC LIMIT ?",
        )
        .bind(channel)
        .bind(limit)
        .fetch_all(&self.reader)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(PolicyVersion {
                    version: r.try_get(0)?,
                    experiment_id: r.try_get(1)?,
                    run_index: r.try_get(2)?,
                    sha256: r.try_get(3)?,
                    created_at: r.try_get(4)?,
                })
            })
            .collect()
    }

    pub async fn checkpoint_count(&self, id: &str) -> Result<i64> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM checkpoints WHERE experiment_id = ?")
            .bind(id)
            .fetch_one(&self.reader)
            .await?)
    }
}

/// Averages consecutive buckets so that at most `max_points` remain; each
/// bucket reports its last update index and cumulative step count. The
/// reference for the SQL in [`Store::curve`] (equal up to rounding).
pub fn downsample(points: &[CurvePoint], max_points: usize) -> Vec<CurvePoint> {
    if max_points == 0 || points.len() <= max_points {
        return points.to_vec();
    }
    let bucket = points.len().div_ceil(max_points);
    points
        .chunks(bucket)
        .map(|c| {
            let n = c.len() as f64;
            let last = c[c.len() - 1];
            CurvePoint {
                update: last.update,
                mean_steps: c.iter().map(|p| p.mean_steps).sum::<f64>() / n,
                mean_reward: c.iter().map(|p| p.mean_reward).sum::<f64>() / n,
                gradient_norm_sq: c.iter().map(|p| p.gradient_norm_sq).sum::<f64>() / n,
                steps_during_learning: last.steps_during_learning,
                step_size: c.iter().map(|p| p.step_size).sum::<f64>() / n,
            }
        })
        .collect()
}

/// Id bits: the submission number mixed with the clock, so ids are unique
/// in one database and not guessable in sequence.
fn new_id_bits(seq: i64) -> u64 {
    let mut rng = crate::engine::rng::Rng::new(now_ms() as u64 ^ (seq as u64).rotate_left(32), seq as u64);
    (rng.next_u64() & !0xFFFF_FFFF) | (seq as u64 & 0xFFFF_FFFF)
}
