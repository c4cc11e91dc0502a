//! The learned matcher: RefineRoITr exported as three ONNX graphs (encoder, coarse, fine) and
//! run through ONNX Runtime (`ort`, library loaded at run time). `model/train/CONTRACT.md` is the
//! normative description of every input, output and Rust-side step; this module implements it.
//!
//! A model is a manifest (`<name>.json`) and three graphs, read from files
//! ([`NetworkModel::load`]) or compiled into the binary ([`Manifest::embedded`], as the server
//! bundles `model/weights/`). [`NetworkMatcher`] keeps one model's sessions (one matcher per
//! worker thread: `Session::run` takes `&mut self`) and a cache of encoded clouds.

pub mod inputs;
pub mod manifest;
pub mod runtime;
pub mod select;

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use crate::registration::cache::{ContentCache, Key};
use crate::registration::matching::{Correspondence, MatchError, Matcher};
use crate::registration::method::MatcherKind;
use crate::registration::prepare::{subsample_indices, Normalised};

pub use inputs::{cloud_indices, CloudIndices, IndexMatrix, IndexSizes};
pub use manifest::Manifest;

pub use runtime::{library_path, F32Tensor, Graphs, Input};
pub use select::{fine_matches, select_coarse, PointMatch, Selection};

/// Everything that can go wrong loading or running the network.
#[derive(Debug, Clone, thiserror::Error)]
pub enum NetworkError {
    /// The manifest or a graph file is missing, unreadable or does not match this code.
    #[error("network model: {0}")]
    Manifest(String),
    /// ONNX Runtime could not be loaded or failed.
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    /// The clouds cannot be fed to the network.
    #[error("network input: {0}")]
    Input(String),
    /// A graph returned something the contract does not allow.
    #[error("network output: {0}")]
    Output(String),
}

/// One cloud as the graphs see it: normalised points and unit normals (f32, the cloud's
/// normalised frame) and its §2 index inputs.
#[derive(Debug, Clone)]
pub struct CloudInput {
    pub points: F32Tensor,
    pub normals: F32Tensor,
    pub indices: CloudIndices,
}

impl CloudInput {
    /// Builds the inputs, computing the indices with `sizes`. `points` and `normals` must have
    /// the same length.
    pub fn new(
        points: &[[f32; 3]],
        normals: &[[f32; 3]],
        sizes: &IndexSizes,
    ) -> Result<Self, NetworkError> {
        if points.len() != normals.len() {
            return Err(NetworkError::Input(format!(
                "{} points but {} normals",
                points.len(),
                normals.len()
            )));
        }
        if let Some(i) = normals
            .iter()
            .position(|p| p.iter().any(|c| !c.is_finite()))
        {
            return Err(NetworkError::Input(format!("normal {i} is not finite")));
        }
        Ok(Self {
            points: F32Tensor::from_rows3(points),
            normals: F32Tensor::from_rows3(normals),
            indices: cloud_indices(points, sizes)?,
        })
    }
}

/// The encoder's outputs for one cloud: (N, C) point and (M, Cs) superpoint features.
#[derive(Debug, Clone)]
pub struct Encoded {
    pub point_features: F32Tensor,
    pub superpoint_features: F32Tensor,
}

/// The coarse graph's outputs.
#[derive(Debug, Clone)]
pub struct Coarse {
    /// (SM, TM) superpoint matching scores in (0, 1].
    pub scores: F32Tensor,
    /// (SN, C) decoder point features of the source.
    pub src_fine_features: F32Tensor,
    /// (TN, C) decoder point features of the target.
    pub tgt_fine_features: F32Tensor,
}

/// A selected coarse match: (source superpoint, target superpoint).
pub type CoarsePair = (usize, usize);

/// A loaded model: manifest plus its own sessions.
pub struct NetworkModel {
    pub manifest: Manifest,
    graphs: Graphs,
}

fn take3(mut v: Vec<F32Tensor>) -> Result<(F32Tensor, F32Tensor, F32Tensor), NetworkError> {
    match (v.pop(), v.pop(), v.pop()) {
        (Some(c), Some(b), Some(a)) => Ok((a, b, c)),
        _ => Err(NetworkError::Output("missing coarse outputs".into())),
    }
}

impl NetworkModel {
    /// Loads and checks `<name>.json` and opens its three graphs (on the process-wide pool of
    /// `threads` threads, see [`runtime::environment`]).
    pub fn load(manifest: &Path, threads: usize) -> Result<Self, NetworkError> {
        Self::from_manifest(Manifest::load(manifest)?, threads)
    }

    /// Opens the three graphs of an already checked manifest (file-based or embedded).
    pub fn from_manifest(manifest: Manifest, threads: usize) -> Result<Self, NetworkError> {
        let graphs = Graphs::open(&manifest, threads)?;
        Ok(Self { manifest, graphs })
    }

    /// The §2 sizes of this model.
    pub fn sizes(&self) -> IndexSizes {
        self.manifest.preprocessing.sizes()
    }

    /// Runs the encoder on one cloud.
    pub fn encode(&mut self, cloud: &CloudInput) -> Result<Encoded, NetworkError> {
        let i = &cloud.indices;
        let mut out = self.graphs.run(
            "encoder",
            &[
                Input::F32(&cloud.points),
                Input::F32(&cloud.normals),
                Input::I64(&i.knn),
                Input::I64Vec(&i.superpoints),
                Input::I64(&i.superpoint_knn),
                Input::I64(&i.patches),
            ],
        )?;
        let superpoint_features = out.pop();
        let point_features = out.pop();
        match (point_features, superpoint_features) {
            (Some(point_features), Some(superpoint_features)) => Ok(Encoded {
                point_features,
                superpoint_features,
            }),
            _ => Err(NetworkError::Output("missing encoder outputs".into())),
        }
    }

    /// Runs the coarse graph on a pair.
    pub fn coarse(
        &mut self,
        src: &CloudInput,
        src_enc: &Encoded,
        tgt: &CloudInput,
        tgt_enc: &Encoded,
    ) -> Result<Coarse, NetworkError> {
        let (s, t) = (&src.indices, &tgt.indices);
        let out = self.graphs.run(
            "coarse",
            &[
                Input::F32(&src.points),
                Input::F32(&src.normals),
                Input::I64(&s.knn),
                Input::I64Vec(&s.superpoints),
                Input::I64(&s.upsample),
                Input::F32(&src_enc.point_features),
                Input::F32(&src_enc.superpoint_features),
                Input::F32(&tgt.points),
                Input::F32(&tgt.normals),
                Input::I64(&t.knn),
                Input::I64Vec(&t.superpoints),
                Input::I64(&t.upsample),
                Input::F32(&tgt_enc.point_features),
                Input::F32(&tgt_enc.superpoint_features),
            ],
        )?;
        let (scores, src_fine_features, tgt_fine_features) = take3(out)?;
        Ok(Coarse {
            scores,
            src_fine_features,
            tgt_fine_features,
        })
    }

    /// Runs the fine graph: (Kc, SP + 1, TP + 1) log assignment.
    pub fn fine(
        &mut self,
        src_fine_features: &F32Tensor,
        tgt_fine_features: &F32Tensor,
        src_patches: &IndexMatrix,
        tgt_patches: &IndexMatrix,
    ) -> Result<F32Tensor, NetworkError> {
        self.graphs
            .run(
                "fine",
                &[
                    Input::F32(src_fine_features),
                    Input::F32(tgt_fine_features),
                    Input::I64(src_patches),
                    Input::I64(tgt_patches),
                ],
            )?
            .pop()
            .ok_or_else(|| NetworkError::Output("missing log_assignment".into()))
    }

    /// The whole pair: encoder ×2, coarse, Rust selection, fine, Rust extraction. Point
    /// indices in the result index `src` / `tgt`'s points.
    pub fn match_pair(
        &mut self,
        src: &CloudInput,
        tgt: &CloudInput,
    ) -> Result<Vec<PointMatch>, NetworkError> {
        let src_enc = self.encode(src)?;
        let tgt_enc = self.encode(tgt)?;
        let selection = self.manifest.preprocessing.selection();
        self.match_encoded(src, &src_enc, tgt, &tgt_enc, selection)
    }

    /// [`NetworkModel::match_pair`] after the encoder (its outputs computed or cached by the
    /// caller): coarse graph, Rust selection of the coarse matches, fine graph, Rust
    /// extraction of the fine matches, both as `selection` says.
    pub fn match_encoded(
        &mut self,
        src: &CloudInput,
        src_enc: &Encoded,
        tgt: &CloudInput,
        tgt_enc: &Encoded,
        selection: Selection,
    ) -> Result<Vec<PointMatch>, NetworkError> {
        self.match_selected(src, src_enc, tgt, tgt_enc, selection)
            .map(|(_, matches)| matches)
    }

    /// [`NetworkModel::match_encoded`], also returning the selected coarse pairs (source
    /// superpoint, target superpoint), best first; a fine match's `patch` indexes them.
    pub fn match_selected(
        &mut self,
        src: &CloudInput,
        src_enc: &Encoded,
        tgt: &CloudInput,
        tgt_enc: &Encoded,
        selection: Selection,
    ) -> Result<(Vec<CoarsePair>, Vec<PointMatch>), NetworkError> {
        let t0 = Instant::now();
        let coarse = self.coarse(src, src_enc, tgt, tgt_enc)?;
        let coarse_ms = t0.elapsed().as_secs_f64() * 1e3;
        let (rows, cols) = match coarse.scores.shape[..] {
            [r, c] => (r, c),
            _ => return Err(NetworkError::Output("coarse_scores is not 2-D".into())),
        };
        let picked = select_coarse(
            &coarse.scores.data,
            rows,
            cols,
            selection.coarse_matches,
            selection.per_superpoint,
        )?;
        let (si, ti): (Vec<usize>, Vec<usize>) = picked.iter().copied().unzip();
        let sp = select::gather_patches(&src.indices.patches, &si)?;
        let tp = select::gather_patches(&tgt.indices.patches, &ti)?;
        let t1 = Instant::now();
        let la = self.fine(
            &coarse.src_fine_features,
            &coarse.tgt_fine_features,
            &sp,
            &tp,
        )?;
        let matches = fine_matches(&la.data, &sp, &tp, selection.match_probability);
        tracing::debug!(
            coarse_ms,
            fine_ms = t1.elapsed().as_secs_f64() * 1e3,
            "network coarse-to-fine"
        );
        Ok((picked, matches?))
    }
}

/// One cloud ready for the coarse graph: its inputs, its encoder outputs, and which prepared
/// points it kept (`keep[i]` = index into the prepared cloud of network point `i`).
pub struct EncodedCloud {
    pub input: CloudInput,
    pub encoded: Encoded,
    pub keep: Vec<usize>,
}

/// Per-registration overrides of the model's inference constants (the manifest's values when
/// absent): `coarse_matches` patch pairs refined by the fine graph, at most
/// `coarse_per_superpoint` of them sharing a source or a target superpoint (a value of at
/// least `coarse_matches` is no limit), the Sinkhorn probability `match_probability` a fine
/// correspondence needs, and `points_per_cloud`, the size each
/// prepared cloud is subsampled to before the network sees it (the superpoint count follows
/// it: one per `points_per_superpoint` points). The network's cost grows with the last two
/// numbers roughly linearly. The bundled model's manifest keeps the size it was trained at
/// (2048 points; the comparison with other sizes is in `model/weights/README.md`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NetworkOptions {
    pub coarse_matches: Option<usize>,
    pub coarse_per_superpoint: Option<usize>,
    pub match_probability: Option<f32>,
    pub points_per_cloud: Option<usize>,
}

/// Most coarse patch pairs a registration may refine.
pub const MAX_COARSE_MATCHES: usize = 4096;

/// Fewest points per cloud the `points_per_cloud` option accepts (one default patch).
pub const MIN_POINTS_PER_CLOUD: usize = 64;

/// Most points per cloud the network may be given (the encoder's and the coarse graph's
/// memory grows linearly with it; 16 384 points ≈ 8× the training size).
pub const MAX_POINTS_PER_CLOUD: usize = 16_384;

/// Default number of encoded clouds a [`NetworkMatcher`] keeps (≈0.6 MB each at 2048 points).
pub const DEFAULT_ENCODER_CACHE: usize = 64;

/// [`Matcher`] over a loaded network model ([`MatcherKind::Network`]).
///
/// Clouds larger than the manifest's `points_per_cloud` are uniformly subsampled (seed 0) to
/// that size; correspondence indices refer to the full prepared clouds. A cloud without normals,
/// or any runtime failure, is a [`MatchError::Network`].
///
/// Encoded clouds are cached (least recently used first out) under the SHA-256 of the exact
/// network inputs (subsampled points and normals as f32, in the normalised frame, and which
/// prepared points they are) and the model name: a map
/// registered again with the same normalisation — the same map and unit, whatever the other
/// map — skips its index computation and its encoder run, and a hit can never serve features
/// of different inputs.
pub struct NetworkMatcher {
    model: NetworkModel,
    cache: ContentCache<EncodedCloud>,
    timings: Vec<(&'static str, f64)>,
    /// Per-registration overrides of the manifest's selection constants.
    options: NetworkOptions,
}

impl NetworkMatcher {
    /// Loads the model from its manifest (see [`NetworkModel::load`]).
    pub fn load(manifest: &Path, threads: usize) -> Result<Self, NetworkError> {
        Ok(Self::from_model(NetworkModel::load(manifest, threads)?))
    }

    /// A matcher over an already loaded model, with [`DEFAULT_ENCODER_CACHE`] cache entries.
    pub fn from_model(model: NetworkModel) -> Self {
        Self {
            options: NetworkOptions::default(),
            model,
            cache: ContentCache::new(DEFAULT_ENCODER_CACHE),
            timings: Vec::new(),
        }
    }

    /// Sets how many encoded clouds are kept (0 disables the cache).
    pub fn with_cache_capacity(mut self, capacity: usize) -> Self {
        self.cache.set_capacity(capacity);
        self
    }

    /// Applies per-registration selection overrides (absent ones take the manifest's values).
    pub fn configure(&mut self, opts: &NetworkOptions) -> Result<(), NetworkError> {
        let (selection, n) = self.resolve(opts);
        let (k, p) = (selection.coarse_matches, selection.match_probability);
        if !(1..=MAX_COARSE_MATCHES).contains(&k) {
            return Err(NetworkError::Input(format!(
                "network.coarse_matches {k}: expected 1..={MAX_COARSE_MATCHES}"
            )));
        }
        if let Some(l) = selection
            .per_superpoint
            .filter(|l| !(1..=MAX_COARSE_MATCHES).contains(l))
        {
            return Err(NetworkError::Input(format!(
                "network.coarse_per_superpoint {l}: expected 1..={MAX_COARSE_MATCHES}"
            )));
        }
        if !(0.0..1.0).contains(&p) {
            return Err(NetworkError::Input(format!(
                "network.match_probability {p}: expected a value in [0, 1)"
            )));
        }
        if !(MIN_POINTS_PER_CLOUD..=MAX_POINTS_PER_CLOUD).contains(&n) {
            return Err(NetworkError::Input(format!(
                "network.points_per_cloud {n}: expected {MIN_POINTS_PER_CLOUD}..={MAX_POINTS_PER_CLOUD}"
            )));
        }
        self.options = opts.clone();
        Ok(())
    }

    /// (selection, points per cloud): `opts` over the manifest's values.
    fn resolve(&self, opts: &NetworkOptions) -> (Selection, usize) {
        let pre = &self.model.manifest.preprocessing;
        let manifest = pre.selection();
        let selection = Selection {
            coarse_matches: opts.coarse_matches.unwrap_or(manifest.coarse_matches),
            per_superpoint: opts.coarse_per_superpoint.or(manifest.per_superpoint),
            match_probability: opts.match_probability.unwrap_or(manifest.match_probability),
        };
        (
            selection,
            opts.points_per_cloud.unwrap_or(pre.points_per_cloud),
        )
    }

    /// The selection of the configured options.
    fn selection(&self) -> Selection {
        self.resolve(&self.options).0
    }

    /// Points per cloud the network is given, of the configured options.
    fn points_per_cloud(&self) -> usize {
        self.resolve(&self.options).1
    }

    /// The loaded model's manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.model.manifest
    }

    /// (hits, misses) of the encoder cache since creation.
    pub fn cache_stats(&self) -> (u64, u64) {
        self.cache.stats()
    }

    /// The network inputs of one cloud, and the encoder's outputs for them (cached).
    pub fn encode_cloud(&mut self, cloud: &Normalised) -> Result<Arc<EncodedCloud>, NetworkError> {
        let (pts, nrm, keep) = self.subsample(cloud)?;
        // The kept indices too: a hit must also map network points to the same prepared points.
        let key = Key::new("network-encoder")
            .f32x3(&pts)
            .f32x3(&nrm)
            .indices(&keep)
            .bytes(self.model.manifest.name.as_bytes())
            .finish();
        let (model, timings) = (&mut self.model, &mut self.timings);
        self.cache.get_or_insert_with(key, || {
            let t0 = Instant::now();
            let input = CloudInput::new(&pts, &nrm, &model.sizes())?;
            let t1 = Instant::now();
            let encoded = model.encode(&input)?;
            timings.push(("indices", (t1 - t0).as_secs_f64() * 1e3));
            timings.push(("encoder", t1.elapsed().as_secs_f64() * 1e3));
            Ok(EncodedCloud {
                input,
                encoded,
                keep,
            })
        })
    }

    #[allow(clippy::type_complexity)]
    fn subsample(
        &self,
        cloud: &Normalised,
    ) -> Result<(Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<usize>), NetworkError> {
        let c = &cloud.cloud;
        let normals = c
            .normals()
            .ok_or_else(|| NetworkError::Input("the network needs normals".into()))?;
        let keep = subsample_indices(c.len(), self.points_per_cloud(), 0);
        let f = |v: [f64; 3]| [v[0] as f32, v[1] as f32, v[2] as f32];
        let pts: Vec<[f32; 3]> = keep
            .iter()
            .map(|&i| f(c.points()[i].coords.into()))
            .collect();
        let nrm: Vec<[f32; 3]> = keep.iter().map(|&i| f(normals[i].into())).collect();
        Ok((pts, nrm, keep))
    }

    fn try_match(
        &mut self,
        source: &Normalised,
        target: &Normalised,
    ) -> Result<Vec<Correspondence>, NetworkError> {
        let src = self.encode_cloud(source)?;
        let tgt = self.encode_cloud(target)?;
        let t0 = Instant::now();
        let selection = self.selection();
        let matches = self.model.match_encoded(
            &src.input,
            &src.encoded,
            &tgt.input,
            &tgt.encoded,
            selection,
        )?;
        self.timings
            .push(("coarse_fine", t0.elapsed().as_secs_f64() * 1e3));
        Ok(matches
            .into_iter()
            .filter_map(|m| {
                Some(Correspondence {
                    source: *src.keep.get(m.source)?,
                    target: *tgt.keep.get(m.target)?,
                    score: m.probability,
                    group: u32::try_from(m.patch).ok(),
                })
            })
            .collect())
    }
}

/// What the network did on one pair, for diagnosis ([`NetworkMatcher::inspect`]): both
/// clouds' inputs (network points index the normalised clouds through `keep`), the selected
/// coarse superpoint pairs and the fine matches. Indices are network point / superpoint
/// indices.
pub struct Inspection {
    pub source: Arc<EncodedCloud>,
    pub target: Arc<EncodedCloud>,
    /// (source superpoint, target superpoint) pairs the selection kept, best first.
    pub coarse: Vec<CoarsePair>,
    pub fine: Vec<PointMatch>,
}

impl NetworkMatcher {
    /// Runs the network on a pair like [`Matcher::correspondences`] and returns its
    /// intermediate results instead of correspondences (for `colabsfm bench diagnose`).
    pub fn inspect(
        &mut self,
        source: &Normalised,
        target: &Normalised,
    ) -> Result<Inspection, NetworkError> {
        let src = self.encode_cloud(source)?;
        let tgt = self.encode_cloud(target)?;
        let selection = self.selection();
        let (coarse, fine) = self.model.match_selected(
            &src.input,
            &src.encoded,
            &tgt.input,
            &tgt.encoded,
            selection,
        )?;
        Ok(Inspection {
            source: src,
            target: tgt,
            coarse,
            fine,
        })
    }
}

impl Matcher for NetworkMatcher {
    fn kind(&self) -> MatcherKind {
        MatcherKind::Network
    }

    fn correspondences(
        &mut self,
        source: &Normalised,
        target: &Normalised,
    ) -> Result<Vec<Correspondence>, MatchError> {
        self.timings.clear();
        Ok(self.try_match(source, target)?)
    }

    fn take_timings(&mut self) -> Vec<(&'static str, f64)> {
        std::mem::take(&mut self.timings)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pipeline boxes matchers as `dyn Matcher + Send`: the network matcher must be `Send`.
    #[test]
    fn network_matcher_is_send() {
        fn send<T: Send>() {}
        send::<NetworkMatcher>();
    }

    #[test]
    fn missing_manifest_is_an_error_not_a_panic() {
        let err = NetworkMatcher::load(Path::new("/nonexistent/model.json"), 1)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("cannot read /nonexistent/model.json"), "{err}");
    }

    #[test]
    fn mismatched_inputs_are_errors() {
        let pts = [[0.0f32; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let sizes = IndexSizes::default();
        assert!(CloudInput::new(&pts, &pts[..2], &sizes).is_err());
        assert!(CloudInput::new(&pts, &[[f32::INFINITY, 0.0, 0.0]; 3], &sizes).is_err());
        let ok = CloudInput::new(&pts, &pts, &sizes).expect("3 points are enough");
        assert_eq!(ok.indices.knn.cols, 2);
        assert_eq!(ok.indices.superpoints.len(), 1);
        assert_eq!(ok.indices.superpoint_knn.data, vec![0]);
    }
}
