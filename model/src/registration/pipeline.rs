//! The registration pipeline: prepare → normalise the pair → match → robust estimation →
//! verification → ICP polish, with a `tracing` span and a wall-time entry per stage.
//!
//! Robust estimation keeps several distinct hypotheses ([`RansacOptions::hypotheses`]); in
//! Sim(3) the source is matched again at other relative scales
//! ([`RegisterOptions::scale_search`]). Verification screens every hypothesis by the two-way
//! overlap of the clouds under it, refines the best few by a short ICP, keeps the best overlap
//! ([`VerifyOptions`]) and polishes that one by the full ICP: the correspondences propose, the
//! geometry of the whole clouds decides.
//!
//! Frames: the matcher and the estimators work in the *normalised* frames of
//! [`crate::registration::prepare::normalise_pair`]; the result is returned in the maps' own frames:
//! `target_from_source = map_from_normalised(target) · T_normalised · normalised_from_map(source)`.

use std::cell::RefCell;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::cloud::PointCloud;
use crate::geometry::transform::{Mode, Sim3};
use crate::registration::estimate::{
    icp, mutual_overlap, ransac, Dof, EstimateError, IcpOptions, RansacOptions,
};
use crate::registration::fpfh::{FpfhMatcher, FpfhOptions};
use crate::registration::gravity::PairPrior;
use crate::registration::hybrid::hybrid;
use crate::registration::matching::{Correspondence, MatchError, Matcher};
use crate::registration::method::{MatcherKind, Method, ResolvedMethod, Unavailable};
use crate::registration::network::{NetworkMatcher, NetworkOptions};
use crate::registration::prepare::{
    normalise_pair, normalised_transform, pair_units, prepare, Normalised, NormalisedPair,
    PrepareError, PrepareOptions, Prepared,
};

pub use super::hybrid::{Candidate, HybridScreen};

/// A verified hypothesis this far (degrees) from the result is a distinct pose
/// ([`Registration::ambiguity`]).
pub const AMBIGUITY_ROTATION_DEG: f64 = 10.0;
/// ... or this far (normalised target units) at the source centroid.
pub const AMBIGUITY_TRANSLATION: f64 = 0.2;

/// Wall time of one pipeline stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTiming {
    pub stage: String,
    pub ms: f64,
}

/// Result of registering a source map onto a target map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Registration {
    /// Maps source-map coordinates into target-map coordinates (both maps' own frames).
    pub target_from_source: Sim3,
    pub mode: Mode,
    /// The matcher whose estimate this is (a hybrid registration reports the candidate it
    /// kept, see [`Registration::candidates`]).
    pub method: MatcherKind,
    /// Name of the network model (its manifest's `name`) when the network ran (method
    /// `network`, or any hybrid registration), else empty.
    #[serde(default)]
    pub model: String,
    /// Hybrid registrations only: every matcher's candidate, the kept one included, in the order
    /// they ran (empty otherwise; non-empty exactly when the registration was hybrid).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub candidates: Vec<Candidate>,
    /// Putative correspondences proposed by the matcher.
    pub correspondences: usize,
    /// Correspondences within the RANSAC inlier threshold of the final transform.
    pub inliers: usize,
    /// `inliers / correspondences` (0 when there are none).
    pub inlier_ratio: f64,
    /// Fraction of prepared source points with a target point within the ICP correspondence
    /// distance (`icp.max_correspondence_distance`, normalised target units) after the final
    /// transform: an overlap estimate that does not depend on the matcher (also measured when
    /// ICP is off).
    pub fitness: f64,
    /// Two-way overlap score of the final transform ([`VerifyOptions`]: the smaller of the two
    /// directions' fractions of points within `verify.radius` of the other cloud, normalised
    /// target units; `merge.min_score`). On fleet registrations it separates right from wrong
    /// poses better than inliers, inlier ratio or fitness; the merge confidence
    /// ([`crate::merge::confidence`]) weighs it with the rest of the evidence.
    pub score: f64,
    /// How well another pose explains the pair: the best two-way score (after the short ICP
    /// of verification) of a verified hypothesis at a pose distinct from the result (more than
    /// [`AMBIGUITY_ROTATION_DEG`] or [`AMBIGUITY_TRANSLATION`] normalised units away at the
    /// source centroid), over the best score of all of them. 0: no distinct pose came close;
    /// near 1: symmetric or repeated geometry, where the pose is not determined by the clouds.
    #[serde(default)]
    pub ambiguity: f64,
    /// The estimate came from registering the target onto the source, inverted (the merge
    /// policy's `both_directions`, [`crate::merge::policy::register_pair`]); its inliers,
    /// correspondences and fitness are that registration's, its score is judged on this pair.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub reversed: bool,
    /// With both directions: the estimate of the direction that was not kept, as a
    /// `target_from_source` of this pair (`None` when one direction ran or only one found a
    /// transform). Two registrations with the roles swapped are separate runs of matcher,
    /// RANSAC and ICP, so where both land on one pose that is evidence
    /// ([`crate::merge::gate::direction_agreement`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub other_direction: Option<Sim3>,
    /// Prepared (subsampled) point counts.
    pub source_points: usize,
    pub target_points: usize,
    pub timings: Vec<StageTiming>,
}

/// How estimates are compared by the two-way overlap of the clouds under them
/// ([`crate::registration::estimate::verify`]), independently of the correspondences that proposed them:
/// every method's choice among RANSAC's distinct hypotheses (when
/// [`RansacOptions::hypotheses`] > 1) and method "hybrid"'s choice between its two matchers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VerifyOptions {
    /// Radius of the two-way overlap score, target normalised units (default 0.1, the paper's
    /// overlap τ).
    pub radius: f64,
    /// Points per direction the score looks at, an evenly strided subset (default 2000;
    /// 0 = all; see `IcpOptions::max_source_points` for why not 5000).
    pub max_points: usize,
    /// Of RANSAC's hypotheses, how many are refined by ICP and scored again (default 6): the
    /// best by overlap *before* refinement (on `screen_points` points per direction), so the
    /// expensive ICP runs on few of them. At least 1.
    pub refine: usize,
    /// Points per direction of the screening score (default 300; 0 = all). Sim(3) with the
    /// default scale search screens up to 3 × 64 hypotheses, so this is kept small.
    pub screen_points: usize,
    /// The refined hypotheses get a short ICP — at most `refine_iterations` iterations on
    /// `refine_points` source points (defaults 10 and 500; 0 iterations = no ICP, only the
    /// score; other ICP options as `icp`) — and only the winner the full `icp` from there, so
    /// that comparing candidates costs a fraction of one full ICP each.
    pub refine_iterations: usize,
    pub refine_points: usize,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        Self {
            radius: 0.1,
            max_points: 2000,
            refine: 6,
            screen_points: 300,
            refine_iterations: 10,
            refine_points: 500,
        }
    }
}

impl VerifyOptions {
    fn validate(&self) -> Result<(), RegisterError> {
        let r = self.radius;
        if !(r.is_finite() && r > 0.0) {
            return Err(RegisterError::InvalidOptions(format!(
                "verify.radius must be a positive number, got {r}"
            )));
        }
        if self.refine == 0 {
            return Err(RegisterError::InvalidOptions(
                "verify.refine must be at least 1".into(),
            ));
        }
        Ok(())
    }

    /// The two-way overlap score of the clouds under `target_from_source`, on `max_points`.
    fn score(
        &self,
        s: &Normalised,
        t: &Normalised,
        target_from_source: &Sim3,
        max_points: usize,
    ) -> f64 {
        mutual_overlap(
            s.cloud.points(),
            &s.index,
            t.cloud.points(),
            &t.index,
            target_from_source,
            self.radius,
            max_points,
        )
        .score()
    }
}

/// The two-way overlap score ([`Registration::score`]) of `source` and `target` under a
/// map-frame `target_from_source`, as a registration with `opts` would record it (the pair
/// normalised by `opts.mode`, `opts.verify`'s radius and points): a transform found against
/// another cloud (e.g. a component's merged map) judged on this pair. 0 for an invalid transform.
pub fn pair_score(
    source: &Prepared,
    target: &Prepared,
    target_from_source: &Sim3,
    opts: &RegisterOptions,
) -> f64 {
    if !target_from_source.is_valid() {
        return 0.0;
    }
    normalised_pair_score(
        &NormalisedPair::new(source, target, opts.mode),
        target_from_source,
        opts,
    )
}

/// [`pair_score`] on a pair already normalised by `opts.mode` (the one its registration used).
pub fn normalised_pair_score(
    pair: &NormalisedPair,
    target_from_source: &Sim3,
    opts: &RegisterOptions,
) -> f64 {
    if !target_from_source.is_valid() {
        return 0.0;
    }
    let t = pair.transform(target_from_source);
    opts.verify
        .score(&pair.source, &pair.target, &t, opts.verify.max_points)
}

/// Why registration failed.
#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error("cannot prepare the {which} map: {source}")]
    Prepare {
        which: &'static str,
        source: PrepareError,
    },
    /// `network` or `hybrid` asked for (or meant by `auto`) without a loaded model.
    #[error(transparent)]
    NetworkUnavailable(#[from] Unavailable),
    #[error("the {0} matcher failed: {1}")]
    Matcher(MatcherKind, #[source] MatchError),
    #[error("invalid options: {0}")]
    InvalidOptions(String),
    #[error("no transform found: {0}")]
    NoTransform(String),
}

/// Options of a registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegisterOptions {
    pub mode: Mode,
    /// The method to run ([`Method`]; `auto` resolves by [`Registrar::resolve`]).
    pub method: Method,
    pub prepare: PrepareOptions,
    pub fpfh: FpfhOptions,
    /// Overrides of the network model's selection constants (methods `network`, `hybrid`).
    pub network: NetworkOptions,
    /// How estimates are compared by the clouds' overlap (RANSAC's hypotheses, and `hybrid`'s
    /// two matchers). Also accepted under its former name `hybrid`.
    #[serde(alias = "hybrid")]
    pub verify: VerifyOptions,
    pub ransac: RansacOptions,
    /// Final refinement (`icp.enabled = false` switches it off).
    pub icp: IcpOptions,
    /// Fewer RANSAC inliers than this is reported as "no transform" (default 6).
    pub min_inliers: usize,
    /// Sim(3) only: besides its own unit, the source is also normalised with its unit times
    /// each of these factors and matched again, and all attempts' hypotheses compete in the
    /// overlap verification. Normalising each partial map by its own extent
    /// leaves the two at a relative scale the matcher must bridge; a retry at another
    /// relative scale gives scale-sensitive features a second chance, at the cost of one
    /// more match per factor. Each factor must be positive and finite, at most 8 of them
    /// (default `[0.7, 1.4]`; `[]` matches once). The effect on recall is recorded in the
    /// model card (`model/weights/README.md`).
    pub scale_search: Vec<f64>,
    /// Skip the scale search's extra matches when the first match's verified best estimate
    /// already reaches this two-way overlap score ([`VerifyOptions`], after its short ICP);
    /// above 1 never skips (default 0.5, chosen on selection cuts: lower values accept
    /// wrong-scale estimates, which often overlap 0.3–0.5). When the first match is not
    /// accepted, its candidates and the retries' are refined in two rounds (`verify.refine`
    /// each).
    pub scale_search_accept: f64,
    /// Method `hybrid` only: when the network runs, by fpfh's result (default: always).
    pub hybrid_screen: HybridScreen,
}

impl Default for RegisterOptions {
    fn default() -> Self {
        Self {
            mode: Mode::Se3,
            method: Method::Auto,
            prepare: PrepareOptions::default(),
            fpfh: FpfhOptions::default(),
            network: NetworkOptions::default(),
            verify: VerifyOptions::default(),
            ransac: RansacOptions::default(),
            icp: IcpOptions::default(),
            min_inliers: 6,
            scale_search: vec![0.7, 1.4],
            scale_search_accept: 0.5,
            hybrid_screen: HybridScreen::default(),
        }
    }
}

/// Most [`RegisterOptions::scale_search`] factors.
pub const MAX_SCALE_SEARCH: usize = 8;

impl RegisterOptions {
    /// Checks the estimation options before any matching, so that a bad value is bad input
    /// ([`RegisterError::InvalidOptions`]) rather than "no transform" from inside an attempt.
    pub fn validate(&self) -> Result<(), RegisterError> {
        self.verify.validate()?;
        let invalid = |e: EstimateError| RegisterError::InvalidOptions(e.to_string());
        self.ransac.validate().map_err(invalid)?;
        self.icp.validate().map_err(invalid)?;
        let screen = &self.hybrid_screen;
        if !(screen.min_fpfh_score.is_finite() && screen.max_fpfh_score.is_finite()) {
            return Err(RegisterError::InvalidOptions(
                "hybrid_screen scores must be finite numbers".into(),
            ));
        }
        if self.scale_search_accept.is_nan() {
            return Err(RegisterError::InvalidOptions(
                "scale_search_accept must be a number".into(),
            ));
        }
        if self.scale_search.len() > MAX_SCALE_SEARCH
            || self
                .scale_search
                .iter()
                .any(|f| !(f.is_finite() && *f > 0.0))
        {
            return Err(RegisterError::InvalidOptions(format!(
                "scale_search takes at most {MAX_SCALE_SEARCH} positive finite factors, got {:?}",
                self.scale_search
            )));
        }
        Ok(())
    }
}

/// Runs registrations: owns the matchers and their state (the network's ONNX sessions and
/// encoder cache, the FPFH descriptor cache), so a worker thread keeps one `Registrar` for its
/// lifetime. The free functions [`register`] and friends use a [`Registrar::classical`] (no
/// network).
pub struct Registrar {
    /// The network matcher, or why there is none (reported when a request asks for it).
    network: Result<NetworkMatcher, String>,
    /// The FPFH matcher; its options are set from each registration's.
    fpfh: FpfhMatcher,
}

impl Default for Registrar {
    fn default() -> Self {
        Self::classical()
    }
}

impl Registrar {
    /// A registrar without a network: `auto` means `fpfh`, `network` is refused.
    pub fn classical() -> Self {
        Self::without_network("no network model is loaded")
    }

    /// A registrar with a network (`auto` is its manifest's `default_method`).
    pub fn with_network(network: NetworkMatcher) -> Self {
        Self {
            network: Ok(network),
            fpfh: FpfhMatcher::default(),
        }
    }

    /// A registrar without a network, remembering why (e.g. the model failed to load), so a
    /// request for `network` is told.
    pub fn without_network(why: impl Into<String>) -> Self {
        Self {
            network: Err(why.into()),
            fpfh: FpfhMatcher::default(),
        }
    }

    /// Sets how many FPFH-described clouds are kept (default
    /// [`crate::registration::fpfh::DEFAULT_DESCRIPTOR_CACHE`]; 0 disables the cache).
    pub fn with_fpfh_cache(mut self, capacity: usize) -> Self {
        self.fpfh = std::mem::take(&mut self.fpfh).with_cache_capacity(capacity);
        self
    }

    /// (hits, misses) of the FPFH descriptor cache since creation.
    pub fn fpfh_cache_stats(&self) -> (u64, u64) {
        self.fpfh.cache_stats()
    }

    /// The loaded network matcher, if any.
    pub fn network(&self) -> Option<&NetworkMatcher> {
        self.network.as_ref().ok()
    }

    /// Why there is no network matcher (`None` when one is loaded).
    pub fn network_missing(&self) -> Option<&str> {
        self.network.as_ref().err().map(String::as_str)
    }

    /// Methods that can run here (`fpfh`, and `network` and `hybrid` when a model is loaded).
    pub fn available(&self) -> Vec<ResolvedMethod> {
        if self.network.is_ok() {
            vec![
                ResolvedMethod::Fpfh,
                ResolvedMethod::Network,
                ResolvedMethod::Hybrid,
            ]
        } else {
            vec![ResolvedMethod::Fpfh]
        }
    }

    /// The method `auto` stands for here: the loaded model's manifest's `default_method`, or
    /// `fpfh` when no model is loaded.
    pub fn auto_method(&self) -> ResolvedMethod {
        self.network()
            .map_or(ResolvedMethod::Fpfh, |n| n.manifest().default_method)
    }

    /// What `method` runs here by [`Method::resolve`] (`auto` → [`Registrar::auto_method`]),
    /// or why it cannot (a method that needs the network without one loaded).
    pub fn resolve(&self, method: Method) -> Result<ResolvedMethod, RegisterError> {
        Ok(method.resolve(self.auto_method(), self.network_missing())?)
    }

    /// Registers `source` onto `target` (both in their own frames).
    pub fn register(
        &mut self,
        source: &PointCloud,
        target: &PointCloud,
        opts: &RegisterOptions,
    ) -> Result<Registration, RegisterError> {
        self.register_detailed(source, target, opts)
            .map(|d| d.registration)
    }

    /// [`Registrar::register`], also returning normalised clouds and correspondences.
    pub fn register_detailed(
        &mut self,
        source: &PointCloud,
        target: &PointCloud,
        opts: &RegisterOptions,
    ) -> Result<Detailed, RegisterError> {
        self.register_detailed_with(source, target, opts, None)
    }

    /// [`Registrar::register_detailed`] with what the devices know of the maps' frames
    /// ([`Registrar::register_prepared_with`]).
    pub fn register_detailed_with(
        &mut self,
        source: &PointCloud,
        target: &PointCloud,
        opts: &RegisterOptions,
        prior: Option<&PairPrior>,
    ) -> Result<Detailed, RegisterError> {
        self.resolve(opts.method)?;
        let clock = Clock::new();
        let (ps, pt) = clock.time("prepare", || {
            rayon::join(
                || prepare(source, &opts.prepare),
                || prepare(target, &opts.prepare),
            )
        });
        let ps = ps.map_err(|e| RegisterError::Prepare {
            which: "source",
            source: e,
        })?;
        let pt = pt.map_err(|e| RegisterError::Prepare {
            which: "target",
            source: e,
        })?;
        let mut d = self.register_prepared_with(&ps, &pt, opts, prior)?;
        prepend_timings(clock, &mut d.registration);
        Ok(d)
    }

    /// Registers two already-prepared maps.
    pub fn register_prepared(
        &mut self,
        source: &Prepared,
        target: &Prepared,
        opts: &RegisterOptions,
    ) -> Result<Registration, RegisterError> {
        self.register_prepared_detailed(source, target, opts)
            .map(|d| d.registration)
    }

    /// [`Registrar::register_prepared`], also returning normalised clouds and correspondences.
    pub fn register_prepared_detailed(
        &mut self,
        source: &Prepared,
        target: &Prepared,
        opts: &RegisterOptions,
    ) -> Result<Detailed, RegisterError> {
        self.register_prepared_with(source, target, opts, None)
    }

    /// [`Registrar::register_prepared_detailed`] with what the devices know of the two maps'
    /// frames: with a [`PairPrior`] both clouds are levelled (up = `+z`), only a yaw, a
    /// translation and a scale (near 1 for two metric maps, with no scale search) are
    /// estimated between them ([`Dof::Yaw`]), and the result is carried back to the maps' own
    /// frames. The returned normalised clouds and estimate are those of the levelled frames;
    /// each cloud's `normalised_from_map` starts from its map's own frame (levelling included),
    /// like every other registration's.
    /// `None`: the full estimate of `opts.mode`.
    pub fn register_prepared_with(
        &mut self,
        source: &Prepared,
        target: &Prepared,
        opts: &RegisterOptions,
        prior: Option<&PairPrior>,
    ) -> Result<Detailed, RegisterError> {
        let Some(prior) = prior else {
            return self.dispatch(source, target, opts, Dof::Full(opts.mode));
        };
        let _span = tracing::info_span!("gravity_aligned", metric = prior.metric).entered();
        let clock = Clock::new();
        let (ls, lt) = clock.time("level", || {
            (
                source.levelled(&prior.source_level),
                target.levelled(&prior.target_level),
            )
        });
        let mut levelled_opts = opts.clone();
        levelled_opts.mode = prior.mode(opts.mode);
        let dof = prior.dof(opts.mode, &opts.ransac);
        let mut d = self.dispatch(&ls, &lt, &levelled_opts, dof)?;
        clock.time("untilt", || untilt(&mut d, &levelled_opts, prior));
        let r = &mut d.registration;
        r.target_from_source = prior.unlevel(&r.target_from_source);
        for c in &mut r.candidates {
            c.target_from_source = c.target_from_source.map(|t| prior.unlevel(&t));
        }
        if let Some(o) = r.other_direction.as_mut() {
            *o = prior.unlevel(o);
        }
        r.mode = opts.mode;
        prepend_timings(clock, r);
        // The normalised clouds stay levelled; their frames are now reached from the maps' own
        // frames, as `target_from_source` is, so that whoever judges the registration on them
        // (the merge gate's evidence, the reverse direction's score) compares like with like.
        let (level_s, level_t) = prior.levelling();
        d.source.normalised_from_map = d.source.normalised_from_map * level_s;
        d.target.normalised_from_map = d.target.normalised_from_map * level_t;
        Ok(d)
    }

    /// Runs the resolved method's matcher(s) with the degrees of freedom `dof`.
    fn dispatch(
        &mut self,
        source: &Prepared,
        target: &Prepared,
        opts: &RegisterOptions,
        dof: Dof,
    ) -> Result<Detailed, RegisterError> {
        let method = self.resolve(opts.method)?;
        opts.validate()?;
        let mut o = opts.fpfh.clone();
        o.seed = opts.prepare.seed;
        self.fpfh.options = o;
        let fpfh = &mut self.fpfh;
        match (method, self.network.as_mut()) {
            (ResolvedMethod::Network | ResolvedMethod::Hybrid, Ok(n)) => {
                n.configure(&opts.network)
                    .map_err(|e| RegisterError::InvalidOptions(e.to_string()))?;
                let name = n.manifest().name.clone();
                if method == ResolvedMethod::Network {
                    return estimate_pair(n, name, source, target, opts, dof);
                }
                let _span = tracing::info_span!("hybrid_registration").entered();
                let classical = estimate_pair(fpfh, String::new(), source, target, opts, dof);
                let fpfh_score = classical.as_ref().map_or(0.0, |d| d.registration.score);
                let learned = if opts.hybrid_screen.runs_network(fpfh_score) {
                    estimate_pair(n, name.clone(), source, target, opts, dof)
                } else {
                    Err(RegisterError::NoTransform(format!(
                        "not run: fpfh's score {fpfh_score:.3} is outside the screen [{}, {})",
                        opts.hybrid_screen.min_fpfh_score, opts.hybrid_screen.max_fpfh_score
                    )))
                };
                hybrid(classical, learned, name)
            }
            _ => estimate_pair(fpfh, String::new(), source, target, opts, dof),
        }
    }
}

/// `clock`'s stages before the ones `r` already has.
fn prepend_timings(clock: Clock, r: &mut Registration) {
    let mut timings = clock.into_timings();
    timings.append(&mut r.timings);
    r.timings = timings;
}

/// The last step of a gravity-aligned registration `d` (between levelled clouds, in `d`'s
/// normalised frames): a full ICP of the pair (`opts.mode`) from the yaw estimate, kept when it
/// tilts the maps against each other by no more than the hints allow (`prior.max_tilt_deg`)
/// and keeps a metric pair's scale within its accuracy. The hints themselves are off by up to
/// their accuracy; a yaw alone would keep that error. Score and fitness are those of the
/// result.
fn untilt(d: &mut Detailed, opts: &RegisterOptions, prior: &PairPrior) {
    let r = &mut d.registration;
    let Some((refined, fitness)) =
        refine_normalised(&d.source, &d.target, &r.target_from_source, opts)
    else {
        return;
    };
    let tilt = crate::registration::estimate::dof::tilt_deg(&refined.rotation);
    let scale_ok = !prior.metric
        || crate::registration::estimate::ScaleRange::metric(prior.scale_accuracy)
            .contains(refined.scale);
    if tilt <= prior.max_tilt_deg && scale_ok {
        let t = normalised_transform(&d.source, &d.target, &refined);
        r.target_from_source = refined;
        r.fitness = fitness;
        r.score = opts
            .verify
            .score(&d.source, &d.target, &t, opts.verify.max_points);
    }
}

/// A registration together with the intermediate data that evaluation needs.
pub struct Detailed {
    pub registration: Registration,
    pub source: Normalised,
    pub target: Normalised,
    pub correspondences: Vec<Correspondence>,
    /// The estimate between the normalised frames.
    pub normalised_target_from_source: Sim3,
}

impl Detailed {
    /// The registration and the pair as it normalised them ([`normalise_pair`] of its source and
    /// target), for the stages that judge it.
    pub fn into_parts(self) -> (Registration, NormalisedPair) {
        (
            self.registration,
            NormalisedPair {
                source: self.source,
                target: self.target,
            },
        )
    }
}

/// Wall time per stage, in the order the stages end. Shared (`&self`) so that a stage can
/// time its own sub-stages (`verify/screen` inside `verify`).
struct Clock(RefCell<Vec<StageTiming>>);

impl Clock {
    fn new() -> Self {
        Self(RefCell::new(Vec::new()))
    }

    fn time<T>(&self, stage: &str, f: impl FnOnce() -> T) -> T {
        let _span = tracing::info_span!("stage", name = stage).entered();
        let t0 = Instant::now();
        let out = f();
        self.push(stage.to_string(), t0.elapsed().as_secs_f64() * 1e3);
        out
    }

    fn push(&self, stage: String, ms: f64) {
        self.0.borrow_mut().push(StageTiming { stage, ms });
    }

    fn into_timings(self) -> Vec<StageTiming> {
        self.0.into_inner()
    }
}

/// Registers `source` onto `target` (both in their own frames) with a
/// [`Registrar::classical`] (FPFH; `network` is refused).
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegisterOptions,
) -> Result<Registration, RegisterError> {
    Registrar::classical().register(source, target, opts)
}

/// [`register`], also returning normalised clouds and correspondences.
pub fn register_detailed(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegisterOptions,
) -> Result<Detailed, RegisterError> {
    Registrar::classical().register_detailed(source, target, opts)
}

/// Registers two already-prepared maps (classical registrar, see [`register`]).
pub fn register_prepared(
    source: &Prepared,
    target: &Prepared,
    opts: &RegisterOptions,
) -> Result<Registration, RegisterError> {
    Registrar::classical().register_prepared(source, target, opts)
}

/// One matching attempt of [`estimate_pair`]: a source normalisation, its correspondences and
/// RANSAC's hypotheses (none when RANSAC failed), mapped to act on the first attempt's
/// normalised source frame.
struct Attempt {
    correspondences: Vec<Correspondence>,
    hypotheses: Vec<Sim3>,
}

impl Attempt {
    fn failed(correspondences: Vec<Correspondence>) -> Self {
        Self {
            correspondences,
            hypotheses: Vec::new(),
        }
    }
}

/// The (score, attempt, estimate) with the highest score; ties go to the earlier.
fn highest(scored: impl IntoIterator<Item = (f64, usize, Sim3)>) -> Option<(f64, usize, Sim3)> {
    scored
        .into_iter()
        .reduce(|a, b| if b.0 > a.0 { b } else { a })
}

/// The state of one [`estimate_pair`] run: the options, both normalised clouds (all transforms
/// act on the first attempt's normalised frames) and the stage clock.
struct PairRun<'a> {
    opts: &'a RegisterOptions,
    /// What the estimators may change ([`Dof::Full`] of `opts.mode`, or a yaw).
    dof: Dof,
    ns: Normalised,
    nt: Normalised,
    clock: Clock,
    /// The short ICP of verification's refined hypotheses.
    quick: IcpOptions,
    /// Every hypothesis verification refined, with its score ([`Registration::ambiguity`]).
    verified: RefCell<Vec<(f64, Sim3)>>,
}

impl PairRun<'_> {
    /// ICP from `init` (with ICP off it only measures the fitness); on failure the initial
    /// estimate is kept with fitness 0.
    fn refine_with(&self, init: Sim3, icp_opts: &IcpOptions) -> (Sim3, f64) {
        refine_pair(&self.ns, &self.nt, self.dof, init, icp_opts)
    }

    /// The full ICP of the chosen estimate.
    fn refine(&self, init: Sim3) -> (Sim3, f64) {
        self.refine_with(init, &self.opts.icp)
    }

    /// Screens (attempt, hypothesis) pairs by overlap on few points, refines the best
    /// `verify.refine` by the short ICP and returns the refined one under which the clouds
    /// overlap most, with that overlap (ties: the earlier, i.e. the first attempt's and the
    /// correspondences' favourite); `None` for no candidates. Sub-stages `<stage>/screen` and
    /// `<stage>/refine` are timed.
    fn verify(&self, stage: &str, candidates: &[(usize, Sim3)]) -> Option<(f64, usize, Sim3)> {
        let v = &self.opts.verify;
        let (ns, nt, dof, quick) = (&self.ns, &self.nt, self.dof, &self.quick);
        // In parallel over hypotheses: each score looks at only `screen_points` points.
        let screened = self.clock.time(&format!("{stage}/screen"), || {
            let mut screened: Vec<(f64, usize, Sim3)> = candidates
                .par_iter()
                .map(|&(k, h)| (v.score(ns, nt, &h, v.screen_points), k, h))
                .collect();
            screened.sort_by(|a, b| b.0.total_cmp(&a.0));
            screened
        });
        // The refinements are independent: in parallel too (order kept, so the tie rule holds).
        let refined: Vec<(f64, usize, Sim3)> = self.clock.time(&format!("{stage}/refine"), || {
            screened[..screened.len().min(v.refine)]
                .par_iter()
                .map(|&(_, k, init)| {
                    let (refined, _) = refine_pair(ns, nt, dof, init, quick);
                    (v.score(ns, nt, &refined, v.max_points), k, refined)
                })
                .collect()
        });
        self.verified
            .borrow_mut()
            .extend(refined.iter().map(|&(score, _, t)| (score, t)));
        highest(refined)
    }

    /// One matching attempt: the source normalised at `factor` times its unit (the first
    /// attempt's own normalisation for `k == 0`), matched and sampled by RANSAC. A RANSAC
    /// failure is an attempt without hypotheses (its reason kept in `failure` if it is the
    /// first); a matcher failure is an error.
    fn attempt(
        &self,
        matcher: &mut dyn Matcher,
        source: &Prepared,
        source_unit: f64,
        k: usize,
        factor: f64,
        failure: &mut Option<String>,
    ) -> Result<Attempt, RegisterError> {
        let opts = self.opts;
        let tag = if k == 0 {
            String::new()
        } else {
            format!("@{factor}")
        };
        let rescaled = (k > 0).then(|| source.normalise(source_unit * factor));
        let src = rescaled.as_ref().unwrap_or(&self.ns);
        let corrs = self
            .clock
            .time(&format!("match{tag}"), || {
                matcher.correspondences(src, &self.nt)
            })
            .map_err(|e| RegisterError::Matcher(matcher.kind(), e))?;
        for (stage, ms) in matcher.take_timings() {
            self.clock.push(format!("match{tag}/{stage}"), ms);
        }
        let tp = self.nt.cloud.points();
        let found = self.clock.time(&format!("ransac{tag}"), || {
            ransac(src.cloud.points(), tp, &corrs, self.dof, &opts.ransac)
        });
        let found = match found {
            Ok(f) if f.inliers.len() >= opts.min_inliers => f,
            Ok(f) => {
                failure.get_or_insert(format!(
                    "only {} of {} correspondences agree (at least {} needed)",
                    f.inliers.len(),
                    corrs.len(),
                    opts.min_inliers
                ));
                return Ok(Attempt::failed(corrs));
            }
            Err(e) => {
                failure.get_or_insert(e.to_string());
                return Ok(Attempt::failed(corrs));
            }
        };
        // Hypotheses act on `src`'s frame; `src_from_ns` carries the first frame into it.
        let src_from_ns = src.normalised_from_map * self.ns.normalised_from_map.inverse();
        let hypotheses = std::iter::once(found.target_from_source)
            .chain(found.alternatives)
            .map(|h| h * src_from_ns)
            .collect();
        Ok(Attempt {
            correspondences: corrs,
            hypotheses,
        })
    }

    /// Whether the first attempt's verified best already reaches `scale_search_accept`
    /// (checked once, before the first retry); also returns that verified best.
    fn first_accepted(&self, first: &Attempt) -> (bool, Option<(f64, usize, Sim3)>) {
        if first.hypotheses.is_empty() || self.opts.scale_search_accept > 1.0 {
            return (false, None);
        }
        let candidates: Vec<(usize, Sim3)> = first.hypotheses.iter().map(|h| (0, *h)).collect();
        let best = self
            .clock
            .time("verify", || self.verify("verify", &candidates));
        let accepted = best.is_some_and(|(score, ..)| score >= self.opts.scale_search_accept);
        (accepted, best)
    }

    /// The winning (attempt, refined estimate, fitness) among every attempt's hypotheses (the
    /// first attempt's only when it was not already verified), by overlap verification, then
    /// the full ICP; a single hypothesis skips verification. `None` when there is none.
    fn choose(
        &self,
        attempts: &[Attempt],
        first: Option<(f64, usize, Sim3)>,
    ) -> Option<(usize, (Sim3, f64))> {
        let candidates: Vec<(usize, Sim3)> = attempts
            .iter()
            .enumerate()
            .filter(|(k, _)| first.is_none() || *k > 0)
            .flat_map(|(k, a)| a.hypotheses.iter().map(move |h| (k, *h)))
            .collect();
        // Stage "verify" (several hypotheses) includes the short ICPs of the refined ones.
        let stage = match (candidates.len(), &first, self.opts.icp.enabled) {
            (_, Some(_), _) => "verify@rest",
            (2.., None, _) => "verify",
            (_, None, true) => "icp",
            (_, None, false) => "fitness",
        };
        self.clock.time(stage, || {
            if let ([(k, only)], None) = (&candidates[..], &first) {
                return Some((*k, self.refine(*only)));
            }
            // The rescaled attempts' best replaces the first attempt's only when strictly
            // better.
            let best = highest(
                [first, self.verify(stage, &candidates)]
                    .into_iter()
                    .flatten(),
            );
            best.map(|(_, k, t)| {
                (
                    k,
                    self.clock.time(&format!("{stage}/icp"), || self.refine(t)),
                )
            })
        })
    }
}

/// ICP of `source` onto `target` from a map-frame `target_from_source` estimate `init` (e.g.
/// the pose a merged-map graph implies), in the pair's normalised frames with `opts.icp` and
/// `opts.mode`. Returns the refined map-frame `target_from_source` and its fitness (the
/// fraction of source points with a target point within the final correspondence distance),
/// or `None` when ICP fails or the result is not a valid Sim(3).
pub fn refine_prepared(
    source: &Prepared,
    target: &Prepared,
    init: &Sim3,
    opts: &RegisterOptions,
) -> Option<(Sim3, f64)> {
    let (ns, nt) = normalise_pair(source, target, opts.mode);
    refine_normalised(&ns, &nt, init, opts)
}

/// [`refine_prepared`] with what the devices know of the two maps' frames: with a
/// [`PairPrior`] both clouds are levelled and ICP may change only a yaw, the translation and
/// (for two metric maps, within their accuracy) the scale ([`PairPrior::dof`]), so the result
/// tilts one map against the other exactly as much as `init` does. `None` prior: as
/// [`refine_prepared`].
pub fn refine_prepared_with(
    source: &Prepared,
    target: &Prepared,
    init: &Sim3,
    opts: &RegisterOptions,
    prior: Option<&PairPrior>,
) -> Option<(Sim3, f64)> {
    let Some(prior) = prior else {
        return refine_prepared(source, target, init, opts);
    };
    let (ls, lt) = (
        source.levelled(&prior.source_level),
        target.levelled(&prior.target_level),
    );
    let mode = prior.mode(opts.mode);
    let (ns, nt) = normalise_pair(&ls, &lt, mode);
    let dof = prior.dof(mode, &opts.ransac);
    let (levelled, fitness) = refine_normalised_with(&ns, &nt, &prior.level(init), opts, dof)?;
    let refined = prior.unlevel(&levelled);
    refined.is_valid().then_some((refined, fitness))
}

/// [`refine_prepared`] on a pair already normalised (by `opts.mode`).
fn refine_normalised(
    ns: &Normalised,
    nt: &Normalised,
    init: &Sim3,
    opts: &RegisterOptions,
) -> Option<(Sim3, f64)> {
    refine_normalised_with(ns, nt, init, opts, opts.mode.into())
}

/// [`refine_normalised`] with the degrees of freedom `dof`.
fn refine_normalised_with(
    ns: &Normalised,
    nt: &Normalised,
    init: &Sim3,
    opts: &RegisterOptions,
    dof: Dof,
) -> Option<(Sim3, f64)> {
    let init_n = normalised_transform(ns, nt, init);
    let icp_opts = IcpOptions {
        enabled: true,
        ..opts.icp.clone()
    };
    let (t, fitness) = refine_pair(ns, nt, dof, init_n, &icp_opts);
    if fitness <= 0.0 {
        return None;
    }
    let refined = nt.normalised_from_map.inverse() * t * ns.normalised_from_map;
    refined.is_valid().then_some((refined, fitness))
}

/// ICP of the normalised source onto the normalised target from `init` (with ICP off it only
/// measures the fitness); on failure the initial estimate is kept with fitness 0.
fn refine_pair(
    ns: &Normalised,
    nt: &Normalised,
    dof: Dof,
    init: Sim3,
    icp_opts: &IcpOptions,
) -> (Sim3, f64) {
    let normals = nt.cloud.normals().unwrap_or(&[]);
    match icp(
        ns.cloud.points(),
        nt.cloud.points(),
        normals,
        &nt.index,
        init,
        dof,
        icp_opts,
    ) {
        Ok(r) => (r.target_from_source, r.fitness),
        Err(e) => {
            tracing::warn!("ICP refinement failed, keeping the RANSAC estimate: {e}");
            (init, 0.0)
        }
    }
}

/// Normalise → match → RANSAC → (verify) → ICP with the chosen matcher.
///
/// In Sim(3) mode with [`RegisterOptions::scale_search`], the source is matched again at each
/// extra unit factor; every attempt's hypotheses are compared by the clouds' overlap
/// ([`VerifyOptions`]) and the reported correspondences are those of the attempt whose
/// hypothesis won. All transforms here act on the first attempt's normalised frames.
fn estimate_pair(
    matcher: &mut dyn Matcher,
    model: String,
    source: &Prepared,
    target: &Prepared,
    opts: &RegisterOptions,
    dof: Dof,
) -> Result<Detailed, RegisterError> {
    let kind = matcher.kind();
    let _span = tracing::info_span!("register", mode = %opts.mode, method = %kind).entered();
    let clock = Clock::new();
    let (ns, nt) = clock.time("normalise", || normalise_pair(source, target, opts.mode));
    let (source_unit, _) = pair_units(opts.mode, source.unit, target.unit);
    let extra: &[f64] = match opts.mode {
        Mode::Sim3 => &opts.scale_search,
        Mode::Se3 => &[],
    };
    let run = PairRun {
        opts,
        dof,
        ns,
        nt,
        clock,
        quick: IcpOptions {
            max_iterations: opts.icp.max_iterations.min(opts.verify.refine_iterations),
            max_source_points: opts.verify.refine_points,
            // The short ICP compares hypotheses: one stage only.
            final_correspondence_distance: opts.icp.max_correspondence_distance,
            ..opts.icp.clone()
        },
        verified: RefCell::new(Vec::new()),
    };
    let mut attempts: Vec<Attempt> = Vec::new();
    let mut failure = None;
    // The first attempt's verified best, when it was checked against `scale_search_accept`.
    let mut first: Option<(f64, usize, Sim3)> = None;
    for (k, factor) in std::iter::once(1.0)
        .chain(extra.iter().copied())
        .enumerate()
    {
        if k == 1 {
            let (accepted, best) = run.first_accepted(&attempts[0]);
            first = best;
            if accepted {
                tracing::debug!("scale search skipped: the first match is accepted");
                break;
            }
        }
        attempts.push(run.attempt(matcher, source, source_unit, k, factor, &mut failure)?);
    }
    let Some((winner, (t, fitness))) = run.choose(&attempts, first) else {
        return Err(RegisterError::NoTransform(failure.unwrap_or_default()));
    };
    let corrs = attempts.swap_remove(winner).correspondences;
    if winner > 0 {
        tracing::debug!(
            factor = extra[winner - 1],
            "scale search: a rescaled source won"
        );
    }
    finish(run, kind, model, corrs, t, fitness)
}

/// [`Registration::ambiguity`] of the result `t` among the `verified` hypotheses (normalised
/// frames of `ns`).
fn ambiguity(verified: &[(f64, Sim3)], t: &Sim3, ns: &Normalised) -> f64 {
    let best = verified.iter().map(|(s, _)| *s).fold(0.0_f64, f64::max);
    if best <= 0.0 {
        return 0.0;
    }
    let centre = crate::geometry::cloud::centroid(ns.cloud.points())
        .unwrap_or_else(nalgebra::Point3::origin);
    let distinct = |h: &Sim3| {
        crate::geometry::transform::angle_between(&h.rotation, &t.rotation).to_degrees()
            > AMBIGUITY_ROTATION_DEG
            || (h.apply(&centre) - t.apply(&centre)).norm() > AMBIGUITY_TRANSLATION
    };
    let other = verified
        .iter()
        .filter(|(_, h)| distinct(h))
        .map(|(s, _)| *s)
        .fold(0.0_f64, f64::max);
    (other / best).clamp(0.0, 1.0)
}

/// The registration in the maps' own frames from the estimate `t` between the normalised
/// frames, with its inliers among `corrs` and the stage timings.
fn finish(
    run: PairRun<'_>,
    kind: MatcherKind,
    model: String,
    corrs: Vec<Correspondence>,
    t: Sim3,
    fitness: f64,
) -> Result<Detailed, RegisterError> {
    let PairRun {
        opts,
        ns,
        nt,
        clock,
        verified,
        ..
    } = run;
    let ambiguity = ambiguity(&verified.into_inner(), &t, &ns);
    let (sp, tp) = (ns.cloud.points(), nt.cloud.points());
    let th2 = opts.ransac.inlier_threshold.powi(2);
    let inliers = corrs
        .iter()
        .filter(|c| (t.apply(&sp[c.source]) - tp[c.target]).norm_squared() < th2)
        .count();
    let target_from_source = nt.normalised_from_map.inverse() * t * ns.normalised_from_map;
    if !target_from_source.is_valid() {
        return Err(RegisterError::NoTransform(
            "the estimate is not a valid Sim(3)".into(),
        ));
    }
    let registration = Registration {
        target_from_source,
        mode: opts.mode,
        method: kind,
        model,
        candidates: Vec::new(),
        correspondences: corrs.len(),
        inliers,
        inlier_ratio: if corrs.is_empty() {
            0.0
        } else {
            inliers as f64 / corrs.len() as f64
        },
        fitness,
        score: opts.verify.score(&ns, &nt, &t, opts.verify.max_points),
        ambiguity,
        reversed: false,
        other_direction: None,
        source_points: ns.cloud.len(),
        target_points: nt.cloud.len(),
        timings: clock.into_timings(),
    };
    Ok(Detailed {
        registration,
        source: ns,
        target: nt,
        correspondences: corrs,
        normalised_target_from_source: t,
    })
}

#[cfg(test)]
mod tests;
