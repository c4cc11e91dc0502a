//! COLMAP's text model files (layouts in [`super::colmap`]).

use std::collections::BTreeMap;

use nalgebra::{Point2, Point3, Vector3};

use super::colmap::{rotation_from_wxyz, wxyz, INVALID_POINT3D_ID};
use super::text::{
    clip, is_blank_or_comment, numbered_lines, push, push_f64, split_fields, LineFields,
};
use super::FormatError;
use crate::sfm::camera::CameraModel;
use crate::sfm::{Camera, CameraId, Image, ImageId, Keypoint, Point3D, Point3DId, TrackElement};

/// A data line trimmed as COLMAP trims it (ASCII whitespace at both ends).
fn trim(line: &str) -> &str {
    line.trim_matches(|c: char| c.is_ascii_whitespace())
}

pub(crate) fn read_cameras(
    file: &str,
    text: &str,
) -> Result<BTreeMap<CameraId, Camera>, FormatError> {
    let mut cameras = BTreeMap::new();
    for (line_no, line) in numbered_lines(text) {
        if is_blank_or_comment(line) {
            continue;
        }
        let at = LineFields {
            file,
            line: line_no,
        };
        let mut tok = trim(line).split_ascii_whitespace();
        let id: CameraId = at.parse(tok.next(), "camera id")?;
        let model_name = tok.next().ok_or_else(|| at.error("missing camera model"))?;
        let model = CameraModel::from_name(model_name)
            .ok_or_else(|| at.error(format!("unknown camera model '{}'", clip(model_name))))?;
        let width: u64 = at.parse(tok.next(), "camera width")?;
        let height: u64 = at.parse(tok.next(), "camera height")?;
        let mut params = Vec::with_capacity(model.num_params());
        for t in tok {
            if params.len() == model.num_params() {
                return Err(at.error(format!(
                    "camera {id}: model {model} takes {} parameters, found more",
                    model.num_params()
                )));
            }
            params.push(at.finite(Some(t), "camera parameter")?);
        }
        if params.len() != model.num_params() {
            return Err(at.error(format!(
                "camera {id}: model {model} takes {} parameters, found {}",
                model.num_params(),
                params.len()
            )));
        }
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
            return Err(at.error(format!("camera id {id} appears twice")));
        }
    }
    Ok(cameras)
}

pub(crate) fn read_images(file: &str, text: &str) -> Result<BTreeMap<ImageId, Image>, FormatError> {
    let mut images = BTreeMap::new();
    let mut lines = numbered_lines(text);
    while let Some((line_no, line)) = lines.next() {
        if is_blank_or_comment(line) {
            continue;
        }
        let at = LineFields {
            file,
            line: line_no,
        };
        let Some((f, name)) = split_fields(trim(line), 9) else {
            return Err(at.error(
                "image line needs IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME".to_string(),
            ));
        };
        let id: ImageId = at.parse(Some(f[0]), "image id")?;
        let mut q = [0.0; 4];
        for (v, t) in q.iter_mut().zip(&f[1..5]) {
            *v = at.finite(Some(t), "rotation quaternion")?;
        }
        let rotation = rotation_from_wxyz(q).map_err(|p| at.error(format!("image {id}: {p}")))?;
        let translation = Vector3::new(
            at.finite(Some(f[5]), "translation")?,
            at.finite(Some(f[6]), "translation")?,
            at.finite(Some(f[7]), "translation")?,
        );
        let camera_id: CameraId = at.parse(Some(f[8]), "camera id")?;
        if name.is_empty() {
            return Err(at.error(format!("image {id}: missing name")));
        }
        // The keypoint line always follows (empty for no keypoints); a file that ends right
        // after the pose line means no keypoints too.
        let keypoints = match lines.next() {
            Some((kp_line_no, kp_line)) => read_keypoints(
                &LineFields {
                    file,
                    line: kp_line_no,
                },
                trim(kp_line),
            )?,
            None => Vec::new(),
        };
        let image = Image {
            id,
            rotation,
            translation,
            camera_id,
            name: name.to_string(),
            keypoints,
        };
        if images.insert(id, image).is_some() {
            return Err(at.error(format!("image id {id} appears twice")));
        }
    }
    Ok(images)
}

fn read_keypoints(at: &LineFields<'_>, line: &str) -> Result<Vec<Keypoint>, FormatError> {
    let tokens: Vec<&str> = line.split_ascii_whitespace().collect();
    if !tokens.len().is_multiple_of(3) {
        return Err(at.error(format!(
            "keypoint line has {} values, not triples of X Y POINT3D_ID",
            tokens.len()
        )));
    }
    tokens
        .chunks_exact(3)
        .map(|t| {
            let x = at.finite(Some(t[0]), "keypoint x")?;
            let y = at.finite(Some(t[1]), "keypoint y")?;
            let point3d_id = match t[2] {
                "-1" => None,
                s => {
                    let id: u64 = at.parse(Some(s), "keypoint point id")?;
                    (id != INVALID_POINT3D_ID).then_some(id)
                }
            };
            Ok(Keypoint {
                xy: Point2::new(x, y),
                point3d_id,
            })
        })
        .collect()
}

pub(crate) fn read_points(
    file: &str,
    text: &str,
) -> Result<BTreeMap<Point3DId, Point3D>, FormatError> {
    let mut points = BTreeMap::new();
    for (line_no, line) in numbered_lines(text) {
        if is_blank_or_comment(line) {
            continue;
        }
        let at = LineFields {
            file,
            line: line_no,
        };
        let mut tok = trim(line).split_ascii_whitespace();
        let id: Point3DId = at.parse(tok.next(), "point id")?;
        if id == INVALID_POINT3D_ID {
            return Err(at.error("point id 2^64-1 is COLMAP's 'no point' marker"));
        }
        let xyz = Point3::new(
            at.finite(tok.next(), "point x")?,
            at.finite(tok.next(), "point y")?,
            at.finite(tok.next(), "point z")?,
        );
        let rgb = [
            at.parse(tok.next(), "colour red (0-255)")?,
            at.parse(tok.next(), "colour green (0-255)")?,
            at.parse(tok.next(), "colour blue (0-255)")?,
        ];
        let error: f64 = at.parse(tok.next(), "reprojection error")?;
        let rest: Vec<&str> = tok.collect();
        if !rest.len().is_multiple_of(2) {
            return Err(at.error(format!(
                "point {id}: track has {} values, not pairs of IMAGE_ID POINT2D_IDX",
                rest.len()
            )));
        }
        let track = rest
            .chunks_exact(2)
            .map(|t| {
                Ok(TrackElement {
                    image_id: at.parse(Some(t[0]), "track image id")?,
                    keypoint_index: at.parse(Some(t[1]), "track keypoint index")?,
                })
            })
            .collect::<Result<Vec<_>, FormatError>>()?;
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
            return Err(at.error(format!("point id {id} appears twice")));
        }
    }
    Ok(points)
}

fn mean(total: usize, count: usize) -> f64 {
    if count == 0 {
        0.0
    } else {
        total as f64 / count as f64
    }
}

/// Encodes cameras (already checked writable).
pub(crate) fn write_cameras(cameras: &BTreeMap<CameraId, Camera>) -> String {
    let mut out = String::with_capacity(160 + cameras.len() * 96);
    out.push_str("# Camera list with one line of data per camera:\n");
    out.push_str("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    out.push_str("# Number of cameras: ");
    push(&mut out, cameras.len());
    out.push('\n');
    for cam in cameras.values() {
        push(&mut out, cam.id);
        out.push(' ');
        out.push_str(cam.model.name());
        out.push(' ');
        push(&mut out, cam.width);
        out.push(' ');
        push(&mut out, cam.height);
        for &p in &cam.params {
            out.push(' ');
            push_f64(&mut out, p);
        }
        out.push('\n');
    }
    out
}

/// Encodes images (already checked writable).
pub(crate) fn write_images(images: &BTreeMap<ImageId, Image>) -> String {
    let keypoints: usize = images.values().map(|im| im.keypoints.len()).sum();
    let observations: usize = images
        .values()
        .map(|im| {
            im.keypoints
                .iter()
                .filter(|k| k.point3d_id.is_some())
                .count()
        })
        .sum();
    let mut out = String::with_capacity(256 + images.len() * 128 + keypoints * 40);
    out.push_str("# Image list with two lines of data per image:\n");
    out.push_str("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n");
    out.push_str("#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
    out.push_str("# Number of images: ");
    push(&mut out, images.len());
    out.push_str(", mean observations per image: ");
    push_f64(&mut out, mean(observations, images.len()));
    out.push('\n');
    for im in images.values() {
        push(&mut out, im.id);
        for v in wxyz(&im.rotation)
            .into_iter()
            .chain(im.translation.iter().copied())
        {
            out.push(' ');
            push_f64(&mut out, v);
        }
        out.push(' ');
        push(&mut out, im.camera_id);
        out.push(' ');
        out.push_str(&im.name);
        out.push('\n');
        for (i, kp) in im.keypoints.iter().enumerate() {
            if i > 0 {
                out.push(' ');
            }
            push_f64(&mut out, kp.xy.x);
            out.push(' ');
            push_f64(&mut out, kp.xy.y);
            out.push(' ');
            match kp.point3d_id {
                Some(id) => push(&mut out, id),
                None => out.push_str("-1"),
            }
        }
        out.push('\n');
    }
    out
}

/// Encodes points (already checked writable).
pub(crate) fn write_points(points: &BTreeMap<Point3DId, Point3D>) -> String {
    let observations: usize = points.values().map(|p| p.track.len()).sum();
    let mut out = String::with_capacity(256 + points.len() * 96 + observations * 12);
    out.push_str("# 3D point list with one line of data per point:\n");
    out.push_str("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
    out.push_str("# Number of points: ");
    push(&mut out, points.len());
    out.push_str(", mean track length: ");
    push_f64(&mut out, mean(observations, points.len()));
    out.push('\n');
    for p in points.values() {
        push(&mut out, p.id);
        for &v in p.xyz.iter() {
            out.push(' ');
            push_f64(&mut out, v);
        }
        for c in p.rgb {
            out.push(' ');
            push(&mut out, c);
        }
        out.push(' ');
        push_f64(&mut out, p.error);
        for t in &p.track {
            out.push(' ');
            push(&mut out, t.image_id);
            out.push(' ');
            push(&mut out, t.keypoint_index);
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Text in COLMAP's own style (its header comments, 6-digit floats), with CRLF lines and
    /// blank lines thrown in.
    const CAMERAS: &str = "# Camera list with one line of data per camera:\r\n\
        #   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\r\n\
        # Number of cameras: 3\r\n\
        1 SIMPLE_PINHOLE 3072 2304 2559.81 1536 1152\r\n\
        \r\n\
        2 PINHOLE 3072 2304 2560.56 2560.56 1536 1152\r\n\
        3 SIMPLE_RADIAL 3072 2304 2559.69 1536 1152 -0.0218531\r\n";

    const IMAGES: &str = "# Image list with two lines of data per image:\n\
        #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
        #   POINTS2D[] as (X, Y, POINT3D_ID)\n\
        # Number of images: 3, mean observations per image: 1\n\
        1 0.851773 0.0165051 0.503764 -0.142941 -0.737434 1.02973 3.74354 1 P1180141.JPG\n\
        2362.39 248.498 58396 1784.7 268.254 -1\n\
        2 0.851773 0.0165051 0.503764 -0.142941 -0.737434 1.02973 3.74354 2 holiday  photo 2.JPG  \n\
        \n\
        \n\
        5 1 0 0 0 0 0 0 3 last.jpg\n";

    const POINTS: &str = "# 3D point list with one line of data per point:\n\
        #   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n\
        58396 1.2 -0.5 7 255 128 0 0.25 1 0\n\
        10 0 0 0 1 2 3 -1\n";

    #[test]
    fn reads_colmap_style_text() {
        let cams = read_cameras("cameras.txt", CAMERAS).expect("cameras");
        assert_eq!(cams.len(), 3);
        assert_eq!(cams[&3].model, CameraModel::SimpleRadial);
        assert_eq!(cams[&3].params, [2559.69, 1536.0, 1152.0, -0.0218531]);

        let images = read_images("images.txt", IMAGES).expect("images");
        assert_eq!(images.len(), 3);
        assert_eq!(images[&1].keypoints.len(), 2);
        assert_eq!(images[&1].keypoints[0].point3d_id, Some(58396));
        assert_eq!(images[&1].keypoints[1].point3d_id, None);
        assert_eq!(images[&2].name, "holiday  photo 2.JPG");
        assert!(images[&2].keypoints.is_empty());
        // Not unit to 1e-9 (6-digit COLMAP output): normalised.
        assert!((images[&2].rotation.quaternion().norm() - 1.0).abs() < 1e-15);
        assert_eq!(images[&5].name, "last.jpg");
        assert!(images[&5].keypoints.is_empty());

        let points = read_points("points3D.txt", POINTS).expect("points");
        assert_eq!(
            points[&58396].track,
            [TrackElement {
                image_id: 1,
                keypoint_index: 0
            }]
        );
        assert!(points[&10].track.is_empty());
        assert_eq!(points[&10].error, -1.0);
    }

    #[test]
    fn errors_name_file_and_line() {
        let err = read_cameras("c.txt", "# c\n1 PINHOLE 10 10 1 2 3\n").expect_err("too few");
        assert!(matches!(err, FormatError::Text { line: 2, .. }), "{err}");
        assert!(err.to_string().starts_with("c.txt: line 2:"), "{err}");
        let err = read_cameras("c.txt", "1 PINHOLE 10 10 1 2 3 4 5\n").expect_err("too many");
        assert!(err.to_string().contains("found more"), "{err}");
        let err = read_cameras("c.txt", "1 WEIRD 10 10 1\n").expect_err("model");
        assert!(
            err.to_string().contains("unknown camera model 'WEIRD'"),
            "{err}"
        );

        let err = read_images("i.txt", "1 1 0 0 0 0 0 0 1 a.jpg\n1 2\n").expect_err("pairs");
        assert!(matches!(err, FormatError::Text { line: 2, .. }), "{err}");
        let err = read_images("i.txt", "1 1 0 0 0 0 0 0 1\n\n").expect_err("no name");
        assert!(matches!(err, FormatError::Text { line: 1, .. }), "{err}");
        let err = read_images("i.txt", "1 0 0 0 0 0 0 0 1 a\n\n").expect_err("zero rotation");
        assert!(err.to_string().contains("quaternion"), "{err}");
        let err = read_images("i.txt", "1 1 0 0 0 0 0 nan 1 a\n\n").expect_err("nan");
        assert!(err.to_string().contains("not finite"), "{err}");
        let err = read_images("i.txt", "1 1 0 0 0 0 0 0 1 a\n1 2 -2\n").expect_err("-2");
        assert!(err.to_string().contains("point id"), "{err}");
        let dup = "1 1 0 0 0 0 0 0 1 a\n\n1 1 0 0 0 0 0 0 1 b\n\n";
        let err = read_images("i.txt", dup).expect_err("dup");
        assert!(matches!(err, FormatError::Text { line: 3, .. }), "{err}");

        let err = read_points("p.txt", "1 0 0 0 1 2 3 0.5 1\n").expect_err("odd track");
        assert!(err.to_string().contains("pairs"), "{err}");
        let err = read_points("p.txt", "1 0 0 0 1 2 256 0.5\n").expect_err("rgb");
        assert!(err.to_string().contains("blue"), "{err}");
        let err = read_points("p.txt", "1 0 inf 0 1 2 3 0.5\n").expect_err("inf");
        assert!(err.to_string().contains("point y is not finite"), "{err}");
    }
}
