"""The torch model of an exported manifest, rebuilt from its ONNX files' weights.

    python -m colabsfm_train.from_onnx --manifest ../weights/refine-roitr-v2-r2.json \\
        --out scratch/r2/checkpoint.pt

For when the training checkpoint of a shipped model is gone (the repository keeps only the
ONNX files and the manifest): builds ``RefineRoITr`` from the manifest's ``config`` and fills
every parameter and buffer from the initializers of the three graph files the manifest names
(their sha256 checked against it), then proves that the result is the shipped model by exporting
it again and comparing, graph by graph, every node and every initializer with the shipped files
(exact; the export of the same torch / onnx versions is deterministic). ``--out`` writes it as a
checkpoint in ``train``'s format (the manifest's bookkeeping; no pair lists, no optimiser), which
``export`` and ``fixture --run`` take; ``fixture --from-onnx`` calls :func:`rebuild` directly.

How the initializers are mapped. The legacy exporter names most initializers after the
``state_dict`` key (``model.<key>``), but stores the weight of a ``Linear`` applied to a batch of
matrices as a folded, transposed constant ``onnx::MatMul_<n>`` (numbering not stable), folds
``geometry[:, None]`` to a new constant, and writes one copy of initializers with equal values
(the others become ``Identity`` nodes). So the mapping is not read from names: a *probe* copy of
the model, whose parameters and buffers hold their own element numbers (0, 1, 2, … over the
whole ``state_dict``, exact in float32), is exported the same way; both graphs then have the same
nodes in the same order (after resolving the ``Identity`` aliases), so each shipped initializer
pairs with the probe's at the same node input, and the probe's values say which element of which
tensor each of its entries is (a transpose or an unsqueeze is just another order of them). A
folded constant that is not a copy of state (a non-integer or out-of-range probe value) or an
element set twice to different values fails the rebuild.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from . import neighbourhoods
from .export import export_graphs, sha256
from .graphs import GRAPHS, pipeline_arrays
from .network import NetworkConfig, RefineRoITr, parameter_count

#: The exporter's prefix of state names (the graph modules hold the network as ``self.model``).
PREFIX = "model."


def _trace_arrays(model: RefineRoITr) -> dict[str, dict[str, np.ndarray]]:
    """Inputs to trace the graphs on (their values do not matter, only that they are valid):
    two random clouds of different sizes and their index inputs."""
    def side(n: int, seed: int) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed(seed)
        p = torch.randn(n, 3, generator=g)
        nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
        nb = neighbourhoods.build(p)
        return {"points": p, "normals": nrm, "knn": nb.knn, "superpoints": nb.superpoints,
                "superpoint_knn": nb.superpoint_knn, "patches": nb.patches,
                "upsample": nb.upsample}

    return pipeline_arrays(model, side(320, 1), side(288, 2), 8, 1)


def _aliases(graph: onnx.GraphProto) -> tuple[dict[str, str], list[onnx.NodeProto]]:
    """``Identity`` nodes that only rename an initializer (the exporter's de-duplication):
    (alias → initializer name, the remaining nodes)."""
    inits = {i.name for i in graph.initializer}
    alias, rest = {}, []
    for n in graph.node:
        if n.op_type == "Identity" and n.input[0] in inits:
            alias[n.output[0]] = n.input[0]
        else:
            rest.append(n)
    return alias, rest


def _paired_initializers(probe: onnx.ModelProto, shipped: onnx.ModelProto
                         ) -> list[tuple[onnx.TensorProto, onnx.TensorProto]]:
    """(probe initializer, shipped initializer) pairs used at the same input of the same node;
    fails unless both graphs have the same nodes (op types, input / output counts, attributes)."""
    pa, na = _aliases(probe.graph)
    sa, nb = _aliases(shipped.graph)
    if len(na) != len(nb):
        raise ValueError(f"graphs differ: {len(na)} vs {len(nb)} nodes")
    ia = {i.name: i for i in probe.graph.initializer}
    ib = {i.name: i for i in shipped.graph.initializer}
    pairs: dict[str, str] = {}
    for a, b in zip(na, nb):
        if (a.op_type, len(a.input), len(a.output)) != (b.op_type, len(b.input), len(b.output)) \
                or [x.SerializeToString() for x in a.attribute] != \
                [x.SerializeToString() for x in b.attribute]:
            raise ValueError(f"graphs differ at {a.name} ({a.op_type}) / {b.name} ({b.op_type})")
        for x, y in zip(a.input, b.input):
            x, y = pa.get(x, x), sa.get(y, y)
            if (x in ia) != (y in ib):
                raise ValueError(f"graphs differ at {a.name}: input {x} vs {y}")
            if x in ia:
                if pairs.setdefault(x, y) != y:
                    raise ValueError(f"probe initializer {x} pairs with {pairs[x]} and {y}")
    missing = set(ia) - set(pairs)
    if missing:
        raise ValueError(f"probe initializers used by no node: {sorted(missing)[:5]}")
    return [(ia[x], ib[y]) for x, y in pairs.items()]


def _probe(model: RefineRoITr) -> tuple[RefineRoITr, dict[str, tuple[int, int]]]:
    """A copy of ``model`` whose state tensors hold their element numbers, and each state key's
    range of numbers [start, end)."""
    probe = RefineRoITr(model.cfg).eval()
    ranges, start = {}, 0
    with torch.no_grad():
        for key, t in probe.state_dict(keep_vars=True).items():
            n = t.numel()
            if start + n > 2 ** 24:
                raise ValueError("too many state elements to number exactly in float32")
            t.copy_(torch.arange(start, start + n, dtype=torch.float32).reshape(t.shape))
            ranges[key] = (start, start + n)
            start += n
    return probe, ranges


def load_weights(model: RefineRoITr, graph_files: dict[str, Path]) -> None:
    """Sets every parameter and buffer of ``model`` from the initializers of the shipped graph
    files (``{"encoder": path, "coarse": path, "fine": path}``)."""
    probe, ranges = _probe(model)
    keys = list(ranges)
    flat = np.full(ranges[keys[-1]][1], np.nan, np.float32)
    seen = np.zeros(flat.shape, bool)
    with tempfile.TemporaryDirectory() as tmp:
        probe_files = export_graphs(probe, _trace_arrays(probe), Path(tmp), "probe")
        for graph, path in graph_files.items():
            pairs = _paired_initializers(onnx.load(str(probe_files[graph])), onnx.load(str(path)))
            for p, s in pairs:
                pv, sv = numpy_helper.to_array(p), numpy_helper.to_array(s)
                if pv.shape != sv.shape or pv.dtype != sv.dtype:
                    raise ValueError(f"{graph}: {s.name} {sv.shape} {sv.dtype} vs probe "
                                     f"{pv.shape} {pv.dtype}")
                if pv.dtype != np.float32:  # an index or shape constant: the same in both
                    if not np.array_equal(pv, sv):
                        raise ValueError(f"{graph}: constant {s.name} differs from the probe's")
                    continue
                idx = pv.ravel().astype(np.int64)
                if not (np.array_equal(idx, pv.ravel()) and idx.min() >= 0
                        and idx.max() < flat.size):
                    raise ValueError(f"{graph}: {s.name} is not a copy of model state")
                val = sv.ravel()
                again = seen[idx] & (flat[idx] != val)
                if again.any():
                    raise ValueError(f"{graph}: {s.name} contradicts another initializer")
                flat[idx], seen[idx] = val, True
    state = {}
    for k in keys:
        a, b = ranges[k]
        if not seen[a:b].all():
            raise ValueError(f"{k}: {int((~seen[a:b]).sum())} of {b - a} values in no graph")
        ref = model.state_dict()[k]
        state[k] = torch.from_numpy(flat[a:b].copy()).reshape(ref.shape).to(ref.dtype)
    model.load_state_dict(state)


def graph_files(manifest_path: Path) -> dict[str, Path]:
    """The graph files a manifest names (next to it), sha256 checked against the manifest."""
    doc = json.loads(manifest_path.read_text())
    files = {}
    for g in GRAPHS:
        path = manifest_path.parent / doc["graphs"][g]["file"]
        if sha256(path) != doc["graphs"][g]["sha256"]:
            raise ValueError(f"{path} does not hash to the manifest's graphs.{g}.sha256")
        files[g] = path
    return files


def same_graph(a: Path, b: Path) -> bool:
    """Whether two ONNX files hold the same graph: equal nodes (up to the exporter's value
    names) and equal initializer values (exact)."""
    ma, mb = onnx.load(str(a)), onnx.load(str(b))
    try:
        pairs = _paired_initializers(ma, mb)
    except ValueError:
        return False
    return len(ma.graph.initializer) == len(mb.graph.initializer) and all(
        np.array_equal(numpy_helper.to_array(p), numpy_helper.to_array(s)) for p, s in pairs)


def rebuild(manifest_path: Path) -> RefineRoITr:
    """The model (eval mode) of a manifest, from its graph files, checked by re-export: raises
    unless the exported graphs of the rebuilt model equal the manifest's files."""
    doc = json.loads(manifest_path.read_text())
    model = RefineRoITr(NetworkConfig(**doc["config"])).eval()
    files = graph_files(manifest_path)
    load_weights(model, files)
    if parameter_count(model) != doc["parameters"]:
        raise ValueError(f"{parameter_count(model)} parameters, the manifest says "
                         f"{doc['parameters']}")
    with tempfile.TemporaryDirectory() as tmp:
        again = export_graphs(model, _trace_arrays(model), Path(tmp), "again")
        for g, path in files.items():
            if not same_graph(again[g], path):
                raise ValueError(f"the rebuilt model's {g} graph differs from {path}")
    return model


def checkpoint(model: RefineRoITr, manifest_path: Path) -> dict:
    """A checkpoint in ``train``'s format with the manifest's bookkeeping."""
    doc = json.loads(manifest_path.read_text())
    tr = doc["training"]
    return {
        "config": model.cfg.as_dict(), "model": model.state_dict(),
        "step": tr["steps"], "pairs_seen": tr["pairs_seen"], "wall_s": tr["wall_s"],
        "points": tr["points_per_cloud"], "training_scenes": tr["scenes"],
        "training_pairs": [], "validation_pairs": [], "validation": doc.get("validation", {}),
        **({"distillation": doc["distillation"]} if "distillation" in doc else {}),
        "rebuilt_from": {"manifest": doc["name"],
                         "graphs": {g: doc["graphs"][g]["sha256"] for g in GRAPHS}},
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--out", type=Path, help="checkpoint to write (default: only check)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = rebuild(args.manifest)
    print(f"{args.manifest.name}: {parameter_count(model)} parameters rebuilt from "
          f"{', '.join(f.name for f in graph_files(args.manifest).values())}; re-export equals "
          f"the shipped graphs")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        torch.save(checkpoint(model, args.manifest), args.out)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
