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

/// A primary whose COMMITs wait for the standby named `standby1`, and that
/// standby, streaming. Set up as docs/operations.md says: the name with
/// ALTER SYSTEM (so the standby's copy carries it too), then the base backup.
fn replicated_pair(tag: &str) -> (PgNode, PgNode) {
    let primary = PgNode::primary(&format!("{tag}-primary"), &[]);
    execute(&primary, "ALTER SYSTEM SET synchronous_standby_names = 'standby1'");
    execute(&primary, "SELECT pg_reload_conf()");
    let standby = PgNode::standby_of(&primary, &format!("{tag}-standby"), &["cluster_name=standby1"]);
    let deadline = Instant::now() + Duration::from_secs(30);
    while query_one(&primary, "SELECT count(*) FROM pg_stat_replication WHERE sync_state = 'sync'") != 1 {
        assert!(Instant::now() < deadline, "the standby never became synchronous: {}", standby.log());
        std::thread::sleep(Duration::from_millis(100));
    }
    execute(&primary, "CREATE DATABASE sweep");
    (primary, standby)
}

/// Runs `f` on a connection to `node`'s maintenance database, within 30 s.
fn on_node<T: Send + 'static>(node: &PgNode, f: impl AsyncFnOnce(&mut sqlx::PgConnection) -> T + Send + 'static) -> T {
    let url = node.url("postgres");
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap().block_on(async move {
        use sqlx::Connection;
        let work = async {
            let mut c = sqlx::PgConnection::connect(&url).await.expect("connect to the PostgreSQL node");
            f(&mut c).await
        };
        tokio::time::timeout(Duration::from_secs(30), work).await.expect("the statement did not finish within 30 s")
    })
}

fn execute(node: &PgNode, sql: &'static str) {
    on_node(node, async move |c| sqlx::query(sql).execute(c).await.map(|_| ()).unwrap_or_else(|e| panic!("{sql}: {e}")))
}

fn query_one(node: &PgNode, sql: &'static str) -> i64 {
    on_node(node, async move |c| sqlx::query_scalar(sql).fetch_one(c).await.unwrap_or_else(|e| panic!("{sql}: {e}")))
}

/// `sweep serve` that is expected to refuse to start: whether it ran on
/// (killed after 60 s) or exited 0, and its stderr.
fn refused_start(db: &str, extra: &[&str]) -> (bool, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_sweep"))
        .args(["serve", "--db", db, "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0", "--workers", "1"])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run sweep serve");
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break Some(status);
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    (status.is_none_or(|s| s.success()), stderr)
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
    // Its copy of the primary's settings names itself as its standby: reset,
    // as the docs say. It has no standby of its own now, so a node that
    // requires one refuses to start, and says why.
    execute(&standby, "ALTER SYSTEM RESET synchronous_standby_names");
    execute(&standby, "SELECT pg_reload_conf()");
    // The reload is signalled, not awaited: wait until sessions see it.
    let deadline = Instant::now() + Duration::from_secs(30);
    while query_one(&standby, "SELECT length(current_setting('synchronous_standby_names'))::bigint") != 0 {
        assert!(Instant::now() < deadline, "the reload never took effect");
        std::thread::sleep(Duration::from_millis(50));
    }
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
    // Further writes are refused at once, without a session each left
    // waiting on the primary: those waiting there are bounded by the node's
    // connections, whatever the number of refused writes.
    let asked = Instant::now();
    for n in 0..20 {
        let (status, body) = submit(&server, spec, &format!("more{n}"));
        assert_eq!(status, 503, "{body}");
        let _ = ready(&server);
    }
    assert!(asked.elapsed() < Duration::from_secs(20), "20 refusals took {:?}", asked.elapsed());
    let waiting = query_one(&primary, "SELECT count(*) FROM pg_stat_activity WHERE wait_event = 'SyncRep'");
    assert!((1..=9).contains(&waiting), "{waiting} sessions wait for the standby");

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

/// A COMMIT given up on (the standby away) is visible on the primary alone
/// once the primary restarts. Replaying that submission writes nothing, and
/// PostgreSQL waits for the standby only at the COMMIT of a transaction
/// that wrote: the store must still not acknowledge it before the standby
/// has it. (In process, so that no readiness probe holds the serial lock.)
#[test]
fn a_replay_is_not_acknowledged_before_the_standby_has_it() {
    use sweep::service::store::{Admission, Idempotency, Store, StoreOptions};
    let (mut primary, mut standby) = replicated_pair("replay");
    let options = StoreOptions { write_timeout: Duration::from_secs(2), require_synchronous_standby: true };
    let exp = sweep::engine::spec::Experiment::from_json(r#"{"map": "thesis-3x3", "runs": 1}"#).unwrap();
    let key = Idempotency { key: "k", request_sha256: "same request" };
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let url = primary.url("sweep");
    let store = runtime.block_on(Store::open_with(&url, options)).unwrap();
    standby.kill();
    let first = runtime.block_on(store.create_experiment(&exp, None, 0, Some(key), Admission::default()));
    assert!(first.is_err(), "acknowledged without the standby: {first:?}");
    drop(store);
    primary.kill();
    primary.start();
    let store = runtime.block_on(Store::open_with(&url, options)).unwrap();
    let replay = runtime.block_on(store.create_experiment(&exp, None, 0, Some(key), Admission::default()));
    assert!(replay.is_err(), "the replay acknowledged what only the primary has: {replay:?}");
    standby.start();
    // Writes are refused unsent until a probe commits (a node's readiness
    // checks run one every second).
    // One block_on for the whole wait, so that the probe's own task runs.
    let healed = runtime.block_on(async {
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            if store.probe_writable().await {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        false
    });
    assert!(healed, "no probe committed after the standby returned");
    let replay = runtime.block_on(store.create_experiment(&exp, None, 0, Some(key), Admission::default()));
    let (row, created) = replay.expect("acknowledged once the standby is back");
    assert!(!created, "the first submission was committed on the primary and is found: {row:?}");
}
