//! The results dashboard: server-rendered pages that read without
//! JavaScript (tables, SVG curves; a `<noscript>` refresh while anything
//! runs) and update in place with it (SSE, fetch). Every user-supplied text
//! is escaped. No asset or request leaves the sweep server.

mod channels;
mod compare;
mod curve;
mod experiment;
mod login;
mod replay;
mod submit;

pub use channels::{channels, pin, set_rule, unpin};
pub use compare::{compare, sweep};
pub use experiment::{cancel, curve_fragment, experiment};
pub use login::{login, login_page, logout};
pub use replay::replay;
pub use submit::{submit, submit_form};

use std::fmt::Write;
use std::sync::Arc;

use axum::extract::{Query, State as AxState};
use axum::response::Html;
use serde_json::Value;

use super::app::App;
use super::error::Result;
use super::store::State;

/// The dashboard's routes (and the replay's JSON, which its page plays),
/// each with its handler's documentation.
pub fn routes() -> utoipa_axum::router::OpenApiRouter<Arc<App>> {
    use utoipa_axum::routes;
    utoipa_axum::router::OpenApiRouter::new()
        .routes(routes!(list))
        .routes(routes!(experiment::experiment))
        .routes(routes!(experiment::curve_fragment))
        .routes(routes!(experiment::cancel))
        .routes(routes!(compare::compare))
        .routes(routes!(compare::sweep))
        .routes(routes!(channels::channels))
        .routes(routes!(channels::pin))
        .routes(routes!(channels::unpin))
        .routes(routes!(channels::set_rule))
        .routes(routes!(submit::submit_form, submit::submit))
        .routes(routes!(login::login_page, login::login))
        .routes(routes!(login::logout))
        .routes(routes!(replay::replay))
}

/// The hidden field every form that changes something carries: the
/// caller's CSRF token (`guard::auth_guard` checks it).
pub fn csrf_field(app: &App, identity: &crate::service::auth::Identity) -> String {
    format!("<input type=hidden name=csrf value=\"{}\">", app.access.csrf_token(identity))
}

/// Escapes text for HTML element content and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

const STYLE: &str = "body{font:14px system-ui,sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse}\
td,th{padding:3px 8px;border-bottom:1px solid #ddd;text-align:right}td.l,th.l{text-align:left}\
th[data-sort]{cursor:pointer}.bar{display:inline-block;width:80px;height:8px;background:#eee}\
.bar span{display:block;height:8px;background:#3a7}.error{color:#b00}\
pre{background:#f6f6f6;padding:8px;overflow:auto}a{color:#246}nav a{margin-right:1em}";

/// Whether a page keeps itself current while something runs.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Live {
    No,
    /// Without JavaScript a meta refresh reloads it; with JavaScript the
    /// page's own script updates it in place instead.
    WhileRunning,
}

fn page(title: &str, live: Live, body: &str) -> Html<String> {
    let meta = match live {
        Live::No => "",
        Live::WhileRunning => "<noscript><meta http-equiv=\"refresh\" content=\"3\"></noscript>",
    };
    Html(format!(
        "<!doctype html><html lang=en><head><meta charset=\"utf-8\">{meta}<title>{} · sweep</title><style>{STYLE}</style></head>\
         <body><nav><a href=\"/\">experiments</a><a href=\"/submit\">submit</a><a href=\"/channels\">channels</a><a href=\"/openapi.json\">API</a><a href=\"/login\">sign in</a></nav>\
         <main id=main>{body}</main></body></html>",
        escape(title)
    ))
}

fn map_label(spec: &Value) -> String {
    match &spec["map"] {
        Value::String(s) => s.clone(),
        Value::Object(o) if o.contains_key("generate") => {
            let g = &o["generate"];
            format!("bombarded {}x{}", g["width"], g["height"])
        }
        Value::Object(o) => {
            let rows = o.get("rows").and_then(Value::as_array).map_or(0, Vec::len);
            let cols = o.get("rows").and_then(|r| r[0].as_str()).map_or(0, str::len);
            format!("{cols}x{rows} map")
        }
        _ => "?".into(),
    }
}

fn num(v: &Value, digits: usize) -> String {
    v.as_f64().map_or("–".into(), |x| format!("{x:.digits$}"))
}

fn age(created: &str) -> String {
    created.get(..16).unwrap_or(created).replace('T', " ")
}

/// `/`: every experiment, newest first, filtered by state, paged by key
/// (the `experiments_by_state` index), 50 to a page.
#[utoipa::path(get, path = "/", tag = "dashboard", operation_id = "page_experiments", params(("state" = Option<String>, Query), ("page_token" = Option<String>, Query)), responses((status = 200, description = "An HTML page", content_type = "text/html", body = String)))]
pub async fn list(
    AxState(app): AxState<Arc<App>>,
    Query(q): Query<std::collections::HashMap<String, String>>,
) -> Result<Html<String>> {
    let state = q.get("state").map_or("", String::as_str);
    let (rows, next) = app.list(state, 50, q.get("page_token").map_or("", String::as_str)).await?;
    let mut body = String::from("<h1>Experiments</h1><p>");
    for s in std::iter::once("").chain(State::ALL.iter().map(|s| s.as_str())) {
        let label = if s.is_empty() { "all" } else { s };
        let _ = write!(
            body,
            "<a href=\"/?state={s}\">{}</a> ",
            if s == state { format!("<b>{label}</b>") } else { label.into() }
        );
    }
    let active = rows.iter().any(|r| !r.state.is_final());
    let _ = write!(
        body,
        "</p><form action=\"/compare\"><table id=experiments data-active=\"{active}\"><thead><tr><th></th>\
         <th class=l data-sort=text>experiment</th><th class=l data-sort=text>state</th><th data-sort=num>progress</th>\
         <th class=l data-sort=text>map</th><th data-sort=num>agents</th><th class=l data-sort=text>reward</th>\
         <th data-sort=num>s(θ)</th><th data-sort=num>% opt / single</th><th data-sort=num>bad</th>\
         <th class=l data-sort=text>submitted</th></tr></thead><tbody>"
    );
    for r in &rows {
        let s = r.summary.as_ref();
        let pct = s.map(|s| {
            if s["percent_from_optimal"].is_number() {
                &s["percent_from_optimal"]
            } else {
                &s["percent_of_single_agent"]
            }
        });
        let _ = write!(
            body,
            "<tr id=\"row-{id}\"><td><input type=checkbox name=id value=\"{id}\"></td>\
             <td class=l><a href=\"/experiments/{id}\">{name}</a>{sweep}</td><td class=l>{state}</td>\
             <td data-value=\"{p:.4}\"><span class=bar title=\"{w:.1} %\"><span style=\"width:{w:.0}%\"></span></span></td>\
             <td class=l>{map}</td><td>{agents}</td><td class=l>{reward}</td><td>{steps}</td><td>{pct}</td>\
             <td>{bad}</td><td class=l>{age}</td></tr>",
            id = escape(&r.id),
            name = escape(r.name.as_deref().unwrap_or(&r.id)),
            sweep = r.sweep_id.as_deref().map_or(String::new(), |s| format!(
                " <a href=\"/sweeps/{0}\" title=\"its sweep\">(sweep)</a>",
                escape(s)
            )),
            state = r.state.as_str(),
            p = r.progress,
            w = 100.0 * r.progress,
            map = escape(&map_label(&r.spec)),
            agents = r.spec["agents"],
            reward = escape(r.spec["reward"].as_str().unwrap_or("")),
            steps = s.map_or("–".into(), |s| num(&s["mean_steps"], 3)),
            pct = pct.map_or("–".into(), |p| num(p, 1)),
            bad = s.map_or("–".into(), |s| s["bad_runs"].to_string()),
            age = escape(&age(&r.created_at)),
        );
    }
    body.push_str("</tbody></table><p><button>compare selected</button></p></form>");
    if !next.is_empty() {
        let _ = write!(body, "<p><a href=\"/?state={}&page_token={}\">older →</a></p>", escape(state), escape(&next));
    }
    let _ = write!(body, "<script>{LIST_JS}</script>");
    Ok(page("experiments", if active { Live::WhileRunning } else { Live::No }, &body))
}

/// Column sorting of the shown page, and in-place refresh (the table body
/// fetched again every 2 s while anything on it runs; ticked boxes kept).
const LIST_JS: &str = r#"
(function () {
  const table = document.getElementById('experiments'); if (!table) return;
  let sortCol = -1, sortDir = 1;
  function key(row, col, kind) {
    const cell = row.cells[col]; const v = cell.dataset.value ?? cell.textContent.trim();
    if (kind !== 'num') return v; const n = parseFloat(v); return isNaN(n) ? -Infinity : n;
  }
  function sort() {
    if (sortCol < 0) return;
    const kind = table.tHead.rows[0].cells[sortCol].dataset.sort, body = table.tBodies[0];
    [...body.rows].sort((a, b) => { const x = key(a, sortCol, kind), y = key(b, sortCol, kind);
      return (x < y ? -1 : x > y ? 1 : 0) * sortDir; }).forEach(r => body.appendChild(r));
  }
  [...table.tHead.rows[0].cells].forEach((th, col) => { if (th.dataset.sort) th.onclick = () => {
    sortDir = sortCol === col ? -sortDir : 1; sortCol = col; sort(); }; });
  if (table.dataset.active !== 'true') return;
  const timer = setInterval(async () => {
    const r = await fetch(location.href); if (!r.ok) return;
    const fresh = new DOMParser().parseFromString(await r.text(), 'text/html').getElementById('experiments');
    if (!fresh) return;
    const ticked = new Set([...table.querySelectorAll('input:checked')].map(i => i.value));
    table.tBodies[0].replaceWith(fresh.tBodies[0]);
    table.querySelectorAll('input[type=checkbox]').forEach(i => { i.checked = ticked.has(i.value); });
    sort();
    table.dataset.refreshes = String(Number(table.dataset.refreshes || 0) + 1);
    if (fresh.dataset.active !== 'true') { table.dataset.active = 'false'; clearInterval(timer); }
  }, 2000);
})();
"#;
