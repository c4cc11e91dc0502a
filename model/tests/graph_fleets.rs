//! The merged-map graph on generated fleets of registrations: several places of several maps
//! each, in random Sim(3) frames, joined by right registrations with noise (accepted and
//! tentative) and by the wrong ones a real fleet makes — wrong tentative registrations of one
//! place's maps onto another place's map (mutually inconsistent), a fooling pair of wrong
//! tentative registrations that agree with each other, and a map of one place registered onto
//! two maps of another by accepted registrations that contradict each other.
//!
//! The graph must give one component per place, place every map at its true pose relative to
//! the others of its place (within the noise), and join no two places. Each seed is a
//! different fleet.

use model::merge::graph::{build, residual, EdgeIn, EdgeKind, EdgeStatus, GraphOptions, NodeIn};
use model::Sim3;
use nalgebra::{Point3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const PLACES: usize = 4;
const MAPS_PER_PLACE: usize = 5;

/// A generated fleet: the maps (place-major: map `i` is of place `i / MAPS_PER_PLACE`), their
/// true `world_from_map` poses (one world frame per place) and the registrations.
struct Fleet {
    nodes: Vec<NodeIn>,
    world_from_map: Vec<Sim3>,
    edges: Vec<EdgeIn>,
}

fn place(map: usize) -> usize {
    map / MAPS_PER_PLACE
}

fn name(map: usize) -> String {
    format!("p{}m{}", place(map), map % MAPS_PER_PLACE)
}

fn random_rotation(rng: &mut ChaCha8Rng) -> Rotation3<f64> {
    let axis = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    );
    let axis = nalgebra::Unit::new_normalize(axis + Vector3::new(1e-3, 0.0, 0.0));
    Rotation3::from_axis_angle(&axis, rng.random_range(-3.1..3.1))
}

fn random_pose(rng: &mut ChaCha8Rng) -> Sim3 {
    Sim3::new(
        rng.random_range(0.5..2.0),
        random_rotation(rng),
        Vector3::new(
            rng.random_range(-10.0..10.0),
            rng.random_range(-10.0..10.0),
            rng.random_range(-10.0..10.0),
        ),
    )
}

/// A small error, as a right registration has: 0.3° of rotation, 0.5 % of scale and 0.5 % of
/// the map's radius of translation at most.
fn noise(rng: &mut ChaCha8Rng, radius: f64) -> Sim3 {
    let axis = nalgebra::Unit::new_normalize(Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        1.0,
    ));
    Sim3::new(
        1.0 + rng.random_range(-0.005..0.005),
        Rotation3::from_axis_angle(&axis, rng.random_range(-0.3f64..0.3).to_radians()),
        Vector3::new(
            rng.random_range(-0.005..0.005) * radius,
            rng.random_range(-0.005..0.005) * radius,
            rng.random_range(-0.005..0.005) * radius,
        ),
    )
}

impl Fleet {
    fn generate(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = PLACES * MAPS_PER_PLACE;
        let nodes: Vec<NodeIn> = (0..n)
            .map(|i| NodeIn {
                map_id: name(i),
                name: name(i),
                seq: i as i64,
                centroid: Point3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                ),
                radius: rng.random_range(1.0..1.5),
            })
            .collect();
        // Each map in a frame of its own, its points about its place's centre (within half a
        // unit), as overlapping maps are.
        let centres: Vec<Vector3<f64>> = (0..PLACES)
            .map(|_| random_pose(&mut rng).translation)
            .collect();
        let world_from_map: Vec<Sim3> = (0..n)
            .map(|i| {
                let frame = random_pose(&mut rng);
                let at = centres[place(i)]
                    + Vector3::new(
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                    );
                let moved = frame.apply(&nodes[i].centroid).coords;
                Sim3::new(frame.scale, frame.rotation, frame.translation + at - moved)
            })
            .collect();
        let mut fleet = Self {
            nodes,
            world_from_map,
            edges: Vec::new(),
        };
        for p in 0..PLACES {
            fleet.right_registrations(&mut rng, p);
        }
        fleet.wrong_registrations(&mut rng);
        fleet
    }

    /// `target_from_source` of the truth, with a right registration's noise about the source
    /// map's centroid (as registration errors are: small at the overlap).
    fn right(&self, rng: &mut ChaCha8Rng, s: usize, t: usize) -> Sim3 {
        let truth = self.world_from_map[t].inverse() * self.world_from_map[s];
        let at = truth.apply(&self.nodes[s].centroid).coords;
        let shift = |v: Vector3<f64>| Sim3::new(1.0, Rotation3::identity(), v);
        let size = self.nodes[s].radius * truth.scale;
        shift(at) * noise(rng, size) * shift(-at) * truth
    }

    fn push(&mut self, s: usize, t: usize, target_from_source: Sim3, weight: f64, kind: EdgeKind) {
        let id = format!("r{}_{}_{}", self.edges.len(), name(s), name(t));
        self.edges.push(EdgeIn {
            registration_id: id,
            source: name(s),
            target: name(t),
            target_from_source,
            weight,
            kind,
        });
    }

    /// One place's right registrations: maps 0–3 accepted along a chain with the triangle
    /// 0–1–2 closed; map 4 only tentatively, onto maps 0, 1 and 2 (each such edge has two
    /// consistent triangles through the other two, independent support to join).
    fn right_registrations(&mut self, rng: &mut ChaCha8Rng, p: usize) {
        let m = |k: usize| m_of(p, k);
        for (s, t) in [(1, 0), (2, 1), (2, 0), (3, 2)] {
            let x = self.right(rng, m(s), m(t));
            let w = rng.random_range(0.95..0.99);
            self.push(m(s), m(t), x, w, EdgeKind::Registration);
        }
        for t in 0..3 {
            let x = self.right(rng, m(4), m(t));
            let w = rng.random_range(0.5..0.7);
            self.push(m(4), m(t), x, w, EdgeKind::Tentative);
        }
    }

    /// The wrong registrations between places, each place onto the next:
    /// - maps 0, 1 and 2 of place `p` onto map 0 of place `p + 1`, tentative, each at its own
    ///   random pose, the first stronger (0.7) than the other two (0.5): each has two
    ///   triangles through the other two maps, all inconsistent;
    /// - maps 3 and 2 of place `p` onto map 3 of place `p + 1`, tentative (0.5), as if place
    ///   `p` stood at one wrong pose in the other's world: a fooling triangle with the right
    ///   registration 3 → 2, consistent, but with one tentative side (not independent support);
    /// - map 3 of the last place onto maps 3 and 2 of place 0, accepted and equally strong, at
    ///   two different wrong poses (contradicting).
    fn wrong_registrations(&mut self, rng: &mut ChaCha8Rng) {
        for p in 0..PLACES {
            let q = (p + 1) % PLACES;
            for (k, w) in [(0, 0.7), (1, 0.5), (2, 0.5)] {
                let x = random_pose(rng);
                self.push(m_of(p, k), m_of(q, 0), x, w, EdgeKind::Tentative);
            }
            let wrong = random_pose(rng);
            for k in [3, 2] {
                let (s, t) = (m_of(p, k), m_of(q, 3));
                let x = (wrong * self.world_from_map[t]).inverse() * self.world_from_map[s];
                self.push(s, t, x, 0.5, EdgeKind::Tentative);
            }
        }
        let d = m_of(PLACES - 1, 3);
        for k in [3, 2] {
            let x = random_pose(rng);
            self.push(d, m_of(0, k), x, 0.97, EdgeKind::Registration);
        }
    }
}

fn m_of(place: usize, k: usize) -> usize {
    place * MAPS_PER_PLACE + k
}

#[test]
fn generated_fleets_with_fooling_and_contradicting_edges_keep_places_apart() {
    for seed in 0..8 {
        let fleet = Fleet::generate(seed);
        let g = build(&fleet.nodes, &fleet.edges, &[], &GraphOptions::default());
        let component = |i: usize| {
            g.node(&name(i))
                .map(|n| n.component_id.clone())
                .expect("every map is a node")
        };
        let n = fleet.nodes.len();
        for i in 0..n {
            for j in 0..n {
                assert_eq!(
                    component(i) == component(j),
                    place(i) == place(j),
                    "seed {seed}: {} and {} (places {} and {})",
                    name(i),
                    name(j),
                    place(i),
                    place(j)
                );
            }
        }
        // component_from_map agrees with the truth up to the component's own frame.
        for i in 0..n {
            for j in (0..n).filter(|&j| j != i && place(j) == place(i)) {
                let pose = |k: usize| {
                    g.node(&name(k))
                        .map(|n| n.component_from_map)
                        .expect("node")
                };
                let truth = fleet.world_from_map[j].inverse() * fleet.world_from_map[i];
                let r = residual(
                    &(pose(j) * truth),
                    &pose(i),
                    &fleet.nodes[i].centroid,
                    fleet.nodes[i].radius,
                );
                assert!(
                    r.rotation_deg < 1.5 && r.translation < 0.05 && r.log_scale.abs() < 0.02,
                    "seed {seed}: {} relative to {}: {r:?}",
                    name(i),
                    name(j)
                );
            }
        }
        // The contradicting pair is refused, not averaged into a join.
        let contradicted = g
            .edges
            .iter()
            .filter(|e| e.status == EdgeStatus::Contradicted)
            .count();
        assert!(contradicted >= 1, "seed {seed}: {:#?}", g.edges);
    }
}

/// The generator's right registrations alone give one right component per place, so the
/// test above fails only through the wrong edges, not through a fleet it cannot merge.
#[test]
fn the_right_registrations_alone_merge_every_place() {
    let fleet = Fleet::generate(3);
    let right: Vec<EdgeIn> = fleet
        .edges
        .iter()
        .filter(|e| {
            let p = |id: &str| id[1..2].to_string();
            p(&e.source) == p(&e.target)
        })
        .cloned()
        .collect();
    let g = build(&fleet.nodes, &right, &[], &GraphOptions::default());
    let mut components: Vec<String> = g.nodes.iter().map(|n| n.component_id.clone()).collect();
    components.sort();
    components.dedup();
    assert_eq!(components.len(), PLACES);
}

/// Several generated fleets in one tenant (map ids prefixed `f<k>-`, sequence numbers
/// interleaved), maps without edges, evidence within and across fleets, and an unusable edge.
fn tenant(fleets: u64) -> (Vec<NodeIn>, Vec<EdgeIn>, Vec<EdgeIn>) {
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let (mut nodes, mut edges) = (Vec::new(), Vec::new());
    let prefixed = |k: u64, id: &str| format!("f{k}-{id}");
    for k in 0..fleets {
        let fleet = Fleet::generate(k);
        for (i, mut n) in fleet.nodes.into_iter().enumerate() {
            n.map_id = prefixed(k, &n.map_id);
            n.seq = (i as i64) * fleets as i64 + k as i64;
            nodes.push(n);
        }
        for mut e in fleet.edges {
            e.registration_id = prefixed(k, &e.registration_id);
            e.source = prefixed(k, &e.source);
            e.target = prefixed(k, &e.target);
            edges.push(e);
        }
    }
    for i in 0..5 {
        let seq = 1_000 + i;
        nodes.push(NodeIn {
            map_id: format!("alone{i}"),
            name: format!("alone{i}"),
            seq,
            centroid: Point3::origin(),
            radius: 1.0,
        });
    }
    let mut evidence = Vec::new();
    for e in 0..40 {
        let pick = |rng: &mut ChaCha8Rng| nodes[rng.random_range(0..nodes.len())].map_id.clone();
        let (source, target) = (pick(&mut rng), pick(&mut rng));
        evidence.push(EdgeIn {
            registration_id: format!("ev{e}"),
            source,
            target,
            target_from_source: random_pose(&mut rng),
            weight: rng.random_range(0.1..0.9),
            kind: EdgeKind::Registration,
        });
    }
    edges.push(EdgeIn {
        registration_id: "dangling".into(),
        source: "f0-p0m0".into(),
        target: "deleted".into(),
        target_from_source: Sim3::identity(),
        weight: 0.9,
        kind: EdgeKind::Registration,
    });
    (nodes, edges, evidence)
}

/// The incremental build gives exactly the whole build's graph while registrations arrive
/// one at a time in random order, and rebuilds only the region an arrival touches.
#[test]
fn the_incremental_graph_equals_the_whole_build_and_rebuilds_only_what_changed() {
    use model::merge::graph::incremental::GraphCache;
    let cfg = GraphOptions::default();
    let (nodes, all_edges, evidence) = tenant(3);
    let mut order: Vec<usize> = (0..all_edges.len()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for i in (1..order.len()).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let mut cache = GraphCache::default();
    let mut arrived: Vec<usize> = Vec::new();
    let mut reused_somewhere = false;
    for &e in &order {
        arrived.push(e);
        arrived.sort_unstable();
        let edges: Vec<EdgeIn> = arrived.iter().map(|&i| all_edges[i].clone()).collect();
        let whole = build(&nodes, &edges, &evidence, &cfg);
        let (incremental, stats) = cache.build(&nodes, &edges, &evidence, &cfg);
        assert_eq!(incremental, whole, "after {} edges", edges.len());
        // One new edge touches one region (two merged into one count as one): every other
        // region is reused.
        assert!(stats.built <= 1, "{stats:?} after {} edges", edges.len());
        // A region is at most one fleet: its maps and edges, never the tenant's.
        assert!(stats.built_maps <= PLACES * MAPS_PER_PLACE, "{stats:?}");
        assert_eq!(stats.built == 0, stats.built_maps == 0, "{stats:?}");
        reused_somewhere |= stats.regions > stats.built;
    }
    assert!(reused_somewhere);
    // Every edge in: the three fleets are three regions (their wrong edges join their places);
    // the five maps without edges are none.
    let (_, stats) = GraphCache::default().build(&nodes, &all_edges, &evidence, &cfg);
    assert_eq!(stats.regions, 3, "{stats:?}");
    assert_eq!(stats.built_maps, nodes.len() - 5, "{stats:?}");
    assert_eq!(stats.built_edges, all_edges.len() - 1, "{stats:?}");
    // Nothing changed: nothing built. A rename: nothing built, the new name shown.
    let (again, stats) = cache.build(&nodes, &all_edges, &evidence, &cfg);
    assert_eq!(stats.built, 0, "{stats:?}");
    assert_eq!(again, build(&nodes, &all_edges, &evidence, &cfg));
    let mut renamed = nodes.clone();
    renamed[0].name = "a new name".into();
    let (g, stats) = cache.build(&renamed, &all_edges, &evidence, &cfg);
    assert_eq!(stats.built, 0);
    assert_eq!(g.nodes[0].name, "a new name");
    // A deleted map: its region is rebuilt, and the graph is the whole build's.
    let fewer: Vec<NodeIn> = nodes[1..].to_vec();
    let (g, stats) = cache.build(&fewer, &all_edges, &evidence, &cfg);
    assert_eq!(stats.built, 1, "{stats:?}");
    assert_eq!(stats.built_maps, PLACES * MAPS_PER_PLACE - 1, "{stats:?}");
    let touching = |e: &EdgeIn| e.source == nodes[0].map_id || e.target == nodes[0].map_id;
    let fleet0 = all_edges
        .iter()
        .filter(|e| e.source.starts_with("f0-") && e.target.starts_with("f0-") && !touching(e))
        .count();
    assert_eq!(stats.built_edges, fleet0, "{stats:?}");
    assert_eq!(g, build(&fewer, &all_edges, &evidence, &cfg));
    // Other options: everything rebuilt.
    let other = GraphOptions {
        max_cycle_rotation_deg: cfg.max_cycle_rotation_deg * 2.0,
        ..cfg.clone()
    };
    let (g, stats) = cache.build(&fewer, &all_edges, &evidence, &other);
    assert_eq!(stats.built, stats.regions);
    assert_eq!(g, build(&fewer, &all_edges, &evidence, &other));
}
