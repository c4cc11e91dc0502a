//! Place retrieval by local geometric words: which of a tenant's thousands of stored maps may
//! show the same place as a new map.
//!
//! A map is described by a bag of words ([`PlaceWords`]): the FPFH features (rotation-invariant)
//! of up to [`RetrievalOptions::keypoints`] points of the map, prepared (normals towards the
//! cameras) and normalised by its own robust unit (so the words do not depend on the map's
//! frame or scale), each quantised to its nearest word of a [`Vocabulary`]. The vocabulary is
//! k-means centroids of such features from device cuts of the training scenes, with each word's
//! inverse document frequency over those cuts; the bundled one is
//! `model/weights/place-vocabulary.json` (`colabsfm dataset vocabulary`).
//!
//! Two maps are compared by the cosine of their TF-IDF vectors (`√count · idf`: the square
//! root damps words repeated all over one surface). The vocabulary fixes the idf, so a map's
//! vector and its norm do not change as the tenant grows, and a [`WordIndex`] can add and
//! remove maps one at a time. A query walks only the posting lists of its own words: with `W`
//! distinct words per map, `V` words in the vocabulary and `N` stored maps it touches about
//! `W² · N / V` postings (`O(N)`, with a constant `W² / V` well below the `W` of a scan of
//! sparse vectors).

use std::collections::HashMap;
use std::sync::OnceLock;

use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::cloud::PointCloud;
use crate::registration::fpfh::{self, Descriptor, FpfhOptions, FPFH_DIM};
use crate::registration::prepare::{prepare, PrepareError, PrepareOptions};

/// How a map's words are computed. The bundled vocabulary records the options it was trained
/// with; words are only comparable between maps described with the same options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetrievalOptions {
    /// Points kept when preparing the map (default 5 000).
    pub max_points: usize,
    /// FPFH radius in normalised units (one unit = the map's robust σ/√2; default 1). On the
    /// tuning scenes' cuts among 1 000 stored maps, recall@16 rose from 0.25 to 1 (26.8 →
    /// 52.1 %) and fell beyond 2 (`colabsfm bench retrieval`, docs/figures.md).
    pub feature_radius: f64,
    /// Keypoints described per map (default 1 000).
    pub keypoints: usize,
}

impl Default for RetrievalOptions {
    fn default() -> Self {
        Self {
            max_points: 5_000,
            feature_radius: 1.0,
            keypoints: 1_000,
        }
    }
}

/// The FPFH features of a map's keypoints, in the map's own normalised frame.
pub fn local_features(
    cloud: &PointCloud,
    opts: &RetrievalOptions,
) -> Result<Vec<Descriptor>, PrepareError> {
    let prepared = prepare(
        cloud,
        &PrepareOptions {
            max_points: opts.max_points,
            ..PrepareOptions::default()
        },
    )?;
    let normalised = prepared.normalise(prepared.unit);
    let features = fpfh::describe(
        &normalised,
        &FpfhOptions {
            feature_radius: opts.feature_radius,
            keypoints: opts.keypoints,
            support_points: opts.max_points,
            ..FpfhOptions::default()
        },
    );
    Ok(features.descriptors)
}

/// Why a vocabulary cannot be read or trained.
#[derive(Debug, thiserror::Error)]
pub enum VocabularyError {
    #[error("vocabulary is not valid JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("vocabulary is inconsistent: {0}")]
    Invalid(String),
}

/// Quantisation centroids of local features, with each word's inverse document frequency.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vocabulary {
    /// The options the words were trained with (maps must be described with them).
    pub options: RetrievalOptions,
    /// Centroids, each [`FPFH_DIM`] values.
    pub words: Vec<Vec<f32>>,
    /// `ln((1 + documents) / (1 + documents holding the word))` over the training maps.
    pub idf: Vec<f32>,
    /// FNV-1a of the options and words, hex ([`Vocabulary::fingerprint`]); not serialised.
    #[serde(skip)]
    fingerprint: String,
}

impl Vocabulary {
    /// The vocabulary compiled into the library.
    pub fn bundled() -> &'static Vocabulary {
        static BUNDLED: OnceLock<Vocabulary> = OnceLock::new();
        BUNDLED.get_or_init(|| {
            // The file is checked by the test `the_bundled_vocabulary_is_valid`.
            Vocabulary::from_json(include_str!("../../weights/place-vocabulary.json"))
                .unwrap_or_else(|_| Vocabulary::empty())
        })
    }

    /// A vocabulary of no words: every map gets no words and matches nothing.
    pub fn empty() -> Self {
        Self {
            options: RetrievalOptions::default(),
            words: Vec::new(),
            idf: Vec::new(),
            fingerprint: String::new(),
        }
        .fingerprinted()
    }

    /// Names this vocabulary's words: maps described under another vocabulary (another
    /// fingerprint) have words that mean something else.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    fn fingerprinted(mut self) -> Self {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for b in bytes {
                h ^= u64::from(*b);
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        eat(&self.options.max_points.to_le_bytes());
        eat(&self.options.feature_radius.to_le_bytes());
        eat(&self.options.keypoints.to_le_bytes());
        for x in self.words.iter().flatten().chain(&self.idf) {
            eat(&x.to_le_bytes());
        }
        self.fingerprint = format!("{h:016x}");
        self
    }

    /// Parses and checks a vocabulary file.
    pub fn from_json(text: &str) -> Result<Self, VocabularyError> {
        let v = serde_json::from_str::<Vocabulary>(text)?.fingerprinted();
        if v.words.len() != v.idf.len() {
            return Err(VocabularyError::Invalid(format!(
                "{} words but {} idf values",
                v.words.len(),
                v.idf.len()
            )));
        }
        if let Some(w) = v.words.iter().find(|w| w.len() != FPFH_DIM) {
            return Err(VocabularyError::Invalid(format!(
                "a word has {} values, not {FPFH_DIM}",
                w.len()
            )));
        }
        let finite = v
            .words
            .iter()
            .flatten()
            .chain(&v.idf)
            .all(|x| x.is_finite());
        if !finite {
            return Err(VocabularyError::Invalid("a value is not finite".into()));
        }
        Ok(v)
    }

    /// Number of words.
    pub fn len(&self) -> usize {
        self.words.len()
    }

    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// The nearest word (squared L2) of a feature; `None` for an empty vocabulary.
    pub fn nearest(&self, feature: &[f32]) -> Option<u32> {
        nearest(&self.words, feature).map(|(w, _)| w as u32)
    }

    /// Trains `k` words by k-means (k-means++ seeding, `iterations` Lloyd rounds) on at most
    /// `max_features` of the documents' features (evenly strided), and their idf over
    /// `documents` (each a map's features).
    pub fn train(
        options: RetrievalOptions,
        documents: &[Vec<Descriptor>],
        k: usize,
        iterations: usize,
        max_features: usize,
        seed: u64,
    ) -> Result<Self, VocabularyError> {
        let all = documents.iter().map(Vec::len).sum::<usize>();
        let stride = all.div_ceil(max_features.max(1)).max(1);
        let features: Vec<&Descriptor> = documents.iter().flatten().step_by(stride).collect();
        if k == 0 || features.len() < k {
            return Err(VocabularyError::Invalid(format!(
                "{} features cannot make {k} words",
                features.len()
            )));
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut words = kmeans_pp_seeds(&features, k, &mut rng);
        for _ in 0..iterations {
            words = lloyd_round(&features, &words);
        }
        let mut vocabulary = Self {
            options,
            words,
            idf: Vec::new(),
            fingerprint: String::new(),
        };
        let mut df = vec![0usize; k];
        for doc in documents {
            for (w, _) in vocabulary.count(doc) {
                df[w as usize] += 1;
            }
        }
        let n = documents.len() as f64;
        vocabulary.idf = df
            .iter()
            .map(|&d| ((1.0 + n) / (1.0 + d as f64)).ln() as f32)
            .collect();
        Ok(vocabulary.fingerprinted())
    }

    /// Word counts of a set of features, sorted by word.
    fn count(&self, features: &[Descriptor]) -> Vec<(u32, u32)> {
        let ids: Vec<u32> = features
            .par_iter()
            .filter_map(|f| self.nearest(f))
            .collect();
        let mut counts: HashMap<u32, u32> = HashMap::new();
        for w in ids {
            *counts.entry(w).or_default() += 1;
        }
        let mut out: Vec<(u32, u32)> = counts.into_iter().collect();
        out.sort_unstable();
        out
    }

    /// The bag of words of one map's features.
    pub fn words_of(&self, features: &[Descriptor]) -> PlaceWords {
        PlaceWords {
            words: self.count(features),
        }
    }

    /// The bag of words of a map ([`local_features`] with this vocabulary's options).
    pub fn describe(&self, cloud: &PointCloud) -> Result<PlaceWords, PrepareError> {
        Ok(self.words_of(&local_features(cloud, &self.options)?))
    }

    /// A map's unit TF-IDF vector (`√count · idf`, L2-normalised), sorted by word; empty when
    /// no word has weight.
    pub fn weights(&self, words: &PlaceWords) -> Vec<(u32, f32)> {
        let mut v: Vec<(u32, f32)> = words
            .words
            .iter()
            .filter_map(|&(w, c)| {
                let idf = *self.idf.get(w as usize)?;
                Some((w, (c as f32).sqrt() * idf))
            })
            .filter(|(_, x)| *x > 0.0)
            .collect();
        let norm = v.iter().map(|(_, x)| x * x).sum::<f32>().sqrt();
        if norm > 0.0 {
            v.iter_mut().for_each(|(_, x)| *x /= norm);
        }
        v
    }

    /// Cosine similarity of two maps' words (0 = nothing in common, 1 = same distribution).
    pub fn similarity(&self, a: &PlaceWords, b: &PlaceWords) -> f32 {
        dot(&self.weights(a), &self.weights(b))
    }
}

/// Dot product of two sparse vectors sorted by word (of unit vectors: their cosine).
pub fn dot(a: &[(u32, f32)], b: &[(u32, f32)]) -> f32 {
    let (mut i, mut j, mut dot) = (0, 0, 0.0);
    while i < a.len() && j < b.len() {
        match a[i].0.cmp(&b[j].0) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                dot += a[i].1 * b[j].1;
                i += 1;
                j += 1;
            }
        }
    }
    dot
}

/// Weight of the global descriptor's distance in [`fused_distance`]: on the tuning scenes'
/// cuts among 1 000 stored maps, recall@16 52.1 % (words alone), 55.8–59.5 % at weights 0.25–1,
/// 59.5 % at 0.5.
pub const GLOBAL_WEIGHT: f64 = 0.5;

/// The candidate ranking of two maps (lower is nearer): `GLOBAL_WEIGHT · global distance −
/// word similarity`, from [`crate::merge::descriptor::GlobalDescriptor::distance`] and
/// [`Vocabulary::similarity`].
pub fn fused_distance(global_distance: f64, word_similarity: f32) -> f64 {
    GLOBAL_WEIGHT * global_distance - f64::from(word_similarity)
}

/// Index and squared distance of the nearest centroid.
fn nearest(centroids: &[Vec<f32>], feature: &[f32]) -> Option<(usize, f32)> {
    centroids
        .iter()
        .map(|c| {
            c.iter()
                .zip(feature)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f32>()
        })
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// k-means++ seeding: each next centroid drawn with probability proportional to the squared
/// distance to the nearest one chosen so far.
fn kmeans_pp_seeds(features: &[&Descriptor], k: usize, rng: &mut impl Rng) -> Vec<Vec<f32>> {
    let mut centroids = vec![features[rng.random_range(0..features.len())].to_vec()];
    let mut d2: Vec<f32> = features
        .par_iter()
        .map(|f| nearest(&centroids, &f[..]).map_or(0.0, |(_, d)| d))
        .collect();
    while centroids.len() < k {
        let total: f64 = d2.iter().map(|&x| f64::from(x)).sum();
        let pick = if total > 0.0 {
            let mut r = rng.random_range(0.0..total);
            d2.iter()
                .position(|&x| {
                    r -= f64::from(x);
                    r <= 0.0
                })
                .unwrap_or(features.len() - 1)
        } else {
            rng.random_range(0..features.len())
        };
        let c = features[pick].to_vec();
        d2.par_iter_mut().zip(features).for_each(|(d, f)| {
            let e: f32 = c.iter().zip(&f[..]).map(|(a, b)| (a - b) * (a - b)).sum();
            *d = d.min(e);
        });
        centroids.push(c);
    }
    centroids
}

/// One Lloyd round: every feature to its nearest centroid, every centroid to its members' mean
/// (a centroid without members stays where it is).
fn lloyd_round(features: &[&Descriptor], centroids: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let assign: Vec<usize> = features
        .par_iter()
        .map(|f| nearest(centroids, &f[..]).map_or(0, |(i, _)| i))
        .collect();
    let mut sums = vec![vec![0.0f64; FPFH_DIM]; centroids.len()];
    let mut counts = vec![0usize; centroids.len()];
    for (f, &a) in features.iter().zip(&assign) {
        counts[a] += 1;
        for (s, x) in sums[a].iter_mut().zip(f.iter()) {
            *s += f64::from(*x);
        }
    }
    sums.into_iter()
        .zip(counts)
        .zip(centroids)
        .map(|((s, n), old)| {
            if n == 0 {
                old.clone()
            } else {
                s.iter().map(|x| (x / n as f64) as f32).collect()
            }
        })
        .collect()
}

/// A map's bag of words: `(word, count)` sorted by word, each word once.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct PlaceWords {
    pub words: Vec<(u32, u32)>,
}

impl PlaceWords {
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }
}

/// An inverted index over maps' TF-IDF vectors: per word, the maps holding it with their
/// weight. Maps are keyed by the caller's `u64`.
#[derive(Debug, Clone, Default)]
pub struct WordIndex {
    postings: HashMap<u32, Vec<(u32, f32)>>,
    /// Slot → key; a removed map leaves `None`.
    keys: Vec<Option<u64>>,
    slots: HashMap<u64, u32>,
}

impl WordIndex {
    pub fn new() -> Self {
        Self::default()
    }

    /// Maps in the index.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Adds (or replaces) a map's words, weighted by `vocabulary`.
    pub fn insert(&mut self, key: u64, words: &PlaceWords, vocabulary: &Vocabulary) {
        self.remove(key);
        let slot = self.keys.len() as u32;
        self.keys.push(Some(key));
        self.slots.insert(key, slot);
        for (w, x) in vocabulary.weights(words) {
            self.postings.entry(w).or_default().push((slot, x));
        }
    }

    /// Removes a map (no-op when absent). Its postings go; its slot stays empty.
    pub fn remove(&mut self, key: u64) {
        let Some(slot) = self.slots.remove(&key) else {
            return;
        };
        self.keys[slot as usize] = None;
        for list in self.postings.values_mut() {
            list.retain(|(s, _)| *s != slot);
        }
    }

    /// The `k` maps most similar to `words` (cosine of TF-IDF vectors, best first; ties by
    /// key), only maps sharing at least one word with it.
    pub fn query(&self, words: &PlaceWords, vocabulary: &Vocabulary, k: usize) -> Vec<(u64, f32)> {
        let mut scores = vec![0.0f32; self.keys.len()];
        for (w, x) in vocabulary.weights(words) {
            if let Some(list) = self.postings.get(&w) {
                for &(slot, y) in list {
                    scores[slot as usize] += x * y;
                }
            }
        }
        let mut hits: Vec<(u64, f32)> = scores
            .into_iter()
            .enumerate()
            .filter(|(_, s)| *s > 0.0)
            .filter_map(|(slot, s)| Some((self.keys[slot]?, s)))
            .collect();
        let by_score = |a: &(u64, f32), b: &(u64, f32)| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0));
        if hits.len() > k && k > 0 {
            hits.select_nth_unstable_by(k - 1, by_score);
            hits.truncate(k);
        }
        hits.sort_by(by_score);
        hits.truncate(k);
        hits
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::synth::{generate, SynthOptions};
    use crate::Sim3;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn the_bundled_vocabulary_is_valid() {
        let text = include_str!("../../weights/place-vocabulary.json");
        let v = Vocabulary::from_json(text).expect("bundled vocabulary");
        assert!(v.len() >= 64, "{} words", v.len());
        assert_eq!(&v, Vocabulary::bundled());
    }

    #[test]
    fn a_bad_vocabulary_is_refused() {
        let mut v = Vocabulary::bundled().clone();
        v.idf.pop();
        let text = serde_json::to_string(&v).expect("json");
        assert!(Vocabulary::from_json(&text).is_err());
        let mut v = Vocabulary::bundled().clone();
        v.words[0].push(1.0);
        let text = serde_json::to_string(&v).expect("json");
        assert!(Vocabulary::from_json(&text).is_err());
    }

    fn scene(seed: u64) -> PointCloud {
        generate(&SynthOptions::varied(seed), seed)
            .to_cloud()
            .expect("cloud")
    }

    /// Words are computed in the map's own normalised frame, so moving the map by a Sim(3)
    /// leaves them nearly unchanged, while another scene's words differ.
    #[test]
    fn words_are_frame_invariant_and_tell_scenes_apart() {
        let v = Vocabulary::bundled();
        let a = scene(1);
        let moved = a.transformed(&Sim3::new(
            3.5,
            Rotation3::from_euler_angles(0.4, -1.1, 2.0),
            Vector3::new(5.0, -2.0, 9.0),
        ));
        let wa = v.describe(&a).expect("a");
        let wm = v.describe(&moved).expect("moved");
        let wb = v.describe(&scene(2)).expect("b");
        let same = v.similarity(&wa, &wm);
        let other = v.similarity(&wa, &wb);
        assert!(same > 0.9, "same scene moved: {same}");
        assert!(other < same - 0.1, "other {other} vs same {same}");
    }

    #[test]
    fn the_index_ranks_like_the_similarity_and_forgets_removed_maps() {
        let v = Vocabulary::bundled();
        let words: Vec<PlaceWords> = (1..=5)
            .map(|s| v.describe(&scene(s)).expect("words"))
            .collect();
        let mut index = WordIndex::new();
        for (k, w) in words.iter().enumerate() {
            index.insert(k as u64 * 10, w, v);
        }
        let hits = index.query(&words[2], v, 3);
        assert_eq!(hits[0].0, 20);
        assert!((hits[0].1 - 1.0).abs() < 1e-4, "{hits:?}");
        for (key, score) in &hits {
            let s = v.similarity(&words[2], &words[(*key / 10) as usize]);
            assert!((s - score).abs() < 1e-4, "{key}: {s} vs {score}");
        }
        index.remove(20);
        assert_eq!(index.len(), 4);
        assert!(index.query(&words[2], v, 5).iter().all(|(k, _)| *k != 20));
    }

    #[test]
    fn kmeans_finds_separated_clusters() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let docs: Vec<Vec<Descriptor>> = (0..3)
            .map(|c| {
                (0..50)
                    .map(|_| {
                        let mut d = [0.0f32; FPFH_DIM];
                        d[c * 5] = 100.0 + rng.random_range(-1.0..1.0);
                        d
                    })
                    .collect()
            })
            .collect();
        let v =
            Vocabulary::train(RetrievalOptions::default(), &docs, 3, 5, 1000, 0).expect("train");
        let ids: Vec<u32> = docs
            .iter()
            .map(|d| v.nearest(&d[0]).expect("word"))
            .collect();
        assert_eq!(
            ids.iter().collect::<std::collections::BTreeSet<_>>().len(),
            3
        );
        // Each word is in exactly one of the three documents.
        let expected = (4.0f32 / 2.0).ln();
        assert!(
            v.idf.iter().all(|x| (x - expected).abs() < 1e-6),
            "{:?}",
            v.idf
        );
    }
}
