//! Engine benchmarks: `cargo bench --bench engine`.
//! Throughput is reported in agent-steps (one agent's move = one element).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;
use sweep::engine::env::EnvState;
use sweep::engine::gpomdp::{Offset, Record, fast_estimate, trace_estimate};
use sweep::engine::policy::{OUTPUTS, Policy};
use sweep::engine::rng::Rng;
use sweep::engine::spec::Experiment;
use sweep::engine::train::Trainer;

fn experiment(json: &str) -> Experiment {
    Experiment::from_json(json).unwrap_or_else(|e| panic!("bench spec: {e}"))
}

fn benches(c: &mut Criterion) {
    let exp = experiment(r#"{"map": "thesis-8x8"}"#);
    let problem = exp.problem();
    let mut rng = Rng::new(1, 0);
    let theta = problem.shape.init(0.1, &mut rng);
    let net = Policy::new(problem.shape, &theta);
    let mut env = EnvState::new(&problem.world);
    env.reset_random(&problem.world, &mut rng);
    let mut x = vec![0.0; problem.shape.inputs];
    let mut hidden = vec![0.0; problem.shape.hidden];
    let mut probs = [0.0; OUTPUTS];
    let mut grad = vec![0.0; problem.shape.params()];

    let mut g = c.benchmark_group("thesis-8x8, 48 hidden");
    g.throughput(Throughput::Elements(1));
    g.bench_function("sensor", |b| {
        b.iter(|| problem.sensor.observe_cells(black_box(env.cells()), &env.positions, 0, None, &mut x))
    });
    g.bench_function("forward", |b| b.iter(|| net.forward(black_box(&x), &mut hidden, &mut probs)));
    g.bench_function("score", |b| b.iter(|| net.add_score(black_box(&x), &hidden, &probs, 2, 0.5, &mut grad)));
    g.bench_function("policy step (forward + score)", |b| {
        b.iter(|| {
            net.forward(black_box(&x), &mut hidden, &mut probs);
            net.add_score(&x, &hidden, &probs, 2, 0.5, &mut grad);
        })
    });
    let t = problem.steps_per_estimate as u64;
    g.throughput(Throughput::Elements(t));
    let mut record = Record::default();
    g.bench_function("GPOMDP estimate, T=100, fast form", |b| {
        b.iter(|| {
            record.simulate(&problem, &theta, &mut rng);
            fast_estimate(&problem, &theta, &mut record, Offset::Constant(0.0), 0.0, &mut grad);
        })
    });
    g.bench_function("GPOMDP estimate, T=100, trace form", |b| {
        b.iter(|| {
            record.simulate(&problem, &theta, &mut rng);
            trace_estimate(&problem, &theta, &record, 0.0, &mut grad);
        })
    });
    g.finish();

    let two = experiment(r#"{"map": "thesis-8x8", "agents": 2}"#);
    let problem2 = two.problem();
    let theta2 = problem2.shape.init(0.1, &mut rng);
    let mut grad2 = vec![0.0; problem2.shape.params()];
    let mut g = c.benchmark_group("thesis-8x8, 2 agents, 64 hidden");
    g.throughput(Throughput::Elements(2 * problem2.steps_per_estimate as u64));
    g.bench_function("GPOMDP estimate, T=400, fast form", |b| {
        b.iter(|| {
            record.simulate(&problem2, &theta2, &mut rng);
            fast_estimate(&problem2, &theta2, &mut record, Offset::Constant(0.0), 0.0, &mut grad2);
        })
    });
    g.finish();

    let mut g = c.benchmark_group("full run");
    g.sample_size(10);
    g.bench_function("thesis-8x8, 1 agent, 200 policy updates", |b| {
        let mut settings = exp.optimizer;
        settings.max_updates = 200;
        b.iter(|| {
            let mut trainer = Trainer::new(&problem, settings, 1);
            trainer.run(|_| {}, || true);
            black_box(trainer.state().steps_during_learning)
        })
    });
    g.finish();
}

criterion_group!(engine, benches);
criterion_main!(engine);
