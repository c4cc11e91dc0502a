//! Synthetic camera trajectories (Algorithm 1 of the paper).
//!
//! A trajectory starts at a random image of the remaining pool and repeatedly moves to the
//! nearest remaining image under
//! `dist(a, b) = w_rot · θ(a, b) / θ̃ + w_centre · ‖c_a − c_b‖ / d̃`,
//! where `θ` is the geodesic angle between the two camera rotations, `c` the camera centres and
//! `θ̃`, `d̃` the medians of those two quantities over image pairs of the scene (so both terms are
//! dimensionless and comparable, and the weights mean what they say). The weights are drawn per
//! trajectory: `w_rot ~ U(0, 1)`, `w_centre = 1 − w_rot`. Chosen images leave the pool, so the
//! trajectories of one round are disjoint.
//!
//! Length convention: a trajectory holds `n` images in total (start included), `n` drawn
//! uniformly from `{n_low, …, n_high}`; a round starts new trajectories while at least `n_low`
//! images remain, and cuts the last one to what is left, so every length lies in
//! `[n_low, n_high]`.

use nalgebra::{Point3, UnitQuaternion};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::sfm::{ImageId, Reconstruction};

/// Pose of one image as Algorithm 1 sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImagePose {
    pub id: ImageId,
    /// `cam_from_world` rotation.
    pub rotation: UnitQuaternion<f64>,
    /// Camera centre (world frame).
    pub centre: Point3<f64>,
}

/// The poses of every image of a reconstruction with a finite pose, in id order.
pub fn image_poses(rec: &Reconstruction) -> Vec<ImagePose> {
    rec.images
        .values()
        .filter_map(|im| {
            let centre = im.centre();
            let finite = centre.iter().all(|c| c.is_finite())
                && im.rotation.coords.iter().all(|c| c.is_finite());
            finite.then_some(ImagePose {
                id: im.id,
                rotation: im.rotation,
                centre,
            })
        })
        .collect()
}

/// Normalisers of the two distance terms: median geodesic rotation angle (radians) and median
/// centre distance (world units) over image pairs. Both are positive (1 when the median is 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DistanceScales {
    pub rotation_rad: f64,
    pub centre: f64,
}

impl DistanceScales {
    /// Medians over all pairs for up to 600 images, else over a deterministic strided subset
    /// of about 180 000 pairs.
    pub fn from_poses(poses: &[ImagePose]) -> Self {
        let n = poses.len();
        let mut rot = Vec::new();
        let mut cen = Vec::new();
        let total_pairs = n.saturating_mul(n.saturating_sub(1)) / 2;
        let stride = (total_pairs / 180_000).max(1);
        let mut k = 0usize;
        for i in 0..n {
            for j in (i + 1)..n {
                if k.is_multiple_of(stride) {
                    rot.push(poses[i].rotation.angle_to(&poses[j].rotation));
                    cen.push((poses[i].centre - poses[j].centre).norm());
                }
                k += 1;
            }
        }
        Self {
            rotation_rad: positive_median(&mut rot),
            centre: positive_median(&mut cen),
        }
    }
}

fn positive_median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 1.0;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    if m.is_finite() && *m > 0.0 {
        *m
    } else {
        1.0
    }
}

/// Per-trajectory weights of the distance terms (`rotation + centre = 1`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryWeights {
    pub rotation: f64,
    pub centre: f64,
}

impl TrajectoryWeights {
    /// Draws `rotation ~ U(0, 1)`, `centre = 1 − rotation`.
    pub fn sample(rng: &mut ChaCha8Rng) -> Self {
        let rotation = rng.random_range(0.0..=1.0);
        Self {
            rotation,
            centre: 1.0 - rotation,
        }
    }

    /// The weighted, normalised distance between two image poses.
    pub fn distance(&self, a: &ImagePose, b: &ImagePose, scales: &DistanceScales) -> f64 {
        self.rotation * a.rotation.angle_to(&b.rotation) / scales.rotation_rad
            + self.centre * (a.centre - b.centre).norm() / scales.centre
    }
}

/// One synthetic trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Image ids in visiting order.
    pub images: Vec<ImageId>,
    /// The weights its nearest-neighbour steps used.
    pub weights: TrajectoryWeights,
}

/// Trajectory length bounds for a scene of `n_images` images: `n_high` is clamped to
/// `max(min_images, ⌊max_fraction · n_images⌋)` and to `n_images`; `n_low` is scaled by the same
/// factor (`n_low · hi / n_high`, at least `min_images`) and clamped to `[2, hi]`. Scenes large
/// enough keep the paper's bounds unchanged.
pub fn scaled_bounds(
    n_images: usize,
    n_low: usize,
    n_high: usize,
    max_fraction: f64,
    min_images: usize,
) -> (usize, usize) {
    let n_high = n_high.max(n_low).max(2);
    let frac = (max_fraction.clamp(0.0, 1.0) * n_images as f64).floor() as usize;
    let hi = n_high.min(frac.max(min_images)).min(n_images).max(2);
    let lo_scaled = (n_low as f64 * hi as f64 / n_high as f64).round() as usize;
    let lo = n_low.min(lo_scaled.max(min_images)).clamp(2, hi);
    (lo, hi)
}

/// Algorithm 1: draws one trajectory from `remaining` (indices into `poses`), removing the
/// chosen images from it. `None` when fewer than `n_low` images remain. Ties in the
/// nearest-neighbour step go to the lower pose index.
pub fn generate_trajectory(
    poses: &[ImagePose],
    scales: &DistanceScales,
    remaining: &mut Vec<usize>,
    n_low: usize,
    n_high: usize,
    rng: &mut ChaCha8Rng,
) -> Option<Trajectory> {
    let n_low = n_low.max(1);
    remaining.retain(|&i| i < poses.len());
    if remaining.len() < n_low {
        return None;
    }
    let n = rng
        .random_range(n_low..=n_high.max(n_low))
        .min(remaining.len());
    let weights = TrajectoryWeights::sample(rng);
    let start = remaining[rng.random_range(0..remaining.len())];
    let images = nearest_neighbour_walk(poses, scales, remaining, start, n, &weights);
    Some(Trajectory { images, weights })
}

/// The deterministic part of Algorithm 1: from pose index `start` (which must be in
/// `remaining`), visit `n` images in total, each step moving to the nearest image of
/// `remaining` under `weights`; visited indices leave `remaining`. Returns the visited image
/// ids in order (fewer than `n` if `remaining` runs out; empty if `start` is not in it).
pub fn nearest_neighbour_walk(
    poses: &[ImagePose],
    scales: &DistanceScales,
    remaining: &mut Vec<usize>,
    start: usize,
    n: usize,
    weights: &TrajectoryWeights,
) -> Vec<ImageId> {
    let Some(start_pos) = remaining
        .iter()
        .position(|&i| i == start && i < poses.len())
    else {
        return Vec::new();
    };
    let mut current = remaining.swap_remove(start_pos);
    let mut images = Vec::with_capacity(n);
    images.push(poses[current].id);
    while images.len() < n {
        let best = remaining
            .iter()
            .enumerate()
            .filter(|(_, &i)| i < poses.len())
            .map(|(pos, &i)| (pos, i, weights.distance(&poses[current], &poses[i], scales)))
            .min_by(|a, b| a.2.total_cmp(&b.2).then(a.1.cmp(&b.1)));
        let Some((pos, _, _)) = best else { break };
        current = remaining.swap_remove(pos);
        images.push(poses[current].id);
    }
    images
}

/// One round: Algorithm 1 repeated on the full pool of `poses` until fewer than `n_low`
/// images remain. The trajectories are pairwise disjoint.
pub fn trajectory_round(
    poses: &[ImagePose],
    scales: &DistanceScales,
    n_low: usize,
    n_high: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Trajectory> {
    let mut remaining: Vec<usize> = (0..poses.len()).collect();
    let mut out = Vec::new();
    while let Some(t) = generate_trajectory(poses, scales, &mut remaining, n_low, n_high, rng) {
        out.push(t);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rand::SeedableRng;
    use std::collections::{BTreeMap, BTreeSet};

    /// Poses scattered over a plane with random yaw, like a random image collection.
    fn poses(n: usize, seed: u64) -> Vec<ImagePose> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| ImagePose {
                id: i as u32 * 3 + 1,
                rotation: UnitQuaternion::from_axis_angle(
                    &Vector3::y_axis(),
                    rng.random_range(-3.0..3.0),
                ),
                centre: Point3::new(
                    rng.random_range(-50.0..50.0),
                    0.0,
                    rng.random_range(-50.0..50.0),
                ),
            })
            .collect()
    }

    #[test]
    fn each_step_is_the_nearest_unused_image() {
        let p = poses(400, 1);
        let scales = DistanceScales::from_poses(&p);
        let (lo, hi) = scaled_bounds(p.len(), 75, 300, 0.4, 5);
        assert_eq!((lo, hi), (40, 160));
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let round = trajectory_round(&p, &scales, lo, hi, &mut rng);
        assert!(round.len() >= 2);
        let by_id: BTreeMap<u32, &ImagePose> = p.iter().map(|x| (x.id, x)).collect();
        let mut used = BTreeSet::new();
        for t in &round {
            assert!(
                (lo..=hi).contains(&t.images.len()),
                "length {}",
                t.images.len()
            );
            assert!((t.weights.rotation + t.weights.centre - 1.0).abs() < 1e-12);
            let start: BTreeSet<u32> = used.clone();
            for w in t.images.windows(2) {
                // Nothing unused (not taken by an earlier trajectory nor earlier in this one)
                // is strictly closer to the current image than the chosen next one.
                let cur = by_id[&w[0]];
                let d_next = t.weights.distance(cur, by_id[&w[1]], &scales);
                let taken: BTreeSet<u32> = t
                    .images
                    .iter()
                    .take_while(|&&id| id != w[1])
                    .copied()
                    .collect();
                for q in &p {
                    if start.contains(&q.id) || taken.contains(&q.id) {
                        continue;
                    }
                    assert!(t.weights.distance(cur, q, &scales) >= d_next - 1e-12);
                }
            }
            for id in &t.images {
                assert!(
                    used.insert(*id),
                    "image {id} in two trajectories of a round"
                );
            }
        }
        // The round stops only when fewer than n_low images remain.
        assert!(p.len() - used.len() < lo);
    }

    #[test]
    fn bounds_scale_down_for_small_scenes() {
        assert_eq!(scaled_bounds(5000, 75, 300, 0.4, 5), (75, 300));
        assert_eq!(scaled_bounds(120, 75, 300, 0.4, 5), (12, 48));
        assert_eq!(scaled_bounds(27, 75, 300, 0.4, 5), (5, 10));
        assert_eq!(scaled_bounds(3, 75, 300, 0.4, 5), (3, 3));
        let (lo, hi) = scaled_bounds(0, 75, 300, 0.4, 5);
        assert!(lo <= hi);
    }

    #[test]
    fn weights_change_the_order() {
        // Images on a line with rotations that alternate: centre-only and rotation-only
        // weights must walk the pool differently.
        let p: Vec<ImagePose> = (0..40)
            .map(|i| ImagePose {
                id: i + 1,
                rotation: UnitQuaternion::from_axis_angle(
                    &Vector3::y_axis(),
                    if i % 2 == 0 { 0.0 } else { 2.0 },
                ),
                centre: Point3::new(i as f64, 0.0, 0.0),
            })
            .collect();
        let scales = DistanceScales::from_poses(&p);
        let walk = |w: TrajectoryWeights| {
            let mut rem: Vec<usize> = (0..p.len()).collect();
            let order = nearest_neighbour_walk(&p, &scales, &mut rem, 0, 40, &w);
            assert!(rem.is_empty());
            order
        };
        let by_centre = walk(TrajectoryWeights {
            rotation: 0.0,
            centre: 1.0,
        });
        let by_rotation = walk(TrajectoryWeights {
            rotation: 1.0,
            centre: 0.0,
        });
        assert_eq!(by_centre, (1..=40).collect::<Vec<u32>>());
        assert_eq!(&by_rotation[..3], &[1, 3, 5]);
    }
}
