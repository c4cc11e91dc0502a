//! Georeferencing a merged map from the geo hints of its members.
//!
//! A geo hint says where a device was when it built a map: a WGS84 position with an accuracy.
//! Its *anchor* is the matching point of the map, the centroid of its camera centres (map
//! frame). A component with three or more hinted members gets `enu_from_component`, the
//! least-squares Sim(3) from the anchors in the component frame to the hints in the ENU frame of
//! the first hint (Umeyama, weighted by 1/accuracy²), and every member a GeoPose. With fewer
//! hints, or anchors that are (nearly) collinear, there is no georeference.

use nalgebra::{Point3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::geometry::geo::{Enu, GeoPoint};
use crate::geometry::transform::{Mode, Sim3};
use crate::registration::estimate::umeyama::umeyama;

/// A device's geo hint for a map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeoHint {
    pub position: GeoPoint,
    /// 1-σ horizontal accuracy (m, > 0).
    pub accuracy_m: f64,
    /// The map-frame point the position belongs to: the centroid of the map's camera centres.
    pub anchor: [f64; 3],
}

impl GeoHint {
    /// A valid position, a finite positive accuracy, a finite anchor.
    pub fn is_valid(&self) -> bool {
        self.position.is_valid()
            && self.accuracy_m.is_finite()
            && self.accuracy_m > 0.0
            && self.anchor.iter().all(|v| v.is_finite())
    }

    /// Whether two hinted maps may show the same place: their positions are at most `radius_m`
    /// plus both accuracies apart.
    pub fn may_overlap(&self, other: &GeoHint, radius_m: f64) -> bool {
        self.position.distance_m(&other.position) <= radius_m + self.accuracy_m + other.accuracy_m
    }
}

/// Most hints a component needs to be georeferenced.
pub const MIN_HINTS: usize = 3;

/// A component's placement on the earth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Georeference {
    /// The ENU frame's origin (the first hint's position).
    pub origin: GeoPoint,
    /// Component frame → ENU metres.
    pub enu_from_component: Sim3,
    /// Root-mean-square distance (m) between the hints and their anchors placed by it.
    pub rms_m: f64,
    /// Hints used.
    pub hints: usize,
}

/// The pose of a map on the earth (OGC GeoPose Basic-Quaternion, plus its scale).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeoPose {
    /// Where the map frame's origin is.
    pub position: GeoPoint,
    /// `enu_from_map` rotation, in the ENU frame of the georeference's origin (the tangent
    /// planes of a component's members differ by well under a degree).
    pub orientation: UnitQuaternion<f64>,
    /// Metres per map unit.
    pub scale: f64,
}

/// Georeferences a component from its members' hints: `(component_from_map, hint)` each.
pub fn georeference(members: &[(Sim3, GeoHint)]) -> Option<Georeference> {
    if members.len() < MIN_HINTS {
        return None;
    }
    let enu = Enu::new(members[0].1.position);
    let anchors: Vec<Point3<f64>> = members
        .iter()
        .map(|(t, h)| t.apply(&Point3::from(h.anchor)))
        .collect();
    let targets: Vec<Point3<f64>> = members
        .iter()
        .map(|(_, h)| enu.to_enu(&h.position))
        .collect();
    // Collinear anchors leave the rotation about their line free.
    let centre = anchors.iter().fold(Point3::origin(), |a, p| a + p.coords) / anchors.len() as f64;
    let spread = anchors.iter().fold(nalgebra::Matrix3::zeros(), |m, p| {
        m + (p - centre) * (p - centre).transpose()
    });
    let mut eig: Vec<f64> = spread.symmetric_eigenvalues().iter().copied().collect();
    eig.sort_by(f64::total_cmp);
    // Planar anchors are fine; on a line (second variance negligible) they are not.
    if !(eig[2] > 0.0 && eig[1] > 1e-6 * eig[2]) {
        return None;
    }
    let weights: Vec<f64> = members
        .iter()
        .map(|(_, h)| 1.0 / (h.accuracy_m * h.accuracy_m))
        .collect();
    let enu_from_component = umeyama(&anchors, &targets, Some(&weights), Mode::Sim3)?;
    let rms_m = (anchors
        .iter()
        .zip(&targets)
        .map(|(a, t)| (enu_from_component.apply(a) - t).norm_squared())
        .sum::<f64>()
        / anchors.len() as f64)
        .sqrt();
    enu_from_component.is_valid().then_some(Georeference {
        origin: enu.origin,
        enu_from_component,
        rms_m,
        hints: members.len(),
    })
}

impl Georeference {
    /// The GeoPose of a member with this `component_from_map`.
    pub fn geopose(&self, component_from_map: &Sim3) -> GeoPose {
        let enu_from_map = self.enu_from_component * *component_from_map;
        GeoPose {
            position: Enu::new(self.origin).to_geo(&enu_from_map.apply(&Point3::origin())),
            orientation: UnitQuaternion::from_rotation_matrix(&enu_from_map.rotation),
            scale: enu_from_map.scale,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn three_hints_recover_the_component_on_the_earth() {
        let origin = GeoPoint {
            latitude_deg: 47.3769,
            longitude_deg: 8.5417,
            height_m: 408.0,
        };
        let enu = Enu::new(origin);
        // The truth: component units are 0.5 m, rotated and shifted against ENU.
        let truth = Sim3::new(
            0.5,
            Rotation3::from_euler_angles(0.0, 0.0, 0.7),
            Vector3::new(10.0, -5.0, 1.0),
        );
        let anchors = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(40.0, 0.0, 2.0),
            Point3::new(10.0, 30.0, 0.0),
            Point3::new(-20.0, 15.0, 1.0),
        ];
        let poses = [
            Sim3::identity(),
            Sim3::new(
                2.0,
                Rotation3::from_euler_angles(0.1, 0.2, 0.3),
                Vector3::new(1.0, 2.0, 3.0),
            ),
            Sim3::new(0.5, Rotation3::identity(), Vector3::new(-4.0, 0.0, 0.0)),
            Sim3::new(
                1.0,
                Rotation3::from_euler_angles(0.0, 0.0, 2.0),
                Vector3::zeros(),
            ),
        ];
        let members: Vec<(Sim3, GeoHint)> = anchors
            .iter()
            .zip(&poses)
            .map(|(a, p)| {
                // The anchor in each map's own frame, the hint where the truth puts it.
                let in_map = p.inverse().apply(a);
                let hint = GeoHint {
                    position: enu.to_geo(&truth.apply(a)),
                    accuracy_m: 3.0,
                    anchor: [in_map.x, in_map.y, in_map.z],
                };
                (*p, hint)
            })
            .collect();
        assert!(
            georeference(&members[..2]).is_none(),
            "two hints are not enough"
        );
        let g = georeference(&members).expect("georeferenced");
        assert!(g.rms_m < 1e-6, "{}", g.rms_m);
        assert!((g.enu_from_component.scale - 0.5).abs() < 1e-9);
        // Member 1's GeoPose: its origin where the truth puts it, its scale 0.5 · 2.
        let pose = g.geopose(&poses[1]);
        let want = enu.to_geo(&truth.apply(&poses[1].apply(&Point3::origin())));
        assert!(pose.position.distance_m(&want) < 1e-6);
        assert!((pose.scale - 1.0).abs() < 1e-9);
        // Hints on a line do not fix the rotation about it.
        let line: Vec<(Sim3, GeoHint)> = (0..3)
            .map(|i| {
                let a = Point3::new(10.0 * f64::from(i), 0.0, 0.0);
                let hint = GeoHint {
                    position: enu.to_geo(&truth.apply(&a)),
                    accuracy_m: 3.0,
                    anchor: [a.x, a.y, a.z],
                };
                (Sim3::identity(), hint)
            })
            .collect();
        assert!(georeference(&line).is_none());
    }

    #[test]
    fn hints_far_apart_do_not_overlap() {
        let at = |lat: f64| GeoHint {
            position: GeoPoint {
                latitude_deg: lat,
                longitude_deg: 8.0,
                height_m: 0.0,
            },
            accuracy_m: 10.0,
            anchor: [0.0; 3],
        };
        // 0.01° of latitude is about 1.1 km.
        assert!(at(47.0).may_overlap(&at(47.001), 100.0));
        assert!(!at(47.0).may_overlap(&at(47.01), 100.0));
        assert!(at(47.0).may_overlap(&at(47.01), 1100.0));
    }
}
