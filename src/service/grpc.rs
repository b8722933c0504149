//! gRPC adapter: sweep.v1 services over the shared core. Proto <-> domain
//! conversion lives here and nowhere else.

use std::pin::Pin;
use std::sync::Arc;

use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use super::app::{ActInput, ActOutput, App, LoadedPolicy};
use super::auth::Identity;
use super::error::ServiceError;
use super::store::{ExperimentRow, State, policy_fields};
use super::watch::Watch;
use crate::engine::signing::proximity_name;
use crate::engine::train::CurvePoint;

mod admin;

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
    let row = &p.row;
    // The signed fields come from the one function signing uses, so what is
    // served is exactly what was signed.
    let f = policy_fields(row);
    pb::Policy {
        channel: f.channel,
        version: f.version,
        experiment_id: f.experiment_id,
        run: f.run,
        sha256: row.sha256.clone(),
        inputs: f.inputs,
        hidden: f.hidden,
        weights: f.weights,
        sensor_layers: f.sensor_layers,
        sensor_window: f.sensor_window,
        observe_last_move: f.observe_last_move,
        observe_nearest_targets: f.observe_nearest_targets,
        observe_teammate_distances: f.observe_teammate_distances,
        nearest_targets_proximity: proximity_name(f.nearest_targets_relative).into(),
        observe_others: f.observe_others,
        agents: f.agents,
        max_width: crate::engine::map::MAX_SIDE as u32,
        max_height: crate::engine::map::MAX_SIDE as u32,
        actions: f.actions,
        spec_json: f.spec_json,
        created_at: row.created_at.clone(),
        signature: row.signature.clone().unwrap_or_default(),
        key_id: row.key_id.clone().unwrap_or_default(),
    }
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
        let identity = identity(&req)?;
        let r = req.into_inner();
        Ok(Response::new(sweep_pb(&self.app.submit_sweep(&identity, &r.spec_json, Some(&r.request_id)).await?.0)))
    }

    async fn get_sweep(&self, req: Request<pb::GetSweepRequest>) -> Result<Response<pb::Sweep>, Status> {
        Ok(Response::new(sweep_pb(&self.app.sweep(&req.into_inner().id).await?)))
    }

    async fn get_experiment(&self, req: Request<pb::GetExperimentRequest>) -> Result<Response<pb::Experiment>, Status> {
        Ok(Response::new(experiment_pb(&self.app.experiment(&req.into_inner().id).await?)))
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
        let identity = identity(&req)?;
        Ok(Response::new(experiment_pb(&self.app.cancel(&identity, &req.into_inner().id).await?)))
    }

    async fn retry_experiment(
        &self,
        req: Request<pb::RetryExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        let identity = identity(&req)?;
        Ok(Response::new(experiment_pb(&self.app.retry(&identity, &req.into_inner().id).await?)))
    }

    type WatchExperimentStream = EventStream;

    async fn watch_experiment(
        &self,
        req: Request<pb::WatchExperimentRequest>,
    ) -> Result<Response<EventStream>, Status> {
        let identity = identity(&req)?;
        let peer = peer_ip(&req);
        let id = req.into_inner().id;
        let mut watch = Watch::start(self.app.clone(), id, identity, peer, None).await?;
        let stream = async_stream(move |tx| async move {
            while let Some(change) = watch.next().await {
                let msg = change.map_err(Status::from).map(|c| pb::ExperimentEvent {
                    experiment: Some(experiment_pb(&c.row)),
                    run: c.run.unwrap_or(0) as u32,
                    point: c.point.as_ref().map(point_pb),
                });
                if tx.send(msg).await.is_err() {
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
        let runs = self.app.curve(&r.id, max).await?;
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
        let eval = self.app.evaluation(&id).await?;
        Ok(Response::new(pb::Evaluation { id, evaluation_json: eval.to_string() }))
    }
}

/// The versions `channel` promoted after audit row `cursor` and above
/// version `above`, oldest first (none while it is pinned: a pin decides
/// what it serves); moves the cursor on.
async fn promoted_since(
    app: &App,
    channel: &str,
    cursor: &mut i64,
    above: i64,
) -> crate::service::error::Result<Vec<Arc<LoadedPolicy>>> {
    let (promotions, newest) = app.promotions_since(channel, *cursor).await?;
    *cursor = newest;
    if promotions.is_empty() || app.channel(channel).await?.pinned_version.is_some() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for (_, version) in promotions.into_iter().filter(|(_, v)| *v > above) {
        out.push(app.policy_uncached(&format!("{channel}@{version}"), "", 0).await?);
    }
    Ok(out)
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
        let peer = peer_ip(&req);
        let channel = req.into_inner().channel;
        identity.require_channel(&channel)?;
        let slot = self.app.open_stream(&identity, peer)?;
        let mut published = self.app.published.subscribe();
        // A plain channel name streams every version it promotes, in order,
        // even two promoted moments apart: the audit trail is the record.
        let plain = super::app::valid_channel(&channel);
        let mut cursor = if plain { self.app.last_audit_id(&channel).await? } else { 0 };
        // NOT_FOUND for a channel with nothing published (a typo must not
        // look like a quiet channel); subscribed first, so nothing is missed.
        let current = self.app.policy_uncached(&channel, "", 0).await?;
        let app = self.app.clone();
        let stream = async_stream(move |tx| async move {
            let _slot = slot;
            use tokio::sync::broadcast::error::RecvError;
            let mut last = (current.row.channel.clone(), current.row.version);
            if tx.send(Ok(policy_pb(&current))).await.is_err() {
                return;
            }
            let mut check = tokio::time::interval(std::time::Duration::from_secs(1));
            let mut ticks = 0u32;
            loop {
                let event = tokio::select! {
                    // The client went away: end now, not at the next change
                    // (a quiet channel would hold the caller's stream slot).
                    _ = tx.closed() => break,
                    event = published.recv() => event,
                    _ = check.tick() => {
                        if !app.still_valid(&identity).await {
                            let _ = tx.send(Err(Status::unauthenticated("the token was revoked"))).await;
                            break;
                        }
                        // Look again now and then even unannounced: another
                        // node's announcement may have been lost.
                        ticks += 1;
                        if !ticks.is_multiple_of(10) {
                            continue;
                        }
                        Ok(("*".to_string(), 0))
                    }
                };
                match event {
                    // "*": anything may have changed (see `fanout`).
                    Ok((ch, _)) if channel != "latest" && ch != channel && ch != "*" => continue,
                    Ok(_) | Err(RecvError::Lagged(_)) => {}
                    Err(RecvError::Closed) => break,
                }
                if plain {
                    match promoted_since(&app, &channel, &mut cursor, last.1).await {
                        Ok(versions) => {
                            for p in versions {
                                last = (p.row.channel.clone(), p.row.version);
                                if tx.send(Ok(policy_pb(&p))).await.is_err() {
                                    return;
                                }
                            }
                        }
                        Err(e) => tracing::warn!(error = %e, "reading the channel's promotions failed"),
                    }
                }
                // What the channel serves now: a promotion, a pin or an
                // unpin (which may go back to an older version).
                match app.policy_uncached(&channel, "", 0).await {
                    Ok(p) if (p.row.channel.as_str(), p.row.version) != (last.0.as_str(), last.1) => {
                        last = (p.row.channel.clone(), p.row.version);
                        if tx.send(Ok(policy_pb(&p))).await.is_err() {
                            break;
                        }
                    }
                    Ok(_) => {}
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
        let peer = req.extensions().get::<super::conn::Peer>().map(|p| p.addr.ip());
        let requests = req.into_inner().requests;
        if requests.len() > MAX_BATCH {
            return Err(ServiceError::invalid(
                "requests",
                format!("requests: at most {MAX_BATCH} per batch (got {})", requests.len()),
            )
            .into());
        }
        // The call was counted once by the guard; each further request counts too.
        if requests.len() > 1 {
            self.app.access.meter(&identity, peer, super::access::Metered::Act, (requests.len() - 1) as f64)?;
        }
        let mut responses = Vec::new();
        for r in requests {
            identity.require_channel(&r.channel)?;
            responses.push(act_pb(self.app.act(&act_input(&r)).await?));
        }
        Ok(Response::new(pb::ActBatchResponse { responses }))
    }

    type ActStreamStream = ActStream;

    async fn act_stream(&self, req: Request<tonic::Streaming<pb::ActRequest>>) -> Result<Response<ActStream>, Status> {
        let identity = identity(&req)?;
        // Counted as the watch streams are: a robot's stream lasts as long
        // as it likes, so their number per caller is bounded.
        let peer = peer_ip(&req);
        let slot = self.app.open_stream(&identity, peer)?;
        let mut incoming = req.into_inner();
        let app = self.app.clone();
        let stream = async_stream(move |tx| async move {
            let _slot = slot;
            let mut first = true;
            loop {
                let r = match incoming.message().await {
                    Ok(Some(r)) => r,
                    Ok(None) => break,
                    // A refused or stalled request stream (the body budget,
                    // the body timeout) ends with its reason, not with OK.
                    Err(status) => {
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                if !app.still_valid(&identity).await {
                    let _ = tx.send(Err(Status::unauthenticated("the token was revoked"))).await;
                    break;
                }
                // The stream was counted once by the guard; later messages count too.
                let metered = if std::mem::take(&mut first) {
                    Ok(())
                } else {
                    app.access.meter(&identity, peer, super::access::Metered::Act, 1.0)
                };
                let out = match metered.and_then(|()| identity.require_channel(&r.channel)) {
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

    async fn list_keys(&self, _req: Request<pb::ListKeysRequest>) -> Result<Response<pb::ListKeysResponse>, Status> {
        Ok(Response::new(pb::ListKeysResponse { keys: self.app.keys().await?.iter().map(admin::key_pb).collect() }))
    }

    async fn get_channel(&self, req: Request<pb::GetChannelRequest>) -> Result<Response<pb::Channel>, Status> {
        Ok(Response::new(admin::channel_pb(&self.app.channel_info(&req.into_inner().channel).await?)))
    }

    async fn set_publish_rule(&self, req: Request<pb::SetPublishRuleRequest>) -> Result<Response<pb::Channel>, Status> {
        let identity = identity(&req)?;
        let r = req.into_inner();
        identity.require_channel_change(&r.channel)?;
        Ok(Response::new(admin::channel_pb(&self.app.set_rule(&identity.actor(), &r.channel, &r.rule).await?)))
    }

    async fn pin_policy(&self, req: Request<pb::PinPolicyRequest>) -> Result<Response<pb::Channel>, Status> {
        let identity = identity(&req)?;
        let r = req.into_inner();
        identity.require_channel_change(&r.channel)?;
        let version = i64::try_from(r.version).unwrap_or(i64::MAX);
        Ok(Response::new(admin::channel_pb(&self.app.pin(&identity.actor(), &r.channel, version).await?)))
    }

    async fn unpin_policy(&self, req: Request<pb::UnpinPolicyRequest>) -> Result<Response<pb::Channel>, Status> {
        let identity = identity(&req)?;
        let channel = req.into_inner().channel;
        identity.require_channel_change(&channel)?;
        Ok(Response::new(admin::channel_pb(&self.app.unpin(&identity.actor(), &channel).await?)))
    }

    async fn list_audit(&self, req: Request<pb::ListAuditRequest>) -> Result<Response<pb::ListAuditResponse>, Status> {
        let r = req.into_inner();
        let (rows, next) = self.app.audit(&r.channel, r.page_size, &r.page_token).await?;
        Ok(Response::new(pb::ListAuditResponse {
            entries: rows.iter().map(admin::audit_pb).collect(),
            next_page_token: next,
        }))
    }
}

/// Most Act requests in one ActBatch.
pub const MAX_BATCH: usize = 1024;

/// The caller `guard::grpc_guard` authenticated; every method it lets
/// through has one.
fn identity<T>(req: &Request<T>) -> Result<Identity, Status> {
    req.extensions()
        .get::<Identity>()
        .cloned()
        .ok_or_else(|| Status::internal("the request passed no authentication layer"))
}

/// How long a server stream's task waits for room to send (its 64 replies
/// all unread) before it gives the stream up: a client that stops reading
/// cannot hold a task and a stream slot for ever.
pub const STALLED_READER: std::time::Duration = std::time::Duration::from_secs(60);

/// The client stopped reading (or left): end the stream.
struct Gone;

/// The sending half of a server stream (see [`STALLED_READER`]).
struct Replies<T>(tokio::sync::mpsc::Sender<T>);

impl<T> Replies<T> {
    /// Resolves once the client has gone.
    async fn closed(&self) {
        self.0.closed().await;
    }

    async fn send(&self, item: T) -> std::result::Result<(), Gone> {
        match tokio::time::timeout(STALLED_READER, self.0.send(item)).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(_)) | Err(_) => Err(Gone),
        }
    }
}

/// The caller's address, as the connection layer recorded it.
fn peer_ip<T>(req: &Request<T>) -> Option<std::net::IpAddr> {
    req.extensions().get::<super::conn::Peer>().map(|p| p.addr.ip())
}

/// A stream fed by a task through a channel (no macro crate needed).
fn async_stream<T, F, Fut>(body: F) -> Pin<Box<dyn Stream<Item = T> + Send>>
where
    T: Send + 'static,
    F: FnOnce(Replies<T>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    tokio::spawn(body(Replies(tx)));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}
