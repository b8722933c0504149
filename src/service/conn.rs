//! Both ports accept connections here: caps on open connections (in all and
//! per address), optional TLS (client certificates included), header,
//! first-request and idle timeouts, and a drain on shutdown. Each connection is served by hyper with the port's router;
//! requests carry a [`Peer`] extension (address, TLS client identity).

use std::io;
use std::net::{IpAddr, SocketAddr};
use std::panic::AssertUnwindSafe;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures_util::stream::FuturesUnordered;
use futures_util::{FutureExt, StreamExt};
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, mpsc, watch};
use tokio_rustls::TlsAcceptor;
use tower::ServiceExt;
use tracing::debug;

use super::counted::PerKey;

/// Bounds of one port's connections.
#[derive(Clone, Copy, Debug)]
pub struct ConnLimits {
    /// Open connections at most; further ones are closed at once.
    pub max_connections: usize,
    /// Open connections from one address at most.
    pub max_connections_per_address: usize,
    /// Time for a TLS handshake, for an HTTP/1 request's headers, and for a
    /// new connection's first request: a socket that asks nothing must not
    /// hold a slot for the whole idle timeout.
    pub header_timeout: Duration,
    /// A connection with no open request for this long is closed.
    pub idle_timeout: Duration,
    /// Time for a whole request body to arrive.
    pub body_timeout: Duration,
}

impl Default for ConnLimits {
    fn default() -> Self {
        ConnLimits {
            max_connections: 1024,
            max_connections_per_address: 256,
            header_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(300),
            body_timeout: Duration::from_secs(30),
        }
    }
}

/// Who is on the other end of a request's connection.
#[derive(Clone, Debug)]
pub struct Peer {
    pub addr: SocketAddr,
    /// The common name of the client certificate verified by mutual TLS.
    pub client_name: Option<String>,
}

/// Connections of one port, for the metrics.
#[derive(Debug, Default)]
pub struct ConnCounters {
    pub open: AtomicU64,
    pub refused: AtomicU64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    /// HTTP/1.1 and HTTP/2 (REST, dashboard).
    Http,
    /// HTTP/2 only (gRPC).
    Grpc,
}

/// Accepts and serves connections until `stop` turns true, then asks every
/// open connection to finish and waits for them.
pub async fn serve_port(
    listener: TcpListener,
    router: axum::Router,
    protocol: Protocol,
    limits: ConnLimits,
    tls: Option<TlsAcceptor>,
    counters: Arc<ConnCounters>,
    mut stop: watch::Receiver<bool>,
) {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let per_address: PerKey<IpAddr> = PerKey::default();
    loop {
        let (tcp, addr) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(pair) => pair,
                Err(e) => {
                    // Out of file descriptors and the like: back off, go on.
                    debug!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = stopped(&mut stop) => break,
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            counters.refused.fetch_add(1, Ordering::Relaxed);
            drop(tcp);
            continue;
        };
        let Some(address_slot) = per_address.take(addr.ip(), limits.max_connections_per_address) else {
            counters.refused.fetch_add(1, Ordering::Relaxed);
            drop(tcp);
            continue;
        };
        // Small request/response pairs must not wait for Nagle's algorithm.
        let _ = tcp.set_nodelay(true);
        let (router, tls, counters, stop) = (router.clone(), tls.clone(), counters.clone(), stop.clone());
        tokio::spawn(async move {
            counters.open.fetch_add(1, Ordering::Relaxed);
            serve_connection(tcp, addr, router, protocol, limits, tls, stop).await;
            counters.open.fetch_sub(1, Ordering::Relaxed);
            drop(address_slot);
            drop(slot);
        });
    }
    // Every slot back means every connection has ended.
    let _ = slots.acquire_many(limits.max_connections as u32).await;
}

async fn serve_connection(
    tcp: TcpStream,
    addr: SocketAddr,
    router: axum::Router,
    protocol: Protocol,
    limits: ConnLimits,
    tls: Option<TlsAcceptor>,
    mut stop: watch::Receiver<bool>,
) {
    let (stream, client_name) = match tls {
        None => (Stream::Plain(tcp), None),
        Some(acceptor) => match tokio::time::timeout(limits.header_timeout, acceptor.accept(tcp)).await {
            Ok(Ok(tls)) => {
                let name = tls.get_ref().1.peer_certificates().and_then(|c| c.first()).and_then(|c| common_name(c));
                (Stream::Tls(Box::new(tls)), name)
            }
            Ok(Err(e)) => {
                debug!(%addr, error = %e, "TLS handshake failed");
                return;
            }
            Err(_) => {
                debug!(%addr, "TLS handshake timed out");
                return;
            }
        },
    };
    let activity = Arc::new(Activity::new());
    let io = TokioIo::new(stream);
    let peer = Peer { addr, client_name };
    let requests = activity.clone();
    let service = hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
        req.extensions_mut().insert(peer.clone());
        // The connection is busy from a request's start until its response
        // body has been sent or dropped (streams included).
        let busy = Busy::new(requests.clone());
        let response = router.clone().oneshot(req);
        async move {
            let response = response.await?;
            Ok::<_, std::convert::Infallible>(
                response.map(|body| axum::body::Body::new(BusyBody { inner: body, _busy: busy })),
            )
        }
    });
    let (streams_tx, mut new_streams) = mpsc::unbounded_channel();
    let exec = StreamExec { streams: streams_tx, inline: Arc::new(AtomicU64::new(0)) };
    let mut builder = hyper_util::server::conn::auto::Builder::new(exec);
    if protocol == Protocol::Grpc {
        builder = builder.http2_only();
    }
    builder.http1().timer(TokioTimer::new()).header_read_timeout(limits.header_timeout);
    builder
        .http2()
        .timer(TokioTimer::new())
        // Bounds per connection: concurrent streams, and a dead peer is
        // noticed by keepalive pings instead of holding a stream forever.
        .max_concurrent_streams(256)
        .keep_alive_interval(Duration::from_secs(30))
        .keep_alive_timeout(Duration::from_secs(10));
    let conn = builder.serve_connection_with_upgrades(io, service);
    tokio::pin!(conn);
    let first_request = tokio::time::sleep(limits.header_timeout);
    tokio::pin!(first_request);
    let mut closing = false;
    let mut streams = FuturesUnordered::new();
    loop {
        tokio::select! {
            // The streams first, then the connection: every response that is
            // ready by now is queued before the connection writes, so they
            // leave in one write.
            biased;
            Some(()) = streams.next(), if !streams.is_empty() => {}
            Some(stream) = new_streams.recv() => streams.push(stream),
            result = conn.as_mut() => {
                if let Err(e) = result {
                    debug!(%addr, error = %e, "connection ended with an error");
                }
                break;
            }
            // Nothing to finish on a connection that never asked anything.
            // (Asked again: a request may have begun since this wait did.)
            _ = &mut first_request, if !activity.asked() => {
                if !activity.asked() {
                    debug!(%addr, "closing a connection that sent no request in time");
                    break;
                }
            }
            _ = activity.idle_for(limits.idle_timeout), if !closing => {
                debug!(%addr, "closing an idle connection");
                closing = true;
                conn.as_mut().graceful_shutdown();
            }
            _ = stopped(&mut stop), if !closing => {
                closing = true;
                conn.as_mut().graceful_shutdown();
            }
        }
    }
    // Inline streams still running end with their connection (its peer is
    // gone, no answer could reach it); a draining connection ends only once
    // its streams have finished, as they are driven by this loop.
}

/// A connection's HTTP/2 streams, run inside the connection's own task
/// rather than one task each (hyper's default) while few are in flight:
/// responses that become ready together then go out in one `writev` (one
/// per response cost a quarter of the server's time under load), and no
/// response waits for a wake-up from another thread. Beyond
/// [`INLINE_STREAMS`] in flight, further streams get tasks of their own, so
/// that one busy connection still uses every core. The queue holds at most
/// that many streams.
#[derive(Clone)]
struct StreamExec {
    streams: mpsc::UnboundedSender<Pin<Box<dyn Future<Output = ()> + Send>>>,
    inline: Arc<AtomicU64>,
}

/// At most this many of a connection's streams run inside its task at once
/// (h2load on Act: 8 connections x 8 streams gained 75 % inline; 1 x 64
/// lost 18 % with every stream inline, so beyond this they are spawned).
const INLINE_STREAMS: u64 = 16;

impl<F> hyper::rt::Executor<F> for StreamExec
where
    F: Future<Output = ()> + Send + 'static,
{
    fn execute(&self, stream: F) {
        if self.inline.fetch_add(1, Ordering::AcqRel) >= INLINE_STREAMS {
            self.inline.fetch_sub(1, Ordering::AcqRel);
            tokio::spawn(stream);
            return;
        }
        // Fails only once the connection's loop has ended: no one is left to
        // answer.
        let _ = self.streams.send(inline_stream(stream, InlineStream(self.inline.clone())));
    }
}

/// One inline stream, counted out when it ends. A panic in its handler ends
/// this stream alone, as it would in a task of its own, instead of the
/// connection's task and every stream on it.
fn inline_stream<F>(stream: F, done: InlineStream) -> Pin<Box<dyn Future<Output = ()> + Send>>
where
    F: Future<Output = ()> + Send + 'static,
{
    Box::pin(async move {
        if AssertUnwindSafe(stream).catch_unwind().await.is_err() {
            debug!("a request's handler panicked; its stream was dropped");
        }
        drop(done);
    })
}

/// Counts an inline stream out when it ends or is dropped.
struct InlineStream(Arc<AtomicU64>);

impl Drop for InlineStream {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// A connection's open requests, and when the last one started or ended.
/// Bytes alone do not count: HTTP/2 pings would keep a connection that
/// asks nothing alive for ever.
struct Activity {
    epoch: Instant,
    last_millis: AtomicU64,
    in_flight: AtomicU64,
    requests: AtomicU64,
}

impl Activity {
    fn new() -> Activity {
        Activity {
            epoch: Instant::now(),
            last_millis: AtomicU64::new(0),
            in_flight: AtomicU64::new(0),
            requests: AtomicU64::new(0),
        }
    }

    /// Whether any request has started on this connection.
    fn asked(&self) -> bool {
        self.requests.load(Ordering::Relaxed) > 0
    }

    fn touch(&self) {
        self.last_millis.store(self.epoch.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    /// Resolves once no request has been open for `limit`.
    async fn idle_for(&self, limit: Duration) {
        loop {
            if self.in_flight.load(Ordering::Relaxed) > 0 {
                tokio::time::sleep(limit).await;
                continue;
            }
            let last = self.epoch + Duration::from_millis(self.last_millis.load(Ordering::Relaxed));
            let deadline = last + limit;
            if Instant::now() >= deadline {
                return;
            }
            tokio::time::sleep_until(deadline.into()).await;
        }
    }
}

enum Stream {
    Plain(TcpStream),
    Tls(Box<tokio_rustls::server::TlsStream<TcpStream>>),
}

/// One open request of a connection.
struct Busy(Arc<Activity>);

impl Busy {
    fn new(activity: Arc<Activity>) -> Busy {
        activity.in_flight.fetch_add(1, Ordering::Relaxed);
        activity.requests.fetch_add(1, Ordering::Relaxed);
        activity.touch();
        Busy(activity)
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        self.0.touch();
        self.0.in_flight.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A response body that keeps its request counted until it is done.
struct BusyBody {
    inner: axum::body::Body,
    _busy: Busy,
}

impl http_body::Body for BusyBody {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

impl AsyncRead for Stream {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        match &mut *self {
            Stream::Plain(s) => Pin::new(s).poll_read(cx, buf),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for Stream {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        match &mut *self {
            Stream::Plain(s) => Pin::new(s).poll_write(cx, data),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, data),
        }
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut *self {
            Stream::Plain(s) => Pin::new(s).poll_flush(cx),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut *self {
            Stream::Plain(s) => Pin::new(s).poll_shutdown(cx),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match &mut *self {
            Stream::Plain(s) => Pin::new(s).poll_write_vectored(cx, bufs),
            Stream::Tls(s) => Pin::new(s.as_mut()).poll_write_vectored(cx, bufs),
        }
    }

    fn is_write_vectored(&self) -> bool {
        match self {
            Stream::Plain(s) => s.is_write_vectored(),
            Stream::Tls(s) => s.is_write_vectored(),
        }
    }
}

/// The subject's common name (OID 2.5.4.3) of a DER certificate that TLS
/// has already verified; `None` unless there is exactly one, a printable
/// ASCII string.
pub fn common_name(der: &[u8]) -> Option<String> {
    let (_, cert, _) = tlv(der)?;
    let (_, mut tbs, _) = tlv(cert)?;
    // version [0] is optional; then serial, signature, issuer, validity.
    if tbs.first() == Some(&0xA0) {
        tbs = tlv(tbs)?.2;
    }
    for _ in 0..4 {
        tbs = tlv(tbs)?.2;
    }
    let (_, mut subject, _) = tlv(tbs)?;
    const CN: &[u8] = &[0x55, 0x04, 0x03];
    let mut found = None;
    while !subject.is_empty() {
        let (_, mut rdn, rest) = tlv(subject)?;
        subject = rest;
        while !rdn.is_empty() {
            let (_, attribute, rest) = tlv(rdn)?;
            rdn = rest;
            let (tag, oid, value) = tlv(attribute)?;
            if tag == 0x06 && oid == CN {
                // UTF8String, PrintableString or IA5String only, printable
                // ASCII only; a second common name makes the subject
                // ambiguous, so none is taken.
                let (kind, text, _) = tlv(value)?;
                if found.is_some() || !matches!(kind, 0x0C | 0x13 | 0x16) {
                    return None;
                }
                let text = String::from_utf8(text.to_vec()).ok()?;
                if text.is_empty() || !text.chars().all(|c| c.is_ascii_graphic()) {
                    return None;
                }
                found = Some(text);
            }
        }
    }
    found
}

/// One DER element: (tag, contents, what follows). Single-byte tags only,
/// which is all a certificate's outer structure and names use.
fn tlv(input: &[u8]) -> Option<(u8, &[u8], &[u8])> {
    let (&tag, rest) = input.split_first()?;
    let (&first, rest) = rest.split_first()?;
    let (len, rest) = if first < 0x80 {
        (first as usize, rest)
    } else {
        let n = (first & 0x7f) as usize;
        if n == 0 || n > 4 || rest.len() < n {
            return None;
        }
        let len = rest[..n].iter().fold(0usize, |acc, b| (acc << 8) | *b as usize);
        (len, &rest[n..])
    };
    (rest.len() >= len).then(|| (tag, &rest[..len], &rest[len..]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An inline stream whose handler panics ends by itself and is counted
    /// out; the task that polls it goes on.
    #[tokio::test]
    async fn a_panicking_inline_stream_ends_alone() {
        let count = Arc::new(AtomicU64::new(2));
        let panicking = inline_stream(async { panic!("handler bug") }, InlineStream(count.clone()));
        let fine = inline_stream(async {}, InlineStream(count.clone()));
        panicking.await;
        assert_eq!(count.load(Ordering::Acquire), 1);
        fine.await;
        assert_eq!(count.load(Ordering::Acquire), 0);
    }

    #[test]
    fn der_lengths_short_and_long() {
        assert_eq!(tlv(&[0x04, 0x02, 1, 2, 9]), Some((0x04, &[1u8, 2][..], &[9u8][..])));
        let mut long = vec![0x04, 0x81, 200];
        long.extend(std::iter::repeat_n(7, 200));
        assert_eq!(tlv(&long).map(|(_, c, r)| (c.len(), r.len())), Some((200, 0)));
        assert_eq!(tlv(&[0x04, 0x05, 1]), None, "truncated");
        assert_eq!(tlv(&[0x04, 0x85, 1, 1, 1, 1, 1]), None, "length of 5 bytes");
        assert_eq!(tlv(&[]), None);
    }
}
