//! Incremental graph builds: a tenant's graph rebuilt only where its input changed.
//!
//! [`build`] looks at a registration only through the maps it touches: cycle support comes
//! from triangles of input edges, a join and its conflicts from the registrations between the
//! two components it joins, pose averaging from a component's own edges. So the graph falls
//! apart into *regions*: the maps connected by usable input edges (registrations, tentative
//! ones and loop closures). Evidence registrations do not connect regions: they are read only
//! between two components that an edge joins, and those lie in one region. Building each
//! region alone gives what the whole build gives for it, bit for bit: within a region the
//! maps and edges keep their relative order, so every tie is broken and every sum is taken in
//! the same order.
//!
//! [`GraphCache`] keeps each region's input and output from the last build. The next build
//! partitions its input into regions (union–find), reuses the output of every region whose
//! input is unchanged, and builds only the others. A map without usable edges is a component
//! of its own and needs no build. With `N` maps, `E` input edges and `V` evidence
//! registrations, a build costs `O(N + E + V)` to partition, key and compare, plus [`build`]
//! over the changed regions only; an upload whose registrations touch one region rebuilds that
//! region, not the tenant. Map names are not part of a region's input (a rename rebuilds
//! nothing) and are taken from the current nodes.

use std::collections::hash_map::DefaultHasher;
use std::collections::{BTreeMap, HashMap};
use std::hash::{Hash, Hasher};

use super::{
    build, usable_ends, ComponentOut, EdgeIn, EdgeKind, EdgeOut, EdgeStatus, GraphOptions,
    MapGraph, NodeIn, NodeOut, Residual, UNUSABLE,
};
use crate::Sim3;

/// What one [`GraphCache::build`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BuildStats {
    /// Regions with at least one usable edge.
    pub regions: usize,
    /// Of those, built because their input changed (or was not cached).
    pub built: usize,
    /// Maps in the built regions.
    pub built_maps: usize,
    /// Edges in the built regions.
    pub built_edges: usize,
}

/// The last build's regions, by their input (see the module docs).
#[derive(Debug, Default)]
pub struct GraphCache {
    /// Region outputs by the hash of their input; the input is kept and compared, so a hash
    /// collision can only cost a build, never reuse a wrong output.
    regions: HashMap<u64, Vec<Region>>,
    /// The options the cached regions were built with (other options: nothing is reused).
    options: Option<GraphOptions>,
}

#[derive(Debug)]
struct Region {
    key: RegionKey,
    graph: MapGraph,
}

/// A region's input, as [`build`] reads it (map names left out).
#[derive(Debug, PartialEq, Hash)]
struct RegionKey {
    nodes: Vec<NodeKey>,
    edges: Vec<EdgeKey>,
    evidence: Vec<EdgeKey>,
}

#[derive(Debug, PartialEq, Hash)]
struct NodeKey {
    map_id: String,
    seq: i64,
    /// Bits of the centroid's coordinates and of the radius.
    geometry: [u64; 4],
}

#[derive(Debug, PartialEq, Hash)]
struct EdgeKey {
    registration_id: String,
    source: String,
    target: String,
    /// Bits of the transform (scale, rotation matrix, translation) and of the weight.
    numbers: [u64; 14],
    kind: EdgeKind,
}

impl NodeKey {
    fn of(n: &NodeIn) -> Self {
        let c = n.centroid;
        Self {
            map_id: n.map_id.clone(),
            seq: n.seq,
            geometry: [
                c.x.to_bits(),
                c.y.to_bits(),
                c.z.to_bits(),
                n.radius.to_bits(),
            ],
        }
    }
}

impl EdgeKey {
    fn of(e: &EdgeIn) -> Self {
        let t: &Sim3 = &e.target_from_source;
        let mut numbers = [0u64; 14];
        numbers[0] = t.scale.to_bits();
        for (slot, v) in numbers[1..10].iter_mut().zip(t.rotation.matrix().iter()) {
            *slot = v.to_bits();
        }
        for (slot, v) in numbers[10..13].iter_mut().zip(t.translation.iter()) {
            *slot = v.to_bits();
        }
        numbers[13] = e.weight.to_bits();
        Self {
            registration_id: e.registration_id.clone(),
            source: e.source.clone(),
            target: e.target.clone(),
            numbers,
            kind: e.kind,
        }
    }
}

/// The maps, edges and evidence of one region, as indices into the whole input (ascending).
#[derive(Debug, Default)]
struct Members {
    nodes: Vec<usize>,
    edges: Vec<usize>,
    evidence: Vec<usize>,
}

impl GraphCache {
    /// The graph [`build`] would give for this input, rebuilding only the regions whose input
    /// changed since the last call; the cache then holds this input's regions only.
    pub fn build(
        &mut self,
        nodes: &[NodeIn],
        edges: &[EdgeIn],
        evidence: &[EdgeIn],
        cfg: &GraphOptions,
    ) -> (MapGraph, BuildStats) {
        if self.options.as_ref() != Some(cfg) {
            self.regions.clear();
            self.options = Some(cfg.clone());
        }
        let index: BTreeMap<&str, usize> = nodes
            .iter()
            .enumerate()
            .map(|(i, n)| (n.map_id.as_str(), i))
            .collect();
        let ends = usable_ends(&index, edges);
        let evidence_ends = usable_ends(&index, evidence);
        let regions = partition(nodes.len(), &ends, &evidence_ends);
        let mut old = std::mem::take(&mut self.regions);
        let mut stats = BuildStats::default();
        let mut out = Assembly::new(nodes, edges);
        for members in regions {
            if members.edges.is_empty() {
                for &i in &members.nodes {
                    out.alone(i);
                }
                continue;
            }
            stats.regions += 1;
            let key = RegionKey {
                nodes: members
                    .nodes
                    .iter()
                    .map(|&i| NodeKey::of(&nodes[i]))
                    .collect(),
                edges: members
                    .edges
                    .iter()
                    .map(|&e| EdgeKey::of(&edges[e]))
                    .collect(),
                evidence: members
                    .evidence
                    .iter()
                    .map(|&e| EdgeKey::of(&evidence[e]))
                    .collect(),
            };
            let hash = hash_of(&key);
            let graph = match take_cached(&mut old, hash, &key) {
                Some(graph) => graph,
                None => {
                    stats.built += 1;
                    stats.built_maps += members.nodes.len();
                    stats.built_edges += members.edges.len();
                    let pick = |all: &[EdgeIn], which: &[usize]| -> Vec<EdgeIn> {
                        which.iter().map(|&e| all[e].clone()).collect()
                    };
                    let sub_nodes: Vec<NodeIn> =
                        members.nodes.iter().map(|&i| nodes[i].clone()).collect();
                    build(
                        &sub_nodes,
                        &pick(edges, &members.edges),
                        &pick(evidence, &members.evidence),
                        cfg,
                    )
                }
            };
            out.region(&members, &graph, &index);
            self.regions
                .entry(hash)
                .or_default()
                .push(Region { key, graph });
        }
        (out.finish(&ends), stats)
    }
}

fn hash_of(key: &RegionKey) -> u64 {
    let mut h = DefaultHasher::new();
    key.hash(&mut h);
    h.finish()
}

/// The cached output of a region with exactly this input, taken out of `old`.
fn take_cached(
    old: &mut HashMap<u64, Vec<Region>>,
    hash: u64,
    key: &RegionKey,
) -> Option<MapGraph> {
    let bucket = old.get_mut(&hash)?;
    let at = bucket.iter().position(|r| r.key == *key)?;
    Some(bucket.swap_remove(at).graph)
}

/// The regions of the input: maps joined by usable edges, each with its edges and the
/// evidence between two of its maps; in the order of their first map.
fn partition(
    n: usize,
    ends: &[Option<(usize, usize)>],
    evidence_ends: &[Option<(usize, usize)>],
) -> Vec<Members> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for &(s, t) in ends.iter().flatten() {
        let (a, b) = (root(&mut parent, s), root(&mut parent, t));
        if a != b {
            parent[a.max(b)] = a.min(b);
        }
    }
    let mut slot: Vec<Option<usize>> = vec![None; n];
    let mut regions: Vec<Members> = Vec::new();
    let region_of: Vec<usize> = (0..n)
        .map(|i| {
            let r = root(&mut parent, i);
            let k = *slot[r].get_or_insert_with(|| {
                regions.push(Members::default());
                regions.len() - 1
            });
            regions[k].nodes.push(i);
            k
        })
        .collect();
    for (e, end) in ends.iter().enumerate() {
        if let Some((s, _)) = end {
            regions[region_of[*s]].edges.push(e);
        }
    }
    for (e, end) in evidence_ends.iter().enumerate() {
        if let Some((s, t)) = end {
            if region_of[*s] == region_of[*t] {
                regions[region_of[*s]].evidence.push(e);
            }
        }
    }
    regions
}

/// The whole graph, put together region by region in the input's order.
struct Assembly<'a> {
    nodes: &'a [NodeIn],
    edges: &'a [EdgeIn],
    node_out: Vec<Option<NodeOut>>,
    edge_out: Vec<Option<EdgeOut>>,
    /// Components with their anchor's index, for the whole build's order.
    components: Vec<(usize, ComponentOut)>,
}

impl<'a> Assembly<'a> {
    fn new(nodes: &'a [NodeIn], edges: &'a [EdgeIn]) -> Self {
        Self {
            nodes,
            edges,
            node_out: vec![None; nodes.len()],
            edge_out: vec![None; edges.len()],
            components: Vec::new(),
        }
    }

    /// A map without usable edges: its own component, at identity.
    fn alone(&mut self, i: usize) {
        let id = self.nodes[i].map_id.clone();
        self.node_out[i] = Some(NodeOut {
            map_id: id.clone(),
            name: self.nodes[i].name.clone(),
            component_id: id.clone(),
            component_from_map: Sim3::identity(),
        });
        self.components.push((
            i,
            ComponentOut {
                id: id.clone(),
                anchor_map_id: id.clone(),
                map_ids: vec![id],
                averaged: false,
            },
        ));
    }

    /// A region's output, its local indices mapped back to the input's.
    fn region(&mut self, members: &Members, graph: &MapGraph, index: &BTreeMap<&str, usize>) {
        for (&i, node) in members.nodes.iter().zip(&graph.nodes) {
            let mut node = node.clone();
            node.name.clone_from(&self.nodes[i].name);
            self.node_out[i] = Some(node);
        }
        for (&e, edge) in members.edges.iter().zip(&graph.edges) {
            self.edge_out[e] = Some(edge.clone());
        }
        for c in &graph.components {
            let anchor = index.get(c.anchor_map_id.as_str()).copied().unwrap_or(0);
            self.components.push((anchor, c.clone()));
        }
    }

    /// The graph; edges no region took are the unusable ones, rejected as [`build`] does.
    fn finish(self, ends: &[Option<(usize, usize)>]) -> MapGraph {
        let Assembly {
            nodes,
            edges,
            node_out,
            edge_out,
            mut components,
        } = self;
        components.sort_by_key(|(a, _)| (nodes[*a].seq, *a));
        let edges = edge_out
            .into_iter()
            .zip(edges)
            .zip(ends)
            .map(|((out, edge), end)| {
                debug_assert_eq!(out.is_some(), end.is_some());
                out.unwrap_or_else(|| EdgeOut {
                    edge: edge.clone(),
                    status: EdgeStatus::Rejected,
                    residual: Residual::default(),
                    support: 0,
                    reason: UNUSABLE.to_string(),
                })
            })
            .collect();
        MapGraph {
            nodes: node_out.into_iter().flatten().collect(),
            edges,
            components: components.into_iter().map(|(_, c)| c).collect(),
        }
    }
}
