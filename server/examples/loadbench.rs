//! Load benchmark client for a running `colabsfm serve` (run by `deploy/loadbench.sh`).
//!
//! Uploads `--uploads` generated maps (without merging) from `--clients` concurrent clients,
//! then two overlapping maps, then runs `--clients` concurrent loops of synchronous
//! `POST /register` for `--seconds` (bounded: also at most `--max-requests` in total), all on
//! loopback. `--addr` takes one address or several, comma-separated (replicas of one store):
//! client `i` talks to address `i mod n`. Prints uploads/s and registrations/s with their
//! p50/p99 latency, and the error count.
//!
//! `cargo run --release -p colabsfm --example loadbench -- --addr 127.0.0.1:PORT --key KEY`

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use model::Sim3;
use nalgebra::{Rotation3, Vector3};
use rand::seq::SliceRandom;
use rand::SeedableRng;

struct Args {
    addrs: Vec<String>,
    key: String,
    clients: usize,
    seconds: f64,
    max_requests: u64,
    uploads: usize,
}

fn args() -> Result<Args, String> {
    let mut a = Args {
        addrs: Vec::new(),
        key: String::new(),
        clients: 4,
        seconds: 20.0,
        max_requests: 10_000,
        uploads: 0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--addr" => a.addrs = val()?.split(',').map(str::to_string).collect(),
            "--uploads" => a.uploads = val()?.parse().map_err(|e| format!("--uploads: {e}"))?,
            "--key" => a.key = val()?,
            "--clients" => a.clients = val()?.parse().map_err(|e| format!("--clients: {e}"))?,
            "--seconds" => a.seconds = val()?.parse().map_err(|e| format!("--seconds: {e}"))?,
            "--max-requests" => {
                a.max_requests = val()?.parse().map_err(|e| format!("--max-requests: {e}"))?
            }
            other => return Err(format!("unknown flag {other}")),
        }
    }
    if a.addrs.iter().all(String::is_empty) || a.key.is_empty() || a.clients == 0 {
        return Err("--addr, --key and at least one client are required".into());
    }
    let local = a.addrs.iter().all(|addr| {
        addr.starts_with("127.") || addr.starts_with("localhost") || addr.starts_with("[::1]")
    });
    if !local {
        return Err("the benchmark only targets loopback addresses".into());
    }
    Ok(a)
}

/// A generated scene's two overlapping parts (PLY), the second moved by a Sim(3), and
/// `extra` more parts for the upload phase.
fn maps(extra: usize) -> (Vec<u8>, Vec<u8>, Vec<Vec<u8>>) {
    let rec = model::dataset::synth::generate(&model::dataset::synth::SynthOptions::small(), 7);
    let scene = rec.to_cloud().expect("synthetic scene");
    let part = |seed: u64, t: Sim3| {
        let mut idx: Vec<usize> = (0..scene.len()).collect();
        idx.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
        idx.truncate(scene.len() * 3 / 4);
        idx.sort_unstable();
        let c = scene.select(&idx).transformed(&t);
        model::sfm::formats::ply::write_ply_bytes(
            &c,
            model::sfm::formats::ply::PlyEncoding::BinaryLittleEndian,
        )
    };
    let t = Sim3::new(
        1.2,
        Rotation3::from_euler_angles(0.3, -0.1, 0.9),
        Vector3::new(2.0, 1.0, -1.0),
    );
    let more = (0..extra).map(|i| part(100 + i as u64, t)).collect();
    (part(1, Sim3::identity()), part(2, t), more)
}

/// Latency percentile `p` (0..1) of sorted seconds, in ms.
fn pct_ms(sorted: &[f64], p: f64) -> f64 {
    sorted
        .get(((sorted.len() as f64 - 1.0) * p).round() as usize)
        .map_or(f64::NAN, |s| s * 1e3)
}

#[tokio::main]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = args()?;
    let bases: Vec<String> = a
        .addrs
        .iter()
        .map(|addr| format!("http://{addr}"))
        .collect();
    let base_of = |client: usize| bases[client % bases.len()].clone();
    let base = base_of(0);
    let c = reqwest::Client::builder()
        .timeout(Duration::from_secs(300))
        .build()?;
    let (ma, mb, more) = maps(a.uploads);

    // Upload phase: `--uploads` maps, client i taking every clients-th one.
    let more = Arc::new(more);
    let started = Instant::now();
    let mut tasks = Vec::new();
    for client in 0..a.clients {
        let (c, base, key, more) = (c.clone(), base_of(client), a.key.clone(), more.clone());
        let clients = a.clients;
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut errors = 0u64;
            for (i, body) in more.iter().enumerate().skip(client).step_by(clients) {
                let t = Instant::now();
                let r = c
                    .post(format!(
                        "{base}/maps?name=up-{i}&format=ply&auto_merge=false"
                    ))
                    .bearer_auth(&key)
                    .body(body.clone())
                    .send()
                    .await;
                match r {
                    Ok(r) if r.status() == 201 => lat.push(t.elapsed().as_secs_f64()),
                    _ => errors += 1,
                }
            }
            (lat, errors)
        }));
    }
    let (mut up_lat, mut up_errors) = (Vec::new(), 0);
    for t in tasks {
        let (lat, errors) = t.await?;
        up_lat.extend(lat);
        up_errors += errors;
    }
    let up_wall = started.elapsed().as_secs_f64();
    up_lat.sort_by(f64::total_cmp);

    let mut ids = Vec::new();
    for (name, body) in [("bench-a", ma), ("bench-b", mb)] {
        let r = c
            .post(format!(
                "{base}/maps?name={name}&format=ply&auto_merge=false"
            ))
            .bearer_auth(&a.key)
            .body(body)
            .send()
            .await?;
        let v: serde_json::Value = r.error_for_status()?.json().await?;
        ids.push(v["id"].as_str().unwrap_or_default().to_string());
    }
    // Warm-up (prepares and caches both maps).
    let body = serde_json::json!({"source_map_id": ids[1], "target_map_id": ids[0]});
    c.post(format!("{base}/register"))
        .bearer_auth(&a.key)
        .json(&body)
        .send()
        .await?
        .error_for_status()?;

    let deadline = Instant::now() + Duration::from_secs_f64(a.seconds);
    let issued = Arc::new(AtomicU64::new(0));
    let errors = Arc::new(AtomicU64::new(0));
    let started = Instant::now();
    let mut tasks = Vec::new();
    for client in 0..a.clients {
        let (c, base, key, body) = (c.clone(), base_of(client), a.key.clone(), body.clone());
        let (issued, errors) = (issued.clone(), errors.clone());
        let max = a.max_requests;
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            while Instant::now() < deadline && issued.fetch_add(1, Ordering::SeqCst) < max {
                let t = Instant::now();
                let r = c
                    .post(format!("{base}/register"))
                    .bearer_auth(&key)
                    .json(&body)
                    .send()
                    .await;
                let ok = match r {
                    Ok(r) if r.status() == 200 => r
                        .json::<serde_json::Value>()
                        .await
                        .map(|v| v["job"]["state"] == "done")
                        .unwrap_or(false),
                    _ => false,
                };
                if ok {
                    lat.push(t.elapsed().as_secs_f64());
                } else {
                    errors.fetch_add(1, Ordering::SeqCst);
                }
            }
            lat
        }));
    }
    let mut lat = Vec::new();
    for t in tasks {
        lat.extend(t.await?);
    }
    let wall = started.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    println!(
        "clients={} replicas={} seconds={wall:.1}",
        a.clients,
        bases.len()
    );
    if a.uploads > 0 {
        println!(
            "uploads={} uploads_per_second={:.2} upload_p50_ms={:.1} upload_p99_ms={:.1} upload_errors={up_errors}",
            up_lat.len(),
            up_lat.len() as f64 / up_wall,
            pct_ms(&up_lat, 0.5),
            pct_ms(&up_lat, 0.99)
        );
    }
    println!(
        "registrations={} per_second={:.2}",
        lat.len(),
        lat.len() as f64 / wall
    );
    println!(
        "p50_ms={:.1} p99_ms={:.1}",
        pct_ms(&lat, 0.5),
        pct_ms(&lat, 0.99)
    );
    println!("errors={}", errors.load(Ordering::SeqCst));
    Ok(())
}
