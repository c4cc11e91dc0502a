//! `colabsfm serve`: gRPC (MapService, health, reflection) and REST on one port, the worker
//! pool, and graceful shutdown.
//!
//! Shutdown (SIGINT or SIGTERM): readiness turns 503 and new registrations are refused, the
//! listener stops accepting and in-flight requests finish; workers stop claiming jobs and get
//! `jobs.shutdown_grace_s` to finish the running ones, which are otherwise re-queued (and run
//! again at the next start).

use std::time::{Duration, Instant};

use anyhow::Context;
use axum::extract::{MatchedPath, Request};
use axum::middleware::Next;
use axum::response::Response;
use colabsfm_proto::v1::map_service_server::MapServiceServer;
use tracing::Instrument;

use crate::api::grpc::GrpcService;
use crate::api::rest;
use crate::app::{App, AppState, NetworkStatus};
use crate::config::{Config, ConfigFlags};
use crate::jobs::WorkerPool;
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
        .try_init();
}

/// Request span (with a request id), access log and request metrics.
async fn track(
    axum::extract::State(app): axum::extract::State<App>,
    req: Request,
    next: Next,
) -> Response {
    let started = Instant::now();
    let grpc = req
        .headers()
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/grpc"));
    // gRPC: the method path; REST: the route pattern (bounded label set).
    let route = match req.extensions().get::<MatchedPath>() {
        Some(m) if !grpc => m.as_str().to_string(),
        _ if grpc => req.uri().path().to_string(),
        _ => "unmatched".to_string(),
    };
    let request_id = format!("req_{:012x}", rand::random::<u64>() & 0xffff_ffff_ffff);
    let span = tracing::info_span!("request", request_id = %request_id, method = %req.method(), route = %route);
    let mut resp = crate::error::REQUEST_ID
        .scope(request_id.clone(), next.run(req).instrument(span.clone()))
        .await;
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

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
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
    let store = Store::open(&url)
        .await
        .with_context(|| format!("cannot open the store {url}"))?;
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
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<MapServiceServer<GrpcService>>()
        .await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(colabsfm_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("cannot build the reflection service")?;
    let grpc = tonic::service::Routes::new(map_service)
        .add_service(health_service)
        .add_service(reflection)
        .into_axum_router();
    let router = rest::router(app.clone())
        .merge(grpc)
        .layer(axum::middleware::from_fn_with_state(app.clone(), track));

    let listener = tokio::net::TcpListener::bind(&config.listen)
        .await
        .with_context(|| format!("cannot listen on {}", config.listen))?;
    let addr = listener.local_addr()?;
    let pool = WorkerPool::start(
        app.clone(),
        tokio::runtime::Handle::current(),
        first_registrar,
    )?;
    tracing::info!(%addr, workers = app.workers, database = %url, "colabsfm serving gRPC and REST");
    // Machine-readable line for scripts and tests.
    println!("colabsfm listening on {addr}");

    let app_for_signal = app.clone();
    let reporter = health_reporter.clone();
    axum::serve(listener, router)
        .with_graceful_shutdown(async move {
            shutdown_signal().await;
            tracing::info!("shutdown requested: draining");
            app_for_signal.begin_shutdown();
            reporter
                .set_not_serving::<MapServiceServer<GrpcService>>()
                .await;
        })
        .await
        .context("server failed")?;

    app.begin_shutdown();
    let grace = Duration::from_secs_f64(config.jobs.shutdown_grace_s.max(0.0));
    let finished = tokio::task::spawn_blocking(move || pool.wait(grace))
        .await
        .unwrap_or(false);
    if !finished {
        let running: Vec<String> = app.running.lock().map(|r| r.clone()).unwrap_or_default();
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
    store.close().await;
    tracing::info!("stopped");
    Ok(())
}
