//! The REST contract: the OpenAPI document and the spec's JSON Schema are
//! generated from the code (`sweep openapi`, `sweep schema`); these tests
//! check the committed schema is that output, that every documented route is
//! served, that every example spec validates, and run schemathesis (pinned,
//! installed by ./scripts/test into target/contract-venv) against the real
//! server.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{SMALL_SPEC, start_with_net, test_settings};
use serde_json::Value;
use sweep::service::NetSettings;
use sweep::service::auth::{Role, new_secret};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The virtual environment with schemathesis (`SWEEP_CONTRACT_VENV`, or
/// target/contract-venv as ./scripts/test makes it).
fn venv() -> Option<PathBuf> {
    let dir =
        std::env::var_os("SWEEP_CONTRACT_VENV").map_or_else(|| root().join("target/contract-venv"), PathBuf::from);
    dir.join("bin/st").exists().then_some(dir)
}

#[test]
fn the_committed_json_schema_is_the_generated_one() {
    let generated = sweep::service::openapi::spec_json_schema(&sweep::service::http::openapi());
    let path = root().join("schema/experiment-spec.schema.json");
    let committed: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(
        committed == generated,
        "schema/experiment-spec.schema.json is stale: run `sweep schema > {}`",
        path.display()
    );
}

#[test]
fn every_example_spec_validates_against_the_schema() {
    let Some(venv) = venv() else {
        eprintln!("SKIPPED: no target/contract-venv (./scripts/test makes it)");
        return;
    };
    let out = Command::new(venv.join("bin/python"))
        .arg(root().join("tests/python/validate_examples.py"))
        .arg(root().join("schema/experiment-spec.schema.json"))
        .arg(root().join("examples"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    // Every example was read, and hand-made bad specs were refused.
    let examples = std::fs::read_dir(root().join("examples")).unwrap().count();
    assert!(text.contains("valid: ") && !text.contains("valid: 0 "), "{text} ({examples} entries in examples/)");
}

/// The router's answer to a path it does not serve.
const FALLBACK: &str = r#"route \"\" not found"#;

async fn admin(server: &common::TestServer) -> String {
    let secret = new_secret().unwrap();
    server.app.store.create_token(&secret, "contract", Role::Admin, &[]).await.unwrap();
    secret
}

/// Every path and method of the document reaches a handler (no route-level
/// 404), and the server serves exactly the document `sweep openapi` prints.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_documented_route_is_served() {
    let server = start_with_net("contract-routes", test_settings(0), NetSettings::default()).await;
    let client = reqwest::Client::new();
    let served: Value = client.get(format!("{}/openapi.json", server.http)).send().await.unwrap().json().await.unwrap();
    assert!(served == sweep::service::http::openapi(), "GET /openapi.json differs from `sweep openapi`");
    let mut operations = 0;
    for (path, item) in served["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            let url = format!("{}{}", server.http, path.replace("{id}", "exp_none").replace("{channel}", "nothing"));
            let request = match method.as_str() {
                "get" => client.get(&url),
                "post" => client.post(&url),
                "put" => client.put(&url),
                other => panic!("{other} {path}: a method this test does not know"),
            };
            let response = request.send().await.unwrap();
            let status = response.status().as_u16();
            let body = response.text().await.unwrap_or_default();
            assert!(
                !(status == 404 && body.contains(FALLBACK)) && status != 405,
                "{method} {path}: not served ({status} {body})"
            );
            assert!(item[method]["operationId"].is_string(), "{method} {path}: no operationId");
            operations += 1;
        }
    }
    assert!(operations >= 38, "{operations} operations");
    // And the router's fallback is what a route-level 404 looks like.
    let missing = client.get(format!("{}/v1/nothing-here", server.http)).send().await.unwrap();
    assert_eq!(missing.status().as_u16(), 404);
    assert!(missing.text().await.unwrap().contains(FALLBACK));
    server.stop().await;
}

/// Schemathesis against the real server (tokens required, one trained
/// experiment so that ids and a channel exist), with a fixed seed and
/// budget: no server error, no undocumented status, header or body, and
/// every schema-violating request refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn schemathesis_finds_no_contract_violation() {
    let Some(venv) = venv() else {
        eprintln!("SKIPPED: no target/contract-venv with schemathesis (./scripts/test makes it)");
        return;
    };
    let net = NetSettings { auth_required: true, ..Default::default() };
    let server = start_with_net("contract-st", test_settings(1), net).await;
    let token = admin(&server).await;
    let spec = SMALL_SPEC.replacen('{', r#"{"policy_channel": "contract", "#, 1);
    let id = common::submit(&server.http, &spec, Some(&token)).await;
    let url = format!("{}/v1/experiments/{id}", server.http);
    for _ in 0..600 {
        let row: Value =
            reqwest::Client::new().get(&url).bearer_auth(&token).send().await.unwrap().json().await.unwrap();
        if row["state"] == "succeeded" {
            break;
        }
        assert!(row["state"] == "queued" || row["state"] == "running", "{row}");
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let dir = common::temp_dir("contract-st");
    let config = dir.join("schemathesis.toml");
    std::fs::write(&config, format!("[parameters]\nid = \"{id}\"\nchannel = \"contract\"\n")).unwrap();
    let out = Command::new(venv.join("bin/st"))
        .arg("--config-file")
        .arg(&config)
        .args(["run", &format!("{}/openapi.json", server.http)])
        .args(["--header", &format!("Authorization: Bearer {token}")])
        .args(["--exclude-tag", "dashboard"])
        .args(["--checks", CHECKS])
        .args(["--max-examples", "25", "--seed", "1", "--workers", "2", "--no-color"])
        .current_dir(&dir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "schemathesis found failures:\n{text}\n{}", String::from_utf8_lossy(&out.stderr));
    server.stop().await;
}

/// Every check but `positive_data_acceptance` (a spec can be valid by the
/// schema and still break a rule between fields, e.g. `agents` above the
/// map's cells) and the checks that need several users.
const CHECKS: &str = "not_a_server_error,status_code_conformance,content_type_conformance,\
response_headers_conformance,response_schema_conformance,negative_data_rejection,\
missing_required_header,unsupported_method,use_after_free,ensure_resource_availability,ignored_auth";
