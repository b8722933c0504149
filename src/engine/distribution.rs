//! Training on a distribution of generated maps instead of one map, and the
//! held-out maps a policy so trained is measured on.
//!
//! Every map is a [`Bombarded`] map named by its seed, so any of them can be
//! trained or evaluated alone with `map: {"generate": {..., "seed": s}}`:
//! training map i has seed `seed + i`; held-out maps take the seeds after
//! the training ones, skipping any whose map equals a training map (or an
//! earlier held-out one), so no held-out map was ever trained on.

use std::collections::{HashMap, HashSet};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex, OnceLock};

use serde::{Deserialize, Serialize};

use super::Interrupted;
use super::baselines;
use super::eval::{ActionChoice, Evaluator};
use super::generate::Bombarded;
use super::map::Map;
use super::optimal;
use super::rng::Rng;
use super::spec::{Experiment, MapSource};

/// Stream of the held-out evaluation's generator (see `batch` and `eval`
/// for the others).
const HELD_OUT_STREAM: u64 = 8;

/// Most training maps a spec may ask for (each is a small problem in memory).
pub const MAX_TRAINING_MAPS: usize = 1024;
/// Most held-out maps a spec may ask for.
pub const MAX_HELD_OUT_MAPS: usize = 1000;
/// Held-out maps get their exact two-agent optimum up to this solver work
/// ([`optimal::two_agent_work`], about 3 s each here): a thousand maps at
/// the solver's own limit would hold a worker for hours.
pub const HELD_OUT_TWO_AGENT_WORK: u64 = 1 << 28;
/// Start tuples the baselines average over on each held-out map beyond
/// the 4 096 they enumerate.
const BASELINE_SAMPLES: usize = 500;
/// Seeds tried per held-out map before the distribution is declared too
/// small to hold that many maps unseen in training...
const HELD_OUT_TRIES_PER_MAP: usize = 20;
/// ...or after this many seeds in a row gave maps already seen (a
/// distribution whose every map is alike gives up at once).
const HELD_OUT_DUPLICATES_IN_A_ROW: usize = 256;
/// Entries each per-process cache below keeps before it starts afresh.
const CACHE_ENTRIES: usize = 4096;

/// Locks a cache, clearing it first once it is full.
fn cache<K: std::hash::Hash + Eq, V>(
    cell: &'static OnceLock<Mutex<HashMap<K, V>>>,
) -> std::sync::MutexGuard<'static, HashMap<K, V>> {
    let mut guard = match cell.get_or_init(Default::default).lock() {
        Ok(g) => g,
        Err(poisoned) => poisoned.into_inner(),
    };
    if guard.len() >= CACHE_ENTRIES {
        guard.clear();
    }
    guard
}

/// Spec field `map_distribution` as resolved: the generator's settings and
/// how many maps train and how many are held out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MapDistribution {
    pub width: usize,
    pub height: usize,
    /// Blobs per map (default one per 100 cells, at least 1).
    pub blobs: usize,
    /// Largest blob radius; each blob draws its own in 1..=this.
    pub blob_radius: usize,
    /// Seed of training map 0 (default 1).
    pub seed: u64,
    /// Maps trained on; each rollout draws one (default 256).
    pub training_maps: usize,
    /// Maps never trained on that every run's policy is evaluated on at its
    /// end (default 100; 0 = none).
    pub held_out_maps: usize,
    /// Sampled evaluation episodes on each held-out map (default 100).
    pub held_out_episodes: usize,
}

/// One map of the distribution, with the seed that generates it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SeededMap {
    pub seed: u64,
    pub map: Map,
}

impl MapDistribution {
    /// The generator of the map with this seed.
    pub fn generator(&self, seed: u64) -> Bombarded {
        Bombarded { width: self.width, height: self.height, blobs: self.blobs, blob_radius: self.blob_radius, seed }
    }

    /// The training maps, in order (map i from seed `seed + i`).
    pub fn training_maps(&self) -> Vec<SeededMap> {
        (0..self.training_maps as u64)
            .map(|i| {
                let seed = self.seed.wrapping_add(i);
                SeededMap { seed, map: self.generator(seed).generate() }
            })
            .collect()
    }

    /// The held-out maps: the next seeds whose maps are neither training maps
    /// nor repeats; `Err(found)` when the distribution has too few distinct
    /// maps to fill the set (a tiny grid with one small blob).
    pub fn held_out_maps(&self) -> Result<Vec<SeededMap>, usize> {
        let mut seen: HashSet<Map> = self.training_maps().into_iter().map(|m| m.map).collect();
        let mut held_out = Vec::with_capacity(self.held_out_maps);
        let first = self.seed.wrapping_add(self.training_maps as u64);
        let mut duplicates = 0;
        for j in 0..(self.held_out_maps * HELD_OUT_TRIES_PER_MAP) as u64 {
            if held_out.len() == self.held_out_maps || duplicates >= HELD_OUT_DUPLICATES_IN_A_ROW {
                break;
            }
            let seed = first.wrapping_add(j);
            let map = self.generator(seed).generate();
            if seen.insert(map.clone()) {
                held_out.push(SeededMap { seed, map });
                duplicates = 0;
            } else {
                duplicates += 1;
            }
        }
        if held_out.len() < self.held_out_maps { Err(held_out.len()) } else { Ok(held_out) }
    }

    /// [`MapDistribution::held_out_maps`]'s count check alone, remembered per
    /// distribution: stored specs are validated again whenever they are
    /// read, and a large distribution takes a fraction of a second to generate.
    pub fn check_held_out(&self) -> Result<(), usize> {
        static CHECKED: OnceLock<Mutex<HashMap<MapDistribution, Result<(), usize>>>> = OnceLock::new();
        if let Some(&known) = cache(&CHECKED).get(self) {
            return known;
        }
        let result = self.held_out_maps().map(|_| ());
        cache(&CHECKED).insert(*self, result);
        result
    }

    /// Whether `map` is one of the training maps (remembered per
    /// distribution and map, like [`MapDistribution::check_held_out`]).
    pub fn trains_on(&self, map: &Map) -> bool {
        if (map.width(), map.height()) != (self.width, self.height) {
            return false;
        }
        static KNOWN: OnceLock<Mutex<HashMap<(MapDistribution, Map), bool>>> = OnceLock::new();
        let key = (*self, map.clone());
        if let Some(&known) = cache(&KNOWN).get(&key) {
            return known;
        }
        let trained = self.training_maps().iter().any(|m| &m.map == map);
        cache(&KNOWN).insert(key, trained);
        trained
    }
}

/// A run's policy on one held-out map.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct HeldOutResult {
    /// The map's generator seed.
    pub seed: u64,
    pub targets: usize,
    /// Mean steps of the sampled episodes.
    pub mean_steps: f64,
    pub capped_episodes: usize,
    /// The baselines' mean steps on the same map and team
    /// ([`baselines::baselines`], every start tuple up to 4 096, else 500).
    pub greedy_oracle: f64,
    pub lawnmower: f64,
    /// The team's lower bound on the same starts
    /// ([`generate::team_lower_bound`](super::generate::team_lower_bound));
    /// absent from results stored before it was measured.
    #[serde(default)]
    pub lower_bound: Option<f64>,
    /// The exact optimum for the run's team: one robot up to the solver's
    /// 20 targets, two up to [`HELD_OUT_TWO_AGENT_WORK`]; none otherwise.
    pub optimum: Option<f64>,
}

/// Evaluates `theta` on every held-out map (sampled episodes from uniform
/// starts, as the main evaluation); given up once `stop` is raised.
pub fn evaluate_held_out(
    experiment: &Experiment,
    theta: &[f64],
    seed: u64,
    stop: Option<&AtomicBool>,
) -> Result<Vec<HeldOutResult>, Interrupted> {
    let Some(d) = experiment.map_distribution else { return Ok(Vec::new()) };
    // Refused at resolve when it cannot be filled; empty then would be a bug, not a user's error.
    let maps = d.held_out_maps().unwrap_or_default();
    let mut rng = Rng::new(seed, HELD_OUT_STREAM);
    let mut results = Vec::with_capacity(maps.len());
    for m in maps {
        let generated = MapSource::Generated { generate: d.generator(m.seed) };
        let problem = experiment.on_map(generated, experiment.agents).problem();
        let stats = Evaluator::new(&problem).evaluate_with_stop(
            theta,
            d.held_out_episodes,
            ActionChoice::Sampled,
            &mut rng,
            stop,
        )?;
        let yardsticks = yardsticks(&m, experiment.agents);
        results.push(HeldOutResult {
            seed: m.seed,
            targets: m.map.target_count(),
            mean_steps: stats.mean_steps,
            capped_episodes: stats.capped_episodes,
            greedy_oracle: yardsticks.baselines.greedy_oracle.mean_steps,
            lawnmower: yardsticks.baselines.lawnmower.mean_steps,
            lower_bound: Some(yardsticks.baselines.lower_bound.mean_steps),
            optimum: yardsticks.optimum,
        });
    }
    Ok(results)
}

/// What a held-out map's steps are measured against.
#[derive(Clone, Copy, Debug)]
struct Yardsticks {
    /// The exact optimum of the team: one robot up to the solver's 20
    /// targets, two up to [`HELD_OUT_TWO_AGENT_WORK`].
    optimum: Option<f64>,
    baselines: baselines::Baselines,
}

/// The yardsticks of `agents` robots on a held-out map, computed once per
/// process: every run of an experiment asks for the same maps. Kept apart
/// from the experiments' own optima so that a large held-out set does not
/// push those out.
fn yardsticks(m: &SeededMap, agents: usize) -> Yardsticks {
    type Slot = Arc<OnceLock<Yardsticks>>;
    type Key = (Map, usize, u64);
    static KNOWN: OnceLock<Mutex<HashMap<Key, Slot>>> = OnceLock::new();
    let slot: Slot = cache(&KNOWN).entry((m.map.clone(), agents, m.seed)).or_default().clone();
    *slot.get_or_init(|| {
        let optimum = match agents {
            1 => optimal::single_agent_average(&m.map).ok().map(|a| a.value()),
            2 if optimal::two_agent_work(&m.map) <= HELD_OUT_TWO_AGENT_WORK => {
                optimal::two_agent_average(&m.map).ok().map(|a| a.value())
            }
            _ => None,
        };
        Yardsticks { optimum, baselines: baselines::baselines(&m.map, agents, BASELINE_SAMPLES, m.seed) }
    })
}

/// The held-out maps over the runs a summary counts: per map the mean of
/// the runs' mean steps, then their distribution over maps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct HeldOutSummary {
    pub maps: usize,
    pub mean_steps: f64,
    /// Maps whose exact optimum is known; the percentages cover these.
    pub maps_with_optimum: usize,
    /// Mean over maps of s / optimum, in percent (100 = optimal).
    pub mean_percent_of_optimum: Option<f64>,
    /// Quantiles over maps of s / optimum, in percent: 10th, 50th, 90th, worst.
    pub percent_of_optimum_p10: Option<f64>,
    pub percent_of_optimum_p50: Option<f64>,
    pub percent_of_optimum_p90: Option<f64>,
    pub percent_of_optimum_worst: Option<f64>,
    /// The baselines on the same maps, mean s / optimum in percent.
    pub greedy_oracle_mean_percent_of_optimum: Option<f64>,
    pub lawnmower_mean_percent_of_optimum: Option<f64>,
    /// Mean over every map of the policy's s / the greedy oracle's, in
    /// percent (known where the exact optimum is not).
    pub mean_percent_of_greedy_oracle: f64,
    /// The worst map's s / the greedy oracle's, in percent.
    #[serde(default)]
    pub percent_of_greedy_oracle_worst: f64,
    /// Mean over every map of the policy's s / the lawnmower's, in percent.
    #[serde(default)]
    pub mean_percent_of_lawnmower: f64,
    /// Maps on which the policy needs at least the lawnmower's steps.
    #[serde(default)]
    pub maps_not_better_than_lawnmower: usize,
    /// Means over maps of the baselines' and the lower bound's steps (the
    /// bound absent for results stored before it was measured).
    #[serde(default)]
    pub greedy_oracle_mean_steps: f64,
    #[serde(default)]
    pub lawnmower_mean_steps: f64,
    #[serde(default)]
    pub lower_bound_mean_steps: Option<f64>,
    pub capped_episodes: usize,
    /// Whether the experiment's own `map` is one of the training maps (if
    /// so, its figures are not of an unseen map).
    pub evaluation_map_trained_on: bool,
}

/// Summarises the held-out results of `runs` (each a list in map order);
/// `None` when there are none.
pub fn summarise_held_out(experiment: &Experiment, runs: &[&[HeldOutResult]]) -> Option<HeldOutSummary> {
    let d = experiment.map_distribution?;
    let maps = runs.iter().map(|r| r.len()).min().filter(|&n| n > 0)?;
    let n = runs.len() as f64;
    let per_map: Vec<(f64, &HeldOutResult)> =
        (0..maps).map(|i| (runs.iter().map(|r| r[i].mean_steps).sum::<f64>() / n, &runs[0][i])).collect();
    let of_optimum = |steps: &dyn Fn(f64, &HeldOutResult) -> f64| -> Vec<f64> {
        per_map.iter().filter_map(|&(s, m)| m.optimum.filter(|&o| o > 0.0).map(|o| 100.0 * steps(s, m) / o)).collect()
    };
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let mut percents = of_optimum(&|s, _| s);
    percents.sort_by(f64::total_cmp);
    let quantile = |q: f64| -> Option<f64> {
        // Nearest rank: the smallest value with at least q of the maps at or below it.
        let rank = ((q * percents.len() as f64).ceil() as usize).clamp(1, percents.len().max(1));
        percents.get(rank - 1).copied()
    };
    let mean_percent = mean(&percents);
    let mean_over_maps =
        |f: &dyn Fn(f64, &HeldOutResult) -> f64| per_map.iter().map(|&(s, m)| f(s, m)).sum::<f64>() / maps as f64;
    Some(HeldOutSummary {
        maps,
        mean_steps: mean_over_maps(&|s, _| s),
        maps_with_optimum: percents.len(),
        mean_percent_of_optimum: mean_percent,
        percent_of_optimum_p10: quantile(0.1),
        percent_of_optimum_p50: quantile(0.5),
        percent_of_optimum_p90: quantile(0.9),
        percent_of_optimum_worst: percents.last().copied(),
        greedy_oracle_mean_percent_of_optimum: mean(&of_optimum(&|_, m| m.greedy_oracle)),
        lawnmower_mean_percent_of_optimum: mean(&of_optimum(&|_, m| m.lawnmower)),
        mean_percent_of_greedy_oracle: mean_over_maps(&|s, m| 100.0 * s / m.greedy_oracle),
        percent_of_greedy_oracle_worst: per_map.iter().map(|&(s, m)| 100.0 * s / m.greedy_oracle).fold(0.0, f64::max),
        mean_percent_of_lawnmower: mean_over_maps(&|s, m| 100.0 * s / m.lawnmower),
        maps_not_better_than_lawnmower: per_map.iter().filter(|&&(s, m)| s >= m.lawnmower).count(),
        greedy_oracle_mean_steps: mean_over_maps(&|_, m| m.greedy_oracle),
        lawnmower_mean_steps: mean_over_maps(&|_, m| m.lawnmower),
        lower_bound_mean_steps: per_map.iter().map(|p| p.1.lower_bound).sum::<Option<f64>>().map(|t| t / maps as f64),
        capped_episodes: runs.iter().flat_map(|r| &r[..maps]).map(|m| m.capped_episodes).sum(),
        evaluation_map_trained_on: d.trains_on(&experiment.map()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn distribution(side: usize, training: usize, held_out: usize) -> MapDistribution {
        MapDistribution {
            width: side,
            height: side,
            blobs: 2,
            blob_radius: 2,
            seed: 1,
            training_maps: training,
            held_out_maps: held_out,
            held_out_episodes: 10,
        }
    }

    #[test]
    fn held_out_maps_are_never_training_maps_nor_repeats() {
        let d = distribution(4, 64, 40);
        let training: HashSet<Map> = d.training_maps().into_iter().map(|m| m.map).collect();
        let held_out = d.held_out_maps().expect("a 4x4 distribution holds 104 distinct maps");
        assert_eq!(held_out.len(), 40);
        let distinct: HashSet<&Map> = held_out.iter().map(|m| &m.map).collect();
        assert_eq!(distinct.len(), 40);
        for m in &held_out {
            assert!(!training.contains(&m.map), "held-out seed {} is a training map", m.seed);
            assert!(!d.trains_on(&m.map));
            // Each is the map its seed names.
            assert_eq!(m.map, d.generator(m.seed).generate());
        }
        assert!(d.trains_on(&d.training_maps()[5].map));
    }

    #[test]
    fn a_distribution_too_small_for_its_held_out_set_says_how_many_it_found() {
        let tiny = MapDistribution { blobs: 1, blob_radius: 1, ..distribution(2, 30, 50) };
        let found = tiny.held_out_maps().expect_err("a 2x2 grid has at most 15 target sets");
        assert!(found < 15, "{found}");
    }

    #[test]
    fn maps_follow_their_seeds() {
        let d = distribution(8, 3, 0);
        let maps = d.training_maps();
        assert_eq!(maps.iter().map(|m| m.seed).collect::<Vec<_>>(), [1, 2, 3]);
        assert_eq!(maps, d.training_maps());
        assert_eq!(maps[2].map, Bombarded::with_defaults(8, 8, Some(2), Some(2), Some(3)).generate());
    }
}
