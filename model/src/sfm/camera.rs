//! COLMAP camera models: parameter counts, projection and unprojection.
//!
//! Pixel convention as COLMAP: the centre of the top-left pixel is (0.5, 0.5), x to the right,
//! y down. Camera frame: z forward, x right, y down. Normalised image coordinates are
//! (x/z, y/z) of a point in the camera frame.
//!
//! Every model follows COLMAP's definition (parameter order, distortion formulas), so that
//! intrinsics read from a COLMAP model project exactly as COLMAP projects them:
//!
//! * perspective models (`SIMPLE_PINHOLE` … `FULL_OPENCV`): normalised coordinates, then an
//!   additive distortion of the normalised plane, then focal length and principal point;
//! * perspective fisheye models (`SIMPLE_RADIAL_FISHEYE`, `RADIAL_FISHEYE`, `OPENCV_FISHEYE`,
//!   `THIN_PRISM_FISHEYE`, `RAD_TAN_THIN_PRISM_FISHEYE`, `SIMPLE_FISHEYE`, `FISHEYE`): the
//!   normalised point is first mapped to the equidistant plane (radius = the angle θ to the
//!   optical axis), then distorted additively there;
//! * `FOV`, `SIMPLE_DIVISION`, `DIVISION`, `EUCM` have closed-form projection and
//!   unprojection; `EQUIRECTANGULAR` maps azimuth/elevation to the image.
//!
//! Unprojection inverts the additive distortions with a bounded Newton iteration (numerical
//! Jacobian, trust region and backtracking, at most [`MAX_UNDISTORT_ITERATIONS`] steps). It
//! returns `None` rather than a wrong ray when the iteration does not converge or lands on a
//! folded branch of the distortion (negative Jacobian determinant, i.e. beyond the radius where
//! barrel distortion stops being monotonic), or when the ray would not point forward (z > 0).

use nalgebra::{Point2, Vector3};

/// Upper bound on Newton iterations when inverting a distortion.
pub const MAX_UNDISTORT_ITERATIONS: usize = 100;

/// Every camera model COLMAP writes, with its numeric id as stored in `cameras.bin` (the
/// position in [`CameraModel::ALL`]).
///
/// Ids 0–11 are the long-standing COLMAP models; 12–17 (`SIMPLE_DIVISION`, `DIVISION`,
/// `SIMPLE_FISHEYE`, `FISHEYE`, `EUCM`, `EQUIRECTANGULAR`) were added in newer COLMAP
/// releases with the same ids and parameter lists as here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CameraModel {
    /// `f, cx, cy`
    SimplePinhole,
    /// `fx, fy, cx, cy`
    Pinhole,
    /// `f, cx, cy, k`
    SimpleRadial,
    /// `f, cx, cy, k1, k2`
    Radial,
    /// `fx, fy, cx, cy, k1, k2, p1, p2`
    Opencv,
    /// `fx, fy, cx, cy, k1, k2, k3, k4`
    OpencvFisheye,
    /// `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6`
    FullOpencv,
    /// `fx, fy, cx, cy, omega`
    Fov,
    /// `f, cx, cy, k`
    SimpleRadialFisheye,
    /// `f, cx, cy, k1, k2`
    RadialFisheye,
    /// `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1`
    ThinPrismFisheye,
    /// `fx, fy, cx, cy, k0, k1, k2, k3, k4, k5, p0, p1, s0, s1, s2, s3`
    RadTanThinPrismFisheye,
    /// `f, cx, cy, k`
    SimpleDivision,
    /// `fx, fy, cx, cy, k`
    Division,
    /// `f, cx, cy`
    SimpleFisheye,
    /// `fx, fy, cx, cy`
    Fisheye,
    /// `fx, fy, cx, cy, alpha, beta`
    Eucm,
    /// `w, h` (image size in pixels)
    Equirectangular,
}

impl CameraModel {
    /// All models, in id order.
    pub const ALL: [CameraModel; 18] = [
        CameraModel::SimplePinhole,
        CameraModel::Pinhole,
        CameraModel::SimpleRadial,
        CameraModel::Radial,
        CameraModel::Opencv,
        CameraModel::OpencvFisheye,
        CameraModel::FullOpencv,
        CameraModel::Fov,
        CameraModel::SimpleRadialFisheye,
        CameraModel::RadialFisheye,
        CameraModel::ThinPrismFisheye,
        CameraModel::RadTanThinPrismFisheye,
        CameraModel::SimpleDivision,
        CameraModel::Division,
        CameraModel::SimpleFisheye,
        CameraModel::Fisheye,
        CameraModel::Eucm,
        CameraModel::Equirectangular,
    ];

    /// COLMAP's numeric model id.
    pub fn id(self) -> i32 {
        Self::ALL.iter().position(|m| *m == self).unwrap_or(0) as i32
    }

    /// The model with COLMAP's numeric id, if known.
    pub fn from_id(id: i32) -> Option<Self> {
        usize::try_from(id)
            .ok()
            .and_then(|i| Self::ALL.get(i).copied())
    }

    /// COLMAP's model name (as in `cameras.txt`).
    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::Opencv => "OPENCV",
            CameraModel::OpencvFisheye => "OPENCV_FISHEYE",
            CameraModel::FullOpencv => "FULL_OPENCV",
            CameraModel::Fov => "FOV",
            CameraModel::SimpleRadialFisheye => "SIMPLE_RADIAL_FISHEYE",
            CameraModel::RadialFisheye => "RADIAL_FISHEYE",
            CameraModel::ThinPrismFisheye => "THIN_PRISM_FISHEYE",
            CameraModel::RadTanThinPrismFisheye => "RAD_TAN_THIN_PRISM_FISHEYE",
            CameraModel::SimpleDivision => "SIMPLE_DIVISION",
            CameraModel::Division => "DIVISION",
            CameraModel::SimpleFisheye => "SIMPLE_FISHEYE",
            CameraModel::Fisheye => "FISHEYE",
            CameraModel::Eucm => "EUCM",
            CameraModel::Equirectangular => "EQUIRECTANGULAR",
        }
    }

    /// The model with COLMAP's name (exact, upper case), if known.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|m| m.name() == name)
    }

    /// Number of intrinsic parameters COLMAP stores for the model.
    pub fn num_params(self) -> usize {
        match self {
            CameraModel::SimplePinhole => 3,
            CameraModel::Pinhole => 4,
            CameraModel::SimpleRadial => 4,
            CameraModel::Radial => 5,
            CameraModel::Opencv => 8,
            CameraModel::OpencvFisheye => 8,
            CameraModel::FullOpencv => 12,
            CameraModel::Fov => 5,
            CameraModel::SimpleRadialFisheye => 4,
            CameraModel::RadialFisheye => 5,
            CameraModel::ThinPrismFisheye => 12,
            CameraModel::RadTanThinPrismFisheye => 16,
            CameraModel::SimpleDivision => 4,
            CameraModel::Division => 5,
            CameraModel::SimpleFisheye => 3,
            CameraModel::Fisheye => 4,
            CameraModel::Eucm => 6,
            CameraModel::Equirectangular => 2,
        }
    }

    /// Whether the model has a single focal length `f` (parameters start `f, cx, cy`) rather
    /// than `fx, fy, cx, cy`. `EQUIRECTANGULAR` has no focal length and answers false.
    pub fn has_single_focal(self) -> bool {
        matches!(
            self,
            CameraModel::SimplePinhole
                | CameraModel::SimpleRadial
                | CameraModel::Radial
                | CameraModel::SimpleRadialFisheye
                | CameraModel::RadialFisheye
                | CameraModel::SimpleDivision
                | CameraModel::SimpleFisheye
        )
    }

    fn family(self) -> Family {
        match self {
            CameraModel::SimplePinhole
            | CameraModel::Pinhole
            | CameraModel::SimpleRadial
            | CameraModel::Radial
            | CameraModel::Opencv
            | CameraModel::FullOpencv => Family::Perspective,
            CameraModel::OpencvFisheye
            | CameraModel::SimpleRadialFisheye
            | CameraModel::RadialFisheye
            | CameraModel::ThinPrismFisheye
            | CameraModel::RadTanThinPrismFisheye
            | CameraModel::SimpleFisheye
            | CameraModel::Fisheye => Family::Fisheye,
            CameraModel::Fov => Family::Fov,
            CameraModel::SimpleDivision | CameraModel::Division => Family::Division,
            CameraModel::Eucm => Family::Eucm,
            CameraModel::Equirectangular => Family::Equirectangular,
        }
    }
}

impl std::fmt::Display for CameraModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How a model maps a ray to the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Family {
    /// Normalised plane + additive distortion.
    Perspective,
    /// Equidistant plane + additive distortion.
    Fisheye,
    Fov,
    Division,
    Eucm,
    Equirectangular,
}

/// Focal lengths and principal point (pixels) and the remaining model parameters.
struct Lens<'a> {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    extra: &'a [f64],
}

/// Splits `params` (already checked for length and finiteness) into focal lengths, principal
/// point and extra parameters. `None` for a zero focal length or a model without one.
fn lens(model: CameraModel, p: &[f64]) -> Option<Lens<'_>> {
    if model == CameraModel::Equirectangular {
        return None;
    }
    let l = if model.has_single_focal() {
        Lens {
            fx: p[0],
            fy: p[0],
            cx: p[1],
            cy: p[2],
            extra: &p[3..],
        }
    } else {
        Lens {
            fx: p[0],
            fy: p[1],
            cx: p[2],
            cy: p[3],
            extra: &p[4..],
        }
    };
    (l.fx != 0.0 && l.fy != 0.0).then_some(l)
}

fn params_ok(model: CameraModel, params: &[f64]) -> bool {
    params.len() == model.num_params() && params.iter().all(|v| v.is_finite())
}

fn finite_point(x: f64, y: f64) -> Option<Point2<f64>> {
    (x.is_finite() && y.is_finite()).then(|| Point2::new(x, y))
}

fn finite_ray(x: f64, y: f64) -> Option<Vector3<f64>> {
    (x.is_finite() && y.is_finite()).then(|| Vector3::new(x, y, 1.0))
}

/// Projects a point in the camera frame to pixels.
///
/// `params` in COLMAP order; their count must equal `model.num_params()` and all must be
/// finite. Returns `None` for a point at or behind the camera plane (`z <= 0`; every model but
/// `EQUIRECTANGULAR`, which projects any non-zero direction), when the model cannot project
/// the point (e.g. outside a division model's domain), or when the result is not finite.
pub fn project(model: CameraModel, params: &[f64], p_cam: &Vector3<f64>) -> Option<Point2<f64>> {
    if !params_ok(model, params) || !p_cam.iter().all(|c| c.is_finite()) {
        return None;
    }
    if model.family() == Family::Equirectangular {
        return project_equirectangular(params, p_cam);
    }
    if p_cam.z.is_nan() || p_cam.z <= 0.0 {
        return None;
    }
    let l = lens(model, params)?;
    let (u, v) = (p_cam.x / p_cam.z, p_cam.y / p_cam.z);
    let (xd, yd) = match model.family() {
        Family::Perspective => distort(model, l.extra, u, v),
        Family::Fisheye => {
            let (uu, vv) = fisheye_from_normal(u, v);
            distort(model, l.extra, uu, vv)
        }
        Family::Fov => {
            let s = fov_distortion_factor(l.extra[0], (u * u + v * v).sqrt());
            (u * s, v * s)
        }
        Family::Division => {
            // The ray (x, y, z) meets the lifted image point (xd, yd, 1 + k·|xd|²) for
            // xd = r·(x, y), r the smaller root of k·ρ²·r² − z·r + 1 = 0 (here z = 1).
            let k = l.extra[0];
            let rho2 = u * u + v * v;
            let disc = 1.0 - 4.0 * rho2 * k;
            if disc < 0.0 {
                return None;
            }
            let r = 2.0 / (1.0 + disc.sqrt());
            (r * u, r * v)
        }
        Family::Eucm => {
            let (alpha, beta) = (l.extra[0], l.extra[1]);
            let rho2 = beta * (u * u + v * v) + 1.0;
            if rho2 < 0.0 {
                return None;
            }
            let den = alpha * rho2.sqrt() + (1.0 - alpha);
            if den.is_nan() || den < f64::EPSILON {
                return None;
            }
            (u / den, v / den)
        }
        Family::Equirectangular => return None,
    };
    finite_point(l.fx * xd + l.cx, l.fy * yd + l.cy)
}

/// Unprojects a pixel to normalised image coordinates: a ray `(x, y, 1)` in the camera frame.
///
/// `params` as for [`project`]. Returns `None` when the pixel's ray does not point forward
/// (z > 0), when inverting the distortion does not converge or would need the folded branch of
/// the distortion, or when the parameters are invalid. For a pixel `px` with
/// `unproject(..) == Some(ray)`, `project(.., &ray)` gives back `px` to within a residual of
/// 1e-10 in normalised units (≤ 1e-7 px at a 1000 px focal length; typically ~1e-12 px).
pub fn unproject(model: CameraModel, params: &[f64], px: &Point2<f64>) -> Option<Vector3<f64>> {
    if !(params_ok(model, params) && px.x.is_finite() && px.y.is_finite()) {
        return None;
    }
    if model.family() == Family::Equirectangular {
        return unproject_equirectangular(params, px);
    }
    let l = lens(model, params)?;
    let (xd, yd) = ((px.x - l.cx) / l.fx, (px.y - l.cy) / l.fy);
    match model.family() {
        Family::Perspective => {
            let (u, v) = undistort(model, l.extra, xd, yd)?;
            finite_ray(u, v)
        }
        Family::Fisheye => {
            let (uu, vv) = undistort(model, l.extra, xd, yd)?;
            let (u, v) = normal_from_fisheye(uu, vv)?;
            finite_ray(u, v)
        }
        Family::Fov => {
            let s = fov_undistortion_factor(l.extra[0], (xd * xd + yd * yd).sqrt())?;
            finite_ray(xd * s, yd * s)
        }
        Family::Division => {
            let w = 1.0 + l.extra[0] * (xd * xd + yd * yd);
            if w.is_nan() || w < f64::EPSILON {
                return None;
            }
            finite_ray(xd / w, yd / w)
        }
        Family::Eucm => {
            let (alpha, beta) = (l.extra[0], l.extra[1]);
            let r2 = xd * xd + yd * yd;
            let gamma = 1.0 - alpha;
            let radicand = 1.0 - (alpha - gamma) * beta * r2;
            if radicand < 0.0 {
                return None;
            }
            let helper_den = alpha * radicand.sqrt() + gamma;
            if helper_den.is_nan() || helper_den < f64::EPSILON {
                return None;
            }
            let w = (1.0 - alpha * alpha * beta * r2) / helper_den;
            if w.is_nan() || w < f64::EPSILON {
                return None;
            }
            finite_ray(xd / w, yd / w)
        }
        Family::Equirectangular => None,
    }
}

/// Additive distortion of the normalised (perspective models) or equidistant (fisheye models)
/// plane: undistorted `(u, v)` to distorted coordinates. Models without distortion return the
/// input unchanged.
fn distort(model: CameraModel, e: &[f64], u: f64, v: f64) -> (f64, f64) {
    let u2 = u * u;
    let v2 = v * v;
    let uv = u * v;
    let r2 = u2 + v2;
    match model {
        CameraModel::SimpleRadial | CameraModel::SimpleRadialFisheye => {
            let s = 1.0 + e[0] * r2;
            (u * s, v * s)
        }
        CameraModel::Radial | CameraModel::RadialFisheye => {
            let s = 1.0 + r2 * (e[0] + e[1] * r2);
            (u * s, v * s)
        }
        CameraModel::Opencv => {
            let (k1, k2, p1, p2) = (e[0], e[1], e[2], e[3]);
            let s = 1.0 + r2 * (k1 + k2 * r2);
            (
                u * s + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2),
                v * s + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2),
            )
        }
        CameraModel::FullOpencv => {
            let (k1, k2, p1, p2, k3, k4, k5, k6) = (e[0], e[1], e[2], e[3], e[4], e[5], e[6], e[7]);
            let s =
                (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)));
            (
                u * s + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2),
                v * s + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2),
            )
        }
        CameraModel::OpencvFisheye => {
            // r2 = θ² on the equidistant plane.
            let s = 1.0 + r2 * (e[0] + r2 * (e[1] + r2 * (e[2] + r2 * e[3])));
            (u * s, v * s)
        }
        CameraModel::ThinPrismFisheye => {
            let (k1, k2, p1, p2, k3, k4, sx1, sy1) =
                (e[0], e[1], e[2], e[3], e[4], e[5], e[6], e[7]);
            let s = 1.0 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)));
            (
                u * s + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2) + sx1 * r2,
                v * s + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2) + sy1 * r2,
            )
        }
        CameraModel::RadTanThinPrismFisheye => {
            // Radial polynomial in θ² = r2 (six coefficients), then tangential and thin-prism
            // terms on the radially distorted point.
            let mut s = 1.0;
            let mut power = 1.0;
            for k in &e[0..6] {
                power *= r2;
                s += k * power;
            }
            let (p0, p1, s0, s1, s2, s3) = (e[6], e[7], e[8], e[9], e[10], e[11]);
            let (x, y) = (u * s, v * s);
            let (x2, y2, xy) = (x * x, y * y, x * y);
            let rr2 = x2 + y2;
            let rr4 = rr2 * rr2;
            (
                x + 2.0 * p1 * xy + p0 * (rr2 + 2.0 * x2) + s0 * rr2 + s1 * rr4,
                y + 2.0 * p0 * xy + p1 * (rr2 + 2.0 * y2) + s2 * rr2 + s3 * rr4,
            )
        }
        _ => (u, v),
    }
}

fn has_distortion(model: CameraModel) -> bool {
    !matches!(
        model,
        CameraModel::SimplePinhole
            | CameraModel::Pinhole
            | CameraModel::SimpleFisheye
            | CameraModel::Fisheye
    )
}

/// Inverts [`distort`]: finds `(u, v)` with `distort(u, v) = (xd, yd)` by Newton's method
/// started at the distorted point, with a central-difference Jacobian, a trust region on the
/// step, and backtracking when a step does not reduce the residual. `None` when it does not
/// converge within [`MAX_UNDISTORT_ITERATIONS`] or converges where the distortion folds over
/// (Jacobian determinant ≤ 0).
fn undistort(model: CameraModel, e: &[f64], xd: f64, yd: f64) -> Option<(f64, f64)> {
    if !has_distortion(model) {
        return Some((xd, yd));
    }
    let scale = 1.0_f64.max(xd.abs()).max(yd.abs());
    let tol = 1e-13 * scale;
    let accept = 1e-10 * scale;
    let residual = |x: f64, y: f64| {
        let (dx, dy) = distort(model, e, x, y);
        (dx - xd, dy - yd)
    };
    let norm = |(a, b): (f64, f64)| a.hypot(b);

    let (mut x, mut y) = (xd, yd);
    let mut f = residual(x, y);
    let mut f_norm = norm(f);
    for _ in 0..MAX_UNDISTORT_ITERATIONS {
        if !f_norm.is_finite() {
            return None;
        }
        let jac = jacobian(model, e, x, y);
        if f_norm <= tol {
            return (jac.det > 0.0).then_some((x, y));
        }
        if jac.det.is_nan() || jac.det.abs() <= 1e-300 {
            return None;
        }
        // Newton step: J · step = f.
        let mut sx = (jac.d * f.0 - jac.b * f.1) / jac.det;
        let mut sy = (-jac.c * f.0 + jac.a * f.1) / jac.det;
        let radius = 0.1_f64.max(0.1 * x.hypot(y));
        let step = sx.hypot(sy);
        if !step.is_finite() {
            return None;
        }
        if step > radius {
            sx *= radius / step;
            sy *= radius / step;
        }
        let mut improved = false;
        for _ in 0..30 {
            let (nx, ny) = (x - sx, y - sy);
            let nf = residual(nx, ny);
            let nf_norm = norm(nf);
            if nf_norm < f_norm {
                (x, y, f, f_norm) = (nx, ny, nf, nf_norm);
                improved = true;
                break;
            }
            sx *= 0.5;
            sy *= 0.5;
        }
        if !improved {
            // No step reduces the residual: we are at the floating-point floor.
            break;
        }
    }
    let jac = jacobian(model, e, x, y);
    (f_norm <= accept && jac.det > 0.0).then_some((x, y))
}

/// A 2×2 Jacobian `[[a, b], [c, d]]` with its determinant.
struct Jacobian {
    a: f64,
    b: f64,
    c: f64,
    d: f64,
    det: f64,
}

fn jacobian(model: CameraModel, e: &[f64], x: f64, y: f64) -> Jacobian {
    let hx = 1e-6 * x.abs().max(1e-3);
    let hy = 1e-6 * y.abs().max(1e-3);
    let (xp0, yp0) = distort(model, e, x + hx, y);
    let (xm0, ym0) = distort(model, e, x - hx, y);
    let (xp1, yp1) = distort(model, e, x, y + hy);
    let (xm1, ym1) = distort(model, e, x, y - hy);
    let a = (xp0 - xm0) / (2.0 * hx);
    let c = (yp0 - ym0) / (2.0 * hx);
    let b = (xp1 - xm1) / (2.0 * hy);
    let d = (yp1 - ym1) / (2.0 * hy);
    Jacobian {
        a,
        b,
        c,
        d,
        det: a * d - b * c,
    }
}

/// Normalised plane to equidistant plane: the radius becomes θ = atan(r).
fn fisheye_from_normal(u: f64, v: f64) -> (f64, f64) {
    let r = u.hypot(v);
    if r > f64::EPSILON {
        let s = r.atan() / r;
        (u * s, v * s)
    } else {
        (u, v)
    }
}

/// Equidistant plane to normalised plane; `None` for θ ≥ π/2 (no forward ray).
fn normal_from_fisheye(uu: f64, vv: f64) -> Option<(f64, f64)> {
    let theta = uu.hypot(vv);
    if theta.is_nan() || theta >= std::f64::consts::FRAC_PI_2 - 1e-9 {
        return None;
    }
    if theta > f64::EPSILON {
        let s = theta.tan() / theta;
        Some((uu * s, vv * s))
    } else {
        Some((uu, vv))
    }
}

/// FOV model (Devernay–Faugeras): distorted radius = atan(2·r·tan(ω/2)) / ω, as a factor on
/// the undistorted normalised point (limits for ω → 0 and r → 0 taken analytically).
fn fov_distortion_factor(omega: f64, r: f64) -> f64 {
    if omega.abs() < 1e-8 {
        return 1.0;
    }
    let t = 2.0 * (omega / 2.0).tan();
    if r < 1e-10 {
        return t / omega;
    }
    (r * t).atan() / (r * omega)
}

/// Inverse of [`fov_distortion_factor`]: undistorted radius = tan(r_d·ω) / (2·tan(ω/2)).
/// `None` when r_d·|ω| reaches π/2 (the ray would not point forward).
fn fov_undistortion_factor(omega: f64, rd: f64) -> Option<f64> {
    if omega.abs() < 1e-8 {
        return Some(1.0);
    }
    let t = 2.0 * (omega / 2.0).tan();
    if t.is_nan() || t == 0.0 {
        return None;
    }
    if rd < 1e-10 {
        return Some(omega / t);
    }
    if (rd * omega).is_nan() || (rd * omega).abs() >= std::f64::consts::FRAC_PI_2 {
        return None;
    }
    let s = (rd * omega).tan() / (rd * t);
    (s > 0.0).then_some(s)
}

fn project_equirectangular(params: &[f64], p: &Vector3<f64>) -> Option<Point2<f64>> {
    let (w, h) = (params[0], params[1]);
    let horizontal = p.x.hypot(p.z);
    if horizontal + p.y.abs() < f64::EPSILON {
        return None;
    }
    let theta = p.x.atan2(p.z);
    let phi = (-p.y).atan2(horizontal);
    finite_point(
        (theta / std::f64::consts::TAU + 0.5) * w,
        (0.5 - phi / std::f64::consts::PI) * h,
    )
}

fn unproject_equirectangular(params: &[f64], px: &Point2<f64>) -> Option<Vector3<f64>> {
    let (w, h) = (params[0], params[1]);
    if w == 0.0 || h == 0.0 {
        return None;
    }
    let theta = std::f64::consts::TAU * (px.x / w - 0.5);
    let phi = std::f64::consts::PI * (0.5 - px.y / h);
    let rx = phi.cos() * theta.sin();
    let ry = -phi.sin();
    let rz = phi.cos() * theta.cos();
    if rz.is_nan() || rz <= f64::EPSILON {
        return None;
    }
    finite_ray(rx / rz, ry / rz)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const W: f64 = 1280.0;
    const H: f64 = 960.0;

    /// Realistic parameters for every model, for a 1280×960 image, chosen so that the whole
    /// image lies inside the invertible part of the distortion.
    fn realistic(model: CameraModel) -> Vec<f64> {
        let (f, cx, cy) = (1000.0, 641.3, 478.9);
        // Fisheye models: a focal length that puts the image corners ~75° off axis.
        let ff = 620.0;
        match model {
            CameraModel::SimplePinhole => vec![f, cx, cy],
            CameraModel::Pinhole => vec![f, 1003.5, cx, cy],
            CameraModel::SimpleRadial => vec![f, cx, cy, -0.08],
            CameraModel::Radial => vec![f, cx, cy, -0.11, 0.025],
            CameraModel::Opencv => vec![f, 998.0, cx, cy, -0.21, 0.05, 0.0012, -0.0007],
            CameraModel::OpencvFisheye => vec![ff, 618.0, cx, cy, 0.03, -0.01, 0.002, -0.0005],
            CameraModel::FullOpencv => vec![
                f, 1002.0, cx, cy, -0.25, 0.08, 0.001, -0.0009, -0.01, 0.02, 0.004, 0.0008,
            ],
            CameraModel::Fov => vec![ff, 622.0, cx, cy, 0.9],
            CameraModel::SimpleRadialFisheye => vec![ff, cx, cy, 0.02],
            CameraModel::RadialFisheye => vec![ff, cx, cy, 0.03, -0.008],
            CameraModel::ThinPrismFisheye => vec![
                ff, 621.0, cx, cy, 0.03, -0.01, 0.0011, -0.0006, 0.002, -0.0004, 0.0009, -0.0007,
            ],
            CameraModel::RadTanThinPrismFisheye => vec![
                ff, 619.0, cx, cy, 0.03, -0.01, 0.002, -0.0004, 0.0001, -0.00002, 0.0008, -0.0006,
                0.0005, -0.0002, -0.0004, 0.0001,
            ],
            CameraModel::SimpleDivision => vec![f, cx, cy, -0.12],
            CameraModel::Division => vec![f, 1001.0, cx, cy, 0.09],
            CameraModel::SimpleFisheye => vec![ff, cx, cy],
            CameraModel::Fisheye => vec![ff, 617.0, cx, cy],
            CameraModel::Eucm => vec![ff, 623.0, cx, cy, 0.6, 1.1],
            CameraModel::Equirectangular => vec![W, H],
        }
    }

    /// Pixels on a grid across the image, corners and borders included (for the
    /// equirectangular model: its forward-facing half).
    fn pixel_grid(model: CameraModel) -> Vec<Point2<f64>> {
        let (x0, x1, y0, y1) = if model == CameraModel::Equirectangular {
            (0.26 * W, 0.74 * W, 0.02 * H, 0.98 * H)
        } else {
            (0.0, W, 0.0, H)
        };
        let mut out = Vec::new();
        for i in 0..=16 {
            for j in 0..=12 {
                out.push(Point2::new(
                    x0 + (x1 - x0) * f64::from(i) / 16.0,
                    y0 + (y1 - y0) * f64::from(j) / 12.0,
                ));
            }
        }
        out
    }

    #[test]
    fn ids_names_and_counts_match_colmap() {
        for (i, m) in CameraModel::ALL.iter().enumerate() {
            assert_eq!(m.id(), i as i32);
            assert_eq!(CameraModel::from_id(i as i32), Some(*m));
            assert_eq!(CameraModel::from_name(m.name()), Some(*m));
            assert_eq!(realistic(*m).len(), m.num_params(), "{m}");
        }
        assert_eq!(CameraModel::from_id(-1), None);
        assert_eq!(CameraModel::from_id(18), None);
        assert_eq!(CameraModel::from_name("pinhole"), None);
        let counts: Vec<usize> = CameraModel::ALL.iter().map(|m| m.num_params()).collect();
        assert_eq!(
            counts,
            [3, 4, 4, 5, 8, 8, 12, 5, 4, 5, 12, 16, 4, 5, 3, 4, 6, 2]
        );
        assert_eq!(CameraModel::RadTanThinPrismFisheye.id(), 11);
        assert_eq!(CameraModel::Division.id(), 13);
    }

    #[test]
    fn unproject_then_project_returns_the_pixel_for_every_model() {
        for model in CameraModel::ALL {
            let params = realistic(model);
            for px in pixel_grid(model) {
                let ray = unproject(model, &params, &px)
                    .unwrap_or_else(|| panic!("{model}: no ray for pixel {px}"));
                assert_eq!(ray.z, 1.0);
                let back = project(model, &params, &ray)
                    .unwrap_or_else(|| panic!("{model}: ray {ray} of {px} does not project"));
                let err = (back - px).norm();
                assert!(
                    err < 1e-6,
                    "{model}: pixel {px} came back as {back} (error {err} px)"
                );
            }
        }
    }

    #[test]
    fn project_then_unproject_returns_the_ray_for_every_model() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for model in CameraModel::ALL {
            let params = realistic(model);
            // Directions up to an angle that stays inside the image (and inside the invertible
            // part of the distortion): narrower for the f = 1000 models than for the wide ones.
            let narrow = lens(model, &params).is_some_and(|l| l.fx > 900.0);
            let max_angle: f64 = if narrow { 0.55 } else { 1.1 };
            for _ in 0..200 {
                let theta = rng.random_range(0.0..max_angle);
                let phi = rng.random_range(0.0..std::f64::consts::TAU);
                let z = rng.random_range(0.2..3.0);
                let p = z * Vector3::new(theta.tan() * phi.cos(), theta.tan() * phi.sin(), 1.0);
                let px = project(model, &params, &p)
                    .unwrap_or_else(|| panic!("{model}: {p} does not project"));
                let ray = unproject(model, &params, &px)
                    .unwrap_or_else(|| panic!("{model}: pixel {px} of {p} does not unproject"));
                let expect = p / p.z;
                let err = (ray - expect).norm() / expect.norm();
                assert!(
                    err < 1e-9,
                    "{model}: {p} -> {px} -> {ray}, relative error {err}"
                );
            }
        }
    }

    #[test]
    fn distortion_models_really_distort() {
        // Guards against a model silently degenerating to pinhole.
        let p = Vector3::new(0.25, -0.2, 1.0);
        for model in CameraModel::ALL {
            let params = realistic(model);
            let Some(l) = lens(model, &params) else {
                continue;
            };
            let px = project(model, &params, &p).expect("projects");
            let pinhole = Point2::new(l.fx * 0.25 + l.cx, -l.fy * 0.2 + l.cy);
            let undistorted = matches!(model, CameraModel::SimplePinhole | CameraModel::Pinhole);
            assert_eq!((px - pinhole).norm() < 1e-9, undistorted, "{model}");
        }
    }

    #[test]
    fn known_values() {
        // SIMPLE_RADIAL: x_d = u·(1 + k·r²).
        let px = project(
            CameraModel::SimpleRadial,
            &[100.0, 50.0, 40.0, 0.1],
            &Vector3::new(1.0, 0.0, 2.0),
        )
        .expect("projects");
        assert!((px.x - (50.0 + 100.0 * 0.5 * (1.0 + 0.1 * 0.25))).abs() < 1e-12);
        assert!((px.y - 40.0).abs() < 1e-12);
        // Equidistant fisheye: radius f·θ.
        let px = project(
            CameraModel::SimpleFisheye,
            &[100.0, 0.0, 0.0],
            &Vector3::new(1.0, 0.0, 1.0),
        )
        .expect("projects");
        assert!((px.x - 100.0 * std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        // Equirectangular: the optical axis is the image centre.
        let px = project(
            CameraModel::Equirectangular,
            &[200.0, 100.0],
            &Vector3::new(0.0, 0.0, 5.0),
        )
        .expect("projects");
        assert!((px - Point2::new(100.0, 50.0)).norm() < 1e-12);
    }

    #[test]
    fn refuses_bad_input() {
        let m = CameraModel::Opencv;
        let p = realistic(m);
        assert!(project(m, &p[..7], &Vector3::new(0.0, 0.0, 1.0)).is_none());
        assert!(unproject(m, &p[..7], &Point2::new(1.0, 1.0)).is_none());
        assert!(project(m, &p, &Vector3::new(0.1, 0.0, 0.0)).is_none());
        assert!(project(m, &p, &Vector3::new(0.1, 0.0, -1.0)).is_none());
        assert!(project(m, &p, &Vector3::new(f64::NAN, 0.0, 1.0)).is_none());
        assert!(project(m, &p, &Vector3::new(0.0, 0.0, f64::NAN)).is_none());
        assert!(unproject(m, &p, &Point2::new(f64::INFINITY, 1.0)).is_none());
        let mut nan = p.clone();
        nan[5] = f64::NAN;
        assert!(unproject(m, &nan, &Point2::new(1.0, 1.0)).is_none());
        let mut zero_f = p.clone();
        zero_f[0] = 0.0;
        assert!(unproject(m, &zero_f, &Point2::new(1.0, 1.0)).is_none());
        // Fisheye: a pixel more than 90° off axis has no forward ray.
        assert!(unproject(
            CameraModel::SimpleFisheye,
            &[100.0, 0.0, 0.0],
            &Point2::new(160.0, 0.0)
        )
        .is_none());
        // Equirectangular: the back half of the panorama has no forward ray.
        assert!(unproject(
            CameraModel::Equirectangular,
            &[200.0, 100.0],
            &Point2::new(1.0, 50.0)
        )
        .is_none());
    }

    #[test]
    fn beyond_the_fold_of_barrel_distortion_gives_none_not_garbage() {
        // x_d = u·(1 − 0.5·u²) peaks at u = √(2/3) with x_d ≈ 0.544; no undistorted point maps
        // further out, and the inner branch must be the one returned inside.
        let params = [1.0, 0.0, 0.0, -0.5];
        assert!(unproject(CameraModel::SimpleRadial, &params, &Point2::new(0.6, 0.0)).is_none());
        let ray = unproject(CameraModel::SimpleRadial, &params, &Point2::new(0.5, 0.0))
            .expect("inside the fold");
        assert!(
            ray.x < (2.0_f64 / 3.0).sqrt(),
            "took the outer branch: {ray}"
        );
        let back = project(CameraModel::SimpleRadial, &params, &ray).expect("projects");
        assert!((back.x - 0.5).abs() < 1e-12);
    }
}
