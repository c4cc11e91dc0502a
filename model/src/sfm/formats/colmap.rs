//! COLMAP sparse models: `cameras`, `images` and `points3D`, binary (`.bin`) or text (`.txt`),
//! read into and written from [`Reconstruction`].
//!
//! Layouts follow COLMAP's documented formats (little-endian binary):
//!
//! * `cameras.bin`: u64 count, then per camera u32 id, i32 model id, u64 width, u64 height,
//!   f64 × `num_params` parameters.
//! * `images.bin`: u64 count, then per image u32 id, f64 qw qx qy qz, f64 tx ty tz (the
//!   `cam_from_world` pose), u32 camera id, NUL-terminated name, u64 keypoint count, then per
//!   keypoint f64 x, f64 y (pixels) and an i64 point id (-1 = none).
//! * `points3D.bin`: u64 count, then per point u64 id, f64 x y z, u8 r g b, f64 error, u64
//!   track length, then per observation u32 image id, u32 keypoint index.
//! * The text files hold the same fields, whitespace-separated, one camera or point per line
//!   and two lines per image (pose line ending in the name, which is the rest of the line and
//!   may contain spaces; then the keypoint line, possibly empty). `#` lines are comments.
//!
//! Ids may be sparse; writers emit records in id order so output is deterministic. The text
//! writer prints every float with the shortest digits that parse back to the same value, so
//! text → binary → text reproduces the text byte for byte.
//!
//! Newer COLMAP also writes `rigs` and `frames` files; they are not needed for the geometry and
//! are ignored. Readers do not cross-check references (a keypoint naming a missing point, a
//! track naming a missing image); [`Reconstruction::to_cloud`] tolerates such gaps.
//!
//! Readers check per record: known camera model and exact parameter count, finite parameters,
//! pose, keypoint and point coordinates (the per-point `error` may be any value), a non-zero
//! rotation quaternion (normalised on read unless already unit to 1e-9, in which case it is
//! kept bit-exact), non-empty image names, unique ids, and point id ≠ 2⁶⁴−1 (COLMAP's
//! "invalid" marker).

use std::path::Path;

use nalgebra::{Quaternion, UnitQuaternion};

use super::{colmap_binary, colmap_text, read_file, write_file, FormatError};
use crate::sfm::Reconstruction;

pub const CAMERAS_BIN: &str = "cameras.bin";
pub const IMAGES_BIN: &str = "images.bin";
pub const POINTS3D_BIN: &str = "points3D.bin";
pub const CAMERAS_TXT: &str = "cameras.txt";
pub const IMAGES_TXT: &str = "images.txt";
pub const POINTS3D_TXT: &str = "points3D.txt";

/// Which encoding a model directory holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelEncoding {
    Binary,
    Text,
}

/// The three files of a binary model, in memory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelBytes {
    pub cameras: Vec<u8>,
    pub images: Vec<u8>,
    pub points3d: Vec<u8>,
}

/// The three files of a text model, in memory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelText {
    pub cameras: String,
    pub images: String,
    pub points3d: String,
}

/// Whether `name` is one of the three model file names (either encoding).
pub fn is_model_file_name(name: &str) -> bool {
    [
        CAMERAS_BIN,
        IMAGES_BIN,
        POINTS3D_BIN,
        CAMERAS_TXT,
        IMAGES_TXT,
        POINTS3D_TXT,
    ]
    .contains(&name)
}

/// Finds the model in `dir`: binary when all three `.bin` files exist (preferred when both
/// encodings are present), else text when all three `.txt` files exist.
pub fn detect_model(dir: &Path) -> Result<ModelEncoding, FormatError> {
    let has = |name: &str| dir.join(name).is_file();
    let bin = [CAMERAS_BIN, IMAGES_BIN, POINTS3D_BIN];
    let txt = [CAMERAS_TXT, IMAGES_TXT, POINTS3D_TXT];
    if bin.iter().all(|n| has(n)) {
        return Ok(ModelEncoding::Binary);
    }
    if txt.iter().all(|n| has(n)) {
        return Ok(ModelEncoding::Text);
    }
    if !dir.is_dir() {
        return Err(FormatError::MissingModel {
            dir: dir.display().to_string(),
            problem: "not a directory".into(),
        });
    }
    let missing: Vec<&str> = if bin.iter().any(|n| has(n)) {
        bin.into_iter().filter(|n| !has(n)).collect()
    } else if txt.iter().any(|n| has(n)) {
        txt.into_iter().filter(|n| !has(n)).collect()
    } else {
        vec!["cameras, images and points3D (.bin or .txt)"]
    };
    Err(FormatError::MissingModel {
        dir: dir.display().to_string(),
        problem: format!("missing {}", missing.join(", ")),
    })
}

/// Reads the model in `dir`, binary or text (see [`detect_model`]).
pub fn read_model(dir: &Path) -> Result<Reconstruction, FormatError> {
    match detect_model(dir)? {
        ModelEncoding::Binary => read_binary(dir),
        ModelEncoding::Text => read_text(dir),
    }
}

/// Reads `cameras.bin`, `images.bin` and `points3D.bin` from `dir`.
pub fn read_binary(dir: &Path) -> Result<Reconstruction, FormatError> {
    let _span = tracing::info_span!("read_colmap_binary", dir = %dir.display()).entered();
    let [c, i, p] = [CAMERAS_BIN, IMAGES_BIN, POINTS3D_BIN].map(|n| dir.join(n));
    let rec = Reconstruction {
        cameras: colmap_binary::read_cameras(&c.display().to_string(), &read_file(&c)?)?,
        images: colmap_binary::read_images(&i.display().to_string(), &read_file(&i)?)?,
        points: colmap_binary::read_points(&p.display().to_string(), &read_file(&p)?)?,
    };
    log_counts(&rec);
    Ok(rec)
}

/// Reads `cameras.txt`, `images.txt` and `points3D.txt` from `dir`.
pub fn read_text(dir: &Path) -> Result<Reconstruction, FormatError> {
    let _span = tracing::info_span!("read_colmap_text", dir = %dir.display()).entered();
    let [c, i, p] = [CAMERAS_TXT, IMAGES_TXT, POINTS3D_TXT].map(|n| dir.join(n));
    let read = |path: &Path| -> Result<(String, Vec<u8>), FormatError> {
        Ok((path.display().to_string(), read_file(path)?))
    };
    let (cn, cd) = read(&c)?;
    let (in_, id) = read(&i)?;
    let (pn, pd) = read(&p)?;
    let rec = Reconstruction {
        cameras: colmap_text::read_cameras(&cn, super::text::utf8(&cn, &cd)?)?,
        images: colmap_text::read_images(&in_, super::text::utf8(&in_, &id)?)?,
        points: colmap_text::read_points(&pn, super::text::utf8(&pn, &pd)?)?,
    };
    log_counts(&rec);
    Ok(rec)
}

/// Reads a binary model from memory (e.g. an upload). Errors name the files
/// `cameras.bin`, `images.bin`, `points3D.bin`.
pub fn read_binary_bytes(
    cameras: &[u8],
    images: &[u8],
    points3d: &[u8],
) -> Result<Reconstruction, FormatError> {
    let _span = tracing::debug_span!("read_colmap_binary_bytes").entered();
    Ok(Reconstruction {
        cameras: colmap_binary::read_cameras(CAMERAS_BIN, cameras)?,
        images: colmap_binary::read_images(IMAGES_BIN, images)?,
        points: colmap_binary::read_points(POINTS3D_BIN, points3d)?,
    })
}

/// Reads a text model from memory. Errors name the files `cameras.txt`, `images.txt`,
/// `points3D.txt`.
pub fn read_text_str(
    cameras: &str,
    images: &str,
    points3d: &str,
) -> Result<Reconstruction, FormatError> {
    let _span = tracing::debug_span!("read_colmap_text_str").entered();
    Ok(Reconstruction {
        cameras: colmap_text::read_cameras(CAMERAS_TXT, cameras)?,
        images: colmap_text::read_images(IMAGES_TXT, images)?,
        points: colmap_text::read_points(POINTS3D_TXT, points3d)?,
    })
}

/// [`read_text_str`] for text that arrived as bytes (invalid UTF-8 is an error).
pub fn read_text_bytes(
    cameras: &[u8],
    images: &[u8],
    points3d: &[u8],
) -> Result<Reconstruction, FormatError> {
    read_text_str(
        super::text::utf8(CAMERAS_TXT, cameras)?,
        super::text::utf8(IMAGES_TXT, images)?,
        super::text::utf8(POINTS3D_TXT, points3d)?,
    )
}

/// Encodes `rec` as the three binary files.
pub fn to_binary_bytes(rec: &Reconstruction) -> Result<ModelBytes, FormatError> {
    let _span = tracing::debug_span!("encode_colmap_binary").entered();
    check_writable(rec, ModelEncoding::Binary)?;
    Ok(ModelBytes {
        cameras: colmap_binary::write_cameras(&rec.cameras),
        images: colmap_binary::write_images(&rec.images),
        points3d: colmap_binary::write_points(&rec.points),
    })
}

/// Encodes `rec` as the three text files.
pub fn to_text(rec: &Reconstruction) -> Result<ModelText, FormatError> {
    let _span = tracing::debug_span!("encode_colmap_text").entered();
    check_writable(rec, ModelEncoding::Text)?;
    Ok(ModelText {
        cameras: colmap_text::write_cameras(&rec.cameras),
        images: colmap_text::write_images(&rec.images),
        points3d: colmap_text::write_points(&rec.points),
    })
}

/// Writes `cameras.bin`, `images.bin`, `points3D.bin` into `dir` (created if missing).
/// Nothing is written when `rec` cannot be represented.
pub fn write_binary(rec: &Reconstruction, dir: &Path) -> Result<(), FormatError> {
    let _span = tracing::info_span!("write_colmap_binary", dir = %dir.display()).entered();
    let files = to_binary_bytes(rec)?;
    std::fs::create_dir_all(dir).map_err(|e| FormatError::io(dir, e))?;
    write_file(&dir.join(CAMERAS_BIN), &files.cameras)?;
    write_file(&dir.join(IMAGES_BIN), &files.images)?;
    write_file(&dir.join(POINTS3D_BIN), &files.points3d)
}

/// Writes `cameras.txt`, `images.txt`, `points3D.txt` into `dir` (created if missing).
/// Nothing is written when `rec` cannot be represented.
pub fn write_text(rec: &Reconstruction, dir: &Path) -> Result<(), FormatError> {
    let _span = tracing::info_span!("write_colmap_text", dir = %dir.display()).entered();
    let files = to_text(rec)?;
    std::fs::create_dir_all(dir).map_err(|e| FormatError::io(dir, e))?;
    write_file(&dir.join(CAMERAS_TXT), files.cameras.as_bytes())?;
    write_file(&dir.join(IMAGES_TXT), files.images.as_bytes())?;
    write_file(&dir.join(POINTS3D_TXT), files.points3d.as_bytes())
}

fn log_counts(rec: &Reconstruction) {
    tracing::debug!(
        cameras = rec.cameras.len(),
        images = rec.images.len(),
        points = rec.points.len(),
        "read COLMAP model"
    );
}

/// The rotation stored as (w, x, y, z): kept bit-exact when already unit to 1e-9 (so files
/// round-trip exactly), normalised otherwise; an error when zero or not finite.
pub(crate) fn rotation_from_wxyz(q: [f64; 4]) -> Result<UnitQuaternion<f64>, String> {
    let quat = Quaternion::new(q[0], q[1], q[2], q[3]);
    let norm = quat.norm();
    if !norm.is_finite() || norm < 1e-12 {
        return Err(format!(
            "rotation quaternion ({}, {}, {}, {}) has no direction (norm {norm})",
            q[0], q[1], q[2], q[3]
        ));
    }
    if (norm - 1.0).abs() <= 1e-9 {
        Ok(UnitQuaternion::new_unchecked(quat))
    } else {
        Ok(UnitQuaternion::new_normalize(quat))
    }
}

/// The (w, x, y, z) components of a rotation, as written.
pub(crate) fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// COLMAP's marker for "no 3D point" (written as -1 in `images.txt`, all bits set in binary).
pub(crate) const INVALID_POINT3D_ID: u64 = u64::MAX;

/// Refuses, before anything is written, what the format cannot hold or what its readers
/// would refuse: so every file we write reads back to the same reconstruction.
fn check_writable(rec: &Reconstruction, encoding: ModelEncoding) -> Result<(), FormatError> {
    let text = encoding == ModelEncoding::Text;
    let name = |bin: &str, txt: &str| {
        if text {
            txt.to_string()
        } else {
            bin.to_string()
        }
    };
    let refuse = |file: String, problem: String| FormatError::Unrepresentable { file, problem };

    let cameras_file = name(CAMERAS_BIN, CAMERAS_TXT);
    for (&key, cam) in &rec.cameras {
        if cam.id != key {
            return Err(refuse(
                cameras_file,
                format!("camera stored under id {key} says id {}", cam.id),
            ));
        }
        if cam.params.len() != cam.model.num_params() {
            return Err(refuse(
                cameras_file,
                format!(
                    "camera {key}: model {} needs {} parameters, has {}",
                    cam.model,
                    cam.model.num_params(),
                    cam.params.len()
                ),
            ));
        }
        if !cam.params.iter().all(|p| p.is_finite()) {
            return Err(refuse(
                cameras_file,
                format!("camera {key}: parameters are not finite"),
            ));
        }
    }

    let images_file = name(IMAGES_BIN, IMAGES_TXT);
    for (&key, im) in &rec.images {
        if im.id != key {
            return Err(refuse(
                images_file,
                format!("image stored under id {key} says id {}", im.id),
            ));
        }
        let q = wxyz(&im.rotation);
        if !q.iter().chain(im.translation.iter()).all(|v| v.is_finite()) {
            return Err(refuse(
                images_file,
                format!("image {key}: pose is not finite"),
            ));
        }
        if let Err(problem) = check_name(&im.name, text) {
            return Err(refuse(
                images_file,
                format!("image {key}: name {:?} {problem}", im.name),
            ));
        }
        for (k, kp) in im.keypoints.iter().enumerate() {
            if !(kp.xy.x.is_finite() && kp.xy.y.is_finite()) {
                return Err(refuse(
                    images_file,
                    format!("image {key}: keypoint {k} is not finite"),
                ));
            }
            if kp.point3d_id == Some(INVALID_POINT3D_ID) {
                return Err(refuse(
                    images_file,
                    format!("image {key}: keypoint {k} names point id 2^64-1, COLMAP's 'none'"),
                ));
            }
        }
    }

    let points_file = name(POINTS3D_BIN, POINTS3D_TXT);
    for (&key, p) in &rec.points {
        if p.id != key {
            return Err(refuse(
                points_file,
                format!("point stored under id {key} says id {}", p.id),
            ));
        }
        if key == INVALID_POINT3D_ID {
            return Err(refuse(
                points_file,
                "point id 2^64-1 is COLMAP's 'none'".into(),
            ));
        }
        if !p.xyz.iter().all(|v| v.is_finite()) {
            return Err(refuse(
                points_file,
                format!("point {key}: position is not finite"),
            ));
        }
    }
    Ok(())
}

/// Whether an image name survives the format: non-empty and NUL-free; for text also a single
/// line without leading or trailing whitespace (the reader trims lines, as COLMAP's does).
pub(crate) fn check_name(name: &str, text: bool) -> Result<(), &'static str> {
    if name.is_empty() {
        return Err("is empty");
    }
    if name.contains('\0') {
        return Err("contains NUL");
    }
    if text {
        if name.contains(['\n', '\r']) {
            return Err("contains a line break");
        }
        if name.trim_matches(|c: char| c.is_ascii_whitespace()) != name {
            return Err("starts or ends with whitespace");
        }
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::sfm::camera::CameraModel;
    use crate::sfm::{Camera, Image, Keypoint, Point3D, TrackElement};
    use nalgebra::{Point2, Point3, Vector3};

    /// A small reconstruction exercising the awkward cases: sparse ids, several camera
    /// models, a name with spaces, keypoints without a point, an image without keypoints,
    /// floats needing all 17 digits, tiny and huge magnitudes.
    pub(crate) fn sample_reconstruction() -> Reconstruction {
        let mut rec = Reconstruction::default();
        let cams = [
            (
                3,
                CameraModel::SimpleRadial,
                vec![1204.5, 640.0, 480.0, -0.0218531],
            ),
            (
                7,
                CameraModel::Opencv,
                vec![1000.1, 1000.2, 639.5, 479.5, -0.2, 0.05, 1e-7, -3.3e-4],
            ),
            (42, CameraModel::Pinhole, vec![500.0, 500.0, 320.0, 240.0]),
            (
                900_000,
                CameraModel::ThinPrismFisheye,
                vec![
                    300.0,
                    301.0,
                    320.0,
                    240.0,
                    0.1,
                    0.01,
                    0.0,
                    0.0,
                    0.001,
                    0.0,
                    0.0,
                    1.0 / 3.0,
                ],
            ),
        ];
        for (id, model, params) in cams {
            rec.cameras.insert(
                id,
                Camera {
                    id,
                    model,
                    width: 1280,
                    height: 960,
                    params,
                },
            );
        }
        let kp = |x: f64, y: f64, p: Option<u64>| Keypoint {
            xy: Point2::new(x, y),
            point3d_id: p,
        };
        let images = [
            (
                1u32,
                3u32,
                "frame 0001.jpg",
                vec![
                    kp(10.5, 20.25, Some(5)),
                    kp(100.0, 200.0, None),
                    kp(0.1, 0.2, Some(17)),
                ],
            ),
            (
                12,
                7,
                "dir with space/img_02.png",
                vec![kp(1.0 / 3.0, 2.0 / 3.0, Some(5))],
            ),
            (13, 42, "no_keypoints.jpg", vec![]),
            (
                4_000_000_000,
                900_000,
                "ünïcode name.jpg",
                vec![kp(5.0, 6.0, Some(u64::MAX - 1))],
            ),
        ];
        for (i, (id, camera_id, name, keypoints)) in images.into_iter().enumerate() {
            let t = i as f64;
            rec.images.insert(
                id,
                Image {
                    id,
                    rotation: UnitQuaternion::from_euler_angles(0.1 * t, -0.7 + t, 2.0 - 0.3 * t),
                    translation: Vector3::new(0.1 + t, -2.5e-12, 1e21 * t),
                    camera_id,
                    name: name.to_string(),
                    keypoints,
                },
            );
        }
        let tr = |image_id: u32, keypoint_index: u32| TrackElement {
            image_id,
            keypoint_index,
        };
        let points = [
            (
                5u64,
                [0.5, -1.25, 3.0],
                [255, 0, 17],
                0.75,
                vec![tr(1, 0), tr(12, 0)],
            ),
            (17, [1e-9, 2.0e5, -0.1], [1, 2, 3], -1.0, vec![tr(1, 2)]),
            (
                u64::MAX - 1,
                [7.0, 8.0, 9.0],
                [9, 9, 9],
                1.0 / 7.0,
                vec![tr(4_000_000_000, 0)],
            ),
            (99, [0.0, -0.0, 1.0], [0, 0, 0], 0.0, vec![]),
        ];
        for (id, xyz, rgb, error, track) in points {
            rec.points.insert(
                id,
                Point3D {
                    id,
                    xyz: Point3::from(xyz),
                    rgb,
                    error,
                    track,
                },
            );
        }
        rec
    }

    #[test]
    fn text_binary_text_is_byte_identical_and_lossless() {
        let rec = sample_reconstruction();
        let text = to_text(&rec).expect("text");
        let from_text =
            read_text_str(&text.cameras, &text.images, &text.points3d).expect("read text");
        assert_eq!(from_text, rec);
        let bin = to_binary_bytes(&from_text).expect("binary");
        let from_bin =
            read_binary_bytes(&bin.cameras, &bin.images, &bin.points3d).expect("read bin");
        assert_eq!(from_bin, rec);
        let text2 = to_text(&from_bin).expect("text again");
        assert_eq!(text2, text);
        assert_eq!(to_binary_bytes(&from_bin).expect("binary again"), bin);
        // The awkward cases really are in the files.
        assert!(text.images.contains(" frame 0001.jpg\n"));
        assert!(
            text.images.contains("\nno_keypoints.jpg\n\n")
                || text.images.contains(" no_keypoints.jpg\n\n")
        );
        assert!(text.images.contains(" -1 "));
    }

    #[test]
    fn directory_round_trip_and_detection() {
        let dir = tempfile::tempdir().expect("tempdir");
        let rec = sample_reconstruction();
        let txt_dir = dir.path().join("a/b/text");
        write_text(&rec, &txt_dir).expect("write text");
        assert_eq!(detect_model(&txt_dir).expect("detect"), ModelEncoding::Text);
        assert_eq!(read_model(&txt_dir).expect("read"), rec);

        // Both encodings present: binary preferred. Make them differ to see which was read.
        let mut other = rec.clone();
        other.points.remove(&99);
        write_binary(&other, &txt_dir).expect("write bin");
        assert_eq!(
            detect_model(&txt_dir).expect("detect"),
            ModelEncoding::Binary
        );
        assert_eq!(read_model(&txt_dir).expect("read"), other);
        assert_eq!(read_text(&txt_dir).expect("read text"), rec);

        // Rigs and frames of newer COLMAP are ignored.
        std::fs::write(txt_dir.join("rigs.bin"), [1, 2, 3]).expect("write");
        std::fs::write(txt_dir.join("frames.txt"), "garbage").expect("write");
        assert_eq!(read_model(&txt_dir).expect("read"), other);

        std::fs::remove_file(txt_dir.join(IMAGES_BIN)).expect("rm");
        std::fs::remove_file(txt_dir.join(POINTS3D_TXT)).expect("rm");
        let err = read_model(&txt_dir).expect_err("incomplete");
        assert!(matches!(err, FormatError::MissingModel { .. }), "{err}");
        assert!(err.to_string().contains("images.bin"), "{err}");
        let err = read_model(&dir.path().join("nothing")).expect_err("absent");
        assert!(matches!(err, FormatError::MissingModel { .. }), "{err}");
    }

    #[test]
    fn writers_refuse_what_readers_would_refuse() {
        let base = sample_reconstruction();
        let expect_refusal = |rec: &Reconstruction, text_only: bool, needle: &str| {
            let t = to_text(rec).expect_err("text must refuse");
            assert!(matches!(t, FormatError::Unrepresentable { .. }), "{t}");
            assert!(t.to_string().contains(needle), "{t}");
            assert_eq!(to_binary_bytes(rec).is_ok(), text_only, "{needle}");
        };
        let mut r = base.clone();
        r.cameras.get_mut(&3).expect("cam").params.pop();
        expect_refusal(&r, false, "needs 4 parameters");
        let mut r = base.clone();
        r.images.get_mut(&1).expect("im").name = " lead".into();
        expect_refusal(&r, true, "whitespace");
        let mut r = base.clone();
        r.images.get_mut(&1).expect("im").name = "two\nlines".into();
        expect_refusal(&r, true, "line break");
        let mut r = base.clone();
        r.images.get_mut(&1).expect("im").name = String::new();
        expect_refusal(&r, false, "empty");
        let mut r = base.clone();
        r.images.get_mut(&1).expect("im").keypoints[0].xy.x = f64::NAN;
        expect_refusal(&r, false, "not finite");
        let mut r = base.clone();
        r.points.get_mut(&5).expect("pt").xyz.y = f64::INFINITY;
        expect_refusal(&r, false, "not finite");
        let mut r = base.clone();
        let p = r.points.remove(&5).expect("pt");
        r.points.insert(6, p);
        expect_refusal(&r, false, "says id 5");
    }

    #[test]
    fn quaternions_are_kept_exact_or_normalised() {
        let q = rotation_from_wxyz([0.5, 0.5, 0.5, 0.5]).expect("unit");
        assert_eq!(wxyz(&q), [0.5, 0.5, 0.5, 0.5]);
        let q = rotation_from_wxyz([2.0, 0.0, 0.0, 0.0]).expect("scaled");
        assert_eq!(wxyz(&q), [1.0, 0.0, 0.0, 0.0]);
        assert!(rotation_from_wxyz([0.0; 4]).is_err());
        assert!(rotation_from_wxyz([f64::NAN, 0.0, 0.0, 1.0]).is_err());
    }
}
