//! Protocol limits on both ports: the connection caps (in all and per
//! address), and the header, first-request, body and idle timeouts, seen by
//! raw TCP clients.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::time::{Duration, Instant};

use common::{start_with_net, test_settings};
use sweep::service::NetSettings;
use sweep::service::conn::ConnLimits;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

fn net(limits: ConnLimits) -> NetSettings {
    NetSettings { limits, ..Default::default() }
}

fn addr(url: &str) -> String {
    url.trim_start_matches("http://").to_string()
}

/// Reads until the server closes the connection or `within` passes;
/// returns what was read and whether it closed.
async fn read_until_closed(stream: &mut TcpStream, within: Duration) -> (String, bool) {
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    let deadline = tokio::time::Instant::now() + within;
    loop {
        match tokio::time::timeout_at(deadline, stream.read(&mut buf)).await {
            Err(_) => return (String::from_utf8_lossy(&out).into(), false),
            Ok(Ok(0)) | Ok(Err(_)) => return (String::from_utf8_lossy(&out).into(), true),
            Ok(Ok(n)) => out.extend_from_slice(&buf[..n]),
        }
    }
}

async fn get_healthz(address: &str) -> String {
    let mut s = TcpStream::connect(address).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").await.unwrap();
    read_until_closed(&mut s, Duration::from_secs(5)).await.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_cap_are_closed_and_counted() {
    let limits = ConnLimits { max_connections: 4, ..Default::default() };
    let server = start_with_net("conn-cap", test_settings(0), net(limits)).await;
    let http = addr(&server.http);
    let mut held = Vec::new();
    for _ in 0..4 {
        held.push(TcpStream::connect(&http).await.unwrap());
    }
    // Give the accept loop time to take the four slots.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut extra = TcpStream::connect(&http).await.unwrap();
    let _ = extra.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").await;
    let (text, closed) = read_until_closed(&mut extra, Duration::from_secs(3)).await;
    assert!(closed && text.is_empty(), "the fifth connection was served: {text:?}");
    drop(held.pop());
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(get_healthz(&http).await.starts_with("HTTP/1.1 200"), "a freed slot serves again");
    drop(held);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let metrics = reqwest::get(format!("{}/metrics", server.http)).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("sweep_connections_refused_total{port=\"http\"} 1"), "{metrics}");
    server.stop().await;
}

/// A client socket bound to `local` (any 127.x address is this machine).
async fn connect_from(local: [u8; 4], server: &str) -> TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind((std::net::Ipv4Addr::from(local), 0).into()).unwrap();
    socket.connect(server.parse().unwrap()).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_address_cannot_take_every_connection() {
    let limits = ConnLimits { max_connections: 8, max_connections_per_address: 2, ..Default::default() };
    let server = start_with_net("conn-per-address", test_settings(0), net(limits)).await;
    let http = addr(&server.http);
    let held = vec![connect_from([127, 0, 0, 2], &http).await, connect_from([127, 0, 0, 2], &http).await];
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut third = connect_from([127, 0, 0, 2], &http).await;
    let _ = third.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").await;
    let (text, closed) = read_until_closed(&mut third, Duration::from_secs(3)).await;
    assert!(closed && text.is_empty(), "a third connection from one address was served: {text:?}");
    // Another address is served meanwhile, and the first again once it lets go.
    assert!(get_healthz(&http).await.starts_with("HTTP/1.1 200"), "another address is refused");
    drop(held);
    let mut served = String::new();
    for _ in 0..50 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let mut again = connect_from([127, 0, 0, 2], &http).await;
        let _ = again.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").await;
        served = read_until_closed(&mut again, Duration::from_secs(5)).await.0;
        if served.starts_with("HTTP/1.1 200") {
            break;
        }
    }
    assert!(served.starts_with("HTTP/1.1 200"), "the address's slots never came back: {served:?}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_that_asks_nothing_is_closed_after_the_header_timeout() {
    let limits = ConnLimits {
        header_timeout: Duration::from_millis(300),
        idle_timeout: Duration::from_secs(60),
        ..Default::default()
    };
    let server = start_with_net("conn-first-request", test_settings(0), net(limits)).await;
    for port in [&server.grpc, &server.http] {
        let mut silent = TcpStream::connect(addr(port)).await.unwrap();
        let started = Instant::now();
        let (_, closed) = read_until_closed(&mut silent, Duration::from_secs(5)).await;
        assert!(
            closed && started.elapsed() < Duration::from_secs(3),
            "{port}: closed {closed} after {:?}",
            started.elapsed()
        );
    }
    // A connection that has asked stays open past that time, until its idle
    // timeout: a gRPC client's connection after one call, a second later.
    let mut client = server.experiments().await;
    client.list_experiments(sweep::service::grpc::pb::ListExperimentsRequest::default()).await.unwrap();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let metrics = reqwest::get(format!("{}/metrics", server.http)).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("sweep_connections_open{port=\"grpc\"} 1"), "{metrics}");
    drop(client);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_headers_and_slow_bodies_are_cut_off() {
    let limits = ConnLimits {
        header_timeout: Duration::from_millis(300),
        body_timeout: Duration::from_millis(300),
        ..Default::default()
    };
    let server = start_with_net("conn-slow", test_settings(0), net(limits)).await;
    let http = addr(&server.http);

    let mut slow_headers = TcpStream::connect(&http).await.unwrap();
    slow_headers.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n").await.unwrap();
    let started = Instant::now();
    let (_, closed) = read_until_closed(&mut slow_headers, Duration::from_secs(3)).await;
    assert!(closed, "a request whose headers never end is closed");
    assert!(started.elapsed() < Duration::from_secs(2), "{:?}", started.elapsed());

    let mut slow_body = TcpStream::connect(&http).await.unwrap();
    slow_body
        .write_all(b"POST /v1/experiments HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"map\"")
        .await
        .unwrap();
    let started = Instant::now();
    let (text, _) = read_until_closed(&mut slow_body, Duration::from_secs(3)).await;
    assert!(text.starts_with("HTTP/1.1 408"), "{text:?}");
    assert!(text.contains("request_timeout"), "{text:?}");
    assert!(started.elapsed() < Duration::from_secs(2), "{:?}", started.elapsed());
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_are_closed_on_both_ports() {
    let limits = ConnLimits {
        idle_timeout: Duration::from_millis(500),
        header_timeout: Duration::from_secs(30),
        ..Default::default()
    };
    let server = start_with_net("conn-idle", test_settings(0), net(limits)).await;
    // HTTP/1 keep-alive: one request answered, then silence.
    let mut http = TcpStream::connect(addr(&server.http)).await.unwrap();
    http.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").await.unwrap();
    let started = Instant::now();
    let (text, closed) = read_until_closed(&mut http, Duration::from_secs(5)).await;
    assert!(text.starts_with("HTTP/1.1 200"), "{text:?}");
    assert!(closed && started.elapsed() < Duration::from_secs(3), "closed {closed} after {:?}", started.elapsed());
    // gRPC: a connection that never speaks.
    let mut grpc = TcpStream::connect(addr(&server.grpc)).await.unwrap();
    let started = Instant::now();
    let (_, closed) = read_until_closed(&mut grpc, Duration::from_secs(5)).await;
    assert!(closed && started.elapsed() < Duration::from_secs(3), "closed {closed} after {:?}", started.elapsed());
    server.stop().await;
}
