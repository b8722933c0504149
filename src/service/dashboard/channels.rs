//! `/channels`: every policy channel with its rule and the versions it has,
//! is pinned to and serves, forms to pin, unpin and change the rule (plain
//! HTML forms, so they work without JavaScript), and the recent audit trail.

use std::collections::HashMap;
use std::sync::Arc;

use axum::extract::{Path, State as AxState};
use axum::http::StatusCode;
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::{Extension, Form};
use maud::{Markup, html};

use super::{Live, page};
use crate::service::app::App;
use crate::service::auth::{Identity, Role};
use crate::service::error::{Result, ServiceError};
use crate::service::store::ChannelRow;

fn version_cell(v: Option<i64>) -> String {
    v.map_or("–".into(), |v| v.to_string())
}

/// One channel's row: its versions and the forms that change it.
fn channel_row(c: &ChannelRow, csrf: &Markup) -> Markup {
    let name = &c.channel;
    html! {
        tr id={ "channel-" (name) } {
            td.l { code { (name) } }
            td.l.rule { (c.rule.as_str()) }
            td.current { (version_cell(c.current_version)) }
            td.pinned { (version_cell(c.pinned_version)) }
            td { (version_cell(c.newest_version)) }
            td.serving { (version_cell(c.serving_version)) }
            td.l {
                form method="post" action={ "/channels/" (name) "/pin" } style="display:inline" {
                    (csrf)
                    input name="version" type="number" min="1" max=(c.newest_version.unwrap_or(1)) required
                        style="width:5em";
                    " "
                    button.pin { "pin" }
                }
                " "
                @if c.pinned_version.is_some() {
                    form method="post" action={ "/channels/" (name) "/unpin" } style="display:inline" {
                        (csrf)
                        button.unpin { "unpin" }
                    }
                }
            }
            td.l {
                form method="post" action={ "/channels/" (name) "/rule" } style="display:inline" {
                    (csrf)
                    select name="rule" {
                        @for r in ["always", "if_better"] {
                            option selected[r == c.rule.as_str()] { (r) }
                        }
                    }
                    " "
                    button.set-rule { "set" }
                }
            }
        }
    }
}

async fn render(app: &App, identity: &Identity, error: Option<&str>) -> Result<Html<String>> {
    let csrf = super::csrf_field(app, identity);
    let channels = app.channels().await?;
    // The audit trail is for admins only.
    let audit = if identity.role == Role::Admin { Some(app.audit("", 50, "").await?.0) } else { None };
    let body = html! {
        h1 { "Policy channels" }
        @if let Some(e) = error { p.error #error { (e) } }
        p {
            "A channel serves its pinned version if it has one, else its current (promoted) version. Rule "
            code { "always" } " promotes every new version; " code { "if_better" }
            " only one whose evaluated mean steps beat the current version's on the same map and team size."
        }
        table #channels {
            tr {
                th.l { "channel" }
                th.l { "rule" }
                th { "current" }
                th { "pinned" }
                th { "newest" }
                th { "serving" }
                th.l { "pin" }
                th.l { "rule" }
            }
            @for c in &channels { (channel_row(c, &csrf)) }
        }
        @if channels.is_empty() {
            p { "(no channel yet: one appears when an experiment publishes its policy)" }
        }
        @if let Some(audit) = &audit {
            h2 { "Audit trail" }
            table #audit {
                tr {
                    th.l { "when" }
                    th.l { "who" }
                    th.l { "what" }
                    th.l { "channel" }
                    th.l { "details" }
                }
                @for a in audit {
                    tr {
                        td.l { (a.at.get(..19).unwrap_or(&a.at).replace('T', " ")) }
                        td.l { (a.actor) }
                        td.l { (a.action) }
                        td.l { (a.channel.as_deref().unwrap_or("")) }
                        td.l style="max-width:50em;overflow-wrap:anywhere" { code { (a.details) } }
                    }
                }
            }
        }
    };
    Ok(page("channels", Live::No, body))
}

/// `GET /channels`.
#[utoipa::path(get, path = "/channels", tag = "dashboard", operation_id = "page_channels", responses((status = 200, description = "An HTML page", content_type = "text/html", body = String)))]
pub async fn channels(
    AxState(app): AxState<Arc<App>>,
    Extension(identity): Extension<Identity>,
) -> Result<Html<String>> {
    render(&app, &identity, None).await
}

/// After a form: back to the page, or the page again with the error (400).
async fn after(app: &App, identity: &Identity, result: Result<()>) -> Response {
    match result {
        Ok(()) => Redirect::to("/channels").into_response(),
        Err(e @ (ServiceError::InvalidArgument { .. } | ServiceError::NotFound { .. })) => {
            match render(app, identity, Some(&e.to_string())).await {
                Ok(html) => (StatusCode::BAD_REQUEST, html).into_response(),
                Err(e) => e.into_response(),
            }
        }
        Err(e) => e.into_response(),
    }
}

/// `POST /channels/{channel}/pin` (form field `version`).
#[utoipa::path(post, path = "/channels/{channel}/pin", tag = "dashboard", operation_id = "form_pin", params(("channel" = String, Path)), request_body(content = inline(Object), content_type = "application/x-www-form-urlencoded", description = "The form's fields, with `csrf`"), responses((status = 303, description = "Back to the page, with the outcome")))]
pub async fn pin(
    AxState(app): AxState<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
    Form(form): Form<HashMap<String, String>>,
) -> Response {
    let text = form.get("version").map_or("", String::as_str).trim();
    let result = match text.parse::<i64>() {
        Ok(v) => app.pin(&identity.actor(), &channel, v).await.map(|_| ()),
        Err(_) => Err(ServiceError::invalid(
            "version",
            format!("version: must be a published version number, 1 or more (got {text:?})"),
        )),
    };
    after(&app, &identity, result).await
}

/// `POST /channels/{channel}/unpin`.
#[utoipa::path(post, path = "/channels/{channel}/unpin", tag = "dashboard", operation_id = "form_unpin", params(("channel" = String, Path)), request_body(content = inline(Object), content_type = "application/x-www-form-urlencoded", description = "The form's fields, with `csrf`"), responses((status = 303, description = "Back to the page, with the outcome")))]
pub async fn unpin(
    AxState(app): AxState<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
) -> Response {
    let result = app.unpin(&identity.actor(), &channel).await.map(|_| ());
    after(&app, &identity, result).await
}

/// `POST /channels/{channel}/rule` (form field `rule`).
#[utoipa::path(post, path = "/channels/{channel}/rule", tag = "dashboard", operation_id = "form_set_rule", params(("channel" = String, Path)), request_body(content = inline(Object), content_type = "application/x-www-form-urlencoded", description = "The form's fields, with `csrf`"), responses((status = 303, description = "Back to the page, with the outcome")))]
pub async fn set_rule(
    AxState(app): AxState<Arc<App>>,
    Extension(identity): Extension<Identity>,
    Path(channel): Path<String>,
    Form(form): Form<HashMap<String, String>>,
) -> Response {
    let rule = form.get("rule").map_or("", String::as_str);
    let result = app.set_rule(&identity.actor(), &channel, rule).await.map(|_| ());
    after(&app, &identity, result).await
}
