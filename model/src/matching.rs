//! Correspondences between two prepared clouds and the matcher interface that produces them.
//!
//! A matcher (the classical FPFH baseline, or the learned network) turns two prepared clouds
//! into scored putative correspondences; [`crate::estimate`] turns those into a transform.

use crate::prepare::Normalised;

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
    /// Short method name as used on the command line and in results ("fpfh", "network").
    fn name(&self) -> &'static str;

    /// Putative correspondences from `source` to `target`.
    fn correspondences(&mut self, source: &Normalised, target: &Normalised) -> Vec<Correspondence>;

    /// Wall times (stage name, milliseconds) of the sub-stages of the last
    /// [`Matcher::correspondences`] call, for the pipeline's timing table; empty by default.
    fn take_timings(&mut self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }

    /// Why the last [`Matcher::correspondences`] call returned nothing, when it failed (as
    /// opposed to finding no match); `None` by default.
    fn take_error(&mut self) -> Option<String> {
        None
    }
}
