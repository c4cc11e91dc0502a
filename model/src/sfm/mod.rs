//! An SfM reconstruction as COLMAP models it: cameras (intrinsics), images (poses + 2D
//! keypoints) and 3D points (with tracks). Readers and writers live in [`crate::sfm::formats`]; camera
//! projection maths in [`crate::sfm::camera`].
//!
//! Frames: an image pose is COLMAP's `cam_from_world` (x_cam = R·x_world + t, R from the unit
//! quaternion `qvec` = (w, x, y, z)); the camera centre in the world frame is `-Rᵀ·t`.

pub mod camera;
pub mod export;
pub mod formats;

use std::collections::BTreeMap;

use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};

use crate::sfm::camera::CameraModel;

pub type CameraId = u32;
pub type ImageId = u32;
pub type Point3DId = u64;

/// Intrinsics of one camera. `params` follow COLMAP's order for the model.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub id: CameraId,
    pub model: CameraModel,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

/// A 2D keypoint of an image; `point3d_id` is the observed 3D point, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Pixel coordinates (COLMAP convention: the centre of the top-left pixel is (0.5, 0.5)).
    pub xy: Point2<f64>,
    pub point3d_id: Option<Point3DId>,
}

/// A registered image: pose, camera and keypoints.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub id: ImageId,
    /// Rotation of `cam_from_world`.
    pub rotation: UnitQuaternion<f64>,
    /// Translation of `cam_from_world`.
    pub translation: Vector3<f64>,
    pub camera_id: CameraId,
    /// File name; may contain spaces (never stored by the server).
    pub name: String,
    pub keypoints: Vec<Keypoint>,
}

impl Image {
    /// Camera centre in world coordinates.
    pub fn centre(&self) -> Point3<f64> {
        Point3::from(-(self.rotation.inverse() * self.translation))
    }

    /// A world point in this camera's frame.
    pub fn to_camera(&self, x_world: &Point3<f64>) -> Vector3<f64> {
        self.rotation * x_world.coords + self.translation
    }
}

/// One observation of a 3D point: image and index into that image's keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrackElement {
    pub image_id: ImageId,
    pub keypoint_index: u32,
}

/// A triangulated 3D point (world frame).
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    pub id: Point3DId,
    pub xyz: Point3<f64>,
    pub rgb: [u8; 3],
    /// Mean reprojection error in pixels (COLMAP's `error`); -1 when unknown.
    pub error: f64,
    pub track: Vec<TrackElement>,
}

/// A whole reconstruction. Ids are sparse; maps are ordered by id so writers are deterministic.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reconstruction {
    pub cameras: BTreeMap<CameraId, Camera>,
    pub images: BTreeMap<ImageId, Image>,
    pub points: BTreeMap<Point3DId, Point3D>,
}

impl Reconstruction {
    /// The descriptor-free geometry of the map: every 3D point with, as its viewpoint, the
    /// centre of the first image in its track that exists in the reconstruction (a point whose
    /// track names no known image gets itself as viewpoint, i.e. "unknown").
    pub fn to_cloud(
        &self,
    ) -> Result<crate::geometry::cloud::PointCloud, crate::geometry::cloud::CloudError> {
        let mut points = Vec::with_capacity(self.points.len());
        let mut viewpoints = Vec::with_capacity(self.points.len());
        for p in self.points.values() {
            let vp = p
                .track
                .iter()
                .find_map(|t| self.images.get(&t.image_id))
                .map(|im| im.centre())
                .unwrap_or(p.xyz);
            points.push(p.xyz);
            viewpoints.push(vp);
        }
        crate::geometry::cloud::PointCloud::new(points, viewpoints, None)
    }
}
