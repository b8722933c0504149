//! `sweep serve`: configuration (every flag has a SWEEP_* variable),
//! logging, signals.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};

use crate::engine::cost::CostLimits;
use crate::service::store::{Backend, backend_of, redact_url};
use crate::service::store::{Store, StoreOptions};
use crate::service::{App, JobSettings, NodeRole, serve};

#[derive(Clone, Copy, Debug, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Args, Debug, serde::Serialize)]
pub struct ServeArgs {
    /// The database: a SQLite file (created and migrated at start) or a
    /// postgres:// URL shared by every node of a cluster.
    #[arg(long, env = "SWEEP_DB", default_value = "sweep.db")]
    pub db: String,
    /// What this node does: `all` (API, dashboard and training), `api` (REST,
    /// gRPC and the dashboard; trains nothing) or `worker` (trains; serves
    /// only /healthz, /readyz, /metrics and gRPC health). `api` and
    /// `worker` need a PostgreSQL --db shared by every node.
    #[arg(long, env = "SWEEP_ROLE", value_enum, default_value = "all")]
    pub role: NodeRole,
    /// REST address (the dashboard and curl).
    #[arg(long, env = "SWEEP_HTTP", default_value = "127.0.0.1:8080")]
    pub http: SocketAddr,
    /// gRPC address.
    #[arg(long, env = "SWEEP_GRPC", default_value = "127.0.0.1:50051")]
    pub grpc: SocketAddr,
    /// Training runs in parallel (default: CPU cores).
    #[arg(long, env = "SWEEP_WORKERS")]
    pub workers: Option<usize>,
    /// Checkpoint each run's full training state every N policy updates.
    #[arg(long, env = "SWEEP_CHECKPOINT_EVERY", default_value_t = 100)]
    pub checkpoint_every: u64,
    /// Nice value (0 to 19) of training threads; serving keeps 0. Default: 19
    /// on an `all` node, so Act and the API answer first when training uses
    /// every core; 0 on a `worker` node, which serves nothing.
    #[arg(long, env = "SWEEP_TRAINING_NICE")]
    pub training_nice: Option<i32>,
    /// Run training threads under Linux's SCHED_IDLE policy: they get a
    /// core only when no other thread wants it (--training-nice then has
    /// no effect). An alternative to nice 19 for serving while every
    /// worker trains; compare both on your machine with scripts/bench-act.
    #[arg(long, env = "SWEEP_TRAINING_IDLE", value_parser = clap::builder::BoolishValueParser::new())]
    pub training_idle: bool,
    /// Checkpoints kept per run besides the final one.
    #[arg(long, env = "SWEEP_CHECKPOINTS_KEPT", default_value_t = 3)]
    pub checkpoints_kept: i64,
    /// Lease of a claimed run; a silent worker's runs are taken over after it.
    #[arg(long, env = "SWEEP_LEASE_SECONDS", default_value_t = 30.0)]
    pub lease_seconds: f64,
    /// Attempts of one run that end without progress (a lost lease with no
    /// new checkpoint) before it is marked failed; crashes after progress
    /// do not count.
    #[arg(long, env = "SWEEP_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: i64,
    /// Wall-time budget of one run over all its attempts, in seconds; past
    /// it the run fails with that reason (a spec's `max_wall_seconds` may
    /// ask for less).
    #[arg(long, env = "SWEEP_RUN_WALL_SECONDS", default_value_t = 86_400.0)]
    pub run_wall_seconds: f64,
    /// Queued runs beyond which submissions are refused (429 / RESOURCE_EXHAUSTED).
    #[arg(long, env = "SWEEP_MAX_QUEUED_RUNS", default_value_t = 10_000)]
    pub max_queued_runs: i64,
    /// Database size in MiB beyond which new work (submissions, retries) is
    /// refused with 429; 0 = no limit.
    #[arg(long, env = "SWEEP_MAX_STORE_MIB", default_value_t = 0)]
    pub max_store_mib: u64,
    /// Free MiB kept on the SQLite file's disk for the work already
    /// accepted: below it new work is refused with 429; 0 = not checked.
    #[arg(long, env = "SWEEP_MIN_FREE_DISK_MIB", default_value_t = 512)]
    pub min_free_disk_mib: u64,
    /// Largest grid side Act accepts (its sensor table grows as side^4).
    #[arg(long, env = "SWEEP_ACT_MAX_SIDE", default_value_t = 32)]
    pub act_max_side: usize,
    /// Bound on the memory of Act's cached sensor tables, in MiB.
    #[arg(long, env = "SWEEP_SENSOR_CACHE_MIB", default_value_t = 64)]
    pub sensor_cache_mib: usize,
    /// Most agent-steps one run may simulate in the worst case (all updates,
    /// every line-search trial, the full evaluation); larger specs are
    /// refused at submission.
    #[arg(long, env = "SWEEP_MAX_RUN_AGENT_STEPS", default_value_t = 20_000_000_000)]
    pub max_run_agent_steps: u64,
    /// Largest record of one gradient estimate a spec may ask for, in MiB.
    #[arg(long, env = "SWEEP_MAX_RECORD_MIB", default_value_t = 1024)]
    pub max_record_mib: u64,
    /// Most database space one experiment may take (checkpoints, curves,
    /// policies of all its runs), in MiB.
    #[arg(long, env = "SWEEP_MAX_STORED_MIB", default_value_t = 2048)]
    pub max_stored_mib: u64,
    /// A database write that has not committed within this many seconds is
    /// answered 503 / UNAVAILABLE, never as a success, and its connection is
    /// closed (e.g. PostgreSQL waiting in COMMIT for a synchronous standby
    /// that is gone).
    #[arg(long, env = "SWEEP_WRITE_TIMEOUT_SECONDS", default_value_t = 30.0)]
    pub write_timeout_seconds: f64,
    /// PostgreSQL only: acknowledge nothing until a synchronous standby has
    /// flushed it, so acknowledged work survives the loss of the primary's
    /// disk. Refuses to start when the server names no synchronous standby;
    /// a write is refused (503) whenever it would not wait for one.
    #[arg(long, env = "SWEEP_REQUIRE_SYNCHRONOUS_STANDBY", value_parser = clap::builder::BoolishValueParser::new())]
    pub require_synchronous_standby: bool,
    /// Time allowed for checkpointing and draining on SIGTERM.
    #[arg(long, env = "SWEEP_GRACE_SECONDS", default_value_t = 20.0)]
    pub grace_seconds: f64,
    /// Log lines as text (coloured only on a terminal) or as JSON objects.
    #[arg(long, env = "SWEEP_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    #[command(flatten)]
    #[serde(flatten)]
    pub net: super::net::NetArgs,
    /// Print the effective configuration as JSON and exit.
    #[arg(long, env = "SWEEP_PRINT_CONFIG", value_parser = clap::builder::BoolishValueParser::new())]
    pub print_config: bool,
}

impl ServeArgs {
    fn store_options(&self) -> Result<StoreOptions> {
        if !(0.5..=3600.0).contains(&self.write_timeout_seconds) {
            bail!("--write-timeout-seconds {}: must be between 0.5 and 3600", self.write_timeout_seconds);
        }
        Ok(StoreOptions {
            write_timeout: Duration::from_secs_f64(self.write_timeout_seconds),
            require_synchronous_standby: self.require_synchronous_standby,
        })
    }

    fn settings(&self) -> Result<JobSettings> {
        let workers = self.workers.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        if self.role != NodeRole::All && backend_of(&self.db) == Backend::Sqlite {
            bail!(
                "--role {}: needs a PostgreSQL --db (postgres://USER@HOST:PORT/DB) that every node shares; a SQLite file is served by one `--role all` process",
                self.role.as_str()
            );
        }
        if workers == 0 || workers > 256 {
            bail!("--workers {workers}: must be between 1 and 256");
        }
        if self.checkpoint_every == 0 {
            bail!("--checkpoint-every 0: must be at least 1");
        }
        let training_nice = self.training_nice.unwrap_or(if self.role == NodeRole::Worker { 0 } else { 19 });
        if !(0..=19).contains(&training_nice) {
            bail!("--training-nice {training_nice}: must be between 0 and 19");
        }
        if self.checkpoints_kept < 1 {
            bail!("--checkpoints-kept {}: must be at least 1", self.checkpoints_kept);
        }
        if !(0.2..=3600.0).contains(&self.lease_seconds) {
            bail!("--lease-seconds {}: must be between 0.2 and 3600", self.lease_seconds);
        }
        if self.max_attempts < 1 {
            bail!("--max-attempts {}: must be at least 1", self.max_attempts);
        }
        if !(0.0..=3600.0).contains(&self.grace_seconds) {
            bail!("--grace-seconds {}: must be between 0 and 3600", self.grace_seconds);
        }
        if !(1.0..=crate::engine::spec::MAX_WALL_SECONDS).contains(&self.run_wall_seconds) {
            bail!("--run-wall-seconds {}: must be between 1 and 2592000 (30 days)", self.run_wall_seconds);
        }
        if self.max_queued_runs < 1 {
            bail!("--max-queued-runs {}: must be at least 1", self.max_queued_runs);
        }
        for (flag, mib) in [("max-store-mib", self.max_store_mib), ("min-free-disk-mib", self.min_free_disk_mib)] {
            if mib > 1 << 30 {
                bail!("--{flag} {mib}: must be at most 2^30 (a PiB)");
            }
        }
        if !(1..=crate::engine::map::MAX_SIDE).contains(&self.act_max_side) {
            bail!("--act-max-side {}: must be between 1 and {}", self.act_max_side, crate::engine::map::MAX_SIDE);
        }
        if !(1..=65_536).contains(&self.sensor_cache_mib) {
            bail!("--sensor-cache-mib {}: must be between 1 and 65536", self.sensor_cache_mib);
        }
        if self.max_run_agent_steps == 0 {
            bail!("--max-run-agent-steps 0: must be at least 1");
        }
        if !(1..=1024).contains(&self.max_record_mib) {
            bail!("--max-record-mib {}: must be between 1 and 1024", self.max_record_mib);
        }
        if !(1..=1 << 30).contains(&self.max_stored_mib) {
            bail!("--max-stored-mib {}: must be between 1 and 2^30", self.max_stored_mib);
        }
        Ok(JobSettings {
            role: self.role,
            workers,
            lease: Duration::from_secs_f64(self.lease_seconds),
            checkpoint_every: self.checkpoint_every,
            checkpoints_kept: self.checkpoints_kept,
            training_nice,
            training_idle: self.training_idle,
            max_attempts: self.max_attempts,
            run_wall_budget: Duration::from_secs_f64(self.run_wall_seconds),
            max_queued_runs: self.max_queued_runs,
            space: crate::service::store::SpaceLimits {
                max_store_bytes: self.max_store_mib << 20,
                min_free_disk_bytes: self.min_free_disk_mib << 20,
            },
            act_max_side: self.act_max_side,
            sensor_cache_bytes: self.sensor_cache_mib << 20,
            cost_limits: CostLimits {
                run_agent_steps: self.max_run_agent_steps,
                record_bytes: self.max_record_mib << 20,
                stored_bytes: self.max_stored_mib << 20,
            },
        })
    }
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("SWEEP_LOG")
        .unwrap_or_else(|_| "info,sqlx=warn,tower_http=info".into());
    // Colour only for a person at a terminal, never into a file or journal.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// First SIGTERM/SIGINT: graceful shutdown. A second one exits at once.
async fn signals() {
    let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(s) => s,
        Err(_) => return std::future::pending().await,
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    tracing::info!("signal received; shutting down (signal again to exit now)");
    tokio::spawn(async move {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
        eprintln!("second signal: exiting now");
        std::process::exit(130);
    });
}

pub fn run(args: ServeArgs) -> Result<()> {
    let settings = args.settings()?;
    let store_options = args.store_options()?;
    let net = args.net.settings(args.http, args.grpc)?;
    if args.print_config {
        let mut doc = serde_json::to_value(&args)?;
        doc["workers"] = settings.workers.into();
        doc["db"] = redact_url(&args.db).into();
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    init_logging(args.log_format);
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let grace = Duration::from_secs_f64(args.grace_seconds);
    let shown_db = redact_url(&args.db);
    let result = runtime.block_on(async {
        let store = Store::open_with(&args.db, store_options).await?;
        if net.auth_required && !store.has_admin_token().await.unwrap_or(true) {
            tracing::warn!(
                "tokens are required and none is an admin's: create one with `sweep token create --db {} --role admin` (it prints the secret once)",
                shown_db
            );
        }
        if !net.auth_required && [args.http, args.grpc].iter().any(|a| !a.ip().is_loopback()) {
            tracing::warn!(
                "AUTHENTICATION IS OFF on a network address: anyone who can reach these ports may submit, cancel and publish the policies robots follow"
            );
        }
        let app = App::with_net(store, settings, net);
        let http = tokio::net::TcpListener::bind(args.http).await.with_context(|| format!("binding REST to {}", args.http))?;
        let grpc = tokio::net::TcpListener::bind(args.grpc).await.with_context(|| format!("binding gRPC to {}", args.grpc))?;
        let workers = if app.settings.role.trains() { app.settings.workers } else { 0 };
        tracing::info!(http = %http.local_addr()?, grpc = %grpc.local_addr()?, db = %shown_db, role = app.settings.role.as_str(), workers, "sweep serving");
        serve(app, http, grpc, signals(), grace).await
    });
    // Dropping a runtime waits for blocking tasks forever; a training thread
    // still evaluating after the grace period must not keep the process up.
    runtime.shutdown_timeout(Duration::from_millis(500));
    result
}
