//! The checks every request passes before its handler. REST: the `Host` and
//! `Origin` must be allowed (DNS rebinding, cross-site requests), JSON
//! bodies must say `application/json`, the caller must be authenticated and
//! its role must allow the route, dashboard forms must carry their CSRF
//! token, and submissions and Act are rate-limited. gRPC: authentication,
//! role and rate limits per method; channel checks happen in the handlers,
//! which see the request's channel.

use std::sync::Arc;

use axum::RequestExt;
use axum::body::Body;
use axum::extract::{MatchedPath, RawPathParams, Request, State};
use axum::http::{HeaderMap, Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};

use super::app::{App, MAX_BODY_BYTES, MAX_OPEN_BODY_BYTES};
use super::auth::{Identity, Need, bearer};
use super::budget::{BodyCounted, Held as BodyPermit, declared_length};
use super::conn::Peer;
use super::error::ServiceError;

/// The dashboard's session cookie (holds the token; `HttpOnly`,
/// `SameSite=Strict`).
pub const SESSION_COOKIE: &str = "sweep_session";

/// What each REST route asks of its caller. Reads are `Read` and writes
/// `Admin` unless listed, so a route added without thought is closed.
pub fn route_need(method: &Method, path: &str) -> Need {
    let read = matches!(*method, Method::GET | Method::HEAD);
    match (read, path) {
        (_, "/healthz" | "/readyz" | "/login" | "/logout" | "/openapi.json") => Need::Open,
        (true, "/v1/policies/{channel}" | "/v1/keys") => Need::Robot,
        (false, "/v1/policies/{channel}/act") => Need::Robot,
        (
            false,
            "/v1/experiments"
            | "/v1/experiments/{id}/cancel"
            | "/v1/experiments/{id}/retry"
            | "/v1/sweeps"
            | "/submit"
            | "/experiments/{id}/cancel"
            | "/v1/policies/{channel}/pin"
            | "/v1/policies/{channel}/unpin"
            | "/v1/policies/{channel}/rule"
            | "/channels/{channel}/pin"
            | "/channels/{channel}/unpin"
            | "/channels/{channel}/rule",
        ) => Need::Operate,
        (true, "/v1/audit") => Need::Admin,
        (true, _) => Need::Read,
        (false, _) => Need::Admin,
    }
}

/// What each gRPC method asks (by its last path segment).
pub fn method_need(path: &str) -> Need {
    if path.starts_with("/grpc.health.") || path.starts_with("/grpc.reflection.") {
        return Need::Open;
    }
    match path.rsplit('/').next().unwrap_or_default() {
        "GetPolicy" | "WatchPolicy" | "Act" | "ActBatch" | "ActStream" | "ListKeys" => Need::Robot,
        "CreateExperiment" | "CreateSweep" | "CancelExperiment" | "RetryExperiment" | "PinPolicy" | "UnpinPolicy"
        | "SetPublishRule" => Need::Operate,
        "ListAudit" => Need::Admin,
        "GetExperiment" | "ListExperiments" | "WatchExperiment" | "GetLearningCurve" | "GetEvaluation" | "GetSweep"
        | "GetChannel" => Need::Read,
        _ => Need::Admin,
    }
}

/// Methods that change nothing.
fn read_only(method: &Method) -> bool {
    matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS)
}

fn host_of(authority: &str) -> &str {
    let authority = authority.trim();
    if let Some(rest) = authority.strip_prefix('[') {
        return rest.split(']').next().unwrap_or_default();
    }
    authority
        .rsplit_once(':')
        .map_or(authority, |(h, port)| if port.chars().all(|c| c.is_ascii_digit()) { h } else { authority })
}

fn allowed(app: &App, host: &str) -> bool {
    match &app.net.allowed_hosts {
        None => true,
        Some(list) => list.iter().any(|h| h.eq_ignore_ascii_case(host)),
    }
}

/// `Host` and `Origin` must name an allowed host; a non-empty body sent to
/// a JSON endpoint must be `application/json` (a cross-site page can send
/// `text/plain` without asking, never `application/json`).
pub async fn browser_guard(State(app): State<Arc<App>>, request: Request, next: Next) -> Response {
    let path = request.uri().path();
    if path == "/healthz" || path == "/readyz" {
        return next.run(request).await;
    }
    let host = request
        .headers()
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .or(request.uri().authority().map(|a| a.as_str()));
    if let Some(host) = host
        && !allowed(&app, host_of(host))
    {
        return ServiceError::PermissionDenied(format!(
            "host {:?} is not served here (--allowed-hosts)",
            super::error::short(host_of(host))
        ))
        .into_response();
    }
    // A browser names the page's origin; it must be this very server (same
    // host and port as the request went to), not merely an allowed host.
    if let Some(origin) = request.headers().get(header::ORIGIN) {
        let origin_authority =
            origin.to_str().ok().and_then(|o| o.split_once("://")).map(|(_, rest)| rest.trim_end_matches('/'));
        let same = match (origin_authority, host) {
            (Some(o), Some(h)) => o.eq_ignore_ascii_case(h.trim()) && allowed(&app, host_of(o)),
            _ => false,
        };
        if !same {
            return ServiceError::PermissionDenied(format!(
                "requests from origin {:?} are refused: only pages of this server may call it",
                super::error::short(origin.to_str().unwrap_or("(not text)"))
            ))
            .into_response();
        }
    }
    if path.starts_with("/v1/") && !matches!(*request.method(), Method::GET | Method::HEAD | Method::OPTIONS) {
        let content_type = request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
        let is_json = content_type.split(';').next().is_some_and(|t| t.trim().eq_ignore_ascii_case("application/json"));
        let has_body =
            request.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).is_none_or(|n| n.trim() != "0");
        if !is_json && (has_body || !content_type.is_empty()) {
            return ServiceError::UnsupportedMediaType(format!(
                "this endpoint takes Content-Type: application/json (got {:?}; with curl use --json)",
                super::error::short(content_type)
            ))
            .into_response();
        }
    }
    next.run(request).await
}

fn session_cookie(headers: &HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == SESSION_COOKIE)
        .map(|(_, v)| v)
        .filter(|v| !v.is_empty())
}

fn bearer_header(headers: &HeaderMap) -> Option<&str> {
    headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(bearer)
}

fn is_form(headers: &HeaderMap) -> bool {
    headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).is_some_and(|t| {
        let t = t.split(';').next().unwrap_or("").trim();
        t.eq_ignore_ascii_case("application/x-www-form-urlencoded") || t.eq_ignore_ascii_case("multipart/form-data")
    })
}

/// Authentication, role, CSRF and rate limits of one REST route (runs after
/// routing, so it knows the route's pattern and parameters).
pub async fn auth_guard(State(app): State<Arc<App>>, request: Request, next: Next) -> Response {
    match check(&app, request).await {
        // A form's body, read for its CSRF token, stays counted in the body
        // budget until the handler is done.
        Ok((request, _held)) => next.run(request).await,
        Err(Refusal::Login(path)) => Redirect::to(&format!("/login?next={}", encode(&path))).into_response(),
        Err(Refusal::Error(e)) => e.into_response(),
    }
}

enum Refusal {
    /// A dashboard page asked for without credentials: the login page.
    Login(String),
    Error(ServiceError),
}

impl From<ServiceError> for Refusal {
    fn from(e: ServiceError) -> Self {
        Refusal::Error(e)
    }
}

async fn check(app: &App, mut request: Request) -> Result<(Request, Option<BodyPermit>), Refusal> {
    let path = request.extensions().get::<MatchedPath>().map(|m| m.as_str().to_string()).unwrap_or_default();
    let method = request.method().clone();
    let need = route_need(&method, &path);
    if need == Need::Open {
        return Ok((request, None));
    }
    let peer = request.extensions().get::<Peer>().cloned();
    let headers = request.headers();
    let (secret, by_cookie) = match (bearer_header(headers), session_cookie(headers)) {
        (Some(b), _) => (Some(b.to_string()), false),
        (None, Some(c)) => (Some(c.to_string()), true),
        (None, None) => (None, false),
    };
    let page = method == Method::GET && !path.starts_with("/v1/") && path != "/metrics";
    let identity = match app.authenticate(secret.as_deref(), peer.as_ref()).await {
        Ok(identity) => identity,
        Err(ServiceError::Unauthenticated(_)) if page => {
            return Err(Refusal::Login(request.uri().path_and_query().map_or("/", |p| p.as_str()).to_string()));
        }
        Err(e) => return Err(e.into()),
    };
    identity.require(need)?;
    let params = request
        .extract_parts::<RawPathParams>()
        .await
        .map_err(|_| ServiceError::invalid("", "the path must be UTF-8"))?;
    if let Some((_, channel)) = params.iter().find(|(k, _)| *k == "channel") {
        // Act reads what the channel serves, over REST as over gRPC.
        if method == Method::GET || path == "/v1/policies/{channel}/act" {
            identity.require_channel(channel)?;
        } else {
            identity.require_channel_change(channel)?;
        }
    }
    let mut held = None;
    // A form post is what a cross-site page can make a browser send with
    // the user's cookie: it must carry the token of a page of ours.
    if method == Method::POST && (by_cookie || !path.starts_with("/v1/") || is_form(request.headers())) {
        let (mut parts, body) = request.into_parts();
        let caller = super::access::caller(Some(&identity), peer.as_ref().map(|p| p.addr.ip()));
        let declared = declared_length(&parts.headers);
        let timeout = app.net.limits.body_timeout;
        let (bytes, permit) = app.bodies.read(body, MAX_BODY_BYTES, timeout, Some(caller), declared).await?;
        held = permit;
        parts.extensions.insert(BodyCounted);
        let sent = parts.headers.get("x-csrf-token").and_then(|v| v.to_str().ok()).map(str::to_string).or_else(|| {
            std::str::from_utf8(&bytes)
                .ok()
                .and_then(|b| b.split('&').find_map(|kv| kv.strip_prefix("csrf=")).map(str::to_string))
        });
        let expected = app.access.csrf_token(&identity);
        if !sent.is_some_and(|s| constant_time_eq(s.as_bytes(), expected.as_bytes())) {
            return Err(ServiceError::PermissionDenied(
                "this form lacks its CSRF token; reload the page and submit it again".into(),
            )
            .into());
        }
        request = Request::from_parts(parts, Body::from(bytes));
    }
    // Every write is a durable transaction through the store's writer:
    // submissions and the rest (cancel, pin, rules, forms) share one rate.
    let metered = match (read_only(&method), path.as_str()) {
        (false, "/v1/policies/{channel}/act") => Some(super::access::Metered::Act),
        (false, _) => Some(super::access::Metered::Write),
        (true, _) => None,
    };
    if let Some(what) = metered {
        app.access.meter(&identity, peer.map(|p| p.addr.ip()), what, 1.0)?;
    }
    request.extensions_mut().insert(identity);
    Ok((request, held))
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Percent-encodes a path for a query parameter.
fn encode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'a'..=b'z' | b'A'..=b'Z' | b'0'..=b'9' | b'/' | b'-' | b'_' | b'.' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// Authentication, role and rate limits of one gRPC call.
pub async fn grpc_guard(State(app): State<Arc<App>>, mut request: Request, next: Next) -> Response {
    let path = request.uri().path().to_string();
    let need = method_need(&path);
    let peer = request.extensions().get::<Peer>().cloned();
    if need == Need::Open {
        // Health and reflection: a budget of their own, per address, so
        // that no one without a token can fill the callers' budget.
        let caller = super::access::caller(None, peer.as_ref().map(|p| p.addr.ip()));
        let request = request.map(|body| app.open_bodies.grpc_body(body, MAX_OPEN_BODY_BYTES + 5, caller));
        return next.run(request).await;
    }
    let secret = bearer_header(request.headers()).map(str::to_string);
    // gRPC clients send neither an Origin nor another content type; a
    // browser's cross-site request would.
    let content_type = request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
    if request.headers().contains_key(header::ORIGIN) || !content_type.starts_with("application/grpc") {
        let e = ServiceError::PermissionDenied("gRPC calls from browsers are refused".into());
        return tonic::Status::from(e).into_http::<Body>().into_response();
    }
    let result = async {
        let identity = app.authenticate(secret.as_deref(), peer.as_ref()).await?;
        identity.require(need)?;
        let metered = match path.rsplit('/').next().unwrap_or_default() {
            "Act" | "ActBatch" | "ActStream" => Some(super::access::Metered::Act),
            "CreateExperiment" | "CreateSweep" | "CancelExperiment" | "RetryExperiment" | "PinPolicy"
            | "UnpinPolicy" | "SetPublishRule" => Some(super::access::Metered::Write),
            _ => None,
        };
        if let Some(what) = metered {
            app.access.meter(&identity, peer.as_ref().map(|p| p.addr.ip()), what, 1.0)?;
        }
        Ok::<Identity, ServiceError>(identity)
    }
    .await;
    match result {
        Ok(identity) => {
            // Its messages count in the body budget, for this caller.
            let caller = super::access::caller(Some(&identity), peer.as_ref().map(|p| p.addr.ip()));
            request.extensions_mut().insert(identity);
            let request = request.map(|body| app.bodies.grpc_body(body, MAX_BODY_BYTES + 5, caller));
            next.run(request).await
        }
        Err(e) => tonic::Status::from(e).into_http::<Body>().into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_with_and_without_ports() {
        assert_eq!(host_of("example.org:8080"), "example.org");
        assert_eq!(host_of("127.0.0.1"), "127.0.0.1");
        assert_eq!(host_of("[::1]:8080"), "::1");
        assert_eq!(host_of("[::1]"), "::1");
    }

    #[test]
    fn unlisted_routes_are_closed() {
        assert_eq!(route_need(&Method::POST, "/v1/something-new"), Need::Admin);
        assert_eq!(route_need(&Method::GET, "/v1/experiments"), Need::Read);
        assert_eq!(route_need(&Method::POST, "/v1/experiments"), Need::Operate);
        assert_eq!(route_need(&Method::POST, "/v1/policies/{channel}/act"), Need::Robot);
        assert_eq!(method_need("/sweep.v1.PolicyService/Act"), Need::Robot);
        assert_eq!(method_need("/sweep.v1.ExperimentService/Unknown"), Need::Admin);
        assert_eq!(method_need("/grpc.health.v1.Health/Check"), Need::Open);
    }
}
