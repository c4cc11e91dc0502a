"""RefineRoITr: the rotation-invariant registration network of the ColabSfM paper, sized for CPU.

Architecture (paper Sec. 4 and supplementary; RoITr's structure, written from its description):

* **PPF encoding.** Every local interaction is keyed by the point pair feature
  ``PPF(p1, p2, n1, n2) = [|d|, ∠(n1, d), ∠(n2, d), ∠(n1, n2)]``, ``d = p2 − p1``, which is
  invariant to rotations (and translations) of the cloud. The network never sees coordinates,
  only PPFs, so it is exactly SE(3)-invariant; scale is handled by the σ/√2 normalisation.
* **Encoder e_θ** (per cloud, cacheable): two PPF attention layers (PAL) over each point's 16
  nearest neighbours; an attentional abstraction (AAL) from each superpoint's 64-point patch to
  the superpoint; two PALs over each superpoint's 16 nearest superpoints.
* **Global transformer g_θ**: 3 blocks of geometry-aware self-attention (a rotation-invariant
  embedding of the PPF between every two superpoints of a cloud enters the attention scores,
  ``q_i·k_j + q_i·W r_ij``) followed by cross-attention between the clouds; 4 heads.
* **Coarse matching**: L2-normalised superpoint features, Gaussian correlation
  ``exp(−|f_i − f_j|²)`` with dual normalisation; the top correspondences are picked outside the
  graph (CONTRACT.md).
* **Decoder d_θ** (per cloud): inverse-distance interpolation of the 3 nearest superpoints'
  features, fused with the encoder's point features (skip), one PAL, a linear head.
* **Refinement transformer r_θ**, exactly as the paper: patches ``m × 64 × c`` with c = 64,
  4 layers of single-head self-attention then cross-attention (LightGlue-style interleaving,
  weights shared by the two clouds), each block ``x + MLP([x, attention(x)])`` with the MLP
  ``2c → 2c → c`` and LayerNorm before GELU.
* **Sinkhorn** with a learnable dustbin score on ``⟨x̃_i, ỹ_j⟩ / √c``, log domain.

Sizes, chosen for a 2-core CPU and N ≤ 4096 points per cloud: point features c = 64 (forced
by r_θ, and the point level is the costly one), superpoint features 128 (only N/16 of them, so
width is cheap there), geometric embedding 32 (it is evaluated on all m² superpoint pairs),
3 global blocks (RoITr's depth at the coarsest level), 20 Sinkhorn iterations (the layer is
trained unrolled, so inference must use the same count; the row-marginal error after 20 is
1e-4 on the smoke model's scores and 4e-2 on random N(0, 3²) scores, 100 iterations would cost
5× in the fine stage). 1.77 M parameters.

ONNX constraints honoured here (see model/train/README.md): no atan2 (angles via
``2·atan(|a×b| / (|a||b| + a·b))`` on the better-conditioned half), no ``x + tiny`` epsilons
(``clamp_min`` with eps ≥ 1e-8), no Python-int shapes (every size is taken from a tensor), no
top-k / sort inside a graph.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

#: Floor of squared norms and of denominators (survives both ONNX exporters; see module doc).
EPS = 1e-8


@dataclass(frozen=True)
class NetworkConfig:
    """Layer sizes. The defaults are the trained configuration."""

    point_dim: int = 64  # c of the point level and of r_θ (paper: 64)
    superpoint_dim: int = 128
    geometry_dim: int = 32
    heads: int = 4
    point_layers: int = 2
    superpoint_layers: int = 2
    global_blocks: int = 3
    refine_layers: int = 4  # paper: 4 self+cross layers
    sinkhorn_iterations: int = 20
    # Distance scales (normalised units) dividing |d| in the PPF embeddings of each level: the
    # typical neighbourhood radius at N = 4096 (measured medians: 16-NN 0.11–0.20, patch
    # radius 0.4–1.3, cloud extent ~3).
    point_distance_scale: float = 0.15
    superpoint_distance_scale: float = 0.8
    global_distance_scale: float = 3.0

    def as_dict(self) -> dict:
        """JSON-friendly form (for checkpoints and the manifest)."""
        return asdict(self)


def cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product over the last axis (broadcasting), written out (exports everywhere)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], -1)


def angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle in radians ``[0, π]`` between vectors over the last axis, without atan2.

    With ``s = |a×b|``, ``c = a·b`` and ``|a||b| = √(s² + c²)``: for ``c ≥ 0`` the half-angle
    form ``2·atan(s / (|a||b| + c))``, for ``c < 0`` ``π − 2·atan(s / (|a||b| − c))``; each
    denominator is then ≥ |a||b|, so both ends (0 and π) are exact. Zero vectors give π/2
    (finite, deterministic), and both branches have finite gradients.
    """
    s2 = (cross(a, b) ** 2).sum(-1)
    c = (a * b).sum(-1)
    s = torch.sqrt(s2.clamp_min(EPS))
    norm = torch.sqrt((s2 + c * c).clamp_min(EPS))
    acute = 2.0 * torch.atan(s / (norm + c).clamp_min(EPS))
    obtuse = math.pi - 2.0 * torch.atan(s / (norm - c).clamp_min(EPS))
    return torch.where(c >= 0, acute, obtuse)


def ppf(p1: Tensor, p2: Tensor, n1: Tensor, n2: Tensor) -> Tensor:
    """Point pair features (..., 4): ``[|d|, ∠(n1, d), ∠(n2, d), ∠(n1, n2)]`` with
    ``d = p2 − p1`` (normalised units, radians). Inputs broadcast over leading axes."""
    d = p2 - p1
    dist = torch.sqrt((d * d).sum(-1).clamp_min(EPS))
    return torch.stack([dist, angle(n1, d), angle(n2, d), angle(n1, n2)], -1)


class MessageMLP(nn.Module):
    """The block MLP of the paper: ``[x, message]`` (2c) → 2c → LayerNorm → GELU → c."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.inner = nn.Linear(2 * dim, 2 * dim)
        self.norm = nn.LayerNorm(2 * dim)
        self.act = nn.GELU()
        self.outer = nn.Linear(2 * dim, dim)

    def forward(self, x: Tensor, message: Tensor) -> Tensor:
        """Residual update ``x + MLP([x, message])``."""
        return x + self.outer(self.act(self.norm(self.inner(torch.cat([x, message], -1)))))


class PPFEmbedding(nn.Module):
    """PPF (…, 4) → (…, dim): ``[|d| / scale, angles / π]`` → linear → LayerNorm → GELU →
    linear."""

    def __init__(self, dim: int, distance_scale: float) -> None:
        super().__init__()
        self.register_buffer("scale", torch.tensor([1.0 / distance_scale] + [1.0 / math.pi] * 3))
        self.inner = nn.Linear(4, dim)
        self.norm = nn.LayerNorm(dim)
        self.act = nn.GELU()
        self.outer = nn.Linear(dim, dim)

    def forward(self, f: Tensor) -> Tensor:
        return self.outer(self.act(self.norm(self.inner(f * self.scale))))


class PPFAttention(nn.Module):
    """PPF attention layer (PAL / AAL): each query attends over its neighbours, whose keys and
    values carry the PPF embedding of the (query, neighbour) pair."""

    def __init__(self, dim: int, heads: int, distance_scale: float) -> None:
        super().__init__()
        self.heads = heads
        self.temperature = 1.0 / math.sqrt(dim // heads)
        self.embed = PPFEmbedding(dim, distance_scale)
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.mlp = MessageMLP(dim)

    def forward(self, x: Tensor, pos: Tensor, nrm: Tensor, x_kv: Tensor, pos_kv: Tensor,
                nrm_kv: Tensor, neighbours: Tensor) -> Tensor:
        """``x`` (Q, c), ``pos``/``nrm`` (Q, 3) queries; ``x_kv`` (N, c), ``pos_kv``/``nrm_kv``
        (N, 3) the attended set; ``neighbours`` (Q, K) int64 indices into it. → (Q, c)."""
        e = self.embed(ppf(pos[:, None, :], pos_kv[neighbours], nrm[:, None, :],
                           nrm_kv[neighbours]))  # (Q, K, c)
        q = self.q(x).unflatten(-1, (self.heads, -1))  # (Q, H, d)
        # Keys and values are projected per attended point, then gathered: the same function
        # as projecting the gathered (Q, K, c) features, K times fewer products.
        k = (self.k(x_kv)[neighbours] + e).unflatten(-1, (self.heads, -1))  # (Q, K, H, d)
        v = (self.v(x_kv)[neighbours] + e).unflatten(-1, (self.heads, -1))
        w = torch.softmax((q[:, None] * k).sum(-1) * self.temperature, dim=1)  # (Q, K, H)
        message = (w[..., None] * v).sum(1).flatten(-2)
        return self.mlp(x, message)


class Encoder(nn.Module):
    """e_θ: point features (N, c) and superpoint features (M, c_s) of one cloud."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        c, cs, h = cfg.point_dim, cfg.superpoint_dim, cfg.heads
        self.token = nn.Parameter(torch.randn(c) * 0.1)  # the constant input feature X
        self.point_layers = nn.ModuleList(
            [PPFAttention(c, h, cfg.point_distance_scale) for _ in range(cfg.point_layers)])
        self.abstraction = PPFAttention(c, h, cfg.superpoint_distance_scale)
        self.lift = nn.Linear(c, cs)
        self.superpoint_layers = nn.ModuleList(
            [PPFAttention(cs, h, cfg.superpoint_distance_scale)
             for _ in range(cfg.superpoint_layers)])

    def forward(self, points: Tensor, normals: Tensor, knn: Tensor, superpoints: Tensor,
                superpoint_knn: Tensor, patches: Tensor) -> tuple[Tensor, Tensor]:
        """Shapes and meaning in CONTRACT.md (``encoder`` graph)."""
        x = torch.zeros_like(points[:, :1]) + self.token  # (N, c), shape from a tensor
        for layer in self.point_layers:
            x = layer(x, points, normals, x, points, normals, knn)
        sp, sn = points[superpoints], normals[superpoints]
        s = self.abstraction(x[superpoints], sp, sn, x, points, normals, patches)
        s = self.lift(s)
        for layer in self.superpoint_layers:
            s = layer(s, sp, sn, s, sp, sn, superpoint_knn)
        return x, s


class GeometricSelfAttention(nn.Module):
    """Self-attention over all superpoints of a cloud with the rotation-invariant geometric
    embedding ``r_ij`` (of ``PPF(s_i, s_j)``) in the scores: ``(q_i·k_j + q_i·W_h r_ij)/√d``."""

    def __init__(self, dim: int, heads: int, geometry_dim: int) -> None:
        super().__init__()
        self.heads = heads
        self.temperature = 1.0 / math.sqrt(dim // heads)
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.geometry = nn.Parameter(torch.randn(heads, dim // heads, geometry_dim)
                                     / math.sqrt(dim // heads))
        self.mlp = MessageMLP(dim)

    def forward(self, x: Tensor, r: Tensor) -> Tensor:
        """``x`` (M, c), ``r`` (M, M, g) → (M, c)."""
        q = self.q(x).unflatten(-1, (self.heads, -1)).transpose(0, 1)  # (H, M, d)
        k = self.k(x).unflatten(-1, (self.heads, -1)).transpose(0, 1)
        v = self.v(x).unflatten(-1, (self.heads, -1)).transpose(0, 1)
        content = q @ k.transpose(1, 2)  # (H, M, M)
        qg = (q[:, :, None, :] @ self.geometry[:, None]).squeeze(2)  # (H, M, g)
        geometric = (qg.transpose(0, 1) @ r.transpose(1, 2)).transpose(0, 1)  # (H, M, M)
        w = torch.softmax((content + geometric) * self.temperature, dim=-1)
        message = (w @ v).transpose(0, 1).flatten(-2)
        return self.mlp(x, message)


class CrossAttention(nn.Module):
    """Multi-head cross-attention: ``x`` attends over ``y``; ``x + MLP([x, message])``."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.temperature = 1.0 / math.sqrt(dim // heads)
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.mlp = MessageMLP(dim)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """``x`` (…, L, c), ``y`` (…, S, c) → (…, L, c)."""
        q = self.q(x).unflatten(-1, (self.heads, -1)).transpose(-2, -3)  # (…, H, L, d)
        k = self.k(y).unflatten(-1, (self.heads, -1)).transpose(-2, -3)
        v = self.v(y).unflatten(-1, (self.heads, -1)).transpose(-2, -3)
        w = torch.softmax(q @ k.transpose(-1, -2) * self.temperature, dim=-1)
        message = (w @ v).transpose(-2, -3).flatten(-2)
        return self.mlp(x, message)


class GlobalTransformer(nn.Module):
    """g_θ: blocks of geometric self-attention (each cloud) then cross-attention (both ways);
    weights shared by the two clouds. Returns L2-normalised coarse features."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        cs = cfg.superpoint_dim
        self.geometry = PPFEmbedding(cfg.geometry_dim, cfg.global_distance_scale)
        self.self_layers = nn.ModuleList(
            [GeometricSelfAttention(cs, cfg.heads, cfg.geometry_dim)
             for _ in range(cfg.global_blocks)])
        self.cross_layers = nn.ModuleList(
            [CrossAttention(cs, cfg.heads) for _ in range(cfg.global_blocks)])
        self.head = nn.Linear(cs, cs)

    def forward(self, xs: Tensor, ps: Tensor, ns: Tensor, xt: Tensor, pt: Tensor, nt: Tensor
                ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Superpoint features (M, c_s), positions and normals (M, 3) of both clouds →
        (source features, target features, normalised source, normalised target)."""
        rs = self.geometry(ppf(ps[:, None], ps[None, :], ns[:, None], ns[None, :]))
        rt = self.geometry(ppf(pt[:, None], pt[None, :], nt[:, None], nt[None, :]))
        for self_layer, cross_layer in zip(self.self_layers, self.cross_layers):
            xs, xt = self_layer(xs, rs), self_layer(xt, rt)
            xs, xt = cross_layer(xs, xt), cross_layer(xt, xs)
        return xs, xt, l2_normalise(self.head(xs)), l2_normalise(self.head(xt))


def l2_normalise(x: Tensor) -> Tensor:
    """Unit vectors over the last axis (zero vectors stay ~0)."""
    return x / torch.sqrt((x * x).sum(-1, keepdim=True).clamp_min(EPS))


def coarse_scores(fs: Tensor, ft: Tensor) -> Tensor:
    """Dual-normalised Gaussian correlation (Ms, Mt) of unit features:
    ``S = exp(−|f_i − f_j|²)``, scores ``S / ΣrowS · S / ΣcolS`` in (0, 1]."""
    s = torch.exp(2.0 * (fs @ ft.T) - 2.0)
    return (s / s.sum(1, keepdim=True)) * (s / s.sum(0, keepdim=True))


class Decoder(nn.Module):
    """d_θ: fine point features (N, c) from coarse features and the encoder's point features."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        c = cfg.point_dim
        self.lower = nn.Linear(cfg.superpoint_dim, c)
        self.fuse = MessageMLP(c)
        self.layer = PPFAttention(c, cfg.heads, cfg.point_distance_scale)
        self.head = nn.Linear(c, c)

    def forward(self, skip: Tensor, coarse: Tensor, points: Tensor, normals: Tensor,
                knn: Tensor, superpoints: Tensor, upsample: Tensor) -> Tensor:
        """``skip`` (N, c) encoder point features, ``coarse`` (M, c_s) global-transformer
        superpoint features, ``upsample`` (N, U) nearest superpoints of each point."""
        d2 = ((points[:, None, :] - points[superpoints][upsample]) ** 2).sum(-1)  # (N, U)
        w = 1.0 / torch.sqrt(d2.clamp_min(EPS))
        w = w / w.sum(1, keepdim=True)
        up = (w[..., None] * self.lower(coarse)[upsample]).sum(1)
        x = self.fuse(skip, up)
        x = self.layer(x, points, normals, x, points, normals, knn)
        return self.head(x)


class LocalAttention(nn.Module):
    """One block of r_θ: single-head attention of dim c (``x`` over ``y``), stacked with its
    input into the MLP 2c → 2c → c (LayerNorm before GELU), residual."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.temperature = 1.0 / math.sqrt(dim)
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.mlp = MessageMLP(dim)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """``x`` (K, P, c), ``y`` (K, Q, c) → (K, P, c)."""
        q, k = self.q(x), self.k(y)
        w = torch.softmax(q @ k.transpose(1, 2) * self.temperature, dim=-1)
        return self.mlp(x, w @ self.v(y))


class RefinementTransformer(nn.Module):
    """r_θ: interleaved self / cross local attention on matched patches; weights shared by the
    two clouds."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        c = cfg.point_dim
        self.self_layers = nn.ModuleList([LocalAttention(c) for _ in range(cfg.refine_layers)])
        self.cross_layers = nn.ModuleList([LocalAttention(c) for _ in range(cfg.refine_layers)])
        self.head = nn.Linear(c, c)

    def forward(self, gx: Tensor, gy: Tensor) -> tuple[Tensor, Tensor]:
        """Patch features (K, P, c), (K, Q, c) → refined (same shapes)."""
        for self_layer, cross_layer in zip(self.self_layers, self.cross_layers):
            gx, gy = self_layer(gx, gx), self_layer(gy, gy)
            gx, gy = cross_layer(gx, gy), cross_layer(gy, gx)
        return self.head(gx), self.head(gy)


def logsumexp(x: Tensor, dim: int) -> Tensor:
    """``log Σ exp`` over ``dim``, written out: ONNX Runtime's ReduceLogSumExp was 3× slower
    than ReduceMax + Exp + ReduceSum + Log in the Sinkhorn loop (measured, 1 thread)."""
    m = x.amax(dim, keepdim=True)
    return (torch.log(torch.exp(x - m).sum(dim, keepdim=True)) + m).squeeze(dim)


def log_optimal_transport(scores: Tensor, dustbin: Tensor, iterations: int) -> Tensor:
    """Log-domain Sinkhorn with a dustbin row and column (SuperGlue's formulation).

    ``scores`` (K, P, Q) and the scalar ``dustbin`` score; returns the log assignment
    (K, P + 1, Q + 1). In probability, each of the P real rows and Q real columns sums to 1;
    the dustbin row sums to Q and the dustbin column to P. ``exp`` of a real entry is the
    probability that the two points match.
    """
    col = torch.zeros_like(scores[:, :, :1]) + dustbin  # (K, P, 1)
    row = torch.zeros_like(scores[:, :1, :]) + dustbin  # (K, 1, Q)
    corner = torch.zeros_like(scores[:, :1, :1]) + dustbin
    z = torch.cat([torch.cat([scores, col], 2), torch.cat([row, corner], 2)], 1)
    ones_p = torch.ones_like(scores[0, :, 0])  # (P,)
    ones_q = torch.ones_like(scores[0, 0, :])  # (Q,)
    p, q = ones_p.sum(), ones_q.sum()
    norm = -torch.log(p + q)
    log_mu = torch.cat([ones_p * norm, (torch.log(q) + norm)[None]])  # (P + 1,)
    log_nu = torch.cat([ones_q * norm, (torch.log(p) + norm)[None]])  # (Q + 1,)
    u = torch.zeros_like(z[:, :, 0])
    v = torch.zeros_like(z[:, 0, :])
    for _ in range(iterations):
        u = log_mu - logsumexp(z + v[:, None, :], 2)
        v = log_nu - logsumexp(z + u[:, :, None], 1)
    return z + u[:, :, None] + v[:, None, :] - norm


class RefineRoITr(nn.Module):
    """The whole network as three stages with the graph boundaries of CONTRACT.md:
    :meth:`encode` (per cloud), :meth:`coarse` (per pair) and :meth:`fine` (per pair, on the
    patches of the selected coarse correspondences)."""

    def __init__(self, cfg: NetworkConfig = NetworkConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.transformer = GlobalTransformer(cfg)
        self.decoder = Decoder(cfg)
        self.refinement = RefinementTransformer(cfg)
        self.dustbin = nn.Parameter(torch.tensor(1.0))

    def encode(self, points: Tensor, normals: Tensor, knn: Tensor, superpoints: Tensor,
               superpoint_knn: Tensor, patches: Tensor) -> tuple[Tensor, Tensor]:
        """→ (point_features (N, c), superpoint_features (M, c_s))."""
        return self.encoder(points, normals, knn, superpoints, superpoint_knn, patches)

    def coarse(self, src: dict[str, Tensor], tgt: dict[str, Tensor]
               ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Each side: ``points``, ``normals``, ``knn``, ``superpoints``, ``upsample``,
        ``point_features``, ``superpoint_features``. → (coarse_scores (Ms, Mt), source and
        target unit coarse features (M, c_s), source and target fine features (N, c))."""
        sp, sn = src["points"][src["superpoints"]], src["normals"][src["superpoints"]]
        tp, tn = tgt["points"][tgt["superpoints"]], tgt["normals"][tgt["superpoints"]]
        xs, xt, fs, ft = self.transformer(src["superpoint_features"], sp, sn,
                                          tgt["superpoint_features"], tp, tn)

        def decode(side: dict[str, Tensor], coarse: Tensor) -> Tensor:
            return self.decoder(side["point_features"], coarse, side["points"], side["normals"],
                                side["knn"], side["superpoints"], side["upsample"])

        return coarse_scores(fs, ft), fs, ft, decode(src, xs), decode(tgt, xt)

    def fine(self, src_fine: Tensor, tgt_fine: Tensor, src_patches: Tensor,
             tgt_patches: Tensor) -> Tensor:
        """Fine features (N, c) of both clouds and the matched patches (K, P), (K, Q) point
        indices → log assignment (K, P + 1, Q + 1) (last row / column: dustbins)."""
        gx, gy = self.refinement(src_fine[src_patches], tgt_fine[tgt_patches])
        scores = gx @ gy.transpose(1, 2) * (1.0 / math.sqrt(self.cfg.point_dim))
        return log_optimal_transport(scores, self.dustbin, self.cfg.sinkhorn_iterations)


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
