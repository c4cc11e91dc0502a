//! The persistent store through sqlx: SQLite (the embedded default, WAL journal, schema in
//! `migrations/`) or PostgreSQL (schema in `migrations/postgres/`, numbered like SQLite's), chosen
//! by the database URL. One API for both: each query is written once with `$N` parameters
//! (SQLite reads them by number too) and compiled once per engine by [`on_pool!`]; where the
//! SQL dialects differ, [`Store::backend`] picks the statement.
//!
//! Tables: tenants, API keys (SHA-256 hashes only), maps (geometry blob + prepared cache +
//! global descriptor), registrations, jobs (+ inline clouds of jobs). Every multi-row write runs
//! in one transaction, so a crash leaves either the whole object or nothing.
//!
//! Every read and write of a tenant's object takes the tenant id and matches on it: an id of
//! another tenant's object behaves exactly like an id that does not exist.

pub mod codec;
pub mod objects;

pub use objects::Objects;

use std::str::FromStr;
use std::time::Duration;

use model::geometry::cloud::PointCloud;
use model::registration::method::RecordedMethod;
use model::Mode;
use sha2::{Digest, Sha256};
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Row, SqlitePool};

/// The database engine behind a [`Store`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// One SQLite file (or memory): the embedded default; one process uses it.
    Sqlite,
    /// A PostgreSQL server: several `colabsfm serve` processes may share it.
    Postgres,
}

impl Backend {
    /// The engine a sqlx URL names (`sqlite:` or `postgres:` / `postgresql:`).
    pub fn of_url(url: &str) -> Option<Self> {
        if url.starts_with("sqlite:") {
            Some(Backend::Sqlite)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Some(Backend::Postgres)
        } else {
            None
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres => "postgres",
        }
    }
}

/// The connection pool of one engine.
#[derive(Clone)]
enum Pool {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// Evaluates `$body` with `$pool` bound to the store's connection pool. The body is compiled
/// once per engine, so every query in it is typed for SQLite and for PostgreSQL.
macro_rules! on_pool {
    ($store:expr, |$pool:ident| $body:expr) => {
        match &$store.pool {
            Pool::Sqlite($pool) => $body,
            Pool::Postgres($pool) => $body,
        }
    };
}

/// The statement that stores a [`RegistrationRow`]; [`bind_registration!`] binds its values.
macro_rules! registration_insert {
    () => {
        "INSERT INTO registrations (id, tenant_id, source_map_id, target_map_id, origin, mode, \
         method, model_version, scale, qw, qx, qy, qz, tx, ty, tz, correspondences, inliers, \
         inlier_ratio, overlap, accepted, reason, source_points, target_points, timings, \
         candidates, created_at, score, tentative, confidence, evidence) VALUES ($1, $2, $3, $4, \
         $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20, $21, $22, \
         $23, $24, $25, $26, $27, $28, $29, $30, $31)"
    };
}

/// Binds the values of [`registration_insert!`]: the row `reg`, with the map ids and flags
/// that are stored (a vanished map is stored as NULL, and its row cannot be an edge).
macro_rules! bind_registration {
    ($query:expr, $reg:expr, $source:expr, $target:expr, $accepted:expr, $tentative:expr) => {{
        let reg: &RegistrationRow = $reg;
        $query
            .bind(&reg.id)
            .bind(&reg.tenant_id)
            .bind($source)
            .bind($target)
            .bind(reg.origin.as_str())
            .bind(reg.mode.as_str())
            .bind(reg.method.encode())
            .bind(&reg.model_version)
            .bind(reg.scale)
            .bind(reg.qw)
            .bind(reg.qx)
            .bind(reg.qy)
            .bind(reg.qz)
            .bind(reg.tx)
            .bind(reg.ty)
            .bind(reg.tz)
            .bind(reg.correspondences)
            .bind(reg.inliers)
            .bind(reg.inlier_ratio)
            .bind(reg.overlap)
            .bind($accepted)
            .bind(&reg.reason)
            .bind(reg.source_points)
            .bind(reg.target_points)
            .bind(&reg.timings)
            .bind(&reg.candidates)
            .bind(reg.created_at)
            .bind(reg.score)
            .bind($tentative)
            .bind(reg.confidence)
            .bind(&reg.evidence)
    }};
}

/// Store failures.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    #[error("{0}")]
    Conflict(String),
    #[error("unsupported database URL {0:?}: use sqlite://PATH, sqlite::memory: or postgres://…")]
    Url(String),
    #[error("{0} is not supported by the {1} backend")]
    Unsupported(&'static str, &'static str),
    #[error(
        "unsupported object store URL {0:?}: use file:///ABSOLUTE/PATH, s3://BUCKET[/PREFIX], or nothing to \
         keep map geometry in the database"
    )]
    ObjectsUrl(String),
    #[error("object store: {0}")]
    Objects(String),
    #[error("cannot create {path}: {source}")]
    DataDir {
        path: String,
        source: std::io::Error,
    },
}

/// Maps and stored geometry bytes of a tenant, read through `$db` (a pool or a transaction of
/// either engine).
macro_rules! usage_in {
    ($db:expr, $tenant_id:expr) => {
        async {
            // `cloud_bytes` is the encoded geometry's size, wherever it is kept.
            let (maps, bytes): (i64, i64) = sqlx::query_as(
                "SELECT COUNT(*), CAST(COALESCE(SUM(cloud_bytes), 0) AS BIGINT) FROM maps \
                 WHERE tenant_id = $1",
            )
            .bind($tenant_id)
            .fetch_one($db)
            .await?;
            Ok::<_, StoreError>(Usage {
                maps: u64::try_from(maps).unwrap_or(0),
                stored_bytes: u64::try_from(bytes).unwrap_or(0),
            })
        }
    };
}

/// Fails, in the transaction `$tx`, the running jobs that have used their last attempt (only
/// those whose lease expired before `$expired_before`, when `Some`) with `$error`, and deletes
/// their inline clouds: a job that kills its process is not run again and again. Evaluates to
/// their ids.
macro_rules! fail_spent {
    ($tx:expr, $now:expr, $expired_before:expr, $error:expr $(,)?) => {
        async {
            let expired_before: Option<i64> = $expired_before;
            let error: &str = $error;
            let spent: Vec<String> = sqlx::query_scalar(
                "UPDATE jobs SET state = 'failed', lease_until = NULL, updated_at = $1, \
                 error = $2 WHERE state = 'running' AND attempts >= max_attempts \
                 AND ($3 IS NULL OR lease_until < $3) RETURNING id",
            )
            .bind($now)
            .bind(error)
            .bind(expired_before)
            .fetch_all(&mut *$tx)
            .await?;
            for id in &spent {
                sqlx::query("DELETE FROM job_clouds WHERE job_id = $1")
                    .bind(id)
                    .execute(&mut *$tx)
                    .await?;
                tracing::warn!(job_id = %id, %error, "job failed on its last attempt");
            }
            Ok::<_, StoreError>(spent)
        }
    };
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// A fresh random id `<prefix>_<16 hex digits>`.
pub fn new_id(prefix: &str) -> String {
    format!("{prefix}_{:016x}", rand::random::<u64>())
}

/// Hex SHA-256 of an API key (what the store keeps).
pub fn hash_key(key: &str) -> String {
    let digest = Sha256::digest(key.as_bytes());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// A new API key: its public id and the secret, shown once.
#[derive(Debug, Clone)]
pub struct NewKey {
    pub id: String,
    pub key: String,
}

/// What `admin list-keys` shows of a key (never the secret or its hash).
#[derive(Debug, Clone, PartialEq)]
pub struct KeyInfo {
    pub id: String,
    /// Tenant name.
    pub tenant: String,
    pub role: Role,
    /// Whether the key may upload, delete and register.
    pub can_write: bool,
    pub label: String,
    /// Milliseconds since the Unix epoch.
    pub created_at: i64,
    pub expires_at: Option<i64>,
    pub revoked: bool,
}

/// Role of an API key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Reads (and, unless read-only, writes) its own tenant's objects.
    User,
    /// Reads every tenant's graph, maps, registrations and jobs; writes (its own tenant's
    /// objects) only when granted.
    Operator,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::User => "user",
            Role::Operator => "operator",
        }
    }

    /// The role a stored name stands for.
    pub fn parse(s: &str) -> Option<Self> {
        [Role::User, Role::Operator]
            .into_iter()
            .find(|r| r.as_str() == s)
    }
}

/// Why a registration was run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Origin {
    /// A client asked for it (`Register`, `POST /register`).
    Request,
    /// Automatic merging of an upload.
    Auto,
    /// A loop closure after an upload's registrations (`model::merge::closure`): ICP between
    /// two maps of one component from the pose the component implies; a graph edge that only
    /// closes cycles.
    Closure,
}

impl Origin {
    pub fn as_str(self) -> &'static str {
        match self {
            Origin::Request => "request",
            Origin::Auto => "auto",
            Origin::Closure => "closure",
        }
    }
}

/// The stored (text) form of the enums kept in columns: what `as_str` writes, read back.
macro_rules! stored_text {
    ($t:ty, $($variant:expr),+) => {
        impl TryFrom<String> for $t {
            type Error = StoreError;
            fn try_from(s: String) -> Result<Self, StoreError> {
                [$($variant),+]
                    .into_iter()
                    .find(|v: &$t| v.as_str() == s)
                    .ok_or_else(|| {
                        StoreError::Corrupt(format!("unknown {} {s:?}", stringify!($t)))
                    })
            }
        }
    };
}
stored_text!(Origin, Origin::Request, Origin::Auto, Origin::Closure);
stored_text!(
    JobState,
    JobState::Queued,
    JobState::Running,
    JobState::Done,
    JobState::Failed
);
stored_text!(JobKind, JobKind::Register, JobKind::Merge);

/// Where a job is in its life: `Queued → Running → Done | Failed` (a failed attempt with
/// attempts left, or an expired lease, goes back to `Queued`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobState {
    Queued,
    Running,
    Done,
    Failed,
}

impl JobState {
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Done => "done",
            JobState::Failed => "failed",
        }
    }

    /// Every state, in life order.
    pub const ALL: [JobState; 4] = [
        JobState::Queued,
        JobState::Running,
        JobState::Done,
        JobState::Failed,
    ];

    /// The state named `s` (as [`JobState::as_str`] writes it).
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|state| state.as_str() == s)
    }

    /// Done or failed: the job will not change again.
    pub fn is_finished(self) -> bool {
        matches!(self, JobState::Done | JobState::Failed)
    }
}

/// What a job does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobKind {
    /// A requested registration of two maps or inline clouds (request:
    /// [`crate::app::RegisterJob`]). Queued within the queue's bounds (`jobs.queue_capacity`,
    /// `jobs.tenant_queue_capacity`), else refused with 429.
    Register,
    /// An automatic merge registration of a new map against one candidate (the same request,
    /// origin `auto`): the server's own backlog. Never refused and not counted against the
    /// queue's bounds, so an upload is never turned away because other maps are still merging;
    /// it is bounded by the map quota instead (at most `merge.all_candidates_up_to` or
    /// `merge.top_k` jobs per stored map).
    Merge,
}

impl JobKind {
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Register => "register",
            JobKind::Merge => "merge",
        }
    }
}

/// The caller behind an API key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    pub tenant_id: String,
    pub tenant_name: String,
    pub role: Role,
    /// Whether the key may upload, delete and register ([`KeyInfo::can_write`]).
    pub can_write: bool,
}

/// A kind of tenant-owned object that has an id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Object {
    Map,
    Registration,
    Job,
}

impl Object {
    fn table(self) -> &'static str {
        match self {
            Object::Map => "maps",
            Object::Registration => "registrations",
            Object::Job => "jobs",
        }
    }
}

/// Per-tenant bounds [`Store::insert_map`] enforces in the transaction that stores the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapQuota {
    pub max_maps: u64,
    /// Bytes of encoded geometry (`maps.cloud`).
    pub max_stored_bytes: u64,
}

impl MapQuota {
    /// No bound.
    pub const NONE: MapQuota = MapQuota {
        max_maps: u64::MAX,
        max_stored_bytes: u64::MAX,
    };
}

/// Which bound of a [`MapQuota`] an upload would exceed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QuotaBound {
    /// `quota.max_maps`.
    Maps { limit: u64 },
    /// `quota.max_stored_bytes`: the tenant stores `used` bytes, the map needs `needed` more.
    StoredBytes { limit: u64, used: u64, needed: u64 },
}

/// What a tenant stores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Usage {
    pub maps: u64,
    /// Bytes of encoded geometry.
    pub stored_bytes: u64,
}

impl Usage {
    /// The bound one more map of `needed` bytes would exceed, if any.
    pub fn exceeded_by(&self, needed: u64, quota: &MapQuota) -> Option<QuotaBound> {
        if self.maps >= quota.max_maps {
            return Some(QuotaBound::Maps {
                limit: quota.max_maps,
            });
        }
        if self.stored_bytes.saturating_add(needed) > quota.max_stored_bytes {
            return Some(QuotaBound::StoredBytes {
                limit: quota.max_stored_bytes,
                used: self.stored_bytes,
                needed,
            });
        }
        None
    }
}

#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct Tenant {
    pub id: String,
    pub name: String,
    pub created_at: i64,
}

/// Metadata of a stored map (no geometry).
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct MapMeta {
    pub id: String,
    pub tenant_id: String,
    pub seq: i64,
    pub name: String,
    pub format: String,
    pub num_points: i64,
    pub num_viewpoints: i64,
    pub has_normals: bool,
    pub created_at: i64,
    pub stored_bytes: i64,
    /// JSON object of the map's labels.
    pub labels: String,
    /// JSON of its geo hint (`model::merge::georef::GeoHint`), if any.
    pub geo: Option<String>,
    /// JSON of its device frame (`model::registration::gravity::DeviceFrame`), if any.
    pub device_frame: Option<String>,
}

/// A map to insert.
pub struct NewMap<'a> {
    pub tenant_id: &'a str,
    pub name: &'a str,
    pub format: &'a str,
    pub cloud: &'a PointCloud,
    /// JSON of the global descriptor.
    pub descriptor: &'a str,
    /// JSON object of the map's labels (checked by the caller).
    pub labels: &'a str,
    /// JSON of its geo hint (checked by the caller).
    pub geo: Option<&'a str>,
    /// JSON of its device frame (checked by the caller).
    pub device_frame: Option<&'a str>,
    /// The client's idempotency key and the upload's digest, stored with the map in one
    /// transaction ([`Store::upload_key`]).
    pub idempotency: Option<(&'a str, &'a str)>,
    /// The tenant's bounds, checked in the same transaction.
    pub quota: MapQuota,
}

/// A stored idempotency key ([`Store::upload_key`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UploadKey {
    pub map_id: String,
    pub body_sha256: String,
    pub merge_job_ids: Vec<String>,
}

/// What [`Store::check`] looked at.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Checked {
    pub maps: u64,
    pub registrations: u64,
    pub jobs: u64,
    /// Violations that are one map's own geometry (it does not decode, its object is missing,
    /// or its point count differs): the row is damaged, every other row is unaffected. The
    /// rest of the violations are the store's own (integrity, foreign keys, job invariants).
    pub damaged_maps: u64,
}

impl Checked {
    /// Whether every violation of `bad` is a damaged map row: the copy is usable for every
    /// other map (`admin backup` and `admin restore` carry on, naming the damaged rows).
    pub fn only_damaged_maps(&self, bad: &[String]) -> bool {
        bad.len() as u64 == self.damaged_maps
    }
}

/// Outcome of [`Store::insert_map`].
#[derive(Debug)]
pub enum Inserted {
    Map(MapMeta),
    /// Another upload with the same idempotency key was stored first.
    KeyTaken(UploadKey),
    /// Storing the map would exceed the tenant's quota; nothing was stored.
    OverQuota(QuotaBound),
}

/// A stored registration (one row of `registrations`).
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct RegistrationRow {
    pub id: String,
    pub tenant_id: String,
    pub source_map_id: Option<String>,
    pub target_map_id: Option<String>,
    #[sqlx(try_from = "String")]
    pub origin: Origin,
    #[sqlx(try_from = "String")]
    pub mode: Mode,
    /// How it was computed (stored as [`RecordedMethod::encode`]).
    #[sqlx(try_from = "String")]
    pub method: RecordedMethod,
    pub model_version: String,
    pub scale: f64,
    pub qw: f64,
    pub qx: f64,
    pub qy: f64,
    pub qz: f64,
    pub tx: f64,
    pub ty: f64,
    pub tz: f64,
    pub correspondences: i64,
    pub inliers: i64,
    pub inlier_ratio: f64,
    pub overlap: f64,
    pub accepted: bool,
    pub reason: String,
    /// Two-way overlap score of the transform (the gate's confidence; 0 for rows stored before
    /// it was recorded).
    pub score: f64,
    /// Failed only `merge.min_score` and `merge.min_confidence`, neither below its cycle floor:
    /// a graph edge only when a consistent triangle supports it.
    pub tentative: bool,
    /// Merge confidence (`model::merge::confidence`; the graph's edge weight; 0 for rows stored
    /// before it was recorded, which the graph weighs by `score`).
    pub confidence: f64,
    /// JSON of `model::merge::evidence::Evidence` (`{}` when none was measured).
    pub evidence: String,
    pub source_points: i64,
    pub target_points: i64,
    /// JSON array of `{stage, ms}`.
    pub timings: String,
    /// JSON array of `model::registration::pipeline::Candidate` (hybrid registrations; `[]`
    /// otherwise).
    pub candidates: String,
    pub created_at: i64,
}

impl RegistrationRow {
    /// A new row (id `reg_…`, created now) of a registration that found nothing yet: no maps,
    /// identity transform, no correspondences, not accepted. Callers fill in the rest.
    pub fn unregistered(
        tenant_id: &str,
        origin: Origin,
        mode: Mode,
        method: RecordedMethod,
        model_version: String,
    ) -> Self {
        Self {
            id: new_id("reg"),
            tenant_id: tenant_id.to_string(),
            source_map_id: None,
            target_map_id: None,
            origin,
            mode,
            method,
            model_version,
            scale: 1.0,
            qw: 1.0,
            qx: 0.0,
            qy: 0.0,
            qz: 0.0,
            tx: 0.0,
            ty: 0.0,
            tz: 0.0,
            correspondences: 0,
            inliers: 0,
            inlier_ratio: 0.0,
            overlap: 0.0,
            accepted: false,
            reason: String::new(),
            score: 0.0,
            tentative: false,
            confidence: 0.0,
            evidence: "{}".into(),
            source_points: 0,
            target_points: 0,
            timings: "[]".into(),
            candidates: "[]".into(),
            created_at: now_ms(),
        }
    }
}

/// One job row.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct JobRow {
    pub id: String,
    pub tenant_id: String,
    #[sqlx(try_from = "String")]
    pub kind: JobKind,
    #[sqlx(try_from = "String")]
    pub state: JobState,
    pub request: Vec<u8>,
    pub attempts: i64,
    pub max_attempts: i64,
    pub lease_until: Option<i64>,
    pub error: String,
    pub registration_id: Option<String>,
    pub created_at: i64,
    pub updated_at: i64,
    /// The stored maps a registration job registers (`None`: an inline cloud); generated from
    /// `request` by the database.
    pub source_map_id: Option<String>,
    pub target_map_id: Option<String>,
}

/// Which jobs [`Store::list_jobs`] returns.
#[derive(Debug, Clone, Copy, Default)]
pub struct JobFilter<'a> {
    /// Only this tenant's jobs; `None`: every tenant's (operators).
    pub tenant_id: Option<&'a str>,
    pub state: Option<JobState>,
    /// Only jobs registering this map, as source or target.
    pub map_id: Option<&'a str>,
}

/// How many jobs may wait: in all, and per tenant (so that one tenant cannot fill the queue
/// for the others).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capacity {
    pub total: usize,
    pub per_tenant: usize,
}

/// One job to queue: its request and its inline clouds by slot.
type NewJob<'a> = (&'a [u8], &'a [(i64, &'a PointCloud)]);

/// Which [`Capacity`] bound a refused enqueue hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QueueBound {
    /// `jobs.queue_capacity`.
    Total,
    /// `jobs.tenant_queue_capacity`.
    Tenant,
}

impl QueueBound {
    /// The configuration key of the bound.
    pub fn key(self) -> &'static str {
        match self {
            QueueBound::Total => "jobs.queue_capacity",
            QueueBound::Tenant => "jobs.tenant_queue_capacity",
        }
    }
}

/// Outcome of [`Store::enqueue_job`] and [`Store::enqueue_jobs`].
#[derive(Debug)]
pub enum Enqueued<T = Box<JobRow>> {
    Job(T),
    /// The jobs would take the queue past `bound`, `capacity` queued jobs; nothing was queued.
    Full {
        capacity: usize,
        bound: QueueBound,
    },
}

/// The prepared form of a map as the store keeps it: the options it was prepared with (JSON)
/// and the serialised [`model::registration::prepare::Prepared`]; both `None` until a worker
/// has prepared the map.
pub struct StoredPrepared {
    pub options: Option<String>,
    pub blob: Option<Vec<u8>>,
}

/// Handle on the database (cheap to clone).
#[derive(Clone)]
pub struct Store {
    pool: Pool,
    /// Where map geometry goes; `None`: in the `maps.cloud` column.
    objects: Option<Objects>,
}

const MAP_META_COLUMNS: &str = "id, tenant_id, seq, name, format, num_points, num_viewpoints, \
     has_normals, created_at, cloud_bytes AS stored_bytes, labels, geo, device_frame";

/// Creates the folder `dir` and its missing parents owner-only (0700) when missing.
pub fn create_private_dir(dir: &std::path::Path) -> Result<(), StoreError> {
    let mut builder = std::fs::DirBuilder::new();
    builder.recursive(true);
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
    builder.create(dir).map_err(|source| StoreError::DataDir {
        path: dir.display().to_string(),
        source,
    })
}

/// Creates the database file at `path` when missing, readable by its owner only (0600; SQLite
/// gives its `-wal` and `-shm` files the same mode), and its missing parent folders owner-only
/// (0700). Existing files and folders keep their modes. The store holds every tenant's maps and
/// the API key hashes: nobody else on the machine reads them.
pub fn create_private(path: &std::path::Path) -> Result<(), StoreError> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        create_private_dir(parent)?;
    }
    let data_dir = |dir: &std::path::Path, source| StoreError::DataDir {
        path: dir.display().to_string(),
        source,
    };
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(false);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    options.open(path).map_err(|e| data_dir(path, e))?;
    Ok(())
}

/// `url` with its password, if any, replaced by `***` (for logs and error messages).
pub fn redacted(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let (authority, path) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    match authority.rsplit_once('@') {
        Some((user_info, host)) if user_info.contains(':') => {
            let user = user_info.split(':').next().unwrap_or("");
            format!("{scheme}://{user}:***@{host}{path}")
        }
        _ => url.to_string(),
    }
}

/// The environment variable naming a PostgreSQL server for tests
/// (`postgres://postgres@127.0.0.1:5432`): when set, the store's tests and the end-to-end
/// suite also run on PostgreSQL, each test in a database of its own.
pub const TEST_POSTGRES_ENV: &str = "COLABSFM_TEST_POSTGRES";

/// Creates a new, empty database `colabsfm_test_<random>` on the PostgreSQL server of
/// `server_url` (a URL without a database) and returns its URL. For tests: the databases are
/// left for inspection; `scripts/test.sh` drops them all before a run.
pub async fn create_test_database(server_url: &str) -> Result<String, StoreError> {
    use sqlx::migrate::MigrateDatabase;
    let url = format!(
        "{}/colabsfm_test_{:016x}",
        server_url.trim_end_matches('/'),
        rand::random::<u64>()
    );
    sqlx::Postgres::create_database(&url).await?;
    Ok(url)
}

/// The database file of a `sqlite://path` (or `sqlite:path`) URL; `None` for an in-memory
/// database or another scheme.
pub fn database_path(url: &str) -> Option<std::path::PathBuf> {
    let path = url
        .strip_prefix("sqlite://")
        .or_else(|| url.strip_prefix("sqlite:"))?;
    let path = path.split('?').next().unwrap_or(path);
    (!path.starts_with(':')).then(|| std::path::PathBuf::from(path))
}

impl Store {
    /// Opens the database at `url` and applies pending migrations: `sqlite://path` (created
    /// when missing, owner-only) or `sqlite::memory:` in WAL mode with foreign keys on, or a
    /// PostgreSQL server (`postgres://user@host:port/db`), whose database must exist.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        match Backend::of_url(url) {
            Some(Backend::Sqlite) => Self::open_sqlite(url).await,
            Some(Backend::Postgres) => Self::open_postgres(url).await,
            None => Err(StoreError::Url(url.to_string())),
        }
    }

    async fn open_sqlite(url: &str) -> Result<Self, StoreError> {
        if let Some(path) = database_path(url) {
            create_private(&path)?;
        }
        let opts = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(opts)
            .await?;
        sqlx::migrate!("../migrations").run(&pool).await?;
        Ok(Self {
            pool: Pool::Sqlite(pool),
            objects: None,
        })
    }

    /// Several processes may open one PostgreSQL database at once: sqlx's migrator holds an
    /// advisory lock while it applies migrations, so they are applied once.
    async fn open_postgres(url: &str) -> Result<Self, StoreError> {
        let opts = PgConnectOptions::from_str(url)?.application_name("colabsfm");
        let pool = PgPoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(opts)
            .await?;
        sqlx::migrate!("../migrations/postgres").run(&pool).await?;
        Ok(Self {
            pool: Pool::Postgres(pool),
            objects: None,
        })
    }

    /// [`Store::open`], with new maps' geometry in the object store `objects` names
    /// (`storage.objects`; empty: in the rows).
    pub async fn open_configured(url: &str, objects: &str) -> Result<Self, StoreError> {
        let objects = match objects {
            "" => None,
            objects_url => Some(Objects::open(objects_url)?),
        };
        Ok(Self::open(url).await?.with_objects(objects))
    }

    /// The store with new maps' geometry kept in `objects` (`storage.objects`); without one,
    /// in the database rows. Maps stored either way stay readable either way: each row says
    /// where its geometry is.
    pub fn with_objects(mut self, objects: Option<Objects>) -> Self {
        self.objects = objects;
        self
    }

    /// The object store map geometry is written to, if any.
    pub fn objects(&self) -> Option<&Objects> {
        self.objects.as_ref()
    }

    /// The object store, for a row that names an object.
    fn objects_for(&self, map_id: &str) -> Result<&Objects, StoreError> {
        self.objects.as_ref().ok_or_else(|| {
            StoreError::Corrupt(format!(
                "map {map_id}'s geometry is in an object store, and none is configured \
                 (storage.objects)"
            ))
        })
    }

    /// Reads a map's encoded geometry from its row's `cloud` or `cloud_object`.
    async fn map_blob(
        &self,
        map_id: &str,
        cloud: Vec<u8>,
        object: Option<String>,
    ) -> Result<Vec<u8>, StoreError> {
        match object {
            None => Ok(cloud),
            Some(key) => self.objects_for(map_id)?.get(&key).await,
        }
    }

    /// Deletes the objects under `maps/` that no row names and that were written more than
    /// `grace` ago (uploads that failed between writing their object and their row; `grace`
    /// must exceed the longest upload). Returns how many were deleted; nothing without an
    /// object store.
    pub async fn sweep_objects(&self, grace: Duration) -> Result<u64, StoreError> {
        let Some(objects) = &self.objects else {
            return Ok(0);
        };
        let before = now_ms() - grace.as_millis() as i64;
        let mut deleted = 0;
        for listed in objects.list("maps").await? {
            if listed.modified_ms >= before {
                continue;
            }
            let named: i64 = on_pool!(self, |pool| sqlx::query_scalar(
                "SELECT COUNT(*) FROM maps WHERE cloud_object = $1"
            )
            .bind(&listed.key)
            .fetch_one(pool)
            .await?);
            if named == 0 {
                objects.delete(&listed.key).await?;
                tracing::info!(object = %listed.key, "deleted an orphan object");
                deleted += 1;
            }
        }
        Ok(deleted)
    }

    /// The SQLite pool (tests that look at or damage the file directly).
    #[cfg(test)]
    fn sqlite_pool(&self) -> &SqlitePool {
        match &self.pool {
            Pool::Sqlite(pool) => pool,
            Pool::Postgres(_) => panic!("a SQLite store was expected"),
        }
    }

    /// The engine this store runs on.
    pub fn backend(&self) -> Backend {
        match self.pool {
            Pool::Sqlite(_) => Backend::Sqlite,
            Pool::Postgres(_) => Backend::Postgres,
        }
    }

    /// On PostgreSQL, the statement that takes a transaction-scoped advisory lock on the key
    /// bound as `$1` (text): concurrent transactions taking the same key run one after another.
    /// SQLite needs none: one transaction writes at a time.
    fn advisory_lock(&self) -> Option<&'static str> {
        match self.backend() {
            Backend::Sqlite => None,
            Backend::Postgres => Some("SELECT pg_advisory_xact_lock(hashtextextended($1, 0))"),
        }
    }

    /// `sqlite` or `postgres` SQL for the statement that differs between the two dialects.
    fn dialect(&self, sqlite: &'static str, postgres: &'static str) -> &'static str {
        match self.backend() {
            Backend::Sqlite => sqlite,
            Backend::Postgres => postgres,
        }
    }

    /// Writes a consistent copy of the whole database to `out` while the store stays in use
    /// (SQLite's `VACUUM INTO`: one read transaction, so the copy is the state at one instant,
    /// compacted). `out` is created owner-only (0600) and must not exist yet, or be empty.
    /// PostgreSQL databases are backed up with `pg_dump` (`deploy/postgres/backup.sh`). With
    /// map geometry in an object store the database alone is not the whole state: refused.
    pub async fn backup(&self, out: &std::path::Path) -> Result<(), StoreError> {
        let Pool::Sqlite(pool) = &self.pool else {
            return Err(StoreError::Unsupported(
                "admin backup (use pg_dump)",
                Backend::Postgres.as_str(),
            ));
        };
        if self.objects.is_some() {
            return Err(StoreError::Unsupported(
                "admin backup with map geometry in an object store (copy the database with \
                 the server stopped, and the object folder)",
                Backend::Sqlite.as_str(),
            ));
        }
        if std::fs::metadata(out).is_ok_and(|m| m.len() > 0) {
            return Err(StoreError::Conflict(format!(
                "{} exists; a backup never overwrites a file",
                out.display()
            )));
        }
        create_private(out)?;
        let path = out.to_str().ok_or_else(|| {
            StoreError::Conflict(format!("{} is not a UTF-8 path", out.display()))
        })?;
        sqlx::query("VACUUM INTO $1")
            .bind(path)
            .execute(pool)
            .await?;
        Ok(())
    }

    /// Publishes `payload` to the other processes listening on `channel` (PostgreSQL
    /// `NOTIFY`; nothing on SQLite, where no other process shares the store).
    pub async fn announce(&self, channel: &str, payload: &str) -> Result<(), StoreError> {
        if let Pool::Postgres(pool) = &self.pool {
            sqlx::query("SELECT pg_notify($1, $2)")
                .bind(channel)
                .bind(payload)
                .execute(pool)
                .await?;
        }
        Ok(())
    }

    /// A connection listening on `channel` (PostgreSQL `LISTEN`); `None` on SQLite.
    pub async fn listener(
        &self,
        channel: &str,
    ) -> Result<Option<sqlx::postgres::PgListener>, StoreError> {
        let Pool::Postgres(pool) = &self.pool else {
            return Ok(None);
        };
        let mut listener = sqlx::postgres::PgListener::connect_with(pool).await?;
        listener.listen(channel).await?;
        Ok(Some(listener))
    }

    /// Checks that the database answers.
    pub async fn ping(&self) -> Result<(), StoreError> {
        on_pool!(self, |pool| sqlx::query("SELECT 1")
            .execute(pool)
            .await
            .map(|_| ()))?;
        if let Some(objects) = &self.objects {
            objects.ping().await?;
        }
        Ok(())
    }

    /// Checks the stored data's invariants (`colabsfm admin check`, the crash campaign): on
    /// SQLite its integrity and foreign-key checks (PostgreSQL enforces foreign keys on every
    /// write), and on both: every map's geometry decodes to its recorded point count, no
    /// geometry kept for finished jobs, no running job without a lease, no job past its
    /// attempts. Reads every map's geometry once, row by row. Returns the violations (empty:
    /// clean) and what was checked.
    pub async fn check(&self) -> Result<(Vec<String>, Checked), StoreError> {
        let mut bad = Vec::new();
        if let Pool::Sqlite(pool) = &self.pool {
            let integrity: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
                .fetch_all(pool)
                .await?;
            if integrity != ["ok"] {
                bad.extend(
                    integrity
                        .into_iter()
                        .map(|m| format!("integrity_check: {m}")),
                );
            }
            let fk = sqlx::query("PRAGMA foreign_key_check")
                .fetch_all(pool)
                .await?;
            for r in fk {
                let table: String = r.try_get(0)?;
                let parent: String = r.try_get(2)?;
                bad.push(format!(
                    "foreign_key_check: a row of {table} points at a missing {parent}"
                ));
            }
        }
        let mut checked = Checked::default();
        on_pool!(self, |pool| {
            use tokio_stream::StreamExt;
            let mut maps =
                sqlx::query("SELECT id, num_points, cloud, cloud_object FROM maps").fetch(pool);
            while let Some(r) = maps.next().await {
                let r = r?;
                let id: String = r.try_get(0)?;
                let n: i64 = r.try_get(1)?;
                let cloud: Vec<u8> = r.try_get(2)?;
                let object: Option<String> = r.try_get(3)?;
                checked.maps += 1;
                let blob = match self.map_blob(&id, cloud, object).await {
                    Ok(b) => b,
                    Err(e @ (StoreError::Corrupt(_) | StoreError::Objects(_))) => {
                        bad.push(format!("map {id}: {e}"));
                        checked.damaged_maps += 1;
                        continue;
                    }
                    Err(e) => return Err(e),
                };
                let damage = match codec::decode(&blob) {
                    Ok(c) if c.len() as i64 == n => None,
                    Ok(c) => Some(format!("map {id}: {} points stored, {n} recorded", c.len())),
                    Err(e) => Some(format!("map {id}: geometry does not decode: {e}")),
                };
                if let Some(d) = damage {
                    bad.push(d);
                    checked.damaged_maps += 1;
                }
            }
        });
        let orphans: Vec<String> = on_pool!(self, |pool| sqlx::query_scalar(
            "SELECT DISTINCT c.job_id FROM job_clouds c JOIN jobs j ON j.id = c.job_id \
             WHERE j.state IN ('done', 'failed')",
        )
        .fetch_all(pool)
        .await?);
        bad.extend(
            orphans
                .into_iter()
                .map(|j| format!("job {j}: finished, geometry kept")),
        );
        let jobs: Vec<(String, String, i64, i64, Option<i64>)> = on_pool!(self, |pool| {
            sqlx::query_as("SELECT id, state, attempts, max_attempts, lease_until FROM jobs")
                .fetch_all(pool)
                .await?
        });
        for (id, state, attempts, max, lease) in jobs {
            checked.jobs += 1;
            if state == "running" && lease.is_none() {
                bad.push(format!("job {id}: running without a lease"));
            }
            if attempts > max {
                bad.push(format!("job {id}: {attempts} attempts of at most {max}"));
            }
        }
        checked.registrations = on_pool!(self, |pool| {
            sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM registrations")
                .fetch_one(pool)
                .await?
        })
        .try_into()
        .unwrap_or(0);
        Ok((bad, checked))
    }

    /// Closes the pool (waits for connections to be returned).
    pub async fn close(&self) {
        on_pool!(self, |pool| pool.close().await);
    }

    // ---- tenants and keys ----

    pub async fn create_tenant(&self, name: &str) -> Result<Tenant, StoreError> {
        let t = Tenant {
            id: new_id("tn"),
            name: name.to_string(),
            created_at: now_ms(),
        };
        on_pool!(self, |pool| {
            let res = sqlx::query("INSERT INTO tenants (id, name, created_at) VALUES ($1, $2, $3)")
                .bind(&t.id)
                .bind(&t.name)
                .bind(t.created_at)
                .execute(pool)
                .await;
            match res {
                Ok(_) => Ok(t),
                Err(sqlx::Error::Database(e)) if e.is_unique_violation() => Err(
                    StoreError::Conflict(format!("tenant {name:?} already exists")),
                ),
                Err(e) => Err(e.into()),
            }
        })
    }

    pub async fn tenant_by_name(&self, name: &str) -> Result<Option<Tenant>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, Tenant>(
                "SELECT id, name, created_at FROM tenants WHERE name = $1",
            )
            .bind(name)
            .fetch_optional(pool)
            .await?)
        })
    }

    pub async fn list_tenants(&self) -> Result<Vec<Tenant>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, Tenant>(
                "SELECT id, name, created_at FROM tenants ORDER BY name",
            )
            .fetch_all(pool)
            .await?)
        })
    }

    /// Creates an API key for the tenant and returns it (the store keeps only its hash) with
    /// its public id. `expires_at`: milliseconds since the Unix epoch, `None` = never.
    pub async fn create_key(
        &self,
        tenant_id: &str,
        role: Role,
        can_write: bool,
        label: &str,
        expires_at: Option<i64>,
    ) -> Result<NewKey, StoreError> {
        let secret: [u8; 24] = rand::random();
        let key = format!(
            "csfm_{}",
            secret
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect::<String>()
        );
        let id = new_id("key");
        on_pool!(self, |pool| {
            sqlx::query(
            "INSERT INTO api_keys (key_hash, tenant_id, role, label, created_at, id, expires_at, \
             can_write) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
        )
        .bind(hash_key(&key))
        .bind(tenant_id)
        .bind(role.as_str())
        .bind(label)
        .bind(now_ms())
        .bind(&id)
        .bind(expires_at)
        .bind(can_write)
        .execute(pool)
        .await?;
            Ok(NewKey { id, key })
        })
    }

    /// Revokes a key by its id or its plaintext value; true when a key was revoked.
    pub async fn revoke_key(&self, id_or_key: &str) -> Result<bool, StoreError> {
        on_pool!(self, |pool| {
            let r = sqlx::query(
            "UPDATE api_keys SET revoked = TRUE WHERE (id = $1 OR key_hash = $2) AND NOT revoked",
        )
        .bind(id_or_key)
        .bind(hash_key(id_or_key))
        .execute(pool)
        .await?;
            Ok(r.rows_affected() > 0)
        })
    }

    /// Every key (never its secret), by tenant name then creation; one tenant's when given.
    pub async fn list_keys(&self, tenant_id: Option<&str>) -> Result<Vec<KeyInfo>, StoreError> {
        // Keys created in one millisecond are listed in insertion order.
        let sql = self.dialect(
            "SELECT k.id, t.name, k.role, k.label, k.created_at, k.expires_at, k.revoked, \
             k.can_write FROM api_keys k JOIN tenants t ON t.id = k.tenant_id \
             WHERE $1 IS NULL OR k.tenant_id = $1 ORDER BY t.name, k.created_at, k.rowid",
            "SELECT k.id, t.name, k.role, k.label, k.created_at, k.expires_at, k.revoked, \
             k.can_write FROM api_keys k JOIN tenants t ON t.id = k.tenant_id \
             WHERE $1::TEXT IS NULL OR k.tenant_id = $1 ORDER BY t.name, k.created_at, k.ord",
        );
        on_pool!(self, |pool| {
            let rows = sqlx::query(sql).bind(tenant_id).fetch_all(pool).await?;
            rows.into_iter()
                .map(|r| {
                    let role: String = r.try_get(2)?;
                    Ok(KeyInfo {
                        id: r.try_get(0)?,
                        tenant: r.try_get(1)?,
                        role: Role::parse(&role).ok_or_else(|| {
                            StoreError::Corrupt(format!("API key with unknown role {role:?}"))
                        })?,
                        label: r.try_get(3)?,
                        created_at: r.try_get(4)?,
                        expires_at: r.try_get(5)?,
                        revoked: r.try_get(6)?,
                        can_write: r.try_get(7)?,
                    })
                })
                .collect()
        })
    }

    /// The principal of a key; None for unknown, revoked or expired keys.
    pub async fn authenticate(&self, key: &str) -> Result<Option<Principal>, StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
            "SELECT k.tenant_id, t.name, k.role, k.can_write FROM api_keys k \
             JOIN tenants t ON t.id = k.tenant_id \
             WHERE k.key_hash = $1 AND NOT k.revoked AND (k.expires_at IS NULL OR k.expires_at > $2)",
        )
        .bind(hash_key(key))
        .bind(now_ms())
        .fetch_optional(pool)
        .await?;
            let Some(row) = row else { return Ok(None) };
            let role: String = row.try_get(2)?;
            Ok(Some(Principal {
                tenant_id: row.try_get(0)?,
                tenant_name: row.try_get(1)?,
                role: Role::parse(&role).ok_or_else(|| {
                    StoreError::Corrupt(format!("API key with unknown role {role:?}"))
                })?,
                can_write: row.try_get(3)?,
            }))
        })
    }

    /// The tenant owning the object with this id, if any (operators' reads across tenants).
    pub async fn owner_of(&self, object: Object, id: &str) -> Result<Option<String>, StoreError> {
        on_pool!(self, |pool| {
            let sql = sqlx::AssertSqlSafe(format!(
                "SELECT tenant_id FROM {} WHERE id = $1",
                object.table()
            ));
            Ok(sqlx::query_scalar(sql)
                .bind(id)
                .fetch_optional(pool)
                .await?)
        })
    }

    /// What the tenant stores now.
    pub async fn usage(&self, tenant_id: &str) -> Result<Usage, StoreError> {
        on_pool!(self, |pool| { usage_in!(pool, tenant_id).await })
    }

    // ---- maps ----

    /// Stores a map (and its idempotency key, when it has one, in the same transaction). With
    /// an object store the geometry is written there first, and deleted again when the row is
    /// not stored (over quota, a taken idempotency key, an error).
    pub async fn insert_map(&self, m: NewMap<'_>) -> Result<Inserted, StoreError> {
        let id = new_id("map");
        let blob = codec::encode(m.cloud);
        let Some(objects) = &self.objects else {
            return self.insert_map_row(&m, &id, &blob, None).await;
        };
        let key = objects::map_key(m.tenant_id, &id);
        objects.put(&key, blob.clone()).await?;
        let inserted = self.insert_map_row(&m, &id, &blob, Some(&key)).await;
        if !matches!(inserted, Ok(Inserted::Map(_))) {
            if let Err(e) = objects.delete(&key).await {
                tracing::warn!(object = %key, error = %e, "cannot delete the object of a map not stored; the sweeper will");
            }
        }
        inserted
    }

    /// The row of [`Store::insert_map`]: `blob` is the encoded geometry, kept in the row
    /// unless it is the object `object`.
    async fn insert_map_row(
        &self,
        m: &NewMap<'_>,
        id: &str,
        blob: &[u8],
        object: Option<&str>,
    ) -> Result<Inserted, StoreError> {
        // SQLite numbers maps under its write lock; PostgreSQL draws from a sequence.
        let insert = self.dialect(
            "INSERT INTO maps (id, tenant_id, seq, name, format, num_points, num_viewpoints, \
             has_normals, created_at, cloud, descriptor, labels, geo, cloud_object, cloud_bytes, \
             device_frame) \
             VALUES ($1, $2, (SELECT COALESCE(MAX(seq), 0) + 1 FROM maps), $3, $4, $5, $6, $7, \
             $8, $9, $10, $11, $12, $13, $14, $15)",
            "INSERT INTO maps (id, tenant_id, seq, name, format, num_points, num_viewpoints, \
             has_normals, created_at, cloud, descriptor, labels, geo, cloud_object, cloud_bytes, \
             device_frame) \
             VALUES ($1, $2, nextval('map_seq'), $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, \
             $13, $14, $15)",
        );
        let in_row: &[u8] = if object.is_some() { &[] } else { blob };
        on_pool!(self, |pool| {
            let now = now_ms();
            let mut tx = pool.begin().await?;
            if let Some(lock) = self.advisory_lock() {
                sqlx::query(lock)
                    .bind(format!("maps:{}", m.tenant_id))
                    .execute(&mut *tx)
                    .await?;
            }
            sqlx::query(insert)
                .bind(id)
                .bind(m.tenant_id)
                .bind(m.name)
                .bind(m.format)
                .bind(m.cloud.len() as i64)
                .bind(m.cloud.distinct_viewpoints() as i64)
                .bind(m.cloud.normals().is_some())
                .bind(now)
                .bind(in_row)
                .bind(m.descriptor)
                .bind(m.labels)
                .bind(m.geo)
                .bind(object)
                .bind(blob.len() as i64)
                .bind(m.device_frame)
                .execute(&mut *tx)
                .await?;
            if let Some((key, digest)) = m.idempotency {
                let r = sqlx::query(
                    "INSERT INTO upload_keys (tenant_id, key, map_id, body_sha256, created_at) \
                 VALUES ($1, $2, $3, $4, $5)",
                )
                .bind(m.tenant_id)
                .bind(key)
                .bind(id)
                .bind(digest)
                .bind(now)
                .execute(&mut *tx)
                .await;
                match r {
                    Ok(_) => {}
                    Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
                        tx.rollback().await?;
                        return match self.upload_key(m.tenant_id, key).await? {
                            Some(k) => Ok(Inserted::KeyTaken(k)),
                            None => Err(StoreError::Conflict(format!(
                                "idempotency key {key:?} is being used by another upload"
                            ))),
                        };
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            // Counted after the insert, in its transaction: SQLite's write lock (or, on
            // PostgreSQL, the tenant's advisory lock) is held, so concurrent uploads of the tenant
            // cannot both fit under the bound.
            let after = usage_in!(&mut *tx, m.tenant_id).await?;
            let before = Usage {
                maps: after.maps.saturating_sub(1),
                stored_bytes: after.stored_bytes.saturating_sub(blob.len() as u64),
            };
            if let Some(bound) = before.exceeded_by(blob.len() as u64, &m.quota) {
                tx.rollback().await?;
                return Ok(Inserted::OverQuota(bound));
            }
            tx.commit().await?;
            self.get_map(m.tenant_id, id)
                .await?
                .map(Inserted::Map)
                .ok_or_else(|| StoreError::Corrupt(format!("map {id} vanished after insert")))
        })
    }

    /// The map an idempotency key of the tenant stored, if any.
    pub async fn upload_key(
        &self,
        tenant_id: &str,
        key: &str,
    ) -> Result<Option<UploadKey>, StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT map_id, body_sha256, merge_job_ids FROM upload_keys \
             WHERE tenant_id = $1 AND key = $2",
            )
            .bind(tenant_id)
            .bind(key)
            .fetch_optional(pool)
            .await?;
            row.map(|r| {
                let jobs: String = r.try_get(2)?;
                Ok(UploadKey {
                    map_id: r.try_get(0)?,
                    body_sha256: r.try_get(1)?,
                    merge_job_ids: serde_json::from_str(&jobs).map_err(|e| {
                        StoreError::Corrupt(format!("upload key {key:?}: merge_job_ids: {e}"))
                    })?,
                })
            })
            .transpose()
        })
    }

    /// Records the automatic-merge jobs of the upload an idempotency key stored, for its
    /// replays.
    pub async fn set_upload_key_jobs(
        &self,
        tenant_id: &str,
        key: &str,
        jobs: &[String],
    ) -> Result<(), StoreError> {
        let json = serde_json::to_string(jobs)
            .map_err(|e| StoreError::Corrupt(format!("cannot serialise job ids: {e}")))?;
        on_pool!(self, |pool| {
            sqlx::query(
                "UPDATE upload_keys SET merge_job_ids = $1 WHERE tenant_id = $2 AND key = $3",
            )
            .bind(json)
            .bind(tenant_id)
            .bind(key)
            .execute(pool)
            .await?;
            Ok(())
        })
    }

    pub async fn get_map(&self, tenant_id: &str, id: &str) -> Result<Option<MapMeta>, StoreError> {
        on_pool!(self, |pool| {
            let sql = sqlx::AssertSqlSafe(format!(
                "SELECT {MAP_META_COLUMNS} FROM maps WHERE tenant_id = $1 AND id = $2"
            ));
            Ok(sqlx::query_as::<_, MapMeta>(sql)
                .bind(tenant_id)
                .bind(id)
                .fetch_optional(pool)
                .await?)
        })
    }

    /// The tenant's maps, oldest first.
    pub async fn list_maps(&self, tenant_id: &str) -> Result<Vec<MapMeta>, StoreError> {
        on_pool!(self, |pool| {
            let sql = sqlx::AssertSqlSafe(format!(
                "SELECT {MAP_META_COLUMNS} FROM maps WHERE tenant_id = $1 ORDER BY seq"
            ));
            Ok(sqlx::query_as::<_, MapMeta>(sql)
                .bind(tenant_id)
                .fetch_all(pool)
                .await?)
        })
    }

    /// Up to `limit` of the tenant's maps after sequence number `after` (all when `None`)
    /// that carry every label of `labels` (key, value), oldest first: one page of a
    /// keyset-paginated list.
    pub async fn list_maps_after(
        &self,
        tenant_id: &str,
        after: Option<i64>,
        labels: &[(&str, &str)],
        limit: usize,
    ) -> Result<Vec<MapMeta>, StoreError> {
        // One bound condition per label: the label's value (a JSON string) equals `value`.
        // SQLite takes the key as a JSON path, PostgreSQL as an object key.
        let backend = self.backend();
        let conditions: String = (0..labels.len())
            .map(|k| {
                let (key, value) = (3 + 2 * k, 4 + 2 * k);
                match backend {
                    Backend::Sqlite => format!(" AND json_extract(labels, ${key}) = ${value}"),
                    Backend::Postgres => format!(" AND (labels::jsonb ->> ${key}) = ${value}"),
                }
            })
            .collect();
        let limit_param = 3 + 2 * labels.len();
        let sql = format!(
            "SELECT {MAP_META_COLUMNS} FROM maps WHERE tenant_id = $1 AND seq > $2{conditions} \
             ORDER BY seq LIMIT ${limit_param}"
        );
        on_pool!(self, |pool| {
            let mut q = sqlx::query_as::<_, MapMeta>(sqlx::AssertSqlSafe(sql))
                .bind(tenant_id)
                .bind(after.unwrap_or(i64::MIN));
            for (key, value) in labels {
                let key = match backend {
                    Backend::Sqlite => format!("$.\"{key}\""),
                    Backend::Postgres => key.to_string(),
                };
                q = q.bind(key).bind(*value);
            }
            Ok(q.bind(i64::try_from(limit).unwrap_or(i64::MAX))
                .fetch_all(pool)
                .await?)
        })
    }

    /// Renames a map and/or replaces its labels (JSON object); `None` leaves a field as it
    /// is. Returns the updated map, `None` when the tenant has no such map.
    pub async fn update_map(
        &self,
        tenant_id: &str,
        id: &str,
        name: Option<&str>,
        labels: Option<&str>,
        device_frame: Option<Option<&str>>,
    ) -> Result<Option<MapMeta>, StoreError> {
        on_pool!(self, |pool| {
            let r = sqlx::query(
                "UPDATE maps SET name = COALESCE($1, name), labels = COALESCE($2, labels), \
                 device_frame = CASE WHEN $5 THEN $6 ELSE device_frame END \
             WHERE tenant_id = $3 AND id = $4",
            )
            .bind(name)
            .bind(labels)
            .bind(tenant_id)
            .bind(id)
            .bind(device_frame.is_some())
            .bind(device_frame.flatten())
            .execute(pool)
            .await?;
            if r.rows_affected() == 0 {
                return Ok(None);
            }
            self.get_map(tenant_id, id).await
        })
    }

    /// Number of maps the tenant holds.
    pub async fn count_maps(&self, tenant_id: &str) -> Result<i64, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_scalar("SELECT COUNT(*) FROM maps WHERE tenant_id = $1")
                    .bind(tenant_id)
                    .fetch_one(pool)
                    .await?,
            )
        })
    }

    /// The map's geometry.
    pub async fn load_cloud(
        &self,
        tenant_id: &str,
        id: &str,
    ) -> Result<Option<PointCloud>, StoreError> {
        on_pool!(self, |pool| {
            let row: Option<(Vec<u8>, Option<String>)> = sqlx::query_as(
                "SELECT cloud, cloud_object FROM maps WHERE tenant_id = $1 AND id = $2",
            )
            .bind(tenant_id)
            .bind(id)
            .fetch_optional(pool)
            .await?;
            let Some((cloud, object)) = row else {
                return Ok(None);
            };
            let blob = self.map_blob(id, cloud, object).await?;
            codec::decode(&blob)
                .map(Some)
                .map_err(|e| StoreError::Corrupt(format!("map {id}: {e}")))
        })
    }

    /// The map's prepared cache, None when the map does not exist.
    pub async fn load_prepared(
        &self,
        tenant_id: &str,
        id: &str,
    ) -> Result<Option<StoredPrepared>, StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT prepared_options, prepared FROM maps WHERE tenant_id = $1 AND id = $2",
            )
            .bind(tenant_id)
            .bind(id)
            .fetch_optional(pool)
            .await?;
            row.map(|r| {
                Ok(StoredPrepared {
                    options: r.try_get(0)?,
                    blob: r.try_get(1)?,
                })
            })
            .transpose()
        })
    }

    /// Stores the prepared cache of a map (no-op when the map was deleted meanwhile).
    pub async fn store_prepared(
        &self,
        id: &str,
        options: &str,
        blob: &[u8],
    ) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            sqlx::query("UPDATE maps SET prepared_options = $1, prepared = $2 WHERE id = $3")
                .bind(options)
                .bind(blob)
                .bind(id)
                .execute(pool)
                .await?;
            Ok(())
        })
    }

    /// `(map id, descriptor JSON)` of the tenant's maps, oldest first.
    pub async fn map_descriptors(
        &self,
        tenant_id: &str,
    ) -> Result<Vec<(String, String)>, StoreError> {
        on_pool!(self, |pool| {
            let rows =
                sqlx::query("SELECT id, descriptor FROM maps WHERE tenant_id = $1 ORDER BY seq")
                    .bind(tenant_id)
                    .fetch_all(pool)
                    .await?;
            rows.into_iter()
                .map(|r| Ok((r.try_get(0)?, r.try_get(1)?)))
                .collect()
        })
    }

    /// Deletes a map and (by cascade) its registrations; true when it existed.
    pub async fn delete_map(&self, tenant_id: &str, id: &str) -> Result<bool, StoreError> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            sqlx::query(
            "DELETE FROM registrations WHERE tenant_id = $1 AND (source_map_id = $2 OR target_map_id = $2)",
        )
        .bind(tenant_id)
        .bind(id)
        .execute(&mut *tx)
        .await?;
            let deleted: Option<Option<String>> = sqlx::query_scalar(
                "DELETE FROM maps WHERE tenant_id = $1 AND id = $2 RETURNING cloud_object",
            )
            .bind(tenant_id)
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
            tx.commit().await?;
            // After the row: a failure here leaves an orphan object for the sweeper, never a
            // row without its geometry.
            if let Some(Some(key)) = &deleted {
                if let Err(e) = self.objects_for(id)?.delete(key).await {
                    tracing::warn!(object = %key, error = %e, "cannot delete a map's object; the sweeper will");
                }
            }
            Ok(deleted.is_some())
        })
    }

    // ---- registrations ----

    pub async fn get_registration(
        &self,
        tenant_id: &str,
        id: &str,
    ) -> Result<Option<RegistrationRow>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, RegistrationRow>(
                "SELECT * FROM registrations WHERE tenant_id = $1 AND id = $2",
            )
            .bind(tenant_id)
            .bind(id)
            .fetch_optional(pool)
            .await?)
        })
    }

    /// The graph's input, oldest first: the tenant's registrations between two stored maps that
    /// are accepted or tentative (its edges), or that the gate rejected but that found a
    /// transform (score > 0: its evidence against joins).
    pub async fn graph_registrations(
        &self,
        tenant_id: &str,
    ) -> Result<Vec<RegistrationRow>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, RegistrationRow>(
                "SELECT * FROM registrations WHERE tenant_id = $1 \
             AND (accepted OR tentative OR score > 0) \
             AND source_map_id IS NOT NULL AND target_map_id IS NOT NULL ORDER BY created_at, id",
            )
            .bind(tenant_id)
            .fetch_all(pool)
            .await?)
        })
    }

    /// Counts of all registrations and accepted ones (for metrics/tests).
    pub async fn count_registrations(&self, tenant_id: &str) -> Result<i64, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_scalar("SELECT COUNT(*) FROM registrations WHERE tenant_id = $1")
                    .bind(tenant_id)
                    .fetch_one(pool)
                    .await?,
            )
        })
    }

    // ---- jobs ----

    /// Enqueues a job unless `capacity` queued jobs already wait (checked and inserted
    /// atomically). `clouds` are inline clouds stored with it (slot, cloud).
    pub async fn enqueue_job(
        &self,
        tenant_id: &str,
        kind: JobKind,
        request: &[u8],
        clouds: &[(i64, &PointCloud)],
        max_attempts: u32,
        capacity: Option<Capacity>,
    ) -> Result<Enqueued, StoreError> {
        let queued = self
            .enqueue_in(
                tenant_id,
                kind,
                &[(request, clouds)],
                max_attempts,
                capacity,
            )
            .await?;
        Ok(match queued {
            Enqueued::Job(mut jobs) => match jobs.pop() {
                Some(j) => Enqueued::Job(Box::new(j)),
                None => return Err(StoreError::Corrupt("a queued job vanished".into())),
            },
            Enqueued::Full { capacity, bound } => Enqueued::Full { capacity, bound },
        })
    }

    /// Queues all of `requests` (jobs without inline clouds) or, when they do not fit under
    /// `capacity`, none.
    pub async fn enqueue_jobs(
        &self,
        tenant_id: &str,
        kind: JobKind,
        requests: &[Vec<u8>],
        max_attempts: u32,
        capacity: Option<Capacity>,
    ) -> Result<Enqueued<Vec<JobRow>>, StoreError> {
        let batch: Vec<NewJob<'_>> = requests.iter().map(|r| (r.as_slice(), &[][..])).collect();
        self.enqueue_in(tenant_id, kind, &batch, max_attempts, capacity)
            .await
    }

    /// One transaction: the first insert checks that the whole batch fits (a single statement,
    /// so concurrent enqueues cannot both pass the check), the others follow under its lock.
    async fn enqueue_in(
        &self,
        tenant_id: &str,
        kind: JobKind,
        batch: &[NewJob<'_>],
        max_attempts: u32,
        capacity: Option<Capacity>,
    ) -> Result<Enqueued<Vec<JobRow>>, StoreError> {
        if batch.is_empty() {
            return Ok(Enqueued::Job(Vec::new()));
        }
        let n = batch.len() as i64;
        let (total, per_tenant) = capacity.map_or((i64::MAX, i64::MAX), |c| {
            (
                i64::try_from(c.total).unwrap_or(i64::MAX),
                i64::try_from(c.per_tenant).unwrap_or(i64::MAX),
            )
        });
        let now = now_ms();
        let ids: Vec<String> = batch.iter().map(|_| new_id("job")).collect();
        // The first insert checks the bounds for the whole batch. SQLite generates the map
        // columns from the request; PostgreSQL stores them with the insert (the migration says
        // why), and takes the queue's advisory lock first, as its statements do not lock the
        // table they count.
        // Parameters: $1 id, $2 tenant, $3 kind, $4 request, $5 max attempts, $6 now, and in
        // the first insert $7 the batch size, $8 the total bound, $9 the tenant's bound. The
        // bounds count queued jobs of the batch's kind: automatic merges (`JobKind::Merge`,
        // enqueued without bounds) never crowd out requested registrations.
        let (first, rest) = match self.backend() {
            Backend::Sqlite => (
                "INSERT INTO jobs (id, tenant_id, kind, state, request, attempts, max_attempts, \
                 created_at, updated_at) \
                 SELECT $1, $2, $3, 'queued', $4, 0, $5, $6, $6 \
                 WHERE (SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND kind = $3) \
                 + $7 <= $8 \
                 AND (SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND kind = $3 \
                      AND tenant_id = $2) + $7 <= $9",
                "INSERT INTO jobs (id, tenant_id, kind, state, request, attempts, max_attempts, \
                 created_at, updated_at) VALUES ($1, $2, $3, 'queued', $4, 0, $5, $6, $6)",
            ),
            Backend::Postgres => (
                "INSERT INTO jobs (id, tenant_id, kind, state, request, attempts, max_attempts, \
                 created_at, updated_at, source_map_id, target_map_id) \
                 SELECT $1, $2, $3, 'queued', $4, 0, $5, $6, $6, \
                 convert_from($4, 'UTF8')::jsonb ->> 'source_map_id', \
                 convert_from($4, 'UTF8')::jsonb ->> 'target_map_id' \
                 WHERE (SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND kind = $3) \
                 + $7 <= $8 \
                 AND (SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND kind = $3 \
                      AND tenant_id = $2) + $7 <= $9",
                "INSERT INTO jobs (id, tenant_id, kind, state, request, attempts, max_attempts, \
                 created_at, updated_at, source_map_id, target_map_id) \
                 VALUES ($1, $2, $3, 'queued', $4, 0, $5, $6, $6, \
                 convert_from($4, 'UTF8')::jsonb ->> 'source_map_id', \
                 convert_from($4, 'UTF8')::jsonb ->> 'target_map_id')",
            ),
        };
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            if let Some(lock) = self.advisory_lock() {
                sqlx::query(lock).bind("queue").execute(&mut *tx).await?;
            }
            for (k, ((request, clouds), id)) in batch.iter().zip(&ids).enumerate() {
                let insert = |sql| {
                    sqlx::query(sql)
                        .bind(id)
                        .bind(tenant_id)
                        .bind(kind.as_str())
                        .bind(*request)
                        .bind(i64::from(max_attempts))
                        .bind(now)
                };
                let r = if k == 0 {
                    insert(first)
                        .bind(n)
                        .bind(total)
                        .bind(per_tenant)
                        .execute(&mut *tx)
                        .await?
                } else {
                    insert(rest).execute(&mut *tx).await?
                };
                if r.rows_affected() == 0 {
                    // Which bound: the tenant's when it alone is over.
                    let tenant_queued: i64 = sqlx::query_scalar(
                        "SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND tenant_id = $1",
                    )
                    .bind(tenant_id)
                    .fetch_one(&mut *tx)
                    .await?;
                    tx.rollback().await?;
                    let (capacity, bound) = match capacity {
                        Some(c) if tenant_queued + n > per_tenant => {
                            (c.per_tenant, QueueBound::Tenant)
                        }
                        Some(c) => (c.total, QueueBound::Total),
                        None => (0, QueueBound::Total),
                    };
                    return Ok(Enqueued::Full { capacity, bound });
                }
                for (slot, cloud) in clouds.iter() {
                    sqlx::query("INSERT INTO job_clouds (job_id, slot, cloud) VALUES ($1, $2, $3)")
                        .bind(id)
                        .bind(slot)
                        .bind(codec::encode(cloud))
                        .execute(&mut *tx)
                        .await?;
                }
            }
            tx.commit().await?;
            let mut jobs = Vec::with_capacity(ids.len());
            for id in &ids {
                jobs.push(self.get_job_any(id).await?.ok_or_else(|| {
                    StoreError::Corrupt(format!("job {id} vanished after insert"))
                })?);
            }
            Ok(Enqueued::Job(jobs))
        })
    }

    /// Claims a queued job (or a running one whose lease expired): marks it running with a
    /// lease until `now + lease` and counts the attempt. Fair between tenants: the job of the
    /// tenant with the fewest jobs running now; among those, of the tenant served longest ago
    /// (the smallest latest `claim_seq`: round-robin over tenants with queued work, also when
    /// a single worker leaves none running between claims); then the oldest job. One tenant's
    /// backlog of N jobs delays another tenant's job by at most one job per worker.
    ///
    /// A running job whose lease expired after its last attempt (its process died each time:
    /// a job that crashes the server is not retried forever) becomes failed instead.
    ///
    /// On PostgreSQL several processes claim from one queue: the candidate row is locked with
    /// `FOR UPDATE SKIP LOCKED`, so two claims never take one job and neither waits for the
    /// other's row.
    pub async fn claim_job(&self, lease: Duration) -> Result<Option<JobRow>, StoreError> {
        // `$2` is now: the update time and the lease bound for expiry and for counting.
        macro_rules! claim_sql {
            ($lock:literal) => {
                concat!(
                    "UPDATE jobs SET state = 'running', lease_until = $1, \
                     attempts = attempts + 1, updated_at = $2, \
                     claim_seq = (SELECT COALESCE(MAX(claim_seq), 0) + 1 FROM jobs) \
                     WHERE id = (SELECT j.id FROM jobs j WHERE j.state = 'queued' \
                                 OR (j.state = 'running' AND j.lease_until < $2) \
                                 ORDER BY (SELECT COUNT(*) FROM jobs r \
                                           WHERE r.tenant_id = j.tenant_id \
                                           AND r.state = 'running' AND r.lease_until >= $2), \
                                          COALESCE((SELECT MAX(r.claim_seq) FROM jobs r \
                                                    WHERE r.tenant_id = j.tenant_id), 0), \
                                          j.created_at, j.id LIMIT 1",
                    $lock,
                    ") RETURNING *"
                )
            };
        }
        let claim = self.dialect(claim_sql!(""), claim_sql!(" FOR UPDATE SKIP LOCKED"));
        let now = now_ms();
        let until = now + lease.as_millis() as i64;
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            fail_spent!(
                tx,
                now,
                Some(now),
                "lease expired on the last attempt (the process running it stopped)",
            )
            .await?;
            let claimed = sqlx::query_as::<_, JobRow>(claim)
                .bind(until)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
            tx.commit().await?;
            Ok(claimed)
        })
    }

    /// Extends a running job's lease, while the claim that counted `attempt` holds it.
    pub async fn extend_lease(
        &self,
        id: &str,
        attempt: i64,
        lease: Duration,
    ) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            let now = now_ms();
            sqlx::query(
            "UPDATE jobs SET lease_until = $1, updated_at = $2 WHERE id = $3 AND state = 'running' \
             AND attempts = $4",
        )
        .bind(now + lease.as_millis() as i64)
        .bind(now)
        .bind(id)
        .bind(attempt)
        .execute(pool)
        .await?;
            Ok(())
        })
    }

    /// The inline clouds of a job, by slot.
    pub async fn job_clouds(&self, job_id: &str) -> Result<Vec<(i64, PointCloud)>, StoreError> {
        on_pool!(self, |pool| {
            let rows =
                sqlx::query("SELECT slot, cloud FROM job_clouds WHERE job_id = $1 ORDER BY slot")
                    .bind(job_id)
                    .fetch_all(pool)
                    .await?;
            rows.into_iter()
                .map(|r| {
                    let slot: i64 = r.try_get(0)?;
                    let blob: Vec<u8> = r.try_get(1)?;
                    let cloud = codec::decode(&blob).map_err(|e| {
                        StoreError::Corrupt(format!("job {job_id} cloud {slot}: {e}"))
                    })?;
                    Ok((slot, cloud))
                })
                .collect()
        })
    }

    /// Stores the registration and marks the job done, in one transaction, if the job is still
    /// running the claim that counted `attempt`. A job that is no longer running (re-queued at
    /// shutdown) or was claimed again after its lease expired (by this or another replica) is not
    /// touched and nothing is stored; returns false then, so a slow worker can never add a second
    /// registration for one job. Registrations naming a map deleted meanwhile are stored without
    /// it.
    pub async fn complete_job(
        &self,
        job_id: &str,
        attempt: i64,
        reg: &RegistrationRow,
    ) -> Result<bool, StoreError> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            let r = sqlx::query(
            "UPDATE jobs SET state = 'done', registration_id = $1, lease_until = NULL, error = '', \
             updated_at = $2 WHERE id = $3 AND state = 'running' AND attempts = $4",
        )
        .bind(&reg.id)
        .bind(now_ms())
        .bind(job_id)
        .bind(attempt)
        .execute(&mut *tx)
        .await?;
            if r.rows_affected() == 0 {
                tx.rollback().await?;
                return Ok(false);
            }
            let mut source = reg.source_map_id.clone();
            let mut target = reg.target_map_id.clone();
            for side in [&mut source, &mut target] {
                if let Some(id) = side.as_ref() {
                    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM maps WHERE id = $1")
                        .bind(id)
                        .fetch_one(&mut *tx)
                        .await?;
                    if n == 0 {
                        *side = None;
                    }
                }
            }
            // A registration whose map vanished cannot be a graph edge.
            let both_kept = source.is_some() == reg.source_map_id.is_some()
                && target.is_some() == reg.target_map_id.is_some();
            let accepted = reg.accepted && both_kept;
            let tentative = reg.tentative && both_kept;
            bind_registration!(
                sqlx::query(registration_insert!()),
                reg,
                &source,
                &target,
                accepted,
                tentative
            )
            .execute(&mut *tx)
            .await?;
            sqlx::query("DELETE FROM job_clouds WHERE job_id = $1")
                .bind(job_id)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            Ok(true)
        })
    }

    /// Stores a loop closure ([`Origin::Closure`]) unless it does not name both maps, one of
    /// them no longer exists, or a row with its id is stored already: a closure's id is derived from
    /// the upload and the pair (`crate::closure`), so two workers that close the same loop
    /// store it once. Returns whether it was stored.
    pub async fn insert_closure(&self, reg: &RegistrationRow) -> Result<bool, StoreError> {
        let (Some(source), Some(target)) = (&reg.source_map_id, &reg.target_map_id) else {
            return Ok(false);
        };
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            let n: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM maps WHERE tenant_id = $1 AND (id = $2 OR id = $3)",
            )
            .bind(&reg.tenant_id)
            .bind(source)
            .bind(target)
            .fetch_one(&mut *tx)
            .await?;
            if n < 2 {
                tx.rollback().await?;
                return Ok(false);
            }
            let r = bind_registration!(
                sqlx::query(concat!(
                    registration_insert!(),
                    " ON CONFLICT (id) DO NOTHING"
                )),
                reg,
                source,
                target,
                reg.accepted,
                reg.tentative
            )
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// The (source, target) maps of every loop closure a tenant has tried, kept or not.
    pub async fn closure_pairs(
        &self,
        tenant_id: &str,
    ) -> Result<Vec<(String, String)>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, (String, String)>(
                "SELECT source_map_id, target_map_id FROM registrations WHERE tenant_id = $1 \
                 AND origin = 'closure' AND source_map_id IS NOT NULL AND target_map_id IS NOT NULL",
            )
            .bind(tenant_id)
            .fetch_all(pool)
            .await?)
        })
    }

    /// Queued or running jobs that register the stored map `map_id` as their source.
    pub async fn pending_jobs_of_source(
        &self,
        tenant_id: &str,
        map_id: &str,
    ) -> Result<i64, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_scalar(
                "SELECT COUNT(*) FROM jobs WHERE tenant_id = $1 AND source_map_id = $2 \
                 AND state IN ('queued', 'running')",
            )
            .bind(tenant_id)
            .bind(map_id)
            .fetch_one(pool)
            .await?)
        })
    }

    /// Records a failed attempt: back to queued while attempts remain and `retry`, else failed.
    /// Like [`Store::complete_job`], only the claim that counted `attempt` may: a worker whose
    /// lease was taken over does not touch the job another worker now runs.
    pub async fn fail_job(
        &self,
        job_id: &str,
        attempt: i64,
        error: &str,
        retry: bool,
    ) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            sqlx::query(
                "UPDATE jobs SET state = CASE WHEN $1 AND attempts < max_attempts THEN 'queued' \
             ELSE 'failed' END, error = $2, lease_until = NULL, updated_at = $3 \
             WHERE id = $4 AND state = 'running' AND attempts = $5",
            )
            .bind(retry)
            .bind(error)
            .bind(now_ms())
            .bind(job_id)
            .bind(attempt)
            .execute(&mut *tx)
            .await?;
            // A job that will not run again keeps no geometry.
            sqlx::query(
                "DELETE FROM job_clouds WHERE job_id = $1 \
             AND (SELECT state FROM jobs WHERE id = $1) = 'failed'",
            )
            .bind(job_id)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            Ok(())
        })
    }

    /// Puts a running job back in the queue without counting the attempt (shutdown).
    pub async fn requeue_job(&self, job_id: &str) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            sqlx::query(self.dialect(
                "UPDATE jobs SET state = 'queued', lease_until = NULL, \
                 attempts = MAX(attempts - 1, 0), updated_at = $1 \
                 WHERE id = $2 AND state = 'running'",
                "UPDATE jobs SET state = 'queued', lease_until = NULL, \
                 attempts = GREATEST(attempts - 1, 0), updated_at = $1 \
                 WHERE id = $2 AND state = 'running'",
            ))
            .bind(now_ms())
            .bind(job_id)
            .execute(pool)
            .await?;
            Ok(())
        })
    }

    /// Re-queues every running job (at start-up of the only process using this SQLite file,
    /// nothing can still be running them) that has attempts left; one whose last attempt was
    /// interrupted fails, so a job that kills the process is not run at every start. Returns
    /// how many were re-queued.
    ///
    /// On PostgreSQL other processes may be running those jobs, so nothing is re-queued here:
    /// a job whose process died is claimed again when its lease expires ([`Store::claim_job`]).
    pub async fn requeue_all_running(&self) -> Result<u64, StoreError> {
        if self.backend() == Backend::Postgres {
            return Ok(0);
        }
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            let now = now_ms();
            fail_spent!(tx, now, None, "the process stopped during its last attempt",).await?;
            let r = sqlx::query(
            "UPDATE jobs SET state = 'queued', lease_until = NULL, updated_at = $1 WHERE state = 'running'",
        )
        .bind(now)
        .execute(&mut *tx)
        .await?;
            tx.commit().await?;
            Ok(r.rows_affected())
        })
    }

    pub async fn get_job(&self, tenant_id: &str, id: &str) -> Result<Option<JobRow>, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_as::<_, JobRow>("SELECT * FROM jobs WHERE tenant_id = $1 AND id = $2")
                    .bind(tenant_id)
                    .bind(id)
                    .fetch_optional(pool)
                    .await?,
            )
        })
    }

    async fn get_job_any(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_as::<_, JobRow>("SELECT * FROM jobs WHERE id = $1")
                    .bind(id)
                    .fetch_optional(pool)
                    .await?,
            )
        })
    }

    /// Up to `limit` jobs matching `filter`, newest first (by creation time, then id), after
    /// the job `after` = (created_at, id) of that order: one page of a keyset-paginated list.
    pub async fn list_jobs(
        &self,
        filter: &JobFilter<'_>,
        after: Option<(i64, &str)>,
        limit: usize,
    ) -> Result<Vec<JobRow>, StoreError> {
        // Parameters are numbered in the order they are bound below.
        let mut conditions = String::from("1 = 1");
        let mut n = 0;
        let mut param = || {
            n += 1;
            format!("${n}")
        };
        if filter.tenant_id.is_some() {
            conditions.push_str(&format!(" AND tenant_id = {}", param()));
        }
        if filter.state.is_some() {
            conditions.push_str(&format!(" AND state = {}", param()));
        }
        if filter.map_id.is_some() {
            let m = param();
            conditions.push_str(&format!(
                " AND (source_map_id = {m} OR target_map_id = {m})"
            ));
        }
        if after.is_some() {
            let (a, b) = (param(), param());
            conditions.push_str(&format!(" AND (created_at, id) < ({a}, {b})"));
        }
        let limit_param = param();
        let sql = format!(
            "SELECT * FROM jobs WHERE {conditions} ORDER BY created_at DESC, id DESC \
             LIMIT {limit_param}"
        );
        on_pool!(self, |pool| {
            let mut q = sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(sql));
            if let Some(t) = filter.tenant_id {
                q = q.bind(t);
            }
            if let Some(s) = filter.state {
                q = q.bind(s.as_str());
            }
            if let Some(m) = filter.map_id {
                q = q.bind(m);
            }
            if let Some((created_at, id)) = after {
                q = q.bind(created_at).bind(id);
            }
            Ok(q.bind(i64::try_from(limit).unwrap_or(i64::MAX))
                .fetch_all(pool)
                .await?)
        })
    }

    /// `(queued, running)` job counts.
    pub async fn job_counts(&self) -> Result<(i64, i64), StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT COUNT(*) FILTER (WHERE state = 'queued'), \
             COUNT(*) FILTER (WHERE state = 'running') FROM jobs",
            )
            .fetch_one(pool)
            .await?;
            Ok((row.try_get(0)?, row.try_get(1)?))
        })
    }

    /// Total maps and registrations in the store (for /metrics).
    pub async fn totals(&self) -> Result<(i64, i64), StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT (SELECT COUNT(*) FROM maps), (SELECT COUNT(*) FROM registrations)",
            )
            .fetch_one(pool)
            .await?;
            Ok((row.try_get(0)?, row.try_get(1)?))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    async fn mem() -> Store {
        Store::open("sqlite::memory:").await.unwrap()
    }

    /// A new object store in a folder of its own (left in the temporary directory).
    fn objects() -> Objects {
        let dir = tempfile::tempdir().unwrap().keep();
        Objects::open(&format!("file://{}", dir.join("objects").display())).unwrap()
    }

    /// The stores a backend-neutral test runs on: SQLite in memory with geometry in the rows
    /// and with it in an object folder, a fresh PostgreSQL database (geometry in an object
    /// folder) when [`TEST_POSTGRES_ENV`] names a server, and SQLite with geometry in an S3
    /// bucket when [`objects::TEST_S3_ENV`] names one.
    async fn stores() -> Vec<Store> {
        let mut all = vec![mem().await, mem().await.with_objects(Some(objects()))];
        if let Ok(bucket) = std::env::var(objects::TEST_S3_ENV) {
            let url = format!("{bucket}/store-{:016x}", rand::random::<u64>());
            all.push(mem().await.with_objects(Some(Objects::open(&url).unwrap())));
        }
        if let Ok(server) = std::env::var(TEST_POSTGRES_ENV) {
            let url = create_test_database(&server).await.unwrap();
            all.push(
                Store::open(&url)
                    .await
                    .unwrap()
                    .with_objects(Some(objects())),
            );
        }
        all
    }

    fn cloud(n: usize) -> PointCloud {
        let p: Vec<_> = (0..n).map(|i| Point3::new(i as f64, 0.5, -1.0)).collect();
        PointCloud::without_viewpoints(p).unwrap()
    }

    /// Stores `cloud` as map `name` of `tenant_id`, with no key, labels or quota.
    async fn stored_map(s: &Store, tenant_id: &str, name: &str, cloud: &PointCloud) -> MapMeta {
        let Inserted::Map(m) = s
            .insert_map(NewMap {
                tenant_id,
                name,
                format: "ply",
                cloud,
                descriptor: "[]",
                labels: "{}",
                geo: None,
                device_frame: None,
                idempotency: None,
                quota: MapQuota::NONE,
            })
            .await
            .unwrap()
        else {
            panic!("no key, no quota: always stored")
        };
        m
    }

    fn cap(total: usize, per_tenant: usize) -> Capacity {
        Capacity { total, per_tenant }
    }

    #[tokio::test]
    async fn one_tenant_cannot_fill_the_queue_and_batches_fit_whole_or_not_at_all() {
        for s in stores().await {
            let a = s.create_tenant("a").await.unwrap();
            let b = s.create_tenant("b").await.unwrap();
            let c = Some(cap(5, 3));
            let three = vec![b"{}".to_vec(); 3];
            assert!(matches!(
                s.enqueue_jobs(&a.id, JobKind::Register, &three, 2, c).await.unwrap(),
                Enqueued::Job(jobs) if jobs.len() == 3
            ));
            // A's fourth job is over its own bound; B still has room.
            let e = s
                .enqueue_job(&a.id, JobKind::Register, b"{}", &[], 2, c)
                .await
                .unwrap();
            assert!(matches!(
                e,
                Enqueued::Full {
                    capacity: 3,
                    bound: QueueBound::Tenant
                }
            ));
            // Three more of B's would pass B's bound of 3 but not the total of 5: none is queued.
            let e = s
                .enqueue_jobs(&b.id, JobKind::Register, &three, 2, c)
                .await
                .unwrap();
            assert!(matches!(
                e,
                Enqueued::Full {
                    capacity: 5,
                    bound: QueueBound::Total
                }
            ));
            assert_eq!(s.job_counts().await.unwrap(), (3, 0));
            let two = vec![b"{}".to_vec(); 2];
            assert!(matches!(
                s.enqueue_jobs(&b.id, JobKind::Register, &two, 2, c).await.unwrap(),
                Enqueued::Job(jobs) if jobs.len() == 2
            ));
            assert_eq!(s.job_counts().await.unwrap(), (5, 0));
        }
    }

    #[tokio::test]
    async fn claims_go_to_the_tenant_with_the_fewest_running_jobs() {
        for s in stores().await {
            let a = s.create_tenant("a").await.unwrap();
            let b = s.create_tenant("b").await.unwrap();
            let lease = Duration::from_secs(30);
            let flood = vec![b"{}".to_vec(); 4];
            s.enqueue_jobs(&a.id, JobKind::Register, &flood, 2, None)
                .await
                .unwrap();
            let first = s.claim_job(lease).await.unwrap().unwrap();
            assert_eq!(first.tenant_id, a.id);
            // B's job, queued after all of A's, goes before A's remaining ones.
            s.enqueue_job(&b.id, JobKind::Register, b"{}", &[], 2, None)
                .await
                .unwrap();
            let second = s.claim_job(lease).await.unwrap().unwrap();
            assert_eq!(second.tenant_id, b.id);
            // Both have one running: the tenant served longest ago, A.
            let third = s.claim_job(lease).await.unwrap().unwrap();
            assert_eq!(third.tenant_id, a.id);
        }
    }

    /// With one worker, nothing runs between claims: tenants with queued work are still served
    /// in turn (round-robin by their latest claim), not first-in-first-out.
    #[tokio::test]
    async fn one_worker_serves_tenants_in_turn() {
        for s in stores().await {
            let a = s.create_tenant("a").await.unwrap();
            let b = s.create_tenant("b").await.unwrap();
            let lease = Duration::from_secs(30);
            let flood = vec![b"{}".to_vec(); 5];
            s.enqueue_jobs(&a.id, JobKind::Merge, &flood, 2, None)
                .await
                .unwrap();
            let mut order = Vec::new();
            for k in 0..7 {
                if k == 1 {
                    let two = vec![b"{}".to_vec(); 2];
                    s.enqueue_jobs(&b.id, JobKind::Register, &two, 2, None)
                        .await
                        .unwrap();
                }
                let j = s.claim_job(lease).await.unwrap().unwrap();
                order.push(if j.tenant_id == a.id { 'a' } else { 'b' });
                s.fail_job(&j.id, j.attempts, "finished", false)
                    .await
                    .unwrap();
            }
            assert_eq!(order.iter().collect::<String>(), "ababaaa");
            assert!(s.claim_job(lease).await.unwrap().is_none());
        }
    }

    /// Jobs list newest first, a page at a time, filtered by tenant, state and map (read from
    /// the stored request), and a page token skips exactly the jobs already listed.
    #[tokio::test]
    async fn jobs_list_by_tenant_state_and_map() {
        for s in stores().await {
            let a = s.create_tenant("a").await.unwrap();
            let b = s.create_tenant("b").await.unwrap();
            let req = |src: &str, dst: &str| {
                format!(r#"{{"source_map_id":"{src}","target_map_id":"{dst}"}}"#).into_bytes()
            };
            let batch = vec![req("m1", "m2"), req("m3", "m1"), req("m3", "m2")];
            s.enqueue_jobs(&a.id, JobKind::Register, &batch, 2, None)
                .await
                .unwrap();
            s.enqueue_job(&b.id, JobKind::Register, b"{}", &[], 2, None)
                .await
                .unwrap();
            let claimed = s.claim_job(Duration::from_secs(30)).await.unwrap().unwrap();
            let of_a = JobFilter {
                tenant_id: Some(&a.id),
                ..JobFilter::default()
            };
            let all = s.list_jobs(&of_a, None, 10).await.unwrap();
            assert_eq!(all.len(), 3);
            assert!(all
                .windows(2)
                .all(|w| (w[0].created_at, &w[0].id) > (w[1].created_at, &w[1].id)));
            let with_m1 = JobFilter {
                map_id: Some("m1"),
                ..of_a
            };
            let mut ids: Vec<_> = s
                .list_jobs(&with_m1, None, 10)
                .await
                .unwrap()
                .into_iter()
                .map(|j| (j.source_map_id.unwrap(), j.target_map_id.unwrap()))
                .collect();
            ids.sort();
            assert_eq!(
                ids,
                [("m1".into(), "m2".into()), ("m3".into(), "m1".into())]
            );
            let running = JobFilter {
                state: Some(JobState::Running),
                ..JobFilter::default()
            };
            let r = s.list_jobs(&running, None, 10).await.unwrap();
            assert_eq!(r.len(), 1);
            assert_eq!(r[0].id, claimed.id);
            // Every tenant's, two pages of two.
            let everyone = JobFilter::default();
            let p1 = s.list_jobs(&everyone, None, 2).await.unwrap();
            let last = p1.last().unwrap();
            let p2 = s
                .list_jobs(&everyone, Some((last.created_at, &last.id)), 2)
                .await
                .unwrap();
            assert_eq!(p2.len(), 2);
            let mut seen: Vec<_> = p1.iter().chain(&p2).map(|j| j.id.clone()).collect();
            seen.sort();
            seen.dedup();
            assert_eq!(seen.len(), 4);
        }
    }

    /// A new store's folder and database files are its owner's only.
    #[cfg(unix)]
    #[tokio::test]
    async fn a_new_store_is_private() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        let db = data.join("colabsfm.db");
        let s = Store::open(&format!("sqlite://{}", db.display()))
            .await
            .unwrap();
        s.create_tenant("t").await.unwrap();
        let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&data), 0o700);
        let wal = data.join("colabsfm.db-wal");
        for f in [db.clone(), wal] {
            assert_eq!(mode(&f), 0o600, "{}", f.display());
        }
    }

    /// A database written before migration 0002 opens, gains the `candidates` column and keeps
    /// its registrations, which read as having no candidates.
    #[tokio::test]
    async fn registrations_from_before_candidates_survive_the_migration() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("v1.db").display());
        {
            let opts = SqliteConnectOptions::from_str(&url)
                .unwrap()
                .create_if_missing(true);
            let pool = SqlitePool::connect_with(opts).await.unwrap();
            sqlx::migrate!("../migrations")
                .run_to(1, &pool)
                .await
                .unwrap();
            sqlx::query("INSERT INTO tenants (id, name, created_at) VALUES ('t', 'old', 1)")
                .execute(&pool)
                .await
                .unwrap();
            sqlx::query(
                "INSERT INTO registrations (id, tenant_id, origin, mode, method, model_version, \
                 scale, qw, qx, qy, qz, tx, ty, tz, correspondences, inliers, inlier_ratio, \
                 overlap, accepted, reason, source_points, target_points, timings, created_at) \
                 VALUES ('r', 't', 'request', 'sim3', 'fpfh', 'v', 2.0, 1, 0, 0, 0, 1, 2, 3, \
                 10, 5, 0.5, 0.4, 0, 'inline', 100, 200, '[]', 7)",
            )
            .execute(&pool)
            .await
            .unwrap();
            pool.close().await;
        }
        let s = Store::open(&url).await.unwrap();
        let r = s.get_registration("t", "r").await.unwrap().expect("kept");
        assert_eq!((r.scale, r.tz, r.inliers), (2.0, 3.0, 5));
        assert_eq!(r.candidates, "[]");
        assert_eq!(
            (r.origin, r.mode, r.method.encode().as_str()),
            (Origin::Request, Mode::Sim3, "fpfh")
        );
    }

    #[tokio::test]
    async fn keys_are_hashed_and_scoped() {
        let s = mem().await;
        let a = s.create_tenant("a").await.unwrap();
        assert!(matches!(
            s.create_tenant("a").await,
            Err(StoreError::Conflict(_))
        ));
        let key = s
            .create_key(&a.id, Role::Operator, false, "ops", None)
            .await
            .unwrap()
            .key;
        let p = s.authenticate(&key).await.unwrap().unwrap();
        assert_eq!(
            (p.tenant_id.as_str(), p.role, p.can_write),
            (a.id.as_str(), Role::Operator, false)
        );
        let granted = s
            .create_key(&a.id, Role::Operator, true, "ops-rw", None)
            .await
            .unwrap();
        let p = s.authenticate(&granted.key).await.unwrap().unwrap();
        assert!(p.can_write);
        let listed = s.list_keys(None).await.unwrap();
        assert_eq!(
            listed.iter().map(|k| k.can_write).collect::<Vec<_>>(),
            [false, true]
        );
        assert!(s.authenticate("csfm_wrong").await.unwrap().is_none());
        let stored: String = sqlx::query_scalar("SELECT key_hash FROM api_keys")
            .fetch_one(s.sqlite_pool())
            .await
            .unwrap();
        assert_ne!(stored, key);
        assert!(s.revoke_key(&key).await.unwrap());
        assert!(s.authenticate(&key).await.unwrap().is_none());
        assert!(!s.revoke_key(&key).await.unwrap(), "already revoked");
    }

    /// An operator key made before migration 0006 loses its writes; a user key keeps them.
    #[tokio::test]
    async fn old_operator_keys_become_read_only() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("v5.db").display());
        {
            let opts = SqliteConnectOptions::from_str(&url)
                .unwrap()
                .create_if_missing(true);
            let pool = SqlitePool::connect_with(opts).await.unwrap();
            sqlx::migrate!("../migrations")
                .run_to(5, &pool)
                .await
                .unwrap();
            sqlx::query("INSERT INTO tenants (id, name, created_at) VALUES ('t', 'old', 1)")
                .execute(&pool)
                .await
                .unwrap();
            for (hash, role) in [
                (hash_key("csfm_op"), "operator"),
                (hash_key("csfm_u"), "user"),
            ] {
                sqlx::query(
                    "INSERT INTO api_keys (key_hash, tenant_id, role, label, created_at) \
                     VALUES (?, 't', ?, '', 1)",
                )
                .bind(hash)
                .bind(role)
                .execute(&pool)
                .await
                .unwrap();
            }
            pool.close().await;
        }
        let s = Store::open(&url).await.unwrap();
        let op = s.authenticate("csfm_op").await.unwrap().unwrap();
        let user = s.authenticate("csfm_u").await.unwrap().unwrap();
        assert_eq!((op.role, op.can_write), (Role::Operator, false));
        assert_eq!((user.role, user.can_write), (Role::User, true));
    }

    /// Quotas hold in the inserting transaction: the map that would exceed one is not stored,
    /// other tenants are not affected, and a deletion frees its share.
    #[tokio::test]
    async fn map_quota_is_enforced_per_tenant() {
        for s in stores().await {
            let a = s.create_tenant("a").await.unwrap();
            let b = s.create_tenant("b").await.unwrap();
            let c = cloud(50);
            let bytes = codec::encode(&c).len() as u64;
            let insert = |tenant: String, quota: MapQuota| {
                let (s, c) = (&s, &c);
                async move {
                    s.insert_map(NewMap {
                        tenant_id: &tenant,
                        name: "m",
                        format: "ply",
                        cloud: c,
                        descriptor: "[]",
                        labels: "{}",
                        geo: None,
                        device_frame: None,
                        idempotency: None,
                        quota,
                    })
                    .await
                    .unwrap()
                }
            };
            let two = MapQuota {
                max_maps: 2,
                max_stored_bytes: u64::MAX,
            };
            let mut first = None;
            for _ in 0..2 {
                let Inserted::Map(m) = insert(a.id.clone(), two).await else {
                    panic!("under the quota")
                };
                first.get_or_insert(m.id);
            }
            assert!(matches!(
                insert(a.id.clone(), two).await,
                Inserted::OverQuota(QuotaBound::Maps { limit: 2 })
            ));
            assert_eq!(
                s.count_maps(&a.id).await.unwrap(),
                2,
                "refused map not stored"
            );
            assert!(matches!(insert(b.id.clone(), two).await, Inserted::Map(_)));
            let used = s.usage(&a.id).await.unwrap();
            assert_eq!(
                used,
                Usage {
                    maps: 2,
                    stored_bytes: 2 * bytes
                }
            );
            let tight = MapQuota {
                max_maps: 10,
                max_stored_bytes: 3 * bytes - 1,
            };
            assert_eq!(
                match insert(a.id.clone(), tight).await {
                    Inserted::OverQuota(b) => b,
                    other => panic!("{other:?}"),
                },
                QuotaBound::StoredBytes {
                    limit: 3 * bytes - 1,
                    used: 2 * bytes,
                    needed: bytes
                }
            );
            assert!(s
                .delete_map(&a.id, first.as_deref().unwrap())
                .await
                .unwrap());
            assert!(matches!(
                insert(a.id.clone(), tight).await,
                Inserted::Map(_)
            ));
            assert_eq!(
                s.owner_of(Object::Map, first.as_deref().unwrap())
                    .await
                    .unwrap(),
                None
            );
        }
    }

    /// `check` is clean on a consistent store and names a corrupt map and geometry kept for a
    /// finished job; a failed job's geometry is removed.
    #[tokio::test]
    async fn check_finds_violations() {
        let s = mem().await;
        let a = s.create_tenant("a").await.unwrap();
        let c = cloud(20);
        let m = stored_map(&s, &a.id, "m", &c).await;
        let Enqueued::Job(j) = s
            .enqueue_job(&a.id, JobKind::Register, b"{}", &[(0, &c)], 1, None)
            .await
            .unwrap()
        else {
            panic!("queued")
        };
        let (bad, checked) = s.check().await.unwrap();
        assert!(bad.is_empty(), "{bad:?}");
        assert_eq!((checked.maps, checked.jobs), (1, 1));
        let claimed = s.claim_job(Duration::from_secs(30)).await.unwrap().unwrap();
        assert_eq!(claimed.id, j.id);
        s.fail_job(&j.id, claimed.attempts, "boom", true)
            .await
            .unwrap();
        assert!(
            s.job_clouds(&j.id).await.unwrap().is_empty(),
            "failed: no geometry kept"
        );
        sqlx::query("INSERT INTO job_clouds (job_id, slot, cloud) VALUES (?, 0, x'00')")
            .bind(&j.id)
            .execute(s.sqlite_pool())
            .await
            .unwrap();
        sqlx::query("UPDATE maps SET cloud = x'0102' WHERE id = ?")
            .bind(&m.id)
            .execute(s.sqlite_pool())
            .await
            .unwrap();
        let (bad, checked) = s.check().await.unwrap();
        assert_eq!(bad.len(), 2, "{bad:?}");
        assert_eq!(
            checked.damaged_maps, 1,
            "the map's row, not the job's geometry"
        );
        assert!(!checked.only_damaged_maps(&bad));
        assert!(
            bad[0].contains(&m.id) && bad[0].contains("does not decode"),
            "{bad:?}"
        );
        assert!(bad[1].contains("finished, geometry kept"), "{bad:?}");
    }

    /// A job whose process died on its last attempt fails instead of running forever.
    #[tokio::test]
    async fn a_job_that_keeps_dying_fails() {
        let s = mem().await;
        let a = s.create_tenant("a").await.unwrap();
        s.enqueue_job(&a.id, JobKind::Register, b"{}", &[], 2, None)
            .await
            .unwrap();
        let short = Duration::from_millis(1);
        for attempt in 1..=2 {
            let j = s.claim_job(short).await.unwrap().expect("claimable");
            assert_eq!(j.attempts, attempt);
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert!(s.claim_job(short).await.unwrap().is_none());
        // The same at start-up: a job interrupted on its last attempt is not re-queued.
        s.enqueue_job(&a.id, JobKind::Register, b"{}", &[], 1, None)
            .await
            .unwrap();
        s.claim_job(Duration::from_secs(60))
            .await
            .unwrap()
            .expect("claimable");
        assert_eq!(s.requeue_all_running().await.unwrap(), 0);
        assert!(s.claim_job(short).await.unwrap().is_none());
        let (bad, checked) = s.check().await.unwrap();
        assert!(bad.is_empty(), "{bad:?}");
        assert_eq!(checked.jobs, 2);
        let states: Vec<String> = sqlx::query_scalar("SELECT state FROM jobs")
            .fetch_all(s.sqlite_pool())
            .await
            .unwrap();
        assert_eq!(states, ["failed", "failed"]);
    }

    #[tokio::test]
    async fn keys_have_ids_expire_and_rotate() {
        for s in stores().await {
            let a = s.create_tenant("a").await.unwrap();
            let b = s.create_tenant("b").await.unwrap();
            let old = s
                .create_key(&a.id, Role::User, true, "old", None)
                .await
                .unwrap();
            // Rotation: a second key is valid alongside the first until the first is revoked.
            let new = s
                .create_key(&a.id, Role::User, true, "new", None)
                .await
                .unwrap();
            let expired = s
                .create_key(&b.id, Role::User, true, "gone", Some(now_ms() - 1))
                .await
                .unwrap();
            let later = s
                .create_key(&b.id, Role::User, true, "later", Some(now_ms() + 3_600_000))
                .await
                .unwrap();
            assert!(s.authenticate(&old.key).await.unwrap().is_some());
            assert!(s.authenticate(&new.key).await.unwrap().is_some());
            assert!(s.authenticate(&expired.key).await.unwrap().is_none());
            assert!(s.authenticate(&later.key).await.unwrap().is_some());
            // Revoked by id; the listing shows ids, never secrets.
            assert!(s.revoke_key(&old.id).await.unwrap());
            assert!(s.authenticate(&old.key).await.unwrap().is_none());
            assert!(s.authenticate(&new.key).await.unwrap().is_some());
            let all = s.list_keys(None).await.unwrap();
            let ids: Vec<&str> = all.iter().map(|k| k.id.as_str()).collect();
            assert_eq!(
                ids,
                [
                    old.id.as_str(),
                    new.id.as_str(),
                    expired.id.as_str(),
                    later.id.as_str()
                ]
            );
            assert!(all[0].revoked && !all[1].revoked);
            assert_eq!(all[2].tenant, "b");
            assert!(all.iter().all(|k| !k.id.contains(&old.key[5..])));
            assert_eq!(s.list_keys(Some(&b.id)).await.unwrap().len(), 2);
        }
    }

    #[tokio::test]
    async fn maps_stored_before_the_compact_codec_still_load() {
        let s = mem().await;
        let a = s.create_tenant("a").await.unwrap();
        // Coordinates that f32 cannot hold: version 2 would round them, version 1 keeps them.
        let p: Vec<_> = (0..50)
            .map(|i| Point3::new(1.0e5 + i as f64 * 0.1234567891, 0.1, -1.0 / 3.0))
            .collect();
        let v = vec![Point3::new(0.3, 0.2, 7.0); 50];
        let c = PointCloud::new(p, v, None).unwrap();
        let m = stored_map(&s, &a.id, "old", &c).await;
        let v2 = s.load_cloud(&a.id, &m.id).await.unwrap().unwrap();
        assert_ne!(v2, c, "version 2 is lossy for these coordinates");
        // The row as an older server wrote it.
        sqlx::query("UPDATE maps SET cloud = ? WHERE id = ?")
            .bind(codec::encode_v1(&c))
            .bind(&m.id)
            .execute(s.sqlite_pool())
            .await
            .unwrap();
        assert_eq!(s.load_cloud(&a.id, &m.id).await.unwrap().unwrap(), c);
        let (problems, checked) = s.check().await.unwrap();
        assert!(problems.is_empty(), "{problems:?}");
        assert_eq!(checked.maps, 1);
    }

    #[tokio::test]
    async fn maps_and_queue() {
        for s in stores().await {
            let a = s.create_tenant("a").await.unwrap();
            let b = s.create_tenant("b").await.unwrap();
            let c = cloud(5);
            let m = stored_map(&s, &a.id, "m", &c).await;
            assert_eq!(m.num_points, 5);
            assert_eq!(s.load_cloud(&a.id, &m.id).await.unwrap().unwrap(), c);
            assert!(s.load_cloud(&b.id, &m.id).await.unwrap().is_none());
            assert!(!s.delete_map(&b.id, &m.id).await.unwrap());

            for _ in 0..2 {
                let e = s
                    .enqueue_job(
                        &a.id,
                        JobKind::Register,
                        b"{}",
                        &[(0, &c)],
                        2,
                        Some(cap(2, 2)),
                    )
                    .await
                    .unwrap();
                assert!(matches!(e, Enqueued::Job(_)));
            }
            let e = s
                .enqueue_job(&a.id, JobKind::Register, b"{}", &[], 2, Some(cap(2, 9)))
                .await
                .unwrap();
            assert!(matches!(
                e,
                Enqueued::Full {
                    capacity: 2,
                    bound: QueueBound::Total
                }
            ));
            let j = s.claim_job(Duration::from_secs(30)).await.unwrap().unwrap();
            assert_eq!((j.state, j.attempts), (JobState::Running, 1));
            assert_eq!(s.job_clouds(&j.id).await.unwrap().len(), 1);
            s.fail_job(&j.id, j.attempts, "boom", true).await.unwrap();
            assert_eq!(
                s.get_job(&a.id, &j.id).await.unwrap().unwrap().state,
                JobState::Queued
            );
            assert_eq!(s.job_counts().await.unwrap(), (2, 0));
            assert!(s.delete_map(&a.id, &m.id).await.unwrap());
            assert_eq!(s.count_maps(&a.id).await.unwrap(), 0);
        }
    }

    /// With an object store the geometry is written before its row and deleted after it; a
    /// map refused over quota leaves no object; rows stored before keep their geometry in the
    /// row and stay readable; a missing object is a violation `check` names; the sweeper
    /// deletes objects no row names once they are older than the grace, and only those.
    #[tokio::test]
    async fn geometry_in_an_object_store_never_dangles() {
        for base in stores().await {
            let in_rows = base.clone().with_objects(None);
            let t = base.create_tenant("acme").await.unwrap();
            let old = stored_map(&in_rows, &t.id, "old", &cloud(40)).await;
            let s = match base.objects() {
                Some(_) => base.clone(),
                None => base.clone().with_objects(Some(objects())),
            };
            let o = s.objects().unwrap().clone();
            let m = stored_map(&s, &t.id, "new", &cloud(50)).await;
            let key = objects::map_key(&t.id, &m.id);
            assert!(!o.get(&key).await.unwrap().is_empty());
            assert_eq!(s.load_cloud(&t.id, &m.id).await.unwrap().unwrap().len(), 50);
            assert_eq!(
                s.load_cloud(&t.id, &old.id).await.unwrap().unwrap().len(),
                40
            );
            let usage = s.usage(&t.id).await.unwrap();
            assert_eq!(
                usage.stored_bytes,
                (old.stored_bytes + m.stored_bytes) as u64
            );
            assert!(m.stored_bytes > 0);

            // Over quota: refused, and its object is gone again.
            let quota = MapQuota {
                max_maps: 2,
                max_stored_bytes: u64::MAX,
            };
            let refused = s
                .insert_map(NewMap {
                    tenant_id: &t.id,
                    name: "third",
                    format: "ply",
                    cloud: &cloud(10),
                    descriptor: "[]",
                    labels: "{}",
                    geo: None,
                    device_frame: None,
                    idempotency: None,
                    quota,
                })
                .await
                .unwrap();
            assert!(matches!(refused, Inserted::OverQuota(_)));
            assert_eq!(o.list("maps").await.unwrap().len(), 1);

            // An orphan (an upload that died between object and row) is swept after the grace.
            let orphan = objects::map_key(&t.id, "map_orphan");
            o.put(&orphan, vec![0]).await.unwrap();
            assert_eq!(s.sweep_objects(Duration::from_secs(3600)).await.unwrap(), 0);
            tokio::time::sleep(Duration::from_millis(20)).await;
            assert_eq!(s.sweep_objects(Duration::from_millis(1)).await.unwrap(), 1);
            assert_eq!(
                o.list("maps").await.unwrap().len(),
                1,
                "the map's own object stays"
            );
            assert!(s.check().await.unwrap().0.is_empty());

            // A missing object is named by check, and loading it is an error, not a panic.
            o.delete(&key).await.unwrap();
            let (bad, _) = s.check().await.unwrap();
            assert!(
                bad.iter()
                    .any(|b| b.contains(&m.id) && b.contains("missing")),
                "{bad:?}"
            );
            assert!(matches!(
                s.load_cloud(&t.id, &m.id).await,
                Err(StoreError::Corrupt(_))
            ));
            // Without the object store configured, the row still says where its geometry is.
            assert!(matches!(
                in_rows.load_cloud(&t.id, &m.id).await,
                Err(StoreError::Corrupt(_))
            ));
            o.put(&key, codec::encode(&cloud(50))).await.unwrap();

            // Deleting the map deletes its object after the row.
            assert!(s.delete_map(&t.id, &m.id).await.unwrap());
            assert!(o.list("maps").await.unwrap().is_empty());
            assert!(s.delete_map(&t.id, &old.id).await.unwrap());
        }
    }

    /// Only the claim that is current finishes a job: after a lease expires and the job is
    /// claimed again, the first worker's lease renewal, failure and result change nothing, and
    /// the second worker's result is the one registration stored.
    #[tokio::test]
    async fn only_the_current_claim_finishes_a_job() {
        for s in stores().await {
            let t = s.create_tenant("acme").await.unwrap();
            s.enqueue_job(&t.id, JobKind::Register, b"{}", &[], 3, None)
                .await
                .unwrap();
            let first = s
                .claim_job(Duration::from_millis(1))
                .await
                .unwrap()
                .unwrap();
            tokio::time::sleep(Duration::from_millis(5)).await;
            let second = s.claim_job(Duration::from_secs(60)).await.unwrap().unwrap();
            assert_eq!((first.id.as_str(), first.attempts), (second.id.as_str(), 1));
            assert_eq!(second.attempts, 2);
            let row = |id: &str| RegistrationRow {
                id: id.into(),
                ..RegistrationRow::unregistered(
                    &t.id,
                    Origin::Request,
                    Mode::Sim3,
                    RecordedMethod::new(model::registration::method::Method::Fpfh),
                    String::new(),
                )
            };
            let stale = s.get_job(&t.id, &first.id).await.unwrap().unwrap();
            s.extend_lease(&first.id, first.attempts, Duration::from_secs(3600))
                .await
                .unwrap();
            s.fail_job(&first.id, first.attempts, "stale", true)
                .await
                .unwrap();
            assert!(!s
                .complete_job(&first.id, first.attempts, &row("reg_stale"))
                .await
                .unwrap());
            let now = s.get_job(&t.id, &first.id).await.unwrap().unwrap();
            assert_eq!(now.state, JobState::Running);
            assert_eq!(
                now.lease_until, stale.lease_until,
                "the stale renewal is ignored"
            );
            assert!(now.error.is_empty(), "{}", now.error);
            assert!(s
                .complete_job(&second.id, second.attempts, &row("reg_current"))
                .await
                .unwrap());
            let done = s.get_job(&t.id, &first.id).await.unwrap().unwrap();
            assert_eq!(done.state, JobState::Done);
            assert_eq!(done.registration_id.as_deref(), Some("reg_current"));
            assert_eq!(s.count_registrations(&t.id).await.unwrap(), 1);
        }
    }

    /// A loop closure is stored once by its id, only while both its maps exist, and is listed
    /// by `closure_pairs` whether kept or not; `pending_jobs_of_source` counts the queued and
    /// running jobs of a source map.
    #[tokio::test]
    async fn closures_are_stored_once_and_only_between_existing_maps() {
        for s in stores().await {
            let t = s.create_tenant("acme").await.unwrap();
            let a = stored_map(&s, &t.id, "a", &cloud(10)).await;
            let b = stored_map(&s, &t.id, "b", &cloud(10)).await;
            let closure = |id: &str, source: &str, target: &str, accepted: bool| RegistrationRow {
                id: id.into(),
                source_map_id: Some(source.into()),
                target_map_id: Some(target.into()),
                accepted,
                reason: "loop closure: test".into(),
                ..RegistrationRow::unregistered(
                    &t.id,
                    Origin::Closure,
                    Mode::Sim3,
                    RecordedMethod::new(model::registration::method::Method::Auto),
                    String::new(),
                )
            };
            assert!(s
                .insert_closure(&closure("clo_1", &b.id, &a.id, true))
                .await
                .unwrap());
            assert!(!s
                .insert_closure(&closure("clo_1", &b.id, &a.id, true))
                .await
                .unwrap());
            assert!(!s
                .insert_closure(&closure("clo_2", &b.id, "map_gone", false))
                .await
                .unwrap());
            assert!(s
                .insert_closure(&closure("clo_3", &a.id, &b.id, false))
                .await
                .unwrap());
            let mut pairs = s.closure_pairs(&t.id).await.unwrap();
            pairs.sort();
            let mut want = vec![(b.id.clone(), a.id.clone()), (a.id.clone(), b.id.clone())];
            want.sort();
            assert_eq!(pairs, want);
            let stored = s.get_registration(&t.id, "clo_1").await.unwrap().unwrap();
            assert_eq!(stored.origin, Origin::Closure);
            assert!(stored.accepted);
            assert_eq!(s.count_registrations(&t.id).await.unwrap(), 2);

            assert_eq!(s.pending_jobs_of_source(&t.id, &b.id).await.unwrap(), 0);
            let request = format!(
                r#"{{"source_map_id": "{}", "target_map_id": "{}"}}"#,
                b.id, a.id
            );
            s.enqueue_job(&t.id, JobKind::Register, request.as_bytes(), &[], 3, None)
                .await
                .unwrap();
            assert_eq!(s.pending_jobs_of_source(&t.id, &b.id).await.unwrap(), 1);
            assert_eq!(s.pending_jobs_of_source(&t.id, &a.id).await.unwrap(), 0);
            let job = s.claim_job(Duration::from_secs(60)).await.unwrap().unwrap();
            assert_eq!(
                s.pending_jobs_of_source(&t.id, &b.id).await.unwrap(),
                1,
                "running"
            );
            s.fail_job(&job.id, job.attempts, "no", false)
                .await
                .unwrap();
            assert_eq!(
                s.pending_jobs_of_source(&t.id, &b.id).await.unwrap(),
                0,
                "failed"
            );
        }
    }
}
