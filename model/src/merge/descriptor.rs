//! A rotation-, translation- and scale-invariant global descriptor of a map, used to pick
//! automatic-merge candidates when a tenant holds many maps.
//!
//! Three normalised histograms, each invariant to rotation, translation and uniform scale:
//! - `local`: local shape, a 6×6 histogram of (linearity, planarity) of the 16-neighbour
//!   covariance eigenvalues at ~600 sampled points (crop-insensitive: it describes surfaces);
//! - `d2`: distances between random point pairs over their median (Osada et al.'s D2);
//! - `radial`: distances to the coordinate-wise median centroid over their median.
//!
//! Distance: `L1(local) + 0.25·(L1(d2) + L1(radial))`. The descriptor also carries the map's
//! bag of local geometric words ([`crate::merge::retrieval`]), which is what tells places apart
//! once a tenant holds hundreds of maps; candidates are ranked by
//! [`crate::merge::retrieval::fused_distance`] of the two. Its recall is checked by the test
//! `candidates_of_moved_crops_include_their_partner` (16 maps = 8 synthetic scenes × 2 crops of
//! 70 % along x with 40 % overlap, each crop moved by a Sim(3)) and printed per part by the
//! ignored `measure_recall`. Below `merge.all_candidates_up_to` maps every map is a candidate,
//! so the descriptor only matters for tenants with many maps. The stored JSON also keeps the map's centroid and RMS radius (map
//! units), which the graph uses for its residuals.

use crate::geometry::cloud::PointCloud;
use crate::merge::retrieval::{PlaceWords, Vocabulary};
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

const D2_BINS: usize = 32;
const RADIAL_BINS: usize = 16;
/// Histogram range in medians.
const RANGE: f64 = 4.0;
const PAIRS: usize = 20_000;
const LOCAL_BINS: usize = 6;
const LOCAL_SAMPLES: usize = 600;
const LOCAL_K: usize = 16;

/// Histogram of local shape (linearity, planarity) over a sample of points.
fn local_shape(pts: &[Point3<f64>]) -> Vec<f64> {
    let mut h = vec![0.0; LOCAL_BINS * LOCAL_BINS];
    if pts.len() <= LOCAL_K {
        return h;
    }
    let index = crate::geometry::spatial::KdIndex::new(pts);
    let step = (pts.len() / LOCAL_SAMPLES).max(1);
    let mut count = 0.0;
    for p in pts.iter().step_by(step) {
        let nb = index.knn(p, LOCAL_K);
        let n = nb.len() as f64;
        let mean = nb
            .iter()
            .fold(nalgebra::Vector3::zeros(), |a, q| a + pts[q.index].coords)
            / n;
        let cov = nb.iter().fold(nalgebra::Matrix3::zeros(), |a, q| {
            let d = pts[q.index].coords - mean;
            a + d * d.transpose()
        }) / n;
        let mut ev: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
        ev.sort_by(|a, b| b.total_cmp(a));
        if ev[0].is_nan() || ev[0] <= 0.0 {
            continue;
        }
        let lin = (ev[0] - ev[1]) / ev[0];
        let pla = (ev[1] - ev[2]) / ev[0];
        let bin = |v: f64| ((v.clamp(0.0, 1.0) * LOCAL_BINS as f64) as usize).min(LOCAL_BINS - 1);
        h[bin(lin) * LOCAL_BINS + bin(pla)] += 1.0;
        count += 1.0;
    }
    if count > 0.0 {
        h.iter_mut().for_each(|x| *x /= count);
    }
    h
}

/// The descriptor and the map statistics stored with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GlobalDescriptor {
    /// Mean of the points (map frame).
    pub centroid: [f64; 3],
    /// RMS distance from `centroid` (map units).
    pub radius: f64,
    pub d2: Vec<f64>,
    pub radial: Vec<f64>,
    /// 2-D histogram (row-major, LOCAL_BINS²) of local linearity × planarity from the
    /// eigenvalues of each sampled point's k-neighbourhood covariance.
    #[serde(default)]
    pub local: Vec<f64>,
    /// The map's bag of words under the vocabulary named by `vocabulary` (empty for maps
    /// described before words existed, or, under a vocabulary, when the map could not be
    /// prepared).
    #[serde(default, skip_serializing_if = "PlaceWords::is_empty")]
    pub words: PlaceWords,
    /// [`Vocabulary::fingerprint`] of the vocabulary `words` were counted with; words of
    /// another vocabulary are not compared.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vocabulary: Option<String>,
    /// `words`' unit TF-IDF vector ([`Vocabulary::weights`]), computed on first use by
    /// [`GlobalDescriptor::weights_under`] (candidate choice ranks thousands of stored maps
    /// per upload); not serialised.
    #[serde(skip)]
    weights: WeightsCache,
}

/// The cached word vector of a [`GlobalDescriptor`]: derived from its words, so it takes no
/// part in comparing two descriptors.
#[derive(Debug, Clone, Default)]
struct WeightsCache(std::sync::OnceLock<Vec<(u32, f32)>>);

impl PartialEq for WeightsCache {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

fn histogram(values: &[f64], scale: f64, bins: usize) -> Vec<f64> {
    let mut h = vec![0.0; bins];
    if values.is_empty() || scale.is_nan() || scale <= 0.0 {
        return h;
    }
    for v in values {
        let b = ((v / scale) / RANGE * bins as f64).floor();
        let b = if b.is_finite() {
            (b.max(0.0) as usize).min(bins - 1)
        } else {
            bins - 1
        };
        h[b] += 1.0;
    }
    let total = values.len() as f64;
    h.iter_mut().for_each(|x| *x /= total);
    h
}

impl GlobalDescriptor {
    /// Computes the descriptor with the bundled vocabulary's words (deterministic).
    pub fn compute(cloud: &PointCloud) -> Self {
        Self::compute_with(cloud, Vocabulary::bundled())
    }

    /// Computes the descriptor with `vocabulary`'s words (deterministic: fixed seeds).
    pub fn compute_with(cloud: &PointCloud, vocabulary: &Vocabulary) -> Self {
        let words = match vocabulary.is_empty() {
            true => PlaceWords::default(),
            false => vocabulary.describe(cloud).unwrap_or_default(),
        };
        let pts = cloud.points();
        let n = pts.len().max(1) as f64;
        let mean = pts
            .iter()
            .fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords)
            / n;
        let radius = (pts
            .iter()
            .map(|p| (p.coords - mean).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt();
        let robust = {
            let mut c = [0.0; 3];
            for (k, ck) in c.iter_mut().enumerate() {
                let mut v: Vec<f64> = pts.iter().map(|p| p[k]).collect();
                *ck = median(&mut v);
            }
            Point3::from(c)
        };
        let mut radial: Vec<f64> = pts.iter().map(|p| (p - robust).norm()).collect();
        let mut sorted = radial.clone();
        let r_med = median(&mut sorted);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
        let mut d2: Vec<f64> = Vec::with_capacity(PAIRS);
        if pts.len() >= 2 {
            for _ in 0..PAIRS {
                let a = rng.random_range(0..pts.len());
                let b = rng.random_range(0..pts.len());
                if a != b {
                    d2.push((pts[a] - pts[b]).norm());
                }
            }
        }
        let mut sorted = d2.clone();
        let d_med = median(&mut sorted);
        radial.retain(|v| v.is_finite());
        Self {
            centroid: [mean.x, mean.y, mean.z],
            radius: if radius > 0.0 { radius } else { 1.0 },
            d2: histogram(&d2, d_med, D2_BINS),
            radial: histogram(&radial, r_med, RADIAL_BINS),
            local: local_shape(pts),
            vocabulary: (!vocabulary.is_empty()).then(|| vocabulary.fingerprint().to_string()),
            words,
            weights: WeightsCache::default(),
        }
    }

    /// The words' unit TF-IDF vector, when they were counted with `vocabulary` (computed
    /// once per descriptor).
    pub fn weights_under(&self, vocabulary: &Vocabulary) -> Option<&[(u32, f32)]> {
        let words = self.words_under(vocabulary)?;
        Some(self.weights.0.get_or_init(|| vocabulary.weights(words)))
    }

    /// Cosine similarity of the two maps' words under `vocabulary` (0 when either has none
    /// under it).
    pub fn word_similarity(&self, other: &Self, vocabulary: &Vocabulary) -> f32 {
        match (
            self.weights_under(vocabulary),
            other.weights_under(vocabulary),
        ) {
            (Some(a), Some(b)) => crate::merge::retrieval::dot(a, b),
            _ => 0.0,
        }
    }

    /// The words, when they were counted with `vocabulary`.
    pub fn words_under(&self, vocabulary: &Vocabulary) -> Option<&PlaceWords> {
        (self.vocabulary.as_deref() == Some(vocabulary.fingerprint())).then_some(&self.words)
    }

    /// L1 distance between descriptors (0 = identical shape distributions, at most 4).
    pub fn distance(&self, other: &Self) -> f64 {
        let [d2, radial, local] = self.part_distances(other);
        local + 0.25 * (d2 + radial)
    }

    /// Distances of the three parts separately (d2, radial, local), for measurements.
    pub fn part_distances(&self, other: &Self) -> [f64; 3] {
        let l1 = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f64>();
        [
            l1(&self.d2, &other.d2),
            l1(&self.radial, &other.radial),
            l1(&self.local, &other.local),
        ]
    }

    pub fn centroid(&self) -> Point3<f64> {
        Point3::from(self.centroid)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Sim3;
    use nalgebra::{Rotation3, Vector3};

    fn cloud(seed: u64, stretch: f64) -> PointCloud {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let p: Vec<_> = (0..3000)
            .map(|_| {
                Point3::new(
                    rng.random_range(-1.0..1.0) * stretch,
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.2..0.2),
                )
            })
            .collect();
        PointCloud::without_viewpoints(p).unwrap()
    }

    #[test]
    fn invariant_to_similarity_and_discriminative() {
        let a = cloud(1, 4.0);
        let t = Sim3::new(
            3.0,
            Rotation3::from_euler_angles(0.5, 1.0, -2.0),
            Vector3::new(10.0, -3.0, 2.0),
        );
        let da = GlobalDescriptor::compute(&a);
        let db = GlobalDescriptor::compute(&a.transformed(&t));
        let dc = GlobalDescriptor::compute(&cloud(2, 1.0));
        assert!(da.distance(&db) < 0.05, "{}", da.distance(&db));
        assert!(
            da.distance(&dc) > 4.0 * da.distance(&db).max(0.01),
            "{}",
            da.distance(&dc)
        );
        assert!((db.radius / da.radius - 3.0).abs() < 1e-9);
    }
}

/// Recall of candidate selection on synthetic data: maps are spatial crops of different scenes;
/// a query's candidates are its top-K by descriptor distance; recall@K = fraction of queries
/// whose overlapping partner (the other crop of the same scene) is among them.
#[cfg(test)]
mod recall {
    use super::*;
    use crate::dataset::synth::{generate, Layout, SynthOptions};
    use crate::Sim3;
    use nalgebra::{Rotation3, Vector3};

    fn crops(seed: u64, layout: Layout) -> [PointCloud; 2] {
        let opts = SynthOptions {
            layout,
            ..SynthOptions::small()
        };
        let cloud = generate(&opts, seed).to_cloud().expect("scene");
        let mut idx: Vec<usize> = (0..cloud.len()).collect();
        idx.sort_by(|&a, &b| cloud.points()[a].x.total_cmp(&cloud.points()[b].x));
        let n = idx.len();
        let t = Sim3::new(
            1.0 + seed as f64 * 0.1,
            Rotation3::from_euler_angles(seed as f64, 0.5, -1.0),
            Vector3::new(3.0, 1.0, seed as f64),
        );
        let mut a = idx[..n * 7 / 10].to_vec();
        let mut b = idx[n * 3 / 10..].to_vec();
        a.sort_unstable();
        b.sort_unstable();
        [cloud.select(&a), cloud.select(&b).transformed(&t)]
    }

    pub fn recall_at(k: usize) -> (f64, usize) {
        recall_with(k, |a, b| a.distance(b))
    }

    pub fn recall_with(
        k: usize,
        dist: impl Fn(&GlobalDescriptor, &GlobalDescriptor) -> f64,
    ) -> (f64, usize) {
        recall_over(4, k, dist)
    }

    /// recall@k over `2 · seeds · 2` maps: two crops of a Loop and a Street scene per seed.
    pub fn recall_over(
        seeds: u64,
        k: usize,
        dist: impl Fn(&GlobalDescriptor, &GlobalDescriptor) -> f64,
    ) -> (f64, usize) {
        let mut maps = Vec::new();
        for seed in 1..=seeds {
            for layout in [Layout::Loop, Layout::Street] {
                let [a, b] = crops(seed, layout);
                let scene = maps.len() / 2;
                maps.push((scene, GlobalDescriptor::compute(&a)));
                maps.push((scene, GlobalDescriptor::compute(&b)));
            }
        }
        let mut hits = 0;
        for (i, (scene, d)) in maps.iter().enumerate() {
            let mut others: Vec<(f64, usize)> = maps
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, (s, o))| (dist(d, o), *s))
                .collect();
            others.sort_by(|a, b| a.0.total_cmp(&b.0));
            if others.iter().take(k).any(|(_, s)| s == scene) {
                hits += 1;
            }
        }
        (hits as f64 / maps.len() as f64, maps.len())
    }

    /// Sixteen maps: two crops of each of eight generated scenes, each crop in its own Sim(3)
    /// frame. Its partner must be among a crop's nearest candidates for most crops.
    #[test]
    fn candidates_of_moved_crops_include_their_partner() {
        let (r4, n) = recall_at(4);
        assert_eq!(n, 16);
        assert!(r4 >= RECALL_AT_4, "recall@4 {r4:.3} over {n} maps");
    }

    /// The ranking candidate choice uses ([`crate::merge::policy::candidates`]): the global
    /// distance fused with the bundled vocabulary's word similarity.
    fn fused(a: &GlobalDescriptor, b: &GlobalDescriptor) -> f64 {
        let s = a.word_similarity(b, Vocabulary::bundled());
        crate::merge::retrieval::fused_distance(a.distance(b), s)
    }

    /// The words find partners the global descriptor alone misses: over 100 maps (two crops of
    /// fifty generated scenes, each crop moved by a Sim(3)), recall@8 (`merge.top_k`) of the
    /// fused ranking against the global distance alone.
    #[test]
    fn words_find_partners_the_global_descriptor_misses() {
        let (global, n) = recall_over(25, 8, |a, b| a.distance(b));
        let (fused, _) = recall_over(25, 8, fused);
        assert_eq!(n, 100);
        assert!(
            fused >= FUSED_RECALL_AT_8 && fused >= global + 0.1,
            "fused recall@8 {fused:.3}, global {global:.3}"
        );
    }

    /// The fused recall@8 on [`words_find_partners_the_global_descriptor_misses`]'s maps
    /// (measured 0.55; the global distance alone 0.32).
    const FUSED_RECALL_AT_8: f64 = 0.5;

    /// The recall@4 the descriptor reaches on [`recall_at`]'s maps (12 of 16 crops measured;
    /// lower means candidate retrieval regressed).
    const RECALL_AT_4: f64 = 0.75;

    #[test]
    #[ignore = "prints recall@1/2/4 per descriptor part; run: cargo test -p colabsfm-model --lib measure_recall -- --ignored --nocapture"]
    fn measure_recall() {
        for k in [1, 2, 4] {
            let (r, n) = recall_at(k);
            println!(
                "descriptor recall@{k} over {n} maps (8 scenes x 2 crops, 15 candidates): {r:.3}"
            );
            for (part, name) in ["d2", "radial", "local"].iter().enumerate() {
                let (r, _) = recall_with(k, |a, b| a.part_distances(b)[part]);
                println!("  {name} alone: {r:.3}");
            }
        }
    }

    /// Candidate retrieval as the tenant grows: recall@8 (`merge.top_k`) and @16 at 16, 100 and
    /// 1 000 stored maps.
    #[test]
    #[ignore = "minutes in release; run: cargo test --release -p colabsfm-model --lib recall_at_scale -- --ignored --nocapture"]
    fn recall_at_scale() {
        for seeds in [4u64, 25, 250] {
            for k in [8, 16] {
                let (r, n) = recall_over(seeds, k, |a, b| a.distance(b));
                println!("descriptor recall@{k} over {n} maps: {r:.3}");
            }
        }
    }
}
