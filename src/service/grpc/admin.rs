//! Proto conversions of the channel administration and key messages.

use super::pb;
use crate::service::store::{AuditEntry, ChannelRow, KeyInfo};

fn version(v: Option<i64>) -> u64 {
    v.map_or(0, |v| v as u64)
}

pub fn channel_pb(c: &ChannelRow) -> pb::Channel {
    pb::Channel {
        channel: c.channel.clone(),
        rule: c.rule.as_str().into(),
        current_version: version(c.current_version),
        pinned_version: version(c.pinned_version),
        newest_version: version(c.newest_version),
        serving_version: version(c.serving_version),
        updated_at: c.updated_at.clone(),
    }
}

pub fn key_pb(k: &KeyInfo) -> pb::SigningKey {
    pb::SigningKey {
        key_id: k.key_id.clone(),
        public_key: k.public_key.clone(),
        algorithm: k.algorithm.into(),
        created_at: k.created_at.clone(),
        current: k.current,
    }
}

pub fn audit_pb(a: &AuditEntry) -> pb::AuditEntry {
    pb::AuditEntry {
        id: a.id,
        at: a.at.clone(),
        actor: a.actor.clone(),
        action: a.action.clone(),
        channel: a.channel.clone().unwrap_or_default(),
        details_json: a.details.to_string(),
    }
}
