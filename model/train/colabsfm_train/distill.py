"""Distil the refinement transformer r_θ of a trained checkpoint into a shallower one; resumable.

The fine graph (r_θ + Sinkhorn on ``coarse_matches`` patch pairs of 64 points) is most of the
network's inference time on a CPU and grows linearly with ``refine_layers``. This command keeps
every other weight of the teacher checkpoint frozen (encoder, global transformer, decoder) and
trains a student r_θ with fewer layers, initialised from the teacher layers named by
``--keep-layers``, on two terms per pair:

* distillation: on the patch pairs the Rust pipeline would refine (the ``coarse_matches``
  highest coarse scores of the frozen coarse stage), the cross-entropy of the student's Sinkhorn
  assignment rows and columns against the teacher's (both are distributions over the other
  patch's points plus the dustbin);
* the training loss L_p (Sinkhorn NLL on ground-truth patch pairs), as in ``train``.

One command (from ``model/train``)::

    python -m colabsfm_train.distill --teacher $RUNS/v2/checkpoint-10000.pt \\
        --data scratch/pairs --run runs/distil --refine-layers 2 --keep-layers 0 3 --steps 4000

writes ``RUN/checkpoint.pt`` in ``train``'s format (so ``export`` and ``fixture`` take it
unchanged; its ``distillation`` entry records the teacher and the recipe), ``RUN/train.csv``
and ``RUN/val.csv`` (the two terms on held-out pairs, fixed draws).
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from . import data, registration, train
from .network import NetworkConfig, RefineRoITr, parameter_count

FIELDS = ["step", "pairs_seen", "wall_s", "loss", "loss_kd", "loss_p", "lr"]


def student_from(teacher: RefineRoITr, layers: int, keep: list[int]) -> RefineRoITr:
    """A copy of ``teacher`` whose r_θ has ``layers`` blocks, block i initialised from the
    teacher's block ``keep[i]``; everything else is the teacher's and frozen."""
    if len(keep) != layers or any(not 0 <= k < teacher.cfg.refine_layers for k in keep):
        raise SystemExit(f"--keep-layers needs {layers} indices in 0..{teacher.cfg.refine_layers}")
    cfg = NetworkConfig(**{**teacher.cfg.as_dict(), "refine_layers": layers})
    student = RefineRoITr(cfg)
    state = {k: v for k, v in teacher.state_dict().items() if not k.startswith("refinement.")}
    student.load_state_dict(state, strict=False)
    for i, k in enumerate(keep):
        student.refinement.self_layers[i].load_state_dict(
            teacher.refinement.self_layers[k].state_dict())
        student.refinement.cross_layers[i].load_state_dict(
            teacher.refinement.cross_layers[k].state_dict())
    student.refinement.head.load_state_dict(teacher.refinement.head.state_dict())
    for name, p in student.named_parameters():
        p.requires_grad = name.startswith("refinement.") or name == "dustbin"
    return student


def soft_cross_entropy(teacher: torch.Tensor, student: torch.Tensor) -> torch.Tensor:
    """Mean over the real rows and the real columns of the (K, P + 1, Q + 1) log assignments of
    −Σ p_teacher · log p_student, each row / column renormalised to a distribution."""
    rows = torch.log_softmax(student[:, :-1, :], 2), torch.softmax(teacher[:, :-1, :], 2)
    cols = torch.log_softmax(student[:, :, :-1], 1), torch.softmax(teacher[:, :, :-1], 1)
    return -0.5 * ((rows[1] * rows[0]).sum(2).mean() + (cols[1] * cols[0]).sum(1).mean())


def pair_terms(teacher: RefineRoITr, student: RefineRoITr, sample: data.PairSample, k: int,
               fine_pairs: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """The distillation and L_p terms of one pair (the frozen stages run without gradients)."""
    with torch.no_grad():
        src, tgt = registration.encoded_inputs(teacher, sample)
        scores, _, _, fine_s, fine_t = teacher.coarse(src, tgt)
        cs, ct = registration.select_coarse(scores.numpy(), k,
                                            registration.COARSE_PER_SUPERPOINT)
        sp, tp = src["patches"][cs], tgt["patches"][ct]
        target = teacher.fine(fine_s, fine_t, sp, tp)
    loss_kd = soft_cross_entropy(target, student.fine(fine_s, fine_t, sp, tp))
    overlap = train.patch_overlaps(src, tgt, sample)
    loss_p = train.fine_nll(student, sample, src, tgt, fine_s, fine_t, overlap, fine_pairs, rng)
    return {"loss_kd": loss_kd, "loss_p": loss_p}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--teacher", type=Path, required=True, help="training checkpoint (.pt)")
    p.add_argument("--data", nargs="+", type=Path, required=True)
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--val-scenes", nargs="*", default=list(data.VALIDATION_SCENES))
    p.add_argument("--refine-layers", type=int, default=2)
    p.add_argument("--keep-layers", type=int, nargs="+", default=[0, 3])
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--points", type=int, default=0, help="points per cloud (0: the teacher's)")
    p.add_argument("--coarse-matches", type=int, default=registration.COARSE_MATCHES)
    p.add_argument("--fine-pairs", type=int, default=64)
    p.add_argument("--p-weight", type=float, default=1.0, help="weight of L_p")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--clip", type=float, default=1.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--val-pairs", type=int, default=24)
    p.add_argument("--resume", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    args.run.mkdir(parents=True, exist_ok=True)
    ckpt_path = args.run / "checkpoint.pt"

    base = torch.load(args.teacher, weights_only=False, map_location="cpu")
    teacher = RefineRoITr(NetworkConfig(**base["config"]))
    teacher.load_state_dict(base["model"])
    teacher.eval()
    points = args.points or base["points"]
    student = student_from(teacher, args.refine_layers, args.keep_layers)
    student.eval()  # no dropout / batch norm: eval only marks the frozen stages as inference
    trainable = [q for q in student.parameters() if q.requires_grad]
    optimiser = torch.optim.Adam(trainable, lr=args.lr)

    records = [r for root in args.data for r in data.read_index(root)]
    train_records, val_records = data.split(records, tuple(args.val_scenes))
    sampler = data.PairSampler(train_records, points, args.seed)
    val_pairs = data.validation_pairs(val_records[: args.val_pairs], points)
    step, wall = 0, 0.0
    if args.resume:
        ck = torch.load(ckpt_path, weights_only=False, map_location="cpu")
        student.load_state_dict(ck["model"])
        optimiser.load_state_dict(ck["optimiser"])
        sampler.rng.bit_generator.state = ck["sampler_rng"]
        step, wall = ck["distillation"]["steps"], ck["distillation"]["wall_s"]
    print(f"student {parameter_count(student)} trainable of "
          f"{sum(q.numel() for q in student.parameters())} parameters (teacher refine_layers "
          f"{teacher.cfg.refine_layers} → {args.refine_layers}, from blocks {args.keep_layers}); "
          f"{len(train_records)} training pairs, {len(val_pairs)} validation pairs; step {step}",
          flush=True)

    def validate(model: RefineRoITr) -> dict[str, float]:
        rng = np.random.default_rng(0)
        sums = {"loss_kd": 0.0, "loss_p": 0.0}
        with torch.no_grad():
            for s in val_pairs:
                for k, v in pair_terms(teacher, model, s, args.coarse_matches,
                                       args.fine_pairs, rng).items():
                    sums[k] += float(v) / max(len(val_pairs), 1)
        return {**sums, "loss": sums["loss_kd"] + args.p_weight * sums["loss_p"]}

    def save(validation: dict[str, float]) -> None:
        ck = copy.copy(base)
        ck.update({
            "model": student.state_dict(), "optimiser": optimiser.state_dict(),
            "config": student.cfg.as_dict(), "sampler_rng": sampler.rng.bit_generator.state,
            "distillation": {
                "teacher": str(args.teacher), "teacher_step": base["step"],
                "teacher_refine_layers": teacher.cfg.refine_layers,
                "keep_layers": args.keep_layers, "steps": step, "wall_s": round(wall, 1),
                "coarse_matches": args.coarse_matches,
                "coarse_per_superpoint": registration.COARSE_PER_SUPERPOINT,
                "p_weight": args.p_weight,
                "lr": args.lr, "validation": validation, "pairs": len(train_records),
                "scenes": sorted({r.scene for r in train_records}),
            },
        })
        torch.save(ck, ckpt_path.with_suffix(".tmp"))
        ckpt_path.with_suffix(".tmp").replace(ckpt_path)

    if step == 0:
        t = validate(teacher)  # the teacher's own terms on the validation pairs, for comparison
        print("teacher " + json.dumps({k: round(x, 4) for k, x in t.items()}), flush=True)
        v = validate(student)
        train.append_csv(args.run / "val.csv", FIELDS,
                         {**v, "step": 0, "pairs_seen": 0, "wall_s": 0})
        print("validation " + json.dumps({k: round(x, 4) for k, x in v.items()}), flush=True)
    acc = {"loss": 0.0, "loss_kd": 0.0, "loss_p": 0.0}
    acc_n = 0
    while step < args.steps:
        t0 = time.perf_counter()
        sample = sampler.sample()
        out = pair_terms(teacher, student, sample, args.coarse_matches, args.fine_pairs,
                         sampler.rng)
        loss = out["loss_kd"] + args.p_weight * out["loss_p"]
        if torch.isfinite(loss):
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, args.clip)
            optimiser.step()
        step += 1
        wall += time.perf_counter() - t0
        acc["loss"] += float(loss.detach())
        acc["loss_kd"] += float(out["loss_kd"].detach())
        acc["loss_p"] += float(out["loss_p"].detach())
        acc_n += 1
        if step % args.log_every == 0 or step == args.steps:
            row = {k: x / acc_n for k, x in acc.items()}
            row.update(step=step, pairs_seen=step, wall_s=round(wall, 1), lr=args.lr)
            train.append_csv(args.run / "train.csv", FIELDS, row)
            print(f"step {step} loss {row['loss']:.4f} (kd {row['loss_kd']:.4f}, p "
                  f"{row['loss_p']:.4f}) {wall / step:.3f}s/step", flush=True)
            acc, acc_n = dict.fromkeys(acc, 0.0), 0
        if step % args.val_every == 0 or step == args.steps:
            v = validate(student)
            train.append_csv(args.run / "val.csv", FIELDS,
                             {**v, "step": step, "pairs_seen": step, "wall_s": round(wall, 1)})
            print("validation " + json.dumps({k: round(x, 4) for k, x in v.items()}),
                  flush=True)
            save(v)
            shutil.copyfile(ckpt_path, args.run / f"checkpoint-{step}.pt")


if __name__ == "__main__":
    main()
