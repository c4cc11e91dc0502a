//! Probe of the synthetic scene generator and the dataset pipeline.
//!
//! `cargo run -p colabsfm-model --example dataset_probe -- [SCENE_DIR ...] [--out DIR]`
//!
//! Generates the default synthetic scene, then runs `dataset::make_pairs` on it and on every
//! COLMAP model directory given (default: the subdirectories of `../shared/data/sfm` beside the repository when
//! present), printing sizes, pairs per kind, overlap statistics and timings. With `--out`, the
//! pairs are written there (index.json appended scene by scene).

use std::path::{Path, PathBuf};
use std::time::Instant;

use model::dataset::synth::{self, SynthOptions};
use model::dataset::{self, DatasetOptions, PartialKind};
use model::sfm::formats::colmap;
use model::sfm::Reconstruction;

fn describe(rec: &Reconstruction) -> String {
    let obs: usize = rec.points.values().map(|p| p.track.len()).sum();
    format!(
        "{} images, {} cameras, {} points, mean track {:.2}, mean obs/image {:.0}",
        rec.images.len(),
        rec.cameras.len(),
        rec.points.len(),
        obs as f64 / rec.points.len().max(1) as f64,
        obs as f64 / rec.images.len().max(1) as f64
    )
}

fn probe(name: &str, rec: &Reconstruction, opts: &DatasetOptions, out: Option<&Path>) {
    let t = Instant::now();
    match dataset::make_pairs(rec, name, opts) {
        Ok(pairs) => {
            let secs = t.elapsed().as_secs_f64();
            for kind in [PartialKind::Trajectory, PartialKind::RandomPoints] {
                let mut ov: Vec<f64> = pairs
                    .iter()
                    .filter(|p| p.gt.kind == kind)
                    .map(|p| p.gt.overlap)
                    .collect();
                let sizes: Vec<usize> = pairs
                    .iter()
                    .filter(|p| p.gt.kind == kind)
                    .flat_map(|p| [p.gt.source_images.len(), p.gt.target_images.len()])
                    .collect();
                let pts: Vec<usize> = pairs
                    .iter()
                    .filter(|p| p.gt.kind == kind)
                    .flat_map(|p| [p.gt.source_points, p.gt.target_points])
                    .collect();
                ov.sort_by(f64::total_cmp);
                if ov.is_empty() {
                    println!("  {:<14} 0 pairs", kind.as_str());
                    continue;
                }
                println!(
                    "  {:<14} {:>3} pairs  overlap min {:.3} median {:.3} max {:.3}  images/partial {}..{}  points/partial {}..{}",
                    kind.as_str(),
                    ov.len(),
                    ov[0],
                    ov[ov.len() / 2],
                    ov[ov.len() - 1],
                    sizes.iter().min().unwrap_or(&0),
                    sizes.iter().max().unwrap_or(&0),
                    pts.iter().min().unwrap_or(&0),
                    pts.iter().max().unwrap_or(&0),
                );
            }
            println!(
                "  make_pairs {:.2} s ({} pairs incl. modes)",
                secs,
                pairs.len()
            );
            if let Some(out) = out {
                let t = Instant::now();
                match dataset::write_pairs(out, &pairs) {
                    Ok(()) => println!("  written in {:.2} s", t.elapsed().as_secs_f64()),
                    Err(e) => println!("  write failed: {e}"),
                }
            }
        }
        Err(e) => println!("  make_pairs failed: {e}"),
    }
}

fn main() {
    let mut dirs: Vec<PathBuf> = Vec::new();
    let mut out: Option<PathBuf> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "--out" {
            out = args.next().map(PathBuf::from);
        } else {
            dirs.push(PathBuf::from(a));
        }
    }
    if dirs.is_empty() {
        if let Ok(rd) = std::fs::read_dir(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../shared/data/sfm"
        )) {
            let mut found: Vec<PathBuf> = rd
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect();
            found.sort();
            dirs = found;
        }
    }
    let opts = DatasetOptions {
        mode: dataset::ModeChoice::Se3,
        ..DatasetOptions::default()
    };

    for (label, so) in [
        ("synth default", SynthOptions::default()),
        ("synth small", SynthOptions::small()),
    ] {
        let t = Instant::now();
        let rec = synth::generate(&so, 1);
        println!(
            "{label}: {} (generated in {:.3} s)",
            describe(&rec),
            t.elapsed().as_secs_f64()
        );
        probe(label, &rec, &opts, out.as_deref());
    }
    for dir in dirs {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let t = Instant::now();
        match colmap::read_model(&dir) {
            Ok(rec) => {
                println!(
                    "{name}: {} (read in {:.2} s)",
                    describe(&rec),
                    t.elapsed().as_secs_f64()
                );
                probe(&name, &rec, &opts, out.as_deref());
            }
            Err(e) => println!("{name}: cannot read: {e}"),
        }
    }
}
