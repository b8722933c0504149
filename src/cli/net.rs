//! `sweep serve`'s network flags: connection limits and TLS (every flag has
//! a SWEEP_* variable).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Result, bail};
use clap::Args;

use crate::service::NetSettings;
use crate::service::access::RateLimits;
use crate::service::auth::AuthMode;
use crate::service::conn::ConnLimits;
use crate::service::tls::TlsFiles;

#[derive(Args, Debug, serde::Serialize)]
pub struct NetArgs {
    /// Open connections per port at most; more are closed at once.
    #[arg(long, env = "SWEEP_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// Open connections per port from one address at most; more are closed
    /// at once (robots behind one NAT share an address).
    #[arg(long, env = "SWEEP_MAX_CONNECTIONS_PER_ADDRESS", default_value_t = 256)]
    pub max_connections_per_address: usize,
    /// Time for a TLS handshake, for an HTTP/1 request's headers, and for a
    /// new connection's first request, in seconds.
    #[arg(long, env = "SWEEP_HEADER_TIMEOUT_SECONDS", default_value_t = 10.0)]
    pub header_timeout_seconds: f64,
    /// Time for a request body to arrive in full, in seconds (408 past it).
    #[arg(long, env = "SWEEP_BODY_TIMEOUT_SECONDS", default_value_t = 30.0)]
    pub body_timeout_seconds: f64,
    /// A connection with no open request for this long is closed, in seconds
    /// (an open gRPC stream or SSE feed counts as a request).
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
    /// auto: tokens required unless both ports bind to loopback; required;
    /// off (refused on a non-loopback bind unless --insecure).
    #[arg(long, env = "SWEEP_AUTH", value_enum, default_value = "auto")]
    pub auth: AuthMode,
    /// Allow `--auth off` on a non-loopback bind (anyone on the network may
    /// then submit, cancel and publish policies).
    #[arg(long, env = "SWEEP_INSECURE", value_parser = clap::builder::BoolishValueParser::new())]
    pub insecure: bool,
    /// Host names the REST port answers for (Host and Origin headers),
    /// comma-separated; `*` = any. Default: localhost, 127.0.0.1, ::1, this
    /// machine's hostname and the bind address.
    #[arg(long, env = "SWEEP_ALLOWED_HOSTS", value_delimiter = ',')]
    pub allowed_hosts: Vec<String>,
    /// Submissions and other writes (cancel, retry, pin, unpin, publish
    /// rules, dashboard forms) per second per caller (a token, or an
    /// address when open).
    #[arg(long, env = "SWEEP_RATE_SUBMIT", default_value_t = 200.0)]
    pub rate_submit: f64,
    /// Act requests per second per caller.
    #[arg(long, env = "SWEEP_RATE_ACT", default_value_t = 100_000.0)]
    pub rate_act: f64,
    /// Unknown or revoked bearer tokens one address may present per second
    /// (bursts of twice that, at least 20) before its further lookups are
    /// refused unread.
    #[arg(long, env = "SWEEP_RATE_UNKNOWN_TOKENS", default_value_t = 10.0)]
    pub rate_unknown_tokens: f64,
    /// Long-lived streams (WatchExperiment, WatchPolicy, SSE, ActStream)
    /// one caller (a token; an address on an open server) may hold open at
    /// once.
    #[arg(long, env = "SWEEP_MAX_STREAMS_PER_CALLER", default_value_t = 256)]
    pub max_streams_per_caller: usize,
    /// MiB of request bodies the server holds while they arrive, over all
    /// connections of both ports, a quarter of it per caller; past it a body
    /// waits up to 5 s, then gets 429.
    #[arg(long, env = "SWEEP_MAX_INFLIGHT_BODY_MIB", default_value_t = 256)]
    pub max_inflight_body_mib: usize,
}

/// Whether `--auth` asks for tokens on these binds, or refuses to start.
pub fn auth_required(mode: AuthMode, insecure: bool, binds: &[SocketAddr]) -> Result<bool> {
    let exposed = binds.iter().any(|a| !a.ip().is_loopback());
    match mode {
        AuthMode::Required => Ok(true),
        AuthMode::Auto => Ok(exposed),
        AuthMode::Off if exposed && !insecure => bail!(
            "--auth off on a non-loopback address ({}) would let anyone on the network submit, cancel and publish the policies robots follow; create tokens (`sweep token create`) and use --auth auto, or pass --insecure as well",
            binds.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
        ),
        AuthMode::Off => Ok(false),
    }
}

fn seconds(flag: &str, v: f64, max: f64) -> Result<Duration> {
    if !(0.05..=max).contains(&v) {
        bail!("--{flag} {v}: must be between 0.05 and {max}");
    }
    Ok(Duration::from_secs_f64(v))
}

impl NetArgs {
    pub fn settings(&self, http: SocketAddr, grpc: SocketAddr) -> Result<NetSettings> {
        if !(1..=1_000_000).contains(&self.max_connections) {
            bail!("--max-connections {}: must be between 1 and 1000000", self.max_connections);
        }
        if !(1..=self.max_connections).contains(&self.max_connections_per_address) {
            bail!(
                "--max-connections-per-address {}: must be between 1 and --max-connections ({})",
                self.max_connections_per_address,
                self.max_connections
            );
        }
        let limits = ConnLimits {
            max_connections: self.max_connections,
            max_connections_per_address: self.max_connections_per_address,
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
        if !(2..=65_536).contains(&self.max_inflight_body_mib) {
            bail!(
                "--max-inflight-body-mib {}: must be between 2 and 65536 (a request may be 1 MiB)",
                self.max_inflight_body_mib
            );
        }
        if !(1..=1_000_000).contains(&self.max_streams_per_caller) {
            bail!("--max-streams-per-caller {}: must be between 1 and 1000000", self.max_streams_per_caller);
        }
        for (flag, v) in [
            ("rate-submit", self.rate_submit),
            ("rate-act", self.rate_act),
            ("rate-unknown-tokens", self.rate_unknown_tokens),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1e9) {
                bail!("--{flag} {v}: must be above 0 and at most 1e9");
            }
        }
        let allowed_hosts = if self.allowed_hosts.iter().any(|h| h == "*") {
            None
        } else {
            let mut hosts: Vec<String> = ["localhost", "127.0.0.1", "::1"].map(String::from).to_vec();
            if let Ok(name) = std::fs::read_to_string("/etc/hostname") {
                hosts.push(name.trim().to_string());
            }
            if !http.ip().is_unspecified() {
                hosts.push(http.ip().to_string());
            }
            hosts.extend(self.allowed_hosts.iter().map(|h| h.trim().to_string()).filter(|h| !h.is_empty()));
            Some(hosts)
        };
        Ok(NetSettings {
            limits,
            tls,
            auth_required: auth_required(self.auth, self.insecure, &[http, grpc])?,
            allowed_hosts,
            rates: RateLimits {
                submit_per_second: self.rate_submit,
                act_per_second: self.rate_act,
                unknown_tokens_per_second: self.rate_unknown_tokens,
            },
            max_streams_per_caller: self.max_streams_per_caller,
            max_inflight_body_bytes: self.max_inflight_body_mib << 20,
        })
    }
}
