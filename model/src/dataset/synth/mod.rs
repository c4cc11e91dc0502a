//! Synthetic SfM scenes, so that tests and CI need no external data.
//!
//! A scene is procedural: boxes with window-grid facades and roofs (buildings), a textured
//! ground plane, a few vertical cylinders and spheres. Feature locations are sampled on the
//! surfaces with uneven density (texture-driven rejection plus Gaussian clusters). Cameras move
//! along a path — a loop around a block of buildings ([`Layout::Loop`]), a walk down a street
//! lined with buildings ([`Layout::Street`]) or an arc in front of one monument
//! ([`Layout::Landmark`]) — and look at the geometry. A feature is observed
//! by a camera when it is in front of it, within `max_range`, projects inside the image, is not
//! seen at a grazing angle and the ray to it is not blocked by a solid. Observed pixels get
//! Gaussian noise; features observed by at least two images are triangulated from the noisy
//! keypoints with [`crate::dataset::triangulate`] (same thresholds as the dataset pipeline),
//! so each stored `xyz` is a *triangulated* position, not the true one (the true positions are
//! available from [`generate_scene`]).
//!
//! Units and frames: metres, world z up, ground at z = 0; poses are COLMAP `cam_from_world`.
//! Output invariants: every point has ≥ 2 observations in distinct images, every track element
//! names an existing image and keypoint whose `point3d_id` is that point, and keypoints of
//! features that were not triangulated (or clutter) have `point3d_id = None`.
//! Deterministic for a given `(options, seed)`, independent of the rayon thread count.

mod geometry;
mod path;

use std::collections::BTreeMap;
use std::f64::consts::PI;

use nalgebra::{Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::triangulate::{triangulate_track, TriangulatedTrack, TriangulationOptions};
use crate::sfm::camera::{self, CameraModel};
use crate::sfm::{Camera, Image, Keypoint, Point3D, Point3DId, Reconstruction, TrackElement};

use geometry::{Sample, World};

/// Where the buildings stand and how the cameras move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// Buildings in a disc of radius `scene_extent`; cameras on an ellipse around them, looking
    /// inward at random points of the block.
    Loop,
    /// A street along x of half length `scene_extent`, buildings on both sides; cameras walk
    /// down the middle, looking alternately forward-left and forward-right.
    Street,
    /// One monument of size ~`scene_extent` — a main block with wings, a colonnade in front
    /// (`num_cylinders` + 2 columns) and domes on the roof (`num_spheres`) — photographed from
    /// an arc of 60–200° in front of its facade at varying distances and heights, like the
    /// tourist photos of a MegaDepth landmark. The facade faces −y.
    Landmark,
}

impl std::str::FromStr for Layout {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "loop" => Ok(Layout::Loop),
            "street" => Ok(Layout::Street),
            "landmark" => Ok(Layout::Landmark),
            other => Err(format!(
                "unknown layout {other:?} (expected loop, street or landmark)"
            )),
        }
    }
}

/// Intrinsic model of the synthetic cameras (COLMAP PINHOLE or SIMPLE_RADIAL).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Intrinsics {
    Pinhole,
    /// SIMPLE_RADIAL with radial coefficient `k`.
    SimpleRadial {
        k: f64,
    },
}

/// Options of [`generate`]. Lengths in metres, angles in degrees, noise in pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthOptions {
    pub layout: Layout,
    pub num_images: usize,
    pub num_buildings: usize,
    pub num_cylinders: usize,
    pub num_spheres: usize,
    /// Radius of the building disc ([`Layout::Loop`]) or street half length ([`Layout::Street`]).
    pub scene_extent: f64,
    pub intrinsics: Intrinsics,
    pub width: u64,
    pub height: u64,
    /// Focal length in pixels.
    pub focal_px: f64,
    /// One camera shared by all images (a single device), or one per image with ±5 % focal.
    pub shared_camera: bool,
    /// Height of the camera path above the ground.
    pub camera_height: f64,
    /// Uniform random yaw added to each look direction, ± this many degrees.
    pub look_jitter_deg: f64,
    /// Candidate feature locations drawn on the surfaces (before visibility).
    pub surface_samples: usize,
    /// Fraction of the candidates drawn in clusters.
    pub cluster_fraction: f64,
    /// Number of clusters.
    pub clusters: usize,
    /// Standard deviation of the Gaussian keypoint noise, per axis.
    pub pixel_noise_px: f64,
    /// Farthest distance at which a feature is detected.
    pub max_range: f64,
    /// Largest angle between a surface normal and the direction to the camera.
    pub max_incidence_deg: f64,
    /// Random keypoints per image that observe no 3D point (detector clutter).
    pub unmatched_keypoints_per_image: usize,
    /// Thresholds used when triangulating the noisy observations.
    pub triangulation: TriangulationOptions,
    /// [`Layout::Street`]: every building of one size, at one spacing (a repeated structure,
    /// where a map matches many places along the street); the size and spacing are drawn once
    /// per street.
    pub repeated: bool,
}

impl Default for SynthOptions {
    /// ~120 images and ~10–20k points (a loop around 7 buildings).
    fn default() -> Self {
        Self {
            layout: Layout::Loop,
            num_images: 120,
            num_buildings: 7,
            num_cylinders: 3,
            num_spheres: 2,
            scene_extent: 22.0,
            intrinsics: Intrinsics::Pinhole,
            width: 1024,
            height: 768,
            focal_px: 900.0,
            shared_camera: true,
            camera_height: 1.7,
            look_jitter_deg: 8.0,
            surface_samples: 27_000,
            cluster_fraction: 0.3,
            clusters: 40,
            pixel_noise_px: 0.7,
            max_range: 60.0,
            max_incidence_deg: 80.0,
            unmatched_keypoints_per_image: 40,
            triangulation: TriangulationOptions::default(),
            repeated: false,
        }
    }
}

impl SynthOptions {
    /// A small scene for fast tests: ~30 images, ~1–2k points.
    pub fn small() -> Self {
        Self {
            num_images: 30,
            num_buildings: 3,
            num_cylinders: 1,
            num_spheres: 1,
            scene_extent: 12.0,
            surface_samples: 3_000,
            clusters: 8,
            unmatched_keypoints_per_image: 10,
            ..Self::default()
        }
    }
}

/// Scenes made to fool geometric registration: where different places look alike.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fooling {
    /// A street of identical buildings at one spacing (repeated structure).
    Repeated,
    /// Ground only, with a few low solids: nearly planar.
    Planar,
}

impl SynthOptions {
    /// A scene of the `kind` that fools registration, its sizes drawn from `seed`.
    pub fn fooling(kind: Fooling, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, 0x00f0_0115));
        let base = Self {
            num_images: rng.random_range(60..=100),
            surface_samples: 15_000,
            look_jitter_deg: rng.random_range(3.0..10.0),
            ..Self::default()
        };
        match kind {
            Fooling::Repeated => Self {
                layout: Layout::Street,
                num_buildings: 10,
                num_cylinders: 0,
                num_spheres: 0,
                scene_extent: rng.random_range(25.0..35.0),
                repeated: true,
                ..base
            },
            Fooling::Planar => Self {
                layout: Layout::Loop,
                num_buildings: 0,
                num_cylinders: rng.random_range(0..=1),
                num_spheres: 1,
                scene_extent: rng.random_range(10.0..20.0),
                ..base
            },
        }
    }

    /// Default-sized options with the scene's shape drawn from `seed` (for training data with
    /// more variety than one preset): layout (loop or street), number of images (40–150) and
    /// solids, extent (8–35 m), focal length (500–1200 px), camera height (1–3 m), look jitter,
    /// surface samples (10–30k), clustering, keypoint noise (0.3–1.5 px) and detection range.
    /// Deterministic: equal seeds give equal options.
    pub fn varied(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, 0x000a_11ed));
        let base = Self::default();
        Self {
            layout: if rng.random_bool(0.5) {
                Layout::Loop
            } else {
                Layout::Street
            },
            num_images: rng.random_range(40..=150),
            num_buildings: rng.random_range(2..=10),
            num_cylinders: rng.random_range(0..=5),
            num_spheres: rng.random_range(0..=3),
            scene_extent: rng.random_range(8.0..35.0),
            focal_px: rng.random_range(500.0..1200.0),
            camera_height: rng.random_range(1.0..3.0),
            look_jitter_deg: rng.random_range(3.0..15.0),
            surface_samples: rng.random_range(10_000..=30_000),
            cluster_fraction: rng.random_range(0.0..0.6),
            clusters: rng.random_range(10..=60),
            pixel_noise_px: rng.random_range(0.3..1.5),
            max_range: rng.random_range(30.0..80.0),
            ..base
        }
    }
}

/// A generated scene with the noise-free feature positions.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthScene {
    pub reconstruction: Reconstruction,
    /// True (noise-free) position of every stored point, keyed by point id.
    pub true_points: BTreeMap<Point3DId, Point3<f64>>,
}

/// Generates a synthetic reconstruction (see the module docs). Never panics; degenerate
/// options (no images, no samples) give a reconstruction with fewer or no points.
pub fn generate(opts: &SynthOptions, seed: u64) -> Reconstruction {
    generate_scene(opts, seed).reconstruction
}

/// Like [`generate`], also returning the true point positions.
pub fn generate_scene(opts: &SynthOptions, seed: u64) -> SynthScene {
    let _span = tracing::info_span!("synth::generate", images = opts.num_images, seed).entered();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (world, poses) = match opts.layout {
        Layout::Loop => loop_layout(opts, &mut rng),
        Layout::Street => street_layout(opts, &mut rng),
        Layout::Landmark => landmark_layout(opts, &mut rng),
    };
    let samples = world.sample(
        opts.surface_samples,
        opts.cluster_fraction,
        opts.clusters,
        &mut rng,
    );

    let cameras = make_cameras(opts, poses.len(), &mut rng);
    let mut images = make_images(opts, &poses);
    let observations = observe_all(opts, seed, &world, &samples, &cameras, &images);
    let tracks = add_keypoints(
        opts,
        seed,
        samples.len(),
        &cameras,
        &mut images,
        &observations,
    );

    let image_index: BTreeMap<u32, usize> = images
        .iter()
        .enumerate()
        .map(|(i, im)| (im.id, i))
        .collect();
    let triangulated = triangulate_all(opts, &cameras, &images, &image_index, &tracks);
    let (points, true_points) = store_points(triangulated, &samples, &image_index, &mut images);

    let reconstruction = Reconstruction {
        cameras,
        images: images.into_iter().map(|im| (im.id, im)).collect(),
        points,
    };
    SynthScene {
        reconstruction,
        true_points,
    }
}

/// One image per pose (`cam_from_world`), ids and frame names from 1, without keypoints.
fn make_images(opts: &SynthOptions, poses: &[Pose]) -> Vec<Image> {
    poses
        .iter()
        .enumerate()
        .map(|(i, (q, t))| Image {
            id: i as u32 + 1,
            rotation: *q,
            translation: *t,
            camera_id: if opts.shared_camera { 1 } else { i as u32 + 1 },
            name: format!("frame_{:06}.png", i + 1),
            keypoints: Vec::new(),
        })
        .collect()
}

/// Visibility and noisy observations (sample index, pixel) of every image, in image order;
/// one independent RNG stream per image, so the result does not depend on the thread count.
fn observe_all(
    opts: &SynthOptions,
    seed: u64,
    world: &World,
    samples: &[Sample],
    cameras: &BTreeMap<u32, Camera>,
    images: &[Image],
) -> Vec<Vec<(u32, Point2<f64>)>> {
    images
        .par_iter()
        .map(|im| {
            // Every image's camera was created above; a missing one would observe nothing.
            let Some(cam) = cameras.get(&im.camera_id) else {
                return Vec::new();
            };
            let mut img_rng = ChaCha8Rng::seed_from_u64(mix(seed, u64::from(im.id)));
            observe(opts, world, samples, cam, im, &mut img_rng)
        })
        .collect()
}

/// Fills each image's keypoints: its observations (sample order), then clutter drawn
/// uniformly over the image (pixels, one RNG stream per image). Returns the track of each of
/// the `num_samples` samples, `point3d_id` still unset.
fn add_keypoints(
    opts: &SynthOptions,
    seed: u64,
    num_samples: usize,
    cameras: &BTreeMap<u32, Camera>,
    images: &mut [Image],
    observations: &[Vec<(u32, Point2<f64>)>],
) -> Vec<Vec<TrackElement>> {
    let mut tracks: Vec<Vec<TrackElement>> = vec![Vec::new(); num_samples];
    for (im, obs) in images.iter_mut().zip(observations) {
        let (w, h) = cameras
            .get(&im.camera_id)
            .map_or((1, 1), |c| (c.width, c.height));
        let mut img_rng = ChaCha8Rng::seed_from_u64(mix(seed ^ 0x5eed, u64::from(im.id)));
        im.keypoints
            .reserve(obs.len() + opts.unmatched_keypoints_per_image);
        for (j, xy) in obs {
            tracks[*j as usize].push(TrackElement {
                image_id: im.id,
                keypoint_index: im.keypoints.len() as u32,
            });
            im.keypoints.push(Keypoint {
                xy: *xy,
                point3d_id: None,
            });
        }
        for _ in 0..opts.unmatched_keypoints_per_image {
            let xy = Point2::new(
                img_rng.random_range(0.0..w.max(1) as f64),
                img_rng.random_range(0.0..h.max(1) as f64),
            );
            im.keypoints.push(Keypoint {
                xy,
                point3d_id: None,
            });
        }
    }
    tracks
}

/// Triangulates every track seen in at least two images from its noisy keypoints (`None` for
/// the others and those the triangulation thresholds reject), indexed like `tracks`.
fn triangulate_all(
    opts: &SynthOptions,
    cameras: &BTreeMap<u32, Camera>,
    images: &[Image],
    image_index: &BTreeMap<u32, usize>,
    tracks: &[Vec<TrackElement>],
) -> Vec<Option<TriangulatedTrack>> {
    tracks
        .par_iter()
        .map(|track| {
            if track.len() < 2 {
                return None;
            }
            let lookup = |id: u32| {
                let im = &images[*image_index.get(&id)?];
                Some((im, cameras.get(&im.camera_id)?))
            };
            triangulate_track(track, lookup, &opts.triangulation)
        })
        .collect()
}

/// Turns the triangulated tracks into points with ids from 1 (in sample order), sets the
/// `point3d_id` of their keypoints, and returns the points with the true (noise-free, metres)
/// position of each.
fn store_points(
    triangulated: Vec<Option<TriangulatedTrack>>,
    samples: &[Sample],
    image_index: &BTreeMap<u32, usize>,
    images: &mut [Image],
) -> (
    BTreeMap<Point3DId, Point3D>,
    BTreeMap<Point3DId, Point3<f64>>,
) {
    let mut points = BTreeMap::new();
    let mut true_points = BTreeMap::new();
    let mut next_id: Point3DId = 1;
    for (j, tri) in triangulated.into_iter().enumerate() {
        let Some(TriangulatedTrack {
            xyz,
            track,
            mean_error_px: error,
        }) = tri
        else {
            continue;
        };
        let id = next_id;
        next_id += 1;
        for te in &track {
            if let Some(&i) = image_index.get(&te.image_id) {
                if let Some(kp) = images[i].keypoints.get_mut(te.keypoint_index as usize) {
                    kp.point3d_id = Some(id);
                }
            }
        }
        points.insert(
            id,
            Point3D {
                id,
                xyz,
                rgb: samples[j].rgb,
                error,
                track,
            },
        );
        true_points.insert(id, samples[j].p);
    }
    (points, true_points)
}

/// The observations of one image: (sample index, noisy pixel).
fn observe(
    opts: &SynthOptions,
    world: &World,
    samples: &[Sample],
    cam: &Camera,
    im: &Image,
    rng: &mut ChaCha8Rng,
) -> Vec<(u32, Point2<f64>)> {
    let centre = im.centre().coords;
    let cos_inc = opts.max_incidence_deg.to_radians().cos();
    let noise = Normal::new(0.0, opts.pixel_noise_px.max(0.0)).ok();
    let (w, h) = (cam.width as f64, cam.height as f64);
    let mut out = Vec::new();
    for (j, s) in samples.iter().enumerate() {
        let to_cam = centre - s.p.coords;
        let dist = to_cam.norm();
        if !(dist > 1e-6 && dist <= opts.max_range) || s.normal.dot(&to_cam) < cos_inc * dist {
            continue;
        }
        let p_cam = im.to_camera(&s.p);
        if p_cam.z <= 0.05 {
            continue;
        }
        let Some(px) = camera::project(cam.model, &cam.params, &p_cam) else {
            continue;
        };
        if !(px.x >= 0.0 && px.x < w && px.y >= 0.0 && px.y < h) {
            continue;
        }
        if world.occluded(&centre, &s.p.coords) {
            continue;
        }
        let xy = match noise {
            Some(n) if opts.pixel_noise_px > 0.0 => {
                Point2::new(px.x + n.sample(rng), px.y + n.sample(rng))
            }
            _ => px,
        };
        if xy.x >= 0.0 && xy.x < w && xy.y >= 0.0 && xy.y < h {
            out.push((j as u32, xy));
        }
    }
    out
}

fn make_cameras(opts: &SynthOptions, n: usize, rng: &mut ChaCha8Rng) -> BTreeMap<u32, Camera> {
    let (cx, cy) = (opts.width as f64 / 2.0, opts.height as f64 / 2.0);
    let make = |id: u32, f: f64| {
        let (model, params) = match opts.intrinsics {
            Intrinsics::Pinhole => (CameraModel::Pinhole, vec![f, f, cx, cy]),
            Intrinsics::SimpleRadial { k } => (CameraModel::SimpleRadial, vec![f, cx, cy, k]),
        };
        Camera {
            id,
            model,
            width: opts.width,
            height: opts.height,
            params,
        }
    };
    if opts.shared_camera {
        std::iter::once((1, make(1, opts.focal_px))).collect()
    } else {
        (0..n)
            .map(|i| {
                let id = i as u32 + 1;
                (id, make(id, opts.focal_px * rng.random_range(0.95..1.05)))
            })
            .collect()
    }
}

/// SplitMix64-style mixing of a seed with a stream index.
fn mix(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

type Pose = (nalgebra::UnitQuaternion<f64>, Vector3<f64>);

/// Buildings in a disc, objects between them, cameras on an ellipse around everything.
fn loop_layout(opts: &SynthOptions, rng: &mut ChaCha8Rng) -> (World, Vec<Pose>) {
    let r = opts.scene_extent.max(1.0);
    let mut world = World::default();
    // Occupied discs (x, y, radius) to keep solids apart.
    let mut discs: Vec<(f64, f64, f64)> = Vec::new();
    let free = |discs: &[(f64, f64, f64)], x: f64, y: f64, rad: f64| {
        discs
            .iter()
            .all(|(a, b, q)| ((x - a).powi(2) + (y - b).powi(2)).sqrt() > rad + q + 1.5)
    };
    for _ in 0..opts.num_buildings {
        for _ in 0..200 {
            let hx = rng.random_range(0.1 * r..0.27 * r).max(1.0);
            let hy = rng.random_range(0.1 * r..0.27 * r).max(1.0);
            let rad = (hx * hx + hy * hy).sqrt();
            let (a, d) = (
                rng.random_range(0.0..2.0 * PI),
                r * rng.random::<f64>().sqrt(),
            );
            let (x, y) = (d * a.cos(), d * a.sin());
            if d + rad > r + 0.3 * r || !free(&discs, x, y, rad) {
                continue;
            }
            let height = rng.random_range(0.3 * r..0.9 * r).max(3.0);
            world.add_building(
                [x, y],
                [hx, hy],
                height,
                rng.random_range(0.0..PI / 2.0),
                rng,
            );
            discs.push((x, y, rad));
            break;
        }
    }
    place_objects(opts, &mut world, &mut discs, rng, |rng| {
        let (a, d) = (
            rng.random_range(0.0..2.0 * PI),
            1.2 * r * rng.random::<f64>().sqrt(),
        );
        (d * a.cos(), d * a.sin())
    });
    let extent = discs
        .iter()
        .map(|(x, y, q)| (x * x + y * y).sqrt() + q)
        .fold(r, f64::max);
    let (ra, rb) = (1.15 * (extent + 6.0), extent + 6.0);
    world.add_ground_rect([-ra - 2.0, -rb - 2.0], [ra + 2.0, rb + 2.0]);

    let n = opts.num_images;
    let jitter = opts.look_jitter_deg.to_radians();
    let mut poses = Vec::with_capacity(n);
    let mut attempts = 0;
    while poses.len() < n && attempts < 20 * n + 100 {
        attempts += 1;
        let i = poses.len() as f64;
        let theta = 2.0 * PI * (i + rng.random_range(-0.3..0.3)) / n.max(1) as f64;
        let centre = Vector3::new(
            ra * theta.cos(),
            rb * theta.sin(),
            opts.camera_height + rng.random_range(-0.2..0.2),
        );
        let (ta, td) = (
            rng.random_range(0.0..2.0 * PI),
            0.6 * r * rng.random::<f64>().sqrt(),
        );
        let target = Vector3::new(
            td * ta.cos(),
            td * ta.sin(),
            rng.random_range(1.0..0.4 * r + 1.0),
        );
        if let Some(p) = jittered_look_at(&centre, &target, jitter, rng) {
            poses.push(p);
        }
    }
    (world, poses)
}

/// A street along x: buildings on both sides, objects on the sidewalks, a walk down the middle.
fn street_layout(opts: &SynthOptions, rng: &mut ChaCha8Rng) -> (World, Vec<Pose>) {
    let l = opts.scene_extent.max(5.0);
    let w = 7.0;
    let mut world = World::default();
    let mut discs: Vec<(f64, f64, f64)> = Vec::new();
    let per_side = [opts.num_buildings.div_ceil(2), opts.num_buildings / 2];
    // A repeated street: one building size and spacing for the whole street, drawn once (two
    // repeated streets differ, the buildings of one do not).
    // (Drawn only for a repeated street, so other streets keep their random streams.)
    let repeated = opts.repeated.then(|| {
        (
            rng.random_range(6.0..12.0_f64).min(2.0 * l),
            rng.random_range(6.0..10.0),
            rng.random_range(8.0..20.0),
            rng.random_range(1.5..4.0),
        )
    });
    for (side, count) in [1.0, -1.0].into_iter().zip(per_side) {
        let mut x = -l
            + if opts.repeated {
                0.0
            } else {
                rng.random_range(0.0..4.0)
            };
        for _ in 0..count {
            let (len, depth, height, gap) = if let Some(same) = repeated {
                same
            } else {
                (
                    rng.random_range(6.0..14.0_f64).min(2.0 * l),
                    rng.random_range(6.0..12.0),
                    rng.random_range(6.0..20.0),
                    rng.random_range(1.0..4.0),
                )
            };
            if x + len > l + 6.0 {
                break;
            }
            let (cx, cy) = (x + len / 2.0, side * (w + depth / 2.0));
            world.add_building([cx, cy], [len / 2.0, depth / 2.0], height, 0.0, rng);
            discs.push((cx, cy, (len * len + depth * depth).sqrt() / 2.0));
            x += len + gap;
        }
    }
    place_objects(opts, &mut world, &mut Vec::new(), rng, |rng| {
        let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
        (
            rng.random_range(-l..l),
            side * (w - rng.random_range(1.0..2.5)),
        )
    });
    world.add_ground_rect([-l - 15.0, -w - 0.5], [l + 15.0, w + 0.5]);

    let n = opts.num_images;
    let jitter = opts.look_jitter_deg.to_radians();
    let period = 30.0_f64.min(n.max(2) as f64);
    let poses = (0..n)
        .filter_map(|i| {
            let f = i as f64 / (n.max(2) - 1) as f64;
            let x = -0.9 * l + 1.8 * l * f;
            let centre = Vector3::new(
                x,
                1.2 * (2.0 * PI * i as f64 / (1.7 * period)).sin(),
                opts.camera_height + rng.random_range(-0.15..0.15),
            );
            let heading =
                1.1 * (2.0 * PI * i as f64 / period).sin() + rng.random_range(-jitter..=jitter);
            let target = centre
                + Vector3::new(
                    12.0 * heading.cos(),
                    12.0 * heading.sin(),
                    rng.random_range(1.0..5.0),
                );
            path::look_at(&centre, &target, rng.random_range(-0.03..0.03))
        })
        .collect();
    (world, poses)
}

/// One monument photographed from an arc in front of it (see [`Layout::Landmark`]).
fn landmark_layout(opts: &SynthOptions, rng: &mut ChaCha8Rng) -> (World, Vec<Pose>) {
    let r = opts.scene_extent.max(5.0);
    let mut world = World::default();
    let (hx, hy) = (
        rng.random_range(0.25 * r..0.45 * r),
        rng.random_range(0.12 * r..0.3 * r),
    );
    let height = rng.random_range(0.35 * r..0.8 * r).max(4.0);
    world.add_building([0.0, 0.0], [hx, hy], height, 0.0, rng);
    // Wings, alternately right and left, lower and set back, 0.5 m apart (no coplanar faces).
    let mut reach = [hx, hx];
    for k in 0..opts.num_buildings.saturating_sub(1).min(4) {
        let side = k % 2;
        let ax = rng.random_range(0.08 * r..0.18 * r).max(1.0);
        let ay = hy * rng.random_range(0.6..0.95);
        let cx = (reach[side] + 0.5 + ax) * if side == 0 { 1.0 } else { -1.0 };
        let cy = rng.random_range(0.0..0.4) * hy;
        let wing_height = height * rng.random_range(0.35..0.8);
        world.add_building([cx, cy], [ax, ay], wing_height, 0.0, rng);
        reach[side] += 0.5 + 2.0 * ax;
    }
    // A colonnade in front of the facade.
    let columns = opts.num_cylinders + 2;
    let column_radius = rng.random_range(0.3..0.8);
    let column_height = height * rng.random_range(0.4..0.9);
    let front = -(hy + column_radius + rng.random_range(1.0..3.0));
    for c in 0..columns {
        let x = -0.8 * hx + 1.6 * hx * c as f64 / (columns - 1) as f64;
        world.add_cylinder([x, front], column_radius, column_height);
    }
    // Domes sitting on the roof (their lower halves inside the block, never seen).
    for _ in 0..opts.num_spheres {
        let radius = rng.random_range(0.15..0.35) * hx.min(hy).max(1.0);
        let x = rng.random_range(-0.5..0.5) * hx;
        world.add_sphere(Vector3::new(x, 0.0, height + 0.3 * radius), radius);
    }
    let (wx, far) = (reach[0].max(reach[1]), 2.2 * r + hy);
    world.add_ground_rect([-wx - 0.6 * r, -far], [wx + 0.6 * r, hy + 0.3 * r]);

    // Cameras on an arc around the facade's outward direction, ordered along it.
    let n = opts.num_images;
    let span = rng.random_range(60.0_f64..200.0).to_radians();
    let jitter = opts.look_jitter_deg.to_radians();
    let size = hx.max(height);
    let mut poses = Vec::with_capacity(n);
    let mut attempts = 0;
    while poses.len() < n && attempts < 20 * n + 100 {
        attempts += 1;
        let f = (poses.len() as f64 + rng.random_range(0.0..1.0)) / n.max(1) as f64;
        let theta = -PI / 2.0 + span * (f - 0.5);
        let d = hy + size * rng.random_range(0.7..2.0);
        let elevated = rng.random_bool(0.1);
        let z = if elevated {
            rng.random_range(opts.camera_height..0.6 * height + opts.camera_height)
        } else {
            opts.camera_height + rng.random_range(-0.2..0.2)
        };
        let centre = Vector3::new(d * theta.cos(), d * theta.sin(), z);
        if world.covers_ground(centre.x, centre.y) {
            continue;
        }
        let target = Vector3::new(
            rng.random_range(-0.9..0.9) * hx,
            -hy * rng.random_range(0.0..1.0),
            rng.random_range(1.0..0.9 * height),
        );
        if let Some(p) = jittered_look_at(&centre, &target, jitter, rng) {
            poses.push(p);
        }
    }
    (world, poses)
}

/// A camera at `centre` looking toward `target` turned by a uniform yaw in ±`jitter` (radians)
/// about the vertical, with a small random roll (±0.03 rad); `None` when the direction is
/// degenerate (see [`path::look_at`]).
fn jittered_look_at(
    centre: &Vector3<f64>,
    target: &Vector3<f64>,
    jitter: f64,
    rng: &mut ChaCha8Rng,
) -> Option<Pose> {
    let yaw = rng.random_range(-jitter..=jitter);
    let dir = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw) * (target - centre);
    path::look_at(centre, &(centre + dir), rng.random_range(-0.03..0.03))
}

/// Places the cylinders and spheres at free positions drawn by `position`.
fn place_objects(
    opts: &SynthOptions,
    world: &mut World,
    discs: &mut Vec<(f64, f64, f64)>,
    rng: &mut ChaCha8Rng,
    mut position: impl FnMut(&mut ChaCha8Rng) -> (f64, f64),
) {
    let total = opts.num_cylinders + opts.num_spheres;
    for k in 0..total {
        for _ in 0..200 {
            let (x, y) = position(rng);
            let rad = rng.random_range(0.4..1.3);
            if !discs
                .iter()
                .all(|(a, b, q)| ((x - a).powi(2) + (y - b).powi(2)).sqrt() > rad + q + 1.0)
            {
                continue;
            }
            if k < opts.num_cylinders {
                world.add_cylinder([x, y], rad, rng.random_range(2.0..6.0));
            } else {
                world.add_sphere(Vector3::new(x, y, rad + rng.random_range(0.0..1.5)), rad);
            }
            discs.push((x, y, rad));
            break;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn landmark_scene_reconstructs_with_cameras_in_front() {
        let opts = SynthOptions {
            layout: Layout::Landmark,
            num_images: 30,
            surface_samples: 4_000,
            ..SynthOptions::varied(5)
        };
        let rec = generate(&opts, 5);
        assert!(rec.points.len() > 300, "{} points", rec.points.len());
        check_consistency(&rec);
        // Every camera stands in front of the facade (y < 0 up to the arc's widest 100°)
        // and looks roughly toward the monument.
        for im in rec.images.values() {
            let c = im.centre();
            assert!(c.y < 0.2 * c.x.abs(), "camera at {c:?}");
            let forward = im.rotation.inverse() * Vector3::z();
            assert!(
                forward.dot(&(-c.coords)) > 0.0,
                "camera at {c:?} looks away"
            );
        }
    }

    #[test]
    fn varied_options_are_deterministic_and_vary() {
        assert_eq!(SynthOptions::varied(7), SynthOptions::varied(7));
        let all: Vec<SynthOptions> = (0..16).map(SynthOptions::varied).collect();
        assert!(all.iter().any(|o| o.layout == Layout::Loop));
        assert!(all.iter().any(|o| o.layout == Layout::Street));
        assert!(all.windows(2).all(|w| w[0] != w[1]));
        for o in &all {
            assert!((40..=150).contains(&o.num_images), "{o:?}");
            assert!((8.0..35.0).contains(&o.scene_extent), "{o:?}");
            assert!((0.3..1.5).contains(&o.pixel_noise_px), "{o:?}");
        }
        // A varied scene reconstructs (scaled down so the test stays fast).
        let small = SynthOptions {
            num_images: 30,
            surface_samples: 3_000,
            ..SynthOptions::varied(3)
        };
        let rec = generate(&small, 3);
        assert!(rec.points.len() > 200, "{} points", rec.points.len());
        check_consistency(&rec);
    }

    fn check_consistency(rec: &Reconstruction) {
        for p in rec.points.values() {
            let mut ims: Vec<u32> = p.track.iter().map(|t| t.image_id).collect();
            ims.sort_unstable();
            ims.dedup();
            assert!(ims.len() >= 2, "point {} has {} images", p.id, ims.len());
            for te in &p.track {
                let kp = rec.images[&te.image_id].keypoints[te.keypoint_index as usize];
                assert_eq!(kp.point3d_id, Some(p.id));
            }
        }
        for im in rec.images.values() {
            for (k, kp) in im.keypoints.iter().enumerate() {
                if let Some(id) = kp.point3d_id {
                    assert!(rec.points[&id]
                        .track
                        .iter()
                        .any(|t| t.image_id == im.id && t.keypoint_index as usize == k));
                }
            }
        }
    }

    fn mean_reprojection_error(rec: &Reconstruction) -> f64 {
        let (mut sum, mut n) = (0.0, 0usize);
        for p in rec.points.values() {
            for te in &p.track {
                let im = &rec.images[&te.image_id];
                let cam = &rec.cameras[&im.camera_id];
                let px = camera::project(cam.model, &cam.params, &im.to_camera(&p.xyz))
                    .expect("point in front");
                sum += (px - im.keypoints[te.keypoint_index as usize].xy).norm();
                n += 1;
            }
        }
        sum / n as f64
    }

    #[test]
    fn small_scene_has_expected_sizes_and_consistent_tracks() {
        let scene = generate_scene(&SynthOptions::small(), 7);
        let rec = &scene.reconstruction;
        assert_eq!(rec.images.len(), 30);
        assert_eq!(rec.cameras.len(), 1);
        assert!(
            (800..4000).contains(&rec.points.len()),
            "{} points",
            rec.points.len()
        );
        check_consistency(rec);
        let err = mean_reprojection_error(rec);
        assert!(err > 0.1 && err < 1.5, "mean reprojection error {err}");
        // Triangulated positions are close to, but not exactly, the true ones.
        let mut dev: Vec<f64> = rec
            .points
            .values()
            .map(|p| (p.xyz - scene.true_points[&p.id]).norm())
            .collect();
        dev.sort_by(f64::total_cmp);
        let median = dev[dev.len() / 2];
        assert!(median > 1e-4 && median < 0.1, "median deviation {median} m");
        for im in rec.images.values() {
            assert!(
                im.keypoints
                    .iter()
                    .filter(|k| k.point3d_id.is_none())
                    .count()
                    >= 10
            );
        }
    }

    #[test]
    fn default_scene_has_the_documented_size() {
        let rec = generate(&SynthOptions::default(), 1);
        assert_eq!(rec.images.len(), 120);
        assert!(
            (10_000..=20_000).contains(&rec.points.len()),
            "{} points",
            rec.points.len()
        );
        check_consistency(&rec);
    }

    #[test]
    fn deterministic_by_seed() {
        let opts = SynthOptions {
            num_images: 12,
            surface_samples: 800,
            ..SynthOptions::small()
        };
        let a = generate(&opts, 3);
        assert_eq!(a, generate(&opts, 3));
        assert_ne!(a, generate(&opts, 4));
    }

    #[test]
    fn noiseless_street_with_radial_cameras() {
        let opts = SynthOptions {
            layout: Layout::Street,
            intrinsics: Intrinsics::SimpleRadial { k: -0.03 },
            shared_camera: false,
            pixel_noise_px: 0.0,
            num_buildings: 4,
            scene_extent: 20.0,
            ..SynthOptions::small()
        };
        let scene = generate_scene(&opts, 11);
        let rec = &scene.reconstruction;
        assert_eq!(rec.cameras.len(), 30);
        assert!(rec
            .cameras
            .values()
            .all(|c| c.model == CameraModel::SimpleRadial));
        assert!(rec.points.len() > 300, "{} points", rec.points.len());
        check_consistency(rec);
        assert!(mean_reprojection_error(rec) < 1e-6);
        for p in rec.points.values() {
            assert!((p.xyz - scene.true_points[&p.id]).norm() < 1e-6);
        }
    }

    #[test]
    fn degenerate_options_do_not_panic() {
        let opts = SynthOptions {
            num_images: 0,
            ..SynthOptions::small()
        };
        assert!(generate(&opts, 1).points.is_empty());
        let opts = SynthOptions {
            surface_samples: 0,
            num_images: 3,
            ..SynthOptions::small()
        };
        let rec = generate(&opts, 1);
        assert_eq!(rec.images.len(), 3);
        assert!(rec.points.is_empty());
        // Every layout with no solids, a zero extent and one image.
        for layout in [Layout::Loop, Layout::Street, Layout::Landmark] {
            let opts = SynthOptions {
                layout,
                num_images: 1,
                num_buildings: 0,
                num_cylinders: 0,
                num_spheres: 0,
                scene_extent: 0.0,
                surface_samples: 500,
                ..SynthOptions::small()
            };
            let rec = generate(&opts, 2);
            assert!(rec.images.len() <= 1, "{layout:?}");
            assert!(
                rec.points.is_empty(),
                "{layout:?}: one image triangulates nothing"
            );
        }
    }
}
