"""Overfit probe: can the network learn a few fixed pairs, and what does its fine stage do?

    python -m colabsfm_train.probe --data scratch/pairs --pairs 1 --steps 200 --fine-labels pairs
    python -m colabsfm_train.probe --data scratch/val --eval RUN_A/checkpoint.pt RUN_B/checkpoint.pt

Trains a fresh model (or ``--init`` weights) on the first ``--pairs`` training pairs of the
folders, without augmentation, one thread, and every ``--every`` steps prints for the first pair,
inside up to 64 of its ground-truth patch pairs (overlap > 0.1, fixed draw):

* ``labelled``: the fraction of source patch rows that hold a one-to-one ground-truth
  correspondence (the ``pairs`` rule's matched rows);
* ``reachable``: the fraction of rows with a target point of the patch within τ = 0.1 (what any
  labelling could call a match);
* ``matched_nll``: the ``pairs`` rule's NLL over its matched entries only;
* ``fine_ir``: the fraction of rows whose most probable real column is within τ = 0.1, beside
  ``random_ir`` for a uniformly drawn column;
* ``p_max``: the mean over rows of the largest real probability (1/65 is a flat row);
* ``coarse_precision``: the fraction of the 64 best coarse scores whose patches overlap, beside
  ``chance`` (the fraction of all patch pairs that do).

With ``--eval CHECKPOINT…`` nothing is trained: the figures of each checkpoint are averaged
over every pair of the ``--data`` folders (no augmentation, fixed subsampling).

A fine stage that learns shows ``fine_ir`` rising toward ``reachable``; one that only learns the
dustbin shows ``p_max`` falling while ``L_p`` falls.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from . import data, losses, registration, train
from .network import NetworkConfig, RefineRoITr

IR_TAU = 0.1
PATCH_PAIRS = 64


@torch.no_grad()
def fine_figures(model: RefineRoITr, sample: data.PairSample) -> dict[str, float]:
    """The figures of the module docs for one pair."""
    src, tgt = registration.encoded_inputs(model, sample)
    scores, _, _, fine_s, fine_t = model.coarse(src, tgt)
    overlap = train.patch_overlaps(src, tgt, sample)
    cand = torch.nonzero(overlap > losses.POSITIVE_OVERLAP)
    if cand.shape[0] > PATCH_PAIRS:
        pick = np.random.default_rng(1).choice(cand.shape[0], PATCH_PAIRS, replace=False)
        cand = cand[torch.from_numpy(np.sort(pick))]
    sp, tp = src["patches"][cand[:, 0]], tgt["patches"][cand[:, 1]]
    partner = torch.full((src["points"].shape[0],), -1, dtype=torch.int64)
    partner[sample.correspondences[:, 0]] = sample.correspondences[:, 1]
    matches = losses.patch_matches(sp, tp, partner)
    real = model.fine(fine_s, fine_t, sp, tp)[:, :-1, :-1]
    gt_src = torch.from_numpy(sample.gt_apply(src["points"].double().numpy())).float()
    tpts = tgt["points"]
    best = torch.gather(tp, 1, real.argmax(2))
    draw = tp[:, torch.randint(0, tp.shape[1], (sp.shape[1],),
                               generator=torch.Generator().manual_seed(2))]
    top = torch.topk(scores.flatten(), min(PATCH_PAIRS, scores.numel())).indices
    i, j = top // scores.shape[1], top % scores.shape[1]
    return {
        "labelled": float(matches.any(2).float().mean()),
        "reachable": float((torch.cdist(gt_src[sp], tpts[tp]).amin(2) < IR_TAU).float().mean()),
        "matched_nll": float(-(real * matches).sum() / matches.sum().clamp_min(1)),
        "fine_ir": float(((gt_src[sp] - tpts[best]).norm(dim=-1) < IR_TAU).float().mean()),
        "random_ir": float(((gt_src[sp] - tpts[draw]).norm(dim=-1) < IR_TAU).float().mean()),
        "p_max": float(real.exp().amax(2).mean()),
        "coarse_precision": float((overlap[i, j] > 0).float().mean()),
        "chance": float((overlap > 0).float().mean()),
    }


def load(checkpoint: Path) -> RefineRoITr:
    """The model of a checkpoint in ``train``'s format, in eval mode."""
    ckpt = torch.load(checkpoint, weights_only=False, map_location="cpu")
    model = RefineRoITr(NetworkConfig(**ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval()


def evaluate(checkpoints: list[Path], records: list[data.PairRecord], points: int) -> None:
    """Prints each checkpoint's figures averaged over ``records``."""
    pairs = [data.load_pair(r, points, np.random.default_rng([0, i]), augment=False)
             for i, r in enumerate(records)]
    for path in checkpoints:
        model = load(path)
        rows = [fine_figures(model, p) for p in pairs]
        mean = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
        print(f"{path} ({len(pairs)} pairs): " + " ".join(f"{k} {v:.3f}" for k, v in mean.items()),
              flush=True)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", nargs="+", type=Path, required=True)
    p.add_argument("--pairs", type=int, default=1, help="fixed training pairs")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--every", type=int, default=50, help="print the figures every N steps")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--fine-labels", choices=train.FINE_LABELS, default=train.FINE_LABELS[0])
    p.add_argument("--init", type=Path, help="start from this checkpoint's weights")
    p.add_argument("--eval", nargs="+", type=Path, metavar="CHECKPOINT",
                   help="only average the figures of these checkpoints over all --data pairs")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    if args.eval:
        evaluate(args.eval, [r for root in args.data for r in data.read_index(root)], args.points)
        return
    records = [r for root in args.data for r in data.read_index(root)]
    records = data.split(records, data.VALIDATION_SCENES)[0][: args.pairs]
    if not records:
        raise SystemExit("no training pairs in --data")
    pairs = [data.load_pair(r, args.points, np.random.default_rng(i), augment=False)
             for i, r in enumerate(records)]
    init = torch.load(args.init, weights_only=False, map_location="cpu") if args.init else None
    model = RefineRoITr(NetworkConfig(**init["config"]) if init else NetworkConfig())
    if init:
        model.load_state_dict(init["model"])
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    for step in range(1, args.steps + 1):
        out = train.pair_losses(model, pairs[step % len(pairs)], train.FINE_PAIRS, rng,
                                args.fine_labels)
        optimiser.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        if step % args.every == 0 or step == 1:
            model.eval()
            figures = fine_figures(model, pairs[0])
            model.train()
            print(f"step {step} {time.perf_counter() - started:.0f}s L_s "
                  f"{float(out['loss_s'].detach()):.3f} L_p {float(out['loss_p'].detach()):.3f} "
                  + " ".join(f"{k} {v:.3f}" for k, v in figures.items()), flush=True)


if __name__ == "__main__":
    main()
