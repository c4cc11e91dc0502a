//! The integer index inputs of the network graphs (CONTRACT.md §2), computed in Rust.
//!
//! Every distance is Euclidean in one cloud's *normalised* frame (normalised units), computed in
//! f64 from the f32 coordinates the graphs see; ties are broken by the lower index. Searches are
//! brute force (O(n²) for n points), which is exact, tie-deterministic and fast enough for the
//! network's cloud sizes (`preprocessing.points_per_cloud`, a few thousand points).

use rayon::prelude::*;

use super::NetworkError;

/// The sizes of §2, taken from the manifest's `preprocessing`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndexSizes {
    /// Nearest other points per point (16).
    pub point_neighbours: usize,
    /// Points per superpoint: m = max(1, n / this) (16).
    pub points_per_superpoint: usize,
    /// Nearest other superpoints per superpoint (16).
    pub superpoint_neighbours: usize,
    /// Points per patch (64).
    pub patch_points: usize,
    /// Superpoints each point interpolates from (3).
    pub upsample_neighbours: usize,
    /// Superpoint candidates lie within this distance of the origin (normalised units; 5.0).
    pub superpoint_radius: f32,
}

impl Default for IndexSizes {
    fn default() -> Self {
        Self {
            point_neighbours: 16,
            points_per_superpoint: 16,
            superpoint_neighbours: 16,
            patch_points: 64,
            upsample_neighbours: 3,
            superpoint_radius: 5.0,
        }
    }
}

/// A row-major int64 matrix (rows × cols) as the graphs take it.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct IndexMatrix {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<i64>,
}

impl IndexMatrix {
    fn from_rows(rows: Vec<Vec<usize>>, cols: usize) -> Self {
        let n = rows.len();
        let data = rows.into_iter().flatten().map(|i| i as i64).collect();
        Self {
            rows: n,
            cols,
            data,
        }
    }

    /// Row `r` (empty when out of range).
    pub fn row(&self, r: usize) -> &[i64] {
        self.data
            .get(r * self.cols..(r + 1) * self.cols)
            .unwrap_or(&[])
    }
}

/// All §2 index inputs of one cloud. Values index the cloud's own points (`knn`, `superpoints`,
/// `patches`) or its superpoints (`superpoint_knn`, `upsample`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CloudIndices {
    /// (n, K), K = min(16, n − 1): nearest other points, nearest first.
    pub knn: IndexMatrix,
    /// (m,): point indices of the superpoints, in farthest-point pick order.
    pub superpoints: Vec<i64>,
    /// (m, Ks), Ks = min(16, m − 1), `[[0]]` for m = 1: nearest other superpoints.
    pub superpoint_knn: IndexMatrix,
    /// (m, P), P = min(64, n): the superpoint's own point first, then its nearest points.
    pub patches: IndexMatrix,
    /// (n, U), U = min(3, m): nearest superpoints of each point.
    pub upsample: IndexMatrix,
}

fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    let dx = f64::from(a[0]) - f64::from(b[0]);
    let dy = f64::from(a[1]) - f64::from(b[1]);
    let dz = f64::from(a[2]) - f64::from(b[2]);
    dx * dx + dy * dy + dz * dz
}

/// The `k` nearest of `points` to `q` (indices), nearest first, lower index first among equal
/// distances (distances ordered by `f64::total_cmp`). `k` is clipped to `points.len()`.
///
/// One pass keeping the best `k` sorted: points arrive in index order, so a point whose
/// distance equals the current k-th best never displaces it (its index is higher), and the
/// result is exactly the first `k` of all points sorted by (distance, index).
fn nearest_one(q: &[f32; 3], points: &[[f32; 3]], k: usize) -> Vec<usize> {
    let k = k.min(points.len());
    if k == 0 {
        return Vec::new();
    }
    let mut best: Vec<(f64, usize)> = Vec::with_capacity(k + 1);
    for (i, p) in points.iter().enumerate() {
        let d = dist2(q, p);
        if best.len() == k && d.total_cmp(&best[k - 1].0).is_ge() {
            continue;
        }
        // Equal distances already kept have lower indices: insert after them.
        let at = best.partition_point(|b| b.0.total_cmp(&d).is_le());
        best.insert(at, (d, i));
        best.truncate(k);
    }
    best.into_iter().map(|(_, i)| i).collect()
}

/// (len(query), k) nearest `points` of each query, nearest first.
pub fn nearest(query: &[[f32; 3]], points: &[[f32; 3]], k: usize) -> Vec<Vec<usize>> {
    query
        .par_iter()
        .map(|q| nearest_one(q, points, k))
        .collect()
}

/// Removes `own` from a (k+1)-long neighbour list by index; drops the last entry when `own` is
/// not in it (more than k points at distance 0 with lower indices).
fn without_own(mut row: Vec<usize>, own: usize) -> Vec<usize> {
    match row.iter().position(|&i| i == own) {
        Some(at) => {
            row.remove(at);
        }
        None => {
            row.pop();
        }
    }
    row
}

/// (n, k) nearest *other* points of each point (self removed by index, duplicates stay).
pub fn nearest_others(points: &[[f32; 3]], k: usize) -> Vec<Vec<usize>> {
    let rows = nearest(points, points, k + 1);
    rows.into_iter()
        .enumerate()
        .map(|(i, row)| without_own(row, i))
        .collect()
}

/// Farthest point sampling of `m` superpoints (CONTRACT.md §2): candidates are the points with
/// |x| ≤ `radius` (all points when fewer than `m` are); start at the candidate nearest the
/// origin, then repeatedly take the candidate farthest from the chosen set, lowest index among
/// equals. Squared distances in f32, as the reference implementation computes them.
pub fn farthest_point_sampling(
    points: &[[f32; 3]],
    m: usize,
    radius: f32,
) -> Result<Vec<usize>, NetworkError> {
    if m == 0 || m > points.len() {
        return Err(NetworkError::Input(format!(
            "cannot pick {m} superpoints of {} points",
            points.len()
        )));
    }
    let norm2 = |p: &[f32; 3]| p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
    let r2 = radius * radius;
    let mut candidates: Vec<usize> = (0..points.len())
        .filter(|&i| norm2(&points[i]) <= r2)
        .collect();
    if candidates.len() < m {
        candidates = (0..points.len()).collect();
    }
    let first_max = |v: &[f32]| {
        let mut best = 0;
        for (i, x) in v.iter().enumerate() {
            if *x > v[best] {
                best = i;
            }
        }
        best
    };
    let radii: Vec<f32> = candidates.iter().map(|&i| norm2(&points[i])).collect();
    let mut start = 0;
    for (i, r) in radii.iter().enumerate() {
        if *r < radii[start] {
            start = i;
        }
    }
    let gap_to = |c: usize| {
        let o = points[candidates[c]];
        move |&i: &usize| {
            let p = points[i];
            let (dx, dy, dz) = (p[0] - o[0], p[1] - o[1], p[2] - o[2]);
            dx * dx + dy * dy + dz * dz
        }
    };
    let mut chosen = vec![start];
    let mut gap: Vec<f32> = candidates.iter().map(gap_to(start)).collect();
    while chosen.len() < m {
        let next = first_max(&gap);
        chosen.push(next);
        let f = gap_to(next);
        for (g, i) in gap.iter_mut().zip(&candidates) {
            let d = f(i);
            if d < *g {
                *g = d;
            }
        }
    }
    Ok(chosen.into_iter().map(|c| candidates[c]).collect())
}

/// All index inputs of a cloud from its normalised points (n ≥ 2 points).
pub fn cloud_indices(
    points: &[[f32; 3]],
    sizes: &IndexSizes,
) -> Result<CloudIndices, NetworkError> {
    let n = points.len();
    if n < 2 {
        return Err(NetworkError::Input(format!(
            "the network needs at least 2 points per cloud, got {n}"
        )));
    }
    if let Some(i) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(NetworkError::Input(format!("point {i} is not finite")));
    }
    if sizes.point_neighbours == 0
        || sizes.points_per_superpoint == 0
        || sizes.patch_points == 0
        || sizes.upsample_neighbours == 0
    {
        return Err(NetworkError::Input(
            "an index size of 0 in the manifest".into(),
        ));
    }
    let k = sizes.point_neighbours.min(n - 1);
    let knn = IndexMatrix::from_rows(nearest_others(points, k), k);
    let m = (n / sizes.points_per_superpoint).max(1);
    let sp = farthest_point_sampling(points, m, sizes.superpoint_radius)?;
    let sp_points: Vec<[f32; 3]> = sp.iter().map(|&i| points[i]).collect();
    let superpoint_knn = if m > 1 {
        let ks = sizes.superpoint_neighbours.max(1).min(m - 1);
        IndexMatrix::from_rows(nearest_others(&sp_points, ks), ks)
    } else {
        IndexMatrix {
            rows: 1,
            cols: 1,
            data: vec![0],
        }
    };
    let p = sizes.patch_points.min(n);
    let patch_rows = nearest(&sp_points, points, p)
        .into_iter()
        .zip(&sp)
        .map(|(row, &own)| {
            let mut out = vec![own];
            out.extend(without_own(row, own));
            out
        })
        .collect();
    let patches = IndexMatrix::from_rows(patch_rows, p);
    let u = sizes.upsample_neighbours.min(m);
    let upsample = IndexMatrix::from_rows(nearest(points, &sp_points, u), u);
    Ok(CloudIndices {
        knn,
        superpoints: sp.into_iter().map(|i| i as i64).collect(),
        superpoint_knn,
        patches,
        upsample,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize) -> Vec<[f32; 3]> {
        (0..n).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect()
    }

    #[test]
    fn knn_excludes_self_and_breaks_ties_by_index() {
        let pts = line(5);
        let knn = nearest_others(&pts, 2);
        assert_eq!(knn[0], vec![1, 2]);
        // Point 2 has 1 and 3 at equal distance: the lower index first.
        assert_eq!(knn[2], vec![1, 3]);
    }

    #[test]
    fn duplicate_stays_self_removed_by_index() {
        let pts = vec![[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let knn = nearest_others(&pts, 1);
        assert_eq!(knn[1], vec![0]);
        assert_eq!(knn[0], vec![1]);
    }

    #[test]
    fn fps_starts_nearest_origin_and_skips_far_points() {
        let mut pts = line(40);
        pts.push([100.0, 0.0, 0.0]);
        let idx = cloud_indices(&pts, &IndexSizes::default()).expect("indices");
        // n = 41 → m = 2; start at point 0 (the origin), then the farthest candidate (39), not 40.
        assert_eq!(idx.superpoints, vec![0, 39]);
        assert_eq!(idx.patches.row(1)[0], 39);
        assert_eq!(idx.superpoint_knn.data, vec![1, 0]);
        assert_eq!(idx.upsample.cols, 2);
        assert_eq!(idx.knn.cols, 16);
    }

    #[test]
    fn one_pass_knn_equals_the_full_sort() {
        // A cloud with exact duplicates and ties on a grid, queried at points and between them.
        let mut pts: Vec<[f32; 3]> = Vec::new();
        for i in 0..300u32 {
            let f = i as f32;
            pts.push([
                (f % 7.0) * 0.5,
                ((f / 7.0).floor() % 5.0) * 0.5,
                (f * 0.37).sin(),
            ]);
        }
        pts.extend_from_within(..40);
        let full = |q: &[f32; 3], k: usize| -> Vec<usize> {
            let mut all: Vec<(f64, usize)> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (dist2(q, p), i))
                .collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            all.into_iter().take(k).map(|(_, i)| i).collect()
        };
        for (j, q) in pts.iter().enumerate().step_by(7) {
            let between = [q[0] + 0.25, q[1], q[2]];
            for k in [1, 3, 17, 64, 400] {
                assert_eq!(nearest_one(q, &pts, k), full(q, k), "query {j}, k {k}");
                assert_eq!(nearest_one(&between, &pts, k), full(&between, k));
            }
        }
        assert!(nearest_one(&[0.0; 3], &pts, 0).is_empty());
        assert!(nearest_one(&[0.0; 3], &[], 3).is_empty());
    }

    #[test]
    fn bad_clouds_are_errors() {
        assert!(cloud_indices(&[[0.0; 3]], &IndexSizes::default()).is_err());
        assert!(cloud_indices(&[[0.0; 3], [f32::NAN, 0.0, 0.0]], &IndexSizes::default()).is_err());
    }
}
