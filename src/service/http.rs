//! REST adapter under /v1 (mirrors the gRPC API), plus health, metrics and
//! the OpenAPI document.

use std::collections::HashMap;
use std::sync::Arc;

use axum::Router;
use axum::body::{Body, to_bytes};
use axum::extract::{Path, Query, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Extension, Json};
use serde::Deserialize;
use serde_json::{Value, json};

use super::app::{ActInput, App, MAX_BODY_BYTES};
use super::auth::Identity;
use super::error::{Result, ServiceError};

mod admin;

const OPENAPI: &str = include_str!("openapi.json");

pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/v1/experiments", post(create).get(list))
        .route("/v1/experiments/{id}", get(get_one))
        .route("/v1/experiments/{id}/cancel", post(cancel))
        .route("/v1/experiments/{id}/retry", post(retry))
        .route("/v1/experiments/{id}/curve", get(curve))
        .route("/v1/experiments/{id}/evaluation", get(evaluation))
        .route("/v1/experiments/{id}/replay", get(super::dashboard::replay))
        .route("/v1/experiments/{id}/events", get(super::live::experiment_events))
        .route("/v1/sweeps", post(create_sweep))
        .route("/v1/sweeps/{id}", get(get_sweep))
        .route("/sweeps/{id}", get(super::dashboard::sweep))
        .route("/v1/policies/{channel}", get(policy))
        .route("/v1/policies/{channel}/act", post(act))
        .route("/v1/policies/{channel}/rule", put(admin::set_rule))
        .route("/v1/policies/{channel}/pin", post(admin::pin))
        .route("/v1/policies/{channel}/unpin", post(admin::unpin))
        .route("/v1/channels", get(admin::channels))
        .route("/v1/channels/{channel}", get(admin::channel))
        .route("/v1/keys", get(admin::keys))
        .route("/v1/audit", get(admin::audit))
        .route("/channels", get(super::dashboard::channels))
        .route("/channels/{channel}/pin", post(super::dashboard::pin))
        .route("/channels/{channel}/unpin", post(super::dashboard::unpin))
        .route("/channels/{channel}/rule", post(super::dashboard::set_rule))
        .route("/", get(super::dashboard::list))
        .route("/experiments/{id}", get(super::dashboard::experiment))
        .route("/experiments/{id}/curve", get(super::dashboard::curve_fragment))
        .route("/experiments/{id}/cancel", post(super::dashboard::cancel))
        .route("/submit", get(super::dashboard::submit_form).post(super::dashboard::submit))
        .route("/compare", get(super::dashboard::compare))
        .route("/healthz", get(|| async { "ok" }))
        .route("/readyz", get(ready))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(|| async { ([(header::CONTENT_TYPE, "application/json")], OPENAPI) }))
        .route("/login", get(super::dashboard::login_page).post(super::dashboard::login))
        .route("/logout", post(super::dashboard::logout))
        // Bodies are read only once the caller is known (the later layer
        // runs first): an anonymous client cannot make the server buffer.
        .route_layer(axum::middleware::from_fn_with_state(app.net.limits, read_body_in_time))
        .route_layer(axum::middleware::from_fn_with_state(app.clone(), super::guard::auth_guard))
        .fallback(|| async { ServiceError::NotFound { what: "route", id: String::new() } })
        .with_state(app)
}

/// A worker node's HTTP port: liveness, readiness and metrics only, all
/// open. Unlike an API node's `/metrics` (viewer tokens), a worker's is
/// scraped without a token: it serves nothing else, writes nothing, and so
/// no credential has to cross a port the kubelet's plaintext probes reach.
pub fn probe_router(app: Arc<App>) -> Router {
    Router::new()
        .route("/healthz", get(|| async { "ok" }))
        .route("/readyz", get(ready))
        .route("/metrics", get(metrics))
        .fallback(|| async {
            ServiceError::NotFound {
                what: "route (a worker node serves /healthz, /readyz and /metrics)",
                id: String::new(),
            }
        })
        .with_state(app)
}

/// Reads every request body in full before its handler runs, within the
/// port's body timeout (408) and the size limit (413): a client that sends
/// slowly cannot hold a handler, and handlers see a complete body.
pub async fn read_body_in_time(
    State(limits): State<super::conn::ConnLimits>,
    request: Request,
    next: axum::middleware::Next,
) -> Response {
    use axum::http::Method;
    if matches!(*request.method(), Method::GET | Method::HEAD | Method::OPTIONS) {
        return next.run(request).await;
    }
    let (parts, body) = request.into_parts();
    let seconds = limits.body_timeout.as_secs().max(1);
    let bytes = match tokio::time::timeout(limits.body_timeout, to_bytes(body, MAX_BODY_BYTES)).await {
        Err(_) => return ServiceError::RequestTimeout { seconds }.into_response(),
        Ok(Err(_)) => return ServiceError::PayloadTooLarge { limit: MAX_BODY_BYTES }.into_response(),
        Ok(Ok(bytes)) => bytes,
    };
    next.run(Request::from_parts(parts, Body::from(bytes))).await
}

/// Reads the body with a size limit, answering 413 in the JSON error form.
async fn body_text(body: Body) -> Result<String> {
    let bytes =
        to_bytes(body, MAX_BODY_BYTES).await.map_err(|_| ServiceError::PayloadTooLarge { limit: MAX_BODY_BYTES })?;
    String::from_utf8(bytes.to_vec()).map_err(|_| ServiceError::invalid("", "the body must be UTF-8 JSON"))
}

/// The `Idempotency-Key` header, if any.
fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>> {
    match headers.get("idempotency-key") {
        None => Ok(None),
        Some(v) => v
            .to_str()
            .map(|s| Some(s.to_string()))
            .map_err(|_| ServiceError::invalid("Idempotency-Key", "Idempotency-Key: must be printable ASCII")),
    }
}

/// 201 for a new submission, 200 for a retry answered with the first one.
fn created(is_new: bool) -> StatusCode {
    if is_new { StatusCode::CREATED } else { StatusCode::OK }
}

async fn create(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    req: Request,
) -> Result<Response> {
    let key = idempotency_key(req.headers())?;
    let text = body_text(req.into_body()).await?;
    let (row, is_new) = app.submit(&identity, &text, key.as_deref()).await?;
    Ok((created(is_new), Json(row)).into_response())
}

async fn create_sweep(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    req: Request,
) -> Result<Response> {
    let key = idempotency_key(req.headers())?;
    let text = body_text(req.into_body()).await?;
    let (row, is_new) = app.submit_sweep(&identity, &text, key.as_deref()).await?;
    Ok((created(is_new), Json(row)).into_response())
}

async fn get_sweep(State(app): State<Arc<App>>, Path(id): Path<String>) -> Result<Json<Value>> {
    Ok(Json(serde_json::to_value(app.store.get_sweep(&id).await?).map_err(|e| ServiceError::Internal(e.into()))?))
}

fn param<'a>(q: &'a HashMap<String, String>, name: &str) -> &'a str {
    q.get(name).map_or("", String::as_str)
}

fn number(q: &HashMap<String, String>, name: &str) -> Result<u32> {
    match param(q, name) {
        "" => Ok(0),
        v => v
            .parse()
            .map_err(|_| ServiceError::invalid(name, format!("{name}: must be a non-negative integer (got {v:?})"))),
    }
}

async fn list(State(app): State<Arc<App>>, Query(q): Query<HashMap<String, String>>) -> Result<Json<Value>> {
    let (rows, next) = app.list(param(&q, "state"), number(&q, "page_size")?, param(&q, "page_token")).await?;
    Ok(Json(json!({ "experiments": rows, "next_page_token": next })))
}

async fn get_one(State(app): State<Arc<App>>, Path(id): Path<String>) -> Result<Json<Value>> {
    Ok(Json(serde_json::to_value(app.store.get_experiment(&id).await?).map_err(|e| ServiceError::Internal(e.into()))?))
}

async fn cancel(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(id): Path<String>,
) -> Result<Json<Value>> {
    Ok(Json(serde_json::to_value(app.cancel(&identity, &id).await?).map_err(|e| ServiceError::Internal(e.into()))?))
}

async fn retry(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(id): Path<String>,
) -> Result<Json<Value>> {
    Ok(Json(serde_json::to_value(app.retry(&identity, &id).await?).map_err(|e| ServiceError::Internal(e.into()))?))
}

async fn curve(
    State(app): State<Arc<App>>,
    Path(id): Path<String>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Json<Value>> {
    let max = match number(&q, "max_points")? {
        0 => 1000,
        n => n as usize,
    };
    let runs = app.store.curve(&id, max).await?;
    let runs: Vec<Value> = runs.into_iter().map(|(run, points)| json!({ "run": run, "points": points })).collect();
    Ok(Json(json!({ "id": id, "runs": runs })))
}

async fn evaluation(State(app): State<Arc<App>>, Path(id): Path<String>) -> Result<Json<Value>> {
    Ok(Json(app.store.evaluation(&id).await?))
}

async fn policy(State(app): State<Arc<App>>, Path(channel): Path<String>, headers: HeaderMap) -> Result<Response> {
    let p = app.policy(&channel, "", 0).await?;
    let etag = format!("\"{}-{}\"", p.row.version, &p.row.sha256[..16.min(p.row.sha256.len())]);
    let matches = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag));
    let etag_value = HeaderValue::from_str(&etag).map_err(|e| ServiceError::Internal(e.into()))?;
    if matches {
        return Ok((StatusCode::NOT_MODIFIED, [(header::ETAG, etag_value)]).into_response());
    }
    let body = super::grpc::policy_json(&super::grpc::policy_pb(&p));
    Ok(([(header::ETAG, etag_value)], Json(body)).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActBody {
    rows: Vec<String>,
    /// Each agent's [x, y] (column, row).
    positions: Vec<[usize; 2]>,
    #[serde(default)]
    agent: usize,
    #[serde(default)]
    greedy: bool,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    version: i64,
    /// Previous move (0 up .. 3 right); absent or null at an episode's start.
    #[serde(default)]
    last_move: Option<u32>,
}

async fn act(State(app): State<Arc<App>>, Path(channel): Path<String>, req: Request) -> Result<Json<Value>> {
    let text = body_text(req.into_body()).await?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    let body: ActBody = serde_path_to_error::deserialize(de).map_err(|e| {
        let field = e.path().to_string();
        ServiceError::invalid(if field == "." { String::new() } else { field }, e.inner().to_string())
    })?;
    let input = ActInput {
        channel,
        version: body.version,
        rows: body.rows,
        positions: body.positions.iter().map(|p| (p[0], p[1])).collect(),
        agent: body.agent,
        greedy: body.greedy,
        seed: body.seed,
        last_move: body.last_move,
    };
    Ok(Json(serde_json::to_value(app.act(&input).await?).map_err(|e| ServiceError::Internal(e.into()))?))
}

/// Ready when not shutting down and the database takes a real write (a
/// probe, at most once a second).
async fn ready(State(app): State<Arc<App>>) -> Result<&'static str> {
    if app.shutting_down.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(ServiceError::Unavailable);
    }
    if !app.store.probe_writable().await {
        return Err(ServiceError::StorageUnavailable(anyhow::anyhow!("write probe failed")));
    }
    Ok("ready")
}

async fn metrics(State(app): State<Arc<App>>) -> Result<Response> {
    let states = app.store.counts_by_state().await?;
    let states: Vec<(&str, i64)> = states.iter().map(|(s, n)| (s.as_str(), *n)).collect();
    let running = app.running.lock().map(|m| m.values().map(Vec::len).sum()).unwrap_or(0);
    let gauges = super::metrics::Gauges {
        store_writable: app.store.writable(),
        store_write_failures: app.store.write_failures(),
        sensor_cache_bytes: app.sensors.bytes(),
        connections: app.connections.each_ref().map(|c| {
            (c.open.load(std::sync::atomic::Ordering::Relaxed), c.refused.load(std::sync::atomic::Ordering::Relaxed))
        }),
    };
    let text = app.metrics.render(&states, app.store.queued_runs().await?, running, &gauges);
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response())
}
