//! The workers' in-memory cache of prepared maps.
//!
//! Preparing a stored map (robust scale, normals, subsampling) is a pure function of its
//! geometry and the preparation options, so a map registered again — every automatic merge
//! registers a new map against several stored ones — reuses it. Entries are keyed by map id and
//! the options' JSON ([`model::registration::cache::Key`]), kept least recently used first out
//! (capacity `registration.prepared_cache`, 0 = off), and dropped when their map is deleted.
//! The store keeps a second, persistent copy ([`crate::store::StoredPrepared`]).

use std::sync::{Arc, Mutex};

use model::registration::cache::{ContentCache, Key};
use model::registration::prepare::{PrepareOptions, Prepared};
use tokio::runtime::Handle;

use crate::app::App;
use crate::store::codec;

/// Why a stored map could not be loaded to prepare it.
#[derive(Debug, thiserror::Error)]
pub(crate) enum PrepareError {
    /// Retrying cannot help (the map was deleted, bad options).
    #[error("{0}")]
    Permanent(String),
    /// Retrying may (a storage hiccup).
    #[error("{0}")]
    Transient(String),
}

struct Entry {
    map_id: String,
    prepared: Arc<Prepared>,
}

/// Prepared maps shared by the worker threads.
pub struct PreparedMaps(Mutex<ContentCache<Entry>>);

fn key(map_id: &str, options: &str) -> [u8; 32] {
    Key::new("prepared-map")
        .bytes(map_id.as_bytes())
        .bytes(options.as_bytes())
        .finish()
}

impl PreparedMaps {
    pub fn new(capacity: usize) -> Self {
        Self(Mutex::new(ContentCache::new(capacity)))
    }

    /// The map prepared with `options` (their JSON), if kept.
    pub fn get(&self, map_id: &str, options: &str) -> Option<Arc<Prepared>> {
        let mut cache = self.0.lock().ok()?;
        cache.get(&key(map_id, options)).map(|e| e.prepared.clone())
    }

    /// Keeps `prepared` as the map prepared with `options`.
    pub fn insert(&self, map_id: &str, options: &str, prepared: Arc<Prepared>) {
        if let Ok(mut cache) = self.0.lock() {
            let entry = Entry {
                map_id: map_id.to_string(),
                prepared,
            };
            cache.insert(key(map_id, options), Arc::new(entry));
        }
    }

    /// Drops every prepared form of a map.
    pub fn forget(&self, map_id: &str) {
        if let Ok(mut cache) = self.0.lock() {
            cache.retain(|e| e.map_id != map_id);
        }
    }
}

/// Either a prepared map or the reason registration cannot use it.
pub(crate) type Side = Result<Arc<Prepared>, String>;

pub(crate) fn prepare_options(app: &App) -> PrepareOptions {
    let r = &app.config.registration;
    #[allow(clippy::needless_update)]
    PrepareOptions {
        max_points: r.prepare_max_points,
        normal_neighbours: r.normal_neighbours,
        seed: r.seed,
        ..Default::default()
    }
}

/// Prepared map from the in-memory cache, the store's copy, or by preparing (and keeping) it.
/// A freshly prepared map is used as its stored copy decodes ([`codec::decode_prepared`]:
/// normals at 16-bit precision), so every job sees the same prepared map, cached or not.
pub(crate) fn prepared_map(
    app: &App,
    rt: &Handle,
    tenant: &str,
    id: &str,
    opts: &PrepareOptions,
) -> Result<Side, PrepareError> {
    let key = serde_json::to_string(opts).map_err(|e| PrepareError::Permanent(e.to_string()))?;
    if let Some(p) = app.prepared().get(id, &key) {
        return Ok(Ok(p));
    }
    let cloud = rt
        .block_on(app.store.load_cloud(tenant, id))
        .map_err(|e| PrepareError::Transient(e.to_string()))?
        .ok_or_else(|| PrepareError::Permanent(format!("map {id} no longer exists")))?;
    if let Some(p) = stored_prepared(app, rt, tenant, id, &key, &cloud)? {
        let p = Arc::new(p);
        app.prepared().insert(id, &key, p.clone());
        return Ok(Ok(p));
    }
    let prepared = {
        let _s = tracing::info_span!("prepare", map_id = %id, points = cloud.len()).entered();
        match model::registration::prepare::prepare(&cloud, opts) {
            Ok(p) => p,
            Err(e) => return Ok(Err(format!("cannot prepare map {id}: {e}"))),
        }
    };
    let prepared = match codec::encode_prepared(&prepared) {
        Some(blob) => {
            if let Err(e) = rt.block_on(app.store.store_prepared(id, &key, &blob)) {
                tracing::warn!(map_id = %id, error = %e, "cannot cache the prepared map");
            }
            match codec::decode_prepared(&blob, &cloud) {
                Ok(p) => p,
                Err(e) => {
                    tracing::warn!(map_id = %id, error = %e, "prepared cache does not decode");
                    prepared
                }
            }
        }
        None => prepared,
    };
    let p = Arc::new(prepared);
    app.prepared().insert(id, &key, p.clone());
    Ok(Ok(p))
}

/// The store's prepared copy of a map (its stored `cloud`) when it was prepared with the
/// options `key` (their JSON); `None` when there is none or it is unreadable (then it is
/// prepared again). Reads [`codec::encode_prepared`]'s blobs and the JSON the store kept before.
fn stored_prepared(
    app: &App,
    rt: &Handle,
    tenant: &str,
    id: &str,
    key: &str,
    cloud: &model::PointCloud,
) -> Result<Option<Prepared>, PrepareError> {
    let stored = rt
        .block_on(app.store.load_prepared(tenant, id))
        .map_err(|e| PrepareError::Transient(e.to_string()))?
        .ok_or_else(|| PrepareError::Permanent(format!("map {id} no longer exists")))?;
    let (Some(options), Some(blob)) = (&stored.options, &stored.blob) else {
        return Ok(None);
    };
    if options != key {
        return Ok(None);
    }
    let decoded = if codec::is_encoded_prepared(blob) {
        codec::decode_prepared(blob, cloud).map_err(|e| e.to_string())
    } else {
        serde_json::from_slice::<Prepared>(blob).map_err(|e| e.to_string())
    };
    match decoded {
        Ok(p) => Ok(Some(p)),
        Err(e) => {
            tracing::warn!(map_id = %id, error = %e, "prepared cache unreadable; preparing again");
            Ok(None)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::geometry::cloud::PointCloud;
    use nalgebra::Point3;

    fn prepared(x: f64) -> Arc<Prepared> {
        let pts = vec![Point3::new(x, 0.0, 0.0), Point3::new(0.0, 1.0, 0.0)];
        Arc::new(Prepared {
            input_indices: vec![0, 1],
            cloud: PointCloud::without_viewpoints(pts).unwrap(),
            centroid: Point3::origin(),
            unit: 1.0,
        })
    }

    #[test]
    fn entries_are_per_map_and_options_and_forgotten_with_their_map() {
        let maps = PreparedMaps::new(8);
        maps.insert("a", "{}", prepared(1.0));
        maps.insert("a", "{\"seed\":1}", prepared(2.0));
        maps.insert("b", "{}", prepared(3.0));
        let x = |p: Option<Arc<Prepared>>| p.map(|p| p.cloud.points()[0].x);
        assert_eq!(x(maps.get("a", "{}")), Some(1.0));
        assert_eq!(x(maps.get("a", "{\"seed\":1}")), Some(2.0));
        assert_eq!(x(maps.get("a", "{\"seed\":2}")), None);
        maps.forget("a");
        assert_eq!(x(maps.get("a", "{}")), None);
        assert_eq!(x(maps.get("b", "{}")), Some(3.0));
        let off = PreparedMaps::new(0);
        off.insert("a", "{}", prepared(1.0));
        assert!(off.get("a", "{}").is_none());
    }
}
