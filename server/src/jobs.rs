//! The worker pool: N OS threads (off the async runtime) that claim jobs from the persistent
//! queue, run registrations, and record the results.
//!
//! Each worker is a dedicated thread with its own state (a model session, when the method needs
//! one, lives for the thread's lifetime inside the pipeline). A claimed job holds a lease that a
//! heartbeat renews while it runs; a job whose process died is claimed again once its lease
//! expires (and at start-up, [`crate::store::Store::requeue_all_running`] re-queues the jobs of a
//! previous run of the same SQLite file at once). A panic inside the pipeline is caught and
//! counts as a failed attempt.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use model::pipeline::{RegisterOptions, Registrar, Registration};
use model::prepare::{PrepareOptions, Prepared};
use model::spatial::KdIndex;
use model::Sim3;
use tokio::runtime::Handle;

use crate::app::{App, RegisterJob};
use crate::config::MergeConfig;
use crate::metrics::Cache;
use crate::store::{new_id, now_ms, JobRow, RegistrationRow};

/// How a job attempt ended without a registration.
#[derive(Debug, thiserror::Error)]
enum JobError {
    /// Retrying cannot help (bad request, map deleted).
    #[error("{0}")]
    Permanent(String),
    /// Retry while attempts remain (storage hiccup).
    #[error("{0}")]
    Transient(String),
}

/// A running worker pool.
pub struct WorkerPool {
    threads: Vec<std::thread::JoinHandle<()>>,
    exited: std::sync::mpsc::Receiver<()>,
}

impl WorkerPool {
    /// Starts `app.workers` worker threads that use `rt` for database calls. The first worker
    /// takes `first` (loaded by the caller, whose state `app.network` describes); the others
    /// load their own network matcher when `first` has one.
    pub fn start(app: App, rt: Handle, first: Registrar) -> std::io::Result<Self> {
        let (tx, exited) = std::sync::mpsc::channel();
        let mut threads = Vec::new();
        let mut first = Some(first);
        for i in 0..app.workers {
            let app = app.clone();
            let rt = rt.clone();
            let tx = tx.clone();
            let given = first.take();
            threads.push(
                std::thread::Builder::new()
                    .name(format!("colabsfm-worker-{i}"))
                    .spawn(move || {
                        // Each worker owns its ONNX sessions and its encoder and FPFH
                        // caches (Session::run takes &mut self).
                        let registrar = given.unwrap_or_else(|| {
                            match &app.network.unavailable {
                                None => crate::network::registrar(&app.config.network.settings()),
                                Some(why) => Registrar::without_network(why.clone()),
                            }
                            .with_fpfh_cache(app.config.registration.fpfh_cache)
                        });
                        worker_loop(&app, &rt, i, registrar);
                        let _ = tx.send(());
                    })?,
            );
        }
        Ok(Self { threads, exited })
    }

    /// Waits up to `grace` for every worker to finish its current job (workers stop claiming
    /// once `app.shutting_down` is set). True when all exited.
    pub fn wait(self, grace: Duration) -> bool {
        let deadline = Instant::now() + grace;
        let mut left = self.threads.len();
        while left > 0 {
            let now = Instant::now();
            if now >= deadline || self.exited.recv_timeout(deadline - now).is_err() {
                return false;
            }
            left -= 1;
        }
        for t in self.threads {
            let _ = t.join();
        }
        true
    }
}

fn worker_loop(app: &App, rt: &Handle, index: usize, mut registrar: Registrar) {
    let lease = Duration::from_secs_f64(app.config.jobs.lease_s);
    tracing::debug!(worker = index, methods = ?registrar.available(), "worker started");
    while !app.is_shutting_down() {
        // Register interest before claiming so a job queued in between wakes us.
        let claimed = rt.block_on(async {
            let notified = app.queue_notify.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            match app.store.claim_job(lease).await {
                Ok(Some(job)) => Ok(Some(job)),
                Ok(None) => {
                    let _ = tokio::time::timeout(Duration::from_millis(500), notified).await;
                    Ok(None)
                }
                Err(e) => Err(e),
            }
        });
        match claimed {
            Ok(Some(job)) => run_job(app, rt, &mut registrar, job, lease),
            Ok(None) => {}
            Err(e) => {
                tracing::error!(error = %e, "cannot claim a job");
                std::thread::sleep(Duration::from_millis(500));
            }
        }
    }
    tracing::debug!(worker = index, "worker stopped");
}

/// (hits, misses) of the registrar's per-cloud caches since it was created.
fn cache_stats(registrar: &Registrar) -> [(Cache, (u64, u64)); 2] {
    let encoder = registrar.network().map_or((0, 0), |n| n.cache_stats());
    [
        (Cache::Encoder, encoder),
        (Cache::Fpfh, registrar.fpfh_cache_stats()),
    ]
}

fn run_job(app: &App, rt: &Handle, registrar: &mut Registrar, job: JobRow, lease: Duration) {
    let span = tracing::info_span!("job", job_id = %job.id, tenant = %job.tenant_id, attempt = job.attempts);
    let _enter = span.enter();
    if let Ok(mut r) = app.running.lock() {
        r.push(job.id.clone());
    }
    let (stop_tx, mut stop_rx) = tokio::sync::oneshot::channel::<()>();
    {
        let store = app.store.clone();
        let id = job.id.clone();
        rt.spawn(async move {
            loop {
                tokio::select! {
                    _ = &mut stop_rx => break,
                    _ = tokio::time::sleep(lease / 3) => {
                        if let Err(e) = store.extend_lease(&id, lease).await {
                            tracing::warn!(job_id = %id, error = %e, "cannot renew lease");
                        }
                    }
                }
            }
        });
    }
    let started = Instant::now();
    let before = cache_stats(registrar);
    let outcome = catch_unwind(AssertUnwindSafe(|| execute(app, rt, registrar, &job)));
    let _ = stop_tx.send(());
    let after = cache_stats(registrar);
    for ((cache, (h0, m0)), (_, (h1, m1))) in before.into_iter().zip(after) {
        app.metrics
            .cache_lookups(cache, h1.saturating_sub(h0), m1.saturating_sub(m0));
    }
    let seconds = started.elapsed().as_secs_f64();
    match outcome {
        Ok(Ok(row)) => match rt.block_on(app.store.complete_job(&job.id, &row)) {
            Ok(true) => {
                app.metrics.registration_seconds.observe(seconds);
                let counter = if row.accepted {
                    &app.metrics.registrations_accepted
                } else {
                    &app.metrics.registrations_rejected
                };
                counter.fetch_add(1, Ordering::Relaxed);
                tracing::info!(
                    registration_id = %row.id,
                    accepted = row.accepted,
                    inliers = row.inliers,
                    reason = %row.reason,
                    seconds,
                    "registration done"
                );
                if row.source_map_id.is_some() && row.target_map_id.is_some() {
                    let _ = app.changes.send(crate::app::GraphChange {
                        tenant_id: row.tenant_id.clone(),
                        kind: "registration_added",
                        map_id: row.source_map_id.clone().unwrap_or_default(),
                        registration_id: row.id.clone(),
                    });
                }
            }
            Ok(false) => tracing::warn!("job was no longer running; result dropped"),
            Err(e) => {
                tracing::error!(error = %e, "cannot store the result");
                let _ = rt.block_on(app.store.fail_job(
                    &job.id,
                    &format!("cannot store result: {e}"),
                    true,
                ));
            }
        },
        Ok(Err(e)) => {
            app.metrics.jobs_failed.fetch_add(1, Ordering::Relaxed);
            let retry = matches!(e, JobError::Transient(_));
            tracing::warn!(error = %e, retry, "job attempt failed");
            let _ = rt.block_on(app.store.fail_job(&job.id, &e.to_string(), retry));
        }
        Err(panic) => {
            app.metrics.jobs_failed.fetch_add(1, Ordering::Relaxed);
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            tracing::error!(panic = %msg, "registration panicked");
            let _ = rt.block_on(app.store.fail_job(
                &job.id,
                &format!("internal error: {msg}"),
                true,
            ));
        }
    }
    if let Ok(mut r) = app.running.lock() {
        r.retain(|x| x != &job.id);
    }
    let _ = app.job_finished.send(job.id.clone());
}

/// Either a prepared map or the reason registration cannot use it.
type Side = Result<Arc<Prepared>, String>;

fn prepare_options(app: &App) -> PrepareOptions {
    let r = &app.config.registration;
    #[allow(clippy::needless_update)]
    PrepareOptions {
        max_points: r.prepare_max_points,
        normal_neighbours: r.normal_neighbours,
        seed: r.seed,
        ..Default::default()
    }
}

/// Prepared map from the in-memory cache, the store's cache, or by preparing (and caching) it.
fn prepared_map(
    app: &App,
    rt: &Handle,
    tenant: &str,
    id: &str,
    opts: &PrepareOptions,
) -> Result<Side, JobError> {
    if let Some(p) = app.prepared.lock().ok().and_then(|c| c.get(id)) {
        return Ok(Ok(p));
    }
    let key = serde_json::to_string(opts).map_err(|e| JobError::Permanent(e.to_string()))?;
    let cached = rt
        .block_on(app.store.load_prepared(tenant, id))
        .map_err(|e| JobError::Transient(e.to_string()))?
        .ok_or_else(|| JobError::Permanent(format!("map {id} no longer exists")))?;
    if let (Some(k), Some(blob)) = (&cached.options, &cached.blob) {
        if k == &key {
            match serde_json::from_slice::<Prepared>(blob) {
                Ok(p) => {
                    let p = Arc::new(p);
                    if let Ok(mut c) = app.prepared.lock() {
                        c.insert(id, p.clone());
                    }
                    return Ok(Ok(p));
                }
                Err(e) => {
                    tracing::warn!(map_id = %id, error = %e, "prepared cache unreadable; preparing again")
                }
            }
        }
    }
    let cloud = rt
        .block_on(app.store.load_cloud(tenant, id))
        .map_err(|e| JobError::Transient(e.to_string()))?
        .ok_or_else(|| JobError::Permanent(format!("map {id} no longer exists")))?;
    let prepared = {
        let _s = tracing::info_span!("prepare", map_id = %id, points = cloud.len()).entered();
        match model::prepare::prepare(&cloud, opts) {
            Ok(p) => p,
            Err(e) => return Ok(Err(format!("cannot prepare map {id}: {e}"))),
        }
    };
    match serde_json::to_vec(&prepared) {
        Ok(blob) => {
            if let Err(e) = rt.block_on(app.store.store_prepared(id, &key, &blob)) {
                tracing::warn!(map_id = %id, error = %e, "cannot cache the prepared map");
            }
        }
        Err(e) => tracing::warn!(map_id = %id, error = %e, "cannot serialise the prepared map"),
    }
    let p = Arc::new(prepared);
    if let Ok(mut c) = app.prepared.lock() {
        c.insert(id, p.clone());
    }
    Ok(Ok(p))
}

fn execute(
    app: &App,
    rt: &Handle,
    registrar: &mut Registrar,
    job: &JobRow,
) -> Result<RegistrationRow, JobError> {
    let req: RegisterJob = serde_json::from_slice(&job.request)
        .map_err(|e| JobError::Permanent(format!("unreadable job request: {e}")))?;
    let inline = rt
        .block_on(app.store.job_clouds(&job.id))
        .map_err(|e| JobError::Transient(e.to_string()))?;
    let popts = prepare_options(app);
    let mut sides: Vec<Side> = Vec::with_capacity(2);
    for (slot, map_id) in [(0i64, &req.source_map_id), (1i64, &req.target_map_id)] {
        let side = match map_id {
            Some(id) => prepared_map(app, rt, &job.tenant_id, id, &popts)?,
            None => {
                let cloud = inline
                    .iter()
                    .find(|(s, _)| *s == slot)
                    .map(|(_, c)| c)
                    .ok_or_else(|| {
                        JobError::Permanent(format!("job has no cloud in slot {slot}"))
                    })?;
                let _s =
                    tracing::info_span!("prepare", inline = slot, points = cloud.len()).entered();
                model::prepare::prepare(cloud, &popts)
                    .map(Arc::new)
                    .map_err(|e| {
                        format!(
                            "cannot prepare the {} cloud: {e}",
                            if slot == 0 { "source" } else { "target" }
                        )
                    })
            }
        };
        sides.push(side);
    }
    #[allow(clippy::needless_update)]
    let opts = RegisterOptions {
        mode: req.mode,
        method: req.method.clone(),
        prepare: popts,
        ..Default::default()
    };
    // The matcher that will run, and the model version recorded with the result (the network's
    // model name appended when it runs, also when it then fails).
    let method = registrar
        .resolve(&req.method)
        .map(str::to_string)
        .unwrap_or_else(|_| req.method.clone());
    let model_version = match (method.as_str(), registrar.network()) {
        ("network" | "hybrid", Some(n)) => format!(
            "{}/{}",
            app.config.registration.model_version,
            n.manifest().name
        ),
        _ => app.config.registration.model_version.clone(),
    };
    let mut row = RegistrationRow {
        id: new_id("reg"),
        tenant_id: job.tenant_id.clone(),
        source_map_id: req.source_map_id.clone(),
        target_map_id: req.target_map_id.clone(),
        origin: req.origin.clone(),
        mode: req.mode.as_str().to_string(),
        method: method.clone(),
        model_version,
        scale: 1.0,
        qw: 1.0,
        qx: 0.0,
        qy: 0.0,
        qz: 0.0,
        tx: 0.0,
        ty: 0.0,
        tz: 0.0,
        correspondences: 0,
        inliers: 0,
        inlier_ratio: 0.0,
        overlap: 0.0,
        accepted: false,
        reason: String::new(),
        source_points: 0,
        target_points: 0,
        timings: "[]".into(),
        candidates: "[]".into(),
        created_at: now_ms(),
    };
    let (src, tgt) = match (&sides[0], &sides[1]) {
        (Ok(s), Ok(t)) => (s.clone(), t.clone()),
        (Err(e), _) | (_, Err(e)) => {
            row.reason = e.clone();
            return Ok(row);
        }
    };
    row.source_points = src.cloud.len() as i64;
    row.target_points = tgt.cloud.len() as i64;
    let result = {
        let _s =
            tracing::info_span!("register", method = %opts.method, mode = %opts.mode).entered();
        registrar.register_prepared(&src, &tgt, &opts)
    };
    match result {
        Ok(reg) => {
            let overlap = estimate_overlap(
                &src,
                &tgt,
                &reg.target_from_source,
                app.config.merge.overlap_radius_spacings,
            );
            fill(&mut row, &reg, overlap, &app.config.merge);
        }
        Err(e) => row.reason = format!("registration failed: {e}"),
    }
    Ok(row)
}

fn fill(row: &mut RegistrationRow, reg: &Registration, overlap: f64, gate: &MergeConfig) {
    // SQLite stores NaN as NULL: a non-finite transform is recorded as identity (and rejected).
    let t = if reg.target_from_source.is_valid() {
        reg.target_from_source
    } else {
        Sim3::identity()
    };
    let q = t.quaternion();
    row.scale = t.scale;
    row.qw = q.w;
    row.qx = q.i;
    row.qy = q.j;
    row.qz = q.k;
    row.tx = t.translation.x;
    row.ty = t.translation.y;
    row.tz = t.translation.z;
    row.correspondences = reg.correspondences as i64;
    row.inliers = reg.inliers as i64;
    row.inlier_ratio = if reg.inlier_ratio.is_finite() {
        reg.inlier_ratio
    } else {
        0.0
    };
    row.overlap = if overlap.is_finite() { overlap } else { 0.0 };
    row.method = if reg.candidates.is_empty() {
        reg.method.clone()
    } else {
        format!("hybrid:{}", reg.method)
    };
    row.source_points = reg.source_points as i64;
    row.target_points = reg.target_points as i64;
    row.timings = serde_json::to_string(&reg.timings).unwrap_or_else(|_| "[]".into());
    row.candidates = serde_json::to_string(&reg.candidates).unwrap_or_else(|_| "[]".into());
    let reasons = quality_gate(reg, overlap, gate);
    row.accepted = reasons.is_empty();
    row.reason = reasons.join("; ");
}

/// The quality gate: every failed check, empty when accepted.
pub fn quality_gate(reg: &Registration, overlap: f64, gate: &MergeConfig) -> Vec<String> {
    let mut r = Vec::new();
    let t = &reg.target_from_source;
    if !t.is_valid() {
        r.push("transform is not finite".to_string());
    } else if t.scale > gate.max_scale_ratio || t.scale < 1.0 / gate.max_scale_ratio {
        r.push(format!(
            "scale {:.4} outside merge.max_scale_ratio = {}",
            t.scale, gate.max_scale_ratio
        ));
    }
    if (reg.inliers as u64) < gate.min_inliers {
        r.push(format!(
            "{} inliers < merge.min_inliers = {}",
            reg.inliers, gate.min_inliers
        ));
    }
    if reg.inlier_ratio.is_nan() || reg.inlier_ratio < gate.min_inlier_ratio {
        r.push(format!(
            "inlier ratio {:.3} < merge.min_inlier_ratio = {}",
            reg.inlier_ratio, gate.min_inlier_ratio
        ));
    }
    if overlap.is_nan() || overlap < gate.min_overlap {
        r.push(format!(
            "estimated overlap {overlap:.3} < merge.min_overlap = {}",
            gate.min_overlap
        ));
    }
    r
}

/// Fraction of the source's prepared points that land within `spacings` median target point
/// spacings of a target point once mapped by `target_from_source`.
pub fn estimate_overlap(
    source: &Prepared,
    target: &Prepared,
    target_from_source: &Sim3,
    spacings: f64,
) -> f64 {
    let tp = target.cloud.points();
    let sp = source.cloud.points();
    if tp.len() < 2 || sp.is_empty() || !target_from_source.is_valid() {
        return 0.0;
    }
    let index = KdIndex::new(tp);
    let step = (tp.len() / 500).max(1);
    let mut nn: Vec<f64> = tp
        .iter()
        .step_by(step)
        .filter_map(|p| index.knn(p, 2).get(1).map(|n| n.dist2.sqrt()))
        .collect();
    if nn.is_empty() {
        return 0.0;
    }
    let mid = nn.len() / 2;
    let (_, spacing, _) = nn.select_nth_unstable_by(mid, f64::total_cmp);
    let radius = spacings * *spacing;
    let hits = sp
        .iter()
        .filter(|p| {
            index
                .nearest_within(&target_from_source.apply(p), radius)
                .is_some()
        })
        .count();
    hits as f64 / sp.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::cloud::PointCloud;
    use nalgebra::{Point3, Vector3};

    fn grid(n: usize, offset: f64) -> Prepared {
        let pts: Vec<Point3<f64>> = (0..n * n)
            .map(|i| Point3::new((i % n) as f64 + offset, (i / n) as f64, 0.0))
            .collect();
        let normals = vec![Vector3::z(); pts.len()];
        let cloud = PointCloud::new(pts.clone(), pts, Some(normals)).unwrap();
        Prepared {
            input_indices: (0..cloud.len()).collect(),
            cloud,
            centroid: Point3::origin(),
            unit: 1.0,
        }
    }

    fn reg(inliers: usize, ratio: f64, t: Sim3) -> Registration {
        Registration {
            target_from_source: t,
            mode: model::Mode::Sim3,
            method: "fpfh".into(),
            model: String::new(),
            candidates: Vec::new(),
            correspondences: 100,
            inliers,
            inlier_ratio: ratio,
            fitness: 0.0,
            source_points: 100,
            target_points: 100,
            timings: Vec::new(),
        }
    }

    #[test]
    fn overlap_counts_points_near_the_target() {
        let target = grid(10, 0.0);
        let source = grid(10, 0.0);
        let shift = |dx: f64| {
            Sim3::new(
                1.0,
                nalgebra::Rotation3::identity(),
                Vector3::new(dx, 0.0, 0.0),
            )
        };
        assert!((estimate_overlap(&source, &target, &Sim3::identity(), 1.5) - 1.0).abs() < 1e-12);
        // Shifted by 5 of 10 columns, radius 1.5 spacings: columns 5..=10 land on the target.
        assert!((estimate_overlap(&source, &target, &shift(5.0), 1.5) - 0.6).abs() < 1e-12);
        assert_eq!(estimate_overlap(&source, &target, &shift(100.0), 1.5), 0.0);
    }

    #[test]
    fn quality_gate_names_every_failed_check() {
        let gate = MergeConfig::default();
        assert!(quality_gate(&reg(100, 0.5, Sim3::identity()), 0.5, &gate).is_empty());
        let r = quality_gate(&reg(3, 0.01, Sim3::from_scale(1e6)), 0.0, &gate);
        assert_eq!(r.len(), 4, "{r:?}");
        assert!(r[0].contains("max_scale_ratio") && r[1].contains("min_inliers"));
        let nan = quality_gate(&reg(100, f64::NAN, Sim3::identity()), f64::NAN, &gate);
        assert_eq!(nan.len(), 2, "{nan:?}");
    }
}
