//! Tests of [`super`] (`pipeline.rs`), kept apart so that the module reads as its code.

use super::*;
use crate::geometry::pose_error::rotation_error_deg;
use crate::registration::fpfh::tests::{moved_pair, structured_scene};
use crate::registration::prepare::{normalise_pair, normalised_transform, prepare, PrepareOptions};
use nalgebra::{Point3, Rotation3, Vector3};

/// Test input for the estimation stages: correspondences made from the ground truth, one in
/// eight true, the others consistent with a decoy (the truth after turning the source 86°
/// about its vertical axis; kept where the turned point lands on the target, mostly the
/// ground), so the decoy has the larger consensus but a far smaller overlap.
struct DecoyMatcher {
    target_from_source_map: Sim3,
}

impl Matcher for DecoyMatcher {
    /// A test matcher; it reports itself as the classical one.
    fn kind(&self) -> MatcherKind {
        MatcherKind::Fpfh
    }

    fn correspondences(
        &mut self,
        s: &Normalised,
        t: &Normalised,
    ) -> Result<Vec<Correspondence>, MatchError> {
        let truth = normalised_transform(s, t, &self.target_from_source_map);
        let turn = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.0, 0.0, 1.5),
            Vector3::zeros(),
        );
        let decoy = truth * turn;
        Ok(s.cloud
            .points()
            .iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let under = if i % 8 == 0 { truth } else { decoy };
                let n = t.index.nearest(&under.apply(p))?;
                if n.dist2 > 0.1f64.powi(2) {
                    return None;
                }
                Some(Correspondence {
                    source: i,
                    target: n.index,
                    score: 1.0,
                    group: None,
                })
            })
            .collect())
    }
}

/// Test input: a matcher that finds the true correspondences only when the two normalised
/// clouds are within 15 % of the same scale (as scale-sensitive features do), else pairs
/// points at random.
struct ScaleSensitiveMatcher {
    target_from_source_map: Sim3,
    calls: usize,
}

impl Matcher for ScaleSensitiveMatcher {
    /// A test matcher; it reports itself as the classical one.
    fn kind(&self) -> MatcherKind {
        MatcherKind::Fpfh
    }

    fn correspondences(
        &mut self,
        s: &Normalised,
        t: &Normalised,
    ) -> Result<Vec<Correspondence>, MatchError> {
        self.calls += 1;
        let truth = normalised_transform(s, t, &self.target_from_source_map);
        let close = truth.scale.ln().abs() < 1.15f64.ln();
        let n = t.cloud.len();
        Ok((0..s.cloud.len())
            .filter_map(|i| {
                let target = if close {
                    t.index.nearest(&truth.apply(&s.cloud.points()[i]))?.index
                } else {
                    (i * 7919 + 13) % n
                };
                Some(Correspondence {
                    source: i,
                    target,
                    score: 1.0,
                    group: None,
                })
            })
            .collect())
    }
}

#[test]
fn scale_search_retries_the_matcher_at_another_relative_scale() {
    let scene = structured_scene(3000, 4);
    // The source is a part of the scene (so its own unit is smaller), the target all of it,
    // three times larger and turned.
    let part: Vec<usize> = (0..scene.len())
        .filter(|&i| {
            let p = scene.points()[i];
            p.x < -1.0 && p.y < 0.5
        })
        .collect();
    let source = scene.select(&part);
    let map_t_from_s = Sim3::new(
        3.0,
        Rotation3::from_euler_angles(0.3, -0.2, 1.0),
        Vector3::new(-4.0, 2.0, 1.0),
    );
    let target = scene.transformed(&map_t_from_s);
    let prep = PrepareOptions::default();
    let (ps, pt) = (
        prepare(&source, &prep).unwrap(),
        prepare(&target, &prep).unwrap(),
    );
    let (ns, nt) = normalise_pair(&ps, &pt, Mode::Sim3);
    let relative = normalised_transform(&ns, &nt, &map_t_from_s).scale;
    assert!(
        relative.ln().abs() > 1.3f64.ln(),
        "relative scale {relative} is too close to 1"
    );
    let mut matcher = ScaleSensitiveMatcher {
        target_from_source_map: map_t_from_s,
        calls: 0,
    };
    let mut opts = RegisterOptions {
        mode: Mode::Sim3,
        ..Default::default()
    };
    opts.ransac.hypotheses = 4;
    opts.scale_search = Vec::new();
    // Never accept the first match early here (that path is checked below).
    opts.scale_search_accept = 2.0;
    let off = |r: &Result<Detailed, RegisterError>| match r {
        Ok(d) => {
            let e = &d.registration.target_from_source;
            (
                rotation_error_deg(e, &map_t_from_s),
                (e.scale / 3.0 - 1.0).abs(),
            )
        }
        Err(_) => (180.0, 1.0),
    };
    let (rot, scale) = off(&estimate_pair(
        &mut matcher,
        String::new(),
        &ps,
        &pt,
        &opts,
        opts.mode.into(),
    ));
    assert!(
        rot > 10.0 || scale > 0.1,
        "without the search: {rot}°, scale off by {scale}"
    );
    // A retry at the factor that brings the clouds to one scale registers them.
    opts.scale_search = vec![0.5, 1.0 / relative];
    let found = estimate_pair(
        &mut matcher,
        String::new(),
        &ps,
        &pt,
        &opts,
        opts.mode.into(),
    );
    let (rot, scale) = off(&found);
    assert!(
        rot < 1.0 && scale < 0.01,
        "with the search: {rot}°, scale off by {scale}"
    );
    let timed: Vec<String> = found
        .unwrap()
        .registration
        .timings
        .into_iter()
        .map(|t| t.stage)
        .collect();
    assert!(timed.iter().any(|s| s.starts_with("match@")), "{timed:?}");
    assert_eq!(matcher.calls, 1 + 3);
    // A first match that is accepted skips the retries (threshold 0 accepts anything); a
    // threshold the wrong first estimate does not reach lets them run.
    opts.scale_search_accept = 0.0;
    let _ = estimate_pair(
        &mut matcher,
        String::new(),
        &ps,
        &pt,
        &opts,
        opts.mode.into(),
    );
    assert_eq!(matcher.calls, 4 + 1);
    opts.scale_search_accept = 0.9;
    let (rot, scale) = off(&estimate_pair(
        &mut matcher,
        String::new(),
        &ps,
        &pt,
        &opts,
        opts.mode.into(),
    ));
    assert_eq!(matcher.calls, 5 + 3);
    assert!(rot < 1.0 && scale < 0.01, "{rot}°, scale off by {scale}");
    // SE(3) ignores the search (one match); a bad factor is refused.
    opts.mode = Mode::Se3;
    let _ = estimate_pair(
        &mut matcher,
        String::new(),
        &ps,
        &pt,
        &opts,
        opts.mode.into(),
    );
    assert_eq!(matcher.calls, 8 + 1);
    opts.scale_search = vec![0.0];
    assert!(matches!(
        Registrar::classical().register_prepared(&ps, &pt, &opts),
        Err(RegisterError::InvalidOptions(m)) if m.contains("scale_search")
    ));
}

/// Two maps of one scene, each in its own gravity-aligned metric frame (up +y in the
/// source, a tilted up in the target; hints 0.7° off, scales 1 % apart): registered with
/// the hints, the pose is right and tilts the hinted ups by no more than their accuracies;
/// with the source's hint wrong by 60° the yaw-only estimate cannot find the pose.
#[test]
fn gravity_hints_register_a_yaw_between_levelled_maps() {
    use crate::registration::gravity::{DeviceFrame, PairPrior};
    let scene = structured_scene(3000, 2);
    let other = structured_scene(3000, 3);
    // world: z up. source_from_world turns z to +y; target_from_world is arbitrary.
    let source_from_world = Sim3::new(
        1.0,
        Rotation3::from_euler_angles(-std::f64::consts::FRAC_PI_2, 0.0, 0.9),
        Vector3::new(1.0, 2.0, 3.0),
    );
    let target_from_world = Sim3::new(
        1.01,
        Rotation3::from_euler_angles(0.3, -0.2, 2.5),
        Vector3::new(-4.0, 0.5, 1.0),
    );
    let truth = target_from_world * source_from_world.inverse();
    let off = Rotation3::from_euler_angles(0.7f64.to_radians(), 0.0, 0.0);
    let up = |f: &Sim3| (off * (f.rotation * Vector3::z())).into();
    let opts = PrepareOptions::default();
    let ps = prepare(&scene.transformed(&source_from_world), &opts).unwrap();
    let pt = prepare(&other.transformed(&target_from_world), &opts).unwrap();
    let hint_s = DeviceFrame::new(up(&source_from_world), true, 1.0, 0.02).unwrap();
    let hint_t = DeviceFrame::new(up(&target_from_world), true, 1.0, 0.02).unwrap();
    let prior = PairPrior::between(&hint_s, &hint_t);
    let mut registrar = Registrar::classical();
    let ropts = RegisterOptions {
        mode: Mode::Sim3,
        method: Method::Fpfh,
        ..RegisterOptions::default()
    };
    let d = registrar
        .register_prepared_with(&ps, &pt, &ropts, Some(&prior))
        .expect("registers");
    let r = &d.registration;
    let err = rotation_error_deg(&r.target_from_source, &truth);
    assert!(err < 3.0, "{err}°");
    assert!((r.target_from_source.scale / 1.01 - 1.0).abs() < 0.04);
    // The final full ICP may tilt within the hints' accuracies, no further.
    assert!(prior.tilt_deg(&r.target_from_source) <= prior.max_tilt_deg);
    // The returned pair is reached from the maps' own frames: the map-frame estimate scores on
    // it as the registration says (the merge gate judges it there).
    let on_pair = normalised_transform(&d.source, &d.target, &r.target_from_source);
    let rescored = ropts
        .verify
        .score(&d.source, &d.target, &on_pair, ropts.verify.max_points);
    assert!(r.score > 0.5, "{}", r.score);
    assert!(
        (rescored - r.score).abs() < 1e-6,
        "{rescored} against {}",
        r.score
    );
    assert!(r.timings.iter().any(|t| t.stage == "untilt"));
    assert_eq!(r.mode, Mode::Sim3);
    assert_eq!(r.timings[0].stage, "level");
    assert!(
        !r.timings.iter().any(|t| t.stage.starts_with("match@")),
        "no scale search"
    );
    // A wrong hint: the source's up 60° off. No yaw between the levelled frames is right.
    let wrong = Rotation3::from_euler_angles(60f64.to_radians(), 0.0, 0.0);
    let bad_s = DeviceFrame::new((wrong * hint_s.up).into(), true, 1.0, 0.02).unwrap();
    let bad = PairPrior::between(&bad_s, &hint_t);
    let found = registrar.register_prepared_with(&ps, &pt, &ropts, Some(&bad));
    if let Ok(d) = found {
        let err = rotation_error_deg(&d.registration.target_from_source, &truth);
        assert!(err > 20.0, "{err}°");
    }
}

/// ICP between two maps with device frames refines a yaw and a translation only: from a pose
/// a few degrees of yaw off it converges to the truth, and it never tilts one map against
/// the other.
#[test]
fn refinement_with_device_frames_keeps_the_tilt() {
    use crate::registration::gravity::{DeviceFrame, PairPrior};
    let scene = structured_scene(3000, 2);
    let source_from_world = Sim3::new(
        1.0,
        Rotation3::from_euler_angles(-std::f64::consts::FRAC_PI_2, 0.0, 0.9),
        Vector3::new(1.0, 2.0, 3.0),
    );
    let target_from_world = Sim3::new(
        1.0,
        Rotation3::from_euler_angles(0.3, -0.2, 2.5),
        Vector3::new(-4.0, 0.5, 1.0),
    );
    let truth = target_from_world * source_from_world.inverse();
    let up = |f: &Sim3| (f.rotation * Vector3::z()).into();
    let opts = PrepareOptions::default();
    let ps = prepare(&scene.transformed(&source_from_world), &opts).unwrap();
    let pt = prepare(&scene.transformed(&target_from_world), &opts).unwrap();
    let hint = |f: &Sim3| DeviceFrame::new(up(f), true, 1.0, 0.02).unwrap();
    let prior = PairPrior::between(&hint(&source_from_world), &hint(&target_from_world));
    // 3° of yaw about the world's up, and a shift, in the target frame.
    let world_yaw = Sim3::new(
        1.0,
        Rotation3::from_axis_angle(&Vector3::z_axis(), 3f64.to_radians()),
        Vector3::new(0.05, -0.03, 0.0),
    );
    let init = target_from_world * world_yaw * source_from_world.inverse();
    assert!(prior.tilt_deg(&init) < 1e-6);
    let ropts = RegisterOptions::default();
    let (refined, fitness) =
        refine_prepared_with(&ps, &pt, &init, &ropts, Some(&prior)).expect("refines");
    assert!(fitness > 0.5, "{fitness}");
    assert!(rotation_error_deg(&refined, &truth) < 0.5, "{refined:?}");
    assert!(
        prior.tilt_deg(&refined) < 1e-6,
        "{}",
        prior.tilt_deg(&refined)
    );
    // Without a prior it is `refine_prepared`.
    assert_eq!(
        refine_prepared_with(&ps, &pt, &init, &ropts, None),
        refine_prepared(&ps, &pt, &init, &ropts)
    );
}

#[test]
fn overlap_verification_overrules_a_larger_wrong_consensus() {
    let (ps, pt, map_t_from_s) = moved_pair();
    let mut matcher = DecoyMatcher {
        target_from_source_map: map_t_from_s,
    };
    let run = |matcher: &mut DecoyMatcher, hypotheses: usize| {
        let mut opts = RegisterOptions::default();
        opts.ransac.hypotheses = hypotheses;
        let d = estimate_pair(matcher, String::new(), &ps, &pt, &opts, opts.mode.into())
            .expect("estimate");
        rotation_error_deg(&d.registration.target_from_source, &map_t_from_s)
    };
    // One hypothesis: the correspondences' favourite, the decoy.
    let err = run(&mut matcher, 1);
    assert!(err > 45.0, "the decoy should win on consensus, got {err}°");
    // Several: the truth overlaps the target far better and is kept.
    let err = run(&mut matcher, 4);
    assert!(
        err < 2.0,
        "overlap verification kept an estimate {err}° off"
    );
    let mut bad = RegisterOptions::default();
    bad.verify.refine = 0;
    assert!(matches!(
        Registrar::classical().register_prepared(&ps, &pt, &bad),
        Err(RegisterError::InvalidOptions(m)) if m.contains("verify.refine")
    ));
    let mut bad = RegisterOptions::default();
    bad.ransac.hypotheses = 0;
    assert!(matches!(
        Registrar::classical().register_prepared(&ps, &pt, &bad),
        Err(RegisterError::InvalidOptions(m)) if m.contains("hypotheses")
    ));
}

#[test]
fn verify_options_parse_under_their_old_name_too() {
    let new: RegisterOptions =
        serde_json::from_str(r#"{"verify": {"radius": 0.2, "refine": 2}}"#).expect("parses");
    let old: RegisterOptions =
        serde_json::from_str(r#"{"hybrid": {"radius": 0.2, "refine": 2}}"#).expect("parses");
    assert_eq!(new, old);
    assert_eq!((new.verify.radius, new.verify.refine), (0.2, 2));
    assert_eq!(new.verify.max_points, VerifyOptions::default().max_points);
    assert!(serde_json::from_str::<RegisterOptions>(r#"{"verify": {"radious": 1}}"#).is_err());
}

#[test]
fn classical_registrar_resolves_methods() {
    let r = Registrar::classical();
    assert_eq!(r.resolve(Method::Auto).unwrap(), ResolvedMethod::Fpfh);
    assert_eq!(r.resolve(Method::Fpfh).unwrap(), ResolvedMethod::Fpfh);
    for m in [Method::Network, Method::Hybrid] {
        assert!(matches!(
            r.resolve(m),
            Err(RegisterError::NetworkUnavailable(u)) if u.method.method() == m
        ));
    }
    assert!(serde_json::from_str::<RegisterOptions>(r#"{"method": "sift"}"#).is_err());
    let why = Registrar::without_network("library missing");
    let e = why.resolve(Method::Network).unwrap_err().to_string();
    assert_eq!(
        e,
        "registration method \"network\" is not available: library missing"
    );
}

#[test]
fn the_registrar_describes_each_cloud_once() {
    let (ps, pt, _) = moved_pair();
    // Sim(3) with the retries always run: the source at three scales, the target once.
    let opts = RegisterOptions {
        mode: Mode::Sim3,
        scale_search_accept: 2.0,
        ..Default::default()
    };
    let mut r = Registrar::classical();
    let first = r.register_prepared(&ps, &pt, &opts).expect("registers");
    assert_eq!(r.fpfh_cache_stats(), (2, 4));
    // A registration of the same maps again (as a server worker sees a stored map) is
    // described from the cache only, and gives the same transform.
    let again = r.register_prepared(&ps, &pt, &opts).expect("registers");
    assert_eq!(r.fpfh_cache_stats(), (8, 4));
    assert_eq!(first.target_from_source, again.target_from_source);
    let mut uncached = Registrar::classical().with_fpfh_cache(0);
    let cold = uncached
        .register_prepared(&ps, &pt, &opts)
        .expect("registers");
    assert_eq!(cold.target_from_source, first.target_from_source);
    assert_eq!(uncached.fpfh_cache_stats(), (0, 6));
}

/// Two different crops of one scene, 2.5× apart: each cloud's own normalisation sees a
/// different extent, so the normalised pair is not at scale 1 and only an estimated scale
/// gets the pair right (Umeyama's in RANSAC, refined by ICP; either alone recovers it, so
/// forcing one to 1 fails `scale_search_retries_the_matcher_at_another_relative_scale`
/// and the Umeyama tests, not this one).
#[test]
fn the_sim3_scale_comes_from_the_correspondences_not_the_extents() {
    let scene = structured_scene(4000, 6);
    let crop = |keep: &dyn Fn(&Point3<f64>) -> bool| {
        let idx: Vec<usize> = (0..scene.len())
            .filter(|&i| keep(&scene.points()[i]))
            .collect();
        scene.select(&idx)
    };
    let source = crop(&|p| p.x < 0.0);
    let target_from_source = Sim3::new(
        2.5,
        Rotation3::from_euler_angles(0.4, -0.3, 2.2),
        Vector3::new(3.0, -7.0, 2.0),
    );
    let target = crop(&|p| p.y > -2.5).transformed(&target_from_source);
    let prep = PrepareOptions::default();
    let (ps, pt) = (
        prepare(&source, &prep).unwrap(),
        prepare(&target, &prep).unwrap(),
    );
    let (ns, nt) = normalise_pair(&ps, &pt, Mode::Sim3);
    let relative = normalised_transform(&ns, &nt, &target_from_source).scale;
    assert!(
        (relative - 1.0).abs() > 0.1,
        "the crops' extents carry the scale ({relative}): not a test of the estimate"
    );
    let opts = RegisterOptions {
        mode: Mode::Sim3,
        method: Method::Fpfh,
        ..RegisterOptions::default()
    };
    let r = register_prepared(&ps, &pt, &opts).expect("registers");
    let t = &r.target_from_source;
    assert!(
        (t.scale / 2.5 - 1.0).abs() < 0.02,
        "scale {} (normalised pair at {relative})",
        t.scale
    );
    let err = rotation_error_deg(t, &target_from_source);
    assert!(err < 2.0, "{err}°");
}
