//! Registration dataset generation from SfM reconstructions (the paper's Sec. 3).
//!
//! From one scene (a reconstruction with poses, keypoints and tracks) [`make_pairs`] builds
//! pairs of *partial reconstructions* with a known relative transform:
//!
//! 1. **Image subsets**, two kinds, equally weighted:
//!    * synthetic trajectories, Algorithm 1 ([`trajectory`]): nearest-neighbour walks under a
//!      randomly weighted sum of normalised rotation and centre distances, lengths in
//!      `[n_low, n_high]` (scaled down for small scenes, see [`trajectory::scaled_bounds`]);
//!    * random point sampling ([`partial::random_point_images`]): random scene points add the
//!      images observing them until `max_random_images` (scaled the same way).
//!
//!    Each *round* partitions a fresh pool of all images into disjoint subsets of one kind;
//!    `rounds` rounds are drawn per kind (at most `max_partials_per_kind` subsets).
//! 2. **Re-triangulation** ([`partial::retriangulate_subset`]): with the scene's fixed poses,
//!    every point seen by ≥ 2 images of the subset is triangulated again from those keypoints
//!    only ([`triangulate`]: DLT + reprojection-error and angle filters), so shared points
//!    differ between partials as real re-triangulations do. Subsets that keep fewer than
//!    `min_partial_points` points are dropped.
//! 3. **Pairs** ([`pairs::select_pairs`]): only between partials of the same kind with
//!    disjoint image sets, kept when the overlap of the supplementary
//!    (`metrics::overlap`, τ = `overlap_tau` in units of the source partial's robust σ/√2 from
//!    [`crate::registration::prepare::robust_scale`]) is at least `min_overlap`. Quotas: `⌈pairs_per_scene/2⌉`
//!    trajectory pairs and `⌊pairs_per_scene/2⌋` random-point pairs; a kind that has fewer
//!    qualifying pairs gives fewer (no filling from the other kind).
//! 4. **Frames**: source and target are each moved by an independent random similarity
//!    ([`pairs::random_frame`]: ZYX Euler angles uniform in [0, 2π]; Sim(3) scale log-uniform in
//!    `scale_range`, default [0.5, 2]; translation up to `translation_range` partial units), and
//!    the ground truth is `target_from_source = target_from_scene ∘ scene_from_source`.
//!
//! Everything is deterministic for `(scene, scene_name, options)`; the work is bounded
//! (rounds, partial and evaluation caps), so small or hard scenes return fewer pairs rather
//! than loop. [`export`] writes and reads the on-disk layout.

pub mod export;
pub mod fleet;
pub mod pairs;
pub mod partial;
pub mod synth;
pub mod trajectory;
pub mod triangulate;

use std::collections::BTreeMap;
use std::path::PathBuf;

use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::transform::{Mode, Sim3};
use crate::sfm::{CameraId, ImageId, Point3DId, Reconstruction};

pub use export::{read_pairs, write_pairs, PairOnDisk};
pub use partial::{retriangulate_subset, transform_reconstruction, PartialReconstruction};
pub use trajectory::Trajectory;
pub use triangulate::TriangulationOptions;

/// Which transform families the pairs are generated for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModeChoice {
    Se3,
    Sim3,
    /// Every selected pair twice, once per mode, with independent random frames.
    Both,
}

impl ModeChoice {
    pub fn modes(self) -> &'static [Mode] {
        match self {
            ModeChoice::Se3 => &[Mode::Se3],
            ModeChoice::Sim3 => &[Mode::Sim3],
            ModeChoice::Both => &[Mode::Se3, Mode::Sim3],
        }
    }
}

/// How a partial's image subset was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PartialKind {
    Trajectory,
    RandomPoints,
}

impl PartialKind {
    pub fn as_str(self) -> &'static str {
        match self {
            PartialKind::Trajectory => "trajectory",
            PartialKind::RandomPoints => "random_points",
        }
    }

    fn short(self) -> &'static str {
        match self {
            PartialKind::Trajectory => "traj",
            PartialKind::RandomPoints => "rand",
        }
    }
}

/// Options of [`make_pairs`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetOptions {
    /// Pairs per scene and mode, split between the kinds (default 20).
    pub pairs_per_scene: usize,
    /// Smallest overlap of a kept pair, in [0, 1] (default 0.3, as in the paper).
    pub min_overlap: f64,
    /// Overlap distance threshold in normalised units (default 0.1, as in the supplementary).
    pub overlap_tau: f64,
    pub mode: ModeChoice,
    /// Trajectory length bounds (default 75 and 300, as in the paper).
    pub n_low: usize,
    pub n_high: usize,
    /// Images of a random-point partial (default 200, as in the paper).
    pub max_random_images: usize,
    /// Partial sizes are clamped to this fraction of the scene's images (default 0.4).
    pub max_image_fraction: f64,
    /// Smallest image count of a partial (default 5).
    pub min_partial_images: usize,
    /// Smallest point count of a partial after re-triangulation (default 200).
    pub min_partial_points: usize,
    /// Rounds per kind; each partitions a fresh pool of all images (default 3).
    pub rounds: usize,
    /// Most partials per kind (default 40).
    pub max_partials_per_kind: usize,
    /// Most overlap evaluations per kind (default 2000).
    pub max_overlap_evaluations: usize,
    /// Sim(3) scale range, sampled log-uniformly (default (0.5, 2.0)).
    pub scale_range: (f64, f64),
    /// Translation of each random frame, per axis, in units of the partial's robust scale
    /// (default 2.0).
    pub translation_range: f64,
    pub triangulation: TriangulationOptions,
    pub seed: u64,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        Self {
            pairs_per_scene: 20,
            min_overlap: 0.3,
            overlap_tau: crate::geometry::pose_error::OVERLAP_TAU,
            mode: ModeChoice::Both,
            n_low: 75,
            n_high: 300,
            max_random_images: 200,
            max_image_fraction: 0.4,
            min_partial_images: 5,
            min_partial_points: 200,
            rounds: 3,
            max_partials_per_kind: 40,
            max_overlap_evaluations: 2000,
            scale_range: (0.5, 2.0),
            translation_range: 2.0,
            triangulation: TriangulationOptions::default(),
            seed: 0,
        }
    }
}

impl DatasetOptions {
    /// Checks ranges; the error names the offending option.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let bad = |m: String| Err(DatasetError::InvalidOptions(m));
        if !(0.0..=1.0).contains(&self.min_overlap) {
            return bad(format!("min_overlap {} is not in [0, 1]", self.min_overlap));
        }
        if !(self.overlap_tau.is_finite() && self.overlap_tau > 0.0) {
            return bad(format!("overlap_tau {} must be positive", self.overlap_tau));
        }
        if self.n_low < 2 || self.n_low > self.n_high {
            return bad(format!(
                "need 2 <= n_low <= n_high, got {} and {}",
                self.n_low, self.n_high
            ));
        }
        if self.max_random_images < 2 {
            return bad("max_random_images must be at least 2".into());
        }
        if !(self.max_image_fraction > 0.0 && self.max_image_fraction <= 1.0) {
            return bad(format!(
                "max_image_fraction {} is not in (0, 1]",
                self.max_image_fraction
            ));
        }
        let (lo, hi) = self.scale_range;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
            return bad(format!(
                "scale_range ({lo}, {hi}) must satisfy 0 < min <= max"
            ));
        }
        if !(self.translation_range.is_finite() && self.translation_range >= 0.0) {
            return bad("translation_range must be finite and non-negative".into());
        }
        let t = &self.triangulation;
        let error_ok = t.max_reprojection_error_px.is_finite() && t.max_reprojection_error_px > 0.0;
        if !error_ok || !t.min_triangulation_angle_deg.is_finite() {
            return bad("triangulation thresholds must be finite, the error positive".into());
        }
        Ok(())
    }
}

/// Why a dataset could not be generated, written or read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("invalid dataset options: {0}")]
    InvalidOptions(String),
    #[error("scene {scene:?} is too small: {reason}")]
    SceneTooSmall { scene: String, reason: String },
    #[error("image {0} is not in the scene")]
    UnknownImage(ImageId),
    #[error("image {image} uses camera {camera}, which is not in the scene")]
    UnknownCamera { image: ImageId, camera: CameraId },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("cannot write COLMAP model: {0}")]
    Format(#[from] crate::sfm::formats::FormatError),
    #[error("invalid pair {name:?}: {reason}")]
    InvalidPair { name: String, reason: String },
}

/// Ground truth of a pair, as stored in `gt.json` (see [`export`] for the file layout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "export::GroundTruthFile", into = "export::GroundTruthFile")]
pub struct GroundTruth {
    /// Maps the source partial's frame into the target partial's frame.
    pub target_from_source: Sim3,
    pub mode: Mode,
    /// Overlap of the two partials (computed in the scene frame, see the module docs).
    pub overlap: f64,
    pub scene: String,
    pub kind: PartialKind,
    /// Scene image ids of each partial (visiting order for trajectories, ascending otherwise).
    pub source_images: Vec<ImageId>,
    pub target_images: Vec<ImageId>,
    pub source_points: usize,
    pub target_points: usize,
}

/// A generated pair: both partials already moved into their random frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    /// Unique within a scene: `<scene>_<traj|rand>_<k>_<mode>`, filesystem-safe.
    pub name: String,
    pub source: Reconstruction,
    pub target: Reconstruction,
    pub gt: GroundTruth,
    /// For each point id of `source` (resp. `target`), the scene point it re-triangulates:
    /// equal values are ground-truth correspondences.
    pub source_scene_point_ids: BTreeMap<Point3DId, Point3DId>,
    pub target_scene_point_ids: BTreeMap<Point3DId, Point3DId>,
}

/// One re-triangulated partial in the scene frame, with what pair selection needs.
struct Built {
    kind: PartialKind,
    order: Vec<ImageId>,
    sorted: Vec<ImageId>,
    part: PartialReconstruction,
    points: Vec<Point3<f64>>,
    centroid: Point3<f64>,
    unit: f64,
}

/// Builds the pairs of one scene (see the module docs). `scene_name` names the pairs and seeds
/// the generator together with `opts.seed`.
///
/// Errors: invalid options; a scene with fewer than `2 · min_partial_images` posed images or no
/// points. A scene that simply yields no qualifying pair returns an empty list.
pub fn make_pairs(
    scene: &Reconstruction,
    scene_name: &str,
    opts: &DatasetOptions,
) -> Result<Vec<Pair>, DatasetError> {
    opts.validate()?;
    let _span = tracing::info_span!(
        "dataset::make_pairs",
        scene = scene_name,
        images = scene.images.len(),
        points = scene.points.len()
    )
    .entered();
    let poses = trajectory::image_poses(scene);
    let min_images = opts.min_partial_images.max(2);
    check_scene(scene, scene_name, poses.len(), min_images)?;
    let mut rng = ChaCha8Rng::seed_from_u64(mix(opts.seed, fnv1a(scene_name.as_bytes())));
    let specs = image_subsets(scene, &poses, min_images, opts, &mut rng);
    let built = retriangulate_all(scene, specs, opts)?;
    let selected = select_all(&built, opts, &mut rng);
    let out = frame_pairs(&built, selected, scene_name, opts, &mut rng);
    tracing::info!(
        scene = scene_name,
        pairs = out.len(),
        partials = built.len(),
        "dataset pairs"
    );
    Ok(out)
}

/// A scene must have `2 · min_images` posed images (two disjoint partials) and some points.
fn check_scene(
    scene: &Reconstruction,
    scene_name: &str,
    posed: usize,
    min_images: usize,
) -> Result<(), DatasetError> {
    if posed < 2 * min_images {
        return Err(DatasetError::SceneTooSmall {
            scene: scene_name.to_string(),
            reason: format!("{posed} posed images, need at least {}", 2 * min_images),
        });
    }
    if scene.points.is_empty() {
        return Err(DatasetError::SceneTooSmall {
            scene: scene_name.to_string(),
            reason: "no 3D points".into(),
        });
    }
    Ok(())
}

/// Step 1: image subsets, `opts.rounds` rounds of each kind (trajectories first), at most
/// `opts.max_partials_per_kind` per kind.
fn image_subsets(
    scene: &Reconstruction,
    poses: &[trajectory::ImagePose],
    min_images: usize,
    opts: &DatasetOptions,
    rng: &mut ChaCha8Rng,
) -> Vec<(PartialKind, Vec<ImageId>)> {
    let _s = tracing::debug_span!("subsets").entered();
    let mut specs: Vec<(PartialKind, Vec<ImageId>)> = Vec::new();
    let scales = trajectory::DistanceScales::from_poses(poses);
    let (lo, hi) = trajectory::scaled_bounds(
        poses.len(),
        opts.n_low,
        opts.n_high,
        opts.max_image_fraction,
        min_images,
    );
    let mut count = 0;
    for _ in 0..opts.rounds {
        for t in trajectory::trajectory_round(poses, &scales, lo, hi, rng) {
            if count < opts.max_partials_per_kind {
                specs.push((PartialKind::Trajectory, t.images));
                count += 1;
            }
        }
    }
    let frac = (opts.max_image_fraction * poses.len() as f64).floor() as usize;
    let target = opts.max_random_images.min(frac.max(min_images));
    let mut count = 0;
    for _ in 0..opts.rounds {
        for set in partial::random_point_round(scene, target, min_images, rng) {
            if count < opts.max_partials_per_kind {
                specs.push((PartialKind::RandomPoints, set));
                count += 1;
            }
        }
    }
    specs
}

/// Step 2: re-triangulates every subset from its own observations (in parallel); subsets with
/// fewer than `opts.min_partial_points` points, or without a robust scale, are dropped.
fn retriangulate_all(
    scene: &Reconstruction,
    specs: Vec<(PartialKind, Vec<ImageId>)>,
    opts: &DatasetOptions,
) -> Result<Vec<Built>, DatasetError> {
    let _s = tracing::debug_span!("retriangulate", partials = specs.len()).entered();
    let built: Vec<Option<Built>> = specs
        .into_par_iter()
        .map(|(kind, order)| -> Result<Option<Built>, DatasetError> {
            let part = partial::retriangulate_subset(scene, &order, &opts.triangulation)?;
            if part.reconstruction.points.len() < opts.min_partial_points.max(1) {
                return Ok(None);
            }
            let points: Vec<Point3<f64>> =
                part.reconstruction.points.values().map(|p| p.xyz).collect();
            let Ok(rs) = crate::registration::prepare::robust_scale(&points) else {
                return Ok(None);
            };
            let mut sorted = order.clone();
            sorted.sort_unstable();
            Ok(Some(Built {
                kind,
                order,
                sorted,
                part,
                points,
                centroid: rs.centroid,
                unit: rs.unit,
            }))
        })
        .collect::<Result<_, _>>()?;
    Ok(built.into_iter().flatten().collect())
}

/// Step 3: overlapping disjoint pairs, half of `opts.pairs_per_scene` per kind (trajectories
/// get the odd one).
fn select_all(
    built: &[Built],
    opts: &DatasetOptions,
    rng: &mut ChaCha8Rng,
) -> Vec<(PartialKind, pairs::Selected)> {
    let _s = tracing::debug_span!("select_pairs").entered();
    let summaries: Vec<pairs::PartialSummary> = built
        .iter()
        .map(|b| pairs::PartialSummary {
            images: &b.sorted,
            points: &b.points,
            unit: b.unit,
        })
        .collect();
    let quotas = [
        (PartialKind::Trajectory, opts.pairs_per_scene.div_ceil(2)),
        (PartialKind::RandomPoints, opts.pairs_per_scene / 2),
    ];
    let mut selected: Vec<(PartialKind, pairs::Selected)> = Vec::new();
    for (kind, quota) in quotas {
        let members: Vec<usize> = built
            .iter()
            .enumerate()
            .filter(|(_, b)| b.kind == kind)
            .map(|(i, _)| i)
            .collect();
        let sel = pairs::select_pairs(
            &summaries,
            &members,
            quota,
            opts.min_overlap,
            opts.overlap_tau,
            opts.max_overlap_evaluations,
            rng,
        );
        selected.extend(sel.into_iter().map(|s| (kind, s)));
    }
    selected
}

/// Step 4: each selected pair in each mode, both partials moved into random frames, with
/// ground truth.
fn frame_pairs(
    built: &[Built],
    selected: Vec<(PartialKind, pairs::Selected)>,
    scene_name: &str,
    opts: &DatasetOptions,
    rng: &mut ChaCha8Rng,
) -> Vec<Pair> {
    let safe_scene = sanitize(scene_name);
    let mut out = Vec::new();
    let mut per_kind: BTreeMap<&'static str, usize> = BTreeMap::new();
    for (kind, sel) in selected {
        let k = per_kind.entry(kind.short()).or_insert(0);
        let index = *k;
        *k += 1;
        let (s, t) = (&built[sel.source], &built[sel.target]);
        for &mode in opts.mode.modes() {
            let source_from_scene = pairs::random_frame(
                mode,
                &s.centroid,
                s.unit,
                opts.scale_range,
                opts.translation_range,
                rng,
            );
            let target_from_scene = pairs::random_frame(
                mode,
                &t.centroid,
                t.unit,
                opts.scale_range,
                opts.translation_range,
                rng,
            );
            let target_from_source = target_from_scene * source_from_scene.inverse();
            out.push(Pair {
                name: format!("{safe_scene}_{}_{index:03}_{}", kind.short(), mode.as_str()),
                source: transform_reconstruction(&s.part.reconstruction, &source_from_scene),
                target: transform_reconstruction(&t.part.reconstruction, &target_from_scene),
                gt: GroundTruth {
                    target_from_source,
                    mode,
                    overlap: sel.overlap,
                    scene: scene_name.to_string(),
                    kind,
                    source_images: s.order.clone(),
                    target_images: t.order.clone(),
                    source_points: s.points.len(),
                    target_points: t.points.len(),
                },
                source_scene_point_ids: s.part.scene_point_ids.clone(),
                target_scene_point_ids: t.part.scene_point_ids.clone(),
            });
        }
    }
    out
}

/// A filesystem-safe version of a name: ASCII letters, digits, '-' and '_' kept, anything
/// else replaced by '_'; empty names become "scene".
pub fn sanitize(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() {
        "scene".into()
    } else {
        s
    }
}

/// FNV-1a, a stable hash for seeding (std's hasher may change between releases).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// SplitMix64-style mixing of two seeds.
fn mix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::synth::{generate_scene, SynthOptions, SynthScene};
    use std::collections::BTreeSet;

    fn scene() -> SynthScene {
        generate_scene(
            &SynthOptions {
                num_images: 40,
                surface_samples: 4000,
                ..SynthOptions::small()
            },
            21,
        )
    }

    fn opts() -> DatasetOptions {
        DatasetOptions {
            pairs_per_scene: 6,
            min_overlap: 0.2,
            min_partial_points: 50,
            rounds: 2,
            seed: 4,
            ..DatasetOptions::default()
        }
    }

    #[test]
    fn pairs_are_disjoint_overlapping_and_gt_maps_shared_points() {
        let s = scene();
        let pairs = make_pairs(&s.reconstruction, "synth test", &opts()).expect("pairs");
        assert!(!pairs.is_empty());
        let mut kinds = BTreeSet::new();
        let mut names = BTreeSet::new();
        for p in &pairs {
            assert!(names.insert(p.name.clone()), "duplicate name {}", p.name);
            kinds.insert(p.gt.kind);
            let a: BTreeSet<ImageId> = p.gt.source_images.iter().copied().collect();
            let b: BTreeSet<ImageId> = p.gt.target_images.iter().copied().collect();
            assert!(a.is_disjoint(&b));
            assert_eq!(a, p.source.images.keys().copied().collect());
            assert!(p.gt.overlap >= 0.2 && p.gt.overlap <= 1.0);
            assert!(p.gt.target_from_source.is_valid());
            if p.gt.mode == Mode::Se3 {
                assert!((p.gt.target_from_source.scale - 1.0).abs() < 1e-12);
            }
            // Shared scene points: gt maps the source's re-triangulation onto the target's.
            let by_scene: BTreeMap<Point3DId, Point3DId> = p
                .target_scene_point_ids
                .iter()
                .map(|(t, s)| (*s, *t))
                .collect();
            let t_scale = p.gt.target_from_source.scale; // target frame units per source unit
            let mut errs = Vec::new();
            let mut identity_errs = Vec::new();
            for (sid, scene_id) in &p.source_scene_point_ids {
                let Some(tid) = by_scene.get(scene_id) else {
                    continue;
                };
                let xs = p.source.points[sid].xyz;
                let xt = p.target.points[tid].xyz;
                errs.push((p.gt.target_from_source.apply(&xs) - xt).norm() / t_scale);
                identity_errs.push((xs - xt).norm());
            }
            assert!(errs.len() >= 10, "{} shared points", errs.len());
            errs.sort_by(f64::total_cmp);
            let median = errs[errs.len() / 2];
            // Noise of 0.7 px at ~10-30 m with a ~900 px focal: centimetres to decimetres.
            assert!(median < 0.3, "median residual {median}");
            identity_errs.sort_by(f64::total_cmp);
            assert!(identity_errs[identity_errs.len() / 2] > 10.0 * median);
        }
        assert_eq!(kinds.len(), 2, "both kinds present");
    }

    #[test]
    fn deterministic_and_bounded() {
        let s = scene();
        let o = DatasetOptions {
            mode: ModeChoice::Sim3,
            ..opts()
        };
        let a = make_pairs(&s.reconstruction, "x", &o).expect("pairs");
        let b = make_pairs(&s.reconstruction, "x", &o).expect("pairs");
        assert_eq!(a, b);
        assert!(a.len() <= 6);
        assert!(a.iter().all(|p| p.gt.mode == Mode::Sim3));
        // Impossible overlap: terminates with no pairs.
        let none = make_pairs(
            &s.reconstruction,
            "x",
            &DatasetOptions {
                min_overlap: 1.0,
                ..o
            },
        )
        .expect("runs");
        assert!(none.is_empty());
    }

    #[test]
    fn rejects_bad_input() {
        let s = scene();
        let bad = DatasetOptions {
            min_overlap: 1.5,
            ..opts()
        };
        assert!(matches!(
            make_pairs(&s.reconstruction, "x", &bad),
            Err(DatasetError::InvalidOptions(_))
        ));
        let empty = Reconstruction::default();
        assert!(matches!(
            make_pairs(&empty, "x", &opts()),
            Err(DatasetError::SceneTooSmall { .. })
        ));
        assert_eq!(sanitize("a/b c"), "a_b_c");
        assert_eq!(sanitize(""), "scene");
    }
}
