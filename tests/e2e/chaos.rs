//! Crash campaign and soak run.
//!
//! [`crash_campaign`]: `COLABSFM_CHAOS_ROUNDS` rounds (3 by default, as CI runs it; 20 in
//! `benchmarks/chaos.sh`) of a mixed load from three tenants — uploads (some with an
//! Idempotency-Key, some retried), registrations, deletions, graph and list reads — with
//! automatic merging on, killed with SIGKILL at a random moment. After each kill, with the
//! server down, `colabsfm admin check` must be clean (SQLite integrity and foreign keys, every
//! map's geometry decodes, no geometry kept for finished jobs, no running job without a lease);
//! then the server restarts and the invariants of what the clients were told are checked:
//! every acknowledged upload is readable with exactly the points sent, every acknowledged
//! deletion is gone, every acknowledged job exists, each tenant's graph has exactly its listed
//! maps as nodes and only accepted registrations of live maps as edges. The last round lets
//! every job finish (done or failed, none stuck).
//!
//! [`soak_rss_plateaus`] (ignored; `benchmarks/soak.sh` runs it): a bounded loop of uploads,
//! registrations, reads and deletions for `COLABSFM_SOAK_S` seconds (600 by default), printing
//! the server's RSS every 10 s; the RSS of the last third must stay within 10 % (+16 MiB) of
//! the middle third's.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use model::geometry::cloud::PointCloud;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

use crate::harness::{admin, delete_map, key, map, map_ids, ply, pose, Server};

/// What the clients were told, by map id.
#[derive(Default)]
struct Ledger {
    /// Acknowledged uploads not (acknowledged or attempted) deleted: tenant index, points.
    live: HashMap<String, (usize, Vec<[f64; 3]>)>,
    /// Acknowledged deletions.
    deleted: HashSet<String>,
    /// Deletions whose answer was lost: the map may or may not exist.
    unsure: HashSet<String>,
    /// Acknowledged jobs: tenant index, job id.
    jobs: Vec<(usize, String)>,
    acked_uploads: usize,
    refused: usize,
}

fn points_of(c: &PointCloud) -> Vec<[f64; 3]> {
    c.points().iter().map(|p| [p.x, p.y, p.z]).collect()
}

/// Whether `got` is the geometry `sent`: the same points in the same order, each coordinate
/// within the store codec's error bound (f32 offsets: 2⁻²⁴ of the half-extent; 1e-7 of the
/// extent is used) — far below what a lost, swapped or corrupted map would differ by.
fn same_geometry(got: &[[f64; 3]], sent: &[[f64; 3]]) -> bool {
    let extent = (0..3)
        .map(|a| {
            let (lo, hi) = sent.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
                (lo.min(p[a]), hi.max(p[a]))
            });
            hi - lo
        })
        .fold(0.0, f64::max);
    got.len() == sent.len()
        && got
            .iter()
            .zip(sent)
            .all(|(g, s)| (0..3).all(|a| (g[a] - s[a]).abs() <= 1e-7 * extent))
}

fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()
        .expect("client")
}

/// A random small map as PLY bytes and the points the server must keep.
fn random_map(rng: &mut ChaCha8Rng) -> (Vec<u8>, Vec<[f64; 3]>) {
    let n = rng.random_range(150..400);
    let c = map(rng.random(), pose(rng.random_range(0..6)));
    let c = c.select(&(0..n).collect::<Vec<_>>());
    let bytes = ply(&c);
    let sent = model::sfm::formats::ply::read_ply_bytes(&bytes).expect("own PLY");
    (bytes, points_of(&sent))
}

/// One tenant's load until `stop` (or the server dies): returns when a request fails to
/// connect after the stop flag is set.
async fn load(
    tenant: usize,
    key: String,
    base: String,
    seed: u64,
    ledger: Arc<Mutex<Ledger>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
) {
    use std::sync::atomic::Ordering;
    let c = client();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    while !stop.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(rng.random_range(5..30))).await;
        let mine: Vec<String> = {
            let l = ledger.lock().expect("ledger");
            l.live
                .iter()
                .filter(|(_, (t, _))| *t == tenant)
                .map(|(id, _)| id.clone())
                .collect()
        };
        let op = rng.random_range(0..100);
        if op < 45 || mine.len() < 2 {
            let (bytes, pts) = random_map(&mut rng);
            let idem = rng
                .random_bool(0.5)
                .then(|| format!("k{}", rng.random::<u64>()));
            // With a key, a lost answer is retried once: the retry must not store a copy.
            let tries = if idem.is_some() { 2 } else { 1 };
            for _ in 0..tries {
                let mut req = c
                    .post(format!("{base}/maps?name=m"))
                    .bearer_auth(&key)
                    .body(bytes.clone());
                if let Some(k) = &idem {
                    req = req.header("idempotency-key", k);
                }
                match req.send().await {
                    Ok(r) if r.status() == 201 => {
                        let v: Value = match r.json().await {
                            Ok(v) => v,
                            Err(_) => continue,
                        };
                        let id = v["id"].as_str().unwrap_or_default().to_string();
                        let mut l = ledger.lock().expect("ledger");
                        l.acked_uploads += 1;
                        for j in v["merge_job_ids"].as_array().into_iter().flatten() {
                            l.jobs
                                .push((tenant, j.as_str().unwrap_or_default().to_string()));
                        }
                        if let Some((_, old)) = l.live.insert(id, (tenant, pts.clone())) {
                            assert_eq!(old, pts, "an idempotent replay answered another map");
                        }
                        break;
                    }
                    Ok(r) => {
                        let st = r.status().as_u16();
                        assert!(st == 429 || st == 503, "upload answered {st}");
                        ledger.lock().expect("ledger").refused += 1;
                        break;
                    }
                    Err(_) => {}
                }
            }
        } else if op < 65 {
            let (a, b) = (
                &mine[rng.random_range(0..mine.len())],
                &mine[rng.random_range(0..mine.len())],
            );
            let body = serde_json::json!({"source_map_id": a, "target_map_id": b, "async": true});
            if let Ok(r) = c
                .post(format!("{base}/register"))
                .bearer_auth(&key)
                .json(&body)
                .send()
                .await
            {
                let st = r.status().as_u16();
                if st == 202 {
                    if let Ok(v) = r.json::<Value>().await {
                        let id = v["job"]["id"].as_str().unwrap_or_default().to_string();
                        ledger.lock().expect("ledger").jobs.push((tenant, id));
                    }
                } else {
                    // 404: the map was deleted meanwhile by this tenant's own deletion.
                    assert!([404, 429, 503].contains(&st), "register answered {st}");
                }
            }
        } else if op < 75 {
            let id = mine[rng.random_range(0..mine.len())].clone();
            let pts = ledger.lock().expect("ledger").live.remove(&id);
            let r = c
                .delete(format!("{base}/maps/{id}"))
                .bearer_auth(&key)
                .send()
                .await;
            let mut l = ledger.lock().expect("ledger");
            match r.map(|r| r.status().as_u16()) {
                Ok(200) => {
                    l.deleted.insert(id);
                }
                Ok(429 | 503) => {
                    if let Some(p) = pts {
                        l.live.insert(id, p);
                    }
                }
                Ok(st) => panic!("delete answered {st}"),
                Err(_) => {
                    l.unsure.insert(id);
                }
            }
        } else {
            let path = if op < 88 { "/graph" } else { "/maps" };
            if let Ok(r) = c
                .get(format!("{base}{path}"))
                .bearer_auth(&key)
                .send()
                .await
            {
                let st = r.status().as_u16();
                assert!([200, 429, 503].contains(&st), "GET {path} answered {st}");
            }
        }
    }
}

async fn get(c: &reqwest::Client, s: &Server, key: &str, path: &str) -> reqwest::Response {
    c.get(s.http(path))
        .bearer_auth(key)
        .send()
        .await
        .unwrap_or_else(|e| panic!("GET {path}: {e}"))
}

/// Checks the ledger against a running server; returns the job states seen.
async fn verify(s: &Server, keys: &[String], l: &Ledger) -> HashMap<String, usize> {
    let c = client();
    for (id, (t, pts)) in &l.live {
        let r = get(&c, s, &keys[*t], &format!("/maps/{id}/points.ply")).await;
        assert_eq!(r.status(), 200, "acknowledged map {id} lost");
        let bytes = r.bytes().await.expect("body");
        let got = model::sfm::formats::ply::read_ply_bytes(&bytes).expect("PLY");
        assert!(
            same_geometry(&points_of(&got), pts),
            "map {id}: stored geometry differs"
        );
    }
    for id in &l.deleted {
        // The owner of a deleted map is unknown here: no tenant may see it.
        for k in keys {
            assert_eq!(get(&c, s, k, &format!("/maps/{id}")).await.status(), 404);
        }
    }
    let mut states: HashMap<String, usize> = HashMap::new();
    for (t, id) in &l.jobs {
        let r = get(&c, s, &keys[*t], &format!("/jobs/{id}")).await;
        assert_eq!(r.status(), 200, "acknowledged job {id} lost");
        let v: Value = r.json().await.expect("job");
        *states
            .entry(v["state"].as_str().unwrap_or("?").to_string())
            .or_default() += 1;
    }
    for k in keys {
        let listed: HashSet<String> = map_ids(&c, s, k).await.into_iter().collect();
        let g: Value = get(&c, s, k, "/graph").await.json().await.expect("graph");
        let g = &g["graphs"][0];
        let nodes: HashSet<String> = g["nodes"]
            .as_array()
            .expect("nodes")
            .iter()
            .map(|n| n["map_id"].as_str().unwrap_or_default().to_string())
            .collect();
        assert_eq!(nodes, listed, "graph nodes are not the stored maps");
        for e in g["edges"].as_array().expect("edges") {
            for end in ["source_map_id", "target_map_id"] {
                let m = e[end].as_str().unwrap_or_default();
                assert!(listed.contains(m), "edge to a missing map {m}: {e}");
            }
            let rid = e["registration_id"].as_str().unwrap_or_default();
            let r: Value = get(&c, s, k, &format!("/registrations/{rid}"))
                .await
                .json()
                .await
                .expect("registration");
            let q = &r["quality"];
            assert!(
                q["accepted"] == true || q["tentative"] == true,
                "edge of a rejected registration: {r}"
            );
        }
    }
    states
}

/// The store is clean with the server down.
fn check_store(dir: &std::path::Path) -> String {
    let (out, _) = admin(dir, &["check"]);
    assert!(out.contains(": 0 violations"), "{out}");
    out.lines().last().unwrap_or_default().to_string()
}

const SETS: &[&str] = &[
    "registration.method=fpfh",
    "jobs.workers=1",
    "jobs.lease_s=2",
    "jobs.tenant_queue_capacity=24",
    "merge.all_candidates_up_to=4",
    "merge.top_k=3",
    // The verifier reads every map after each round; the rate quota has its own test.
    "quota.requests_per_s=100000",
    "quota.burst=100000",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn crash_campaign() {
    let rounds: usize = std::env::var("COLABSFM_CHAOS_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let seed: u64 = std::env::var("COLABSFM_CHAOS_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(7);
    let dir = tempfile::tempdir().expect("tempdir");
    let keys: Vec<String> = ["acme", "globex", "initech"]
        .iter()
        .map(|t| key(dir.path(), t, false))
        .collect();
    let ledger = Arc::new(Mutex::new(Ledger::default()));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let started = Instant::now();
    for round in 0..rounds {
        let mut s = Server::start(dir.path(), SETS);
        if round > 0 {
            // No load runs now: the ledger is taken out while the server is checked.
            let l = std::mem::take(&mut *ledger.lock().expect("ledger"));
            verify(&s, &keys, &l).await;
            *ledger.lock().expect("ledger") = l;
        }
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let tasks: Vec<_> = (0..keys.len())
            .map(|t| {
                tokio::spawn(load(
                    t,
                    keys[t].clone(),
                    s.http(""),
                    rng.random(),
                    ledger.clone(),
                    stop.clone(),
                ))
            })
            .collect();
        let run_ms = rng.random_range(300..2500);
        tokio::time::sleep(Duration::from_millis(run_ms)).await;
        s.kill9();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for t in tasks {
            t.await.expect("load task");
        }
        let checked = check_store(dir.path());
        let l = ledger.lock().expect("ledger");
        println!(
            "round {round}: killed after {run_ms} ms; {} maps live, {} deleted, {} unsure, \
             {} jobs, {} uploads acknowledged, {} refused; {checked}",
            l.live.len(),
            l.deleted.len(),
            l.unsure.len(),
            l.jobs.len(),
            l.acked_uploads,
            l.refused
        );
    }
    // Last: restart, let every job finish, check again.
    let s = Server::start(dir.path(), SETS);
    let l = std::mem::take(&mut *ledger.lock().expect("ledger"));
    let deadline = Instant::now() + Duration::from_secs(300);
    let states = loop {
        let states = verify(&s, &keys, &l).await;
        let open = states.get("queued").copied().unwrap_or(0)
            + states.get("running").copied().unwrap_or(0);
        if open == 0 {
            break states;
        }
        assert!(Instant::now() < deadline, "jobs never finished: {states:?}");
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    drop(s);
    let checked = check_store(dir.path());
    println!(
        "crash campaign: {rounds} rounds in {:.1} s, 0 invariant violations; jobs {states:?}; \
         {checked}",
        started.elapsed().as_secs_f64()
    );
    assert!(
        l.acked_uploads > 0 && !l.jobs.is_empty(),
        "the load did nothing"
    );
}

/// Resident set size of a process, bytes (Linux).
fn rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a 10-minute soak run: benchmarks/soak.sh"]
async fn soak_rss_plateaus() {
    let seconds: u64 = std::env::var("COLABSFM_SOAK_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(600);
    let dir = tempfile::tempdir().expect("tempdir");
    let keys: Vec<String> = ["acme", "globex"]
        .iter()
        .map(|t| key(dir.path(), t, false))
        .collect();
    let s = Server::start(dir.path(), &["registration.method=fpfh", "jobs.workers=1"]);
    let pid = s.pid().expect("pid");
    let c = client();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut live: Vec<Vec<String>> = vec![Vec::new(); keys.len()];
    let (t0, mut next_sample) = (Instant::now(), Instant::now());
    let mut samples: Vec<(u64, u64)> = Vec::new();
    let mut ops = 0u64;
    while t0.elapsed() < Duration::from_secs(seconds) {
        if Instant::now() >= next_sample {
            let rss = rss_bytes(pid);
            println!(
                "t={:>4} s  rss={:>7.1} MiB  ops={ops}",
                t0.elapsed().as_secs(),
                rss as f64 / (1 << 20) as f64
            );
            samples.push((t0.elapsed().as_secs(), rss));
            next_sample += Duration::from_secs(10);
        }
        let t = ops as usize % keys.len();
        let k = &keys[t];
        let (bytes, _) = random_map(&mut rng);
        let r = c
            .post(s.http("/maps?auto_merge=true"))
            .bearer_auth(k)
            .body(bytes)
            .send()
            .await
            .expect("upload");
        if r.status() == 201 {
            let v: Value = r.json().await.expect("json");
            live[t].push(v["id"].as_str().unwrap_or_default().to_string());
        }
        let g = get(&c, &s, k, "/graph").await;
        assert_eq!(g.status(), 200);
        // Bounded data: at most 20 maps per tenant.
        while live[t].len() > 20 {
            let id = live[t].remove(0);
            assert_eq!(delete_map(&c, &s, k, &id).await.status(), 200);
        }
        ops += 1;
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let n = samples.len();
    assert!(n >= 6, "too short to judge a plateau");
    let max = |s: &[(u64, u64)]| s.iter().map(|x| x.1).max().unwrap_or(0);
    let (middle, last) = (max(&samples[n / 3..2 * n / 3]), max(&samples[2 * n / 3..]));
    println!(
        "soak: {ops} rounds in {} s; max rss middle third {:.1} MiB, last third {:.1} MiB",
        seconds,
        middle as f64 / (1 << 20) as f64,
        last as f64 / (1 << 20) as f64
    );
    assert!(
        last as f64 <= middle as f64 * 1.10 + 16.0 * (1 << 20) as f64,
        "RSS still growing"
    );
}
