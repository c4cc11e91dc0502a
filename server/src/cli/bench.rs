//! `colabsfm bench --pairs DIR`: run a method over a pair folder (or score an external
//! baseline's transforms) and print per-scene and overall IR, FMR, RR, errors and time per pair.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use model::dataset::{self, PairOnDisk};
use model::eval::bench::{self, PairOutcome, Row};
use model::eval::metrics;
use model::eval::metrics::PairMetrics;
use model::registration::method::Method;
use model::registration::prepare::{normalised_transform, pair_units, robust_scale};
use model::{PointCloud, Sim3};
use nalgebra::Matrix4;
use serde::Deserialize;
use serde_json::json;

use super::register::parse_options;
use super::{load_map, progress, Failure, NetworkArgs};

/// `colabsfm bench --pairs DIR …` or `colabsfm bench fleet …`.
#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct BenchCli {
    #[command(subcommand)]
    pub command: Option<BenchCommand>,
    #[command(flatten)]
    pub pairs: BenchArgs,
}

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Merge a fleet (`dataset fleet`) in random upload orders through the server's merge
    /// policy, in-process, and print pair recall, wrong-pose pairs, false merges, components.
    Fleet(Box<super::fleet::FleetBenchArgs>),
    /// Bytes per point, encode/decode time and error of the store's geometry codec, per map.
    Codec(super::codec::CodecBenchArgs),
    /// Where the network's correspondences fail, against each pair's ground truth: partner
    /// distances, coarse superpoint precision against chance, fine inlier ratio at several τ.
    Diagnose(Box<super::diagnose::DiagnoseArgs>),
    /// Candidate retrieval at scale: recall@1/8/16 of a query fleet's partners among N stored
    /// maps (distractors of other places), today's global descriptor beside the word index.
    Retrieval(Box<super::retrieval::RetrievalBenchArgs>),
    /// What a new upload costs on its way to the graph in a tenant of many maps: store,
    /// candidates, rows and the graph update, incremental beside a whole rebuild, in one run.
    Graph(super::graph::GraphBenchArgs),
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Pair folder written by `colabsfm dataset make|synth`.
    #[arg(long, required = true)]
    pub pairs: Option<PathBuf>,
    /// Method: auto (the loaded model's default_method, else fpfh), fpfh, network, hybrid.
    #[arg(long, default_value = "auto")]
    pub method: Method,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Repeat the whole run with seeds 0..RUNS (RANSAC is random) and report the mean.
    #[arg(long, default_value_t = 1)]
    pub runs: u64,
    /// Score transforms written by an external baseline (benchmarks/open3d_baseline.py) instead
    /// of running a method.
    #[arg(long)]
    pub external: Option<PathBuf>,
    /// Skip the ICP refinement.
    #[arg(long)]
    pub no_icp: bool,
    /// Maximum points per cloud after subsampling.
    #[arg(long, default_value_t = 30_000)]
    pub max_points: usize,
    /// Pipeline options as JSON merged over the defaults (as for `register --options`).
    #[arg(long)]
    pub options: Option<String>,
    /// Print JSON (rows per run and their mean) instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Also write that JSON to this file (the tables are still printed).
    #[arg(long)]
    pub json_out: Option<PathBuf>,
}

/// One pair loaded once for all runs.
struct Loaded {
    pair: PairOnDisk,
    source: PointCloud,
    target: PointCloud,
}

#[derive(Deserialize)]
struct External {
    method: String,
    runs: Vec<BTreeMap<String, ExternalPair>>,
}

#[derive(Deserialize)]
struct ExternalPair {
    /// `None` when the baseline produced no (finite) transform.
    matrix: Option<[[f64; 4]; 4]>,
    runtime_ms: f64,
}

pub fn run(cli: BenchCli) -> Result<ExitCode, Failure> {
    match cli.command {
        Some(BenchCommand::Fleet(args)) => super::fleet::bench(*args),
        Some(BenchCommand::Codec(args)) => super::codec::bench(args),
        Some(BenchCommand::Diagnose(args)) => super::diagnose::run(*args),
        Some(BenchCommand::Retrieval(args)) => super::retrieval::bench(*args),
        Some(BenchCommand::Graph(args)) => super::graph::bench(args),
        None => run_pairs(cli.pairs),
    }
}

fn run_pairs(args: BenchArgs) -> Result<ExitCode, Failure> {
    let dir = args
        .pairs
        .clone()
        .ok_or_else(|| Failure::input("--pairs DIR is required"))?;
    let pairs = read_pair_list(&dir)?;
    let loaded = pairs
        .into_iter()
        .map(|pair| {
            let source = load_map(&pair.source_dir)?;
            let target = load_map(&pair.target_dir)?;
            Ok(Loaded {
                pair,
                source,
                target,
            })
        })
        .collect::<Result<Vec<_>, Failure>>()?;

    let (label, runs) = match &args.external {
        Some(path) => score_external(path, &loaded)?,
        None => run_method(&args, &loaded)?,
    };
    let per_run: Vec<Vec<Row>> = runs.iter().map(|o| bench::summarise(o)).collect();
    let mean = mean_rows(&per_run);
    let doc = json!({ "method": label, "runs": per_run, "mean": mean });
    if let Some(path) = &args.json_out {
        std::fs::write(path, doc.to_string())
            .map_err(|e| Failure::runtime(format!("{}: {e}", path.display())))?;
    }
    if args.json {
        println!("{doc}");
    } else {
        let title = format!(
            "method {label}: {} pair(s), mean of {} run(s)",
            loaded.len(),
            per_run.len()
        );
        print!("{}", bench::render(&title, &mean));
        if per_run.len() > 1 {
            for (i, rows) in per_run.iter().enumerate() {
                let all: Vec<String> = rows
                    .iter()
                    .filter(|r| r.scene == "all")
                    .map(|r| {
                        format!(
                            "{} RR {:.1}%",
                            r.mode,
                            100.0 * r.summary.registration_recall
                        )
                    })
                    .collect();
                println!("  run {i}: {}", all.join(", "));
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The pairs a pair folder lists; none is an input error.
pub(super) fn read_pair_list(dir: &std::path::Path) -> Result<Vec<PairOnDisk>, Failure> {
    let pairs =
        dataset::read_pairs(dir).map_err(|e| Failure::input(format!("{}: {e}", dir.display())))?;
    if pairs.is_empty() {
        return Err(Failure::input(format!(
            "{}: no pairs listed",
            dir.display()
        )));
    }
    Ok(pairs)
}

/// Runs the method over every pair `args.runs` times; returns its label (the resolved method,
/// with the model name for the network) and the outcomes per run. Prints the median wall time
/// of every pipeline stage to stderr.
fn run_method(
    args: &BenchArgs,
    loaded: &[Loaded],
) -> Result<(String, Vec<Vec<PairOutcome>>), Failure> {
    let base = parse_options(args.options.as_deref())?;
    let mut registrar = args.network.registrar_for(args.method);
    let method = registrar
        .resolve(args.method)
        .map_err(|e| Failure::input(e.to_string()))?;
    let label = match registrar.network() {
        Some(n) if method.needs_network() => format!("{method} ({})", n.manifest().name),
        _ => method.to_string(),
    };
    let mut stages: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut runs = Vec::new();
    for seed in 0..args.runs.max(1) {
        let bar = progress(loaded.len() as u64, &format!("run {seed}"));
        let mut outcomes = Vec::new();
        for l in loaded {
            let mut opts = base.clone();
            opts.mode = l.pair.gt.mode;
            opts.method = args.method;
            opts.prepare.max_points = args.max_points;
            opts.prepare.seed = seed;
            opts.ransac.seed = seed;
            opts.icp.enabled = !args.no_icp;
            let t0 = Instant::now();
            let result = registrar.register_detailed(&l.source, &l.target, &opts);
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            if let Ok(d) = &result {
                for t in &d.registration.timings {
                    stages.entry(t.stage.clone()).or_default().push(t.ms);
                }
            }
            let gt = &l.pair.gt.target_from_source;
            let metrics = match result {
                Ok(d) => {
                    let gt_norm = normalised_transform(&d.source, &d.target, gt);
                    let ir = metrics::inlier_ratio(
                        d.source.cloud.points(),
                        d.target.cloud.points(),
                        &d.correspondences,
                        &gt_norm,
                        metrics::IR_TAU,
                    );
                    let (centroid, unit) = metrics::error_frame(&d.source, &d.target);
                    PairMetrics::new(
                        Some(&d.registration.target_from_source),
                        gt,
                        &centroid,
                        unit,
                        ir,
                        d.correspondences.len(),
                    )
                }
                Err(e) => {
                    tracing::info!(pair = %l.pair.name, "registration failed: {e}");
                    PairMetrics::failed(0.0, 0)
                }
            };
            let outcome = PairOutcome {
                pair: l.pair.name.clone(),
                scene: l.pair.gt.scene.clone(),
                mode: l.pair.gt.mode,
                metrics,
                has_correspondences: true,
                runtime_ms: ms,
            };
            outcomes.push(outcome);
            bar.inc(1);
        }
        bar.finish_and_clear();
        runs.push(outcomes);
    }
    if !args.json {
        let line: Vec<String> = stages
            .iter()
            .map(|(k, v)| format!("{k} {:.1}", model::eval::metrics::median(v.iter().copied())))
            .collect();
        eprintln!(
            "median ms per stage ({label}, successful pairs): {}",
            line.join(", ")
        );
    }
    Ok((label, runs))
}

/// Scores an external baseline's transforms with the same metrics (centroid and unit from the
/// same preparation as colabsfm's own runs).
fn score_external(
    path: &PathBuf,
    loaded: &[Loaded],
) -> Result<(String, Vec<Vec<PairOutcome>>), Failure> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Failure::input(format!("{}: {e}", path.display())))?;
    let ext: External = serde_json::from_str(&text)
        .map_err(|e| Failure::input(format!("{}: {e}", path.display())))?;
    // Only the robust centroid and unit matter here (they use every input point, as `prepare`
    // does), so no normals or subsampling are computed for an external method.
    let scale =
        |c: &PointCloud| robust_scale(c.points()).map_err(|e| Failure::input(e.to_string()));
    let mut frames = Vec::new();
    for l in loaded {
        let (s, t) = (scale(&l.source)?, scale(&l.target)?);
        let (_, unit) = pair_units(l.pair.gt.mode, s.unit, t.unit);
        frames.push((s.centroid, unit));
    }
    let mut runs = Vec::new();
    for run in &ext.runs {
        let outcomes = loaded
            .iter()
            .zip(&frames)
            .map(|(l, (centroid, unit))| {
                let p = &l.pair;
                let est = run
                    .get(&p.name)
                    .and_then(|e| e.matrix.as_ref())
                    .and_then(sim3_from_matrix);
                let ms = run.get(&p.name).map_or(0.0, |e| e.runtime_ms);
                PairOutcome {
                    pair: p.name.clone(),
                    scene: p.gt.scene.clone(),
                    mode: p.gt.mode,
                    metrics: PairMetrics::new(
                        est.as_ref(),
                        &p.gt.target_from_source,
                        centroid,
                        *unit,
                        0.0,
                        0,
                    ),
                    has_correspondences: false,
                    runtime_ms: ms,
                }
            })
            .collect();
        runs.push(outcomes);
    }
    Ok((ext.method, runs))
}

/// Decomposes a 4×4 `[[sR, t], [0, 1]]` into a Sim(3) (None when it is not one).
fn sim3_from_matrix(m: &[[f64; 4]; 4]) -> Option<Sim3> {
    let m = Matrix4::from_fn(|r, c| m[r][c]);
    let sr = m.fixed_view::<3, 3>(0, 0).into_owned();
    let det = sr.determinant();
    if !det.is_finite() || det <= 0.0 {
        return None;
    }
    let scale = det.cbrt();
    let rot = model::geometry::transform::nearest_rotation(&(sr / scale));
    let t = m.fixed_view::<3, 1>(0, 3).into_owned();
    let s = Sim3::new(scale, rot, t);
    s.is_valid().then_some(s)
}

/// Mean of each (mode, scene) row over runs (medians: the median of the runs' medians).
fn mean_rows(per_run: &[Vec<Row>]) -> Vec<Row> {
    let Some(first) = per_run.first() else {
        return Vec::new();
    };
    first
        .iter()
        .enumerate()
        .map(|(i, r0)| {
            let rows: Vec<&Row> = per_run.iter().filter_map(|rs| rs.get(i)).collect();
            let k = rows.len() as f64;
            let mean = |f: fn(&Row) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / k;
            let mid = |f: fn(&Row) -> f64| metrics::median(rows.iter().map(|r| f(r)));
            let mut summary = r0.summary;
            summary.mean_inlier_ratio = mean(|r| r.summary.mean_inlier_ratio);
            summary.feature_match_recall = mean(|r| r.summary.feature_match_recall);
            summary.registration_recall = mean(|r| r.summary.registration_recall);
            summary.median_rotation_error_deg = mid(|r| r.summary.median_rotation_error_deg);
            summary.median_translation_error = mid(|r| r.summary.median_translation_error);
            summary.median_scale_error = mid(|r| r.summary.median_scale_error);
            Row {
                summary,
                mean_ms_per_pair: mean(|r| r.mean_ms_per_pair),
                ..r0.clone()
            }
        })
        .collect()
}
