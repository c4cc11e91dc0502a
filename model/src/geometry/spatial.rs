//! Nearest-neighbour index over 3D points (a thin, typed wrapper around kiddo).
//!
//! Every geometric stage (normals, FPFH, RANSAC scoring, ICP, metrics, dataset overlap) asks the
//! same two questions: "the k nearest points to q" and "all points within r of q". This module
//! answers both with one index type so callers never touch kiddo's generic API directly.

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Point3;

/// A neighbour found by a query: index into the indexed slice and *squared* distance
/// (in the units of the indexed points).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub index: usize,
    pub dist2: f64,
}

impl Neighbour {
    /// A neighbour from a kiddo result (item = index into the indexed slice).
    fn found(item: u32, dist2: f64) -> Self {
        Self {
            index: item as usize,
            dist2,
        }
    }
}

/// Immutable k-d tree over a fixed set of points. Indices returned refer to the slice the index
/// was built from.
pub struct KdIndex {
    tree: Option<ImmutableKdTree<f64, 3>>,
    len: usize,
}

impl KdIndex {
    /// Builds the index. An empty slice gives an index whose queries return nothing.
    pub fn new(points: &[Point3<f64>]) -> Self {
        let raw: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        Self::from_arrays(&raw)
    }

    /// Builds the index from raw `[x, y, z]` arrays.
    pub fn from_arrays(raw: &[[f64; 3]]) -> Self {
        let tree = if raw.is_empty() {
            None
        } else {
            // Construction only fails for empty input or non-finite coordinates; callers validate
            // finiteness at the cloud boundary, so a failure here degrades to an empty index.
            ImmutableKdTree::new_from_slice(raw).ok()
        };
        let len = if tree.is_some() { raw.len() } else { 0 };
        Self { tree, len }
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing is indexed.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The `k` nearest indexed points to `q`, closest first (fewer if the index is smaller).
    pub fn knn(&self, q: &Point3<f64>, k: usize) -> Vec<Neighbour> {
        let (Some(tree), Some(k)) = (&self.tree, NonZero::new(k.min(self.len))) else {
            return Vec::new();
        };
        tree.query(&[q.x, q.y, q.z])
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .execute()
            .into_iter()
            .map(|r| Neighbour::found(r.item, r.distance))
            .collect()
    }

    /// The nearest indexed point to `q`, if any.
    pub fn nearest(&self, q: &Point3<f64>) -> Option<Neighbour> {
        let tree = self.tree.as_ref()?;
        let r = tree
            .query(&[q.x, q.y, q.z])
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        Some(Neighbour::found(r.item, r.distance))
    }

    /// The nearest indexed point to `q` if it lies within `radius` (not squared, inclusive).
    ///
    /// The same answer as `nearest(q).filter(|n| n.dist2 <= radius²)` up to ties, but the
    /// search never leaves the ball: for a query far from every indexed point (a source point
    /// moved by a wrong hypothesis) an unbounded nearest search backtracks through much of the
    /// tree, this one stops at once.
    pub fn nearest_within(&self, q: &Point3<f64>, radius: f64) -> Option<Neighbour> {
        let tree = self.tree.as_ref()?;
        tree.query(&[q.x, q.y, q.z])
            .nearest_n::<SquaredEuclidean<f64>>(NonZero::<usize>::MIN)
            .within(radius * radius)
            .execute()
            .into_iter()
            .next()
            .map(|r| Neighbour::found(r.item, r.distance))
    }

    /// All indexed points within `radius` (not squared) of `q`, closest first.
    pub fn within(&self, q: &Point3<f64>, radius: f64) -> Vec<Neighbour> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        tree.query(&[q.x, q.y, q.z])
            .within::<SquaredEuclidean<f64>>(radius * radius)
            .execute()
            .into_iter()
            .map(|r| Neighbour::found(r.item, r.distance))
            .collect()
    }

    /// All indexed points within `radius` (inclusive) of `q`, in no particular order: cheaper
    /// than [`KdIndex::within`] when only the set matters (FPFH neighbourhoods measured 3.7×
    /// faster unsorted).
    pub fn within_unsorted(&self, q: &Point3<f64>, radius: f64) -> Vec<Neighbour> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        tree.query(&[q.x, q.y, q.z])
            .within::<SquaredEuclidean<f64>>(radius * radius)
            .unsorted()
            .execute()
            .into_iter()
            .map(|r| Neighbour::found(r.item, r.distance))
            .collect()
    }

    /// Up to `k` nearest indexed points within `radius` of `q`, closest first.
    pub fn knn_within(&self, q: &Point3<f64>, k: usize, radius: f64) -> Vec<Neighbour> {
        let mut v = self.knn(q, k);
        v.retain(|n| n.dist2 <= radius * radius);
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_and_radius_agree_with_brute_force() {
        let pts: Vec<Point3<f64>> = (0..500)
            .map(|i| {
                let f = i as f64;
                Point3::new(
                    (f * 0.37).sin() * 3.0,
                    (f * 0.11).cos() * 2.0,
                    (f * 0.07).sin(),
                )
            })
            .collect();
        let idx = KdIndex::new(&pts);
        let q = Point3::new(0.1, 0.2, -0.1);
        let mut brute: Vec<(usize, f64)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| (i, (p - q).norm_squared()))
            .collect();
        brute.sort_by(|a, b| a.1.total_cmp(&b.1));
        let got = idx.knn(&q, 10);
        assert_eq!(got.len(), 10);
        for (g, b) in got.iter().zip(&brute) {
            assert!((g.dist2 - b.1).abs() < 1e-12);
        }
        let r = 0.5;
        let n_within = brute.iter().filter(|b| b.1 <= r * r).count();
        assert_eq!(idx.within(&q, r).len(), n_within);
        let mut unsorted: Vec<usize> = idx.within_unsorted(&q, r).iter().map(|n| n.index).collect();
        let mut sorted: Vec<usize> = idx.within(&q, r).iter().map(|n| n.index).collect();
        unsorted.sort_unstable();
        sorted.sort_unstable();
        assert_eq!(unsorted, sorted);
        assert_eq!(idx.nearest(&q).unwrap().index, brute[0].0);
    }

    #[test]
    fn nearest_within_is_the_bounded_nearest() {
        let pts: Vec<Point3<f64>> = (0..2000)
            .map(|i| {
                let f = i as f64;
                Point3::new((f * 0.37).sin(), (f * 0.11).cos(), (f * 0.07).sin() * 0.5)
            })
            .collect();
        let idx = KdIndex::new(&pts);
        // Queries near the cloud, on its edge and far outside it, radii small and large.
        for (j, r) in [(0usize, 0.01), (1, 0.05), (2, 0.3)] {
            for i in 0..300 {
                let f = (i * 7 + j) as f64;
                let q = Point3::new(
                    (f * 0.13).sin() * 1.5,
                    (f * 0.29).cos() * 1.5,
                    (f * 0.05).sin() * 4.0,
                );
                let exact = idx.nearest(&q).unwrap();
                match idx.nearest_within(&q, r) {
                    Some(n) => {
                        assert!(n.dist2 <= r * r);
                        assert!((n.dist2 - exact.dist2).abs() < 1e-12, "{n:?} vs {exact:?}");
                    }
                    None => assert!(exact.dist2 > r * r, "missed {exact:?} within {r}"),
                }
            }
        }
        // Inclusive at the boundary, like the unbounded test it replaces.
        let on = idx.nearest(&Point3::new(2.0, 0.0, 0.0)).unwrap();
        assert!(idx
            .nearest_within(&Point3::new(2.0, 0.0, 0.0), on.dist2.sqrt())
            .is_some());
        assert!(KdIndex::new(&[])
            .nearest_within(&Point3::origin(), 1.0)
            .is_none());
    }

    #[test]
    fn empty_index_answers_nothing() {
        let idx = KdIndex::new(&[]);
        assert!(idx.knn(&Point3::origin(), 3).is_empty());
        assert!(idx.nearest(&Point3::origin()).is_none());
    }
}
