//! Registering a map against a component's merged map.
//!
//! A map that pair registrations leave alone may still register onto the union of a
//! component's maps: the merged map covers more of the place than any one member, so more of
//! the new map overlaps it. Such a registration is found in the component frame
//! (`component_from_source`) and then expressed as a registration onto one member, the
//! *anchor*: the member under which the new map overlaps most. Its score is the two-way score
//! of the new map and the anchor ([`pair_score`]), so the gate judges it on the same scale as a
//! pair registration — the two-way score against the whole merged map would be small for any
//! map that covers only part of the component. The edge it gives is frame-independent
//! (`anchor_from_source`), so it stays valid when the component's frame changes.

use crate::geometry::cloud::{CloudError, PointCloud};
use crate::geometry::transform::Sim3;
use crate::registration::pipeline::{pair_score, RegisterOptions, Registration};
use crate::registration::prepare::Prepared;

/// The merged map of a component: every member's cloud mapped by its `component_from_map`
/// into the component frame (points, viewpoints and normals), concatenated in the given
/// order; normals only when every member has them. Errors only when `members` is empty.
pub fn merged_cloud(members: &[(&PointCloud, Sim3)]) -> Result<PointCloud, CloudError> {
    let n: usize = members.iter().map(|(c, _)| c.len()).sum();
    let mut points = Vec::with_capacity(n);
    let mut viewpoints = Vec::with_capacity(n);
    let mut normals = members
        .iter()
        .all(|(c, _)| c.normals().is_some())
        .then(|| Vec::with_capacity(n));
    for (cloud, component_from_map) in members {
        let moved = cloud.transformed(component_from_map);
        points.extend_from_slice(moved.points());
        viewpoints.extend_from_slice(moved.viewpoints());
        if let (Some(all), Some(these)) = (normals.as_mut(), moved.normals()) {
            all.extend_from_slice(these);
        }
    }
    PointCloud::new(points, viewpoints, normals)
}

/// The member a component registration is recorded against.
#[derive(Debug, Clone, PartialEq)]
pub struct Anchor {
    /// Index into the `members` given to [`anchor`].
    pub member: usize,
    /// `anchor_from_source`: the registration re-expressed onto that member.
    pub target_from_source: Sim3,
    /// [`pair_score`] of the source and that member under it.
    pub score: f64,
}

/// Of `members` (each prepared, with its `component_from_map`), the one under which `source`
/// placed by `component_from_source` has the highest two-way score; ties go to the earlier.
/// `None` when there are no members.
pub fn anchor(
    source: &Prepared,
    members: &[(&Prepared, Sim3)],
    component_from_source: &Sim3,
    opts: &RegisterOptions,
) -> Option<Anchor> {
    let mut best: Option<Anchor> = None;
    for (k, (member, component_from_member)) in members.iter().enumerate() {
        let member_from_source = component_from_member.inverse() * *component_from_source;
        let score = pair_score(source, member, &member_from_source, opts);
        if best.as_ref().is_none_or(|b| score > b.score) {
            best = Some(Anchor {
                member: k,
                target_from_source: member_from_source,
                score,
            });
        }
    }
    best
}

/// A registration onto a component's merged map re-expressed onto its anchor member: the
/// transform (and each matcher candidate's) becomes `anchor_from_source`, the score the
/// anchor's; correspondence counts, fitness and timings stay those of the merged registration.
pub fn onto_anchor(
    reg: &Registration,
    anchor: &Anchor,
    component_from_anchor: &Sim3,
    anchor_points: usize,
) -> Registration {
    let anchor_from_component = component_from_anchor.inverse();
    let mut out = reg.clone();
    out.target_from_source = anchor.target_from_source;
    out.score = anchor.score;
    out.target_points = anchor_points;
    for c in &mut out.candidates {
        c.target_from_source = c.target_from_source.map(|t| anchor_from_component * t);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::transform::angle_between;
    use crate::registration::prepare::{prepare, PrepareOptions};
    use nalgebra::{Point3, Rotation3, Vector3};

    fn sim3(scale: f64, axis_angle: Vector3<f64>, t: Vector3<f64>) -> Sim3 {
        Sim3::new(scale, Rotation3::new(axis_angle), t)
    }

    /// A box-shaped shell of points seen from outside; `x0..x1` is the part kept.
    fn part(x0: f64, x1: f64) -> PointCloud {
        let mut pts = Vec::new();
        let mut vps = Vec::new();
        let (nx, ny) = (60, 20);
        for i in 0..nx {
            for j in 0..ny {
                let x = -3.0 + 6.0 * i as f64 / nx as f64;
                if x < x0 || x >= x1 {
                    continue;
                }
                let y = -1.0 + 2.0 * j as f64 / ny as f64;
                let z = 0.3 * (2.0 * x).sin() * (3.0 * y).cos();
                pts.push(Point3::new(x, y, z));
                vps.push(Point3::new(x, y, 4.0));
            }
        }
        PointCloud::new(pts, vps, None).expect("cloud")
    }

    #[test]
    fn the_merged_map_holds_every_member_in_the_component_frame() {
        let a = part(-3.0, 0.5);
        let b_world = part(-0.5, 3.0);
        let component_from_b = sim3(
            2.0,
            Vector3::new(0.0, 0.0, 0.7),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let b = b_world.transformed(&component_from_b.inverse());
        let merged =
            merged_cloud(&[(&a, Sim3::identity()), (&b, component_from_b)]).expect("merged");
        assert_eq!(merged.len(), a.len() + b.len());
        for (p, q) in merged.points()[a.len()..].iter().zip(b_world.points()) {
            assert!((p - q).norm() < 1e-9);
        }
        assert!(merged_cloud(&[]).is_err());
    }

    #[test]
    fn the_anchor_is_the_member_the_source_overlaps_and_its_transform_is_relative() {
        let opts = RegisterOptions::default();
        let popts = PrepareOptions::default();
        // Component frame = world. Member 0 covers the left, member 1 the right; the source
        // covers the right too.
        let left = part(-3.0, 0.0);
        let right_world = part(0.0, 3.0);
        let component_from_right = sim3(
            0.5,
            Vector3::new(0.3, 0.0, 0.0),
            Vector3::new(-2.0, 0.0, 1.0),
        );
        let right = right_world.transformed(&component_from_right.inverse());
        let component_from_source = sim3(
            3.0,
            Vector3::new(0.0, 0.4, 0.0),
            Vector3::new(0.0, 5.0, 0.0),
        );
        let source = part(0.5, 3.0).transformed(&component_from_source.inverse());
        let (pl, pr, ps) = (
            prepare(&left, &popts).expect("left"),
            prepare(&right, &popts).expect("right"),
            prepare(&source, &popts).expect("source"),
        );
        let members = [(&pl, Sim3::identity()), (&pr, component_from_right)];
        let a = anchor(&ps, &members, &component_from_source, &opts).expect("anchor");
        assert_eq!(a.member, 1);
        assert!(a.score > 0.8, "score {}", a.score);
        let truth = component_from_right.inverse() * component_from_source;
        assert!(angle_between(&a.target_from_source.rotation, &truth.rotation) < 1e-6);
        assert!((a.target_from_source.scale - truth.scale).abs() < 1e-9);
        // The other member barely overlaps the source.
        let other = pair_score(&ps, &pl, &component_from_source, &opts);
        assert!(other < 0.2, "left member score {other}");
    }
}
