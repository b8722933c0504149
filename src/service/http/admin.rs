//! REST routes of channel administration (rules, pins, the audit trail) and
//! the signing keys.

use std::sync::Arc;

use axum::extract::{Path, Request, State};
use axum::{Extension, Json};
use serde::Deserialize;
use utoipa::IntoParams;

use super::{Params, typed_body};
use crate::service::app::App;
use crate::service::auth::Identity;
use crate::service::error::Result;
use crate::service::resources::{AuditPage, ChannelList, KeyList, PinBody, RuleBody};
use crate::service::store::ChannelRow;

/// The signing keys' public halves (to verify a policy's signature).
#[utoipa::path(get, path = "/v1/keys", tag = "policies", operation_id = "list_keys",
    responses((status = 200, body = KeyList)))]
pub async fn keys(State(app): State<Arc<App>>) -> Result<Json<KeyList>> {
    Ok(Json(KeyList { keys: app.keys().await? }))
}

/// Every policy channel.
#[utoipa::path(get, path = "/v1/channels", tag = "policies", operation_id = "list_channels",
    responses((status = 200, body = ChannelList)))]
pub async fn channels(State(app): State<Arc<App>>) -> Result<Json<ChannelList>> {
    Ok(Json(ChannelList { channels: app.channels().await? }))
}

/// One channel: its rule, pin and the version it serves.
#[utoipa::path(get, path = "/v1/channels/{channel}", tag = "policies", operation_id = "get_channel",
    params(("channel" = String, Path)), responses((status = 200, body = ChannelRow)))]
pub async fn channel(State(app): State<Arc<App>>, Path(channel): Path<String>) -> Result<Json<ChannelRow>> {
    Ok(Json(app.channel_info(&channel).await?))
}

/// Sets how the channel takes new versions.
#[utoipa::path(put, path = "/v1/policies/{channel}/rule", tag = "policies", operation_id = "set_publish_rule",
    params(("channel" = String, Path)), request_body = RuleBody, responses((status = 200, body = ChannelRow)))]
pub async fn set_rule(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
    req: Request,
) -> Result<Json<ChannelRow>> {
    let body: RuleBody = typed_body(req).await?;
    Ok(Json(app.set_rule(&identity.actor(), &channel, &body.rule).await?))
}

/// Pins the channel to one of its versions (robots get it until unpinned).
#[utoipa::path(post, path = "/v1/policies/{channel}/pin", tag = "policies", operation_id = "pin_policy",
    params(("channel" = String, Path)), request_body = PinBody, responses((status = 200, body = ChannelRow)))]
pub async fn pin(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
    req: Request,
) -> Result<Json<ChannelRow>> {
    let body: PinBody = typed_body(req).await?;
    Ok(Json(app.pin(&identity.actor(), &channel, body.version).await?))
}

/// Removes the pin: the channel serves its current version again.
#[utoipa::path(post, path = "/v1/policies/{channel}/unpin", tag = "policies", operation_id = "unpin_policy",
    params(("channel" = String, Path)), responses((status = 200, body = ChannelRow)))]
pub async fn unpin(
    State(app): State<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
) -> Result<Json<ChannelRow>> {
    Ok(Json(app.unpin(&identity.actor(), &channel).await?))
}

#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct AuditQuery {
    /// Only this channel's entries.
    channel: Option<String>,
    /// Rows per page: 0 or absent = 100; above 1000 counts as 1000.
    page_size: Option<u32>,
    /// `next_page_token` of the previous page.
    page_token: Option<String>,
}

/// Who changed what, newest first.
#[utoipa::path(get, path = "/v1/audit", tag = "policies", operation_id = "list_audit",
    params(AuditQuery), responses((status = 200, body = AuditPage)))]
pub async fn audit(State(app): State<Arc<App>>, Params(q): Params<AuditQuery>) -> Result<Json<AuditPage>> {
    let (entries, next_page_token) = app
        .audit(q.channel.as_deref().unwrap_or(""), q.page_size.unwrap_or(0), q.page_token.as_deref().unwrap_or(""))
        .await?;
    Ok(Json(AuditPage { entries, next_page_token }))
}
