//! Reads of experiments and sweeps for the API and the dashboard: one row,
//! a page, counts by state, and the curve downsampling they share.

use sqlx::Row;

use super::{Db, ExperimentRow, State, Store, SweepRow, experiment_row, internal, rows::EXPERIMENT_COLUMNS};
use crate::engine::train::CurvePoint;
use crate::service::error::{Result, ServiceError};

impl Store {
    pub async fn get_experiment(&self, id: &str) -> Result<ExperimentRow> {
        let row = sqlx::query(&format!("SELECT {EXPERIMENT_COLUMNS} FROM experiments e WHERE e.id = $1"))
            .bind(id)
            .fetch_optional(&self.reader)
            .await
            .db("SELECT experiment")?
            .ok_or_else(|| ServiceError::NotFound { what: "experiment", id: id.to_string() })?;
        experiment_row(&row)
    }

    pub async fn get_sweep(&self, id: &str) -> Result<SweepRow> {
        let row = sqlx::query("SELECT id, name, spec_json, created_at FROM sweeps WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.reader)
            .await
            .db("SELECT sweep")?
            .ok_or_else(|| ServiceError::NotFound { what: "sweep", id: id.to_string() })?;
        let spec_json: String = row.try_get(2).db("sweep row")?;
        let children = sqlx::query(&format!(
            "SELECT {EXPERIMENT_COLUMNS} FROM experiments e WHERE e.sweep_id = $1 ORDER BY e.seq"
        ))
        .bind(id)
        .fetch_all(&self.reader)
        .await
        .db("SELECT sweep children")?;
        Ok(SweepRow {
            id: row.try_get(0).db("sweep row")?,
            name: row.try_get(1).db("sweep row")?,
            spec: serde_json::from_str(&spec_json).map_err(internal)?,
            created_at: row.try_get(3).db("sweep row")?,
            experiments: children.iter().map(experiment_row).collect::<Result<_>>()?,
        })
    }

    /// Newest first; `before_seq` continues a page.
    pub async fn list_experiments(
        &self,
        state: Option<State>,
        limit: i64,
        before_seq: Option<i64>,
    ) -> Result<Vec<ExperimentRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {EXPERIMENT_COLUMNS} FROM experiments e WHERE ($1 IS NULL OR e.state = $1) AND ($2 IS NULL OR e.seq < $2) \
             ORDER BY e.seq DESC LIMIT $3"
        ))
        .bind(state.map(State::as_str))
        .bind(before_seq)
        .bind(limit)
        .fetch_all(&self.reader)
        .await
        .db("SELECT experiments")?;
        rows.iter().map(experiment_row).collect()
    }

    pub async fn counts_by_state(&self) -> Result<Vec<(State, i64)>> {
        let rows = sqlx::query("SELECT state, COUNT(*) FROM experiments GROUP BY state")
            .fetch_all(&self.reader)
            .await
            .db("SELECT counts")?;
        let mut out: Vec<(State, i64)> = State::ALL.iter().map(|s| (*s, 0)).collect();
        for r in rows {
            let (s, n): (String, i64) = (r.try_get(0).db("counts row")?, r.try_get(1).db("counts row")?);
            if let Some(slot) = out.iter_mut().find(|(st, _)| st.as_str() == s) {
                slot.1 = n;
            }
        }
        Ok(out)
    }

    pub async fn queued_runs(&self) -> Result<i64> {
        sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE state = 'queued'")
            .fetch_one(&self.reader)
            .await
            .db("SELECT queued runs")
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
