//! Registrations: reads for the API and the graph, and the loop closures a worker stores.

use model::merge::evidence::Evidence;
use model::registration::pipeline::{Candidate, StageTiming};
use model::Sim3;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::*;

/// Ids per statement in [`Store::registrations_by_ids`] (well under SQLite's and PostgreSQL's
/// bound on bound parameters).
const ROWS_PER_READ: usize = 500;

/// A stored registration (one row of `registrations`), in typed parts: what was registered
/// (ids, origin, mode, method, model), its transform, its quality, point counts, timings and
/// the hybrid's candidates.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct RegistrationRow {
    pub id: String,
    pub tenant_id: String,
    pub source_map_id: Option<String>,
    pub target_map_id: Option<String>,
    #[sqlx(try_from = "String")]
    pub origin: Origin,
    #[sqlx(try_from = "String")]
    pub mode: Mode,
    /// How it was computed (stored as [`RecordedMethod::encode`]).
    #[sqlx(try_from = "String")]
    pub method: RecordedMethod,
    pub model_version: String,
    /// Source map frame to target map frame, in map units (columns `scale`, `qw`, `qx`, `qy`,
    /// `qz`, `tx`, `ty`, `tz`). Always finite: [`RegistrationRow::set_transform`] records a
    /// non-finite estimate as identity (SQLite would store NaN as NULL), and such a row is
    /// never accepted.
    #[sqlx(flatten, try_from = "PoseColumns")]
    pub target_from_source: Sim3,
    #[sqlx(flatten)]
    pub quality: Quality,
    pub source_points: i64,
    pub target_points: i64,
    /// Wall time per pipeline stage (column `timings`, a JSON array of `{stage, ms}`).
    #[sqlx(try_from = "String")]
    pub timings: Timings,
    /// The hybrid's two matchers' outcomes (column `candidates`; empty for other methods).
    #[sqlx(try_from = "String")]
    pub candidates: Candidates,
    pub created_at: i64,
}

/// How good a stored registration is, and the gate's verdict on it.
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct Quality {
    pub correspondences: i64,
    pub inliers: i64,
    pub inlier_ratio: f64,
    /// Estimated overlap, a fraction of the source points.
    pub overlap: f64,
    pub accepted: bool,
    /// Why the gate refused it ("" when accepted).
    pub reason: String,
    /// Two-way overlap score of the transform (0 for rows stored before it was recorded).
    pub score: f64,
    /// Failed only `merge.min_score` and `merge.min_confidence`, neither below its cycle floor:
    /// a graph edge only when a consistent triangle supports it.
    pub tentative: bool,
    /// Merge confidence (`model::merge::confidence`; the graph's edge weight; 0 for rows stored
    /// before it was recorded, which the graph weighs by `score`).
    pub confidence: f64,
    /// What the transform does to the two maps (column `evidence`, JSON; `None` when none was
    /// measured).
    #[sqlx(try_from = "String")]
    pub evidence: StoredEvidence,
}

impl Quality {
    /// The quality of a registration that found nothing: no correspondences, not accepted.
    pub fn none() -> Self {
        Self {
            correspondences: 0,
            inliers: 0,
            inlier_ratio: 0.0,
            overlap: 0.0,
            accepted: false,
            reason: String::new(),
            score: 0.0,
            tentative: false,
            confidence: 0.0,
            evidence: StoredEvidence(None),
        }
    }
}

/// The pose columns of a row, as stored.
#[derive(Debug, Clone, Copy, sqlx::FromRow)]
pub struct PoseColumns {
    pub scale: f64,
    pub qw: f64,
    pub qx: f64,
    pub qy: f64,
    pub qz: f64,
    pub tx: f64,
    pub ty: f64,
    pub tz: f64,
}

impl From<&Sim3> for PoseColumns {
    fn from(t: &Sim3) -> Self {
        let q = t.quaternion();
        Self {
            scale: t.scale,
            qw: q.w,
            qx: q.i,
            qy: q.j,
            qz: q.k,
            tx: t.translation.x,
            ty: t.translation.y,
            tz: t.translation.z,
        }
    }
}

impl From<PoseColumns> for Sim3 {
    /// The stored quaternion is normalised on reading.
    fn from(p: PoseColumns) -> Self {
        let q = UnitQuaternion::from_quaternion(Quaternion::new(p.qw, p.qx, p.qy, p.qz));
        Sim3::new(
            p.scale,
            q.to_rotation_matrix(),
            Vector3::new(p.tx, p.ty, p.tz),
        )
    }
}

/// JSON array columns the server writes and reads back: a value that does not parse reads as
/// empty, as an API read of a registration should not fail on its diagnostics.
macro_rules! json_column {
    ($(#[$doc:meta])* $name:ident($inner:ty), $empty:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Default)]
        pub struct $name(pub $inner);

        impl From<String> for $name {
            fn from(text: String) -> Self {
                Self(serde_json::from_str(&text).unwrap_or_default())
            }
        }

        impl $name {
            /// The stored text.
            pub fn to_json(&self) -> String {
                serde_json::to_string(&self.0).unwrap_or_else(|_| $empty.into())
            }
        }
    };
}

json_column!(
    /// Column `timings`: wall time per pipeline stage.
    Timings(Vec<StageTiming>),
    "[]"
);
json_column!(
    /// Column `candidates`: the hybrid's two matchers' outcomes.
    Candidates(Vec<Candidate>),
    "[]"
);
/// Column `evidence`: what the transform does to the two maps. `None` is stored as `{}` (the
/// column's default, which rows stored before the evidence have); `{}`, or anything else that
/// is not an evidence object, reads as `None`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StoredEvidence(pub Option<Evidence>);

impl From<String> for StoredEvidence {
    fn from(text: String) -> Self {
        Self(serde_json::from_str(&text).ok())
    }
}

impl StoredEvidence {
    /// The stored text.
    pub fn to_json(&self) -> String {
        self.0
            .and_then(|e| serde_json::to_string(&e).ok())
            .unwrap_or_else(|| "{}".into())
    }
}

impl RegistrationRow {
    /// Records `target_from_source` in this row: a non-finite transform is recorded as
    /// identity (and its row must not be accepted).
    pub fn set_transform(&mut self, target_from_source: &Sim3) {
        self.target_from_source = if target_from_source.is_valid() {
            *target_from_source
        } else {
            Sim3::identity()
        };
    }

    /// A new row (id `reg_…`, created now) of a registration that found nothing yet: no maps,
    /// identity transform, no correspondences, not accepted. Callers fill in the rest.
    pub fn unregistered(
        tenant_id: &str,
        origin: Origin,
        mode: Mode,
        method: RecordedMethod,
        model_version: String,
    ) -> Self {
        Self {
            id: new_id("reg"),
            tenant_id: tenant_id.to_string(),
            source_map_id: None,
            target_map_id: None,
            origin,
            mode,
            method,
            model_version,
            target_from_source: Sim3::identity(),
            quality: Quality::none(),
            source_points: 0,
            target_points: 0,
            timings: Timings::default(),
            candidates: Candidates::default(),
            created_at: now_ms(),
        }
    }
}

impl Store {
    pub async fn get_registration(
        &self,
        tenant_id: &str,
        id: &str,
    ) -> Result<Option<RegistrationRow>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, RegistrationRow>(
                "SELECT * FROM registrations WHERE tenant_id = $1 AND id = $2",
            )
            .bind(tenant_id)
            .bind(id)
            .fetch_optional(pool)
            .await?)
        })
    }

    /// The graph's input, oldest first: the tenant's registrations between two stored maps that
    /// are accepted or tentative (its edges), or that the gate rejected but that found a
    /// transform (score > 0: its evidence against joins).
    pub async fn graph_registrations(
        &self,
        tenant_id: &str,
    ) -> Result<Vec<RegistrationRow>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, RegistrationRow>(
                "SELECT * FROM registrations WHERE tenant_id = $1 \
             AND (accepted OR tentative OR score > 0) \
             AND source_map_id IS NOT NULL AND target_map_id IS NOT NULL ORDER BY created_at, id",
            )
            .bind(tenant_id)
            .fetch_all(pool)
            .await?)
        })
    }

    /// The ids and creation times of the rows [`Store::graph_registrations`] reads, in no
    /// particular order: one narrow read that tells a cached graph input which rows are new and
    /// which are gone (`crate::graphs`; rows never change once stored).
    pub async fn graph_registration_ids(
        &self,
        tenant_id: &str,
    ) -> Result<Vec<(String, i64)>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, (String, i64)>(
                "SELECT id, created_at FROM registrations WHERE tenant_id = $1 \
             AND (accepted OR tentative OR score > 0) \
             AND source_map_id IS NOT NULL AND target_map_id IS NOT NULL",
            )
            .bind(tenant_id)
            .fetch_all(pool)
            .await?)
        })
    }

    /// The tenant's registrations with these ids (those that exist), in no particular order;
    /// `ids` may be of any length (read in batches of [`ROWS_PER_READ`]).
    pub async fn registrations_by_ids(
        &self,
        tenant_id: &str,
        ids: &[String],
    ) -> Result<Vec<RegistrationRow>, StoreError> {
        let mut rows = Vec::with_capacity(ids.len());
        for batch in ids.chunks(ROWS_PER_READ) {
            let placeholders: Vec<String> =
                (0..batch.len()).map(|i| format!("${}", i + 2)).collect();
            let sql = format!(
                "SELECT * FROM registrations WHERE tenant_id = $1 AND id IN ({})",
                placeholders.join(", ")
            );
            on_pool!(self, |pool| {
                // Only placeholders are formatted in: the ids are bound.
                let mut q = sqlx::query_as::<_, RegistrationRow>(sqlx::AssertSqlSafe(sql.clone()))
                    .bind(tenant_id);
                for id in batch {
                    q = q.bind(id);
                }
                rows.extend(q.fetch_all(pool).await?);
            });
        }
        Ok(rows)
    }

    /// Stores registrations computed elsewhere, in one transaction, as they are (ids, maps,
    /// flags): what `colabsfm bench graph` fills a tenant with. The server stores its own
    /// through [`Store::complete_job`] and [`Store::insert_closure`], which check the maps.
    pub async fn insert_registrations(&self, rows: &[RegistrationRow]) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            for reg in rows {
                bind_registration!(
                    sqlx::query(registration_insert!()),
                    reg,
                    &reg.source_map_id,
                    &reg.target_map_id,
                    reg.quality.accepted,
                    reg.quality.tentative
                )
                .execute(&mut *tx)
                .await?;
            }
            tx.commit().await?;
            Ok(())
        })
    }

    /// Counts of all registrations and accepted ones (for metrics/tests).
    pub async fn count_registrations(&self, tenant_id: &str) -> Result<i64, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_scalar("SELECT COUNT(*) FROM registrations WHERE tenant_id = $1")
                    .bind(tenant_id)
                    .fetch_one(pool)
                    .await?,
            )
        })
    }

    // ---- jobs ----

    /// Stores a loop closure ([`Origin::Closure`]) unless it does not name both maps, one of
    /// them no longer exists, or a row with its id is stored already: a closure's id is derived from
    /// the upload and the pair (`crate::closure`), so two workers that close the same loop
    /// store it once. Returns whether it was stored.
    pub async fn insert_closure(&self, reg: &RegistrationRow) -> Result<bool, StoreError> {
        let (Some(source), Some(target)) = (&reg.source_map_id, &reg.target_map_id) else {
            return Ok(false);
        };
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            let n: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM maps WHERE tenant_id = $1 AND (id = $2 OR id = $3)",
            )
            .bind(&reg.tenant_id)
            .bind(source)
            .bind(target)
            .fetch_one(&mut *tx)
            .await?;
            if n < 2 {
                tx.rollback().await?;
                return Ok(false);
            }
            let r = bind_registration!(
                sqlx::query(concat!(
                    registration_insert!(),
                    " ON CONFLICT (id) DO NOTHING"
                )),
                reg,
                source,
                target,
                reg.quality.accepted,
                reg.quality.tentative
            )
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// The (source, target) maps of every loop closure a tenant has tried, kept or not.
    pub async fn closure_pairs(
        &self,
        tenant_id: &str,
    ) -> Result<Vec<(String, String)>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, (String, String)>(
                "SELECT source_map_id, target_map_id FROM registrations WHERE tenant_id = $1 \
                 AND origin = 'closure' AND source_map_id IS NOT NULL AND target_map_id IS NOT NULL",
            )
            .bind(tenant_id)
            .fetch_all(pool)
            .await?)
        })
    }
}
