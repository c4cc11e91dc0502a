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
use model::registration::prepare::Prepared;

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
