//! Matcher-independent verification of an estimate: how well the two clouds overlap under it,
//! measured in both directions so that no transform can score well by shrinking one cloud onto
//! a dense part of the other (which a one-way fitness rewards in Sim(3)). The pipeline uses it
//! to choose among RANSAC's distinct hypotheses (of one or several scale attempts) and, in
//! method "hybrid", between the two matchers' estimates.

use nalgebra::Point3;
use rayon::prelude::*;

use crate::geometry::spatial::KdIndex;
use crate::geometry::transform::Sim3;

/// Overlap of two clouds under `target_from_source`, each direction as the fraction of (an
/// evenly strided subset of at most `max_points` of) one cloud's points having a point of the
/// other within `radius` (target normalised units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MutualOverlap {
    /// Source points (transformed) near a target point.
    pub source: f64,
    /// Target points near a transformed source point.
    pub target: f64,
}

impl MutualOverlap {
    /// The score used to compare estimates: the smaller of the two fractions.
    pub fn score(&self) -> f64 {
        self.source.min(self.target)
    }
}

/// Measures [`MutualOverlap`]. `source_index` must be built over `source` and `target_index`
/// over `target`: the target-to-source direction maps target points back with the inverse
/// transform and asks for a source point within `radius / scale` (the same test, in source
/// units), so no index is built per estimate. Empty clouds or an invalid transform give 0.
pub fn mutual_overlap(
    source: &[Point3<f64>],
    source_index: &KdIndex,
    target: &[Point3<f64>],
    target_index: &KdIndex,
    target_from_source: &Sim3,
    radius: f64,
    max_points: usize,
) -> MutualOverlap {
    if source.is_empty() || target.is_empty() || !target_from_source.is_valid() {
        return MutualOverlap {
            source: 0.0,
            target: 0.0,
        };
    }
    let source_from_target = target_from_source.inverse();
    MutualOverlap {
        source: near_fraction(source, target_from_source, target_index, radius, max_points),
        target: near_fraction(
            target,
            &source_from_target,
            source_index,
            radius / target_from_source.scale,
            max_points,
        ),
    }
}

/// Fraction of (every `stride`-th of) `points`, moved by `other_from_points`, with a point of
/// `other` within `radius`.
fn near_fraction(
    points: &[Point3<f64>],
    other_from_points: &Sim3,
    other: &KdIndex,
    radius: f64,
    max_points: usize,
) -> f64 {
    let stride = if max_points == 0 {
        1
    } else {
        points.len().div_ceil(max_points).max(1)
    };
    let (near, total) = points
        .par_iter()
        .step_by(stride)
        .map(|p| {
            let near = other
                .nearest_within(&other_from_points.apply(p), radius)
                .is_some();
            (usize::from(near), 1usize)
        })
        .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    if total == 0 {
        0.0
    } else {
        near as f64 / total as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    /// [`mutual_overlap`] with both indices built here.
    fn overlap(
        s: &[Point3<f64>],
        t: &[Point3<f64>],
        target_from_source: &Sim3,
        radius: f64,
        max_points: usize,
    ) -> MutualOverlap {
        let (si, ti) = (KdIndex::new(s), KdIndex::new(t));
        mutual_overlap(s, &si, t, &ti, target_from_source, radius, max_points)
    }

    fn grid(n: usize, step: f64, x0: f64) -> Vec<Point3<f64>> {
        let mut v = Vec::new();
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    v.push(Point3::new(
                        x0 + i as f64 * step,
                        j as f64 * step,
                        k as f64 * step,
                    ));
                }
            }
        }
        v
    }

    #[test]
    fn identity_on_equal_clouds_overlaps_fully() {
        let c = grid(8, 0.1, 0.0);
        let o = overlap(&c, &c, &Sim3::identity(), 0.01, 0);
        assert_eq!((o.source, o.target), (1.0, 1.0));
    }

    #[test]
    fn half_overlapping_clouds_score_about_half() {
        // Target spans x in [0, 0.7], source x in [0.4, 1.1]: 4 of 8 slabs shared.
        let t = grid(8, 0.1, 0.0);
        let s = grid(8, 0.1, 0.4);
        let o = overlap(&s, &t, &Sim3::identity(), 0.01, 0);
        assert!(
            (o.source - 0.5).abs() < 1e-9 && (o.target - 0.5).abs() < 1e-9,
            "{o:?}"
        );
    }

    #[test]
    fn shrinking_the_source_does_not_score() {
        // Shrunk onto one corner of the target, most source points are near a target point
        // (one-way fitness high), but few target points are near the source.
        let t = grid(10, 0.1, 0.0);
        let s = grid(10, 0.1, 0.0);
        let shrink = Sim3::new(0.1, Rotation3::identity(), Vector3::zeros());
        let o = overlap(&s, &t, &shrink, 0.06, 0);
        assert!(o.source > 0.7, "{o:?}");
        assert!(o.score() < 0.05, "{o:?}");
        let right = overlap(&s, &t, &Sim3::identity(), 0.06, 0);
        assert!(right.score() > o.score() + 0.9);
    }

    #[test]
    fn subsampling_bounds_the_work_and_stays_close() {
        let t = grid(12, 0.1, 0.0);
        let s = grid(12, 0.1, 0.5);
        let all = overlap(&s, &t, &Sim3::identity(), 0.01, 0);
        let some = overlap(&s, &t, &Sim3::identity(), 0.01, 300);
        assert!(
            (all.score() - some.score()).abs() < 0.05,
            "{all:?} {some:?}"
        );
        let none: Vec<Point3<f64>> = Vec::new();
        let o = overlap(&none, &t, &Sim3::identity(), 0.01, 0);
        assert_eq!(o.score(), 0.0);
    }
}
