//! The store suite, on both backends: every test runs once on a fresh
//! SQLite file and once on a fresh database of a real PostgreSQL (see
//! `tests/suite/common/postgres.rs`), through the real server where it can.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::collections::HashSet;
use std::sync::Arc;
use std::time::Duration;

use common::{Backend, SMALL_SPEC, fresh_store, start_on, test_settings, watch_to_end};
use serde_json::Value;
use sweep::engine::spec::Experiment;
use sweep::service::auth::Role;
use sweep::service::store::{Admission, SpaceLimits, State, Store};
use sweep::service::{JobSettings, NetSettings};

/// One test per backend, named `<test>::sqlite` and `<test>::postgres`.
macro_rules! on_both_backends {
    ($($name:ident),* $(,)?) => {$(
        mod $name {
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn sqlite() {
                super::$name(super::Backend::Sqlite).await
            }
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn postgres() {
                super::$name(super::Backend::Postgres).await
            }
        }
    )*};
}

on_both_backends!(
    an_experiment_trains_publishes_and_reads_back,
    submissions_are_idempotent_and_admitted,
    cancel_and_retry_follow_the_rules,
    concurrent_claims_never_share_a_run,
    a_lost_lease_fences_every_write,
    tokens_channels_and_audit,
    sweeps_commit_all_children_or_none,
    concurrent_submissions_keep_their_own_answers,
    new_work_waits_for_room_in_the_store,
);

async fn post(url: &str, body: &str, key: Option<&str>) -> (u16, Value) {
    let mut r = reqwest::Client::new().post(url).header("content-type", "application/json").body(body.to_string());
    if let Some(key) = key {
        r = r.header("idempotency-key", key);
    }
    let r = r.send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn get(url: &str) -> (u16, Value) {
    let r = reqwest::get(url).await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Past `--max-store-mib` (either backend) or under `--min-free-disk-mib`
/// (SQLite's disk; PostgreSQL's is its server's) a submission is refused
/// with 429 naming the flag; within them it is accepted.
async fn new_work_waits_for_room_in_the_store(backend: Backend) {
    let location = fresh_store(backend, "space").await;
    let with = |space: SpaceLimits| JobSettings { workers: 0, space, ..test_settings(0) };
    let tiny = SpaceLimits { max_store_bytes: 1, min_free_disk_bytes: 0 };
    let server = start_on(&location, with(tiny), NetSettings::default()).await;
    assert!(server.app.store.size_bytes().await.unwrap() > 1 << 10);
    let (status, refused) = post(&format!("{}/v1/experiments", server.http), SMALL_SPEC, None).await;
    assert_eq!(status, 429, "{refused}");
    assert!(refused["error"]["message"].as_str().unwrap().contains("--max-store-mib"), "{refused}");
    let mut grpc = server.experiments().await;
    let req = sweep::service::grpc::pb::CreateExperimentRequest { spec_json: SMALL_SPEC.into(), ..Default::default() };
    assert_eq!(grpc.create_experiment(req).await.unwrap_err().code(), tonic::Code::ResourceExhausted);
    server.stop().await;

    let no_disk = SpaceLimits { max_store_bytes: 0, min_free_disk_bytes: u64::MAX >> 1 };
    let server = start_on(&location, with(no_disk), NetSettings::default()).await;
    let (status, answer) = post(&format!("{}/v1/experiments", server.http), SMALL_SPEC, None).await;
    match backend {
        Backend::Sqlite => {
            assert_eq!(status, 429, "{answer}");
            assert!(answer["error"]["message"].as_str().unwrap().contains("--min-free-disk-mib"), "{answer}");
        }
        Backend::Postgres => assert_eq!(status, 201, "{answer}"),
    }
    server.stop().await;

    let roomy = SpaceLimits { max_store_bytes: 1 << 40, min_free_disk_bytes: 1 << 20 };
    let server = start_on(&location, with(roomy), NetSettings::default()).await;
    let (status, created) = post(&format!("{}/v1/experiments", server.http), SMALL_SPEC, None).await;
    assert_eq!(status, 201, "{created}");
    server.stop().await;
}

async fn an_experiment_trains_publishes_and_reads_back(backend: Backend) {
    let location = fresh_store(backend, "trains").await;
    let server = start_on(&location, test_settings(1), NetSettings::default()).await;
    let (status, created) = post(&format!("{}/v1/experiments", server.http), SMALL_SPEC, None).await;
    assert_eq!(status, 201, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    let done = watch_to_end(&server, &id).await;
    assert_eq!(done.state_name, "succeeded", "{done:?}");

    let (_, exp) = get(&format!("{}/v1/experiments/{id}", server.http)).await;
    assert_eq!(exp["runs_done"], 2);
    assert_eq!(exp["progress"], 1.0);
    assert!(exp["summary"]["mean_steps"].as_f64().unwrap() > 0.0, "{exp}");
    assert!(exp["checkpoints"].as_i64().unwrap() >= 2, "{exp}");
    let (_, curve) = get(&format!("{}/v1/experiments/{id}/curve?max_points=10", server.http)).await;
    let runs = curve["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    for run in runs {
        let points = run["points"].as_array().unwrap();
        assert!(!points.is_empty() && points.len() <= 10, "{run}");
    }
    let (status, eval) = get(&format!("{}/v1/experiments/{id}/evaluation", server.http)).await;
    assert_eq!(status, 200, "{eval}");

    // The published policy, read back from the store on this backend.
    let (status, policy) = get(&format!("{}/v1/policies/{id}", server.http)).await;
    assert_eq!(status, 200, "{policy}");
    assert_eq!(policy["version"], 1);
    assert!(policy["signature"].as_str().is_some_and(|s| !s.is_empty()), "{policy}");
    let checkpoints = server.app.store.checkpoints(&id).await.unwrap();
    assert!(checkpoints.iter().filter(|c| c.is_final).count() == 2, "{checkpoints:?}");
    let (state, sums) = (server.app.store.counts_by_state().await.unwrap(), server.app.store.queued_runs().await);
    assert_eq!(state.iter().find(|(s, _)| *s == State::Succeeded).unwrap().1, 1);
    assert_eq!(sums.unwrap(), 0);
    server.stop().await;

    // Reopened, the same answers.
    let store = Store::open(&location).await.unwrap();
    let again = store.get_experiment(&id).await.unwrap();
    assert_eq!(again.state, State::Succeeded);
    assert_eq!(Some(store.policy(Some(&id), None, 0).await.unwrap().sha256.as_str()), policy["sha256"].as_str());
}

async fn submissions_are_idempotent_and_admitted(backend: Backend) {
    let location = fresh_store(backend, "idem").await;
    let settings = JobSettings { max_queued_runs: 3, ..test_settings(0) };
    let server = start_on(&location, settings, NetSettings::default()).await;
    let url = format!("{}/v1/experiments", server.http);
    let (first, a) = post(&url, SMALL_SPEC, Some("key-1")).await;
    let (again, b) = post(&url, SMALL_SPEC, Some("key-1")).await;
    assert_eq!((first, again), (201, 200), "{a} {b}");
    assert_eq!(a["id"], b["id"]);
    let (other, body) = post(&url, r#"{"map": "thesis-3x3", "runs": 1}"#, Some("key-1")).await;
    assert_eq!(other, 409, "{body}");
    // Two runs queued, the cap is 3: a 2-run submission is refused, a 1-run one fits.
    let (full, body) = post(&url, SMALL_SPEC, None).await;
    assert_eq!(full, 429, "{body}");
    let (fits, body) = post(&url, r#"{"map": "thesis-3x3", "runs": 1}"#, None).await;
    assert_eq!(fits, 201, "{body}");
    let (_, list) = get(&format!("{url}?page_size=1")).await;
    assert_eq!(list["experiments"].as_array().unwrap().len(), 1);
    let token = list["next_page_token"].as_str().unwrap().to_string();
    let (_, rest) = get(&format!("{url}?page_size=10&page_token={token}")).await;
    assert_eq!(rest["experiments"].as_array().unwrap().len(), 1, "{rest}");
    server.stop().await;
}

/// Submissions that arrive together share transactions (group commit), yet
/// each gets its own answer: at a cap of 6 queued runs, 16 concurrent
/// one-run submissions give exactly 6 acceptances and 10 refusals, and 8
/// concurrent retries with one key create one experiment, all answered with it.
async fn concurrent_submissions_keep_their_own_answers(backend: Backend) {
    let location = fresh_store(backend, "groups").await;
    let settings = JobSettings { max_queued_runs: 6, ..test_settings(0) };
    let server = start_on(&location, settings, NetSettings::default()).await;
    let url = format!("{}/v1/experiments", server.http);
    let one_run = r#"{"map": "thesis-3x3", "runs": 1}"#;
    let answers = at_once(&url, 16, one_run, None).await;
    let mut statuses: Vec<u16> = answers.iter().map(|(s, _)| *s).collect();
    statuses.sort_unstable();
    assert_eq!(statuses, [[201; 6].as_slice(), [429; 10].as_slice()].concat(), "{answers:?}");
    server.stop().await;

    let location = fresh_store(backend, "groups-key").await;
    let server = start_on(&location, test_settings(0), NetSettings::default()).await;
    let url = format!("{}/v1/experiments", server.http);
    let answers = at_once(&url, 8, one_run, Some("one-key")).await;
    let created = answers.iter().filter(|(s, _)| *s == 201).count();
    assert_eq!(created, 1, "{answers:?}");
    assert!(answers.iter().all(|(s, v)| matches!(s, 200 | 201) && v["id"] == answers[0].1["id"]), "{answers:?}");
    assert_eq!(server.app.store.queued_runs().await.unwrap(), 1);
    let commits = server.app.submission_groups();
    assert_eq!(commits.1, 8, "every submission went through a group: {commits:?}");
    server.stop().await;
}

/// `n` submissions of `body` at once (with idempotency key `key`), their
/// answers in order.
async fn at_once(url: &str, n: usize, body: &'static str, key: Option<&'static str>) -> Vec<(u16, Value)> {
    let tasks: Vec<_> = (0..n)
        .map(|_| {
            let url = url.to_string();
            tokio::spawn(async move { post(&url, body, key).await })
        })
        .collect();
    let mut answers = Vec::with_capacity(n);
    for t in tasks {
        answers.push(t.await.unwrap());
    }
    answers
}

async fn cancel_and_retry_follow_the_rules(backend: Backend) {
    let location = fresh_store(backend, "cancel").await;
    let server = start_on(&location, test_settings(0), NetSettings::default()).await;
    let (_, created) = post(&format!("{}/v1/experiments", server.http), SMALL_SPEC, None).await;
    let id = created["id"].as_str().unwrap();
    let (status, body) = post(&format!("{}/v1/experiments/{id}/retry", server.http), "", None).await;
    assert_eq!(status, 409, "a queued experiment cannot be retried: {body}");
    let (status, cancelled) = post(&format!("{}/v1/experiments/{id}/cancel", server.http), "", None).await;
    assert_eq!((status, cancelled["state"].as_str()), (200, Some("cancelled")), "{cancelled}");
    let (status, body) = post(&format!("{}/v1/experiments/{id}/cancel", server.http), "", None).await;
    assert_eq!(status, 409, "{body}");
    let (status, retried) = post(&format!("{}/v1/experiments/{id}/retry", server.http), "", None).await;
    assert_eq!((status, retried["state"].as_str()), (200, Some("queued")), "{retried}");
    assert_eq!(server.app.store.queued_runs().await.unwrap(), 2);
    let (status, _) = get(&format!("{}/v1/experiments/exp_0000000000000000", server.http)).await;
    assert_eq!(status, 404);
    server.stop().await;
}

/// Many claimers at once (on PostgreSQL, from separate connections with
/// `SKIP LOCKED`): every run is claimed exactly once.
async fn concurrent_claims_never_share_a_run(backend: Backend) {
    let location = fresh_store(backend, "claims").await;
    let store = Arc::new(Store::open(&location).await.unwrap());
    let exp = Experiment::from_json(r#"{"map": "thesis-3x3", "runs": 24}"#).unwrap();
    let (row, _) = store.create_experiment(&exp, None, 0, None, Admission::default()).await.unwrap();
    let claimers = (0..6).map(|w| {
        let store = store.clone();
        tokio::spawn(async move {
            let mut mine = Vec::new();
            while let Some(claim) = store.claim(&format!("worker-{w}"), Duration::from_secs(60), 3).await.unwrap() {
                mine.push((claim.experiment_id, claim.run_index));
            }
            mine
        })
    });
    let mut all = Vec::new();
    for c in claimers {
        all.extend(c.await.unwrap());
    }
    let distinct: HashSet<_> = all.iter().cloned().collect();
    assert_eq!(all.len(), 24, "{all:?}");
    assert_eq!(distinct.len(), 24);
    assert!(distinct.iter().all(|(id, _)| *id == row.id));
    assert_eq!(store.get_experiment(&row.id).await.unwrap().state, State::Running);
}

/// A run taken over after its lease expired: the old owner's progress,
/// checkpoint and failure are all refused; the new owner's are kept.
async fn a_lost_lease_fences_every_write(backend: Backend) {
    let location = fresh_store(backend, "fence").await;
    let store = Store::open(&location).await.unwrap();
    let exp = Experiment::from_json(r#"{"map": "thesis-3x3", "runs": 1}"#).unwrap();
    let (row, _) = store.create_experiment(&exp, None, 0, None, Admission::default()).await.unwrap();
    let old = store.claim("old", Duration::from_millis(1), 3).await.unwrap().unwrap();
    tokio::time::sleep(Duration::from_millis(20)).await;
    let new = store.claim("new", Duration::from_secs(60), 3).await.unwrap().unwrap();
    assert_eq!((new.run_index, new.attempts), (0, 2));
    assert!(!store.save_progress(&old, Duration::from_secs(60), 5, 10, &[], Some(b"old state"), 3).await.unwrap());
    assert!(!store.fail_run(&row.id, 0, "old", "stale").await.unwrap());
    assert!(store.save_progress(&new, Duration::from_secs(60), 7, 10, &[], Some(b"new state"), 3).await.unwrap());
    assert_eq!(store.latest_checkpoint(&row.id, 0).await.unwrap(), Some((7, b"new state".to_vec())));
    assert!(store.fail_run(&row.id, 0, "new", "a real failure").await.unwrap());
    let failed = store.get_experiment(&row.id).await.unwrap();
    assert_eq!((failed.state, failed.error.as_deref()), (State::Failed, Some("a real failure")));
}

async fn tokens_channels_and_audit(backend: Backend) {
    let location = fresh_store(backend, "tokens").await;
    let server = start_on(&location, test_settings(1), NetSettings::default()).await;
    let store = &server.app.store;
    let robot = store.create_token(&format!("swp_{}", "a".repeat(64)), "rover-1", Role::Robot, &[]).await.unwrap();
    let twin = store.create_token(&format!("swp_{}", "b".repeat(64)), "rover-1", Role::Robot, &[]).await;
    assert!(twin.is_err(), "two live robots may not share a name");
    assert!(store.token_by_secret(&format!("swp_{}", "a".repeat(64))).await.unwrap().is_some());
    store.revoke_token(&robot.id).await.unwrap();
    assert!(store.token_by_secret(&format!("swp_{}", "a".repeat(64))).await.unwrap().is_none());
    assert_eq!(store.list_tokens().await.unwrap().len(), 1);

    let body = r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {"max_updates": 5}, "policy_channel": "field"}"#;
    for _ in 0..2 {
        let (_, created) = post(&format!("{}/v1/experiments", server.http), body, None).await;
        watch_to_end(&server, created["id"].as_str().unwrap()).await;
    }
    let channel = server.app.pin("tester", "field", 1).await.unwrap();
    assert_eq!((channel.serving_version, channel.newest_version), (Some(1), Some(2)));
    server.app.set_rule("tester", "field", "if_better").await.unwrap();
    let channel = server.app.unpin("tester", "field").await.unwrap();
    assert_eq!(channel.serving_version, Some(2));
    let audit = store.audit_entries(Some("field"), 100, None).await.unwrap();
    let actions: Vec<&str> = audit.iter().map(|a| a.action.as_str()).collect();
    for action in ["promote", "pin", "rule", "unpin"] {
        assert!(actions.contains(&action), "{actions:?}");
    }
    assert!(audit.windows(2).all(|w| w[0].id > w[1].id), "newest first");
    assert_eq!(store.keys().await.unwrap().len(), 1);
    server.stop().await;
}

async fn sweeps_commit_all_children_or_none(backend: Backend) {
    let location = fresh_store(backend, "sweeps").await;
    let settings = JobSettings { max_queued_runs: 4, ..test_settings(0) };
    let server = start_on(&location, settings, NetSettings::default()).await;
    let url = format!("{}/v1/sweeps", server.http);
    let sweep = r#"{"map": "thesis-3x3", "runs": 1, "sweep": {"grid": {"beta": [0.1, 0.5, 0.9]}}}"#;
    let (status, created) = post(&url, sweep, None).await;
    assert_eq!(status, 201, "{created}");
    let id = created["id"].as_str().unwrap();
    let (_, read) = get(&format!("{url}/{id}")).await;
    assert_eq!(read["experiments"].as_array().unwrap().len(), 3, "{read}");
    // Three more runs do not fit under the cap of 4: none of them is stored.
    let (status, body) = post(&url, sweep, None).await;
    assert_eq!(status, 429, "{body}");
    assert_eq!(server.app.store.queued_runs().await.unwrap(), 3);
    server.stop().await;
}

/// Two nodes in one process on one PostgreSQL: an API node and a worker
/// node. The worker's progress reaches WatchExperiment on the API node as
/// it happens (not only at the 2 s poll), and both nodes key the
/// dashboard's CSRF tokens alike.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn progress_crosses_nodes_as_it_happens() {
    use sweep::service::NodeRole;
    use sweep::service::grpc::pb;
    let location = fresh_store(Backend::Postgres, "fanout").await;
    let api =
        start_on(&location, JobSettings { role: NodeRole::Api, ..test_settings(1) }, NetSettings::default()).await;
    let worker =
        start_on(&location, JobSettings { role: NodeRole::Worker, ..test_settings(1) }, NetSettings::default()).await;
    let anyone = sweep::service::auth::Identity::open();
    assert_eq!(api.app.access.csrf_token(&anyone), worker.app.access.csrf_token(&anyone));

    let spec = r#"{"map": "thesis-3x3", "runs": 1, "steps_per_estimate": 10000, "evaluation_episodes": 20,
                   "optimizer": {"max_updates": 100, "gradient_tolerance": 0}}"#;
    let (status, created) = post(&format!("{}/v1/experiments", api.http), spec, None).await;
    assert_eq!(status, 201, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    let mut client = api.experiments().await;
    let mut stream = client.watch_experiment(pb::WatchExperimentRequest { id: id.clone() }).await.unwrap().into_inner();
    let started = std::time::Instant::now();
    let mut events = 0;
    let mut last = None;
    while let Some(event) = tokio::time::timeout(Duration::from_secs(60), stream.message()).await.unwrap().unwrap() {
        events += 1;
        last = event.experiment;
    }
    let elapsed = started.elapsed();
    assert_eq!(last.unwrap().state_name, "succeeded");
    // A 2 s poll alone would give about one event per 2 s.
    let polled = (elapsed.as_secs_f64() / 2.0).ceil() as usize + 2;
    assert!(events > polled + 3, "{events} events in {elapsed:?}: progress did not cross nodes");
    assert!(worker.app.store.get_experiment(&id).await.unwrap().state == State::Succeeded);
    api.stop().await;
    worker.stop().await;
}
