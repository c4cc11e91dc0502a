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

pub use crate::domain::{JobKind, JobState, Object, Origin, Principal, Role};
pub use jobs::*;
pub use maintenance::*;
pub use maps::*;
pub use objects::Objects;
pub use registrations::*;
pub use tenants::*;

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
/// A job state as an SQL string literal, for `concat!` into a statement: each arm is
/// [`JobState::as_str`] quoted, the one place SQL spells a state (checked against the enum by
/// the test `sql_states_are_the_enum_s`).
macro_rules! sql_state {
    (queued) => {
        "'queued'"
    };
    (running) => {
        "'running'"
    };
    (done) => {
        "'done'"
    };
    (failed) => {
        "'failed'"
    };
}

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
        let pose = PoseColumns::from(&reg.target_from_source);
        let q = &reg.quality;
        $query
            .bind(&reg.id)
            .bind(&reg.tenant_id)
            .bind($source)
            .bind($target)
            .bind(reg.origin.as_str())
            .bind(reg.mode.as_str())
            .bind(reg.method.encode())
            .bind(&reg.model_version)
            .bind(pose.scale)
            .bind(pose.qw)
            .bind(pose.qx)
            .bind(pose.qy)
            .bind(pose.qz)
            .bind(pose.tx)
            .bind(pose.ty)
            .bind(pose.tz)
            .bind(q.correspondences)
            .bind(q.inliers)
            .bind(q.inlier_ratio)
            .bind(q.overlap)
            .bind($accepted)
            .bind(&q.reason)
            .bind(reg.source_points)
            .bind(reg.target_points)
            .bind(reg.timings.to_json())
            .bind(reg.candidates.to_json())
            .bind(reg.created_at)
            .bind(q.score)
            .bind($tentative)
            .bind(q.confidence)
            .bind(q.evidence.to_json())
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
                concat!("UPDATE jobs SET state = ", sql_state!(failed), ", lease_until = NULL, updated_at = $1, \
                 error = $2 WHERE state = ", sql_state!(running), " AND attempts >= max_attempts \
                 AND ($3 IS NULL OR lease_until < $3) RETURNING id"),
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

// The concerns of the store, one file each; declared after the macros above, which they use.
mod jobs;
mod maintenance;
mod maps;
mod registrations;
mod tenants;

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

/// Handle on the database (cheap to clone).
#[derive(Clone)]
pub struct Store {
    pool: Pool,
    /// Where map geometry goes; `None`: in the `maps.cloud` column.
    objects: Option<Objects>,
}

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

    /// Closes the pool (waits for connections to be returned).
    pub async fn close(&self) {
        on_pool!(self, |pool| pool.close().await);
    }

    // ---- tenants and keys ----
}

#[cfg(test)]
pub(crate) mod tests;
