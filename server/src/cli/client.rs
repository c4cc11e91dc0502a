//! `colabsfm client …`: the REST API from the command line, so that uploading a COLMAP folder,
//! registering two maps, reading the graph or exporting a merged component needs no curl or
//! tar. Every command talks to `--server` (the `/v1` routes) with the key of `--key` or
//! `COLABSFM_API_KEY` (an environment variable keeps it out of the process list), prints the
//! server's JSON answer on stdout, and exits 2 when the server refuses the request (4xx, its
//! problem `detail` on stderr) and 1 when it cannot be reached or fails (5xx). A 429 is retried
//! after its `retry-after` within `--timeout-s`; uploads carry an idempotency key, so a retry
//! never stores a second copy.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use serde_json::Value;

use super::Failure;

#[derive(Debug, clap::Args)]
pub struct ClientArgs {
    /// The server's base URL.
    #[arg(
        long,
        env = "COLABSFM_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    pub server: String,
    /// API key (`colabsfm admin create-key`); prefer the environment variable.
    #[arg(long, env = "COLABSFM_API_KEY", hide_env_values = true)]
    pub key: String,
    /// Give up on a request (or on `--wait`) after this many seconds.
    #[arg(long, default_value_t = 300.0)]
    pub timeout_s: f64,
    #[command(subcommand)]
    pub command: ClientCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum ClientCommand {
    /// Upload a map: a COLMAP model folder (`cameras`, `images`, `points3D` as .bin or .txt)
    /// or a .ply file. Prints the stored `Map`.
    Upload {
        path: PathBuf,
        /// Map name [default: the folder's or file's name].
        #[arg(long)]
        name: Option<String>,
        /// Labels, `key=value,key2=value2`.
        #[arg(long)]
        labels: Option<String>,
        /// Do not merge it automatically with the tenant's other maps.
        #[arg(long)]
        no_merge: bool,
        /// Wait until its merge jobs have finished, then print the graph's view of the map.
        #[arg(long)]
        wait: bool,
        /// The device frame's up direction in the map's frame, `x,y,z` (e.g. `0,1,0` for an
        /// XR runtime's world frame).
        #[arg(long, allow_hyphen_values = true)]
        up: Option<String>,
        /// The map's units are metres (needs `--up`).
        #[arg(long, requires = "up")]
        metric: bool,
    },
    /// Register two stored maps (`target_from_source`); prints the `RegisterResponse`.
    Register {
        source_map_id: String,
        target_map_id: String,
        /// `se3` or `sim3` [default: the server's].
        #[arg(long)]
        mode: Option<String>,
        /// Registration method [default: the server's].
        #[arg(long)]
        method: Option<String>,
    },
    /// Print the tenant's merged-map graph (operators: `--tenant`, or every tenant).
    Graph {
        #[arg(long)]
        tenant: Option<String>,
    },
    /// Print the tenant's maps.
    Maps,
    /// Print the job queue, newest first: one page (`ListJobsResponse`; pass its
    /// `next_page_token` as `--page-token` for the next).
    Jobs {
        /// Only jobs in this state: queued, running, done or failed.
        #[arg(long)]
        state: Option<String>,
        /// Only jobs registering this map.
        #[arg(long)]
        map: Option<String>,
        /// Operators: a tenant id or name [default: every tenant].
        #[arg(long)]
        tenant: Option<String>,
        /// Jobs per page [default: the server's maximum].
        #[arg(long)]
        page_size: Option<u32>,
        #[arg(long)]
        page_token: Option<String>,
    },
    /// Wait for a job to finish and print it.
    Wait { job_id: String },
    /// Write a component of the graph to `--out`: `merged.ply` (every member in the component
    /// frame, a `map_index` per point), `transforms.json` (each member's `component_from_map`,
    /// a row-major 4×4 Sim(3)) and `maps/<name>/`, each member's COLMAP model in the
    /// component frame (geometry only: see its `README.txt`).
    Export {
        component_id: String,
        #[arg(long)]
        out: PathBuf,
        /// COLMAP text files instead of binary.
        #[arg(long)]
        text: bool,
    },
}

pub fn run(args: ClientArgs) -> Result<ExitCode, Failure> {
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0) {
        return Err(Failure::input("--timeout-s must be a positive number"));
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Failure::runtime(format!("cannot start the async runtime: {e}")))?;
    rt.block_on(async {
        let client = Client::new(&args)?;
        match &args.command {
            ClientCommand::Upload {
                path,
                name,
                labels,
                no_merge,
                wait,
                up,
                metric,
            } => {
                let frame = up.as_deref().map(|u| (u, *metric));
                let map = client
                    .upload(path, name.as_deref(), labels.as_deref(), !no_merge, frame)
                    .await?;
                if *wait {
                    for job in map["merge_job_ids"].as_array().into_iter().flatten() {
                        client.wait(job.as_str().unwrap_or_default()).await?;
                    }
                }
                print_json(&map);
            }
            ClientCommand::Register {
                source_map_id,
                target_map_id,
                mode,
                method,
            } => {
                let mut body = serde_json::json!({
                    "source_map_id": source_map_id,
                    "target_map_id": target_map_id,
                });
                if let Some(m) = mode {
                    body["mode"] = m.as_str().into();
                }
                if let Some(m) = method {
                    body["method"] = m.as_str().into();
                }
                let req = client.http.post(client.url("/register")).json(&body);
                print_json(&client.send_json(req).await?);
            }
            ClientCommand::Graph { tenant } => print_json(&client.graph(tenant.as_deref()).await?),
            ClientCommand::Maps => {
                let req = client.http.get(client.url("/maps"));
                print_json(&client.send_json(req).await?);
            }
            ClientCommand::Jobs {
                state,
                map,
                tenant,
                page_size,
                page_token,
            } => {
                let mut query: Vec<(&str, String)> = Vec::new();
                for (name, value) in [
                    ("state", state),
                    ("map_id", map),
                    ("tenant", tenant),
                    ("page_token", page_token),
                ] {
                    if let Some(v) = value {
                        query.push((name, v.clone()));
                    }
                }
                if let Some(n) = page_size {
                    query.push(("page_size", n.to_string()));
                }
                let req = client.http.get(client.url("/jobs")).query(&query);
                print_json(&client.send_json(req).await?);
            }
            ClientCommand::Wait { job_id } => print_json(&client.wait(job_id).await?),
            ClientCommand::Export {
                component_id,
                out,
                text,
            } => {
                let written = client.export(component_id, out, *text).await?;
                print_json(&written);
            }
        }
        Ok(ExitCode::SUCCESS)
    })
}

fn print_json(v: &Value) {
    println!(
        "{}",
        serde_json::to_string_pretty(v).unwrap_or_else(|_| v.to_string())
    );
}

struct Client {
    http: reqwest::Client,
    base: String,
    key: String,
    timeout: Duration,
}

impl Client {
    fn new(args: &ClientArgs) -> Result<Self, Failure> {
        let base = args.server.trim_end_matches('/').to_string();
        if !(base.starts_with("http://") || base.starts_with("https://")) {
            return Err(Failure::input(format!(
                "--server {base:?} is not an http:// or https:// URL"
            )));
        }
        if base.starts_with("https://") {
            return Err(Failure::input(
                "--server: this build speaks plain HTTP only; put a TLS-terminating proxy's \
                 address here as http://, or use gRPC with TLS",
            ));
        }
        let timeout = Duration::from_secs_f64(args.timeout_s);
        let http = reqwest::Client::builder()
            .timeout(timeout)
            .build()
            .map_err(|e| Failure::runtime(format!("cannot build the HTTP client: {e}")))?;
        Ok(Self {
            http,
            base,
            key: args.key.clone(),
            timeout,
        })
    }

    fn url(&self, path: &str) -> String {
        format!("{}/v1{path}", self.base)
    }

    /// Sends `req` with the key; the answer when it is a 2xx, else the refusal as a failure.
    /// A 429 (a full queue or a quota) is retried after its `retry-after` (1 s when absent)
    /// until `--timeout-s` has passed.
    async fn send(&self, req: reqwest::RequestBuilder) -> Result<reqwest::Response, Failure> {
        let deadline = Instant::now() + self.timeout;
        let req = req.bearer_auth(&self.key);
        let r = loop {
            let attempt = req
                .try_clone()
                .ok_or_else(|| Failure::runtime("a streamed request body cannot be retried"))?;
            let r = attempt
                .send()
                .await
                .map_err(|e| Failure::runtime(format!("{}: {e}", self.base)))?;
            if r.status() != reqwest::StatusCode::TOO_MANY_REQUESTS {
                break r;
            }
            let wait = r
                .headers()
                .get(reqwest::header::RETRY_AFTER)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.parse::<f64>().ok())
                .filter(|s| s.is_finite() && *s >= 0.0)
                .map_or(Duration::from_secs(1), Duration::from_secs_f64);
            if Instant::now() + wait >= deadline {
                break r;
            }
            tokio::time::sleep(wait).await;
        };
        let status = r.status();
        if status.is_success() {
            return Ok(r);
        }
        let text = r.text().await.unwrap_or_default();
        let detail = serde_json::from_str::<Value>(&text)
            .ok()
            .and_then(|p| p["detail"].as_str().map(str::to_string))
            .unwrap_or(text);
        let message = format!("server answered {status}: {detail}");
        Err(if status.is_client_error() {
            Failure::input(message)
        } else {
            Failure::runtime(message)
        })
    }

    async fn send_json(&self, req: reqwest::RequestBuilder) -> Result<Value, Failure> {
        self.send(req)
            .await?
            .json()
            .await
            .map_err(|e| Failure::runtime(format!("the server's answer is not JSON: {e}")))
    }

    async fn upload(
        &self,
        path: &Path,
        name: Option<&str>,
        labels: Option<&str>,
        merge: bool,
        frame: Option<(&str, bool)>,
    ) -> Result<Value, Failure> {
        let (format, body) = upload_body(path)?;
        let default_name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut query = vec![
            ("format", format.to_string()),
            ("name", name.map_or(default_name, str::to_string)),
            ("auto_merge", merge.to_string()),
        ];
        if let Some(l) = labels {
            query.push(("labels", l.to_string()));
        }
        if let Some((up, metric)) = frame {
            query.push(("up", up.to_string()));
            query.push(("metric", metric.to_string()));
        }
        // One idempotency key per command: a retried upload (after a 429 or a lost answer)
        // returns the first one's map instead of storing a copy.
        let idempotency = format!("client-{:032x}", rand::random::<u128>());
        let req = self
            .http
            .post(self.url("/maps"))
            .query(&query)
            .header("idempotency-key", idempotency)
            .body(body);
        self.send_json(req).await
    }

    async fn graph(&self, tenant: Option<&str>) -> Result<Value, Failure> {
        let mut req = self.http.get(self.url("/graph"));
        if let Some(t) = tenant {
            req = req.query(&[("tenant", t)]);
        }
        self.send_json(req).await
    }

    /// Polls job `id` until it is done or failed (every 100 ms, at most `--timeout-s`).
    async fn wait(&self, id: &str) -> Result<Value, Failure> {
        let deadline = Instant::now() + self.timeout;
        loop {
            let job = self
                .send_json(self.http.get(self.url(&format!("/jobs/{id}"))))
                .await?;
            match job["state"].as_str() {
                Some("done") => return Ok(job),
                Some("failed") => {
                    return Err(Failure::runtime(format!(
                        "job {id} failed: {}",
                        job["error"].as_str().unwrap_or("no reason given")
                    )))
                }
                _ if Instant::now() >= deadline => {
                    return Err(Failure::runtime(format!(
                        "job {id} has not finished after {:.0} s (--timeout-s)",
                        self.timeout.as_secs_f64()
                    )))
                }
                _ => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    }

    /// `merged.ply` and `transforms.json` of one component into `out` (created if missing;
    /// existing files of those names are replaced). Returns what was written.
    async fn export(&self, component: &str, out: &Path, text: bool) -> Result<Value, Failure> {
        let graphs = self.graph(None).await?;
        let nodes: Vec<&Value> = graphs["graphs"]
            .as_array()
            .into_iter()
            .flatten()
            .flat_map(|g| g["nodes"].as_array().into_iter().flatten())
            .filter(|n| n["component_id"].as_str() == Some(component))
            .collect();
        if nodes.is_empty() {
            return Err(Failure::input(format!(
                "no component {component:?} in the graph (`colabsfm client graph` lists them)"
            )));
        }
        let ply = self
            .send(
                self.http
                    .get(self.url(&format!("/graph/components/{component}/merged.ply"))),
            )
            .await?
            .bytes()
            .await
            .map_err(|e| Failure::runtime(format!("merged.ply: {e}")))?;
        let maps: Vec<Value> = nodes
            .iter()
            .map(|n| {
                serde_json::json!({
                    "map_id": n["map_id"],
                    "name": n["name"],
                    "component_from_map": n["component_from_map"],
                })
            })
            .collect();
        let transforms = serde_json::json!({
            "component_id": component,
            "frame": "component_from_map maps map coordinates into the component frame \
                      (the frame of its anchor map)",
            "maps": maps,
        });
        std::fs::create_dir_all(out)
            .map_err(|e| Failure::runtime(format!("{}: {e}", out.display())))?;
        let write = |name: &str, data: &[u8]| {
            let path = out.join(name);
            std::fs::write(&path, data)
                .map_err(|e| Failure::runtime(format!("{}: {e}", path.display())))
                .map(|()| path.display().to_string())
        };
        let ply_path = write("merged.ply", &ply)?;
        let json = serde_json::to_string_pretty(&transforms)
            .map_err(|e| Failure::runtime(format!("transforms.json: {e}")))?;
        let transforms_path = write("transforms.json", format!("{json}\n").as_bytes())?;
        let mut models = Vec::new();
        for n in &nodes {
            let (id, name) = (
                n["map_id"].as_str().unwrap_or_default(),
                n["name"].as_str().unwrap_or_default(),
            );
            let tar = self
                .send(
                    self.http
                        .get(self.url(&format!("/maps/{id}/colmap")))
                        .query(&[
                            ("frame", "component"),
                            ("format", if text { "txt" } else { "bin" }),
                        ]),
                )
                .await?
                .bytes()
                .await
                .map_err(|e| Failure::runtime(format!("COLMAP model of {id}: {e}")))?;
            let dir = out.join("maps").join(safe_name(name, id));
            unpack(&tar, &dir)?;
            models.push(dir.display().to_string());
        }
        Ok(serde_json::json!({
            "component_id": component,
            "maps": nodes.len(),
            "merged_ply": ply_path,
            "merged_ply_bytes": ply.len(),
            "transforms": transforms_path,
            "colmap_models": models,
        }))
    }
}

/// A folder name for a map: its name when that is a plain file name, else its id.
fn safe_name(name: &str, id: &str) -> String {
    let plain = !name.is_empty()
        && name != "."
        && name != ".."
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if plain { name } else { id }.to_string()
}

/// Unpacks the server's export archive (plain files only, no paths) into `dir`.
fn unpack(tar_bytes: &[u8], dir: &Path) -> Result<(), Failure> {
    std::fs::create_dir_all(dir)
        .map_err(|e| Failure::runtime(format!("{}: {e}", dir.display())))?;
    let bad = |e: std::io::Error| Failure::runtime(format!("the server's COLMAP archive: {e}"));
    let mut archive = tar::Archive::new(tar_bytes);
    for entry in archive.entries().map_err(bad)? {
        let mut entry = entry.map_err(bad)?;
        let path = entry.path().map_err(bad)?.into_owned();
        let Some(name) = path.file_name().filter(|_| path.components().count() == 1) else {
            return Err(Failure::runtime(format!(
                "the server's COLMAP archive names {path:?}, not a plain file"
            )));
        };
        let mut data = Vec::new();
        std::io::Read::read_to_end(&mut entry, &mut data).map_err(bad)?;
        let target = dir.join(name);
        std::fs::write(&target, data)
            .map_err(|e| Failure::runtime(format!("{}: {e}", target.display())))?;
    }
    Ok(())
}

/// The upload's `format` and body: a .ply file as it is, a COLMAP folder as a tar of its
/// three model files (binary when all three .bin exist, else text).
fn upload_body(path: &Path) -> Result<(&'static str, Vec<u8>), Failure> {
    let read =
        |p: &Path| std::fs::read(p).map_err(|e| Failure::input(format!("{}: {e}", p.display())));
    if path.is_dir() {
        use model::sfm::formats::colmap::{self, ModelEncoding};
        let names = match colmap::detect_model(path) {
            Ok(ModelEncoding::Binary) => [
                colmap::CAMERAS_BIN,
                colmap::IMAGES_BIN,
                colmap::POINTS3D_BIN,
            ],
            Ok(ModelEncoding::Text) => [
                colmap::CAMERAS_TXT,
                colmap::IMAGES_TXT,
                colmap::POINTS3D_TXT,
            ],
            Err(e) => {
                return Err(Failure::input(format!(
                    "{}: no COLMAP model here ({e})",
                    path.display()
                )))
            }
        };
        let files: Vec<(&str, Vec<u8>)> = names
            .iter()
            .map(|n| Ok((*n, read(&path.join(n))?)))
            .collect::<Result<_, Failure>>()?;
        let refs: Vec<(&str, &[u8])> = files.iter().map(|(n, d)| (*n, d.as_slice())).collect();
        let tar = colabsfm_server::ingest::tar_files(&refs)
            .map_err(|e| Failure::runtime(format!("cannot pack {}: {e}", path.display())))?;
        return Ok(("colmap", tar));
    }
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("ply"))
    {
        return Ok(("ply", read(path)?));
    }
    Err(Failure::input(format!(
        "{}: expected a COLMAP model folder or a .ply file",
        path.display()
    )))
}
