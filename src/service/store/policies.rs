//! Published policy versions: lookup by channel, version or experiment.
//! A channel name alone resolves to what the channel serves (its pinned
//! version, else its current one), never simply to its newest version.

use sqlx::Row;
use sqlx::any::AnyRow;

use super::{Db, PolicyRow, PolicyVersion, Store, parse_experiment, theta_from};
use crate::engine::signing;
use crate::service::error::{Result, ServiceError};

const COLS: &str = "p.channel, p.version, p.experiment_id, p.run_index, p.theta, p.sha256, p.spec_json, p.created_at, \
                    p.signature, p.key_id";

fn policy_row(row: &AnyRow) -> Result<PolicyRow> {
    let spec_json: String = row.try_get(6)?;
    Ok(PolicyRow {
        channel: row.try_get(0)?,
        version: row.try_get(1)?,
        experiment_id: row.try_get(2)?,
        run_index: row.try_get(3)?,
        theta: theta_from(&row.try_get::<Vec<u8>, _>(4)?),
        sha256: row.try_get(5)?,
        experiment: parse_experiment(&spec_json)?,
        spec_json,
        created_at: row.try_get(7)?,
        signature: row.try_get::<Option<Vec<u8>>, _>(8)?.map(|s| signing::hex(&s)),
        key_id: row.try_get(9)?,
    })
}

impl Store {
    /// A policy by channel (version 0 = what the channel serves) or by
    /// experiment id.
    pub async fn policy(&self, channel: Option<&str>, experiment_id: Option<&str>, version: i64) -> Result<PolicyRow> {
        let row = match (channel, experiment_id) {
            (Some(ch), _) if version != 0 => {
                sqlx::query(&format!("SELECT {COLS} FROM policies p WHERE p.channel = $1 AND p.version = $2"))
                    .bind(ch)
                    .bind(version)
                    .fetch_optional(&self.reader)
                    .await
                    .db("SELECT policy version")?
            }
            (Some(ch), _) => sqlx::query(&format!(
                "SELECT {COLS} FROM policies p JOIN channels c ON c.channel = p.channel \
                 WHERE p.channel = $1 AND p.version = COALESCE(c.pinned_version, c.current_version)"
            ))
            .bind(ch)
            .fetch_optional(&self.reader)
            .await
            .db("SELECT served policy")?,
            (None, Some(id)) => sqlx::query(&format!(
                "SELECT {COLS} FROM policies p WHERE p.experiment_id = $1 ORDER BY p.version DESC LIMIT 1"
            ))
            .bind(id)
            .fetch_optional(&self.reader)
            .await
            .db("SELECT policy of experiment")?,
            (None, None) => return Err(ServiceError::invalid("channel", "give a channel name or an experiment id")),
        };
        let what = if channel.is_some() { "policy channel" } else { "policy of experiment" };
        let id = match (channel, version) {
            (Some(ch), v) if v != 0 => format!("{ch}@{v}"),
            _ => channel.or(experiment_id).unwrap_or_default().to_string(),
        };
        policy_row(&row.ok_or(ServiceError::NotFound { what, id })?)
    }

    /// What the most recently changed channel serves (alias `latest`): the
    /// channel whose current or pinned version changed last.
    pub async fn latest_policy(&self) -> Result<PolicyRow> {
        let channel: Option<String> = sqlx::query_scalar(
            "SELECT channel FROM channels WHERE COALESCE(pinned_version, current_version) IS NOT NULL \
             ORDER BY changed_seq DESC LIMIT 1",
        )
        .fetch_optional(&self.reader)
        .await
        .db("SELECT latest channel")?;
        match channel {
            Some(ch) => self.policy(Some(&ch), None, 0).await,
            None => Err(ServiceError::NotFound { what: "policy channel", id: "latest".into() }),
        }
    }

    /// A channel's newest published versions (the dashboard's history).
    pub async fn policy_versions(&self, channel: &str, limit: i64) -> Result<Vec<PolicyVersion>> {
        let rows = sqlx::query(
            "SELECT version, experiment_id, run_index, sha256, created_at, eval_mean_steps FROM policies \
             WHERE channel = $1 ORDER BY version DESC LIMIT $2",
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
                    mean_steps: r.try_get(5)?,
                })
            })
            .collect()
    }
}
