//! gRPC adapter: sweep.v1 services over the shared core. Proto <-> domain
//! conversion lives here and nowhere else.

use std::pin::Pin;
use std::sync::Arc;

use tokio_stream::Stream;
use tokio_stream::wrappers::BroadcastStream;
use tonic::{Request, Response, Status};

use super::app::{ActInput, ActOutput, App, LoadedPolicy};
use super::auth::Identity;
use super::error::ServiceError;
use super::store::{ExperimentRow, State};
use crate::engine::conj::CurvePoint;
use crate::engine::env::ACTIONS;

pub mod pb {
    tonic::include_proto!("sweep.v1");
}

/// The descriptor set for server reflection (written by build.rs).
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/sweep_descriptor.bin"));

use pb::experiment_service_server::ExperimentService;
use pb::policy_service_server::PolicyService;

pub struct Api {
    pub app: Arc<App>,
}

fn state_pb(s: State) -> pb::ExperimentState {
    match s {
        State::Queued => pb::ExperimentState::Queued,
        State::Running => pb::ExperimentState::Running,
        State::Succeeded => pb::ExperimentState::Succeeded,
        State::Failed => pb::ExperimentState::Failed,
        State::Cancelled => pb::ExperimentState::Cancelled,
    }
}

pub fn experiment_pb(r: &ExperimentRow) -> pb::Experiment {
    pb::Experiment {
        id: r.id.clone(),
        state: state_pb(r.state) as i32,
        state_name: r.state.as_str().into(),
        name: r.name.clone().unwrap_or_default(),
        spec_json: r.spec.to_string(),
        policy_channel: r.policy_channel.clone(),
        priority: r.priority,
        runs_total: r.runs_total as u32,
        runs_done: r.runs_done as u32,
        updates_done: r.updates_done as u64,
        updates_max: r.updates_max as u64,
        progress: r.progress,
        error: r.error.clone().unwrap_or_default(),
        created_at: r.created_at.clone(),
        updated_at: r.updated_at.clone(),
        summary_json: r.summary.as_ref().map(|s| s.to_string()).unwrap_or_default(),
        sweep_id: r.sweep_id.clone().unwrap_or_default(),
    }
}

fn sweep_pb(s: &super::store::SweepRow) -> pb::Sweep {
    pb::Sweep {
        id: s.id.clone(),
        name: s.name.clone().unwrap_or_default(),
        spec_json: s.spec.to_string(),
        created_at: s.created_at.clone(),
        experiments: s.experiments.iter().map(experiment_pb).collect(),
    }
}

fn point_pb(p: &CurvePoint) -> pb::CurvePoint {
    pb::CurvePoint {
        update: p.update,
        mean_steps: p.mean_steps,
        mean_reward: p.mean_reward,
        gradient_norm_sq: p.gradient_norm_sq,
        steps_during_learning: p.steps_during_learning,
        step_size: p.step_size,
    }
}

pub fn policy_pb(p: &LoadedPolicy) -> pb::Policy {
    let (row, exp) = (&p.row, &p.row.experiment);
    let shape = p.net.shape();
    pb::Policy {
        channel: row.channel.clone(),
        version: row.version as u64,
        experiment_id: row.experiment_id.clone(),
        run: row.run_index as u32,
        sha256: row.sha256.clone(),
        inputs: shape.inputs as u32,
        hidden: shape.hidden as u32,
        weights: row.theta.clone(),
        sensor_layers: exp.sensor_layers.iter().map(|&l| l as u32).collect(),
        sensor_window: exp.sensor_window as u32,
        observe_last_move: exp.observe_last_move,
        observe_others: serde_json::to_value(exp.observe_others)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default(),
        agents: exp.agents as u32,
        max_width: crate::engine::map::MAX_SIDE as u32,
        max_height: crate::engine::map::MAX_SIDE as u32,
        actions: ACTIONS.iter().map(|a| a.to_string()).collect(),
        spec_json: serde_json::to_string(exp).unwrap_or_default(),
        created_at: row.created_at.clone(),
    }
}

/// The policy as JSON (REST `GET /v1/policies/{channel}`, `sweep policy`).
pub fn policy_json(p: &pb::Policy) -> serde_json::Value {
    serde_json::json!({
        "channel": p.channel, "version": p.version, "experiment_id": p.experiment_id, "run": p.run,
        "sha256": p.sha256, "inputs": p.inputs, "hidden": p.hidden, "weights": p.weights,
        "sensor_layers": p.sensor_layers, "sensor_window": p.sensor_window, "observe_last_move": p.observe_last_move, "observe_others": p.observe_others, "agents": p.agents,
        "max_width": p.max_width, "max_height": p.max_height, "actions": p.actions,
        "spec": serde_json::from_str::<serde_json::Value>(&p.spec_json).unwrap_or(serde_json::Value::Null),
        "created_at": p.created_at,
    })
}

fn act_input(r: &pb::ActRequest) -> ActInput {
    ActInput {
        channel: r.channel.clone(),
        version: i64::try_from(r.version).unwrap_or(i64::MAX),
        rows: r.rows.clone(),
        positions: r.positions.iter().map(|p| (p.x as usize, p.y as usize)).collect(),
        agent: r.agent as usize,
        greedy: r.greedy,
        seed: r.seed,
        last_move: r.last_move,
    }
}

fn act_pb(o: ActOutput) -> pb::ActResponse {
    pb::ActResponse {
        action: o.action as u32,
        action_name: o.action_name.into(),
        probabilities: o.probabilities.to_vec(),
        version: o.version as u64,
        sha256: o.sha256,
    }
}

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::ExperimentEvent, Status>> + Send>>;
type PolicyStream = Pin<Box<dyn Stream<Item = Result<pb::Policy, Status>> + Send>>;
type ActStream = Pin<Box<dyn Stream<Item = Result<pb::ActResponse, Status>> + Send>>;

#[tonic::async_trait]
impl ExperimentService for Api {
    async fn create_experiment(
        &self,
        req: Request<pb::CreateExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        let identity = identity(&req)?;
        let r = req.into_inner();
        let (row, _) = self.app.submit(&identity, &r.spec_json, Some(&r.request_id)).await?;
        Ok(Response::new(experiment_pb(&row)))
    }

    async fn create_sweep(&self, req: Request<pb::CreateSweepRequest>) -> Result<Response<pb::Sweep>, Status> {
        let r = req.into_inner();
        Ok(Response::new(sweep_pb(&self.app.submit_sweep(&r.spec_json, Some(&r.request_id)).await?.0)))
    }

    async fn get_sweep(&self, req: Request<pb::GetSweepRequest>) -> Result<Response<pb::Sweep>, Status> {
        Ok(Response::new(sweep_pb(&self.app.store.get_sweep(&req.into_inner().id).await?)))
    }

    async fn get_experiment(&self, req: Request<pb::GetExperimentRequest>) -> Result<Response<pb::Experiment>, Status> {
        Ok(Response::new(experiment_pb(&self.app.store.get_experiment(&req.into_inner().id).await?)))
    }

    async fn list_experiments(
        &self,
        req: Request<pb::ListExperimentsRequest>,
    ) -> Result<Response<pb::ListExperimentsResponse>, Status> {
        let r = req.into_inner();
        let (rows, next) = self.app.list(&r.state, r.page_size, &r.page_token).await?;
        Ok(Response::new(pb::ListExperimentsResponse {
            experiments: rows.iter().map(experiment_pb).collect(),
            next_page_token: next,
        }))
    }

    async fn cancel_experiment(
        &self,
        req: Request<pb::CancelExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        Ok(Response::new(experiment_pb(&self.app.cancel(&req.into_inner().id).await?)))
    }

    async fn retry_experiment(
        &self,
        req: Request<pb::RetryExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        Ok(Response::new(experiment_pb(&self.app.retry(&req.into_inner().id).await?)))
    }

    type WatchExperimentStream = EventStream;

    async fn watch_experiment(
        &self,
        req: Request<pb::WatchExperimentRequest>,
    ) -> Result<Response<EventStream>, Status> {
        let id = req.into_inner().id;
        // Subscribe before reading, so no change between the two is missed.
        let mut events = self.app.events.subscribe();
        let first = self.app.store.get_experiment(&id).await?;
        let app = self.app.clone();
        let stream = async_stream(move |tx| async move {
            let mut done = first.state.is_final();
            if tx
                .send(Ok(pb::ExperimentEvent { experiment: Some(experiment_pb(&first)), run: 0, point: None }))
                .await
                .is_err()
            {
                return;
            }
            while !done {
                // Re-read at least every 2 s, so a change that sent no event
                // (another process, a failure path) still ends the watch.
                let event = match tokio::time::timeout(std::time::Duration::from_secs(2), events.recv()).await {
                    Ok(Ok(e)) if e.experiment_id == id => e,
                    Ok(Ok(_)) => continue,
                    Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(_))) | Err(_) => {
                        super::app::Event { experiment_id: id.clone(), run: None, point: None }
                    }
                    Ok(Err(_)) => break,
                };
                let row = match app.store.get_experiment(&id).await {
                    Ok(r) => r,
                    Err(e) => {
                        let _ = tx.send(Err(e.into())).await;
                        break;
                    }
                };
                done = row.state.is_final();
                let msg = pb::ExperimentEvent {
                    experiment: Some(experiment_pb(&row)),
                    run: event.run.unwrap_or(0) as u32,
                    point: event.point.as_ref().map(point_pb),
                };
                if tx.send(Ok(msg)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(stream))
    }

    async fn get_learning_curve(
        &self,
        req: Request<pb::GetLearningCurveRequest>,
    ) -> Result<Response<pb::LearningCurve>, Status> {
        let r = req.into_inner();
        let max = if r.max_points == 0 { 1000 } else { r.max_points as usize };
        let runs = self.app.store.curve(&r.id, max).await?;
        Ok(Response::new(pb::LearningCurve {
            id: r.id,
            runs: runs
                .iter()
                .map(|(run, pts)| pb::RunCurve { run: *run as u32, points: pts.iter().map(point_pb).collect() })
                .collect(),
        }))
    }

    async fn get_evaluation(&self, req: Request<pb::GetEvaluationRequest>) -> Result<Response<pb::Evaluation>, Status> {
        let id = req.into_inner().id;
        let eval = self.app.store.evaluation(&id).await?;
        Ok(Response::new(pb::Evaluation { id, evaluation_json: eval.to_string() }))
    }
}

#[tonic::async_trait]
impl PolicyService for Api {
    async fn get_policy(&self, req: Request<pb::GetPolicyRequest>) -> Result<Response<pb::Policy>, Status> {
        let identity = identity(&req)?;
        let r = req.into_inner();
        let policy = match r.target {
            Some(pb::get_policy_request::Target::Channel(ch)) => {
                identity.require_channel(&ch)?;
                self.app.policy(&ch, "", i64::try_from(r.version).unwrap_or(i64::MAX)).await?
            }
            Some(pb::get_policy_request::Target::ExperimentId(id)) => {
                identity.require_any_channel()?;
                self.app.policy("", &id, 0).await?
            }
            None => return Err(ServiceError::invalid("target", "target: give a channel or an experiment_id").into()),
        };
        Ok(Response::new(policy_pb(&policy)))
    }

    type WatchPolicyStream = PolicyStream;

    async fn watch_policy(&self, req: Request<pb::WatchPolicyRequest>) -> Result<Response<PolicyStream>, Status> {
        let identity = identity(&req)?;
        let channel = req.into_inner().channel;
        identity.require_channel(&channel)?;
        let mut published = BroadcastStream::new(self.app.published.subscribe());
        // NOT_FOUND for a channel with nothing published (a typo must not
        // look like a quiet channel); subscribed first, so nothing is missed.
        let current = self.app.policy(&channel, "", 0).await?;
        let app = self.app.clone();
        let stream = async_stream(move |tx| async move {
            use tokio_stream::StreamExt;
            let last = current.row.version;
            if tx.send(Ok(policy_pb(&current))).await.is_err() {
                return;
            }
            let mut last = last;
            while let Some(item) = published.next().await {
                let Ok((ch, version)) = item else { continue };
                if (channel != "latest" && ch != channel) || (ch == channel && version <= last) {
                    continue;
                }
                let target =
                    if channel == "latest" { format!("{ch}@{version}") } else { format!("{channel}@{version}") };
                match app.policy(&target, "", 0).await {
                    Ok(p) => {
                        last = version;
                        if tx.send(Ok(policy_pb(&p))).await.is_err() {
                            break;
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "loading a published policy failed"),
                }
            }
        });
        Ok(Response::new(stream))
    }

    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActResponse>, Status> {
        let identity = identity(&req)?;
        let r = req.into_inner();
        identity.require_channel(&r.channel)?;
        Ok(Response::new(act_pb(self.app.act(&act_input(&r)).await?)))
    }

    async fn act_batch(&self, req: Request<pb::ActBatchRequest>) -> Result<Response<pb::ActBatchResponse>, Status> {
        let identity = identity(&req)?;
        let mut responses = Vec::new();
        for r in req.into_inner().requests {
            identity.require_channel(&r.channel)?;
            responses.push(act_pb(self.app.act(&act_input(&r)).await?));
        }
        Ok(Response::new(pb::ActBatchResponse { responses }))
    }

    type ActStreamStream = ActStream;

    async fn act_stream(&self, req: Request<tonic::Streaming<pb::ActRequest>>) -> Result<Response<ActStream>, Status> {
        let identity = identity(&req)?;
        let mut incoming = req.into_inner();
        let app = self.app.clone();
        let stream = async_stream(move |tx| async move {
            while let Ok(Some(r)) = incoming.message().await {
                let out = match identity.require_channel(&r.channel) {
                    Ok(()) => app.act(&act_input(&r)).await.map(act_pb).map_err(Status::from),
                    Err(e) => Err(Status::from(e)),
                };
                if tx.send(out).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(stream))
    }
}

/// The caller `guard::grpc_guard` authenticated; every method it lets
/// through has one.
fn identity<T>(req: &Request<T>) -> Result<Identity, Status> {
    req.extensions()
        .get::<Identity>()
        .cloned()
        .ok_or_else(|| Status::internal("the request passed no authentication layer"))
}

/// A stream fed by a task through a channel (no macro crate needed).
fn async_stream<T, F, Fut>(body: F) -> Pin<Box<dyn Stream<Item = T> + Send>>
where
    T: Send + 'static,
    F: FnOnce(tokio::sync::mpsc::Sender<T>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    tokio::spawn(body(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}
