//! The shared harness: starting and stopping `colabsfm serve`, gRPC and HTTP clients, API keys,
//! maps with a known ground truth, and request / polling / metrics helpers used by every area.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use colabsfm_proto::v1 as pb;
use colabsfm_proto::v1::map_service_client::MapServiceClient;
use colabsfm_server::convert;
use model::geometry::cloud::PointCloud;
use model::Sim3;
use nalgebra::{Rotation3, Vector3};
use prost::Message;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde_json::Value;
use tonic::transport::Channel;

const BIN: &str = env!("CARGO_BIN_EXE_colabsfm");

/// Settings every test server gets (small, fast maps; see also each test's own).
const BASE: &[&str] = &[
    "registration.prepare_max_points=3000",
    "registration.mode=sim3",
    "jobs.sync_timeout_s=120",
    "jobs.shutdown_grace_s=10",
];

/// The PostgreSQL server the suite runs on ([`colabsfm_server::store::TEST_POSTGRES_ENV`]), or
/// `None`: SQLite files in each test's data folder.
pub(crate) fn postgres() -> Option<String> {
    std::env::var(colabsfm_server::store::TEST_POSTGRES_ENV).ok()
}

/// The database flags of the store kept for the data folder `dir`: `--data-dir DIR`, plus, on
/// PostgreSQL, `--database-url` of a database created for that folder on first use (its URL
/// is kept in `DIR/postgres-url`, so a restarted server or an admin command finds the same
/// data) and map geometry in an object store folder `DIR/objects`. So the suite runs once
/// with geometry in SQLite rows and once on PostgreSQL with it in an object store.
pub(crate) fn store_flags(dir: &Path) -> Vec<std::ffi::OsString> {
    let mut flags = vec!["--data-dir".into(), dir.as_os_str().to_owned()];
    if let Some(server) = postgres() {
        let file = dir.join("postgres-url");
        let url = match std::fs::read_to_string(&file) {
            Ok(url) => url,
            Err(_) => {
                // A runtime of its own: callers may be inside a tokio runtime or not.
                let url = std::thread::spawn(move || {
                    tokio::runtime::Builder::new_current_thread()
                        .enable_all()
                        .build()
                        .expect("runtime")
                        .block_on(colabsfm_server::store::create_test_database(&server))
                        .expect("create a PostgreSQL test database")
                })
                .join()
                .expect("create database");
                std::fs::create_dir_all(dir).expect("data dir");
                std::fs::write(&file, &url).expect("write postgres-url");
                url
            }
        };
        flags.push("--database-url".into());
        flags.push(url.into());
        flags.push("--set".into());
        flags.push(format!("storage.objects=file://{}", dir.join("objects").display()).into());
    }
    flags
}

/// Skips the calling test (returns true) when the suite runs on PostgreSQL: for tests of
/// SQLite's own file (backup by `VACUUM INTO`, file modes, damaged files).
pub(crate) fn sqlite_only(test: &str) -> bool {
    if postgres().is_some() {
        eprintln!("{test}: skipped on PostgreSQL (it tests the SQLite file)");
        return true;
    }
    false
}

pub(crate) struct Server {
    child: Option<Child>,
    pub(crate) addr: String,
}

impl Server {
    pub(crate) fn start(dir: &Path, sets: &[&str]) -> Server {
        let stderr = if std::env::var_os("COLABSFM_E2E_LOG").is_some() {
            Stdio::inherit()
        } else {
            Stdio::null()
        };
        Server::start_with_stderr(dir, sets, stderr)
    }

    /// [`Server::start`] with the server's stderr (its log) going to `stderr`; with
    /// `Stdio::piped()`, [`Server::take_stderr`] reads it.
    pub(crate) fn start_with_stderr(dir: &Path, sets: &[&str], stderr: Stdio) -> Server {
        Server::spawn(Command::new(BIN), dir, sets, stderr)
    }

    /// [`Server::start`] under a soft limit of `files` open files (the hard limit unchanged),
    /// as a shell's `ulimit -S -n` sets it.
    pub(crate) fn start_with_soft_open_files(dir: &Path, sets: &[&str], files: u32) -> Server {
        let mut cmd = Command::new("sh");
        cmd.arg("-c")
            .arg(format!("ulimit -S -n {files} && exec \"$0\" \"$@\""))
            .arg(BIN);
        Server::spawn(cmd, dir, sets, Stdio::null())
    }

    fn spawn(mut cmd: Command, dir: &Path, sets: &[&str], stderr: Stdio) -> Server {
        cmd.arg("serve")
            .args(store_flags(dir))
            .arg("--listen")
            .arg("127.0.0.1:0");
        for s in BASE.iter().chain(sets) {
            cmd.arg("--set").arg(s);
        }
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(stderr);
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

    /// The server process's id (while it runs).
    pub(crate) fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    pub(crate) fn http(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    pub(crate) async fn grpc(&self) -> MapServiceClient<Channel> {
        MapServiceClient::connect(format!("http://{}", self.addr))
            .await
            .expect("grpc connect")
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
    }

    /// The server's piped stderr (see [`Server::start_with_stderr`]).
    pub(crate) fn take_stderr(&mut self) -> Option<std::process::ChildStderr> {
        self.child.as_mut()?.stderr.take()
    }

    /// SIGKILL: no shutdown code runs.
    pub(crate) fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM and wait; returns whether it exited successfully.
    pub(crate) fn terminate(&mut self) -> bool {
        self.signal_term();
        self.wait_exit()
    }

    /// Sends SIGTERM and returns at once.
    pub(crate) fn signal_term(&self) {
        if let Some(c) = &self.child {
            let _ = Command::new("kill")
                .arg("-TERM")
                .arg(c.id().to_string())
                .status();
        }
    }

    /// Waits up to 30 s for the process to exit; true when it exited successfully.
    pub(crate) fn wait_exit(&mut self) -> bool {
        let Some(mut c) = self.child.take() else {
            return false;
        };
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

/// Runs `colabsfm admin --data-dir DIR ARGS...` to its end.
pub(crate) fn run_admin(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(BIN)
        .arg("admin")
        .args(store_flags(dir))
        .args(args)
        .output()
        .expect("run admin")
}

/// Runs `colabsfm admin --data-dir DIR ARGS...`; (stdout, stderr) of a successful run.
pub(crate) fn admin(dir: &Path, args: &[&str]) -> (String, String) {
    let out = run_admin(dir, args);
    assert!(
        out.status.success(),
        "admin {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    (
        String::from_utf8(out.stdout).expect("utf8"),
        String::from_utf8(out.stderr).expect("utf8"),
    )
}

/// Runs `colabsfm admin --data-dir DIR ARGS...`, which must fail; its stderr.
pub(crate) fn admin_fails(dir: &Path, args: &[&str]) -> String {
    let out = run_admin(dir, args);
    assert!(!out.status.success(), "admin {args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The next `WatchGraph` event, within 10 s.
pub(crate) async fn next_event(watch: &mut tonic::Streaming<pb::GraphEvent>) -> pb::GraphEvent {
    tokio::time::timeout(Duration::from_secs(10), watch.message())
        .await
        .expect("event in time")
        .expect("ok")
        .expect("event")
}

/// `colabsfm admin create-key TENANT --create-tenant [--operator]` → the key.
pub(crate) fn key(dir: &Path, tenant: &str, operator: bool) -> String {
    let mut cmd = Command::new(BIN);
    cmd.arg("admin")
        .args(store_flags(dir))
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

pub(crate) fn authed<T>(msg: T, key: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut().insert(
        "authorization",
        format!("Bearer {key}").parse().expect("metadata"),
    );
    r
}

pub(crate) fn http() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(180))
        .build()
        .expect("client")
}

// ---------------------------------------------------------------- maps with ground truth

/// The scene all test maps come from (world frame).
pub(crate) fn scene() -> &'static PointCloud {
    static SCENE: OnceLock<PointCloud> = OnceLock::new();
    SCENE.get_or_init(|| {
        let rec = model::dataset::synth::generate(&model::dataset::synth::SynthOptions::small(), 7);
        rec.to_cloud().expect("synthetic scene has points")
    })
}

/// A map: a random 75 % of the scene expressed in its own frame, with `map_from_world`.
pub(crate) fn map(seed: u64, map_from_world: Sim3) -> PointCloud {
    let s = scene();
    let mut idx: Vec<usize> = (0..s.len()).collect();
    idx.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    idx.truncate(s.len() * 3 / 4);
    idx.sort_unstable();
    s.select(&idx).transformed(&map_from_world)
}

pub(crate) fn pose(i: usize) -> Sim3 {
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

pub(crate) fn sim3_of(v: &Value) -> Sim3 {
    let m: Vec<f64> = v["matrix"]
        .as_array()
        .expect("matrix")
        .iter()
        .map(|x| x.as_f64().unwrap_or(f64::NAN))
        .collect();
    assert_eq!(m.len(), 16);
    let sr = nalgebra::Matrix3::from_fn(|r, c| m[r * 4 + c]);
    let scale = sr.determinant().cbrt();
    let rot = model::geometry::transform::nearest_rotation(&(sr / scale));
    Sim3::new(scale, rot, Vector3::new(m[3], m[7], m[11]))
}

/// Asserts `got` ≈ `want` on the scene's points (relative to the scene radius), rotation, scale.
pub(crate) fn assert_close(got: &Sim3, want: &Sim3, what: &str) {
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

pub(crate) fn ply(c: &PointCloud) -> Vec<u8> {
    model::sfm::formats::ply::write_ply_bytes(
        c,
        model::sfm::formats::ply::PlyEncoding::BinaryLittleEndian,
    )
}

pub(crate) async fn upload_grpc(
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
            labels: Default::default(),
            geo: None,
            device_frame: None,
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

pub(crate) async fn upload_rest(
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

/// The ids of the maps `GET /maps` lists for `key`.
pub(crate) async fn map_ids(c: &reqwest::Client, s: &Server, key: &str) -> Vec<String> {
    let v = json(
        c.get(s.http("/maps"))
            .bearer_auth(key)
            .send()
            .await
            .expect("GET /maps"),
    )
    .await;
    v["maps"]
        .as_array()
        .unwrap_or_else(|| panic!("no maps in {v}"))
        .iter()
        .map(|m| m["id"].as_str().unwrap_or_default().to_string())
        .collect()
}

/// `DELETE /maps/{id}` with `key`.
pub(crate) async fn delete_map(
    c: &reqwest::Client,
    s: &Server,
    key: &str,
    id: &str,
) -> reqwest::Response {
    c.delete(s.http(&format!("/maps/{id}")))
        .bearer_auth(key)
        .send()
        .await
        .expect("DELETE /maps/{id}")
}

/// The `merge_job_ids` of an upload's JSON answer.
pub(crate) fn merge_jobs(upload: &Value) -> Vec<String> {
    upload["merge_job_ids"]
        .as_array()
        .expect("merge_job_ids")
        .iter()
        .map(|j| j.as_str().unwrap_or_default().to_string())
        .collect()
}

pub(crate) async fn json(r: reqwest::Response) -> Value {
    r.json().await.expect("json body")
}

/// The `detail` of an error response's problem details (empty when absent).
pub(crate) async fn error_message(r: reqwest::Response) -> String {
    json(r).await["detail"].as_str().unwrap_or("").to_string()
}

pub(crate) async fn graph(c: &reqwest::Client, s: &Server, key: &str) -> Value {
    let r = c
        .get(s.http("/graph"))
        .bearer_auth(key)
        .send()
        .await
        .expect("GET /graph");
    assert_eq!(r.status(), 200);
    json(r).await["graphs"][0].clone()
}

/// Job `id`'s JSON (`GET /jobs/{id}`).
pub(crate) async fn job(c: &reqwest::Client, s: &Server, key: &str, id: &str) -> Value {
    json(
        c.get(s.http(&format!("/jobs/{id}")))
            .bearer_auth(key)
            .send()
            .await
            .expect("job"),
    )
    .await
}

/// Polls job `id` until `stop(state)` holds; returns the job's JSON.
pub(crate) async fn poll_job(
    c: &reqwest::Client,
    s: &Server,
    key: &str,
    id: &str,
    what: &str,
    stop: impl Fn(&str) -> bool,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let j = job(c, s, key, id).await;
        if stop(j["state"].as_str().unwrap_or_default()) {
            return j;
        }
        assert!(Instant::now() < deadline, "job {id} never {what}: {j}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Waits until job `id` is done or failed.
pub(crate) async fn wait_job(c: &reqwest::Client, s: &Server, key: &str, id: &str) -> Value {
    poll_job(c, s, key, id, "finished", |st| {
        st == "done" || st == "failed"
    })
    .await
}

/// Waits until job `id` is done and returns its registration's `target_from_source`.
pub(crate) async fn job_transform(c: &reqwest::Client, s: &Server, key: &str, id: &str) -> Sim3 {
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
pub(crate) async fn register_async(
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
pub(crate) async fn register_json(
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
pub(crate) async fn metrics_text(c: &reqwest::Client, s: &Server) -> String {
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
pub(crate) struct CacheLookups {
    pub(crate) fpfh_hits: u64,
    pub(crate) fpfh_misses: u64,
}

/// The value of the sample `series` (metric name plus labels, exactly as exposed) in the
/// `/metrics` text `m`: the whole line must be `series VALUE`, so `colabsfm_jobs_queued` never
/// matches `colabsfm_jobs_queued_total`, nor a value of 2 one of 20.
pub(crate) fn metric_value(m: &str, series: &str) -> u64 {
    m.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no {series} in {m}"))
}

pub(crate) async fn cache_lookups(c: &reqwest::Client, s: &Server) -> CacheLookups {
    let m = metrics_text(c, s).await;
    let value = |result: &str| -> u64 {
        metric_value(
            &m,
            &format!("colabsfm_cache_lookups_total{{cache=\"fpfh\",result=\"{result}\"}}"),
        )
    };
    CacheLookups {
        fpfh_hits: value("hit"),
        fpfh_misses: value("miss"),
    }
}

pub(crate) fn node_pose(g: &Value, map_id: &str) -> Sim3 {
    let n = g["nodes"]
        .as_array()
        .expect("nodes")
        .iter()
        .find(|n| n["map_id"] == map_id)
        .expect("node");
    sim3_of(&n["component_from_map"])
}

/// The header message of a gRPC upload of a packed cloud named `name`.
pub(crate) fn packed_header(name: &str) -> pb::UploadMapRequest {
    pb::UploadMapRequest {
        msg: Some(pb::upload_map_request::Msg::Header(pb::UploadHeader {
            name: name.into(),
            format: pb::MapFormat::Packed as i32,
            options: None,
            labels: Default::default(),
            geo: None,
            device_frame: None,
        })),
    }
}

pub(crate) async fn upload_grpc_chunks(
    g: &mut MapServiceClient<Channel>,
    key: &str,
    bytes: &[u8],
    chunk: usize,
) -> Result<pb::Map, tonic::Status> {
    let mut msgs = vec![packed_header("chunks")];
    msgs.extend(bytes.chunks(chunk).map(|c| pb::UploadMapRequest {
        msg: Some(pb::upload_map_request::Msg::Chunk(c.to_vec())),
    }));
    g.upload_map(authed(tokio_stream::iter(msgs), key))
        .await
        .map(|r| r.into_inner())
}

pub(crate) async fn upload_grpc_packed(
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
                labels: Default::default(),
                geo: None,
                device_frame: None,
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

/// A dense map (≈250k points: jittered copies of the scene) so that a registration job runs for
/// seconds in a debug build and can be interrupted while running.
pub(crate) fn dense_map(seed: u64, map_from_world: Sim3) -> PointCloud {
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

pub(crate) async fn wait_state(c: &reqwest::Client, s: &Server, key: &str, id: &str, want: &str) {
    poll_job(c, s, key, id, &format!("reached {want}"), |st| st == want).await;
}
