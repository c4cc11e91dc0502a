//! Parity of the Rust network path with PyTorch on two committed fixtures, both written by
//! `model/train/colabsfm_train/fixture.py`: `tests/fixtures/network/` from a RANDOM-WEIGHT
//! small-width export (its README: it checks the plumbing, not a model), and
//! `tests/fixtures/network-bundled/` from the bundled model (`model/weights/`, which the server
//! compiles in; its torch model rebuilt from those ONNX files by `from_onnx.py`). Both have 32
//! superpoints per cloud (every index input at its production width) and record the shipped
//! one-to-one coarse selection (`coarse_per_superpoint` 1) and, for comparison, the plain top-k.
//!
//! Every expected value is torch's (or numpy's on torch's outputs), never this crate's. The index
//! inputs are computed in Rust and compared with the fixture's; the three graphs run through ONNX
//! Runtime on them and every output must match torch within its own tolerance (`tolerances` in
//! fixture.json: a relative tolerance times the output's scale); the Rust coarse selection (with
//! and without the limit) and the correspondences (at the manifest's threshold, at a threshold
//! that keeps some of them, and without) must equal torch's. Without the ONNX Runtime library
//! the graph tests FAIL (run `scripts/fetch-onnxruntime.sh`), unless `COLABSFM_SKIP_ORT=1`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use model::geometry::spatial::KdIndex;
use model::registration::matching::{MatchError, Matcher};
use model::registration::method::{Method, ResolvedMethod};
use model::registration::network::{
    cloud_indices, fine_matches, library_path, select::gather_patches, select_coarse, CloudInput,
    Encoded, F32Tensor, IndexMatrix, Manifest, NetworkError, NetworkMatcher, NetworkModel,
    NetworkOptions, PointMatch, MAX_POINTS_PER_CLOUD, MIN_POINTS_PER_CLOUD,
};
use model::registration::prepare::Normalised;
use model::{PointCloud, Sim3};
use nalgebra::{Point3, Vector3};

/// The random-weight fixture: its graphs and manifest lie in the fixture folder.
fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/network")
}

/// The bundled model's fixture (`fixture.py` on the shipped checkpoint); the model is
/// `model/weights/`.
fn bundled_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/network-bundled")
}

fn weights_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights")
}

/// A tensor read from NPY v1/v2 (little-endian float32 or int64, C order).
#[derive(Debug)]
enum Npy {
    F32(Vec<usize>, Vec<f32>),
    I64(Vec<usize>, Vec<i64>),
}

fn read_npy(path: &Path) -> Npy {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{} is not NPY", path.display());
    let (len, start) = if bytes[6] == 1 {
        (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
    } else {
        (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        )
    };
    let header = std::str::from_utf8(&bytes[start..start + len]).expect("header");
    assert!(header.contains("'fortran_order': False"), "{header}");
    let shape_txt = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .expect("shape");
    let shape: Vec<usize> = shape_txt
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().expect("dim"))
        .collect();
    let body = &bytes[start + len..];
    if header.contains("'<f4'") {
        let v = body
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Npy::F32(shape, v)
    } else if header.contains("'<i8'") {
        let v = body
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect();
        Npy::I64(shape, v)
    } else {
        panic!("{}: unsupported dtype in {header}", path.display())
    }
}

struct Fixture {
    doc: serde_json::Value,
    /// Folder of fixture.json and its arrays.
    dir: PathBuf,
    /// Folder of the model's manifest and graphs.
    model_dir: PathBuf,
}

impl Fixture {
    fn load_from(dir: PathBuf, model_dir: PathBuf) -> Self {
        let text = std::fs::read_to_string(dir.join("fixture.json")).expect("fixture.json");
        Self {
            doc: serde_json::from_str(&text).expect("fixture.json parses"),
            dir,
            model_dir,
        }
    }

    /// The random-weight fixture.
    fn load() -> Self {
        Self::load_from(dir(), dir())
    }

    /// The bundled model's fixture.
    fn bundled() -> Self {
        Self::load_from(bundled_dir(), weights_dir())
    }

    /// The model's manifest path (`<model>.json`).
    fn manifest_path(&self) -> PathBuf {
        let name = self.doc["model"].as_str().expect("fixture names its model");
        self.model_dir.join(format!("{name}.json"))
    }

    fn file(&self, call: &str, side: &str, name: &str) -> PathBuf {
        let f = self.doc["calls"][call][side][name]
            .as_str()
            .unwrap_or_else(|| panic!("fixture has no {call}.{side}.{name}"));
        self.dir.join(f)
    }

    fn f32(&self, call: &str, side: &str, name: &str) -> F32Tensor {
        match read_npy(&self.file(call, side, name)) {
            Npy::F32(shape, data) => F32Tensor { shape, data },
            other => panic!("{call}.{name} is not float32: {other:?}"),
        }
    }

    fn i64_at(path: &Path) -> (Vec<usize>, Vec<i64>) {
        match read_npy(path) {
            Npy::I64(s, d) => (s, d),
            other => panic!("{} is not int64: {other:?}", path.display()),
        }
    }

    fn matrix(&self, call: &str, side: &str, name: &str) -> IndexMatrix {
        let (shape, data) = Self::i64_at(&self.file(call, side, name));
        let (rows, cols) = match shape[..] {
            [r, c] => (r, c),
            [r] => (r, 1),
            _ => panic!("{name}: shape {shape:?}"),
        };
        IndexMatrix { rows, cols, data }
    }

    fn rows3(&self, call: &str, name: &str) -> Vec<[f32; 3]> {
        let t = self.f32(call, "inputs", name);
        assert_eq!(t.shape[1], 3);
        t.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    fn cloud(&self, manifest: &Manifest, side: &str) -> CloudInput {
        let call = format!("encoder_{side}");
        CloudInput::new(
            &self.rows3(&call, "points"),
            &self.rows3(&call, "normals"),
            &manifest.preprocessing.sizes(),
        )
        .expect("cloud input")
    }

    /// The Rust test's bound on max |ort − torch| of one output (`call.name`), from the
    /// fixture's `tolerances`: its relative tolerance times the output's largest magnitude
    /// (`scale`), which is checked against the stored torch output.
    fn tolerance(&self, output: &str, want: &F32Tensor) -> f32 {
        let t = &self.doc["tolerances"][output];
        let (rel, scale, abs) = (
            t["relative"].as_f64().expect("relative tolerance"),
            t["scale"].as_f64().expect("scale"),
            t["absolute"].as_f64().expect("absolute tolerance"),
        );
        let max = want.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert_eq!(max, scale as f32, "{output}: scale is max |torch|");
        assert!(
            rel > 0.0 && rel <= 1e-4,
            "{output}: relative tolerance {rel}"
        );
        assert!(
            (abs - rel * scale).abs() <= 1e-12 * scale,
            "{output}: absolute = relative × scale"
        );
        abs as f32
    }

    /// The fixture's correspondences and their scores (`doc` is `fixture.json` or one of its
    /// blocks: `thresholded`, `unthresholded`, `plain_top_k.unthresholded`).
    fn result(&self, doc: &serde_json::Value) -> (Vec<i64>, Vec<f32>) {
        let corr = Self::i64_at(
            &self
                .dir
                .join(doc["correspondences"].as_str().expect("correspondences")),
        )
        .1;
        let scores = match read_npy(
            &self
                .dir
                .join(doc["correspondence_scores"].as_str().expect("scores")),
        ) {
            Npy::F32(_, d) => d,
            other => panic!("scores: {other:?}"),
        };
        assert_eq!(corr.len(), 2 * scores.len());
        (corr, scores)
    }

    /// torch's coarse selection stored under `doc` (`fixture.json` or `plain_top_k`).
    fn selection(&self, doc: &serde_json::Value) -> Vec<(usize, usize)> {
        let sel = |k: &str| {
            Self::i64_at(
                &self
                    .dir
                    .join(doc["selection"][k].as_str().expect("selection")),
            )
            .1
        };
        let (s, t) = (sel("coarse_src"), sel("coarse_tgt"));
        assert_eq!(s.len(), t.len());
        s.iter()
            .zip(&t)
            .map(|(&a, &b)| (a as usize, b as usize))
            .collect()
    }

    fn coarse_matches(&self) -> usize {
        self.doc["coarse_matches"].as_u64().expect("coarse_matches") as usize
    }

    /// The limit per superpoint of the fixture's selection (null: none, plain top-k); the
    /// fixture must record it.
    fn coarse_per_superpoint(&self) -> Option<usize> {
        let v = self
            .doc
            .get("coarse_per_superpoint")
            .expect("fixture records coarse_per_superpoint");
        v.as_u64().map(|v| v as usize)
    }
}

fn manifest(fx: &Fixture) -> Manifest {
    Manifest::load(&fx.manifest_path()).expect("manifest loads and checks")
}

/// `got` equals `want` except where two entries of a row are at exactly the same distance
/// (`dist(row, value)`, squared, f64; also at the k-th place, where a tie decides which point
/// is in): the fixture's KD-tree orders such ties arbitrarily, the
/// contract (and Rust) by the lower index. Returns the number of tie-swapped entries.
fn same_up_to_ties(
    name: &str,
    got: &IndexMatrix,
    want: &IndexMatrix,
    dist: impl Fn(usize, i64) -> f64,
) -> usize {
    assert_eq!((got.rows, got.cols), (want.rows, want.cols), "{name} shape");
    let mut swapped = 0;
    for r in 0..got.rows {
        let (g, w) = (got.row(r), want.row(r));
        for (c, (a, b)) in g.iter().zip(w).enumerate() {
            if a != b {
                assert_eq!(
                    dist(r, *a),
                    dist(r, *b),
                    "{name}[{r}, {c}]: {a} vs {b} are not a tie"
                );
                swapped += 1;
            }
        }
        // Lower index first among equal distances (the contract's rule), in Rust's result.
        for c in 1..g.len() {
            if dist(r, g[c - 1]) == dist(r, g[c]) && name != "patches" {
                assert!(
                    g[c - 1] < g[c],
                    "{name}[{r}]: tie not ordered by index: {g:?}"
                );
            }
        }
    }
    swapped
}

#[test]
fn rust_indices_equal_the_fixture() {
    indices_equal(Fixture::load());
}

#[test]
fn rust_indices_equal_the_bundled_fixture() {
    indices_equal(Fixture::bundled());
}

fn indices_equal(fx: Fixture) {
    let m = manifest(&fx);
    let d2 = |a: [f32; 3], b: [f32; 3]| -> f64 {
        (0..3)
            .map(|k| (f64::from(a[k]) - f64::from(b[k])).powi(2))
            .sum()
    };
    for side in ["src", "tgt"] {
        let call = format!("encoder_{side}");
        let pts = fx.rows3(&call, "points");
        let idx = cloud_indices(&pts, &m.preprocessing.sizes()).expect("indices");
        // Production widths: the fixture is large enough that no index input is clipped.
        for (name, got, want) in [
            ("knn", idx.knn.cols, m.preprocessing.point_neighbours),
            (
                "superpoint_knn",
                idx.superpoint_knn.cols,
                m.preprocessing.superpoint_neighbours,
            ),
            ("patches", idx.patches.cols, m.preprocessing.patch_points),
            (
                "upsample",
                idx.upsample.cols,
                m.preprocessing.upsample_neighbours,
            ),
        ] {
            assert_eq!(got, want, "{side} {name}: columns");
        }
        assert_eq!(
            idx.superpoints,
            fx.matrix(&call, "inputs", "superpoints").data,
            "{side} superpoints"
        );
        let sp: Vec<usize> = idx.superpoints.iter().map(|&i| i as usize).collect();
        let pt = |i: i64| pts[i as usize];
        let mut swapped = 0;
        swapped += same_up_to_ties(
            "knn",
            &idx.knn,
            &fx.matrix(&call, "inputs", "knn"),
            |r, v| d2(pts[r], pt(v)),
        );
        swapped += same_up_to_ties(
            "superpoint_knn",
            &idx.superpoint_knn,
            &fx.matrix(&call, "inputs", "superpoint_knn"),
            |r, v| d2(pts[sp[r]], pts[sp[v as usize]]),
        );
        let patches = fx.matrix(&call, "inputs", "patches");
        swapped += same_up_to_ties("patches", &idx.patches, &patches, |r, v| {
            d2(pts[sp[r]], pt(v))
        });
        for r in 0..patches.rows {
            assert_eq!(
                idx.patches.row(r)[0],
                idx.superpoints[r],
                "{side} patch {r} starts with its superpoint"
            );
        }
        let up = fx.matrix("coarse", "inputs", &format!("{side}_upsample"));
        swapped += same_up_to_ties("upsample", &idx.upsample, &up, |r, v| {
            d2(pts[r], pts[sp[v as usize]])
        });
        eprintln!("{side}: {swapped} index entries differ from the fixture only by tie order");
    }
}

#[test]
fn rust_selection_and_matches_equal_the_fixture() {
    selection_equal(Fixture::load());
}

#[test]
fn rust_selection_and_matches_equal_the_bundled_fixture() {
    selection_equal(Fixture::bundled());
}

fn selection_equal(fx: Fixture) {
    let m = manifest(&fx);
    // The fixture records and exercises the shipped selection rule.
    assert_eq!(
        fx.coarse_per_superpoint(),
        m.preprocessing.coarse_per_superpoint,
        "the fixture's selection follows the manifest's coarse_per_superpoint"
    );
    assert_eq!(
        fx.coarse_per_superpoint(),
        Some(1),
        "one-to-one, as shipped"
    );
    let scores = fx.f32("coarse", "outputs", "coarse_scores");
    let pick = |limit| {
        select_coarse(
            &scores.data,
            scores.shape[0],
            scores.shape[1],
            fx.coarse_matches(),
            limit,
        )
        .expect("select")
    };
    // Both selections are torch's (numpy's on torch's scores), never Rust's.
    let want = fx.selection(&fx.doc);
    assert_eq!(want.len(), fx.coarse_matches());
    assert_eq!(
        pick(fx.coarse_per_superpoint()),
        want,
        "selection with the limit"
    );
    let plain = &fx.doc["plain_top_k"];
    assert!(plain["coarse_per_superpoint"].is_null());
    let want_plain = fx.selection(plain);
    assert_eq!(pick(None), want_plain, "plain top-k selection");
    assert_ne!(
        want, want_plain,
        "the limit changes this fixture's selection"
    );
    let (si, ti): (Vec<usize>, Vec<usize>) = want.into_iter().unzip();
    let sp = gather_patches(&fx.matrix("encoder_src", "inputs", "patches"), &si).expect("patches");
    let tp = gather_patches(&fx.matrix("encoder_tgt", "inputs", "patches"), &ti).expect("patches");
    assert_eq!(sp, fx.matrix("fine", "inputs", "src_patches"));
    assert_eq!(tp, fx.matrix("fine", "inputs", "tgt_patches"));
    let la = fx.f32("fine", "outputs", "log_assignment");
    let extract = |block: &serde_json::Value, threshold: f32, what: &str| -> usize {
        let stored = block["match_probability"]
            .as_f64()
            .expect("match_probability") as f32;
        assert_eq!(stored, threshold, "{what}: threshold");
        let found = fine_matches(&la.data, &sp, &tp, threshold).expect("matches");
        same_matches(&found, &fx.result(block), what);
        found.len()
    };
    // At the manifest's threshold (what `match_pair` returns), at a threshold that keeps some
    // and drops some, and without threshold.
    extract(
        &fx.doc,
        m.preprocessing.match_probability,
        "correspondences",
    );
    let thr = &fx.doc["thresholded"];
    let t = thr["match_probability"].as_f64().expect("threshold") as f32;
    let n_thr = extract(thr, t, "thresholded correspondences");
    let n_all = extract(
        &fx.doc["unthresholded"],
        0.0,
        "unthresholded correspondences",
    );
    assert!(
        0 < n_thr && n_thr < n_all,
        "the threshold {t} keeps {n_thr} of {n_all}: not exercised"
    );
}

/// `found` are the fixture's correspondences (`want`: flat (source, target) pairs and their
/// probabilities), in order.
fn same_matches(found: &[PointMatch], want: &(Vec<i64>, Vec<f32>), what: &str) {
    let got: Vec<i64> = found
        .iter()
        .flat_map(|m| [m.source as i64, m.target as i64])
        .collect();
    assert_eq!(got, want.0, "{what}");
    for (m, s) in found.iter().zip(&want.1) {
        assert!(
            (m.probability - s).abs() <= 1e-6,
            "{what}: score {} vs {s}",
            m.probability
        );
    }
}

/// A fixture cloud as a prepared, normalised cloud (identity normalisation: the fixture's points
/// are already in the normalised frame).
fn normalised(fx: &Fixture, side: &str) -> Normalised {
    let call = format!("encoder_{side}");
    let to64 =
        |v: Vec<[f32; 3]>| -> Vec<[f64; 3]> { v.into_iter().map(|p| p.map(f64::from)).collect() };
    let points: Vec<Point3<f64>> = to64(fx.rows3(&call, "points"))
        .into_iter()
        .map(Point3::from)
        .collect();
    let normals: Vec<Vector3<f64>> = to64(fx.rows3(&call, "normals"))
        .into_iter()
        .map(Vector3::from)
        .collect();
    let cloud = PointCloud::without_viewpoints(points)
        .and_then(|c| c.with_normals(normals))
        .expect("fixture cloud");
    let index = KdIndex::new(cloud.points());
    Normalised {
        cloud,
        normalised_from_map: Sim3::identity(),
        index,
    }
}

fn max_diff(name: &str, got: &F32Tensor, want: &F32Tensor) -> f32 {
    assert_eq!(got.shape, want.shape, "{name} shape");
    got.data
        .iter()
        .zip(&want.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

#[test]
fn onnx_graphs_match_torch() {
    graphs_match(Fixture::load());
}

/// The bundled model (`model/weights/`, what the server compiles in) on its own fixture.
#[test]
fn bundled_model_matches_torch() {
    graphs_match(Fixture::bundled());
}

/// Whether the ONNX Runtime library is there; panics when it is not, unless
/// `COLABSFM_SKIP_ORT=1` (then the caller skips, saying so).
fn runtime_present() -> bool {
    let why = match library_path() {
        Ok(_) => return true,
        Err(why) => why,
    };
    if std::env::var("COLABSFM_SKIP_ORT").as_deref() == Ok("1") {
        eprintln!("SKIPPED: {why} (COLABSFM_SKIP_ORT=1)");
        return false;
    }
    panic!("{why}; set COLABSFM_SKIP_ORT=1 to skip this test");
}

/// `network.points_per_cloud` overrides the manifest's subsample size: the network then sees
/// that many of the prepared points (a new encoder-cache entry, correspondences still indexing
/// the prepared cloud), and sizes outside the accepted range are refused by name.
#[test]
fn points_per_cloud_option_sets_the_network_input_size() {
    if !runtime_present() {
        return;
    }
    let fx = Fixture::load();
    let model = NetworkModel::load(&fx.manifest_path(), 1).expect("model loads");
    let mut matcher = NetworkMatcher::from_model(model);
    let (s, t) = (normalised(&fx, "src"), normalised(&fx, "tgt"));
    let n = s.cloud.len().min(t.cloud.len());
    assert!(n > 100, "fixture clouds have {n} points");
    let full = matcher.encode_cloud(&s).expect("encodes");
    assert_eq!(
        full.keep.len(),
        s.cloud
            .len()
            .min(matcher.manifest().preprocessing.points_per_cloud)
    );
    let opts = |k: usize| NetworkOptions {
        points_per_cloud: Some(k),
        match_probability: Some(0.0),
        ..Default::default()
    };
    matcher
        .configure(&opts(100))
        .expect("100 points are accepted");
    let fewer = matcher.encode_cloud(&s).expect("encodes");
    assert_eq!(fewer.keep.len(), 100);
    assert_eq!(fewer.input.points.shape, vec![100, 3]);
    assert!(fewer.keep.iter().all(|&i| i < s.cloud.len()));
    assert_eq!(
        matcher.cache_stats(),
        (0, 2),
        "another size is another cache entry"
    );
    let corrs = matcher.correspondences(&s, &t).expect("the matcher runs");
    assert!(!corrs.is_empty());
    let (sk, tk) = (
        &fewer.keep,
        matcher.encode_cloud(&t).expect("encodes").keep.clone(),
    );
    for c in &corrs {
        assert!(sk.contains(&c.source) && tk.contains(&c.target), "{c:?}");
    }
    for bad in [0, MIN_POINTS_PER_CLOUD - 1, MAX_POINTS_PER_CLOUD + 1] {
        let err = matcher
            .configure(&opts(bad))
            .expect_err("refused")
            .to_string();
        assert!(err.contains("network.points_per_cloud"), "{err}");
    }
}

/// `coarse_per_superpoint` (the manifests' 1, or a request's override) reaches the coarse
/// selection of the whole Rust path: through the `Matcher`, the manifest's limit and an
/// override of 1 give torch's correspondences on torch's one-to-one selection
/// (`unthresholded`), an override of `coarse_matches` (no limit) gives torch's correspondences
/// on its plain top-k (`plain_top_k`), and 0 is refused by name. Every expected value is
/// torch's, stored in the fixture.
#[test]
fn coarse_per_superpoint_limits_the_selection() {
    limits_the_selection(Fixture::load());
}

#[test]
fn coarse_per_superpoint_limits_the_bundled_selection() {
    limits_the_selection(Fixture::bundled());
}

fn limits_the_selection(fx: Fixture) {
    if !runtime_present() {
        return;
    }
    let model = NetworkModel::load(&fx.manifest_path(), 1).expect("model loads");
    assert_eq!(
        model.manifest.preprocessing.coarse_per_superpoint,
        Some(1),
        "the model selects one-to-one"
    );
    let k = fx.coarse_matches();
    let pairs = |block: &serde_json::Value| -> Vec<(usize, usize)> {
        fx.result(block)
            .0
            .chunks_exact(2)
            .map(|c| (c[0] as usize, c[1] as usize))
            .collect()
    };
    let one = pairs(&fx.doc["unthresholded"]);
    let plain = pairs(&fx.doc["plain_top_k"]["unthresholded"]);
    assert!(!one.is_empty() && !plain.is_empty());
    assert_ne!(one, plain, "torch's correspondences depend on the limit");
    // torch's selections: one-to-one, and a plain top-k that reuses a superpoint.
    let distinct = |v: &[usize]| v.iter().collect::<std::collections::HashSet<_>>().len();
    let (si, ti): (Vec<usize>, Vec<usize>) = fx.selection(&fx.doc).into_iter().unzip();
    assert_eq!((distinct(&si), distinct(&ti)), (k, k), "one-to-one");
    let (pi, pt): (Vec<usize>, Vec<usize>) =
        fx.selection(&fx.doc["plain_top_k"]).into_iter().unzip();
    assert!(
        distinct(&pi) < k || distinct(&pt) < k,
        "the fixture's plain top-{k} reuses a superpoint, so the limit changes it"
    );
    let mut matcher = NetworkMatcher::from_model(model);
    let (s, t) = (normalised(&fx, "src"), normalised(&fx, "tgt"));
    let mut run = |limit: Option<usize>| -> Vec<(usize, usize)> {
        matcher
            .configure(&NetworkOptions {
                coarse_matches: Some(k),
                coarse_per_superpoint: limit,
                match_probability: Some(0.0),
                ..Default::default()
            })
            .expect("accepted");
        let c = matcher.correspondences(&s, &t).expect("the matcher runs");
        c.iter().map(|c| (c.source, c.target)).collect()
    };
    assert_eq!(run(None), one, "the manifest's limit applies");
    assert_eq!(run(Some(1)), one);
    assert_eq!(run(Some(k)), plain, "a limit of k is no limit");
    let err = matcher
        .configure(&NetworkOptions {
            coarse_per_superpoint: Some(0),
            ..Default::default()
        })
        .expect_err("refused")
        .to_string();
    assert!(err.contains("network.coarse_per_superpoint"), "{err}");
}

fn graphs_match(fx: Fixture) {
    if !runtime_present() {
        return;
    }
    let mut model = NetworkModel::load(&fx.manifest_path(), 1).expect("model loads");
    let src = fx.cloud(&model.manifest, "src");
    let tgt = fx.cloud(&model.manifest, "tgt");
    // Per output: (max |ort − torch|, the fixture's tolerance, the output's scale).
    let mut worst: BTreeMap<String, (f32, f32, f32)> = BTreeMap::new();
    let mut compare = |key: String, got: &F32Tensor, want: F32Tensor| {
        let d = max_diff(&key, got, &want);
        let tol = fx.tolerance(&key, &want);
        let scale = want.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        worst.insert(key, (d, tol, scale));
    };
    let mut encoded: Vec<Encoded> = Vec::new();
    for (side, cloud) in [("src", &src), ("tgt", &tgt)] {
        let call = format!("encoder_{side}");
        let e = model.encode(cloud).expect("encoder runs");
        for (name, t) in [
            ("point_features", &e.point_features),
            ("superpoint_features", &e.superpoint_features),
        ] {
            compare(format!("{call}.{name}"), t, fx.f32(&call, "outputs", name));
        }
        encoded.push(e);
    }
    let coarse = model
        .coarse(&src, &encoded[0], &tgt, &encoded[1])
        .expect("coarse runs");
    for (name, t) in [
        ("coarse_scores", &coarse.scores),
        ("src_fine_features", &coarse.src_fine_features),
        ("tgt_fine_features", &coarse.tgt_fine_features),
    ] {
        compare(
            format!("coarse.{name}"),
            t,
            fx.f32("coarse", "outputs", name),
        );
    }
    // The fine graph on the fixture's selection (a selection flip from a 1e-6 score difference
    // must not turn a parity check into a different computation).
    let la = model
        .fine(
            &fx.f32("fine", "inputs", "src_fine_features"),
            &fx.f32("fine", "inputs", "tgt_fine_features"),
            &fx.matrix("fine", "inputs", "src_patches"),
            &fx.matrix("fine", "inputs", "tgt_patches"),
        )
        .expect("fine runs");
    compare(
        "fine.log_assignment".into(),
        &la,
        fx.f32("fine", "outputs", "log_assignment"),
    );
    eprintln!("max |ort − torch| per output (tolerance, relative to the output's scale): ");
    for (name, (d, tol, scale)) in &worst {
        eprintln!(
            "  {name}: {d:.2e} (tolerance {tol:.2e}; {:.1e} of the scale {scale:.2e})",
            d / scale
        );
    }
    let listed: Vec<&String> = fx.doc["tolerances"]
        .as_object()
        .expect("tolerances")
        .keys()
        .collect();
    assert_eq!(
        listed,
        worst.keys().collect::<Vec<_>>(),
        "a tolerance for every output"
    );
    for (name, (d, tol, _)) in &worst {
        assert!(
            d.is_finite() && d <= tol,
            "{name}: max |ort − torch| = {d:e} > {tol:e}"
        );
    }
    // The whole Rust path (indices, graphs, selection with the manifest's limit, extraction)
    // gives torch's matches, also through the `Matcher` interface: at the manifest's threshold,
    // at the fixture's `thresholded` one and without threshold.
    assert_eq!(
        model.manifest.preprocessing.coarse_per_superpoint,
        fx.coarse_per_superpoint(),
        "the fixture's selection rule is the manifest's"
    );
    model.manifest.preprocessing.coarse_matches = fx.coarse_matches();
    let found = model.match_pair(&src, &tgt).expect("pair matches");
    same_matches(&found, &fx.result(&fx.doc), "match_pair correspondences");
    let thr = &fx.doc["thresholded"];
    model.manifest.preprocessing.match_probability =
        thr["match_probability"].as_f64().expect("threshold") as f32;
    let found = model.match_pair(&src, &tgt).expect("pair matches");
    assert!(
        !found.is_empty(),
        "matches above the `thresholded` threshold"
    );
    same_matches(
        &found,
        &fx.result(thr),
        "thresholded match_pair correspondences",
    );
    model.manifest.preprocessing.match_probability = 0.0;
    let all = &fx.doc["unthresholded"];
    let corr = fx.result(all).0;
    let found = model.match_pair(&src, &tgt).expect("pair matches");
    assert!(
        found.len() > fx.result(thr).1.len(),
        "the threshold drops some matches"
    );
    same_matches(
        &found,
        &fx.result(all),
        "unthresholded match_pair correspondences",
    );
    let mut matcher = NetworkMatcher::from_model(model);
    let (s, t) = (normalised(&fx, "src"), normalised(&fx, "tgt"));
    let via_trait = matcher.correspondences(&s, &t).expect("the matcher runs");
    assert_eq!(
        matcher.kind(),
        model::registration::method::MatcherKind::Network
    );
    let got: Vec<i64> = via_trait
        .iter()
        .flat_map(|m| [m.source as i64, m.target as i64])
        .collect();
    assert_eq!(got, corr, "Matcher correspondences");
    // Both clouds were encoded once; the same pair again is served from the encoder cache,
    // with the same correspondences, and only the coarse-to-fine stage runs.
    assert_eq!(matcher.cache_stats(), (0, 2));
    let stages: Vec<&str> = matcher.take_timings().iter().map(|t| t.0).collect();
    assert!(
        stages.contains(&"encoder") && stages.contains(&"coarse_fine"),
        "{stages:?}"
    );
    let again = matcher.correspondences(&s, &t).expect("the matcher runs");
    assert_eq!(matcher.cache_stats(), (2, 2));
    assert_eq!(
        again, via_trait,
        "cached encodings give the same correspondences"
    );
    let stages: Vec<&str> = matcher.take_timings().iter().map(|t| t.0).collect();
    assert_eq!(stages, vec!["coarse_fine"]);
    // A matcher without cache computes the same thing.
    let mut unthresholded = NetworkModel::load(&fx.manifest_path(), 1).expect("model loads");
    unthresholded.manifest.preprocessing.match_probability = 0.0;
    unthresholded.manifest.preprocessing.coarse_matches = fx.coarse_matches();
    let mut uncached = NetworkMatcher::from_model(unthresholded).with_cache_capacity(0);
    assert_eq!(
        uncached.correspondences(&s, &t).expect("the matcher runs"),
        via_trait
    );
    assert_eq!(
        uncached.correspondences(&s, &t).expect("the matcher runs"),
        via_trait
    );
    assert_eq!(uncached.cache_stats(), (0, 4));
    // The registrar routes "network" to it, and "auto" too when the manifest says so.
    let registrar = model::registration::pipeline::Registrar::with_network(uncached);
    assert_eq!(
        registrar.resolve(Method::Network).expect("network"),
        ResolvedMethod::Network
    );
    assert_eq!(
        registrar.resolve(Method::Hybrid).expect("hybrid"),
        ResolvedMethod::Hybrid
    );
    assert_eq!(
        registrar.resolve(Method::Auto).expect("auto"),
        registrar
            .network()
            .expect("loaded")
            .manifest()
            .default_method
    );
    assert_eq!(
        registrar.available(),
        vec![
            ResolvedMethod::Fpfh,
            ResolvedMethod::Network,
            ResolvedMethod::Hybrid
        ]
    );
    for default in [
        ResolvedMethod::Fpfh,
        ResolvedMethod::Network,
        ResolvedMethod::Hybrid,
    ] {
        let mut preferred = NetworkModel::load(&fx.manifest_path(), 1).expect("model loads");
        preferred.manifest.default_method = default;
        let registrar = model::registration::pipeline::Registrar::with_network(
            NetworkMatcher::from_model(preferred),
        );
        assert_eq!(registrar.resolve(Method::Auto).expect("auto"), default);
    }
    // A cloud without normals is an input error, not a panic.
    let bare = Normalised {
        cloud: PointCloud::without_viewpoints(s.cloud.points().to_vec()).expect("cloud"),
        normalised_from_map: Sim3::identity(),
        index: KdIndex::new(s.cloud.points()),
    };
    let err = matcher.correspondences(&bare, &t).expect_err("no normals");
    assert!(
        matches!(err, MatchError::Network(NetworkError::Input(_))),
        "{err}"
    );
}

#[test]
fn manifest_mismatch_is_refused_naming_the_field() {
    let text = std::fs::read_to_string(dir().join("parity-tiny-random.json")).expect("manifest");
    let tmp = tempfile::tempdir().expect("tmp");
    for (from, to, field) in [
        (
            "\"manifest_version\": 1",
            "\"manifest_version\": 2",
            "manifest_version",
        ),
        (
            "\"name\": \"superpoint_knn\"",
            "\"name\": \"sp_knn\"",
            "graphs.encoder.inputs[4].name",
        ),
        (
            "\"name\": \"log_assignment\",\n          \"dtype\": \"float32\"",
            "\"name\": \"log_assignment\",\n          \"dtype\": \"float16\"",
            "graphs.fine.outputs[0].dtype",
        ),
        (
            "\"coarse_per_superpoint\": 1,",
            "\"coarse_per_superpoint\": 0,",
            "preprocessing.coarse_per_superpoint",
        ),
    ] {
        assert!(text.contains(from), "fixture manifest lacks {from:?}");
        let p = tmp.path().join("m.json");
        std::fs::write(&p, text.replacen(from, to, 1)).expect("write");
        let err = Manifest::load(&p)
            .expect_err("mismatch refused")
            .to_string();
        assert!(err.contains(field), "{err} should name {field}");
    }
    // A graph file that does not hash to the manifest's sha256 is refused.
    let m = manifest(&Fixture::load());
    let mut bad = m.clone();
    bad.graphs.fine.sha256 = "00".repeat(32);
    let err = bad
        .read_graph("fine")
        .expect_err("bad sha refused")
        .to_string();
    assert!(err.contains("graphs.fine.sha256"), "{err}");
}

/// Timing at the smoke run's cloud size (2048 points per cloud) with the fixture's small-width
/// random model: the index computation is representative, the graphs are cheaper than the
/// full-width network's. `cargo test -p colabsfm-model --test network_parity -- --ignored
/// --nocapture`.
#[test]
#[ignore = "timing, not a check; run: cargo test -p colabsfm-model --test network_parity timing_2048_points -- --ignored --nocapture"]
fn timing_2048_points() {
    let n = 2048;
    // Points on a wavy sheet, deterministic; normals +z (only the cost is measured).
    let cloud = |phase: f32| -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let side = (n as f32).sqrt() as usize + 1;
        let pts: Vec<[f32; 3]> = (0..n)
            .map(|i| {
                let (u, v) = (
                    (i % side) as f32 / side as f32,
                    (i / side) as f32 / side as f32,
                );
                [3.0 * u - 1.5, 3.0 * v - 1.5, 0.2 * (6.0 * u + phase).sin()]
            })
            .collect();
        (pts, vec![[0.0, 0.0, 1.0]; n])
    };
    let mut model = NetworkModel::load(&dir().join("parity-tiny-random.json"), 2).expect("model");
    let sizes = model.sizes();
    let (sp, sn) = cloud(0.0);
    let (tp, tn) = cloud(0.5);
    let t0 = std::time::Instant::now();
    let src = CloudInput::new(&sp, &sn, &sizes).expect("src");
    let tgt = CloudInput::new(&tp, &tn, &sizes).expect("tgt");
    let t_idx = t0.elapsed();
    let t1 = std::time::Instant::now();
    let found = model.match_pair(&src, &tgt).expect("pair");
    eprintln!(
        "2048 + 2048 points: indices {:.0} ms (both clouds), graphs + selection {:.0} ms, {} matches",
        t_idx.as_secs_f64() * 1e3,
        t1.elapsed().as_secs_f64() * 1e3,
        found.len()
    );
}
