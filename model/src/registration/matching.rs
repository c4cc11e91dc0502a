//! Correspondences between two prepared clouds and the matcher interface that produces them.
//!
//! A matcher (the classical FPFH baseline, or the learned network) turns two prepared clouds
//! into scored putative correspondences; [`crate::registration::estimate`] turns those into a transform.

use crate::registration::method::MatcherKind;
use crate::registration::network::NetworkError;
use crate::registration::prepare::Normalised;

/// A putative correspondence: index into the source's prepared points, index into the target's,
/// a confidence score in (0, 1] (higher is better; RANSAC samples proportionally to it), and the
/// local match that proposed it, if the matcher has such a notion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    pub source: usize,
    pub target: usize,
    pub score: f32,
    /// The local match (the network's coarse patch pair) this correspondence came from, or
    /// `None`. Correspondences of one group lie in one small patch of each cloud, so each group
    /// with three or more members yields its own transform hypothesis (RANSAC's
    /// `group_hypotheses`) without having to sample three inliers from the whole set.
    pub group: Option<u32>,
}

/// Anything that proposes correspondences between two prepared clouds.
pub trait Matcher {
    /// Which matcher this is (named so in results).
    fn kind(&self) -> MatcherKind;

    /// Putative correspondences from `source` to `target`; an empty list when nothing matches,
    /// an error when the matcher could not run.
    fn correspondences(
        &mut self,
        source: &Normalised,
        target: &Normalised,
    ) -> Result<Vec<Correspondence>, MatchError>;

    /// Wall times (stage name, milliseconds) of the sub-stages of the last
    /// [`Matcher::correspondences`] call, for the pipeline's timing table; empty by default.
    fn take_timings(&mut self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
}

/// Why a matcher could not produce correspondences (as opposed to finding none).
#[derive(Debug, thiserror::Error)]
pub enum MatchError {
    /// The learned matcher's runtime, inputs or outputs failed.
    #[error(transparent)]
    Network(#[from] NetworkError),
}
