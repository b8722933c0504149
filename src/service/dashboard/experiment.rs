//! `/experiments/{id}`: the spec, live progress, the thesis-style tables,
//! the normalised curve with its band, checkpoints, published versions,
//! the replay player and a cancel button.

use std::fmt::Write;
use std::sync::Arc;

use axum::extract::{Path, State as AxState};
use axum::response::{Html, IntoResponse, Redirect, Response};
use serde_json::Value;

use super::{Live, curve, escape, num, page};
use crate::engine::spec::Experiment;
use crate::service::app::App;
use crate::service::error::{Result, ServiceError};
use crate::service::store::{ExperimentRow, State};

fn parse_spec(r: &ExperimentRow) -> Result<Experiment> {
    Experiment::from_json(&r.spec.to_string()).map_err(|e| ServiceError::Internal(anyhow::anyhow!("{e}")))
}

async fn curve_html(app: &App, r: &ExperimentRow, exp: &Experiment) -> Result<String> {
    let optimal_single = app.single_agent_optimum(exp.map()).await;
    let runs = app.curve(&r.id, curve::points_per_run(r.runs_total)).await?;
    Ok(curve::experiment_svg(&runs, optimal_single, exp.agents))
}

/// `GET /experiments/{id}/curve`: the curve alone, for the live page.
#[utoipa::path(get, path = "/experiments/{id}/curve", tag = "dashboard", operation_id = "fragment_curve", params(("id" = String, Path)), responses((status = 200, description = "An HTML fragment: the curve", content_type = "text/html", body = String)))]
pub async fn curve_fragment(AxState(app): AxState<Arc<App>>, Path(id): Path<String>) -> Result<Html<String>> {
    let r = app.experiment(&id).await?;
    let exp = parse_spec(&r)?;
    Ok(Html(curve_html(&app, &r, &exp).await?))
}

fn evaluation_tables(b: &mut String, eval: &Value, agents: usize) {
    let s = &eval["summary"];
    let (label, pct) = if agents == 1 {
        ("% from optimal", &s["percent_from_optimal"])
    } else {
        ("% of single agent", &s["percent_of_single_agent"])
    };
    let _ = write!(
        b,
        "<h2>Evaluation</h2><table id=summary><tr><th>s(θ)</th><th>{label}</th><th>σ(θ)</th><th>η_β</th><th>bad policies</th>\
         <th>policy updates</th><th>steps during learning</th><th>greedy s</th></tr>\
         <tr><td id=s>{}</td><td id=pct>{}</td><td id=sigma>{}</td><td id=eta>{}</td><td id=bad>{}</td><td id=updates-mean>{}</td>\
         <td id=learning-steps>{}</td><td id=greedy>{}</td></tr></table>",
        num(&s["mean_steps"], 4),
        num(pct, 1),
        num(&s["std_steps"], 2),
        num(&s["mean_discounted_return"], 4),
        s["bad_runs"],
        num(&s["mean_policy_updates"], 0),
        num(&s["mean_steps_during_learning"], 0),
        num(&s["greedy_mean_steps"], 3),
    );
    b.push_str(
        "<h3>Runs</h3><table id=runs><tr><th>run</th><th>seed</th><th>s(θ)</th><th>σ(θ)</th><th>capped</th><th>bad</th>\
         <th>updates</th><th>steps during learning</th><th class=l>stop</th></tr>",
    );
    for run in eval["runs"].as_array().into_iter().flatten() {
        let _ = write!(
            b,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td class=l>{}</td></tr>",
            run["index"],
            run["seed"],
            num(&run["mean_steps"], 4),
            num(&run["std_steps"], 2),
            run["capped_episodes"],
            if run["bad"] == true { "yes" } else { "" },
            run["policy_updates"],
            run["steps_during_learning"],
            escape(run["stop_reason"].as_str().unwrap_or("")),
        );
    }
    b.push_str("</table>");
}

async fn storage_tables(b: &mut String, app: &App, r: &ExperimentRow) -> Result<()> {
    let checkpoints = app.checkpoints(&r.id).await?;
    let _ = write!(b, "<h2>Checkpoints</h2><p>{} kept</p>", checkpoints.len());
    if !checkpoints.is_empty() {
        b.push_str("<table id=checkpoints-table><tr><th>run</th><th>updates</th><th class=l>kind</th><th class=l>sha256</th><th class=l>written</th></tr>");
        for c in &checkpoints {
            let _ = write!(
                b,
                "<tr><td>{}</td><td>{}</td><td class=l>{}</td><td class=l><code>{}</code></td><td class=l>{}</td></tr>",
                c.run_index,
                c.updates,
                if c.is_final { "final" } else { "periodic" },
                escape(c.sha256.get(..16).unwrap_or(&c.sha256)),
                escape(&c.created_at),
            );
        }
        b.push_str("</table>");
    }
    let versions = app.policy_versions(&r.policy_channel, 20).await?;
    let _ = write!(b, "<h2>Published policies on <code>{}</code></h2>", escape(&r.policy_channel));
    if versions.is_empty() {
        b.push_str("<p>(none yet: the best run is published when the experiment succeeds)</p>");
        return Ok(());
    }
    let channel = app.channel(&r.policy_channel).await.ok();
    let _ = write!(
        b,
        "<p id=channel-state>rule <code>{}</code> · serving version {} · pinned: {} · <a href=\"/channels\">pin or unpin</a></p>",
        channel.as_ref().map_or("always", |c| c.rule.as_str()),
        channel.as_ref().and_then(|c| c.serving_version).map_or("–".into(), |v| v.to_string()),
        channel.as_ref().and_then(|c| c.pinned_version).map_or("no".into(), |v| v.to_string()),
    );
    b.push_str("<table id=versions><tr><th>version</th><th class=l>experiment</th><th>run</th><th>s(θ) of the run</th><th class=l>status</th><th class=l>sha256</th><th class=l>published</th></tr>");
    for v in &versions {
        let mark = if v.experiment_id == r.id { " (this experiment)" } else { "" };
        let status = match &channel {
            Some(c) if c.pinned_version == Some(v.version) => "pinned, serving",
            Some(c) if c.current_version == Some(v.version) && c.pinned_version.is_some() => "current (pin overrides)",
            Some(c) if c.current_version == Some(v.version) => "current, serving",
            Some(c) if c.current_version.is_some_and(|cur| v.version > cur) => "held (not promoted)",
            _ => "",
        };
        let _ = write!(
            b,
            "<tr><td>{}</td><td class=l><a href=\"/experiments/{id}\">{id}</a>{mark}</td><td>{}</td><td>{}</td><td class=l>{status}</td><td class=l><code>{}</code></td><td class=l>{}</td></tr>",
            v.version,
            v.run_index,
            v.mean_steps.map_or("–".into(), |s| format!("{s:.3}")),
            escape(v.sha256.get(..16).unwrap_or(&v.sha256)),
            escape(&v.created_at),
            id = escape(&v.experiment_id),
        );
    }
    b.push_str("</table>");
    Ok(())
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
    let title = r.name.clone().unwrap_or_else(|| r.id.clone());
    let mut b = format!(
        "<h1>{}</h1><p id=live data-id=\"{}\"><b id=state>{}</b> · {} · <span id=runs-done>{}</span>/{} runs · \
         <span class=bar><span id=bar style=\"width:{:.0}%\"></span></span> <span id=progress>{:.1}</span> % · \
         <span id=updates>{}</span> updates · checkpoints <span id=checkpoints>{}</span> · channel <code>{}</code></p>",
        escape(&title),
        escape(&r.id),
        r.state.as_str(),
        escape(&r.id),
        r.runs_done,
        r.runs_total,
        100.0 * r.progress,
        100.0 * r.progress,
        r.updates_done,
        r.checkpoints,
        escape(&r.policy_channel)
    );
    if let Some(e) = &r.error {
        let _ = write!(b, "<p class=error>error: {}</p>", escape(e));
    }
    if !r.state.is_final() {
        let _ = write!(
            b,
            "<form method=post action=\"/experiments/{}/cancel\">{}<button id=cancel>cancel</button></form>",
            escape(&r.id),
            super::csrf_field(&app, &identity)
        );
    }
    if let Ok(eval) = app.evaluation(&id).await {
        evaluation_tables(&mut b, &eval, exp.agents);
    }
    if r.state == State::Succeeded {
        b.push_str(
            "<h2>Replay</h2><div id=replay><p><button id=replay-play>play</button> <button id=replay-pause>pause</button> \
             <button id=replay-step>step</button> <button id=replay-new>new random start</button> \
             <label><input type=checkbox id=replay-greedy> greedy</label> <span id=replay-info></span></p><svg id=replay-svg></svg>\
             <noscript><p>(the replay needs JavaScript)</p></noscript></div>",
        );
    }
    b.push_str("<h2>Learning curve</h2><div id=curve>");
    b.push_str(&curve_html(&app, &r, &exp).await?);
    b.push_str("</div>");
    storage_tables(&mut b, &app, &r).await?;
    let spec = serde_json::to_string_pretty(&r.spec).unwrap_or_default();
    let _ = write!(b, "<h2>Spec</h2><pre id=spec>{}</pre>", escape(&spec));
    let _ = write!(b, "<script>{LIVE_JS}{}</script>", super::replay::REPLAY_JS);
    Ok(page(&title, if r.state.is_final() { Live::No } else { Live::WhileRunning }, &b))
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
            Redirect::to(&format!("/experiments/{}", escape(&id))).into_response()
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
