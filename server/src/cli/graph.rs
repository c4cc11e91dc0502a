//! `colabsfm bench graph`: what a new upload costs on its way to the graph when its tenant
//! already holds many maps. A SQLite store is filled with `--maps` generated maps in places
//! of `--maps-per-place`, each with `--registrations-per-map` stored registrations (accepted
//! onto earlier maps of its place at their true relative pose, the rest rejected onto other
//! places with a transform: evidence); then each of `--uploads` new maps of existing places
//! is stored, its candidates chosen, its registrations stored (their results generated, not
//! computed: a registration's own cost does not depend on the tenant's size, see `colabsfm
//! speed`) and the graph brought up to date, timed step by step. The graph step runs twice
//! on the same store in the same run: through the server's incremental cache
//! (`merge.graph_cache`, default) and as a whole rebuild (`merge.graph_cache = 0`), and the
//! two graphs are compared.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use colabsfm_server::app::{App, AppState, NetworkStatus};
use colabsfm_server::config::Config;
use colabsfm_server::domain::Origin;
use colabsfm_server::store::{Inserted, MapMeta, MapQuota, NewMap, RegistrationRow, Store};
use model::geometry::stats::median_in_place;
use model::merge::descriptor::GlobalDescriptor;
use model::registration::method::{Method, RecordedMethod, ResolvedMethod};
use model::{Mode, PointCloud, Sim3};
use nalgebra::{Point3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::Failure;

#[derive(Debug, clap::Args)]
pub struct GraphBenchArgs {
    /// Maps stored before the measured uploads.
    #[arg(long, default_value_t = 10_000)]
    pub maps: usize,
    /// Maps per place (one component each).
    #[arg(long, default_value_t = 5)]
    pub maps_per_place: usize,
    /// Registrations stored per map, onto earlier maps.
    #[arg(long, default_value_t = 8)]
    pub registrations_per_map: usize,
    /// Uploads measured, each of an existing place.
    #[arg(long, default_value_t = 7)]
    pub uploads: usize,
    /// Points per generated map.
    #[arg(long, default_value_t = 300)]
    pub points: usize,
    /// SQLite file to fill (default: one in a temporary folder, removed after). Must not exist.
    #[arg(long)]
    pub db: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// One generated map: its cloud (map frame), where its frame sits in its place's world.
struct Generated {
    place: usize,
    cloud: PointCloud,
    world_from_map: Sim3,
}

fn random_pose(rng: &mut ChaCha8Rng) -> Sim3 {
    let axis = nalgebra::Unit::new_normalize(Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(0.1..1.0),
    ));
    Sim3::new(
        rng.random_range(0.5..2.0),
        Rotation3::from_axis_angle(&axis, rng.random_range(-3.0..3.0)),
        Vector3::new(
            rng.random_range(-20.0..20.0),
            rng.random_range(-20.0..20.0),
            rng.random_range(-20.0..20.0),
        ),
    )
}

/// A map of `place`: points about six blobs of the place (seeded by the place), seen from
/// a random part of it, in a random frame.
fn generate(place: usize, points: usize, rng: &mut ChaCha8Rng) -> Result<Generated, Failure> {
    let mut scene = ChaCha8Rng::seed_from_u64(place as u64 ^ 0x9e37_79b9);
    let blobs: Vec<(Vector3<f64>, f64)> = (0..6)
        .map(|_| {
            let c = Vector3::new(
                scene.random_range(-3.0..3.0),
                scene.random_range(-3.0..3.0),
                scene.random_range(-1.0..1.0),
            );
            (c, scene.random_range(0.2..0.8))
        })
        .collect();
    let world_from_map = random_pose(rng);
    let map_from_world = world_from_map.inverse();
    let shift = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        0.0,
    );
    let pts: Vec<Point3<f64>> = (0..points)
        .map(|_| {
            let (c, r) = blobs[rng.random_range(0..blobs.len())];
            let p = c
                + shift
                + Vector3::new(
                    rng.random_range(-r..r),
                    rng.random_range(-r..r),
                    rng.random_range(-r..r),
                );
            map_from_world.apply(&Point3::from(p))
        })
        .collect();
    let cloud = PointCloud::without_viewpoints(pts)
        .map_err(|e| Failure::input(format!("generated map: {e}")))?;
    Ok(Generated {
        place,
        cloud,
        world_from_map,
    })
}

/// The registrations of map `i` onto earlier maps: of its place accepted at the true pose,
/// then rejected ones with a wrong transform onto random others, `per_map` in all.
fn registrations(
    tenant: &str,
    ids: &[String],
    maps: &[Generated],
    i: usize,
    per_map: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<RegistrationRow> {
    let mut targets: Vec<(usize, bool)> = (0..i)
        .rev()
        .filter(|&j| maps[j].place == maps[i].place)
        .take(per_map)
        .map(|j| (j, true))
        .collect();
    while targets.len() < per_map && i > targets.len() {
        let j = rng.random_range(0..i);
        if maps[j].place != maps[i].place && !targets.iter().any(|&(k, _)| k == j) {
            targets.push((j, false));
        }
    }
    targets
        .into_iter()
        .map(|(j, right)| {
            let mut row = RegistrationRow::unregistered(
                tenant,
                Origin::Auto,
                Mode::Sim3,
                RecordedMethod::new(Method::Fpfh),
                String::new(),
            );
            row.source_map_id = Some(ids[i].clone());
            row.target_map_id = Some(ids[j].clone());
            let truth = maps[j].world_from_map.inverse() * maps[i].world_from_map;
            row.set_transform(&if right { truth } else { random_pose(rng) });
            row.quality.accepted = right;
            row.quality.score = if right { 0.8 } else { 0.2 };
            row.quality.confidence = row.quality.score;
            row
        })
        .collect()
}

/// Stores a generated map with its descriptor (place words included, as an upload's).
async fn store_map(
    store: &Store,
    tenant: &str,
    name: &str,
    map: &Generated,
    descriptor: &GlobalDescriptor,
) -> Result<MapMeta, Failure> {
    let json = serde_json::to_string(descriptor)
        .map_err(|e| Failure::runtime(format!("descriptor: {e}")))?;
    match store
        .insert_map(NewMap {
            tenant_id: tenant,
            name,
            format: "ply",
            cloud: &map.cloud,
            descriptor: &json,
            labels: "{}",
            geo: None,
            device_frame: None,
            idempotency: None,
            quota: MapQuota::NONE,
        })
        .await
        .map_err(store_failure)?
    {
        Inserted::Map(m) => Ok(m),
        other => Err(Failure::runtime(format!("map not stored: {other:?}"))),
    }
}

fn store_failure(e: impl std::fmt::Display) -> Failure {
    Failure::runtime(format!("store: {e}"))
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn median(mut v: Vec<f64>) -> f64 {
    median_in_place(&mut v).unwrap_or(f64::NAN)
}

pub fn bench(args: GraphBenchArgs) -> Result<ExitCode, Failure> {
    if args.maps_per_place == 0 || args.uploads == 0 {
        return Err(Failure::input(
            "--maps-per-place and --uploads must be at least 1",
        ));
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Failure::runtime(format!("runtime: {e}")))?;
    runtime.block_on(run(args))
}

async fn run(args: GraphBenchArgs) -> Result<ExitCode, Failure> {
    // The default file goes in the system's temporary folder and is removed at the end.
    let temporary = args.db.is_none();
    let path = args.db.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("colabsfm-bench-graph-{}.db", std::process::id()))
    });
    if path.exists() {
        return Err(Failure::input(format!("{} exists already", path.display())));
    }
    let result = fill_and_measure(&args, &path).await;
    if temporary {
        for suffix in ["", "-wal", "-shm"] {
            let _ = std::fs::remove_file(format!("{}{suffix}", path.display()));
        }
    }
    result
}

async fn fill_and_measure(
    args: &GraphBenchArgs,
    path: &std::path::Path,
) -> Result<ExitCode, Failure> {
    let store = Store::open(&format!("sqlite://{}", path.display()))
        .await
        .map_err(store_failure)?;
    let tenant = store
        .create_tenant("bench")
        .await
        .map_err(store_failure)?
        .id;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let places = args.maps.div_ceil(args.maps_per_place).max(1);
    let started = Instant::now();
    let mut maps: Vec<Generated> = (0..args.maps)
        .map(|i| generate(i / args.maps_per_place, args.points, &mut rng))
        .collect::<Result<_, _>>()?;
    let descriptors: Vec<GlobalDescriptor> = maps
        .par_iter()
        .map(|m| GlobalDescriptor::compute(&m.cloud))
        .collect();
    let mut ids = Vec::with_capacity(args.maps);
    for (i, (m, d)) in maps.iter().zip(&descriptors).enumerate() {
        ids.push(store_map(&store, &tenant, &format!("m{i}"), m, d).await?.id);
    }
    let mut rows = Vec::new();
    for i in 0..args.maps {
        rows.extend(registrations(
            &tenant,
            &ids,
            &maps,
            i,
            args.registrations_per_map,
            &mut rng,
        ));
    }
    store
        .insert_registrations(&rows)
        .await
        .map_err(store_failure)?;
    eprintln!(
        "stored {} maps of {places} places and {} registrations in {:.1} s",
        args.maps,
        rows.len(),
        started.elapsed().as_secs_f64()
    );
    let network = NetworkStatus {
        model: String::new(),
        auto: ResolvedMethod::Fpfh,
        unavailable: Some("not loaded by bench graph".into()),
    };
    let incremental: App = AppState::new(Config::default(), store.clone(), network.clone());
    let mut whole_cfg = Config::default();
    whole_cfg.merge.graph_cache = 0;
    let whole: App = AppState::new(whole_cfg, store.clone(), network);
    // Warm: the descriptor caches and the incremental graph's first (whole) read.
    let t = Instant::now();
    incremental
        .build_graph(&tenant)
        .await
        .map_err(store_failure)?;
    eprintln!("first graph build (every row read): {:.0} ms", ms_since(t));
    whole.build_graph(&tenant).await.map_err(store_failure)?;
    let mut steps: Vec<[f64; 8]> = Vec::new();
    let mut identical = true;
    let mut rebuilt = Vec::new();
    for u in 0..args.uploads {
        let i = maps.len();
        let place = rng.random_range(0..places);
        maps.push(generate(place, args.points, &mut rng)?);
        let d = GlobalDescriptor::compute(&maps[i].cloud);
        let t = Instant::now();
        let meta = store_map(&store, &tenant, &format!("upload{u}"), &maps[i], &d).await?;
        let insert = ms_since(t);
        ids.push(meta.id.clone());
        let t = Instant::now();
        let candidates = incremental
            .merge_candidates(&tenant, &meta, &d)
            .await
            .map_err(store_failure)?;
        let choose = ms_since(t);
        let new_rows = registrations(&tenant, &ids, &maps, i, candidates.len(), &mut rng);
        let t = Instant::now();
        store
            .insert_registrations(&new_rows)
            .await
            .map_err(store_failure)?;
        let store_rows = ms_since(t);
        let t = Instant::now();
        let fast = incremental
            .build_graph(&tenant)
            .await
            .map_err(store_failure)?;
        let graph_incremental = ms_since(t);
        let t = Instant::now();
        let slow = whole.build_graph(&tenant).await.map_err(store_failure)?;
        let graph_whole = ms_since(t);
        identical &= fast.graph == slow.graph;
        rebuilt.push((
            fast.stats.built,
            fast.stats.built_maps,
            fast.stats.regions,
            fast.fetched,
        ));
        // The reads inside a build, alone.
        let t = Instant::now();
        store.list_maps(&tenant).await.map_err(store_failure)?;
        let list_maps = ms_since(t);
        let t = Instant::now();
        store
            .graph_registration_ids(&tenant)
            .await
            .map_err(store_failure)?;
        let list_ids = ms_since(t);
        let t = Instant::now();
        store
            .graph_registrations(&tenant)
            .await
            .map_err(store_failure)?;
        let read_rows = ms_since(t);
        steps.push([
            insert,
            choose,
            store_rows,
            graph_incremental,
            graph_whole,
            list_maps,
            list_ids,
            read_rows,
        ]);
    }
    let col = |k: usize| median(steps.iter().map(|s| s[k]).collect());
    let total_rows = store
        .count_registrations(&tenant)
        .await
        .map_err(store_failure)?;
    println!(
        "bench graph: {} maps ({} per place), {total_rows} registrations stored, {} uploads; \
         median ms per upload",
        maps.len(),
        args.maps_per_place,
        args.uploads
    );
    println!("| step | ms |");
    println!("|---|---:|");
    println!("| store the map | {:.2} |", col(0));
    println!(
        "| choose its candidates (descriptors cached, a scan) | {:.2} |",
        col(1)
    );
    println!("| store its registrations' rows | {:.2} |", col(2));
    println!("| graph updated, incremental (default) | {:.2} |", col(3));
    println!(
        "| graph rebuilt whole (`merge.graph_cache = 0`) | {:.2} |",
        col(4)
    );
    println!("| of which: list the maps | {:.2} |", col(5));
    println!(
        "| of which: list the graph rows' ids (incremental) | {:.2} |",
        col(6)
    );
    println!("| of which: read every graph row (whole) | {:.2} |", col(7));
    println!(
        "upload to graph, without the registrations' own compute: {:.1} ms incremental, \
         {:.1} ms whole ({:.2}x)",
        col(0) + col(1) + col(2) + col(3),
        col(0) + col(1) + col(2) + col(4),
        (col(0) + col(1) + col(2) + col(3)) / (col(0) + col(1) + col(2) + col(4)),
    );
    for (u, (built, built_maps, regions, fetched)) in rebuilt.iter().enumerate() {
        println!(
            "upload {u}: {built} of {regions} regions rebuilt ({built_maps} maps), {fetched} rows fetched"
        );
    }
    println!(
        "incremental and whole graphs identical: {}",
        if identical { "yes" } else { "NO" }
    );
    Ok(if identical {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
