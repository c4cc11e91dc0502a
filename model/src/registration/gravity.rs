//! What an XR device knows about its map's frame, and what it leaves to estimate.
//!
//! ARKit, ARCore, Meta's and Microsoft's runtimes give an app a world frame that is
//! gravity-aligned (their up, opposite to gravity, is known to about a degree) and metric
//! (visual-inertial odometry: metres, a few per cent of scale drift). Two such maps of one
//! place differ by a yaw about the vertical, a translation and a scale near 1: four degrees of
//! freedom (five with the scale), not seven.
//!
//! A [`DeviceFrame`] is that knowledge for one map (in the map's own frame). [`PairPrior`]
//! combines two: both clouds are *levelled* (rotated so that their up is `+z`,
//! [`level_from_map`]), the estimators solve for a yaw ([`Dof::Yaw`]) between the levelled
//! frames — with the scale fixed near 1 (within both scale accuracies) when both maps are
//! metric, free otherwise — and the result is carried back:
//! `target_from_source = level_t⁻¹ · T_levelled · level_s`.

use nalgebra::{Rotation3, Unit, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::transform::{Mode, Sim3};
use crate::registration::estimate::{Dof, RansacOptions, ScaleRange};

/// The up accuracy assumed when a device gives none (degrees).
pub const DEFAULT_UP_ACCURACY_DEG: f64 = 2.0;
/// The scale accuracy assumed when a metric device gives none (relative, 0.05 = 5 %).
pub const DEFAULT_SCALE_ACCURACY: f64 = 0.05;
/// The largest up accuracy a device may state (degrees): beyond it the hint says little.
pub const MAX_UP_ACCURACY_DEG: f64 = 30.0;
/// The largest scale accuracy a metric device may state.
pub const MAX_SCALE_ACCURACY: f64 = 0.5;

/// Why a device frame is refused; each names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("up must be three finite numbers, not all zero (got {0:?})")]
    Up([f64; 3]),
    #[error("up_accuracy_deg must be in (0, {MAX_UP_ACCURACY_DEG}] (got {0})")]
    UpAccuracy(f64),
    #[error("scale_accuracy must be in (0, {MAX_SCALE_ACCURACY}] (got {0})")]
    ScaleAccuracy(f64),
}

/// A map's gravity and scale hint, in the map's own frame.
///
/// Invariants (held by [`DeviceFrame::new`]): `up` is a unit vector; the accuracies are
/// positive and within their maxima.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DeviceFrame {
    /// The up direction (opposite to gravity), unit length, in map coordinates.
    pub up: Vector3<f64>,
    /// The map's units are metres from a metric sensor.
    pub metric: bool,
    /// 1-sigma-ish bound on the angle between `up` and the true up (degrees).
    pub up_accuracy_deg: f64,
    /// Bound on the relative scale error of a metric map (0.05 = 5 %); unused when not metric.
    pub scale_accuracy: f64,
}

impl DeviceFrame {
    /// Checks and normalises a hint: `up` of any non-zero finite length; an accuracy of 0
    /// means the default ([`DEFAULT_UP_ACCURACY_DEG`], [`DEFAULT_SCALE_ACCURACY`]).
    pub fn new(
        up: [f64; 3],
        metric: bool,
        up_accuracy_deg: f64,
        scale_accuracy: f64,
    ) -> Result<Self, FrameError> {
        let v = Vector3::from(up);
        let norm = v.norm();
        if !(v.iter().all(|c| c.is_finite()) && norm.is_finite() && norm > 0.0) {
            return Err(FrameError::Up(up));
        }
        let up_accuracy_deg = if up_accuracy_deg == 0.0 {
            DEFAULT_UP_ACCURACY_DEG
        } else {
            up_accuracy_deg
        };
        if !(up_accuracy_deg > 0.0 && up_accuracy_deg <= MAX_UP_ACCURACY_DEG) {
            return Err(FrameError::UpAccuracy(up_accuracy_deg));
        }
        let scale_accuracy = if scale_accuracy == 0.0 {
            DEFAULT_SCALE_ACCURACY
        } else {
            scale_accuracy
        };
        if !(scale_accuracy > 0.0 && scale_accuracy <= MAX_SCALE_ACCURACY) {
            return Err(FrameError::ScaleAccuracy(scale_accuracy));
        }
        Ok(Self {
            up: v / norm,
            metric,
            up_accuracy_deg,
            scale_accuracy,
        })
    }

    /// The levelling rotation of this map ([`level_from_map`] of `up`).
    pub fn level_from_map(&self) -> Rotation3<f64> {
        level_from_map(&self.up)
    }

    /// The same hint after the map's coordinates move by `new_from_map`: `up` turns with the
    /// rotation, the units scale with it (a merged component keeps its anchor's hint).
    pub fn transformed(&self, new_from_map: &Sim3) -> Self {
        Self {
            up: new_from_map.rotation * self.up,
            metric: self.metric && (new_from_map.scale - 1.0).abs() <= self.scale_accuracy,
            ..*self
        }
    }
}

/// The smallest rotation taking `up` (non-zero) to `+z`: a levelled map's up is `+z`. For an
/// `up` opposite to `+z`, the half turn about `+x`.
pub fn level_from_map(up: &Vector3<f64>) -> Rotation3<f64> {
    let u = up.normalize();
    Rotation3::rotation_between(&u, &Vector3::z()).unwrap_or_else(|| {
        if u.z > 0.0 {
            Rotation3::identity()
        } else {
            Rotation3::from_axis_angle(&Unit::new_unchecked(Vector3::x()), std::f64::consts::PI)
        }
    })
}

/// What two device frames leave to estimate between their maps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairPrior {
    /// Levels the source map (`levelled_source_from_source`).
    pub source_level: Rotation3<f64>,
    /// Levels the target map.
    pub target_level: Rotation3<f64>,
    /// Both maps are metric: the scale is 1 within `scale_accuracy`.
    pub metric: bool,
    /// The sum of both maps' scale accuracies (metric pairs only).
    pub scale_accuracy: f64,
    /// The sum of both maps' up accuracies (degrees): the most a right pose may tilt one
    /// levelled map against the other.
    pub max_tilt_deg: f64,
}

impl PairPrior {
    /// The prior of a source and a target that both carry a device frame.
    pub fn between(source: &DeviceFrame, target: &DeviceFrame) -> Self {
        Self {
            source_level: source.level_from_map(),
            target_level: target.level_from_map(),
            metric: source.metric && target.metric,
            scale_accuracy: source.scale_accuracy + target.scale_accuracy,
            max_tilt_deg: source.up_accuracy_deg + target.up_accuracy_deg,
        }
    }

    /// The prior of a pair, when both sides carry a device frame; `None` falls back to the
    /// full estimate of the requested mode.
    pub fn of(source: Option<&DeviceFrame>, target: Option<&DeviceFrame>) -> Option<Self> {
        Some(Self::between(source?, target?))
    }

    /// The prior of the pair with source and target swapped.
    pub fn swapped(&self) -> Self {
        Self {
            source_level: self.target_level,
            target_level: self.source_level,
            ..*self
        }
    }

    /// The mode the levelled pair is normalised and estimated in: SE(3)'s common unit for a
    /// metric pair (its scale is 1 up to the accuracy), else the requested `mode`.
    pub fn mode(&self, requested: Mode) -> Mode {
        if self.metric {
            Mode::Se3
        } else {
            requested
        }
    }

    /// The degrees of freedom between the levelled, normalised frames: a yaw, with the scale
    /// within the metric accuracy (metric pairs, normalised with one unit), free within the
    /// RANSAC bounds in Sim(3), or 1 in SE(3).
    pub fn dof(&self, requested: Mode, ransac: &RansacOptions) -> Dof {
        let scale = match (self.metric, requested) {
            (true, _) => ScaleRange::metric(self.scale_accuracy),
            (false, Mode::Sim3) => ScaleRange {
                min: ransac.min_scale,
                max: ransac.max_scale,
            },
            (false, Mode::Se3) => ScaleRange::metric(0.0),
        };
        Dof::Yaw {
            scale,
            max_tilt_deg: self.max_tilt_deg,
        }
    }

    /// The levellings as similarities: (`levelled_source_from_source`,
    /// `levelled_target_from_target`).
    pub fn levelling(&self) -> (Sim3, Sim3) {
        let as_sim3 = |r: Rotation3<f64>| Sim3::new(1.0, r, Vector3::zeros());
        (as_sim3(self.source_level), as_sim3(self.target_level))
    }

    /// A transform between the maps' own frames, as one between the levelled frames.
    pub fn level(&self, target_from_source: &Sim3) -> Sim3 {
        let (s, t) = self.levelling();
        t * *target_from_source * s.inverse()
    }

    /// A transform between the levelled frames, carried back into the maps' own frames.
    pub fn unlevel(&self, levelled: &Sim3) -> Sim3 {
        let (s, t) = self.levelling();
        t.inverse() * *levelled * s
    }

    /// How far `target_from_source` (maps' own frames) tilts the source's up away from the
    /// target's (degrees): 0 for any yaw between levelled frames.
    pub fn tilt_deg(&self, target_from_source: &Sim3) -> f64 {
        crate::registration::estimate::dof::tilt_deg(&self.level(target_from_source).rotation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_takes_up_to_z() {
        for up in [
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, 0.0, -3.0],
            [0.3, -0.2, 0.9],
            [-1.0, 0.0, 0.0],
        ] {
            let f = DeviceFrame::new(up, false, 0.0, 0.0).unwrap();
            let z = f.level_from_map() * f.up;
            assert!((z - Vector3::z()).norm() < 1e-12, "{up:?}: {z}");
            assert_eq!(f.up_accuracy_deg, DEFAULT_UP_ACCURACY_DEG);
        }
    }

    #[test]
    fn bad_hints_name_their_field() {
        assert_eq!(
            DeviceFrame::new([0.0; 3], true, 0.0, 0.0),
            Err(FrameError::Up([0.0; 3]))
        );
        assert!(DeviceFrame::new([f64::NAN, 1.0, 0.0], true, 0.0, 0.0).is_err());
        assert!(DeviceFrame::new([f64::INFINITY, 1.0, 0.0], true, 0.0, 0.0).is_err());
        let e = DeviceFrame::new([0.0, 1.0, 0.0], true, -1.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("up_accuracy_deg"), "{e}");
        let e = DeviceFrame::new([0.0, 1.0, 0.0], true, 1.0, 2.0).unwrap_err();
        assert!(e.to_string().contains("scale_accuracy"), "{e}");
    }

    /// A yaw between levelled frames, carried back, maps the source's up onto the target's.
    #[test]
    fn unlevel_keeps_up_on_up() {
        let s = DeviceFrame::new([0.0, 1.0, 0.0], true, 1.0, 0.02).unwrap();
        let t = DeviceFrame::new([0.2, 0.1, 1.0], true, 1.0, 0.02).unwrap();
        let p = PairPrior::between(&s, &t);
        assert!(p.metric);
        assert!((p.max_tilt_deg - 2.0).abs() < 1e-12);
        let yaw = Sim3::new(
            1.01,
            Rotation3::from_axis_angle(&Vector3::z_axis(), 0.7),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let m = p.unlevel(&yaw);
        assert!((m.rotation * s.up - t.up).norm() < 1e-12);
        assert!(p.tilt_deg(&m) < 1e-9);
        let tilted = Sim3::new(
            1.0,
            Rotation3::from_axis_angle(&Vector3::x_axis(), 0.1),
            Vector3::zeros(),
        );
        assert!((p.tilt_deg(&p.unlevel(&tilted)) - 0.1f64.to_degrees()).abs() < 1e-9);
        assert!(matches!(
            p.dof(Mode::Sim3, &RansacOptions::default()),
            Dof::Yaw { scale, .. } if (scale.max - 1.04).abs() < 1e-12
        ));
        assert_eq!(p.mode(Mode::Sim3), Mode::Se3);
    }
}
