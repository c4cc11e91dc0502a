//! Tenants, API keys (SHA-256 hashes only), the principal behind a key, and a tenant's usage
//! against its quota.

use super::*;

/// A new API key: its public id and the secret, shown once.
#[derive(Debug, Clone)]
pub struct NewKey {
    pub id: String,
    pub key: String,
}

/// What `admin list-keys` shows of a key (never the secret or its hash).
#[derive(Debug, Clone, PartialEq)]
pub struct KeyInfo {
    pub id: String,
    /// Tenant name.
    pub tenant: String,
    pub role: Role,
    /// Whether the key may upload, delete and register.
    pub can_write: bool,
    pub label: String,
    /// Milliseconds since the Unix epoch.
    pub created_at: i64,
    pub expires_at: Option<i64>,
    pub revoked: bool,
}

impl Object {
    fn table(self) -> &'static str {
        match self {
            Object::Map => "maps",
            Object::Registration => "registrations",
            Object::Job => "jobs",
        }
    }
}

/// Per-tenant bounds [`Store::insert_map`] enforces in the transaction that stores the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapQuota {
    pub max_maps: u64,
    /// Bytes of encoded geometry (`maps.cloud`).
    pub max_stored_bytes: u64,
}

impl MapQuota {
    /// No bound.
    pub const NONE: MapQuota = MapQuota {
        max_maps: u64::MAX,
        max_stored_bytes: u64::MAX,
    };
}

/// Which bound of a [`MapQuota`] an upload would exceed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QuotaBound {
    /// `quota.max_maps`.
    Maps { limit: u64 },
    /// `quota.max_stored_bytes`: the tenant stores `used` bytes, the map needs `needed` more.
    StoredBytes { limit: u64, used: u64, needed: u64 },
}

/// What a tenant stores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Usage {
    pub maps: u64,
    /// Bytes of encoded geometry.
    pub stored_bytes: u64,
}

impl Usage {
    /// The bound one more map of `needed` bytes would exceed, if any.
    pub fn exceeded_by(&self, needed: u64, quota: &MapQuota) -> Option<QuotaBound> {
        if self.maps >= quota.max_maps {
            return Some(QuotaBound::Maps {
                limit: quota.max_maps,
            });
        }
        if self.stored_bytes.saturating_add(needed) > quota.max_stored_bytes {
            return Some(QuotaBound::StoredBytes {
                limit: quota.max_stored_bytes,
                used: self.stored_bytes,
                needed,
            });
        }
        None
    }
}

#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct Tenant {
    pub id: String,
    pub name: String,
    pub created_at: i64,
}

impl Store {
    pub async fn create_tenant(&self, name: &str) -> Result<Tenant, StoreError> {
        let t = Tenant {
            id: new_id("tn"),
            name: name.to_string(),
            created_at: now_ms(),
        };
        on_pool!(self, |pool| {
            let res = sqlx::query("INSERT INTO tenants (id, name, created_at) VALUES ($1, $2, $3)")
                .bind(&t.id)
                .bind(&t.name)
                .bind(t.created_at)
                .execute(pool)
                .await;
            match res {
                Ok(_) => Ok(t),
                Err(sqlx::Error::Database(e)) if e.is_unique_violation() => Err(
                    StoreError::Conflict(format!("tenant {name:?} already exists")),
                ),
                Err(e) => Err(e.into()),
            }
        })
    }

    pub async fn tenant_by_name(&self, name: &str) -> Result<Option<Tenant>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, Tenant>(
                "SELECT id, name, created_at FROM tenants WHERE name = $1",
            )
            .bind(name)
            .fetch_optional(pool)
            .await?)
        })
    }

    pub async fn list_tenants(&self) -> Result<Vec<Tenant>, StoreError> {
        on_pool!(self, |pool| {
            Ok(sqlx::query_as::<_, Tenant>(
                "SELECT id, name, created_at FROM tenants ORDER BY name",
            )
            .fetch_all(pool)
            .await?)
        })
    }

    /// Creates an API key for the tenant and returns it (the store keeps only its hash) with
    /// its public id. `expires_at`: milliseconds since the Unix epoch, `None` = never.
    pub async fn create_key(
        &self,
        tenant_id: &str,
        role: Role,
        can_write: bool,
        label: &str,
        expires_at: Option<i64>,
    ) -> Result<NewKey, StoreError> {
        let secret: [u8; 24] = rand::random();
        let key = format!(
            "csfm_{}",
            secret
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect::<String>()
        );
        let id = new_id("key");
        on_pool!(self, |pool| {
            sqlx::query(
            "INSERT INTO api_keys (key_hash, tenant_id, role, label, created_at, id, expires_at, \
             can_write) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
        )
        .bind(hash_key(&key))
        .bind(tenant_id)
        .bind(role.as_str())
        .bind(label)
        .bind(now_ms())
        .bind(&id)
        .bind(expires_at)
        .bind(can_write)
        .execute(pool)
        .await?;
            Ok(NewKey { id, key })
        })
    }

    /// Revokes a key by its id or its plaintext value; true when a key was revoked.
    pub async fn revoke_key(&self, id_or_key: &str) -> Result<bool, StoreError> {
        on_pool!(self, |pool| {
            let r = sqlx::query(
            "UPDATE api_keys SET revoked = TRUE WHERE (id = $1 OR key_hash = $2) AND NOT revoked",
        )
        .bind(id_or_key)
        .bind(hash_key(id_or_key))
        .execute(pool)
        .await?;
            Ok(r.rows_affected() > 0)
        })
    }

    /// Every key (never its secret), by tenant name then creation; one tenant's when given.
    pub async fn list_keys(&self, tenant_id: Option<&str>) -> Result<Vec<KeyInfo>, StoreError> {
        // Keys created in one millisecond are listed in insertion order.
        let sql = self.dialect(
            "SELECT k.id, t.name, k.role, k.label, k.created_at, k.expires_at, k.revoked, \
             k.can_write FROM api_keys k JOIN tenants t ON t.id = k.tenant_id \
             WHERE $1 IS NULL OR k.tenant_id = $1 ORDER BY t.name, k.created_at, k.rowid",
            "SELECT k.id, t.name, k.role, k.label, k.created_at, k.expires_at, k.revoked, \
             k.can_write FROM api_keys k JOIN tenants t ON t.id = k.tenant_id \
             WHERE $1::TEXT IS NULL OR k.tenant_id = $1 ORDER BY t.name, k.created_at, k.ord",
        );
        on_pool!(self, |pool| {
            let rows = sqlx::query(sql).bind(tenant_id).fetch_all(pool).await?;
            rows.into_iter()
                .map(|r| {
                    let role: String = r.try_get(2)?;
                    Ok(KeyInfo {
                        id: r.try_get(0)?,
                        tenant: r.try_get(1)?,
                        role: Role::parse(&role).ok_or_else(|| {
                            StoreError::Corrupt(format!("API key with unknown role {role:?}"))
                        })?,
                        label: r.try_get(3)?,
                        created_at: r.try_get(4)?,
                        expires_at: r.try_get(5)?,
                        revoked: r.try_get(6)?,
                        can_write: r.try_get(7)?,
                    })
                })
                .collect()
        })
    }

    /// The principal of a key; None for unknown, revoked or expired keys.
    pub async fn authenticate(&self, key: &str) -> Result<Option<Principal>, StoreError> {
        on_pool!(self, |pool| {
            let row = sqlx::query(
            "SELECT k.tenant_id, t.name, k.role, k.can_write FROM api_keys k \
             JOIN tenants t ON t.id = k.tenant_id \
             WHERE k.key_hash = $1 AND NOT k.revoked AND (k.expires_at IS NULL OR k.expires_at > $2)",
        )
        .bind(hash_key(key))
        .bind(now_ms())
        .fetch_optional(pool)
        .await?;
            let Some(row) = row else { return Ok(None) };
            let role: String = row.try_get(2)?;
            Ok(Some(Principal {
                tenant_id: row.try_get(0)?,
                tenant_name: row.try_get(1)?,
                role: Role::parse(&role).ok_or_else(|| {
                    StoreError::Corrupt(format!("API key with unknown role {role:?}"))
                })?,
                can_write: row.try_get(3)?,
            }))
        })
    }

    /// The tenant owning the object with this id, if any (operators' reads across tenants).
    pub async fn owner_of(&self, object: Object, id: &str) -> Result<Option<String>, StoreError> {
        on_pool!(self, |pool| {
            let sql = sqlx::AssertSqlSafe(format!(
                "SELECT tenant_id FROM {} WHERE id = $1",
                object.table()
            ));
            Ok(sqlx::query_scalar(sql)
                .bind(id)
                .fetch_optional(pool)
                .await?)
        })
    }

    /// What the tenant stores now.
    pub async fn usage(&self, tenant_id: &str) -> Result<Usage, StoreError> {
        on_pool!(self, |pool| { usage_in!(pool, tenant_id).await })
    }

    // ---- maps ----
}
