//! Signing in to the dashboard: a token typed once becomes an `HttpOnly`,
//! `SameSite=Strict` session cookie (a page of another site can neither
//! read it nor make the browser send it).

use std::collections::HashMap;
use std::sync::Arc;

use axum::extract::{Query, State as AxState};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{Html, IntoResponse, Redirect, Response};
use maud::html;

use super::{Live, page};
use crate::service::app::App;
use crate::service::guard::SESSION_COOKIE;

/// Only paths of this server: `next` must not send the browser elsewhere.
fn safe_next(next: Option<&String>) -> String {
    match next {
        Some(n)
            if n.starts_with('/')
                && !n.starts_with("//")
                && n.chars().all(|c| c.is_ascii_alphanumeric() || "/-._~?=&%+".contains(c)) =>
        {
            n.clone()
        }
        _ => "/".into(),
    }
}

fn login_html(next: &str, error: Option<&str>) -> Html<String> {
    page(
        "sign in",
        Live::No,
        html! {
            h1 { "Sign in" }
            @if let Some(e) = error { p.error #error { (e) } }
            form #login-form method="post" action="/login" {
                p { label { "Token " input type="password" name="token" size="72" autocomplete="off" autofocus; } }
                input type="hidden" name="next" value=(next);
                p { button #login { "sign in" } }
            }
            p { "An admin creates tokens with " code { "sweep token create" } "." }
        },
    )
}

/// `GET /login`.
#[utoipa::path(get, path = "/login", tag = "dashboard", operation_id = "page_login", params(("next" = Option<String>, Query, description = "Where to go once signed in (a path of this server)")), responses((status = 200, description = "An HTML page", content_type = "text/html", body = String)))]
pub async fn login_page(Query(q): Query<HashMap<String, String>>) -> Html<String> {
    login_html(&safe_next(q.get("next")), None)
}

/// `POST /login`: checks the token, sets the session cookie, goes on.
#[utoipa::path(post, path = "/login", tag = "dashboard", operation_id = "form_login", request_body(content = inline(Object), content_type = "application/x-www-form-urlencoded", description = "The form's fields, with `csrf`"), responses((status = 303, description = "Signed in: a session cookie, on to `next`"), (status = 401, description = "The form again", content_type = "text/html", body = String), (status = 429, description = "The form again: this address presented too many unknown tokens", content_type = "text/html", body = String)))]
pub async fn login(
    AxState(app): AxState<Arc<App>>,
    peer: Option<axum::Extension<crate::service::conn::Peer>>,
    axum::Form(form): axum::Form<HashMap<String, String>>,
) -> Response {
    let next = safe_next(form.get("next"));
    let token = form.get("token").map(|t| t.trim()).unwrap_or_default();
    if token.is_empty() || token.contains(|c: char| !c.is_ascii_graphic()) {
        return (StatusCode::UNAUTHORIZED, login_html(&next, Some("enter a token"))).into_response();
    }
    // With the address: guessing tokens here is slowed down as anywhere.
    match app.authenticate(Some(token), peer.as_ref().map(|p| &p.0)).await {
        Ok(_) => {
            let secure = if app.net.tls.is_some() { "; Secure" } else { "" };
            let cookie = format!("{SESSION_COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/{secure}");
            let mut response = Redirect::to(&next).into_response();
            if let Ok(value) = HeaderValue::from_str(&cookie) {
                response.headers_mut().insert(header::SET_COOKIE, value);
            }
            response
        }
        Err(e) => {
            let page = login_html(&next, Some(&e.to_string()));
            match e {
                crate::service::error::ServiceError::ResourceExhausted { retry_after_seconds, .. } => {
                    (StatusCode::TOO_MANY_REQUESTS, [(header::RETRY_AFTER, retry_after_seconds.to_string())], page)
                        .into_response()
                }
                _ => (StatusCode::UNAUTHORIZED, page).into_response(),
            }
        }
    }
}

/// `POST /logout`: forgets the session cookie.
#[utoipa::path(post, path = "/logout", tag = "dashboard", operation_id = "form_logout", responses((status = 303, description = "Signed out, to the login page")))]
pub async fn logout() -> Response {
    let mut response = Redirect::to("/login").into_response();
    let cookie = format!("{SESSION_COOKIE}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0");
    if let Ok(value) = HeaderValue::from_str(&cookie) {
        response.headers_mut().insert(header::SET_COOKIE, value);
    }
    response
}
