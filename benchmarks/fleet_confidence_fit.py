#!/usr/bin/env python3
"""Fits the merge confidence: a logistic model over one registration's evidence that predicts
whether its relative pose is right (within 5° / 0.05 of the truth).

Reads the JSON lines of `colabsfm bench fleet --edges-out FILE` (one file per fleet), scores
every registration with a model fitted on the *other* fleets (leave one fleet out), prints the
precision and recall of those held-out predictions next to the two-way overlap score alone,
draws both precision-recall curves, and writes the model fitted on all fleets as the artefact
`model::merge::confidence` reads.

The direction rule: where the registration's two directions agree within `--direction-rule`
(in units of the right-pose tolerance, 5 degrees and 0.05; 0: no rule), its confidence is
raised to the rule's precision on the fitting fleets, `(right + 1) / (agreeing + 2)`. The bound
is fixed, not fitted: 1 means both estimates lie within the tolerance of each other.

    python3 benchmarks/fleet_confidence_fit.py scratch/t?.jsonl --png benchmarks/fleet-confidence-pr.png \
        --out model/weights/merge-confidence.json

Needs numpy and scikit-learn (and matplotlib for --png); the project's tests do not.
"""

import argparse
import datetime
import json
import math
import sys

import numpy as np
from sklearn.linear_model import LogisticRegression

from fleet_confidence import curve_of, plot_pr  # beside this script

# The Rust `Feature` names, in the artefact's order.
FEATURES = [
    "score",
    "tight_score",
    "normal_agreement",
    "residual",
    "visibility",
    "log_inliers",
    "inlier_ratio",
    "fitness",
]


def feature_row(r):
    return [
        r["score"],
        r["tight_score"],
        r["normal_agreement"],
        r["residual"],
        1.0 - r["violation"],
        math.log1p(r["inliers"]),
        r["inlier_ratio"],
        r["fitness"],
    ]


def disagreement(r):
    """The two directions' disagreement (`Agreement::disagreement`), inf when one direction."""
    d = r.get("directions")
    if d is None:
        return math.inf
    return max(d[0] / 5.0, d[1] / 0.05)


def rule_confidence(d, y, bound):
    """The direction rule's smoothed precision on (disagreements d, right y)."""
    agree = d <= bound
    return (int((agree & y).sum()) + 1) / (int(agree.sum()) + 2)


def with_rule(p, d, bound, confidence):
    """Confidences p raised to the rule's `confidence` where the disagreement d is within bound."""
    return np.where(d <= bound, np.maximum(p, confidence), p)


def load(paths):
    fleets = []
    for p in paths:
        with open(p) as f:
            rows = [json.loads(line) for line in f if line.strip()]
        rows = [r for r in rows if r["found"] and r.get("via_component", 0) == 0]
        fleets.append((p, rows))
    return fleets


def fit(x, y, c):
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    model = LogisticRegression(C=c, max_iter=5000)
    model.fit((x - mean) / scale, y)
    return mean, scale, model.coef_[0], float(model.intercept_[0])


def predict(params, x):
    mean, scale, w, b = params
    z = ((x - mean) / scale) @ w + b
    return 1.0 / (1.0 + np.exp(-z))


def curve(values, right):
    """(threshold, precision, recall) at every distinct threshold, descending."""
    return curve_of(zip(values, right))


def at_precision(c, p):
    """Highest recall with precision >= p, and the lowest threshold that reaches it."""
    ok = [(rc, t) for t, pr, rc in c if pr >= p]
    if not ok:
        return 0.0, None
    best = max(rc for rc, _ in ok)
    return best, min(t for rc, t in ok if rc == best)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("edges", nargs="+")
    ap.add_argument("--c", type=float, default=0.1, help="inverse L2 strength")
    ap.add_argument("--png")
    ap.add_argument("--out")
    ap.add_argument("--min-confidence", type=float, default=0.95,
                    help="operating point marked on the held-out curve (merge.min_confidence)")
    ap.add_argument("--name", default="merge-confidence-v1")
    ap.add_argument("--fleets", default="", help="how the fleets were made, for the record")
    ap.add_argument("--direction-rule", type=float, default=1.0,
                    help="agreement bound of the direction rule (0: no rule)")
    ap.add_argument("--test", nargs="*", default=[],
                    help="fleets of unseen scenes, scored by the model fitted on all EDGES "
                         "(their curve joins the PNG; nothing is fitted on them)")
    args = ap.parse_args()
    fleets = load(args.edges)
    xs = [np.array([feature_row(r) for r in rows], dtype=float) for _, rows in fleets]
    ys = [np.array([bool(r["right"]) for r in rows]) for _, rows in fleets]
    ds = [np.array([disagreement(r) for r in rows], dtype=float) for _, rows in fleets]
    bound = args.direction_rule
    held_out, logistic_cv = [], []
    for k in range(len(fleets)):
        x = np.concatenate([xs[j] for j in range(len(fleets)) if j != k])
        y = np.concatenate([ys[j] for j in range(len(fleets)) if j != k])
        d = np.concatenate([ds[j] for j in range(len(fleets)) if j != k])
        p = predict(fit(x, y, args.c), xs[k])
        logistic_cv.append(p)
        if bound > 0:
            p = with_rule(p, ds[k], bound, rule_confidence(d, y, bound))
        held_out.append(p)
    p_cv = np.concatenate(held_out)
    y_all = np.concatenate(ys)
    x_all = np.concatenate(xs)
    d_all = np.concatenate(ds)
    score = x_all[:, 0]
    n, pos = len(y_all), int(y_all.sum())
    print(f"{len(fleets)} fleets, {n} registrations with a transform, {pos} right")
    if bound > 0:
        agree = d_all <= bound
        print(f"direction rule (disagreement <= {bound}): {int(agree.sum())} agree, "
              f"{int((agree & y_all).sum())} right, {int((agree & ~y_all).sum())} wrong; "
              f"smallest disagreement of a wrong registration "
              f"{d_all[~y_all].min() if (~y_all).any() else math.inf:.3f}")
    curves = {"confidence (held-out fleet)": curve(p_cv, y_all), "score": curve(score, y_all)}
    if bound > 0:
        curves["logistic alone (held-out fleet)"] = curve(np.concatenate(logistic_cv), y_all)
    for name, c in curves.items():
        for p in (1.0, 0.95, 0.9):
            rc, t = at_precision(c, p)
            print(f"{name:>28}: precision >= {p:.2f}: recall {rc:.3f} (threshold {t})")
    # Per held-out fleet: how many wrong registrations each threshold lets through.
    for (path, _), p, y in zip(fleets, held_out, ys):
        for t in (0.5, 0.7, 0.9):
            sel = p >= t
            print(f"  {path}: confidence >= {t}: {int((sel & y).sum())} right, "
                  f"{int((sel & ~y).sum())} wrong of {int(y.sum())} right")
    params = fit(x_all, y_all, args.c)
    rule = rule_confidence(d_all, y_all, bound) if bound > 0 else None
    test_record = {}
    if args.test:
        test = load(args.test)
        xt = np.array([feature_row(r) for _, rows in test for r in rows], dtype=float)
        yt = np.array([bool(r["right"]) for _, rows in test for r in rows])
        dt = np.array([disagreement(r) for _, rows in test for r in rows], dtype=float)
        pt = predict(params, xt)
        if rule is not None:
            pt = with_rule(pt, dt, bound, rule)
        curves["confidence (unseen test fleets)"] = curve(pt, yt)
        sel = pt >= args.min_confidence
        print(f"test fleets ({len(test)}): {len(yt)} registrations, {int(yt.sum())} right; "
              f"confidence >= {args.min_confidence}: {int((sel & yt).sum())} right, "
              f"{int((sel & ~yt).sum())} wrong")
        for p in (1.0, 0.95):
            rc, t = at_precision(curves["confidence (unseen test fleets)"], p)
            print(f"  test: precision >= {p:.2f}: recall {rc:.3f} (threshold {t})")
        test_record = {
            "test_fleets": args.test,
            "test_registrations": len(yt),
            "test_right": int(yt.sum()),
            "test_at_min_confidence": {"min_confidence": args.min_confidence,
                                       "right": int((sel & yt).sum()),
                                       "wrong": int((sel & ~yt).sum())},
        }
    for f, w in zip(FEATURES, params[2]):
        print(f"  weight {f:>16}: {w:+.3f}")
    if args.out:
        rc1, t1 = at_precision(curves["confidence (held-out fleet)"], 1.0)
        doc = {
            "name": args.name,
            "kind": "logistic",
            "features": FEATURES,
            "mean": [round(float(v), 6) for v in params[0]],
            "scale": [round(float(v), 6) for v in params[1]],
            "weights": [round(float(v), 6) for v in params[2]],
            "bias": round(params[3], 6),
            **({"agreeing_directions": {
                "max_disagreement": bound,
                "confidence": round(rule, 6),
            }} if bound > 0 else {}),
            "record": {
                "date": datetime.date.today().isoformat(),
                "trained_on": [p for p, _ in fleets],
                "fleets": args.fleets,
                "registrations": n,
                "right": pos,
                "l2_c": args.c,
                "held_out_recall_at_precision_1": round(rc1, 4),
                "held_out_threshold_at_precision_1": t1,
                **test_record,
                "command": "python3 benchmarks/fleet_confidence_fit.py " + " ".join(args.edges)
                + (f" --direction-rule {bound}" if bound != 1.0 else "")
                + (" --test " + " ".join(args.test) if args.test else ""),
            },
        }
        with open(args.out, "w") as f:
            json.dump(doc, f, indent=2)
            f.write("\n")
        print(f"wrote {args.out}")
    if args.png:
        sel = p_cv >= args.min_confidence
        tp = int((sel & y_all).sum())
        op = (tp / int(sel.sum()) if sel.any() else 1.0, tp / pos if pos else 0.0)
        plot_pr(curves, op,
                f"merge.min_confidence = {args.min_confidence}: {tp} right, "
                f"{int(sel.sum()) - tp} wrong",
                f"merge registrations of {len(fleets)} fleets: {pos} right of {n}", args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
