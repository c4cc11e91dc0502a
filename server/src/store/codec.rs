//! Binary encoding of a [`PointCloud`] for the store.
//!
//! [`encode`] writes version 2; [`decode`] reads both versions, so blobs written before
//! version 2 stay readable (the store never rewrites them; a re-upload writes version 2).
//!
//! **Version 2** (`CSFMCLD2`, compact, lossy in a bounded way). An uncompressed header —
//! magic (8 bytes), point count `n` (u32), distinct-viewpoint count `m` (u32), flags (u8:
//! bit 0 normals present, bit 1 every viewpoint is its own point, i.e. unknown) — then one
//! zstd frame holding, little-endian:
//! - `origin`: the centre of the points' bounding box, three f64 (zero when every coordinate is
//!   an f32 value already, e.g. a float PLY: such points are stored exactly);
//! - unless flag bit 1: the `m` distinct viewpoints, three f64 each (exact; a map has one per
//!   camera, not per point), then each point's viewpoint index, 1, 2 or 4 bytes as `m` needs;
//! - the points as f32 offsets from `origin` (x, y, z);
//! - with normals: each normal octahedron-encoded as two i16.
//!
//! Every array is byte-shuffled (byte 0 of all elements, then byte 1, …) before compression,
//! which lets zstd find the slowly varying high bytes of neighbouring coordinates. Error
//! bounds: a point moves by at most `half_extent · 2⁻²⁴` per axis (f32 rounding of an offset
//! no larger than half the bounding box); a normal by at most ~0.01°; viewpoints are exact.
//! On SfM maps this stores 11–13 bytes per point, against 48 in version 1
//! (`colabsfm bench codec`).
//!
//! **Version 1** (`CSFMCLD1`, lossless): magic, `n` (u64), flags (u8, bit 0 = normals), then
//! `n` points, `n` viewpoints and, when flagged, `n` normals, each as three f64.
//!
//! Decoding checks every length exactly and re-validates the cloud's invariants.

use std::collections::HashMap;

use model::geometry::cloud::{CloudError, PointCloud};
use model::registration::prepare::Prepared;
use nalgebra::{Point3, Vector3};

const MAGIC_V1: &[u8; 8] = b"CSFMCLD1";
const MAGIC_V2: &[u8; 8] = b"CSFMCLD2";
const HEADER_V1: usize = 8 + 8 + 1;
const HEADER_V2: usize = 8 + 4 + 4 + 1;
const NORMALS: u8 = 1;
const OWN_VIEWPOINTS: u8 = 2;
/// zstd level of version 2: 3 (zstd's default) compresses a map in about a millisecond.
const LEVEL: i32 = 3;

/// Why a stored blob is not a cloud.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("not a colabsfm cloud blob (bad magic)")]
    BadMagic,
    #[error("cloud blob has {got} bytes, expected {expected}")]
    Length { got: usize, expected: usize },
    #[error("cloud blob does not decompress: {0}")]
    Compression(String),
    #[error("cloud blob is inconsistent: {0}")]
    Inconsistent(String),
    #[error("invalid cloud in blob: {0}")]
    Cloud(#[from] CloudError),
}

/// A point that version 2 cannot hold within its stated error bound.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "vertex {index} ({x:e}, {y:e}, {z:e}) cannot be stored within the store's precision: \
     coordinates must stay within ±{MAX_COORDINATE:e} and a cloud's extent must not be so small \
     that its points collapse (32-bit offsets from the bounding box's centre, error at most \
     2^-23 of the largest half-extent)"
)]
pub struct Unrepresentable {
    /// Index of the first offending point (the order of the upload's vertices / 3D points).
    pub index: usize,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// The largest coordinate magnitude a stored cloud may have (map units): 1e30, far beyond any
/// map (the Earth's ECEF radius is ~6.4e6 m) and well inside f32's range, so an offset from the
/// bounding box's centre never overflows.
pub const MAX_COORDINATE: f64 = 1e30;

/// Whether every coordinate is an f32 value already (stored exactly, with origin 0).
fn all_f32(points: &[Point3<f64>]) -> bool {
    points
        .iter()
        .all(|p| p.iter().all(|&c| f64::from(c as f32) == c))
}

/// The per-axis minimum and maximum of `points` (±infinity for none).
fn bounding_box(points: &[Point3<f64>]) -> ([f64; 3], [f64; 3]) {
    points.iter().fold(
        ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
        |(mut lo, mut hi), p| {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
            (lo, hi)
        },
    )
}

/// The midpoint of `lo` and `hi`, without overflowing for values near `f64::MAX`.
fn centre(lo: f64, hi: f64) -> f64 {
    0.5 * lo + 0.5 * hi
}

/// Checks that [`encode`] keeps every point of `cloud` within version 2's stated error bound
/// (module docs), so that what is stored reads back as the same cloud: the first point that it
/// would not keep is the error. Refused: a coordinate beyond ±[`MAX_COORDINATE`] (its offset
/// would overflow f32, or lose all precision), and a cloud whose offsets underflow f32 (an
/// extent of ~1e-38 or less: the points would read back as one). O(n), no allocation.
pub fn representable(cloud: &PointCloud) -> Result<(), Unrepresentable> {
    let points = cloud.points();
    let bad = |i: usize| {
        let p = points[i];
        Unrepresentable {
            index: i,
            x: p.x,
            y: p.y,
            z: p.z,
        }
    };
    if let Some(i) = points
        .iter()
        .position(|p| p.iter().any(|c| c.abs() > MAX_COORDINATE))
    {
        return Err(bad(i));
    }
    if all_f32(points) {
        return Ok(()); // stored exactly
    }
    let (lo, hi) = bounding_box(points);
    let origin: [f64; 3] = std::array::from_fn(|a| centre(lo[a], hi[a]));
    let half = (0..3)
        .map(|a| 0.5 * hi[a] - 0.5 * lo[a])
        .fold(0.0_f64, f64::max);
    let tolerance = half * f64::powi(2.0, -23);
    match points.iter().position(|p| {
        (0..3).any(|a| {
            let offset = p[a] - origin[a];
            let stored = f64::from(offset as f32);
            !(stored.is_finite() && (stored - offset).abs() <= tolerance)
        })
    }) {
        Some(i) => Err(bad(i)),
        None => Ok(()),
    }
}

/// Encodes the cloud as version 2. Clouds of more than `u32::MAX` points or distinct
/// viewpoints (beyond any configurable limit) fall back to version 1.
pub fn encode(cloud: &PointCloud) -> Vec<u8> {
    encode_v2(cloud).unwrap_or_else(|| encode_v1(cloud))
}

/// Encodes the cloud as version 1 (lossless, 48 or 72 bytes per point): what the store wrote
/// before version 2, kept for benchmarks and for the tests that old blobs stay readable.
pub fn encode_v1(cloud: &PointCloud) -> Vec<u8> {
    let n = cloud.len();
    let normals = cloud.normals();
    let per = if normals.is_some() { 9 } else { 6 };
    let mut out = Vec::with_capacity(HEADER_V1 + n * per * 8);
    out.extend_from_slice(MAGIC_V1);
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

/// Bytes per viewpoint index for `m` distinct viewpoints.
fn index_width(m: usize) -> usize {
    match m {
        0..=256 => 1,
        257..=65_536 => 2,
        _ => 4,
    }
}

/// Byte `k` of every `width`-byte element, for k = 0..width, concatenated.
fn shuffled(bytes: &[u8], width: usize) -> Vec<u8> {
    let n = bytes.len() / width;
    let mut out = vec![0u8; bytes.len()];
    for (i, element) in bytes.chunks_exact(width).enumerate() {
        for (k, b) in element.iter().enumerate() {
            out[k * n + i] = *b;
        }
    }
    out
}

/// Inverse of [`shuffled`].
fn unshuffled(planes: &[u8], width: usize) -> Vec<u8> {
    let n = planes.len() / width;
    let mut out = vec![0u8; planes.len()];
    for k in 0..width {
        for i in 0..n {
            out[i * width + k] = planes[k * n + i];
        }
    }
    out
}

/// Octahedral encoding of a unit vector as two signed 16-bit values.
fn octahedron(v: &Vector3<f64>) -> [i16; 2] {
    let l1 = v.x.abs() + v.y.abs() + v.z.abs();
    let (mut x, mut y) = if l1 > 0.0 {
        (v.x / l1, v.y / l1)
    } else {
        (0.0, 0.0)
    };
    if v.z < 0.0 {
        let (ox, oy) = (x, y);
        x = (1.0 - oy.abs()) * sign(ox);
        y = (1.0 - ox.abs()) * sign(oy);
    }
    let q = |c: f64| (c.clamp(-1.0, 1.0) * 32767.0).round() as i16;
    [q(x), q(y)]
}

fn from_octahedron([qx, qy]: [i16; 2]) -> Vector3<f64> {
    let (x, y) = (f64::from(qx) / 32767.0, f64::from(qy) / 32767.0);
    let z = 1.0 - x.abs() - y.abs();
    let (x, y) = if z < 0.0 {
        ((1.0 - y.abs()) * sign(x), (1.0 - x.abs()) * sign(y))
    } else {
        (x, y)
    };
    let v = Vector3::new(x, y, z);
    let norm = v.norm();
    if norm > 0.0 {
        v / norm
    } else {
        Vector3::z()
    }
}

/// Normals as octahedron pairs ([`octahedron`]), byte-shuffled.
fn encode_normals(normals: &[Vector3<f64>]) -> Vec<u8> {
    let bytes: Vec<u8> = normals
        .iter()
        .flat_map(|v| octahedron(v).into_iter().flat_map(i16::to_le_bytes))
        .collect();
    shuffled(&bytes, 2)
}

/// Inverse of [`encode_normals`] (4 bytes per normal).
fn decode_normals(planes: &[u8]) -> Vec<Vector3<f64>> {
    unshuffled(planes, 2)
        .chunks_exact(4)
        .map(|c| {
            from_octahedron([
                i16::from_le_bytes([c[0], c[1]]),
                i16::from_le_bytes([c[2], c[3]]),
            ])
        })
        .collect()
}

/// The decompressed size a zstd frame declares in its header (nothing is decompressed).
fn frame_size(body: &[u8]) -> Result<usize, CodecError> {
    match zstd::zstd_safe::get_frame_content_size(body) {
        Ok(Some(size)) => Ok(usize::try_from(size).unwrap_or(usize::MAX)),
        Ok(None) => Err(CodecError::Compression(
            "frame without a content size".into(),
        )),
        Err(e) => Err(CodecError::Compression(format!("{e:?}"))),
    }
}

/// Decompresses a frame that must hold exactly `size` bytes (at most `size` are allocated).
fn decompress(body: &[u8], size: usize) -> Result<Vec<u8>, CodecError> {
    let payload =
        zstd::bulk::decompress(body, size).map_err(|e| CodecError::Compression(e.to_string()))?;
    if payload.len() != size {
        return Err(CodecError::Length {
            got: payload.len(),
            expected: size,
        });
    }
    Ok(payload)
}

fn sign(c: f64) -> f64 {
    if c < 0.0 {
        -1.0
    } else {
        1.0
    }
}

fn encode_v2(cloud: &PointCloud) -> Option<Vec<u8>> {
    let n = cloud.len();
    let points = cloud.points();
    let own = cloud.viewpoints().iter().zip(points).all(|(v, p)| v == p);
    // Distinct viewpoints by bit pattern, in first-seen order.
    let mut table: Vec<Point3<f64>> = Vec::new();
    let mut indices: Vec<u32> = Vec::new();
    if !own {
        let mut seen: HashMap<[u64; 3], u32> = HashMap::new();
        indices.reserve(n);
        for v in cloud.viewpoints() {
            let key = [v.x.to_bits(), v.y.to_bits(), v.z.to_bits()];
            let next = u32::try_from(table.len()).ok()?;
            let k = *seen.entry(key).or_insert_with(|| {
                table.push(*v);
                next
            });
            indices.push(k);
        }
    }
    // Coordinates that are all f32 values already (a float PLY) are stored as they are, exactly;
    // others as f32 offsets from the bounding box's centre.
    let origin: [f64; 3] = if all_f32(points) {
        [0.0; 3]
    } else {
        let (lo, hi) = bounding_box(points);
        std::array::from_fn(|a| centre(lo[a], hi[a]))
    };
    let mut payload = Vec::with_capacity(24 + 24 * table.len() + 18 * n);
    for c in origin {
        payload.extend_from_slice(&c.to_le_bytes());
    }
    for v in &table {
        for c in v.iter() {
            payload.extend_from_slice(&c.to_le_bytes());
        }
    }
    if !own {
        let w = index_width(table.len());
        let bytes: Vec<u8> = indices
            .iter()
            .flat_map(|k| k.to_le_bytes()[..w].to_vec())
            .collect();
        payload.extend(shuffled(&bytes, w));
    }
    let offsets: Vec<u8> = points
        .iter()
        .flat_map(|p| (0..3).flat_map(move |a| ((p[a] - origin[a]) as f32).to_le_bytes()))
        .collect();
    payload.extend(shuffled(&offsets, 4));
    if let Some(normals) = cloud.normals() {
        payload.extend(encode_normals(normals));
    }
    let body = zstd::bulk::compress(&payload, LEVEL).ok()?;
    let mut out = Vec::with_capacity(HEADER_V2 + body.len());
    out.extend_from_slice(MAGIC_V2);
    out.extend_from_slice(&u32::try_from(n).ok()?.to_le_bytes());
    out.extend_from_slice(&u32::try_from(table.len()).ok()?.to_le_bytes());
    out.push(
        if cloud.normals().is_some() {
            NORMALS
        } else {
            0
        } | if own { OWN_VIEWPOINTS } else { 0 },
    );
    out.extend_from_slice(&body);
    Some(out)
}

/// The little-endian f64 at byte `i` of `bytes`.
fn f64_at(bytes: &[u8], i: usize) -> f64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&bytes[i..i + 8]);
    f64::from_le_bytes(b)
}

fn read_f64s(bytes: &[u8]) -> Vec<[f64; 3]> {
    bytes
        .chunks_exact(24)
        .map(|c| [f64_at(c, 0), f64_at(c, 8), f64_at(c, 16)])
        .collect()
}

/// Decodes a blob written by [`encode`] (version 2) or [`encode_v1`].
pub fn decode(blob: &[u8]) -> Result<PointCloud, CodecError> {
    match blob.get(..8) {
        Some(m) if m == MAGIC_V2 => decode_v2(blob),
        Some(m) if m == MAGIC_V1 => decode_v1(blob),
        _ => Err(CodecError::BadMagic),
    }
}

fn decode_v1(blob: &[u8]) -> Result<PointCloud, CodecError> {
    if blob.len() < HEADER_V1 {
        return Err(CodecError::BadMagic);
    }
    let mut nb = [0u8; 8];
    nb.copy_from_slice(&blob[8..16]);
    let n = usize::try_from(u64::from_le_bytes(nb)).map_err(|_| CodecError::BadMagic)?;
    let has_normals = blob[16] & 1 == 1;
    let per: usize = if has_normals { 9 } else { 6 };
    let expected = n
        .checked_mul(per * 8)
        .and_then(|b| b.checked_add(HEADER_V1))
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
    let body = &blob[HEADER_V1..];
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

fn decode_v2(blob: &[u8]) -> Result<PointCloud, CodecError> {
    if blob.len() < HEADER_V2 {
        return Err(CodecError::Length {
            got: blob.len(),
            expected: HEADER_V2,
        });
    }
    let u32_at = |i: usize| {
        let mut b = [0u8; 4];
        b.copy_from_slice(&blob[i..i + 4]);
        u32::from_le_bytes(b) as usize
    };
    let (n, m, flags) = (u32_at(8), u32_at(12), blob[16]);
    if flags & !(NORMALS | OWN_VIEWPOINTS) != 0 {
        return Err(CodecError::Inconsistent(format!(
            "unknown flags {flags:#x}"
        )));
    }
    let (has_normals, own) = (flags & NORMALS != 0, flags & OWN_VIEWPOINTS != 0);
    if own && m != 0 {
        return Err(CodecError::Inconsistent(format!(
            "{m} viewpoints stored for a cloud whose viewpoints are its points"
        )));
    }
    if !own && (m == 0 || m > n) {
        return Err(CodecError::Inconsistent(format!(
            "{m} distinct viewpoints for {n} points"
        )));
    }
    let w = if own { 0 } else { index_width(m) };
    let per_point = 12 + w + if has_normals { 4 } else { 0 };
    let expected = n
        .checked_mul(per_point)
        .and_then(|b| b.checked_add(24 + 24 * m))
        .ok_or_else(|| CodecError::Inconsistent(format!("{n} points overflow")))?;
    let body = &blob[HEADER_V2..];
    // The frame must declare exactly the size the header implies, before anything is allocated.
    let size = frame_size(body)?;
    if size != expected {
        return Err(CodecError::Length {
            got: size,
            expected,
        });
    }
    let payload = decompress(body, expected)?;
    let origin = [
        f64_at(&payload, 0),
        f64_at(&payload, 8),
        f64_at(&payload, 16),
    ];
    let mut at = 24;
    let table: Vec<Point3<f64>> = read_f64s(&payload[at..at + 24 * m])
        .into_iter()
        .map(Point3::from)
        .collect();
    at += 24 * m;
    let indices: Vec<usize> = if own {
        Vec::new()
    } else {
        let bytes = unshuffled(&payload[at..at + w * n], w);
        at += w * n;
        bytes
            .chunks_exact(w)
            .map(|c| {
                let mut b = [0u8; 4];
                b[..w].copy_from_slice(c);
                u32::from_le_bytes(b) as usize
            })
            .collect()
    };
    let offsets = unshuffled(&payload[at..at + 12 * n], 4);
    at += 12 * n;
    let points: Vec<Point3<f64>> = offsets
        .chunks_exact(12)
        .map(|c| {
            let f = |a: usize| {
                let mut b = [0u8; 4];
                b.copy_from_slice(&c[a * 4..a * 4 + 4]);
                origin[a] + f64::from(f32::from_le_bytes(b))
            };
            Point3::new(f(0), f(1), f(2))
        })
        .collect();
    let viewpoints = if own {
        points.clone()
    } else {
        indices
            .iter()
            .map(|&k| {
                table
                    .get(k)
                    .copied()
                    .ok_or_else(|| CodecError::Inconsistent(format!("viewpoint index {k} of {m}")))
            })
            .collect::<Result<Vec<_>, _>>()?
    };
    let normals = has_normals.then(|| decode_normals(&payload[at..at + 4 * n]));
    Ok(PointCloud::new(points, viewpoints, normals)?)
}

/// Magic of an encoded prepared cache ([`encode_prepared`]).
const MAGIC_PREPARED: &[u8; 8] = b"CSFMPRP1";

/// Encodes a map's prepared form relative to the map's stored cloud: its prepared points and
/// viewpoints are the stored points at `input_indices`, so only the indices (u32), the normals
/// (octahedron, two i16), the centroid and the unit are kept — magic `CSFMPRP1`, then one zstd
/// frame of: centroid (three f64), unit (f64), count `k` (u32), `k` indices, `k` normals, each
/// array byte-shuffled. About 2–5 bytes per prepared point. `None` when the prepared cloud has
/// no normals or more than `u32::MAX` points (the caller then keeps no cache).
pub fn encode_prepared(prepared: &Prepared) -> Option<Vec<u8>> {
    let normals = prepared.cloud.normals()?;
    let k = u32::try_from(prepared.input_indices.len()).ok()?;
    let mut payload = Vec::with_capacity(36 + 8 * normals.len());
    for c in prepared.centroid.iter() {
        payload.extend_from_slice(&c.to_le_bytes());
    }
    payload.extend_from_slice(&prepared.unit.to_le_bytes());
    payload.extend_from_slice(&k.to_le_bytes());
    let mut indices = Vec::with_capacity(4 * k as usize);
    for &i in &prepared.input_indices {
        indices.extend_from_slice(&u32::try_from(i).ok()?.to_le_bytes());
    }
    payload.extend(shuffled(&indices, 4));
    payload.extend(encode_normals(normals));
    let body = zstd::bulk::compress(&payload, LEVEL).ok()?;
    let mut out = Vec::with_capacity(8 + body.len());
    out.extend_from_slice(MAGIC_PREPARED);
    out.extend_from_slice(&body);
    Some(out)
}

/// Whether `blob` was written by [`encode_prepared`] (rather than an older JSON cache).
pub fn is_encoded_prepared(blob: &[u8]) -> bool {
    blob.starts_with(MAGIC_PREPARED)
}

/// Decodes [`encode_prepared`]'s blob against the map's stored `cloud`; errors when it does not
/// fit that cloud (an index out of range) or is malformed.
pub fn decode_prepared(blob: &[u8], cloud: &PointCloud) -> Result<Prepared, CodecError> {
    let body = blob
        .strip_prefix(MAGIC_PREPARED.as_slice())
        .ok_or(CodecError::BadMagic)?;
    // At most one index and one normal per stored point.
    let limit = 36 + 8 * cloud.len();
    let size = frame_size(body)?;
    if size > limit || size < 36 || (size - 36) % 8 != 0 {
        return Err(CodecError::Length {
            got: size,
            expected: limit,
        });
    }
    let payload = decompress(body, size)?;
    let centroid = Point3::new(
        f64_at(&payload, 0),
        f64_at(&payload, 8),
        f64_at(&payload, 16),
    );
    let unit = f64_at(&payload, 24);
    let mut kb = [0u8; 4];
    kb.copy_from_slice(&payload[32..36]);
    let k = u32::from_le_bytes(kb) as usize;
    if 36 + 8 * k != size {
        return Err(CodecError::Length {
            got: size,
            expected: 36 + 8 * k,
        });
    }
    if !(unit.is_finite() && unit > 0.0 && centroid.iter().all(|c| c.is_finite())) {
        return Err(CodecError::Inconsistent(format!(
            "unit {unit}, centroid {centroid}"
        )));
    }
    let input_indices: Vec<usize> = unshuffled(&payload[36..36 + 4 * k], 4)
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as usize)
        .collect();
    if let Some(&bad) = input_indices.iter().find(|&&i| i >= cloud.len()) {
        return Err(CodecError::Inconsistent(format!(
            "prepared index {bad} of a map of {} points",
            cloud.len()
        )));
    }
    let normals = decode_normals(&payload[36 + 4 * k..]);
    let sub = cloud.select(&input_indices).with_normals(normals)?;
    Ok(Prepared {
        cloud: sub,
        input_indices,
        centroid,
        unit,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// An SfM-like map: `n` points on a wavy surface far from the origin, each seen from one of
    /// `cameras` camera centres, optionally with unit normals.
    fn map(n: usize, cameras: usize, normals: bool, seed: u64) -> PointCloud {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let offset = Vector3::new(4.0e5, -2.0e3, 35.0);
        let centres: Vec<Point3<f64>> = (0..cameras)
            .map(|k| Point3::new(k as f64 * 0.3, -4.0, 1.5) + offset)
            .collect();
        let points: Vec<Point3<f64>> = (0..n)
            .map(|_| {
                let (x, y): (f64, f64) = (rng.random_range(-6.0..6.0), rng.random_range(-3.0..3.0));
                Point3::new(x, y, 0.4 * (x * 1.3).sin() * y.cos()) + offset
            })
            .collect();
        let viewpoints = (0..n)
            .map(|_| centres[rng.random_range(0..cameras)])
            .collect();
        let normals = normals.then(|| {
            (0..n)
                .map(|_| {
                    Vector3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                    )
                    .normalize()
                })
                .collect()
        });
        PointCloud::new(points, viewpoints, normals).unwrap()
    }

    /// Largest half-extent of the points' bounding box.
    fn half_extent(c: &PointCloud) -> f64 {
        (0..3)
            .map(|a| {
                let (lo, hi) = c.points().iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
                    (lo.min(p[a]), hi.max(p[a]))
                });
                0.5 * (hi - lo)
            })
            .fold(0.0, f64::max)
    }

    fn assert_close(c: &PointCloud, d: &PointCloud) {
        assert_eq!(c.len(), d.len());
        let bound = half_extent(c) * 2f64.powi(-24) * 1.000_001;
        for (p, q) in c.points().iter().zip(d.points()) {
            for a in 0..3 {
                assert!((p[a] - q[a]).abs() <= bound, "{p} vs {q}, bound {bound}");
            }
        }
        assert_eq!(c.viewpoints(), d.viewpoints(), "viewpoints are exact");
        match (c.normals(), d.normals()) {
            (None, None) => {}
            (Some(a), Some(b)) => {
                for (u, v) in a.iter().zip(b) {
                    let deg = u.dot(v).clamp(-1.0, 1.0).acos().to_degrees();
                    assert!(deg < 0.01, "normal off by {deg}°");
                }
            }
            _ => panic!("normals lost or invented"),
        }
    }

    /// `map(3000, 20, ..)` scaled about the origin by `factor`, plus a far vertex if given.
    fn scaled(factor: f64, far: Option<f64>) -> PointCloud {
        let c = map(3000, 20, false, 9);
        let mut points: Vec<Point3<f64>> = c.points().iter().map(|p| p * factor).collect();
        let mut viewpoints: Vec<Point3<f64>> = c.viewpoints().iter().map(|p| p * factor).collect();
        if let Some(x) = far {
            points[1234] = Point3::new(x, 0.5, 0.5);
            viewpoints[1234] = Point3::new(0.0, 0.0, 0.0);
        }
        PointCloud::new(points, viewpoints, None).unwrap()
    }

    /// A coordinate beyond ±1e30 (the f64 values 1e39, 1e300, ±1.7e308 of a double PLY) and a
    /// cloud whose extent underflows f32 offsets (1e-50, 1e-300 of a map) are refused, naming
    /// the first vertex the encoder would not keep; ordinary maps at any realistic scale pass,
    /// and what passes reads back within the bound.
    #[test]
    fn only_clouds_the_encoder_keeps_are_representable() {
        for x in [1e39, 1e300, 1.7e308, -1.7e308] {
            let err = representable(&scaled(1.0, Some(x))).unwrap_err();
            assert_eq!(err.index, 1234, "{x}");
            assert!(err.to_string().starts_with("vertex 1234 "), "{err}");
        }
        for factor in [1e-50, 1e-300] {
            let c = scaled(factor, None);
            let err = representable(&c).unwrap_err();
            assert!(err.to_string().contains("collapse"), "{err}");
            // What the check refuses is exactly what would collapse.
            let back = decode(&encode(&c)).unwrap();
            let distinct: std::collections::HashSet<[u64; 3]> = back
                .points()
                .iter()
                .map(|p| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()])
                .collect();
            assert!(distinct.len() < 10, "{factor}: {} distinct", distinct.len());
        }
        for factor in [1e-20, 1e-6, 1.0, 1e6, 1e20] {
            let c = scaled(factor, None);
            representable(&c).unwrap_or_else(|e| panic!("{factor}: {e}"));
            assert_close(&c, &decode(&encode(&c)).unwrap());
        }
        representable(&scaled(1.0, Some(9.9e29))).unwrap();
    }

    #[test]
    fn version_2_roundtrips_within_its_error_bounds() {
        for (n, cameras, normals) in [
            (1, 1, false),
            (3000, 20, false),
            (2000, 300, true),
            (500, 1, true),
        ] {
            let c = map(n, cameras, normals, n as u64);
            let blob = encode(&c);
            assert_eq!(&blob[..8], MAGIC_V2);
            assert_close(&c, &decode(&blob).unwrap());
        }
    }

    #[test]
    fn a_prepared_cache_decodes_against_its_map() {
        use model::registration::prepare::{prepare, PrepareOptions};
        let c = decode(&encode(&map(3000, 12, false, 8))).unwrap();
        let opts = PrepareOptions {
            max_points: 1000,
            ..PrepareOptions::default()
        };
        let p = prepare(&c, &opts).unwrap();
        let blob = encode_prepared(&p).unwrap();
        assert!(is_encoded_prepared(&blob));
        assert!(blob.len() < 6 * p.cloud.len(), "{} bytes", blob.len());
        let q = decode_prepared(&blob, &c).unwrap();
        assert_eq!(q.input_indices, p.input_indices);
        assert_eq!(q.cloud.points(), p.cloud.points());
        assert_eq!(q.cloud.viewpoints(), p.cloud.viewpoints());
        assert_eq!((q.centroid, q.unit), (p.centroid, p.unit));
        for (u, v) in q
            .cloud
            .normals()
            .unwrap()
            .iter()
            .zip(p.cloud.normals().unwrap())
        {
            assert!(u.dot(v).clamp(-1.0, 1.0).acos().to_degrees() < 0.01);
        }
        // Against a smaller map, or truncated, it is an error.
        let small = c.select(&(0..500).collect::<Vec<_>>());
        assert!(decode_prepared(&blob, &small).is_err());
        for len in (0..blob.len()).step_by(5) {
            assert!(decode_prepared(&blob[..len], &c).is_err());
        }
    }

    #[test]
    fn float_coordinates_are_stored_exactly() {
        let c = map(700, 6, false, 4);
        let points = c
            .points()
            .iter()
            .map(|p| p.map(|x| f64::from(x as f32)))
            .collect();
        let c = PointCloud::new(points, c.viewpoints().to_vec(), None).unwrap();
        assert_eq!(decode(&encode(&c)).unwrap(), c);
    }

    #[test]
    fn version_1_blobs_stay_readable_exactly() {
        for normals in [false, true] {
            let c = map(400, 7, normals, 3);
            let blob = encode_v1(&c);
            assert_eq!(&blob[..8], MAGIC_V1);
            assert_eq!(blob.len(), HEADER_V1 + 400 * if normals { 72 } else { 48 });
            assert_eq!(decode(&blob).unwrap(), c);
        }
    }

    #[test]
    fn unknown_viewpoints_are_stored_once() {
        let c = map(800, 5, false, 9);
        let c = PointCloud::without_viewpoints(c.points().to_vec()).unwrap();
        let blob = encode(&c);
        assert_eq!(blob[16], OWN_VIEWPOINTS);
        let d = decode(&blob).unwrap();
        assert_eq!(d.points(), d.viewpoints());
        let bound = half_extent(&c) * 2f64.powi(-24) * 1.000_001;
        for (p, q) in c.points().iter().zip(d.points()) {
            assert!((p - q).amax() <= bound);
        }
        assert!(blob.len() < 800 * 13, "{} bytes", blob.len());
    }

    #[test]
    fn an_sfm_like_map_costs_at_most_16_bytes_per_point() {
        let c = map(3000, 20, false, 1);
        let per_point = encode(&c).len() as f64 / 3000.0;
        assert!(per_point <= 16.0, "{per_point:.1} bytes per point");
        assert!(encode_v1(&c).len() as f64 / 3000.0 > 48.0);
    }

    #[test]
    fn truncated_or_corrupted_blobs_are_errors_not_panics() {
        let c = map(300, 4, true, 5);
        for blob in [encode(&c), encode_v1(&c)] {
            for len in (0..blob.len()).step_by(7) {
                assert!(
                    decode(&blob[..len]).is_err(),
                    "prefix of {len} bytes decoded"
                );
            }
            let mut rng = ChaCha8Rng::seed_from_u64(11);
            for _ in 0..300 {
                let mut bad = blob.clone();
                let i = rng.random_range(8..bad.len());
                bad[i] ^= 1 << rng.random_range(0..8);
                // A flipped bit may still decode (e.g. in a coordinate); it must never panic.
                let _ = decode(&bad);
            }
        }
        // A header that claims more points than the frame holds.
        let mut bad = encode(&c);
        bad[8..12].copy_from_slice(&301u32.to_le_bytes());
        assert!(matches!(decode(&bad), Err(CodecError::Length { .. })));
        assert!(matches!(
            decode(b"nonsense-bytes-here"),
            Err(CodecError::BadMagic)
        ));
    }
}
