"""Train RefineRoITr on ``colabsfm dataset`` pairs; resumable.

One command (from ``model/train``; see README.md for the dataset commands)::

    python -m colabsfm_train.train --data scratch/pairs scratch/synth --run runs/main \\
        --steps 20000 --points 4096 --threads 2

writes ``RUN/checkpoint.pt`` (every ``--checkpoint-every`` steps and at the end; a copy
``RUN/checkpoint-<step>.pt`` at every validation, so the best one can be exported),
``RUN/train.csv`` (losses every ``--log-every`` steps) and ``RUN/val.csv`` (validation losses and
IR / FMR / RR every ``--val-every`` steps). ``--resume`` continues ``RUN/checkpoint.pt`` up to
``--steps`` total steps (model, optimiser, schedule, sampler state and counters are restored;
the data folders and sizes given on the command line are used, so a resumed run may add data).

Optimisation as in the supplementary: Adam, lr 1e-4, batch of one pair, exponential decay
(×0.95 every ``--decay-every`` steps, standing in for the paper's per-epoch decay).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from . import data, losses, registration
from .network import NetworkConfig, RefineRoITr, parameter_count

TRAIN_FIELDS = ["step", "pairs_seen", "wall_s", "loss", "loss_s", "loss_p", "lr", "data_s",
                "step_s"]
VAL_FIELDS = ["step", "pairs_seen", "wall_s", "loss", "loss_s", "loss_p", "ir", "fmr", "rr",
              "rr_se3", "rr_sim3", "correspondences", "coarse_precision"]


#: Ground-truth patch pairs per step for the fine loss (default of ``--fine-pairs``).
FINE_PAIRS = 64
#: ``L_p`` label rules (``losses`` module docs); the first is the default.
FINE_LABELS = ("radius", "pairs")


def fine_nll(model: RefineRoITr, sample: data.PairSample, src: dict[str, torch.Tensor],
             tgt: dict[str, torch.Tensor], fine_s: torch.Tensor, fine_t: torch.Tensor,
             overlap: torch.Tensor, fine_pairs: int, rng: np.random.Generator,
             labels: str = "radius") -> torch.Tensor:
    """``L_p``: the Sinkhorn NLL of ``model``'s fine stage on up to ``fine_pairs`` ground-truth
    patch pairs (``overlap`` > 0.1), drawn uniformly, with the ``labels`` rule; 0 when the pair
    has none."""
    candidates = torch.nonzero(overlap > losses.POSITIVE_OVERLAP)
    if candidates.shape[0] == 0:
        return fine_s.sum() * 0.0
    if candidates.shape[0] > fine_pairs:
        pick = rng.choice(candidates.shape[0], fine_pairs, replace=False)
        candidates = candidates[torch.from_numpy(np.sort(pick))]
    sp = src["patches"][candidates[:, 0]]
    tp = tgt["patches"][candidates[:, 1]]
    if labels == "radius":
        gt_src = sample.gt_apply_tensor(src["points"])
        positives, rows_free, cols_free = losses.radius_labels(gt_src[sp], tgt["points"][tp])
        return losses.radius_nll(model.fine(fine_s, fine_t, sp, tp), positives, rows_free,
                                 cols_free)
    partner = torch.full((src["points"].shape[0],), -1, dtype=torch.int64, device=sp.device)
    partner[sample.correspondences[:, 0]] = sample.correspondences[:, 1]
    log_assignment = model.fine(fine_s, fine_t, sp, tp)
    return losses.matching_nll(log_assignment, losses.patch_matches(sp, tp, partner))


def patch_overlaps(src: dict[str, torch.Tensor], tgt: dict[str, torch.Tensor],
                   sample: data.PairSample) -> torch.Tensor:
    """Ground-truth overlap of every (source, target) patch pair."""
    return losses.patch_overlaps(src["patches"], tgt["patches"], sample.source_nearest,
                                 sample.target_nearest)


def pair_losses(model: RefineRoITr, sample: data.PairSample, fine_pairs: int,
                rng: np.random.Generator, labels: str = "radius") -> dict[str, torch.Tensor]:
    """``L_s``, ``L_p`` and their sum for one pair. The fine stage is trained on up to
    ``fine_pairs`` ground-truth patch pairs (overlap > 0.1), drawn uniformly."""
    src, tgt = registration.encoded_inputs(model, sample)
    _, fs, ft, fine_s, fine_t = model.coarse(src, tgt)
    overlap = patch_overlaps(src, tgt, sample)
    loss_s = losses.circle_loss(fs, ft, overlap)
    loss_p = fine_nll(model, sample, src, tgt, fine_s, fine_t, overlap, fine_pairs, rng, labels)
    return {"loss": loss_s + loss_p, "loss_s": loss_s, "loss_p": loss_p}


def validate(model: RefineRoITr, pairs: list[data.PairSample], fine_pairs: int,
             labels: str = "radius") -> dict[str, float]:
    """Validation losses (same recipe as training, fixed draws) and IR / FMR / RR, on the CPU
    (the model is moved there and back)."""
    device = next(model.parameters()).device
    model.cpu()
    model.eval()
    rng = np.random.default_rng(0)
    sums = {"loss": 0.0, "loss_s": 0.0, "loss_p": 0.0}
    results = []
    with torch.no_grad():
        for sample in pairs:
            for k, v in pair_losses(model, sample, fine_pairs, rng, labels).items():
                sums[k] += float(v) / len(pairs)
            results.append(registration.evaluate_pair(model, sample, rng))
    model.to(device)
    model.train()
    return {**sums, **registration.summarise(results)}


def append_csv(path: Path, fields: list[str], row: dict) -> None:
    """Appends one row, writing the header first when the file is new."""
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in fields})


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", nargs="+", type=Path, required=True,
                   help="dataset folders written by `colabsfm dataset make|synth`")
    p.add_argument("--run", type=Path, required=True, help="run folder (checkpoint, CSVs)")
    p.add_argument("--val-scenes", nargs="*", default=list(data.VALIDATION_SCENES),
                   help="scenes held out for validation")
    p.add_argument("--steps", type=int, default=20000, help="total steps (pairs) to train to")
    p.add_argument("--points", type=int, default=4096, help="points per cloud after subsampling")
    p.add_argument("--fine-pairs", type=int, default=FINE_PAIRS,
                   help="ground-truth patch pairs per step for the fine loss")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--decay-every", type=int, default=1000)
    p.add_argument("--decay", type=float, default=0.95)
    p.add_argument("--clip", type=float, default=1.0, help="gradient norm clip")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu",
                   help="torch device of the training steps, e.g. cuda (validation runs on the CPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--checkpoint-every", type=int, default=200)
    p.add_argument("--checkpoint-seconds", type=float,
                   help="also write the checkpoint whenever this many seconds passed since the last")
    p.add_argument("--resume", action="store_true", help="continue RUN/checkpoint.pt")
    p.add_argument("--init", type=Path,
                   help="start from this checkpoint's weights and NetworkConfig (e.g. one written "
                   "by from_onnx), with a fresh optimiser and step 0")
    p.add_argument("--fine-labels", choices=FINE_LABELS, default=FINE_LABELS[0],
                   help="label rule of the fine loss L_p (losses module docs)")
    p.add_argument("--time-limit", type=float,
                   help="stop after this many seconds of training (checkpoint and validation "
                   "written), e.g. to fit a bounded run")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    args.run.mkdir(parents=True, exist_ok=True)
    ckpt_path = args.run / "checkpoint.pt"

    records = [r for root in args.data for r in data.read_index(root)]
    train_records, val_records = data.split(records, tuple(args.val_scenes))
    sampler = data.PairSampler(train_records, args.points, args.seed)
    val_pairs = data.validation_pairs(val_records, args.points)

    init = torch.load(args.init, weights_only=False, map_location="cpu") if args.init else None
    cfg = NetworkConfig(**init["config"]) if init else NetworkConfig()
    model = RefineRoITr(cfg)
    if init:
        model.load_state_dict(init["model"])
    model.to(args.device)
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    step, pairs_seen, wall = 0, 0, 0.0
    last_val: dict[str, float] = {}
    if args.resume and init:
        raise SystemExit("--resume and --init exclude each other")
    if args.resume:
        ckpt = torch.load(ckpt_path, weights_only=False, map_location="cpu")
        cfg = NetworkConfig(**ckpt["config"])
        model = RefineRoITr(cfg)
        model.load_state_dict(ckpt["model"])
        model.to(args.device)
        optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
        optimiser.load_state_dict(ckpt["optimiser"])
        sampler.rng.bit_generator.state = ckpt["sampler_rng"]
        torch.set_rng_state(ckpt["torch_rng"])
        step, pairs_seen, wall = ckpt["step"], ckpt["pairs_seen"], ckpt["wall_s"]
        last_val = ckpt.get("validation", {})
    print(f"{parameter_count(model)} parameters; {len(train_records)} training pairs "
          f"({', '.join(sorted({r.scene for r in train_records}))}); {len(val_records)} "
          f"validation pairs ({', '.join(sorted({r.scene for r in val_records}))}); "
          f"starting at step {step}", flush=True)

    def save() -> None:
        torch.save({
            "model": model.state_dict(), "optimiser": optimiser.state_dict(),
            "config": cfg.as_dict(), "step": step, "pairs_seen": pairs_seen, "wall_s": wall,
            "sampler_rng": sampler.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "validation": last_val, "points": args.points,
            "training_pairs": sorted(r.name for r in train_records),
            "training_scenes": sorted({r.scene for r in train_records}),
            "validation_pairs": sorted(r.name for r in val_records),
            "fine_labels": args.fine_labels,
            **({"init": str(args.init)} if args.init else {}),
        }, ckpt_path.with_suffix(".tmp"))
        ckpt_path.with_suffix(".tmp").replace(ckpt_path)

    def validate_and_keep() -> None:
        """Validates (when there are validation pairs), then writes the checkpoint and keeps a
        copy per step, so the best one can be exported afterwards."""
        nonlocal last_val
        if val_pairs:
            last_val = validate(model, val_pairs, args.fine_pairs, args.fine_labels)
            append_csv(args.run / "val.csv", VAL_FIELDS,
                       {**last_val, "step": step, "pairs_seen": pairs_seen,
                        "wall_s": round(wall, 2)})
            print("validation " + json.dumps({k: round(v, 4) for k, v in last_val.items()}),
                  flush=True)
        save()
        shutil.copyfile(ckpt_path, args.run / f"checkpoint-{step}.pt")

    model.train()
    acc = {"loss": 0.0, "loss_s": 0.0, "loss_p": 0.0, "data_s": 0.0, "step_s": 0.0}
    acc_n = 0
    if init and val_pairs:
        # The starting point's figures, so the fine-tuning's effect is read off one CSV.
        last_val = validate(model, val_pairs, args.fine_pairs, args.fine_labels)
        append_csv(args.run / "val.csv", VAL_FIELDS,
                   {**last_val, "step": 0, "pairs_seen": 0, "wall_s": 0.0})
        print("validation of the initial weights " + json.dumps(
            {k: round(v, 4) for k, v in last_val.items()}), flush=True)
    started = last_save = time.perf_counter()
    while step < args.steps:
        if args.time_limit is not None and time.perf_counter() - started > args.time_limit:
            print(f"time limit reached at step {step}", flush=True)
            validate_and_keep()
            break
        lr = args.lr * args.decay ** (step / args.decay_every)
        for g in optimiser.param_groups:
            g["lr"] = lr
        t0 = time.perf_counter()
        sample = sampler.sample().to(args.device)
        t1 = time.perf_counter()
        out = pair_losses(model, sample, args.fine_pairs, sampler.rng, args.fine_labels)
        if math.isfinite(float(out["loss"].detach())):
            optimiser.zero_grad(set_to_none=True)
            out["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
            optimiser.step()
        else:
            print(f"step {step}: non-finite loss on {sample.record.name}, skipped", flush=True)
        t2 = time.perf_counter()
        step += 1
        pairs_seen += 1
        wall += t2 - t0
        for k in ("loss", "loss_s", "loss_p"):
            acc[k] += float(out[k].detach())
        acc["data_s"] += t1 - t0
        acc["step_s"] += t2 - t1
        acc_n += 1
        if step % args.log_every == 0 or step == args.steps:
            row = {k: v / acc_n for k, v in acc.items()}
            row.update(step=step, pairs_seen=pairs_seen, wall_s=round(wall, 2), lr=lr)
            append_csv(args.run / "train.csv", TRAIN_FIELDS, row)
            print(f"step {step} loss {row['loss']:.4f} (s {row['loss_s']:.4f}, p "
                  f"{row['loss_p']:.4f}) data {row['data_s']:.3f}s step {row['step_s']:.3f}s",
                  flush=True)
            acc = dict.fromkeys(acc, 0.0)
            acc_n = 0
        if val_pairs and (step % args.val_every == 0 or step == args.steps):
            validate_and_keep()
            last_save = time.perf_counter()
        elif (step % args.checkpoint_every == 0 or step == args.steps
              or (args.checkpoint_seconds is not None
                  and time.perf_counter() - last_save > args.checkpoint_seconds)):
            save()
            last_save = time.perf_counter()


if __name__ == "__main__":
    main()
