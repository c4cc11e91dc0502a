//! Closed-form weighted least-squares similarity / rigid alignment (Umeyama's method).
//!
//! Given paired points `source[i] ↔ target[i]` and non-negative weights `w[i]`, finds the
//! `target_from_source` transform minimising `Σ w[i]·|s·R·source[i] + t − target[i]|²`
//! (with `s = 1` in [`Mode::Se3`]). The solution comes from the SVD of the weighted
//! cross-covariance, with a determinant correction so that `R` is a proper rotation.

use nalgebra::{Matrix3, Point3, Vector3};

use crate::geometry::transform::{Mode, Sim3};

/// Ratio below which the second singular value of the cross-covariance is treated as zero
/// (the points are collinear and the rotation about their line is undetermined).
const RANK_TOLERANCE: f64 = 1e-10;

/// Weighted Umeyama alignment: the `target_from_source` transform that best maps `source[i]` onto
/// `target[i]` in the weighted least-squares sense.
///
/// * `source`, `target`: paired points (same length), in their own frames; the result maps the
///   source frame into the target frame and the translation is in target units.
/// * `weights`: optional non-negative finite weights, one per pair (`None` = all 1). Pairs with
///   weight 0 are ignored.
/// * `mode`: [`Mode::Se3`] fixes the scale to 1; [`Mode::Sim3`] estimates it.
///
/// Returns `None` for degenerate or invalid input: mismatched lengths, fewer than 3 pairs with
/// positive weight, negative or non-finite weights, non-finite points, coincident or collinear
/// (weighted) source or target points, or a non-positive estimated scale.
pub fn umeyama(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    weights: Option<&[f64]>,
    mode: Mode,
) -> Option<Sim3> {
    let n = source.len();
    if n != target.len() || n < 3 {
        return None;
    }
    if let Some(w) = weights {
        if w.len() != n || w.iter().any(|&w| !w.is_finite() || w < 0.0) {
            return None;
        }
        if w.iter().filter(|&&w| w > 0.0).count() < 3 {
            return None;
        }
    }
    let weight = |i: usize| weights.map_or(1.0, |w| w[i]);

    // Weighted centroids.
    let mut total = 0.0;
    let mut sum_s = Vector3::zeros();
    let mut sum_t = Vector3::zeros();
    for i in 0..n {
        let w = weight(i);
        total += w;
        sum_s += w * source[i].coords;
        sum_t += w * target[i].coords;
    }
    if !(total > 0.0 && total.is_finite()) {
        return None;
    }
    let mu_s = sum_s / total;
    let mu_t = sum_t / total;

    // Weighted cross-covariance and source variance, about the centroids.
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    let mut var_t = 0.0;
    for i in 0..n {
        let w = weight(i);
        if w == 0.0 {
            continue;
        }
        let ds = source[i].coords - mu_s;
        let dt = target[i].coords - mu_t;
        cov += (w * dt) * ds.transpose();
        var_s += w * ds.norm_squared();
        var_t += w * dt.norm_squared();
    }
    cov /= total;
    var_s /= total;
    var_t /= total;
    if !cov.iter().all(|v| v.is_finite()) || !var_s.is_finite() || !var_t.is_finite() {
        return None;
    }
    // Coincident points: no spread to align (relative to the coordinates' magnitude).
    let tiny = |var: f64, mu: &Vector3<f64>| var <= 1e-24 * (1.0 + mu.norm_squared());
    if tiny(var_s, &mu_s) || tiny(var_t, &mu_t) {
        return None;
    }

    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let sv = svd.singular_values; // descending
                                  // `cov` is finite, so are its singular values.
    if sv[0] <= 0.0 || sv[1] <= RANK_TOLERANCE * sv[0] {
        return None;
    }
    let mut d = Vector3::new(1.0, 1.0, 1.0);
    if (u.determinant() * v_t.determinant()) < 0.0 {
        d[2] = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&d) * v_t;
    let rotation = nalgebra::Rotation3::from_matrix_unchecked(r);

    let scale = match mode {
        Mode::Se3 => 1.0,
        Mode::Sim3 => sv.dot(&d) / var_s,
    };
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let translation = mu_t - scale * (rotation * mu_s);
    let out = Sim3::new(scale, rotation, translation);
    out.is_valid().then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_points(rng: &mut ChaCha8Rng, n: usize) -> Vec<Point3<f64>> {
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                )
            })
            .collect()
    }

    fn random_sim3(rng: &mut ChaCha8Rng, scale: f64) -> Sim3 {
        Sim3::new(
            scale,
            Rotation3::from_euler_angles(
                rng.random_range(-3.1..3.1),
                rng.random_range(-1.5..1.5),
                rng.random_range(-3.1..3.1),
            ),
            Vector3::new(
                rng.random_range(-10.0..10.0),
                rng.random_range(-10.0..10.0),
                rng.random_range(-10.0..10.0),
            ),
        )
    }

    fn assert_close(a: &Sim3, b: &Sim3, tol: f64) {
        assert!(
            (a.scale - b.scale).abs() < tol,
            "scale {} vs {}",
            a.scale,
            b.scale
        );
        assert!((a.rotation.matrix() - b.rotation.matrix()).abs().max() < tol);
        assert!((a.translation - b.translation).abs().max() < tol);
    }

    #[test]
    fn recovers_sim3_and_se3_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for trial in 0..20 {
            let src = random_points(&mut rng, 3 + trial * 5);
            let scale = rng.random_range(0.2..5.0);
            let gt = random_sim3(&mut rng, scale);
            let tgt: Vec<_> = src.iter().map(|p| gt.apply(p)).collect();
            let est = umeyama(&src, &tgt, None, Mode::Sim3).expect("non-degenerate");
            assert_close(&est, &gt, 1e-9);

            let rigid = Sim3 { scale: 1.0, ..gt };
            let tgt: Vec<_> = src.iter().map(|p| rigid.apply(p)).collect();
            let est = umeyama(&src, &tgt, None, Mode::Se3).expect("non-degenerate");
            assert_close(&est, &rigid, 1e-9);
        }
    }

    #[test]
    fn weights_ignore_zero_weighted_outliers() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let src = random_points(&mut rng, 40);
        let gt = random_sim3(&mut rng, 1.7);
        let mut tgt: Vec<_> = src.iter().map(|p| gt.apply(p)).collect();
        let mut w = vec![1.0; src.len()];
        for i in 0..10 {
            tgt[i] += Vector3::new(5.0, -3.0, 1.0);
            w[i] = 0.0;
        }
        let est = umeyama(&src, &tgt, Some(&w), Mode::Sim3).expect("non-degenerate");
        assert_close(&est, &gt, 1e-9);
        // Without the weights the outliers do corrupt the estimate.
        let bad = umeyama(&src, &tgt, None, Mode::Sim3).expect("non-degenerate");
        assert!((bad.translation - gt.translation).norm() > 0.1);
    }

    /// Each bad weight is refused on its own (a wrong count, negative, NaN, infinite); three
    /// positive weights are enough, two are not.
    #[test]
    fn weights_are_checked_one_by_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let s = random_points(&mut rng, 6);
        let truth = random_sim3(&mut rng, 1.3);
        let t: Vec<Point3<f64>> = s.iter().map(|p| truth.apply(p)).collect();
        assert!(umeyama(&s, &t, Some(&[1.0; 5]), Mode::Sim3).is_none());
        assert!(umeyama(&s, &t, Some(&[1.0; 7]), Mode::Sim3).is_none());
        for bad in [-1e-3, f64::NAN, f64::INFINITY] {
            let mut w = vec![1.0; 6];
            w[2] = bad;
            assert!(
                umeyama(&s, &t, Some(&w), Mode::Sim3).is_none(),
                "weight {bad}"
            );
        }
        let three = [1.0, 0.0, 2.0, 0.0, 0.5, 0.0];
        let m = umeyama(&s, &t, Some(&three), Mode::Sim3).expect("three positive weights");
        assert_close(&m, &truth, 1e-9);
        let two = [1.0, 0.0, 2.0, 0.0, 0.0, 0.0];
        assert!(umeyama(&s, &t, Some(&two), Mode::Sim3).is_none());
    }

    /// A mirrored target has no rotation onto it; the answer is still a rotation (determinant
    /// +1), the best proper one, not the reflection the SVD alone would give.
    #[test]
    fn a_mirrored_target_gives_a_proper_rotation() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let s = random_points(&mut rng, 50);
        let t: Vec<Point3<f64>> = s.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
        for mode in [Mode::Se3, Mode::Sim3] {
            let m = umeyama(&s, &t, None, mode).expect("an estimate");
            let det = m.rotation.matrix().determinant();
            assert!((det - 1.0).abs() < 1e-9, "{mode:?}: determinant {det}");
        }
    }

    #[test]
    fn degenerate_inputs_give_none() {
        let p = |x: f64, y: f64, z: f64| Point3::new(x, y, z);
        let line = [
            p(0.0, 0.0, 0.0),
            p(1.0, 0.0, 0.0),
            p(2.0, 0.0, 0.0),
            p(3.0, 0.0, 0.0),
        ];
        assert!(umeyama(&line, &line, None, Mode::Sim3).is_none());
        let same = [p(1.0, 1.0, 1.0); 5];
        assert!(umeyama(&same, &same, None, Mode::Se3).is_none());
        let tri = [p(0.0, 0.0, 0.0), p(1.0, 0.0, 0.0), p(0.0, 1.0, 0.0)];
        assert!(umeyama(&tri[..2], &tri[..2], None, Mode::Se3).is_none());
        assert!(umeyama(&tri, &tri[..2], None, Mode::Se3).is_none());
        assert!(umeyama(&tri, &tri, Some(&[1.0, -1.0, 1.0]), Mode::Se3).is_none());
        assert!(umeyama(&tri, &tri, Some(&[1.0, f64::NAN, 1.0]), Mode::Se3).is_none());
        assert!(umeyama(&tri, &tri, Some(&[1.0, 0.0, 1.0]), Mode::Se3).is_none());
        let nan = [p(0.0, 0.0, 0.0), p(1.0, f64::NAN, 0.0), p(0.0, 1.0, 0.0)];
        assert!(umeyama(&nan, &tri, None, Mode::Sim3).is_none());
        // Three non-collinear points are enough (planar is fine).
        let est = umeyama(&tri, &tri, None, Mode::Sim3).expect("planar triangle is fine");
        assert_close(&est, &Sim3::identity(), 1e-12);
    }
}
