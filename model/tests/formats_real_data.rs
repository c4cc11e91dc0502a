//! The real COLMAP models under `../shared/data/sfm` beside the checkout, or `$COLABSFM_SFM_DATA`:
//! counts against each model's stats.json, then text and binary round trips.
//!
//! Needs that data, so the test is ignored by default (counted as ignored, never as passed);
//! `scripts/test.sh` (and so CI) runs it when the folder is there and says it skipped it when
//! not. By hand: `cargo test --workspace --test formats_real_data -- --ignored --nocapture`.

use std::collections::BTreeMap;
use std::path::Path;

use model::sfm::formats::{colmap, load_cloud};

/// `../shared/data/sfm` relative to the repository root.
const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data/sfm");

/// The record ids of a COLMAP `images.bin` or `points3D.bin` in file order (`None` when the
/// layout does not parse): the reader keeps records by id, so only a file written in ascending
/// id order can be reproduced byte for byte.
fn ids_in_file_order(data: &[u8], images: bool) -> Option<Vec<u64>> {
    let mut at = 0usize;
    let mut take = |n: usize| -> Option<&[u8]> {
        let out = data.get(at..at + n)?;
        at += n;
        Some(out)
    };
    let u64_at = |b: &[u8]| u64::from_le_bytes(b.try_into().unwrap_or([0; 8]));
    let count = u64_at(take(8)?);
    let mut ids = Vec::new();
    for _ in 0..count {
        if images {
            let id = u32::from_le_bytes(take(4)?.try_into().ok()?) as u64;
            take(7 * 8 + 4)?;
            while take(1)?[0] != 0 {}
            let points = u64_at(take(8)?) as usize;
            take(points.checked_mul(24)?)?;
            ids.push(id);
        } else {
            let id = u64_at(take(8)?);
            take(3 * 8 + 3 + 8)?;
            let track = u64_at(take(8)?) as usize;
            take(track.checked_mul(8)?)?;
            ids.push(id);
        }
    }
    Some(ids)
}

fn stat_usize(stats: &serde_json::Value, key: &str) -> usize {
    stats[key]
        .as_u64()
        .unwrap_or_else(|| panic!("stats.json lacks {key}")) as usize
}

#[test]
#[ignore = "needs ../shared/data/sfm or $COLABSFM_SFM_DATA; scripts/test.sh runs it when present"]
fn real_models_read_and_round_trip() {
    let root = std::env::var("COLABSFM_SFM_DATA").unwrap_or_else(|_| DATA.to_string());
    let root = Path::new(&root);
    let entries = std::fs::read_dir(root)
        .unwrap_or_else(|e| panic!("{}: {e} (set COLABSFM_SFM_DATA)", root.display()));
    let mut dirs: Vec<_> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut checked = 0;
    for dir in dirs {
        let Ok(stats_text) = std::fs::read_to_string(dir.join("stats.json")) else {
            continue;
        };
        let stats: serde_json::Value =
            serde_json::from_str(&stats_text).expect("stats.json parses");
        let name = dir
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("?")
            .to_string();
        let start = std::time::Instant::now();
        let rec = colmap::read_model(&dir).unwrap_or_else(|e| panic!("{name}: {e}"));
        let read_ms = start.elapsed().as_secs_f64() * 1e3;

        assert_eq!(
            rec.cameras.len(),
            stat_usize(&stats, "num_cameras"),
            "{name}"
        );
        assert_eq!(rec.images.len(), stat_usize(&stats, "num_images"), "{name}");
        assert_eq!(
            rec.points.len(),
            stat_usize(&stats, "num_points3D"),
            "{name}"
        );
        let observations: usize = rec.points.values().map(|p| p.track.len()).sum();
        assert_eq!(
            observations,
            stat_usize(&stats, "num_observations"),
            "{name}"
        );
        let linked: usize = rec
            .images
            .values()
            .map(|im| {
                im.keypoints
                    .iter()
                    .filter(|k| k.point3d_id.is_some())
                    .count()
            })
            .sum();
        assert_eq!(linked, observations, "{name}: 2D→3D links vs track lengths");
        let mut models: BTreeMap<String, u64> = BTreeMap::new();
        for c in rec.cameras.values() {
            *models.entry(c.model.name().to_string()).or_default() += 1;
        }
        let expect: BTreeMap<String, u64> = stats["camera_models"]
            .as_object()
            .expect("camera_models")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_u64().unwrap_or(0)))
            .collect();
        assert_eq!(models, expect, "{name}");
        let mean_err = rec.points.values().map(|p| p.error).sum::<f64>() / rec.points.len() as f64;
        let stored = stats["mean_reproj_error_stored"]
            .as_f64()
            .expect("mean error");
        assert!(
            (mean_err - stored).abs() < 1e-9,
            "{name}: mean error {mean_err} vs {stored}"
        );

        // Binary: our encoding reads back equal.
        let bin = colmap::to_binary_bytes(&rec).expect("encode binary");
        // A binary model's files are reproduced byte for byte (a text model has none).
        let binary = dir.join(colmap::CAMERAS_BIN).is_file();
        let read = |f: &str| std::fs::read(dir.join(f)).expect("read");
        // The first file that differs, with its sizes and the first differing offset.
        let differs = binary
            .then(|| {
                [
                    (colmap::CAMERAS_BIN, &bin.cameras),
                    (colmap::IMAGES_BIN, &bin.images),
                    (colmap::POINTS3D_BIN, &bin.points3d),
                ]
                .into_iter()
                .find_map(|(file, ours)| {
                    let theirs = read(file);
                    (*ours != theirs).then(|| {
                        let at = ours.iter().zip(&theirs).position(|(a, b)| a != b);
                        format!(
                            "{file}: ours {} bytes, theirs {}, first difference at {at:?}",
                            ours.len(),
                            theirs.len()
                        )
                    })
                })
            })
            .flatten();
        let same_bytes = binary && differs.is_none();
        let from_bin =
            colmap::read_binary_bytes(&bin.cameras, &bin.images, &bin.points3d).expect("re-read");
        assert!(from_bin == rec, "{name}: binary round trip differs");

        // Text on disk: reads back equal, and text → binary → text is byte-identical.
        let txt_dir = tmp.path().join(&name);
        colmap::write_text(&rec, &txt_dir).expect("write text");
        let from_txt = colmap::read_model(&txt_dir).expect("read text");
        assert!(from_txt == rec, "{name}: text round trip differs");
        let text = colmap::to_text(&from_bin).expect("encode text");
        assert_eq!(
            text.images.as_bytes(),
            std::fs::read(txt_dir.join(colmap::IMAGES_TXT)).expect("read")
        );

        let cloud = load_cloud(&dir).expect("cloud");
        assert_eq!(cloud.len(), rec.points.len());
        println!(
            "{name}: {} cameras, {} images, {} points, {observations} observations; binary read \
             {read_ms:.0} ms; our binary byte-identical to the original: {same_bytes}",
            rec.cameras.len(),
            rec.images.len(),
            rec.points.len()
        );
        let ascending = |file: &str, images: bool| {
            ids_in_file_order(&read(file), images)
                .is_some_and(|ids| ids.windows(2).all(|w| w[0] < w[1]))
        };
        let in_id_order =
            binary && ascending(colmap::IMAGES_BIN, true) && ascending(colmap::POINTS3D_BIN, false);
        if binary && !in_id_order {
            println!("{name}: records not in id order in the original files: bytes not compared");
        }
        if in_id_order {
            assert!(
                same_bytes,
                "{name}: our binary encoding differs from the original files ({})",
                differs.unwrap_or_default()
            );
        }
        checked += 1;
    }
    println!("checked {checked} real models");
    assert!(
        checked > 0,
        "no model with a stats.json under {}",
        root.display()
    );
}
