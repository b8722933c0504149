//! Channel promotion and rollback: the `if_better` rule holds a worse
//! version, a pin reaches WatchPolicy followers within a second, unpin
//! restores, every change is in the audit trail, bad input names its field.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::time::{Duration, Instant};

use common::{TestServer, start, watch_to_end};
use serde_json::{Value, json};
use sweep::service::grpc::pb;
use tonic::Code;

async fn send(method: reqwest::Method, url: &str, body: &str) -> (u16, Value) {
    let r = reqwest::Client::new()
        .request(method, url)
        .header("content-type", "application/json")
        .body(body.to_string())
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn get(url: &str) -> (u16, Value) {
    send(reqwest::Method::GET, url, "").await
}

/// Trains `spec` to the end on `channel`; returns the experiment id.
async fn publish(server: &TestServer, channel: &str, spec: Value) -> String {
    let mut spec = spec;
    spec["policy_channel"] = json!(channel);
    let (status, created) =
        send(reqwest::Method::POST, &format!("{}/v1/experiments", server.http), &spec.to_string()).await;
    assert_eq!(status, 201, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(watch_to_end(server, &id).await.state_name, "succeeded");
    id
}

/// Untrained (one update) and trained policies of the 3x3 map: the trained
/// one needs about 3.1 steps, the untrained one several times that.
fn untrained() -> Value {
    json!({"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 200, "optimizer": {"max_updates": 1}})
}
fn trained() -> Value {
    json!({"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 200, "optimizer": {"max_updates": 400}})
}

async fn served_version(server: &TestServer, channel: &str) -> u64 {
    let (status, p) = get(&format!("{}/v1/policies/{channel}", server.http)).await;
    assert_eq!(status, 200, "{p}");
    p["version"].as_u64().unwrap()
}

async fn audit(server: &TestServer, channel: &str) -> Vec<Value> {
    let (status, a) = get(&format!("{}/v1/audit?channel={channel}", server.http)).await;
    assert_eq!(status, 200, "{a}");
    a["entries"].as_array().unwrap().clone()
}

/// Act on a channel with nothing published is a 404, remembered for a
/// second (no query per request) but forgotten the moment a version is
/// published: Act right after the publish is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn act_right_after_a_publish_is_not_answered_by_a_remembered_not_found() {
    let server = start("negative-cache", 1).await;
    let act = json!({"rows": ["##.", ".#.", "..."], "positions": [[0, 0]], "greedy": true}).to_string();
    let url = format!("{}/v1/policies/later/act", server.http);
    for _ in 0..3 {
        let (status, body) = send(reqwest::Method::POST, &url, &act).await;
        assert_eq!((status, body["error"]["code"].as_str()), (404, Some("not_found")), "{body}");
    }
    let mut policies = server.policies().await;
    let req = pb::ActRequest {
        channel: "later".into(),
        rows: vec!["##.".into(), ".#.".into(), "...".into()],
        positions: vec![pb::Position { x: 0, y: 0 }],
        ..Default::default()
    };
    assert_eq!(policies.act(req.clone()).await.unwrap_err().code(), Code::NotFound);
    publish(&server, "later", untrained()).await;
    let (status, body) = send(reqwest::Method::POST, &url, &act).await;
    assert_eq!(status, 200, "right after the publish: {body}");
    policies.act(req).await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn if_better_holds_a_worse_version_and_promotes_a_better_one() {
    let server = start("ifbetter", 1).await;
    let (status, ch) =
        send(reqwest::Method::PUT, &format!("{}/v1/policies/ib/rule", server.http), r#"{"rule": "if_better"}"#).await;
    assert_eq!((status, ch["rule"].as_str()), (200, Some("if_better")), "{ch}");
    // The first version is promoted (nothing to beat), a better one too.
    publish(&server, "ib", untrained()).await;
    assert_eq!(served_version(&server, "ib").await, 1);
    publish(&server, "ib", trained()).await;
    assert_eq!(served_version(&server, "ib").await, 2);
    // A worse one is stored but not served: not by name, `latest` or Act.
    let worse = publish(&server, "ib", untrained()).await;
    assert_eq!(served_version(&server, "ib").await, 2);
    let (_, latest) = get(&format!("{}/v1/policies/latest", server.http)).await;
    assert_eq!((latest["channel"].as_str(), latest["version"].as_u64()), (Some("ib"), Some(2)));
    let act = json!({"rows": ["##.", ".#.", "..."], "positions": [[0, 0]], "greedy": true}).to_string();
    let (status, a) = send(reqwest::Method::POST, &format!("{}/v1/policies/ib/act", server.http), &act).await;
    assert_eq!((status, a["version"].as_u64()), (200, Some(2)), "{a}");
    let (_, held) = get(&format!("{}/v1/policies/ib@3", server.http)).await;
    assert_eq!(held["version"], 3, "a held version is still reachable by number");
    let (_, ch) = get(&format!("{}/v1/channels/ib", server.http)).await;
    assert_eq!((ch["current_version"].as_i64(), ch["newest_version"].as_i64()), (Some(2), Some(3)), "{ch}");
    // Another map is not comparable: held as well.
    publish(
        &server,
        "ib",
        json!({"map": {"rows": ["#.", ".#"]}, "runs": 1, "evaluation_episodes": 50, "optimizer": {"max_updates": 100}}),
    )
    .await;
    assert_eq!(served_version(&server, "ib").await, 2);

    let entries = audit(&server, "ib").await;
    let actions: Vec<&str> = entries.iter().rev().map(|e| e["action"].as_str().unwrap()).collect();
    assert_eq!(actions, ["rule", "promote", "promote", "hold", "hold"], "{entries:?}");
    assert_eq!(entries[0]["actor"], "system");
    assert!(entries[0]["details"]["reason"].as_str().unwrap().contains("another map"), "{}", entries[0]);
    assert!(entries[1]["details"]["reason"].as_str().unwrap().contains("do not beat"), "{}", entries[1]);
    assert_eq!(entries[4]["actor"], "anonymous");
    // The experiment page marks what the channel serves and what it holds.
    let page = reqwest::get(format!("{}/experiments/{worse}", server.http)).await.unwrap().text().await.unwrap();
    assert!(page.contains("rule <code>if_better</code> · serving version 2"), "{page}");
    assert!(page.contains("held (not promoted)") && page.contains("current, serving"), "{page}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pin_reaches_watchers_within_a_second_and_unpin_restores() {
    let server = start("pin", 1).await;
    let spec = json!({"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {"max_updates": 5}});
    publish(&server, "pinme", spec.clone()).await;
    let exp2 = publish(&server, "pinme", spec).await;
    assert_eq!(served_version(&server, "pinme").await, 2);

    let mut grpc = server.policies().await;
    let mut watch = grpc.watch_policy(pb::WatchPolicyRequest { channel: "pinme".into() }).await.unwrap().into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().version, 2);
    let next = async |watch: &mut tonic::Streaming<pb::Policy>| {
        tokio::time::timeout(Duration::from_secs(1), watch.message()).await.expect("within a second").unwrap().unwrap()
    };

    let started = Instant::now();
    let (status, ch) =
        send(reqwest::Method::POST, &format!("{}/v1/policies/pinme/pin", server.http), r#"{"version": 1}"#).await;
    assert_eq!(
        (status, ch["pinned_version"].as_i64(), ch["serving_version"].as_i64()),
        (200, Some(1), Some(1)),
        "{ch}"
    );
    let p = next(&mut watch).await;
    assert_eq!(p.version, 1);
    assert!(!p.signature.is_empty());
    println!("pin reached the watcher after {:?}", started.elapsed());
    assert_eq!(served_version(&server, "pinme").await, 1);
    let act = pb::ActRequest {
        channel: "pinme".into(),
        rows: vec!["##.".into(), ".#.".into(), "...".into()],
        positions: vec![pb::Position { x: 0, y: 0 }],
        greedy: true,
        ..Default::default()
    };
    assert_eq!(grpc.act(act.clone()).await.unwrap().into_inner().version, 1);

    // A new version while pinned becomes current but the pin still rules.
    let spec = json!({"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {"max_updates": 5}});
    publish(&server, "pinme", spec).await;
    assert_eq!(served_version(&server, "pinme").await, 1);

    let (status, ch) = send(reqwest::Method::POST, &format!("{}/v1/policies/pinme/unpin", server.http), "").await;
    assert_eq!((status, ch["pinned_version"].as_i64(), ch["serving_version"].as_i64()), (200, None, Some(3)), "{ch}");
    assert_eq!(next(&mut watch).await.version, 3);
    assert_eq!(grpc.act(act).await.unwrap().into_inner().version, 3);

    // gRPC pin and unpin, and the dashboard's forms.
    let c = grpc.pin_policy(pb::PinPolicyRequest { channel: "pinme".into(), version: 2 }).await.unwrap().into_inner();
    assert_eq!((c.pinned_version, c.serving_version), (2, 2));
    assert_eq!(next(&mut watch).await.version, 2);
    let c = grpc.unpin_policy(pb::UnpinPolicyRequest { channel: "pinme".into() }).await.unwrap().into_inner();
    assert_eq!((c.pinned_version, c.serving_version), (0, 3));
    assert_eq!(next(&mut watch).await.version, 3);
    let no_redirect = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap();
    let page = reqwest::get(format!("{}/channels", server.http)).await.unwrap().text().await.unwrap();
    let csrf = page.split("name=\"csrf\" value=\"").nth(1).and_then(|v| v.split('"').next()).unwrap().to_string();
    let r = no_redirect
        .post(format!("{}/channels/pinme/pin", server.http))
        .header("content-type", "application/x-www-form-urlencoded")
        .body(format!("version=1&csrf={csrf}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 303);
    assert_eq!(next(&mut watch).await.version, 1);
    let page = reqwest::get(format!("{}/channels", server.http)).await.unwrap().text().await.unwrap();
    assert!(page.contains("id=\"channel-pinme\"") && page.contains("<td class=\"pinned\">1</td>"), "{page}");
    assert!(page.contains("class=\"unpin\""), "an unpin button while pinned");
    let r = no_redirect.post(format!("{}/channels/pinme/unpin", server.http)).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 403, "a form post without its CSRF token");
    let r = no_redirect
        .post(format!("{}/channels/pinme/unpin", server.http))
        .header("content-type", "application/x-www-form-urlencoded")
        .body(format!("csrf={csrf}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 303);
    assert_eq!(next(&mut watch).await.version, 3);
    let r = no_redirect
        .post(format!("{}/channels/pinme/pin", server.http))
        .header("content-type", "application/x-www-form-urlencoded")
        .body(format!("version=99&csrf={csrf}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400);
    assert!(r.text().await.unwrap().contains("has no version 99"));
    let page = reqwest::get(format!("{}/experiments/{exp2}", server.http)).await.unwrap().text().await.unwrap();
    assert!(page.contains("id=\"channel-state\"") && page.contains("current, serving"), "{page}");

    // The audit trail, over REST and gRPC.
    let entries = audit(&server, "pinme").await;
    let actions: Vec<&str> = entries.iter().rev().map(|e| e["action"].as_str().unwrap()).collect();
    assert_eq!(
        actions,
        ["promote", "promote", "pin", "promote", "unpin", "pin", "unpin", "pin", "unpin"],
        "{entries:?}"
    );
    let pin = entries.iter().find(|e| e["action"] == "pin").unwrap();
    assert_eq!((pin["actor"].as_str(), pin["channel"].as_str()), (Some("anonymous"), Some("pinme")));
    assert!(pin["at"].as_str().unwrap().ends_with('Z'));
    let listed = grpc
        .list_audit(pb::ListAuditRequest { channel: "pinme".into(), page_size: 2, page_token: String::new() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.entries.len(), 2);
    assert_eq!(listed.entries[0].action, "unpin");
    assert!(!listed.next_page_token.is_empty());
    // An open watch would hold the server's graceful shutdown.
    drop((watch, grpc));
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_channel_requests_name_the_field() {
    let server = start("chbad", 1).await;
    let spec = json!({"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 10, "optimizer": {"max_updates": 2}});
    publish(&server, "ok", spec).await;
    let url = |path: &str| format!("{}{path}", server.http);
    use reqwest::Method;
    for (method, path, body, code, field, needle) in [
        (Method::PUT, "/v1/policies/ok/rule", r#"{"rule": "sometimes"}"#, 400, "rule", "\"always\" or \"if_better\""),
        (Method::PUT, "/v1/policies/ok/rule", r#"{"rule": 1}"#, 400, "rule", "must be a string (got integer 1)"),
        (Method::PUT, "/v1/policies/ok/rule", r#"{}"#, 400, "rule", "required"),
        (Method::PUT, "/v1/policies/ok/rule", r#"{"rule": "always", "x": 1}"#, 400, "x", "unknown field"),
        (Method::PUT, "/v1/policies/ok/rule", r#"{"rule""#, 400, "", "not valid JSON"),
        (Method::PUT, "/v1/policies/latest/rule", r#"{"rule": "always"}"#, 400, "channel", "not \"latest\""),
        (
            Method::POST,
            "/v1/policies/ok/pin",
            r#"{"version": "one"}"#,
            400,
            "version",
            "version: must be i64 (got string \"one\")",
        ),
        (Method::POST, "/v1/policies/ok/pin", r#"{"version": 0}"#, 400, "version", "1 or more"),
        (Method::POST, "/v1/policies/ok/pin", r#"{"version": 9}"#, 400, "version", "has no version 9"),
        (Method::POST, "/v1/policies/nobody/pin", r#"{"version": 1}"#, 404, "", "not found"),
        (Method::POST, "/v1/policies/nobody/unpin", "", 404, "", "not found"),
        (Method::GET, "/v1/audit?page_token=abc", "", 400, "page_token", "not a token"),
    ] {
        let (status, e) = send(method.clone(), &url(path), body).await;
        assert_eq!(status, code, "{method} {path} {body}: {e}");
        assert_eq!(e["error"]["field"].as_str().unwrap_or(""), field, "{path} {body}: {e}");
        assert!(e["error"]["message"].as_str().unwrap().contains(needle), "{path} {body}: {e}");
    }
    let mut grpc = server.policies().await;
    let e = grpc
        .set_publish_rule(pb::SetPublishRuleRequest { channel: "ok".into(), rule: "sometimes".into() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("rule: "), "{}", e.message());
    let e = grpc.pin_policy(pb::PinPolicyRequest { channel: "ok".into(), version: 0 }).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("version: "), "{}", e.message());
    let e = grpc.pin_policy(pb::PinPolicyRequest { channel: "no spaces".into(), version: 1 }).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("channel: "), "{}", e.message());
    let e = grpc.get_channel(pb::GetChannelRequest { channel: "nobody".into() }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    // A rule may be set before a channel's first version.
    let c = grpc
        .set_publish_rule(pb::SetPublishRuleRequest { channel: "fresh".into(), rule: "if_better".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((c.rule.as_str(), c.serving_version), ("if_better", 0));
    let (status, _) = get(&url("/v1/policies/fresh")).await;
    assert_eq!(status, 404, "nothing to serve yet");
    server.stop().await;
}
