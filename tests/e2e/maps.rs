//! Map storage: uploads in every format (packed over gRPC, PLY, COLMAP tar / text / multipart),
//! a synchronous registration and its graph, merged.ply, points.ply, inline clouds, deletion.

use colabsfm_proto::v1 as pb;
use colabsfm_server::convert;
use serde_json::Value;

use crate::harness::{
    assert_close, authed, cache_lookups, error_message, graph, http, json, key, map, merge_jobs,
    next_event, node_pose, ply, pose, register_json, sim3_of, upload_grpc, upload_rest, Server,
};

/// gRPC + REST uploads, a synchronous registration checked against the known Sim(3), the graph
/// with one component, merged.ply, and COLMAP uploads (tar and multipart).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_register_and_graph() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["jobs.workers=1"]);
    let c = http();
    let mut g = s.grpc().await;

    let a = upload_grpc(&mut g, &k, "a", &map(1, pose(0)), false)
        .await
        .expect("grpc upload");
    assert_eq!(a.format, "packed");
    let b =
        json(upload_rest(&c, &s, &k, "name=b&auto_merge=false", ply(&map(2, pose(1)))).await).await;
    assert_eq!(b["format"], "ply", "{b}");
    let b_id = b["id"].as_str().expect("id").to_string();

    let pair = serde_json::json!({"source_map_id": b_id, "target_map_id": a.id, "mode": "sim3"});
    let r = register_json(&c, &s, &k, &pair).await;
    assert_eq!(r.status(), 200);
    let reg = json(r).await;
    assert_eq!(reg["job"]["state"], "done", "{reg}");
    let q = &reg["registration"]["quality"];
    assert_eq!(q["accepted"], true, "{reg}");
    // b = pose(1)·world, a = world: a_from_b = pose(1)⁻¹.
    assert_close(
        &sim3_of(&reg["registration"]["target_from_source"]),
        &pose(1).inverse(),
        "a_from_b",
    );

    // The same pair again: the worker's caches describe neither map a second time, and the
    // answer is the same.
    let before = cache_lookups(&c, &s).await;
    let again = register_json(&c, &s, &k, &pair).await;
    assert_eq!(again.status(), 200);
    let again = json(again).await;
    assert_eq!(
        again["registration"]["target_from_source"], reg["registration"]["target_from_source"],
        "{again}"
    );
    let after = cache_lookups(&c, &s).await;
    assert!(
        after.fpfh_hits >= before.fpfh_hits + 2,
        "{before:?} -> {after:?}"
    );
    assert_eq!(
        after.fpfh_misses, before.fpfh_misses,
        "{before:?} -> {after:?}"
    );

    let gr = graph(&c, &s, &k).await;
    let comps = gr["components"].as_array().expect("components");
    assert_eq!(comps.len(), 1, "{gr}");
    assert_eq!(comps[0]["anchor_map_id"], a.id.as_str());
    assert_eq!(comps[0]["map_ids"].as_array().map(Vec::len), Some(2));
    assert_close(
        &node_pose(&gr, &b_id),
        &pose(1).inverse(),
        "component_from_b",
    );

    // gRPC sees the same graph and registration.
    let gg = g
        .get_graph(authed(pb::GetGraphRequest::default(), &k))
        .await
        .expect("GetGraph")
        .into_inner();
    assert_eq!(gg.graphs[0].components.len(), 1);
    let rid = reg["registration"]["id"].as_str().expect("reg id");
    let rr = g
        .get_registration(authed(pb::GetRegistrationRequest { id: rid.into() }, &k))
        .await
        .expect("GetRegistration");
    assert_eq!(rr.into_inner().source_map_id, b_id);

    let merged = c
        .get(s.http(&format!("/graph/components/{}/merged.ply", a.id)))
        .bearer_auth(&k)
        .send()
        .await
        .expect("merged");
    assert_eq!(merged.status(), 200);
    let bytes = merged.bytes().await.expect("bytes");
    let cloud = model::sfm::formats::ply::read_ply_bytes(&bytes).expect("merged.ply parses");
    assert_eq!(
        cloud.len() as u64,
        a.num_points + b["num_points"].as_u64().unwrap_or(0)
    );

    // The stored geometry comes back as PLY.
    let r = c
        .get(s.http(&format!("/maps/{b_id}/points.ply")))
        .bearer_auth(&k)
        .send()
        .await
        .expect("points.ply");
    assert_eq!(r.status(), 200);
    let back =
        model::sfm::formats::ply::read_ply_bytes(&r.bytes().await.expect("bytes")).expect("ply");
    assert_eq!(back.len() as u64, b["num_points"].as_u64().unwrap_or(0));

    // Inline clouds over gRPC (nothing stored) and two uploads as multipart over REST.
    let inline = g
        .register(authed(
            pb::RegisterRequest {
                source: Some(pb::register_request::Source::SourceCloud(
                    convert::packed_from_cloud(&map(5, pose(2))),
                )),
                target: Some(pb::register_request::Target::TargetCloud(
                    convert::packed_from_cloud(&map(6, pose(0))),
                )),
                mode: "sim3".into(),
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect("inline register")
        .into_inner();
    let ir = inline.registration.expect("registration");
    assert!(
        ir.source_map_id.is_empty() && ir.quality.as_ref().is_some_and(|q| q.accepted),
        "{ir:?}"
    );
    assert_close(
        &convert::sim3_from_pb(ir.target_from_source.as_ref().expect("sim3")),
        &pose(2).inverse(),
        "inline",
    );
    let form = reqwest::multipart::Form::new()
        .part(
            "source",
            reqwest::multipart::Part::bytes(ply(&map(7, pose(1)))).file_name("s.ply"),
        )
        .part(
            "target",
            reqwest::multipart::Part::bytes(ply(&map(8, pose(0)))).file_name("t.ply"),
        );
    let r = c
        .post(s.http("/register?mode=sim3"))
        .bearer_auth(&k)
        .multipart(form)
        .send()
        .await
        .expect("multipart register");
    assert_eq!(r.status(), 200);
    let mr = json(r).await;
    assert_close(
        &sim3_of(&mr["registration"]["target_from_source"]),
        &pose(1).inverse(),
        "multipart",
    );
    let maps = json(
        c.get(s.http("/maps"))
            .bearer_auth(&k)
            .send()
            .await
            .expect("maps"),
    )
    .await;
    assert_eq!(
        maps["maps"].as_array().map(Vec::len),
        Some(2),
        "inline clouds are not stored"
    );

    // COLMAP: a binary model as tar (REST) and as multipart files; only geometry is kept.
    let rec = model::dataset::synth::generate(&model::dataset::synth::SynthOptions::small(), 3);
    let bin = model::sfm::formats::colmap::to_binary_bytes(&rec).expect("colmap bytes");
    let tar = colabsfm_server::ingest::tar_files(&[
        ("sparse/0/cameras.bin", &bin.cameras),
        ("sparse/0/images.bin", &bin.images),
        ("sparse/0/points3D.bin", &bin.points3d),
    ])
    .expect("tar");
    let m = json(upload_rest(&c, &s, &k, "name=colmap&auto_merge=false", tar).await).await;
    assert_eq!(
        (m["format"].as_str(), m["num_points"].as_u64()),
        (Some("colmap"), Some(rec.points.len() as u64)),
        "{m}"
    );
    let txt = model::sfm::formats::colmap::to_text(&rec).expect("colmap text");
    let tar = colabsfm_server::ingest::tar_files(&[
        ("model/cameras.txt", txt.cameras.as_bytes()),
        ("model/images.txt", txt.images.as_bytes()),
        ("model/points3D.txt", txt.points3d.as_bytes()),
    ])
    .expect("tar");
    let m = json(upload_rest(&c, &s, &k, "name=colmap-text&auto_merge=false", tar).await).await;
    assert_eq!(
        m["num_points"].as_u64(),
        Some(rec.points.len() as u64),
        "{m}"
    );
    let form = reqwest::multipart::Form::new()
        .text("name", "colmap-files")
        .text("auto_merge", "false")
        .part(
            "cameras",
            reqwest::multipart::Part::bytes(bin.cameras.clone()).file_name("cameras.bin"),
        )
        .part(
            "images",
            reqwest::multipart::Part::bytes(bin.images.clone()).file_name("images.bin"),
        )
        .part(
            "points",
            reqwest::multipart::Part::bytes(bin.points3d.clone()).file_name("points3D.bin"),
        );
    let r = c
        .post(s.http("/maps"))
        .bearer_auth(&k)
        .multipart(form)
        .send()
        .await
        .expect("multipart");
    assert_eq!(r.status(), 201);
    assert_eq!(
        json(r).await["num_points"].as_u64(),
        Some(rec.points.len() as u64)
    );

    // Deleting a map updates the graph.
    let d = c
        .delete(s.http(&format!("/maps/{b_id}")))
        .bearer_auth(&k)
        .send()
        .await
        .expect("delete");
    assert_eq!(d.status(), 200);
    let gr = graph(&c, &s, &k).await;
    assert!(gr["components"]
        .as_array()
        .expect("c")
        .iter()
        .all(|c| c["map_ids"].as_array().map(Vec::len) == Some(1)));
}

/// A retried upload with the same `Idempotency-Key` returns the first upload's map and merge
/// jobs instead of storing a copy; the key with other bytes, or with the same bytes and another
/// name or labels, is a 409; a deleted map frees it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotent_uploads_store_one_map() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["jobs.workers=0"]);
    let c = http();
    let post = |body: Vec<u8>, key: &'static str| {
        c.post(s.http("/maps?format=ply&name=a"))
            .bearer_auth(&k)
            .header("Idempotency-Key", key)
            .body(body)
            .send()
    };
    let other = json(upload_rest(&c, &s, &k, "name=other", ply(&map(9, pose(2)))).await).await;
    let body = ply(&map(1, pose(0)));
    let first = post(body.clone(), "upload-7f3a").await.expect("POST");
    assert_eq!(first.status(), 201);
    let first = json(first).await;
    assert_eq!(merge_jobs(&first).len(), 1, "{first}");
    let again = json(post(body.clone(), "upload-7f3a").await.expect("POST")).await;
    assert_eq!(again["id"], first["id"]);
    assert_eq!(merge_jobs(&again), merge_jobs(&first));
    let listed = json(
        c.get(s.http("/maps"))
            .bearer_auth(&k)
            .send()
            .await
            .expect("list"),
    )
    .await;
    assert_eq!(listed["maps"].as_array().map(Vec::len), Some(2), "{listed}");

    // The same key with other bytes, and a malformed key.
    let clash = post(ply(&map(2, pose(1))), "upload-7f3a")
        .await
        .expect("POST");
    assert_eq!(clash.status(), 409);
    // The same key and bytes with another name or other labels: 409, nothing changed.
    for query in ["format=ply&name=b", "format=ply&name=a&labels=site=x"] {
        let changed = c
            .post(s.http(&format!("/maps?{query}")))
            .bearer_auth(&k)
            .header("Idempotency-Key", "upload-7f3a")
            .body(body.clone())
            .send()
            .await
            .expect("POST");
        assert_eq!(changed.status(), 409, "{query}");
        assert!(error_message(changed)
            .await
            .contains("another name or other labels"));
    }
    let kept = json(
        c.get(s.http(&format!(
            "/maps/{}",
            first["id"].as_str().unwrap_or_default()
        )))
        .bearer_auth(&k)
        .send()
        .await
        .expect("get"),
    )
    .await;
    assert_eq!(kept["name"], "a", "{kept}");
    let bad = post(body.clone(), "has space").await.expect("POST");
    assert_eq!(bad.status(), 400);

    // gRPC carries the key as metadata.
    let mut g = s.grpc().await;
    let cloud = map(3, pose(1));
    let send = |g: &mut pb::map_service_client::MapServiceClient<tonic::transport::Channel>| {
        use prost::Message;
        let bytes = convert::packed_from_cloud(&cloud).encode_to_vec();
        let mut msgs = vec![pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Header(pb::UploadHeader {
                name: "g".into(),
                format: pb::MapFormat::Packed as i32,
                options: None,
                labels: Default::default(),
                geo: None,
                device_frame: None,
            })),
        }];
        msgs.push(pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Chunk(bytes)),
        });
        let mut req = authed(tokio_stream::iter(msgs), &k);
        req.metadata_mut()
            .insert("idempotency-key", "grpc-1".parse().expect("ascii"));
        let g = g.clone();
        async move { g.clone().upload_map(req).await }
    };
    let a = send(&mut g).await.expect("upload").into_inner();
    let b = send(&mut g).await.expect("retry").into_inner();
    assert_eq!(a.id, b.id);

    // Deleting the map frees its key.
    let id = first["id"].as_str().expect("id");
    let del = c
        .delete(s.http(&format!("/maps/{id}")))
        .bearer_auth(&k)
        .send()
        .await
        .expect("DELETE");
    assert_eq!(del.status(), 200);
    let fresh = json(post(body, "upload-7f3a").await.expect("POST")).await;
    assert_ne!(fresh["id"], first["id"]);
    let _ = other;
}

/// `ListMaps` and `GET /maps` page through a tenant's maps oldest first: every map once, in
/// upload order, across pages that a deletion and an upload in between do not disturb; a
/// page size above `limits.max_page_size` is lowered to it; a bad size or token is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lists_are_paginated() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let other = key(dir.path(), "globex", false);
    let s = Server::start(dir.path(), &["merge.auto=false", "limits.max_page_size=3"]);
    let c = http();
    let mut g = s.grpc().await;
    let small = |seed: u64| map(seed, pose(0)).select(&(0..200).collect::<Vec<_>>());
    let mut ids = Vec::new();
    for i in 0..7 {
        ids.push(
            upload_grpc(&mut g, &k, &format!("m{i}"), &small(i), false)
                .await
                .expect("upload")
                .id,
        );
    }
    upload_grpc(&mut g, &other, "theirs", &small(9), false)
        .await
        .expect("upload");

    // gRPC, pages of 2: 2 + 2 + 2 + 1.
    let list = |token: String, size: i32| pb::ListMapsRequest {
        page_size: size,
        page_token: token,
        ..Default::default()
    };
    let mut seen = Vec::new();
    let mut sizes = Vec::new();
    let mut token = String::new();
    loop {
        let page = g
            .list_maps(authed(list(token.clone(), 2), &k))
            .await
            .expect("list")
            .into_inner();
        sizes.push(page.maps.len());
        seen.extend(page.maps.into_iter().map(|m| m.id));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
        if sizes.len() == 1 {
            // Between pages: the first map (already listed) is deleted, one is uploaded.
            let r = g
                .delete_map(authed(pb::DeleteMapRequest { id: ids[0].clone() }, &k))
                .await
                .expect("delete");
            assert!(r.into_inner().deleted);
            ids.push(
                upload_grpc(&mut g, &k, "late", &small(8), false)
                    .await
                    .expect("upload")
                    .id,
            );
        }
    }
    assert_eq!(seen, ids, "every map once, oldest first");
    assert_eq!(sizes, vec![2, 2, 2, 2]);

    // REST: no size = the maximum (3); a larger one is lowered to it.
    let get = |q: String| {
        let c = c.clone();
        let url = s.http(&format!("/maps{q}"));
        let k = k.clone();
        async move { c.get(url).bearer_auth(k).send().await.expect("GET /maps") }
    };
    let first = json(get(String::new()).await).await;
    assert_eq!(first["maps"].as_array().map(Vec::len), Some(3), "{first}");
    let big = json(get("?page_size=1000".into()).await).await;
    assert_eq!(big["maps"].as_array().map(Vec::len), Some(3));
    let token = first["next_page_token"]
        .as_str()
        .expect("token")
        .to_string();
    let mut rest: Vec<String> = first["maps"]
        .as_array()
        .expect("maps")
        .iter()
        .map(|m| m["id"].as_str().unwrap_or_default().to_string())
        .collect();
    let mut t = token;
    while !t.is_empty() {
        let page = json(get(format!("?page_size=3&page_token={t}")).await).await;
        rest.extend(
            page["maps"]
                .as_array()
                .expect("maps")
                .iter()
                .map(|m| m["id"].as_str().unwrap_or_default().to_string()),
        );
        t = page["next_page_token"]
            .as_str()
            .unwrap_or_default()
            .to_string();
    }
    assert_eq!(rest, ids[1..]);

    // Refusals: 400 / INVALID_ARGUMENT naming the field.
    for q in [
        "?page_size=-1",
        "?page_token=bogus",
        "?page_token=m1.zz",
        "?pagesize=2",
    ] {
        let r = get(q.into()).await;
        assert_eq!(r.status(), 400, "{q}");
    }
    let st = g
        .list_maps(authed(list("bogus".into(), 0), &k))
        .await
        .expect_err("bad token");
    assert_eq!(st.code(), tonic::Code::InvalidArgument);
    assert!(st.message().contains("page_token"), "{}", st.message());
    let st = g
        .list_maps(authed(list(String::new(), -3), &k))
        .await
        .expect_err("negative size");
    assert!(st.message().contains("page_size"), "{}", st.message());
}

/// Labels set at upload (REST query, gRPC header) come back on the map, filter lists, and are
/// replaced by UpdateMap / `PATCH /maps/{id}`, which also renames (the graph shows the new
/// name, watchers get `map_updated`). Bad labels and names are refused; other tenants and
/// read-only keys cannot update.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn maps_carry_labels_and_can_be_renamed() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let other = key(dir.path(), "globex", false);
    let (reader, _) = crate::harness::admin(dir.path(), &["create-key", "acme", "--read-only"]);
    let reader = reader.trim().to_string();
    let s = Server::start(dir.path(), &["merge.auto=false"]);
    let c = http();
    let mut g = s.grpc().await;
    let small = |seed: u64| ply(&map(seed, pose(0)).select(&(0..200).collect::<Vec<_>>()));

    let r = upload_rest(&c, &s, &k, "name=hall&labels=site=hq,floor=2", small(1)).await;
    assert_eq!(r.status(), 201);
    let hall = json(r).await;
    assert_eq!(
        hall["labels"],
        serde_json::json!({"floor": "2", "site": "hq"})
    );
    let hall_id = hall["id"].as_str().expect("id").to_string();
    let header = pb::UploadMapRequest {
        msg: Some(pb::upload_map_request::Msg::Header(pb::UploadHeader {
            name: "lab".into(),
            format: pb::MapFormat::Ply as i32,
            options: None,
            labels: [("site".to_string(), "lab".to_string())].into(),
            geo: None,
            device_frame: None,
        })),
    };
    let chunk = pb::UploadMapRequest {
        msg: Some(pb::upload_map_request::Msg::Chunk(small(2))),
    };
    let lab = g
        .upload_map(authed(tokio_stream::iter(vec![header, chunk]), &k))
        .await
        .expect("gRPC upload")
        .into_inner();
    assert_eq!(lab.labels.get("site").map(String::as_str), Some("lab"));

    // Filters: by one label, by two, by one nobody has.
    let ids = |v: Value| -> Vec<String> {
        v["maps"]
            .as_array()
            .expect("maps")
            .iter()
            .map(|m| m["id"].as_str().unwrap_or_default().to_string())
            .collect()
    };
    let list = |q: &str| {
        let url = s.http(&format!("/maps{q}"));
        let (c, k) = (c.clone(), k.clone());
        async move { c.get(url).bearer_auth(k).send().await.expect("GET /maps") }
    };
    assert_eq!(
        ids(json(list("?labels=site=hq").await).await),
        vec![hall_id.clone()]
    );
    assert_eq!(
        ids(json(list("?labels=site=hq,floor=2").await).await),
        vec![hall_id.clone()]
    );
    assert!(ids(json(list("?labels=site=hq,floor=3").await).await).is_empty());
    let by_grpc = g
        .list_maps(authed(
            pb::ListMapsRequest {
                labels: [("site".to_string(), "lab".to_string())].into(),
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect("list")
        .into_inner();
    assert_eq!(
        by_grpc
            .maps
            .iter()
            .map(|m| m.id.clone())
            .collect::<Vec<_>>(),
        vec![lab.id.clone()]
    );

    // Rename and replace labels over REST; the graph shows the new name.
    let mut watch = g
        .watch_graph(authed(pb::WatchGraphRequest {}, &k))
        .await
        .expect("watch")
        .into_inner();
    assert_eq!(
        watch
            .message()
            .await
            .expect("stream")
            .expect("snapshot")
            .kind,
        "snapshot"
    );
    let patch = |id: &str, key: &str, body: Value| {
        let url = s.http(&format!("/maps/{id}"));
        let (c, key) = (c.clone(), key.to_string());
        async move {
            c.patch(url)
                .bearer_auth(key)
                .json(&body)
                .send()
                .await
                .expect("PATCH")
        }
    };
    let r = patch(
        &hall_id,
        &k,
        serde_json::json!({"name": "main hall", "labels": {"site": "hq2"}}),
    )
    .await;
    assert_eq!(r.status(), 200);
    let updated = json(r).await;
    assert_eq!(updated["name"], "main hall");
    assert_eq!(updated["labels"], serde_json::json!({"site": "hq2"}));
    let ev = next_event(&mut watch).await;
    assert_eq!(
        (ev.kind.as_str(), ev.map_id.as_str()),
        ("map_updated", hall_id.as_str())
    );
    let gr = graph(&c, &s, &k).await;
    let node = gr["nodes"]
        .as_array()
        .expect("nodes")
        .iter()
        .find(|n| n["map_id"] == hall_id.as_str())
        .cloned()
        .expect("node");
    assert_eq!(node["name"], "main hall");
    // Only labels over gRPC: the name stays; an empty set clears them.
    let cleared = g
        .update_map(authed(
            pb::UpdateMapRequest {
                id: hall_id.clone(),
                name: None,
                labels: Some(pb::Labels::default()),
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect("update")
        .into_inner();
    assert_eq!(cleared.name, "main hall");
    assert!(cleared.labels.is_empty());

    // Refusals.
    for body in [
        serde_json::json!({"labels": {"Site": "x"}}),
        serde_json::json!({"labels": {"site": "a b"}}),
        serde_json::json!({"name": "bad\u{7}name"}),
        serde_json::json!({"name": ""}),
        serde_json::json!({"nmae": "typo"}),
        // serde would read an array as the struct's fields in order: not an object, refused.
        serde_json::json!(["renamed", null]),
        serde_json::json!(null),
    ] {
        let r = patch(&hall_id, &k, body.clone()).await;
        assert_eq!(r.status(), 400, "{body}");
    }
    let r = c
        .post(s.http("/v1/register"))
        .bearer_auth(&k)
        .json(&serde_json::json!([hall_id, hall_id]))
        .send()
        .await
        .expect("register");
    assert_eq!(r.status(), 400, "an array is not a register body");
    assert_eq!(
        upload_rest(&c, &s, &k, "labels=novalue", small(3))
            .await
            .status(),
        400
    );
    assert_eq!(
        patch(&hall_id, &other, serde_json::json!({"name": "x"}))
            .await
            .status(),
        404
    );
    assert_eq!(
        patch(&hall_id, &reader, serde_json::json!({"name": "x"}))
            .await
            .status(),
        403
    );
    assert_eq!(
        patch("map_nope", &k, serde_json::json!({"name": "x"}))
            .await
            .status(),
        404
    );
    let st = g
        .update_map(authed(
            pb::UpdateMapRequest {
                id: lab.id.clone(),
                name: Some("y".into()),
                labels: None,
                ..Default::default()
            },
            &other,
        ))
        .await
        .expect_err("other tenant");
    assert_eq!(st.code(), tonic::Code::NotFound);
}
