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
    pub method: String,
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
    /// Matcher name: "fpfh" (classical baseline) or "network" (learned, when weights exist).
    pub method: String,
    pub prepare: PrepareOptions,
    pub fpfh: FpfhOptions,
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
            method: "fpfh".into(),
            prepare: PrepareOptions::default(),
            fpfh: FpfhOptions::default(),
            ransac: RansacOptions::default(),
            icp: IcpOptions::default(),
            min_inliers: 6,
        }
    }
}

/// Method names [`matcher`] knows.
pub const METHODS: &[&str] = &["fpfh"];

/// The matcher for a method name.
pub fn matcher(opts: &RegisterOptions) -> Result<Box<dyn Matcher + Send>, RegisterError> {
    match opts.method.as_str() {
        "fpfh" => {
            let mut o = opts.fpfh.clone();
            o.seed = opts.prepare.seed;
            Ok(Box::new(FpfhMatcher::new(o)))
        }
        other => Err(RegisterError::UnknownMethod(
            other.to_string(),
            METHODS.join(", "),
        )),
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

/// Registers `source` onto `target` (both in their own frames).
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegisterOptions,
) -> Result<Registration, RegisterError> {
    register_detailed(source, target, opts).map(|d| d.registration)
}

/// [`register`], also returning normalised clouds and correspondences.
pub fn register_detailed(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegisterOptions,
) -> Result<Detailed, RegisterError> {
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
    let mut d = register_prepared_detailed(&ps, &pt, opts)?;
    let mut timings = clock.0;
    timings.append(&mut d.registration.timings);
    d.registration.timings = timings;
    Ok(d)
}

/// Registers two already-prepared maps.
pub fn register_prepared(
    source: &Prepared,
    target: &Prepared,
    opts: &RegisterOptions,
) -> Result<Registration, RegisterError> {
    register_prepared_detailed(source, target, opts).map(|d| d.registration)
}

/// [`register_prepared`], also returning normalised clouds and correspondences.
pub fn register_prepared_detailed(
    source: &Prepared,
    target: &Prepared,
    opts: &RegisterOptions,
) -> Result<Detailed, RegisterError> {
    let _span = tracing::info_span!("register", mode = %opts.mode, method = %opts.method).entered();
    let mut matcher = matcher(opts)?;
    let mut clock = Clock(Vec::new());
    let (ns, nt) = clock.time("normalise", || normalise_pair(source, target, opts.mode));
    let corrs = clock.time("match", || matcher.correspondences(&ns, &nt));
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
        method: matcher.name().to_string(),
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
