//! The tenants' merged-map graphs in memory: the registrations a graph is built from, fetched
//! once per row, and the graph rebuilt only in the regions whose maps or registrations changed
//! ([`model::merge::graph::incremental`]).
//!
//! A registration row never changes once stored; it goes only with a deleted map. So each
//! build lists the ids of the tenant's graph rows (one narrow read, no row decoded), fetches
//! only the rows it has not seen, and forgets those no longer listed: the store stays the one
//! truth, shared by every replica, and rows written by another replica are seen by the next
//! build. A build of a tenant with `N` maps, `R` graph rows and `k` new rows costs the id
//! listing (`O(R)`), `k` row fetches, the assembly of the graph's input (`O(N + R)`) and
//! [`GraphCache::build`]: the partition into regions (`O(N + R)`) and the build of the changed
//! regions only. The first build of a tenant reads every row at once.
//!
//! At most `merge.graph_cache` rows are kept over all tenants: the tenant built longest ago is
//! dropped first, and a tenant larger than the whole cache is read whole on every build, as
//! with a cache of 0.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::{Arc, Mutex};

use model::merge::graph::incremental::{BuildStats, GraphCache};
use model::merge::graph::{EdgeIn, EdgeKind, GraphOptions, MapGraph, NodeIn};
use model::merge::policy;

use crate::domain::Origin;
use crate::error::ApiError;
use crate::store::{RegistrationRow, Store};

/// More new rows than this are read with one read of all the tenant's graph rows.
const FETCH_BY_ID_UP_TO: usize = 2_000;

/// Rows of one tenant in store order (`created_at`, then id), as the graph takes its edges.
type Ordered<T> = BTreeMap<(i64, String), T>;

/// The graph's input rows and region cache by tenant (see the module docs).
#[derive(Debug)]
pub struct Graphs {
    capacity: usize,
    inner: Mutex<Inner>,
}

#[derive(Debug, Default)]
struct Inner {
    tenants: HashMap<String, Held>,
    /// Build counter, for dropping the tenant built longest ago.
    clock: u64,
}

#[derive(Debug)]
struct Held {
    /// One build at a time per tenant: the cached rows are read and updated under it.
    state: Arc<tokio::sync::Mutex<TenantRows>>,
    rows: usize,
    last_built: u64,
}

/// One tenant's cached rows and regions.
#[derive(Debug, Default)]
struct TenantRows {
    /// Accepted and tentative registrations (the graph's edges), whole: the graph message
    /// shows their quality.
    edges: Ordered<Arc<RegistrationRow>>,
    /// Rejected registrations with a transform (evidence against joins), as graph input only.
    evidence: Ordered<EdgeIn>,
    /// Where each cached row is, by id.
    keys: HashMap<String, (i64, bool)>,
    regions: GraphCache,
}

/// One build's graph, its edge rows (store order) and what the build did.
#[derive(Debug)]
pub struct Built {
    pub graph: MapGraph,
    pub rows: Vec<Arc<RegistrationRow>>,
    pub stats: BuildStats,
    /// Rows fetched by this build (all of them on a tenant's first build).
    pub fetched: usize,
}

impl Graphs {
    /// A cache of at most `capacity` registration rows (0: none, every build reads every row).
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            inner: Mutex::new(Inner::default()),
        }
    }

    /// Rows cached now (all tenants).
    pub fn len(&self) -> usize {
        self.lock().tenants.values().map(|h| h.rows).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves at worst a tenant with fewer rows counted.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The tenant's graph over `nodes` (its maps) and its graph rows as the store holds them
    /// now, equal to [`model::merge::graph::build`] over all of them.
    pub async fn build(
        &self,
        store: &Store,
        tenant_id: &str,
        nodes: Vec<NodeIn>,
        cfg: &GraphOptions,
    ) -> Result<Built, ApiError> {
        let state = {
            let mut inner = self.lock();
            inner.clock += 1;
            let clock = inner.clock;
            let held = inner
                .tenants
                .entry(tenant_id.to_string())
                .or_insert_with(|| Held {
                    state: Arc::default(),
                    rows: 0,
                    last_built: clock,
                });
            held.last_built = clock;
            held.state.clone()
        };
        let mut rows = state.lock().await;
        let fetched = rows.refresh(store, tenant_id).await?;
        let edge_rows: Vec<Arc<RegistrationRow>> = rows.edges.values().cloned().collect();
        let edges: Vec<EdgeIn> = edge_rows.iter().filter_map(|r| edge_in(r)).collect();
        let evidence: Vec<EdgeIn> = rows.evidence.values().cloned().collect();
        let mut regions = std::mem::take(&mut rows.regions);
        let cfg = cfg.clone();
        let (regions, graph, stats) = tokio::task::spawn_blocking(move || {
            let (graph, stats) = regions.build(&nodes, &edges, &evidence, &cfg);
            (regions, graph, stats)
        })
        .await
        .map_err(|e| ApiError::Internal(format!("graph build crashed: {e}")))?;
        rows.regions = regions;
        let count = rows.keys.len();
        if count > self.capacity {
            *rows = TenantRows::default();
        }
        drop(rows);
        self.account(tenant_id, &state, count);
        Ok(Built {
            graph,
            rows: edge_rows,
            stats,
            fetched,
        })
    }

    /// Records the tenant's row count and drops the tenants built longest ago until at most
    /// `capacity` rows are held (the current one last).
    fn account(&self, tenant_id: &str, state: &Arc<tokio::sync::Mutex<TenantRows>>, count: usize) {
        let mut inner = self.lock();
        if let Some(h) = inner.tenants.get_mut(tenant_id) {
            if Arc::ptr_eq(&h.state, state) {
                h.rows = if count > self.capacity { 0 } else { count };
            }
        }
        while inner.tenants.values().map(|h| h.rows).sum::<usize>() > self.capacity {
            let oldest = inner
                .tenants
                .iter()
                .filter(|(t, _)| t.as_str() != tenant_id)
                .min_by_key(|(_, h)| h.last_built)
                .map(|(t, _)| t.clone())
                .unwrap_or_else(|| tenant_id.to_string());
            inner.tenants.remove(&oldest);
        }
    }
}

impl TenantRows {
    /// Brings the cached rows to the store's: new rows fetched, gone ones forgotten. Returns
    /// how many rows were fetched.
    async fn refresh(
        &mut self,
        store: &Store,
        tenant_id: &str,
    ) -> Result<usize, crate::store::StoreError> {
        if self.keys.is_empty() {
            let all = store.graph_registrations(tenant_id).await?;
            let n = all.len();
            for row in all {
                self.insert(row);
            }
            return Ok(n);
        }
        let listed = store.graph_registration_ids(tenant_id).await?;
        let listed_ids: HashSet<&str> = listed.iter().map(|(id, _)| id.as_str()).collect();
        let gone: Vec<String> = self
            .keys
            .keys()
            .filter(|id| !listed_ids.contains(id.as_str()))
            .cloned()
            .collect();
        for id in gone {
            if let Some((at, edge)) = self.keys.remove(&id) {
                if edge {
                    self.edges.remove(&(at, id));
                } else {
                    self.evidence.remove(&(at, id));
                }
            }
        }
        let new: Vec<String> = listed
            .into_iter()
            .filter(|(id, _)| !self.keys.contains_key(id))
            .map(|(id, _)| id)
            .collect();
        let fetched = if new.len() > FETCH_BY_ID_UP_TO {
            let wanted: HashSet<&String> = new.iter().collect();
            store
                .graph_registrations(tenant_id)
                .await?
                .into_iter()
                .filter(|r| wanted.contains(&r.id))
                .collect()
        } else {
            store.registrations_by_ids(tenant_id, &new).await?
        };
        let n = fetched.len();
        for row in fetched {
            self.insert(row);
        }
        Ok(n)
    }

    fn insert(&mut self, row: RegistrationRow) {
        let key = (row.created_at, row.id.clone());
        let edge = row.quality.accepted || row.quality.tentative;
        self.keys.insert(row.id.clone(), (row.created_at, edge));
        if edge {
            self.edges.insert(key, Arc::new(row));
        } else if let Some(e) = edge_in(&row) {
            self.evidence.insert(key, e);
        }
    }
}

/// A stored registration as the graph's input.
pub fn edge_in(r: &RegistrationRow) -> Option<EdgeIn> {
    Some(EdgeIn {
        registration_id: r.id.clone(),
        source: r.source_map_id.clone()?,
        target: r.target_map_id.clone()?,
        target_from_source: r.target_from_source,
        // Rows stored before the confidence was recorded weigh by their score.
        weight: policy::edge_weight(if r.quality.confidence > 0.0 {
            r.quality.confidence
        } else {
            r.quality.score
        }),
        kind: EdgeKind::of(r.origin == Origin::Closure, r.quality.tentative),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::tests::{stored_map_described, stored_registration};
    use model::merge::graph;
    use model::{PointCloud, Sim3};
    use nalgebra::{Point3, Rotation3, Vector3};

    fn cloud() -> PointCloud {
        let p: Vec<_> = (0..50)
            .map(|i| Point3::new(i as f64, (i % 7) as f64, (i % 3) as f64))
            .collect();
        PointCloud::without_viewpoints(p).unwrap()
    }

    fn nodes(metas: &[crate::store::MapMeta]) -> Vec<NodeIn> {
        metas
            .iter()
            .map(|m| NodeIn {
                map_id: m.id.clone(),
                name: m.name.clone(),
                seq: m.seq,
                centroid: Point3::new(1.0, 2.0, 3.0),
                radius: 2.0,
            })
            .collect()
    }

    /// What the whole build from the store gives today.
    async fn whole(s: &Store, tenant: &str, cfg: &GraphOptions) -> MapGraph {
        let nodes = nodes(&s.list_maps(tenant).await.unwrap());
        let (edges, evidence): (Vec<_>, Vec<_>) = s
            .graph_registrations(tenant)
            .await
            .unwrap()
            .into_iter()
            .partition(|r| r.quality.accepted || r.quality.tentative);
        let edges: Vec<EdgeIn> = edges.iter().filter_map(edge_in).collect();
        let evidence: Vec<EdgeIn> = evidence.iter().filter_map(edge_in).collect();
        graph::build(&nodes, &edges, &evidence, cfg)
    }

    async fn cached(g: &Graphs, s: &Store, tenant: &str, cfg: &GraphOptions) -> Built {
        let nodes = nodes(&s.list_maps(tenant).await.unwrap());
        g.build(s, tenant, nodes, cfg).await.unwrap()
    }

    /// Builds through the cache equal the whole build from the store as rows arrive and maps
    /// go; each fetches only the rows it has not seen and builds only the regions they touch;
    /// a tenant larger than the cache is not kept.
    #[tokio::test]
    async fn cached_graphs_follow_the_store_and_rebuild_only_touched_regions() {
        let s = Store::open("sqlite::memory:").await.unwrap();
        let t = s.create_tenant("acme").await.unwrap().id;
        let mut id = HashMap::new();
        for name in ["a1", "a2", "a3", "b1", "b2", "c"] {
            let m = stored_map_described(&s, &t, name, &cloud(), "{}").await;
            id.insert(name, m.id);
        }
        let pose = |x: f64| Sim3::new(1.2, Rotation3::from_euler_angles(0.1, x, 0.0), Vector3::x());
        let register = |a: &'static str, b: &'static str, x: f64, verdict: (bool, bool, f64)| {
            let (s, t, id) = (&s, &t, &id);
            async move { stored_registration(s, t, (&id[a], &id[b]), pose(x), verdict).await }
        };
        register("a1", "a2", 0.3, (true, false, 0.9)).await;
        register("a2", "a3", 0.5, (true, false, 0.8)).await;
        register("b1", "b2", 0.7, (true, false, 0.9)).await;
        register("a1", "b1", 1.1, (false, false, 0.3)).await;
        let cfg = GraphOptions::default();
        let g = Graphs::new(100);
        let first = cached(&g, &s, &t, &cfg).await;
        assert_eq!(first.graph, whole(&s, &t, &cfg).await);
        assert_eq!(
            (first.fetched, first.stats.regions, first.stats.built),
            (4, 2, 2)
        );
        assert_eq!(first.rows.len(), 3);
        assert_eq!(g.len(), 4);
        assert!(!g.is_empty());
        // A new registration in place b: one row fetched, one region built.
        register("b2", "b1", -0.7, (true, false, 0.9)).await;
        let next = cached(&g, &s, &t, &cfg).await;
        assert_eq!(next.graph, whole(&s, &t, &cfg).await);
        assert_eq!(
            (next.fetched, next.stats.built, next.stats.built_maps),
            (1, 1, 2)
        );
        // Nothing new: nothing fetched or built.
        let same = cached(&g, &s, &t, &cfg).await;
        assert_eq!((same.fetched, same.stats.built), (0, 0));
        assert_eq!(same.graph, next.graph);
        // A deleted map takes its rows: place a is rebuilt without them.
        assert!(s.delete_map(&t, &id["a3"]).await.unwrap());
        let fewer = cached(&g, &s, &t, &cfg).await;
        assert_eq!(fewer.graph, whole(&s, &t, &cfg).await);
        assert_eq!((fewer.fetched, fewer.stats.built), (0, 1));
        assert_eq!(g.len(), 4);
        // A cache smaller than the tenant keeps nothing, and reads every row each time.
        let small = Graphs::new(3);
        for _ in 0..2 {
            let b = cached(&small, &s, &t, &cfg).await;
            assert_eq!(b.graph, whole(&s, &t, &cfg).await);
            assert_eq!(b.fetched, 4);
            assert!(small.is_empty());
        }
    }

    /// A tenant of three maps with three graph rows; returns its id.
    async fn tenant_of_three_rows(s: &Store, name: &str) -> String {
        let t = s.create_tenant(name).await.unwrap().id;
        let mut ids = Vec::new();
        for m in ["m1", "m2", "m3"] {
            ids.push(stored_map_described(s, &t, m, &cloud(), "{}").await.id);
        }
        let pose = Sim3::new(
            1.1,
            Rotation3::from_euler_angles(0.0, 0.4, 0.0),
            Vector3::y(),
        );
        for (a, b) in [(0, 1), (1, 2), (0, 2)] {
            stored_registration(s, &t, (&ids[a], &ids[b]), pose, (true, false, 0.9)).await;
        }
        t
    }

    /// Over capacity, the tenant built longest ago is dropped, not the one built again since:
    /// with room for two tenants of three rows, building a, b, a, c drops b, and a is still
    /// served from the cache. Each round uses a new cache (a new hash order of its tenants).
    #[tokio::test]
    async fn the_tenant_built_longest_ago_is_dropped_first() {
        let s = Store::open("sqlite::memory:").await.unwrap();
        let (a, b, c) = (
            tenant_of_three_rows(&s, "a").await,
            tenant_of_three_rows(&s, "b").await,
            tenant_of_three_rows(&s, "c").await,
        );
        let cfg = GraphOptions::default();
        for _ in 0..10 {
            let g = Graphs::new(7);
            for t in [&a, &b, &a, &c] {
                cached(&g, &s, t, &cfg).await;
            }
            assert_eq!(g.len(), 6);
            assert_eq!(
                cached(&g, &s, &a, &cfg).await.fetched,
                0,
                "a was built last but one"
            );
            assert_eq!(cached(&g, &s, &b, &cfg).await.fetched, 3, "b was dropped");
        }
    }

    /// A tenant with exactly as many rows as the cache holds is kept whole.
    #[tokio::test]
    async fn a_tenant_as_large_as_the_cache_is_kept() {
        let s = Store::open("sqlite::memory:").await.unwrap();
        let t = tenant_of_three_rows(&s, "a").await;
        let cfg = GraphOptions::default();
        let g = Graphs::new(3);
        assert_eq!(cached(&g, &s, &t, &cfg).await.fetched, 3);
        assert_eq!(g.len(), 3);
        let again = cached(&g, &s, &t, &cfg).await;
        assert_eq!((again.fetched, again.stats.built), (0, 0));
        assert_eq!(again.graph, whole(&s, &t, &cfg).await);
    }

    /// A stored row as a graph edge: weighed by its confidence, or by its score where it was
    /// stored before confidences were recorded (confidence 0); a closure row is a closure edge,
    /// an accepted or tentative one a registration edge of that kind.
    #[tokio::test]
    async fn a_row_becomes_an_edge_of_its_kind_and_weight() {
        let s = Store::open("sqlite::memory:").await.unwrap();
        let t = s.create_tenant("acme").await.unwrap().id;
        let a = stored_map_described(&s, &t, "a", &cloud(), "{}").await.id;
        let b = stored_map_described(&s, &t, "b", &cloud(), "{}").await.id;
        let mut row =
            stored_registration(&s, &t, (&a, &b), Sim3::identity(), (true, false, 0.4)).await;
        row.quality.confidence = 0.9;
        let e = edge_in(&row).unwrap();
        assert_eq!((e.weight, e.kind), (0.9, EdgeKind::Registration));
        row.quality.confidence = 0.0;
        assert_eq!(
            edge_in(&row).unwrap().weight,
            0.4,
            "no confidence: the score"
        );
        row.quality.tentative = true;
        assert_eq!(edge_in(&row).unwrap().kind, EdgeKind::Tentative);
        row.origin = Origin::Closure;
        assert_eq!(edge_in(&row).unwrap().kind, EdgeKind::Closure);
    }
}
