//! Channel administration over the shared core: publish rules, pins, the
//! audit trail and the signing keys. Every change names its actor, which the
//! audit trail records.

use super::app::{App, valid_channel};
use super::error::{Result, ServiceError, short};
use super::store::{AuditEntry, ChannelRow, KeyInfo, Rule};

fn checked_channel(name: &str) -> Result<&str> {
    if valid_channel(name) {
        Ok(name)
    } else {
        Err(ServiceError::invalid(
            "channel",
            format!(
                "channel: must be 1-100 characters of letters, digits, '-', '_' or '.', and not \"latest\" (got {:?})",
                short(name)
            ),
        ))
    }
}

/// A publish rule by name.
pub fn parse_rule(rule: &str) -> Result<Rule> {
    Rule::parse(rule).ok_or_else(|| {
        ServiceError::invalid("rule", format!("rule: must be \"always\" or \"if_better\" (got {:?})", short(rule)))
    })
}

impl App {
    /// Sets how `channel` takes new versions.
    pub async fn set_rule(&self, actor: &str, channel: &str, rule: &str) -> Result<ChannelRow> {
        let channel = checked_channel(channel)?;
        let rule = parse_rule(rule)?;
        self.store.set_rule(actor, channel, rule).await
    }

    /// Makes `channel` serve `version` until unpinned; followers of
    /// WatchPolicy receive it at once.
    pub async fn pin(&self, actor: &str, channel: &str, version: i64) -> Result<ChannelRow> {
        let channel = checked_channel(channel)?;
        if version < 1 {
            return Err(ServiceError::invalid(
                "version",
                format!("version: must be a published version number, 1 or more (got {version})"),
            ));
        }
        let row = self.store.pin(actor, channel, version).await?;
        self.on_published(row.channel.clone(), version);
        Ok(row)
    }

    /// Lets `channel` serve its current version again.
    pub async fn unpin(&self, actor: &str, channel: &str) -> Result<ChannelRow> {
        let channel = checked_channel(channel)?;
        let row = self.store.unpin(actor, channel).await?;
        self.on_published(row.channel.clone(), row.serving_version.unwrap_or(0));
        Ok(row)
    }

    pub async fn channel_info(&self, channel: &str) -> Result<ChannelRow> {
        self.store.channel(checked_channel(channel)?).await
    }

    /// Audit rows, newest first, paged by id; `channel` empty for all.
    pub async fn audit(&self, channel: &str, page_size: u32, page_token: &str) -> Result<(Vec<AuditEntry>, String)> {
        let channel = match channel {
            "" => None,
            c => Some(checked_channel(c)?),
        };
        let (limit, before) = super::app::page(page_size, 100, 1000, page_token)?;
        let rows = self.store.audit_entries(channel, limit, before).await?;
        let next = super::app::next_page_token(rows.len(), limit, rows.last().map(|r| r.id));
        Ok((rows, next))
    }

    pub async fn keys(&self) -> Result<Vec<KeyInfo>> {
        self.store.keys().await
    }
}
