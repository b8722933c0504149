//! The results dashboard: server-rendered pages that work without
//! JavaScript (tables, SVG curves) and refresh themselves while anything
//! runs. Every user-supplied text is escaped.

use std::fmt::Write;
use std::sync::Arc;

use axum::extract::{Path, Query, State as AxState};
use axum::response::{Html, IntoResponse, Redirect, Response};
use serde_json::Value;

use super::app::App;
use super::error::{Result, ServiceError};
use super::store::{ExperimentRow, State};
use crate::engine::conj::CurvePoint;
use crate::engine::optimal;
use crate::engine::spec::Experiment;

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
.bar{display:inline-block;width:80px;height:8px;background:#eee}.bar span{display:block;height:8px;background:#3a7}\
pre{background:#f6f6f6;padding:8px;overflow:auto}a{color:#246}nav a{margin-right:1em}";

fn page(title: &str, refresh: bool, body: &str) -> Html<String> {
    let meta = if refresh { "<meta http-equiv=\"refresh\" content=\"3\">" } else { "" };
    Html(format!(
        "<!doctype html><html><head><meta charset=\"utf-8\">{meta}<title>{} · sweep</title><style>{STYLE}</style></head>\
         <body><nav><a href=\"/\">experiments</a><a href=\"/submit\">submit</a><a href=\"/openapi.json\">API</a></nav>{body}</body></html>",
        escape(title)
    ))
}

fn map_label(spec: &Value) -> String {
    match &spec["map"] {
        Value::String(s) => s.clone(),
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

/// `/`: every experiment, newest first, filter by state, paged.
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
    body.push_str("</p><form action=\"/compare\"><table><tr><th></th><th class=l>experiment</th><th class=l>state</th><th>progress</th><th class=l>map</th><th>agents</th><th class=l>reward</th><th>s(θ)</th><th>% opt / single</th><th>bad</th><th class=l>submitted</th></tr>");
    let mut active = false;
    for r in &rows {
        active |= !r.state.is_final();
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
            "<tr><td><input type=checkbox name=id value=\"{id}\"></td><td class=l><a href=\"/experiments/{id}\">{name}</a></td><td class=l>{state}</td>\
             <td><span class=bar><span style=\"width:{w:.0}%\"></span></span></td><td class=l>{map}</td><td>{agents}</td>\
             <td class=l>{reward}</td><td>{steps}</td><td>{pct}</td><td>{bad}</td><td class=l>{age}</td></tr>",
            id = escape(&r.id),
            name = escape(r.name.as_deref().unwrap_or(&r.id)),
            state = r.state.as_str(),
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
    body.push_str("</table><p><button>compare selected</button></p></form>");
    if !next.is_empty() {
        let _ = write!(body, "<p><a href=\"/?state={}&page_token={}\">older →</a></p>", escape(state), escape(&next));
    }
    Ok(page("experiments", active, &body))
}

/// The curve as an inline SVG: every run's mean steps per episode,
/// normalised as in thesis 5.1 (1 = optimal, 0 = random) or 5.2 (1 = half
/// the single-agent optimum, 0 = the single-agent optimum).
fn curve_svg(runs: &[(usize, Vec<CurvePoint>)], optimal_single: Option<f64>, agents: usize) -> String {
    let Some(opt) = optimal_single else { return String::from("<p>(no exact optimum for this map)</p>") };
    let first: Vec<f64> = runs.iter().filter_map(|(_, p)| p.first().map(|q| q.mean_steps)).collect();
    if first.is_empty() {
        return String::from("<p>(no policy updates yet)</p>");
    }
    let random = first.iter().sum::<f64>() / first.len() as f64;
    let norm = |s: f64| {
        if agents == 1 { (opt - s) / (random - opt).max(1e-9) + 1.0 } else { (0.5 * opt - s) / (0.5 * opt) + 1.0 }
    };
    let max_update = runs.iter().filter_map(|(_, p)| p.last().map(|q| q.update)).max().unwrap_or(1).max(1) as f64;
    let (w, h) = (640.0, 240.0);
    let y = |v: f64| h - (v.clamp(-0.2, 1.1) + 0.2) / 1.3 * h;
    let mut svg = format!("<svg width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" style=\"background:#fafafa\">");
    for level in [0.0, 1.0] {
        let _ = write!(
            svg,
            "<line x1=\"0\" x2=\"{w}\" y1=\"{0:.1}\" y2=\"{0:.1}\" stroke=\"#bbb\" stroke-dasharray=\"4\"/>",
            y(level)
        );
    }
    for (_, points) in runs {
        let path: Vec<String> = points
            .iter()
            .map(|p| format!("{:.1},{:.1}", p.update as f64 / max_update * w, y(norm(p.mean_steps))))
            .collect();
        let _ = write!(
            svg,
            "<polyline fill=\"none\" stroke=\"#3a7\" stroke-opacity=\"0.6\" points=\"{}\"/>",
            path.join(" ")
        );
    }
    svg.push_str(
        "</svg><p>normalised average steps per episode (dashed: 0 and 1) against policy updates, one line per run</p>",
    );
    svg
}

/// `/experiments/{id}`: spec, progress, the thesis-style tables, curves.
pub async fn experiment(AxState(app): AxState<Arc<App>>, Path(id): Path<String>) -> Result<Html<String>> {
    let r: ExperimentRow = app.store.get_experiment(&id).await?;
    let exp = Experiment::from_json(&r.spec.to_string()).map_err(|e| ServiceError::Internal(anyhow::anyhow!("{e}")))?;
    let map = exp.map();
    let optimal_single =
        tokio::task::spawn_blocking(move || optimal::single_agent_average(&map).ok().map(|a| a.value()))
            .await
            .ok()
            .flatten();
    let curve = app.store.curve(&id, 300).await?;
    let title = r.name.clone().unwrap_or_else(|| r.id.clone());
    let mut b = format!(
        "<h1>{}</h1><p><b>{}</b> · {} · {}/{} runs · {:.1} % · checkpoints {} · channel <code>{}</code></p>",
        escape(&title),
        r.state.as_str(),
        escape(&r.id),
        r.runs_done,
        r.runs_total,
        100.0 * r.progress,
        r.checkpoints,
        escape(&r.policy_channel)
    );
    if let Some(e) = &r.error {
        let _ = write!(b, "<p>error: {}</p>", escape(e));
    }
    if !r.state.is_final() {
        let _ = write!(
            b,
            "<form method=post action=\"/experiments/{}/cancel\"><button>cancel</button></form>",
            escape(&r.id)
        );
    }
    if let Ok(eval) = app.store.evaluation(&id).await {
        let s = &eval["summary"];
        let (label, pct) = if exp.agents == 1 {
            ("% from optimal", &s["percent_from_optimal"])
        } else {
            ("% of single agent", &s["percent_of_single_agent"])
        };
        let _ = write!(
            b,
            "<h2>Evaluation</h2><table id=summary><tr><th>s(θ)</th><th>{label}</th><th>σ(θ)</th><th>η_β</th><th>bad policies</th><th>policy updates</th><th>steps during learning</th><th>greedy s</th></tr>\
             <tr><td id=s>{}</td><td id=pct>{}</td><td>{}</td><td>{}</td><td id=bad>{}</td><td>{}</td><td>{}</td><td>{}</td></tr></table>",
            num(&s["mean_steps"], 4),
            num(pct, 1),
            num(&s["std_steps"], 2),
            num(&s["mean_discounted_return"], 4),
            s["bad_runs"],
            num(&s["mean_policy_updates"], 0),
            num(&s["mean_steps_during_learning"], 0),
            num(&s["greedy_mean_steps"], 3),
        );
        b.push_str("<h3>Runs</h3><table><tr><th>run</th><th>seed</th><th>s(θ)</th><th>σ(θ)</th><th>capped</th><th>bad</th><th>updates</th><th>steps during learning</th><th class=l>stop</th></tr>");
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
    if r.state == State::Succeeded {
        let _ = write!(
            b,
            "<h2>Replay</h2><div id=replay data-id=\"{}\"><p><button id=replay-play>play</button> <button id=replay-pause>pause</button> \
             <button id=replay-step>step</button> <button id=replay-new>new random start</button> \
             <label><input type=checkbox id=replay-greedy> greedy</label> <span id=replay-info></span></p><svg id=replay-svg></svg>\
             <noscript><p>(the replay needs JavaScript)</p></noscript></div><script>{REPLAY_JS}</script>",
            escape(&r.id)
        );
    }
    b.push_str("<h2>Learning curve</h2>");
    b.push_str(&curve_svg(&curve, optimal_single, exp.agents));
    let spec = serde_json::to_string_pretty(&r.spec).unwrap_or_default();
    let _ = write!(b, "<h2>Spec</h2><pre>{}</pre>", escape(&spec));
    Ok(page(&title, !r.state.is_final(), &b))
}

/// The cancel button (a form, so it works without JavaScript).
pub async fn cancel(AxState(app): AxState<Arc<App>>, Path(id): Path<String>) -> Response {
    match app.cancel(&id).await {
        Ok(_) | Err(ServiceError::FailedPrecondition(_)) => {
            Redirect::to(&format!("/experiments/{}", escape(&id))).into_response()
        }
        Err(e) => e.into_response(),
    }
}

#[derive(serde::Deserialize)]
pub struct SubmitForm {
    spec: String,
}

const DEFAULT_SPEC: &str =
    "{\n  \"name\": \"my experiment\",\n  \"map\": \"thesis-6x6\",\n  \"agents\": 1,\n  \"runs\": 4\n}";

fn submit_page(spec: &str, error: Option<&ServiceError>) -> String {
    let mut b = String::from("<h1>Submit an experiment</h1><form method=post action=\"/submit\">");
    let _ = write!(
        b,
        "<p>Presets: thesis-3x3, thesis-6x6, thesis-8x8, or {{\"rows\": [\"#..\", ...]}}. Fields: see the README or <a href=\"/openapi.json\">the API</a>.</p>\
         <textarea name=spec rows=16 cols=70>{}</textarea>",
        escape(spec)
    );
    if let Some(e) = error {
        let field = match e {
            ServiceError::InvalidArgument { field, .. } => field.as_str(),
            _ => "",
        };
        let _ = write!(
            b,
            "<p class=error id=error data-field=\"{}\" style=\"color:#b00\">{}</p>",
            escape(field),
            escape(&e.to_string())
        );
    }
    b.push_str("<p><button>submit</button></p></form>");
    b
}

/// `GET /submit`: the form (a JSON spec; works without JavaScript).
pub async fn submit_form() -> Html<String> {
    page("submit", false, &submit_page(DEFAULT_SPEC, None))
}

/// `POST /submit`: on success to the new experiment's page; on a bad spec
/// the form again with the server's error next to it (400).
pub async fn submit(AxState(app): AxState<Arc<App>>, axum::Form(form): axum::Form<SubmitForm>) -> Response {
    match app.submit(&form.spec).await {
        Ok(row) => Redirect::to(&format!("/experiments/{}", row.id)).into_response(),
        Err(e @ ServiceError::InvalidArgument { .. }) => {
            (axum::http::StatusCode::BAD_REQUEST, page("submit", false, &submit_page(&form.spec, Some(&e))))
                .into_response()
        }
        Err(e) => e.into_response(),
    }
}

/// `/compare?ids=a,b,...`: a Table 5.2-like comparison and overlaid curves.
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
    let mut b = String::from(
        "<h1>Comparison</h1><table><tr><th class=l>experiment</th><th class=l>map</th><th>agents</th><th class=l>reward</th><th>s(θ)</th><th>% opt / single</th><th>σ(θ)</th><th>bad</th><th>policy updates</th><th>steps during learning</th></tr>",
    );
    let colours = ["#3a7", "#37a", "#a37", "#a73", "#7a3", "#73a"];
    let mut svg =
        String::from("<svg width=\"640\" height=\"240\" viewBox=\"0 0 640 240\" style=\"background:#fafafa\">");
    for (k, id) in ids.iter().enumerate() {
        let r = app.store.get_experiment(id).await?;
        let s = r.summary.clone().unwrap_or(Value::Null);
        let pct = if s["percent_from_optimal"].is_number() {
            &s["percent_from_optimal"]
        } else {
            &s["percent_of_single_agent"]
        };
        let colour = colours[k % colours.len()];
        let _ = write!(
            b,
            "<tr><td class=l><a href=\"/experiments/{id}\" style=\"color:{colour}\">{name}</a></td><td class=l>{map}</td><td>{agents}</td><td class=l>{reward}</td>\
             <td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            num(&s["mean_steps"], 4),
            num(pct, 1),
            num(&s["std_steps"], 2),
            if s["bad_runs"].is_null() { "–".into() } else { s["bad_runs"].to_string() },
            num(&s["mean_policy_updates"], 0),
            num(&s["mean_steps_during_learning"], 0),
            id = escape(&r.id),
            name = escape(r.name.as_deref().unwrap_or(&r.id)),
            map = escape(&map_label(&r.spec)),
            agents = r.spec["agents"],
            reward = escape(r.spec["reward"].as_str().unwrap_or("")),
        );
        // Mean over runs of raw steps per episode, on a shared log scale.
        let curve = app.store.curve(id, 200).await?;
        let max_update = curve.iter().filter_map(|(_, p)| p.last().map(|q| q.update)).max().unwrap_or(1).max(1) as f64;
        for (_, points) in &curve {
            let path: Vec<String> = points
                .iter()
                .map(|p| {
                    format!(
                        "{:.1},{:.1}",
                        p.update as f64 / max_update * 640.0,
                        240.0 - (p.mean_steps.max(1.0).log10() / 3.0).min(1.0) * 240.0
                    )
                })
                .collect();
            let _ = write!(
                svg,
                "<polyline fill=\"none\" stroke=\"{colour}\" stroke-opacity=\"0.7\" points=\"{}\"/>",
                path.join(" ")
            );
        }
    }
    b.push_str("</table><h2>Learning curves</h2>");
    b.push_str(&svg);
    b.push_str(
        "</svg><p>steps per episode (log scale, 1 to 1000) against the share of each experiment's policy updates</p>",
    );
    Ok(page("compare", false, &b))
}

/// `GET /v1/experiments/{id}/replay?starts=x,y;x,y&greedy=true&seed=N`: one
/// episode of the experiment's published policy, for the replay player.
/// Without `starts`, start cells are drawn from `seed`.
pub async fn replay(
    AxState(app): AxState<Arc<App>>,
    Path(id): Path<String>,
    Query(q): Query<std::collections::HashMap<String, String>>,
) -> Result<axum::Json<Value>> {
    let policy = app.policy("", &id, 0).await?;
    let exp = policy.row.experiment.clone();
    let map = exp.map();
    let seed: u64 = match q.get("seed").map(String::as_str) {
        None | Some("") => 0,
        Some(s) => s
            .parse()
            .map_err(|_| ServiceError::invalid("seed", format!("seed: must be a non-negative integer (got {s:?})")))?,
    };
    let greedy = q.get("greedy").is_some_and(|g| g == "true" || g == "1");
    let mut rng = crate::engine::rng::Rng::new(seed, 4);
    let starts: Vec<usize> = match q.get("starts").map(String::as_str) {
        None | Some("") => (0..exp.agents).map(|_| rng.below(map.cells() as u32) as usize).collect(),
        Some(text) => {
            let mut cells = Vec::new();
            for part in text.split(';') {
                let (x, y) = part
                    .split_once(',')
                    .and_then(|(x, y)| Some((x.trim().parse::<usize>().ok()?, y.trim().parse::<usize>().ok()?)))
                    .ok_or_else(|| {
                        ServiceError::invalid("starts", format!("starts: expected x,y;x,y (got {text:?})"))
                    })?;
                if x >= map.width() || y >= map.height() {
                    return Err(ServiceError::invalid(
                        "starts",
                        format!("starts: ({x}, {y}) is outside the {}x{} map", map.width(), map.height()),
                    ));
                }
                cells.push(y * map.width() + x);
            }
            if cells.len() != exp.agents {
                return Err(ServiceError::invalid(
                    "starts",
                    format!("starts: give {} start cell(s) (got {})", exp.agents, cells.len()),
                ));
            }
            cells
        }
    };
    let theta = policy.row.theta.clone();
    let steps = tokio::task::spawn_blocking(move || {
        let problem = exp.problem();
        let mut evaluator = crate::engine::eval::Evaluator::new(&problem);
        let choice =
            if greedy { crate::engine::eval::ActionChoice::Greedy } else { crate::engine::eval::ActionChoice::Sampled };
        evaluator.trajectory(&theta, &starts, choice, &mut rng)
    })
    .await
    .map_err(|e| ServiceError::Internal(e.into()))?;
    let w = map.width();
    let path: Vec<Vec<[usize; 2]>> = steps.iter().map(|step| step.iter().map(|&c| [c % w, c / w]).collect()).collect();
    Ok(axum::Json(serde_json::json!({
        "rows": map.rows(), "width": w, "height": map.height(), "greedy": greedy,
        "version": policy.row.version, "steps": path,
    })))
}

/// The replay player: plain JavaScript in the page, no external files.
pub const REPLAY_JS: &str = r#"
(function () {
  const box = document.getElementById('replay'); if (!box) return;
  const id = box.dataset.id; let data = null, t = 0, timer = null;
  const svg = document.getElementById('replay-svg'), info = document.getElementById('replay-info');
  function draw() {
    if (!data) return;
    const s = 24, searched = new Set();
    for (let k = 0; k <= t; k++) for (const [x, y] of data.steps[k]) searched.add(x + ',' + y);
    let out = '';
    data.rows.forEach((row, y) => [...row].forEach((c, x) => {
      const colour = c === '#' && !searched.has(x + ',' + y) ? '#c33' : (c === '#' ? '#9c9' : '#eee');
      out += `<rect x="${x*s}" y="${y*s}" width="${s-1}" height="${s-1}" fill="${colour}"/>`;
    }));
    data.steps[0].forEach((_, a) => {
      const pts = data.steps.slice(0, t + 1).map(p => `${p[a][0]*s+s/2},${p[a][1]*s+s/2}`).join(' ');
      out += `<polyline points="${pts}" fill="none" stroke="${['#36c','#c6c','#c93','#3cc'][a%4]}" stroke-width="2"/>`;
      const [x, y] = data.steps[t][a];
      out += `<circle cx="${x*s+s/2}" cy="${y*s+s/2}" r="${s/3}" fill="${['#36c','#c6c','#c93','#3cc'][a%4]}"/>`;
    });
    svg.setAttribute('width', data.width * s); svg.setAttribute('height', data.height * s);
    svg.innerHTML = out;
    info.textContent = `step ${t} of ${data.steps.length - 1} · policy version ${data.version}`;
  }
  function load() {
    const greedy = document.getElementById('replay-greedy').checked;
    const seed = Math.floor(Math.random() * 1e9);
    fetch(`/v1/experiments/${id}/replay?greedy=${greedy}&seed=${seed}`).then(r => r.json()).then(d => {
      if (d.error) { info.textContent = d.error.message; return; }
      data = d; t = 0; draw();
    });
  }
  function stop() { if (timer) { clearInterval(timer); timer = null; } }
  document.getElementById('replay-play').onclick = () => {
    if (!data) return; stop();
    timer = setInterval(() => { if (t < data.steps.length - 1) { t++; draw(); } else stop(); }, 300);
  };
  document.getElementById('replay-pause').onclick = stop;
  document.getElementById('replay-step').onclick = () => { stop(); if (data && t < data.steps.length - 1) { t++; draw(); } };
  document.getElementById('replay-new').onclick = () => { stop(); load(); };
  load();
})();
"#;
