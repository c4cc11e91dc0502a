//! On-disk layout of a pair dataset, its writer and its reader.
//!
//! ```text
//! OUT/index.json                 JSON array of pair names (the directories below)
//! OUT/<pair>/source/             COLMAP binary model (cameras.bin, images.bin, points3D.bin)
//! OUT/<pair>/target/             COLMAP binary model
//! OUT/<pair>/gt.json             ground truth, see GroundTruthFile
//! OUT/<pair>/train/*.npy         compact training arrays (NPY v1.0, little-endian)
//!     source_points.npy      '<f4' (N, 3)  points of the source, in point-id order
//!     source_viewpoints.npy  '<f4' (N, 3)  centre of the first observing image of each point
//!     source_normals.npy     '<f4' (N, 3)  PCA normals (k = 33) oriented toward the viewpoints
//!     source_scene_ids.npy   '<i8' (N,)    scene point each point re-triangulates
//!     target_*.npy           the same for the target
//! ```
//!
//! `gt.json` holds `target_from_source` as `scale`, `rotation` (3×3 row-major), `translation`
//! and the derived 4×4 row-major `matrix` (`x_target = scale·rotation·x_source + translation`),
//! plus `mode` ("se3"/"sim3"), `overlap`, `scene`, `kind` ("trajectory"/"random_points"),
//! image and point counts and the scene image ids of both partials. Equal values in
//! `source_scene_ids` / `target_scene_ids` are ground-truth correspondences.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{sanitize, DatasetError, GroundTruth, Pair, PartialKind};
use crate::geometry::transform::{Mode, Sim3};
use crate::sfm::formats::colmap;
use crate::sfm::{ImageId, Point3DId, Reconstruction};

/// Neighbours of the PCA normals in the training export (as in the paper).
pub const NORMAL_NEIGHBOURS: usize = 33;

/// File name of the pair list.
pub const INDEX_FILE: &str = "index.json";

/// The JSON shape of `gt.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruthFile {
    pub scale: f64,
    /// Row-major rotation of `target_from_source`.
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
    /// Row-major 4×4 `[[s·R, t], [0, 1]]`; written for convenience, ignored when read.
    #[serde(default)]
    pub matrix: Option<[[f64; 4]; 4]>,
    pub mode: Mode,
    pub overlap: f64,
    pub scene: String,
    pub kind: PartialKind,
    pub num_source_images: usize,
    pub num_target_images: usize,
    pub num_source_points: usize,
    pub num_target_points: usize,
    pub source_image_ids: Vec<ImageId>,
    pub target_image_ids: Vec<ImageId>,
}

impl From<GroundTruth> for GroundTruthFile {
    fn from(g: GroundTruth) -> Self {
        let t = &g.target_from_source;
        Self {
            scale: t.scale,
            rotation: t.rotation_rows(),
            translation: [t.translation.x, t.translation.y, t.translation.z],
            matrix: Some(t.matrix_rows()),
            mode: g.mode,
            overlap: g.overlap,
            scene: g.scene,
            kind: g.kind,
            num_source_images: g.source_images.len(),
            num_target_images: g.target_images.len(),
            num_source_points: g.source_points,
            num_target_points: g.target_points,
            source_image_ids: g.source_images,
            target_image_ids: g.target_images,
        }
    }
}

impl TryFrom<GroundTruthFile> for GroundTruth {
    type Error = String;

    /// Rejects a non-finite or non-positive scale, a rotation that is not orthonormal with
    /// determinant +1 (tolerance 1e-6), an SE(3) ground truth whose scale is not 1, an overlap
    /// outside [0, 1] and image counts that disagree with the id lists.
    fn try_from(f: GroundTruthFile) -> Result<Self, String> {
        if !(f.scale.is_finite() && f.scale > 0.0) {
            return Err(format!("scale {} must be positive and finite", f.scale));
        }
        if !f.translation.iter().all(|v| v.is_finite()) {
            return Err("translation is not finite".into());
        }
        let m = nalgebra::Matrix3::from_fn(|r, c| f.rotation[r][c]);
        if !m.iter().all(|v| v.is_finite()) {
            return Err("rotation is not finite".into());
        }
        let orth = (m * m.transpose() - nalgebra::Matrix3::identity()).amax();
        if orth > 1e-6 || (m.determinant() - 1.0).abs() > 1e-6 {
            return Err("rotation is not a proper orthonormal matrix".into());
        }
        if f.mode == Mode::Se3 && (f.scale - 1.0).abs() > 1e-9 {
            return Err(format!("se3 ground truth with scale {}", f.scale));
        }
        if !(0.0..=1.0).contains(&f.overlap) {
            return Err(format!("overlap {} is not in [0, 1]", f.overlap));
        }
        if f.num_source_images != f.source_image_ids.len()
            || f.num_target_images != f.target_image_ids.len()
        {
            return Err("image counts disagree with the image id lists".into());
        }
        Ok(GroundTruth {
            target_from_source: Sim3::from_rows(f.scale, f.rotation, f.translation),
            mode: f.mode,
            overlap: f.overlap,
            scene: f.scene,
            kind: f.kind,
            source_images: f.source_image_ids,
            target_images: f.target_image_ids,
            source_points: f.num_source_points,
            target_points: f.num_target_points,
        })
    }
}

/// A pair found on disk by [`read_pairs`].
#[derive(Debug, Clone, PartialEq)]
pub struct PairOnDisk {
    pub name: String,
    /// `OUT/<name>`.
    pub dir: PathBuf,
    /// COLMAP model directories.
    pub source_dir: PathBuf,
    pub target_dir: PathBuf,
    pub gt: GroundTruth,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A name usable as one directory component.
fn check_name(name: &str) -> Result<(), DatasetError> {
    if name.is_empty() || sanitize(name) != name {
        return Err(DatasetError::InvalidPair {
            name: name.to_string(),
            reason: "names may only use ASCII letters, digits, '-' and '_'".into(),
        });
    }
    Ok(())
}

/// Reads `OUT/index.json` (an array of names); a missing file is an empty list.
fn read_index(out: &Path) -> Result<Vec<String>, DatasetError> {
    let path = out.join(INDEX_FILE);
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            serde_json::from_str(&text).map_err(|source| DatasetError::Json { path, source })
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(DatasetError::Io { path, source: e }),
    }
}

/// Writes `pairs` under `out` (created if missing) in the layout of the module docs.
///
/// Appending: if `out/index.json` already exists, the new names are appended to it (a name
/// already listed is kept once and its directory overwritten), so writing scene after scene
/// into one directory builds one index. Pair names must be unique directory components
/// (as [`super::make_pairs`] produces).
pub fn write_pairs(out: &Path, pairs: &[Pair]) -> Result<(), DatasetError> {
    let _span = tracing::info_span!("dataset::write_pairs", pairs = pairs.len()).entered();
    for p in pairs {
        check_name(&p.name)?;
    }
    std::fs::create_dir_all(out).map_err(io(out))?;
    let mut index = read_index(out)?;
    for p in pairs {
        let dir = out.join(&p.name);
        colmap::write_binary(&p.source, &dir.join("source"))?;
        colmap::write_binary(&p.target, &dir.join("target"))?;
        let gt_path = dir.join("gt.json");
        let json = serde_json::to_string_pretty(&p.gt).map_err(|source| DatasetError::Json {
            path: gt_path.clone(),
            source,
        })?;
        std::fs::write(&gt_path, json).map_err(io(&gt_path))?;
        let train = dir.join("train");
        std::fs::create_dir_all(&train).map_err(io(&train))?;
        write_training_arrays(
            &train,
            "source",
            &p.name,
            &p.source,
            &p.source_scene_point_ids,
        )?;
        write_training_arrays(
            &train,
            "target",
            &p.name,
            &p.target,
            &p.target_scene_point_ids,
        )?;
        if !index.contains(&p.name) {
            index.push(p.name.clone());
        }
    }
    let index_path = out.join(INDEX_FILE);
    let tmp = out.join(format!("{INDEX_FILE}.tmp"));
    let json = serde_json::to_string_pretty(&index).map_err(|source| DatasetError::Json {
        path: index_path.clone(),
        source,
    })?;
    std::fs::write(&tmp, json).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &index_path).map_err(io(&index_path))
}

fn write_training_arrays(
    dir: &Path,
    prefix: &str,
    name: &str,
    rec: &Reconstruction,
    scene_ids: &std::collections::BTreeMap<Point3DId, Point3DId>,
) -> Result<(), DatasetError> {
    let cloud = rec.to_cloud().map_err(|e| DatasetError::InvalidPair {
        name: name.to_string(),
        reason: format!("{prefix} has no valid point cloud: {e}"),
    })?;
    let flat = |pts: &[nalgebra::Point3<f64>]| -> Vec<u8> {
        pts.iter()
            .flat_map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .flat_map(f32::to_le_bytes)
            .collect()
    };
    let n = cloud.len();
    let write = |file: String, bytes: Vec<u8>| -> Result<(), DatasetError> {
        let path = dir.join(file);
        std::fs::write(&path, bytes).map_err(io(&path))
    };
    write(
        format!("{prefix}_points.npy"),
        npy("<f4", &[n, 3], &flat(cloud.points())),
    )?;
    write(
        format!("{prefix}_viewpoints.npy"),
        npy("<f4", &[n, 3], &flat(cloud.viewpoints())),
    )?;
    let index = crate::geometry::spatial::KdIndex::new(cloud.points());
    let normals: Vec<nalgebra::Point3<f64>> = crate::geometry::normals::estimate_normals(
        cloud.points(),
        cloud.viewpoints(),
        NORMAL_NEIGHBOURS,
        &index,
    )
    .into_iter()
    .map(nalgebra::Point3::from)
    .collect();
    write(
        format!("{prefix}_normals.npy"),
        npy("<f4", &[n, 3], &flat(&normals)),
    )?;
    // to_cloud iterates points in id order, as does this.
    let ids: Vec<u8> = rec
        .points
        .keys()
        .map(|id| {
            scene_ids
                .get(id)
                .map_or(-1, |s| i64::try_from(*s).unwrap_or(-1))
        })
        .flat_map(i64::to_le_bytes)
        .collect();
    write(format!("{prefix}_scene_ids.npy"), npy("<i8", &[n], &ids))
}

/// An NPY v1.0 file: magic, version, little-endian header length, the header dict padded with
/// spaces to a multiple of 64 bytes in total and ended by '\n', then the raw C-order data.
pub fn npy(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_str = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_str}, }}");
    let unpadded = 10 + header.len() + 1;
    header.extend(std::iter::repeat_n(' ', (64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// Reads the pair list of a dataset directory: `index.json`, each pair's `gt.json` (validated,
/// see [`GroundTruthFile`]) and the paths of its source and target models (which must be
/// directories; the models themselves are read by the caller with
/// [`crate::sfm::formats::colmap::read_model`]).
pub fn read_pairs(dir: &Path) -> Result<Vec<PairOnDisk>, DatasetError> {
    let index_path = dir.join(INDEX_FILE);
    if !index_path.is_file() {
        return Err(DatasetError::Io {
            path: index_path,
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no index.json"),
        });
    }
    read_index(dir)?
        .into_iter()
        .map(|name| {
            check_name(&name)?;
            let pair_dir = dir.join(&name);
            let gt_path = pair_dir.join("gt.json");
            let text = std::fs::read_to_string(&gt_path).map_err(io(&gt_path))?;
            let gt: GroundTruth =
                serde_json::from_str(&text).map_err(|source| DatasetError::Json {
                    path: gt_path.clone(),
                    source,
                })?;
            let (source_dir, target_dir) = (pair_dir.join("source"), pair_dir.join("target"));
            for d in [&source_dir, &target_dir] {
                if !d.is_dir() {
                    return Err(DatasetError::InvalidPair {
                        name: name.clone(),
                        reason: format!("{} is missing", d.display()),
                    });
                }
            }
            Ok(PairOnDisk {
                name,
                dir: pair_dir,
                source_dir,
                target_dir,
                gt,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::synth::{generate, SynthOptions};
    use crate::dataset::{make_pairs, DatasetOptions, ModeChoice};

    #[test]
    fn npy_header_is_aligned_and_parsable() {
        let data: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let b = npy("<f4", &[2, 3], &data);
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + hlen]).expect("ascii");
        assert!(header.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"));
        assert!(header.ends_with('\n'));
        assert_eq!(&b[10 + hlen..], &data[..]);
        let one = npy("<i8", &[7], &[0; 56]);
        assert!(std::str::from_utf8(&one[10..])
            .unwrap_or("")
            .contains("'shape': (7,)"));
    }

    #[test]
    fn written_pairs_read_back() {
        let scene = generate(
            &SynthOptions {
                num_images: 30,
                ..SynthOptions::small()
            },
            2,
        );
        let opts = DatasetOptions {
            pairs_per_scene: 2,
            min_overlap: 0.1,
            min_partial_points: 30,
            mode: ModeChoice::Both,
            ..DatasetOptions::default()
        };
        let pairs = make_pairs(&scene, "rt", &opts).expect("pairs");
        assert!(!pairs.is_empty());
        let dir = tempfile::tempdir().expect("tempdir");
        write_pairs(dir.path(), &pairs).expect("write");
        // Appending the same pairs again keeps each name once.
        write_pairs(dir.path(), &pairs[..1]).expect("append");
        let back = read_pairs(dir.path()).expect("read");
        assert_eq!(back.len(), pairs.len());
        for (p, d) in pairs.iter().zip(&back) {
            assert_eq!(p.name, d.name);
            assert_eq!(p.gt.mode, d.gt.mode);
            assert_eq!(p.gt.source_images, d.gt.source_images);
            let a = p.gt.target_from_source.matrix();
            let b = d.gt.target_from_source.matrix();
            assert!((a - b).amax() < 1e-9);
            let src = colmap::read_model(&d.source_dir).expect("source model");
            assert_eq!(src.points.len(), p.source.points.len());
            assert_eq!(src.images.len(), p.source.images.len());
            let pts = std::fs::read(d.dir.join("train/source_points.npy")).expect("npy");
            let hlen = u16::from_le_bytes([pts[8], pts[9]]) as usize;
            assert_eq!(pts.len() - 10 - hlen, p.source.points.len() * 12);
            let nrm = std::fs::read(d.dir.join("train/target_normals.npy")).expect("npy");
            assert_eq!(nrm.len() - 10 - hlen, p.target.points.len() * 12);
            let ids = std::fs::read(d.dir.join("train/target_scene_ids.npy")).expect("npy");
            let hlen = u16::from_le_bytes([ids[8], ids[9]]) as usize;
            assert_eq!(ids.len() - 10 - hlen, p.target.points.len() * 8);
        }
        // A broken gt.json is reported with its path.
        std::fs::write(back[0].dir.join("gt.json"), "{\"scale\": -1}").expect("write");
        assert!(matches!(
            read_pairs(dir.path()),
            Err(DatasetError::Json { .. })
        ));
        // A traversal name in the index is refused.
        std::fs::write(dir.path().join(INDEX_FILE), "[\"../x\"]").expect("write");
        assert!(matches!(
            read_pairs(dir.path()),
            Err(DatasetError::InvalidPair { .. })
        ));
    }

    #[test]
    fn ground_truth_validation() {
        let good = GroundTruthFile {
            scale: 1.0,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            matrix: None,
            mode: Mode::Se3,
            overlap: 0.5,
            scene: "s".into(),
            kind: PartialKind::Trajectory,
            num_source_images: 1,
            num_target_images: 1,
            num_source_points: 10,
            num_target_points: 10,
            source_image_ids: vec![1],
            target_image_ids: vec![2],
        };
        assert!(GroundTruth::try_from(good.clone()).is_ok());
        let mirror = GroundTruthFile {
            rotation: [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            ..good.clone()
        };
        assert!(GroundTruth::try_from(mirror).is_err());
        let scaled = GroundTruthFile {
            scale: 2.0,
            ..good.clone()
        };
        assert!(GroundTruth::try_from(scaled).is_err());
        let counts = GroundTruthFile {
            num_source_images: 3,
            ..good
        };
        assert!(GroundTruth::try_from(counts).is_err());
    }
}
