//! `sweep bench submit`: submissions from concurrent clients.

use std::time::{Duration, Instant};

use anyhow::Result;
use serde_json::json;

use crate::service::grpc::pb;
use pb::experiment_service_client::ExperimentServiceClient;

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
