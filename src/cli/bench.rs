//! `sweep bench act|submit`: load generators against a running server.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde_json::json;

use crate::engine::spec::Experiment;
use crate::service::grpc::pb;
use pb::experiment_service_client::ExperimentServiceClient;
use pb::policy_service_client::PolicyServiceClient;

fn percentile(sorted: &[Duration], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i].as_secs_f64() * 1e6
}

fn report(kind: &str, clients: usize, elapsed: Duration, mut lat: Vec<Duration>, errors: usize) -> serde_json::Value {
    lat.sort();
    json!({
        "bench": kind, "clients": clients, "requests": lat.len(), "errors": errors,
        "seconds": elapsed.as_secs_f64(),
        "requests_per_second": lat.len() as f64 / elapsed.as_secs_f64(),
        "p50_us": percentile(&lat, 0.5), "p99_us": percentile(&lat, 0.99), "p999_us": percentile(&lat, 0.999),
    })
}

type ClientResult = (Vec<Duration>, usize);

/// Every client's latencies and error count, merged.
async fn gather(tasks: Vec<tokio::task::JoinHandle<ClientResult>>) -> Result<ClientResult> {
    let (mut all, mut errors) = (Vec::new(), 0);
    for t in tasks {
        let (lat, e) = t.await?;
        all.extend(lat);
        errors += e;
    }
    Ok((all, errors))
}

/// N concurrent gRPC clients (one HTTP/2 connection each) calling Act with
/// the policy's own training map for `seconds`; meanwhile `flood` more
/// clients ask with a new grid size each time (2x2 up to `flood_side`
/// square, in turn), which the server must build sensor tables for. Only
/// the first N clients' latencies are reported.
pub fn act(
    server: &str,
    channel: &str,
    clients: usize,
    seconds: f64,
    flood: usize,
    flood_side: usize,
) -> Result<serde_json::Value> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async {
        let endpoint = tonic::transport::Endpoint::from_shared(server.to_string())?;
        let mut first = PolicyServiceClient::new(endpoint.connect().await.context("connecting")?);
        let target = Some(pb::get_policy_request::Target::Channel(channel.to_string()));
        let policy = first.get_policy(pb::GetPolicyRequest { target, version: 0 }).await?.into_inner();
        let exp = Experiment::from_json(&policy.spec_json).map_err(|e| anyhow::anyhow!("{e}"))?;
        let map = exp.map();
        let rows = map.rows();
        let request = pb::ActRequest {
            channel: channel.to_string(),
            rows,
            positions: (0..exp.agents).map(|a| pb::Position { x: a as u32 % map.width() as u32, y: 0 }).collect(),
            agent: 0,
            greedy: false,
            seed: 0,
            version: 0,
            last_move: None,
        };
        let deadline = Instant::now() + Duration::from_secs_f64(seconds);
        let started = Instant::now();
        let mut tasks = Vec::new();
        for c in 0..clients {
            let channel = endpoint.connect().await?;
            let mut req = request.clone();
            tasks.push(tokio::spawn(async move {
                let mut client = PolicyServiceClient::new(channel);
                let (mut lat, mut errors) = (Vec::new(), 0usize);
                let mut seed = c as u64 * 1_000_000;
                while Instant::now() < deadline {
                    seed += 1;
                    req.seed = seed;
                    let t = Instant::now();
                    match client.act(req.clone()).await {
                        Ok(_) => lat.push(t.elapsed()),
                        Err(_) => errors += 1,
                    }
                }
                (lat, errors)
            }));
        }
        let mut flooders = Vec::new();
        let sides = flood_side.max(2) - 1;
        for f in 0..flood {
            let channel = endpoint.connect().await?;
            let mut req = request.clone();
            flooders.push(tokio::spawn(async move {
                let mut client = PolicyServiceClient::new(channel);
                let (mut sent, mut errors) = (0usize, 0usize);
                let mut i = f * 7919;
                while Instant::now() < deadline {
                    let (w, h) = (2 + i % sides, 2 + (i / sides) % sides);
                    i += 1;
                    req.rows = (0..h).map(|_| ".".repeat(w)).collect();
                    req.positions = req.positions.iter().map(|_| pb::Position { x: 0, y: 0 }).collect();
                    match client.act(req.clone()).await {
                        Ok(_) => sent += 1,
                        Err(_) => errors += 1,
                    }
                }
                (sent, errors)
            }));
        }
        let (all, errors) = gather(tasks).await?;
        let mut doc = report("act", clients, started.elapsed(), all, errors);
        if flood > 0 {
            let (mut sent, mut refused) = (0, 0);
            for f in flooders {
                let (s, e) = f.await?;
                sent += s;
                refused += e;
            }
            doc["flood"] = json!({"clients": flood, "max_side": flood_side, "requests": sent, "errors": refused});
        }
        Ok(doc)
    })
}

/// N concurrent clients submitting `count` tiny specs in total over gRPC.
pub fn submit(server: &str, clients: usize, count: usize) -> Result<serde_json::Value> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async {
        let endpoint = tonic::transport::Endpoint::from_shared(server.to_string())?;
        let spec = r#"{"name": "bench submit", "map": "thesis-3x3", "runs": 1, "evaluation_episodes": 1, "optimizer": {"max_updates": 1}, "priority": -1000}"#;
        let started = Instant::now();
        let mut tasks = Vec::new();
        for c in 0..clients {
            let channel = endpoint.connect().await?;
            let n = count / clients + usize::from(c < count % clients);
            tasks.push(tokio::spawn(async move {
                let mut client = ExperimentServiceClient::new(channel);
                let (mut lat, mut errors) = (Vec::new(), 0usize);
                for _ in 0..n {
                    let t = Instant::now();
                    match client.create_experiment(pb::CreateExperimentRequest { spec_json: spec.into(), request_id: String::new() }).await {
                        Ok(_) => lat.push(t.elapsed()),
                        Err(_) => errors += 1,
                    }
                }
                (lat, errors)
            }));
        }
        let (all, errors) = gather(tasks).await?;
        Ok(report("submit", clients, started.elapsed(), all, errors))
    })
}
