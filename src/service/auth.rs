//! Who may do what. A request carries a bearer token (REST `Authorization`
//! header or the dashboard's session cookie, gRPC `authorization`
//! metadata), or over mutual TLS a client certificate whose common name is
//! a robot token's name. [`Need`] is what a route asks for; every route of
//! both transports names one (`http::route_need`, `grpc::method_need`).

use std::fmt;

use serde::Serialize;

use super::error::{Result, ServiceError};

/// What a token may do, from least to most.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// `GetPolicy`, `WatchPolicy`, `Act` on its channels (all if none).
    Robot,
    /// Every read: experiments, curves, evaluations, policies, the
    /// dashboard, metrics.
    Viewer,
    /// A viewer that also submits, cancels, retries, and manages its
    /// channels (all if none are given).
    Operator,
    /// Everything, tokens and the audit trail included.
    Admin,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Robot => "robot",
            Role::Viewer => "viewer",
            Role::Operator => "operator",
            Role::Admin => "admin",
        }
    }

    pub fn parse(s: &str) -> Option<Role> {
        [Role::Robot, Role::Viewer, Role::Operator, Role::Admin].into_iter().find(|r| r.as_str() == s)
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A stored token, without its secret.
#[derive(Clone, Debug, Serialize)]
pub struct TokenRow {
    pub id: String,
    pub name: String,
    pub role: Role,
    pub channels: Vec<String>,
    pub created_at: String,
    pub revoked_at: Option<String>,
}

/// The caller of one request.
#[derive(Clone, Debug)]
pub struct Identity {
    /// Token id, or `open` when the server runs without authentication.
    pub id: String,
    /// What audit rows record as "who".
    pub name: String,
    pub role: Role,
    /// Channels a robot or operator is limited to; empty = all.
    pub channels: Vec<String>,
}

impl Identity {
    /// The caller of a server that runs with `--auth off` (or `auto` on
    /// loopback) and sent no token.
    pub fn open() -> Identity {
        Identity { id: "open".into(), name: "anonymous".into(), role: Role::Admin, channels: Vec::new() }
    }

    pub fn from_token(t: &TokenRow) -> Identity {
        Identity { id: t.id.clone(), name: t.name.clone(), role: t.role, channels: t.channels.clone() }
    }

    /// Who audit rows name: the token's name and id, or `anonymous`.
    pub fn actor(&self) -> String {
        if self.id == "open" { self.name.clone() } else { format!("{} ({})", self.name, self.id) }
    }

    /// Refuses what this identity's role does not allow.
    pub fn require(&self, need: Need) -> Result<()> {
        let allowed = match need {
            Need::Open => true,
            Need::Robot => true,
            Need::Read => self.role >= Role::Viewer,
            Need::Operate => self.role >= Role::Operator,
            Need::Admin => self.role == Role::Admin,
        };
        if allowed {
            return Ok(());
        }
        let what = match need {
            Need::Open | Need::Robot => "this",
            Need::Read => "reading experiments and results",
            Need::Operate => "submitting, cancelling, retrying and managing channels",
            Need::Admin => "this (admin only)",
        };
        Err(ServiceError::PermissionDenied(format!(
            "token {} has role {}; {what} needs {}",
            self.id,
            self.role,
            match need {
                Need::Open | Need::Robot | Need::Read => "viewer or above",
                Need::Operate => "operator or admin",
                Need::Admin => "admin",
            }
        )))
    }

    /// Refuses reading a channel outside a limited robot's list (other
    /// roles read everything). `latest` resolves to whichever channel changed
    /// last, so a limited robot must name its channel; `channel@N` is that
    /// channel.
    pub fn require_channel(&self, channel: &str) -> Result<()> {
        if self.role != Role::Robot {
            return Ok(());
        }
        self.within_channels(channel)
    }

    /// Refuses changing what a channel serves (publishing, pins, rules,
    /// cancels and retries of its experiments) outside a limited operator's
    /// list.
    pub fn require_channel_change(&self, channel: &str) -> Result<()> {
        if self.role == Role::Admin {
            return Ok(());
        }
        self.within_channels(channel)
    }

    /// Whether this token is limited to some channels.
    pub fn is_limited(&self) -> bool {
        self.role != Role::Admin && !self.channels.is_empty()
    }

    fn within_channels(&self, channel: &str) -> Result<()> {
        let base = channel.split_once('@').map_or(channel, |(c, _)| c);
        if self.channels.is_empty() || (base != "latest" && self.channels.iter().any(|c| c == base)) {
            return Ok(());
        }
        Err(ServiceError::PermissionDenied(format!(
            "token {} may use channels {} only (got {:?}{})",
            self.id,
            self.channels.join(", "),
            super::error::short(channel),
            if base == "latest" { "; name the channel instead of the alias" } else { "" }
        )))
    }

    /// A policy looked up by experiment id is on no named channel: only
    /// unlimited tokens may ask for it.
    pub fn require_any_channel(&self) -> Result<()> {
        if self.role != Role::Robot || self.channels.is_empty() {
            return Ok(());
        }
        Err(ServiceError::PermissionDenied(format!(
            "token {} may use channels {} only; ask for the policy by channel",
            self.id,
            self.channels.join(", ")
        )))
    }
}

/// What a route asks of its caller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Need {
    /// Health, readiness, the login page: anyone.
    Open,
    /// Policies and Act: robots (on their channels) and every other role.
    Robot,
    Read,
    Operate,
    Admin,
}

/// `--auth`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum AuthMode {
    /// Open on loopback binds, required on any other.
    Auto,
    Required,
    Off,
}

/// A new token's secret: `swp_` and 64 hex digits (256 random bits).
pub fn new_secret() -> anyhow::Result<String> {
    let mut bytes = [0u8; 32];
    getrandom::fill(&mut bytes).map_err(|e| anyhow::anyhow!("no randomness from the OS: {e}"))?;
    Ok(format!("swp_{}", bytes.iter().map(|b| format!("{b:02x}")).collect::<String>()))
}

/// The token of an `Authorization: Bearer TOKEN` value.
pub fn bearer(value: &str) -> Option<&str> {
    let (scheme, token) = value.trim().split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim()).filter(|t| !t.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn token(role: Role, channels: &[&str]) -> Identity {
        Identity {
            id: "tok_1".into(),
            name: "t".into(),
            role,
            channels: channels.iter().map(|c| c.to_string()).collect(),
        }
    }

    #[test]
    fn roles_are_ordered_by_what_they_may_do() {
        let needs = [Need::Open, Need::Robot, Need::Read, Need::Operate, Need::Admin];
        let allowed = |role| needs.iter().filter(|n| token(role, &[]).require(**n).is_ok()).count();
        assert_eq!(allowed(Role::Robot), 2);
        assert_eq!(allowed(Role::Viewer), 3);
        assert_eq!(allowed(Role::Operator), 4);
        assert_eq!(allowed(Role::Admin), 5);
        assert!(Identity::open().require(Need::Admin).is_ok());
    }

    #[test]
    fn limited_tokens_keep_to_their_channels() {
        let robot = token(Role::Robot, &["field-a"]);
        assert!(robot.require_channel("field-a").is_ok());
        assert!(robot.require_channel("field-b").is_err());
        let e = robot.require_channel("latest").expect_err("alias");
        assert!(e.to_string().contains("name the channel"), "{e}");
        assert!(robot.require_any_channel().is_err());
        assert!(robot.require_channel("field-a@3").is_ok(), "a version of its own channel");
        assert!(robot.require_channel("latest@3").is_err());
        assert!(token(Role::Robot, &[]).require_channel("anything").is_ok());
        let operator = token(Role::Operator, &["x"]);
        assert!(operator.require_channel("y").is_ok(), "operators read everything");
        assert!(operator.require_channel_change("y").is_err());
        assert!(operator.require_channel_change("x").is_ok());
    }

    #[test]
    fn bearer_values() {
        assert_eq!(bearer("Bearer abc"), Some("abc"));
        assert_eq!(bearer("bearer   abc "), Some("abc"));
        assert_eq!(bearer("Basic abc"), None);
        assert_eq!(bearer("Bearer "), None);
        assert!(new_secret().expect("random").starts_with("swp_"));
    }
}
