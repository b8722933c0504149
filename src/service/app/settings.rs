//! What a node is configured to do: its role, the job machinery's settings
//! and how its ports meet the network (all validated at start-up).

use std::time::Duration;

use crate::engine::cost::CostLimits;
use crate::service::access::RateLimits;
use crate::service::conn::ConnLimits;
use crate::service::tls::TlsFiles;

/// Settings of the job machinery (validated at start-up by the config).
#[derive(Clone, Debug)]
pub struct JobSettings {
    /// What this node does (all, API only, or training only).
    pub role: NodeRole,
    pub workers: usize,
    pub lease: Duration,
    pub checkpoint_every: u64,
    pub checkpoints_kept: i64,
    /// Nice value of training threads (0 to 19): serving threads keep the
    /// default 0, so Act answers first when training saturates the cores.
    pub training_nice: i32,
    /// Training threads under SCHED_IDLE (Linux): a core goes to them only
    /// when no serving thread wants it; `training_nice` has no effect then.
    pub training_idle: bool,
    /// Attempts without progress before a run fails (crashes that made
    /// progress do not count).
    pub max_attempts: i64,
    /// Wall-time budget of one run over all its attempts (a spec's
    /// `max_wall_seconds` may ask for less).
    pub run_wall_budget: Duration,
    /// Queued runs beyond which submissions are refused with 429.
    pub max_queued_runs: i64,
    /// Room the store may take before new work is refused with 429.
    pub space: crate::service::store::SpaceLimits,
    /// Largest grid side Act accepts (its sensor table grows as side^4).
    pub act_max_side: usize,
    /// Bound on the bytes of cached sensor tables.
    pub sensor_cache_bytes: usize,
    /// What one submitted experiment may cost at most (checked at submission).
    pub cost_limits: CostLimits,
}

impl Default for JobSettings {
    fn default() -> Self {
        JobSettings {
            role: NodeRole::All,
            workers: 1,
            lease: Duration::from_secs(30),
            checkpoint_every: 100,
            checkpoints_kept: 3,
            training_nice: 19,
            training_idle: false,
            max_attempts: 3,
            run_wall_budget: Duration::from_secs(24 * 3600),
            max_queued_runs: 10_000,
            space: Default::default(),
            act_max_side: 32,
            sensor_cache_bytes: 64 << 20,
            cost_limits: CostLimits::default(),
        }
    }
}

/// What one node of a deployment does. Several nodes share one PostgreSQL;
/// a SQLite file has one `All` node.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum NodeRole {
    /// The API, the dashboard and training in one process.
    #[default]
    All,
    /// REST, gRPC and the dashboard; trains nothing.
    Api,
    /// Trains; serves only health, readiness and metrics.
    Worker,
}

impl NodeRole {
    pub fn trains(self) -> bool {
        self != NodeRole::Api
    }

    pub fn serves_api(self) -> bool {
        self != NodeRole::Worker
    }

    pub fn as_str(self) -> &'static str {
        match self {
            NodeRole::All => "all",
            NodeRole::Api => "api",
            NodeRole::Worker => "worker",
        }
    }
}

/// How the two ports talk to the network (validated at start-up).
#[derive(Clone, Debug)]
pub struct NetSettings {
    pub limits: ConnLimits,
    /// TLS on both ports when set.
    pub tls: Option<TlsFiles>,
    /// Every request but health needs a token (`--auth`, resolved).
    pub auth_required: bool,
    /// Hosts the REST port answers for (`Host`, `Origin`); `None` = any.
    pub allowed_hosts: Option<Vec<String>>,
    pub rates: RateLimits,
    /// Long-lived streams (WatchExperiment, WatchPolicy, SSE, ActStream)
    /// one caller may hold open at once.
    pub max_streams_per_caller: usize,
    /// Bytes of request bodies held at once over both ports.
    pub max_inflight_body_bytes: usize,
}

impl Default for NetSettings {
    fn default() -> Self {
        NetSettings {
            limits: ConnLimits::default(),
            tls: None,
            auth_required: false,
            allowed_hosts: None,
            rates: RateLimits::default(),
            max_streams_per_caller: 256,
            max_inflight_body_bytes: 256 << 20,
        }
    }
}
