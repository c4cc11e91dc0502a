//! Loop closures: a direct edge between two maps of one component that no registration joins,
//! found by ICP from the pose the component implies.
//!
//! A chain of right registrations composes their small errors: two edges about 1° off each
//! can place the chain's ends outside the right-pose tolerance of each other. Where the
//! chain's ends overlap, ICP from the implied pose `P_target⁻¹ · P_source` (`P_m =
//! component_from_m`) measures the remaining error directly, and the refined pose, as a loop
//! edge of the graph ([`crate::merge::graph::EdgeKind::Closure`]), lets pose-graph averaging
//! spread it over the chain.
//!
//! A closure's trust comes from the chain: it is kept only when ICP moved the implied pose
//! within the graph's cycle thresholds and the two maps still overlap by `merge.min_overlap`.
//! Its weight is that of the weakest accepted registration (`merge.min_confidence`), and the
//! graph never lets it join components, count as triangle support, or contradict a join, so
//! it can tighten a component but not change which maps are in it.

use std::collections::HashMap;

use nalgebra::Point3;

use crate::geometry::transform::Mode;
use crate::geometry::transform::Sim3;
use crate::merge::gate::{estimate_overlap, GateOptions};
use crate::merge::graph::{self, GraphOptions, MapGraph};
use crate::registration::gravity::{DeviceFrame, PairPrior};
use crate::registration::pipeline::{refine_prepared_with, RegisterOptions};
use crate::registration::prepare::Prepared;

/// How every closure's reason begins.
pub const LOOP_CLOSURE: &str = "loop closure";

/// The most members of a component one pass looks at ([`nearest_members`]): at most
/// 16 · 15 / 2 = 120 overlap estimates per upload, however large the component.
pub const MAX_MEMBERS: usize = 16;

/// The map `map_id` and the members of its component nearest to it through the graph's used
/// edges (tree and loop; fewest hops first, then input order), at most [`MAX_MEMBERS`] of
/// them: the maps whose pairs a pass after `map_id`'s upload considers. Empty when the map is
/// not in the graph.
pub fn nearest_members(graph: &MapGraph, map_id: &str) -> Vec<String> {
    let index: HashMap<&str, usize> = graph
        .nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (n.map_id.as_str(), i))
        .collect();
    let Some(&start) = index.get(map_id) else {
        return Vec::new();
    };
    let mut neighbours: Vec<Vec<usize>> = vec![Vec::new(); graph.nodes.len()];
    for e in graph.edges.iter().filter(|e| e.status.used()) {
        if let (Some(&s), Some(&t)) = (
            index.get(e.edge.source.as_str()),
            index.get(e.edge.target.as_str()),
        ) {
            neighbours[s].push(t);
            neighbours[t].push(s);
        }
    }
    let mut seen = vec![false; graph.nodes.len()];
    seen[start] = true;
    let mut order = vec![start];
    let mut frontier = vec![start];
    while !frontier.is_empty() && order.len() < MAX_MEMBERS {
        let mut next: Vec<usize> = frontier
            .iter()
            .flat_map(|&i| neighbours[i].iter().copied())
            .filter(|&j| !seen[j])
            .collect();
        next.sort_unstable();
        next.dedup();
        for &j in &next {
            seen[j] = true;
        }
        order.extend(&next);
        frontier = next;
    }
    order.truncate(MAX_MEMBERS);
    order
        .into_iter()
        .map(|i| graph.nodes[i].map_id.clone())
        .collect()
}

/// A member of the component being closed.
#[derive(Debug, Clone, Copy)]
pub struct Member<'a> {
    pub map_id: &'a str,
    /// Upload order (the store's sequence number): of two maps, the later one is the source.
    pub seq: i64,
    pub prepared: &'a Prepared,
    /// The member's pose in the component frame.
    pub component_from_map: Sim3,
    /// The map's centroid (map frame) and RMS radius (map units), as the graph's nodes hold
    /// them ([`crate::merge::descriptor::GlobalDescriptor`]): where and at what size the
    /// move of ICP is measured.
    pub centroid: Point3<f64>,
    pub radius: f64,
    /// What the map's device knows of its frame, if it said: a closure between two such maps
    /// refines only the degrees of freedom the hints leave ([`refine_prepared_with`]).
    pub device_frame: Option<DeviceFrame>,
}

/// One loop closure tried.
#[derive(Debug, Clone)]
pub struct Closure {
    /// The later map (source) and the earlier one (target).
    pub source: String,
    pub target: String,
    /// The refined pose; `None` when ICP failed.
    pub target_from_source: Option<Sim3>,
    /// ICP fitness of the refined pose (0 without one).
    pub fitness: f64,
    /// [`estimate_overlap`] under the refined pose (0 without one).
    pub overlap: f64,
    /// Kept as a loop edge.
    pub accepted: bool,
    /// Why it was kept or not, beginning with [`LOOP_CLOSURE`].
    pub reason: String,
}

/// Tries up to `max` loop closures among `members` (one component): every pair that
/// `joined` (called with both orders of a pair) does not report is a candidate. The
/// candidates with the largest estimated overlap under the implied pose, at least
/// `gate.min_overlap`, are refined by rigid ICP with `register`'s ICP options
/// ([`refine_prepared_with`] in SE(3) mode, whatever `register.mode`: the implied scale is kept;
/// between two maps with device frames a yaw and a translation only, and for two metric maps a
/// scale within their accuracy) and judged as the module docs say. Deterministic: ties go to
/// the older maps.
///
/// Rigid because the chain's scale is the better estimate: replayed over nine fleets' recorded
/// registrations (docs/merging.md), Sim(3) ICP let more wrong closures through.
pub fn close_loops(
    members: &[Member<'_>],
    joined: &dyn Fn(&str, &str) -> bool,
    max: usize,
    register: &RegisterOptions,
    gate: &GateOptions,
    graph_options: &GraphOptions,
) -> Vec<Closure> {
    if max == 0 || members.len() < 3 {
        return Vec::new();
    }
    let _span = tracing::info_span!("close_loops", maps = members.len()).entered();
    let mut ordered: Vec<&Member<'_>> = members.iter().collect();
    ordered.sort_by_key(|m| m.seq);
    let mut candidates: Vec<(f64, usize, usize, Sim3)> = Vec::new();
    for (a, source) in ordered.iter().enumerate() {
        for (b, target) in ordered[..a].iter().enumerate() {
            if joined(source.map_id, target.map_id) || joined(target.map_id, source.map_id) {
                continue;
            }
            let implied = target.component_from_map.inverse() * source.component_from_map;
            let overlap = estimate_overlap(
                source.prepared,
                target.prepared,
                &implied,
                gate.overlap_radius_spacings,
            );
            tracing::debug!(source = %source.map_id, target = %target.map_id, overlap, "closure candidate");
            if overlap >= gate.min_overlap {
                candidates.push((overlap, a, b, implied));
            }
        }
    }
    candidates.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
    candidates.truncate(max);
    candidates
        .into_iter()
        .map(|(_, a, b, implied)| {
            let (source, target) = (ordered[a], ordered[b]);
            let closure = judge(source, target, &implied, register, gate, graph_options);
            tracing::debug!(source = %closure.source, target = %closure.target, reason = %closure.reason, "closure");
            closure
        })
        .collect()
}

/// ICP of `source` onto `target` from `implied`, and the verdict.
fn judge(
    source: &Member<'_>,
    target: &Member<'_>,
    implied: &Sim3,
    register: &RegisterOptions,
    gate: &GateOptions,
    graph_options: &GraphOptions,
) -> Closure {
    let mut closure = Closure {
        source: source.map_id.to_string(),
        target: target.map_id.to_string(),
        target_from_source: None,
        fitness: 0.0,
        overlap: 0.0,
        accepted: false,
        reason: String::new(),
    };
    // Rigid: the chain's scale is kept (see `close_loops`).
    let register = RegisterOptions {
        mode: Mode::Se3,
        ..register.clone()
    };
    let prior = PairPrior::of(source.device_frame.as_ref(), target.device_frame.as_ref());
    let Some((refined, fitness)) = refine_prepared_with(
        source.prepared,
        target.prepared,
        implied,
        &register,
        prior.as_ref(),
    ) else {
        closure.reason = format!("{LOOP_CLOSURE}: ICP failed");
        return closure;
    };
    let overlap = estimate_overlap(
        source.prepared,
        target.prepared,
        &refined,
        gate.overlap_radius_spacings,
    );
    let moved = graph::residual(&refined, implied, &source.centroid, source.radius);
    closure.target_from_source = Some(refined);
    closure.fitness = fitness;
    closure.overlap = overlap;
    if overlap < gate.min_overlap {
        closure.reason =
            format!("{LOOP_CLOSURE}: overlap {overlap:.2} after ICP is below merge.min_overlap");
    } else if !graph_options.consistent(&moved) {
        closure.reason = format!(
            "{LOOP_CLOSURE}: ICP moved the implied pose beyond the cycle thresholds ({:.1}°, {:.3})",
            moved.rotation_deg, moved.translation
        );
    } else {
        closure.accepted = true;
        closure.reason = format!(
            "{LOOP_CLOSURE}: ICP from the component poses moved {:.2}°, {:.3}; overlap {overlap:.2}",
            moved.rotation_deg, moved.translation
        );
    }
    closure
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::merge::graph::{build, EdgeIn, EdgeKind, NodeIn};

    /// A chain of `n` maps, m0 – m1 – … , each registered onto the one before.
    fn chain(n: usize) -> MapGraph {
        let nodes: Vec<NodeIn> = (0..n)
            .map(|i| NodeIn {
                map_id: format!("m{i}"),
                name: format!("m{i}"),
                seq: i as i64,
                centroid: Point3::origin(),
                radius: 1.0,
            })
            .collect();
        let edges: Vec<EdgeIn> = (1..n)
            .map(|i| EdgeIn {
                registration_id: format!("r{i}"),
                source: format!("m{i}"),
                target: format!("m{}", i - 1),
                target_from_source: Sim3::identity(),
                weight: 1.0,
                kind: EdgeKind::Registration,
            })
            .collect();
        build(&nodes, &edges, &[], &GraphOptions::default())
    }

    #[test]
    fn a_pass_looks_at_the_nearest_members_only() {
        let g = chain(40);
        let near = nearest_members(&g, "m20");
        assert_eq!(near.len(), MAX_MEMBERS);
        assert_eq!(near[..3], ["m20", "m19", "m21"]);
        // Hops 1..7 on both sides (14 maps) and one map at 8 hops, the older first.
        assert!(near.contains(&"m13".to_string()) && near.contains(&"m27".to_string()));
        assert_eq!(near.last().map(String::as_str), Some("m12"));
        assert_eq!(nearest_members(&chain(3), "m2"), ["m2", "m1", "m0"]);
        assert!(nearest_members(&g, "nowhere").is_empty());
    }
}
