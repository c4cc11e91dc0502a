//! How far apart two poses are, and the tolerances within which a pose counts as right.
//!
//! These are the shared truths of the layers above: the merge gate and graph judge
//! registrations by them ([`crate::merge`]), the datasets cut pairs by [`overlap`]
//! ([`crate::dataset`]) and the metrics score against them ([`crate::eval::metrics`], which
//! re-exports them). The ColabSfM paper's registration recall (Sec. 4): rotation error below
//! [`RR_ROTATION_DEG`] and translation error below [`RR_TRANSLATION`], in normalised units.

use nalgebra::Point3;

use crate::geometry::spatial::KdIndex;
use crate::geometry::transform::Sim3;

/// Registration recall: rotation error below this many degrees...
pub const RR_ROTATION_DEG: f64 = 5.0;
/// ...and translation error below this (normalised units).
pub const RR_TRANSLATION: f64 = 0.05;
/// Distance threshold of the overlap computation (normalised units, supplementary).
pub const OVERLAP_TAU: f64 = 0.1;

/// Geodesic rotation error in degrees, `acos((tr(R_estᵀ R_gt) − 1) / 2)`, in `[0, 180]`.
///
/// Computed from both the trace and the skew part (`atan2`), which stays accurate for tiny
/// angles where `acos` loses precision. Scales and translations are ignored.
pub fn rotation_error_deg(est: &Sim3, gt: &Sim3) -> f64 {
    let angle = crate::geometry::transform::angle_between(&est.rotation, &gt.rotation).to_degrees();
    if angle.is_finite() {
        angle
    } else {
        f64::INFINITY
    }
}

/// Translation error `|est(c) − gt(c)| / unit`, evaluated at the source centroid `c`.
///
/// Measuring at the centroid (instead of comparing translation vectors) keeps a far-away frame
/// origin from inflating the error through the rotation error. `est`, `gt` and `source_centroid`
/// may be in map coordinates, in which case `unit` is the length of one normalised unit in target
/// map coordinates and the result is in normalised units, comparable with [`RR_TRANSLATION`].
/// For transforms between the normalised frames pass `unit = 1` (the normalised source centroid
/// is then ≈ the origin and this reduces to the paper's `|t − t_GT|`). Returns infinity when
/// `unit` is not positive and finite or the result is not finite.
pub fn translation_error(est: &Sim3, gt: &Sim3, source_centroid: &Point3<f64>, unit: f64) -> f64 {
    if !(unit.is_finite() && unit > 0.0) {
        return f64::INFINITY;
    }
    let e = (est.apply(source_centroid) - gt.apply(source_centroid)).norm() / unit;
    if e.is_finite() {
        e
    } else {
        f64::INFINITY
    }
}

/// Relative scale error `|s_est / s_gt − 1|` (infinity when not finite).
pub fn scale_error(est: &Sim3, gt: &Sim3) -> f64 {
    let e = (est.scale / gt.scale - 1.0).abs();
    if e.is_finite() {
        e
    } else {
        f64::INFINITY
    }
}

/// Point-cloud overlap as the approximate intersection over union of the supplementary:
/// `sqrt(IoU(a→b) · IoU(b→a))`, where `IoU(a→b)` is the fraction of `a`'s points whose nearest
/// point of `b` lies within `tau` (inclusive), i.e. the directional intersection over the
/// directional union `|a|`.
///
/// Both slices must already be expressed in the same frame (apply the ground-truth transform to
/// one of them first); `tau` is in the units of that frame (the paper uses [`OVERLAP_TAU`] = 0.1
/// normalised units). Returns a value in `[0, 1]`; `0` when either cloud is empty or `tau` is not
/// a non-negative finite number.
pub fn overlap(a: &[Point3<f64>], b: &[Point3<f64>], tau: f64) -> f64 {
    if a.is_empty() || b.is_empty() || !tau.is_finite() || tau < 0.0 {
        return 0.0;
    }
    let _span = tracing::debug_span!("overlap", a = a.len(), b = b.len()).entered();
    let ab = directional_iou(a, &KdIndex::new(b), tau);
    if ab == 0.0 {
        return 0.0;
    }
    let ba = directional_iou(b, &KdIndex::new(a), tau);
    (ab * ba).sqrt()
}

/// Fraction of `points` whose nearest neighbour in `index` lies within `tau` (inclusive).
fn directional_iou(points: &[Point3<f64>], index: &KdIndex, tau: f64) -> f64 {
    let hits = points
        .iter()
        .filter(|p| index.nearest_within(p, tau).is_some())
        .count();
    hits as f64 / points.len() as f64
}
