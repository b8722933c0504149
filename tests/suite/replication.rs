//! Acknowledged means on two disks: with `--require-synchronous-standby`,
//! a PostgreSQL primary and a synchronous streaming standby (real servers,
//! started here), every acknowledged submission and finished result
//! survives the loss of the primary's whole folder; without the standby
//! nothing is acknowledged, within the write timeout, and nothing hangs.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::child::{Server, get, post, request, start, wait_for};
use common::pgnode::PgNode;
use serde_json::Value;

/// The primary names its standby as synchronous; the standby is called
/// that through its cluster name, which its WAL receiver reports.
fn replicated_pair(tag: &str) -> (PgNode, PgNode) {
    let primary = PgNode::primary(&format!("{tag}-primary"), &["synchronous_standby_names=standby1"]);
    let standby = PgNode::standby_of(&primary, &format!("{tag}-standby"), &["cluster_name=standby1"]);
    create_database(&primary, "sweep");
    (primary, standby)
}

fn create_database(node: &PgNode, name: &str) {
    execute(node, &format!("CREATE DATABASE \"{name}\""));
}

/// One statement on `node`'s maintenance database.
fn execute(node: &PgNode, sql: &str) {
    let (url, sql) = (node.url("postgres"), sql.to_string());
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap().block_on(async move {
        use sqlx::Connection;
        let mut c = sqlx::PgConnection::connect(&url).await.expect("connect to the primary");
        sqlx::query(&sql).execute(&mut c).await.unwrap_or_else(|e| panic!("{sql}: {e}"));
    });
}

/// `sweep serve` that is expected to refuse to start: its exit status and stderr.
fn refused_start(db: &str, extra: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sweep"))
        .args(["serve", "--db", db, "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0", "--workers", "1"])
        .args(extra)
        .stdin(Stdio::null())
        .output()
        .expect("run sweep serve");
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn submit(server: &Server, spec: &str, key: &str) -> (u16, Value) {
    request("POST", &format!("{}/v1/experiments", server.http), Some(spec), &[("idempotency-key", key)])
}

fn ready(server: &Server) -> u16 {
    request("GET", &format!("{}/readyz", server.http), None, &[]).0
}

#[test]
fn acknowledged_work_survives_the_loss_of_the_primary_disk() {
    let (mut primary, standby) = replicated_pair("disk");
    let flag = "--require-synchronous-standby";
    let first = start(&primary.url("sweep"), &[flag]);
    let trained = r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 50, "optimizer": {"max_updates": 30}, "policy_channel": "field"}"#;
    let finished = post(&format!("{}/v1/experiments", first.http), trained)["id"].as_str().unwrap().to_string();
    let done = wait_for(&first, &finished, "the first experiment", |e| e["state"] == "succeeded");
    let evaluation = get(&format!("{}/v1/experiments/{finished}/evaluation", first.http));
    let policy = get(&format!("{}/v1/policies/field", first.http));
    assert!(policy["sha256"].is_string(), "{policy}");
    let queued: Vec<String> = (0..12)
        .map(|n| {
            let spec =
                format!(r#"{{"map": "thesis-6x6", "runs": 2, "seed": {n}, "optimizer": {{"max_updates": 5000}}}}"#);
            let (status, body) = submit(&first, &spec, &format!("k{n}"));
            assert_eq!(status, 201, "{body}");
            body["id"].as_str().unwrap().to_string()
        })
        .collect();

    // The primary's disk fails: the server and its folder are gone at once.
    first.kill();
    primary.lose_disk();
    assert!(!primary.dir.exists());
    standby.promote();

    // The promoted standby has no standby of its own, so a node that
    // requires one refuses to start, and says why.
    let (started, stderr) = refused_start(&standby.url("sweep"), &[flag]);
    assert!(!started && stderr.contains("synchronous_standby_names"), "{stderr}");

    // Run on it without the requirement (the operator's choice until a new
    // standby is attached): everything acknowledged is there.
    let second = start(&standby.url("sweep"), &[]);
    let after = get(&format!("{}/v1/experiments/{finished}", second.http));
    assert_eq!(after["state"], "succeeded", "{after}");
    assert_eq!(after["summary"], done["summary"]);
    assert_eq!(get(&format!("{}/v1/experiments/{finished}/evaluation", second.http)), evaluation);
    assert_eq!(get(&format!("{}/v1/policies/field", second.http))["sha256"], policy["sha256"]);
    for id in &queued {
        let e = get(&format!("{}/v1/experiments/{id}", second.http));
        assert_eq!(e["id"].as_str(), Some(id.as_str()), "acknowledged {id} was lost: {e}");
    }
    drop(second);
    drop(standby);
}

#[test]
fn without_its_standby_nothing_is_acknowledged_and_nothing_hangs() {
    let (primary, mut standby) = replicated_pair("gone");
    // A statement timeout that fires while COMMIT waits for the standby
    // would have PostgreSQL report the COMMIT as done (with a warning): the
    // node must not inherit one.
    execute(&primary, "ALTER DATABASE sweep SET statement_timeout = '500ms'");
    let server = start(
        &primary.url("sweep"),
        &["--require-synchronous-standby", "--write-timeout-seconds", "2", "--role", "api"],
    );
    let spec = r#"{"map": "thesis-3x3", "runs": 1, "optimizer": {"max_updates": 5}}"#;
    let (status, body) = submit(&server, spec, "before");
    assert_eq!(status, 201, "{body}");
    assert_eq!(ready(&server), 200);

    standby.kill();
    let asked = Instant::now();
    let (status, body) = submit(&server, spec, "during");
    let waited = asked.elapsed();
    assert_eq!(status, 503, "acknowledged without the standby: {body}");
    assert_eq!(body["error"]["code"], "unavailable", "{body}");
    assert!(waited < Duration::from_secs(10), "the refusal took {waited:?}");
    let deadline = Instant::now() + Duration::from_secs(15);
    while ready(&server) != 503 {
        assert!(Instant::now() < deadline, "/readyz stayed ready without the standby");
        std::thread::sleep(Duration::from_millis(200));
    }

    // The standby comes back: the node is ready again by itself, and the
    // refused submission, retried with its key, is stored exactly once
    // (its COMMIT may have completed once the standby caught up).
    standby.start();
    let deadline = Instant::now() + Duration::from_secs(30);
    while ready(&server) != 200 {
        assert!(Instant::now() < deadline, "not ready after the standby returned; {}", primary.log());
        std::thread::sleep(Duration::from_millis(200));
    }
    let (status, retried) = submit(&server, spec, "during");
    assert!(status == 201 || status == 200, "{status} {retried}");
    let (status, again) = submit(&server, spec, "during");
    assert_eq!(status, 200, "{again}");
    assert_eq!(again["id"], retried["id"]);
    let listed = get(&format!("{}/v1/experiments?page_size=50", server.http));
    assert_eq!(listed["experiments"].as_array().map(Vec::len), Some(2), "{listed}");
}

#[test]
fn a_synchronous_standby_is_required_only_where_one_can_be() {
    let (started, stderr) =
        refused_start(common::temp_db("standby-sqlite").to_str().unwrap(), &["--require-synchronous-standby"]);
    assert!(!started && stderr.contains("--require-synchronous-standby") && stderr.contains("SQLite"), "{stderr}");
    // The tests' shared server has no standby.
    let url = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(common::postgres::fresh_database("standby"));
    let (started, stderr) = refused_start(&url, &["--require-synchronous-standby"]);
    assert!(!started && stderr.contains("synchronous_standby_names is empty"), "{stderr}");
    let (started, stderr) = refused_start(&url, &["--write-timeout-seconds", "0"]);
    assert!(!started && stderr.contains("--write-timeout-seconds"), "{stderr}");
}
