//! Scoring a merged-map graph against a fleet's truth ([`crate::dataset::fleet`]).
//!
//! For two maps `a`, `b` in one component the graph implies `b_from_a = P_b⁻¹ · P_a`
//! (`P = component_from_map`); the truth is `W_b⁻¹ · W_a` (`W = world_from_map`). The pair's
//! relative pose is right when its rotation error is below [`RR_ROTATION_DEG`] and its
//! translation error, measured at `a`'s centroid in `b`'s σ/√2 units
//! ([`metrics::translation_error`]), below [`RR_TRANSLATION`] — the registration-recall
//! tolerances.
//!
//! - **pair recall**: overlapping pairs (truth overlap ≥ `min_overlap`) in one component at the
//!   right relative pose, over all overlapping pairs;
//! - **wrong-pose pairs**: pairs in one component at a wrong relative pose (maps of different
//!   places always are), over all pairs in one component;
//! - **false merges**: components holding maps of more than one place;
//! - **expected components**: per place, the connected components of its overlap graph
//!   (overlap ≥ `min_overlap`): what a perfect merge makes of the fleet.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::Point3;
use serde::Serialize;

use crate::dataset::fleet::{FleetTruth, MapTruth};
use crate::eval::metrics::{self, median, RR_ROTATION_DEG, RR_TRANSLATION};
use crate::geometry::transform::Sim3;

/// Where the graph put one map.
#[derive(Debug, Clone)]
pub struct Placement {
    pub component: String,
    pub component_from_map: Sim3,
}

/// A map's own frame for error measurement: its robust centroid and σ/√2 unit (map units).
#[derive(Debug, Clone, Copy)]
pub struct MapFrame {
    pub centroid: Point3<f64>,
    pub unit: f64,
}

/// The scores of one merged fleet.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FleetScore {
    pub maps: usize,
    pub places: usize,
    pub components: usize,
    /// Components a perfect merge gives (see the module docs).
    pub expected_components: usize,
    pub overlapping_pairs: usize,
    /// Overlapping pairs at the right relative pose.
    pub right_pairs: usize,
    pub pair_recall: f64,
    /// Pairs in one component.
    pub linked_pairs: usize,
    pub wrong_pose_pairs: usize,
    pub wrong_pose_rate: f64,
    pub false_merges: usize,
    /// Median rotation error of the overlapping pairs in one component (degrees; infinite
    /// when there is none).
    pub median_rotation_error_deg: f64,
    /// The pairs counted in `wrong_pose_pairs`.
    pub wrong_pairs: Vec<WrongPair>,
}

/// Two maps in one component at a wrong relative pose.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct WrongPair {
    pub a: String,
    pub b: String,
    /// Their truth overlap (0 for maps of different places).
    pub overlap: f64,
    /// Error of `b_from_a` (infinite for maps of different places): degrees, and translation
    /// at `a`'s centroid in `b`'s units.
    pub rotation_error_deg: f64,
    pub translation_error: f64,
    /// The translation error of `a_from_b` at `b`'s centroid in `a`'s units: the same pose
    /// seen from the other map (the metric is not symmetric).
    pub translation_error_reverse: f64,
}

/// Scores `placements` (by map name; a map missing from it counts as alone) against `truth`.
/// `frames` gives each map's frame (maps without one use the origin and unit 1).
pub fn score(
    truth: &FleetTruth,
    placements: &BTreeMap<String, Placement>,
    frames: &BTreeMap<String, MapFrame>,
    min_overlap: f64,
) -> FleetScore {
    let maps = &truth.maps;
    let place_of: BTreeMap<&str, &str> = maps
        .iter()
        .map(|m| (m.name.as_str(), m.place.as_str()))
        .collect();
    let mut s = FleetScore {
        maps: maps.len(),
        places: maps
            .iter()
            .map(|m| m.place.as_str())
            .collect::<BTreeSet<_>>()
            .len(),
        ..FleetScore::default()
    };
    // Components (a map the graph does not know is its own component).
    let comp = |name: &str| -> String {
        placements
            .get(name)
            .map_or_else(|| format!("alone:{name}"), |p| p.component.clone())
    };
    let mut members: BTreeMap<String, Vec<&str>> = BTreeMap::new();
    for m in maps {
        members.entry(comp(&m.name)).or_default().push(&m.name);
    }
    s.components = members.len();
    s.false_merges = members
        .values()
        .filter(|ms| {
            ms.iter()
                .map(|m| place_of[m])
                .collect::<BTreeSet<_>>()
                .len()
                > 1
        })
        .count();
    s.expected_components = expected_components(truth, min_overlap);
    let mut rotation_errors = Vec::new();
    for (i, a) in maps.iter().enumerate() {
        for b in &maps[i + 1..] {
            let overlapping = a.place == b.place && truth.overlap(&a.name, &b.name) >= min_overlap;
            s.overlapping_pairs += usize::from(overlapping);
            let (Some(pa), Some(pb)) = (placements.get(&a.name), placements.get(&b.name)) else {
                continue;
            };
            if pa.component != pb.component {
                continue;
            }
            s.linked_pairs += 1;
            let est = pb.component_from_map.inverse() * pa.component_from_map;
            let (rot, trans) = if a.place == b.place {
                relative_pose_error(a, b, &est, frames)
            } else {
                (f64::INFINITY, f64::INFINITY)
            };
            if overlapping {
                rotation_errors.push(rot);
            }
            if rot < RR_ROTATION_DEG && trans < RR_TRANSLATION {
                s.right_pairs += usize::from(overlapping);
            } else {
                s.wrong_pose_pairs += 1;
                s.wrong_pairs.push(WrongPair {
                    a: a.name.clone(),
                    b: b.name.clone(),
                    overlap: if a.place == b.place {
                        truth.overlap(&a.name, &b.name)
                    } else {
                        0.0
                    },
                    rotation_error_deg: rot,
                    translation_error: trans,
                    translation_error_reverse: if a.place == b.place {
                        relative_pose_error(b, a, &est.inverse(), frames).1
                    } else {
                        f64::INFINITY
                    },
                });
            }
        }
    }
    s.pair_recall = metrics::fraction(s.right_pairs, s.overlapping_pairs);
    s.wrong_pose_rate = metrics::fraction(s.wrong_pose_pairs, s.linked_pairs);
    s.median_rotation_error_deg = if rotation_errors.is_empty() {
        f64::INFINITY
    } else {
        median(rotation_errors.into_iter())
    };
    s
}

/// The error of an estimate `b_from_a` of two maps of one place against the truth: rotation
/// (degrees) and translation at `a`'s centroid in `b`'s units (the RR metric's; maps without a
/// frame use the origin and unit 1).
pub fn relative_pose_error(
    a: &MapTruth,
    b: &MapTruth,
    b_from_a: &Sim3,
    frames: &BTreeMap<String, MapFrame>,
) -> (f64, f64) {
    let gt = b.world_from_map.inverse() * a.world_from_map;
    let centroid = frames.get(&a.name).map_or(Point3::origin(), |f| f.centroid);
    let unit = frames.get(&b.name).map_or(1.0, |f| f.unit);
    (
        metrics::rotation_error_deg(b_from_a, &gt),
        metrics::translation_error(b_from_a, &gt, &centroid, unit),
    )
}

/// Per place, the connected components of the graph whose edges are the pairs overlapping by
/// at least `min_overlap`, summed over places.
pub fn expected_components(truth: &FleetTruth, min_overlap: f64) -> usize {
    let index: BTreeMap<&str, usize> = truth
        .maps
        .iter()
        .enumerate()
        .map(|(i, m)| (m.name.as_str(), i))
        .collect();
    let mut parent: Vec<usize> = (0..truth.maps.len()).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for p in &truth.pairs {
        if p.overlap < min_overlap {
            continue;
        }
        let (Some(&a), Some(&b)) = (index.get(p.a.as_str()), index.get(p.b.as_str())) else {
            continue;
        };
        let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
        parent[ra] = rb;
    }
    (0..parent.len())
        .filter(|&i| root(&mut parent, i) == i)
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::fleet::{MapTruth, PairTruth};
    use nalgebra::{Rotation3, Vector3};

    fn map(name: &str, place: &str, w: Sim3) -> MapTruth {
        MapTruth {
            name: name.into(),
            place: place.into(),
            world_from_map: w,
            images: Vec::new(),
            points: 100,
            device_frame: None,
        }
    }

    fn sim(s: f64, yaw: f64, x: f64) -> Sim3 {
        Sim3::new(
            s,
            Rotation3::from_euler_angles(0.0, 0.0, yaw),
            Vector3::new(x, 1.0, -2.0),
        )
    }

    #[test]
    fn right_wrong_and_mixed_components_are_counted() {
        let w = [sim(1.0, 0.0, 0.0), sim(2.0, 1.0, 3.0), sim(0.5, -2.0, 1.0)];
        let truth = FleetTruth {
            maps: vec![
                map("a", "p", w[0]),
                map("b", "p", w[1]),
                map("c", "p", w[2]),
                map("d", "q", sim(1.0, 0.3, 9.0)),
            ],
            pairs: vec![
                PairTruth {
                    a: "a".into(),
                    b: "b".into(),
                    overlap: 0.6,
                },
                PairTruth {
                    a: "b".into(),
                    b: "c".into(),
                    overlap: 0.4,
                },
            ],
        };
        // A perfect graph up to a common frame: poses = X · world_from_map.
        let x = sim(3.0, 0.7, -5.0);
        let place = |name: &str, comp: &str, p: Sim3| {
            (
                name.to_string(),
                Placement {
                    component: comp.into(),
                    component_from_map: p,
                },
            )
        };
        let perfect: BTreeMap<String, Placement> = [
            place("a", "k", x * w[0]),
            place("b", "k", x * w[1]),
            place("c", "k", x * w[2]),
        ]
        .into_iter()
        .collect();
        let frames = BTreeMap::new();
        let s = score(&truth, &perfect, &frames, 0.3);
        assert_eq!((s.overlapping_pairs, s.right_pairs), (2, 2));
        assert_eq!((s.components, s.expected_components), (2, 2));
        assert_eq!((s.wrong_pose_pairs, s.false_merges), (0, 0));
        assert!(s.median_rotation_error_deg < 1e-9);
        // c placed 10° off, and d merged into the same component.
        let off = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.17, 0.0, 0.0),
            Vector3::zeros(),
        );
        let mut bad = perfect.clone();
        bad.insert("c".into(), place("c", "k", x * w[2] * off).1);
        bad.insert("d".into(), place("d", "k", Sim3::identity()).1);
        let s = score(&truth, &bad, &frames, 0.3);
        assert_eq!(s.right_pairs, 1);
        assert_eq!(s.pair_recall, 0.5);
        assert_eq!(s.false_merges, 1);
        assert_eq!(s.components, 1);
        // a–c, b–c wrong; a–d, b–d, c–d cross-place: 5 of 6 linked pairs.
        assert_eq!((s.wrong_pose_pairs, s.linked_pairs), (5, 6));
    }
}
