//! The merged-map graph of a tenant, built from its stored maps and accepted registrations (the
//! rejected ones as evidence against joins) by [`model::merge::graph::build`], and the merged
//! cloud of a component.

use std::collections::HashMap;

use colabsfm_proto::v1 as pb;
use model::geometry::cloud::PointCloud;
use model::merge::descriptor::GlobalDescriptor;
use model::merge::graph::{self, MapGraph};
use model::merge::policy;

use super::AppState;
use crate::convert;
use crate::error::ApiError;
use crate::ingest;
use crate::store::{Principal, RegistrationRow, Role};

impl AppState {
    /// Builds a tenant's graph from the store.
    pub async fn tenant_graph(&self, tenant_id: &str) -> Result<MapGraph, ApiError> {
        Ok(self.build_graph(tenant_id).await?.0)
    }

    /// A tenant's graph message, edges with their registration quality.
    pub async fn graph_pb(&self, tenant_id: &str) -> Result<pb::Graph, ApiError> {
        let (g, rows) = self.build_graph(tenant_id).await?;
        let mut msg = convert::graph_to_pb(tenant_id, &g);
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
    ) -> Result<(MapGraph, Vec<RegistrationRow>), ApiError> {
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
        let (rows, evidence_rows): (Vec<_>, Vec<_>) = self
            .store
            .graph_registrations(tenant_id)
            .await?
            .into_iter()
            .partition(|r| r.accepted || r.tentative);
        let edges = edges_in(&rows);
        let evidence = edges_in(&evidence_rows);
        let cfg = self.config.graph.clone();
        let g = tokio::task::spawn_blocking(move || graph::build(&nodes, &edges, &evidence, &cfg))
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
            let members: Vec<(&PointCloud, model::Sim3)> =
                parts.iter().map(|(c, t)| (c, *t)).collect();
            let merged = model::merge::component::merged_cloud(&members)
                .map_err(|e| ApiError::Internal(format!("merged cloud: {e}")))?;
            ingest::to_ply(&merged)
        })
        .await
        .map_err(|e| ApiError::Internal(format!("merged PLY writer crashed: {e}")))?
    }
}

/// Registration rows as graph input (rows without both maps are left out).
fn edges_in(rows: &[RegistrationRow]) -> Vec<graph::EdgeIn> {
    rows.iter()
        .filter_map(|r| {
            Some(graph::EdgeIn {
                registration_id: r.id.clone(),
                source: r.source_map_id.clone()?,
                target: r.target_map_id.clone()?,
                target_from_source: convert::row_sim3(r),
                weight: policy::edge_weight(r.score),
                tentative: r.tentative,
            })
        })
        .collect()
}
