//! REST routes of channel administration (rules, pins, the audit trail) and
//! the signing keys.

use std::collections::HashMap;
use std::sync::Arc;

use axum::{Extension, Json};

use crate::service::auth::Identity;
use axum::extract::{Path, Query, Request, State};
use serde_json::{Map, Value, json};

use super::{body_text, number, param};
use crate::service::app::App;
use crate::service::error::{Result, ServiceError};

fn to_json(v: impl serde::Serialize) -> Result<Json<Value>> {
    Ok(Json(serde_json::to_value(v).map_err(|e| ServiceError::Internal(e.into()))?))
}

/// The body as a JSON object with exactly the fields `allowed`.
async fn object(req: Request, allowed: &[&str], example: &str) -> Result<Map<String, Value>> {
    let text = body_text(req.into_body()).await?;
    let doc: Value = serde_json::from_str(&text)
        .map_err(|e| ServiceError::invalid("", format!("the body is not valid JSON: {e} (expected {example})")))?;
    let Value::Object(obj) = doc else {
        return Err(ServiceError::invalid("", format!("the body must be a JSON object such as {example}")));
    };
    if let Some(unknown) = obj.keys().find(|k| !allowed.contains(&k.as_str())) {
        return Err(ServiceError::invalid(
            unknown.clone(),
            format!("{unknown}: unknown field, expected {}", allowed.join(", ")),
        ));
    }
    Ok(obj)
}

/// `GET /v1/keys`.
pub async fn keys(State(app): State<Arc<App>>) -> Result<Json<Value>> {
    Ok(Json(json!({ "keys": app.keys().await? })))
}

/// `GET /v1/channels`.
pub async fn channels(State(app): State<Arc<App>>) -> Result<Json<Value>> {
    Ok(Json(json!({ "channels": app.store.channels().await? })))
}

/// `GET /v1/channels/{channel}`.
pub async fn channel(State(app): State<Arc<App>>, Path(channel): Path<String>) -> Result<Json<Value>> {
    to_json(app.channel_info(&channel).await?)
}

/// `PUT /v1/policies/{channel}/rule` with `{"rule": "always" | "if_better"}`.
pub async fn set_rule(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
    req: Request,
) -> Result<Json<Value>> {
    let body = object(req, &["rule"], r#"{"rule": "if_better"}"#).await?;
    let rule = match body.get("rule") {
        Some(Value::String(s)) => s.clone(),
        Some(other) => {
            return Err(ServiceError::invalid(
                "rule",
                format!("rule: must be \"always\" or \"if_better\" (got {other})"),
            ));
        }
        None => return Err(ServiceError::invalid("rule", "rule: is required: \"always\" or \"if_better\"")),
    };
    to_json(app.set_rule(&identity.actor(), &channel, &rule).await?)
}

/// `POST /v1/policies/{channel}/pin` with `{"version": N}`.
pub async fn pin(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
    req: Request,
) -> Result<Json<Value>> {
    let body = object(req, &["version"], r#"{"version": 3}"#).await?;
    let version = match body.get("version") {
        Some(Value::Number(n)) if n.as_i64().is_some() => n.as_i64().unwrap_or(0),
        Some(other) => {
            return Err(ServiceError::invalid(
                "version",
                format!("version: must be a published version number, 1 or more (got {other})"),
            ));
        }
        None => return Err(ServiceError::invalid("version", "version: is required, e.g. {\"version\": 3}")),
    };
    to_json(app.pin(&identity.actor(), &channel, version).await?)
}

/// `POST /v1/policies/{channel}/unpin`.
pub async fn unpin(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
) -> Result<Json<Value>> {
    to_json(app.unpin(&identity.actor(), &channel).await?)
}

/// `GET /v1/audit?channel=&page_size=&page_token=`.
pub async fn audit(State(app): State<Arc<App>>, Query(q): Query<HashMap<String, String>>) -> Result<Json<Value>> {
    let (rows, next) = app.audit(param(&q, "channel"), number(&q, "page_size")?, param(&q, "page_token")).await?;
    Ok(Json(json!({ "entries": rows, "next_page_token": next })))
}
