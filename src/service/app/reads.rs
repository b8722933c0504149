//! What the transports read, through `App` like everything else they do,
//! so that no REST, gRPC or dashboard handler holds the store itself.

use std::sync::atomic::Ordering;

use super::App;
use crate::engine::train::CurvePoint;
use crate::service::auth::Identity;
use crate::service::conn::Peer;
use crate::service::error::Result;
use crate::service::store::{ChannelRow, CheckpointInfo, ExperimentRow, PolicyVersion, State, SweepRow};

/// How long `/metrics` reuses its queue counts.
const QUEUE_COUNTS_TTL: std::time::Duration = std::time::Duration::from_secs(1);

/// The most points per run one curve answer carries (about 1 MB of JSON
/// per run).
pub const MAX_CURVE_POINTS: usize = 10_000;
/// The most points one curve answer carries over all its runs (about 10 MB
/// of JSON): with many runs, each gets its share.
pub const MAX_CURVE_POINTS_TOTAL: usize = 100_000;

impl App {
    pub async fn experiment(&self, id: &str) -> Result<ExperimentRow> {
        self.store.get_experiment(id).await
    }

    pub async fn sweep(&self, id: &str) -> Result<SweepRow> {
        self.store.get_sweep(id).await
    }

    /// Each run's learning curve, downsampled to at most `max_points`
    /// (0, or more than [`MAX_CURVE_POINTS`], serves that many; fewer when
    /// the runs' [`MAX_CURVE_POINTS_TOTAL`] shares are smaller): a run may
    /// hold millions of updates, and one answer must stay bounded.
    pub async fn curve(&self, id: &str, max_points: usize) -> Result<Vec<(usize, Vec<CurvePoint>)>> {
        let max_points = if max_points == 0 { MAX_CURVE_POINTS } else { max_points.min(MAX_CURVE_POINTS) };
        self.store.curve(id, max_points, MAX_CURVE_POINTS_TOTAL).await
    }

    pub async fn evaluation(&self, id: &str) -> Result<serde_json::Value> {
        self.store.evaluation(id).await
    }

    pub async fn checkpoints(&self, id: &str) -> Result<Vec<CheckpointInfo>> {
        self.store.checkpoints(id).await
    }

    /// The newest `limit` versions published to `channel`.
    pub async fn policy_versions(&self, channel: &str, limit: i64) -> Result<Vec<PolicyVersion>> {
        self.store.policy_versions(channel, limit).await
    }

    pub async fn channel(&self, name: &str) -> Result<ChannelRow> {
        self.store.channel(name).await
    }

    pub async fn channels(&self) -> Result<Vec<ChannelRow>> {
        self.store.channels().await
    }

    /// Promotions of `channel` after audit entry `after_id`, and the newest
    /// entry's id (the next cursor).
    pub async fn promotions_since(&self, channel: &str, after_id: i64) -> Result<(Vec<(i64, i64)>, i64)> {
        self.store.promotions_since(channel, after_id).await
    }

    pub async fn last_audit_id(&self, channel: &str) -> Result<i64> {
        self.store.last_audit_id(channel).await
    }

    /// Experiments by state and the queued runs, for `/metrics`: read at
    /// most once a second, one read at a time, however often it is asked
    /// (a worker node serves it without a token).
    pub async fn queue_counts(&self) -> Result<(Vec<(State, i64)>, i64)> {
        let mut last = self.queue_counts.lock().await;
        if let Some((at, counts)) = last.as_ref()
            && at.elapsed() < QUEUE_COUNTS_TTL
        {
            return Ok(counts.clone());
        }
        let counts = (self.store.counts_by_state().await?, self.store.queued_runs().await?);
        *last = Some((std::time::Instant::now(), counts.clone()));
        Ok(counts)
    }

    /// The store's last write succeeded (cheap: no I/O).
    pub fn store_writable(&self) -> bool {
        self.store.writable()
    }

    /// (transactions, submissions) of the submissions' group commit.
    pub fn submission_groups(&self) -> (u64, u64) {
        let stats = self.store.group_stats();
        (stats.groups.load(Ordering::Relaxed), stats.submissions.load(Ordering::Relaxed))
    }

    pub fn store_write_failures(&self) -> u64 {
        self.store.write_failures()
    }

    /// Writes a probe when the last one is old enough (readiness).
    pub async fn probe_store_writable(&self) -> bool {
        self.store.probe_writable().await
    }

    /// Who a bearer secret (or a client certificate) belongs to.
    pub async fn authenticate(&self, secret: Option<&str>, peer: Option<&Peer>) -> Result<Identity> {
        self.access.authenticate(&self.store, secret, peer).await
    }

    /// `identity`'s token is still valid (not revoked, not expired).
    pub async fn still_valid(&self, identity: &Identity) -> bool {
        self.access.still_valid(&self.store, identity).await
    }
}
