"""Training losses: overlap-aware circle loss ``L_s`` on superpoints and the Sinkhorn NLL ``L_p``.

``L_s`` (paper Sec. 4, after RoITr / GeoTransformer): for superpoint patches i (source) and j
(target) with ground-truth overlap ``o_ij``, pairs with ``o_ij > 0.1`` are positives and pairs
with ``o_ij = 0`` negatives. With feature distances ``d_ij = |f_i − f_j|`` of unit features,

    L_i = softplus( logsumexp_{j∈P_i} γ·w⁺_ij·(d_ij − Δ⁺) + logsumexp_{j∈N_i} γ·w⁻_ij·(Δ⁻ − d_ij) ) / γ

with weights ``w⁺ = √o_ij · [d_ij − O⁺]₊`` (the overlap-aware part) and ``w⁻ = [O⁻ − d_ij]₊``,
both treated as constants; averaged over rows with at least one positive and one negative,
then the same over columns, and the two means averaged. Δ⁺ = O⁺ = 0.1, Δ⁻ = O⁻ = 1.4, γ = 24.

``L_p`` has two label rules (``train --fine-labels``):

* ``pairs`` (the models trained until 2026-12-22): for each ground-truth patch pair, the negative
  log-likelihood under the Sinkhorn assignment of the one-to-one ground-truth correspondences
  inside the pair, the unmatched rows going to the dustbin column and the unmatched columns to
  the dustbin row, averaged over all these entries. On real SfM pairs only ~13 % of a patch's
  rows hold such a correspondence, while ~36 % of them have a target point of the patch within
  τ = 0.1: two partial maps re-triangulate *different* points of one surface. So most rows teach
  "dustbin", a third of those wrongly, and the mean is dominated by them (measured with
  ``probe``: the matched rows' NLL rose while ``L_p`` fell).
* ``radius`` (the default): a row's positives are every target point of the patch within
  :data:`FINE_POSITIVE_RADIUS` of it under the ground truth (τ of the inlier ratio), and the row's
  term is ``−log Σ_positives P`` (likewise for columns); rows and columns whose nearest point of
  the other patch is farther than :data:`FINE_FREE_RADIUS` go to the dustbin; those in between
  are not labelled. The matched and the dustbin terms are averaged separately and added, so the
  few matched rows are not outweighed.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn.functional import softplus

from .network import EPS

#: Patch pairs with a larger ground-truth overlap are positives of the circle loss.
POSITIVE_OVERLAP = 0.1
POSITIVE_MARGIN = 0.1
NEGATIVE_MARGIN = 1.4
POSITIVE_OPTIMUM = 0.1
NEGATIVE_OPTIMUM = 1.4
LOG_SCALE = 24.0
#: ``radius`` labels: a target point this close to a source point (normalised target units, under
#: the ground truth) is one of its positives (the inlier ratio's τ).
FINE_POSITIVE_RADIUS = 0.1
#: ``radius`` labels: a point whose nearest point of the other patch is farther goes to the dustbin.
FINE_FREE_RADIUS = 0.2


def patch_overlaps(src_patches: Tensor, tgt_patches: Tensor, source_nearest: Tensor,
                   target_nearest: Tensor) -> Tensor:
    """Ground-truth overlap (Ms, Mt) of every source patch with every target patch.

    ``source_nearest[a]`` is the target point nearest to source point a under the ground truth
    (−1 when none is within the overlap radius), ``target_nearest`` the converse. The overlap of
    patches i and j is the mean of the fraction of patch i's points whose nearest target point
    lies in patch j and the fraction of patch j's points whose nearest source point lies in i.
    """
    ms, p = src_patches.shape
    mt, q = tgt_patches.shape
    ns, nt = source_nearest.shape[0], target_nearest.shape[0]
    in_src = torch.zeros(ms, ns + 1, device=src_patches.device)  # column ns: "no neighbour"
    in_src.scatter_(1, src_patches, 1.0)
    in_tgt = torch.zeros(mt, nt + 1, device=tgt_patches.device)
    in_tgt.scatter_(1, tgt_patches, 1.0)
    s_nn = torch.where(source_nearest < 0, torch.full_like(source_nearest, nt), source_nearest)
    t_nn = torch.where(target_nearest < 0, torch.full_like(target_nearest, ns), target_nearest)
    # counts[i, j] = Σ_a [a ∈ patch_i] [nn(a) ∈ patch_j]
    src_to_tgt = in_src[:, :ns] @ in_tgt[:, s_nn].T
    tgt_to_src = in_tgt[:, :nt] @ in_src[:, t_nn].T
    return 0.5 * (src_to_tgt / p + tgt_to_src.T / q)


def circle_loss(fs: Tensor, ft: Tensor, overlap: Tensor) -> Tensor:
    """Overlap-aware circle loss of unit coarse features ``fs`` (Ms, c), ``ft`` (Mt, c) given the
    patch overlaps (Ms, Mt). Returns 0 (with a graph) when no row or column has both a positive
    and a negative."""
    d = torch.sqrt((2.0 - 2.0 * fs @ ft.T).clamp_min(EPS))
    pos = overlap > POSITIVE_OVERLAP
    neg = overlap == 0
    with torch.no_grad():
        w_pos = (d - POSITIVE_OPTIMUM).clamp_min(0.0) * torch.sqrt(overlap)
        w_neg = (NEGATIVE_OPTIMUM - d).clamp_min(0.0)
    # Masked entries get a large finite negative, not −inf: a row of −inf would give NaN
    # gradients in logsumexp even where the row is later discarded.
    lp = (LOG_SCALE * w_pos * (d - POSITIVE_MARGIN)).masked_fill(~pos, -1e9)
    ln = (LOG_SCALE * w_neg * (NEGATIVE_MARGIN - d)).masked_fill(~neg, -1e9)
    terms = []
    for dim in (1, 0):
        valid = pos.any(dim) & neg.any(dim)
        if valid.any():
            z = torch.logsumexp(lp, dim) + torch.logsumexp(ln, dim)
            terms.append((softplus(z[valid]) / LOG_SCALE).mean())
    if not terms:
        return d.sum() * 0.0
    return sum(terms) / len(terms)


def patch_matches(src_patches: Tensor, tgt_patches: Tensor, partner: Tensor) -> Tensor:
    """(K, P, Q) bool: point p of source patch k and point q of target patch k are a
    ground-truth correspondence. ``partner[a]`` is the target point of source point a, −1 if
    none."""
    return partner[src_patches][:, :, None] == tgt_patches[:, None, :]


def matching_nll(log_assignment: Tensor, matches: Tensor) -> Tensor:
    """``L_p``: mean negative log-likelihood of the ground truth under the Sinkhorn assignment
    (K, P + 1, Q + 1), ``matches`` (K, P, Q) bool."""
    real = log_assignment[:, :-1, :-1]
    rows_free = ~matches.any(2)  # (K, P) → dustbin column
    cols_free = ~matches.any(1)  # (K, Q) → dustbin row
    total = (-(real * matches).sum() - (log_assignment[:, :-1, -1] * rows_free).sum()
             - (log_assignment[:, -1, :-1] * cols_free).sum())
    count = matches.sum() + rows_free.sum() + cols_free.sum()
    return total / count.clamp_min(1)


def radius_labels(src_points: Tensor, tgt_points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``radius`` labels of K patch pairs from their points in one frame, ``src_points`` (K, P, 3)
    (the source patch under the ground truth) and ``tgt_points`` (K, Q, 3): (positives (K, P, Q)
    bool, free rows (K, P) bool, free columns (K, Q) bool)."""
    d = torch.cdist(src_points, tgt_points)
    return (d < FINE_POSITIVE_RADIUS, d.amin(2) >= FINE_FREE_RADIUS,
            d.amin(1) >= FINE_FREE_RADIUS)


def radius_nll(log_assignment: Tensor, positives: Tensor, rows_free: Tensor,
               cols_free: Tensor) -> Tensor:
    """``L_p`` with ``radius`` labels: the mean of ``−log Σ_positives P`` over rows and columns
    with a positive, plus the mean dustbin NLL over free rows and columns (each 0 when empty)."""
    real = log_assignment[:, :-1, :-1]
    masked = real.masked_fill(~positives, -1e9)
    matched = torch.cat([-torch.logsumexp(masked, 2)[positives.any(2)],
                         -torch.logsumexp(masked, 1)[positives.any(1)]])
    dustbin = torch.cat([-log_assignment[:, :-1, -1][rows_free],
                         -log_assignment[:, -1, :-1][cols_free]])
    zero = log_assignment.sum() * 0.0
    return ((matched.mean() if matched.numel() else zero)
            + (dustbin.mean() if dustbin.numel() else zero))
