//! Act: a policy's answer to one robot's observation, and the bounded cache
//! of sensor tables it needs. Tables depend only on the grid's size and the
//! sensor's layout, so policies with the same layout share them; they are
//! built on a blocking thread, one at a time, and evicted least recently
//! used once their bytes pass the bound.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use tokio::sync::{OnceCell, Semaphore};

use super::error::{Result, ServiceError};
use super::store::PolicyRow;
use crate::engine::env::ACTIONS;
use crate::engine::policy::{self, OUTPUTS, Policy};
use crate::engine::rng::Rng;
use crate::engine::sensor::{Extras, ObserveOthers, Sensor};
use crate::engine::situation::Situation;

/// A policy ready to act: its row and its network with parameters loaded.
pub struct LoadedPolicy {
    pub row: PolicyRow,
    pub net: Policy,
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

#[derive(Clone, Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ActOutput {
    pub action: usize,
    pub action_name: &'static str,
    pub probabilities: [f64; OUTPUTS],
    pub version: i64,
    pub sha256: String,
}

/// What a sensor table depends on: layout and grid, not the policy.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct SensorKey {
    layers: Vec<usize>,
    mode: ObserveOthers,
    agents: usize,
    extras: Extras,
    width: usize,
    height: usize,
}

struct Slot {
    sensor: Arc<OnceCell<Arc<Sensor>>>,
    bytes: usize,
    last_used: u64,
}

/// Sensor tables by layout and grid, bounded in bytes.
pub struct SensorCache {
    max_bytes: usize,
    slots: Mutex<(HashMap<SensorKey, Slot>, u64)>,
    /// One table build at a time: a flood of new grid sizes takes at most
    /// one core from the robots being served.
    builds: Semaphore,
}

impl SensorCache {
    pub fn new(max_bytes: usize) -> SensorCache {
        SensorCache { max_bytes, slots: Mutex::new((HashMap::new(), 0)), builds: Semaphore::new(1) }
    }

    /// Bytes held now (tables built and cached).
    pub fn bytes(&self) -> usize {
        self.slots.lock().map(|s| s.0.values().map(|v| v.bytes).sum()).unwrap_or(0)
    }

    async fn get(&self, key: SensorKey) -> Result<Arc<Sensor>> {
        let cell = {
            let mut guard = self.slots.lock().map_err(|_| poisoned())?;
            let (slots, clock) = &mut *guard;
            *clock += 1;
            let now = *clock;
            let slot =
                slots.entry(key.clone()).or_insert_with(|| Slot { sensor: Arc::default(), bytes: 0, last_used: now });
            slot.last_used = now;
            slot.sensor.clone()
        };
        if let Some(sensor) = cell.get() {
            return Ok(sensor.clone());
        }
        let sensor = cell
            .get_or_try_init(|| async {
                let _permit = self.builds.acquire().await.map_err(|_| poisoned())?;
                let k = key.clone();
                tokio::task::spawn_blocking(move || {
                    Arc::new(Sensor::for_grid(k.width, k.height, &k.layers, k.mode, k.agents).with_extras(k.extras))
                })
                .await
                .map_err(|e| ServiceError::Internal(anyhow::anyhow!("building a sensor table: {e}")))
            })
            .await?
            .clone();
        self.account(&key, sensor.heap_bytes())?;
        Ok(sensor)
    }

    /// Books a built table's bytes and evicts the least recently used
    /// tables beyond the bound (never the one just built).
    fn account(&self, key: &SensorKey, bytes: usize) -> Result<()> {
        let mut guard = self.slots.lock().map_err(|_| poisoned())?;
        let (slots, _) = &mut *guard;
        if let Some(slot) = slots.get_mut(key) {
            slot.bytes = bytes;
        }
        let mut total: usize = slots.values().map(|s| s.bytes).sum();
        while total > self.max_bytes {
            let victim = slots
                .iter()
                .filter(|(k, s)| *k != key && s.bytes > 0)
                .min_by_key(|(_, s)| s.last_used)
                .map(|(k, _)| k.clone());
            let Some(victim) = victim else { break };
            if let Some(slot) = slots.remove(&victim) {
                total -= slot.bytes;
            }
        }
        if total > self.max_bytes {
            // A single table above the bound is used once, never kept.
            slots.remove(key);
        }
        // Slots for builds that never finished (failed, or abandoned) hold
        // no bytes; keep their number bounded too.
        if slots.len() > 4096 {
            slots.retain(|_, s| s.bytes > 0 || s.sensor.initialized());
        }
        Ok(())
    }
}

fn poisoned() -> ServiceError {
    ServiceError::Internal(anyhow::anyhow!("sensor cache lock poisoned"))
}

/// The policy's action for one agent's observation. `max_side` bounds the
/// grid (and with it the sensor table built for it).
pub async fn act(policy: &LoadedPolicy, input: &ActInput, cache: &SensorCache, max_side: usize) -> Result<ActOutput> {
    let exp = &policy.row.experiment;
    let situation = Situation::parse(exp, &input.rows, &input.positions, input.agent, input.last_move, max_side)
        .map_err(|e| ServiceError::invalid(e.field, e.message))?;
    let key = SensorKey {
        layers: exp.sensor_layers.clone(),
        mode: exp.observe_others,
        agents: situation.cells.len(),
        extras: exp.extras(),
        width: situation.width,
        height: situation.height,
    };
    let sensor = cache.get(key).await?;
    let mut x = vec![0.0; sensor.input_len()];
    situation.observe(&sensor, &mut x);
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
