//! Binary encoding of a [`PointCloud`] for the store (lossless, f64).
//!
//! Layout (little-endian): magic `CSFMCLD1` (8 bytes), point count `n` (u64), flags (u8, bit 0 =
//! normals present), then `n` points, `n` viewpoints and, when flagged, `n` normals, each as three
//! f64 (x, y, z). Decoding checks the length exactly and re-validates the cloud's invariants.

use model::geometry::cloud::{CloudError, PointCloud};
use nalgebra::{Point3, Vector3};

const MAGIC: &[u8; 8] = b"CSFMCLD1";
const HEADER: usize = 8 + 8 + 1;

/// Why a stored blob is not a cloud.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("not a colabsfm cloud blob (bad magic)")]
    BadMagic,
    #[error("cloud blob has {got} bytes, expected {expected}")]
    Length { got: usize, expected: usize },
    #[error("invalid cloud in blob: {0}")]
    Cloud(#[from] CloudError),
}

/// Encodes the cloud.
pub fn encode(cloud: &PointCloud) -> Vec<u8> {
    let n = cloud.len();
    let normals = cloud.normals();
    let per = if normals.is_some() { 9 } else { 6 };
    let mut out = Vec::with_capacity(HEADER + n * per * 8);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(n as u64).to_le_bytes());
    out.push(u8::from(normals.is_some()));
    for p in cloud.points().iter().chain(cloud.viewpoints()) {
        for c in p.iter() {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    if let Some(ns) = normals {
        for v in ns {
            for c in v.iter() {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    out
}

fn read_f64s(bytes: &[u8]) -> Vec<[f64; 3]> {
    bytes
        .chunks_exact(24)
        .map(|c| {
            let f = |i: usize| {
                let mut b = [0u8; 8];
                b.copy_from_slice(&c[i * 8..i * 8 + 8]);
                f64::from_le_bytes(b)
            };
            [f(0), f(1), f(2)]
        })
        .collect()
}

/// Decodes a blob written by [`encode`].
pub fn decode(blob: &[u8]) -> Result<PointCloud, CodecError> {
    if blob.len() < HEADER || &blob[..8] != MAGIC {
        return Err(CodecError::BadMagic);
    }
    let mut nb = [0u8; 8];
    nb.copy_from_slice(&blob[8..16]);
    let n = usize::try_from(u64::from_le_bytes(nb)).map_err(|_| CodecError::BadMagic)?;
    let has_normals = blob[16] & 1 == 1;
    let per: usize = if has_normals { 9 } else { 6 };
    let expected = n
        .checked_mul(per * 8)
        .and_then(|b| b.checked_add(HEADER))
        .ok_or(CodecError::Length {
            got: blob.len(),
            expected: usize::MAX,
        })?;
    if blob.len() != expected {
        return Err(CodecError::Length {
            got: blob.len(),
            expected,
        });
    }
    let body = &blob[HEADER..];
    let points = read_f64s(&body[..n * 24])
        .into_iter()
        .map(Point3::from)
        .collect();
    let viewpoints = read_f64s(&body[n * 24..n * 48])
        .into_iter()
        .map(Point3::from)
        .collect();
    let normals = has_normals.then(|| {
        read_f64s(&body[n * 48..n * 72])
            .into_iter()
            .map(Vector3::from)
            .collect()
    });
    Ok(PointCloud::new(points, viewpoints, normals)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_rejects_truncation() {
        let p = vec![Point3::new(1.0, 2.0, 3.0), Point3::new(-1.5, 0.25, 1e-9)];
        let v = vec![Point3::new(0.0, 0.0, 0.0), Point3::new(5.0, 5.0, 5.0)];
        let n = vec![Vector3::x(), Vector3::z()];
        for normals in [None, Some(n)] {
            let c = PointCloud::new(p.clone(), v.clone(), normals).unwrap();
            let blob = encode(&c);
            assert_eq!(decode(&blob).unwrap(), c);
            assert!(matches!(
                decode(&blob[..blob.len() - 1]),
                Err(CodecError::Length { .. })
            ));
        }
        assert!(matches!(
            decode(b"nonsense-bytes-here"),
            Err(CodecError::BadMagic)
        ));
    }
}
