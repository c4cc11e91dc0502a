//! The quality gate: whether a registration is trusted enough to become a graph edge, and the
//! overlap estimate it uses.
//!
//! The gate only looks at one registration. Whether an accepted edge agrees with the rest of
//! the graph is decided by [`crate::merge::graph`].

use std::fmt;

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::geometry::pose_error::{RR_ROTATION_DEG, RR_TRANSLATION};
use crate::geometry::spatial::KdIndex;
use crate::geometry::transform::{angle_between, Sim3};
use crate::merge::evidence::Evidence;
use crate::registration::gravity::PairPrior;
use crate::registration::pipeline::Registration;
use crate::registration::prepare::Prepared;

/// Thresholds of the gate (the server's `merge.*` keys of the same names).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GateOptions {
    /// Minimum correspondences that agree with the final transform (RANSAC's inlier
    /// threshold). Default 1: verification and ICP choose the pose by the whole clouds'
    /// overlap, so a right pose can keep few inliers. On the six tuning fleets 3 registrations
    /// whose two directions agree (confidence 0.985) were right with 1–2 inliers and were
    /// refused at 3, the old default; replayed at 1, pair recall went from 92 to 94 of 131
    /// pairs with no wrong-pose pair more (docs/merging.md).
    pub min_inliers: u64,
    /// Minimum `inliers / correspondences`.
    pub min_inlier_ratio: f64,
    /// Minimum estimated overlap ([`estimate_overlap`], fraction of prepared source points).
    pub min_overlap: f64,
    /// Minimum two-way overlap score of the transform ([`Registration::score`]): a floor under
    /// the confidence, which already weighs the score (docs/merging.md).
    pub min_score: f64,
    /// A registration that fails only `min_score` and `min_confidence`, with a score of at
    /// least this and a confidence of at least `min_cycle_confidence`, is tentative: the graph
    /// uses it only when a consistent triangle of registrations supports it
    /// ([`crate::merge::graph`]). Equal to `min_score`: no tentative edges.
    pub min_cycle_score: f64,
    /// Minimum merge confidence ([`crate::merge::confidence`]: the probability that the pose is
    /// right, from the registration's evidence), chosen for precision (docs/merging.md).
    pub min_confidence: f64,
    /// The confidence floor of a tentative registration (at most `min_confidence`).
    pub min_cycle_confidence: f64,
    /// A metric pair's registration is refused when its scale is off 1 by more than this
    /// fraction of the scale the pair allows (`|ln s| > margin · ln(1 + a)`, `a` the sum of the
    /// two maps' scale accuracies): it leans on the bound of its scale search, which a right
    /// registration does not. Default 0.7: on the XR tuning fleets xt1–xt5 the 99 right
    /// registrations were at most 4.5 % off with `a` = 0.1, and 533 of 553 wrong ones between
    /// different places beyond 7 % (docs/merging.md). 1: off.
    pub metric_scale_margin: f64,
    /// Accepted scales are `[1 / max_scale_ratio, max_scale_ratio]` (≥ 1).
    pub max_scale_ratio: f64,
    /// Neighbour radius of the overlap estimate, in median point spacings of the target.
    pub overlap_radius_spacings: f64,
    /// Refused when another, distinct pose overlaps at least this well relative to the result
    /// ([`Evidence::ambiguity`]): symmetric and repeated geometry (a street of identical
    /// buildings, a flat ground) leave the pose undetermined, and such registrations are the
    /// false merges of places that look alike. 1: off.
    pub max_ambiguity: f64,
    /// Refused when the overlapping surfaces pin the pose down less than this
    /// ([`Evidence::stability`]): a flat ground laid on another flat ground fits anywhere on
    /// it, so such a registration says nothing about where the maps are. 0: off. Default
    /// 0.001: replayed over the six tuning fleets it refuses no right registration and no
    /// pair is lost; on the four fooling fleets the wrong-pose linked pairs go from 54 to
    /// 20 and the false merges from 12 to 7 (docs/merging.md).
    pub min_stability: f64,
}

impl Default for GateOptions {
    fn default() -> Self {
        Self {
            min_inliers: 1,
            min_inlier_ratio: 0.0,
            min_overlap: 0.05,
            min_score: 0.3,
            min_cycle_score: 0.2,
            min_confidence: 0.95,
            min_cycle_confidence: 0.05,
            metric_scale_margin: 0.7,
            max_scale_ratio: 1000.0,
            overlap_radius_spacings: 3.0,
            max_ambiguity: 1.0,
            min_stability: 0.001,
        }
    }
}

impl GateOptions {
    /// Ratios and the overlap radius non-negative numbers, the scale ratio at least 1,
    /// `min_cycle_score` at most `min_score`, confidences in `[0, 1]` with
    /// `min_cycle_confidence` at most `min_confidence`.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.max_ambiguity > 0.0 && self.max_ambiguity <= 1.0) {
            return Err(format!(
                "merge.max_ambiguity must lie in (0, 1] (1: off), got {}",
                self.max_ambiguity
            ));
        }
        if !(0.0..=1.0).contains(&self.min_confidence)
            || !(0.0..=1.0).contains(&self.min_cycle_confidence)
        {
            return Err(format!(
                "merge.min_confidence ({}) and merge.min_cycle_confidence ({}) must lie in [0, 1]",
                self.min_confidence, self.min_cycle_confidence
            ));
        }
        if self.min_cycle_confidence > self.min_confidence {
            return Err(format!(
                "merge.min_cycle_confidence ({}) must not exceed merge.min_confidence ({})",
                self.min_cycle_confidence, self.min_confidence
            ));
        }
        if !(self.metric_scale_margin > 0.0 && self.metric_scale_margin <= 1.0) {
            return Err(format!(
                "merge.metric_scale_margin must lie in (0, 1] (1: off), got {}",
                self.metric_scale_margin
            ));
        }
        if self.min_cycle_score > self.min_score {
            return Err(format!(
                "merge.min_cycle_score ({}) must not exceed merge.min_score ({})",
                self.min_cycle_score, self.min_score
            ));
        }
        if self.max_scale_ratio.is_nan() || self.max_scale_ratio < 1.0 {
            return Err(format!(
                "merge.max_scale_ratio must be at least 1, got {}",
                self.max_scale_ratio
            ));
        }
        for (key, v) in [
            ("merge.min_inlier_ratio", self.min_inlier_ratio),
            ("merge.min_overlap", self.min_overlap),
            ("merge.min_score", self.min_score),
            ("merge.min_cycle_score", self.min_cycle_score),
            ("merge.min_stability", self.min_stability),
            (
                "merge.overlap_radius_spacings",
                self.overlap_radius_spacings,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{key} must be a non-negative number, got {v}"));
            }
        }
        Ok(())
    }
}

/// One failed check of the gate. `Display` names the configuration key it failed against.
#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    /// The transform has a non-finite entry or a non-positive scale.
    NotFinite,
    ScaleOutOfRange {
        scale: f64,
        max_scale_ratio: f64,
    },
    TooFewInliers {
        inliers: usize,
        min: u64,
    },
    LowInlierRatio {
        ratio: f64,
        min: f64,
    },
    LowOverlap {
        overlap: f64,
        min: f64,
    },
    LowScore {
        score: f64,
        min: f64,
    },
    LowConfidence {
        confidence: f64,
        min: f64,
    },
    /// A metric pair's scale too far from 1 (`merge.metric_scale_margin`).
    MetricScale {
        scale: f64,
        /// The pair's scale accuracy (sum of both maps').
        accuracy: f64,
        margin: f64,
    },
    Ambiguous {
        ambiguity: f64,
        max: f64,
    },
    Unstable {
        stability: f64,
        min: f64,
    },
}

impl fmt::Display for Rejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotFinite => write!(f, "transform is not finite"),
            Self::ScaleOutOfRange {
                scale,
                max_scale_ratio,
            } => write!(
                f,
                "scale {scale:.4} outside merge.max_scale_ratio = {max_scale_ratio}"
            ),
            Self::TooFewInliers { inliers, min } => {
                write!(f, "{inliers} inliers < merge.min_inliers = {min}")
            }
            Self::LowInlierRatio { ratio, min } => {
                write!(
                    f,
                    "inlier ratio {ratio:.3} < merge.min_inlier_ratio = {min}"
                )
            }
            Self::LowOverlap { overlap, min } => {
                write!(
                    f,
                    "estimated overlap {overlap:.3} < merge.min_overlap = {min}"
                )
            }
            Self::LowScore { score, min } => {
                write!(
                    f,
                    "two-way overlap score {score:.3} < merge.min_score = {min}"
                )
            }
            Self::LowConfidence { confidence, min } => {
                write!(
                    f,
                    "confidence {confidence:.3} < merge.min_confidence = {min}"
                )
            }
            Self::MetricScale {
                scale,
                accuracy,
                margin,
            } => write!(
                f,
                "scale {scale:.4} of a metric pair is off 1 by more than \
                 merge.metric_scale_margin = {margin} of its scale accuracy {accuracy}"
            ),
            Self::Ambiguous { ambiguity, max } => {
                write!(
                    f,
                    "a distinct pose overlaps {ambiguity:.3} as well (symmetric or repeated \
                     geometry) >= merge.max_ambiguity = {max}"
                )
            }
            Self::Unstable { stability, min } => {
                write!(
                    f,
                    "overlap stability {stability:.4} < merge.min_stability = {min} (the \
                     overlapping surfaces leave the pose free to slide or turn)"
                )
            }
        }
    }
}

/// How far apart two estimates of one registration are: the two matchers' of a hybrid one
/// ([`matcher_agreement`]), or the two directions' ([`direction_agreement`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agreement {
    /// Rotation between the two estimates, degrees.
    pub rotation_deg: f64,
    /// Displacement of the source centroid between them, target normalised units.
    pub translation: f64,
}

impl Agreement {
    /// The larger of the rotation over 5° and the displacement over 0.05 units: 1 at the edge
    /// of the tolerance within which a pose counts as right ([`crate::geometry::pose_error`]).
    pub fn disagreement(&self) -> f64 {
        (self.rotation_deg / RR_ROTATION_DEG).max(self.translation / RR_TRANSLATION)
    }
}

/// The agreement of a hybrid registration's two matchers ([`Registration::candidates`]), or
/// `None` when it is not hybrid or one matcher found no transform. `source` and `target` are
/// the prepared clouds it registered (for the source centroid and the target's unit).
pub fn matcher_agreement(
    reg: &Registration,
    source: &Prepared,
    target: &Prepared,
) -> Option<Agreement> {
    let [a, b] = &reg.candidates[..] else {
        return None;
    };
    let (x, y) = (a.target_from_source?, b.target_from_source?);
    agreement_between(&x, &y, source, target)
}

/// How far apart a two-direction registration's estimates are ([`Registration::other_direction`]:
/// the kept one and the other direction's, both `target_from_source`), in the units of
/// [`matcher_agreement`]; `None` when only one direction found a transform.
pub fn direction_agreement(
    reg: &Registration,
    source: &Prepared,
    target: &Prepared,
) -> Option<Agreement> {
    let other = reg.other_direction?;
    agreement_between(&reg.target_from_source, &other, source, target)
}

fn agreement_between(
    x: &Sim3,
    y: &Sim3,
    source: &Prepared,
    target: &Prepared,
) -> Option<Agreement> {
    let c = &source.centroid;
    let agreement = Agreement {
        rotation_deg: angle_between(&x.rotation, &y.rotation).to_degrees(),
        translation: (x.apply(c) - y.apply(c)).norm() / target.unit,
    };
    (agreement.rotation_deg.is_finite() && agreement.translation.is_finite()).then_some(agreement)
}

/// What the two maps' device frames tell the gate about a registration between them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PairHints {
    /// Both maps are gravity-aligned and metric: the pair's scale accuracy (the sum of both
    /// maps', as [`PairPrior::scale_accuracy`]); `None` otherwise.
    pub metric_scale_accuracy: Option<f64>,
}

impl PairHints {
    /// The hints of a pair registered with `prior` (`None`: no device frames, no hints).
    pub fn of(prior: Option<&PairPrior>) -> Self {
        Self {
            metric_scale_accuracy: prior.filter(|p| p.metric).map(|p| p.scale_accuracy),
        }
    }
}

/// Every failed check of a registration's transform `t`, in a fixed order (empty: accepted).
/// `evidence` is its [`Evidence`], `confidence` the merge confidence of that evidence,
/// `overlap` [`estimate_overlap`]'s value and `hints` what the maps' device frames say.
pub fn quality_gate(
    t: &Sim3,
    evidence: &Evidence,
    confidence: f64,
    overlap: f64,
    gate: &GateOptions,
    hints: PairHints,
) -> Vec<Rejection> {
    let mut r = Vec::new();
    if !t.is_valid() {
        r.push(Rejection::NotFinite);
    } else if t.scale > gate.max_scale_ratio || t.scale < 1.0 / gate.max_scale_ratio {
        r.push(Rejection::ScaleOutOfRange {
            scale: t.scale,
            max_scale_ratio: gate.max_scale_ratio,
        });
    }
    if (evidence.inliers as u64) < gate.min_inliers {
        r.push(Rejection::TooFewInliers {
            inliers: evidence.inliers,
            min: gate.min_inliers,
        });
    }
    if evidence.inlier_ratio.is_nan() || evidence.inlier_ratio < gate.min_inlier_ratio {
        r.push(Rejection::LowInlierRatio {
            ratio: evidence.inlier_ratio,
            min: gate.min_inlier_ratio,
        });
    }
    if overlap.is_nan() || overlap < gate.min_overlap {
        r.push(Rejection::LowOverlap {
            overlap,
            min: gate.min_overlap,
        });
    }
    if evidence.score.is_nan() || evidence.score < gate.min_score {
        r.push(Rejection::LowScore {
            score: evidence.score,
            min: gate.min_score,
        });
    }
    if let Some(accuracy) = hints.metric_scale_accuracy {
        let allowed = gate.metric_scale_margin * accuracy.ln_1p();
        if gate.metric_scale_margin < 1.0 && t.is_valid() && t.scale.ln().abs() > allowed {
            r.push(Rejection::MetricScale {
                scale: t.scale,
                accuracy,
                margin: gate.metric_scale_margin,
            });
        }
    }
    if confidence.is_nan() || confidence < gate.min_confidence {
        r.push(Rejection::LowConfidence {
            confidence,
            min: gate.min_confidence,
        });
    }
    if gate.max_ambiguity < 1.0 && evidence.ambiguity >= gate.max_ambiguity {
        r.push(Rejection::Ambiguous {
            ambiguity: evidence.ambiguity,
            max: gate.max_ambiguity,
        });
    }
    if let Some(stability) = evidence.stability {
        if gate.min_stability > 0.0 && (stability.is_nan() || stability < gate.min_stability) {
            r.push(Rejection::Unstable {
                stability,
                min: gate.min_stability,
            });
        }
    }
    r
}

/// Whether a registration the gate rejected with `rejections` is tentative: it failed nothing
/// but the score and the confidence, and neither below its cycle floor.
pub fn is_tentative(rejections: &[Rejection], gate: &GateOptions) -> bool {
    !rejections.is_empty()
        && rejections.iter().all(|r| match r {
            Rejection::LowScore { score, .. } => *score >= gate.min_cycle_score,
            Rejection::LowConfidence { confidence, .. } => *confidence >= gate.min_cycle_confidence,
            _ => false,
        })
}

/// Median nearest-neighbour distance of the target's points (a strided subset of about 500),
/// or `None` with fewer than two points.
fn median_spacing(index: &KdIndex, points: &[Point3<f64>]) -> Option<f64> {
    let step = (points.len() / 500).max(1);
    let mut nn: Vec<f64> = points
        .iter()
        .step_by(step)
        .filter_map(|p| index.knn(p, 2).get(1).map(|n| n.dist2.sqrt()))
        .collect();
    if nn.is_empty() {
        return None;
    }
    let mid = nn.len() / 2;
    let (_, spacing, _) = nn.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*spacing)
}

/// Visibility consistency of a registration, both ways: the larger of the two fractions of
/// observation rays (viewpoint → point, up to 400 per map) of one map whose middle part —
/// from 15 % to 85 % of the way to the point — passes within `spacings` median point spacings
/// of a point of the other map under the registration. A right registration puts each map's
/// points on the other's surfaces, behind none of its rays; a wrong one puts them in the free
/// space the other map's cameras looked through. 1 for an invalid transform.
pub fn free_space_violation(
    source: &Prepared,
    target: &Prepared,
    target_from_source: &Sim3,
    spacings: f64,
) -> f64 {
    if !target_from_source.is_valid() {
        return 1.0;
    }
    let moved_source: Vec<Point3<f64>> = source
        .cloud
        .points()
        .iter()
        .map(|p| target_from_source.apply(p))
        .collect();
    let source_from_target = target_from_source.inverse();
    let moved_target: Vec<Point3<f64>> = target
        .cloud
        .points()
        .iter()
        .map(|p| source_from_target.apply(p))
        .collect();
    let into_target = ray_violation(
        target.cloud.points(),
        target.cloud.viewpoints(),
        &moved_source,
        spacings,
    );
    let into_source = ray_violation(
        source.cloud.points(),
        source.cloud.viewpoints(),
        &moved_target,
        spacings,
    );
    into_target.max(into_source)
}

/// Fraction of the rays `viewpoints[i] → points[i]` (a strided subset) whose middle part passes
/// within `spacings` median spacings (of `points`) of one of `others`.
fn ray_violation(
    points: &[Point3<f64>],
    viewpoints: &[Point3<f64>],
    others: &[Point3<f64>],
    spacings: f64,
) -> f64 {
    const RAYS: usize = 400;
    const SAMPLES: usize = 24;
    if points.len() < 2 || others.is_empty() {
        return 0.0;
    }
    let own = KdIndex::new(points);
    let Some(spacing) = median_spacing(&own, points) else {
        return 0.0;
    };
    let radius = spacings * spacing;
    let index = KdIndex::new(others);
    let step = (points.len() / RAYS).max(1);
    let mut rays = 0usize;
    let mut hits = 0usize;
    for (p, v) in points.iter().zip(viewpoints).step_by(step) {
        let d = p - v;
        if d.norm() <= 4.0 * radius {
            continue;
        }
        rays += 1;
        let hit = (0..SAMPLES).any(|k| {
            let f = 0.15 + 0.7 * (k as f64 + 0.5) / SAMPLES as f64;
            index.nearest_within(&(v + d * f), radius).is_some()
        });
        hits += usize::from(hit);
    }
    if rays == 0 {
        0.0
    } else {
        hits as f64 / rays as f64
    }
}

/// Fraction of the source's prepared points that land within `spacings` median target point
/// spacings of a target point once mapped by `target_from_source` (both clouds in their maps'
/// own frames). 0 for an invalid transform or fewer than two target points.
pub fn estimate_overlap(
    source: &Prepared,
    target: &Prepared,
    target_from_source: &Sim3,
    spacings: f64,
) -> f64 {
    let tp = target.cloud.points();
    let sp = source.cloud.points();
    if tp.len() < 2 || sp.is_empty() || !target_from_source.is_valid() {
        return 0.0;
    }
    let index = KdIndex::new(tp);
    let Some(spacing) = median_spacing(&index, tp) else {
        return 0.0;
    };
    let radius = spacings * spacing;
    let hits = sp
        .iter()
        .filter(|p| {
            index
                .nearest_within(&target_from_source.apply(p), radius)
                .is_some()
        })
        .count();
    hits as f64 / sp.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::cloud::PointCloud;
    use crate::registration::gravity::DeviceFrame;
    use crate::registration::method::MatcherKind;
    use nalgebra::{Point3, Vector3};

    fn grid(n: usize, offset: f64) -> Prepared {
        let pts: Vec<Point3<f64>> = (0..n * n)
            .map(|i| Point3::new((i % n) as f64 + offset, (i / n) as f64, 0.0))
            .collect();
        let normals = vec![Vector3::z(); pts.len()];
        let cloud = PointCloud::new(pts.clone(), pts, Some(normals)).unwrap();
        Prepared {
            input_indices: (0..cloud.len()).collect(),
            cloud,
            centroid: Point3::origin(),
            unit: 1.0,
        }
    }

    fn reg(inliers: usize, ratio: f64, score: f64, t: Sim3) -> Registration {
        Registration {
            target_from_source: t,
            mode: crate::Mode::Sim3,
            method: MatcherKind::Fpfh,
            model: String::new(),
            candidates: Vec::new(),
            correspondences: 100,
            inliers,
            inlier_ratio: ratio,
            fitness: 0.0,
            score,
            ambiguity: 0.0,
            reversed: false,
            other_direction: None,
            source_points: 100,
            target_points: 100,
            timings: Vec::new(),
        }
    }

    #[test]
    fn overlap_counts_points_near_the_target() {
        let target = grid(10, 0.0);
        let source = grid(10, 0.0);
        let shift = |dx: f64| {
            Sim3::new(
                1.0,
                nalgebra::Rotation3::identity(),
                Vector3::new(dx, 0.0, 0.0),
            )
        };
        assert!((estimate_overlap(&source, &target, &Sim3::identity(), 1.5) - 1.0).abs() < 1e-12);
        // Shifted by 5 of 10 columns, radius 1.5 spacings: columns 5..=10 land on the target.
        assert!((estimate_overlap(&source, &target, &shift(5.0), 1.5) - 0.6).abs() < 1e-12);
        assert_eq!(estimate_overlap(&source, &target, &shift(100.0), 1.5), 0.0);
    }

    /// A wall seen from cameras in front of it (z = 5); the other map is the same wall.
    fn wall(offset_z: f64) -> Prepared {
        let pts: Vec<Point3<f64>> = (0..400)
            .map(|i| Point3::new((i % 20) as f64 * 0.1, (i / 20) as f64 * 0.1, offset_z))
            .collect();
        let vps: Vec<Point3<f64>> = pts.iter().map(|p| Point3::new(p.x, p.y, 5.0)).collect();
        let cloud = PointCloud::new(pts, vps, Some(vec![Vector3::z(); 400])).unwrap();
        Prepared {
            input_indices: (0..400).collect(),
            cloud,
            centroid: Point3::origin(),
            unit: 1.0,
        }
    }

    #[test]
    fn points_in_the_free_space_of_the_other_map_are_violations() {
        let (a, b) = (wall(0.0), wall(0.0));
        // Aligned: the walls coincide, no ray passes through the other's points.
        assert_eq!(free_space_violation(&a, &b, &Sim3::identity(), 1.5), 0.0);
        // One wall moved 2 units toward the cameras: it blocks the other's rays.
        let forward = Sim3::new(
            1.0,
            nalgebra::Rotation3::identity(),
            Vector3::new(0.0, 0.0, 2.0),
        );
        assert!(free_space_violation(&a, &b, &forward, 1.5) > 0.9);
        // Moved behind the wall: hidden, but the moved map's own rays now cross the wall.
        let back = forward.inverse();
        assert!(free_space_violation(&a, &b, &back, 1.5) > 0.9);
        let bad = Sim3 {
            scale: f64::NAN,
            ..Sim3::identity()
        };
        assert_eq!(free_space_violation(&a, &b, &bad, 1.5), 1.0);
    }

    fn gated(
        reg: &Registration,
        confidence: f64,
        overlap: f64,
        gate: &GateOptions,
    ) -> Vec<Rejection> {
        let e = Evidence {
            score: reg.score,
            tight_score: 0.0,
            normal_agreement: 0.0,
            residual: 1.0,
            violation: 0.0,
            inliers: reg.inliers,
            inlier_ratio: reg.inlier_ratio,
            fitness: reg.fitness,
            direction_disagreement: None,
            ambiguity: reg.ambiguity,
            stability: None,
        };
        quality_gate(
            &reg.target_from_source,
            &e,
            confidence,
            overlap,
            gate,
            PairHints::default(),
        )
    }

    /// A registration whose overlap leaves the pose free is refused at `min_stability`,
    /// naming the key; off (0) or without a measured stability it is not.
    #[test]
    fn an_unstable_registration_is_refused_when_the_gate_asks() {
        let e = Evidence {
            stability: Some(0.001),
            ..Evidence::none()
        };
        let t = Sim3::identity();
        let gate = GateOptions {
            min_stability: GateOptions::default().min_stability,
            ..lenient()
        };
        assert!(quality_gate(&t, &e, 1.0, 1.0, &gate, PairHints::default()).is_empty());
        let asking = GateOptions {
            min_stability: 0.01,
            ..gate.clone()
        };
        let refused = quality_gate(&t, &e, 1.0, 1.0, &asking, PairHints::default());
        assert_eq!(refused.len(), 1, "{refused:?}");
        assert!(refused[0].to_string().contains("merge.min_stability"));
        let unmeasured = Evidence {
            stability: None,
            ..e
        };
        assert!(quality_gate(&t, &unmeasured, 1.0, 1.0, &asking, PairHints::default()).is_empty());
        let pinned = Evidence {
            stability: Some(0.05),
            ..e
        };
        assert!(quality_gate(&t, &pinned, 1.0, 1.0, &asking, PairHints::default()).is_empty());
    }

    /// A gate that passes every figure (no score, confidence, overlap, inlier or stability
    /// floor), so that a test sees one rule at a time.
    fn lenient() -> GateOptions {
        GateOptions {
            min_score: 0.0,
            min_cycle_score: 0.0,
            min_confidence: 0.0,
            min_cycle_confidence: 0.0,
            min_overlap: 0.0,
            min_inliers: 0,
            min_stability: 0.0,
            ..GateOptions::default()
        }
    }

    /// A metric pair's registration whose scale uses more than `metric_scale_margin` of the
    /// scale its device frames allow is refused, naming the key; within it, or without metric
    /// hints, or with the rule off (1), the same scale passes.
    #[test]
    fn a_metric_pair_leaning_on_its_scale_bound_is_refused() {
        let e = Evidence::none();
        let gate = lenient();
        let scaled = |s: f64| Sim3::new(s, nalgebra::Rotation3::identity(), Vector3::zeros());
        let metric = |a: f64| PairHints {
            metric_scale_accuracy: Some(a),
        };
        // Accuracy 0.1: the search allows [1/1.1, 1.1]; 0.7 of it is |ln s| <= 0.0667.
        for s in [1.0, 1.04, 1.0 / 1.04, 1.068] {
            assert!(
                quality_gate(&scaled(s), &e, 1.0, 1.0, &gate, metric(0.1)).is_empty(),
                "{s}"
            );
        }
        for s in [1.07, 1.1, 1.0 / 1.07, 0.5] {
            let refused = quality_gate(&scaled(s), &e, 1.0, 1.0, &gate, metric(0.1));
            assert_eq!(refused.len(), 1, "{s}: {refused:?}");
            assert!(refused[0].to_string().contains("merge.metric_scale_margin"));
            assert!(!is_tentative(&refused, &gate));
            assert!(quality_gate(&scaled(s), &e, 1.0, 1.0, &gate, PairHints::default()).is_empty());
            let off = GateOptions {
                metric_scale_margin: 1.0,
                ..gate.clone()
            };
            assert!(quality_gate(&scaled(s), &e, 1.0, 1.0, &off, metric(0.1)).is_empty());
        }
        // The hints of a pair: metric only when both maps are.
        let frame = |metric| DeviceFrame::new([0.0, 1.0, 0.0], metric, 0.0, 0.0).unwrap();
        let both = PairPrior::between(&frame(true), &frame(true));
        assert_eq!(
            PairHints::of(Some(&both)).metric_scale_accuracy,
            Some(both.scale_accuracy)
        );
        let one = PairPrior::between(&frame(true), &frame(false));
        assert_eq!(PairHints::of(Some(&one)), PairHints::default());
        assert_eq!(PairHints::of(None), PairHints::default());
    }

    /// A registration that a distinct pose explains nearly as well is refused at
    /// `max_ambiguity`, naming the key; at the default (1: off) it is not.
    #[test]
    fn an_ambiguous_registration_is_refused_when_the_gate_asks() {
        let mut r = reg(50, 0.5, 0.8, Sim3::identity());
        r.ambiguity = 0.95;
        assert!(gated(&r, 0.99, 0.5, &GateOptions::default()).is_empty());
        let strict = GateOptions {
            max_ambiguity: 0.9,
            ..GateOptions::default()
        };
        let refused = gated(&r, 0.99, 0.5, &strict);
        assert!(
            matches!(refused[..], [Rejection::Ambiguous { .. }]),
            "{refused:?}"
        );
        assert!(refused[0].to_string().contains("merge.max_ambiguity"));
        assert!(!is_tentative(&refused, &strict));
        r.ambiguity = 0.5;
        assert!(gated(&r, 0.99, 0.5, &strict).is_empty());
    }

    /// Every floor is inclusive: a figure exactly at its floor passes, and a scale exactly at
    /// either end of the range too (values at the boundary are where `<` and `<=` differ).
    #[test]
    fn a_figure_at_its_floor_passes() {
        let gate = GateOptions {
            min_inliers: 10,
            min_inlier_ratio: 0.25,
            min_score: 0.5,
            min_cycle_score: 0.4,
            min_confidence: 0.9,
            min_overlap: 0.3,
            max_scale_ratio: 4.0,
            ..GateOptions::default()
        };
        let at = reg(10, 0.25, 0.5, Sim3::identity());
        assert!(gated(&at, 0.9, 0.3, &gate).is_empty());
        for scale in [4.0, 0.25, 0.5, 2.0] {
            let r = reg(10, 0.25, 0.5, Sim3::from_scale(scale));
            assert!(gated(&r, 0.9, 0.3, &gate).is_empty(), "scale {scale}");
        }
        for scale in [4.01, 0.249] {
            let r = reg(10, 0.25, 0.5, Sim3::from_scale(scale));
            assert_eq!(gated(&r, 0.9, 0.3, &gate).len(), 1, "scale {scale}");
        }
        let stable_at = Evidence {
            stability: Some(0.001),
            score: 0.5,
            inliers: 10,
            inlier_ratio: 0.25,
            ..Evidence::none()
        };
        let with_floor = GateOptions {
            min_stability: 0.001,
            ..gate.clone()
        };
        let t = Sim3::identity();
        assert!(
            quality_gate(&t, &stable_at, 0.9, 0.3, &with_floor, PairHints::default()).is_empty()
        );
    }

    /// Options out of range are refused, each naming its key; the defaults and the edges of
    /// every range are accepted.
    #[test]
    fn gate_options_out_of_range_are_refused_by_key() {
        assert_eq!(GateOptions::default().validate(), Ok(()));
        let edges = GateOptions {
            max_ambiguity: 1.0,
            min_confidence: 1.0,
            min_cycle_confidence: 1.0,
            min_score: 0.5,
            min_cycle_score: 0.5,
            max_scale_ratio: 1.0,
            min_inlier_ratio: 0.0,
            min_overlap: 0.0,
            min_stability: 0.0,
            overlap_radius_spacings: 0.0,
            ..GateOptions::default()
        };
        assert_eq!(edges.validate(), Ok(()));
        let d = GateOptions::default;
        for (bad, key) in [
            (
                GateOptions {
                    max_ambiguity: 0.0,
                    ..d()
                },
                "merge.max_ambiguity",
            ),
            (
                GateOptions {
                    metric_scale_margin: 0.0,
                    ..d()
                },
                "merge.metric_scale_margin",
            ),
            (
                GateOptions {
                    metric_scale_margin: 1.5,
                    ..d()
                },
                "merge.metric_scale_margin",
            ),
            (
                GateOptions {
                    max_ambiguity: 1.5,
                    ..d()
                },
                "merge.max_ambiguity",
            ),
            (
                GateOptions {
                    max_ambiguity: f64::NAN,
                    ..d()
                },
                "merge.max_ambiguity",
            ),
            (
                GateOptions {
                    min_confidence: 1.1,
                    ..d()
                },
                "merge.min_confidence",
            ),
            (
                GateOptions {
                    min_confidence: -0.1,
                    min_cycle_confidence: -0.2,
                    ..d()
                },
                "merge.min_confidence",
            ),
            (
                GateOptions {
                    min_cycle_confidence: -0.1,
                    ..d()
                },
                "merge.min_cycle_confidence",
            ),
            (
                GateOptions {
                    min_cycle_confidence: 0.99,
                    min_confidence: 0.9,
                    ..d()
                },
                "must not exceed merge.min_confidence",
            ),
            (
                GateOptions {
                    min_cycle_score: 0.5,
                    min_score: 0.3,
                    ..d()
                },
                "must not exceed merge.min_score",
            ),
            (
                GateOptions {
                    max_scale_ratio: 0.9,
                    ..d()
                },
                "merge.max_scale_ratio",
            ),
            (
                GateOptions {
                    max_scale_ratio: f64::NAN,
                    ..d()
                },
                "merge.max_scale_ratio",
            ),
            (
                GateOptions {
                    min_inlier_ratio: -0.1,
                    ..d()
                },
                "merge.min_inlier_ratio",
            ),
            (
                GateOptions {
                    min_overlap: f64::INFINITY,
                    ..d()
                },
                "merge.min_overlap",
            ),
            (
                GateOptions {
                    min_score: f64::NAN,
                    ..d()
                },
                "merge.min_score",
            ),
            (
                GateOptions {
                    min_stability: -1.0,
                    ..d()
                },
                "merge.min_stability",
            ),
            (
                GateOptions {
                    overlap_radius_spacings: -3.0,
                    ..d()
                },
                "merge.overlap_radius_spacings",
            ),
        ] {
            let e = bad.validate().expect_err(key);
            assert!(e.contains(key), "{key}: {e}");
        }
    }

    #[test]
    fn quality_gate_names_every_failed_check() {
        let gate = GateOptions {
            min_inliers: 10,
            min_inlier_ratio: 0.01,
            min_score: 0.6,
            min_cycle_score: 0.4,
            min_confidence: 0.9,
            min_cycle_confidence: 0.5,
            ..GateOptions::default()
        };
        assert!(gated(&reg(100, 0.5, 0.8, Sim3::identity()), 0.95, 0.5, &gate).is_empty());
        let r = gated(&reg(3, 0.001, 0.2, Sim3::from_scale(1e6)), 0.1, 0.0, &gate);
        assert_eq!(
            r,
            vec![
                Rejection::ScaleOutOfRange {
                    scale: 1e6,
                    max_scale_ratio: 1000.0
                },
                Rejection::TooFewInliers {
                    inliers: 3,
                    min: 10
                },
                Rejection::LowInlierRatio {
                    ratio: 0.001,
                    min: 0.01
                },
                Rejection::LowOverlap {
                    overlap: 0.0,
                    min: 0.05
                },
                Rejection::LowScore {
                    score: 0.2,
                    min: 0.6
                },
                Rejection::LowConfidence {
                    confidence: 0.1,
                    min: 0.9
                },
            ]
        );
        assert_eq!(
            r.iter().map(ToString::to_string).collect::<Vec<_>>(),
            [
                "scale 1000000.0000 outside merge.max_scale_ratio = 1000",
                "3 inliers < merge.min_inliers = 10",
                "inlier ratio 0.001 < merge.min_inlier_ratio = 0.01",
                "estimated overlap 0.000 < merge.min_overlap = 0.05",
                "two-way overlap score 0.200 < merge.min_score = 0.6",
                "confidence 0.100 < merge.min_confidence = 0.9",
            ]
        );
        assert!(!is_tentative(&r, &gate));
        let nan = gated(
            &reg(100, f64::NAN, f64::NAN, Sim3::identity()),
            f64::NAN,
            f64::NAN,
            &gate,
        );
        assert_eq!(nan.len(), 4, "{nan:?}");
    }

    #[test]
    fn by_default_one_agreeing_correspondence_is_enough_and_none_is_not() {
        let gate = GateOptions::default();
        // A confident, well-overlapping pose that verification and ICP chose although only
        // one correspondence agrees with it (as right poses of the tuning fleets did).
        let one = gated(&reg(1, 0.01, 0.6, Sim3::identity()), 0.985, 0.5, &gate);
        assert!(one.is_empty(), "{one:?}");
        let none = gated(&reg(0, 0.0, 0.6, Sim3::identity()), 0.985, 0.5, &gate);
        assert_eq!(none, vec![Rejection::TooFewInliers { inliers: 0, min: 1 }]);
    }

    #[test]
    fn only_a_low_score_or_confidence_above_the_cycle_floors_is_tentative() {
        let gate = GateOptions {
            min_score: 0.6,
            min_cycle_score: 0.4,
            min_confidence: 0.9,
            min_cycle_confidence: 0.5,
            ..GateOptions::default()
        };
        let t = |score, confidence| {
            let r = gated(
                &reg(100, 0.5, score, Sim3::identity()),
                confidence,
                0.5,
                &gate,
            );
            is_tentative(&r, &gate)
        };
        assert!(!t(0.8, 0.95), "accepted is not tentative");
        assert!(t(0.5, 0.95) && t(0.8, 0.6) && t(0.5, 0.6));
        assert!(!t(0.3, 0.95) && !t(0.8, 0.4));
        let few = gated(
            &reg(1, 0.5, 0.8, Sim3::identity()),
            0.6,
            0.5,
            &GateOptions {
                min_inliers: 10,
                ..gate.clone()
            },
        );
        assert!(!is_tentative(&few, &gate), "{few:?}");
    }

    fn hybrid(inliers: usize, score: f64, a: Sim3, b: Sim3) -> Registration {
        let candidate = |method, t| crate::registration::pipeline::Candidate {
            method,
            score,
            fitness: 0.0,
            inliers,
            target_from_source: Some(t),
            error: None,
            kept: false,
        };
        Registration {
            candidates: vec![
                candidate(MatcherKind::Fpfh, a),
                candidate(MatcherKind::Network, b),
            ],
            ..reg(inliers, 0.1, score, a)
        }
    }

    #[test]
    fn the_agreement_of_two_matchers_is_measured_between_their_estimates() {
        let (a, b) = (wall(0.0), wall(0.0));
        let turn = |deg: f64| {
            Sim3::new(
                1.0,
                nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()),
                Vector3::new(0.0, 0.0, 0.1),
            )
        };
        let agreement = matcher_agreement(&hybrid(20, 0.5, turn(0.0), turn(0.5)), &a, &b).unwrap();
        assert!((agreement.rotation_deg - 0.5).abs() < 1e-9, "{agreement:?}");
        // The centroid is at the rotation axis: only the rotation differs.
        assert!(agreement.translation < 1e-12, "{agreement:?}");
        // A single matcher has no agreement.
        assert_eq!(
            matcher_agreement(&reg(20, 0.1, 0.5, turn(0.0)), &a, &b),
            None
        );
    }

    #[test]
    fn the_agreement_of_two_directions_is_measured_between_their_estimates() {
        let (a, b) = (wall(0.0), wall(0.0));
        let shift = |dx: f64| {
            Sim3::new(
                1.0,
                nalgebra::Rotation3::identity(),
                Vector3::new(dx, 0.0, 0.0),
            )
        };
        let one = reg(20, 0.1, 0.5, shift(0.0));
        assert_eq!(direction_agreement(&one, &a, &b), None);
        let both = Registration {
            other_direction: Some(shift(0.3)),
            ..one
        };
        let agreement = direction_agreement(&both, &a, &b).unwrap();
        assert!(agreement.rotation_deg < 1e-9, "{agreement:?}");
        // The target's unit is 1: the displacement is the shift.
        assert!((agreement.translation - 0.3).abs() < 1e-9, "{agreement:?}");
    }
}
