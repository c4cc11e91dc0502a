//! The tenants' map descriptors in memory: what candidate choice (every upload) and the graph
//! (every build) read, parsed once per map instead of once per read.
//!
//! A map's descriptor changes only when `admin redescribe` rewrites one that lacks this build's
//! place words (`PATCH` edits metadata only; redescribing a current descriptor gives the same
//! one). Each read lists the tenant's map ids from the store (one query on the `maps_tenant`
//! index, so maps stored or deleted through another process are seen), parses only the ids it
//! has not seen or whose cached descriptor lacks this build's words (a redescribe may have
//! given them since), and forgets those no longer listed: the store
//! stays the one truth, shared by every replica, and a restarted server rebuilds its entries
//! on first read. A read of a tenant with `N` maps, `k` of them new, costs the id listing
//! (`O(N)`) plus `k` descriptor fetches and parses, instead of `N` parses.
//!
//! At most `merge.descriptor_cache` maps are kept over all tenants: the tenant read longest ago
//! is dropped first, and a tenant larger than the whole cache is read from the store each time.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

use model::merge::descriptor::GlobalDescriptor;
use model::merge::retrieval::Vocabulary;

use crate::store::{Store, StoreError};

/// Fewer new maps than this are fetched one by one; more, with one read of all descriptors.
const FETCH_ONE_BY_ONE: usize = 32;

/// Descriptors by tenant and map id (see the module docs).
#[derive(Debug)]
pub struct Descriptors {
    capacity: usize,
    inner: Mutex<Inner>,
}

#[derive(Debug, Default)]
struct Inner {
    tenants: HashMap<String, Tenant>,
    /// Read counter, for dropping the tenant read longest ago.
    clock: u64,
}

#[derive(Debug, Default)]
struct Tenant {
    maps: HashMap<String, Arc<GlobalDescriptor>>,
    last_read: u64,
}

impl Inner {
    fn held(&self) -> usize {
        self.tenants.values().map(|t| t.maps.len()).sum()
    }
}

impl Descriptors {
    /// A cache of at most `capacity` maps (0: none, every read parses from the store).
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            inner: Mutex::new(Inner::default()),
        }
    }

    /// Maps cached now (all tenants).
    pub fn len(&self) -> usize {
        self.lock().held()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves at worst a partly filled map of true entries.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The tenant's maps with a readable descriptor, oldest first (a descriptor that does not
    /// parse is left out, as the store's readers always have).
    pub async fn of_tenant(
        &self,
        store: &Store,
        tenant_id: &str,
    ) -> Result<Vec<(String, Arc<GlobalDescriptor>)>, StoreError> {
        let ids = store.map_ids(tenant_id).await?;
        let vocabulary = Vocabulary::bundled();
        let missing: Vec<String> = {
            let inner = self.lock();
            let known = inner.tenants.get(tenant_id);
            ids.iter()
                .filter(|id| {
                    known
                        .and_then(|t| t.maps.get(*id))
                        .is_none_or(|d| d.words_under(vocabulary).is_none())
                })
                .cloned()
                .collect()
        };
        let fetched = self.fetch(store, tenant_id, &missing).await?;
        let mut inner = self.lock();
        inner.clock += 1;
        let clock = inner.clock;
        let tenant = inner.tenants.entry(tenant_id.to_string()).or_default();
        tenant.last_read = clock;
        let listed: HashSet<&String> = ids.iter().collect();
        tenant.maps.retain(|id, _| listed.contains(id));
        tenant.maps.extend(fetched);
        let out = ids
            .iter()
            .filter_map(|id| Some((id.clone(), tenant.maps.get(id)?.clone())))
            .collect();
        self.shrink(&mut inner, tenant_id);
        Ok(out)
    }

    /// Parsed descriptors of `ids` (those that exist and parse).
    async fn fetch(
        &self,
        store: &Store,
        tenant_id: &str,
        ids: &[String],
    ) -> Result<Vec<(String, Arc<GlobalDescriptor>)>, StoreError> {
        let raw: Vec<(String, String)> = if ids.len() < FETCH_ONE_BY_ONE {
            let mut v = Vec::with_capacity(ids.len());
            for id in ids {
                if let Some(d) = store.map_descriptor(tenant_id, id).await? {
                    v.push((id.clone(), d));
                }
            }
            v
        } else {
            let wanted: HashSet<&String> = ids.iter().collect();
            store
                .map_descriptors(tenant_id)
                .await?
                .into_iter()
                .filter(|(id, _)| wanted.contains(id))
                .collect()
        };
        Ok(raw
            .into_iter()
            .filter_map(|(id, d)| Some((id, Arc::new(serde_json::from_str(&d).ok()?))))
            .collect())
    }

    /// Drops the tenants read longest ago until at most `capacity` maps are held; `current`
    /// goes last (and goes too when it alone is larger than the cache).
    fn shrink(&self, inner: &mut Inner, current: &str) {
        while inner.held() > self.capacity {
            let oldest = inner
                .tenants
                .iter()
                .filter(|(t, _)| t.as_str() != current)
                .min_by_key(|(_, e)| e.last_read)
                .map(|(t, _)| t.clone())
                .unwrap_or_else(|| current.to_string());
            inner.tenants.remove(&oldest);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::tests::stored_map_described;
    use model::PointCloud;
    use nalgebra::Point3;

    fn cloud(seed: usize) -> PointCloud {
        let p: Vec<_> = (0..200)
            .map(|i| {
                let t = (i * (seed + 3)) as f64 * 0.37;
                Point3::new(t.sin() * 2.0, t.cos(), (t * 0.5).sin() * seed as f64)
            })
            .collect();
        PointCloud::without_viewpoints(p).unwrap()
    }

    async fn store_map(s: &Store, tenant: &str, seed: usize, descriptor: &str) -> String {
        stored_map_described(s, tenant, "m", &cloud(seed), descriptor)
            .await
            .id
    }

    /// A descriptor as stored, and as it reads back.
    fn json(seed: usize) -> (GlobalDescriptor, String) {
        parsed(GlobalDescriptor::compute(&cloud(seed)))
    }

    fn parsed(d: GlobalDescriptor) -> (GlobalDescriptor, String) {
        let j = serde_json::to_string(&d).unwrap();
        (serde_json::from_str(&j).unwrap(), j)
    }

    /// Reads see maps stored and deleted behind the cache's back (another replica), leave out
    /// descriptors that do not parse, and keep at most the capacity over all tenants.
    #[tokio::test]
    async fn reads_follow_the_store_and_the_capacity_holds() {
        let s = Store::open("sqlite::memory:").await.unwrap();
        let a = s.create_tenant("a").await.unwrap().id;
        let b = s.create_tenant("b").await.unwrap().id;
        let cache = Descriptors::new(3);
        let (d1, j1) = json(1);
        let (d2, j2) = json(2);
        let m1 = store_map(&s, &a, 1, &j1).await;
        let got = cache.of_tenant(&s, &a).await.unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(*got[0].1, d1);
        // m2 is stored as before place words existed: no words, no vocabulary.
        let mut old = d2.clone();
        old.words = Default::default();
        old.vocabulary = None;
        let (old2, old_j2) = parsed(old);
        let m2 = store_map(&s, &a, 2, &old_j2).await;
        let _bad = store_map(&s, &a, 3, "not json").await;
        let got = cache.of_tenant(&s, &a).await.unwrap();
        let ids: Vec<&str> = got.iter().map(|(id, _)| id.as_str()).collect();
        assert_eq!(ids, [m1.as_str(), m2.as_str()]);
        assert_eq!(*got[1].1, old2);
        assert_eq!(cache.len(), 2);
        // A descriptor rewritten behind the cache (`admin redescribe`) is read again.
        assert!(s.set_descriptor(&a, &m2, &j2).await.unwrap());
        let got = cache.of_tenant(&s, &a).await.unwrap();
        assert_eq!(*got[1].1, d2);
        assert!(s.delete_map(&a, &m1).await.unwrap());
        let got = cache.of_tenant(&s, &a).await.unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].0, m2);
        assert_eq!(cache.len(), 1);
        // Tenant b's three maps fill the cache: a, read longest ago, is dropped.
        for seed in 4..7 {
            store_map(&s, &b, seed, &json(seed).1).await;
        }
        assert_eq!(cache.of_tenant(&s, &b).await.unwrap().len(), 3);
        assert_eq!(cache.len(), 3);
        assert_eq!(cache.of_tenant(&s, &a).await.unwrap().len(), 1);
        assert!(cache.len() <= 3);
        // A cache of none still reads everything.
        let none = Descriptors::new(0);
        assert_eq!(none.of_tenant(&s, &b).await.unwrap().len(), 3);
        assert!(none.is_empty());
    }
}
