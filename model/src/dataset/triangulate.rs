//! Multi-view triangulation of one 3D point from 2D keypoints with fixed camera poses.
//!
//! This is the re-triangulation step of the dataset pipeline (the paper keeps the poses of the
//! joint reconstruction and only triangulates): every observation's pixel is unprojected to a
//! normalised ray with [`crate::sfm::camera::unproject`], a linear multi-view DLT (SVD of the stacked
//! `2n × 4` system, in a frame centred on and scaled by the observing cameras for conditioning)
//! gives the point, then observations whose reprojection error exceeds the threshold (or that
//! see the point behind the camera) are dropped one at a time, worst first, and the point is
//! re-solved from the rest. A point is accepted when at least `min_observations` observations
//! survive and the largest angle between two of their viewing rays reaches the minimum
//! triangulation angle.
//!
//! Frames: poses are COLMAP `cam_from_world`; the result is in the world frame of the poses.
//! Units: pixels for errors, degrees for angles, world units for the point.

use nalgebra::{DMatrix, Matrix3, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::sfm::camera;
use crate::sfm::{Camera, Image, ImageId, TrackElement};

/// Acceptance thresholds of [`triangulate`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TriangulationOptions {
    /// Largest reprojection error (pixels) of an observation kept in the track (default 4).
    pub max_reprojection_error_px: f64,
    /// Smallest accepted triangulation angle (degrees): the largest angle between two viewing
    /// rays of the kept observations must reach it (default 1.5).
    pub min_triangulation_angle_deg: f64,
    /// Smallest number of kept observations (default 2; values below 2 are treated as 2).
    pub min_observations: usize,
}

impl Default for TriangulationOptions {
    fn default() -> Self {
        Self {
            max_reprojection_error_px: 4.0,
            min_triangulation_angle_deg: 1.5,
            min_observations: 2,
        }
    }
}

/// One 2D observation of the point: the image (pose `cam_from_world`), its camera (intrinsics)
/// and the measured pixel (COLMAP pixel convention).
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    pub camera: &'a Camera,
    pub image: &'a Image,
    pub xy: Point2<f64>,
}

/// An accepted triangulation.
#[derive(Debug, Clone, PartialEq)]
pub struct Triangulated {
    /// The point in the world frame of the poses.
    pub xyz: Point3<f64>,
    /// Indices into the input observations of those kept, ascending.
    pub inliers: Vec<usize>,
    /// Mean reprojection error of the kept observations (pixels).
    pub mean_error_px: f64,
    /// Largest angle between two kept viewing rays (degrees).
    pub angle_deg: f64,
}

/// Why a point was not triangulated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TriangulationFailure {
    #[error("fewer than {needed} usable observations remain")]
    TooFewObservations { needed: usize },
    #[error("the linear system is degenerate (point at infinity or coincident rays)")]
    Degenerate,
    #[error("triangulation angle below the threshold")]
    SmallAngle,
}

/// A track re-solved by [`triangulate_track`]: the point and its inlier track elements.
#[derive(Debug, Clone, PartialEq)]
pub struct TriangulatedTrack {
    pub xyz: Point3<f64>,
    /// The kept elements of the input track (at least two distinct images), input order.
    pub track: Vec<TrackElement>,
    pub mean_error_px: f64,
}

/// Triangulates a track from the keypoints it names: `lookup` gives each image and its camera
/// (elements whose image or keypoint is unknown are skipped). `None` when the point is rejected
/// or fewer than two distinct images remain among the inliers.
pub fn triangulate_track<'a>(
    track: &[TrackElement],
    lookup: impl Fn(ImageId) -> Option<(&'a Image, &'a Camera)>,
    opts: &TriangulationOptions,
) -> Option<TriangulatedTrack> {
    let (elements, obs): (Vec<TrackElement>, Vec<Observation<'a>>) = track
        .iter()
        .filter_map(|te| {
            let (image, camera) = lookup(te.image_id)?;
            let xy = image.keypoints.get(te.keypoint_index as usize)?.xy;
            Some((*te, Observation { camera, image, xy }))
        })
        .unzip();
    let t = triangulate(&obs, opts).ok()?;
    let kept: Vec<TrackElement> = t.inliers.iter().map(|&k| elements[k]).collect();
    let mut ids: Vec<ImageId> = kept.iter().map(|te| te.image_id).collect();
    ids.sort_unstable();
    ids.dedup();
    (ids.len() >= 2).then_some(TriangulatedTrack {
        xyz: t.xyz,
        track: kept,
        mean_error_px: t.mean_error_px,
    })
}

/// A usable observation, precomputed.
struct Ray {
    input_index: usize,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
    centre: Vector3<f64>,
    /// Normalised image coordinates (x/z, y/z).
    uv: [f64; 2],
    xy: Point2<f64>,
}

/// Triangulates one point from its observations (see the module docs for the method).
pub fn triangulate(
    observations: &[Observation<'_>],
    opts: &TriangulationOptions,
) -> Result<Triangulated, TriangulationFailure> {
    let needed = opts.min_observations.max(2);
    let mut rays: Vec<Ray> = observations
        .iter()
        .enumerate()
        .filter_map(|(i, o)| {
            let ray = camera::unproject(o.camera.model, &o.camera.params, &o.xy)?;
            if !(ray.z.is_finite() && ray.z.abs() > 1e-12) {
                return None;
            }
            let (u, v) = (ray.x / ray.z, ray.y / ray.z);
            if !(u.is_finite() && v.is_finite()) {
                return None;
            }
            let rotation = *o.image.rotation.to_rotation_matrix().matrix();
            let translation = o.image.translation;
            if !translation.iter().all(|c| c.is_finite()) {
                return None;
            }
            Some(Ray {
                input_index: i,
                rotation,
                translation,
                centre: -(rotation.transpose() * translation),
                uv: [u, v],
                xy: o.xy,
            })
        })
        .collect();

    let max_err = opts.max_reprojection_error_px;
    loop {
        if rays.len() < needed {
            return Err(TriangulationFailure::TooFewObservations { needed });
        }
        let x = dlt(&rays).ok_or(TriangulationFailure::Degenerate)?;
        let errors: Vec<f64> = rays
            .iter()
            .zip(observations_of(&rays, observations))
            .map(|(r, o)| reprojection_error(r, o, &x))
            .collect();
        let (worst, worst_err) = errors
            .iter()
            .copied()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, 0.0));
        if worst_err <= max_err {
            let angle_deg = max_ray_angle_deg(&rays, &x);
            if angle_deg < opts.min_triangulation_angle_deg {
                return Err(TriangulationFailure::SmallAngle);
            }
            let mean_error_px = errors.iter().sum::<f64>() / errors.len() as f64;
            return Ok(Triangulated {
                xyz: Point3::from(x),
                inliers: rays.iter().map(|r| r.input_index).collect(),
                mean_error_px,
                angle_deg,
            });
        }
        rays.remove(worst);
    }
}

/// The input observation of each ray, in ray order.
fn observations_of<'o, 'a>(
    rays: &'o [Ray],
    observations: &'o [Observation<'a>],
) -> impl Iterator<Item = &'o Observation<'a>> + 'o {
    rays.iter().map(move |r| &observations[r.input_index])
}

/// Pixel distance between the observation and the projection of `x`; infinite when the point
/// is behind the camera or cannot be projected.
fn reprojection_error(ray: &Ray, obs: &Observation<'_>, x: &Vector3<f64>) -> f64 {
    let p_cam = ray.rotation * x + ray.translation;
    if p_cam.z <= 0.0 {
        return f64::INFINITY;
    }
    match camera::project(obs.camera.model, &obs.camera.params, &p_cam) {
        Some(px) if px.x.is_finite() && px.y.is_finite() => (px - ray.xy).norm(),
        _ => f64::INFINITY,
    }
}

/// Linear multi-view triangulation in a frame centred on the mean camera centre and scaled by
/// the mean centre distance; `None` when the system is degenerate.
fn dlt(rays: &[Ray]) -> Option<Vector3<f64>> {
    let n = rays.len() as f64;
    let origin = rays.iter().fold(Vector3::zeros(), |acc, r| acc + r.centre) / n;
    let spread = rays.iter().map(|r| (r.centre - origin).norm()).sum::<f64>() / n;
    let scale = if spread.is_finite() && spread > 1e-12 {
        spread
    } else {
        1.0
    };

    // x_cam = R (origin + scale·y) + t  ∝  R y + (R origin + t) / scale.
    let mut a = DMatrix::<f64>::zeros(2 * rays.len(), 4);
    for (k, r) in rays.iter().enumerate() {
        let t = (r.rotation * origin + r.translation) / scale;
        let p = |row: usize| -> [f64; 4] {
            [
                r.rotation[(row, 0)],
                r.rotation[(row, 1)],
                r.rotation[(row, 2)],
                t[row],
            ]
        };
        let (p1, p2, p3) = (p(0), p(1), p(2));
        for c in 0..4 {
            a[(2 * k, c)] = r.uv[0] * p3[c] - p1[c];
            a[(2 * k + 1, c)] = r.uv[1] * p3[c] - p2[c];
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t?;
    let (min_idx, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let h = v_t.row(min_idx);
    let w = h[3];
    let norm = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2] + w * w).sqrt();
    if !(norm.is_finite() && w.abs() > 1e-12 * norm) {
        return None;
    }
    let y = Vector3::new(h[0] / w, h[1] / w, h[2] / w);
    let x = origin + y * scale;
    x.iter().all(|c| c.is_finite()).then_some(x)
}

/// Largest angle (degrees) between two viewing rays through `x`.
fn max_ray_angle_deg(rays: &[Ray], x: &Vector3<f64>) -> f64 {
    let dirs: Vec<Vector3<f64>> = rays
        .iter()
        .filter_map(|r| {
            let d = r.centre - x;
            let len = d.norm();
            (len > 0.0).then(|| d / len)
        })
        .collect();
    let mut min_cos = 1.0_f64;
    for i in 0..dirs.len() {
        for j in (i + 1)..dirs.len() {
            min_cos = min_cos.min(dirs[i].dot(&dirs[j]));
        }
    }
    min_cos.clamp(-1.0, 1.0).acos().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sfm::camera::CameraModel;
    use nalgebra::{Rotation3, UnitQuaternion};

    fn cam() -> Camera {
        Camera {
            id: 1,
            model: CameraModel::Pinhole,
            width: 640,
            height: 480,
            params: vec![500.0, 500.0, 320.0, 240.0],
        }
    }

    /// An image at `centre` looking at the origin-ish along +z rotated by `yaw`.
    fn image(id: u32, centre: Vector3<f64>, yaw: f64) -> Image {
        let r = Rotation3::from_euler_angles(0.0, yaw, 0.0);
        let q = UnitQuaternion::from_rotation_matrix(&r);
        Image {
            id,
            rotation: q,
            translation: -(r * centre),
            camera_id: 1,
            name: format!("{id}"),
            keypoints: Vec::new(),
        }
    }

    fn observe(c: &Camera, im: &Image, x: &Point3<f64>) -> Point2<f64> {
        camera::project(c.model, &c.params, &im.to_camera(x)).expect("in front")
    }

    #[test]
    fn recovers_noiseless_point_far_from_origin() {
        let c = cam();
        let offset = Vector3::new(1000.0, -500.0, 200.0);
        let ims: Vec<Image> = (0..4)
            .map(|i| {
                image(
                    i,
                    offset + Vector3::new(i as f64 * 0.5, 0.1 * i as f64, 0.0),
                    0.02,
                )
            })
            .collect();
        let x = Point3::from(offset + Vector3::new(0.7, -0.3, 10.0));
        let obs: Vec<Observation> = ims
            .iter()
            .map(|im| Observation {
                camera: &c,
                image: im,
                xy: observe(&c, im, &x),
            })
            .collect();
        let t = triangulate(&obs, &TriangulationOptions::default()).expect("triangulates");
        assert!((t.xyz - x).norm() < 1e-6, "error {}", (t.xyz - x).norm());
        assert_eq!(t.inliers, vec![0, 1, 2, 3]);
        assert!(t.mean_error_px < 1e-6);
    }

    #[test]
    fn drops_outlier_observation_and_rejects_small_angles() {
        let c = cam();
        let ims: Vec<Image> = (0..4)
            .map(|i| image(i, Vector3::new(i as f64, 0.0, 0.0), 0.0))
            .collect();
        let x = Point3::new(1.5, 0.2, 8.0);
        let mut obs: Vec<Observation> = ims
            .iter()
            .map(|im| Observation {
                camera: &c,
                image: im,
                xy: observe(&c, im, &x),
            })
            .collect();
        obs[2].xy += nalgebra::Vector2::new(40.0, -25.0);
        let t = triangulate(&obs, &TriangulationOptions::default()).expect("triangulates");
        assert_eq!(t.inliers, vec![0, 1, 3]);
        assert!((t.xyz - x).norm() < 1e-6);

        // Two cameras 1 cm apart looking at a point 10 m away: ~0.06°, below 1.5°.
        let close = [
            image(0, Vector3::zeros(), 0.0),
            image(1, Vector3::new(0.01, 0.0, 0.0), 0.0),
        ];
        let far = Point3::new(0.0, 0.0, 10.0);
        let obs: Vec<Observation> = close
            .iter()
            .map(|im| Observation {
                camera: &c,
                image: im,
                xy: observe(&c, im, &far),
            })
            .collect();
        assert_eq!(
            triangulate(&obs, &TriangulationOptions::default()),
            Err(TriangulationFailure::SmallAngle)
        );
        assert_eq!(
            triangulate(&obs[..1], &TriangulationOptions::default()),
            Err(TriangulationFailure::TooFewObservations { needed: 2 })
        );
    }

    #[test]
    fn rejects_point_behind_cameras() {
        let c = cam();
        let ims: Vec<Image> = (0..3)
            .map(|i| image(i, Vector3::new(i as f64, 0.0, 0.0), 0.0))
            .collect();
        // Pixels consistent with a point behind all cameras: every solution has negative depth.
        let behind = Point3::new(1.0, 0.0, -6.0);
        let obs: Vec<Observation> = ims
            .iter()
            .map(|im| {
                let p = im.to_camera(&behind);
                let xy = Point2::new(500.0 * p.x / p.z + 320.0, 500.0 * p.y / p.z + 240.0);
                Observation {
                    camera: &c,
                    image: im,
                    xy,
                }
            })
            .collect();
        assert!(matches!(
            triangulate(&obs, &TriangulationOptions::default()),
            Err(TriangulationFailure::TooFewObservations { .. })
        ));
    }
}
