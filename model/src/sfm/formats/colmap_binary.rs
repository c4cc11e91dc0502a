//! COLMAP's binary model files (layouts in [`super::colmap`]).

use std::collections::BTreeMap;

use nalgebra::{Point2, Point3, Vector3};

use super::colmap::{rotation_from_wxyz, wxyz, INVALID_POINT3D_ID};
use super::cursor::Cursor;
use super::FormatError;
use crate::sfm::camera::CameraModel;
use crate::sfm::{Camera, CameraId, Image, ImageId, Keypoint, Point3D, Point3DId, TrackElement};

/// Smallest possible records, to bound header counts by the bytes present.
const MIN_CAMERA_BYTES: usize = 4 + 4 + 8 + 8;
const MIN_IMAGE_BYTES: usize = 4 + 7 * 8 + 4 + 2 + 8;
const KEYPOINT_BYTES: usize = 8 + 8 + 8;
const MIN_POINT_BYTES: usize = 8 + 3 * 8 + 3 + 8 + 8;
const TRACK_ELEMENT_BYTES: usize = 4 + 4;

pub(crate) fn read_cameras(
    file: &str,
    data: &[u8],
) -> Result<BTreeMap<CameraId, Camera>, FormatError> {
    let mut c = Cursor::new(file, data);
    let n = c.count("number of cameras", MIN_CAMERA_BYTES)?;
    let mut cameras = BTreeMap::new();
    for _ in 0..n {
        let at = c.pos();
        let id = c.u32("camera id")?;
        let model_at = c.pos();
        let model_id = c.i32("camera model id")?;
        let model = CameraModel::from_id(model_id).ok_or_else(|| {
            c.error_at(
                model_at,
                format!("camera {id}: unknown camera model id {model_id}"),
            )
        })?;
        let width = c.u64("camera width")?;
        let height = c.u64("camera height")?;
        let params = (0..model.num_params())
            .map(|_| c.finite_f64("camera parameter"))
            .collect::<Result<Vec<_>, _>>()?;
        if cameras
            .insert(
                id,
                Camera {
                    id,
                    model,
                    width,
                    height,
                    params,
                },
            )
            .is_some()
        {
            return Err(c.error_at(at, format!("camera id {id} appears twice")));
        }
    }
    c.finish("camera")?;
    Ok(cameras)
}

pub(crate) fn read_images(
    file: &str,
    data: &[u8],
) -> Result<BTreeMap<ImageId, Image>, FormatError> {
    let mut c = Cursor::new(file, data);
    let n = c.count("number of images", MIN_IMAGE_BYTES)?;
    let mut images = BTreeMap::new();
    for _ in 0..n {
        let at = c.pos();
        let id = c.u32("image id")?;
        let q_at = c.pos();
        let mut q = [0.0; 4];
        for v in &mut q {
            *v = c.finite_f64("rotation quaternion")?;
        }
        let rotation =
            rotation_from_wxyz(q).map_err(|p| c.error_at(q_at, format!("image {id}: {p}")))?;
        let translation = Vector3::new(
            c.finite_f64("translation")?,
            c.finite_f64("translation")?,
            c.finite_f64("translation")?,
        );
        let camera_id = c.u32("camera id")?;
        let name_at = c.pos();
        let name = c.c_string("image name")?;
        if name.is_empty() {
            return Err(c.error_at(name_at, format!("image {id}: empty name")));
        }
        let n_kp = c.count("number of keypoints", KEYPOINT_BYTES)?;
        let mut keypoints = Vec::with_capacity(n_kp);
        for _ in 0..n_kp {
            let x = c.finite_f64("keypoint x")?;
            let y = c.finite_f64("keypoint y")?;
            let p = c.u64("keypoint point id")?;
            let point3d_id = (p != INVALID_POINT3D_ID).then_some(p);
            keypoints.push(Keypoint {
                xy: Point2::new(x, y),
                point3d_id,
            });
        }
        let image = Image {
            id,
            rotation,
            translation,
            camera_id,
            name,
            keypoints,
        };
        if images.insert(id, image).is_some() {
            return Err(c.error_at(at, format!("image id {id} appears twice")));
        }
    }
    c.finish("image")?;
    Ok(images)
}

pub(crate) fn read_points(
    file: &str,
    data: &[u8],
) -> Result<BTreeMap<Point3DId, Point3D>, FormatError> {
    let mut c = Cursor::new(file, data);
    let n = c.count("number of points", MIN_POINT_BYTES)?;
    let mut points = BTreeMap::new();
    for _ in 0..n {
        let at = c.pos();
        let id = c.u64("point id")?;
        if id == INVALID_POINT3D_ID {
            return Err(c.error_at(at, "point id 2^64-1 is COLMAP's 'no point' marker"));
        }
        let xyz = Point3::new(
            c.finite_f64("point position")?,
            c.finite_f64("point position")?,
            c.finite_f64("point position")?,
        );
        let rgb = [c.u8("colour")?, c.u8("colour")?, c.u8("colour")?];
        let error = c.f64("reprojection error")?;
        let n_track = c.count("track length", TRACK_ELEMENT_BYTES)?;
        let mut track = Vec::with_capacity(n_track);
        for _ in 0..n_track {
            let image_id = c.u32("track image id")?;
            let keypoint_index = c.u32("track keypoint index")?;
            track.push(TrackElement {
                image_id,
                keypoint_index,
            });
        }
        if points
            .insert(
                id,
                Point3D {
                    id,
                    xyz,
                    rgb,
                    error,
                    track,
                },
            )
            .is_some()
        {
            return Err(c.error_at(at, format!("point id {id} appears twice")));
        }
    }
    c.finish("point")?;
    Ok(points)
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_u64(out: &mut Vec<u8>, v: u64) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_f64(out: &mut Vec<u8>, v: f64) {
    out.extend_from_slice(&v.to_le_bytes());
}

/// Encodes cameras (already checked writable).
pub(crate) fn write_cameras(cameras: &BTreeMap<CameraId, Camera>) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 + cameras.len() * (MIN_CAMERA_BYTES + 12 * 8));
    put_u64(&mut out, cameras.len() as u64);
    for cam in cameras.values() {
        put_u32(&mut out, cam.id);
        out.extend_from_slice(&cam.model.id().to_le_bytes());
        put_u64(&mut out, cam.width);
        put_u64(&mut out, cam.height);
        for &p in &cam.params {
            put_f64(&mut out, p);
        }
    }
    out
}

/// Encodes images (already checked writable).
pub(crate) fn write_images(images: &BTreeMap<ImageId, Image>) -> Vec<u8> {
    let kps: usize = images.values().map(|im| im.keypoints.len()).sum();
    let mut out =
        Vec::with_capacity(8 + images.len() * (MIN_IMAGE_BYTES + 32) + kps * KEYPOINT_BYTES);
    put_u64(&mut out, images.len() as u64);
    for im in images.values() {
        put_u32(&mut out, im.id);
        for v in wxyz(&im.rotation) {
            put_f64(&mut out, v);
        }
        for &v in im.translation.iter() {
            put_f64(&mut out, v);
        }
        put_u32(&mut out, im.camera_id);
        out.extend_from_slice(im.name.as_bytes());
        out.push(0);
        put_u64(&mut out, im.keypoints.len() as u64);
        for kp in &im.keypoints {
            put_f64(&mut out, kp.xy.x);
            put_f64(&mut out, kp.xy.y);
            put_u64(&mut out, kp.point3d_id.unwrap_or(INVALID_POINT3D_ID));
        }
    }
    out
}

/// Encodes points (already checked writable).
pub(crate) fn write_points(points: &BTreeMap<Point3DId, Point3D>) -> Vec<u8> {
    let obs: usize = points.values().map(|p| p.track.len()).sum();
    let mut out =
        Vec::with_capacity(8 + points.len() * MIN_POINT_BYTES + obs * TRACK_ELEMENT_BYTES);
    put_u64(&mut out, points.len() as u64);
    for p in points.values() {
        put_u64(&mut out, p.id);
        for &v in p.xyz.iter() {
            put_f64(&mut out, v);
        }
        out.extend_from_slice(&p.rgb);
        put_f64(&mut out, p.error);
        put_u64(&mut out, p.track.len() as u64);
        for t in &p.track {
            put_u32(&mut out, t.image_id);
            put_u32(&mut out, t.keypoint_index);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera_record(id: u32, model: i32, params: &[f64]) -> Vec<u8> {
        let mut out = Vec::new();
        put_u32(&mut out, id);
        out.extend_from_slice(&model.to_le_bytes());
        put_u64(&mut out, 640);
        put_u64(&mut out, 480);
        for &p in params {
            put_f64(&mut out, p);
        }
        out
    }

    #[test]
    fn reads_cameras_and_locates_errors() {
        let mut data = Vec::new();
        put_u64(&mut data, 2);
        data.extend(camera_record(5, 0, &[500.0, 320.0, 240.0]));
        data.extend(camera_record(9, 1, &[500.0, 501.0, 320.0, 240.0]));
        let cams = read_cameras("cameras.bin", &data).expect("valid");
        assert_eq!(cams.len(), 2);
        assert_eq!(cams[&9].model, CameraModel::Pinhole);
        assert_eq!(cams[&9].params, [500.0, 501.0, 320.0, 240.0]);

        let mut bad_model = data.clone();
        bad_model[8 + 4..8 + 8].copy_from_slice(&99i32.to_le_bytes());
        let err = read_cameras("cameras.bin", &bad_model).expect_err("bad model");
        assert!(
            matches!(err, FormatError::Binary { offset: 12, .. }),
            "{err}"
        );
        assert!(
            err.to_string().contains("unknown camera model id 99"),
            "{err}"
        );

        let mut dup = Vec::new();
        put_u64(&mut dup, 2);
        dup.extend(camera_record(5, 0, &[500.0, 320.0, 240.0]));
        dup.extend(camera_record(5, 0, &[500.0, 320.0, 240.0]));
        let err = read_cameras("cameras.bin", &dup).expect_err("duplicate");
        assert!(err.to_string().contains("appears twice"), "{err}");

        let mut nan = data.clone();
        let at = 8 + MIN_CAMERA_BYTES;
        nan[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        let err = read_cameras("cameras.bin", &nan).expect_err("nan");
        assert!(
            matches!(err, FormatError::Binary { offset, .. } if offset == at as u64),
            "{err}"
        );

        let mut extra = data.clone();
        extra.push(0);
        assert!(read_cameras("cameras.bin", &extra).is_err());
    }

    #[test]
    fn minus_one_point_id_is_none() {
        let mut data = Vec::new();
        put_u64(&mut data, 1);
        put_u32(&mut data, 1);
        for v in [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0] {
            put_f64(&mut data, v);
        }
        put_u32(&mut data, 1);
        data.extend_from_slice(b"a b.jpg\0");
        put_u64(&mut data, 2);
        for (x, id) in [(1.0, -1i64), (2.0, 7)] {
            put_f64(&mut data, x);
            put_f64(&mut data, x);
            data.extend_from_slice(&id.to_le_bytes());
        }
        let images = read_images("images.bin", &data).expect("valid");
        let im = &images[&1];
        assert_eq!(im.name, "a b.jpg");
        assert_eq!(im.keypoints[0].point3d_id, None);
        assert_eq!(im.keypoints[1].point3d_id, Some(7));
    }

    #[test]
    fn hostile_counts_fail_fast() {
        let mut data = Vec::new();
        put_u64(&mut data, 1);
        put_u64(&mut data, 3);
        for v in [1.0, 2.0, 3.0] {
            put_f64(&mut data, v);
        }
        data.extend_from_slice(&[1, 2, 3]);
        put_f64(&mut data, 0.5);
        put_u64(&mut data, 1 << 60);
        let err = read_points("points3D.bin", &data).expect_err("huge track");
        assert!(
            matches!(err, FormatError::Binary { offset: 51, .. }),
            "{err}"
        );
        let err = read_images("images.bin", &u64::MAX.to_le_bytes()).expect_err("huge");
        assert!(err.to_string().contains("number of images"), "{err}");
    }
}
