//! A COLMAP model of what a stored map still holds: its points and the centres of the cameras
//! that saw them. Everything else of the uploaded model was never stored (privacy), so it is
//! not in the export:
//!
//! - **intrinsics**: one placeholder camera, `SIMPLE_PINHOLE` 1000×1000 px with f = 500 px
//!   (a 90° field of view), shared by every image;
//! - **orientations**: each image's camera centre is the stored one; its rotation is an
//!   estimate: the optical axis points at the centroid of the points it observed (the image's
//!   up vector is arbitrary);
//! - **observations**: each point keeps one track element, the camera that saw it (the stored
//!   viewpoint), at its projection through the placeholder camera; the other images of its
//!   track, keypoints without a 3D point, descriptors and image names are gone (images are
//!   named `viewpoint_<n>`);
//! - **colours and errors**: points are grey (128, 128, 128) with an unknown error (-1).
//!
//! Points whose viewpoint is unknown (stored as the point itself) have an empty track.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Point2, Point3, Rotation3, UnitQuaternion, Vector3};

use crate::geometry::cloud::PointCloud;
use crate::sfm::camera::CameraModel;
use crate::sfm::{Camera, Image, Keypoint, Point3D, Reconstruction, TrackElement};

/// Width and height (pixels) and focal length of the placeholder camera.
pub const PLACEHOLDER_SIZE: u64 = 1000;
pub const PLACEHOLDER_FOCAL: f64 = 500.0;

/// The COLMAP model of `cloud` (see the module docs), in the cloud's frame: point ids are
/// the point indices + 1, image ids the viewpoints' order of first appearance + 1.
pub fn geometry_model(cloud: &PointCloud) -> Reconstruction {
    let _span = tracing::debug_span!("geometry_model", points = cloud.len()).entered();
    // Distinct known viewpoints in order of first appearance, with their points.
    let mut index: BTreeMap<[u64; 3], usize> = BTreeMap::new();
    let mut centres: Vec<Point3<f64>> = Vec::new();
    let mut seen_by: Vec<Vec<usize>> = Vec::new();
    let mut image_of: Vec<Option<usize>> = vec![None; cloud.len()];
    for (i, (p, v)) in cloud.points().iter().zip(cloud.viewpoints()).enumerate() {
        if p == v {
            continue;
        }
        let key = [v.x.to_bits(), v.y.to_bits(), v.z.to_bits()];
        let k = *index.entry(key).or_insert_with(|| {
            centres.push(*v);
            seen_by.push(Vec::new());
            centres.len() - 1
        });
        seen_by[k].push(i);
        image_of[i] = Some(k);
    }
    let half = PLACEHOLDER_SIZE as f64 / 2.0;
    let camera = Camera {
        id: 1,
        model: CameraModel::SimplePinhole,
        width: PLACEHOLDER_SIZE,
        height: PLACEHOLDER_SIZE,
        params: vec![PLACEHOLDER_FOCAL, half, half],
    };
    let mut images = BTreeMap::new();
    let mut keypoint_of = vec![0u32; cloud.len()];
    for (k, (centre, points)) in centres.iter().zip(&seen_by).enumerate() {
        let mean = points
            .iter()
            .fold(Vector3::zeros(), |acc, &i| acc + cloud.points()[i].coords)
            / points.len().max(1) as f64;
        let rotation = looking_at(centre, &Point3::from(mean));
        let translation = -(rotation * centre.coords);
        let keypoints = points
            .iter()
            .enumerate()
            .map(|(j, &i)| {
                keypoint_of[i] = j as u32;
                let c = rotation * cloud.points()[i].coords + translation;
                let z = if c.z.abs() > 1e-12 { c.z } else { 1e-12 };
                Keypoint {
                    xy: Point2::new(
                        PLACEHOLDER_FOCAL * c.x / z + half,
                        PLACEHOLDER_FOCAL * c.y / z + half,
                    ),
                    point3d_id: Some(i as u64 + 1),
                }
            })
            .collect();
        let id = k as u32 + 1;
        images.insert(
            id,
            Image {
                id,
                rotation,
                translation,
                camera_id: 1,
                name: format!("viewpoint_{id:06}"),
                keypoints,
            },
        );
    }
    let points = cloud
        .points()
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let id = i as u64 + 1;
            let track = image_of[i]
                .map(|k| TrackElement {
                    image_id: k as u32 + 1,
                    keypoint_index: keypoint_of[i],
                })
                .into_iter()
                .collect();
            (
                id,
                Point3D {
                    id,
                    xyz: *p,
                    rgb: [128, 128, 128],
                    error: -1.0,
                    track,
                },
            )
        })
        .collect();
    Reconstruction {
        cameras: BTreeMap::from([(1, camera)]),
        images,
        points,
    }
}

/// `cam_from_world` rotation of a camera at `centre` whose optical axis (+z) points at
/// `target` (+z of the world when they coincide); +x is perpendicular to the world axis least
/// parallel to the optical axis.
fn looking_at(centre: &Point3<f64>, target: &Point3<f64>) -> UnitQuaternion<f64> {
    let z = (target - centre)
        .try_normalize(1e-12)
        .unwrap_or_else(Vector3::z);
    let hint = [Vector3::x(), Vector3::y(), Vector3::z()]
        .into_iter()
        .min_by(|a, b| a.dot(&z).abs().total_cmp(&b.dot(&z).abs()))
        .unwrap_or_else(Vector3::y);
    let x = hint.cross(&z).normalize();
    let y = z.cross(&x);
    let rows = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_sit_at_the_viewpoints_and_look_at_their_points() {
        let points = vec![
            Point3::new(0.0, 0.0, 5.0),
            Point3::new(1.0, 0.0, 5.0),
            Point3::new(3.0, 3.0, 3.0),
            Point3::new(9.0, 9.0, 9.0),
        ];
        let a = Point3::new(0.5, 0.0, 0.0);
        let b = Point3::new(3.0, 3.0, -4.0);
        // The last point's viewpoint is unknown (itself).
        let viewpoints = vec![a, a, b, Point3::new(9.0, 9.0, 9.0)];
        let cloud = PointCloud::new(points.clone(), viewpoints, None).expect("cloud");
        let rec = geometry_model(&cloud);
        assert_eq!(rec.cameras.len(), 1);
        assert_eq!(rec.images.len(), 2);
        assert_eq!(rec.points.len(), 4);
        let ia = &rec.images[&1];
        assert!((ia.centre() - a).norm() < 1e-12);
        assert!((rec.images[&2].centre() - b).norm() < 1e-12);
        // The mean of a's points is straight ahead: it projects to the principal point.
        let ahead = ia.to_camera(&Point3::new(0.5, 0.0, 5.0));
        assert!(ahead.x.abs() < 1e-9 && ahead.y.abs() < 1e-9 && ahead.z > 0.0);
        // Tracks point at keypoints that point back.
        for (id, p) in &rec.points {
            assert_eq!(p.xyz, points[*id as usize - 1]);
            for t in &p.track {
                let kp = &rec.images[&t.image_id].keypoints[t.keypoint_index as usize];
                assert_eq!(kp.point3d_id, Some(*id));
            }
        }
        assert!(rec.points[&4].track.is_empty());
        assert_eq!(rec.points[&1].track.len(), 1);
        // Keypoints are the projections: the first point of a is 0.5 off the axis at depth 5,
        // f · 0.5 / 5 = 50 px from the principal point.
        let kp = ia.keypoints[0].xy;
        assert!(
            ((kp - Point2::new(500.0, 500.0)).norm() - 50.0).abs() < 1e-9,
            "{kp}"
        );
        // And the model is one COLMAP can hold.
        crate::sfm::formats::colmap::to_binary_bytes(&rec).expect("binary");
    }
}
