//! The registration pipeline: prepare → normalise pair → match → robust estimation → polish,
//! with a `tracing` span and a timing per stage. (Interface fixed; implementation in progress.)

use serde::{Deserialize, Serialize};

use crate::cloud::PointCloud;
use crate::prepare::{PrepareError, PrepareOptions, Prepared};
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
    /// Correspondences consistent with the final transform (normalised threshold).
    pub inliers: usize,
    /// inliers / correspondences.
    pub inlier_ratio: f64,
    /// Prepared (subsampled) point counts.
    pub source_points: usize,
    pub target_points: usize,
    pub timings: Vec<StageTiming>,
}

/// Why registration failed.
#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error("cannot prepare {which} cloud: {source}")]
    Prepare { which: &'static str, source: PrepareError },
    #[error("no transform found: {0}")]
    NoTransform(String),
}

/// Options of a registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisterOptions {
    pub mode: Mode,
    /// Matcher name: "fpfh" (classical baseline) or "network" (learned, when weights exist).
    pub method: String,
    pub prepare: PrepareOptions,
}

impl Default for RegisterOptions {
    fn default() -> Self {
        Self { mode: Mode::Se3, method: "fpfh".into(), prepare: PrepareOptions::default() }
    }
}

/// Registers `source` onto `target` (stub signature; implementation in progress).
pub fn register(
    _source: &PointCloud,
    _target: &PointCloud,
    _opts: &RegisterOptions,
) -> Result<Registration, RegisterError> {
    todo!("pipeline::register")
}

/// Registers two already-prepared maps (stub signature; implementation in progress).
pub fn register_prepared(
    _source: &Prepared,
    _target: &Prepared,
    _opts: &RegisterOptions,
) -> Result<Registration, RegisterError> {
    todo!("pipeline::register_prepared")
}
