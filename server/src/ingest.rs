//! Upload parsing: PLY, COLMAP models (a tar archive, or the three files separately) and the
//! packed protobuf cloud, into a [`PointCloud`].
//!
//! Only geometry survives: for COLMAP the reconstruction is reduced by
//! [`model::sfm::Reconstruction::to_cloud`] (points, and the centre of an observing camera as
//! each point's viewpoint); image names, keypoints, descriptors, colours and intrinsics are
//! dropped here and never reach the store.

use std::io::Read;

use colabsfm_proto::v1 as pb;
use model::geometry::cloud::PointCloud;
use model::sfm::formats::{colmap, ply, FormatError};
use prost::Message;

use crate::convert;
use crate::error::ApiError;

/// Upload formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UploadFormat {
    Ply,
    ColmapTar,
    Packed,
}

impl UploadFormat {
    /// Parses a format name (`ply`, `colmap`/`colmap-tar`/`tar`, `packed`).
    pub fn from_name(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "ply" => Some(Self::Ply),
            "colmap" | "colmap-tar" | "colmap_tar" | "tar" => Some(Self::ColmapTar),
            "packed" | "protobuf" | "pb" => Some(Self::Packed),
            _ => None,
        }
    }

    pub fn from_pb(f: i32) -> Option<Self> {
        match pb::MapFormat::try_from(f).ok()? {
            pb::MapFormat::Unspecified => None,
            pb::MapFormat::Ply => Some(Self::Ply),
            pb::MapFormat::ColmapTar => Some(Self::ColmapTar),
            pb::MapFormat::Packed => Some(Self::Packed),
        }
    }

    /// Detects PLY (magic) or tar (`ustar` at byte 257).
    pub fn detect(data: &[u8]) -> Option<Self> {
        if data.starts_with(b"ply") {
            Some(Self::Ply)
        } else if data.len() > 262 && &data[257..262] == b"ustar" {
            Some(Self::ColmapTar)
        } else {
            None
        }
    }
}

/// The bytes of an upload.
#[derive(Debug)]
pub enum UploadData {
    /// One file; `format` None: detected.
    Bytes {
        format: Option<UploadFormat>,
        data: Vec<u8>,
    },
    /// Loose files of a COLMAP model (file name, bytes): cameras/images/points3D, .bin or .txt.
    ColmapFiles(Vec<(String, Vec<u8>)>),
}

impl UploadData {
    /// Total bytes.
    pub fn len(&self) -> usize {
        match self {
            UploadData::Bytes { data, .. } => data.len(),
            UploadData::ColmapFiles(f) => f.iter().map(|(_, b)| b.len()).sum(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// SHA-256 (hex) of the bytes, file names and format included, so that two uploads have
    /// one digest only when they are the same upload.
    pub fn digest(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        match self {
            UploadData::Bytes { format, data } => {
                h.update(format!("bytes:{format:?}:{}:", data.len()));
                h.update(data);
            }
            UploadData::ColmapFiles(files) => {
                for (name, bytes) in files {
                    h.update(format!("file:{}:{name}:{}:", name.len(), bytes.len()));
                    h.update(bytes);
                }
            }
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// Why an upload was refused.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("{0}")]
    Format(#[from] FormatError),
    #[error("{0}")]
    Packed(#[from] convert::PackedError),
    #[error("invalid upload: {0}")]
    Invalid(String),
    #[error("map has {got} points, more than limits.max_points = {limit}")]
    TooManyPoints { got: u64, limit: u64 },
    #[error("invalid upload: {0}")]
    Unrepresentable(#[from] crate::store::codec::Unrepresentable),
}

impl From<IngestError> for ApiError {
    fn from(e: IngestError) -> Self {
        match e {
            IngestError::TooManyPoints { .. } => ApiError::TooLarge(e.to_string()),
            IngestError::Packed(convert::PackedError::TooManyPoints { .. }) => {
                ApiError::TooLarge(e.to_string())
            }
            other => ApiError::InvalidArgument(other.to_string()),
        }
    }
}

fn base_name(path: &str) -> &str {
    path.rsplit(['/', '\\']).next().unwrap_or(path)
}

/// Reads a COLMAP model from (name, bytes) files; names are matched on their last component.
/// Exactly one complete model (binary or text) must be present.
fn colmap_from_files(files: &[(String, Vec<u8>)]) -> Result<PointCloud, IngestError> {
    let find = |name: &str| -> Result<Option<&[u8]>, IngestError> {
        let mut hits = files.iter().filter(|(n, _)| base_name(n) == name);
        let first = hits.next();
        if hits.next().is_some() {
            return Err(IngestError::Invalid(format!(
                "more than one {name} in the upload"
            )));
        }
        Ok(first.map(|(_, b)| b.as_slice()))
    };
    let bin = (
        find(colmap::CAMERAS_BIN)?,
        find(colmap::IMAGES_BIN)?,
        find(colmap::POINTS3D_BIN)?,
    );
    let txt = (
        find(colmap::CAMERAS_TXT)?,
        find(colmap::IMAGES_TXT)?,
        find(colmap::POINTS3D_TXT)?,
    );
    let rec = match (bin, txt) {
        ((Some(_), Some(_), Some(_)), (Some(_), Some(_), Some(_))) => {
            return Err(IngestError::Invalid(
                "two complete COLMAP models in the upload (binary and text): send one".into(),
            ))
        }
        ((Some(c), Some(i), Some(p)), _) => colmap::read_binary_bytes(c, i, p)?,
        (_, (Some(c), Some(i), Some(p))) => colmap::read_text_bytes(c, i, p)?,
        _ => {
            let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
            return Err(IngestError::Invalid(format!(
                "not a complete COLMAP model: need cameras, images and points3D as .bin or .txt; got {names:?}"
            )));
        }
    };
    // Every image's camera must be in the model (a reader takes each file on its own).
    if let Some(im) = rec
        .images
        .values()
        .find(|im| !rec.cameras.contains_key(&im.camera_id))
    {
        return Err(IngestError::Invalid(format!(
            "COLMAP model: image {} ({:?}) names camera {}, which the cameras file lacks",
            im.id, im.name, im.camera_id
        )));
    }
    rec.to_cloud().map_err(|source| {
        IngestError::Format(FormatError::Cloud {
            file: "COLMAP model".into(),
            source,
        })
    })
}

/// Extracts the COLMAP model files from a tar archive (in memory, regular files only).
fn untar(data: &[u8]) -> Result<Vec<(String, Vec<u8>)>, IngestError> {
    let mut archive = tar::Archive::new(data);
    let entries = archive
        .entries()
        .map_err(|e| IngestError::Invalid(format!("not a tar archive: {e}")))?;
    let mut files = Vec::new();
    for entry in entries {
        let mut entry =
            entry.map_err(|e| IngestError::Invalid(format!("corrupt tar archive: {e}")))?;
        if !entry.header().entry_type().is_file() {
            continue;
        }
        let path = entry
            .path()
            .map_err(|e| IngestError::Invalid(format!("corrupt tar entry name: {e}")))?
            .to_string_lossy()
            .into_owned();
        if !colmap::is_model_file_name(base_name(&path)) {
            continue;
        }
        // The archive is in memory, so an entry cannot be larger than the upload.
        let size = entry.header().size().unwrap_or(0).min(data.len() as u64) as usize;
        let mut buf = Vec::with_capacity(size);
        entry
            .read_to_end(&mut buf)
            .map_err(|e| IngestError::Invalid(format!("truncated tar entry {path}: {e}")))?;
        files.push((path, buf));
    }
    Ok(files)
}

/// Parses an upload; returns the cloud and the stored format name ("ply", "colmap", "packed").
pub fn parse(
    data: &UploadData,
    max_points: u64,
) -> Result<(PointCloud, &'static str), IngestError> {
    let (cloud, format) = match data {
        UploadData::ColmapFiles(files) => (colmap_from_files(files)?, "colmap"),
        UploadData::Bytes { format, data } => {
            if data.is_empty() {
                return Err(IngestError::Invalid("empty upload".into()));
            }
            let format = format
                .or_else(|| UploadFormat::detect(data))
                .ok_or_else(|| {
                    IngestError::Invalid(
                        "unknown format: not PLY or tar; name the format (ply, colmap, packed)"
                            .into(),
                    )
                })?;
            match format {
                UploadFormat::Ply => (ply::read_ply_bytes(data)?, "ply"),
                UploadFormat::ColmapTar => (colmap_from_files(&untar(data)?)?, "colmap"),
                UploadFormat::Packed => {
                    let msg = pb::PackedCloud::decode(data.as_slice()).map_err(|e| {
                        IngestError::Invalid(format!("not a PackedCloud message: {e}"))
                    })?;
                    (convert::cloud_from_packed(&msg, max_points)?, "packed")
                }
            }
        }
    };
    if cloud.len() as u64 > max_points {
        return Err(IngestError::TooManyPoints {
            got: cloud.len() as u64,
            limit: max_points,
        });
    }
    crate::store::codec::representable(&cloud)?;
    Ok((cloud, format))
}

/// Binary little-endian PLY of a cloud.
pub fn to_ply(cloud: &PointCloud) -> Result<Vec<u8>, ApiError> {
    Ok(ply::write_ply_bytes(
        cloud,
        ply::PlyEncoding::BinaryLittleEndian,
    ))
}

/// Packs files into an in-memory tar archive (for clients and tests).
pub fn tar_files(files: &[(&str, &[u8])]) -> std::io::Result<Vec<u8>> {
    let mut b = tar::Builder::new(Vec::new());
    for (name, data) in files {
        let mut h = tar::Header::new_gnu();
        h.set_size(data.len() as u64);
        h.set_mode(0o644);
        h.set_cksum();
        b.append_data(&mut h, name, *data)?;
    }
    b.into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    /// A COLMAP upload whose images name a camera the cameras file lacks, and one that holds
    /// both a binary and a text model, are refused, naming the problem.
    #[test]
    fn inconsistent_or_double_colmap_uploads_are_refused() {
        let rec = model::dataset::synth::generate(&model::dataset::synth::SynthOptions::small(), 3);
        let bin = colmap::to_binary_bytes(&rec).unwrap();
        let txt = colmap::to_text(&rec).unwrap();
        let ok = vec![
            (colmap::CAMERAS_BIN.to_string(), bin.cameras.clone()),
            (colmap::IMAGES_BIN.to_string(), bin.images.clone()),
            (colmap::POINTS3D_BIN.to_string(), bin.points3d.clone()),
        ];
        assert!(colmap_from_files(&ok).is_ok());
        let mut both = ok.clone();
        both.push((colmap::CAMERAS_TXT.to_string(), txt.cameras.into_bytes()));
        both.push((colmap::IMAGES_TXT.to_string(), txt.images.into_bytes()));
        both.push((colmap::POINTS3D_TXT.to_string(), txt.points3d.into_bytes()));
        let e = colmap_from_files(&both).unwrap_err().to_string();
        assert!(e.contains("two complete COLMAP models"), "{e}");
        let mut no_camera = rec.clone();
        no_camera.cameras.clear();
        let cams = colmap::to_binary_bytes(&no_camera).unwrap().cameras;
        let broken = vec![
            (colmap::CAMERAS_BIN.to_string(), cams),
            (colmap::IMAGES_BIN.to_string(), bin.images),
            (colmap::POINTS3D_BIN.to_string(), bin.points3d),
        ];
        let e = colmap_from_files(&broken).unwrap_err().to_string();
        assert!(e.contains("which the cameras file lacks"), "{e}");
    }

    #[test]
    fn packed_and_detection() {
        let c = PointCloud::without_viewpoints(vec![
            Point3::new(1.0, 2.0, 3.0),
            Point3::new(0.0, 1.0, 0.0),
        ])
        .unwrap();
        let bytes = convert::packed_from_cloud(&c).encode_to_vec();
        let (got, f) = parse(
            &UploadData::Bytes {
                format: Some(UploadFormat::Packed),
                data: bytes.clone(),
            },
            10,
        )
        .unwrap();
        assert_eq!((got, f), (c, "packed"));
        let err = parse(
            &UploadData::Bytes {
                format: Some(UploadFormat::Packed),
                data: bytes,
            },
            1,
        )
        .unwrap_err();
        assert!(matches!(ApiError::from(err), ApiError::TooLarge(_)));
        assert!(parse(
            &UploadData::Bytes {
                format: None,
                data: b"hello".to_vec()
            },
            10
        )
        .is_err());
        assert!(parse(
            &UploadData::Bytes {
                format: None,
                data: vec![]
            },
            10
        )
        .is_err());
        let t = tar_files(&[("sparse/0/points3D.bin", b"xx")]).unwrap();
        assert_eq!(UploadFormat::detect(&t), Some(UploadFormat::ColmapTar));
        // An incomplete model is refused with a clear message.
        let err = parse(
            &UploadData::Bytes {
                format: None,
                data: t,
            },
            10,
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("not a complete COLMAP model"),
            "{err}"
        );
    }
}
