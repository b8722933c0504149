//! Engine properties: trace vs fast form, determinism across thread counts,
//! stop/serialise/resume, evaluation.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use sweep::engine::Interrupted;
use sweep::engine::experiment::{Quiet, finish_run, run_experiment, train_run};
use sweep::engine::gpomdp::{Offset, Record, fast_estimate, trace_estimate};
use sweep::engine::problem::BASELINE_FILTER_ALPHA;
use sweep::engine::rng::Rng;
use sweep::engine::spec::Experiment;
use sweep::engine::train::{CurvePoint, StopReason, Trainer, TrainingState};

fn experiment(json: &str) -> Experiment {
    Experiment::from_json(json).unwrap_or_else(|e| panic!("test spec {json}: {e}"))
}

/// The fast form equals Algorithm 1's trace form (with eq. 4.12 for several
/// agents and the baseline term) to 1e-9 relative to the gradient's size.
#[test]
fn fast_form_equals_trace_form() {
    let specs = [
        r#"{"map": "thesis-3x3"}"#,
        r#"{"map": "thesis-6x6", "episodes": "non_repeating"}"#,
        r#"{"map": "thesis-8x8", "steps_per_estimate": 300}"#,
        r#"{"map": "thesis-6x6", "agents": 2, "reward": "global"}"#,
        r#"{"map": "thesis-3x3", "agents": 2, "reward": "local", "observe_others": "density", "observe_last_move": true}"#,
        r#"{"map": "thesis-8x8", "agents": 3, "reward": "combined", "beta": 0.5}"#,
    ];
    let mut rng = Rng::new(9, 0);
    for spec in specs {
        let problem = experiment(spec).problem();
        for (scale, baseline) in [(0.1, 0.0), (1.0, 1.7), (3.0, -0.4)] {
            let theta = problem.shape.init(scale, &mut rng);
            let mut record = Record::default();
            record.simulate(&problem, &theta, &mut rng);
            let mut fast = vec![0.0; problem.shape.params()];
            let mut trace = vec![0.0; problem.shape.params()];
            fast_estimate(&problem, &theta, &mut record, Offset::Constant(baseline), 0.0, &mut fast);
            trace_estimate(&problem, &theta, &record, baseline, &mut trace);
            let size = trace.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let diff = fast.iter().zip(&trace).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(size > 0.0, "{spec}: zero gradient");
            assert!(diff <= 1e-9 * size, "{spec} scale {scale}: max diff {diff:e} vs size {size:e}");
        }
    }
}

fn comparable(json: &str) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_str(json).unwrap_or_default();
    v["wall_seconds"] = serde_json::Value::Null;
    v
}

#[test]
fn same_result_whatever_the_thread_count() {
    let exp =
        experiment(r#"{"map": "thesis-3x3", "runs": 4, "evaluation_episodes": 100, "optimizer": {"max_updates": 60}}"#);
    let one = run_experiment(&exp, 1, &Quiet);
    let three = run_experiment(&exp, 3, &Quiet);
    let a = comparable(&serde_json::to_string(&one).unwrap_or_default());
    let b = comparable(&serde_json::to_string(&three).unwrap_or_default());
    assert_eq!(a, b);
    for (x, y) in one.runs.iter().zip(&three.runs) {
        assert_eq!(x.theta, y.theta);
        assert_eq!(x.curve, y.curve);
    }
    // Different seeds give different runs (the test could not pass trivially).
    assert_ne!(one.runs[0].parameters_sha256, one.runs[1].parameters_sha256);
}

fn run_to_end(trainer: &mut Trainer<'_>) -> Vec<CurvePoint> {
    let mut curve = Vec::new();
    trainer.run(|p| curve.push(*p), || true);
    curve
}

/// Stop after k updates, serialise, resume in a new object: the rest of the
/// run is exactly the uninterrupted run's.
#[test]
fn resume_from_bytes_equals_uninterrupted_run() {
    for spec in [
        r#"{"map": "thesis-3x3", "baseline": "filtered", "optimizer": {"max_updates": 150}}"#,
        r#"{"map": "thesis-6x6", "agents": 2, "baseline": "previous", "optimizer": {"max_updates": 80, "reward_convergence": {"window": 10, "tolerance": 0.5}}}"#,
        r#"{"map": "thesis-6x6", "baseline": "per_step", "optimizer": {"method": "adam", "rollouts": 3, "max_updates": 60}}"#,
        r#"{"map": "thesis-3x3", "agents": 2, "reward": "difference", "optimizer": {"rollouts": 2, "max_updates": 50}}"#,
        r#"{"map": "thesis-6x6", "baseline": "filtered", "observe_last_move": true, "optimizer": {"method": "olpomdp", "max_updates": 60, "gradient_tolerance": 0, "entropy": {"coefficient": 0.5}}}"#,
        r#"{"map": "thesis-6x6", "baseline": "per_step", "optimizer": {"method": "adam", "rollouts": 2, "max_updates": 60, "entropy": {"coefficient": 0.1, "anneal_updates": 40}}}"#,
        r#"{"map": "thesis-6x6", "agents": 2, "observe_others": "density", "baseline": "per_step", "optimizer": {"method": "ppo", "rollouts": 2, "max_updates": 60, "ppo": {"epochs": 2, "minibatches": 3}, "entropy": {"coefficient": 0.1, "anneal_updates": 40}}}"#,
        r#"{"map": "thesis-6x6", "baseline": "critic", "hidden": 8, "optimizer": {"method": "ppo", "rollouts": 2, "max_updates": 50, "ppo": {"epochs": 2, "minibatches": 3}}}"#,
        r#"{"map": "thesis-6x6", "agents": 2, "hidden": 8, "optimizer": {"method": "ppo", "rollouts": 2, "max_updates": 50, "ppo": {"epochs": 2, "minibatches": 3, "imitation_updates": 30}}}"#,
    ] {
        let exp = experiment(spec);
        let problem = exp.problem();
        let mut whole = Trainer::new(&problem, exp.optimizer, 77);
        let full_curve = run_to_end(&mut whole);
        for k in [0usize, 1, 37] {
            let mut first = Trainer::new(&problem, exp.optimizer, 77);
            let mut curve: Vec<CurvePoint> = Vec::new();
            for _ in 0..k {
                if let Some(p) = first.update() {
                    curve.push(p);
                }
            }
            let bytes = first.state().to_bytes();
            drop(first);
            let mut resumed = Trainer::from_bytes(&problem, exp.optimizer, &bytes).expect("valid state");
            curve.extend(run_to_end(&mut resumed));
            assert_eq!(curve, full_curve, "{spec}: resumed after {k}");
            assert_eq!(resumed.state(), whole.state(), "{spec}: resumed after {k}");
        }
    }
}

/// A batch's rollouts spread over threads give the very same run.
#[test]
fn batched_rollouts_do_not_depend_on_threads() {
    for spec in [
        r#"{"map": "thesis-6x6", "baseline": "per_step", "optimizer": {"method": "adam", "rollouts": 5, "max_updates": 30}}"#,
        r#"{"map": "thesis-6x6", "agents": 2, "baseline": "current", "optimizer": {"rollouts": 4, "max_updates": 10}}"#,
        r#"{"map": "thesis-6x6", "baseline": "critic", "hidden": 8, "optimizer": {"method": "ppo", "rollouts": 5, "max_updates": 10}}"#,
        r#"{"map": "thesis-6x6", "hidden": 8, "optimizer": {"method": "ppo", "rollouts": 5, "max_updates": 10, "ppo": {"imitation_updates": 6}}}"#,
    ] {
        let exp = experiment(spec);
        let problem = exp.problem();
        let mut one = Trainer::new(&problem, exp.optimizer, 5);
        let mut three = Trainer::new(&problem, exp.optimizer, 5).with_threads(3);
        let (a, b) = (run_to_end(&mut one), run_to_end(&mut three));
        assert_eq!(a.len(), b.len());
        assert_eq!(a, b, "{spec}");
        assert_eq!(one.state(), three.state(), "{spec}");
    }
}

/// Mixed team sizes in training: the same run whatever the thread count,
/// and different from training with one size only.
#[test]
fn mixed_teams_train_deterministically() {
    let exp = experiment(
        r#"{"map": "thesis-3x3", "agents": 2, "observe_others": "density", "train_agents": [1, 2, 3], "optimizer": {"method": "adam", "rollouts": 3, "max_updates": 15}}"#,
    );
    let problem = exp.problem();
    let training = exp.training_set();
    assert_eq!(training.problems().iter().map(|p| p.world.agents).collect::<Vec<_>>(), vec![1, 2, 3]);
    let mut one = Trainer::new(&problem, exp.optimizer, 2).with_training(&training);
    let mut three = Trainer::new(&problem, exp.optimizer, 2).with_training(&training).with_threads(3);
    assert_eq!(run_to_end(&mut one), run_to_end(&mut three));
    assert_eq!(one.state(), three.state());
    let mut plain = Trainer::new(&problem, exp.optimizer, 2);
    run_to_end(&mut plain);
    assert_ne!(plain.state().theta, one.state().theta);
}

/// OLPOMDP with mixed teams: update t is one segment on team size
/// t mod (sizes), in the listed order, from the run's one generator, the
/// same as calling the segments by hand.
#[test]
fn olpomdp_segments_take_the_team_sizes_in_turn() {
    let exp = experiment(
        r#"{"map": "thesis-3x3", "observe_others": "density", "train_agents": [2, 1], "baseline": "none", "optimizer": {"method": "olpomdp", "learning_rate": 0.01, "max_updates": 5, "gradient_tolerance": 0}}"#,
    );
    let problem = exp.problem();
    let training = exp.training_set();
    assert_eq!(training.problems().iter().map(|p| p.world.agents).collect::<Vec<_>>(), vec![2, 1]);
    let mut trainer = Trainer::new(&problem, exp.optimizer, 4).with_training(&training);
    run_to_end(&mut trainer);
    let mut rng = Rng::new(4, 0);
    let mut theta = problem.shape.init(problem.init_scale, &mut rng);
    let mut online = sweep::engine::train::olpomdp::Online::default();
    for t in 0..5 {
        online.segment(&training.problems()[t % 2], &mut theta, 0.01, 0.0, 0.0, &mut rng);
    }
    assert_eq!(trainer.state().theta, theta);
    let mut alone = Trainer::new(&problem, exp.optimizer, 4);
    run_to_end(&mut alone);
    assert_ne!(alone.state().theta, theta);
}

/// The per-episode-step baseline removes variance the constant one leaves:
/// the spread of 40 estimates at one theta, same seeds for both.
#[test]
fn per_step_baseline_lowers_the_estimate_variance() {
    let spread = |baseline: &str| -> f64 {
        let exp =
            experiment(&format!(r#"{{"map": "thesis-6x6", "baseline": "{baseline}", "steps_per_estimate": 200}}"#));
        let problem = exp.problem();
        let theta = problem.shape.init(0.5, &mut Rng::new(3, 0));
        let mut rng = Rng::new(11, 0);
        let k = problem.shape.params();
        let (mut sum, mut sum_sq) = (vec![0.0; k], vec![0.0; k]);
        let mut record = Record::default();
        let mut g = vec![0.0; k];
        for _ in 0..40 {
            let stats = record.simulate(&problem, &theta, &mut rng);
            let per_step = sweep::engine::gpomdp::per_step_baseline([&record]);
            let offset = if baseline == "per_step" {
                Offset::ByEpisodeStep(&per_step)
            } else {
                Offset::Constant(stats.mean_return_to_go)
            };
            fast_estimate(&problem, &theta, &mut record, offset, 0.0, &mut g);
            for ((s, q), x) in sum.iter_mut().zip(sum_sq.iter_mut()).zip(&g) {
                *s += x;
                *q += x * x;
            }
        }
        sum.iter().zip(&sum_sq).map(|(s, q)| q / 40.0 - (s / 40.0).powi(2)).sum()
    };
    let (constant, per_step) = (spread("current"), spread("per_step"));
    assert!(per_step < 0.8 * constant, "per-step variance {per_step:e} vs constant {constant:e}");
}

/// `per_step_per_team`: with teams of 1 and 2, each rollout subtracts the
/// per-step means of its own team size's rollouts, so the batch estimate is
/// the rows-weighted sum of each rollout's fast-form estimate with that
/// baseline, bit for bit; the pooled `per_step` differs; with one team size
/// the two baselines train alike.
#[test]
fn per_step_per_team_takes_each_team_sizes_own_means() {
    use sweep::engine::batch::{Batch, EstimateWeights};
    use sweep::engine::problem::Baseline;
    let spec = |baseline: &str, teams: &str| {
        experiment(&format!(
            r#"{{"map": "thesis-3x3", "observe_others": "density", "train_agents": {teams}, "baseline": "{baseline}",
            "hidden": 8, "steps_per_estimate": 30, "optimizer": {{"method": "adam", "rollouts": 4, "max_updates": 5}}}}"#
        ))
    };
    let exp = spec("per_step_per_team", "[1, 2]");
    let (problem, training) = (exp.problem(), exp.training_set());
    assert_eq!(problem.baseline, Baseline::PerStepPerTeam);
    let theta = problem.shape.init(1.0, &mut Rng::new(3, 0));
    let seeds = [11, 12, 13, 14];
    let weights = EstimateWeights { constant_baseline: 0.0, entropy: 0.0 };
    let estimate = |problem: &sweep::engine::problem::Problem| {
        let mut batch = Batch::default();
        let mut out = vec![0.0; theta.len()];
        batch.estimate(problem, &training, &theta, &seeds, weights, 2, &mut out, None).unwrap();
        (batch, out)
    };
    let (batch, got) = estimate(&problem);
    let mut records: Vec<Record> = batch.records().cloned().collect();
    assert_eq!(records.iter().map(Record::agents).collect::<Vec<_>>(), [1, 2, 1, 2]);
    let means: Vec<Vec<f64>> = [1, 2]
        .iter()
        .map(|&team| sweep::engine::gpomdp::per_step_baseline(records.iter().filter(|r| r.agents() == team)))
        .collect();
    assert_ne!(means[0], means[1]);
    let rows: usize = records.iter().map(Record::rows).sum();
    let mut want = vec![0.0; theta.len()];
    let mut g = vec![0.0; theta.len()];
    for (i, record) in records.iter_mut().enumerate() {
        let p = training.pick(&problem, i, seeds[i]);
        fast_estimate(p, &theta, record, Offset::ByEpisodeStep(&means[record.agents() - 1]), 0.0, &mut g);
        let w = record.rows() as f64 / rows as f64;
        want.iter_mut().zip(&g).for_each(|(o, x)| *o += w * x);
    }
    assert_eq!(got, want);
    let pooled = spec("per_step", "[1, 2]").problem();
    assert_ne!(estimate(&pooled).1, got);
    let train = |baseline: &str| {
        let e = spec(baseline, "[2]");
        let (problem, training) = (e.problem(), e.training_set());
        let mut t = Trainer::new(&problem, e.optimizer, 5).with_training(&training);
        while t.update().is_some() {}
        t.into_state().theta
    };
    assert_eq!(train("per_step_per_team"), train("per_step"));
}

/// `"baseline": "critic"`: the value network learns the returns. After
/// training, its squared error on a fresh batch is below that of the
/// batch's own per-step means (fitted to it after the fact), which is below
/// the returns' variance (the best a constant can do); and the run differs
/// from the per-step baseline's.
#[test]
fn the_critic_learns_the_returns() {
    use sweep::engine::batch::{Batch, OWN_PROBLEM};
    use sweep::engine::critic::CriticShape;
    let spec = |baseline: &str| {
        experiment(&format!(
            r#"{{"map": "thesis-6x6", "baseline": "{baseline}", "hidden": 16,
            "optimizer": {{"method": "ppo", "rollouts": 4, "max_updates": 300}}}}"#
        ))
    };
    let exp = spec("critic");
    let problem = exp.problem();
    let mut t = Trainer::new(&problem, exp.optimizer, 3);
    while t.update().is_some() {}
    let state = t.into_state();
    let shape = CriticShape { inputs: problem.shape.inputs, hidden: problem.shape.hidden };
    assert_eq!(state.critic.len(), shape.params());
    let mut batch = Batch::default();
    batch.simulate(&problem, &OWN_PROBLEM, &state.theta, &[91, 92, 93, 94], 1, None).unwrap();
    let (mut n, mut sum, mut squares, mut error) = (0.0, 0.0, 0.0, 0.0);
    let mut hidden = vec![0.0; shape.hidden];
    for record in batch.records() {
        for (x, j) in record.observations().zip(record.returns()) {
            let v = shape.value(&state.critic, x, &mut hidden);
            (n, sum, squares, error) = (n + 1.0, sum + j, squares + j * j, error + (v - j).powi(2));
        }
    }
    let variance = squares / n - (sum / n).powi(2);
    // The per-step means of the same batch, fitted to it after the fact.
    let means = sweep::engine::gpomdp::per_step_baseline(batch.records());
    let per_step: f64 = batch
        .records()
        .flat_map(|r| r.returns().iter().zip(r.row_episode_steps()).map(|(j, i)| (j - means[i as usize]).powi(2)))
        .sum();
    let (error, per_step) = (error / n, per_step / n);
    assert!(
        error < per_step && per_step < variance,
        "squared error: critic {error}, per-step means {per_step}, returns' variance {variance}"
    );
    let other = spec("per_step");
    let problem = other.problem();
    let mut t = Trainer::new(&problem, other.optimizer, 3);
    while t.update().is_some() {}
    assert_ne!(t.into_state().theta, state.theta);
}

#[test]
fn corrupt_or_mismatched_state_is_refused() {
    let small = experiment(r#"{"map": "thesis-3x3"}"#).problem();
    let large = experiment(r#"{"map": "thesis-8x8"}"#).problem();
    let settings = experiment(r#"{"map": "thesis-3x3"}"#).optimizer;
    let bytes = Trainer::new(&small, settings, 1).state().to_bytes();
    assert!(Trainer::from_bytes(&large, settings, &bytes).is_err());
    assert!(TrainingState::from_bytes(&bytes[..bytes.len() / 2]).is_err());
    assert!(TrainingState::from_bytes(&[]).is_err());
    assert!(TrainingState::from_bytes(&[99, 1, 2]).is_err());
}

/// On the 3x3 map the thesis's method reaches the optimum (SPEC's
/// independent reading: ~2 000 updates). A short, cheap end-to-end check
/// that learning happens at all: s falls far below the random policy's.
#[test]
fn training_improves_on_the_small_map() {
    let exp = experiment(
        r#"{"map": "thesis-3x3", "runs": 2, "evaluation_episodes": 300, "optimizer": {"max_updates": 1500}}"#,
    );
    let report = run_experiment(&exp, 2, &Quiet);
    let first = report.runs[0].curve.first().map(|p| p.mean_steps).unwrap_or(0.0);
    assert!(first > 5.0, "random start policy should need many steps, got {first}");
    assert!(report.summary.mean_steps < 3.3, "{:?}", report.summary);
    let pct = report.summary.percent_from_optimal.unwrap_or(f64::MAX);
    assert!(pct < 6.0, "{pct}");
}

/// A greedy policy that always moves up loops at the top edge: every start
/// that does not finish at once is detected as looping and counted capped,
/// without playing to the cap.
#[test]
fn greedy_loops_are_detected_and_capped() {
    let exp = experiment(r#"{"map": "thesis-3x3", "max_episode_steps": 1000000}"#);
    let problem = exp.problem();
    let mut theta = vec![0.0; problem.shape.params()];
    let b2 = problem.shape.b2();
    theta[b2.start] = 10.0; // "up" dominates everywhere
    let mut evaluator = sweep::engine::eval::Evaluator::new(&problem);
    let stats = evaluator.evaluate_greedy(&theta, 10, &mut Rng::new(1, 2));
    assert_eq!(stats.episodes, 9);
    // Every start leaves at least one target below it.
    assert_eq!(stats.capped_episodes, 9);
}

/// With the previous move observed, a repeated cell is not a loop: a
/// greedy robot that bumps the edge once and then leaves must finish, while
/// one that alternates up and down in place is still caught.
#[test]
fn greedy_loop_check_counts_the_last_move() {
    let exp =
        experiment(r#"{"map": {"rows": ["..#"]}, "observe_last_move": true, "hidden": 2, "max_episode_steps": 500}"#);
    let problem = exp.problem();
    let (shape, last) = (problem.shape, problem.shape.inputs - 4);
    let (up, down, right) = (0, 2, 3);
    let policy = |after_up: usize| {
        let mut theta = vec![0.0; shape.params()];
        theta[shape.b2().start + up] = 10.0; // first move: up, off the grid
        theta[last + up] = 5.0; // hidden 0 <- "last move was up"
        theta[shape.inputs + last + right] = 5.0; // hidden 1 <- "last move was right"
        theta[shape.w2().start + after_up * shape.hidden] = 20.0;
        theta[shape.w2().start + right * shape.hidden + 1] = 20.0;
        theta
    };
    let mut evaluator = sweep::engine::eval::Evaluator::new(&problem);
    // Every start once: up, then right to the target, 3 steps from column 0,
    // 2 from column 1, 0 from the target itself.
    let leaves = evaluator.evaluate_greedy(&policy(right), 60, &mut Rng::new(3, 2));
    assert_eq!((leaves.episodes, leaves.capped_episodes), (3, 0), "{leaves:?}");
    assert!((leaves.mean_steps - 5.0 / 3.0).abs() < 1e-12, "{leaves:?}");
    // up, down, up, ... never leaves its cell.
    let stuck = evaluator.evaluate_greedy(&policy(down), 60, &mut Rng::new(3, 2));
    assert_eq!((stuck.episodes, stuck.capped_episodes), (3, 2), "{stuck:?}");
}

/// The entropy term of the estimate is the gradient of the mean policy
/// entropy over the recorded observations: checked against central finite
/// differences, parameter by parameter.
#[test]
fn entropy_bonus_gradient_matches_finite_differences() {
    for spec in [r#"{"map": "thesis-6x6", "sensor_window": 1}"#, r#"{"map": "thesis-8x8", "agents": 2, "hidden": 5}"#] {
        let problem = experiment(spec).problem();
        let mut rng = Rng::new(4, 0);
        let theta = problem.shape.init(1.0, &mut rng);
        let mut record = Record::default();
        record.simulate(&problem, &theta, &mut rng);
        let k = problem.shape.params();
        let (mut plain, mut with_bonus) = (vec![0.0; k], vec![0.0; k]);
        let c = 0.5;
        fast_estimate(&problem, &theta, &mut record, Offset::Constant(0.3), 0.0, &mut plain);
        fast_estimate(&problem, &theta, &mut record, Offset::Constant(0.3), c, &mut with_bonus);
        let h = 1e-6;
        let mut worst = 0.0f64;
        let mut size = 0.0f64;
        for i in 0..k {
            let analytic = (with_bonus[i] - plain[i]) / c;
            let (mut up, mut down) = (theta.clone(), theta.clone());
            up[i] += h;
            down[i] -= h;
            let numeric = (record.mean_entropy(&problem, &up) - record.mean_entropy(&problem, &down)) / (2.0 * h);
            worst = worst.max((analytic - numeric).abs());
            size = size.max(numeric.abs());
        }
        assert!(size > 1e-4, "{spec}: entropy gradient vanished");
        assert!(worst <= 1e-6 * size.max(1.0), "{spec}: max diff {worst:e} vs size {size:e}");
    }
}

/// At learning rate 0 an OLPOMDP segment walks the very trajectory GPOMDP
/// records from the same generator, and its accumulated (1/T) sum r z is
/// Algorithm 1's estimate (baseline 0), one or several agents; with an
/// entropy bonus it adds the batch estimate's (finite-difference checked)
/// entropy term.
#[test]
fn olpomdp_at_rate_zero_is_gpomdp() {
    for spec in [
        r#"{"map": "thesis-6x6"}"#,
        r#"{"map": "thesis-8x8", "agents": 2, "reward": "global", "steps_per_estimate": 300}"#,
    ] {
        let problem = experiment(spec).problem();
        let theta = problem.shape.init(1.0, &mut Rng::new(3, 0));
        let mut record = Record::default();
        record.simulate(&problem, &theta, &mut Rng::new(11, 0));
        let k = problem.shape.params();
        let mut reference = vec![0.0; k];
        trace_estimate(&problem, &theta, &record, 0.0, &mut reference);
        let (mut plain, mut with_bonus) = (vec![0.0; k], vec![0.0; k]);
        fast_estimate(&problem, &theta, &mut record, Offset::Constant(0.0), 0.0, &mut plain);
        fast_estimate(&problem, &theta, &mut record, Offset::Constant(0.0), 0.7, &mut with_bonus);
        for c in [0.0, 0.7] {
            let expected: Vec<f64> =
                (0..k).map(|i| reference[i] + if c > 0.0 { with_bonus[i] - plain[i] } else { 0.0 }).collect();
            let mut online = sweep::engine::train::olpomdp::Online::default();
            let mut moved = theta.clone();
            let (stats, _) = online.segment(&problem, &mut moved, 0.0, 0.0, c, &mut Rng::new(11, 0));
            assert_eq!(moved, theta);
            assert_eq!(stats.steps, record.steps());
            let size = expected.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let diff = online.implied_estimate().zip(&expected).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(size > 0.0 && diff <= 1e-9 * size, "{spec} c {c}: max diff {diff:e} vs size {size:e}");
        }
    }
}

/// OLPOMDP learns the small map from a random start.
#[test]
fn olpomdp_improves_on_the_small_map() {
    let exp = experiment(
        r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 300, "baseline": "filtered", "optimizer": {"method": "olpomdp", "learning_rate": 0.02, "max_updates": 1500, "gradient_tolerance": 0}}"#,
    );
    let report = run_experiment(&exp, 1, &Quiet);
    let first = report.runs[0].curve.first().map(|p| p.mean_steps).unwrap_or(0.0);
    assert!(first > 5.0, "random start policy should need many steps, got {first}");
    let pct = report.summary.percent_from_optimal.unwrap_or(f64::MAX);
    assert!(pct < 15.0, "OLPOMDP ended {pct} % above optimal");
}

/// OLPOMDP against a plain step-by-step loop written from the algorithm:
/// act at theta_t, z <- beta z + score(theta_t), then theta += lr ((r - b) z
/// + c grad H) / N per agent, traces reset at each episode's end.
#[test]
fn olpomdp_follows_the_online_rule() {
    use sweep::engine::env::EnvState;
    use sweep::engine::policy::{OUTPUTS, Policy, sample};
    let (lr, b, c) = (0.005, -0.05, 0.3);
    for spec in [
        r#"{"map": "thesis-3x3", "agents": 2, "reward": "global"}"#,
        r#"{"map": "thesis-3x3", "sensor_window": 1, "observe_last_move": true, "steps_per_estimate": 300}"#,
    ] {
        let problem = experiment(spec).problem();
        let (n, ni, nh, k) = (problem.world.agents, problem.shape.inputs, problem.shape.hidden, problem.shape.params());
        let start = problem.shape.init(0.5, &mut Rng::new(5, 0));
        let mut theta = start.clone();
        let mut rng = Rng::new(21, 0);
        let mut env = EnvState::new(&problem.world);
        env.reset_random(&problem.world, &mut rng);
        let mut z = vec![vec![0.0; k]; n];
        let (mut x, mut h) = (vec![vec![0.0; ni]; n], vec![vec![0.0; nh]; n]);
        let mut p = vec![[0.0; OUTPUTS]; n];
        let mut actions = vec![0usize; n];
        let mut rewards = vec![0.0; n];
        let (mut t, mut episodes) = (0, 0);
        while t < problem.steps_per_estimate {
            if env.done() {
                env.reset_random(&problem.world, &mut rng);
                continue;
            }
            let net = Policy::new(problem.shape, &theta);
            for a in 0..n {
                problem.sensor.observe(&env.values, &env.positions, a, env.last_move(a), &mut x[a]);
                net.forward(&x[a], &mut h[a], &mut p[a]);
                actions[a] = sample(&p[a], &mut rng);
            }
            let mut bonus = vec![0.0; k];
            for a in 0..n {
                z[a].iter_mut().for_each(|v| *v *= problem.beta);
                net.add_score(&x[a], &h[a], &p[a], actions[a], 1.0, &mut z[a]);
                // grad H = sum_u p_u (-ln p_u - H) grad log p_u.
                let entropy: f64 = -p[a].iter().map(|q| q * q.ln()).sum::<f64>();
                for u in 0..OUTPUTS {
                    let w = c / n as f64 * p[a][u] * (-p[a][u].ln() - entropy);
                    net.add_score(&x[a], &h[a], &p[a], u, w, &mut bonus);
                }
            }
            let done = env.step(&problem.world, &actions, &mut rewards);
            t += 1;
            for a in 0..n {
                for (th, zi) in theta.iter_mut().zip(&z[a]) {
                    *th += lr * (rewards[a] - b) / n as f64 * zi;
                }
            }
            for (th, g) in theta.iter_mut().zip(&bonus) {
                *th += lr * g;
            }
            if done {
                episodes += 1;
                z.iter_mut().for_each(|v| v.fill(0.0));
                env.reset_random(&problem.world, &mut rng);
            }
        }
        let mut online = sweep::engine::train::olpomdp::Online::default();
        let mut moved = start.clone();
        let (stats, _) = online.segment(&problem, &mut moved, lr, b, c, &mut Rng::new(21, 0));
        assert!(episodes > 2 && stats.episodes_completed == episodes, "{spec}: {episodes} episodes");
        let size = theta.iter().zip(&start).fold(0.0f64, |m, (a, s)| m.max((a - s).abs()));
        let diff = moved.iter().zip(&theta).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(size > 1e-3 && diff <= 1e-9 * size, "{spec}: theta differs by {diff:e} (moved {size:e})");
    }
}

fn all_finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn state_is_finite(s: &TrainingState) -> bool {
    all_finite(&s.theta)
        && all_finite(&s.gradient)
        && all_finite(&s.direction)
        && all_finite(&s.moments)
        && s.previous_baseline.is_finite()
        && s.filtered_baseline.is_none_or(f64::is_finite)
}

fn point_is_finite(p: &CurvePoint) -> bool {
    [p.mean_steps, p.mean_reward, p.gradient_norm_sq, p.step_size].iter().all(|x| x.is_finite())
}

/// With gradient_tolerance 0 this run goes on after converging: ||g||^2
/// underflows to 0 once the softmax saturates (update 2947), and at 2948 the
/// Polak-Ribiere gamma is 0/0. The guard ends the run there, keeping
/// update 2947's parameters; before it, theta was NaN from 2949 on.
#[test]
fn conjpomdp_divergence_stops_with_the_last_finite_parameters() {
    let exp = experiment(
        r#"{"map": "thesis-3x3", "runs": 1, "seed": 101, "evaluation_episodes": 100, "optimizer": {"max_updates": 3500, "gradient_tolerance": 0}}"#,
    );
    let problem = exp.problem();
    let mut trainer = Trainer::new(&problem, exp.optimizer, exp.run_seed(0));
    let curve = run_to_end(&mut trainer);
    assert_eq!(trainer.stopped(), Some(StopReason::Diverged));
    assert_eq!(trainer.diverged_at_update(), Some(2948));
    assert!(!trainer.interrupted());
    assert_eq!(curve.len(), 2947);
    assert_eq!(curve.last().map(|p| p.update), Some(2947));
    assert!(curve.iter().all(point_is_finite));
    assert!(state_is_finite(trainer.state()));
    assert_eq!(trainer.state().updates, 2947);
    // A stopped run stays stopped, also after a round trip through bytes.
    assert!(trainer.update().is_none());
    let bytes = trainer.state().to_bytes();
    let mut resumed = Trainer::from_bytes(&problem, exp.optimizer, &bytes).expect("valid state");
    assert!(resumed.update().is_none());
    assert_eq!(resumed.stopped(), Some(StopReason::Diverged));

    let outcome = train_run(&problem, &exp, 0, &Quiet);
    assert_eq!(outcome.stop_reason, StopReason::Diverged);
    assert_eq!((outcome.policy_updates, outcome.diverged_at_update), (2947, Some(2948)));
    assert_eq!(outcome.theta, trainer.state().theta);
    assert!(outcome.mean_steps.is_finite() && outcome.mean_discounted_return.is_finite());
    let json = serde_json::to_value(&outcome).expect("serialisable");
    assert_eq!(json["stop_reason"], "diverged");
    assert_eq!(json["diverged_at_update"], 2948);
}

/// Learning rates far beyond the spec's limit overflow theta: Adam at its
/// second update, OLPOMDP within its first segment (so the run keeps the
/// initial parameters). At 1e300 both merely saturate the softmax, with
/// finite numbers, and run to max_updates.
#[test]
fn absurd_learning_rates_stop_diverged_with_finite_parameters() {
    for (method, diverges_at) in [("adam", 2), ("olpomdp", 1), ("ppo", 1)] {
        let exp = experiment(&format!(
            r#"{{"map": "thesis-3x3", "seed": 101, "optimizer": {{"method": "{method}", "max_updates": 50, "gradient_tolerance": 0}}}}"#
        ));
        let problem = exp.problem();
        let mut settings = exp.optimizer;
        settings.learning_rate = 1e308;
        let mut trainer = Trainer::new(&problem, settings, exp.run_seed(0));
        let before = trainer.state().theta.clone();
        let curve = run_to_end(&mut trainer);
        assert_eq!(trainer.stopped(), Some(StopReason::Diverged), "{method}");
        assert_eq!(trainer.diverged_at_update(), Some(diverges_at), "{method}");
        assert_eq!(curve.len() as u64, diverges_at - 1, "{method}");
        assert!(curve.iter().all(point_is_finite), "{method}");
        assert!(state_is_finite(trainer.state()), "{method}");
        if diverges_at == 1 {
            assert_eq!(trainer.state().theta, before, "{method}");
        }
        settings.learning_rate = 1e300;
        let mut saturated = Trainer::new(&problem, settings, exp.run_seed(0));
        let curve = run_to_end(&mut saturated);
        assert_eq!(saturated.stopped(), Some(StopReason::MaxUpdates), "{method}");
        assert!(curve.iter().all(point_is_finite) && state_is_finite(saturated.state()), "{method}");
    }
}

/// Raises `stop` after `delay` on another thread while `trainer` runs;
/// returns the points of the updates that completed, and whether the flag
/// rose while an update was under way.
fn run_until_raised(trainer: &mut Trainer<'_>, stop: &AtomicBool, delay: Duration) -> (Vec<CurvePoint>, bool) {
    let mut curve = Vec::new();
    let mut mid_update = false;
    std::thread::scope(|scope| {
        scope.spawn(|| {
            std::thread::sleep(delay);
            stop.store(true, Ordering::Relaxed);
        });
        loop {
            let before = trainer.state().clone();
            let raised_before = stop.load(Ordering::Relaxed);
            match trainer.update() {
                Some(p) => curve.push(p),
                None => {
                    if trainer.interrupted() {
                        // The abandoned update left no trace.
                        assert_eq!(trainer.state(), &before);
                        assert_eq!(trainer.stopped(), None);
                        mid_update = !raised_before;
                    }
                    break;
                }
            }
        }
    });
    (curve, mid_update)
}

/// Updates interrupted mid-way by a stop flag (raised from another thread
/// at several delays, within long updates) leave the state as before the
/// update; resuming from its bytes ends bit-identically with the run never
/// interrupted, for CONJPOMDP, batched Adam and OLPOMDP.
#[test]
fn interrupted_updates_resume_bit_identically() {
    for spec in [
        r#"{"map": "thesis-6x6", "steps_per_estimate": 3000, "optimizer": {"max_updates": 4}}"#,
        r#"{"map": "thesis-6x6", "agents": 2, "baseline": "per_step", "steps_per_estimate": 1500, "optimizer": {"method": "adam", "rollouts": 3, "max_updates": 5}}"#,
        r#"{"map": "thesis-6x6", "baseline": "filtered", "steps_per_estimate": 6000, "optimizer": {"method": "olpomdp", "max_updates": 5, "gradient_tolerance": 0}}"#,
        r#"{"map": "thesis-6x6", "baseline": "per_step", "steps_per_estimate": 1500, "optimizer": {"method": "ppo", "rollouts": 2, "max_updates": 5, "gradient_tolerance": 0}}"#,
    ] {
        let exp = experiment(spec);
        let problem = exp.problem();
        let mut whole = Trainer::new(&problem, exp.optimizer, 3).with_threads(2);
        let started = Instant::now();
        let full_curve = run_to_end(&mut whole);
        let per_update = started.elapsed() / full_curve.len().max(1) as u32;
        let mut mid_update = 0;
        for fraction in [0.1, 0.45, 0.8] {
            let stop = AtomicBool::new(false);
            let mut bytes = Trainer::new(&problem, exp.optimizer, 3).state().to_bytes();
            let mut curve = Vec::new();
            for attempt in 1.. {
                stop.store(false, Ordering::Relaxed);
                let mut t = Trainer::from_bytes(&problem, exp.optimizer, &bytes).expect("valid state").with_threads(2);
                t = t.with_stop(&stop);
                // Later attempts wait longer, so that every attempt can make progress.
                let delay = per_update.mul_f64(fraction * attempt as f64);
                let (points, mid) = run_until_raised(&mut t, &stop, delay);
                curve.extend(points);
                mid_update += usize::from(mid);
                bytes = t.state().to_bytes();
                if t.stopped().is_some() {
                    assert_eq!(t.state(), whole.state(), "{spec}: raised at {fraction} of an update");
                    break;
                }
            }
            assert_eq!(curve, full_curve, "{spec}: raised at {fraction} of an update");
        }
        // Timing decides where each flag lands; dozens land inside updates.
        assert!(mid_update > 0, "{spec}: no update was interrupted under way");
    }
}

/// A raised flag ends the final evaluation promptly with `Interrupted`; an
/// unraised one changes nothing.
#[test]
fn evaluation_stops_on_the_flag() {
    let exp = experiment(
        r#"{"map": "thesis-8x8", "runs": 1, "evaluation_episodes": 100000, "optimizer": {"max_updates": 1}}"#,
    );
    let problem = exp.problem();
    let trained = || {
        let mut t = Trainer::new(&problem, exp.optimizer, exp.run_seed(0));
        run_to_end(&mut t);
        t
    };
    let stop = AtomicBool::new(true);
    assert_eq!(finish_run(&problem, &exp, 0, trained(), Vec::new(), Some(&stop)).err(), Some(Interrupted));
    // Raised during the evaluation (of a near-random policy: far more than
    // the wait of work): it returns within a fraction of a second.
    stop.store(false, Ordering::Relaxed);
    let started = Instant::now();
    let result = std::thread::scope(|scope| {
        scope.spawn(|| {
            std::thread::sleep(Duration::from_millis(200));
            stop.store(true, Ordering::Relaxed);
        });
        finish_run(&problem, &exp, 0, trained(), Vec::new(), Some(&stop))
    });
    assert_eq!(result.err(), Some(Interrupted));
    assert!(started.elapsed() < Duration::from_secs(2), "{:?}", started.elapsed());

    let small =
        experiment(r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 200, "optimizer": {"max_updates": 20}}"#);
    let problem = small.problem();
    let lowered = AtomicBool::new(false);
    let mut t = Trainer::new(&problem, small.optimizer, small.run_seed(0)).with_stop(&lowered);
    let curve = run_to_end(&mut t);
    let with_flag = finish_run(&problem, &small, 0, t, curve, Some(&lowered)).expect("not raised");
    assert_eq!(with_flag, train_run(&problem, &small, 0, &Quiet));
}

/// A small trained result pinned bit for bit: an accidental change to the
/// numerics (sensor, network, GPOMDP, line search, RNG draws) fails here.
/// A deliberate change re-pins these values and says so in the README.
#[test]
fn a_small_training_result_is_pinned() {
    let exp = experiment(
        r#"{"name": "golden", "map": "thesis-3x3", "runs": 2, "evaluation_episodes": 200, "optimizer": {"max_updates": 300}}"#,
    );
    let report = run_experiment(&exp, 2, &Quiet);
    let pinned = [
        (1, "fe604f7469dd411dfd3f802bc52d8e26394336c76c3514a78daf44480143eab1", 4.775),
        (2, "83951ad48ee391a85697df15fe208bb75b6f7bd5202d2676e1a551e003fe9b16", 3.615),
    ];
    for (run, (seed, sha, steps)) in report.runs.iter().zip(pinned) {
        assert_eq!(run.seed, seed);
        assert_eq!(run.parameters_sha256, sha, "run with seed {seed}: the trained parameters changed");
        assert_eq!(run.mean_steps, steps, "run with seed {seed}: its evaluation changed");
        assert_eq!(run.policy_updates, 300);
    }
}

/// Under mixed teams each team size keeps its own filtered baseline (a
/// team's global reward per step grows with its size): hand-called segments
/// with per-size baselines give the trainer's parameters bit for bit.
#[test]
fn olpomdp_keeps_one_baseline_per_team_size() {
    let exp = experiment(
        r#"{"map": "thesis-3x3", "observe_others": "density", "reward": "global", "train_agents": [1, 2], "baseline": "filtered", "optimizer": {"method": "olpomdp", "learning_rate": 0.01, "max_updates": 6, "gradient_tolerance": 0}}"#,
    );
    let problem = exp.problem();
    let training = exp.training_set();
    let mut trainer = Trainer::new(&problem, exp.optimizer, 4).with_training(&training);
    run_to_end(&mut trainer);
    let mut rng = Rng::new(4, 0);
    let mut theta = problem.shape.init(problem.init_scale, &mut rng);
    let mut online = sweep::engine::train::olpomdp::Online::default();
    let mut filtered: [Option<f64>; 2] = [None, None];
    for t in 0..6 {
        let b = filtered[t % 2].unwrap_or(0.0);
        let (stats, _) = online.segment(&training.problems()[t % 2], &mut theta, 0.01, b, 0.0, &mut rng);
        let r = stats.mean_reward;
        filtered[t % 2] = Some(filtered[t % 2].map_or(r, |f| f + BASELINE_FILTER_ALPHA * (r - f)));
    }
    assert_eq!(trainer.state().theta, theta);
    assert_eq!(trainer.state().team_baselines.iter().map(|p| p.1).collect::<Vec<_>>(), filtered.to_vec());
}

/// The teams table alone trains the two 8x8 rows it needs and a specialist
/// for 4 and 8 robots, and sets every policy's mean beside the specialist's.
#[test]
fn the_teams_table_compares_each_policy_with_the_specialists() {
    use sweep::studies::beyond::{Options, Table, run};
    let report = run(&Options { quick: true, tables: &[Table::Teams], seed: None }, 2, &Quiet);
    let rows: Vec<(usize, &str)> = report.rows.iter().map(|r| (r.agents, r.label)).collect();
    assert_eq!(rows, [(1, "sweep online"), (2, "sweep recommended")]);
    let specialists: Vec<usize> = report.team_specialists.iter().map(|s| s.agents).collect();
    assert_eq!(specialists, [1, 2, 4, 8]);
    assert_eq!(report.team_specialists[1].mean_steps, report.rows[1].ours.mean_steps);
    assert_eq!(
        report.generalisation.iter().map(|s| s.trained_with.clone()).collect::<Vec<_>>(),
        [vec![2], vec![1, 2, 4], vec![1, 2, 4, 8], vec![1, 2, 4, 8]]
    );
    for set in &report.generalisation {
        for (row, s) in set.rows.iter().zip(&report.team_specialists) {
            assert_eq!(row.agents, s.agents);
            assert_eq!(row.percent_of_specialist, Some(100.0 * row.mean_steps / s.mean_steps));
        }
    }
}
