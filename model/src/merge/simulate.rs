//! Merging a fleet in-process: maps arrive one by one, as uploads to one tenant do, and go
//! through the server's merge policy — candidates by [`policy::candidates`], registration by
//! the [`Registrar`] (the new map is the source, the stored map the target), the gate by
//! [`policy::judge`], and the graph by [`graph::build`] over the accepted and tentative edges,
//! with the rejected registrations as evidence. No server, store or queue: what it measures is
//! the merge decisions.

use std::time::Instant;

use crate::geometry::cloud::PointCloud;
use crate::geometry::transform::Sim3;
use crate::merge::component;
use crate::merge::confidence::ConfidenceModel;
use crate::merge::descriptor::GlobalDescriptor;
use crate::merge::evidence::Evidence;
use crate::merge::gate::GateOptions;
use crate::merge::graph::{self, EdgeIn, GraphOptions, MapGraph, NodeIn};
use crate::merge::policy::{self, CandidateOptions};
use crate::registration::pipeline::{RegisterOptions, Registrar, Registration};
use crate::registration::prepare::{prepare, Prepared};

/// The policy's settings (the server's `registration`, `merge` and `graph` sections).
#[derive(Debug, Clone, Default)]
pub struct MergeSettings {
    /// Mode, method and pipeline options of every registration.
    pub register: RegisterOptions,
    pub candidates: CandidateOptions,
    pub gate: GateOptions,
    pub graph: GraphOptions,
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
/// to that many components ([`register_with_components`]).
pub fn simulate(
    maps: &[(String, PointCloud)],
    registrar: &mut Registrar,
    settings: &MergeSettings,
) -> Simulation {
    let started = Instant::now();
    let _span = tracing::info_span!("simulate_fleet", maps = maps.len()).entered();
    let auto = MergeSettings {
        register: policy::auto_register_options(&settings.register, &settings.candidates),
        ..settings.clone()
    };
    let settings = &auto;
    let mut stored: Vec<Stored> = Vec::new();
    let mut edges = Vec::new();
    for (i, (id, cloud)) in maps.iter().enumerate() {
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
/// registrations, without registering anything again.
pub fn replay(
    maps: &[(String, PointCloud)],
    edges: &[SimEdge],
    settings: &MergeSettings,
) -> MapGraph {
    let stored: Vec<Stored> = maps
        .iter()
        .map(|(_, cloud)| Stored {
            descriptor: GlobalDescriptor::compute(cloud),
            prepared: None,
        })
        .collect();
    graph_of(maps, &stored, edges, settings)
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
            tentative: e.tentative,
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
    let position = |m: &str| maps[..stored.len()].iter().position(|(id, _)| id == m);
    let mut out = Vec::new();
    for (_, c) in ranked {
        // Members with a prepared cloud: index, prepared cloud, component_from_map.
        let members: Vec<(usize, &Prepared, Sim3)> = c
            .map_ids
            .iter()
            .filter_map(|m| {
                let k = position(m)?;
                Some((
                    k,
                    stored[k].prepared.as_ref()?,
                    graph.node(m)?.component_from_map,
                ))
            })
            .collect();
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
        let mut edge = judged(
            SimEdge::unregistered(id, &maps[k].0),
            &onto,
            source,
            member,
            settings,
        );
        edge.via_component = members.len();
        out.push(edge);
    }
    out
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
    match policy::register_pair(
        registrar,
        source,
        target,
        &settings.register,
        settings.candidates.both_directions,
    ) {
        Ok(reg) => edge = judged(edge, &reg, source, target, settings),
        Err(e) => edge.reason = format!("registration failed: {e}"),
    }
    edge
}

/// `edge` filled from the registration `reg` of `source` onto `target` and the gate's verdict.
fn judged(
    mut edge: SimEdge,
    reg: &Registration,
    source: &Prepared,
    target: &Prepared,
    settings: &MergeSettings,
) -> SimEdge {
    let verdict = policy::judge(reg, source, target, &settings.gate);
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
/// confidence model can be compared on the same registrations ([`replay`]).
pub fn rejudge(edges: &[SimEdge], gate: &GateOptions, model: &ConfidenceModel) -> Vec<SimEdge> {
    edges
        .iter()
        .map(|e| {
            let mut e = e.clone();
            if let Some(t) = e.target_from_source {
                let agreement =
                    e.agreement.map(
                        |(rotation_deg, translation)| crate::merge::gate::Agreement {
                            rotation_deg,
                            translation,
                        },
                    );
                let confidence = model.probability(&e.evidence);
                let v = policy::verdict(&t, e.evidence, confidence, e.overlap, agreement, gate);
                e.accepted = v.accepted();
                e.tentative = v.tentative;
                e.confidence = v.confidence;
                e.reason = v.reason();
            }
            e
        })
        .collect()
}
