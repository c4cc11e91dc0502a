//! End-to-end tests of `colabsfm serve`: each test starts the real binary on 127.0.0.1 with its
//! own data directory and talks to it with the generated tonic client and with reqwest.
//!
//! Maps are generated (model::synth, small preset): random 75 % subsets of one scene, each moved
//! by a known Sim(3), so every registration has a ground truth.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use colabsfm_proto::v1 as pb;
use colabsfm_proto::v1::map_service_client::MapServiceClient;
use colabsfm_server::convert;
use model::cloud::PointCloud;
use model::Sim3;
use nalgebra::{Rotation3, Vector3};
use prost::Message;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde_json::Value;
use tonic::transport::Channel;

const BIN: &str = env!("CARGO_BIN_EXE_colabsfm");

// ---------------------------------------------------------------- harness

/// Settings every test server gets (small, fast maps; see also each test's own).
const BASE: &[&str] = &[
    "registration.prepare_max_points=3000",
    "registration.mode=sim3",
    "jobs.sync_timeout_s=120",
    "jobs.shutdown_grace_s=10",
    "merge.min_inliers=10",
];

struct Server {
    child: Option<Child>,
    addr: String,
}

impl Server {
    fn start(dir: &Path, sets: &[&str]) -> Server {
        let mut cmd = Command::new(BIN);
        cmd.arg("serve")
            .arg("--data-dir")
            .arg(dir)
            .arg("--listen")
            .arg("127.0.0.1:0");
        for s in BASE.iter().chain(sets) {
            cmd.arg("--set").arg(s);
        }
        cmd.stdin(Stdio::null()).stdout(Stdio::piped());
        if std::env::var_os("COLABSFM_E2E_LOG").is_some() {
            cmd.stderr(Stdio::inherit());
        } else {
            cmd.stderr(Stdio::null());
        }
        let mut child = cmd.spawn().expect("spawn colabsfm serve");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Some(a) = line.strip_prefix("colabsfm listening on ") {
                    let _ = tx.send(a.trim().to_string());
                }
            }
        });
        let addr = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("server did not start");
        Server {
            child: Some(child),
            addr,
        }
    }

    fn http(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    async fn grpc(&self) -> MapServiceClient<Channel> {
        MapServiceClient::connect(format!("http://{}", self.addr))
            .await
            .expect("grpc connect")
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
    }

    /// SIGKILL: no shutdown code runs.
    fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM and wait; returns whether it exited successfully.
    fn terminate(&mut self) -> bool {
        let Some(mut c) = self.child.take() else {
            return false;
        };
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(c.id().to_string())
            .status();
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Ok(Some(st)) = c.try_wait() {
                return st.success();
            }
            if Instant::now() > deadline {
                let _ = c.kill();
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// `colabsfm admin create-key TENANT --create-tenant [--operator]` → the key.
fn key(dir: &Path, tenant: &str, operator: bool) -> String {
    let mut cmd = Command::new(BIN);
    cmd.arg("admin")
        .arg("--data-dir")
        .arg(dir)
        .arg("create-key")
        .arg(tenant)
        .arg("--create-tenant");
    if operator {
        cmd.arg("--operator");
    }
    let out = cmd.output().expect("run admin");
    assert!(
        out.status.success(),
        "admin failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .expect("utf8")
        .trim()
        .to_string()
}

fn authed<T>(msg: T, key: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut().insert(
        "authorization",
        format!("Bearer {key}").parse().expect("metadata"),
    );
    r
}

fn http() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(180))
        .build()
        .expect("client")
}

// ---------------------------------------------------------------- maps with ground truth

/// The scene all test maps come from (world frame).
fn scene() -> &'static PointCloud {
    static SCENE: OnceLock<PointCloud> = OnceLock::new();
    SCENE.get_or_init(|| {
        let rec = model::synth::generate(&model::synth::SynthOptions::small(), 7);
        rec.to_cloud().expect("synthetic scene has points")
    })
}

/// A map: a random 75 % of the scene expressed in its own frame, with `map_from_world`.
fn map(seed: u64, map_from_world: Sim3) -> PointCloud {
    let s = scene();
    let mut idx: Vec<usize> = (0..s.len()).collect();
    idx.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    idx.truncate(s.len() * 3 / 4);
    idx.sort_unstable();
    s.select(&idx).transformed(&map_from_world)
}

fn pose(i: usize) -> Sim3 {
    match i {
        0 => Sim3::identity(),
        1 => Sim3::new(
            1.3,
            Rotation3::from_euler_angles(0.3, -0.2, 1.1),
            Vector3::new(4.0, -2.0, 0.5),
        ),
        _ => Sim3::new(
            0.8,
            Rotation3::from_euler_angles(-0.4, 0.25, -2.0),
            Vector3::new(-3.0, 6.0, -1.0),
        ),
    }
}

fn sim3_of(v: &Value) -> Sim3 {
    let m: Vec<f64> = v["matrix"]
        .as_array()
        .expect("matrix")
        .iter()
        .map(|x| x.as_f64().unwrap_or(f64::NAN))
        .collect();
    assert_eq!(m.len(), 16);
    let sr = nalgebra::Matrix3::from_fn(|r, c| m[r * 4 + c]);
    let scale = sr.determinant().cbrt();
    let rot = model::transform::nearest_rotation(&(sr / scale));
    Sim3::new(scale, rot, Vector3::new(m[3], m[7], m[11]))
}

/// Asserts `got` ≈ `want` on the scene's points (relative to the scene radius), rotation, scale.
fn assert_close(got: &Sim3, want: &Sim3, what: &str) {
    let rot = (got.rotation.inverse() * want.rotation)
        .angle()
        .to_degrees();
    let scale = (got.scale / want.scale - 1.0).abs();
    let pts = scene().points();
    let radius = pts.iter().map(|p| p.coords.norm()).fold(0.0, f64::max) * want.scale;
    let worst = pts
        .iter()
        .step_by(13)
        .map(|p| (got.apply(p) - want.apply(p)).norm())
        .fold(0.0, f64::max);
    assert!(
        rot < 2.0 && scale < 0.02 && worst < 0.02 * radius,
        "{what}: rotation error {rot:.3} deg, scale error {scale:.4}, worst point error {worst:.4} (radius {radius:.2})"
    );
}

fn ply(c: &PointCloud) -> Vec<u8> {
    model::formats::ply::write_ply_bytes(c, model::formats::ply::PlyEncoding::BinaryLittleEndian)
}

async fn upload_grpc(
    client: &mut MapServiceClient<Channel>,
    key: &str,
    name: &str,
    cloud: &PointCloud,
    auto: bool,
) -> Result<pb::Map, tonic::Status> {
    let bytes = convert::packed_from_cloud(cloud).encode_to_vec();
    let mut msgs = vec![pb::UploadMapRequest {
        msg: Some(pb::upload_map_request::Msg::Header(pb::UploadHeader {
            name: name.into(),
            format: pb::MapFormat::Packed as i32,
            options: Some(pb::UploadOptions {
                auto_merge: Some(auto),
            }),
        })),
    }];
    for c in bytes.chunks(16 * 1024) {
        msgs.push(pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Chunk(c.to_vec())),
        });
    }
    client
        .upload_map(authed(tokio_stream::iter(msgs), key))
        .await
        .map(|r| r.into_inner())
}

async fn upload_rest(
    c: &reqwest::Client,
    s: &Server,
    key: &str,
    query: &str,
    body: Vec<u8>,
) -> reqwest::Response {
    c.post(s.http(&format!("/maps?{query}")))
        .bearer_auth(key)
        .body(body)
        .send()
        .await
        .expect("POST /maps")
}

async fn json(r: reqwest::Response) -> Value {
    r.json().await.expect("json body")
}

/// The `error.message` of an error response (empty when absent).
async fn error_message(r: reqwest::Response) -> String {
    json(r).await["error"]["message"]
        .as_str()
        .unwrap_or("")
        .to_string()
}

async fn graph(c: &reqwest::Client, s: &Server, key: &str) -> Value {
    let r = c
        .get(s.http("/graph"))
        .bearer_auth(key)
        .send()
        .await
        .expect("GET /graph");
    assert_eq!(r.status(), 200);
    json(r).await["graphs"][0].clone()
}

/// Polls job `id` until `stop(state)` holds; returns the job's JSON.
async fn poll_job(
    c: &reqwest::Client,
    s: &Server,
    key: &str,
    id: &str,
    what: &str,
    stop: impl Fn(&str) -> bool,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let j = json(
            c.get(s.http(&format!("/jobs/{id}")))
                .bearer_auth(key)
                .send()
                .await
                .expect("job"),
        )
        .await;
        if stop(j["state"].as_str().unwrap_or_default()) {
            return j;
        }
        assert!(Instant::now() < deadline, "job {id} never {what}: {j}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Waits until job `id` is done or failed.
async fn wait_job(c: &reqwest::Client, s: &Server, key: &str, id: &str) -> Value {
    poll_job(c, s, key, id, "finished", |st| {
        st == "done" || st == "failed"
    })
    .await
}

/// Waits until job `id` is done and returns its registration's `target_from_source`.
async fn job_transform(c: &reqwest::Client, s: &Server, key: &str, id: &str) -> Sim3 {
    let done = wait_job(c, s, key, id).await;
    assert_eq!(done["state"], "done", "{done}");
    let reg_id = done["registration_id"].as_str().unwrap_or("");
    let reg = json(
        c.get(s.http(&format!("/registrations/{reg_id}")))
            .bearer_auth(key)
            .send()
            .await
            .expect("registration"),
    )
    .await;
    sim3_of(&reg["target_from_source"])
}

/// `POST /register?async=true` of two stored maps; returns the queued job's id.
async fn register_async(
    c: &reqwest::Client,
    s: &Server,
    key: &str,
    source: &str,
    target: &str,
) -> String {
    let r = c
        .post(s.http("/register?async=true"))
        .bearer_auth(key)
        .json(&serde_json::json!({"source_map_id": source, "target_map_id": target}))
        .send()
        .await
        .expect("async register");
    assert_eq!(r.status(), 202);
    json(r).await["job"]["id"]
        .as_str()
        .expect("job id")
        .to_string()
}

/// `POST /register` with a JSON body, as `key`.
async fn register_json(
    c: &reqwest::Client,
    s: &Server,
    key: &str,
    body: &Value,
) -> reqwest::Response {
    c.post(s.http("/register"))
        .bearer_auth(key)
        .json(body)
        .send()
        .await
        .expect("register")
}

/// The `/metrics` exposition text.
async fn metrics_text(c: &reqwest::Client, s: &Server) -> String {
    c.get(s.http("/metrics"))
        .send()
        .await
        .expect("metrics")
        .text()
        .await
        .expect("text")
}

/// FPFH cache lookups counted by `/metrics`.
#[derive(Debug, Clone, Copy)]
struct CacheLookups {
    fpfh_hits: u64,
    fpfh_misses: u64,
}

async fn cache_lookups(c: &reqwest::Client, s: &Server) -> CacheLookups {
    let m = metrics_text(c, s).await;
    let value = |result: &str| -> u64 {
        let line = format!("colabsfm_cache_lookups_total{{cache=\"fpfh\",result=\"{result}\"}} ");
        m.lines()
            .find_map(|l| l.strip_prefix(&line))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or_else(|| panic!("no {line} in {m}"))
    };
    CacheLookups {
        fpfh_hits: value("hit"),
        fpfh_misses: value("miss"),
    }
}

fn node_pose(g: &Value, map_id: &str) -> Sim3 {
    let n = g["nodes"]
        .as_array()
        .expect("nodes")
        .iter()
        .find(|n| n["map_id"] == map_id)
        .expect("node");
    sim3_of(&n["component_from_map"])
}

// ---------------------------------------------------------------- tests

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
    let cloud = model::formats::ply::read_ply_bytes(&bytes).expect("merged.ply parses");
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
    let back = model::formats::ply::read_ply_bytes(&r.bytes().await.expect("bytes")).expect("ply");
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
    let rec = model::synth::generate(&model::synth::SynthOptions::small(), 3);
    let bin = model::formats::colmap::to_binary_bytes(&rec).expect("colmap bytes");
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
    let txt = model::formats::colmap::to_text(&rec).expect("colmap text");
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
        jobs.extend(
            m["merge_job_ids"]
                .as_array()
                .expect("jobs")
                .iter()
                .map(|j| j.as_str().unwrap_or_default().to_string()),
        );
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

/// Bad input gets the right status and leaves the store unchanged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_refused_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let other = key(dir.path(), "globex", false);
    let s = Server::start(
        dir.path(),
        &[
            "jobs.workers=1",
            "limits.max_upload_bytes=2000000",
            "limits.max_chunks=1000",
            "merge.auto=false",
        ],
    );
    let c = http();
    let mut g = s.grpc().await;
    let small = map(1, pose(0)).select(&(0..500).collect::<Vec<_>>());
    let a = upload_grpc(&mut g, &k, "a", &small, false)
        .await
        .expect("upload");
    let count = |c: reqwest::Client, url: String, key: String| async move {
        let v: Value = c
            .get(url)
            .bearer_auth(key)
            .send()
            .await
            .expect("list")
            .json()
            .await
            .expect("json");
        v["maps"].as_array().map(Vec::len).unwrap_or(usize::MAX)
    };
    assert_eq!(count(c.clone(), s.http("/maps"), k.clone()).await, 1);

    // Truncated COLMAP model.
    let rec = model::synth::generate(&model::synth::SynthOptions::small(), 3);
    let bin = model::formats::colmap::to_binary_bytes(&rec).expect("bytes");
    let cut = &bin.points3d[..bin.points3d.len() / 2];
    let tar = colabsfm_server::ingest::tar_files(&[
        ("cameras.bin", &bin.cameras),
        ("images.bin", &bin.images),
        ("points3D.bin", cut),
    ])
    .expect("tar");
    let tar_len = tar.len();
    let r = upload_rest(&c, &s, &k, "name=cut", tar).await;
    assert_eq!(r.status(), 400, "truncated model of {tar_len} bytes");
    let e = json(r).await;
    assert_eq!(e["error"]["code"], "invalid_argument");
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("points3D.bin"),
        "{e}"
    );

    // NaN coordinates (PLY over REST, packed over gRPC) and an empty cloud.
    let nan_ply = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\nnan 1 2\n".to_vec();
    assert_eq!(
        upload_rest(&c, &s, &k, "name=nan", nan_ply).await.status(),
        400
    );
    let mut nan = convert::packed_from_cloud(&small);
    nan.points[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    let st = upload_grpc_packed(&mut g, &k, nan)
        .await
        .expect_err("NaN refused");
    assert_eq!(st.code(), tonic::Code::InvalidArgument, "{st:?}");
    let st = upload_grpc_packed(&mut g, &k, pb::PackedCloud::default())
        .await
        .expect_err("empty refused");
    assert_eq!(st.code(), tonic::Code::InvalidArgument, "{st:?}");

    // Oversized upload: 413 / RESOURCE_EXHAUSTED naming the limit.
    let big_cloud = {
        let s = scene();
        let idx: Vec<usize> = (0..100_000).map(|i| i % s.len()).collect();
        s.select(&idx)
    };
    let big = ply(&big_cloud);
    assert!(big.len() > 2_000_000);
    let r = upload_rest(&c, &s, &k, "name=big", big).await;
    assert_eq!(r.status(), 413);
    assert!(error_message(r).await.contains("limits.max_upload_bytes"));
    // As a multipart upload of 1–2× the limit: the server reads the whole body (it reads on
    // past the limit, up to another limit's worth), so the client, which writes its whole
    // body before reading, gets the 413 rather than a broken pipe. (Loopback socket buffers
    // usually hide that race, so this checks the answer, not the race.)
    let bigger = {
        let s = scene();
        let idx: Vec<usize> = (0..60_000).map(|i| i % s.len()).collect();
        ply(&s.select(&idx))
    };
    assert!(
        bigger.len() > 2_000_000 && bigger.len() < 4_000_000,
        "{}",
        bigger.len()
    );
    let form = reqwest::multipart::Form::new().text("name", "big").part(
        "file",
        reqwest::multipart::Part::bytes(bigger).file_name("big.ply"),
    );
    let r = http()
        .post(s.http("/maps"))
        .bearer_auth(&k)
        .multipart(form)
        .send()
        .await
        .expect("multipart upload answered");
    assert_eq!(r.status(), 413);
    assert!(error_message(r).await.contains("limits.max_upload_bytes"));
    let st = upload_grpc(&mut g, &k, "big", &big_cloud, false)
        .await
        .expect_err("too big");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    assert!(st.message().contains("limits.max_upload_bytes"), "{st:?}");

    // Authentication and tenant scoping.
    // Too many chunks: the small map in 1-byte chunks.
    let bytes = convert::packed_from_cloud(&small).encode_to_vec();
    let st = upload_grpc_chunks(&mut g, &k, &bytes, 1)
        .await
        .expect_err("too many chunks");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    assert!(st.message().contains("limits.max_chunks"), "{st:?}");

    let r = c.get(s.http("/maps")).send().await.expect("no key");
    assert_eq!(r.status(), 401);
    let r = c
        .get(s.http("/maps"))
        .bearer_auth("csfm_not_a_key")
        .send()
        .await
        .expect("bad key");
    assert_eq!(r.status(), 401);
    let r = c
        .get(s.http(&format!("/maps/{}", a.id)))
        .bearer_auth(&other)
        .send()
        .await
        .expect("other tenant");
    assert_eq!(r.status(), 404);
    let r = c
        .get(s.http("/maps/map_doesnotexist"))
        .bearer_auth(&other)
        .send()
        .await
        .expect("missing");
    assert_eq!(r.status(), 404);
    let st = g
        .get_map(authed(pb::GetMapRequest { id: a.id.clone() }, &other))
        .await
        .expect_err("other tenant");
    assert_eq!(st.code(), tonic::Code::NotFound);
    let st = g
        .list_maps(tonic::Request::new(pb::ListMapsRequest {}))
        .await
        .expect_err("no key");
    assert_eq!(st.code(), tonic::Code::Unauthenticated);
    let r = c
        .delete(s.http(&format!("/maps/{}", a.id)))
        .bearer_auth(&other)
        .send()
        .await
        .expect("delete other");
    assert_eq!(r.status(), 404);
    let r = c
        .post(s.http("/register"))
        .bearer_auth(&other)
        .json(&serde_json::json!({"source_map_id": a.id, "target_map_id": a.id}))
        .send()
        .await
        .expect("register other");
    assert_eq!(r.status(), 404);
    let r = c
        .post(s.http("/register"))
        .bearer_auth(&k)
        .body("{not json")
        .send()
        .await
        .expect("bad json");
    assert_eq!(r.status(), 400);
    let r = c
        .post(s.http("/register?mode=affine"))
        .bearer_auth(&k)
        .json(&serde_json::json!({"source_map_id": a.id, "target_map_id": a.id}))
        .send()
        .await
        .expect("bad mode");
    assert_eq!(r.status(), 400);

    let r = c
        .post(s.http("/register?method=no-such-method"))
        .bearer_auth(&k)
        .json(&serde_json::json!({"source_map_id": a.id, "target_map_id": a.id}))
        .send()
        .await
        .expect("bad method");
    assert_eq!(r.status(), 400);
    assert!(json(r).await["error"]["message"]
        .as_str()
        .unwrap_or("")
        .contains("fpfh"));

    // The store is unchanged and the server healthy.
    assert_eq!(count(c.clone(), s.http("/maps"), k.clone()).await, 1);
    assert_eq!(count(c.clone(), s.http("/maps"), other.clone()).await, 0);
    assert_eq!(
        c.get(s.http("/readyz"))
            .send()
            .await
            .expect("ready")
            .status(),
        200
    );
}

async fn upload_grpc_chunks(
    g: &mut MapServiceClient<Channel>,
    key: &str,
    bytes: &[u8],
    chunk: usize,
) -> Result<pb::Map, tonic::Status> {
    let mut msgs = vec![pb::UploadMapRequest {
        msg: Some(pb::upload_map_request::Msg::Header(pb::UploadHeader {
            name: "chunks".into(),
            format: pb::MapFormat::Packed as i32,
            options: None,
        })),
    }];
    msgs.extend(bytes.chunks(chunk).map(|c| pb::UploadMapRequest {
        msg: Some(pb::upload_map_request::Msg::Chunk(c.to_vec())),
    }));
    g.upload_map(authed(tokio_stream::iter(msgs), key))
        .await
        .map(|r| r.into_inner())
}

async fn upload_grpc_packed(
    g: &mut MapServiceClient<Channel>,
    key: &str,
    p: pb::PackedCloud,
) -> Result<pb::Map, tonic::Status> {
    let msgs = vec![
        pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Header(pb::UploadHeader {
                name: "x".into(),
                format: pb::MapFormat::Packed as i32,
                options: None,
            })),
        },
        pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Chunk(p.encode_to_vec())),
        },
    ];
    g.upload_map(authed(tokio_stream::iter(msgs), key))
        .await
        .map(|r| r.into_inner())
}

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
    let ev = tokio::time::timeout(Duration::from_secs(10), watch.message())
        .await
        .expect("event in time")
        .expect("ok")
        .expect("event");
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
    assert!(m.contains("colabsfm_jobs_queued 2"), "{m}");
    assert!(m.contains("colabsfm_queue_full_total 2"), "{m}");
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

/// A dense map (≈250k points: jittered copies of the scene) so that a registration job runs for
/// seconds in a debug build and can be interrupted while running.
fn dense_map(seed: u64, map_from_world: Sim3) -> PointCloud {
    let s = scene();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let noise = rand_distr::Normal::new(0.0, 0.01).expect("valid sigma");
    let (mut pts, mut vps) = (Vec::new(), Vec::new());
    for _ in 0..200 {
        for (p, v) in s.points().iter().zip(s.viewpoints()) {
            let d = Vector3::from_fn(|_, _| rand_distr::Distribution::sample(&noise, &mut rng));
            pts.push(map_from_world.apply(&(p + d)));
            vps.push(map_from_world.apply(v));
        }
    }
    PointCloud::new(pts, vps, None).expect("finite dense map")
}

async fn wait_state(c: &reqwest::Client, s: &Server, key: &str, id: &str, want: &str) {
    poll_job(c, s, key, id, &format!("reached {want}"), |st| st == want).await;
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

/// The learned matcher. With the bundled model "auto" (the default) runs the model manifest's
/// `default_method`; an explicit "network" runs it, reported as method "network" with the
/// model's name in model_version; "hybrid" runs both and names the kept one ("hybrid:fpfh" or
/// "hybrid:network"); "fpfh" stays selectable. With `network.model=none` "auto" is fpfh and an
/// explicit "network" or "hybrid" is refused with 400 / INVALID_ARGUMENT saying why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn network_method_selection() {
    let bundled = colabsfm_server::network::bundled_manifest().expect("bundled manifest");
    let c = http();
    for (sets, network) in [
        (&["jobs.workers=1"][..], true),
        (&["network.model=none"][..], false),
    ] {
        let dir = tempfile::tempdir().expect("tempdir");
        let k = key(dir.path(), "acme", false);
        let s = Server::start(dir.path(), sets);
        let mut g = s.grpc().await;
        let a =
            json(upload_rest(&c, &s, &k, "name=a&auto_merge=false", ply(&map(1, pose(0)))).await)
                .await;
        let b =
            json(upload_rest(&c, &s, &k, "name=b&auto_merge=false", ply(&map(2, pose(1)))).await)
                .await;
        let (a_id, b_id) = (a["id"].as_str().expect("a"), b["id"].as_str().expect("b"));
        let register = |method: Option<&str>| {
            let mut body = serde_json::json!({"source_map_id": b_id, "target_map_id": a_id});
            if let Some(m) = method {
                body["method"] = m.into();
            }
            c.post(s.http("/register"))
                .bearer_auth(&k)
                .json(&body)
                .send()
        };
        let reg = json(register(None).await.expect("register")).await;
        assert_eq!(reg["job"]["state"], "done", "{reg}");
        let auto = if network {
            bundled.default_method.as_str()
        } else {
            "fpfh"
        };
        let method = reg["registration"]["method"].as_str().unwrap_or("");
        assert!(
            method == auto || (auto == "hybrid" && method.starts_with("hybrid:")),
            "auto is {auto}: {reg}"
        );
        let reg = json(register(Some("fpfh")).await.expect("register")).await;
        assert_eq!(reg["registration"]["method"], "fpfh", "{reg}");
        assert_eq!(
            reg["registration"]["candidates"],
            serde_json::json!([]),
            "{reg}"
        );
        assert!(
            !reg["registration"]["model_version"]
                .as_str()
                .unwrap_or("/")
                .contains('/'),
            "{reg}"
        );
        assert_close(
            &sim3_of(&reg["registration"]["target_from_source"]),
            &pose(1).inverse(),
            "fpfh a_from_b",
        );
        let r = register(Some("network")).await.expect("register");
        if network {
            assert_eq!(r.status(), 200);
            let reg = json(r).await;
            assert_eq!(reg["job"]["state"], "done", "{reg}");
            assert_eq!(reg["registration"]["method"], "network", "{reg}");
            let mv = reg["registration"]["model_version"].as_str().unwrap_or("");
            assert!(mv.ends_with(&format!("/{}", bundled.name)), "{reg}");
            // hybrid: both matchers run, the kept one is named, the model is recorded.
            let r = register(Some("hybrid")).await.expect("register");
            assert_eq!(r.status(), 200);
            let reg = json(r).await;
            assert_eq!(reg["job"]["state"], "done", "{reg}");
            let kept = reg["registration"]["method"].as_str().unwrap_or("");
            assert!(kept == "hybrid:fpfh" || kept == "hybrid:network", "{reg}");
            // Both matchers' outcomes are reported; the kept one is named and scored highest.
            let cands = reg["registration"]["candidates"]
                .as_array()
                .expect("candidates");
            let mut methods: Vec<&str> =
                cands.iter().filter_map(|c| c["method"].as_str()).collect();
            methods.sort_unstable();
            assert_eq!(methods, ["fpfh", "network"], "{reg}");
            let winner: Vec<_> = cands.iter().filter(|c| c["kept"] == true).collect();
            assert_eq!(winner.len(), 1, "{reg}");
            assert_eq!(
                format!("hybrid:{}", winner[0]["method"].as_str().unwrap_or("")),
                kept
            );
            let score = |c: &serde_json::Value| c["score"].as_f64().unwrap_or(-1.0);
            assert!(cands.iter().all(|c| score(c) <= score(winner[0])), "{reg}");
            assert!(score(winner[0]) > 0.5, "maps overlap fully: {reg}");
            // The same over gRPC, read back from the store.
            let id = reg["registration"]["id"].as_str().expect("id").to_string();
            let got = g
                .get_registration(authed(pb::GetRegistrationRequest { id }, &k))
                .await
                .expect("get_registration")
                .into_inner();
            assert_eq!(got.candidates.len(), 2, "{got:?}");
            assert_eq!(
                got.candidates.iter().filter(|c| c.kept).count(),
                1,
                "{got:?}"
            );
            let mv = reg["registration"]["model_version"].as_str().unwrap_or("");
            assert!(mv.ends_with(&format!("/{}", bundled.name)), "{reg}");
            assert_close(
                &sim3_of(&reg["registration"]["target_from_source"]),
                &pose(1).inverse(),
                "hybrid a_from_b",
            );
        } else {
            assert_eq!(r.status(), 400);
            let msg = error_message(r).await;
            assert!(msg.contains("\"network\" is not available"), "{msg}");
            let r = register(Some("hybrid")).await.expect("register");
            assert_eq!(r.status(), 400);
            let msg = error_message(r).await;
            assert!(msg.contains("\"hybrid\" is not available"), "{msg}");
            let e = g
                .register(authed(
                    pb::RegisterRequest {
                        source: Some(pb::register_request::Source::SourceMapId(b_id.into())),
                        target: Some(pb::register_request::Target::TargetMapId(a_id.into())),
                        method: "network".into(),
                        ..Default::default()
                    },
                    &k,
                ))
                .await
                .expect_err("network is unavailable");
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        }
    }
}
