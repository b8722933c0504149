//! `/compare?ids=a,b`: experiments side by side, as a Table 5.2-like table
//! and overlaid curves.

use std::sync::Arc;

use axum::extract::State as AxState;
use axum::response::Html;
use maud::{Markup, html};
use serde_json::Value;

use super::{Live, curve, map_label, num, page};
use crate::service::app::App;
use crate::service::error::{Result, ServiceError};

/// Experiments whose curves a comparison draws (the table lists all).
const MAX_CURVES: usize = 12;

/// `/compare?ids=a,b,...`: a Table 5.2-like comparison and overlaid curves.
#[utoipa::path(get, path = "/compare", tag = "dashboard", operation_id = "page_compare", params(("ids" = Option<String>, Query, description = "Comma-separated experiment ids (or repeated `id`)")), responses((status = 200, description = "An HTML page", content_type = "text/html", body = String)))]
pub async fn compare(
    AxState(app): AxState<Arc<App>>,
    axum::extract::RawQuery(raw): axum::extract::RawQuery,
) -> Result<Html<String>> {
    // `ids=a,b` or repeated `id=a&id=b` (the list page's checkboxes).
    let raw = raw.unwrap_or_default();
    let mut wanted: Vec<String> = Vec::new();
    for pair in raw.split('&') {
        if let Some(v) = pair.strip_prefix("ids=").or_else(|| pair.strip_prefix("id=")) {
            wanted.extend(v.split("%2C").flat_map(|x| x.split(',')).map(|x| x.trim().to_string()));
        }
    }
    let ids: Vec<&str> = wanted.iter().map(String::as_str).filter(|s| !s.is_empty()).take(20).collect();
    if ids.is_empty() {
        return Err(ServiceError::invalid(
            "ids",
            "ids: give experiment ids separated by commas, e.g. /compare?ids=exp_a,exp_b",
        ));
    }
    Ok(page("compare", Live::No, render(&app, html! { h1 { "Comparison" } }, &ids).await?))
}

/// `/sweeps/{id}`: a sweep's children side by side.
#[utoipa::path(get, path = "/sweeps/{id}", tag = "dashboard", operation_id = "page_sweep", params(("id" = String, Path)), responses((status = 200, description = "An HTML page", content_type = "text/html", body = String)))]
pub async fn sweep(
    AxState(app): AxState<Arc<App>>,
    axum::extract::Path(id): axum::extract::Path<String>,
) -> Result<Html<String>> {
    let sweep = app.sweep(&id).await?;
    let ids: Vec<&str> = sweep.experiments.iter().map(|e| e.id.as_str()).collect();
    let done = sweep.experiments.iter().filter(|e| e.state.is_final()).count();
    let name = sweep.name.as_deref().unwrap_or(&sweep.id);
    let heading = html! {
        h1 { "Sweep " (name) }
        p {
            (sweep.id) " · " (done) "/" (ids.len()) " experiments finished · "
            a href={ "/v1/sweeps/" (sweep.id) } { "JSON" }
        }
    };
    let live = if done < ids.len() { Live::WhileRunning } else { Live::No };
    Ok(page(&format!("sweep {name}"), live, render(&app, heading, &ids).await?))
}

/// The comparison table and overlaid curves of `ids`, under `heading`.
async fn render(app: &App, heading: Markup, ids: &[&str]) -> Result<Markup> {
    let colours = ["#3a7", "#37a", "#a37", "#a73", "#7a3", "#73a"];
    let (mut rows, mut curves) = (Vec::with_capacity(ids.len()), Vec::new());
    for (k, id) in ids.iter().enumerate() {
        let r = app.experiment(id).await?;
        let s = r.summary.clone().unwrap_or(Value::Null);
        let pct = if s["percent_from_optimal"].is_number() {
            &s["percent_from_optimal"]
        } else {
            &s["percent_of_single_agent"]
        };
        let colour = colours[k % colours.len()];
        rows.push(html! {
            tr {
                td.l {
                    a href={ "/experiments/" (r.id) } style={ "color:" (colour) } { (r.name.as_deref().unwrap_or(&r.id)) }
                }
                td.l { (r.state.as_str()) }
                td.l { (map_label(&r.spec)) }
                td { (r.spec["agents"]) }
                td.l { (r.spec["reward"].as_str().unwrap_or("")) }
                td { (num(&s["mean_steps"], 4)) }
                td { (num(pct, 1)) }
                td { (num(&s["std_steps"], 2)) }
                td { @if s["bad_runs"].is_null() { "–" } @else { (s["bad_runs"]) } }
                td { (num(&s["mean_policy_updates"], 0)) }
                td { (num(&s["mean_steps_during_learning"], 0)) }
            }
        });
        // Each experiment's mean over runs and band, against the share of its
        // own policy updates, on a shared log scale of raw steps per episode.
        // Curves only for the first few: a big sweep's table stays cheap.
        if k >= MAX_CURVES {
            continue;
        }
        let runs = app.curve(id, curve::points_per_run(r.runs_total)).await?;
        let max_update = runs.iter().filter_map(|(_, p)| p.last().map(|q| q.update)).max().unwrap_or(1) as f64;
        let y = |v: f64| curve::HEIGHT - (v.max(1.0).log10() / 3.0).min(1.0) * curve::HEIGHT;
        curves.push(curve::band_svg(&curve::band(&runs, |p| p.mean_steps), max_update, &y, colour));
    }
    Ok(html! {
        (heading)
        table #comparison {
            tr {
                th.l { "experiment" }
                th.l { "state" }
                th.l { "map" }
                th { "agents" }
                th.l { "reward" }
                th { "s(θ)" }
                th { "% opt / single" }
                th { "σ(θ)" }
                th { "bad" }
                th { "policy updates" }
                th { "steps during learning" }
            }
            @for row in &rows { (row) }
        }
        h2 { "Learning curves" }
        svg width="640" height="240" viewBox="0 0 640 240" style="background:#fafafa" {
            @for c in &curves { (c) }
        }
        p {
            "steps per episode (log scale, 1 to 1000) against the share of each experiment's policy updates: \
             each experiment's mean over its runs, with the band from their min to max"
        }
    })
}
