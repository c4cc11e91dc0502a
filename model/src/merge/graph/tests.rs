//! Tests of [`super`] (`graph.rs`), kept apart so that the module reads as its code.

use super::*;
use nalgebra::Rotation3;

/// Joining moves the smaller component into the larger one's frame, and every pose stays
/// consistent with the joining edges: `P_t · t_from_s = P_s`.
#[test]
fn components_join_the_smaller_into_the_larger_frame() {
    let turn = |z: f64, x: f64| {
        Sim3::new(
            1.5,
            Rotation3::from_euler_angles(0.0, 0.0, z),
            Vector3::new(x, 1.0, 0.0),
        )
    };
    let mut c = Components::new(4);
    assert!(!c.same(0, 1));
    let t1_from_0 = turn(0.3, 2.0);
    c.join(0, 1, &t1_from_0);
    assert!(c.same(0, 1) && !c.same(1, 2));
    let t2_from_3 = turn(-0.7, -1.0);
    c.join(3, 2, &t2_from_3);
    // Two of two: the source side (0, 1) is the one moved (ties move the source).
    let t3_from_1 = turn(1.1, 0.5);
    assert!(c.source_moves(1, 3));
    c.join(1, 3, &t3_from_1);
    assert!((0..4).all(|i| c.same(0, i)));
    assert_eq!(c.members.iter().filter(|m| !m.is_empty()).count(), 1);
    for (s, t, t_from_s) in [(0, 1, t1_from_0), (3, 2, t2_from_3), (1, 3, t3_from_1)] {
        let r = residual(&(c.pose[t] * t_from_s), &c.pose[s], &Point3::origin(), 1.0);
        assert!(
            r.rotation_deg < 1e-9 && r.translation < 1e-9,
            "{s}->{t}: {r:?}"
        );
    }
}

/// Weak tentative edges come after the registrations, loop closures last; within a rank
/// supported edges first, then heavier, then older.
#[test]
fn the_join_order_ranks_kind_support_weight_then_age() {
    let edge = |kind, weight| EdgeIn {
        kind,
        ..edge("r", "a", "b", Sim3::identity(), weight)
    };
    let edges = [
        edge(EdgeKind::Closure, 0.99),
        edge(EdgeKind::Registration, 0.5),
        edge(EdgeKind::Tentative, 0.9),
        edge(EdgeKind::Registration, 0.9),
        edge(EdgeKind::Registration, 0.2),
    ];
    let support = [0, 0, 1, 0, 1];
    let weak = [false, false, true, false, false];
    assert_eq!(join_order(&edges, &support, &weak), vec![4, 3, 1, 2, 0]);
}

/// A generated fleet with both traps of the module docs: place B's one map is registered
/// onto place A by two wrong but mutually consistent tentative edges (a fooling triangle
/// with one accepted side) and a third, inconsistent one; place D's map onto place C by two
/// accepted edges that contradict each other. Every place stays its own component, and
/// the maps of one place keep their true relative poses.
#[test]
fn a_fooling_triangle_and_a_contradicted_join_keep_four_places_apart() {
    let names = ["a1", "a2", "a3", "b1", "c1", "c2", "d1"];
    let place = [0, 0, 0, 1, 2, 2, 3];
    let world: Vec<Sim3> = (0..names.len())
        .map(|i| {
            let f = i as f64;
            Sim3::new(
                1.0 + 0.1 * f,
                Rotation3::from_euler_angles(0.3 * f, -0.2 * f, 0.7 * f),
                Vector3::new(f, -f, 2.0),
            )
        })
        .collect();
    let truth = |s: usize, t: usize| world[t].inverse() * world[s];
    // As if map t stood at `wrong · world[t]`: consistent among themselves, all wrong.
    let fooled = |wrong: Sim3, s: usize, t: usize| (wrong * world[t]).inverse() * world[s];
    let w1 = Sim3::new(
        1.3,
        Rotation3::from_euler_angles(1.0, 0.5, -2.0),
        Vector3::new(4.0, 1.0, -3.0),
    );
    let w2 = Sim3::new(
        0.8,
        Rotation3::from_euler_angles(-0.4, 1.2, 0.9),
        Vector3::new(-2.0, 5.0, 1.0),
    );
    let nodes: Vec<NodeIn> = names
        .iter()
        .enumerate()
        .map(|(i, n)| node(n, i as i64))
        .collect();
    let edges = vec![
        edge("a12", "a1", "a2", truth(0, 1), 0.99),
        edge("a23", "a2", "a3", truth(1, 2), 0.99),
        edge("a13", "a1", "a3", truth(0, 2), 0.99),
        tentative(edge("a1b", "a1", "b1", fooled(w1, 0, 3), 0.5)),
        tentative(edge("a2b", "a2", "b1", fooled(w1, 1, 3), 0.5)),
        tentative(edge("a3b", "a3", "b1", fooled(w2, 2, 3), 0.5)),
        edge("c12", "c1", "c2", truth(4, 5), 0.99),
        edge("c1d", "c1", "d1", fooled(w1, 4, 6), 0.97),
        edge("c2d", "c2", "d1", fooled(w2, 5, 6), 0.97),
    ];
    let g = build(&nodes, &edges, &[], &GraphOptions::default());
    let component = |m: &str| g.node(m).map(|n| n.component_id.clone());
    for (i, a) in names.iter().enumerate() {
        for (j, b) in names.iter().enumerate() {
            assert_eq!(
                component(a) == component(b),
                place[i] == place[j],
                "{a} and {b}: {:#?}",
                g.edges
            );
        }
    }
    for (s, t) in [(0, 1), (1, 2), (0, 2), (4, 5)] {
        let (ps, pt) = (
            g.node(names[s]).unwrap().component_from_map,
            g.node(names[t]).unwrap().component_from_map,
        );
        let r = residual(&(pt * truth(s, t)), &ps, &Point3::origin(), 1.0);
        assert!(
            r.rotation_deg < 1e-6 && r.translation < 1e-6,
            "{s}->{t}: {r:?}"
        );
    }
    let status = |id: &str| {
        g.edges
            .iter()
            .find(|e| e.edge.registration_id == id)
            .map(|e| e.status)
    };
    assert_eq!(status("a1b"), Some(EdgeStatus::Unconfirmed));
    assert_eq!(status("c1d"), Some(EdgeStatus::Contradicted));
    assert_eq!(status("c2d"), Some(EdgeStatus::Contradicted));
}

/// `max_conflict_ratio` is a strict bound: a contradicting registration that weighs exactly
/// the ratio times the joining one does not refuse the join; a little more does.
#[test]
fn a_conflict_at_the_ratio_does_not_refuse_the_join() {
    let w = truth();
    let nodes = vec![node("a", 0), node("b", 1)];
    let wrong = Sim3::new(
        1.0,
        Rotation3::from_euler_angles(0.0, 0.0, 1.0),
        Vector3::new(3.0, 0.0, 0.0),
    ) * rel(&w, 0, 1);
    let cfg = GraphOptions::default();
    for (conflict, joined) in [(cfg.max_conflict_ratio, true), (0.81, false)] {
        let edges = vec![
            edge("right", "b", "a", rel(&w, 0, 1), 1.0),
            edge("wrong", "b", "a", wrong, conflict),
        ];
        let g = build(&nodes, &edges, &[], &cfg);
        let same = g.node("a").unwrap().component_id == g.node("b").unwrap().component_id;
        assert_eq!(same, joined, "conflict weight {conflict}: {:#?}", g.edges);
    }
}

/// Three tentative registrations that agree with each other make one consistent triangle,
/// but none of its sides is an accepted registration: not independent evidence, so no two of
/// the maps are joined (two wrong registrations of one map onto a repetitive scene agree as
/// easily).
#[test]
fn a_triangle_of_tentative_edges_joins_nothing() {
    let w = truth();
    let nodes = vec![node("a", 0), node("b", 1), node("c", 2)];
    let edges = vec![
        tentative(edge("ba", "b", "a", rel(&w, 0, 1), 0.6)),
        tentative(edge("ca", "c", "a", rel(&w, 0, 2), 0.6)),
        tentative(edge("cb", "c", "b", rel(&w, 1, 2), 0.6)),
    ];
    let g = build(&nodes, &edges, &[], &GraphOptions::default());
    let component = |m: &str| g.node(m).unwrap().component_id.clone();
    assert_ne!(component("a"), component("b"), "{:#?}", g.edges);
    assert_ne!(component("a"), component("c"), "{:#?}", g.edges);
    assert_ne!(component("b"), component("c"), "{:#?}", g.edges);
    for e in &g.edges {
        assert_eq!(e.support, 1, "{e:?}");
        assert_eq!(e.status, EdgeStatus::Unconfirmed, "{e:?}");
    }
}

fn node(id: &str, seq: i64) -> NodeIn {
    NodeIn {
        map_id: id.into(),
        name: id.into(),
        seq,
        centroid: Point3::new(1.0, 2.0, 0.5),
        radius: 2.0,
    }
}

fn edge(id: &str, s: &str, t: &str, x: Sim3, w: f64) -> EdgeIn {
    EdgeIn {
        registration_id: id.into(),
        source: s.into(),
        target: t.into(),
        target_from_source: x,
        weight: w,
        kind: EdgeKind::Registration,
    }
}

fn tentative(e: EdgeIn) -> EdgeIn {
    EdgeIn {
        kind: EdgeKind::Tentative,
        ..e
    }
}

fn closure(e: EdgeIn) -> EdgeIn {
    EdgeIn {
        kind: EdgeKind::Closure,
        ..e
    }
}

fn close(a: &Sim3, b: &Sim3, tol: f64) -> bool {
    (a.matrix() - b.matrix()).abs().max() < tol
}

/// Ground-truth world_from_map poses of three maps.
fn truth() -> [Sim3; 3] {
    [
        Sim3::identity(),
        Sim3::new(
            1.5,
            Rotation3::from_euler_angles(0.2, -0.4, 1.0),
            Vector3::new(3.0, 0.0, -1.0),
        ),
        Sim3::new(
            0.7,
            Rotation3::from_euler_angles(-1.0, 0.3, 0.1),
            Vector3::new(-2.0, 5.0, 1.0),
        ),
    ]
}

fn rel(w: &[Sim3; 3], t: usize, s: usize) -> Sim3 {
    w[t].inverse() * w[s]
}

/// `x` turned by `deg` degrees about the z axis through the maps' common centroid.
fn turned(x: Sim3, deg: f64) -> Sim3 {
    let c = node("x", 0).centroid.coords;
    let r = Rotation3::from_euler_angles(0.0, 0.0, deg.to_radians());
    x * Sim3::new(1.0, r, c - r * c)
}

fn rotation_error_deg(g: &MapGraph, id: &str) -> f64 {
    // The truth of these tests: every map is in the world frame already.
    g.node(id)
        .unwrap()
        .component_from_map
        .rotation
        .angle()
        .to_degrees()
}

/// Maps a, b, c already in one frame, with exact edges b→a (weight 1) and c→a.
fn exact_triangle(ac_weight: f64) -> (Vec<NodeIn>, Vec<EdgeIn>) {
    let exact = Sim3::identity();
    (
        vec![node("a", 1), node("b", 2), node("c", 3)],
        vec![
            edge("ab", "b", "a", exact, 1.0),
            edge("ac", "c", "a", exact, ac_weight),
        ],
    )
}

#[test]
fn robust_averaging_discounts_a_poorly_fitting_loop() {
    let (nodes, mut edges) = exact_triangle(1.0);
    let exact = Sim3::identity();
    for i in 0..3 {
        edges.push(edge(&format!("bc{i}"), "c", "b", exact, 1.0));
    }
    edges.push(edge("off", "c", "b", turned(exact, 4.5), 1.0));
    let plain = GraphOptions {
        robust_scale: 0.0,
        ..GraphOptions::default()
    };
    let g_plain = build(&nodes, &edges, &[], &plain);
    let g_robust = build(&nodes, &edges, &[], &GraphOptions::default());
    for g in [&g_plain, &g_robust] {
        assert!(g.edges.iter().all(|e| e.status.used()), "{:?}", g.edges);
    }
    let (e_plain, e_robust) = (
        rotation_error_deg(&g_plain, "c"),
        rotation_error_deg(&g_robust, "c"),
    );
    assert!(e_plain > 0.3, "{e_plain}");
    assert!(
        e_robust < 0.8 * e_plain,
        "robust {e_robust}, plain {e_plain}"
    );
}

#[test]
fn a_loop_edge_the_averaged_poses_contradict_is_switched_off() {
    let (nodes, mut edges) = exact_triangle(0.9);
    let exact = Sim3::identity();
    // Every loop edge is within 5° of the spanning tree, the last on the other side.
    for i in 0..4 {
        edges.push(edge(
            &format!("minus{i}"),
            "c",
            "b",
            turned(exact, -4.0),
            0.8,
        ));
    }
    edges.push(edge("plus", "c", "b", turned(exact, 4.8), 0.7));
    let g = build(&nodes, &edges, &[], &GraphOptions::default());
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    let mut want = vec![EdgeStatus::Tree, EdgeStatus::Tree];
    want.extend([EdgeStatus::Loop; 4]);
    want.push(EdgeStatus::Rejected);
    assert_eq!(st, want, "{:?}", g.edges);
    let plus = &g.edges[6];
    assert!(plus.reason.starts_with(SWITCHED_OFF), "{}", plus.reason);
    assert!(plus.residual.rotation_deg > 5.0);
    assert!(g.edges[2..6].iter().all(|e| e.residual.rotation_deg <= 5.0));
}

#[test]
fn chain_components_and_anchor() {
    let w = truth();
    let nodes = vec![node("b", 2), node("a", 1), node("c", 3), node("lonely", 4)];
    // a = map 0, b = map 1, c = map 2; edges b->a and c->b.
    let edges = vec![
        edge("r1", "b", "a", rel(&w, 0, 1), 10.0),
        edge("r2", "c", "b", rel(&w, 1, 2), 5.0),
    ];
    let g = build(&nodes, &edges, &[], &GraphOptions::default());
    assert_eq!(g.components.len(), 2);
    assert_eq!(g.components[0].anchor_map_id, "a");
    assert_eq!(g.components[0].map_ids, vec!["a", "b", "c"]);
    assert!(!g.components[0].averaged);
    assert!(close(
        &g.node("a").unwrap().component_from_map,
        &Sim3::identity(),
        1e-12
    ));
    assert!(close(&g.node("b").unwrap().component_from_map, &w[1], 1e-9));
    assert!(close(&g.node("c").unwrap().component_from_map, &w[2], 1e-9));
    assert_eq!(g.node("lonely").unwrap().component_id, "lonely");
    assert!(g.edges.iter().all(|e| e.status == EdgeStatus::Tree));
}

#[test]
fn consistent_cycle_is_averaged_and_inconsistent_edge_rejected() {
    let w = truth();
    let nodes = vec![node("a", 1), node("b", 2), node("c", 3)];
    let noise = |x: Sim3, a: f64| {
        Sim3::new(
            1.0 + a * 0.1,
            Rotation3::from_euler_angles(a, -a, 0.5 * a),
            Vector3::new(a, 0.0, -a),
        ) * x
    };
    let edges = vec![
        edge("ab", "b", "a", noise(rel(&w, 0, 1), 0.004), 10.0),
        edge("bc", "c", "b", noise(rel(&w, 1, 2), -0.003), 9.0),
        edge("ca", "c", "a", noise(rel(&w, 0, 2), 0.002), 8.0),
        // Wrong by 40 degrees: must be rejected by the cycle check.
        edge(
            "bad",
            "c",
            "a",
            Sim3::new(
                1.0,
                Rotation3::from_euler_angles(0.7, 0.0, 0.0),
                Vector3::zeros(),
            ) * rel(&w, 0, 2),
            1.0,
        ),
    ];
    let g = build(&nodes, &edges, &[], &GraphOptions::default());
    assert_eq!(g.components.len(), 1);
    assert!(g.components[0].averaged);
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    assert_eq!(
        st,
        vec![
            EdgeStatus::Tree,
            EdgeStatus::Tree,
            EdgeStatus::Loop,
            EdgeStatus::Rejected
        ]
    );
    // Averaging spreads the loop error: all kept residuals stay small.
    for e in &g.edges[..3] {
        assert!(e.residual.rotation_deg < 1.0, "{:?}", e.residual);
    }
    assert!(g.edges[3].residual.rotation_deg > 30.0);
    let c = g.node("c").unwrap().component_from_map;
    assert!((c.rotation.inverse() * w[2].rotation).angle().to_degrees() < 1.0);
}

#[test]
fn ignores_unknown_and_invalid_edges() {
    let nodes = vec![node("a", 1), node("b", 2)];
    let edges = vec![
        edge("x", "a", "gone", Sim3::identity(), 1.0),
        edge("y", "a", "b", Sim3::from_scale(0.0), 1.0),
    ];
    let g = build(&nodes, &edges, &[], &GraphOptions::default());
    assert_eq!(g.components.len(), 2);
    assert!(g.edges.iter().all(|e| e.status == EdgeStatus::Rejected));
}

/// A wrong edge stronger than each right one does not win against a consistent triangle:
/// supported edges are taken first, a join that a comparable registration contradicts is
/// refused — and so, when its turn comes, is the contradicting registration — so the wrong
/// edge never places a map; the maps it would misplace stay apart instead.
#[test]
fn a_consistent_triangle_outranks_a_stronger_contradicting_edge() {
    let w = truth();
    let nodes = vec![node("a", 1), node("b", 2), node("c", 3)];
    let wrong = Sim3::new(
        1.3,
        Rotation3::from_euler_angles(0.0, 1.2, 0.0),
        Vector3::new(4.0, 0.0, 0.0),
    ) * rel(&w, 0, 1);
    let edges = vec![
        edge("wrong", "b", "a", wrong, 0.9),
        edge("ab", "b", "a", rel(&w, 0, 1), 0.6),
        edge("bc", "c", "b", rel(&w, 1, 2), 0.6),
        edge("ca", "c", "a", rel(&w, 0, 2), 0.6),
    ];
    let g = build(&nodes, &edges, &[], &GraphOptions::default());
    let support: Vec<usize> = g.edges.iter().map(|e| e.support).collect();
    assert_eq!(support, vec![0, 1, 1, 1]);
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    assert_eq!(
        st,
        vec![
            EdgeStatus::Contradicted,
            EdgeStatus::Contradicted,
            EdgeStatus::Tree,
            EdgeStatus::Contradicted
        ]
    );
    assert!(g.edges[0].reason.contains("ab"), "{}", g.edges[0].reason);
    assert!(g.edges[1].reason.contains("wrong"), "{}", g.edges[1].reason);
    // b and c are together at the right relative pose; a stays alone.
    assert_eq!(g.node("a").unwrap().component_id, "a");
    let (b, c) = (g.node("b").unwrap(), g.node("c").unwrap());
    assert_eq!(b.component_id, c.component_id);
    let c_in_b = b.component_from_map.inverse() * c.component_from_map;
    assert!(close(&c_in_b, &rel(&w, 1, 2), 1e-9));
    // Without the contradiction the right edges make one component with loops.
    let g = build(&nodes, &edges[1..], &[], &GraphOptions::default());
    assert!(g.edges.iter().all(|e| e.status.used()));
    assert!(close(&g.node("b").unwrap().component_from_map, &w[1], 1e-9));
}

/// A tentative edge is used only when a consistent triangle supports it, and joins two
/// components only with independent support: two triangles (or one of accepted edges).
#[test]
fn tentative_edges_need_independent_triangles_to_join() {
    let w = truth();
    // e is a second map in a's frame (pose w[0]), so a, b, e are one place.
    let nodes = vec![
        node("a", 1),
        node("b", 2),
        node("c", 3),
        node("d", 4),
        node("e", 5),
    ];
    let edges = vec![
        edge("ab", "b", "a", rel(&w, 0, 1), 5.0),
        edge("eb", "e", "b", rel(&w, 1, 0), 4.0),
        edge("ea", "e", "a", Sim3::identity(), 3.0),
        tentative(edge("bc", "c", "b", rel(&w, 1, 2), 0.5)),
        tentative(edge("ca", "c", "a", rel(&w, 0, 2), 0.5)),
        tentative(edge("ce", "c", "e", rel(&w, 0, 2), 0.5)),
        // d has only one tentative edge: nothing confirms it.
        tentative(edge("da", "d", "a", Sim3::from_scale(2.0), 0.5)),
    ];
    let g = build(&nodes, &edges, &[], &GraphOptions::default());
    let support: Vec<usize> = g.edges.iter().map(|e| e.support).collect();
    assert_eq!(&support[3..6], &[2, 2, 2], "{:?}", g.edges);
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    assert_eq!(
        st,
        vec![
            EdgeStatus::Tree,
            EdgeStatus::Tree,
            EdgeStatus::Loop,
            EdgeStatus::Tree,
            EdgeStatus::Loop,
            EdgeStatus::Loop,
            EdgeStatus::Unconfirmed
        ]
    );
    assert_eq!(g.components.len(), 2);
    assert_eq!(g.node("d").unwrap().component_id, "d");
    assert!(close(&g.node("c").unwrap().component_from_map, &w[2], 1e-9));
    // Without e, c's two tentative edges form one triangle with a tentative side each:
    // not evidence enough to join (the false merge of two places that looks like this).
    let one_triangle = [edges[0].clone(), edges[3].clone(), edges[4].clone()];
    let g = build(&nodes, &one_triangle, &[], &GraphOptions::default());
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    assert_eq!(
        st,
        vec![
            EdgeStatus::Tree,
            EdgeStatus::Unconfirmed,
            EdgeStatus::Unconfirmed
        ]
    );
    assert!(
        g.edges[1].reason.contains("not independent"),
        "{}",
        g.edges[1].reason
    );
    assert_eq!(g.node("c").unwrap().component_id, "c");
    // ... but when c is in the component already, one triangle lets it close a cycle.
    let mut with_ac = one_triangle.to_vec();
    with_ac.push(edge("ca2", "c", "a", rel(&w, 0, 2), 3.0));
    let g = build(&nodes, &with_ac, &[], &GraphOptions::default());
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    assert_eq!(
        st,
        vec![
            EdgeStatus::Tree,
            EdgeStatus::Loop,
            EdgeStatus::Loop,
            EdgeStatus::Tree
        ]
    );
    // Without the right edge b–a, the two tentative ones form no triangle.
    let g = build(&nodes, &edges[3..], &[], &GraphOptions::default());
    assert!(g.edges.iter().all(|e| e.status == EdgeStatus::Unconfirmed));
    assert_eq!(g.components.len(), 5);
}

/// Two registrations of one map onto one component, each 3° off the truth on either side
/// (6° apart: beyond the 5° cycle threshold, within twice it), support each other: the map
/// joins, both are used, and the averaged pose lies between them. 20° apart they are an
/// ambiguous placement and the map stays alone.
#[test]
fn placements_within_twice_the_thresholds_agree_and_are_averaged() {
    let w = truth();
    let nodes = vec![node("a", 1), node("b", 2), node("c", 3)];
    let ab = edge("ab", "b", "a", rel(&w, 0, 1), 0.9);
    let pair = |deg: f64| {
        [
            ab.clone(),
            edge("ca", "c", "a", turned(rel(&w, 0, 2), deg), 0.6),
            edge(
                "cb",
                "c",
                "b",
                rel(&w, 1, 0) * turned(rel(&w, 0, 2), -deg),
                0.58,
            ),
        ]
    };
    let g = build(&nodes, &pair(3.0), &[], &GraphOptions::default());
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    assert_eq!(
        st,
        vec![EdgeStatus::Tree, EdgeStatus::Tree, EdgeStatus::Loop],
        "{:?}",
        g.edges
    );
    assert!(g.components[0].averaged);
    let c = g.node("c").unwrap().component_from_map;
    let err = (c.rotation.inverse() * w[2].rotation).angle().to_degrees();
    assert!(err < 1.0, "averaged between the two: {err}°");
    // Evidence (a rejected registration) 6° away agrees too.
    let [ab2, ca, cb] = pair(3.0);
    let g = build(&nodes, &[ab2, ca], &[cb], &GraphOptions::default());
    assert_eq!(g.edges[1].status, EdgeStatus::Tree, "{}", g.edges[1].reason);
    // 20° apart: an ambiguous placement.
    let g = build(&nodes, &pair(10.0), &[], &GraphOptions::default());
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    assert_eq!(
        st,
        vec![
            EdgeStatus::Tree,
            EdgeStatus::Contradicted,
            EdgeStatus::Contradicted
        ]
    );
    assert_eq!(g.node("c").unwrap().component_id, "c");
    // With the old tolerance (1) the 6° pair is ambiguous as well.
    let strict = GraphOptions {
        conflict_tolerance: 1.0,
        ..GraphOptions::default()
    };
    let g = build(&nodes, &pair(3.0), &[], &strict);
    assert_eq!(g.edges[1].status, EdgeStatus::Contradicted);
}

/// `tentative_join_triangles` 1 restores joins by any one triangle; 0 is invalid.
#[test]
fn tentative_join_triangles_is_the_bar_for_weak_joins() {
    let w = truth();
    let nodes = vec![node("a", 1), node("b", 2), node("c", 3)];
    let edges = [
        edge("ab", "b", "a", rel(&w, 0, 1), 5.0),
        tentative(edge("bc", "c", "b", rel(&w, 1, 2), 0.5)),
        tentative(edge("ca", "c", "a", rel(&w, 0, 2), 0.5)),
    ];
    let one = GraphOptions {
        tentative_join_triangles: 1,
        ..GraphOptions::default()
    };
    let g = build(&nodes, &edges, &[], &one);
    assert_eq!(g.components.len(), 1);
    // One accepted side (a–b) is enough at tentative_join_accepted_sides = 1, not at 2.
    let one_side = GraphOptions {
        tentative_join_accepted_sides: 1,
        ..GraphOptions::default()
    };
    assert_eq!(build(&nodes, &edges, &[], &one_side).components.len(), 1);
    assert_eq!(
        build(&nodes, &edges, &[], &GraphOptions::default())
            .components
            .len(),
        2
    );
    assert!(GraphOptions {
        tentative_join_triangles: 0,
        ..GraphOptions::default()
    }
    .validate()
    .is_err());
}

/// A loop closure tightens a component and nothing else: it joins no components (here
/// b's only registration is gone, as after a deletion), lends no triangle support to the
/// chain it closes, and is rejected when it disagrees with the poses.
#[test]
fn loop_closures_only_close_cycles() {
    let w = truth();
    let nodes = vec![node("a", 1), node("b", 2), node("c", 3)];
    let ab = edge("ab", "b", "a", rel(&w, 0, 1), 5.0);
    let tb = tentative(edge("cb", "c", "b", rel(&w, 1, 2), 0.5));
    let ca = closure(edge("ca", "c", "a", rel(&w, 0, 2), 0.9));
    let g = build(
        &nodes,
        &[ab.clone(), tb.clone(), ca.clone()],
        &[],
        &GraphOptions::default(),
    );
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    // The closure would make a consistent triangle of the tentative c–b; it does not count.
    assert_eq!(
        st,
        vec![
            EdgeStatus::Tree,
            EdgeStatus::Unconfirmed,
            EdgeStatus::Rejected
        ]
    );
    assert!(
        g.edges[2].reason.contains("different components"),
        "{}",
        g.edges[2].reason
    );
    assert_eq!(g.components.len(), 2);
    // With c–b accepted, the closure is a loop edge, taken after it whatever its weight.
    let cb = EdgeIn {
        kind: EdgeKind::Registration,
        ..tb
    };
    let g = build(
        &nodes,
        &[ca.clone(), ab.clone(), cb.clone()],
        &[],
        &GraphOptions::default(),
    );
    let st: Vec<_> = g.edges.iter().map(|e| e.status).collect();
    assert_eq!(
        st,
        vec![EdgeStatus::Loop, EdgeStatus::Tree, EdgeStatus::Tree]
    );
    assert_eq!(g.edges[1].support, 0, "a closure is no triangle support");
    assert!(close(&g.node("c").unwrap().component_from_map, &w[2], 1e-9));
    // A closure 20° off the chain is rejected.
    let off = Sim3::new(
        1.0,
        Rotation3::from_euler_angles(0.35, 0.0, 0.0),
        Vector3::zeros(),
    );
    let bad = closure(edge("ca", "c", "a", off * rel(&w, 0, 2), 0.9));
    let g = build(&nodes, &[ab, cb, bad], &[], &GraphOptions::default());
    assert_eq!(g.edges[2].status, EdgeStatus::Rejected);
    assert!(close(&g.node("c").unwrap().component_from_map, &w[2], 1e-9));
}

/// A map whose registrations place it at two different poses against one component (a
/// symmetric object) joins it only when one pose clearly outweighs the other; rejected
/// registrations count as evidence against a join, never for one.
#[test]
fn a_join_that_registrations_contradict_is_refused() {
    let w = truth();
    let nodes = vec![node("a", 1), node("b", 2), node("c", 3)];
    let flipped = Sim3::new(
        1.0,
        Rotation3::from_euler_angles(0.0, 0.0, std::f64::consts::PI),
        Vector3::zeros(),
    );
    let right_ab = edge("ab", "b", "a", rel(&w, 0, 1), 0.9);
    // c against the a–b component: 0.6 at its true pose (onto a), 0.58 flipped (onto b).
    let right_ca = edge("ca", "c", "a", rel(&w, 0, 2), 0.6);
    let flipped_cb = edge("cb", "c", "b", rel(&w, 1, 2) * flipped, 0.58);
    let g = build(
        &nodes,
        &[right_ab.clone(), right_ca.clone()],
        std::slice::from_ref(&flipped_cb),
        &GraphOptions::default(),
    );
    assert_eq!(g.edges.len(), 2, "evidence is not an output edge");
    assert_eq!(g.edges[0].status, EdgeStatus::Tree);
    assert_eq!(g.edges[1].status, EdgeStatus::Contradicted);
    assert!(g.edges[1].reason.contains("cb"), "{}", g.edges[1].reason);
    assert_eq!(g.components.len(), 2);
    assert_eq!(g.node("c").unwrap().component_id, "c");
    // A weak contradiction (below max_conflict_ratio of the agreeing weight) does not veto.
    let weak_cb = EdgeIn {
        weight: 0.3,
        ..flipped_cb.clone()
    };
    let g = build(
        &nodes,
        &[right_ab.clone(), right_ca.clone()],
        &[weak_cb],
        &GraphOptions::default(),
    );
    assert_eq!(g.edges[1].status, EdgeStatus::Tree);
    assert!(close(&g.node("c").unwrap().component_from_map, &w[2], 1e-9));
    // Evidence that agrees does not make an edge of itself; an agreeing registration raises
    // the agreeing weight above the contradiction.
    let agreeing_cb = edge("cb2", "c", "b", rel(&w, 1, 2), 0.75);
    let g = build(
        &nodes,
        &[right_ab, right_ca],
        &[flipped_cb, agreeing_cb],
        &GraphOptions::default(),
    );
    assert_eq!(g.edges[1].status, EdgeStatus::Tree, "{}", g.edges[1].reason);
    assert_eq!(g.components.len(), 1);
}
