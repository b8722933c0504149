//! `sweep reproduce --beyond`: for each map and team size, the thesis's best
//! published row beside sweep's recommended settings (`examples/beyond/`),
//! same maps, same evaluation, 10 runs each; then the teams table (8x8
//! policies trained with two robots or with mixed teams, evaluated with 1,
//! 2, 4 and 8 robots beside the policy trained for each size alone); then
//! policies trained on generated maps, on maps they never saw
//! ([`unseen`](crate::studies::unseen)).

use std::time::Instant;

use serde::Serialize;

use crate::engine::experiment::{
    self, RunHooks, RunOutcome, Summary, evaluate_with_agents, parallel_map, run_experiment, train_run,
};
use crate::engine::optimal;
use crate::engine::spec::Experiment;
use crate::studies::fields::{self, FieldRow};
use crate::studies::reproduce::{self, ThesisRow};
use crate::studies::unseen::{self, UnseenRow};

/// Label of the best-policy rows.
pub const RECOMMENDED_LABEL: &str = "sweep recommended";
/// Label of the rows that spend the fewest steps during learning.
pub const ONLINE_LABEL: &str = "sweep online";

/// sweep's rows, grouped by (map, robots) in thesis order: the recommended
/// spec (best policy) and the online spec (fewest steps during learning;
/// for one robot within the thesis's steps). Also in `examples/beyond/`.
pub const RECOMMENDED: [(&str, usize, &str, &str); 12] = [
    ("thesis-3x3", 1, RECOMMENDED_LABEL, include_str!("../../examples/beyond/3x3-1.json")),
    ("thesis-3x3", 1, ONLINE_LABEL, include_str!("../../examples/beyond/3x3-1-online.json")),
    ("thesis-6x6", 1, RECOMMENDED_LABEL, include_str!("../../examples/beyond/6x6-1.json")),
    ("thesis-6x6", 1, ONLINE_LABEL, include_str!("../../examples/beyond/6x6-1-online.json")),
    ("thesis-8x8", 1, RECOMMENDED_LABEL, include_str!("../../examples/beyond/8x8-1.json")),
    ("thesis-8x8", 1, ONLINE_LABEL, include_str!("../../examples/beyond/8x8-1-online.json")),
    ("thesis-3x3", 2, RECOMMENDED_LABEL, include_str!("../../examples/beyond/3x3-2.json")),
    ("thesis-3x3", 2, ONLINE_LABEL, include_str!("../../examples/beyond/3x3-2-online.json")),
    ("thesis-6x6", 2, RECOMMENDED_LABEL, include_str!("../../examples/beyond/6x6-2.json")),
    ("thesis-6x6", 2, ONLINE_LABEL, include_str!("../../examples/beyond/6x6-2-online.json")),
    ("thesis-8x8", 2, RECOMMENDED_LABEL, include_str!("../../examples/beyond/8x8-2.json")),
    ("thesis-8x8", 2, ONLINE_LABEL, include_str!("../../examples/beyond/8x8-2-online.json")),
];

/// Policies trained with mixed team sizes, for the generalisation table:
/// Adam with teams of 1, 2 and 4; the bigger fields' recipe (PPO, nearest
/// targets) and the two-robot one (OLPOMDP, global rewards) with teams of 1,
/// 2, 4 and 8.
pub const MIXED: &str = include_str!("../../examples/beyond/8x8-mixed.json");
pub const ANY_TEAM_PPO: &str = include_str!("../../examples/beyond/8x8-any-team-ppo.json");
pub const ANY_TEAM: &str = include_str!("../../examples/beyond/8x8-any-team.json");

/// The teams table's yardsticks for 4 and 8 robots: the two-robot recipe
/// trained with that team alone (for 1 and 2 robots, the 8x8 rows above).
pub const SPECIALISTS: [(usize, &str); 2] =
    [(4, include_str!("../../examples/beyond/8x8-4.json")), (8, include_str!("../../examples/beyond/8x8-8.json"))];

/// Team sizes the teams table evaluates each policy with.
pub const GENERALISE_TO: [usize; 4] = [1, 2, 4, 8];

pub struct BeyondPlan {
    pub map: &'static str,
    pub agents: usize,
    pub label: &'static str,
    /// The thesis's best row for this map and team size (lowest %).
    pub thesis_variant: &'static str,
    pub thesis: ThesisRow,
    pub experiment: Experiment,
}

#[derive(Clone, Debug, Serialize)]
pub struct BeyondRow {
    pub map: &'static str,
    pub agents: usize,
    /// Which of sweep's specs ("sweep recommended", "sweep online").
    pub label: &'static str,
    pub thesis_variant: &'static str,
    pub thesis: ThesisRow,
    pub ours: Summary,
    pub optimal_average_steps: Option<f64>,
    pub optimal_two_agent_average_steps: Option<f64>,
    /// Wall time of the row, its runs spread over all threads.
    pub wall_seconds: f64,
    pub spec: Experiment,
}

/// One team size for a policy trained with others: means over its good runs.
#[derive(Clone, Debug, Serialize)]
pub struct GeneraliseRow {
    pub agents: usize,
    pub mean_steps: f64,
    pub percent_of_single_agent: f64,
    pub capped_episodes: usize,
    /// Against the policy trained for this team size alone (teams table).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub percent_of_specialist: Option<f64>,
}

/// The policy trained for one team size alone, on the teams table's map.
#[derive(Clone, Debug, Serialize)]
pub struct Specialist {
    pub agents: usize,
    /// The spec's name.
    pub name: String,
    pub runs: usize,
    pub bad_runs: usize,
    pub mean_steps: f64,
    pub mean_steps_during_learning: f64,
    pub wall_seconds: f64,
}

/// One trained policy evaluated with several team sizes.
#[derive(Clone, Debug, Serialize)]
pub struct GeneraliseSet {
    /// The spec's name.
    pub name: String,
    pub trained_with: Vec<usize>,
    pub runs: usize,
    pub bad_runs: usize,
    pub mean_steps_during_learning: f64,
    pub wall_seconds: f64,
    pub rows: Vec<GeneraliseRow>,
}

#[derive(Clone, Debug, Serialize)]
pub struct BeyondReport {
    pub quick: bool,
    /// The base seed every spec ran with, when not its own.
    pub seed: Option<u64>,
    pub threads: usize,
    pub rows: Vec<BeyondRow>,
    pub generalisation_map: &'static str,
    pub generalisation: Vec<GeneraliseSet>,
    /// One policy per team size, each trained with that team alone.
    pub team_specialists: Vec<Specialist>,
    /// Policies trained on generated maps, on maps they never saw.
    pub unseen: Vec<UnseenRow>,
    /// One policy per bigger field with each team size.
    pub fields: Vec<FieldRow>,
}

fn recommended(map: &str, agents: usize, text: &str, quick: bool) -> Experiment {
    let mut e = Experiment::from_json(text).unwrap_or_else(|e| unreachable!("built-in spec {map} x{agents}: {e}"));
    if quick {
        shorten(&mut e);
    }
    e
}

/// A built-in map-distribution spec (`what` names it in the impossible
/// error); in quick mode shortened like the other rows, with at most
/// `held_out` held-out maps and episodes per map.
pub fn distribution_spec(what: &str, text: &str, quick: bool, held_out: usize) -> Experiment {
    let mut e = Experiment::from_json(text).unwrap_or_else(|e| unreachable!("built-in spec {what}: {e}"));
    if quick {
        shorten(&mut e);
        if let Some(d) = e.map_distribution.as_mut() {
            d.held_out_maps = d.held_out_maps.min(held_out);
            d.held_out_episodes = d.held_out_episodes.min(held_out);
        }
    }
    e
}

/// Quick mode: fewer runs, updates and evaluation episodes.
pub fn shorten(e: &mut Experiment) {
    e.runs = reproduce::QUICK_RUNS;
    e.evaluation_episodes = reproduce::QUICK_EVALUATION_EPISODES;
    let full = e.optimizer.max_updates;
    e.optimizer.max_updates = full.min(reproduce::QUICK_MAX_UPDATES);
    // The entropy bonus anneals over the same share of the shorter run.
    if let Some(bonus) = e.optimizer.entropy.as_mut() {
        bonus.anneal_updates = bonus.anneal_updates.map(|n| (n * e.optimizer.max_updates / full).max(1));
    }
    // So does the warm start by imitation.
    if let Some(ppo) = e.optimizer.ppo.as_mut().filter(|p| p.imitation_updates > 0) {
        ppo.imitation_updates = (ppo.imitation_updates * e.optimizer.max_updates / full).max(1);
    }
}

pub fn plan(quick: bool) -> Vec<BeyondPlan> {
    let thesis = reproduce::plan(true);
    RECOMMENDED
        .iter()
        .map(|&(map, agents, label, text)| {
            let table = if agents == 1 { "5.1" } else { "5.2" };
            let best = thesis
                .iter()
                .filter(|r| r.map == map && r.table == table)
                .min_by(|a, b| a.thesis.percent.total_cmp(&b.thesis.percent))
                .unwrap_or_else(|| unreachable!("every map has thesis rows"));
            BeyondPlan {
                map,
                agents,
                label,
                thesis_variant: best.experiment_name,
                thesis: best.thesis.clone(),
                experiment: recommended(map, agents, text, quick),
            }
        })
        .collect()
}

/// The tables of `sweep reproduce --beyond`, each of which can run alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Table {
    /// sweep's specs beside the thesis's best rows.
    Recommended,
    /// Policies with other team sizes than they trained with, beside the
    /// policy trained for each size alone (alone, it runs the two 8x8 rows
    /// of `Recommended` it needs: one robot online, two recommended).
    Teams,
    /// Policies trained on generated 8x8 maps, on maps they never saw.
    Unseen,
    /// One policy per bigger field, with 1, 2, 4 and 8 robots.
    Fields,
}

impl Table {
    pub const ALL: [Table; 4] = [Table::Recommended, Table::Teams, Table::Unseen, Table::Fields];
}

/// What `sweep reproduce --beyond` runs.
#[derive(Clone, Copy, Debug)]
pub struct Options<'a> {
    pub quick: bool,
    pub tables: &'a [Table],
    /// Every spec's base seed instead of its own (runs use seed, seed + 1,
    /// ...): 11 gives the seeds-11–20 check of 10-run rows.
    pub seed: Option<u64>,
}

impl Options<'_> {
    fn reseeded(&self, mut e: Experiment) -> Experiment {
        if let Some(seed) = self.seed {
            e.seed = seed;
        }
        e
    }

    fn plan(&self) -> Vec<BeyondPlan> {
        let all = self.tables.contains(&Table::Recommended);
        if !all && !self.tables.contains(&Table::Teams) {
            return Vec::new();
        }
        let teams_needs = |p: &BeyondPlan| {
            p.map == "thesis-8x8"
                && ((p.agents == 1 && p.label == ONLINE_LABEL) || (p.agents == 2 && p.label == RECOMMENDED_LABEL))
        };
        plan(self.quick)
            .into_iter()
            .filter(|p| all || teams_needs(p))
            .map(|mut p| {
                p.experiment = self.reseeded(p.experiment);
                p
            })
            .collect()
    }

    fn mixed(&self) -> Vec<Experiment> {
        if !self.tables.contains(&Table::Teams) {
            return Vec::new();
        }
        [MIXED, ANY_TEAM_PPO, ANY_TEAM]
            .iter()
            .map(|text| self.reseeded(recommended("thesis-8x8", 2, text, self.quick)))
            .collect()
    }

    fn specialists(&self) -> Vec<Experiment> {
        if !self.tables.contains(&Table::Teams) {
            return Vec::new();
        }
        SPECIALISTS.iter().map(|&(n, text)| self.reseeded(recommended("thesis-8x8", n, text, self.quick))).collect()
    }

    fn unseen(&self) -> Vec<Experiment> {
        if !self.tables.contains(&Table::Unseen) {
            return Vec::new();
        }
        unseen::plan(self.quick).into_iter().map(|e| self.reseeded(e)).collect()
    }

    fn fields(&self) -> Vec<Experiment> {
        if !self.tables.contains(&Table::Fields) {
            return Vec::new();
        }
        fields::plan(self.quick).into_iter().map(|e| self.reseeded(e)).collect()
    }
}

/// Every spec `options` will train, for a progress meter's total.
pub fn experiments(options: &Options) -> Vec<Experiment> {
    let mut all: Vec<Experiment> = options.plan().into_iter().map(|p| p.experiment).collect();
    all.extend(options.specialists());
    all.extend(options.mixed());
    all.extend(options.unseen());
    all.extend(options.fields());
    all
}

/// Runs the selected tables in order. Rows run one after the other (so each
/// row's wall time is its own), each row's runs over all threads.
pub fn run(options: &Options, threads: usize, hooks: &dyn RunHooks) -> BeyondReport {
    let mut rows = Vec::new();
    let mut two_robot_8x8: Option<(Experiment, Vec<RunOutcome>)> = None;
    for p in &options.plan() {
        let started = Instant::now();
        let problem = p.experiment.problem();
        let mut runs: Vec<RunOutcome> = parallel_map((0..p.experiment.runs).collect(), threads, |_, i| {
            train_run(&problem, &p.experiment, i, hooks)
        });
        let optima = experiment::optima(&p.experiment);
        let ours = experiment::summarise(&mut runs, &p.experiment, &optima);
        rows.push(BeyondRow {
            map: p.map,
            agents: p.agents,
            label: p.label,
            thesis_variant: p.thesis_variant,
            thesis: p.thesis.clone(),
            ours,
            optimal_average_steps: optima.single,
            optimal_two_agent_average_steps: optima.two,
            wall_seconds: started.elapsed().as_secs_f64(),
            spec: p.experiment.clone(),
        });
        if p.map == "thesis-8x8" && p.agents == 2 && p.label == RECOMMENDED_LABEL {
            two_robot_8x8 = Some((p.experiment.clone(), runs));
        }
    }
    let team_specialists = specialists(options, &rows, threads, hooks);
    let mut generalisation = Vec::new();
    let mixed_sets = options.mixed();
    if let Some((e, runs)) = two_robot_8x8.filter(|_| !mixed_sets.is_empty()) {
        let row = rows.iter().find(|r| r.map == "thesis-8x8" && r.agents == 2 && r.label == RECOMMENDED_LABEL);
        generalisation.push(GeneraliseSet {
            name: e.label(),
            trained_with: vec![2],
            runs: runs.len(),
            bad_runs: runs.iter().filter(|r| r.bad).count(),
            mean_steps_during_learning: row.map_or(f64::NAN, |r| r.ours.mean_steps_during_learning),
            wall_seconds: row.map_or(0.0, |r| r.wall_seconds),
            rows: generalise(&e, &runs, &GENERALISE_TO, threads),
        });
    }
    // The same task trained with mixed teams, one team size per rollout.
    for mixed in &mixed_sets {
        let report = run_experiment(mixed, threads, hooks);
        generalisation.push(GeneraliseSet {
            name: mixed.label(),
            trained_with: mixed.train_agents.clone(),
            runs: report.summary.runs,
            bad_runs: report.summary.bad_runs,
            mean_steps_during_learning: report.summary.mean_steps_during_learning,
            wall_seconds: report.wall_seconds,
            rows: generalise(mixed, &report.runs, &GENERALISE_TO, threads),
        });
    }
    for row in generalisation.iter_mut().flat_map(|set| set.rows.iter_mut()) {
        row.percent_of_specialist =
            team_specialists.iter().find(|s| s.agents == row.agents).map(|s| 100.0 * row.mean_steps / s.mean_steps);
    }
    let unseen = unseen::run(&options.unseen(), threads, hooks);
    // Logged as it goes: the 32x32 rows alone take the better part of an hour.
    let log_row = |row: &FieldRow| {
        if let Ok(line) = serde_json::to_string(row) {
            eprintln!("fields row {line}");
        }
    };
    let fields = fields::run(&options.fields(), threads, hooks, &log_row);
    BeyondReport {
        quick: options.quick,
        seed: options.seed,
        threads,
        rows,
        generalisation_map: "thesis-8x8",
        generalisation,
        team_specialists,
        unseen,
        fields,
    }
}

/// The policy for each team size trained alone: for 1 and 2 robots the best
/// 8x8 row of the table above, for 4 and 8 the [`SPECIALISTS`] specs.
fn specialists(options: &Options, rows: &[BeyondRow], threads: usize, hooks: &dyn RunHooks) -> Vec<Specialist> {
    let specs = options.specialists();
    if specs.is_empty() {
        return Vec::new();
    }
    let mut out: Vec<Specialist> = [1, 2]
        .iter()
        .filter_map(|&n| {
            rows.iter()
                .filter(|r| r.map == "thesis-8x8" && r.agents == n)
                .min_by(|a, b| a.ours.mean_steps.total_cmp(&b.ours.mean_steps))
        })
        .map(|r| Specialist {
            agents: r.agents,
            name: r.spec.label(),
            runs: r.ours.runs,
            bad_runs: r.ours.bad_runs,
            mean_steps: r.ours.mean_steps,
            mean_steps_during_learning: r.ours.mean_steps_during_learning,
            wall_seconds: r.wall_seconds,
        })
        .collect();
    for e in &specs {
        let report = run_experiment(e, threads, hooks);
        out.push(Specialist {
            agents: e.agents,
            name: e.label(),
            runs: report.summary.runs,
            bad_runs: report.summary.bad_runs,
            mean_steps: report.summary.mean_steps,
            mean_steps_during_learning: report.summary.mean_steps_during_learning,
            wall_seconds: report.wall_seconds,
        });
    }
    out
}

/// Each good run's policy with each of `sizes` robots on the spec's map, the
/// runs' own evaluation seeds (all runs when every run is bad).
pub fn generalise(e: &Experiment, runs: &[RunOutcome], sizes: &[usize], threads: usize) -> Vec<GeneraliseRow> {
    let single = optimal::single_agent_average(&e.map()).map(|a| a.value()).unwrap_or(f64::NAN);
    let good: Vec<&RunOutcome> = runs.iter().filter(|r| !r.bad).collect();
    let good = if good.is_empty() { runs.iter().collect() } else { good };
    sizes
        .iter()
        .map(|&n| {
            let stats: Vec<(f64, usize)> = parallel_map(good.clone(), threads, |_, r| {
                match evaluate_with_agents(e, &r.theta, n, e.run_seed(r.index)) {
                    Ok((sampled, _)) => (sampled.mean_steps, sampled.capped_episodes),
                    Err(_) => (f64::NAN, 0),
                }
            });
            let mean = stats.iter().map(|s| s.0).sum::<f64>() / stats.len().max(1) as f64;
            GeneraliseRow {
                agents: n,
                mean_steps: mean,
                percent_of_single_agent: 100.0 * mean / single,
                capped_episodes: stats.iter().map(|s| s.1).sum(),
                percent_of_specialist: None,
            }
        })
        .collect()
}
