//! Conversions between the model/store types and the `colabsfm.v1` messages.

use colabsfm_proto::v1 as pb;
use model::geometry::cloud::{CloudError, PointCloud};
use model::Sim3;
use nalgebra::{Point3, Quaternion, UnitQuaternion, Vector3};

use model::merge::graph::MapGraph;

use crate::store::{JobRow, MapMeta, RegistrationRow};

/// Why a packed cloud is invalid.
#[derive(Debug, thiserror::Error)]
pub enum PackedError {
    #[error("packed cloud: {field} has {got} bytes, expected {expected} (12 per point, {points} points)")]
    Length {
        field: &'static str,
        got: usize,
        expected: usize,
        points: u64,
    },
    #[error("packed cloud has {got} points, more than the limit limits.max_points = {limit}")]
    TooManyPoints { got: u64, limit: u64 },
    #[error("packed cloud: {0}")]
    Cloud(#[from] CloudError),
}

fn f32s(bytes: &[u8]) -> impl Iterator<Item = [f64; 3]> + '_ {
    bytes.chunks_exact(12).map(|c| {
        let f = |i: usize| f64::from(f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]));
        [f(0), f(4), f(8)]
    })
}

/// Decodes a packed cloud (points as f32 little-endian; empty viewpoints = unknown, i.e. each
/// point is its own viewpoint), checking sizes, the point limit and finiteness.
pub fn cloud_from_packed(p: &pb::PackedCloud, max_points: u64) -> Result<PointCloud, PackedError> {
    if p.num_points > max_points {
        return Err(PackedError::TooManyPoints {
            got: p.num_points,
            limit: max_points,
        });
    }
    let n = p.num_points as usize;
    let expected = n * 12;
    let check = |field: &'static str, b: &[u8], optional: bool| {
        if (optional && b.is_empty()) || b.len() == expected {
            Ok(())
        } else {
            Err(PackedError::Length {
                field,
                got: b.len(),
                expected,
                points: p.num_points,
            })
        }
    };
    check("points", &p.points, false)?;
    check("viewpoints", &p.viewpoints, true)?;
    check("normals", &p.normals, true)?;
    let points: Vec<Point3<f64>> = f32s(&p.points).map(Point3::from).collect();
    let viewpoints = if p.viewpoints.is_empty() {
        points.clone()
    } else {
        f32s(&p.viewpoints).map(Point3::from).collect()
    };
    let normals = (!p.normals.is_empty()).then(|| f32s(&p.normals).map(Vector3::from).collect());
    Ok(PointCloud::new(points, viewpoints, normals)?)
}

fn pack<'a>(it: impl Iterator<Item = &'a [f64]>) -> Vec<u8> {
    let mut out = Vec::new();
    for v in it {
        for c in v {
            out.extend_from_slice(&(*c as f32).to_le_bytes());
        }
    }
    out
}

/// Encodes a cloud as a packed message (f32: precision is lost beyond ~7 digits).
pub fn packed_from_cloud(c: &PointCloud) -> pb::PackedCloud {
    pb::PackedCloud {
        num_points: c.len() as u64,
        points: pack(c.points().iter().map(|p| p.coords.as_slice())),
        viewpoints: pack(c.viewpoints().iter().map(|p| p.coords.as_slice())),
        normals: c
            .normals()
            .map(|n| pack(n.iter().map(|v| v.as_slice())))
            .unwrap_or_default(),
    }
}

/// Sim3 message (with the row-major 4×4).
pub fn sim3_to_pb(s: &Sim3) -> pb::Sim3 {
    let q = s.quaternion();
    pb::Sim3 {
        scale: s.scale,
        rotation: Some(pb::Quaternion {
            w: q.w,
            x: q.i,
            y: q.j,
            z: q.k,
        }),
        translation: Some(pb::Vec3 {
            x: s.translation.x,
            y: s.translation.y,
            z: s.translation.z,
        }),
        matrix: s.matrix_rows().iter().flatten().copied().collect(),
    }
}

/// Sim3 from a message (rotation quaternion normalised; identity when absent).
pub fn sim3_from_pb(s: &pb::Sim3) -> Sim3 {
    let q = s.rotation.as_ref().map_or(UnitQuaternion::identity(), |q| {
        UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z))
    });
    let t = s
        .translation
        .as_ref()
        .map_or(Vector3::zeros(), |t| Vector3::new(t.x, t.y, t.z));
    Sim3::new(s.scale, q.to_rotation_matrix(), t)
}

pub fn map_to_pb(m: &MapMeta, merge_job_ids: Vec<String>) -> pb::Map {
    pb::Map {
        id: m.id.clone(),
        name: m.name.clone(),
        format: m.format.clone(),
        num_points: m.num_points.max(0) as u64,
        num_viewpoints: m.num_viewpoints.max(0) as u64,
        has_normals: m.has_normals,
        created_at_ms: m.created_at,
        stored_bytes: m.stored_bytes.max(0) as u64,
        merge_job_ids,
        // Written by the server as a JSON object; anything else reads as no labels.
        labels: serde_json::from_str(&m.labels).unwrap_or_default(),
        geo: geo_hint(m).map(|h| pb::GeoHint {
            latitude_deg: h.position.latitude_deg,
            longitude_deg: h.position.longitude_deg,
            height_m: h.position.height_m,
            accuracy_m: h.accuracy_m,
        }),
        device_frame: device_frame(m).map(|f| device_frame_to_pb(&f)),
    }
}

/// A stored map's device frame (written by the server as JSON; anything else reads as none).
pub fn device_frame(m: &MapMeta) -> Option<model::registration::gravity::DeviceFrame> {
    m.device_frame
        .as_deref()
        .and_then(|g| serde_json::from_str(g).ok())
}

/// A device frame on the wire (`up` normalised, accuracies filled in).
pub fn device_frame_to_pb(f: &model::registration::gravity::DeviceFrame) -> pb::DeviceFrame {
    pb::DeviceFrame {
        up: Some(pb::Vec3 {
            x: f.up.x,
            y: f.up.y,
            z: f.up.z,
        }),
        metric: f.metric,
        up_accuracy_deg: f.up_accuracy_deg,
        scale_accuracy: f.scale_accuracy,
    }
}

/// A stored map's geo hint (written by the server as JSON; anything else reads as none).
pub fn geo_hint(m: &MapMeta) -> Option<model::merge::georef::GeoHint> {
    m.geo.as_deref().and_then(|g| serde_json::from_str(g).ok())
}

/// A GeoPose message.
pub fn geopose_to_pb(g: &model::merge::georef::GeoPose) -> pb::GeoPose {
    let q = g.orientation.as_ref();
    pb::GeoPose {
        latitude_deg: g.position.latitude_deg,
        longitude_deg: g.position.longitude_deg,
        height_m: g.position.height_m,
        quaternion: Some(pb::Quaternion {
            w: q.w,
            x: q.i,
            y: q.j,
            z: q.k,
        }),
        scale: g.scale,
    }
}

/// A Georeference message.
pub fn georeference_to_pb(g: &model::merge::georef::Georeference) -> pb::Georeference {
    pb::Georeference {
        origin_latitude_deg: g.origin.latitude_deg,
        origin_longitude_deg: g.origin.longitude_deg,
        origin_height_m: g.origin.height_m,
        enu_from_component: Some(sim3_to_pb(&g.enu_from_component)),
        rms_m: g.rms_m,
        hints: g.hints as u32,
    }
}

pub fn quality_to_pb(r: &RegistrationRow) -> pb::Quality {
    pb::Quality {
        correspondences: r.quality.correspondences.max(0) as u64,
        inliers: r.quality.inliers.max(0) as u64,
        inlier_ratio: r.quality.inlier_ratio,
        estimated_overlap: r.quality.overlap,
        accepted: r.quality.accepted,
        reason: r.quality.reason.clone(),
        score: r.quality.score,
        tentative: r.quality.tentative,
        confidence: r.quality.confidence,
        evidence: r.quality.evidence.0.map(|e| pb::Evidence {
            tight_score: e.tight_score,
            normal_agreement: e.normal_agreement,
            residual: e.residual,
            free_space_violation: e.violation,
            fitness: e.fitness,
            direction_disagreement: e.direction_disagreement,
        }),
    }
}

pub fn registration_to_pb(r: &RegistrationRow) -> pb::Registration {
    pb::Registration {
        id: r.id.clone(),
        source_map_id: r.source_map_id.clone().unwrap_or_default(),
        target_map_id: r.target_map_id.clone().unwrap_or_default(),
        mode: r.mode.as_str().to_string(),
        method: r.method.encode(),
        matcher: r
            .method
            .matcher()
            .map(|m| m.as_str().to_string())
            .unwrap_or_default(),
        model_version: r.model_version.clone(),
        target_from_source: Some(sim3_to_pb(&r.target_from_source)),
        quality: Some(quality_to_pb(r)),
        timings: r
            .timings
            .0
            .iter()
            .map(|t| pb::Timing {
                stage: t.stage.clone(),
                ms: t.ms,
            })
            .collect(),
        source_points: r.source_points.max(0) as u64,
        target_points: r.target_points.max(0) as u64,
        created_at_ms: r.created_at,
        origin: r.origin.as_str().to_string(),
        candidates: r
            .candidates
            .0
            .iter()
            .map(|c| pb::Candidate {
                method: c.method.as_str().to_string(),
                score: c.score,
                fitness: c.fitness,
                inliers: c.inliers as u64,
                error: c.error.clone().unwrap_or_default(),
                kept: c.kept,
            })
            .collect(),
    }
}

pub fn job_to_pb(j: &JobRow) -> pb::Job {
    pb::Job {
        id: j.id.clone(),
        state: j.state.as_str().to_string(),
        attempts: j.attempts.clamp(0, i64::from(u32::MAX)) as u32,
        error: j.error.clone(),
        registration_id: j.registration_id.clone().unwrap_or_default(),
        created_at_ms: j.created_at,
        updated_at_ms: j.updated_at,
        kind: j.kind.as_str().to_string(),
        source_map_id: j.source_map_id.clone().unwrap_or_default(),
        target_map_id: j.target_map_id.clone().unwrap_or_default(),
        tenant_id: j.tenant_id.clone(),
        max_attempts: j.max_attempts.clamp(0, i64::from(u32::MAX)) as u32,
    }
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
                component_from_map: Some(sim3_to_pb(&n.component_from_map)),
                geopose: None,
            })
            .collect(),
        edges: g
            .edges
            .iter()
            .map(|e| pb::GraphEdge {
                registration_id: e.edge.registration_id.clone(),
                source_map_id: e.edge.source.clone(),
                target_map_id: e.edge.target.clone(),
                target_from_source: Some(sim3_to_pb(&e.edge.target_from_source)),
                quality: None,
                status: e.status.as_str().to_string(),
                residual_rotation_deg: e.residual.rotation_deg,
                residual_translation: e.residual.translation,
                residual_log_scale: e.residual.log_scale,
                support: e.support as u32,
                reason: e.reason.clone(),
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
                georeference: None,
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    fn packed_roundtrip_and_errors() {
        let pts = vec![Point3::new(1.0, 2.0, 3.0), Point3::new(-4.0, 0.5, 0.25)];
        let c = PointCloud::new(pts.clone(), pts.clone(), None).unwrap();
        let p = packed_from_cloud(&c);
        assert_eq!(cloud_from_packed(&p, 10).unwrap(), c);
        assert!(matches!(
            cloud_from_packed(&p, 1),
            Err(PackedError::TooManyPoints { .. })
        ));
        let mut bad = p.clone();
        bad.points.pop();
        assert!(matches!(
            cloud_from_packed(&bad, 10),
            Err(PackedError::Length { .. })
        ));
        let mut nan = p.clone();
        nan.points[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            cloud_from_packed(&nan, 10),
            Err(PackedError::Cloud(_))
        ));
        let empty = pb::PackedCloud::default();
        assert!(matches!(
            cloud_from_packed(&empty, 10),
            Err(PackedError::Cloud(CloudError::Empty))
        ));
    }

    #[test]
    fn sim3_roundtrip() {
        let s = Sim3::new(
            1.7,
            Rotation3::from_euler_angles(0.1, 0.9, -2.0),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let m = sim3_to_pb(&s);
        assert_eq!(m.matrix.len(), 16);
        let back = sim3_from_pb(&m);
        assert!((back.matrix() - s.matrix()).abs().max() < 1e-12);
    }
}
