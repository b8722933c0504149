//! Finished runs, experiment summaries and publication, learning curves,
//! evaluations and checkpoints: the results half of the store.

use sqlx::AnyConnection;
use sqlx::Row;

use super::channels::promote_on_publish;
use super::keys::sign_row;
use super::queue::{fence, insert_checkpoint, insert_points};
use super::{CheckpointInfo, Claim, Db, PolicyRow, Store, internal, theta_bytes, theta_from};
use crate::engine::experiment::{self, RunOutcome};
use crate::engine::train::CurvePoint;
use crate::service::clock::{now_ms, now_rfc3339};
use crate::service::error::{Result, ServiceError};

/// A version stored by a finished experiment, and whether its channel's
/// rule made it current.
#[derive(Clone, Debug)]
pub struct Published {
    pub channel: String,
    pub version: i64,
    pub promoted: bool,
}

impl Store {
    /// Stores a finished run; when it is the experiment's last, summarises
    /// the experiment and publishes its best policy in the same transaction.
    /// Returns the published version if any; `Ok(None)` also when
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
        train_ms: i64,
        optima: experiment::Optima,
    ) -> Result<Option<Published>> {
        self.write("finish run", async |c| {
        if !fence(c, claim, now_ms(), outcome.policy_updates, train_ms).await? {
            return Ok(None);
        }
        insert_points(c, claim, points).await?;
        insert_checkpoint(c, claim, outcome.policy_updates, final_state, true, keep).await?;
        sqlx::query("UPDATE runs SET state = 'succeeded', outcome_json = $1, theta = $2, lock_by = NULL WHERE experiment_id = $3 AND run_index = $4")
            .bind(serde_json::to_string(outcome).map_err(internal)?)
            .bind(theta_bytes(&outcome.theta))
            .bind(&claim.experiment_id)
            .bind(claim.run_index as i64)
            .execute(&mut *c)
            .await
            .db("UPDATE runs (succeeded)")?;
        let open: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE experiment_id = $1 AND state != 'succeeded'")
                .bind(&claim.experiment_id)
                .fetch_one(&mut *c)
                .await?;
        if open == 0 { Ok(Some(finish_experiment(c, claim, optima).await?)) } else { Ok(None) }
        })
        .await
    }

    /// Every run's curve, each downsampled to at most `max_points` by
    /// averaging buckets of equal update ranges (thesis 5.1's plotting;
    /// 0 = every point). Runs store one point per update, so this equals
    /// [`downsample`]. SQLite does the bucketing: a long curve never crosses
    /// into Rust point by point. With `max_total` over all runs, each run
    /// gets at most its equal share of it.
    pub async fn curve(&self, id: &str, max_points: usize, max_total: usize) -> Result<Vec<(usize, Vec<CurvePoint>)>> {
        let exp = self.get_experiment(id).await?;
        let share = (max_total / exp.runs_total.max(1) as usize).max(1);
        let max_points = if max_points == 0 { share } else { max_points.min(share) };
        let mut out = Vec::new();
        for run in 0..exp.runs_total {
            let (first, last): (Option<i64>, Option<i64>) = sqlx::query_as(
                "SELECT MIN(update_index), MAX(update_index) FROM curve_points WHERE experiment_id = $1 AND run_index = $2",
            )
            .bind(id)
            .bind(run)
            .fetch_one(&self.reader)
            .await
            .db("SELECT curve span")?;
            let (Some(first), Some(last)) = (first, last) else {
                out.push((run as usize, Vec::new()));
                continue;
            };
            let span = last - first + 1;
            let bucket = if max_points == 0 { 1 } else { (span + max_points as i64 - 1) / max_points as i64 };
            let rows = sqlx::query(
                "SELECT MAX(update_index), AVG(mean_steps), AVG(mean_reward), AVG(gradient_norm_sq), \
                        MAX(steps_during_learning), AVG(step_size) \
                 FROM curve_points WHERE experiment_id = $1 AND run_index = $2 \
                 GROUP BY (update_index - $3) / $4 ORDER BY 1",
            )
            .bind(id)
            .bind(run)
            .bind(first)
            .bind(bucket.max(1))
            .fetch_all(&self.reader)
            .await
            .db("SELECT curve points")?;
            // NULL: a value that was not finite, served as JSON null.
            let value = |r: &sqlx::any::AnyRow, i: usize| -> Result<f64> {
                Ok(r.try_get::<Option<f64>, _>(i)?.unwrap_or(f64::NAN))
            };
            let mut points = Vec::with_capacity(rows.len());
            for r in rows {
                points.push(CurvePoint {
                    update: r.try_get::<i64, _>(0)? as u64,
                    mean_steps: value(&r, 1)?,
                    mean_reward: value(&r, 2)?,
                    gradient_norm_sq: value(&r, 3)?,
                    steps_during_learning: r.try_get::<i64, _>(4)? as u64,
                    step_size: value(&r, 5)?,
                });
            }
            out.push((run as usize, points));
        }
        Ok(out)
    }

    pub async fn evaluation(&self, id: &str) -> Result<serde_json::Value> {
        let exp = self.get_experiment(id).await?;
        let json: Option<String> = sqlx::query_scalar("SELECT evaluation_json FROM experiments WHERE id = $1")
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

    /// The checkpoints kept for an experiment's runs, newest first per run.
    pub async fn checkpoints(&self, id: &str) -> Result<Vec<CheckpointInfo>> {
        let rows = sqlx::query(
            "SELECT run_index, updates, sha256, is_final, created_at FROM checkpoints \
             WHERE experiment_id = $1 ORDER BY run_index, updates DESC",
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

    pub async fn checkpoint_count(&self, id: &str) -> Result<i64> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM checkpoints WHERE experiment_id = $1")
            .bind(id)
            .fetch_one(&self.reader)
            .await?)
    }
}

async fn finish_experiment(c: &mut AnyConnection, claim: &Claim, optima: experiment::Optima) -> Result<Published> {
    let exp = &claim.experiment;
    let rows = sqlx::query("SELECT outcome_json, theta FROM runs WHERE experiment_id = $1 ORDER BY run_index")
        .bind(&claim.experiment_id)
        .fetch_all(&mut *c)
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
    let channel: String = sqlx::query_scalar("SELECT policy_channel FROM experiments WHERE id = $1")
        .bind(&claim.experiment_id)
        .fetch_one(&mut *c)
        .await?;
    let version: i64 = sqlx::query_scalar("SELECT COALESCE(MAX(version), 0) + 1 FROM policies WHERE channel = $1")
        .bind(&channel)
        .fetch_one(&mut *c)
        .await?;
    let spec_json = serde_json::to_string(exp).map_err(internal)?;
    let row = PolicyRow {
        channel: channel.clone(),
        version,
        experiment_id: claim.experiment_id.clone(),
        run_index: best.index as i64,
        theta: best.theta.clone(),
        sha256: best.parameters_sha256.clone(),
        experiment: exp.clone(),
        spec_json,
        created_at: now.clone(),
        signature: None,
        key_id: None,
    };
    let (signature, key_id) = sign_row(c, &row).await?;
    sqlx::query(
        "INSERT INTO policies (channel, version, experiment_id, run_index, theta, sha256, spec_json, created_at, \
         signature, key_id, eval_mean_steps) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)",
    )
    .bind(&row.channel)
    .bind(version)
    .bind(&row.experiment_id)
    .bind(row.run_index)
    .bind(theta_bytes(&row.theta))
    .bind(&row.sha256)
    .bind(&row.spec_json)
    .bind(&now)
    .bind(signature)
    .bind(key_id)
    .bind(best.mean_steps)
    .execute(&mut *c)
    .await
    .db("INSERT INTO policies")?;
    let promoted = promote_on_publish(c, &channel, version, exp, best.mean_steps).await?;
    sqlx::query("UPDATE experiments SET state = 'succeeded', summary_json = $1, evaluation_json = $2, updated_at = $3 WHERE id = $4")
        .bind(serde_json::to_string(&summary).map_err(internal)?)
        .bind(evaluation.to_string())
        .bind(&now)
        .bind(&claim.experiment_id)
        .execute(&mut *c)
        .await?;
    Ok(Published { channel, version, promoted })
}
