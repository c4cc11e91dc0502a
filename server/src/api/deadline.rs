//! A deadline on receiving a gRPC request's body (`limits.request_timeout_s`). tonic reads a
//! unary request's message before the handler runs, with no timeout of its own: a client that
//! sends the headers and then the message a byte at a time (or never) would hold a request, a
//! connection and, during shutdown, the drain. Past the deadline the body fails with
//! DEADLINE_EXCEEDED, which tonic answers as that status. Only the request body is bounded:
//! a response stream (`WatchGraph`) lasts as long as the client wants. REST routes bound their
//! bodies themselves (`rest::with_timeout`).

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::Response;
use hyper::body::{Frame, SizeHint};

use crate::app::App;

/// A request body that fails once `sleep` fires before its end.
pub struct DeadlineBody {
    inner: Body,
    sleep: Pin<Box<tokio::time::Sleep>>,
    limit_s: f64,
}

impl DeadlineBody {
    pub fn new(inner: Body, limit: Duration) -> Self {
        Self {
            inner,
            sleep: Box::pin(tokio::time::sleep(limit)),
            limit_s: limit.as_secs_f64(),
        }
    }
}

impl hyper::body::Body for DeadlineBody {
    type Data = Bytes;
    type Error = axum::BoxError;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(frame) => Poll::Ready(frame.map(|f| f.map_err(Into::into))),
            Poll::Pending => match this.sleep.as_mut().poll(cx) {
                Poll::Ready(()) => Poll::Ready(Some(Err(Box::new(
                    tonic::Status::deadline_exceeded(format!(
                        "request body not received within limits.request_timeout_s = {} s",
                        this.limit_s
                    )),
                )))),
                Poll::Pending => Poll::Pending,
            },
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// Middleware of the gRPC routes: every request body under the deadline.
pub async fn grpc_body_deadline(State(app): State<App>, req: Request, next: Next) -> Response {
    let limit = Duration::from_secs_f64(app.config.limits.request_timeout_s);
    next.run(req.map(|b| Body::new(DeadlineBody::new(b, limit))))
        .await
}
