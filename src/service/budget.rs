//! One bound on the memory that request bodies hold, over every connection
//! and stream of both ports (`--max-inflight-body-mib`). The per-request
//! limits bound one request; this bounds their sum, which connection and
//! stream caps alone leave at caps x streams x 1 MiB.
//!
//! A REST body takes its bytes from the budget as they arrive and gives them
//! back when its handler is done. A gRPC request body takes, per stream, the
//! largest message length it has declared (tonic reserves that much as soon
//! as a message's 5-byte header arrives) and gives it back when the stream's
//! body is dropped.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use http_body::Frame;
use tokio::sync::{AcquireError, OwnedSemaphorePermit, Semaphore};

use super::error::ServiceError;

/// How long a REST body waits for room in the budget before it is refused.
const WAIT_FOR_ROOM: Duration = Duration::from_secs(5);

/// The bytes of request bodies the server may hold at once.
#[derive(Clone, Debug)]
pub struct BodyBudget {
    room: Arc<Semaphore>,
    bytes: usize,
}

impl BodyBudget {
    pub fn new(bytes: usize) -> BodyBudget {
        BodyBudget { room: Arc::new(Semaphore::new(bytes)), bytes }
    }

    /// Bytes of the budget held now.
    pub fn held(&self) -> usize {
        self.bytes - self.room.available_permits()
    }

    fn refusal(&self) -> ServiceError {
        ServiceError::ResourceExhausted {
            message: format!(
                "the server holds {} MiB of request bodies, the most it may (--max-inflight-body-mib); retry in a moment",
                self.bytes >> 20
            ),
            retry_after_seconds: 1,
        }
    }

    /// Reads a REST body of at most `limit` bytes within `timeout`, its
    /// bytes taken from the budget; the permit gives them back when dropped.
    pub async fn read(
        &self,
        body: Body,
        limit: usize,
        timeout: Duration,
    ) -> Result<(Bytes, Option<OwnedSemaphorePermit>), ServiceError> {
        use tokio_stream::StreamExt;
        let seconds = timeout.as_secs().max(1);
        let deadline = tokio::time::Instant::now() + timeout;
        let mut chunks = body.into_data_stream();
        let mut bytes = Vec::new();
        let mut held: Option<OwnedSemaphorePermit> = None;
        loop {
            let data = match tokio::time::timeout_at(deadline, chunks.next()).await {
                Err(_) => return Err(ServiceError::RequestTimeout { seconds }),
                Ok(None) => break,
                Ok(Some(Err(_))) => return Err(ServiceError::invalid("", "the request body could not be read")),
                Ok(Some(Ok(data))) => data,
            };
            if bytes.len() + data.len() > limit {
                return Err(ServiceError::PayloadTooLarge { limit });
            }
            if !data.is_empty() {
                let wait = WAIT_FOR_ROOM.min(deadline.saturating_duration_since(tokio::time::Instant::now()));
                let more = self.room.clone().acquire_many_owned(data.len() as u32);
                let permit = match tokio::time::timeout(wait, more).await {
                    Ok(Ok(permit)) => permit,
                    Ok(Err(_)) | Err(_) => return Err(self.refusal()),
                };
                match held.as_mut() {
                    Some(h) => h.merge(permit),
                    None => held = Some(permit),
                }
            }
            bytes.extend_from_slice(&data);
        }
        Ok((Bytes::from(bytes), held))
    }

    /// A gRPC request body that holds its declared message lengths (at most
    /// `cap` each: longer ones tonic refuses before reserving) in the budget.
    pub fn grpc_body(&self, inner: Body, cap: usize) -> Body {
        Body::new(GrpcBody {
            inner,
            room: self.room.clone(),
            cap,
            framing: Framing::default(),
            held: None,
            waiting: None,
        })
    }
}

type Acquire = Pin<Box<dyn Future<Output = Result<OwnedSemaphorePermit, AcquireError>> + Send>>;

/// Where a stream is in gRPC's length-prefixed framing.
#[derive(Default)]
struct Framing {
    header: [u8; 5],
    header_len: usize,
    /// Bytes of the current message still to come.
    remaining: usize,
    /// The largest message length declared so far, prefix included.
    largest: usize,
}

impl Framing {
    /// Reads `data` and returns the largest declared length so far.
    fn feed(&mut self, mut data: &[u8]) -> usize {
        while !data.is_empty() {
            if self.remaining > 0 {
                let n = self.remaining.min(data.len());
                self.remaining -= n;
                data = &data[n..];
                continue;
            }
            let n = (5 - self.header_len).min(data.len());
            self.header[self.header_len..self.header_len + n].copy_from_slice(&data[..n]);
            self.header_len += n;
            data = &data[n..];
            if self.header_len == 5 {
                let len = u32::from_be_bytes([self.header[1], self.header[2], self.header[3], self.header[4]]) as usize;
                self.largest = self.largest.max(len + 5);
                self.remaining = len;
                self.header_len = 0;
            }
        }
        self.largest
    }
}

struct GrpcBody {
    inner: Body,
    room: Arc<Semaphore>,
    cap: usize,
    framing: Framing,
    held: Option<OwnedSemaphorePermit>,
    /// A frame passed on once the budget has room for what it declared.
    waiting: Option<(Frame<Bytes>, Acquire)>,
}

impl GrpcBody {
    fn held(&self) -> usize {
        self.held.as_ref().map_or(0, OwnedSemaphorePermit::num_permits)
    }

    fn keep(&mut self, permit: OwnedSemaphorePermit) {
        match self.held.as_mut() {
            Some(h) => h.merge(permit),
            None => self.held = Some(permit),
        }
    }
}

impl http_body::Body for GrpcBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        let this = &mut *self;
        if let Some((_, acquire)) = this.waiting.as_mut() {
            let permit = match acquire.as_mut().poll(cx) {
                Poll::Pending => return Poll::Pending,
                Poll::Ready(Ok(permit)) => permit,
                Poll::Ready(Err(e)) => return Poll::Ready(Some(Err(axum::Error::new(e)))),
            };
            this.keep(permit);
            let Some((frame, _)) = this.waiting.take() else { unreachable!("waiting checked above") };
            return Poll::Ready(Some(Ok(frame)));
        }
        let frame = match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => frame,
            other => return other,
        };
        let need = match frame.data_ref() {
            Some(data) => this.framing.feed(data).min(this.cap),
            None => 0,
        };
        let more = need.saturating_sub(this.held());
        if more == 0 {
            return Poll::Ready(Some(Ok(frame)));
        }
        match this.room.clone().try_acquire_many_owned(more as u32) {
            Ok(permit) => {
                this.keep(permit);
                Poll::Ready(Some(Ok(frame)))
            }
            Err(_) => {
                // Wait for room; the port's body timeout ends a wait that
                // lasts too long.
                let mut acquire: Acquire = Box::pin(this.room.clone().acquire_many_owned(more as u32));
                match acquire.as_mut().poll(cx) {
                    Poll::Ready(Ok(permit)) => {
                        this.keep(permit);
                        Poll::Ready(Some(Ok(frame)))
                    }
                    Poll::Ready(Err(e)) => Poll::Ready(Some(Err(axum::Error::new(e)))),
                    Poll::Pending => {
                        this.waiting = Some((frame, acquire));
                        Poll::Pending
                    }
                }
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.waiting.is_none() && self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(len: usize) -> Vec<u8> {
        let mut m = vec![0u8];
        m.extend_from_slice(&(len as u32).to_be_bytes());
        m.extend(std::iter::repeat_n(7u8, len));
        m
    }

    /// Declared lengths are found however the messages are cut into frames.
    #[test]
    fn framing_finds_each_declared_length_across_frames() {
        let stream: Vec<u8> = [message(10), message(300), message(0), message(20)].concat();
        for cut in [1, 2, 3, 5, 7, 64, 1000] {
            let mut f = Framing::default();
            let mut seen = Vec::new();
            for chunk in stream.chunks(cut) {
                seen.push(f.feed(chunk));
            }
            assert_eq!(*seen.last().unwrap_or(&0), 305, "cut {cut}");
            assert_eq!((f.remaining, f.header_len), (0, 0), "cut {cut}");
        }
    }
}
