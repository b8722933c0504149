//! Bounded resources: Act's sensor-table cache, grid and message size
//! limits, the queue cap, and the protocol's answers to what it refuses.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{start_with, test_settings, watch_to_end};
use serde_json::{Value, json};
use sweep::service::grpc::pb;
use tonic::Code;

async fn post(url: &str, body: &str) -> (u16, Value, reqwest::header::HeaderMap) {
    let r = reqwest::Client::new().post(url).body(body.to_string()).send().await.unwrap();
    let (status, headers) = (r.status().as_u16(), r.headers().clone());
    (status, r.json().await.unwrap_or(Value::Null), headers)
}

fn rss_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb << 10)
}

/// 300 distinct grid sizes: the cached tables stay within the bound, and
/// the process grows by about that much at most.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_hundred_grid_sizes_stay_within_the_sensor_cache_bound() {
    let bound = 64 << 20;
    let server = start_with("cache", test_settings(1)).await;
    assert_eq!(server.app.settings.sensor_cache_bytes, bound, "the default bound");
    let spec = r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 10, "policy_channel": "cache", "optimizer": {"max_updates": 5}}"#;
    let (status, created, _) = post(&format!("{}/v1/experiments", server.http), spec).await;
    assert_eq!(status, 201, "{created}");
    assert_eq!(watch_to_end(&server, created["id"].as_str().unwrap()).await.state_name, "succeeded");
    let url = format!("{}/v1/policies/cache/act", server.http);
    let before = rss_bytes();
    let mut sizes = 0;
    for w in 13..=32 {
        for h in 18..=32 {
            let rows: Vec<String> = (0..h).map(|_| "#".repeat(w)).collect();
            let (status, body, _) = post(&url, &json!({"rows": rows, "positions": [[w - 1, h - 1]]}).to_string()).await;
            assert_eq!(status, 200, "{w}x{h}: {body}");
            sizes += 1;
            assert!(server.app.sensors.bytes() <= bound, "{} bytes cached", server.app.sensors.bytes());
        }
    }
    assert_eq!(sizes, 300);
    let grown = rss_bytes().saturating_sub(before);
    eprintln!("300 grid sizes: RSS grew {} MiB, cache holds {} MiB", grown >> 20, server.app.sensors.bytes() >> 20);
    assert!(grown <= bound as u64 + (32 << 20), "RSS grew by {} MiB", grown >> 20);

    // Beyond the Act limit: refused, naming the field and the flag.
    let rows: Vec<String> = (0..33).map(|_| ".".repeat(33)).collect();
    let (status, body, _) = post(&url, &json!({"rows": rows, "positions": [[0, 0]]}).to_string()).await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["field"], "rows");
    assert!(body["error"]["message"].as_str().unwrap().contains("--act-max-side"), "{body}");

    // WatchPolicy on a channel with nothing published is NOT_FOUND.
    let mut policies = server.policies().await;
    let status = policies.watch_policy(pb::WatchPolicyRequest { channel: "no-such-channel".into() }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound, "{status:?}");

    // A gRPC message above REST's 1 MiB body limit is refused.
    let big = pb::ActRequest { channel: "cache".into(), rows: vec!["#".repeat(1 << 20)], ..Default::default() };
    let status = policies.act(big).await.unwrap_err();
    assert_eq!(status.code(), Code::OutOfRange, "{status:?}");
    server.stop().await;
}

/// A full queue answers 429 with Retry-After (REST) and RESOURCE_EXHAUSTED
/// (gRPC); an idempotency key returns the first submission, and a key
/// reused for another body is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_queue_and_idempotency_keys() {
    let settings = sweep::service::JobSettings { workers: 0, max_queued_runs: 3, ..test_settings(0) };
    let server = start_with("queue", settings).await;
    let url = format!("{}/v1/experiments", server.http);
    let two = r#"{"map": "thesis-3x3", "runs": 2}"#;
    let keyed = |key: &'static str, body: &'static str| {
        let url = url.clone();
        async move {
            let r = reqwest::Client::new().post(&url).header("Idempotency-Key", key).body(body).send().await.unwrap();
            let status = r.status().as_u16();
            (status, r.json::<Value>().await.unwrap())
        }
    };
    let (status, first) = keyed("a", two).await;
    assert_eq!(status, 201, "{first}");
    let (status, again) = keyed("a", two).await;
    assert_eq!((status, &again["id"]), (200, &first["id"]), "{again}");
    let (status, other) = keyed("a", r#"{"map": "thesis-3x3", "runs": 1}"#).await;
    assert_eq!(status, 409, "{other}");
    assert!(other["error"]["message"].as_str().unwrap().contains("different request"), "{other}");

    let (status, body, headers) = post(&url, two).await;
    assert_eq!(status, 429, "{body}");
    assert_eq!(body["error"]["code"], "resource_exhausted");
    assert!(headers.get("retry-after").is_some());
    let mut grpc = server.experiments().await;
    let status = grpc
        .create_experiment(pb::CreateExperimentRequest { spec_json: two.into(), ..Default::default() })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.metadata().get("retry-after").is_some());

    // A retried gRPC submission with the same request_id is the same experiment.
    let one = r#"{"map": "thesis-3x3", "runs": 1}"#;
    let req = pb::CreateExperimentRequest { spec_json: one.into(), request_id: "grpc-1".into() };
    let a = grpc.create_experiment(req.clone()).await.unwrap().into_inner();
    let b = grpc.create_experiment(req).await.unwrap().into_inner();
    assert_eq!(a.id, b.id);
    server.stop().await;
}
