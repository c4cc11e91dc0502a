//! Durable jobs: state survives restarts; queued and running jobs resume after kill -9 and after
//! a graceful shutdown whose grace period expires.

use colabsfm_proto::v1 as pb;

use crate::harness::{
    assert_close, authed, dense_map, graph, http, job_transform, json, key, map, pose,
    register_async, upload_grpc, wait_state, Server,
};

/// Maps, registrations and the graph survive a restart; a job queued before kill -9 completes
/// after the next start; SIGTERM shuts down cleanly.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_keeps_state_and_resumes_jobs() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let c = http();
    let mut s = Server::start(dir.path(), &["jobs.workers=1", "merge.auto=false"]);
    let mut g = s.grpc().await;
    let a = upload_grpc(&mut g, &k, "a", &map(1, pose(0)), false)
        .await
        .expect("upload a");
    let b = upload_grpc(&mut g, &k, "b", &map(2, pose(1)), false)
        .await
        .expect("upload b");
    let reg = g
        .register(authed(
            pb::RegisterRequest {
                source: Some(pb::register_request::Source::SourceMapId(b.id.clone())),
                target: Some(pb::register_request::Target::TargetMapId(a.id.clone())),
                mode: "sim3".into(),
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect("register")
        .into_inner();
    let reg_id = reg.registration.expect("registration").id;
    assert!(s.terminate(), "graceful shutdown exits 0");

    // No workers: the job stays queued; then the process is killed.
    let mut s = Server::start(dir.path(), &["jobs.workers=0"]);
    let job_id = register_async(&c, &s, &k, &a.id, &b.id).await;
    s.kill9();

    let s = Server::start(dir.path(), &["jobs.workers=1"]);
    let maps = json(
        c.get(s.http("/maps"))
            .bearer_auth(&k)
            .send()
            .await
            .expect("maps"),
    )
    .await;
    assert_eq!(maps["maps"].as_array().map(Vec::len), Some(2));
    let r = c
        .get(s.http(&format!("/registrations/{reg_id}")))
        .bearer_auth(&k)
        .send()
        .await
        .expect("reg");
    assert_eq!(r.status(), 200);
    let gr = graph(&c, &s, &k).await;
    assert_eq!(gr["components"].as_array().map(Vec::len), Some(1), "{gr}");
    // The resumed job registered a onto b: b_from_a = pose(1).
    let b_from_a = job_transform(&c, &s, &k, &job_id).await;
    assert_close(&b_from_a, &pose(1), "b_from_a after restart");
}

/// A job that is *running* when the process is killed (-9), or when a graceful shutdown's grace
/// period expires, is re-queued and completes after the restart with the right transform.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn running_job_survives_kill9_and_shutdown() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let c = http();
    let sets = [
        "jobs.workers=1",
        "merge.auto=false",
        "registration.prepare_max_points=400000",
    ];
    let mut s = Server::start(dir.path(), &sets);
    let mut g = s.grpc().await;
    let a = upload_grpc(&mut g, &k, "a", &dense_map(1, pose(0)), false)
        .await
        .expect("upload a");
    let b = upload_grpc(&mut g, &k, "b", &dense_map(2, pose(1)), false)
        .await
        .expect("upload b");
    let job_id = register_async(&c, &s, &k, &a.id, &b.id).await;

    // Killed while running: nothing of the shutdown path runs.
    wait_state(&c, &s, &k, &job_id, "running").await;
    s.kill9();

    // Restarted with no grace: SIGTERM while the job runs again re-queues it and exits cleanly.
    let mut s = Server::start(
        dir.path(),
        &[&sets[..], &["jobs.shutdown_grace_s=0"]].concat(),
    );
    wait_state(&c, &s, &k, &job_id, "running").await;
    assert!(s.terminate(), "graceful shutdown exits 0");

    let s = Server::start(dir.path(), &sets);
    let b_from_a = job_transform(&c, &s, &k, &job_id).await;
    assert_close(&b_from_a, &pose(1), "b_from_a after two interruptions");
}

/// A client that never finishes its request (headers sent a byte at a time, then silence) does
/// not hold the server up: SIGTERM exits 0 after the drain period.
#[test]
fn sigterm_completes_with_a_stalled_client() {
    use std::io::Write;
    let dir = tempfile::tempdir().expect("tempdir");
    let mut s = Server::start(dir.path(), &["jobs.shutdown_grace_s=1"]);
    let mut stalled = std::net::TcpStream::connect(&s.addr).expect("connect");
    stalled
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        .expect("write");
    let started = std::time::Instant::now();
    assert!(s.terminate(), "graceful shutdown exits 0");
    let took = started.elapsed();
    assert!(took.as_secs_f64() < 20.0, "SIGTERM took {took:?}");
    drop(stalled);
}

/// A SIGTERM that arrives while workers are still creating their network sessions exits 0:
/// the process must not tear ONNX Runtime down under them (it crashed in about one start in
/// four). Several starts, since the window is a race.
#[test]
fn sigterm_while_workers_load_the_network_exits_cleanly() {
    for attempt in 0..6 {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut s = Server::start(dir.path(), &["jobs.workers=2", "jobs.shutdown_grace_s=0"]);
        assert!(
            s.terminate(),
            "start {attempt}: SIGTERM during start-up exits 0"
        );
    }
}

/// `GET /v1/jobs` and `ListJobs` list the queue newest first, filtered by state and map, a
/// page at a time without repeats; a tenant sees only its own jobs, an operator every
/// tenant's; a bad filter or token is a 400 / INVALID_ARGUMENT naming it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_job_queue_lists_newest_first_filtered_and_paged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let other = key(dir.path(), "other", false);
    let op = key(dir.path(), "ops", true);
    let c = http();
    let s = Server::start(dir.path(), &["jobs.workers=1"]);
    let mut g = s.grpc().await;
    let mut ids = Vec::new();
    let mut all_jobs = Vec::new();
    for (i, name) in ["a", "b", "c"].into_iter().enumerate() {
        let m = upload_grpc(&mut g, &k, name, &map(i as u64 + 1, pose(i)), true)
            .await
            .expect("upload");
        all_jobs.extend(m.merge_job_ids.clone());
        ids.push(m.id);
    }
    for j in &all_jobs {
        wait_state(&c, &s, &k, j, "done").await;
    }
    assert_eq!(all_jobs.len(), 3, "b onto a, c onto a and b: {all_jobs:?}");
    let list = |key: &str, q: &str| {
        let req = c
            .get(s.http(&format!("/v1/jobs{q}")))
            .bearer_auth(key.to_string());
        async move { req.send().await.expect("list jobs") }
    };

    let page = json(list(&k, "").await).await;
    let jobs = page["jobs"].as_array().expect("jobs").clone();
    let listed: Vec<&str> = jobs.iter().map(|j| j["id"].as_str().expect("id")).collect();
    let mut want = all_jobs.iter().map(String::as_str).collect::<Vec<_>>();
    want.sort_unstable();
    let mut got = listed.clone();
    got.sort_unstable();
    assert_eq!(got, want, "{page}");
    let created: Vec<i64> = jobs
        .iter()
        .map(|j| j["created_at_ms"].as_i64().expect("created"))
        .collect();
    assert!(
        created.windows(2).all(|w| w[0] >= w[1]),
        "newest first: {created:?}"
    );
    assert!(jobs
        .iter()
        .all(|j| j["state"] == "done" && j["max_attempts"].as_u64() > Some(0)));
    assert_eq!(page["next_page_token"], "");

    // By map: a is the target of every merge job, c the source of two.
    let with = |id: &str| format!("?map_id={id}");
    let n = |v: &serde_json::Value| v["jobs"].as_array().map_or(0, Vec::len);
    assert_eq!(n(&json(list(&k, &with(&ids[0])).await).await), 2);
    let of_c = json(list(&k, &with(&ids[2])).await).await;
    assert_eq!(n(&of_c), 2);
    assert!(of_c["jobs"]
        .as_array()
        .expect("jobs")
        .iter()
        .all(|j| j["source_map_id"] == ids[2].as_str()));
    assert_eq!(n(&json(list(&k, "?state=queued").await).await), 0);
    assert_eq!(n(&json(list(&k, "?state=done").await).await), 3);

    // One at a time: the same jobs in the same order, each once.
    let mut paged = Vec::new();
    let mut token = String::new();
    loop {
        let p = json(list(&k, &format!("?page_size=1&page_token={token}")).await).await;
        paged.extend(
            p["jobs"]
                .as_array()
                .expect("jobs")
                .iter()
                .map(|j| j["id"].as_str().expect("id").to_string()),
        );
        token = p["next_page_token"].as_str().expect("token").to_string();
        if token.is_empty() {
            break;
        }
    }
    assert_eq!(paged, listed);

    // gRPC lists the same.
    let grpc = g
        .list_jobs(authed(pb::ListJobsRequest::default(), &k))
        .await
        .expect("ListJobs")
        .into_inner();
    let grpc_ids: Vec<&str> = grpc.jobs.iter().map(|j| j.id.as_str()).collect();
    assert_eq!(grpc_ids, listed);

    // Tenancy: another tenant sees none and may not ask for acme's; an operator sees all.
    assert_eq!(n(&json(list(&other, "").await).await), 0);
    assert_eq!(list(&other, "?tenant=acme").await.status(), 403);
    let ops = json(list(&op, "").await).await;
    assert_eq!(n(&ops), 3, "{ops}");
    assert_eq!(n(&json(list(&op, "?tenant=other").await).await), 0);

    // Bad filters and tokens.
    for (q, names) in [
        ("?state=finished", "state"),
        ("?page_token=m1.5", "page_token"),
        ("?page_size=-1", "page_size"),
    ] {
        let r = list(&k, q).await;
        assert_eq!(r.status(), 400, "{q}");
        let body = json(r).await;
        assert!(
            body["detail"].as_str().expect("detail").contains(names),
            "{q}: {body}"
        );
    }
    let bad = g
        .list_jobs(authed(
            pb::ListJobsRequest {
                state: "finished".into(),
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect_err("a bad state");
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);
}
