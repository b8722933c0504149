//! Crash and restart: the server as a child process, SIGKILL after a
//! checkpoint, restart on the same database. The job resumes from its
//! checkpoint (not from scratch), ends with the uninterrupted run's exact
//! parameters, and nothing submitted is lost.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::child::{get, post, start, wait_for};
use serde_json::Value;
use sweep::engine::experiment::{Quiet, train_run};
use sweep::engine::spec::Experiment;

#[test]
fn sigkill_after_a_checkpoint_then_restart_resumes_exactly() {
    let db = common::temp_db("crash");
    let db = db.to_str().unwrap();
    let spec = r#"{"map": "thesis-6x6", "runs": 1, "evaluation_episodes": 50, "optimizer": {"max_updates": 1500, "gradient_tolerance": 0}}"#;
    let small = r#"{"map": "thesis-3x3", "runs": 2, "evaluation_episodes": 20, "optimizer": {"max_updates": 30}}"#;

    let mut first = start(db, &[]);
    let long = post(&format!("{}/v1/experiments", first.http), spec)["id"].as_str().unwrap().to_string();
    let queued = post(&format!("{}/v1/experiments", first.http), small)["id"].as_str().unwrap().to_string();
    let before = wait_for(&first, &long, "a checkpoint", |e| e["checkpoints"].as_u64().unwrap_or(0) >= 2);
    assert_eq!(before["state"], "running");
    first.child.kill().unwrap(); // SIGKILL: no shutdown path runs
    first.child.wait().unwrap();

    let mut second = start(db, &[]);
    let done = wait_for(&second, &long, "completion", |e| e["state"] != "running" && e["state"] != "queued");
    assert_eq!(done["state"], "succeeded", "{done}");
    let other = wait_for(&second, &queued, "the queued submission", |e| e["state"] == "succeeded");
    assert_eq!(other["runs_done"], 2);

    // It resumed from a checkpoint, not from scratch.
    let mut resumed_at = None;
    while let Ok(line) = second.log.try_recv() {
        if let Ok(v) = serde_json::from_str::<Value>(&line)
            && v["fields"]["message"] == "resuming from checkpoint"
        {
            resumed_at = v["fields"]["updates"].as_u64();
        }
    }
    let resumed_at = resumed_at.expect("the restarted server resumed from a checkpoint");
    assert!(resumed_at >= 20, "resumed at update {resumed_at}");

    // And it ended exactly where an uninterrupted run ends.
    let eval = get(&format!("{}/v1/experiments/{long}/evaluation", second.http));
    let exp = Experiment::from_json(spec).unwrap();
    let uninterrupted = train_run(&exp.problem(), &exp, 0, &Quiet);
    assert_eq!(eval["runs"][0]["parameters_sha256"], uninterrupted.parameters_sha256);
    assert_eq!(eval["runs"][0]["mean_steps"].as_f64(), Some(uninterrupted.mean_steps));
    let curve = get(&format!("{}/v1/experiments/{long}/curve?max_points=100000", second.http));
    let points = curve["runs"][0]["points"].as_array().unwrap();
    assert_eq!(points.len(), uninterrupted.curve.len());
    for (p, q) in points.iter().zip(&uninterrupted.curve) {
        assert_eq!(p["mean_steps"].as_f64(), Some(q.mean_steps));
    }
    second.child.kill().unwrap();
    second.child.wait().unwrap();
}

#[test]
fn sigterm_checkpoints_and_exits_promptly() {
    let db = common::temp_db("term");
    let db = db.to_str().unwrap();
    let spec = r#"{"map": "thesis-8x8", "runs": 1, "optimizer": {"max_updates": 100000, "gradient_tolerance": 0}}"#;
    let mut server = start(db, &[]);
    let id = post(&format!("{}/v1/experiments", server.http), spec)["id"].as_str().unwrap().to_string();
    wait_for(&server, &id, "progress", |e| e["updates_done"].as_u64().unwrap_or(0) > 0);
    let seen = get(&format!("{}/v1/experiments/{id}", server.http))["updates_done"].as_u64().unwrap_or(0);
    let started = Instant::now();
    let pid = server.child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let status = server.child.wait().unwrap();
    assert!(status.success(), "{status:?}");
    assert!(started.elapsed() < Duration::from_secs(15), "took {:?}", started.elapsed());
    let messages: Vec<Value> = server.log.try_iter().filter_map(|l| serde_json::from_str(&l).ok()).collect();
    let shutdown_at = messages
        .iter()
        .find(|v| v["fields"]["message"] == "checkpointed for shutdown")
        .and_then(|v| v["fields"]["updates"].as_u64())
        .expect("a shutdown checkpoint");
    assert!(shutdown_at >= seen, "checkpoint at {shutdown_at}, progress seen {seen}");
    // The run went back to the queue: a restart resumes right there, at once.
    let mut again = start(db, &[]);
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut resumed = None;
    while resumed.is_none() && Instant::now() < deadline {
        if let Ok(line) = again.log.recv_timeout(Duration::from_millis(200))
            && let Ok(v) = serde_json::from_str::<Value>(&line)
            && v["fields"]["message"] == "resuming from checkpoint"
        {
            resumed = v["fields"]["updates"].as_u64();
        }
    }
    assert_eq!(resumed, Some(shutdown_at));
    again.child.kill().unwrap();
    again.child.wait().unwrap();
}
