//! Map file formats: COLMAP sparse models (binary and text) and PLY point clouds.
//!
//! Every reader takes untrusted input: it never panics, bounds every allocation by the bytes
//! actually present (a header count of 2⁶⁰ is an error, not an allocation), refuses non-finite
//! coordinates, and reports errors as [`FormatError`] naming the file and the byte offset
//! (binary) or 1-based line number (text) of the problem.
//!
//! * [`colmap`]: `cameras`, `images`, `points3D` as `.bin` or `.txt`, to and from
//!   [`crate::sfm::Reconstruction`]. Newer COLMAP's `rigs` and `frames` files are ignored.
//! * [`ply`]: vertex positions with optional normals and viewpoints, to and from
//!   [`crate::geometry::cloud::PointCloud`].
//! * [`load_cloud`]: a map's geometry from either.

use std::path::Path;

use crate::geometry::cloud::{CloudError, PointCloud};

mod cursor;
mod text;

pub mod colmap;
mod colmap_binary;
mod colmap_text;
pub mod ply;

/// Why a map file could not be read or written. `file` is the path as given, or the logical
/// file name (`"images.bin"`, `"PLY data"`) for in-memory input.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// The file system refused a read or write.
    #[error("{file}: {source}")]
    Io {
        file: String,
        #[source]
        source: std::io::Error,
    },
    /// Malformed binary data; `offset` is the byte where the offending field starts.
    #[error("{file}: at byte {offset}: {problem}")]
    Binary {
        file: String,
        offset: u64,
        problem: String,
    },
    /// Malformed text; `line` is 1-based.
    #[error("{file}: line {line}: {problem}")]
    Text {
        file: String,
        line: usize,
        problem: String,
    },
    /// Well-formed input that uses a feature this reader does not support.
    #[error("{file}: unsupported: {problem}")]
    Unsupported { file: String, problem: String },
    /// A directory that does not hold a complete COLMAP model.
    #[error("{dir}: not a COLMAP model: {problem}")]
    MissingModel { dir: String, problem: String },
    /// Data that the requested output format cannot represent (writers only).
    #[error("{file}: cannot write: {problem}")]
    Unrepresentable { file: String, problem: String },
    /// The file parsed, but its points do not form a valid point cloud (e.g. none at all).
    #[error("{file}: {source}")]
    Cloud {
        file: String,
        #[source]
        source: CloudError,
    },
}

impl FormatError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        FormatError::Io {
            file: path.display().to_string(),
            source,
        }
    }
}

/// Reads a whole file, naming it in the error.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, FormatError> {
    std::fs::read(path).map_err(|e| FormatError::io(path, e))
}

/// Writes a whole file, naming it in the error.
pub(crate) fn write_file(path: &Path, data: &[u8]) -> Result<(), FormatError> {
    std::fs::write(path, data).map_err(|e| FormatError::io(path, e))
}

/// Loads a map's geometry:
///
/// * a directory → a COLMAP model ([`colmap::read_model`]) → [`crate::sfm::Reconstruction::to_cloud`]
///   (viewpoints = the centre of the first camera in each point's track);
/// * one of a model's files (`cameras.bin`, `points3D.txt`, …) → the model in its directory;
/// * any other file starting with the `ply` magic → [`ply::read_ply`].
pub fn load_cloud(path: &Path) -> Result<PointCloud, FormatError> {
    let _span = tracing::info_span!("load_cloud", path = %path.display()).entered();
    let meta = std::fs::metadata(path).map_err(|e| FormatError::io(path, e))?;
    let model_dir = if meta.is_dir() {
        Some(path)
    } else if path
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(colmap::is_model_file_name)
    {
        path.parent()
    } else {
        None
    };
    if let Some(dir) = model_dir {
        let rec = colmap::read_model(dir)?;
        return rec.to_cloud().map_err(|source| FormatError::Cloud {
            file: dir.display().to_string(),
            source,
        });
    }
    let data = read_file(path)?;
    if data.starts_with(b"ply") {
        return ply::read_ply_named(&data, &path.display().to_string());
    }
    Err(FormatError::Unsupported {
        file: path.display().to_string(),
        problem: "neither a PLY file (no 'ply' magic) nor a COLMAP model directory".into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn load_cloud_dispatches_on_directory_model_file_and_ply() {
        let dir = tempfile::tempdir().expect("tempdir");
        let rec = colmap::tests::sample_reconstruction();
        let model = dir.path().join("sparse");
        colmap::write_binary(&rec, &model).expect("write");
        let expect = rec.to_cloud().expect("cloud");
        assert_eq!(load_cloud(&model).expect("dir"), expect);
        assert_eq!(
            load_cloud(&model.join("points3D.bin")).expect("model file"),
            expect
        );

        let cloud =
            PointCloud::without_viewpoints(vec![Point3::new(1.0, 2.0, 3.0)]).expect("cloud");
        let ply_path = dir.path().join("cloud.data");
        ply::write_ply(&ply_path, &cloud, ply::PlyEncoding::Ascii).expect("write ply");
        assert_eq!(load_cloud(&ply_path).expect("ply"), cloud);

        let other = dir.path().join("notes.txt");
        std::fs::write(&other, b"hello").expect("write");
        let err = load_cloud(&other).expect_err("not a map");
        assert!(matches!(err, FormatError::Unsupported { .. }), "{err}");
        let err = load_cloud(&dir.path().join("missing")).expect_err("missing");
        assert!(matches!(err, FormatError::Io { .. }), "{err}");
        assert!(err.to_string().contains("missing"), "{err}");
    }
}
