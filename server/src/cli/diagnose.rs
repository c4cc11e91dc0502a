//! `colabsfm bench diagnose --pairs DIR`: where the network's correspondences fail, measured
//! against each pair's ground truth ([`model::eval::diagnose`]): how close the two maps'
//! points come when placed right, how many coarse superpoint matches are correct against
//! chance, and the fine matches' inlier ratio at several τ, beside FPFH's on the same
//! preparation. Prints the mean per scene and over all pairs; `--json-out` keeps every pair.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use model::eval::diagnose::{diagnose, PairDiagnosis, TAUS};
use model::eval::metrics;
use model::registration::method::Method;
use model::registration::network::NetworkOptions;
use model::registration::prepare::{normalise_pair, normalised_transform, prepare};
use serde_json::json;

use super::register::parse_options;
use super::{load_map, progress, Failure, NetworkArgs};

#[derive(Debug, clap::Args)]
pub struct DiagnoseArgs {
    /// Pair folder written by `colabsfm dataset make|synth`.
    #[arg(long)]
    pub pairs: PathBuf,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Points per cloud given to the network [default: the manifest's].
    #[arg(long)]
    pub points_per_cloud: Option<usize>,
    /// Fine matches kept only above this probability [default: the manifest's].
    #[arg(long)]
    pub match_probability: Option<f32>,
    /// Maximum points per cloud after subsampling (the preparation's).
    #[arg(long, default_value_t = 30_000)]
    pub max_points: usize,
    /// Write every pair's figures as JSON to this file.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
}

/// One pair's figures, with FPFH's inlier ratios on the same preparation.
struct Row {
    pair: String,
    scene: String,
    mode: String,
    network: PairDiagnosis,
    /// Per [`TAUS`].
    fpfh_ir: [f64; 4],
}

pub fn run(args: DiagnoseArgs) -> Result<ExitCode, Failure> {
    let pairs = super::bench::read_pair_list(&args.pairs)?;
    let mut fpfh = args.network.registrar_for(Method::Fpfh);
    let mut matcher = args
        .network
        .matcher()
        .map_err(|e| Failure::input(format!("the network model: {e}")))?;
    matcher
        .configure(&NetworkOptions {
            points_per_cloud: args.points_per_cloud,
            match_probability: args.match_probability,
            ..NetworkOptions::default()
        })
        .map_err(|e| Failure::input(e.to_string()))?;
    let base = parse_options(None)?;
    let bar = progress(pairs.len() as u64, "diagnose");
    let mut rows = Vec::new();
    for pair in &pairs {
        let source = load_map(&pair.source_dir)?;
        let target = load_map(&pair.target_dir)?;
        let mut opts = base.clone();
        opts.mode = pair.gt.mode;
        opts.method = Method::Fpfh;
        opts.prepare.max_points = args.max_points;
        let (Ok(ps), Ok(pt)) = (
            prepare(&source, &opts.prepare),
            prepare(&target, &opts.prepare),
        ) else {
            tracing::warn!(pair = %pair.name, "cannot prepare the pair; skipped");
            bar.inc(1);
            continue;
        };
        let (ns, nt) = normalise_pair(&ps, &pt, pair.gt.mode);
        let gt = normalised_transform(&ns, &nt, &pair.gt.target_from_source);
        let inspection = matcher
            .inspect(&ns, &nt)
            .map_err(|e| Failure::runtime(format!("{}: the network: {e}", pair.name)))?;
        let network = diagnose(&inspection, ns.cloud.points(), nt.cloud.points(), &gt);
        let fpfh_ir = match fpfh.register_prepared_detailed(&ps, &pt, &opts) {
            Ok(d) => {
                let gt = normalised_transform(&d.source, &d.target, &pair.gt.target_from_source);
                TAUS.map(|t| {
                    metrics::inlier_ratio(
                        d.source.cloud.points(),
                        d.target.cloud.points(),
                        &d.correspondences,
                        &gt,
                        t,
                    )
                })
            }
            Err(_) => [0.0; 4],
        };
        rows.push(Row {
            pair: pair.name.clone(),
            scene: pair.gt.scene.clone(),
            mode: pair.gt.mode.to_string(),
            network,
            fpfh_ir,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(path) = &args.json_out {
        let doc: Vec<_> = rows
            .iter()
            .map(|r| json!({"pair": r.pair, "scene": r.scene, "mode": r.mode, "network": r.network, "fpfh_ir": r.fpfh_ir}))
            .collect();
        std::fs::write(path, serde_json::Value::from(doc).to_string())
            .map_err(|e| Failure::runtime(format!("{}: {e}", path.display())))?;
    }
    print!("{}", render(&rows, &matcher_label(&args)));
    Ok(ExitCode::SUCCESS)
}

fn matcher_label(args: &DiagnoseArgs) -> String {
    let points = match args.points_per_cloud {
        Some(n) => format!("{n} points per cloud"),
        None => "the manifest's points per cloud".into(),
    };
    match args.match_probability {
        Some(p) => format!("{points}, fine matches above probability {p}"),
        None => points,
    }
}

/// Mean of each figure per scene and over all rows, as a table (percentages for rates).
fn render(rows: &[Row], label: &str) -> String {
    let mut groups: BTreeMap<String, Vec<&Row>> = BTreeMap::new();
    for r in rows {
        groups.entry(r.scene.clone()).or_default().push(r);
        groups.entry("all".into()).or_default().push(r);
    }
    let mut out = format!(
        "network diagnosis ({label}), {} pair(s); distances in normalised target units, rates in %\n",
        rows.len()
    );
    out.push_str(
        "| scene | pairs | pts | spacing | partner median | partner ≤0.05/0.1/0.2 | prepared ≤0.1 | \
         coarse chance | coarse matchable | coarse precision | fine IR 0.05/0.1/0.2/0.4 | \
         fine IR (correct / wrong coarse) | fpfh IR 0.05/0.1/0.2/0.4 |\n|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---|---|---|\n",
    );
    let names: Vec<String> = groups
        .keys()
        .filter(|k| *k != "all")
        .cloned()
        .chain(["all".to_string()])
        .collect();
    for name in names {
        let g = &groups[&name];
        let mean = |f: &dyn Fn(&Row) -> f64| {
            let v: Vec<f64> = g.iter().map(|r| f(r)).filter(|x| x.is_finite()).collect();
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let pct = |f: &dyn Fn(&Row) -> f64| 100.0 * mean(f);
        let taus = |f: &dyn Fn(&Row, usize) -> f64, which: &[usize]| {
            which
                .iter()
                .map(|&k| format!("{:.1}", pct(&|r| f(r, k))))
                .collect::<Vec<_>>()
                .join(" / ")
        };
        out.push_str(&format!(
            "| {name} | {} | {:.0} | {:.3} | {:.3} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {:.1} / {:.1} | {} |\n",
            g.len(),
            mean(&|r| r.network.points[0] as f64),
            mean(&|r| r.network.target_spacing),
            mean(&|r| r.network.partner_median),
            taus(&|r, k| r.network.partner_rate[k], &[0, 1, 2]),
            pct(&|r| r.network.partner_rate_prepared[1]),
            pct(&|r| r.network.coarse_chance),
            pct(&|r| r.network.coarse_matchable),
            pct(&|r| r.network.coarse_precision),
            taus(&|r, k| r.network.fine_ir[k], &[0, 1, 2, 3]),
            pct(&|r| r.network.fine_ir_correct_coarse),
            pct(&|r| r.network.fine_ir_wrong_coarse),
            taus(&|r, k| r.fpfh_ir[k], &[0, 1, 2, 3]),
        ));
    }
    out
}
