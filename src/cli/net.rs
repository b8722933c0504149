//! `sweep serve`'s network flags: connection limits and TLS (every flag has
//! a SWEEP_* variable).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Result, bail};
use clap::Args;

use crate::service::NetSettings;
use crate::service::conn::ConnLimits;
use crate::service::tls::TlsFiles;

#[derive(Args, Debug, serde::Serialize)]
pub struct NetArgs {
    /// Open connections per port at most; more are closed at once.
    #[arg(long, env = "SWEEP_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// Time for a TLS handshake and for an HTTP/1 request's headers, in seconds.
    #[arg(long, env = "SWEEP_HEADER_TIMEOUT_SECONDS", default_value_t = 10.0)]
    pub header_timeout_seconds: f64,
    /// Time for a request body to arrive in full, in seconds (408 past it).
    #[arg(long, env = "SWEEP_BODY_TIMEOUT_SECONDS", default_value_t = 30.0)]
    pub body_timeout_seconds: f64,
    /// A connection that moves no bytes for this long is closed, in seconds
    /// (open gRPC streams stay alive by HTTP/2 pings, SSE by comments).
    #[arg(long, env = "SWEEP_IDLE_TIMEOUT_SECONDS", default_value_t = 300.0)]
    pub idle_timeout_seconds: f64,
    /// PEM certificate chain: serve both ports over TLS (with --tls-key).
    #[arg(long, env = "SWEEP_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "SWEEP_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificates: every client must present a certificate one of
    /// them signed (mutual TLS); a robot token's name may stand in its
    /// certificate's common name instead of a bearer token.
    #[arg(long, env = "SWEEP_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
}

fn seconds(flag: &str, v: f64, max: f64) -> Result<Duration> {
    if !(0.05..=max).contains(&v) {
        bail!("--{flag} {v}: must be between 0.05 and {max}");
    }
    Ok(Duration::from_secs_f64(v))
}

impl NetArgs {
    pub fn settings(&self) -> Result<NetSettings> {
        if !(1..=1_000_000).contains(&self.max_connections) {
            bail!("--max-connections {}: must be between 1 and 1000000", self.max_connections);
        }
        let limits = ConnLimits {
            max_connections: self.max_connections,
            header_timeout: seconds("header-timeout-seconds", self.header_timeout_seconds, 3600.0)?,
            body_timeout: seconds("body-timeout-seconds", self.body_timeout_seconds, 3600.0)?,
            idle_timeout: seconds("idle-timeout-seconds", self.idle_timeout_seconds, 86_400.0)?,
        };
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                Some(TlsFiles { cert: cert.clone(), key: key.clone(), client_ca: self.tls_client_ca.clone() })
            }
            _ => None,
        };
        if let Some(files) = &tls {
            // Fail at start-up, not at the first connection.
            crate::service::tls::acceptor(files, crate::service::conn::Protocol::Http)?;
        }
        Ok(NetSettings { limits, tls })
    }
}
