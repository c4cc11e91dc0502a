//! The service core shared by the REST and gRPC front ends: authentication, uploads, maps,
//! registration requests (through the persistent job queue), jobs and the graph.
//!
//! Front ends only translate between their wire format and these calls; every check (auth,
//! tenant scoping, limits, validation) lives here so both answer the same way.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use colabsfm_proto::v1 as pb;
use model::cloud::PointCloud;
use model::prepare::Prepared;
use model::Mode;
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, Notify};

use crate::config::Config;
use crate::convert;
use crate::descriptor::GlobalDescriptor;
use crate::error::ApiError;
use crate::graph::{self, MapGraph};
use crate::ingest::{self, UploadData};
use crate::metrics::Metrics;
use crate::store::{Enqueued, JobRow, MapMeta, NewMap, Principal, Role, Store};

/// A change of a tenant's graph.
#[derive(Debug, Clone)]
pub struct GraphChange {
    pub tenant_id: String,
    /// "map_added", "map_deleted", "registration_added".
    pub kind: &'static str,
    pub map_id: String,
    pub registration_id: String,
}

/// The request stored with a registration job (inline clouds live in `job_clouds`: slot 0 is the
/// source, 1 the target).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisterJob {
    pub source_map_id: Option<String>,
    pub target_map_id: Option<String>,
    pub mode: Mode,
    pub method: String,
    /// "request" or "auto".
    pub origin: String,
}

/// One side of a registration request.
#[derive(Debug)]
pub enum Side {
    Map(String),
    Cloud(PointCloud),
}

/// A registration request, as parsed by a front end.
#[derive(Debug)]
pub struct RegisterInput {
    pub source: Side,
    pub target: Side,
    pub mode: Option<String>,
    pub method: Option<String>,
    pub run_async: bool,
}

/// An upload, as received by a front end.
#[derive(Debug)]
pub struct UploadInput {
    pub name: String,
    pub data: UploadData,
    pub auto_merge: Option<bool>,
}

/// Small FIFO cache of deserialised prepared maps (by map id).
pub struct PreparedCache {
    capacity: usize,
    entries: HashMap<String, Arc<Prepared>>,
    order: VecDeque<String>,
}

impl PreparedCache {
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            entries: HashMap::new(),
            order: VecDeque::new(),
        }
    }
    pub fn get(&self, id: &str) -> Option<Arc<Prepared>> {
        self.entries.get(id).cloned()
    }
    pub fn insert(&mut self, id: &str, p: Arc<Prepared>) {
        if self.capacity == 0 {
            return;
        }
        if self.entries.insert(id.to_string(), p).is_none() {
            self.order.push_back(id.to_string());
        }
        while self.order.len() > self.capacity {
            if let Some(old) = self.order.pop_front() {
                self.entries.remove(&old);
            }
        }
    }
    pub fn remove(&mut self, id: &str) {
        if self.entries.remove(id).is_some() {
            self.order.retain(|x| x != id);
        }
    }
}

/// Shared state of a running server.
pub struct AppState {
    pub config: Config,
    pub store: Store,
    pub metrics: Metrics,
    /// Graph changes (for WatchGraph).
    pub changes: broadcast::Sender<GraphChange>,
    /// Ids of jobs that reached done or failed.
    pub job_finished: broadcast::Sender<String>,
    /// Wakes idle workers when a job is queued.
    pub queue_notify: Notify,
    /// Set when shutdown starts: workers stop claiming, readiness fails.
    pub shutting_down: AtomicBool,
    pub prepared: Mutex<PreparedCache>,
    /// Jobs the workers of this process are running now.
    pub running: Mutex<Vec<String>>,
    pub workers: usize,
    /// Whether the learned matcher could be loaded at start-up.
    pub network: NetworkStatus,
    /// Becomes true at shutdown: long-lived streams and waits end.
    pub shutdown: tokio::sync::watch::Sender<bool>,
}

pub type App = Arc<AppState>;

/// The learned matcher's availability, read at start-up from the first worker's registrar
/// (the other workers load their own when it is available).
#[derive(Debug, Clone)]
pub struct NetworkStatus {
    /// The loaded model's name (empty when unavailable).
    pub model: String,
    /// The method "auto" stands for (the manifest's `default_method`; "fpfh" without a model).
    pub auto: &'static str,
    /// Why "network" and "hybrid" cannot run (`None` when they can).
    pub unavailable: Option<String>,
}

impl NetworkStatus {
    /// What `registrar` offers.
    pub fn of(registrar: &model::pipeline::Registrar) -> Self {
        Self {
            model: registrar
                .network()
                .map(|n| n.manifest().name.clone())
                .unwrap_or_default(),
            auto: registrar.auto_method(),
            unavailable: registrar.network_missing().map(str::to_string),
        }
    }
}

fn valid_method(m: &str) -> bool {
    !m.is_empty()
        && m.len() <= 64
        && m.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

impl AppState {
    pub fn new(config: Config, store: Store, network: NetworkStatus) -> App {
        let workers = config.workers();
        Arc::new(Self {
            config,
            store,
            metrics: Metrics::default(),
            changes: broadcast::channel(1024).0,
            job_finished: broadcast::channel(4096).0,
            queue_notify: Notify::new(),
            shutting_down: AtomicBool::new(false),
            prepared: Mutex::new(PreparedCache::new(64)),
            running: Mutex::new(Vec::new()),
            workers,
            network,
            shutdown: tokio::sync::watch::channel(false).0,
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
        self.store
            .authenticate(key)
            .await?
            .ok_or_else(|| ApiError::Unauthenticated("unknown or revoked API key".into()))
    }

    fn emit(&self, tenant_id: &str, kind: &'static str, map_id: &str, registration_id: &str) {
        let _ = self.changes.send(GraphChange {
            tenant_id: tenant_id.to_string(),
            kind,
            map_id: map_id.to_string(),
            registration_id: registration_id.to_string(),
        });
    }

    // ---- maps ----

    /// Parses, validates and stores an upload, then queues automatic merging.
    pub async fn upload(&self, p: &Principal, input: UploadInput) -> Result<pb::Map, ApiError> {
        let name = input.name.trim().to_string();
        if name.chars().count() > 256 {
            return Err(ApiError::InvalidArgument(
                "map name longer than 256 characters".into(),
            ));
        }
        let bytes = input.data.len() as u64;
        if bytes > self.config.limits.max_upload_bytes {
            self.metrics.upload_rejected.fetch_add(1, Ordering::Relaxed);
            return Err(too_large_upload(bytes, self.config.limits.max_upload_bytes));
        }
        let max_points = self.config.limits.max_points;
        let data = input.data;
        let parsed = tokio::task::spawn_blocking(move || {
            let _span = tracing::info_span!("parse_upload", bytes).entered();
            ingest::parse(&data, max_points).map(|(cloud, format)| {
                let d = GlobalDescriptor::compute(&cloud);
                (cloud, format, d)
            })
        })
        .await
        .map_err(|e| ApiError::Internal(format!("upload parser crashed: {e}")))?;
        let (cloud, format, descriptor) = match parsed {
            Ok(v) => v,
            Err(e) => {
                self.metrics.upload_rejected.fetch_add(1, Ordering::Relaxed);
                return Err(e.into());
            }
        };
        let name = if name.is_empty() {
            format!("map-{}", crate::store::now_ms())
        } else {
            name
        };
        let descriptor_json =
            serde_json::to_string(&descriptor).map_err(|e| ApiError::Internal(e.to_string()))?;
        let meta = self
            .store
            .insert_map(NewMap {
                tenant_id: &p.tenant_id,
                name: &name,
                format,
                cloud: &cloud,
                descriptor: &descriptor_json,
            })
            .await?;
        self.metrics.uploads.fetch_add(1, Ordering::Relaxed);
        self.metrics
            .upload_bytes
            .fetch_add(bytes, Ordering::Relaxed);
        tracing::info!(map_id = %meta.id, tenant = %p.tenant_name, points = meta.num_points, format, "map stored");
        self.emit(&p.tenant_id, "map_added", &meta.id, "");
        let jobs = if input.auto_merge.unwrap_or(self.config.merge.auto) {
            self.queue_auto_merge(p, &meta, &descriptor).await?
        } else {
            Vec::new()
        };
        Ok(convert::map_to_pb(&meta, jobs))
    }

    /// Queues registrations of a new map against candidate maps of its tenant: all of them
    /// while there are at most `merge.all_candidates_up_to`, else the `merge.top_k` nearest by
    /// global descriptor. These jobs are not refused when the queue is full (they are bounded
    /// by K per upload).
    async fn queue_auto_merge(
        &self,
        p: &Principal,
        meta: &MapMeta,
        descriptor: &GlobalDescriptor,
    ) -> Result<Vec<String>, ApiError> {
        let all = self.store.map_descriptors(&p.tenant_id).await?;
        let others: Vec<(String, GlobalDescriptor)> = all
            .into_iter()
            .filter(|(id, _)| id != &meta.id)
            .filter_map(|(id, d)| serde_json::from_str(&d).ok().map(|d| (id, d)))
            .collect();
        let mut candidates: Vec<(f64, String)> = others
            .iter()
            .map(|(id, d)| (descriptor.distance(d), id.clone()))
            .collect();
        if candidates.len() > self.config.merge.all_candidates_up_to {
            candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
            candidates.truncate(self.config.merge.top_k);
        }
        let mode: Mode = self
            .config
            .registration
            .mode
            .parse()
            .map_err(ApiError::Internal)?;
        let mut ids = Vec::new();
        for (_, target) in candidates {
            let job = RegisterJob {
                source_map_id: Some(meta.id.clone()),
                target_map_id: Some(target),
                mode,
                method: self.config.registration.method.clone(),
                origin: "auto".into(),
            };
            let req = serde_json::to_vec(&job).map_err(|e| ApiError::Internal(e.to_string()))?;
            if let Enqueued::Job(j) = self
                .store
                .enqueue_job(
                    &p.tenant_id,
                    "register",
                    &req,
                    &[],
                    self.config.jobs.max_attempts,
                    None,
                )
                .await?
            {
                ids.push(j.id);
            }
        }
        if !ids.is_empty() {
            self.queue_notify.notify_waiters();
            tracing::info!(map_id = %meta.id, jobs = ids.len(), "automatic merge queued");
        }
        Ok(ids)
    }

    pub async fn get_map(&self, p: &Principal, id: &str) -> Result<pb::Map, ApiError> {
        let m = self
            .store
            .get_map(&p.tenant_id, id)
            .await?
            .ok_or_else(|| ApiError::not_found("map", id))?;
        Ok(convert::map_to_pb(&m, Vec::new()))
    }

    pub async fn list_maps(&self, p: &Principal) -> Result<pb::ListMapsResponse, ApiError> {
        let maps = self.store.list_maps(&p.tenant_id).await?;
        Ok(pb::ListMapsResponse {
            maps: maps
                .iter()
                .map(|m| convert::map_to_pb(m, Vec::new()))
                .collect(),
        })
    }

    pub async fn delete_map(
        &self,
        p: &Principal,
        id: &str,
    ) -> Result<pb::DeleteMapResponse, ApiError> {
        if !self.store.delete_map(&p.tenant_id, id).await? {
            return Err(ApiError::not_found("map", id));
        }
        if let Ok(mut c) = self.prepared.lock() {
            c.remove(id);
        }
        tracing::info!(map_id = %id, "map deleted");
        self.emit(&p.tenant_id, "map_deleted", id, "");
        Ok(pb::DeleteMapResponse { deleted: true })
    }

    /// The map's points as a binary PLY (points, normals when stored; viewpoints as extra
    /// properties when the PLY writer keeps them).
    pub async fn map_ply(&self, p: &Principal, id: &str) -> Result<Vec<u8>, ApiError> {
        let cloud = self
            .store
            .load_cloud(&p.tenant_id, id)
            .await?
            .ok_or_else(|| ApiError::not_found("map", id))?;
        tokio::task::spawn_blocking(move || ingest::to_ply(&cloud))
            .await
            .map_err(|e| ApiError::Internal(e.to_string()))?
    }

    // ---- registration ----

    /// Queues a registration; waits for it unless `run_async` (or until the sync timeout).
    pub async fn register(
        &self,
        p: &Principal,
        input: RegisterInput,
    ) -> Result<pb::RegisterResponse, ApiError> {
        if self.is_shutting_down() {
            return Err(ApiError::Unavailable("server is shutting down".into()));
        }
        let mode_s = input
            .mode
            .filter(|m| !m.is_empty())
            .unwrap_or_else(|| self.config.registration.mode.clone());
        let mode: Mode = mode_s.parse().map_err(ApiError::InvalidArgument)?;
        let method = input
            .method
            .filter(|m| !m.is_empty())
            .unwrap_or_else(|| self.config.registration.method.clone());
        if !valid_method(&method) || !model::pipeline::METHODS.contains(&method.as_str()) {
            return Err(ApiError::InvalidArgument(format!(
                "unknown registration method {method:?} (available: {})",
                model::pipeline::METHODS.join(", ")
            )));
        }
        let resolved = if method == "auto" {
            self.network.auto
        } else {
            method.as_str()
        };
        if matches!(resolved, "network" | "hybrid") {
            if let Some(why) = &self.network.unavailable {
                return Err(ApiError::InvalidArgument(
                    model::pipeline::RegisterError::NetworkUnavailable(
                        resolved.to_string(),
                        why.clone(),
                    )
                    .to_string(),
                ));
            }
        }
        let mut clouds: Vec<(i64, PointCloud)> = Vec::new();
        let mut ids: [Option<String>; 2] = [None, None];
        for (slot, side) in [(0i64, input.source), (1i64, input.target)] {
            match side {
                Side::Map(id) => {
                    if self.store.get_map(&p.tenant_id, &id).await?.is_none() {
                        return Err(ApiError::not_found("map", &id));
                    }
                    ids[slot as usize] = Some(id);
                }
                Side::Cloud(c) => {
                    if c.len() as u64 > self.config.limits.max_points {
                        return Err(ApiError::TooLarge(format!(
                            "cloud has {} points, more than limits.max_points = {}",
                            c.len(),
                            self.config.limits.max_points
                        )));
                    }
                    clouds.push((slot, c));
                }
            }
        }
        let [source_map_id, target_map_id] = ids;
        let job = RegisterJob {
            source_map_id,
            target_map_id,
            mode,
            method,
            origin: "request".into(),
        };
        let req = serde_json::to_vec(&job).map_err(|e| ApiError::Internal(e.to_string()))?;
        let refs: Vec<(i64, &PointCloud)> = clouds.iter().map(|(s, c)| (*s, c)).collect();
        // Subscribe before queueing so the completion cannot be missed.
        let mut finished = self.job_finished.subscribe();
        let job = match self
            .store
            .enqueue_job(
                &p.tenant_id,
                "register",
                &req,
                &refs,
                self.config.jobs.max_attempts,
                Some(self.config.jobs.queue_capacity),
            )
            .await?
        {
            Enqueued::Job(j) => *j,
            Enqueued::Full { capacity } => {
                self.metrics.queue_full.fetch_add(1, Ordering::Relaxed);
                return Err(ApiError::QueueFull {
                    capacity,
                    retry_after_s: self.config.jobs.retry_after_s,
                });
            }
        };
        self.queue_notify.notify_waiters();
        tracing::info!(job_id = %job.id, "registration queued");
        if input.run_async {
            return Ok(pb::RegisterResponse {
                job: Some(convert::job_to_pb(&job)),
                registration: None,
            });
        }
        let deadline =
            tokio::time::Instant::now() + Duration::from_secs_f64(self.config.jobs.sync_timeout_s);
        loop {
            let current = self
                .store
                .get_job(&p.tenant_id, &job.id)
                .await?
                .ok_or_else(|| ApiError::not_found("job", &job.id))?;
            if current.state == "done" || current.state == "failed" {
                return self.job_response(p, &current).await;
            }
            let pending = pb::RegisterResponse {
                job: Some(convert::job_to_pb(&current)),
                registration: None,
            };
            tokio::select! {
                r = tokio::time::timeout_at(deadline, finished.recv()) => match r {
                    Err(_) => return Ok(pending),
                    Ok(Ok(_)) | Ok(Err(broadcast::error::RecvError::Lagged(_))) => {}
                    Ok(Err(broadcast::error::RecvError::Closed)) => return Ok(pending),
                },
                _ = self.shutdown_started() => return Ok(pending),
            }
        }
    }

    async fn job_response(
        &self,
        p: &Principal,
        job: &JobRow,
    ) -> Result<pb::RegisterResponse, ApiError> {
        let registration = match &job.registration_id {
            Some(id) => self
                .store
                .get_registration(&p.tenant_id, id)
                .await?
                .map(|r| convert::registration_to_pb(&r)),
            None => None,
        };
        Ok(pb::RegisterResponse {
            job: Some(convert::job_to_pb(job)),
            registration,
        })
    }

    pub async fn get_registration(
        &self,
        p: &Principal,
        id: &str,
    ) -> Result<pb::Registration, ApiError> {
        let r = self
            .store
            .get_registration(&p.tenant_id, id)
            .await?
            .ok_or_else(|| ApiError::not_found("registration", id))?;
        Ok(convert::registration_to_pb(&r))
    }

    pub async fn get_job(&self, p: &Principal, id: &str) -> Result<pb::Job, ApiError> {
        let j = self
            .store
            .get_job(&p.tenant_id, id)
            .await?
            .ok_or_else(|| ApiError::not_found("job", id))?;
        Ok(convert::job_to_pb(&j))
    }

    // ---- graph ----

    /// Builds a tenant's graph from the store.
    pub async fn tenant_graph(&self, tenant_id: &str) -> Result<MapGraph, ApiError> {
        Ok(self.build_graph(tenant_id).await?.0)
    }

    /// A tenant's graph message, edges with their registration quality.
    pub async fn graph_pb(&self, tenant_id: &str) -> Result<pb::Graph, ApiError> {
        let (g, rows) = self.build_graph(tenant_id).await?;
        let mut msg = graph_to_pb(tenant_id, &g);
        let quality: HashMap<&str, pb::Quality> = rows
            .iter()
            .map(|r| (r.id.as_str(), convert::quality_to_pb(r)))
            .collect();
        for e in &mut msg.edges {
            e.quality = quality.get(e.registration_id.as_str()).cloned();
        }
        Ok(msg)
    }

    async fn build_graph(
        &self,
        tenant_id: &str,
    ) -> Result<(MapGraph, Vec<crate::store::RegistrationRow>), ApiError> {
        let maps = self.store.map_descriptors(tenant_id).await?;
        let metas = self.store.list_maps(tenant_id).await?;
        let desc: HashMap<String, GlobalDescriptor> = maps
            .into_iter()
            .filter_map(|(id, d)| serde_json::from_str(&d).ok().map(|d| (id, d)))
            .collect();
        let nodes: Vec<graph::NodeIn> = metas
            .iter()
            .map(|m| {
                let (centroid, radius) = desc
                    .get(&m.id)
                    .map_or((nalgebra::Point3::origin(), 1.0), |d| {
                        (d.centroid(), d.radius)
                    });
                graph::NodeIn {
                    map_id: m.id.clone(),
                    name: m.name.clone(),
                    seq: m.seq,
                    centroid,
                    radius,
                }
            })
            .collect();
        let rows = self.store.accepted_edges(tenant_id).await?;
        let edges: Vec<graph::EdgeIn> = rows
            .iter()
            .filter_map(|r| {
                Some(graph::EdgeIn {
                    registration_id: r.id.clone(),
                    source: r.source_map_id.clone()?,
                    target: r.target_map_id.clone()?,
                    target_from_source: convert::row_sim3(r),
                    weight: (r.inliers.max(0) as f64 * r.inlier_ratio).max(1e-9),
                })
            })
            .collect();
        let cfg = self.config.graph.clone();
        let g = tokio::task::spawn_blocking(move || graph::build(&nodes, &edges, &cfg))
            .await
            .map_err(|e| ApiError::Internal(format!("graph build crashed: {e}")))?;
        Ok((g, rows))
    }

    /// The caller's graph, or (operators) another tenant's / every tenant's.
    pub async fn graphs(
        &self,
        p: &Principal,
        tenant: Option<&str>,
    ) -> Result<pb::GetGraphResponse, ApiError> {
        let tenants: Vec<String> = match (tenant.filter(|t| !t.is_empty()), p.role) {
            (None, Role::User) => vec![p.tenant_id.clone()],
            (Some(t), Role::User) if t == p.tenant_id || t == p.tenant_name => {
                vec![p.tenant_id.clone()]
            }
            (Some(_), Role::User) => {
                return Err(ApiError::PermissionDenied(
                    "only operator keys read other tenants' graphs".into(),
                ))
            }
            (None, Role::Operator) => self
                .store
                .list_tenants()
                .await?
                .into_iter()
                .map(|t| t.id)
                .collect(),
            (Some(t), Role::Operator) => {
                let all = self.store.list_tenants().await?;
                let found = all.into_iter().find(|x| x.id == t || x.name == t);
                vec![found.ok_or_else(|| ApiError::not_found("tenant", t))?.id]
            }
        };
        let mut graphs = Vec::new();
        for t in tenants {
            graphs.push(self.graph_pb(&t).await?);
        }
        Ok(pb::GetGraphResponse { graphs })
    }

    /// All maps of a component in its frame, as one binary PLY.
    pub async fn merged_ply(&self, p: &Principal, component_id: &str) -> Result<Vec<u8>, ApiError> {
        let g = self.tenant_graph(&p.tenant_id).await?;
        let comp = g
            .component(component_id)
            .ok_or_else(|| ApiError::not_found("component", component_id))?;
        let mut parts = Vec::new();
        for id in &comp.map_ids {
            let Some(node) = g.node(id) else { continue };
            if let Some(c) = self.store.load_cloud(&p.tenant_id, id).await? {
                parts.push((c, node.component_from_map));
            }
        }
        tokio::task::spawn_blocking(move || {
            let mut pts = Vec::new();
            let mut vps = Vec::new();
            for (c, t) in &parts {
                let moved = c.transformed(t);
                pts.extend_from_slice(moved.points());
                vps.extend_from_slice(moved.viewpoints());
            }
            let merged = PointCloud::new(pts, vps, None)
                .map_err(|e| ApiError::Internal(format!("merged cloud: {e}")))?;
            ingest::to_ply(&merged)
        })
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
    }
}

fn too_large_upload(got: u64, limit: u64) -> ApiError {
    ApiError::TooLarge(format!(
        "upload of {got} bytes exceeds limits.max_upload_bytes = {limit}"
    ))
}

/// The graph message of a tenant.
pub fn graph_to_pb(tenant_id: &str, g: &MapGraph) -> pb::Graph {
    pb::Graph {
        tenant_id: tenant_id.to_string(),
        nodes: g
            .nodes
            .iter()
            .map(|n| pb::GraphNode {
                map_id: n.map_id.clone(),
                name: n.name.clone(),
                component_id: n.component_id.clone(),
                component_from_map: Some(convert::sim3_to_pb(&n.component_from_map)),
            })
            .collect(),
        edges: g
            .edges
            .iter()
            .map(|e| pb::GraphEdge {
                registration_id: e.edge.registration_id.clone(),
                source_map_id: e.edge.source.clone(),
                target_map_id: e.edge.target.clone(),
                target_from_source: Some(convert::sim3_to_pb(&e.edge.target_from_source)),
                quality: None,
                status: e.status.as_str().to_string(),
                residual_rotation_deg: e.residual.rotation_deg,
                residual_translation: e.residual.translation,
                residual_log_scale: e.residual.log_scale,
            })
            .collect(),
        components: g
            .components
            .iter()
            .map(|c| pb::Component {
                id: c.id.clone(),
                anchor_map_id: c.anchor_map_id.clone(),
                map_ids: c.map_ids.clone(),
                averaged: c.averaged,
            })
            .collect(),
    }
}

/// Error of an upload that exceeded the byte limit while being received.
pub fn upload_too_large(got: u64, limit: u64) -> ApiError {
    too_large_upload(got, limit)
}
