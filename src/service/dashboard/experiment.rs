//! `/experiments/{id}`: the spec, live progress, the thesis-style tables,
//! the normalised curve with its band, checkpoints, published versions,
//! the replay player and a cancel button.

use std::sync::Arc;

use axum::extract::{Path, State as AxState};
use axum::response::{Html, IntoResponse, Redirect, Response};
use maud::{Markup, PreEscaped, html};
use serde_json::Value;

use super::{Live, curve, num, page};
use crate::engine::spec::Experiment;
use crate::service::app::App;
use crate::service::error::{Result, ServiceError};
use crate::service::store::{ChannelRow, ExperimentRow, PolicyVersion, State};

fn parse_spec(r: &ExperimentRow) -> Result<Experiment> {
    Experiment::from_json(&r.spec.to_string()).map_err(|e| ServiceError::Internal(anyhow::anyhow!("{e}")))
}

async fn curve_html(app: &App, r: &ExperimentRow, exp: &Experiment) -> Result<Markup> {
    let optimal_single = app.single_agent_optimum(exp.map()).await;
    let runs = app.curve(&r.id, curve::points_per_run(r.runs_total)).await?;
    Ok(curve::experiment_svg(&runs, optimal_single, exp.agents))
}

/// `GET /experiments/{id}/curve`: the curve alone, for the live page.
#[utoipa::path(get, path = "/experiments/{id}/curve", tag = "dashboard", operation_id = "fragment_curve", params(("id" = String, Path)), responses((status = 200, description = "An HTML fragment: the curve", content_type = "text/html", body = String)))]
pub async fn curve_fragment(AxState(app): AxState<Arc<App>>, Path(id): Path<String>) -> Result<Html<String>> {
    let r = app.experiment(&id).await?;
    let exp = parse_spec(&r)?;
    Ok(Html(curve_html(&app, &r, &exp).await?.into_string()))
}

fn evaluation_tables(eval: &Value, agents: usize) -> Markup {
    let s = &eval["summary"];
    let (label, pct) = if agents == 1 {
        ("% from optimal", &s["percent_from_optimal"])
    } else {
        ("% of single agent", &s["percent_of_single_agent"])
    };
    html! {
        h2 { "Evaluation" }
        table #summary {
            tr {
                th { "s(θ)" }
                th { (label) }
                th { "σ(θ)" }
                th { "η_β" }
                th { "bad policies" }
                th { "policy updates" }
                th { "steps during learning" }
                th { "greedy s" }
            }
            tr {
                td #s { (num(&s["mean_steps"], 4)) }
                td #pct { (num(pct, 1)) }
                td #sigma { (num(&s["std_steps"], 2)) }
                td #eta { (num(&s["mean_discounted_return"], 4)) }
                td #bad { (s["bad_runs"]) }
                td #updates-mean { (num(&s["mean_policy_updates"], 0)) }
                td #learning-steps { (num(&s["mean_steps_during_learning"], 0)) }
                td #greedy { (num(&s["greedy_mean_steps"], 3)) }
            }
        }
        @if s["held_out"].is_object() {
            (held_out_table(&s["held_out"]))
        }
        h3 { "Runs" }
        table #runs {
            tr {
                th { "run" }
                th { "seed" }
                th { "s(θ)" }
                th { "σ(θ)" }
                th { "capped" }
                th { "bad" }
                th { "updates" }
                th { "steps during learning" }
                th.l { "stop" }
            }
            @for run in eval["runs"].as_array().into_iter().flatten() {
                tr {
                    td { (run["index"]) }
                    td { (run["seed"]) }
                    td { (num(&run["mean_steps"], 4)) }
                    td { (num(&run["std_steps"], 2)) }
                    td { (run["capped_episodes"]) }
                    td { @if run["bad"] == true { "yes" } }
                    td { (run["policy_updates"]) }
                    td { (run["steps_during_learning"]) }
                    td.l { (run["stop_reason"].as_str().unwrap_or("")) }
                }
            }
        }
    }
}

/// The policies on the maps held out of a map distribution's training.
fn held_out_table(h: &Value) -> Markup {
    html! {
        h3 { "Held-out maps (never trained on)" }
        p {
            "s / each map's exact optimum for the team, in percent (100 = optimal), over the "
            (h["maps_with_optimum"]) " of " (h["maps"]) " maps whose optimum is known; each map's figure is the mean of the counted runs."
            @if h["evaluation_map_trained_on"] == true { " The experiment's own map is one of the training maps." }
        }
        table #held-out {
            tr { th { "maps" } th { "mean s" } th { "mean %" } th { "p10" } th { "median" } th { "p90" } th { "worst" } th { "capped" } th { "greedy oracle %" } th { "lawnmower %" } }
            tr {
                td { (h["maps"]) }
                td { (num(&h["mean_steps"], 3)) }
                td #held-out-mean { (num(&h["mean_percent_of_optimum"], 1)) }
                td { (num(&h["percent_of_optimum_p10"], 1)) }
                td { (num(&h["percent_of_optimum_p50"], 1)) }
                td { (num(&h["percent_of_optimum_p90"], 1)) }
                td { (num(&h["percent_of_optimum_worst"], 1)) }
                td { (h["capped_episodes"]) }
                td { (num(&h["greedy_oracle_mean_percent_of_optimum"], 1)) }
                td { (num(&h["lawnmower_mean_percent_of_optimum"], 1)) }
            }
        }
        p { "Mean steps over the same maps, where no optimum is needed; % is the mean over maps of the policy's steps / the baseline's." }
        table #held-out-baselines {
            tr { th { "policy" } th { "greedy oracle" } th { "lawnmower" } th { "lower bound" } th { "% of oracle" } th { "worst % of oracle" } th { "% of lawnmower" } th { "maps no better than lawnmower" } }
            tr {
                td { (num(&h["mean_steps"], 3)) }
                td { (num(&h["greedy_oracle_mean_steps"], 3)) }
                td { (num(&h["lawnmower_mean_steps"], 3)) }
                td { (num(&h["lower_bound_mean_steps"], 3)) }
                td #held-out-of-oracle { (num(&h["mean_percent_of_greedy_oracle"], 1)) }
                td { (num(&h["percent_of_greedy_oracle_worst"], 1)) }
                td { (num(&h["mean_percent_of_lawnmower"], 1)) }
                td { (h["maps_not_better_than_lawnmower"]) }
            }
        }
    }
}

/// What a published version is to its channel.
fn version_status(channel: Option<&ChannelRow>, v: &PolicyVersion) -> &'static str {
    match channel {
        Some(c) if c.pinned_version == Some(v.version) => "pinned, serving",
        Some(c) if c.current_version == Some(v.version) && c.pinned_version.is_some() => "current (pin overrides)",
        Some(c) if c.current_version == Some(v.version) => "current, serving",
        Some(c) if c.current_version.is_some_and(|cur| v.version > cur) => "held (not promoted)",
        _ => "",
    }
}

async fn storage_tables(app: &App, r: &ExperimentRow) -> Result<Markup> {
    let checkpoints = app.checkpoints(&r.id).await?;
    let versions = app.policy_versions(&r.policy_channel, 20).await?;
    let channel = if versions.is_empty() { None } else { app.channel(&r.policy_channel).await.ok() };
    let channel = channel.as_ref();
    Ok(html! {
        h2 { "Checkpoints" }
        p { (checkpoints.len()) " kept" }
        @if !checkpoints.is_empty() {
            table #checkpoints-table {
                tr {
                    th { "run" }
                    th { "updates" }
                    th.l { "kind" }
                    th.l { "sha256" }
                    th.l { "written" }
                }
                @for c in &checkpoints {
                    tr {
                        td { (c.run_index) }
                        td { (c.updates) }
                        td.l { @if c.is_final { "final" } @else { "periodic" } }
                        td.l { code { (c.sha256.get(..16).unwrap_or(&c.sha256)) } }
                        td.l { (c.created_at) }
                    }
                }
            }
        }
        h2 { "Published policies on " code { (r.policy_channel) } }
        @if versions.is_empty() {
            p { "(none yet: the best run is published when the experiment succeeds)" }
        } @else {
            p #channel-state {
                "rule " code { (channel.map_or("always", |c| c.rule.as_str())) }
                " · serving version " (channel.and_then(|c| c.serving_version).map_or("–".into(), |v| v.to_string()))
                " · pinned: " (channel.and_then(|c| c.pinned_version).map_or("no".into(), |v| v.to_string()))
                " · " a href="/channels" { "pin or unpin" }
            }
            table #versions {
                tr {
                    th { "version" }
                    th.l { "experiment" }
                    th { "run" }
                    th { "s(θ) of the run" }
                    th.l { "status" }
                    th.l { "sha256" }
                    th.l { "published" }
                }
                @for v in &versions {
                    tr {
                        td { (v.version) }
                        td.l {
                            a href={ "/experiments/" (v.experiment_id) } { (v.experiment_id) }
                            @if v.experiment_id == r.id { " (this experiment)" }
                        }
                        td { (v.run_index) }
                        td { (v.mean_steps.map_or("–".into(), |s| format!("{s:.3}"))) }
                        td.l { (version_status(channel, v)) }
                        td.l { code { (v.sha256.get(..16).unwrap_or(&v.sha256)) } }
                        td.l { (v.created_at) }
                    }
                }
            }
        }
    })
}

/// `/experiments/{id}`.
#[utoipa::path(get, path = "/experiments/{id}", tag = "dashboard", operation_id = "page_experiment", params(("id" = String, Path)), responses((status = 200, description = "An HTML page", content_type = "text/html", body = String)))]
pub async fn experiment(
    AxState(app): AxState<Arc<App>>,
    axum::Extension(identity): axum::Extension<crate::service::auth::Identity>,
    Path(id): Path<String>,
) -> Result<Html<String>> {
    let r = app.experiment(&id).await?;
    let exp = parse_spec(&r)?;
    let title = r.name.as_deref().unwrap_or(&r.id);
    let eval = app.evaluation(&id).await.ok();
    let curve = curve_html(&app, &r, &exp).await?;
    let storage = storage_tables(&app, &r).await?;
    let spec = serde_json::to_string_pretty(&r.spec).unwrap_or_default();
    let body = html! {
        h1 { (title) }
        p #live data-id=(r.id) {
            b #state { (r.state.as_str()) } " · " (r.id) " · "
            span #runs-done { (r.runs_done) } "/" (r.runs_total) " runs · "
            span.bar { span #bar style=(format!("width:{:.0}%", 100.0 * r.progress)) {} }
            " " span #progress { (format!("{:.1}", 100.0 * r.progress)) } " % · "
            span #updates { (r.updates_done) } " updates · checkpoints "
            span #checkpoints { (r.checkpoints) } " · channel " code { (r.policy_channel) }
        }
        @if let Some(e) = &r.error { p.error { "error: " (e) } }
        @if !r.state.is_final() {
            form method="post" action={ "/experiments/" (r.id) "/cancel" } {
                (super::csrf_field(&app, &identity))
                button #cancel { "cancel" }
            }
        }
        @if let Some(eval) = &eval { (evaluation_tables(eval, exp.agents)) }
        @if r.state == State::Succeeded {
            h2 { "Replay" }
            div #replay {
                p {
                    button #replay-play { "play" } " "
                    button #replay-pause { "pause" } " "
                    button #replay-step { "step" } " "
                    button #replay-new { "new random start" } " "
                    label { input #replay-greedy type="checkbox"; " greedy" } " "
                    span #replay-info {}
                }
                svg #replay-svg {}
                noscript { p { "(the replay needs JavaScript)" } }
            }
        }
        h2 { "Learning curve" }
        div #curve { (curve) }
        (storage)
        h2 { "Spec" }
        pre #spec { (spec) }
        // Constant scripts, never user data: they go out as written.
        script { (PreEscaped(LIVE_JS)) (PreEscaped(super::replay::REPLAY_JS)) }
    };
    Ok(page(title, if r.state.is_final() { Live::No } else { Live::WhileRunning }, body))
}

/// The cancel button (a form, so it works without JavaScript).
#[utoipa::path(post, path = "/experiments/{id}/cancel", tag = "dashboard", operation_id = "form_cancel", params(("id" = String, Path)), request_body(content = inline(Object), content_type = "application/x-www-form-urlencoded", description = "The form's fields, with `csrf`"), responses((status = 303, description = "Back to the page, with the outcome")))]
pub async fn cancel(
    AxState(app): AxState<Arc<App>>,
    axum::Extension(identity): axum::Extension<crate::service::auth::Identity>,
    Path(id): Path<String>,
) -> Response {
    match app.cancel(&identity, &id).await {
        Ok(_) | Err(ServiceError::FailedPrecondition(_)) => {
            // A URL path, not HTML, so percent-encoded; form encoding
            // writes a space as `+` (and `+` as `%2B`), a path wants `%20`.
            let segment: String = form_urlencoded::byte_serialize(id.as_bytes()).collect();
            Redirect::to(&format!("/experiments/{}", segment.replace('+', "%20"))).into_response()
        }
        Err(e) => e.into_response(),
    }
}

/// Live progress from the SSE feed; the curve re-fetched at most every 2 s;
/// once the experiment ends, the page body swapped for its final form
/// (tables, replay) without a reload.
const LIVE_JS: &str = r#"
(function () {
  const box = document.getElementById('live'); if (!box || !window.EventSource) return;
  const id = box.dataset.id, ended = s => ['succeeded', 'failed', 'cancelled'].includes(s);
  if (ended(document.getElementById('state').textContent)) return;
  const set = (k, v) => { const el = document.getElementById(k); if (el) el.textContent = v; };
  const es = new EventSource(`/v1/experiments/${encodeURIComponent(id)}/events`);
  let lastCurve = Date.now();
  es.addEventListener('experiment', async ev => {
    const e = JSON.parse(ev.data);
    set('state', e.state); set('runs-done', e.runs_done); set('progress', (100 * e.progress).toFixed(1));
    set('updates', e.updates_done); set('checkpoints', e.checkpoints);
    document.getElementById('bar').style.width = (100 * e.progress).toFixed(0) + '%';
    box.dataset.events = String(Number(box.dataset.events || 0) + 1);
    if (ended(e.state)) {
      es.close();
      const r = await fetch(location.href); if (!r.ok) return;
      const main = new DOMParser().parseFromString(await r.text(), 'text/html').getElementById('main');
      document.getElementById('main').replaceWith(main);
      if (window.sweepReplay) window.sweepReplay();
    } else if (Date.now() - lastCurve > 2000) {
      lastCurve = Date.now();
      const r = await fetch(`/experiments/${encodeURIComponent(id)}/curve`);
      if (r.ok) document.getElementById('curve').innerHTML = await r.text();
    }
  });
})();
"#;
