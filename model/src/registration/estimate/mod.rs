//! Transform estimation from correspondences and geometry.
//!
//! * [`dof`]: the degrees of freedom of an estimate (full SE(3)/Sim(3), or a yaw about `+z`
//!   between two levelled clouds) and their closed-form fits.
//! * [`mod@umeyama`]: closed-form weighted least-squares SE(3)/Sim(3) alignment of paired points.
//! * [`mod@ransac`]: robust `target_from_source` from scored putative correspondences
//!   (score-weighted 3-point sampling, pre-checks, adaptive stopping, LO-RANSAC).
//! * [`mod@icp`]: optional point-to-plane refinement (with scale in Sim(3)) against the target cloud.
//! * [`verify`]: the two-way overlap of the clouds under an estimate (compares RANSAC's
//!   hypotheses, and the estimates of different matchers).
//!
//! All of them work on the *normalised* frames of [`crate::registration::prepare`]: thresholds and distances are
//! in target normalised units, and every transform maps the normalised source frame into the
//! normalised target frame.

pub mod dof;
pub mod icp;
pub mod ransac;
pub mod umeyama;
pub mod verify;

pub use dof::{Dof, ScaleRange};
pub use icp::{icp, IcpOptions, IcpResult};
pub use ransac::{ransac, RansacOptions, RansacResult};
pub use umeyama::umeyama;
pub use verify::{mutual_overlap, MutualOverlap};

/// Why an estimation stage could not run or produced no transform.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateError {
    /// An option is out of its documented range.
    #[error("invalid option {name}: {reason}")]
    InvalidOptions { name: &'static str, reason: String },
    /// Fewer usable correspondences (indices in range, finite points) than a minimal sample.
    #[error("{got} usable correspondences; at least {needed} are needed")]
    TooFewCorrespondences { got: usize, needed: usize },
    /// Every sample was degenerate or rejected by the pre-checks.
    #[error("no valid transform hypothesis was found")]
    NoModel,
    /// A cloud has no points.
    #[error("the {which} cloud is empty")]
    EmptyCloud { which: &'static str },
    /// Target normals given, but not one per target point.
    #[error("target has {points} points but {normals} normals")]
    NormalsMismatch { points: usize, normals: usize },
    /// The nearest-neighbour index was not built over the target points.
    #[error("target index holds {indexed} points but the target has {points}")]
    IndexMismatch { points: usize, indexed: usize },
    /// The initial transform has a non-positive scale or non-finite entries.
    #[error("initial transform is not a valid similarity")]
    InvalidInit,
}
