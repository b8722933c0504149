//! Published policy versions: lookup by channel, version or experiment.

use sqlx::Row;

use super::{PolicyRow, PolicyVersion, Store, parse_experiment, theta_from};
use crate::service::error::{Result, ServiceError};

impl Store {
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
}
