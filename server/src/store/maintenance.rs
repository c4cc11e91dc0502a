//! Maintenance: `admin check` (every row readable), `admin backup` (a consistent copy that
//! names damaged rows and carries on) and the orphan-object sweep.

use super::*;

/// What [`Store::check`] looked at.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Checked {
    pub maps: u64,
    pub registrations: u64,
    pub jobs: u64,
    /// Violations that are one map's own geometry (it does not decode, its object is missing,
    /// or its point count differs): the row is damaged, every other row is unaffected. The
    /// rest of the violations are the store's own (integrity, foreign keys, job invariants).
    pub damaged_maps: u64,
}

impl Checked {
    /// Whether every violation of `bad` is a damaged map row: the copy is usable for every
    /// other map (`admin backup` and `admin restore` carry on, naming the damaged rows).
    pub fn only_damaged_maps(&self, bad: &[String]) -> bool {
        bad.len() as u64 == self.damaged_maps
    }
}

impl Store {
    /// Deletes the objects under `maps/` that no row names and that were written more than
    /// `grace` ago (uploads that failed between writing their object and their row; `grace`
    /// must exceed the longest upload). Returns how many were deleted; nothing without an
    /// object store.
    pub async fn sweep_objects(&self, grace: Duration) -> Result<u64, StoreError> {
        let Some(objects) = &self.objects else {
            return Ok(0);
        };
        let before = now_ms() - grace.as_millis() as i64;
        let mut deleted = 0;
        for listed in objects.list("maps").await? {
            if listed.modified_ms >= before {
                continue;
            }
            let named: i64 = on_pool!(self, |pool| sqlx::query_scalar(
                "SELECT COUNT(*) FROM maps WHERE cloud_object = $1"
            )
            .bind(&listed.key)
            .fetch_one(pool)
            .await?);
            if named == 0 {
                objects.delete(&listed.key).await?;
                tracing::info!(object = %listed.key, "deleted an orphan object");
                deleted += 1;
            }
        }
        Ok(deleted)
    }

    /// Writes a consistent copy of the whole database to `out` while the store stays in use
    /// (SQLite's `VACUUM INTO`: one read transaction, so the copy is the state at one instant,
    /// compacted). `out` is created owner-only (0600) and must not exist yet, or be empty.
    /// PostgreSQL databases are backed up with `pg_dump` (`deploy/postgres/backup.sh`). With
    /// map geometry in an object store the database alone is not the whole state: refused.
    pub async fn backup(&self, out: &std::path::Path) -> Result<(), StoreError> {
        let Pool::Sqlite(pool) = &self.pool else {
            return Err(StoreError::Unsupported(
                "admin backup (use pg_dump)",
                Backend::Postgres.as_str(),
            ));
        };
        if self.objects.is_some() {
            return Err(StoreError::Unsupported(
                "admin backup with map geometry in an object store (copy the database with \
                 the server stopped, and the object folder)",
                Backend::Sqlite.as_str(),
            ));
        }
        if std::fs::metadata(out).is_ok_and(|m| m.len() > 0) {
            return Err(StoreError::Conflict(format!(
                "{} exists; a backup never overwrites a file",
                out.display()
            )));
        }
        create_private(out)?;
        let path = out.to_str().ok_or_else(|| {
            StoreError::Conflict(format!("{} is not a UTF-8 path", out.display()))
        })?;
        sqlx::query("VACUUM INTO $1")
            .bind(path)
            .execute(pool)
            .await?;
        Ok(())
    }

    /// Checks the stored data's invariants (`colabsfm admin check`, the crash campaign): on
    /// SQLite its integrity and foreign-key checks (PostgreSQL enforces foreign keys on every
    /// write), and on both: every map's geometry decodes to its recorded point count, no
    /// geometry kept for finished jobs, no running job without a lease, no job past its
    /// attempts. Reads every map's geometry once, row by row. Returns the violations (empty:
    /// clean) and what was checked.
    pub async fn check(&self) -> Result<(Vec<String>, Checked), StoreError> {
        let mut bad = Vec::new();
        if let Pool::Sqlite(pool) = &self.pool {
            let integrity: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
                .fetch_all(pool)
                .await?;
            if integrity != ["ok"] {
                bad.extend(
                    integrity
                        .into_iter()
                        .map(|m| format!("integrity_check: {m}")),
                );
            }
            let fk = sqlx::query("PRAGMA foreign_key_check")
                .fetch_all(pool)
                .await?;
            for r in fk {
                let table: String = r.try_get(0)?;
                let parent: String = r.try_get(2)?;
                bad.push(format!(
                    "foreign_key_check: a row of {table} points at a missing {parent}"
                ));
            }
        }
        let mut checked = Checked::default();
        on_pool!(self, |pool| {
            use tokio_stream::StreamExt;
            let mut maps =
                sqlx::query("SELECT id, num_points, cloud, cloud_object FROM maps").fetch(pool);
            while let Some(r) = maps.next().await {
                let r = r?;
                let id: String = r.try_get(0)?;
                let n: i64 = r.try_get(1)?;
                let cloud: Vec<u8> = r.try_get(2)?;
                let object: Option<String> = r.try_get(3)?;
                checked.maps += 1;
                let blob = match self.map_blob(&id, cloud, object).await {
                    Ok(b) => b,
                    Err(e @ (StoreError::Corrupt(_) | StoreError::Objects(_))) => {
                        bad.push(format!("map {id}: {e}"));
                        checked.damaged_maps += 1;
                        continue;
                    }
                    Err(e) => return Err(e),
                };
                let damage = match codec::decode(&blob) {
                    Ok(c) if c.len() as i64 == n => None,
                    Ok(c) => Some(format!("map {id}: {} points stored, {n} recorded", c.len())),
                    Err(e) => Some(format!("map {id}: geometry does not decode: {e}")),
                };
                if let Some(d) = damage {
                    bad.push(d);
                    checked.damaged_maps += 1;
                }
            }
        });
        let orphans: Vec<String> = on_pool!(self, |pool| sqlx::query_scalar(concat!(
            "SELECT DISTINCT c.job_id FROM job_clouds c JOIN jobs j ON j.id = c.job_id \
             WHERE j.state IN (",
            sql_state!(done),
            ", ",
            sql_state!(failed),
            ")"
        ),)
        .fetch_all(pool)
        .await?);
        bad.extend(
            orphans
                .into_iter()
                .map(|j| format!("job {j}: finished, geometry kept")),
        );
        let jobs: Vec<(String, String, i64, i64, Option<i64>)> = on_pool!(self, |pool| {
            sqlx::query_as("SELECT id, state, attempts, max_attempts, lease_until FROM jobs")
                .fetch_all(pool)
                .await?
        });
        for (id, state, attempts, max, lease) in jobs {
            checked.jobs += 1;
            if state == "running" && lease.is_none() {
                bad.push(format!("job {id}: running without a lease"));
            }
            if attempts > max {
                bad.push(format!("job {id}: {attempts} attempts of at most {max}"));
            }
        }
        checked.registrations = on_pool!(self, |pool| {
            sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM registrations")
                .fetch_one(pool)
                .await?
        })
        .try_into()
        .unwrap_or(0);
        Ok((bad, checked))
    }
}
