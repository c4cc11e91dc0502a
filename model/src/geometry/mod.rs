//! Geometry layer: rigid and similarity transforms, point clouds, k-d tree queries, normal
//! estimation and robust statistics. Depends on nothing else in the crate.

pub mod cloud;
pub mod geo;
pub mod normals;
pub mod pose_error;
pub mod spatial;
pub mod stats;
pub mod transform;
