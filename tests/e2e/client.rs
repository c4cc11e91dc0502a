//! `colabsfm client`: the CLI over the REST API, against a real server — upload (PLY file and
//! COLMAP folder), wait for the merge, graph, register, export, and the refusals' exit codes.

use std::process::Command;

use crate::harness::{assert_close, key, map, ply, pose, sim3_of, Server};

/// Runs `colabsfm client --server … ARGS` with `key`; (exit code, stdout, stderr).
fn client(s: &Server, key: &str, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_colabsfm"))
        .arg("client")
        .arg("--server")
        .arg(s.http(""))
        .args(args)
        .env("COLABSFM_API_KEY", key)
        .output()
        .expect("run colabsfm client");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn ok_json(s: &Server, key: &str, args: &[&str]) -> serde_json::Value {
    let (code, out, err) = client(s, key, args);
    assert_eq!(code, 0, "client {args:?}: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("client {args:?} printed {out:?}: {e}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_client_uploads_merges_registers_and_exports() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["jobs.workers=1"]);
    let files = tempfile::tempdir().expect("tempdir");

    let a_ply = files.path().join("a.ply");
    std::fs::write(&a_ply, ply(&map(1, pose(0)))).expect("write a.ply");
    let a = ok_json(
        &s,
        &k,
        &[
            "upload",
            a_ply.to_str().unwrap_or_default(),
            "--labels",
            "site=hq",
        ],
    );
    assert_eq!(
        (a["name"].as_str(), a["format"].as_str()),
        (Some("a"), Some("ply")),
        "{a}"
    );
    assert_eq!(a["labels"]["site"], "hq");
    let b_ply = files.path().join("b.ply");
    std::fs::write(&b_ply, ply(&map(2, pose(1)))).expect("write b.ply");
    let b = ok_json(
        &s,
        &k,
        &[
            "upload",
            b_ply.to_str().unwrap_or_default(),
            "--name",
            "b",
            "--wait",
        ],
    );
    let (a_id, b_id) = (
        a["id"].as_str().unwrap_or_default(),
        b["id"].as_str().unwrap_or_default(),
    );

    // A COLMAP folder (binary model) goes up as a tar of its three files.
    let rec = model::dataset::synth::generate(&model::dataset::synth::SynthOptions::small(), 3);
    let model_dir = files.path().join("sparse0");
    model::sfm::formats::colmap::write_binary(&rec, &model_dir).expect("write COLMAP");
    let c = ok_json(
        &s,
        &k,
        &[
            "upload",
            model_dir.to_str().unwrap_or_default(),
            "--no-merge",
            "--up",
            "0,0,-2",
            "--metric",
        ],
    );
    assert_eq!(
        (c["name"].as_str(), c["format"].as_str()),
        (Some("sparse0"), Some("colmap")),
        "{c}"
    );
    assert_eq!(c["device_frame"]["up"]["z"], -1.0, "{c}");
    assert_eq!(c["device_frame"]["metric"], true, "{c}");
    let maps = ok_json(&s, &k, &["maps"]);
    assert_eq!(maps["maps"].as_array().map(Vec::len), Some(3), "{maps}");
    // b's merge job (onto a), done after --wait; none is queued.
    let jobs = ok_json(&s, &k, &["jobs", "--map", b_id, "--state", "done"]);
    assert_eq!(jobs["jobs"].as_array().map(Vec::len), Some(1), "{jobs}");
    assert_eq!(jobs["jobs"][0]["target_map_id"], a_id, "{jobs}");
    let queued = ok_json(&s, &k, &["jobs", "--state", "queued"]);
    assert_eq!(queued["jobs"].as_array().map(Vec::len), Some(0), "{queued}");

    // After --wait, b is merged with a: one component holding both, b at pose(1)⁻¹.
    let g = ok_json(&s, &k, &["graph"]);
    let graph = &g["graphs"][0];
    let b_node = graph["nodes"]
        .as_array()
        .and_then(|n| n.iter().find(|n| n["map_id"] == b_id))
        .expect("b in the graph");
    assert_eq!(b_node["component_id"], a_id, "{g}");
    assert_close(
        &sim3_of(&b_node["component_from_map"]),
        &pose(1).inverse(),
        "component_from_b",
    );

    let reg = ok_json(&s, &k, &["register", b_id, a_id, "--mode", "sim3"]);
    assert_close(
        &sim3_of(&reg["registration"]["target_from_source"]),
        &pose(1).inverse(),
        "a_from_b",
    );

    let out = files.path().join("export");
    let written = ok_json(
        &s,
        &k,
        &["export", a_id, "--out", out.to_str().unwrap_or_default()],
    );
    assert_eq!(written["maps"], 2, "{written}");
    let bytes = std::fs::read(out.join("merged.ply")).expect("merged.ply");
    let merged = model::sfm::formats::ply::read_ply_bytes(&bytes).expect("merged.ply parses");
    let sizes = a["num_points"].as_u64().unwrap_or(0) + b["num_points"].as_u64().unwrap_or(0);
    assert_eq!(merged.len() as u64, sizes);
    let header = String::from_utf8_lossy(&bytes[..bytes.len().min(2048)]).into_owned();
    assert!(
        header.contains(&format!("comment map_index 0 {a_id} a\n")),
        "{header}"
    );
    assert!(
        header.contains(&format!("comment map_index 1 {b_id} b\n")),
        "{header}"
    );
    assert!(header.contains("property uint map_index\n"), "{header}");
    let transforms: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("transforms.json")).expect("transforms"))
            .expect("transforms.json is JSON");
    let listed = transforms["maps"].as_array().expect("maps");
    assert_eq!(listed.len(), 2, "{transforms}");
    let b_entry = listed
        .iter()
        .find(|m| m["map_id"] == b_id)
        .expect("b listed");
    assert_close(
        &sim3_of(&b_entry["component_from_map"]),
        &pose(1).inverse(),
        "exported b",
    );
    // Each member's COLMAP model, in the component frame: the merged PLY's points, in order
    // (members oldest first), with the viewpoints as the images' centres.
    let a_len = a["num_points"].as_u64().unwrap_or(0) as usize;
    for (name, range) in [("a", 0..a_len), ("b", a_len..merged.len())] {
        let dir = out.join("maps").join(name);
        assert!(dir.join("README.txt").is_file() && dir.join("transform.json").is_file());
        let model = model::sfm::formats::load_cloud(&dir).expect("the COLMAP model reads");
        let want = &merged.points()[range.clone()];
        assert_eq!(model.len(), want.len(), "{name}");
        let worst = model
            .points()
            .iter()
            .zip(want)
            .map(|(p, q)| (p - q).norm())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "{name}: points differ by {worst}");
        let vp = model
            .viewpoints()
            .iter()
            .zip(&merged.viewpoints()[range])
            .map(|(p, q)| (p - q).norm())
            .fold(0.0, f64::max);
        assert!(vp < 1e-9, "{name}: viewpoints differ by {vp}");
    }
    let text_out = files.path().join("export-text");
    ok_json(
        &s,
        &k,
        &[
            "export",
            a_id,
            "--out",
            text_out.to_str().unwrap_or_default(),
            "--text",
        ],
    );
    assert!(text_out.join("maps/b/points3D.txt").is_file());
    let from_text = model::sfm::formats::load_cloud(&text_out.join("maps/b")).expect("text model");
    assert_eq!(from_text.len(), merged.len() - a_len);

    // Refusals: the server's problem detail on stderr, exit 2; an unreachable server, exit 1.
    let (code, _, err) = client(&s, "not-a-key", &["maps"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("401") && err.contains("API key"), "{err}");
    let (code, _, err) = client(
        &s,
        &k,
        &[
            "export",
            "m_nope",
            "--out",
            out.to_str().unwrap_or_default(),
        ],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("no component"), "{err}");
    let (code, _, err) = client(
        &s,
        &k,
        &["upload", files.path().to_str().unwrap_or_default()],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("no COLMAP model"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_colabsfm"))
        .args(["client", "--server", "http://127.0.0.1:9", "maps"])
        .env("COLABSFM_API_KEY", &k)
        .output()
        .expect("run");
    assert_eq!(
        out.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
