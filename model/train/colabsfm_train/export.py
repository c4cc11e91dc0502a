"""Export a trained checkpoint to ONNX, check ONNX Runtime against torch, write the manifest.

    python -m colabsfm_train.export --run runs/main --data scratch/pairs --name refine-roitr-v1 \\
        --out scratch/colabsfm-export

writes ``OUT/<name>.encoder.onnx``, ``OUT/<name>.coarse.onnx``, ``OUT/<name>.fine.onnx``
(opset 17, legacy TorchScript exporter, every size dynamic) and ``OUT/<name>.json``, the
manifest the Rust loader checks (see CONTRACT.md). Parity: two held-out pairs of different
sizes are run through torch and through ONNX Runtime graph by graph, on identical inputs;
the largest absolute difference of every output must be ≤ ``--tolerance`` (1e-5), else the
command fails (exit 1) after writing the report.

``--reuse-graphs encoder coarse --reuse-from ../weights/refine-roitr-v2.json`` points the new
manifest at another model's graph files instead of writing copies (for a checkpoint that only
retrained one stage, e.g. ``distill``): the parity check then runs on the reused files, so the
export fails unless they compute this checkpoint's function. The new files must be placed next
to the reused ones.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from . import data, neighbourhoods, prepare, registration
from .graphs import (COARSE_INPUTS, COARSE_OUTPUTS, ENCODER_INPUTS, ENCODER_OUTPUTS,
                     FINE_INPUTS, FINE_OUTPUTS, GRAPHS, dynamic_axes, pipeline_arrays)
from .network import NetworkConfig, RefineRoITr, parameter_count

#: Version of the manifest format (bump when its fields change meaning).
MANIFEST_VERSION = 1
OPSET = 17


def load_model(checkpoint: Path) -> tuple[RefineRoITr, dict]:
    """The model of a training checkpoint (eval mode) and the checkpoint dict."""
    ckpt = torch.load(checkpoint, weights_only=False, map_location="cpu")
    model = RefineRoITr(NetworkConfig(**ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


def export_graphs(model: RefineRoITr, arrays: dict[str, dict[str, np.ndarray]], out: Path,
                  name: str, skip: frozenset[str] = frozenset()) -> dict[str, Path]:
    """Exports the graphs not in ``skip``, traced on the inputs in ``arrays``
    (``pipeline_arrays``)."""
    paths = {}
    sources = {"encoder": arrays["encoder_src"], "coarse": arrays["coarse"],
               "fine": arrays["fine"]}
    for graph, (module, inputs, outputs) in GRAPHS.items():
        if graph in skip:
            continue
        path = out / f"{name}.{graph}.onnx"
        args = tuple(torch.from_numpy(sources[graph][s.name]) for s in inputs)
        torch.onnx.export(module(model), args, str(path), dynamo=False, opset_version=OPSET,
                          input_names=[s.name for s in inputs],
                          output_names=[s.name for s in outputs],
                          dynamic_axes=dynamic_axes(inputs + outputs), do_constant_folding=True)
        onnx.checker.check_model(onnx.load(str(path)))
        paths[graph] = path
    return paths


def sessions(paths: dict[str, Path], threads: int) -> dict[str, ort.InferenceSession]:
    """One CPU ONNX Runtime session per graph."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return {g: ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
            for g, p in paths.items()}


def parity(sess: dict[str, ort.InferenceSession], arrays: dict[str, dict[str, np.ndarray]]
           ) -> dict[str, float]:
    """Largest absolute ONNX Runtime − torch difference of every output, each graph fed the
    same inputs torch was given."""
    diffs = {}
    for key, graph, inputs, outputs in (
            ("encoder_src", "encoder", ENCODER_INPUTS, ENCODER_OUTPUTS),
            ("encoder_tgt", "encoder", ENCODER_INPUTS, ENCODER_OUTPUTS),
            ("coarse", "coarse", COARSE_INPUTS, COARSE_OUTPUTS),
            ("fine", "fine", FINE_INPUTS, FINE_OUTPUTS)):
        a = arrays[key]
        got = sess[graph].run([s.name for s in outputs], {s.name: a[s.name] for s in inputs})
        for s, g in zip(outputs, got):
            diffs[f"{key}.{s.name}"] = float(np.abs(g - a[s.name]).max())
    return diffs


def timings(sess: dict[str, ort.InferenceSession], arrays: dict[str, dict[str, np.ndarray]],
            repeats: int = 5) -> dict[str, float]:
    """Median ONNX Runtime milliseconds per graph on these inputs."""
    out = {}
    for key, graph, inputs in (("encoder_src", "encoder", ENCODER_INPUTS),
                               ("coarse", "coarse", COARSE_INPUTS),
                               ("fine", "fine", FINE_INPUTS)):
        feed = {s.name: arrays[key][s.name] for s in inputs}
        sess[graph].run(None, feed)
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            sess[graph].run(None, feed)
            ts.append(1e3 * (time.perf_counter() - t))
        out[graph] = float(np.median(ts))
    return out


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def preprocessing_constants() -> dict:
    """Everything the Rust side must reproduce to feed the graphs (CONTRACT.md)."""
    return {
        "normalisation": {
            "recipe": "model/src/prepare.rs robust_scale: x_n = (x - centroid) / unit, "
                      "unit = robust sigma / sqrt(2)",
            "robust_radius_factor": prepare.ROBUST_RADIUS_FACTOR,
            "se3": "both clouds with the source unit, each centred on its own centroid",
            "sim3": "each cloud with its own unit",
        },
        "normal_neighbours": prepare.NORMAL_NEIGHBOURS,
        "normal_orientation": "toward the point's viewpoint; away from the robust centroid "
                              "where the viewpoint is unknown",
        "point_neighbours": neighbourhoods.POINT_NEIGHBOURS,
        "points_per_superpoint": neighbourhoods.POINTS_PER_SUPERPOINT,
        "superpoint_radius": neighbourhoods.SUPERPOINT_RADIUS,
        "superpoint_neighbours": neighbourhoods.SUPERPOINT_NEIGHBOURS,
        "patch_points": neighbourhoods.PATCH_POINTS,
        "upsample_neighbours": neighbourhoods.UPSAMPLE_NEIGHBOURS,
        "coarse_matches": registration.COARSE_MATCHES,
        "coarse_per_superpoint": registration.COARSE_PER_SUPERPOINT,
        "match_probability": registration.MATCH_PROBABILITY,
        "ransac": {"threshold": registration.RANSAC_THRESHOLD,
                   "max_correspondences": registration.RANSAC_MAX_CORRESPONDENCES,
                   "hypotheses": registration.RANSAC_HYPOTHESES},
    }


def manifest(name: str, model: RefineRoITr, ckpt: dict, paths: dict[str, Path],
             args: argparse.Namespace, diffs: dict[str, float], ms: dict[str, float],
             parity_pairs: list[str]) -> dict:
    """The ``<name>.json`` manifest."""
    specs = {g: (i, o) for g, (_, i, o) in GRAPHS.items()}
    return {
        "manifest_version": MANIFEST_VERSION,
        "name": name,
        "architecture": "RefineRoITr",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "opset": OPSET,
        "exporter": f"torch {torch.__version__} (legacy TorchScript), onnx {onnx.__version__}",
        "parameters": parameter_count(model),
        "config": model.cfg.as_dict(),
        "graphs": {g: {"file": p.name, "sha256": sha256(p), "bytes": p.stat().st_size,
                       "inputs": [s.as_dict() for s in specs[g][0]],
                       "outputs": [s.as_dict() for s in specs[g][1]]}
                   for g, p in paths.items()},
        "preprocessing": {**preprocessing_constants(),
                          "points_per_cloud": args.inference_points or ckpt["points"]},
        "training": {
            "steps": ckpt["step"], "pairs_seen": ckpt["pairs_seen"],
            "wall_s": round(ckpt["wall_s"], 1), "points_per_cloud": ckpt["points"],
            "scenes": ckpt["training_scenes"], "pairs": len(ckpt["training_pairs"]),
            "validation_pairs": len(ckpt["validation_pairs"]),
        },
        "validation": ckpt.get("validation", {}),
        **({"distillation": ckpt["distillation"]} if "distillation" in ckpt else {}),
        "parity": {"onnxruntime": ort.__version__, "tolerance": args.tolerance,
                   "pairs": parity_pairs, "max_abs_diff": diffs},
        "onnxruntime_ms": {"threads": args.threads, "pair": parity_pairs[0], **ms},
    }


def parity_samples(args: argparse.Namespace, ckpt: dict) -> list[data.PairSample]:
    """Two held-out pairs (the checkpoint's validation pairs when present in ``--data``) of
    different sizes, prepared without augmentation."""
    records = [r for root in args.data for r in data.read_index(root)]
    held = set(ckpt.get("validation_pairs", []))
    pool = [r for r in records if r.name in held] or records
    samples = data.validation_pairs(pool[:8], args.points or ckpt["points"])
    samples.sort(key=lambda s: -s.source.points.shape[0])
    return [samples[0], samples[-1]]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", type=Path, required=True, help="run folder with checkpoint.pt")
    p.add_argument("--data", nargs="+", type=Path, required=True,
                   help="dataset folders (parity pairs are taken from them)")
    p.add_argument("--name", default="refine-roitr-v1")
    p.add_argument("--out", type=Path, default=Path("scratch/colabsfm-export"))
    p.add_argument("--points", type=int, default=0, help="parity cloud size (0: as trained)")
    p.add_argument("--inference-points", type=int, default=0,
                   help="preprocessing.points_per_cloud the Rust side subsamples each cloud to "
                        "(0: as trained)")
    p.add_argument("--reuse-graphs", nargs="*", default=[], choices=sorted(GRAPHS),
                   help="graphs taken from --reuse-from's manifest instead of written")
    p.add_argument("--reuse-from", type=Path, help="manifest whose graph files are reused")
    p.add_argument("--tolerance", type=float, default=1e-5)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    model, ckpt = load_model(args.run / "checkpoint.pt")
    samples = parity_samples(args, ckpt)
    arrays = [pipeline_arrays(model, registration.stage_inputs(s, "source"),
                              registration.stage_inputs(s, "target"),
                              registration.COARSE_MATCHES) for s in samples]
    if args.reuse_graphs and args.reuse_from is None:
        raise SystemExit("--reuse-graphs needs --reuse-from")
    paths = export_graphs(model, arrays[0], args.out, args.name, frozenset(args.reuse_graphs))
    if args.reuse_graphs:
        other = json.loads(args.reuse_from.read_text())
        for g in args.reuse_graphs:
            paths[g] = args.reuse_from.parent / other["graphs"][g]["file"]
        paths = {g: paths[g] for g in GRAPHS}  # the manifest lists the graphs in stage order
    sess = sessions(paths, args.threads)
    diffs: dict[str, float] = {}
    for a in arrays:
        for k, v in parity(sess, a).items():
            diffs[k] = max(diffs.get(k, 0.0), v)
    ms = timings(sess, arrays[0])
    names = [s.record.name for s in samples]
    doc = manifest(args.name, model, ckpt, paths, args, diffs, ms, names)
    (args.out / f"{args.name}.json").write_text(json.dumps(doc, indent=2) + "\n")
    worst = max(diffs.values())
    sizes = [(s.source.points.shape[0], s.target.points.shape[0]) for s in samples]
    print(f"exported {', '.join(str(p) for p in paths.values())}; parity on {names} "
          f"(points {sizes}): max |ort − torch| = {worst:.2e} (tolerance {args.tolerance:g}); "
          f"onnxruntime ms {json.dumps({k: round(v, 1) for k, v in ms.items()})}")
    if worst > args.tolerance:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
