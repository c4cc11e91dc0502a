//! Benchmark tables over pair folders: per-pair outcomes, per-scene and overall summaries (IR,
//! FMR, RR, median errors, time per pair), rendered as a table a person reads at a glance.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::metrics;
use crate::transform::{Mode, Sim3};

/// Registration recall thresholds (paper): rotation error below 5°, translation below 0.05
/// normalised units.
pub const RR_ROTATION_DEG: f64 = 5.0;
pub const RR_TRANSLATION: f64 = 0.05;
/// Feature-match recall: inlier ratio above 5 %.
pub const FMR_INLIER_RATIO: f64 = 0.05;

/// The outcome of one method on one pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairOutcome {
    pub pair: String,
    pub scene: String,
    pub mode: Mode,
    /// Whether the method returned a transform at all.
    pub found: bool,
    /// Geodesic rotation error in degrees (∞ when nothing was found).
    pub rotation_error_deg: f64,
    /// Translation error at the source centroid, in normalised target units (∞ when not found).
    pub translation_error: f64,
    /// Relative scale error |s/s_gt − 1| (∞ when not found).
    pub scale_error: f64,
    /// Inlier ratio (τ = 0.1 normalised) of the method's correspondences, when it has any.
    pub inlier_ratio: Option<f64>,
    /// Wall time of the whole registration in milliseconds.
    pub runtime_ms: f64,
}

impl PairOutcome {
    /// Scores an estimate against the ground truth (both `target_from_source` in map frames).
    /// `source_centroid` is in the source map frame; `unit` is one normalised unit in target map
    /// units.
    #[allow(clippy::too_many_arguments)]
    pub fn score(
        pair: &str,
        scene: &str,
        mode: Mode,
        estimate: Option<&Sim3>,
        gt: &Sim3,
        source_centroid: &Point3<f64>,
        unit: f64,
        inlier_ratio: Option<f64>,
        runtime_ms: f64,
    ) -> Self {
        let (found, rot, trans, scale) = match estimate {
            Some(e) if e.is_valid() => (
                true,
                metrics::rotation_error_deg(e, gt),
                metrics::translation_error(e, gt, source_centroid, unit),
                metrics::scale_error(e, gt),
            ),
            _ => (false, f64::INFINITY, f64::INFINITY, f64::INFINITY),
        };
        Self {
            pair: pair.to_string(),
            scene: scene.to_string(),
            mode,
            found,
            rotation_error_deg: rot,
            translation_error: trans,
            scale_error: scale,
            inlier_ratio,
            runtime_ms,
        }
    }

    /// Registration recall of this pair.
    pub fn recalled(&self) -> bool {
        self.found
            && self.rotation_error_deg < RR_ROTATION_DEG
            && self.translation_error < RR_TRANSLATION
    }
}

/// One row of a benchmark table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub mode: Mode,
    /// Scene name, or "all".
    pub scene: String,
    pub pairs: usize,
    /// Mean inlier ratio and feature-match recall (None when the method reports no
    /// correspondences, e.g. an external baseline).
    pub inlier_ratio: Option<f64>,
    pub feature_match_recall: Option<f64>,
    pub registration_recall: f64,
    pub median_rotation_error_deg: f64,
    pub median_translation_error: f64,
    pub mean_ms_per_pair: f64,
}

/// Per-scene rows and an "all" row for each mode present, in (mode, scene) order.
pub fn summarise(outcomes: &[PairOutcome]) -> Vec<Row> {
    let mut groups: BTreeMap<(u8, String), Vec<&PairOutcome>> = BTreeMap::new();
    for o in outcomes {
        let m = match o.mode {
            Mode::Se3 => 0,
            Mode::Sim3 => 1,
        };
        groups.entry((m, o.scene.clone())).or_default().push(o);
        groups.entry((m, "\u{10ffff}all".into())).or_default().push(o);
    }
    groups
        .into_iter()
        .map(|((_, scene), os)| row(os[0].mode, scene.trim_start_matches('\u{10ffff}'), &os))
        .collect()
}

fn row(mode: Mode, scene: &str, os: &[&PairOutcome]) -> Row {
    let n = os.len().max(1) as f64;
    let irs: Vec<f64> = os.iter().filter_map(|o| o.inlier_ratio).collect();
    let (ir, fmr) = if irs.len() == os.len() && !irs.is_empty() {
        let fmr = irs.iter().filter(|&&r| r > FMR_INLIER_RATIO).count() as f64 / n;
        (Some(irs.iter().sum::<f64>() / n), Some(fmr))
    } else {
        (None, None)
    };
    Row {
        mode,
        scene: scene.to_string(),
        pairs: os.len(),
        inlier_ratio: ir,
        feature_match_recall: fmr,
        registration_recall: os.iter().filter(|o| o.recalled()).count() as f64 / n,
        median_rotation_error_deg: median(os.iter().map(|o| o.rotation_error_deg)),
        median_translation_error: median(os.iter().map(|o| o.translation_error)),
        mean_ms_per_pair: os.iter().map(|o| o.runtime_ms).sum::<f64>() / n,
    }
}

/// Median of the values (∞ entries count as largest); NaN for an empty input.
pub fn median(values: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = values.collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{:.1}", 100.0 * x))
}

fn num(v: f64, prec: usize) -> String {
    if v.is_finite() {
        format!("{v:.prec$}")
    } else {
        "inf".into()
    }
}

/// Renders rows as a fixed-width text table under a title line.
pub fn render(title: &str, rows: &[Row]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{title}");
    let _ = writeln!(
        s,
        "{:<5} {:<22} {:>5} {:>7} {:>7} {:>7} {:>9} {:>9} {:>10}",
        "mode", "scene", "pairs", "IR %", "FMR %", "RR %", "med rot°", "med trans", "ms/pair"
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{:<5} {:<22} {:>5} {:>7} {:>7} {:>7.1} {:>9} {:>9} {:>10.1}",
            r.mode.as_str(),
            r.scene,
            r.pairs,
            pct(r.inlier_ratio),
            pct(r.feature_match_recall),
            100.0 * r.registration_recall,
            num(r.median_rotation_error_deg, 2),
            num(r.median_translation_error, 4),
            r.mean_ms_per_pair
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn recall_and_rows() {
        let gt = Sim3::new(1.0, Rotation3::from_euler_angles(0.1, 0.2, 0.3), Vector3::x());
        let near = gt * Sim3::new(1.0, Rotation3::from_euler_angles(0.01, 0.0, 0.0), Vector3::zeros());
        let far = gt * Sim3::new(1.0, Rotation3::from_euler_angles(0.5, 0.0, 0.0), Vector3::zeros());
        let c = Point3::origin();
        let a = PairOutcome::score("a", "s", Mode::Se3, Some(&near), &gt, &c, 1.0, Some(0.3), 10.0);
        let b = PairOutcome::score("b", "s", Mode::Se3, Some(&far), &gt, &c, 1.0, Some(0.01), 30.0);
        let f = PairOutcome::score("c", "t", Mode::Se3, None, &gt, &c, 1.0, Some(0.0), 5.0);
        assert!(a.recalled() && !b.recalled() && !f.recalled());
        let rows = summarise(&[a, b, f]);
        assert_eq!(rows.len(), 3);
        let all = rows.iter().find(|r| r.scene == "all").unwrap();
        assert_eq!(all.pairs, 3);
        assert!((all.registration_recall - 1.0 / 3.0).abs() < 1e-12);
        assert!((all.feature_match_recall.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert!((all.mean_ms_per_pair - 15.0).abs() < 1e-12);
        assert!(render("t", &rows).contains("all"));
    }

    #[test]
    fn median_handles_even_odd_and_inf() {
        assert_eq!(median([3.0, 1.0, 2.0].into_iter()), 2.0);
        assert_eq!(median([4.0, 1.0, 2.0, 3.0].into_iter()), 2.5);
        assert_eq!(median([1.0, f64::INFINITY, f64::INFINITY].into_iter()), f64::INFINITY);
    }
}
