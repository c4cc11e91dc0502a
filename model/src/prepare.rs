//! Point cloud preparation: deterministic subsampling, PCA normals oriented toward the observing
//! camera, and robust σ/√2 scale normalisation.
//!
//! Preparation is split in two so that a stored map is prepared once: [`prepare`] works in the
//! map's own frame (subsample, normals, robust centroid and unit) and its result can be cached;
//! [`Prepared::normalise`] / [`normalise_pair`] then apply the per-pair normalisation, which is a
//! cheap similarity transform (normals are invariant to it up to rotation, which is identity).
//!
//! (Interface fixed; implementation in progress.)

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::cloud::PointCloud;
use crate::spatial::KdIndex;
use crate::transform::{Mode, Sim3};

/// Options of [`prepare`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrepareOptions {
    /// Maximum number of points kept after subsampling (default 30 000).
    pub max_points: usize,
    /// Neighbours used for PCA normals (default 33, as in the paper).
    pub normal_neighbours: usize,
    /// Seed of the deterministic subsampling.
    pub seed: u64,
}

impl Default for PrepareOptions {
    fn default() -> Self {
        Self { max_points: 30_000, normal_neighbours: 33, seed: 0 }
    }
}

/// Why a cloud cannot be prepared.
#[derive(Debug, thiserror::Error)]
pub enum PrepareError {
    #[error("cloud has {got} points; at least {needed} are needed")]
    TooFewPoints { got: usize, needed: usize },
    #[error("cloud is degenerate (all points coincide or are collinear)")]
    Degenerate,
}

/// A map prepared in its own frame (cacheable).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Prepared {
    /// Subsampled points in the map's own frame with unit normals oriented toward their
    /// viewpoints (normals always `Some`).
    pub cloud: PointCloud,
    /// For each prepared point, its index in the input cloud.
    pub input_indices: Vec<usize>,
    /// Robust centroid of the input cloud (map frame).
    pub centroid: Point3<f64>,
    /// Robust σ/√2 of the input cloud: the length, in map units, of one normalised unit.
    pub unit: f64,
}

/// A prepared cloud in a normalised frame, ready for matching.
pub struct Normalised {
    /// Points, viewpoints and normals in the normalised frame.
    pub cloud: PointCloud,
    /// Maps the map's own frame into the normalised frame.
    pub normalised_from_map: Sim3,
    /// Nearest-neighbour index over `cloud`'s points.
    pub index: KdIndex,
}

impl Prepared {
    /// Normalises with this map's centroid and the given unit (map units per normalised unit).
    pub fn normalise(&self, _unit: f64) -> Normalised {
        todo!("prepare: normalise")
    }
}

/// Prepares one cloud in its own frame.
pub fn prepare(_cloud: &PointCloud, _opts: &PrepareOptions) -> Result<Prepared, PrepareError> {
    todo!("prepare")
}

/// Normalises a pair. SE(3): both clouds with the source's unit (each centred on its own
/// centroid), so the normalised transform stays rigid; Sim(3): each with its own unit.
pub fn normalise_pair(source: &Prepared, target: &Prepared, mode: Mode) -> (Normalised, Normalised) {
    match mode {
        Mode::Se3 => (source.normalise(source.unit), target.normalise(source.unit)),
        Mode::Sim3 => (source.normalise(source.unit), target.normalise(target.unit)),
    }
}
