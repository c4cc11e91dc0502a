//! Merging a fleet in-process: maps arrive one by one, as uploads to one tenant do, and go
//! through the server's merge policy — candidates by [`policy::candidates`], registration by
//! the [`Registrar`] (the new map is the source, the stored map the target), the gate by
//! [`policy::judge`], and the graph by [`graph::build`] over the accepted and tentative edges,
//! with the rejected registrations as evidence. No server, store or queue: what it measures is
//! the merge decisions.

use std::collections::BTreeMap;
use std::time::Instant;

use rayon::prelude::*;

use crate::geometry::cloud::PointCloud;
use crate::geometry::transform::Sim3;
use crate::merge::closure;
use crate::merge::component;
use crate::merge::confidence::ConfidenceModel;
use crate::merge::descriptor::GlobalDescriptor;
use crate::merge::evidence::Evidence;
use crate::merge::gate::{GateOptions, PairHints};
use crate::merge::graph::{self, EdgeIn, EdgeKind, GraphOptions, MapGraph, NodeIn};
use crate::merge::policy::{self, CandidateOptions, PairRegistration};
use crate::registration::gravity::{DeviceFrame, PairPrior};
use crate::registration::pipeline::{RegisterOptions, Registrar};
use crate::registration::prepare::{prepare, NormalisedPair, Prepared};

/// The policy's settings (the server's `registration`, `merge` and `graph` sections).
#[derive(Debug, Clone, Default)]
pub struct MergeSettings {
    /// Mode, method and pipeline options of every registration.
    pub register: RegisterOptions,
    pub candidates: CandidateOptions,
    pub gate: GateOptions,
    pub graph: GraphOptions,
    /// The device frames of the maps that have one, by map id: a pair whose maps both have
    /// one is registered gravity-aligned, as the server does.
    pub frames: BTreeMap<String, DeviceFrame>,
}

/// One registration the simulation ran.
#[derive(Debug, Clone)]
pub struct SimEdge {
    /// The new map (source) and the stored map it was registered onto (target).
    pub source: String,
    pub target: String,
    /// `None` when no transform was found.
    pub target_from_source: Option<Sim3>,
    /// What the transform does to the two maps ([`Evidence::measure`]; [`Evidence::none`]
    /// without a transform).
    pub evidence: Evidence,
    /// [`crate::merge::gate::estimate_overlap`] under the transform.
    pub overlap: f64,
    /// Hybrid only: the two matchers' overlap scores (fpfh, network; 0 when one found none).
    pub scores: Option<(f64, f64)>,
    /// Hybrid only, when both matchers found a transform: how far apart their estimates are
    /// (rotation degrees, displacement of the source centroid in target units).
    pub agreement: Option<(f64, f64)>,
    /// Both directions, when both found a transform: how far apart their estimates are
    /// ([`crate::merge::gate::direction_agreement`]; rotation degrees, displacement of the
    /// source centroid in target units).
    pub directions: Option<(f64, f64)>,
    /// Both directions: the other direction's `target_from_source`
    /// ([`Registration::other_direction`]; not an edge of the graph).
    pub other_direction: Option<Sim3>,
    pub accepted: bool,
    /// Failed only the score and confidence, above their cycle floors ([`policy::Verdict::tentative`]).
    pub tentative: bool,
    /// The merge confidence ([`policy::Verdict::confidence`]); the edge's graph weight.
    pub confidence: f64,
    /// Why it was rejected (the gate's rejections, or why no transform was found).
    pub reason: String,
    /// 0 for a pair registration; else the number of maps of the component whose merged map
    /// the source was registered against (`target` is then the anchor member).
    pub via_component: usize,
    /// A loop closure (`close_loops`): ICP from the graph's poses, not a registration.
    pub closure: bool,
}

/// The outcome of a simulated fleet upload.
#[derive(Debug, Clone)]
pub struct Simulation {
    pub graph: MapGraph,
    pub edges: Vec<SimEdge>,
    /// Wall time of the whole run, seconds.
    pub seconds: f64,
}

/// Uploads `maps` (id, cloud) in the given order and merges each as the server would.
/// A map that cannot be prepared stays alone. With `candidates.components` > 0, a new map
/// that its pair registrations leave alone is then registered against the merged maps of up
/// to that many components (`register_with_components`, below).
pub fn simulate(
    maps: &[(String, PointCloud)],
    registrar: &mut Registrar,
    settings: &MergeSettings,
) -> Simulation {
    simulate_after(0, maps, registrar, settings)
}

/// [`simulate`] in a tenant that already holds maps: the first `stored_first` of `maps` are
/// stored without merging (uploads with `auto_merge` off, e.g. maps of other places), then
/// the rest are uploaded and merged one by one against all of them. `seconds` counts from the
/// first merged upload.
pub fn simulate_after(
    stored_first: usize,
    maps: &[(String, PointCloud)],
    registrar: &mut Registrar,
    settings: &MergeSettings,
) -> Simulation {
    let _span = tracing::info_span!("simulate_fleet", maps = maps.len(), stored_first).entered();
    let auto = MergeSettings {
        register: policy::auto_register_options(&settings.register, &settings.candidates),
        ..settings.clone()
    };
    let settings = &auto;
    let mut stored: Vec<Stored> = maps[..stored_first.min(maps.len())]
        .par_iter()
        .map(|(_, cloud)| Stored {
            descriptor: GlobalDescriptor::compute(cloud),
            prepared: prepare(cloud, &settings.register.prepare).ok(),
        })
        .collect();
    let mut edges = Vec::new();
    // The maps held first were stored before the fleet's first upload: the clock starts now.
    let started = Instant::now();
    for (i, (id, cloud)) in maps.iter().enumerate().skip(stored.len()) {
        // `stored[k]` is `maps[k]`: maps are stored in upload order.
        let descriptor = GlobalDescriptor::compute(cloud);
        let prepared = prepare(cloud, &settings.register.prepare).ok();
        let refs: Vec<&GlobalDescriptor> = stored.iter().map(|s| &s.descriptor).collect();
        let chosen = policy::candidates(&descriptor, &refs, &settings.candidates);
        let first_edge = edges.len();
        if let Some(source) = &prepared {
            for k in chosen {
                let Some(target) = &stored[k].prepared else {
                    continue;
                };
                edges.push(register_one(
                    registrar,
                    settings,
                    (id, source),
                    (&maps[k].0, target),
                ));
            }
        }
        stored.push(Stored {
            descriptor,
            prepared,
        });
        if settings.candidates.components > 0 {
            let graph = graph_of(maps, &stored, &edges, settings);
            let found = register_with_components(
                maps,
                &stored,
                i,
                &edges[first_edge..],
                &graph,
                registrar,
                settings,
            );
            edges.extend(found);
        }
        if settings.candidates.closures > 0 {
            let graph = graph_of(maps, &stored, &edges, settings);
            let closed = close_loops(maps, &stored, i, &edges, &graph, settings);
            edges.extend(closed);
        }
    }
    let graph = graph_of(maps, &stored, &edges, settings);
    Simulation {
        graph,
        edges,
        seconds: started.elapsed().as_secs_f64(),
    }
}

/// The graph [`simulate`] ends with for `maps` (in upload order) and the registrations it ran
/// (`edges`, e.g. recorded by an earlier run): what the graph rules make of the same
/// registrations, without registering anything again, and the edges it was built from.
/// Recorded loop closures are dropped; with `candidates.closures` > 0 they are run again after
/// each upload (they need only ICP, not the registrations).
pub fn replay(
    maps: &[(String, PointCloud)],
    edges: &[SimEdge],
    settings: &MergeSettings,
) -> (MapGraph, Vec<SimEdge>) {
    let closing = settings.candidates.closures > 0;
    let stored: Vec<Stored> = maps
        .iter()
        .map(|(_, cloud)| Stored {
            descriptor: GlobalDescriptor::compute(cloud),
            prepared: closing
                .then(|| prepare(cloud, &settings.register.prepare).ok())
                .flatten(),
        })
        .collect();
    if !closing {
        let registrations: Vec<SimEdge> = edges.iter().filter(|e| !e.closure).cloned().collect();
        return (
            graph_of(maps, &stored, &registrations, settings),
            registrations,
        );
    }
    // Loop closures again after each upload (recorded ones are dropped): a registration's
    // source is the map whose upload ran it.
    let mut so_far: Vec<SimEdge> = Vec::new();
    for (i, (id, _)) in maps.iter().enumerate() {
        so_far.extend(
            edges
                .iter()
                .filter(|e| !e.closure && &e.source == id)
                .cloned(),
        );
        let graph = graph_of(maps, &stored, &so_far, settings);
        let closed = close_loops(maps, &stored, i, &so_far, &graph, settings);
        so_far.extend(closed);
    }
    (graph_of(maps, &stored, &so_far, settings), so_far)
}

/// A map the simulation has stored (`stored[k]` is `maps[k]`): its descriptor and prepared
/// cloud.
struct Stored {
    descriptor: GlobalDescriptor,
    prepared: Option<Prepared>,
}

/// The graph [`graph::build`] makes of the stored maps and the registrations so far: accepted
/// and tentative registrations are its edges, the ones the gate rejected (still with a
/// transform) evidence against joins.
fn graph_of(
    maps: &[(String, PointCloud)],
    stored: &[Stored],
    edges: &[SimEdge],
    settings: &MergeSettings,
) -> MapGraph {
    let nodes: Vec<NodeIn> = stored
        .iter()
        .zip(maps)
        .enumerate()
        .map(|(k, (s, (id, _)))| NodeIn {
            map_id: id.clone(),
            name: id.clone(),
            seq: k as i64,
            centroid: s.descriptor.centroid(),
            radius: s.descriptor.radius,
        })
        .collect();
    let edge_in = |(k, e): (usize, &SimEdge)| {
        Some(EdgeIn {
            registration_id: format!("sim_{k}"),
            source: e.source.clone(),
            target: e.target.clone(),
            target_from_source: e.target_from_source?,
            weight: policy::edge_weight(e.confidence),
            kind: EdgeKind::of(e.closure, e.tentative),
        })
    };
    let is_edge = |e: &SimEdge| e.accepted || e.tentative;
    let accepted: Vec<EdgeIn> = edges
        .iter()
        .enumerate()
        .filter(|(_, e)| is_edge(e))
        .filter_map(edge_in)
        .collect();
    let evidence: Vec<EdgeIn> = edges
        .iter()
        .enumerate()
        .filter(|(_, e)| !is_edge(e) && e.evidence.score > 0.0)
        .filter_map(edge_in)
        .collect();
    graph::build(&nodes, &accepted, &evidence, &settings.graph)
}

/// The members of `component` with a prepared cloud: index in `maps`, prepared cloud,
/// `component_from_map`.
fn members_of<'a>(
    maps: &[(String, PointCloud)],
    stored: &'a [Stored],
    graph: &MapGraph,
    component: &graph::ComponentOut,
) -> Vec<(usize, &'a Prepared, Sim3)> {
    component
        .map_ids
        .iter()
        .filter_map(|m| {
            let k = maps[..stored.len()].iter().position(|(id, _)| id == m)?;
            Some((
                k,
                stored[k].prepared.as_ref()?,
                graph.node(m)?.component_from_map,
            ))
        })
        .collect()
}

/// When `graph` leaves the stored map `new` alone, registers it against the merged maps
/// ([`component::merged_cloud`]) of up to `candidates.components` components of two or more
/// maps, those its pair registrations `tried` scored highest on first (then larger ones
/// first), each recorded onto its anchor member ([`component::anchor`]) and gated like a pair
/// registration. Returns the registrations run (none when the map is not alone).
fn register_with_components(
    maps: &[(String, PointCloud)],
    stored: &[Stored],
    new: usize,
    tried: &[SimEdge],
    graph: &MapGraph,
    registrar: &mut Registrar,
    settings: &MergeSettings,
) -> Vec<SimEdge> {
    let id = &maps[new].0;
    let Some(Some(source)) = stored.get(new).map(|s| &s.prepared) else {
        return Vec::new();
    };
    let alone = graph
        .node(id)
        .and_then(|n| graph.component(&n.component_id))
        .is_none_or(|c| c.map_ids.len() < 2);
    if !alone {
        return Vec::new();
    }
    let best_score = |c: &graph::ComponentOut| {
        tried
            .iter()
            .filter(|e| c.map_ids.contains(&e.target))
            .map(|e| e.evidence.score)
            .fold(0.0, f64::max)
    };
    let mut ranked: Vec<(f64, &graph::ComponentOut)> = graph
        .components
        .iter()
        .filter(|c| c.map_ids.len() >= 2)
        .map(|c| (best_score(c), c))
        .collect();
    ranked.sort_by(|a, b| {
        b.0.total_cmp(&a.0)
            .then(b.1.map_ids.len().cmp(&a.1.map_ids.len()))
    });
    ranked.truncate(settings.candidates.components);
    let mut out = Vec::new();
    for (_, c) in ranked {
        let members = members_of(maps, stored, graph, c);
        let clouds: Vec<(&PointCloud, Sim3)> =
            members.iter().map(|(k, _, t)| (&maps[*k].1, *t)).collect();
        let Ok(merged) = component::merged_cloud(&clouds) else {
            continue;
        };
        let Ok(target) = prepare(&merged, &settings.register.prepare) else {
            continue;
        };
        let _span = tracing::info_span!("component_registration", map = %id, maps = members.len())
            .entered();
        let Ok(reg) = registrar.register_prepared(source, &target, &settings.register) else {
            continue;
        };
        let prepared: Vec<(&Prepared, Sim3)> = members.iter().map(|(_, p, t)| (*p, *t)).collect();
        let Some(anchor) = component::anchor(
            source,
            &prepared,
            &reg.target_from_source,
            &settings.register,
        ) else {
            continue;
        };
        let (k, member, component_from_member) = members[anchor.member];
        let onto =
            component::onto_anchor(&reg, &anchor, &component_from_member, member.cloud.len());
        // Judged on the pair (source, member), normalised as a pair registration would be.
        let onto = PairRegistration {
            registration: onto,
            normalised: NormalisedPair::new(source, member, settings.register.mode),
        };
        // Registered without the device frames: judged without their hints.
        let mut edge = judged(
            SimEdge::unregistered(id, &maps[k].0),
            &onto,
            source,
            member,
            settings,
            PairHints::default(),
        );
        edge.via_component = members.len();
        out.push(edge);
    }
    out
}

/// Loop closures in the component of `maps[new]` (after its upload), among its
/// [`closure::nearest_members`], by [`closure::close_loops`]: a pair of members is joined when an accepted or tentative
/// registration in `tried`, or an earlier closure, links it directly (a rejected registration
/// leaves its pair open). Each closure tried is recorded, `closure` set, with the weight of
/// the weakest accepted registration (`gate.min_confidence`) when it is kept.
fn close_loops(
    maps: &[(String, PointCloud)],
    stored: &[Stored],
    new: usize,
    tried: &[SimEdge],
    graph: &MapGraph,
    settings: &MergeSettings,
) -> Vec<SimEdge> {
    let Some(component) = maps
        .get(new)
        .and_then(|(id, _)| graph.node(id))
        .and_then(|n| graph.component(&n.component_id))
    else {
        return Vec::new();
    };
    let joined: std::collections::HashSet<(&str, &str)> = tried
        .iter()
        .filter(|e| e.accepted || e.tentative || e.closure)
        .map(|e| (e.source.as_str(), e.target.as_str()))
        .collect();
    let near = closure::nearest_members(graph, &maps[new].0);
    let members: Vec<closure::Member<'_>> = members_of(maps, stored, graph, component)
        .into_iter()
        .filter(|(k, _, _)| near.contains(&maps[*k].0))
        .map(|(k, prepared, component_from_map)| closure::Member {
            map_id: &maps[k].0,
            seq: k as i64,
            prepared,
            component_from_map,
            centroid: stored[k].descriptor.centroid(),
            radius: stored[k].descriptor.radius,
            device_frame: settings.frames.get(&maps[k].0).copied(),
        })
        .collect();
    closure::close_loops(
        &members,
        &|s, t| joined.contains(&(s, t)),
        settings.candidates.closures,
        &settings.register,
        &settings.gate,
        &settings.graph,
    )
    .into_iter()
    .map(|c| {
        let mut edge = SimEdge::unregistered(&c.source, &c.target);
        edge.closure = true;
        edge.target_from_source = c.target_from_source;
        edge.evidence.fitness = c.fitness;
        // An ICP loop closure measures no stability: none recorded, not "unstable".
        edge.evidence.stability = None;
        edge.overlap = c.overlap;
        edge.accepted = c.accepted;
        edge.confidence = if c.accepted {
            settings.gate.min_confidence
        } else {
            0.0
        };
        edge.reason = c.reason;
        edge
    })
    .collect()
}

/// Registers each listed pair `(source, target)` of `maps` (indices) once, each map prepared
/// once, and gates it as [`simulate`] does; no graph. What it measures is the registrations
/// themselves at known pairs, e.g. every overlapping pair of a fleet. A map that cannot be
/// prepared gives an edge with no transform.
pub fn register_pairs(
    maps: &[(String, PointCloud)],
    pairs: &[(usize, usize)],
    registrar: &mut Registrar,
    settings: &MergeSettings,
) -> Vec<SimEdge> {
    let _span = tracing::info_span!("register_pairs", pairs = pairs.len()).entered();
    let prepared: Vec<Option<Prepared>> = maps
        .iter()
        .map(|(_, c)| prepare(c, &settings.register.prepare).ok())
        .collect();
    pairs
        .iter()
        .filter(|(a, b)| *a < maps.len() && *b < maps.len())
        .map(|&(a, b)| match (&prepared[a], &prepared[b]) {
            (Some(source), Some(target)) => register_one(
                registrar,
                settings,
                (&maps[a].0, source),
                (&maps[b].0, target),
            ),
            _ => {
                let mut edge = SimEdge::unregistered(&maps[a].0, &maps[b].0);
                edge.reason = "cannot prepare a map of the pair".to_string();
                edge
            }
        })
        .collect()
}

impl SimEdge {
    /// A registration of `source_id` onto `target_id` that found no transform (yet).
    pub fn unregistered(source_id: &str, target_id: &str) -> Self {
        Self {
            source: source_id.to_string(),
            target: target_id.to_string(),
            target_from_source: None,
            evidence: Evidence::none(),
            overlap: 0.0,
            scores: None,
            agreement: None,
            directions: None,
            other_direction: None,
            accepted: false,
            tentative: false,
            confidence: 0.0,
            reason: String::new(),
            via_component: 0,
            closure: false,
        }
    }
}

fn register_one(
    registrar: &mut Registrar,
    settings: &MergeSettings,
    (source_id, source): (&str, &Prepared),
    (target_id, target): (&str, &Prepared),
) -> SimEdge {
    let mut edge = SimEdge::unregistered(source_id, target_id);
    let prior = PairPrior::of(
        settings.frames.get(source_id),
        settings.frames.get(target_id),
    );
    match policy::register_pair(
        registrar,
        source,
        target,
        &settings.register,
        settings.candidates.both_directions,
        prior.as_ref(),
    ) {
        Ok(pair) => {
            let hints = PairHints::of(prior.as_ref());
            edge = judged(edge, &pair, source, target, settings, hints)
        }
        Err(e) => edge.reason = format!("registration failed: {e}"),
    }
    edge
}

/// `edge` filled from the registration `pair` of `source` onto `target` and the gate's verdict.
fn judged(
    mut edge: SimEdge,
    pair: &PairRegistration,
    source: &Prepared,
    target: &Prepared,
    settings: &MergeSettings,
    hints: PairHints,
) -> SimEdge {
    let reg = &pair.registration;
    let verdict = policy::judge(reg, source, target, &pair.normalised, &settings.gate, hints);
    edge.target_from_source = Some(reg.target_from_source);
    edge.evidence = verdict.evidence;
    edge.overlap = verdict.overlap;
    if let [a, b] = &reg.candidates[..] {
        edge.scores = Some((a.score, b.score));
    }
    edge.agreement = verdict.agreement.map(|a| (a.rotation_deg, a.translation));
    edge.directions = crate::merge::gate::direction_agreement(reg, source, target)
        .map(|a| (a.rotation_deg, a.translation));
    edge.other_direction = reg.other_direction;
    edge.accepted = verdict.accepted();
    edge.tentative = verdict.tentative;
    edge.confidence = verdict.confidence;
    edge.reason = verdict.reason();
    edge
}

/// Judges recorded registrations again with `gate` and the confidence `model` (from their
/// recorded evidence, without registering anything), so that gate settings or a new
/// confidence model can be compared on the same registrations ([`replay`]); a pair whose maps
/// both have a device frame in `frames` is judged with its hints, as it was registered.
pub fn rejudge(
    edges: &[SimEdge],
    gate: &GateOptions,
    model: &ConfidenceModel,
    frames: &BTreeMap<String, DeviceFrame>,
) -> Vec<SimEdge> {
    edges
        .iter()
        .map(|e| {
            let mut e = e.clone();
            if e.closure {
                // Not a registration: its acceptance is ICP's, not the gate's.
                return e;
            }
            if let Some(t) = e.target_from_source {
                let agreement =
                    e.agreement.map(
                        |(rotation_deg, translation)| crate::merge::gate::Agreement {
                            rotation_deg,
                            translation,
                        },
                    );
                let confidence = model.probability(&e.evidence);
                let prior = PairPrior::of(frames.get(&e.source), frames.get(&e.target));
                let hints = PairHints::of(prior.as_ref());
                let v = policy::verdict(
                    &t, e.evidence, confidence, e.overlap, agreement, gate, hints,
                );
                e.accepted = v.accepted();
                e.tentative = v.tentative;
                e.confidence = v.confidence;
                e.reason = v.reason();
            }
            e
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::transform::angle_between;
    use nalgebra::{Point3, Rotation3, Vector3};

    /// A wavy strip of points seen from above; `x0..x1` is the part kept (world frame).
    fn part(x0: f64, x1: f64) -> PointCloud {
        let mut pts = Vec::new();
        let mut vps = Vec::new();
        for i in 0..90 {
            for j in 0..30 {
                let x = -3.0 + 6.0 * i as f64 / 90.0;
                if x < x0 || x >= x1 {
                    continue;
                }
                let y = -1.0 + 2.0 * j as f64 / 30.0;
                let z = 0.3 * (2.0 * x).sin() * (3.0 * y).cos();
                pts.push(Point3::new(x, y, z));
                vps.push(Point3::new(x, y, 4.0));
            }
        }
        PointCloud::new(pts, vps, None).expect("cloud")
    }

    /// Maps (id, cloud), what the simulation stored of them, registrations, `world_from_map`.
    type Chain = (
        Vec<(String, PointCloud)>,
        Vec<Stored>,
        Vec<SimEdge>,
        Vec<Sim3>,
    );

    /// Three overlapping maps a, b, c, each in its own frame, with right registrations b→a and
    /// c→b except that c→b is off by `error` (applied in b's frame); c→a is not registered.
    fn chain(error: Sim3) -> Chain {
        let world_from: Vec<Sim3> = vec![
            Sim3::identity(),
            Sim3::new(
                2.0,
                Rotation3::new(Vector3::new(0.0, 0.0, 0.8)),
                Vector3::new(1.0, -2.0, 0.5),
            ),
            Sim3::new(
                0.5,
                Rotation3::new(Vector3::new(0.3, 0.0, -0.6)),
                Vector3::new(-1.0, 0.0, 2.0),
            ),
        ];
        let maps: Vec<(String, PointCloud)> = [(-3.0, 1.0), (-2.0, 2.0), (-1.0, 3.0)]
            .iter()
            .zip(["a", "b", "c"])
            .zip(&world_from)
            .map(|(((x0, x1), id), w)| (id.to_string(), part(*x0, *x1).transformed(&w.inverse())))
            .collect();
        let settings = MergeSettings::default();
        let stored: Vec<Stored> = maps
            .iter()
            .map(|(_, c)| Stored {
                descriptor: GlobalDescriptor::compute(c),
                prepared: prepare(c, &settings.register.prepare).ok(),
            })
            .collect();
        let edge = |s: usize, t: usize, off: Sim3| {
            let mut e = SimEdge::unregistered(&maps[s].0, &maps[t].0);
            e.target_from_source = Some(off * world_from[t].inverse() * world_from[s]);
            e.accepted = true;
            e.confidence = 0.99;
            e
        };
        let edges = vec![edge(1, 0, Sim3::identity()), edge(2, 1, error)];
        (maps, stored, edges, world_from)
    }

    /// How far `a_from_c` is from the truth: rotation degrees, displacement of c's centroid
    /// over a's extent (about 2 units).
    fn error_of(a_from_c: &Sim3, world_from: &[Sim3], c: &PointCloud) -> (f64, f64) {
        let truth = world_from[0].inverse() * world_from[2];
        let centroid = Point3::from(
            c.points().iter().map(|p| p.coords).sum::<Vector3<f64>>() / c.len() as f64,
        );
        (
            angle_between(&a_from_c.rotation, &truth.rotation).to_degrees(),
            (a_from_c.apply(&centroid) - truth.apply(&centroid)).norm(),
        )
    }

    /// [`chain`] with c→b off by `z_rad` about b's z axis (b's origin is some 2 units from
    /// c), settings with closures on, and the graph of its two registrations.
    fn closing(z_rad: f64) -> (Chain, MergeSettings, MapGraph) {
        let off = Sim3::new(
            1.0,
            Rotation3::new(Vector3::new(0.0, 0.0, z_rad)),
            Vector3::zeros(),
        );
        let chain = chain(off);
        let settings = MergeSettings {
            candidates: CandidateOptions {
                closures: 4,
                ..CandidateOptions::default()
            },
            ..MergeSettings::default()
        };
        let graph = graph_of(&chain.0, &chain.1, &chain.2, &settings);
        (chain, settings, graph)
    }

    #[test]
    fn a_closure_tightens_a_chain_of_slightly_wrong_registrations() {
        // 1.5°: within the cycle thresholds, still wrong.
        let ((maps, stored, edges, world_from), settings, graph) = closing(0.026);
        let implied = {
            let pose = |m: &str| graph.node(m).expect("node").component_from_map;
            pose("a").inverse() * pose("c")
        };
        let closed = close_loops(&maps, &stored, 2, &edges, &graph, &settings);
        assert_eq!(closed.len(), 1, "{closed:?}");
        let e = &closed[0];
        assert_eq!((e.source.as_str(), e.target.as_str()), ("c", "a"));
        assert!(e.closure && e.accepted, "{}", e.reason);
        let before = error_of(&implied, &world_from, &maps[2].1);
        let after = error_of(
            &e.target_from_source.expect("pose"),
            &world_from,
            &maps[2].1,
        );
        assert!(before.0 > 1.0, "{before:?}");
        assert!(
            after.0 < 0.5 && after.1 < before.1 / 2.0,
            "{before:?} → {after:?}"
        );
        // A pair that an edge joins is not closed again.
        let mut all = edges.clone();
        all.extend(closed);
        let graph = graph_of(&maps, &stored, &all, &settings);
        assert!(close_loops(&maps, &stored, 2, &all, &graph, &settings).is_empty());
        // The graph takes the closure as a loop edge, and averaging moves c toward the truth.
        let kept = graph.edges.last().expect("closure edge");
        assert_eq!(kept.status, graph::EdgeStatus::Loop, "{}", kept.reason);
        let pose = |m: &str| graph.node(m).expect("node").component_from_map;
        let averaged = error_of(&(pose("a").inverse() * pose("c")), &world_from, &maps[2].1);
        assert!(averaged.0 < 0.75 * before.0, "{before:?} → {averaged:?}");
        // With closures off nothing runs.
        let off = MergeSettings {
            candidates: CandidateOptions {
                closures: 0,
                ..CandidateOptions::default()
            },
            ..MergeSettings::default()
        };
        assert!(close_loops(&maps, &stored, 2, &edges, &graph, &off).is_empty());
    }

    #[test]
    fn a_closure_that_icp_moves_beyond_the_cycle_thresholds_is_rejected() {
        // 8°: ICP finds the truth, too far from the chain's pose to trust.
        let ((maps, stored, edges, _), settings, graph) = closing(0.14);
        let closed = close_loops(&maps, &stored, 2, &edges, &graph, &settings);
        assert_eq!(closed.len(), 1, "{closed:?}");
        assert!(!closed[0].accepted, "{}", closed[0].reason);
        assert!(
            closed[0].reason.contains("beyond the cycle thresholds"),
            "{}",
            closed[0].reason
        );
    }
}
