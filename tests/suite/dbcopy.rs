//! `sweep db copy`: a SQLite database with 100 experiments (trained,
//! queued, cancelled, in a sweep), tokens, pins and audit moves to a real
//! PostgreSQL with the CLI, and the API answers the same before and after.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use common::post_ok as post;

use std::process::Command;

use common::{Backend, fresh_store, start_on, test_settings, watch_to_end};
use serde_json::Value;
use sweep::service::NetSettings;
use sweep::service::auth::Role;

async fn get(base: &str, path: &str) -> Value {
    let r = reqwest::get(format!("{base}{path}")).await.unwrap();
    assert!(r.status().is_success(), "{path}: {}", r.status());
    r.json().await.unwrap()
}

/// Everything a client can read, as JSON: every experiment (all pages),
/// its curve and evaluation, the sweep, the channels, policies and audit.
async fn answers(base: &str, sweep_id: &str) -> Vec<Value> {
    let mut out = Vec::new();
    let mut token = String::new();
    let mut ids = Vec::new();
    loop {
        let page = get(base, &format!("/v1/experiments?page_size=30&page_token={token}")).await;
        for e in page["experiments"].as_array().unwrap() {
            ids.push(e["id"].as_str().unwrap().to_string());
        }
        out.push(page.clone());
        token = page["next_page_token"].as_str().unwrap_or_default().to_string();
        if token.is_empty() {
            break;
        }
    }
    assert_eq!(ids.len(), 100);
    for id in ids {
        let exp = get(base, &format!("/v1/experiments/{id}")).await;
        if exp["state"] == "succeeded" {
            out.push(get(base, &format!("/v1/experiments/{id}/curve")).await);
            out.push(get(base, &format!("/v1/experiments/{id}/evaluation")).await);
        }
        out.push(exp);
    }
    out.push(get(base, &format!("/v1/sweeps/{sweep_id}")).await);
    out.push(get(base, "/v1/channels").await);
    out.push(get(base, "/v1/channels/field").await);
    out.push(get(base, "/v1/policies/field").await);
    out.push(get(base, "/v1/policies/field@1").await);
    out.push(get(base, "/v1/keys").await);
    out.push(get(base, "/v1/audit?page_size=100").await);
    out
}

fn copy(from: &str, to: &str) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_sweep"))
        .args(["db", "copy", "--from", from, "--to", to, "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "sweep db copy failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hundred_experiments_move_to_postgres_and_read_the_same() {
    let sqlite = fresh_store(Backend::Sqlite, "copy-from").await;
    let server = start_on(&sqlite, test_settings(1), NetSettings::default()).await;
    let trained = r#"{"map": "thesis-3x3", "runs": 2, "evaluation_episodes": 20, "optimizer": {"max_updates": 8}, "policy_channel": "field"}"#;
    for _ in 0..3 {
        let created = post(&server.http, "/v1/experiments", trained).await;
        watch_to_end(&server, created["id"].as_str().unwrap()).await;
    }
    server.app.pin("tester", "field", 2).await.unwrap();
    server.stop().await;
    // The rest stay queued (no worker), some cancelled, three in a sweep.
    let server = start_on(&sqlite, test_settings(0), NetSettings::default()).await;
    let sweep = post(
        &server.http,
        "/v1/sweeps",
        r#"{"map": "thesis-3x3", "runs": 1, "sweep": {"grid": {"beta": [0.1, 0.5, 0.9]}}}"#,
    )
    .await;
    let sweep_id = sweep["id"].as_str().unwrap().to_string();
    for i in 0..94 {
        let e =
            post(&server.http, "/v1/experiments", &format!(r#"{{"map": "thesis-3x3", "runs": 1, "name": "e{i}"}}"#))
                .await;
        if i % 5 == 0 {
            post(&server.http, &format!("/v1/experiments/{}/cancel", e["id"].as_str().unwrap()), "").await;
        }
    }
    let secret = format!("swp_{}", "c".repeat(64));
    server.app.store.create_token(&secret, "rover-7", Role::Robot, &["field".to_string()]).await.unwrap();
    let before = answers(&server.http, &sweep_id).await;
    server.stop().await;

    let postgres = fresh_store(Backend::Postgres, "copy-to").await;
    let report = copy(&sqlite, &postgres);
    let rows = |table: &str| {
        report["tables"].as_array().unwrap().iter().find(|t| t["table"] == table).unwrap()["rows"].as_u64().unwrap()
    };
    assert_eq!(rows("experiments"), 100);
    assert_eq!(rows("runs"), 103);
    assert_eq!(rows("tokens"), 1);
    assert!(rows("checkpoints") >= 6 && rows("curve_points") >= 48 && rows("audit") >= 4, "{report}");

    let server = start_on(&postgres, test_settings(0), NetSettings::default()).await;
    let after = answers(&server.http, &sweep_id).await;
    assert_eq!(before.len(), after.len());
    for (b, a) in before.iter().zip(&after) {
        assert_eq!(b, a);
    }
    assert!(server.app.store.token_by_secret(&secret).await.unwrap().is_some());
    // New writes continue after the copied ones (ids, versions, audit).
    let created = post(&server.http, "/v1/experiments", r#"{"map": "thesis-3x3", "runs": 1}"#).await;
    assert_eq!(created["state"], "queued");
    server.app.unpin("tester", "field").await.unwrap();
    server.stop().await;

    // A copy refuses a destination that holds anything.
    let out = Command::new(env!("CARGO_BIN_EXE_sweep"))
        .args(["db", "copy", "--from", &sqlite, "--to", &postgres])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not empty"), "{}", String::from_utf8_lossy(&out.stderr));

    // And back again, for a backup: the same checksums for the unchanged tables.
    let back = fresh_store(Backend::Sqlite, "copy-back").await;
    let report_back = copy(&postgres, &back);
    let sum = |r: &Value, table: &str| {
        r["tables"].as_array().unwrap().iter().find(|t| t["table"] == table).unwrap()["sha256"].clone()
    };
    for table in ["checkpoints", "curve_points", "policies", "tokens", "signing_keys"] {
        assert_eq!(sum(&report, table), sum(&report_back, table), "{table}");
    }
}
