//! The experiment spec: one serde type users write, validated once into an
//! [`Experiment`] with every default filled in.
//!
//! Unknown fields are rejected; every error names the field, the value and
//! the rule. Defaults reproduce the thesis's settings on its maps and follow
//! the same pattern elsewhere (see [`Experiment`]'s field docs and README).

use std::collections::HashMap;
use std::fmt;
use std::sync::{Arc, Mutex, OnceLock, Weak};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::engine::batch::TrainingSet;
use crate::engine::distribution::MapDistribution;
use crate::engine::env::{RewardScheme, Rewards, World};
use crate::engine::generate::Bombarded;
use crate::engine::map::Map;
use crate::engine::policy::Shape;
use crate::engine::problem::{Baseline, EpisodeMode, Problem};
use crate::engine::sensor::{Extras, NearestProximity, ObserveOthers, Sensor, default_layers, observation_len};
use crate::engine::train::{EntropyBonus, Method, OptimizerSettings, PpoSettings, RewardConvergence};

mod distribution;
mod resolve;

/// A rejected spec: which field, what value, which rule.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, thiserror::Error)]
pub struct SpecError {
    /// Dotted path of the field (`optimizer.initial_step`); empty for the
    /// document as a whole.
    pub field: String,
    pub value: String,
    pub rule: String,
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}", self.rule)
        } else if self.value.is_empty() {
            write!(f, "{}: {}", self.field, self.rule)
        } else {
            write!(f, "{}: {} (got {})", self.field, self.rule, self.value)
        }
    }
}

fn err(field: &str, value: impl fmt::Display, rule: impl Into<String>) -> SpecError {
    SpecError { field: field.to_string(), value: value.to_string(), rule: rule.into() }
}

/// What a user writes. Every field but `map` is optional.
#[derive(Clone, Debug, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    pub name: Option<String>,
    /// A preset name (`"thesis-6x6"`) or `{"rows": ["#..", ...]}`.
    #[schema(value_type = Option<MapSource>)]
    pub map: Option<Value>,
    pub agents: Option<usize>,
    pub reward: Option<RewardScheme>,
    pub observe_others: Option<ObserveOthers>,
    pub beta: Option<f64>,
    pub hidden: Option<usize>,
    pub sensor_layers: Option<Vec<usize>>,
    /// Radius of the egocentric window of raw cells (0 = none, the thesis's).
    pub sensor_window: Option<usize>,
    /// Append a one-hot of the agent's previous move (default false).
    pub observe_last_move: Option<bool>,
    /// Append, per direction, 1/d of the nearest unsearched target (default false).
    pub observe_nearest_targets: Option<bool>,
    /// With `observe_nearest_targets`: `inverse_distance` (1/d, the
    /// default) or `relative_to_nearest` (d_min/d, the nearest direction
    /// reading 1 however far it lies).
    pub nearest_targets_proximity: Option<NearestProximity>,
    /// With `observe_nearest_targets`: append, per direction, 1/d' of the
    /// closest other robot to that nearest target (default false).
    pub observe_teammate_distances: Option<bool>,
    /// Team sizes to train on, one per rollout in turn (with OLPOMDP, one
    /// per policy update in turn; default: `agents`).
    pub train_agents: Option<Vec<usize>>,
    /// Train on generated maps instead of `map` (which is then evaluated
    /// on without being trained on), and measure on held-out ones.
    pub map_distribution: Option<MapDistributionSpec>,
    pub steps_per_estimate: Option<usize>,
    pub episodes: Option<EpisodeMode>,
    pub baseline: Option<Baseline>,
    pub rewards: Option<Rewards>,
    pub optimizer: Option<OptimizerSpec>,
    pub runs: Option<usize>,
    pub seed: Option<u64>,
    pub evaluation_episodes: Option<usize>,
    pub max_episode_steps: Option<usize>,
    /// Initial weights are drawn from U(-x, x); default 0.1.
    pub initial_weight_range: Option<f64>,
    /// Wall-time budget of each run, in seconds (the server may set a lower
    /// one); past it the run stops with that reason. Default: none.
    pub max_wall_seconds: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OptimizerSpec {
    /// `conjpomdp` (default, the thesis's), `adam`, `olpomdp` or `ppo`.
    pub method: Option<Method>,
    /// Simulations of T steps averaged into each gradient estimate (default 1).
    pub rollouts: Option<usize>,
    /// Adam's (and PPO's) step size, or OLPOMDP's per time step (default 0.01).
    pub learning_rate: Option<f64>,
    pub initial_step: Option<f64>,
    pub gradient_tolerance: Option<f64>,
    pub max_updates: Option<u64>,
    pub line_search_tries: Option<u32>,
    /// `null` disables the test; absent takes the default (on for 2+ agents).
    #[serde(default, deserialize_with = "present")]
    #[schema(value_type = Option<RewardConvergence>)]
    pub reward_convergence: Option<Option<RewardConvergence>>,
    /// Entropy bonus `{"coefficient": c, "anneal_updates": n}` (default none).
    pub entropy: Option<EntropyBonus>,
    /// With `method` `ppo`: `{"epochs": 4, "minibatches": 4, "clip": 0.2,
    /// "final_learning_rate": r}` (each field optional; the first three are
    /// the defaults, and no `final_learning_rate` keeps the step size).
    pub ppo: Option<PpoSpec>,
}

/// The spec's form of [`PpoSettings`]: every field optional.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PpoSpec {
    /// Passes over each simulation's rows (1-64, default 4).
    pub epochs: Option<usize>,
    /// Adam steps per pass, each on a contiguous share of every rollout
    /// (1-64, default 4).
    pub minibatches: Option<usize>,
    /// The probability ratio's clip range epsilon (above 0, below 1; default 0.2).
    pub clip: Option<f64>,
    /// Where the step size ends, moving linearly from `learning_rate` over
    /// `max_updates` (0 to 10; default: constant).
    pub final_learning_rate: Option<f64>,
    /// A warm start by imitation: the first this many updates (at most
    /// `max_updates`; default 0) take their Adam steps up the
    /// log-probability of the greedy oracle's moves (toward the nearest
    /// target left) on the states the policy itself visits, instead of up
    /// the clipped surrogate. The oracle is needed only in training: the
    /// policy still acts on its sensor alone.
    pub imitation_updates: Option<u64>,
}

/// The spec's form of [`MapDistribution`]: every field but the size optional.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MapDistributionSpec {
    /// Grid width, 2-32.
    pub width: Option<usize>,
    /// Grid height, 2-32.
    pub height: Option<usize>,
    /// Blobs of targets per map, 1-200 (default one per 100 cells, at least 1).
    pub blobs: Option<usize>,
    /// Largest blob radius, 1-16 (default max(1, min(W, H) / 8)); each blob
    /// draws its own radius up to it.
    pub blob_radius: Option<usize>,
    /// Seed of the first training map (default 1); map i has seed + i.
    pub seed: Option<u64>,
    /// Maps trained on, 1-1024 (default 256); each rollout draws one.
    pub training_maps: Option<usize>,
    /// Maps never trained on, evaluated at each run's end, 0-1000 (default 100).
    pub held_out_maps: Option<usize>,
    /// Sampled episodes on each held-out map, 1-10000 (default 100).
    pub held_out_episodes: Option<usize>,
}

/// Distinguishes an explicit `null` (Some(None)) from an absent field (None).
fn present<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Option<RewardConvergence>>, D::Error> {
    Option::<RewardConvergence>::deserialize(d).map(Some)
}

/// The map as stored in a resolved experiment.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum MapSource {
    Preset(String),
    Rows {
        rows: Vec<String>,
    },
    /// A seeded bombarded-area map, regenerated (bit for bit) when needed.
    Generated {
        generate: Bombarded,
    },
}

/// A validated experiment: every field concrete. Serialises to a spec that
/// validates back to itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub name: Option<String>,
    pub map: MapSource,
    pub agents: usize,
    /// Default: `local` for one agent, `combined` (the thesis's best) for more.
    pub reward: RewardScheme,
    /// Default: `none` for one agent, `relative` (the thesis's) for more.
    pub observe_others: ObserveOthers,
    pub beta: f64,
    /// Default by max(W,H) <= 3 / <= 6 / larger: 12/24/48 for one agent,
    /// 16/32/64 for two or more (thesis 5.1, 5.2).
    pub hidden: usize,
    /// Default: 3x3 [1,1], 6x6 [1,2,2], 8x8 [1,1,2,3]; elsewhere the same
    /// prefix by size, the last layer making the sum max(W,H)-1.
    pub sensor_layers: Vec<usize>,
    /// Beyond the thesis: radius of an egocentric window of raw cell values
    /// appended to the observation; 0 (the default) = none.
    #[serde(default)]
    pub sensor_window: usize,
    /// Beyond the thesis: 4 more inputs, a one-hot of the agent's previous
    /// move (all 0 at an episode's start); false (the default) = none.
    /// Absent from the serialised form when false, so older experiments
    /// keep their exact JSON.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub observe_last_move: bool,
    /// Beyond the thesis: 4 more inputs, per direction the proximity 1/d of
    /// the nearest unsearched target (Manhattan d; 0 if none), before the
    /// previous move; false (the default) = none. Absent from the serialised
    /// form when false, so older experiments keep their exact JSON.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub observe_nearest_targets: bool,
    /// Beyond the thesis, only with `observe_nearest_targets`: how those 4
    /// inputs scale, 1/d (the default) or d_min/d for d_min the nearest
    /// target's distance over the 4 directions. Absent when the default.
    #[serde(default, skip_serializing_if = "NearestProximity::is_inverse_distance")]
    pub nearest_targets_proximity: NearestProximity,
    /// Beyond the thesis, only with `observe_nearest_targets`: 4 more
    /// inputs after those, per direction 1/d' for the Manhattan distance d'
    /// from the closest other agent to that direction's nearest target (0
    /// with no target there or no other agent). Absent when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub observe_teammate_distances: bool,
    /// Beyond the thesis: team sizes trained on, rollout r on entry
    /// r % len; empty = `agents` only. Evaluation uses `agents`.
    #[serde(default)]
    pub train_agents: Vec<usize>,
    /// Beyond the thesis: rollouts train on these generated maps, each
    /// drawing one; `map` is evaluated on, not trained on. Absent from the
    /// serialised form when none, so older experiments keep their exact JSON.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_distribution: Option<MapDistribution>,
    /// Default: 100 for one agent; 100/200/400 by size for more.
    pub steps_per_estimate: usize,
    pub episodes: EpisodeMode,
    pub baseline: Baseline,
    pub rewards: Rewards,
    pub optimizer: OptimizerSettings,
    pub runs: usize,
    pub seed: u64,
    pub evaluation_episodes: usize,
    /// Evaluation episode cap. Default 32 x W x H.
    pub max_episode_steps: usize,
    pub initial_weight_range: f64,
    /// Wall-time budget of each run in seconds; absent = none (the server's
    /// `--run-wall-seconds` applies). Absent from the serialised form when
    /// none, so older experiments keep their exact JSON.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_wall_seconds: Option<f64>,
}

/// Mixed-team training builds one problem per team size; its sensor tables
/// grow with cells squared, so it is limited to maps up to 32x32.
pub const MAX_TRAIN_AGENTS_CELLS: usize = 1024;

/// The most agents a spec (and an Act request) may have.
pub const MAX_AGENTS: usize = 8;
/// Upper bound on one gradient estimate's record (keeps a spec from asking
/// the server for tens of GB).
pub const MAX_RECORD_BYTES: usize = 1 << 30;
/// Longest wall-time budget a spec may ask for (30 days).
pub const MAX_WALL_SECONDS: f64 = 30.0 * 24.0 * 3600.0;
/// Upper bound on the agent-steps one run's evaluation may take.
pub const MAX_EVALUATION_AGENT_STEPS: usize = 2_000_000_000;

impl Experiment {
    /// Parses and validates a JSON spec in one go.
    pub fn from_json(text: &str) -> Result<Experiment, SpecError> {
        ExperimentSpec::from_json(text)?.resolve()
    }

    pub fn map(&self) -> Map {
        match &self.map {
            MapSource::Preset(name) => Map::preset(name),
            MapSource::Rows { rows } => Map::from_rows(rows).ok(),
            MapSource::Generated { generate } => Some(generate.generate()),
        }
        .unwrap_or_else(|| unreachable!("validated at resolve"))
    }

    /// A display name: the given name, else "<map> <agents>x <reward>".
    pub fn label(&self) -> String {
        self.name.clone().unwrap_or_else(|| {
            let map = match &self.map {
                MapSource::Preset(n) => n.clone(),
                MapSource::Rows { rows } => {
                    format!("{}x{} map", rows.first().map_or(0, |r| r.len()), rows.len())
                }
                MapSource::Generated { generate: g } => format!("bombarded {}x{} seed {}", g.width, g.height, g.seed),
            };
            format!("{map}, {} agent(s), {:?} reward", self.agents, self.reward).to_lowercase()
        })
    }

    /// The network's shape (cheap: no sensor tables are built).
    pub fn shape(&self) -> Shape {
        Shape {
            inputs: observation_len(self.sensor_layers.len(), self.observe_others, self.agents, self.extras()),
            hidden: self.hidden,
        }
    }

    /// The sensor this experiment's policy reads, for a grid of `w` x `h`
    /// with `agents` agents (training uses its own map and count; Act and
    /// robots may ask for others).
    pub fn sensor_for_grid(&self, w: usize, h: usize, agents: usize) -> Sensor {
        Sensor::for_grid(w, h, &self.sensor_layers, self.observe_others, agents).with_extras(self.extras())
    }

    /// The inputs beyond the rings and the other agents.
    pub fn extras(&self) -> Extras {
        Extras {
            window: self.sensor_window,
            nearest_targets: self.observe_nearest_targets,
            nearest_proximity: self.nearest_targets_proximity,
            teammate_distances: self.observe_teammate_distances,
            last_move: self.observe_last_move,
        }
    }

    /// [`Experiment::sensor_for_grid`], shared with every live problem of the
    /// same sensor in this process (workers training one map hold its
    /// tables once; a 64x64 grid's take 2.6 MB with its default rings). Held weakly: the
    /// tables go when the last problem using them does, so the cache keeps
    /// nothing no run needs.
    pub fn shared_sensor(&self, w: usize, h: usize, agents: usize) -> Arc<Sensor> {
        type Key = (usize, usize, Vec<usize>, ObserveOthers, usize, Extras);
        static SHARED: OnceLock<Mutex<HashMap<Key, Weak<Sensor>>>> = OnceLock::new();
        let key: Key = (w, h, self.sensor_layers.clone(), self.observe_others, agents, self.extras());
        let mut shared = match SHARED.get_or_init(Default::default).lock() {
            Ok(m) => m,
            Err(poisoned) => poisoned.into_inner(),
        };
        if let Some(sensor) = shared.get(&key).and_then(Weak::upgrade) {
            return sensor;
        }
        // Built under the lock: a second worker asking for the same tables
        // waits for these instead of building its own copy.
        let sensor = Arc::new(self.sensor_for_grid(w, h, agents));
        shared.retain(|_, s| s.strong_count() > 0);
        shared.insert(key, Arc::downgrade(&sensor));
        sensor
    }

    /// What a run trains on: each map of `map_distribution` (or `map`)
    /// with each team size of `train_agents` (or `agents`); empty when that
    /// is the run's own problem alone.
    pub fn training_set(&self) -> TrainingSet {
        let teams: Vec<usize> =
            if self.train_agents.is_empty() { vec![self.agents] } else { self.train_agents.clone() };
        let maps: Vec<MapSource> = match &self.map_distribution {
            Some(d) => {
                d.training_maps().iter().map(|m| MapSource::Generated { generate: d.generator(m.seed) }).collect()
            }
            None if self.train_agents.is_empty() => return TrainingSet::new(Vec::new(), 1),
            None => vec![self.map.clone()],
        };
        let mut problems = Vec::with_capacity(maps.len() * teams.len());
        for map in maps {
            for &n in &teams {
                problems.push(self.on_map(map.clone(), n).problem());
            }
        }
        TrainingSet::new(problems, teams.len())
    }

    /// These settings on one map with one team: no map distribution, no
    /// other team sizes (what each training problem and each extra
    /// evaluation is).
    pub fn on_map(&self, map: MapSource, agents: usize) -> Experiment {
        let mut one = self.clone();
        one.map = map;
        one.agents = agents;
        one.map_distribution = None;
        one.train_agents.clear();
        one
    }

    /// Builds the immutable problem (sensor tables etc.).
    pub fn problem(&self) -> Problem {
        let map = self.map();
        let sensor = self.shared_sensor(map.width(), map.height(), self.agents);
        let shape = Shape { inputs: sensor.input_len(), hidden: self.hidden };
        Problem {
            world: World::new(map, self.agents, self.rewards, self.reward),
            sensor,
            shape,
            beta: self.beta,
            steps_per_estimate: self.steps_per_estimate,
            episodes: self.episodes,
            baseline: self.baseline,
            max_episode_steps: self.max_episode_steps,
            init_scale: self.initial_weight_range,
        }
    }

    /// The seed of run `index` (0-based): `seed + index`, so a single run can
    /// be repeated alone with `runs: 1` and that seed.
    pub fn run_seed(&self, index: usize) -> u64 {
        self.seed.wrapping_add(index as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Problems of one sensor share its tables; another sensor gets its own;
    /// the cache itself holds none alive.
    #[test]
    fn problems_share_sensor_tables_while_they_live() {
        let exp = |json: &str| Experiment::from_json(json).unwrap_or_else(|e| panic!("{json}: {e}"));
        let a = exp(r#"{"map": "thesis-8x8", "sensor_layers": [1, 2, 3]}"#);
        let (p1, p2) = (a.problem(), a.clone().problem());
        assert!(Arc::ptr_eq(&p1.sensor, &p2.sensor));
        assert_eq!(Arc::strong_count(&p1.sensor), 2);
        let other = exp(r#"{"map": "thesis-8x8", "sensor_layers": [1, 2]}"#).problem();
        assert!(!Arc::ptr_eq(&p1.sensor, &other.sensor));
        let weak = Arc::downgrade(&p1.sensor);
        drop((p1, p2));
        assert!(weak.upgrade().is_none(), "the cache must not keep tables alive");
    }
}
