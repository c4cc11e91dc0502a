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
