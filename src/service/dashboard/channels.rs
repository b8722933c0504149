//! `/channels`: every policy channel with its rule and the versions it has,
//! is pinned to and serves, forms to pin, unpin and change the rule (plain
//! HTML forms, so they work without JavaScript), and the recent audit trail.

use std::collections::HashMap;
use std::fmt::Write;
use std::sync::Arc;

use axum::extract::{Path, State as AxState};
use axum::http::StatusCode;
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::{Extension, Form};

use super::{Live, escape, page};
use crate::service::app::App;
use crate::service::auth::{Identity, Role};
use crate::service::error::{Result, ServiceError};

fn version_cell(v: Option<i64>) -> String {
    v.map_or("–".into(), |v| v.to_string())
}

async fn render(app: &App, identity: &Identity, error: Option<&str>) -> Result<Html<String>> {
    let csrf = super::csrf_field(app, identity);
    let channels = app.channels().await?;
    let mut b = String::from("<h1>Policy channels</h1>");
    if let Some(e) = error {
        let _ = write!(b, "<p class=error id=error>{}</p>", escape(e));
    }
    b.push_str(
        "<p>A channel serves its pinned version if it has one, else its current (promoted) version. \
         Rule <code>always</code> promotes every new version; <code>if_better</code> only one whose \
         evaluated mean steps beat the current version's on the same map and team size.</p>\
         <table id=channels><tr><th class=l>channel</th><th class=l>rule</th><th>current</th><th>pinned</th>\
         <th>newest</th><th>serving</th><th class=l>pin</th><th class=l>rule</th></tr>",
    );
    for c in &channels {
        let name = escape(&c.channel);
        let unpin = if c.pinned_version.is_some() {
            format!(
                "<form method=post action=\"/channels/{name}/unpin\" style=display:inline>{csrf}<button class=unpin>unpin</button></form>"
            )
        } else {
            String::new()
        };
        let options: String = ["always", "if_better"]
            .iter()
            .map(|r| {
                let selected = if *r == c.rule.as_str() { " selected" } else { "" };
                format!("<option{selected}>{r}</option>")
            })
            .collect();
        let _ = write!(
            b,
            "<tr id=\"channel-{name}\"><td class=l><code>{name}</code></td><td class=\"l rule\">{rule}</td>\
             <td class=current>{current}</td><td class=pinned>{pinned}</td><td>{newest}</td><td class=serving>{serving}</td>\
             <td class=l><form method=post action=\"/channels/{name}/pin\" style=display:inline>{csrf}\
             <input name=version type=number min=1 max=\"{max}\" required style=width:5em> <button class=pin>pin</button></form> {unpin}</td>\
             <td class=l><form method=post action=\"/channels/{name}/rule\" style=display:inline>{csrf}<select name=rule>{options}</select> \
             <button class=set-rule>set</button></form></td></tr>",
            rule = c.rule.as_str(),
            current = version_cell(c.current_version),
            pinned = version_cell(c.pinned_version),
            newest = version_cell(c.newest_version),
            serving = version_cell(c.serving_version),
            max = c.newest_version.unwrap_or(1),
        );
    }
    b.push_str("</table>");
    if channels.is_empty() {
        b.push_str("<p>(no channel yet: one appears when an experiment publishes its policy)</p>");
    }
    if identity.role != Role::Admin {
        return Ok(page("channels", Live::No, &b));
    }
    let (audit, _) = app.audit("", 50, "").await?;
    b.push_str(
        "<h2>Audit trail</h2><table id=audit><tr><th class=l>when</th><th class=l>who</th><th class=l>what</th>\
         <th class=l>channel</th><th class=l>details</th></tr>",
    );
    for a in &audit {
        let _ = write!(
            b,
            "<tr><td class=l>{}</td><td class=l>{}</td><td class=l>{}</td><td class=l>{}</td>\
             <td class=l style=\"max-width:50em;overflow-wrap:anywhere\"><code>{}</code></td></tr>",
            escape(&a.at.get(..19).unwrap_or(&a.at).replace('T', " ")),
            escape(&a.actor),
            escape(&a.action),
            escape(a.channel.as_deref().unwrap_or("")),
            escape(&a.details.to_string()),
        );
    }
    b.push_str("</table>");
    Ok(page("channels", Live::No, &b))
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
