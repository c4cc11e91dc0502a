//! End-to-end tests of the `colabsfm` command line on generated scenes (no external data).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use model::registration::prepare::{normalise_pair, prepare, PrepareOptions};
use model::{Mode, Sim3};
use serde_json::Value;

fn colabsfm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_colabsfm"))
        .args(args)
        .env_remove("COLABSFM_LOG")
        .output()
        .expect("run colabsfm")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Generates one small synthetic scene cut into pairs of both modes; returns the pairs folder.
fn synth_pairs(dir: &Path) -> PathBuf {
    let out = dir.to_str().unwrap();
    let o = colabsfm(&[
        "dataset",
        "synth",
        "--out",
        out,
        "--count",
        "1",
        "--with-pairs",
        "--pairs-per-scene",
        "4",
        "--mode",
        "both",
        "--seed",
        "11",
    ]);
    assert!(o.status.success(), "dataset synth failed: {}", stderr(&o));
    dir.join("pairs")
}

fn sim3_from_json(v: &Value) -> Sim3 {
    let rows = |key: &str| -> Vec<Vec<f64>> {
        v[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            })
            .collect()
    };
    let r = rows("rotation");
    let t: Vec<f64> = v["translation"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Sim3::from_rows(
        v["scale"].as_f64().unwrap(),
        [
            [r[0][0], r[0][1], r[0][2]],
            [r[1][0], r[1][1], r[1][2]],
            [r[2][0], r[2][1], r[2][2]],
        ],
        [t[0], t[1], t[2]],
    )
}

#[test]
fn register_recovers_se3_and_sim3_on_generated_pairs() {
    let tmp = tempfile::tempdir().unwrap();
    let pairs = synth_pairs(tmp.path());
    let index: Vec<String> =
        serde_json::from_str(&std::fs::read_to_string(pairs.join("index.json")).unwrap()).unwrap();
    assert!(!index.is_empty(), "no pairs generated");
    let mut seen = [false, false];
    for name in &index {
        let dir = pairs.join(name);
        let gt_json: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("gt.json")).unwrap()).unwrap();
        let gt = sim3_from_json(&gt_json);
        let mode: Mode = gt_json["mode"].as_str().unwrap().parse().unwrap();
        let (src, tgt) = (dir.join("source"), dir.join("target"));
        let o = colabsfm(&[
            "register",
            src.to_str().unwrap(),
            tgt.to_str().unwrap(),
            "--mode",
            mode.as_str(),
            "--json",
        ]);
        assert!(o.status.success(), "register {name} failed: {}", stderr(&o));
        let est_json: Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
        for key in [
            "matrix",
            "correspondences",
            "inliers",
            "inlier_ratio",
            "source_points",
            "runtime_ms",
        ] {
            assert!(!est_json[key].is_null(), "missing {key}");
        }
        assert_eq!(est_json["mode"], mode.as_str());
        // "auto" is the bundled model's default_method: a hybrid result lists both candidates
        // and names the kept one as its method.
        if let Some(cands) = est_json["candidates"].as_array() {
            assert_eq!(cands.len(), 2, "{est_json}");
            let kept: Vec<&Value> = cands.iter().filter(|c| c["kept"] == true).collect();
            assert_eq!(kept.len(), 1, "{est_json}");
            assert_eq!(kept[0]["method"], est_json["method"], "{est_json}");
        }
        let est = sim3_from_json(&est_json);

        // Errors in the same units as the benchmark: at the source centroid, in normalised units.
        let popts = PrepareOptions::default();
        let ps = prepare(&model::sfm::formats::load_cloud(&src).unwrap(), &popts).unwrap();
        let pt = prepare(&model::sfm::formats::load_cloud(&tgt).unwrap(), &popts).unwrap();
        let (ns, nt) = normalise_pair(&ps, &pt, mode);
        let unit = 1.0 / nt.normalised_from_map.scale;
        let centroid = ns
            .normalised_from_map
            .inverse()
            .apply(&nalgebra::Point3::origin());
        let rot = model::eval::metrics::rotation_error_deg(&est, &gt);
        let trans = model::eval::metrics::translation_error(&est, &gt, &centroid, unit);
        assert!(rot < 1.0, "{name} ({mode}): rotation error {rot}°");
        assert!(trans < 0.01, "{name} ({mode}): translation error {trans}");
        if mode == Mode::Sim3 {
            assert!(
                (est.scale / gt.scale - 1.0).abs() < 0.01,
                "{name}: scale {} vs {}",
                est.scale,
                gt.scale
            );
        } else {
            assert_eq!(est.scale, 1.0);
        }
        seen[(mode == Mode::Sim3) as usize] = true;
    }
    assert!(
        seen[0] && seen[1],
        "expected pairs of both modes, got {seen:?}"
    );

    // The benchmark runs over the same folder and prints a table.
    let o = colabsfm(&["bench", "--pairs", pairs.to_str().unwrap()]);
    assert!(o.status.success(), "bench failed: {}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("RR %") && table.contains("all"),
        "unexpected table:\n{table}"
    );
}

/// `register --up-source --up-target [--metric]`: with ups that agree with the truth (the
/// source's +z and its image under the true rotation) the gravity-aligned registration finds
/// the pose and tilts the ups onto each other; a zero up exits 2 naming the flag.
#[test]
fn register_with_device_frames_is_gravity_aligned() {
    let tmp = tempfile::tempdir().unwrap();
    let pairs = synth_pairs(tmp.path());
    let index: Vec<String> =
        serde_json::from_str(&std::fs::read_to_string(pairs.join("index.json")).unwrap()).unwrap();
    let mut tried = 0;
    for name in &index {
        let dir = pairs.join(name);
        let gt_json: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("gt.json")).unwrap()).unwrap();
        if gt_json["mode"] != "se3" {
            continue;
        }
        let gt = sim3_from_json(&gt_json);
        let up_t = gt.rotation * nalgebra::Vector3::z();
        let (src, tgt) = (dir.join("source"), dir.join("target"));
        let up_target = format!("{},{},{}", up_t.x, up_t.y, up_t.z);
        let o = colabsfm(&[
            "register",
            src.to_str().unwrap(),
            tgt.to_str().unwrap(),
            "--mode",
            "se3",
            "--up-source",
            "0,0,1",
            "--up-target",
            &up_target,
            "--metric",
            "--json",
        ]);
        assert!(o.status.success(), "register {name}: {}", stderr(&o));
        let v: Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
        let est = sim3_from_json(&v);
        let rot = model::eval::metrics::rotation_error_deg(&est, &gt);
        assert!(rot < 1.0, "{name}: rotation error {rot}°");
        let stages: Vec<&str> = v["runtime_ms"]
            .as_object()
            .map(|m| m.keys().map(String::as_str).collect())
            .unwrap_or_default();
        assert!(stages.contains(&"level"), "gravity-aligned: {stages:?}");
        tried += 1;
        if tried == 2 {
            break;
        }
    }
    assert!(tried > 0, "no SE(3) pair generated");
    let o = colabsfm(&[
        "register",
        "a",
        "b",
        "--up-source",
        "0,0,0",
        "--up-target",
        "0,0,1",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--up-source"), "{}", stderr(&o));
}

#[test]
fn bad_input_exits_2_with_a_message() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope");
    let o = colabsfm(&[
        "register",
        missing.to_str().unwrap(),
        missing.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("nope"),
        "error should name the path: {}",
        stderr(&o)
    );

    // A truncated PLY.
    let ply = tmp.path().join("bad.ply");
    std::fs::write(
        &ply,
        "ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\n",
    )
    .unwrap();
    let o = colabsfm(&["register", ply.to_str().unwrap(), ply.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));

    // Unknown mode / method.
    let o = colabsfm(&["register", "a", "b", "--mode", "affine"]);
    assert_eq!(o.status.code(), Some(2));

    // Unknown synthetic layout: refused with the choices, nothing written.
    let out = tmp.path().join("synth");
    let o = colabsfm(&[
        "dataset",
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--small",
        "--layout",
        "tower",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("loop, street or landmark"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
}

#[test]
fn unrelated_sparse_clouds_exit_1() {
    let tmp = tempfile::tempdir().unwrap();
    let mut lines = String::new();
    let n = 40;
    lines.push_str(&format!(
        "ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    ));
    // Deterministic scattered points (no structure: no features, no transform).
    for i in 0..n {
        let f = i as f64;
        lines.push_str(&format!(
            "{} {} {}\n",
            (f * 12.9898).sin() * 43.0,
            (f * 78.233).sin() * 37.0,
            (f * 3.7).cos() * 41.0
        ));
    }
    let a = tmp.path().join("a.ply");
    std::fs::write(&a, &lines).unwrap();
    // fpfh finds no features on 40 scattered points, so no transform. (The network, and so
    // "auto" = hybrid, does register this cloud onto itself: the identity, correctly.)
    let o = colabsfm(&[
        "register",
        a.to_str().unwrap(),
        a.to_str().unwrap(),
        "--method",
        "fpfh",
        "--json",
    ]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "stdout {} stderr {}",
        String::from_utf8_lossy(&o.stdout),
        stderr(&o)
    );
    assert!(stderr(&o).contains("no transform"), "{}", stderr(&o));
}

/// `dataset fleet` of two generated places, three maps each, cut with `seed` into `out`.
fn synth_fleet(seed: &str, out: &Path) {
    synth_fleet_with(seed, out, &[]);
}

/// [`synth_fleet`] with more `dataset fleet` flags (e.g. `--xr`).
fn synth_fleet_with(seed: &str, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "dataset",
        "fleet",
        "--synth",
        "2",
        "--maps-per-place",
        "3",
        "--min-images",
        "12",
        "--max-images",
        "20",
        "--seed",
        seed,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = colabsfm(&args);
    assert!(o.status.success(), "dataset fleet failed: {}", stderr(&o));
}

/// `bench fleet --method fpfh --seeds 1` on `fleet` with `extra` flags; returns its stdout and
/// its `--json-out` document's first run.
fn bench_fleet_run(fleet: &Path, extra: &[&str]) -> (String, Value) {
    let tmp = tempfile::tempdir().unwrap();
    let scores = tmp.path().join("scores.json");
    let mut args = vec![
        "bench",
        "fleet",
        "--fleet",
        fleet.to_str().unwrap(),
        "--method",
        "fpfh",
        "--seeds",
        "1",
        "--json-out",
        scores.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = colabsfm(&args);
    assert!(o.status.success(), "bench fleet failed: {}", stderr(&o));
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&scores).unwrap()).unwrap();
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        doc["runs"][0].clone(),
    )
}

/// The same generated fleet in XR device frames (`--xr`: gravity-aligned, metric, hints 0.7°
/// off): merged with its hints, every registration is gravity-aligned and judged in the maps'
/// own frames, so right registrations are accepted, no place is merged with another and no
/// linked pair is at a wrong pose.
#[test]
fn an_xr_fleet_merges_with_its_hints() {
    let tmp = tempfile::tempdir().unwrap();
    let fleet = tmp.path().join("fleet");
    synth_fleet_with("5", &fleet, &["--xr"]);
    let (out, run) = bench_fleet_run(&fleet, &[]);
    assert!(out.contains("6 with device frames"), "{out}");
    let s = &run["score"];
    assert_eq!(s["false_merges"], 0, "{s}");
    assert_eq!(s["wrong_pose_pairs"], 0, "{s}");
    // Judged in the levelled frames with a map-frame pose (a wrong pose), the gate accepted one
    // registration and linked one of the three overlapping pairs.
    assert!(run["accepted"].as_u64().unwrap() >= 2, "{run}");
    assert!(s["right_pairs"].as_u64().unwrap() >= 2, "{s}");
}

/// `dataset fleet` cuts two generated places into device maps, and `bench fleet` merges them
/// in-process through the server's merge policy (shipped gate and graph rules): maps of
/// different places never share a component, every linked pair is at the right pose, and some
/// overlapping pairs are linked.
#[test]
fn a_generated_fleet_merges_without_false_or_wrong_links() {
    let tmp = tempfile::tempdir().unwrap();
    let fleet = tmp.path().join("fleet");
    synth_fleet("5", &fleet);
    let (_, run) = bench_fleet_run(&fleet, &[]);
    let s = &run["score"];
    assert_eq!(s["maps"], 6, "{s}");
    assert_eq!(s["places"], 2, "{s}");
    // Every new map is registered onto every stored one: 0 + 1 + ... + 5.
    assert_eq!(run["registrations"], 15, "{run}");
    assert_eq!(s["false_merges"], 0, "{s}");
    assert_eq!(s["wrong_pose_pairs"], 0, "{s}");
    assert!(s["right_pairs"].as_u64().unwrap() >= 1, "{s}");
    assert!(s["components"].as_u64().unwrap() < 6, "{s}");
}

/// `bench fleet --distractors`: a tenant that already holds maps of other places. They are
/// stored first without merging; every fleet map is then registered against them too, and
/// none of them may join a fleet map's component.
#[test]
fn a_fleet_merges_into_a_tenant_holding_other_places() {
    let tmp = tempfile::tempdir().unwrap();
    let (fleet, others) = (tmp.path().join("fleet"), tmp.path().join("others"));
    synth_fleet("5", &fleet);
    synth_fleet("9", &others);
    let (_, run) = bench_fleet_run(
        &fleet,
        &[
            "--distractors",
            others.to_str().unwrap(),
            "--distractor-count",
            "4",
        ],
    );
    assert_eq!(run["stored_first"], 4, "{run}");
    // Each of the six fleet maps against the four held first and the fleet maps before it.
    assert_eq!(run["registrations"], 4 + 5 + 6 + 7 + 8 + 9, "{run}");
    assert_eq!(run["joined_with_distractors"], 0, "{run}");
    let s = &run["score"];
    assert_eq!(s["maps"], 6, "{s}");
    assert_eq!(s["false_merges"], 0, "{s}");
    assert_eq!(s["wrong_pose_pairs"], 0, "{s}");
    assert!(s["right_pairs"].as_u64().unwrap() >= 1, "{s}");
    let o = colabsfm(&[
        "bench",
        "fleet",
        "--fleet",
        fleet.to_str().unwrap(),
        "--distractors",
        others.to_str().unwrap(),
        "--distractor-count",
        "1000",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--distractor-count"), "{}", stderr(&o));
}
