"""The integer inputs of the network: neighbourhoods, superpoints, patches.

These are computed outside the ONNX graphs (by the Rust pipeline at inference, by this module in
training) so that no top-k runs inside a graph: top-k order among ties differs between runtimes.
``CONTRACT.md`` is the normative description; this module is its Python implementation.

All distances are squared Euclidean distances in the *normalised* frame of one cloud. Ties are
broken by the lower index, as the Rust side does (CONTRACT.md §2): the KD-tree is asked for a
few extra neighbours, each row is re-sorted by (distance, index), and a row whose ties reach past
the extra neighbours is solved exactly by brute force. Ties only occur between exactly
duplicated points (real maps have some: re-triangulated points that coincide).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

#: Neighbours of a point in the point-level PPF attention layers (self excluded).
POINT_NEIGHBOURS = 16
#: Points per superpoint: the number of superpoints is ``max(1, n // POINTS_PER_SUPERPOINT)``.
POINTS_PER_SUPERPOINT = 16
#: Superpoints are drawn among the points within this distance of the normalised origin (the
#: robust centroid), so that far, badly triangulated points (up to 16 % of a real map lie beyond
#: it) do not take the farthest-point picks; all points are candidates when too few are inside.
SUPERPOINT_RADIUS = 5.0
#: Neighbouring superpoints of a superpoint in the coarse PPF attention layers (self excluded).
SUPERPOINT_NEIGHBOURS = 16
#: Points of a patch: the nearest points of a superpoint, itself first (paper: 64).
PATCH_POINTS = 64
#: Superpoints a point interpolates its coarse feature from in the decoder.
UPSAMPLE_NEIGHBOURS = 3


@dataclass
class Neighbourhoods:
    """Index inputs of one cloud (all int64, values index the cloud's own points/superpoints).

    ``knn`` (n, K): the K nearest other points of each point, nearest first.
    ``superpoints`` (m,): indices of the superpoints among the points (FPS order).
    ``superpoint_knn`` (m, Ks): the Ks nearest other superpoints (indices into ``superpoints``).
    ``patches`` (m, P): the P nearest points of each superpoint, the superpoint itself first.
    ``upsample`` (n, U): the U nearest superpoints of each point (indices into ``superpoints``).
    """

    knn: torch.Tensor
    superpoints: torch.Tensor
    superpoint_knn: torch.Tensor
    patches: torch.Tensor
    upsample: torch.Tensor


#: Extra neighbours fetched from the KD-tree so that ties at the k-th place can be ordered.
TIE_MARGIN = 8


def nearest(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (len(query), k) int64 of the k nearest ``points`` of each query, nearest first,
    equal distances in increasing index order (exact)."""
    pts = points.double().numpy()
    q = query.double().numpy()
    n = pts.shape[0]
    kk = min(n, k + TIE_MARGIN)
    tree = cKDTree(pts)
    _, idx = tree.query(q, k=[i + 1 for i in range(kk)])
    idx = np.asarray(idx, dtype=np.int64).reshape(q.shape[0], kk)
    # Squared distances recomputed exactly as the sort key (the tree's are rounded sqrt's).
    d2 = ((pts[idx] - q[:, None, :]) ** 2).sum(-1)
    order = np.lexsort((idx, d2), axis=1)
    idx = np.take_along_axis(idx, order, 1)
    d2 = np.take_along_axis(d2, order, 1)
    if kk < n:
        # A row whose k-th distance equals its last fetched one may have lower-index ties
        # beyond the fetched neighbours: solve those rows by brute force.
        for r in np.nonzero(d2[:, k - 1] >= d2[:, -1])[0]:
            all_d2 = ((pts - q[r]) ** 2).sum(-1)
            full = np.lexsort((np.arange(n), all_d2))
            idx[r, :k] = full[:k]
    return torch.from_numpy(np.ascontiguousarray(idx[:, :k]))


def nearest_others(points: torch.Tensor, k: int) -> torch.Tensor:
    """(n, k) nearest other points of each point: the point's own index is removed by index
    (duplicates of it at distance 0 stay), never by distance."""
    idx = nearest(points, points, k + 1)
    own = idx == torch.arange(points.shape[0])[:, None]
    # Rows where the point itself was not returned (more than k duplicates) drop their last.
    own[:, -1] |= ~own.any(1)
    return idx[~own].reshape(points.shape[0], k)


def nearest_with_self(query: torch.Tensor, points: torch.Tensor, own: torch.Tensor,
                      k: int) -> torch.Tensor:
    """(len(query), k) nearest ``points`` of each query with ``own[i]`` (the query's index among
    ``points``) forced to the first column, the others nearest first."""
    idx = nearest(query, points, k)
    is_own = idx == own[:, None]
    is_own[:, -1] |= ~is_own.any(1)
    rest = idx[~is_own].reshape(query.shape[0], k - 1)
    return torch.cat([own[:, None], rest], 1)


def farthest_point_sampling(points: torch.Tensor, m: int) -> torch.Tensor:
    """``m`` superpoint indices by farthest point sampling among the candidates (the points
    within :data:`SUPERPOINT_RADIUS` of the origin, or all points when fewer than ``m`` are):
    start at the candidate nearest the origin, then repeatedly add the candidate farthest from
    the chosen set (lowest index among equals: ``argmax`` returns the first maximum)."""
    if not 1 <= m <= points.shape[0]:
        raise ValueError(f"cannot pick {m} of {points.shape[0]} points")
    radius2 = (points ** 2).sum(-1)
    candidates = torch.nonzero(radius2 <= SUPERPOINT_RADIUS ** 2)[:, 0]
    if candidates.shape[0] < m:
        candidates = torch.arange(points.shape[0])
    cand = points[candidates]
    chosen = torch.empty(m, dtype=torch.int64)
    chosen[0] = int(torch.argmin(radius2[candidates]))
    gap = ((cand - cand[chosen[0]]) ** 2).sum(-1)
    for i in range(1, m):
        chosen[i] = int(torch.argmax(gap))
        gap = torch.minimum(gap, ((cand - cand[chosen[i]]) ** 2).sum(-1))
    return candidates[chosen]


def superpoint_count(n: int) -> int:
    """Number of superpoints of an n-point cloud."""
    return max(1, n // POINTS_PER_SUPERPOINT)


def build(points: torch.Tensor) -> Neighbourhoods:
    """All index inputs of a cloud from its normalised points (n, 3) float32.

    Sizes are clipped for small clouds: K = min(16, n − 1), Ks = min(16, m − 1) (at least 1,
    a lone superpoint is its own neighbour), P = min(64, n), U = min(3, m).
    """
    with torch.no_grad():
        n = points.shape[0]
        knn = nearest_others(points, min(POINT_NEIGHBOURS, n - 1))
        sp = farthest_point_sampling(points, superpoint_count(n))
        m = sp.shape[0]
        sp_points = points[sp]
        if m > 1:
            sp_knn = nearest_others(sp_points, min(SUPERPOINT_NEIGHBOURS, m - 1))
        else:
            sp_knn = torch.zeros((1, 1), dtype=torch.int64)
        patches = nearest_with_self(sp_points, points, sp, min(PATCH_POINTS, n))
        upsample = nearest(points, sp_points, min(UPSAMPLE_NEIGHBOURS, m))
    return Neighbourhoods(knn=knn, superpoints=sp, superpoint_knn=sp_knn, patches=patches,
                          upsample=upsample)
