//! PPO's warm start by imitation of the greedy oracle
//! (`optimizer.ppo.imitation_updates`).

use crate::common::gradients::assert_matches_finite_differences;
use sweep::engine::gpomdp::Record;
use sweep::engine::problem::Problem;
use sweep::engine::rng::Rng;
use sweep::engine::spec::Experiment;
use sweep::engine::train::Trainer;

fn problem(json: &str) -> Problem {
    Experiment::from_json(json).unwrap_or_else(|e| panic!("test spec {json}: {e}")).problem()
}

const SPECS: [&str; 2] = [
    r#"{"map": "thesis-6x6", "sensor_window": 1, "hidden": 6}"#,
    r#"{"map": "thesis-8x8", "agents": 2, "hidden": 5, "observe_others": "density", "observe_nearest_targets": true}"#,
];

/// One simulation at random parameters (scale 1) from `seed`, the oracle's
/// moves recorded or not.
fn recorded(problem: &Problem, seed: u64, demonstrations: bool) -> (Vec<f64>, Record) {
    let mut rng = Rng::new(seed, 0);
    let theta = problem.shape.init(1.0, &mut rng);
    let mut record = Record::default();
    record.set_demonstrations(demonstrations);
    record.simulate(problem, &theta, &mut rng);
    (theta, record)
}

/// Recording the oracle's moves draws nothing: the simulation is the same
/// bit for bit, and every row (an agent-step before its episode's end) has
/// at least one move toward a target.
#[test]
fn demonstrations_leave_the_simulation_unchanged() {
    for spec in SPECS {
        let problem = problem(spec);
        let (_, plain) = recorded(&problem, 4, false);
        let (_, shown) = recorded(&problem, 4, true);
        assert!(plain.observations().eq(shown.observations()), "{spec}");
        assert_eq!(plain.returns(), shown.returns(), "{spec}");
        assert!(plain.oracle_moves().is_empty(), "{spec}");
        assert_eq!(shown.oracle_moves().len(), shown.rows(), "{spec}");
        assert!(shown.oracle_moves().iter().all(|&m| m != 0 && m < 16), "{spec}");
    }
}

/// The imitation gradient is that of sum log P(oracle moves), checked
/// against central finite differences parameter by parameter on a share of
/// the rows.
#[test]
fn imitation_gradient_matches_finite_differences() {
    for spec in SPECS {
        let problem = problem(spec);
        let (theta, mut record) = recorded(&problem, 9, true);
        let rows = record.rows();
        let range = rows / 3..rows;
        let k = problem.shape.params();
        let mut analytic = vec![0.0; k];
        record.imitation_gradient(problem.shape, &theta, range.clone(), &mut analytic, None).unwrap();
        let value = |t: &[f64]| record.imitation_value(problem.shape, t, range.clone());
        assert_matches_finite_differences(&theta, &analytic, value, 1e-2, spec);
    }
}

/// Mean probability the policy `theta` gives the oracle's moves, over a
/// fresh simulation from `seed`.
fn agreement(problem: &Problem, theta: &[f64], seed: u64) -> f64 {
    let mut record = Record::default();
    record.set_demonstrations(true);
    record.simulate(problem, theta, &mut Rng::new(seed, 0));
    let rows = record.rows();
    (record.imitation_value(problem.shape, theta, 0..rows) / rows as f64).exp()
}

/// Imitation updates teach the oracle's moves: on thesis-8x8 with the
/// nearest targets observed, 40 of them take the (geometric) mean
/// probability of the oracle's moves from near chance to most of the mass;
/// then PPO takes over from there.
#[test]
fn imitation_teaches_the_oracle_moves() {
    let json = r#"{"map": "thesis-8x8", "hidden": 16, "observe_nearest_targets": true, "nearest_targets_proximity": "relative_to_nearest", "baseline": "per_step", "optimizer": {"method": "ppo", "rollouts": 2, "learning_rate": 0.01, "max_updates": 50, "gradient_tolerance": 0, "ppo": {"epochs": 2, "minibatches": 4, "imitation_updates": 40}}}"#;
    let exp = Experiment::from_json(json).unwrap();
    let problem = exp.problem();
    let mut trainer = Trainer::new(&problem, exp.optimizer, 3);
    let before = agreement(&problem, &trainer.state().theta, 11);
    for _ in 0..40 {
        assert!(trainer.update().is_some());
    }
    let after = agreement(&problem, &trainer.state().theta, 11);
    assert!(before < 0.5, "a fresh policy already follows the oracle: {before}");
    assert!(after > 0.85, "after imitation the oracle's moves get {after} (from {before})");
    // The clipped steps then go on from the imitated policy.
    while trainer.update().is_some() {}
    assert_eq!(trainer.state().updates, 50);
}
