//! Merging a fleet in-process: maps arrive one by one, as uploads to one tenant do, and go
//! through the server's merge policy — candidates by [`policy::candidates`], registration by
//! the [`Registrar`] (the new map is the source, the stored map the target), the gate by
//! [`policy::judge`], and the graph by [`graph::build`] over the accepted and tentative edges,
//! with the rejected registrations as evidence. No server, store or queue: what it measures is
//! the merge decisions.

use std::time::Instant;

use crate::geometry::cloud::PointCloud;
use crate::geometry::transform::Sim3;
use crate::merge::descriptor::GlobalDescriptor;
use crate::merge::gate::{free_space_violation, GateOptions};
use crate::merge::graph::{self, EdgeIn, GraphOptions, MapGraph, NodeIn};
use crate::merge::policy::{self, CandidateOptions};
use crate::registration::pipeline::{RegisterOptions, Registrar};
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
    pub inliers: usize,
    pub inlier_ratio: f64,
    /// [`crate::registration::pipeline::Registration::fitness`].
    pub fitness: f64,
    pub overlap: f64,
    /// [`crate::merge::gate::free_space_violation`] under the transform.
    pub violation: f64,
    /// Hybrid only: the two matchers' overlap scores (fpfh, network; 0 when one found none).
    pub scores: Option<(f64, f64)>,
    /// Hybrid only, when both matchers found a transform: how far apart their estimates are
    /// (rotation degrees, displacement of the source centroid in target units).
    pub agreement: Option<(f64, f64)>,
    pub accepted: bool,
    /// Failed only the confidence, above `merge.min_cycle_score` ([`policy::Verdict::tentative`]).
    pub tentative: bool,
    /// [`crate::registration::pipeline::Registration::score`].
    pub score: f64,
    /// Why it was rejected (the gate's rejections, or why no transform was found).
    pub reason: String,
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
/// A map that cannot be prepared stays alone.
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
    let mut stored: Vec<(usize, GlobalDescriptor, Option<Prepared>)> = Vec::new();
    let mut edges = Vec::new();
    for (i, (id, cloud)) in maps.iter().enumerate() {
        let descriptor = GlobalDescriptor::compute(cloud);
        let prepared = prepare(cloud, &settings.register.prepare).ok();
        let refs: Vec<&GlobalDescriptor> = stored.iter().map(|(_, d, _)| d).collect();
        let chosen = policy::candidates(&descriptor, &refs, &settings.candidates);
        if let Some(source) = &prepared {
            for k in chosen {
                let (j, _, target) = &stored[k];
                let Some(target) = target else { continue };
                edges.push(register_one(
                    registrar,
                    settings,
                    (id, source),
                    (&maps[*j].0, target),
                ));
            }
        }
        stored.push((i, descriptor, prepared));
    }
    let nodes: Vec<NodeIn> = stored
        .iter()
        .map(|(i, d, _)| NodeIn {
            map_id: maps[*i].0.clone(),
            name: maps[*i].0.clone(),
            seq: *i as i64,
            centroid: d.centroid(),
            radius: d.radius,
        })
        .collect();
    let edge_in = |(k, e): (usize, &SimEdge)| {
        Some(EdgeIn {
            registration_id: format!("sim_{k}"),
            source: e.source.clone(),
            target: e.target.clone(),
            target_from_source: e.target_from_source?,
            weight: policy::edge_weight(e.score),
            tentative: e.tentative,
        })
    };
    // Accepted and tentative registrations are the edges; the ones the gate rejected, still
    // with a transform, are evidence against joins.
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
        .filter(|(_, e)| !is_edge(e) && e.score > 0.0)
        .filter_map(edge_in)
        .collect();
    let graph = graph::build(&nodes, &accepted, &evidence, &settings.graph);
    Simulation {
        graph,
        edges,
        seconds: started.elapsed().as_secs_f64(),
    }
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
                let mut edge = unregistered(&maps[a].0, &maps[b].0);
                edge.reason = "cannot prepare a map of the pair".to_string();
                edge
            }
        })
        .collect()
}

fn unregistered(source_id: &str, target_id: &str) -> SimEdge {
    SimEdge {
        source: source_id.to_string(),
        target: target_id.to_string(),
        target_from_source: None,
        inliers: 0,
        inlier_ratio: 0.0,
        fitness: 0.0,
        overlap: 0.0,
        violation: 1.0,
        scores: None,
        agreement: None,
        accepted: false,
        tentative: false,
        score: 0.0,
        reason: String::new(),
    }
}

fn register_one(
    registrar: &mut Registrar,
    settings: &MergeSettings,
    (source_id, source): (&str, &Prepared),
    (target_id, target): (&str, &Prepared),
) -> SimEdge {
    let mut edge = unregistered(source_id, target_id);
    match registrar.register_prepared(source, target, &settings.register) {
        Ok(reg) => {
            let verdict = policy::judge(&reg, source, target, &settings.gate);
            edge.target_from_source = Some(reg.target_from_source);
            edge.inliers = reg.inliers;
            edge.inlier_ratio = reg.inlier_ratio;
            edge.fitness = reg.fitness;
            edge.overlap = verdict.overlap;
            edge.violation = free_space_violation(
                source,
                target,
                &reg.target_from_source,
                settings.gate.overlap_radius_spacings,
            );
            if let [a, b] = &reg.candidates[..] {
                edge.scores = Some((a.score, b.score));
            }
            edge.agreement = verdict.agreement.map(|a| (a.rotation_deg, a.translation));
            edge.accepted = verdict.accepted();
            edge.tentative = verdict.tentative;
            edge.score = reg.score;
            edge.reason = verdict.reason();
        }
        Err(e) => edge.reason = format!("registration failed: {e}"),
    }
    edge
}
