//! The worker pool: N OS threads (off the async runtime) that claim jobs from the persistent
//! queue, run registrations, and record the results.
//!
//! Each worker is a dedicated thread with its own state (a model session, when the method needs
//! one, lives for the thread's lifetime inside the pipeline). A claimed job holds a lease that a
//! heartbeat renews while it runs; a job whose process died is claimed again once its lease
//! expires (and at start-up, [`crate::store::Store::requeue_all_running`] re-queues the jobs of a
//! previous run of the same SQLite file at once). A panic inside the pipeline is caught and
//! counts as a failed attempt. After storing a registration between two stored maps, the
//! worker runs the loop-closure pass of its source map ([`crate::closure`]).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use model::merge::gate::PairHints;
use model::merge::policy::{self, Verdict};
use model::registration::gravity::{DeviceFrame, PairPrior};
use model::registration::method::{MatcherKind, Method, RecordedMethod};
use model::registration::pipeline::{RegisterOptions, Registrar, Registration};
use model::registration::prepare::PrepareOptions;
use tokio::runtime::Handle;

use crate::app::{App, ChangeKind, RegisterJob};
use crate::convert;
use crate::domain::Origin;
use crate::metrics::Cache;
use crate::prepared::{prepare_options, prepared_map, PrepareError, Side};
use crate::store::{Candidates, JobRow, RegistrationRow, StoredEvidence, Timings};

/// How a job attempt ended without a registration.
#[derive(Debug, thiserror::Error)]
pub(crate) enum JobError {
    /// Retrying cannot help (bad request, map deleted).
    #[error("{0}")]
    Permanent(String),
    /// Retry while attempts remain (storage hiccup).
    #[error("{0}")]
    Transient(String),
}

impl From<PrepareError> for JobError {
    fn from(e: PrepareError) -> Self {
        match e {
            PrepareError::Permanent(m) => JobError::Permanent(m),
            PrepareError::Transient(m) => JobError::Transient(m),
        }
    }
}

/// A running worker pool.
pub struct WorkerPool {
    threads: Vec<std::thread::JoinHandle<()>>,
    exited: std::sync::mpsc::Receiver<()>,
}

impl WorkerPool {
    /// Starts `app.workers()` worker threads that use `rt` for database calls. The first worker
    /// takes `first` (loaded by the caller, whose state `app.network()` describes); the others
    /// load their own network matcher when `first` has one.
    pub fn start(app: App, rt: Handle, first: Registrar) -> std::io::Result<Self> {
        let (tx, exited) = std::sync::mpsc::channel();
        let mut threads = Vec::new();
        let mut first = Some(first);
        for i in 0..app.workers() {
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
                            match &app.network().unavailable {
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
    /// once shutdown begins, [`crate::app::AppState::is_shutting_down`]). True when all exited.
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
            let notified = app.next_queued();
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
            Ok(Some(job)) => {
                run_job(app, rt, &mut registrar, job, lease);
                crate::memory::note_freed();
            }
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

/// One claimed job: its lease renewed while it runs ([`renew_lease`]), run
/// ([`execute_counted`]), its result stored with its after-effects ([`store_result`]) or the
/// attempt failed (retried when transient or a panic).
fn run_job(app: &App, rt: &Handle, registrar: &mut Registrar, job: JobRow, lease: Duration) {
    let span = tracing::info_span!("job", job_id = %job.id, tenant = %job.tenant_id, attempt = job.attempts);
    let _enter = span.enter();
    app.started_running(&job.id);
    let renewal = renew_lease(app, rt, &job, lease);
    let started = Instant::now();
    let outcome = execute_counted(app, rt, registrar, &job);
    let _ = renewal.send(());
    let seconds = started.elapsed().as_secs_f64();
    match outcome {
        Ok(Ok(row)) => store_result(app, rt, &job, &row, seconds),
        Ok(Err(e)) => {
            app.metrics.jobs_failed.fetch_add(1, Ordering::Relaxed);
            let retry = matches!(e, JobError::Transient(_));
            tracing::warn!(error = %e, retry, "job attempt failed");
            fail_attempt(app, rt, &job, &e.to_string(), retry);
        }
        Err(panic) => {
            app.metrics.jobs_failed.fetch_add(1, Ordering::Relaxed);
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            tracing::error!(panic = %msg, "registration panicked");
            fail_attempt(app, rt, &job, &format!("internal error: {msg}"), true);
        }
    }
    app.stopped_running(&job.id);
    app.job_finished(&job.id);
}

/// Records that this attempt of `job` failed with `error`, to be retried when `retry` and
/// attempts are left. A store that cannot record it leaves the job to its lease's expiry.
fn fail_attempt(app: &App, rt: &Handle, job: &JobRow, error: &str, retry: bool) {
    if let Err(e) = rt.block_on(app.store.fail_job(&job.id, job.attempts, error, retry)) {
        tracing::error!(error = %e, "cannot record the failed attempt");
    }
}

/// Renews `job`'s lease every third of `lease` until the returned sender is used (or dropped).
fn renew_lease(
    app: &App,
    rt: &Handle,
    job: &JobRow,
    lease: Duration,
) -> tokio::sync::oneshot::Sender<()> {
    let (stop_tx, mut stop_rx) = tokio::sync::oneshot::channel::<()>();
    let store = app.store.clone();
    let (id, attempt) = (job.id.clone(), job.attempts);
    rt.spawn(async move {
        loop {
            tokio::select! {
                _ = &mut stop_rx => break,
                _ = tokio::time::sleep(lease / 3) => {
                    if let Err(e) = store.extend_lease(&id, attempt, lease).await {
                        tracing::warn!(job_id = %id, error = %e, "cannot renew lease");
                    }
                }
            }
        }
    });
    stop_tx
}

/// [`execute`]s `job`, a panic caught as `Err`, and adds the registrar's cache hits and misses
/// during the run to the metrics.
fn execute_counted(
    app: &App,
    rt: &Handle,
    registrar: &mut Registrar,
    job: &JobRow,
) -> std::thread::Result<Result<RegistrationRow, JobError>> {
    let before = cache_stats(registrar);
    let outcome = catch_unwind(AssertUnwindSafe(|| execute(app, rt, registrar, job)));
    let after = cache_stats(registrar);
    for ((cache, (h0, m0)), (_, (h1, m1))) in before.into_iter().zip(after) {
        app.metrics
            .cache_lookups(cache, h1.saturating_sub(h0), m1.saturating_sub(m0));
    }
    outcome
}

/// Stores a finished job's registration `row` (the attempt must still hold the job), counts
/// it, and starts its after-effects: the graph change event and the source map's loop
/// closures. A store failure fails the attempt (retried).
fn store_result(app: &App, rt: &Handle, job: &JobRow, row: &RegistrationRow, seconds: f64) {
    match rt.block_on(app.store.complete_job(&job.id, job.attempts, row)) {
        Ok(true) => {
            app.metrics.registration_seconds.observe(seconds);
            let counter = if row.quality.accepted {
                &app.metrics.registrations_accepted
            } else {
                &app.metrics.registrations_rejected
            };
            counter.fetch_add(1, Ordering::Relaxed);
            tracing::info!(
                registration_id = %row.id,
                accepted = row.quality.accepted,
                inliers = row.quality.inliers,
                reason = %row.quality.reason,
                seconds,
                "registration done"
            );
            if let (Some(source), Some(_)) = (&row.source_map_id, &row.target_map_id) {
                app.emit(
                    &row.tenant_id,
                    ChangeKind::RegistrationAdded,
                    source,
                    &row.id,
                );
                crate::closure::after_registration(app, rt, &row.tenant_id, source);
            }
        }
        Ok(false) => tracing::warn!("job was no longer running; result dropped"),
        Err(e) => {
            tracing::error!(error = %e, "cannot store the result");
            fail_attempt(app, rt, job, &format!("cannot store result: {e}"), true);
        }
    }
}

/// Both sides of a job prepared: stored maps through [`crate::prepared::prepared_map`], inline clouds (slot 0
/// the source, 1 the target) prepared here.
fn prepare_sides(
    app: &App,
    rt: &Handle,
    job: &JobRow,
    req: &RegisterJob,
    opts: &PrepareOptions,
) -> Result<[Side; 2], JobError> {
    let inline = rt
        .block_on(app.store.job_clouds(&job.id))
        .map_err(|e| JobError::Transient(e.to_string()))?;
    let side = |slot: i64, map_id: &Option<String>| -> Result<Side, JobError> {
        if let Some(id) = map_id {
            return Ok(prepared_map(app, rt, &job.tenant_id, id, opts)?);
        }
        let cloud = inline
            .iter()
            .find(|(s, _)| *s == slot)
            .map(|(_, c)| c)
            .ok_or_else(|| JobError::Permanent(format!("job has no cloud in slot {slot}")))?;
        let _s = tracing::info_span!("prepare", inline = slot, points = cloud.len()).entered();
        Ok(model::registration::prepare::prepare(cloud, opts)
            .map(Arc::new)
            .map_err(|e| {
                let which = if slot == 0 { "source" } else { "target" };
                format!("cannot prepare the {which} cloud: {e}")
            }))
    };
    Ok([side(0, &req.source_map_id)?, side(1, &req.target_map_id)?])
}

/// What the two sides' device frames leave to estimate ([`PairPrior`]): a stored map's frame as
/// it is when the job runs, an inline cloud's as the request gave it; `None` unless both have
/// one (the full estimate of the requested mode).
fn pair_prior(
    app: &App,
    rt: &Handle,
    job: &JobRow,
    req: &RegisterJob,
) -> Result<Option<PairPrior>, JobError> {
    let frame = |id: &Option<String>, inline: &Option<DeviceFrame>| match id {
        None => Ok(*inline),
        Some(id) => rt
            .block_on(app.store.get_map(&job.tenant_id, id))
            .map(|m| m.as_ref().and_then(convert::device_frame))
            .map_err(|e| JobError::Transient(e.to_string())),
    };
    let source = frame(&req.source_map_id, &req.source_frame)?;
    let target = frame(&req.target_map_id, &req.target_frame)?;
    Ok(PairPrior::of(source.as_ref(), target.as_ref()))
}

/// The row recorded before registration runs: identity transform, not accepted. The method is
/// the one that will run (the request's when it cannot be resolved) and the model version
/// names the network model when the network will run.
fn new_row(app: &App, registrar: &Registrar, job: &JobRow, req: &RegisterJob) -> RegistrationRow {
    let resolved = registrar.resolve(req.method).ok();
    let version = &app.config.registration.model_version;
    let model_version = match (resolved, registrar.network()) {
        (Some(m), Some(n)) if m.needs_network() => format!("{version}/{}", n.manifest().name),
        _ => version.clone(),
    };
    RegistrationRow {
        source_map_id: req.source_map_id.clone(),
        target_map_id: req.target_map_id.clone(),
        ..RegistrationRow::unregistered(
            &job.tenant_id,
            req.origin,
            req.mode,
            RecordedMethod::new(resolved.map_or(req.method, |m| m.method())),
            model_version,
        )
    }
}

/// Runs one register job: prepare both sides, register, gate, and return the row to store.
/// A registration that finds no transform is a (rejected) row, not an error.
fn execute(
    app: &App,
    rt: &Handle,
    registrar: &mut Registrar,
    job: &JobRow,
) -> Result<RegistrationRow, JobError> {
    let req: RegisterJob = serde_json::from_slice(&job.request)
        .map_err(|e| JobError::Permanent(format!("unreadable job request: {e}")))?;
    let popts = prepare_options(app);
    let sides = prepare_sides(app, rt, job, &req, &popts)?;
    let mut row = new_row(app, registrar, job, &req);
    let (src, tgt) = match sides {
        [Ok(s), Ok(t)] => (s, t),
        [Err(e), _] | [_, Err(e)] => {
            row.quality.reason = e;
            return Ok(row);
        }
    };
    row.source_points = src.cloud.len() as i64;
    row.target_points = tgt.cloud.len() as i64;
    #[allow(clippy::needless_update)]
    let mut opts = RegisterOptions {
        mode: req.mode,
        method: req.method,
        prepare: popts,
        ..Default::default()
    };
    if req.origin == Origin::Auto {
        opts = policy::auto_register_options(&opts, &app.config.merge.candidates());
    }
    let result = {
        let _s =
            tracing::info_span!("register", method = %opts.method, mode = %opts.mode).entered();
        // Automatic registrations follow the merge policy (both directions by default); one
        // asked for explicitly runs once, source onto target.
        let both = req.origin == Origin::Auto && app.config.merge.both_directions;
        let prior = pair_prior(app, rt, job, &req)?;
        policy::register_pair(registrar, &src, &tgt, &opts, both, prior.as_ref())
            .map(|pair| (pair, PairHints::of(prior.as_ref())))
    };
    match result {
        Ok((pair, hints)) => {
            let reg = &pair.registration;
            let gate = app.config.merge.gate();
            let verdict = policy::judge(reg, &src, &tgt, &pair.normalised, &gate, hints);
            fill(&mut row, reg, &verdict);
        }
        Err(e) => row.quality.reason = format!("registration failed: {e}"),
    }
    Ok(row)
}

/// Records a registration and the policy's verdict in `row`.
fn fill(row: &mut RegistrationRow, reg: &Registration, verdict: &Verdict) {
    let overlap = verdict.overlap;
    row.set_transform(&reg.target_from_source);
    row.quality.correspondences = reg.correspondences as i64;
    row.quality.inliers = reg.inliers as i64;
    row.quality.inlier_ratio = if reg.inlier_ratio.is_finite() {
        reg.inlier_ratio
    } else {
        0.0
    };
    row.quality.overlap = if overlap.is_finite() { overlap } else { 0.0 };
    row.method = if reg.candidates.is_empty() {
        RecordedMethod::new(match reg.method {
            MatcherKind::Fpfh => Method::Fpfh,
            MatcherKind::Network => Method::Network,
        })
    } else {
        RecordedMethod {
            method: Method::Hybrid,
            kept: Some(reg.method),
        }
    };
    row.source_points = reg.source_points as i64;
    row.target_points = reg.target_points as i64;
    row.timings = Timings(reg.timings.clone());
    row.candidates = Candidates(reg.candidates.clone());
    row.quality.score = if reg.score.is_finite() {
        reg.score
    } else {
        0.0
    };
    row.quality.accepted = verdict.accepted();
    row.quality.tentative = verdict.tentative;
    // In [0, 1] (`model::merge::confidence::ConfidenceModel::probability`).
    row.quality.confidence = verdict.confidence;
    row.quality.evidence = StoredEvidence(Some(verdict.evidence));
    row.quality.reason = verdict.reason();
}
