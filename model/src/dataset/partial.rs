//! Partial reconstructions: choosing image subsets by random point sampling, re-triangulating
//! a subset with the scene's fixed poses, and moving a reconstruction into a new frame.

use std::collections::{BTreeMap, BTreeSet, HashSet};

use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::triangulate::{triangulate_track, TriangulatedTrack, TriangulationOptions};
use super::DatasetError;
use crate::geometry::transform::Sim3;
use crate::sfm::{ImageId, Point3D, Point3DId, Reconstruction, TrackElement};

/// A re-triangulated partial reconstruction, in the scene's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PartialReconstruction {
    /// The images, with all their keypoints; `point3d_id` refers to the new point ids.
    pub reconstruction: Reconstruction,
    /// For each new point id, the id of the scene point whose observations it re-triangulates.
    pub scene_point_ids: BTreeMap<Point3DId, Point3DId>,
}

/// Re-triangulates the scene restricted to `images`: every scene point with observations in
/// at least two distinct images of the subset is triangulated again from those 2D keypoints
/// only (fixed poses, [`triangulate_track`]); accepted points get new ids `1..` in scene-id order and
/// keep only their inlier observations. The images keep all their keypoints (same indices as
/// in the scene); keypoints that do not observe a kept point get `point3d_id = None`. Only the
/// cameras the images use are kept.
///
/// Errors: an image id not in the scene, or an image whose camera is missing.
pub fn retriangulate_subset(
    scene: &Reconstruction,
    images: &[ImageId],
    opts: &TriangulationOptions,
) -> Result<PartialReconstruction, DatasetError> {
    let _span = tracing::debug_span!("retriangulate_subset", images = images.len()).entered();
    let mut out = Reconstruction::default();
    for id in images {
        let im = scene
            .images
            .get(id)
            .ok_or(DatasetError::UnknownImage(*id))?;
        let cam = scene
            .cameras
            .get(&im.camera_id)
            .ok_or(DatasetError::UnknownCamera {
                image: *id,
                camera: im.camera_id,
            })?;
        out.cameras.entry(cam.id).or_insert_with(|| cam.clone());
        let mut im = im.clone();
        for kp in &mut im.keypoints {
            kp.point3d_id = None;
        }
        out.images.insert(im.id, im);
    }

    // Candidate points: observations restricted to the subset, at least two distinct images.
    let candidates: Vec<(&Point3D, Vec<TrackElement>)> = scene
        .points
        .values()
        .filter_map(|p| {
            let track: Vec<TrackElement> = p
                .track
                .iter()
                .filter(|te| {
                    out.images
                        .get(&te.image_id)
                        .is_some_and(|im| (te.keypoint_index as usize) < im.keypoints.len())
                })
                .copied()
                .collect();
            let distinct: HashSet<ImageId> = track.iter().map(|te| te.image_id).collect();
            (distinct.len() >= 2).then_some((p, track))
        })
        .collect();

    let solved: Vec<Option<TriangulatedTrack>> = candidates
        .par_iter()
        .map(|(_, track)| {
            let lookup = |id: ImageId| {
                let im = out.images.get(&id)?;
                Some((im, out.cameras.get(&im.camera_id)?))
            };
            triangulate_track(track, lookup, opts)
        })
        .collect();

    let mut scene_point_ids = BTreeMap::new();
    let mut next: Point3DId = 1;
    for ((scene_point, _), sol) in candidates.iter().zip(solved) {
        let Some(TriangulatedTrack {
            xyz,
            track,
            mean_error_px: error,
        }) = sol
        else {
            continue;
        };
        let id = next;
        next += 1;
        for te in &track {
            if let Some(kp) = out
                .images
                .get_mut(&te.image_id)
                .and_then(|im| im.keypoints.get_mut(te.keypoint_index as usize))
            {
                kp.point3d_id = Some(id);
            }
        }
        out.points.insert(
            id,
            Point3D {
                id,
                xyz,
                rgb: scene_point.rgb,
                error,
                track,
            },
        );
        scene_point_ids.insert(id, scene_point.id);
    }
    Ok(PartialReconstruction {
        reconstruction: out,
        scene_point_ids,
    })
}

/// The reconstruction expressed in a new frame, `x_new = s·R·x_old + t` (`new_from_old`):
/// points are mapped, poses become `cam_from_new = cam_from_old ∘ old_from_new` rescaled to
/// stay rigid (R_c' = R_c·Rᵀ, t_c' = s·t_c − R_c·Rᵀ·t), so camera centres map like points and
/// every keypoint still reprojects exactly as before. Intrinsics and keypoints are unchanged.
pub fn transform_reconstruction(rec: &Reconstruction, new_from_old: &Sim3) -> Reconstruction {
    let mut out = rec.clone();
    let r_t = nalgebra::UnitQuaternion::from_rotation_matrix(&new_from_old.rotation).inverse();
    for im in out.images.values_mut() {
        let rotation = im.rotation * r_t;
        im.translation =
            new_from_old.scale * im.translation - (rotation * new_from_old.translation);
        im.rotation = rotation;
    }
    for p in out.points.values_mut() {
        p.xyz = new_from_old.apply(&p.xyz);
    }
    out
}

/// Random point sampling: draws scene points at random (each at most once) among those seen
/// by an image of `available`, adding the not-yet-chosen available images observing each, in
/// random order, until `target` images are chosen or the points run out. Returns the chosen
/// image ids in ascending order.
pub fn random_point_images(
    scene: &Reconstruction,
    available: &BTreeSet<ImageId>,
    target: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<ImageId> {
    let mut pool: Vec<&Point3D> = scene
        .points
        .values()
        .filter(|p| p.track.iter().any(|te| available.contains(&te.image_id)))
        .collect();
    let mut chosen = BTreeSet::new();
    while chosen.len() < target && !pool.is_empty() {
        let p = pool.swap_remove(rng.random_range(0..pool.len()));
        let mut ims: Vec<ImageId> = p
            .track
            .iter()
            .map(|te| te.image_id)
            .filter(|id| available.contains(id) && !chosen.contains(id))
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        ims.shuffle(rng);
        for id in ims {
            if chosen.len() >= target {
                break;
            }
            chosen.insert(id);
        }
    }
    chosen.into_iter().collect()
}

/// One round of random-point partials over a fresh pool: repeatedly [`random_point_images`]
/// with the images not yet used in the round, keeping subsets of at least `min_images`
/// images; stops at the first smaller subset. The subsets are pairwise disjoint.
pub fn random_point_round(
    scene: &Reconstruction,
    target: usize,
    min_images: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<ImageId>> {
    let mut available: BTreeSet<ImageId> = scene.images.keys().copied().collect();
    let mut out = Vec::new();
    while available.len() >= min_images.max(2) {
        let set = random_point_images(scene, &available, target, rng);
        if set.len() < min_images.max(2) {
            break;
        }
        for id in &set {
            available.remove(id);
        }
        out.push(set);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::synth::{generate_scene, SynthOptions};
    use crate::sfm::camera;
    use nalgebra::{Rotation3, Vector3};
    use rand::SeedableRng;

    fn tiny(noise: f64) -> crate::dataset::synth::SynthScene {
        let opts = SynthOptions {
            num_images: 20,
            surface_samples: 1500,
            pixel_noise_px: noise,
            ..SynthOptions::small()
        };
        generate_scene(&opts, 5)
    }

    #[test]
    fn noiseless_retriangulation_recovers_points() {
        let scene = tiny(0.0);
        let rec = &scene.reconstruction;
        let subset: Vec<ImageId> = rec
            .images
            .keys()
            .copied()
            .filter(|id| id % 2 == 0)
            .collect();
        let part = retriangulate_subset(rec, &subset, &TriangulationOptions::default())
            .expect("valid subset");
        assert!(part.reconstruction.points.len() > 100);
        for (new_id, p) in &part.reconstruction.points {
            let orig = scene.true_points[&part.scene_point_ids[new_id]];
            assert!(
                (p.xyz - orig).norm() < 1e-6,
                "off by {}",
                (p.xyz - orig).norm()
            );
        }
    }

    #[test]
    fn partial_keeps_two_view_points_with_consistent_tracks() {
        let scene = tiny(1.0);
        let rec = &scene.reconstruction;
        let subset: Vec<ImageId> = rec.images.keys().copied().take(8).collect();
        let set: BTreeSet<ImageId> = subset.iter().copied().collect();
        let part = retriangulate_subset(rec, &subset, &TriangulationOptions::default())
            .expect("valid subset");
        let pr = &part.reconstruction;
        assert_eq!(pr.images.len(), 8);
        let (mut differs, mut fewer) = (0, 0);
        for (id, p) in &pr.points {
            let ims: BTreeSet<ImageId> = p.track.iter().map(|t| t.image_id).collect();
            assert!(ims.len() >= 2 && ims.is_subset(&set));
            for te in &p.track {
                assert_eq!(
                    pr.images[&te.image_id].keypoints[te.keypoint_index as usize].point3d_id,
                    Some(*id)
                );
            }
            let scene_p = &rec.points[&part.scene_point_ids[id]];
            if p.track.len() < scene_p.track.len() {
                fewer += 1;
                if (scene_p.xyz - p.xyz).norm() > 1e-9 {
                    differs += 1;
                }
            }
            // Close to the truth within noise.
            assert!((p.xyz - scene.true_points[&scene_p.id]).norm() < 2.0);
        }
        // Re-triangulated from fewer noisy views, every such point moves a little.
        assert!(fewer > 50);
        assert_eq!(differs, fewer);
        // Every scene point with >= 2 views in the subset is either kept or rejected by the
        // triangulation thresholds, never silently lost: count candidates.
        let candidates = rec
            .points
            .values()
            .filter(|p| {
                p.track
                    .iter()
                    .filter(|t| set.contains(&t.image_id))
                    .map(|t| t.image_id)
                    .collect::<BTreeSet<_>>()
                    .len()
                    >= 2
            })
            .count();
        assert!(pr.points.len() <= candidates && pr.points.len() * 10 >= candidates * 7);
        // Keypoint count per image unchanged.
        for (id, im) in &pr.images {
            assert_eq!(im.keypoints.len(), rec.images[id].keypoints.len());
        }
        assert!(matches!(
            retriangulate_subset(rec, &[9999], &TriangulationOptions::default()),
            Err(DatasetError::UnknownImage(9999))
        ));
    }

    #[test]
    fn transformed_reconstruction_reprojects_identically() {
        let scene = tiny(0.5);
        let rec = &scene.reconstruction;
        let t = Sim3::new(
            1.7,
            Rotation3::from_euler_angles(0.4, 2.0, -1.0),
            Vector3::new(3.0, -1.0, 8.0),
        );
        let moved = transform_reconstruction(rec, &t);
        for (id, im) in &rec.images {
            let m = &moved.images[id];
            assert!((m.centre() - t.apply(&im.centre())).norm() < 1e-9);
        }
        let cam = &rec.cameras[&1];
        for p in rec.points.values().take(50) {
            let q = &moved.points[&p.id];
            for te in &p.track {
                let a = camera::project(
                    cam.model,
                    &cam.params,
                    &rec.images[&te.image_id].to_camera(&p.xyz),
                );
                let b = camera::project(
                    cam.model,
                    &cam.params,
                    &moved.images[&te.image_id].to_camera(&q.xyz),
                );
                assert!((a.expect("front") - b.expect("front")).norm() < 1e-6);
            }
        }
    }

    #[test]
    fn random_point_rounds_are_disjoint_and_sized() {
        let scene = tiny(0.5);
        let rec = &scene.reconstruction;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let round = random_point_round(rec, 6, 3, &mut rng);
        assert!(round.len() >= 2);
        let mut seen = BTreeSet::new();
        for set in &round {
            assert!(set.len() >= 3 && set.len() <= 6);
            for id in set {
                assert!(seen.insert(*id));
            }
        }
    }
}
