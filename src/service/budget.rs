//! One bound on the memory that request bodies hold while they arrive, over
//! every connection and stream of both ports (`--max-inflight-body-mib`),
//! and a quarter of it per caller. The per-request limits bound one
//! request; this bounds their sum, which connection and stream caps alone
//! leave at caps x streams x 1 MiB, against clients that send slowly.
//!
//! A REST body takes its declared length (the limit when it declares none)
//! from the budget as it starts and gives it back when its handler is done.
//! A gRPC stream takes the largest message length it has declared (tonic
//! reserves that much as soon as a message's 5-byte header arrives) and
//! gives it back when its body is dropped: for a unary call, once the
//! message is decoded. What anyone may call over gRPC without a token has a
//! budget of its own (`App::open_bodies`), so it cannot fill the callers'.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use http_body::Frame;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::access::Caller;
use super::error::ServiceError;

/// How long a body waits for room in the budget before it is refused.
const WAIT_FOR_ROOM: Duration = Duration::from_secs(5);
/// One caller may hold at most this share of the budget (1/4), and never
/// less than one largest request.
const CALLER_SHARE: usize = 4;
const ONE_REQUEST: usize = super::app::MAX_BODY_BYTES + 5;

/// The bytes of request bodies the server may hold at once.
#[derive(Clone, Debug)]
pub struct BodyBudget {
    room: Arc<Semaphore>,
    bytes: usize,
    /// Bytes held per caller (only callers holding some).
    callers: Arc<Mutex<HashMap<Caller, usize>>>,
}

/// Bytes of the budget held for one caller; given back when dropped.
#[derive(Debug)]
pub struct Held {
    permit: OwnedSemaphorePermit,
    caller: Caller,
    callers: Arc<Mutex<HashMap<Caller, usize>>>,
}

impl Held {
    fn bytes(&self) -> usize {
        self.permit.num_permits()
    }

    /// Adds `other`, taken for the same caller (left empty, its drop gives
    /// nothing back).
    fn merge(&mut self, mut other: Held) {
        if let Some(permit) = other.permit.split(other.permit.num_permits()) {
            self.permit.merge(permit);
        }
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        give_back(&self.callers, self.caller, self.permit.num_permits());
    }
}

/// Takes `n` off `caller`'s count.
fn give_back(callers: &Mutex<HashMap<Caller, usize>>, caller: Caller, n: usize) {
    if n == 0 {
        return;
    }
    if let Ok(mut callers) = callers.lock()
        && let Some(held) = callers.get_mut(&caller)
    {
        *held = held.saturating_sub(n);
        if *held == 0 {
            callers.remove(&caller);
        }
    }
}

/// A caller's count raised before its permits are granted: given back if
/// they never are (refused, or the waiting request went away).
struct Promised<'a> {
    callers: &'a Mutex<HashMap<Caller, usize>>,
    caller: Caller,
    n: usize,
}

impl Drop for Promised<'_> {
    fn drop(&mut self) {
        give_back(self.callers, self.caller, self.n);
    }
}

impl BodyBudget {
    pub fn new(bytes: usize) -> BodyBudget {
        BodyBudget { room: Arc::new(Semaphore::new(bytes)), bytes, callers: Default::default() }
    }

    /// Bytes of the budget held or promised to a waiting body now.
    pub fn held(&self) -> usize {
        self.bytes - self.room.available_permits()
    }

    /// [`BodyBudget::take`] without waiting: `None` when the whole budget
    /// has no room now (the caller's count is left as it was).
    fn try_take(&self, caller: Caller, n: usize) -> Option<Result<Held, ServiceError>> {
        if let Err(e) = self.promise(caller, n) {
            return Some(Err(e));
        }
        match self.room.clone().try_acquire_many_owned(n as u32) {
            Ok(permit) => Some(Ok(Held { permit, caller, callers: self.callers.clone() })),
            Err(_) => {
                give_back(&self.callers, caller, n);
                None
            }
        }
    }

    /// Takes `n` bytes for `caller`, waiting up to [`WAIT_FOR_ROOM`] for
    /// room in the whole budget; refused at once past the caller's share.
    async fn take(&self, caller: Caller, n: usize) -> Result<Held, ServiceError> {
        self.promise(caller, n)?;
        let mut promised = Promised { callers: &self.callers, caller, n };
        match tokio::time::timeout(WAIT_FOR_ROOM, self.room.clone().acquire_many_owned(n as u32)).await {
            Ok(Ok(permit)) => {
                promised.n = 0;
                Ok(Held { permit, caller, callers: self.callers.clone() })
            }
            Ok(Err(_)) | Err(_) => Err(self.refusal()),
        }
    }

    /// [`BodyBudget::take`] within a request's body `deadline` (408 past it).
    async fn take_by(
        &self,
        caller: Caller,
        n: usize,
        deadline: tokio::time::Instant,
        seconds: u64,
    ) -> Result<Held, ServiceError> {
        match tokio::time::timeout_at(deadline, self.take(caller, n)).await {
            Ok(taken) => taken,
            Err(_) => Err(ServiceError::RequestTimeout { seconds }),
        }
    }

    /// Counts `n` more for `caller`, or refuses past its share.
    fn promise(&self, caller: Caller, n: usize) -> Result<(), ServiceError> {
        let share = (self.bytes / CALLER_SHARE).max(ONE_REQUEST);
        let Ok(mut callers) = self.callers.lock() else { return Err(self.refusal()) };
        let mine = callers.get(&caller).copied().unwrap_or(0);
        if mine + n > share {
            return Err(ServiceError::ResourceExhausted {
                message: format!(
                    "this caller's request bodies hold {} KiB; one caller may hold {} MiB (a quarter of --max-inflight-body-mib, at least one request)",
                    mine >> 10,
                    share >> 20
                ),
                retry_after_seconds: 1,
            });
        }
        *callers.entry(caller).or_insert(0) += n;
        Ok(())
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
    /// declared length (else the limit) taken from the budget for `caller`
    /// up front; `None` takes nothing (a body already counted).
    pub async fn read(
        &self,
        body: Body,
        limit: usize,
        timeout: Duration,
        caller: Option<Caller>,
        declared: Option<usize>,
    ) -> Result<(Bytes, Option<Held>), ServiceError> {
        use tokio_stream::StreamExt;
        let seconds = timeout.as_secs().max(1);
        let deadline = tokio::time::Instant::now() + timeout;
        let mut held: Option<Held> = None;
        if declared.is_some_and(|n| n > limit) {
            // Read (and drop) up to the limit first, as for a body found too
            // long on the way: a client still sending is not cut off before
            // it can read the answer. Nothing is kept, so nothing is counted.
            let mut chunks = body.into_data_stream();
            let mut seen = 0;
            while seen <= limit {
                match tokio::time::timeout_at(deadline, chunks.next()).await {
                    Ok(Some(Ok(data))) => seen += data.len(),
                    _ => break,
                }
            }
            return Err(ServiceError::PayloadTooLarge { limit });
        }
        if let Some(caller) = caller {
            // All at once, so that bodies half-read cannot wait on each
            // other: the declared length, or the limit when none is given.
            let n = declared.unwrap_or(limit);
            if n > 0 {
                held = Some(self.take_by(caller, n, deadline, seconds).await?);
            }
        }
        let mut chunks = body.into_data_stream();
        let mut bytes = Vec::new();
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
            bytes.extend_from_slice(&data);
            let counted = held.as_ref().map_or(0, Held::bytes);
            if let Some(caller) = caller
                && bytes.len() > counted
            {
                let more = self.take_by(caller, bytes.len() - counted, deadline, seconds).await?;
                match held.as_mut() {
                    Some(h) => h.merge(more),
                    None => held = Some(more),
                }
            }
        }
        Ok((Bytes::from(bytes), held))
    }

    /// A gRPC request body that holds its declared message lengths (at most `cap` each: longer ones tonic refuses before
    /// reserving) in the budget for `caller`.
    pub fn grpc_body(&self, inner: Body, cap: usize, caller: Caller) -> Body {
        Body::new(GrpcBody {
            inner,
            budget: self.clone(),
            caller,
            cap,
            framing: Framing::default(),
            held: None,
            waiting: None,
        })
    }
}

/// Marks a request whose body is already counted in the budget.
#[derive(Clone, Copy, Debug)]
pub struct BodyCounted;

/// A request's `Content-Length`, if it gives one.
pub fn declared_length(headers: &axum::http::HeaderMap) -> Option<usize> {
    headers.get(axum::http::header::CONTENT_LENGTH)?.to_str().ok()?.trim().parse().ok()
}

type Acquire = Pin<Box<dyn Future<Output = Result<Held, ServiceError>> + Send>>;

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
    budget: BodyBudget,
    caller: Caller,
    cap: usize,
    framing: Framing,
    held: Option<Held>,
    /// A frame passed on once the budget has room for what it declared.
    waiting: Option<(Frame<Bytes>, Acquire)>,
}

impl GrpcBody {
    fn keep(&mut self, more: Held) {
        match self.held.as_mut() {
            Some(h) => h.merge(more),
            None => self.held = Some(more),
        }
    }
}

/// A refusal as the error of a request body: tonic answers with its status.
fn body_error(e: ServiceError) -> axum::Error {
    axum::Error::new(tonic::Status::from(e))
}

impl http_body::Body for GrpcBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        let this = &mut *self;
        if this.waiting.is_none() {
            let frame = match Pin::new(&mut this.inner).poll_frame(cx) {
                Poll::Ready(Some(Ok(frame))) => frame,
                other => return other,
            };
            let need = match frame.data_ref() {
                Some(data) => this.framing.feed(data),
                None => 0,
            };
            // Longer than the service takes: tonic refuses it (OUT_OF_RANGE)
            // before reserving anything, so there is nothing to count.
            if need > this.cap {
                return Poll::Ready(Some(Ok(frame)));
            }
            let more = need.saturating_sub(this.held.as_ref().map_or(0, Held::bytes));
            if more == 0 {
                return Poll::Ready(Some(Ok(frame)));
            }
            // Room now (the common case): no future to build.
            match this.budget.try_take(this.caller, more) {
                Some(Ok(more)) => {
                    this.keep(more);
                    return Poll::Ready(Some(Ok(frame)));
                }
                Some(Err(e)) => return Poll::Ready(Some(Err(body_error(e)))),
                None => {}
            }
            let (budget, caller) = (this.budget.clone(), this.caller);
            this.waiting = Some((frame, Box::pin(async move { budget.take(caller, more).await })));
        }
        let Some((_, acquire)) = this.waiting.as_mut() else { unreachable!("set above") };
        let more = match acquire.as_mut().poll(cx) {
            Poll::Pending => return Poll::Pending,
            Poll::Ready(Ok(more)) => more,
            Poll::Ready(Err(e)) => {
                this.waiting = None;
                return Poll::Ready(Some(Err(body_error(e))));
            }
        };
        this.keep(more);
        let Some((frame, _)) = this.waiting.take() else { unreachable!("checked above") };
        Poll::Ready(Some(Ok(frame)))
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
