//! `sweep bench act`: Act load from several HTTP/2 connections, several
//! calls in flight on each, as single calls, batches or long-lived streams.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use prost::Message;
use serde_json::json;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use super::client::{self, Target};
use crate::engine::spec::Experiment;
use crate::service::grpc::pb;

/// How each in-flight caller asks.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    /// One Act call per action.
    Unary,
    /// ActBatch calls of `--batch` requests each.
    Batch,
    /// One ActStream per caller, one message per action.
    Stream,
}

/// The request body printed by `--request-body`, for outside load generators.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BodyFormat {
    /// A length-prefixed gRPC message (h2load's `-d`).
    Grpc,
    /// The REST body of `POST /v1/policies/{channel}/act` (wrk).
    Json,
}

/// `sweep bench act`'s flags.
#[derive(clap::Args, Debug)]
pub struct ActBench {
    /// Policy channel to act with.
    #[arg(long, env = "SWEEP_BENCH_CHANNEL", default_value = "latest")]
    pub channel: String,
    /// HTTP/2 connections to open.
    #[arg(long, visible_alias = "clients", env = "SWEEP_BENCH_CONNECTIONS", default_value_t = 8)]
    pub connections: usize,
    /// Calls in flight on each connection (each its own caller).
    #[arg(long, env = "SWEEP_BENCH_STREAMS", default_value_t = 1)]
    pub streams: usize,
    /// How each caller asks.
    #[arg(long, value_enum, env = "SWEEP_BENCH_MODE", default_value_t = ActMode::Unary)]
    pub mode: ActMode,
    /// Requests per ActBatch call (`--mode batch`).
    #[arg(long, env = "SWEEP_BENCH_BATCH", default_value_t = 16)]
    pub batch: usize,
    /// How long to measure.
    #[arg(long, env = "SWEEP_BENCH_SECONDS", default_value_t = 10.0)]
    pub seconds: f64,
    /// Load before measuring starts (connections warm, tables built).
    #[arg(long, env = "SWEEP_BENCH_WARMUP", default_value_t = 1.0)]
    pub warmup: f64,
    /// Extra connections asking with a new grid size every time (not measured).
    #[arg(long, env = "SWEEP_BENCH_FLOOD", default_value_t = 0)]
    pub flood: usize,
    /// Largest grid side the flood asks for.
    #[arg(long, env = "SWEEP_BENCH_FLOOD_SIDE", default_value_t = 32)]
    pub flood_side: usize,
    /// Print the request the bench sends (for h2load or wrk) and exit.
    #[arg(long, value_enum, env = "SWEEP_BENCH_REQUEST_BODY")]
    pub request_body: Option<BodyFormat>,
    /// gRPC address of the sweep server (https:// with TLS).
    #[arg(long, env = "SWEEP_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Access token (`sweep token create`), sent as a bearer token.
    #[arg(long, env = "SWEEP_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// PEM CA certificate that signed the server's TLS certificate.
    #[arg(long, env = "SWEEP_CA")]
    pub ca: Option<PathBuf>,
}

impl ActBench {
    pub fn target(&self) -> Target {
        Target { server: self.server.clone(), token: self.token.clone(), ca: self.ca.clone() }
    }
}

/// What one caller measured after the warm-up.
#[derive(Default)]
struct Tally {
    latencies: Vec<Duration>,
    actions: usize,
    errors: usize,
    first_error: Option<String>,
}

impl Tally {
    fn record(&mut self, measuring: bool, started: Instant, result: Result<usize, tonic::Status>) {
        match result {
            Ok(actions) if measuring => {
                self.latencies.push(started.elapsed());
                self.actions += actions;
            }
            Ok(_) => {}
            Err(status) => {
                self.errors += 1;
                self.first_error.get_or_insert_with(|| format!("{:?}: {}", status.code(), status.message()));
            }
        }
    }

    fn merge(&mut self, other: Tally) {
        self.latencies.extend(other.latencies);
        self.actions += other.actions;
        self.errors += other.errors;
        if self.first_error.is_none() {
            self.first_error = other.first_error;
        }
    }
}

fn percentile_us(sorted: &[Duration], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i].as_secs_f64() * 1e6
}

/// A request for the policy's own training map, every agent on the top row.
async fn sample_request(target: &Target, channel: &str) -> Result<pb::ActRequest> {
    let mut policies = client::policies(target).await?;
    let wanted = Some(pb::get_policy_request::Target::Channel(channel.to_string()));
    let policy = policies
        .get_policy(pb::GetPolicyRequest { target: wanted, version: 0 })
        .await
        .map_err(client::status_error)
        .with_context(|| format!("fetching the policy of channel {channel:?}"))?
        .into_inner();
    let exp = Experiment::from_json(&policy.spec_json).map_err(|e| anyhow::anyhow!("the policy's spec: {e}"))?;
    let map = exp.map();
    Ok(pb::ActRequest {
        channel: channel.to_string(),
        rows: map.rows(),
        positions: (0..exp.agents).map(|a| pb::Position { x: (a % map.width()) as u32, y: 0 }).collect(),
        agent: 0,
        greedy: false,
        seed: 0,
        version: 0,
        last_move: None,
    })
}

/// The body an outside load generator sends: the same request as the bench.
pub fn request_body(target: &Target, channel: &str, format: BodyFormat) -> Result<Vec<u8>> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let request = rt.block_on(sample_request(target, channel))?;
    Ok(match format {
        BodyFormat::Grpc => {
            let message = request.encode_to_vec();
            let mut framed = Vec::with_capacity(5 + message.len());
            framed.push(0); // not compressed
            framed.extend_from_slice(&u32::try_from(message.len())?.to_be_bytes());
            framed.extend_from_slice(&message);
            framed
        }
        BodyFormat::Json => serde_json::to_vec(&json!({
            "rows": request.rows,
            "positions": request.positions.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            "agent": request.agent,
            "seed": 1,
        }))?,
    })
}

/// One caller: asks until `deadline`, measuring only after `measure_from`.
async fn caller(
    mut policies: client::Policies,
    mode: ActMode,
    batch: usize,
    mut request: pb::ActRequest,
    seed_base: u64,
    (measure_from, deadline): (Instant, Instant),
) -> Tally {
    let mut tally = Tally::default();
    let mut seed = seed_base;
    let mut next_seed = |req: &mut pb::ActRequest| {
        seed += 1;
        req.seed = seed;
    };
    match mode {
        ActMode::Unary => {
            while Instant::now() < deadline {
                next_seed(&mut request);
                let t = Instant::now();
                let result = policies.act(request.clone()).await.map(|_| 1);
                tally.record(t >= measure_from, t, result);
            }
        }
        ActMode::Batch => {
            while Instant::now() < deadline {
                let requests = (0..batch)
                    .map(|_| {
                        next_seed(&mut request);
                        request.clone()
                    })
                    .collect();
                let t = Instant::now();
                let result =
                    policies.act_batch(pb::ActBatchRequest { requests }).await.map(|r| r.into_inner().responses.len());
                tally.record(t >= measure_from, t, result);
            }
        }
        ActMode::Stream => {
            let (tx, rx) = mpsc::channel(1);
            let mut responses = match policies.act_stream(ReceiverStream::new(rx)).await {
                Ok(r) => r.into_inner(),
                Err(status) => {
                    tally.record(false, Instant::now(), Err(status));
                    return tally;
                }
            };
            while Instant::now() < deadline {
                next_seed(&mut request);
                let t = Instant::now();
                if tx.send(request.clone()).await.is_err() {
                    break;
                }
                let result = match responses.message().await {
                    Ok(Some(_)) => Ok(1),
                    Ok(None) => Err(tonic::Status::aborted("the server ended the stream")),
                    Err(status) => Err(status),
                };
                let ended = result.is_err();
                tally.record(t >= measure_from, t, result);
                if ended {
                    break;
                }
            }
        }
    }
    tally
}

/// Callers asking with a new grid size every time (2x2 up to `side`
/// square), which the server must build sensor tables for; not measured.
async fn flooder(
    mut policies: client::Policies,
    mut request: pb::ActRequest,
    index: usize,
    side: usize,
    deadline: Instant,
) -> Tally {
    let mut tally = Tally::default();
    let sides = side.max(2) - 1;
    let mut i = index * 7919;
    while Instant::now() < deadline {
        let (w, h) = (2 + i % sides, 2 + (i / sides) % sides);
        i += 1;
        request.rows = (0..h).map(|_| ".".repeat(w)).collect();
        request.positions.iter_mut().for_each(|p| *p = pb::Position { x: 0, y: 0 });
        let t = Instant::now();
        let result = policies.act(request.clone()).await.map(|_| 1);
        tally.record(true, t, result);
    }
    tally
}

pub fn run(bench: &ActBench) -> Result<serde_json::Value> {
    if bench.mode == ActMode::Batch && !(1..=crate::service::grpc::MAX_BATCH).contains(&bench.batch) {
        bail!("--batch {}: must be between 1 and {}", bench.batch, crate::service::grpc::MAX_BATCH);
    }
    if !(bench.seconds > 0.0 && bench.warmup >= 0.0) {
        bail!("--seconds must be above 0 and --warmup at least 0");
    }
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let (target, connections, streams) =
        (bench.target(), bench.connections.clamp(1, 1024), bench.streams.clamp(1, 1024));
    rt.block_on(async {
        let request = sample_request(&target, &bench.channel).await?;
        let measure_from = Instant::now() + Duration::from_secs_f64(bench.warmup);
        let deadline = measure_from + Duration::from_secs_f64(bench.seconds);
        let mut callers = Vec::new();
        for c in 0..connections {
            // One HTTP/2 connection; its clones multiplex streams on it.
            let policies = client::policies(&target).await?;
            for s in 0..streams {
                let seed_base = ((c * streams + s) as u64) << 32;
                let task = caller(
                    policies.clone(),
                    bench.mode,
                    bench.batch,
                    request.clone(),
                    seed_base,
                    (measure_from, deadline),
                );
                callers.push(tokio::spawn(task));
            }
        }
        let mut flooders = Vec::new();
        for f in 0..bench.flood {
            let policies = client::policies(&target).await?;
            flooders.push(tokio::spawn(flooder(policies, request.clone(), f, bench.flood_side, deadline)));
        }
        let mut all = Tally::default();
        for task in callers {
            all.merge(task.await?);
        }
        let mut flooded = Tally::default();
        for task in flooders {
            flooded.merge(task.await?);
        }
        let elapsed = Instant::now().saturating_duration_since(measure_from).as_secs_f64();
        all.latencies.sort_unstable();
        let mut doc = json!({
            "bench": "act", "mode": bench.mode_name(), "connections": connections, "streams": streams,
            "batch": if bench.mode == ActMode::Batch { bench.batch } else { 1 },
            "seconds": elapsed, "calls": all.latencies.len(), "actions": all.actions, "errors": all.errors,
            "calls_per_second": all.latencies.len() as f64 / elapsed,
            "actions_per_second": all.actions as f64 / elapsed,
            "p50_us": percentile_us(&all.latencies, 0.5), "p99_us": percentile_us(&all.latencies, 0.99),
            "p999_us": percentile_us(&all.latencies, 0.999),
        });
        if let Some(e) = all.first_error {
            doc["first_error"] = json!(e);
        }
        if bench.flood > 0 {
            doc["flood"] = json!({"connections": bench.flood, "max_side": bench.flood_side,
                "calls": flooded.latencies.len(), "errors": flooded.errors});
        }
        Ok(doc)
    })
}

impl ActBench {
    fn mode_name(&self) -> &'static str {
        match self.mode {
            ActMode::Unary => "unary",
            ActMode::Batch => "batch",
            ActMode::Stream => "stream",
        }
    }
}
