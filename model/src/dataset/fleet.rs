//! Fleets of device maps: many short capture sessions of the same places, as XR headsets and
//! phones upload them.
//!
//! One place (a reconstruction) is cut into sessions by one round of nearest-neighbour walks
//! over its camera poses ([`trajectory::trajectory_round`]), so the sessions' image sets are
//! pairwise disjoint and each is a short, device-like walk (`min_images ..= max_images`
//! images). Each session is re-triangulated from its own observations only and moved into its
//! own random Sim(3) frame (`map_from_world`). The truth keeps every map's place and
//! `world_from_map` (the place's frame from the map's), and the two-way overlap of every pair
//! of maps of one place.
//!
//! On disk ([`write_fleet`], [`read_fleet`]):
//! ```text
//! OUT/truth.json          FleetTruth: maps (name, place, world_from_map, images, points)
//!                         and pairs (a, b, overlap) of maps of one place with overlap > 0
//! OUT/maps/<name>/        COLMAP model (binary, or text with --text), in the map's frame
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Point3, Rotation3, Vector3};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::partial::{retriangulate_subset, transform_reconstruction};
use super::triangulate::TriangulationOptions;
use super::{fnv1a, mix, pairs, sanitize, trajectory, DatasetError};
use crate::geometry::pose_error as metrics;
use crate::geometry::transform::{Mode, Sim3};
use crate::registration::gravity::{level_from_map, DeviceFrame};
use crate::sfm::formats::colmap;
use crate::sfm::{ImageId, Reconstruction};

/// Options of [`make_fleet`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FleetOptions {
    /// Images of one session, at least (default 4) ...
    pub min_images: usize,
    /// ... and at most (default 20).
    pub max_images: usize,
    /// Most maps kept per place, drawn at random from the round's sessions (default 12).
    pub maps_per_place: usize,
    /// Sessions re-triangulating fewer points are dropped (default 150).
    pub min_points: usize,
    /// Scale of each device frame, log-uniform in this range (default (0.2, 5.0)): devices
    /// measure in arbitrary units.
    pub scale_range: (f64, f64),
    /// Translation of each frame per axis, in units of the map's robust scale (default 5).
    pub translation_range: f64,
    /// Overlap distance threshold, in units of the mean robust scale of the two maps (default
    /// 0.1, the paper's τ).
    pub overlap_tau: f64,
    pub triangulation: TriangulationOptions,
    pub seed: u64,
    /// XR device frames instead of arbitrary Sim(3) ones ([`XrFrames`]); `None`: arbitrary.
    pub xr: Option<XrFrames>,
}

/// How XR devices frame their maps: gravity-aligned (`+y` up, as ARKit, ARCore, Quest and
/// HoloLens world frames), metric up to a drift, at a random yaw and position. Each map's
/// truth carries the hint such a device gives ([`MapTruth::device_frame`]): `+y` off by
/// `tilt_deg` about a random horizontal axis, metric.
///
/// A place's up is estimated from its cameras (the mean of their image-down axes points down,
/// as in hand-held and head-worn captures); its units are taken as metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct XrFrames {
    /// Angle between a map's hinted up and its true up (degrees; default 0.7).
    pub tilt_deg: f64,
    /// Standard deviation of a map's log scale against the place's units (default 0.01).
    pub scale_drift: f64,
}

impl Default for XrFrames {
    fn default() -> Self {
        Self {
            tilt_deg: 0.7,
            scale_drift: 0.01,
        }
    }
}

impl Default for FleetOptions {
    fn default() -> Self {
        Self {
            min_images: 4,
            max_images: 20,
            maps_per_place: 12,
            min_points: 150,
            scale_range: (0.2, 5.0),
            translation_range: 5.0,
            overlap_tau: metrics::OVERLAP_TAU,
            triangulation: TriangulationOptions::default(),
            seed: 0,
            xr: None,
        }
    }
}

impl FleetOptions {
    pub fn validate(&self) -> Result<(), DatasetError> {
        let bad = |m: String| Err(DatasetError::InvalidOptions(m));
        if self.min_images < 2 || self.min_images > self.max_images {
            return bad(format!(
                "need 2 <= min_images <= max_images, got {} and {}",
                self.min_images, self.max_images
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
        if !(self.overlap_tau.is_finite() && self.overlap_tau > 0.0) {
            return bad(format!("overlap_tau {} must be positive", self.overlap_tau));
        }
        Ok(())
    }
}

/// A re-triangulated session: its images, reconstruction (place frame), robust centroid and
/// unit.
type Session = (Vec<ImageId>, Reconstruction, Point3<f64>, f64);

/// One device map of a fleet.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetMap {
    pub truth: MapTruth,
    /// The session's reconstruction in the map's own frame.
    pub reconstruction: Reconstruction,
}

/// What is known about one map of a fleet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapTruth {
    /// Unique in the fleet: `<place>_<k>` (filesystem-safe).
    pub name: String,
    pub place: String,
    /// The place's frame from the map's frame (`x_world = s·R·x_map + t`).
    pub world_from_map: Sim3,
    /// Scene image ids of the session, in walking order.
    pub images: Vec<ImageId>,
    pub points: usize,
    /// The device frame an XR device would report for this map (fleets cut with
    /// [`FleetOptions::xr`]); `None` for maps in arbitrary frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device_frame: Option<DeviceFrame>,
}

/// The two-way overlap of two maps of one place ([`metrics::overlap`] in the place's frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairTruth {
    pub a: String,
    pub b: String,
    pub overlap: f64,
}

/// The truth file of a fleet.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FleetTruth {
    pub maps: Vec<MapTruth>,
    /// Pairs of maps of one place whose overlap is above 0.
    pub pairs: Vec<PairTruth>,
}

impl FleetTruth {
    /// The overlap of two maps (0 for maps of different places or none listed).
    pub fn overlap(&self, a: &str, b: &str) -> f64 {
        self.pairs
            .iter()
            .find(|p| (p.a == a && p.b == b) || (p.a == b && p.b == a))
            .map_or(0.0, |p| p.overlap)
    }
}

/// Cuts one place into device maps (see the module docs). Deterministic for a given place name
/// and `opts.seed`. A place too small for two sessions gives an empty list.
pub fn make_fleet(
    scene: &Reconstruction,
    place: &str,
    opts: &FleetOptions,
) -> Result<Vec<FleetMap>, DatasetError> {
    opts.validate()?;
    let _span =
        tracing::info_span!("dataset::make_fleet", place, images = scene.images.len()).entered();
    let mut rng = ChaCha8Rng::seed_from_u64(mix(opts.seed, fnv1a(place.as_bytes()) ^ 0xf1ee7));
    let poses = trajectory::image_poses(scene);
    if poses.len() < 2 * opts.min_images {
        return Ok(Vec::new());
    }
    let scales = trajectory::DistanceScales::from_poses(&poses);
    let mut sessions: Vec<Vec<ImageId>> =
        trajectory::trajectory_round(&poses, &scales, opts.min_images, opts.max_images, &mut rng)
            .into_iter()
            .map(|t| t.images)
            .collect();
    sessions.shuffle(&mut rng);
    let built: Vec<Option<Session>> = sessions
        .into_par_iter()
        .map(|images| {
            let part = retriangulate_subset(scene, &images, &opts.triangulation)?;
            if part.reconstruction.points.len() < opts.min_points.max(3) {
                return Ok(None);
            }
            let points: Vec<Point3<f64>> =
                part.reconstruction.points.values().map(|p| p.xyz).collect();
            let Ok(rs) = crate::registration::prepare::robust_scale(&points) else {
                return Ok(None);
            };
            Ok(Some((images, part.reconstruction, rs.centroid, rs.unit)))
        })
        .collect::<Result<_, DatasetError>>()?;
    let safe = sanitize(place);
    let up = scene_up(&poses);
    let mut out = Vec::new();
    for (images, rec, centroid, unit) in built.into_iter().flatten() {
        if out.len() >= opts.maps_per_place {
            break;
        }
        let (map_from_world, device_frame) = match &opts.xr {
            None => (
                pairs::random_frame(
                    Mode::Sim3,
                    &centroid,
                    unit,
                    opts.scale_range,
                    opts.translation_range,
                    &mut rng,
                ),
                None,
            ),
            Some(xr) => {
                let (frame, hint) = xr_frame(xr, &up, &centroid, unit, opts, &mut rng);
                (frame, Some(hint))
            }
        };
        let points = rec.points.len();
        out.push(FleetMap {
            truth: MapTruth {
                name: format!("{safe}_{:02}", out.len()),
                place: place.to_string(),
                world_from_map: map_from_world.inverse(),
                images,
                points,
                device_frame,
            },
            reconstruction: transform_reconstruction(&rec, &map_from_world),
        });
    }
    Ok(out)
}

/// A place's up (world frame, unit): opposite to the mean of its cameras' image-down (`+y`)
/// axes; `+z` when they cancel out.
fn scene_up(poses: &[trajectory::ImagePose]) -> Vector3<f64> {
    let down: Vector3<f64> = poses
        .iter()
        .map(|p| p.rotation.inverse() * Vector3::y())
        .sum();
    if down.norm() > 1e-9 {
        -down.normalize()
    } else {
        Vector3::z()
    }
}

/// An XR device's `map_from_world` (`+y` up, a random yaw, a scale within the drift, a random
/// offset of up to `translation_range` units of the session) and the hint it reports.
fn xr_frame(
    xr: &XrFrames,
    up: &Vector3<f64>,
    centroid: &Point3<f64>,
    unit: f64,
    opts: &FleetOptions,
    rng: &mut ChaCha8Rng,
) -> (Sim3, DeviceFrame) {
    use rand::Rng;
    let two_pi = 2.0 * std::f64::consts::PI;
    let y_from_z = Rotation3::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2);
    let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), rng.random_range(0.0..two_pi));
    let rotation = y_from_z * yaw * level_from_map(up);
    let drift: f64 = match rand_distr::Normal::new(0.0, xr.scale_drift) {
        Ok(normal) if xr.scale_drift > 0.0 => rand_distr::Distribution::sample(&normal, rng),
        _ => 0.0,
    };
    let scale = drift.exp();
    let tr = opts.translation_range.abs();
    let v = Vector3::from_fn(|_, _| {
        if tr > 0.0 {
            rng.random_range(-tr..=tr)
        } else {
            0.0
        }
    });
    let translation = scale * (v * unit - rotation * centroid.coords);
    let axis = rng.random_range(0.0..two_pi);
    let tilt = Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(Vector3::new(axis.cos(), 0.0, axis.sin())),
        xr.tilt_deg.to_radians(),
    );
    let hinted = tilt * Vector3::y();
    let hint = DeviceFrame::new([hinted.x, hinted.y, hinted.z], true, 0.0, 0.0)
        .unwrap_or_else(|_| unreachable_frame());
    (Sim3::new(scale, rotation, translation), hint)
}

/// The `+y` frame (never needed: a rotated unit vector is a valid up).
fn unreachable_frame() -> DeviceFrame {
    DeviceFrame {
        up: Vector3::y(),
        metric: true,
        up_accuracy_deg: crate::registration::gravity::DEFAULT_UP_ACCURACY_DEG,
        scale_accuracy: crate::registration::gravity::DEFAULT_SCALE_ACCURACY,
    }
}

/// The truth of a fleet: every map's entry and the overlap of every pair of one place.
pub fn fleet_truth(maps: &[FleetMap], tau: f64) -> FleetTruth {
    let world: Vec<(Vec<Point3<f64>>, f64)> = maps
        .par_iter()
        .map(|m| {
            let t = &m.truth.world_from_map;
            let pts: Vec<Point3<f64>> = m
                .reconstruction
                .points
                .values()
                .map(|p| t.apply(&p.xyz))
                .collect();
            let unit = crate::registration::prepare::robust_scale(&pts).map_or(1.0, |r| r.unit);
            (pts, unit)
        })
        .collect();
    let mut candidates = Vec::new();
    for i in 0..maps.len() {
        for j in i + 1..maps.len() {
            if maps[i].truth.place == maps[j].truth.place {
                candidates.push((i, j));
            }
        }
    }
    let pairs: Vec<PairTruth> = candidates
        .par_iter()
        .filter_map(|&(i, j)| {
            let radius = tau * 0.5 * (world[i].1 + world[j].1);
            let overlap = metrics::overlap(&world[i].0, &world[j].0, radius);
            (overlap > 0.0).then(|| PairTruth {
                a: maps[i].truth.name.clone(),
                b: maps[j].truth.name.clone(),
                overlap,
            })
        })
        .collect();
    FleetTruth {
        maps: maps.iter().map(|m| m.truth.clone()).collect(),
        pairs,
    }
}

/// File name of the truth.
pub const TRUTH_FILE: &str = "truth.json";

/// Writes the maps (COLMAP binary, or text) and `truth.json` under `out`.
pub fn write_fleet(
    out: &Path,
    maps: &[FleetMap],
    truth: &FleetTruth,
    text: bool,
) -> Result<(), DatasetError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DatasetError::Io { path, source }
    };
    std::fs::create_dir_all(out).map_err(io(out))?;
    for m in maps {
        let dir = out.join("maps").join(&m.truth.name);
        if text {
            colmap::write_text(&m.reconstruction, &dir)?;
        } else {
            colmap::write_binary(&m.reconstruction, &dir)?;
        }
    }
    let path = out.join(TRUTH_FILE);
    let json = serde_json::to_string_pretty(truth).map_err(|source| DatasetError::Json {
        path: path.clone(),
        source,
    })?;
    std::fs::write(&path, json).map_err(io(&path))
}

/// Reads `dir/truth.json` and the folder of each map (`dir/maps/<name>`), in the truth's order.
pub fn read_fleet(dir: &Path) -> Result<(FleetTruth, Vec<PathBuf>), DatasetError> {
    let path = dir.join(TRUTH_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| DatasetError::Io {
        path: path.clone(),
        source,
    })?;
    let truth: FleetTruth =
        serde_json::from_str(&text).map_err(|source| DatasetError::Json { path, source })?;
    let mut seen = BTreeMap::new();
    for m in &truth.maps {
        if seen.insert(m.name.clone(), ()).is_some() || sanitize(&m.name) != m.name {
            return Err(DatasetError::InvalidPair {
                name: m.name.clone(),
                reason: "map names must be unique folder names".into(),
            });
        }
    }
    let dirs = truth
        .maps
        .iter()
        .map(|m| dir.join("maps").join(&m.name))
        .collect();
    Ok((truth, dirs))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::synth::{generate_scene, SynthOptions};
    use std::collections::BTreeSet;

    fn scene() -> Reconstruction {
        generate_scene(
            &SynthOptions {
                num_images: 48,
                surface_samples: 5000,
                ..SynthOptions::small()
            },
            5,
        )
        .reconstruction
    }

    #[test]
    fn sessions_are_disjoint_short_and_in_their_own_frames() {
        let scene = scene();
        let opts = FleetOptions {
            min_points: 50,
            ..FleetOptions::default()
        };
        let maps = make_fleet(&scene, "place a", &opts).expect("fleet");
        assert!(maps.len() >= 3, "{} maps", maps.len());
        let mut seen = BTreeSet::new();
        for m in &maps {
            let n = m.truth.images.len();
            assert!((4..=20).contains(&n), "{n} images");
            for id in &m.truth.images {
                assert!(seen.insert(*id), "image {id} in two maps");
            }
            assert_eq!(m.truth.place, "place a");
            assert!(m.truth.name.starts_with("place_a_"));
            // world_from_map carries the map's points back onto the scene's geometry: each
            // re-triangulated point lies near the scene point of the same track.
            let back: Vec<Point3<f64>> = m
                .reconstruction
                .points
                .values()
                .map(|p| m.truth.world_from_map.apply(&p.xyz))
                .collect();
            let scene_pts: Vec<Point3<f64>> = scene.points.values().map(|p| p.xyz).collect();
            let unit = crate::registration::prepare::robust_scale(&back)
                .unwrap()
                .unit;
            let ov = metrics::overlap(&back, &scene_pts, 0.1 * unit);
            assert!(ov > 0.0, "{}: {ov}", m.truth.name);
            let near = crate::geometry::spatial::KdIndex::new(&scene_pts);
            let close = back
                .iter()
                .filter(|p| near.nearest_within(p, 0.05 * unit).is_some())
                .count();
            assert!(close * 10 >= back.len() * 9, "{close} of {}", back.len());
        }
        let again = make_fleet(&scene, "place a", &opts).expect("fleet");
        assert_eq!(again, maps, "deterministic");
        let truth = fleet_truth(&maps, opts.overlap_tau);
        assert!(!truth.pairs.is_empty());
        assert!(truth
            .pairs
            .iter()
            .all(|p| p.overlap > 0.0 && p.overlap <= 1.0));
        let dir = tempfile::tempdir().unwrap();
        write_fleet(dir.path(), &maps, &truth, false).unwrap();
        let (read, dirs) = read_fleet(dir.path()).unwrap();
        // JSON keeps the numbers to the last bit or two.
        assert_eq!(read.pairs.len(), truth.pairs.len());
        for (r, t) in read.maps.iter().zip(&truth.maps) {
            assert_eq!(
                (&r.name, &r.place, &r.images),
                (&t.name, &t.place, &t.images)
            );
            let d = r.world_from_map.matrix() - t.world_from_map.matrix();
            assert!(d.abs().max() < 1e-9, "{}", r.name);
        }
        assert_eq!(
            colmap::read_model(&dirs[0]).unwrap(),
            maps[0].reconstruction
        );
    }
}
