//! The commands that run here, without a server: the maps and their exact
//! optima, training a spec file, and the thesis studies.

use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::{Context, Result, bail};
use serde_json::json;

use super::{exit, print_json, progress, table};
use crate::engine::env::Rewards;
use crate::engine::experiment::{RunHooks, run_experiment};
use crate::engine::map::{Map, PRESETS};
use crate::engine::optimal;
use crate::engine::spec::Experiment;
use crate::engine::train::CurvePoint;
use crate::studies::beyond::{Options, experiments};
use crate::studies::reproduce;

pub(super) fn maps(json: bool) -> Result<()> {
    let mut list = Vec::new();
    for (name, _) in PRESETS {
        let map = Map::preset(name).context("preset map")?;
        let opt = optimal::single_agent_average(&map)?;
        list.push(json!({
            "name": name, "width": map.width(), "height": map.height(),
            "targets": map.target_count(), "rows": map.rows(),
            "optimal_average_steps": opt.value(),
        }));
        if !json {
            println!(
                "{name}  {}x{}  {} targets  optimal {:.4} steps",
                map.width(),
                map.height(),
                map.target_count(),
                opt.value()
            );
            for row in map.rows() {
                println!("    {row}");
            }
        }
    }
    if json {
        print_json(&json!({ "maps": list }))?;
    }
    Ok(())
}

/// A preset name, or else a file path.
pub fn load_map(arg: &str) -> Result<Map> {
    if let Some(map) = Map::preset(arg) {
        return Ok(map);
    }
    // A spec's map value inline, e.g. a generated map:
    // '{"generate": {"width": 16, "height": 16, "seed": 3}}'.
    if arg.trim_start().starts_with('{') {
        let spec = format!(r#"{{"map": {arg}}}"#);
        return Experiment::from_json(&spec).map(|e| e.map()).map_err(|e| anyhow::anyhow!("--map: {e}"));
    }
    let text = std::fs::read_to_string(arg)
        .with_context(|| format!("{arg:?} is neither a preset ({}) nor a readable file", preset_names()))?;
    Map::parse(&text).with_context(|| format!("map file {arg}"))
}

pub(super) fn preset_names() -> String {
    PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
}

pub(super) fn optimal_cmd(map_arg: &str, agents: usize, beta: Option<f64>, json: bool) -> Result<()> {
    match beta {
        Some(b) if agents != 1 => bail!("--beta {b}: the discounted solver handles one agent"),
        Some(b) if !(b > 0.0 && b <= 1.0) => bail!("--beta {b}: must be in (0, 1]"),
        _ => {}
    }
    let map = load_map(map_arg)?;
    let avg = match agents {
        1 => optimal::single_agent_average(&map)?,
        2 => optimal::two_agent_average(&map)?,
        n => bail!("--agents {n}: the exact solver handles 1 or 2 agents"),
    };
    let single = optimal::single_agent_average(&map)?;
    let mut doc = json!({
        "map": map_arg, "agents": agents,
        "optimal_average_steps": avg.value(),
        "total_steps": avg.total_steps, "starts": avg.starts,
    });
    if agents == 2 {
        doc["percent_of_single_agent"] = json!(100.0 * avg.value() / single.value());
    }
    let discounted = match beta {
        Some(b) => Some((b, optimal::discounted_optimum(&map, &Rewards::default(), b)?)),
        None => None,
    };
    if let Some((b, d)) = discounted {
        doc["discounted"] = json!({
            "beta": b, "optimal_average_return": d.average_return,
            "average_steps_of_that_policy": d.average_steps,
            "percent_above_optimal_steps": 100.0 * (d.average_steps / single.value() - 1.0),
        });
    }
    if json {
        return print_json(&doc);
    }
    println!(
        "{map_arg}, {agents} agent(s): optimal average {:.4} steps (= {}/{})",
        avg.value(),
        avg.total_steps,
        avg.starts
    );
    if agents == 2 {
        println!("  {:.1} % of the optimal single agent's {:.4}", 100.0 * avg.value() / single.value(), single.value());
    }
    if let Some((b, d)) = discounted {
        println!(
            "  beta {b}: optimal eta_beta {:.4}; the policy attaining it takes {:.4} steps ({:+.2} % above optimal)",
            d.average_return,
            d.average_steps,
            100.0 * (d.average_steps / single.value() - 1.0)
        );
    }
    Ok(())
}

/// Progress fed by policy updates of all runs.
struct Progress {
    meter: progress::Meter,
    seen: Mutex<u64>,
}

impl Progress {
    fn new(total_updates: u64, label: &str) -> Progress {
        Progress { meter: progress::Meter::new(total_updates, "updates (max)", label), seen: Mutex::new(0) }
    }
}

impl RunHooks for Progress {
    fn on_update(&self, _run: usize, _point: &CurvePoint) {
        if let Ok(mut seen) = self.seen.lock() {
            *seen += 1;
            if *seen % 64 == 0 {
                self.meter.set_position(*seen);
            }
        }
    }
}

pub(super) fn read_text(path: &PathBuf) -> Result<String> {
    if path.as_os_str() == "-" {
        Ok(std::io::read_to_string(std::io::stdin())?)
    } else {
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
    }
}

/// A sweep trained locally: every child in turn, then one comparison table.
pub(super) fn train_sweep(
    path: &std::path::Path,
    children: Vec<crate::engine::variants::Child>,
    json: bool,
    threads: usize,
) -> Result<()> {
    let mut reports = Vec::with_capacity(children.len());
    for child in &children {
        let e = &child.experiment;
        let progress = Progress::new(e.runs as u64 * e.optimizer.max_updates, &child.label);
        reports.push(run_experiment(e, threads, &progress));
        progress.meter.finish();
    }
    if json {
        let docs: Vec<_> =
            children.iter().zip(&reports).map(|(c, r)| json!({ "label": c.label, "report": r })).collect();
        return print_json(&json!({ "sweep": path.display().to_string(), "children": docs }));
    }
    println!("{}", table::sweep(&children, &reports));
    Ok(())
}

pub(super) fn train(path: &PathBuf, json: bool, curves: bool, team_sizes: &[usize], threads: usize) -> Result<()> {
    let text = read_text(path)?;
    if let Ok(doc) = serde_json::from_str::<serde_json::Value>(&text) {
        let children = crate::engine::variants::expand(&doc)
            .map_err(|e| anyhow::anyhow!("invalid sweep {}: {e}", path.display()))?;
        if let Some(children) = children {
            if !team_sizes.is_empty() {
                return Err(exit::fail(exit::Exit::Invalid, "--team-sizes: takes one spec, not a sweep"));
            }
            return train_sweep(path, children, json, threads);
        }
    }
    let experiment = Experiment::from_json(&text)
        .map_err(|e| exit::fail(exit::Exit::Invalid, format!("invalid spec {}: {e}", path.display())))?;
    check_team_sizes(&experiment, team_sizes)?;
    let progress = Progress::new(experiment.runs as u64 * experiment.optimizer.max_updates, &experiment.label());
    let report = run_experiment(&experiment, threads, &progress);
    progress.meter.finish();
    let teams = (!team_sizes.is_empty())
        .then(|| crate::studies::beyond::generalise(&experiment, &report.runs, team_sizes, threads));
    if json {
        let mut doc = serde_json::to_value(&report)?;
        if curves {
            doc["curves"] = serde_json::to_value(report.runs.iter().map(|r| &r.curve).collect::<Vec<_>>())?;
        }
        if let Some(rows) = &teams {
            doc["team_sizes"] = serde_json::to_value(rows)?;
        }
        return print_json(&doc);
    }
    println!("{}", table::report(&report));
    if let Some(rows) = &teams {
        println!("\nEach good run's policy with other team sizes on the same map:\n{}", table::team_sizes(rows));
    }
    Ok(())
}

/// Refuses, before any training, team sizes the policy cannot be run with.
fn check_team_sizes(experiment: &Experiment, team_sizes: &[usize]) -> Result<()> {
    let max = crate::engine::spec::MAX_AGENTS;
    for &n in team_sizes {
        if !(1..=max).contains(&n) {
            return Err(exit::fail(exit::Exit::Invalid, format!("--team-sizes {n}: must be between 1 and {max}")));
        }
        crate::engine::experiment::with_agents(experiment, n)
            .map_err(|e| exit::fail(exit::Exit::Invalid, format!("--team-sizes {n}: {e}")))?;
    }
    Ok(())
}

pub(super) fn beyond_cmd(options: &Options, json: bool, threads: usize) -> Result<()> {
    let total: u64 = experiments(options).iter().map(|e| e.runs as u64 * e.optimizer.max_updates).sum();
    let progress = Progress::new(total, "beyond");
    let report = crate::studies::beyond::run(options, threads, &progress);
    progress.meter.finish();
    if json {
        return print_json(&serde_json::to_value(&report)?);
    }
    println!("{}", table::beyond(&report));
    Ok(())
}

pub(super) fn reproduce_cmd(quick: bool, json: bool, threads: usize) -> Result<()> {
    let plan = reproduce::plan(quick);
    let total: u64 = plan.iter().map(|r| r.experiment.runs as u64 * r.experiment.optimizer.max_updates).sum();
    let progress = Progress::new(total, "reproduce");
    let rows = reproduce::run(&plan, threads, &progress);
    progress.meter.finish();
    if json {
        return print_json(&json!({ "quick": quick, "threads": threads, "rows": rows }));
    }
    println!("{}", table::reproduction(&rows));
    Ok(())
}

/// `sweep baselines`: the lawnmower sweep, the greedy oracle and the team's
/// lower bound on the same starts, beside the exact optimum where known.
pub(super) fn baselines_cmd(map_arg: &str, agents: usize, samples: usize, seed: u64, json: bool) -> Result<()> {
    if !(1..=crate::engine::spec::MAX_AGENTS).contains(&agents) {
        bail!("--agents {agents}: must be between 1 and {}", crate::engine::spec::MAX_AGENTS);
    }
    if !(1..=1_000_000).contains(&samples) {
        bail!("--samples {samples}: must be between 1 and 1000000");
    }
    let map = load_map(map_arg)?;
    let b = crate::engine::baselines::baselines(&map, agents, samples, seed);
    // Null beyond the exact solvers' limits (see `sweep optimal`).
    let exact = match agents {
        1 => optimal::single_agent_average(&map).ok().map(|a| a.value()),
        2 => optimal::two_agent_average(&map).ok().map(|a| a.value()),
        _ => None,
    };
    let doc = json!({
        "map": map_arg, "agents": agents, "starts": b.lawnmower.starts,
        "lawnmower": b.lawnmower, "greedy_oracle": b.greedy_oracle,
        "optimal_average_steps": exact, "lower_bound_average_steps": b.lower_bound.mean_steps,
    });
    if json {
        return print_json(&doc);
    }
    println!("{map_arg}, {agents} robot(s), {} start tuple(s):", b.lawnmower.starts);
    println!("  lawnmower      {:9.3} steps (sd {:.3})", b.lawnmower.mean_steps, b.lawnmower.std_steps);
    println!("  greedy oracle  {:9.3} steps (sd {:.3})", b.greedy_oracle.mean_steps, b.greedy_oracle.std_steps);
    if let Some(v) = exact {
        println!("  exact optimum  {v:9.3} steps");
    }
    println!("  lower bound    {:9.3} steps (minimum spanning tree / robots)", b.lower_bound.mean_steps);
    Ok(())
}
