//! Measures preparation and FPFH matching: timings on a 30k-point synthetic scene, k-d tree vs
//! brute-force feature search, and the inlier ratio of FPFH correspondences for several feature
//! radii on synthetic and (when present) real COLMAP maps.
//!
//! `cargo run --release -p colabsfm-model --example fpfh_probe [COLMAP_DIR ...]`
//!
//! Real-map protocol: the map is split along its main axis into two crops (below the 65th and
//! above the 35th percentile), each keeps a random 80 % of its points, and the second is moved
//! by a random rigid motion. The inlier ratio is the fraction of correspondences whose source
//! point, mapped by the ground truth, lies within 0.1 normalised units of its target point.

use std::path::Path;
use std::time::Instant;

use model::geometry::cloud::PointCloud;
use model::geometry::transform::{Mode, Sim3};
use model::registration::fpfh::{
    describe, match_features_with, FeatureSearch, FpfhMatcher, FpfhOptions,
};
use model::registration::matching::Matcher;
use model::registration::prepare::{normalise_pair, prepare, PrepareOptions};
use nalgebra::{Matrix3, Point3, Rotation3, SymmetricEigen, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    timings(args.iter().any(|a| a == "--no-kd"));
    if args.iter().any(|a| a == "--timings-only") {
        return Ok(());
    }
    let dirs: Vec<&String> = args.iter().filter(|a| !a.starts_with("--")).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut pairs: Vec<(String, PointCloud, PointCloud, Sim3)> = Vec::new();
    for s in 0..2 {
        let scene = scene(20_000, 100 + s);
        let (a, b, t) = split_pair(&scene, &mut rng);
        pairs.push((format!("synthetic{s}"), a, b, t));
    }
    for d in &dirs {
        let cloud = model::sfm::formats::load_cloud(Path::new(d))?;
        let robust = model::registration::prepare::robust_scale(cloud.points())?;
        println!(
            "{d}: {} points, robust unit {:.3} (core {} points), plain unit {:.3}",
            cloud.len(),
            robust.unit,
            robust.core_points,
            plain_unit(cloud.points())
        );
        let name = Path::new(d)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let (a, b, t) = split_pair(&cloud, &mut rng);
        pairs.push((name, a, b, t));
    }
    let mut configs: Vec<(String, FpfhOptions)> = Vec::new();
    for (r, nn) in [
        (0.25, 200),
        (0.3, 100),
        (0.3, 200),
        (0.35, 100),
        (0.35, 200),
        (0.4, 200),
        (0.5, 200),
    ] {
        let o = FpfhOptions {
            feature_radius: r,
            max_neighbours: nn,
            ..Default::default()
        };
        configs.push((format!("r{r}/nn{nn}"), o));
    }
    configs.push((
        "default/one-way".into(),
        FpfhOptions {
            mutual: false,
            ..Default::default()
        },
    ));
    let header: Vec<&str> = configs.iter().map(|c| c.0.as_str()).collect();
    println!("\ninlier ratio @0.1 normalised (correspondences): {header:?}");
    let mut sums = vec![0.0; configs.len()];
    for (name, a, b, t) in &pairs {
        let opts = PrepareOptions::default();
        let (pa, pb) = (prepare(a, &opts)?, prepare(b, &opts)?);
        let (na, nb) = normalise_pair(&pa, &pb, Mode::Se3);
        let gt = nb.normalised_from_map * *t * na.normalised_from_map.inverse();
        let mut row = format!("{name:>16} {:>6}/{:<6}", a.len(), b.len());
        for (k, (_, o)) in configs.iter().enumerate() {
            let corr = FpfhMatcher::new(o.clone())
                .correspondences(&na, &nb)
                .expect("the matcher runs");
            let good = corr
                .iter()
                .filter(|c| {
                    (gt.apply(&na.cloud.points()[c.source]) - nb.cloud.points()[c.target]).norm()
                        < 0.1
                })
                .count();
            let ir = good as f64 / corr.len().max(1) as f64;
            sums[k] += ir;
            row += &format!(" | {ir:.3} ({:>4})", corr.len());
        }
        println!("{row}");
    }
    let means: Vec<String> = sums
        .iter()
        .map(|s| format!("{:.3}", s / pairs.len() as f64))
        .collect();
    println!("{:>30} {}", "mean IR", means.join("        | "));
    Ok(())
}

/// Process CPU time (all threads) in ms, from `/proc/self/stat` (Linux; 0 elsewhere).
fn cpu_ms() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let Some(rest) = stat.rsplit(')').next() else {
        return 0.0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) * 10.0 // USER_HZ = 100
}

/// Runs `f` `reps` times: (minimum wall ms, mean CPU ms per run, last result).
fn measure<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, f64, T) {
    let mut best = f64::INFINITY;
    let c0 = cpu_ms();
    let mut out = None;
    for _ in 0..reps.max(1) {
        let t0 = Instant::now();
        out = Some(f());
        best = best.min(t0.elapsed().as_secs_f64() * 1e3);
    }
    let cpu = (cpu_ms() - c0) / reps.max(1) as f64;
    (best, cpu, out.expect("at least one run"))
}

fn timings(no_kd: bool) {
    let cloud = scene(30_000, 1);
    let motion = Sim3::new(
        1.0,
        Rotation3::from_euler_angles(0.3, 0.2, 1.0),
        Vector3::new(1.0, 2.0, 3.0),
    );
    let moved = scene(30_000, 2).transformed(&motion);
    let opts = PrepareOptions::default();
    let _ = prepare(&cloud, &opts); // warm-up: thread pool, page faults
    println!(
        "threads {} (wall = best of runs, cpu = all threads, mean)",
        rayon::current_num_threads()
    );
    let (wall, cpu, prepared) = measure(5, || prepare(&cloud, &opts));
    println!("prepare 30k points: wall {wall:.1} ms, cpu {cpu:.1} ms");
    let (Ok(pa), Ok(pb)) = (prepared, prepare(&moved, &opts)) else {
        println!("prepare failed");
        return;
    };
    let (wall, cpu, (na, nb)) = measure(3, || normalise_pair(&pa, &pb, Mode::Se3));
    println!(
        "normalise pair: wall {wall:.1} ms, cpu {cpu:.1} ms (unit {:.4})",
        pa.unit
    );
    let gt = nb.normalised_from_map * motion * na.normalised_from_map.inverse();
    let ir = |corr: &[model::registration::matching::Correspondence]| {
        let good = corr
            .iter()
            .filter(|c| {
                (gt.apply(&na.cloud.points()[c.source]) - nb.cloud.points()[c.target]).norm() < 0.1
            })
            .count();
        good as f64 / corr.len().max(1) as f64
    };
    for (support, keypoints, feature_radius, max_neighbours) in [
        (5000, 5000, 0.35, 200),
        (10_000, 3000, 0.35, 200),
        (10_000, 5000, 0.3, 100),
        (10_000, 5000, 0.35, 100),
        (10_000, 5000, 0.35, 200),
        (10_000, 5000, 0.35, 400),
        (10_000, 10_000, 0.35, 200),
        (20_000, 5000, 0.35, 200),
    ] {
        let fo = FpfhOptions {
            keypoints,
            support_points: support,
            feature_radius,
            max_neighbours,
            ..Default::default()
        };
        let (dw, dc, (fa, fb)) = measure(2, || (describe(&na, &fo), describe(&nb, &fo)));
        let mut row = format!(
            "support {support:>5} keys {keypoints:>5} r {feature_radius:.2} nn {max_neighbours:>3}: \
             describe both wall {dw:6.1} cpu {dc:6.1}"
        );
        let searches: &[FeatureSearch] = if no_kd {
            &[FeatureSearch::BruteForce]
        } else {
            &[FeatureSearch::BruteForce, FeatureSearch::KdTree]
        };
        for &search in searches {
            let (w, c, corr) = measure(2, || {
                match_features_with(&fa, &fb, true, fo.max_correspondences, search)
            });
            row += &format!(
                " | {search:?} wall {w:6.1} cpu {c:6.1} ({} corr, IR {:.3})",
                corr.len(),
                ir(&corr)
            );
        }
        println!("{row}");
    }
    // The headline: a whole pair with default options, from raw clouds to correspondences.
    let fo = FpfhOptions::default();
    let (wall, cpu, corr) = measure(3, || {
        let (Ok(pa), Ok(pb)) = (prepare(&cloud, &opts), prepare(&moved, &opts)) else {
            return Vec::new();
        };
        let (na, nb) = normalise_pair(&pa, &pb, Mode::Se3);
        FpfhMatcher::new(fo.clone())
            .correspondences(&na, &nb)
            .expect("the matcher runs")
    });
    println!(
        "default pair 30k+30k, prepare + normalise + FPFH match: wall {wall:.1} ms, cpu {cpu:.1} ms \
         ({} corr, IR {:.3})",
        corr.len(),
        ir(&corr)
    );
}

/// The paper's σ/√2 without any outlier handling (per-point main-axis standard deviation).
fn plain_unit(pts: &[Point3<f64>]) -> f64 {
    let n = pts.len() as f64;
    let mean = pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let cov = pts.iter().fold(Matrix3::zeros(), |a, p| {
        let c = p.coords - mean;
        a + c * c.transpose()
    }) / n;
    SymmetricEigen::new(cov).eigenvalues.max().sqrt() / std::f64::consts::SQRT_2
}

/// Two overlapping crops of `cloud` along its main axis, the second moved by a random rigid
/// motion (returned as `map_b_from_map_a`).
fn split_pair(cloud: &PointCloud, rng: &mut ChaCha8Rng) -> (PointCloud, PointCloud, Sim3) {
    let pts = cloud.points();
    let n = pts.len() as f64;
    let mean = pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let cov = pts.iter().fold(Matrix3::zeros(), |a, p| {
        let c = p.coords - mean;
        a + c * c.transpose()
    });
    let eig = SymmetricEigen::new(cov);
    let axis = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
    let proj: Vec<f64> = pts.iter().map(|p| p.coords.dot(&axis)).collect();
    let mut sorted = proj.clone();
    sorted.sort_by(f64::total_cmp);
    let q = |f: f64| sorted[((sorted.len() - 1) as f64 * f) as usize];
    let (lo, hi) = (q(0.35), q(0.65));
    let a: Vec<usize> = (0..pts.len())
        .filter(|&i| proj[i] <= hi && rng.random::<f64>() < 0.8)
        .collect();
    let b: Vec<usize> = (0..pts.len())
        .filter(|&i| proj[i] >= lo && rng.random::<f64>() < 0.8)
        .collect();
    let rot = UnitQuaternion::from_euler_angles(
        rng.random_range(-3.0..3.0),
        rng.random_range(-1.5..1.5),
        rng.random_range(-3.0..3.0),
    );
    let t = Sim3::new(
        1.0,
        rot.to_rotation_matrix(),
        Vector3::new(rng.random(), rng.random(), rng.random()) * 10.0,
    );
    (cloud.select(&a), cloud.select(&b).transformed(&t), t)
}

/// Points on boxes, cylinders and a ground plane with a few far outliers; viewpoints above.
fn scene(n: usize, seed: u64) -> PointCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut layout = ChaCha8Rng::seed_from_u64(0);
    let boxes: Vec<(Vector3<f64>, Vector3<f64>)> = (0..12)
        .map(|_| {
            (
                Vector3::new(
                    layout.random_range(-9.0..8.0),
                    layout.random_range(-6.0..5.0),
                    0.0,
                ),
                Vector3::new(
                    layout.random_range(0.3..2.0),
                    layout.random_range(0.3..2.0),
                    layout.random_range(0.2..2.5),
                ),
            )
        })
        .collect();
    let cylinders: Vec<(f64, f64, f64)> = (0..4)
        .map(|_| {
            (
                layout.random_range(-9.0..9.0),
                layout.random_range(-6.0..6.0),
                layout.random_range(0.2..0.8),
            )
        })
        .collect();
    let mut pts = Vec::with_capacity(n);
    while pts.len() < n {
        let kind = rng.random_range(0..100);
        let p = if kind < 30 {
            Vector3::new(
                rng.random_range(-10.0..10.0),
                rng.random_range(-7.0..7.0),
                rng.random_range(-0.01..0.01),
            )
        } else if kind < 80 {
            let (o, s) = boxes[rng.random_range(0..boxes.len())];
            let mut q = Vector3::new(
                rng.random::<f64>() * s.x,
                rng.random::<f64>() * s.y,
                rng.random::<f64>() * s.z,
            );
            match rng.random_range(0..5) {
                0 => q.x = 0.0,
                1 => q.x = s.x,
                2 => q.y = 0.0,
                3 => q.y = s.y,
                _ => q.z = s.z,
            }
            o + q
        } else if kind < 99 {
            let (cx, cy, r) = cylinders[rng.random_range(0..cylinders.len())];
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            Vector3::new(
                cx + r * a.cos(),
                cy + r * a.sin(),
                rng.random_range(0.0..3.0),
            )
        } else {
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ) * 200.0
        };
        let noise = Vector3::new(rng.random(), rng.random(), rng.random()) * 0.01;
        pts.push(Point3::from(p + noise));
    }
    let vps = pts
        .iter()
        .map(|p| Point3::new(p.x * 0.5, p.y * 0.5, 6.0))
        .collect();
    PointCloud::new(pts, vps, None).expect("finite scene")
}
