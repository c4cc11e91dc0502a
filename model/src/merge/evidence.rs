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
use crate::registration::prepare::{normalise_pair, normalised_transform, Normalised, Prepared};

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
        }
    }

    /// The evidence of `reg`, a registration of `source` onto `target` (prepared, in their
    /// maps' frames). An invalid transform gives zero overlap figures and violation 1.
    pub fn measure(reg: &Registration, source: &Prepared, target: &Prepared) -> Self {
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
        let (ns, nt) = normalise_pair(source, target, reg.mode);
        let t = normalised_transform(&ns, &nt, &reg.target_from_source);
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
        let (agreement, residual) = surface_agreement(&ns, &nt, &t);
        e.normal_agreement = agreement;
        e.residual = residual;
        e.violation =
            free_space_violation(source, target, &reg.target_from_source, VIOLATION_SPACINGS);
        e.direction_disagreement =
            direction_agreement(reg, source, target).map(|a| a.disagreement());
        e
    }
}

/// Normal agreement and median partner distance (fraction of [`PARTNER_RADIUS`]) of the
/// normalised source under `t` against the normalised target; (0, 1) without partners.
fn surface_agreement(source: &Normalised, target: &Normalised, t: &Sim3) -> (f64, f64) {
    let (Some(sn), Some(tn)) = (source.cloud.normals(), target.cloud.normals()) else {
        return (0.0, 1.0);
    };
    let points = source.cloud.points();
    let step = (points.len() / MAX_POINTS).max(1);
    let cos_limit = NORMAL_AGREEMENT_DEG.to_radians().cos();
    let mut distances = Vec::new();
    let mut agreeing = 0usize;
    for (p, n) in points.iter().zip(sn).step_by(step) {
        let q: Point3<f64> = t.apply(p);
        if let Some(nb) = target.index.nearest_within(&q, PARTNER_RADIUS) {
            distances.push(nb.dist2.sqrt() / PARTNER_RADIUS);
            let moved = t.rotation * n;
            agreeing += usize::from(moved.dot(&tn[nb.index]) >= cos_limit);
        }
    }
    if distances.is_empty() {
        return (0.0, 1.0);
    }
    let partnered = distances.len();
    let (_, median, _) = distances.select_nth_unstable_by(partnered / 2, f64::total_cmp);
    (agreeing as f64 / partnered as f64, *median)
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

    #[test]
    fn the_identity_agrees_and_a_flip_does_not() {
        let a = room();
        let right = Evidence::measure(&registration(Sim3::identity()), &a, &a);
        assert!(right.tight_score > 0.95, "{right:?}");
        assert!(right.normal_agreement > 0.95, "{right:?}");
        assert!(right.residual < 0.05, "{right:?}");
        // Mirrored through the floor: the floor coincides but is seen from below.
        let flip = Sim3::new(
            1.0,
            Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
            Vector3::new(0.0, 4.0, 0.0),
        );
        let wrong = Evidence::measure(&registration(flip), &a, &a);
        assert!(
            wrong.normal_agreement < 0.5,
            "flipped floor agrees: {wrong:?}"
        );
    }

    #[test]
    fn an_invalid_transform_has_no_overlap() {
        let a = room();
        let mut bad = Sim3::identity();
        bad.scale = f64::NAN;
        let e = Evidence::measure(&registration(bad), &a, &a);
        assert_eq!((e.tight_score, e.violation), (0.0, 1.0));
    }
}
