//! `colabsfm dataset fleet` (cut places into device maps with a truth file) and
//! `colabsfm bench fleet` (merge them in random upload orders through the server's merge
//! policy, in-process, or score a graph a real server produced, and print the fleet scores).

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::ExitCode;

use model::dataset::fleet::{self, FleetMap, FleetOptions, FleetTruth, MapTruth};
use model::dataset::synth::{self, SynthOptions};
use model::eval::fleet::{relative_pose_error, score, FleetScore, MapFrame, Placement};
use model::merge::confidence::ConfidenceModel;
use model::merge::graph::{self, GraphOptions, MapGraph};
use model::merge::simulate::{
    register_pairs, replay, simulate, simulate_after, MergeSettings, SimEdge,
};
use model::registration::method::Method;
use model::registration::prepare::robust_scale;
use model::sfm::formats::colmap;
use model::{Mode, PointCloud, Sim3};
use nalgebra::{Matrix3, Vector3};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde_json::json;

use super::{load_map, Failure, NetworkArgs};

#[derive(Debug, clap::Args)]
pub struct FleetDatasetArgs {
    /// COLMAP model folders, one per place.
    #[arg(long, num_args = 1.., required_unless_present_any = ["synth", "fooling"])]
    pub scenes: Vec<PathBuf>,
    /// Generate this many synthetic places instead (varied shapes, `dataset synth --vary`).
    #[arg(long)]
    pub synth: Option<usize>,
    /// Also generate this many places made to fool registration, alternately a street of
    /// identical buildings (repeated structure) and a nearly planar ground.
    #[arg(long)]
    pub fooling: Option<usize>,
    /// Output folder (truth.json, maps/<name>/).
    #[arg(long)]
    pub out: PathBuf,
    /// Most maps per place.
    #[arg(long, default_value_t = 12)]
    pub maps_per_place: usize,
    /// Images per map, at least ...
    #[arg(long, default_value_t = 4)]
    pub min_images: usize,
    /// ... and at most.
    #[arg(long, default_value_t = 20)]
    pub max_images: usize,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write COLMAP text models instead of binary.
    #[arg(long)]
    pub text: bool,
    /// XR device frames: each map gravity-aligned (+y up) and metric up to `--scale-drift`,
    /// at a random yaw and position, its hint (up `--tilt-deg` off, metric) in truth.json.
    #[arg(long)]
    pub xr: bool,
    /// With `--xr`: angle between each map's hinted and true up (degrees).
    #[arg(long, default_value_t = 0.7, requires = "xr")]
    pub tilt_deg: f64,
    /// With `--xr`: standard deviation of each map's log scale.
    #[arg(long, default_value_t = 0.01, requires = "xr")]
    pub scale_drift: f64,
}

pub fn dataset(args: FleetDatasetArgs) -> Result<ExitCode, Failure> {
    let opts = FleetOptions {
        maps_per_place: args.maps_per_place,
        min_images: args.min_images,
        max_images: args.max_images,
        seed: args.seed,
        xr: args.xr.then_some(fleet::XrFrames {
            tilt_deg: args.tilt_deg,
            scale_drift: args.scale_drift,
        }),
        ..FleetOptions::default()
    };
    opts.validate().map_err(|e| Failure::input(e.to_string()))?;
    let mut places = Vec::new();
    for dir in &args.scenes {
        let rec = colmap::read_model(dir)
            .map_err(|e| Failure::input(format!("{}: {e}", dir.display())))?;
        places.push((super::dataset::scene_name(dir), rec));
    }
    for i in 0..args.synth.unwrap_or(0) {
        let seed = args.seed.wrapping_add(i as u64);
        places.push((
            format!("synth_{i:03}"),
            synth::generate(&SynthOptions::varied(seed), seed),
        ));
    }
    for i in 0..args.fooling.unwrap_or(0) {
        let seed = args.seed.wrapping_add(1000 + i as u64);
        let (kind, label) = if i % 2 == 0 {
            (synth::Fooling::Repeated, "repeated")
        } else {
            (synth::Fooling::Planar, "planar")
        };
        places.push((
            format!("fooling_{label}_{i:02}"),
            synth::generate(&SynthOptions::fooling(kind, seed), seed),
        ));
    }
    let mut maps: Vec<FleetMap> = Vec::new();
    for (name, rec) in &places {
        let cut = fleet::make_fleet(rec, name, &opts)
            .map_err(|e| Failure::input(format!("place {name}: {e}")))?;
        println!("{name}: {} map(s)", cut.len());
        maps.extend(cut);
    }
    let truth = fleet::fleet_truth(&maps, opts.overlap_tau);
    fleet::write_fleet(&args.out, &maps, &truth, args.text)
        .map_err(|e| Failure::runtime(format!("{}: {e}", args.out.display())))?;
    let overlapping = truth.pairs.iter().filter(|p| p.overlap >= 0.3).count();
    println!(
        "wrote {} map(s) of {} place(s) to {} ({overlapping} pair(s) overlap by at least 0.3)",
        maps.len(),
        places.len(),
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, clap::Args)]
pub struct FleetBenchArgs {
    /// Fleet folder written by `colabsfm dataset fleet`.
    #[arg(long)]
    pub fleet: PathBuf,
    /// Registration method of every merge registration.
    #[arg(long, default_value = "auto")]
    pub method: Method,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Upload orders: seeds FIRST_SEED..FIRST_SEED + SEEDS shuffle the maps; the mean is
    /// reported.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// The first upload order's seed, so later orders can run without order 0 (`--edges-out`
    /// and `--replay` work on order 0 only, and need 0 here).
    #[arg(long, default_value_t = 0, conflicts_with_all = ["edges_out", "replay", "graph", "pairs"])]
    pub first_seed: u64,
    /// Pairs overlapping by at least this much count for pair recall.
    #[arg(long, default_value_t = 0.3)]
    pub min_overlap: f64,
    /// Score this graph (the JSON of a server's `GET /graph`, nodes named as the fleet's maps)
    /// instead of merging in-process.
    #[arg(long)]
    pub graph: Option<PathBuf>,
    /// Also write every run's scores as JSON to this file.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
    /// Write every registration of the first order, with its evidence and whether it is right
    /// (relative pose against the truth), as JSON lines to this file.
    #[arg(long)]
    pub edges_out: Option<PathBuf>,
    /// Candidate choice over the defaults, as JSON (the server's `merge.all_candidates_up_to`,
    /// `merge.top_k`, `merge.closures`, and the simulation's `components`), e.g.
    /// `{"all_candidates_up_to": 8}`. With `--replay` only `closures` matters: the loop
    /// closures are run again from the recorded registrations (`{"closures": 0}`: none).
    #[arg(long)]
    pub candidates: Option<String>,
    /// Quality gate over the defaults, as JSON (the server's `merge.*` gate keys), e.g.
    /// `{"min_score": 0.5}`.
    #[arg(long)]
    pub gate: Option<String>,
    /// Registration options over the defaults, as JSON (the server's `registration.*` keys
    /// below `mode` and `method`), e.g. `{"icp": {"max_correspondence_distance": 0.08}}`.
    #[arg(long)]
    pub register: Option<String>,
    /// Graph options over the defaults, as JSON (the server's `graph.*` keys), e.g.
    /// `{"robust_scale": 0}`; used when merging in-process and with `--replay`.
    #[arg(long)]
    pub graph_options: Option<String>,
    /// Instead of registering, rebuild the graph of upload order 0 from the registrations an
    /// earlier run wrote with `--edges-out` (same fleet), and score it: what the graph rules
    /// make of the same registrations. Each registration is first judged again from its
    /// recorded evidence, with `--gate` over the default gate and the bundled confidence model
    /// (or `--confidence`).
    #[arg(long, conflicts_with_all = ["graph", "pairs"])]
    pub replay: Option<PathBuf>,
    /// With `--replay`: judge with this confidence artefact (the JSON that
    /// `benchmarks/fleet_confidence_fit.py --out` writes) instead of the bundled one.
    #[arg(long, requires = "replay")]
    pub confidence: Option<PathBuf>,
    /// Instead of merging, register every pair of maps overlapping by at least
    /// `--min-overlap` once (the later map of the truth file onto the earlier) and print how
    /// many poses are right and how many of those the gate accepts.
    #[arg(long)]
    pub pairs: bool,
    /// With `--pairs`: register the earlier map of each pair onto the later instead.
    #[arg(long, requires = "pairs")]
    pub reverse: bool,
    /// Ignore the maps' device frames (an `--xr` fleet registered as if it had no hints).
    #[arg(long)]
    pub no_hints: bool,
    /// Fleet folders (`dataset fleet` of other places) whose maps the tenant already holds:
    /// stored first, without merging, then the fleet is uploaded and merged against them too.
    /// Every component that joins a fleet map with one of these is a false merge.
    #[arg(long, num_args = 1.., conflicts_with_all = ["replay", "graph", "pairs"])]
    pub distractors: Vec<PathBuf>,
    /// With `--distractors`: this many of their maps, drawn at random (default: all).
    #[arg(long, requires = "distractors")]
    pub distractor_count: Option<usize>,
}

/// The maps of the `--distractors` fleets, named `d<k>/<name>`, `count` of them drawn at
/// random (all when `None`).
fn distractor_maps(
    dirs: &[PathBuf],
    count: Option<usize>,
) -> Result<Vec<(String, PointCloud)>, Failure> {
    let mut out = Vec::new();
    for (k, dir) in dirs.iter().enumerate() {
        let (_, clouds) = read_fleet_maps(dir)?;
        out.extend(
            clouds
                .into_iter()
                .map(|(name, cloud)| (format!("d{k}/{name}"), cloud)),
        );
    }
    out.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(0xd157));
    if let Some(n) = count {
        if n > out.len() {
            return Err(Failure::input(format!(
                "--distractor-count {n}: the distractor fleets hold {} maps",
                out.len()
            )));
        }
        out.truncate(n);
    }
    Ok(out)
}

/// Components of `graph` holding both a fleet map (one of `fleet`) and a distractor.
fn joined_with_distractors(graph: &MapGraph, fleet: &BTreeSet<&str>) -> usize {
    let mut kinds: BTreeMap<&str, (bool, bool)> = BTreeMap::new();
    for n in &graph.nodes {
        let e = kinds.entry(n.component_id.as_str()).or_default();
        if fleet.contains(n.map_id.as_str()) {
            e.0 = true;
        } else {
            e.1 = true;
        }
    }
    kinds.values().filter(|(f, d)| *f && *d).count()
}

/// `json` (if any) parsed as `T` over its defaults; unknown keys and bad values are refused.
fn options<T: serde::de::DeserializeOwned + Default>(
    flag: &str,
    json: Option<&str>,
) -> Result<T, Failure> {
    json.map_or_else(
        || Ok(T::default()),
        |j| serde_json::from_str(j).map_err(|e| Failure::input(format!("--{flag}: {e}"))),
    )
}

pub fn bench(args: FleetBenchArgs) -> Result<ExitCode, Failure> {
    let fleet = LoadedFleet::read(&args)?;
    let graph_options: GraphOptions = options("graph-options", args.graph_options.as_deref())?;
    graph_options
        .validate()
        .map_err(|e| Failure::input(format!("--graph-options: {e}")))?;
    let runs = if let Some(path) = &args.graph {
        let placements = read_graph(path)?;
        let s = score(&fleet.truth, &placements, &fleet.frames, args.min_overlap);
        print_score("server graph", &s, None);
        vec![json!({ "graph": path, "score": s })]
    } else if let Some(path) = &args.replay {
        vec![replay_run(&args, &fleet, path, graph_options)?]
    } else {
        simulated_runs(&args, &fleet, graph_options)?
    };
    if let Some(path) = &args.json_out {
        let doc = json!({ "fleet": args.fleet, "method": args.method, "runs": runs });
        std::fs::write(path, format!("{doc:#}\n"))
            .map_err(|e| Failure::runtime(format!("{}: {e}", path.display())))?;
    }
    Ok(ExitCode::SUCCESS)
}

/// A fleet folder read for `bench fleet`: its truth, each map's cloud (truth's order) and each
/// map's normalisation frame (the frame the scores measure translation errors in).
struct LoadedFleet {
    truth: FleetTruth,
    clouds: Vec<(String, PointCloud)>,
    frames: BTreeMap<String, MapFrame>,
}

impl LoadedFleet {
    fn read(args: &FleetBenchArgs) -> Result<Self, Failure> {
        let (truth, clouds) = read_fleet_maps(&args.fleet)?;
        let frames = clouds
            .iter()
            .filter_map(|(name, c)| {
                let rs = robust_scale(c.points()).ok()?;
                Some((
                    name.clone(),
                    MapFrame {
                        centroid: rs.centroid,
                        unit: rs.unit,
                    },
                ))
            })
            .collect();
        Ok(Self {
            truth,
            clouds,
            frames,
        })
    }

    /// The maps in upload order `seed` (a seeded shuffle; order 0 is the replays').
    fn upload_order(&self, seed: u64) -> Vec<(String, PointCloud)> {
        let mut order = self.clouds.clone();
        order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
        order
    }
}

/// A fleet folder's truth and its maps' clouds by name, in the truth's order.
fn read_fleet_maps(
    dir: &std::path::Path,
) -> Result<(FleetTruth, Vec<(String, PointCloud)>), Failure> {
    let (truth, paths) =
        fleet::read_fleet(dir).map_err(|e| Failure::input(format!("{}: {e}", dir.display())))?;
    let clouds = truth
        .maps
        .iter()
        .zip(&paths)
        .map(|(m, path)| Ok((m.name.clone(), load_map(path)?)))
        .collect::<Result<_, Failure>>()?;
    Ok((truth, clouds))
}

/// `--replay`: the recorded registrations judged again by `--gate` / `--confidence` and merged
/// in upload order 0 (no registration runs). Returns the run's JSON record.
fn replay_run(
    args: &FleetBenchArgs,
    fleet: &LoadedFleet,
    path: &std::path::Path,
    graph_options: GraphOptions,
) -> Result<serde_json::Value, Failure> {
    let gate: model::merge::gate::GateOptions = options("gate", args.gate.as_deref())?;
    gate.validate()
        .map_err(|e| Failure::input(format!("--gate: {e}")))?;
    let confidence = match &args.confidence {
        Some(file) => std::fs::read_to_string(file)
            .map_err(|e| e.to_string())
            .and_then(|text| ConfidenceModel::from_json(&text).map_err(|e| e.to_string()))
            .map_err(|e| Failure::input(format!("--confidence {}: {e}", file.display())))?,
        None => ConfidenceModel::bundled()
            .map_err(|e| Failure::runtime(format!("bundled confidence model: {e}")))?
            .clone(),
    };
    let frames = device_frames(args, &fleet.truth);
    let edges = model::merge::simulate::rejudge(&read_edges(path)?, &gate, &confidence, &frames);
    let order = fleet.upload_order(0);
    let started = std::time::Instant::now();
    // The loop closures run with the gate the registrations were judged with.
    let settings = MergeSettings {
        graph: graph_options,
        candidates: options("candidates", args.candidates.as_deref())?,
        gate: gate.clone(),
        frames,
        ..MergeSettings::default()
    };
    let (graph, edges) = replay(&order, &edges, &settings);
    let seconds = started.elapsed().as_secs_f64();
    let s = score(
        &fleet.truth,
        &placements_of(&graph),
        &fleet.frames,
        args.min_overlap,
    );
    let (registrations, accepted) = registration_counts(&edges);
    print_score(
        "replayed order 0",
        &s,
        Some((registrations, accepted, seconds)),
    );
    print_closures(&fleet.truth, &fleet.frames, &edges);
    let statuses = edge_statuses(&graph);
    println!(
        "  graph edges: {}",
        statuses
            .iter()
            .map(|(k, n)| format!("{k} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(
        json!({ "replay": path, "registrations": edges.len(), "accepted": accepted,
        "seconds": seconds, "edges": statuses, "score": s }),
    )
}

/// The truth's device frames by map name (the hints each map is uploaded with), none with
/// `--no-hints`.
fn device_frames(
    args: &FleetBenchArgs,
    truth: &FleetTruth,
) -> BTreeMap<String, model::registration::gravity::DeviceFrame> {
    if args.no_hints {
        return BTreeMap::new();
    }
    truth
        .maps
        .iter()
        .filter_map(|m| Some((m.name.clone(), m.device_frame?)))
        .collect()
}

/// The merge settings of a simulated run: `--register`, `--candidates`, `--gate` over the
/// defaults (Sim(3), `--method`), and the truth's device frames unless `--no-hints`.
fn simulation_settings(
    args: &FleetBenchArgs,
    truth: &FleetTruth,
    graph_options: GraphOptions,
) -> Result<MergeSettings, Failure> {
    let mut settings = MergeSettings {
        register: options("register", args.register.as_deref())?,
        candidates: options("candidates", args.candidates.as_deref())?,
        gate: options("gate", args.gate.as_deref())?,
        graph: graph_options,
        frames: device_frames(args, truth),
    };
    settings
        .gate
        .validate()
        .map_err(|e| Failure::input(format!("--gate: {e}")))?;
    settings.register.mode = Mode::Sim3;
    settings.register.method = args.method;
    settings
        .register
        .validate()
        .map_err(|e| Failure::input(format!("--register: {e}")))?;
    Ok(settings)
}

/// Registrations run here: `--pairs` (every overlapping pair once), else `--seeds` upload
/// orders merged through the policy (after the `--distractors`, when given). Returns each
/// run's JSON record.
fn simulated_runs(
    args: &FleetBenchArgs,
    fleet: &LoadedFleet,
    graph_options: GraphOptions,
) -> Result<Vec<serde_json::Value>, Failure> {
    let mut registrar = args.network.registrar_for(args.method);
    let resolved = registrar
        .resolve(args.method)
        .map_err(|e| Failure::input(e.to_string()))?;
    let settings = simulation_settings(args, &fleet.truth, graph_options)?;
    println!(
        "fleet {}: {} map(s), {} place(s), method {resolved}, {} with device frames",
        args.fleet.display(),
        fleet.truth.maps.len(),
        places(&fleet.truth),
        settings.frames.len()
    );
    if args.pairs {
        return Ok(vec![pairs_run(args, fleet, &mut registrar, &settings)?]);
    }
    let distractors = distractor_maps(&args.distractors, args.distractor_count)?;
    if !distractors.is_empty() {
        println!(
            "the tenant already holds {} map(s) of other places",
            distractors.len()
        );
    }
    let mut runs = Vec::new();
    for seed in args.first_seed..args.first_seed.saturating_add(args.seeds.max(1)) {
        runs.push(order_run(
            args,
            fleet,
            seed,
            &distractors,
            &mut registrar,
            &settings,
        )?);
    }
    print_mean(&runs);
    Ok(runs)
}

/// `--pairs`: every pair of the truth overlapping by at least `--min-overlap`, registered once
/// (the later map onto the earlier, or the other way with `--reverse`).
fn pairs_run(
    args: &FleetBenchArgs,
    fleet: &LoadedFleet,
    registrar: &mut model::registration::pipeline::Registrar,
    settings: &MergeSettings,
) -> Result<serde_json::Value, Failure> {
    let index: BTreeMap<&str, usize> = fleet
        .clouds
        .iter()
        .enumerate()
        .map(|(i, (n, _))| (n.as_str(), i))
        .collect();
    let mut pairs: Vec<(usize, usize)> = fleet
        .truth
        .pairs
        .iter()
        .filter(|p| p.overlap >= args.min_overlap)
        .filter_map(|p| Some((*index.get(p.a.as_str())?, *index.get(p.b.as_str())?)))
        .map(|(a, b)| {
            if args.reverse {
                (a.min(b), a.max(b))
            } else {
                (a.max(b), a.min(b))
            }
        })
        .collect();
    pairs.sort_unstable();
    let started = std::time::Instant::now();
    let edges = register_pairs(&fleet.clouds, &pairs, registrar, settings);
    let seconds = started.elapsed().as_secs_f64();
    if let Some(path) = &args.edges_out {
        write_edges(path, &fleet.truth, &fleet.frames, &edges)?;
    }
    let s = pair_summary(&fleet.truth, &fleet.frames, &edges);
    println!(
        "pairs: {} registered, {} right ({} accepted), {} wrong accepted, \
         {} near misses (rot < 5° but trans ≥ 0.05), median rot err of right {:.2}°, \
         {seconds:.1} s",
        edges.len(),
        s.right,
        s.right_accepted,
        s.wrong_accepted,
        s.near_misses,
        s.median_right_rot,
    );
    Ok(json!({ "pairs": edges.len(), "right": s.right,
        "right_accepted": s.right_accepted, "wrong_accepted": s.wrong_accepted,
        "near_misses": s.near_misses, "seconds": seconds }))
}

/// One upload order (`seed`) merged through the policy, after `distractors` when there are
/// any; prints and returns its scores. Order 0's registrations go to `--edges-out`.
fn order_run(
    args: &FleetBenchArgs,
    fleet: &LoadedFleet,
    seed: u64,
    distractors: &[(String, PointCloud)],
    registrar: &mut model::registration::pipeline::Registrar,
    settings: &MergeSettings,
) -> Result<serde_json::Value, Failure> {
    let order = fleet.upload_order(seed);
    let (sim, joined) = if distractors.is_empty() {
        (simulate(&order, registrar, settings), None)
    } else {
        let all: Vec<_> = distractors.iter().cloned().chain(order).collect();
        let sim = simulate_after(distractors.len(), &all, registrar, settings);
        let names: BTreeSet<&str> = fleet.truth.maps.iter().map(|m| m.name.as_str()).collect();
        let other = sim
            .edges
            .iter()
            .filter(|e| !names.contains(e.target.as_str()));
        let accepted = other.clone().filter(|e| e.accepted).count();
        let joined = joined_with_distractors(&sim.graph, &names);
        println!(
            "  registrations onto maps of other places: {} ({accepted} accepted); \
             components joining fleet maps with them: {joined}",
            other.count(),
        );
        (sim, Some(joined))
    };
    let s = score(
        &fleet.truth,
        &placements_of(&sim.graph),
        &fleet.frames,
        args.min_overlap,
    );
    let (registrations, accepted) = registration_counts(&sim.edges);
    if let (0, Some(path)) = (seed, &args.edges_out) {
        write_edges(path, &fleet.truth, &fleet.frames, &sim.edges)?;
    }
    print_score(
        &format!("order {seed}"),
        &s,
        Some((registrations, accepted, sim.seconds)),
    );
    print_closures(&fleet.truth, &fleet.frames, &sim.edges);
    print_via_components(fleet, &sim.edges);
    Ok(json!({
        "seed": seed,
        "stored_first": distractors.len(),
        "joined_with_distractors": joined,
        "registrations": registrations,
        "closures": sim.edges.len() - registrations,
        "accepted": accepted,
        "seconds": sim.seconds,
        "score": s,
    }))
}

/// The registrations made against merged components (`candidates.components`), if any.
fn print_via_components(fleet: &LoadedFleet, edges: &[SimEdge]) {
    let via: Vec<_> = edges
        .iter()
        .filter(|e| e.via_component > 0)
        .cloned()
        .collect();
    if !via.is_empty() {
        let v = pair_summary(&fleet.truth, &fleet.frames, &via);
        println!(
            "  against merged components: {} registrations, {} right ({} accepted), \
             {} wrong accepted",
            via.len(),
            v.right,
            v.right_accepted,
            v.wrong_accepted
        );
    }
}

struct PairSummary {
    right: usize,
    right_accepted: usize,
    wrong_accepted: usize,
    near_misses: usize,
    median_right_rot: f64,
}

/// The registrations among `edges` (loop closures are not registrations), and how many of
/// them were accepted.
fn registration_counts(edges: &[SimEdge]) -> (usize, usize) {
    let registrations = edges.iter().filter(|e| !e.closure);
    (
        registrations.clone().count(),
        registrations.filter(|e| e.accepted).count(),
    )
}

/// One line on the loop closures among `edges` (none: no line): tried, right, accepted.
fn print_closures(
    truth: &FleetTruth,
    frames: &BTreeMap<String, MapFrame>,
    edges: &[model::merge::simulate::SimEdge],
) {
    let closures: Vec<_> = edges.iter().filter(|e| e.closure).cloned().collect();
    if !closures.is_empty() {
        let c = pair_summary(truth, frames, &closures);
        println!(
            "  loop closures: {} tried, {} accepted, {} right ({} accepted), {} wrong accepted",
            closures.len(),
            closures.iter().filter(|e| e.accepted).count(),
            c.right,
            c.right_accepted,
            c.wrong_accepted
        );
    }
}

fn pair_summary(
    truth: &FleetTruth,
    frames: &BTreeMap<String, MapFrame>,
    edges: &[model::merge::simulate::SimEdge],
) -> PairSummary {
    let by_name: BTreeMap<&str, &MapTruth> =
        truth.maps.iter().map(|m| (m.name.as_str(), m)).collect();
    let mut s = PairSummary {
        right: 0,
        right_accepted: 0,
        wrong_accepted: 0,
        near_misses: 0,
        median_right_rot: f64::NAN,
    };
    let mut rots = Vec::new();
    for e in edges {
        let (Some(a), Some(b), Some(est)) = (
            by_name.get(e.source.as_str()),
            by_name.get(e.target.as_str()),
            e.target_from_source,
        ) else {
            continue;
        };
        let (rot, trans) = relative_pose_error(a, b, &est, frames);
        let right = a.place == b.place
            && rot < model::eval::metrics::RR_ROTATION_DEG
            && trans < model::eval::metrics::RR_TRANSLATION;
        if right {
            s.right += 1;
            s.right_accepted += usize::from(e.accepted);
            rots.push(rot);
        } else {
            s.wrong_accepted += usize::from(e.accepted);
            s.near_misses += usize::from(rot < model::eval::metrics::RR_ROTATION_DEG);
        }
    }
    rots.sort_by(f64::total_cmp);
    if !rots.is_empty() {
        s.median_right_rot = rots[rots.len() / 2];
    }
    s
}

/// One JSON line per registration: evidence, truth overlap and whether the pose is right.
fn write_edges(
    path: &std::path::Path,
    truth: &FleetTruth,
    frames: &BTreeMap<String, MapFrame>,
    edges: &[model::merge::simulate::SimEdge],
) -> Result<(), Failure> {
    let by_name: BTreeMap<&str, &MapTruth> =
        truth.maps.iter().map(|m| (m.name.as_str(), m)).collect();
    let mut out = String::new();
    for e in edges {
        let (Some(&source), Some(&target)) = (
            by_name.get(e.source.as_str()),
            by_name.get(e.target.as_str()),
        ) else {
            continue;
        };
        let same_place = source.place == target.place;
        let pose_error = |est: Option<Sim3>| match est {
            Some(est) if same_place => relative_pose_error(source, target, &est, frames),
            _ => (f64::INFINITY, f64::INFINITY),
        };
        let is_right = |(rot, trans): (f64, f64)| {
            rot < model::eval::metrics::RR_ROTATION_DEG
                && trans < model::eval::metrics::RR_TRANSLATION
        };
        let (rot, trans) = pose_error(e.target_from_source);
        let right = is_right((rot, trans));
        let line = json!({
            "source": e.source, "target": e.target, "same_place": same_place,
            "truth_overlap": truth.overlap(&e.source, &e.target),
            "found": e.target_from_source.is_some(), "right": right,
            "rotation_error_deg": if rot.is_finite() { json!(rot) } else { json!(null) },
            "inliers": e.evidence.inliers, "inlier_ratio": e.evidence.inlier_ratio,
            "fitness": e.evidence.fitness, "overlap": e.overlap, "violation": e.evidence.violation,
            "ambiguity": e.evidence.ambiguity, "stability": e.evidence.stability,
            "tight_score": e.evidence.tight_score,
            "normal_agreement": e.evidence.normal_agreement, "residual": e.evidence.residual,
            "scale": e.target_from_source.map(|t| t.scale),
            "target_from_source": e.target_from_source.map(|t| t.matrix_rows()),
            "scores": e.scores.map(|(a, b)| [a, b]),
            "agreement": e.agreement.map(|(r, t)| [r, t]),
            "directions": e.directions.map(|(r, t)| [r, t]),
            "other_direction": e.other_direction.map(|t| t.matrix_rows()),
            "other_right": e.other_direction.map(|t| is_right(pose_error(Some(t)))),
            "accepted": e.accepted, "tentative": e.tentative, "score": e.evidence.score,
            "confidence": e.confidence,
            "reason": e.reason, "via_component": e.via_component, "closure": e.closure,
        });
        out.push_str(&line.to_string());
        out.push('\n');
    }
    std::fs::write(path, out).map_err(|e| Failure::runtime(format!("{}: {e}", path.display())))
}

fn places(truth: &FleetTruth) -> usize {
    truth
        .maps
        .iter()
        .map(|m| m.place.as_str())
        .collect::<std::collections::BTreeSet<_>>()
        .len()
}

fn print_score(label: &str, s: &FleetScore, run: Option<(usize, usize, f64)>) {
    let extra = run.map_or(String::new(), |(r, a, secs)| {
        format!("  registrations {r} (accepted {a})  {secs:.1} s")
    });
    println!(
        "{label}: pair recall {:.1} % ({}/{})  wrong-pose pairs {} of {} linked ({:.1} %)  \
         false merges {}  components {} (perfect {}, places {})  median rot err {:.2}°{extra}",
        100.0 * s.pair_recall,
        s.right_pairs,
        s.overlapping_pairs,
        s.wrong_pose_pairs,
        s.linked_pairs,
        100.0 * s.wrong_pose_rate,
        s.false_merges,
        s.components,
        s.expected_components,
        s.places,
        s.median_rotation_error_deg,
    );
    for w in &s.wrong_pairs {
        println!(
            "  wrong pose: {} – {} (overlap {:.2}): {:.2}°, translation {:.3} ({:.3} seen from \
             the second map)",
            w.a,
            w.b,
            w.overlap,
            w.rotation_error_deg,
            w.translation_error,
            w.translation_error_reverse
        );
    }
}

fn print_mean(runs: &[serde_json::Value]) {
    let n = runs.len().max(1) as f64;
    let mean = |f: &dyn Fn(&serde_json::Value) -> f64| runs.iter().map(f).sum::<f64>() / n;
    let field =
        |k: &'static str| move |r: &serde_json::Value| r["score"][k].as_f64().unwrap_or(0.0);
    println!(
        "mean of {} order(s): pair recall {:.1} %  wrong-pose rate {:.1} %  false merges {:.2}  \
         components {:.1}  registrations {:.1}  {:.1} s",
        runs.len(),
        100.0 * mean(&field("pair_recall")),
        100.0 * mean(&field("wrong_pose_rate")),
        mean(&field("false_merges")),
        mean(&field("components")),
        mean(&|r| r["registrations"].as_f64().unwrap_or(0.0)),
        mean(&|r| r["seconds"].as_f64().unwrap_or(0.0)),
    );
}

/// Every map's component and pose in `graph`, by map id.
/// How many of the graph's edges have each status (switched-off loop edges counted apart from
/// the other rejected ones).
fn edge_statuses(built: &MapGraph) -> BTreeMap<&'static str, usize> {
    let mut counts = BTreeMap::new();
    for e in &built.edges {
        let key = if e.reason.starts_with(graph::SWITCHED_OFF) {
            graph::SWITCHED_OFF
        } else {
            e.status.as_str()
        };
        *counts.entry(key).or_insert(0) += 1;
    }
    counts
}

fn placements_of(graph: &MapGraph) -> BTreeMap<String, Placement> {
    graph
        .nodes
        .iter()
        .map(|n| {
            (
                n.map_id.clone(),
                Placement {
                    component: n.component_id.clone(),
                    component_from_map: n.component_from_map,
                },
            )
        })
        .collect()
}

/// Registrations written by [`write_edges`], back as the simulation's edges.
fn read_edges(path: &std::path::Path) -> Result<Vec<SimEdge>, Failure> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Failure::input(format!("{}: {e}", path.display())))?;
    let bad = |line: usize, what: &str| {
        Failure::input(format!("{}:{}: {what}", path.display(), line + 1))
    };
    let mut out = Vec::new();
    for (line, row) in text
        .lines()
        .enumerate()
        .filter(|(_, r)| !r.trim().is_empty())
    {
        let v: serde_json::Value =
            serde_json::from_str(row).map_err(|e| bad(line, &e.to_string()))?;
        let text_field = |k: &str| {
            v[k].as_str()
                .map(str::to_string)
                .ok_or_else(|| bad(line, &format!("no string {k:?}")))
        };
        let number = |k: &str| v[k].as_f64().unwrap_or(0.0);
        let flag = |k: &str| v[k].as_bool().unwrap_or(false);
        let pair = |k: &str| {
            v[k].as_array()
                .filter(|a| a.len() == 2)
                .and_then(|a| Some((a[0].as_f64()?, a[1].as_f64()?)))
        };
        let matrix = |k: &str| match v[k].as_array() {
            None => Ok(None),
            Some(rows) => {
                let m: Vec<f64> = rows
                    .iter()
                    .flat_map(|r| r.as_array().cloned().unwrap_or_default())
                    .filter_map(|x| x.as_f64())
                    .collect();
                if m.len() != 16 {
                    return Err(bad(line, &format!("{k} is not a 4x4 matrix")));
                }
                Ok(Some(sim3_from_rows(&m)))
            }
        };
        let target_from_source = matrix("target_from_source")?;
        let other_direction = matrix("other_direction")?;
        out.push(SimEdge {
            source: text_field("source")?,
            target: text_field("target")?,
            target_from_source,
            evidence: model::merge::evidence::Evidence {
                score: number("score"),
                tight_score: number("tight_score"),
                normal_agreement: number("normal_agreement"),
                residual: number("residual"),
                violation: number("violation"),
                inliers: number("inliers") as usize,
                inlier_ratio: number("inlier_ratio"),
                fitness: number("fitness"),
                direction_disagreement: pair("directions").map(|(rotation_deg, translation)| {
                    model::merge::gate::Agreement {
                        rotation_deg,
                        translation,
                    }
                    .disagreement()
                }),
                ambiguity: number("ambiguity"),
                stability: v["stability"].as_f64(),
            },
            overlap: number("overlap"),
            scores: pair("scores"),
            agreement: pair("agreement"),
            directions: pair("directions"),
            other_direction,
            accepted: flag("accepted"),
            tentative: flag("tentative"),
            confidence: number("confidence"),
            reason: v["reason"].as_str().unwrap_or_default().to_string(),
            via_component: number("via_component") as usize,
            closure: flag("closure"),
        });
    }
    Ok(out)
}

/// Placements by node name from a `GET /graph` response (`{"graphs": [{"nodes": [...]}]}`).
fn read_graph(path: &std::path::Path) -> Result<BTreeMap<String, Placement>, Failure> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Failure::input(format!("{}: {e}", path.display())))?;
    let doc: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Failure::input(format!("{}: {e}", path.display())))?;
    let mut out = BTreeMap::new();
    let graphs = doc["graphs"].as_array().cloned().unwrap_or_default();
    for node in graphs.iter().flat_map(|g| {
        g["nodes"]
            .as_array()
            .cloned()
            .unwrap_or_default()
            .into_iter()
    }) {
        let name = node["name"].as_str().unwrap_or_default().to_string();
        let m: Vec<f64> = node["component_from_map"]["matrix"]
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_f64()).collect())
            .unwrap_or_default();
        if m.len() != 16 {
            return Err(Failure::input(format!(
                "{}: node {name:?} has no 4x4 component_from_map matrix",
                path.display()
            )));
        }
        out.insert(
            name,
            Placement {
                component: node["component_id"].as_str().unwrap_or_default().into(),
                component_from_map: sim3_from_rows(&m),
            },
        );
    }
    Ok(out)
}

/// A Sim(3) from a row-major 4×4 `[[sR, t], [0, 1]]`.
fn sim3_from_rows(m: &[f64]) -> Sim3 {
    let sr = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let scale = sr.determinant().cbrt();
    let rotation = model::geometry::transform::nearest_rotation(&(sr / scale));
    Sim3::new(scale, rotation, Vector3::new(m[3], m[7], m[11]))
}

#[cfg(test)]
mod tests {
    use nalgebra::{Rotation3, Vector3};

    use super::*;

    fn map(name: &str, world_from_map: Sim3) -> MapTruth {
        MapTruth {
            name: name.into(),
            place: "room".into(),
            world_from_map,
            images: Vec::new(),
            points: 100,
            device_frame: None,
        }
    }

    /// `--edges-out` writes what `--replay` reads back, the other direction included, and
    /// judges both estimates against the truth.
    #[test]
    fn recorded_registrations_read_back_with_both_directions() {
        let world_from_b = Sim3::new(
            2.0,
            Rotation3::from_euler_angles(0.1, 0.2, 0.3),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let truth = FleetTruth {
            maps: vec![map("a", Sim3::identity()), map("b", world_from_b)],
            pairs: Vec::new(),
        };
        let b_from_a = world_from_b.inverse();
        let wrong = Sim3::new(
            1.0,
            Rotation3::from_euler_angles(0.0, 0.0, 1.0),
            Vector3::zeros(),
        );
        let mut edge = SimEdge {
            target_from_source: Some(b_from_a),
            other_direction: Some(wrong),
            directions: Some((57.3, 2.0)),
            accepted: true,
            confidence: 0.97,
            ..SimEdge::unregistered("a", "b")
        };
        edge.evidence.inliers = 12;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("edges.jsonl");
        write_edges(&path, &truth, &BTreeMap::new(), &[edge.clone()]).unwrap();
        let line: serde_json::Value =
            serde_json::from_str(std::fs::read_to_string(&path).unwrap().trim()).unwrap();
        assert_eq!(line["right"], true);
        assert_eq!(line["other_right"], false);
        let back = read_edges(&path).unwrap();
        assert_eq!(back.len(), 1);
        let close = |x: Option<Sim3>, y: Sim3| {
            let x = x.unwrap();
            (x.matrix() - y.matrix()).abs().max() < 1e-9
        };
        assert!(close(back[0].target_from_source, b_from_a));
        assert!(close(back[0].other_direction, wrong));
        assert_eq!(back[0].directions, edge.directions);
        assert_eq!(back[0].evidence.inliers, 12);
        assert!(back[0].evidence.direction_disagreement.unwrap() > 10.0);
        assert!(back[0].accepted);
    }
}
