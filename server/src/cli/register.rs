//! `colabsfm register SOURCE TARGET`: register two maps from files and print the Sim(3).

use std::path::PathBuf;
use std::process::ExitCode;

use model::registration::gravity::{DeviceFrame, PairPrior};
use model::registration::method::Method;
use model::registration::pipeline::{RegisterOptions, Registration};
use model::Mode;
use serde_json::json;

use super::{load_map, Failure, NetworkArgs};

#[derive(Debug, clap::Args)]
pub struct RegisterArgs {
    /// Source map: a COLMAP model folder (binary or text) or a .ply file.
    pub source: PathBuf,
    /// Target map: a COLMAP model folder (binary or text) or a .ply file.
    pub target: PathBuf,
    /// Transform family to estimate.
    #[arg(long, default_value = "se3")]
    pub mode: Mode,
    /// Method: auto (the loaded model's default_method, else fpfh), fpfh, network, hybrid.
    #[arg(long, default_value = "auto")]
    pub method: Method,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Skip the final ICP refinement.
    #[arg(long)]
    pub no_icp: bool,
    /// Maximum points per cloud after subsampling.
    #[arg(long, default_value_t = 30_000)]
    pub max_points: usize,
    /// Seed for subsampling and RANSAC.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Pipeline options as JSON, merged over the defaults, e.g.
    /// '{"ransac": {"inlier_threshold": 0.08}, "fpfh": {"feature_radius": 0.4}}'.
    #[arg(long)]
    pub options: Option<String>,
    /// The source map's up direction (device frame), `x,y,z`; with `--up-target` the
    /// registration is gravity-aligned: a yaw, a translation and a scale.
    #[arg(long, allow_hyphen_values = true, requires = "up_target")]
    pub up_source: Option<String>,
    /// The target map's up direction, `x,y,z`.
    #[arg(long, allow_hyphen_values = true, requires = "up_source")]
    pub up_target: Option<String>,
    /// Both maps are metric (the scale stays within 5 % of 1 each; needs the ups).
    #[arg(long, requires = "up_source")]
    pub metric: bool,
}

/// `x,y,z` of `--flag` as a device frame.
fn frame(flag: &str, text: &str, metric: bool) -> Result<DeviceFrame, Failure> {
    let v: Vec<f64> = text
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| Failure::input(format!("--{flag} {text:?}: expected x,y,z")))?;
    let [x, y, z] = v[..] else {
        return Err(Failure::input(format!(
            "--{flag}: {} numbers, expected three (x,y,z)",
            v.len()
        )));
    };
    DeviceFrame::new([x, y, z], metric, 0.0, 0.0)
        .map_err(|e| Failure::input(format!("--{flag}: {e}")))
}

pub fn run(args: RegisterArgs) -> Result<ExitCode, Failure> {
    let prior = match (&args.up_source, &args.up_target) {
        (Some(s), Some(t)) => Some(PairPrior::between(
            &frame("up-source", s, args.metric)?,
            &frame("up-target", t, args.metric)?,
        )),
        _ => None,
    };
    let source = load_map(&args.source)?;
    let target = load_map(&args.target)?;
    let mut opts = parse_options(args.options.as_deref())?;
    opts.mode = args.mode;
    opts.method = args.method;
    opts.prepare.max_points = args.max_points;
    opts.prepare.seed = args.seed;
    opts.ransac.seed = args.seed;
    opts.icp.enabled = !args.no_icp;
    let mut registrar = args.network.registrar_for(args.method);
    let reg = registrar
        .register_detailed_with(&source, &target, &opts, prior.as_ref())
        .map(|d| d.registration)
        .map_err(Failure::from_register)?;
    if args.json {
        println!("{}", registration_json(&reg));
    } else {
        print_text(&reg);
    }
    Ok(ExitCode::SUCCESS)
}

/// Pipeline options from `--options` JSON (unknown fields are errors), or the defaults.
pub fn parse_options(json: Option<&str>) -> Result<RegisterOptions, Failure> {
    match json {
        None => Ok(RegisterOptions::default()),
        Some(text) => {
            serde_json::from_str(text).map_err(|e| Failure::input(format!("--options: {e}")))
        }
    }
}

/// The `--json` shape of a registration (documented in README.md).
pub fn registration_json(reg: &Registration) -> serde_json::Value {
    let t = &reg.target_from_source;
    let runtime: serde_json::Map<String, serde_json::Value> = reg
        .timings
        .iter()
        .map(|s| (s.stage.clone(), json!(s.ms)))
        .collect();
    let mut doc = json!({
        "scale": t.scale,
        "rotation": t.rotation_rows(),
        "translation": [t.translation.x, t.translation.y, t.translation.z],
        "matrix": t.matrix_rows(),
        "mode": reg.mode,
        "method": reg.method,
        "model": reg.model,
        "correspondences": reg.correspondences,
        "inliers": reg.inliers,
        "inlier_ratio": reg.inlier_ratio,
        "source_points": reg.source_points,
        "target_points": reg.target_points,
        "runtime_ms": runtime,
    });
    if !reg.candidates.is_empty() {
        doc["candidates"] = json!(reg.candidates);
    }
    doc
}

fn print_text(reg: &Registration) {
    let t = &reg.target_from_source;
    let m = t.matrix();
    println!("target_from_source ({}, method {}):", reg.mode, reg.method);
    for c in &reg.candidates {
        println!(
            "  hybrid candidate {:<8} overlap score {:.3}  inliers {:>5}{}{}",
            c.method,
            c.score,
            c.inliers,
            if c.kept { "  (kept)" } else { "" },
            c.error
                .as_deref()
                .map(|e| format!("  ({e})"))
                .unwrap_or_default()
        );
    }
    for r in 0..4 {
        println!(
            "  [{:>12.6} {:>12.6} {:>12.6} {:>12.6}]",
            m[(r, 0)],
            m[(r, 1)],
            m[(r, 2)],
            m[(r, 3)]
        );
    }
    let (roll, pitch, yaw) = t.rotation.euler_angles();
    println!(
        "scale {:.6}  rotation (roll, pitch, yaw) ({:.2}°, {:.2}°, {:.2}°)",
        t.scale,
        roll.to_degrees(),
        pitch.to_degrees(),
        yaw.to_degrees()
    );
    println!(
        "correspondences {}  inliers {}  inlier ratio {:.3}  points {} / {}",
        reg.correspondences, reg.inliers, reg.inlier_ratio, reg.source_points, reg.target_points
    );
    let stages: Vec<String> = reg
        .timings
        .iter()
        .map(|s| format!("{} {:.1} ms", s.stage, s.ms))
        .collect();
    println!("time: {}", stages.join(", "));
}
