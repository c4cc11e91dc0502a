//! The model manifest `<name>.json` written by `python -m colabsfm_train.export`
//! (CONTRACT.md §4), and its check against the graph interfaces this code was written for.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};

use super::inputs::IndexSizes;
use super::select::Selection;
use super::NetworkError;
use crate::registration::method::ResolvedMethod;

/// The manifest version this code reads.
pub const MANIFEST_VERSION: u32 = 1;

/// Element type of a graph input or output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F32,
    I64,
}

impl Dtype {
    /// The manifest's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::F32 => "float32",
            Dtype::I64 => "int64",
        }
    }
}

/// (name, dtype, rank) of one tensor of a graph, as this code feeds or reads it.
pub type Spec = (&'static str, Dtype, usize);

use Dtype::{F32, I64};

/// The encoder's inputs (CONTRACT.md §3).
pub const ENCODER_INPUTS: &[Spec] = &[
    ("points", F32, 2),
    ("normals", F32, 2),
    ("knn", I64, 2),
    ("superpoints", I64, 1),
    ("superpoint_knn", I64, 2),
    ("patches", I64, 2),
];
/// The encoder's outputs.
pub const ENCODER_OUTPUTS: &[Spec] = &[("point_features", F32, 2), ("superpoint_features", F32, 2)];
/// The coarse graph's inputs, in order.
pub const COARSE_INPUTS: &[Spec] = &[
    ("src_points", F32, 2),
    ("src_normals", F32, 2),
    ("src_knn", I64, 2),
    ("src_superpoints", I64, 1),
    ("src_upsample", I64, 2),
    ("src_point_features", F32, 2),
    ("src_superpoint_features", F32, 2),
    ("tgt_points", F32, 2),
    ("tgt_normals", F32, 2),
    ("tgt_knn", I64, 2),
    ("tgt_superpoints", I64, 1),
    ("tgt_upsample", I64, 2),
    ("tgt_point_features", F32, 2),
    ("tgt_superpoint_features", F32, 2),
];
/// The coarse graph's outputs.
pub const COARSE_OUTPUTS: &[Spec] = &[
    ("coarse_scores", F32, 2),
    ("src_fine_features", F32, 2),
    ("tgt_fine_features", F32, 2),
];
/// The fine graph's inputs.
pub const FINE_INPUTS: &[Spec] = &[
    ("src_fine_features", F32, 2),
    ("tgt_fine_features", F32, 2),
    ("src_patches", I64, 2),
    ("tgt_patches", I64, 2),
];
/// The fine graph's outputs.
pub const FINE_OUTPUTS: &[Spec] = &[("log_assignment", F32, 3)];

/// The three graphs: (manifest key, inputs, outputs).
pub const GRAPHS: [(&str, &[Spec], &[Spec]); 3] = [
    ("encoder", ENCODER_INPUTS, ENCODER_OUTPUTS),
    ("coarse", COARSE_INPUTS, COARSE_OUTPUTS),
    ("fine", FINE_INPUTS, FINE_OUTPUTS),
];

/// One tensor in the manifest; symbolic dimensions are strings.
#[derive(Debug, Clone, Deserialize)]
pub struct TensorEntry {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<serde_json::Value>,
    #[serde(default)]
    pub meaning: String,
}

/// One graph file in the manifest.
#[derive(Debug, Clone, Deserialize)]
pub struct GraphEntry {
    /// File name, relative to the manifest's folder.
    pub file: String,
    /// Lower-case hex sha256 of the file.
    pub sha256: String,
    pub bytes: u64,
    pub inputs: Vec<TensorEntry>,
    pub outputs: Vec<TensorEntry>,
}

/// The three graph entries.
#[derive(Debug, Clone, Deserialize)]
pub struct Graphs {
    pub encoder: GraphEntry,
    pub coarse: GraphEntry,
    pub fine: GraphEntry,
}

impl Graphs {
    fn get(&self, name: &str) -> Option<&GraphEntry> {
        match name {
            "encoder" => Some(&self.encoder),
            "coarse" => Some(&self.coarse),
            "fine" => Some(&self.fine),
            _ => None,
        }
    }
}

/// The constants of CONTRACT.md §1–§3 the Rust side uses.
#[derive(Debug, Clone, Deserialize)]
pub struct Preprocessing {
    pub point_neighbours: usize,
    pub points_per_superpoint: usize,
    /// Normalised units.
    pub superpoint_radius: f32,
    pub superpoint_neighbours: usize,
    pub patch_points: usize,
    pub upsample_neighbours: usize,
    /// Kc before clipping to SM·TM.
    pub coarse_matches: usize,
    /// At most this many selected coarse matches share a source superpoint, and at most this
    /// many a target superpoint (CONTRACT.md §3 "Selection"); absent = no limit, the plain
    /// top-k of manifests written before the limit existed.
    #[serde(default)]
    pub coarse_per_superpoint: Option<usize>,
    /// Minimum fine match probability.
    pub match_probability: f32,
    /// Points per cloud the network was trained with.
    pub points_per_cloud: usize,
}

impl Preprocessing {
    /// The selection constants (CONTRACT.md §3).
    pub fn selection(&self) -> Selection {
        Selection {
            coarse_matches: self.coarse_matches,
            per_superpoint: self.coarse_per_superpoint,
            match_probability: self.match_probability,
        }
    }

    /// The §2 sizes.
    pub fn sizes(&self) -> IndexSizes {
        IndexSizes {
            point_neighbours: self.point_neighbours,
            points_per_superpoint: self.points_per_superpoint,
            superpoint_neighbours: self.superpoint_neighbours,
            patch_points: self.patch_points,
            upsample_neighbours: self.upsample_neighbours,
            superpoint_radius: self.superpoint_radius,
        }
    }
}

/// The parts of `<name>.json` the Rust side reads (other fields are ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub manifest_version: u32,
    pub name: String,
    #[serde(default)]
    pub architecture: String,
    pub graphs: Graphs,
    pub preprocessing: Preprocessing,
    /// What method "auto" means while this model is loaded: a release decision recorded with
    /// the model from its benchmark on held-out scenes (the manifest's `benchmark` section,
    /// measured by `colabsfm bench`; see `model/train/colabsfm_train/release.py`). Absent: fpfh.
    #[serde(default)]
    pub default_method: ResolvedMethod,
    /// Folder of the manifest (graph files are relative to it); not in the JSON.
    #[serde(skip)]
    pub dir: PathBuf,
    /// Graph bytes compiled into the binary, by graph name ("encoder", "coarse", "fine"); when
    /// set, [`Manifest::read_graph`] takes them instead of reading files. Not in the JSON.
    #[serde(skip)]
    pub embedded: Option<[(&'static str, &'static [u8]); 3]>,
}

impl Manifest {
    /// Reads and checks `path` (see [`Manifest::check`]); does not hash the graph files.
    pub fn load(path: &Path) -> Result<Self, NetworkError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| NetworkError::Manifest(format!("cannot read {}: {e}", path.display())))?;
        let mut m: Manifest = serde_json::from_str(&text)
            .map_err(|e| NetworkError::Manifest(format!("{}: {e}", path.display())))?;
        m.dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        m.check()?;
        Ok(m)
    }

    /// A manifest and its three graphs compiled into the binary (`include_str!` /
    /// `include_bytes!`); checked like [`Manifest::load`], graph hashes checked when read.
    pub fn embedded(
        json: &str,
        graphs: [(&'static str, &'static [u8]); 3],
    ) -> Result<Self, NetworkError> {
        let mut m: Manifest = serde_json::from_str(json)
            .map_err(|e| NetworkError::Manifest(format!("embedded manifest: {e}")))?;
        m.embedded = Some(graphs);
        m.check()?;
        Ok(m)
    }

    /// Refuses a manifest whose version, graph tensors (names, order of the inputs, dtypes,
    /// ranks) or §2 sizes differ from what this code expects; the message names the field.
    pub fn check(&self) -> Result<(), NetworkError> {
        let bad =
            |field: String, msg: String| Err(NetworkError::Manifest(format!("{field}: {msg}")));
        if self.manifest_version != MANIFEST_VERSION {
            return bad(
                "manifest_version".into(),
                format!(
                    "{} (this build reads {MANIFEST_VERSION})",
                    self.manifest_version
                ),
            );
        }
        for (graph, inputs, outputs) in GRAPHS {
            let Some(entry) = self.graphs.get(graph) else {
                return bad(format!("graphs.{graph}"), "missing".into());
            };
            for (kind, want, have) in [
                ("inputs", inputs, &entry.inputs),
                ("outputs", outputs, &entry.outputs),
            ] {
                if want.len() != have.len() {
                    return bad(
                        format!("graphs.{graph}.{kind}"),
                        format!("{} tensors, expected {}", have.len(), want.len()),
                    );
                }
                for (i, ((name, dtype, rank), t)) in want.iter().zip(have).enumerate() {
                    let field = format!("graphs.{graph}.{kind}[{i}]");
                    if t.name != *name {
                        return bad(
                            format!("{field}.name"),
                            format!("{:?}, expected {name:?}", t.name),
                        );
                    }
                    if t.dtype != dtype.as_str() {
                        return bad(
                            format!("{field}.dtype"),
                            format!("{:?} for {name}, expected {:?}", t.dtype, dtype.as_str()),
                        );
                    }
                    if t.shape.len() != *rank {
                        return bad(
                            format!("{field}.shape"),
                            format!("rank {} for {name}, expected {rank}", t.shape.len()),
                        );
                    }
                }
            }
        }
        let p = &self.preprocessing;
        for (field, v) in [
            ("point_neighbours", p.point_neighbours),
            ("points_per_superpoint", p.points_per_superpoint),
            ("superpoint_neighbours", p.superpoint_neighbours),
            ("patch_points", p.patch_points),
            ("upsample_neighbours", p.upsample_neighbours),
            ("coarse_matches", p.coarse_matches),
            ("points_per_cloud", p.points_per_cloud),
        ] {
            if v == 0 {
                return bad(format!("preprocessing.{field}"), "0".into());
            }
        }
        if p.coarse_per_superpoint == Some(0) {
            return bad("preprocessing.coarse_per_superpoint".into(), "0".into());
        }
        if !(p.superpoint_radius.is_finite() && p.superpoint_radius > 0.0) {
            return bad(
                "preprocessing.superpoint_radius".into(),
                format!("{}", p.superpoint_radius),
            );
        }
        if !(0.0..1.0).contains(&p.match_probability) {
            return bad(
                "preprocessing.match_probability".into(),
                format!("{}", p.match_probability),
            );
        }
        Ok(())
    }

    /// Path of a graph's file.
    pub fn graph_path(&self, graph: &str) -> Result<PathBuf, NetworkError> {
        let entry = self
            .graphs
            .get(graph)
            .ok_or_else(|| NetworkError::Manifest(format!("graphs.{graph}: missing")))?;
        Ok(self.dir.join(&entry.file))
    }

    /// Reads a graph file and checks its sha256 against `graphs.<graph>.sha256`.
    pub fn read_graph(&self, graph: &str) -> Result<Vec<u8>, NetworkError> {
        let (path, bytes) = match &self.embedded {
            Some(graphs) => {
                let bytes = graphs
                    .iter()
                    .find(|(g, _)| *g == graph)
                    .map(|(_, b)| b.to_vec())
                    .ok_or_else(|| {
                        NetworkError::Manifest(format!("graphs.{graph}: not embedded"))
                    })?;
                (PathBuf::from(format!("<embedded {graph} graph>")), bytes)
            }
            None => {
                let path = self.graph_path(graph)?;
                let bytes = std::fs::read(&path).map_err(|e| {
                    NetworkError::Manifest(format!("cannot read {}: {e}", path.display()))
                })?;
                (path, bytes)
            }
        };
        let digest: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        let want = self
            .graphs
            .get(graph)
            .map(|g| g.sha256.to_ascii_lowercase())
            .unwrap_or_default();
        if digest != want {
            return Err(NetworkError::Manifest(format!(
                "graphs.{graph}.sha256: {} hashes to {digest}, the manifest says {want}",
                path.display()
            )));
        }
        Ok(bytes)
    }
}
