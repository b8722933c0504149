//! Bounded resources: Act's sensor-table cache, grid and message size
//! limits, the queue cap, and the protocol's answers to what it refuses.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use common::{start_with, test_settings, watch_to_end};
use serde_json::{Value, json};
use sweep::service::grpc::pb;
use tonic::Code;

async fn post(url: &str, body: &str) -> (u16, Value, reqwest::header::HeaderMap) {
    let r = reqwest::Client::new()
        .post(url)
        .header("content-type", "application/json")
        .body(body.to_string())
        .send()
        .await
        .unwrap();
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
            let r = reqwest::Client::new()
                .post(&url)
                .header("Idempotency-Key", key)
                .header("content-type", "application/json")
                .body(body)
                .send()
                .await
                .unwrap();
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

async fn submit(server: &common::TestServer, spec: &str) -> String {
    let (status, created, _) = post(&format!("{}/v1/experiments", server.http), spec).await;
    assert_eq!(status, 201, "{created}");
    created["id"].as_str().unwrap().to_string()
}

async fn state_of(server: &common::TestServer, id: &str) -> Value {
    reqwest::get(format!("{}/v1/experiments/{id}", server.http)).await.unwrap().json().await.unwrap()
}

/// Time from cancel until no training thread of the experiment is left.
async fn cancel_latency(server: &common::TestServer, id: &str) -> std::time::Duration {
    let started = std::time::Instant::now();
    let (status, body, _) = post(&format!("{}/v1/experiments/{id}/cancel", server.http), "").await;
    assert_eq!(status, 200, "{body}");
    while server.app.running.lock().unwrap().contains_key(id) {
        assert!(started.elapsed() < std::time::Duration::from_secs(30), "cancel never took effect");
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    started.elapsed()
}

/// Cancel takes effect within about a second inside one long policy update
/// (an estimate of 10^6 steps) and inside a long final evaluation.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_interrupts_a_long_update_and_the_final_evaluation() {
    let server = start_with("interrupt", test_settings(1)).await;
    let long_update =
        r#"{"map": "thesis-8x8", "runs": 1, "steps_per_estimate": 1000000, "optimizer": {"max_updates": 3}}"#;
    let id = submit(&server, long_update).await;
    while state_of(&server, &id).await["state"] != "running" {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    tokio::time::sleep(std::time::Duration::from_millis(700)).await;
    let took = cancel_latency(&server, &id).await;
    eprintln!("cancel inside an update took {took:?}");
    assert!(took < std::time::Duration::from_secs(2), "{took:?}");

    let long_evaluation = r#"{"map": "thesis-8x8", "runs": 1, "evaluation_episodes": 100000, "max_episode_steps": 20000, "optimizer": {"max_updates": 1}}"#;
    let id = submit(&server, long_evaluation).await;
    while state_of(&server, &id).await["updates_done"].as_u64().unwrap_or(0) < 1 {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    let took = cancel_latency(&server, &id).await;
    eprintln!("cancel inside the final evaluation took {took:?}");
    assert!(took < std::time::Duration::from_secs(2), "{took:?}");
    server.stop().await;
}

/// A run past its wall-time budget fails with that reason, and a retry
/// queues it again from its checkpoint.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_past_its_wall_budget_fails_with_that_reason_and_can_be_retried() {
    let settings = sweep::service::JobSettings { lease: std::time::Duration::from_secs(1), ..test_settings(1) };
    let server = start_with("budget", settings).await;
    let spec = r#"{"map": "thesis-8x8", "runs": 1, "max_wall_seconds": 1, "optimizer": {"max_updates": 1000000, "gradient_tolerance": 0}}"#;
    let id = submit(&server, spec).await;
    let end = watch_to_end(&server, &id).await;
    assert_eq!(end.state_name, "failed");
    assert!(end.error.contains("wall-time budget of 1 s"), "{}", end.error);
    let (status, body, _) = post(&format!("{}/v1/experiments/{id}/retry", server.http), "").await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["state"], "queued");
    let (status, body, _) = post(&format!("{}/v1/experiments/{id}/retry", server.http), "").await;
    assert_eq!(status, 409, "only failed or cancelled experiments: {body}");
    server.stop().await;
}

/// Sends raw bytes as the request message, whatever they are.
#[derive(Default)]
struct RawCodec;

struct RawEncoder;
struct RawDecoder;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        use prost::bytes::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        use prost::bytes::Buf;
        Ok(Some(src.copy_to_bytes(src.remaining()).to_vec()))
    }
}

/// A request that is not protobuf is the client's error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_protobuf_is_invalid_argument() {
    let server = start_with("malformed", test_settings(0)).await;
    let channel = tonic::transport::Channel::from_shared(server.grpc.clone()).unwrap().connect().await.unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.unwrap();
    let path = axum::http::uri::PathAndQuery::from_static("/sweep.v1.PolicyService/Act");
    // Field 1 (string) claiming 100 bytes that are not there.
    let status = grpc.unary(tonic::Request::new(vec![0x0a, 100, b'x']), path, RawCodec).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    server.stop().await;
}

/// A spec whose worst case exceeds the server's cost limits is refused at
/// submission with the field, the estimate and the flag, over REST and gRPC;
/// a sweep names the child.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn costly_specs_are_refused_at_submission() {
    let limits = sweep::engine::cost::CostLimits { run_agent_steps: 50_000_000, ..Default::default() };
    let settings = sweep::service::JobSettings { cost_limits: limits, ..test_settings(0) };
    let server = start_with("cost", settings).await;
    let url = format!("{}/v1/experiments", server.http);
    // 100 000 updates x 6 estimates x 100 steps = 6e7 agent-steps.
    let big = r#"{"map": "thesis-3x3", "runs": 1, "optimizer": {"max_updates": 100000}}"#;
    let (status, body, _) = post(&url, big).await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["field"], "optimizer.max_updates", "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("--max-run-agent-steps") && message.contains("60"), "{message}");
    let (status, body, _) = post(&url, r#"{"map": "thesis-3x3", "runs": 1, "optimizer": {"max_updates": 1000}}"#).await;
    assert_eq!(status, 201, "{body}");

    let sweep = r#"{"map": "thesis-3x3", "runs": 1, "sweep": {"grid": {"optimizer.max_updates": [1000, 100000]}}}"#;
    let (status, body, _) = post(&format!("{}/v1/sweeps", server.http), sweep).await;
    assert_eq!(status, 400, "{body}");
    assert!(body["error"]["message"].as_str().unwrap().starts_with("sweep child 1:"), "{body}");

    let mut grpc = server.experiments().await;
    let status = grpc
        .create_experiment(pb::CreateExperimentRequest { spec_json: big.into(), ..Default::default() })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("optimizer.max_updates"), "{}", status.message());
    server.stop().await;
}

/// One caller's watch streams are capped over gRPC and SSE together; a
/// closed stream frees its place.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_caller_cannot_hold_unbounded_watch_streams() {
    let net = sweep::service::NetSettings { max_streams_per_caller: 2, ..Default::default() };
    let server = common::start_with_net("streams-cap", test_settings(0), net).await;
    let spec = r#"{"map": "thesis-3x3", "runs": 1, "optimizer": {"max_updates": 5}}"#;
    let (_, created, _) = post(&format!("{}/v1/experiments", server.http), spec).await;
    let id = created["id"].as_str().unwrap().to_string();
    let watch = || pb::WatchExperimentRequest { id: id.clone() };
    let mut exp = server.experiments().await;
    let mut first = exp.watch_experiment(watch()).await.unwrap().into_inner();
    first.message().await.unwrap().expect("the queued experiment as it is");
    // No worker: the experiment stays queued and the feed stays open.
    let sse = reqwest::get(format!("{}/v1/experiments/{id}/events", server.http)).await.unwrap();
    assert_eq!(sse.status().as_u16(), 200);
    let refused = exp.watch_experiment(watch()).await.unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(refused.message().contains("--max-streams-per-caller"), "{refused:?}");
    let third = reqwest::get(format!("{}/v1/experiments/{id}/events", server.http)).await.unwrap();
    assert_eq!(third.status().as_u16(), 429);
    drop(first);
    let mut reopened = None;
    for _ in 0..50 {
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        if let Ok(stream) = exp.watch_experiment(watch()).await {
            reopened = Some(stream);
            break;
        }
    }
    assert!(reopened.is_some(), "a closed stream's place was never freed");
    drop(sse);
    server.stop().await;
}

/// A learning curve answer carries at most 10 000 points per run, whatever
/// `max_points` asks (0 over REST included).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_curve_answer_is_bounded() {
    let server = start_with("curve-cap", test_settings(1)).await;
    let spec = r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 10, "steps_per_estimate": 10,
        "optimizer": {"method": "adam", "max_updates": 10050, "gradient_tolerance": 0}}"#;
    let (_, created, _) = post(&format!("{}/v1/experiments", server.http), spec).await;
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(watch_to_end(&server, &id).await.state_name, "succeeded");
    let points = |max: &str| {
        let url = format!("{}/v1/experiments/{id}/curve?max_points={max}", server.http);
        async move {
            let v: Value = reqwest::get(url).await.unwrap().json().await.unwrap();
            v["runs"][0]["points"].as_array().unwrap().len()
        }
    };
    let most = points("10000").await;
    assert!((5000..=10_000).contains(&most), "{most}");
    assert_eq!(points("0").await, most);
    assert_eq!(points("4000000000").await, most);
    let mut exp = server.experiments().await;
    let curve =
        exp.get_learning_curve(pb::GetLearningCurveRequest { id: id.clone(), max_points: u32::MAX }).await.unwrap();
    assert_eq!(curve.into_inner().runs[0].points.len(), most);
    server.stop().await;
}

/// A WatchPolicy stream the client drops gives its place back although the
/// channel stays quiet (nothing is sent that could fail).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dropped_policy_watch_frees_its_place_on_a_quiet_channel() {
    let net = sweep::service::NetSettings { max_streams_per_caller: 1, ..Default::default() };
    let server = common::start_with_net("streams-policy", test_settings(1), net).await;
    common::publish_small_policy(&server, "quiet").await;
    let mut policies = server.policies().await;
    let watch = || pb::WatchPolicyRequest { channel: "quiet".into() };
    let mut first = policies.watch_policy(watch()).await.unwrap().into_inner();
    first.message().await.unwrap().expect("the version served now");
    assert_eq!(policies.watch_policy(watch()).await.unwrap_err().code(), Code::ResourceExhausted);
    drop(first);
    let mut reopened = false;
    for _ in 0..50 {
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        if policies.watch_policy(watch()).await.is_ok() {
            reopened = true;
            break;
        }
    }
    assert!(reopened, "the dropped watch kept its place");
    server.stop().await;
}
