//! `sweep bench queue`: the durable queue itself, on either backend.
//!
//! - claims/s: N claimers, each with a connection pool of its own (as N
//!   worker processes have), empty a queue of many runs;
//! - runs/s end to end: N real `sweep serve --role worker` processes train
//!   tiny one-update experiments, so the queue, not the engine, is measured;
//! - submissions/s: concurrent clients commit experiments through the
//!   store, each acknowledged only once committed.
//!
//! It writes experiments (priority -1000, named "bench queue"): give it a
//! scratch database.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde_json::json;

use crate::engine::spec::Experiment;
use crate::service::store::{Admission, Backend, State, Store, backend_of, redact_url};

const TINY: &str = r#"{"name": "bench queue", "map": "thesis-3x3", "runs": 1, "evaluation_episodes": 1, "optimizer": {"max_updates": 1}}"#;

pub struct QueueBench {
    pub db: String,
    pub processes: Vec<usize>,
    pub claims: usize,
    pub runs: usize,
    pub clients: usize,
    pub submissions: usize,
}

pub fn queue(b: &QueueBench) -> Result<serde_json::Value> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async {
        let store = Store::open(&b.db).await?;
        let mut claims = Vec::new();
        let mut runs = Vec::new();
        for &n in &b.processes {
            claims.push(json!({ "claimers": n, "claims_per_second": claims_per_second(&b.db, n, b.claims).await? }));
            if store.backend() == Backend::Sqlite && n > 1 {
                continue; // one SQLite file has one node
            }
            runs.push(
                json!({ "worker_processes": n, "runs_per_second": runs_per_second(&store, &b.db, n, b.runs).await? }),
            );
        }
        let submissions = submissions_per_second(&store, b.clients, b.submissions).await?;
        Ok(json!({
            "bench": "queue",
            "db": redact_url(&b.db),
            "backend": format!("{:?}", store.backend()).to_lowercase(),
            "claims": claims,
            "end_to_end": runs,
            "submissions": { "clients": b.clients, "count": b.submissions, "per_second": submissions },
        }))
    })
}

fn tiny(runs: usize) -> Result<Experiment> {
    let mut doc: serde_json::Value = serde_json::from_str(TINY)?;
    doc["runs"] = runs.into();
    Experiment::from_json(&doc.to_string()).map_err(|e| anyhow::anyhow!("{e}"))
}

async fn claims_per_second(db: &str, claimers: usize, total: usize) -> Result<f64> {
    let stores = futures_join(claimers, db).await?;
    // Specs hold at most 100 runs each.
    let mut ids = Vec::new();
    for chunk in (0..total).collect::<Vec<_>>().chunks(100) {
        ids.push(stores[0].create_experiment(&tiny(chunk.len())?, None, -1000, None, Admission::default()).await?.0.id);
    }
    let started = Instant::now();
    let mut tasks = Vec::new();
    for (i, store) in stores.into_iter().enumerate() {
        tasks.push(tokio::spawn(async move {
            let mut n = 0usize;
            while store.claim(&format!("bench-{i}"), Duration::from_secs(600), 3).await?.is_some() {
                n += 1;
            }
            anyhow::Ok((n, store))
        }));
    }
    let mut claimed = 0;
    let mut last = None;
    for t in tasks {
        let (n, store) = t.await??;
        claimed += n;
        last = Some(store);
    }
    let elapsed = started.elapsed().as_secs_f64();
    if claimed != total {
        bail!("claimed {claimed} runs of {total}: the queue held other work; use a scratch database");
    }
    if let Some(store) = last {
        for id in &ids {
            store.cancel(id).await?;
        }
    }
    Ok(total as f64 / elapsed)
}

async fn futures_join(n: usize, db: &str) -> Result<Vec<Store>> {
    let mut out = Vec::new();
    for _ in 0..n {
        out.push(Store::open(db).await?);
    }
    Ok(out)
}

/// Starts `sweep serve` nodes that train, waiting until each serves.
fn start_workers(db: &str, n: usize) -> Result<Vec<Child>> {
    let role = if backend_of(db) == Backend::Postgres { "worker" } else { "all" };
    let exe = std::env::current_exe().context("finding the sweep binary")?;
    let mut children = Vec::new();
    for _ in 0..n {
        let mut child = Command::new(&exe)
            .args([
                "serve",
                "--db",
                db,
                "--role",
                role,
                "--workers",
                "1",
                "--http",
                "127.0.0.1:0",
                "--grpc",
                "127.0.0.1:0",
            ])
            .args(["--log-format", "json", "--auth", "off"])
            .env("SWEEP_LOG", "warn,sweep=info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .context("starting a worker process")?;
        let stderr = child.stderr.take().context("worker stderr")?;
        let mut lines = BufReader::new(stderr).lines();
        loop {
            match lines.next() {
                Some(Ok(line)) if line.contains("sweep serving") => break,
                Some(Ok(_)) => continue,
                _ => bail!("a worker process exited before serving"),
            }
        }
        // Keep reading, so its log never blocks it.
        std::thread::spawn(move || for _ in lines {});
        children.push(child);
    }
    Ok(children)
}

async fn runs_per_second(store: &Store, db: &str, workers: usize, total: usize) -> Result<f64> {
    let mut children = start_workers(db, workers)?;
    let experiment = tiny(1)?;
    let started = Instant::now();
    let mut ids = Vec::with_capacity(total);
    for _ in 0..total {
        ids.push(store.create_experiment(&experiment, None, -1000, None, Admission::default()).await?.0.id);
    }
    let deadline = started + Duration::from_secs(600);
    let mut done = 0;
    while done < ids.len() {
        let e = store.get_experiment(&ids[done]).await?;
        match e.state {
            State::Succeeded => done += 1,
            State::Queued | State::Running if Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(5)).await
            }
            other => bail!("experiment {} ended {other:?} (or timed out)", e.id),
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    for c in &mut children {
        let _ = c.kill();
        let _ = c.wait();
    }
    Ok(total as f64 / elapsed)
}

async fn submissions_per_second(store: &Store, clients: usize, total: usize) -> Result<f64> {
    let experiment = tiny(1)?;
    let started = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..clients {
        let (store, experiment) = (store.clone(), experiment.clone());
        let n = total / clients + usize::from(c < total % clients);
        tasks.push(tokio::spawn(async move {
            for _ in 0..n {
                store.create_experiment(&experiment, None, -1000, None, Admission::default()).await?;
            }
            anyhow::Ok(())
        }));
    }
    for t in tasks {
        t.await??;
    }
    let per_second = total as f64 / started.elapsed().as_secs_f64();
    // Leave nothing queued behind.
    let queued = store.list_experiments(Some(State::Queued), i64::MAX, None).await?;
    for e in queued.iter().filter(|e| e.name.as_deref() == Some("bench queue")) {
        store.cancel(&e.id).await?;
    }
    Ok(per_second)
}
