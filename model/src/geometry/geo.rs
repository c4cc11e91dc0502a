//! WGS84 positions and the local East-North-Up frame, for the geo hints devices attach to maps.
//!
//! Conventions: latitude and longitude in degrees (WGS84, EPSG:4326), height in metres above
//! the ellipsoid; ECEF in metres; an ENU frame is tangent to the ellipsoid at its origin, x east,
//! y north, z up, in metres.

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis (m) and flattening.
const A: f64 = 6_378_137.0;
const F: f64 = 1.0 / 298.257_223_563;

/// A WGS84 position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeoPoint {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    /// Metres above the WGS84 ellipsoid.
    pub height_m: f64,
}

impl GeoPoint {
    /// Latitude within ±90°, longitude within ±180°, all finite.
    pub fn is_valid(&self) -> bool {
        self.latitude_deg.is_finite()
            && self.longitude_deg.is_finite()
            && self.height_m.is_finite()
            && self.latitude_deg.abs() <= 90.0
            && self.longitude_deg.abs() <= 180.0
    }

    /// Earth-centred, earth-fixed coordinates (m).
    pub fn ecef(&self) -> Vector3<f64> {
        let e2 = F * (2.0 - F);
        let (lat, lon) = (
            self.latitude_deg.to_radians(),
            self.longitude_deg.to_radians(),
        );
        let n = A / (1.0 - e2 * lat.sin().powi(2)).sqrt();
        Vector3::new(
            (n + self.height_m) * lat.cos() * lon.cos(),
            (n + self.height_m) * lat.cos() * lon.sin(),
            (n * (1.0 - e2) + self.height_m) * lat.sin(),
        )
    }

    /// The position of ECEF coordinates (iterated to well under a millimetre near the surface).
    pub fn from_ecef(x: &Vector3<f64>) -> Self {
        let e2 = F * (2.0 - F);
        let p = x.x.hypot(x.y);
        let lon = x.y.atan2(x.x);
        let mut lat = x.z.atan2(p * (1.0 - e2));
        let mut h = 0.0;
        for _ in 0..8 {
            let n = A / (1.0 - e2 * lat.sin().powi(2)).sqrt();
            h = if lat.cos().abs() > 1e-9 {
                p / lat.cos() - n
            } else {
                x.z.abs() - n * (1.0 - e2)
            };
            lat = x.z.atan2(p * (1.0 - e2 * n / (n + h)));
        }
        Self {
            latitude_deg: lat.to_degrees(),
            longitude_deg: lon.to_degrees(),
            height_m: h,
        }
    }

    /// Straight-line distance to `other` (m).
    pub fn distance_m(&self, other: &GeoPoint) -> f64 {
        (self.ecef() - other.ecef()).norm()
    }
}

/// The East-North-Up frame tangent at `origin`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Enu {
    pub origin: GeoPoint,
    origin_ecef: Vector3<f64>,
    /// Rows: east, north, up in ECEF.
    enu_from_ecef: Rotation3<f64>,
}

impl Enu {
    pub fn new(origin: GeoPoint) -> Self {
        let (lat, lon) = (
            origin.latitude_deg.to_radians(),
            origin.longitude_deg.to_radians(),
        );
        let east = Vector3::new(-lon.sin(), lon.cos(), 0.0);
        let north = Vector3::new(-lat.sin() * lon.cos(), -lat.sin() * lon.sin(), lat.cos());
        let up = Vector3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin());
        let rows = Matrix3::from_rows(&[east.transpose(), north.transpose(), up.transpose()]);
        Self {
            origin,
            origin_ecef: origin.ecef(),
            enu_from_ecef: Rotation3::from_matrix_unchecked(rows),
        }
    }

    /// `p` in this frame (m).
    pub fn to_enu(&self, p: &GeoPoint) -> Point3<f64> {
        Point3::from(self.enu_from_ecef * (p.ecef() - self.origin_ecef))
    }

    /// The position of a point of this frame.
    pub fn to_geo(&self, p: &Point3<f64>) -> GeoPoint {
        GeoPoint::from_ecef(&(self.enu_from_ecef.inverse() * p.coords + self.origin_ecef))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn zurich() -> GeoPoint {
        GeoPoint {
            latitude_deg: 47.3769,
            longitude_deg: 8.5417,
            height_m: 408.0,
        }
    }

    #[test]
    fn ecef_round_trips_and_matches_known_values() {
        // The equator at the prime meridian is (a, 0, 0); the north pole is (0, 0, b).
        let e = GeoPoint {
            latitude_deg: 0.0,
            longitude_deg: 0.0,
            height_m: 0.0,
        }
        .ecef();
        assert!((e - Vector3::new(A, 0.0, 0.0)).norm() < 1e-6);
        let pole = GeoPoint {
            latitude_deg: 90.0,
            longitude_deg: 0.0,
            height_m: 0.0,
        }
        .ecef();
        assert!((pole.z - A * (1.0 - F)).abs() < 1e-6 && pole.x.abs() < 1e-6);
        for p in [
            zurich(),
            GeoPoint {
                latitude_deg: -33.9,
                longitude_deg: 151.2,
                height_m: -20.0,
            },
        ] {
            let q = GeoPoint::from_ecef(&p.ecef());
            assert!(p.distance_m(&q) < 1e-6, "{p:?} {q:?}");
        }
    }

    #[test]
    fn enu_axes_point_east_north_and_up() {
        let enu = Enu::new(zurich());
        let north = GeoPoint {
            latitude_deg: zurich().latitude_deg + 0.001,
            ..zurich()
        };
        let east = GeoPoint {
            longitude_deg: zurich().longitude_deg + 0.001,
            ..zurich()
        };
        let up = GeoPoint {
            height_m: zurich().height_m + 10.0,
            ..zurich()
        };
        let (n, e, u) = (enu.to_enu(&north), enu.to_enu(&east), enu.to_enu(&up));
        assert!((n.y - 111.2).abs() < 0.5 && n.x.abs() < 1e-6, "{n}");
        assert!((e.x - 75.4).abs() < 0.5 && e.y.abs() < 0.01, "{e}");
        assert!((u.z - 10.0).abs() < 1e-6 && u.x.abs() < 1e-6, "{u}");
        let back = enu.to_geo(&Point3::new(120.0, -40.0, 3.0));
        assert!((enu.to_enu(&back) - Point3::new(120.0, -40.0, 3.0)).norm() < 1e-6);
    }
}
