//! PCA surface normals oriented toward the observing camera.
//!
//! For each point, the normal is the eigenvector of the smallest eigenvalue of the covariance of
//! its neighbourhood (the point and its nearest neighbours, `k = 33` by default as in the paper).
//! PCA only defines a line; the sign is chosen so the normal faces the point's viewpoint (the
//! centre of a camera that observed it): `n · (viewpoint − p) ≥ 0`. SfM maps mix cameras from
//! several sides, so orienting toward a per-point camera is consistent where orienting toward
//! one global origin is not. A viewpoint equal to its point means "camera unknown"; such normals
//! are oriented away from the cloud's centre instead.
//!
//! Units and frames: whatever the input points use; normals are unit vectors in the same frame.
//! Invariant of every function here: each returned normal is finite and of unit length.

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::geometry::spatial::{KdIndex, Neighbour};
use crate::geometry::stats::coordinate_median;

/// How [`estimate_normals_with`] picks neighbourhoods and orients normals.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalOptions {
    /// Nearest neighbours per point (the point itself included, as returned by the index).
    pub neighbours: usize,
    /// Optional radius cap (units of the points): neighbours farther than this are dropped
    /// (hybrid kNN + radius search, as Open3D's `KDTreeSearchParamHybrid`).
    pub radius: Option<f64>,
    /// Centre to orient away from when a viewpoint is unknown; `None`: the coordinate-wise
    /// median of the points.
    pub centre: Option<Point3<f64>>,
}

impl Default for NormalOptions {
    fn default() -> Self {
        Self {
            neighbours: 33,
            radius: None,
            centre: None,
        }
    }
}

/// PCA normals over the `k` nearest neighbours, oriented toward each point's viewpoint.
///
/// `index` must be built over `points`; `viewpoints` has one entry per point (a missing entry
/// is treated as an unknown camera). Degenerate neighbourhoods (fewer than three distinct points)
/// get the unit direction toward the viewpoint as a fallback.
pub fn estimate_normals(
    points: &[Point3<f64>],
    viewpoints: &[Point3<f64>],
    k: usize,
    index: &KdIndex,
) -> Vec<Vector3<f64>> {
    estimate_normals_with(
        points,
        viewpoints,
        index,
        &NormalOptions {
            neighbours: k,
            ..Default::default()
        },
    )
}

/// [`estimate_normals`] with full options (radius cap, explicit centre). Runs in parallel.
pub fn estimate_normals_with(
    points: &[Point3<f64>],
    viewpoints: &[Point3<f64>],
    index: &KdIndex,
    opts: &NormalOptions,
) -> Vec<Vector3<f64>> {
    let centre = opts
        .centre
        .or_else(|| coordinate_median(points))
        .unwrap_or_else(Point3::origin);
    let k = opts.neighbours.max(3);
    points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let viewpoint = viewpoints.get(i).unwrap_or(p);
            let neighbours = match opts.radius {
                Some(r) => index.knn_within(p, k, r),
                None => index.knn(p, k),
            };
            let raw = pca_normal(points, &neighbours);
            orient(raw, p, viewpoint, &centre)
        })
        .collect()
}

/// The unit PCA normal of a neighbourhood (indices into `points`), or `None` when it has fewer
/// than three points, no spread, or the eigen-decomposition is not finite.
pub fn pca_normal(points: &[Point3<f64>], neighbours: &[Neighbour]) -> Option<Vector3<f64>> {
    let pts: Vec<&Point3<f64>> = neighbours
        .iter()
        .filter_map(|n| points.get(n.index))
        .collect();
    if pts.len() < 3 {
        return None;
    }
    let inv = 1.0 / pts.len() as f64;
    let mean = pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) * inv;
    let cov = pts.iter().fold(Matrix3::zeros(), |a, p| {
        let c = p.coords - mean;
        a + c * c.transpose()
    }) * inv;
    let trace = cov.trace();
    if !(trace.is_finite() && trace > 0.0) {
        return None;
    }
    let eig = SymmetricEigen::new(cov);
    let smallest = eig.eigenvalues.imin();
    let n = eig.eigenvectors.column(smallest).into_owned();
    let norm = n.norm();
    (norm.is_finite() && norm > 0.5).then(|| n / norm)
}

/// Orients `normal` toward `viewpoint` (or away from `centre` when the viewpoint coincides with
/// the point); a missing normal becomes the unit direction used for orientation, and `+z` when
/// even that direction is undefined.
pub fn orient(
    normal: Option<Vector3<f64>>,
    point: &Point3<f64>,
    viewpoint: &Point3<f64>,
    centre: &Point3<f64>,
) -> Vector3<f64> {
    let eps = 1e-12 * (1.0 + point.coords.amax());
    let to_camera = viewpoint - point;
    let away = point - centre;
    let dir = if to_camera.norm() > eps {
        Some(to_camera)
    } else if away.norm() > eps {
        Some(away)
    } else {
        None
    };
    match (normal, dir) {
        (Some(n), Some(d)) if n.dot(&d) < 0.0 => -n,
        (Some(n), _) => n,
        (None, Some(d)) => d.normalize(),
        (None, None) => Vector3::z(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, UnitSphere};

    fn plane(n: usize) -> Vec<Point3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1e-3..1e-3),
                )
            })
            .collect()
    }

    fn check_unit(ns: &[Vector3<f64>]) {
        assert!(ns
            .iter()
            .all(|n| n.iter().all(|c| c.is_finite()) && (n.norm() - 1.0).abs() < 1e-9));
    }

    #[test]
    fn plane_normals_face_the_cameras() {
        let pts = plane(1500);
        let index = KdIndex::new(&pts);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let above: Vec<_> = (0..pts.len())
            .map(|_| {
                Point3::new(
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-3.0..3.0),
                    2.0,
                )
            })
            .collect();
        let ns = estimate_normals(&pts, &above, 33, &index);
        check_unit(&ns);
        assert!(ns.iter().all(|n| n.z > 0.99), "normals must be +z");
        let below: Vec<_> = above.iter().map(|v| Point3::new(v.x, v.y, -v.z)).collect();
        let flipped = estimate_normals(&pts, &below, 33, &index);
        assert!(flipped.iter().all(|n| n.z < -0.99), "normals must be -z");
    }

    #[test]
    fn sphere_normals_are_radial_and_outward() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<Point3<f64>> = (0..2000)
            .map(|_| Point3::from(Vector3::from(UnitSphere.sample(&mut rng))))
            .collect();
        let index = KdIndex::new(&pts);
        // Each point seen by a camera outside the sphere, roughly in front of it.
        let cams: Vec<_> = pts
            .iter()
            .map(|p| {
                let jitter = Vector3::new(
                    rng.random_range(-0.5..0.5),
                    rng.random_range(-0.5..0.5),
                    0.0,
                );
                Point3::from(p.coords * 3.0 + jitter)
            })
            .collect();
        let ns = estimate_normals(&pts, &cams, 33, &index);
        check_unit(&ns);
        let worst = pts
            .iter()
            .zip(&ns)
            .map(|(p, n)| p.coords.dot(n))
            .fold(1.0, f64::min);
        assert!(
            worst > 0.95,
            "normals must be radial and outward, worst cos {worst}"
        );
        // Unknown cameras: oriented away from the centre, i.e. outward as well.
        let ns_unknown = estimate_normals(&pts, &pts, 33, &index);
        assert!(pts
            .iter()
            .zip(&ns_unknown)
            .all(|(p, n)| p.coords.dot(n) > 0.95));
        // Cameras inside the sphere flip them.
        let inside = vec![Point3::origin(); pts.len()];
        let ns_in = estimate_normals(&pts, &inside, 33, &index);
        assert!(pts.iter().zip(&ns_in).all(|(p, n)| p.coords.dot(n) < -0.95));
    }

    #[test]
    fn degenerate_neighbourhoods_fall_back_to_the_camera_direction() {
        let pts = vec![Point3::new(1.0, 1.0, 1.0); 10];
        let index = KdIndex::new(&pts);
        let cams = vec![Point3::new(1.0, 1.0, 3.0); 10];
        let ns = estimate_normals(&pts, &cams, 33, &index);
        check_unit(&ns);
        assert!(ns.iter().all(|n| (n - Vector3::z()).norm() < 1e-12));
        // No camera and no offset from the centre: still a unit vector.
        let ns = estimate_normals(&pts, &pts, 33, &index);
        check_unit(&ns);
        // Radius cap leaving fewer than three neighbours.
        let sparse: Vec<_> = (0..5)
            .map(|i| Point3::new(i as f64 * 10.0, 0.0, 0.0))
            .collect();
        let index = KdIndex::new(&sparse);
        let opts = NormalOptions {
            radius: Some(1.0),
            ..Default::default()
        };
        check_unit(&estimate_normals_with(&sparse, &sparse, &index, &opts));
    }
}
