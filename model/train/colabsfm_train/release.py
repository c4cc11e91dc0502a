"""Records a model's held-out benchmark in its manifest and decides ``use_as_default``.

    python -m colabsfm_train.release --manifest ../weights/refine-roitr-v1.json \\
        --network target/bench/network.json --fpfh target/bench/fpfh.json \\
        [--open3d target/bench/open3d-scored.json] --command "…how the files were made…"

The inputs are ``colabsfm bench --json-out`` files of one ``benchmarks/compare.sh`` run on pairs
from scenes the model was not trained on. The manifest gains a ``benchmark`` section (RR, IR,
FMR, median errors and ms per pair of every method, per mode, mean over the runs) and
``use_as_default``: true only when the network's RR is at least FPFH's in both SE(3) and Sim(3)
(the Rust registrar's ``auto`` method follows it). Graph files and hashes are untouched.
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


def decide(network: dict, fpfh: dict) -> tuple[bool, str]:
    """``use_as_default`` and why."""
    worse = []
    for mode in ("se3", "sim3"):
        n = network["modes"].get(mode, {}).get("registration_recall", 0.0)
        f = fpfh["modes"].get(mode, {}).get("registration_recall", 0.0)
        if n < f:
            worse.append(f"{mode} RR {100 * n:.1f} % < fpfh {100 * f:.1f} %")
    if worse:
        return False, "network below fpfh on held-out scenes: " + "; ".join(worse)
    return True, "network RR ≥ fpfh RR in SE(3) and Sim(3) on held-out scenes"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--network", type=Path, required=True)
    p.add_argument("--fpfh", type=Path, required=True)
    p.add_argument("--open3d", type=Path)
    p.add_argument("--command", default="", help="the command that produced the bench files")
    args = p.parse_args(argv)
    manifest = json.loads(args.manifest.read_text())
    network, fpfh = overall(args.network), overall(args.fpfh)
    methods = {"network": network, "fpfh": fpfh}
    if args.open3d:
        methods["open3d"] = overall(args.open3d)
    use, why = decide(network, fpfh)
    manifest["benchmark"] = {"command": args.command, "methods": methods, "decision": why}
    manifest["use_as_default"] = use
    args.manifest.write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"use_as_default = {use}: {why}")


if __name__ == "__main__":
    main()
