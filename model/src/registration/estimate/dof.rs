//! The degrees of freedom an estimate may use, and the closed-form fit of each.
//!
//! [`Dof::Full`] is any rotation and translation, with the scale fixed to 1 ([`Mode::Se3`]) or
//! free ([`Mode::Sim3`]): [`umeyama`]. [`Dof::Yaw`] is what two gravity-aligned maps differ by
//! once both are levelled (`+z` up in both, [`crate::registration::gravity`]): a rotation about
//! `+z` only, any translation, and a scale within a range (a fixed scale when the range is one
//! value, e.g. two metric maps). Two correspondences determine it ([`yaw_fit`]), against three
//! for the full transform, so RANSAC needs far fewer samples, and a hypothesis that tilts one
//! map against the other cannot arise.

use nalgebra::{Point3, Rotation3, Vector3};

use crate::geometry::transform::{Mode, Sim3};
use crate::registration::estimate::umeyama;

/// A closed range of scales (`target units per source unit`), `0 < min ≤ max`, finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleRange {
    pub min: f64,
    pub max: f64,
}

impl ScaleRange {
    /// `[1/(1+accuracy), 1+accuracy]`: two metric maps whose scales may each be off by up to
    /// `accuracy / 2` (e.g. 0.05 for the 5 % of a visual-inertial odometry).
    pub fn metric(accuracy: f64) -> Self {
        let a = accuracy.max(0.0);
        Self {
            min: 1.0 / (1.0 + a),
            max: 1.0 + a,
        }
    }

    /// Whether `s` lies in the range (with a relative slack of 1e-9 for rounding).
    pub fn contains(&self, s: f64) -> bool {
        s >= self.min * (1.0 - 1e-9) && s <= self.max * (1.0 + 1e-9)
    }

    /// `s` clamped into the range.
    pub fn clamp(&self, s: f64) -> f64 {
        s.clamp(self.min, self.max)
    }

    /// The geometric middle of the range (a metric pair's 1).
    pub fn middle(&self) -> f64 {
        (self.min * self.max).sqrt()
    }

    /// Whether the range holds one scale only (nothing to estimate).
    pub fn fixed(&self) -> bool {
        self.max <= self.min * (1.0 + 1e-12)
    }

    fn valid(&self) -> bool {
        self.min.is_finite() && self.max.is_finite() && self.min > 0.0 && self.min <= self.max
    }
}

/// What an estimator may change between the normalised source and target frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Dof {
    /// Any rotation; scale 1 ([`Mode::Se3`]) or free ([`Mode::Sim3`]).
    Full(Mode),
    /// A rotation about `+z` only (both clouds levelled), any translation, the scale within
    /// `scale`; `max_tilt_deg` is how far an edge's elevation may differ between the two
    /// clouds in a minimal sample (the levelling's error: both maps' up accuracies).
    Yaw {
        scale: ScaleRange,
        max_tilt_deg: f64,
    },
}

impl From<Mode> for Dof {
    fn from(mode: Mode) -> Self {
        Dof::Full(mode)
    }
}

impl Dof {
    /// Correspondences in a minimal sample: 3, or 2 for [`Dof::Yaw`].
    pub fn sample_size(&self) -> usize {
        match self {
            Dof::Full(_) => 3,
            Dof::Yaw { .. } => 2,
        }
    }

    /// Whether the scale is estimated (Sim(3), or a yaw with a scale range).
    pub fn estimates_scale(&self) -> bool {
        match self {
            Dof::Full(mode) => *mode == Mode::Sim3,
            Dof::Yaw { scale, .. } => !scale.fixed(),
        }
    }

    /// The weighted least-squares `target_from_source` of paired points within these degrees
    /// of freedom ([`umeyama`], or [`yaw_fit`]); `None` when degenerate.
    pub fn fit(
        &self,
        source: &[Point3<f64>],
        target: &[Point3<f64>],
        weights: Option<&[f64]>,
    ) -> Option<Sim3> {
        match self {
            Dof::Full(mode) => umeyama(source, target, weights, *mode),
            Dof::Yaw { scale, .. } => yaw_fit(source, target, weights, *scale),
        }
    }

    /// Whether the options are usable: a valid scale range, a tilt in [0°, 90°].
    pub fn validate(&self) -> Result<(), String> {
        match self {
            Dof::Full(_) => Ok(()),
            Dof::Yaw {
                scale,
                max_tilt_deg,
            } => {
                if !scale.valid() {
                    return Err(format!(
                        "yaw scale range [{}, {}] must be positive, finite and ordered",
                        scale.min, scale.max
                    ));
                }
                if !(0.0..=90.0).contains(max_tilt_deg) {
                    return Err(format!("max_tilt_deg {max_tilt_deg} must be in [0, 90]"));
                }
                Ok(())
            }
        }
    }
}

/// Weighted least-squares `target_from_source = s · Rz(θ) · x + t` with `s` in `scale`: the
/// yaw from the horizontal cross-covariance of the centred points, the scale from their
/// projection (clamped into the range), the translation from the centroids. Exact for two
/// noise-free correspondences whose horizontal offset is not zero.
///
/// `None` for mismatched lengths, fewer than 2 pairs of positive weight, non-finite input, an
/// invalid range, or points without horizontal spread (the yaw is undetermined).
pub fn yaw_fit(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    weights: Option<&[f64]>,
    scale: ScaleRange,
) -> Option<Sim3> {
    let n = source.len();
    if n != target.len() || n < 2 || !scale.valid() {
        return None;
    }
    let weight = |i: usize| weights.map_or(Some(1.0), |w| w.get(i).copied());
    let mut total = 0.0;
    let mut sum_s = Vector3::zeros();
    let mut sum_t = Vector3::zeros();
    let mut used = 0;
    for i in 0..n {
        let w = weight(i)?;
        if !(w.is_finite() && w >= 0.0) {
            return None;
        }
        if w > 0.0 {
            used += 1;
        }
        total += w;
        sum_s += w * source[i].coords;
        sum_t += w * target[i].coords;
    }
    if used < 2 || !(total > 0.0 && total.is_finite()) {
        return None;
    }
    let (mu_s, mu_t) = (sum_s / total, sum_t / total);
    // a = Σ w (xs·xt + ys·yt), b = Σ w (xs·yt − ys·xt): θ = atan2(b, a) maximises Σ w dt·Rz(θ)ds.
    let (mut a, mut b, mut var_s) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let w = weight(i)?;
        let ds = source[i].coords - mu_s;
        let dt = target[i].coords - mu_t;
        a += w * (ds.x * dt.x + ds.y * dt.y);
        b += w * (ds.x * dt.y - ds.y * dt.x);
        var_s += w * ds.norm_squared();
    }
    if !(a.is_finite() && b.is_finite()) || a.hypot(b) <= 1e-12 * var_s.max(f64::MIN_POSITIVE) {
        return None;
    }
    let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), b.atan2(a));
    let mut projected = 0.0;
    for i in 0..n {
        let w = weight(i)?;
        let ds = rotation * (source[i].coords - mu_s);
        projected += w * ds.dot(&(target[i].coords - mu_t));
    }
    let s = if var_s > 0.0 {
        scale.clamp(projected / var_s)
    } else {
        return None;
    };
    let translation = mu_t - s * (rotation * mu_s);
    let m = Sim3::new(s, rotation, translation);
    m.is_valid().then_some(m)
}

/// The angle (degrees) between `v` and the horizontal plane (`z = 0`); 0 for a zero vector.
pub fn elevation_deg(v: &Vector3<f64>) -> f64 {
    let h = v.x.hypot(v.y);
    if h == 0.0 && v.z == 0.0 {
        0.0
    } else {
        v.z.atan2(h).to_degrees()
    }
}

/// The tilt of a rotation (degrees): the angle by which it moves `+z`. 0 for a pure yaw.
pub fn tilt_deg(r: &Rotation3<f64>) -> f64 {
    let z = r * Vector3::z();
    z.z.clamp(-1.0, 1.0).acos().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn yaw(deg: f64) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians())
    }

    /// Two noise-free correspondences give the exact yaw, scale and translation; a fixed
    /// scale range gives exactly that scale; collinear-vertical points are degenerate.
    #[test]
    fn yaw_fit_is_exact_on_two_noise_free_points() {
        let truth = Sim3::new(1.7, yaw(-123.0), Vector3::new(0.3, -2.0, 5.0));
        let s = [Point3::new(0.1, 0.2, 0.3), Point3::new(-1.0, 0.7, 0.9)];
        let t = s.map(|p| truth.apply(&p));
        let free = ScaleRange {
            min: 0.1,
            max: 10.0,
        };
        let m = yaw_fit(&s, &t, None, free).unwrap();
        assert!((m.matrix() - truth.matrix()).abs().max() < 1e-12, "{m:?}");
        let rigid = Sim3::new(1.0, yaw(40.0), Vector3::new(1.0, 2.0, 3.0));
        let t = s.map(|p| rigid.apply(&p));
        let fixed = ScaleRange::metric(0.0);
        assert!(fixed.fixed());
        let m = yaw_fit(&s, &t, None, fixed).unwrap();
        assert!((m.matrix() - rigid.matrix()).abs().max() < 1e-12);
        let vertical = [Point3::new(0.0, 0.0, 0.0), Point3::new(0.0, 0.0, 1.0)];
        assert!(yaw_fit(&vertical, &vertical, None, free).is_none());
        assert!(yaw_fit(&s[..1], &t[..1], None, free).is_none());
    }

    /// Many noisy correspondences: the yaw fit recovers the yaw, and a range clamps the scale.
    #[test]
    fn yaw_fit_least_squares_and_scale_bounds() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let truth = Sim3::new(1.03, yaw(75.0), Vector3::new(-1.0, 0.5, 0.2));
        let s: Vec<Point3<f64>> = (0..200)
            .map(|_| {
                Point3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.3..0.3),
                )
            })
            .collect();
        let t: Vec<Point3<f64>> = s
            .iter()
            .map(|p| truth.apply(p) + Vector3::new(1.0, -1.0, 0.5) * rng.random_range(-0.01..0.01))
            .collect();
        let m = yaw_fit(&s, &t, None, ScaleRange { min: 0.5, max: 2.0 }).unwrap();
        let err = (m.rotation.inverse() * truth.rotation).angle().to_degrees();
        assert!(err < 0.5, "{err}");
        assert!((m.scale - 1.03).abs() < 0.01, "{}", m.scale);
        assert!(tilt_deg(&m.rotation) < 1e-9);
        let m = yaw_fit(&s, &t, None, ScaleRange::metric(0.01)).unwrap();
        assert!((m.scale - 1.01).abs() < 1e-12, "clamped: {}", m.scale);
    }

    #[test]
    fn tilt_and_elevation() {
        assert!(tilt_deg(&yaw(33.0)) < 1e-12);
        let tilted = Rotation3::from_axis_angle(&Vector3::x_axis(), 3f64.to_radians());
        assert!((tilt_deg(&tilted) - 3.0).abs() < 1e-9);
        assert!((elevation_deg(&Vector3::new(1.0, 0.0, 1.0)) - 45.0).abs() < 1e-12);
        assert_eq!(elevation_deg(&Vector3::zeros()), 0.0);
        assert!(Dof::Yaw {
            scale: ScaleRange { min: 2.0, max: 1.0 },
            max_tilt_deg: 2.0
        }
        .validate()
        .is_err());
    }
}
