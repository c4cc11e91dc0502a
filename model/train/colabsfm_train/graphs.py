"""The three exportable graphs and their input/output contract (CONTRACT.md is the prose form).

``encoder`` runs once per cloud (its outputs can be cached with the prepared map), ``coarse``
once per pair, ``fine`` once per pair on the patches of the coarse correspondences that the
caller selected from ``coarse_scores``. Shapes use the symbolic sizes of CONTRACT.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from .network import NetworkConfig, RefineRoITr
from .registration import select_coarse


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output."""

    name: str
    dtype: str  # "float32" | "int64"
    shape: tuple[str | int, ...]
    meaning: str

    def as_dict(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape),
                "meaning": self.meaning}


def _cloud_specs(prefix: str, dims: str, which: str) -> dict[str, TensorSpec]:
    """Specs of one cloud's tensors; ``prefix`` names them (``src_points``), ``dims`` names
    their symbolic sizes (``SN``)."""
    n, m, k, ks, p, u = (f"{dims}{d}" for d in ("N", "M", "K", "Ks", "P", "U"))
    c, cs = NetworkConfig.point_dim, NetworkConfig.superpoint_dim
    name = (lambda x: f"{prefix}_{x}") if prefix else (lambda x: x)
    return {
        "points": TensorSpec(name("points"), "float32", (n, 3),
                             f"{which} points, normalised frame"),
        "normals": TensorSpec(name("normals"), "float32", (n, 3), f"{which} unit normals"),
        "knn": TensorSpec(name("knn"), "int64", (n, k), "nearest other points of each point"),
        "superpoints": TensorSpec(name("superpoints"), "int64", (m,),
                                  "point index of each superpoint (FPS)"),
        "superpoint_knn": TensorSpec(name("superpoint_knn"), "int64", (m, ks),
                                     "nearest other superpoints of each superpoint"),
        "patches": TensorSpec(name("patches"), "int64", (m, p),
                              "nearest points of each superpoint, itself first"),
        "upsample": TensorSpec(name("upsample"), "int64", (n, u),
                               "nearest superpoints of each point"),
        "point_features": TensorSpec(name("point_features"), "float32", (n, c),
                                     "encoder point features"),
        "superpoint_features": TensorSpec(name("superpoint_features"), "float32", (m, cs),
                                          "encoder superpoint features"),
        "fine_features": TensorSpec(name("fine_features"), "float32", (n, c),
                                    "decoder point features"),
    }


_ONE = _cloud_specs("", "", "cloud")
_SRC = _cloud_specs("src", "S", "source")
_TGT = _cloud_specs("tgt", "T", "target")

ENCODER_INPUTS = [_ONE[k] for k in ("points", "normals", "knn", "superpoints", "superpoint_knn",
                                    "patches")]
ENCODER_OUTPUTS = [_ONE["point_features"], _ONE["superpoint_features"]]
_COARSE_KEYS = ("points", "normals", "knn", "superpoints", "upsample", "point_features",
                "superpoint_features")
COARSE_INPUTS = [_SRC[k] for k in _COARSE_KEYS] + [_TGT[k] for k in _COARSE_KEYS]
COARSE_OUTPUTS = [
    TensorSpec("coarse_scores", "float32", ("SM", "TM"),
               "dual-normalised superpoint matching scores in (0, 1]"),
    _SRC["fine_features"], _TGT["fine_features"]]
FINE_INPUTS = [
    _SRC["fine_features"], _TGT["fine_features"],
    TensorSpec("src_patches", "int64", ("Kc", "SP"),
               "row of src_patches (encoder input) of each selected coarse match"),
    TensorSpec("tgt_patches", "int64", ("Kc", "TP"),
               "row of tgt_patches (encoder input) of each selected coarse match")]
FINE_OUTPUTS = [TensorSpec("log_assignment", "float32", ("Kc", "SP+1", "TP+1"),
                           "log Sinkhorn assignment; last row / column are the dustbins")]


class EncoderGraph(nn.Module):
    """``encoder`` graph: one cloud → point and superpoint features."""

    def __init__(self, model: RefineRoITr) -> None:
        super().__init__()
        self.model = model

    def forward(self, points: Tensor, normals: Tensor, knn: Tensor, superpoints: Tensor,
                superpoint_knn: Tensor, patches: Tensor) -> tuple[Tensor, Tensor]:
        return self.model.encode(points, normals, knn, superpoints, superpoint_knn, patches)


class CoarseGraph(nn.Module):
    """``coarse`` graph: both encoded clouds → coarse scores and fine point features."""

    def __init__(self, model: RefineRoITr) -> None:
        super().__init__()
        self.model = model

    def forward(self, *args: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        k = len(_COARSE_KEYS)
        src, tgt = dict(zip(_COARSE_KEYS, args[:k])), dict(zip(_COARSE_KEYS, args[k:]))
        scores, _, _, fine_s, fine_t = self.model.coarse(src, tgt)
        return scores, fine_s, fine_t


class FineGraph(nn.Module):
    """``fine`` graph: fine features and matched patches → log assignment."""

    def __init__(self, model: RefineRoITr) -> None:
        super().__init__()
        self.model = model

    def forward(self, src_fine: Tensor, tgt_fine: Tensor, src_patches: Tensor,
                tgt_patches: Tensor) -> Tensor:
        return self.model.fine(src_fine, tgt_fine, src_patches, tgt_patches)


GRAPHS = {
    "encoder": (EncoderGraph, ENCODER_INPUTS, ENCODER_OUTPUTS),
    "coarse": (CoarseGraph, COARSE_INPUTS, COARSE_OUTPUTS),
    "fine": (FineGraph, FINE_INPUTS, FINE_OUTPUTS),
}


def dynamic_axes(specs: list[TensorSpec]) -> dict[str, dict[int, str]]:
    """Every symbolic dimension of every tensor, for the legacy exporter (an output dimension
    such as ``SP+1`` gets a name of its own)."""
    return {s.name: {i: d.replace("+1", "_plus_1") for i, d in enumerate(s.shape)
                     if isinstance(d, str)} for s in specs}


def pipeline_arrays(model: RefineRoITr, src: dict[str, Tensor], tgt: dict[str, Tensor],
                    coarse_matches: int, per_superpoint: int | None = None
                    ) -> dict[str, dict[str, np.ndarray]]:
    """Runs the three stages in torch the way the Rust pipeline chains them and returns every
    graph's inputs and outputs as numpy arrays keyed by graph and tensor name. ``src`` / ``tgt``
    hold the per-cloud index and geometry tensors (``registration.stage_inputs``)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    with torch.no_grad():
        for prefix, side in (("src", src), ("tgt", tgt)):
            feats = model.encode(*(side[s.name] for s in ENCODER_INPUTS))
            side["point_features"], side["superpoint_features"] = feats
            out[f"encoder_{prefix}"] = {
                **{s.name: side[s.name].numpy() for s in ENCODER_INPUTS},
                **{s.name: f.numpy() for s, f in zip(ENCODER_OUTPUTS, feats)}}
        coarse_in = [src[k] for k in _COARSE_KEYS] + [tgt[k] for k in _COARSE_KEYS]
        coarse_out = CoarseGraph(model)(*coarse_in)
        out["coarse"] = {**{s.name: t.numpy() for s, t in zip(COARSE_INPUTS, coarse_in)},
                         **{s.name: t.numpy() for s, t in zip(COARSE_OUTPUTS, coarse_out)}}
        cs, ct = select_coarse(coarse_out[0].numpy(), coarse_matches, per_superpoint)
        fine_in = [coarse_out[1], coarse_out[2], src["patches"][cs], tgt["patches"][ct]]
        fine_out = model.fine(*fine_in)
        out["fine"] = {**{s.name: t.numpy() for s, t in zip(FINE_INPUTS, fine_in)},
                       FINE_OUTPUTS[0].name: fine_out.numpy()}
        out["selection"] = {"coarse_src": cs.astype(np.int64), "coarse_tgt": ct.astype(np.int64)}
    return out
