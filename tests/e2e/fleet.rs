//! A small fleet through the server's merge policy, with the shipped gate: maps of two places
//! uploaded in a random order end up as exactly two components, each map at the right Sim(3);
//! a registration between maps of different places, asked for explicitly, is refused with its
//! reason and changes nothing. A chain of registrations is closed by a loop closure, which a
//! deletion of the chain's middle map does not turn into a join.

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
    delete_map, graph, http, json, key, merge_jobs, node_pose, ply, register_json, sim3_of,
    upload_rest, wait_job, Server,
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

/// A fleet's map: name, place index, cloud, `map_from_world`.
type FleetMap = (String, usize, PointCloud, Sim3);

/// Three noisy maps of each place (`<prefix><place>_map<k>`, map seeds from `seed`), in an
/// order shuffled by `order_seed`.
fn three_maps_each(
    places: &[PointCloud],
    seed: u64,
    prefix: &str,
    order_seed: u64,
) -> Vec<FleetMap> {
    let mut maps: Vec<FleetMap> = Vec::new();
    for (p, scene) in places.iter().enumerate() {
        for k in 0..3 {
            let (cloud, map_from_world) = noisy_map(scene, seed + 100 * p as u64 + k);
            maps.push((format!("{prefix}{p}_map{k}"), p, cloud, map_from_world));
        }
    }
    maps.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(order_seed));
    maps
}

/// Uploads every map over REST (automatic merging on) in the given order and waits for every
/// merge job to be done: the maps' ids and the jobs.
async fn upload_fleet(
    c: &reqwest::Client,
    s: &Server,
    k: &str,
    maps: &[FleetMap],
) -> (Vec<String>, Vec<String>) {
    let mut ids = Vec::new();
    let mut jobs = Vec::new();
    for (name, _, cloud, _) in maps {
        let r = upload_rest(c, s, k, &format!("format=ply&name={name}"), ply(cloud)).await;
        assert_eq!(r.status(), 201);
        let m = json(r).await;
        ids.push(m["id"].as_str().expect("map id").to_string());
        jobs.extend(merge_jobs(&m));
    }
    for j in &jobs {
        let done = wait_job(c, s, k, j).await;
        assert_eq!(done["state"], "done", "{done}");
    }
    (ids, jobs)
}

/// Every two maps that `g` puts in one component are of one place (no false merge) and at the
/// right relative pose, by the RR tolerances (rotation in degrees; translation at a's centroid
/// in b's σ/√2 units); with `exactly`, every two maps of one place are also in one component.
fn assert_components_are_places(
    g: &serde_json::Value,
    maps: &[FleetMap],
    ids: &[String],
    exactly: bool,
) {
    let component = |id: &str| -> String {
        g["nodes"]
            .as_array()
            .and_then(|ns| ns.iter().find(|n| n["map_id"] == id))
            .and_then(|n| n["component_id"].as_str())
            .expect("node component")
            .to_string()
    };
    for (i, a) in maps.iter().enumerate() {
        for (j, b) in maps.iter().enumerate().skip(i + 1) {
            let same = component(&ids[i]) == component(&ids[j]);
            if exactly {
                assert_eq!(same, a.1 == b.1, "{} and {} (graph: {g})", a.0, b.0);
            }
            if !same {
                continue;
            }
            assert_eq!(a.1, b.1, "false merge: {} with {} (graph: {g})", a.0, b.0);
            let est = node_pose(g, &ids[j]).inverse() * node_pose(g, &ids[i]);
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
    let maps = three_maps_each(&places, 0, "place", 5);

    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "fleet", false);
    let s = Server::start(dir.path(), &["jobs.workers=2"]);
    let c = http();
    let (ids, jobs) = upload_fleet(&c, &s, &k, &maps).await;
    assert_eq!(jobs.len(), 15, "0 + 1 + ... + 5 automatic registrations");
    let g = graph(&c, &s, &k).await;
    let components = g["components"].as_array().expect("components");
    assert_eq!(components.len(), 2, "graph: {g}");
    assert_components_are_places(&g, &maps, &ids, true);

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

/// Three maps of one place, each registered onto one stored map only
/// (`merge.all_candidates_up_to` 1, `merge.top_k` 1), leave one pair that no registration
/// joins. After the last upload's job the server closes it: a registration of origin
/// "closure", accepted with its reason, a "loop" edge of the graph, at the right relative
/// pose. Deleting the map both registrations name leaves the closure's two maps apart: a
/// closure only closes cycles.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_loop_closure_closes_a_chain_and_joins_nothing_after_a_deletion() {
    let opts = model::dataset::synth::SynthOptions::small();
    let scene = model::dataset::synth::generate(&opts, 11)
        .to_cloud()
        .expect("synthetic scene has points");
    let maps: Vec<(PointCloud, Sim3)> = (0..3).map(|k| noisy_map(&scene, 40 + k)).collect();
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "closures", false);
    let s = Server::start(
        dir.path(),
        &[
            "jobs.workers=1",
            "merge.all_candidates_up_to=1",
            "merge.top_k=1",
        ],
    );
    let c = http();
    let mut ids = Vec::new();
    let mut registrations = Vec::new();
    for (i, (cloud, _)) in maps.iter().enumerate() {
        let m =
            json(upload_rest(&c, &s, &k, &format!("format=ply&name=m{i}"), ply(cloud)).await).await;
        ids.push(m["id"].as_str().expect("map id").to_string());
        for j in merge_jobs(&m) {
            let done = wait_job(&c, &s, &k, &j).await;
            assert_eq!(done["state"], "done", "{done}");
            registrations.push(done["registration_id"].as_str().expect("id").to_string());
        }
    }
    assert_eq!(registrations.len(), 2, "one candidate per upload");
    let registration = |id: String| {
        let c = c.clone();
        let url = s.http(&format!("/registrations/{id}"));
        let k = k.clone();
        async move {
            let r = c
                .get(url)
                .bearer_auth(k)
                .send()
                .await
                .expect("GET /registrations");
            assert_eq!(r.status(), 200);
            json(r).await
        }
    };
    let mut joined = Vec::new();
    for id in &registrations {
        let r = registration(id.clone()).await;
        assert_eq!(r["quality"]["accepted"], true, "{r}");
        joined.push((r["source_map_id"].clone(), r["target_map_id"].clone()));
    }
    // The closure is stored after the last job is done: wait for it (ICP only).
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let (g, edge, closure) = loop {
        let g = graph(&c, &s, &k).await;
        let mut found = None;
        for e in g["edges"].as_array().expect("edges") {
            let id = e["registration_id"].as_str().expect("id").to_string();
            if !registrations.contains(&id) {
                found = Some((e.clone(), registration(id).await));
            }
        }
        if let Some((e, r)) = found {
            break (g, e, r);
        }
        assert!(std::time::Instant::now() < deadline, "no loop closure: {g}");
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    };
    assert_eq!(closure["origin"], "closure", "{closure}");
    assert_eq!(closure["quality"]["accepted"], true, "{closure}");
    assert!(
        closure["quality"]["reason"]
            .as_str()
            .is_some_and(|r| r.starts_with("loop closure: ICP from the component poses moved")),
        "{closure}"
    );
    assert_eq!(edge["status"], "loop", "{edge}");
    assert_eq!(g["components"].as_array().map(Vec::len), Some(1), "{g}");
    let pair = (
        closure["source_map_id"].clone(),
        closure["target_map_id"].clone(),
    );
    assert!(
        !joined
            .iter()
            .any(|j| *j == pair || (j.1.clone(), j.0.clone()) == pair),
        "the closure joins a pair no registration joined: {closure}"
    );
    let index = |v: &serde_json::Value| ids.iter().position(|id| v == id).expect("map");
    let (a, b) = (index(&pair.0), index(&pair.1));
    let est = sim3_of(&closure["target_from_source"]);
    let truth = maps[b].1 * maps[a].1.inverse();
    let ra = robust_scale(maps[a].0.points()).expect("a");
    let rb = robust_scale(maps[b].0.points()).expect("b");
    let rot = rotation_error_deg(&est, &truth);
    let trans = translation_error(&est, &truth, &ra.centroid, rb.unit);
    assert!(
        rot < RR_ROTATION_DEG && trans < RR_TRANSLATION,
        "closure: rotation error {rot:.2}°, translation error {trans:.4}"
    );

    // The middle map: the one both registrations name.
    let middle = ids
        .iter()
        .position(|id| joined.iter().all(|j| j.0 == *id || j.1 == *id))
        .expect("a chain has a middle map");
    assert!(middle != a && middle != b);
    let deleted = delete_map(&c, &s, &k, &ids[middle]).await;
    assert!(deleted.status().is_success(), "{}", deleted.status());
    let g = graph(&c, &s, &k).await;
    assert_eq!(g["components"].as_array().map(Vec::len), Some(2), "{g}");
    let edges = g["edges"].as_array().expect("edges");
    assert_eq!(edges.len(), 1, "{g}");
    assert_eq!(edges[0]["status"], "rejected", "{g}");
    assert!(
        edges[0]["reason"]
            .as_str()
            .is_some_and(|r| r.contains("different components")),
        "{g}"
    );
}

/// A fleet built to fool registration — a street of identical buildings and a nearly planar
/// ground, three maps each, uploaded in a random order with the shipped defaults — joins no
/// two places, and every pair of one component is at the right relative pose. The street's
/// maps make one component; the flat ground's stay apart: a flat ground fits anywhere on
/// another, so the stability gate (`merge.min_stability`) refuses every registration of them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_of_repeated_and_planar_places_has_no_false_merge() {
    use model::dataset::synth::{Fooling, SynthOptions};
    let places: Vec<PointCloud> = [(Fooling::Repeated, 21u64), (Fooling::Planar, 22)]
        .iter()
        .map(|&(kind, seed)| {
            let opts = SynthOptions {
                surface_samples: 5_000,
                num_images: 40,
                ..SynthOptions::fooling(kind, seed)
            };
            model::dataset::synth::generate(&opts, seed)
                .to_cloud()
                .expect("synthetic scene has points")
        })
        .collect();
    let maps = three_maps_each(&places, 500, "fool", 9);
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "fleet", false);
    let s = Server::start(dir.path(), &["jobs.workers=2"]);
    let c = http();
    let (ids, _) = upload_fleet(&c, &s, &k, &maps).await;
    let g = graph(&c, &s, &k).await;
    assert_components_are_places(&g, &maps, &ids, false);
    let members = |place: usize| -> Vec<usize> {
        maps.iter()
            .zip(&ids)
            .filter(|(m, _)| m.1 == place)
            .map(|(_, id)| {
                g["components"]
                    .as_array()
                    .and_then(|cs| {
                        cs.iter().find(|c| {
                            c["map_ids"]
                                .as_array()
                                .is_some_and(|ms| ms.iter().any(|m| m == id.as_str()))
                        })
                    })
                    .and_then(|c| c["map_ids"].as_array())
                    .map_or(0, Vec::len)
            })
            .collect()
    };
    assert_eq!(members(0), [3, 3, 3], "the street is one component: {g}");
    assert_eq!(members(1), [1, 1, 1], "flat grounds stay apart: {g}");
}
