//! Tokens and roles with `--auth required`, over REST and gRPC alike; the
//! browser checks (Host, Origin, content type, CSRF); rate limits; and the
//! refusal to run open on a network address.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::time::Duration;

use common::{start_with_net, test_settings};
use serde_json::Value;
use sweep::service::NetSettings;
use sweep::service::auth::{Role, new_secret};
use sweep::service::grpc::pb;
use tonic::Code;

const SPEC: &str = r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {"max_updates": 20}}"#;

fn required() -> NetSettings {
    NetSettings { auth_required: true, ..Default::default() }
}

async fn token(server: &common::TestServer, role: Role, channels: &[&str]) -> (String, String) {
    let secret = new_secret().unwrap();
    let channels: Vec<String> = channels.iter().map(|c| c.to_string()).collect();
    let row = server.app.store.create_token(&secret, &format!("{role}-test"), role, &channels).await.unwrap();
    (secret, row.id)
}

async fn rest(method: &str, url: &str, token: Option<&str>, body: Option<&str>) -> (u16, Value) {
    let client = reqwest::Client::new();
    let mut req = match method {
        "POST" => client.post(url).header("content-type", "application/json").body(body.unwrap_or("").to_string()),
        _ => client.get(url),
    };
    if let Some(t) = token {
        req = req.bearer_auth(t);
    }
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

fn authed<T>(message: T, token: Option<&str>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    if let Some(t) = token {
        r.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    r
}

fn create(spec: &str) -> pb::CreateExperimentRequest {
    pb::CreateExperimentRequest { spec_json: spec.into(), request_id: String::new() }
}

fn get_policy(channel: &str) -> pb::GetPolicyRequest {
    pb::GetPolicyRequest { target: Some(pb::get_policy_request::Target::Channel(channel.into())), version: 0 }
}

fn act(channel: &str) -> pb::ActRequest {
    pb::ActRequest {
        channel: channel.into(),
        rows: vec!["#..".into(), "...".into(), "..#".into()],
        positions: vec![pb::Position { x: 1, y: 1 }],
        ..Default::default()
    }
}

/// The final state of an experiment, read from the store.
async fn finished(server: &common::TestServer, id: &str) -> String {
    for _ in 0..600 {
        let state = server.app.store.get_experiment(id).await.unwrap().state;
        if state.is_final() {
            return state.as_str().to_string();
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("{id} did not finish in time");
}

fn with_channel(channel: &str) -> String {
    SPEC.replacen('{', &format!("{{\"policy_channel\": \"{channel}\", "), 1)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn roles_decide_what_each_token_may_do_over_both_transports() {
    let server = start_with_net("auth-roles", test_settings(1), required()).await;
    let (operator, _) = token(&server, Role::Operator, &[]).await;
    let (robot, _) = token(&server, Role::Robot, &["field-a"]).await;
    let (viewer, _) = token(&server, Role::Viewer, &[]).await;
    let (admin, _) = token(&server, Role::Admin, &[]).await;
    let url = format!("{}/v1/experiments", server.http);

    // Health stays open; everything else needs a token.
    assert_eq!(rest("GET", &format!("{}/readyz", server.http), None, None).await.0, 200);
    let (status, body) = rest("POST", &url, None, Some(SPEC)).await;
    assert_eq!((status, body["error"]["code"].as_str()), (401, Some("unauthenticated")), "{body}");
    assert_eq!(rest("GET", &url, None, None).await.0, 401);
    assert_eq!(rest("POST", &url, Some("swp_not-a-token"), Some(SPEC)).await.0, 401);
    let mut exp = server.experiments().await;
    let status = exp.create_experiment(authed(create(SPEC), None)).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");

    // The operator submits (two channels); the robot may not.
    let (status, a) = rest("POST", &url, Some(&operator), Some(&with_channel("field-a"))).await;
    assert_eq!(status, 201, "{a}");
    let b =
        exp.create_experiment(authed(create(&with_channel("field-b")), Some(&operator))).await.unwrap().into_inner();
    let (status, body) = rest("POST", &url, Some(&robot), Some(SPEC)).await;
    assert_eq!((status, body["error"]["code"].as_str()), (403, Some("permission_denied")), "{body}");
    let status = exp.create_experiment(authed(create(SPEC), Some(&robot))).await.unwrap_err();
    assert_eq!(status.code(), Code::PermissionDenied);
    assert_eq!(finished(&server, a["id"].as_str().unwrap()).await, "succeeded");
    assert_eq!(finished(&server, &b.id).await, "succeeded");

    // The robot fetches and acts on its channel, nowhere else, reads nothing.
    let policy_url = |ch: &str| format!("{}/v1/policies/{ch}", server.http);
    assert_eq!(rest("GET", &policy_url("field-a"), Some(&robot), None).await.0, 200);
    assert_eq!(rest("GET", &policy_url("field-b"), Some(&robot), None).await.0, 403);
    assert_eq!(rest("GET", &policy_url("latest"), Some(&robot), None).await.0, 403);
    let act_body = r##"{"rows": ["#..", "...", "..#"], "positions": [[1, 1]]}"##;
    assert_eq!(rest("POST", &format!("{}/act", policy_url("field-a")), Some(&robot), Some(act_body)).await.0, 200);
    assert_eq!(rest("POST", &format!("{}/act", policy_url("field-b")), Some(&robot), Some(act_body)).await.0, 403);
    assert_eq!(rest("GET", &url, Some(&robot), None).await.0, 403);
    let mut pol = server.policies().await;
    pol.get_policy(authed(get_policy("field-a"), Some(&robot))).await.unwrap();
    pol.act(authed(act("field-a"), Some(&robot))).await.unwrap();
    let status = pol.get_policy(authed(get_policy("field-b"), Some(&robot))).await.unwrap_err();
    assert_eq!(status.code(), Code::PermissionDenied, "{status:?}");
    let status = pol.act(authed(act("field-b"), Some(&robot))).await.unwrap_err();
    assert_eq!(status.code(), Code::PermissionDenied);
    let watch = pb::WatchPolicyRequest { channel: "field-b".into() };
    assert_eq!(pol.watch_policy(authed(watch, Some(&robot))).await.unwrap_err().code(), Code::PermissionDenied);
    let status = exp.list_experiments(authed(pb::ListExperimentsRequest::default(), Some(&robot))).await.unwrap_err();
    assert_eq!(status.code(), Code::PermissionDenied);
    let pin = pb::PinPolicyRequest { channel: "field-a".into(), version: 1 };
    assert_eq!(pol.pin_policy(authed(pin.clone(), Some(&robot))).await.unwrap_err().code(), Code::PermissionDenied);

    // A viewer reads everything and changes nothing; the audit is the admin's.
    assert_eq!(rest("GET", &url, Some(&viewer), None).await.0, 200);
    assert_eq!(rest("GET", &policy_url("field-b"), Some(&viewer), None).await.0, 200);
    assert_eq!(rest("GET", &format!("{}/metrics", server.http), Some(&viewer), None).await.0, 200);
    assert_eq!(rest("POST", &url, Some(&viewer), Some(SPEC)).await.0, 403);
    assert_eq!(pol.pin_policy(authed(pin.clone(), Some(&viewer))).await.unwrap_err().code(), Code::PermissionDenied);
    assert_eq!(rest("GET", &format!("{}/v1/audit", server.http), Some(&operator), None).await.0, 403);
    pol.pin_policy(authed(pin, Some(&operator))).await.unwrap();
    let (status, audit) = rest("GET", &format!("{}/v1/audit", server.http), Some(&admin), None).await;
    assert_eq!(status, 200, "{audit}");
    let pins: Vec<&Value> = audit["entries"].as_array().unwrap().iter().filter(|e| e["action"] == "pin").collect();
    assert!(pins[0]["actor"].as_str().unwrap().starts_with("operator-test (tok_"), "{audit}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_token_is_refused_within_a_second() {
    let server = start_with_net("auth-revoke", test_settings(0), required()).await;
    let (operator, id) = token(&server, Role::Operator, &[]).await;
    let url = format!("{}/v1/experiments", server.http);
    assert_eq!(rest("POST", &url, Some(&operator), Some(SPEC)).await.0, 201);
    server.app.store.revoke_token(&id).await.unwrap();
    tokio::time::sleep(Duration::from_millis(1100)).await;
    assert_eq!(rest("POST", &url, Some(&operator), Some(SPEC)).await.0, 401);
    let mut exp = server.experiments().await;
    assert_eq!(
        exp.create_experiment(authed(create(SPEC), Some(&operator))).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let (status, audit) = {
        let (admin, _) = token(&server, Role::Admin, &[]).await;
        rest("GET", &format!("{}/v1/audit", server.http), Some(&admin), None).await
    };
    assert_eq!(status, 200);
    let actions: Vec<&str> = audit["entries"].as_array().unwrap().iter().filter_map(|e| e["action"].as_str()).collect();
    assert!(actions.contains(&"token_create") && actions.contains(&"token_revoke"), "{actions:?}");
    server.stop().await;
}

/// The requests a hostile web page can make a browser send: another Host
/// (DNS rebinding), another Origin, `text/plain` JSON, a form without its
/// CSRF token. All refused; the dashboard's own form works.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cross_site_requests_are_refused() {
    let net = NetSettings { allowed_hosts: Some(vec!["127.0.0.1".into(), "localhost".into()]), ..Default::default() };
    let server = start_with_net("auth-browser", test_settings(0), net).await;
    let client = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap();
    let url = format!("{}/v1/experiments", server.http);
    let r = client.get(format!("{}/", server.http)).header("host", "evil.example:8080").send().await.unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let r = client
        .post(&url)
        .header("origin", "http://evil.example")
        .header("content-type", "application/json")
        .body(SPEC)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let r = client.post(&url).header("content-type", "text/plain").body(SPEC).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 415);
    assert!(r.text().await.unwrap().contains("application/json"));
    let r = client.post(&url).body(SPEC).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 415, "no content type at all");
    let form = [("spec", SPEC)];
    assert_eq!(client.post(format!("{}/submit", server.http)).form(&form).send().await.unwrap().status().as_u16(), 403);
    let r = client.post(&url).header("content-type", "application/json").body(SPEC).send().await.unwrap();
    let id = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let cancel = format!("{}/experiments/{id}/cancel", server.http);
    assert_eq!(client.post(&cancel).send().await.unwrap().status().as_u16(), 403);
    let r = client
        .post(&cancel)
        .header("content-type", "text/plain")
        .header("origin", "http://evil.example")
        .body("x")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    assert_eq!(server.app.store.get_experiment(&id).await.unwrap().state.as_str(), "queued");
    // The page's own form, with its token, from the page's origin.
    let page = client.get(format!("{}/experiments/{id}", server.http)).send().await.unwrap().text().await.unwrap();
    let csrf = page.split("name=\"csrf\" value=\"").nth(1).and_then(|v| v.split('"').next()).unwrap();
    let r = client.post(&cancel).header("origin", server.http.clone()).form(&[("csrf", csrf)]).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 303);
    assert_eq!(server.app.store.get_experiment(&id).await.unwrap().state.as_str(), "cancelled");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_signs_in_with_a_token_and_a_strict_cookie() {
    let server = start_with_net("auth-login", test_settings(0), required()).await;
    let (viewer, _) = token(&server, Role::Viewer, &[]).await;
    let client = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap();
    let r = client.get(format!("{}/experiments/x", server.http)).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 303);
    assert_eq!(r.headers()["location"], "/login?next=/experiments/x");
    let r =
        client.post(format!("{}/login", server.http)).form(&[("token", "nope"), ("next", "/")]).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 401);
    let r = client
        .post(format!("{}/login", server.http))
        .form(&[("token", viewer.as_str()), ("next", "//evil.example/")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 303);
    assert_eq!(r.headers()["location"], "/", "no redirect off the site");
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
    let session = cookie.split(';').next().unwrap().to_string();
    let r = client.get(format!("{}/", server.http)).header("cookie", &session).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    // A viewer's session cannot submit, even with the form's token.
    let r = client
        .post(format!("{}/submit", server.http))
        .header("cookie", &session)
        .form(&[("spec", SPEC)])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submissions_beyond_the_rate_limit_are_told_when_to_retry() {
    // One write in the burst, the next one 10 s later: the test's writes
    // after the first all fall within that.
    let rates =
        sweep::service::access::RateLimits { submit_per_second: 0.1, act_per_second: 1000.0, ..Default::default() };
    let server = start_with_net("auth-rate", test_settings(0), NetSettings { rates, ..Default::default() }).await;
    let url = format!("{}/v1/experiments", server.http);
    let mut statuses = Vec::new();
    for _ in 0..3 {
        statuses.push(rest("POST", &url, None, Some(SPEC)).await.0);
    }
    assert_eq!(statuses, [201, 429, 429], "a burst of two seconds' worth, at least one");
    let r =
        reqwest::Client::new().post(&url).header("content-type", "application/json").body(SPEC).send().await.unwrap();
    assert!(r.headers().get("retry-after").is_some());
    let mut exp = server.experiments().await;
    let status = exp.create_experiment(authed(create(SPEC), None)).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    // Every other write shares the rate: each is a durable transaction too.
    let (_, listed) = rest("GET", &url, None, None).await;
    let id = listed["experiments"][0]["id"].as_str().unwrap().to_string();
    let (status, body) = rest("POST", &format!("{url}/{id}/cancel"), None, None).await;
    assert_eq!(status, 429, "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("--rate-submit"), "{body}");
    let cancel = authed(pb::CancelExperimentRequest { id: id.clone() }, None);
    assert_eq!(exp.cancel_experiment(cancel).await.unwrap_err().code(), Code::ResourceExhausted);
    let mut policies = server.policies().await;
    let pin = authed(pb::PinPolicyRequest { channel: "c".into(), version: 1 }, None);
    assert_eq!(policies.pin_policy(pin).await.unwrap_err().code(), Code::ResourceExhausted);
    // Reads are not metered.
    assert_eq!(rest("GET", &format!("{url}/{id}"), None, None).await.0, 200);
    server.stop().await;
}

/// Random well-formed tokens cost a database query each: past a burst, an
/// address sending unknown ones is told to wait, over both transports and
/// the sign-in form, while a token known to be valid is still looked up.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_address_guessing_tokens_is_slowed_down() {
    // Almost no refill: the burst of 20 is all there is during the test.
    let rates = sweep::service::access::RateLimits { unknown_tokens_per_second: 0.01, ..Default::default() };
    let server = start_with_net("auth-guessing", test_settings(0), NetSettings { rates, ..required() }).await;
    let (known, _) = token(&server, Role::Viewer, &[]).await;
    let url = format!("{}/v1/experiments", server.http);
    assert_eq!(rest("GET", &url, Some(&known), None).await.0, 200);
    let mut statuses = Vec::new();
    for _ in 0..25 {
        statuses.push(rest("GET", &url, Some(&new_secret().unwrap()), None).await.0);
    }
    assert_eq!(statuses, [[401; 20].as_slice(), &[429; 5]].concat(), "the burst, then refusals");
    let mut exp = server.experiments().await;
    let status = exp
        .list_experiments(authed(pb::ListExperimentsRequest::default(), Some(&new_secret().unwrap())))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("--rate-unknown-tokens"), "{status:?}");
    let login = reqwest::Client::new()
        .post(format!("{}/login", server.http))
        .form(&[("token", new_secret().unwrap().as_str()), ("next", "/")])
        .send()
        .await
        .unwrap();
    assert_eq!(login.status().as_u16(), 429, "the sign-in form counts too");
    assert!(login.headers().get("retry-after").is_some());
    // Past its one-second cache the known token is looked up again, and
    // served although its address has no allowance left.
    tokio::time::sleep(Duration::from_millis(1200)).await;
    assert_eq!(rest("GET", &url, Some(&known), None).await.0, 200, "a known token is not locked out");
    server.stop().await;
}

#[test]
fn auth_off_on_a_network_address_refuses_to_start() {
    let bin = env!("CARGO_BIN_EXE_sweep");
    let dir = std::env::temp_dir().join(format!("sweep-auth-off-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("sweep.db");
    let out = std::process::Command::new(bin)
        .args(["serve", "--db", db.to_str().unwrap(), "--http", "0.0.0.0:0", "--grpc", "127.0.0.1:0", "--auth", "off"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--insecure"), "{stderr}");
    // With --insecure it starts, and says so loudly.
    let mut child = std::process::Command::new(bin)
        .args(["serve", "--db", db.to_str().unwrap(), "--http", "0.0.0.0:0", "--grpc", "127.0.0.1:0", "--auth", "off"])
        .args(["--insecure", "--workers", "1"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut seen = String::new();
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while std::time::Instant::now() < deadline && !seen.contains("sweep serving") {
        let mut line = String::new();
        if std::io::BufRead::read_line(&mut stderr, &mut line).unwrap_or(0) == 0 {
            break;
        }
        seen.push_str(&line);
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(seen.contains("AUTHENTICATION IS OFF"), "{seen}");
    assert!(seen.contains("sweep serving"), "{seen}");
}

/// The robot example, given its token, runs what its channel serves when
/// the signature verifies against the trusted key, and refuses it under any
/// other key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_robot_example_uses_its_token_and_refuses_an_untrusted_signature() {
    let server = start_with_net("auth-robot", test_settings(1), required()).await;
    let (operator, _) = token(&server, Role::Operator, &[]).await;
    let (robot, _) = token(&server, Role::Robot, &["field-r"]).await;
    let url = format!("{}/v1/experiments", server.http);
    let (status, created) = rest("POST", &url, Some(&operator), Some(&with_channel("field-r"))).await;
    assert_eq!(status, 201, "{created}");
    assert_eq!(finished(&server, created["id"].as_str().unwrap()).await, "succeeded");
    let (_, keys) = rest("GET", &format!("{}/v1/keys", server.http), Some(&robot), None).await;
    let key = keys["keys"][0]["public_key"].as_str().expect("a public key").to_string();

    let bin = robot_example();
    let run = |trusted: String| {
        let mut child = std::process::Command::new(&bin)
            .args([server.grpc.as_str(), "field-r", trusted.as_str()])
            .env("SWEEP_TOKEN", &robot)
            .stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let stderr = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufRead::lines(std::io::BufReader::new(stderr)).map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let mut seen = Vec::new();
        let deadline = std::time::Instant::now() + Duration::from_secs(15);
        while let Some(left) = deadline.checked_duration_since(std::time::Instant::now())
            && let Ok(line) = rx.recv_timeout(left)
        {
            let decided = line.contains("now running") || line.contains("refusing");
            seen.push(line);
            if decided {
                break;
            }
        }
        child.kill().unwrap();
        child.wait().unwrap();
        seen.join("\n")
    };
    let trusted = run(key);
    assert!(trusted.contains("now running field-r@1"), "{trusted}");
    // The Ed25519 base point: a valid public key that signed nothing here.
    let other = run("5866666666666666666666666666666666666666666666666666666666666666".into());
    assert!(other.contains("refusing field-r@1") && !other.contains("now running"), "{other}");
    server.stop().await;
}

/// `target/<profile>/examples/robot`, brought up to date first (a focused
/// test run does not build examples; after a full build this is a no-op).
fn robot_example() -> std::path::PathBuf {
    let bin_dir = std::path::Path::new(env!("CARGO_BIN_EXE_sweep")).parent().unwrap().to_path_buf();
    // Without the variables cargo sets for a test process: build scripts
    // that watch them (ring's watches CARGO_MANIFEST_DIR, CARGO_PKG_* and
    // OUT_DIR) would otherwise see a change and rebuild half the dependency
    // tree, twice per run.
    let mut build = std::process::Command::new(env!("CARGO"));
    for (name, _) in std::env::vars_os() {
        let name = name.to_string_lossy().into_owned();
        if (name.starts_with("CARGO_") && !matches!(name.as_str(), "CARGO_HOME" | "CARGO_TARGET_DIR"))
            || name == "OUT_DIR"
        {
            build.env_remove(name);
        }
    }
    let status = build.args(["build", "--profile", "test", "--example", "robot", "--quiet"]).status().unwrap();
    assert!(status.success(), "building examples/robot.rs");
    bin_dir.join("examples").join("robot")
}

/// An operator limited to a channel publishes there only: no submission
/// without a channel or to another, no sweep, no cancel of another channel's
/// experiment; it still reads everything.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_channel_limited_operator_cannot_publish_elsewhere() {
    let server = start_with_net("auth-limited", test_settings(0), required()).await;
    let (limited, _) = token(&server, Role::Operator, &["team-a"]).await;
    let (other, _) = token(&server, Role::Operator, &[]).await;
    let url = format!("{}/v1/experiments", server.http);
    assert_eq!(rest("POST", &url, Some(&limited), Some(&with_channel("team-a"))).await.0, 201);
    let (status, body) = rest("POST", &url, Some(&limited), Some(SPEC)).await;
    assert_eq!(status, 403, "no channel would publish to a new one: {body}");
    assert_eq!(rest("POST", &url, Some(&limited), Some(&with_channel("team-b"))).await.0, 403);
    let sweep = r#"{"map": "thesis-3x3", "runs": 1, "sweep": {"grid": {"beta": [0.9, 0.95]}}}"#;
    assert_eq!(rest("POST", &format!("{}/v1/sweeps", server.http), Some(&limited), Some(sweep)).await.0, 403);
    let (_, theirs) = rest("POST", &url, Some(&other), Some(&with_channel("team-b"))).await;
    let cancel = format!("{url}/{}/cancel", theirs["id"].as_str().unwrap());
    assert_eq!(rest("POST", &cancel, Some(&limited), None).await.0, 403);
    let mut exp = server.experiments().await;
    let req = pb::CancelExperimentRequest { id: theirs["id"].as_str().unwrap().into() };
    assert_eq!(
        exp.cancel_experiment(authed(req.clone(), Some(&limited))).await.unwrap_err().code(),
        Code::PermissionDenied
    );
    assert_eq!(rest("GET", &format!("{url}/{}", theirs["id"].as_str().unwrap()), Some(&limited), None).await.0, 200);
    // Act reads: another channel's is answered alike over both transports
    // (nothing is published there yet).
    let act_body = r##"{"rows": ["#..", "...", "..#"], "positions": [[1, 1]]}"##;
    let act_url = format!("{}/v1/policies/team-b/act", server.http);
    assert_eq!(rest("POST", &act_url, Some(&limited), Some(act_body)).await.0, 404);
    let mut policies = server.policies().await;
    assert_eq!(policies.act(authed(act("team-b"), Some(&limited))).await.unwrap_err().code(), Code::NotFound);
    assert_eq!(rest("POST", &cancel, Some(&other), None).await.0, 200);
    server.stop().await;
}

/// A WatchPolicy stream opened with a token ends when the token is revoked.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn revoking_a_token_ends_its_open_streams() {
    let server = start_with_net("auth-stream", test_settings(1), required()).await;
    let (operator, _) = token(&server, Role::Operator, &[]).await;
    let (robot, robot_id) = token(&server, Role::Robot, &["field-s"]).await;
    let url = format!("{}/v1/experiments", server.http);
    let (_, created) = rest("POST", &url, Some(&operator), Some(&with_channel("field-s"))).await;
    assert_eq!(finished(&server, created["id"].as_str().unwrap()).await, "succeeded");
    let mut pol = server.policies().await;
    let watch = pb::WatchPolicyRequest { channel: "field-s".into() };
    let mut stream = pol.watch_policy(authed(watch, Some(&robot))).await.unwrap().into_inner();
    assert_eq!(stream.message().await.unwrap().unwrap().version, 1);
    server.app.store.revoke_token(&robot_id).await.unwrap();
    let ended = tokio::time::timeout(Duration::from_secs(5), stream.message()).await.expect("the stream ended in time");
    assert_eq!(ended.unwrap_err().code(), Code::Unauthenticated);

    // WatchExperiment too, on a run that keeps sending progress.
    let long = r#"{"map": "thesis-8x8", "runs": 1, "optimizer": {"max_updates": 100000, "gradient_tolerance": 0}}"#;
    let (_, running) = rest("POST", &url, Some(&operator), Some(long)).await;
    let (viewer, viewer_id) = token(&server, Role::Viewer, &[]).await;
    let mut exp = server.experiments().await;
    let watch = pb::WatchExperimentRequest { id: running["id"].as_str().unwrap().into() };
    let mut events = exp.watch_experiment(authed(watch, Some(&viewer))).await.unwrap().into_inner();
    assert!(events.message().await.unwrap().is_some());
    server.app.store.revoke_token(&viewer_id).await.unwrap();
    let end = tokio::time::timeout(Duration::from_secs(8), async {
        loop {
            match events.message().await {
                Ok(Some(_)) => continue,
                other => return other,
            }
        }
    })
    .await
    .expect("the watch ended in time");
    assert_eq!(end.unwrap_err().code(), Code::Unauthenticated);
    server.stop().await;
}

/// Another port of the same host is another origin.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_on_another_port_is_another_origin() {
    let server = start_with_net("auth-port", test_settings(0), NetSettings::default()).await;
    let url = format!("{}/v1/experiments", server.http);
    let client = reqwest::Client::new();
    let post = |origin: &str| {
        client.post(&url).header("origin", origin).header("content-type", "application/json").body(SPEC).send()
    };
    assert_eq!(post("http://127.0.0.1:1").await.unwrap().status().as_u16(), 403);
    assert_eq!(post(&server.http).await.unwrap().status().as_u16(), 201, "the server's own pages");
    let empty = client.post(format!("{url}/x/cancel")).header("origin", "http://127.0.0.1:1").send().await.unwrap();
    assert_eq!(empty.status().as_u16(), 403, "an empty cross-origin POST");
    server.stop().await;
}

/// A worker node, tokens required: its probes and metrics answer without a
/// token (Prometheus and the kubelet scrape them), and it serves nothing
/// else; an API node's metrics still want a viewer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_node_serves_open_probes_and_nothing_else() {
    use sweep::service::{JobSettings, NodeRole};
    let location = common::fresh_store(common::Backend::Postgres, "worker-probes").await;
    let worker =
        common::start_on(&location, JobSettings { role: NodeRole::Worker, ..test_settings(1) }, required()).await;
    let api = common::start_on(&location, JobSettings { role: NodeRole::Api, ..test_settings(0) }, required()).await;
    for path in ["/healthz", "/readyz", "/metrics"] {
        let status = reqwest::get(format!("{}{path}", worker.http)).await.unwrap().status();
        assert_eq!(status, 200, "{path}");
    }
    for path in ["/v1/experiments", "/", "/openapi.json"] {
        let status = reqwest::get(format!("{}{path}", worker.http)).await.unwrap().status();
        assert_eq!(status, 404, "{path}");
    }
    assert_eq!(reqwest::get(format!("{}/metrics", api.http)).await.unwrap().status(), 401);
    // gRPC: the caller is checked first, then there is nothing to call.
    let (admin, _) = token(&worker, Role::Admin, &[]).await;
    let mut grpc = worker.experiments().await;
    let get = || pb::GetExperimentRequest { id: "x".into() };
    assert_eq!(grpc.get_experiment(authed(get(), None)).await.unwrap_err().code(), Code::Unauthenticated);
    assert_eq!(grpc.get_experiment(authed(get(), Some(&admin))).await.unwrap_err().code(), Code::Unimplemented);
    worker.stop().await;
    api.stop().await;
}
