"""Parity fixture for the Rust side: fixed inputs of the three graphs and torch's outputs.

    python -m colabsfm_train.fixture --run runs/main --data /tmp/pairs \\
        --onnx /tmp/colabsfm-export --name refine-roitr-v1 --out /tmp/colabsfm-export/fixture

writes ``OUT/fixture.json`` and one ``.npy`` per distinct tensor (NPY v1, little-endian;
float32 / int64). ``fixture.json`` lists, for each graph call (``encoder_src``, ``encoder_tgt``,
``coarse``, ``fine``), which graph it runs and the file of every input and output, plus the
coarse selection and the final correspondences, the model files' sha256 (the fixture belongs to
exactly those weights) and the tolerance. The command checks the fixture against the ONNX files with ONNX
Runtime (≤ 1e-5) before returning. A Rust test loads the ONNX files through ort, feeds
each call its inputs and compares every output within the tolerance; it can also check its own
coarse selection and correspondence extraction against ``selection`` / ``correspondences``.
The cloud is small (default 192 points, 6 coarse matches) to keep the fixture ~0.4 MB.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from . import data, registration
from .export import load_model, parity, sessions, sha256
from .graphs import GRAPHS, pipeline_arrays

#: Parity tolerance of the Rust test (max absolute difference per output).
RUST_TOLERANCE = 1e-4


def write_fixture(arrays: dict[str, dict[str, np.ndarray]], out: Path, meta: dict) -> dict:
    """Writes the arrays (each distinct content once) and ``fixture.json``; returns the doc."""
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}  # content hash → file name

    def store(call: str, name: str, a: np.ndarray) -> str:
        a = np.ascontiguousarray(a)
        key = hashlib.sha256(a.dtype.str.encode() + str(a.shape).encode() + a.tobytes()).hexdigest()
        if key not in files:
            files[key] = f"{call}.{name}.npy"
            np.save(out / files[key], a)
        return files[key]

    graph_of = {"encoder_src": "encoder", "encoder_tgt": "encoder", "coarse": "coarse",
                "fine": "fine"}
    calls = {}
    for call, graph in graph_of.items():
        _, inputs, outputs = GRAPHS[graph]
        calls[call] = {
            "graph": graph,
            "inputs": {s.name: store(call, s.name, arrays[call][s.name]) for s in inputs},
            "outputs": {s.name: store(call, s.name, arrays[call][s.name]) for s in outputs},
        }
    fine = arrays["fine"]
    corr, score = registration.fine_matches(fine["log_assignment"], fine["src_patches"],
                                            fine["tgt_patches"])
    # Also without the probability threshold, so that the extraction (mutual argmax, merging
    # of a pair found in several blocks, order) is checked even when an untrained model's
    # probabilities all fall below it.
    corr_all, score_all = registration.fine_matches(fine["log_assignment"], fine["src_patches"],
                                                    fine["tgt_patches"], threshold=0.0)
    doc = {**meta, "tolerance": RUST_TOLERANCE, "calls": calls,
           "selection": {k: store("selection", k, v) for k, v in arrays["selection"].items()},
           "correspondences": store("result", "correspondences", corr.astype(np.int64)),
           "correspondence_scores": store("result", "scores", score.astype(np.float32)),
           "unthresholded": {
               "match_probability": 0.0,
               "correspondences": store("result_all", "correspondences",
                                        corr_all.astype(np.int64)),
               "correspondence_scores": store("result_all", "scores",
                                              score_all.astype(np.float32))}}
    (out / "fixture.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", type=Path, required=True, help="run folder with checkpoint.pt")
    p.add_argument("--data", nargs="+", type=Path, required=True)
    p.add_argument("--onnx", type=Path, required=True, help="folder of the exported graphs")
    p.add_argument("--name", default="refine-roitr-v1")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--points", type=int, default=192)
    p.add_argument("--coarse-matches", type=int, default=6)
    p.add_argument("--coarse-per-superpoint", type=int, default=None,
                   help="limit of the fixture's coarse selection (default: none, plain top-k)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    model, ckpt = load_model(args.run / "checkpoint.pt")
    records = [r for root in args.data for r in data.read_index(root)]
    held = set(ckpt.get("validation_pairs", []))
    record = next(r for r in records if r.name in held or not held)
    sample = data.validation_pairs([record], args.points, seed=7)[0]
    arrays = pipeline_arrays(model, registration.stage_inputs(sample, "source"),
                             registration.stage_inputs(sample, "target"), args.coarse_matches,
                             args.coarse_per_superpoint)
    # The graph files the manifest names (a model may reuse another's, see export --reuse-graphs).
    graphs = json.loads((args.onnx / f"{args.name}.json").read_text())["graphs"]
    onnx_paths = {g: args.onnx / graphs[g]["file"] for g in GRAPHS}
    meta = {"model": args.name, "pair": record.name, "points": args.points,
            "coarse_matches": args.coarse_matches,
            **({"coarse_per_superpoint": args.coarse_per_superpoint}
               if args.coarse_per_superpoint is not None else {}),
            "graphs": {g: {"file": onnx_paths[g].name, "sha256": sha256(onnx_paths[g])}
                       for g in GRAPHS}}
    doc = write_fixture(arrays, args.out, meta)
    worst = max(parity(sessions(onnx_paths, 1), arrays).values())
    size = sum(f.stat().st_size for f in args.out.iterdir())
    print(f"fixture for {record.name} ({args.points} points, {args.coarse_matches} coarse "
          f"matches): {len(list(args.out.glob('*.npy')))} arrays, {size / 1e3:.0f} kB in "
          f"{args.out}; {len(np.load(args.out / doc['correspondences']))} correspondences; "
          f"onnxruntime vs the stored torch outputs: max |diff| = {worst:.2e}")
    if worst > 1e-5:
        raise SystemExit("the ONNX files do not match this checkpoint")


if __name__ == "__main__":
    main()
