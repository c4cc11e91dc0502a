"""Parity fixture for the Rust side: fixed inputs of the three graphs and torch's outputs.

    python -m colabsfm_train.fixture --from-onnx --data scratch/val --onnx ../weights \\
        --name refine-roitr-v2-r2 --pair megadepth_5014_traj_000_se3 \\
        --out ../tests/fixtures/network-bundled

writes ``OUT/fixture.json`` and one ``.npy`` per distinct tensor (NPY v1, little-endian;
float32 / int64). The torch model is a training checkpoint (``--run RUN``, its
``checkpoint.pt``) or, with ``--from-onnx``, the manifest's model rebuilt from its graph files
(``from_onnx.rebuild``, which fails unless the rebuilt model exports to those very graphs).

``fixture.json`` lists, for each graph call (``encoder_src``, ``encoder_tgt``, ``coarse``,
``fine``), which graph it runs and the file of every input and output; the coarse selection with
the manifest's rule (``coarse_per_superpoint``, the shipped one-to-one selection when it is 1)
and, for comparison, the plain top-k selection (``plain_top_k``, with torch's correspondences on
it); the correspondences at the manifest's threshold, at ``--threshold`` (``thresholded``:
must be non-empty and smaller than the unthresholded set, so that the threshold is exercised)
and without threshold (``unthresholded``); the model files' sha256 (the fixture belongs to
exactly those weights); the cloud sizes; and the Rust test's tolerance of every output
(``tolerances``: :data:`RELATIVE_TOLERANCE` times the output's largest magnitude, with the
difference this command measured between ONNX Runtime and torch). Every expected value is
torch's (or, for the selection and the correspondences, numpy's on torch's outputs), never the
Rust code's. The command checks the fixture against the ONNX files with ONNX Runtime (≤ 1e-5)
before returning.

Sizes: the default 512 points per cloud gives 32 superpoints, so every index input has its
production width (``superpoint_knn`` 16 columns: it is clipped to m − 1 below 17 superpoints),
and 16 coarse matches leave the one-to-one selection a choice (it uses half the superpoints);
the bundled model's fixture is ~1.1 MB.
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

#: The Rust test's tolerance of each output: max |ort − torch| ≤ this × max |torch| of that
#: output (per-output scaled: coarse scores are ~4e-3 at 32 superpoints, features ~3, log
#: assignments ~17). Measured, ONNX Runtime against torch, as a fraction of the scale (both
#: fixtures; float32 summation order): features and log assignments ≤ 8.2e-7, coarse scores
#: ≤ 1.3e-6 (the dual normalisation divides by sums); torch on another CPU moved the bundled
#: outputs by ≤ 8e-7 of their scale. So ≥ 10× margin: 1e-5, 2e-5 for the coarse scores (on
#: those ~2 000× tighter than the former absolute 1e-4, which was ~1.4 % of their scale).
RELATIVE_TOLERANCE = {
    "point_features": 1e-5, "superpoint_features": 1e-5, "coarse_scores": 2e-5,
    "src_fine_features": 1e-5, "tgt_fine_features": 1e-5, "log_assignment": 1e-5,
}
#: Probability of the ``thresholded`` correspondences: the bundled model's match probabilities
#: are ~0.001–0.08 (the shipped threshold is 0), so this keeps some and drops most. The random
#: model's are all ≈ 1/96 and need a threshold inside their range (its README).
THRESHOLD = 0.02
#: No thresholded probability may lie this close (relative) to the threshold: ONNX Runtime's
#: differ from torch's by ~1e-6 relative, and must not move a match across it.
THRESHOLD_MARGIN = 1e-4


def tolerances(arrays: dict[str, dict[str, np.ndarray]], measured: dict[str, float]) -> dict:
    """``tolerances`` of fixture.json: per output, the relative tolerance, the output's scale
    (max |torch|), their product (the bound the Rust test applies) and this command's
    ONNX Runtime − torch difference."""
    out = {}
    for key in sorted(measured):
        call, name = key.split(".")
        scale = float(np.abs(arrays[call][name]).max())
        rel = RELATIVE_TOLERANCE[name]
        out[key] = {"relative": rel, "scale": scale, "absolute": rel * scale,
                    "python_onnxruntime_max_abs_diff": measured[key]}
    return out


def write_fixture(arrays: dict[str, dict[str, np.ndarray]], out: Path, meta: dict,
                  extra: dict[str, np.ndarray], match_probability: float,
                  threshold: float) -> dict:
    """Writes the arrays (each distinct content once) and ``fixture.json``; returns the doc.
    ``extra`` holds the plain top-k selection and its fine assignment."""
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.npy"):
        old.unlink()
    files: dict[str, str] = {}  # content hash → file name

    def store(call: str, name: str, a: np.ndarray) -> str:
        a = np.ascontiguousarray(a)
        key = hashlib.sha256(a.dtype.str.encode() + str(a.shape).encode() + a.tobytes()).hexdigest()
        if key not in files:
            files[key] = f"{call}.{name}.npy"
            np.save(out / files[key], a)
        return files[key]

    def result(prefix: str, log_assignment: np.ndarray, sp: np.ndarray, tp: np.ndarray,
               t: float) -> dict:
        corr, score = registration.fine_matches(log_assignment, sp, tp, threshold=t)
        return {"match_probability": t,
                "correspondences": store(prefix, "correspondences", corr.astype(np.int64)),
                "correspondence_scores": store(prefix, "scores", score.astype(np.float32))}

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
    la, sp, tp = fine["log_assignment"], fine["src_patches"], fine["tgt_patches"]
    main_result = result("result", la, sp, tp, match_probability)
    doc = {**meta, "calls": calls,
           "selection": {k: store("selection", k, v) for k, v in arrays["selection"].items()},
           "match_probability": match_probability,
           "correspondences": main_result["correspondences"],
           "correspondence_scores": main_result["correspondence_scores"],
           # At a threshold that keeps some matches and drops others (the manifest's may be 0).
           "thresholded": result("result_thresholded", la, sp, tp, threshold),
           # Without threshold, so that the extraction (mutual argmax, merging of a pair found
           # in several blocks, order) is checked on every patch pair.
           "unthresholded": result("result_all", la, sp, tp, 0.0),
           # The same scores with no per-superpoint limit: the Rust selection must follow the
           # limit to give `selection`, and drop it to give this.
           "plain_top_k": {
               "coarse_per_superpoint": None,
               "selection": {k: store("plain", k, extra[k]) for k in ("coarse_src",
                                                                       "coarse_tgt")},
               "unthresholded": result("plain_all", extra["log_assignment"],
                                       extra["src_patches"], extra["tgt_patches"], 0.0)}}
    (out / "fixture.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def plain_top_k(model, arrays: dict[str, dict[str, np.ndarray]], k: int) -> dict[str, np.ndarray]:
    """torch's fine stage on the plain top-k selection of the same coarse scores."""
    cs, ct = registration.select_coarse(arrays["coarse"]["coarse_scores"], k, None)
    sp = arrays["encoder_src"]["patches"][cs]
    tp = arrays["encoder_tgt"]["patches"][ct]
    with torch.no_grad():
        la = model.fine(torch.from_numpy(arrays["coarse"]["src_fine_features"]),
                        torch.from_numpy(arrays["coarse"]["tgt_fine_features"]),
                        torch.from_numpy(sp), torch.from_numpy(tp)).numpy()
    return {"coarse_src": cs.astype(np.int64), "coarse_tgt": ct.astype(np.int64),
            "src_patches": sp, "tgt_patches": tp, "log_assignment": la}


def check(doc: dict, out: Path, manifest: dict) -> None:
    """Refuses a fixture that would make a check vacuous."""
    def rows(f: str) -> int:
        return int(np.load(out / f).shape[0])

    pre = manifest["preprocessing"]
    for side in ("src", "tgt"):
        ks = np.load(out / doc["calls"][f"encoder_{side}"]["inputs"]["superpoint_knn"]).shape[1]
        if ks != pre["superpoint_neighbours"]:
            raise SystemExit(f"{side}: superpoint_knn has {ks} columns, production "
                             f"{pre['superpoint_neighbours']}: use more --points")
    sel = [np.load(out / doc["selection"][k]) for k in ("coarse_src", "coarse_tgt")]
    plain = [np.load(out / doc["plain_top_k"]["selection"][k]) for k in ("coarse_src",
                                                                         "coarse_tgt")]
    if len(sel[0]) != doc["coarse_matches"]:
        raise SystemExit(f"the selection has {len(sel[0])} of {doc['coarse_matches']} matches")
    limit = doc["coarse_per_superpoint"]
    if limit is not None and max(np.bincount(s).max() for s in sel) > limit:
        raise SystemExit("the selection breaks its own limit")
    if all(np.array_equal(a, b) for a, b in zip(sel, plain)):
        raise SystemExit("the plain top-k equals the limited selection: the limit is not "
                         "exercised (change --coarse-matches)")
    n_thr, n_all = rows(doc["thresholded"]["correspondences"]), rows(
        doc["unthresholded"]["correspondences"])
    t = doc["thresholded"]["match_probability"]
    scores = np.load(out / doc["unthresholded"]["correspondence_scores"])
    if np.any(np.abs(scores - t) <= THRESHOLD_MARGIN * t):
        raise SystemExit(f"a match probability lies within {THRESHOLD_MARGIN:g} (relative) of "
                         f"--threshold {t}: choose one in a gap")
    if not 0 < n_thr < n_all:
        raise SystemExit(f"{n_thr} of {n_all} correspondences above --threshold "
                         f"{doc['thresholded']['match_probability']}: the threshold is not "
                         "exercised (change --threshold)")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", type=Path, help="run folder with checkpoint.pt")
    src.add_argument("--from-onnx", action="store_true",
                     help="rebuild the torch model from the manifest's graph files")
    p.add_argument("--data", nargs="+", type=Path, required=True)
    p.add_argument("--onnx", type=Path, required=True, help="folder of the manifest and graphs")
    p.add_argument("--name", default="refine-roitr-v1")
    p.add_argument("--pair", help="pair name (default: the first held-out one of --data)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--points", type=int, default=512)
    p.add_argument("--coarse-matches", type=int, default=16)
    p.add_argument("--coarse-per-superpoint", default="manifest",
                   help="limit of the fixture's coarse selection: 'manifest' (default, the "
                        "manifest's preprocessing.coarse_per_superpoint), 'none' or N")
    p.add_argument("--threshold", type=float, default=THRESHOLD,
                   help="match probability of the `thresholded` correspondences")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    manifest_path = args.onnx / f"{args.name}.json"
    manifest = json.loads(manifest_path.read_text())
    if args.from_onnx:
        from .from_onnx import rebuild
        model, ckpt = rebuild(manifest_path), {}
        source = ("rebuilt from the graph files' initializers (colabsfm_train.from_onnx; its "
                  "re-export equals those graphs)")
    else:
        model, ckpt = load_model(args.run / "checkpoint.pt")
        source = "checkpoint (fixture --run)"
    if args.coarse_per_superpoint == "manifest":
        limit = manifest["preprocessing"].get("coarse_per_superpoint")
    elif args.coarse_per_superpoint == "none":
        limit = None
    else:
        limit = int(args.coarse_per_superpoint)
    trained_on = set(manifest.get("training", {}).get("scenes", []))
    records = [r for root in args.data for r in data.read_index(root)]
    if args.pair:
        record = next(r for r in records if r.name == args.pair)
    else:
        held = set(ckpt.get("validation_pairs", []))
        record = next(r for r in records if (r.name in held or not held)
                      and r.scene not in trained_on)
    if record.scene in trained_on:
        raise SystemExit(f"{record.name}: scene {record.scene} was trained on")
    sample = data.validation_pairs([record], args.points, seed=7)[0]
    arrays = pipeline_arrays(model, registration.stage_inputs(sample, "source"),
                             registration.stage_inputs(sample, "target"), args.coarse_matches,
                             limit)
    extra = plain_top_k(model, arrays, args.coarse_matches)
    # The graph files the manifest names (a model may reuse another's, see export --reuse-graphs).
    onnx_paths = {g: args.onnx / manifest["graphs"][g]["file"] for g in GRAPHS}
    measured = parity(sessions(onnx_paths, 1), arrays)
    sizes = {side: {"points": int(arrays[f"encoder_{side}"]["points"].shape[0]),
                    "superpoints": int(arrays[f"encoder_{side}"]["superpoints"].shape[0]),
                    "superpoint_knn_columns":
                        int(arrays[f"encoder_{side}"]["superpoint_knn"].shape[1])}
             for side in ("src", "tgt")}
    meta = {"model": args.name, "pair": record.name, "scene": record.scene,
            "torch_model": source, "points": args.points, "sizes": sizes,
            "coarse_matches": args.coarse_matches, "coarse_per_superpoint": limit,
            "graphs": {g: {"file": onnx_paths[g].name, "sha256": sha256(onnx_paths[g])}
                       for g in GRAPHS},
            "tolerances": tolerances(arrays, measured)}
    doc = write_fixture(arrays, args.out, meta, extra,
                        float(manifest["preprocessing"]["match_probability"]), args.threshold)
    check(doc, args.out, manifest)
    worst = max(measured.values())
    size = sum(f.stat().st_size for f in args.out.iterdir() if f.suffix in (".npy", ".json"))
    n = {k: len(np.load(args.out / doc[k]["correspondences"]))
         for k in ("thresholded", "unthresholded")}
    print(f"fixture for {record.name} ({sizes}, {args.coarse_matches} coarse matches, "
          f"{limit} per superpoint): {len(list(args.out.glob('*.npy')))} arrays, "
          f"{size / 1e3:.0f} kB in {args.out}; correspondences {n['thresholded']} above "
          f"{args.threshold}, {n['unthresholded']} in all; onnxruntime vs torch: max |diff| = "
          f"{worst:.2e}; relative to each output's scale: "
          + ", ".join(f"{k} {v['python_onnxruntime_max_abs_diff'] / v['scale']:.1e}"
                      for k, v in doc["tolerances"].items()))
    if worst > 1e-5:
        raise SystemExit("the ONNX files do not match this model")


if __name__ == "__main__":
    main()
