//! A rotation-, translation- and scale-invariant global descriptor of a map, used to pick
//! automatic-merge candidates when a tenant holds many maps.
//!
//! The descriptor is a pair of shape distributions (Osada et al.'s D2 idea):
//! - `d2`: histogram of distances between random point pairs, divided by their median;
//! - `radial`: histogram of distances to the robust centroid (coordinate-wise median), divided by
//!   their median.
//!
//! Both are invariant to rotation, translation and uniform scale, so a Sim(3)-transformed copy of
//! a map has (up to sampling noise) the same descriptor. Distance: L1 between histograms (each
//! sums to 1), so it lies in [0, 4]. The stored JSON also keeps the map's centroid and RMS radius
//! (map units), which the graph uses for its residuals.

use model::cloud::PointCloud;
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

const D2_BINS: usize = 32;
const RADIAL_BINS: usize = 16;
/// Histogram range in medians.
const RANGE: f64 = 4.0;
const PAIRS: usize = 20_000;

/// The descriptor and the map statistics stored with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GlobalDescriptor {
    /// Mean of the points (map frame).
    pub centroid: [f64; 3],
    /// RMS distance from `centroid` (map units).
    pub radius: f64,
    pub d2: Vec<f64>,
    pub radial: Vec<f64>,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

fn histogram(values: &[f64], scale: f64, bins: usize) -> Vec<f64> {
    let mut h = vec![0.0; bins];
    if values.is_empty() || !(scale > 0.0) {
        return h;
    }
    for v in values {
        let b = ((v / scale) / RANGE * bins as f64).floor();
        let b = if b.is_finite() { (b.max(0.0) as usize).min(bins - 1) } else { bins - 1 };
        h[b] += 1.0;
    }
    let total = values.len() as f64;
    h.iter_mut().for_each(|x| *x /= total);
    h
}

impl GlobalDescriptor {
    /// Computes the descriptor (deterministic: fixed seed).
    pub fn compute(cloud: &PointCloud) -> Self {
        let pts = cloud.points();
        let n = pts.len().max(1) as f64;
        let mean = pts.iter().fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords) / n;
        let radius = (pts.iter().map(|p| (p.coords - mean).norm_squared()).sum::<f64>() / n).sqrt();
        let robust = {
            let mut c = [0.0; 3];
            for (k, ck) in c.iter_mut().enumerate() {
                let mut v: Vec<f64> = pts.iter().map(|p| p[k]).collect();
                *ck = median(&mut v);
            }
            Point3::from(c)
        };
        let mut radial: Vec<f64> = pts.iter().map(|p| (p - robust).norm()).collect();
        let mut sorted = radial.clone();
        let r_med = median(&mut sorted);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
        let mut d2: Vec<f64> = Vec::with_capacity(PAIRS);
        if pts.len() >= 2 {
            for _ in 0..PAIRS {
                let a = rng.random_range(0..pts.len());
                let b = rng.random_range(0..pts.len());
                if a != b {
                    d2.push((pts[a] - pts[b]).norm());
                }
            }
        }
        let mut sorted = d2.clone();
        let d_med = median(&mut sorted);
        radial.retain(|v| v.is_finite());
        Self {
            centroid: [mean.x, mean.y, mean.z],
            radius: if radius > 0.0 { radius } else { 1.0 },
            d2: histogram(&d2, d_med, D2_BINS),
            radial: histogram(&radial, r_med, RADIAL_BINS),
        }
    }

    /// L1 distance between descriptors (0 = identical shape distributions, at most 4).
    pub fn distance(&self, other: &Self) -> f64 {
        let l1 = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f64>();
        l1(&self.d2, &other.d2) + l1(&self.radial, &other.radial)
    }

    pub fn centroid(&self) -> Point3<f64> {
        Point3::from(self.centroid)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::Sim3;
    use nalgebra::{Rotation3, Vector3};

    fn cloud(seed: u64, stretch: f64) -> PointCloud {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let p: Vec<_> = (0..3000)
            .map(|_| {
                Point3::new(
                    rng.random_range(-1.0..1.0) * stretch,
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.2..0.2),
                )
            })
            .collect();
        PointCloud::without_viewpoints(p).unwrap()
    }

    #[test]
    fn invariant_to_similarity_and_discriminative() {
        let a = cloud(1, 4.0);
        let t = Sim3::new(3.0, Rotation3::from_euler_angles(0.5, 1.0, -2.0), Vector3::new(10.0, -3.0, 2.0));
        let da = GlobalDescriptor::compute(&a);
        let db = GlobalDescriptor::compute(&a.transformed(&t));
        let dc = GlobalDescriptor::compute(&cloud(2, 1.0));
        assert!(da.distance(&db) < 0.05, "{}", da.distance(&db));
        assert!(da.distance(&dc) > 4.0 * da.distance(&db).max(0.01), "{}", da.distance(&dc));
        assert!((db.radius / da.radius - 3.0).abs() < 1e-9);
    }
}
