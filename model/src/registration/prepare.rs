//! Point cloud preparation: deterministic subsampling, PCA normals oriented toward the observing
//! camera, and robust σ/√2 scale normalisation.
//!
//! Preparation is split in two so that a stored map is prepared once: [`prepare`] works in the
//! map's own frame (subsample, normals, robust centroid and unit) and its result can be cached;
//! [`Prepared::normalise`] / [`normalise_pair`] then apply the per-pair normalisation, which is a
//! cheap similarity transform (normals are invariant to it up to rotation, which is identity).
//!
//! # Robust normalisation
//!
//! The paper normalises a cloud by `σ/√2`, where `σ` is the largest singular value of the centred
//! point matrix. We use the per-point version, `σ = s_max / √n`, i.e. the standard deviation
//! along the cloud's main axis, so that the unit does not depend on the point count. Real SfM maps
//! have a few far, badly triangulated points (one scene measured: full extent 71 map units against
//! 7.9 for the central 96 %), and a plain standard deviation is dominated by them. [`robust_scale`]
//! therefore computes the statistics on a robust core of the cloud:
//!
//! 1. `m` = coordinate-wise median of all input points (breakdown point 50 %);
//! 2. `d_i = |p_i − m|`, and `ρ` = median of the `d_i` (if more than half of the points coincide
//!    with `m`, the median of the non-zero distances is used instead);
//! 3. the core is `{ p_i : d_i ≤ 5ρ }` ([`ROBUST_RADIUS_FACTOR`]). This keeps *every* point of a
//!    well-behaved cloud (a uniform ball reaches 1.26ρ, a disc 1.41ρ, a segment or a flat box
//!    about 2ρ; a Gaussian loses ~1e-12), so on clean maps the unit equals the paper's, while
//!    points beyond five typical radii (triangulation outliers, far background shells) are
//!    ignored. Smaller factors drop real structure of heavy-tailed street-like maps, larger
//!    ones let far background shells back in. It tolerates up to ~50 % outliers (ρ itself is a
//!    median);
//! 4. centroid = mean of the core (the paper centres on the mean; on the core it is robust), and
//!    `σ² = λ_max` of the core's covariance `1/|core| Σ (p − c)(p − c)ᵀ`; `unit = σ/√2`.
//!
//! The statistics use all input points (not the subsample), so the unit of a map does not depend
//! on the subsampling seed or limit. Outlier points are *not* removed from the prepared cloud.

use nalgebra::{Matrix3, Point3, SymmetricEigen};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::geometry::cloud::{CloudError, PointCloud};
use crate::geometry::normals::{self, NormalOptions};
use crate::geometry::spatial::KdIndex;
use crate::geometry::stats::{coordinate_median, median_in_place};
use crate::geometry::transform::{Mode, Sim3};

/// Fewest points [`prepare`] accepts (a PCA normal needs a handful of neighbours).
pub const MIN_POINTS: usize = 8;

/// Points farther than this many median distances from the coordinate-wise median are left out
/// of the centroid and scale statistics (see the module documentation).
pub const ROBUST_RADIUS_FACTOR: f64 = 5.0;

/// A cloud whose second principal variance is below this fraction of the first is collinear.
const COLLINEAR_RATIO: f64 = 1e-12;

/// Options of [`prepare`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PrepareOptions {
    /// Maximum number of points kept after subsampling (default 30 000). Values below
    /// [`MIN_POINTS`] are raised to it.
    pub max_points: usize,
    /// Neighbours used for PCA normals (default 33, as in the paper).
    pub normal_neighbours: usize,
    /// Seed of the deterministic subsampling.
    pub seed: u64,
}

impl Default for PrepareOptions {
    fn default() -> Self {
        Self {
            max_points: 30_000,
            normal_neighbours: 33,
            seed: 0,
        }
    }
}

/// Why a cloud cannot be prepared.
#[derive(Debug, thiserror::Error)]
pub enum PrepareError {
    #[error("cloud has {got} points; at least {needed} are needed")]
    TooFewPoints { got: usize, needed: usize },
    #[error("cloud is degenerate (all points coincide or are collinear)")]
    Degenerate,
    #[error("prepared cloud is invalid: {0}")]
    Cloud(#[from] CloudError),
}

/// A map prepared in its own frame (cacheable).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Prepared {
    /// Subsampled points in the map's own frame with unit normals oriented toward their
    /// viewpoints (normals always `Some`).
    pub cloud: PointCloud,
    /// For each prepared point, its index in the input cloud.
    pub input_indices: Vec<usize>,
    /// Robust centroid of the input cloud (map frame).
    pub centroid: Point3<f64>,
    /// Robust σ/√2 of the input cloud: the length, in map units, of one normalised unit.
    pub unit: f64,
}

/// A prepared cloud in a normalised frame, ready for matching.
pub struct Normalised {
    /// Points, viewpoints and normals in the normalised frame.
    pub cloud: PointCloud,
    /// Maps the map's own frame into the normalised frame.
    pub normalised_from_map: Sim3,
    /// Nearest-neighbour index over `cloud`'s points.
    pub index: KdIndex,
}

impl Prepared {
    /// The same prepared map rotated by `level_from_map` (points, viewpoints, normals and the
    /// centroid; the unit and indices unchanged), e.g. levelled so that its up is `+z`.
    pub fn levelled(&self, level_from_map: &nalgebra::Rotation3<f64>) -> Prepared {
        let r = Sim3::new(1.0, *level_from_map, nalgebra::Vector3::zeros());
        Prepared {
            cloud: self.cloud.transformed(&r),
            input_indices: self.input_indices.clone(),
            centroid: r.apply(&self.centroid),
            unit: self.unit,
        }
    }

    /// Normalises with this map's centroid and the given unit (map units per normalised unit):
    /// `x_normalised = (x_map − centroid) / unit`, applied to points and viewpoints; normals are
    /// unchanged (the rotation is the identity).
    ///
    /// A `unit` that is not a positive finite number falls back to `self.unit` (and to 1 if that
    /// is invalid too, which only a corrupted deserialised value can be).
    pub fn normalise(&self, unit: f64) -> Normalised {
        let unit = [unit, self.unit]
            .into_iter()
            .find(|u| u.is_finite() && *u > 0.0)
            .unwrap_or(1.0);
        let normalised_from_map = normalised_from_map(&self.centroid, unit);
        let cloud = self.cloud.transformed(&normalised_from_map);
        let index = KdIndex::new(cloud.points());
        Normalised {
            cloud,
            normalised_from_map,
            index,
        }
    }
}

/// The similarity `x ↦ (x − centroid) / unit` (scale `1/unit`, no rotation).
pub fn normalised_from_map(centroid: &Point3<f64>, unit: f64) -> Sim3 {
    let scale = 1.0 / unit;
    Sim3::new(
        scale,
        nalgebra::Rotation3::identity(),
        -(centroid.coords * scale),
    )
}

/// Robust location and scale of a cloud (see the module documentation for the exact recipe).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustScale {
    /// Mean of the robust core (input frame).
    pub centroid: Point3<f64>,
    /// Standard deviation of the core along its main axis (input units).
    pub sigma: f64,
    /// `sigma / √2`: input units per normalised unit.
    pub unit: f64,
    /// Radius about the coordinate-wise median that defines the core (input units).
    pub core_radius: f64,
    /// Number of points in the core.
    pub core_points: usize,
}

/// Robust centroid and σ/√2 unit of `points`.
///
/// Errors: fewer than [`MIN_POINTS`] points, or a core that is a single point or a line.
pub fn robust_scale(points: &[Point3<f64>]) -> Result<RobustScale, PrepareError> {
    if points.len() < MIN_POINTS {
        return Err(PrepareError::TooFewPoints {
            got: points.len(),
            needed: MIN_POINTS,
        });
    }
    let median = coordinate_median(points).ok_or(PrepareError::Degenerate)?;
    let magnitude = points
        .iter()
        .map(|p| p.coords.amax())
        .fold(0.0_f64, f64::max);
    // Distances below this are rounding noise for coordinates of this magnitude.
    let eps = 1e-12 * (1.0 + magnitude);
    let dist: Vec<f64> = points.iter().map(|p| (p - median).norm()).collect();
    let mut positive: Vec<f64> = dist.iter().copied().filter(|d| *d > eps).collect();
    if positive.len() < 2 {
        return Err(PrepareError::Degenerate);
    }
    let rho = if positive.len() * 2 > dist.len() {
        let mut all = dist.clone();
        median_in_place(&mut all)
    } else {
        median_in_place(&mut positive)
    }
    .ok_or(PrepareError::Degenerate)?;
    let core_radius = ROBUST_RADIUS_FACTOR * rho;

    let mut sum = nalgebra::Vector3::zeros();
    let mut count = 0usize;
    for (p, d) in points.iter().zip(&dist) {
        if *d <= core_radius {
            sum += p.coords;
            count += 1;
        }
    }
    if count < MIN_POINTS {
        return Err(PrepareError::Degenerate);
    }
    let centroid = Point3::from(sum / count as f64);
    let mut cov = Matrix3::zeros();
    for (p, d) in points.iter().zip(&dist) {
        if *d <= core_radius {
            let c = p - centroid;
            cov += c * c.transpose();
        }
    }
    cov /= count as f64;
    let mut eig = SymmetricEigen::new(cov).eigenvalues.as_slice().to_vec();
    eig.sort_by(|a, b| b.total_cmp(a));
    let (l_max, l_mid) = (eig[0], eig[1]);
    let sigma = l_max.max(0.0).sqrt();
    if !sigma.is_finite() || sigma <= eps || l_mid <= COLLINEAR_RATIO * l_max {
        return Err(PrepareError::Degenerate);
    }
    Ok(RobustScale {
        centroid,
        sigma,
        unit: sigma / std::f64::consts::SQRT_2,
        core_radius,
        core_points: count,
    })
}

/// Deterministic uniform subsample of `0..n` without replacement: `min(n, max)` indices in
/// increasing order, chosen by a partial Fisher–Yates shuffle driven by `ChaCha8Rng(seed)`.
/// Returns `0..n` unchanged when `n <= max`. Memory is `O(max)` whatever `n` (the shuffle's
/// displaced entries are kept in a map), so huge inputs are cheap to subsample.
pub fn subsample_indices(n: usize, max: usize, seed: u64) -> Vec<usize> {
    if n <= max {
        return (0..n).collect();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // `moved[p]` is the value at position p of the virtual array 0..n, where it differs from p.
    let mut moved: std::collections::HashMap<usize, usize> =
        std::collections::HashMap::with_capacity(2 * max);
    let mut out = Vec::with_capacity(max);
    for i in 0..max {
        let j = rng.random_range(i..n);
        let at_i = moved.get(&i).copied().unwrap_or(i);
        let at_j = moved.get(&j).copied().unwrap_or(j);
        moved.insert(j, at_i);
        out.push(at_j);
    }
    out.sort_unstable();
    out
}

/// Prepares one cloud in its own frame: robust centroid and unit over all input points
/// ([`robust_scale`]), deterministic subsample to `opts.max_points` (input order kept), then PCA
/// normals over `opts.normal_neighbours` nearest neighbours *of the subsampled cloud*, oriented
/// toward each point's viewpoint (away from the robust centroid where the viewpoint is unknown).
///
/// Normals are computed after subsampling: the cost is then bounded by `max_points` whatever
/// the input size, and the neighbourhood scale is that of the cloud the matchers actually see
/// (both maps of a pair are subsampled to the same limit). Input normals, if any, are replaced.
pub fn prepare(cloud: &PointCloud, opts: &PrepareOptions) -> Result<Prepared, PrepareError> {
    let _span = tracing::info_span!("prepare", points = cloud.len()).entered();
    let scale = robust_scale(cloud.points())?;
    let keep = subsample_indices(cloud.len(), opts.max_points.max(MIN_POINTS), opts.seed);
    let sub = cloud.select(&keep);
    let index = KdIndex::new(sub.points());
    let normal_opts = NormalOptions {
        neighbours: opts.normal_neighbours.max(3),
        radius: None,
        centre: Some(scale.centroid),
    };
    let normals = {
        let _span = tracing::debug_span!("normals", points = sub.len()).entered();
        normals::estimate_normals_with(sub.points(), sub.viewpoints(), &index, &normal_opts)
    };
    let cloud = sub.with_normals(normals)?;
    Ok(Prepared {
        cloud,
        input_indices: keep,
        centroid: scale.centroid,
        unit: scale.unit,
    })
}

/// Normalises a pair. SE(3): both clouds with the source's unit (each centred on its own
/// centroid), so the normalised transform stays rigid; Sim(3): each with its own unit.
pub fn normalise_pair(
    source: &Prepared,
    target: &Prepared,
    mode: Mode,
) -> (Normalised, Normalised) {
    let (us, ut) = pair_units(mode, source.unit, target.unit);
    (source.normalise(us), target.normalise(ut))
}

/// A pair of prepared maps normalised together ([`normalise_pair`]): the frames in which one
/// registration's estimate, score and evidence are all measured. Made once per registration
/// and carried along, so that no later stage normalises the pair again.
pub struct NormalisedPair {
    pub source: Normalised,
    pub target: Normalised,
}

impl NormalisedPair {
    /// [`normalise_pair`] of `source` and `target` in `mode`.
    pub fn new(source: &Prepared, target: &Prepared, mode: Mode) -> Self {
        let (source, target) = normalise_pair(source, target, mode);
        Self { source, target }
    }

    /// A map-frame `target_from_source` between this pair's normalised frames
    /// ([`normalised_transform`]).
    pub fn transform(&self, map_target_from_source: &Sim3) -> Sim3 {
        normalised_transform(&self.source, &self.target, map_target_from_source)
    }
}

/// A map-frame `target_from_source` expressed between the pair's normalised frames,
/// `N_target ∘ T ∘ N_source⁻¹` (e.g. a ground truth, to compare with an estimate the
/// estimators return).
pub fn normalised_transform(
    source: &Normalised,
    target: &Normalised,
    map_target_from_source: &Sim3,
) -> Sim3 {
    target.normalised_from_map * *map_target_from_source * source.normalised_from_map.inverse()
}

/// The units (map units per normalised unit) of a pair's source and target normalisation: SE(3)
/// uses the source's unit for both, so the normalised transform stays rigid; Sim(3) each cloud's
/// own. Evaluation measures translation errors in the target's.
pub fn pair_units(mode: Mode, source_unit: f64, target_unit: f64) -> (f64, f64) {
    match mode {
        Mode::Se3 => (source_unit, source_unit),
        Mode::Sim3 => (source_unit, target_unit),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rand_distr::{Distribution, UnitSphere};

    fn box_cloud(n: usize, seed: u64) -> Vec<Point3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.random_range(-4.0..4.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-1.0..1.0),
                )
            })
            .collect()
    }

    fn plain_unit(points: &[Point3<f64>]) -> f64 {
        let (_, cov) = crate::geometry::cloud::moments(points).expect("points");
        SymmetricEigen::new(cov).eigenvalues.max().sqrt() / std::f64::consts::SQRT_2
    }

    #[test]
    fn unit_of_clean_cloud_matches_plain_sigma() {
        let pts = box_cloud(4000, 1);
        let r = robust_scale(&pts).unwrap();
        assert_eq!(r.core_points, pts.len(), "a clean box keeps every point");
        assert!((r.unit - plain_unit(&pts)).abs() < 1e-9);
        // Uniform on [-4, 4]: σ = 8/√12.
        assert!(
            (r.sigma - 8.0 / 12f64.sqrt()).abs() < 0.1,
            "sigma {}",
            r.sigma
        );
    }

    #[test]
    fn far_outliers_barely_move_the_unit() {
        let clean = box_cloud(4900, 2);
        let base = robust_scale(&clean).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut noisy = clean.clone();
        for _ in 0..100 {
            let dir: [f64; 3] = UnitSphere.sample(&mut rng);
            noisy.push(Point3::from(
                Vector3::from(dir) * 400.0 * rng.random_range(0.5..1.0),
            ));
        }
        let robust = robust_scale(&noisy).unwrap();
        let change = (robust.unit / base.unit - 1.0).abs();
        assert!(change < 0.05, "robust unit changed by {change}");
        assert!((robust.centroid - base.centroid).norm() < 0.05 * base.unit);
        let plain_change = plain_unit(&noisy) / plain_unit(&clean) - 1.0;
        assert!(
            plain_change > 2.0,
            "plain σ should explode, changed by {plain_change}"
        );
    }

    #[test]
    fn degenerate_clouds_are_errors() {
        let few = vec![Point3::origin(); 5];
        assert!(matches!(
            robust_scale(&few),
            Err(PrepareError::TooFewPoints { got: 5, .. })
        ));
        let same = vec![Point3::new(1.0, 2.0, 3.0); 50];
        assert!(matches!(robust_scale(&same), Err(PrepareError::Degenerate)));
        let line: Vec<_> = (0..50)
            .map(|i| Point3::new(i as f64, 2.0 * i as f64, 1.0))
            .collect();
        assert!(matches!(robust_scale(&line), Err(PrepareError::Degenerate)));
        let cloud = PointCloud::without_viewpoints(line).unwrap();
        assert!(matches!(
            prepare(&cloud, &PrepareOptions::default()),
            Err(PrepareError::Degenerate)
        ));
    }

    #[test]
    fn mostly_coincident_cloud_still_gets_a_finite_unit() {
        let mut pts = vec![Point3::origin(); 60];
        pts.extend(box_cloud(40, 4));
        let r = robust_scale(&pts).unwrap();
        assert!(r.unit.is_finite() && r.unit > 0.0);
    }

    #[test]
    fn subsample_is_deterministic_ordered_and_seeded() {
        let a = subsample_indices(1000, 100, 7);
        assert_eq!(a, subsample_indices(1000, 100, 7));
        assert_ne!(a, subsample_indices(1000, 100, 8));
        assert_eq!(a.len(), 100);
        assert!(a.windows(2).all(|w| w[0] < w[1]) && a[99] < 1000);
        assert_eq!(subsample_indices(10, 100, 0), (0..10).collect::<Vec<_>>());
        let mut distinct = subsample_indices(50, 49, 3);
        distinct.dedup();
        assert_eq!(distinct.len(), 49);
        // Roughly uniform: each half of the range gets about half of the picks.
        let low = subsample_indices(100_000, 10_000, 1)
            .iter()
            .filter(|&&i| i < 50_000)
            .count();
        assert!(
            (4_700..5_300).contains(&low),
            "{low} picks in the lower half"
        );
    }

    #[test]
    fn prepare_subsamples_and_normalises() {
        let pts = box_cloud(3000, 5);
        let vps = vec![Point3::new(0.0, 0.0, 50.0); pts.len()];
        let cloud = PointCloud::new(pts.clone(), vps, None).unwrap();
        let opts = PrepareOptions {
            max_points: 1000,
            ..Default::default()
        };
        let p = prepare(&cloud, &opts).unwrap();
        assert_eq!(p.cloud.len(), 1000);
        assert_eq!(p.input_indices.len(), 1000);
        for (k, &i) in p.input_indices.iter().enumerate() {
            assert_eq!(p.cloud.points()[k], pts[i]);
        }
        let normals = p.cloud.normals().unwrap();
        assert!(normals.iter().all(|n| (n.norm() - 1.0).abs() < 1e-9));

        let n = p.normalise(p.unit);
        assert_eq!(n.index.len(), 1000);
        for (xm, xn) in p.cloud.points().iter().zip(n.cloud.points()) {
            assert!(((xm - p.centroid) / p.unit - xn.coords).norm() < 1e-9);
        }
        assert_eq!(n.cloud.normals(), p.cloud.normals());
        // The normalised main-axis standard deviation is √2.
        let r = robust_scale(n.cloud.points()).unwrap();
        assert!(
            (r.sigma - std::f64::consts::SQRT_2).abs() < 0.05,
            "sigma {}",
            r.sigma
        );
        // Invalid units fall back to the map's own.
        let fallback = p.normalise(f64::NAN);
        assert_eq!(fallback.normalised_from_map, n.normalised_from_map);
    }

    #[test]
    fn se3_pair_uses_the_source_unit() {
        let a = PointCloud::without_viewpoints(box_cloud(500, 6)).unwrap();
        let b_pts: Vec<_> = box_cloud(500, 7)
            .iter()
            .map(|p| Point3::from(p.coords * 3.0))
            .collect();
        let b = PointCloud::without_viewpoints(b_pts).unwrap();
        let (pa, pb) = (
            prepare(&a, &Default::default()).unwrap(),
            prepare(&b, &Default::default()).unwrap(),
        );
        let (na, nb) = normalise_pair(&pa, &pb, Mode::Se3);
        assert_eq!(na.normalised_from_map.scale, nb.normalised_from_map.scale);
        let (_, nb) = normalise_pair(&pa, &pb, Mode::Sim3);
        assert!((nb.normalised_from_map.scale * pb.unit - 1.0).abs() < 1e-12);
    }
}
