#!/usr/bin/env python3
"""Which registration evidence tells right merge registrations from wrong ones.

Reads the JSON lines that `colabsfm bench fleet --edges-out FILE` writes (one per registration,
with `right` = relative pose within 5° / 0.05 of the truth) and, for every candidate score,
prints the precision and recall of its best thresholds and draws the precision–recall curves.

    python3 benchmarks/fleet_confidence.py EDGES.jsonl [...] --png target/fleet-pr.png

Needs matplotlib only for --png. Scores (higher = more confident):
  inliers, inlier_ratio, fitness, overlap (the gate's estimate),
  visibility = 1 - violation (free-space consistency, both ways),
  score = the two-way overlap score of the transform (the gate's merge.min_score),
  agreement = -(rotation between the two matchers' estimates, degrees; hybrid only),
  combined = visibility * score.
The chosen operating point (--min-score, default 0.6) is marked on the score curve.
"""

import argparse
import json
import sys


def load(paths):
    rows = []
    for p in paths:
        with open(p) as f:
            rows.extend(json.loads(line) for line in f if line.strip())
    return [r for r in rows if r["found"]]


def scores(r):
    score = r.get("score", max(r["scores"]) if r.get("scores") else 0.0)
    vis = 1.0 - r["violation"]
    agree = -r["agreement"][0] if r.get("agreement") else -180.0
    return {
        "inliers": float(r["inliers"]),
        "inlier_ratio": r["inlier_ratio"],
        "fitness": r["fitness"],
        "overlap": r["overlap"],
        "visibility": vis,
        "score": score,
        "agreement": agree,
        "combined": vis * score,
    }


def curve_of(points):
    """(threshold, precision, recall) at every distinct threshold, descending, of
    (value, right) pairs."""
    points = list(points)
    pos = sum(bool(right) for _, right in points)
    pts = sorted(((float(v), bool(right)) for v, right in points), reverse=True)
    out, tp, fp = [], 0, 0
    for i, (s, right) in enumerate(pts):
        tp += right
        fp += not right
        if i + 1 < len(pts) and pts[i + 1][0] == s:
            continue
        out.append((s, tp / (tp + fp), tp / pos if pos else 0.0))
    return out


def curve(rows, name):
    """(threshold, precision, recall) of the score `name` over registrations."""
    return curve_of([(scores(r)[name], r["right"]) for r in rows])


def plot_pr(curves, point, label, title, png):
    """Draws the precision-recall `curves` (name -> curve), marks `point` (precision, recall)
    with `label`, and writes `png`. Needs matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for name, c in curves.items():
        ax.plot([rc for _, _, rc in c], [pr for _, pr, _ in c], label=name)
    ax.plot([point[1]], [point[0]], "ko")
    ax.annotate(label, (point[1], point[0]), textcoords="offset points", xytext=(-6, -14), ha="right",
                fontsize=8)
    ax.set_xlabel("recall (right registrations accepted)")
    ax.set_ylabel("precision")
    ax.set_ylim(0, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    print(f"wrote {png}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("edges", nargs="+")
    ap.add_argument("--png")
    ap.add_argument("--min-score", type=float, default=0.6)
    args = ap.parse_args()
    rows = load(args.edges)
    pos = sum(r["right"] for r in rows)
    print(f"{len(rows)} registrations with a transform, {pos} right, {len(rows) - pos} wrong")
    names = list(scores(rows[0]).keys()) if rows else []
    curves = {}
    for name in names:
        c = curve(rows, name)
        curves[name] = c
        # Highest recall at precision 1, and at >= 0.95.
        best = {p: max((rc for _, pr, rc in c if pr >= p), default=0.0) for p in (1.0, 0.95)}
        th1 = min((t for t, pr, rc in c if pr >= 1.0 and rc == best[1.0]), default=None)
        print(f"{name:>12}: recall at precision 1.00 {best[1.0]:.3f} (threshold {th1}), "
              f"at >= 0.95 {best[0.95]:.3f}")
    sel = [r for r in rows if scores(r)["score"] >= args.min_score]
    tp = sum(r["right"] for r in sel)
    op = (tp / len(sel) if sel else 1.0, tp / pos if pos else 0.0)
    print(f"operating point score >= {args.min_score}: precision {op[0]:.3f}, recall {op[1]:.3f} "
          f"({tp} right, {len(sel) - tp} wrong)")
    if args.png:
        plot_pr(curves, op, f"merge.min_score = {args.min_score}",
                f"merge registrations: {pos} right of {len(rows)}", args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
