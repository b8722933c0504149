//! What no client can grow: bodies and messages of the routes open to
//! anyone, retries past the queue cap, ActStreams per caller, replays and
//! learning curves.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::time::Duration;

use common::{Backend, fresh_store, start_with, test_settings, watch_to_end};
use serde_json::Value;
use sweep::engine::spec::Experiment;
use sweep::engine::train::CurvePoint;
use sweep::service::grpc::pb;
use sweep::service::store::{Admission, Store};
use tonic::Code;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

async fn post(url: &str, content_type: &str, body: String) -> (u16, Value) {
    let r = reqwest::Client::new().post(url).header("content-type", content_type).body(body).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// The login form and gRPC health take a few KiB before anyone is known,
/// not the 1 MiB of an authenticated request; small ones still work.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn what_anyone_may_call_takes_only_small_messages() {
    let server = start_with("open-limits", test_settings(0)).await;
    let form = "application/x-www-form-urlencoded";
    let login = format!("{}/login", server.http);
    let (status, body) = post(&login, form, format!("token={}", "x".repeat(64 << 10))).await;
    assert_eq!(status, 413, "{body}");
    assert_eq!(body["error"]["code"], "payload_too_large", "{body}");
    let (status, _) = post(&login, form, "token=not-a-token".into()).await;
    assert_ne!(status, 413, "a small login form is read");
    // An authenticated route still takes a large body (here: a spec too
    // long to be valid, refused for what it says, not for its size).
    let padded = format!(r#"{{"map": "thesis-3x3", "name": "{}"}}"#, "n".repeat(64 << 10));
    let (status, body) = post(&format!("{}/v1/experiments", server.http), "application/json", padded).await;
    assert_ne!(status, 413, "{body}");

    let mut health =
        HealthClient::new(tonic::transport::Channel::from_shared(server.grpc.clone()).unwrap().connect_lazy());
    let big = HealthCheckRequest { service: "s".repeat(64 << 10) };
    let refused = health.check(big).await.unwrap_err();
    assert!(matches!(refused.code(), Code::OutOfRange | Code::ResourceExhausted), "{refused:?}");
    let ok = health.check(HealthCheckRequest { service: String::new() }).await.unwrap().into_inner();
    assert_eq!(ok.status, 1, "SERVING");
    server.stop().await;
}

/// Retrying a cancelled experiment queues its runs again only within
/// `--max-queued-runs`, as a new submission would.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retry_counts_against_the_queue_cap() {
    let settings = sweep::service::JobSettings { workers: 0, max_queued_runs: 3, ..test_settings(0) };
    let server = start_with("retry-cap", settings).await;
    let json = "application/json";
    let url = |path: &str| format!("{}{path}", server.http);
    let (status, a) = post(&url("/v1/experiments"), json, r#"{"map": "thesis-3x3", "runs": 2}"#.into()).await;
    assert_eq!(status, 201, "{a}");
    let a = a["id"].as_str().unwrap().to_string();
    assert_eq!(post(&url(&format!("/v1/experiments/{a}/cancel")), json, String::new()).await.0, 200);
    let (status, b) = post(&url("/v1/experiments"), json, r#"{"map": "thesis-3x3", "runs": 3}"#.into()).await;
    assert_eq!(status, 201, "{b}");
    let b = b["id"].as_str().unwrap().to_string();
    let (status, refused) = post(&url(&format!("/v1/experiments/{a}/retry")), json, String::new()).await;
    assert_eq!(status, 429, "{refused}");
    assert!(refused["error"]["message"].as_str().unwrap().contains("--max-queued-runs"), "{refused}");
    let mut grpc = server.experiments().await;
    let status = grpc.retry_experiment(pb::RetryExperimentRequest { id: a.clone() }).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert_eq!(server.app.store.get_experiment(&a).await.unwrap().state.as_str(), "cancelled");
    assert_eq!(post(&url(&format!("/v1/experiments/{b}/cancel")), json, String::new()).await.0, 200);
    let (status, retried) = post(&url(&format!("/v1/experiments/{a}/retry")), json, String::new()).await;
    assert_eq!((status, retried["state"].as_str()), (200, Some("queued")), "{retried}");
    server.stop().await;
}

/// An ActStream is a stream a caller holds as long as it likes: it counts
/// against `--max-streams-per-caller` with the watches, and a closed one
/// gives its place back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn act_streams_count_against_the_stream_cap() {
    let net = sweep::service::NetSettings { max_streams_per_caller: 1, ..Default::default() };
    let server = common::start_with_net("act-streams", test_settings(1), net).await;
    common::publish_small_policy(&server, "s").await;
    let act = pb::ActRequest {
        channel: "s".into(),
        rows: vec!["#..".into(), "...".into(), "..#".into()],
        positions: vec![pb::Position { x: 1, y: 1 }],
        ..Default::default()
    };
    let policies = server.policies().await;
    let (tx, first) = open_act_stream(policies.clone(), act.clone()).await;
    let mut replies = first.unwrap().into_inner();
    assert!(!replies.message().await.unwrap().unwrap().probabilities.is_empty());
    let (_tx2, second) = open_act_stream(policies.clone(), act.clone()).await;
    let refused = second.unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(refused.message().contains("--max-streams-per-caller"), "{refused:?}");
    drop((tx, replies));
    let mut reopened = false;
    for _ in 0..50 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        if let (_tx3, Ok(r)) = open_act_stream(policies.clone(), act.clone()).await {
            assert!(r.into_inner().message().await.unwrap().is_some());
            reopened = true;
            break;
        }
    }
    assert!(reopened, "a closed ActStream kept its place");
    server.stop().await;
}

type Policies = pb::policy_service_client::PolicyServiceClient<tonic::transport::Channel>;
type Replies = tonic::Response<tonic::Streaming<pb::ActResponse>>;

/// An ActStream that has sent `first` and stays open while the sender lives.
async fn open_act_stream(
    mut policies: Policies,
    first: pb::ActRequest,
) -> (tokio::sync::mpsc::Sender<pb::ActRequest>, Result<Replies, tonic::Status>) {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(first).await.unwrap();
    let call = policies.act_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await;
    (tx, call)
}

/// A replay of a policy that never finishes its map is cut at
/// `MAX_REPLAY_STEPS` moves, though the spec allows far longer episodes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_is_cut_at_its_step_bound() {
    let server = start_with("replay-cap", test_settings(1)).await;
    let spec = r#"{"map": "thesis-8x8", "runs": 1, "evaluation_episodes": 1, "max_episode_steps": 100000,
        "optimizer": {"max_updates": 1}}"#;
    let (status, created) = post(&format!("{}/v1/experiments", server.http), "application/json", spec.into()).await;
    assert_eq!(status, 201, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(watch_to_end(&server, &id).await.state_name, "succeeded");
    let replay: Value = reqwest::get(format!("{}/v1/experiments/{id}/replay?greedy=true&seed=0", server.http))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let steps = replay["steps"].as_array().unwrap_or_else(|| panic!("{replay}")).len();
    assert_eq!(steps, 5_001, "the start and 5 000 moves");
    assert_eq!(replay["cut"], true, "{}", replay["cut"]);
    server.stop().await;
}

/// With many runs each gets its share of the total a curve answer may
/// carry, however many points it asks for.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_curve_answer_shares_its_total_among_the_runs() {
    let store = Store::open(&fresh_store(Backend::Sqlite, "curve-total").await).await.unwrap();
    let exp = Experiment::from_json(r#"{"map": "thesis-3x3", "runs": 4}"#).unwrap();
    let (row, _) = store.create_experiment(&exp, None, 0, None, Admission::default()).await.unwrap();
    while let Some(claim) = store.claim("w", Duration::from_secs(60), 3).await.unwrap() {
        let points: Vec<CurvePoint> = (1..=100)
            .map(|u| CurvePoint {
                update: u,
                mean_steps: u as f64,
                mean_reward: 0.5,
                gradient_norm_sq: 1.0,
                steps_during_learning: u * 10,
                step_size: 0.1,
            })
            .collect();
        assert!(store.save_progress(&claim, Duration::from_secs(60), 100, 1, &points, None, 3).await.unwrap());
    }
    let lengths = |curve: Vec<(usize, Vec<CurvePoint>)>| curve.iter().map(|(_, p)| p.len()).collect::<Vec<_>>();
    assert_eq!(lengths(store.curve(&row.id, 1000, 1000).await.unwrap()), [100; 4]);
    assert_eq!(lengths(store.curve(&row.id, 1000, 40).await.unwrap()), [10; 4]);
    assert_eq!(lengths(store.curve(&row.id, 5, 40).await.unwrap()), [5; 4]);
}

/// A REST body of 1000 KiB stalled after `sent` bytes, on a raw connection
/// from `from` (any 127.x address is this machine's).
async fn stalled_post(http: &str, from: [u8; 4], sent: usize) -> tokio::net::TcpStream {
    use tokio::io::AsyncWriteExt;
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind((std::net::Ipv4Addr::from(from), 0).into()).unwrap();
    let mut s = socket.connect(http.trim_start_matches("http://").parse().unwrap()).await.unwrap();
    let head = format!(
        "POST /v1/experiments HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        1000 << 10
    );
    s.write_all(head.as_bytes()).await.unwrap();
    s.write_all(&vec![b' '; sent]).await.unwrap();
    s
}

/// A submission from `from` with a body of `size` bytes.
async fn post_from(http: &str, from: [u8; 4], size: usize) -> (u16, Value) {
    let client = reqwest::Client::builder().local_address(std::net::IpAddr::from(from)).build().unwrap();
    let body = format!(r#"{{"map": "thesis-3x3", "name": "{}"}}"#, "n".repeat(size.saturating_sub(40)));
    let r = client
        .post(format!("{http}/v1/experiments"))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Waits until the budget holds `bytes`.
async fn held_becomes(server: &common::TestServer, bytes: usize) {
    for _ in 0..100 {
        if server.app.bodies.held() == bytes {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("the body budget holds {} bytes, not {bytes}", server.app.bodies.held());
}

/// Request bodies together hold at most `--max-inflight-body-mib`, one
/// caller (here: an address) at most a quarter of it and at least one
/// request: past either a REST body gets 429 naming the flag; what a
/// closed connection held is given back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_bodies_share_one_bounded_budget() {
    let net = sweep::service::NetSettings { max_inflight_body_bytes: 2 << 20, ..Default::default() };
    let server = common::start_with_net("body-budget", test_settings(0), net).await;
    let declared = 1000 << 10;
    // Each holds its declared length from the start, though it sent 10 KiB.
    let a = stalled_post(&server.http, [127, 0, 0, 1], 10 << 10).await;
    held_becomes(&server, declared).await;
    // The same caller again: past its share (here one request) at once.
    let (status, body) = post_from(&server.http, [127, 0, 0, 1], 30 << 10).await;
    assert_eq!(status, 429, "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("a quarter of --max-inflight-body-mib"), "{body}");
    let b = stalled_post(&server.http, [127, 0, 0, 2], 10 << 10).await;
    held_becomes(&server, 2 * declared).await;
    // A third caller finds the budget full: it waits, then is refused.
    let (status, body) = post_from(&server.http, [127, 0, 0, 3], 100 << 10).await;
    assert_eq!(status, 429, "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("the most it may (--max-inflight-body-mib)"), "{body}");
    drop((a, b));
    held_becomes(&server, 0).await;
    let small = r#"{"map": "thesis-3x3"}"#;
    let (status, body) = post(&format!("{}/v1/experiments", server.http), "application/json", small.into()).await;
    assert_eq!(status, 201, "{body}");
    server.stop().await;
}

/// A gRPC request body that declares a message, sends 16 bytes of it and
/// no more, until its `end` sender is dropped: then it fails, and the
/// client resets the stream.
struct Declared {
    first: Option<u32>,
    end: tokio::sync::oneshot::Receiver<()>,
}

impl http_body::Body for Declared {
    type Data = axum::body::Bytes;
    type Error = std::io::Error;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        use std::future::Future;
        if let Some(len) = self.first.take() {
            let mut frame = vec![0u8];
            frame.extend_from_slice(&len.to_be_bytes());
            frame.extend_from_slice(&[0u8; 16]);
            return std::task::Poll::Ready(Some(Ok(http_body::Frame::data(frame.into()))));
        }
        match std::pin::Pin::new(&mut self.end).poll(cx) {
            std::task::Poll::Pending => std::task::Poll::Pending,
            std::task::Poll::Ready(_) => std::task::Poll::Ready(Some(Err(std::io::Error::other("ended by the test")))),
        }
    }
}

/// An ActStream from `from` whose first message declared `len` bytes;
/// dropping the sender ends it. Its replies, if the server answered.
async fn declared_stream(
    grpc: &str,
    from: [u8; 4],
    len: u32,
) -> (tokio::sync::oneshot::Sender<()>, axum::http::Response<tonic::body::Body>) {
    use tower::ServiceExt;
    let endpoint = tonic::transport::Channel::from_shared(grpc.to_string()).unwrap();
    let channel = endpoint.local_address(Some(std::net::IpAddr::from(from))).connect().await.unwrap();
    let (end_tx, end) = tokio::sync::oneshot::channel();
    let request = axum::http::Request::builder()
        .method("POST")
        .uri(format!("{grpc}/sweep.v1.PolicyService/ActStream"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(tonic::body::Body::new(Declared { first: Some(len), end }))
        .unwrap();
    let response = channel.oneshot(request).await.unwrap();
    (end_tx, response)
}

/// A gRPC stream holds the length its message declared (tonic reserves it
/// at the header) until it ends; past the budget a stream waits for room.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_messages_hold_what_they_declare_in_the_budget() {
    let net = sweep::service::NetSettings { max_inflight_body_bytes: 3 << 20, ..Default::default() };
    let server = common::start_with_net("grpc-budget", test_settings(0), net).await;
    // The largest message allowed: three of them are just over 3 MiB.
    let declared: u32 = 1 << 20;
    let each = declared as usize + 5;
    let first = declared_stream(&server.grpc, [127, 0, 0, 1], declared).await;
    held_becomes(&server, each).await;
    // Its caller's share (one largest request) is full: another ActStream
    // from the same address is refused at its first message.
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(pb::ActRequest { channel: "none".into(), ..Default::default() }).await.unwrap();
    let mut replies =
        server.policies().await.act_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    let refused = replies.get_mut().message().await.unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(refused.message().contains("--max-inflight-body-mib"), "{refused:?}");
    drop((tx, replies));
    let second = declared_stream(&server.grpc, [127, 0, 0, 2], declared).await;
    held_becomes(&server, 2 * each).await;
    // The third cannot have its 1 MiB: it waits, holding what was left (the
    // budget, never more), until the first goes.
    let third = declared_stream(&server.grpc, [127, 0, 0, 3], declared).await;
    held_becomes(&server, 3 << 20).await;
    drop(first);
    held_becomes(&server, 2 * each).await;
    drop((second, third));
    held_becomes(&server, 0).await;
    server.stop().await;
}
