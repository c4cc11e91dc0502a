//! Hostile input for every reader: truncations at every length, seeded random byte flips,
//! random bytes, and huge counts planted at every offset. Readers must return `Ok` or `Err`,
//! never panic, and never allocate from an unchecked count (a 2⁶⁰ count that drove an
//! allocation would abort the process).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use model::sfm::formats::{colmap, ply, FormatError};
use model::PointCloud;
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A reader under test, as a function of the (possibly corrupted) file's bytes.
type ReadFn = Box<dyn Fn(&[u8]) -> Result<(), FormatError>>;

/// One reader under test: a name and a function of the (possibly corrupted) file.
struct Target {
    name: String,
    valid: Vec<u8>,
    read: ReadFn,
    /// Binary formats with a trailing-bytes check: every strict prefix must be refused.
    prefixes_fail: bool,
    /// The file name errors must mention.
    label: &'static str,
}

fn targets() -> Vec<Target> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/formats/text_model");
    let rec = colmap::read_model(&dir).expect("fixture reads");
    let bin = colmap::to_binary_bytes(&rec).expect("binary");
    let txt = colmap::to_text(&rec).expect("text");
    let mut out = Vec::new();

    let (c, i, p) = (
        bin.cameras.clone(),
        bin.images.clone(),
        bin.points3d.clone(),
    );
    let (i2, p2) = (i.clone(), p.clone());
    out.push(Target {
        name: "cameras.bin".into(),
        valid: c.clone(),
        read: Box::new(move |d| colmap::read_binary_bytes(d, &i2, &p2).map(drop)),
        prefixes_fail: true,
        label: "cameras.bin",
    });
    let (c2, p2) = (c.clone(), p.clone());
    out.push(Target {
        name: "images.bin".into(),
        valid: i.clone(),
        read: Box::new(move |d| colmap::read_binary_bytes(&c2, d, &p2).map(drop)),
        prefixes_fail: true,
        label: "images.bin",
    });
    let (c2, i2) = (c, i);
    out.push(Target {
        name: "points3D.bin".into(),
        valid: p,
        read: Box::new(move |d| colmap::read_binary_bytes(&c2, &i2, d).map(drop)),
        prefixes_fail: true,
        label: "points3D.bin",
    });

    let (c, i, p) = (
        txt.cameras.into_bytes(),
        txt.images.into_bytes(),
        txt.points3d.into_bytes(),
    );
    let (i2, p2) = (i.clone(), p.clone());
    out.push(Target {
        name: "cameras.txt".into(),
        valid: c.clone(),
        read: Box::new(move |d| colmap::read_text_bytes(d, &i2, &p2).map(drop)),
        prefixes_fail: false,
        label: "cameras.txt",
    });
    let (c2, p2) = (c.clone(), p.clone());
    out.push(Target {
        name: "images.txt".into(),
        valid: i.clone(),
        read: Box::new(move |d| colmap::read_text_bytes(&c2, d, &p2).map(drop)),
        prefixes_fail: false,
        label: "images.txt",
    });
    let (c2, i2) = (c, i);
    out.push(Target {
        name: "points3D.txt".into(),
        valid: p,
        read: Box::new(move |d| colmap::read_text_bytes(&c2, &i2, d).map(drop)),
        prefixes_fail: false,
        label: "points3D.txt",
    });

    let points: Vec<Point3<f64>> = (0..6)
        .map(|k| Point3::new(f64::from(k), 0.5, -1.0 / 3.0))
        .collect();
    let viewpoints = points
        .iter()
        .map(|p| p + Vector3::new(0.0, 0.0, 2.0))
        .collect();
    let normals = (0..6).map(|_| Vector3::new(0.0, 1.0, 0.0)).collect();
    let cloud = PointCloud::new(points, viewpoints, Some(normals)).expect("cloud");
    for (name, enc) in [
        ("ascii.ply", ply::PlyEncoding::Ascii),
        ("binary.ply", ply::PlyEncoding::BinaryLittleEndian),
    ] {
        out.push(Target {
            name: name.into(),
            valid: ply::write_ply_bytes(&cloud, enc),
            read: Box::new(|d| ply::read_ply_bytes(d).map(drop)),
            prefixes_fail: enc == ply::PlyEncoding::BinaryLittleEndian,
            label: "PLY data",
        });
    }
    out
}

/// Runs the reader, turning a panic into a test failure that names the input.
fn run(t: &Target, data: &[u8], case: &str) -> Result<(), FormatError> {
    match catch_unwind(AssertUnwindSafe(|| (t.read)(data))) {
        Ok(r) => r,
        Err(_) => panic!(
            "{}: reader panicked on {case} ({} bytes: {:?})",
            t.name,
            data.len(),
            data
        ),
    }
}

#[test]
fn valid_inputs_read() {
    for t in targets() {
        run(&t, &t.valid, "the valid file").unwrap_or_else(|e| panic!("{}: {e}", t.name));
    }
}

#[test]
fn every_truncation_is_handled() {
    for t in targets() {
        for len in 0..t.valid.len() {
            let r = run(&t, &t.valid[..len], &format!("prefix of {len} bytes"));
            if t.prefixes_fail {
                let err = r.expect_err(&format!("{}: prefix of {len} bytes accepted", t.name));
                // Errors name the file.
                assert!(err.to_string().contains(t.label), "{err}");
            }
        }
    }
}

#[test]
fn random_byte_flips_are_handled() {
    let mut rng = ChaCha8Rng::seed_from_u64(0xC0FFEE);
    for t in targets() {
        for case in 0..600 {
            let mut d = t.valid.clone();
            let flips = rng.random_range(1..=4);
            for _ in 0..flips {
                let at = rng.random_range(0..d.len());
                match rng.random_range(0..4) {
                    0 => d[at] ^= 1 << rng.random_range(0..8),
                    1 => d[at] = 0xFF,
                    2 => d[at] = rng.random(),
                    _ => d[at] = *b" \n-0e9.#".get(rng.random_range(0..8)).unwrap_or(&b'0'),
                }
            }
            let _ = run(&t, &d, &format!("flip case {case}"));
        }
    }
}

#[test]
fn random_bytes_are_handled() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    for t in targets() {
        for case in 0..300 {
            let len = rng.random_range(0..400);
            let mut d: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            // Half the cases keep the file's first bytes (magic, header, small counts) so the
            // reader gets past its first checks.
            if case % 2 == 0 {
                let keep = rng.random_range(0..t.valid.len().min(64));
                d.splice(0..0, t.valid[..keep].iter().copied());
            }
            let _ = run(&t, &d, &format!("random case {case}"));
        }
    }
}

#[test]
fn huge_counts_anywhere_are_refused_without_allocating() {
    for t in targets() {
        for value in [1u64 << 60, u64::MAX, u64::from(u32::MAX)] {
            for at in 0..t.valid.len().saturating_sub(8) {
                let mut d = t.valid.clone();
                d[at..at + 8].copy_from_slice(&value.to_le_bytes());
                let _ = run(&t, &d, &format!("count {value} planted at {at}"));
            }
        }
    }
    // Text headers can state huge counts as numbers.
    let head = "ply\nformat binary_little_endian 1.0\nelement vertex 1152921504606846976\n\
        property double x\nproperty double y\nproperty double z\nend_header\n";
    assert!(ply::read_ply_bytes(head.as_bytes()).is_err());
    let list = "ply\nformat ascii 1.0\nelement vertex 1\nproperty list uint double junk\n\
        property double x\nproperty double y\nproperty double z\nend_header\n4294967295 1 2 3\n";
    assert!(ply::read_ply_bytes(list.as_bytes()).is_err());
}
