//! The store's tests, on SQLite, on PostgreSQL when `COLABSFM_TEST_POSTGRES` names a server,
//! and with map geometry in an object store when one is configured.
use super::*;
use model::Sim3;
use nalgebra::{Point3, Vector3};

async fn mem() -> Store {
    Store::open("sqlite::memory:").await.unwrap()
}

/// A new object store in a folder of its own (left in the temporary directory).
fn objects() -> Objects {
    let dir = tempfile::tempdir().unwrap().keep();
    Objects::open(&format!("file://{}", dir.join("objects").display())).unwrap()
}

/// The stores a backend-neutral test runs on: SQLite in memory with geometry in the rows
/// and with it in an object folder, a fresh PostgreSQL database (geometry in an object
/// folder) when [`TEST_POSTGRES_ENV`] names a server, and SQLite with geometry in an S3
/// bucket when [`objects::TEST_S3_ENV`] names one.
async fn stores() -> Vec<Store> {
    let mut all = vec![mem().await, mem().await.with_objects(Some(objects()))];
    if let Ok(bucket) = std::env::var(objects::TEST_S3_ENV) {
        let url = format!("{bucket}/store-{:016x}", rand::random::<u64>());
        all.push(mem().await.with_objects(Some(Objects::open(&url).unwrap())));
    }
    if let Ok(server) = std::env::var(TEST_POSTGRES_ENV) {
        let url = create_test_database(&server).await.unwrap();
        all.push(
            Store::open(&url)
                .await
                .unwrap()
                .with_objects(Some(objects())),
        );
    }
    all
}

fn cloud(n: usize) -> PointCloud {
    let p: Vec<_> = (0..n).map(|i| Point3::new(i as f64, 0.5, -1.0)).collect();
    PointCloud::without_viewpoints(p).unwrap()
}

/// Stores `cloud` as map `name` of `tenant_id`, with no key, labels or quota.
async fn stored_map(s: &Store, tenant_id: &str, name: &str, cloud: &PointCloud) -> MapMeta {
    stored_map_described(s, tenant_id, name, cloud, "[]").await
}

/// [`stored_map`] with `descriptor` as its descriptor JSON.
pub(crate) async fn stored_map_described(
    s: &Store,
    tenant_id: &str,
    name: &str,
    cloud: &PointCloud,
    descriptor: &str,
) -> MapMeta {
    let Inserted::Map(m) = s
        .insert_map(NewMap {
            tenant_id,
            name,
            format: "ply",
            cloud,
            descriptor,
            labels: "{}",
            geo: None,
            device_frame: None,
            idempotency: None,
            quota: MapQuota::NONE,
        })
        .await
        .unwrap()
    else {
        panic!("no key, no quota: always stored")
    };
    m
}

/// A registration of `source` onto `target` stored as a worker stores one (a job enqueued,
/// claimed and completed with it): accepted, tentative or rejected, with this score.
pub(crate) async fn stored_registration(
    s: &Store,
    tenant_id: &str,
    (source, target): (&str, &str),
    target_from_source: Sim3,
    (accepted, tentative, score): (bool, bool, f64),
) -> RegistrationRow {
    s.enqueue_job(tenant_id, JobKind::Register, b"{}", &[], 3, None)
        .await
        .unwrap();
    let job = s.claim_job(Duration::from_secs(60)).await.unwrap().unwrap();
    let mut row = RegistrationRow::unregistered(
        tenant_id,
        Origin::Auto,
        Mode::Sim3,
        RecordedMethod::new(model::registration::method::Method::Fpfh),
        String::new(),
    );
    row.source_map_id = Some(source.into());
    row.target_map_id = Some(target.into());
    row.target_from_source = target_from_source;
    row.quality.accepted = accepted;
    row.quality.tentative = tentative;
    row.quality.score = score;
    row.quality.confidence = score;
    assert!(s.complete_job(&job.id, job.attempts, &row).await.unwrap());
    row
}

fn cap(total: usize, per_tenant: usize) -> Capacity {
    Capacity { total, per_tenant }
}

#[tokio::test]
async fn one_tenant_cannot_fill_the_queue_and_batches_fit_whole_or_not_at_all() {
    for s in stores().await {
        let a = s.create_tenant("a").await.unwrap();
        let b = s.create_tenant("b").await.unwrap();
        let c = Some(cap(5, 3));
        let three = vec![b"{}".to_vec(); 3];
        assert!(matches!(
            s.enqueue_jobs(&a.id, JobKind::Register, &three, 2, c).await.unwrap(),
            Enqueued::Job(jobs) if jobs.len() == 3
        ));
        // A's fourth job is over its own bound; B still has room.
        let e = s
            .enqueue_job(&a.id, JobKind::Register, b"{}", &[], 2, c)
            .await
            .unwrap();
        assert!(matches!(
            e,
            Enqueued::Full {
                capacity: 3,
                bound: QueueBound::Tenant
            }
        ));
        // Three more of B's would pass B's bound of 3 but not the total of 5: none is queued.
        let e = s
            .enqueue_jobs(&b.id, JobKind::Register, &three, 2, c)
            .await
            .unwrap();
        assert!(matches!(
            e,
            Enqueued::Full {
                capacity: 5,
                bound: QueueBound::Total
            }
        ));
        assert_eq!(s.job_counts().await.unwrap(), (3, 0));
        let two = vec![b"{}".to_vec(); 2];
        assert!(matches!(
            s.enqueue_jobs(&b.id, JobKind::Register, &two, 2, c).await.unwrap(),
            Enqueued::Job(jobs) if jobs.len() == 2
        ));
        assert_eq!(s.job_counts().await.unwrap(), (5, 0));
    }
}

#[tokio::test]
async fn claims_go_to_the_tenant_with_the_fewest_running_jobs() {
    for s in stores().await {
        let a = s.create_tenant("a").await.unwrap();
        let b = s.create_tenant("b").await.unwrap();
        let lease = Duration::from_secs(30);
        let flood = vec![b"{}".to_vec(); 4];
        s.enqueue_jobs(&a.id, JobKind::Register, &flood, 2, None)
            .await
            .unwrap();
        let first = s.claim_job(lease).await.unwrap().unwrap();
        assert_eq!(first.tenant_id, a.id);
        // B's job, queued after all of A's, goes before A's remaining ones.
        s.enqueue_job(&b.id, JobKind::Register, b"{}", &[], 2, None)
            .await
            .unwrap();
        let second = s.claim_job(lease).await.unwrap().unwrap();
        assert_eq!(second.tenant_id, b.id);
        // Both have one running: the tenant served longest ago, A.
        let third = s.claim_job(lease).await.unwrap().unwrap();
        assert_eq!(third.tenant_id, a.id);
    }
}

/// With one worker, nothing runs between claims: tenants with queued work are still served
/// in turn (round-robin by their latest claim), not first-in-first-out.
#[tokio::test]
async fn one_worker_serves_tenants_in_turn() {
    for s in stores().await {
        let a = s.create_tenant("a").await.unwrap();
        let b = s.create_tenant("b").await.unwrap();
        let lease = Duration::from_secs(30);
        let flood = vec![b"{}".to_vec(); 5];
        s.enqueue_jobs(&a.id, JobKind::Merge, &flood, 2, None)
            .await
            .unwrap();
        let mut order = Vec::new();
        for k in 0..7 {
            if k == 1 {
                let two = vec![b"{}".to_vec(); 2];
                s.enqueue_jobs(&b.id, JobKind::Register, &two, 2, None)
                    .await
                    .unwrap();
            }
            let j = s.claim_job(lease).await.unwrap().unwrap();
            order.push(if j.tenant_id == a.id { 'a' } else { 'b' });
            s.fail_job(&j.id, j.attempts, "finished", false)
                .await
                .unwrap();
        }
        assert_eq!(order.iter().collect::<String>(), "ababaaa");
        assert!(s.claim_job(lease).await.unwrap().is_none());
    }
}

/// Jobs list newest first, a page at a time, filtered by tenant, state and map (read from
/// the stored request), and a page token skips exactly the jobs already listed.
#[tokio::test]
async fn jobs_list_by_tenant_state_and_map() {
    for s in stores().await {
        let a = s.create_tenant("a").await.unwrap();
        let b = s.create_tenant("b").await.unwrap();
        let req = |src: &str, dst: &str| {
            format!(r#"{{"source_map_id":"{src}","target_map_id":"{dst}"}}"#).into_bytes()
        };
        let batch = vec![req("m1", "m2"), req("m3", "m1"), req("m3", "m2")];
        s.enqueue_jobs(&a.id, JobKind::Register, &batch, 2, None)
            .await
            .unwrap();
        s.enqueue_job(&b.id, JobKind::Register, b"{}", &[], 2, None)
            .await
            .unwrap();
        let claimed = s.claim_job(Duration::from_secs(30)).await.unwrap().unwrap();
        let of_a = JobFilter {
            tenant_id: Some(&a.id),
            ..JobFilter::default()
        };
        let all = s.list_jobs(&of_a, None, 10).await.unwrap();
        assert_eq!(all.len(), 3);
        assert!(all
            .windows(2)
            .all(|w| (w[0].created_at, &w[0].id) > (w[1].created_at, &w[1].id)));
        let with_m1 = JobFilter {
            map_id: Some("m1"),
            ..of_a
        };
        let mut ids: Vec<_> = s
            .list_jobs(&with_m1, None, 10)
            .await
            .unwrap()
            .into_iter()
            .map(|j| (j.source_map_id.unwrap(), j.target_map_id.unwrap()))
            .collect();
        ids.sort();
        assert_eq!(
            ids,
            [("m1".into(), "m2".into()), ("m3".into(), "m1".into())]
        );
        let running = JobFilter {
            state: Some(JobState::Running),
            ..JobFilter::default()
        };
        let r = s.list_jobs(&running, None, 10).await.unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].id, claimed.id);
        // Every tenant's, two pages of two.
        let everyone = JobFilter::default();
        let p1 = s.list_jobs(&everyone, None, 2).await.unwrap();
        let last = p1.last().unwrap();
        let p2 = s
            .list_jobs(&everyone, Some((last.created_at, &last.id)), 2)
            .await
            .unwrap();
        assert_eq!(p2.len(), 2);
        let mut seen: Vec<_> = p1.iter().chain(&p2).map(|j| j.id.clone()).collect();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), 4);
    }
}

/// A new store's folder and database files are its owner's only.
#[cfg(unix)]
#[tokio::test]
async fn a_new_store_is_private() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let db = data.join("colabsfm.db");
    let s = Store::open(&format!("sqlite://{}", db.display()))
        .await
        .unwrap();
    s.create_tenant("t").await.unwrap();
    let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&data), 0o700);
    let wal = data.join("colabsfm.db-wal");
    for f in [db.clone(), wal] {
        assert_eq!(mode(&f), 0o600, "{}", f.display());
    }
}

/// A database written before migration 0002 opens, gains the `candidates` column and keeps
/// its registrations, which read as having no candidates.
#[tokio::test]
async fn registrations_from_before_candidates_survive_the_migration() {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("v1.db").display());
    {
        let opts = SqliteConnectOptions::from_str(&url)
            .unwrap()
            .create_if_missing(true);
        let pool = SqlitePool::connect_with(opts).await.unwrap();
        sqlx::migrate!("../migrations")
            .run_to(1, &pool)
            .await
            .unwrap();
        sqlx::query("INSERT INTO tenants (id, name, created_at) VALUES ('t', 'old', 1)")
            .execute(&pool)
            .await
            .unwrap();
        sqlx::query(
            "INSERT INTO registrations (id, tenant_id, origin, mode, method, model_version, \
             scale, qw, qx, qy, qz, tx, ty, tz, correspondences, inliers, inlier_ratio, \
             overlap, accepted, reason, source_points, target_points, timings, created_at) \
             VALUES ('r', 't', 'request', 'sim3', 'fpfh', 'v', 2.0, 1, 0, 0, 0, 1, 2, 3, \
             10, 5, 0.5, 0.4, 0, 'inline', 100, 200, '[]', 7)",
        )
        .execute(&pool)
        .await
        .unwrap();
        pool.close().await;
    }
    let s = Store::open(&url).await.unwrap();
    let r = s.get_registration("t", "r").await.unwrap().expect("kept");
    assert_eq!(
        (
            r.target_from_source.scale,
            r.target_from_source.translation.z,
            r.quality.inliers
        ),
        (2.0, 3.0, 5)
    );
    assert!(r.candidates.0.is_empty());
    assert_eq!(
        r.quality.evidence.0, None,
        "rows of before the evidence have none"
    );
    assert_eq!(
        (r.origin, r.mode, r.method.encode().as_str()),
        (Origin::Request, Mode::Sim3, "fpfh")
    );
}

#[tokio::test]
async fn keys_are_hashed_and_scoped() {
    let s = mem().await;
    let a = s.create_tenant("a").await.unwrap();
    assert!(matches!(
        s.create_tenant("a").await,
        Err(StoreError::Conflict(_))
    ));
    let key = s
        .create_key(&a.id, Role::Operator, false, "ops", None)
        .await
        .unwrap()
        .key;
    let p = s.authenticate(&key).await.unwrap().unwrap();
    assert_eq!(
        (p.tenant_id.as_str(), p.role, p.can_write),
        (a.id.as_str(), Role::Operator, false)
    );
    let granted = s
        .create_key(&a.id, Role::Operator, true, "ops-rw", None)
        .await
        .unwrap();
    let p = s.authenticate(&granted.key).await.unwrap().unwrap();
    assert!(p.can_write);
    let listed = s.list_keys(None).await.unwrap();
    assert_eq!(
        listed.iter().map(|k| k.can_write).collect::<Vec<_>>(),
        [false, true]
    );
    assert!(s.authenticate("csfm_wrong").await.unwrap().is_none());
    let stored: String = sqlx::query_scalar("SELECT key_hash FROM api_keys")
        .fetch_one(s.sqlite_pool())
        .await
        .unwrap();
    assert_ne!(stored, key);
    assert!(s.revoke_key(&key).await.unwrap());
    assert!(s.authenticate(&key).await.unwrap().is_none());
    assert!(!s.revoke_key(&key).await.unwrap(), "already revoked");
}

/// An operator key made before migration 0006 loses its writes; a user key keeps them.
#[tokio::test]
async fn old_operator_keys_become_read_only() {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("v5.db").display());
    {
        let opts = SqliteConnectOptions::from_str(&url)
            .unwrap()
            .create_if_missing(true);
        let pool = SqlitePool::connect_with(opts).await.unwrap();
        sqlx::migrate!("../migrations")
            .run_to(5, &pool)
            .await
            .unwrap();
        sqlx::query("INSERT INTO tenants (id, name, created_at) VALUES ('t', 'old', 1)")
            .execute(&pool)
            .await
            .unwrap();
        for (hash, role) in [
            (hash_key("csfm_op"), "operator"),
            (hash_key("csfm_u"), "user"),
        ] {
            sqlx::query(
                "INSERT INTO api_keys (key_hash, tenant_id, role, label, created_at) \
                 VALUES (?, 't', ?, '', 1)",
            )
            .bind(hash)
            .bind(role)
            .execute(&pool)
            .await
            .unwrap();
        }
        pool.close().await;
    }
    let s = Store::open(&url).await.unwrap();
    let op = s.authenticate("csfm_op").await.unwrap().unwrap();
    let user = s.authenticate("csfm_u").await.unwrap().unwrap();
    assert_eq!((op.role, op.can_write), (Role::Operator, false));
    assert_eq!((user.role, user.can_write), (Role::User, true));
}

/// Quotas hold in the inserting transaction: the map that would exceed one is not stored,
/// other tenants are not affected, and a deletion frees its share.
#[tokio::test]
async fn map_quota_is_enforced_per_tenant() {
    for s in stores().await {
        let a = s.create_tenant("a").await.unwrap();
        let b = s.create_tenant("b").await.unwrap();
        let c = cloud(50);
        let bytes = codec::encode(&c).len() as u64;
        let insert = |tenant: String, quota: MapQuota| {
            let (s, c) = (&s, &c);
            async move {
                s.insert_map(NewMap {
                    tenant_id: &tenant,
                    name: "m",
                    format: "ply",
                    cloud: c,
                    descriptor: "[]",
                    labels: "{}",
                    geo: None,
                    device_frame: None,
                    idempotency: None,
                    quota,
                })
                .await
                .unwrap()
            }
        };
        let two = MapQuota {
            max_maps: 2,
            max_stored_bytes: u64::MAX,
        };
        let mut first = None;
        for _ in 0..2 {
            let Inserted::Map(m) = insert(a.id.clone(), two).await else {
                panic!("under the quota")
            };
            first.get_or_insert(m.id);
        }
        assert!(matches!(
            insert(a.id.clone(), two).await,
            Inserted::OverQuota(QuotaBound::Maps { limit: 2 })
        ));
        assert_eq!(
            s.count_maps(&a.id).await.unwrap(),
            2,
            "refused map not stored"
        );
        assert!(matches!(insert(b.id.clone(), two).await, Inserted::Map(_)));
        let used = s.usage(&a.id).await.unwrap();
        assert_eq!(
            used,
            Usage {
                maps: 2,
                stored_bytes: 2 * bytes
            }
        );
        let tight = MapQuota {
            max_maps: 10,
            max_stored_bytes: 3 * bytes - 1,
        };
        assert_eq!(
            match insert(a.id.clone(), tight).await {
                Inserted::OverQuota(b) => b,
                other => panic!("{other:?}"),
            },
            QuotaBound::StoredBytes {
                limit: 3 * bytes - 1,
                used: 2 * bytes,
                needed: bytes
            }
        );
        assert!(s
            .delete_map(&a.id, first.as_deref().unwrap())
            .await
            .unwrap());
        assert!(matches!(
            insert(a.id.clone(), tight).await,
            Inserted::Map(_)
        ));
        assert_eq!(
            s.owner_of(Object::Map, first.as_deref().unwrap())
                .await
                .unwrap(),
            None
        );
    }
}

/// `check` is clean on a consistent store and names a corrupt map and geometry kept for a
/// finished job; a failed job's geometry is removed.
#[tokio::test]
async fn check_finds_violations() {
    let s = mem().await;
    let a = s.create_tenant("a").await.unwrap();
    let c = cloud(20);
    let m = stored_map(&s, &a.id, "m", &c).await;
    let Enqueued::Job(j) = s
        .enqueue_job(&a.id, JobKind::Register, b"{}", &[(0, &c)], 1, None)
        .await
        .unwrap()
    else {
        panic!("queued")
    };
    let (bad, checked) = s.check().await.unwrap();
    assert!(bad.is_empty(), "{bad:?}");
    assert_eq!((checked.maps, checked.jobs), (1, 1));
    let claimed = s.claim_job(Duration::from_secs(30)).await.unwrap().unwrap();
    assert_eq!(claimed.id, j.id);
    s.fail_job(&j.id, claimed.attempts, "boom", true)
        .await
        .unwrap();
    assert!(
        s.job_clouds(&j.id).await.unwrap().is_empty(),
        "failed: no geometry kept"
    );
    sqlx::query("INSERT INTO job_clouds (job_id, slot, cloud) VALUES (?, 0, x'00')")
        .bind(&j.id)
        .execute(s.sqlite_pool())
        .await
        .unwrap();
    sqlx::query("UPDATE maps SET cloud = x'0102' WHERE id = ?")
        .bind(&m.id)
        .execute(s.sqlite_pool())
        .await
        .unwrap();
    let (bad, checked) = s.check().await.unwrap();
    assert_eq!(bad.len(), 2, "{bad:?}");
    assert_eq!(
        checked.damaged_maps, 1,
        "the map's row, not the job's geometry"
    );
    assert!(!checked.only_damaged_maps(&bad));
    assert!(
        bad[0].contains(&m.id) && bad[0].contains("does not decode"),
        "{bad:?}"
    );
    assert!(bad[1].contains("finished, geometry kept"), "{bad:?}");
}

/// A job whose process died on its last attempt fails instead of running forever.
#[tokio::test]
async fn a_job_that_keeps_dying_fails() {
    let s = mem().await;
    let a = s.create_tenant("a").await.unwrap();
    s.enqueue_job(&a.id, JobKind::Register, b"{}", &[], 2, None)
        .await
        .unwrap();
    let short = Duration::from_millis(1);
    for attempt in 1..=2 {
        let j = s.claim_job(short).await.unwrap().expect("claimable");
        assert_eq!(j.attempts, attempt);
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(s.claim_job(short).await.unwrap().is_none());
    // The same at start-up: a job interrupted on its last attempt is not re-queued.
    s.enqueue_job(&a.id, JobKind::Register, b"{}", &[], 1, None)
        .await
        .unwrap();
    s.claim_job(Duration::from_secs(60))
        .await
        .unwrap()
        .expect("claimable");
    assert_eq!(s.requeue_all_running().await.unwrap(), 0);
    assert!(s.claim_job(short).await.unwrap().is_none());
    let (bad, checked) = s.check().await.unwrap();
    assert!(bad.is_empty(), "{bad:?}");
    assert_eq!(checked.jobs, 2);
    let states: Vec<String> = sqlx::query_scalar("SELECT state FROM jobs")
        .fetch_all(s.sqlite_pool())
        .await
        .unwrap();
    assert_eq!(states, ["failed", "failed"]);
}

#[tokio::test]
async fn keys_have_ids_expire_and_rotate() {
    for s in stores().await {
        let a = s.create_tenant("a").await.unwrap();
        let b = s.create_tenant("b").await.unwrap();
        let old = s
            .create_key(&a.id, Role::User, true, "old", None)
            .await
            .unwrap();
        // Rotation: a second key is valid alongside the first until the first is revoked.
        let new = s
            .create_key(&a.id, Role::User, true, "new", None)
            .await
            .unwrap();
        let expired = s
            .create_key(&b.id, Role::User, true, "gone", Some(now_ms() - 1))
            .await
            .unwrap();
        let later = s
            .create_key(&b.id, Role::User, true, "later", Some(now_ms() + 3_600_000))
            .await
            .unwrap();
        assert!(s.authenticate(&old.key).await.unwrap().is_some());
        assert!(s.authenticate(&new.key).await.unwrap().is_some());
        assert!(s.authenticate(&expired.key).await.unwrap().is_none());
        assert!(s.authenticate(&later.key).await.unwrap().is_some());
        // Revoked by id; the listing shows ids, never secrets.
        assert!(s.revoke_key(&old.id).await.unwrap());
        assert!(s.authenticate(&old.key).await.unwrap().is_none());
        assert!(s.authenticate(&new.key).await.unwrap().is_some());
        let all = s.list_keys(None).await.unwrap();
        let ids: Vec<&str> = all.iter().map(|k| k.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                old.id.as_str(),
                new.id.as_str(),
                expired.id.as_str(),
                later.id.as_str()
            ]
        );
        assert!(all[0].revoked && !all[1].revoked);
        assert_eq!(all[2].tenant, "b");
        assert!(all.iter().all(|k| !k.id.contains(&old.key[5..])));
        assert_eq!(s.list_keys(Some(&b.id)).await.unwrap().len(), 2);
    }
}

#[tokio::test]
async fn maps_stored_before_the_compact_codec_still_load() {
    let s = mem().await;
    let a = s.create_tenant("a").await.unwrap();
    // Coordinates that f32 cannot hold: version 2 would round them, version 1 keeps them.
    let p: Vec<_> = (0..50)
        .map(|i| Point3::new(1.0e5 + i as f64 * 0.1234567891, 0.1, -1.0 / 3.0))
        .collect();
    let v = vec![Point3::new(0.3, 0.2, 7.0); 50];
    let c = PointCloud::new(p, v, None).unwrap();
    let m = stored_map(&s, &a.id, "old", &c).await;
    let v2 = s.load_cloud(&a.id, &m.id).await.unwrap().unwrap();
    assert_ne!(v2, c, "version 2 is lossy for these coordinates");
    // The row as an older server wrote it.
    sqlx::query("UPDATE maps SET cloud = ? WHERE id = ?")
        .bind(codec::encode_v1(&c))
        .bind(&m.id)
        .execute(s.sqlite_pool())
        .await
        .unwrap();
    assert_eq!(s.load_cloud(&a.id, &m.id).await.unwrap().unwrap(), c);
    let (problems, checked) = s.check().await.unwrap();
    assert!(problems.is_empty(), "{problems:?}");
    assert_eq!(checked.maps, 1);
}

#[tokio::test]
async fn maps_and_queue() {
    for s in stores().await {
        let a = s.create_tenant("a").await.unwrap();
        let b = s.create_tenant("b").await.unwrap();
        let c = cloud(5);
        let m = stored_map(&s, &a.id, "m", &c).await;
        assert_eq!(m.num_points, 5);
        assert_eq!(s.load_cloud(&a.id, &m.id).await.unwrap().unwrap(), c);
        assert!(s.load_cloud(&b.id, &m.id).await.unwrap().is_none());
        assert!(!s.delete_map(&b.id, &m.id).await.unwrap());

        for _ in 0..2 {
            let e = s
                .enqueue_job(
                    &a.id,
                    JobKind::Register,
                    b"{}",
                    &[(0, &c)],
                    2,
                    Some(cap(2, 2)),
                )
                .await
                .unwrap();
            assert!(matches!(e, Enqueued::Job(_)));
        }
        let e = s
            .enqueue_job(&a.id, JobKind::Register, b"{}", &[], 2, Some(cap(2, 9)))
            .await
            .unwrap();
        assert!(matches!(
            e,
            Enqueued::Full {
                capacity: 2,
                bound: QueueBound::Total
            }
        ));
        let j = s.claim_job(Duration::from_secs(30)).await.unwrap().unwrap();
        assert_eq!((j.state, j.attempts), (JobState::Running, 1));
        assert_eq!(s.job_clouds(&j.id).await.unwrap().len(), 1);
        s.fail_job(&j.id, j.attempts, "boom", true).await.unwrap();
        assert_eq!(
            s.get_job(&a.id, &j.id).await.unwrap().unwrap().state,
            JobState::Queued
        );
        assert_eq!(s.job_counts().await.unwrap(), (2, 0));
        assert!(s.delete_map(&a.id, &m.id).await.unwrap());
        assert_eq!(s.count_maps(&a.id).await.unwrap(), 0);
    }
}

/// With an object store the geometry is written before its row and deleted after it; a
/// map refused over quota leaves no object; rows stored before keep their geometry in the
/// row and stay readable; a missing object is a violation `check` names; the sweeper
/// deletes objects no row names once they are older than the grace, and only those.
#[tokio::test]
async fn geometry_in_an_object_store_never_dangles() {
    for base in stores().await {
        let in_rows = base.clone().with_objects(None);
        let t = base.create_tenant("acme").await.unwrap();
        let old = stored_map(&in_rows, &t.id, "old", &cloud(40)).await;
        let s = match base.objects() {
            Some(_) => base.clone(),
            None => base.clone().with_objects(Some(objects())),
        };
        let o = s.objects().unwrap().clone();
        let m = stored_map(&s, &t.id, "new", &cloud(50)).await;
        let key = objects::map_key(&t.id, &m.id);
        assert!(!o.get(&key).await.unwrap().is_empty());
        assert_eq!(s.load_cloud(&t.id, &m.id).await.unwrap().unwrap().len(), 50);
        assert_eq!(
            s.load_cloud(&t.id, &old.id).await.unwrap().unwrap().len(),
            40
        );
        let usage = s.usage(&t.id).await.unwrap();
        assert_eq!(
            usage.stored_bytes,
            (old.stored_bytes + m.stored_bytes) as u64
        );
        assert!(m.stored_bytes > 0);

        // Over quota: refused, and its object is gone again.
        let quota = MapQuota {
            max_maps: 2,
            max_stored_bytes: u64::MAX,
        };
        let refused = s
            .insert_map(NewMap {
                tenant_id: &t.id,
                name: "third",
                format: "ply",
                cloud: &cloud(10),
                descriptor: "[]",
                labels: "{}",
                geo: None,
                device_frame: None,
                idempotency: None,
                quota,
            })
            .await
            .unwrap();
        assert!(matches!(refused, Inserted::OverQuota(_)));
        assert_eq!(o.list("maps").await.unwrap().len(), 1);

        // An orphan (an upload that died between object and row) is swept after the grace.
        let orphan = objects::map_key(&t.id, "map_orphan");
        o.put(&orphan, vec![0]).await.unwrap();
        assert_eq!(s.sweep_objects(Duration::from_secs(3600)).await.unwrap(), 0);
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert_eq!(s.sweep_objects(Duration::from_millis(1)).await.unwrap(), 1);
        assert_eq!(
            o.list("maps").await.unwrap().len(),
            1,
            "the map's own object stays"
        );
        assert!(s.check().await.unwrap().0.is_empty());

        // A missing object is named by check, and loading it is an error, not a panic.
        o.delete(&key).await.unwrap();
        let (bad, _) = s.check().await.unwrap();
        assert!(
            bad.iter()
                .any(|b| b.contains(&m.id) && b.contains("missing")),
            "{bad:?}"
        );
        assert!(matches!(
            s.load_cloud(&t.id, &m.id).await,
            Err(StoreError::Corrupt(_))
        ));
        // Without the object store configured, the row still says where its geometry is.
        assert!(matches!(
            in_rows.load_cloud(&t.id, &m.id).await,
            Err(StoreError::Corrupt(_))
        ));
        o.put(&key, codec::encode(&cloud(50))).await.unwrap();

        // Deleting the map deletes its object after the row.
        assert!(s.delete_map(&t.id, &m.id).await.unwrap());
        assert!(o.list("maps").await.unwrap().is_empty());
        assert!(s.delete_map(&t.id, &old.id).await.unwrap());
    }
}

/// Only the claim that is current finishes a job: after a lease expires and the job is
/// claimed again, the first worker's lease renewal, failure and result change nothing, and
/// the second worker's result is the one registration stored.
#[tokio::test]
async fn only_the_current_claim_finishes_a_job() {
    for s in stores().await {
        let t = s.create_tenant("acme").await.unwrap();
        s.enqueue_job(&t.id, JobKind::Register, b"{}", &[], 3, None)
            .await
            .unwrap();
        let first = s
            .claim_job(Duration::from_millis(1))
            .await
            .unwrap()
            .unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
        let second = s.claim_job(Duration::from_secs(60)).await.unwrap().unwrap();
        assert_eq!((first.id.as_str(), first.attempts), (second.id.as_str(), 1));
        assert_eq!(second.attempts, 2);
        let row = |id: &str| RegistrationRow {
            id: id.into(),
            ..RegistrationRow::unregistered(
                &t.id,
                Origin::Request,
                Mode::Sim3,
                RecordedMethod::new(model::registration::method::Method::Fpfh),
                String::new(),
            )
        };
        let stale = s.get_job(&t.id, &first.id).await.unwrap().unwrap();
        s.extend_lease(&first.id, first.attempts, Duration::from_secs(3600))
            .await
            .unwrap();
        s.fail_job(&first.id, first.attempts, "stale", true)
            .await
            .unwrap();
        assert!(!s
            .complete_job(&first.id, first.attempts, &row("reg_stale"))
            .await
            .unwrap());
        let now = s.get_job(&t.id, &first.id).await.unwrap().unwrap();
        assert_eq!(now.state, JobState::Running);
        assert_eq!(
            now.lease_until, stale.lease_until,
            "the stale renewal is ignored"
        );
        assert!(now.error.is_empty(), "{}", now.error);
        assert!(s
            .complete_job(&second.id, second.attempts, &row("reg_current"))
            .await
            .unwrap());
        let done = s.get_job(&t.id, &first.id).await.unwrap().unwrap();
        assert_eq!(done.state, JobState::Done);
        assert_eq!(done.registration_id.as_deref(), Some("reg_current"));
        assert_eq!(s.count_registrations(&t.id).await.unwrap(), 1);
    }
}

/// A loop closure is stored once by its id, only while both its maps exist, and is listed
/// by `closure_pairs` whether kept or not; `pending_jobs_of_source` counts the queued and
/// running jobs of a source map, and `pending_job_pairs` lists their pairs.
#[tokio::test]
async fn closures_are_stored_once_and_only_between_existing_maps() {
    for s in stores().await {
        let t = s.create_tenant("acme").await.unwrap();
        let a = stored_map(&s, &t.id, "a", &cloud(10)).await;
        let b = stored_map(&s, &t.id, "b", &cloud(10)).await;
        let closure = |id: &str, source: &str, target: &str, accepted: bool| RegistrationRow {
            id: id.into(),
            source_map_id: Some(source.into()),
            target_map_id: Some(target.into()),
            quality: Quality {
                accepted,
                reason: "loop closure: test".into(),
                ..Quality::none()
            },
            ..RegistrationRow::unregistered(
                &t.id,
                Origin::Closure,
                Mode::Sim3,
                RecordedMethod::new(model::registration::method::Method::Auto),
                String::new(),
            )
        };
        assert!(s
            .insert_closure(&closure("clo_1", &b.id, &a.id, true))
            .await
            .unwrap());
        assert!(!s
            .insert_closure(&closure("clo_1", &b.id, &a.id, true))
            .await
            .unwrap());
        assert!(!s
            .insert_closure(&closure("clo_2", &b.id, "map_gone", false))
            .await
            .unwrap());
        assert!(s
            .insert_closure(&closure("clo_3", &a.id, &b.id, false))
            .await
            .unwrap());
        let mut pairs = s.closure_pairs(&t.id).await.unwrap();
        pairs.sort();
        let mut want = vec![(b.id.clone(), a.id.clone()), (a.id.clone(), b.id.clone())];
        want.sort();
        assert_eq!(pairs, want);
        let stored = s.get_registration(&t.id, "clo_1").await.unwrap().unwrap();
        assert_eq!(stored.origin, Origin::Closure);
        assert!(stored.quality.accepted);
        assert_eq!(s.count_registrations(&t.id).await.unwrap(), 2);

        assert_eq!(s.pending_jobs_of_source(&t.id, &b.id).await.unwrap(), 0);
        let request = format!(
            r#"{{"source_map_id": "{}", "target_map_id": "{}"}}"#,
            b.id, a.id
        );
        s.enqueue_job(&t.id, JobKind::Register, request.as_bytes(), &[], 3, None)
            .await
            .unwrap();
        assert_eq!(s.pending_jobs_of_source(&t.id, &b.id).await.unwrap(), 1);
        assert_eq!(s.pending_jobs_of_source(&t.id, &a.id).await.unwrap(), 0);
        let pair = vec![(b.id.clone(), a.id.clone())];
        assert_eq!(s.pending_job_pairs(&t.id).await.unwrap(), pair, "queued");
        let job = s.claim_job(Duration::from_secs(60)).await.unwrap().unwrap();
        assert_eq!(
            s.pending_jobs_of_source(&t.id, &b.id).await.unwrap(),
            1,
            "running"
        );
        assert_eq!(s.pending_job_pairs(&t.id).await.unwrap(), pair, "running");
        s.fail_job(&job.id, job.attempts, "no", false)
            .await
            .unwrap();
        assert_eq!(
            s.pending_jobs_of_source(&t.id, &b.id).await.unwrap(),
            0,
            "failed"
        );
        assert!(
            s.pending_job_pairs(&t.id).await.unwrap().is_empty(),
            "failed"
        );
    }
}

#[test]
fn sql_states_are_the_enum_s() {
    let sql = [
        sql_state!(queued),
        sql_state!(running),
        sql_state!(done),
        sql_state!(failed),
    ];
    let quoted: Vec<String> = JobState::ALL
        .iter()
        .map(|s| format!("'{}'", s.as_str()))
        .collect();
    assert_eq!(sql.to_vec(), quoted);
}

/// A registration's typed parts (transform, quality, evidence, timings, candidates) read back as
/// they were stored, on every engine; a JSON column that does not parse reads as empty instead
/// of failing the read.
#[tokio::test]
async fn a_registrations_parts_survive_the_store() {
    use model::merge::evidence::Evidence;
    use model::registration::method::MatcherKind;
    use model::registration::pipeline::{Candidate, StageTiming};
    let t = model::Sim3::new(
        1.7,
        nalgebra::Rotation3::from_euler_angles(0.3, -1.1, 2.0),
        nalgebra::Vector3::new(4.0, -5.5, 0.25),
    );
    let evidence = Evidence {
        score: 0.8,
        stability: Some(0.2),
        direction_disagreement: Some(0.3),
        ..Evidence::none()
    };
    for s in stores().await {
        let tenant = s.create_tenant("acme").await.unwrap();
        let a = stored_map(&s, &tenant.id, "a", &cloud(10)).await;
        let b = stored_map(&s, &tenant.id, "b", &cloud(10)).await;
        let mut row = RegistrationRow {
            id: "clo_parts".into(),
            source_map_id: Some(a.id.clone()),
            target_map_id: Some(b.id.clone()),
            source_points: 10,
            target_points: 12,
            quality: Quality {
                inliers: 7,
                score: 0.8,
                confidence: 0.9,
                tentative: true,
                reason: "why".into(),
                evidence: StoredEvidence(Some(evidence)),
                ..Quality::none()
            },
            timings: Timings(vec![StageTiming {
                stage: "match".into(),
                ms: 12.5,
            }]),
            candidates: Candidates(vec![Candidate {
                method: MatcherKind::Fpfh,
                score: 0.4,
                fitness: 0.5,
                inliers: 3,
                target_from_source: Some(t),
                error: None,
                kept: true,
            }]),
            ..RegistrationRow::unregistered(
                &tenant.id,
                Origin::Closure,
                Mode::Sim3,
                RecordedMethod::new(model::registration::method::Method::Auto),
                String::new(),
            )
        };
        row.set_transform(&t);
        assert!(s.insert_closure(&row).await.unwrap());
        let back = s
            .get_registration(&tenant.id, "clo_parts")
            .await
            .unwrap()
            .unwrap();
        let d = back.target_from_source.inverse() * t;
        assert!(
            (d.scale - 1.0).abs() < 1e-12
                && d.rotation.angle() < 1e-9
                && d.translation.norm() < 1e-9,
            "{:?}",
            back.target_from_source
        );
        assert_eq!(back.quality, row.quality);
        assert_eq!(back.timings, row.timings);
        assert_eq!(back.candidates.0.len(), 1);
        assert_eq!(back.candidates.0[0].inliers, 3);

        let mut bad = row.clone();
        bad.id = "clo_nan".into();
        bad.set_transform(&model::Sim3::new(
            f64::NAN,
            nalgebra::Rotation3::identity(),
            nalgebra::Vector3::zeros(),
        ));
        assert_eq!(bad.target_from_source, model::Sim3::identity());
    }
    let s = mem().await;
    let tenant = s.create_tenant("acme").await.unwrap();
    let a = stored_map(&s, &tenant.id, "a", &cloud(10)).await;
    let b = stored_map(&s, &tenant.id, "b", &cloud(10)).await;
    let mut row = RegistrationRow::unregistered(
        &tenant.id,
        Origin::Closure,
        Mode::Sim3,
        RecordedMethod::new(model::registration::method::Method::Auto),
        String::new(),
    );
    row.id = "clo_x".into();
    row.source_map_id = Some(a.id);
    row.target_map_id = Some(b.id);
    assert!(s.insert_closure(&row).await.unwrap());
    let stored: String = sqlx::query_scalar("SELECT evidence FROM registrations WHERE id = ?")
        .bind("clo_x")
        .fetch_one(s.sqlite_pool())
        .await
        .unwrap();
    assert_eq!(
        stored, "{}",
        "no evidence is stored as the column's default"
    );
    sqlx::query("UPDATE registrations SET timings = 'not json', evidence = '[1]' WHERE id = ?")
        .bind("clo_x")
        .execute(s.sqlite_pool())
        .await
        .unwrap();
    let back = s
        .get_registration(&tenant.id, "clo_x")
        .await
        .unwrap()
        .unwrap();
    assert!(back.timings.0.is_empty());
    assert_eq!(back.quality.evidence.0, None);
}

/// The graph's rows are listed by id (rejected rows without a transform left out), read by id
/// in batches, and go with their map.
#[tokio::test]
async fn graph_rows_are_listed_and_read_by_id() {
    for s in stores().await {
        let t = s.create_tenant("acme").await.unwrap();
        let other = s.create_tenant("other").await.unwrap();
        let a = stored_map(&s, &t.id, "a", &cloud(10)).await.id;
        let b = stored_map(&s, &t.id, "b", &cloud(10)).await.id;
        let c = stored_map(&s, &t.id, "c", &cloud(10)).await.id;
        let x = stored_map(&s, &other.id, "x", &cloud(10)).await.id;
        let y = stored_map(&s, &other.id, "y", &cloud(10)).await.id;
        let pose = Sim3::new(
            1.5,
            nalgebra::Rotation3::identity(),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let ab = stored_registration(&s, &t.id, (&a, &b), pose, (true, false, 0.9)).await;
        let bc = stored_registration(&s, &t.id, (&b, &c), pose, (false, true, 0.4)).await;
        let ca = stored_registration(&s, &t.id, (&c, &a), pose, (false, false, 0.2)).await;
        let _none = stored_registration(&s, &t.id, (&a, &c), pose, (false, false, 0.0)).await;
        let xy = stored_registration(&s, &other.id, (&x, &y), pose, (true, false, 0.9)).await;
        let listed = |s: &Store| {
            let (s, t) = (s.clone(), t.id.clone());
            async move {
                let mut ids: Vec<String> = s
                    .graph_registration_ids(&t)
                    .await
                    .unwrap()
                    .into_iter()
                    .map(|(id, _)| id)
                    .collect();
                ids.sort();
                ids
            }
        };
        let ids = listed(&s).await;
        let mut want = vec![ab.id.clone(), bc.id.clone(), ca.id.clone()];
        want.sort();
        assert_eq!(ids, want);
        // By id: only this tenant's, only those that exist, as the whole read gives them.
        let asked = [
            ab.id.clone(),
            "reg_missing".into(),
            xy.id.clone(),
            ca.id.clone(),
        ];
        let mut got = s.registrations_by_ids(&t.id, &asked).await.unwrap();
        got.sort_by(|p, q| p.id.cmp(&q.id));
        let mut whole: Vec<RegistrationRow> = s
            .graph_registrations(&t.id)
            .await
            .unwrap()
            .into_iter()
            .filter(|r| r.id == ab.id || r.id == ca.id)
            .collect();
        whole.sort_by(|p, q| p.id.cmp(&q.id));
        assert_eq!(got, whole);
        assert_eq!(got.len(), 2);
        // More ids than one statement takes.
        let many: Vec<String> = (0..1_200)
            .map(|i| format!("reg_{i}"))
            .chain([bc.id.clone()])
            .collect();
        let got = s.registrations_by_ids(&t.id, &many).await.unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].id, bc.id);
        assert!(s.delete_map(&t.id, &b).await.unwrap());
        assert_eq!(listed(&s).await, std::slice::from_ref(&ca.id));
    }
}
