//! Across nodes: what one node does that the others must hear of, through
//! PostgreSQL's LISTEN/NOTIFY. A worker's progress reaches WatchExperiment
//! and the dashboard's feed on an API node, a publication reaches its
//! WatchPolicy streams and clears its Act caches, and a submission wakes
//! idle workers everywhere, all within a fraction of a second.
//!
//! Notifications are hints, not the record: every receiver re-reads the
//! store, watchers still poll, and a listener that reconnects (and so may
//! have missed some) tells every policy watcher to look again. On SQLite
//! there is one node and none of this runs.

use std::collections::HashSet;
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::mpsc;

use super::app::App;

/// The NOTIFY channel every node listens on.
pub const CHANNEL: &str = "sweep_events";

/// Announcements waiting to be sent; beyond this, progress hints are
/// dropped (watchers poll anyway).
const QUEUE: usize = 4096;

/// Sends are batched this long, so a fast run's progress is one
/// notification per batch, not one per policy update.
const BATCH: Duration = Duration::from_millis(100);

#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(tag = "k", rename_all = "snake_case")]
pub enum Announcement {
    /// An experiment's row changed (progress, a state change).
    Progress { experiment: String, run: Option<usize> },
    /// What a channel serves changed (a new version, a pin, an unpin).
    Published { channel: String, version: i64 },
    /// Runs were queued.
    Work,
    /// An experiment was cancelled: the node training it stops now, not at
    /// its next checkpoint.
    Cancelled { experiment: String },
}

#[derive(Serialize, Deserialize)]
struct Envelope {
    /// The sending node, so it ignores its own announcements.
    node: String,
    #[serde(flatten)]
    what: Announcement,
}

/// Starts the sender and the listener when the store is PostgreSQL.
/// Returns their tasks (aborted at shutdown), or none on SQLite.
pub fn start(app: &Arc<App>) -> Vec<tokio::task::JoinHandle<()>> {
    let Some(url) = app.store.postgres_url() else { return Vec::new() };
    let (tx, rx) = mpsc::channel(QUEUE);
    if app.fanout.set(tx).is_err() {
        return Vec::new();
    }
    let node = app.node_id.clone();
    vec![tokio::spawn(send_loop(app.clone(), node.clone(), rx)), tokio::spawn(listen_loop(app.clone(), url, node))]
}

async fn send_loop(app: Arc<App>, node: String, mut rx: mpsc::Receiver<Announcement>) {
    while let Some(first) = rx.recv().await {
        tokio::time::sleep(BATCH).await;
        let mut batch = vec![first];
        while let Ok(next) = rx.try_recv() {
            batch.push(next);
        }
        let mut seen = HashSet::new();
        for what in batch.into_iter().filter(|a| seen.insert(a.clone())) {
            let payload = match serde_json::to_string(&Envelope { node: node.clone(), what }) {
                Ok(p) => p,
                Err(_) => continue,
            };
            if let Err(e) = app.store.notify_nodes(CHANNEL, &payload).await {
                tracing::warn!(error = %e, "telling the other nodes failed; they will see the change when they poll");
            }
        }
    }
}

async fn listen_loop(app: Arc<App>, url: String, node: String) {
    loop {
        match listen(&app, &url, &node).await {
            Ok(()) => return,
            Err(e) => {
                tracing::warn!(error = %e, "listening for other nodes failed; retrying in 1 s");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

async fn listen(app: &App, url: &str, node: &str) -> Result<(), sqlx::Error> {
    let mut listener = sqlx::postgres::PgListener::connect(url).await?;
    listener.listen(CHANNEL).await?;
    // Connected (again): anything may have happened meanwhile.
    app.on_remote(Announcement::Published { channel: "*".into(), version: 0 });
    app.on_remote(Announcement::Work);
    loop {
        match listener.try_recv().await? {
            // The connection dropped and came back: notifications were lost.
            None => {
                app.on_remote(Announcement::Published { channel: "*".into(), version: 0 });
                app.on_remote(Announcement::Work);
            }
            Some(n) => match serde_json::from_str::<Envelope>(n.payload()) {
                Ok(env) if env.node != node => app.on_remote(env.what),
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "an unreadable notification from another node"),
            },
        }
    }
}
