//! The real binary as a child process (crash, restart and fault tests),
//! with blocking HTTP helpers.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::Value;

pub struct Server {
    pub child: Child,
    pub http: String,
    pub grpc: String,
    pub log: mpsc::Receiver<String>,
}

/// Starts `sweep serve` on `db` with one worker, a 1 s lease and JSON logs,
/// plus `extra` flags; returns once it serves.
#[allow(clippy::zombie_processes)] // waited for by the caller, or by Drop
pub fn start(db: &str, extra: &[&str]) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_sweep"))
        .args(["serve", "--db", db, "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0", "--workers", "1"])
        .args(["--checkpoint-every", "20", "--lease-seconds", "1", "--log-format", "json"])
        .args(extra)
        .env("SWEEP_LOG", "info")
        // Tests share the cores with each other and with builds: training at
        // nice 19 would crawl behind them (the default is tested on its own).
        .env("SWEEP_TRAINING_NICE", "0")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("start sweep serve");
    let (tx, rx) = mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        let Ok(line) = rx.recv_timeout(Duration::from_secs(1)) else { continue };
        let Ok(v) = serde_json::from_str::<Value>(&line) else { continue };
        if v["fields"]["message"] == "sweep serving" {
            let http = v["fields"]["http"].as_str().unwrap().to_string();
            let grpc = v["fields"]["grpc"].as_str().unwrap().to_string();
            return Server { child, http: format!("http://{http}"), grpc: format!("http://{grpc}"), log: rx };
        }
    }
    panic!("server did not start");
}

impl Server {
    /// SIGKILL: no shutdown path runs.
    pub fn kill(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    /// Log lines so far, parsed.
    pub fn messages(&self) -> Vec<Value> {
        self.log.try_iter().filter_map(|l| serde_json::from_str(&l).ok()).collect()
    }
}

impl Drop for Server {
    /// A failing test must not leave a server running.
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn block_on<T>(f: impl std::future::Future<Output = T>) -> T {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap().block_on(f)
}

/// Status and JSON body (Null when the body is not JSON).
pub fn request(method: &str, url: &str, body: Option<&str>, headers: &[(&str, &str)]) -> (u16, Value) {
    block_on(async {
        let client = reqwest::Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
        let mut req = match method {
            "POST" => client.post(url).header("content-type", "application/json").body(body.unwrap_or("").to_string()),
            _ => client.get(url),
        };
        for (k, v) in headers {
            req = req.header(*k, *v);
        }
        let resp = req.send().await.unwrap();
        let status = resp.status().as_u16();
        let text = resp.text().await.unwrap_or_default();
        (status, serde_json::from_str(&text).unwrap_or(Value::Null))
    })
}

pub fn get(url: &str) -> Value {
    request("GET", url, None, &[]).1
}

pub fn post(url: &str, body: &str) -> Value {
    request("POST", url, Some(body), &[]).1
}

pub fn wait_for(server: &Server, id: &str, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let e = get(&format!("{}/v1/experiments/{id}", server.http));
        if ok(&e) {
            return e;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}: {e}");
        std::thread::sleep(Duration::from_millis(50));
    }
}
