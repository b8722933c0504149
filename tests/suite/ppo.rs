//! PPO's clipped surrogate and its training runs.

use crate::common::gradients::assert_matches_finite_differences;
use sweep::engine::experiment::{Quiet, run_experiment};
use sweep::engine::gpomdp::{Offset, Record, fast_estimate};
use sweep::engine::problem::Problem;
use sweep::engine::rng::Rng;
use sweep::engine::spec::Experiment;
use sweep::engine::train::Trainer;

fn experiment(json: &str) -> Experiment {
    Experiment::from_json(json).unwrap_or_else(|e| panic!("test spec {json}: {e}"))
}

const SPECS: [&str; 3] = [
    r#"{"map": "thesis-6x6", "sensor_window": 1}"#,
    r#"{"map": "thesis-8x8", "agents": 2, "hidden": 5, "observe_others": "density"}"#,
    r#"{"map": "thesis-3x3", "observe_last_move": true, "steps_per_estimate": 300}"#,
];

/// One simulation of `spec` at random parameters (scale 1) from `seed`;
/// returns the generator too, for draws after it.
fn recorded(spec: &str, seed: u64) -> (Problem, Vec<f64>, Record, Rng) {
    let problem = experiment(spec).problem();
    let mut rng = Rng::new(seed, 0);
    let theta = problem.shape.init(1.0, &mut rng);
    let mut record = Record::default();
    record.simulate(&problem, &theta, &mut rng);
    (problem, theta, record, rng)
}

/// At the parameters that recorded the simulation every ratio is exactly 1,
/// so the surrogate's gradient over all rows is the fast-form estimate with
/// the same offsets, bit for bit, entropy term included.
#[test]
fn surrogate_at_the_recorded_policy_is_the_fast_estimate() {
    for spec in SPECS {
        let (problem, theta, mut record, _) = recorded(spec, 8);
        let k = problem.shape.params();
        for (baseline, entropy) in [(0.0, 0.0), (0.7, 0.3)] {
            let mut fast = vec![0.0; k];
            fast_estimate(&problem, &theta, &mut record, Offset::Constant(baseline), entropy, &mut fast);
            record.set_advantages(Offset::Constant(baseline));
            let mut surrogate = vec![0.0; k];
            let rows = record.rows();
            record.surrogate_gradient(problem.shape, &theta, 0..rows, 0.2, entropy, &mut surrogate, None).unwrap();
            let scale = 1.0 / rows as f64;
            surrogate.iter_mut().for_each(|g| *g *= scale);
            assert_eq!(surrogate, fast, "{spec}, baseline {baseline}, entropy {entropy}");
            assert!(fast.iter().any(|g| *g != 0.0), "{spec}: zero gradient");
        }
    }
}

/// Away from the recorded parameters some rows are clipped: the gradient is
/// still the surrogate objective's (rows clipped contribute nothing), checked
/// against central finite differences parameter by parameter, on a share of
/// the rows and with the entropy term.
#[test]
fn clipped_surrogate_gradient_matches_finite_differences() {
    for spec in SPECS {
        let (problem, old, mut record, mut rng) = recorded(spec, 3);
        record.set_advantages(Offset::Constant(-0.2));
        let mean = 0.1;
        record.normalise_advantages(mean, 0.5);
        let theta: Vec<f64> = old.iter().map(|t| t + rng.uniform_in(-0.3, 0.3)).collect();
        let rows = record.rows();
        let range = rows / 4..3 * rows / 4;
        let (clip, entropy) = (0.2, 0.05);
        let k = problem.shape.params();
        let mut analytic = vec![0.0; k];
        record.surrogate_gradient(problem.shape, &theta, range.clone(), clip, entropy, &mut analytic, None).unwrap();
        let value = |t: &[f64]| record.surrogate_value(problem.shape, t, range.clone(), clip, entropy);
        let clipped = record.surrogate_value(problem.shape, &theta, range.clone(), clip, 0.0);
        let unclipped = record.surrogate_value(problem.shape, &theta, range.clone(), 10.0, 0.0);
        assert_ne!(clipped, unclipped, "{spec}: nothing was clipped");
        assert_matches_finite_differences(&theta, &analytic, value, 1e-3, spec);
    }
}

/// PPO learns the small map from a random start within few simulations, and
/// the same seed gives the same run whatever the thread count.
#[test]
fn ppo_improves_on_the_small_map() {
    let exp = experiment(
        r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 300, "baseline": "per_step", "optimizer": {"method": "ppo", "rollouts": 2, "learning_rate": 0.003, "max_updates": 150, "gradient_tolerance": 0}}"#,
    );
    let report = run_experiment(&exp, 1, &Quiet);
    let first = report.runs[0].curve.first().map(|p| p.mean_steps).unwrap_or(0.0);
    assert!(first > 5.0, "random start policy should need many steps, got {first}");
    let pct = report.summary.percent_from_optimal.unwrap_or(f64::MAX);
    assert!(pct < 10.0, "PPO ended {pct} % above optimal");
    let problem = exp.problem();
    let mut one = Trainer::new(&problem, exp.optimizer, 4);
    let mut two = Trainer::new(&problem, exp.optimizer, 4).with_threads(2);
    for _ in 0..20 {
        assert_eq!(one.update(), two.update());
    }
    assert_eq!(one.state(), two.state());
}
