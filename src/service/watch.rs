//! Watching one experiment: its row now and after every change, until it
//! ends. One implementation behind both feeds, gRPC `WatchExperiment` (every
//! change, with the curve point that caused it) and the SSE stream of
//! `GET /v1/experiments/{id}/events` (changes coalesced, for browsers).

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use tokio::sync::broadcast::error::{RecvError, TryRecvError};
use tokio::sync::broadcast::{self};

use super::app::{App, Event, StreamSlot};
use super::auth::Identity;
use super::error::{Result, ServiceError};
use super::store::ExperimentRow;
use crate::engine::train::CurvePoint;

/// Re-read even without a notification, so a change made by another
/// process (or a failure path that sends none) still arrives and a watch
/// of an experiment that ended elsewhere still ends.
const POLL: Duration = Duration::from_secs(2);

/// One step of a watch: the experiment as it is, and what changed it when
/// that was one run's policy update.
#[derive(Clone, Debug)]
pub struct Change {
    pub row: ExperimentRow,
    pub run: Option<usize>,
    pub point: Option<CurvePoint>,
}

/// A watch in progress; [`Watch::next`] yields changes until the end.
pub struct Watch {
    app: Arc<App>,
    id: String,
    identity: Identity,
    changes: broadcast::Receiver<Event>,
    first: Option<ExperimentRow>,
    coalesce: Option<Duration>,
    done: bool,
    _slot: StreamSlot,
}

impl Watch {
    /// Starts watching `id` for `identity`: fails now if it does not exist.
    /// With `coalesce`, the changes that arrive within that time of one
    /// another are sent as one (training notifies on every policy update,
    /// far faster than a browser reads).
    pub async fn start(
        app: Arc<App>,
        id: String,
        identity: Identity,
        peer: Option<std::net::IpAddr>,
        coalesce: Option<Duration>,
    ) -> Result<Watch> {
        let slot = app.open_stream(&identity, peer)?;
        // Subscribe before the first read, so no change between the two is lost.
        let changes = app.events.subscribe();
        let first = app.experiment(&id).await?;
        Ok(Watch { app, id, identity, changes, first: Some(first), coalesce, done: false, _slot: slot })
    }

    /// The next change; `None` once the experiment has ended (after the
    /// change that ended it), the server is shutting down or the caller's
    /// token was revoked (then one `Unauthenticated` error comes first).
    pub async fn next(&mut self) -> Option<Result<Change>> {
        if let Some(row) = self.first.take() {
            self.done = row.state.is_final();
            return Some(Ok(Change { row, run: None, point: None }));
        }
        if self.done {
            return None;
        }
        let event = self.wait().await?;
        if let Some(pause) = self.coalesce {
            tokio::time::sleep(pause).await;
            while !matches!(self.changes.try_recv(), Err(TryRecvError::Empty | TryRecvError::Closed)) {}
        }
        // A shutting-down server must not be held open by its watchers.
        if self.app.shutting_down.load(Ordering::Relaxed) {
            self.done = true;
            return None;
        }
        self.done = true;
        if !self.app.still_valid(&self.identity).await {
            return Some(Err(ServiceError::Unauthenticated("the token was revoked".into())));
        }
        let row = match self.app.experiment(&self.id).await {
            Ok(row) => row,
            Err(e) => return Some(Err(e)),
        };
        self.done = row.state.is_final();
        Some(Ok(Change { row, run: event.run, point: event.point }))
    }

    /// The next notification about this experiment, or a stand-in for one
    /// after `POLL` without any (or when notifications were missed);
    /// `None` when the server dropped the channel.
    async fn wait(&mut self) -> Option<Event> {
        let deadline = tokio::time::Instant::now() + POLL;
        let none = || Event { experiment_id: String::new(), run: None, point: None };
        loop {
            match tokio::time::timeout_at(deadline, self.changes.recv()).await {
                Ok(Ok(e)) if e.experiment_id == self.id => return Some(e),
                Ok(Ok(_)) => continue,
                Ok(Err(RecvError::Lagged(_))) | Err(_) => return Some(none()),
                Ok(Err(RecvError::Closed)) => return None,
            }
        }
    }
}
