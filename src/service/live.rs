//! Server-sent events: `GET /v1/experiments/{id}/events` streams the
//! experiment's row (the same JSON as `GET /v1/experiments/{id}`) as it
//! changes, for the dashboard's live pages and for `curl -N`.

use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::{Path, State};
use axum::response::sse::{Event, KeepAlive, Sse};
use tokio::sync::broadcast::error::{RecvError, TryRecvError};
use tokio_stream::wrappers::ReceiverStream;

use super::app::App;
use super::error::{Result, ServiceError};
use super::store::ExperimentRow;

/// A change is sent at most this often per watcher: training notifies on
/// every policy update, far faster than anyone reads.
const COALESCE: Duration = Duration::from_millis(300);

/// Re-read even without a notification, so a change made by another
/// process (or a failure path that sends none) still arrives.
const POLL: Duration = Duration::from_secs(2);

fn event(row: &ExperimentRow) -> Result<Event> {
    let data = serde_json::to_string(row).map_err(|e| ServiceError::Internal(e.into()))?;
    Ok(Event::default().event("experiment").data(data))
}

/// Server-sent events: the experiment now and after every change, until it ends.
#[utoipa::path(get, path = "/v1/experiments/{id}/events", tag = "experiments", operation_id = "watch_experiment",
    params(("id" = String, Path)),
    responses((status = 200, description = "`event: experiment` with the experiment as `data`, at each change",
        content_type = "text/event-stream", body = crate::service::resources::ExperimentEvent)))]
pub async fn experiment_events(
    State(app): State<Arc<App>>,
    axum::Extension(identity): axum::Extension<crate::service::auth::Identity>,
    Path(id): Path<String>,
) -> Result<impl axum::response::IntoResponse> {
    // Subscribe before the first read, so no change between the two is lost.
    let mut changes = app.events.subscribe();
    let first = app.store.get_experiment(&id).await?;
    let first_event = event(&first)?;
    let (tx, rx) = tokio::sync::mpsc::channel::<std::result::Result<Event, Infallible>>(4);
    tokio::spawn(async move {
        if tx.send(Ok(first_event)).await.is_err() || first.state.is_final() {
            return;
        }
        loop {
            let deadline = tokio::time::Instant::now() + POLL;
            loop {
                match tokio::time::timeout_at(deadline, changes.recv()).await {
                    Ok(Ok(e)) if e.experiment_id == id => break,
                    Ok(Ok(_)) => continue,
                    Ok(Err(RecvError::Lagged(_))) | Err(_) => break,
                    Ok(Err(RecvError::Closed)) => return,
                }
            }
            tokio::time::sleep(COALESCE).await;
            while !matches!(changes.try_recv(), Err(TryRecvError::Empty | TryRecvError::Closed)) {}
            // A shutting-down server must not be held open by its watchers.
            // Nor a revoked token's.
            if app.shutting_down.load(Ordering::Relaxed) || !app.access.still_valid(&app.store, &identity).await {
                return;
            }
            let Ok(row) = app.store.get_experiment(&id).await else { return };
            let Ok(ev) = event(&row) else { return };
            if tx.send(Ok(ev)).await.is_err() || row.state.is_final() {
                return;
            }
        }
    });
    Ok(Sse::new(ReceiverStream::new(rx)).keep_alive(KeepAlive::default()))
}
