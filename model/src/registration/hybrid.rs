//! The hybrid method's pieces: [`HybridScreen`] (when the network runs after fpfh),
//! [`Candidate`] (one matcher's outcome) and the choice between the two estimates by the
//! clouds' two-way overlap. [`crate::registration::pipeline`] runs the method and re-exports
//! the types.

use serde::{Deserialize, Serialize};

use crate::geometry::transform::Sim3;
use crate::registration::method::MatcherKind;
use crate::registration::pipeline::{Detailed, RegisterError, StageTiming};

/// One matcher's outcome inside a hybrid registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub method: MatcherKind,
    /// Its two-way overlap score ([`crate::registration::estimate::MutualOverlap::score`], 0 when it found
    /// no transform); the hybrid keeps the higher.
    pub score: f64,
    /// Its [`Registration::fitness`](crate::registration::pipeline::Registration::fitness)
    /// (0 when it found no transform).
    pub fitness: f64,
    /// Its [`Registration::inliers`](crate::registration::pipeline::Registration::inliers)
    /// (0 when it found no transform).
    pub inliers: usize,
    /// Its estimate, map frames (`None` when it found no transform): with the other candidate's,
    /// the agreement of two independent matchers.
    #[serde(default)]
    pub target_from_source: Option<Sim3>,
    /// Why it found no transform (`None` when it did).
    pub error: Option<String>,
    /// Whether the hybrid kept it.
    pub kept: bool,
}

/// When method `hybrid` runs its network, by the two-way score
/// ([`Registration::score`](crate::registration::pipeline::Registration::score)) of fpfh, which
/// runs first and costs a fraction of the network. Outside `[min_fpfh_score, max_fpfh_score)`
/// the network is skipped and fpfh's registration stands: below, the pair is taken not to
/// overlap enough for either matcher; at or above, fpfh's estimate is already confident. The
/// merge policy screens its automatic registrations this way (the server's `merge.screen_*`
/// keys); the default runs the network always.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HybridScreen {
    /// Default 0: never skipped below.
    pub min_fpfh_score: f64,
    /// Default 2: never skipped above (a score is at most 1).
    pub max_fpfh_score: f64,
}

impl Default for HybridScreen {
    fn default() -> Self {
        Self {
            min_fpfh_score: 0.0,
            max_fpfh_score: 2.0,
        }
    }
}

impl HybridScreen {
    /// Whether the network runs after fpfh scored `fpfh_score` (0 when fpfh found nothing).
    pub fn runs_network(&self, fpfh_score: f64) -> bool {
        fpfh_score >= self.min_fpfh_score && fpfh_score < self.max_fpfh_score
    }
}

/// Keeps the candidate under which the clouds overlap more (two-way score; the network's on a
/// tie; the one that found a transform when only one did) and records both. Timings of both
/// are kept, prefixed with their matcher's name.
pub(super) fn hybrid(
    classical: Result<Detailed, RegisterError>,
    learned: Result<Detailed, RegisterError>,
    model: String,
) -> Result<Detailed, RegisterError> {
    let summary = |method: MatcherKind, r: &Result<Detailed, RegisterError>| match r {
        Ok(d) => Candidate {
            method,
            score: d.registration.score,
            fitness: d.registration.fitness,
            inliers: d.registration.inliers,
            target_from_source: Some(d.registration.target_from_source),
            error: None,
            kept: false,
        },
        Err(e) => Candidate {
            method,
            score: 0.0,
            fitness: 0.0,
            inliers: 0,
            target_from_source: None,
            error: Some(e.to_string()),
            kept: false,
        },
    };
    let mut candidates = vec![
        summary(MatcherKind::Fpfh, &classical),
        summary(MatcherKind::Network, &learned),
    ];
    let mut timings = Vec::new();
    for (prefix, r) in [
        (MatcherKind::Fpfh, &classical),
        (MatcherKind::Network, &learned),
    ] {
        if let Ok(d) = r {
            timings.extend(d.registration.timings.iter().map(|t| StageTiming {
                stage: format!("{prefix}/{}", t.stage),
                ms: t.ms,
            }));
        }
    }
    let Some(keep_network) = keeps_network(&candidates[0], &candidates[1]) else {
        let why = |r: &Result<Detailed, RegisterError>| match r {
            Err(e) => e.to_string(),
            Ok(_) => String::new(),
        };
        return Err(RegisterError::NoTransform(format!(
            "neither matcher found a transform (fpfh: {}; network: {})",
            why(&classical),
            why(&learned)
        )));
    };
    candidates[usize::from(keep_network)].kept = true;
    let mut kept = if keep_network { learned } else { classical }?;
    tracing::info!(
        kept = %kept.registration.method,
        fpfh = candidates[0].score,
        network = candidates[1].score,
        "hybrid kept the better-overlapping estimate"
    );
    kept.registration.model = model;
    kept.registration.candidates = candidates;
    kept.registration.timings = timings;
    Ok(kept)
}

/// The hybrid's choice between fpfh's and the network's candidate: `Some(true)` keeps the
/// network's, `Some(false)` fpfh's, `None` when neither found a transform. The higher two-way
/// score wins, the network's on a tie; a candidate without a transform never wins.
fn keeps_network(fpfh: &Candidate, network: &Candidate) -> Option<bool> {
    match (
        fpfh.target_from_source.is_some(),
        network.target_from_source.is_some(),
    ) {
        (true, true) => Some(network.score >= fpfh.score),
        (false, true) => Some(true),
        (true, false) => Some(false),
        (false, false) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The hybrid keeps the candidate of the higher two-way score, whichever matcher made it;
    /// the network's on a tie; one that found no transform never.
    #[test]
    fn the_hybrid_keeps_the_better_overlapping_candidate() {
        let candidate = |method, score: f64, found: bool| Candidate {
            method,
            score,
            fitness: score,
            inliers: 10,
            target_from_source: found.then(Sim3::identity),
            error: (!found).then(|| "no transform".to_string()),
            kept: false,
        };
        let fpfh = |score, found| candidate(MatcherKind::Fpfh, score, found);
        let net = |score, found| candidate(MatcherKind::Network, score, found);
        assert_eq!(
            keeps_network(&fpfh(0.9, true), &net(0.2, true)),
            Some(false)
        );
        assert_eq!(keeps_network(&fpfh(0.2, true), &net(0.9, true)), Some(true));
        assert_eq!(keeps_network(&fpfh(0.5, true), &net(0.5, true)), Some(true));
        assert_eq!(
            keeps_network(&fpfh(0.0, false), &net(0.1, true)),
            Some(true)
        );
        assert_eq!(
            keeps_network(&fpfh(0.1, true), &net(0.0, false)),
            Some(false)
        );
        assert_eq!(keeps_network(&fpfh(0.0, false), &net(0.0, false)), None);
    }
}
