//! Submissions (one experiment or a sweep), admission by cost and queue
//! depth, idempotency, listing, cancellation and retry.

use std::sync::atomic::Ordering;

use serde_json::Value;

use super::{App, valid_channel};
use crate::engine::spec::Experiment;
use crate::service::auth::Identity;
use crate::service::error::{Result, ServiceError, short};
use crate::service::fanout::Announcement;
use crate::service::store::{Admission, ExperimentRow, Idempotency, State, SweepRow, sha256_hex};

impl App {
    /// Refuses an experiment whose worst case exceeds the server's limits.
    pub(super) fn admit_cost(&self, experiment: &Experiment) -> Result<()> {
        let cost = experiment.cost(self.settings.checkpoints_kept.max(0) as u64);
        Ok(self.settings.cost_limits.check(&cost)?)
    }

    pub(super) fn admission(&self) -> Admission {
        Admission { max_queued_runs: self.settings.max_queued_runs }
    }

    /// Refuses new work while the store is short of room
    /// (`--max-store-mib`, `--min-free-disk-mib`); a check that passed is
    /// trusted for a second, so that a burst of submissions asks once. A
    /// resend of a submission already committed (its idempotency key is
    /// stored) is let through: the store answers it with the first one.
    async fn admit_space(&self, resend: Option<(&'static str, Idempotency<'_>)>) -> Result<()> {
        let now = crate::service::clock::now_ms();
        let last = self.space_ok_at.load(Ordering::Relaxed);
        if (0..1000).contains(&(now - last)) {
            return Ok(());
        }
        match self.store.check_space(self.settings.space).await {
            Ok(()) => {
                self.space_ok_at.store(now, Ordering::Relaxed);
                Ok(())
            }
            Err(e) => match resend {
                Some((table, key)) if self.store.earlier_submission(table, key).await?.is_some() => Ok(()),
                _ => Err(e),
            },
        }
    }

    /// Validates a submission body (the engine spec plus `policy_channel`
    /// and `priority`) and commits it before answering. A retry with the
    /// same `idempotency_key` and body returns the first submission's
    /// experiment (`false`: nothing new was created).
    pub async fn submit(
        &self,
        identity: &Identity,
        body: &str,
        idempotency_key: Option<&str>,
    ) -> Result<(ExperimentRow, bool)> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ServiceError::Unavailable);
        }
        let key = checked_idempotency_key(idempotency_key)?;
        let request_sha256 = sha256_hex(body.as_bytes());
        let mut doc: Value = match serde_json::from_str(body) {
            Ok(v) => v,
            Err(e) => return Err(ServiceError::invalid("", format!("the body is not valid JSON: {e}"))),
        };
        let Some(obj) = doc.as_object_mut() else {
            return Err(ServiceError::invalid("", "the body must be a JSON object such as {\"map\": \"thesis-6x6\"}"));
        };
        let channel = match obj.remove("policy_channel") {
            None | Some(Value::Null) => None,
            Some(Value::String(s)) if valid_channel(&s) => Some(s),
            Some(other) => {
                return Err(ServiceError::invalid(
                    "policy_channel",
                    format!(
                        "policy_channel: must be 1-100 characters of letters, digits, '-', '_' or '.', and not \"latest\" (got {other})"
                    ),
                ));
            }
        };
        let priority = match obj.remove("priority") {
            None | Some(Value::Null) => 0,
            Some(Value::Number(n)) if n.as_i64().is_some_and(|p| (-1000..=1000).contains(&p)) => {
                n.as_i64().unwrap_or(0)
            }
            Some(other) => {
                return Err(ServiceError::invalid(
                    "priority",
                    format!("priority: must be an integer between -1000 and 1000 (got {other})"),
                ));
            }
        };
        if obj.contains_key("sweep") {
            return Err(ServiceError::invalid(
                "sweep",
                "sweep: a spec with a sweep becomes several experiments; submit it to POST /v1/sweeps (gRPC CreateSweep)",
            ));
        }
        match &channel {
            Some(channel) => identity.require_channel_change(channel)?,
            None if identity.is_limited() => {
                return Err(ServiceError::PermissionDenied(format!(
                    "token {} may publish to channels {} only: give one as policy_channel",
                    identity.id,
                    identity.channels.join(", ")
                )));
            }
            None => {}
        }
        let experiment = Experiment::from_json(&doc.to_string())?;
        self.admit_cost(&experiment)?;
        let idempotency = key.map(|key| Idempotency { key, request_sha256: &request_sha256 });
        self.admit_space(idempotency.map(|k| ("experiments", k))).await?;
        let (row, created) = self
            .store
            .create_experiment(&experiment, channel.as_deref(), priority, idempotency, self.admission())
            .await?;
        if created {
            self.metrics.submissions.fetch_add(1, Ordering::Relaxed);
            self.work_queued();
            self.notify(&row.id, None, None);
        }
        Ok((row, created))
    }

    /// Validates a sweep (every child) and commits it with all its children
    /// (idempotent like [`App::submit`]).
    pub async fn submit_sweep(
        &self,
        identity: &Identity,
        body: &str,
        idempotency_key: Option<&str>,
    ) -> Result<(SweepRow, bool)> {
        // Every child publishes to a channel of its own.
        if identity.is_limited() {
            return Err(ServiceError::PermissionDenied(format!(
                "token {} may publish to channels {} only; a sweep's experiments each publish to their own",
                identity.id,
                identity.channels.join(", ")
            )));
        }
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ServiceError::Unavailable);
        }
        let key = checked_idempotency_key(idempotency_key)?;
        let request_sha256 = sha256_hex(body.as_bytes());
        let doc: Value = serde_json::from_str(body)
            .map_err(|e| ServiceError::invalid("", format!("the body is not valid JSON: {e}")))?;
        if !doc.is_object() {
            return Err(ServiceError::invalid("", "the body must be a JSON object with a \"sweep\" field"));
        }
        for field in ["policy_channel", "priority"] {
            if doc.get(field).is_some() {
                return Err(ServiceError::invalid(
                    field,
                    format!("{field}: not available for sweeps (each child publishes to its own channel)"),
                ));
            }
        }
        let children = crate::engine::variants::expand(&doc)?.ok_or_else(|| {
            ServiceError::invalid("sweep", "sweep: is required here, e.g. {\"grid\": {\"beta\": [0.9, 0.95]}}")
        })?;
        let experiments: Vec<Experiment> = children.into_iter().map(|c| c.experiment).collect();
        for (i, e) in experiments.iter().enumerate() {
            self.admit_cost(e).map_err(|err| match err {
                ServiceError::InvalidArgument { field, message } => {
                    ServiceError::InvalidArgument { field, message: format!("sweep child {i}: {message}") }
                }
                other => other,
            })?;
        }
        let idempotency = key.map(|key| Idempotency { key, request_sha256: &request_sha256 });
        self.admit_space(idempotency.map(|k| ("sweeps", k))).await?;
        let name = doc.get("name").and_then(Value::as_str);
        let (row, created) =
            self.store.create_sweep(name, &doc.to_string(), &experiments, idempotency, self.admission()).await?;
        if created {
            self.metrics.submissions.fetch_add(row.experiments.len() as u64, Ordering::Relaxed);
            self.work_queued();
            for e in &row.experiments {
                self.notify(&e.id, None, None);
            }
        }
        Ok((row, created))
    }

    pub async fn list(&self, state: &str, page_size: u32, page_token: &str) -> Result<(Vec<ExperimentRow>, String)> {
        let state = match state {
            "" => None,
            s => Some(State::parse(s).ok_or_else(|| {
                ServiceError::invalid(
                    "state",
                    format!("state: must be one of queued, running, succeeded, failed, cancelled (got {:?})", short(s)),
                )
            })?),
        };
        let (limit, before) = page(page_size, 50, 500, page_token)?;
        let rows = self.store.list_experiments(state, limit, before).await?;
        let next = next_page_token(rows.len(), limit, rows.last().map(|r| r.seq));
        Ok((rows, next))
    }

    /// Refuses a limited token an experiment that publishes elsewhere.
    pub(super) async fn require_experiment_channel(&self, identity: &Identity, id: &str) -> Result<()> {
        if identity.is_limited() {
            identity.require_channel_change(&self.store.get_experiment(id).await?.policy_channel)?;
        }
        Ok(())
    }

    pub async fn cancel(&self, identity: &Identity, id: &str) -> Result<ExperimentRow> {
        self.require_experiment_channel(identity, id).await?;
        let row = self.store.cancel(id).await?;
        if let Ok(running) = self.running.lock()
            && let Some(flags) = running.get(id)
        {
            flags.iter().for_each(|f| f.store(true, Ordering::Relaxed));
        }
        self.announce(Announcement::Cancelled { experiment: id.to_string() });
        self.notify(id, None, None);
        Ok(row)
    }

    /// Queues a failed or cancelled experiment again; its runs resume from
    /// their checkpoints.
    pub async fn retry(&self, identity: &Identity, id: &str) -> Result<ExperimentRow> {
        if self.shutting_down.load(Ordering::Relaxed) {
            return Err(ServiceError::Unavailable);
        }
        self.require_experiment_channel(identity, id).await?;
        self.admit_space(None).await?;
        let row = self.store.retry(id, self.admission()).await?;
        self.work_queued();
        self.notify(id, None, None);
        Ok(row)
    }
}

/// An idempotency key as given (header or gRPC `request_id`), checked.
fn checked_idempotency_key(key: Option<&str>) -> Result<Option<&str>> {
    match key {
        None | Some("") => Ok(None),
        Some(k) if k.len() <= 200 && k.bytes().all(|b| b.is_ascii_graphic()) => Ok(Some(k)),
        Some(k) => Err(ServiceError::invalid(
            "Idempotency-Key",
            format!("Idempotency-Key: must be 1-200 printable ASCII characters (got {:?})", short(k)),
        )),
    }
}

/// A page request: (rows, before key) from `page_size` (0 = `default`,
/// capped at `max`) and a token this server issued.
pub(crate) fn page(page_size: u32, default: u32, max: u32, page_token: &str) -> Result<(i64, Option<i64>)> {
    let limit = match page_size {
        0 => default,
        n => n.min(max),
    } as i64;
    let before = match page_token {
        "" => None,
        t => Some(t.parse::<i64>().map_err(|_| {
            ServiceError::invalid(
                "page_token",
                format!("page_token: not a token this server issued (got {:?})", short(t)),
            )
        })?),
    };
    Ok((limit, before))
}

/// The token of the next page: the last row's key when the page is full.
pub(crate) fn next_page_token(rows: usize, limit: i64, last_key: Option<i64>) -> String {
    match last_key {
        Some(key) if rows as i64 == limit => key.to_string(),
        _ => String::new(),
    }
}
