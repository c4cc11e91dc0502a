//! colabsfm's library: everything that does not talk to a network or a database.
//!
//! Layers, each depending only on those above it:
//! - [`geometry`]: transforms, point clouds, k-d trees, normals, robust statistics;
//! - [`sfm`]: SfM reconstructions (cameras, images, tracks) and their file formats;
//! - [`registration`]: preparation, matchers (FPFH, the learned network), robust estimation and
//!   the pipeline that registers one map onto another;
//! - [`merge`]: candidate retrieval, the quality gate and the merged-map graph;
//! - [`dataset`]: partial reconstructions with ground truth, synthetic scenes and fleets;
//! - [`eval`]: metrics and benchmark tables, scored against the datasets' truth.
//!
//! What counts as a right pose ([`geometry::pose_error`]) lives in the lowest layer, so that
//! the gate, the datasets and the metrics judge by one definition.
//!
//! The server and CLI are in the `colabsfm` crate.

pub mod dataset;
pub mod eval;
pub mod geometry;
pub mod merge;
pub mod registration;
pub mod sfm;

pub use geometry::cloud::PointCloud;
pub use geometry::transform::{Mode, Sim3};
