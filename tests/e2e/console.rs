//! The operator console in a real browser: Debian's headless Chromium, driven by
//! `tests/console/console.test.mjs` (playwright-core), against a real server. Needs `chromium`
//! and the script's `node_modules` (`bash scripts/setup-console-test.sh`; `scripts/test.sh`
//! runs it). Screenshots go to `target/console/`.

use std::path::PathBuf;
use std::process::Command;

use crate::harness::{
    graph, http, json, key, map, merge_jobs, ply, pose, upload_rest, wait_job, Server,
};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_shows_the_graph_a_component_in_3d_and_live_uploads() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let script = root.join("tests/console/console.test.mjs");
    let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    assert!(
        root.join("tests/console/node_modules/playwright-core")
            .is_dir()
            && PathBuf::from(&chromium).is_file(),
        "the console test needs {chromium} and tests/console/node_modules: run \
         `bash scripts/setup-console-test.sh` (scripts/test.sh does)"
    );

    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["jobs.workers=1"]);
    let c = http();
    // Two maps of one scene (merged: one edge) and one on its own.
    let a = json(upload_rest(&c, &s, &k, "name=a", ply(&map(1, pose(0)))).await).await;
    let b = json(upload_rest(&c, &s, &k, "name=b", ply(&map(2, pose(1)))).await).await;
    let jobs = merge_jobs(&b);
    for job in &jobs {
        assert_eq!(wait_job(&c, &s, &k, job).await["state"], "done");
    }
    let lone = model::dataset::synth::generate(&model::dataset::synth::SynthOptions::small(), 9)
        .to_cloud()
        .expect("cloud");
    let _ = json(upload_rest(&c, &s, &k, "name=lone&auto_merge=false", ply(&lone)).await).await;
    let g = graph(&c, &s, &k).await;
    let nodes = g["nodes"].as_array().map_or(0, Vec::len);
    let edges = g["edges"].as_array().map_or(0, Vec::len);
    assert_eq!((nodes, edges), (3, 1), "{g}");
    let component = a["id"].as_str().expect("id").to_string();
    assert_eq!(g["components"][0]["id"], component.as_str(), "{g}");

    let files = tempfile::tempdir().expect("tempdir");
    let live = files.path().join("live.ply");
    std::fs::write(&live, ply(&map(3, pose(2)))).expect("live.ply");
    let out = root.join("target/console");
    let run = Command::new("node")
        .arg(&script)
        .args(["--url", s.http("").trim_end_matches('/')])
        .args(["--key", &k])
        .args(["--nodes", &nodes.to_string(), "--edges", &edges.to_string()])
        .args(["--jobs", &jobs.len().to_string()])
        .args(["--component", &component])
        .arg("--live-ply")
        .arg(&live)
        .arg("--out")
        .arg(&out)
        .env("CHROMIUM", &chromium)
        .output()
        .expect("run node");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "console test failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains(r#""ok":true"#), "{stdout}");
    for shot in [
        "graph.png",
        "inspector.png",
        "jobs.png",
        "view3d.png",
        "maps.png",
        "docs.png",
    ] {
        assert!(out.join(shot).is_file(), "{shot}");
    }
}
