//! `sweep serve` and `sweep train` give the same outcome for the same spec:
//! summary, stop reason and parameter hash, for random small specs and
//! seeds, including ones that diverge (absurd learning rates, gradient
//! tolerance 0). Also the spec whose NaN gradient norm once failed on the
//! server: it now ends `diverged` on both paths, with equal curves.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use serde_json::Value;
use sweep::engine::experiment::{Quiet, run_experiment};
use sweep::engine::spec::Experiment;

async fn get(url: &str) -> Value {
    reqwest::get(url).await.unwrap().json().await.unwrap()
}

/// Submits `spec`, waits for the end, and compares it with a local run.
async fn same_on_both_paths(server: &common::TestServer, spec: &str) -> Vec<String> {
    let id = common::submit(&server.http, spec, None).await;
    let end = common::watch_to_end(server, &id).await;
    assert_eq!(end.state_name, "succeeded", "{spec}: {}", end.error);
    let served = get(&format!("{}/v1/experiments/{id}/evaluation", server.http)).await;
    let local = run_experiment(&Experiment::from_json(spec).unwrap(), 1, &Quiet);
    let local_json = serde_json::to_value(&local).unwrap();
    assert_eq!(served["summary"], local_json["summary"], "{spec}");
    let mut reasons = Vec::new();
    for (s, l) in served["runs"].as_array().unwrap().iter().zip(local_json["runs"].as_array().unwrap()) {
        assert_eq!(s["parameters_sha256"], l["parameters_sha256"], "{spec}");
        assert_eq!(s["stop_reason"], l["stop_reason"], "{spec}");
        assert_eq!(s["diverged_at_update"], l["diverged_at_update"], "{spec}");
        reasons.push(s["stop_reason"].as_str().unwrap().to_string());
    }
    // The curve as served equals the local one, point for point.
    let curve = get(&format!("{}/v1/experiments/{id}/curve?max_points=100000", server.http)).await;
    for (run, local_run) in curve["runs"].as_array().unwrap().iter().zip(&local.runs) {
        let points = run["points"].as_array().unwrap();
        assert_eq!(points.len(), local_run.curve.len(), "{spec}");
        for (p, q) in points.iter().zip(&local_run.curve) {
            assert_eq!(p["gradient_norm_sq"].as_f64(), Some(q.gradient_norm_sq), "{spec}");
            assert_eq!(p["mean_steps"].as_f64(), Some(q.mean_steps), "{spec}");
        }
    }
    reasons
}

#[test]
fn the_diverging_spec_succeeds_on_the_server_as_in_train() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        let server = common::start("diverge", 1).await;
        let spec = r#"{"map": "thesis-3x3", "runs": 1, "seed": 101, "evaluation_episodes": 200, "optimizer": {"max_updates": 3500, "gradient_tolerance": 0}}"#;
        assert_eq!(same_on_both_paths(&server, spec).await, ["diverged"]);
        server.stop().await;
    });
}

fn small_spec() -> impl Strategy<Value = String> {
    (
        prop_oneof![Just("conjpomdp"), Just("adam"), Just("olpomdp")],
        // The largest rates and steps a spec allows: s0 = 1000 saturates the
        // softmax at once and, with tolerance 0, diverges within a few updates.
        prop_oneof![Just(0.01), Just(10.0)],
        prop_oneof![1 => Just(0.01), 2 => Just(1000.0)],
        prop_oneof![3 => Just(0.0), 1 => Just(1e-6)],
        5u64..60,
        1usize..3,
        any::<u32>(),
    )
        .prop_map(|(method, lr, step, tolerance, updates, runs, seed)| {
            format!(
                r#"{{"map": "thesis-3x3", "runs": {runs}, "seed": {seed}, "evaluation_episodes": 30, "optimizer": {{"method": "{method}", "learning_rate": {lr:e}, "initial_step": {step:e}, "gradient_tolerance": {tolerance:e}, "max_updates": {updates}}}}}"#
            )
        })
}

#[test]
fn random_specs_give_the_same_outcome_on_both_paths() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let server = rt.block_on(common::start("paths", 2));
    // A fixed seed: the same specs on every machine, so the check that some
    // of them diverge cannot flake.
    let config = Config { cases: 16, failure_persistence: None, ..Config::default() };
    let mut runner = TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &[7; 32]));
    let reasons = std::sync::Mutex::new(std::collections::BTreeSet::new());
    runner
        .run(&small_spec(), |spec| {
            let seen = rt.block_on(same_on_both_paths(&server, &spec));
            reasons.lock().unwrap().extend(seen);
            Ok(())
        })
        .unwrap();
    let reasons = reasons.into_inner().unwrap();
    eprintln!("stop reasons seen: {reasons:?}");
    assert!(reasons.contains("diverged"), "no drawn spec diverged: {reasons:?}");
    rt.block_on(server.stop());
}
