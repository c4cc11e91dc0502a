//! Every registration method, checked against ground truth on real-looking maps.
//!
//! The maps are what the dataset pipeline makes of a generated scene: partial reconstructions
//! cut along camera trajectories, re-triangulated from their own noisy observations (so the
//! "same" point differs between two maps), each moved into its own random SE(3) or Sim(3)
//! frame. Each method must register most pairs within the registration-recall tolerances
//! (rotation < 5°, translation < 0.05 in the target's normalised units at the source centroid,
//! [`model::eval::metrics::PairMetrics::registration_recalled`]), and each matcher's own
//! correspondences, before RANSAC and ICP, must have an inlier ratio and a feature-matching
//! recall that a broken matcher cannot reach.
//!
//! The bundled network is loaded from `model/weights/`; a missing ONNX Runtime library fails
//! these tests (`scripts/test.sh` fetches it).

use std::path::Path;
use std::sync::OnceLock;

use model::dataset::synth::{generate_scene, SynthOptions};
use model::dataset::{make_pairs, DatasetOptions, ModeChoice, Pair};
use model::eval::metrics::{self, error_frame, PairMetrics};
use model::registration::method::{MatcherKind, Method};
use model::registration::network::NetworkMatcher;
use model::registration::pipeline::{RegisterOptions, Registrar};
use model::registration::prepare::normalised_transform;

/// Pairs of one generated scene, both modes.
fn pairs() -> &'static [Pair] {
    static PAIRS: OnceLock<Vec<Pair>> = OnceLock::new();
    PAIRS.get_or_init(|| {
        let scene = generate_scene(
            &SynthOptions {
                num_images: 60,
                surface_samples: 9_000,
                ..SynthOptions::small()
            },
            7,
        );
        let opts = DatasetOptions {
            pairs_per_scene: 4,
            min_overlap: 0.4,
            mode: ModeChoice::Both,
            min_partial_points: 150,
            rounds: 2,
            seed: 3,
            ..DatasetOptions::default()
        };
        make_pairs(&scene.reconstruction, "matchers", &opts).expect("pairs")
    })
}

fn registrar(method: Method) -> Registrar {
    if method == Method::Fpfh {
        return Registrar::classical();
    }
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/refine-roitr-v2-r2.json");
    let matcher = NetworkMatcher::load(&manifest, 2).unwrap_or_else(|e| {
        panic!("the bundled network must load (run scripts/fetch-onnxruntime.sh): {e}")
    });
    Registrar::with_network(matcher)
}

/// Outcome of one method over every pair.
struct Outcome {
    metrics: Vec<PairMetrics>,
    /// The matcher whose estimate was kept, per pair (`None`: no transform).
    matchers: Vec<Option<MatcherKind>>,
}

fn run(method: Method) -> Outcome {
    let mut registrar = registrar(method);
    let mut out = Outcome {
        metrics: Vec::new(),
        matchers: Vec::new(),
    };
    for pair in pairs() {
        let source = pair.source.to_cloud().expect("source cloud");
        let target = pair.target.to_cloud().expect("target cloud");
        let opts = RegisterOptions {
            mode: pair.gt.mode,
            method,
            ..RegisterOptions::default()
        };
        let gt = &pair.gt.target_from_source;
        let m = match registrar.register_detailed(&source, &target, &opts) {
            Ok(d) => {
                let gt_norm = normalised_transform(&d.source, &d.target, gt);
                let ir = metrics::inlier_ratio(
                    d.source.cloud.points(),
                    d.target.cloud.points(),
                    &d.correspondences,
                    &gt_norm,
                    metrics::IR_TAU,
                );
                let (centroid, unit) = error_frame(&d.source, &d.target);
                out.matchers.push(Some(d.registration.method));
                PairMetrics::new(
                    Some(&d.registration.target_from_source),
                    gt,
                    &centroid,
                    unit,
                    ir,
                    d.correspondences.len(),
                )
            }
            Err(e) => {
                eprintln!("{}: {method} found no transform: {e}", pair.name);
                out.matchers.push(None);
                PairMetrics::failed(0.0, 0)
            }
        };
        eprintln!(
            "{} ({}): {method} rot {:.2}° trans {:.4} IR {:.3}",
            pair.name, pair.gt.mode, m.rotation_error_deg, m.translation_error, m.inlier_ratio
        );
        out.metrics.push(m);
    }
    out
}

fn recalled(o: &Outcome) -> usize {
    o.metrics
        .iter()
        .filter(|m| m.registration_recalled())
        .count()
}

fn mean_ir(o: &Outcome) -> f64 {
    o.metrics.iter().map(|m| m.inlier_ratio).sum::<f64>() / o.metrics.len() as f64
}

/// Feature-matching recall: the fraction of pairs whose inlier ratio exceeds
/// [`metrics::FMR_THRESHOLD`] (5 %).
fn fmr(o: &Outcome) -> f64 {
    let matched = o
        .metrics
        .iter()
        .filter(|m| m.inlier_ratio > metrics::FMR_THRESHOLD)
        .count();
    matched as f64 / o.metrics.len() as f64
}

/// The matcher's own correspondences, before RANSAC and ICP (which recover a pose from a few
/// right ones): their mean inlier ratio and FMR against ground truth must clear floors set
/// well below what the matcher reaches here and well above what a broken one does.
fn assert_correspondences(o: &Outcome, name: &str, min_ir: f64, min_fmr: f64) {
    let (ir, fmr) = (mean_ir(o), fmr(o));
    assert!(
        ir >= min_ir && fmr >= min_fmr,
        "{name}: mean inlier ratio {ir:.3} (floor {min_ir}), FMR {fmr:.3} (floor {min_fmr})"
    );
}

#[test]
fn the_pair_set_has_both_modes() {
    let p = pairs();
    assert!(p.len() >= 6, "only {} pairs", p.len());
    for mode in [model::Mode::Se3, model::Mode::Sim3] {
        assert!(p.iter().any(|x| x.gt.mode == mode), "no {mode} pair");
    }
}

#[test]
fn fpfh_registers_noisy_partial_maps() {
    let o = run(Method::Fpfh);
    let n = o.metrics.len();
    assert!(recalled(&o) * 4 >= n * 3, "fpfh: {} of {n}", recalled(&o));
    assert!(o.matchers.iter().flatten().all(|m| *m == MatcherKind::Fpfh));
    // Here: mean IR 0.33, FMR 0.75; correspondences with permuted targets: IR ≈ 0.
    assert_correspondences(&o, "fpfh", 0.15, 0.6);
}

#[test]
fn network_registers_noisy_partial_maps() {
    let o = run(Method::Network);
    let n = o.metrics.len();
    assert!(
        recalled(&o) * 4 >= n * 3,
        "network: {} of {n}",
        recalled(&o)
    );
    assert!(o
        .matchers
        .iter()
        .flatten()
        .all(|m| *m == MatcherKind::Network));
    // Here: mean IR 0.12, FMR 0.88. Permuted target indices give IR ≈ 0, zeroed coarse
    // scores 0.032: both far below the floors, though RANSAC and ICP still register them.
    assert_correspondences(&o, "network", 0.08, 0.6);
}

#[test]
fn hybrid_registers_noisy_partial_maps() {
    let o = run(Method::Hybrid);
    let n = o.metrics.len();
    assert!(recalled(&o) * 4 >= n * 3, "hybrid: {} of {n}", recalled(&o));
}

/// Where fpfh alone and the network alone disagree on a pair (one within the recall
/// tolerances, the other not), the hybrid keeps the right one's estimate: its choice by the
/// clouds' overlap is what makes it better than either matcher. Here fpfh turns both
/// `traj_000` pairs by 180° and the network registers them.
#[test]
fn the_hybrid_keeps_the_matcher_that_is_right_where_they_differ() {
    let (fpfh, network, hybrid) = (run(Method::Fpfh), run(Method::Network), run(Method::Hybrid));
    let mut differing = 0;
    for (i, pair) in pairs().iter().enumerate() {
        let (f, n) = (
            fpfh.metrics[i].registration_recalled(),
            network.metrics[i].registration_recalled(),
        );
        if f == n {
            continue;
        }
        differing += 1;
        let right = if n {
            MatcherKind::Network
        } else {
            MatcherKind::Fpfh
        };
        assert_eq!(hybrid.matchers[i], Some(right), "{}", pair.name);
        assert!(hybrid.metrics[i].registration_recalled(), "{}", pair.name);
    }
    assert!(
        differing >= 2,
        "only {differing} pairs tell the matchers apart"
    );
}
