//! Round trips of the public format API on a hand-written COLMAP text model
//! (tests/fixtures/formats/text_model: comments, sparse and large ids, names with spaces,
//! -1 point ids, an image without keypoints, several camera models).

use std::path::{Path, PathBuf};

use model::sfm::camera::CameraModel;
use model::sfm::formats::{colmap, load_cloud, ply, FormatError};
use model::PointCloud;
use nalgebra::Vector3;

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/formats/text_model")
}

#[test]
fn fixture_reads_as_written() {
    let rec = colmap::read_model(&fixture_dir()).expect("fixture reads");
    assert_eq!(rec.cameras.len(), 4);
    assert_eq!(rec.cameras[&4_000_000_000].model, CameraModel::Opencv);
    assert_eq!(
        rec.cameras[&17].params,
        [2559.69, 1536.0, 1152.0, -0.0218531]
    );
    assert_eq!(rec.images.len(), 4);
    assert_eq!(rec.images[&2].name, "holiday photo 02.JPG");
    assert_eq!(rec.images[&300].name, "sub dir/frame 300.jpg");
    assert_eq!(rec.images[&300].camera_id, 4_000_000_000);
    assert!(rec.images[&9].keypoints.is_empty());
    let kps = &rec.images[&1].keypoints;
    assert_eq!(kps.len(), 3);
    assert_eq!(
        kps.iter().map(|k| k.point3d_id).collect::<Vec<_>>(),
        [Some(58396), None, Some(9)]
    );
    assert_eq!(rec.points.len(), 3);
    assert_eq!(rec.points[&58396].xyz.z, 1e22);
    assert_eq!(rec.points[&123_456_789_012].error, -1.0);
    // Image 9 has the identity rotation: its centre is minus its translation.
    let c = rec.images[&9].centre();
    assert!((c.coords - Vector3::new(-0.5, 0.25, -1e-7)).norm() < 1e-15);
}

#[test]
fn text_binary_text_is_byte_identical() {
    let rec = colmap::read_model(&fixture_dir()).expect("fixture reads");
    let text = colmap::to_text(&rec).expect("encode text");
    let rec_t =
        colmap::read_text_str(&text.cameras, &text.images, &text.points3d).expect("reads back");
    assert_eq!(rec_t, rec);
    let bin = colmap::to_binary_bytes(&rec_t).expect("encode binary");
    let rec_b =
        colmap::read_binary_bytes(&bin.cameras, &bin.images, &bin.points3d).expect("reads back");
    assert_eq!(rec_b, rec);
    let text2 = colmap::to_text(&rec_b).expect("encode text again");
    assert_eq!(text2.cameras, text.cameras);
    assert_eq!(text2.images, text.images);
    assert_eq!(text2.points3d, text.points3d);
}

#[test]
fn directories_round_trip_through_both_encodings() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let rec = colmap::read_model(&fixture_dir()).expect("fixture reads");
    let bin_dir = tmp.path().join("model/bin");
    colmap::write_binary(&rec, &bin_dir).expect("write binary");
    assert_eq!(
        colmap::detect_model(&bin_dir).expect("detect"),
        colmap::ModelEncoding::Binary
    );
    let from_bin = colmap::read_model(&bin_dir).expect("read binary");
    assert_eq!(from_bin, rec);
    let txt_dir = tmp.path().join("model/txt");
    colmap::write_text(&from_bin, &txt_dir).expect("write text");
    assert_eq!(colmap::read_text(&txt_dir).expect("read text"), rec);
    // The files on disk are the in-memory encodings.
    let bin = colmap::to_binary_bytes(&rec).expect("encode");
    assert_eq!(
        std::fs::read(bin_dir.join(colmap::IMAGES_BIN)).expect("read"),
        bin.images
    );
}

#[test]
fn geometry_loads_from_model_and_ply() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let rec = colmap::read_model(&fixture_dir()).expect("fixture reads");
    let cloud = load_cloud(&fixture_dir()).expect("cloud from model");
    assert_eq!(cloud, rec.to_cloud().expect("to_cloud"));
    assert_eq!(cloud.len(), 3);
    // Point 9 is first seen by image 1: its viewpoint is image 1's centre.
    assert_eq!(cloud.viewpoints()[0], rec.images[&1].centre());

    let normals = vec![
        Vector3::new(0.0, 0.0, 1.0),
        Vector3::new(0.6, 0.8, 0.0),
        Vector3::new(1.0, 0.0, 0.0),
    ];
    let with_normals = cloud.clone().with_normals(normals).expect("normals");
    for c in [&cloud, &with_normals] {
        for enc in [
            ply::PlyEncoding::Ascii,
            ply::PlyEncoding::BinaryLittleEndian,
        ] {
            let path = tmp
                .path()
                .join(format!("c_{enc:?}_{}.ply", c.normals().is_some()));
            ply::write_ply(&path, c, enc).expect("write");
            assert_eq!(&ply::read_ply(&path).expect("read"), c);
            assert_eq!(&load_cloud(&path).expect("load"), c);
        }
    }
    let no_vp = PointCloud::without_viewpoints(cloud.points().to_vec()).expect("cloud");
    let bytes = ply::write_ply_bytes(&no_vp, ply::PlyEncoding::Ascii);
    assert!(!String::from_utf8_lossy(&bytes).contains("vx"));
    assert_eq!(ply::read_ply_bytes(&bytes).expect("read"), no_vp);
}

#[test]
fn errors_name_file_and_location() {
    let tmp = tempfile::tempdir().expect("tempdir");
    for name in [
        colmap::CAMERAS_TXT,
        colmap::IMAGES_TXT,
        colmap::POINTS3D_TXT,
    ] {
        std::fs::copy(fixture_dir().join(name), tmp.path().join(name)).expect("copy");
    }
    let images = tmp.path().join(colmap::IMAGES_TXT);
    let text = std::fs::read_to_string(&images).expect("read");
    std::fs::write(
        &images,
        text.replace("2362.39 248.498 58396", "2362.39 oops 58396"),
    )
    .expect("write");
    let err = colmap::read_model(tmp.path()).expect_err("corrupt");
    match &err {
        FormatError::Text {
            file,
            line,
            problem,
        } => {
            assert!(file.ends_with("images.txt"), "{err}");
            assert_eq!(*line, 6);
            assert!(problem.contains("keypoint y"), "{err}");
        }
        other => panic!("unexpected error {other}"),
    }
}
