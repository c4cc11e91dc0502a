//! The service core shared by the REST and gRPC front ends, one file per use case:
//! [`maps`] (upload, read, delete, automatic merge), [`registrations`] (register requests through
//! the persistent job queue, jobs) and [`graph`] (the merged-map graph, its event stream and
//! merged clouds), with [`paging`] shared by the list calls and [`peers`] carrying events between
//! replicas that share a PostgreSQL database. This
//! file holds the shared state, authentication and graph-change events.
//!
//! Front ends only translate between their wire format and these calls; every check (auth,
//! tenant scoping, limits, validation) lives here so both answer the same way.

mod graph;
mod maps;
mod paging;
pub mod peers;
mod registrations;

pub(crate) use graph::TenantGraph;
pub use graph::{watch_graph, ExportEncoding, ExportFrame};
pub use maps::{
    check_device_frame, parse_bool, parse_device_frame, parse_geo, parse_labels, upload_too_large,
    BodySize, Labels, UploadInput,
};
pub use registrations::{RegisterInput, RegisterJob, RegisterOutcome, Side};

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use model::registration::method::{Method, ResolvedMethod, Unavailable};
use tokio::sync::{broadcast, Notify};

use crate::config::Config;
use crate::domain::{Object, Principal, Role};
use crate::error::ApiError;
use crate::metrics::Metrics;
use crate::prepared::PreparedMaps;
use crate::rate::RateLimiter;
use crate::store::{Backend, MapQuota, Store};

/// The tenants a read covers ([`App::tenant_scope`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TenantScope {
    One(String),
    /// Every tenant (operator keys only).
    All,
}

/// What a graph event reports: a change of a tenant's graph, or (first event of a watch) the
/// graph as it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChangeKind {
    Snapshot,
    MapAdded,
    MapUpdated,
    MapDeleted,
    RegistrationAdded,
}

impl ChangeKind {
    /// The name `WatchGraph` events carry.
    pub fn as_str(self) -> &'static str {
        match self {
            ChangeKind::Snapshot => "snapshot",
            ChangeKind::MapAdded => "map_added",
            ChangeKind::MapUpdated => "map_updated",
            ChangeKind::MapDeleted => "map_deleted",
            ChangeKind::RegistrationAdded => "registration_added",
        }
    }

    /// The kind named `s` (as [`ChangeKind::as_str`] writes it).
    pub fn parse(s: &str) -> Option<Self> {
        [
            ChangeKind::Snapshot,
            ChangeKind::MapAdded,
            ChangeKind::MapUpdated,
            ChangeKind::MapDeleted,
            ChangeKind::RegistrationAdded,
        ]
        .into_iter()
        .find(|k| k.as_str() == s)
    }
}

/// A change of a tenant's graph.
#[derive(Debug, Clone)]
pub struct GraphChange {
    pub tenant_id: String,
    pub kind: ChangeKind,
    pub map_id: String,
    pub registration_id: String,
}

/// Shared state of a running server.
pub struct AppState {
    // The configuration, the store and the counters are read everywhere; the rest is
    // machinery that only `app/` touches, and its methods offer what other modules need.
    pub config: Config,
    pub store: Store,
    pub metrics: Metrics,
    /// Graph changes (for WatchGraph).
    changes: broadcast::Sender<GraphChange>,
    /// Ids of jobs that reached done or failed.
    job_finished: broadcast::Sender<String>,
    /// Wakes idle workers when a job is queued.
    queue_notify: Notify,
    /// Set when shutdown starts: workers stop claiming, readiness fails.
    shutting_down: AtomicBool,
    /// Prepared maps the workers keep in memory (`registration.prepared_cache` of them).
    prepared: PreparedMaps,
    /// The tenants' map descriptors, parsed once (`merge.descriptor_cache` of them).
    descriptors: crate::descriptors::Descriptors,
    /// The tenants' graph rows and regions, kept between builds (`merge.graph_cache` rows).
    graphs: crate::graphs::Graphs,
    /// Jobs the workers of this process are running now.
    running: Mutex<Vec<String>>,
    workers: usize,
    /// Whether the learned matcher could be loaded at start-up.
    network: NetworkStatus,
    /// Becomes true at shutdown: long-lived streams and waits end.
    shutdown: tokio::sync::watch::Sender<bool>,
    /// Uploads being received, parsed or stored (`limits.max_concurrent_uploads` permits): the
    /// bound on the memory uploads hold.
    upload_slots: Arc<tokio::sync::Semaphore>,
    /// Upload slots held per tenant (`limits.max_concurrent_uploads_per_tenant` each).
    tenant_uploads: Arc<Mutex<std::collections::HashMap<String, usize>>>,
    /// Per-tenant request rate (`quota.requests_per_s`, `quota.burst`).
    rate: RateLimiter,
    /// The other replicas sharing the store (PostgreSQL), told of this one's changes.
    peers: peers::Peers,
    /// Per tenant with watchers: the channel its graph publisher sends each event on, once
    /// for all of the tenant's streams ([`graph::watch_graph`]).
    publishers: Mutex<std::collections::HashMap<String, graph::Publisher>>,
}

pub type App = Arc<AppState>;

/// An upload slot ([`AppState::upload_slot`]): one of the server's, and one of its tenant's
/// share, both given back when dropped.
pub struct UploadSlot {
    _permit: tokio::sync::OwnedSemaphorePermit,
    _share: TenantUpload,
}

/// One of a tenant's upload slots; dropping it gives it back.
struct TenantUpload {
    held: Arc<Mutex<std::collections::HashMap<String, usize>>>,
    tenant_id: String,
}

impl Drop for TenantUpload {
    fn drop(&mut self) {
        // The upload's body and cloud go with it (or just went).
        crate::memory::note_freed();
        if let Ok(mut held) = self.held.lock() {
            if let Some(n) = held.get_mut(&self.tenant_id) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    held.remove(&self.tenant_id);
                }
            }
        }
    }
}

/// The learned matcher's availability, read at start-up from the first worker's registrar
/// (the other workers load their own when it is available).
#[derive(Debug, Clone)]
pub struct NetworkStatus {
    /// The loaded model's name (empty when unavailable).
    pub model: String,
    /// The method `auto` stands for (the manifest's `default_method`; `fpfh` without a model).
    pub auto: ResolvedMethod,
    /// Why `network` and `hybrid` cannot run (`None` when they can).
    pub unavailable: Option<String>,
}

impl NetworkStatus {
    /// What `registrar` offers.
    pub fn of(registrar: &model::registration::pipeline::Registrar) -> Self {
        Self {
            model: registrar
                .network()
                .map(|n| n.manifest().name.clone())
                .unwrap_or_default(),
            auto: registrar.auto_method(),
            unavailable: registrar.network_missing().map(str::to_string),
        }
    }

    /// What `method` runs on this server's workers (the rule of [`Method::resolve`]).
    pub fn resolve(&self, method: Method) -> Result<ResolvedMethod, Unavailable> {
        method.resolve(self.auto, self.unavailable.as_deref())
    }
}

impl AppState {
    pub fn new(config: Config, store: Store, network: NetworkStatus) -> App {
        let peers = peers::Peers::new(store.backend() == Backend::Postgres);
        let workers = config.workers();
        let prepared = PreparedMaps::new(config.registration.prepared_cache);
        Arc::new(Self {
            store,
            metrics: Metrics::default(),
            changes: broadcast::channel(1024).0,
            job_finished: broadcast::channel(4096).0,
            queue_notify: Notify::new(),
            shutting_down: AtomicBool::new(false),
            prepared,
            descriptors: crate::descriptors::Descriptors::new(config.merge.descriptor_cache),
            graphs: crate::graphs::Graphs::new(config.merge.graph_cache),
            running: Mutex::new(Vec::new()),
            workers,
            network,
            shutdown: tokio::sync::watch::channel(false).0,
            upload_slots: Arc::new(tokio::sync::Semaphore::new(
                config.limits.max_concurrent_uploads.max(1),
            )),
            tenant_uploads: Arc::new(Mutex::new(Default::default())),
            rate: RateLimiter::new(config.quota.requests_per_s, config.quota.burst),
            peers,
            publishers: Mutex::new(Default::default()),
            config,
        })
    }

    /// Worker threads of this process (`jobs.workers`, or the CPU cores).
    pub fn workers(&self) -> usize {
        self.workers
    }

    /// Whether the learned matcher could be loaded at start-up.
    pub fn network(&self) -> &NetworkStatus {
        &self.network
    }

    /// The prepared maps the workers share.
    pub fn prepared(&self) -> &PreparedMaps {
        &self.prepared
    }

    /// Resolves once a job is queued (or shutdown begins) after this call; a
    /// worker enables it before it claims, so that a job queued in between is not missed.
    pub fn next_queued(&self) -> tokio::sync::futures::Notified<'_> {
        self.queue_notify.notified()
    }

    /// Records that a worker of this process runs job `id` until [`AppState::stopped_running`].
    pub fn started_running(&self, id: &str) {
        if let Ok(mut r) = self.running.lock() {
            r.push(id.to_string());
        }
    }

    /// Job `id` no longer runs here.
    pub fn stopped_running(&self, id: &str) {
        if let Ok(mut r) = self.running.lock() {
            r.retain(|x| x != id);
        }
    }

    /// The jobs the workers of this process are running now.
    pub fn running_jobs(&self) -> Vec<String> {
        self.running.lock().map(|r| r.clone()).unwrap_or_default()
    }

    /// One of the upload slots, for `tenant_id`: 429 when all are taken
    /// (`limits.max_concurrent_uploads`) or the tenant holds its share
    /// (`limits.max_concurrent_uploads_per_tenant`). Taken before the body is read, so a
    /// waiting client's bytes stay in its socket, not in memory; held until it is dropped.
    pub fn upload_slot(&self, tenant_id: &str) -> Result<UploadSlot, ApiError> {
        let limits = &self.config.limits;
        let busy = |message: String| {
            self.metrics.upload_rejected.fetch_add(1, Ordering::Relaxed);
            ApiError::Busy {
                message,
                retry_after_s: self.config.jobs.retry_after_s,
            }
        };
        let permit = self.upload_slots.clone().try_acquire_owned().map_err(|_| {
            busy(format!(
                "too many uploads in progress (limits.max_concurrent_uploads = {})",
                limits.max_concurrent_uploads
            ))
        })?;
        let share = limits
            .max_concurrent_uploads_per_tenant
            .min(limits.max_concurrent_uploads);
        {
            let mut held = self
                .tenant_uploads
                .lock()
                .map_err(|_| ApiError::Internal("the upload slots' lock is poisoned".into()))?;
            let n = held.entry(tenant_id.to_string()).or_insert(0);
            if *n >= share {
                return Err(busy(format!(
                    "this tenant has {share} uploads in progress \
                     (limits.max_concurrent_uploads_per_tenant = {share})"
                )));
            }
            *n += 1;
        }
        let share_guard = TenantUpload {
            held: self.tenant_uploads.clone(),
            tenant_id: tenant_id.to_string(),
        };
        Ok(UploadSlot {
            _permit: permit,
            _share: share_guard,
        })
    }

    pub fn is_shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::SeqCst)
    }

    /// Starts shutdown: refuse new work, end streams and waits, wake idle workers.
    pub fn begin_shutdown(&self) {
        self.shutting_down.store(true, Ordering::SeqCst);
        let _ = self.shutdown.send(true);
        self.queue_notify.notify_waiters();
    }

    /// Resolves once shutdown has begun.
    pub async fn shutdown_started(&self) {
        let mut rx = self.shutdown.subscribe();
        let _ = rx.wait_for(|v| *v).await;
    }

    /// Authenticates an `authorization` header value (`Bearer <key>`).
    pub async fn authenticate(&self, header: Option<&str>) -> Result<Principal, ApiError> {
        let Some(h) = header else {
            return Err(ApiError::Unauthenticated(
                "missing API key (authorization: Bearer <key>)".into(),
            ));
        };
        let key = h
            .strip_prefix("Bearer ")
            .or_else(|| h.strip_prefix("bearer "))
            .map(str::trim)
            .filter(|k| !k.is_empty())
            .ok_or_else(|| {
                ApiError::Unauthenticated("authorization must be 'Bearer <key>'".into())
            })?;
        let p = self
            .store
            .authenticate(key)
            .await?
            .ok_or_else(|| ApiError::Unauthenticated("unknown or revoked API key".into()))?;
        if let Err(wait) = self.rate.check(&p.tenant_id) {
            self.metrics.quota_rejected.fetch_add(1, Ordering::Relaxed);
            return Err(ApiError::Busy {
                message: format!(
                    "tenant {:?} is over its request rate (quota.requests_per_s = {}, \
                     quota.burst = {})",
                    p.tenant_name, self.config.quota.requests_per_s, self.config.quota.burst
                ),
                retry_after_s: wait.as_secs_f64().ceil().max(1.0) as u64,
            });
        }
        Ok(p)
    }

    /// The tenants a list or graph read covers: `tenant` (id or name; empty: the caller's
    /// own, or for operator keys every tenant). Other tenants are for operator keys only;
    /// `what` names the read in the refusal.
    pub async fn tenant_scope(
        &self,
        p: &Principal,
        tenant: &str,
        what: &str,
    ) -> Result<TenantScope, ApiError> {
        Ok(match (tenant, p.role) {
            ("", Role::User) => TenantScope::One(p.tenant_id.clone()),
            (t, Role::User) if t == p.tenant_id || t == p.tenant_name => {
                TenantScope::One(p.tenant_id.clone())
            }
            (_, Role::User) => {
                return Err(ApiError::PermissionDenied(format!(
                    "only operator keys read other tenants' {what}"
                )))
            }
            ("", Role::Operator) => TenantScope::All,
            (t, Role::Operator) => {
                let all = self.store.list_tenants().await?;
                let found = all.into_iter().find(|x| x.id == t || x.name == t);
                TenantScope::One(found.ok_or_else(|| ApiError::not_found("tenant", t))?.id)
            }
        })
    }

    /// The tenant whose object `id` the caller reads: its own, or for operator keys the
    /// object's owner (any tenant). Unknown ids fall back to the caller's tenant, where they
    /// answer 404 like any other.
    pub async fn read_scope(
        &self,
        p: &Principal,
        object: Object,
        id: &str,
    ) -> Result<String, ApiError> {
        if p.role == Role::Operator {
            if let Some(owner) = self.store.owner_of(object, id).await? {
                return Ok(owner);
            }
        }
        Ok(p.tenant_id.clone())
    }

    /// The tenant's map bounds (`quota.max_maps`, `quota.max_stored_bytes`).
    pub fn map_quota(&self) -> MapQuota {
        MapQuota {
            max_maps: self.config.quota.max_maps,
            max_stored_bytes: self.config.quota.max_stored_bytes,
        }
    }

    /// Tells graph watchers of a change, here and on the other replicas.
    pub fn emit(&self, tenant_id: &str, kind: ChangeKind, map_id: &str, registration_id: &str) {
        let change = GraphChange {
            tenant_id: tenant_id.to_string(),
            kind,
            map_id: map_id.to_string(),
            registration_id: registration_id.to_string(),
        };
        self.peers.graph_changed(&change);
        let _ = self.changes.send(change);
    }

    /// Tells waiters that a job finished, here and on the other replicas.
    pub fn job_finished(&self, job_id: &str) {
        self.peers.job_finished(job_id);
        let _ = self.job_finished.send(job_id.to_string());
    }
}

/// 403 unless the key may write (operator keys read every tenant but write only when granted).
pub fn require_write(p: &Principal) -> Result<(), ApiError> {
    if p.can_write {
        return Ok(());
    }
    Err(ApiError::PermissionDenied(match p.role {
        Role::Operator => "operator keys read every tenant but write nothing unless granted \
                           (admin create-key --operator --grant-write)"
            .into(),
        Role::User => {
            "this key is read-only: it cannot upload, delete or register (no writes)".into()
        }
    }))
}
