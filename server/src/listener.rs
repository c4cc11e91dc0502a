//! The accept loop: every TCP connection of the one port (REST and gRPC, HTTP/1.1 and HTTP/2)
//! is served by hyper under explicit bounds, so that no client can hold the process's sockets,
//! file descriptors or shutdown hostage.
//!
//! - **Connection limit** (`limits.max_connections`): a permit is taken before `accept`, so
//!   beyond the limit new connections wait in the kernel's backlog instead of exhausting file
//!   descriptors. Start-up raises the soft `RLIMIT_NOFILE` to the hard limit and warns when the
//!   connection limit does not fit under it.
//! - **Header-read timeout** (`limits.header_read_timeout_s`): an HTTP/1.1 request's headers
//!   must arrive within it (hyper's timer, also between keep-alive requests), and on every
//!   connection, HTTP/2 included, the first request must have begun within it: a client that
//!   dribbles the HTTP/2 preface, its SETTINGS or its first HEADERS frame is dropped. (Later
//!   HTTP/2 requests are bounded by the idle timeout.)
//! - **Idle timeout** (`limits.idle_timeout_s`): a connection with no request in flight — no
//!   handler running and no response body being sent (a `WatchGraph` stream counts as in
//!   flight) — for this long is closed. This also closes a socket that never sends a byte,
//!   which hyper's protocol detection would otherwise wait on forever.
//! - **Drain**: when shutdown starts, every connection is asked to finish (HTTP/1.1 closes after
//!   its current response, HTTP/2 sends GOAWAY). New connections are still accepted during the
//!   drain, so `/readyz` answers 503 instead of refusing, but they are served without
//!   keep-alive. [`serve`] returns when every connection has closed or `drain` has passed;
//!   connections still open then are dropped.

use std::future::Future;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::response::Response;
use axum::Router;
use http_body_util::BodyExt;
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};
use tower::ServiceExt;

/// The bounds of [`serve`] (the server's `limits.*` keys).
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    pub max_connections: usize,
    pub header_read_timeout: Duration,
    pub idle_timeout: Duration,
    /// HTTP/2 keep-alive ping interval: a dead peer of a long stream is noticed within about
    /// twice this.
    pub http2_keep_alive: Duration,
    /// The request head's bounds ([`refuse_head`]): bytes of the request target (path and
    /// query), header fields, and bytes of all header names and values together.
    pub max_uri_bytes: usize,
    pub max_headers: usize,
    pub max_header_bytes: usize,
}

/// After a connection was asked to close, how long it may take before it is dropped when no
/// request is in flight.
const CLOSE_GRACE: Duration = Duration::from_secs(1);

/// Requests in flight on one connection and when the count last fell to zero.
struct Activity {
    started: Instant,
    in_flight: AtomicUsize,
    /// Requests begun on this connection.
    requests: AtomicU64,
    /// Milliseconds since `started` of the last time `in_flight` became 0.
    idle_since_ms: AtomicU64,
}

impl Activity {
    fn new() -> Arc<Self> {
        Arc::new(Self {
            started: Instant::now(),
            in_flight: AtomicUsize::new(0),
            requests: AtomicU64::new(0),
            idle_since_ms: AtomicU64::new(0),
        })
    }

    fn now_ms(&self) -> u64 {
        u64::try_from(self.started.elapsed().as_millis()).unwrap_or(u64::MAX)
    }

    /// How long the connection has had nothing in flight (`None` while something is).
    fn idle_for(&self) -> Option<Duration> {
        if self.in_flight.load(Ordering::Acquire) > 0 {
            return None;
        }
        let since = self.idle_since_ms.load(Ordering::Acquire);
        Some(Duration::from_millis(self.now_ms().saturating_sub(since)))
    }
}

/// Counts one request in flight until dropped (with its response body).
struct InFlight(Arc<Activity>);

impl InFlight {
    fn enter(activity: &Arc<Activity>) -> Self {
        activity.in_flight.fetch_add(1, Ordering::AcqRel);
        activity.requests.fetch_add(1, Ordering::AcqRel);
        Self(activity.clone())
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0
            .idle_since_ms
            .store(self.0.now_ms(), Ordering::Release);
        self.0.in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Raises the soft limit of open files to the hard limit (as Go's runtime does) and returns
/// the soft limit in force, or `None` when it cannot be read.
pub fn raise_open_file_limit() -> Option<u64> {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit only read or write the struct passed by pointer.
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 {
            return None;
        }
        if lim.rlim_cur < lim.rlim_max {
            let raised = libc::rlimit {
                rlim_cur: lim.rlim_max,
                rlim_max: lim.rlim_max,
            };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                lim.rlim_cur = lim.rlim_max;
            }
        }
    }
    Some(lim.rlim_cur)
}

/// Serves `router` on `listener` under `limits` until `shutdown` resolves, then drains for at
/// most `drain` (module docs).
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()>,
    drain: Duration,
) {
    let permits = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let (closing_tx, closing_rx) = watch::channel(false);
    let open = Arc::new(AtomicUsize::new(0));
    let (closed_tx, mut closed_rx) = watch::channel(());
    let mut builder = auto::Builder::new(TokioExecutor::new());
    // hyper's own bounds sit above the configured ones, so that [`refuse_head`] answers in
    // the problem shape of every error instead of hyper's empty 431.
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout)
        .max_headers(limits.max_headers.saturating_mul(2).max(100))
        .max_buf_size(
            (limits.max_header_bytes + limits.max_uri_bytes)
                .saturating_mul(2)
                .max(64 * 1024),
        );
    builder
        .http2()
        .timer(TokioTimer::new())
        .max_header_list_size(
            u32::try_from((limits.max_header_bytes + limits.max_uri_bytes).saturating_mul(2))
                .unwrap_or(u32::MAX),
        )
        .keep_alive_interval(limits.http2_keep_alive)
        .keep_alive_timeout(limits.http2_keep_alive);
    let mut draining = builder.clone();
    draining.http1().keep_alive(false);

    tokio::pin!(shutdown);
    let mut drain_deadline: Option<tokio::time::Instant> = None;
    loop {
        if drain_deadline.is_some() && open.load(Ordering::Acquire) == 0 {
            break;
        }
        let accepted = tokio::select! {
            a = accept(&listener, &permits) => a,
            () = &mut shutdown, if drain_deadline.is_none() => {
                let _ = closing_tx.send(true);
                drain_deadline = Some(tokio::time::Instant::now() + drain);
                continue;
            }
            () = sleep_until(drain_deadline) => break,
            _ = closed_rx.changed(), if drain_deadline.is_some() => continue,
        };
        let Some((stream, peer, permit)) = accepted else {
            continue;
        };
        let _ = stream.set_nodelay(true);
        let late = drain_deadline.is_some();
        let b = if late {
            draining.clone()
        } else {
            builder.clone()
        };
        open.fetch_add(1, Ordering::AcqRel);
        let (router, mut closing, open, closed_tx) = (
            router.clone(),
            closing_rx.clone(),
            open.clone(),
            closed_tx.clone(),
        );
        if late {
            // Served once without keep-alive, not asked to close before its first request.
            closing.borrow_and_update();
        }
        tokio::spawn(async move {
            serve_one(b, stream, router, limits, closing).await;
            drop(permit);
            open.fetch_sub(1, Ordering::AcqRel);
            let _ = closed_tx.send(());
            tracing::trace!(%peer, "connection closed");
        });
    }
    // Drain: wait for the open connections, at most until the deadline.
    let deadline = drain_deadline.unwrap_or_else(tokio::time::Instant::now);
    while open.load(Ordering::Acquire) > 0 {
        tokio::select! {
            _ = closed_rx.changed() => {}
            () = tokio::time::sleep_until(deadline) => {
                tracing::warn!(
                    connections = open.load(Ordering::Acquire),
                    "connections still open after the drain period; closing them"
                );
                break;
            }
        }
    }
}

/// A permit, then a connection; `None` after an accept error (EMFILE and friends are logged
/// and backed off, not spun on).
async fn accept(
    listener: &TcpListener,
    permits: &Arc<Semaphore>,
) -> Option<(
    tokio::net::TcpStream,
    std::net::SocketAddr,
    tokio::sync::OwnedSemaphorePermit,
)> {
    let permit = permits.clone().acquire_owned().await.ok()?;
    match listener.accept().await {
        Ok((stream, peer)) => Some((stream, peer, permit)),
        Err(e) => {
            tracing::error!(error = %e, "accept error");
            tokio::time::sleep(Duration::from_millis(100)).await;
            None
        }
    }
}

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

/// A request whose head is past the configured bounds, answered here in the problem shape
/// (`crate::error::problem_response`) before any route runs: 414 for the request target, 431
/// for the header fields.
fn refuse_head<B>(req: &hyper::Request<B>, limits: &ConnectionLimits) -> Option<Response> {
    use axum::http::StatusCode;
    let target = req.uri().path_and_query().map_or(0, |p| p.as_str().len());
    if target > limits.max_uri_bytes {
        return Some(crate::error::problem_response(
            StatusCode::URI_TOO_LONG,
            "uri_too_long",
            &format!(
                "request target of {target} bytes exceeds limits.max_uri_bytes = {}",
                limits.max_uri_bytes
            ),
        ));
    }
    let headers = req.headers();
    let header_bytes: usize = headers
        .iter()
        .map(|(name, value)| name.as_str().len() + value.len())
        .sum();
    if headers.len() > limits.max_headers || header_bytes > limits.max_header_bytes {
        return Some(crate::error::problem_response(
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            "headers_too_large",
            &format!(
                "{} header fields of {header_bytes} bytes exceed limits.max_headers = {} or \
                 limits.max_header_bytes = {}",
                headers.len(),
                limits.max_headers,
                limits.max_header_bytes
            ),
        ));
    }
    None
}

/// One connection: hyper's, with the idle watchdog and the drain signal.
async fn serve_one(
    builder: auto::Builder<TokioExecutor>,
    stream: tokio::net::TcpStream,
    router: Router,
    limits: ConnectionLimits,
    mut closing: watch::Receiver<bool>,
) {
    let activity = Activity::new();
    let counted = activity.clone();
    let service = hyper::service::service_fn(move |req: hyper::Request<Incoming>| {
        let guard = InFlight::enter(&counted);
        let router = router.clone();
        let refused = refuse_head(&req, &limits);
        async move {
            let response = match refused {
                Some(refusal) => refusal,
                None => router.oneshot(req.map(Body::new)).await?,
            };
            // The guard lives as long as the response body: a stream is in flight until its
            // last frame is sent or the client goes away.
            Ok::<_, std::convert::Infallible>(response.map(|body| {
                Body::new(body.map_frame(move |frame| {
                    let _held = &guard;
                    frame
                }))
            }))
        }
    });
    let conn = builder.serve_connection_with_upgrades(TokioIo::new(stream), service);
    tokio::pin!(conn);
    let mut asked_to_close: Option<Instant> = None;
    let check = (limits.idle_timeout.min(limits.header_read_timeout) / 4)
        .clamp(Duration::from_millis(50), Duration::from_secs(1));
    loop {
        tokio::select! {
            r = conn.as_mut() => {
                if let Err(e) = r {
                    tracing::debug!(error = %e, "connection ended with an error");
                }
                return;
            }
            changed = closing.changed(), if asked_to_close.is_none() => {
                if changed.is_err() || *closing.borrow() {
                    conn.as_mut().graceful_shutdown();
                    asked_to_close = Some(Instant::now());
                }
            }
            () = tokio::time::sleep(check) => {
                let first_request_late = activity.requests.load(Ordering::Acquire) == 0
                    && activity.started.elapsed() >= limits.header_read_timeout;
                match (asked_to_close, activity.idle_for()) {
                    (None, Some(_)) if first_request_late => {
                        tracing::debug!("dropping a connection whose first request did not arrive in time");
                        return;
                    }
                    (None, Some(idle)) if idle >= limits.idle_timeout => {
                        tracing::debug!(?idle, "closing an idle connection");
                        conn.as_mut().graceful_shutdown();
                        asked_to_close = Some(Instant::now());
                    }
                    // Asked to close and nothing in flight: a peer that never reads or
                    // writes again cannot keep the socket.
                    (Some(t), Some(_)) if t.elapsed() >= CLOSE_GRACE => return,
                    _ => {}
                }
            }
        }
    }
}
