//! Evidence about one registration beyond its RANSAC figures: how tightly, and from which side,
//! the two maps' surfaces coincide under the transform. These are the inputs of the merge
//! confidence ([`crate::merge::confidence`]).
//!
//! Every distance is in the target's normalised units (`x_normalised = (x_map − centroid) /
//! unit`, [`crate::registration::prepare::Prepared::normalise`], the pair normalised by the
//! registration's mode), so the figures mean the same for maps of any scale.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::geometry::transform::Sim3;
use crate::merge::gate::{direction_agreement, free_space_violation};
use crate::registration::estimate::verify::mutual_overlap;
use crate::registration::pipeline::Registration;
use crate::registration::prepare::{Normalised, NormalisedPair, Prepared};

/// Radius of [`Evidence::tight_score`], normalised target units: half the score's 0.1.
pub const TIGHT_RADIUS: f64 = 0.05;
/// Radius within which a source point has a target partner for the normal and residual
/// figures, normalised target units (the score's radius).
pub const PARTNER_RADIUS: f64 = 0.1;
/// Two oriented normals agree when the angle between them is below this (degrees).
pub const NORMAL_AGREEMENT_DEG: f64 = 30.0;
/// Points per direction the figures look at (an evenly strided subset).
const MAX_POINTS: usize = 1000;
/// Neighbour radius of the free-space check, in median point spacings (as the gate's overlap).
const VIOLATION_SPACINGS: f64 = 3.0;

/// What one registration's transform does to the two maps. All fractions are in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Evidence {
    /// [`Registration::score`]: two-way overlap at 0.1.
    pub score: f64,
    /// The same two-way overlap at [`TIGHT_RADIUS`]: a right pose keeps most of its overlap
    /// at half the radius, a pose that only grazes the other surface loses it.
    pub tight_score: f64,
    /// Of the source points with a target point within [`PARTNER_RADIUS`], the fraction whose
    /// normal (oriented toward its camera) is within [`NORMAL_AGREEMENT_DEG`] of the nearest
    /// target point's: two maps of one surface see it from the same side.
    pub normal_agreement: f64,
    /// Median distance of those partnered source points to their target partner, as a
    /// fraction of [`PARTNER_RADIUS`].
    pub residual: f64,
    /// [`free_space_violation`] at 3 spacings: rays of one map blocked by the other's points.
    pub violation: f64,
    /// RANSAC inliers and inlier ratio of the final transform.
    pub inliers: usize,
    pub inlier_ratio: f64,
    /// [`Registration::fitness`].
    pub fitness: f64,
    /// Both directions registered ([`Registration::other_direction`]): how far apart their
    /// two estimates are, [`crate::merge::gate::Agreement::disagreement`] (1 at the edge of the right-pose
    /// tolerance, 5° and 0.05 target units). `None` when only one direction found a transform.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direction_disagreement: Option<f64>,
    /// [`Registration::ambiguity`]: how well a distinct pose explains the pair, over the
    /// result (0 none; near 1 symmetric or repeated geometry). 0 for evidence recorded before
    /// it was measured.
    #[serde(default)]
    pub ambiguity: f64,
    /// Geometric stability of the overlap under the transform ([`stability`]): how well the
    /// partnered surfaces pin down all six rigid degrees of freedom, in `[0, 1]` (0: a plane or
    /// a cylinder, which leave a slide or a turn free; about 0.1–0.3 for a corner of a room).
    /// Places that are flat where the two maps overlap can be laid onto each other anywhere,
    /// so such a registration says nothing about where the maps are. `None` for evidence
    /// recorded before it was measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stability: Option<f64>,
}

impl Evidence {
    /// The evidence of no transform: no overlap, every ray violated.
    pub fn none() -> Self {
        Evidence {
            score: 0.0,
            tight_score: 0.0,
            normal_agreement: 0.0,
            residual: 1.0,
            violation: 1.0,
            inliers: 0,
            inlier_ratio: 0.0,
            fitness: 0.0,
            direction_disagreement: None,
            ambiguity: 0.0,
            stability: Some(0.0),
        }
    }

    /// The evidence of `reg`, a registration of `source` onto `target` (prepared, in their
    /// maps' frames). An invalid transform gives zero overlap figures and violation 1.
    pub fn measure(
        reg: &Registration,
        source: &Prepared,
        target: &Prepared,
        normalised: &NormalisedPair,
    ) -> Self {
        let finite = |x: f64| if x.is_finite() { x } else { 0.0 };
        let mut e = Evidence {
            score: finite(reg.score),
            inliers: reg.inliers,
            inlier_ratio: finite(reg.inlier_ratio),
            fitness: finite(reg.fitness),
            ambiguity: finite(reg.ambiguity),
            ..Evidence::none()
        };
        if !reg.target_from_source.is_valid() {
            return e;
        }
        let _s = tracing::debug_span!("evidence").entered();
        let (ns, nt) = (&normalised.source, &normalised.target);
        let t = normalised.transform(&reg.target_from_source);
        e.tight_score = mutual_overlap(
            ns.cloud.points(),
            &ns.index,
            nt.cloud.points(),
            &nt.index,
            &t,
            TIGHT_RADIUS,
            MAX_POINTS,
        )
        .score();
        let surfaces = surface_agreement(ns, nt, &t);
        e.normal_agreement = surfaces.normal_agreement;
        e.residual = surfaces.residual;
        e.stability = Some(surfaces.stability);
        e.violation =
            free_space_violation(source, target, &reg.target_from_source, VIOLATION_SPACINGS);
        e.direction_disagreement =
            direction_agreement(reg, source, target).map(|a| a.disagreement());
        e
    }
}

/// What the partnered points of a moved source say about the two surfaces.
struct SurfaceAgreement {
    /// Fraction of partners whose normals agree ([`Evidence::normal_agreement`]).
    normal_agreement: f64,
    /// Median partner distance, fraction of [`PARTNER_RADIUS`] ([`Evidence::residual`]).
    residual: f64,
    /// [`stability`] of the partnered target surface ([`Evidence::stability`]).
    stability: f64,
}

/// Normal agreement, median partner distance and stability of the normalised source under `t`
/// against the normalised target; (0, 1, 0) without partners.
fn surface_agreement(source: &Normalised, target: &Normalised, t: &Sim3) -> SurfaceAgreement {
    let none = SurfaceAgreement {
        normal_agreement: 0.0,
        residual: 1.0,
        stability: 0.0,
    };
    let (Some(sn), Some(tn)) = (source.cloud.normals(), target.cloud.normals()) else {
        return none;
    };
    let points = source.cloud.points();
    let step = (points.len() / MAX_POINTS).max(1);
    let cos_limit = NORMAL_AGREEMENT_DEG.to_radians().cos();
    let mut distances = Vec::new();
    let mut partners = Vec::new();
    let mut agreeing = 0usize;
    for (p, n) in points.iter().zip(sn).step_by(step) {
        let q: Point3<f64> = t.apply(p);
        if let Some(nb) = target.index.nearest_within(&q, PARTNER_RADIUS) {
            distances.push(nb.dist2.sqrt() / PARTNER_RADIUS);
            let moved = t.rotation * n;
            agreeing += usize::from(moved.dot(&tn[nb.index]) >= cos_limit);
            partners.push((target.cloud.points()[nb.index], tn[nb.index]));
        }
    }
    if distances.is_empty() {
        return none;
    }
    let partnered = distances.len();
    let (_, median, _) = distances.select_nth_unstable_by(partnered / 2, f64::total_cmp);
    SurfaceAgreement {
        normal_agreement: agreeing as f64 / partnered as f64,
        residual: *median,
        stability: stability(&partners),
    }
}

/// Geometric stability of point-to-plane alignment on `surface` (points with unit normals):
/// the smallest eigenvalue of the 6 × 6 constraint matrix `Σ [(p − c) / r × n; n] [..]ᵀ / N`
/// over its largest (`c` the centroid, `r` the RMS distance to it, so the figure is free of
/// scale and frame). A slide or turn that moves every point along its own surface changes no
/// point-to-plane distance; its eigenvalue is 0. In `[0, 1]`; 0 with fewer than six points.
pub fn stability(surface: &[(Point3<f64>, nalgebra::Vector3<f64>)]) -> f64 {
    if surface.len() < 6 {
        return 0.0;
    }
    let n = surface.len() as f64;
    let centroid = surface
        .iter()
        .map(|(p, _)| p.coords)
        .sum::<nalgebra::Vector3<f64>>()
        / n;
    let rms = (surface
        .iter()
        .map(|(p, _)| (p.coords - centroid).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    if !(rms > 0.0 && rms.is_finite()) {
        return 0.0;
    }
    let mut c = nalgebra::Matrix6::<f64>::zeros();
    for (p, normal) in surface {
        let arm = (p.coords - centroid) / rms;
        let turn = arm.cross(normal);
        let row = nalgebra::Vector6::new(turn.x, turn.y, turn.z, normal.x, normal.y, normal.z);
        c += row * row.transpose();
    }
    let eigen = nalgebra::SymmetricEigen::new(c / n).eigenvalues;
    let (lo, hi) = eigen.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &v| {
        (lo.min(v), hi.max(v))
    });
    if hi > 0.0 && lo.is_finite() {
        (lo.max(0.0) / hi).min(1.0)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::cloud::PointCloud;
    use crate::registration::prepare::{prepare, PrepareOptions};
    use nalgebra::{Rotation3, Vector3};

    /// A box-like room seen from inside: points on a floor and two walls, cameras near the
    /// middle, so oriented normals point inward.
    fn room() -> Prepared {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let (u, v) = (i as f64 / 39.0 * 4.0, j as f64 / 39.0 * 4.0);
                pts.push(Point3::new(u, v, 0.0));
                pts.push(Point3::new(u, 0.0, v * 0.6));
                pts.push(Point3::new(0.0, u, v * 0.6));
            }
        }
        let vps = vec![Point3::new(2.0, 2.0, 1.2); pts.len()];
        let cloud = PointCloud::new(pts, vps, None).unwrap();
        prepare(&cloud, &PrepareOptions::default()).unwrap()
    }

    /// The prepared room's points with their normals, as [`stability`] takes them.
    fn surface(p: &Prepared) -> Vec<(Point3<f64>, Vector3<f64>)> {
        p.cloud
            .points()
            .iter()
            .copied()
            .zip(p.cloud.normals().unwrap().iter().copied())
            .collect()
    }

    fn registration(t: Sim3) -> Registration {
        Registration {
            target_from_source: t,
            mode: crate::geometry::transform::Mode::Se3,
            method: crate::registration::method::MatcherKind::Fpfh,
            model: String::new(),
            candidates: Vec::new(),
            correspondences: 100,
            inliers: 50,
            inlier_ratio: 0.5,
            fitness: 0.9,
            score: 0.9,
            ambiguity: 0.0,
            reversed: false,
            other_direction: None,
            source_points: 0,
            target_points: 0,
            timings: Vec::new(),
        }
    }

    /// [`Evidence::measure`] of `reg` of `a` onto itself, in the pair's own normalisation.
    fn measured(reg: &Registration, a: &Prepared) -> Evidence {
        Evidence::measure(reg, a, a, &NormalisedPair::new(a, a, reg.mode))
    }

    #[test]
    fn the_identity_agrees_and_a_flip_does_not() {
        let a = room();
        let right = measured(&registration(Sim3::identity()), &a);
        assert!(right.tight_score > 0.95, "{right:?}");
        assert_eq!(right.normal_agreement, 1.0, "{right:?}");
        assert!(right.residual < 0.05, "{right:?}");
        // Mirrored through the floor: the floor coincides but is seen from below.
        let flip = Sim3::new(
            1.0,
            Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
            Vector3::new(0.0, 4.0, 0.0),
        );
        let wrong = measured(&registration(flip), &a);
        assert!(
            wrong.normal_agreement < 0.5,
            "flipped floor agrees: {wrong:?}"
        );
    }

    /// A flat ground leaves two slides and a turn free; a corner of a room pins all six.
    #[test]
    fn a_plane_is_unstable_and_a_room_corner_is_not() {
        let up = Vector3::z();
        let plane: Vec<_> = (0..400)
            .map(|i| (Point3::new((i % 20) as f64, (i / 20) as f64, 0.0), up))
            .collect();
        assert!(stability(&plane) < 1e-9, "{}", stability(&plane));
        let a = room();
        let corner = surface(&a);
        let s = stability(&corner);
        assert!(s > 0.02, "room corner stability {s}");
        // The same in any frame and at any scale.
        let t = Sim3::new(
            7.0,
            Rotation3::from_euler_angles(0.3, -1.1, 2.0),
            Vector3::new(5.0, -3.0, 9.0),
        );
        let moved: Vec<_> = corner
            .iter()
            .map(|(p, n)| (t.apply(p), t.rotation * n))
            .collect();
        assert!((stability(&moved) - s).abs() < 1e-9);
        // A ground with one low block is barely pinned, far less than the corner.
        let mut ground = plane.clone();
        ground.extend((0..4).map(|i| (Point3::new(9.0 + i as f64 * 0.2, 9.0, 0.1), Vector3::x())));
        assert!(stability(&ground) < s / 10.0, "{}", stability(&ground));
        assert_eq!(stability(&plane[..5]), 0.0);
        let e = measured(&registration(Sim3::identity()), &a);
        assert!(e.stability.is_some_and(|v| v > 0.02), "{e:?}");
    }

    /// Two parallel planes 0.05 normalised units apart, seen from the same side: every
    /// partner is 0.05 away (a residual of half the partner radius), every normal agrees, and a
    /// plane pins no pose (stability 0).
    #[test]
    fn the_residual_is_the_partner_distance_over_the_radius() {
        let normalised = |z: f64| {
            let pts: Vec<Point3<f64>> = (0..400)
                .map(|i| Point3::new((i % 20) as f64 * 0.02, (i / 20) as f64 * 0.02, z))
                .collect();
            let vps = vec![Point3::new(0.2, 0.2, 1.0); pts.len()];
            let normals = vec![Vector3::z(); pts.len()];
            let cloud = PointCloud::new(pts, vps, Some(normals)).unwrap();
            let index = crate::geometry::spatial::KdIndex::new(cloud.points());
            Normalised {
                cloud,
                normalised_from_map: Sim3::identity(),
                index,
            }
        };
        let (source, target) = (normalised(0.05), normalised(0.0));
        let a = surface_agreement(&source, &target, &Sim3::identity());
        assert!((a.residual - 0.5).abs() < 1e-9, "residual {}", a.residual);
        assert_eq!(a.normal_agreement, 1.0);
        assert!(a.stability < 1e-9, "stability {}", a.stability);
    }

    /// The registration's own figures are carried into its evidence as they are.
    #[test]
    fn the_registrations_figures_are_kept() {
        let a = room();
        let mut reg = registration(Sim3::identity());
        reg.score = 0.61;
        reg.inliers = 37;
        reg.inlier_ratio = 0.23;
        reg.fitness = 0.77;
        reg.ambiguity = 0.42;
        let e = measured(&reg, &a);
        assert_eq!(
            (e.score, e.inliers, e.inlier_ratio, e.fitness, e.ambiguity),
            (0.61, 37, 0.23, 0.77, 0.42)
        );
    }

    /// The room corner's stability, pinned: the smallest over the largest eigenvalue, as the
    /// doc comment defines it (a change of the formula shows here first).
    #[test]
    fn the_room_corners_stability_is_pinned() {
        let a = room();
        let corner = surface(&a);
        let s = stability(&corner);
        assert!((s - PINNED_ROOM_STABILITY).abs() < 1e-6, "{s}");
    }

    /// Measured on this configuration when the figure was introduced.
    const PINNED_ROOM_STABILITY: f64 = 0.183_420_495;

    #[test]
    fn an_invalid_transform_has_no_overlap() {
        let a = room();
        let mut bad = Sim3::identity();
        bad.scale = f64::NAN;
        let e = measured(&registration(bad), &a);
        assert_eq!((e.tight_score, e.violation), (0.0, 1.0));
    }
}
