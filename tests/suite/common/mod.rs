//! Starts the real server in process on ephemeral ports.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

pub mod child;
pub mod gradients;
pub mod pgnode;
pub mod postgres;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use sweep::service::grpc::pb;
use sweep::service::store::Store;
use sweep::service::{App, JobSettings, serve};
use tokio::sync::oneshot;
use tonic::transport::Channel;

pub struct TestServer {
    pub http: String,
    pub grpc: String,
    pub app: Arc<App>,
    pub db: PathBuf,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

pub fn temp_db(tag: &str) -> PathBuf {
    temp_dir(tag).join("sweep.db")
}

/// A fresh directory of this test's own.
pub fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "sweep-test-{tag}-{}-{}",
        std::process::id(),
        sweep::service::clock::now_ms()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The settings tests run with (short lease, frequent checkpoints).
pub fn test_settings(workers: usize) -> JobSettings {
    JobSettings {
        workers,
        lease: Duration::from_secs(5),
        checkpoint_every: 10,
        checkpoints_kept: 3,
        max_attempts: 3,
        // Parallel tests and builds share the cores: nice 19 would starve it.
        training_nice: 0,
        ..JobSettings::default()
    }
}

pub async fn start(tag: &str, workers: usize) -> TestServer {
    start_with(tag, test_settings(workers)).await
}

pub async fn start_with(tag: &str, settings: JobSettings) -> TestServer {
    start_with_net(tag, settings, sweep::service::NetSettings::default()).await
}

pub async fn start_with_net(tag: &str, settings: JobSettings, net: sweep::service::NetSettings) -> TestServer {
    let db = temp_db(tag);
    start_on(db.to_str().unwrap(), settings, net).await
}

/// Which store a test runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// A fresh, empty store location on `backend`: a new SQLite file, or a new
/// database on the test PostgreSQL.
pub async fn fresh_store(backend: Backend, tag: &str) -> String {
    match backend {
        Backend::Sqlite => temp_db(tag).to_str().unwrap().to_string(),
        Backend::Postgres => postgres::fresh_database(tag).await,
    }
}

/// The server on an existing store location (a SQLite path or a PostgreSQL URL).
pub async fn start_on(location: &str, settings: JobSettings, net: sweep::service::NetSettings) -> TestServer {
    let db = PathBuf::from(location);
    let store = Store::open(location).await.unwrap();
    let app = App::with_net(store, settings, net);
    let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let (http_addr, grpc_addr) = (http.local_addr().unwrap(), grpc.local_addr().unwrap());
    let (tx, rx) = oneshot::channel();
    let task = tokio::spawn(serve(
        app.clone(),
        http,
        grpc,
        async move {
            let _ = rx.await;
        },
        Duration::from_secs(10),
    ));
    TestServer {
        http: format!("http://{http_addr}"),
        grpc: format!("http://{grpc_addr}"),
        app,
        db,
        stop: Some(tx),
        task: Some(task),
    }
}

impl TestServer {
    pub async fn experiments(&self) -> pb::experiment_service_client::ExperimentServiceClient<Channel> {
        pb::experiment_service_client::ExperimentServiceClient::connect(self.grpc.clone()).await.unwrap()
    }
    pub async fn policies(&self) -> pb::policy_service_client::PolicyServiceClient<Channel> {
        pb::policy_service_client::PolicyServiceClient::connect(self.grpc.clone()).await.unwrap()
    }
    pub async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(task) = self.task.take() {
            task.await.unwrap().unwrap();
        }
    }
}

/// Waits on WatchExperiment until the experiment's final state.
pub async fn watch_to_end(server: &TestServer, id: &str) -> pb::Experiment {
    let mut client = server.experiments().await;
    let mut stream = client.watch_experiment(pb::WatchExperimentRequest { id: id.into() }).await.unwrap().into_inner();
    let mut last = None;
    let watch = async {
        while let Some(event) = stream.message().await.unwrap() {
            last = event.experiment;
        }
    };
    tokio::time::timeout(Duration::from_secs(120), watch).await.expect("experiment finished in time");
    last.expect("at least one event")
}

pub const SMALL_SPEC: &str =
    r#"{"map": "thesis-3x3", "runs": 2, "evaluation_episodes": 100, "optimizer": {"max_updates": 60}}"#;

/// POSTs JSON to `base` + `path`, asserts a 2xx answer, returns its body.
pub async fn post_ok(base: &str, path: &str, body: &str) -> serde_json::Value {
    let r = reqwest::Client::new()
        .post(format!("{base}{path}"))
        .header("content-type", "application/json")
        .body(body.to_string())
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "{path}: {}", r.status());
    r.json().await.unwrap()
}

/// Submits `spec` over REST (with a bearer token when given) and returns
/// the new experiment's id.
pub async fn submit(base: &str, spec: &str, token: Option<&str>) -> String {
    let mut req = reqwest::Client::new()
        .post(format!("{base}/v1/experiments"))
        .header("content-type", "application/json")
        .body(spec.to_string());
    if let Some(token) = token {
        req = req.bearer_auth(token);
    }
    let created: serde_json::Value = req.send().await.unwrap().json().await.unwrap();
    created["id"].as_str().unwrap_or_else(|| panic!("no experiment id in {created}")).to_string()
}

/// Trains a one-update 3x3 policy and waits until it is published to
/// `channel`: something to serve, quickly.
pub async fn publish_small_policy(server: &TestServer, channel: &str) {
    let spec = format!(
        r#"{{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {{"max_updates": 1}}, "policy_channel": "{channel}"}}"#
    );
    let id = submit(&server.http, &spec, None).await;
    assert_eq!(watch_to_end(server, &id).await.state_name, "succeeded");
}
