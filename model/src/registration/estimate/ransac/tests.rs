//! Tests of [`super`] (`ransac.rs`), kept apart so that the module reads as its code.

use super::super::dof::{self, ScaleRange};
use super::*;
use crate::geometry::pose_error::rotation_error_deg;
use nalgebra::Rotation3;
use rand_distr::{Distribution, Normal};

struct Case {
    src: Vec<Point3<f64>>,
    tgt: Vec<Point3<f64>>,
    corrs: Vec<Correspondence>,
    gt: Sim3,
    n_inliers: usize,
}

/// `n` correspondences of which a fraction `inlier_frac` are true (index i ↔ i, with noise),
/// the rest pair i with a random target index. Inliers come first.
fn make_case(seed: u64, n: usize, inlier_frac: f64, mode: Mode, noise: f64) -> Case {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let scale = match mode {
        Mode::Se3 => 1.0,
        Mode::Sim3 => rng.random_range(0.5..2.0),
    };
    let gt = Sim3::new(
        scale,
        Rotation3::from_euler_angles(
            rng.random_range(-3.1..3.1),
            rng.random_range(-1.5..1.5),
            rng.random_range(-3.1..3.1),
        ),
        Vector3::new(
            rng.random_range(-3.0..3.0),
            rng.random_range(-3.0..3.0),
            rng.random_range(-3.0..3.0),
        ),
    );
    let normal = Normal::new(0.0, noise).expect("valid sigma");
    let src: Vec<Point3<f64>> = (0..n)
        .map(|_| {
            Point3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
        })
        .collect();
    let tgt: Vec<Point3<f64>> = src
        .iter()
        .map(|p| {
            let e = Vector3::new(
                normal.sample(&mut rng),
                normal.sample(&mut rng),
                normal.sample(&mut rng),
            );
            gt.apply(p) + e
        })
        .collect();
    let n_inliers = (n as f64 * inlier_frac).round() as usize;
    let corrs = (0..n)
        .map(|i| Correspondence {
            source: i,
            target: if i < n_inliers {
                i
            } else {
                rng.random_range(0..n)
            },
            score: rng.random_range(0.1..1.0),
            group: None,
        })
        .collect();
    Case {
        src,
        tgt,
        corrs,
        gt,
        n_inliers,
    }
}

fn check_recovery(mode: Mode, seed: u64) {
    let case = make_case(seed, 1000, 0.2, mode, 0.003);
    let res = ransac(
        &case.src,
        &case.tgt,
        &case.corrs,
        mode,
        &RansacOptions::default(),
    )
    .expect("model found");
    let est = res.target_from_source;
    let rot = rotation_error_deg(&est, &case.gt);
    assert!(rot < 1.0, "{mode}: rotation error {rot}°");
    assert!(
        (est.scale / case.gt.scale - 1.0).abs() < 0.01,
        "{mode}: scale {}",
        est.scale
    );
    let c = case.src.iter().map(|p| p.coords).sum::<Vector3<f64>>() / case.src.len() as f64;
    let c = Point3::from(c);
    assert!((est.apply(&c) - case.gt.apply(&c)).norm() < 0.01);
    let true_found = res.inliers.iter().filter(|&&i| i < case.n_inliers).count();
    assert!(
        true_found as f64 > 0.95 * case.n_inliers as f64,
        "recall {true_found}"
    );
    assert!(
        true_found as f64 > 0.9 * res.inliers.len() as f64,
        "precision"
    );
    assert!(res.iterations >= RansacOptions::default().min_iterations);
    if mode == Mode::Se3 {
        assert_eq!(est.scale, 1.0);
    }
}

/// 2 % inliers: far too few for 100 minimal samples, but the inliers come in groups (as the
/// network's patch pairs deliver them) and one group's own fit finds the transform.
#[test]
fn group_hypotheses_find_a_sparse_inlier_set() {
    for (mode, seed) in [(Mode::Se3, 21), (Mode::Sim3, 22)] {
        let mut case = make_case(seed, 2000, 0.02, mode, 0.003);
        for (i, c) in case.corrs.iter_mut().enumerate() {
            c.group = Some((i / 8) as u32);
        }
        let few = RansacOptions {
            max_iterations: 100,
            min_iterations: 100,
            ..Default::default()
        };
        let grouped = ransac(&case.src, &case.tgt, &case.corrs, mode, &few).expect("model");
        let rot = rotation_error_deg(&grouped.target_from_source, &case.gt);
        assert!(rot < 1.0, "{mode}: rotation error {rot}° with groups");
        assert!(grouped.inliers.len() >= case.n_inliers * 9 / 10);
        let plain = RansacOptions {
            group_hypotheses: false,
            ..few
        };
        let r = ransac(&case.src, &case.tgt, &case.corrs, mode, &plain).expect("model");
        let rot = rotation_error_deg(&r.target_from_source, &case.gt);
        assert!(
            rot > 5.0,
            "{mode}: 100 plain samples should miss 2 % inliers ({rot}°)"
        );
    }
}

/// Two consistent subsets (40 % follow the truth, 25 % a transform rotated 90° from it):
/// the best hypothesis is the truth and the one alternative asked for is the other.
#[test]
fn alternatives_are_distinct_runners_up() {
    let mut case = make_case(31, 1000, 0.4, Mode::Se3, 0.003);
    let other = Sim3::new(
        1.0,
        Rotation3::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2) * case.gt.rotation,
        case.gt.translation,
    );
    for i in 400..650 {
        case.tgt[i] = other.apply(&case.src[i]);
        case.corrs[i].target = i;
    }
    let two = RansacOptions {
        hypotheses: 2,
        ..Default::default()
    };
    let r = ransac(&case.src, &case.tgt, &case.corrs, Mode::Se3, &two).expect("model");
    assert!(rotation_error_deg(&r.target_from_source, &case.gt) < 1.0);
    assert_eq!(r.alternatives.len(), 1);
    assert!(rotation_error_deg(&r.alternatives[0], &other) < 1.0);
    let one = RansacOptions {
        hypotheses: 1,
        ..Default::default()
    };
    let one = ransac(&case.src, &case.tgt, &case.corrs, Mode::Se3, &one);
    assert!(one.expect("model").alternatives.is_empty());
    let none = RansacOptions {
        hypotheses: 0,
        ..Default::default()
    };
    assert!(matches!(
        ransac(&case.src, &case.tgt, &case.corrs, Mode::Se3, &none),
        Err(EstimateError::InvalidOptions {
            name: "hypotheses",
            ..
        })
    ));
}

/// `case` with its truth replaced by `tilt_deg` about x, then a yaw, scale and shift.
fn yaw_case(seed: u64, tilt_deg: f64) -> Case {
    let mut case = make_case(seed, 1000, 0.1, Mode::Se3, 0.003);
    let gt = Sim3::new(
        1.02,
        Rotation3::from_axis_angle(&Vector3::z_axis(), 2.2)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), tilt_deg.to_radians()),
        Vector3::new(0.4, -1.0, 0.3),
    );
    case.tgt = case.src.iter().map(|p| gt.apply(p)).collect();
    case.gt = gt;
    case
}

/// Between levelled clouds a yaw hypothesis from two correspondences recovers the truth
/// with 90 % outliers, in fewer samples than the 3-point full Sim(3); a truth that tilts
/// by 30° — impossible between two maps levelled to 2° — yields no tilted hypothesis and
/// not half of its consensus, while the full estimate finds it.
#[test]
fn yaw_ransac_needs_two_points_and_refuses_a_tilt() {
    let yaw = Dof::Yaw {
        scale: ScaleRange { min: 0.5, max: 2.0 },
        max_tilt_deg: 2.0,
    };
    let opts = RansacOptions {
        min_iterations: 0,
        ..RansacOptions::default()
    };
    let case = yaw_case(5, 0.0);
    let res = ransac(&case.src, &case.tgt, &case.corrs, yaw, &opts).expect("model");
    let rot = rotation_error_deg(&res.target_from_source, &case.gt);
    assert!(rot < 0.5, "{rot}°");
    assert!((res.target_from_source.scale - 1.02).abs() < 0.005);
    assert!(dof::tilt_deg(&res.target_from_source.rotation) < 1e-9);
    let full = ransac(&case.src, &case.tgt, &case.corrs, Mode::Sim3, &opts).expect("model");
    assert!(
        res.iterations < full.iterations,
        "yaw {} vs full {} samples",
        res.iterations,
        full.iterations
    );
    let tilted = yaw_case(5, 30.0);
    let full = ransac(&tilted.src, &tilted.tgt, &tilted.corrs, Mode::Sim3, &opts)
        .expect("the full estimate finds the tilted truth");
    assert!(full.inliers.len() >= 90, "{}", full.inliers.len());
    let yawed = ransac(&tilted.src, &tilted.tgt, &tilted.corrs, yaw, &opts);
    if let Ok(r) = yawed {
        assert!(
            2 * r.inliers.len() < full.inliers.len(),
            "a yaw explains {} of the tilted correspondences",
            r.inliers.len()
        );
        assert!(dof::tilt_deg(&r.target_from_source.rotation) < 1e-9);
    }
}

#[test]
fn recovers_sim3_with_80_percent_outliers() {
    check_recovery(Mode::Sim3, 11);
    check_recovery(Mode::Sim3, 12);
}

#[test]
fn recovers_se3_with_80_percent_outliers() {
    check_recovery(Mode::Se3, 21);
    check_recovery(Mode::Se3, 22);
}

#[test]
fn deterministic_for_a_seed() {
    let case = make_case(5, 600, 0.3, Mode::Sim3, 0.003);
    let opts = RansacOptions {
        seed: 99,
        ..Default::default()
    };
    let a = ransac(&case.src, &case.tgt, &case.corrs, Mode::Sim3, &opts).expect("model");
    let b = ransac(&case.src, &case.tgt, &case.corrs, Mode::Sim3, &opts).expect("model");
    assert_eq!(a, b);
}

#[test]
fn score_weighted_sampling_needs_fewer_samples() {
    let mut case = make_case(8, 1000, 0.1, Mode::Se3, 0.002);
    for (i, c) in case.corrs.iter_mut().enumerate() {
        c.score = if i < case.n_inliers { 1.0 } else { 0.1 };
    }
    let weighted = RansacOptions {
        min_iterations: 0,
        ..Default::default()
    };
    let uniform = RansacOptions {
        weighted_sampling: false,
        ..weighted.clone()
    };
    let w = ransac(&case.src, &case.tgt, &case.corrs, Mode::Se3, &weighted).expect("model");
    let u = ransac(&case.src, &case.tgt, &case.corrs, Mode::Se3, &uniform).expect("model");
    assert!(rotation_error_deg(&w.target_from_source, &case.gt) < 1.0);
    assert!(rotation_error_deg(&u.target_from_source, &case.gt) < 1.0);
    assert!(
        w.iterations * 10 < u.iterations,
        "{} vs {}",
        w.iterations,
        u.iterations
    );
}

#[test]
fn scale_bounds_are_enforced() {
    let mut case = make_case(3, 300, 0.5, Mode::Sim3, 0.0);
    // Blow the target up by 40×: beyond the default bound of 20.
    let big = Sim3::from_scale(40.0);
    case.tgt.iter_mut().for_each(|p| *p = big.apply(p));
    let gt = big * case.gt;
    let opts = RansacOptions {
        inlier_threshold: 0.05 * 40.0,
        ..Default::default()
    };
    match ransac(&case.src, &case.tgt, &case.corrs, Mode::Sim3, &opts) {
        Ok(r) => assert!(r.target_from_source.scale <= opts.max_scale),
        Err(e) => assert_eq!(e, EstimateError::NoModel),
    }
    let wide = RansacOptions {
        max_scale: 100.0,
        ..opts
    };
    let r = ransac(&case.src, &case.tgt, &case.corrs, Mode::Sim3, &wide).expect("model");
    assert!((r.target_from_source.scale / gt.scale - 1.0).abs() < 1e-6);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let case = make_case(4, 50, 1.0, Mode::Se3, 0.0);
    let opts = RansacOptions::default();
    let two = &case.corrs[..2];
    assert_eq!(
        ransac(&case.src, &case.tgt, two, Mode::Se3, &opts),
        Err(EstimateError::TooFewCorrespondences { got: 2, needed: 3 })
    );
    let out_of_range: Vec<_> = case
        .corrs
        .iter()
        .map(|c| Correspondence {
            source: c.source + 1000,
            ..*c
        })
        .collect();
    assert!(matches!(
        ransac(&case.src, &case.tgt, &out_of_range, Mode::Se3, &opts),
        Err(EstimateError::TooFewCorrespondences { got: 0, .. })
    ));
    let line: Vec<_> = (0..50)
        .map(|i| Point3::new(i as f64 * 0.1, 0.0, 0.0))
        .collect();
    assert_eq!(
        ransac(&line, &line, &case.corrs, Mode::Se3, &opts),
        Err(EstimateError::NoModel)
    );
    let bad = RansacOptions {
        inlier_threshold: f64::NAN,
        ..Default::default()
    };
    assert!(matches!(
        ransac(&case.src, &case.tgt, &case.corrs, Mode::Se3, &bad),
        Err(EstimateError::InvalidOptions { .. })
    ));
    // Scores that are NaN or zero fall back to uniform sampling.
    let nan_scores: Vec<_> = case
        .corrs
        .iter()
        .map(|c| Correspondence {
            score: f32::NAN,
            ..*c
        })
        .collect();
    let r = ransac(&case.src, &case.tgt, &nan_scores, Mode::Se3, &opts).expect("model");
    assert!(rotation_error_deg(&r.target_from_source, &case.gt) < 1e-6);
}

/// Timing on 5000 correspondences; run with
/// `cargo test --release -p colabsfm-model --lib ransac_timing -- --ignored --nocapture`.
#[test]
#[ignore = "timing, not a check; run: cargo test --release -p colabsfm-model --lib ransac_timing -- --ignored --nocapture"]
fn ransac_timing() {
    for (mode, frac) in [
        (Mode::Sim3, 0.5),
        (Mode::Sim3, 0.2),
        (Mode::Se3, 0.2),
        (Mode::Sim3, 0.05),
    ] {
        let case = make_case(31, 5000, frac, mode, 0.005);
        let opts = RansacOptions::default();
        let start = std::time::Instant::now();
        let runs = 5;
        let mut res = None;
        for _ in 0..runs {
            res = Some(ransac(&case.src, &case.tgt, &case.corrs, mode, &opts).expect("model"));
        }
        let ms = start.elapsed().as_secs_f64() * 1e3 / runs as f64;
        let res = res.expect("ran");
        eprintln!(
            "{mode} inliers {frac}: {ms:.2} ms, {} samples, {} scored, rot err {:.4}°",
            res.iterations,
            res.evaluated,
            rotation_error_deg(&res.target_from_source, &case.gt)
        );
    }
}
