//! The replay: one episode of an experiment's published policy, served as
//! JSON and played step by step by a little JavaScript in the page.

use std::sync::Arc;

use axum::extract::{Path, State as AxState};

use crate::service::app::App;
use crate::service::error::{Result, ServiceError};
use crate::service::http::Params;
use crate::service::resources::Replay;

/// Replays computed at once; a request waits up to [`REPLAY_WAIT`] for its
/// turn, then gets 429.
pub const MAX_REPLAYS: usize = 2;
const REPLAY_WAIT: std::time::Duration = std::time::Duration::from_secs(5);
/// Most moves in a replay (an episode not done by then is cut): at the
/// player's pace of 300 ms a move, 25 minutes.
pub const MAX_REPLAY_STEPS: usize = 5_000;

/// `GET /v1/experiments/{id}/replay?starts=x,y;x,y&greedy=true&seed=N`: one
/// episode of the experiment's published policy, for the replay player,
/// cut after [`MAX_REPLAY_STEPS`] moves. Without `starts`, start cells are
/// drawn from `seed`.
#[derive(serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ReplayQuery {
    /// Start cells `x,y;x,y`, one per agent; default drawn from `seed`.
    starts: Option<String>,
    /// The most probable actions instead of samples (default false).
    greedy: Option<bool>,
    /// Seed of the start cells and the samples (default 0).
    seed: Option<u64>,
}

#[utoipa::path(get, path = "/v1/experiments/{id}/replay", tag = "experiments", operation_id = "get_replay",
    params(("id" = String, Path), ReplayQuery), responses((status = 200, body = Replay)))]
pub async fn replay(
    AxState(app): AxState<Arc<App>>,
    Path(id): Path<String>,
    Params(q): Params<ReplayQuery>,
) -> Result<axum::Json<Replay>> {
    let policy = app.policy("", &id, 0).await?;
    let exp = policy.row.experiment.clone();
    let map = exp.map();
    let seed = q.seed.unwrap_or(0);
    let greedy = q.greedy.unwrap_or(false);
    let mut rng = crate::engine::rng::Rng::new(seed, 4);
    let starts: Vec<usize> = match q.starts.as_deref() {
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
    // Bounded: a few replays at once, each cut at MAX_REPLAY_STEPS, so that
    // viewers cannot fill the blocking threads or the memory.
    let Ok(Ok(slot)) = tokio::time::timeout(REPLAY_WAIT, app.replays.clone().acquire_owned()).await else {
        return Err(ServiceError::ResourceExhausted {
            message: format!("{MAX_REPLAYS} replays are being computed; retry in a moment"),
            retry_after_seconds: 1,
        });
    };
    let (steps, finished) = tokio::task::spawn_blocking(move || {
        let _slot = slot;
        let problem = exp.problem();
        let mut evaluator = crate::engine::eval::Evaluator::new(&problem);
        let choice =
            if greedy { crate::engine::eval::ActionChoice::Greedy } else { crate::engine::eval::ActionChoice::Sampled };
        evaluator.trajectory(&theta, &starts, choice, &mut rng, MAX_REPLAY_STEPS)
    })
    .await
    .map_err(|e| ServiceError::Internal(e.into()))?;
    let w = map.width();
    let path: Vec<Vec<[usize; 2]>> = steps.iter().map(|step| step.iter().map(|&c| [c % w, c / w]).collect()).collect();
    Ok(axum::Json(Replay {
        rows: map.rows(),
        width: w,
        height: map.height(),
        greedy,
        version: policy.row.version,
        steps: path,
        cut: !finished,
    }))
}

/// The replay player: plain JavaScript in the page, no external files;
/// a function, so the live page can start it once training has ended.
pub const REPLAY_JS: &str = r#"
window.sweepReplay = function () {
  const box = document.getElementById('replay'); if (!box) return;
  const id = document.getElementById('live').dataset.id; let data = null, t = 0, timer = null;
  const svg = document.getElementById('replay-svg'), info = document.getElementById('replay-info');
  function draw() {
    if (!data) return;
    const s = Math.max(24, Math.min(56, Math.floor(420 / data.width))), searched = new Set();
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
    info.textContent = `step ${t} of ${data.steps.length - 1}${data.cut ? ' (cut: the map was not covered by then)' : ''} · policy version ${data.version}`;
  }
  function load() {
    const greedy = document.getElementById('replay-greedy').checked;
    const seed = Math.floor(Math.random() * 1e9);
    fetch(`/v1/experiments/${encodeURIComponent(id)}/replay?greedy=${greedy}&seed=${seed}`).then(r => r.json()).then(d => {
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
};
window.sweepReplay();
"#;
