//! Why correspondences fail: ground-truth figures for each stage of the network on one pair
//! (`colabsfm bench diagnose`). All distances are in normalised target units (the frame the
//! metrics use, [`crate::eval::metrics::inlier_ratio`]), after the ground truth maps the
//! normalised source into the normalised target.
//!
//! - **Partners**: how far a source point is from the nearest target point when both clouds
//!   are placed right. Two partial SfM maps re-triangulate *different* 3D points (different
//!   images, different tracks), so even a perfect matcher pairs a point with a neighbour at
//!   about the point spacing; `partner_rate[τ]` is the fraction of source points with any
//!   target point within τ (an overlap at τ), on the points the network sees and on the
//!   denser prepared clouds.
//! - **Coarse**: a superpoint pair is *correct* when its patches overlap: some point of the
//!   source patch lies within [`PATCH_TAU`] of some point of the target patch (the patch
//!   inlier criterion of coarse-to-fine registration papers). `coarse_chance` is the fraction
//!   of all superpoint pairs that are correct (what a random selection would reach),
//!   `coarse_precision` the fraction of the selected ones.
//! - **Fine**: the inlier ratio of the fine matches at several τ, and at the paper's τ within
//!   correct and within wrong coarse pairs.

use nalgebra::Point3;
use serde::Serialize;

use crate::eval::metrics::{fraction, median};
use crate::geometry::spatial::KdIndex;
use crate::geometry::transform::Sim3;
use crate::registration::network::{EncodedCloud, Inspection, PointMatch};

/// The distances at which rates are given (normalised target units; the paper's τ is 0.1).
pub const TAUS: [f64; 4] = [0.05, 0.1, 0.2, 0.4];

/// A coarse pair is correct when its patches come this close (normalised target units).
pub const PATCH_TAU: f64 = 0.1;

/// The ground-truth figures of one pair. Rates are fractions in [0, 1].
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PairDiagnosis {
    /// Network points of the source and the target.
    pub points: [usize; 2],
    /// Prepared (denser) points of the source and the target.
    pub prepared_points: [usize; 2],
    /// Median distance from a target network point to its nearest other target point.
    pub target_spacing: f64,
    /// Median distance from a source network point to the nearest target network point, over
    /// the source points that have one within the largest τ (the overlap).
    pub partner_median: f64,
    /// Per [`TAUS`]: fraction of source network points with a target network point within τ.
    pub partner_rate: [f64; 4],
    /// Per [`TAUS`]: the same over the prepared clouds.
    pub partner_rate_prepared: [f64; 4],
    /// Superpoints of the source and the target.
    pub superpoints: [usize; 2],
    /// Fraction of all superpoint pairs that are correct.
    pub coarse_chance: f64,
    /// Fraction of source superpoints that have a correct partner at all.
    pub coarse_matchable: f64,
    /// Coarse pairs selected, and the fraction of them that are correct.
    pub coarse_selected: usize,
    pub coarse_precision: f64,
    /// Fine matches, and their inlier ratio per [`TAUS`].
    pub fine: usize,
    pub fine_ir: [f64; 4],
    /// Inlier ratio at τ = 0.1 of the fine matches from correct / from wrong coarse pairs
    /// (0 when there are none).
    pub fine_ir_correct_coarse: f64,
    pub fine_ir_wrong_coarse: f64,
    /// Fraction of the fine matches that come from correct coarse pairs.
    pub fine_from_correct_coarse: f64,
}

/// Diagnoses one inspected pair. `source_prepared` / `target_prepared` are the normalised
/// clouds the network points were taken from (`keep` indexes them); `gt` maps the normalised
/// source frame into the normalised target frame.
pub fn diagnose(
    inspection: &Inspection,
    source_prepared: &[Point3<f64>],
    target_prepared: &[Point3<f64>],
    gt: &Sim3,
) -> PairDiagnosis {
    let src: Vec<Point3<f64>> = net_points(&inspection.source)
        .iter()
        .map(|p| gt.apply(p))
        .collect();
    let tgt = net_points(&inspection.target);
    let tgt_index = KdIndex::new(&tgt);
    let mut d = PairDiagnosis {
        points: [src.len(), tgt.len()],
        prepared_points: [source_prepared.len(), target_prepared.len()],
        ..PairDiagnosis::default()
    };
    partners(&mut d, &src, &tgt, &tgt_index);
    let src_prep: Vec<Point3<f64>> = source_prepared.iter().map(|p| gt.apply(p)).collect();
    let nearest_prep = nearest_distances(&src_prep, &KdIndex::new(target_prepared));
    d.partner_rate_prepared = TAUS.map(|t| rate(&nearest_prep, t));
    let coarse_ok = coarse(&mut d, inspection, &src, tgt.len(), &tgt_index);
    fine(&mut d, inspection, &src, &tgt, &coarse_ok);
    d
}

/// The points a network input holds (its cloud's normalised frame).
fn net_points(c: &EncodedCloud) -> Vec<Point3<f64>> {
    let data = &c.input.points.data;
    data.chunks_exact(3)
        .map(|p| Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
        .collect()
}

/// Fraction of the distances `d` below `tau`.
fn rate(d: &[f64], tau: f64) -> f64 {
    fraction(d.iter().filter(|x| **x < tau).count(), d.len())
}

/// Per point, the distance to its nearest point in `index` (infinite when it is empty).
fn nearest_distances(points: &[Point3<f64>], index: &KdIndex) -> Vec<f64> {
    points
        .iter()
        .map(|p| index.nearest(p).map_or(f64::INFINITY, |n| n.dist2.sqrt()))
        .collect()
}

/// The partner figures of the network points: `src` (mapped by the ground truth) against
/// `tgt`, in normalised target units.
fn partners(d: &mut PairDiagnosis, src: &[Point3<f64>], tgt: &[Point3<f64>], tgt_index: &KdIndex) {
    let largest = TAUS[TAUS.len() - 1];
    let nearest = nearest_distances(src, tgt_index);
    d.partner_rate = TAUS.map(|t| rate(&nearest, t));
    d.partner_median = median(nearest.iter().copied().filter(|d| *d < largest));
    d.target_spacing = median(tgt.iter().map(|p| {
        tgt_index
            .knn(p, 2)
            .get(1)
            .map_or(f64::INFINITY, |n| n.dist2.sqrt())
    }));
}

/// Per source superpoint and target superpoint, whether their patches come within
/// [`PATCH_TAU`] of each other (`src` mapped by the ground truth, `tgt_len` target points).
fn patch_correctness(
    inspection: &Inspection,
    src: &[Point3<f64>],
    tgt_len: usize,
    tgt_index: &KdIndex,
) -> Vec<Vec<bool>> {
    let (sp, tp) = (
        &inspection.source.input.indices.patches,
        &inspection.target.input.indices.patches,
    );
    let (ms, mt) = (sp.rows, tp.rows);
    // Which target superpoints each target point belongs to.
    let mut owners: Vec<Vec<usize>> = vec![Vec::new(); tgt_len];
    for j in 0..mt {
        for &q in tp.row(j) {
            if let Some(o) = usize::try_from(q).ok().and_then(|q| owners.get_mut(q)) {
                o.push(j);
            }
        }
    }
    (0..ms)
        .map(|i| {
            let mut hit = vec![false; mt];
            for &p in sp.row(i) {
                let Some(p) = usize::try_from(p).ok().and_then(|p| src.get(p)) else {
                    continue;
                };
                for n in tgt_index.within_unsorted(p, PATCH_TAU) {
                    for &j in &owners[n.index] {
                        hit[j] = true;
                    }
                }
            }
            hit
        })
        .collect()
}

/// The coarse figures; returns, per selected coarse pair, whether it is correct.
fn coarse(
    d: &mut PairDiagnosis,
    inspection: &Inspection,
    src: &[Point3<f64>],
    tgt_len: usize,
    tgt_index: &KdIndex,
) -> Vec<bool> {
    let (ms, mt) = (
        inspection.source.input.indices.patches.rows,
        inspection.target.input.indices.patches.rows,
    );
    let correct = patch_correctness(inspection, src, tgt_len, tgt_index);
    let is_correct = |i: usize, j: usize| correct.get(i).and_then(|r| r.get(j)) == Some(&true);
    let all_correct: usize = correct
        .iter()
        .map(|r| r.iter().filter(|x| **x).count())
        .sum();
    d.superpoints = [ms, mt];
    d.coarse_chance = fraction(all_correct, ms * mt);
    d.coarse_matchable = fraction(correct.iter().filter(|r| r.contains(&true)).count(), ms);
    let coarse_ok: Vec<bool> = inspection
        .coarse
        .iter()
        .map(|&(i, j)| is_correct(i, j))
        .collect();
    d.coarse_selected = coarse_ok.len();
    d.coarse_precision = fraction(coarse_ok.iter().filter(|x| **x).count(), coarse_ok.len());
    coarse_ok
}

/// The fine figures, given which selected coarse pairs are correct (`coarse_ok`).
fn fine(
    d: &mut PairDiagnosis,
    inspection: &Inspection,
    src: &[Point3<f64>],
    tgt: &[Point3<f64>],
    coarse_ok: &[bool],
) {
    let dist = |m: &PointMatch| match (src.get(m.source), tgt.get(m.target)) {
        (Some(s), Some(t)) => (s - t).norm(),
        _ => f64::INFINITY,
    };
    let dists: Vec<f64> = inspection.fine.iter().map(dist).collect();
    let from_correct: Vec<bool> = inspection
        .fine
        .iter()
        .map(|m| coarse_ok.get(m.patch) == Some(&true))
        .collect();
    let split = |want: bool| -> Vec<f64> {
        dists
            .iter()
            .zip(&from_correct)
            .filter(|(_, c)| **c == want)
            .map(|(d, _)| *d)
            .collect()
    };
    d.fine = dists.len();
    d.fine_ir = TAUS.map(|t| rate(&dists, t));
    d.fine_ir_correct_coarse = rate(&split(true), 0.1);
    d.fine_ir_wrong_coarse = rate(&split(false), 0.1);
    d.fine_from_correct_coarse = fraction(from_correct.iter().filter(|x| **x).count(), dists.len());
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::registration::network::{CloudInput, Encoded, F32Tensor, IndexSizes};

    /// A grid cloud as the network would see it (no encoder outputs: the diagnosis reads
    /// only the inputs).
    fn encoded(points: &[[f32; 3]]) -> Arc<EncodedCloud> {
        let normals = vec![[0.0, 0.0, 1.0]; points.len()];
        let empty = F32Tensor {
            shape: vec![0],
            data: Vec::new(),
        };
        Arc::new(EncodedCloud {
            input: CloudInput::new(points, &normals, &IndexSizes::default()).expect("input"),
            encoded: Encoded {
                point_features: empty.clone(),
                superpoint_features: empty,
            },
            keep: (0..points.len()).collect(),
        })
    }

    fn grid(offset_x: f32) -> Vec<[f32; 3]> {
        (0..400)
            .map(|i| {
                [
                    offset_x + (i % 20) as f32 * 0.05,
                    (i / 20) as f32 * 0.05,
                    0.0,
                ]
            })
            .collect()
    }

    fn as_points(p: &[[f32; 3]]) -> Vec<Point3<f64>> {
        p.iter()
            .map(|q| Point3::new(f64::from(q[0]), f64::from(q[1]), f64::from(q[2])))
            .collect()
    }

    /// The same cloud on both sides: every point has a partner at distance 0, matching a
    /// superpoint with itself is correct and with a far one is not, and fine matches of a
    /// point with itself are inliers at every τ.
    #[test]
    fn a_cloud_against_itself_is_diagnosed_exactly() {
        let pts = grid(0.0);
        let (src, tgt) = (encoded(&pts), encoded(&pts));
        let m = src.input.indices.patches.rows;
        assert!(m >= 4, "{m} superpoints");
        let sp = &src.input.indices.superpoints;
        // The superpoint farthest from superpoint 0 (its patch does not reach 0's).
        let far = (1..m)
            .max_by(|&a, &b| {
                let d = |k: usize| {
                    let (p, q) = (pts[sp[0] as usize], pts[sp[k] as usize]);
                    (p[0] - q[0]).hypot(p[1] - q[1])
                };
                d(a).total_cmp(&d(b))
            })
            .expect("far superpoint");
        let fine = |s: usize, t: usize, patch: usize| PointMatch {
            source: s,
            target: t,
            probability: 0.9,
            patch,
        };
        let inspection = Inspection {
            source: src,
            target: tgt,
            coarse: vec![(0, 0), (1, 1), (0, far)],
            fine: vec![fine(5, 5, 0), fine(7, 7, 1), fine(0, 399, 2)],
        };
        let p = as_points(&pts);
        let d = diagnose(&inspection, &p, &p, &Sim3::identity());
        assert_eq!(d.points, [400, 400]);
        assert_eq!(d.partner_rate, [1.0; 4]);
        assert_eq!(d.partner_rate_prepared, [1.0; 4]);
        assert!(d.partner_median.abs() < 1e-12);
        assert!(
            (d.target_spacing - 0.05).abs() < 1e-6,
            "{}",
            d.target_spacing
        );
        assert_eq!(d.coarse_selected, 3);
        assert!((d.coarse_precision - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(d.coarse_matchable, 1.0);
        assert!(
            d.coarse_chance > 0.0 && d.coarse_chance < 1.0,
            "{}",
            d.coarse_chance
        );
        assert!((d.fine_ir[1] - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(d.fine_ir_correct_coarse, 1.0);
        assert_eq!(d.fine_ir_wrong_coarse, 0.0);
        assert!((d.fine_from_correct_coarse - 2.0 / 3.0).abs() < 1e-12);
    }

    /// Shifted by more than the largest τ, nothing has a partner and no pair is correct.
    #[test]
    fn clouds_apart_have_no_partners() {
        let (a, b) = (grid(0.0), grid(5.0));
        let inspection = Inspection {
            source: encoded(&a),
            target: encoded(&b),
            coarse: vec![(0, 0)],
            fine: Vec::new(),
        };
        let d = diagnose(
            &inspection,
            &as_points(&a),
            &as_points(&b),
            &Sim3::identity(),
        );
        assert_eq!(d.partner_rate, [0.0; 4]);
        assert_eq!((d.coarse_chance, d.coarse_precision), (0.0, 0.0));
        assert_eq!((d.fine, d.fine_ir), (0, [0.0; 4]));
        assert!(d.partner_median.is_infinite());
    }
}
