//! The loop-closure pass of automatic merging ([`model::merge::closure`]).
//!
//! When a worker has stored a registration and no other job that registers the same source
//! map is queued or running (the upload's last registration is done), it closes up to
//! `merge.closures` loops in that map's component: pairs of its members nearest to the map
//! ([`closure::nearest_members`], at most 16, so the work per upload is bounded) that no
//! registration joins directly and no queued or running job is about to register, refined by
//! ICP from the pose the graph implies. Every closure tried is stored as a registration of
//! origin `closure`, with its reason; a kept one is accepted, with the weight of the weakest
//! accepted registration (`merge.min_confidence`), and the graph uses it only to close cycles
//! ([`model::merge::graph::EdgeKind::Closure`]), so it never changes which maps are in a
//! component — also after a deletion takes away the chain it closed. A rejected closure has
//! score 0: it is no evidence against joins, and its pair is not tried again.
//!
//! A closure's id is derived from the tenant, the upload and the pair, so two workers that
//! finish an upload's last jobs at once store each closure once. A failed pass is logged and
//! changes nothing: the graph keeps its registrations.

use std::collections::{HashMap, HashSet};

use model::merge::closure::{self, Closure, Member};
use model::merge::evidence::Evidence;
use model::merge::policy;
use model::registration::method::RecordedMethod;
use model::registration::pipeline::RegisterOptions;
use sha2::{Digest, Sha256};
use tokio::runtime::Handle;

use crate::app::{App, ChangeKind, TenantGraph};
use crate::domain::Origin;
use crate::error::ApiError;
use crate::store::{MapMeta, RegistrationRow, StoredEvidence};

/// Runs the pass for the stored map `map_id` after one of its registration jobs was stored;
/// does nothing while other jobs of that map are pending, or with `merge.closures` 0.
pub fn after_registration(app: &App, rt: &Handle, tenant_id: &str, map_id: &str) {
    if app.config.merge.closures == 0 {
        return;
    }
    let _span = tracing::info_span!("loop_closures", map_id = %map_id).entered();
    match close(app, rt, tenant_id, map_id) {
        Ok(0) => {}
        Ok(stored) => tracing::info!(stored, "loop closures stored"),
        Err(e) => {
            tracing::warn!(error = %e, "loop closures not run; the graph keeps its registrations")
        }
    }
}

/// The pass; returns how many closures it stored.
fn close(app: &App, rt: &Handle, tenant_id: &str, map_id: &str) -> Result<usize, ApiError> {
    if rt.block_on(app.store.pending_jobs_of_source(tenant_id, map_id))? > 0 {
        return Ok(0);
    }
    // Read before the graph: a job not pending now has stored its registration by the time the
    // graph is built, so no pair gets both a closure and, later, its own registration.
    let pending = rt.block_on(app.store.pending_job_pairs(tenant_id))?;
    let TenantGraph {
        graph,
        metas,
        descriptors,
        ..
    } = rt.block_on(app.build_graph(tenant_id))?;
    let Some(component) = graph
        .node(map_id)
        .and_then(|n| graph.component(&n.component_id))
    else {
        return Ok(0);
    };
    if component.map_ids.len() < 3 {
        return Ok(0);
    }
    // Joined: every graph edge (an accepted or tentative registration, a kept closure) and
    // every closure tried before.
    let mut joined: HashSet<(String, String)> = graph
        .edges
        .iter()
        .map(|e| (e.edge.source.clone(), e.edge.target.clone()))
        .collect();
    joined.extend(rt.block_on(app.store.closure_pairs(tenant_id))?);
    // A pair still queued or running (`close_loops` asks both directions).
    joined.extend(pending);
    let metas: HashMap<&str, &MapMeta> = metas.iter().map(|m| (m.id.as_str(), m)).collect();
    let prepare = crate::prepared::prepare_options(app);
    let near = closure::nearest_members(&graph, map_id);
    let mut prepared = Vec::new();
    for id in component.map_ids.iter().filter(|id| near.contains(id)) {
        let (Some(&meta), Some(d), Some(node)) =
            (metas.get(id.as_str()), descriptors.get(id), graph.node(id))
        else {
            continue;
        };
        match crate::prepared::prepared_map(app, rt, tenant_id, id, &prepare) {
            Ok(Ok(p)) => prepared.push((id, meta, p, node.component_from_map, d)),
            Ok(Err(why)) => tracing::debug!(map_id = %id, why, "not a closure member"),
            Err(e) => return Err(ApiError::Internal(e.to_string())),
        }
    }
    let members: Vec<Member<'_>> = prepared
        .iter()
        .map(|(id, meta, p, pose, d)| Member {
            map_id: id.as_str(),
            seq: meta.seq,
            prepared: p,
            component_from_map: *pose,
            centroid: d.centroid(),
            radius: d.radius,
            device_frame: crate::convert::device_frame(meta),
        })
        .collect();
    #[allow(clippy::needless_update)]
    let register = policy::auto_register_options(
        &RegisterOptions {
            mode: app.config.registration.mode,
            method: app.config.registration.method,
            prepare,
            ..Default::default()
        },
        &app.config.merge.candidates(),
    );
    let tried = closure::close_loops(
        &members,
        &|s, t| joined.contains(&(s.to_string(), t.to_string())),
        app.config.merge.closures,
        &register,
        &app.config.merge.gate(),
        &app.config.graph,
    );
    let mut stored = 0;
    for c in &tried {
        let row = closure_row(app, tenant_id, map_id, c, &members);
        if rt.block_on(app.store.insert_closure(&row))? {
            stored += 1;
            tracing::debug!(registration_id = %row.id, reason = %row.quality.reason, "loop closure stored");
            if row.quality.accepted {
                app.emit(tenant_id, ChangeKind::RegistrationAdded, &c.source, &row.id);
            }
        }
    }
    Ok(stored)
}

/// The registration row of a closure tried after the upload of `upload`.
fn closure_row(
    app: &App,
    tenant_id: &str,
    upload: &str,
    c: &Closure,
    members: &[Member<'_>],
) -> RegistrationRow {
    let points = |id: &str| {
        members
            .iter()
            .find(|m| m.map_id == id)
            .map_or(0, |m| m.prepared.cloud.len() as i64)
    };
    let mut row = RegistrationRow {
        id: closure_id(tenant_id, upload, &c.source, &c.target),
        source_map_id: Some(c.source.clone()),
        target_map_id: Some(c.target.clone()),
        source_points: points(&c.source),
        target_points: points(&c.target),
        ..RegistrationRow::unregistered(
            tenant_id,
            Origin::Closure,
            app.config.registration.mode,
            RecordedMethod::new(app.config.registration.method),
            app.config.registration.model_version.clone(),
        )
    };
    if let Some(t) = &c.target_from_source {
        row.set_transform(t);
    }
    row.quality.overlap = if c.overlap.is_finite() {
        c.overlap
    } else {
        0.0
    };
    row.quality.accepted = c.accepted && c.target_from_source.is_some_and(|t| t.is_valid());
    row.quality.confidence = if row.quality.accepted {
        app.config.merge.min_confidence
    } else {
        0.0
    };
    let evidence = Evidence {
        fitness: if c.fitness.is_finite() {
            c.fitness
        } else {
            0.0
        },
        // An ICP loop closure measures no stability: none recorded, not "unstable".
        stability: None,
        ..Evidence::none()
    };
    row.quality.evidence = StoredEvidence(Some(evidence));
    row.quality.reason = c.reason.clone();
    row
}

/// `clo_` and 16 hex digits of SHA-256 over the tenant, the upload and the pair.
fn closure_id(tenant_id: &str, upload: &str, source: &str, target: &str) -> String {
    let digest = Sha256::digest(format!("{tenant_id}\0{upload}\0{source}\0{target}").as_bytes());
    let hex: String = digest.iter().take(8).map(|b| format!("{b:02x}")).collect();
    format!("clo_{hex}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closure_ids_are_stable_and_distinct() {
        let a = closure_id("t", "m3", "m3", "m1");
        assert_eq!(a, closure_id("t", "m3", "m3", "m1"));
        assert!(a.starts_with("clo_") && a.len() == 20, "{a}");
        assert_ne!(a, closure_id("t", "m3", "m1", "m3"));
        assert_ne!(a, closure_id("u", "m3", "m3", "m1"));
        assert_ne!(a, closure_id("t", "m4", "m3", "m1"));
    }
}
