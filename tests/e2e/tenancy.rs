//! Tenancy bounds: key grants (operator keys read every tenant and write nothing unless
//! granted; read-only user keys) and per-tenant quotas (maps, stored bytes, request rate)
//! answered with 429 + Retry-After / RESOURCE_EXHAUSTED without touching other tenants.

use crate::harness::{
    admin, delete_map, error_message, http, json, key, map, map_ids, ply, pose, register_json,
    upload_grpc, upload_rest, Server,
};

/// A small generated map as PLY bytes.
fn small(seed: u64) -> Vec<u8> {
    ply(&map(seed, pose(seed as usize)).select(&(0..300).collect::<Vec<_>>()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operators_read_everything_and_write_only_when_granted() {
    let dir = tempfile::tempdir().expect("tempdir");
    let user = key(dir.path(), "acme", false);
    let other = key(dir.path(), "globex", false);
    let op = key(dir.path(), "ops", true);
    let (op_rw, _) = admin(
        dir.path(),
        &["create-key", "ops", "--operator", "--grant-write"],
    );
    let (viewer, _) = admin(dir.path(), &["create-key", "acme", "--read-only"]);
    let (op_rw, viewer) = (op_rw.trim().to_string(), viewer.trim().to_string());
    let s = Server::start(dir.path(), &["merge.auto=false"]);
    let c = http();

    let r = upload_rest(&c, &s, &user, "name=a", small(1)).await;
    assert_eq!(r.status(), 201);
    let id = json(r).await["id"].as_str().expect("id").to_string();

    // Reads: the operator sees another tenant's map; a user of another tenant does not.
    let get = |k: &str, path: String| {
        let (c, url, k) = (c.clone(), s.http(&path), k.to_string());
        async move { c.get(url).bearer_auth(k).send().await.expect("GET") }
    };
    assert_eq!(get(&op, format!("/maps/{id}")).await.status(), 200);
    assert_eq!(
        get(&op, format!("/maps/{id}/points.ply")).await.status(),
        200
    );
    assert_eq!(get(&other, format!("/maps/{id}")).await.status(), 404);
    assert_eq!(get(&viewer, format!("/maps/{id}")).await.status(), 200);

    // Writes: refused with 403 for the operator and the read-only key, nothing changes.
    for k in [&op, &viewer] {
        let r = upload_rest(&c, &s, k, "name=b", small(2)).await;
        assert_eq!(r.status(), 403);
        let msg = error_message(r).await;
        assert!(msg.contains("write"), "{msg}");
        assert_eq!(delete_map(&c, &s, k, &id).await.status(), 403);
        let body = serde_json::json!({"source_map_id": id, "target_map_id": id});
        assert_eq!(register_json(&c, &s, k, &body).await.status(), 403);
    }
    let mut g = s.grpc().await;
    let cloud = map(3, pose(3)).select(&(0..300).collect::<Vec<_>>());
    let st = upload_grpc(&mut g, &op, "c", &cloud, false)
        .await
        .expect_err("operator upload");
    assert_eq!(st.code(), tonic::Code::PermissionDenied, "{st:?}");
    assert_eq!(
        get(&user, format!("/maps/{id}")).await.status(),
        200,
        "kept"
    );

    // A granted operator key writes (its own tenant).
    let r = upload_rest(&c, &s, &op_rw, "name=d", small(4)).await;
    assert_eq!(r.status(), 201);
    let (listed, _) = admin(dir.path(), &["list-keys", "--tenant", "ops"]);
    assert!(
        listed.contains("\toperator\tread-only\t") && listed.contains("\toperator\tread-write\t"),
        "{listed}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn map_quotas_are_per_tenant_and_answer_429() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = key(dir.path(), "acme", false);
    let b = key(dir.path(), "globex", false);
    let s = Server::start(dir.path(), &["merge.auto=false", "quota.max_maps=2"]);
    let c = http();
    let mut ids = Vec::new();
    for i in 0..2 {
        let r = upload_rest(&c, &s, &a, "", small(i)).await;
        assert_eq!(r.status(), 201);
        ids.push(json(r).await["id"].as_str().expect("id").to_string());
    }
    let r = upload_rest(&c, &s, &a, "", small(5)).await;
    assert_eq!(r.status(), 429);
    assert!(r.headers().get("retry-after").is_some());
    let msg = error_message(r).await;
    assert!(msg.contains("quota.max_maps = 2"), "{msg}");
    let mut g = s.grpc().await;
    let cloud = map(6, pose(6)).select(&(0..300).collect::<Vec<_>>());
    let st = upload_grpc(&mut g, &a, "g", &cloud, false)
        .await
        .expect_err("over quota");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    assert!(st.metadata().get("retry-after").is_some());
    // Another tenant is not affected; a deletion frees a place.
    assert_eq!(upload_rest(&c, &s, &b, "", small(7)).await.status(), 201);
    assert_eq!(delete_map(&c, &s, &a, &ids[0]).await.status(), 200);
    assert_eq!(upload_rest(&c, &s, &a, "", small(8)).await.status(), 201);
    assert_eq!(map_ids(&c, &s, &a).await.len(), 2);
    drop(s);

    // Stored bytes: a bound below one small map refuses it and stores nothing.
    let s = Server::start(
        dir.path(),
        &["merge.auto=false", "quota.max_stored_bytes=1000"],
    );
    let r = upload_rest(&c, &s, &b, "", small(9)).await;
    assert_eq!(r.status(), 429);
    let msg = error_message(r).await;
    assert!(msg.contains("quota.max_stored_bytes = 1000"), "{msg}");
    assert_eq!(map_ids(&c, &s, &b).await.len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_rate_is_limited_per_tenant() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = key(dir.path(), "acme", false);
    let b = key(dir.path(), "globex", false);
    let s = Server::start(dir.path(), &["quota.requests_per_s=0.5", "quota.burst=3"]);
    let c = http();
    let get = |k: &str| {
        let (c, url, k) = (c.clone(), s.http("/maps"), k.to_string());
        async move { c.get(url).bearer_auth(k).send().await.expect("GET") }
    };
    for _ in 0..3 {
        assert_eq!(get(&a).await.status(), 200);
    }
    let r = get(&a).await;
    assert_eq!(r.status(), 429);
    let wait: u64 = r
        .headers()
        .get("retry-after")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok())
        .expect("retry-after");
    assert!((1..=2).contains(&wait), "retry-after {wait}");
    assert!(error_message(r)
        .await
        .contains("quota.requests_per_s = 0.5"));
    // gRPC shares the bucket.
    let mut g = s.grpc().await;
    let st = g
        .list_maps(crate::harness::authed(
            colabsfm_proto::v1::ListMapsRequest::default(),
            &a,
        ))
        .await
        .expect_err("rate");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    // Other tenants and unauthenticated probes are not counted against it.
    assert_eq!(get(&b).await.status(), 200);
    let h = c.get(s.http("/healthz")).send().await.expect("healthz");
    assert_eq!(h.status(), 200);
    let m = crate::harness::metrics_text(&c, &s).await;
    assert!(
        crate::harness::metric_value(&m, "colabsfm_quota_rejected_total") >= 2,
        "{m}"
    );
    // After the wait a token is back.
    tokio::time::sleep(std::time::Duration::from_secs(wait)).await;
    assert_eq!(get(&a).await.status(), 200);
}
