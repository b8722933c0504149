//! The "bigger fields" table of `sweep reproduce --beyond`: on 16x16 and
//! 32x32 generated maps, one policy per field size trained with teams of
//! 1, 2, 4 and 8 robots (`examples/beyond/field-*.json`), then each team
//! size on the held-out maps beside the lawnmower, the greedy oracle and
//! the team's lower bound on the same maps.

use std::time::Instant;

use serde::Serialize;

use crate::engine::distribution::{HeldOutResult, HeldOutSummary, evaluate_held_out, summarise_held_out};
use crate::engine::experiment::{self, RunHooks, RunOutcome, parallel_map, train_run};
use crate::engine::spec::Experiment;
use crate::studies::beyond;

/// The specs, by field side.
pub const FIELDS: [(usize, &str); 2] = [
    (16, include_str!("../../examples/beyond/field-16x16.json")),
    (32, include_str!("../../examples/beyond/field-32x32.json")),
];

/// Team sizes every field policy is measured with.
pub const TEAMS: [usize; 4] = [1, 2, 4, 8];

/// One field policy with one team size on the held-out maps.
#[derive(Clone, Debug, Serialize)]
pub struct FieldRow {
    pub width: usize,
    pub height: usize,
    pub agents: usize,
    /// The team sizes the policy trained with.
    pub trained_with: Vec<usize>,
    pub runs: usize,
    pub bad_runs: usize,
    pub mean_steps_during_learning: f64,
    /// Wall time of the training (shared by the field's rows) and of this
    /// row's evaluation.
    pub training_wall_seconds: f64,
    pub evaluation_wall_seconds: f64,
    pub held_out: Option<HeldOutSummary>,
}

/// The specs, shortened like the other rows in quick mode.
pub fn plan(quick: bool) -> Vec<Experiment> {
    FIELDS.iter().map(|&(side, text)| beyond::distribution_spec(&format!("{side}"), text, quick, 10)).collect()
}

/// Trains each field's runs over all threads, then measures every counted
/// run's policy with each team size on the held-out maps; `on_row` sees
/// each row as soon as it is measured (a long table reports as it goes).
pub fn run(plan: &[Experiment], threads: usize, hooks: &dyn RunHooks, on_row: &dyn Fn(&FieldRow)) -> Vec<FieldRow> {
    let mut rows = Vec::new();
    for e in plan {
        let started = Instant::now();
        let problem = e.problem();
        let mut runs: Vec<RunOutcome> =
            parallel_map((0..e.runs).collect(), threads, |_, i| train_run(&problem, e, i, hooks));
        let summary = experiment::summarise(&mut runs, e, &experiment::optima(e));
        let training_wall_seconds = started.elapsed().as_secs_f64();
        let good: Vec<&RunOutcome> = runs.iter().filter(|r| !r.bad).collect();
        let good = if good.is_empty() { runs.iter().collect() } else { good };
        let (width, height) = e.map_distribution.map_or((0, 0), |d| (d.width, d.height));
        for agents in TEAMS {
            let started = Instant::now();
            let mut team = e.clone();
            team.agents = agents;
            let results: Vec<Vec<HeldOutResult>> = parallel_map(good.clone(), threads, |_, r| {
                if agents == e.agents {
                    return r.held_out.clone();
                }
                evaluate_held_out(&team, &r.theta, e.run_seed(r.index), None)
                    .unwrap_or_else(|_| unreachable!("no stop flag to raise"))
            });
            let lists: Vec<&[HeldOutResult]> = results.iter().map(Vec::as_slice).collect();
            let row = FieldRow {
                width,
                height,
                agents,
                trained_with: if e.train_agents.is_empty() { vec![e.agents] } else { e.train_agents.clone() },
                runs: summary.runs,
                bad_runs: summary.bad_runs,
                mean_steps_during_learning: summary.mean_steps_during_learning,
                training_wall_seconds,
                evaluation_wall_seconds: started.elapsed().as_secs_f64(),
                held_out: summarise_held_out(&team, &lists),
            };
            on_row(&row);
            rows.push(row);
        }
    }
    rows
}
