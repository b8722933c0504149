//! Serving policies: a channel name resolved to a loaded, verified policy
//! (two bounded caches), and Act on it.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use super::{App, MAX_LOADED, MAX_RESOLVED, RESOLVE_TTL};
use crate::engine::policy::Policy;
use crate::service::act::{ActInput, ActOutput, LoadedPolicy, act};
use crate::service::error::{Result, ServiceError, short};
use crate::service::fanout::Announcement;

impl App {
    /// Resolves `channel` ("name": what it serves, its pinned version, else
    /// its current one; "name@7"; or "latest": what the channel changed last
    /// serves) to a loaded policy.
    pub async fn policy(&self, channel: &str, experiment_id: &str, version: i64) -> Result<Arc<LoadedPolicy>> {
        let key = (channel.to_string(), experiment_id.to_string(), version);
        if let Some((at, resolved)) = self.resolved.lock().ok().and_then(|m| m.get(&key).cloned())
            && at.elapsed() < RESOLVE_TTL
        {
            return resolved.map_err(|(what, id)| ServiceError::NotFound { what, id });
        }
        let generation = self.resolved_generation.load(Ordering::Acquire);
        let result = self.resolve_policy(channel, experiment_id, version).await;
        // "Not found" is remembered as long as a policy is: a robot asking
        // for a channel with nothing published must not query per request.
        // Not for an explicit version: counting up versions would fill the
        // cache with misses.
        let explicit_version = version != 0 || channel.contains('@');
        let remembered = match &result {
            Ok(loaded) => Some(Ok(loaded.clone())),
            Err(ServiceError::NotFound { what, id }) if !explicit_version => Some(Err((*what, id.clone()))),
            Err(_) => None,
        };
        if let (Some(resolved), Ok(mut m)) = (remembered, self.resolved.lock())
            && self.resolved_generation.load(Ordering::Acquire) == generation
        {
            // Misses (names anyone can make up) take at most half the room,
            // so they never keep a found policy out; a full cache forgets what
            // is past its TTL for a found one, and otherwise remembers
            // nothing new. Never everything at once: one caller's many names
            // must not make every other caller ask the store again.
            let found = resolved.is_ok();
            let room = if found { MAX_RESOLVED } else { MAX_RESOLVED / 2 };
            if m.len() >= room {
                // A miss makes room only among expired misses.
                m.retain(|_, (at, r)| at.elapsed() < RESOLVE_TTL || (!found && r.is_ok()));
            }
            if m.len() < room || m.contains_key(&key) {
                m.insert(key, (std::time::Instant::now(), resolved));
            }
        }
        result
    }

    /// Like [`App::policy`], but always asks the store: a watcher must see a
    /// change the moment it is announced, never a resolution cached before it.
    pub async fn policy_uncached(&self, channel: &str, experiment_id: &str, version: i64) -> Result<Arc<LoadedPolicy>> {
        self.resolve_policy(channel, experiment_id, version).await
    }

    /// What a channel serves changed here (a new version, a pin, an unpin):
    /// forget every resolution and tell the watchers.
    pub fn on_published(&self, channel: String, version: i64) {
        self.announce(Announcement::Published { channel: channel.clone(), version });
        self.forget_resolutions(channel, version);
    }

    pub(super) fn forget_resolutions(&self, channel: String, version: i64) {
        if let Ok(mut m) = self.resolved.lock() {
            self.resolved_generation.fetch_add(1, Ordering::AcqRel);
            m.clear();
        }
        let _ = self.published.send((channel, version));
    }

    async fn resolve_policy(&self, channel: &str, experiment_id: &str, version: i64) -> Result<Arc<LoadedPolicy>> {
        let row = if !experiment_id.is_empty() {
            self.store.policy(None, Some(experiment_id), 0).await?
        } else {
            let (name, v) = match channel.split_once('@') {
                Some((n, "latest")) => (n, 0),
                Some((n, v)) => (
                    n,
                    v.parse::<i64>().map_err(|_| {
                        ServiceError::invalid(
                            "channel",
                            format!("channel: version after '@' must be a number or 'latest' (got {:?})", short(v)),
                        )
                    })?,
                ),
                None => (channel, version),
            };
            if name.is_empty() {
                return Err(ServiceError::invalid(
                    "channel",
                    "channel: give a channel name, \"latest\", or an experiment id",
                ));
            }
            if name == "latest" {
                self.store.latest_policy().await?
            } else {
                self.store.policy(Some(name), None, v).await?
            }
        };
        let key = (row.channel.clone(), row.version);
        if let Some(p) = self.policies.lock().ok().and_then(|m| m.get(&key).cloned()) {
            return Ok(p);
        }
        let problem = row.experiment.problem();
        let loaded = Arc::new(LoadedPolicy { net: Policy::new(problem.shape, &row.theta), row });
        if let Ok(mut m) = self.policies.lock() {
            if m.len() >= MAX_LOADED {
                m.clear();
            }
            m.insert(key, loaded.clone());
        }
        Ok(loaded)
    }

    /// The policy's action for one agent's observation.
    pub async fn act_with(&self, policy: &LoadedPolicy, input: &ActInput) -> Result<ActOutput> {
        act(policy, input, &self.sensors, self.settings.act_max_side).await
    }

    pub async fn act(&self, input: &ActInput) -> Result<ActOutput> {
        let started = std::time::Instant::now();
        let policy = self.policy(&input.channel, "", input.version).await?;
        let out = self.act_with(&policy, input).await;
        self.metrics.observe_act(started.elapsed());
        out
    }
}
