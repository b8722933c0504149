//! The real server on ephemeral ports, over real HTTP and a real gRPC client.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use common::{SMALL_SPEC, start, watch_to_end};
use serde_json::{Value, json};
use sweep::engine::policy::{OUTPUTS, Policy, Shape};
use sweep::engine::sensor::{CLEAR_VALUE, ObserveOthers, Sensor, TARGET_VALUE};
use sweep::service::grpc::pb;
use tonic::Code;

async fn post(url: &str, body: &str) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(url)
        .header("content-type", "application/json")
        .body(body.to_string())
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn get(url: &str) -> (u16, Value) {
    let r = reqwest::get(url).await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_and_grpc_submissions_give_the_same_answers() {
    let server = start("both", 2).await;
    let (status, created) = post(&format!("{}/v1/experiments", server.http), SMALL_SPEC).await;
    assert_eq!(status, 201, "{created}");
    assert_eq!(created["state"], "queued");
    let rest_id = created["id"].as_str().unwrap().to_string();
    let mut grpc = server.experiments().await;
    let grpc_exp = grpc
        .create_experiment(pb::CreateExperimentRequest { spec_json: SMALL_SPEC.into(), ..Default::default() })
        .await
        .unwrap()
        .into_inner();
    for id in [&rest_id, &grpc_exp.id] {
        let done = watch_to_end(&server, id).await;
        assert_eq!(done.state_name, "succeeded", "{done:?}");
        assert_eq!(done.runs_done, 2);
    }
    // Evaluation: REST and gRPC agree, and both experiments (same spec, same
    // seed) agree with each other.
    let (status, rest_eval) = get(&format!("{}/v1/experiments/{rest_id}/evaluation", server.http)).await;
    assert_eq!(status, 200);
    let grpc_eval = grpc.get_evaluation(pb::GetEvaluationRequest { id: rest_id.clone() }).await.unwrap().into_inner();
    assert_eq!(serde_json::from_str::<Value>(&grpc_eval.evaluation_json).unwrap(), rest_eval);
    let other = grpc.get_evaluation(pb::GetEvaluationRequest { id: grpc_exp.id.clone() }).await.unwrap().into_inner();
    let other: Value = serde_json::from_str(&other.evaluation_json).unwrap();
    assert_eq!(other["summary"], rest_eval["summary"]);
    for field in ["mean_steps", "std_steps", "percent_from_optimal", "bad_runs", "mean_policy_updates"] {
        assert!(rest_eval["summary"][field].is_number(), "{field}");
    }
    // The server's numbers are the engine's: same spec trained locally.
    let exp = sweep::engine::spec::Experiment::from_json(SMALL_SPEC).unwrap();
    let local = sweep::engine::experiment::run_experiment(&exp, 1, &sweep::engine::experiment::Quiet);
    assert_eq!(rest_eval["runs"][0]["parameters_sha256"], local.runs[0].parameters_sha256);
    assert_eq!(rest_eval["summary"]["mean_steps"].as_f64(), Some(local.summary.mean_steps));
    // Curves: every update stored, same over both transports, downsampled on request.
    let (_, rest_curve) = get(&format!("{}/v1/experiments/{rest_id}/curve", server.http)).await;
    let grpc_curve = grpc
        .get_learning_curve(pb::GetLearningCurveRequest { id: rest_id.clone(), max_points: 0 })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(rest_curve["runs"].as_array().unwrap().len(), 2);
    let rest_points = rest_curve["runs"][0]["points"].as_array().unwrap();
    assert_eq!(rest_points.len() as u64, local.runs[0].policy_updates);
    assert_eq!(grpc_curve.runs[0].points.len(), rest_points.len());
    for (g, r) in grpc_curve.runs[0].points.iter().zip(rest_points) {
        assert_eq!(Some(g.mean_steps), r["mean_steps"].as_f64());
        assert_eq!(Some(g.update), r["update"].as_u64());
    }
    assert_eq!(local.runs[0].curve[5].mean_steps, grpc_curve.runs[0].points[5].mean_steps);
    let (_, small) = get(&format!("{}/v1/experiments/{rest_id}/curve?max_points=7", server.http)).await;
    let small = small["runs"][0]["points"].as_array().unwrap();
    let reference = sweep::service::store::downsample(&local.runs[0].curve, 7);
    assert_eq!(small.len(), reference.len());
    for (s, r) in small.iter().zip(&reference) {
        assert_eq!(s["update"].as_u64(), Some(r.update));
        assert_eq!(s["steps_during_learning"].as_u64(), Some(r.steps_during_learning));
        assert!((s["mean_steps"].as_f64().unwrap() - r.mean_steps).abs() <= 1e-9 * r.mean_steps.abs());
    }
    // Listing and filtering.
    let (_, list) = get(&format!("{}/v1/experiments?state=succeeded&page_size=1", server.http)).await;
    assert_eq!(list["experiments"].as_array().unwrap().len(), 1);
    let token = list["next_page_token"].as_str().unwrap();
    let (_, page2) =
        get(&format!("{}/v1/experiments?state=succeeded&page_size=1&page_token={token}", server.http)).await;
    assert_ne!(page2["experiments"][0]["id"], list["experiments"][0]["id"]);
    let listed = grpc.list_experiments(pb::ListExperimentsRequest {
        state: "running".into(),
        page_size: 10,
        page_token: String::new(),
    });
    assert!(listed.await.unwrap().into_inner().experiments.is_empty());
    server.stop().await;
}

/// The engine's own answer for the observation the test sends to Act.
fn engine_probs(
    p: &pb::Policy,
    rows: &[&str],
    positions: &[(usize, usize)],
    agent: usize,
    last_move: Option<usize>,
) -> [f64; OUTPUTS] {
    let (w, h) = (rows[0].len(), rows.len());
    let values: Vec<f64> =
        rows.iter().flat_map(|r| r.chars()).map(|c| if c == '#' { TARGET_VALUE } else { CLEAR_VALUE }).collect();
    let cells: Vec<usize> = positions.iter().map(|&(x, y)| y * w + x).collect();
    let layers: Vec<usize> = p.sensor_layers.iter().map(|&l| l as usize).collect();
    let mode: ObserveOthers = serde_json::from_value(json!(p.observe_others)).unwrap();
    let sensor = Sensor::for_grid(w, h, &layers, mode, positions.len())
        .with_window(p.sensor_window as usize)
        .with_last_move(p.observe_last_move);
    let mut x = vec![0.0; sensor.input_len()];
    sensor.observe(&values, &cells, agent, last_move, &mut x);
    let net = Policy::new(Shape { inputs: p.inputs as usize, hidden: p.hidden as usize }, &p.weights);
    let mut hidden = vec![0.0; p.hidden as usize];
    let mut probs = [0.0; OUTPUTS];
    net.forward(&x, &mut hidden, &mut probs);
    probs
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn policy_fetch_and_act_equal_the_engine() {
    let server = start("act", 2).await;
    let spec = r#"{"map": "thesis-6x6", "agents": 2, "observe_last_move": true, "runs": 1, "evaluation_episodes": 20, "policy_channel": "field-a", "optimizer": {"max_updates": 15}}"#;
    let (status, created) = post(&format!("{}/v1/experiments", server.http), spec).await;
    assert_eq!(status, 201, "{created}");
    let id = created["id"].as_str().unwrap();
    assert_eq!(watch_to_end(&server, id).await.state_name, "succeeded");
    let mut policies = server.policies().await;
    let target = Some(pb::get_policy_request::Target::Channel("field-a".into()));
    let p = policies.get_policy(pb::GetPolicyRequest { target, version: 0 }).await.unwrap().into_inner();
    assert_eq!((p.version, p.agents, p.observe_others.as_str(), p.observe_last_move), (1, 2, "relative", true));
    assert_eq!(p.actions, ["up", "left", "down", "right"]);
    assert_eq!(p.weights.len(), (p.hidden * p.inputs + p.hidden + 4 * p.hidden + 4) as usize);
    assert_eq!(p.sha256, sweep::engine::experiment::parameters_sha256(&p.weights));
    let by_exp = Some(pb::get_policy_request::Target::ExperimentId(id.into()));
    assert_eq!(
        policies.get_policy(pb::GetPolicyRequest { target: by_exp, version: 0 }).await.unwrap().into_inner().sha256,
        p.sha256
    );

    let rows = ["....#.", "#...#.", "#####.", ".####.", "..#...", "......"];
    let positions = [(1, 1), (4, 4)];
    let want = engine_probs(&p, &rows, &positions, 1, Some(2));
    assert_ne!(want, engine_probs(&p, &rows, &positions, 1, None), "the last move is an input");
    let req = pb::ActRequest {
        channel: "field-a".into(),
        rows: rows.iter().map(|r| r.to_string()).collect(),
        positions: positions.iter().map(|&(x, y)| pb::Position { x: x as u32, y: y as u32 }).collect(),
        agent: 1,
        greedy: true,
        seed: 0,
        version: 0,
        last_move: Some(2),
    };
    let got = policies.act(req.clone()).await.unwrap().into_inner();
    assert_eq!(got.probabilities, want.to_vec());
    assert_eq!(got.action as usize, sweep::engine::policy::greedy(&want));
    let body = json!({"rows": rows, "positions": [[1, 1], [4, 4]], "agent": 1, "greedy": true, "last_move": 2});
    let (status, rest) = post(&format!("{}/v1/policies/field-a/act", server.http), &body.to_string()).await;
    assert_eq!(status, 200, "{rest}");
    let rest_probs: Vec<f64> = rest["probabilities"].as_array().unwrap().iter().filter_map(Value::as_f64).collect();
    assert_eq!(rest_probs, want.to_vec());
    let batch = policies.act_batch(pb::ActBatchRequest { requests: vec![req.clone(), req.clone()] }).await.unwrap();
    assert_eq!(batch.into_inner().responses.len(), 2);
    // ETag: a second fetch with If-None-Match is 304.
    let client = reqwest::Client::new();
    let first = client.get(format!("{}/v1/policies/field-a", server.http)).send().await.unwrap();
    let etag = first.headers()["etag"].to_str().unwrap().to_string();
    let again =
        client.get(format!("{}/v1/policies/field-a", server.http)).header("If-None-Match", &etag).send().await.unwrap();
    assert_eq!(again.status().as_u16(), 304);
    // Bad observations are INVALID_ARGUMENT naming the field.
    let mut bad = req.clone();
    bad.positions.truncate(1);
    let e = policies.act(bad).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("positions"), "{}", e.message());
    let bad = pb::ActRequest { last_move: Some(4), ..req.clone() };
    let e = policies.act(bad).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("last_move"), "{}", e.message());
    let body = json!({"rows": rows, "positions": [[1, 1], [4, 4]], "agent": 1, "last_move": 7});
    let (status, e) = post(&format!("{}/v1/policies/field-a/act", server.http), &body.to_string()).await;
    assert_eq!((status, e["error"]["field"].as_str()), (400, Some("last_move")), "{e}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifty_concurrent_submissions_all_complete() {
    let server = start("fifty", 2).await;
    let spec = r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 10, "optimizer": {"max_updates": 3}}"#;
    let url = format!("{}/v1/experiments", server.http);
    let posts = (0..50).map(|_| {
        let url = url.clone();
        tokio::spawn(async move { post(&url, spec).await })
    });
    let mut ids = Vec::new();
    for p in posts {
        let (status, body) = p.await.unwrap();
        assert_eq!(status, 201, "{body}");
        ids.push(body["id"].as_str().unwrap().to_string());
    }
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), 50);
    for id in &ids {
        assert_eq!(watch_to_end(&server, id).await.state_name, "succeeded");
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_class_of_bad_input_gets_its_error() {
    let server = start("bad", 1).await;
    let url = format!("{}/v1/experiments", server.http);
    for (body, field, needle) in [
        (r#"{"map": "thesis-3x3""#, "", "not valid JSON"),
        (r#"{"map": "thesis-3x3", "agents": "two"}"#, "agents", "invalid type"),
        (r#"{"map": "thesis-3x3", "beta": 1.5}"#, "beta", "below 1"),
        (r#"{"map": "thesis-3x3", "colour": 1}"#, "colour", "unknown field"),
        (r#"{"map": "atlantis"}"#, "map", "unknown preset"),
        (r#"{"map": "thesis-3x3", "priority": "high"}"#, "priority", "integer"),
        (r#"{"map": "thesis-3x3", "policy_channel": "no spaces"}"#, "policy_channel", "letters"),
        (r#"[]"#, "", "JSON object"),
    ] {
        let (status, e) = post(&url, body).await;
        assert_eq!(status, 400, "{body}: {e}");
        assert_eq!(e["error"]["code"], "invalid_argument");
        assert_eq!(e["error"]["field"].as_str().unwrap_or(""), field, "{body}: {e}");
        assert!(e["error"]["message"].as_str().unwrap().contains(needle), "{body}: {e}");
        let mut grpc = server.experiments().await;
        let status = grpc
            .create_experiment(pb::CreateExperimentRequest { spec_json: body.into(), ..Default::default() })
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{body}");
        assert_eq!(status.message(), e["error"]["message"].as_str().unwrap());
    }
    let (status, e) = get(&format!("{}/v1/experiments/exp_nope", server.http)).await;
    assert_eq!((status, e["error"]["code"].as_str()), (404, Some("not_found")));
    let mut grpc = server.experiments().await;
    let status = grpc.get_experiment(pb::GetExperimentRequest { id: "exp_nope".into() }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    let (status, _) = get(&format!("{}/v1/policies/nobody", server.http)).await;
    assert_eq!(status, 404);
    let (status, e) = get(&format!("{}/v1/experiments?state=sleeping", server.http)).await;
    assert_eq!((status, e["error"]["field"].as_str()), (400, Some("state")));
    // Oversized body.
    let huge = format!(r#"{{"map": "thesis-3x3", "name": "{}"}}"#, "x".repeat(2 << 20));
    let (status, e) = post(&url, &huge).await;
    assert_eq!((status, e["error"]["code"].as_str()), (413, Some("payload_too_large")));
    // Cancelling a finished experiment is a conflict.
    let (_, created) =
        post(&url, r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 5, "optimizer": {"max_updates": 2}}"#)
            .await;
    let id = created["id"].as_str().unwrap();
    assert_eq!(watch_to_end(&server, id).await.state_name, "succeeded");
    let (status, e) = post(&format!("{}/v1/experiments/{id}/cancel", server.http), "").await;
    assert_eq!((status, e["error"]["code"].as_str()), (409, Some("failed_precondition")));
    let status = grpc.cancel_experiment(pb::CancelExperimentRequest { id: id.into() }).await.unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_stops_a_running_experiment() {
    let server = start("cancel", 1).await;
    let spec = r#"{"map": "thesis-8x8", "runs": 1, "optimizer": {"max_updates": 100000, "gradient_tolerance": 0}}"#;
    let (_, created) = post(&format!("{}/v1/experiments", server.http), spec).await;
    let id = created["id"].as_str().unwrap().to_string();
    for _ in 0..100 {
        let (_, e) = get(&format!("{}/v1/experiments/{id}", server.http)).await;
        if e["updates_done"].as_u64().unwrap_or(0) > 0 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let (status, e) = post(&format!("{}/v1/experiments/{id}/cancel", server.http), "").await;
    assert_eq!((status, e["state"].as_str()), (200, Some("cancelled")));
    // The worker lets go within one policy update: the run leaves this process.
    for _ in 0..50 {
        if server.app.running.lock().unwrap().is_empty() {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    assert!(server.app.running.lock().unwrap().is_empty());
    let (_, e) = get(&format!("{}/v1/experiments/{id}", server.http)).await;
    assert_eq!(e["state"], "cancelled");
    let (_, health) = get(&format!("{}/metrics", server.http)).await;
    assert!(health.is_null()); // text, not JSON
    server.stop().await;
}

/// A sweep becomes its children in one go, over REST and gRPC alike; a bad
/// child names the swept field; a sweep sent as an experiment is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sweeps_create_their_children_over_both_transports() {
    let server = start("sweep", 2).await;
    let spec = r#"{"name": "grid", "map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {"max_updates": 10},
                   "sweep": {"grid": {"beta": [0.9, 0.95], "optimizer.method": ["conjpomdp", "adam"]}}}"#;
    let (status, sweep) = post(&format!("{}/v1/sweeps", server.http), spec).await;
    assert_eq!(status, 201, "{sweep}");
    let children = sweep["experiments"].as_array().unwrap();
    assert_eq!(children.len(), 4);
    assert_eq!(children[1]["name"], "grid [beta=0.9, optimizer.method=\"adam\"]");
    assert_eq!(children[1]["spec"]["optimizer"]["method"], "adam");
    let id = sweep["id"].as_str().unwrap().to_string();
    for child in children {
        assert_eq!(child["sweep_id"], id.as_str());
        assert_eq!(watch_to_end(&server, child["id"].as_str().unwrap()).await.state_name, "succeeded");
    }
    let (status, again) = get(&format!("{}/v1/sweeps/{id}", server.http)).await;
    assert_eq!(status, 200);
    assert!(again["experiments"].as_array().unwrap().iter().all(|e| e["state"] == "succeeded"));
    let page = reqwest::get(format!("{}/sweeps/{id}", server.http)).await.unwrap().text().await.unwrap();
    assert!(page.contains("id=\"comparison\"") && page.contains("4/4 experiments finished"), "{page}");

    let mut grpc = server.experiments().await;
    let via_grpc = grpc
        .create_sweep(pb::CreateSweepRequest {
            spec_json: r#"{"map": "thesis-3x3", "sweep": {"random": {"samples": 3, "fields": {"hidden": [4, 8]}}}}"#
                .into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(via_grpc.experiments.len(), 3);
    assert_eq!(
        grpc.get_sweep(pb::GetSweepRequest { id: via_grpc.id.clone() }).await.unwrap().into_inner().id,
        via_grpc.id
    );

    let bad = r#"{"map": "thesis-3x3", "sweep": {"grid": {"beta": [0.9, 2.0]}}}"#;
    let (status, body) = post(&format!("{}/v1/sweeps", server.http), bad).await;
    assert_eq!(status, 400);
    assert_eq!(body["error"]["field"], "sweep (beta)");
    let status =
        grpc.create_sweep(pb::CreateSweepRequest { spec_json: bad.into(), ..Default::default() }).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    let (status, body) = post(&format!("{}/v1/experiments", server.http), spec).await;
    assert_eq!(status, 400);
    assert_eq!(body["error"]["field"], "sweep");
    let (status, _) = get(&format!("{}/v1/sweeps/swp_missing", server.http)).await;
    assert_eq!(status, 404);
    server.stop().await;
}

/// Python's grpcio with grpcio-reflection, which speaks reflection v1alpha
/// and knows nothing of sweep's .proto: it finds the services (health
/// among them), checks health and calls Act with messages built from the
/// reflected descriptors, getting what the Rust client gets.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_grpc_discovers_everything_by_reflection_and_acts() {
    let ready = std::process::Command::new("python3")
        .args(["-c", "import grpc, grpc_reflection"])
        .status()
        .is_ok_and(|s| s.success());
    if !ready {
        eprintln!("SKIPPED: python3 with grpcio and grpcio-reflection is missing (./scripts/test installs them)");
        return;
    }
    let server = start("reflect", 1).await;
    let (_, created) = post(&format!("{}/v1/experiments", server.http), SMALL_SPEC).await;
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(watch_to_end(&server, &id).await.state_name, "succeeded");
    let mut policies = server.policies().await;
    let expected = policies
        .act(pb::ActRequest {
            channel: id.clone(),
            rows: vec!["###".into(), "#.#".into(), "###".into()],
            positions: vec![pb::Position { x: 1, y: 0 }],
            greedy: true,
            seed: 7,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/reflect_and_act.py");
    let address = server.grpc.trim_start_matches("http://").to_string();
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new("python3").args([script, &address, &id]).output()
    })
    .await
    .unwrap()
    .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let seen: Value = serde_json::from_slice(&out.stdout).unwrap();
    let services: Vec<&str> = seen["services"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    for service in ["grpc.health.v1.Health", "sweep.v1.ExperimentService", "sweep.v1.PolicyService"] {
        assert!(services.contains(&service), "{services:?}");
    }
    assert_eq!(seen["health"], "SERVING");
    assert_eq!(seen["action"], expected.action);
    let probabilities: Vec<f64> =
        seen["probabilities"].as_array().unwrap().iter().map(|p| p.as_f64().unwrap()).collect();
    assert_eq!(probabilities, expected.probabilities);
    server.stop().await;
}

/// (thread name, nice, scheduling policy) of every thread of this process
/// (nextest runs each test in a process of its own).
fn thread_priorities() -> Vec<(String, i64, i64)> {
    let mut out = Vec::new();
    for task in std::fs::read_dir("/proc/self/task").into_iter().flatten().flatten() {
        let Ok(stat) = std::fs::read_to_string(task.path().join("stat")) else { continue };
        // Fields after the parenthesised name start at field 3 of stat(5):
        // nice is field 19, policy field 41.
        let Some((head, rest)) = stat.rsplit_once(") ") else { continue };
        let name = head.split_once(" (").map(|(_, n)| n.to_string()).unwrap_or_default();
        let fields: Vec<&str> = rest.split(' ').collect();
        let field = |n: usize| fields.get(n - 3).and_then(|f| f.parse().ok());
        if let (Some(nice), Some(policy)) = (field(19), field(41)) {
            out.push((name, nice, policy));
        }
    }
    out
}

/// Starts a long training job on a server with `settings` and returns the
/// (nice, policy) of its training threads and of the async runtime's.
async fn priorities_while_training(settings: sweep::service::JobSettings) -> (Vec<(i64, i64)>, Vec<(i64, i64)>) {
    let server = common::start_with("priority", settings).await;
    let spec = r#"{"map": "thesis-6x6", "runs": 1, "optimizer": {"max_updates": 100000}}"#;
    let (status, created) = post(&format!("{}/v1/experiments", server.http), spec).await;
    assert_eq!(status, 201, "{created}");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let pick = |prefix: &str| -> Vec<(i64, i64)> {
        thread_priorities().into_iter().filter(|(n, ..)| n.starts_with(prefix)).map(|(_, nice, p)| (nice, p)).collect()
    };
    let training = loop {
        let found = pick("sweep-train");
        if !found.is_empty() {
            break found;
        }
        assert!(std::time::Instant::now() < deadline, "no training thread started: {:?}", thread_priorities());
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    };
    let runtime = pick("tokio");
    let id = created["id"].as_str().unwrap_or_default();
    let _ = post(&format!("{}/v1/experiments/{id}/cancel", server.http), "{}").await;
    server.stop().await;
    (training, runtime)
}

const SCHED_OTHER: i64 = 0;
const SCHED_IDLE: i64 = 5;

/// Training threads run at the configured nice value and serving threads
/// at the default, so Act answers first when training fills the cores.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_threads_run_at_low_priority() {
    // The default of an `all` node (the tests' own settings train at 0).
    let settings = sweep::service::JobSettings {
        training_nice: sweep::service::JobSettings::default().training_nice,
        ..common::test_settings(1)
    };
    let (training, runtime) = priorities_while_training(settings).await;
    assert_eq!(training, [(19, SCHED_OTHER)], "training threads at nice 19");
    assert!(!runtime.is_empty() && runtime.iter().all(|&t| t == (0, SCHED_OTHER)), "serving at nice 0: {runtime:?}");
}

/// `--training-idle` puts training threads, and only them, under SCHED_IDLE.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_threads_can_run_under_sched_idle() {
    let settings = sweep::service::JobSettings { training_idle: true, ..common::test_settings(1) };
    let (training, runtime) = priorities_while_training(settings).await;
    assert_eq!(
        training.iter().map(|t| t.1).collect::<Vec<_>>(),
        [SCHED_IDLE],
        "training under SCHED_IDLE: {training:?}"
    );
    assert!(!runtime.is_empty() && runtime.iter().all(|&t| t == (0, SCHED_OTHER)), "serving untouched: {runtime:?}");
}

/// The Python client (clients/python) runs a fetched policy on board and
/// answers exactly as the server's Act: one agent, teams with relative and
/// density observations, last-move input, custom sensor layers, and inputs
/// both must refuse.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_client_runs_policies_on_board_like_act() {
    let ready = std::process::Command::new("python3").args(["-c", "import numpy"]).status().is_ok_and(|s| s.success());
    if !ready {
        eprintln!("SKIPPED: python3 with numpy is missing (./scripts/test installs it)");
        return;
    }
    let server = start("python-client", 2).await;
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python");
    let http = server.http.clone();
    fn run(args: Vec<String>) -> String {
        let out = std::process::Command::new("python3").args(&args).output().expect("run python3");
        assert!(
            out.status.success(),
            "python3 {args:?}:\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    }
    let trained = {
        let http = http.clone();
        tokio::task::spawn_blocking(move || run(vec![format!("{dir}/train_tiny_policies.py"), http])).await.unwrap()
    };
    for channel in ["py-a", "py-b", "py-c", "py-d", "py-e", "py-f", "py-g", "py-h"] {
        assert!(trained.contains(&format!("{channel} ")) && !trained.contains("failed"), "{trained}");
        let http = http.clone();
        let args =
            vec![format!("{dir}/onboard_matches_act.py"), http, channel.to_string(), "--cases".into(), "150".into()];
        let summary = tokio::task::spawn_blocking(move || run(args)).await.unwrap();
        let doc: Value = serde_json::from_str(summary.trim().lines().last().unwrap_or_default())
            .unwrap_or_else(|e| panic!("{channel}: not one JSON line ({e}): {summary}"));
        assert!(doc["cases"].as_u64().unwrap_or(0) >= 150, "{channel}: {doc}");
        assert!(doc["max_abs_diff"].as_f64().is_some_and(|d| d <= 1e-12), "{channel}: {doc}");
    }
    server.stop().await;
}

/// A map's exact optima are solved by the first run that needs them, kept in
/// the database, and read from there by later runs (here or on another
/// node): a value planted in the database is what a run then reports, so
/// the solver did not run again.
#[tokio::test]
async fn map_optima_are_solved_once_and_then_read_from_the_database() {
    use sweep::engine::experiment::{Optima, optima, optima_key};
    use sweep::engine::spec::Experiment;
    let server = start("optima-cache", 1).await;
    let evaluation_of = |id: String| {
        let url = format!("{}/v1/experiments/{id}/evaluation", server.http);
        async move {
            let (status, doc) = get(&url).await;
            assert_eq!(status, 200, "{doc}");
            doc
        }
    };
    let solved =
        r#"{"map": "thesis-3x3", "agents": 2, "runs": 1, "evaluation_episodes": 5, "optimizer": {"max_updates": 3}}"#;
    let exp = Experiment::from_json(solved).unwrap();
    assert_eq!(server.app.store.map_optima(&optima_key(&exp)).await.unwrap(), None);
    let id = common::submit(&server.http, solved, None).await;
    assert_eq!(watch_to_end(&server, &id).await.state_name, "succeeded");
    let stored = server.app.store.map_optima(&optima_key(&exp)).await.unwrap().expect("kept after the run");
    assert_eq!(stored, optima(&exp));
    assert!(stored.two.is_some() && stored.single.is_some());
    assert_eq!(evaluation_of(id).await["optimal_two_agent_average_steps"], json!(stored.two));

    let planted =
        r#"{"map": "thesis-6x6", "agents": 2, "runs": 1, "evaluation_episodes": 5, "optimizer": {"max_updates": 3}}"#;
    let key = optima_key(&Experiment::from_json(planted).unwrap());
    let fake = Optima { single: Some(1.5), two: Some(1.25), single_lower_bound: None };
    server.app.store.save_map_optima(&key, &fake).await.unwrap();
    // A second save of the same key keeps the first row.
    server.app.store.save_map_optima(&key, &Optima::default()).await.unwrap();
    let id = common::submit(&server.http, planted, None).await;
    assert_eq!(watch_to_end(&server, &id).await.state_name, "succeeded");
    let doc = evaluation_of(id).await;
    assert_eq!(
        (doc["optimal_average_steps"].clone(), doc["optimal_two_agent_average_steps"].clone()),
        (json!(1.5), json!(1.25))
    );
    // The key tells maps and the two-agent question apart.
    let one_agent = Experiment::from_json(r#"{"map": "thesis-6x6"}"#).unwrap();
    assert_ne!(optima_key(&one_agent), key);
    assert_ne!(optima_key(&Experiment::from_json(r#"{"map": "thesis-8x8", "agents": 2}"#).unwrap()), key);
    server.stop().await;
}

/// The service queues training on generated maps, reports the held-out
/// maps, and its policy acts on any map a robot sends, of any size.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn map_distribution_training_is_queued_and_acts_on_unseen_maps() {
    let server = start("distribution", 2).await;
    let spec = r#"{"map": "thesis-3x3", "runs": 2, "evaluation_episodes": 20, "policy_channel": "generated",
        "map_distribution": {"width": 4, "height": 4, "training_maps": 16, "held_out_maps": 6, "held_out_episodes": 10},
        "optimizer": {"method": "adam", "rollouts": 2, "max_updates": 10}}"#;
    let (status, created) = post(&format!("{}/v1/experiments", server.http), spec).await;
    assert_eq!(status, 201, "{created}");
    let id = created["id"].as_str().unwrap();
    assert_eq!(watch_to_end(&server, id).await.state_name, "succeeded");
    let (status, evaluation) = get(&format!("{}/v1/experiments/{id}/evaluation", server.http)).await;
    assert_eq!(status, 200, "{evaluation}");
    let held_out = &evaluation["summary"]["held_out"];
    assert_eq!(held_out["maps"], 6, "{evaluation}");
    assert_eq!(held_out["evaluation_map_trained_on"], false);
    let page = reqwest::get(format!("{}/experiments/{id}", server.http)).await.unwrap().text().await.unwrap();
    assert!(page.contains("id=\"held-out\"") && page.contains("never trained on"), "{page}");
    assert!(page.contains("id=\"held-out-baselines\"") && page.contains("lower bound"), "{page}");
    let first = &evaluation["runs"][0]["held_out"][0];
    let seed = first["seed"].as_u64().unwrap();
    assert!(first["mean_steps"].as_f64().unwrap() > 0.0, "{first}");
    // A held-out map, regenerated from its seed, and a larger thesis map.
    let mut experiment: Value = serde_json::from_str(spec).unwrap();
    experiment.as_object_mut().unwrap().remove("policy_channel");
    let d = sweep::engine::spec::Experiment::from_json(&experiment.to_string()).unwrap().map_distribution.unwrap();
    let unseen = d.generator(seed).generate().rows();
    let thesis = ["....#.", "#...#.", "#####.", ".####.", "..#...", "......"];
    for (rows, position) in [(json!(unseen), [1, 2]), (json!(thesis), [5, 5])] {
        let body = json!({"rows": rows, "positions": [position], "agent": 0, "greedy": true});
        let (status, act) = post(&format!("{}/v1/policies/generated/act", server.http), &body.to_string()).await;
        assert_eq!(status, 200, "{act}");
        assert!(act["action"].as_u64().unwrap() < 4, "{act}");
    }
    server.stop().await;
}
