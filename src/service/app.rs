//! The core both transports call: submissions, reads, cancellation, policy
//! lookup and Act. REST (`http`) and gRPC (`grpc`) only translate.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::Value;
use tokio::sync::{Notify, broadcast};

use super::error::{Result, ServiceError};
use super::metrics::Metrics;
use super::store::{ExperimentRow, PolicyRow, State, Store, SweepRow};
use crate::engine::conj::CurvePoint;
use crate::engine::env::ACTIONS;
use crate::engine::policy::{self, OUTPUTS, Policy};
use crate::engine::rng::Rng;
use crate::engine::sensor::{CLEAR_VALUE, ObserveOthers, Sensor, TARGET_VALUE};
use crate::engine::spec::Experiment;

/// Settings of the job machinery (validated at start-up by the config).
#[derive(Clone, Debug)]
pub struct JobSettings {
    pub workers: usize,
    pub lease: Duration,
    pub checkpoint_every: u64,
    pub checkpoints_kept: i64,
    pub max_attempts: i64,
}

/// Something happened to an experiment (watchers re-read it).
#[derive(Clone, Debug)]
pub struct Event {
    pub experiment_id: String,
    pub run: Option<usize>,
    pub point: Option<CurvePoint>,
}

/// A policy ready to act: parameters prepared, sensor tables per grid size.
pub struct LoadedPolicy {
    pub row: PolicyRow,
    pub net: Policy,
    sensors: Mutex<HashMap<(usize, usize, usize), Arc<Sensor>>>,
}

/// One observation and the policy's answer.
#[derive(Clone, Debug)]
pub struct ActInput {
    pub channel: String,
    pub version: i64,
    pub rows: Vec<String>,
    pub positions: Vec<(usize, usize)>,
    pub agent: usize,
    pub greedy: bool,
    pub seed: u64,
    /// The asking agent's previous move this episode (0 up .. 3 right);
    /// `None` at an episode's start. Read by policies that observe it.
    pub last_move: Option<u32>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct ActOutput {
    pub action: usize,
    pub action_name: &'static str,
    pub probabilities: [f64; OUTPUTS],
    pub version: i64,
    pub sha256: String,
}

/// Shared state of one server process.
pub struct App {
    pub store: Store,
    pub settings: JobSettings,
    pub metrics: Metrics,
    /// Progress of experiments, for WatchExperiment and the SSE feed.
    pub events: broadcast::Sender<Event>,
    /// (channel, version) of every newly published policy, for WatchPolicy.
    pub published: broadcast::Sender<(String, i64)>,
    /// Wakes idle workers when work arrives.
    pub work_available: Notify,
    /// Set on SIGTERM: workers stop claiming and checkpoint what runs.
    pub shutting_down: AtomicBool,
    /// Stop flags of the runs training in this process, by experiment.
    pub running: Mutex<HashMap<String, Vec<Arc<AtomicBool>>>>,
    policies: Mutex<HashMap<(String, i64), Arc<LoadedPolicy>>>,
    /// What a (channel, experiment, version) request resolved to, and when:
    /// Act must not query the database per request. Cleared on every publish
    /// in this process; entries expire after RESOLVE_TTL in any case.
    resolved: Mutex<HashMap<ResolveKey, (std::time::Instant, Arc<LoadedPolicy>)>>,
    /// Exact single-agent optima by map rows, for the dashboard's curves
    /// (Held-Karp on 8x8 takes a fraction of a second: not per page view).
    optima: Mutex<HashMap<Vec<String>, Option<f64>>>,
}

/// (channel, experiment id, version) as asked.
type ResolveKey = (String, String, i64);

/// How long a resolved channel name is trusted without asking the store.
const RESOLVE_TTL: Duration = Duration::from_secs(1);

pub const MAX_BODY_BYTES: usize = 1 << 20;

fn valid_channel(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 100
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && name != "latest"
}

impl App {
    pub fn new(store: Store, settings: JobSettings) -> Arc<App> {
        Arc::new(App {
            store,
            settings,
            metrics: Metrics::default(),
            events: broadcast::channel(1024).0,
            published: broadcast::channel(64).0,
            work_available: Notify::new(),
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
    }

    /// Validates a submission body (the engine spec plus `policy_channel`
    /// and `priority`) and commits it before answering.
    pub async fn submit(&self, body: &str) -> Result<ExperimentRow> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ServiceError::Unavailable);
        }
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
        let experiment = Experiment::from_json(&doc.to_string())?;
        let row = self.store.create_experiment(&experiment, channel.as_deref(), priority).await?;
        self.metrics.submissions.fetch_add(1, Ordering::Relaxed);
        self.work_available.notify_waiters();
        self.notify(&row.id, None, None);
        Ok(row)
    }

    /// Validates a sweep (every child) and commits it with all its children.
    pub async fn submit_sweep(&self, body: &str) -> Result<SweepRow> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ServiceError::Unavailable);
        }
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
        let name = doc.get("name").and_then(Value::as_str);
        let row = self.store.create_sweep(name, &doc.to_string(), &experiments).await?;
        self.metrics.submissions.fetch_add(row.experiments.len() as u64, Ordering::Relaxed);
        self.work_available.notify_waiters();
        for e in &row.experiments {
            self.notify(&e.id, None, None);
        }
        Ok(row)
    }

    pub async fn list(&self, state: &str, page_size: u32, page_token: &str) -> Result<(Vec<ExperimentRow>, String)> {
        let state = match state {
            "" => None,
            s => Some(State::parse(s).ok_or_else(|| {
                ServiceError::invalid(
                    "state",
                    format!("state: must be one of queued, running, succeeded, failed, cancelled (got {s:?})"),
                )
            })?),
        };
        let limit = match page_size {
            0 => 50,
            n => n.min(500),
        } as i64;
        let before = match page_token {
            "" => None,
            t => Some(t.parse::<i64>().map_err(|_| {
                ServiceError::invalid("page_token", format!("page_token: not a token this server issued (got {t:?})"))
            })?),
        };
        let rows = self.store.list_experiments(state, limit, before).await?;
        let next = if rows.len() as i64 == limit {
            rows.last().map(|r| r.seq.to_string()).unwrap_or_default()
        } else {
            String::new()
        };
        Ok((rows, next))
    }

    pub async fn cancel(&self, id: &str) -> Result<ExperimentRow> {
        let row = self.store.cancel(id).await?;
        if let Ok(running) = self.running.lock()
            && let Some(flags) = running.get(id)
        {
            flags.iter().for_each(|f| f.store(true, Ordering::Relaxed));
        }
        self.notify(id, None, None);
        Ok(row)
    }

    /// Resolves `channel` ("name", "name@7", or "latest" for the newest
    /// version of any channel) to a loaded policy.
    pub async fn policy(&self, channel: &str, experiment_id: &str, version: i64) -> Result<Arc<LoadedPolicy>> {
        let key = (channel.to_string(), experiment_id.to_string(), version);
        if let Some((at, p)) = self.resolved.lock().ok().and_then(|m| m.get(&key).cloned())
            && at.elapsed() < RESOLVE_TTL
        {
            return Ok(p);
        }
        let loaded = self.resolve_policy(channel, experiment_id, version).await?;
        if let Ok(mut m) = self.resolved.lock() {
            m.insert(key, (std::time::Instant::now(), loaded.clone()));
        }
        Ok(loaded)
    }

    /// A new version was published here: forget every resolution.
    pub fn on_published(&self, channel: String, version: i64) {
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
                            format!("channel: version after '@' must be a number or 'latest' (got {v:?})"),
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
        let loaded = Arc::new(LoadedPolicy {
            net: Policy::new(problem.shape, &row.theta),
            row,
            sensors: Mutex::new(HashMap::new()),
        });
        if let Ok(mut m) = self.policies.lock() {
            m.insert(key, loaded.clone());
        }
        Ok(loaded)
    }

    /// The policy's action for one agent's observation (pure computation).
    pub fn act_with(&self, policy: &LoadedPolicy, input: &ActInput) -> Result<ActOutput> {
        let exp = &policy.row.experiment;
        let height = input.rows.len();
        let width = input.rows.first().map_or(0, |r| r.len());
        if width == 0 || height == 0 || width > 64 || height > 64 {
            return Err(ServiceError::invalid(
                "rows",
                format!("rows: the grid must be 1x1 to 64x64 (got {width}x{height})"),
            ));
        }
        let mut values = Vec::with_capacity(width * height);
        for (y, row) in input.rows.iter().enumerate() {
            if row.len() != width {
                return Err(ServiceError::invalid(
                    "rows",
                    format!("rows: row {y} has {} cells, row 0 has {width}", row.len()),
                ));
            }
            for (x, ch) in row.chars().enumerate() {
                values.push(match ch {
                    '#' => TARGET_VALUE,
                    '.' => CLEAR_VALUE,
                    other => {
                        return Err(ServiceError::invalid(
                            "rows",
                            format!("rows: row {y}, column {x}: {other:?} is neither '#' nor '.'"),
                        ));
                    }
                });
            }
        }
        let agents = input.positions.len();
        if agents > crate::engine::spec::MAX_AGENTS {
            return Err(ServiceError::invalid(
                "positions",
                format!("positions: at most {} agents (got {agents})", crate::engine::spec::MAX_AGENTS),
            ));
        }
        if agents == 0 {
            return Err(ServiceError::invalid(
                "positions",
                "positions: give every agent's (x, y), the asking agent included",
            ));
        }
        if exp.observe_others == ObserveOthers::Relative && agents != exp.agents {
            return Err(ServiceError::invalid(
                "positions",
                format!(
                    "positions: this policy observes others by relative position and was trained for {} agents (got {agents})",
                    exp.agents
                ),
            ));
        }
        if input.agent >= agents {
            return Err(ServiceError::invalid(
                "agent",
                format!("agent: must index positions (0..{agents}, got {})", input.agent),
            ));
        }
        let last_move = match input.last_move {
            Some(u) if u as usize >= OUTPUTS => {
                return Err(ServiceError::invalid(
                    "last_move",
                    format!("last_move: must be an action index 0 (up) to 3 (right), or absent (got {u})"),
                ));
            }
            u => u.map(|u| u as usize),
        };
        let mut cells = Vec::with_capacity(agents);
        for (i, &(x, y)) in input.positions.iter().enumerate() {
            if x >= width || y >= height {
                return Err(ServiceError::invalid(
                    "positions",
                    format!("positions[{i}]: ({x}, {y}) is outside the {width}x{height} grid"),
                ));
            }
            cells.push(y * width + x);
        }
        let sensor = {
            let mut cache =
                policy.sensors.lock().map_err(|_| ServiceError::Internal(anyhow::anyhow!("sensor cache poisoned")))?;
            cache
                .entry((width, height, agents))
                .or_insert_with(|| Arc::new(exp.sensor_for_grid(width, height, agents)))
                .clone()
        };
        let mut x = vec![0.0; sensor.input_len()];
        sensor.observe(&values, &cells, input.agent, last_move, &mut x);
        let mut hidden = vec![0.0; exp.hidden];
        let mut probs = [0.0; OUTPUTS];
        policy.net.forward(&x, &mut hidden, &mut probs);
        let action =
            if input.greedy { policy::greedy(&probs) } else { policy::sample(&probs, &mut Rng::new(input.seed, 3)) };
        Ok(ActOutput {
            action,
            action_name: ACTIONS[action],
            probabilities: probs,
            version: policy.row.version,
            sha256: policy.row.sha256.clone(),
        })
    }

    pub async fn act(&self, input: &ActInput) -> Result<ActOutput> {
        let started = std::time::Instant::now();
        let policy = self.policy(&input.channel, "", input.version).await?;
        let out = self.act_with(&policy, input);
        self.metrics.observe_act(started.elapsed());
        out
    }
}
