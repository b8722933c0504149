//! The long-running service: REST (axum) and gRPC (tonic) on two ports over
//! one shared [`App`], a durable queue (SQLite, or PostgreSQL for several
//! nodes), and the worker pool.
//!
//! [`serve`] takes its listeners and its shutdown signal from the caller, so
//! tests bind 127.0.0.1:0 and drive the very entry point the binary uses.

pub mod access;
pub mod act;
pub mod app;
pub mod auth;
pub mod budget;
pub mod channels;
pub mod clock;
pub mod codec;
pub mod conn;
pub mod counted;
pub mod dashboard;
pub mod error;
pub mod fanout;
pub mod grpc;
pub mod guard;
pub mod http;
pub mod live;
pub mod metrics;
pub mod openapi;
pub mod resources;
pub mod store;
pub mod tls;
pub mod watch;
pub mod worker;

use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::watch as stop_signal;
use tracing::info;

pub use app::{App, JobSettings, NetSettings, NodeRole};
use grpc::pb::experiment_service_server::ExperimentServiceServer;
use grpc::pb::policy_service_server::PolicyServiceServer;

/// Runs the service until `shutdown` resolves, then stops claiming work,
/// checkpoints running runs, drains both servers and returns within `grace`.
pub async fn serve(
    app: Arc<App>,
    http_listener: TcpListener,
    grpc_listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    grace: Duration,
) -> anyhow::Result<()> {
    let (stop_tx, stop_rx) = stop_signal::channel(false);
    let fanout = fanout::start(&app);
    let mut workers = Vec::new();
    let training_threads = if app.settings.role.trains() { app.settings.workers } else { 0 };
    for i in 0..training_threads {
        let worker_id = format!("{}-{}-w{i}", hostname(), std::process::id());
        workers.push(tokio::spawn(worker::worker_loop(app.clone(), worker_id, stop_rx.clone())));
    }

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<ExperimentServiceServer<grpc::Api>>().await;
    health_reporter.set_serving::<PolicyServiceServer<grpc::Api>>().await;
    // gRPC health follows /readyz: NOT_SERVING while the database refuses
    // writes (a probe each second) and from the start of a shutdown.
    let health_task = {
        let (app, reporter, mut stop) = (app.clone(), health_reporter.clone(), stop_rx.clone());
        tokio::spawn(async move {
            let mut serving = true;
            loop {
                let ready = !app.shutting_down.load(Ordering::Relaxed) && app.store.probe_writable().await;
                if ready != serving {
                    serving = ready;
                    set_health(&reporter, ready).await;
                }
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                    _ = stop.changed() => break,
                }
            }
        })
    };
    // Reflection in both versions (grpcurl and Postman speak v1; Python's
    // grpcio-reflection, Evans and older tools v1alpha), health included.
    let described = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(grpc::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection = described().build_v1().context("building gRPC reflection")?;
    let reflection_v1alpha = described().build_v1alpha().context("building gRPC reflection (v1alpha)")?;

    let net = app.net.clone();
    let (http_tls, grpc_tls) = match &net.tls {
        Some(files) => {
            (Some(tls::acceptor(files, conn::Protocol::Http)?), Some(tls::acceptor(files, conn::Protocol::Grpc)?))
        }
        None => (None, None),
    };
    let serves_api = app.settings.role.serves_api();
    let http_router = if serves_api { http::router(app.clone()) } else { http::probe_router(app.clone()) }
        .layer(axum::middleware::from_fn_with_state(app.clone(), guard::browser_guard))
        .layer(tower_http::trace::TraceLayer::new_for_http());
    // What anyone may call without a token decodes only small messages: a
    // declared length is reserved before a byte of it has arrived.
    let open = app::MAX_OPEN_BODY_BYTES;
    let mut grpc_routes = tonic::service::Routes::new(health_service.max_decoding_message_size(open));
    if serves_api {
        grpc_routes = grpc_routes
            .add_service(reflection.max_decoding_message_size(open))
            .add_service(reflection_v1alpha.max_decoding_message_size(open))
            // Message caps equal REST's body limit.
            .add_service(
                ExperimentServiceServer::new(grpc::Api { app: app.clone() })
                    .max_decoding_message_size(app::MAX_BODY_BYTES),
            )
            .add_service(
                PolicyServiceServer::new(grpc::Api { app: app.clone() }).max_decoding_message_size(app::MAX_BODY_BYTES),
            );
    }
    let grpc_router = grpc_routes
        .prepare()
        .into_axum_router()
        .layer(axum::middleware::from_fn_with_state(app.clone(), guard::grpc_guard))
        // A stalled request stream ends; server streams are not affected.
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(net.limits.body_timeout))
        .layer(tower_http::trace::TraceLayer::new_for_grpc());
    let http_task = tokio::spawn(conn::serve_port(
        http_listener,
        http_router,
        conn::Protocol::Http,
        net.limits,
        http_tls,
        app.connections[0].clone(),
        stop_rx.clone(),
    ));
    let grpc_task = tokio::spawn(conn::serve_port(
        grpc_listener,
        grpc_router,
        conn::Protocol::Grpc,
        net.limits,
        grpc_tls,
        app.connections[1].clone(),
        stop_rx.clone(),
    ));

    shutdown.await;
    info!("shutting down: no new claims, checkpointing running runs");
    app.shutting_down.store(true, Ordering::Relaxed);
    set_health(&health_reporter, false).await;
    if let Ok(running) = app.running.lock() {
        running.values().flatten().for_each(|f| f.store(true, Ordering::Relaxed));
    }
    let drain = async {
        for w in workers {
            let _ = w.await;
        }
        let _ = stop_tx.send(true);
        let _ = health_task.await;
        let _ = http_task.await;
        let _ = grpc_task.await;
    };
    let drained = tokio::time::timeout(grace, drain).await;
    fanout.iter().for_each(|task| task.abort());
    if drained.is_err() {
        tracing::warn!(
            ?grace,
            "grace period over; exiting with work still open (leases will expire and runs resume elsewhere)"
        );
    }
    info!("stopped");
    Ok(())
}

async fn set_health(reporter: &tonic_health::server::HealthReporter, serving: bool) {
    if serving {
        reporter.set_serving::<ExperimentServiceServer<grpc::Api>>().await;
        reporter.set_serving::<PolicyServiceServer<grpc::Api>>().await;
        reporter.set_service_status("", tonic_health::ServingStatus::Serving).await;
    } else {
        reporter.set_not_serving::<ExperimentServiceServer<grpc::Api>>().await;
        reporter.set_not_serving::<PolicyServiceServer<grpc::Api>>().await;
        reporter.set_service_status("", tonic_health::ServingStatus::NotServing).await;
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "host".into())
}
