//! The core both transports call: submissions, reads, cancellation, policy
//! lookup and Act. REST (`http`) and gRPC (`grpc`) only translate.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::Value;
use tokio::sync::{Notify, broadcast};

use super::access::{Access, RateLimits};
pub use super::act::{ActInput, ActOutput, LoadedPolicy};
use super::act::{SensorCache, act};
use super::auth::Identity;
use super::conn::{ConnCounters, ConnLimits};
use super::error::{Result, ServiceError, short};
use super::fanout::Announcement;
use super::metrics::Metrics;
use super::store::{Admission, ExperimentRow, Idempotency, State, Store, SweepRow, sha256_hex};
use super::tls::TlsFiles;
use crate::engine::conj::CurvePoint;
use crate::engine::cost::CostLimits;
use crate::engine::policy::Policy;
use crate::engine::spec::Experiment;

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
    /// Attempts without progress before a run fails (crashes that made
    /// progress do not count).
    pub max_attempts: i64,
    /// Wall-time budget of one run over all its attempts (a spec's
    /// `max_wall_seconds` may ask for less).
    pub run_wall_budget: Duration,
    /// Queued runs beyond which submissions are refused with 429.
    pub max_queued_runs: i64,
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
            max_attempts: 3,
            run_wall_budget: Duration::from_secs(24 * 3600),
            max_queued_runs: 10_000,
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
#[derive(Clone, Debug, Default)]
pub struct NetSettings {
    pub limits: ConnLimits,
    /// TLS on both ports when set.
    pub tls: Option<TlsFiles>,
    /// Every request but health needs a token (`--auth`, resolved).
    pub auth_required: bool,
    /// Hosts the REST port answers for (`Host`, `Origin`); `None` = any.
    pub allowed_hosts: Option<Vec<String>>,
    pub rates: RateLimits,
}

/// Something happened to an experiment (watchers re-read it).
#[derive(Clone, Debug)]
pub struct Event {
    pub experiment_id: String,
    pub run: Option<usize>,
    pub point: Option<CurvePoint>,
}

/// Shared state of one server process.
pub struct App {
    pub store: Store,
    pub settings: JobSettings,
    pub net: NetSettings,
    /// Open and refused connections of the HTTP and the gRPC port.
    pub connections: [Arc<ConnCounters>; 2],
    /// Authentication, CSRF tokens, rate limits.
    pub access: Access,
    pub metrics: Metrics,
    /// Progress of experiments, for WatchExperiment and the SSE feed.
    pub events: broadcast::Sender<Event>,
    /// (channel, version) of every newly published policy, for WatchPolicy.
    pub published: broadcast::Sender<(String, i64)>,
    /// Wakes idle workers when work arrives.
    pub work_available: Notify,
    /// This node among the others sharing the database (logs, fan-out).
    pub node_id: String,
    /// Announcements to the other nodes (PostgreSQL only; see `fanout`).
    pub fanout: std::sync::OnceLock<tokio::sync::mpsc::Sender<super::fanout::Announcement>>,
    /// Set on SIGTERM: workers stop claiming and checkpoint what runs.
    pub shutting_down: AtomicBool,
    /// Stop flags of the runs training in this process, by experiment.
    pub running: Mutex<HashMap<String, Vec<Arc<AtomicBool>>>>,
    /// Loaded policies by (channel, version), at most `MAX_LOADED` of them.
    policies: Mutex<HashMap<(String, i64), Arc<LoadedPolicy>>>,
    /// Sensor tables for Act, bounded in bytes.
    pub sensors: SensorCache,
    /// What a (channel, experiment, version) request resolved to, and when:
    /// Act must not query the database per request. Cleared on every publish
    /// in this process; entries expire after RESOLVE_TTL in any case, and
    /// at most `MAX_RESOLVED` are kept (clients choose the keys).
    resolved: Mutex<HashMap<ResolveKey, (std::time::Instant, Arc<LoadedPolicy>)>>,
    /// Exact single-agent optima by map rows, for the dashboard's curves
    /// (Held-Karp on 8x8 takes a fraction of a second: not per page view).
    optima: Mutex<HashMap<Vec<String>, Option<f64>>>,
}

/// (channel, experiment id, version) as asked.
type ResolveKey = (String, String, i64);

/// How long a resolved channel name is trusted without asking the store.
const RESOLVE_TTL: Duration = Duration::from_secs(1);
/// Bounds of the two policy caches (entries), so no client can grow them.
const MAX_RESOLVED: usize = 1024;
const MAX_LOADED: usize = 64;

pub const MAX_BODY_BYTES: usize = 1 << 20;

/// Unique among the nodes (and among the servers one test process starts).
fn new_node_id() -> String {
    static STARTED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "host".into());
    format!("{host}-{}-{}", std::process::id(), STARTED.fetch_add(1, Ordering::Relaxed))
}

pub(crate) fn valid_channel(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 100
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && name != "latest"
}

impl App {
    pub fn new(store: Store, settings: JobSettings) -> Arc<App> {
        App::with_net(store, settings, NetSettings::default())
    }

    pub fn with_net(store: Store, settings: JobSettings, net: NetSettings) -> Arc<App> {
        let csrf_key = store.csrf_key();
        Arc::new(App {
            store,
            access: Access::new(net.auth_required, net.rates, csrf_key),
            net,
            connections: Default::default(),
            sensors: SensorCache::new(settings.sensor_cache_bytes),
            settings,
            metrics: Metrics::default(),
            events: broadcast::channel(1024).0,
            published: broadcast::channel(64).0,
            work_available: Notify::new(),
            node_id: new_node_id(),
            fanout: std::sync::OnceLock::new(),
            shutting_down: AtomicBool::new(false),
            running: Mutex::new(HashMap::new()),
            policies: Mutex::new(HashMap::new()),
            resolved: Mutex::new(HashMap::new()),
            optima: Mutex::new(HashMap::new()),
        })
    }

    /// The exact optimal average steps of one agent on `map`, if the exact
    /// solver can handle it; computed on a blocking thread, then cached.
    pub async fn single_agent_optimum(&self, map: crate::engine::map::Map) -> Option<f64> {
        let key = map.rows();
        if let Some(v) = self.optima.lock().ok().and_then(|c| c.get(&key).copied()) {
            return v;
        }
        let value = tokio::task::spawn_blocking(move || {
            crate::engine::optimal::single_agent_average(&map).ok().map(|a| a.value())
        })
        .await
        .ok()
        .flatten();
        if let Ok(mut cache) = self.optima.lock() {
            if cache.len() >= 256 {
                cache.clear();
            }
            cache.insert(key, value);
        }
        value
    }

    pub fn notify(&self, experiment_id: &str, run: Option<usize>, point: Option<CurvePoint>) {
        let _ = self.events.send(Event { experiment_id: experiment_id.to_string(), run, point });
        self.announce(Announcement::Progress { experiment: experiment_id.to_string(), run });
    }

    /// Runs were queued: wake the idle workers here and on other nodes.
    pub fn work_queued(&self) {
        self.work_available.notify_waiters();
        self.announce(Announcement::Work);
    }

    /// Tells the other nodes (a no-op on SQLite). Never waits: when the
    /// queue is full the hint is dropped, and the others notice by polling.
    fn announce(&self, what: Announcement) {
        if let Some(tx) = self.fanout.get() {
            let _ = tx.try_send(what);
        }
    }

    /// Another node announced a change: act as if it had happened here.
    pub fn on_remote(&self, what: Announcement) {
        match what {
            Announcement::Progress { experiment, run } => {
                let _ = self.events.send(Event { experiment_id: experiment, run, point: None });
            }
            Announcement::Published { channel, version } => self.forget_resolutions(channel, version),
            Announcement::Work => self.work_available.notify_waiters(),
            Announcement::Cancelled { experiment } => {
                if let Ok(running) = self.running.lock()
                    && let Some(flags) = running.get(&experiment)
                {
                    flags.iter().for_each(|f| f.store(true, Ordering::Relaxed));
                }
            }
        }
    }

    /// Refuses an experiment whose worst case exceeds the server's limits.
    fn admit_cost(&self, experiment: &Experiment) -> Result<()> {
        let cost = experiment.cost(self.settings.checkpoints_kept.max(0) as u64);
        Ok(self.settings.cost_limits.check(&cost)?)
    }

    fn admission(&self) -> Admission {
        Admission { max_queued_runs: self.settings.max_queued_runs }
    }

    /// Validates a submission body (the engine spec plus `policy_channel`
    /// and `priority`) and commits it before answering. A retry with the
    /// same `idempotency_key` and body returns the first submission's
    /// experiment (`false`: nothing new was created).
    pub async fn submit(
        &self,
        identity: &Identity,
        body: &str,
        idempotency_key: Option<&str>,
    ) -> Result<(ExperimentRow, bool)> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ServiceError::Unavailable);
        }
        let key = checked_idempotency_key(idempotency_key)?;
        let request_sha256 = sha256_hex(body.as_bytes());
        let mut doc: Value = match serde_json::from_str(body) {
            Ok(v) => v,
            Err(e) => return Err(ServiceError::invalid("", format!("the body is not valid JSON: {e}"))),
        };
        let Some(obj) = doc.as_object_mut() else {
            return Err(ServiceError::invalid("", "the body must be a JSON object such as {\"map\": \"thesis-6x6\"}"));
        };
        let channel = match obj.remove("policy_channel") {
            None | Some(Value::Null) => None,
            Some(Value::String(s)) if valid_channel(&s) => Some(s),
            Some(other) => {
                return Err(ServiceError::invalid(
                    "policy_channel",
                    format!(
                        "policy_channel: must be 1-100 characters of letters, digits, '-', '_' or '.', and not \"latest\" (got {other})"
                    ),
                ));
            }
        };
        let priority = match obj.remove("priority") {
            None | Some(Value::Null) => 0,
            Some(Value::Number(n)) if n.as_i64().is_some_and(|p| (-1000..=1000).contains(&p)) => {
                n.as_i64().unwrap_or(0)
            }
            Some(other) => {
                return Err(ServiceError::invalid(
                    "priority",
                    format!("priority: must be an integer between -1000 and 1000 (got {other})"),
                ));
            }
        };
        if obj.contains_key("sweep") {
            return Err(ServiceError::invalid(
                "sweep",
                "sweep: a spec with a sweep becomes several experiments; submit it to POST /v1/sweeps (gRPC CreateSweep)",
            ));
        }
        match &channel {
            Some(channel) => identity.require_channel_change(channel)?,
            None if identity.is_limited() => {
                return Err(ServiceError::PermissionDenied(format!(
                    "token {} may publish to channels {} only: give one as policy_channel",
                    identity.id,
                    identity.channels.join(", ")
                )));
            }
            None => {}
        }
        let experiment = Experiment::from_json(&doc.to_string())?;
        self.admit_cost(&experiment)?;
        let idempotency = key.map(|key| Idempotency { key, request_sha256: &request_sha256 });
        let (row, created) = self
            .store
            .create_experiment(&experiment, channel.as_deref(), priority, idempotency, self.admission())
            .await?;
        if created {
            self.metrics.submissions.fetch_add(1, Ordering::Relaxed);
            self.work_queued();
            self.notify(&row.id, None, None);
        }
        Ok((row, created))
    }

    /// Validates a sweep (every child) and commits it with all its children
    /// (idempotent like [`App::submit`]).
    pub async fn submit_sweep(
        &self,
        identity: &Identity,
        body: &str,
        idempotency_key: Option<&str>,
    ) -> Result<(SweepRow, bool)> {
        // Every child publishes to a channel of its own.
        if identity.is_limited() {
            return Err(ServiceError::PermissionDenied(format!(
                "token {} may publish to channels {} only; a sweep's experiments each publish to their own",
                identity.id,
                identity.channels.join(", ")
            )));
        }
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ServiceError::Unavailable);
        }
        let key = checked_idempotency_key(idempotency_key)?;
        let request_sha256 = sha256_hex(body.as_bytes());
        let doc: Value = serde_json::from_str(body)
            .map_err(|e| ServiceError::invalid("", format!("the body is not valid JSON: {e}")))?;
        if !doc.is_object() {
            return Err(ServiceError::invalid("", "the body must be a JSON object with a \"sweep\" field"));
        }
        for field in ["policy_channel", "priority"] {
            if doc.get(field).is_some() {
                return Err(ServiceError::invalid(
                    field,
                    format!("{field}: not available for sweeps (each child publishes to its own channel)"),
                ));
            }
        }
        let children = crate::engine::sweep::expand(&doc)?.ok_or_else(|| {
            ServiceError::invalid("sweep", "sweep: is required here, e.g. {\"grid\": {\"beta\": [0.9, 0.95]}}")
        })?;
        let experiments: Vec<Experiment> = children.into_iter().map(|c| c.experiment).collect();
        for (i, e) in experiments.iter().enumerate() {
            self.admit_cost(e).map_err(|err| match err {
                ServiceError::InvalidArgument { field, message } => {
                    ServiceError::InvalidArgument { field, message: format!("sweep child {i}: {message}") }
                }
                other => other,
            })?;
        }
        let name = doc.get("name").and_then(Value::as_str);
        let idempotency = key.map(|key| Idempotency { key, request_sha256: &request_sha256 });
        let (row, created) =
            self.store.create_sweep(name, &doc.to_string(), &experiments, idempotency, self.admission()).await?;
        if created {
            self.metrics.submissions.fetch_add(row.experiments.len() as u64, Ordering::Relaxed);
            self.work_queued();
            for e in &row.experiments {
                self.notify(&e.id, None, None);
            }
        }
        Ok((row, created))
    }

    pub async fn list(&self, state: &str, page_size: u32, page_token: &str) -> Result<(Vec<ExperimentRow>, String)> {
        let state = match state {
            "" => None,
            s => Some(State::parse(s).ok_or_else(|| {
                ServiceError::invalid(
                    "state",
                    format!("state: must be one of queued, running, succeeded, failed, cancelled (got {:?})", short(s)),
                )
            })?),
        };
        let (limit, before) = page(page_size, 50, 500, page_token)?;
        let rows = self.store.list_experiments(state, limit, before).await?;
        let next = next_page_token(rows.len(), limit, rows.last().map(|r| r.seq));
        Ok((rows, next))
    }

    /// Refuses a limited token an experiment that publishes elsewhere.
    async fn require_experiment_channel(&self, identity: &Identity, id: &str) -> Result<()> {
        if identity.is_limited() {
            identity.require_channel_change(&self.store.get_experiment(id).await?.policy_channel)?;
        }
        Ok(())
    }

    pub async fn cancel(&self, identity: &Identity, id: &str) -> Result<ExperimentRow> {
        self.require_experiment_channel(identity, id).await?;
        let row = self.store.cancel(id).await?;
        if let Ok(running) = self.running.lock()
            && let Some(flags) = running.get(id)
        {
            flags.iter().for_each(|f| f.store(true, Ordering::Relaxed));
        }
        self.announce(Announcement::Cancelled { experiment: id.to_string() });
        self.notify(id, None, None);
        Ok(row)
    }

    /// Queues a failed or cancelled experiment again; its runs resume from
    /// their checkpoints.
    pub async fn retry(&self, identity: &Identity, id: &str) -> Result<ExperimentRow> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ServiceError::Unavailable);
        }
        self.require_experiment_channel(identity, id).await?;
        let row = self.store.retry(id).await?;
        self.work_queued();
        self.notify(id, None, None);
        Ok(row)
    }

    /// Resolves `channel` ("name": what it serves, its pinned version, else
    /// its current one; "name@7"; or "latest": what the channel changed last
    /// serves) to a loaded policy.
    pub async fn policy(&self, channel: &str, experiment_id: &str, version: i64) -> Result<Arc<LoadedPolicy>> {
        let key = (channel.to_string(), experiment_id.to_string(), version);
        if let Some((at, p)) = self.resolved.lock().ok().and_then(|m| m.get(&key).cloned())
            && at.elapsed() < RESOLVE_TTL
        {
            return Ok(p);
        }
        let loaded = self.resolve_policy(channel, experiment_id, version).await?;
        if let Ok(mut m) = self.resolved.lock() {
            if m.len() >= MAX_RESOLVED {
                m.clear();
            }
            m.insert(key, (std::time::Instant::now(), loaded.clone()));
        }
        Ok(loaded)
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

    fn forget_resolutions(&self, channel: String, version: i64) {
        if let Ok(mut m) = self.resolved.lock() {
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

/// An idempotency key as given (header or gRPC `request_id`), checked.
fn checked_idempotency_key(key: Option<&str>) -> Result<Option<&str>> {
    match key {
        None | Some("") => Ok(None),
        Some(k) if k.len() <= 200 && k.bytes().all(|b| b.is_ascii_graphic()) => Ok(Some(k)),
        Some(k) => Err(ServiceError::invalid(
            "Idempotency-Key",
            format!("Idempotency-Key: must be 1-200 printable ASCII characters (got {:?})", short(k)),
        )),
    }
}

/// A page request: (rows, before key) from `page_size` (0 = `default`,
/// capped at `max`) and a token this server issued.
pub(crate) fn page(page_size: u32, default: u32, max: u32, page_token: &str) -> Result<(i64, Option<i64>)> {
    let limit = match page_size {
        0 => default,
        n => n.min(max),
    } as i64;
    let before = match page_token {
        "" => None,
        t => Some(t.parse::<i64>().map_err(|_| {
            ServiceError::invalid(
                "page_token",
                format!("page_token: not a token this server issued (got {:?})", short(t)),
            )
        })?),
    };
    Ok((limit, before))
}

/// The token of the next page: the last row's key when the page is full.
pub(crate) fn next_page_token(rows: usize, limit: i64, last_key: Option<i64>) -> String {
    match last_key {
        Some(key) if rows as i64 == limit => key.to_string(),
        _ => String::new(),
    }
}
