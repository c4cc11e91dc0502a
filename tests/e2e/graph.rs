//! The merge graph: automatic merging on upload, cycle averaging, top-K candidate selection.

use crate::harness::{
    assert_close, graph, http, json, key, map, merge_jobs, node_pose, ply, pose, upload_rest,
    wait_job, Server,
};

/// Three maps merged automatically on upload form a cycle; the graph is one averaged component
/// whose poses match the truth.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_maps_cycle_is_consistent() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["jobs.workers=2"]);
    let c = http();
    let mut ids = Vec::new();
    let mut jobs = Vec::new();
    for i in 0..3 {
        let m = json(
            upload_rest(
                &c,
                &s,
                &k,
                &format!("name=m{i}&format=ply"),
                ply(&map(10 + i as u64, pose(i))),
            )
            .await,
        )
        .await;
        ids.push(m["id"].as_str().expect("id").to_string());
        jobs.extend(merge_jobs(&m));
    }
    assert_eq!(jobs.len(), 3, "0 + 1 + 2 automatic registrations");
    for j in &jobs {
        let done = wait_job(&c, &s, &k, j).await;
        assert_eq!(done["state"], "done", "{done}");
    }
    let gr = graph(&c, &s, &k).await;
    let comps = gr["components"].as_array().expect("components");
    assert_eq!(comps.len(), 1, "{gr}");
    assert_eq!(comps[0]["anchor_map_id"], ids[0].as_str());
    assert_eq!(comps[0]["averaged"], true, "{gr}");
    let statuses: Vec<&str> = gr["edges"]
        .as_array()
        .expect("edges")
        .iter()
        .map(|e| e["status"].as_str().unwrap_or(""))
        .collect();
    assert_eq!(
        statuses.iter().filter(|s| **s == "tree").count(),
        2,
        "{statuses:?}"
    );
    assert_eq!(
        statuses.iter().filter(|s| **s == "loop").count(),
        1,
        "{statuses:?}"
    );
    for e in gr["edges"].as_array().expect("edges") {
        assert!(
            e["residual_rotation_deg"].as_f64().unwrap_or(99.0) < 1.0,
            "{e}"
        );
    }
    // component_from_m = m0_from_world · world_from_m = pose(i)⁻¹.
    for (i, id) in ids.iter().enumerate() {
        assert_close(
            &node_pose(&gr, id),
            &pose(i).inverse(),
            &format!("component_from_m{i}"),
        );
    }
}

/// With many maps, automatic merging registers only the top-K candidates by descriptor.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auto_merge_uses_top_k_when_many_maps() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(
        dir.path(),
        &[
            "jobs.workers=0",
            "merge.all_candidates_up_to=1",
            "merge.top_k=1",
            "jobs.sync_timeout_s=0.3",
        ],
    );
    let c = http();
    let mut counts = Vec::new();
    for i in 0..3 {
        let small = map(20 + i, pose(0)).select(&(0..400).collect::<Vec<_>>());
        let m = json(upload_rest(&c, &s, &k, "format=ply", ply(&small)).await).await;
        counts.push(m["merge_job_ids"].as_array().map(Vec::len).unwrap_or(99));
    }
    assert_eq!(counts, vec![0, 1, 1]);

    // No worker runs jobs here: a synchronous request answers 202 with the queued job once
    // jobs.sync_timeout_s has passed.
    let maps = json(
        c.get(s.http("/maps"))
            .bearer_auth(&k)
            .send()
            .await
            .expect("maps"),
    )
    .await;
    let id = maps["maps"][0]["id"].as_str().expect("id").to_string();
    let r = c
        .post(s.http("/register"))
        .bearer_auth(&k)
        .json(&serde_json::json!({"source_map_id": id, "target_map_id": id}))
        .send()
        .await
        .expect("register");
    assert_eq!(r.status(), 202);
    assert_eq!(json(r).await["job"]["state"], "queued");
}

/// Geo hints: a map whose hint is far from the others is not registered against them, and a
/// component with three hinted maps is georeferenced: each map's GeoPose is where the truth
/// puts it. Bad hints are refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn geo_hints_narrow_candidates_and_georeference_a_component() {
    use model::geometry::geo::{Enu, GeoPoint};
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["jobs.workers=2", "merge.geo_radius_m=200"]);
    let c = http();
    let enu = Enu::new(GeoPoint {
        latitude_deg: 47.3769,
        longitude_deg: 8.5417,
        height_m: 408.0,
    });
    // The truth: world (scene) metres-per-unit 2, turned and shifted against ENU.
    let enu_from_world = model::Sim3::new(
        2.0,
        nalgebra::Rotation3::from_euler_angles(0.0, 0.0, 0.5),
        nalgebra::Vector3::new(100.0, -50.0, 3.0),
    );
    // Map i's hint: where the truth puts the centroid of its camera centres.
    let hint = |cloud: &model::PointCloud, map_from_world: &model::Sim3, shift_m: f64| {
        let cams: Vec<_> = cloud
            .points()
            .iter()
            .zip(cloud.viewpoints())
            .filter(|(p, v)| p != v)
            .map(|(_, v)| v.coords)
            .collect();
        let anchor = nalgebra::Point3::from(
            cams.iter().fold(nalgebra::Vector3::zeros(), |a, v| a + v) / cams.len() as f64,
        );
        let at = enu_from_world.apply(&map_from_world.inverse().apply(&anchor))
            + nalgebra::Vector3::new(shift_m, 0.0, 0.0);
        let g = enu.to_geo(&at);
        format!(
            "{:.10},{:.10},{:.4},2",
            g.latitude_deg, g.longitude_deg, g.height_m
        )
    };
    let mut ids = Vec::new();
    for i in 0..4 {
        let cloud = map(20 + i as u64, pose(i));
        // The fourth map's device says it was 5 km east.
        let geo = hint(&cloud, &pose(i), if i == 3 { 5000.0 } else { 0.0 });
        let m =
            json(upload_rest(&c, &s, &k, &format!("name=m{i}&geo={geo}"), ply(&cloud)).await).await;
        assert!(
            (m["geo"]["accuracy_m"].as_f64().unwrap_or(0.0) - 2.0).abs() < 1e-12,
            "{m}"
        );
        let jobs = merge_jobs(&m);
        // m1 and m2 are registered against the maps before them; m3 is near none of them.
        assert_eq!(jobs.len(), if i == 3 { 0 } else { i }, "m{i}: {m}");
        for j in &jobs {
            assert_eq!(wait_job(&c, &s, &k, j).await["state"], "done");
        }
        ids.push(m["id"].as_str().expect("id").to_string());
    }
    let gr = graph(&c, &s, &k).await;
    let comp = gr["components"]
        .as_array()
        .and_then(|cs| cs.iter().find(|c| c["id"] == ids[0].as_str()))
        .expect("m0's component");
    assert_eq!(comp["map_ids"].as_array().map(Vec::len), Some(3), "{gr}");
    let georef = &comp["georeference"];
    assert_eq!(georef["hints"], 3, "{gr}");
    assert!(georef["rms_m"].as_f64().unwrap_or(99.0) < 0.5, "{georef}");
    for (i, id) in ids.iter().enumerate() {
        let node = gr["nodes"]
            .as_array()
            .and_then(|ns| ns.iter().find(|n| n["map_id"] == id.as_str()))
            .expect("node");
        if i == 3 {
            assert!(
                node["geopose"].is_null(),
                "a lone map has no GeoPose: {node}"
            );
            continue;
        }
        let gp = &node["geopose"];
        let got = GeoPoint {
            latitude_deg: gp["latitude_deg"].as_f64().unwrap_or(0.0),
            longitude_deg: gp["longitude_deg"].as_f64().unwrap_or(0.0),
            height_m: gp["height_m"].as_f64().unwrap_or(0.0),
        };
        let want = enu
            .to_geo(&enu_from_world.apply(&pose(i).inverse().apply(&nalgebra::Point3::origin())));
        assert!(
            got.distance_m(&want) < 0.5,
            "m{i}: {} m off",
            got.distance_m(&want)
        );
        let scale = gp["scale"].as_f64().unwrap_or(0.0);
        let want_scale = 2.0 / pose(i).scale;
        assert!(
            (scale / want_scale - 1.0).abs() < 0.01,
            "m{i}: scale {scale} vs {want_scale}"
        );
    }
    for bad in ["91,8,0,2", "47,8,0,0", "47,8,0", "47,8,x,2", "47,181,0,2"] {
        let r = upload_rest(
            &c,
            &s,
            &k,
            &format!("name=bad&geo={bad}"),
            ply(&map(9, pose(0))),
        )
        .await;
        assert_eq!(r.status(), 400, "geo={bad}");
    }
}
