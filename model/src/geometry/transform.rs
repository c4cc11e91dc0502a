//! Similarity transforms.
//!
//! Convention used everywhere in colabsfm: a transform named `target_from_source` maps a point
//! expressed in the source frame into the target frame, `x_target = s·R·x_source + t`, so that
//! composition reads right to left: `c_from_a = c_from_b * b_from_a`.

use nalgebra::{Matrix3, Matrix4, Point3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Which transform family a registration estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Rigid: rotation + translation, scale fixed to 1.
    Se3,
    /// Similarity: rotation + translation + uniform scale.
    Sim3,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Se3 => "se3",
            Mode::Sim3 => "sim3",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "se3" => Ok(Mode::Se3),
            "sim3" => Ok(Mode::Sim3),
            other => Err(format!("unknown mode {other:?} (expected se3 or sim3)")),
        }
    }
}

impl TryFrom<String> for Mode {
    type Error = String;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A similarity transform `x ↦ s·R·x + t` (s > 0, R a proper rotation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sim3 {
    pub scale: f64,
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Sim3 {
    pub fn identity() -> Self {
        Self {
            scale: 1.0,
            rotation: Rotation3::identity(),
            translation: Vector3::zeros(),
        }
    }

    pub fn new(scale: f64, rotation: Rotation3<f64>, translation: Vector3<f64>) -> Self {
        Self {
            scale,
            rotation,
            translation,
        }
    }

    /// A pure uniform scaling about the origin.
    pub fn from_scale(scale: f64) -> Self {
        Self {
            scale,
            ..Self::identity()
        }
    }

    /// Applies the transform to a point.
    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.scale * (self.rotation * p.coords) + self.translation)
    }

    /// Applies only the rotation (normals, directions): scale and translation do not act on them.
    pub fn apply_direction(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * v
    }

    /// The inverse: `source_from_target` for a `target_from_source`.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        let s_inv = 1.0 / self.scale;
        Self {
            scale: s_inv,
            rotation: r_inv,
            translation: -(s_inv * (r_inv * self.translation)),
        }
    }

    /// Row-major 4×4 homogeneous matrix `[[sR, t], [0, 1]]`.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        let sr = self.rotation.matrix() * self.scale;
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&sr);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// The matrix as nested row-major arrays (for JSON).
    pub fn matrix_rows(&self) -> [[f64; 4]; 4] {
        let m = self.matrix();
        std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
    }

    /// The rotation as nested row-major arrays (for JSON).
    pub fn rotation_rows(&self) -> [[f64; 3]; 3] {
        let m = self.rotation.matrix();
        std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
    }

    /// Builds from a row-major 3×3 rotation; the matrix is re-orthonormalised (nearest rotation).
    pub fn from_rows(scale: f64, rotation: [[f64; 3]; 3], translation: [f64; 3]) -> Self {
        let m = Matrix3::from_fn(|r, c| rotation[r][c]);
        Self {
            scale,
            rotation: nearest_rotation(&m),
            translation: Vector3::from(translation),
        }
    }

    /// Unit quaternion of the rotation (w, x, y, z via nalgebra's accessors).
    pub fn quaternion(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_rotation_matrix(&self.rotation)
    }

    /// True when every component is finite and the scale is positive.
    pub fn is_valid(&self) -> bool {
        self.scale.is_finite()
            && self.scale > 0.0
            && self.translation.iter().all(|v| v.is_finite())
            && self.rotation.matrix().iter().all(|v| v.is_finite())
    }
}

impl std::ops::Mul for Sim3 {
    type Output = Sim3;
    /// `(a * b)(x) = a(b(x))`.
    fn mul(self, b: Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * b.scale,
            rotation: self.rotation * b.rotation,
            translation: self.scale * (self.rotation * b.translation) + self.translation,
        }
    }
}

/// The angle of the rotation `a⁻¹ · b` (radians, in [0, π]), from both the trace and the skew
/// part (`atan2`): accurate for tiny angles, where `acos` of the trace loses precision and, for a
/// trace rounded past 3, is NaN.
pub fn angle_between(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    let m = a.matrix().transpose() * b.matrix();
    let cos = (m.trace() - 1.0) / 2.0;
    let sin = 0.5
        * Vector3::new(
            m[(2, 1)] - m[(1, 2)],
            m[(0, 2)] - m[(2, 0)],
            m[(1, 0)] - m[(0, 1)],
        )
        .norm();
    sin.atan2(cos)
}

/// The proper rotation closest (Frobenius) to `m`, by SVD with a determinant fix.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Rotation3::identity();
    };
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    Rotation3::from_matrix_unchecked(u * d * v_t)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Sim3 {
        Sim3::new(
            2.5,
            Rotation3::from_euler_angles(0.3, -1.2, 2.0),
            Vector3::new(1.0, -4.0, 0.5),
        )
    }

    #[test]
    fn inverse_and_composition() {
        let a = sample();
        let p = Point3::new(0.3, 2.0, -1.0);
        let back = a.inverse().apply(&a.apply(&p));
        assert!((back - p).norm() < 1e-12);
        let b = Sim3::new(
            0.5,
            Rotation3::from_euler_angles(1.0, 0.0, 0.2),
            Vector3::x(),
        );
        assert!(((a * b).apply(&p) - a.apply(&b.apply(&p))).norm() < 1e-12);
        let h = a.matrix() * p.to_homogeneous();
        assert!((Point3::from_homogeneous(h).unwrap() - a.apply(&p)).norm() < 1e-12);
    }

    #[test]
    fn nearest_rotation_is_proper_orthonormal_and_nearest() {
        // A reflection-like matrix (det < 0), a noisy rotation, and a rotation itself.
        let exact = Rotation3::from_euler_angles(0.4, -0.2, 1.1);
        let noise = Matrix3::new(0.01, -0.02, 0.0, 0.03, 0.0, 0.01, -0.01, 0.02, 0.02);
        for m in [
            Matrix3::new(1.0, 0.01, 0.0, 0.0, 1.0, 0.02, 0.0, 0.0, -1.0),
            exact.matrix() + noise,
            *exact.matrix(),
        ] {
            let r = nearest_rotation(&m);
            let rm = r.matrix();
            assert!((rm.determinant() - 1.0).abs() < 1e-12);
            assert!((rm.transpose() * rm - Matrix3::identity()).norm() < 1e-12);
            // No rotation on a dense set of perturbations of it is closer to m.
            let best = (rm - m).norm();
            for i in 0..300 {
                let a = |k: u32| ((i * 7 + k as usize * 13) % 41) as f64 / 40.0 - 0.5;
                let q = r * Rotation3::from_euler_angles(0.2 * a(1), 0.2 * a(2), 0.2 * a(3));
                assert!(best <= (q.matrix() - m).norm() + 1e-12, "{m}");
            }
        }
        let r = nearest_rotation(exact.matrix());
        assert!((r.matrix() - exact.matrix()).norm() < 1e-12);
    }
}
