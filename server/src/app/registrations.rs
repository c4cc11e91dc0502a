//! Registration requests: validated here, run by a worker through the persistent job queue
//! ([`crate::jobs`]); a synchronous request waits for its job. Also reads registrations and jobs.

use std::sync::atomic::Ordering;
use std::time::Duration;

use colabsfm_proto::v1 as pb;
use model::geometry::cloud::PointCloud;
use model::registration::gravity::DeviceFrame;
use model::registration::method::{Method, UnknownName};
use model::Mode;
use serde::{Deserialize, Serialize};
use tokio::sync::broadcast;

use super::{paging, require_write, AppState, TenantScope};
use crate::convert;
use crate::error::ApiError;
use crate::store::{
    Enqueued, JobFilter, JobKind, JobRow, JobState, Object, Origin, Principal, QueueBound,
    RegistrationRow,
};

/// The request stored with a registration job (inline clouds live in `job_clouds`: slot 0 is the
/// source, 1 the target).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisterJob {
    pub source_map_id: Option<String>,
    pub target_map_id: Option<String>,
    pub mode: Mode,
    /// As requested (`auto` is resolved by the worker's registrar).
    pub method: Method,
    pub origin: Origin,
    /// Device frames of inline clouds (a stored map's own frame is read when the job runs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_frame: Option<DeviceFrame>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_frame: Option<DeviceFrame>,
}

/// One side of a registration request.
#[derive(Debug)]
pub enum Side {
    Map(String),
    Cloud(PointCloud),
}

/// A registration request, as parsed by a front end. `mode` and `method` are the request's
/// text (absent or empty: the server's `registration.*` defaults).
#[derive(Debug)]
pub struct RegisterInput {
    pub source: Side,
    pub target: Side,
    pub mode: Option<String>,
    pub method: Option<String>,
    pub run_async: bool,
    /// Device frames of inline clouds (source, target); refused beside a map id, whose own
    /// stored frame is used.
    pub frames: [Option<pb::DeviceFrame>; 2],
}

/// What a register request got: its job, and the registration once the job is done.
#[derive(Debug)]
pub struct RegisterOutcome {
    pub job: JobRow,
    pub registration: Option<RegistrationRow>,
}

impl RegisterOutcome {
    /// Whether the job is done or failed (else it is still queued or running).
    pub fn finished(&self) -> bool {
        self.job.state.is_finished()
    }

    pub fn to_pb(&self) -> pb::RegisterResponse {
        pb::RegisterResponse {
            job: Some(convert::job_to_pb(&self.job)),
            registration: self.registration.as_ref().map(convert::registration_to_pb),
        }
    }
}

/// The checked device frames of a request's inline clouds; one given beside a map id is
/// refused (the map's stored frame is the one used: `PATCH` the map to change it).
fn check_side_frames(input: &RegisterInput) -> Result<[Option<DeviceFrame>; 2], ApiError> {
    let check = |frame: &Option<pb::DeviceFrame>, side: &Side, which: &str| match (frame, side) {
        (None, _) => Ok(None),
        (Some(_), Side::Map(_)) => Err(ApiError::InvalidArgument(format!(
            "{which}_frame given for a stored map: its own device frame is used (update the \
             map to change it)"
        ))),
        (Some(f), Side::Cloud(_)) => super::maps::check_device_frame(f)
            .map(Some)
            .map_err(|e| ApiError::InvalidArgument(format!("{which}_{e}"))),
    };
    Ok([
        check(&input.frames[0], &input.source, "source")?,
        check(&input.frames[1], &input.target, "target")?,
    ])
}

impl AppState {
    /// Queues a registration; waits for it unless `run_async` (or until the sync timeout).
    pub async fn register(
        &self,
        p: &Principal,
        input: RegisterInput,
    ) -> Result<RegisterOutcome, ApiError> {
        require_write(p)?;
        if self.is_shutting_down() {
            return Err(ApiError::Unavailable("server is shutting down".into()));
        }
        let [source_frame, target_frame] = check_side_frames(&input)?;
        let (mode, method) = self.request_method(input.mode, input.method)?;
        let (ids, clouds) = self.sides(p, [input.source, input.target]).await?;
        let [source_map_id, target_map_id] = ids;
        let job = RegisterJob {
            source_map_id,
            target_map_id,
            mode,
            method,
            origin: Origin::Request,
            source_frame,
            target_frame,
        };
        // Subscribe before queueing so the completion cannot be missed.
        let finished = self.job_finished.subscribe();
        let job = self.enqueue_request(p, &job, &clouds).await?;
        tracing::info!(job_id = %job.id, "registration queued");
        if input.run_async {
            return Ok(RegisterOutcome {
                job,
                registration: None,
            });
        }
        self.wait_for(p, job, finished).await
    }

    /// The request's mode and method (absent or empty: the configured defaults), refused when
    /// the method cannot run on this server.
    fn request_method(
        &self,
        mode: Option<String>,
        method: Option<String>,
    ) -> Result<(Mode, Method), ApiError> {
        let mode = match mode.filter(|m| !m.is_empty()) {
            Some(m) => m.parse().map_err(ApiError::InvalidArgument)?,
            None => self.config.registration.mode,
        };
        let method = match method.filter(|m| !m.is_empty()) {
            Some(m) => m
                .parse()
                .map_err(|e: UnknownName| ApiError::InvalidArgument(e.to_string()))?,
            None => self.config.registration.method,
        };
        self.network
            .resolve(method)
            .map_err(|e| ApiError::InvalidArgument(e.to_string()))?;
        Ok((mode, method))
    }

    /// Checks both sides: map ids must name maps of the caller's tenant, inline clouds must be
    /// within `limits.max_points`. Returns the map ids by slot (0 source, 1 target) and the
    /// inline clouds with their slots.
    async fn sides(
        &self,
        p: &Principal,
        sides: [Side; 2],
    ) -> Result<([Option<String>; 2], Vec<(i64, PointCloud)>), ApiError> {
        let mut clouds: Vec<(i64, PointCloud)> = Vec::new();
        let mut ids: [Option<String>; 2] = [None, None];
        for (slot, side) in sides.into_iter().enumerate() {
            match side {
                Side::Map(id) => {
                    if self.store.get_map(&p.tenant_id, &id).await?.is_none() {
                        return Err(ApiError::not_found("map", &id));
                    }
                    ids[slot] = Some(id);
                }
                Side::Cloud(c) => {
                    if c.len() as u64 > self.config.limits.max_points {
                        return Err(ApiError::TooLarge(format!(
                            "cloud has {} points, more than limits.max_points = {}",
                            c.len(),
                            self.config.limits.max_points
                        )));
                    }
                    crate::store::codec::representable(&c).map_err(|e| {
                        ApiError::InvalidArgument(format!(
                            "{} cloud: {e}",
                            if slot == 0 { "source" } else { "target" }
                        ))
                    })?;
                    clouds.push((slot as i64, c));
                }
            }
        }
        Ok((ids, clouds))
    }

    /// The 429 of a full queue (counted in the metrics).
    pub(crate) fn queue_full(&self, capacity: usize, bound: QueueBound) -> ApiError {
        self.metrics.queue_full.fetch_add(1, Ordering::Relaxed);
        ApiError::QueueFull {
            capacity,
            key: bound.key(),
            retry_after_s: self.config.jobs.retry_after_s,
        }
    }

    /// Queues a requested registration, refused with 429 when the queue or the tenant's share
    /// of it is full (`jobs.queue_capacity`, `jobs.tenant_queue_capacity`).
    async fn enqueue_request(
        &self,
        p: &Principal,
        job: &RegisterJob,
        clouds: &[(i64, PointCloud)],
    ) -> Result<JobRow, ApiError> {
        let req = serde_json::to_vec(job)
            .map_err(|e| ApiError::Internal(format!("cannot serialise a register job: {e}")))?;
        let refs: Vec<(i64, &PointCloud)> = clouds.iter().map(|(s, c)| (*s, c)).collect();
        let job = match self
            .store
            .enqueue_job(
                &p.tenant_id,
                JobKind::Register,
                &req,
                &refs,
                self.config.jobs.max_attempts,
                Some(self.config.jobs.capacity()),
            )
            .await?
        {
            Enqueued::Job(j) => *j,
            Enqueued::Full { capacity, bound } => {
                return Err(self.queue_full(capacity, bound));
            }
        };
        self.queue_notify.notify_waiters();
        Ok(job)
    }

    /// Waits until `job` finishes, `jobs.sync_timeout_s` passes or shutdown starts; returns the
    /// job as it is then (with its registration when done).
    async fn wait_for(
        &self,
        p: &Principal,
        job: JobRow,
        mut finished: broadcast::Receiver<String>,
    ) -> Result<RegisterOutcome, ApiError> {
        let deadline =
            tokio::time::Instant::now() + Duration::from_secs_f64(self.config.jobs.sync_timeout_s);
        loop {
            let current = self
                .store
                .get_job(&p.tenant_id, &job.id)
                .await?
                .ok_or_else(|| ApiError::not_found("job", &job.id))?;
            if current.state.is_finished() {
                return self.outcome(p, current).await;
            }
            let pending = RegisterOutcome {
                job: current,
                registration: None,
            };
            tokio::select! {
                r = tokio::time::timeout_at(deadline, finished.recv()) => match r {
                    Err(_) => return Ok(pending),
                    Ok(Ok(_)) | Ok(Err(broadcast::error::RecvError::Lagged(_))) => {}
                    Ok(Err(broadcast::error::RecvError::Closed)) => return Ok(pending),
                },
                _ = self.shutdown_started() => return Ok(pending),
            }
        }
    }

    async fn outcome(&self, p: &Principal, job: JobRow) -> Result<RegisterOutcome, ApiError> {
        let registration = match &job.registration_id {
            Some(id) => self.store.get_registration(&p.tenant_id, id).await?,
            None => None,
        };
        Ok(RegisterOutcome { job, registration })
    }

    pub async fn get_registration(
        &self,
        p: &Principal,
        id: &str,
    ) -> Result<pb::Registration, ApiError> {
        let tenant = self.read_scope(p, Object::Registration, id).await?;
        let r = self
            .store
            .get_registration(&tenant, id)
            .await?
            .ok_or_else(|| ApiError::not_found("registration", id))?;
        Ok(convert::registration_to_pb(&r))
    }

    pub async fn get_job(&self, p: &Principal, id: &str) -> Result<pb::Job, ApiError> {
        let tenant = self.read_scope(p, Object::Job, id).await?;
        let j = self
            .store
            .get_job(&tenant, id)
            .await?
            .ok_or_else(|| ApiError::not_found("job", id))?;
        Ok(convert::job_to_pb(&j))
    }

    /// One page of the job queue, newest first ([`pb::ListJobsRequest`]'s rules). The page
    /// token names the last job listed (creation time and id), so jobs queued while a client
    /// pages through appear on no page of that listing, and none is listed twice.
    pub async fn list_jobs(
        &self,
        p: &Principal,
        req: &pb::ListJobsRequest,
    ) -> Result<pb::ListJobsResponse, ApiError> {
        let size = paging::page_size(req.page_size, self.config.limits.max_page_size)?;
        let state = match req.state.as_str() {
            "" => None,
            s => Some(JobState::parse(s).ok_or_else(|| {
                ApiError::InvalidArgument(format!(
                    "state {:?} is not a job state (one of {})",
                    s.chars().take(64).collect::<String>(),
                    JobState::ALL.map(JobState::as_str).join(", ")
                ))
            })?),
        };
        let after = match req.page_token.as_str() {
            "" => None,
            t => Some(paging::parse_job_token(t)?),
        };
        let scope = self.tenant_scope(p, &req.tenant_id, "jobs").await?;
        let filter = JobFilter {
            tenant_id: match &scope {
                TenantScope::One(t) => Some(t.as_str()),
                TenantScope::All => None,
            },
            state,
            map_id: Some(req.map_id.as_str()).filter(|m| !m.is_empty()),
        };
        // One more than the page: whether there is a next page.
        let mut jobs = self
            .store
            .list_jobs(
                &filter,
                after.as_ref().map(|(t, id)| (*t, id.as_str())),
                size + 1,
            )
            .await?;
        let next_page_token = paging::cut_page(&mut jobs, size, |last| {
            paging::job_token(last.created_at, &last.id)
        });
        Ok(pb::ListJobsResponse {
            jobs: jobs.iter().map(convert::job_to_pb).collect(),
            next_page_token,
        })
    }
}
