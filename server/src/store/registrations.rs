//! Registrations: reads for the API and the graph, and the loop closures a worker stores.

use super::*;

/// A stored registration (one row of `registrations`).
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
    pub scale: f64,
    pub qw: f64,
    pub qx: f64,
    pub qy: f64,
    pub qz: f64,
    pub tx: f64,
    pub ty: f64,
    pub tz: f64,
    pub correspondences: i64,
    pub inliers: i64,
    pub inlier_ratio: f64,
    pub overlap: f64,
    pub accepted: bool,
    pub reason: String,
    /// Two-way overlap score of the transform (the gate's confidence; 0 for rows stored before
    /// it was recorded).
    pub score: f64,
    /// Failed only `merge.min_score` and `merge.min_confidence`, neither below its cycle floor:
    /// a graph edge only when a consistent triangle supports it.
    pub tentative: bool,
    /// Merge confidence (`model::merge::confidence`; the graph's edge weight; 0 for rows stored
    /// before it was recorded, which the graph weighs by `score`).
    pub confidence: f64,
    /// JSON of `model::merge::evidence::Evidence` (`{}` when none was measured).
    pub evidence: String,
    pub source_points: i64,
    pub target_points: i64,
    /// JSON array of `{stage, ms}`.
    pub timings: String,
    /// JSON array of `model::registration::pipeline::Candidate` (hybrid registrations; `[]`
    /// otherwise).
    pub candidates: String,
    pub created_at: i64,
}

impl RegistrationRow {
    /// Records `target_from_source` in this row. SQLite stores NaN as NULL: a non-finite transform is
    /// recorded as identity (and its row must not be accepted).
    pub fn set_transform(&mut self, target_from_source: &model::Sim3) {
        let t = if target_from_source.is_valid() {
            *target_from_source
        } else {
            model::Sim3::identity()
        };
        let q = t.quaternion();
        self.scale = t.scale;
        self.qw = q.w;
        self.qx = q.i;
        self.qy = q.j;
        self.qz = q.k;
        self.tx = t.translation.x;
        self.ty = t.translation.y;
        self.tz = t.translation.z;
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
            score: 0.0,
            tentative: false,
            confidence: 0.0,
            evidence: "{}".into(),
            source_points: 0,
            target_points: 0,
            timings: "[]".into(),
            candidates: "[]".into(),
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
                reg.accepted,
                reg.tentative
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
