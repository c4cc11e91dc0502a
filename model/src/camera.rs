//! COLMAP camera models: parameter counts, projection and unprojection.
//!
//! Pixel convention as COLMAP: the centre of the top-left pixel is (0.5, 0.5). Normalised image
//! coordinates are (x/z, y/z) of a point in the camera frame (z forward).

use nalgebra::{Point2, Vector3};

/// Every camera model COLMAP writes, with its numeric id as stored in `cameras.bin`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CameraModel {
    SimplePinhole,
    Pinhole,
    SimpleRadial,
    Radial,
    Opencv,
    OpencvFisheye,
    FullOpencv,
    Fov,
    SimpleRadialFisheye,
    RadialFisheye,
    ThinPrismFisheye,
    RadTanThinPrismFisheye,
}

impl CameraModel {
    /// All models, in id order.
    pub const ALL: [CameraModel; 12] = [
        CameraModel::SimplePinhole,
        CameraModel::Pinhole,
        CameraModel::SimpleRadial,
        CameraModel::Radial,
        CameraModel::Opencv,
        CameraModel::OpencvFisheye,
        CameraModel::FullOpencv,
        CameraModel::Fov,
        CameraModel::SimpleRadialFisheye,
        CameraModel::RadialFisheye,
        CameraModel::ThinPrismFisheye,
        CameraModel::RadTanThinPrismFisheye,
    ];

    /// COLMAP's numeric model id.
    pub fn id(self) -> i32 {
        Self::ALL.iter().position(|m| *m == self).unwrap_or(0) as i32
    }

    pub fn from_id(id: i32) -> Option<Self> {
        usize::try_from(id).ok().and_then(|i| Self::ALL.get(i).copied())
    }

    /// COLMAP's model name (as in `cameras.txt`).
    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::Opencv => "OPENCV",
            CameraModel::OpencvFisheye => "OPENCV_FISHEYE",
            CameraModel::FullOpencv => "FULL_OPENCV",
            CameraModel::Fov => "FOV",
            CameraModel::SimpleRadialFisheye => "SIMPLE_RADIAL_FISHEYE",
            CameraModel::RadialFisheye => "RADIAL_FISHEYE",
            CameraModel::ThinPrismFisheye => "THIN_PRISM_FISHEYE",
            CameraModel::RadTanThinPrismFisheye => "RAD_TAN_THIN_PRISM_FISHEYE",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|m| m.name() == name)
    }

    /// Number of intrinsic parameters COLMAP stores for the model.
    pub fn num_params(self) -> usize {
        match self {
            CameraModel::SimplePinhole => 3,
            CameraModel::Pinhole => 4,
            CameraModel::SimpleRadial => 4,
            CameraModel::Radial => 5,
            CameraModel::Opencv => 8,
            CameraModel::OpencvFisheye => 8,
            CameraModel::FullOpencv => 12,
            CameraModel::Fov => 5,
            CameraModel::SimpleRadialFisheye => 4,
            CameraModel::RadialFisheye => 5,
            CameraModel::ThinPrismFisheye => 12,
            CameraModel::RadTanThinPrismFisheye => 16,
        }
    }
}

/// Projects a point in the camera frame to pixels; `None` behind the camera or when the model
/// cannot project it. `params` in COLMAP order; length must equal `model.num_params()`.
pub fn project(model: CameraModel, params: &[f64], p_cam: &Vector3<f64>) -> Option<Point2<f64>> {
    if p_cam.z <= 0.0 || params.len() != model.num_params() {
        return None;
    }
    let (fx, fy, cx, cy) = focal_and_centre(model, params);
    let (u, v) = (p_cam.x / p_cam.z, p_cam.y / p_cam.z);
    // Distortion models are completed in the formats work; pinhole behaviour for now.
    Some(Point2::new(fx * u + cx, fy * v + cy))
}

/// Unprojects a pixel to normalised image coordinates (a ray `(x, y, 1)` in the camera frame).
pub fn unproject(model: CameraModel, params: &[f64], px: &Point2<f64>) -> Option<Vector3<f64>> {
    if params.len() != model.num_params() {
        return None;
    }
    let (fx, fy, cx, cy) = focal_and_centre(model, params);
    Some(Vector3::new((px.x - cx) / fx, (px.y - cy) / fy, 1.0))
}

fn focal_and_centre(model: CameraModel, p: &[f64]) -> (f64, f64, f64, f64) {
    match model {
        CameraModel::SimplePinhole
        | CameraModel::SimpleRadial
        | CameraModel::Radial
        | CameraModel::SimpleRadialFisheye
        | CameraModel::RadialFisheye => (p[0], p[0], p[1], p[2]),
        _ => (p[0], p[1], p[2], p[3]),
    }
}
