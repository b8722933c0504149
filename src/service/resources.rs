//! The REST resources as serde types, one per resource: what the handlers
//! answer and read, what the CLI prints with `--json`, and what the OpenAPI
//! document (`super::openapi`) is generated from.

use serde::{Deserialize, Serialize};
use utoipa::openapi::RefOr;
use utoipa::openapi::schema::{ObjectBuilder, Schema, SchemaType, Type};
use utoipa::{PartialSchema, ToSchema};

use super::grpc::pb;
use super::store::KeyInfo;
use super::store::{AuditEntry, ChannelRow, ExperimentRow};
use crate::engine::spec::{Experiment, ExperimentSpec};
use crate::engine::train::CurvePoint;

/// The error form of every REST failure.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct ErrorDetail {
    /// `invalid_argument`, `not_found`, `failed_precondition`,
    /// `payload_too_large`, `unavailable`, `resource_exhausted`,
    /// `unauthenticated`, `permission_denied`, `request_timeout`,
    /// `unsupported_media_type` or `internal`.
    pub code: String,
    /// What went wrong; for bad input, the field, the value and the rule.
    pub message: String,
    /// The offending field's path (`optimizer.beta`), for bad input only.
    pub field: Option<String>,
}

/// One page of experiments, newest first.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct ExperimentPage {
    pub experiments: Vec<ExperimentRow>,
    /// Pass as `page_token` for the next page; empty on the last.
    pub next_page_token: String,
}

/// The learning curves of an experiment, one per run.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct Curves {
    pub id: String,
    pub runs: Vec<RunCurve>,
}

#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct RunCurve {
    pub run: usize,
    /// At most `max_points`, evenly thinned, always with the last update.
    pub points: Vec<CurvePoint>,
}

/// A published policy with everything a robot needs to run it on board
/// (the layout of `weights` and of the observation: docs/api.md).
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct PolicyDocument {
    pub channel: String,
    pub version: u64,
    pub experiment_id: String,
    pub run: u32,
    /// sha256 of the weights as little-endian f64s, hex.
    pub sha256: String,
    pub inputs: u32,
    pub hidden: u32,
    pub weights: Vec<f64>,
    pub sensor_layers: Vec<u32>,
    pub sensor_window: u32,
    pub observe_last_move: bool,
    /// Absent (false) unless the policy observes the nearest targets; then
    /// part of the signed byte string.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub observe_nearest_targets: bool,
    /// Absent (false) unless the policy also observes its teammates'
    /// distances to those targets; then part of the signed byte string.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub observe_teammate_distances: bool,
    /// With `observe_nearest_targets`: `inverse_distance` (1/d) or
    /// `relative_to_nearest` (d_min/d); part of the signed byte string.
    pub nearest_targets_proximity: String,
    pub observe_others: String,
    pub agents: u32,
    pub max_width: u32,
    pub max_height: u32,
    pub actions: Vec<String>,
    /// The resolved experiment, parsed from `spec_json`.
    pub spec: Option<Experiment>,
    /// The resolved experiment exactly as signed.
    pub spec_json: String,
    pub created_at: String,
    /// Ed25519 signature (hex) over the signed fields; empty if unsigned.
    pub signature: String,
    pub key_id: String,
}

impl From<&pb::Policy> for PolicyDocument {
    fn from(p: &pb::Policy) -> Self {
        PolicyDocument {
            channel: p.channel.clone(),
            version: p.version,
            experiment_id: p.experiment_id.clone(),
            run: p.run,
            sha256: p.sha256.clone(),
            inputs: p.inputs,
            hidden: p.hidden,
            weights: p.weights.clone(),
            sensor_layers: p.sensor_layers.clone(),
            sensor_window: p.sensor_window,
            observe_last_move: p.observe_last_move,
            observe_nearest_targets: p.observe_nearest_targets,
            observe_teammate_distances: p.observe_teammate_distances,
            nearest_targets_proximity: p.nearest_targets_proximity.clone(),
            observe_others: p.observe_others.clone(),
            agents: p.agents,
            max_width: p.max_width,
            max_height: p.max_height,
            actions: p.actions.clone(),
            spec: serde_json::from_str(&p.spec_json).ok(),
            spec_json: p.spec_json.clone(),
            created_at: p.created_at.clone(),
            signature: p.signature.clone(),
            key_id: p.key_id.clone(),
        }
    }
}

/// The body of `POST /v1/policies/{channel}/act`.
#[derive(Clone, Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ActBody {
    /// The map, one string per row (`#` target not yet searched, `.` clear).
    pub rows: Vec<String>,
    /// Each agent's [x, y] (column, row).
    pub positions: Vec<[usize; 2]>,
    /// Which agent acts (index into `positions`).
    #[serde(default)]
    pub agent: usize,
    /// The most probable action instead of a sample.
    #[serde(default)]
    pub greedy: bool,
    /// Seed of the sample (ignored when greedy).
    #[serde(default)]
    pub seed: u64,
    /// A version of the channel; 0 (the default) = the one it serves.
    #[serde(default)]
    pub version: i64,
    /// Previous move (0 up .. 3 right); absent or null at an episode's start.
    #[serde(default)]
    pub last_move: Option<u32>,
}

/// One episode of an experiment's published policy.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct Replay {
    pub rows: Vec<String>,
    pub width: usize,
    pub height: usize,
    pub greedy: bool,
    pub version: i64,
    /// Per step, each agent's [x, y]; the first entry is the start.
    pub steps: Vec<Vec<[usize; 2]>>,
    /// The episode was cut (at 5 000 moves, or the spec's
    /// `max_episode_steps`) before every target was searched.
    pub cut: bool,
}

/// One server-sent event of `GET /v1/experiments/{id}/events`.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct ExperimentEvent {
    /// Always `experiment`.
    pub event: String,
    /// The experiment (`ExperimentRow`) as JSON text.
    #[schema(content_media_type = "application/json")]
    pub data: String,
}

#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct KeyList {
    pub keys: Vec<KeyInfo>,
}

#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct ChannelList {
    pub channels: Vec<ChannelRow>,
}

/// One page of the audit trail, newest first.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct AuditPage {
    pub entries: Vec<AuditEntry>,
    /// Pass as `page_token` for the next page; empty on the last.
    pub next_page_token: String,
}

/// The body of `PUT /v1/policies/{channel}/rule`.
#[derive(Clone, Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RuleBody {
    /// Checked by the handler, so that a bad value gets the rule's own message.
    #[schema(value_type = super::store::Rule)]
    pub rule: String,
}

/// The body of `POST /v1/policies/{channel}/pin`.
#[derive(Clone, Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PinBody {
    /// A published version of the channel.
    #[schema(minimum = 1)]
    pub version: i64,
}

/// The body of `POST /v1/experiments`: the engine's spec (its schema is
/// generated from `ExperimentSpec`) plus the service's two fields.
pub struct Submission;

/// The body of `POST /v1/sweeps`: a spec with a `sweep` field.
pub struct SweepSubmission;

fn spec_with(description: &str, extra: Vec<(&str, Schema)>, required: &[&str]) -> RefOr<Schema> {
    let mut schema = <ExperimentSpec as PartialSchema>::schema();
    if let RefOr::T(Schema::Object(object)) = &mut schema {
        object.description = Some(description.to_string());
        for (name, field) in extra {
            object.properties.insert(name.to_string(), RefOr::T(field));
        }
        object.required.extend(required.iter().map(|r| r.to_string()));
    }
    schema
}

impl PartialSchema for Submission {
    fn schema() -> RefOr<Schema> {
        let channel = ObjectBuilder::new()
            .schema_type(SchemaType::from_iter([Type::String, Type::Null]))
            .pattern(Some(r"^[A-Za-z0-9._-]{1,100}$"))
            .description(Some(
                "Publishes the best run here (not `latest`); default: a channel named after the experiment",
            ));
        let priority = ObjectBuilder::new()
            .schema_type(SchemaType::from_iter([Type::Integer, Type::Null]))
            .minimum(Some(-1000))
            .maximum(Some(1000))
            .description(Some("Higher runs first; default 0"));
        spec_with(
            "An experiment spec (every field but `map` optional) with where to publish and how urgent.",
            vec![("policy_channel", channel.into()), ("priority", priority.into())],
            &[],
        )
    }
}

impl ToSchema for Submission {
    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        <ExperimentSpec as ToSchema>::schemas(schemas);
    }
}

impl PartialSchema for SweepSubmission {
    fn schema() -> RefOr<Schema> {
        let sweep = ObjectBuilder::new().description(Some(
            "`{\"grid\": {\"<dotted field>\": [values]}}` or `{\"random\": {\"samples\": n, \"seed\": s, \"fields\": {...}}}`",
        ));
        spec_with(
            "An experiment spec whose `sweep` field lists the values to vary.",
            vec![("sweep", sweep.into())],
            &["sweep"],
        )
    }
}

impl ToSchema for SweepSubmission {
    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        <ExperimentSpec as ToSchema>::schemas(schemas);
    }
}
