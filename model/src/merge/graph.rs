//! The merged-map graph: nodes are maps, edges are accepted Sim(3) registrations.
//!
//! Connected components are merged maps. Each component's frame is the frame of its oldest map
//! (the anchor, smallest store sequence number), and every map gets `component_from_map`.
//!
//! Construction (deterministic for a given set of maps and edges):
//! 0. Cycle support: an edge's support is the number of third maps `c` through which another
//!    pair of input edges (s–c, c–t, either direction) composes to a transform that agrees with
//!    it within the cycle thresholds below — a consistent triangle. Two wrong registrations
//!    rarely compose into a third one, so support is evidence independent of any one edge.
//!    A *tentative* edge (the gate found its confidence too low to stand alone) with no support
//!    is left out, status "unconfirmed". A tentative edge may *join two components* only with
//!    independent support: a triangle whose two other edges are both accepted registrations,
//!    or at least two triangles (through different third maps, so they share no weak edge).
//!    One triangle with a tentative side is not enough: two wrong registrations of one map
//!    onto a near-planar or repetitive scene are easily consistent with each other (a bridge
//!    seen from the air and an indoor lab, joined by one such triangle). A tentative edge
//!    with only such support may still close a cycle inside a component (step 3). Loop
//!    closures ([`EdgeKind::Closure`]) neither give nor get support, and are taken last, as
//!    cycle-closing edges only (step 3).
//! 1. Edges are taken supported first, then by decreasing weight (the gate's confidence; ties:
//!    older first), so a supported edge enters the spanning tree before an unsupported one
//!    that contradicts it; tentative edges without independent support come after every
//!    other registration, so that they close the cycles the others make.
//! 2. An edge joining two components is a spanning-tree edge — unless the registrations between
//!    the two components contradict it: every input edge and every *evidence* registration (one
//!    the gate rejected, still with a transform) between a member of one and a member of the
//!    other implies the same relation of the two frames or a different one (different: beyond
//!    `conflict_tolerance` times the cycle thresholds below, since two right placements may
//!    each be off by the thresholds). When the strongest contradicting one weighs more than
//!    `max_conflict_ratio` times
//!    the strongest agreeing one (the edge itself included), the join is refused, status
//!    "contradicted": the placement is ambiguous (a symmetric object, a repeated structure), and
//!    a false merge costs more than a late one. Otherwise the smaller component is moved into
//!    the larger one's frame through it.
//! 3. An edge inside a component closes a cycle. It is compared with the poses implied by the
//!    edges already kept; if it disagrees by more than `conflict_tolerance` times the
//!    configured rotation (degrees), relative translation (displacement of the source map's
//!    centroid, over the source map's RMS radius in the component frame) or |log scale|, it is
//!    rejected (kept in the output with status "rejected"), else it is a loop edge: two right
//!    registrations of one map, each within the thresholds of the truth, are averaged (step 4)
//!    rather than one of them thrown away. After averaging each loop edge must fit within the
//!    thresholds themselves (edge switching, step 4).
//! 4. Components with loop edges are refined by robust Sim(3) pose-graph averaging: Gauss–Seidel
//!    sweeps, each pose replaced by the weighted mean of the poses its edges predict (scales
//!    averaged in log space, rotations by the sign-aligned weighted quaternion mean, positions of
//!    the map centroid averaged), the anchor fixed at identity. The mean is iteratively
//!    reweighted with a Cauchy loss: a prediction that disagrees with the current pose by `r`
//!    (the largest of its rotation, translation and log-scale disagreements, each over its cycle
//!    threshold) weighs `w / (1 + (r / graph.robust_scale)²)`, so one edge that fits badly pulls
//!    little. Then edge switching: a loop edge that disagrees with the averaged poses beyond the
//!    cycle thresholds is switched off (status "rejected", its reason says so) and the
//!    component is averaged again from its spanning-tree poses without it (at most
//!    [`SWITCHING_ROUNDS`] rounds).
//!
//! Each step is its own function, [`build`] only runs them in turn: `cycle_support` (0),
//! `join_order` (1), `skipped` and `join_conflict` then `Components::join` (2),
//! `cycle_verdict` (3), `anchor_and_average` (4) and `output`.
//!
//! Transform convention: an edge's `target_from_source` maps source-map coordinates into
//! target-map coordinates; a pose `P_m = component_from_m`, so an exact edge satisfies
//! `P_target · target_from_source = P_source`.

use std::collections::BTreeMap;

use crate::geometry::transform::angle_between;
use crate::Sim3;
use nalgebra::{Point3, UnitQuaternion, Vector3, Vector4};

use serde::{Deserialize, Serialize};

pub mod incremental;

/// Cycle-consistency thresholds and pose-graph averaging (the server's `[graph]` section).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct GraphOptions {
    /// A cycle-closing edge whose rotation disagrees by more than this (degrees) is rejected.
    pub max_cycle_rotation_deg: f64,
    /// ... or whose translation disagrees by more than this fraction of the source map's RMS
    /// radius in the component frame.
    pub max_cycle_translation: f64,
    /// ... or whose |log scale| disagreement is larger.
    pub max_cycle_log_scale: f64,
    /// A join is refused when a registration between the two components that disagrees with
    /// it weighs more than this times the strongest agreeing one (step 2 of the module docs;
    /// default 0.8).
    pub max_conflict_ratio: f64,
    /// A registration between two components disagrees with a join only beyond this many
    /// times the cycle thresholds (step 2; default 2): two right placements may each be off by
    /// up to the thresholds, so they may differ by twice them and still support each other.
    pub conflict_tolerance: f64,
    /// A tentative edge joins two components only with at least this many consistent
    /// triangles (step 0; default 2), or with one triangle that has at least
    /// `tentative_join_accepted_sides` accepted registrations among its other two edges.
    /// 1 (with 0 sides) lets any supported tentative edge join; 0 is refused by `validate`.
    pub tentative_join_triangles: usize,
    /// See `tentative_join_triangles`: 0, 1 or 2 (default 2: one triangle is enough only when
    /// both of its other edges are accepted registrations).
    pub tentative_join_accepted_sides: usize,
    /// Gauss–Seidel sweeps of pose-graph averaging.
    pub averaging_iterations: usize,
    /// Cauchy scale of the robust averaging, in units of the cycle thresholds (step 4 of the
    /// module docs); 0 averages without reweighting.
    pub robust_scale: f64,
}

/// Rounds of edge switching after pose-graph averaging (step 4 of the module docs).
pub const SWITCHING_ROUNDS: usize = 3;

/// How the reason of a switched-off loop edge begins (its status is [`EdgeStatus::Rejected`]).
pub const SWITCHED_OFF: &str = "switched off";

impl Default for GraphOptions {
    fn default() -> Self {
        Self {
            max_cycle_rotation_deg: 5.0,
            max_cycle_translation: 0.05,
            max_cycle_log_scale: 0.05,
            max_conflict_ratio: 0.8,
            conflict_tolerance: 2.0,
            tentative_join_triangles: 2,
            tentative_join_accepted_sides: 2,
            averaging_iterations: 100,
            robust_scale: 1.0,
        }
    }
}

impl GraphOptions {
    /// Whether a disagreement is within the cycle thresholds.
    pub fn consistent(&self, r: &Residual) -> bool {
        r.rotation_deg <= self.max_cycle_rotation_deg
            && r.translation <= self.max_cycle_translation
            && r.log_scale <= self.max_cycle_log_scale
    }

    /// Whether two placements of one map agree for a join (step 2 of the module docs): within
    /// `conflict_tolerance` times the cycle thresholds.
    pub fn agree(&self, r: &Residual) -> bool {
        self.normalised(r) <= self.conflict_tolerance
    }

    /// The largest of a disagreement's parts, each over its cycle threshold (1 at the edge of
    /// [`consistent`](Self::consistent); a zero threshold counts any disagreement as infinite).
    pub fn normalised(&self, r: &Residual) -> f64 {
        let part = |v: f64, limit: f64| {
            if limit > 0.0 {
                v / limit
            } else if v > 0.0 {
                f64::INFINITY
            } else {
                0.0
            }
        };
        part(r.rotation_deg, self.max_cycle_rotation_deg)
            .max(part(r.translation, self.max_cycle_translation))
            .max(part(r.log_scale, self.max_cycle_log_scale))
    }

    /// The Cauchy factor of a disagreement (step 4 of the module docs), in [0, 1]; 1 when
    /// `robust_scale` is 0.
    fn robust_factor(&self, r: &Residual) -> f64 {
        if self.robust_scale <= 0.0 {
            return 1.0;
        }
        let x = self.normalised(r) / self.robust_scale;
        if x.is_finite() {
            1.0 / (1.0 + x * x)
        } else {
            0.0
        }
    }

    /// Every threshold a non-negative number.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("max_cycle_rotation_deg", self.max_cycle_rotation_deg),
            ("max_cycle_translation", self.max_cycle_translation),
            ("max_cycle_log_scale", self.max_cycle_log_scale),
            ("max_conflict_ratio", self.max_conflict_ratio),
            ("conflict_tolerance", self.conflict_tolerance),
            ("robust_scale", self.robust_scale),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!(
                    "graph.{name} must be a non-negative number, got {v}"
                ));
            }
        }
        if self.tentative_join_triangles == 0 {
            return Err("graph.tentative_join_triangles must be at least 1".into());
        }
        if self.tentative_join_accepted_sides > 2 {
            return Err("graph.tentative_join_accepted_sides must be 0, 1 or 2".into());
        }
        Ok(())
    }
}

/// A map as a graph node.
#[derive(Debug, Clone)]
pub struct NodeIn {
    pub map_id: String,
    pub name: String,
    /// Store sequence number (smaller = older).
    pub seq: i64,
    /// Centroid of the map's points (map frame).
    pub centroid: Point3<f64>,
    /// RMS distance of the map's points from the centroid (map units, > 0).
    pub radius: f64,
}

/// An accepted registration as a candidate edge.
#[derive(Debug, Clone, PartialEq)]
pub struct EdgeIn {
    pub registration_id: String,
    pub source: String,
    pub target: String,
    pub target_from_source: Sim3,
    /// Quality weight (> 0).
    pub weight: f64,
    pub kind: EdgeKind,
}

/// Where an input edge comes from, and what it may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EdgeKind {
    /// An accepted registration: may join components and close cycles.
    Registration,
    /// A tentative registration: used only when a consistent triangle supports it (step 0 of
    /// the module docs).
    Tentative,
    /// A loop closure (`crate::merge::closure`): ICP from the poses the graph implied when it
    /// was made. Its evidence is the chain it closes, so it never counts as support for that
    /// chain's edges, never contradicts a join, and never joins two components; it is taken
    /// after every registration and is a loop edge when it agrees with its component's poses
    /// (step 3).
    Closure,
}

impl EdgeKind {
    /// The kind of a stored registration: a loop closure, else tentative or accepted.
    pub fn of(closure: bool, tentative: bool) -> Self {
        match (closure, tentative) {
            (true, _) => EdgeKind::Closure,
            (false, true) => EdgeKind::Tentative,
            (false, false) => EdgeKind::Registration,
        }
    }
}

/// What the graph made of an edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EdgeStatus {
    /// Joined two components (a spanning-tree edge).
    Tree,
    /// Closed a cycle consistently; refines the poses.
    Loop,
    /// Closed a cycle that contradicts the poses, or is unusable (unknown map, invalid transform
    /// or weight); not used.
    Rejected,
    /// Tentative and supported by no consistent triangle; not used.
    Unconfirmed,
    /// Would join two components, but registrations between them contradict it as strongly
    /// (step 2 of the module docs); not used.
    Contradicted,
}

impl EdgeStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            EdgeStatus::Tree => "tree",
            EdgeStatus::Loop => "loop",
            EdgeStatus::Rejected => "rejected",
            EdgeStatus::Unconfirmed => "unconfirmed",
            EdgeStatus::Contradicted => "contradicted",
        }
    }

    /// Whether the edge shapes the poses.
    pub fn used(self) -> bool {
        matches!(self, EdgeStatus::Tree | EdgeStatus::Loop)
    }
}

/// Disagreement of an edge with the poses.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Residual {
    pub rotation_deg: f64,
    /// Relative to the source map's RMS radius.
    pub translation: f64,
    pub log_scale: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct NodeOut {
    pub map_id: String,
    pub name: String,
    pub component_id: String,
    pub component_from_map: Sim3,
}

#[derive(Debug, Clone, PartialEq)]
pub struct EdgeOut {
    pub edge: EdgeIn,
    pub status: EdgeStatus,
    pub residual: Residual,
    /// Consistent triangles through it (step 0 of the module docs).
    pub support: usize,
    /// Why it has its status, in words.
    pub reason: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ComponentOut {
    /// The anchor's map id.
    pub id: String,
    pub anchor_map_id: String,
    /// Members, oldest first.
    pub map_ids: Vec<String>,
    pub averaged: bool,
}

/// The built graph.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapGraph {
    /// In the order of the input nodes.
    pub nodes: Vec<NodeOut>,
    /// In the order of the input edges.
    pub edges: Vec<EdgeOut>,
    /// Ordered by anchor age.
    pub components: Vec<ComponentOut>,
}

impl MapGraph {
    /// The component with this id.
    pub fn component(&self, id: &str) -> Option<&ComponentOut> {
        self.components.iter().find(|c| c.id == id)
    }

    /// A node by map id.
    pub fn node(&self, map_id: &str) -> Option<&NodeOut> {
        self.nodes.iter().find(|n| n.map_id == map_id)
    }
}

/// Disagreement between two estimates `a`, `b` of the same `frame_from_map` for a map with the
/// given centroid and radius: rotation (degrees), centroid displacement over `b`'s scale times
/// `radius`, and |log scale ratio|.
pub fn residual(a: &Sim3, b: &Sim3, centroid: &Point3<f64>, radius: f64) -> Residual {
    let d = (a.apply(centroid) - b.apply(centroid)).norm();
    let size = (b.scale * radius).max(f64::MIN_POSITIVE);
    Residual {
        rotation_deg: angle_between(&a.rotation, &b.rotation).to_degrees(),
        translation: d / size,
        log_scale: (a.scale / b.scale).ln().abs(),
    }
}

/// Disagreement of the edge `target_from_source` between nodes `s` and `t` with their poses.
fn edge_residual(pose: &[Sim3], nodes: &[NodeIn], s: usize, t: usize, t_from_s: &Sim3) -> Residual {
    residual(
        &(pose[t] * *t_from_s),
        &pose[s],
        &nodes[s].centroid,
        nodes[s].radius,
    )
}

/// Weighted mean of similarity transforms, evaluated at `centroid`: log-mean scale, sign-aligned
/// quaternion mean, mean image of the centroid.
fn mean_sim3(preds: &[(Sim3, f64)], centroid: &Point3<f64>) -> Option<Sim3> {
    let total: f64 = preds.iter().map(|(_, w)| *w).sum();
    if preds.is_empty() || total.is_nan() || total <= 0.0 {
        return None;
    }
    let log_s: f64 = preds.iter().map(|(p, w)| w * p.scale.ln()).sum::<f64>() / total;
    let q0 = UnitQuaternion::from_rotation_matrix(&preds[0].0.rotation);
    let mut acc = Vector4::zeros();
    let mut pos = Vector3::zeros();
    for (p, w) in preds {
        let q = UnitQuaternion::from_rotation_matrix(&p.rotation);
        let v = q.as_ref().coords;
        let sign = if v.dot(&q0.as_ref().coords) < 0.0 {
            -1.0
        } else {
            1.0
        };
        acc += v * (sign * w);
        pos += p.apply(centroid).coords * *w;
    }
    let q = UnitQuaternion::try_new(nalgebra::Quaternion::from(acc), 1e-12)?;
    let scale = log_s.exp();
    let rotation = q.to_rotation_matrix();
    let pos = pos / total;
    let translation = pos - scale * (rotation * centroid.coords);
    Some(Sim3::new(scale, rotation, translation))
}

/// Builds the graph (see the module docs). Edges naming unknown maps or with invalid transforms
/// or weights are reported as rejected. `evidence` are registrations the gate rejected (their
/// `kind` is ignored): they never become edges and are not in the output, but they can
/// contradict a join (step 2).
pub fn build(
    nodes: &[NodeIn],
    edges: &[EdgeIn],
    evidence: &[EdgeIn],
    cfg: &GraphOptions,
) -> MapGraph {
    let index: BTreeMap<&str, usize> = nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (n.map_id.as_str(), i))
        .collect();
    let regs = Registrations::new(&index, nodes.len(), edges, evidence);
    let triangles = cycle_support(nodes, &regs.registration_ends, edges, cfg);
    let support: Vec<usize> = triangles.iter().map(|t| t.triangles).collect();
    // A tentative edge that cannot join components (step 0): after every other registration.
    let weak: Vec<bool> = (0..edges.len())
        .map(|e| edges[e].kind == EdgeKind::Tentative && !triangles[e].independent(cfg))
        .collect();
    let mut comps = Components::new(nodes.len());
    let mut decided = Decisions::new(edges.len());
    // Edges found ambiguous by an earlier refused join (the registration that contradicted it):
    // refused as well when their turn comes, so neither of two contradicting placements wins.
    // Read only at an edge's turn, so marking an edge already taken changes nothing.
    let mut vetoed: Vec<Option<String>> = vec![None; edges.len()];
    for e in join_order(edges, &support, &weak) {
        let Some((s, t)) = regs.ends[e] else { continue };
        if let Some(why) = vetoed[e].take() {
            decided.set(e, EdgeStatus::Contradicted, why);
        } else if let Some((status, why)) =
            skipped(&edges[e], support[e], weak[e], &comps, s, t, cfg)
        {
            decided.set(e, status, why);
        } else if !comps.same(s, t) {
            match join_conflict(&comps, &regs, nodes, e, s, t, cfg) {
                Some(conflict) => {
                    decided.set(e, EdgeStatus::Contradicted, conflict.reason(cfg));
                    if let Reg::Edge(other) = conflict.reg {
                        if vetoed[other].is_none() {
                            vetoed[other] = Some(conflict.veto(&edges[e], cfg));
                        }
                    }
                }
                None => {
                    comps.join(s, t, &edges[e].target_from_source);
                    let why = format!(
                        "joined two components ({} consistent triangle(s))",
                        support[e]
                    );
                    decided.set(e, EdgeStatus::Tree, why);
                }
            }
        } else {
            let (status, why) = cycle_verdict(&comps.pose, nodes, &edges[e], support[e], s, t, cfg);
            decided.set(e, status, why);
        }
    }
    let components = anchor_and_average(&mut comps, nodes, edges, &regs.ends, &mut decided, cfg);
    output(
        nodes,
        edges,
        &regs.ends,
        &comps.pose,
        &components,
        decided,
        &support,
    )
}

/// Membership and poses while the graph is built: `comp[i]` is map `i`'s component label,
/// `members[label]` its maps, `pose[i]` = `label_root_from_i` (the anchor is chosen after).
struct Components {
    comp: Vec<usize>,
    members: Vec<Vec<usize>>,
    pose: Vec<Sim3>,
}

impl Components {
    /// Every map its own component, at identity.
    fn new(n: usize) -> Self {
        Self {
            comp: (0..n).collect(),
            members: (0..n).map(|i| vec![i]).collect(),
            pose: vec![Sim3::identity(); n],
        }
    }

    fn same(&self, a: usize, b: usize) -> bool {
        self.comp[a] == self.comp[b]
    }

    /// Whether map `s`'s component is the smaller of the two (ties: yes): it is the one moved.
    fn source_moves(&self, s: usize, t: usize) -> bool {
        self.members[self.comp[s]].len() <= self.members[self.comp[t]].len()
    }

    /// Joins the components of `s` and `t` through `t_from_s`: the smaller is moved into the
    /// larger's frame (step 2 of the module docs).
    fn join(&mut self, s: usize, t: usize, t_from_s: &Sim3) {
        let (moved, keep, root_from_moved_end) = if self.source_moves(s, t) {
            // root_t_from_s = P_t * T
            (s, t, self.pose[t] * *t_from_s)
        } else {
            // root_s_from_t = P_s * T^-1
            (t, s, self.pose[s] * t_from_s.inverse())
        };
        let (old, new) = (self.comp[moved], self.comp[keep]);
        // new_root_from_m = new_root_from_moved_end * moved_end_from_old_root * P_m
        let fix = root_from_moved_end * self.pose[moved].inverse();
        let moving = std::mem::take(&mut self.members[old]);
        for &m in &moving {
            self.pose[m] = fix * self.pose[m];
            self.comp[m] = new;
        }
        self.members[new].extend(moving);
    }
}

/// Every registration [`build`] looks at, by the maps it touches.
struct Registrations<'a> {
    edges: &'a [EdgeIn],
    evidence: &'a [EdgeIn],
    ends: Vec<Option<(usize, usize)>>,
    evidence_ends: Vec<Option<(usize, usize)>>,
    /// Registrations only: loop closures are neither cycle support nor evidence against joins.
    registration_ends: Vec<Option<(usize, usize)>>,
    /// Every registration (input edge or evidence) by the maps it touches, for step 2.
    incident: Vec<Vec<Reg>>,
}

impl<'a> Registrations<'a> {
    fn new(
        index: &BTreeMap<&str, usize>,
        n: usize,
        edges: &'a [EdgeIn],
        evidence: &'a [EdgeIn],
    ) -> Self {
        let ends = usable_ends(index, edges);
        let evidence_ends = usable_ends(index, evidence);
        let registration_ends: Vec<Option<(usize, usize)>> = ends
            .iter()
            .zip(edges)
            .map(|(end, edge)| end.filter(|_| edge.kind != EdgeKind::Closure))
            .collect();
        let mut incident: Vec<Vec<Reg>> = vec![Vec::new(); n];
        let all = registration_ends
            .iter()
            .enumerate()
            .map(|(e, end)| (Reg::Edge(e), *end))
            .chain(
                evidence_ends
                    .iter()
                    .enumerate()
                    .map(|(e, end)| (Reg::Evidence(e), *end)),
            );
        for (r, end) in all {
            if let Some((s, t)) = end {
                incident[s].push(r);
                incident[t].push(r);
            }
        }
        Self {
            edges,
            evidence,
            ends,
            evidence_ends,
            registration_ends,
            incident,
        }
    }

    fn get(&self, r: Reg) -> (&'a EdgeIn, Option<(usize, usize)>) {
        match r {
            Reg::Edge(e) => (&self.edges[e], self.ends[e]),
            Reg::Evidence(e) => (&self.evidence[e], self.evidence_ends[e]),
        }
    }
}

/// Step 1 of the module docs: registrations before weak tentative edges before loop closures;
/// within each, supported first, then by decreasing weight, then older first.
fn join_order(edges: &[EdgeIn], support: &[usize], weak: &[bool]) -> Vec<usize> {
    let rank = |e: usize| match edges[e].kind {
        EdgeKind::Closure => 2,
        _ if weak[e] => 1,
        _ => 0,
    };
    let mut order: Vec<usize> = (0..edges.len()).collect();
    order.sort_by(|&a, &b| {
        rank(a)
            .cmp(&rank(b))
            .then((support[b] > 0).cmp(&(support[a] > 0)))
            .then(edges[b].weight.total_cmp(&edges[a].weight))
            .then(a.cmp(&b))
    });
    order
}

/// An edge that is not even considered at its turn, with its status and reason: a tentative
/// edge without support, a weak one that would join two components, a loop closure between
/// components.
fn skipped(
    edge: &EdgeIn,
    support: usize,
    weak: bool,
    comps: &Components,
    s: usize,
    t: usize,
    cfg: &GraphOptions,
) -> Option<(EdgeStatus, String)> {
    if edge.kind == EdgeKind::Tentative && support == 0 {
        return Some((
            EdgeStatus::Unconfirmed,
            "tentative, and no consistent triangle supports it".into(),
        ));
    }
    if weak && !comps.same(s, t) {
        return Some((
            EdgeStatus::Unconfirmed,
            format!(
                "tentative, and its {support} consistent triangle(s) are not independent \
                 evidence enough to join two components (graph.tentative_join_triangles = {}, \
                 or one with graph.tentative_join_accepted_sides = {} accepted other edges)",
                cfg.tentative_join_triangles, cfg.tentative_join_accepted_sides
            ),
        ));
    }
    if edge.kind == EdgeKind::Closure && !comps.same(s, t) {
        return Some((
            EdgeStatus::Rejected,
            "a loop closure only tightens a component, and its maps are in different \
             components"
                .into(),
        ));
    }
    None
}

/// The strongest registration that contradicts a join (step 2 of the module docs).
struct Conflict<'a> {
    reg: Reg,
    edge: &'a EdgeIn,
    residual: Residual,
    /// The strongest agreeing weight, the joining edge's own included.
    agreeing: f64,
}

impl Conflict<'_> {
    /// The refused join's reason.
    fn reason(&self, cfg: &GraphOptions) -> String {
        format!(
            "registration {} (weight {:.3}) between the same two components places them \
             {:.1}° / {:.3} apart from this one, and the strongest agreeing weight is \
             {:.3} (graph.max_conflict_ratio = {})",
            self.edge.registration_id,
            self.edge.weight,
            self.residual.rotation_deg,
            self.residual.translation,
            self.agreeing,
            cfg.max_conflict_ratio
        )
    }

    /// The veto of the contradicting edge, refused in turn when its turn comes.
    fn veto(&self, joining: &EdgeIn, cfg: &GraphOptions) -> String {
        format!(
            "contradicts registration {} (weight {:.3}) between the same two components by \
             {:.1}° / {:.3}: an ambiguous placement (graph.max_conflict_ratio = {})",
            joining.registration_id,
            joining.weight,
            self.residual.rotation_deg,
            self.residual.translation,
            cfg.max_conflict_ratio
        )
    }
}

/// Step 2 of the module docs: whether the registrations between the components of `s` and
/// `t` contradict joining them through edge `e`; the refusing conflict, or `None` to join.
fn join_conflict<'a>(
    comps: &Components,
    regs: &Registrations<'a>,
    nodes: &[NodeIn],
    e: usize,
    s: usize,
    t: usize,
    cfg: &GraphOptions,
) -> Option<Conflict<'a>> {
    let edge = &regs.edges[e];
    let (cs, ct) = (comps.comp[s], comps.comp[t]);
    let pose = &comps.pose;
    let joined = pose[t] * edge.target_from_source * pose[s].inverse(); // root_t_from_root_s
    let at_s = |x: &Sim3| *x * pose[s];
    let (small, other) = if comps.source_moves(s, t) {
        (cs, ct)
    } else {
        (ct, cs)
    };
    let mut agreeing = edge.weight;
    let mut conflict: Option<(Reg, &'a EdgeIn, Residual)> = None;
    for &m in &comps.members[small] {
        for &r in &regs.incident[m] {
            if r == Reg::Edge(e) {
                continue;
            }
            let (other_reg, Some((a, b))) = regs.get(r) else {
                continue;
            };
            // Each registration is seen once: from its end in the smaller component.
            let far = if a == m { b } else { a };
            if comps.comp[far] != other {
                continue;
            }
            let b_from_a = pose[b] * other_reg.target_from_source * pose[a].inverse();
            let implied = if comps.comp[a] == cs {
                b_from_a
            } else {
                b_from_a.inverse()
            };
            let d = residual(
                &at_s(&implied),
                &at_s(&joined),
                &nodes[s].centroid,
                nodes[s].radius,
            );
            if cfg.agree(&d) {
                agreeing = agreeing.max(other_reg.weight);
            } else if conflict.is_none_or(|(_, c, _)| other_reg.weight > c.weight) {
                conflict = Some((r, other_reg, d));
            }
        }
    }
    conflict
        .filter(|(_, c, _)| c.weight > cfg.max_conflict_ratio * agreeing)
        .map(|(reg, edge, residual)| Conflict {
            reg,
            edge,
            residual,
            agreeing,
        })
}

/// Step 3 of the module docs: an edge inside a component is a loop edge when it agrees with
/// the component's poses, else rejected.
fn cycle_verdict(
    pose: &[Sim3],
    nodes: &[NodeIn],
    edge: &EdgeIn,
    support: usize,
    s: usize,
    t: usize,
    cfg: &GraphOptions,
) -> (EdgeStatus, String) {
    let r = edge_residual(pose, nodes, s, t, &edge.target_from_source);
    if cfg.agree(&r) {
        let why = if edge.kind == EdgeKind::Closure {
            "a loop closure that agrees with its component's poses".to_string()
        } else {
            format!("closes a consistent cycle ({support} consistent triangle(s))")
        };
        return (EdgeStatus::Loop, why);
    }
    let why = format!(
        "contradicts its component's poses by {:.2}°, translation {:.3}, log scale {:.3} \
         (graph.max_cycle_*: {}°, {}, {}, times graph.conflict_tolerance = {})",
        r.rotation_deg,
        r.translation,
        r.log_scale,
        cfg.max_cycle_rotation_deg,
        cfg.max_cycle_translation,
        cfg.max_cycle_log_scale,
        cfg.conflict_tolerance
    );
    (EdgeStatus::Rejected, why)
}

/// Every edge's status and reason (rejected as unusable until decided).
struct Decisions {
    status: Vec<EdgeStatus>,
    reason: Vec<String>,
}

impl Decisions {
    fn new(edges: usize) -> Self {
        Self {
            status: vec![EdgeStatus::Rejected; edges],
            reason: vec![String::from(UNUSABLE); edges],
        }
    }

    fn set(&mut self, e: usize, status: EdgeStatus, reason: String) {
        self.status[e] = status;
        self.reason[e] = reason;
    }
}

/// One output component: its anchor, its maps (oldest first) and whether it was averaged.
type Component = (usize, Vec<usize>, bool);

/// Step 4 of the module docs: each component anchored at its oldest map, and averaged (with
/// edge switching) when it has loop edges. Components come out oldest anchor first.
fn anchor_and_average(
    comps: &mut Components,
    nodes: &[NodeIn],
    edges: &[EdgeIn],
    ends: &[Option<(usize, usize)>],
    decided: &mut Decisions,
    cfg: &GraphOptions,
) -> Vec<Component> {
    // Each usable edge under its source's component label, in edge order: one pass over the
    // edges, not one per component.
    let mut by_label: Vec<Vec<usize>> = vec![Vec::new(); comps.members.len()];
    for (e, end) in ends.iter().enumerate() {
        if let Some((s, _)) = end {
            by_label[comps.comp[*s]].push(e);
        }
    }
    let mut components = Vec::new();
    for (label, in_component) in by_label.iter().enumerate() {
        let mut m = comps.members[label].clone();
        if m.is_empty() {
            continue;
        }
        m.sort_by_key(|&i| (nodes[i].seq, i));
        let anchor = m[0];
        let anchor_inv = comps.pose[anchor].inverse();
        for &i in &m {
            comps.pose[i] = anchor_inv * comps.pose[i];
        }
        comps.pose[anchor] = Sim3::identity();
        let has_loop = in_component
            .iter()
            .any(|&e| decided.status[e] == EdgeStatus::Loop);
        if has_loop {
            average_with_switching(
                &mut comps.pose,
                &m,
                anchor,
                in_component,
                nodes,
                edges,
                ends,
                decided,
                cfg,
            );
        }
        components.push((anchor, m, has_loop));
    }
    components.sort_by_key(|(a, _, _)| (nodes[*a].seq, *a));
    components
}

/// Averages one component's poses, then switches off the loop edges (among `candidates`)
/// that the averaged poses contradict and averages again from the spanning-tree poses, at
/// most [`SWITCHING_ROUNDS`] times.
#[allow(clippy::too_many_arguments)]
fn average_with_switching(
    pose: &mut [Sim3],
    members: &[usize],
    anchor: usize,
    candidates: &[usize],
    nodes: &[NodeIn],
    edges: &[EdgeIn],
    ends: &[Option<(usize, usize)>],
    decided: &mut Decisions,
    cfg: &GraphOptions,
) {
    let tree_pose = pose.to_vec();
    for _ in 0..SWITCHING_ROUNDS {
        average(
            pose,
            members,
            anchor,
            edges,
            ends,
            &decided.status,
            nodes,
            cfg,
        );
        let mut switched = false;
        for &e in candidates {
            let Some((s, t)) = ends[e] else { continue };
            if decided.status[e] != EdgeStatus::Loop {
                continue;
            }
            let r = edge_residual(pose, nodes, s, t, &edges[e].target_from_source);
            if !cfg.consistent(&r) {
                let why = format!(
                    "{SWITCHED_OFF}: closed a consistent cycle, but after pose-graph averaging \
                     it disagrees with the poses by {:.2}°, translation {:.3}, log scale {:.3} \
                     (graph.max_cycle_*: {}°, {}, {})",
                    r.rotation_deg,
                    r.translation,
                    r.log_scale,
                    cfg.max_cycle_rotation_deg,
                    cfg.max_cycle_translation,
                    cfg.max_cycle_log_scale
                );
                decided.set(e, EdgeStatus::Rejected, why);
                switched = true;
            }
        }
        if !switched {
            break;
        }
        for &i in members {
            pose[i] = tree_pose[i];
        }
    }
}

/// The graph [`build`] returns, from the final poses, components and decisions.
fn output(
    nodes: &[NodeIn],
    edges: &[EdgeIn],
    ends: &[Option<(usize, usize)>],
    pose: &[Sim3],
    components: &[Component],
    decided: Decisions,
    support: &[usize],
) -> MapGraph {
    let mut comp_id = vec![String::new(); nodes.len()];
    for (anchor, m, _) in components {
        for &i in m {
            comp_id[i] = nodes[*anchor].map_id.clone();
        }
    }
    let Decisions { status, reason } = decided;
    let edges_out = edges
        .iter()
        .zip(status.into_iter().zip(reason))
        .enumerate()
        .map(|(e, (edge, (status, reason)))| EdgeOut {
            residual: ends[e]
                .map(|(s, t)| edge_residual(pose, nodes, s, t, &edge.target_from_source))
                .unwrap_or_default(),
            edge: edge.clone(),
            status,
            support: support[e],
            reason,
        })
        .collect();
    MapGraph {
        nodes: nodes
            .iter()
            .enumerate()
            .map(|(i, nd)| NodeOut {
                map_id: nd.map_id.clone(),
                name: nd.name.clone(),
                component_id: comp_id[i].clone(),
                component_from_map: pose[i],
            })
            .collect(),
        edges: edges_out,
        components: components
            .iter()
            .map(|(anchor, m, averaged)| ComponentOut {
                id: nodes[*anchor].map_id.clone(),
                anchor_map_id: nodes[*anchor].map_id.clone(),
                map_ids: m.iter().map(|&i| nodes[i].map_id.clone()).collect(),
                averaged: *averaged,
            })
            .collect(),
    }
}

/// A registration given to [`build`]: an input edge or an evidence registration, by index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Reg {
    Edge(usize),
    Evidence(usize),
}

/// The reason given for an edge [`usable_ends`] cannot use.
pub(crate) const UNUSABLE: &str = "unusable: unknown map, invalid transform or weight";

/// The (source, target) node indices of every usable edge: both maps known and distinct, a
/// valid transform, a positive weight; `None` for the others (reported as rejected).
pub(crate) fn usable_ends(
    index: &BTreeMap<&str, usize>,
    edges: &[EdgeIn],
) -> Vec<Option<(usize, usize)>> {
    edges
        .iter()
        .map(|edge| {
            let s = *index.get(edge.source.as_str())?;
            let t = *index.get(edge.target.as_str())?;
            let usable = s != t && edge.target_from_source.is_valid() && edge.weight > 0.0;
            usable.then_some((s, t))
        })
        .collect()
}

/// The consistent triangles through one edge (step 0 of the module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Support {
    /// Third maps through which two other edges form a consistent triangle with it.
    triangles: usize,
    /// The most accepted registrations ([`EdgeKind::Registration`]) among the other two
    /// edges of one of those triangles (0–2).
    accepted_sides: usize,
}

impl Support {
    /// Evidence enough for a tentative edge to join two components (step 0 of the module
    /// docs): `tentative_join_triangles` triangles (different third maps: they share no
    /// edge), or one with `tentative_join_accepted_sides` accepted other edges.
    fn independent(&self, cfg: &GraphOptions) -> bool {
        self.triangles >= cfg.tentative_join_triangles
            || (self.triangles > 0 && self.accepted_sides >= cfg.tentative_join_accepted_sides)
    }
}

/// For every edge, its consistent triangles ([`Support`]; step 0 of the module docs).
/// Unusable edges (`ends[e]` `None`) have none.
fn cycle_support(
    nodes: &[NodeIn],
    ends: &[Option<(usize, usize)>],
    edges: &[EdgeIn],
    cfg: &GraphOptions,
) -> Vec<Support> {
    // b_from_a for every usable edge, both directions, by ordered pair.
    let mut between: BTreeMap<(usize, usize), Vec<(usize, Sim3)>> = BTreeMap::new();
    for (e, edge) in edges.iter().enumerate() {
        let Some((s, t)) = ends[e] else { continue };
        let t_from_s = edge.target_from_source;
        between.entry((s, t)).or_default().push((e, t_from_s));
        between
            .entry((t, s))
            .or_default()
            .push((e, t_from_s.inverse()));
    }
    let mut neighbours: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &(a, b) in between.keys() {
        neighbours.entry(a).or_default().push(b);
    }
    let accepted = |e: usize| edges[e].kind == EdgeKind::Registration;
    ends.iter()
        .enumerate()
        .map(|(e, ends)| {
            let Some((s, t)) = *ends else {
                return Support::default();
            };
            let direct = edges[e].target_from_source;
            let thirds = neighbours.get(&s).map_or(&[][..], Vec::as_slice);
            let mut support = Support::default();
            for &c in thirds.iter().filter(|&&c| c != t) {
                let (Some(c_from_s), Some(t_from_c)) = (between.get(&(s, c)), between.get(&(c, t)))
                else {
                    continue;
                };
                // Whether some consistent pair closes the triangle, and the most accepted
                // registrations among such a pair.
                let mut found: Option<usize> = None;
                for (x, a) in c_from_s.iter().filter(|(x, _)| *x != e) {
                    for (y, b) in t_from_c.iter().filter(|(y, _)| *y != e) {
                        let r = residual(&(*b * *a), &direct, &nodes[s].centroid, nodes[s].radius);
                        if cfg.consistent(&r) {
                            let sides = usize::from(accepted(*x)) + usize::from(accepted(*y));
                            found = Some(found.map_or(sides, |f| f.max(sides)));
                        }
                    }
                }
                if let Some(sides) = found {
                    support.triangles += 1;
                    support.accepted_sides = support.accepted_sides.max(sides);
                }
            }
            support
        })
        .collect()
}

/// Gauss–Seidel Sim(3) averaging of the poses of `members` over the kept edges, anchor fixed.
#[allow(clippy::too_many_arguments)]
fn average(
    pose: &mut [Sim3],
    members: &[usize],
    anchor: usize,
    edges: &[EdgeIn],
    ends: &[Option<(usize, usize)>],
    status: &[EdgeStatus],
    nodes: &[NodeIn],
    cfg: &GraphOptions,
) {
    let _span = tracing::debug_span!("pose_graph_averaging", maps = members.len()).entered();
    let kept: Vec<(usize, usize, Sim3, f64)> = (0..edges.len())
        .filter(|&e| status[e].used())
        .filter_map(|e| ends[e].map(|(s, t)| (s, t, edges[e].target_from_source, edges[e].weight)))
        .filter(|(s, _, _, _)| members.contains(s))
        .collect();
    for _ in 0..cfg.averaging_iterations {
        let mut change: f64 = 0.0;
        for &i in members {
            if i == anchor {
                continue;
            }
            let preds: Vec<(Sim3, f64)> = kept
                .iter()
                .filter_map(|&(s, t, t_from_s, w)| {
                    let predicted = if s == i {
                        pose[t] * t_from_s
                    } else if t == i {
                        pose[s] * t_from_s.inverse()
                    } else {
                        return None;
                    };
                    let r = residual(&predicted, &pose[i], &nodes[i].centroid, nodes[i].radius);
                    Some((predicted, w * cfg.robust_factor(&r)))
                })
                .collect();
            if let Some(new) = mean_sim3(&preds, &nodes[i].centroid) {
                if new.is_valid() {
                    let r = residual(&new, &pose[i], &nodes[i].centroid, nodes[i].radius);
                    change = change.max(r.translation).max(r.rotation_deg.to_radians());
                    pose[i] = new;
                }
            }
        }
        if change < 1e-10 {
            break;
        }
    }
}

#[cfg(test)]
mod tests;
