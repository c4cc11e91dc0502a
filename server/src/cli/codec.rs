//! `colabsfm bench codec MAP…`: what the store's geometry codec costs on real maps. For each
//! map (COLMAP folder or PLY; a folder holding map folders, such as a fleet's `maps/`, counts
//! as all of them), version 1 (f64, lossless) and version 2 (the store's current encoding):
//! bytes per point, encode and decode time, and version 2's largest point error relative to
//! the map's extent; and the prepared cache the server keeps beside each map (default
//! preparation), compact ([`codec::encode_prepared`]) and as the JSON stored before — one line
//! per map and a total, bytes per map point.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use colabsfm_server::store::codec;
use model::geometry::stats::median_in_place;
use model::registration::prepare::{prepare, PrepareOptions};
use model::PointCloud;

use super::{load_map, Failure};

#[derive(Debug, clap::Args)]
pub struct CodecBenchArgs {
    /// Maps: COLMAP model folders or PLY files, or folders of such map folders.
    #[arg(required = true)]
    pub maps: Vec<PathBuf>,
}

/// `dir`'s sub-folders when it holds map folders rather than being one.
fn expand(path: &Path) -> Vec<PathBuf> {
    let is_model = |p: &Path| p.join("points3D.bin").exists() || p.join("points3D.txt").exists();
    if !path.is_dir() || is_model(path) {
        return vec![path.to_path_buf()];
    }
    let mut subs: Vec<PathBuf> = std::fs::read_dir(path)
        .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    subs.retain(|p| is_model(p) || p.extension().is_some_and(|e| e == "ply"));
    subs.sort();
    if subs.is_empty() {
        vec![path.to_path_buf()]
    } else {
        subs
    }
}

/// Median of `runs` timings of `f`, milliseconds.
fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let started = Instant::now();
            f();
            started.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    median_in_place(&mut t).unwrap_or(f64::NAN)
}

/// Largest per-axis point error of `decoded` against `cloud`, over the largest extent.
fn relative_error(cloud: &PointCloud, decoded: &PointCloud) -> f64 {
    let extent = (0..3)
        .map(|a| {
            let (lo, hi) = cloud
                .points()
                .iter()
                .fold((f64::MAX, f64::MIN), |(lo, hi), p| {
                    (lo.min(p[a]), hi.max(p[a]))
                });
            hi - lo
        })
        .fold(0.0, f64::max);
    let worst = cloud
        .points()
        .iter()
        .zip(decoded.points())
        .map(|(p, q)| (p - q).amax())
        .fold(0.0, f64::max);
    if extent > 0.0 {
        worst / extent
    } else {
        worst
    }
}

pub fn bench(args: CodecBenchArgs) -> Result<ExitCode, Failure> {
    let paths: Vec<PathBuf> = args.maps.iter().flat_map(|p| expand(p)).collect();
    println!(
        "{:<28} {:>7} {:>6} {:>9} {:>9} {:>10} {:>10} {:>9} {:>10} {:>9}",
        "map",
        "points",
        "views",
        "v1 B/pt",
        "v2 B/pt",
        "v2 enc ms",
        "v2 dec ms",
        "rel err",
        "json prep",
        "prep B/pt"
    );
    let (mut json_prep, mut prep) = (0usize, 0usize);
    let (mut points, mut v1_bytes, mut v2_bytes, mut worst) = (0usize, 0usize, 0usize, 0.0f64);
    let (mut enc_ms, mut dec_ms, mut v1_dec_ms) = (0.0, 0.0, 0.0);
    for path in &paths {
        let cloud = load_map(path)?;
        let v1 = codec::encode_v1(&cloud);
        let v2 = codec::encode(&cloud);
        let decoded =
            codec::decode(&v2).map_err(|e| Failure::runtime(format!("{}: {e}", path.display())))?;
        let err = relative_error(&cloud, &decoded);
        let enc = median_ms(5, || {
            std::hint::black_box(codec::encode(&cloud));
        });
        let dec = median_ms(5, || {
            let _ = std::hint::black_box(codec::decode(&v2));
        });
        let dec1 = median_ms(5, || {
            let _ = std::hint::black_box(codec::decode(&v1));
        });
        let views = cloud.distinct_viewpoints();
        let n = cloud.len();
        // The prepared cache the server keeps beside the map (default preparation).
        let prepared = prepare(&decoded, &PrepareOptions::default())
            .map_err(|e| Failure::runtime(format!("{}: {e}", path.display())))?;
        let json = serde_json::to_vec(&prepared).map_or(0, |v| v.len());
        let compact = codec::encode_prepared(&prepared).map_or(0, |v| v.len());
        json_prep += json;
        prep += compact;
        let name = path.file_name().map_or_else(
            || path.display().to_string(),
            |s| s.to_string_lossy().into_owned(),
        );
        println!(
            "{name:<28} {n:>7} {views:>6} {:>9.1} {:>9.1} {enc:>10.2} {dec:>10.2} {err:>9.1e} \
             {:>10.1} {:>9.1}",
            v1.len() as f64 / n as f64,
            v2.len() as f64 / n as f64,
            json as f64 / n as f64,
            compact as f64 / n as f64,
        );
        points += n;
        v1_bytes += v1.len();
        v2_bytes += v2.len();
        worst = worst.max(err);
        enc_ms += enc;
        dec_ms += dec;
        v1_dec_ms += dec1;
    }
    if points > 0 {
        println!(
            "total: {} map(s), {points} points: v1 {:.1} B/point, v2 {:.1} B/point ({:.2}× smaller); \
             v2 encode {enc_ms:.1} ms, decode {dec_ms:.1} ms (v1 decode {v1_dec_ms:.1} ms, \
             {:.2}×); largest v2 point error {worst:.1e} of the map's extent; prepared cache \
             {:.1} B/point ({:.1} as JSON); map and cache {:.1} B/point",
            paths.len(),
            v1_bytes as f64 / points as f64,
            v2_bytes as f64 / points as f64,
            v1_bytes as f64 / v2_bytes.max(1) as f64,
            dec_ms / v1_dec_ms.max(1e-9),
            prep as f64 / points as f64,
            json_prep as f64 / points as f64,
            (v2_bytes + prep) as f64 / points as f64,
        );
    }
    Ok(ExitCode::SUCCESS)
}
