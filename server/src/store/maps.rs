//! Maps: insert (with the quota checked in the same transaction), idempotency keys, metadata
//! reads and updates, geometry and the prepared cache, descriptors, delete.

use super::*;

/// Metadata of a stored map (no geometry).
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct MapMeta {
    pub id: String,
    pub tenant_id: String,
    pub seq: i64,
    pub name: String,
    pub format: String,
    pub num_points: i64,
    pub num_viewpoints: i64,
    pub has_normals: bool,
    pub created_at: i64,
    pub stored_bytes: i64,
    /// JSON object of the map's labels.
    pub labels: String,
    /// JSON of its geo hint (`model::merge::georef::GeoHint`), if any.
    pub geo: Option<String>,
    /// JSON of its device frame (`model::registration::gravity::DeviceFrame`), if any.
    pub device_frame: Option<String>,
}

/// A map to insert.
pub struct NewMap<'a> {
    pub tenant_id: &'a str,
    pub name: &'a str,
    pub format: &'a str,
    pub cloud: &'a PointCloud,
    /// JSON of the global descriptor.
    pub descriptor: &'a str,
    /// JSON object of the map's labels (checked by the caller).
    pub labels: &'a str,
    /// JSON of its geo hint (checked by the caller).
    pub geo: Option<&'a str>,
    /// JSON of its device frame (checked by the caller).
    pub device_frame: Option<&'a str>,
    /// The client's idempotency key and the upload's digest, stored with the map in one
    /// transaction ([`Store::upload_key`]).
    pub idempotency: Option<(&'a str, &'a str)>,
    /// The tenant's bounds, checked in the same transaction.
    pub quota: MapQuota,
}

/// A stored idempotency key ([`Store::upload_key`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UploadKey {
    pub map_id: String,
    pub body_sha256: String,
    pub merge_job_ids: Vec<String>,
}

/// Outcome of [`Store::insert_map`].
#[derive(Debug)]
pub enum Inserted {
    Map(MapMeta),
    /// Another upload with the same idempotency key was stored first.
    KeyTaken(UploadKey),
    /// Storing the map would exceed the tenant's quota; nothing was stored.
    OverQuota(QuotaBound),
}

/// The prepared form of a map as the store keeps it: the options it was prepared with (JSON)
/// and the serialised [`model::registration::prepare::Prepared`]; both `None` until a worker
/// has prepared the map.
pub struct StoredPrepared {
    pub options: Option<String>,
    pub blob: Option<Vec<u8>>,
}

const MAP_META_COLUMNS: &str = "id, tenant_id, seq, name, format, num_points, num_viewpoints, \
     has_normals, created_at, cloud_bytes AS stored_bytes, labels, geo, device_frame";

impl Store {
    /// Stores a map (and its idempotency key, when it has one, in the same transaction). With
    /// an object store the geometry is written there first, and deleted again when the row is
    /// not stored (over quota, a taken idempotency key, an error).
    pub async fn insert_map(&self, m: NewMap<'_>) -> Result<Inserted, StoreError> {
        let id = new_id("map");
        let blob = codec::encode(m.cloud);
        let Some(objects) = &self.objects else {
            return self.insert_map_row(&m, &id, &blob, None).await;
        };
        let key = objects::map_key(m.tenant_id, &id);
        objects.put(&key, blob.clone()).await?;
        let inserted = self.insert_map_row(&m, &id, &blob, Some(&key)).await;
        if !matches!(inserted, Ok(Inserted::Map(_))) {
            if let Err(e) = objects.delete(&key).await {
                tracing::warn!(object = %key, error = %e, "cannot delete the object of a map not stored; the sweeper will");
            }
        }
        inserted
    }

    /// The row of [`Store::insert_map`]: `blob` is the encoded geometry, kept in the row
    /// unless it is the object `object`.
    pub(super) async fn insert_map_row(
        &self,
        m: &NewMap<'_>,
        id: &str,
        blob: &[u8],
        object: Option<&str>,
    ) -> Result<Inserted, StoreError> {
        // SQLite numbers maps under its write lock; PostgreSQL draws from a sequence.
        let insert = self.dialect(
            "INSERT INTO maps (id, tenant_id, seq, name, format, num_points, num_viewpoints, \
             has_normals, created_at, cloud, descriptor, labels, geo, cloud_object, cloud_bytes, \
             device_frame) \
             VALUES ($1, $2, (SELECT COALESCE(MAX(seq), 0) + 1 FROM maps), $3, $4, $5, $6, $7, \
             $8, $9, $10, $11, $12, $13, $14, $15)",
            "INSERT INTO maps (id, tenant_id, seq, name, format, num_points, num_viewpoints, \
             has_normals, created_at, cloud, descriptor, labels, geo, cloud_object, cloud_bytes, \
             device_frame) \
             VALUES ($1, $2, nextval('map_seq'), $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, \
             $13, $14, $15)",
        );
        let in_row: &[u8] = if object.is_some() { &[] } else { blob };
        on_pool!(self, |pool| {
            let now = now_ms();
            let mut tx = pool.begin().await?;
            if let Some(lock) = self.advisory_lock() {
                sqlx::query(lock)
                    .bind(format!("maps:{}", m.tenant_id))
                    .execute(&mut *tx)
                    .await?;
            }
            sqlx::query(insert)
                .bind(id)
                .bind(m.tenant_id)
                .bind(m.name)
                .bind(m.format)
                .bind(m.cloud.len() as i64)
                .bind(m.cloud.distinct_viewpoints() as i64)
                .bind(m.cloud.normals().is_some())
                .bind(now)
                .bind(in_row)
                .bind(m.descriptor)
                .bind(m.labels)
                .bind(m.geo)
                .bind(object)
                .bind(blob.len() as i64)
                .bind(m.device_frame)
                .execute(&mut *tx)
                .await?;
            if let Some((key, digest)) = m.idempotency {
                let r = sqlx::query(
                    "INSERT INTO upload_keys (tenant_id, key, map_id, body_sha256, created_at) \
                 VALUES ($1, $2, $3, $4, $5)",
                )
                .bind(m.tenant_id)
                .bind(key)
                .bind(id)
                .bind(digest)
                .bind(now)
                .execute(&mut *tx)
                .await;
                match r {
                    Ok(_) => {}
                    Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
                        tx.rollback().await?;
                        return match self.upload_key(m.tenant_id, key).await? {
                            Some(k) => Ok(Inserted::KeyTaken(k)),
                            None => Err(StoreError::Conflict(format!(
                                "idempotency key {key:?} is being used by another upload"
                            ))),
                        };
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            // Counted after the insert, in its transaction: SQLite's write lock (or, on
            // PostgreSQL, the tenant's advisory lock) is held, so concurrent uploads of the tenant
            // cannot both fit under the bound.
            let after = usage_in!(&mut *tx, m.tenant_id).await?;
            let before = Usage {
                maps: after.maps.saturating_sub(1),
                stored_bytes: after.stored_bytes.saturating_sub(blob.len() as u64),
            };
            if let Some(bound) = before.exceeded_by(blob.len() as u64, &m.quota) {
                tx.rollback().await?;
                return Ok(Inserted::OverQuota(bound));
            }
            tx.commit().await?;
            self.get_map(m.tenant_id, id)
                .await?
                .map(Inserted::Map)
                .ok_or_else(|| StoreError::Corrupt(format!("map {id} vanished after insert")))
        })
    }

    /// The map an idempotency key of the tenant stored, if any.
    pub async fn upload_key(
        &self,
        tenant_id: &str,
        key: &str,
    ) -> Result<Option<UploadKey>, StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT map_id, body_sha256, merge_job_ids FROM upload_keys \
             WHERE tenant_id = $1 AND key = $2",
            )
            .bind(tenant_id)
            .bind(key)
            .fetch_optional(pool)
            .await?;
            row.map(|r| {
                let jobs: String = r.try_get(2)?;
                Ok(UploadKey {
                    map_id: r.try_get(0)?,
                    body_sha256: r.try_get(1)?,
                    merge_job_ids: serde_json::from_str(&jobs).map_err(|e| {
                        StoreError::Corrupt(format!("upload key {key:?}: merge_job_ids: {e}"))
                    })?,
                })
            })
            .transpose()
        })
    }

    /// Records the automatic-merge jobs of the upload an idempotency key stored, for its
    /// replays.
    pub async fn set_upload_key_jobs(
        &self,
        tenant_id: &str,
        key: &str,
        jobs: &[String],
    ) -> Result<(), StoreError> {
        let json = serde_json::to_string(jobs)
            .map_err(|e| StoreError::Corrupt(format!("cannot serialise job ids: {e}")))?;
        on_pool!(self, |pool| {
            sqlx::query(
                "UPDATE upload_keys SET merge_job_ids = $1 WHERE tenant_id = $2 AND key = $3",
            )
            .bind(json)
            .bind(tenant_id)
            .bind(key)
            .execute(pool)
            .await?;
            Ok(())
        })
    }

    pub async fn get_map(&self, tenant_id: &str, id: &str) -> Result<Option<MapMeta>, StoreError> {
        on_pool!(self, |pool| {
            let sql = sqlx::AssertSqlSafe(format!(
                "SELECT {MAP_META_COLUMNS} FROM maps WHERE tenant_id = $1 AND id = $2"
            ));
            Ok(sqlx::query_as::<_, MapMeta>(sql)
                .bind(tenant_id)
                .bind(id)
                .fetch_optional(pool)
                .await?)
        })
    }

    /// The tenant's maps, oldest first.
    pub async fn list_maps(&self, tenant_id: &str) -> Result<Vec<MapMeta>, StoreError> {
        on_pool!(self, |pool| {
            let sql = sqlx::AssertSqlSafe(format!(
                "SELECT {MAP_META_COLUMNS} FROM maps WHERE tenant_id = $1 ORDER BY seq"
            ));
            Ok(sqlx::query_as::<_, MapMeta>(sql)
                .bind(tenant_id)
                .fetch_all(pool)
                .await?)
        })
    }

    /// Up to `limit` of the tenant's maps after sequence number `after` (all when `None`)
    /// that carry every label of `labels` (key, value), oldest first: one page of a
    /// keyset-paginated list.
    pub async fn list_maps_after(
        &self,
        tenant_id: &str,
        after: Option<i64>,
        labels: &[(&str, &str)],
        limit: usize,
    ) -> Result<Vec<MapMeta>, StoreError> {
        // One bound condition per label: the label's value (a JSON string) equals `value`.
        // SQLite takes the key as a JSON path, PostgreSQL as an object key.
        let backend = self.backend();
        let conditions: String = (0..labels.len())
            .map(|k| {
                let (key, value) = (3 + 2 * k, 4 + 2 * k);
                match backend {
                    Backend::Sqlite => format!(" AND json_extract(labels, ${key}) = ${value}"),
                    Backend::Postgres => format!(" AND (labels::jsonb ->> ${key}) = ${value}"),
                }
            })
            .collect();
        let limit_param = 3 + 2 * labels.len();
        let sql = format!(
            "SELECT {MAP_META_COLUMNS} FROM maps WHERE tenant_id = $1 AND seq > $2{conditions} \
             ORDER BY seq LIMIT ${limit_param}"
        );
        on_pool!(self, |pool| {
            let mut q = sqlx::query_as::<_, MapMeta>(sqlx::AssertSqlSafe(sql))
                .bind(tenant_id)
                .bind(after.unwrap_or(i64::MIN));
            for (key, value) in labels {
                let key = match backend {
                    Backend::Sqlite => format!("$.\"{key}\""),
                    Backend::Postgres => key.to_string(),
                };
                q = q.bind(key).bind(*value);
            }
            Ok(q.bind(i64::try_from(limit).unwrap_or(i64::MAX))
                .fetch_all(pool)
                .await?)
        })
    }

    /// Renames a map and/or replaces its labels (JSON object); `None` leaves a field as it
    /// is. Returns the updated map, `None` when the tenant has no such map.
    pub async fn update_map(
        &self,
        tenant_id: &str,
        id: &str,
        name: Option<&str>,
        labels: Option<&str>,
        device_frame: Option<Option<&str>>,
    ) -> Result<Option<MapMeta>, StoreError> {
        on_pool!(self, |pool| {
            let r = sqlx::query(
                "UPDATE maps SET name = COALESCE($1, name), labels = COALESCE($2, labels), \
                 device_frame = CASE WHEN $5 THEN $6 ELSE device_frame END \
             WHERE tenant_id = $3 AND id = $4",
            )
            .bind(name)
            .bind(labels)
            .bind(tenant_id)
            .bind(id)
            .bind(device_frame.is_some())
            .bind(device_frame.flatten())
            .execute(pool)
            .await?;
            if r.rows_affected() == 0 {
                return Ok(None);
            }
            self.get_map(tenant_id, id).await
        })
    }

    /// Number of maps the tenant holds.
    pub async fn count_maps(&self, tenant_id: &str) -> Result<i64, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_scalar("SELECT COUNT(*) FROM maps WHERE tenant_id = $1")
                    .bind(tenant_id)
                    .fetch_one(pool)
                    .await?,
            )
        })
    }

    /// The map's geometry.
    pub async fn load_cloud(
        &self,
        tenant_id: &str,
        id: &str,
    ) -> Result<Option<PointCloud>, StoreError> {
        on_pool!(self, |pool| {
            let row: Option<(Vec<u8>, Option<String>)> = sqlx::query_as(
                "SELECT cloud, cloud_object FROM maps WHERE tenant_id = $1 AND id = $2",
            )
            .bind(tenant_id)
            .bind(id)
            .fetch_optional(pool)
            .await?;
            let Some((cloud, object)) = row else {
                return Ok(None);
            };
            let blob = self.map_blob(id, cloud, object).await?;
            codec::decode(&blob)
                .map(Some)
                .map_err(|e| StoreError::Corrupt(format!("map {id}: {e}")))
        })
    }

    /// The map's prepared cache, None when the map does not exist.
    pub async fn load_prepared(
        &self,
        tenant_id: &str,
        id: &str,
    ) -> Result<Option<StoredPrepared>, StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
                "SELECT prepared_options, prepared FROM maps WHERE tenant_id = $1 AND id = $2",
            )
            .bind(tenant_id)
            .bind(id)
            .fetch_optional(pool)
            .await?;
            row.map(|r| {
                Ok(StoredPrepared {
                    options: r.try_get(0)?,
                    blob: r.try_get(1)?,
                })
            })
            .transpose()
        })
    }

    /// Stores the prepared cache of a map (no-op when the map was deleted meanwhile).
    pub async fn store_prepared(
        &self,
        id: &str,
        options: &str,
        blob: &[u8],
    ) -> Result<(), StoreError> {
        on_pool!(self, |pool| {
            sqlx::query("UPDATE maps SET prepared_options = $1, prepared = $2 WHERE id = $3")
                .bind(options)
                .bind(blob)
                .bind(id)
                .execute(pool)
                .await?;
            Ok(())
        })
    }

    /// `(map id, descriptor JSON)` of the tenant's maps, oldest first.
    pub async fn map_descriptors(
        &self,
        tenant_id: &str,
    ) -> Result<Vec<(String, String)>, StoreError> {
        on_pool!(self, |pool| {
            let rows =
                sqlx::query("SELECT id, descriptor FROM maps WHERE tenant_id = $1 ORDER BY seq")
                    .bind(tenant_id)
                    .fetch_all(pool)
                    .await?;
            rows.into_iter()
                .map(|r| Ok((r.try_get(0)?, r.try_get(1)?)))
                .collect()
        })
    }

    /// The ids of the tenant's maps, oldest first (from the `maps_tenant` index alone: no
    /// row, geometry or descriptor is read).
    pub async fn map_ids(&self, tenant_id: &str) -> Result<Vec<String>, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_scalar("SELECT id FROM maps WHERE tenant_id = $1 ORDER BY seq")
                    .bind(tenant_id)
                    .fetch_all(pool)
                    .await?,
            )
        })
    }

    /// Replaces a map's descriptor JSON (`admin redescribe`); false when there is no such map.
    pub async fn set_descriptor(
        &self,
        tenant_id: &str,
        id: &str,
        descriptor: &str,
    ) -> Result<bool, StoreError> {
        on_pool!(self, |pool| {
            let r = sqlx::query("UPDATE maps SET descriptor = $1 WHERE tenant_id = $2 AND id = $3")
                .bind(descriptor)
                .bind(tenant_id)
                .bind(id)
                .execute(pool)
                .await?;
            Ok(r.rows_affected() > 0)
        })
    }

    /// One map's descriptor JSON, if the map exists.
    pub async fn map_descriptor(
        &self,
        tenant_id: &str,
        id: &str,
    ) -> Result<Option<String>, StoreError> {
        on_pool!(self, |pool| {
            Ok(
                sqlx::query_scalar("SELECT descriptor FROM maps WHERE tenant_id = $1 AND id = $2")
                    .bind(tenant_id)
                    .bind(id)
                    .fetch_optional(pool)
                    .await?,
            )
        })
    }

    /// Deletes a map and (by cascade) its registrations; true when it existed.
    pub async fn delete_map(&self, tenant_id: &str, id: &str) -> Result<bool, StoreError> {
        on_pool!(self, |pool| {
            let mut tx = pool.begin().await?;
            sqlx::query(
            "DELETE FROM registrations WHERE tenant_id = $1 AND (source_map_id = $2 OR target_map_id = $2)",
        )
        .bind(tenant_id)
        .bind(id)
        .execute(&mut *tx)
        .await?;
            let deleted: Option<Option<String>> = sqlx::query_scalar(
                "DELETE FROM maps WHERE tenant_id = $1 AND id = $2 RETURNING cloud_object",
            )
            .bind(tenant_id)
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
            tx.commit().await?;
            // After the row: a failure here leaves an orphan object for the sweeper, never a
            // row without its geometry.
            if let Some(Some(key)) = &deleted {
                if let Err(e) = self.objects_for(id)?.delete(key).await {
                    tracing::warn!(object = %key, error = %e, "cannot delete a map's object; the sweeper will");
                }
            }
            Ok(deleted.is_some())
        })
    }

    // ---- registrations ----
}
