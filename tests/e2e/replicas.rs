//! Several `colabsfm serve` processes (replicas) on one PostgreSQL database: any replica takes
//! uploads, workers of every replica claim from one queue, a killed replica's job is run again
//! by another once its lease expires, and graph events cross replicas. Runs when the suite runs
//! on PostgreSQL (`COLABSFM_TEST_POSTGRES`); on SQLite, where one process owns the file, it is
//! skipped and says so.

use std::time::{Duration, Instant};

use colabsfm_proto::v1 as pb;

use crate::harness::{
    authed, graph, http, json, key, map, map_ids, merge_jobs, next_event, ply, poll_job, pose,
    postgres, register_json, upload_rest, wait_job, Server,
};

/// Settings of every replica: one upload's merge job runs long enough to be interrupted.
const SETS: &[&str] = &["jobs.lease_s=2", "registration.method=hybrid"];

/// The flags of a replica: [`SETS`] and `extra`.
fn with(extra: &'static str) -> Vec<&'static str> {
    [SETS, &[extra]].concat()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_share_the_queue_and_the_graph_and_survive_a_killed_worker() {
    if postgres().is_none() {
        eprintln!("replicas: skipped (needs PostgreSQL: COLABSFM_TEST_POSTGRES)");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    // A runs the only worker at first; B and C serve the API only.
    let mut a = Server::start(dir.path(), &with("jobs.workers=1"));
    let b = Server::start(dir.path(), &with("jobs.workers=0"));
    let c_srv = Server::start(dir.path(), &with("jobs.workers=0"));
    let c = http();

    // A graph watcher on B sees an upload made through C.
    let mut watch = b
        .grpc()
        .await
        .watch_graph(authed(pb::WatchGraphRequest {}, &k))
        .await
        .expect("watch")
        .into_inner();
    assert_eq!(next_event(&mut watch).await.kind, "snapshot");
    let m0 = json(upload_rest(&c, &c_srv, &k, "name=m0", ply(&map(1, pose(0)))).await).await;
    let m0_id = m0["id"].as_str().expect("id").to_string();
    let ev = next_event(&mut watch).await;
    assert_eq!(
        (ev.kind.as_str(), ev.map_id.as_str()),
        ("map_added", m0_id.as_str())
    );

    // The second map, uploaded through B, queues a merge job that A's worker claims.
    let m1 = json(upload_rest(&c, &b, &k, "name=m1", ply(&map(2, pose(1)))).await).await;
    let m1_id = m1["id"].as_str().expect("id").to_string();
    let ev = next_event(&mut watch).await;
    assert_eq!(
        (ev.kind.as_str(), ev.map_id.as_str()),
        ("map_added", m1_id.as_str())
    );
    let jobs = merge_jobs(&m1);
    assert_eq!(jobs.len(), 1, "{m1}");
    let job = &jobs[0];
    let j = poll_job(&c, &b, &k, job, "claimed", |st| st != "queued").await;
    assert_eq!(
        j["state"], "running",
        "the job finished before A could be killed: {j}"
    );
    // SIGKILL while it registers: A never finishes, and its lease runs out.
    a.kill9();
    let j = crate::harness::job(&c, &c_srv, &k, job).await;
    assert_eq!(
        j["state"], "running",
        "the job finished before A was killed: {j}"
    );
    assert_eq!(j["attempts"], 1, "{j}");

    // D, a replica with a worker, claims the job once the lease has expired and completes it.
    let d = Server::start(dir.path(), &with("jobs.workers=1"));
    let done = wait_job(&c, &d, &k, job).await;
    assert_eq!(done["state"], "done", "{done}");
    assert_eq!(
        done["attempts"], 2,
        "run once by A (killed) and once by D: {done}"
    );
    let ev = next_event(&mut watch).await;
    assert_eq!(ev.kind, "registration_added", "B hears of D's registration");

    // Nothing lost or doubled, and every replica tells the same graph.
    for s in [&b, &c_srv, &d] {
        let mut ids = map_ids(&c, s, &k).await;
        ids.sort();
        let mut want = vec![m0_id.clone(), m1_id.clone()];
        want.sort();
        assert_eq!(ids, want);
    }
    // The geometry is in the replicas' shared object folder (harness::store_flags), one
    // object per map.
    let objects: usize = std::fs::read_dir(dir.path().join("objects/maps"))
        .expect("object folder")
        .map(|tenant| {
            std::fs::read_dir(tenant.expect("entry").path())
                .expect("tenant")
                .count()
        })
        .sum();
    assert_eq!(objects, 2);
    let g = graph(&c, &b, &k).await;
    assert_eq!(
        g["edges"].as_array().map(Vec::len),
        Some(1),
        "one registration: {g}"
    );
    assert_eq!(graph(&c, &c_srv, &k).await, g);
    assert_eq!(graph(&c, &d, &k).await, g);

    // A synchronous registration asked of B, which has no workers: D runs it, and B's waiting
    // request wakes on D's notification well before its wait would time out.
    let started = Instant::now();
    let r = register_json(
        &c,
        &b,
        &k,
        &serde_json::json!({"source_map_id": m1_id, "target_map_id": m0_id}),
    )
    .await;
    assert_eq!(r.status(), 200);
    let body = json(r).await;
    assert_eq!(body["job"]["state"], "done", "{body}");
    assert!(
        started.elapsed() < Duration::from_secs(60),
        "B answered only after {:?}",
        started.elapsed()
    );
}
