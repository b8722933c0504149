//! Channels: the publish rule, the current (promoted) and pinned versions,
//! and the audit trail of every change to what a channel serves.
//!
//! Rule `if_better`: a new version becomes current only when its evaluated
//! mean steps to cover the map (the published run's `mean_steps`, sampled
//! episodes from random starts) is strictly lower than the current
//! version's, both evaluated on the same map (identical cells) with the same
//! team size. Otherwise it is stored and held: `channel@N` still reaches it.

use serde::Serialize;
use serde_json::{Value, json};
use sqlx::AnyConnection;
use sqlx::Row;
use sqlx::any::AnyRow;

use super::{Db, Store, parse_experiment};
use crate::engine::spec::Experiment;
use crate::service::clock::now_rfc3339;
use crate::service::error::{Result, ServiceError};

/// How a channel takes new versions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// Every new version becomes current.
    Always,
    /// Only a version that beats the current one (see the module docs).
    IfBetter,
}

impl Rule {
    pub fn as_str(self) -> &'static str {
        match self {
            Rule::Always => "always",
            Rule::IfBetter => "if_better",
        }
    }

    pub fn parse(s: &str) -> Option<Rule> {
        [Rule::Always, Rule::IfBetter].into_iter().find(|r| r.as_str() == s)
    }
}

/// A channel and what it serves.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct ChannelRow {
    pub channel: String,
    pub rule: Rule,
    /// The promoted version (None until one is).
    pub current_version: Option<i64>,
    pub pinned_version: Option<i64>,
    /// The newest stored version, promoted or not.
    pub newest_version: Option<i64>,
    /// What the channel name resolves to: the pin, else the current version.
    pub serving_version: Option<i64>,
    pub updated_at: String,
}

/// One audit row.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct AuditEntry {
    pub id: i64,
    pub at: String,
    pub actor: String,
    pub action: String,
    pub channel: Option<String>,
    #[schema(value_type = Object)]
    pub details: Value,
}

/// Appends an audit row inside the caller's transaction.
pub(super) async fn audit(
    c: &mut AnyConnection,
    actor: &str,
    action: &str,
    channel: Option<&str>,
    details: &Value,
) -> Result<()> {
    sqlx::query("INSERT INTO audit (at, actor, action, channel, details_json) VALUES ($1, $2, $3, $4, $5)")
        .bind(now_rfc3339())
        .bind(actor)
        .bind(action)
        .bind(channel)
        .bind(details.to_string())
        .execute(&mut *c)
        .await
        .db("INSERT INTO audit")?;
    Ok(())
}

const CHANNEL_COLS: &str = "c.channel, c.rule, c.current_version, c.pinned_version, \
    (SELECT MAX(version) FROM policies p WHERE p.channel = c.channel), c.updated_at";

fn channel_row(r: &AnyRow) -> Result<ChannelRow> {
    let rule: String = r.try_get(1)?;
    let (current, pinned): (Option<i64>, Option<i64>) = (r.try_get(2)?, r.try_get(3)?);
    Ok(ChannelRow {
        channel: r.try_get(0)?,
        rule: Rule::parse(&rule).ok_or_else(|| super::internal(anyhow::anyhow!("bad rule {rule}")))?,
        current_version: current,
        pinned_version: pinned,
        newest_version: r.try_get(4)?,
        serving_version: pinned.or(current),
        updated_at: r.try_get(5)?,
    })
}

async fn channel_in(c: &mut AnyConnection, name: &str) -> Result<Option<ChannelRow>> {
    let row = sqlx::query(&format!("SELECT {CHANNEL_COLS} FROM channels c WHERE c.channel = $1"))
        .bind(name)
        .fetch_optional(&mut *c)
        .await
        .db("SELECT channel")?;
    row.as_ref().map(channel_row).transpose()
}

/// Creates the channel's row (rule `always`) if it has none.
async fn ensure_channel(c: &mut AnyConnection, name: &str) -> Result<()> {
    sqlx::query("INSERT INTO channels (channel, updated_at) VALUES ($1, $2) ON CONFLICT (channel) DO NOTHING")
        .bind(name)
        .bind(now_rfc3339())
        .execute(&mut *c)
        .await
        .db("INSERT INTO channels")?;
    Ok(())
}

/// Records a change of the current or pinned version (the `latest` order).
async fn set_versions(c: &mut AnyConnection, name: &str, current: Option<i64>, pinned: Option<i64>) -> Result<()> {
    sqlx::query(
        "UPDATE channels SET current_version = $1, pinned_version = $2, updated_at = $3, \
         changed_seq = (SELECT COALESCE(MAX(changed_seq), 0) + 1 FROM channels) WHERE channel = $4",
    )
    .bind(current)
    .bind(pinned)
    .bind(now_rfc3339())
    .bind(name)
    .execute(&mut *c)
    .await
    .db("UPDATE channels (versions)")?;
    Ok(())
}

/// Whether a newly stored version becomes current under the channel's rule;
/// writes the promotion or the hold to the audit trail. Inside the publishing
/// transaction.
pub(super) async fn promote_on_publish(
    c: &mut AnyConnection,
    name: &str,
    version: i64,
    exp: &Experiment,
    mean_steps: f64,
) -> Result<bool> {
    ensure_channel(c, name).await?;
    let ch = channel_in(c, name).await?.ok_or_else(|| super::internal(anyhow::anyhow!("channel vanished")))?;
    let (promote, reason, current_steps) = match (ch.rule, ch.current_version) {
        (Rule::Always, _) => (true, "rule always".to_string(), None),
        (Rule::IfBetter, None) => (true, "first version of the channel".to_string(), None),
        (Rule::IfBetter, Some(cur)) => {
            let row =
                sqlx::query("SELECT spec_json, eval_mean_steps FROM policies WHERE channel = $1 AND version = $2")
                    .bind(name)
                    .bind(cur)
                    .fetch_one(&mut *c)
                    .await
                    .db("SELECT current policy")?;
            let (spec, steps): (String, Option<f64>) = (row.try_get(0)?, row.try_get(1)?);
            let other = parse_experiment(&spec)?;
            if other.agents != exp.agents || other.map().rows() != exp.map().rows() {
                (false, format!("not comparable with version {cur}: another map or team size"), steps)
            } else {
                match steps {
                    Some(s) if mean_steps < s => {
                        (true, format!("mean steps {mean_steps} beat version {cur}'s {s}"), steps)
                    }
                    Some(s) => (false, format!("mean steps {mean_steps} do not beat version {cur}'s {s}"), steps),
                    None => (false, format!("version {cur} has no stored evaluation to compare with"), None),
                }
            }
        }
    };
    if promote {
        set_versions(c, name, Some(version), ch.pinned_version).await?;
    }
    let details = json!({
        "version": version, "previous_current": ch.current_version, "rule": ch.rule.as_str(),
        "mean_steps": mean_steps, "current_mean_steps": current_steps, "reason": reason,
        "pinned_version": ch.pinned_version,
    });
    audit(c, "system", if promote { "promote" } else { "hold" }, Some(name), &details).await?;
    Ok(promote)
}

impl Store {
    pub async fn channel(&self, name: &str) -> Result<ChannelRow> {
        let row = sqlx::query(&format!("SELECT {CHANNEL_COLS} FROM channels c WHERE c.channel = $1"))
            .bind(name)
            .fetch_optional(&self.reader)
            .await
            .db("SELECT channel")?
            .ok_or_else(|| ServiceError::NotFound { what: "policy channel", id: name.to_string() })?;
        channel_row(&row)
    }

    pub async fn channels(&self) -> Result<Vec<ChannelRow>> {
        let rows = sqlx::query(&format!("SELECT {CHANNEL_COLS} FROM channels c ORDER BY c.channel LIMIT 1000"))
            .fetch_all(&self.reader)
            .await
            .db("SELECT channels")?;
        rows.iter().map(channel_row).collect()
    }

    /// Sets a channel's rule (creating the channel if it has no version yet).
    pub async fn set_rule(&self, actor: &str, name: &str, rule: Rule) -> Result<ChannelRow> {
        self.write("set publish rule", async |c| {
            ensure_channel(c, name).await?;
            let before = channel_in(c, name).await?.map(|ch| ch.rule);
            sqlx::query("UPDATE channels SET rule = $1, updated_at = $2 WHERE channel = $3")
                .bind(rule.as_str())
                .bind(now_rfc3339())
                .bind(name)
                .execute(&mut *c)
                .await
                .db("UPDATE channels (rule)")?;
            let details = json!({ "rule": rule.as_str(), "previous_rule": before.map(Rule::as_str) });
            audit(c, actor, "rule", Some(name), &details).await?;
            channel_in(c, name).await?.ok_or_else(|| super::internal(anyhow::anyhow!("channel vanished")))
        })
        .await
    }

    /// Pins `version` (which must exist) until unpinned.
    pub async fn pin(&self, actor: &str, name: &str, version: i64) -> Result<ChannelRow> {
        self.write("pin policy", async |c| {
            let ch = channel_in(c, name)
                .await?
                .ok_or_else(|| ServiceError::NotFound { what: "policy channel", id: name.to_string() })?;
            let exists: Option<i64> =
                sqlx::query_scalar("SELECT version FROM policies WHERE channel = $1 AND version = $2")
                    .bind(name)
                    .bind(version)
                    .fetch_optional(&mut *c)
                    .await
                    .db("SELECT policy version")?;
            if exists.is_none() {
                return Err(ServiceError::invalid(
                    "version",
                    format!(
                        "version: channel {name} has no version {version} (versions 1 to {})",
                        ch.newest_version.unwrap_or(0)
                    ),
                ));
            }
            set_versions(c, name, ch.current_version, Some(version)).await?;
            let details =
                json!({ "version": version, "previous_pin": ch.pinned_version, "current_version": ch.current_version });
            audit(c, actor, "pin", Some(name), &details).await?;
            channel_in(c, name).await?.ok_or_else(|| super::internal(anyhow::anyhow!("channel vanished")))
        })
        .await
    }

    /// Removes the pin: the channel serves its current version again.
    pub async fn unpin(&self, actor: &str, name: &str) -> Result<ChannelRow> {
        self.write("unpin policy", async |c| {
            let ch = channel_in(c, name)
                .await?
                .ok_or_else(|| ServiceError::NotFound { what: "policy channel", id: name.to_string() })?;
            set_versions(c, name, ch.current_version, None).await?;
            let details = json!({ "previous_pin": ch.pinned_version, "current_version": ch.current_version });
            audit(c, actor, "unpin", Some(name), &details).await?;
            channel_in(c, name).await?.ok_or_else(|| super::internal(anyhow::anyhow!("channel vanished")))
        })
        .await
    }

    /// Versions promoted on `channel` after audit row `after_id`, oldest
    /// first, with their audit ids; and the newest audit id of the channel.
    pub async fn promotions_since(&self, channel: &str, after_id: i64) -> Result<(Vec<(i64, i64)>, i64)> {
        let rows = sqlx::query(
            "SELECT id, action, details_json FROM audit WHERE channel = $1 AND id > $2 ORDER BY id LIMIT 1000",
        )
        .bind(channel)
        .bind(after_id)
        .fetch_all(&self.reader)
        .await
        .db("SELECT audit (promotions)")?;
        let mut out = Vec::new();
        let mut newest = after_id;
        for r in rows {
            let (id, action, details): (i64, String, String) = (r.try_get(0)?, r.try_get(1)?, r.try_get(2)?);
            newest = newest.max(id);
            if action == "promote" {
                let details: Value = serde_json::from_str(&details).map_err(super::internal)?;
                if let Some(version) = details["version"].as_i64() {
                    out.push((id, version));
                }
            }
        }
        Ok((out, newest))
    }

    /// The newest audit id of `channel` (0 if none).
    pub async fn last_audit_id(&self, channel: &str) -> Result<i64> {
        sqlx::query_scalar("SELECT COALESCE(MAX(id), 0) FROM audit WHERE channel = $1")
            .bind(channel)
            .fetch_one(&self.reader)
            .await
            .db("SELECT audit (newest)")
    }

    /// Audit rows, newest first; `channel` filters, `before_id` pages.
    pub async fn audit_entries(
        &self,
        channel: Option<&str>,
        limit: i64,
        before_id: Option<i64>,
    ) -> Result<Vec<AuditEntry>> {
        let rows = sqlx::query(
            "SELECT id, at, actor, action, channel, details_json FROM audit \
             WHERE ($1 IS NULL OR channel = $1) AND ($2 IS NULL OR id < $2) ORDER BY id DESC LIMIT $3",
        )
        .bind(channel)
        .bind(before_id)
        .bind(limit)
        .fetch_all(&self.reader)
        .await
        .db("SELECT audit")?;
        rows.iter()
            .map(|r| {
                let details: String = r.try_get(5)?;
                Ok(AuditEntry {
                    id: r.try_get(0)?,
                    at: r.try_get(1)?,
                    actor: r.try_get(2)?,
                    action: r.try_get(3)?,
                    channel: r.try_get(4)?,
                    details: serde_json::from_str(&details).map_err(super::internal)?,
                })
            })
            .collect()
    }
}
