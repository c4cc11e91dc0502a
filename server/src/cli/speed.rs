//! `colabsfm speed`: the speed benchmark. Two generated maps of `--points` points each (a
//! synthetic scene cut into two overlapping halves, the target moved by a known Sim(3)), every
//! configuration registered `--runs` times in the same process, the configurations interleaved
//! round by round, median wall time per pipeline stage, and each configuration's total as a
//! ratio of the FPFH baseline measured in the same run.
//!
//! Configurations: `fpfh` (everything from the raw clouds; a fresh registrar per run, so only
//! the Sim(3) scale search's attempts share the target's descriptors), `network cold`
//! (everything, encoder cache off), then with both maps prepared once, as the server runs a map
//! it has seen (preparation is cached per map, the encoder outputs and FPFH descriptors per map
//! and unit in the worker's registrar): `fpfh warm`, `network warm`, and `hybrid warm` (both
//! matchers, keeping the better-overlapping estimate).

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::process::ExitCode;
use std::time::Instant;

use model::dataset::synth::{self, SynthOptions};
use model::eval::metrics;
use model::registration::gravity::{self, DeviceFrame, PairPrior};
use model::registration::method::Method;
use model::registration::pipeline::{RegisterError, RegisterOptions, Registrar, Registration};
use model::registration::prepare::prepare;
use model::{Mode, PointCloud, Sim3};
use nalgebra::{Point3, Rotation3, Vector3};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde_json::json;

use super::{Failure, NetworkArgs};

#[derive(Debug, clap::Args)]
pub struct SpeedArgs {
    /// Points of each map.
    #[arg(long, default_value_t = 15_000)]
    pub points: usize,
    /// Timed rounds (after one warm-up round); each round registers once per configuration.
    #[arg(long, default_value_t = 11)]
    pub runs: usize,
    /// Transform family.
    #[arg(long, default_value = "sim3")]
    pub mode: Mode,
    /// Seed of the scene and of the cut.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Pipeline options as JSON merged over the defaults (as for `register --options`), e.g.
    /// '{"network": {"coarse_matches": 64}}'.
    #[arg(long)]
    pub options: Option<String>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Source and target maps (target in its own frame) and `target_from_source`.
fn maps(points: usize, mode: Mode, seed: u64) -> Result<(PointCloud, PointCloud, Sim3), Failure> {
    let opts = SynthOptions {
        surface_samples: points * 4,
        ..SynthOptions::default()
    };
    let scene = synth::generate(&opts, seed)
        .to_cloud()
        .map_err(|e| Failure::runtime(format!("generated scene: {e}")))?;
    // Order along x; source = the first 65 %, target = the last 65 % (30 % shared).
    let mut order: Vec<usize> = (0..scene.len()).collect();
    order.sort_by(|&a, &b| scene.points()[a].x.total_cmp(&scene.points()[b].x));
    let cut = scene.len() * 65 / 100;
    if cut < points {
        return Err(Failure::runtime(format!(
            "the generated scene has {} points, too few for two {points}-point maps",
            scene.len()
        )));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut pick = |range: &[usize]| {
        let mut v = range.to_vec();
        v.shuffle(&mut rng);
        v.truncate(points);
        v.sort_unstable();
        v
    };
    let src = scene.select(&pick(&order[..cut]));
    let tgt_scene = scene.select(&pick(&order[order.len() - cut..]));
    let scale = if mode == Mode::Sim3 { 1.7 } else { 1.0 };
    let target_from_scene = Sim3::new(
        scale,
        Rotation3::from_euler_angles(0.4, -0.3, 1.1),
        Vector3::new(3.0, -1.0, 0.5),
    );
    let tgt = tgt_scene.transformed(&target_from_scene);
    Ok((src, tgt, target_from_scene))
}

/// The XR version of the pair: the same target cut in a metric frame (scale 1) and both maps'
/// device frames (the generated scene stands on z = 0: up is +z in the source's frame, metric,
/// default accuracies), with `target_from_source`.
fn xr_pair(target: &PointCloud, gt: &Sim3) -> (PointCloud, PairPrior, Sim3) {
    let metric = Sim3::new(1.0, gt.rotation, gt.translation);
    let tgt = target.transformed(&(metric * gt.inverse()));
    let frame = |up: Vector3<f64>| DeviceFrame {
        up: up.normalize(),
        metric: true,
        up_accuracy_deg: gravity::DEFAULT_UP_ACCURACY_DEG,
        scale_accuracy: gravity::DEFAULT_SCALE_ACCURACY,
    };
    let prior = PairPrior::between(&frame(Vector3::z()), &frame(gt.rotation * Vector3::z()));
    (tgt, prior, metric)
}

struct Measured {
    label: String,
    totals: Vec<f64>,
    stages: BTreeMap<String, Vec<f64>>,
    last: Option<Registration>,
    failures: usize,
}

impl Measured {
    fn new(label: impl Into<String>) -> Self {
        Self {
            label: label.into(),
            totals: Vec::new(),
            stages: BTreeMap::new(),
            last: None,
            failures: 0,
        }
    }

    fn record(&mut self, ms: f64, r: Result<Registration, String>) {
        self.totals.push(ms);
        match r {
            Ok(reg) => {
                for t in &reg.timings {
                    self.stages.entry(t.stage.clone()).or_default().push(t.ms);
                }
                self.last = Some(reg);
            }
            Err(e) => {
                tracing::warn!("{}: {e}", self.label);
                self.failures += 1;
            }
        }
    }

    fn median(&self) -> f64 {
        metrics::median(self.totals.iter().copied())
    }
}

/// One configuration: its label and one registration with it.
type Config<'a> = (
    String,
    Box<dyn FnMut() -> Result<Registration, RegisterError> + 'a>,
);

/// One warm-up round, then `runs` timed rounds; each round registers once with every
/// configuration in turn. Interleaving spreads the machine's slow phases (on a shared 2-core
/// VM the same graph's median moved by ±10 % between invocations) over all configurations
/// instead of landing on one, so the ratios to the baseline compare like with like.
fn measure_interleaved(runs: usize, configs: Vec<Config<'_>>) -> Vec<Measured> {
    let (labels, mut registers): (Vec<String>, Vec<_>) = configs.into_iter().unzip();
    let mut measured: Vec<Measured> = labels.into_iter().map(Measured::new).collect();
    for round in 0..=runs {
        for (m, register) in measured.iter_mut().zip(registers.iter_mut()) {
            let t0 = Instant::now();
            let r = register();
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            if round > 0 {
                m.record(ms, r.map_err(|e| e.to_string()));
            }
        }
    }
    measured
}

pub fn run(args: SpeedArgs) -> Result<ExitCode, Failure> {
    if args.points < 100 || args.runs == 0 {
        return Err(Failure::input("--points must be ≥ 100 and --runs ≥ 1"));
    }
    let (src, tgt, gt) = maps(args.points, args.mode, args.seed)?;
    let opts = RegisterOptions {
        mode: args.mode,
        ..super::register::parse_options(args.options.as_deref())?
    };
    let classical_opts = RegisterOptions {
        method: Method::Fpfh,
        ..opts.clone()
    };
    let net_opts = RegisterOptions {
        method: Method::Network,
        ..opts.clone()
    };
    let hybrid_opts = RegisterOptions {
        method: Method::Hybrid,
        ..opts.clone()
    };
    let mut cold_registrar = args.network.registrar_with_cache(0);
    cold_registrar
        .resolve(Method::Network)
        .map_err(|e| Failure::input(e.to_string()))?;
    let name = cold_registrar
        .network()
        .map(|n| n.manifest().name.clone())
        .unwrap_or_default();
    let t0 = Instant::now();
    let (ps, pt) = rayon::join(
        || prepare(&src, &opts.prepare),
        || prepare(&tgt, &opts.prepare),
    );
    let prepare_ms = t0.elapsed().as_secs_f64() * 1e3;
    let (ps, pt) = match (ps, pt) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => return Err(Failure::runtime(format!("prepare: {e}"))),
    };
    let (tgt_xr, prior, gt_xr) = xr_pair(&tgt, &gt);
    let pt_xr =
        prepare(&tgt_xr, &opts.prepare).map_err(|e| Failure::runtime(format!("prepare: {e}")))?;
    let mut classical_warm = Registrar::classical();
    let mut classical_xr = Registrar::classical();
    // "network warm" and "hybrid warm" share one registrar (and its caches), as the
    // registrations of one server worker do.
    let warm_registrar = RefCell::new(args.network.registrar());
    let results = measure_interleaved(
        args.runs,
        vec![
            (
                Method::Fpfh.to_string(),
                Box::new(|| Registrar::classical().register(&src, &tgt, &classical_opts)),
            ),
            (
                format!("network cold ({name})"),
                Box::new(|| cold_registrar.register(&src, &tgt, &net_opts)),
            ),
            (
                "fpfh warm".into(),
                Box::new(|| classical_warm.register_prepared(&ps, &pt, &classical_opts)),
            ),
            (
                format!("network warm ({name})"),
                Box::new(|| {
                    warm_registrar
                        .borrow_mut()
                        .register_prepared(&ps, &pt, &net_opts)
                }),
            ),
            (
                format!("hybrid warm ({name})"),
                Box::new(|| {
                    warm_registrar
                        .borrow_mut()
                        .register_prepared(&ps, &pt, &hybrid_opts)
                }),
            ),
            (
                "fpfh warm, XR hints".into(),
                Box::new(|| {
                    classical_xr
                        .register_prepared_with(&ps, &pt_xr, &classical_opts, Some(&prior))
                        .map(|d| d.registration)
                }),
            ),
            (
                format!("hybrid warm, XR hints ({name})"),
                Box::new(|| {
                    warm_registrar
                        .borrow_mut()
                        .register_prepared_with(&ps, &pt_xr, &hybrid_opts, Some(&prior))
                        .map(|d| d.registration)
                }),
            ),
        ],
    );
    // The XR rows' truth is the metric pair's.
    let truth = |i: usize| if i >= 5 { gt_xr } else { gt };
    let rows = result_rows(&results, src.points()[0], truth);
    let threads = rayon::current_num_threads();
    if args.json {
        println!(
            "{}",
            json!({"points": args.points, "mode": args.mode.as_str(), "runs": args.runs,
                   "threads": threads, "prepare_once_ms": prepare_ms, "results": rows})
        );
        return Ok(ExitCode::SUCCESS);
    }
    print_table(&args, threads, prepare_ms, &rows);
    println!(
        "XR hints (both maps gravity-aligned and metric: a yaw, a translation, a scale within \
         ±10 %) against the full {} estimate, same matcher: fpfh ×{:.2}, hybrid ×{:.2}",
        args.mode.as_str(),
        results[5].median() / results[2].median(),
        results[6].median() / results[4].median()
    );
    Ok(ExitCode::SUCCESS)
}

/// One JSON row per configuration: its median, its ratio to the first row (fpfh), its stages'
/// medians, failures, and the last run's rotation error (degrees) and translation error at
/// `point` (a source point, source map units) against `truth(row)`.
fn result_rows(
    results: &[Measured],
    point: Point3<f64>,
    truth: impl Fn(usize) -> Sim3,
) -> Vec<serde_json::Value> {
    let base = results[0].median();
    results
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let gt = truth(i);
            let stages: BTreeMap<&String, f64> = m
                .stages
                .iter()
                .map(|(k, v)| (k, metrics::median(v.iter().copied())))
                .collect();
            let (rot, trans) = m
                .last
                .as_ref()
                .map(|r| {
                    (
                        metrics::rotation_error_deg(&r.target_from_source, &gt),
                        (r.target_from_source.apply(&point) - gt.apply(&point)).norm(),
                    )
                })
                .unwrap_or((f64::NAN, f64::NAN));
            json!({
                "config": m.label,
                "median_ms": m.median(),
                "ratio_to_fpfh": m.median() / base,
                "stages_median_ms": stages,
                "failures": m.failures,
                "rotation_error_deg": rot,
                "translation_error_at_a_point": trans,
            })
        })
        .collect()
}

/// The human-readable table of [`result_rows`].
fn print_table(args: &SpeedArgs, threads: usize, prepare_ms: f64, rows: &[serde_json::Value]) {
    println!(
        "two generated maps of {} points ({}), {} thread(s), median of {} runs after one warm-up",
        args.points,
        args.mode.as_str(),
        threads,
        args.runs
    );
    for r in rows {
        println!(
            "{:<34} {:>8.1} ms  ×{:.2} of fpfh  failures {}  rot err {:.2}°",
            r["config"].as_str().unwrap_or(""),
            r["median_ms"].as_f64().unwrap_or(f64::NAN),
            r["ratio_to_fpfh"].as_f64().unwrap_or(f64::NAN),
            r["failures"],
            r["rotation_error_deg"].as_f64().unwrap_or(f64::NAN),
        );
        if let Some(st) = r["stages_median_ms"].as_object() {
            let parts: Vec<String> = st
                .iter()
                .map(|(k, v)| format!("{k} {:.1}", v.as_f64().unwrap_or(f64::NAN)))
                .collect();
            println!("    {}", parts.join(", "));
        }
    }
    println!(
        "(warm: both maps prepared once beforehand in {prepare_ms:.1} ms, and encoder outputs and \
         FPFH descriptors cached by the registrar, as the server's workers keep them)"
    );
}
