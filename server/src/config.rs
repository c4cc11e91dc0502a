//! Server configuration: embedded defaults, then a TOML file, then environment variables, then
//! command-line flags (each later source overrides the earlier ones).
//!
//! - File: `--config PATH`, else `$COLABSFM_CONFIG`, else none (defaults only). See
//!   `deploy/colabsfm.toml` for every key with its default.
//! - Environment: `COLABSFM_<KEY>` for top-level keys and `COLABSFM_<SECTION>__<KEY>` for keys of
//!   a section (double underscore), e.g. `COLABSFM_LISTEN=0.0.0.0:8080`,
//!   `COLABSFM_JOBS__WORKERS=4`, `COLABSFM_LIMITS__MAX_UPLOAD_BYTES=1000000`. Values are read as
//!   TOML literals when they parse as one (numbers, booleans), else as strings. Any other
//!   `COLABSFM_*` variable is refused as a misspelt key (`COLABSFM_LIMIT__MAX_POINTS`), except
//!   the tools' own ([`TOOL_VARIABLES`], [`TOOL_PREFIXES`]: `COLABSFM_LOG`, `COLABSFM_CONFIG`,
//!   `COLABSFM_TEST_*`, …).
//! - Flags: `--listen`, `--data-dir`, `--database-url`, `--workers`, and `--set key=value`
//!   (dotted key, repeatable) for any other key.

use std::path::{Path, PathBuf};
use std::time::Duration;

use model::merge::gate::GateOptions;
use model::merge::graph::GraphOptions;
use model::merge::policy::CandidateOptions;
use model::registration::method::Method;
use model::registration::pipeline::HybridScreen;
use model::Mode;
use serde::{Deserialize, Serialize};

/// The longest duration a configuration key may give (one year, in seconds).
const MAX_SECONDS: f64 = 365.0 * 24.0 * 3600.0;

/// Why the configuration cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("config file {path} is not valid TOML: {source}")]
    Parse {
        path: String,
        source: toml::de::Error,
    },
    #[error("invalid configuration: {0}")]
    Invalid(String),
}

/// The whole configuration. Every field has a default.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Address of the single port serving gRPC (HTTP/2) and REST (HTTP/1.1 and HTTP/2).
    pub listen: String,
    /// Directory for the SQLite database when `database_url` is empty.
    pub data_dir: PathBuf,
    /// sqlx URL: `sqlite://PATH`, or `postgres://user@host:port/database` (the database must
    /// exist; several servers may share it). Empty: `sqlite://<data_dir>/colabsfm.db`.
    pub database_url: String,
    pub limits: Limits,
    pub jobs: JobsConfig,
    pub registration: RegistrationConfig,
    pub network: NetworkConfig,
    pub merge: MergeConfig,
    pub graph: GraphOptions,
    pub quota: QuotaConfig,
    pub http: HttpConfig,
    pub storage: StorageConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:50051".into(),
            data_dir: PathBuf::from("colabsfm-data"),
            database_url: String::new(),
            limits: Limits::default(),
            jobs: JobsConfig::default(),
            registration: RegistrationConfig::default(),
            network: NetworkConfig::default(),
            merge: MergeConfig::default(),
            graph: GraphOptions::default(),
            quota: QuotaConfig::default(),
            http: HttpConfig::default(),
            storage: StorageConfig::default(),
        }
    }
}

/// Where map geometry is kept (`store/objects.rs`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct StorageConfig {
    /// Object store for map geometry: `file:///ABSOLUTE/PATH` (every replica must see the same
    /// folder), `s3://BUCKET[/PREFIX]` (an S3-compatible store; endpoint and credentials from
    /// the `AWS_*` environment variables), or empty to keep it in the database rows (the
    /// default: one file to back up).
    /// Maps stored either way stay readable when this changes, as long as the store a map's
    /// row names stays configured.
    pub objects: String,
    /// Seconds an object must be older than, and named by no row, before the sweeper deletes
    /// it (an upload that failed between its object and its row). Above any upload's time.
    pub orphan_grace_s: f64,
}

impl Default for StorageConfig {
    fn default() -> Self {
        Self {
            objects: String::new(),
            orphan_grace_s: 3600.0,
        }
    }
}

/// Browser access to the REST API (CORS). gRPC callers are not browsers and are not affected.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(default, deny_unknown_fields)]
pub struct HttpConfig {
    /// Origins (`scheme://host[:port]`) whose pages may call the REST API from a browser, or
    /// `["*"]` for any. Default empty: no CORS headers, so browsers refuse cross-origin calls.
    /// Keys travel in the `authorization` header, never in cookies, so credentials mode is off.
    pub cors_allowed_origins: Vec<String>,
}

impl HttpConfig {
    /// Checks every origin: `*` alone, or `http(s)://host[:port]` without path or whitespace.
    pub fn validate(&self) -> Result<(), String> {
        let any = self.cors_allowed_origins.iter().any(|o| o == "*");
        if any && self.cors_allowed_origins.len() > 1 {
            return Err("http.cors_allowed_origins: \"*\" must be the only entry".into());
        }
        for o in self.cors_allowed_origins.iter().filter(|o| *o != "*") {
            let rest = o
                .strip_prefix("https://")
                .or_else(|| o.strip_prefix("http://"));
            let ok = rest.is_some_and(|r| {
                !r.is_empty() && !r.contains('/') && r.chars().all(|c| c.is_ascii_graphic())
            });
            if !ok {
                return Err(format!(
                    "http.cors_allowed_origins: {o:?} is not an origin (scheme://host[:port], \
                     no path)"
                ));
            }
        }
        Ok(())
    }
}

/// What one tenant may hold and ask for. Past a bound its requests get 429 /
/// RESOURCE_EXHAUSTED with Retry-After, naming the key; other tenants are not affected. (Queued
/// registration requests per tenant are bounded by `jobs.tenant_queue_capacity`; automatic
/// merge jobs by `max_maps` times `merge.all_candidates_up_to` / `merge.top_k`.)
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct QuotaConfig {
    /// Maps one tenant may store.
    pub max_maps: u64,
    /// Bytes of stored geometry (the encoded clouds) of one tenant.
    pub max_stored_bytes: u64,
    /// Sustained authenticated requests per second of one tenant (a token bucket shared by
    /// REST and gRPC; health, readiness and metrics are not counted).
    pub requests_per_s: f64,
    /// Requests a tenant may make at once above the sustained rate (the bucket's size).
    pub burst: u32,
}

impl Default for QuotaConfig {
    fn default() -> Self {
        Self {
            max_maps: 10_000,
            max_stored_bytes: 16 * 1024 * 1024 * 1024,
            requests_per_s: 100.0,
            burst: 200,
        }
    }
}

/// Request limits. Past them the client gets RESOURCE_EXHAUSTED / 413 naming the limit.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Bytes of one upload (all chunks or the whole HTTP body).
    pub max_upload_bytes: u64,
    /// Points of one map (or inline cloud).
    pub max_points: u64,
    /// Chunk messages of one gRPC upload.
    pub max_chunks: u64,
    /// Seconds an upload may take (also the JSON body of `POST /register`).
    pub request_timeout_s: f64,
    /// A REST request body must arrive at this many bytes per second on average, counted
    /// from the request's start once `min_body_grace_s` have passed; slower is 408 and the
    /// connection closed, so a stalled upload gives its slot back long before
    /// `request_timeout_s` (0: no minimum).
    pub min_body_bytes_per_s: f64,
    /// Seconds before `min_body_bytes_per_s` applies.
    pub min_body_grace_s: f64,
    /// Bytes of the JSON body of `POST /register` (two map ids and options).
    pub max_json_bytes: u64,
    /// Uploads received, parsed and stored at once; beyond it an upload gets 429. Each holds
    /// its body and parsed cloud in memory (about 270 MB for 2 M points).
    pub max_concurrent_uploads: usize,
    /// ... of them held by one tenant at once (above `max_concurrent_uploads` it is that):
    /// a tenant's stalled uploads cannot take every slot from the others.
    pub max_concurrent_uploads_per_tenant: usize,
    /// Open graph-event streams (`WatchGraph`, `GET /graph/events`) of one tenant; beyond it
    /// a new one gets 429. A tenant's streams share one graph build per change.
    pub max_watchers_per_tenant: usize,
    /// Open client connections; beyond it new ones wait in the kernel's backlog.
    pub max_connections: usize,
    /// Seconds an HTTP/1.1 request's headers may take to arrive.
    pub header_read_timeout_s: f64,
    /// Seconds a connection with no request in flight stays open.
    pub idle_timeout_s: f64,
    /// Items of one list page (`ListMaps`, `GET /maps`), and the page size when a request
    /// names none.
    pub max_page_size: usize,
    /// Seconds between returns of freed heap memory to the operating system, when an upload
    /// or a job freed some since ([`crate::memory`]); 0: never (the resident set then stays
    /// at its peak after load).
    pub memory_trim_s: f64,
    /// Bytes of a request target (path and query); beyond it 414.
    pub max_uri_bytes: usize,
    /// Header fields of one request; beyond it 431.
    pub max_headers: usize,
    /// Bytes of one request's header names and values together; beyond it 431.
    pub max_header_bytes: usize,
}

impl Limits {
    /// The bounds of the accept loop ([`crate::listener`]); call after [`Config::validate`].
    pub fn connections(&self) -> crate::listener::ConnectionLimits {
        crate::listener::ConnectionLimits {
            max_connections: self.max_connections,
            header_read_timeout: Duration::from_secs_f64(self.header_read_timeout_s),
            idle_timeout: Duration::from_secs_f64(self.idle_timeout_s),
            http2_keep_alive: Duration::from_secs(20),
            max_uri_bytes: self.max_uri_bytes,
            max_headers: self.max_headers,
            max_header_bytes: self.max_header_bytes,
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_upload_bytes: 256 * 1024 * 1024,
            max_points: 5_000_000,
            max_chunks: 100_000,
            request_timeout_s: 300.0,
            min_body_bytes_per_s: 1024.0,
            min_body_grace_s: 10.0,
            max_json_bytes: 64 * 1024,
            max_concurrent_uploads: 8,
            max_concurrent_uploads_per_tenant: 4,
            max_watchers_per_tenant: 32,
            max_connections: 1024,
            header_read_timeout_s: 10.0,
            idle_timeout_s: 60.0,
            max_page_size: 1000,
            memory_trim_s: 10.0,
            max_uri_bytes: 8 * 1024,
            max_headers: 100,
            max_header_bytes: 64 * 1024,
        }
    }
}

/// Worker pool and persistent queue.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct JobsConfig {
    /// Worker threads; absent: the number of CPU cores. 0 runs no job (queue only).
    pub workers: Option<usize>,
    /// Queued registration requests beyond which new ones get 429 / RESOURCE_EXHAUSTED.
    /// Automatic merge jobs (`JobKind::Merge`) neither count nor are refused: an upload is
    /// never turned away because other maps are still merging.
    pub queue_capacity: usize,
    /// Queued registration requests of one tenant beyond which its new ones get 429 (above
    /// `queue_capacity` it is `queue_capacity`).
    pub tenant_queue_capacity: usize,
    /// Seconds a synchronous register request waits for its job.
    pub sync_timeout_s: f64,
    /// Seconds of a running job's lease (renewed while it runs).
    pub lease_s: f64,
    /// Attempts before a job is marked failed.
    pub max_attempts: u32,
    /// Seconds a shutdown waits for running jobs before re-queueing them.
    pub shutdown_grace_s: f64,
    /// Retry-After seconds sent with 429.
    pub retry_after_s: u64,
}

impl JobsConfig {
    /// The queue's bounds ([`crate::store::Capacity`]).
    pub fn capacity(&self) -> crate::store::Capacity {
        crate::store::Capacity {
            total: self.queue_capacity,
            per_tenant: self.tenant_queue_capacity.min(self.queue_capacity),
        }
    }
}

impl Default for JobsConfig {
    fn default() -> Self {
        Self {
            workers: None,
            queue_capacity: 256,
            tenant_queue_capacity: 128,
            sync_timeout_s: 120.0,
            lease_s: 60.0,
            max_attempts: 3,
            shutdown_grace_s: 20.0,
            retry_after_s: 2,
        }
    }
}

/// Registration defaults (overridable per request: mode, method).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RegistrationConfig {
    /// Transform family when a request does not name one: `se3` or `sim3`.
    pub mode: Mode,
    /// Method when a request does not name one: `auto` (the loaded model manifest's
    /// `default_method`, else `fpfh`), `fpfh`, `network` or `hybrid`.
    pub method: Method,
    /// Recorded with every registration (followed by "/<model name>" when the network ran).
    pub model_version: String,
    /// Points kept by preparation.
    pub prepare_max_points: usize,
    /// Neighbours of the PCA normals.
    pub normal_neighbours: usize,
    /// Seed of the subsampling.
    pub seed: u64,
    /// FPFH-described clouds cached per worker (a map registered again, or the target of
    /// every attempt of a Sim(3) scale search, is described once; ≈ 0.7 MB each).
    pub fpfh_cache: usize,
    /// Prepared maps kept in memory, shared by the workers (a stored map registered again is
    /// not read and deserialised again; 0 = off).
    pub prepared_cache: usize,
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Sim3,
            method: Method::Auto,
            model_version: format!("colabsfm-{}", env!("CARGO_PKG_VERSION")),
            prepare_max_points: 30_000,
            normal_neighbours: 33,
            seed: 0,
            fpfh_cache: model::registration::fpfh::DEFAULT_DESCRIPTOR_CACHE,
            prepared_cache: 64,
        }
    }
}

/// The learned matcher (see [`crate::network`]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct NetworkConfig {
    /// "bundled" (the model compiled into the binary), "none", or a path to a model manifest
    /// `<name>.json` with its three graphs next to it.
    pub model: String,
    /// Threads of the process-wide ONNX Runtime pool that every worker's sessions share (a
    /// worker's own thread runs its graphs, the pool's others help). 1 = each worker runs its
    /// graphs alone; more helps a single request, at the cost of throughput under load.
    pub threads: usize,
    /// Encoded clouds cached per worker (a map registered again skips its encoder).
    pub encoder_cache: usize,
    /// ONNX Runtime's CPU memory arena: on, the memory of the largest inference stays with the
    /// process for the next one (faster); off, it goes back to the system when freed (the
    /// resident set falls after load, the network's matching takes about 1.4× as long;
    /// `colabsfm speed`, `benchmarks/idle_rss.sh`).
    pub memory_arena: bool,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self {
            model: "bundled".into(),
            threads: 1,
            encoder_cache: model::registration::network::DEFAULT_ENCODER_CACHE,
            memory_arena: true,
        }
    }
}

impl NetworkConfig {
    /// The loading settings of [`crate::network`].
    pub fn settings(&self) -> crate::network::NetworkSettings {
        crate::network::NetworkSettings {
            source: crate::network::ModelSource::parse(&self.model),
            threads: self.threads.max(1),
            encoder_cache: self.encoder_cache,
            memory_arena: self.memory_arena,
        }
    }
}

/// Automatic merging and its quality gate.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct MergeConfig {
    /// Register uploads against candidates by default.
    pub auto: bool,
    /// Up to this many stored maps, every one is a candidate; beyond it, the top-K.
    pub all_candidates_up_to: usize,
    /// K: candidates by descriptor distance when there are many maps.
    pub top_k: usize,
    /// Map descriptors kept parsed in memory over all tenants (`crate::descriptors`; about
    /// 4 KB each; 0: parse from the store on every read).
    pub descriptor_cache: usize,
    /// Registration rows kept in memory over all tenants for the graph, with its regions
    /// (`crate::graphs`; about 1 KB per accepted or tentative row, 0.2 KB per rejected one;
    /// 0: every build reads every row).
    pub graph_cache: usize,
    /// Method hybrid: an automatic registration runs the network only when fpfh's score is at
    /// least this ...
    pub screen_min_fpfh_score: f64,
    /// ... and below this ([`model::registration::pipeline::HybridScreen`]).
    pub screen_max_fpfh_score: f64,
    /// Register each candidate pair both ways and keep the better-scoring estimate
    /// (`model::merge::policy::register_pair`): twice the work per upload.
    pub both_directions: bool,
    /// After an upload's last registration job, up to this many loop closures in its
    /// component: pairs of maps no registration joins, refined by ICP from the pose the
    /// graph implies (`model::merge::closure`; 0: off).
    pub closures: usize,
    /// Quality gate: minimum correspondences agreeing with the pose (default 1).
    pub min_inliers: u64,
    /// Quality gate: minimum inlier ratio.
    pub min_inlier_ratio: f64,
    /// Quality gate: minimum estimated overlap (fraction of source points).
    pub min_overlap: f64,
    /// Quality gate: minimum two-way overlap score of the transform.
    pub min_score: f64,
    /// Quality gate: failing only `min_score` and `min_confidence`, with at least this score
    /// and `min_cycle_confidence`, a registration is tentative (a graph edge when a consistent
    /// triangle supports it).
    pub min_cycle_score: f64,
    /// Quality gate: minimum merge confidence (probability that the pose is right, from the
    /// registration's evidence; `model::merge::confidence`).
    pub min_confidence: f64,
    /// Quality gate: the confidence floor of a tentative registration.
    pub min_cycle_confidence: f64,
    /// Quality gate: a metric pair's scale may be off 1 by at most this fraction of the scale
    /// its device frames allow (`model::merge::gate`). 1: off.
    pub metric_scale_margin: f64,
    /// Accepted scale range [1/max_scale_ratio, max_scale_ratio].
    pub max_scale_ratio: f64,
    /// Neighbour radius of the overlap estimate, in median point spacings of the target.
    pub overlap_radius_spacings: f64,
    /// Quality gate: refused when a distinct pose overlaps at least this well relative to the
    /// result (symmetric or repeated geometry; `model::merge::gate`). 1: off.
    pub max_ambiguity: f64,
    /// Quality gate: refused when the overlapping surfaces pin the pose down less than this
    /// (a flat ground on a flat ground; `model::merge::evidence::stability`). 0: off.
    pub min_stability: f64,
    /// Two maps that both carry geo hints are merge candidates only when their positions are
    /// at most this far apart (metres) plus both accuracies.
    pub geo_radius_m: f64,
}

impl MergeConfig {
    /// How many stored maps an upload is registered against.
    pub fn candidates(&self) -> CandidateOptions {
        CandidateOptions {
            all_candidates_up_to: self.all_candidates_up_to,
            top_k: self.top_k,
            screen: HybridScreen {
                min_fpfh_score: self.screen_min_fpfh_score,
                max_fpfh_score: self.screen_max_fpfh_score,
            },
            both_directions: self.both_directions,
            closures: self.closures,
            ..CandidateOptions::default()
        }
    }

    /// The quality gate's thresholds.
    pub fn gate(&self) -> GateOptions {
        GateOptions {
            min_inliers: self.min_inliers,
            min_inlier_ratio: self.min_inlier_ratio,
            min_overlap: self.min_overlap,
            min_score: self.min_score,
            min_cycle_score: self.min_cycle_score,
            min_confidence: self.min_confidence,
            min_cycle_confidence: self.min_cycle_confidence,
            metric_scale_margin: self.metric_scale_margin,
            max_scale_ratio: self.max_scale_ratio,
            overlap_radius_spacings: self.overlap_radius_spacings,
            max_ambiguity: self.max_ambiguity,
            min_stability: self.min_stability,
        }
    }
}

impl Default for MergeConfig {
    /// The library's defaults ([`CandidateOptions`], [`GateOptions`]).
    fn default() -> Self {
        let candidates = CandidateOptions::default();
        let gate = GateOptions::default();
        Self {
            auto: true,
            all_candidates_up_to: candidates.all_candidates_up_to,
            top_k: candidates.top_k,
            descriptor_cache: 20_000,
            graph_cache: 200_000,
            screen_min_fpfh_score: candidates.screen.min_fpfh_score,
            screen_max_fpfh_score: candidates.screen.max_fpfh_score,
            both_directions: candidates.both_directions,
            closures: candidates.closures,
            min_inliers: gate.min_inliers,
            min_inlier_ratio: gate.min_inlier_ratio,
            min_overlap: gate.min_overlap,
            min_score: gate.min_score,
            min_cycle_score: gate.min_cycle_score,
            min_confidence: gate.min_confidence,
            min_cycle_confidence: gate.min_cycle_confidence,
            metric_scale_margin: gate.metric_scale_margin,
            max_scale_ratio: gate.max_scale_ratio,
            overlap_radius_spacings: gate.overlap_radius_spacings,
            max_ambiguity: gate.max_ambiguity,
            min_stability: gate.min_stability,
            geo_radius_m: 500.0,
        }
    }
}

/// Flags that override the file and environment.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigFlags {
    /// TOML configuration file (else $COLABSFM_CONFIG, else built-in defaults).
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Data directory (SQLite database) [default: colabsfm-data].
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Database URL, e.g. sqlite:///var/lib/colabsfm/colabsfm.db.
    #[arg(long, value_name = "URL")]
    pub database_url: Option<String>,
    /// Any configuration key, dotted (repeatable), e.g. `--set jobs.workers=2`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// Top-level keys of [`Config`] (read off the defaults, so a new section is never missed);
/// environment variables naming anything else are ignored.
fn top_level_keys() -> &'static [String] {
    static KEYS: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    KEYS.get_or_init(|| {
        toml::Table::try_from(Config::default())
            .map(|t| t.keys().cloned().collect())
            .unwrap_or_default()
    })
}

fn parse_value(raw: &str) -> toml::Value {
    let wrapped = format!("v = {raw}");
    match wrapped.parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

fn set_path(
    root: &mut toml::Table,
    path: &[String],
    value: toml::Value,
) -> Result<(), ConfigError> {
    let Some((last, parents)) = path.split_last() else {
        return Err(ConfigError::Invalid("empty key".into()));
    };
    let mut table = root;
    for p in parents {
        let entry = table
            .entry(p.clone())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry
            .as_table_mut()
            .ok_or_else(|| ConfigError::Invalid(format!("{p} is not a section")))?;
    }
    table.insert(last.clone(), value);
    Ok(())
}

/// The most worker or ONNX Runtime threads a configuration may ask for: 4 × the CPU cores
/// (`std::thread::available_parallelism`, 1 when unknown).
pub fn max_threads() -> usize {
    4 * std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// `COLABSFM_*` variables that are not configuration keys: the server's own (`CONFIG`, `LOG`),
/// the CLI client's (`API_KEY`, `SERVER`), and those of the tests and benchmarks (`BIN`,
/// `SKIP_ORT`, `SFM_DATA`, and every `TEST_`, `BENCH_`, `CHAOS_`, `SOAK_`, `E2E_` one).
pub const TOOL_VARIABLES: [&str; 7] = [
    "CONFIG", "LOG", "API_KEY", "SERVER", "BIN", "SKIP_ORT", "SFM_DATA",
];
/// Prefixes of the tests' and benchmarks' `COLABSFM_*` variables.
pub const TOOL_PREFIXES: [&str; 5] = ["TEST_", "BENCH_", "CHAOS_", "SOAK_", "E2E_"];

/// Whether `COLABSFM_<name>` is one of [`TOOL_VARIABLES`] or starts with a [`TOOL_PREFIXES`].
fn is_tool_variable(name: &str) -> bool {
    TOOL_VARIABLES.contains(&name) || TOOL_PREFIXES.iter().any(|p| name.starts_with(p))
}

impl Config {
    /// Loads defaults ← file ← environment (`vars`) ← flags. `vars` is usually
    /// `std::env::vars()`; `extra` are `key=value` overrides from specific flags.
    pub fn load(
        flags: &ConfigFlags,
        vars: impl IntoIterator<Item = (String, String)>,
        extra: &[(String, String)],
    ) -> Result<Self, ConfigError> {
        let vars: Vec<(String, String)> = vars.into_iter().collect();
        let file = flags.config.clone().or_else(|| {
            vars.iter()
                .find(|(k, _)| k == "COLABSFM_CONFIG")
                .map(|(_, v)| PathBuf::from(v))
        });
        let mut table = match &file {
            Some(path) => Self::read_file(path)?,
            None => toml::Table::new(),
        };
        let top_level = top_level_keys();
        for (k, v) in &vars {
            let Some(key) = k.strip_prefix("COLABSFM_") else {
                continue;
            };
            let path: Vec<String> = key.split("__").map(|s| s.to_ascii_lowercase()).collect();
            if !top_level.contains(&path[0]) {
                // The tools' own variables (COLABSFM_CONFIG, COLABSFM_LOG, …) are not keys;
                // any other is a misspelt key and refused, as `--set` refuses one.
                if is_tool_variable(key) {
                    continue;
                }
                return Err(ConfigError::Invalid(format!(
                    "environment variable {k}: {:?} is no configuration key (keys are \
                     COLABSFM_<KEY> or COLABSFM_<SECTION>__<KEY>, e.g. COLABSFM_LIMITS__MAX_POINTS)",
                    path.join(".")
                )));
            }
            set_path(&mut table, &path, parse_value(v))?;
        }
        let mut overrides: Vec<(String, String)> = Vec::new();
        if let Some(d) = &flags.data_dir {
            overrides.push(("data_dir".into(), d.display().to_string()));
        }
        if let Some(u) = &flags.database_url {
            overrides.push(("database_url".into(), u.clone()));
        }
        overrides.extend(extra.iter().cloned());
        for s in &flags.set {
            let (k, v) = s
                .split_once('=')
                .ok_or_else(|| ConfigError::Invalid(format!("--set {s:?}: expected KEY=VALUE")))?;
            overrides.push((k.trim().to_string(), v.trim().to_string()));
        }
        for (k, v) in overrides {
            let path: Vec<String> = k.split('.').map(str::to_string).collect();
            let value = if matches!(k.as_str(), "data_dir" | "database_url" | "listen") {
                toml::Value::String(v)
            } else {
                parse_value(&v)
            };
            set_path(&mut table, &path, value)?;
        }
        let config: Config = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Invalid(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    fn read_file(path: &Path) -> Result<toml::Table, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        text.parse::<toml::Table>()
            .map_err(|source| ConfigError::Parse {
                path: path.display().to_string(),
                source,
            })
    }

    /// Checks values that serde cannot: every check names the key it refuses.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_urls()?;
        self.validate_durations()?;
        self.validate_limits()?;
        self.validate_merge()
    }

    /// `database_url` and `storage.objects`.
    fn validate_urls(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if !self.database_url.is_empty()
            && crate::store::Backend::of_url(&self.database_url).is_none()
        {
            return bad(format!(
                "database_url must start with sqlite: or postgres://, got {:?}",
                crate::store::redacted(&self.database_url)
            ));
        }
        if !self.storage.objects.is_empty() {
            if let Err(e) = crate::store::objects::ObjectsUrl::parse(&self.storage.objects) {
                return bad(format!("storage.objects: {e}"));
            }
        }
        Ok(())
    }

    /// Every `*_s` key.
    fn validate_durations(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        // Durations become `std::time::Duration`s: finite, at most a year, positive (the
        // shutdown grace may be 0: re-queue running jobs at once).
        for (key, seconds, zero_ok) in [
            ("storage.orphan_grace_s", self.storage.orphan_grace_s, false),
            ("jobs.sync_timeout_s", self.jobs.sync_timeout_s, false),
            ("jobs.lease_s", self.jobs.lease_s, false),
            ("jobs.shutdown_grace_s", self.jobs.shutdown_grace_s, true),
            (
                "limits.request_timeout_s",
                self.limits.request_timeout_s,
                false,
            ),
            (
                "limits.header_read_timeout_s",
                self.limits.header_read_timeout_s,
                false,
            ),
            ("limits.idle_timeout_s", self.limits.idle_timeout_s, false),
            (
                "limits.min_body_grace_s",
                self.limits.min_body_grace_s,
                true,
            ),
            ("limits.memory_trim_s", self.limits.memory_trim_s, true),
        ] {
            let low_ok = seconds > 0.0 || (zero_ok && seconds == 0.0);
            if !(seconds.is_finite() && low_ok && seconds <= MAX_SECONDS) {
                let low = if zero_ok { "[0" } else { "(0" };
                return bad(format!(
                    "{key} must be a number of seconds in {low}, {MAX_SECONDS}], got {seconds}"
                ));
            }
        }
        Ok(())
    }

    /// `limits.*`, `quota.*`, the job counts and thread counts, and `http.*`.
    fn validate_limits(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        let rate = self.limits.min_body_bytes_per_s;
        if !(rate.is_finite() && rate >= 0.0) {
            return bad(format!(
                "limits.min_body_bytes_per_s must be a non-negative number, got {rate}"
            ));
        }
        if self.limits.max_concurrent_uploads == 0 {
            return bad("limits.max_concurrent_uploads must be at least 1".into());
        }
        if self.limits.max_concurrent_uploads_per_tenant == 0 {
            return bad("limits.max_concurrent_uploads_per_tenant must be at least 1".into());
        }
        if self.limits.max_watchers_per_tenant == 0 {
            return bad("limits.max_watchers_per_tenant must be at least 1".into());
        }
        // A server that refuses all work, or that would spawn thousands of threads, does not
        // start.
        for (key, v) in [
            ("limits.max_upload_bytes", self.limits.max_upload_bytes),
            ("limits.max_points", self.limits.max_points),
            ("jobs.queue_capacity", self.jobs.queue_capacity as u64),
            (
                "jobs.tenant_queue_capacity",
                self.jobs.tenant_queue_capacity as u64,
            ),
        ] {
            if v == 0 {
                return bad(format!(
                    "{key} = 0 would refuse every request of its kind: it must be at least 1"
                ));
            }
        }
        let most = max_threads();
        for (key, v) in [
            ("jobs.workers", self.jobs.workers.unwrap_or(0)),
            ("network.threads", self.network.threads),
        ] {
            if v > most {
                return bad(format!(
                    "{key} = {v}: at most {most} (4 × the {} CPU cores)",
                    most / 4
                ));
            }
        }
        // A request head must fit a route and an API key, and hyper's buffers stay bounded.
        for (key, v, low, high) in [
            (
                "limits.max_uri_bytes",
                self.limits.max_uri_bytes,
                256,
                1 << 20,
            ),
            ("limits.max_headers", self.limits.max_headers, 8, 10_000),
            (
                "limits.max_header_bytes",
                self.limits.max_header_bytes,
                1024,
                1 << 20,
            ),
        ] {
            if !(low..=high).contains(&v) {
                return bad(format!("{key} must lie in [{low}, {high}], got {v}"));
            }
        }
        self.http.validate().map_err(ConfigError::Invalid)?;
        if self.limits.max_page_size == 0 {
            return bad("limits.max_page_size must be at least 1".into());
        }
        if self.limits.max_connections == 0 {
            return bad("limits.max_connections must be at least 1".into());
        }
        if !(self.quota.requests_per_s.is_finite() && self.quota.requests_per_s > 0.0) {
            return bad(format!(
                "quota.requests_per_s must be a positive number, got {}",
                self.quota.requests_per_s
            ));
        }
        if self.quota.burst == 0 {
            return bad("quota.burst must be at least 1".into());
        }
        if self.jobs.max_attempts == 0 {
            return bad("jobs.max_attempts must be at least 1".into());
        }
        Ok(())
    }

    /// `merge.*` and `graph.*`.
    fn validate_merge(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        self.merge.gate().validate().map_err(ConfigError::Invalid)?;
        for (key, v) in [
            (
                "merge.screen_min_fpfh_score",
                self.merge.screen_min_fpfh_score,
            ),
            (
                "merge.screen_max_fpfh_score",
                self.merge.screen_max_fpfh_score,
            ),
        ] {
            if !v.is_finite() {
                return bad(format!("{key} must be a finite number, got {v}"));
            }
        }
        if !(self.merge.geo_radius_m.is_finite() && self.merge.geo_radius_m >= 0.0) {
            return bad(format!(
                "merge.geo_radius_m must be a non-negative number of metres, got {}",
                self.merge.geo_radius_m
            ));
        }
        self.graph.validate().map_err(ConfigError::Invalid)?;
        Ok(())
    }

    /// The database URL (explicit, or the SQLite file under the data directory).
    pub fn database_url(&self) -> String {
        if self.database_url.is_empty() {
            format!("sqlite://{}", self.data_dir.join("colabsfm.db").display())
        } else {
            self.database_url.clone()
        }
    }

    /// Worker count (configured, or the number of cores).
    pub fn workers(&self) -> usize {
        self.jobs.workers.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        })
    }

    /// The defaults as TOML (what `deploy/colabsfm.toml` documents).
    pub fn defaults_toml() -> String {
        toml::to_string_pretty(&Config::default()).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cors_origins_are_checked() {
        let with = |origins: &[&str]| HttpConfig {
            cors_allowed_origins: origins.iter().map(|o| o.to_string()).collect(),
        };
        assert!(with(&[]).validate().is_ok());
        assert!(with(&["*"]).validate().is_ok());
        assert!(with(&["https://console.example", "http://localhost:5173"])
            .validate()
            .is_ok());
        for bad in [
            &["*", "https://a.example"][..],
            &["console.example"],
            &["https://a.example/x"],
            &["https://"],
            &["https://a b"],
        ] {
            let e = with(bad).validate().expect_err("refused");
            assert!(e.contains("http.cors_allowed_origins"), "{e}");
        }
    }

    #[test]
    fn precedence_file_env_flags() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(
            &path,
            "listen = \"0.0.0.0:1\"\n[jobs]\nworkers = 3\nqueue_capacity = 7\n",
        )
        .unwrap();
        let flags = ConfigFlags {
            config: Some(path),
            set: vec!["merge.top_k=2".into()],
            ..Default::default()
        };
        let env = vec![
            ("COLABSFM_JOBS__WORKERS".to_string(), "5".to_string()),
            ("COLABSFM_LIMITS__MAX_POINTS".to_string(), "10".to_string()),
            ("UNRELATED".to_string(), "x".to_string()),
            ("COLABSFM_LOG".to_string(), "debug".to_string()),
        ];
        let c = Config::load(&flags, env, &[("listen".into(), "127.0.0.1:0".into())]).unwrap();
        assert_eq!(c.listen, "127.0.0.1:0");
        assert_eq!(c.jobs.workers, Some(5));
        assert_eq!(c.jobs.queue_capacity, 7);
        assert_eq!(c.limits.max_points, 10);
        assert_eq!(c.merge.top_k, 2);
        assert!(c.database_url().ends_with("colabsfm.db"));
    }

    #[test]
    fn rejects_unknown_and_invalid() {
        let env = vec![("COLABSFM_JOBS__NOPE".to_string(), "1".to_string())];
        assert!(Config::load(&ConfigFlags::default(), env, &[]).is_err());
        // A misspelt section or key is refused, naming the variable; the tools' own pass.
        for var in [
            "COLABSFM_LIMIT__MAX_POINTS",
            "COLABSFM_NOSUCH__KEY",
            "COLABSFM_WORKERS",
        ] {
            let env = vec![(var.to_string(), "1".to_string())];
            let e = Config::load(&ConfigFlags::default(), env, &[]).unwrap_err();
            assert!(e.to_string().contains(var), "{e}");
        }
        // Bounds: nothing that refuses all work, no thread count beyond 4 × the cores.
        for var in [
            "COLABSFM_LIMITS__MAX_UPLOAD_BYTES",
            "COLABSFM_JOBS__QUEUE_CAPACITY",
            "COLABSFM_LIMITS__MAX_POINTS",
        ] {
            let env = vec![(var.to_string(), "0".to_string())];
            let e = Config::load(&ConfigFlags::default(), env, &[]).unwrap_err();
            assert!(e.to_string().contains("at least 1"), "{e}");
        }
        for var in ["COLABSFM_JOBS__WORKERS", "COLABSFM_NETWORK__THREADS"] {
            let env = vec![(var.to_string(), "100000".to_string())];
            let e = Config::load(&ConfigFlags::default(), env, &[]).unwrap_err();
            assert!(e.to_string().contains("4 × the"), "{e}");
            let env = vec![(var.to_string(), max_threads().to_string())];
            assert!(Config::load(&ConfigFlags::default(), env, &[]).is_ok());
        }
        for var in ["COLABSFM_LOG", "COLABSFM_TEST_POSTGRES", "COLABSFM_API_KEY"] {
            let env = vec![(var.to_string(), "x".to_string())];
            assert!(
                Config::load(&ConfigFlags::default(), env, &[]).is_ok(),
                "{var}"
            );
        }
        let env = vec![(
            "COLABSFM_REGISTRATION__MODE".to_string(),
            "affine".to_string(),
        )];
        assert!(Config::load(&ConfigFlags::default(), env, &[]).is_err());
        assert!(Config::load(&ConfigFlags::default(), Vec::new(), &[]).is_ok());
        assert!(Config::defaults_toml().contains("queue_capacity"));
    }

    /// A bad method or mode fails when the configuration loads, naming the key, not later
    /// inside a merge job.
    #[test]
    fn method_and_mode_are_checked_at_load() {
        let load = |k: &str, v: &str| {
            let env = vec![(k.to_string(), v.to_string())];
            Config::load(&ConfigFlags::default(), env, &[]).map_err(|e| e.to_string())
        };
        let e = load("COLABSFM_REGISTRATION__METHOD", "ransac").unwrap_err();
        assert!(e.contains("unknown variant `ransac`"), "{e}");
        assert!(e.contains("registration"), "{e}");
        let c = load("COLABSFM_REGISTRATION__METHOD", "hybrid").unwrap();
        assert_eq!(c.registration.method, Method::Hybrid);
        let c = load("COLABSFM_REGISTRATION__MODE", "se3").unwrap();
        assert_eq!(c.registration.mode, Mode::Se3);
        let c = load("COLABSFM_NETWORK__THREADS", "3").unwrap();
        assert_eq!(c.network.threads, 3);
        let mut keys = top_level_keys().to_vec();
        keys.sort();
        assert_eq!(
            keys,
            [
                "data_dir",
                "database_url",
                "graph",
                "http",
                "jobs",
                "limits",
                "listen",
                "merge",
                "network",
                "quota",
                "registration",
                "storage"
            ]
        );
    }

    #[test]
    fn durations_must_be_finite_positive_seconds() {
        for (key, value) in [
            ("COLABSFM_LIMITS__REQUEST_TIMEOUT_S", "inf"),
            ("COLABSFM_JOBS__SYNC_TIMEOUT_S", "1e300"),
            ("COLABSFM_JOBS__LEASE_S", "nan"),
            ("COLABSFM_JOBS__SHUTDOWN_GRACE_S", "-1"),
        ] {
            let env = vec![(key.to_string(), value.to_string())];
            let e = Config::load(&ConfigFlags::default(), env, &[])
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(
                e.contains("must be a number of seconds"),
                "{key}={value}: {e}"
            );
        }
    }
}

#[cfg(test)]
mod sample_tests {
    use super::*;

    /// deploy/colabsfm.toml documents the defaults: it must load and equal them (apart from the
    /// version-dependent model_version).
    #[test]
    fn sample_config_matches_defaults() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/colabsfm.toml");
        let flags = ConfigFlags {
            config: Some(path),
            ..Default::default()
        };
        let mut c = Config::load(&flags, Vec::new(), &[]).unwrap();
        c.registration.model_version = Config::default().registration.model_version;
        assert_eq!(c, Config::default());
    }
}
