//! The server-rendered dashboard over real HTTP: numbers equal the API's,
//! user text stays inert (escaped on every page that shows it), pages are
//! light and self-contained.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use common::{start, watch_to_end};
use serde_json::Value;

async fn submit(http: &str, spec: &str) -> String {
    common::submit(http, spec, None).await
}

async fn text(url: &str) -> (u16, String) {
    let r = reqwest::get(url).await.unwrap();
    (r.status().as_u16(), r.text().await.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pages_show_the_api_numbers_and_escape_user_text() {
    let server = start("dash", 2).await;
    let spec = r#"{"name": "<script>alert(1)</script>", "map": "thesis-3x3", "runs": 2, "evaluation_episodes": 50, "optimizer": {"max_updates": 40}}"#;
    let id = submit(&server.http, spec).await;
    assert_eq!(watch_to_end(&server, &id).await.state_name, "succeeded");
    let summary: Value =
        reqwest::get(format!("{}/v1/experiments/{id}/evaluation", server.http)).await.unwrap().json().await.unwrap();

    let (status, list) = text(&format!("{}/", server.http)).await;
    assert_eq!(status, 200);
    assert!(list.contains("&lt;script&gt;alert(1)&lt;/script&gt;"), "{list}");
    assert!(!list.contains("<script>alert(1)"));
    assert!(list.len() < 200_000, "list page is {} bytes", list.len());
    assert!(!list.contains("http://") && !list.contains("https://"), "external reference in the list page");
    // Nothing runs: the page does not refresh itself.
    assert!(!list.contains("http-equiv=\"refresh\""));

    let (status, page) = text(&format!("{}/experiments/{id}", server.http)).await;
    assert_eq!(status, 200);
    let s = format!("<td id=\"s\">{:.4}</td>", summary["summary"]["mean_steps"].as_f64().unwrap());
    assert!(page.contains(&s), "experiment page lacks {s}");
    let pct = format!("<td id=\"pct\">{:.1}</td>", summary["summary"]["percent_from_optimal"].as_f64().unwrap());
    assert!(page.contains(&pct), "experiment page lacks {pct}");
    assert!(page.contains("<svg"), "no learning curve");
    assert!(!page.contains("<script>alert(1)"));
    assert!(page.contains("id=\"replay-play\""));
    // The replay feed: an episode of the published policy, start to finish.
    let (status, body) = text(&format!("{}/v1/experiments/{id}/replay?starts=0,0&greedy=true", server.http)).await;
    assert_eq!(status, 200, "{body}");
    let replay: Value = serde_json::from_str(&body).unwrap();
    let steps = replay["steps"].as_array().unwrap();
    assert_eq!(steps[0][0], serde_json::json!([0, 0]));
    assert!(steps.len() >= 2);
    let (status, _) = text(&format!("{}/v1/experiments/{id}/replay?starts=9,9", server.http)).await;
    assert_eq!(status, 400);
    let (status, _) = text(&format!("{}/experiments/exp_missing", server.http)).await;
    assert_eq!(status, 404);
    server.stop().await;
}

/// A name with every character HTML gives a meaning to.
const HOSTILE: &str = r#"<script>alert(1)</script>"'&"#;

/// Every place `page` shows [`HOSTILE`] is its escaped form: as text, or
/// inside JSON or a Rust-quoted message (a `\` before its `"`).
fn assert_only_escaped(page: &str, what: &str) {
    assert!(!page.contains("<script>alert") && !page.contains("alert(1)</script>"), "{what}: raw name\n{page}");
    let mut shown = 0;
    for (at, _) in page.match_indices("alert(1)") {
        let after = &page[at + "alert(1)".len()..];
        let rest = after.strip_prefix("&lt;/script&gt;").unwrap_or_else(|| panic!("{what}: {}", &page[at..]));
        assert!(page[..at].ends_with("&lt;script&gt;"), "{what}: {}", &page[at.saturating_sub(40)..at + 40]);
        assert!(
            rest.starts_with("&quot;'&amp;") || rest.starts_with("\\&quot;'&amp;"),
            "{what}: {}",
            &rest[..rest.len().min(40)]
        );
        shown += 1;
    }
    assert!(shown > 0, "{what} does not show the name\n{page}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_names_show_escaped_on_every_page() {
    let server = start("hostile", 2).await;
    let client = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap();
    let name = serde_json::to_string(HOSTILE).unwrap();
    let id = submit(
        &server.http,
        &format!(r#"{{"name": {name}, "map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {{"max_updates": 10}}}}"#),
    )
    .await;
    let sweep: Value = client
        .post(format!("{}/v1/sweeps", server.http))
        .header("content-type", "application/json")
        .body(format!(
            r#"{{"name": {name}, "map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {{"max_updates": 10}},
                 "sweep": {{"grid": {{"beta": [0.9, 0.95]}}}}}}"#
        ))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let sweep_id = sweep["id"].as_str().expect("a sweep").to_string();
    let child = sweep["experiments"][0]["id"].as_str().unwrap().to_string();
    for e in std::iter::once(id.as_str())
        .chain(sweep["experiments"].as_array().unwrap().iter().filter_map(|e| e["id"].as_str()))
    {
        assert_eq!(watch_to_end(&server, e).await.state_name, "succeeded");
    }
    for path in [
        "/".to_string(),
        format!("/experiments/{id}"),
        format!("/compare?ids={id},{child}"),
        format!("/sweeps/{sweep_id}"),
    ] {
        let (status, page) = text(&format!("{}{path}", server.http)).await;
        assert_eq!(status, 200, "{path}");
        assert_only_escaped(&page, &path);
    }
    // The submit form shows a refused spec back, name and all.
    let (_, form) = text(&format!("{}/submit", server.http)).await;
    let csrf = csrf_of(&form);
    let spec = format!(r#"{{"name": {name}, "map": "thesis-3x3", "beta": 7}}"#);
    let bad = client
        .post(format!("{}/submit", server.http))
        .form(&[("spec", spec.as_str()), ("csrf", &csrf)])
        .send()
        .await
        .unwrap();
    assert_eq!(bad.status().as_u16(), 400);
    assert_only_escaped(&bad.text().await.unwrap(), "/submit");
    // The channels page shows a refused channel name in its error.
    let channel: String = form_urlencoded::byte_serialize(HOSTILE.as_bytes()).collect();
    let refused = client
        .post(format!("{}/channels/{channel}/pin", server.http))
        .form(&[("version", "1"), ("csrf", &csrf)])
        .send()
        .await
        .unwrap();
    assert_eq!(refused.status().as_u16(), 400);
    assert_only_escaped(&refused.text().await.unwrap(), "/channels");
    server.stop().await;
}

const SMALL: &str = r#"{"map": "thesis-3x3", "runs": 1, "optimizer": {"max_updates": 5}}"#;

/// The CSRF token a page's forms carry.
fn csrf_of(page: &str) -> String {
    let at = page.find("name=\"csrf\" value=\"").expect("a CSRF field") + "name=\"csrf\" value=\"".len();
    page[at..].split('"').next().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_form_shows_field_errors_and_compare_lists_both() {
    let server = start("form", 2).await;
    let client = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap();
    let (status, form) = text(&format!("{}/submit", server.http)).await;
    assert_eq!(status, 200);
    assert!(form.contains("<textarea name=\"spec\""));
    let csrf = csrf_of(&form);
    // Without the page's CSRF token a form post is refused.
    let forged = client.post(format!("{}/submit", server.http)).form(&[("spec", SMALL)]).send().await.unwrap();
    assert_eq!(forged.status().as_u16(), 403);
    let bad = client
        .post(format!("{}/submit", server.http))
        .form(&[("spec", r#"{"map": "thesis-3x3", "beta": 7}"#), ("csrf", &csrf)])
        .send()
        .await
        .unwrap();
    assert_eq!(bad.status().as_u16(), 400);
    let page = bad.text().await.unwrap();
    assert!(page.contains("data-field=\"beta\""), "{page}");
    assert!(page.contains("beta: must be at least 0 and below 1 (got 7"), "{page}");
    let mut ids = Vec::new();
    for name in ["first <b>", "second"] {
        let spec = format!(
            r#"{{"name": "{name}", "map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {{"max_updates": 20}}}}"#
        );
        let ok = client
            .post(format!("{}/submit", server.http))
            .form(&[("spec", spec.as_str()), ("csrf", &csrf)])
            .send()
            .await
            .unwrap();
        assert_eq!(ok.status().as_u16(), 303);
        let location = ok.headers()["location"].to_str().unwrap().to_string();
        ids.push(location.trim_start_matches("/experiments/").to_string());
    }
    for id in &ids {
        assert_eq!(watch_to_end(&server, id).await.state_name, "succeeded");
    }
    let (status, page) = text(&format!("{}/compare?id={}&id={}", server.http, ids[0], ids[1])).await;
    assert_eq!(status, 200);
    assert!(page.contains("first &lt;b&gt;") && page.contains("second"), "{page}");
    assert_eq!(page.matches("<polyline").count(), 2);
    let (status, _) = text(&format!("{}/compare", server.http)).await;
    assert_eq!(status, 400);
    server.stop().await;
}

/// The SSE feed sends the row at once, then changes, and ends with the
/// final state; the curve fragment and the checkpoint/version tables exist.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn events_stream_progress_until_the_end() {
    let server = start("sse", 1).await;
    let spec = r#"{"name": "live", "map": "thesis-3x3", "runs": 1, "evaluation_episodes": 50, "optimizer": {"max_updates": 300, "gradient_tolerance": 0}}"#;
    let id = submit(&server.http, spec).await;
    let mut feed = reqwest::get(format!("{}/v1/experiments/{id}/events", server.http)).await.unwrap();
    assert_eq!(feed.status(), 200);
    assert_eq!(feed.headers()["content-type"], "text/event-stream");
    let mut buffer = String::new();
    let mut rows: Vec<Value> = Vec::new();
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(120);
    while let Ok(Some(chunk)) = tokio::time::timeout_at(deadline, feed.chunk()).await.unwrap() {
        buffer.push_str(std::str::from_utf8(&chunk).unwrap());
        while let Some(end) = buffer.find("\n\n") {
            let message: String = buffer.drain(..end + 2).collect();
            if let Some(data) = message.lines().find_map(|l| l.strip_prefix("data: ")) {
                assert!(message.contains("event: experiment"), "{message}");
                rows.push(serde_json::from_str(data).unwrap());
            }
        }
    }
    assert!(rows.len() >= 2, "only {} events", rows.len());
    assert_eq!(rows.last().unwrap()["state"], "succeeded");
    let progress: Vec<f64> = rows.iter().map(|r| r["progress"].as_f64().unwrap()).collect();
    assert!(progress.windows(2).all(|w| w[0] <= w[1]), "progress went backwards: {progress:?}");

    let (status, svg) = text(&format!("{}/experiments/{id}/curve", server.http)).await;
    assert_eq!(status, 200);
    assert!(svg.contains("class=\"band\"") && svg.contains("class=\"mean\""), "{svg}");
    let (_, page) = text(&format!("{}/experiments/{id}", server.http)).await;
    assert!(page.contains("id=\"checkpoints-table\"") && page.contains("final"), "no checkpoint table");
    assert!(page.contains("id=\"versions\"") && page.contains("(this experiment)"), "no version table");
    let (status, _) = text(&format!("{}/v1/experiments/exp_missing/events", server.http)).await;
    assert_eq!(status, 404);
    server.stop().await;
}
