//! Crash and restart: the server as a child process, SIGKILL after a
//! checkpoint, restart on the same database. The job resumes from its
//! checkpoint (not from scratch), ends with the uninterrupted run's exact
//! parameters, and nothing submitted is lost.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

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

/// SIGTERM inside one long policy update (an estimate of 10^6 agent-steps,
/// several seconds each): the training thread notices its stop flag, the
/// update is rolled back and the process exits at once.
#[test]
fn sigterm_inside_a_long_update_exits_within_two_seconds() {
    let db = common::temp_db("term-long");
    let db = db.to_str().unwrap();
    let spec = r#"{"map": "thesis-8x8", "runs": 1, "steps_per_estimate": 1000000, "optimizer": {"max_updates": 3}}"#;
    let mut server = start(db, &[]);
    let id = post(&format!("{}/v1/experiments", server.http), spec)["id"].as_str().unwrap().to_string();
    wait_for(&server, &id, "running", |e| e["state"] == "running");
    // Well inside the first update: its first estimate alone takes longer.
    std::thread::sleep(Duration::from_millis(1500));
    let before = get(&format!("{}/v1/experiments/{id}", server.http));
    assert_eq!(before["updates_done"].as_u64(), Some(0), "{before}");
    let started = Instant::now();
    let pid = server.child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let status = server.child.wait().unwrap();
    let took = started.elapsed();
    assert!(status.success(), "{status:?}");
    println!("SIGTERM inside an update: exited after {took:?}");
    assert!(took < Duration::from_secs(2), "took {took:?}");
}

/// The final parameters of every run of `spec` trained uninterrupted.
fn uninterrupted_shas(spec: &str) -> Vec<String> {
    let exp = Experiment::from_json(spec).unwrap();
    (0..exp.runs).map(|i| train_run(&exp.problem(), &exp, i, &Quiet).parameters_sha256).collect()
}

fn final_shas(server: &common::child::Server, id: &str) -> Vec<String> {
    let eval = get(&format!("{}/v1/experiments/{id}/evaluation", server.http));
    eval["runs"].as_array().unwrap().iter().map(|r| r["parameters_sha256"].as_str().unwrap().to_string()).collect()
}

/// SIGKILL at 20 pseudo-random moments (claims, checkpoint writes,
/// evaluation, publication), restarting each time: the experiment ends
/// with exactly the uninterrupted parameters.
#[test]
fn twenty_random_sigkills_end_bit_identical() {
    let db = common::temp_db("kills");
    let db = db.to_str().unwrap();
    // About 14 s of training on one core: long enough for 20 kills.
    let spec = r#"{"map": "thesis-8x8", "runs": 2, "evaluation_episodes": 5000, "optimizer": {"max_updates": 12000, "gradient_tolerance": 0}}"#;
    // Kills during evaluation make no progress; they must not use up attempts.
    let flags = ["--max-attempts", "100"];
    let mut server = start(db, &flags);
    let id = post(&format!("{}/v1/experiments", server.http), spec)["id"].as_str().unwrap().to_string();
    let mut seed: u64 = 0x5eed;
    let mut kills = 0;
    while kills < 20 {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        // Some land while a restarted server waits out the dead one's 1 s
        // lease, the rest while it trains, checkpoints, evaluates or publishes.
        let delay = Duration::from_millis(300 + (seed >> 33) % 700);
        std::thread::sleep(delay);
        let state = get(&format!("{}/v1/experiments/{id}", server.http))["state"].clone();
        if state == "succeeded" {
            break;
        }
        server.kill();
        kills += 1;
        server = start(db, &flags);
    }
    let done = wait_for(&server, &id, "completion", |e| e["state"] == "succeeded" || e["state"] == "failed");
    assert_eq!(done["state"], "succeeded", "{done}");
    assert!(kills >= 15, "only {kills} kills landed before the end");
    assert_eq!(final_shas(&server, &id), uninterrupted_shas(spec), "after {kills} kills");
    server.kill();
}

/// Three crashes, each after the run made progress, with the default
/// --max-attempts (3): progress is not a failure, so it still succeeds.
#[test]
fn three_sigkills_with_default_attempts_still_succeed() {
    let db = common::temp_db("three");
    let db = db.to_str().unwrap();
    let spec = r#"{"map": "thesis-6x6", "runs": 1, "evaluation_episodes": 50, "optimizer": {"max_updates": 1500, "gradient_tolerance": 0}}"#;
    let mut server = start(db, &[]);
    let id = post(&format!("{}/v1/experiments", server.http), spec)["id"].as_str().unwrap().to_string();
    let mut mark = 0;
    for _ in 0..3 {
        let e = wait_for(&server, &id, "new progress", |e| {
            e["updates_done"].as_u64().unwrap_or(0) >= mark + 20 || e["state"] == "succeeded"
        });
        assert_eq!(e["state"], "running", "finished before three kills: {e}");
        mark = e["updates_done"].as_u64().unwrap();
        server.kill();
        server = start(db, &[]);
    }
    let done = wait_for(&server, &id, "completion", |e| e["state"] == "succeeded" || e["state"] == "failed");
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(final_shas(&server, &id), uninterrupted_shas(spec));
    server.kill();
}

/// A damaged newest checkpoint is skipped for the one before it, and the
/// run still ends exactly as uninterrupted.
#[test]
fn corrupted_newest_checkpoint_falls_back_to_the_previous_one() {
    let db_path = common::temp_db("corrupt");
    let db = db_path.to_str().unwrap();
    let spec = r#"{"map": "thesis-6x6", "runs": 1, "evaluation_episodes": 50, "optimizer": {"max_updates": 1500, "gradient_tolerance": 0}}"#;
    let server = start(db, &[]);
    let id = post(&format!("{}/v1/experiments", server.http), spec)["id"].as_str().unwrap().to_string();
    wait_for(&server, &id, "two checkpoints", |e| e["checkpoints"].as_u64().unwrap_or(0) >= 2);
    server.kill();
    let newest: i64 = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap().block_on(async {
        let pool = sqlx::SqlitePool::connect(&format!("sqlite://{db}")).await.unwrap();
        let newest: i64 = sqlx::query_scalar("SELECT MAX(updates) FROM checkpoints WHERE experiment_id = ?")
            .bind(&id)
            .fetch_one(&pool)
            .await
            .unwrap();
        // Flip the bytes, keep the stored checksum: what a torn or rotted page looks like.
        sqlx::query("UPDATE checkpoints SET state = zeroblob(length(state)) WHERE experiment_id = ? AND updates = ?")
            .bind(&id)
            .bind(newest)
            .execute(&pool)
            .await
            .unwrap();
        pool.close().await;
        newest
    });
    let server = start(db, &[]);
    let done = wait_for(&server, &id, "completion", |e| e["state"] == "succeeded" || e["state"] == "failed");
    assert_eq!(done["state"], "succeeded", "{done}");
    let messages = server.messages();
    assert!(messages.iter().any(|m| m["fields"]["message"] == "checkpoint checksum mismatch; trying an older one"));
    let resumed = messages
        .iter()
        .find(|m| m["fields"]["message"] == "resuming from checkpoint")
        .and_then(|m| m["fields"]["updates"].as_i64())
        .expect("resumed from a checkpoint");
    assert!(resumed < newest, "resumed at {resumed}, the damaged one was {newest}");
    assert_eq!(final_shas(&server, &id), uninterrupted_shas(spec));
    server.kill();
}

/// A metric of the server's Prometheus text, by name.
fn metric(server: &common::child::Server, name: &str) -> u64 {
    let text = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(async { reqwest::get(format!("{}/metrics", server.http)).await.unwrap().text().await.unwrap() });
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse().ok()))
        .unwrap_or_else(|| panic!("no {name} in the metrics"))
}

/// Eight clients submit as fast as they can, so that submissions share
/// transactions (group commit); the server is SIGKILLed while they still
/// send. After a restart every submission that was acknowledged is there,
/// with the name it was sent with.
#[test]
fn every_acknowledged_submission_of_a_group_survives_sigkill() {
    let db = common::temp_db("groups");
    let db = db.to_str().unwrap();
    let server = start(db, &[]);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let acknowledged = std::sync::Arc::new(std::sync::Mutex::new(Vec::<(String, String)>::new()));
    let clients: Vec<_> = (0..8)
        .map(|client| {
            let (url, stop, acknowledged) = (format!("{}/v1/experiments", server.http), stop.clone(), acknowledged.clone());
            std::thread::spawn(move || {
                let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
                rt.block_on(async {
                    let http = reqwest::Client::builder().timeout(Duration::from_secs(10)).build().unwrap();
                    for i in 0.. {
                        if stop.load(std::sync::atomic::Ordering::Relaxed) {
                            break;
                        }
                        let name = format!("group-{client}-{i}");
                        let body = format!(
                            r#"{{"name": "{name}", "map": "thesis-3x3", "runs": 1, "evaluation_episodes": 1, "optimizer": {{"max_updates": 1}}}}"#
                        );
                        let sent = http.post(&url).header("content-type", "application/json").body(body).send().await;
                        // Once the server is gone, requests fail: nothing more is acknowledged.
                        let Ok(resp) = sent else { break };
                        if resp.status().as_u16() != 201 {
                            continue;
                        }
                        let Ok(v) = resp.json::<Value>().await else { break };
                        acknowledged.lock().unwrap().push((v["id"].as_str().unwrap().to_string(), name));
                    }
                })
            })
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(60);
    while acknowledged.lock().unwrap().len() < 300 {
        assert!(Instant::now() < deadline, "the clients got too few acknowledgements");
        std::thread::sleep(Duration::from_millis(10));
    }
    let (commits, committed) =
        (metric(&server, "sweep_submission_commits_total"), metric(&server, "sweep_submissions_committed_total"));
    assert!(committed > commits, "no two submissions shared a transaction ({committed} in {commits} commits)");
    server.kill(); // while the clients are still submitting
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for c in clients {
        c.join().unwrap();
    }
    let acknowledged = acknowledged.lock().unwrap().clone();

    let server = start(db, &[]);
    for (id, name) in &acknowledged {
        let row = get(&format!("{}/v1/experiments/{id}", server.http));
        assert_eq!(
            row["name"].as_str(),
            Some(name.as_str()),
            "acknowledged {id} ({name}) is missing after the restart"
        );
    }
    server.kill();
}
