//! `sweep serve`: configuration (every flag has a SWEEP_* variable),
//! logging, signals.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};

use crate::service::store::Store;
use crate::service::{App, JobSettings, serve};

#[derive(Clone, Copy, Debug, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Args, Debug, serde::Serialize)]
pub struct ServeArgs {
    /// SQLite database file (created and migrated at start).
    #[arg(long, env = "SWEEP_DB", default_value = "sweep.db")]
    pub db: String,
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
    /// Checkpoints kept per run besides the final one.
    #[arg(long, env = "SWEEP_CHECKPOINTS_KEPT", default_value_t = 3)]
    pub checkpoints_kept: i64,
    /// Lease of a claimed run; a silent worker's runs are taken over after it.
    #[arg(long, env = "SWEEP_LEASE_SECONDS", default_value_t = 30.0)]
    pub lease_seconds: f64,
    /// Claims of one run before it is marked failed.
    #[arg(long, env = "SWEEP_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: i64,
    /// Time allowed for checkpointing and draining on SIGTERM.
    #[arg(long, env = "SWEEP_GRACE_SECONDS", default_value_t = 20.0)]
    pub grace_seconds: f64,
    #[arg(long, env = "SWEEP_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Print the effective configuration as JSON and exit.
    #[arg(long, env = "SWEEP_PRINT_CONFIG")]
    pub print_config: bool,
}

impl ServeArgs {
    fn settings(&self) -> Result<JobSettings> {
        let workers = self.workers.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        if workers == 0 || workers > 256 {
            bail!("--workers {workers}: must be between 1 and 256");
        }
        if self.checkpoint_every == 0 {
            bail!("--checkpoint-every 0: must be at least 1");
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
        Ok(JobSettings {
            workers,
            lease: Duration::from_secs_f64(self.lease_seconds),
            checkpoint_every: self.checkpoint_every,
            checkpoints_kept: self.checkpoints_kept,
            max_attempts: self.max_attempts,
        })
    }
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("SWEEP_LOG")
        .unwrap_or_else(|_| "info,sqlx=warn,tower_http=info".into());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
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
    if args.print_config {
        let mut doc = serde_json::to_value(&args)?;
        doc["workers"] = settings.workers.into();
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    init_logging(args.log_format);
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let grace = Duration::from_secs_f64(args.grace_seconds);
    let result = runtime.block_on(async {
        let store = Store::open(&args.db).await?;
        let app = App::new(store, settings);
        let http = tokio::net::TcpListener::bind(args.http).await.with_context(|| format!("binding REST to {}", args.http))?;
        let grpc = tokio::net::TcpListener::bind(args.grpc).await.with_context(|| format!("binding gRPC to {}", args.grpc))?;
        tracing::info!(http = %http.local_addr()?, grpc = %grpc.local_addr()?, db = %args.db, workers = app.settings.workers, "sweep serving");
        serve(app, http, grpc, signals(), grace).await
    });
    // Dropping a runtime waits for blocking tasks forever; a training thread
    // still evaluating after the grace period must not keep the process up.
    runtime.shutdown_timeout(Duration::from_millis(500));
    result
}
