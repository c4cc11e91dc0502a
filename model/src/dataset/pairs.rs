//! Pair selection between partial reconstructions and the random frames applied to them.

use nalgebra::{Point3, Rotation3, Vector3};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::geometry::pose_error as metrics;
use crate::geometry::transform::{Mode, Sim3};
use crate::sfm::ImageId;

/// A random frame for one partial, `new_from_scene`:
/// `x_new = s·R·(x − centroid) + s·unit·v`, with `R` from ZYX Euler angles each uniform in
/// `[0, 2π]` (as in the paper), `s = 1` for SE(3) or log-uniform in `[scale_min, scale_max]`
/// for Sim(3), and `v` uniform in `[−translation_range, translation_range]³` (so the offset is
/// measured in units of the partial's own robust scale `unit`).
pub fn random_frame(
    mode: Mode,
    centroid: &Point3<f64>,
    unit: f64,
    scale_range: (f64, f64),
    translation_range: f64,
    rng: &mut ChaCha8Rng,
) -> Sim3 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let (roll, pitch, yaw) = (
        rng.random_range(0.0..=two_pi),
        rng.random_range(0.0..=two_pi),
        rng.random_range(0.0..=two_pi),
    );
    let rotation = Rotation3::from_euler_angles(roll, pitch, yaw);
    let scale = match mode {
        Mode::Se3 => 1.0,
        Mode::Sim3 => {
            let (lo, hi) = (scale_range.0.ln(), scale_range.1.ln());
            if hi > lo {
                rng.random_range(lo..=hi).exp()
            } else {
                scale_range.0
            }
        }
    };
    let tr = translation_range.abs();
    let v = if tr > 0.0 {
        Vector3::new(
            rng.random_range(-tr..=tr),
            rng.random_range(-tr..=tr),
            rng.random_range(-tr..=tr),
        )
    } else {
        Vector3::zeros()
    };
    let translation = scale * (v * unit - rotation * centroid.coords);
    Sim3::new(scale, rotation, translation)
}

/// True when two ascending id lists share no element.
pub fn disjoint(a: &[ImageId], b: &[ImageId]) -> bool {
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => return false,
        }
    }
    true
}

/// What pair selection needs to know about one partial (scene frame).
pub struct PartialSummary<'a> {
    /// Image ids, ascending.
    pub images: &'a [ImageId],
    pub points: &'a [Point3<f64>],
    /// Robust σ/√2 of `points`.
    pub unit: f64,
}

/// A selected pair: indices into the summaries and the overlap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Selected {
    pub source: usize,
    pub target: usize,
    pub overlap: f64,
}

/// Picks up to `quota` pairs among `members` (indices into `parts`): only pairs with disjoint
/// image sets, in random order with a random source/target orientation, kept when
/// `metrics::overlap(source, target, tau · source.unit) >= min_overlap` (the partials share the
/// scene frame, so no transform is applied). Overlaps are computed in parallel chunks; at most
/// `max_evaluations` candidates are evaluated, so the call is bounded.
pub fn select_pairs(
    parts: &[PartialSummary<'_>],
    members: &[usize],
    quota: usize,
    min_overlap: f64,
    tau: f64,
    max_evaluations: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Selected> {
    let mut candidates: Vec<(usize, usize)> = Vec::new();
    for (k, &a) in members.iter().enumerate() {
        for &b in &members[k + 1..] {
            if disjoint(parts[a].images, parts[b].images) {
                candidates.push((a, b));
            }
        }
    }
    candidates.shuffle(rng);
    let oriented: Vec<(usize, usize)> = candidates
        .into_iter()
        .map(|(a, b)| if rng.random::<bool>() { (a, b) } else { (b, a) })
        .take(max_evaluations)
        .collect();
    let mut out = Vec::new();
    let chunk = (2 * quota).max(8);
    for block in oriented.chunks(chunk) {
        if out.len() >= quota {
            break;
        }
        let overlaps: Vec<f64> = block
            .par_iter()
            .map(|&(s, t)| metrics::overlap(parts[s].points, parts[t].points, tau * parts[s].unit))
            .collect();
        for (&(s, t), ov) in block.iter().zip(overlaps) {
            if out.len() < quota && ov >= min_overlap {
                out.push(Selected {
                    source: s,
                    target: t,
                    overlap: ov,
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn random_frames_follow_the_mode() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let c = Point3::new(10.0, -3.0, 2.0);
        for _ in 0..50 {
            let f = random_frame(Mode::Se3, &c, 2.0, (0.5, 2.0), 1.0, &mut rng);
            assert_eq!(f.scale, 1.0);
            assert!((f.rotation.matrix().determinant() - 1.0).abs() < 1e-12);
            // The centroid lands within translation_range·unit of the origin (per axis).
            assert!(f.apply(&c).coords.amax() <= 2.0 + 1e-9);
            let g = random_frame(Mode::Sim3, &c, 2.0, (0.5, 2.0), 1.0, &mut rng);
            assert!((0.5..=2.0).contains(&g.scale));
            assert!(g.apply(&c).coords.amax() <= 2.0 * g.scale + 1e-9);
        }
    }

    #[test]
    fn disjointness() {
        assert!(disjoint(&[1, 3, 5], &[2, 4, 6]));
        assert!(!disjoint(&[1, 3, 5], &[0, 5]));
        assert!(disjoint(&[], &[1]));
    }

    #[test]
    fn selection_respects_overlap_and_disjointness() {
        // Three partials: A and B overlap fully but share an image; A and C overlap half.
        let grid: Vec<Point3<f64>> = (0..400)
            .map(|i| Point3::new((i % 20) as f64, (i / 20) as f64, 0.0))
            .collect();
        let half: Vec<Point3<f64>> = grid
            .iter()
            .map(|p| Point3::new(p.x + 10.0, p.y, 0.0))
            .collect();
        let parts = [
            PartialSummary {
                images: &[1, 2],
                points: &grid,
                unit: 1.0,
            },
            PartialSummary {
                images: &[2, 3],
                points: &grid,
                unit: 1.0,
            },
            PartialSummary {
                images: &[4, 5],
                points: &half,
                unit: 1.0,
            },
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let sel = select_pairs(&parts, &[0, 1, 2], 10, 0.3, 0.1, 100, &mut rng);
        assert_eq!(sel.len(), 2, "{sel:?}");
        for s in &sel {
            assert!(s.source == 2 || s.target == 2);
            assert!((s.overlap - 0.5).abs() < 1e-9);
        }
        let strict = select_pairs(&parts, &[0, 1, 2], 10, 0.6, 0.1, 100, &mut rng);
        assert!(strict.is_empty());
    }
}
