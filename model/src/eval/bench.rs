//! Benchmark tables over pair folders: per-pair outcomes grouped into per-scene and overall
//! [`Summary`] rows (IR, FMR, RR, median errors) plus time per pair, rendered as a table a person
//! reads at a glance. The metric definitions themselves live in [`crate::eval::metrics`].

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::eval::metrics::{PairMetrics, Summary};
use crate::geometry::transform::Mode;

/// The outcome of one method on one pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairOutcome {
    pub pair: String,
    pub scene: String,
    pub mode: Mode,
    pub metrics: PairMetrics,
    /// False for methods that expose no correspondences (external baselines): their IR and FMR
    /// are shown as "-".
    pub has_correspondences: bool,
    /// Wall time of the whole registration (preparation included) in milliseconds.
    pub runtime_ms: f64,
}

/// One row of a benchmark table: a (mode, scene) group, or a mode's "all" row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub mode: Mode,
    /// Scene name, or "all".
    pub scene: String,
    pub summary: Summary,
    /// Whether IR / FMR are meaningful for this row.
    pub has_correspondences: bool,
    pub mean_ms_per_pair: f64,
}

/// Per-scene rows and an "all" row for each mode present, SE(3) first, scenes by name.
pub fn summarise(outcomes: &[PairOutcome]) -> Vec<Row> {
    let mut groups: BTreeMap<(bool, bool, &str), Vec<&PairOutcome>> = BTreeMap::new();
    for o in outcomes {
        let sim3 = o.mode == Mode::Sim3;
        groups
            .entry((sim3, false, o.scene.as_str()))
            .or_default()
            .push(o);
        groups.entry((sim3, true, "all")).or_default().push(o);
    }
    groups
        .into_iter()
        .map(|((_, _, scene), os)| row(scene, &os))
        .collect()
}

fn row(scene: &str, os: &[&PairOutcome]) -> Row {
    let metrics: Vec<PairMetrics> = os.iter().map(|o| o.metrics).collect();
    Row {
        mode: os[0].mode,
        scene: scene.to_string(),
        summary: Summary::from_pairs(&metrics),
        has_correspondences: os.iter().all(|o| o.has_correspondences),
        mean_ms_per_pair: os.iter().map(|o| o.runtime_ms).sum::<f64>() / os.len().max(1) as f64,
    }
}

fn pct(v: f64, shown: bool) -> String {
    if shown {
        format!("{:.1}", 100.0 * v)
    } else {
        "-".into()
    }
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
        "{:<5} {:<20} {:>5} {:>6} {:>6} {:>6} {:>9} {:>9} {:>9}",
        "mode", "scene", "pairs", "IR %", "FMR %", "RR %", "med rot°", "med trans", "ms/pair"
    );
    for r in rows {
        let m = &r.summary;
        let _ = writeln!(
            s,
            "{:<5} {:<20} {:>5} {:>6} {:>6} {:>6.1} {:>9} {:>9} {:>9.1}",
            r.mode.as_str(),
            r.scene,
            m.count,
            pct(m.mean_inlier_ratio, r.has_correspondences),
            pct(m.feature_match_recall, r.has_correspondences),
            100.0 * m.registration_recall,
            num(m.median_rotation_error_deg, 2),
            num(m.median_translation_error, 4),
            r.mean_ms_per_pair
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::transform::Sim3;
    use nalgebra::{Point3, Rotation3, Vector3};

    fn outcome(scene: &str, est: Option<&Sim3>, gt: &Sim3, ir: f64, ms: f64) -> PairOutcome {
        PairOutcome {
            pair: format!("{scene}-{ms}"),
            scene: scene.into(),
            mode: Mode::Se3,
            metrics: PairMetrics::new(est, gt, &Point3::origin(), 1.0, ir, 100),
            has_correspondences: true,
            runtime_ms: ms,
        }
    }

    #[test]
    fn rows_group_by_scene_and_mode() {
        let gt = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.1, 0.2, 0.3),
            Vector3::x(),
        );
        let small = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.01, 0.0, 0.0),
            Vector3::zeros(),
        );
        let big = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.5, 0.0, 0.0),
            Vector3::zeros(),
        );
        let (near, far) = (gt * small, gt * big);
        let os = [
            outcome("s", Some(&near), &gt, 0.3, 10.0),
            outcome("s", Some(&far), &gt, 0.01, 30.0),
            outcome("t", None, &gt, 0.0, 5.0),
        ];
        let rows = summarise(&os);
        assert_eq!(
            rows.iter().map(|r| r.scene.as_str()).collect::<Vec<_>>(),
            ["s", "t", "all"]
        );
        let all = &rows[2];
        assert_eq!(all.summary.count, 3);
        assert!((all.summary.registration_recall - 1.0 / 3.0).abs() < 1e-12);
        assert!((all.summary.feature_match_recall - 1.0 / 3.0).abs() < 1e-12);
        assert!((all.mean_ms_per_pair - 15.0).abs() < 1e-12);
        let table = render("t", &rows);
        assert!(table.contains("33.3") && table.contains("inf"), "{table}");
    }
}
