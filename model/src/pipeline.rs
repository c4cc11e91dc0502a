//! The registration pipeline: prepare → normalise the pair → match → robust estimation → ICP
//! polish, with a `tracing` span and a wall-time entry per stage.
//!
//! Frames: the matcher and the estimators work in the *normalised* frames of
//! [`crate::prepare::normalise_pair`]; the result is returned in the maps' own frames:
//! `target_from_source = map_from_normalised(target) · T_normalised · normalised_from_map(source)`.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::cloud::PointCloud;
use crate::estimate::{icp, ransac, IcpOptions, RansacOptions};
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
    /// The matcher that ran ("fpfh" or "network"; never "auto").
    pub method: String,
    /// Name of the network model (its manifest's `name`) when `method` is "network", else empty.
    #[serde(default)]
    pub model: String,
    /// Putative correspondences proposed by the matcher.
    pub correspondences: usize,
    /// Correspondences within the RANSAC inlier threshold of the final transform.
    pub inliers: usize,
    /// `inliers / correspondences` (0 when there are none).
    pub inlier_ratio: f64,
    /// Fraction of prepared source points with a target point within the ICP correspondence
    /// distance after the final transform (an overlap estimate; 0 when ICP is off).
    pub fitness: f64,
    /// Prepared (subsampled) point counts.
    pub source_points: usize,
    pub target_points: usize,
    pub timings: Vec<StageTiming>,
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
    #[error("registration method \"network\" is not available: {0}")]
    NetworkUnavailable(String),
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
    /// Matcher name: "auto" (the network when the [`Registrar`] has one loaded whose manifest
    /// says `use_as_default`, else fpfh), "fpfh" (classical baseline) or "network" (learned;
    /// needs a loaded model).
    pub method: String,
    pub prepare: PrepareOptions,
    pub fpfh: FpfhOptions,
    /// Overrides of the network model's selection constants (method "network").
    pub network: NetworkOptions,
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
            ransac: RansacOptions::default(),
            icp: IcpOptions::default(),
            min_inliers: 6,
        }
    }
}

/// Method names a request may give (see [`RegisterOptions::method`]).
pub const METHODS: &[&str] = &["auto", "fpfh", "network"];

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

    /// A registrar with a network ("auto" is the network when its manifest says
    /// `use_as_default`).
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

    /// Methods that can run here ("fpfh", and "network" when a model is loaded).
    pub fn available(&self) -> Vec<&'static str> {
        if self.network.is_ok() {
            vec!["fpfh", "network"]
        } else {
            vec!["fpfh"]
        }
    }

    /// The matcher a method name selects here ("auto" → "network" when a model is loaded and
    /// its manifest says `use_as_default`, else "fpfh").
    pub fn resolve(&self, method: &str) -> Result<&'static str, RegisterError> {
        let network_default = self.network().is_some_and(|n| n.manifest().use_as_default);
        match (method, &self.network) {
            ("auto", _) if network_default => Ok("network"),
            ("auto" | "fpfh", _) => Ok("fpfh"),
            ("network", Ok(_)) => Ok("network"),
            ("network", Err(why)) => Err(RegisterError::NetworkUnavailable(why.clone())),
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
        let mut fpfh;
        let (matcher, model): (&mut dyn Matcher, String) = match (method, self.network.as_mut()) {
            ("network", Ok(n)) => {
                n.configure(&opts.network)
                    .map_err(|e| RegisterError::InvalidOptions(e.to_string()))?;
                let name = n.manifest().name.clone();
                (n, name)
            }
            _ => {
                let mut o = opts.fpfh.clone();
                o.seed = opts.prepare.seed;
                fpfh = FpfhMatcher::new(o);
                (&mut fpfh, String::new())
            }
        };
        estimate_pair(matcher, model, source, target, opts)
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
    if opts.icp.enabled {
        let normals = nt.cloud.normals().unwrap_or(&[]);
        let refined = clock.time("icp", || {
            icp(sp, tp, normals, &nt.index, t, opts.mode, &opts.icp)
        });
        match refined {
            Ok(r) => {
                t = r.target_from_source;
                fitness = r.fitness;
            }
            Err(e) => tracing::warn!("ICP refinement failed, keeping the RANSAC estimate: {e}"),
        }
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
            Err(RegisterError::NetworkUnavailable(_))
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
