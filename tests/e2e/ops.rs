//! Operations: a full queue (429 / RESOURCE_EXHAUSTED), WatchGraph events, operator keys,
//! health, readiness, Prometheus metrics, gRPC health and server reflection.

use colabsfm_proto::v1 as pb;
use tonic::transport::Channel;

use crate::harness::{
    admin, admin_fails, authed, graph, http, json, key, map, map_ids, merge_jobs, metric_value,
    metrics_text, next_event, ply, pose, postgres, register_json, run_admin, sqlite_only,
    upload_grpc, upload_rest, wait_job, Server,
};

/// A full queue answers 429 with Retry-After / RESOURCE_EXHAUSTED; WatchGraph streams changes;
/// health, readiness, metrics and gRPC health answer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_queue_watch_and_ops() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let op = key(dir.path(), "ops", true);
    let s = Server::start(
        dir.path(),
        &[
            "jobs.workers=0",
            "jobs.queue_capacity=2",
            "merge.auto=false",
        ],
    );
    let c = http();
    let mut g = s.grpc().await;

    let mut watch = g
        .watch_graph(authed(pb::WatchGraphRequest {}, &k))
        .await
        .expect("watch")
        .into_inner();
    let first = watch.message().await.expect("stream").expect("snapshot");
    assert_eq!(first.kind, "snapshot");

    let small = map(1, pose(0)).select(&(0..300).collect::<Vec<_>>());
    let a = upload_grpc(&mut g, &k, "a", &small, false)
        .await
        .expect("upload");
    let ev = next_event(&mut watch).await;
    assert_eq!(
        (ev.kind.as_str(), ev.map_id.as_str()),
        ("map_added", a.id.as_str())
    );
    assert_eq!(ev.graph.map(|g| g.nodes.len()), Some(1));

    let body = serde_json::json!({"source_map_id": a.id, "target_map_id": a.id, "async": true});
    for _ in 0..2 {
        let r = register_json(&c, &s, &k, &body).await;
        assert_eq!(r.status(), 202);
    }
    let r = register_json(&c, &s, &k, &body).await;
    assert_eq!(r.status(), 429);
    assert!(r.headers().get("retry-after").is_some());
    let st = g
        .register(authed(
            pb::RegisterRequest {
                source: Some(pb::register_request::Source::SourceMapId(a.id.clone())),
                target: Some(pb::register_request::Target::TargetMapId(a.id.clone())),
                r#async: true,
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect_err("queue full");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);

    // Operator keys read every tenant's graph; user keys only their own.
    let all = json(
        c.get(s.http("/graph"))
            .bearer_auth(&op)
            .send()
            .await
            .expect("graph"),
    )
    .await;
    assert_eq!(all["graphs"].as_array().map(Vec::len), Some(2));
    let r = c
        .get(s.http("/graph?tenant=ops"))
        .bearer_auth(&k)
        .send()
        .await
        .expect("graph other");
    assert_eq!(r.status(), 403);

    assert_eq!(
        c.get(s.http("/healthz"))
            .send()
            .await
            .expect("healthz")
            .status(),
        200
    );
    assert_eq!(
        c.get(s.http("/readyz"))
            .send()
            .await
            .expect("readyz")
            .status(),
        200
    );
    let m = metrics_text(&c, &s).await;
    assert_eq!(metric_value(&m, "colabsfm_jobs_queued"), 2, "{m}");
    assert_eq!(metric_value(&m, "colabsfm_queue_full_total"), 2, "{m}");
    let channel = Channel::from_shared(format!("http://{}", s.addr))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "colabsfm.v1.MapService".into(),
        })
        .await
        .expect("health")
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    // Server reflection lists the services.
    use tonic_reflection::pb::v1 as refl;
    let channel = Channel::from_shared(format!("http://{}", s.addr))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    let mut rc = refl::server_reflection_client::ServerReflectionClient::new(channel);
    let req = refl::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            refl::server_reflection_request::MessageRequest::ListServices(String::new()),
        ),
    };
    let mut replies = rc
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .expect("reflection")
        .into_inner();
    let reply = replies.message().await.expect("reply").expect("one reply");
    let Some(refl::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        reply.message_response
    else {
        panic!("unexpected reflection reply {reply:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.iter().any(|n| n == "colabsfm.v1.MapService"),
        "{names:?}"
    );
}

/// Logs written to a pipe (a file, a collector) are plain text: no ANSI colour codes.
#[test]
fn logs_off_a_terminal_have_no_colour_codes() {
    use std::io::Read;
    let dir = tempfile::tempdir().expect("tempdir");
    let mut s = Server::start_with_stderr(dir.path(), &[], std::process::Stdio::piped());
    let mut stderr = s.take_stderr().expect("stderr");
    s.kill9();
    let mut log = String::new();
    stderr.read_to_string(&mut log).expect("read stderr");
    assert!(log.contains("colabsfm serving gRPC and REST"), "{log}");
    assert!(!log.contains('\u{1b}'), "colour codes in the log:\n{log:?}");
}

/// Automatic merge jobs are the server's backlog: with a queue of 4 (3 per tenant) and no
/// worker draining it, eight uploads that fan out 0 + 1 + … + 7 = 28 merge jobs are all
/// accepted, none answered 429, every job queued as kind `merge`. Requested registrations keep
/// the queue's bounds to themselves: the tenant's share (3), then the whole queue (4), then 429
/// naming the bound — untouched by the 28 merges.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_are_never_refused_for_merge_backlog() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let other = key(dir.path(), "globex", false);
    let s = Server::start(
        dir.path(),
        &[
            "jobs.workers=0",
            "jobs.queue_capacity=4",
            "jobs.tenant_queue_capacity=3",
        ],
    );
    let c = http();
    let mut g = s.grpc().await;
    let small = |seed: u64| map(seed, pose(seed as usize)).select(&(0..300).collect::<Vec<_>>());
    let mut first = None;
    for i in 0..8u64 {
        let name = format!("m{i}");
        let m = if i % 2 == 0 {
            upload_grpc(&mut g, &k, &name, &small(i + 1), true)
                .await
                .expect("upload over gRPC")
        } else {
            let r = upload_rest(&c, &s, &k, &format!("name={name}"), ply(&small(i + 1))).await;
            assert_eq!(r.status(), 201, "{name}");
            let m = json(r).await;
            pb::Map {
                id: m["id"].as_str().expect("id").to_string(),
                merge_job_ids: merge_jobs(&m),
                ..Default::default()
            }
        };
        assert_eq!(m.merge_job_ids.len(), i as usize, "{name}");
        first.get_or_insert(m.id);
    }
    let jobs = json(
        c.get(s.http("/jobs?state=queued&page_size=100"))
            .bearer_auth(&k)
            .send()
            .await
            .expect("list"),
    )
    .await;
    let queued = jobs["jobs"].as_array().expect("jobs");
    assert_eq!(queued.len(), 28, "{jobs}");
    assert!(queued.iter().all(|j| j["kind"] == "merge"), "{jobs}");

    // Requested registrations: the tenant's share of 3 ...
    let a = first.expect("a map");
    let body = serde_json::json!({"source_map_id": a, "target_map_id": a, "async": true});
    for _ in 0..3 {
        assert_eq!(register_json(&c, &s, &k, &body).await.status(), 202);
    }
    let r = register_json(&c, &s, &k, &body).await;
    assert_eq!(r.status(), 429);
    assert!(r
        .text()
        .await
        .expect("body")
        .contains("jobs.tenant_queue_capacity"));
    // ... and another tenant has the last place of the 4.
    let x = upload_grpc(&mut g, &other, "x", &small(9), false)
        .await
        .expect("upload");
    let body = serde_json::json!({"source_map_id": x.id, "target_map_id": x.id, "async": true});
    assert_eq!(register_json(&c, &s, &other, &body).await.status(), 202);
    let r = register_json(&c, &s, &other, &body).await;
    assert_eq!(r.status(), 429);
    let text = r.text().await.expect("body");
    assert!(text.contains("jobs.queue_capacity"), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auto_merge_true_is_refused_when_the_server_does_not_merge() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["merge.auto=false"]);
    let mut g = s.grpc().await;
    let small = map(1, pose(0)).select(&(0..300).collect::<Vec<_>>());
    let st = upload_grpc(&mut g, &k, "a", &small, true)
        .await
        .expect_err("auto_merge=true with merge.auto=false");
    assert_eq!(st.code(), tonic::Code::InvalidArgument);
    assert!(st.message().contains("merge.auto"), "{}", st.message());
    let c = http();
    let maps = json(
        c.get(s.http("/maps"))
            .bearer_auth(&k)
            .send()
            .await
            .expect("list"),
    )
    .await;
    assert_eq!(maps["maps"].as_array().map(Vec::len), Some(0), "{maps}");
}

/// Keys have public ids: `admin list-keys` shows them (never a secret), `admin revoke-key`
/// takes one, a second key works beside the first during a rotation, and an expired key is
/// refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_are_listed_revoked_by_id_and_expire() {
    use crate::harness::admin;
    let dir = tempfile::tempdir().expect("tempdir");
    let (old, made) = admin(
        dir.path(),
        &["create-key", "acme", "--create-tenant", "--label", "old"],
    );
    let old = old.trim().to_string();
    let old_id = made
        .trim()
        .strip_prefix("key id ")
        .expect("key id line")
        .to_string();
    let (new, _) = admin(dir.path(), &["create-key", "acme", "--label", "new"]);
    let new = new.trim().to_string();
    let (short, _) = admin(
        dir.path(),
        &[
            "create-key",
            "acme",
            "--label",
            "short",
            "--expires-in-days",
            "0.00002",
        ],
    );
    let short = short.trim().to_string();
    let s = Server::start(dir.path(), &[]);
    let c = http();
    let status = |k: String| {
        let c = c.clone();
        let url = s.http("/maps");
        async move {
            c.get(url)
                .bearer_auth(k)
                .send()
                .await
                .expect("GET")
                .status()
        }
    };
    assert_eq!(status(old.clone()).await, 200);
    assert_eq!(status(new.clone()).await, 200);

    let (listed, _) = admin(dir.path(), &["list-keys", "--tenant", "acme"]);
    assert!(listed.contains(&old_id), "{listed}");
    assert_eq!(listed.lines().count(), 4, "{listed}");
    for secret in [&old, &new, &short] {
        assert!(!listed.contains(&secret[5..]), "a secret in the listing");
    }
    admin(dir.path(), &["revoke-key", &old_id]);
    assert_eq!(status(old).await, 401);
    assert_eq!(status(new).await, 200);
    // 0.00002 days is 1.7 s.
    tokio::time::sleep(std::time::Duration::from_millis(2000)).await;
    assert_eq!(status(short).await, 401);
    let (listed, _) = admin(dir.path(), &["list-keys"]);
    assert!(
        listed.contains("\trevoked") && listed.contains("\texpired"),
        "{listed}"
    );
}

/// `admin backup` beside a running server writes the state at one instant; `admin restore`
/// turns it into a new data folder that serves the same keys, maps and graph. Neither
/// overwrites anything.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn backup_while_serving_and_restore_elsewhere() {
    if sqlite_only("backup_while_serving_and_restore_elsewhere") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &[]);
    let c = http();
    let (ids, before) = two_merged_maps(&c, &s, &k).await;

    let backups = tempfile::tempdir().expect("tempdir");
    let file = backups.path().join("colabsfm-backup.db");
    let file_arg = file.to_str().expect("utf8 path");
    let (out, _) = admin(dir.path(), &["backup", "--out", file_arg]);
    assert!(out.contains("2 maps, 1 registrations"), "{out}");
    assert!(out.contains("no violations"), "{out}");
    // After the backup: a third map, not in the copy.
    let r = upload_rest(&c, &s, &k, "name=c", ply(&map(2, pose(2)))).await;
    assert_eq!(r.status(), 201);
    // A second backup to the same file is refused and leaves it as it was.
    let size = std::fs::metadata(&file).expect("backup").len();
    let again = admin_fails(dir.path(), &["backup", "--out", file_arg]);
    assert!(again.contains("never overwrites"), "{again}");
    assert_eq!(std::fs::metadata(&file).expect("backup").len(), size);
    drop(s);

    let restored = tempfile::tempdir().expect("tempdir");
    let (out, _) = admin(restored.path(), &["restore", "--from", file_arg]);
    assert!(out.contains("2 maps"), "{out}");
    // Restoring over an existing database is refused.
    let over = admin_fails(restored.path(), &["restore", "--from", file_arg]);
    assert!(over.contains("move the old database away"), "{over}");

    serves_the_backup(&c, restored.path(), &k, ids, &before).await;
}

/// A map row whose geometry no longer decodes (written before uploads were checked, or damaged
/// on disk) is named by `admin check` (exit 1) and carried by `admin backup` and `admin
/// restore`, which succeed for everyone else: the restored store serves the other maps.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damaged_map_row_does_not_poison_backup_and_restore() {
    if sqlite_only("a_damaged_map_row_does_not_poison_backup_and_restore") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &[]);
    let c = http();
    let (ids, _) = two_merged_maps(&c, &s, &k).await;
    let r = upload_rest(
        &c,
        &s,
        &k,
        "name=bad&auto_merge=false",
        ply(&map(2, pose(2))),
    )
    .await;
    assert_eq!(r.status(), 201);
    let bad = json(r).await["id"].as_str().expect("id").to_string();
    let url = format!("sqlite://{}", dir.path().join("colabsfm.db").display());
    let pool = sqlx::SqlitePool::connect(&url)
        .await
        .expect("open the store");
    sqlx::query("UPDATE maps SET cloud = x'0102' WHERE id = ?")
        .bind(&bad)
        .execute(&pool)
        .await
        .expect("damage one row");
    pool.close().await;
    drop(s);

    let out = run_admin(dir.path(), &["check"]);
    assert!(!out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains(&bad) && text.contains("1 damaged maps"),
        "{text}"
    );

    let backups = tempfile::tempdir().expect("tempdir");
    let file = backups.path().join("colabsfm-backup.db");
    let file_arg = file.to_str().expect("utf8 path");
    let (out, _) = admin(dir.path(), &["backup", "--out", file_arg]);
    assert!(out.contains(&format!("damaged: map {bad}")), "{out}");
    assert!(
        out.contains("3 maps") && out.contains("1 damaged maps"),
        "{out}"
    );
    let restored = tempfile::tempdir().expect("tempdir");
    let (out, _) = admin(restored.path(), &["restore", "--from", file_arg]);
    assert!(out.contains(&format!("damaged: map {bad}")), "{out}");
    assert!(out.contains("restored"), "{out}");
    let s = Server::start(restored.path(), &[]);
    for id in &ids {
        let r = c
            .get(s.http(&format!("/maps/{id}/points.ply")))
            .bearer_auth(&k)
            .send()
            .await
            .expect("answered");
        assert_eq!(r.status(), 200, "map {id} of the restored store");
    }
}

/// A map whose descriptor has no place words (stored before they existed) gets them from
/// `admin redescribe` beside the running server; maps that have them are left alone, and a
/// second run finds nothing to do.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_redescribe_gives_old_maps_their_place_words() {
    if sqlite_only("admin_redescribe_gives_old_maps_their_place_words") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &[]);
    let c = http();
    let mut ids = Vec::new();
    for i in 0..3u64 {
        let r = upload_rest(
            &c,
            &s,
            &k,
            &format!("name=m{i}&auto_merge=false"),
            ply(&map(i, pose(i as usize))),
        )
        .await;
        assert_eq!(r.status(), 201);
        ids.push(json(r).await["id"].as_str().expect("id").to_string());
    }
    let url = format!("sqlite://{}", dir.path().join("colabsfm.db").display());
    let pool = sqlx::SqlitePool::connect(&url)
        .await
        .expect("open the store");
    let descriptor = |id: String| {
        let pool = pool.clone();
        async move {
            let d: String = sqlx::query_scalar("SELECT descriptor FROM maps WHERE id = ?")
                .bind(id)
                .fetch_one(&pool)
                .await
                .expect("descriptor");
            serde_json::from_str::<serde_json::Value>(&d).expect("json")
        }
    };
    let before = descriptor(ids[1].clone()).await;
    assert!(before["vocabulary"].is_string(), "{before}");
    sqlx::query("UPDATE maps SET descriptor = json_remove(descriptor, '$.words', '$.vocabulary') WHERE id = ?")
        .bind(&ids[1])
        .execute(&pool)
        .await
        .expect("strip the words");
    assert!(descriptor(ids[1].clone()).await["words"].is_null());

    let (out, _) = admin(dir.path(), &["redescribe"]);
    assert!(
        out.contains("redescribed 1 maps; 2 already had this build's words; 0 damaged"),
        "{out}"
    );
    let after = descriptor(ids[1].clone()).await;
    assert_eq!(after["vocabulary"], before["vocabulary"], "{after}");
    assert_eq!(after["words"], before["words"]);
    let (out, _) = admin(dir.path(), &["redescribe"]);
    assert!(out.contains("redescribed 0 maps; 3 already"), "{out}");
    pool.close().await;
}

/// Uploads two overlapping maps to `s` and waits for their merge: their ids and the graph.
async fn two_merged_maps(
    c: &reqwest::Client,
    s: &Server,
    k: &str,
) -> (Vec<String>, serde_json::Value) {
    let mut ids = Vec::new();
    for (i, name) in ["a", "b"].iter().enumerate() {
        let r = upload_rest(
            c,
            s,
            k,
            &format!("name={name}"),
            ply(&map(i as u64, pose(i))),
        )
        .await;
        assert_eq!(r.status(), 201);
        let up = json(r).await;
        for job in merge_jobs(&up) {
            assert_eq!(wait_job(c, s, k, &job).await["state"], "done");
        }
        ids.push(up["id"].as_str().expect("id").to_string());
    }
    let before = graph(c, s, k).await;
    assert_eq!(
        before["components"].as_array().map(Vec::len),
        Some(1),
        "{before}"
    );
    (ids, before)
}

/// A server on the restored store `dir` holds exactly the maps `ids` and the graph `before`
/// of the backup's instant.
async fn serves_the_backup(
    c: &reqwest::Client,
    dir: &std::path::Path,
    k: &str,
    mut ids: Vec<String>,
    before: &serde_json::Value,
) {
    let s = Server::start(dir, &[]);
    let mut got = map_ids(c, &s, k).await;
    got.sort();
    ids.sort();
    assert_eq!(
        got, ids,
        "the restored store holds the maps of the backup's instant"
    );
    assert_eq!(&graph(c, &s, k).await, before);
}

/// The PostgreSQL backup recipe (`deploy/postgres/backup.sh`, `restore.sh`: pg_dump's online
/// snapshot, then a copy of the object folder, pg_restore into a new database) round-trips a
/// serving store: the restored
/// database passes `admin check` and serves the maps and graph of the backup's instant. The
/// scripts refuse an existing backup file and a database that has tables.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_backup_while_serving_and_restore_into_a_new_database() {
    let Some(server) = postgres() else {
        eprintln!("postgres_backup: skipped (needs PostgreSQL: COLABSFM_TEST_POSTGRES)");
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &[]);
    let c = http();
    let (ids, before) = two_merged_maps(&c, &s, &k).await;
    let url = std::fs::read_to_string(dir.path().join("postgres-url")).expect("database url");

    let script = |name: &str| format!("{}/../deploy/postgres/{name}", env!("CARGO_MANIFEST_DIR"));
    let run = |args: &[&str]| {
        std::process::Command::new("bash")
            .args(args)
            .output()
            .expect("run a backup script")
    };
    let backups = tempfile::tempdir().expect("tempdir");
    let file = backups.path().join("colabsfm.dump");
    let file_arg = file.to_str().expect("utf8 path");
    let out = run(&[&script("backup.sh"), &url, file_arg]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Then the map geometry's object folder (harness::store_flags), as the recipe says.
    let restored = tempfile::tempdir().expect("tempdir");
    let copied = std::process::Command::new("cp")
        .arg("-a")
        .arg(dir.path().join("objects"))
        .arg(restored.path().join("objects"))
        .status()
        .expect("cp");
    assert!(copied.success());
    // After the backup: a third map, not in the copy.
    let r = upload_rest(&c, &s, &k, "name=c", ply(&map(2, pose(2)))).await;
    assert_eq!(r.status(), 201);
    let again = run(&[&script("backup.sh"), &url, file_arg]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("never overwrites"));
    drop(s);

    let new_url = colabsfm_server::store::create_test_database(&server)
        .await
        .expect("a new database");
    std::fs::write(restored.path().join("postgres-url"), &new_url).expect("write url");
    let out = run(&[&script("restore.sh"), file_arg, &new_url]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let over = run(&[&script("restore.sh"), file_arg, &new_url]);
    assert!(!over.status.success());
    assert!(String::from_utf8_lossy(&over.stderr).contains("new, empty database"));
    let (out, _) = admin(restored.path(), &["check"]);
    assert!(out.contains("2 maps, 1 registrations"), "{out}");
    assert!(out.contains(": 0 violations"), "{out}");

    serves_the_backup(&c, restored.path(), &k, ids, &before).await;
}

/// With `http.cors_allowed_origins`, a browser page of a listed origin may call REST: the
/// preflight answers with the allowed method and headers, and responses name the origin and
/// expose `x-request-id`. Other origins, and a server without the setting, get no CORS headers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_admits_listed_origins_only() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let console = "https://console.example";
    let s = Server::start(
        dir.path(),
        &[&format!("http.cors_allowed_origins=[\"{console}\"]")],
    );
    let c = http();
    let allow = |r: &reqwest::Response, h: &str| {
        r.headers()
            .get(h)
            .and_then(|v| v.to_str().ok())
            .map(str::to_ascii_lowercase)
    };
    let preflight = c
        .request(reqwest::Method::OPTIONS, s.http("/maps"))
        .header("origin", console)
        .header("access-control-request-method", "GET")
        .header("access-control-request-headers", "authorization")
        .send()
        .await
        .expect("preflight");
    assert!(preflight.status().is_success(), "{}", preflight.status());
    assert_eq!(
        allow(&preflight, "access-control-allow-origin").as_deref(),
        Some(console)
    );
    assert!(allow(&preflight, "access-control-allow-headers")
        .is_some_and(|h| h.contains("authorization")));
    assert!(allow(&preflight, "access-control-allow-methods").is_some_and(|h| h.contains("get")));

    let r = c
        .get(s.http("/maps"))
        .header("origin", console)
        .bearer_auth(&k)
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status(), 200);
    assert_eq!(
        allow(&r, "access-control-allow-origin").as_deref(),
        Some(console)
    );
    assert!(allow(&r, "access-control-expose-headers").is_some_and(|h| h.contains("x-request-id")));

    let r = c
        .get(s.http("/maps"))
        .header("origin", "https://elsewhere.example")
        .bearer_auth(&k)
        .send()
        .await
        .expect("GET");
    assert_eq!(allow(&r, "access-control-allow-origin"), None);

    // A preflight the layer would not allow is 403 in the problem shape, naming what was
    // refused: another origin, a method, a header (REST and gRPC-Web alike).
    for (path, origin, method, headers, named) in [
        (
            "/maps",
            "https://elsewhere.example",
            "GET",
            "authorization",
            "elsewhere",
        ),
        ("/maps", console, "PUT", "authorization", "PUT"),
        (
            "/maps",
            console,
            "GET",
            "authorization, x-secret",
            "x-secret",
        ),
        (
            "/colabsfm.v1.MapService/ListMaps",
            console,
            "POST",
            "x-secret",
            "x-secret",
        ),
    ] {
        let r = c
            .request(reqwest::Method::OPTIONS, s.http(path))
            .header("origin", origin)
            .header("access-control-request-method", method)
            .header("access-control-request-headers", headers)
            .send()
            .await
            .expect("preflight");
        assert_eq!(r.status(), 403, "{path} {origin} {method} {headers}");
        assert_eq!(allow(&r, "access-control-allow-origin"), None);
        let e: serde_json::Value = r.json().await.expect("problem body");
        assert_eq!(e["code"], "cors_refused", "{e}");
        assert!(
            e["detail"].as_str().is_some_and(|d| d.contains(named)),
            "{e}"
        );
    }
    // A gRPC-Web preflight of the allowed headers passes.
    let r = c
        .request(
            reqwest::Method::OPTIONS,
            s.http("/colabsfm.v1.MapService/ListMaps"),
        )
        .header("origin", console)
        .header("access-control-request-method", "POST")
        .header("access-control-request-headers", "x-grpc-web, content-type")
        .send()
        .await
        .expect("preflight");
    assert!(r.status().is_success(), "{}", r.status());
    drop(s);

    let s = Server::start(dir.path(), &[]);
    let r = c
        .get(s.http("/maps"))
        .header("origin", console)
        .bearer_auth(&k)
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status(), 200);
    assert_eq!(allow(&r, "access-control-allow-origin"), None);
}

/// One server-sent event: its `event:` name and its `data:` parsed as JSON.
async fn next_sse(r: &mut reqwest::Response, buffer: &mut String) -> (String, serde_json::Value) {
    loop {
        if let Some(end) = buffer.find("\n\n") {
            let block: String = buffer.drain(..end + 2).collect();
            let field = |name: &str| {
                block
                    .lines()
                    .filter_map(|l| l.strip_prefix(name))
                    .map(|v| v.strip_prefix(' ').unwrap_or(v).to_string())
                    .collect::<Vec<_>>()
                    .join("\n")
            };
            let (event, data) = (field("event:"), field("data:"));
            if event.is_empty() && data.is_empty() {
                continue; // a keep-alive comment
            }
            let data = serde_json::from_str(&data).expect("event data is JSON");
            return (event, data);
        }
        let chunk = tokio::time::timeout(std::time::Duration::from_secs(10), r.chunk())
            .await
            .expect("an event within 10 s")
            .expect("stream")
            .expect("stream still open");
        buffer.push_str(std::str::from_utf8(&chunk).expect("UTF-8 events"));
    }
}

/// `GET /v1/graph/events` streams the key's tenant's graph events as server-sent events (the
/// events of WatchGraph); the API answers under `/v1` as at its unversioned paths, and every
/// error is problem details.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graph_events_stream_as_sse_and_the_api_answers_under_v1() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let other = key(dir.path(), "globex", false);
    let s = Server::start(dir.path(), &["merge.auto=false"]);
    let c = http();
    let mut g = s.grpc().await;

    let r = c
        .get(s.http("/v1/graph/events"))
        .send()
        .await
        .expect("no key");
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers()["content-type"], "application/problem+json");

    let mut events = c
        .get(s.http("/v1/graph/events"))
        .bearer_auth(&k)
        .send()
        .await
        .expect("events");
    assert_eq!(events.status(), 200);
    assert_eq!(events.headers()["content-type"], "text/event-stream");
    let mut buffer = String::new();
    let (kind, snapshot) = next_sse(&mut events, &mut buffer).await;
    assert_eq!(kind, "snapshot");
    assert_eq!(snapshot["kind"], "snapshot");
    assert_eq!(snapshot["graph"]["nodes"].as_array().map(Vec::len), Some(0));

    // Another tenant's upload is not this stream's; this tenant's is, over gRPC as over REST.
    let small = map(1, pose(0)).select(&(0..300).collect::<Vec<_>>());
    upload_grpc(&mut g, &other, "theirs", &small, false)
        .await
        .expect("upload elsewhere");
    let a = upload_grpc(&mut g, &k, "a", &small, false)
        .await
        .expect("upload");
    let (kind, ev) = next_sse(&mut events, &mut buffer).await;
    assert_eq!(
        (kind.as_str(), ev["map_id"].as_str()),
        ("map_added", Some(a.id.as_str()))
    );
    assert_eq!(ev["graph"]["nodes"].as_array().map(Vec::len), Some(1));
    let r = upload_rest(&c, &s, &k, "name=b&auto_merge=false", ply(&small)).await;
    assert_eq!(r.status(), 201);
    let b = json(r).await["id"].as_str().unwrap_or_default().to_string();
    let (kind, ev) = next_sse(&mut events, &mut buffer).await;
    assert_eq!(
        (kind.as_str(), ev["map_id"].as_str()),
        ("map_added", Some(b.as_str()))
    );

    // The same API at /v1 and at the unversioned paths.
    for path in ["/maps", "/v1/maps"] {
        let r = c
            .get(s.http(path))
            .bearer_auth(&k)
            .send()
            .await
            .expect("list");
        assert_eq!(r.status(), 200, "{path}");
        assert_eq!(
            json(r).await["maps"].as_array().map(Vec::len),
            Some(2),
            "{path}"
        );
    }
    let r = c
        .get(s.http(&format!("/v1/maps/{}", a.id)))
        .bearer_auth(&k)
        .send()
        .await
        .expect("get");
    assert_eq!(json(r).await["name"], "a");
    for path in ["/v1/no-such-route", "/v1/healthz", "/nope"] {
        let r = c
            .get(s.http(path))
            .bearer_auth(&k)
            .send()
            .await
            .expect("unknown");
        assert_eq!(r.status(), 404, "{path}");
        assert_eq!(
            r.headers()["content-type"],
            "application/problem+json",
            "{path}"
        );
        let p = json(r).await;
        assert_eq!(p["code"], "not_found", "{path}");
        assert!(
            p["request_id"]
                .as_str()
                .is_some_and(|id| id.starts_with("req_")),
            "{p}"
        );
    }
}

/// A gRPC-Web frame: flag byte, big-endian length, payload.
fn grpc_web_frame(flag: u8, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![flag];
    out.extend_from_slice(&(payload.len() as u32).to_be_bytes());
    out.extend_from_slice(payload);
    out
}

/// Browsers call the gRPC service as gRPC-Web over HTTP/1.1: a unary call comes back as a data
/// frame and a trailer frame with the status; errors keep their codes; a listed origin's
/// preflight on a gRPC path is answered with the gRPC-Web headers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_web_answers_browsers_over_http1() {
    use prost::Message;
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let console = "https://console.example";
    let s = Server::start(
        dir.path(),
        &[
            "merge.auto=false",
            &format!("http.cors_allowed_origins=[\"{console}\"]"),
        ],
    );
    let mut g = s.grpc().await;
    let small = map(1, pose(0)).select(&(0..300).collect::<Vec<_>>());
    let a = upload_grpc(&mut g, &k, "a", &small, false)
        .await
        .expect("upload");

    // reqwest speaks HTTP/1.1 to an http:// address unless told otherwise, as browsers do
    // without TLS.
    let c = http();
    let call = |path: &str, msg: Vec<u8>, key: &str| {
        c.post(s.http(path))
            .header("content-type", "application/grpc-web+proto")
            .header("x-grpc-web", "1")
            .header("origin", console)
            .bearer_auth(key)
            .body(grpc_web_frame(0, &msg))
            .send()
    };
    let r = call(
        "/colabsfm.v1.MapService/GetMap",
        pb::GetMapRequest { id: a.id.clone() }.encode_to_vec(),
        &k,
    )
    .await
    .expect("grpc-web call");
    assert_eq!(r.status(), 200);
    assert_eq!(r.version(), reqwest::Version::HTTP_11);
    assert_eq!(r.headers()["content-type"], "application/grpc-web+proto");
    assert_eq!(r.headers()["access-control-allow-origin"], console);
    let body = r.bytes().await.expect("body");
    assert_eq!(body[0], 0, "a data frame first");
    let len = u32::from_be_bytes([body[1], body[2], body[3], body[4]]) as usize;
    let got = pb::Map::decode(&body[5..5 + len]).expect("a Map");
    assert_eq!((got.id.as_str(), got.name.as_str()), (a.id.as_str(), "a"));
    let trailer = &body[5 + len..];
    assert_eq!(trailer[0], 0x80, "then the trailer frame");
    let trailers = String::from_utf8_lossy(&trailer[5..]).to_ascii_lowercase();
    assert!(trailers.contains("grpc-status:0"), "{trailers}");

    // An unknown key: the status travels as gRPC-Web (UNAUTHENTICATED = 16).
    let r = call(
        "/colabsfm.v1.MapService/GetMap",
        pb::GetMapRequest { id: a.id.clone() }.encode_to_vec(),
        "csfm_nope",
    )
    .await
    .expect("grpc-web call");
    let status = r
        .headers()
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let body = r.bytes().await.expect("body");
    let in_body = String::from_utf8_lossy(&body).contains("grpc-status:16");
    assert!(
        status.as_deref() == Some("16") || in_body,
        "{status:?} {body:?}"
    );

    let preflight = c
        .request(
            reqwest::Method::OPTIONS,
            s.http("/colabsfm.v1.MapService/GetGraph"),
        )
        .header("origin", console)
        .header("access-control-request-method", "POST")
        .header(
            "access-control-request-headers",
            "authorization,content-type,x-grpc-web,x-user-agent",
        )
        .send()
        .await
        .expect("preflight");
    assert!(preflight.status().is_success(), "{}", preflight.status());
    let allowed = preflight
        .headers()
        .get("access-control-allow-headers")
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_ascii_lowercase();
    assert!(
        allowed.contains("x-grpc-web") && allowed.contains("authorization"),
        "{allowed}"
    );
}

/// `/openapi.json` (no key) names every REST route, and every operation it names is served:
/// no method or path of the document gets the 404 of an unknown route or a 405.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openapi_document_lists_every_route() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["merge.auto=false"]);
    let c = http();
    let r = c.get(s.http("/openapi.json")).send().await.expect("spec");
    assert_eq!(r.status(), 200);
    let doc = json(r).await;
    assert_eq!(doc["openapi"], "3.1.0");
    let paths = doc["paths"].as_object().expect("paths");
    for want in [
        "/v1/maps",
        "/v1/maps/{id}",
        "/v1/maps/{id}/points.ply",
        "/v1/maps/{id}/colmap",
        "/v1/register",
        "/v1/registrations/{id}",
        "/v1/jobs",
        "/v1/jobs/{id}",
        "/v1/graph",
        "/v1/graph/events",
        "/v1/graph/components/{id}/merged.ply",
        "/maps",
        "/healthz",
        "/readyz",
        "/metrics",
    ] {
        assert!(paths.contains_key(want), "{want} missing from the document");
    }
    let mut calls = 0;
    for (path, ops) in paths {
        for method in ops.as_object().expect("operations").keys() {
            let url = s.http(&path.replace("{id}", "m_none"));
            let m = reqwest::Method::from_bytes(method.to_ascii_uppercase().as_bytes())
                .expect("method");
            let mut req = c.request(m, url).bearer_auth(&k);
            if method == "patch" || path.ends_with("/register") {
                req = req.json(&serde_json::json!({}));
            }
            let r = req.send().await.expect("call");
            let status = r.status().as_u16();
            if path.ends_with("/events") {
                assert_eq!(status, 200, "{method} {path}");
                calls += 1;
                continue; // an endless stream: not read
            }
            let body = r.text().await.unwrap_or_default();
            assert_ne!(status, 405, "{method} {path}: {body}");
            assert!(
                !(status == 404 && body.contains("route")),
                "{method} {path} is not served: {body}"
            );
            calls += 1;
        }
    }
    assert_eq!(calls, 31, "every operation of the document was called");
}

/// `GET /docs` (no key) is Swagger UI on `/openapi.json`, every file from this server under a
/// policy that allows no other origin; Swagger UI's versioned files are cacheable for good.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_docs_page_serves_swagger_ui_from_the_binary() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = Server::start(dir.path(), &["merge.auto=false"]);
    let c = http();
    let r = c.get(s.http("/docs")).send().await.expect("docs");
    assert_eq!(r.status(), 200);
    let csp = r.headers()["content-security-policy"]
        .to_str()
        .expect("csp")
        .to_string();
    assert!(
        csp.contains("connect-src 'self'") && csp.contains("script-src 'self'"),
        "{csp}"
    );
    let html = r.text().await.expect("html");
    let scripts: Vec<&str> = html
        .split("<script src=\"")
        .skip(1)
        .filter_map(|rest| rest.split('"').next())
        .collect();
    assert_eq!(scripts.len(), 2, "{html}");
    for src in scripts {
        assert!(src.starts_with("/docs/"), "{src}");
        let r = c.get(s.http(src)).send().await.expect("script");
        assert_eq!(r.status(), 200, "{src}");
        assert!(r.headers()["content-type"]
            .to_str()
            .expect("type")
            .starts_with("text/javascript"));
        if src.contains("/swagger-ui/") {
            assert!(r.headers()["cache-control"]
                .to_str()
                .expect("cache")
                .contains("immutable"));
            assert!(r.bytes().await.expect("bundle").len() > 100_000);
        } else {
            assert!(r.text().await.expect("init").contains("/openapi.json"));
        }
    }
    let missing = c
        .get(s.http("/docs/swagger-ui/0.0.0/swagger-ui-bundle.js"))
        .send()
        .await
        .expect("missing");
    assert_eq!(missing.status(), 404);
}

/// A tenant's graph-event streams are bounded (`limits.max_watchers_per_tenant`): past two, a
/// third gets 429 / RESOURCE_EXHAUSTED naming the key, while another tenant may still watch;
/// both of the tenant's streams get the upload's event (one graph build serves them), and a
/// closed stream frees its place.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graph_watchers_are_bounded_per_tenant_and_share_events() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let other = key(dir.path(), "globex", false);
    let s = Server::start(
        dir.path(),
        &["limits.max_watchers_per_tenant=2", "merge.auto=false"],
    );
    let mut g = s.grpc().await;
    let mut watches = Vec::new();
    for _ in 0..2 {
        let mut w = g
            .watch_graph(authed(pb::WatchGraphRequest {}, &k))
            .await
            .expect("watch")
            .into_inner();
        assert_eq!(next_event(&mut w).await.kind, "snapshot");
        watches.push(w);
    }
    let st = g
        .watch_graph(authed(pb::WatchGraphRequest {}, &k))
        .await
        .expect_err("a third stream");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    assert!(
        st.message().contains("limits.max_watchers_per_tenant"),
        "{}",
        st.message()
    );
    let c = http();
    let r = c
        .get(s.http("/graph/events"))
        .bearer_auth(&k)
        .send()
        .await
        .expect("answered");
    assert_eq!(r.status(), 429);
    let mut theirs = g
        .watch_graph(authed(pb::WatchGraphRequest {}, &other))
        .await
        .expect("another tenant watches")
        .into_inner();
    assert_eq!(next_event(&mut theirs).await.kind, "snapshot");

    let small = map(1, pose(0)).select(&(0..300).collect::<Vec<_>>());
    let m = upload_grpc(&mut g, &k, "a", &small, false)
        .await
        .expect("upload");
    for w in &mut watches {
        let ev = next_event(w).await;
        assert_eq!(
            (ev.kind.as_str(), ev.map_id.as_str()),
            ("map_added", m.id.as_str())
        );
        assert_eq!(ev.graph.map(|g| g.nodes.len()), Some(1));
    }
    // Closing one frees its place (the server notices the closed stream).
    drop(watches.pop());
    let mut again = None;
    for _ in 0..50 {
        match g.watch_graph(authed(pb::WatchGraphRequest {}, &k)).await {
            Ok(w) => {
                again = Some(w.into_inner());
                break;
            }
            Err(_) => tokio::time::sleep(std::time::Duration::from_millis(100)).await,
        }
    }
    let mut again = again.expect("a place freed");
    assert_eq!(next_event(&mut again).await.kind, "snapshot");
}
