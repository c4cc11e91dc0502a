//! The automatic-merge policy, shared by the server and the in-process fleet simulation
//! ([`crate::merge::simulate`]): which stored maps a new map is registered against, what one
//! registration becomes (an accepted edge, or a rejection with its reasons), and the weight an
//! accepted edge carries into the graph.

use serde::{Deserialize, Serialize};

use crate::geometry::transform::Sim3;
use crate::merge::confidence;
use crate::merge::descriptor::GlobalDescriptor;
use crate::merge::evidence::Evidence;
use crate::merge::gate::{
    estimate_overlap, is_tentative, matcher_agreement, quality_gate, Agreement, GateOptions,
    PairHints, Rejection,
};
use crate::merge::retrieval::{self, Vocabulary};
use crate::registration::gravity::PairPrior;
use crate::registration::pipeline::{
    normalised_pair_score, Detailed, HybridScreen, RegisterError, RegisterOptions, Registrar,
    Registration, StageTiming,
};
use crate::registration::prepare::{NormalisedPair, Prepared};

/// How many stored maps a new map is registered against.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CandidateOptions {
    /// Up to this many stored maps, every one is a candidate (default 16) ...
    pub all_candidates_up_to: usize,
    /// ... beyond it, the `top_k` nearest by global descriptor (default 8).
    pub top_k: usize,
    /// With method `hybrid`, the network runs on a candidate only when fpfh's score lies in
    /// `[min_fpfh_score, max_fpfh_score)` (default: always). A trade of recall for speed: with
    /// `[0.2, 0.6)` two validation fleets merged at a pair recall of 18 and 26 % instead of 43
    /// and 26 %, the first 3.3× faster (docs/merging.md).
    pub screen: HybridScreen,
    /// Fleet simulation only ([`crate::merge::simulate`]; the server does not run it): a new
    /// map its pair registrations leave alone is then registered against the merged maps of
    /// up to this many components of two or more maps ([`crate::merge::component`]). Default
    /// 0: on tuning fleets t1 and t2 (hybrid, `components = 2`) 34 such registrations found no
    /// right pose and left pair recall unchanged (docs/merging.md).
    pub components: usize,
    /// Register each candidate pair both ways (new map onto the stored one, and the stored one
    /// onto the new map, inverted) and keep the estimate with the higher two-way score on the
    /// pair ([`register_pair`]). Twice the registration work; on the overlapping pairs of
    /// report fleets r8 and r9 one direction alone found 11 and 15 right poses, either
    /// direction 17 and 16, and where only one was right it scored higher in all 15 such pairs
    /// (docs/merging.md).
    pub both_directions: bool,
    /// After each upload (the server: after the upload's last registration job), up to this
    /// many pairs of maps of the new map's component that no edge of the graph joins directly
    /// are refined by ICP from the pose the graph implies and, where ICP keeps them
    /// consistent, added as loop edges ([`crate::merge::closure`]); 0: off. Replayed over
    /// order 0, 8 closures raise pair recall from 91 to 92 of 131 pairs on the tuning fleets
    /// and from 35 to 38 of 93 on report fleets r8–r10, and lower the wrong-pose pairs from 4
    /// to 2 and from 7 to 4; 2 and 32 give the same (docs/merging.md).
    pub closures: usize,
}

impl Default for CandidateOptions {
    fn default() -> Self {
        Self {
            all_candidates_up_to: 16,
            top_k: 8,
            screen: HybridScreen::default(),
            components: 0,
            both_directions: true,
            closures: 8,
        }
    }
}

/// The options of an automatic registration: `base` (the configured mode, method and
/// pipeline options) with the policy's [`CandidateOptions::screen`].
pub fn auto_register_options(base: &RegisterOptions, opts: &CandidateOptions) -> RegisterOptions {
    RegisterOptions {
        hybrid_screen: opts.screen.clone(),
        ..base.clone()
    }
}

/// Registers `source` onto `target` (both prepared, in their maps' frames) with `opts` and,
/// with `both_directions`, also `target` onto `source`; the reverse estimate is inverted and
/// scored on this pair ([`pair_score`], the forward registration's score). Returns the estimate
/// with the higher score (the forward one on ties), with both runs' timings (the reverse one's
/// stages prefixed `reverse `) and the other direction's estimate
/// ([`Registration::other_direction`]); an error only when every direction failed (the
/// forward one's), together with the pair as the forward direction normalised it. With a
/// `prior` (both maps' device frames) both directions are gravity-aligned
/// ([`Registrar::register_prepared_with`]).
pub fn register_pair(
    registrar: &mut Registrar,
    source: &Prepared,
    target: &Prepared,
    opts: &RegisterOptions,
    both_directions: bool,
    prior: Option<&PairPrior>,
) -> Result<PairRegistration, RegisterError> {
    let forward = {
        let _s = tracing::info_span!("forward").entered();
        registrar
            .register_prepared_with(source, target, opts, prior)
            .map(Detailed::into_parts)
    };
    if !both_directions {
        return forward.map(PairRegistration::from);
    }
    let reverse = {
        let _s = tracing::info_span!("reverse").entered();
        let swapped = prior.map(PairPrior::swapped);
        registrar
            .register_prepared_with(target, source, opts, swapped.as_ref())
            .map(|d| d.registration)
    };
    // The reverse estimate is judged in the forward pair's frames (normalised here only when
    // the forward direction found nothing).
    let (forward, normalised) = match forward {
        Ok((f, pair)) => (Ok(f), pair),
        Err(e) => (Err(e), NormalisedPair::new(source, target, opts.mode)),
    };
    let reverse = reverse.map(|r| inverted(r, &normalised, opts));
    let registration = match (forward, reverse) {
        (Ok(f), Ok(r)) => {
            let timings: Vec<StageTiming> = f.timings.iter().chain(&r.timings).cloned().collect();
            let (mut kept, other) = if r.score > f.score { (r, f) } else { (f, r) };
            kept.timings = timings;
            kept.other_direction = Some(other.target_from_source);
            kept
        }
        (Ok(f), Err(_)) => f,
        (Err(_), Ok(r)) => r,
        (Err(e), Err(_)) => return Err(e),
    };
    Ok(PairRegistration {
        registration,
        normalised,
    })
}

/// A registration of a pair ([`register_pair`]) and the pair normalised as the forward
/// direction normalised it ([`crate::registration::prepare::normalise_pair`]): what the gate
/// measures its evidence in ([`judge`]).
pub struct PairRegistration {
    pub registration: Registration,
    pub normalised: NormalisedPair,
}

impl From<(Registration, NormalisedPair)> for PairRegistration {
    fn from((registration, normalised): (Registration, NormalisedPair)) -> Self {
        Self {
            registration,
            normalised,
        }
    }
}

/// A registration of the target onto the source, as one of the source onto the target: its
/// transforms (and its matchers') inverted, its score judged on the forward pair, point counts
/// swapped, timings' stages prefixed `reverse `.
fn inverted(r: Registration, forward: &NormalisedPair, opts: &RegisterOptions) -> Registration {
    let target_from_source = r.target_from_source.inverse();
    Registration {
        target_from_source,
        score: normalised_pair_score(forward, &target_from_source, opts),
        candidates: r
            .candidates
            .into_iter()
            .map(|mut c| {
                c.target_from_source = c.target_from_source.map(|t| t.inverse());
                c
            })
            .collect(),
        reversed: true,
        source_points: r.target_points,
        target_points: r.source_points,
        timings: r
            .timings
            .into_iter()
            .map(|t| StageTiming {
                stage: format!("reverse {}", t.stage),
                ms: t.ms,
            })
            .collect(),
        ..r
    }
}

/// The stored maps to register a new map (descriptor `new`) against: all of `stored` while
/// there are at most `all_candidates_up_to`, else the `top_k` nearest by
/// [`retrieval::fused_distance`] of the global descriptors' distance and the bundled
/// vocabulary's word similarity (0 where either map has no words under it; ties: earlier
/// first). Returns indices into `stored`, in `stored`'s order when all are taken, nearest
/// first otherwise. `O(N · W)` for `N` stored maps of about `W` distinct words each.
pub fn candidates(
    new: &GlobalDescriptor,
    stored: &[&GlobalDescriptor],
    opts: &CandidateOptions,
) -> Vec<usize> {
    if stored.len() <= opts.all_candidates_up_to {
        return (0..stored.len()).collect();
    }
    let vocabulary = Vocabulary::bundled();
    // The new map's vector, dense: each stored map's similarity is then one pass over its own
    // words.
    let mine: Option<Vec<f32>> = new.weights_under(vocabulary).map(|w| {
        let mut dense = vec![0.0; vocabulary.len()];
        for &(word, x) in w {
            if let Some(slot) = dense.get_mut(word as usize) {
                *slot = x;
            }
        }
        dense
    });
    let mut by_distance: Vec<(f64, usize)> = stored
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let similarity = match (&mine, d.weights_under(vocabulary)) {
                (Some(q), Some(b)) => b
                    .iter()
                    .map(|&(word, x)| q.get(word as usize).map_or(0.0, |y| x * y))
                    .sum(),
                _ => 0.0,
            };
            (retrieval::fused_distance(new.distance(d), similarity), i)
        })
        .collect();
    by_distance.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    by_distance.truncate(opts.top_k);
    by_distance.into_iter().map(|(_, i)| i).collect()
}

/// What the policy makes of one registration between two stored maps.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    /// [`estimate_overlap`] under the registration's transform.
    pub overlap: f64,
    /// What the transform does to the two maps' surfaces ([`Evidence::measure`]).
    pub evidence: Evidence,
    /// The merge confidence of that evidence ([`crate::merge::confidence::confidence`]).
    pub confidence: f64,
    /// Every failed gate check; empty: accepted.
    pub rejections: Vec<Rejection>,
    /// Failed only `merge.min_score` and `merge.min_confidence`, neither below its cycle floor
    /// ([`is_tentative`]): a graph edge only when a consistent triangle supports it.
    pub tentative: bool,
    /// Hybrid with both matchers' estimates: how far apart they are ([`matcher_agreement`]).
    /// Recorded as evidence only: on fleets it did not separate right from wrong poses (both
    /// matchers' estimates end in the same ICP, so they are not independent; docs/merging.md).
    pub agreement: Option<Agreement>,
}

impl Verdict {
    pub fn accepted(&self) -> bool {
        self.rejections.is_empty()
    }

    /// The rejections as one line (`"; "`-separated), empty when accepted.
    pub fn reason(&self) -> String {
        self.rejections
            .iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join("; ")
    }
}

/// Gates a registration of `source` onto `target` (both prepared, in their maps' frames), with
/// what their device frames say (`hints`).
pub fn judge(
    reg: &Registration,
    source: &Prepared,
    target: &Prepared,
    normalised: &NormalisedPair,
    gate: &GateOptions,
    hints: PairHints,
) -> Verdict {
    let overlap = estimate_overlap(
        source,
        target,
        &reg.target_from_source,
        gate.overlap_radius_spacings,
    );
    let agreement = matcher_agreement(reg, source, target);
    let evidence = Evidence::measure(reg, source, target, normalised);
    let confidence = confidence::confidence(&evidence);
    verdict(
        &reg.target_from_source,
        evidence,
        confidence,
        overlap,
        agreement,
        gate,
        hints,
    )
}

/// The gate's verdict on a transform with this evidence, its merge `confidence` (the bundled
/// model's in [`judge`]; a replay may pass another model's) and estimated overlap: what
/// [`judge`] returns, and what a recorded registration is judged by again under other settings.
pub fn verdict(
    target_from_source: &Sim3,
    evidence: Evidence,
    confidence: f64,
    overlap: f64,
    agreement: Option<Agreement>,
    gate: &GateOptions,
    hints: PairHints,
) -> Verdict {
    let rejections = quality_gate(
        target_from_source,
        &evidence,
        confidence,
        overlap,
        gate,
        hints,
    );
    let tentative = is_tentative(&rejections, gate);
    Verdict {
        overlap,
        evidence,
        confidence,
        rejections,
        tentative,
        agreement,
    }
}

/// The weight of a graph edge: its registration's merge confidence
/// ([`crate::merge::confidence`]; at least 1e-9, so every edge counts).
pub fn edge_weight(confidence: f64) -> f64 {
    if confidence.is_finite() {
        confidence.max(1e-9)
    } else {
        1e-9
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::cloud::PointCloud;
    use nalgebra::Point3;

    fn descriptor(stretch: f64) -> GlobalDescriptor {
        let pts: Vec<Point3<f64>> = (0..400)
            .map(|i| {
                let t = i as f64 / 400.0;
                Point3::new(t * stretch, (t * 37.0).sin(), (t * 11.0).cos() * 0.3)
            })
            .collect();
        GlobalDescriptor::compute(&PointCloud::without_viewpoints(pts).unwrap())
    }

    /// Beyond the limit, candidates are ranked by the fused distance of the global descriptor
    /// and the words (the scan's dense scoring gives exactly [`Vocabulary::similarity`]); a
    /// map without words counts as sharing none.
    #[test]
    fn candidates_rank_by_descriptor_and_words() {
        use crate::dataset::synth::{generate, SynthOptions};
        let v = Vocabulary::bundled();
        let scene = |seed: u64| {
            GlobalDescriptor::compute(
                &generate(&SynthOptions::varied(seed), seed)
                    .to_cloud()
                    .expect("cloud"),
            )
        };
        let mut stored: Vec<GlobalDescriptor> = (1..=6).map(scene).collect();
        stored[3].words = Default::default();
        let new = scene(7);
        let refs: Vec<&GlobalDescriptor> = stored.iter().collect();
        let opts = CandidateOptions {
            all_candidates_up_to: 0,
            top_k: 6,
            ..CandidateOptions::default()
        };
        let got = candidates(&new, &refs, &opts);
        let fused = |d: &GlobalDescriptor| {
            let s = v.similarity(new.words_under(v).expect("words"), &d.words);
            retrieval::fused_distance(new.distance(d), s)
        };
        let mut expected: Vec<usize> = (0..stored.len()).collect();
        expected.sort_by(|&a, &b| {
            fused(&stored[a])
                .total_cmp(&fused(&stored[b]))
                .then(a.cmp(&b))
        });
        assert_eq!(got, expected);
        assert!(stored
            .iter()
            .any(|d| fused(d) < 0.5 * new.distance(d) - 0.01));
    }

    #[test]
    fn every_map_is_a_candidate_until_the_limit_then_the_nearest() {
        let stored: Vec<GlobalDescriptor> = [1.0, 8.0, 1.1, 4.0].map(descriptor).to_vec();
        let refs: Vec<&GlobalDescriptor> = stored.iter().collect();
        let new = descriptor(1.05);
        let all = CandidateOptions {
            all_candidates_up_to: 4,
            top_k: 1,
            ..CandidateOptions::default()
        };
        assert_eq!(candidates(&new, &refs, &all), vec![0, 1, 2, 3]);
        let few = CandidateOptions {
            all_candidates_up_to: 3,
            top_k: 2,
            ..CandidateOptions::default()
        };
        let got = candidates(&new, &refs, &few);
        assert_eq!(got.len(), 2);
        assert!(got.contains(&0) && got.contains(&2), "{got:?}");
    }

    #[test]
    fn both_directions_keep_the_better_estimate_and_every_timing() {
        use crate::geometry::transform::{angle_between, Mode};
        use crate::registration::prepare::prepare;
        use crate::registration::Method;
        let scene =
            crate::dataset::synth::generate(&crate::dataset::synth::SynthOptions::small(), 3)
                .to_cloud()
                .unwrap();
        let n = scene.len();
        let a = scene.select(&(0..n * 3 / 4).collect::<Vec<_>>());
        let moved = Sim3::new(
            1.7,
            nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.1),
            nalgebra::Vector3::new(2.0, -1.0, 0.5),
        );
        let b = scene
            .select(&(n / 4..n).collect::<Vec<_>>())
            .transformed(&moved);
        let opts = RegisterOptions {
            mode: Mode::Sim3,
            method: Method::Fpfh,
            ..RegisterOptions::default()
        };
        let (pa, pb) = (
            prepare(&a, &opts.prepare).unwrap(),
            prepare(&b, &opts.prepare).unwrap(),
        );
        let mut registrar = Registrar::classical();
        let one = register_pair(&mut registrar, &pb, &pa, &opts, false, None)
            .unwrap()
            .registration;
        let pair = register_pair(&mut registrar, &pb, &pa, &opts, true, None).unwrap();
        // The pair comes back normalised as the forward direction (and the gate) see it.
        let fresh = NormalisedPair::new(&pb, &pa, opts.mode);
        assert_eq!(
            (
                pair.normalised.source.normalised_from_map,
                pair.normalised.target.normalised_from_map
            ),
            (
                fresh.source.normalised_from_map,
                fresh.target.normalised_from_map
            )
        );
        let both = pair.registration;
        assert!(!one.reversed);
        assert_eq!(one.other_direction, None);
        // Both directions of this easy pair land on one pose.
        let agreement = crate::merge::gate::direction_agreement(&both, &pb, &pa).unwrap();
        assert!(agreement.rotation_deg < 2.0, "{agreement:?}");
        assert!(
            both.score >= one.score - 1e-12,
            "{} < {}",
            both.score,
            one.score
        );
        assert!(both.timings.iter().any(|t| t.stage.starts_with("reverse ")));
        assert!(both
            .timings
            .iter()
            .any(|t| !t.stage.starts_with("reverse ")));
        // a = moved⁻¹ · b: the kept estimate, whichever direction, is a_from_b.
        let truth = moved.inverse();
        let rot = angle_between(&both.target_from_source.rotation, &truth.rotation).to_degrees();
        assert!(rot < 2.0, "rotation error {rot}°");
        assert!((both.target_from_source.scale / truth.scale - 1.0).abs() < 0.05);
        // The score of the kept estimate is the pair's, as the forward registration would have it.
        let rescored =
            crate::registration::pipeline::pair_score(&pb, &pa, &both.target_from_source, &opts);
        assert!(
            (rescored - both.score).abs() < 1e-9,
            "{rescored} vs {}",
            both.score
        );
    }

    /// The verdict carries the gate's rejections: a registration below the confidence floor
    /// is refused (tentative above the cycle floors), one whose overlap leaves the pose free
    /// is refused outright, a confident and stable one is accepted.
    #[test]
    fn the_verdict_keeps_the_gates_rejections() {
        let gate = GateOptions::default();
        let good = Evidence {
            score: 0.8,
            tight_score: 0.7,
            normal_agreement: 0.95,
            residual: 0.2,
            violation: 0.0,
            inliers: 50,
            inlier_ratio: 0.3,
            fitness: 0.8,
            direction_disagreement: Some(0.1),
            ambiguity: 0.2,
            stability: Some(0.05),
        };
        let t = Sim3::identity();
        let accepted = verdict(&t, good, 0.99, 0.6, None, &gate, PairHints::default());
        assert!(
            accepted.rejections.is_empty() && !accepted.tentative,
            "{accepted:?}"
        );
        let doubtful = verdict(&t, good, 0.5, 0.6, None, &gate, PairHints::default());
        assert_eq!(doubtful.rejections.len(), 1, "{doubtful:?}");
        assert!(doubtful.tentative);
        let flat = Evidence {
            stability: Some(1e-6),
            ..good
        };
        let refused = verdict(&t, flat, 0.99, 0.6, None, &gate, PairHints::default());
        assert!(
            refused
                .rejections
                .iter()
                .any(|r| r.to_string().contains("merge.min_stability")),
            "{refused:?}"
        );
        assert!(!refused.tentative);
    }

    #[test]
    fn edge_weights_are_positive() {
        assert_eq!(edge_weight(0.5), 0.5);
        assert_eq!(edge_weight(0.0), 1e-9);
        assert_eq!(edge_weight(f64::NAN), 1e-9);
    }
}
