//! colabsfm's model library: map formats, geometry, the registration pipeline and its metrics.
//! No networking lives here; the server and CLI are in the `colabsfm` crate.

pub mod bench;
pub mod cache;
pub mod camera;
pub mod cloud;
pub mod dataset;
pub mod estimate;
pub mod formats;
pub mod fpfh;
pub mod matching;
pub mod metrics;
pub mod network;
pub mod normals;
pub mod pipeline;
pub mod prepare;
pub mod sfm;
pub mod spatial;
pub mod synth;
pub mod transform;

pub use cloud::PointCloud;
pub use transform::{Mode, Sim3};
