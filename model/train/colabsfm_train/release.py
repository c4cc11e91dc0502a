"""Records a model's held-out benchmark in its manifest and decides ``default_method``.

    python -m colabsfm_train.release --manifest ../weights/refine-roitr-v1.json \\
        --network target/bench/network.json --fpfh target/bench/fpfh.json \\
        [--hybrid target/bench/hybrid.json] [--open3d target/bench/open3d-scored.json] \\
        --command "…how the files were made…"

The inputs are ``colabsfm bench --json-out`` files of one ``benchmarks/compare.sh`` run on pairs
from scenes the model was not trained on. The manifest gains a ``benchmark`` section (RR, IR,
FMR, median errors and ms per pair of every method, per mode, mean over the runs) and
``default_method``, what the Rust registrar's ``auto`` method runs (see :func:`decide`).
Graph files and hashes are untouched.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def overall(path: Path) -> dict:
    """``{mode: summary + ms}`` of the "all" rows of a bench JSON file, and its method label."""
    doc = json.loads(path.read_text())
    rows = {}
    for r in doc["mean"]:
        if r["scene"] == "all":
            s = dict(r["summary"])
            s["mean_ms_per_pair"] = r["mean_ms_per_pair"]
            rows[r["mode"]] = s
    return {"method": doc["method"], "runs": len(doc["runs"]), "modes": rows}


#: Methods ``auto`` may stand for, cheapest first (a tie in RR goes to the cheaper one).
CHOICES = ("fpfh", "network", "hybrid")


def rr(result: dict, mode: str) -> float:
    return result["modes"].get(mode, {}).get("registration_recall", 0.0)


def decide(results: dict[str, dict]) -> tuple[str, str]:
    """``default_method`` and why, from ``{method: overall(...)}`` (fpfh required; network and
    hybrid optional): a learned method qualifies when its RR is at least fpfh's in both SE(3)
    and Sim(3); among fpfh and the qualifying ones the highest mean RR over the two modes wins,
    ties going to the cheaper method (the order of :data:`CHOICES`)."""
    fpfh = results["fpfh"]
    best, best_rr, notes = "fpfh", (rr(fpfh, "se3") + rr(fpfh, "sim3")) / 2, []
    for method in CHOICES[1:]:
        if method not in results:
            continue
        r = results[method]
        worse = [f"{mode} RR {100 * rr(r, mode):.1f} % < fpfh {100 * rr(fpfh, mode):.1f} %"
                 for mode in ("se3", "sim3") if rr(r, mode) < rr(fpfh, mode)]
        if worse:
            notes.append(f"{method} below fpfh: " + "; ".join(worse))
            continue
        mean = (rr(r, "se3") + rr(r, "sim3")) / 2
        if mean > best_rr:
            best, best_rr = method, mean
    summary = ", ".join(f"{m} RR {100 * rr(r, 'se3'):.1f} / {100 * rr(r, 'sim3'):.1f} %"
                        for m, r in results.items() if m in CHOICES)
    why = f"held-out SE(3) / Sim(3): {summary}; {best} has the best mean RR among fpfh and " \
          "the methods at least as good as fpfh in both modes"
    if notes:
        why += " (" + "; ".join(notes) + ")"
    return best, why


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--network", type=Path, required=True)
    p.add_argument("--fpfh", type=Path, required=True)
    p.add_argument("--hybrid", type=Path, help="bench JSON of method hybrid")
    p.add_argument("--open3d", type=Path)
    p.add_argument("--command", default="", help="the command that produced the bench files")
    args = p.parse_args(argv)
    manifest = json.loads(args.manifest.read_text())
    network, fpfh = overall(args.network), overall(args.fpfh)
    methods = {"network": network, "fpfh": fpfh}
    if args.hybrid:
        methods["hybrid"] = overall(args.hybrid)
    if args.open3d:
        methods["open3d"] = overall(args.open3d)
    default, why = decide(methods)
    manifest["benchmark"] = {"command": args.command, "methods": methods, "decision": why}
    manifest.pop("use_as_default", None)
    manifest["default_method"] = default
    args.manifest.write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"default_method = {default}: {why}")


if __name__ == "__main__":
    main()
