//! `sweep reproduce`: the thesis's experiments with the thesis's settings
//! (Table 5.1's five single-agent variants, Table 5.2's four two-agent
//! experiments, on the three maps), beside the thesis's own numbers.
//!
//! The maps are reconstructions (maps/README.md): the optimal step
//! counts match the thesis exactly, the shapes are the best-fitting guess.

use std::time::Instant;

use serde::Serialize;

use crate::engine::experiment::{self, RunHooks, RunOutcome, Summary, parallel_map, train_run};
use crate::engine::spec::{Experiment, ExperimentSpec, OptimizerSpec};

/// The thesis's numbers for one row (None where the table has no column).
#[derive(Clone, Debug, Serialize)]
pub struct ThesisRow {
    pub mean_steps: f64,
    pub percent: f64,
    pub std_steps: f64,
    pub mean_discounted_return: Option<f64>,
    pub bad_runs: usize,
    pub policy_updates: f64,
    pub steps_during_learning: Option<f64>,
}

pub struct PlannedRow {
    pub table: &'static str,
    pub experiment_name: &'static str,
    pub map: &'static str,
    pub experiment: Experiment,
    pub thesis: ThesisRow,
}

#[derive(Clone, Debug, Serialize)]
pub struct ReproducedRow {
    pub table: &'static str,
    pub experiment: &'static str,
    pub map: &'static str,
    pub ours: Summary,
    pub thesis: ThesisRow,
    pub optimal_average_steps: Option<f64>,
    pub optimal_two_agent_average_steps: Option<f64>,
    /// Sum of the runs' wall times (runs of all rows share the threads).
    pub cpu_seconds: f64,
    pub spec: Experiment,
}

const MAPS: [&str; 3] = ["thesis-3x3", "thesis-6x6", "thesis-8x8"];

/// Table 5.1: (variant, episodes, baseline, per map: s, %, sigma, eta, bad, updates).
#[allow(clippy::type_complexity)]
const TABLE_5_1: [(&str, &str, &str, [(f64, f64, f64, f64, usize, f64); 3]); 5] = [
    (
        "not repeated MDP",
        "non_repeating",
        "none",
        [
            (3.5116, 13.0, 1.1, 6.0622, 3, 454.0),
            (18.5897, 23.0, 6.1, 7.6643, 6, 2638.0),
            (35.2840, 75.0, 5.8, 5.9194, 9, 6767.0),
        ],
    ),
    (
        "repeated MDP",
        "repeating",
        "none",
        [
            (3.1905, 3.0, 0.8, 6.1743, 0, 1360.0),
            (15.9797, 6.0, 3.1, 8.3064, 0, 4183.0),
            (26.5576, 32.0, 7.0, 7.3429, 0, 10000.0),
        ],
    ),
    (
        "subtracting previous eta",
        "repeating",
        "previous",
        [
            (3.1265, 0.5, 0.8, 6.1986, 0, 640.0),
            (15.6208, 3.0, 1.5, 8.3485, 1, 3117.0),
            (23.4456, 17.0, 5.0, 7.7796, 1, 10000.0),
        ],
    ),
    (
        "subtracting current eta",
        "repeating",
        "current",
        [
            (3.1466, 1.0, 0.8, 6.1955, 0, 618.0),
            (15.8327, 5.0, 2.4, 8.3343, 0, 2491.0),
            (22.4580, 12.0, 3.6, 7.9653, 3, 10000.0),
        ],
    ),
    (
        "subtracting filtered eta",
        "repeating",
        "filtered",
        [
            (3.1255, 0.5, 0.8, 6.1972, 0, 677.0),
            (15.9047, 5.0, 2.7, 8.3622, 1, 2864.0),
            (23.0316, 14.0, 4.0, 7.8475, 3, 10000.0),
        ],
    ),
];

/// Table 5.2: (experiment, reward, observe, per map: s, %, sigma, bad, updates, steps).
#[allow(clippy::type_complexity)]
const TABLE_5_2: [(&str, &str, &str, [(f64, f64, f64, usize, f64, f64); 3]); 4] = [
    (
        "two single agents",
        "local",
        "none",
        [
            (2.1972, 71.0, 0.82836, 0, 2858.0, 804_965.0),
            (12.8587, 85.0, 3.8241, 0, 2065.0, 1_048_960.0),
            (18.1709, 90.0, 6.2436, 0, 4307.0, 3_019_980.0),
        ],
    ),
    (
        "local reward",
        "local",
        "relative",
        [
            (2.2743, 73.0, 1.082, 0, 3576.0, 954_040.0),
            (11.4599, 76.0, 3.3501, 0, 2643.0, 1_330_340.0),
            (17.754, 88.0, 5.831, 0, 8650.0, 6_041_020.0),
        ],
    ),
    (
        "global reward",
        "global",
        "relative",
        [
            (2.0239, 65.0, 0.77097, 0, 4080.0, 1_018_780.0),
            (11.1330, 74.0, 3.0432, 0, 5050.0, 2_576_142.0),
            (14.6862, 73.0, 4.9414, 0, 5290.0, 3_691_220.0),
        ],
    ),
    (
        "combined reward",
        "combined",
        "relative",
        [
            (2.0134, 64.0, 0.75913, 0, 2083.0, 536_870.0),
            (10.6546, 71.0, 3.5539, 0, 4537.0, 2_265_100.0),
            (14.1348, 70.0, 3.5884, 0, 4403.0, 3_081_620.0),
        ],
    ),
];

/// Settings of `--quick`: enough to exercise every row in about a minute.
pub const QUICK_RUNS: usize = 2;
pub const QUICK_MAX_UPDATES: u64 = 300;
pub const QUICK_EVALUATION_EPISODES: usize = 200;

fn spec(map: &str, agents: usize, extra: serde_json::Value, quick: bool) -> Experiment {
    let mut doc = serde_json::json!({ "map": map, "agents": agents });
    if let (Some(d), Some(e)) = (doc.as_object_mut(), extra.as_object()) {
        d.extend(e.clone());
    }
    let mut spec: ExperimentSpec = serde_json::from_value(doc).unwrap_or_default();
    if quick {
        spec.runs = Some(QUICK_RUNS);
        spec.evaluation_episodes = Some(QUICK_EVALUATION_EPISODES);
        spec.optimizer = Some(OptimizerSpec { max_updates: Some(QUICK_MAX_UPDATES), ..Default::default() });
    }
    spec.resolve().unwrap_or_else(|e| unreachable!("built-in spec is valid: {e}"))
}

/// The 27 rows, in the thesis's order.
pub fn plan(quick: bool) -> Vec<PlannedRow> {
    let mut rows = Vec::new();
    for (name, episodes, baseline, numbers) in TABLE_5_1 {
        for (m, &(s, pct, sd, eta, bad, upd)) in numbers.iter().enumerate() {
            let extra = serde_json::json!({ "episodes": episodes, "baseline": baseline, "name": format!("5.1 {name} {}", MAPS[m]) });
            rows.push(PlannedRow {
                table: "5.1",
                experiment_name: name,
                map: MAPS[m],
                experiment: spec(MAPS[m], 1, extra, quick),
                thesis: ThesisRow {
                    mean_steps: s,
                    percent: pct,
                    std_steps: sd,
                    mean_discounted_return: Some(eta),
                    bad_runs: bad,
                    policy_updates: upd,
                    steps_during_learning: None,
                },
            });
        }
    }
    for (name, reward, observe, numbers) in TABLE_5_2 {
        for (m, &(s, pct, sd, bad, upd, steps)) in numbers.iter().enumerate() {
            let extra = serde_json::json!({ "reward": reward, "observe_others": observe, "name": format!("5.2 {name} {}", MAPS[m]) });
            rows.push(PlannedRow {
                table: "5.2",
                experiment_name: name,
                map: MAPS[m],
                experiment: spec(MAPS[m], 2, extra, quick),
                thesis: ThesisRow {
                    mean_steps: s,
                    percent: pct,
                    std_steps: sd,
                    mean_discounted_return: None,
                    bad_runs: bad,
                    policy_updates: upd,
                    steps_during_learning: Some(steps),
                },
            });
        }
    }
    rows
}

/// Runs every run of every row on one pool, the costliest first.
pub fn run(plan: &[PlannedRow], threads: usize, hooks: &dyn RunHooks) -> Vec<ReproducedRow> {
    let problems: Vec<_> = plan.iter().map(|r| r.experiment.problem()).collect();
    let mut jobs: Vec<(usize, usize)> =
        plan.iter().enumerate().flat_map(|(i, r)| (0..r.experiment.runs).map(move |j| (i, j))).collect();
    let cost = |&(i, _): &(usize, usize)| {
        let e = &plan[i].experiment;
        (e.steps_per_estimate * e.agents) as u64 * e.optimizer.max_updates * e.hidden as u64
    };
    jobs.sort_by_key(|j| std::cmp::Reverse(cost(j)));
    let outcomes: Vec<(usize, RunOutcome, f64)> = parallel_map(jobs, threads, |_, (i, j)| {
        let started = Instant::now();
        let outcome = train_run(&problems[i], &plan[i].experiment, j, hooks);
        (i, outcome, started.elapsed().as_secs_f64())
    });
    plan.iter()
        .enumerate()
        .map(|(i, row)| {
            let mut runs: Vec<RunOutcome> = outcomes.iter().filter(|o| o.0 == i).map(|o| o.1.clone()).collect();
            runs.sort_by_key(|r| r.index);
            let cpu_seconds = outcomes.iter().filter(|o| o.0 == i).map(|o| o.2).sum();
            let optima = experiment::optima(&row.experiment);
            let ours = experiment::summarise(&mut runs, &row.experiment, &optima);
            ReproducedRow {
                table: row.table,
                experiment: row.experiment_name,
                map: row.map,
                ours,
                thesis: row.thesis.clone(),
                optimal_average_steps: optima.single,
                optimal_two_agent_average_steps: optima.two,
                cpu_seconds,
                spec: row.experiment.clone(),
            }
        })
        .collect()
}
