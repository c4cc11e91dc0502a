//! The classical, descriptor-free baseline matcher: FPFH features (Rusu et al., 2009) matched
//! by (mutual) nearest neighbours in feature space.
//!
//! # Feature
//!
//! For a point pair `(p_i, n_i)`, `(p_j, n_j)`, the source `s` of the pair is the point whose
//! normal makes the smaller angle with the line toward the other one
//! (`(n_i + n_j)·(p_j − p_i) ≥ 0` selects `i`), which makes the features symmetric in the pair.
//! With `d̂` the unit direction from source to target and the Darboux frame `u = n_s`,
//! `v = (u × d̂)/|u × d̂|`, `w = u × v`: `α = v·n_t ∈ [−1, 1]`, `φ = u·d̂ ∈ [−1, 1]`,
//! `θ = atan2(w·n_t, u·n_t) ∈ [−π, π]`. Pairs with `u ∥ d̂` (no frame) are skipped.
//!
//! SPFH(p): the three angles of `p` paired with each of its neighbours, each binned into 11 equal
//! bins; each 11-bin block sums to 100. FPFH(p) = SPFH(p) + B(Σ_k SPFH(p_k)/w_k),
//! `w_k = |p − p_k|`, where `B` rescales each block to sum 100 (a full FPFH block sums to 200;
//! the block rescaling plays the role of the paper's `1/k`). All three angles are invariant under
//! rigid motions, and so is the feature.
//!
//! Neighbourhoods are the points within `feature_radius`; where there are more than
//! `max_neighbours`, a subset of that many evenly spaced by distance rank is used, so the
//! neighbourhood keeps its spatial extent on dense clouds instead of shrinking to the closest
//! points. To bound the cost, features are computed on a seeded random *support* subset of at
//! most `support_points` points of the prepared cloud (neighbourhoods live in the support), and
//! only a seeded random subset of at most `keypoints` support points is described and matched.
//!
//! # Units
//!
//! Everything here works on a [`Normalised`] cloud: radii are in normalised units (the cloud's
//! main-axis standard deviation is √2, see [`crate::registration::prepare`]).
//!
//! # Matching
//!
//! Each source keypoint is matched to its nearest target keypoint in feature space (exact
//! search); with `mutual`, only pairs that are each other's nearest neighbour are kept. The score
//! is `1 − d₁/d₂` (Lowe's ratio of the nearest to the second-nearest feature distance; for mutual
//! matches the worse of both directions), clamped to `[MIN_SCORE, 1]`. The default search is a
//! brute force whose dot products come from f32 matrix products (every source–target distance is
//! computed once for both directions), several times faster than a 33-d k-d tree per direction
//! pair at thousands of keypoints ([`FeatureSearch::KdTree`], kept as an alternative and as a
//! cross-check).
//!
//! # Defaults
//!
//! Chosen with `model/examples/fpfh_probe.rs` (inlier ratio at 0.1 normalised units over two
//! synthetic and six real COLMAP pairs, and time on a 30k + 30k synthetic pair): radius 0.35 with
//! up to 200 neighbours (mean inlier ratio 0.238, against 0.211 with 100 neighbours and 0.199 at
//! radius 0.3), 10 000 support points and 5000 keypoints (20 000 support points gain little
//! inlier ratio for three times the description cost), mutual filtering (about twice the inlier
//! ratio of one-way matches).

use std::num::NonZero;
use std::sync::Arc;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{DMatrix, Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::normals::{self, NormalOptions};
use crate::geometry::spatial::{KdIndex, Neighbour};
use crate::registration::cache::{ContentCache, Key};
use crate::registration::matching::{Correspondence, MatchError, Matcher};
use crate::registration::method::MatcherKind;
use crate::registration::prepare::{subsample_indices, Normalised};

/// Bins per angle.
pub const FPFH_BINS: usize = 11;
/// Feature length: three angles × [`FPFH_BINS`].
pub const FPFH_DIM: usize = 3 * FPFH_BINS;
/// Lowest score a correspondence gets (scores live in `[MIN_SCORE, 1]`).
pub const MIN_SCORE: f32 = 1e-3;

/// One FPFH feature.
pub type Descriptor = [f32; FPFH_DIM];

/// How nearest neighbours are searched in feature space (both exact).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureSearch {
    /// All pairs, each distance computed once for both directions (fastest up to ~10k keypoints).
    BruteForce,
    /// A 33-d k-d tree per direction.
    KdTree,
}

/// Options of the FPFH matcher. Lengths are in normalised units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FpfhOptions {
    /// Radius of the SPFH/FPFH neighbourhoods.
    pub feature_radius: f64,
    /// At most this many neighbours per neighbourhood (evenly spaced by distance rank).
    pub max_neighbours: usize,
    /// Keypoints whose SPFH has fewer valid pairs than this are not matched.
    pub min_neighbours: usize,
    /// Features are computed on a seeded random subset of at most this many points.
    pub support_points: usize,
    /// `None`: use the cloud's normals (estimated from `normal_neighbours` nearest neighbours if
    /// it has none). `Some(r)`: re-estimate normals from at most `normal_neighbours` neighbours
    /// within `r`.
    pub normal_radius: Option<f64>,
    /// Neighbours for normal (re-)estimation.
    pub normal_neighbours: usize,
    /// At most this many keypoints per cloud are described and matched.
    pub keypoints: usize,
    /// Seed of the support and keypoint subsets.
    pub seed: u64,
    /// Keep only mutual nearest neighbours.
    pub mutual: bool,
    /// Feature-space search.
    pub search: FeatureSearch,
    /// At most this many correspondences (the best-scoring ones) are returned.
    pub max_correspondences: usize,
}

impl Default for FpfhOptions {
    fn default() -> Self {
        Self {
            feature_radius: 0.5,
            max_neighbours: 200,
            min_neighbours: 5,
            support_points: 10_000,
            normal_radius: None,
            normal_neighbours: 33,
            keypoints: 5000,
            seed: 0,
            mutual: true,
            search: FeatureSearch::BruteForce,
            max_correspondences: 5000,
        }
    }
}

/// FPFH features of a set of keypoints of one cloud.
#[derive(Debug, Clone, Default)]
pub struct FpfhFeatures {
    /// Index of each described keypoint in the cloud's points.
    pub indices: Vec<usize>,
    /// The feature of each keypoint (same order as `indices`).
    pub descriptors: Vec<Descriptor>,
}

/// Default number of described clouds an [`FpfhMatcher`] keeps (each at most `keypoints`
/// descriptors and indices: ≈ 0.7 MB at the default 5000).
pub const DEFAULT_DESCRIPTOR_CACHE: usize = 64;

/// The FPFH + nearest-neighbour baseline matcher.
///
/// Described clouds are cached ([`crate::registration::cache`]) under the SHA-256 of everything
/// [`describe`] reads — the normalised points, normals and viewpoints, and the options — so
/// the target of a Sim(3) scale search is described once for all its attempts, and a worker
/// that keeps its matcher describes a map seen before (same normalisation) not at all.
#[derive(Debug, Clone)]
pub struct FpfhMatcher {
    pub options: FpfhOptions,
    cache: ContentCache<FpfhFeatures>,
}

impl Default for FpfhMatcher {
    fn default() -> Self {
        Self::new(FpfhOptions::default())
    }
}

impl FpfhMatcher {
    /// A matcher with [`DEFAULT_DESCRIPTOR_CACHE`] cache entries.
    pub fn new(options: FpfhOptions) -> Self {
        Self {
            options,
            cache: ContentCache::new(DEFAULT_DESCRIPTOR_CACHE),
        }
    }

    /// Sets how many described clouds are kept (0 disables the cache).
    pub fn with_cache_capacity(mut self, capacity: usize) -> Self {
        self.cache.set_capacity(capacity);
        self
    }

    /// (hits, misses) of the descriptor cache since creation.
    pub fn cache_stats(&self) -> (u64, u64) {
        self.cache.stats()
    }

    /// The cache key of `cloud` described under `options` (the serialised current options).
    fn key(cloud: &Normalised, options: &[u8]) -> [u8; 32] {
        let c = &cloud.cloud;
        Key::new(MatcherKind::Fpfh.as_str())
            .points(c.points())
            .vectors(c.normals().unwrap_or(&[]))
            .points(c.viewpoints())
            .bytes(options)
            .finish()
    }
}

impl Matcher for FpfhMatcher {
    fn kind(&self) -> MatcherKind {
        MatcherKind::Fpfh
    }

    fn correspondences(
        &mut self,
        source: &Normalised,
        target: &Normalised,
    ) -> Result<Vec<Correspondence>, MatchError> {
        let _span = tracing::info_span!(
            "fpfh_match",
            source = source.cloud.len(),
            target = target.cloud.len()
        )
        .entered();
        // Serialising plain numbers, strings and enums cannot fail; an empty string would
        // still key correctly by the other fields, it would only share entries across options.
        let options = serde_json::to_vec(&self.options).unwrap_or_default();
        let (ks, kt) = (Self::key(source, &options), Self::key(target, &options));
        let (cs, ct) = (self.cache.get(&ks), self.cache.get(&kt));
        let (miss_s, miss_t) = (cs.is_none(), ct.is_none());
        let o = &self.options;
        // Misses are described in parallel, as both sides were before the cache.
        let (fs, ft) = rayon::join(
            || cs.unwrap_or_else(|| Arc::new(describe(source, o))),
            || ct.unwrap_or_else(|| Arc::new(describe(target, o))),
        );
        if miss_s {
            self.cache.insert(ks, fs.clone());
        }
        if miss_t {
            self.cache.insert(kt, ft.clone());
        }
        Ok(match_features_with(
            &fs,
            &ft,
            o.mutual,
            o.max_correspondences,
            o.search,
        ))
    }
}

/// Describes the keypoints of a normalised cloud: normals per the options, a support subset,
/// FPFH of a keypoint subset of it, keypoints with fewer than `min_neighbours` valid pairs
/// dropped. Returned indices refer to `cloud.cloud.points()`.
pub fn describe(cloud: &Normalised, opts: &FpfhOptions) -> FpfhFeatures {
    let _span = tracing::debug_span!("fpfh_describe", points = cloud.cloud.len()).entered();
    let points = cloud.cloud.points();
    let normals: Vec<Vector3<f64>> = match (opts.normal_radius, cloud.cloud.normals()) {
        (None, Some(n)) => n.to_vec(),
        (radius, _) => normals::estimate_normals_with(
            points,
            cloud.cloud.viewpoints(),
            &cloud.index,
            &NormalOptions {
                neighbours: opts.normal_neighbours,
                radius,
                centre: None,
            },
        ),
    };
    let support = subsample_indices(points.len(), opts.support_points.max(1), opts.seed);
    let sup_points: Vec<Point3<f64>> = support.iter().map(|&i| points[i]).collect();
    let sup_normals: Vec<Vector3<f64>> = support
        .iter()
        .map(|&i| normals.get(i).copied().unwrap_or_else(Vector3::z))
        .collect();
    // A different stream than the support's, so keypoints are not the support's first points.
    let keys = subsample_indices(
        support.len(),
        opts.keypoints,
        opts.seed ^ 0x9e37_79b9_7f4a_7c15,
    );
    let feats = fpfh_features(
        &sup_points,
        &sup_normals,
        &keys,
        opts.feature_radius,
        opts.max_neighbours,
    );
    let mut out = FpfhFeatures::default();
    for (k, (desc, valid)) in keys.into_iter().zip(feats) {
        if valid >= opts.min_neighbours.max(1) {
            if let Some(&i) = support.get(k) {
                out.indices.push(i);
                out.descriptors.push(desc);
            }
        }
    }
    out
}

/// The FPFH feature of each query point, with the number of valid pairs of its own SPFH.
///
/// `normals` has one unit normal per point and `index` is built over `points`; `queries` are
/// indices into `points` (out-of-range queries get an all-zero feature with 0 pairs).
/// Neighbourhoods: points within `radius`, thinned to at most `max_neighbours` evenly spaced by
/// distance rank.
pub fn fpfh_features(
    points: &[Point3<f64>],
    normals: &[Vector3<f64>],
    queries: &[usize],
    radius: f64,
    max_neighbours: usize,
) -> Vec<(Descriptor, usize)> {
    let n = points.len().min(normals.len());
    let max_neighbours = max_neighbours.max(1);
    let index = KdIndex::new(&points[..n]);
    let neighbourhood = |p: &Point3<f64>| {
        let mut v = index.within_unsorted(p, radius);
        if v.len() > max_neighbours {
            // Evenly spaced by distance rank: the thinned neighbourhood keeps the radial
            // distribution (and always its closest points), which measured clearly better than a
            // uniform random subset. Ranking by (distance, index) does not depend on the tree
            // layout, so features stay rigid-motion invariant. Non-negative f64s order like
            // their bit patterns.
            v.sort_unstable_by_key(|nb| (nb.dist2.to_bits(), nb.index));
            let len = v.len();
            v = (0..max_neighbours)
                .map(|k| v[k * len / max_neighbours])
                .collect();
        }
        v
    };
    let query_hoods: Vec<Vec<Neighbour>> = queries
        .par_iter()
        .map(|&q| {
            if q < n {
                neighbourhood(&points[q])
            } else {
                Vec::new()
            }
        })
        .collect();
    // For each point: needed at all, and its position among the queries (to reuse its hood).
    let mut needed = vec![false; n];
    let mut query_pos: Vec<Option<usize>> = vec![None; n];
    for (pos, (hood, &q)) in query_hoods.iter().zip(queries).enumerate() {
        if q < n {
            needed[q] = true;
            query_pos[q] = Some(pos);
        }
        for nb in hood {
            needed[nb.index] = true;
        }
    }
    let spfh: Vec<(Descriptor, usize)> = (0..n)
        .into_par_iter()
        .map(|i| match (needed[i], query_pos[i]) {
            (false, _) => ([0.0; FPFH_DIM], 0),
            (true, Some(pos)) => spfh(points, normals, i, &query_hoods[pos]),
            (true, None) => spfh(points, normals, i, &neighbourhood(&points[i])),
        })
        .collect();
    queries
        .par_iter()
        .zip(&query_hoods)
        .map(|(&q, hood)| {
            if q >= n {
                return ([0.0; FPFH_DIM], 0);
            }
            let mut acc = [0.0f64; FPFH_DIM];
            for nb in hood {
                if nb.index == q || nb.dist2 <= 0.0 || spfh[nb.index].1 == 0 {
                    continue;
                }
                let w = 1.0 / nb.dist2.sqrt();
                for (a, s) in acc.iter_mut().zip(&spfh[nb.index].0) {
                    *a += w * f64::from(*s);
                }
            }
            let (mut out, valid) = spfh[q];
            for block in 0..3 {
                let range = block * FPFH_BINS..(block + 1) * FPFH_BINS;
                let sum: f64 = acc[range.clone()].iter().sum();
                if sum > 0.0 {
                    for j in range {
                        out[j] += (acc[j] * 100.0 / sum) as f32;
                    }
                }
            }
            (out, valid)
        })
        .collect()
}

/// SPFH of point `i` over its neighbourhood: per-block histograms summing to 100, and the number
/// of valid pairs (zero pairs: an all-zero histogram).
fn spfh(
    points: &[Point3<f64>],
    normals: &[Vector3<f64>],
    i: usize,
    hood: &[Neighbour],
) -> (Descriptor, usize) {
    let mut counts = [0u32; FPFH_DIM];
    let mut valid = 0usize;
    for nb in hood {
        if nb.index == i {
            continue;
        }
        let Some([a, p, t]) = pair_bins(
            &points[i],
            &normals[i],
            &points[nb.index],
            &normals[nb.index],
        ) else {
            continue;
        };
        counts[a] += 1;
        counts[FPFH_BINS + p] += 1;
        counts[2 * FPFH_BINS + t] += 1;
        valid += 1;
    }
    let mut out = [0.0f32; FPFH_DIM];
    if valid > 0 {
        let inc = 100.0 / valid as f32;
        for (o, c) in out.iter_mut().zip(counts) {
            *o = c as f32 * inc;
        }
    }
    (out, valid)
}

/// The Darboux-frame angles `(α, φ, θ)` of a point pair (see the module documentation), or
/// `None` when the points coincide or the frame is undefined.
pub fn pair_features(
    p_i: &Point3<f64>,
    n_i: &Vector3<f64>,
    p_j: &Point3<f64>,
    n_j: &Vector3<f64>,
) -> Option<(f64, f64, f64)> {
    let d = p_j - p_i;
    let dist = d.norm();
    if dist.is_nan() || dist <= 0.0 {
        return None;
    }
    let d_hat = d / dist;
    let (u, n_t, d_hat) = if (n_i + n_j).dot(&d_hat) >= 0.0 {
        (n_i, n_j, d_hat)
    } else {
        (n_j, n_i, -d_hat)
    };
    let v = u.cross(&d_hat);
    let v_norm = v.norm();
    if v_norm.is_nan() || v_norm <= 1e-9 {
        return None;
    }
    let v = v / v_norm;
    let w = u.cross(&v);
    let alpha = v.dot(n_t);
    let phi = u.dot(&d_hat);
    let theta = w.dot(n_t).atan2(u.dot(n_t));
    (alpha.is_finite() && phi.is_finite() && theta.is_finite()).then_some((alpha, phi, theta))
}

/// The histogram bins `[α, φ, θ]` (each in `0..FPFH_BINS`) of a point pair: the same values as
/// binning [`pair_features`], computed without `atan2` (θ is binned by a monotone pseudo-angle
/// against precomputed bin edges) and with one normalisation less. `None` where
/// [`pair_features`] is `None`.
#[inline]
pub fn pair_bins(
    p_i: &Point3<f64>,
    n_i: &Vector3<f64>,
    p_j: &Point3<f64>,
    n_j: &Vector3<f64>,
) -> Option<[usize; 3]> {
    let d = p_j - p_i;
    let dist2 = d.norm_squared();
    if dist2.is_nan() || dist2 <= 0.0 {
        return None;
    }
    let (u, n_t, d) = if (n_i + n_j).dot(&d) >= 0.0 {
        (n_i, n_j, d)
    } else {
        (n_j, n_i, -d)
    };
    // v = u × d̂ unnormalised; |u × d| = |d|·|u × d̂|.
    let v = u.cross(&d);
    let v_norm2 = v.norm_squared();
    if v_norm2.is_nan() || v_norm2 <= 1e-18 * dist2 {
        return None;
    }
    let inv_v = 1.0 / v_norm2.sqrt();
    let alpha = v.dot(n_t) * inv_v;
    let phi = u.dot(&d) / dist2.sqrt();
    // θ = atan2(w·n_t, u·n_t) with w = u × v̂ = (u × v)/|v|.
    let y = u.cross(&v).dot(n_t) * inv_v;
    let x = u.dot(n_t);
    if !(alpha.is_finite() && phi.is_finite() && y.is_finite() && x.is_finite()) {
        return None;
    }
    Some([bin(alpha, -1.0, 1.0), bin(phi, -1.0, 1.0), theta_bin(y, x)])
}

/// A strictly increasing function of `atan2(y, x)` on `(−π, π]`, in `[−2, 2]`.
#[inline]
fn pseudo_angle(y: f64, x: f64) -> f64 {
    let s = x.abs() + y.abs();
    if s == 0.0 {
        return 0.0;
    }
    let p = 1.0 - x / s;
    if y < 0.0 {
        -p
    } else {
        p
    }
}

/// Pseudo-angles of the inner θ bin edges `−π + k·2π/11`, `k = 1..=10`.
fn theta_edges() -> &'static [f64; FPFH_BINS - 1] {
    static EDGES: std::sync::OnceLock<[f64; FPFH_BINS - 1]> = std::sync::OnceLock::new();
    EDGES.get_or_init(|| {
        std::array::from_fn(|k| {
            let a =
                -std::f64::consts::PI + (k + 1) as f64 * std::f64::consts::TAU / FPFH_BINS as f64;
            pseudo_angle(a.sin(), a.cos())
        })
    })
}

/// The θ bin of `atan2(y, x)` (11 equal bins over `[−π, π]`).
#[inline]
fn theta_bin(y: f64, x: f64) -> usize {
    let p = pseudo_angle(y, x);
    theta_edges().iter().filter(|&&e| p >= e).count()
}

fn bin(x: f64, lo: f64, hi: f64) -> usize {
    let b = ((x - lo) / (hi - lo) * FPFH_BINS as f64).floor();
    if b.is_nan() || b < 0.0 {
        0
    } else {
        (b as usize).min(FPFH_BINS - 1)
    }
}

/// Nearest and second-nearest squared feature distances of one query, with the nearest's index
/// (`idx == u32::MAX` and infinite distances when nothing was seen).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Best2 {
    idx: u32,
    d1: f32,
    d2: f32,
}

impl Best2 {
    const EMPTY: Best2 = Best2 {
        idx: u32::MAX,
        d1: f32::INFINITY,
        d2: f32::INFINITY,
    };

    /// Offers candidate `j` at squared distance `d` (ties keep the earlier, lower index).
    #[inline(always)]
    fn push(&mut self, j: u32, d: f32) {
        if d < self.d1 {
            self.d2 = self.d1;
            self.d1 = d;
            self.idx = j;
        } else if d < self.d2 {
            self.d2 = d;
        }
    }

    /// Combines the results over two disjoint candidate sets (associative and commutative, ties
    /// by lower index, so any reduction order gives the same answer).
    fn merge(self, o: Best2) -> Best2 {
        let self_first = self.d1 < o.d1 || (self.d1 == o.d1 && self.idx < o.idx);
        let (a, b) = if self_first { (self, o) } else { (o, self) };
        Best2 {
            idx: a.idx,
            d1: a.d1,
            d2: a.d2.min(b.d1),
        }
    }
}

/// Source rows handled per parallel task of the brute-force search (the task's Gram block is
/// `ROW_BLOCK × targets` f32, 5 MB for 5000 targets).
const ROW_BLOCK: usize = 256;

/// Exact best-two search in both directions by brute force. Squared distances come from
/// `|a|² + |b|² − 2 a·b`, the dot products from one f32 matrix product per block of source rows
/// (nalgebra → matrixmultiply, which picks AVX/FMA kernels at run time), so every
/// source–target distance is computed once for both directions. Returns (per source, per
/// target); the per-target list is empty unless `both`.
fn brute_force(
    source: &[Descriptor],
    target: &[Descriptor],
    both: bool,
) -> (Vec<Best2>, Vec<Best2>) {
    let (n, m) = (source.len(), target.len());
    if n == 0 || m == 0 {
        return (
            vec![Best2::EMPTY; n],
            if both {
                vec![Best2::EMPTY; m]
            } else {
                Vec::new()
            },
        );
    }
    // Centring on the mean feature leaves distances unchanged and shrinks the norms, which keeps
    // the cancellation error of the norm form small.
    let mut mean = [0.0f64; FPFH_DIM];
    for d in source.iter().chain(target) {
        for (s, x) in mean.iter_mut().zip(d) {
            *s += f64::from(*x);
        }
    }
    let total = (n + m) as f64;
    let mean: Vec<f32> = mean.iter().map(|s| (s / total) as f32).collect();
    // Column-major: `a_t` is 33 × n (one column per source feature), `b` is m × 33.
    let a_t = DMatrix::<f32>::from_fn(FPFH_DIM, n, |k, i| source[i][k] - mean[k]);
    let b = DMatrix::<f32>::from_fn(m, FPFH_DIM, |j, k| target[j][k] - mean[k]);
    let na: Vec<f32> = a_t.column_iter().map(|c| c.norm_squared()).collect();
    let nb: Vec<f32> = b.row_iter().map(|r| r.norm_squared()).collect();
    let blocks: Vec<(Vec<Best2>, Vec<Best2>)> = (0..n.div_ceil(ROW_BLOCK))
        .into_par_iter()
        .map(|blk| {
            let start = blk * ROW_BLOCK;
            let len = ROW_BLOCK.min(n - start);
            // gram[(j, r)] = b_j · a_{start + r}; column r is contiguous over targets.
            let mut gram = DMatrix::<f32>::zeros(m, len);
            gram.gemm(1.0, &b, &a_t.columns(start, len), 0.0);
            let mut cols = if both {
                vec![Best2::EMPTY; m]
            } else {
                Vec::new()
            };
            let rows = (0..len)
                .map(|r| {
                    let i = start + r;
                    let mut best = Best2::EMPTY;
                    let g = gram.column(r);
                    let g = g.as_slice();
                    if both {
                        for (j, ((gj, nbj), col)) in
                            g.iter().zip(&nb).zip(cols.iter_mut()).enumerate()
                        {
                            let d = (na[i] + nbj - 2.0 * gj).max(0.0);
                            best.push(j as u32, d);
                            col.push(i as u32, d);
                        }
                    } else {
                        for (j, (gj, nbj)) in g.iter().zip(&nb).enumerate() {
                            best.push(j as u32, (na[i] + nbj - 2.0 * gj).max(0.0));
                        }
                    }
                    best
                })
                .collect();
            (rows, cols)
        })
        .collect();
    let mut rows = Vec::with_capacity(n);
    let mut cols = if both {
        vec![Best2::EMPTY; m]
    } else {
        Vec::new()
    };
    for (r, c) in blocks {
        rows.extend(r);
        for (acc, x) in cols.iter_mut().zip(c) {
            *acc = acc.merge(x);
        }
    }
    (rows, cols)
}

/// Best-two search of each query in a 33-d k-d tree over `set` (brute force when the tree
/// cannot be built, e.g. for non-finite features).
fn kd_search(set: &[Descriptor], queries: &[Descriptor]) -> Vec<Best2> {
    let tree = match ImmutableKdTree::<f32, FPFH_DIM>::new_from_slice(set) {
        Ok(t) if !set.is_empty() => t,
        _ => return brute_force(queries, set, false).0,
    };
    let Some(k) = NonZero::new(2) else {
        return vec![Best2::EMPTY; queries.len()];
    };
    queries
        .par_iter()
        .map(|q| {
            let r = tree
                .query(q)
                .nearest_n::<SquaredEuclidean<f32>>(k)
                .execute();
            let mut best = Best2::EMPTY;
            for item in r {
                best = best.merge(Best2 {
                    idx: item.item,
                    d1: item.distance,
                    d2: f32::INFINITY,
                });
            }
            best
        })
        .collect()
}

fn ratio_score(b: &Best2) -> f32 {
    let ratio = if b.d2.is_infinite() {
        0.0
    } else if b.d2 > 0.0 {
        (b.d1 / b.d2).sqrt()
    } else {
        1.0
    };
    (1.0 - ratio).clamp(MIN_SCORE, 1.0)
}

/// [`match_features_with`] using the default brute-force search.
pub fn match_features(
    source: &FpfhFeatures,
    target: &FpfhFeatures,
    mutual: bool,
    max_correspondences: usize,
) -> Vec<Correspondence> {
    match_features_with(
        source,
        target,
        mutual,
        max_correspondences,
        FeatureSearch::BruteForce,
    )
}

/// Nearest-neighbour correspondences between two described clouds, best score first (ties by
/// source index), at most `max_correspondences`. Indices are the clouds' point indices.
pub fn match_features_with(
    source: &FpfhFeatures,
    target: &FpfhFeatures,
    mutual: bool,
    max_correspondences: usize,
    search: FeatureSearch,
) -> Vec<Correspondence> {
    if source.descriptors.is_empty() || target.descriptors.is_empty() {
        return Vec::new();
    }
    let _span = tracing::debug_span!(
        "fpfh_nn",
        source = source.indices.len(),
        target = target.indices.len()
    )
    .entered();
    let (st, ts) = match search {
        FeatureSearch::BruteForce => brute_force(&source.descriptors, &target.descriptors, mutual),
        FeatureSearch::KdTree => rayon::join(
            || kd_search(&target.descriptors, &source.descriptors),
            || {
                if mutual {
                    kd_search(&source.descriptors, &target.descriptors)
                } else {
                    Vec::new()
                }
            },
        ),
    };
    let mut out: Vec<Correspondence> = st
        .iter()
        .enumerate()
        .filter_map(|(i, b)| {
            let j = b.idx as usize;
            if !b.d1.is_finite() {
                return None;
            }
            let mut score = ratio_score(b);
            if mutual {
                let back = ts.get(j)?;
                if back.idx as usize != i {
                    return None;
                }
                score = score.min(ratio_score(back));
            }
            Some(Correspondence {
                source: *source.indices.get(i)?,
                target: *target.indices.get(j)?,
                score,
                group: None,
            })
        })
        .collect();
    out.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.source.cmp(&b.source)));
    out.truncate(max_correspondences);
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::cloud::PointCloud;
    use crate::geometry::transform::{Mode, Sim3};
    use crate::registration::prepare::{
        normalise_pair, normalised_transform, prepare, PrepareOptions, Prepared,
    };
    use nalgebra::{Rotation3, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Points on the surfaces of a few boxes, a cylinder and a ground plane (map units ≈ metres),
    /// each with a viewpoint above and in front of the scene.
    pub(crate) fn structured_scene(n: usize, seed: u64) -> PointCloud {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let boxes = [
            (Vector3::new(-2.0, -1.0, 0.0), Vector3::new(1.0, 0.8, 1.2)),
            (Vector3::new(1.5, 0.5, 0.0), Vector3::new(0.6, 1.4, 0.7)),
            (Vector3::new(0.2, 2.0, 0.0), Vector3::new(1.6, 0.4, 0.5)),
        ];
        let mut pts = Vec::with_capacity(n);
        while pts.len() < n {
            let kind = rng.random_range(0..10);
            let p = if kind < 3 {
                Vector3::new(
                    rng.random_range(-4.0..4.0),
                    rng.random_range(-3.0..4.0),
                    0.0,
                )
            } else if kind < 8 {
                let (o, s) = boxes[rng.random_range(0..boxes.len())];
                let mut q = Vector3::new(
                    rng.random::<f64>() * s.x,
                    rng.random::<f64>() * s.y,
                    rng.random::<f64>() * s.z,
                );
                let face = rng.random_range(0..5);
                match face {
                    0 => q.x = 0.0,
                    1 => q.x = s.x,
                    2 => q.y = 0.0,
                    3 => q.y = s.y,
                    _ => q.z = s.z,
                }
                o + q
            } else {
                let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                Vector3::new(
                    -0.5 + 0.5 * a.cos(),
                    -2.2 + 0.5 * a.sin(),
                    rng.random_range(0.0..1.8),
                )
            };
            pts.push(Point3::from(p));
        }
        let vps = pts
            .iter()
            .map(|p| Point3::new(p.x * 0.3, p.y * 0.3 - 8.0, 5.0))
            .collect();
        PointCloud::new(pts, vps, None).expect("finite synthetic cloud")
    }

    fn l1(a: &Descriptor, b: &Descriptor) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum()
    }

    #[test]
    fn pair_features_are_symmetric_and_bounded() {
        let (p, q) = (Point3::new(0.0, 0.0, 0.0), Point3::new(0.3, -0.1, 0.2));
        let (n1, n2) = (Vector3::new(0.0, 0.6, 0.8), Vector3::new(0.36, 0.48, 0.8));
        let a = pair_features(&p, &n1, &q, &n2).unwrap();
        let b = pair_features(&q, &n2, &p, &n1).unwrap();
        assert!(
            (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12 && (a.2 - b.2).abs() < 1e-12
        );
        assert!(pair_features(&p, &n1, &p, &n2).is_none());
        assert_eq!(bin(1.0, -1.0, 1.0), FPFH_BINS - 1);
        assert_eq!(bin(-1.0, -1.0, 1.0), 0);
        assert_eq!(bin(f64::NAN, -1.0, 1.0), 0);
    }

    #[test]
    fn pair_bins_agree_with_binned_angles() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut unit = || {
            let v = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            v.normalize()
        };
        let mut agree = 0;
        for k in 0..5000 {
            let (p, q) = (
                Point3::from(unit() * 0.1),
                Point3::from(unit() * 0.2 * (k as f64 / 5000.0)),
            );
            let (n1, n2) = (unit(), unit());
            let (Some((a, f, t)), Some(bins)) =
                (pair_features(&p, &n1, &q, &n2), pair_bins(&p, &n1, &q, &n2))
            else {
                assert!(pair_bins(&p, &n1, &q, &n2).is_none());
                continue;
            };
            let reference = [
                bin(a, -1.0, 1.0),
                bin(f, -1.0, 1.0),
                bin(t, -std::f64::consts::PI, std::f64::consts::PI),
            ];
            agree += usize::from(reference == bins);
        }
        assert!(agree >= 4995, "only {agree}/5000 pairs binned alike");
        assert_eq!(theta_bin(0.0, 1.0), FPFH_BINS / 2);
        assert_eq!(theta_bin(-1e-12, -1.0), 0);
        assert_eq!(theta_bin(0.0, -1.0), FPFH_BINS - 1);
    }

    #[test]
    fn fpfh_is_invariant_under_rigid_motion() {
        let cloud = structured_scene(2000, 1);
        let prepared = prepare(&cloud, &PrepareOptions::default()).unwrap();
        let a = prepared.normalise(prepared.unit);
        let motion = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.7, -1.1, 2.3),
            Vector3::new(3.0, -1.0, 0.5),
        );
        let moved = a.cloud.transformed(&motion);
        let keys: Vec<usize> = (0..a.cloud.len()).collect();
        let fa = fpfh_features(
            a.cloud.points(),
            a.cloud.normals().unwrap(),
            &keys,
            0.25,
            100,
        );
        let fb = fpfh_features(moved.points(), moved.normals().unwrap(), &keys, 0.25, 100);
        let same = fa
            .iter()
            .zip(&fb)
            .filter(|(x, y)| x.1 == y.1 && l1(&x.0, &y.0) < 1e-2)
            .count();
        assert!(
            same as f64 >= 0.99 * keys.len() as f64,
            "only {same}/{} features unchanged",
            keys.len()
        );
        let described = fa.iter().filter(|f| f.1 >= 5).count();
        assert!(
            described as f64 > 0.75 * keys.len() as f64,
            "too few described points: {described}"
        );
        // Features are not trivially constant.
        let distinct = fa.iter().filter(|f| l1(&f.0, &fa[0].0) > 10.0).count();
        assert!(distinct > keys.len() / 2);
    }

    /// Two prepared 3000-point samplings of [`structured_scene`], the target an independent
    /// sampling moved rigidly, and that motion (`target_from_source`, map frames).
    pub(crate) fn moved_pair() -> (Prepared, Prepared, Sim3) {
        let source = structured_scene(3000, 2);
        let map_t_from_s = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.2, 0.4, -2.0),
            Vector3::new(5.0, 1.0, -2.0),
        );
        let target = structured_scene(3000, 3).transformed(&map_t_from_s);
        let opts = PrepareOptions::default();
        let (ps, pt) = (
            prepare(&source, &opts).unwrap(),
            prepare(&target, &opts).unwrap(),
        );
        (ps, pt, map_t_from_s)
    }

    #[test]
    fn described_clouds_are_cached_by_content_and_options() {
        let (ps, pt, _) = moved_pair();
        let (ns, nt) = normalise_pair(&ps, &pt, Mode::Se3);
        let uncached = FpfhMatcher::default()
            .with_cache_capacity(0)
            .correspondences(&ns, &nt)
            .unwrap();
        let mut m = FpfhMatcher::default();
        let first = m.correspondences(&ns, &nt).unwrap();
        assert_eq!(m.cache_stats(), (0, 2));
        let again = m.correspondences(&ns, &nt).unwrap();
        assert_eq!(m.cache_stats(), (2, 2));
        assert_eq!(first, uncached);
        assert_eq!(again, uncached);
        // The target again, under a rescaled source: one hit, one miss.
        let rescaled = ps.normalise(ps.unit * 0.7);
        m.correspondences(&rescaled, &nt).unwrap();
        assert_eq!(m.cache_stats(), (3, 3));
        // Other options describe differently: both miss.
        m.options.feature_radius = 0.4;
        m.correspondences(&ns, &nt).unwrap();
        assert_eq!(m.cache_stats(), (3, 5));
    }

    #[test]
    fn mutual_matches_on_a_structured_scene_are_often_right() {
        let (ps, pt, map_t_from_s) = moved_pair();
        let (ns, nt) = normalise_pair(&ps, &pt, Mode::Se3);
        let gt = normalised_transform(&ns, &nt, &map_t_from_s);
        let mut matcher = FpfhMatcher::default();
        assert_eq!(matcher.kind(), MatcherKind::Fpfh);
        let corr = matcher.correspondences(&ns, &nt).unwrap();
        assert!(corr.len() > 100, "only {} correspondences", corr.len());
        assert!(corr.iter().all(|c| c.score >= MIN_SCORE && c.score <= 1.0));
        assert!(corr.windows(2).all(|w| w[0].score >= w[1].score));
        let good = corr
            .iter()
            .filter(|c| {
                (gt.apply(&ns.cloud.points()[c.source]) - nt.cloud.points()[c.target]).norm() < 0.1
            })
            .count();
        let frac = good as f64 / corr.len() as f64;
        assert!(frac > 0.2, "only {good}/{} ({frac:.2}) correct", corr.len());
    }

    #[test]
    fn searches_agree_with_a_naive_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut random = |n: usize| -> Vec<Descriptor> {
            (0..n)
                .map(|_| std::array::from_fn(|_| rng.random_range(0.0..50.0)))
                .collect()
        };
        let (a, b) = (random(150), random(300));
        let naive = |q: &Descriptor, set: &[Descriptor]| {
            let mut d: Vec<(f32, usize)> = set
                .iter()
                .enumerate()
                .map(|(j, s)| (s.iter().zip(q).map(|(x, y)| (x - y) * (x - y)).sum(), j))
                .collect();
            d.sort_by(|x, y| x.0.total_cmp(&y.0));
            (d[0].1 as u32, d[0].0, d[1].0)
        };
        let (rows, cols) = brute_force(&a, &b, true);
        let (kd_rows, kd_cols) = (kd_search(&b, &a), kd_search(&a, &b));
        let close = |x: f32, y: f32| (x - y).abs() <= 1e-3 * y.max(1.0);
        for (q, (r, k)) in a.iter().zip(rows.iter().zip(&kd_rows)) {
            let (j, d1, d2) = naive(q, &b);
            assert_eq!((r.idx, k.idx), (j, j));
            assert!(close(r.d1, d1) && close(r.d2, d2) && close(k.d1, d1) && close(k.d2, d2));
        }
        for (q, (c, k)) in b.iter().zip(cols.iter().zip(&kd_cols)) {
            let (i, d1, d2) = naive(q, &a);
            assert_eq!((c.idx, k.idx), (i, i));
            assert!(close(c.d1, d1) && close(c.d2, d2) && close(k.d1, d1));
        }
        let fa = FpfhFeatures {
            indices: (0..a.len()).collect(),
            descriptors: a,
        };
        let fb = FpfhFeatures {
            indices: (0..b.len()).collect(),
            descriptors: b,
        };
        let brute = match_features_with(&fa, &fb, true, 1000, FeatureSearch::BruteForce);
        let kd = match_features_with(&fa, &fb, true, 1000, FeatureSearch::KdTree);
        assert_eq!(brute.len(), kd.len());
        assert!(brute
            .iter()
            .zip(&kd)
            .all(|(x, y)| x.source == y.source && x.target == y.target));
        for c in &brute {
            assert_eq!(
                naive(&fa.descriptors[c.source], &fb.descriptors).0 as usize,
                c.target
            );
            assert_eq!(
                naive(&fb.descriptors[c.target], &fa.descriptors).0 as usize,
                c.source
            );
        }
        let one_way = match_features(&fa, &fb, false, 1000);
        assert_eq!(one_way.len(), fa.indices.len());
        assert!(one_way.len() > brute.len());
    }

    #[test]
    fn empty_or_tiny_inputs_give_no_matches_without_panicking() {
        let empty = FpfhFeatures::default();
        let one = FpfhFeatures {
            indices: vec![0],
            descriptors: vec![[1.0; FPFH_DIM]],
        };
        assert!(match_features(&empty, &one, true, 10).is_empty());
        let m = match_features(&one, &one, true, 10);
        assert_eq!(m.len(), 1);
        assert!(m[0].score >= MIN_SCORE);
        let pts = vec![Point3::origin(); 3];
        let normals = vec![Vector3::z(); 3];
        let f = fpfh_features(&pts, &normals, &[0, 7], 0.5, 10);
        assert_eq!(f.len(), 2);
        assert_eq!(f[0].1, 0);
        assert_eq!(f[1].1, 0);
    }
}
