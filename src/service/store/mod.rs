//! The durable queue and results store: SQLite or PostgreSQL through sqlx's
//! `Any` driver, one code path for both.
//!
//! On SQLite, writes go through a single-connection pool, so they are
//! serialised in process and never meet "database is locked"; reads use
//! their own pool (WAL lets them run beside the writer). On PostgreSQL the
//! writes that read before they write take a transaction-scoped advisory
//! lock instead. Every write is one transaction through `Store::write`: a
//! failure anywhere closes the writer connection (the database rolls back),
//! so no transaction is ever left open behind later writes, and the caller
//! gets an error, never an acknowledgement. Every write a worker makes is
//! fenced by its lease: `AND lock_by = ?` plus a rows-affected check.
//!
//! By concern: `rows` (what the store hands out), `lookup` (reads of
//! experiments and sweeps), `queue` (submissions, claims, leases, retries),
//! `submission` (one submission's rules and rows), `group` (submissions
//! committed in groups, one flush for many), `results` (finished runs,
//! curves, evaluations), `policies` (published versions), `keys` (signing
//! keys and signatures), `channels` (publish rules, pins and the audit
//! trail), `tokens` (API tokens), `optima` (each map's exact optima, computed
//! once), `copy` (`sweep db copy`).

mod channels;
mod copy;
mod group;
mod keys;
mod lookup;
mod optima;
mod policies;
mod queue;
mod results;
mod rows;
mod space;
mod submission;
mod tokens;

pub use channels::{AuditEntry, ChannelRow, Rule};
pub use copy::TableReport;
pub use group::GroupStats;
pub use keys::{KeyInfo, policy_fields};
pub use lookup::downsample;
pub use results::Published;
pub use rows::{
    Admission, CheckpointInfo, Claim, ExperimentRow, Idempotency, PolicyRow, PolicyVersion, State, SweepRow,
};
use rows::{experiment_row, parse_experiment};
pub use space::SpaceLimits;

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use sha2::{Digest, Sha256};
use sqlx::AnyConnection;
use sqlx::any::AnyPoolOptions;
use sqlx::pool::PoolConnection;
use sqlx::{Any, AnyPool, Executor};

use super::clock::now_ms;
use super::error::{Result, ServiceError};

#[derive(Clone)]
pub struct Store {
    writer: AnyPool,
    reader: AnyPool,
    backend: Backend,
    /// The URL, for connections of their own (LISTEN); None on SQLite.
    postgres_url: Option<std::sync::Arc<str>>,
    /// Keys the dashboard's CSRF tokens, the same on every node.
    csrf_key: [u8; 32],
    health: std::sync::Arc<WriteHealth>,
    /// Queues experiment submissions for group commit (`group`); `None` in
    /// the committer's own copy.
    submitter: Option<std::sync::Arc<group::Submitter>>,
    group_stats: std::sync::Arc<GroupStats>,
    options: StoreOptions,
}

/// How long a write may take and what it must reach before it counts as
/// committed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StoreOptions {
    /// A write that has not committed within this time is answered as a
    /// storage fault (503), never as a success, and its connection is
    /// closed. A database that stops answering, or a synchronous standby
    /// that went away (PostgreSQL then waits in COMMIT for as long as it
    /// takes), must not hold requests and connections forever.
    pub write_timeout: Duration,
    /// PostgreSQL only: every write's COMMIT waits until a synchronous
    /// standby has flushed it, so what is acknowledged survives the loss of
    /// the primary's disk. Checked at start-up and in every write.
    pub require_synchronous_standby: bool,
}

impl Default for StoreOptions {
    /// For one-off tools (`sweep token`, `sweep db copy`): a day per write,
    /// so a long copy is not cut short. `sweep serve` sets its own.
    fn default() -> StoreOptions {
        StoreOptions { write_timeout: Duration::from_secs(86_400), require_synchronous_standby: false }
    }
}

/// Which database holds the store. The SQL is shared; the few places the
/// dialects differ ask this.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// One file, one writer process (the embedded default).
    Sqlite,
    /// A server shared by any number of API and worker nodes.
    Postgres,
}

/// How a write transaction is isolated from the other writers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Isolation {
    /// Behind every other serialised write: what SQLite's single writer
    /// gives, and what the read-then-write statements (next sequence
    /// number, last run of an experiment, unique robot names) rely on. On
    /// PostgreSQL, a transaction-scoped advisory lock.
    Serial,
    /// Row locks only (PostgreSQL): the hot path of many workers, whose
    /// writes touch only the run they hold (fenced by `lock_by`) or claim
    /// one with `FOR UPDATE SKIP LOCKED`.
    Rows,
}

/// The advisory lock key of serialised writes ("sweep" in ASCII).
const SERIAL_LOCK: i64 = 0x0073_7765_6570;

/// Whether the database took the last write, and how often it refused.
#[derive(Default)]
struct WriteHealth {
    /// False from a failed write until the next one that commits.
    writable: AtomicBool,
    failures: AtomicU64,
    /// When the write probe last ran (readiness asks at most once a second).
    last_probe: Mutex<Option<Instant>>,
    /// A probe is running (at most one at a time, on a task of its own).
    probe_running: AtomicBool,
    /// The running probe has sent its COMMIT.
    probe_committing: AtomicBool,
    /// Set when a PostgreSQL COMMIT did not return in time; until a probe
    /// commits again, other writes are refused without touching the
    /// database. Such a COMMIT (one waiting for a missing standby) cannot be
    /// called back, and each one given up would leave a server session
    /// behind it. Slowness before COMMIT (the pool, locks, SQLite's single
    /// writer) only fails its own write.
    stalled: AtomicBool,
}

/// Probes of writability are at least this far apart.
const PROBE_EVERY: Duration = Duration::from_secs(1);
/// A probe that has not committed by then marks the store stalled, so
/// readiness turns within seconds when commits stall (a lost synchronous
/// standby), not after the full write timeout. The probe itself goes on
/// waiting, up to [`PROBE_LIMIT`]: its COMMIT is how the store learns that
/// writes go through again.
const PROBE_TIMEOUT: Duration = Duration::from_secs(3);
/// A probe is given up after this (on a connection the kernel has not found
/// dead, e.g. to a server that vanished): the store then tries a new one,
/// and at most one server session per such period is left behind.
const PROBE_LIMIT: Duration = Duration::from_secs(300);

/// The writer connection inside a transaction. Dropped while still open (an
/// error, or the request's future cancelled), the connection is closed
/// rather than returned to the pool: SQLite rolls back, and the next write
/// starts on a fresh connection with no transaction behind it.
struct OpenTx {
    conn: PoolConnection<Any>,
    open: bool,
}

impl Drop for OpenTx {
    fn drop(&mut self) {
        if self.open {
            self.conn.close_on_drop();
        }
    }
}

/// Errors that mean "the database cannot take writes now" rather than a
/// bug. SQLite primary result codes (sqlite3.h): busy, locked, out of
/// memory, read-only, I/O error, corrupt, full, cannot open, protocol.
/// PostgreSQL SQLSTATE classes: 08 connection, 53 insufficient resources
/// (disk full, out of memory, too many connections), 57 operator
/// intervention (shutdown), 58 system error; 40001/40P01 (serialisation
/// failure, deadlock) and 25006 (read-only transaction, a standby).
fn is_storage_fault(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(db) => {
            let code = db.code().map(|c| c.to_string()).unwrap_or_default();
            if let Ok(n) = code.parse::<i32>()
                && code.len() < 5
            {
                return matches!(n & 0xff, 5 | 6 | 7 | 8 | 10 | 11 | 13 | 14 | 15);
            }
            ["08", "53", "57", "58"].iter().any(|class| code.starts_with(class))
                || matches!(code.as_str(), "40001" | "40P01" | "25006")
        }
        sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::WorkerCrashed => true,
        _ => false,
    }
}

/// A database error as the service's error: storage faults are
/// `StorageUnavailable` (503), anything else is internal. `what` names the
/// statement or operation, so the log says which write failed.
pub(crate) fn db_error(what: &'static str, e: sqlx::Error) -> ServiceError {
    let code = match &e {
        sqlx::Error::Database(db) => db.code().map(|c| c.to_string()),
        _ => None,
    };
    let fault = is_storage_fault(&e);
    let cause = anyhow::Error::new(e).context(match code {
        Some(code) => format!("{what} (database code {code})"),
        None => what.to_string(),
    });
    if fault { ServiceError::StorageUnavailable(cause) } else { ServiceError::Internal(cause) }
}

/// `?` on a sqlx result inside the store, naming the statement.
trait Db<T> {
    fn db(self, what: &'static str) -> Result<T>;
}

impl<T> Db<T> for std::result::Result<T, sqlx::Error> {
    fn db(self, what: &'static str) -> Result<T> {
        self.map_err(|e| db_error(what, e))
    }
}

fn theta_bytes(theta: &[f64]) -> Vec<u8> {
    theta.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn theta_from(bytes: &[u8]) -> Vec<f64> {
    bytes.chunks_exact(8).map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])).collect()
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn internal(e: impl Into<anyhow::Error>) -> ServiceError {
    ServiceError::Internal(e.into())
}

impl Store {
    /// Opens and migrates the store `location` names: a PostgreSQL URL
    /// (`postgres://` or `postgresql://`), else a SQLite file path, created
    /// if missing (`sqlite://` in front is allowed).
    pub async fn open(location: &str) -> anyhow::Result<Store> {
        Store::open_with(location, StoreOptions::default()).await
    }

    /// [`Store::open`] with `options` (validated here: a synchronous
    /// standby can only be required of PostgreSQL).
    pub async fn open_with(location: &str, options: StoreOptions) -> anyhow::Result<Store> {
        let mut store = Store::open_bare_with(location, options).await?;
        store.ensure_signing_key().await.context("creating the signing key")?;
        store.csrf_key = store.derived_key(b"sweep csrf v1").await.context("deriving the CSRF key")?;
        // Unsigned versions stay unsigned (robots refuse them) rather than
        // keep the server down; the next start tries again.
        match store.sign_unsigned().await {
            Ok(0) => {}
            Ok(signed) => tracing::info!(signed, "signed policy versions stored without a signature"),
            Err(e) => tracing::warn!(error = %e, "signing stored policy versions failed; they stay unsigned for now"),
        }
        Ok(store)
    }

    /// Opens and migrates, and nothing else: no signing key is created and
    /// nothing is signed (`sweep db copy` needs an empty destination and an
    /// untouched source).
    pub async fn open_bare(location: &str) -> anyhow::Result<Store> {
        Store::open_bare_with(location, StoreOptions::default()).await
    }

    async fn open_bare_with(location: &str, options: StoreOptions) -> anyhow::Result<Store> {
        // Installing twice is refused; the first installation is the same.
        let _ = sqlx::any::install_drivers(&[sqlx::sqlite::any::DRIVER, sqlx::postgres::any::DRIVER]);
        match backend_of(location) {
            Backend::Postgres => Store::open_postgres(location, options).await,
            Backend::Sqlite if options.require_synchronous_standby => anyhow::bail!(
                "--require-synchronous-standby: needs a PostgreSQL --db with a synchronous standby; a SQLite file lives on one disk"
            ),
            Backend::Sqlite => {
                Store::open_sqlite(location.strip_prefix("sqlite://").unwrap_or(location), options).await
            }
        }
    }

    async fn open_sqlite(path: &str, options: StoreOptions) -> anyhow::Result<Store> {
        if path.is_empty() || path.contains('?') {
            anyhow::bail!("database path {path:?}: give a file path (no '?' options)");
        }
        // The pragmas are set per connection: the Any driver takes a URL,
        // which cannot carry them.
        let url = |mode: &str| format!("sqlite://{path}?mode={mode}");
        let writer = AnyPoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(10))
            .after_connect(|c, _| Box::pin(async move { sqlite_pragmas(c, false).await }))
            .connect(&url("rwc"))
            .await
            .with_context(|| format!("opening the database {path}"))?;
        sqlx::migrate!("./migrations/sqlite").run(&writer).await.context("migrating the database")?;
        let reader = AnyPoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(10))
            .after_connect(|c, _| Box::pin(async move { sqlite_pragmas(c, true).await }))
            .connect(&url("ro"))
            .await
            .with_context(|| format!("opening the database {path} to read"))?;
        Ok(Store::with_pools(writer, reader, Backend::Sqlite, options))
    }

    async fn open_postgres(url: &str, options: StoreOptions) -> anyhow::Result<Store> {
        let shown = redact_url(url);
        let require_standby = options.require_synchronous_standby;
        // A write given up mid-transaction on a connection the server cannot
        // see closed (a partition) would leave its session idle in the
        // transaction, holding the serial lock against every node; the
        // server ends such a session a little after the node gave up on it.
        let idle_ms = (options.write_timeout + Duration::from_secs(5)).as_millis().min(i32::MAX as u128);
        let idle = format!("SET idle_in_transaction_session_timeout = {idle_ms}");
        let pool = AnyPoolOptions::new()
            .max_connections(POSTGRES_CONNECTIONS)
            .acquire_timeout(Duration::from_secs(10))
            .after_connect(move |c, _| {
                let idle = idle.clone();
                Box::pin(async move {
                    c.execute(idle.as_str()).await?;
                    if require_standby {
                        // This session's commits wait for the standby's
                        // flush whatever the server's or the role's default
                        // (remote_apply, stricter still, is kept). And no
                        // statement timeout: one that fires while COMMIT
                        // waits for the standby makes PostgreSQL report the
                        // COMMIT as done, with only a warning, although the
                        // standby may not have it.
                        c.execute(sqlx::raw_sql(
                            "SELECT set_config('synchronous_commit', CASE current_setting('synchronous_commit') \
                             WHEN 'remote_apply' THEN 'remote_apply' ELSE 'on' END, false); \
                             SET statement_timeout = 0",
                        ))
                        .await?;
                    }
                    Ok(())
                })
            })
            .connect(url)
            .await
            .with_context(|| format!("connecting to {shown}"))?;
        if require_standby {
            let mut c = pool.acquire().await.with_context(|| format!("connecting to {shown}"))?;
            let problem =
                standby_problem(&mut c, false).await.with_context(|| format!("reading the settings of {shown}"))?;
            if let Some(problem) = problem {
                anyhow::bail!("--require-synchronous-standby: {problem}");
            }
            // Roles without pg_read_all_stats see no sync_state: a warning,
            // not a refusal (every write checks what it can see anyway).
            let synchronous: i64 =
                sqlx::query_scalar("SELECT COUNT(*) FROM pg_stat_replication WHERE sync_state IN ('sync', 'quorum')")
                    .fetch_one(&mut *c)
                    .await
                    .unwrap_or(0);
            if synchronous == 0 {
                tracing::warn!(
                    "no synchronous standby is streaming from {shown} (or this role may not see pg_stat_replication): writes will be refused until one is"
                );
            }
        }
        // Several nodes may start at once: sqlx's migrator takes an
        // advisory lock on PostgreSQL, so only one of them migrates.
        sqlx::migrate!("./migrations/postgres").run(&pool).await.context("migrating the database")?;
        let mut store = Store::with_pools(pool.clone(), pool, Backend::Postgres, options);
        store.postgres_url = Some(url.into());
        Ok(store)
    }

    fn with_pools(writer: AnyPool, reader: AnyPool, backend: Backend, options: StoreOptions) -> Store {
        let health = WriteHealth { writable: AtomicBool::new(true), ..WriteHealth::default() };
        let mut store = Store {
            writer,
            reader,
            backend,
            postgres_url: None,
            csrf_key: [0; 32],
            health: std::sync::Arc::new(health),
            submitter: None,
            group_stats: std::sync::Arc::default(),
            options,
        };
        store.submitter = Some(std::sync::Arc::new(group::Submitter::start(store.clone())));
        store
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub fn postgres_url(&self) -> Option<String> {
        self.postgres_url.as_deref().map(str::to_string)
    }

    /// Sends a notification to every node listening on `channel`
    /// (PostgreSQL's NOTIFY, outside any transaction).
    pub async fn notify_nodes(&self, channel: &str, payload: &str) -> Result<()> {
        // Bounded like a write (a server that stops answering), its
        // connection closed if given up.
        let mut conn = self.writer.acquire().await.db("NOTIFY")?;
        let sent = sqlx::query("SELECT pg_notify($1, $2)").bind(channel).bind(payload).execute(&mut *conn);
        let outcome = tokio::time::timeout(self.options.write_timeout, sent).await;
        match outcome {
            Ok(sent) => {
                sent.db("NOTIFY")?;
                Ok(())
            }
            Err(_) => {
                conn.close_on_drop();
                Err(self.not_committed_in_time("NOTIFY", self.options.write_timeout))
            }
        }
    }

    /// Claims skip runs another worker is claiming this instant (PostgreSQL;
    /// SQLite has one writer, so there is nothing to skip).
    fn skip_locked(&self) -> &'static str {
        match self.backend {
            Backend::Sqlite => "",
            Backend::Postgres => "FOR UPDATE SKIP LOCKED",
        }
    }

    /// Runs `body` in one serialised write transaction and commits it. Any
    /// error, in `body` or in COMMIT, leaves nothing behind: business
    /// errors roll back, storage faults close the connection (see [`OpenTx`]).
    async fn write<T>(&self, op: &'static str, body: impl AsyncFnOnce(&mut AnyConnection) -> Result<T>) -> Result<T> {
        self.write_isolated(op, Isolation::Serial, body).await
    }

    async fn write_isolated<T>(
        &self,
        op: &'static str,
        isolation: Isolation,
        body: impl AsyncFnOnce(&mut AnyConnection) -> Result<T>,
    ) -> Result<T> {
        if self.health.stalled.load(Ordering::Relaxed) {
            // Counted, not logged: the stall itself was logged once.
            self.health.failures.fetch_add(1, Ordering::Relaxed);
            return Err(ServiceError::StorageUnavailable(anyhow::anyhow!(
                "{op}: refused unsent: an earlier COMMIT did not return within {:.1} s, and no probe has committed since",
                self.options.write_timeout.as_secs_f64()
            )));
        }
        let committing = AtomicBool::new(false);
        let result = self.write_within(op, isolation, self.options.write_timeout, &committing, body).await;
        if self.backend == Backend::Postgres
            && committing.load(Ordering::Relaxed)
            && matches!(&result, Err(ServiceError::StorageUnavailable(cause)) if cause.is::<NotCommittedInTime>())
        {
            self.health.stalled.store(true, Ordering::Relaxed);
        }
        result
    }

    /// The transaction of [`Store::write_isolated`], given up after
    /// `timeout`: the dropped [`OpenTx`] closes its connection, and the
    /// caller is told the write is not acknowledged. (On PostgreSQL a
    /// COMMIT already sent may still complete later, e.g. when a standby
    /// returns; a retried submission finds it by its idempotency key.)
    async fn write_within<T>(
        &self,
        op: &'static str,
        isolation: Isolation,
        timeout: Duration,
        committing: &AtomicBool,
        body: impl AsyncFnOnce(&mut AnyConnection) -> Result<T>,
    ) -> Result<T> {
        let transaction = async {
            let mut tx = OpenTx { conn: self.writer.acquire().await.db(op)?, open: true };
            match self.backend {
                Backend::Sqlite => {
                    sqlx::query("BEGIN IMMEDIATE").execute(&mut *tx.conn).await.db(op)?;
                }
                Backend::Postgres => {
                    sqlx::query("BEGIN").execute(&mut *tx.conn).await.db(op)?;
                    if isolation == Isolation::Serial {
                        sqlx::query("SELECT pg_advisory_xact_lock($1)")
                            .bind(SERIAL_LOCK)
                            .execute(&mut *tx.conn)
                            .await
                            .db(op)?;
                    }
                }
            }
            match body(&mut tx.conn).await {
                Ok(value) => {
                    // Serial writes include every one that answers a client
                    // with rows committed earlier (replays); worker writes
                    // that find nothing to do need no wait.
                    let make_wait = isolation == Isolation::Serial;
                    if self.options.require_synchronous_standby
                        && let Some(problem) = standby_problem(&mut tx.conn, make_wait).await.db(op)?
                    {
                        if sqlx::query("ROLLBACK").execute(&mut *tx.conn).await.is_ok() {
                            tx.open = false;
                        }
                        return Err(ServiceError::StorageUnavailable(anyhow::anyhow!("{op}: {problem}")));
                    }
                    committing.store(true, Ordering::Relaxed);
                    sqlx::query("COMMIT").execute(&mut *tx.conn).await.db(op)?;
                    tx.open = false;
                    Ok(value)
                }
                Err(e) => {
                    if !matches!(e, ServiceError::StorageUnavailable(_) | ServiceError::Internal(_))
                        && sqlx::query("ROLLBACK").execute(&mut *tx.conn).await.is_ok()
                    {
                        tx.open = false;
                    }
                    Err(e)
                }
            }
        };
        let result = match tokio::time::timeout(timeout, transaction).await {
            Ok(result) => result,
            Err(_) => Err(self.not_committed_in_time(op, timeout)),
        };
        self.note_write(op, &result);
        result
    }

    fn note_write<T>(&self, op: &'static str, result: &Result<T>) {
        match result {
            Err(ServiceError::StorageUnavailable(cause)) => {
                self.health.failures.fetch_add(1, Ordering::Relaxed);
                if self.health.writable.swap(false, Ordering::Relaxed) {
                    tracing::error!(
                        op,
                        error = format!("{cause:#}"),
                        "the database refused a write; not ready until writes succeed again"
                    );
                } else {
                    tracing::warn!(op, error = format!("{cause:#}"), "write failed");
                }
            }
            Err(ServiceError::Internal(cause)) => tracing::error!(op, error = format!("{cause:#}"), "write failed"),
            Ok(_) => {
                if !self.health.writable.swap(true, Ordering::Relaxed) {
                    tracing::info!(op, "the database takes writes again");
                }
            }
            Err(_) => {}
        }
    }

    /// Whether the last write (or probe) committed and writes are sent.
    pub fn writable(&self) -> bool {
        self.health.writable.load(Ordering::Relaxed) && !self.health.stalled.load(Ordering::Relaxed)
    }

    /// Writes that failed for storage reasons since start.
    pub fn write_failures(&self) -> u64 {
        self.health.failures.load(Ordering::Relaxed)
    }

    /// A real write, at most once per second and one at a time: commits a
    /// tiny row and reports whether the database can be written (readiness,
    /// idle workers). It runs on a task of its own and is waited for up to
    /// [`PROBE_TIMEOUT`]; one still waiting then marks the store stalled
    /// and goes on, and its COMMIT ends the stall.
    pub async fn probe_writable(&self) -> bool {
        let due = match self.health.last_probe.lock() {
            Ok(mut last) => {
                let due = last.is_none_or(|t| t.elapsed() >= PROBE_EVERY);
                if due {
                    *last = Some(Instant::now());
                }
                due
            }
            Err(_) => true,
        };
        if due && !self.health.probe_running.swap(true, Ordering::Relaxed) {
            let store = self.clone();
            let running = ProbeRunning(self.health.clone());
            let probe = tokio::spawn(async move {
                let _running = running;
                let result = store
                    .write_within(
                        "write probe",
                        Isolation::Serial,
                        PROBE_LIMIT,
                        &store.health.probe_committing,
                        async |c| {
                            let updated = sqlx::query("UPDATE store_probe SET at_ms = $1 WHERE id = 1")
                                .bind(now_ms())
                                .execute(&mut *c)
                                .await
                                .db("UPDATE store_probe")?;
                            if updated.rows_affected() != 1 {
                                return Err(internal(anyhow::anyhow!("store_probe has no row 1")));
                            }
                            Ok(())
                        },
                    )
                    .await;
                if result.is_ok() && store.health.stalled.swap(false, Ordering::Relaxed) {
                    tracing::info!("a write probe committed: writes are sent again");
                }
            });
            let waited = self.options.write_timeout.min(PROBE_TIMEOUT);
            if tokio::time::timeout(waited, probe).await.is_err() && self.health.probe_running.load(Ordering::Relaxed) {
                // A probe still waiting in COMMIT on PostgreSQL is the stall
                // itself; one still waiting for a lock or the pool only
                // means not ready.
                if self.backend == Backend::Postgres && self.health.probe_committing.load(Ordering::Relaxed) {
                    self.health.stalled.store(true, Ordering::Relaxed);
                }
                let result: Result<()> = Err(self.not_committed_in_time("write probe", waited));
                self.note_write("write probe", &result);
            }
        }
        self.writable()
    }

    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.reader).await.db("SELECT 1")?;
        Ok(())
    }
}

/// Marks the probe finished however its task ends.
struct ProbeRunning(std::sync::Arc<WriteHealth>);

impl Drop for ProbeRunning {
    fn drop(&mut self) {
        self.0.probe_committing.store(false, Ordering::Relaxed);
        self.0.probe_running.store(false, Ordering::Relaxed);
    }
}

/// A write given up on its deadline: not acknowledged, though on PostgreSQL
/// its COMMIT, once sent, may still complete.
#[derive(Debug, thiserror::Error)]
#[error("not committed within {:.1} s, so not acknowledged{}", timeout.as_secs_f64(),
    if *standby { " (is the synchronous standby connected?)" } else { "" })]
struct NotCommittedInTime {
    timeout: Duration,
    standby: bool,
}

impl Store {
    /// `op` given up after `timeout`, as the 503 its caller answers.
    fn not_committed_in_time(&self, op: &'static str, timeout: Duration) -> ServiceError {
        let standby = self.options.require_synchronous_standby;
        ServiceError::StorageUnavailable(anyhow::Error::new(NotCommittedInTime { timeout, standby }).context(op))
    }
}

/// Why this session's COMMIT would not wait for a synchronous standby's
/// flush, if it would not: no standby named in `synchronous_standby_names`
/// (a reload may empty it at any time), a `synchronous_commit` that does
/// not wait for the standby's disk, or a statement timeout that would cut
/// the wait short. In a write transaction, also makes sure its COMMIT will
/// wait.
async fn standby_problem(c: &mut AnyConnection, make_wait: bool) -> std::result::Result<Option<String>, sqlx::Error> {
    let (names, commit, timeout, senders, wrote_nothing): (String, String, String, String, bool) = sqlx::query_as(
        "SELECT current_setting('synchronous_standby_names'), current_setting('synchronous_commit'), \
         current_setting('statement_timeout'), current_setting('max_wal_senders'), txid_current_if_assigned() IS NULL",
    )
    .fetch_one(&mut *c)
    .await?;
    if make_wait && wrote_nothing {
        // PostgreSQL waits for the standby only at the COMMIT of a
        // transaction that wrote. One that only read (an idempotent replay)
        // could otherwise acknowledge a row whose own COMMIT, given up on
        // earlier, is visible here but not yet on the standby; a write of
        // its own makes this COMMIT wait for everything before it.
        let updated = sqlx::query("UPDATE store_probe SET at_ms = at_ms WHERE id = 1").execute(&mut *c).await?;
        if updated.rows_affected() != 1 {
            return Ok(Some("store_probe has no row 1, so this COMMIT would not wait for the standby".to_string()));
        }
    }
    Ok(if senders == "0" {
        Some("max_wal_senders is 0 on the server: no standby can stream from it".to_string())
    } else if names.trim().is_empty() {
        Some("the server's synchronous_standby_names is empty, so a COMMIT would wait for no standby; name one (see docs/operations.md)".to_string())
    } else if !matches!(commit.as_str(), "on" | "remote_apply") {
        Some(format!("synchronous_commit is {commit:?} in this session, which does not wait for the standby's flush"))
    } else if timeout != "0" {
        Some(format!("statement_timeout is {timeout:?} in this session: it would end COMMIT's wait for the standby"))
    } else {
        None
    })
}

/// Connections each node keeps to PostgreSQL (writes and reads share them).
const POSTGRES_CONNECTIONS: u32 = 8;

pub fn backend_of(location: &str) -> Backend {
    if location.starts_with("postgres://") || location.starts_with("postgresql://") {
        Backend::Postgres
    } else {
        Backend::Sqlite
    }
}

/// A database URL with its password replaced, for logs and errors.
pub fn redact_url(location: &str) -> String {
    let Some((scheme, rest)) = location.split_once("://") else { return location.to_string() };
    let Some((user_info, host)) = rest.rsplit_once('@') else { return location.to_string() };
    match user_info.split_once(':') {
        Some((user, _password)) => format!("{scheme}://{user}:***@{host}"),
        None => location.to_string(),
    }
}

/// WAL and FULL synchronous: an acknowledged write survives a power cut,
/// not just a crash. A write waits 5 s for the lock before it is a 503
/// (only another process, e.g. `sqlite3` or a backup, can hold it).
async fn sqlite_pragmas(c: &mut AnyConnection, read_only: bool) -> std::result::Result<(), sqlx::Error> {
    let mut pragmas = String::from("PRAGMA busy_timeout = 5000; PRAGMA foreign_keys = ON; ");
    if read_only {
        pragmas.push_str("PRAGMA query_only = ON;");
    } else {
        pragmas.push_str("PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL;");
    }
    c.execute(sqlx::raw_sql(&pragmas)).await?;
    Ok(())
}

/// Id bits: the submission number mixed with the clock, so ids are unique
/// in one database and not guessable in sequence.
fn new_id_bits(seq: i64) -> u64 {
    let mut rng = crate::engine::rng::Rng::new(now_ms() as u64 ^ (seq as u64).rotate_left(32), seq as u64);
    (rng.next_u64() & !0xFFFF_FFFF) | (seq as u64 & 0xFFFF_FFFF)
}
