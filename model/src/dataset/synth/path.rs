//! Camera paths and look-at poses of the synthetic scene.
//!
//! Poses are COLMAP `cam_from_world` (camera x right, y down, z forward); world z is up.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// `cam_from_world` rotation and translation of a camera at `centre` looking at `target` with
/// world z up and an extra roll (radians) about the viewing axis. Returns `None` when the
/// viewing direction is (nearly) vertical or degenerate.
pub(crate) fn look_at(
    centre: &Vector3<f64>,
    target: &Vector3<f64>,
    roll: f64,
) -> Option<(UnitQuaternion<f64>, Vector3<f64>)> {
    let forward = (target - centre).try_normalize(1e-12)?;
    let right = forward.cross(&Vector3::z()).try_normalize(1e-6)?;
    let down = forward.cross(&right);
    let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
    let roll_m = Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
    let cam_from_world = roll_m * Rotation3::from_matrix_unchecked(r);
    let q = UnitQuaternion::from_rotation_matrix(&cam_from_world);
    Some((q, -(q * centre)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_puts_target_on_the_optical_axis() {
        let c = Vector3::new(3.0, -2.0, 1.6);
        let t = Vector3::new(-5.0, 4.0, 6.0);
        let (q, tr) = look_at(&c, &t, 0.1).expect("pose");
        let p = q * t + tr;
        assert!(p.x.abs() < 1e-9 && p.y.abs() < 1e-9 && p.z > 0.0);
        assert!((q * c + tr).norm() < 1e-9);
        // Without roll, a point above the target is imaged above it (smaller y).
        let (q0, t0) = look_at(&c, &t, 0.0).expect("pose");
        let up = q0 * (t + Vector3::z()) + t0;
        assert!(up.y < 0.0);
    }
}
