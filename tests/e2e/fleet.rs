//! A small fleet through the server's merge policy, with the shipped gate: maps of two places
//! uploaded in a random order end up as exactly two components, each map at the right Sim(3);
//! a registration between maps of different places, asked for explicitly, is refused with its
//! reason and changes nothing.

use model::eval::metrics::{
    rotation_error_deg, translation_error, RR_ROTATION_DEG, RR_TRANSLATION,
};
use model::geometry::cloud::PointCloud;
use model::geometry::transform::Sim3;
use model::registration::prepare::robust_scale;
use nalgebra::{Point3, Rotation3, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

use crate::harness::{
    graph, http, json, key, merge_jobs, node_pose, ply, register_json, upload_rest, wait_job,
    Server,
};

/// Map `k` of a place: a random 70 % of the place's scene with Gaussian noise of 0.2 % of the
/// scene's extent on every point (each map its own draw, so no two maps share a point), moved
/// into its own frame by a random Sim(3) (scale 0.3–3). Returns the cloud and `map_from_world`.
fn noisy_map(scene: &PointCloud, seed: u64) -> (PointCloud, Sim3) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut idx: Vec<usize> = (0..scene.len()).collect();
    idx.shuffle(&mut rng);
    idx.truncate(scene.len() * 7 / 10);
    idx.sort_unstable();
    let part = scene.select(&idx);
    let extent = robust_scale(part.points()).expect("scene has points").unit;
    let noise = Normal::new(0.0, 0.002 * extent).expect("sigma");
    let points: Vec<Point3<f64>> = part
        .points()
        .iter()
        .map(|p| p + Vector3::from_fn(|_, _| noise.sample(&mut rng)))
        .collect();
    let noisy = PointCloud::new(points, part.viewpoints().to_vec(), None).expect("cloud");
    let map_from_world = Sim3::new(
        (rng.random_range(-1.2f64..1.2)).exp(),
        Rotation3::from_euler_angles(
            rng.random_range(-3.1..3.1),
            rng.random_range(-1.5..1.5),
            rng.random_range(-3.1..3.1),
        ),
        Vector3::from_fn(|_, _| rng.random_range(-10.0..10.0)),
    );
    (noisy.transformed(&map_from_world), map_from_world)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_places_uploaded_in_random_order_make_two_right_components() {
    let places: Vec<PointCloud> = [11u64, 12]
        .iter()
        .map(|&seed| {
            let opts = model::dataset::synth::SynthOptions::small();
            model::dataset::synth::generate(&opts, seed)
                .to_cloud()
                .expect("synthetic scene has points")
        })
        .collect();
    // (name, place, cloud, map_from_world), three maps per place, uploaded shuffled.
    let mut maps: Vec<(String, usize, PointCloud, Sim3)> = Vec::new();
    for (p, scene) in places.iter().enumerate() {
        for k in 0..3 {
            let (cloud, map_from_world) = noisy_map(scene, 100 * p as u64 + k);
            maps.push((format!("place{p}_map{k}"), p, cloud, map_from_world));
        }
    }
    maps.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(5));

    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "fleet", false);
    let s = Server::start(dir.path(), &["jobs.workers=2"]);
    let c = http();
    let mut ids = Vec::new();
    let mut jobs = Vec::new();
    for (name, _, cloud, _) in &maps {
        let m = json(upload_rest(&c, &s, &k, &format!("format=ply&name={name}"), ply(cloud)).await)
            .await;
        ids.push(m["id"].as_str().expect("map id").to_string());
        jobs.extend(merge_jobs(&m));
    }
    assert_eq!(jobs.len(), 15, "0 + 1 + ... + 5 automatic registrations");
    for j in &jobs {
        let done = wait_job(&c, &s, &k, j).await;
        assert_eq!(done["state"], "done", "{done}");
    }

    let g = graph(&c, &s, &k).await;
    let component = |id: &str| -> String {
        g["nodes"]
            .as_array()
            .expect("nodes")
            .iter()
            .find(|n| n["map_id"] == id)
            .and_then(|n| n["component_id"].as_str())
            .expect("node component")
            .to_string()
    };
    let components = g["components"].as_array().expect("components");
    assert_eq!(components.len(), 2, "graph: {g}");
    for (i, a) in maps.iter().enumerate() {
        for (j, b) in maps.iter().enumerate().skip(i + 1) {
            let same = component(&ids[i]) == component(&ids[j]);
            assert_eq!(same, a.1 == b.1, "{} and {} (graph: {g})", a.0, b.0);
            if !same {
                continue;
            }
            // b_from_a from the component poses against the truth, with the RR tolerances
            // (rotation in degrees; translation at a's centroid in b's σ/√2 units).
            let est = node_pose(&g, &ids[j]).inverse() * node_pose(&g, &ids[i]);
            let truth = b.3 * a.3.inverse();
            let ra = robust_scale(a.2.points()).expect("a");
            let rb = robust_scale(b.2.points()).expect("b");
            let rot = rotation_error_deg(&est, &truth);
            let trans = translation_error(&est, &truth, &ra.centroid, rb.unit);
            assert!(
                rot < RR_ROTATION_DEG && trans < RR_TRANSLATION,
                "{} -> {}: rotation error {rot:.2}°, translation error {trans:.4}",
                a.0,
                b.0
            );
        }
    }

    // A registration across places, asked for explicitly: refused by the gate with a reason
    // that names the failed checks, and the graph keeps its two components.
    let (x, y) = (
        maps.iter().position(|m| m.1 == 0).expect("place 0"),
        maps.iter().position(|m| m.1 == 1).expect("place 1"),
    );
    let body =
        serde_json::json!({"source_map_id": ids[x], "target_map_id": ids[y], "mode": "sim3"});
    let r = register_json(&c, &s, &k, &body).await;
    assert_eq!(r.status(), 200);
    let reg = json(r).await;
    let quality = &reg["registration"]["quality"];
    assert_eq!(quality["accepted"], false, "{reg}");
    assert!(
        quality["reason"]
            .as_str()
            .is_some_and(|r| r.contains("merge.")),
        "{reg}"
    );
    let g = graph(&c, &s, &k).await;
    assert_eq!(g["components"].as_array().map(Vec::len), Some(2), "{g}");
}
