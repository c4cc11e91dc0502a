"""Inference as the Rust pipeline will run it, robust estimation, and the registration metrics.

Inference: encoder per cloud → coarse graph → the :data:`COARSE_MATCHES` highest coarse scores
with at most :data:`COARSE_PER_SUPERPOINT` per source and per target superpoint (greedy in score
order, ties: lower row-major index) → their patches → fine graph → mutual-argmax correspondences with
probability above :data:`MATCH_PROBABILITY` → weighted RANSAC (+ Umeyama refit on the inliers).

Metrics use the definitions of ``model/src/metrics.rs`` (the reference), evaluated between the
normalised frames, where they equal the Rust bench's map-frame values: IR at τ = 0.1 normalised
target units, FMR = share of pairs with IR > 5 %, RR = rotation error < 5° and translation error
< 0.05 measured at the source centroid (the normalised source origin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .data import PairSample
from .network import RefineRoITr

#: Coarse correspondences refined per pair.
COARSE_MATCHES = 128
#: At most this many of them share a source superpoint, and at most this many a target
#: superpoint (None: plain top-k). 1, a greedy one-to-one assignment (since 2026-12-14): plain
#: top-k spent many patch pairs on a few "hub" superpoints; on 394 held-out-scene cuts the Rust
#: pipeline's network RR rose from 117 / 115 to 129 / 133 (SE(3) / Sim(3); limits 2, 3, 4: 128 /
#: 137, 129 / 124, 119 / 128; ``model/weights/README.md``).
COARSE_PER_SUPERPOINT: int | None = 1
#: A fine correspondence needs at least this Sinkhorn probability. 0: every mutual argmax of a
#: patch pair is a (scored) correspondence and RANSAC weighs them by probability. Chosen for the
#: bundled model on tuning pairs of its training scenes (`dataset make --seed 1000`, 32 pairs):
#: RR SE(3) 87.5 % / Sim(3) 56.2 % at 0, 25.0 % / 25.0 % at 0.05 (CPU-trained, its Sinkhorn
#: probabilities are low, ~0.01–0.1).
MATCH_PROBABILITY = 0.0
IR_TAU = 0.1
FMR_THRESHOLD = 0.05
RR_ROTATION_DEG = 5.0
RR_TRANSLATION = 0.05
#: RANSAC (supplementary): inlier distance, at most this many correspondences (sampled by
#: score), hypotheses drawn from triples sampled by score.
RANSAC_THRESHOLD = 0.05
RANSAC_MAX_CORRESPONDENCES = 1000
RANSAC_HYPOTHESES = 2000


@dataclass(frozen=True)
class Similarity:
    """``x ↦ scale · rotation · x + translation``."""

    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)


def stage_inputs(sample: PairSample, side: str) -> dict[str, torch.Tensor]:
    """The per-cloud tensors of one side ("source" / "target") keyed by contract name."""
    c = getattr(sample, side)
    return {"points": c.points, "normals": c.normals, "knn": c.nb.knn,
            "superpoints": c.nb.superpoints, "superpoint_knn": c.nb.superpoint_knn,
            "patches": c.nb.patches, "upsample": c.nb.upsample}


def select_coarse(scores: np.ndarray, k: int, per_superpoint: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` highest entries of the (Ms, Mt) coarse scores as (source, target) superpoint
    indices, highest first, ties broken by the lower row-major index; with ``per_superpoint``,
    greedily in that order, an entry is taken only while its row and its column have each been
    taken fewer than ``per_superpoint`` times (the Rust ``select_coarse``)."""
    limit = per_superpoint if per_superpoint is not None else k  # k: every entry passes
    rows, cols = np.zeros(scores.shape[0], int), np.zeros(scores.shape[1], int)
    picked = []
    for i in np.argsort(-scores.ravel(), kind="stable"):
        if len(picked) == k:
            break
        r, c = divmod(int(i), scores.shape[1])
        if rows[r] < limit and cols[c] < limit:
            rows[r] += 1
            cols[c] += 1
            picked.append(i)
    order = np.asarray(picked, dtype=np.int64)
    return order // scores.shape[1], order % scores.shape[1]


def fine_matches(log_assignment: np.ndarray, src_patches: np.ndarray, tgt_patches: np.ndarray,
                 threshold: float = MATCH_PROBABILITY) -> tuple[np.ndarray, np.ndarray]:
    """Point correspondences (C, 2) and their probabilities (C,) from the fine assignment
    (K, P + 1, Q + 1): mutual argmax inside each patch pair above ``threshold``; a point pair
    found in several patch pairs keeps its highest probability."""
    prob = np.exp(log_assignment[:, :-1, :-1])
    best_t = prob.argmax(2)  # (K, P)
    best_s = prob.argmax(1)  # (K, Q)
    k_idx, p_idx = np.indices(best_t.shape)
    score = prob[k_idx, p_idx, best_t]
    keep = (best_s[k_idx, best_t] == p_idx) & (score > threshold)
    src = src_patches[k_idx[keep], p_idx[keep]]
    tgt = tgt_patches[k_idx[keep], best_t[keep]]
    score = score[keep]
    order = np.argsort(-score, kind="stable")
    key = src[order].astype(np.int64) * (int(tgt_patches.max(initial=0)) + 1) + tgt[order]
    _, first = np.unique(key, return_index=True)
    pick = order[np.sort(first)]
    return np.stack([src[pick], tgt[pick]], 1), score[pick]


def encoded_inputs(model: RefineRoITr, sample: PairSample
                   ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Both sides' :func:`stage_inputs` with the encoder's ``point_features`` and
    ``superpoint_features`` added (gradients as the caller's context decides)."""
    src, tgt = stage_inputs(sample, "source"), stage_inputs(sample, "target")
    for side in (src, tgt):
        side["point_features"], side["superpoint_features"] = model.encode(
            side["points"], side["normals"], side["knn"], side["superpoints"],
            side["superpoint_knn"], side["patches"])
    return src, tgt


@torch.no_grad()
def infer(model: RefineRoITr, sample: PairSample, k: int = COARSE_MATCHES
          ) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences (C, 2) (source, target point indices) and scores (C,) of a pair."""
    corr, score, _ = _infer(model, sample, k)
    return corr, score


def _infer(model: RefineRoITr, sample: PairSample, k: int
           ) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`infer` and the coarse precision: the fraction of the selected patch pairs that
    overlap under the ground truth (some source point's nearest target point within the overlap
    radius lies in the target patch; nan without selected pairs)."""
    src, tgt = encoded_inputs(model, sample)
    scores, _, _, fine_s, fine_t = model.coarse(src, tgt)
    cs, ct = select_coarse(scores.numpy(), k, COARSE_PER_SUPERPOINT)
    sp, tp = src["patches"][cs], tgt["patches"][ct]
    nearest = sample.source_nearest[sp]  # (K, P): target point or -1
    hit = (nearest[:, :, None] == tp[:, None, :]).any(2).any(1)
    precision = float(hit.float().mean()) if len(cs) else float("nan")
    log_assignment = model.fine(fine_s, fine_t, sp, tp)
    corr, score = fine_matches(log_assignment.numpy(), sp.numpy(), tp.numpy())
    return corr, score, precision


def umeyama(src: np.ndarray, tgt: np.ndarray, w: np.ndarray, with_scale: bool
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched weighted least-squares similarity (or rigid) fit ``tgt ≈ s R src + t``:
    ``src``, ``tgt`` (B, n, 3), ``w`` (B, n) ≥ 0 → s (B,), R (B, 3, 3), t (B, 3)."""
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-300)
    mu_s = (w[..., None] * src).sum(1)
    mu_t = (w[..., None] * tgt).sum(1)
    a, b = src - mu_s[:, None], tgt - mu_t[:, None]
    cov = np.einsum("bn,bni,bnj->bij", w, b, a)
    u, d, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    sign[sign == 0] = 1.0
    diag = np.stack([np.ones_like(sign), np.ones_like(sign), sign], 1)
    rot = u @ (diag[:, :, None] * vt)
    if with_scale:
        var = (w * (a ** 2).sum(-1)).sum(1)
        scale = (d * diag).sum(1) / np.maximum(var, 1e-300)
    else:
        scale = np.ones(src.shape[0])
    trans = mu_t - scale[:, None] * np.einsum("bij,bj->bi", rot, mu_s)
    return scale, rot, trans


def ransac(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray, with_scale: bool,
           rng: np.random.Generator) -> Similarity | None:
    """Weighted RANSAC over correspondences ``src[i] ↔ tgt[i]`` (C, 3): triples drawn with
    probability ∝ weight, the hypothesis with most inliers (< :data:`RANSAC_THRESHOLD`), then
    three rounds of weighted Umeyama on its inliers. ``None`` with fewer than 3 points."""
    if src.shape[0] < 3:
        return None
    p = np.maximum(weights, 1e-12)
    p = p / p.sum()
    if src.shape[0] > RANSAC_MAX_CORRESPONDENCES:
        keep = rng.choice(src.shape[0], RANSAC_MAX_CORRESPONDENCES, replace=False, p=p)
        src, tgt, weights = src[keep], tgt[keep], weights[keep]
        p = np.maximum(weights, 1e-12)
        p = p / p.sum()
    tri = rng.choice(src.shape[0], size=(RANSAC_HYPOTHESES, 3), p=p)
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    if tri.shape[0] == 0:
        return None
    s, r, t = umeyama(src[tri], tgt[tri], np.ones(tri.shape), with_scale)
    moved = s[:, None, None] * np.einsum("bij,nj->bni", r, src) + t[:, None]
    inliers = np.linalg.norm(moved - tgt[None], axis=-1) < RANSAC_THRESHOLD
    best = int(np.argmax(inliers.sum(1)))
    mask = inliers[best]
    est = Similarity(float(s[best]), r[best], t[best])
    for _ in range(3):
        if mask.sum() < 3:
            break
        s1, r1, t1 = umeyama(src[mask][None], tgt[mask][None], weights[mask][None], with_scale)
        est = Similarity(float(s1[0]), r1[0], t1[0])
        moved = est.scale * src @ est.rotation.T + est.translation
        mask = np.linalg.norm(moved - tgt, axis=1) < RANSAC_THRESHOLD
    return est


def rotation_error_deg(est: np.ndarray, gt: np.ndarray) -> float:
    """Geodesic angle of ``estᵀ gt`` in degrees from trace and skew part (as metrics.rs)."""
    m = est.T @ gt
    cos = (np.trace(m) - 1.0) / 2.0
    sin = 0.5 * np.linalg.norm([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return float(np.degrees(np.arctan2(sin, cos)))


@dataclass(frozen=True)
class PairResult:
    """Metrics of one validation pair (errors are ``inf`` when no transform was found)."""

    name: str
    mode: str
    correspondences: int
    inlier_ratio: float
    rotation_error_deg: float
    translation_error: float
    scale_error: float
    coarse_precision: float = float("nan")

    @property
    def recalled(self) -> bool:
        """Counts toward RR."""
        return self.rotation_error_deg < RR_ROTATION_DEG and self.translation_error < RR_TRANSLATION


def evaluate_pair(model: RefineRoITr, sample: PairSample, rng: np.random.Generator
                  ) -> PairResult:
    """Registers a validation pair and scores it against the ground truth."""
    corr, score, precision = _infer(model, sample, COARSE_MATCHES)
    sp = sample.source.points.numpy().astype(np.float64)
    tp = sample.target.points.numpy().astype(np.float64)
    ir = 0.0
    est = None
    if corr.shape[0]:
        a, b = sp[corr[:, 0]], tp[corr[:, 1]]
        ir = float((np.linalg.norm(sample.gt_apply(a) - b, axis=1) < IR_TAU).mean())
        est = ransac(a, b, score, sample.record.mode == "sim3", rng)
    if est is None:
        inf = float("inf")
        return PairResult(sample.record.name, sample.record.mode, corr.shape[0], ir, inf, inf,
                          inf, precision)
    return PairResult(
        name=sample.record.name, mode=sample.record.mode, correspondences=corr.shape[0],
        inlier_ratio=ir, rotation_error_deg=rotation_error_deg(est.rotation, sample.gt_rotation),
        translation_error=float(np.linalg.norm(est.translation - sample.gt_translation)),
        scale_error=abs(est.scale / sample.gt_scale - 1.0), coarse_precision=precision)


def summarise(results: list[PairResult]) -> dict[str, float]:
    """IR (mean), FMR and RR over all pairs and RR per mode, as fractions."""
    def rate(rs: list[PairResult]) -> float:
        return float(np.mean([r.recalled for r in rs])) if rs else float("nan")

    return {
        "ir": float(np.mean([r.inlier_ratio for r in results])) if results else float("nan"),
        "fmr": float(np.mean([r.inlier_ratio > FMR_THRESHOLD for r in results]))
        if results else float("nan"),
        "rr": rate(results),
        "rr_se3": rate([r for r in results if r.mode == "se3"]),
        "rr_sim3": rate([r for r in results if r.mode == "sim3"]),
        "correspondences": float(np.mean([r.correspondences for r in results]))
        if results else float("nan"),
        "coarse_precision": float(np.nanmean([r.coarse_precision for r in results]))
        if results else float("nan"),
    }
