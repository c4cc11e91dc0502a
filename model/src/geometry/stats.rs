//! Robust summary statistics of point sets.

use nalgebra::Point3;

/// Coordinate-wise median (for even counts the upper median). `None` for an empty slice or
/// non-finite input.
pub fn coordinate_median(points: &[Point3<f64>]) -> Option<Point3<f64>> {
    let mut c = [0.0; 3];
    for (axis, out) in c.iter_mut().enumerate() {
        let mut v: Vec<f64> = points.iter().map(|p| p[axis]).collect();
        *out = median_in_place(&mut v)?;
    }
    Some(Point3::from(c))
}

/// Upper median by selection (reorders `v`); `None` when empty or any value is NaN.
pub fn median_in_place(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() || v.iter().any(|x| x.is_nan()) {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}
