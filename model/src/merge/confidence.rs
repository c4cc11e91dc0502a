//! The merge confidence: the probability that a registration's relative pose is right, from its
//! [`Evidence`], by a logistic model fitted on fleet registrations whose truth is known.
//!
//! The model is an artefact, `model/weights/merge-confidence.json`, compiled into the library
//! and written by `benchmarks/fleet_confidence_fit.py` from the registrations that `colabsfm
//! bench fleet --edges-out` records; its `record` says which fleets it was fitted on and what
//! its held-out precision and recall were. The gate compares the confidence with
//! `merge.min_confidence` and `merge.min_cycle_confidence` ([`crate::merge::gate`]); the graph
//! weighs edges by it ([`crate::merge::policy::edge_weight`]).

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

use crate::merge::evidence::Evidence;

/// The bundled artefact's text.
const BUNDLED: &str = include_str!("../../weights/merge-confidence.json");

/// Why a confidence artefact cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfidenceError {
    #[error("confidence model is not valid JSON for its schema: {0}")]
    Parse(#[from] serde_json::Error),
    #[error("confidence model has {features} features but {what} has {got} entries")]
    Length {
        what: &'static str,
        features: usize,
        got: usize,
    },
    #[error("confidence model has a non-finite {0}")]
    NotFinite(&'static str),
    #[error("confidence model has a scale that is not positive")]
    Scale,
    #[error("confidence model's agreeing_directions needs max_disagreement >= 0 and confidence in [0, 1]")]
    DirectionRule,
}

/// One input of the model, computed from [`Evidence`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Feature {
    /// [`Evidence::score`].
    Score,
    /// [`Evidence::tight_score`].
    TightScore,
    /// [`Evidence::normal_agreement`].
    NormalAgreement,
    /// [`Evidence::residual`].
    Residual,
    /// `1 − `[`Evidence::violation`].
    Visibility,
    /// `ln(1 + `[`Evidence::inliers`]`)`.
    LogInliers,
    /// [`Evidence::inlier_ratio`].
    InlierRatio,
    /// [`Evidence::fitness`].
    Fitness,
}

impl Feature {
    pub fn value(self, e: &Evidence) -> f64 {
        match self {
            Self::Score => e.score,
            Self::TightScore => e.tight_score,
            Self::NormalAgreement => e.normal_agreement,
            Self::Residual => e.residual,
            Self::Visibility => 1.0 - e.violation,
            Self::LogInliers => (e.inliers as f64).ln_1p(),
            Self::InlierRatio => e.inlier_ratio,
            Self::Fitness => e.fitness,
        }
    }
}

/// The model's form; only one so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// `p = 1 / (1 + exp(−(bias + Σ weights[i] · (x[i] − mean[i]) / scale[i])))`.
    Logistic,
}

/// Where both directions of a registration land on one pose, a measured lower bound of the
/// probability that it is right: two registrations with the roles of the maps swapped are
/// separate runs of matcher, RANSAC and ICP, and wrong poses rarely coincide.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DirectionRule {
    /// Agreement within this [`Evidence::direction_disagreement`] (1: 5° and 0.05 target units).
    pub max_disagreement: f64,
    /// The probability given to such a registration, at least: the fitting fleets' precision
    /// of the rule, smoothed as `(right + 1) / (agreeing + 2)`.
    pub confidence: f64,
}

/// A fitted confidence model. Invariants (checked by [`ConfidenceModel::from_json`]): `mean`,
/// `scale` and `weights` have one entry per feature, every number is finite, every scale > 0;
/// a direction rule has a finite, non-negative bound and a confidence in `[0, 1]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfidenceModel {
    pub name: String,
    pub kind: ModelKind,
    pub features: Vec<Feature>,
    pub mean: Vec<f64>,
    pub scale: Vec<f64>,
    pub weights: Vec<f64>,
    pub bias: f64,
    /// The confidence of registrations whose two directions agree is at least the rule's
    /// (absent: the logistic model alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agreeing_directions: Option<DirectionRule>,
    /// Provenance and held-out figures, as the fitting script wrote them.
    pub record: serde_json::Value,
}

impl ConfidenceModel {
    /// Parses and checks an artefact.
    pub fn from_json(text: &str) -> Result<Self, ConfidenceError> {
        let m: Self = serde_json::from_str(text)?;
        let features = m.features.len();
        for (what, v) in [
            ("mean", &m.mean),
            ("scale", &m.scale),
            ("weights", &m.weights),
        ] {
            if v.len() != features {
                return Err(ConfidenceError::Length {
                    what,
                    features,
                    got: v.len(),
                });
            }
            if !v.iter().all(|x| x.is_finite()) {
                return Err(ConfidenceError::NotFinite(what));
            }
        }
        if !m.bias.is_finite() {
            return Err(ConfidenceError::NotFinite("bias"));
        }
        if !m.scale.iter().all(|s| *s > 0.0) {
            return Err(ConfidenceError::Scale);
        }
        if let Some(rule) = m.agreeing_directions {
            if !(rule.max_disagreement.is_finite()
                && rule.max_disagreement >= 0.0
                && (0.0..=1.0).contains(&rule.confidence))
            {
                return Err(ConfidenceError::DirectionRule);
            }
        }
        Ok(m)
    }

    /// The model compiled into the library (parsed once).
    pub fn bundled() -> Result<&'static Self, &'static ConfidenceError> {
        static MODEL: OnceLock<Result<ConfidenceModel, ConfidenceError>> = OnceLock::new();
        MODEL
            .get_or_init(|| ConfidenceModel::from_json(BUNDLED))
            .as_ref()
    }

    /// The probability, in `[0, 1]`, that the registration with evidence `e` is right: the
    /// logistic model's, raised to the direction rule's where the two directions agree.
    /// Non-finite evidence gives the logistic model 0.
    pub fn probability(&self, e: &Evidence) -> f64 {
        let p = self.logistic(e);
        match (self.agreeing_directions, e.direction_disagreement) {
            (Some(rule), Some(d)) if d <= rule.max_disagreement => p.max(rule.confidence),
            _ => p,
        }
    }

    /// The logistic model's probability alone.
    pub fn logistic(&self, e: &Evidence) -> f64 {
        let z = self.bias
            + self
                .features
                .iter()
                .zip(&self.mean)
                .zip(&self.scale)
                .zip(&self.weights)
                .map(|(((f, m), s), w)| w * (f.value(e) - m) / s)
                .sum::<f64>();
        let p = 1.0 / (1.0 + (-z).exp());
        if p.is_finite() {
            p
        } else {
            0.0
        }
    }
}

/// The bundled model's confidence in `e`; 0 (nothing trusted) should the artefact not parse,
/// which a unit test and the server's start-up check rule out.
pub fn confidence(e: &Evidence) -> f64 {
    ConfidenceModel::bundled().map_or(0.0, |m| m.probability(e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn evidence(score: f64, tight: f64, residual: f64, inliers: usize) -> Evidence {
        Evidence {
            score,
            tight_score: tight,
            normal_agreement: 0.9,
            residual,
            violation: 0.0,
            inliers,
            inlier_ratio: inliers as f64 / 400.0,
            fitness: score,
            direction_disagreement: None,
            ambiguity: 0.0,
            stability: None,
        }
    }

    #[test]
    fn the_bundled_model_parses_and_names_its_training() {
        let m = ConfidenceModel::bundled().expect("bundled confidence model");
        assert!(!m.features.is_empty());
        assert!(m.record["trained_on"]
            .as_array()
            .is_some_and(|a| !a.is_empty()));
        // The direction rule only accepts when its confidence reaches the gate's.
        let rule = m.agreeing_directions.expect("bundled direction rule");
        let gate = crate::merge::gate::GateOptions::default();
        assert!(rule.confidence >= gate.min_confidence, "{rule:?}");
        assert!(rule.max_disagreement <= 1.0, "{rule:?}");
    }

    #[test]
    fn a_tight_wide_overlap_is_more_likely_right_than_a_loose_small_one() {
        let good = confidence(&evidence(0.8, 0.6, 0.25, 60));
        let poor = confidence(&evidence(0.4, 0.15, 0.6, 5));
        assert!(good > 0.95 && poor < 0.2, "good {good}, poor {poor}");
        let tighter = confidence(&evidence(0.4, 0.3, 0.6, 5));
        assert!(tighter > poor, "tighter {tighter}, poor {poor}");
        let nan = confidence(&evidence(f64::NAN, 0.6, 0.25, 60));
        assert!((0.0..=1.0).contains(&nan));
    }

    #[test]
    fn agreeing_directions_raise_the_confidence_to_the_rule() {
        let mut m = ConfidenceModel::from_json(BUNDLED).unwrap();
        m.agreeing_directions = Some(DirectionRule {
            max_disagreement: 0.5,
            confidence: 0.97,
        });
        let poor = evidence(0.4, 0.15, 0.6, 5);
        let alone = m.logistic(&poor);
        assert!(alone < 0.5, "{alone}");
        let with = |d: Option<f64>| {
            m.probability(&Evidence {
                direction_disagreement: d,
                ..poor
            })
        };
        assert_eq!(with(None), alone);
        assert_eq!(with(Some(0.7)), alone);
        assert_eq!(with(Some(0.2)), 0.97);
        // A rule never lowers the logistic model's confidence.
        let good = evidence(0.8, 0.6, 0.25, 60);
        let good_alone = m.logistic(&good);
        assert!(good_alone > 0.97, "{good_alone}");
        let good_agreeing = m.probability(&Evidence {
            direction_disagreement: Some(0.1),
            ..good
        });
        assert_eq!(good_agreeing, good_alone);
    }

    #[test]
    fn malformed_artefacts_are_refused() {
        let ok = BUNDLED;
        let mut v: serde_json::Value = serde_json::from_str(ok).unwrap();
        v["weights"] = serde_json::json!([1.0]);
        assert!(matches!(
            ConfidenceModel::from_json(&v.to_string()),
            Err(ConfidenceError::Length {
                what: "weights",
                ..
            })
        ));
        let mut v: serde_json::Value = serde_json::from_str(ok).unwrap();
        v["features"][0] = serde_json::json!("colour");
        assert!(matches!(
            ConfidenceModel::from_json(&v.to_string()),
            Err(ConfidenceError::Parse(_))
        ));
        let mut v: serde_json::Value = serde_json::from_str(ok).unwrap();
        v["scale"][0] = serde_json::json!(0.0);
        assert!(matches!(
            ConfidenceModel::from_json(&v.to_string()),
            Err(ConfidenceError::Scale)
        ));
        let mut v: serde_json::Value = serde_json::from_str(ok).unwrap();
        v["agreeing_directions"] = serde_json::json!({"max_disagreement": 0.5, "confidence": 1.5});
        assert!(matches!(
            ConfidenceModel::from_json(&v.to_string()),
            Err(ConfidenceError::DirectionRule)
        ));
        v["agreeing_directions"] = serde_json::json!({"max_disagreement": 0.5, "precision": 0.9});
        assert!(matches!(
            ConfidenceModel::from_json(&v.to_string()),
            Err(ConfidenceError::Parse(_))
        ));
    }
}
