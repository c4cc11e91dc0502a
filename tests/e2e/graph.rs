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
