//! The registration pipeline: prepare → normalise the pair → match → robust estimation → ICP
//! polish, with a `tracing` span and a wall-time entry per stage.
//!
//! Frames: the matcher and the estimators work in the *normalised* frames of
//! [`crate::prepare::normalise_pair`]; the result is returned in the maps' own frames:
//! `target_from_source = map_from_normalised(target) · T_normalised · normalised_from_map(source)`.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::cloud::PointCloud;
use crate::estimate::{icp, mutual_overlap, ransac, IcpOptions, RansacOptions};
use crate::fpfh::{FpfhMatcher, FpfhOptions};
use crate::matching::{Correspondence, Matcher};
use crate::network::{NetworkMatcher, NetworkOptions};
use crate::prepare::{normalise_pair, prepare, Normalised, PrepareError, PrepareOptions, Prepared};
use crate::transform::{Mode, Sim3};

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
    /// The matcher whose estimate this is ("fpfh" or "network"; never "auto" or "hybrid": a
    /// hybrid registration reports the candidate it kept, see [`Registration::candidates`]).
    pub method: String,
    /// Name of the network model (its manifest's `name`) when the network ran (method
    /// "network", or any hybrid registration), else empty.
    #[serde(default)]
    pub model: String,
    /// Hybrid registrations only: every matcher's candidate, the kept one included, in the order
    /// they ran (empty otherwise).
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
    /// Prepared (subsampled) point counts.
    pub source_points: usize,
    pub target_points: usize,
    pub timings: Vec<StageTiming>,
}

/// How method "hybrid" compares the matchers' estimates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HybridOptions {
    /// Radius of the two-way overlap score ([`crate::estimate::verify`]), target normalised
    /// units (default 0.1, the paper's overlap τ).
    pub radius: f64,
    /// Points per direction the score looks at, an evenly strided subset (default 5000;
    /// 0 = all).
    pub max_points: usize,
}

impl Default for HybridOptions {
    fn default() -> Self {
        Self {
            radius: 0.1,
            max_points: 5000,
        }
    }
}

/// One matcher's outcome inside a hybrid registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// "fpfh" or "network".
    pub method: String,
    /// Its two-way overlap score ([`crate::estimate::MutualOverlap::score`], 0 when it found
    /// no transform); the hybrid keeps the higher.
    pub score: f64,
    /// Its [`Registration::fitness`] (0 when it found no transform).
    pub fitness: f64,
    /// Its [`Registration::inliers`] (0 when it found no transform).
    pub inliers: usize,
    /// Why it found no transform (`None` when it did).
    pub error: Option<String>,
    /// Whether the hybrid kept it.
    pub kept: bool,
}

/// Why registration failed.
#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error("cannot prepare the {which} map: {source}")]
    Prepare {
        which: &'static str,
        source: PrepareError,
    },
    #[error("unknown registration method {0:?} (available: {1})")]
    UnknownMethod(String, String),
    /// "network" or "hybrid" asked for (or meant by "auto") without a loaded model: the
    /// method and why the model is missing.
    #[error("registration method {0:?} is not available: {1}")]
    NetworkUnavailable(String, String),
    #[error("the {0} matcher failed: {1}")]
    Matcher(&'static str, String),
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
    /// Matcher name: "auto" (the loaded model's manifest's `default_method`; fpfh when no
    /// model is loaded), "fpfh" (classical baseline), "network" (learned; needs a loaded model)
    /// or "hybrid" (both, each through RANSAC and ICP; keeps the estimate under which the
    /// clouds overlap more, measured both ways, see [`HybridOptions`]; needs a loaded model).
    pub method: String,
    pub prepare: PrepareOptions,
    pub fpfh: FpfhOptions,
    /// Overrides of the network model's selection constants (methods "network", "hybrid").
    pub network: NetworkOptions,
    /// How "hybrid" picks its estimate.
    pub hybrid: HybridOptions,
    pub ransac: RansacOptions,
    /// Final refinement (`icp.enabled = false` switches it off).
    pub icp: IcpOptions,
    /// Fewer RANSAC inliers than this is reported as "no transform" (default 6).
    pub min_inliers: usize,
}

impl Default for RegisterOptions {
    fn default() -> Self {
        Self {
            mode: Mode::Se3,
            method: "auto".into(),
            prepare: PrepareOptions::default(),
            fpfh: FpfhOptions::default(),
            network: NetworkOptions::default(),
            hybrid: HybridOptions::default(),
            ransac: RansacOptions::default(),
            icp: IcpOptions::default(),
            min_inliers: 6,
        }
    }
}

/// Method names a request may give (see [`RegisterOptions::method`]).
pub const METHODS: &[&str] = &["auto", "fpfh", "network", "hybrid"];

/// Runs registrations: owns the matchers that have state (the network's ONNX sessions and
/// encoder cache), so a worker thread keeps one `Registrar` for its lifetime. The FPFH matcher
/// is stateless and built per call. The free functions [`register`] and friends use a
/// [`Registrar::classical`] (no network).
pub struct Registrar {
    /// The network matcher, or why there is none (reported when a request asks for it).
    network: Result<NetworkMatcher, String>,
}

impl Default for Registrar {
    fn default() -> Self {
        Self::classical()
    }
}

impl Registrar {
    /// A registrar without a network: "auto" means "fpfh", "network" is refused.
    pub fn classical() -> Self {
        Self::without_network("no network model is loaded")
    }

    /// A registrar with a network ("auto" is its manifest's `default_method`).
    pub fn with_network(network: NetworkMatcher) -> Self {
        Self {
            network: Ok(network),
        }
    }

    /// A registrar without a network, remembering why (e.g. the model failed to load), so a
    /// request for "network" is told.
    pub fn without_network(why: impl Into<String>) -> Self {
        Self {
            network: Err(why.into()),
        }
    }

    /// The loaded network matcher, if any.
    pub fn network(&self) -> Option<&NetworkMatcher> {
        self.network.as_ref().ok()
    }

    /// Why there is no network matcher (`None` when one is loaded).
    pub fn network_missing(&self) -> Option<&str> {
        self.network.as_ref().err().map(String::as_str)
    }

    /// Methods that can run here ("fpfh", and "network" and "hybrid" when a model is loaded).
    pub fn available(&self) -> Vec<&'static str> {
        if self.network.is_ok() {
            vec!["fpfh", "network", "hybrid"]
        } else {
            vec!["fpfh"]
        }
    }

    /// The method "auto" stands for here: the loaded model's manifest's `default_method`
    /// ("fpfh", "network" or "hybrid"), or "fpfh" when no model is loaded.
    pub fn auto_method(&self) -> &'static str {
        self.network()
            .map_or("fpfh", |n| n.manifest().default_method.as_str())
    }

    /// The method a name selects here ("fpfh", "network" or "hybrid"; "auto" →
    /// [`Registrar::auto_method`]).
    pub fn resolve(&self, method: &str) -> Result<&'static str, RegisterError> {
        let method = if method == "auto" {
            self.auto_method()
        } else {
            method
        };
        match (method, &self.network) {
            ("fpfh", _) => Ok("fpfh"),
            ("network", Ok(_)) => Ok("network"),
            ("hybrid", Ok(_)) => Ok("hybrid"),
            (m @ ("network" | "hybrid"), Err(why)) => Err(RegisterError::NetworkUnavailable(
                m.to_string(),
                why.clone(),
            )),
            (other, _) => Err(RegisterError::UnknownMethod(
                other.to_string(),
                METHODS.join(", "),
            )),
        }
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
        self.resolve(&opts.method)?;
        let mut clock = Clock(Vec::new());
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
        let mut d = self.register_prepared_detailed(&ps, &pt, opts)?;
        let mut timings = clock.0;
        timings.append(&mut d.registration.timings);
        d.registration.timings = timings;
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
        let method = self.resolve(&opts.method)?;
        let fpfh = || {
            let mut o = opts.fpfh.clone();
            o.seed = opts.prepare.seed;
            FpfhMatcher::new(o)
        };
        match (method, self.network.as_mut()) {
            (m @ ("network" | "hybrid"), Ok(n)) => {
                n.configure(&opts.network)
                    .map_err(|e| RegisterError::InvalidOptions(e.to_string()))?;
                let name = n.manifest().name.clone();
                if m == "network" {
                    return estimate_pair(n, name, source, target, opts);
                }
                let r = opts.hybrid.radius;
                if !(r.is_finite() && r > 0.0) {
                    return Err(RegisterError::InvalidOptions(format!(
                        "hybrid.radius must be a positive number, got {r}"
                    )));
                }
                let _span = tracing::info_span!("hybrid").entered();
                let classical = estimate_pair(&mut fpfh(), String::new(), source, target, opts);
                let learned = estimate_pair(n, name.clone(), source, target, opts);
                hybrid(classical, learned, name, &opts.hybrid)
            }
            _ => estimate_pair(&mut fpfh(), String::new(), source, target, opts),
        }
    }
}

/// Keeps the candidate under which the clouds overlap more (two-way score; the network's on a
/// tie; the one that found a transform when only one did) and records both. Timings of both
/// are kept, prefixed with their matcher's name.
fn hybrid(
    classical: Result<Detailed, RegisterError>,
    learned: Result<Detailed, RegisterError>,
    model: String,
    opts: &HybridOptions,
) -> Result<Detailed, RegisterError> {
    let summary = |method: &str, r: &Result<Detailed, RegisterError>| match r {
        Ok(d) => Candidate {
            method: method.into(),
            score: mutual_overlap(
                d.source.cloud.points(),
                d.target.cloud.points(),
                &d.target.index,
                &d.normalised_target_from_source,
                opts.radius,
                opts.max_points,
            )
            .score(),
            fitness: d.registration.fitness,
            inliers: d.registration.inliers,
            error: None,
            kept: false,
        },
        Err(e) => Candidate {
            method: method.into(),
            score: 0.0,
            fitness: 0.0,
            inliers: 0,
            error: Some(e.to_string()),
            kept: false,
        },
    };
    let mut candidates = vec![summary("fpfh", &classical), summary("network", &learned)];
    let mut timings = Vec::new();
    for (prefix, r) in [("fpfh", &classical), ("network", &learned)] {
        if let Ok(d) = r {
            timings.extend(d.registration.timings.iter().map(|t| StageTiming {
                stage: format!("{prefix}/{}", t.stage),
                ms: t.ms,
            }));
        }
    }
    let keep_network = match (&classical, &learned) {
        (Ok(_), Ok(_)) => candidates[1].score >= candidates[0].score,
        (Err(_), Ok(_)) => true,
        (Ok(_), Err(_)) => false,
        (Err(c), Err(l)) => {
            return Err(RegisterError::NoTransform(format!(
                "neither matcher found a transform (fpfh: {c}; network: {l})"
            )))
        }
    };
    candidates[usize::from(keep_network)].kept = true;
    let mut kept = if keep_network { learned } else { classical }?;
    tracing::info!(
        kept = %kept.registration.method,
        fpfh = candidates[0].score,
        network = candidates[1].score,
        "hybrid"
    );
    kept.registration.model = model;
    kept.registration.candidates = candidates;
    kept.registration.timings = timings;
    Ok(kept)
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

struct Clock(Vec<StageTiming>);

impl Clock {
    fn time<T>(&mut self, stage: &str, f: impl FnOnce() -> T) -> T {
        let _span = tracing::info_span!("stage", name = stage).entered();
        let t0 = Instant::now();
        let out = f();
        self.0.push(StageTiming {
            stage: stage.to_string(),
            ms: t0.elapsed().as_secs_f64() * 1e3,
        });
        out
    }
}

/// Registers `source` onto `target` (both in their own frames) with a
/// [`Registrar::classical`] (FPFH; "network" is refused).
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

/// Normalise → match → RANSAC → ICP with the chosen matcher.
fn estimate_pair(
    matcher: &mut dyn Matcher,
    model: String,
    source: &Prepared,
    target: &Prepared,
    opts: &RegisterOptions,
) -> Result<Detailed, RegisterError> {
    let name = matcher.name();
    let _span = tracing::info_span!("register", mode = %opts.mode, method = name).entered();
    let mut clock = Clock(Vec::new());
    let (ns, nt) = clock.time("normalise", || normalise_pair(source, target, opts.mode));
    let corrs = clock.time("match", || matcher.correspondences(&ns, &nt));
    for (stage, ms) in matcher.take_timings() {
        clock.0.push(StageTiming {
            stage: format!("match/{stage}"),
            ms,
        });
    }
    if let Some(e) = matcher.take_error() {
        return Err(RegisterError::Matcher(name, e));
    }
    let (sp, tp) = (ns.cloud.points(), nt.cloud.points());
    let found = clock.time("ransac", || ransac(sp, tp, &corrs, opts.mode, &opts.ransac));
    let found = found.map_err(|e| RegisterError::NoTransform(e.to_string()))?;
    if found.inliers.len() < opts.min_inliers {
        return Err(RegisterError::NoTransform(format!(
            "only {} of {} correspondences agree (at least {} needed)",
            found.inliers.len(),
            corrs.len(),
            opts.min_inliers
        )));
    }
    let mut t = found.target_from_source;
    let mut fitness = 0.0;
    // With ICP off, `icp` only measures the fitness of the RANSAC estimate.
    let normals = nt.cloud.normals().unwrap_or(&[]);
    let stage = if opts.icp.enabled { "icp" } else { "fitness" };
    let refined = clock.time(stage, || {
        icp(sp, tp, normals, &nt.index, t, opts.mode, &opts.icp)
    });
    match refined {
        Ok(r) => {
            t = r.target_from_source;
            fitness = r.fitness;
        }
        Err(e) => tracing::warn!("ICP refinement failed, keeping the RANSAC estimate: {e}"),
    }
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
        method: name.to_string(),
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
        source_points: ns.cloud.len(),
        target_points: nt.cloud.len(),
        timings: clock.0,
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
mod tests {
    use super::*;

    #[test]
    fn classical_registrar_resolves_methods() {
        let r = Registrar::classical();
        assert_eq!(r.resolve("auto").unwrap(), "fpfh");
        assert_eq!(r.resolve("fpfh").unwrap(), "fpfh");
        assert!(matches!(
            r.resolve("network"),
            Err(RegisterError::NetworkUnavailable(..))
        ));
        assert!(matches!(
            r.resolve("sift"),
            Err(RegisterError::UnknownMethod(..))
        ));
        let why = Registrar::without_network("library missing");
        let e = why.resolve("network").unwrap_err().to_string();
        assert!(e.contains("library missing"), "{e}");
    }
}
