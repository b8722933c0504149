//! Training on a distribution of generated maps, and the held-out maps.

use std::collections::HashSet;

use sweep::engine::distribution::evaluate_held_out;
use sweep::engine::experiment::{Quiet, run_experiment};
use sweep::engine::spec::Experiment;
use sweep::engine::train::Trainer;

fn experiment(json: &str) -> Experiment {
    Experiment::from_json(json).unwrap_or_else(|e| panic!("test spec {json}: {e}"))
}

const SPEC: &str = r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 200, "observe_last_move": true,
    "baseline": "per_step", "hidden": 16,
    "map_distribution": {"width": 4, "height": 4, "blobs": 2, "training_maps": 64, "held_out_maps": 30, "held_out_episodes": 40},
    "optimizer": {"method": "ppo", "rollouts": 8, "max_updates": 150, "learning_rate": 0.01, "gradient_tolerance": 0}}"#;

/// Rollouts draw their maps from their seeds: one batch covers many maps,
/// and the same seeds give the same maps whatever the thread count.
#[test]
fn rollouts_draw_many_maps_and_threads_do_not_change_the_result() {
    let exp = experiment(SPEC);
    let (problem, training) = (exp.problem(), exp.training_set());
    assert_eq!((training.maps(), training.teams()), (64, 1));
    let drawn: HashSet<String> =
        (0..64u64).map(|seed| training.pick(&problem, 0, seed).world.map.rows().join("/")).collect();
    assert!(drawn.len() > 25, "64 rollouts drew only {} of 64 maps", drawn.len());
    let own = problem.world.map.rows().join("/");
    assert!(!drawn.contains(&own), "the experiment's own map is not trained on");
    let train = |threads: usize| {
        let mut t = Trainer::new(&problem, exp.optimizer, 3).with_training(&training).with_threads(threads);
        for _ in 0..4 {
            t.update().expect("an update");
        }
        t.into_state().theta
    };
    assert_eq!(train(1), train(3));
}

/// A policy trained on the distribution searches maps it never saw far
/// faster than the untrained one; the report summarises every held-out map.
#[test]
fn a_policy_trained_on_generated_maps_does_well_on_held_out_ones() {
    let exp = experiment(SPEC);
    let untrained = exp.problem().shape.init(exp.initial_weight_range, &mut sweep::engine::rng::Rng::new(1, 0));
    let before = evaluate_held_out(&exp, &untrained, 1, None).unwrap();
    let report = run_experiment(&exp, 1, &Quiet);
    let after = &report.runs[0].held_out;
    assert_eq!((before.len(), after.len()), (30, 30));
    let mean = |r: &[sweep::engine::distribution::HeldOutResult]| r.iter().map(|m| m.mean_steps).sum::<f64>() / 30.0;
    let (b, a) = (mean(&before), mean(after));
    assert!(a < 0.5 * b, "held-out mean steps {a:.2} after training, {b:.2} before");
    let h = report.summary.held_out.as_ref().expect("a held-out summary");
    assert_eq!((h.maps, h.maps_with_optimum), (30, 30));
    assert!(!h.evaluation_map_trained_on);
    let (p10, p50, p90, worst) = (
        h.percent_of_optimum_p10.unwrap(),
        h.percent_of_optimum_p50.unwrap(),
        h.percent_of_optimum_p90.unwrap(),
        h.percent_of_optimum_worst.unwrap(),
    );
    assert!(100.0 <= p10 && p10 <= p50 && p50 <= p90 && p90 <= worst, "{h:?}");
    // Every held-out optimum is the exact one of the map its seed names.
    let d = exp.map_distribution.unwrap();
    for m in after {
        let map = d.generator(m.seed).generate();
        let exact = sweep::engine::optimal::single_agent_average(&map).unwrap().value();
        assert_eq!(m.optimum, Some(exact));
        assert_eq!(m.targets, map.target_count());
        // The baselines cover the same starts, so neither beats the optimum.
        assert!(m.greedy_oracle >= exact && m.lawnmower >= exact, "{m:?}");
        // ...and the lower bound, on those starts, does not exceed it.
        assert!(m.lower_bound.is_some_and(|b| b <= exact && b > 0.0), "{m:?}");
    }
    // The summary's means are over the maps the list holds.
    let over = |f: &dyn Fn(&sweep::engine::distribution::HeldOutResult) -> f64| after.iter().map(f).sum::<f64>() / 30.0;
    assert!((h.lawnmower_mean_steps - over(&|m| m.lawnmower)).abs() < 1e-9, "{h:?}");
    assert!((h.lower_bound_mean_steps.unwrap() - over(&|m| m.lower_bound.unwrap())).abs() < 1e-9, "{h:?}");
    let not_better = after.iter().filter(|m| m.mean_steps >= m.lawnmower).count();
    assert_eq!(h.maps_not_better_than_lawnmower, not_better);
    assert!(h.percent_of_greedy_oracle_worst >= h.mean_percent_of_greedy_oracle, "{h:?}");
    let oracle = h.greedy_oracle_mean_percent_of_optimum.unwrap();
    assert!(oracle >= 100.0 && h.lawnmower_mean_percent_of_optimum.unwrap() > oracle, "{h:?}");
    // The experiment's own map (3x3, never trained on) is evaluated as usual.
    assert!(report.summary.mean_steps.is_finite() && report.optimal_average_steps.is_some());
}

/// OLPOMDP on a distribution: each segment draws its map with a seed from
/// the run's generator, so hand-called segments on the drawn maps give the
/// trainer's parameters bit for bit, and the segments cover several maps.
#[test]
fn olpomdp_segments_draw_their_maps_from_the_run_generator() {
    let exp = experiment(
        r#"{"map": "thesis-3x3", "hidden": 8, "baseline": "none",
        "map_distribution": {"width": 4, "height": 4, "training_maps": 16, "held_out_maps": 4, "held_out_episodes": 4},
        "optimizer": {"method": "olpomdp", "learning_rate": 0.01, "max_updates": 12, "gradient_tolerance": 0}}"#,
    );
    let (problem, training) = (exp.problem(), exp.training_set());
    let mut trainer = Trainer::new(&problem, exp.optimizer, 4).with_training(&training);
    while trainer.update().is_some() {}
    let mut rng = sweep::engine::rng::Rng::new(4, 0);
    let mut theta = problem.shape.init(problem.init_scale, &mut rng);
    let mut online = sweep::engine::train::olpomdp::Online::default();
    let mut drawn = HashSet::new();
    for t in 0..12 {
        let seed = rng.next_u64();
        let p = training.pick(&problem, t, seed);
        drawn.insert(p.world.map.rows().join("/"));
        online.segment(p, &mut theta, 0.01, 0.0, 0.0, &mut rng);
    }
    assert_eq!(trainer.state().theta, theta);
    assert!(drawn.len() >= 5, "12 segments drew only {} maps", drawn.len());
}
