//! The merged-map graph of a tenant, built from its stored maps and accepted registrations (the
//! rejected ones as evidence against joins) by [`model::merge::graph::build`], and the merged
//! cloud of a component.

use std::collections::HashMap;

use colabsfm_proto::v1 as pb;
use model::geometry::cloud::PointCloud;
use model::merge::descriptor::GlobalDescriptor;
use model::merge::graph::{self, MapGraph};

use tokio::sync::broadcast;
use tokio_stream::wrappers::ReceiverStream;

use super::{App, AppState, ChangeKind, TenantScope};
use crate::convert;
use crate::domain::Principal;
use crate::error::ApiError;
use crate::store::RegistrationRow;

/// The channel a tenant's graph publisher sends its events on (`AppState::publishers`).
/// An event is shared by every stream; a failure travels as its message.
pub type Publisher = broadcast::Sender<std::sync::Arc<Result<pb::GraphEvent, String>>>;

/// The graph events of a key's tenant, as `WatchGraph` and `GET /graph/events` send them:
/// first a `snapshot` with the current graph, then one event per change (or burst of changes)
/// of that tenant's graph, each carrying the whole graph after it.
///
/// All of a tenant's streams share one publisher task: it builds the graph once per change,
/// however many streams watch (a burst of changes queued meanwhile is coalesced into one event,
/// of the last change's kind), and ends with the tenant's last stream. A stream that falls
/// behind skips the events it missed (the next one's graph is current). At most
/// `limits.max_watchers_per_tenant` streams per tenant: the next is 429. A stream ends when the
/// server starts shutting down, or after an error event when the graph cannot be read.
pub async fn watch_graph(
    app: App,
    p: &Principal,
    tenant: Option<&str>,
) -> Result<ReceiverStream<Result<pb::GraphEvent, ApiError>>, ApiError> {
    // The caller's own tenant by default; `tenant` as for `GET /graph` (an operator key may
    // name any tenant, a user key only its own: 403), but one tenant per stream.
    let tenant = match tenant.filter(|t| !t.is_empty()) {
        None => p.tenant_id.clone(),
        Some(t) => match app.tenant_scope(p, t, "graph events").await? {
            crate::app::TenantScope::One(t) => t,
            crate::app::TenantScope::All => p.tenant_id.clone(),
        },
    };
    let mut events = subscribe(&app, &tenant)?;
    let snapshot = app.graph_pb(&tenant).await?;
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<pb::GraphEvent, ApiError>>(16);
    let first = pb::GraphEvent {
        kind: ChangeKind::Snapshot.as_str().to_string(),
        map_id: String::new(),
        registration_id: String::new(),
        graph: Some(snapshot),
    };
    tokio::spawn(async move {
        if tx.send(Ok(first)).await.is_err() {
            return;
        }
        loop {
            let received = tokio::select! {
                r = events.recv() => r,
                _ = app.shutdown_started() => break,
                _ = tx.closed() => break,
            };
            let event = match received {
                Ok(e) => e,
                Err(broadcast::error::RecvError::Lagged(_)) => continue,
                Err(broadcast::error::RecvError::Closed) => break,
            };
            let event = match &*event {
                Ok(e) => Ok(e.clone()),
                Err(m) => Err(ApiError::Internal(m.clone())),
            };
            let failed = event.is_err();
            if tx.send(event).await.is_err() || failed {
                break;
            }
        }
    });
    Ok(ReceiverStream::new(rx))
}

/// A new stream's receiver of `tenant`'s publisher, starting the publisher when the tenant has
/// none running; 429 past `limits.max_watchers_per_tenant`.
fn subscribe(
    app: &App,
    tenant: &str,
) -> Result<broadcast::Receiver<std::sync::Arc<Result<pb::GraphEvent, String>>>, ApiError> {
    let limit = app.config.limits.max_watchers_per_tenant;
    let mut publishers = app
        .publishers
        .lock()
        .map_err(|_| ApiError::Internal("the graph publishers' lock is poisoned".into()))?;
    if let Some(tx) = publishers.get(tenant).filter(|tx| tx.receiver_count() > 0) {
        if tx.receiver_count() >= limit {
            return Err(ApiError::Busy {
                message: format!(
                    "the tenant has {limit} graph-event streams open \
                     (limits.max_watchers_per_tenant = {limit})"
                ),
                retry_after_s: app.config.jobs.retry_after_s,
            });
        }
        return Ok(tx.subscribe());
    }
    let (tx, rx) = broadcast::channel(16);
    publishers.insert(tenant.to_string(), tx.clone());
    // Subscribed here, before the new stream's snapshot is read: no change falls between.
    let changes = app.changes.subscribe();
    tokio::spawn(publish(app.clone(), tenant.to_string(), tx, changes));
    Ok(rx)
}

/// A tenant's publisher: one graph build per change (or coalesced burst), sent to every stream;
/// ends when the tenant has no stream left, at shutdown, or after an error event.
async fn publish(
    app: App,
    tenant: String,
    tx: Publisher,
    mut changes: broadcast::Receiver<super::GraphChange>,
) {
    loop {
        let received = tokio::select! {
            r = changes.recv() => r,
            _ = app.shutdown_started() => break,
        };
        let mut change = match received {
            Ok(c) if c.tenant_id == tenant => c,
            Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => continue,
            Err(broadcast::error::RecvError::Closed) => break,
        };
        // Coalesce what is queued already: one build for the burst, the last change's kind.
        while let Ok(c) = changes.try_recv() {
            if c.tenant_id == tenant {
                change = c;
            }
        }
        if tx.receiver_count() == 0 {
            break;
        }
        let event = app
            .graph_pb(&tenant)
            .await
            .map(|graph| pb::GraphEvent {
                kind: change.kind.as_str().to_string(),
                map_id: change.map_id,
                registration_id: change.registration_id,
                graph: Some(graph),
            })
            .map_err(|e| e.to_string());
        let failed = event.is_err();
        if tx.send(std::sync::Arc::new(event)).is_err() || failed {
            break;
        }
    }
    if let Ok(mut publishers) = app.publishers.lock() {
        if publishers.get(&tenant).is_some_and(|t| t.same_channel(&tx)) {
            publishers.remove(&tenant);
        }
    }
}

/// A tenant's graph with the store's rows it was built from.
pub struct TenantGraph {
    pub graph: MapGraph,
    /// The accepted and tentative registrations (the graph's input edges), in store order.
    pub rows: Vec<std::sync::Arc<RegistrationRow>>,
    /// Every map of the tenant.
    pub metas: Vec<crate::store::MapMeta>,
    /// The maps' global descriptors (centroid and RMS radius of each node), by map id.
    pub descriptors: HashMap<String, std::sync::Arc<GlobalDescriptor>>,
    /// What the build did: regions, and those rebuilt ([`crate::graphs`]).
    pub stats: model::merge::graph::incremental::BuildStats,
    /// Registration rows read from the store by this build.
    pub fetched: usize,
}

impl AppState {
    /// Builds a tenant's graph from the store.
    pub async fn tenant_graph(&self, tenant_id: &str) -> Result<MapGraph, ApiError> {
        Ok(self.build_graph(tenant_id).await?.graph)
    }

    /// A tenant's graph message, edges with their registration quality.
    pub async fn graph_pb(&self, tenant_id: &str) -> Result<pb::Graph, ApiError> {
        let TenantGraph {
            graph: g,
            rows,
            metas,
            ..
        } = self.build_graph(tenant_id).await?;
        let mut msg = convert::graph_to_pb(tenant_id, &g);
        georeference(&mut msg, &g, &metas);
        let quality: HashMap<&str, pb::Quality> = rows
            .iter()
            .map(|r| (r.id.as_str(), convert::quality_to_pb(r)))
            .collect();
        for e in &mut msg.edges {
            e.quality = quality.get(e.registration_id.as_str()).cloned();
        }
        Ok(msg)
    }

    /// The tenant's graph and what it was built from.
    pub async fn build_graph(&self, tenant_id: &str) -> Result<TenantGraph, ApiError> {
        let maps = self.descriptors.of_tenant(&self.store, tenant_id).await?;
        let metas = self.store.list_maps(tenant_id).await?;
        let desc: HashMap<String, std::sync::Arc<GlobalDescriptor>> = maps.into_iter().collect();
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
        let built = self
            .graphs
            .build(&self.store, tenant_id, nodes, &self.config.graph)
            .await?;
        tracing::debug!(
            regions = built.stats.regions,
            built = built.stats.built,
            built_maps = built.stats.built_maps,
            fetched = built.fetched,
            "graph built"
        );
        let g = built.graph;
        let rows = built.rows;
        Ok(TenantGraph {
            graph: g,
            rows,
            metas,
            descriptors: desc,
            stats: built.stats,
            fetched: built.fetched,
        })
    }

    /// The caller's graph, or (operators) another tenant's / every tenant's.
    pub async fn graphs(
        &self,
        p: &Principal,
        tenant: Option<&str>,
    ) -> Result<pb::GetGraphResponse, ApiError> {
        let tenants: Vec<String> =
            match self.tenant_scope(p, tenant.unwrap_or(""), "graphs").await? {
                TenantScope::One(t) => vec![t],
                TenantScope::All => self
                    .store
                    .list_tenants()
                    .await?
                    .into_iter()
                    .map(|t| t.id)
                    .collect(),
            };
        let mut graphs = Vec::new();
        for t in tenants {
            graphs.push(self.graph_pb(&t).await?);
        }
        Ok(pb::GetGraphResponse { graphs })
    }

    /// All maps of a component in its frame, as one binary PLY: points, normals when every
    /// member has them, viewpoints, and a `map_index` per point; the header's comments
    /// `map_index <i> <map id> <name>` say which map each index is (members oldest first).
    pub async fn merged_ply(
        &self,
        p: &Principal,
        component_id: &str,
        tenant: Option<&str>,
    ) -> Result<Vec<u8>, ApiError> {
        // A component's id is its anchor's map id: an operator key reads any tenant's (named
        // by `tenant`, or found by that map), a user key its own (403 naming another tenant).
        let tenant = match tenant.filter(|t| !t.is_empty()) {
            Some(t) => match self.tenant_scope(p, t, "merged maps").await? {
                crate::app::TenantScope::One(t) => t,
                crate::app::TenantScope::All => p.tenant_id.clone(),
            },
            None => {
                self.read_scope(p, crate::domain::Object::Map, component_id)
                    .await?
            }
        };
        let g = self.tenant_graph(&tenant).await?;
        let comp = g
            .component(component_id)
            .ok_or_else(|| ApiError::not_found("component", component_id))?;
        // The component's frame is its anchor's: gravity-aligned when the anchor's map is.
        let up = self
            .store
            .get_map(&tenant, &comp.anchor_map_id)
            .await?
            .as_ref()
            .and_then(convert::device_frame)
            .map(|f| f.up);
        let mut parts = Vec::new();
        for id in &comp.map_ids {
            let Some(node) = g.node(id) else { continue };
            if let Some(c) = self.store.load_cloud(&tenant, id).await? {
                parts.push((
                    c,
                    node.component_from_map,
                    node.map_id.clone(),
                    node.name.clone(),
                ));
            }
        }
        tokio::task::spawn_blocking(move || {
            let members: Vec<(&PointCloud, model::Sim3)> =
                parts.iter().map(|(c, t, _, _)| (c, *t)).collect();
            let merged = model::merge::component::merged_cloud(&members)
                .map_err(|e| ApiError::Internal(format!("merged cloud: {e}")))?;
            let mut index = Vec::with_capacity(merged.len());
            let mut comments = Vec::with_capacity(parts.len());
            for (i, (cloud, _, id, name)) in parts.iter().enumerate() {
                let i = u32::try_from(i)
                    .map_err(|_| ApiError::Internal("more than 2^32 maps".into()))?;
                index.extend(std::iter::repeat_n(i, cloud.len()));
                comments.push(format!("map_index {i} {id} {name}"));
            }
            if let Some(u) = up {
                comments.push(format!("up {} {} {}", u.x, u.y, u.z));
            }
            Ok(model::sfm::formats::ply::write_ply_bytes_labelled(
                &merged,
                model::sfm::formats::ply::PlyEncoding::BinaryLittleEndian,
                Some(model::sfm::formats::ply::VertexLabel {
                    name: "map_index",
                    values: &index,
                    comments: &comments,
                }),
            ))
        })
        .await
        .map_err(|e| ApiError::Internal(format!("merged PLY writer crashed: {e}")))?
    }
}

/// Georeferences every component of `msg` that has at least
/// [`model::merge::georef::MIN_HINTS`] members with geo hints
/// ([`model::merge::georef::georeference`]), and gives each of its maps a GeoPose.
fn georeference(msg: &mut pb::Graph, g: &MapGraph, metas: &[crate::store::MapMeta]) {
    let hints: HashMap<&str, model::merge::georef::GeoHint> = metas
        .iter()
        .filter_map(|m| Some((m.id.as_str(), convert::geo_hint(m)?)))
        .collect();
    for c in &mut msg.components {
        let members: Vec<(model::Sim3, model::merge::georef::GeoHint)> = c
            .map_ids
            .iter()
            .filter_map(|id| Some((g.node(id)?.component_from_map, *hints.get(id.as_str())?)))
            .collect();
        let Some(geo) = model::merge::georef::georeference(&members) else {
            continue;
        };
        c.georeference = Some(convert::georeference_to_pb(&geo));
        for n in msg.nodes.iter_mut().filter(|n| n.component_id == c.id) {
            if let Some(node) = g.node(&n.map_id) {
                n.geopose = Some(convert::geopose_to_pb(
                    &geo.geopose(&node.component_from_map),
                ));
            }
        }
    }
}

/// Which frame an exported COLMAP model is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportFrame {
    /// The map's own frame, as uploaded.
    Map,
    /// The frame of the map's component in the merged-map graph (its anchor's frame).
    Component,
}

/// How an exported COLMAP model is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportEncoding {
    Binary,
    Text,
}

impl AppState {
    /// A map's stored geometry as a COLMAP model ([`model::sfm::export::geometry_model`]: what
    /// cannot be exported because it was never stored is said there and in the archive's
    /// `README.txt`), moved into `frame`, as a tar of `cameras`, `images`, `points3D`
    /// (`.bin` or `.txt`), `README.txt` and `transform.json` (the `component_from_map`
    /// applied, identity in the map frame, with the component's id).
    pub async fn map_colmap(
        &self,
        p: &Principal,
        id: &str,
        frame: ExportFrame,
        encoding: ExportEncoding,
    ) -> Result<Vec<u8>, ApiError> {
        let tenant = self.read_scope(p, crate::domain::Object::Map, id).await?;
        let cloud = self
            .store
            .load_cloud(&tenant, id)
            .await?
            .ok_or_else(|| ApiError::not_found("map", id))?;
        let (component, moved_by) = match frame {
            ExportFrame::Map => (id.to_string(), model::Sim3::identity()),
            ExportFrame::Component => {
                let g = self.tenant_graph(&tenant).await?;
                let node = g.node(id).ok_or_else(|| ApiError::not_found("map", id))?;
                (node.component_id.clone(), node.component_from_map)
            }
        };
        tokio::task::spawn_blocking(move || {
            let rec = model::sfm::export::geometry_model(&cloud.transformed(&moved_by));
            let internal = |e: model::sfm::formats::FormatError| {
                ApiError::Internal(format!("COLMAP export: {e}"))
            };
            use model::sfm::formats::colmap;
            let (names, files) = match encoding {
                ExportEncoding::Binary => {
                    let b = colmap::to_binary_bytes(&rec).map_err(internal)?;
                    (
                        [colmap::CAMERAS_BIN, colmap::IMAGES_BIN, colmap::POINTS3D_BIN],
                        [b.cameras, b.images, b.points3d],
                    )
                }
                ExportEncoding::Text => {
                    let t = colmap::to_text(&rec).map_err(internal)?;
                    (
                        [colmap::CAMERAS_TXT, colmap::IMAGES_TXT, colmap::POINTS3D_TXT],
                        [t.cameras, t.images, t.points3d].map(String::into_bytes),
                    )
                }
            };
            let transform = serde_json::json!({
                "frame": match frame { ExportFrame::Map => "map", ExportFrame::Component => "component" },
                "component_id": component,
                "component_from_map": moved_by.matrix_rows(),
                "scale": moved_by.scale,
            });
            let transform = format!("{transform:#}\n");
            let mut entries: Vec<(&str, &[u8])> = names
                .iter()
                .zip(&files)
                .map(|(n, d)| (*n, d.as_slice()))
                .collect();
            entries.push(("README.txt", EXPORT_README.as_bytes()));
            entries.push(("transform.json", transform.as_bytes()));
            crate::ingest::tar_files(&entries)
                .map_err(|e| ApiError::Internal(format!("COLMAP export archive: {e}")))
        })
        .await
        .map_err(|e| ApiError::Internal(format!("COLMAP export crashed: {e}")))?
    }
}

/// What an exported model holds and what it cannot (see `model::sfm::export`).
const EXPORT_README: &str = "colabsfm geometry-only COLMAP model\n\
\n\
colabsfm stores only geometry: 3D points, the centre of the camera that saw each point, and\n\
normals. This model holds exactly that, moved into the frame named in transform.json.\n\
\n\
Not in it, because it was never stored:\n\
- intrinsics: one placeholder camera (SIMPLE_PINHOLE 1000x1000, f = 500 px) for every image;\n\
- camera orientations: each image's centre is the stored one, its rotation an estimate that\n\
  looks at the centroid of the points it observed;\n\
- observations: each point keeps one track element (the camera that saw it, at its\n\
  projection through the placeholder camera); image names (images are viewpoint_<n>),\n\
  keypoints, descriptors, colours (points are grey) and reprojection errors are gone.\n";
