//! `colabsfm dataset vocabulary` (train the place-retrieval words on device cuts of some
//! scenes) and `colabsfm bench retrieval` (how often a new map's overlapping partners are
//! among its candidates when the tenant holds many maps of other places: the global
//! descriptor alone, the word index, the two fused, and the server's own candidate choice,
//! in the same run).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use model::dataset::fleet::{self, FleetMap, FleetOptions};
use model::dataset::synth::{self, SynthOptions};
use model::merge::descriptor::GlobalDescriptor;
use model::merge::policy::{self, CandidateOptions};
use model::merge::retrieval::{
    fused_distance, local_features, RetrievalOptions, Vocabulary, WordIndex,
};
use model::sfm::formats::colmap;
use model::sfm::Reconstruction;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;

use super::Failure;

#[derive(Debug, clap::Args)]
pub struct VocabularyArgs {
    /// COLMAP model folders the training maps are cut from.
    #[arg(long, num_args = 1.., required = true)]
    pub scenes: Vec<PathBuf>,
    /// Output file (JSON).
    #[arg(long)]
    pub out: PathBuf,
    /// Words (k-means centroids).
    #[arg(long, default_value_t = 1024)]
    pub words: usize,
    /// Rounds of device cuts per scene (each round a new set of sessions).
    #[arg(long, default_value_t = 3)]
    pub rounds: u64,
    /// Lloyd iterations.
    #[arg(long, default_value_t = 15)]
    pub iterations: usize,
    /// Features k-means is trained on, at most.
    #[arg(long, default_value_t = 60_000)]
    pub max_features: usize,
    /// FPFH radius in normalised units.
    #[arg(long, default_value_t = RetrievalOptions::default().feature_radius)]
    pub feature_radius: f64,
    /// Keypoints described per map.
    #[arg(long, default_value_t = RetrievalOptions::default().keypoints)]
    pub keypoints: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

fn read_scenes(dirs: &[PathBuf]) -> Result<Vec<(String, Reconstruction)>, Failure> {
    dirs.iter()
        .map(|dir| {
            let rec = colmap::read_model(dir)
                .map_err(|e| Failure::input(format!("{}: {e}", dir.display())))?;
            Ok((super::dataset::scene_name(dir), rec))
        })
        .collect()
}

/// Cuts `place` into device maps with one round of sessions per seed.
fn cut(
    rec: &Reconstruction,
    place: &str,
    maps_per_place: usize,
    seed: u64,
) -> Result<Vec<FleetMap>, Failure> {
    let opts = FleetOptions {
        maps_per_place,
        seed,
        ..FleetOptions::default()
    };
    fleet::make_fleet(rec, place, &opts).map_err(|e| Failure::input(format!("place {place}: {e}")))
}

pub fn vocabulary(args: VocabularyArgs) -> Result<ExitCode, Failure> {
    let options = RetrievalOptions {
        feature_radius: args.feature_radius,
        keypoints: args.keypoints,
        ..RetrievalOptions::default()
    };
    let mut documents = Vec::new();
    for (name, rec) in read_scenes(&args.scenes)? {
        let mut maps = 0;
        for round in 0..args.rounds {
            let cut = cut(&rec, &name, 1000, args.seed.wrapping_mul(1000) + round)?;
            maps += cut.len();
            let docs: Vec<_> = cut
                .par_iter()
                .filter_map(|m| {
                    let cloud = m.reconstruction.to_cloud().ok()?;
                    local_features(&cloud, &options).ok()
                })
                .collect();
            documents.extend(docs);
        }
        println!("{name}: {maps} map(s)");
    }
    let features: usize = documents.iter().map(Vec::len).sum();
    let vocabulary = Vocabulary::train(
        options,
        &documents,
        args.words,
        args.iterations,
        args.max_features,
        args.seed,
    )
    .map_err(|e| Failure::input(e.to_string()))?;
    let text = serde_json::to_string(&vocabulary)
        .map_err(|e| Failure::runtime(format!("cannot serialise the vocabulary: {e}")))?;
    std::fs::write(&args.out, text + "\n")
        .map_err(|e| Failure::runtime(format!("{}: {e}", args.out.display())))?;
    println!(
        "wrote {} words from {} maps ({features} features) to {}",
        vocabulary.len(),
        documents.len(),
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, clap::Args)]
pub struct RetrievalBenchArgs {
    /// Places of the query fleet (COLMAP model folders), each cut into `--maps-per-place`
    /// maps as `dataset fleet` does.
    #[arg(long, num_args = 1.., required = true)]
    pub queries: Vec<PathBuf>,
    /// Places the distractor maps are cut from (round after round of sessions), never a query
    /// place.
    #[arg(long, num_args = 1..)]
    pub distractors: Vec<PathBuf>,
    /// Also this many generated places as distractors (`dataset synth --vary`).
    #[arg(long, default_value_t = 0)]
    pub synth: usize,
    /// Stored maps to measure at (the query fleet included).
    #[arg(long, value_delimiter = ',', default_values_t = [100, 1000])]
    pub sizes: Vec<usize>,
    /// Maps per query place.
    #[arg(long, default_value_t = 6)]
    pub maps_per_place: usize,
    /// Seed of the first query fleet's cut (the distractors use other seeds).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Query fleets, cut with seeds SEED..SEED + N; the recall is over all of their pairs.
    #[arg(long, default_value_t = 1)]
    pub query_seeds: u64,
    /// Pairs overlapping by at least this much are partners.
    #[arg(long, default_value_t = 0.3)]
    pub min_overlap: f64,
    /// Vocabulary file (default: the bundled one).
    #[arg(long)]
    pub vocabulary: Option<PathBuf>,
}

/// The maps' descriptors with `vocabulary`'s words (maps without words left out).
fn describe(maps: &[FleetMap], vocabulary: &Vocabulary) -> Vec<GlobalDescriptor> {
    maps.par_iter()
        .filter_map(|m| {
            let cloud = m.reconstruction.to_cloud().ok()?;
            let d = GlobalDescriptor::compute_with(&cloud, vocabulary);
            (!d.words.is_empty()).then_some(d)
        })
        .collect()
}

/// Candidate selection under test: the `k` best database maps for query `q` (never `q`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Selector {
    /// Today's global descriptor, by scan (`merge::descriptor`).
    Descriptor,
    /// The word index (`merge::retrieval`).
    Words,
    /// The word index's best [`FUSE_POOL`], re-ranked by [`fused_distance`] (what the
    /// server's candidate choice ranks by).
    Fused,
    /// What the server runs: [`policy::candidates`] over every stored map (a scan of the
    /// cached descriptors, the fused ranking).
    Server,
}

const FUSE_POOL: usize = 200;

impl Selector {
    const ALL: [Selector; 4] = [
        Selector::Descriptor,
        Selector::Words,
        Selector::Fused,
        Selector::Server,
    ];

    fn name(self) -> &'static str {
        match self {
            Selector::Descriptor => "global descriptor (scan)",
            Selector::Words => "words (inverted index)",
            Selector::Fused => "words + global descriptor",
            Selector::Server => "server (policy::candidates)",
        }
    }
}

/// Recall counts of one selector at one size.
#[derive(Default)]
struct Tally {
    pairs: usize,
    hits: [usize; 3],
    queries: usize,
    placed: usize,
    ms: f64,
}

impl Tally {
    fn add(&mut self, o: Tally) {
        self.pairs += o.pairs;
        self.queries += o.queries;
        self.placed += o.placed;
        self.ms += o.ms;
        for (a, b) in self.hits.iter_mut().zip(o.hits) {
            *a += b;
        }
    }
}

/// One query fleet: its maps, described, and each map's partners (indices into `maps`).
struct QueryFleet {
    maps: Vec<GlobalDescriptor>,
    partners: BTreeMap<usize, Vec<usize>>,
}

/// The query places cut with `seed`, described, with their partner pairs.
fn query_fleet(
    args: &RetrievalBenchArgs,
    vocabulary: &Vocabulary,
    seed: u64,
) -> Result<QueryFleet, Failure> {
    let mut fleet_maps = Vec::new();
    for (name, rec) in read_scenes(&args.queries)? {
        fleet_maps.extend(cut(&rec, &name, args.maps_per_place, seed)?);
    }
    let truth = fleet::fleet_truth(&fleet_maps, FleetOptions::default().overlap_tau);
    let maps = describe(&fleet_maps, vocabulary);
    if maps.len() != fleet_maps.len() {
        return Err(Failure::runtime("a query map could not be described"));
    }
    let names: Vec<&str> = fleet_maps.iter().map(|m| m.truth.name.as_str()).collect();
    let mut partners: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for p in truth.pairs.iter().filter(|p| p.overlap >= args.min_overlap) {
        let (Some(a), Some(b)) = (
            names.iter().position(|n| *n == p.a),
            names.iter().position(|n| *n == p.b),
        ) else {
            continue;
        };
        partners.entry(a).or_default().push(b);
        partners.entry(b).or_default().push(a);
    }
    Ok(QueryFleet { maps, partners })
}

const KS: [usize; 3] = [1, 8, 16];

pub fn bench(args: RetrievalBenchArgs) -> Result<ExitCode, Failure> {
    let vocabulary = match &args.vocabulary {
        None => Vocabulary::bundled().clone(),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| Failure::input(format!("{}: {e}", p.display())))?;
            Vocabulary::from_json(&text)
                .map_err(|e| Failure::input(format!("{}: {e}", p.display())))?
        }
    };
    if vocabulary.is_empty() {
        return Err(Failure::input("the vocabulary has no words"));
    }
    let mut fleets = Vec::new();
    for k in 0..args.query_seeds.max(1) {
        fleets.push(query_fleet(&args, &vocabulary, args.seed.wrapping_add(k))?);
    }
    let fleet_len = fleets.iter().map(|f| f.maps.len()).max().unwrap_or(0);
    let largest = args.sizes.iter().copied().max().unwrap_or(0);
    let pool = distractors(&args, &vocabulary, largest.saturating_sub(fleet_len))?;
    println!(
        "query fleets: {} of {} places (seeds {}..{}), {} maps, {} partner pairs (overlap >= {}); distractor pool: {} maps; vocabulary: {} words",
        fleets.len(),
        args.queries.len(),
        args.seed,
        args.seed + fleets.len() as u64,
        fleets.iter().map(|f| f.maps.len()).sum::<usize>(),
        fleets.iter().map(|f| f.partners.values().map(Vec::len).sum::<usize>()).sum::<usize>() / 2,
        args.min_overlap,
        pool.len(),
        vocabulary.len()
    );
    println!(
        "{:>7}  {:<28} {:>9} {:>9} {:>9} {:>10} {:>10}",
        "stored", "candidates by", "recall@1", "recall@8", "recall@16", "placed@16", "ms/query"
    );
    for &size in &args.sizes {
        for selector in Selector::ALL {
            let mut t = Tally::default();
            for fleet in &fleets {
                let db: Vec<&GlobalDescriptor> = fleet
                    .maps
                    .iter()
                    .chain(pool.iter().take(size.saturating_sub(fleet.maps.len())))
                    .collect();
                t.add(measure(
                    selector,
                    &db,
                    fleet.maps.len(),
                    &fleet.partners,
                    &vocabulary,
                ));
            }
            let pct = |h: usize| 100.0 * h as f64 / t.pairs.max(1) as f64;
            println!(
                "{:>7}  {:<28} {:>8.1}% {:>8.1}% {:>8.1}% {:>9.1}% {:>10.3}",
                size.max(fleet_len),
                selector.name(),
                pct(t.hits[0]),
                pct(t.hits[1]),
                pct(t.hits[2]),
                100.0 * t.placed as f64 / t.queries.max(1) as f64,
                t.ms / t.queries.max(1) as f64
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Recall of `selector` over every query map (the first `queries` of `db`) with partners.
fn measure(
    selector: Selector,
    db: &[&GlobalDescriptor],
    queries: usize,
    partners: &BTreeMap<usize, Vec<usize>>,
    vocabulary: &Vocabulary,
) -> Tally {
    let k_max = KS[KS.len() - 1];
    let index = matches!(selector, Selector::Words | Selector::Fused).then(|| {
        let mut index = WordIndex::new();
        for (i, d) in db.iter().enumerate() {
            index.insert(i as u64, &d.words, vocabulary);
        }
        index
    });
    let mut t = Tally::default();
    for q in 0..queries {
        let Some(mine) = partners.get(&q) else {
            continue;
        };
        let start = Instant::now();
        let ranked: Vec<usize> = match &index {
            Some(index) if selector == Selector::Fused => {
                let mut by: Vec<(f64, usize)> = index
                    .query(&db[q].words, vocabulary, FUSE_POOL)
                    .into_iter()
                    .map(|(k, _)| k as usize)
                    .filter(|&i| i != q)
                    .map(|i| {
                        // Not `word_similarity`: its cached vectors would then be warm for the
                        // server row, whose time includes computing them.
                        let s = vocabulary.similarity(&db[q].words, &db[i].words);
                        (fused_distance(db[q].distance(db[i]), s), i)
                    })
                    .collect();
                by.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                by.into_iter().take(k_max).map(|(_, i)| i).collect()
            }
            Some(index) => index
                .query(&db[q].words, vocabulary, k_max + 1)
                .into_iter()
                .map(|(k, _)| k as usize)
                .filter(|&i| i != q)
                .take(k_max)
                .collect(),
            None if selector == Selector::Server => {
                let others: Vec<usize> = (0..db.len()).filter(|&i| i != q).collect();
                let refs: Vec<&GlobalDescriptor> = others.iter().map(|&i| db[i]).collect();
                let opts = CandidateOptions {
                    all_candidates_up_to: 0,
                    top_k: k_max,
                    ..CandidateOptions::default()
                };
                policy::candidates(db[q], &refs, &opts)
                    .into_iter()
                    .map(|k| others[k])
                    .collect()
            }
            None => {
                let mut by: Vec<(f64, usize)> = db
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i != q)
                    .map(|(i, d)| (db[q].distance(d), i))
                    .collect();
                by.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                by.into_iter().take(k_max).map(|(_, i)| i).collect()
            }
        };
        t.ms += start.elapsed().as_secs_f64() * 1e3;
        t.queries += 1;
        t.pairs += mine.len();
        for (slot, &k) in KS.iter().enumerate() {
            t.hits[slot] += mine
                .iter()
                .filter(|p| ranked[..k.min(ranked.len())].contains(p))
                .count();
        }
        if mine.iter().any(|p| ranked.contains(p)) {
            t.placed += 1;
        }
    }
    t
}

/// At least `needed` distractor maps, in random order: rounds of sessions of each distractor
/// place (and generated places) until there are enough.
fn distractors(
    args: &RetrievalBenchArgs,
    vocabulary: &Vocabulary,
    needed: usize,
) -> Result<Vec<GlobalDescriptor>, Failure> {
    let mut places = read_scenes(&args.distractors)?;
    for i in 0..args.synth {
        let seed = args.seed.wrapping_add(5000 + i as u64);
        places.push((
            format!("synth_{i:04}"),
            synth::generate(&SynthOptions::varied(seed), seed),
        ));
    }
    if places.is_empty() {
        return Ok(Vec::new());
    }
    let query_places: Vec<String> = args
        .queries
        .iter()
        .map(|d| super::dataset::scene_name(d))
        .collect();
    if let Some((name, _)) = places.iter().find(|(n, _)| query_places.contains(n)) {
        return Err(Failure::input(format!(
            "{name} is both a query and a distractor place"
        )));
    }
    let mut pool = Vec::new();
    let mut round = 0u64;
    while pool.len() < needed {
        let before = pool.len();
        for (name, rec) in &places {
            let seed = args.seed.wrapping_mul(1000).wrapping_add(1 + round);
            pool.extend(describe(&cut(rec, name, 1000, seed)?, vocabulary));
        }
        round += 1;
        if pool.len() == before {
            return Err(Failure::input("the distractor places give no maps"));
        }
        eprintln!("distractors: {} maps after {round} round(s)", pool.len());
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed ^ 0xd157);
    pool.shuffle(&mut rng);
    pool.truncate(needed);
    Ok(pool)
}
