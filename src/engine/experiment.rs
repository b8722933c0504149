//! An experiment end to end: `runs` independent seeded training runs in
//! parallel, each final policy evaluated, and the thesis-style summary.
//!
//! Runs are independent and each is sequential, so results are bit-identical
//! whatever the thread count.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::distribution::{HeldOutResult, HeldOutSummary, evaluate_held_out, summarise_held_out};
use super::eval::{ActionChoice, EvalStats, Evaluator};
use super::map::Map;
use super::problem::Problem;
use super::rng::Rng;
use super::spec::Experiment;
use super::train::{CurvePoint, StopReason, Trainer};
use super::{Interrupted, check_stop, generate, optimal};

/// A run is *bad* when its s is more than this times the best run's s...
pub const BAD_RUN_FACTOR: f64 = 1.5;
/// ...or when more than this share of its evaluation episodes hit the cap.
pub const BAD_RUN_CAPPED_SHARE: f64 = 0.01;

/// The outcome of one training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunOutcome {
    pub index: usize,
    pub seed: u64,
    pub mean_steps: f64,
    pub std_steps: f64,
    pub mean_discounted_return: f64,
    pub capped_episodes: usize,
    pub greedy_mean_steps: f64,
    pub greedy_capped_episodes: usize,
    pub bad: bool,
    pub policy_updates: u64,
    pub steps_during_learning: u64,
    pub gradient_evaluations: u64,
    pub stop_reason: StopReason,
    /// With `stop_reason` `diverged`: the update that produced a non-finite
    /// number (discarded, so `policy_updates + 1`); the final parameters are
    /// those of the update before.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diverged_at_update: Option<u64>,
    /// With a map distribution: the policy on each held-out map, in order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub held_out: Vec<HeldOutResult>,
    /// sha256 of the final parameters as little-endian f64s.
    pub parameters_sha256: String,
    #[serde(skip)]
    pub theta: Vec<f64>,
    #[serde(skip)]
    pub curve: Vec<CurvePoint>,
}

/// The thesis-style row: means over the runs that are not bad.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub runs: usize,
    pub bad_runs: usize,
    pub mean_steps: f64,
    /// Mean over good runs of each policy's sigma(theta).
    pub std_steps: f64,
    pub mean_discounted_return: f64,
    /// One agent: s / optimal - 1, in percent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub percent_from_optimal: Option<f64>,
    /// Several agents: s / optimal single-agent steps, in percent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub percent_of_single_agent: Option<f64>,
    /// Two agents: s / exact two-agent optimum, in percent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub percent_of_two_agent_optimum: Option<f64>,
    /// One agent beyond the exact solver: s / the lower bound - 1, in percent
    /// (an upper bound on the distance from optimal).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub percent_above_lower_bound: Option<f64>,
    /// Several agents beyond the solver: s / the single-agent lower bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub percent_of_single_agent_lower_bound: Option<f64>,
    pub mean_policy_updates: f64,
    pub mean_steps_during_learning: f64,
    pub greedy_mean_steps: f64,
    pub capped_episodes: usize,
    /// With a map distribution: the counted runs on the held-out maps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_out: Option<HeldOutSummary>,
}

/// Everything `sweep train --json` prints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub experiment: Experiment,
    pub optimal_average_steps: Option<f64>,
    pub optimal_two_agent_average_steps: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lower_bound_average_steps: Option<f64>,
    pub summary: Summary,
    pub runs: Vec<RunOutcome>,
    pub wall_seconds: f64,
}

/// Callbacks a caller can hook into a run (progress bars, cancellation).
pub trait RunHooks: Sync {
    fn on_update(&self, _run: usize, _point: &CurvePoint) {}
    fn cancelled(&self) -> bool {
        false
    }
}

/// No hooks.
pub struct Quiet;
impl RunHooks for Quiet {}

pub fn parameters_sha256(theta: &[f64]) -> String {
    let mut hasher = Sha256::new();
    for x in theta {
        hasher.update(x.to_le_bytes());
    }
    hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Evaluates final parameters the way every run is evaluated (sampled, then
/// greedy); given up once `stop` is raised.
pub fn evaluate_policy(
    problem: &Problem,
    experiment: &Experiment,
    seed: u64,
    theta: &[f64],
    stop: Option<&AtomicBool>,
) -> Result<(EvalStats, EvalStats), Interrupted> {
    let mut evaluator = Evaluator::new(problem);
    let episodes = experiment.evaluation_episodes;
    let sampled = evaluator.evaluate_with_stop(theta, episodes, ActionChoice::Sampled, &mut Rng::new(seed, 1), stop)?;
    let greedy = evaluator.evaluate_greedy_with_stop(theta, episodes, &mut Rng::new(seed, 2), stop)?;
    Ok((sampled, greedy))
}

/// Builds a run's outcome from its final trainer state; `Err` when `stop`
/// was raised during the evaluation (the trainer's state, taken before,
/// still resumes the run).
pub fn finish_run(
    problem: &Problem,
    experiment: &Experiment,
    index: usize,
    trainer: Trainer<'_>,
    curve: Vec<CurvePoint>,
    stop: Option<&AtomicBool>,
) -> Result<RunOutcome, Interrupted> {
    // Raised already (an update abandoned on it): no outcome, however short
    // the evaluation would be.
    check_stop(stop)?;
    let seed = experiment.run_seed(index);
    let stop_reason = trainer.stopped().unwrap_or(StopReason::MaxUpdates);
    let state = trainer.into_state();
    let (sampled, greedy) = evaluate_policy(problem, experiment, seed, &state.theta, stop)?;
    let held_out = evaluate_held_out(experiment, &state.theta, seed, stop)?;
    Ok(RunOutcome {
        index,
        seed,
        mean_steps: sampled.mean_steps,
        std_steps: sampled.std_steps,
        mean_discounted_return: sampled.mean_discounted_return,
        capped_episodes: sampled.capped_episodes,
        greedy_mean_steps: greedy.mean_steps,
        greedy_capped_episodes: greedy.capped_episodes,
        bad: false,
        policy_updates: state.updates,
        steps_during_learning: state.steps_during_learning,
        gradient_evaluations: state.gradient_evaluations,
        stop_reason,
        diverged_at_update: state.diverged_at_update(),
        held_out,
        parameters_sha256: parameters_sha256(&state.theta),
        theta: state.theta,
        curve,
    })
}

/// Trains and evaluates run `index` of an experiment from scratch.
pub fn train_run(problem: &Problem, experiment: &Experiment, index: usize, hooks: &dyn RunHooks) -> RunOutcome {
    let training = experiment.training_set();
    let mut trainer = Trainer::new(problem, experiment.optimizer, experiment.run_seed(index)).with_training(&training);
    let mut curve = Vec::new();
    trainer.run(
        |p| {
            hooks.on_update(index, p);
            curve.push(*p);
        },
        || !hooks.cancelled(),
    );
    match finish_run(problem, experiment, index, trainer, curve, None) {
        Ok(outcome) => outcome,
        Err(Interrupted) => unreachable!("no stop flag to raise"),
    }
}

/// Marks bad runs (documented rule) and computes the summary row.
pub fn summarise(runs: &mut [RunOutcome], experiment: &Experiment, optima: &Optima) -> Summary {
    let (optimal_single, optimal_two) = (optima.single, optima.two);
    let best = runs.iter().map(|r| r.mean_steps).fold(f64::INFINITY, f64::min);
    for r in runs.iter_mut() {
        let capped_share = r.capped_episodes as f64 / experiment.evaluation_episodes.max(1) as f64;
        r.bad = r.mean_steps > BAD_RUN_FACTOR * best || capped_share > BAD_RUN_CAPPED_SHARE;
    }
    let good: Vec<&RunOutcome> = runs.iter().filter(|r| !r.bad).collect();
    // If every run is bad, the row still reports them all rather than nothing.
    let rows: Vec<&RunOutcome> = if good.is_empty() { runs.iter().collect() } else { good };
    let mean = |f: &dyn Fn(&RunOutcome) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / rows.len().max(1) as f64;
    let s = mean(&|r| r.mean_steps);
    let single = experiment.agents == 1;
    Summary {
        runs: runs.len(),
        bad_runs: runs.iter().filter(|r| r.bad).count(),
        mean_steps: s,
        std_steps: mean(&|r| r.std_steps),
        mean_discounted_return: mean(&|r| r.mean_discounted_return),
        percent_from_optimal: optimal_single.filter(|_| single).map(|o| 100.0 * (s / o - 1.0)),
        percent_of_single_agent: optimal_single.filter(|_| !single).map(|o| 100.0 * s / o),
        percent_of_two_agent_optimum: optimal_two.filter(|_| experiment.agents == 2).map(|o| 100.0 * s / o),
        percent_above_lower_bound: optima.single_lower_bound.filter(|_| single).map(|b| 100.0 * (s / b - 1.0)),
        percent_of_single_agent_lower_bound: optima.single_lower_bound.filter(|_| !single).map(|b| 100.0 * s / b),
        mean_policy_updates: mean(&|r| r.policy_updates as f64),
        mean_steps_during_learning: mean(&|r| r.steps_during_learning as f64),
        greedy_mean_steps: mean(&|r| r.greedy_mean_steps),
        capped_episodes: runs.iter().map(|r| r.capped_episodes).sum(),
        held_out: summarise_held_out(experiment, &rows.iter().map(|r| r.held_out.as_slice()).collect::<Vec<_>>()),
    }
}

/// What an experiment's steps are compared with.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Optima {
    /// The exact optimal single agent's average steps (None beyond the solver).
    pub single: Option<f64>,
    /// The exact two-agent optimum (two-agent experiments within the solver).
    pub two: Option<f64>,
    /// Where the exact single-agent solver cannot go: the average of the
    /// minimum-spanning-tree lower bound ([`generate::single_agent_lower_bound`]).
    pub single_lower_bound: Option<f64>,
}

impl Optima {
    /// The exact optimum of a team of `agents` (one or two robots), if known.
    pub fn for_team(&self, agents: usize) -> Option<f64> {
        match agents {
            1 => self.single,
            2 => self.two,
            _ => None,
        }
    }
}

/// Maps whose optima one process keeps; past it the cache starts afresh,
/// so generated maps submitted one after another cannot grow it.
pub const OPTIMA_CACHE_MAPS: usize = 256;

/// Each map's optima (and whether the two-agent one was asked for), filled once.
type OptimaSlot = Arc<OnceLock<Optima>>;
static OPTIMA: OnceLock<Mutex<HashMap<(Map, bool), OptimaSlot>>> = OnceLock::new();

/// The optima an experiment is compared with (exact where the solvers can).
///
/// They depend on the map alone, and the two-agent solver takes seconds and
/// hundreds of MB on 8x8: each map's are computed once per process, and a
/// caller asking while another computes them waits for that result.
pub fn optima(experiment: &Experiment) -> Optima {
    map_optima(&experiment.map(), experiment.agents == 2)
}

/// [`optima`] of one map (the two-agent optimum only when asked for),
/// from the same per-process cache.
pub fn map_optima(map: &Map, two_agents: bool) -> Optima {
    *slot((map.clone(), two_agents)).get_or_init(|| compute_optima(map, two_agents))
}

/// The optima of `experiment`'s map if this process has them already.
pub fn known_optima(experiment: &Experiment) -> Option<Optima> {
    optima_slot(experiment).get().copied()
}

/// Gives this process optima computed elsewhere (a database cache), so that
/// [`optima`] returns them without solving; a value already there stays.
pub fn remember_optima(experiment: &Experiment, optima: Optima) {
    let _ = optima_slot(experiment).set(optima);
}

/// A stable name for what [`optima`] depends on: the map's cells and
/// whether the two-agent optimum is wanted, with the solvers' version
/// (bump it when a solver's answer could change).
pub fn optima_key(experiment: &Experiment) -> String {
    use sha2::{Digest, Sha256};
    let map = experiment.map();
    let mut digest = Sha256::new();
    digest.update(format!("optima v1\n{}\n{}x{}\n", experiment.agents == 2, map.width(), map.height()));
    digest.update(map.rows().join("\n"));
    digest.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn optima_slot(experiment: &Experiment) -> OptimaSlot {
    slot((experiment.map(), experiment.agents == 2))
}

fn slot(key: (Map, bool)) -> OptimaSlot {
    let mut cache = match OPTIMA.get_or_init(Default::default).lock() {
        Ok(cache) => cache,
        Err(poisoned) => poisoned.into_inner(),
    };
    if cache.len() >= OPTIMA_CACHE_MAPS && !cache.contains_key(&key) {
        cache.clear();
    }
    cache.entry(key).or_default().clone()
}

fn compute_optima(map: &Map, two_agents: bool) -> Optima {
    let single = optimal::single_agent_average(map).ok().map(|a| a.value());
    let two = if two_agents { optimal::two_agent_average(map).ok().map(|a| a.value()) } else { None };
    // Prim's O(targets^2) per start cell: skipped beyond a budget of about a second.
    let targets = map.target_count() as u64 + 1;
    let affordable = (map.cells() as u64).saturating_mul(targets * targets) <= generate::LOWER_BOUND_BUDGET;
    let single_lower_bound = (single.is_none() && affordable).then(|| generate::single_agent_lower_bound_average(map));
    Optima { single, two, single_lower_bound }
}

/// Evaluates a policy trained in `experiment` with `agents` robots instead,
/// on the same map with the same evaluation. The observation must not depend
/// on the agent count (`observe_others` `density` or `none`).
pub fn evaluate_with_agents(
    experiment: &Experiment,
    theta: &[f64],
    agents: usize,
    seed: u64,
) -> Result<(EvalStats, EvalStats), crate::engine::EngineError> {
    let other = with_agents(experiment, agents)?;
    if theta.len() != experiment.shape().params() {
        return Err(crate::engine::EngineError::Spec(crate::engine::spec::SpecError {
            field: "theta".into(),
            value: theta.len().to_string(),
            rule: format!("must hold the spec's {} parameters", experiment.shape().params()),
        }));
    }
    Ok(evaluate_policy(&other.problem(), &other, seed, theta, None)?)
}

/// `experiment` with `agents` robots, when its policy's inputs stay the same.
pub fn with_agents(experiment: &Experiment, agents: usize) -> Result<Experiment, crate::engine::EngineError> {
    let mut other = experiment.clone();
    other.agents = agents;
    if other.shape() != experiment.shape() {
        return Err(crate::engine::EngineError::Spec(crate::engine::spec::SpecError {
            field: "observe_others".into(),
            value: format!("{:?}", experiment.observe_others).to_lowercase(),
            rule: format!(
                "a policy evaluated with {agents} agent(s) must observe the others by density (or not at all): its inputs would change"
            ),
        }));
    }
    Ok(other)
}

/// Runs a whole experiment on `threads` threads.
pub fn run_experiment(experiment: &Experiment, threads: usize, hooks: &dyn RunHooks) -> Report {
    let started = Instant::now();
    let problem = experiment.problem();
    let mut runs =
        parallel_map((0..experiment.runs).collect(), threads, |_, i| train_run(&problem, experiment, i, hooks));
    let optima = optima(experiment);
    let summary = summarise(&mut runs, experiment, &optima);
    Report {
        experiment: experiment.clone(),
        optimal_average_steps: optima.single,
        optimal_two_agent_average_steps: optima.two,
        lower_bound_average_steps: optima.single_lower_bound,
        summary,
        runs,
        wall_seconds: started.elapsed().as_secs_f64(),
    }
}

/// Maps `f` over `items` on `threads` scoped threads, results in item order.
/// Work is handed out one item at a time, so give the longest items first.
pub fn parallel_map<T: Send, R: Send>(items: Vec<T>, threads: usize, f: impl Fn(usize, T) -> R + Sync) -> Vec<R> {
    let n = items.len();
    let slots: Vec<Mutex<Option<T>>> = items.into_iter().map(|t| Mutex::new(Some(t))).collect();
    let results: Vec<Mutex<Option<R>>> = (0..n).map(|_| Mutex::new(None)).collect();
    let next = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for _ in 0..threads.clamp(1, n.max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let item = slots[i].lock().ok().and_then(|mut s| s.take());
                    if let Some(item) = item {
                        let r = f(i, item);
                        if let Ok(mut slot) = results[i].lock() {
                            *slot = Some(r);
                        }
                    }
                }
            });
        }
    });
    results
        .into_iter()
        .map(|m| m.into_inner().ok().flatten().unwrap_or_else(|| unreachable!("every item was processed")))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(json: &str) -> Experiment {
        Experiment::from_json(json).unwrap_or_else(|e| panic!("{json}: {e}"))
    }

    /// The cache answers what the solvers answer, per map and team size.
    #[test]
    fn cached_optima_equal_the_solvers() {
        for json in [
            r#"{"map": "thesis-6x6", "agents": 2}"#,
            r#"{"map": "thesis-6x6"}"#,
            r#"{"map": "thesis-3x3", "agents": 2}"#,
            r##"{"map": {"rows": ["#..", ".#."]}, "agents": 2}"##,
        ] {
            let e = spec(json);
            let direct = compute_optima(&e.map(), e.agents == 2);
            assert_eq!(optima(&e), direct, "{json}");
            assert_eq!(optima(&e), direct, "{json}, asked again");
        }
        assert_eq!(optima(&spec(r#"{"map": "thesis-6x6", "agents": 2}"#)).two, Some(9809.0 / 1296.0));
        assert_eq!(optima(&spec(r#"{"map": "thesis-6x6"}"#)).two, None);
    }

    /// More maps than the bound: every answer still right.
    #[test]
    fn the_optima_cache_is_bounded() {
        for seed in 0..(OPTIMA_CACHE_MAPS as u64 + 20) {
            let e = spec(&format!(
                r#"{{"map": {{"generate": {{"width": 4, "height": 3, "blobs": 2, "seed": {seed}}}}}, "agents": 2}}"#
            ));
            assert_eq!(optima(&e), compute_optima(&e.map(), true));
            let held = OPTIMA.get().map_or(0, |c| c.lock().map_or(usize::MAX, |c| c.len()));
            assert!(held <= OPTIMA_CACHE_MAPS, "{held} maps held");
        }
    }
}
