#!/usr/bin/env python3
"""Replays the merged-map graph's rules over recorded fleet registrations, for a grid of gate and
graph settings, without registering anything again.

Reads fleets (`colabsfm dataset fleet --out DIR`, for truth.json) and the registrations that
`colabsfm bench fleet --fleet DIR --seeds 1 --edges-out EDGES.jsonl` recorded for them (each with
its transform, score, inliers and whether its pose is right), and prints, for every setting,
how many overlapping pairs (truth overlap >= 0.3) end up connected through right edges only,
how many linked pairs are connected through a wrong edge, and false merges (components
mixing places):

    python3 benchmarks/fleet_policy.py scratch/t1 scratch/t1.jsonl scratch/t2 scratch/t2.jsonl ...

The rules are those of model/src/merge/graph.rs, simplified: a registration is an edge when
its score >= min_score, or >= min_cycle_score with a consistent triangle of such edges (5°,
0.05 in log scale); both need min_inliers. Edges are taken supported first, then by score; a
join is refused when a registration between the two components (any score > 0) disagrees
with it and scores above max_conflict_ratio times the strongest agreeing one, and the
contradicting edge is refused with it. Cycle-closing edges and pose averaging are left out,
and a pair counts as right when a path of right edges joins it, so the figures are for
comparing settings; `colabsfm bench fleet` gives the real ones. Needs numpy.
"""

import argparse
import itertools
import json

import numpy as np


def inverse(t):
    s = np.cbrt(np.linalg.det(t[:3, :3]))
    r = t[:3, :3] / s
    out = np.eye(4)
    out[:3, :3] = r.T / s
    out[:3, 3] = -(r.T / s) @ t[:3, 3]
    return out


def consistent(x, y, rot_deg=5.0, log_scale=0.05):
    d = inverse(y) @ x
    s = np.cbrt(np.linalg.det(d[:3, :3]))
    r = d[:3, :3] / s
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    return angle < rot_deg and abs(np.log(s)) < log_scale


def load(fleet_dir, edges_path):
    with open(f"{fleet_dir}/truth.json") as f:
        truth = json.load(f)
    rows = []
    with open(edges_path) as f:
        for line in f:
            r = json.loads(line)
            if r.get("target_from_source") and r["score"] > 0:
                r["T"] = np.array(r["target_from_source"])
                rows.append(r)
    return truth, rows


def replay(truth, rows, min_score, min_cycle_score, min_inliers, max_conflict_ratio):
    names = [m["name"] for m in truth["maps"]]
    place = {m["name"]: m["place"] for m in truth["maps"]}
    overlapping = [(p["a"], p["b"]) for p in truth["pairs"] if p["overlap"] >= 0.3]
    every = {(r["source"], r["target"]): r for r in rows}
    usable = {
        k: r
        for k, r in every.items()
        if r["score"] >= min_cycle_score and r["inliers"] >= min_inliers
    }

    def between(a, b):
        if (a, b) in usable:
            return usable[(a, b)]["T"]
        if (b, a) in usable:
            return inverse(usable[(b, a)]["T"])
        return None

    candidates = []
    for (s, t), r in usable.items():
        support = 0
        for c in names:
            if c in (s, t):
                continue
            a, b = between(s, c), between(c, t)
            if a is not None and b is not None and consistent(b @ a, r["T"]):
                support += 1
        if r["score"] >= min_score or support > 0:
            candidates.append((support > 0, r["score"], s, t, r))
    candidates.sort(key=lambda c: (-c[0], -c[1]))

    comp = {n: n for n in names}
    members = {n: [n] for n in names}
    pose = {n: np.eye(4) for n in names}
    vetoed = set()
    tree = []
    for _, _, s, t, r in candidates:
        if (s, t) in vetoed or comp[s] == comp[t]:
            continue
        cs, ct = comp[s], comp[t]
        joined = pose[t] @ r["T"] @ inverse(pose[s])
        agreeing, conflict = r["score"], None
        for (a, b), other in every.items():
            if (a, b) == (s, t):
                continue
            if comp[a] == cs and comp[b] == ct:
                implied = pose[b] @ other["T"] @ inverse(pose[a])
            elif comp[a] == ct and comp[b] == cs:
                implied = inverse(pose[b] @ other["T"] @ inverse(pose[a]))
            else:
                continue
            if consistent(implied, joined):
                agreeing = max(agreeing, other["score"])
            elif conflict is None or other["score"] > conflict[0]:
                conflict = (other["score"], (a, b))
        if conflict is not None and conflict[0] > max_conflict_ratio * agreeing:
            vetoed.add(conflict[1])
            continue
        tree.append(r)
        for n in members[cs]:
            pose[n] = joined @ pose[n]
            comp[n] = ct
        members[ct] += members.pop(cs)

    parent = {n: n for n in names}

    def root(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for r in tree:
        if r["right"]:
            parent[root(r["source"])] = root(r["target"])
    linked = [(a, b) for a, b in itertools.combinations(names, 2) if comp[a] == comp[b]]
    return {
        "right": sum(root(a) == root(b) for a, b in overlapping),
        "overlapping": len(overlapping),
        "wrong": sum(root(a) != root(b) for a, b in linked),
        "linked": len(linked),
        "false_merges": sum(len({place[n] for n in m}) > 1 for m in members.values()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("fleet_and_edges", nargs="+", help="FLEET_DIR EDGES.jsonl, repeated")
    args = ap.parse_args()
    if len(args.fleet_and_edges) % 2:
        ap.error("give FLEET_DIR EDGES.jsonl pairs")
    pairs = args.fleet_and_edges
    fleets = [load(pairs[i], pairs[i + 1]) for i in range(0, len(pairs), 2)]
    print("min_score min_cycle_score min_inliers max_conflict_ratio: right/overlapping, wrong/linked, false merges")
    for min_score in (0.5, 0.55, 0.6):
        for min_cycle in (0.3, 0.35, 0.4, 0.45):
            for inliers in (0, 3, 5, 10):
                for ratio in (0.7, 0.8, 0.9, float("inf")):
                    total = {}
                    for truth, rows in fleets:
                        for k, v in replay(truth, rows, min_score, min_cycle, inliers, ratio).items():
                            total[k] = total.get(k, 0) + v
                    print(
                        f"{min_score:<9} {min_cycle:<15} {inliers:<11} {ratio:<18}: "
                        f"{total['right']}/{total['overlapping']} "
                        f"({100 * total['right'] / max(total['overlapping'], 1):.0f} %), "
                        f"{total['wrong']}/{total['linked']}, {total['false_merges']}"
                    )


if __name__ == "__main__":
    main()
