"""Registration pairs from ``colabsfm dataset make|synth`` output, ready for the network.

On disk (see ``model/src/dataset/export.rs``): ``ROOT/index.json`` lists pair folders;
``ROOT/<pair>/gt.json`` holds ``target_from_source`` in *map* frames (``x_t = s·R·x_s + t``),
``mode``, ``overlap``, ``scene``, ``kind``; ``ROOT/<pair>/train/{source,target}_{points,
viewpoints,normals}.npy`` ('<f4', (N, 3), map frame, un-normalised) and ``*_scene_ids.npy``
('<i8'; equal ids across source and target are ground-truth correspondences).

A loaded :class:`PairSample` is in the *normalised* frames of ``prepare.normalise``; its
``gt_*`` fields map the normalised source frame into the normalised target frame. The exported
``*_normals.npy`` are not used: they were estimated on the full partial, whereas the Rust
pipeline estimates normals after subsampling, so ``prepare.prepare`` recomputes them the same way.

Sampling: trajectory and random-point partials are equally weighted (a kind is drawn first,
then a pair of that kind). Training pairs get a random rotation of each cloud and, for Sim(3)
pairs, an independent random scale of each cloud (log-uniform in [1/2, 2]); SE(3) pairs keep
one scale for both clouds, which the normalisation makes irrelevant, so none is drawn. A
translation is not drawn either: normalisation centres each cloud. Validation pairs are used
as written, with a fixed subsampling seed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from . import neighbourhoods, prepare

#: Scenes held out for validation by default (never trained on).
VALIDATION_SCENES = ("megadepth_5014", "tello_lab_run1")
#: A source point and a target point closer than this (normalised target units, after the
#: ground-truth transform) and mutually nearest are a correspondence even without equal scene
#: ids (the RANSAC inlier threshold of the supplementary).
MATCH_RADIUS = 0.05
#: Points with equal scene ids are a correspondence only when this close after the ground-truth
#: transform (τ_IR): re-triangulation from different images moves some points far (measured on
#: real pairs: median 0.02–0.04, 95th percentile up to 0.3, maximum ~2 normalised units).
SCENE_ID_RADIUS = 0.1
#: A point "overlaps" the other cloud when its nearest point there is this close (the paper's
#: overlap τ); used for the patch overlaps of the circle loss.
OVERLAP_RADIUS = 0.1
#: Sim(3) augmentation: each cloud is scaled by exp(U(−log 2, log 2)).
SCALE_AUGMENTATION = 2.0


@dataclass(frozen=True)
class PairRecord:
    """One pair on disk and its ground truth (map frames)."""

    path: Path
    name: str
    scene: str
    kind: str  # "trajectory" | "random_points"
    mode: str  # "se3" | "sim3"
    overlap: float
    scale: float
    rotation: np.ndarray  # (3, 3) float64
    translation: np.ndarray  # (3,) float64


@dataclass
class CloudSample:
    """One prepared cloud in its normalised frame."""

    points: torch.Tensor  # (n, 3) float32, normalised frame
    normals: torch.Tensor  # (n, 3) float32, unit
    scene_ids: np.ndarray  # (n,) int64
    nb: neighbourhoods.Neighbourhoods


@dataclass
class PairSample:
    """A pair ready for the network, with ground truth between the normalised frames."""

    record: PairRecord
    source: CloudSample
    target: CloudSample
    gt_scale: float
    gt_rotation: np.ndarray  # (3, 3) float64
    gt_translation: np.ndarray  # (3,) float64
    correspondences: torch.Tensor  # (C, 2) int64 (source, target) point indices, one-to-one
    source_nearest: torch.Tensor  # (Ns,) int64 nearest target point within OVERLAP_RADIUS, or -1
    target_nearest: torch.Tensor  # (Nt,) int64 nearest source point within OVERLAP_RADIUS, or -1

    def gt_apply(self, source_points: np.ndarray) -> np.ndarray:
        """Source points (normalised source frame) in the normalised target frame."""
        return self.gt_scale * source_points @ self.gt_rotation.T + self.gt_translation

    def gt_apply_tensor(self, source_points: torch.Tensor) -> torch.Tensor:
        """:meth:`gt_apply` of a float32 tensor, on its device."""
        rot = torch.as_tensor(self.gt_rotation, dtype=torch.float32, device=source_points.device)
        trans = torch.as_tensor(self.gt_translation, dtype=torch.float32,
                                device=source_points.device)
        return self.gt_scale * source_points @ rot.T + trans

    def to(self, device: torch.device | str) -> "PairSample":
        """A copy with every tensor on ``device`` (the numpy fields stay on the host)."""
        def moved(obj):
            return replace(obj, **{f.name: getattr(obj, f.name).to(device) for f in fields(obj)
                                   if isinstance(getattr(obj, f.name), torch.Tensor)})
        return replace(moved(self), source=replace(moved(self.source), nb=moved(self.source.nb)),
                       target=replace(moved(self.target), nb=moved(self.target.nb)))


def read_index(root: Path) -> list[PairRecord]:
    """The pairs of one dataset folder (``ROOT/index.json``, or ``ROOT/pairs/index.json`` as
    written by ``dataset synth``)."""
    root = Path(root)
    if not (root / "index.json").exists() and (root / "pairs" / "index.json").exists():
        root = root / "pairs"
    names = json.loads((root / "index.json").read_text())
    records = []
    for name in names:
        gt = json.loads((root / name / "gt.json").read_text())
        records.append(PairRecord(
            path=root / name, name=name, scene=gt["scene"], kind=gt["kind"], mode=gt["mode"],
            overlap=float(gt["overlap"]), scale=float(gt["scale"]),
            rotation=np.asarray(gt["rotation"], dtype=np.float64),
            translation=np.asarray(gt["translation"], dtype=np.float64)))
    return records


def split(records: list[PairRecord], validation_scenes: tuple[str, ...]
          ) -> tuple[list[PairRecord], list[PairRecord]]:
    """(training, validation) by scene name: a scene is in exactly one of them."""
    held = set(validation_scenes)
    return ([r for r in records if r.scene not in held], [r for r in records if r.scene in held])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed rotation matrix (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _load_side(path: Path, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    train = path / "train"
    return (np.load(train / f"{side}_points.npy").astype(np.float64),
            np.load(train / f"{side}_viewpoints.npy").astype(np.float64),
            np.load(train / f"{side}_scene_ids.npy").astype(np.int64))


def ground_truth_correspondences(gt_src: np.ndarray, tgt: np.ndarray, src_ids: np.ndarray,
                                 tgt_ids: np.ndarray) -> torch.Tensor:
    """One-to-one correspondences (C, 2) between subsampled clouds.

    ``gt_src`` are the source points in the normalised target frame. First equal scene ids
    closer than :data:`SCENE_ID_RADIUS`; then, among the points left unmatched on both sides,
    mutual nearest neighbours closer than :data:`MATCH_RADIUS`.
    """
    _, si, ti = np.intersect1d(src_ids, tgt_ids, assume_unique=False, return_indices=True)
    close = np.linalg.norm(gt_src[si] - tgt[ti], axis=1) < SCENE_ID_RADIUS
    si, ti = si[close], ti[close]
    free_s = np.ones(len(gt_src), bool)
    free_t = np.ones(len(tgt), bool)
    free_s[si] = False
    free_t[ti] = False
    pairs = [np.stack([si, ti], 1)]
    fs, ft = np.flatnonzero(free_s), np.flatnonzero(free_t)
    if fs.size and ft.size:
        a = torch.from_numpy(gt_src[fs])
        b = torch.from_numpy(tgt[ft])
        nn_ab = neighbourhoods.nearest(a, b, 1)[:, 0]
        nn_ba = neighbourhoods.nearest(b, a, 1)[:, 0]
        mutual = nn_ba[nn_ab] == torch.arange(a.shape[0])
        near = ((a - b[nn_ab]) ** 2).sum(-1) < MATCH_RADIUS ** 2
        keep = (mutual & near).numpy()
        pairs.append(np.stack([fs[keep], ft[nn_ab.numpy()[keep]]], 1))
    return torch.from_numpy(np.concatenate(pairs).astype(np.int64))


def nearest_within(a: np.ndarray, b: np.ndarray, radius: float) -> torch.Tensor:
    """For each point of ``a``, the index of its nearest point of ``b`` if closer than
    ``radius``, else −1 (both in one frame)."""
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    nn = neighbourhoods.nearest(ta, tb, 1)[:, 0]
    far = ((ta - tb[nn]) ** 2).sum(-1) >= radius ** 2
    return torch.where(far, torch.full_like(nn, -1), nn)


def load_pair(record: PairRecord, max_points: int, rng: np.random.Generator,
              augment: bool) -> PairSample:
    """Loads, augments, prepares and normalises one pair and builds its index inputs and
    ground-truth correspondences."""
    s_pts, s_vps, s_ids = _load_side(record.path, "source")
    t_pts, t_vps, t_ids = _load_side(record.path, "target")
    scale, rot, trans = record.scale, record.rotation, record.translation
    if augment:
        rs, rt = random_rotation(rng), random_rotation(rng)
        if record.mode == "sim3":
            a_s, a_t = np.exp(rng.uniform(-1, 1, 2) * np.log(SCALE_AUGMENTATION))
        else:
            a_s = a_t = 1.0
        s_pts, s_vps = a_s * s_pts @ rs.T, a_s * s_vps @ rs.T
        t_pts, t_vps = a_t * t_pts @ rt.T, a_t * t_vps @ rt.T
        # x_t' = a_t R_t (s R x_s + t) with x_s = R_sᵀ x_s' / a_s.
        scale, rot, trans = a_t * scale / a_s, rt @ rot @ rs.T, a_t * rt @ trans

    src = prepare.prepare(s_pts, s_vps, max_points, rng)
    tgt = prepare.prepare(t_pts, t_vps, max_points, rng)
    u_s, u_t = prepare.pair_units(src, tgt, record.mode)
    sp, _ = prepare.normalise(src, u_s)
    tp, _ = prepare.normalise(tgt, u_t)
    # x_tn = (s R (u_s x_sn + c_s) + t − c_t) / u_t
    gt_scale = scale * u_s / u_t
    gt_trans = (scale * rot @ src.scale.centroid + trans - tgt.scale.centroid) / u_t
    gt_src = gt_scale * sp @ rot.T + gt_trans
    corr = ground_truth_correspondences(gt_src, tp, s_ids[src.kept], t_ids[tgt.kept])

    def cloud(points: np.ndarray, normals: np.ndarray, ids: np.ndarray) -> CloudSample:
        p = torch.from_numpy(points).float()
        return CloudSample(points=p, normals=torch.from_numpy(normals).float(), scene_ids=ids,
                           nb=neighbourhoods.build(p))

    return PairSample(record=record, source=cloud(sp, src.normals, s_ids[src.kept]),
                      target=cloud(tp, tgt.normals, t_ids[tgt.kept]), gt_scale=gt_scale,
                      gt_rotation=rot, gt_translation=gt_trans, correspondences=corr,
                      source_nearest=nearest_within(gt_src, tp, OVERLAP_RADIUS),
                      target_nearest=nearest_within(tp, gt_src, OVERLAP_RADIUS))


class PairSampler:
    """Draws training pairs: a partial kind uniformly, then a pair of that kind uniformly."""

    def __init__(self, records: list[PairRecord], max_points: int, seed: int) -> None:
        if not records:
            raise ValueError("no training pairs")
        self.by_kind: dict[str, list[PairRecord]] = {}
        for r in records:
            self.by_kind.setdefault(r.kind, []).append(r)
        self.kinds = sorted(self.by_kind)
        self.max_points = max_points
        self.rng = np.random.default_rng(seed)

    def sample(self) -> PairSample:
        """One augmented training pair (pairs whose clouds cannot be prepared are redrawn)."""
        while True:
            group = self.by_kind[self.kinds[self.rng.integers(len(self.kinds))]]
            record = group[self.rng.integers(len(group))]
            try:
                return load_pair(record, self.max_points, self.rng, augment=True)
            except prepare.DegenerateCloud as e:
                print(f"skipping {record.name}: {e}", flush=True)


def validation_pairs(records: list[PairRecord], max_points: int, seed: int = 0
                     ) -> list[PairSample]:
    """Validation pairs as written (no augmentation), each subsampled with its own fixed seed."""
    return [load_pair(r, max_points, np.random.default_rng([seed, i]), augment=False)
            for i, r in enumerate(records)]
