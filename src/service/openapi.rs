//! The OpenAPI document, generated: every route registers itself with its
//! handler's `#[utoipa::path]` (see `super::http::router`), so a route cannot
//! be served without being documented. What every operation shares — who
//! may call it (from the guard's own table, `super::guard::route_need`) and
//! the error responses the guard, the body reader and the store can give —
//! is added here, in one place.

use axum::http::Method;
use utoipa::OpenApi;
use utoipa::openapi::path::{Operation, PathItem};
use utoipa::openapi::response::{Response, ResponseBuilder};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme};
use utoipa::openapi::{ContentBuilder, Ref, RefOr};

use super::auth::Need;
use super::guard::route_need;
use super::resources::ErrorBody;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "sweep",
        description = "Training and serving cooperative search policies for robot teams. \
            REST mirrors the gRPC API of proto/sweep.proto; errors are `{\"error\": {code, message, field}}`.",
        license(name = "MIT OR Apache-2.0")
    ),
    tags(
        (name = "experiments", description = "Submit, watch and read experiments and sweeps."),
        (name = "policies", description = "Published policies, Act, channels, keys and the audit trail."),
        (name = "operations", description = "Health, readiness, metrics and this document."),
        (name = "dashboard", description = "The browser dashboard's pages and forms (HTML)."),
    ),
    components(schemas(ErrorBody))
)]
struct Base;

/// The document's skeleton (info, tags, shared schemas); the router adds
/// the paths.
pub fn base() -> utoipa::openapi::OpenApi {
    Base::openapi()
}

fn error(description: &str) -> RefOr<Response> {
    RefOr::T(
        ResponseBuilder::new()
            .description(description)
            .content("application/json", ContentBuilder::new().schema(Some(Ref::from_schema_name("ErrorBody"))).build())
            .build(),
    )
}

fn methods(item: &mut PathItem) -> impl Iterator<Item = (Method, &mut Operation)> {
    [
        (Method::GET, item.get.as_mut()),
        (Method::PUT, item.put.as_mut()),
        (Method::POST, item.post.as_mut()),
        (Method::DELETE, item.delete.as_mut()),
        (Method::PATCH, item.patch.as_mut()),
    ]
    .into_iter()
    .filter_map(|(m, op)| op.map(|op| (m, op)))
}

fn role(need: Need) -> &'static str {
    match need {
        Need::Open => "none (open)",
        Need::Robot => "robot, viewer, operator or admin",
        Need::Read => "viewer, operator or admin",
        Need::Operate => "operator or admin",
        Need::Admin => "admin",
    }
}

/// Adds security, the role each operation needs and the error responses it
/// can give, without replacing what a handler documented itself.
pub fn finish(mut doc: utoipa::openapi::OpenApi) -> utoipa::openapi::OpenApi {
    let components = doc.components.get_or_insert_with(Default::default);
    components.add_security_scheme(
        "bearer",
        SecurityScheme::Http(
            HttpBuilder::new()
                .scheme(HttpAuthScheme::Bearer)
                .description(Some("A token from `sweep token create`, or the dashboard's session cookie."))
                .build(),
        ),
    );
    for (path, item) in doc.paths.paths.iter_mut() {
        let has_path_params = path.contains('{');
        for (method, op) in methods(item) {
            let need = route_need(&method, path);
            let writes = method != Method::GET;
            let has_query = op
                .parameters
                .iter()
                .flatten()
                .any(|p| matches!(p.parameter_in, utoipa::openapi::path::ParameterIn::Query));
            let mut add = |code: &str, description: &str| {
                op.responses.responses.entry(code.to_string()).or_insert_with(|| error(description));
            };
            if need != Need::Open {
                add("401", "No valid token (or session); `WWW-Authenticate: Bearer`.");
                add(
                    "403",
                    "The token's role or channels do not allow this, a cross-origin request, or a bad CSRF field.",
                );
                add("429", "Too many requests from this client; `Retry-After` says when to try again.");
            }
            if writes || has_query || has_path_params {
                add("400", "Bad input: the message names the field, the value and the rule.");
            }
            if has_path_params {
                add("404", "No such resource.");
            }
            if writes {
                add("408", "The body did not arrive in time.");
                add("413", "The body is larger than the limit.");
                if path.starts_with("/v1/") {
                    add("415", "A body that is not `Content-Type: application/json`.");
                }
            }
            add("503", "Shutting down, or the database refused a write; `Retry-After` when it may pass.");
            if need == Need::Open {
                op.security = Some(vec![SecurityRequirement::default()]);
            } else {
                op.security = Some(vec![SecurityRequirement::new("bearer", Vec::<String>::new())]);
            }
            let who = format!("Role: {}.", role(need));
            op.description = Some(match op.description.take() {
                Some(d) if !d.is_empty() => format!("{d}\n\n{who}"),
                _ => who,
            });
        }
    }
    doc
}

/// The document as JSON, with unsigned integers stated exactly: utoipa
/// (with `non_strict_integers`) writes `u-int32`; the document says
/// `uint32` with its maximum, so a client knows every value the server takes.
pub fn to_json(doc: &utoipa::openapi::OpenApi) -> serde_json::Value {
    fn walk(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(obj) => {
                let bits = obj.get("format").and_then(|f| f.as_str()).and_then(|f| f.strip_prefix("u-int"));
                if let Some(bits) = bits.and_then(|b| b.parse::<u32>().ok()) {
                    obj.insert("format".into(), format!("uint{bits}").into());
                    let max = if bits >= 64 { u64::MAX } else { (1u64 << bits) - 1 };
                    obj.insert("maximum".into(), max.into());
                }
                obj.values_mut().for_each(walk);
            }
            serde_json::Value::Array(items) => items.iter_mut().for_each(walk),
            _ => {}
        }
    }
    let mut value = serde_json::to_value(doc).unwrap_or_default();
    walk(&mut value);
    value
}

/// The JSON Schema (2020-12) of a spec file: an experiment submission or a
/// sweep, from the same types as the OpenAPI document (their schemas and
/// every schema they refer to under `$defs`).
pub fn spec_json_schema(doc: &serde_json::Value) -> serde_json::Value {
    const PREFIX: &str = "#/components/schemas/";
    fn refs(v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::Object(obj) => {
                if let Some(name) = obj.get("$ref").and_then(|r| r.as_str()).and_then(|r| r.strip_prefix(PREFIX)) {
                    out.push(name.to_string());
                }
                obj.values().for_each(|v| refs(v, out));
            }
            serde_json::Value::Array(items) => items.iter().for_each(|v| refs(v, out)),
            _ => {}
        }
    }
    let all = &doc["components"]["schemas"];
    let mut defs = serde_json::Map::new();
    let mut todo = vec!["Submission".to_string(), "SweepSubmission".to_string()];
    while let Some(name) = todo.pop() {
        if defs.contains_key(&name) {
            continue;
        }
        let schema = all[&name].clone();
        refs(&schema, &mut todo);
        defs.insert(name, schema);
    }
    let out = serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://sweep.invalid/schema/experiment-spec.schema.json",
        "title": "sweep experiment spec",
        "description": "An experiment (POST /v1/experiments) or, with a `sweep` field, a sweep (POST /v1/sweeps).",
        "anyOf": [{"$ref": "#/$defs/Submission"}, {"$ref": "#/$defs/SweepSubmission"}],
        "$defs": defs,
    });
    let text = out.to_string().replace(PREFIX, "#/$defs/");
    serde_json::from_str(&text).unwrap_or(out)
}
