//! `colabsfm serve`: gRPC (MapService, health, reflection) and REST on one port, the worker
//! pool, and graceful shutdown.
//!
//! Connections are accepted and bounded by [`crate::listener`]. Shutdown (SIGINT or SIGTERM):
//! readiness turns 503 and new registrations are refused, open connections are asked to
//! finish (new ones are still served once, without keep-alive, until they have) and in-flight
//! requests finish; workers stop claiming jobs and get
//! `jobs.shutdown_grace_s` to finish the running ones, which are otherwise re-queued (and run
//! again at the next start).

use std::time::{Duration, Instant};

use anyhow::Context;
use axum::extract::{MatchedPath, Request};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use colabsfm_proto::v1::map_service_server::MapServiceServer;
use tracing::Instrument;

use crate::api::grpc::GrpcService;
use crate::api::rest;
use crate::app::{App, AppState, NetworkStatus};
use crate::config::{Config, ConfigFlags};
use crate::jobs::WorkerPool;
use crate::listener;
use crate::store::Store;

/// Command-line arguments of `colabsfm serve`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub config: ConfigFlags,
    /// Address to listen on (gRPC and REST) [default: 127.0.0.1:50051].
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<String>,
    /// Worker threads running registrations [default: number of cores].
    #[arg(long, value_name = "N")]
    pub workers: Option<usize>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

/// Loads the configuration of `serve` from defaults, file, environment and flags.
pub fn load_config(args: &ServeArgs) -> anyhow::Result<Config> {
    let mut extra = Vec::new();
    if let Some(l) = &args.listen {
        extra.push(("listen".to_string(), l.clone()));
    }
    if let Some(w) = args.workers {
        extra.push(("jobs.workers".to_string(), w.to_string()));
    }
    Ok(Config::load(&args.config, std::env::vars(), &extra)?)
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("COLABSFM_LOG")
        .or_else(|_| tracing_subscriber::EnvFilter::try_from_default_env())
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: log files and collectors get plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

/// The least time open connections get to finish once shutdown starts (more when
/// `jobs.shutdown_grace_s` is longer).
const CONNECTION_DRAIN: Duration = Duration::from_secs(5);

/// Every gRPC method served (`colabsfm.v1.MapService`, health, reflection), as request paths:
/// the only gRPC route labels of the request metrics.
const GRPC_ROUTES: &[&str] = &[
    "/colabsfm.v1.MapService/UploadMap",
    "/colabsfm.v1.MapService/GetMap",
    "/colabsfm.v1.MapService/ListMaps",
    "/colabsfm.v1.MapService/UpdateMap",
    "/colabsfm.v1.MapService/DeleteMap",
    "/colabsfm.v1.MapService/Register",
    "/colabsfm.v1.MapService/GetRegistration",
    "/colabsfm.v1.MapService/GetGraph",
    "/colabsfm.v1.MapService/WatchGraph",
    "/colabsfm.v1.MapService/GetJob",
    "/colabsfm.v1.MapService/ListJobs",
    "/grpc.health.v1.Health/Check",
    "/grpc.health.v1.Health/Watch",
    "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
];

/// The metrics label of a gRPC request path: the path of a served method, else "unmatched".
fn grpc_route(path: &str) -> &'static str {
    GRPC_ROUTES
        .iter()
        .find(|r| **r == path)
        .copied()
        .unwrap_or("unmatched")
}

/// Whether a request is a gRPC call (its content type).
fn is_grpc(headers: &axum::http::HeaderMap) -> bool {
    headers
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/grpc"))
}

/// Plain gRPC (`application/grpc`, not gRPC-Web) over HTTP/1.1: 400 in the problem shape
/// saying that gRPC needs HTTP/2 (tonic-web's own answer is an empty 400). Answered by
/// [`track`], so such requests are counted like any other.
fn grpc_over_http1(req: &Request) -> Option<Response> {
    let web = req
        .headers()
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/grpc-web"));
    let plain = is_grpc(req.headers()) && !web;
    (plain && req.version() < axum::http::Version::HTTP_2).then(|| {
        crate::error::problem_response(
            axum::http::StatusCode::BAD_REQUEST,
            "grpc_needs_http2",
            &format!(
                "gRPC needs HTTP/2 (this request is {:?}); over HTTP/1.1 use gRPC-Web \
                 (application/grpc-web) or the REST routes",
                req.version()
            ),
        )
    })
}

/// A path no route serves: gRPC callers get UNIMPLEMENTED (`grpc-status: 12`, as tonic answers
/// an unknown method), everyone else the JSON 404 of every other error.
async fn no_route(req: Request) -> Response {
    if is_grpc(req.headers()) {
        let mut resp = Response::new(axum::body::Body::empty());
        let headers = resp.headers_mut();
        headers.insert(
            axum::http::header::CONTENT_TYPE,
            axum::http::HeaderValue::from_static("application/grpc"),
        );
        headers.insert("grpc-status", axum::http::HeaderValue::from_static("12"));
        return resp;
    }
    crate::error::ApiError::not_found("route", req.uri().path()).into_response()
}

/// A unary request whose message does not decode gets a trailers-only answer from tonic with
/// `grpc-status: 13` (INTERNAL); it is the client's input, so 3 (INVALID_ARGUMENT).
fn undecodable_request_is_invalid(headers: &mut axum::http::HeaderMap) {
    let internal = headers.get("grpc-status").is_some_and(|v| v == "13");
    let undecodable = headers
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .map(|m| m.replace("%20", " "))
        .is_some_and(|m| m.starts_with(crate::api::grpc::UNDECODABLE));
    if internal && undecodable {
        headers.insert("grpc-status", axum::http::HeaderValue::from_static("3"));
    }
}

/// Request span (with a request id), access log and request metrics.
async fn track(
    axum::extract::State(app): axum::extract::State<App>,
    req: Request,
    next: Next,
) -> Response {
    let started = Instant::now();
    // Plain gRPC over HTTP/1.1 is refused here, and counted as the HTTP 400 it is.
    let refusal = grpc_over_http1(&req);
    let grpc = is_grpc(req.headers()) && refusal.is_none();
    // gRPC: a served method's path; REST: the route pattern. Anything else is "unmatched", so
    // clients cannot add labels (or quotes) to the metrics.
    let route = match req.extensions().get::<MatchedPath>() {
        _ if grpc => grpc_route(req.uri().path()).to_string(),
        Some(m) => m.as_str().to_string(),
        None => "unmatched".to_string(),
    };
    let request_id = format!("req_{:012x}", rand::random::<u64>() & 0xffff_ffff_ffff);
    let span = tracing::info_span!("request", request_id = %request_id, method = %req.method(), route = %route);
    let mut resp = match refusal {
        Some(refusal) => refusal,
        None => {
            crate::error::REQUEST_ID
                .scope(request_id.clone(), next.run(req).instrument(span.clone()))
                .await
        }
    };
    if grpc {
        undecodable_request_is_invalid(resp.headers_mut());
    }
    let status = if grpc {
        resp.headers()
            .get("grpc-status")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("0")
            .to_string()
    } else {
        resp.status().as_u16().to_string()
    };
    let secs = started.elapsed().as_secs_f64();
    app.metrics
        .request(if grpc { "grpc" } else { "http" }, &route, &status, secs);
    span.in_scope(|| tracing::debug!(status = %status, ms = secs * 1e3, "request done"));
    if let Ok(v) = request_id.parse() {
        resp.headers_mut().insert("x-request-id", v);
    }
    resp
}

/// Installs the SIGINT and SIGTERM handlers now and returns what resolves on the first of them.
/// Installed before the server says it listens: a signal that arrives before the shutdown
/// future is first polled still drains instead of killing the process.
fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let term = signal(SignalKind::terminate());
        let int = signal(SignalKind::interrupt());
        async move {
            let wait = |s: std::io::Result<tokio::signal::unix::Signal>| async move {
                match s {
                    Ok(mut s) => {
                        s.recv().await;
                    }
                    Err(_) => std::future::pending::<()>().await,
                }
            };
            tokio::select! {
                () = wait(term) => {},
                () = wait(int) => {},
            }
        }
    }
    #[cfg(not(unix))]
    async {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// With an object store: deletes orphan objects (`Store::sweep_objects`) at start-up and then
/// every tenth of `storage.orphan_grace_s` (at most hourly), until shutdown. Every replica
/// sweeps; deleting an object twice is harmless.
fn spawn_sweeper(app: &crate::app::App) {
    if app.store.objects().is_none() {
        return;
    }
    let app = app.clone();
    let grace = Duration::from_secs_f64(app.config.storage.orphan_grace_s);
    let every = (grace / 10).clamp(Duration::from_secs(1), Duration::from_secs(3600));
    tokio::spawn(async move {
        loop {
            match app.store.sweep_objects(grace).await {
                Ok(0) => {}
                Ok(n) => tracing::info!(objects = n, "swept orphan objects"),
                Err(e) => tracing::warn!(error = %e, "cannot sweep orphan objects"),
            }
            tokio::select! {
                _ = tokio::time::sleep(every) => {}
                _ = app.shutdown_started() => break,
            }
        }
    });
}

/// Runs the server until SIGINT/SIGTERM.
pub async fn run(args: ServeArgs) -> anyhow::Result<()> {
    init_tracing();
    let config = load_config(&args)?;
    if args.print_config {
        print!("{}", toml::to_string_pretty(&config)?);
        return Ok(());
    }
    let url = config.database_url();
    let store = Store::open_configured(&url, &config.storage.objects)
        .await
        .with_context(|| format!("cannot open the store {}", crate::store::redacted(&url)))?;
    let requeued = store.requeue_all_running().await?;
    if requeued > 0 {
        tracing::info!(
            jobs = requeued,
            "re-queued jobs left running by a previous process"
        );
    }
    // The first worker's registrar, loaded here so start-up knows what "auto" means.
    let first_registrar = crate::network::registrar(&config.network.settings())
        .with_fpfh_cache(config.registration.fpfh_cache);
    let network = NetworkStatus::of(&first_registrar);
    match &network.unavailable {
        None => tracing::info!(
            model = %network.model,
            auto = %network.auto,
            "network matcher loaded"
        ),
        Some(why) => {
            tracing::warn!("network matcher unavailable, method \"auto\" is \"fpfh\": {why}")
        }
    }
    let app = AppState::new(config.clone(), store.clone(), network);
    crate::app::peers::start(&app)
        .await
        .context("cannot listen for the other replicas' changes")?;
    spawn_sweeper(&app);
    crate::memory::spawn_trimmer(
        &app,
        Duration::from_secs_f64(app.config.limits.memory_trim_s),
    );

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<MapServiceServer<GrpcService>>()
        .await;
    let grpc = grpc_router(&app, &config, health_service)?;
    let router = rest::router(app.clone())
        .merge(grpc)
        .fallback(no_route)
        .layer(axum::middleware::from_fn_with_state(app.clone(), track));

    warn_below_open_file_limit(&config);
    let listener = tokio::net::TcpListener::bind(&config.listen)
        .await
        .with_context(|| format!("cannot listen on {}", config.listen))?;
    let addr = listener.local_addr()?;
    let pool = WorkerPool::start(
        app.clone(),
        tokio::runtime::Handle::current(),
        first_registrar,
    )?;
    tracing::info!(%addr, workers = app.workers(), database = %crate::store::redacted(&url), "colabsfm serving gRPC and REST");
    let signal = shutdown_signal();
    // Machine-readable line for scripts and tests.
    println!("colabsfm listening on {addr}");

    let app_for_signal = app.clone();
    let reporter = health_reporter.clone();
    let grace = Duration::from_secs_f64(config.jobs.shutdown_grace_s.max(0.0));
    let shutdown = async move {
        signal.await;
        tracing::info!("shutdown requested: draining");
        app_for_signal.begin_shutdown();
        reporter
            .set_not_serving::<MapServiceServer<GrpcService>>()
            .await;
    };
    // Once shutdown starts, open connections get the grace period (at least CONNECTION_DRAIN)
    // to finish; a client that never does (an idle socket, headers sent a byte at a time) is
    // then dropped, so SIGTERM always completes.
    listener::serve(
        listener,
        router,
        config.limits.connections(),
        shutdown,
        grace.max(CONNECTION_DRAIN),
    )
    .await;

    app.begin_shutdown();
    let finished = drain_workers(&app, &store, pool, grace).await;
    store.close().await;
    tracing::info!("stopped");
    if !finished {
        exit_under_workers();
    }
    Ok(())
}

/// The gRPC services (maps, health, reflection) as one axum router: gRPC-Web translated to
/// gRPC, preflights refused unless CORS allows them, bodies under the request deadline.
/// Messages may be up to twice `limits.max_upload_bytes` plus 1 MiB (a packed upload's
/// framing).
fn grpc_router(
    app: &App,
    config: &Config,
    health_service: tonic_health::pb::health_server::HealthServer<
        impl tonic_health::pb::health_server::Health,
    >,
) -> anyhow::Result<axum::Router> {
    let grpc_max = usize::try_from(
        config
            .limits
            .max_upload_bytes
            .saturating_mul(2)
            .saturating_add(1 << 20),
    )
    .unwrap_or(usize::MAX);
    let map_service = MapServiceServer::new(GrpcService::new(app.clone()))
        .max_decoding_message_size(grpc_max)
        .max_encoding_message_size(grpc_max);
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(colabsfm_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("cannot build the reflection service")?;
    Ok(tonic::service::Routes::new(map_service)
        .add_service(health_service)
        .add_service(reflection)
        .into_axum_router()
        // gRPC-Web (`application/grpc-web*`, over HTTP/1.1 too) is translated to gRPC here, so
        // browsers need no proxy; plain gRPC passes through unchanged.
        .layer(tonic_web::GrpcWebLayer::new())
        .layer(tower::util::option_layer(rest::grpc_web_cors(&config.http)))
        .layer(axum::middleware::from_fn_with_state(
            (app.clone(), true),
            rest::refuse_preflight,
        ))
        .layer(axum::middleware::from_fn_with_state(
            app.clone(),
            crate::api::deadline::grpc_body_deadline,
        )))
}

/// Raises the open-file limit and warns when it stays below what `limits.max_connections`
/// needs (each connection is a file, plus 64 for the database, logs and models).
fn warn_below_open_file_limit(config: &Config) {
    if let Some(files) = listener::raise_open_file_limit() {
        let needed = config.limits.max_connections as u64 + 64;
        if files < needed {
            tracing::warn!(
                open_files = files,
                max_connections = config.limits.max_connections,
                "the open-file limit is below limits.max_connections + 64: accept may fail"
            );
        }
    }
}

/// Waits up to `grace` for the workers to finish their jobs; re-queues those still running when
/// they do not. Returns whether they finished.
async fn drain_workers(app: &App, store: &Store, pool: WorkerPool, grace: Duration) -> bool {
    let finished = tokio::task::spawn_blocking(move || pool.wait(grace))
        .await
        .unwrap_or(false);
    if !finished {
        let running = app.running_jobs();
        for id in &running {
            if let Err(e) = store.requeue_job(id).await {
                tracing::error!(job_id = %id, error = %e, "cannot re-queue job");
            }
        }
        tracing::warn!(
            jobs = running.len(),
            "shutdown grace expired; running jobs re-queued"
        );
    }
    finished
}

/// Ends the process at once, without running static destructors, because worker threads are
/// still inside a registration or still creating their ONNX Runtime sessions. A normal exit
/// would tear ONNX Runtime down under them: a SIGTERM that came while a worker loaded its
/// network ended in SIGSEGV in 2 of 8 tries. Everything durable is done by now (running jobs
/// re-queued, the store closed), and logs go straight to stderr, so nothing is lost.
fn exit_under_workers() -> ! {
    use std::io::Write;
    let _ = std::io::stdout().flush();
    let _ = std::io::stderr().flush();
    // SAFETY: `_exit` ends the process immediately; no Rust state is used after it.
    unsafe { libc::_exit(0) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every rpc of the proto's MapService has its label, and nothing else does.
    #[test]
    fn grpc_route_labels_are_the_served_methods() {
        let proto = include_str!("../../proto/colabsfm/v1/colabsfm.proto");
        let rpcs: Vec<String> = proto
            .lines()
            .filter_map(|l| l.trim().strip_prefix("rpc "))
            .filter_map(|l| l.split('(').next())
            .map(|name| format!("/colabsfm.v1.MapService/{}", name.trim()))
            .collect();
        assert_eq!(rpcs.len(), 11, "{rpcs:?}");
        for r in &rpcs {
            assert_eq!(grpc_route(r), r.as_str());
        }
        let ours = GRPC_ROUTES
            .iter()
            .filter(|r| r.starts_with("/colabsfm."))
            .count();
        assert_eq!(ours, rpcs.len());
        for hostile in [
            "/q\"x",
            "/colabsfm.v1.MapService/Nope",
            "/colabsfm.v1.MapService/GetMap/extra",
            "",
        ] {
            assert_eq!(grpc_route(hostile), "unmatched", "{hostile}");
        }
    }
}
