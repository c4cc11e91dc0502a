"""Point-cloud preparation, mirroring the Rust pipeline.

The Rust code is the reference: ``model/src/prepare.rs`` (``robust_scale``, ``prepare``,
``normalise_pair``) and ``model/src/normals.rs`` (PCA normals oriented toward the viewpoint).
Anything changed there must be changed here, or the network sees a different input
distribution at inference than in training.

Frames and units: inputs are in a map's own frame (map units). ``normalise`` returns points in
the *normalised* frame ``x_n = (x_map − centroid) / unit``; normals are unchanged (the
normalisation has no rotation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .neighbourhoods import nearest_with_self

#: Points farther than this many median distances from the coordinate-wise median are left out
#: of the centroid and scale statistics (``ROBUST_RADIUS_FACTOR`` in prepare.rs).
ROBUST_RADIUS_FACTOR = 5.0
#: Neighbours of a PCA normal, the point itself included (paper: 33, as Open3D in RoITr).
NORMAL_NEIGHBOURS = 33
#: Fewest points a cloud may have (``MIN_POINTS`` in prepare.rs).
MIN_POINTS = 8


class DegenerateCloud(ValueError):
    """The cloud is too small, or its robust core is a point or a line."""


@dataclass(frozen=True)
class RobustScale:
    """Robust location and scale of a cloud, in the cloud's own frame and units."""

    centroid: np.ndarray  # (3,) float64, mean of the robust core
    sigma: float  # standard deviation of the core along its main axis
    unit: float  # sigma / √2: map units per normalised unit


def robust_scale(points: np.ndarray) -> RobustScale:
    """Robust centroid and σ/√2 unit of ``points`` (N, 3), exactly as ``prepare::robust_scale``.

    1. ``m`` = coordinate-wise upper median; 2. ``d_i = |p_i − m|``, ``ρ`` = upper median of
    ``d`` (of the non-zero ``d`` when at most half are non-zero); 3. core = ``d ≤ 5ρ``;
    4. centroid = core mean, ``σ² = λ_max`` of the core covariance, unit = ``σ/√2``.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < MIN_POINTS:
        raise DegenerateCloud(f"{p.shape[0]} points; at least {MIN_POINTS} are needed")
    if not np.isfinite(p).all():
        raise DegenerateCloud("non-finite coordinates")
    median = np.array([_upper_median(p[:, a]) for a in range(3)])
    eps = 1e-12 * (1.0 + float(np.abs(p).max()))
    dist = np.linalg.norm(p - median, axis=1)
    positive = dist[dist > eps]
    if positive.size < 2:
        raise DegenerateCloud("all points coincide")
    rho = _upper_median(dist) if positive.size * 2 > dist.size else _upper_median(positive)
    core = p[dist <= ROBUST_RADIUS_FACTOR * rho]
    if core.shape[0] < MIN_POINTS:
        raise DegenerateCloud("robust core too small")
    centroid = core.mean(axis=0)
    c = core - centroid
    eig = np.sort(np.linalg.eigvalsh(c.T @ c / core.shape[0]))[::-1]
    sigma = float(np.sqrt(max(eig[0], 0.0)))
    if not np.isfinite(sigma) or sigma <= eps or eig[1] <= 1e-12 * eig[0]:
        raise DegenerateCloud("robust core is a point or a line")
    return RobustScale(centroid=centroid, sigma=sigma, unit=sigma / np.sqrt(2.0))


def _upper_median(v: np.ndarray) -> float:
    """Element ``len(v) // 2`` of the sorted values (the upper median for even counts)."""
    return float(np.partition(v, v.size // 2)[v.size // 2])


def subsample(n: int, limit: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform subsample of ``range(n)`` without replacement, ``min(n, limit)`` indices in
    increasing order (same distribution as ``prepare::subsample_indices``; not the same draw)."""
    if n <= limit:
        return np.arange(n)
    return np.sort(rng.choice(n, size=limit, replace=False))


def pca_normals(points: np.ndarray, viewpoints: np.ndarray, centre: np.ndarray,
                k: int = NORMAL_NEIGHBOURS) -> np.ndarray:
    """Unit PCA normals (N, 3) over the ``k`` nearest neighbours (self included), oriented so
    that ``n · (viewpoint − p) ≥ 0``; where the viewpoint equals the point, away from
    ``centre``. Degenerate neighbourhoods fall back to the orientation direction (as
    ``normals::orient``). All arrays in one frame, float64."""
    p = np.asarray(points, dtype=np.float64)
    k = min(max(k, 3), p.shape[0])
    pt = torch.from_numpy(p)
    idx = nearest_with_self(pt, pt, torch.arange(p.shape[0]), k).numpy()
    nb = p[idx]  # (N, k, 3)
    c = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c) / k
    trace = np.trace(cov, axis1=1, axis2=2)
    _, vecs = np.linalg.eigh(cov)
    normal = vecs[:, :, 0]  # eigenvector of the smallest eigenvalue
    ok = np.isfinite(trace) & (trace > 0.0)

    eps = 1e-12 * (1.0 + np.abs(p).max(axis=1))
    to_camera = np.asarray(viewpoints, dtype=np.float64) - p
    away = p - centre
    use_camera = np.linalg.norm(to_camera, axis=1) > eps
    direction = np.where(use_camera[:, None], to_camera, away)
    has_dir = use_camera | (np.linalg.norm(away, axis=1) > eps)
    flip = ok & has_dir & (np.einsum("ni,ni->n", normal, direction) < 0.0)
    normal = np.where(flip[:, None], -normal, normal)
    fallback = direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
    normal = np.where(ok[:, None], normal, np.where(has_dir[:, None], fallback, [0.0, 0.0, 1.0]))
    return normal


@dataclass
class PreparedCloud:
    """A cloud prepared in its own frame (``prepare::Prepared``): subsampled points, their
    viewpoints and normals, the indices kept, and the robust statistics of *all* input points."""

    points: np.ndarray  # (n, 3) float64, map frame
    viewpoints: np.ndarray  # (n, 3) float64, map frame
    normals: np.ndarray  # (n, 3) float64, unit
    kept: np.ndarray  # (n,) int64 indices into the input arrays
    scale: RobustScale


def prepare(points: np.ndarray, viewpoints: np.ndarray, max_points: int,
            rng: np.random.Generator) -> PreparedCloud:
    """``prepare::prepare``: robust statistics over all input points, uniform subsample to
    ``max_points``, then PCA normals (k = 33) over the *subsampled* cloud."""
    scale = robust_scale(points)
    kept = subsample(points.shape[0], max(max_points, MIN_POINTS), rng)
    sub = np.asarray(points, dtype=np.float64)[kept]
    vps = np.asarray(viewpoints, dtype=np.float64)[kept]
    normals = pca_normals(sub, vps, scale.centroid)
    return PreparedCloud(points=sub, viewpoints=vps, normals=normals, kept=kept, scale=scale)


def normalise(cloud: PreparedCloud, unit: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and viewpoints in the normalised frame ``(x − centroid) / unit`` (float64)."""
    c = cloud.scale.centroid
    return (cloud.points - c) / unit, (cloud.viewpoints - c) / unit


def pair_units(source: PreparedCloud, target: PreparedCloud, mode: str) -> tuple[float, float]:
    """``prepare::normalise_pair``: SE(3) normalises both clouds with the source's unit (so the
    normalised transform stays rigid), Sim(3) each with its own."""
    if mode == "se3":
        return source.scale.unit, source.scale.unit
    if mode == "sim3":
        return source.scale.unit, target.scale.unit
    raise ValueError(f"unknown mode {mode!r}")
