//! REST adapter under /v1 (mirrors the gRPC API), plus health, metrics and
//! the OpenAPI document.

use std::sync::Arc;

use axum::Router;
use axum::body::{Body, to_bytes};
use axum::extract::{FromRequestParts, Path, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Extension, Json};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::Value;
use utoipa::IntoParams;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::act::ActOutput;
use super::app::{ActInput, App, MAX_BODY_BYTES, MAX_OPEN_BODY_BYTES};
use super::auth::{Identity, Need};
use super::budget::{BodyCounted, declared_length};
use super::error::{Result, ServiceError};
use super::resources::{
    ActBody, Curves, ErrorBody, ExperimentPage, PolicyDocument, RunCurve, Submission, SweepSubmission,
};
use super::store::{ExperimentRow, State as State_, SweepRow};

mod admin;

/// The API node's router and the OpenAPI document of what it serves. Every
/// route is registered through `routes!`, i.e. with its handler's
/// `#[utoipa::path]`: a route cannot be served undocumented.
pub fn router_and_doc(app: Arc<App>) -> (Router, serde_json::Value) {
    let (routes, doc) = api_routes().split_for_parts();
    let doc = super::openapi::to_json(&super::openapi::finish(doc));
    let text: Arc<str> = serde_json::to_string_pretty(&doc).unwrap_or_default().into();
    let router = routes
        .layer(Extension(OpenApiText(text)))
        // Bodies are read only once the caller is known (the later layer
        // runs first): an anonymous client cannot make the server buffer.
        .route_layer(axum::middleware::from_fn_with_state(app.clone(), read_body_in_time))
        .route_layer(axum::middleware::from_fn_with_state(app.clone(), super::guard::auth_guard))
        .fallback(|| async { ServiceError::NotFound { what: "route", id: String::new() } })
        .with_state(app);
    (router, doc)
}

/// The OpenAPI document of an API node, without starting one.
pub fn openapi() -> serde_json::Value {
    super::openapi::to_json(&super::openapi::finish(api_routes().split_for_parts().1))
}

fn api_routes() -> OpenApiRouter<Arc<App>> {
    use super::dashboard as d;
    OpenApiRouter::<Arc<App>>::with_openapi(super::openapi::base())
        .routes(routes!(create, list))
        .routes(routes!(get_one))
        .routes(routes!(cancel))
        .routes(routes!(retry))
        .routes(routes!(curve))
        .routes(routes!(evaluation))
        .routes(routes!(super::live::experiment_events))
        .routes(routes!(create_sweep))
        .routes(routes!(get_sweep))
        .routes(routes!(policy))
        .routes(routes!(act))
        .routes(routes!(admin::set_rule))
        .routes(routes!(admin::pin))
        .routes(routes!(admin::unpin))
        .routes(routes!(admin::channels))
        .routes(routes!(admin::channel))
        .routes(routes!(admin::keys))
        .routes(routes!(admin::audit))
        .routes(routes!(healthz))
        .routes(routes!(ready))
        .routes(routes!(metrics))
        .routes(routes!(openapi_json))
        .merge(d::routes())
}

pub fn router(app: Arc<App>) -> Router {
    router_and_doc(app).0
}

#[derive(Clone)]
struct OpenApiText(Arc<str>);

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "operations",
    responses((status = 200, description = "The OpenAPI 3.1 document of this server", content_type = "application/json")))]
async fn openapi_json(Extension(OpenApiText(text)): Extension<OpenApiText>) -> Response {
    ([(header::CONTENT_TYPE, "application/json")], text.to_string()).into_response()
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", tag = "operations",
    responses((status = 200, description = "`ok`", body = String, content_type = "text/plain")))]
async fn healthz() -> &'static str {
    "ok"
}

/// A worker node's HTTP port: liveness, readiness and metrics only, all
/// open. Unlike an API node's `/metrics` (viewer tokens), a worker's is
/// scraped without a token: it serves nothing else, writes nothing, and so
/// no credential has to cross a port the kubelet's plaintext probes reach.
pub fn probe_router(app: Arc<App>) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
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
/// port's body timeout (408), the size limit (413; a few KiB on the routes
/// open to anyone) and the server's body budget (429): a client that sends
/// slowly cannot hold a handler, and handlers see a complete body.
pub async fn read_body_in_time(
    State(app): State<Arc<App>>,
    request: Request,
    next: axum::middleware::Next,
) -> Response {
    use axum::http::Method;
    if matches!(*request.method(), Method::GET | Method::HEAD | Method::OPTIONS) {
        return next.run(request).await;
    }
    let path = request.extensions().get::<axum::extract::MatchedPath>().map(|m| m.as_str().to_string());
    let open = super::guard::route_need(request.method(), path.as_deref().unwrap_or_default()) == Need::Open;
    let limit = if open { MAX_OPEN_BODY_BYTES } else { MAX_BODY_BYTES };
    // Counted for its caller (the token, else the address) unless the
    // guard already did, to read a form's CSRF token.
    let caller = (request.extensions().get::<BodyCounted>().is_none()).then(|| {
        let peer = request.extensions().get::<super::conn::Peer>().map(|p| p.addr.ip());
        super::access::caller(request.extensions().get::<Identity>(), peer)
    });
    let declared = declared_length(request.headers());
    let (parts, body) = request.into_parts();
    // The body's bytes stay counted in the budget until its handler is done.
    let timeout = app.net.limits.body_timeout;
    let (bytes, _held) = match app.bodies.read(body, limit, timeout, caller, declared).await {
        Ok(read) => read,
        Err(e) => return e.into_response(),
    };
    next.run(Request::from_parts(parts, Body::from(bytes))).await
}

/// Reads the body with a size limit, answering 413 in the JSON error form.
async fn body_text(body: Body) -> Result<String> {
    let bytes =
        to_bytes(body, MAX_BODY_BYTES).await.map_err(|_| ServiceError::PayloadTooLarge { limit: MAX_BODY_BYTES })?;
    String::from_utf8(bytes.to_vec()).map_err(|_| ServiceError::invalid("", "the body must be UTF-8 JSON"))
}

/// A serde error as bad input naming the field's path (`positions[0]`),
/// in the form of the spec's errors: `field: must be X (got Y)`.
fn field_error<E: std::fmt::Display>(e: serde_path_to_error::Error<E>) -> ServiceError {
    let path = e.path().to_string();
    let mut field = if path == "." { String::new() } else { path };
    let mut text = e.inner().to_string();
    if let Some(at) = text.rfind(" at line ") {
        text.truncate(at);
    }
    let quoted = |t: &str| t.replace('`', "\"");
    let rule = if let Some(name) = text.strip_prefix("missing field `").and_then(|t| t.strip_suffix('`')) {
        field = if field.is_empty() { name.to_string() } else { format!("{field}.{name}") };
        "is required".to_string()
    } else if let Some((got, want)) = text.strip_prefix("invalid type: ").and_then(|t| t.split_once(", expected ")) {
        format!("must be {} (got {})", quoted(want), got.replace('`', ""))
    } else if let Some((got, want)) = text.strip_prefix("unknown variant ").and_then(|t| t.split_once(", expected ")) {
        format!("must be {} (got {})", quoted(want), quoted(got))
    } else {
        quoted(&text)
    };
    let message = if field.is_empty() { rule } else { format!("{field}: {rule}") };
    ServiceError::invalid(field, message)
}

/// The body as `T`, every error naming its field.
async fn typed_body<T: DeserializeOwned>(req: Request) -> Result<T> {
    let text = body_text(req.into_body()).await?;
    serde_path_to_error::deserialize(&mut serde_json::Deserializer::from_str(&text)).map_err(|e| {
        if e.inner().is_syntax() || e.inner().is_eof() {
            ServiceError::invalid("", format!("the body is not valid JSON: {}", e.inner()))
        } else {
            field_error(e)
        }
    })
}

/// Query parameters as `T`: like axum's `Query`, but a bad value is a 400
/// in the JSON error form naming the parameter.
pub struct Params<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for Params<T> {
    type Rejection = ServiceError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self> {
        let query = parts.uri.query().unwrap_or("");
        let de = serde_urlencoded::Deserializer::new(form_urlencoded::parse(query.as_bytes()));
        serde_path_to_error::deserialize(de).map(Params).map_err(field_error)
    }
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

/// Submits an experiment: validated, committed, then answered.
#[utoipa::path(post, path = "/v1/experiments", tag = "experiments", operation_id = "create_experiment",
    request_body(content = Submission, description = "The experiment spec (docs/api.md), plus `policy_channel` and `priority`"),
    params(("Idempotency-Key" = Option<String>, Header, description = "A retry with the same key and body returns the first answer")),
    responses(
        (status = 201, body = ExperimentRow, description = "Queued"),
        (status = 200, body = ExperimentRow, description = "A retry: the first submission with this key"),
        (status = 409, body = ErrorBody, description = "The key was used with another body")))]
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

/// Submits a sweep: every child validated, all queued in one transaction.
#[utoipa::path(post, path = "/v1/sweeps", tag = "experiments", operation_id = "create_sweep",
    request_body(content = SweepSubmission, description = "A spec with a `sweep` field"),
    params(("Idempotency-Key" = Option<String>, Header, description = "A retry with the same key and body returns the first answer")),
    responses(
        (status = 201, body = SweepRow, description = "Queued"),
        (status = 200, body = SweepRow, description = "A retry: the first submission with this key"),
        (status = 409, body = ErrorBody, description = "The key was used with another body")))]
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

/// A sweep and its experiments.
#[utoipa::path(get, path = "/v1/sweeps/{id}", tag = "experiments", operation_id = "get_sweep",
    params(("id" = String, Path)), responses((status = 200, body = SweepRow)))]
async fn get_sweep(State(app): State<Arc<App>>, Path(id): Path<String>) -> Result<Json<SweepRow>> {
    Ok(Json(app.sweep(&id).await?))
}

#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
struct ListQuery {
    /// Only experiments in this state.
    state: Option<State_>,
    /// Rows per page: 0 or absent = 50; above 500 counts as 500.
    page_size: Option<u32>,
    /// `next_page_token` of the previous page.
    page_token: Option<String>,
}

/// Experiments, newest first, paged.
#[utoipa::path(get, path = "/v1/experiments", tag = "experiments", operation_id = "list_experiments",
    params(ListQuery), responses((status = 200, body = ExperimentPage)))]
async fn list(State(app): State<Arc<App>>, Params(q): Params<ListQuery>) -> Result<Json<ExperimentPage>> {
    let state = q.state.map_or("", State_::as_str);
    let (experiments, next_page_token) =
        app.list(state, q.page_size.unwrap_or(0), q.page_token.as_deref().unwrap_or("")).await?;
    Ok(Json(ExperimentPage { experiments, next_page_token }))
}

/// One experiment.
#[utoipa::path(get, path = "/v1/experiments/{id}", tag = "experiments", operation_id = "get_experiment",
    params(("id" = String, Path)), responses((status = 200, body = ExperimentRow)))]
async fn get_one(State(app): State<Arc<App>>, Path(id): Path<String>) -> Result<Json<ExperimentRow>> {
    Ok(Json(app.experiment(&id).await?))
}

/// Cancels a queued or running experiment (its runs stop at their next check).
#[utoipa::path(post, path = "/v1/experiments/{id}/cancel", tag = "experiments", operation_id = "cancel_experiment",
    params(("id" = String, Path)),
    responses((status = 200, body = ExperimentRow), (status = 409, body = ErrorBody, description = "Already finished")))]
async fn cancel(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(id): Path<String>,
) -> Result<Json<ExperimentRow>> {
    Ok(Json(app.cancel(&identity, &id).await?))
}

/// Queues a failed or cancelled experiment's unfinished runs again.
#[utoipa::path(post, path = "/v1/experiments/{id}/retry", tag = "experiments", operation_id = "retry_experiment",
    params(("id" = String, Path)),
    responses((status = 200, body = ExperimentRow), (status = 409, body = ErrorBody, description = "Not failed or cancelled")))]
async fn retry(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(id): Path<String>,
) -> Result<Json<ExperimentRow>> {
    Ok(Json(app.retry(&identity, &id).await?))
}

#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
struct CurveQuery {
    /// Points per run at most (buckets averaged); default 1000; 0 or above
    /// 10000 = 10000, the most one answer carries.
    max_points: Option<u32>,
}

/// The learning curve of every run.
#[utoipa::path(get, path = "/v1/experiments/{id}/curve", tag = "experiments", operation_id = "get_learning_curve",
    params(("id" = String, Path), CurveQuery), responses((status = 200, body = Curves)))]
async fn curve(
    State(app): State<Arc<App>>,
    Path(id): Path<String>,
    Params(q): Params<CurveQuery>,
) -> Result<Json<Curves>> {
    let max = q.max_points.map_or(1000, |n| n as usize);
    let runs = app.curve(&id, max).await?;
    let runs = runs.into_iter().map(|(run, points)| RunCurve { run, points }).collect();
    Ok(Json(Curves { id, runs }))
}

/// Evaluation statistics of the finished runs, with the exact optima.
#[utoipa::path(get, path = "/v1/experiments/{id}/evaluation", tag = "experiments", operation_id = "get_evaluation",
    params(("id" = String, Path)), responses((status = 200, body = Object)))]
async fn evaluation(State(app): State<Arc<App>>, Path(id): Path<String>) -> Result<Json<Value>> {
    Ok(Json(app.evaluation(&id).await?))
}

/// The policy a channel serves, with everything needed to run it on board.
#[utoipa::path(get, path = "/v1/policies/{channel}", tag = "policies", operation_id = "get_policy",
    params(("channel" = String, Path), ("If-None-Match" = Option<String>, Header, description = "An earlier `ETag`")),
    responses((status = 200, body = PolicyDocument, headers(("ETag" = String))),
        (status = 304, description = "Unchanged since the `ETag` given")))]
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
    let body = PolicyDocument::from(&super::grpc::policy_pb(&p));
    Ok(([(header::ETAG, etag_value)], Json(body)).into_response())
}

/// One action of the channel's policy for one agent in one situation.
#[utoipa::path(post, path = "/v1/policies/{channel}/act", tag = "policies", operation_id = "act",
    params(("channel" = String, Path)), request_body = ActBody, responses((status = 200, body = ActOutput)))]
async fn act(State(app): State<Arc<App>>, Path(channel): Path<String>, req: Request) -> Result<Json<ActOutput>> {
    let body: ActBody = typed_body(req).await?;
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
    Ok(Json(app.act(&input).await?))
}

/// Ready when not shutting down and the database takes a real write (a
/// probe, at most once a second).
#[utoipa::path(get, path = "/readyz", tag = "operations",
    responses((status = 200, description = "`ready`", body = String, content_type = "text/plain")))]
async fn ready(State(app): State<Arc<App>>) -> Result<&'static str> {
    if app.shutting_down.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(ServiceError::Unavailable);
    }
    if !app.probe_store_writable().await {
        return Err(ServiceError::StorageUnavailable(anyhow::anyhow!("write probe failed")));
    }
    Ok("ready")
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "operations",
    responses((status = 200, description = "Prometheus text format", body = String, content_type = "text/plain")))]
async fn metrics(State(app): State<Arc<App>>) -> Result<Response> {
    let (states, queued) = app.queue_counts().await?;
    let states: Vec<(&str, i64)> = states.iter().map(|(s, n)| (s.as_str(), *n)).collect();
    let running = app.running.lock().map(|m| m.values().map(Vec::len).sum()).unwrap_or(0);
    let gauges = super::metrics::Gauges {
        store_writable: app.store_writable(),
        store_write_failures: app.store_write_failures(),
        sensor_cache_bytes: app.sensors.bytes(),
        submission_groups: app.submission_groups(),
        connections: app.connections.each_ref().map(|c| {
            (c.open.load(std::sync::atomic::Ordering::Relaxed), c.refused.load(std::sync::atomic::Ordering::Relaxed))
        }),
    };
    let text = app.metrics.render(&states, queued, running, &gauges);
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response())
}
