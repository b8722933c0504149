//! The "maps never seen" table of `sweep reproduce --beyond`: policies
//! trained on generated 8x8-class maps (`examples/beyond/generated-*.json`),
//! measured on their held-out maps and on the thesis maps, none of which
//! they trained on.

use std::time::Instant;

use serde::Serialize;

use crate::engine::distribution::HeldOutSummary;
use crate::engine::experiment::{self, RunHooks, RunOutcome, evaluate_policy, parallel_map, train_run};
use crate::engine::spec::{Experiment, MapSource};
use crate::studies::beyond;

/// The specs, by team size.
pub const UNSEEN: [(usize, &str); 2] = [
    (1, include_str!("../../examples/beyond/generated-8x8-1.json")),
    (2, include_str!("../../examples/beyond/generated-8x8-2.json")),
];

/// Thesis maps every policy is evaluated on besides its held-out maps.
pub const THESIS_MAPS: [&str; 3] = ["thesis-3x3", "thesis-6x6", "thesis-8x8"];

/// One policy on one thesis map: means over the counted runs.
#[derive(Clone, Debug, Serialize)]
pub struct ThesisMapRow {
    pub map: &'static str,
    pub mean_steps: f64,
    /// The exact optimum for the team (one or two robots).
    pub optimum: Option<f64>,
    pub percent_of_optimum: Option<f64>,
    pub capped_episodes: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct UnseenRow {
    pub agents: usize,
    pub runs: usize,
    pub bad_runs: usize,
    pub mean_steps_during_learning: f64,
    pub wall_seconds: f64,
    pub held_out: Option<HeldOutSummary>,
    pub thesis_maps: Vec<ThesisMapRow>,
    pub spec: Experiment,
}

/// The specs, shortened like the other rows in quick mode.
pub fn plan(quick: bool) -> Vec<Experiment> {
    UNSEEN.iter().map(|&(agents, text)| beyond::distribution_spec(&format!("x{agents}"), text, quick, 20)).collect()
}

/// Trains each spec's runs over all threads, then evaluates every counted
/// run's policy on the thesis maps.
pub fn run(plan: &[Experiment], threads: usize, hooks: &dyn RunHooks) -> Vec<UnseenRow> {
    plan.iter()
        .map(|e| {
            let started = Instant::now();
            let problem = e.problem();
            let mut runs: Vec<RunOutcome> =
                parallel_map((0..e.runs).collect(), threads, |_, i| train_run(&problem, e, i, hooks));
            let summary = experiment::summarise(&mut runs, e, &experiment::optima(e));
            let good: Vec<&RunOutcome> = runs.iter().filter(|r| !r.bad).collect();
            let good = if good.is_empty() { runs.iter().collect() } else { good };
            let thesis_maps = THESIS_MAPS.iter().map(|&map| on_thesis_map(e, map, &good, threads)).collect();
            UnseenRow {
                agents: e.agents,
                runs: summary.runs,
                bad_runs: summary.bad_runs,
                mean_steps_during_learning: summary.mean_steps_during_learning,
                wall_seconds: started.elapsed().as_secs_f64(),
                held_out: summary.held_out,
                thesis_maps,
                spec: e.clone(),
            }
        })
        .collect()
}

fn on_thesis_map(e: &Experiment, map: &'static str, runs: &[&RunOutcome], threads: usize) -> ThesisMapRow {
    let on_map = e.on_map(MapSource::Preset(map.to_string()), e.agents);
    let problem = on_map.problem();
    let stats = parallel_map(runs.to_vec(), threads, |_, r| {
        match evaluate_policy(&problem, &on_map, e.run_seed(r.index), &r.theta, None) {
            Ok((sampled, _)) => (sampled.mean_steps, sampled.capped_episodes),
            Err(_) => unreachable!("no stop flag to raise"),
        }
    });
    let mean_steps = stats.iter().map(|s| s.0).sum::<f64>() / stats.len().max(1) as f64;
    let optimum = experiment::optima(&on_map).for_team(e.agents);
    ThesisMapRow {
        map,
        mean_steps,
        optimum,
        percent_of_optimum: optimum.map(|o| 100.0 * mean_steps / o),
        capped_episodes: stats.iter().map(|s| s.1).sum(),
    }
}
