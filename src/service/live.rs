//! Server-sent events: `GET /v1/experiments/{id}/events` streams the
//! experiment's row (the same JSON as `GET /v1/experiments/{id}`) as it
//! changes, for the dashboard's live pages and for `curl -N`.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Path, State};
use axum::response::sse::{Event, KeepAlive, Sse};
use tokio_stream::wrappers::ReceiverStream;

use super::app::App;
use super::error::{Result, ServiceError};
use super::store::ExperimentRow;
use super::watch::Watch;

/// A change is sent at most this often per watcher: training notifies on
/// every policy update, far faster than anyone reads.
const COALESCE: Duration = Duration::from_millis(300);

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
    peer: Option<axum::Extension<crate::service::conn::Peer>>,
    Path(id): Path<String>,
) -> Result<impl axum::response::IntoResponse> {
    let peer = peer.map(|p| p.addr.ip());
    let mut watch = Watch::start(app, id, identity, peer, Some(COALESCE)).await?;
    let (tx, rx) = tokio::sync::mpsc::channel::<std::result::Result<Event, Infallible>>(4);
    tokio::spawn(async move {
        // An error (revoked token, store down) ends the stream: the browser
        // reconnects and then sees why.
        while let Some(Ok(change)) = watch.next().await {
            let Ok(ev) = event(&change.row) else { return };
            if tx.send(Ok(ev)).await.is_err() {
                return;
            }
        }
    });
    Ok(Sse::new(ReceiverStream::new(rx)).keep_alive(KeepAlive::default()))
}
