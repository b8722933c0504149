//! The core both transports call: submissions, reads, cancellation, policy
//! lookup and Act. REST (`http`) and gRPC (`grpc`) only translate.
//!
//! [`submit`]: submissions and the queue's other writes; [`serving`]:
//! policy lookup and Act; [`reads`]: what the transports read;
//! [`settings`]: the node's configuration.

mod reads;
mod serving;
mod settings;
mod submit;

pub use settings::{JobSettings, NetSettings, NodeRole};
pub(crate) use submit::{next_page_token, page};

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{Notify, broadcast};

use super::access::Access;
use super::act::SensorCache;
pub use super::act::{ActInput, ActOutput, LoadedPolicy};
use super::auth::Identity;
use super::conn::ConnCounters;
use super::error::{Result, ServiceError};
use super::fanout::Announcement;
use super::metrics::Metrics;
use super::store::Store;
use crate::engine::train::CurvePoint;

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
    resolved: Mutex<HashMap<ResolveKey, (std::time::Instant, Resolved)>>,
    /// Counts the forgettings of `resolved`: a resolution read before one
    /// must not be remembered after it.
    resolved_generation: std::sync::atomic::AtomicU64,
    /// Exact single-agent optima by map rows, for the dashboard's curves.
    /// One cell per map: viewers asking for the same map wait for one
    /// solve instead of starting their own.
    optima: Mutex<HashMap<Vec<String>, OptimumCell>>,
    /// One exact solve at a time (a 20-target map's table is about 84 MB).
    optimum_solver: Arc<tokio::sync::Semaphore>,
    /// The bytes of request bodies held at once (`--max-inflight-body-mib`).
    pub bodies: crate::service::budget::BodyBudget,
    /// The same for gRPC health and reflection, which anyone may call:
    /// [`OPEN_BODY_BUDGET`] bytes of their own.
    pub open_bodies: crate::service::budget::BodyBudget,
    /// When the store last had room for new work (ms; see `admit_space`).
    space_ok_at: std::sync::atomic::AtomicI64,
    /// Replays being computed (see `dashboard::replay`).
    pub replays: Arc<tokio::sync::Semaphore>,
    /// Open long-lived streams (WatchExperiment, WatchPolicy, SSE,
    /// ActStream) by caller: the watches re-read the database every few
    /// seconds.
    streams: super::counted::PerKey<crate::service::access::Caller>,
    /// `/metrics`' last queue counts (see `App::queue_counts`).
    queue_counts: tokio::sync::Mutex<Option<(std::time::Instant, QueueCounts)>>,
}

/// (channel, experiment id, version) as asked.
type ResolveKey = (String, String, i64);

/// How long a resolved channel name is trusted without asking the store.
const RESOLVE_TTL: Duration = Duration::from_secs(1);
/// Bounds of the two policy caches (entries), so no client can grow them.
const MAX_RESOLVED: usize = 1024;
const MAX_LOADED: usize = 64;

pub const MAX_BODY_BYTES: usize = 1 << 20;
/// The body or message limit of what anyone may call without a token (the
/// login form, gRPC health and reflection): a token and a path, a service
/// or symbol name. Small, because nothing has checked the caller yet.
pub const MAX_OPEN_BODY_BYTES: usize = 4 << 10;
/// What health and reflection messages may hold at once, over all callers
/// (a quarter per address): thousands of probes' worth.
pub const OPEN_BODY_BUDGET: usize = 16 << 20;
/// Experiments by state, and the queued runs.
type QueueCounts = (Vec<(super::store::State, i64)>, i64);

/// A resolution: the policy, or what was not found (`ServiceError::NotFound`).
type Resolved = std::result::Result<Arc<LoadedPolicy>, (&'static str, String)>;

/// A map's exact single-agent optimum, once solved (None: beyond the solver).
type OptimumCell = Arc<tokio::sync::OnceCell<Option<f64>>>;

/// One open watch stream, counted against its caller until dropped.
pub type StreamSlot = super::counted::Slot<crate::service::access::Caller>;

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
        let bodies = crate::service::budget::BodyBudget::new(net.max_inflight_body_bytes);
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
            resolved_generation: std::sync::atomic::AtomicU64::new(0),
            optima: Mutex::new(HashMap::new()),
            optimum_solver: Arc::new(tokio::sync::Semaphore::new(1)),
            space_ok_at: std::sync::atomic::AtomicI64::new(0),
            bodies,
            open_bodies: crate::service::budget::BodyBudget::new(OPEN_BODY_BUDGET),
            replays: Arc::new(tokio::sync::Semaphore::new(crate::service::dashboard::MAX_REPLAYS)),
            streams: Default::default(),
            queue_counts: tokio::sync::Mutex::new(None),
        })
    }

    /// The exact optimal average steps of one agent on `map`, if the exact
    /// solver can handle it; computed once per map on a blocking thread,
    /// one map at a time, then cached.
    pub async fn single_agent_optimum(&self, map: crate::engine::map::Map) -> Option<f64> {
        let cell = {
            let Ok(mut cache) = self.optima.lock() else { return None };
            let key = map.rows();
            if cache.len() >= 256 && !cache.contains_key(&key) {
                cache.clear();
            }
            cache.entry(key).or_default().clone()
        };
        if let Some(value) = cell.get() {
            return *value;
        }
        // On a task of its own: a viewer who leaves mid-solve neither stops
        // it nor frees its turn, and the next one waits for its answer.
        let solver = self.optimum_solver.clone();
        let solve = tokio::spawn(async move {
            *cell
                .get_or_init(|| async move {
                    let Ok(turn) = solver.acquire_owned().await else { return None };
                    tokio::task::spawn_blocking(move || {
                        let _turn = turn;
                        crate::engine::optimal::single_agent_average(&map).ok().map(|a| a.value())
                    })
                    .await
                    .ok()
                    .flatten()
                })
                .await
        });
        solve.await.ok().flatten()
    }

    /// Counts a long-lived stream (a watch or an ActStream) against its
    /// caller (a token; the address on an open server), or refuses it past
    /// `--max-streams-per-caller`.
    pub fn open_stream(&self, identity: &Identity, peer: Option<std::net::IpAddr>) -> Result<StreamSlot> {
        let cap = self.net.max_streams_per_caller;
        let caller = crate::service::access::caller(Some(identity), peer);
        self.streams.take(caller, cap).ok_or_else(|| ServiceError::ResourceExhausted {
            message: format!(
                "this caller has {cap} streams open (watches and ActStream), the most allowed (--max-streams-per-caller); close one first"
            ),
            retry_after_seconds: 1,
        })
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
}
