//! Time to a target with the recommended settings (`examples/beyond/`): one
//! run, its rollouts on both cores (OLPOMDP runs on one: it has no batch),
//! the policy evaluated (200 sampled episodes, not counted in the time)
//! every 100 updates.
//!
//! `cargo bench --bench beyond` (a few minutes). Prints, per threshold, the
//! training wall seconds, updates and time steps when the evaluated policy
//! first reached it, or that it did not within the spec's updates.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use sweep::engine::eval::{ActionChoice, Evaluator};
use sweep::engine::optimal;
use sweep::engine::rng::Rng;
use sweep::engine::spec::Experiment;
use sweep::engine::train::Trainer;

const EVAL_EVERY: u64 = 100;
const EVAL_EPISODES: usize = 200;

/// `thresholds` are in steps; lower is better.
fn time_to(label: &str, spec: &str, thresholds: &[(String, f64)]) {
    let exp = Experiment::from_json(spec).expect("bench spec");
    let problem = exp.problem();
    let mut trainer = Trainer::new(&problem, exp.optimizer, exp.run_seed(0)).with_threads(2);
    let mut evaluator = Evaluator::new(&problem);
    let mut reached: Vec<Option<(Duration, u64, u64, f64)>> = vec![None; thresholds.len()];
    let mut training = Duration::ZERO;
    let mut last: f64;
    loop {
        let started = Instant::now();
        let mut stopped = false;
        for _ in 0..EVAL_EVERY {
            if trainer.update().is_none() {
                stopped = true;
                break;
            }
        }
        training += started.elapsed();
        let state = trainer.state();
        let s = evaluator
            .evaluate(&state.theta, EVAL_EPISODES, ActionChoice::Sampled, &mut Rng::new(state.updates, 1))
            .mean_steps;
        last = s;
        for (slot, (_, target)) in reached.iter_mut().zip(thresholds) {
            if slot.is_none() && s <= *target {
                *slot = Some((training, state.updates, state.steps_during_learning, s));
            }
        }
        if stopped || reached.iter().all(Option::is_some) {
            break;
        }
    }
    println!("{label} (training {:.1} s in all, last evaluation {last:.3} steps)", training.as_secs_f64());
    for ((name, target), r) in thresholds.iter().zip(&reached) {
        match r {
            Some((t, updates, steps, s)) => println!(
                "  {name:<28} (s <= {target:7.3}): {:7.1} s  {updates:6} updates  {:6.2} M steps  (s = {s:.3})",
                t.as_secs_f64(),
                *steps as f64 / 1e6
            ),
            None => println!("  {name:<28} (s <= {target:7.3}): not reached"),
        }
    }
}

fn main() {
    let six = optimal::single_agent_average(&sweep::engine::map::Map::preset("thesis-6x6").unwrap()).unwrap().value();
    let eight = optimal::single_agent_average(&sweep::engine::map::Map::preset("thesis-8x8").unwrap()).unwrap().value();
    let pct = |p: f64, base: f64| (format!("within {p} % of optimal"), base * (1.0 + p / 100.0));
    // 200 episodes measure s to about ±0.6 %, so "within 1 %" is a first touch.
    let six_targets = [pct(20.0, six), pct(10.0, six), pct(5.0, six), pct(3.0, six), pct(1.0, six)];
    time_to(
        "thesis-6x6, one robot, recommended (OLPOMDP, 30 000 updates)",
        include_str!("../examples/beyond/6x6-1.json"),
        &six_targets,
    );
    time_to(
        "thesis-6x6, one robot, online (OLPOMDP, 12 000 updates)",
        include_str!("../examples/beyond/6x6-1-online.json"),
        &six_targets,
    );
    time_to(
        "thesis-8x8, one robot, recommended (OLPOMDP, 38 000 updates)",
        include_str!("../examples/beyond/8x8-1.json"),
        &[pct(10.0, eight), pct(5.0, eight), pct(3.0, eight), pct(1.0, eight)],
    );
    let share = |p: f64| (format!("{p} % of the single optimum"), eight * p / 100.0);
    time_to(
        "thesis-8x8, two robots, recommended (OLPOMDP, 80 000 updates)",
        include_str!("../examples/beyond/8x8-2.json"),
        &[share(70.0), share(65.0), share(62.0), share(60.0)],
    );
}
