//! Registration metrics as defined in the ColabSfM paper (Sec. 4 "Metrics" and supplementary).
//!
//! * Inlier ratio (IR): fraction of putative correspondences whose ground-truth-aligned points
//!   lie within `τ_IR = 0.1` of each other ([`inlier_ratio`]).
//! * Feature matching recall (FMR): fraction of pairs with IR above `τ_FMR = 5 %`.
//! * Registration recall (RR): fraction of pairs with rotation error below 5° and translation
//!   error below 0.05 ([`rotation_error_deg`], [`translation_error`]).
//! * Overlap: approximate intersection over union of two aligned clouds ([`overlap`]).
//!
//! Frames and units: unless stated otherwise, points passed here are in the *normalised* frames
//! produced by [`crate::registration::prepare`], a ground-truth transform `gt` maps the normalised source frame
//! into the normalised target frame (`target_from_source`), and distance thresholds are in
//! normalised target units.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

pub use crate::geometry::pose_error::{
    overlap, rotation_error_deg, scale_error, translation_error, OVERLAP_TAU, RR_ROTATION_DEG,
    RR_TRANSLATION,
};
use crate::geometry::transform::Sim3;
use crate::registration::matching::Correspondence;
use crate::registration::prepare::Normalised;

/// Inlier-ratio distance threshold `τ_IR` (normalised units).
pub const IR_TAU: f64 = 0.1;
/// A pair counts toward FMR when its inlier ratio exceeds this (`τ_FMR`).
pub const FMR_THRESHOLD: f64 = 0.05;
/// Inlier ratio: fraction of `corrs` with `|gt(source[c.source]) − target[c.target]| < tau`.
///
/// `source` and `target` are the points the correspondences index into, in their normalised
/// frames; `gt` maps the normalised source frame into the normalised target frame, and `tau` is
/// in normalised target units (the paper uses [`IR_TAU`] = 0.1). Correspondences with
/// out-of-range indices count as outliers; no correspondences gives 0.
pub fn inlier_ratio(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    corrs: &[Correspondence],
    gt: &Sim3,
    tau: f64,
) -> f64 {
    if corrs.is_empty() {
        return 0.0;
    }
    let tau2 = tau * tau;
    let inliers = corrs
        .iter()
        .filter(|c| match (source.get(c.source), target.get(c.target)) {
            (Some(s), Some(t)) => (gt.apply(s) - t).norm_squared() < tau2,
            _ => false,
        })
        .count();
    inliers as f64 / corrs.len() as f64
}

/// The frame in which a registration's translation error is measured
/// ([`translation_error`]): the source centroid (the origin of the source's normalised frame,
/// in source-map coordinates) and the target's unit (map units per normalised unit).
pub fn error_frame(source: &Normalised, target: &Normalised) -> (Point3<f64>, f64) {
    let centroid = source
        .normalised_from_map
        .inverse()
        .apply(&Point3::origin());
    (centroid, 1.0 / target.normalised_from_map.scale)
}

/// Metrics of one registered pair. Errors are infinite when registration failed.
///
/// Serialised with non-finite numbers as `null` (JSON has no infinity); `null` reads back as
/// infinity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairMetrics {
    /// Inlier ratio of the putative correspondences under the ground truth ([`inlier_ratio`]).
    pub inlier_ratio: f64,
    /// Number of putative correspondences.
    pub correspondences: usize,
    /// Whether the registration produced a (valid) transform.
    pub registered: bool,
    /// Rotation error in degrees ([`rotation_error_deg`]).
    #[serde(with = "non_finite_as_null")]
    pub rotation_error_deg: f64,
    /// Translation error in normalised units ([`translation_error`]).
    #[serde(with = "non_finite_as_null")]
    pub translation_error: f64,
    /// Relative scale error ([`scale_error`]).
    #[serde(with = "non_finite_as_null")]
    pub scale_error: f64,
}

impl PairMetrics {
    /// Metrics of an estimate against the ground truth. `estimate = None` (or an invalid
    /// transform) is a failed registration: infinite errors, not recalled. `source_centroid` and
    /// `unit` are as in [`translation_error`].
    pub fn new(
        estimate: Option<&Sim3>,
        gt: &Sim3,
        source_centroid: &Point3<f64>,
        unit: f64,
        inlier_ratio: f64,
        correspondences: usize,
    ) -> Self {
        let inlier_ratio = if inlier_ratio.is_finite() {
            inlier_ratio
        } else {
            0.0
        };
        match estimate.filter(|e| e.is_valid()) {
            Some(est) => Self {
                inlier_ratio,
                correspondences,
                registered: true,
                rotation_error_deg: rotation_error_deg(est, gt),
                translation_error: translation_error(est, gt, source_centroid, unit),
                scale_error: scale_error(est, gt),
            },
            None => Self::failed(inlier_ratio, correspondences),
        }
    }

    /// A failed registration (no transform): infinite errors.
    pub fn failed(inlier_ratio: f64, correspondences: usize) -> Self {
        Self {
            inlier_ratio: if inlier_ratio.is_finite() {
                inlier_ratio
            } else {
                0.0
            },
            correspondences,
            registered: false,
            rotation_error_deg: f64::INFINITY,
            translation_error: f64::INFINITY,
            scale_error: f64::INFINITY,
        }
    }

    /// Counts toward FMR: inlier ratio above [`FMR_THRESHOLD`].
    pub fn feature_match_recalled(&self) -> bool {
        self.inlier_ratio > FMR_THRESHOLD
    }

    /// Counts toward RR: registered with rotation error below [`RR_ROTATION_DEG`] and translation
    /// error below [`RR_TRANSLATION`].
    pub fn registration_recalled(&self) -> bool {
        self.registered
            && self.rotation_error_deg < RR_ROTATION_DEG
            && self.translation_error < RR_TRANSLATION
    }
}

/// Aggregate over pairs. Rates are fractions in `[0, 1]` (multiply by 100 for the paper's %).
/// Medians count failed pairs as infinite; with no pairs, rates are 0 and medians infinite.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Number of pairs.
    pub count: usize,
    /// Pairs that produced a transform.
    pub registered: usize,
    /// Mean inlier ratio.
    pub mean_inlier_ratio: f64,
    /// Feature matching recall.
    pub feature_match_recall: f64,
    /// Registration recall.
    pub registration_recall: f64,
    /// Median rotation error (degrees).
    #[serde(with = "non_finite_as_null")]
    pub median_rotation_error_deg: f64,
    /// Median translation error (normalised units).
    #[serde(with = "non_finite_as_null")]
    pub median_translation_error: f64,
    /// Median relative scale error.
    #[serde(with = "non_finite_as_null")]
    pub median_scale_error: f64,
}

impl Summary {
    /// Aggregates per-pair metrics (NaN errors count as infinite, NaN inlier ratios as 0).
    pub fn from_pairs(pairs: &[PairMetrics]) -> Self {
        let count = pairs.len();
        let frac = |k: usize| {
            if count > 0 {
                k as f64 / count as f64
            } else {
                0.0
            }
        };
        let ir_sum: f64 = pairs
            .iter()
            .map(|p| {
                if p.inlier_ratio.is_finite() {
                    p.inlier_ratio
                } else {
                    0.0
                }
            })
            .sum();
        Self {
            count,
            registered: pairs.iter().filter(|p| p.registered).count(),
            mean_inlier_ratio: if count > 0 {
                ir_sum / count as f64
            } else {
                0.0
            },
            feature_match_recall: frac(pairs.iter().filter(|p| p.feature_match_recalled()).count()),
            registration_recall: frac(pairs.iter().filter(|p| p.registration_recalled()).count()),
            median_rotation_error_deg: median(pairs.iter().map(|p| p.rotation_error_deg)),
            median_translation_error: median(pairs.iter().map(|p| p.translation_error)),
            median_scale_error: median(pairs.iter().map(|p| p.scale_error)),
        }
    }
}

/// Median (mean of the two middle values for an even count); NaN counts as infinity; empty gives
/// infinity.
pub fn median(values: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = values
        .map(|x| if x.is_nan() { f64::INFINITY } else { x })
        .collect();
    if v.is_empty() {
        return f64::INFINITY;
    }
    v.sort_by(f64::total_cmp);
    let mid = v.len() / 2;
    if v.len() % 2 == 1 {
        v[mid]
    } else {
        let (a, b) = (v[mid - 1], v[mid]);
        if a.is_infinite() || b.is_infinite() {
            a.max(b)
        } else {
            0.5 * (a + b)
        }
    }
}

/// `n / of`, or 0 when `of` is 0 (a rate over nothing).
pub fn fraction(n: usize, of: usize) -> f64 {
    if of == 0 {
        0.0
    } else {
        n as f64 / of as f64
    }
}

/// Serde helper: non-finite `f64` as `null`, `null` read back as `+∞` (failure value).
mod non_finite_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit, Vector3};

    fn grid(nx: usize, ny: usize, nz: usize, step: f64, offset: Vector3<f64>) -> Vec<Point3<f64>> {
        let mut v = Vec::new();
        for i in 0..nx {
            for j in 0..ny {
                for k in 0..nz {
                    v.push(Point3::new(i as f64, j as f64, k as f64) * step + offset);
                }
            }
        }
        v
    }

    #[test]
    fn overlap_identical_disjoint_and_half() {
        let a = grid(20, 10, 5, 0.05, Vector3::zeros());
        assert_eq!(overlap(&a, &a, 0.01), 1.0);
        let far = grid(20, 10, 5, 0.05, Vector3::new(100.0, 0.0, 0.0));
        assert_eq!(overlap(&a, &far, 0.1), 0.0);
        // b covers x ∈ [0.5, 1.45], a covers x ∈ [0, 0.95]: half of each has an exact twin.
        let b = grid(20, 10, 5, 0.05, Vector3::new(0.5, 0.0, 0.0));
        let o = overlap(&a, &b, 0.01);
        assert!((o - 0.5).abs() < 1e-12, "overlap {o}");
        // Unequal sizes: a fully inside c (4× as many points) gives sqrt(1 · 1/4).
        let c = grid(40, 20, 5, 0.05, Vector3::new(-0.5, -0.25, 0.0));
        let o = overlap(&a, &c, 0.01);
        assert!((o - 0.5).abs() < 1e-12, "overlap {o}");
        assert_eq!(overlap(&[], &a, 0.1), 0.0);
        assert_eq!(overlap(&a, &a, f64::NAN), 0.0);
    }

    #[test]
    fn rotation_error_matches_angle() {
        let axis = Unit::new_normalize(Vector3::new(1.0, 2.0, -0.5));
        let base = Sim3::new(
            2.0,
            Rotation3::from_euler_angles(0.3, 1.0, -2.0),
            Vector3::x(),
        );
        for deg in [0.0, 1e-6, 0.5, 5.0, 90.0, 179.0] {
            let d = Sim3::new(
                1.0,
                Rotation3::from_axis_angle(&axis, f64::to_radians(deg)),
                Vector3::zeros(),
            );
            let e = rotation_error_deg(&(base * d), &base);
            assert!((e - deg).abs() < 1e-9, "{deg}: {e}");
        }
    }

    #[test]
    fn translation_error_measured_at_centroid() {
        let gt = Sim3::identity();
        // A 1° rotation about the origin, with the cloud 1000 units away: translations agree
        // but points move by ~17.5 units, which the centroid measure sees.
        let rot = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.0, 0.0, 1f64.to_radians()),
            Vector3::zeros(),
        );
        let c = Point3::new(1000.0, 0.0, 0.0);
        let e = translation_error(&rot, &gt, &c, 1.0);
        assert!((e - 1000.0 * 2.0 * (0.5f64.to_radians()).sin()).abs() < 1e-9);
        let shifted = Sim3::new(1.0, Rotation3::identity(), Vector3::new(0.0, 3.0, 4.0));
        assert!((translation_error(&shifted, &gt, &c, 10.0) - 0.5).abs() < 1e-12);
        assert!(translation_error(&shifted, &gt, &c, 0.0).is_infinite());
        assert!((scale_error(&Sim3::from_scale(1.1), &Sim3::from_scale(1.0)) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn inlier_ratio_counts_gt_aligned_pairs() {
        let gt = Sim3::new(
            2.0,
            Rotation3::from_euler_angles(0.1, 0.2, 0.3),
            Vector3::new(1.0, 0.0, 0.0),
        );
        let src = grid(4, 4, 4, 0.5, Vector3::zeros());
        let tgt: Vec<_> = src.iter().map(|p| gt.apply(p)).collect();
        let mut corrs: Vec<Correspondence> = (0..src.len())
            .map(|i| Correspondence {
                source: i,
                target: i,
                score: 1.0,
                group: None,
            })
            .collect();
        // 16 of 64 become wrong, one more points out of range.
        for c in corrs.iter_mut().take(16) {
            c.target = (c.target + 5) % src.len();
        }
        corrs[20].target = 10_000;
        let ir = inlier_ratio(&src, &tgt, &corrs, &gt, IR_TAU);
        assert!((ir - 47.0 / 64.0).abs() < 1e-12, "{ir}");
        assert_eq!(inlier_ratio(&src, &tgt, &[], &gt, IR_TAU), 0.0);
    }

    #[test]
    fn summary_counts_failures_as_not_recalled() {
        let gt = Sim3::identity();
        let c = Point3::origin();
        let good = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.01, 0.0, 0.0),
            Vector3::new(0.01, 0.0, 0.0),
        );
        let off = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.5, 0.0, 0.0),
            Vector3::zeros(),
        );
        let pairs = [
            PairMetrics::new(Some(&good), &gt, &c, 1.0, 0.3, 100),
            PairMetrics::new(Some(&off), &gt, &c, 1.0, 0.02, 100),
            PairMetrics::new(None, &gt, &c, 1.0, 0.1, 50),
            PairMetrics::failed(0.0, 0),
        ];
        assert!(pairs[0].registration_recalled() && pairs[0].feature_match_recalled());
        assert!(!pairs[1].registration_recalled() && !pairs[1].feature_match_recalled());
        assert!(!pairs[2].registration_recalled() && pairs[2].feature_match_recalled());
        let s = Summary::from_pairs(&pairs);
        assert_eq!(s.count, 4);
        assert_eq!(s.registered, 2);
        assert!((s.registration_recall - 0.25).abs() < 1e-12);
        assert!((s.feature_match_recall - 0.5).abs() < 1e-12);
        assert!((s.mean_inlier_ratio - 0.105).abs() < 1e-12);
        // Sorted rotation errors: [0.57°, 28.6°, ∞, ∞] → median ∞.
        assert!(s.median_rotation_error_deg.is_infinite());
        let s2 = Summary::from_pairs(&pairs[..3]);
        assert!((s2.median_rotation_error_deg - 0.5f64.to_degrees()).abs() < 1e-9);
        let empty = Summary::from_pairs(&[]);
        assert_eq!(empty.count, 0);
        assert_eq!(empty.registration_recall, 0.0);
        assert!(empty.median_translation_error.is_infinite());
        // Round trip through JSON keeps infinities as failures.
        let json = serde_json::to_string(&pairs[2]).expect("serialises");
        assert!(json.contains("null"));
        let back: PairMetrics = serde_json::from_str(&json).expect("parses");
        assert_eq!(back, pairs[2]);
    }
}
