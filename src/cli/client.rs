//! Client commands talking gRPC to a running `sweep serve`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

use crate::service::grpc::pb;
use pb::experiment_service_client::ExperimentServiceClient;
use pb::policy_service_client::PolicyServiceClient;

/// Where the server is and how to prove who we are.
#[derive(Clone, Debug)]
pub struct Target {
    pub server: String,
    /// Sent as `authorization: Bearer TOKEN` on every call.
    pub token: Option<String>,
    /// PEM CA certificate to trust for an `https://` server.
    pub ca: Option<PathBuf>,
}

/// Adds the bearer token to every call.
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl Interceptor for Bearer {
    fn call(&mut self, mut request: tonic::Request<()>) -> std::result::Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    }
}

type Experiments = ExperimentServiceClient<InterceptedService<Channel, Bearer>>;
pub(super) type Policies = PolicyServiceClient<InterceptedService<Channel, Bearer>>;

async fn connect(target: &Target) -> Result<(Channel, Bearer)> {
    let server = &target.server;
    let mut endpoint = Channel::from_shared(server.to_string()).with_context(|| format!("bad --server {server:?}"))?;
    if let Some(ca) = &target.ca {
        let pem = std::fs::read(ca).with_context(|| format!("cannot read --ca {}", ca.display()))?;
        let tls = tonic::transport::ClientTlsConfig::new().ca_certificate(tonic::transport::Certificate::from_pem(pem));
        endpoint = endpoint.tls_config(tls).context("TLS settings")?;
    }
    let channel = endpoint
        .connect()
        .await
        .with_context(|| format!("cannot reach the sweep server at {server} (is `sweep serve` running?)"))?;
    let bearer = match &target.token {
        None => Bearer(None),
        Some(t) => Bearer(Some(
            format!("Bearer {t}").parse().map_err(|_| anyhow::anyhow!("--token: must be printable ASCII"))?,
        )),
    };
    Ok((channel, bearer))
}

async fn experiments(target: &Target) -> Result<Experiments> {
    let (channel, bearer) = connect(target).await?;
    Ok(ExperimentServiceClient::with_interceptor(channel, bearer))
}

pub(super) async fn policies(target: &Target) -> Result<Policies> {
    let (channel, bearer) = connect(target).await?;
    Ok(PolicyServiceClient::with_interceptor(channel, bearer))
}

pub(super) fn status_error(e: tonic::Status) -> anyhow::Error {
    // FailedPrecondition -> failed_precondition, as in the REST error codes.
    let mut code = String::new();
    for (i, ch) in format!("{:?}", e.code()).chars().enumerate() {
        if ch.is_uppercase() && i > 0 {
            code.push('_');
        }
        code.push(ch.to_ascii_lowercase());
    }
    // The status stays in the chain: it decides the exit status.
    let message = format!("{code}: {}", e.message());
    anyhow::Error::new(e).context(message)
}

fn experiment_json(e: &pb::Experiment) -> Result<serde_json::Value> {
    let mut doc = serde_json::json!({
        "id": e.id, "state": e.state_name, "name": e.name, "policy_channel": e.policy_channel,
        "priority": e.priority, "runs_total": e.runs_total, "runs_done": e.runs_done,
        "updates_done": e.updates_done, "updates_max": e.updates_max, "progress": e.progress,
        "error": e.error, "created_at": e.created_at, "updated_at": e.updated_at,
    });
    if !e.summary_json.is_empty() {
        doc["summary"] = serde_json::from_str(&e.summary_json)?;
    }
    Ok(doc)
}

fn print_experiment(e: &pb::Experiment, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(&experiment_json(e)?)?);
    } else {
        println!(
            "{}  {:<9}  {:>5.1}%  runs {}/{}  {}{}",
            e.id,
            e.state_name,
            100.0 * e.progress,
            e.runs_done,
            e.runs_total,
            e.name,
            if e.error.is_empty() { String::new() } else { format!("  error: {}", e.error) }
        );
    }
    Ok(())
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread().enable_all().build()?)
}

pub fn submit(target: &Target, spec: &PathBuf, json: bool) -> Result<()> {
    let text = if spec.as_os_str() == "-" {
        std::io::read_to_string(std::io::stdin())?
    } else {
        std::fs::read_to_string(spec).with_context(|| format!("cannot read {}", spec.display()))?
    };
    // A spec with a `sweep` field becomes a sweep: one line per child.
    let is_sweep = serde_json::from_str::<serde_json::Value>(&text).is_ok_and(|v| v.get("sweep").is_some());
    // One key per invocation: the retries below cannot submit twice.
    let request_id = format!("cli-{}-{}", std::process::id(), crate::service::clock::now_ms());
    runtime()?.block_on(async {
        let c = experiments(target).await?;
        if is_sweep {
            let req = pb::CreateSweepRequest { spec_json: text, request_id };
            let s = retry_unavailable(|| {
                let (mut c, req) = (c.clone(), req.clone());
                async move { c.create_sweep(req).await }
            })
            .await
            .map_err(status_error)?
            .into_inner();
            if json {
                // One document: the sweep and its children.
                let children = s.experiments.iter().map(experiment_json).collect::<Result<Vec<_>>>()?;
                let doc = serde_json::json!({ "id": s.id, "name": s.name, "experiments": children });
                println!("{}", serde_json::to_string_pretty(&doc)?);
                return Ok(());
            }
            println!("sweep {} ({} experiments)", s.id, s.experiments.len());
            for e in &s.experiments {
                print_experiment(e, false)?;
            }
            return Ok(());
        }
        let req = pb::CreateExperimentRequest { spec_json: text, request_id };
        let e = retry_unavailable(|| {
            let (mut c, req) = (c.clone(), req.clone());
            async move { c.create_experiment(req).await }
        })
        .await
        .map_err(status_error)?
        .into_inner();
        print_experiment(&e, json)
    })
}

/// Retries a call the server answered UNAVAILABLE (database refusing
/// writes, or restarting), waiting 1, 2 and 4 s; idempotency keys make the
/// retried submission safe.
async fn retry_unavailable<T, F>(mut call: impl FnMut() -> F) -> std::result::Result<T, tonic::Status>
where
    F: std::future::Future<Output = std::result::Result<T, tonic::Status>>,
{
    let mut wait = std::time::Duration::from_secs(1);
    for _ in 0..3 {
        match call().await {
            Err(s) if s.code() == tonic::Code::Unavailable => {
                eprintln!("server unavailable ({}); retrying in {} s", s.message(), wait.as_secs());
                tokio::time::sleep(wait).await;
                wait *= 2;
            }
            other => return other,
        }
    }
    call().await
}

pub fn status(target: &Target, id: Option<String>, state: Option<String>, json: bool) -> Result<()> {
    runtime()?.block_on(async {
        let mut c = experiments(target).await?;
        match id {
            Some(id) => {
                let e = c.get_experiment(pb::GetExperimentRequest { id }).await.map_err(status_error)?.into_inner();
                print_experiment(&e, json)
            }
            None => {
                let req = pb::ListExperimentsRequest { state: state.unwrap_or_default(), page_size: 50, page_token: String::new() };
                let list = c.list_experiments(req).await.map_err(status_error)?.into_inner();
                if json {
                    let ids: Vec<_> = list.experiments.iter().map(|e| serde_json::json!({"id": e.id, "state": e.state_name, "progress": e.progress, "name": e.name})).collect();
                    println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "experiments": ids, "next_page_token": list.next_page_token }))?);
                    return Ok(());
                }
                for e in &list.experiments {
                    print_experiment(e, false)?;
                }
                Ok(())
            }
        }
    })
}

pub fn watch(target: &Target, id: String, json: bool) -> Result<()> {
    runtime()?.block_on(async {
        let mut c = experiments(target).await?;
        let mut stream =
            c.watch_experiment(pb::WatchExperimentRequest { id }).await.map_err(status_error)?.into_inner();
        let bar = super::progress::Meter::new(1000, "", "watch");
        let mut last = None;
        while let Some(event) = stream.message().await.map_err(status_error)? {
            if let Some(e) = event.experiment {
                bar.set_position((e.progress * 1000.0) as u64);
                let steps = event.point.map(|p| format!(" s={:.2}", p.mean_steps)).unwrap_or_default();
                bar.set_message(format!("{} {} runs {}/{}{steps}", e.id, e.state_name, e.runs_done, e.runs_total));
                last = Some(e);
            }
        }
        bar.finish();
        match last {
            Some(e) => print_experiment(&e, json),
            None => bail!("the server closed the watch without an event"),
        }
    })
}

pub fn cancel(target: &Target, id: String, json: bool) -> Result<()> {
    runtime()?.block_on(async {
        let mut c = experiments(target).await?;
        let e = c.cancel_experiment(pb::CancelExperimentRequest { id }).await.map_err(status_error)?.into_inner();
        print_experiment(&e, json)
    })
}

/// Prints the policy as JSON, or writes it to `out` and says so (on stdout
/// as one JSON document with `json`, else a line on stderr).
pub fn policy(target: &Target, channel: String, out: Option<PathBuf>, json: bool) -> Result<()> {
    runtime()?.block_on(async {
        let mut c = policies(target).await?;
        let target = Some(pb::get_policy_request::Target::Channel(channel));
        let p = c.get_policy(pb::GetPolicyRequest { target, version: 0 }).await.map_err(status_error)?.into_inner();
        let doc = crate::service::resources::PolicyDocument::from(&p);
        let text = serde_json::to_string_pretty(&doc)?;
        match out {
            Some(path) => {
                std::fs::write(&path, text + "\n").with_context(|| format!("cannot write {}", path.display()))?;
                if json {
                    let doc = serde_json::json!({
                        "channel": p.channel, "version": p.version, "sha256": p.sha256,
                        "weights": p.weights.len(), "written_to": path.display().to_string(),
                    });
                    println!("{}", serde_json::to_string_pretty(&doc)?);
                    return Ok(());
                }
                eprintln!(
                    "policy {}@{} ({} weights, sha256 {}) written to {}",
                    p.channel,
                    p.version,
                    p.weights.len(),
                    &p.sha256[..16.min(p.sha256.len())],
                    path.display()
                );
            }
            None => println!("{text}"),
        }
        Ok(())
    })
}
