//! What the store hands out: experiment, sweep, checkpoint and policy rows,
//! a worker's claim, and the decoding of an experiment row.

use serde::Serialize;
use sqlx::Row;
use sqlx::any::AnyRow;

use super::internal;
use crate::engine::spec::Experiment;
use crate::service::error::Result;

/// Lifecycle of experiments and of runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize, utoipa::ToSchema)]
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
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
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
    #[schema(value_type = crate::engine::spec::Experiment)]
    pub spec: serde_json::Value,
    /// Evaluation statistics and optima once runs have finished.
    #[schema(value_type = Option<Object>)]
    pub summary: Option<serde_json::Value>,
    /// The sweep this experiment is a child of.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sweep_id: Option<String>,
}

/// A sweep and its children.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct SweepRow {
    pub id: String,
    pub name: Option<String>,
    /// The sweep document as submitted.
    #[schema(value_type = Object)]
    pub spec: serde_json::Value,
    pub created_at: String,
    pub experiments: Vec<ExperimentRow>,
}

/// One stored checkpoint (without its bytes).
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct CheckpointInfo {
    pub run_index: i64,
    pub updates: i64,
    pub sha256: String,
    pub is_final: bool,
    pub created_at: String,
}

/// One published version of a policy channel (without its parameters).
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct PolicyVersion {
    pub version: i64,
    pub experiment_id: String,
    pub run_index: i64,
    pub sha256: String,
    pub created_at: String,
    /// The published run's evaluated mean steps (what `if_better` compares).
    pub mean_steps: Option<f64>,
}

/// A run claimed by a worker, with its lease.
#[derive(Clone, Debug)]
pub struct Claim {
    pub experiment_id: String,
    pub run_index: usize,
    pub owner: String,
    pub attempts: i64,
    /// Wall time this run already spent training in earlier attempts.
    pub train_ms: i64,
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
    /// The resolved spec exactly as stored (and signed).
    pub spec_json: String,
    pub created_at: String,
    /// Ed25519 signature over the canonical byte string, hex; None if unsigned.
    pub signature: Option<String>,
    pub key_id: Option<String>,
}

/// What a submission is (for idempotency: a retried request is the same
/// key with the same body).
#[derive(Clone, Copy, Debug)]
pub struct Idempotency<'a> {
    pub key: &'a str,
    pub request_sha256: &'a str,
}

/// Limits checked inside the submission's own transaction.
#[derive(Clone, Copy, Debug)]
pub struct Admission {
    /// Queued runs beyond which a submission is refused (429).
    pub max_queued_runs: i64,
}

impl Default for Admission {
    fn default() -> Self {
        Admission { max_queued_runs: i64::MAX }
    }
}

pub(super) fn parse_experiment(spec_json: &str) -> Result<Experiment> {
    Experiment::from_json(spec_json).map_err(|e| internal(anyhow::anyhow!("stored spec no longer valid: {e}")))
}

pub(super) const EXPERIMENT_COLUMNS: &str = "e.id, e.seq, e.name, e.state, e.policy_channel, e.priority, e.runs_total, e.updates_max, \
    e.error, e.created_at, e.updated_at, e.spec_json, e.summary_json, e.sweep_id, \
    (SELECT COUNT(*) FROM runs r WHERE r.experiment_id = e.id AND r.state = 'succeeded') AS runs_done, \
    (SELECT CAST(COALESCE(SUM(r.updates_done), 0) AS BIGINT) FROM runs r WHERE r.experiment_id = e.id) AS updates_done, \
    (SELECT COUNT(*) FROM checkpoints c WHERE c.experiment_id = e.id) AS checkpoints";

pub(super) fn experiment_row(row: &AnyRow) -> Result<ExperimentRow> {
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
