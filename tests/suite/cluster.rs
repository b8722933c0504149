//! Three processes on loopback against one real PostgreSQL: an API node and
//! two worker nodes. 30 experiments; one worker is SIGKILLed mid-run. Every
//! experiment completes exactly once, the killed worker's runs resume on the
//! other from their checkpoints, every run's final parameters equal those of
//! the same specs trained on one SQLite node, and a WatchPolicy stream on
//! the API node sees every publication, in order.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use common::post_ok as post;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use common::child::{self, Server};
use common::{Backend, fresh_store, start_on, test_settings};
use serde_json::Value;
use sha2::{Digest, Sha256};
use sqlx::Row;
use sweep::service::NetSettings;
use sweep::service::grpc::pb;

const EXPERIMENTS: usize = 30;

/// Experiment `i`: about a second of training per run, every third one
/// with two runs (so one experiment's runs spread over the workers).
fn spec(i: usize) -> String {
    let runs = if i.is_multiple_of(3) { 2 } else { 1 };
    format!(
        r#"{{"name": "c{i}", "map": "thesis-6x6", "runs": {runs}, "seed": {seed}, "steps_per_estimate": 1500,
            "evaluation_episodes": 20, "optimizer": {{"max_updates": 100, "gradient_tolerance": 0}}, "policy_channel": "fleet"}}"#,
        seed = 100 + i
    )
}

async fn get(base: &str, path: &str) -> Value {
    reqwest::get(format!("{base}{path}")).await.unwrap().json().await.unwrap()
}

async fn wait_until_succeeded(base: &str, ids: &[String], timeout: Duration) {
    let deadline = Instant::now() + timeout;
    for id in ids {
        loop {
            let e = get(base, &format!("/v1/experiments/{id}")).await;
            if e["state"] == "succeeded" {
                break;
            }
            assert!(e["state"] == "queued" || e["state"] == "running", "{e}");
            assert!(Instant::now() < deadline, "timed out: {e}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

/// (experiment name, run index) -> sha256 of the run's final parameters.
async fn final_parameters(location: &str) -> BTreeMap<(String, i64), String> {
    let store = sweep::service::store::Store::open_bare(location).await.unwrap();
    drop(store); // installs the drivers
    let pool = sqlx::AnyPool::connect(&if location.starts_with("postgres") {
        location.to_string()
    } else {
        format!("sqlite://{location}")
    })
    .await
    .unwrap();
    let rows =
        sqlx::query("SELECT e.name, r.run_index, r.theta FROM runs r JOIN experiments e ON e.id = r.experiment_id")
            .fetch_all(&pool)
            .await
            .unwrap();
    rows.iter()
        .map(|r| {
            let theta: Vec<u8> = r.get(2);
            ((r.get(0), r.get(1)), Sha256::digest(&theta).iter().map(|b| format!("{b:02x}")).collect())
        })
        .collect()
}

fn pid_of(server: &Server) -> u32 {
    server.child.id()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_and_two_workers_survive_a_sigkill_and_match_one_sqlite_node() {
    let url = fresh_store(Backend::Postgres, "cluster").await;
    // All three at once on the new database: one migrates, the others wait.
    let (api, workers) = std::thread::scope(|s| {
        let api = s.spawn(|| child::start(&url, &["--role", "api"]));
        let w0 = s.spawn(|| child::start(&url, &["--role", "worker"]));
        let w1 = s.spawn(|| child::start(&url, &["--role", "worker"]));
        (api.join().unwrap(), [w0.join().unwrap(), w1.join().unwrap()])
    });
    // A worker serves probes only.
    let status = reqwest::get(format!("{}/v1/experiments", workers[0].http)).await.unwrap().status();
    assert_eq!(status, 404);
    assert_eq!(reqwest::get(format!("{}/readyz", workers[0].http)).await.unwrap().status(), 200);

    // The first publication opens the channel; then a watcher on the API node.
    let first = post(&api.http, "/v1/experiments", &spec(0)).await["id"].as_str().unwrap().to_string();
    wait_until_succeeded(&api.http, std::slice::from_ref(&first), Duration::from_secs(60)).await;
    let mut policies = pb::policy_service_client::PolicyServiceClient::connect(api.grpc.clone()).await.unwrap();
    let mut stream =
        policies.watch_policy(pb::WatchPolicyRequest { channel: "fleet".into() }).await.unwrap().into_inner();
    let watcher = tokio::spawn(async move {
        let mut seen = Vec::new();
        while let Ok(Ok(Some(p))) = tokio::time::timeout(Duration::from_secs(30), stream.message()).await {
            seen.push(p.version);
            if seen.len() == EXPERIMENTS {
                break;
            }
        }
        seen
    });

    let mut ids = vec![first];
    for i in 1..EXPERIMENTS {
        ids.push(post(&api.http, "/v1/experiments", &spec(i)).await["id"].as_str().unwrap().to_string());
    }

    // SIGKILL worker 0 while it holds a run that has checkpointed.
    let pool = sqlx::PgPool::connect(&url).await.unwrap();
    let victim = format!("-{}-w", pid_of(&workers[0]));
    let deadline = Instant::now() + Duration::from_secs(60);
    let killed: Vec<(String, i64)> = loop {
        let held: Vec<(String, i64)> = sqlx::query_as(
            "SELECT experiment_id, run_index FROM runs r WHERE state = 'running' AND lock_by LIKE $1 \
             AND EXISTS (SELECT 1 FROM checkpoints c WHERE c.experiment_id = r.experiment_id AND c.run_index = r.run_index)",
        )
        .bind(format!("%{victim}%"))
        .fetch_all(&pool)
        .await
        .unwrap();
        if !held.is_empty() {
            break held;
        }
        assert!(Instant::now() < deadline, "worker 0 never held a checkpointed run");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let [victim_node, survivor] = workers;
    victim_node.kill();

    wait_until_succeeded(&api.http, &ids, Duration::from_secs(180)).await;

    // Exactly once: one succeeded row per experiment and run, one version each.
    let per_experiment: Vec<(String, i64)> =
        sqlx::query_as("SELECT experiment_id, COUNT(*) FROM policies WHERE channel = 'fleet' GROUP BY experiment_id")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert_eq!(per_experiment.len(), EXPERIMENTS);
    assert!(per_experiment.iter().all(|(_, n)| *n == 1), "{per_experiment:?}");
    let not_done: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM runs WHERE state != 'succeeded'").fetch_one(&pool).await.unwrap();
    assert_eq!(not_done, 0);

    // The killed runs were taken over and resumed from a checkpoint.
    let resumed: Vec<Value> =
        survivor.messages().into_iter().filter(|m| m["fields"]["message"] == "resuming from checkpoint").collect();
    for (experiment, run) in &killed {
        let attempts: i64 = sqlx::query_scalar("SELECT attempts FROM runs WHERE experiment_id = $1 AND run_index = $2")
            .bind(experiment)
            .bind(run)
            .fetch_one(&pool)
            .await
            .unwrap();
        assert!(attempts >= 2, "{experiment} run {run} was not taken over");
        assert!(
            resumed.iter().any(
                |m| m.to_string().contains(experiment.as_str()) && m["fields"]["updates"].as_u64().unwrap_or(0) > 0
            ),
            "{experiment} run {run} did not resume from a checkpoint on the survivor: {resumed:?}"
        );
    }

    // The watcher saw every version, in order, once.
    let seen = tokio::time::timeout(Duration::from_secs(30), watcher).await.unwrap().unwrap();
    assert_eq!(seen, (1..=EXPERIMENTS as u64).collect::<Vec<_>>());

    // The same specs on one SQLite node: the same parameters, bit for bit.
    let cluster = final_parameters(&url).await;
    drop((api, survivor));
    let sqlite = fresh_store(Backend::Sqlite, "cluster-reference").await;
    let single = start_on(&sqlite, test_settings(2), NetSettings::default()).await;
    let mut reference_ids = Vec::new();
    for i in 0..EXPERIMENTS {
        reference_ids.push(post(&single.http, "/v1/experiments", &spec(i)).await["id"].as_str().unwrap().to_string());
    }
    wait_until_succeeded(&single.http, &reference_ids, Duration::from_secs(180)).await;
    single.stop().await;
    let reference = final_parameters(&sqlite).await;
    assert_eq!(cluster.len(), 40);
    assert_eq!(cluster, reference);
}
