//! The persistent job queue: enqueue within the queue's bounds, round-robin claims across
//! tenants, leases, completion (the registration stored with its job), failure and re-queueing.

use super::*;

/// One job row.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct JobRow {
    pub id: String,
    pub tenant_id: String,
    #[sqlx(try_from = "String")]
    pub kind: JobKind,
    #[sqlx(try_from = "String")]
    pub state: JobState,
    pub request: Vec<u8>,
    pub attempts: i64,
    pub max_attempts: i64,
    pub lease_until: Option<i64>,
    pub error: String,
    pub registration_id: Option<String>,
    pub created_at: i64,
    pub updated_at: i64,
    /// The stored maps a registration job registers (`None`: an inline cloud); generated from
    /// `request` by the database.
    pub source_map_id: Option<String>,
    pub target_map_id: Option<String>,
}

/// Which jobs [`Store::list_jobs`] returns.
#[derive(Debug, Clone, Copy, Default)]
pub struct JobFilter<'a> {
    /// Only this tenant's jobs; `None`: every tenant's (operators).
    pub tenant_id: Option<&'a str>,
    pub state: Option<JobState>,
    /// Only jobs registering this map, as source or target.
    pub map_id: Option<&'a str>,
}

/// How many jobs may wait: in all, and per tenant (so that one tenant cannot fill the queue
/// for the others).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capacity {
    pub total: usize,
    pub per_tenant: usize,
}

/// One job to queue: its request and its inline clouds by slot.
type NewJob<'a> = (&'a [u8], &'a [(i64, &'a PointCloud)]);

/// Which [`Capacity`] bound a refused enqueue hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QueueBound {
    /// `jobs.queue_capacity`.
    Total,
    /// `jobs.tenant_queue_capacity`.
    Tenant,
}

impl QueueBound {
    /// The configuration key of the bound.
    pub fn key(self) -> &'static str {
        match self {
            QueueBound::Total => "jobs.queue_capacity",
            QueueBound::Tenant => "jobs.tenant_queue_capacity",
        }
    }
}

/// Outcome of [`Store::enqueue_job`] and [`Store::enqueue_jobs`].
#[derive(Debug)]
pub enum Enqueued<T = Box<JobRow>> {
    Job(T),
    /// The jobs would take the queue past `bound`, `capacity` queued jobs; nothing was queued.
    Full {
        capacity: usize,
        bound: QueueBound,
    },
}

impl Store {
    /// Enqueues a job unless `capacity` queued jobs already wait (checked and inserted
    /// atomically). `clouds` are inline clouds stored with it (slot, cloud).
    pub async fn enqueue_job(
        &self,
        tenant_id: &str,
        kind: JobKind,
        request: &[u8],
        clouds: &[(i64, &PointCloud)],
        max_attempts: u32,
        capacity: Option<Capacity>,
    ) -> Result<Enqueued, StoreError> {
        let queued = self
            .enqueue_in(
                tenant_id,
                kind,
                &[(request, clouds)],
                max_attempts,
                capacity,
            )
            .await?;
        Ok(match queued {
            Enqueued::Job(mut jobs) => match jobs.pop() {
                Some(j) => Enqueued::Job(Box::new(j)),
                None => return Err(StoreError::Corrupt("a queued job vanished".into())),
            },
            Enqueued::Full { capacity, bound } => Enqueued::Full { capacity, bound },
        })
    }

    /// Queues all of `requests` (jobs without inline clouds) or, when they do not fit under
    /// `capacity`, none.
    pub async fn enqueue_jobs(
        &self,
        tenant_id: &str,
        kind: JobKind,
        requests: &[Vec<u8>],
        max_attempts: u32,
        capacity: Option<Capacity>,
    ) -> Result<Enqueued<Vec<JobRow>>, StoreError> {
        let batch: Vec<NewJob<'_>> = requests.iter().map(|r| (r.as_slice(), &[][..])).collect();
        self.enqueue_in(tenant_id, kind, &batch, max_attempts, capacity)
            .await
    }

    /// One transaction: the first insert checks that the whole batch fits (a single statement,
    /// so concurrent enqueues cannot both pass the check), the others follow under its lock.
    pub(super) async fn enqueue_in(
        &self,
        tenant_id: &str,
        kind: JobKind,
        batch: &[NewJob<'_>],
        max_attempts: u32,
        capacity: Option<Capacity>,
    ) -> Result<Enqueued<Vec<JobRow>>, StoreError> {
        if batch.is_empty() {
            return Ok(Enqueued::Job(Vec::new()));
        }
        let n = batch.len() as i64;
        let (total, per_tenant) = capacity.map_or((i64::MAX, i64::MAX), |c| {
            (
                i64::try_from(c.total).unwrap_or(i64::MAX),
                i64::try_from(c.per_tenant).unwrap_or(i64::MAX),
            )
        });
        let now = now_ms();
        let ids: Vec<String> = batch.iter().map(|_| new_id("job")).collect();
        let (first, rest) = self.job_insert_sql();
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            if let Some(lock) = self.advisory_lock() {
                sqlx::query(lock).bind("queue").execute(&mut *tx).await?;
            }
            for (k, ((request, clouds), id)) in batch.iter().zip(&ids).enumerate() {
                let insert = |sql| {
                    sqlx::query(sql)
                        .bind(id)
                        .bind(tenant_id)
                        .bind(kind.as_str())
                        .bind(*request)
                        .bind(i64::from(max_attempts))
                        .bind(now)
                };
                let r = if k == 0 {
                    insert(first)
                        .bind(n)
                        .bind(total)
                        .bind(per_tenant)
                        .execute(&mut *tx)
                        .await?
                } else {
                    insert(rest).execute(&mut *tx).await?
                };
                if r.rows_affected() == 0 {
                    // Which bound: the tenant's when it alone is over.
                    let tenant_queued: i64 = sqlx::query_scalar(concat!(
                        "SELECT COUNT(*) FROM jobs WHERE state = ",
                        sql_state!(queued),
                        " AND tenant_id = $1"
                    ))
                    .bind(tenant_id)
                    .fetch_one(&mut *tx)
                    .await?;
                    tx.rollback().await?;
                    let (capacity, bound) = match capacity {
                        Some(c) if tenant_queued + n > per_tenant => {
                            (c.per_tenant, QueueBound::Tenant)
                        }
                        Some(c) => (c.total, QueueBound::Total),
                        None => (0, QueueBound::Total),
                    };
                    return Ok(Enqueued::Full { capacity, bound });
                }
                for (slot, cloud) in clouds.iter() {
                    sqlx::query("INSERT INTO job_clouds (job_id, slot, cloud) VALUES ($1, $2, $3)")
                        .bind(id)
                        .bind(slot)
                        .bind(codec::encode(cloud))
                        .execute(&mut *tx)
                        .await?;
                }
            }
            tx.commit().await?;
            let mut jobs = Vec::with_capacity(ids.len());
            for id in &ids {
                jobs.push(self.get_job_any(id).await?.ok_or_else(|| {
                    StoreError::Corrupt(format!("job {id} vanished after insert"))
                })?);
            }
            Ok(Enqueued::Job(jobs))
        })
    }

    /// The two inserts of [`Store::enqueue_in`] in this store's dialect: the batch's first
    /// (bounded) insert and the others.
    fn job_insert_sql(&self) -> (&'static str, &'static str) {
        // The first insert checks the bounds for the whole batch. SQLite generates the map
        // columns from the request; PostgreSQL stores them with the insert (the migration says
        // why), and takes the queue's advisory lock first, as its statements do not lock the
        // table they count.
        // Parameters: $1 id, $2 tenant, $3 kind, $4 request, $5 max attempts, $6 now, and in
        // the first insert $7 the batch size, $8 the total bound, $9 the tenant's bound. The
        // bounds count queued jobs of the batch's kind: automatic merges (`JobKind::Merge`,
        // enqueued without bounds) never crowd out requested registrations.
        match self.backend() {
            Backend::Sqlite => (
                concat!("INSERT INTO jobs (id, tenant_id, kind, state, request, attempts, max_attempts, \
                 created_at, updated_at) \
                 SELECT $1, $2, $3, ", sql_state!(queued), ", $4, 0, $5, $6, $6 \
                 WHERE (SELECT COUNT(*) FROM jobs WHERE state = ", sql_state!(queued), " AND kind = $3) \
                 + $7 <= $8 \
                 AND (SELECT COUNT(*) FROM jobs WHERE state = ", sql_state!(queued), " AND kind = $3 \
                      AND tenant_id = $2) + $7 <= $9"),
                concat!("INSERT INTO jobs (id, tenant_id, kind, state, request, attempts, max_attempts, \
                 created_at, updated_at) VALUES ($1, $2, $3, ", sql_state!(queued), ", $4, 0, $5, $6, $6)"),
            ),
            Backend::Postgres => (
                concat!("INSERT INTO jobs (id, tenant_id, kind, state, request, attempts, max_attempts, \
                 created_at, updated_at, source_map_id, target_map_id) \
                 SELECT $1, $2, $3, ", sql_state!(queued), ", $4, 0, $5, $6, $6, \
                 convert_from($4, 'UTF8')::jsonb ->> 'source_map_id', \
                 convert_from($4, 'UTF8')::jsonb ->> 'target_map_id' \
                 WHERE (SELECT COUNT(*) FROM jobs WHERE state = ", sql_state!(queued), " AND kind = $3) \
                 + $7 <= $8 \
                 AND (SELECT COUNT(*) FROM jobs WHERE state = ", sql_state!(queued), " AND kind = $3 \
                      AND tenant_id = $2) + $7 <= $9"),
                concat!("INSERT INTO jobs (id, tenant_id, kind, state, request, attempts, max_attempts, \
                 created_at, updated_at, source_map_id, target_map_id) \
                 VALUES ($1, $2, $3, ", sql_state!(queued), ", $4, 0, $5, $6, $6, \
                 convert_from($4, 'UTF8')::jsonb ->> 'source_map_id', \
                 convert_from($4, 'UTF8')::jsonb ->> 'target_map_id')"),
            ),
        }
    }

    /// Claims a queued job (or a running one whose lease expired): marks it running with a
    /// lease until `now + lease` and counts the attempt. Fair between tenants: the job of the
    /// tenant with the fewest jobs running now; among those, of the tenant served longest ago
    /// (the smallest latest `claim_seq`: round-robin over tenants with queued work, also when
    /// a single worker leaves none running between claims); then the oldest job. One tenant's
    /// backlog of N jobs delays another tenant's job by at most one job per worker.
    ///
    /// A running job whose lease expired after its last attempt (its process died each time:
    /// a job that crashes the server is not retried forever) becomes failed instead.
    ///
    /// On PostgreSQL several processes claim from one queue: the candidate row is locked with
    /// `FOR UPDATE SKIP LOCKED`, so two claims never take one job and neither waits for the
    /// other's row.
    pub async fn claim_job(&self, lease: Duration) -> Result<Option<JobRow>, StoreError> {
        // `$2` is now: the update time and the lease bound for expiry and for counting.
        macro_rules! claim_sql {
            ($lock:literal) => {
                concat!(
                    concat!("UPDATE jobs SET state = ", sql_state!(running), ", lease_until = $1, \
                     attempts = attempts + 1, updated_at = $2, \
                     claim_seq = (SELECT COALESCE(MAX(claim_seq), 0) + 1 FROM jobs) \
                     WHERE id = (SELECT j.id FROM jobs j WHERE j.state = ", sql_state!(queued), " \
                                 OR (j.state = ", sql_state!(running), " AND j.lease_until < $2) \
                                 ORDER BY (SELECT COUNT(*) FROM jobs r \
                                           WHERE r.tenant_id = j.tenant_id \
                                           AND r.state = ", sql_state!(running), " AND r.lease_until >= $2), \
                                          COALESCE((SELECT MAX(r.claim_seq) FROM jobs r \
                                                    WHERE r.tenant_id = j.tenant_id), 0), \
                                          j.created_at, j.id LIMIT 1"),
                    $lock,
                    ") RETURNING *"
                )
            };
        }
        let claim = self.dialect(claim_sql!(""), claim_sql!(" FOR UPDATE SKIP LOCKED"));
        let now = now_ms();
        let until = now + lease.as_millis() as i64;
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            fail_spent!(
                tx,
                now,
                Some(now),
                "lease expired on the last attempt (the process running it stopped)",
            )
            .await?;
            let claimed = sqlx::query_as::<_, JobRow>(claim)
                .bind(until)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
            tx.commit().await?;
            Ok(claimed)
        })
    }

    /// Extends a running job's lease, while the claim that counted `attempt` holds it.
    pub async fn extend_lease(
        &self,
        id: &str,
        attempt: i64,
        lease: Duration,
    ) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            let now = now_ms();
            sqlx::query(concat!(
                "UPDATE jobs SET lease_until = $1, updated_at = $2 WHERE id = $3 AND state = ",
                sql_state!(running),
                " \
             AND attempts = $4"
            ))
            .bind(now + lease.as_millis() as i64)
            .bind(now)
            .bind(id)
            .bind(attempt)
            .execute(pool)
            .await?;
            Ok(())
        })
    }

    /// The inline clouds of a job, by slot.
    pub async fn job_clouds(&self, job_id: &str) -> Result<Vec<(i64, PointCloud)>, StoreError> {
        on_pool!(self, |pool| {
            let rows =
                sqlx::query("SELECT slot, cloud FROM job_clouds WHERE job_id = $1 ORDER BY slot")
                    .bind(job_id)
                    .fetch_all(pool)
                    .await?;
            rows.into_iter()
                .map(|r| {
                    let slot: i64 = r.try_get(0)?;
                    let blob: Vec<u8> = r.try_get(1)?;
                    let cloud = codec::decode(&blob).map_err(|e| {
                        StoreError::Corrupt(format!("job {job_id} cloud {slot}: {e}"))
                    })?;
                    Ok((slot, cloud))
                })
                .collect()
        })
    }

    /// Stores the registration and marks the job done, in one transaction, if the job is still
    /// running the claim that counted `attempt`. A job that is no longer running (re-queued at
    /// shutdown) or was claimed again after its lease expired (by this or another replica) is not
    /// touched and nothing is stored; returns false then, so a slow worker can never add a second
    /// registration for one job. Registrations naming a map deleted meanwhile are stored without
    /// it.
    pub async fn complete_job(
        &self,
        job_id: &str,
        attempt: i64,
        reg: &RegistrationRow,
    ) -> Result<bool, StoreError> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            let r = sqlx::query(concat!(
                "UPDATE jobs SET state = ",
                sql_state!(done),
                ", registration_id = $1, lease_until = NULL, error = '', \
             updated_at = $2 WHERE id = $3 AND state = ",
                sql_state!(running),
                " AND attempts = $4"
            ))
            .bind(&reg.id)
            .bind(now_ms())
            .bind(job_id)
            .bind(attempt)
            .execute(&mut *tx)
            .await?;
            if r.rows_affected() == 0 {
                tx.rollback().await?;
                return Ok(false);
            }
            let mut source = reg.source_map_id.clone();
            let mut target = reg.target_map_id.clone();
            for side in [&mut source, &mut target] {
                if let Some(id) = side.as_ref() {
                    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM maps WHERE id = $1")
                        .bind(id)
                        .fetch_one(&mut *tx)
                        .await?;
                    if n == 0 {
                        *side = None;
                    }
                }
            }
            // A registration whose map vanished cannot be a graph edge.
            let both_kept = source.is_some() == reg.source_map_id.is_some()
                && target.is_some() == reg.target_map_id.is_some();
            let accepted = reg.quality.accepted && both_kept;
            let tentative = reg.quality.tentative && both_kept;
            bind_registration!(
                sqlx::query(registration_insert!()),
                reg,
                &source,
                &target,
                accepted,
                tentative
            )
            .execute(&mut *tx)
            .await?;
            sqlx::query("DELETE FROM job_clouds WHERE job_id = $1")
                .bind(job_id)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            Ok(true)
        })
    }

    /// Queued or running jobs that register the stored map `map_id` as their source.
    pub async fn pending_jobs_of_source(
        &self,
        tenant_id: &str,
        map_id: &str,
    ) -> Result<i64, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_scalar(concat!(
                "SELECT COUNT(*) FROM jobs WHERE tenant_id = $1 AND source_map_id = $2 \
                 AND state IN (",
                sql_state!(queued),
                ", ",
                sql_state!(running),
                ")"
            ))
            .bind(tenant_id)
            .bind(map_id)
            .fetch_one(pool)
            .await?)
        })
    }

    /// The (source, target) map pairs of the tenant's queued or running registration jobs: pairs
    /// whose own registration is still to come, which the loop-closure pass leaves alone.
    pub async fn pending_job_pairs(
        &self,
        tenant_id: &str,
    ) -> Result<Vec<(String, String)>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, (String, String)>(concat!(
                "SELECT source_map_id, target_map_id FROM jobs WHERE tenant_id = $1 \
                 AND source_map_id IS NOT NULL AND target_map_id IS NOT NULL AND state IN (",
                sql_state!(queued),
                ", ",
                sql_state!(running),
                ")"
            ))
            .bind(tenant_id)
            .fetch_all(pool)
            .await?)
        })
    }

    /// Records a failed attempt: back to queued while attempts remain and `retry`, else failed.
    /// Like [`Store::complete_job`], only the claim that counted `attempt` may: a worker whose
    /// lease was taken over does not touch the job another worker now runs.
    pub async fn fail_job(
        &self,
        job_id: &str,
        attempt: i64,
        error: &str,
        retry: bool,
    ) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            sqlx::query(concat!(
                "UPDATE jobs SET state = CASE WHEN $1 AND attempts < max_attempts THEN ",
                sql_state!(queued),
                " \
             ELSE ",
                sql_state!(failed),
                " END, error = $2, lease_until = NULL, updated_at = $3 \
             WHERE id = $4 AND state = ",
                sql_state!(running),
                " AND attempts = $5"
            ))
            .bind(retry)
            .bind(error)
            .bind(now_ms())
            .bind(job_id)
            .bind(attempt)
            .execute(&mut *tx)
            .await?;
            // A job that will not run again keeps no geometry.
            sqlx::query(concat!(
                "DELETE FROM job_clouds WHERE job_id = $1 \
             AND (SELECT state FROM jobs WHERE id = $1) = ",
                sql_state!(failed)
            ))
            .bind(job_id)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            Ok(())
        })
    }

    /// Puts a running job back in the queue without counting the attempt (shutdown).
    pub async fn requeue_job(&self, job_id: &str) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            sqlx::query(self.dialect(
                concat!(
                    "UPDATE jobs SET state = ",
                    sql_state!(queued),
                    ", lease_until = NULL, \
                 attempts = MAX(attempts - 1, 0), updated_at = $1 \
                 WHERE id = $2 AND state = ",
                    sql_state!(running)
                ),
                concat!(
                    "UPDATE jobs SET state = ",
                    sql_state!(queued),
                    ", lease_until = NULL, \
                 attempts = GREATEST(attempts - 1, 0), updated_at = $1 \
                 WHERE id = $2 AND state = ",
                    sql_state!(running)
                ),
            ))
            .bind(now_ms())
            .bind(job_id)
            .execute(pool)
            .await?;
            Ok(())
        })
    }

    /// Re-queues every running job (at start-up of the only process using this SQLite file,
    /// nothing can still be running them) that has attempts left; one whose last attempt was
    /// interrupted fails, so a job that kills the process is not run at every start. Returns
    /// how many were re-queued.
    ///
    /// On PostgreSQL other processes may be running those jobs, so nothing is re-queued here:
    /// a job whose process died is claimed again when its lease expires ([`Store::claim_job`]).
    pub async fn requeue_all_running(&self) -> Result<u64, StoreError> {
        if self.backend() == Backend::Postgres {
            return Ok(0);
        }
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            let now = now_ms();
            fail_spent!(tx, now, None, "the process stopped during its last attempt",).await?;
            let r = sqlx::query(concat!(
                "UPDATE jobs SET state = ",
                sql_state!(queued),
                ", lease_until = NULL, updated_at = $1 WHERE state = ",
                sql_state!(running)
            ))
            .bind(now)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            Ok(r.rows_affected())
        })
    }

    pub async fn get_job(&self, tenant_id: &str, id: &str) -> Result<Option<JobRow>, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_as::<_, JobRow>("SELECT * FROM jobs WHERE tenant_id = $1 AND id = $2")
                    .bind(tenant_id)
                    .bind(id)
                    .fetch_optional(pool)
                    .await?,
            )
        })
    }

    pub(super) async fn get_job_any(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_as::<_, JobRow>("SELECT * FROM jobs WHERE id = $1")
                    .bind(id)
                    .fetch_optional(pool)
                    .await?,
            )
        })
    }

    /// Up to `limit` jobs matching `filter`, newest first (by creation time, then id), after
    /// the job `after` = (created_at, id) of that order: one page of a keyset-paginated list.
    pub async fn list_jobs(
        &self,
        filter: &JobFilter<'_>,
        after: Option<(i64, &str)>,
        limit: usize,
    ) -> Result<Vec<JobRow>, StoreError> {
        // Parameters are numbered in the order they are bound below.
        let mut conditions = String::from("1 = 1");
        let mut n = 0;
        let mut param = || {
            n += 1;
            format!("${n}")
        };
        if filter.tenant_id.is_some() {
            conditions.push_str(&format!(" AND tenant_id = {}", param()));
        }
        if filter.state.is_some() {
            conditions.push_str(&format!(" AND state = {}", param()));
        }
        if filter.map_id.is_some() {
            let m = param();
            conditions.push_str(&format!(
                " AND (source_map_id = {m} OR target_map_id = {m})"
            ));
        }
        if after.is_some() {
            let (a, b) = (param(), param());
            conditions.push_str(&format!(" AND (created_at, id) < ({a}, {b})"));
        }
        let limit_param = param();
        let sql = format!(
            "SELECT * FROM jobs WHERE {conditions} ORDER BY created_at DESC, id DESC \
             LIMIT {limit_param}"
        );
        on_pool!(self, |pool| {
            let mut q = sqlx::query_as::<_, JobRow>(sqlx::AssertSqlSafe(sql));
            if let Some(t) = filter.tenant_id {
                q = q.bind(t);
            }
            if let Some(s) = filter.state {
                q = q.bind(s.as_str());
            }
            if let Some(m) = filter.map_id {
                q = q.bind(m);
            }
            if let Some((created_at, id)) = after {
                q = q.bind(created_at).bind(id);
            }
            Ok(q.bind(i64::try_from(limit).unwrap_or(i64::MAX))
                .fetch_all(pool)
                .await?)
        })
    }

    /// `(queued, running)` job counts.
    pub async fn job_counts(&self) -> Result<(i64, i64), StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(concat!(
                "SELECT COUNT(*) FILTER (WHERE state = ",
                sql_state!(queued),
                "), \
             COUNT(*) FILTER (WHERE state = ",
                sql_state!(running),
                ") FROM jobs"
            ))
            .fetch_one(pool)
            .await?;
            Ok((row.try_get(0)?, row.try_get(1)?))
        })
    }

    /// Total maps and registrations in the store (for /metrics).
    pub async fn totals(&self) -> Result<(i64, i64), StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT (SELECT COUNT(*) FROM maps), (SELECT COUNT(*) FROM registrations)",
            )
            .fetch_one(pool)
            .await?;
            Ok((row.try_get(0)?, row.try_get(1)?))
        })
    }
}
