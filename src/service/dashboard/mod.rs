//! The results dashboard: server-rendered pages that read without
//! JavaScript (tables, SVG curves; a `<noscript>` refresh while anything
//! runs) and update in place with it (SSE, fetch). Pages are maud templates:
//! every spliced value is escaped, and only constants (the inline script and
//! style) and markup maud made itself go out as `PreEscaped`. No asset or
//! request leaves the sweep server.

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
pub use replay::{MAX_REPLAYS, replay};
pub use submit::{submit, submit_form};

use std::sync::Arc;

use axum::extract::{Query, State as AxState};
use axum::response::Html;
use maud::{DOCTYPE, Markup, PreEscaped, html};
use serde_json::Value;

use super::app::App;
use super::error::Result;
use super::store::{ExperimentRow, State};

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
pub fn csrf_field(app: &App, identity: &crate::service::auth::Identity) -> Markup {
    html! { input type="hidden" name="csrf" value=(app.access.csrf_token(identity)); }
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

fn page(title: &str, live: Live, content: Markup) -> Html<String> {
    Html(
        html! {
            (DOCTYPE)
            html lang="en" {
                head {
                    meta charset="utf-8";
                    @if live == Live::WhileRunning {
                        noscript { meta http-equiv="refresh" content="3"; }
                    }
                    title { (title) " · sweep" }
                    // Constants, never user data, go out as written.
                    style { (PreEscaped(STYLE)) }
                }
                body {
                    nav {
                        a href="/" { "experiments" }
                        a href="/submit" { "submit" }
                        a href="/channels" { "channels" }
                        a href="/openapi.json" { "API" }
                        a href="/login" { "sign in" }
                    }
                    main #main { (content) }
                }
            }
        }
        .into_string(),
    )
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
    let active = rows.iter().any(|r| !r.state.is_final());
    let body = html! {
        h1 { "Experiments" }
        p {
            @for s in std::iter::once("").chain(State::ALL.iter().map(|s| s.as_str())) {
                @let label = if s.is_empty() { "all" } else { s };
                a href={ "/?state=" (s) } {
                    @if s == state { b { (label) } } @else { (label) }
                }
                " "
            }
        }
        form action="/compare" {
            table #experiments data-active=(active) {
                thead {
                    tr {
                        th {}
                        th.l data-sort="text" { "experiment" }
                        th.l data-sort="text" { "state" }
                        th data-sort="num" { "progress" }
                        th.l data-sort="text" { "map" }
                        th data-sort="num" { "agents" }
                        th.l data-sort="text" { "reward" }
                        th data-sort="num" { "s(θ)" }
                        th data-sort="num" { "% opt / single" }
                        th data-sort="num" { "bad" }
                        th.l data-sort="text" { "submitted" }
                    }
                }
                tbody {
                    @for r in &rows { (list_row(r)) }
                }
            }
            p { button { "compare selected" } }
        }
        @if !next.is_empty() {
            p { a href={ "/?state=" (state) "&page_token=" (next) } { "older →" } }
        }
        script { (PreEscaped(LIST_JS)) }
    };
    Ok(page("experiments", if active { Live::WhileRunning } else { Live::No }, body))
}

/// One experiment's row of the list.
fn list_row(r: &ExperimentRow) -> Markup {
    let s = r.summary.as_ref();
    let pct = s.map(|s| {
        if s["percent_from_optimal"].is_number() { &s["percent_from_optimal"] } else { &s["percent_of_single_agent"] }
    });
    let w = 100.0 * r.progress;
    html! {
        tr id={ "row-" (r.id) } {
            td { input type="checkbox" name="id" value=(r.id); }
            td.l {
                a href={ "/experiments/" (r.id) } { (r.name.as_deref().unwrap_or(&r.id)) }
                @if let Some(sweep) = &r.sweep_id {
                    " "
                    a href={ "/sweeps/" (sweep) } title="its sweep" { "(sweep)" }
                }
            }
            td.l { (r.state.as_str()) }
            td data-value=(format!("{:.4}", r.progress)) {
                span.bar title=(format!("{w:.1} %")) { span style=(format!("width:{w:.0}%")) {} }
            }
            td.l { (map_label(&r.spec)) }
            td { (r.spec["agents"]) }
            td.l { (r.spec["reward"].as_str().unwrap_or("")) }
            td { (s.map_or("–".into(), |s| num(&s["mean_steps"], 3))) }
            td { (pct.map_or("–".into(), |p| num(p, 1))) }
            td { (s.map_or("–".into(), |s| s["bad_runs"].to_string())) }
            td.l { (age(&r.created_at)) }
        }
    }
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
