//! The descriptor-free map representation that every registration stage works on.

use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::transform::Sim3;

/// Mean of `points` (their frame and units), `None` for no points.
pub fn centroid(points: &[Point3<f64>]) -> Option<Point3<f64>> {
    (!points.is_empty()).then(|| {
        Point3::from(
            points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / points.len() as f64,
        )
    })
}

/// Mean and population covariance (units squared) of `points`, `None` for no points.
pub fn moments(points: &[Point3<f64>]) -> Option<(Point3<f64>, Matrix3<f64>)> {
    let mean = centroid(points)?;
    let cov = points.iter().fold(Matrix3::zeros(), |a, p| {
        let d = p - mean;
        a + d * d.transpose()
    }) / points.len() as f64;
    Some((mean, cov))
}

/// Why a set of arrays is not a valid [`PointCloud`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CloudError {
    #[error("point cloud is empty")]
    Empty,
    #[error("{what} has {got} entries but there are {points} points")]
    LengthMismatch {
        what: &'static str,
        got: usize,
        points: usize,
    },
    #[error("{what} {index} is not finite")]
    NotFinite { what: &'static str, index: usize },
    #[error("point cloud has {got} points, more than the limit of {limit}")]
    TooManyPoints { got: usize, limit: usize },
}

/// A map's geometry: 3D points, for each point the centre of one camera that observed it (the
/// "viewpoint", used to orient normals), and optionally unit normals.
///
/// Coordinates are in the map's own frame; units are whatever the map's SfM produced (metres
/// unknown). Invariants, checked by [`PointCloud::new`]: at least one point, `viewpoints` and
/// (when present) `normals` have one entry per point, and every coordinate is finite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointCloud {
    points: Vec<Point3<f64>>,
    viewpoints: Vec<Point3<f64>>,
    normals: Option<Vec<Vector3<f64>>>,
}

impl PointCloud {
    /// Builds a cloud, checking the invariants above.
    pub fn new(
        points: Vec<Point3<f64>>,
        viewpoints: Vec<Point3<f64>>,
        normals: Option<Vec<Vector3<f64>>>,
    ) -> Result<Self, CloudError> {
        if points.is_empty() {
            return Err(CloudError::Empty);
        }
        if viewpoints.len() != points.len() {
            return Err(CloudError::LengthMismatch {
                what: "viewpoints",
                got: viewpoints.len(),
                points: points.len(),
            });
        }
        if let Some(n) = &normals {
            if n.len() != points.len() {
                return Err(CloudError::LengthMismatch {
                    what: "normals",
                    got: n.len(),
                    points: points.len(),
                });
            }
            if let Some(i) = n.iter().position(|v| !v.iter().all(|c| c.is_finite())) {
                return Err(CloudError::NotFinite {
                    what: "normal",
                    index: i,
                });
            }
        }
        if let Some(i) = points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
            return Err(CloudError::NotFinite {
                what: "point",
                index: i,
            });
        }
        if let Some(i) = viewpoints
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(CloudError::NotFinite {
                what: "viewpoint",
                index: i,
            });
        }
        Ok(Self {
            points,
            viewpoints,
            normals,
        })
    }

    /// A cloud whose viewpoints are all unknown: each viewpoint is set to the point itself, which
    /// orientation code treats as "no camera information" (normals are then oriented away from
    /// the cloud's centroid).
    pub fn without_viewpoints(points: Vec<Point3<f64>>) -> Result<Self, CloudError> {
        let vp = points.clone();
        Self::new(points, vp, None)
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false for a constructed cloud (kept for API symmetry with collections).
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    pub fn viewpoints(&self) -> &[Point3<f64>] {
        &self.viewpoints
    }

    pub fn normals(&self) -> Option<&[Vector3<f64>]> {
        self.normals.as_deref()
    }

    /// Number of distinct viewpoints (bitwise equal coordinates count once): the cameras that
    /// saw the map, or the point count when viewpoints are unknown (each is its point).
    pub fn distinct_viewpoints(&self) -> usize {
        let mut distinct: Vec<[u64; 3]> = self
            .viewpoints
            .iter()
            .map(|p| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()])
            .collect();
        distinct.sort_unstable();
        distinct.dedup();
        distinct.len()
    }

    /// Replaces the normals (must have one per point and be finite).
    pub fn with_normals(self, normals: Vec<Vector3<f64>>) -> Result<Self, CloudError> {
        Self::new(self.points, self.viewpoints, Some(normals))
    }

    /// Checks the point count against a configured limit.
    pub fn check_limit(&self, limit: usize) -> Result<(), CloudError> {
        if self.len() > limit {
            return Err(CloudError::TooManyPoints {
                got: self.len(),
                limit,
            });
        }
        Ok(())
    }

    /// The cloud mapped by `new_from_old` (points and viewpoints transformed, normals rotated).
    pub fn transformed(&self, new_from_old: &Sim3) -> Self {
        Self {
            points: self.points.iter().map(|p| new_from_old.apply(p)).collect(),
            viewpoints: self
                .viewpoints
                .iter()
                .map(|p| new_from_old.apply(p))
                .collect(),
            normals: self
                .normals
                .as_ref()
                .map(|n| n.iter().map(|v| new_from_old.apply_direction(v)).collect()),
        }
    }

    /// The sub-cloud of the given point indices (in that order). Indices must be in range.
    pub fn select(&self, indices: &[usize]) -> Self {
        Self {
            points: indices.iter().map(|&i| self.points[i]).collect(),
            viewpoints: indices.iter().map(|&i| self.viewpoints[i]).collect(),
            normals: self
                .normals
                .as_ref()
                .map(|n| indices.iter().map(|&i| n[i]).collect()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_arrays() {
        let p = vec![Point3::new(0.0, 0.0, 0.0)];
        assert_eq!(
            PointCloud::new(vec![], vec![], None),
            Err(CloudError::Empty)
        );
        assert!(matches!(
            PointCloud::new(p.clone(), vec![], None),
            Err(CloudError::LengthMismatch { .. })
        ));
        let nan = vec![Point3::new(f64::NAN, 0.0, 0.0)];
        assert_eq!(
            PointCloud::new(nan.clone(), p.clone(), None),
            Err(CloudError::NotFinite {
                what: "point",
                index: 0
            })
        );
        assert!(PointCloud::new(p.clone(), p, None).is_ok());
    }
}
