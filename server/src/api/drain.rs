//! Reading the rest of a request body that an error answered before it was read.
//!
//! A REST handler may refuse a request before it has read the body: a bad key, a malformed
//! query string, a body over `limits.max_upload_bytes`. hyper then closes the connection with
//! bytes still unread, and an HTTP/1 client that writes its whole body before it reads the
//! response (reqwest, curl, most scripts) gets a broken pipe instead of the 4xx that says what
//! is wrong. This middleware keeps a handle on the request body; when the response is an error,
//! it reads and drops what the handler left, at most `limits.max_upload_bytes` more bytes and
//! for at most `limits.request_timeout_s`, and only then answers. Nothing read here is kept,
//! so the bound costs time, not memory. A successful response is not held back, nor is a 408
//! (the body was too slow already): it is answered at once and the connection closed.
//!
//! The handler's side of the body also enforces `limits.min_body_bytes_per_s`: after
//! `limits.min_body_grace_s`, a body whose bytes so far are fewer than the rate times the
//! time since the request began fails with [`SlowBody`] (a 408 through [`body_error`]), so a
//! client that stalls mid-upload frees its upload slot within seconds, not after
//! `limits.request_timeout_s`.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::Response;
use http_body_util::BodyExt;
use hyper::body::{Body as _, Frame, SizeHint};

use crate::app::App;

/// The request body, shared between the handler (through [`Tap`]) and the middleware.
type Shared = Arc<Mutex<Body>>;

fn lock(shared: &Shared) -> MutexGuard<'_, Body> {
    // A panic while polling leaves the body as it was; reading on is still sound.
    shared
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A body that arrived slower than `limits.min_body_bytes_per_s`.
#[derive(Debug, thiserror::Error)]
#[error(
    "request body arrived at {bytes} bytes in {seconds:.1} s, slower than \
     limits.min_body_bytes_per_s = {min_rate}"
)]
pub struct SlowBody {
    pub bytes: u64,
    pub seconds: f64,
    pub min_rate: f64,
}

/// The minimum body rate of [`Tap`]: the deadline by which more bytes must arrive.
struct Rate {
    start: tokio::time::Instant,
    bytes: u64,
    /// Bytes per second; 0: none.
    min_rate: f64,
    grace: Duration,
    /// Made the first time the body waits for bytes (most bodies never do), then moved to
    /// [`Rate::due`] whenever it waits again.
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Rate {
    fn new(min_rate: f64, grace: Duration) -> Self {
        Self {
            start: tokio::time::Instant::now(),
            bytes: 0,
            min_rate,
            grace,
            deadline: None,
        }
    }

    /// When the bytes so far stop being enough: `start + max(grace, bytes / rate)`.
    fn due(&self) -> tokio::time::Instant {
        let earned = Duration::from_secs_f64(self.bytes as f64 / self.min_rate);
        self.start + self.grace.max(earned)
    }

    /// Whether the body, waiting now, has fallen below the rate (else the waker is set for
    /// when it would).
    fn lapsed(&mut self, cx: &mut Context<'_>) -> bool {
        let due = self.due();
        let deadline = self
            .deadline
            .get_or_insert_with(|| Box::pin(tokio::time::sleep_until(due)));
        if deadline.deadline() != due {
            deadline.as_mut().reset(due);
        }
        deadline.as_mut().poll(cx).is_ready()
    }
}

/// The body the handler reads: every frame comes from the shared body, at the minimum rate.
struct Tap(Shared, Rate);

impl hyper::body::Body for Tap {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = self.get_mut();
        let polled = Pin::new(&mut *lock(&this.0)).poll_frame(cx);
        let rate = &mut this.1;
        if rate.min_rate <= 0.0 {
            return polled;
        }
        match polled {
            Poll::Ready(Some(Ok(frame))) => {
                rate.bytes += frame.data_ref().map_or(0, |d| d.len() as u64);
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Pending if rate.lapsed(cx) => {
                Poll::Ready(Some(Err(axum::Error::new(SlowBody {
                    bytes: rate.bytes,
                    seconds: rate.start.elapsed().as_secs_f64(),
                    min_rate: rate.min_rate,
                }))))
            }
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        lock(&self.0).is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        lock(&self.0).size_hint()
    }
}

/// Middleware of the REST routes: after an error response, the unread rest of the body is
/// read and dropped (bounded as the module header says) before the response goes out.
pub async fn drain_after_error(State(app): State<App>, req: Request, next: Next) -> Response {
    let (parts, body) = req.into_parts();
    let shared: Shared = Arc::new(Mutex::new(body));
    let limits = &app.config.limits;
    let rate = Rate::new(
        limits.min_body_bytes_per_s,
        Duration::from_secs_f64(limits.min_body_grace_s),
    );
    let mut response = next
        .run(Request::from_parts(
            parts,
            Body::new(Tap(shared.clone(), rate)),
        ))
        .await;
    if response.status() == axum::http::StatusCode::REQUEST_TIMEOUT {
        // The body took too long already: answer now and close, rather than read on for
        // another `limits.request_timeout_s`.
        response.headers_mut().insert(
            axum::http::header::CONNECTION,
            axum::http::HeaderValue::from_static("close"),
        );
        return response;
    }
    if response.status().is_client_error() || response.status().is_server_error() {
        let rest = std::mem::replace(&mut *lock(&shared), Body::empty());
        let limits = &app.config.limits;
        let timeout = Duration::from_secs_f64(limits.request_timeout_s);
        let drained = tokio::time::timeout(timeout, drop_bytes(rest, limits.max_upload_bytes));
        if let Ok(n) = drained.await {
            if n > 0 {
                tracing::debug!(bytes = n, status = %response.status(), "read the unread body of a refused request");
            }
        }
    }
    response
}

/// The error a handler answers when reading its body failed: 408 when the body was slower
/// than the minimum rate ([`SlowBody`] anywhere in the error's sources), else 400 `what`.
pub fn body_error(e: &(dyn std::error::Error + 'static), what: &str) -> crate::error::ApiError {
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cause {
        if let Some(slow) = c.downcast_ref::<SlowBody>() {
            return crate::error::ApiError::Timeout(slow.to_string());
        }
        cause = c.source();
    }
    crate::error::ApiError::InvalidArgument(format!("{what}: {e}"))
}

/// Reads and drops `body` until it ends, fails, or `budget` bytes are read; returns the count.
async fn drop_bytes(mut body: Body, budget: u64) -> u64 {
    let mut read = 0u64;
    while read < budget && !body.is_end_stream() {
        match body.frame().await {
            Some(Ok(frame)) => {
                read += frame.data_ref().map_or(0, |d| d.len() as u64);
            }
            _ => break,
        }
    }
    read
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunks(n: usize, size: usize) -> Body {
        let items = (0..n).map(move |_| Ok::<_, std::io::Error>(Bytes::from(vec![7u8; size])));
        Body::from_stream(tokio_stream::iter(items))
    }

    #[tokio::test]
    async fn the_rest_of_a_body_is_read_up_to_the_budget() {
        assert_eq!(drop_bytes(chunks(4, 100), 1_000).await, 400);
        // The budget stops the reading at the first chunk that reaches it.
        assert_eq!(drop_bytes(chunks(40, 100), 250).await, 300);
        assert_eq!(drop_bytes(Body::empty(), 1_000).await, 0);
    }

    #[tokio::test]
    async fn the_handler_and_the_middleware_read_one_body() {
        let shared: Shared = Arc::new(Mutex::new(chunks(3, 10)));
        let mut tap = Body::new(Tap(shared.clone(), Rate::new(0.0, Duration::ZERO)));
        let first = tap.frame().await.expect("a frame").expect("data");
        assert_eq!(first.data_ref().map(|d| d.len()), Some(10));
        drop(tap);
        let rest = std::mem::replace(&mut *lock(&shared), Body::empty());
        assert_eq!(drop_bytes(rest, 1_000).await, 20);
    }
}
